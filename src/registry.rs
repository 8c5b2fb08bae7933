//! The plugin registry: built-in plugins (linked in) and plugins loaded from libraries
//! (`--plugin PATH`, `WMRUN_PLUGIN_PATH`), looked up by kind and name the same way.
//!
//! **The gym bridge** (`gym:` envs, gymnasium through embedded Python) is not linked into the
//! default binary, so `wmrun` starts on a machine without libpython: its library,
//! `libwm_env_gym_cdylib.so` (`cargo build --release -p wm-env-gym-cdylib`), is found at
//! start-up ([`gym_bridge_path`]) but only opened when a `gym:` env is first asked for, and a
//! bridge that is missing or cannot load is an error naming what to build or install. The
//! `python` feature links it in instead.

use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use wm_abi::PluginHandle;
use wm_core::plugin::{Factory, Json};
use wm_core::{Env, Error, PluginKind, Policy, PolicyContext, Result, StaticPlugin, WorldModel, WorldModelContext};

/// Every plugin the `wmrun` binary links in.
pub fn builtin_plugins() -> Vec<&'static StaticPlugin> {
    let lists: Vec<&'static [StaticPlugin]> = vec![
        wm_env_reach::PLUGINS,
        wm_env_carracing::PLUGINS,
        wm_policy_random::PLUGINS,
        wm_linear_wm::PLUGINS,
        wm_vae_mdnrnn::PLUGINS,
        wm_ppo::PLUGINS,
    ];
    lists
        .into_iter()
        .chain(python_plugins())
        .chain(zenoh_plugins())
        .flatten()
        .collect()
}

/// The `zenoh:` env family (simulators over zenoh), with the `zenoh` feature.
#[cfg(feature = "zenoh")]
fn zenoh_plugins() -> Option<&'static [StaticPlugin]> {
    Some(wm_env_zenoh::PLUGINS)
}

/// Without the `zenoh` feature there is no `zenoh:` family.
#[cfg(not(feature = "zenoh"))]
fn zenoh_plugins() -> Option<&'static [StaticPlugin]> {
    None
}

/// The `gym:` env family (gymnasium through embedded Python), with the `python` feature.
#[cfg(feature = "python")]
fn python_plugins() -> Option<&'static [StaticPlugin]> {
    Some(wm_env_gym::PLUGINS)
}

/// Without the `python` feature there is no `gym:` family (see [`Registry::find`]'s error).
#[cfg(not(feature = "python"))]
fn python_plugins() -> Option<&'static [StaticPlugin]> {
    None
}

/// Where a plugin came from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Origin {
    /// Linked into the binary.
    BuiltIn,
    /// Loaded from a shared library.
    Path(PathBuf),
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Origin::BuiltIn => f.write_str("built-in"),
            Origin::Path(p) => write!(f, "{}", p.display()),
        }
    }
}

#[derive(Clone)]
enum Source {
    Static(&'static StaticPlugin),
    Dynamic(PluginHandle),
    /// A library opened on first use (the gym bridge).
    Deferred(Arc<Deferred>),
    /// The `dream:` family, holding the registry it builds base envs and world models from.
    Dream(Box<Registry>),
}

/// One registered plugin.
#[derive(Clone)]
pub struct Entry {
    /// Kind.
    pub kind: PluginKind,
    /// Name.
    pub name: String,
    /// Version.
    pub version: String,
    /// Description.
    pub description: String,
    /// Built-in or the library path.
    pub origin: Origin,
    source: Source,
}

impl std::fmt::Debug for Entry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Entry")
            .field("kind", &self.kind)
            .field("name", &self.name)
            .field("version", &self.version)
            .field("origin", &self.origin)
            .finish()
    }
}

/// A plugin in a library that is opened the first time it is used (clones share it).
struct Deferred {
    path: PathBuf,
    kind: PluginKind,
    name: String,
    /// What to do when the library cannot be opened.
    remedy: &'static str,
    handle: OnceLock<std::result::Result<PluginHandle, String>>,
}

impl Deferred {
    fn handle(&self) -> Result<&PluginHandle> {
        let opened = self.handle.get_or_init(|| {
            let handles = wm_abi::load_library(&self.path).map_err(|e| e.to_string())?;
            handles
                .into_iter()
                .find(|h| h.kind == self.kind && h.name == self.name)
                .ok_or_else(|| format!("it has no {} plugin called `{}`", self.kind, self.name))
        });
        opened.as_ref().map_err(|e| {
            Error::Load(format!(
                "cannot open the `{}` plugin library {}: {e}. {}",
                self.name,
                self.path.display(),
                self.remedy
            ))
        })
    }
}

/// The gym bridge's library file name.
pub const GYM_BRIDGE_LIBRARY: &str = if cfg!(target_os = "macos") {
    "libwm_env_gym_cdylib.dylib"
} else {
    "libwm_env_gym_cdylib.so"
};

/// The environment variable naming the gym bridge library, where it is not beside `wmrun`.
pub const GYM_BRIDGE_VAR: &str = "WMRUN_GYM_BRIDGE";

const GYM_BRIDGE_BUILD: &str = "Build it with `cargo build --release -p wm-env-gym-cdylib` (needs Python 3 with its \
     shared libpython; docs/GYM.md), against the Python you run it with";

/// Where the gym bridge library is: `$WMRUN_GYM_BRIDGE` if set (whether or not the file
/// exists, so a wrong path is reported), else [`GYM_BRIDGE_LIBRARY`] beside the executable,
/// one directory up (cargo's `target/<profile>/deps` test binaries) or in `../lib/wmrun/`.
pub fn gym_bridge_path() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os(GYM_BRIDGE_VAR).filter(|p| !p.is_empty()) {
        return Some(PathBuf::from(p));
    }
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?;
    [
        dir.join(GYM_BRIDGE_LIBRARY),
        dir.join("..").join(GYM_BRIDGE_LIBRARY),
        dir.join("../lib/wmrun").join(GYM_BRIDGE_LIBRARY),
    ]
    .into_iter()
    .find(|p| p.is_file())
}

impl Entry {
    /// Validates a config and fills in its defaults.
    pub fn resolve_config(&self, config: &Json) -> Result<Json> {
        match &self.source {
            Source::Static(p) => (p.resolve_config)(config),
            Source::Dynamic(h) => h.resolve_config(config),
            Source::Deferred(d) => d.handle()?.resolve_config(config),
            Source::Dream(_) => wm_core::plugin::resolve_config::<crate::dream::DreamConfig>(config),
        }
    }

    /// Creates an env (the entry must be an env plugin).
    pub fn make_env(&self, config: &Json) -> Result<Box<dyn Env>> {
        match &self.source {
            Source::Static(StaticPlugin {
                factory: Factory::Env(f),
                ..
            }) => f(config),
            Source::Dynamic(h) => h.create_env(config),
            Source::Deferred(d) => d.handle()?.create_env(config),
            Source::Dream(r) => {
                let cfg = crate::dream::DreamConfig::parse(config)?;
                let (entry, base_cfg) = r
                    .lookup(PluginKind::Env, &cfg.id, &cfg.base)
                    .map_err(|e| e.in_section("base"))?;
                let base = entry.make_env(&base_cfg).map_err(|e| e.in_section("base"))?;
                let (wm, wm_cfg) = r
                    .lookup(PluginKind::WorldModel, &cfg.world_model, &cfg.world_model_config)
                    .map_err(|e| e.in_section("world_model_config"))?;
                let dream = crate::dream::DreamEnv::new(cfg, base, |ctx| {
                    wm.make_world_model(&wm_cfg, ctx)
                        .map_err(|e| e.in_section("world_model_config"))
                })?;
                Ok(Box::new(dream))
            }
            Source::Static(_) => Err(self.wrong_kind(PluginKind::Env)),
        }
    }

    /// Creates a policy.
    pub fn make_policy(&self, config: &Json, context: &PolicyContext) -> Result<Box<dyn Policy>> {
        match &self.source {
            // Built-in plugins run in this process: a panic in one is fenced into an error.
            // (A library's plugins catch their own at the C ABI.)
            Source::Static(StaticPlugin {
                factory: Factory::Policy(f),
                ..
            }) => wm_core::fence::FencedPolicy::make(&self.name, || f(config, context)),
            Source::Dynamic(h) => h.create_policy(config, context),
            Source::Deferred(d) => d.handle()?.create_policy(config, context),
            Source::Static(_) | Source::Dream(_) => Err(self.wrong_kind(PluginKind::Policy)),
        }
    }

    /// Creates a world model.
    pub fn make_world_model(&self, config: &Json, context: &WorldModelContext) -> Result<Box<dyn WorldModel>> {
        match &self.source {
            Source::Static(StaticPlugin {
                factory: Factory::WorldModel(f),
                ..
            }) => wm_core::fence::FencedWorldModel::make(&self.name, || f(config, context)),
            Source::Dynamic(h) => h.create_world_model(config, context),
            Source::Deferred(d) => d.handle()?.create_world_model(config, context),
            Source::Static(_) | Source::Dream(_) => Err(self.wrong_kind(PluginKind::WorldModel)),
        }
    }

    fn wrong_kind(&self, want: PluginKind) -> Error {
        Error::other(format!(
            "`{}` is a {} plugin, not a {want} plugin",
            self.name, self.kind
        ))
    }
}

/// All known plugins.
#[derive(Clone, Default)]
pub struct Registry {
    entries: Vec<Entry>,
}

/// The environment variable naming plugin directories or files (`:`-separated).
pub const PLUGIN_PATH_VAR: &str = "WMRUN_PLUGIN_PATH";

impl Registry {
    /// The built-in plugins only.
    pub fn builtin() -> Self {
        let mut r = Registry::default();
        for p in builtin_plugins() {
            r.entries.push(Entry {
                kind: p.factory.kind(),
                name: p.name.to_string(),
                version: p.version.to_string(),
                description: p.description.to_string(),
                origin: Origin::BuiltIn,
                source: Source::Static(p),
            });
        }
        if cfg!(not(feature = "python"))
            && let Some(path) = gym_bridge_path()
        {
            r.entries.push(Entry {
                kind: PluginKind::Env,
                name: "gym:".into(),
                version: env!("CARGO_PKG_VERSION").into(),
                description: "gymnasium envs through embedded Python (the gym bridge, opened on first use)".into(),
                origin: Origin::Path(path.clone()),
                source: Source::Deferred(Arc::new(Deferred {
                    path,
                    kind: PluginKind::Env,
                    name: "gym:".into(),
                    remedy: GYM_BRIDGE_BUILD,
                    handle: OnceLock::new(),
                })),
            });
        }
        r.refresh_dream();
        r
    }

    /// Built-ins, then every library in `WMRUN_PLUGIN_PATH`, then each `--plugin` path.
    pub fn with_plugins(paths: &[PathBuf]) -> Result<Self> {
        let mut r = Self::builtin();
        if let Some(var) = std::env::var_os(PLUGIN_PATH_VAR) {
            for dir in std::env::split_paths(&var).filter(|p| !p.as_os_str().is_empty()) {
                r.load_path(&dir)
                    .map_err(|e| Error::Load(format!("{e} (from {PLUGIN_PATH_VAR})")))?;
            }
        }
        for p in paths {
            r.load_library(p)?;
        }
        Ok(r)
    }

    /// Loads one library, or every `*.so` in a directory.
    pub fn load_path(&mut self, path: &Path) -> Result<Vec<Entry>> {
        if path.is_dir() {
            let mut libs: Vec<PathBuf> = std::fs::read_dir(path)
                .map_err(|e| Error::Load(format!("cannot read plugin directory {}: {e}", path.display())))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "so" || x == "dylib"))
                .collect();
            libs.sort();
            let mut all = Vec::new();
            for lib in libs {
                all.extend(self.load_library(&lib)?);
            }
            Ok(all)
        } else {
            self.load_library(path)
        }
    }

    /// Loads one library and registers its plugins; a name already registered for the same
    /// kind is an error naming both origins.
    pub fn load_library(&mut self, path: &Path) -> Result<Vec<Entry>> {
        let handles = wm_abi::load_library(path)?;
        let mut added = Vec::new();
        for h in handles {
            // A library named explicitly takes the place of a bridge found beside wmrun.
            self.entries
                .retain(|e| !(matches!(e.source, Source::Deferred(_)) && e.kind == h.kind && e.name == h.name));
            if let Some(prev) = self.entries.iter().find(|e| e.kind == h.kind && e.name == h.name) {
                return Err(Error::Load(format!(
                    "duplicate {} plugin name `{}`: provided by {} and by {}; remove one of them or rename the plugin",
                    h.kind,
                    h.name,
                    prev.origin,
                    path.display()
                )));
            }
            let e = Entry {
                kind: h.kind,
                name: h.name.clone(),
                version: h.version.clone(),
                description: h.description.clone(),
                origin: Origin::Path(path.to_path_buf()),
                source: Source::Dynamic(h),
            };
            self.entries.push(e.clone());
            added.push(e);
        }
        self.refresh_dream();
        Ok(added)
    }

    /// (Re)registers the `dream:` env family last, over a snapshot of every other plugin, so a
    /// dream can be made of any env and any world model known at that point.
    fn refresh_dream(&mut self) {
        self.entries.retain(|e| !matches!(e.source, Source::Dream(_)));
        let snapshot = Box::new(self.clone());
        self.entries.push(Entry {
            kind: PluginKind::Env,
            name: "dream:".into(),
            version: env!("CARGO_PKG_VERSION").into(),
            description: "a world model as an env: dream:<env> steps in latent space".into(),
            origin: Origin::BuiltIn,
            source: Source::Dream(snapshot),
        });
    }

    /// Every entry, built-ins first.
    pub fn entries(&self) -> &[Entry] {
        &self.entries
    }

    /// The plugin of `kind` called `name`, or an error listing the available names.
    pub fn find(&self, kind: PluginKind, name: &str) -> Result<&Entry> {
        if let Some(e) = self.entries.iter().find(|e| e.kind == kind && e.name == name) {
            return Ok(e);
        }
        if let Some((prefix, _)) = name.split_once(':')
            && let Some(e) = self
                .entries
                .iter()
                .find(|e| e.kind == kind && e.name.strip_suffix(':') == Some(prefix))
        {
            return Ok(e);
        }
        if cfg!(not(feature = "python")) && kind == PluginKind::Env && name.starts_with("gym:") {
            let beside = std::env::current_exe()
                .ok()
                .and_then(|e| e.parent().map(|d| d.display().to_string()))
                .unwrap_or_else(|| "the directory of wmrun".into());
            return Err(Error::Load(format!(
                "`{name}` is a gymnasium env, served by the gym bridge library {GYM_BRIDGE_LIBRARY}, which is not \
                 beside wmrun ({beside}). {GYM_BRIDGE_BUILD}; it is then found in target/release/, or name it with \
                 {GYM_BRIDGE_VAR}=PATH or --plugin PATH."
            )));
        }
        if cfg!(not(feature = "zenoh")) && kind == PluginKind::Env && name.starts_with("zenoh:") {
            return Err(Error::other(format!(
                "`{name}` is a simulator over zenoh, but this wmrun was built without the `zenoh` feature (on by \
                 default): rebuild with `cargo build --release --features zenoh`"
            )));
        }
        let names: Vec<&str> = self
            .entries
            .iter()
            .filter(|e| e.kind == kind)
            .map(|e| e.name.as_str())
            .collect();
        let close: Vec<&str> = names.iter().copied().filter(|n| similar(n, name)).collect();
        let hint = if close.is_empty() {
            String::new()
        } else {
            format!(" Did you mean {}?", close.join(" or "))
        };
        Err(Error::other(format!(
            "no {kind} plugin called `{name}`.{hint} Available: {}. Load more with --plugin PATH or {PLUGIN_PATH_VAR}.",
            names.join(", ")
        )))
    }

    /// The plugin of `kind` for a user-facing `name`, and its config for that name.
    ///
    /// A *family* plugin is registered under a name ending in `:` (`gym:`) and serves every
    /// name with that prefix (`gym:CarRacing-v3`); the part after the colon reaches the plugin
    /// as the config key `id`. A config that already has another `id` is an error.
    pub fn lookup(&self, kind: PluginKind, name: &str, config: &Json) -> Result<(&Entry, Json)> {
        let e = self.find(kind, name)?;
        if !e.name.ends_with(':') {
            return Ok((e, config.clone()));
        }
        let id = &name[e.name.len()..];
        if id.is_empty() {
            return Err(Error::config(
                "name",
                format!("`{name}` needs a name after the colon, e.g. {}SOMETHING", e.name),
            ));
        }
        let mut map = match config {
            Json::Null => serde_json::Map::new(),
            Json::Object(m) => m.clone(),
            other => return Err(Error::config("<root>", format!("expected a table, got {other}"))),
        };
        match map.get("id") {
            Some(Json::String(existing)) if existing != id => {
                return Err(Error::config(
                    "id",
                    format!("is `{existing}` but the plugin name `{name}` says `{id}`"),
                ));
            }
            _ => {
                map.insert("id".into(), Json::String(id.to_string()));
            }
        }
        Ok((e, Json::Object(map)))
    }

    /// Every entry called `name`, whatever its kind.
    pub fn find_any(&self, name: &str) -> Vec<&Entry> {
        self.entries.iter().filter(|e| e.name == name).collect()
    }
}

/// True when `a` and `b` are within a small edit distance or one contains the other.
pub fn similar(a: &str, b: &str) -> bool {
    let (a, b) = (a.to_lowercase(), b.to_lowercase());
    if a.contains(&b) || b.contains(&a) {
        return true;
    }
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for i in 1..=a.len() {
        let mut cur = vec![i; b.len() + 1];
        for j in 1..=b.len() {
            cur[j] = (prev[j] + 1)
                .min(cur[j - 1] + 1)
                .min(prev[j - 1] + (a[i - 1] != b[j - 1]) as usize);
        }
        prev = cur;
    }
    prev[b.len()] <= 2.max(a.len().min(b.len()) / 4)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtins_resolve_by_kind_and_name() {
        let r = Registry::builtin();
        assert!(r.find(PluginKind::Env, "reach").is_ok());
        assert!(r.find(PluginKind::Policy, "random").is_ok());
        assert!(r.find(PluginKind::WorldModel, "linear").is_ok());
        let e = r.find(PluginKind::Env, "reech").err().unwrap().to_string();
        assert!(e.contains("Did you mean reach"), "{e}");
        assert!(r.find(PluginKind::Policy, "reach").is_err());
    }

    #[test]
    fn family_plugins_serve_every_prefixed_name() {
        let mut r = Registry::builtin();
        let mut family = r.entries[0].clone();
        family.name = "fam:".into();
        r.entries.push(family);
        let (e, cfg) = r
            .lookup(PluginKind::Env, "fam:Thing-v1", &serde_json::json!({"x": 1}))
            .unwrap();
        assert_eq!(e.name, "fam:");
        assert_eq!(cfg, serde_json::json!({"x": 1, "id": "Thing-v1"}));
        assert!(r.lookup(PluginKind::Env, "fam:", &Json::Null).is_err());
        assert!(
            r.lookup(PluginKind::Env, "fam:A", &serde_json::json!({"id": "B"}))
                .is_err()
        );
        let (e, cfg) = r.lookup(PluginKind::Env, "reach", &Json::Null).unwrap();
        assert_eq!((e.name.as_str(), cfg), ("reach", Json::Null));
    }

    #[test]
    fn gym_names_reach_the_python_family_or_say_how_to_get_it() {
        let r = Registry::builtin();
        let found = r.lookup(PluginKind::Env, "gym:CartPole-v1", &Json::Null);
        if cfg!(feature = "python") || gym_bridge_path().is_some() {
            let (e, cfg) = found.unwrap();
            assert_eq!(
                (e.name.as_str(), cfg),
                ("gym:", serde_json::json!({"id": "CartPole-v1"}))
            );
        } else {
            let e = found.err().unwrap().to_string();
            assert!(
                e.contains(GYM_BRIDGE_LIBRARY) && e.contains("cargo build --release -p wm-env-gym-cdylib"),
                "{e}"
            );
        }
    }

    /// A bridge library that cannot be opened is found, listed, and reported only when a
    /// `gym:` env is made: the error names the file and how to build it.
    #[test]
    fn a_bridge_that_cannot_load_is_an_error_at_first_use() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(GYM_BRIDGE_LIBRARY);
        std::fs::write(&path, b"not a library").unwrap();
        let d = Deferred {
            path: path.clone(),
            kind: PluginKind::Env,
            name: "gym:".into(),
            remedy: GYM_BRIDGE_BUILD,
            handle: OnceLock::new(),
        };
        let e = Entry {
            kind: PluginKind::Env,
            name: "gym:".into(),
            version: "0".into(),
            description: String::new(),
            origin: Origin::Path(path.clone()),
            source: Source::Deferred(Arc::new(d)),
        };
        for _ in 0..2 {
            let err = e
                .make_env(&serde_json::json!({"id": "CartPole-v1"}))
                .err()
                .unwrap()
                .to_string();
            assert!(
                err.contains(path.to_str().unwrap()) && err.contains("cargo build --release -p wm-env-gym-cdylib"),
                "{err}"
            );
        }
    }

    #[test]
    fn similarity() {
        assert!(similar("carracing", "car-racing"));
        assert!(similar("CarRacing-v3", "CarRacing-v2"));
        assert!(!similar("reach", "random"));
    }
}
