//! Simulators over zenoh, end to end across processes: `wmrun serve` checked by `wmrun check
//! zenoh:NAME`, the busy rule between processes, and the Python reference simulator
//! (examples/python-sim) checked, trained against, killed and restarted mid-run, fed bad bytes
//! and requests outside its owner's session, opened with a shared secret, and streaming. Every
//! test uses its own loopback ports; every wait has a timeout and every child process is killed
//! when its test ends.

#![cfg(feature = "zenoh")]

mod common;

use common::{repo, wmrun};
use std::io::{BufRead, BufReader};
use std::process::{Child, Command, Output, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use wm_core::EnvExt;
use wm_env_zenoh::protocol::SIM_LABEL;
use wm_env_zenoh::protocol::{self, Body, ErrorCode, Limits};
use wm_env_zenoh::zenoh::Wait;
use wm_env_zenoh::{Agent, NetConfig, RemoteEnv, StreamClient, ZenohEnvConfig};
use wm_zenoh::auth::{Handshake, SessionKey};

fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A child process that is killed when dropped, with its stdout lines on a channel.
struct Proc {
    child: Child,
    lines: mpsc::Receiver<String>,
    what: String,
}

impl Proc {
    fn spawn(mut cmd: Command, what: &str) -> Proc {
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        let out = child.stdout.take().unwrap();
        let (tx, lines) = mpsc::channel();
        std::thread::spawn(move || {
            for l in BufReader::new(out).lines().map_while(Result::ok) {
                let _ = tx.send(l);
            }
        });
        Proc {
            child,
            lines,
            what: what.into(),
        }
    }

    /// Waits for a stdout line containing `needle`.
    fn wait_for(&mut self, needle: &str, timeout: Duration) -> String {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            match self.lines.recv_timeout(left) {
                Ok(l) if l.contains(needle) => return l,
                Ok(_) => {}
                Err(_) => {
                    let status = self.child.try_wait().ok().flatten();
                    panic!(
                        "{} printed no line with `{needle}` within {timeout:?} (exit status {status:?})",
                        self.what
                    )
                }
            }
        }
    }

    fn kill(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// Runs a command to its end, killing it (and failing) after `timeout`.
fn run(mut cmd: Command, timeout: Duration) -> Output {
    let child = cmd.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let pid = child.id();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    match rx.recv_timeout(timeout) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            let _ = Command::new("kill").args(["-9", &pid.to_string()]).status();
            panic!("{cmd:?} did not finish within {timeout:?}");
        }
    }
}

fn text(out: &Output) -> String {
    format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    )
}

fn serve(env: &str, name: &str, port: u16, extra: &[&str]) -> Proc {
    let mut cmd = wmrun();
    cmd.args(["serve", "--env", env, "--name", name, "--listen", &endpoint(port)])
        .args(extra);
    let mut p = Proc::spawn(cmd, &format!("wmrun serve {name}"));
    p.wait_for("serving env", Duration::from_secs(60));
    p
}

fn python_sim(name: &str, port: u16, extra: &[&str]) -> Proc {
    let python = repo().join(".venv/bin/python");
    assert!(
        python.exists(),
        "{} is missing: the test command (.ci/test) makes the venv from requirements.txt",
        python.display()
    );
    let mut cmd = Command::new(python);
    cmd.arg(repo().join("examples/python-sim/sim.py"))
        .args(["--name", name, "--listen", &endpoint(port)])
        .args(extra)
        .env("SDL_VIDEODRIVER", "dummy");
    let mut p = Proc::spawn(cmd, &format!("the Python simulator {name}"));
    p.wait_for(&format!("simulator `{name}`"), Duration::from_secs(120));
    p
}

fn connect_set(port: u16) -> String {
    format!("connect=[\"{}\"]", endpoint(port))
}

#[test]
fn wmrun_serve_passes_wmrun_check_over_zenoh_and_refuses_a_second_agent() {
    let _sim = serve("reach", "it-reach", 17501, &["--set", "max_steps=50"]);
    let mut check = wmrun();
    check.args(["check", "zenoh:it-reach", "--set", &connect_set(17501)]);
    let out = run(check, Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success() && t.contains("all checks passed"), "{t}");
    assert!(t.contains("render gives a frame of the declared size"), "{t}");

    // This test process drives the simulator; another process is told it is busy.
    let cfg = ZenohEnvConfig {
        id: "it-reach".into(),
        connect: Some(vec![endpoint(17501)]),
        ..Default::default()
    };
    let mut mine = RemoteEnv::new(cfg).unwrap();
    wm_core::EnvExt::reset_owned(&mut mine, Some(0)).unwrap();
    let mut other = wmrun();
    other.args(["check", "zenoh:it-reach", "--set", &connect_set(17501)]);
    let out = run(other, Duration::from_secs(60));
    let t = text(&out);
    assert!(!out.status.success() && t.contains("is busy"), "{t}");
}

/// Observations far larger than zenoh's transmit queue (512x512x3, 786 kB) go through: with
/// one zenoh runtime thread (wmrun's default) a simulator must not wait for that thread
/// inside it while sending a large reply.
#[test]
fn large_observations_cross_over_zenoh() {
    let _sim = serve(
        "reach",
        "it-big",
        17505,
        &[
            "--set",
            "observation=\"pixels\"",
            "--set",
            "pixel_size=512",
            "--set",
            "max_steps=20",
        ],
    );
    let mut check = wmrun();
    check.args(["check", "zenoh:it-big", "--set", &connect_set(17505), "--steps", "60"]);
    let out = run(check, Duration::from_secs(120));
    let t = text(&out);
    assert!(out.status.success() && t.contains("all checks passed"), "{t}");
}

#[test]
fn the_python_simulator_passes_the_conformance_suite_and_rejects_bad_bytes() {
    let _sim = python_sim("it-py-check", 17502, &[]);
    let mut check = wmrun();
    check.args(["check", "zenoh:it-py-check", "--set", &connect_set(17502)]);
    let out = run(check, Duration::from_secs(300));
    let t = text(&out);
    assert!(out.status.success() && t.contains("all checks passed"), "{t}");
    assert!(
        t.contains("ok    same seed and actions give the same episode (fresh instance)"),
        "{t}"
    );

    // Raw bytes: another protocol version, garbage and a truncated step each get an error reply.
    let agent = Agent::open(&NetConfig {
        connect: Some(vec![endpoint(17502)]),
        ..Default::default()
    })
    .unwrap();
    let ask = |op: &str, bytes: Vec<u8>| -> (ErrorCode, String) {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let replies = agent
                .session()
                .get(format!("wmrun/it-py-check/{op}"))
                .payload(bytes.clone())
                .timeout(Duration::from_secs(3))
                .wait()
                .unwrap();
            if let Ok(Some(r)) = replies.recv_timeout(Duration::from_secs(3)) {
                let b = r.result().unwrap().payload().to_bytes().into_owned();
                match protocol::decode(&b, Limits::default()).unwrap().body {
                    Body::Error { code, message } => return (code, message),
                    other => panic!("expected an error reply, got {other:?}"),
                }
            }
            assert!(Instant::now() < deadline, "the Python simulator did not answer");
        }
    };
    let (theirs, ours) = (protocol::VERSION + 1, protocol::VERSION);
    let (code, m) = ask(
        "spec",
        protocol::encode_with_version(theirs, 1, 9, &Body::SpecRequest, None),
    );
    assert!(
        code == ErrorCode::Version
            && m.contains(&format!("version {theirs}"))
            && m.contains(&format!("version {ours}")),
        "{m}"
    );
    let (code, m) = ask("step", b"not a wmrun message at all".to_vec());
    assert!(code == ErrorCode::Malformed && m.contains("magic"), "{m}");
    let step = protocol::encode(
        2,
        9,
        &Body::Step {
            episode: 1,
            action: protocol::WireTensor::View(wm_core::Tensor::vector(vec![0.0, 1.0, 0.0]).view()),
        },
    );
    let (code, m) = ask("step", step[..step.len() - 5].to_vec());
    assert!(code == ErrorCode::Malformed && m.contains("truncated"), "{m}");
    let (code, m) = ask("step", step);
    assert_eq!(code, ErrorCode::NotOpen, "{m}");

    // The Python simulator offers paired topics, and an agent's steps go that way.
    let cfg = ZenohEnvConfig {
        id: "it-py-check".into(),
        connect: Some(vec![endpoint(17502)]),
        ..Default::default()
    };
    let mut env = RemoteEnv::with_agent(agent.clone(), cfg).unwrap();
    let (obs, _) = env.reset_owned(Some(2)).unwrap();
    for _ in 0..3 {
        env.step_owned(&wm_core::Tensor::vector(vec![0.0, 0.5, 0.0])).unwrap();
    }
    assert_eq!(obs.shape(), [96, 96, 3]);
    assert_eq!(agent.topic_requests(), 3);

    // Under the owner's agent id but outside its session: a step not sealed, one sealed with
    // another key, and an open are refused; the owner's session goes on.
    let owner = agent.id();
    let gas = wm_core::Tensor::vector(vec![0.0, 1.0, 0.0]);
    let raw_step = |seq: u64, key: Option<&SessionKey>| {
        protocol::encode_sealed(
            seq,
            owner,
            &Body::Step {
                episode: 1,
                action: protocol::WireTensor::View(gas.view()),
            },
            key,
        )
    };
    let (code, m) = ask("step", raw_step(1 << 40, None));
    assert!(code == ErrorCode::Unauthenticated && m.contains("not sealed"), "{m}");
    let hs = Handshake {
        secret: None,
        label: SIM_LABEL,
        context: "it-py-check",
        id: owner,
    };
    let (_, other_key) = hs.accept(&hs.hello());
    let (code, m) = ask("step", raw_step((1 << 40) + 1, Some(&other_key)));
    assert!(code == ErrorCode::Unauthenticated && m.contains("tag"), "{m}");
    let open = Body::Open {
        name: "an impostor".into(),
        hello: hs.hello(),
    };
    let (code, m) = ask("open", protocol::encode((1 << 40) + 2, owner, &open));
    assert!(code == ErrorCode::Busy && m.contains("busy"), "{m}");
    env.step_owned(&gas).unwrap();
}

#[test]
fn the_python_simulator_with_a_shared_secret_opens_only_for_agents_that_hold_it() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, secret: &str| {
        let p = dir.path().join(name);
        std::fs::write(&p, secret).unwrap();
        p
    };
    let good = write("good", "a shared secret of the deployment\n");
    let other = write("other", "another secret, just as long");
    let _sim = python_sim(
        "it-py-secret",
        17506,
        &["--no-render", "--zenoh-secret-file", good.to_str().unwrap()],
    );
    let cfg = |secret: Option<&std::path::Path>| ZenohEnvConfig {
        id: "it-py-secret".into(),
        connect: Some(vec![endpoint(17506)]),
        zenoh_secret_file: secret.map(|p| p.to_path_buf()),
        ..Default::default()
    };
    // Its spec says it needs a secret: an agent without one fails naming the key.
    let e = RemoteEnv::new(cfg(None)).unwrap_err().to_string();
    assert!(
        e.contains("requires the deployment's shared secret") && e.contains("zenoh_secret_file"),
        "{e}"
    );
    // Another secret: the simulator refuses the handshake.
    let e = RemoteEnv::new(cfg(Some(&other))).unwrap_err().to_string();
    assert!(e.contains("refused this agent") && e.contains("secret"), "{e}");
    // The same secret, given to a training run as env.zenoh_secret_file: it trains.
    let mut train = wmrun();
    train.args([
        "train",
        "--env",
        "zenoh:it-py-secret",
        "--policy",
        "random",
        "--set",
        &format!("env.{}", connect_set(17506)),
        "--set",
        &format!("env.zenoh_secret_file={:?}", good.to_str().unwrap()),
        "--set",
        "run.num_envs=1",
        "--set",
        "run.rollout_steps=100",
        "--set",
        "run.total_steps=200",
        "--set",
        "run.progress=false",
        "--set",
        &format!("run.out_dir={:?}", dir.path().join("runs").to_str().unwrap()),
    ]);
    let out = run(train, Duration::from_secs(240));
    let t = text(&out);
    assert!(out.status.success(), "{t}");
}

#[test]
fn training_against_the_python_simulator_survives_a_kill_and_restart() {
    let dir = tempfile::tempdir().unwrap();
    let mut sim = python_sim("it-py-train", 17503, &["--no-render"]);
    let mut train = wmrun();
    train.args([
        "train",
        "--env",
        "zenoh:it-py-train",
        "--policy",
        "random",
        "--set",
        &format!("env.{}", connect_set(17503)),
        "--set",
        "env.timeout=3.0",
        "--set",
        "env.reconnect_timeout=60.0",
        "--set",
        "run.num_envs=1",
        "--set",
        "run.rollout_steps=100",
        "--set",
        "run.total_steps=1500",
        "--set",
        "run.checkpoint_every=1",
        "--set",
        "run.progress=false",
        "--set",
        &format!("run.out_dir={:?}", dir.path().to_str().unwrap()),
    ]);
    let child = train.stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    let train_pid = child.id();
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(child.wait_with_output());
    });
    let kill_train = || {
        let _ = Command::new("kill").args(["-9", &train_pid.to_string()]).status();
    };
    // Wait for the first iterations, then kill the simulator mid-run and start it again.
    let lines = |p: &std::path::Path| std::fs::read_to_string(p).map(|s| s.lines().count()).unwrap_or(0);
    let deadline = Instant::now() + Duration::from_secs(120);
    let run_dir = loop {
        let found = std::fs::read_dir(dir.path())
            .ok()
            .and_then(|mut d| d.next())
            .and_then(|e| e.ok())
            .map(|e| e.path());
        if let Some(d) = found.filter(|d| lines(&d.join("metrics.jsonl")) >= 2) {
            break d;
        }
        if Instant::now() > deadline {
            kill_train();
            panic!("no training progress within 120 s in {}", dir.path().display());
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let before = lines(&run_dir.join("metrics.jsonl"));
    sim.kill();
    std::thread::sleep(Duration::from_millis(1500));
    let _sim2 = python_sim("it-py-train", 17503, &["--no-render"]);
    let out = match rx.recv_timeout(Duration::from_secs(240)) {
        Ok(out) => out.unwrap(),
        Err(_) => {
            kill_train();
            panic!("training did not finish within 240 s after the restart");
        }
    };
    let t = text(&out);
    assert!(out.status.success(), "{t}");
    assert!(t.contains("simulator `it-py-train` lost"), "the loss is logged: {t}");
    assert!(t.contains("Ending the episode as truncated"), "{t}");
    assert!(t.contains("answered after"), "the reconnection is logged: {t}");
    let metrics = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let after = metrics.lines().count();
    assert!(after == 15 && after > before, "{before} then {after} metrics lines");
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["env_steps"], 1500, "{last}");
    let ckpts = std::fs::read_dir(run_dir.join("checkpoints")).unwrap().count();
    assert!(ckpts > 0, "checkpoints were written");
}

#[test]
fn the_python_simulator_streams() {
    let _sim = python_sim(
        "it-py-stream",
        17504,
        &["--mode", "streaming", "--rate", "100", "--no-render"],
    );
    let agent = Agent::open(&NetConfig {
        connect: Some(vec![endpoint(17504)]),
        ..Default::default()
    })
    .unwrap();
    let mut client = StreamClient::connect(agent, "it-py-stream", Duration::from_secs(20), Limits::default()).unwrap();
    assert_eq!(client.spec().observation_space.shape(), vec![96, 96, 3]);
    let first = client.recv(Duration::from_secs(10)).unwrap().expect("an observation");
    assert_eq!(first.action_seq, 0);
    let gas = wm_core::Tensor::vector(vec![0.0, 1.0, 0.0]);
    let seq = client.send_action(gas.view()).unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    let mut stepped = 0;
    while stepped < 10 {
        assert!(
            Instant::now() < deadline,
            "only {stepped} observations applied action {seq}"
        );
        if let Some(o) = client.recv(Duration::from_secs(2)).unwrap()
            && o.action_seq == seq
            && o.step > 0
        {
            stepped += 1;
        }
    }
}
