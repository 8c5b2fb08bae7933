//! Plugin descriptors: what an env, policy or world model plugin tells the host about itself.
//!
//! A Rust plugin crate exposes a `pub const PLUGINS: &[StaticPlugin]`. The `wmrun` binary links
//! the in-tree ones in directly; the same list, passed to `wm_abi::export_plugins!` in a
//! `cdylib` crate, becomes a shared library any host can load. Either way the host sees the
//! same names, configs and behaviour.

use crate::env::Env;
use crate::policy::{Policy, PolicyContext};
use crate::world_model::{WorldModel, WorldModelContext};
use crate::{Error, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// Configs and specs cross interfaces as JSON values.
pub type Json = serde_json::Value;

/// The three kinds of plugin.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PluginKind {
    /// An environment.
    Env,
    /// A policy (learner).
    Policy,
    /// A world model.
    WorldModel,
}

impl PluginKind {
    /// The C ABI code (`WMRUN_KIND_*`).
    pub fn code(self) -> u32 {
        match self {
            PluginKind::Env => 1,
            PluginKind::Policy => 2,
            PluginKind::WorldModel => 3,
        }
    }

    /// Inverse of [`PluginKind::code`].
    pub fn from_code(code: u32) -> Option<Self> {
        match code {
            1 => Some(PluginKind::Env),
            2 => Some(PluginKind::Policy),
            3 => Some(PluginKind::WorldModel),
            _ => None,
        }
    }

    /// `env`, `policy` or `world-model`.
    pub fn name(self) -> &'static str {
        match self {
            PluginKind::Env => "env",
            PluginKind::Policy => "policy",
            PluginKind::WorldModel => "world-model",
        }
    }
}

impl std::fmt::Display for PluginKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Creates an env from its config.
pub type EnvFactory = fn(config: &Json) -> Result<Box<dyn Env>>;
/// Creates a policy from its config and the spaces it must serve.
pub type PolicyFactory = fn(config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>>;
/// Creates a world model from its config and the env's spaces.
pub type WorldModelFactory = fn(config: &Json, context: &WorldModelContext) -> Result<Box<dyn WorldModel>>;

/// A constructor of one kind of plugin.
#[derive(Clone, Copy)]
pub enum Factory {
    /// An env plugin.
    Env(EnvFactory),
    /// A policy plugin.
    Policy(PolicyFactory),
    /// A world-model plugin.
    WorldModel(WorldModelFactory),
}

impl Factory {
    /// The kind it builds.
    pub fn kind(&self) -> PluginKind {
        match self {
            Factory::Env(_) => PluginKind::Env,
            Factory::Policy(_) => PluginKind::Policy,
            Factory::WorldModel(_) => PluginKind::WorldModel,
        }
    }
}

/// A plugin as a Rust crate declares it.
#[derive(Clone, Copy)]
pub struct StaticPlugin {
    /// Unique name users type (`reach`, `random`, `carracing`).
    pub name: &'static str,
    /// Version (usually `env!("CARGO_PKG_VERSION")`).
    pub version: &'static str,
    /// One line for `wmrun plugins`.
    pub description: &'static str,
    /// The constructor.
    pub factory: Factory,
    /// Validates a config and returns it with every default filled in (see [`resolve_config`]).
    pub resolve_config: fn(&Json) -> Result<Json>,
}

/// Parses a plugin config into `T`. `null` counts as `{}` (all defaults). Unknown keys and
/// wrong types are [`Error::Config`] errors naming the key's dotted path, provided `T` uses
/// `#[serde(deny_unknown_fields)]`.
pub fn parse_config<T: DeserializeOwned>(config: &Json) -> Result<T> {
    let value = if config.is_null() {
        Json::Object(Default::default())
    } else {
        config.clone()
    };
    serde_path_to_error::deserialize(value).map_err(|e| {
        let path = e.path().to_string();
        let key = if path == "." || path.is_empty() {
            "<root>".to_string()
        } else {
            path
        };
        Error::config(key, e.into_inner().to_string())
    })
}

/// Parses a config into `T` and serialises it back: the config with all defaults, as written
/// into a run directory.
pub fn resolve_config<T: DeserializeOwned + Serialize>(config: &Json) -> Result<Json> {
    let parsed: T = parse_config(config)?;
    Ok(serde_json::to_value(parsed)?)
}

/// A `resolve_config` for plugins that take no config at all: accepts only `null` or `{}`.
pub fn no_config(config: &Json) -> Result<Json> {
    match config {
        Json::Null => Ok(Json::Object(Default::default())),
        Json::Object(m) if m.is_empty() => Ok(config.clone()),
        Json::Object(m) => Err(Error::config(
            m.keys().next().cloned().unwrap_or_default(),
            "unknown key: this plugin takes no config",
        )),
        other => Err(Error::config("<root>", format!("expected a table, got {other}"))),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, Deserialize, Serialize)]
    #[serde(deny_unknown_fields)]
    struct Cfg {
        #[serde(default = "three")]
        size: u32,
        #[serde(default)]
        inner: Inner,
    }
    #[derive(Debug, Default, Deserialize, Serialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        #[serde(default)]
        rate: f64,
    }
    fn three() -> u32 {
        3
    }

    #[test]
    fn config_errors_name_the_key() {
        let e = parse_config::<Cfg>(&serde_json::json!({"sise": 2})).unwrap_err();
        assert!(
            matches!(&e, Error::Config { key, message } if key == "sise" && message.contains("unknown field")),
            "{e}"
        );
        let e = parse_config::<Cfg>(&serde_json::json!({"inner": {"rate": "fast"}})).unwrap_err();
        assert!(matches!(&e, Error::Config { key, .. } if key == "inner.rate"), "{e}");
    }

    #[test]
    fn resolve_fills_defaults() {
        let v = resolve_config::<Cfg>(&Json::Null).unwrap();
        assert_eq!(v, serde_json::json!({"size": 3, "inner": {"rate": 0.0}}));
    }

    #[test]
    fn no_config_rejects_keys() {
        assert!(no_config(&Json::Null).is_ok());
        assert!(matches!(no_config(&serde_json::json!({"x": 1})), Err(Error::Config { key, .. }) if key == "x"));
    }
}
