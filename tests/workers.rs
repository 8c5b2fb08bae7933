//! Rollout workers (`wmrun worker`) and their learner (`run.workers.count`), as separate
//! processes on loopback: two workers train `ppo-latent` on `reach` as well as one process
//! does at the same budget, a worker killed mid-run is replaced without losing the run, and a
//! worker without a learner, or one too many, gets a clear error. Every test has its own
//! ports; every child is killed when its test ends.

#![cfg(feature = "zenoh")]

mod common;

use common::wmrun;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A child killed when dropped; its stderr goes to a file shown on failure.
struct Proc {
    child: Child,
    log: PathBuf,
    what: String,
}

impl Proc {
    fn spawn(mut cmd: Command, log: PathBuf, what: &str) -> Proc {
        let f = std::fs::File::create(&log).unwrap();
        let child = cmd
            .stdout(Stdio::null())
            .stderr(f)
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        Proc {
            child,
            log,
            what: what.into(),
        }
    }

    fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for the process to end successfully within `timeout`.
    fn wait_ok(&mut self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                assert!(st.success(), "{} failed ({st}):\n{}", self.what, self.log());
                return;
            }
            assert!(
                Instant::now() < deadline,
                "{} did not finish within {timeout:?}:\n{}",
                self.what,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Waits for `needle` in the log.
    fn wait_log(&self, needle: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while !self.log().contains(needle) {
            assert!(
                Instant::now() < deadline,
                "{} logged no `{needle}` within {timeout:?}:\n{}",
                self.what,
                self.log()
            );
            std::thread::sleep(Duration::from_millis(100));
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

const TRAIN: &[&str] = &[
    "--env",
    "reach",
    "--policy",
    "ppo-latent",
    "--set",
    "run.total_steps=40960",
    "--set",
    "run.progress=false",
    "--set",
    "policy.learning_rate=0.001",
    "--set",
    "policy.num_minibatches=4",
    "--set",
    "policy.update_epochs=4",
];

fn train_cmd(out: &Path, name: &str, extra: &[String]) -> Command {
    let mut c = wmrun();
    c.arg("train").args(TRAIN);
    for s in [
        format!("run.out_dir={:?}", out.to_str().unwrap()),
        format!("run.name={name:?}"),
    ] {
        c.args(["--set", &s]);
    }
    c.args(extra);
    c
}

fn learner_sets(port: u16, extra: &[&str]) -> Vec<String> {
    let mut v = vec![
        "--set".to_string(),
        "run.workers.count=2".into(),
        "--set".into(),
        format!("run.workers.listen=[\"tcp/127.0.0.1:{port}\"]"),
        "--set".into(),
        format!("run.workers.name=\"t{port}\""),
    ];
    for e in extra {
        v.push("--set".into());
        v.push(e.to_string());
    }
    v
}

fn worker(dir: &Path, port: u16, tag: &str) -> Proc {
    let mut c = wmrun();
    c.args([
        "worker",
        "--learner",
        &format!("t{port}"),
        "--connect",
        &format!("tcp/127.0.0.1:{port}"),
        "--progress",
        "false",
        "--timeout",
        "120",
    ]);
    Proc::spawn(c, dir.join(format!("worker-{tag}.log")), &format!("worker {tag}"))
}

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

fn last_return(dir: &Path) -> f64 {
    metrics(dir).last().unwrap()["return_mean"].as_f64().unwrap()
}

/// The same budget in one process and over two workers: both learn `reach` (a random policy
/// scores about 0.2, the threshold is 1.5), the returns agree within noise, every iteration
/// got both rollouts, the workers played the same number of env steps, and a second run over
/// workers repeats the first exactly.
#[test]
fn two_workers_train_as_well_as_one_process() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let mut single = Proc::spawn(train_cmd(out, "single", &[]), out.join("single.log"), "the single run");
    single.wait_ok(Duration::from_secs(600));

    let port = 17450;
    let distributed = |name: &str| {
        let mut learner = Proc::spawn(
            train_cmd(out, name, &learner_sets(port, &[])),
            out.join(format!("{name}.log")),
            "the learner",
        );
        let mut w0 = worker(out, port, &format!("{name}-0"));
        let mut w1 = worker(out, port, &format!("{name}-1"));
        learner.wait_ok(Duration::from_secs(600));
        w0.wait_ok(Duration::from_secs(30));
        w1.wait_ok(Duration::from_secs(30));
        (learner.log(), w0.log())
    };
    let (log, w0_log) = distributed("dist");
    // Rollouts are merged in worker order and every draw is seeded: a second run is the same.
    distributed("again");
    let strip = |mut v: Vec<serde_json::Value>| {
        for m in &mut v {
            m.as_object_mut()
                .unwrap()
                .retain(|k, _| !k.starts_with("time/") && k != "wall_time_s" && k != "steps_per_sec");
        }
        v
    };
    assert_eq!(
        strip(metrics(&out.join("dist"))),
        strip(metrics(&out.join("again"))),
        "two runs over workers with one seed differ"
    );

    let (s, d) = (out.join("single"), out.join("dist"));
    let (ms, md) = (metrics(&s), metrics(&d));
    assert_eq!(ms.len(), md.len(), "iterations");
    for m in &md {
        assert_eq!(m["workers/rollouts"], 2.0, "{m}");
        assert_eq!(m["workers/stale"], 0.0, "{m}");
    }
    assert_eq!(ms.last().unwrap()["env_steps"], md.last().unwrap()["env_steps"]);
    let (rs, rd) = (last_return(&s), last_return(&d));
    eprintln!("mean return: one process {rs:.3}, two workers {rd:.3}");
    assert!(rs >= 1.5, "the single run reached {rs}");
    assert!(rd >= 1.5, "the run over two workers reached {rd}, the single run {rs}");
    assert!(
        (rs - rd).abs() <= 0.3,
        "single {rs} vs workers {rd}: more than noise apart"
    );
    assert!(
        log.contains("joined as index 0") && log.contains("joined as index 1"),
        "{log}"
    );
    assert!(w0_log.contains("the run is finished"), "{w0_log}");
}

/// A worker killed with SIGKILL mid-run frees its index; the learner learns from the other
/// worker's rollouts meanwhile (logged as missing), a new worker takes the index, and the
/// run ends normally.
#[test]
fn a_killed_worker_is_replaced() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let port = 17452;
    let mut learner = Proc::spawn(
        train_cmd(
            out,
            "dist",
            &learner_sets(port, &["run.workers.timeout_s=2", "run.total_steps=20480"]),
        ),
        out.join("learner.log"),
        "the learner",
    );
    let mut w0 = worker(out, port, "0");
    let mut w1 = worker(out, port, "1");
    learner.wait_log("joined as index 1", Duration::from_secs(60));
    // Let a few iterations pass, then kill worker 1 in the middle of whatever it does.
    let deadline = Instant::now() + Duration::from_secs(120);
    while !out.join("dist/metrics.jsonl").exists()
        || std::fs::read_to_string(out.join("dist/metrics.jsonl"))
            .unwrap()
            .lines()
            .count()
            < 3
    {
        assert!(Instant::now() < deadline, "no iterations:\n{}", learner.log());
        std::thread::sleep(Duration::from_millis(50));
    }
    w1.kill();
    learner.wait_log("is gone; its index is free", Duration::from_secs(30));
    learner.wait_log("learning from the 1 that came", Duration::from_secs(60));
    let mut w2 = worker(out, port, "2");
    learner.wait_ok(Duration::from_secs(600));
    w0.wait_ok(Duration::from_secs(30));
    w2.wait_ok(Duration::from_secs(30));
    let m = metrics(&out.join("dist"));
    assert_eq!(m.len(), 20480usize.div_ceil(4 * 128), "every iteration ran");
    assert!(
        m.iter().any(|x| x["workers/rollouts"] == 1.0),
        "some iteration learned from one worker"
    );
    assert_eq!(m.last().unwrap()["workers/rollouts"], 2.0, "the new worker took over");
    // The new worker took the index of the killed one (either could have joined first).
    let log = learner.log();
    let freed = log
        .split("(index ")
        .nth(1)
        .and_then(|r| r.split(')').next())
        .unwrap_or_else(|| panic!("no freed index in:\n{log}"));
    assert!(
        w2.log().contains(&format!("worker {freed} of 2")),
        "{}\n{log}",
        w2.log()
    );
}

/// A worker with no learner says so within its timeout; a third worker for a learner of two
/// is refused, naming the limit.
#[test]
fn worker_errors_name_the_cause() {
    let out = wmrun()
        .args([
            "worker",
            "--connect",
            "tcp/127.0.0.1:17459",
            "--timeout",
            "2",
            "--progress",
            "false",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("no learner `wmrun` answered within 2 s"), "{err}");

    let dir = tempfile::tempdir().unwrap();
    let port = 17454;
    let _learner = Proc::spawn(
        train_cmd(dir.path(), "dist", &learner_sets(port, &[])),
        dir.path().join("learner.log"),
        "the learner",
    );
    let _w0 = worker(dir.path(), port, "0");
    let _w1 = worker(dir.path(), port, "1");
    _learner.wait_log("joined as index 1", Duration::from_secs(60));
    let out = wmrun()
        .args([
            "worker",
            "--learner",
            &format!("t{port}"),
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--timeout",
            "20",
            "--progress",
            "false",
        ])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("has its 2 workers already"), "{err}");
}

/// A learner whose envs do not split evenly over its workers says so before it starts.
#[test]
fn uneven_workers_are_a_config_error() {
    let dir = tempfile::tempdir().unwrap();
    let out = train_cmd(dir.path(), "x", &learner_sets(17456, &["run.workers.count=3"]))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("run.workers.count") && err.contains("num_envs = 4"),
        "{err}"
    );
}

/// The paper's loop over workers with a real world model: its 22 MB checkpoint goes to the
/// workers (large messages must not stall zenoh's one runtime thread), they send frames back
/// every iteration but the last, and the learner trains the world model and imagines from
/// them.
#[test]
fn the_world_model_loop_runs_over_workers() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let port = 17458;
    let mut c = wmrun();
    c.args([
        "train",
        "--env",
        "reach",
        "--policy",
        "ppo-latent",
        "--world-model",
        "vae-mdnrnn",
    ]);
    for s in [
        "env.observation=\"pixels\"".to_string(),
        "env.pixel_size=64".into(),
        "run.total_steps=1024".into(),
        "run.progress=false".into(),
        "pretrain.episodes=2".into(),
        "world_model_training.every=1".into(),
        "imagination.enabled=true".into(),
        format!("run.out_dir={:?}", out.to_str().unwrap()),
        "run.name=\"wm\"".into(),
    ] {
        c.args(["--set", &s]);
    }
    c.args(learner_sets(port, &[]));
    let mut learner = Proc::spawn(c, out.join("learner.log"), "the learner");
    let mut w0 = worker(out, port, "0");
    let mut w1 = worker(out, port, "1");
    learner.wait_ok(Duration::from_secs(600));
    w0.wait_ok(Duration::from_secs(30));
    w1.wait_ok(Duration::from_secs(30));
    let m = metrics(&out.join("wm"));
    assert_eq!(m.len(), 2);
    for x in &m {
        assert_eq!(x["workers/rollouts"], 2.0, "{x}");
        assert!(x["imagined/updates"].as_f64().unwrap() > 0.0, "{x}");
    }
    // The workers' frames refit the world model; the last iteration never refits (no policy
    // update would follow it).
    assert!(m[0]["world_model/sequences"].as_f64().unwrap() > 0.0, "{}", m[0]);
    assert!(m[1].get("world_model/sequences").is_none(), "{}", m[1]);
}

/// A peer that joins as a worker and answers every version with a rollout of another shape
/// (no steps, no envs) is left out like a missing worker: the learner says so, learns from the
/// real worker's rollouts, and the run ends normally.
#[test]
fn a_misshapen_rollout_is_left_out_not_merged() {
    use wm_env_zenoh::NetConfig;
    use wm_workers::{Next, WorkerLink};
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let port = 17453;
    let mut learner = Proc::spawn(
        train_cmd(
            out,
            "dist",
            &learner_sets(port, &["run.workers.timeout_s=20", "run.total_steps=4096"]),
        ),
        out.join("learner.log"),
        "the learner",
    );
    let net = NetConfig {
        connect: Some(vec![format!("tcp/127.0.0.1:{port}")]),
        ..Default::default()
    };
    let (link, welcome) = WorkerLink::join(&net, &format!("t{port}"), "rogue", Duration::from_secs(60)).unwrap();
    let mut w = worker(out, port, "real");
    let rogue = std::thread::spawn(move || {
        let mut have = 0;
        let mut sent = 0;
        while let Ok(Next::Weights(weights)) = link.next_weights(have, None) {
            have = weights.version;
            let empty =
                wm_core::TensorDict::new().with("ppo/log_probs", wm_core::Tensor::from_f32(&[0, 0], vec![]).unwrap());
            match link.send_rollout(welcome.index, have, empty) {
                Ok(None) => sent += 1,
                _ => break,
            }
        }
        sent
    });
    learner.wait_ok(Duration::from_secs(600));
    w.wait_ok(Duration::from_secs(30));
    let sent = rogue.join().unwrap();
    assert!(sent >= 1, "the rogue sent nothing:\n{}", learner.log());
    let log = learner.log();
    assert!(
        log.contains("sent a rollout of shape Some([0, 0])") && log.contains("left out"),
        "{log}"
    );
    let m = metrics(&out.join("dist"));
    assert_eq!(m.len(), 4096usize.div_ceil(4 * 128), "every iteration ran");
    assert!(
        m.iter().all(|x| x["workers/rollouts"] == 1.0),
        "only the real worker's rollouts were used"
    );
}
