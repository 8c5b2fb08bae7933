//! Lockstep over zenoh vs in-process: round-trip latency and steps/s with 96x96x3 observations,
//! for 1, 2 and 4 simulators. `benches/zenoh.sh` runs it in release mode:
//!
//! ```sh
//! cargo run --release -p wm-env-zenoh --example zenoh_bench -- --sims 1,2,4 --steps 20000
//! ```
//!
//! `--envs echo` or `--envs carracing` measures one env only; `--modes` picks among `queries`,
//! `topics` (paired topics, the default `spin_us`) and `sleep` (paired topics, `spin_us = 0`:
//! the env thread sleeps at once while it waits), all three by default.
//!
//! Each simulator is a separate process (this program with `serve`), listening on its own
//! loopback port. Two envs are measured: `carracing` (wmrun's CarRacing, pixels) and `echo`, a
//! do-nothing env with the same spaces, whose step time over zenoh is the protocol's own cost.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use wm_core::plugin::Json;
use wm_core::{
    DType, Env, EnvGuard, EnvSpec, Info, Result, Space, Tensor, TensorView, TensorViewMut, Transition, VecEnv,
};
use wm_env_zenoh::{RemoteEnv, ServeOptions, Server, ZenohEnvConfig};

/// 96x96x3 observations, 3 continuous actions, no work.
struct Echo {
    frame: Vec<u8>,
    t: u64,
}

impl Env for Echo {
    fn spec(&self) -> EnvSpec {
        EnvSpec {
            id: "echo".into(),
            observation_space: Space::uniform_box(&[96, 96, 3], DType::U8, 0.0, 255.0),
            action_space: Space::box_per_element(&[3], DType::F32, vec![-1.0, 0.0, 0.0], vec![1.0; 3]),
            render_size: None,
            max_episode_steps: Some(1000),
            deterministic: true,
            metadata: Info::new(),
        }
    }
    fn reset(&mut self, _seed: Option<u64>, _options: &Info, mut obs: TensorViewMut<'_>) -> Result<Info> {
        self.t = 0;
        obs.write_u8(&self.frame)?;
        Ok(Info::new())
    }
    fn step(&mut self, _action: TensorView<'_>, mut obs: TensorViewMut<'_>) -> Result<Transition> {
        self.t += 1;
        obs.write_u8(&self.frame)?;
        Ok(Transition {
            reward: 0.0,
            truncated: self.t >= 1000,
            ..Default::default()
        })
    }
}

fn make(env: &str) -> Box<dyn Env> {
    match env {
        "echo" => Box::new(Echo {
            frame: (0..96 * 96 * 3).map(|i| (i % 251) as u8).collect(),
            t: 0,
        }),
        "carracing" => {
            let p = wm_env_carracing::PLUGINS
                .iter()
                .find(|p| p.name == "carracing")
                .unwrap();
            match p.factory {
                wm_core::Factory::Env(f) => f(&Json::Null).unwrap(),
                _ => unreachable!(),
            }
        }
        other => panic!("unknown env {other} (echo or carracing)"),
    }
}

fn arg<'a>(args: &'a [String], name: &str) -> Option<&'a str> {
    args.iter().position(|a| a == name).map(|i| args[i + 1].as_str())
}

struct Sims(Vec<Child>);

impl Drop for Sims {
    fn drop(&mut self) {
        for c in &mut self.0 {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn start_sims(env: &str, n: usize, base_port: u16) -> Sims {
    let exe = std::env::current_exe().unwrap();
    let mut sims = Sims(Vec::new());
    for i in 0..n {
        let mut c = Command::new(&exe)
            .args(["serve", "--env", env, "--name", &format!("bench-{env}-{i}")])
            .args(["--port", &(base_port + i as u16).to_string()])
            .stdout(Stdio::piped())
            .spawn()
            .unwrap();
        let mut line = String::new();
        BufReader::new(c.stdout.take().unwrap()).read_line(&mut line).unwrap();
        assert!(line.starts_with("ready"), "simulator {i} said {line:?}");
        sims.0.push(c);
    }
    sims
}

/// Steps one env `steps` times with seeded random actions; returns the per-step times.
fn run_one(env: Box<dyn Env>, steps: usize) -> Vec<Duration> {
    let mut env = EnvGuard::new(env).unwrap();
    let spec = env.spec_ref().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let actions: Vec<Tensor> = (0..1024).map(|_| spec.action_space.sample(&mut rng)).collect();
    let mut obs = spec.observation_space.zeros();
    env.reset(Some(0), &Info::new(), obs.view_mut()).unwrap();
    let mut times = Vec::with_capacity(steps);
    for i in 0..steps {
        let t0 = Instant::now();
        let t = env.step(actions[i % actions.len()].view(), obs.view_mut()).unwrap();
        if t.done() {
            env.reset(None, &Info::new(), obs.view_mut()).unwrap();
        }
        times.push(t0.elapsed());
    }
    times
}

/// Steps a vector env of `envs`; returns env steps per second.
fn run_vec(envs: Vec<Box<dyn Env>>, threads: usize, steps: usize) -> f64 {
    let n = envs.len();
    let mut venv = VecEnv::new(envs, threads).unwrap();
    let spec = venv.spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let batches: Vec<Tensor> = (0..64)
        .map(|_| {
            let rows: Vec<Tensor> = (0..n).map(|_| spec.action_space.sample(&mut rng)).collect();
            Tensor::stack(&rows.iter().map(|r| r.view()).collect::<Vec<_>>()).unwrap()
        })
        .collect();
    venv.reset(Some(0)).unwrap();
    let iters = (steps / n).max(1);
    let t0 = Instant::now();
    for k in 0..iters {
        venv.step(batches[k % batches.len()].view()).unwrap();
    }
    (iters * n) as f64 / t0.elapsed().as_secs_f64()
}

fn percentile(sorted: &[Duration], p: f64) -> f64 {
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i].as_secs_f64() * 1e6
}

fn connect(ports: &[u16]) -> Vec<String> {
    ports.iter().map(|p| format!("tcp/127.0.0.1:{p}")).collect()
}

/// The network settings of [`remote`]'s envs (so the shared agent can be found).
fn net(ports: &[u16]) -> wm_env_zenoh::NetConfig {
    ZenohEnvConfig {
        connect: Some(connect(ports)),
        ..Default::default()
    }
    .net()
}

fn remote(ports: &[u16], pattern: &str, topics: bool, spin_us: u64) -> Box<dyn Env> {
    let cfg = ZenohEnvConfig {
        id: pattern.into(),
        connect: Some(connect(ports)),
        timeout: 10.0,
        topics,
        spin_us,
        ..Default::default()
    };
    Box::new(RemoteEnv::new(cfg).unwrap())
}

/// What sessions add to each lockstep step in CPU time: sealing a step request and its
/// 96x96x3 reply on one side and checking both tags on the other (HMAC-SHA-256,
/// `wm_zenoh::auth`), measured in-process.
fn seal_cost() {
    let h = wm_zenoh::auth::Handshake {
        secret: None,
        label: "bench",
        context: "echo",
        id: 1,
    };
    let (_, key) = h.accept(&h.hello());
    let reply = vec![7u8; 96 * 96 * 3 + 64];
    let request = vec![1u8; 64];
    let n = 2000;
    let start = Instant::now();
    for _ in 0..n {
        for m in [&request, &reply] {
            let mut sealed = m.clone();
            key.seal(&mut sealed);
            assert!(key.open(std::hint::black_box(&sealed)).is_some());
        }
    }
    let us = start.elapsed().as_secs_f64() * 1e6 / n as f64;
    println!("sessions: sealing and checking one step's request and 27.7 kB reply costs {us:.1} us of CPU");
}

fn main() {
    // The runtime the `wmrun` binary uses (its child processes inherit it).
    // SAFETY: the first thing main does, before any thread starts.
    unsafe { wm_zenoh::session::use_runtime_default() };
    let args: Vec<String> = std::env::args().collect();
    if args.get(1).map(String::as_str) == Some("serve") {
        let env = arg(&args, "--env").unwrap();
        let mut opts = ServeOptions::new(arg(&args, "--name").unwrap());
        opts.net.listen = Some(vec![format!("tcp/127.0.0.1:{}", arg(&args, "--port").unwrap())]);
        let _server = Server::start(make(env), opts).unwrap();
        println!("ready");
        loop {
            std::thread::park();
        }
    }
    let steps: usize = arg(&args, "--steps").map_or(20_000, |s| s.parse().unwrap());
    let sims: Vec<usize> =
        arg(&args, "--sims").map_or(vec![1, 2, 4], |s| s.split(',').map(|x| x.parse().unwrap()).collect());
    let base_port: u16 = arg(&args, "--port").map_or(7600, |s| s.parse().unwrap());
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    println!("{steps} steps per measurement, {cores} cores, 96x96x3 u8 observations, loopback TCP");
    println!(
        "{:<10} {:<34} {:>11} {:>10} {:>9} {:>9}",
        "env", "configuration", "steps/s", "us/step", "p50 us", "p99 us"
    );
    seal_cost();
    let envs: Vec<&str> = arg(&args, "--envs").map_or(vec!["echo", "carracing"], |s| s.split(',').collect());
    let modes: Vec<&str> = arg(&args, "--modes").map_or(vec!["queries", "topics", "sleep"], |s| s.split(',').collect());
    for &env in &envs {
        let mut t = run_one(make(env), steps);
        let local_us = t.iter().sum::<Duration>().as_secs_f64() * 1e6 / steps as f64;
        t.sort();
        let row = |what: &str, sps: f64, p: Option<(f64, f64)>| {
            let (p50, p99) = p.map_or(("".into(), "".into()), |(a, b)| (format!("{a:.1}"), format!("{b:.1}")));
            println!("{env:<10} {what:<34} {sps:>11.0} {:>10.1} {p50:>9} {p99:>9}", 1e6 / sps);
        };
        row(
            "in-process, 1 env",
            1e6 / local_us,
            Some((percentile(&t, 0.5), percentile(&t, 0.99))),
        );
        let max = *sims.iter().max().unwrap();
        let _servers = start_sims(env, max, base_port);
        let ports: Vec<u16> = (0..max as u16).map(|i| base_port + i).collect();
        let pattern = format!("bench-{env}-*");
        // Queries for every request (as before paired topics), then paired topics.
        let default_spin = ZenohEnvConfig::default().spin_us;
        for (_, what, topics, spin) in [
            ("queries", "zenoh, 1 sim, queries", false, default_spin),
            ("topics", "zenoh, 1 sim, paired topics", true, default_spin),
            ("sleep", "zenoh, 1 sim, topics, spin_us = 0", true, 0),
        ]
        .into_iter()
        .filter(|(mode, ..)| modes.contains(mode))
        {
            let r = remote(&ports[..1], &format!("bench-{env}-0"), topics, spin);
            let agent = wm_env_zenoh::Agent::shared(&net(&ports[..1])).unwrap();
            let before = agent.topic_requests();
            let mut t = run_one(r, steps);
            let on_topics = agent.topic_requests() - before;
            let zenoh_us = t.iter().sum::<Duration>().as_secs_f64() * 1e6 / steps as f64;
            t.sort();
            row(what, 1e6 / zenoh_us, Some((percentile(&t, 0.5), percentile(&t, 0.99))));
            println!(
                "{env:<10} {:<34} {:>11} {:>10.1}",
                "  added per step (zenoh - local)",
                "",
                zenoh_us - local_us
            );
            // What the row measured: requests that went as publications on paired topics.
            println!("{env:<10}   {on_topics} of {steps} steps on paired topics");
        }
        for &n in sims.iter().filter(|&&n| n > 1) {
            let local: Vec<Box<dyn Env>> = (0..n).map(|_| make(env)).collect();
            let sps = run_vec(local, n.min(cores), steps);
            row(&format!("in-process, {n} envs, {} threads", n.min(cores)), sps, None);
            for spin in [default_spin, 0]
                .into_iter()
                .filter(|&s| s > 0 || modes.contains(&"sleep"))
            {
                let envs: Vec<Box<dyn Env>> = (0..n).map(|_| remote(&ports[..n], &pattern, true, spin)).collect();
                let sps = run_vec(envs, n, steps);
                row(&format!("zenoh, {n} sims (vector env), spin_us {spin}"), sps, None);
            }
        }
    }
}
