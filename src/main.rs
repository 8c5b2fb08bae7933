//! `wmrun`: train, evaluate and check world-model driving agents. See `wmrun --help`.

use clap::{Args, Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use wm_core::check::{
    EnvCheckOptions, check_env, check_policy, check_world_model, default_spaces, default_world_model_spaces,
};
use wm_core::plugin::Json;
use wm_core::{Error, PluginKind, PolicyContext, Result, WorldModelContext};
use wmrun::config::{Overrides, RunConfig, parse_value, set_dotted};
use wmrun::eval::EvalOptions;
use wmrun::registry::{Entry, Registry};

/// Train driving agents with world models.
///
/// With no subcommand, `wmrun --env E --policy P` trains (the same as `wmrun train ...`).
#[derive(Parser, Debug)]
#[command(name = "wmrun", version)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    train: TrainArgs,
    /// Load a plugin library (repeatable). Directories in WMRUN_PLUGIN_PATH are loaded too.
    #[arg(long = "plugin", value_name = "PATH", global = true)]
    plugins: Vec<PathBuf>,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Train an agent (the default action).
    Train(TrainArgs),
    /// Evaluate a trained run on fresh seeded episodes with its deterministic policy.
    Eval(EvalArgs),
    /// List every plugin with its kind, name, version and origin.
    Plugins(PluginsArgs),
    /// Run the conformance suite on a plugin (by name) or on every plugin of a library (by path).
    Check(CheckArgs),
    /// Print the resolved config of a run (every default filled in) without running it.
    Config(TrainArgs),
    /// Measure env steps per second on one thread and on a vector env.
    Bench(BenchArgs),
    /// Record rollouts of an env under a policy (default `brownian`) into a dataset directory.
    Collect(CollectArgs),
    /// Train a world model on a dataset: the VAE, then the LSTM, with held-out early stopping.
    #[command(name = "train-wm")]
    TrainWm(TrainWmArgs),
    /// Serve an env over zenoh as a simulator that `--env zenoh:NAME` drives (docs/PROTOCOL.md).
    Serve(wmrun::serve::ServeArgs),
    /// Collect rollouts for a learner (`wmrun train` with `run.workers.count > 0`) over zenoh.
    Worker(wmrun::workers::WorkerArgs),
    /// Draw runs side by side: training and evaluation return over env frames and wall time.
    Plot(PlotArgs),
    /// Write a trained agent as safetensors and JSON for use outside wmrun (docs/EXPORT.md).
    Export(ExportArgs),
    /// Rewrite a dataset's chunks of the first format (`.wmd`) as safetensors chunks.
    UpgradeDataset(UpgradeDatasetArgs),
}

/// `wmrun export RUN OUT`.
#[derive(Args, Debug)]
struct ExportArgs {
    /// The run directory.
    run: PathBuf,
    /// The directory to write (agent.json, policy.safetensors, world_model.safetensors).
    out: PathBuf,
    /// Which checkpoint: `agent` (default: `best` when the run kept one, else `latest`),
    /// `latest`, `best`, or a directory name under checkpoints/.
    #[arg(long, default_value = "agent")]
    checkpoint: String,
    /// Also record this many steps of the agent (observations and actions) as
    /// trace.safetensors, to check another implementation against.
    #[arg(long, default_value_t = 0)]
    trace_steps: usize,
    /// Seed of the trace's first episode (default: the first of `wmrun eval`'s range).
    #[arg(long, default_value_t = wmrun::eval::DEFAULT_SEED)]
    trace_seed: u64,
    /// Replace OUT if it exists.
    #[arg(long)]
    overwrite: bool,
}

/// `wmrun upgrade-dataset DIR`.
#[derive(Args, Debug)]
struct UpgradeDatasetArgs {
    /// The dataset directory (from `wmrun collect`, or a run's `pretrain/data`).
    #[arg(value_name = "DIR")]
    dir: PathBuf,
}

/// `wmrun plot RUN... --out FILE`.
#[derive(Args, Debug)]
struct PlotArgs {
    /// Run directories (runs whose configs differ only in the seed are drawn as a mean and band).
    #[arg(required = true, value_name = "RUN")]
    runs: Vec<PathBuf>,
    /// The chart to write: `.png` or `.svg`.
    #[arg(long, value_name = "FILE")]
    out: PathBuf,
}

#[derive(Args, Debug)]
struct TrainWmArgs {
    /// The dataset directory (from `wmrun collect`).
    #[arg(long, value_name = "DIR")]
    data: PathBuf,
    /// The world-model plugin.
    #[arg(long = "world-model", default_value = "vae-mdnrnn")]
    world_model: String,
    /// The run directory to write.
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// A config key of the world model, `KEY=VALUE` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Seed of initialisation and batch order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Steps per training sequence.
    #[arg(long, default_value_t = 32)]
    seq_len: usize,
    /// Sequences per batch.
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Most epochs of the VAE phase.
    #[arg(long, default_value_t = 10)]
    vae_epochs: usize,
    /// Most epochs of the LSTM phase.
    #[arg(long, default_value_t = 20)]
    rnn_epochs: usize,
    /// Epochs without held-out improvement before a phase stops.
    #[arg(long, default_value_t = 3)]
    patience: usize,
    /// Continue the run in --out from its saved state.
    #[arg(long)]
    resume: bool,
}

#[derive(Args, Debug)]
struct CollectArgs {
    /// The env plugin.
    #[arg(long)]
    env: String,
    /// The policy plugin that acts.
    #[arg(long, default_value = "brownian")]
    policy: String,
    /// Episodes to record.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// The dataset directory (new chunks are appended to what is there).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Parallel envs.
    #[arg(long, default_value_t = 4)]
    num_envs: usize,
    /// Threads stepping the envs.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Seed of the envs and the policy.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Episodes per chunk file.
    #[arg(long, default_value_t = 8)]
    chunk_episodes: usize,
    /// A config key, `env.KEY=VALUE` or `policy.KEY=VALUE` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
}

#[derive(Args, Debug)]
struct BenchArgs {
    /// The env plugin to measure.
    #[arg(long)]
    env: String,
    /// A config key of the env, `key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Steps per measurement.
    #[arg(long, default_value_t = 20_000)]
    steps: u64,
    /// Envs in the vector-env measurements.
    #[arg(long, default_value_t = 8)]
    num_envs: usize,
}

#[derive(Args, Debug, Default)]
struct TrainArgs {
    /// Env plugin name (overrides [env] name).
    #[arg(long)]
    env: Option<String>,
    /// Policy plugin name (overrides [policy] name).
    #[arg(long)]
    policy: Option<String>,
    /// World-model plugin name (overrides [world_model] name; `none` for no world model).
    #[arg(long = "world-model")]
    world_model: Option<String>,
    /// TOML config file.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Override a config key, e.g. `--set run.seed=3 --set env.discrete=true` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// The preset the defaults come from: `driving` (default: the recipe that drives),
    /// `paper` (the paper's loop) or `discrete` (`driving` with Gymnasium's five discrete
    /// actions; `throttle` is an older name of `driving`); the same as `--set run.preset=NAME`.
    #[arg(long, value_name = "NAME")]
    preset: Option<String>,
    /// The run seed (the same as `--set run.seed=N`).
    #[arg(long)]
    seed: Option<u64>,
    /// Replace the run already in the run directory (without it, such a run is refused).
    #[arg(long)]
    overwrite: bool,
    /// Continue the run in this directory from its last checkpoint (its config.toml is used;
    /// `--set run.total_steps=N` trains it further).
    #[arg(long, value_name = "RUN_DIR")]
    resume: Option<PathBuf>,
}

#[derive(Args, Debug)]
struct EvalArgs {
    /// The run directory (`runs/<name>`).
    run: PathBuf,
    /// Episodes to evaluate.
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Seed of the first episode (episode i uses seed + i); ranges that hold a training
    /// episode's seed are refused.
    #[arg(long, default_value_t = wmrun::eval::DEFAULT_SEED)]
    seed: u64,
    /// Record the first episode as an animated GIF.
    #[arg(long, value_name = "FILE.gif")]
    record: Option<PathBuf>,
    /// Stop an episode after this many steps.
    #[arg(long, default_value_t = 100_000)]
    max_steps: u64,
    /// Envs stepped together (0: as many as the episodes, at most 20).
    #[arg(long, default_value_t = 0)]
    num_envs: usize,
    /// Threads stepping them (0: every core).
    #[arg(long, default_value_t = 0)]
    threads: usize,
    /// Sample actions instead of taking the policy's most likely ones.
    #[arg(long)]
    stochastic: bool,
    /// Which checkpoint: `agent` (default: the run's agent, `best` when the run kept one,
    /// else `latest`), `best` (the best-scoring one of the validation evaluations during
    /// training, `eval.every`, on tracks apart from this command's), `latest`, or a directory
    /// name under `checkpoints/`.
    #[arg(long, default_value = "agent")]
    checkpoint: String,
    /// Where to write the report as JSON (default: eval.json in the run directory).
    #[arg(long, value_name = "FILE.json")]
    json: Option<PathBuf>,
    /// Drive another env that stands in for the trained one: `gym:CarRacing-v3`, Gymnasium's
    /// own CarRacing through the bridge, for a run trained on `carracing` (its frames
    /// resized, its actions and action repeat as trained; docs/GYM.md). Write the report
    /// elsewhere with --json.
    #[arg(long, value_name = "ENV")]
    env: Option<String>,
}

#[derive(Args, Debug)]
struct PluginsArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Debug)]
struct CheckArgs {
    /// A plugin name, or the path of a plugin library (all its plugins are checked).
    target: String,
    /// Only check plugins of this kind (env, policy, world-model).
    #[arg(long)]
    kind: Option<String>,
    /// For policies and world models: check them against this env's spaces.
    #[arg(long)]
    env: Option<String>,
    /// A config key of the checked plugin, `key=value` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    sets: Vec<String>,
    /// Steps compared in the env determinism check.
    #[arg(long, default_value_t = 200)]
    steps: usize,
    /// Seed of the env checks.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

fn main() -> ExitCode {
    // SAFETY: the first thing main does, before any thread starts.
    #[cfg(feature = "zenoh")]
    unsafe {
        wm_zenoh::session::use_runtime_default()
    };
    // SAFETY: as above.
    unsafe { wm_nn::use_candle_threads_default() };
    // SAFETY: as above. A closed stdout (`wmrun eval RUN | head -1`) ends the process quietly,
    // as for any Unix tool, instead of a panic in println!.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::from(exit_status(&e))
        }
    }
}

/// The exit status of a failed command, as Unix tools have it: 2 for a usage error (a wrong
/// config key or value: the command must change; clap's own flag errors exit 2 too), 1 for
/// everything that failed while running (a missing or corrupt file, a broken plugin, a dead
/// simulator, ...).
fn exit_status(e: &Error) -> u8 {
    match e {
        Error::Config { .. } => 2,
        _ => 1,
    }
}

/// Prints a usage error and gives its exit status (2).
fn usage(message: &str) -> ExitCode {
    eprintln!("error: {message}");
    ExitCode::from(2)
}

fn run(cli: Cli) -> Result<ExitCode> {
    let registry = || Registry::with_plugins(&cli.plugins);
    let t = &cli.train;
    let has_train_args = t.env.is_some()
        || t.policy.is_some()
        || t.world_model.is_some()
        || t.config.is_some()
        || t.preset.is_some()
        || t.seed.is_some()
        || t.overwrite
        || !t.sets.is_empty();
    if cli.command.is_some() && has_train_args {
        return Ok(usage(
            "training options (--env, --policy, --world-model, --config, --preset, --seed, --set) go after the subcommand, e.g. `wmrun train --env reach --policy random`",
        ));
    }
    match cli.command {
        Some(Command::Train(a)) => train(&registry()?, a),
        None => {
            if cli.train.env.is_none() && cli.train.policy.is_none() && cli.train.config.is_none() {
                return Ok(usage(
                    "nothing to do: pass --env and --policy (or --config), or a subcommand; see `wmrun --help`",
                ));
            }
            train(&registry()?, cli.train)
        }
        Some(Command::Eval(a)) => {
            let opts = EvalOptions {
                episodes: a.episodes,
                seed: a.seed,
                record: a.record.clone(),
                max_steps: a.max_steps,
                num_envs: a.num_envs,
                threads: a.threads,
                stochastic: a.stochastic,
                progress: true,
                env: a.env.clone(),
            };
            let start = std::time::Instant::now();
            let ckpt = wmrun::checkpoint::checkpoint_dir(&a.run, &a.checkpoint)?;
            let r = wmrun::eval::eval_checkpoint(&registry()?, &a.run, &ckpt, &opts)?;
            println!("{} [{:.1} s]", r.summary(), start.elapsed().as_secs_f64());
            let json = a.json.clone().unwrap_or_else(|| a.run.join("eval.json"));
            wm_core::write_atomic(&json, r.to_json()?.as_bytes())?;
            println!("wrote {}", json.display());
            if let Some(p) = &a.record {
                println!("recorded episode 0 to {}", p.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Plugins(a)) => {
            let r = registry()?;
            if a.json {
                let list: Vec<Json> = r
                    .entries()
                    .iter()
                    .map(|e| serde_json::json!({"kind": e.kind, "name": e.name, "version": e.version, "origin": e.origin.to_string(), "description": e.description}))
                    .collect();
                println!("{}", serde_json::to_string_pretty(&list)?);
            } else {
                println!(
                    "{:<12} {:<16} {:<9} {:<10} DESCRIPTION",
                    "KIND", "NAME", "VERSION", "ORIGIN"
                );
                for e in r.entries() {
                    println!(
                        "{:<12} {:<16} {:<9} {:<10} {}",
                        e.kind.name(),
                        e.name,
                        e.version,
                        e.origin.to_string(),
                        e.description
                    );
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Check(a)) => check(&cli.plugins, a),
        Some(Command::Serve(a)) => wmrun::serve::serve(&registry()?, a),
        Some(Command::Worker(a)) => wmrun::workers::worker(&registry()?, a),
        Some(Command::Export(a)) => {
            let ckpt = wmrun::checkpoint::checkpoint_dir(&a.run, &a.checkpoint)?;
            let opts = wmrun::export::ExportOptions {
                trace_steps: a.trace_steps,
                trace_seed: a.trace_seed,
                overwrite: a.overwrite,
            };
            let s = wmrun::export::export(&registry()?, &a.run, &ckpt, &a.out, &opts)?;
            println!(
                "exported {} ({}) into {}: {}",
                a.run.display(),
                ckpt.display(),
                s.out,
                s.files.join(", ")
            );
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::UpgradeDataset(a)) => {
            let n = wm_core::dataset::upgrade(&a.dir)?;
            println!("{}: {n} chunks rewritten as safetensors", a.dir.display());
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Plot(a)) => {
            let labels = wmrun::plot::compare(&a.runs, &a.out)?;
            println!(
                "wrote {} ({} lines: {})",
                a.out.display(),
                labels.len(),
                labels.join(", ")
            );
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Config(a)) => {
            let overrides = a.overrides();
            let mut config = RunConfig::load(a.config.as_deref(), &overrides)?;
            let r = registry()?;
            wmrun::agent::build(&r, &mut config, 1)?;
            // Say where the defaults came from, so the preset file can be read and copied.
            let preset = wmrun::presets::file(&config.env.name, &config.policy.name, &config.run.preset)?;
            match preset {
                Some((file, _)) if config.run.presets => println!(
                    "# The resolved config: your settings over the preset src/presets/{file}\n\
                     # (`--preset {}`; `--set run.presets=false` leaves it out) over each plugin's defaults.",
                    config.run.preset
                ),
                _ => println!("# The resolved config: your settings over each plugin's defaults (no preset)."),
            }
            print!("{}", config.to_toml()?);
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Collect(a)) => {
            let all = plugin_config(&a.sets)?;
            let section = |k: &str| all.get(k).cloned().unwrap_or(Json::Null);
            if let Some(k) = all
                .as_object()
                .and_then(|m| m.keys().find(|k| *k != "env" && *k != "policy"))
            {
                return Err(Error::config(
                    k.as_str(),
                    "collect --set keys start with env. or policy.",
                ));
            }
            let opts = wmrun::collect::CollectOptions {
                env: a.env,
                env_config: section("env"),
                policy: a.policy,
                policy_config: section("policy"),
                episodes: a.episodes,
                num_envs: a.num_envs,
                threads: a.threads,
                seed: a.seed,
                chunk_episodes: a.chunk_episodes,
                out: a.out.clone(),
                progress: true,
            };
            let s = wmrun::collect::collect(&registry()?, &opts)?;
            println!(
                "wrote {} episodes ({} steps, mean return {:.3}) in {} chunk files to {}",
                s.episodes,
                s.steps,
                s.mean_return,
                s.chunks.len(),
                a.out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::TrainWm(a)) => {
            let opts = wmrun::train_wm::TrainWmOptions {
                data: a.data,
                world_model: a.world_model,
                config: plugin_config(&a.sets)?,
                out: a.out.clone(),
                seed: a.seed,
                seq_len: a.seq_len,
                batch: a.batch,
                vae_epochs: a.vae_epochs,
                rnn_epochs: a.rnn_epochs,
                patience: a.patience,
                resume: a.resume,
                progress: true,
            };
            let s = wmrun::train_wm::train_wm(&registry()?, &opts)?;
            let f = |v: Option<f64>| v.map_or("n/a".to_string(), |x| format!("{x:.4}"));
            println!(
                "best held-out loss: representation {}, dynamics {}",
                f(s.vae_heldout),
                f(s.rnn_heldout)
            );
            for p in s.files.iter().filter(|p| p.exists()) {
                println!("wrote {}", p.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Some(Command::Bench(a)) => {
            let config = plugin_config(&a.sets)?;
            let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
            let threads: Vec<usize> = (1..=cores).collect();
            let reg = registry()?;
            let rows = wmrun::bench::bench_env(&reg, &a.env, &config, a.steps, a.num_envs, &threads)?;
            println!("env `{}` ({} cores available)", a.env, cores);
            let pixel_us = 1e6 / rows[0].steps_per_sec;
            println!("{:<22} {:>14} {:>12}", "configuration", "steps/s", "us/step");
            for r in rows {
                println!(
                    "{:<22} {:>14.0} {:>12.2}",
                    r.label,
                    r.steps_per_sec,
                    1e6 / r.steps_per_sec
                );
            }
            // Envs with a cheap `observation = "vector"` mode (carracing, reach) also get the
            // split of a step into rendering the observation and the rest (physics, rewards).
            let mut vector = config.as_object().cloned().unwrap_or_default();
            let renders = vector.get("observation").is_none_or(|v| v != "vector");
            vector.insert("observation".into(), Json::from("vector"));
            let vector = Json::Object(vector);
            let accepts = reg
                .lookup(PluginKind::Env, &a.env, &vector)
                .and_then(|(e, c)| e.resolve_config(&c))
                .is_ok();
            if renders && accepts {
                let v = wmrun::bench::bench_env(&reg, &a.env, &vector, a.steps, a.num_envs, &[])?;
                let rest_us = 1e6 / v[0].steps_per_sec;
                println!(
                    "breakdown of a 1-thread step: {:.2} us physics and the rest (observation=vector), {:.2} us drawing the observation",
                    rest_us,
                    (pixel_us - rest_us).max(0.0)
                );
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

impl TrainArgs {
    /// The overrides these arguments make (`--preset` and `--seed` come first among the
    /// `--set`s, so an explicit `--set` of the same key wins).
    fn overrides(&self) -> Overrides {
        let mut sets = Vec::new();
        if let Some(p) = &self.preset {
            sets.push(format!("run.preset={}", toml::Value::String(p.clone())));
        }
        if let Some(s) = self.seed {
            sets.push(format!("run.seed={s}"));
        }
        sets.extend(self.sets.iter().cloned());
        Overrides {
            env: self.env.clone(),
            policy: self.policy.clone(),
            world_model: self.world_model.clone(),
            sets,
        }
    }
}

fn train(registry: &Registry, a: TrainArgs) -> Result<ExitCode> {
    if a.resume.is_some() && (a.preset.is_some() || a.seed.is_some() || a.overwrite) {
        return Err(wm_core::Error::config(
            "--resume",
            "a resumed run keeps its preset and seed (and --overwrite is for a fresh run)",
        ));
    }
    let overrides = a.overrides();
    let s = match &a.resume {
        Some(dir) => {
            if overrides.env.is_some()
                || overrides.policy.is_some()
                || overrides.world_model.is_some()
                || a.config.is_some()
            {
                return Err(wm_core::Error::config(
                    "--resume",
                    "a resumed run keeps its env, policy, world model and config file",
                ));
            }
            wmrun::train::resume(registry, dir, &overrides.sets)?
        }
        None => {
            let config = RunConfig::load(a.config.as_deref(), &overrides)?;
            if a.overwrite {
                wmrun::train::train_overwrite(registry, config)?
            } else {
                wmrun::train::train(registry, config)?
            }
        }
    };
    let ret = s
        .mean_return
        .map(|r| format!("{r:.3}"))
        .unwrap_or_else(|| "n/a (no episode finished)".into());
    println!(
        "trained {} iterations, {} env steps, {} episodes; mean return of the last episodes {ret}",
        s.iterations, s.env_steps, s.episodes
    );
    println!(
        "run directory: {} (config.toml, metrics.jsonl, curve.svg, tensorboard/, checkpoints/)",
        s.dir.display()
    );
    let agent = wmrun::checkpoint::checkpoint_dir(&s.dir, wmrun::checkpoint::AGENT)?;
    match wmrun::checkpoint::best_info(&agent) {
        Some(b) => println!(
            "the run's agent: {} (the best of its validation evaluations: {:.1} on {} tracks at iteration {}, {} frames); \
             `wmrun eval {}` tests it on tracks never used",
            agent.display(),
            b.validation_mean,
            b.validation_episodes,
            b.iteration,
            b.frames,
            s.dir.display()
        ),
        None => println!("the run's agent: {}", agent.display()),
    }
    Ok(ExitCode::SUCCESS)
}

fn parse_kind(s: &str) -> Result<PluginKind> {
    match s {
        "env" => Ok(PluginKind::Env),
        "policy" => Ok(PluginKind::Policy),
        "world-model" | "world_model" | "wm" => Ok(PluginKind::WorldModel),
        other => Err(Error::config(
            "--kind",
            format!("`{other}` is not one of env, policy, world-model"),
        )),
    }
}

fn looks_like_path(s: &str) -> bool {
    s.contains('/') || s.ends_with(".so") || s.ends_with(".dylib") || Path::new(s).is_file()
}

/// A plugin config from `--set key=value` arguments.
fn plugin_config(sets: &[String]) -> Result<Json> {
    let mut table = toml::Table::new();
    for s in sets {
        let (k, v) = s
            .split_once('=')
            .ok_or_else(|| Error::config(s.as_str(), "--set wants key=value"))?;
        set_dotted(&mut table, k.trim(), parse_value(v.trim()))?;
    }
    Ok(serde_json::to_value(&table)?)
}

fn check(plugin_paths: &[PathBuf], a: CheckArgs) -> Result<ExitCode> {
    let mut registry = Registry::with_plugins(plugin_paths)?;
    let config = plugin_config(&a.sets)?;
    let kind = a.kind.as_deref().map(parse_kind).transpose()?;
    let targets: Vec<Entry> = if looks_like_path(&a.target) {
        let path = PathBuf::from(&a.target);
        match registry
            .entries()
            .iter()
            .find(|e| matches!(&e.origin, wmrun::registry::Origin::Path(p) if p == &path))
        {
            Some(_) => registry
                .entries()
                .iter()
                .filter(|e| matches!(&e.origin, wmrun::registry::Origin::Path(p) if p == &path))
                .cloned()
                .collect(),
            None => registry.load_library(&path)?,
        }
    } else {
        registry.find_any(&a.target).into_iter().cloned().collect()
    };
    // A name served by a family plugin (`gym:CarRacing-v3`): its plugin, with the id in the config.
    let (targets, config) = if targets.is_empty() && a.target.contains(':') && !looks_like_path(&a.target) {
        let (e, cfg) = registry.lookup(PluginKind::Env, &a.target, &config)?;
        let mut e = e.clone();
        e.name = a.target.clone();
        (vec![e], cfg)
    } else {
        (targets, config)
    };
    let targets: Vec<Entry> = targets
        .into_iter()
        .filter(|e| kind.is_none_or(|k| e.kind == k))
        .collect();
    if targets.is_empty() {
        return Err(Error::other(format!(
            "no plugin matches `{}`; `wmrun plugins` lists them",
            a.target
        )));
    }
    let env_spaces = match &a.env {
        Some(name) => {
            let (entry, cfg) = registry.lookup(PluginKind::Env, name, &Json::Null)?;
            let s = entry.make_env(&cfg)?.spec();
            Some(vec![(s.observation_space, s.action_space)])
        }
        None => None,
    };
    let policy_spaces = env_spaces.clone().unwrap_or_else(default_spaces);
    let wm_spaces = env_spaces.unwrap_or_else(default_world_model_spaces);
    let mut all_passed = true;
    for e in &targets {
        let origin = format!(" ({})", e.origin);
        let reports = match e.kind {
            PluginKind::Env => {
                let opts = EnvCheckOptions {
                    steps: a.steps,
                    seed: a.seed,
                    ..Default::default()
                };
                vec![check_env(&e.name, &mut || e.make_env(&config), &opts)]
            }
            PluginKind::Policy => policy_spaces
                .iter()
                .map(|(obs, act)| {
                    let ctx = PolicyContext {
                        input_space: obs.clone(),
                        action_space: act.clone(),
                        seed: a.seed,
                        planned_updates: None,
                    };
                    check_policy(&e.name, &ctx, &mut || e.make_policy(&config, &ctx))
                })
                .collect(),
            PluginKind::WorldModel => wm_spaces
                .iter()
                .map(|(obs, act)| {
                    let ctx = WorldModelContext {
                        observation_space: obs.clone(),
                        action_space: act.clone(),
                        seed: a.seed,
                    };
                    check_world_model(&e.name, &ctx, &mut || e.make_world_model(&config, &ctx))
                })
                .collect(),
        };
        if reports.iter().all(|r| r.unsupported()) {
            println!(
                "`{}`{origin} supports none of the spaces tried; name an env it supports with --env\n",
                e.name
            );
            all_passed = false;
        }
        for mut r in reports {
            r.subject.push_str(&origin);
            println!("{r}\n");
            all_passed &= r.passed();
        }
    }
    if all_passed {
        println!("all checks passed");
        Ok(ExitCode::SUCCESS)
    } else {
        println!("some checks FAILED");
        Ok(ExitCode::from(1))
    }
}
