//! # gym: gymnasium envs inside wmrun
//!
//! The env family `gym:` runs any [gymnasium](https://gymnasium.farama.org) env (and
//! highway-env's) in an embedded Python interpreter: `wmrun --env gym:CartPole-v1`,
//! `--env gym:CarRacing-v3`, `--env gym:highway-fast-v0`. The part after `gym:` reaches the
//! plugin as the config key `id` (the registry's family lookup). `docs/GYM.md` is the user's
//! guide.
//!
//! - Spaces: `Box` (u8, f32 for any float, i64 for other integers), `Discrete` (with its
//!   start), `MultiDiscrete`; `Dict` and `Tuple` observations are flattened into one `f32`
//!   `Box` (layout in [`space`]). Anything else is an error naming the space.
//! - Observations are copied from the numpy array's buffer into the host's (cast where the
//!   dtypes differ); actions become numpy arrays of the env's dtype (a Python `int` for
//!   `Discrete`). Seeds go to `reset(seed=...)`.
//! - Python exceptions become [`wm_core::Error::Other`] carrying the formatted traceback; an
//!   unknown id lists close matches; a missing module names the pip package that provides it.
//! - The GIL is held only while Python runs (see [`env`]). Which Python environment is used:
//!   [`python`].

#![warn(missing_docs)]

pub mod env;
pub mod python;
pub mod space;

pub use env::GymEnv;

use serde::{Deserialize, Serialize};
use std::path::PathBuf;
use wm_core::plugin::{Factory, Json, parse_config};
use wm_core::{Env, Info, Result, StaticPlugin};

/// Configuration of a `gym:` env (TOML section `[env]`, with `name = "gym:ID"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GymConfig {
    /// The gymnasium id (`CartPole-v1`), filled in by the registry from `gym:ID`. Ids of your
    /// own modules can be written `module:Id-v0` (gymnasium imports the module first).
    /// Required.
    pub id: String,
    /// Keyword arguments of `gymnasium.make` (`max_episode_steps`, `continuous`, ...).
    /// Default empty.
    pub kwargs: Info,
    /// highway-env configuration: when not empty, `env.unwrapped.configure(config)` runs, then
    /// `reset()`, before the spaces are read. Default empty.
    pub config: Info,
    /// The Python environment to use: a Python executable, a venv or a prefix whose
    /// site-packages go on `sys.path`. The `WMRUN_PYTHON` environment variable overrides it;
    /// without either, a `.venv` is looked for (see [`python`]). Default unset.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub python: Option<PathBuf>,
    /// Directories put at the front of `sys.path` before making the env (for modules of your
    /// own). Default empty.
    pub sys_path: Vec<PathBuf>,
    /// Whether the env promises bit-identical episodes for the same seed and actions. Default:
    /// true only for the ids known to be (see [`known_deterministic`]); highway-env is not
    /// declared deterministic.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub deterministic: Option<bool>,
    /// Seed of the first reset when the host gives none. Default 0.
    pub seed: u64,
    /// Make the env with `render_mode = "rgb_array"` (unless `kwargs` sets a render mode) so
    /// that `render()` works. Default true.
    pub render: bool,
}

impl Default for GymConfig {
    fn default() -> Self {
        GymConfig {
            id: String::new(),
            kwargs: Info::new(),
            config: Info::new(),
            python: None,
            sys_path: Vec::new(),
            deterministic: None,
            seed: 0,
            render: true,
        }
    }
}

/// Gymnasium envs known to give bit-identical episodes for the same seed and actions (each is
/// checked by this crate's tests): the classic-control envs, the toy-text envs but CliffWalking (which has no randomness, so seeds change nothing), `CarRacing`
/// and `LunarLander`, by name without the version (`CartPole` for `CartPole-v1`).
pub const KNOWN_DETERMINISTIC: &[&str] = &[
    "CartPole",
    "MountainCar",
    "MountainCarContinuous",
    "Acrobot",
    "Pendulum",
    "CarRacing",
    "LunarLander",
    "FrozenLake",
    "FrozenLake8x8",
    "Taxi",
    "Blackjack",
];

/// True when the gymnasium `id` is in [`KNOWN_DETERMINISTIC`] (a `module:` prefix and the
/// `-vN` suffix are ignored).
pub fn known_deterministic(id: &str) -> bool {
    let name = id.rsplit(':').next().unwrap_or(id);
    let name = name.rsplit_once("-v").map_or(name, |(n, _)| n);
    KNOWN_DETERMINISTIC.contains(&name)
}

fn make(config: &Json) -> Result<Box<dyn Env>> {
    let cfg: GymConfig = parse_config(config)?;
    Ok(Box::new(GymEnv::new(&cfg)?))
}

/// Validates a config and fills in its defaults, `deterministic` included.
pub fn resolve(config: &Json) -> Result<Json> {
    let mut cfg: GymConfig = parse_config(config)?;
    cfg.deterministic = Some(cfg.deterministic.unwrap_or_else(|| known_deterministic(&cfg.id)));
    Ok(serde_json::to_value(cfg)?)
}

/// The plugins of this crate: the `gym:` env family.
pub const PLUGINS: &[StaticPlugin] = &[StaticPlugin {
    name: "gym:",
    version: env!("CARGO_PKG_VERSION"),
    description: "any gymnasium / highway-env env through embedded Python: gym:CartPole-v1, gym:CarRacing-v3, gym:highway-fast-v0",
    factory: Factory::Env(make),
    resolve_config: resolve,
}];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn determinism_defaults_by_id() {
        assert!(known_deterministic("CartPole-v1"));
        assert!(known_deterministic("CarRacing-v3"));
        assert!(known_deterministic("gymnasium.envs.classic_control:Pendulum-v1"));
        assert!(!known_deterministic("highway-fast-v0"));
        assert!(!known_deterministic("CartPoleX-v1"));
    }

    #[test]
    fn config_keys_are_checked_and_resolved() {
        let v = resolve(&serde_json::json!({"id": "highway-fast-v0", "config": {"lanes_count": 3}})).unwrap();
        assert_eq!(v["deterministic"], Json::Bool(false));
        assert_eq!(v["render"], Json::Bool(true));
        assert!(v.get("python").is_none(), "{v}");
        let e = resolve(&serde_json::json!({"id": "CartPole-v1", "kwrags": {}})).unwrap_err();
        assert!(
            matches!(&e, wm_core::Error::Config { key, .. } if key == "kwrags"),
            "{e}"
        );
        let e = make(&Json::Null).err().unwrap();
        assert!(matches!(&e, wm_core::Error::Config { key, .. } if key == "id"), "{e}");
    }
}
