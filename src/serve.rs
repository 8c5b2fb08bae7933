//! `wmrun serve --env ENV --name SIM`: any env (built in, from a library, gym-bridged) served
//! over zenoh as simulator `SIM`, which agents drive with `--env zenoh:SIM`
//! (docs/PROTOCOL.md). Runs until the process is stopped. Several `serve` processes give
//! parallel sampling of envs that cannot share a process (GIL-bound Python envs).

use crate::config::{parse_value, set_dotted};
use crate::registry::Registry;
use clap::Args;
use std::path::PathBuf;
use std::process::ExitCode;
use wm_core::Result;

/// Arguments of `wmrun serve`.
#[derive(Args, Debug)]
pub struct ServeArgs {
    /// The env to serve: any env plugin name (`reach`, `carracing`, `gym:CarRacing-v3`, ...).
    #[arg(long)]
    pub env: String,
    /// The simulator's name; agents use `--env zenoh:NAME`.
    #[arg(long)]
    pub name: String,
    /// A config key of the env, `key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// An endpoint to listen on (repeatable). Default `tcp/127.0.0.1:7447` without
    /// `--zenoh-config`.
    #[arg(long, value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// An endpoint to connect to, e.g. a zenoh router (repeatable).
    #[arg(long, value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// A zenoh config file (JSON5): routers, TLS, access control, ... `--listen` and
    /// `--connect` override its endpoints.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// A file holding the deployment's shared secret: only agents that prove it can open the
    /// simulator (docs/PROTOCOL.md, "Sessions"). Default: the `WMRUN_ZENOH_SECRET`
    /// variable, or none.
    #[arg(long = "zenoh-secret-file", value_name = "FILE")]
    pub zenoh_secret_file: Option<PathBuf>,
    /// `lockstep` (agents send reset and step requests; what training uses) or `streaming`
    /// (the simulator steps at `--rate` with the latest action it received).
    #[arg(long, default_value = "lockstep")]
    pub mode: String,
    /// Streaming mode: observations per second.
    #[arg(long, default_value_t = 50.0)]
    pub rate: f64,
    /// Streaming mode: the seed of the first reset.
    #[arg(long)]
    pub seed: Option<u64>,
}

/// The env config from `--set key=value` arguments.
#[cfg_attr(not(feature = "zenoh"), allow(dead_code))]
fn env_config(sets: &[String]) -> Result<serde_json::Value> {
    let mut table = toml::Table::new();
    for s in sets {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| wm_core::Error::config(s.as_str(), "--set wants key=value"))?;
        set_dotted(&mut table, k.trim(), parse_value(v.trim()))?;
    }
    Ok(serde_json::to_value(&table)?)
}

/// Runs `wmrun serve`: builds the env, serves it, prints one line once it is reachable, and
/// serves until the process is stopped.
#[cfg(feature = "zenoh")]
pub fn serve(registry: &Registry, a: ServeArgs) -> Result<ExitCode> {
    use wm_core::{Error, PluginKind};
    use wm_env_zenoh::{Mode, NetConfig, ServeOptions, Server};
    let mode = match a.mode.as_str() {
        "lockstep" => Mode::Lockstep,
        "streaming" => Mode::Streaming,
        other => {
            return Err(Error::config(
                "--mode",
                format!("`{other}` is not lockstep or streaming"),
            ));
        }
    };
    let (entry, config) = registry
        .lookup(PluginKind::Env, &a.env, &env_config(&a.sets)?)
        .map_err(|e| e.in_section("env"))?;
    if entry.name == "zenoh:" {
        return Err(Error::config(
            "--env",
            "serve a local env, not another zenoh: simulator",
        ));
    }
    let config = entry.resolve_config(&config).map_err(|e| e.in_section("env"))?;
    let env = entry.make_env(&config).map_err(|e| e.in_section("env"))?;
    let mut opts = ServeOptions::new(&a.name);
    opts.net = NetConfig {
        zenoh_config: a.zenoh_config.clone(),
        listen: (!a.listen.is_empty()).then(|| a.listen.clone()),
        connect: (!a.connect.is_empty()).then(|| a.connect.clone()),
        secret_file: a.zenoh_secret_file.clone(),
    };
    opts.mode = mode;
    opts.rate_hz = a.rate;
    opts.seed = a.seed;
    let server = Server::start(env, opts)?;
    let on = if server.endpoints().is_empty() {
        "the endpoints of the zenoh config".to_string()
    } else {
        server.endpoints().join(", ")
    };
    println!(
        "serving env `{}` as simulator `{}` ({mode}) on {on}; agents use --env zenoh:{}",
        a.env, a.name, a.name
    );
    use std::io::Write;
    let _ = std::io::stdout().flush();
    loop {
        std::thread::park();
    }
}

/// Without the `zenoh` feature, `wmrun serve` says how to get it.
#[cfg(not(feature = "zenoh"))]
pub fn serve(registry: &Registry, a: ServeArgs) -> Result<ExitCode> {
    let _ = (registry, a);
    Err(wm_core::Error::other(
        "this wmrun was built without the `zenoh` feature (on by default): rebuild with `cargo build --release \
         --features zenoh`",
    ))
}
