//! Presets: the settings a policy (and env) are meant to run with, applied under the user's
//! config (every key the user sets wins; `run.presets = false` turns them off). They are
//! TOML files in `src/presets/`, compiled in, that anyone can read and copy; `wmrun
//! config` prints the resolved result, so nothing here is hidden.
//!
//! `run.preset` (or `--preset NAME`) picks one of two, or a variant of the first:
//!
//! | env | policy | `driving` (default) | `paper` |
//! | --- | --- | --- | --- |
//! | `carracing` | `ppo-latent` | `carracing-ppo-latent.toml`: the recipe that drives (action repeat 4, a continuous `[steer, throttle]` head, `[z, h]` features, a well-pretrained world model refit on its own rollouts, PPO that can learn a critic; 2M frames) | `carracing-ppo-latent-paper.toml`: the paper's loop (`[z, ẑ]`, world model refit every 10 iterations, imagination) |
//! | `carracing` | `ppo-pixels` | `carracing-ppo-pixels.toml`: the pixel baseline under the same env, PPO and frame budget (discrete actions) | `carracing-ppo-pixels-paper.toml`: the paper's baseline |
//! | `gym:CarRacing-*` | either | `car-ppo-paper.toml` (both names) | the same |
//!
//! `discrete` is `driving` with, for `ppo-latent` on `carracing`, the keys of
//! `carracing-ppo-latent-discrete.toml` over it: Gymnasium's five discrete actions, the
//! default until the sixth session (elsewhere it is `driving` itself). `throttle`, the name
//! the continuous head had while it was not the default, is `driving`.
//!
//! A world model other than `vae-mdnrnn` chosen by the user (`--world-model`, or a
//! `[world_model]` section naming another) drops the preset's `[world_model]` section and its
//! world-model tables (`[pretrain]`, `[world_model_training]`, `[imagination]`);
//! `--world-model none` drops them too.

use wm_core::{Error, Result};

/// The preset names `run.preset` takes.
pub const NAMES: [&str; 4] = ["driving", "paper", "discrete", "throttle"];

/// What `discrete` sets over `driving` for `ppo-latent` on `carracing`.
const DISCRETE: &str = include_str!("presets/carracing-ppo-latent-discrete.toml");

/// The keys of `driving`'s Gaussian head that `discrete` drops.
const GAUSSIAN_KEYS: [&str; 2] = ["init_log_std", "init_action"];

/// The tables that only make sense with the preset's world model.
const WORLD_MODEL_TABLES: [&str; 3] = ["pretrain", "world_model_training", "imagination"];

/// The text of the preset file for `env`, `policy` and preset `name` (`None`: no preset).
pub fn file(env: &str, policy: &str, name: &str) -> Result<Option<(&'static str, &'static str)>> {
    if !NAMES.contains(&name) {
        return Err(Error::config(
            "run.preset",
            format!("unknown preset `{name}` (expected one of: {})", NAMES.join(", ")),
        ));
    }
    let paper = name == "paper";
    Ok(match (env, policy) {
        ("carracing", "ppo-latent") if paper => Some((
            "carracing-ppo-latent-paper.toml",
            include_str!("presets/carracing-ppo-latent-paper.toml"),
        )),
        ("carracing", "ppo-latent") => Some((
            "carracing-ppo-latent.toml",
            include_str!("presets/carracing-ppo-latent.toml"),
        )),
        ("carracing", "ppo-pixels") if paper => Some((
            "carracing-ppo-pixels-paper.toml",
            include_str!("presets/carracing-ppo-pixels-paper.toml"),
        )),
        ("carracing", "ppo-pixels") => Some((
            "carracing-ppo-pixels.toml",
            include_str!("presets/carracing-ppo-pixels.toml"),
        )),
        (e, "ppo-latent" | "ppo-pixels") if e.starts_with("gym:CarRacing") => {
            Some(("car-ppo-paper.toml", include_str!("presets/car-ppo-paper.toml")))
        }
        _ => None,
    })
}

/// The preset table for `env`, `policy` and preset `name`. `world_model` is the world model
/// the user chose, if any (`Some("none")` for none).
pub fn preset(env: &str, policy: &str, world_model: Option<&str>, name: &str) -> Result<toml::Table> {
    let Some((file, text)) = file(env, policy, name)? else {
        return Ok(toml::Table::new());
    };
    let mut table: toml::Table = toml::from_str(text).map_err(|e| Error::other(format!("preset {file}: {e}")))?;
    if name == "discrete" && env == "carracing" && policy == "ppo-latent" {
        if let Some(toml::Value::Table(p)) = table.get_mut("policy") {
            for k in GAUSSIAN_KEYS {
                p.remove(k);
            }
        }
        let overlay: toml::Table = toml::from_str(DISCRETE).expect("valid TOML");
        merge(&mut table, overlay);
    }
    let gym_latent = env.starts_with("gym:CarRacing") && policy == "ppo-latent";
    if gym_latent && world_model.is_none() {
        let extra: toml::Table = toml::from_str(
            "[world_model_training]\nevery = 10\n[imagination]\nenabled = true\n\
             [pretrain]\nepisodes = 24\n[world_model]\nname = \"vae-mdnrnn\"\n",
        )
        .expect("valid TOML");
        merge(&mut table, extra);
    }
    if world_model.is_some_and(|w| w != "vae-mdnrnn") {
        for k in ["world_model"].into_iter().chain(WORLD_MODEL_TABLES) {
            table.remove(k);
        }
    }
    Ok(table)
}

/// Sets every key of `over` in `table`, table by table.
fn merge(table: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (table.get_mut(&k), v) {
            (Some(toml::Value::Table(t)), toml::Value::Table(v)) => t.extend(v),
            (_, v) => {
                table.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::config::{Overrides, RunConfig};

    fn load(env: &str, policy: &str, sets: &[&str], wm: Option<&str>) -> RunConfig {
        let o = Overrides {
            env: Some(env.into()),
            policy: Some(policy.into()),
            world_model: wm.map(String::from),
            sets: sets.iter().map(|s| s.to_string()).collect(),
        };
        RunConfig::from_toml_str("", &o).unwrap()
    }

    #[test]
    fn every_preset_file_parses_and_resolves() {
        for env in ["carracing", "gym:CarRacing-v3"] {
            for policy in ["ppo-latent", "ppo-pixels"] {
                for name in super::NAMES {
                    let c = load(env, policy, &[&format!("run.preset=\"{name}\"")], None);
                    assert_eq!(c.run.preset, name);
                }
            }
        }
    }

    #[test]
    fn the_driving_recipe_is_the_default_for_ppo_latent_on_carracing() {
        let c = load("carracing", "ppo-latent", &[], None);
        let wm = c.world_model.as_ref().unwrap();
        assert_eq!(wm.name, "vae-mdnrnn");
        assert_eq!(wm.config["features"], "z_h");
        assert!(!c.imagination.enabled);
        assert_eq!(c.world_model_training.every, 2);
        assert_eq!(c.world_model_training.replay, 1.0);
        assert!(c.world_model_training.anneal);
        assert_eq!(c.pretrain.episodes, 60);
        assert_eq!(c.run.stall_steps, 25);
        assert_eq!(c.env.config["frame_skip"], 4);
        assert_eq!(c.env.config["max_steps"], 250);
        assert_eq!(c.env.config["continuous"], true);
        assert_eq!(c.env.config["throttle_axis"], true);
        assert_eq!(c.policy.config["init_log_std"], -0.5);
        assert_eq!(c.policy.config["ent_coef"], 0.005);
        assert_eq!(c.policy.config["clip_vloss"], false);
        assert_eq!(c.policy.config["normalize_inputs"], true);
        // The run's agent is chosen every 10 iterations on 30 validation tracks from 2,000,000.
        assert_eq!((c.eval.every, c.eval.episodes, c.eval.seed), (10, 30, 2_000_000));
        // The frame budget: pretraining episodes plus decisions times the repeat.
        let frames = c.pretrain.episodes as u64 * 1000 + c.run.total_steps * 4;
        assert!(frames <= 2_000_000, "{frames}");
        // The same with the world model named on the command line.
        let named = load("carracing", "ppo-latent", &[], Some("vae-mdnrnn"));
        assert_eq!(named, c);
    }

    #[test]
    fn the_discrete_preset_is_the_driving_recipe_with_discrete_actions() {
        let d = load("carracing", "ppo-latent", &[], None);
        let mut t = load("carracing", "ppo-latent", &["run.preset=\"discrete\""], None);
        assert_eq!(t.env.config["continuous"], false);
        assert_eq!(t.env.config["throttle_axis"], false);
        assert_eq!(t.policy.config["ent_coef"], 0.0);
        assert_eq!(t.world_model_training.every, 5);
        assert!(!t.world_model_training.anneal);
        for k in super::GAUSSIAN_KEYS {
            assert!(t.policy.config.get(k).is_none(), "{k}");
        }
        // Nothing else differs from the default: with the default's values of those keys put
        // back, the two configs are equal.
        let put_back = |to: &mut serde_json::Value, from: &serde_json::Value, k: &str| {
            let to = to.as_object_mut().unwrap();
            match from.get(k) {
                Some(v) => to.insert(k.into(), v.clone()),
                None => to.remove(k),
            };
        };
        for k in ["continuous", "throttle_axis"] {
            put_back(&mut t.env.config, &d.env.config, k);
        }
        for k in super::GAUSSIAN_KEYS.into_iter().chain(["ent_coef"]) {
            put_back(&mut t.policy.config, &d.policy.config, k);
        }
        t.world_model_training.every = d.world_model_training.every;
        t.world_model_training.anneal = d.world_model_training.anneal;
        t.run.preset = d.run.preset.clone();
        assert_eq!(t, d);
        // For the pixel baseline it is the driving preset; `throttle` is the driving preset.
        let p = load("carracing", "ppo-pixels", &["run.preset=\"discrete\""], None);
        assert_eq!(p.env.config["continuous"], false);
        let mut th = load("carracing", "ppo-latent", &["run.preset=\"throttle\""], None);
        th.run.preset = d.run.preset.clone();
        assert_eq!(th, d);
    }

    #[test]
    fn paper_preset_is_the_papers_loop() {
        let c = load("carracing", "ppo-latent", &["run.preset=\"paper\""], None);
        let wm = c.world_model.as_ref().unwrap();
        assert_eq!(wm.name, "vae-mdnrnn");
        assert_eq!(wm.config["features"], "z_zhat");
        assert!(c.imagination.enabled);
        assert_eq!(c.world_model_training.every, 10);
        assert!(!c.world_model_training.anneal);
        assert_eq!((c.run.num_envs, c.run.rollout_steps), (12, 500));
        assert_eq!(c.env.config["frame_size"], 64);
        assert!(c.env.config.get("frame_skip").is_none());
        assert!(c.policy.config.get("clip_vloss").is_none());
    }

    #[test]
    fn unknown_preset_names_the_key() {
        let o = Overrides {
            env: Some("carracing".into()),
            policy: Some("ppo-latent".into()),
            sets: vec!["run.preset=\"fast\"".into()],
            ..Default::default()
        };
        let e = RunConfig::from_toml_str("", &o).unwrap_err();
        assert!(
            e.to_string().contains("run.preset") && e.to_string().contains("paper"),
            "{e}"
        );
    }

    #[test]
    fn user_settings_win_and_presets_can_be_off() {
        let c = load(
            "carracing",
            "ppo-latent",
            &["run.num_envs=2", "env.frame_size=96"],
            None,
        );
        assert_eq!(c.run.num_envs, 2);
        assert_eq!(c.env.config["frame_size"], 96);
        let c = load("carracing", "ppo-latent", &[], Some("none"));
        assert!(c.world_model.is_none());
        assert!(!c.imagination.enabled);
        assert_eq!(c.pretrain.episodes, 0);
        let c = load("carracing", "ppo-pixels", &["run.presets=false"], None);
        assert_eq!(c.run.num_envs, 4);
        assert_eq!(c.env.config, serde_json::json!({}));
        let c = load("carracing", "ppo-pixels", &[], None);
        assert_eq!(c.env.config["frame_stack"], 4);
        assert_eq!(c.env.config["frame_skip"], 4);
        let c = load("reach", "ppo-latent", &[], None);
        assert!(c.world_model.is_none() && !c.imagination.enabled);
        let c = load("gym:CarRacing-v3", "ppo-latent", &[], None);
        assert_eq!(c.world_model.as_ref().unwrap().name, "vae-mdnrnn");
        assert!(c.imagination.enabled);
    }
}
