//! Presets: the settings a policy (and env) are meant to run with, applied under the user's
//! config (every key the user sets wins; `run.presets = false` turns them off). `wmrun
//! config` prints the result, so nothing here is hidden.
//!
//! | policy | env | preset |
//! | --- | --- | --- |
//! | `ppo-latent`, `ppo-pixels` | `carracing`, `gym:CarRacing-v3` | the paper's PPO scale: 12 envs x 500 steps, 300,000 env steps, checkpoints every 5 iterations |
//! | `ppo-latent` | `carracing`, `gym:CarRacing-v3` (when no world model is chosen) | the paper's loop: world model `vae-mdnrnn`, pretrained on 24 Brownian episodes (one epoch each phase), updated every 10 iterations, imagination on |
//! | `ppo-latent` | `carracing` | 64x64 frames for the VAE (World Models' size) |
//! | `ppo-pixels` | `carracing` | the paper's baseline input: 4 stacked 96x96 grayscale frames |

/// The preset table for `env` and `policy`; `world_model_chosen` is true when the user
/// named a world model (or `none`), which then replaces the preset's.
pub fn preset(env: &str, policy: &str, world_model_chosen: bool) -> toml::Table {
    let car = env == "carracing" || env.starts_with("gym:CarRacing");
    let mut text = String::new();
    if car && (policy == "ppo-latent" || policy == "ppo-pixels") {
        text.push_str("[run]\nnum_envs = 12\nrollout_steps = 500\ntotal_steps = 300000\ncheckpoint_every = 5\n");
        if policy == "ppo-latent" && !world_model_chosen {
            text.push_str("world_model_every = 10\nimagination = true\npretrain_episodes = 24\n");
        }
    }
    if car && policy == "ppo-latent" && !world_model_chosen {
        text.push_str("[world_model]\nname = \"vae-mdnrnn\"\n");
    }
    if env == "carracing" && policy == "ppo-latent" {
        text.push_str("[env]\nframe_size = 64\n");
    }
    if env == "carracing" && policy == "ppo-pixels" {
        text.push_str("[env]\ngrayscale = true\nframe_stack = 4\n");
    }
    toml::from_str(&text).expect("presets are valid TOML")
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
    fn paper_loop_for_ppo_latent_on_carracing() {
        let c = load("carracing", "ppo-latent", &[], None);
        assert_eq!(c.world_model.as_ref().unwrap().name, "vae-mdnrnn");
        assert!(c.run.imagination);
        assert_eq!(c.run.world_model_every, 10);
        assert_eq!((c.run.num_envs, c.run.rollout_steps), (12, 500));
        assert_eq!(c.env.config["frame_size"], 64);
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
        assert!(!c.run.imagination);
        let c = load("carracing", "ppo-pixels", &["run.presets=false"], None);
        assert_eq!(c.run.num_envs, 4);
        assert_eq!(c.env.config, serde_json::json!({}));
        let c = load("carracing", "ppo-pixels", &[], None);
        assert_eq!(c.env.config["frame_stack"], 4);
        let c = load("reach", "ppo-latent", &[], None);
        assert!(c.world_model.is_none() && !c.run.imagination);
    }
}
