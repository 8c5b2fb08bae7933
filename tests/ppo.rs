//! The PPO learners end to end through the `wmrun` binary: learning tests that can fail
//! (a stated return on the built-in `reach` env within a fixed budget), exact resume after a
//! SIGKILL, evaluation, and imagination running with a world model.

mod common;

use common::{run_err, run_ok, wmrun};
use std::path::Path;
use std::process::Stdio;
use std::time::{Duration, Instant};

fn args(list: &[&str], out_dir: &Path, name: &str) -> Vec<String> {
    let mut v: Vec<String> = list.iter().map(|s| s.to_string()).collect();
    for s in [
        format!("run.out_dir={:?}", out_dir.to_str().unwrap()),
        format!("run.name={name:?}"),
    ] {
        v.push("--set".into());
        v.push(s);
    }
    v
}

fn metrics(dir: &Path) -> Vec<serde_json::Map<String, serde_json::Value>> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut m: serde_json::Map<String, serde_json::Value> = serde_json::from_str(l).unwrap();
            m.retain(|k, _| !k.starts_with("time/") && k != "wall_time_s" && k != "steps_per_sec");
            m
        })
        .collect()
}

fn last_return(dir: &Path) -> f64 {
    metrics(dir).last().unwrap()["return_mean"].as_f64().unwrap()
}

const FAST: &[&str] = &[
    "--set",
    "run.progress=false",
    "--set",
    "policy.learning_rate=0.001",
    "--set",
    "policy.num_minibatches=4",
    "--set",
    "policy.update_epochs=4",
];

/// ppo-latent on reach's vector observations: a random policy scores about 0.2; reach's
/// reward threshold is 1.5. 40,960 steps take seconds.
#[test]
fn ppo_latent_learns_reach() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(
        &[
            "--env",
            "reach",
            "--policy",
            "ppo-latent",
            "--set",
            "run.total_steps=40960",
        ],
        dir.path(),
        "l",
    );
    a.extend(FAST.iter().map(|s| s.to_string()));
    run_ok(&a);
    let r = last_return(&dir.path().join("l"));
    assert!(
        r >= 1.5,
        "ppo-latent reached a mean return of {r}, expected at least 1.5"
    );
    // Evaluation with the deterministic policy on fresh seeds does as well.
    let out = run_ok(&[
        "eval".into(),
        dir.path().join("l").display().to_string(),
        "--episodes".into(),
        "20".into(),
    ]);
    let mean: f64 = out
        .split("return ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no mean return in: {out}"));
    assert!(mean >= 1.5, "eval mean {mean}: {out}");
}

/// The carracing recipe (action repeat 4, discrete actions, unclipped value loss, reward
/// and input normalisation, the early end of stalled training episodes) on carracing's cheap
/// vector observations: 40,960 decisions (164k frames) must drive a good part of the track
/// on 10 held-out tracks. Random driving scores about -50 and cannot pass 300; this
/// configuration (the recipe with the small, faster-learning `[64]` trunk at a constant lr
/// 3e-4, as vector observations need no precise line; the default's annealing over a run of
/// 20 updates halves its mean rate) measured 592 on these 10 tracks (release build,
/// 2026-12-18).
#[test]
fn ppo_latent_learns_to_drive_carracing_from_vector_observations() {
    let dir = tempfile::tempdir().unwrap();
    let a = args(
        &[
            "--env",
            "carracing",
            "--policy",
            "ppo-latent",
            "--world-model",
            "none",
            "--set",
            "env.observation=\"vector\"",
            "--set",
            "run.total_steps=40960",
            "--set",
            "policy.hidden=[64]",
            "--set",
            "policy.learning_rate=0.0003",
            "--set",
            "policy.anneal_updates=0",
            "--set",
            "eval.every=0",
            "--set",
            "run.progress=false",
        ],
        dir.path(),
        "car",
    );
    run_ok(&a);
    let run = dir.path().join("car");
    let out = run_ok(&["eval", run.to_str().unwrap(), "--episodes", "10"]);
    let report = common::eval_report(&run);
    let mean = report["mean"].as_f64().unwrap();
    assert!(
        mean >= 300.0,
        "eval mean {mean} on 10 held-out tracks, expected at least 300: {out}"
    );
    // Evaluation ran the unmodified env: 1000-frame episodes (250 decisions) unless a lap ended.
    assert_eq!(report["deterministic"], true);
    assert!(report["training_seeds_checked"].as_u64().unwrap() > 8, "{report}");
}

/// `run.stall_steps` ends training episodes only: with a limit of one step, every training
/// episode on reach ends at its first step without progress, while evaluation plays the
/// unmodified env to its own ends.
#[test]
fn stalled_episodes_end_in_training_only() {
    let dir = tempfile::tempdir().unwrap();
    let a = args(
        &[
            "--env",
            "reach",
            "--policy",
            "random",
            "--set",
            "run.total_steps=2000",
            "--set",
            "run.stall_steps=1",
            "--set",
            "run.progress=false",
        ],
        dir.path(),
        "s",
    );
    run_ok(&a);
    let run = dir.path().join("s");
    let train_len = metrics(&run).last().unwrap()["length_mean"].as_f64().unwrap();
    run_ok(&["eval", run.to_str().unwrap(), "--episodes", "10"]);
    let report = common::eval_report(&run);
    let lengths: Vec<u64> = report["lengths"]
        .as_array()
        .unwrap()
        .iter()
        .map(|l| l.as_u64().unwrap())
        .collect();
    let eval_len = lengths.iter().sum::<u64>() as f64 / lengths.len() as f64;
    assert!(
        train_len < 4.0,
        "training episodes were not cut: mean length {train_len}"
    );
    assert!(
        eval_len > 3.0 * train_len,
        "evaluation episodes (mean length {eval_len}) were cut like training ones ({train_len})"
    );
}

/// ppo-pixels (a small CNN) on reach's 16x16 pixel observations.
#[test]
fn ppo_pixels_learns_reach_from_pixels() {
    let dir = tempfile::tempdir().unwrap();
    let mut a = args(
        &[
            "--env",
            "reach",
            "--policy",
            "ppo-pixels",
            "--set",
            "env.observation=pixels",
            "--set",
            "env.pixel_size=16",
            "--set",
            "policy.conv_kernels=[4, 3]",
            "--set",
            "policy.conv_strides=[2, 1]",
            "--set",
            "policy.conv_channels=[8, 16]",
            "--set",
            "policy.hidden=[64]",
            "--set",
            "run.total_steps=25600",
        ],
        dir.path(),
        "p",
    );
    a.extend(FAST.iter().map(|s| s.to_string()));
    run_ok(&a);
    let r = last_return(&dir.path().join("p"));
    assert!(
        r >= 0.8,
        "ppo-pixels reached a mean return of {r}, expected at least 0.8 (random: about 0.2)"
    );
}

/// The whole loop with a world model (features, world-model updates, imagination) and the
/// driving recipe's options (input normalisation, the early end of stalled episodes,
/// evaluation during training) killed with SIGKILL after its first checkpoint and resumed
/// gives exactly the metrics of an uninterrupted run, and nothing checkpointed is lost.
#[test]
fn resume_after_sigkill_gives_the_same_curve() {
    let dir = tempfile::tempdir().unwrap();
    let common: Vec<&str> = vec![
        "--env",
        "reach",
        "--policy",
        "ppo-latent",
        "--world-model",
        "linear",
        "--set",
        "imagination.enabled=true",
        "--set",
        "world_model_training.every=2",
        "--set",
        "world_model_training.seq_len=8",
        "--set",
        "run.num_envs=3",
        "--set",
        "run.env_threads=2",
        "--set",
        "run.rollout_steps=64",
        "--set",
        "run.checkpoint_every=3",
        "--set",
        "run.total_steps=7680",
        "--set",
        "policy.normalize_rewards=true",
        "--set",
        "policy.normalize_inputs=true",
        "--set",
        "run.stall_steps=6",
        "--set",
        "eval.every=4",
        "--set",
        "eval.episodes=3",
    ];
    let mut a = args(&common, dir.path(), "whole");
    a.extend(FAST.iter().map(|s| s.to_string()));
    run_ok(&a);
    let whole = metrics(&dir.path().join("whole"));
    assert_eq!(whole.len(), 40);

    // The same run, killed once its first checkpoint is complete (and it may have gone on).
    let mut b = args(&common, dir.path(), "killed");
    b.extend(FAST.iter().map(|s| s.to_string()));
    let mut child = wmrun()
        .args(&b)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let run = dir.path().join("killed");
    let t0 = Instant::now();
    while !run.join("checkpoints/latest").exists() {
        assert!(t0.elapsed() < Duration::from_secs(120), "no checkpoint appeared");
        if child.try_wait().unwrap().is_some() {
            break;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = child.kill();
    child.wait().unwrap();
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    assert!(
        run.join("checkpoints")
            .join(latest.trim())
            .join("trainer.json")
            .exists()
    );
    assert_ne!(
        latest, "iter-00000040",
        "the run finished before it was killed: nothing was tested"
    );

    run_ok(&[
        "train".into(),
        "--resume".into(),
        run.display().to_string(),
        "--set".into(),
        "run.progress=false".into(),
    ]);
    let resumed = metrics(&run);
    assert_eq!(resumed.len(), whole.len());
    for (i, (x, y)) in whole.iter().zip(&resumed).enumerate() {
        assert_eq!(x, y, "iteration {} differs after resume", i + 1);
    }

    // Resuming a finished run with a larger budget trains on; a broken trainer.json is a clear error.
    run_ok(&[
        "train".into(),
        "--resume".into(),
        run.display().to_string(),
        "--set".into(),
        "run.total_steps=8256".into(),
        "--set".into(),
        "run.progress=false".into(),
    ]);
    assert_eq!(metrics(&run).len(), 43);
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    let tj = run.join("checkpoints").join(latest.trim()).join("trainer.json");
    std::fs::write(&tj, b"{ not json").unwrap();
    let err = run_err(&["train", "--resume", run.to_str().unwrap()]);
    assert!(err.contains("trainer.json") && err.contains("corrupt"), "{err}");
    assert_eq!(metrics(&run).len(), 43, "nothing already written is lost");
}

/// ppo-latent on frames without a world model is a clear error saying what to add.
#[test]
fn ppo_latent_on_frames_needs_a_world_model() {
    let dir = tempfile::tempdir().unwrap();
    let a = args(
        &[
            "--env",
            "reach",
            "--policy",
            "ppo-latent",
            "--set",
            "env.observation=pixels",
        ],
        dir.path(),
        "x",
    );
    let err = run_err(&a);
    assert!(err.contains("--world-model vae-mdnrnn"), "{err}");
}

/// `run.skip_tiles` on an env that does not report skipped tiles is a clear error naming
/// the key, the missing info and what to do, not a crash.
#[test]
fn skip_tiles_needs_an_env_that_reports_them() {
    let dir = tempfile::tempdir().unwrap();
    let a = args(
        &[
            "--env",
            "reach",
            "--policy",
            "random",
            "--set",
            "run.total_steps=200",
            "--set",
            "run.skip_tiles=4",
            "--set",
            "run.progress=false",
        ],
        dir.path(),
        "x",
    );
    let err = run_err(&a);
    assert!(
        err.contains("run.skip_tiles") && err.contains("tiles_skipped") && err.contains("run.skip_tiles = 0"),
        "{err}"
    );
}
