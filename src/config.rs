//! Run configuration: a TOML file, `--env/--policy/--world-model`, and `--set key=value`
//! overrides, validated with errors that name the offending key.
//!
//! ```toml
//! [run]                # host settings, see RunSection (every key optional)
//! seed = 1
//! total_steps = 20000
//!
//! [pretrain]           # phase 0 (PretrainSection); likewise [world_model_training],
//! episodes = 60        # [imagination] and [eval]: host tables, every key optional
//!
//! [env]                # `name` picks the plugin; every other key is the plugin's config
//! name = "reach"
//! discrete = true
//!
//! [policy]
//! name = "random"
//!
//! [world_model]        # optional
//! name = "linear"
//! ```

use serde::{Deserialize, Serialize};
use std::path::Path;
use wm_core::plugin::{Json, parse_config};
use wm_core::{Error, Result};

/// Host settings of a run (TOML section `[run]`). Every field has a default.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSection {
    /// Run name; the run directory is `<out_dir>/<name>`. Default: `<env>-<policy>-s<seed>`.
    pub name: Option<String>,
    /// Parent directory of run directories. Default `runs`.
    pub out_dir: String,
    /// Seed of everything random in the run (env seeds, action sampling, initialisation). Default 0.
    pub seed: u64,
    /// Number of parallel envs. Default 4.
    pub num_envs: usize,
    /// Threads stepping the envs (1 = in the main thread). Default 1.
    pub env_threads: usize,
    /// Env steps to train for, summed over all envs. Default 20000.
    pub total_steps: u64,
    /// Steps per env between two learning updates. Default 128.
    pub rollout_steps: usize,
    /// Save checkpoints every this many iterations (and always at the end). Default 10.
    pub checkpoint_every: usize,
    /// Periodic checkpoints (`checkpoints/iter-N`) kept on disk, the newest ones; 0 keeps
    /// them all (to evaluate any point of a run afterwards: `wmrun eval RUN --checkpoint
    /// iter-N`). `checkpoints/best` is kept apart. Default 1 (the latest only).
    pub keep_checkpoints: usize,
    /// Episodes averaged in the reported mean return. Default 100.
    pub return_window: usize,
    /// Show a progress bar (turned off automatically when stderr is not a terminal). Default true.
    pub progress: bool,
    /// Apply the presets of the policy and env (see [`crate::presets`]) under this config.
    /// Default true; a run directory's `config.toml` has them applied already and says false.
    pub presets: bool,
    /// Which preset: `driving` (the recipe that drives, default), `paper` (the paper's
    /// loop) or `discrete` (`driving` with Gymnasium's five discrete actions; `throttle` is
    /// an older name of `driving`); see [`crate::presets`]. `--preset NAME` sets it.
    pub preset: String,
    /// End a training episode (as truncated, so it is bootstrapped) after this many env steps
    /// in a row without a positive reward (carracing: without a new tile); 0 = never.
    /// Evaluation always runs the unmodified env. Default 0 (the carracing presets set it).
    pub stall_steps: u64,
    /// End a stalled training episode (`stall_steps`) as *terminated* instead of truncated:
    /// the learner does not bootstrap it, so a stall costs the agent every reward it would
    /// have earned after it. Default false.
    pub stall_terminates: bool,
    /// End a training episode as *terminated* once the car has left this many tiles behind it
    /// unvisited (the env's `tiles_skipped` step info; carracing reports it: a cut across a
    /// hairpin leaves 4-11); 0 = never. Nothing is bootstrapped, so a cut costs the agent
    /// everything it would have earned after. Evaluation always runs the unmodified env.
    /// Default 0.
    pub skip_tiles: u64,
    /// Write TensorBoard event files into `<run>/tensorboard`. Default true.
    pub tensorboard: bool,
    /// Rollout workers in other processes or on other machines (`[run.workers]`).
    pub workers: WorkersSection,
}

/// Rollout workers (TOML `[run.workers]`): with `count > 0` the run is a learner that
/// publishes its weights over zenoh and trains on the rollouts of `count` `wmrun worker`
/// processes, each running `num_envs / count` of the run's envs (docs/PROTOCOL.md,
/// "Rollout workers").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorkersSection {
    /// Number of workers (0 = collect in this process). Default 0.
    pub count: usize,
    /// The learner's name, which workers give as `--learner`. Default `wmrun`.
    pub name: String,
    /// Endpoints to listen on. Default `["tcp/127.0.0.1:7448"]` (without `zenoh_config`).
    pub listen: Vec<String>,
    /// Endpoints to connect to (e.g. a zenoh router). Default none.
    pub connect: Vec<String>,
    /// A zenoh config file (JSON5). Default none.
    pub zenoh_config: Option<String>,
    /// A file holding the deployment's shared secret, which the workers hold too
    /// (docs/PROTOCOL.md, "Sessions"): only workers that prove it can join. Default none:
    /// the `WMRUN_ZENOH_SECRET` variable, or no secret.
    pub secret_file: Option<String>,
    /// Once one worker's rollout is in, seconds to wait for the others before learning
    /// from those that came (the rest are logged as missing). Default 60.
    pub timeout_s: f64,
    /// Seconds to wait when no worker sends anything before giving up with an error (the
    /// last checkpoint stays). Default 600.
    pub wait_s: f64,
    /// Accept rollouts collected with weights up to this many versions old (PPO's ratio
    /// against their recorded log-probabilities corrects for them, within its clip);
    /// older ones are dropped and counted. Default 0 (on-policy only).
    pub max_staleness: u64,
}

/// Phase 0 (TOML `[pretrain]`): the world model trained on Brownian episodes before PPO.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainSection {
    /// Brownian episodes recorded to pretrain the world model before PPO (0 = no
    /// pretraining). Default 0 (the `ppo-latent` preset on pixel envs sets it).
    pub episodes: usize,
    /// Most epochs of the VAE in pretraining (paper: one). Default 1.
    pub vae_epochs: usize,
    /// Most epochs of the LSTM in pretraining (paper: one). Default 1.
    pub rnn_epochs: usize,
    /// A world-model checkpoint to start from instead of pretraining (its `data` folder, if
    /// any, is what refits replay). Default none.
    pub checkpoint: Option<String>,
}

impl Default for PretrainSection {
    fn default() -> Self {
        PretrainSection {
            episodes: 0,
            vae_epochs: 1,
            rnn_epochs: 1,
            checkpoint: None,
        }
    }
}

/// How the world model is trained, in pretraining and in the refits during the run (TOML
/// `[world_model_training]`; the model itself is `[world_model]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldModelTrainingSection {
    /// Refit the world model every this many iterations (0 = never). Default 1.
    pub every: usize,
    /// Refits stop once the run has taken this many env steps (0 = never stop), so the
    /// policy's inputs hold still for the rest of the run. Default 0.
    pub until: u64,
    /// Shrink the refits with the run, as the policy's learning rate anneals: the refit after
    /// iteration `i` of `n` trains on the first `round((1 - i / n) * k)` of the `k` batches it
    /// drew (the same draws either way), so the world model moves less as the policy can follow
    /// it less. Default false (the driving preset sets it: RESULTS.md, "twelfth session", has
    /// what it bought).
    pub anneal: bool,
    /// Windows of the pretraining data (`<run>/pretrain/data`, or the `data` folder beside
    /// `pretrain.checkpoint`) mixed into each refit, per window of the rollout: 1.0 trains on
    /// as many old windows as new ones, so the model keeps what the Brownian episodes showed
    /// it (off the road, spins) while it learns the policy's frames. Default 0 (the rollout
    /// alone).
    pub replay: f64,
    /// Steps per training sequence (pretraining and refits). Default 32.
    pub seq_len: usize,
    /// Sequences per batch. Default 16.
    pub batch: usize,
}

impl Default for WorldModelTrainingSection {
    fn default() -> Self {
        WorldModelTrainingSection {
            every: 1,
            until: 0,
            anneal: false,
            replay: 0.0,
            seq_len: 32,
            batch: 16,
        }
    }
}

/// PPO on imagined rollouts in the world model (TOML `[imagination]`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImaginationSection {
    /// Learn from imagined rollouts as well as real ones. Default false (the `paper` preset
    /// sets it).
    pub enabled: bool,
    /// Steps of an imagined rollout (the critic's value is added at the horizon). Default 10.
    pub horizon: usize,
    /// Imagined rollouts per iteration, each from a real state of the last rollout. Default 64.
    pub starts: usize,
    /// Temperature of the next-latent sampling. Default 1.0.
    pub temperature: f64,
    /// Predicted done probability above which an imagined episode terminates. Default 0.5.
    pub done_threshold: f64,
}

impl Default for ImaginationSection {
    fn default() -> Self {
        ImaginationSection {
            enabled: false,
            horizon: 10,
            starts: 64,
            temperature: 1.0,
            done_threshold: 0.5,
        }
    }
}

/// Evaluations during training (TOML `[eval]`; `wmrun eval` has its own flags).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// Evaluate the deterministic policy every this many iterations (and at the end) on
    /// `episodes` held-out tracks (`eval/...` metrics; the best-scoring agent is kept as
    /// `checkpoints/best`; every track's return in `<run>/eval/iter-NNNNNNNN.json`, the
    /// report format of `wmrun eval --json`); 0 = never. Default 0 (the carracing presets set it).
    pub every: usize,
    /// Episodes of each evaluation. Default 20.
    pub episodes: usize,
    /// Seed of the first evaluation episode (episode i: `seed + i`), apart from training
    /// seeds and from `wmrun eval`'s default range. Default 2,000,000.
    pub seed: u64,
    /// Record the first episode of each evaluation as an animated GIF,
    /// `<run>/eval/iter-NNNNNNNN.gif`, also logged to TensorBoard (`eval/episode`, played in
    /// its image dashboard), to watch the agent improve (the env must render). Default false
    /// (the carracing presets set it).
    pub record: bool,
    /// Keep every evaluated agent, not only the best, as `checkpoints/eval-NNNNNNNN` (with
    /// `best.json`: what it scored), so that other rules of choosing the run's agent can be
    /// tested afterwards (`wmrun eval RUN --checkpoint eval-NNNNNNNN`). Default false.
    pub keep: bool,
}

impl Default for EvalSection {
    fn default() -> Self {
        EvalSection {
            every: 0,
            episodes: 20,
            seed: 2_000_000,
            record: false,
            keep: false,
        }
    }
}

/// The keys that left `[run]` for a table of their own: `(old key in [run], new dotted key)`.
/// An old key is an error naming its new place.
pub const MOVED_KEYS: [(&str, &str); 18] = [
    ("pretrain_episodes", "pretrain.episodes"),
    ("pretrain_vae_epochs", "pretrain.vae_epochs"),
    ("pretrain_rnn_epochs", "pretrain.rnn_epochs"),
    ("world_model_checkpoint", "pretrain.checkpoint"),
    ("world_model_every", "world_model_training.every"),
    ("world_model_until", "world_model_training.until"),
    ("world_model_replay", "world_model_training.replay"),
    ("world_model_seq_len", "world_model_training.seq_len"),
    ("world_model_batch", "world_model_training.batch"),
    ("imagination", "imagination.enabled"),
    ("imagination_horizon", "imagination.horizon"),
    ("imagination_starts", "imagination.starts"),
    ("imagination_temperature", "imagination.temperature"),
    ("imagination_done_threshold", "imagination.done_threshold"),
    ("eval_every", "eval.every"),
    ("eval_episodes", "eval.episodes"),
    ("eval_seed", "eval.seed"),
    ("eval_record", "eval.record"),
];

impl Default for WorkersSection {
    fn default() -> Self {
        WorkersSection {
            count: 0,
            name: "wmrun".into(),
            listen: vec![],
            connect: vec![],
            zenoh_config: None,
            secret_file: None,
            timeout_s: 60.0,
            wait_s: 600.0,
            max_staleness: 0,
        }
    }
}

impl Default for RunSection {
    fn default() -> Self {
        RunSection {
            name: None,
            out_dir: "runs".into(),
            seed: 0,
            num_envs: 4,
            env_threads: 1,
            total_steps: 20_000,
            rollout_steps: 128,
            checkpoint_every: 10,
            keep_checkpoints: 1,
            return_window: 100,
            progress: true,
            presets: true,
            preset: "driving".into(),
            stall_steps: 0,
            stall_terminates: false,
            skip_tiles: 0,
            tensorboard: true,
            workers: WorkersSection::default(),
        }
    }
}

/// Checks the host tables of a config: counts that must be positive, known presets,
/// numbers in range. Each error names its key.
fn validate(c: &RunConfig) -> Result<()> {
    let (run, wmt, im) = (&c.run, &c.world_model_training, &c.imagination);
    let positive = [
        ("run.num_envs", run.num_envs),
        ("run.rollout_steps", run.rollout_steps),
        ("run.env_threads", run.env_threads),
        ("run.return_window", run.return_window),
        ("world_model_training.seq_len", wmt.seq_len),
        ("world_model_training.batch", wmt.batch),
        ("imagination.horizon", im.horizon),
        ("imagination.starts", im.starts),
        ("eval.episodes", c.eval.episodes),
    ];
    for (k, v) in positive {
        if v == 0 {
            return Err(Error::config(k, "must be at least 1"));
        }
    }
    if !crate::presets::NAMES.contains(&run.preset.as_str()) {
        return Err(Error::config(
            "run.preset",
            format!(
                "unknown preset `{}` (expected one of: {})",
                run.preset,
                crate::presets::NAMES.join(", ")
            ),
        ));
    }
    if run.total_steps == 0 {
        return Err(Error::config("run.total_steps", "must be at least 1"));
    }
    if !(im.temperature.is_finite() && im.temperature > 0.0) {
        return Err(Error::config("imagination.temperature", "must be > 0"));
    }
    let w = &run.workers;
    for (k, v) in [("timeout_s", w.timeout_s), ("wait_s", w.wait_s)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(Error::config(
                format!("run.workers.{k}"),
                "must be a positive number of seconds",
            ));
        }
    }
    if !(wmt.replay.is_finite() && wmt.replay >= 0.0) {
        return Err(Error::config(
            "world_model_training.replay",
            "must be a number >= 0 (old windows per new window; 0 = none)",
        ));
    }
    if !(0.0..=1.0).contains(&im.done_threshold) {
        return Err(Error::config("imagination.done_threshold", "must be in [0, 1]"));
    }
    Ok(())
}

/// A plugin section: the plugin's name and its own config (every other key of the section).
#[derive(Clone, Debug, PartialEq)]
pub struct PluginSection {
    /// Plugin name.
    pub name: String,
    /// The plugin's config, as JSON.
    pub config: Json,
}

/// A whole run configuration.
#[derive(Clone, Debug, PartialEq)]
pub struct RunConfig {
    /// Host settings: where, how many envs and steps, checkpoints, workers.
    pub run: RunSection,
    /// Phase 0: the world model's pretraining.
    pub pretrain: PretrainSection,
    /// How the world model is trained (pretraining and refits).
    pub world_model_training: WorldModelTrainingSection,
    /// PPO on imagined rollouts.
    pub imagination: ImaginationSection,
    /// Evaluations during training.
    pub eval: EvalSection,
    /// The env.
    pub env: PluginSection,
    /// The policy.
    pub policy: PluginSection,
    /// The world model, if any.
    pub world_model: Option<PluginSection>,
}

/// Names given on the command line, which take precedence over the file.
#[derive(Clone, Debug, Default)]
pub struct Overrides {
    /// `--env`.
    pub env: Option<String>,
    /// `--policy`.
    pub policy: Option<String>,
    /// `--world-model` (`none` removes one set in the file).
    pub world_model: Option<String>,
    /// `--set key=value`, in order.
    pub sets: Vec<String>,
}

const SECTIONS: [&str; 8] = [
    "run",
    "pretrain",
    "world_model_training",
    "imagination",
    "eval",
    "env",
    "policy",
    "world_model",
];

/// Parses host table `key` of `table` (absent: its defaults), errors naming `key.field`.
fn host_section<T: serde::de::DeserializeOwned>(table: &mut toml::Table, key: &str) -> Result<T> {
    let json = toml_to_json(table.remove(key).unwrap_or(toml::Value::Table(Default::default())));
    parse_config(&json).map_err(|e| e.in_section(key))
}

/// An error for a key of `[run]` that moved to a table of its own (see [`MOVED_KEYS`]).
fn moved_key(table: &toml::Table) -> Result<()> {
    let Some(run) = table.get("run").and_then(|r| r.as_table()) else {
        return Ok(());
    };
    for (old, new) in MOVED_KEYS {
        if run.contains_key(old) {
            let (section, key) = new.split_once('.').unwrap_or((new, ""));
            return Err(Error::config(
                format!("run.{old}"),
                format!(
                    "has moved: it is now `{new}` (`{key}` in the `[{section}]` table; `--set {new}=...`); \
                     a run directory written before the move needs its config.toml changed the same way"
                ),
            ));
        }
    }
    Ok(())
}

/// Parses a `--set` value as TOML (numbers, booleans, arrays, quoted strings); anything
/// that is not valid TOML is taken as a plain string.
pub fn parse_value(raw: &str) -> toml::Value {
    match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => t.remove("v").unwrap_or_else(|| toml::Value::String(raw.to_string())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Sets a dotted key (`env.kwargs.render_mode`) in a table, creating tables on the way.
pub fn set_dotted(table: &mut toml::Table, key: &str, value: toml::Value) -> Result<()> {
    let parts: Vec<&str> = key.split('.').collect();
    if parts.iter().any(|p| p.is_empty()) {
        return Err(Error::config(key, "malformed key in --set (use section.key=value)"));
    }
    let mut t = table;
    for (i, p) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = t
            .entry(p.to_string())
            .or_insert_with(|| toml::Value::Table(Default::default()));
        t = entry
            .as_table_mut()
            .ok_or_else(|| Error::config(parts[..=i].join("."), "is not a table, so it cannot have keys"))?;
    }
    t.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

/// Deep-merges `top` over `base` (keys of `top` win; tables merge).
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn toml_to_json(v: toml::Value) -> Json {
    serde_json::to_value(v).unwrap_or(Json::Null)
}

fn plugin_section(table: &mut toml::Table, key: &str, name_override: Option<String>) -> Result<Option<PluginSection>> {
    let section = match table.remove(key) {
        None => toml::Table::new(),
        Some(toml::Value::Table(t)) => t,
        Some(other) => {
            return Err(Error::config(key, format!("must be a table, got {}", other.type_str())));
        }
    };
    let mut section = section;
    let file_name = match section.remove("name") {
        None => None,
        Some(toml::Value::String(s)) => Some(s),
        Some(other) => {
            return Err(Error::config(
                format!("{key}.name"),
                format!("must be a string, got {}", other.type_str()),
            ));
        }
    };
    let Some(name) = name_override.or(file_name) else {
        if section.is_empty() {
            return Ok(None);
        }
        return Err(Error::config(
            format!("{key}.name"),
            "missing: say which plugin these settings are for",
        ));
    };
    Ok(Some(PluginSection {
        name,
        config: toml_to_json(toml::Value::Table(section)),
    }))
}

impl RunConfig {
    /// Builds a config from TOML text (may be empty) and command-line overrides.
    pub fn from_toml_str(text: &str, o: &Overrides) -> Result<Self> {
        let mut table: toml::Table =
            toml::from_str(text).map_err(|e| Error::config("<file>", format!("not valid TOML: {e}")))?;
        for s in &o.sets {
            let (k, v) = s
                .split_once('=')
                .ok_or_else(|| Error::config(s.as_str(), "--set wants key=value"))?;
            set_dotted(&mut table, k.trim(), parse_value(v.trim()))?;
        }
        moved_key(&table)?;
        let presets_on = match table.get("run").and_then(|r| r.get("presets")) {
            None => true,
            Some(toml::Value::Boolean(b)) => *b,
            Some(_) => return Err(Error::config("run.presets", "must be true or false")),
        };
        if presets_on {
            let name = |section: &str, o: &Option<String>| {
                o.clone().or_else(|| {
                    table
                        .get(section)
                        .and_then(|t| t.get("name"))
                        .and_then(|n| n.as_str())
                        .map(String::from)
                })
            };
            let (env, policy) = (name("env", &o.env), name("policy", &o.policy));
            let preset_name = match table.get("run").and_then(|r| r.get("preset")) {
                None => "driving".to_string(),
                Some(toml::Value::String(s)) => s.clone(),
                Some(_) => return Err(Error::config("run.preset", "must be a string")),
            };
            // A `[world_model]` section without a name only sets keys of the preset's.
            let wm_choice = o.world_model.clone().or_else(|| {
                table
                    .get("world_model")
                    .and_then(|w| w.get("name"))
                    .and_then(|n| n.as_str())
                    .map(String::from)
            });
            if let (Some(env), Some(policy)) = (env, policy) {
                let mut base = crate::presets::preset(&env, &policy, wm_choice.as_deref(), &preset_name)?;
                merge(&mut base, table);
                table = base;
            }
        }
        if let Some(k) = table.keys().find(|k| !SECTIONS.contains(&k.as_str())) {
            return Err(Error::config(
                k.as_str(),
                format!("unknown section (expected one of: {})", SECTIONS.join(", ")),
            ));
        }
        let run: RunSection = host_section(&mut table, "run")?;
        let pretrain: PretrainSection = host_section(&mut table, "pretrain")?;
        let world_model_training: WorldModelTrainingSection = host_section(&mut table, "world_model_training")?;
        let imagination: ImaginationSection = host_section(&mut table, "imagination")?;
        let eval: EvalSection = host_section(&mut table, "eval")?;
        let env = plugin_section(&mut table, "env", o.env.clone())?
            .ok_or_else(|| Error::config("env.name", "no env given: pass --env NAME or set [env] name"))?;
        let policy = plugin_section(&mut table, "policy", o.policy.clone())?.ok_or_else(|| {
            Error::config(
                "policy.name",
                "no policy given: pass --policy NAME or set [policy] name",
            )
        })?;
        let wm_override = o.world_model.clone().filter(|n| n != "none");
        let mut world_model = plugin_section(&mut table, "world_model", wm_override)?;
        if o.world_model.as_deref() == Some("none") {
            world_model = None;
        }
        let config = RunConfig {
            run,
            pretrain,
            world_model_training,
            imagination,
            eval,
            env,
            policy,
            world_model,
        };
        validate(&config)?;
        Ok(config)
    }

    /// Reads a TOML file (if given) and applies the overrides.
    pub fn load(path: Option<&Path>, o: &Overrides) -> Result<Self> {
        let text = match path {
            Some(p) => {
                std::fs::read_to_string(p).map_err(|e| Error::Io(format!("cannot read config {}: {e}", p.display())))?
            }
            None => String::new(),
        };
        Self::from_toml_str(&text, o).map_err(|e| match (path, e) {
            (Some(p), Error::Config { key, message }) => Error::config(key, format!("{message} (in {})", p.display())),
            (_, e) => e,
        })
    }

    /// The run name.
    pub fn run_name(&self) -> String {
        self.run.name.clone().unwrap_or_else(|| {
            format!(
                "{}-{}-s{}",
                self.env.name.replace([':', '/'], "_"),
                self.policy.name,
                self.run.seed
            )
        })
    }

    /// The config as TOML, every plugin section replaced by its resolved form.
    pub fn to_toml(&self) -> Result<String> {
        let mut root = toml::Table::new();
        let table = |v: Result<toml::Value, toml::ser::Error>| v.map_err(|e| Error::other(e.to_string()));
        root.insert("run".into(), table(toml::Value::try_from(&self.run))?);
        root.insert("pretrain".into(), table(toml::Value::try_from(&self.pretrain))?);
        root.insert(
            "world_model_training".into(),
            table(toml::Value::try_from(&self.world_model_training))?,
        );
        root.insert("imagination".into(), table(toml::Value::try_from(&self.imagination))?);
        root.insert("eval".into(), table(toml::Value::try_from(&self.eval))?);
        let mut put = |key: &str, s: &PluginSection| -> Result<()> {
            let mut t = toml::Table::new();
            t.insert("name".into(), toml::Value::String(s.name.clone()));
            if let Json::Object(m) = strip_nulls(s.config.clone()) {
                for (k, v) in m {
                    t.insert(
                        k,
                        toml::Value::try_from(v).map_err(|e| {
                            Error::other(format!("config of `{}` cannot be written as TOML: {e}", s.name))
                        })?,
                    );
                }
            }
            root.insert(key.into(), toml::Value::Table(t));
            Ok(())
        };
        put("env", &self.env)?;
        put("policy", &self.policy)?;
        if let Some(w) = &self.world_model {
            put("world_model", w)?;
        }
        toml::to_string_pretty(&root).map_err(|e| Error::other(e.to_string()))
    }
}

fn strip_nulls(v: Json) -> Json {
    match v {
        Json::Object(m) => Json::Object(
            m.into_iter()
                .filter(|(_, v)| !v.is_null())
                .map(|(k, v)| (k, strip_nulls(v)))
                .collect(),
        ),
        Json::Array(a) => Json::Array(a.into_iter().map(strip_nulls).collect()),
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names(env: &str, policy: &str) -> Overrides {
        Overrides {
            env: Some(env.into()),
            policy: Some(policy.into()),
            ..Default::default()
        }
    }

    #[test]
    fn defaults_and_overrides() {
        let mut o = names("reach", "random");
        o.sets = vec![
            "run.seed=7".into(),
            "env.discrete=true".into(),
            "env.kwargs.mode=fast".into(),
        ];
        let c = RunConfig::from_toml_str("[run]\nnum_envs = 2\n", &o).unwrap();
        assert_eq!(c.run.seed, 7);
        assert_eq!(c.run.num_envs, 2);
        assert_eq!(c.run.rollout_steps, 128);
        assert_eq!(
            c.env.config,
            serde_json::json!({"discrete": true, "kwargs": {"mode": "fast"}})
        );
        assert_eq!(c.run_name(), "reach-random-s7");
    }

    #[test]
    fn unknown_keys_and_wrong_types_name_the_key() {
        let e = RunConfig::from_toml_str("[run]\nseeed = 1\n", &names("reach", "random")).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "run.seeed"), "{e}");
        let e = RunConfig::from_toml_str("[run]\nseed = \"one\"\n", &names("reach", "random")).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "run.seed"), "{e}");
        let e = RunConfig::from_toml_str("[trainer]\nx = 1\n", &names("reach", "random")).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "trainer"), "{e}");
        let e = RunConfig::from_toml_str("", &Overrides::default()).unwrap_err();
        assert!(e.to_string().contains("--env"), "{e}");
        let e = RunConfig::from_toml_str("[run]\nnum_envs = 0\n", &names("reach", "random")).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "run.num_envs"), "{e}");
    }

    /// Every key that left `[run]` is an error naming its new place, in a file and in
    /// `--set`; the new key works.
    #[test]
    fn moved_keys_name_their_new_place() {
        for (old, new) in MOVED_KEYS {
            let mut o = names("reach", "random");
            o.sets = vec![format!("run.{old}=1")];
            let e = RunConfig::from_toml_str("", &o).unwrap_err();
            assert!(
                matches!(&e, Error::Config { key, .. } if *key == format!("run.{old}")) && e.to_string().contains(new),
                "{e}"
            );
            let (section, key) = new.split_once('.').unwrap();
            let e = RunConfig::from_toml_str(&format!("[run]\n{old} = 1\n"), &names("reach", "random")).unwrap_err();
            assert!(e.to_string().contains(&format!("[{section}]")), "{e}");
            let _ = key;
        }
        let mut o = names("reach", "random");
        o.sets = vec![
            "pretrain.episodes=3".into(),
            "world_model_training.every=2".into(),
            "imagination.enabled=true".into(),
            "eval.every=4".into(),
        ];
        let c = RunConfig::from_toml_str("", &o).unwrap();
        assert_eq!(
            (
                c.pretrain.episodes,
                c.world_model_training.every,
                c.imagination.enabled,
                c.eval.every
            ),
            (3, 2, true, 4)
        );
        let e = RunConfig::from_toml_str("[eval]\nevry = 1\n", &names("reach", "random")).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "eval.evry"), "{e}");
        let e = RunConfig::from_toml_str("[imagination]\nhorizon = 0\n", &names("reach", "random")).unwrap_err();
        assert!(
            matches!(&e, Error::Config { key, .. } if key == "imagination.horizon"),
            "{e}"
        );
    }

    #[test]
    fn toml_round_trip() {
        let mut o = names("reach", "random");
        o.world_model = Some("linear".into());
        let c = RunConfig::from_toml_str("[env]\npixel_size = 16\n", &o).unwrap();
        let text = c.to_toml().unwrap();
        let back = RunConfig::from_toml_str(&text, &Overrides::default()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn set_values_are_typed() {
        assert_eq!(parse_value("3"), toml::Value::Integer(3));
        assert_eq!(parse_value("true"), toml::Value::Boolean(true));
        assert_eq!(parse_value("hello"), toml::Value::String("hello".into()));
        assert_eq!(parse_value("\"3\""), toml::Value::String("3".into()));
    }
}
