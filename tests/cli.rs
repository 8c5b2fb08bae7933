//! The `wmrun` binary end to end, as a user runs it.

mod common;

use common::{cdylib, wmrun};
use std::path::Path;

fn run_ok(args: &[&str]) -> String {
    let out = wmrun().args(args).output().unwrap();
    assert!(
        out.status.success(),
        "wmrun {args:?} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn metrics_without_timing(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let mut v: serde_json::Value = serde_json::from_str(l).unwrap();
            let m = v.as_object_mut().unwrap();
            m.remove("wall_time_s");
            m.remove("steps_per_sec");
            m.retain(|k, _| !k.starts_with("time/"));
            v
        })
        .collect()
}

#[test]
fn plugins_lists_builtins_and_loaded_libraries() {
    let lib = cdylib("wmrun_example_custom_env");
    let out = run_ok(&["plugins", "--plugin", lib.to_str().unwrap()]);
    assert!(out.contains("env          reach") && out.contains("built-in"), "{out}");
    assert!(
        out.contains("mountain-car") && out.contains(lib.to_str().unwrap()),
        "{out}"
    );
    let json: serde_json::Value = serde_json::from_str(&run_ok(&["plugins", "--json"])).unwrap();
    assert!(
        json.as_array()
            .unwrap()
            .iter()
            .any(|p| p["name"] == "linear" && p["kind"] == "world_model")
    );
}

#[test]
fn plugin_path_variable_loads_a_directory() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(cdylib("wmrun_example_custom_policy"), dir.path().join("libhill.so")).unwrap();
    let out = wmrun()
        .args(["plugins"])
        .env("WMRUN_PLUGIN_PATH", dir.path())
        .output()
        .unwrap();
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("hill-climb"));
}

#[test]
fn train_then_eval_writes_a_complete_run_directory() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().to_str().unwrap();
    let out = run_ok(&[
        "--env",
        "reach",
        "--policy",
        "random",
        "--world-model",
        "linear",
        "--set",
        "run.total_steps=2048",
        "--set",
        "run.num_envs=2",
        "--set",
        "run.rollout_steps=64",
        "--set",
        &format!("run.out_dir={out_dir:?}"),
        "--set",
        "run.name=\"t\"",
        "--set",
        "env.discrete=true",
        "--set",
        "eval.every=8",
        "--set",
        "eval.episodes=2",
        "--set",
        "eval.record=true",
    ]);
    assert!(out.contains("16 iterations, 2048 env steps"), "{out}");
    let run = dir.path().join("t");
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(
        config.contains("discrete = true") && config.contains("goal_radius = 0.1") && config.contains("ridge"),
        "resolved config with defaults:\n{config}"
    );
    assert_eq!(metrics_without_timing(&run).len(), 16);
    assert!(
        std::fs::read_to_string(run.join("curve.svg"))
            .unwrap()
            .starts_with("<svg")
    );
    let latest = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap();
    assert_eq!(latest, "iter-00000016");
    for f in ["policy.safetensors", "world_model.safetensors", "trainer.json"] {
        assert!(run.join("checkpoints").join(&latest).join(f).exists(), "{f}");
    }
    assert!(run.join("tensorboard").read_dir().unwrap().next().is_some());
    let gif = dir.path().join("episode.gif");
    let out = run_ok(&[
        "eval",
        run.to_str().unwrap(),
        "--episodes",
        "3",
        "--record",
        gif.to_str().unwrap(),
    ]);
    assert!(out.contains("3 episodes, return"), "{out}");
    assert!(std::fs::read(&gif).unwrap().starts_with(b"GIF89a"));
    // The run evaluated itself, so its agent is the best of those evaluations, with what it
    // scored and when; eval reports that checkpoint, its training steps, and checks the
    // range against every training episode of the run.
    let best: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("checkpoints/best/best.json")).unwrap()).unwrap();
    assert!([8, 16].contains(&best["iteration"].as_u64().unwrap()), "{best}");
    assert_eq!(
        best["env_steps"].as_u64().unwrap(),
        best["iteration"].as_u64().unwrap() * 128
    );
    assert_eq!(
        (best["validation_episodes"].as_u64(), best["validation_seed"].as_u64()),
        (Some(2), Some(2_000_000))
    );
    let report = common::eval_report(&run);
    assert_eq!(report["checkpoint"], "best", "{report}");
    assert_eq!(report["trained_env_steps"], best["env_steps"]);
    assert!(report["training_seeds_checked"].as_u64().unwrap() > 0, "{report}");
    let first = wm_core::vec_env::episode_seed(0, 1, 0).to_string();
    let o = wmrun()
        .args(["eval", run.to_str().unwrap(), "--episodes", "1", "--seed", &first])
        .output()
        .unwrap();
    assert_eq!(
        o.status.code(),
        Some(2),
        "a best agent's eval checks the training seeds too"
    );
    // Each evaluation during training recorded its first episode.
    for k in [8, 16] {
        let f = run.join("eval").join(format!("iter-{k:08}.gif"));
        assert!(std::fs::read(&f).unwrap().starts_with(b"GIF89a"), "{f:?}");
    }
    // ... and logged it to TensorBoard, which plays it.
    let events = run
        .join("tensorboard")
        .read_dir()
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let gifs: Vec<_> = wm_tensorboard::read_events(&events)
        .unwrap()
        .into_iter()
        .flat_map(|e| e.images)
        .filter(|(tag, ..)| tag == "eval/episode")
        .collect();
    assert_eq!(gifs.len(), 2);
    assert!(
        gifs.iter()
            .all(|(_, h, w, bytes)| *h > 0 && *w > 0 && bytes.starts_with(b"GIF89a"))
    );
    // A run whose files have the names of an earlier wmrun (`.ckpt`) still loads.
    let ckpt = run.join("checkpoints").join(&latest);
    for (new, old) in [
        ("policy.safetensors", "policy.ckpt"),
        ("world_model.safetensors", "world_model.ckpt"),
    ] {
        std::fs::rename(ckpt.join(new), ckpt.join(old)).unwrap();
    }
    let again = run_ok(&[
        "eval",
        run.to_str().unwrap(),
        "--episodes",
        "3",
        "--checkpoint",
        "latest",
    ]);
    assert_eq!(common::eval_report(&run)["checkpoint"], latest.as_str());
    // (The policy is `random`, so what this shows is that the old names load, not the scores.)
    assert!(again.contains("3 episodes, return"), "{again}");
}

#[test]
fn the_same_seed_gives_the_same_run_and_another_seed_another() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = format!("run.out_dir={:?}", dir.path().to_str().unwrap());
    let lib = cdylib("wmrun_example_custom_policy");
    let train = |name: &str, seed: u64, threads: usize| {
        run_ok(&[
            "--plugin",
            lib.to_str().unwrap(),
            "--env",
            "reach",
            "--policy",
            "hill-climb",
            "--set",
            "run.total_steps=3000",
            "--set",
            &out_dir,
            "--set",
            &format!("run.name={name:?}"),
            "--set",
            &format!("run.seed={seed}"),
            "--set",
            &format!("run.env_threads={threads}"),
        ]);
        metrics_without_timing(&dir.path().join(name))
    };
    let a = train("a", 5, 1);
    assert_eq!(a, train("b", 5, 2), "same seed, also with 2 env threads");
    assert_ne!(a, train("c", 6, 1));
}

#[test]
fn config_errors_name_the_key_and_exit_2() {
    let cwd = tempfile::tempdir().unwrap();
    let out = wmrun()
        .current_dir(cwd.path())
        .args(["--env", "reach", "--policy", "random", "--set", "env.goal_radus=0.3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("env.goal_radus") && err.contains("unknown field"), "{err}");
    // A run that fails at set-up leaves no (empty) run directory behind.
    let out = wmrun()
        .current_dir(cwd.path())
        .args(["--env", "reech", "--policy", "random"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(
        !cwd.path().join("runs/reech-random-s0").exists(),
        "a failed run left its directory behind"
    );

    let out = wmrun()
        .args(["--env", "reach", "--policy", "random", "--set", "run.num_envs=\"four\""])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("run.num_envs"));

    let out = wmrun().args(["--env", "reech", "--policy", "random"]).output().unwrap();
    assert!(String::from_utf8_lossy(&out.stderr).contains("Did you mean reach"));

    // Usage errors exit 2, as clap's own do; failures while running exit 1 (below and in
    // a_missing_plugin_file_is_a_clear_error).
    let out = wmrun().output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("nothing to do"));
    let out = wmrun().args(["eval", "--no-such-flag"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = wmrun().args(["eval", "/nonexistent/run"]).output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));

    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("c.toml");
    std::fs::write(
        &cfg,
        "[env]\nname = \"reach\"\n[policy]\nname = \"random\"\n[optimizer]\nlr = 1\n",
    )
    .unwrap();
    let out = wmrun().args(["--config", cfg.to_str().unwrap()]).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("`optimizer`") && err.contains("c.toml"), "{err}");
}

#[test]
fn check_exits_nonzero_on_a_broken_plugin_and_zero_on_a_good_one() {
    let broken = cdylib("wm_broken_plugins");
    let out = wmrun()
        .args(["check", "broken-nan-reward", "--plugin", broken.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("FAIL") && text.contains("reward NaN"), "{text}");

    let good = cdylib("wmrun_example_custom_env");
    let out = run_ok(&["check", good.to_str().unwrap()]);
    assert!(out.contains("all checks passed"), "{out}");
    let out = run_ok(&["check", "random", "--env", "reach"]);
    assert!(out.contains("all checks passed"), "{out}");
    let out = run_ok(&["check", "dream:reach", "--set", "world_model=\"linear\""]);
    assert!(out.contains("all checks passed"), "{out}");
}

#[test]
fn a_missing_plugin_file_is_a_clear_error() {
    let out = wmrun()
        .args(["plugins", "--plugin", "/nonexistent/libx.so"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such file"));
}

#[test]
fn collect_then_train_wm_writes_checkpoint_metrics_and_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    let out = run_ok(&[
        "collect",
        "--env",
        "reach",
        "--episodes",
        "6",
        "--chunk-episodes",
        "3",
        "--out",
        d,
        "--set",
        "env.observation=pixels",
        "--set",
        "env.pixel_size=64",
        "--set",
        "env.max_steps=12",
    ]);
    assert!(
        out.contains("wrote 6 episodes") && out.contains("2 chunk files"),
        "{out}"
    );
    // Appending adds chunks; a chunk cut short is refused by name while the others still load.
    run_ok(&[
        "collect",
        "--env",
        "reach",
        "--episodes",
        "2",
        "--chunk-episodes",
        "2",
        "--out",
        d,
        "--seed",
        "1",
        "--set",
        "env.observation=pixels",
        "--set",
        "env.pixel_size=64",
        "--set",
        "env.max_steps=12",
    ]);
    assert_eq!(wm_core::dataset::chunk_paths(&data).unwrap().len(), 3);

    let run = dir.path().join("wm");
    let out = run_ok(&[
        "train-wm",
        "--data",
        d,
        "--out",
        run.to_str().unwrap(),
        "--seq-len",
        "4",
        "--batch",
        "4",
        "--vae-epochs",
        "2",
        "--rnn-epochs",
        "2",
        "--set",
        "latent_dim=4",
        "--set",
        "hidden=16",
        "--set",
        "vae_batch=8",
    ]);
    assert!(out.contains("best held-out loss"), "{out}");
    let lines = std::fs::read_to_string(run.join("train_wm.jsonl")).unwrap();
    assert_eq!(lines.lines().count(), 4, "{lines}");
    assert!(lines.contains("\"phase\":\"representation\"") && lines.contains("\"phase\":\"dynamics\""));
    assert!(
        std::fs::read(run.join("reconstructions.png"))
            .unwrap()
            .starts_with(b"\x89PNG")
    );
    assert!(std::fs::read(run.join("dream.gif")).unwrap().starts_with(b"GIF89a"));
    assert!(run.join("world_model.safetensors").exists());

    // The trained model as an env: `dream:reach` passes the conformance suite, render included.
    let ckpt = format!("checkpoint={:?}", run.join("world_model.safetensors").to_str().unwrap());
    let out = run_ok(&[
        "check",
        "dream:reach",
        "--set",
        "base.observation=pixels",
        "--set",
        "base.pixel_size=64",
        "--set",
        "world_model_config.latent_dim=4",
        "--set",
        "world_model_config.hidden=16",
        "--set",
        &ckpt,
        "--set",
        "max_steps=30",
    ]);
    assert!(
        out.contains("all checks passed") && out.contains("ok    render"),
        "{out}"
    );
    // A checkpoint of another shape is a clear error, not a crash.
    let res = wmrun()
        .args([
            "check",
            "dream:reach",
            "--set",
            "base.observation=pixels",
            "--set",
            "base.pixel_size=64",
            "--set",
            &ckpt,
        ])
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&res.stdout).contains("latent_dim is 4 in the checkpoint but 32"));

    let last = wm_core::dataset::chunk_paths(&data).unwrap().pop().unwrap();
    let bytes = std::fs::read(&last).unwrap();
    std::fs::write(&last, &bytes[..bytes.len() / 2]).unwrap();
    let res = wmrun()
        .args([
            "train-wm",
            "--data",
            d,
            "--out",
            dir.path().join("wm2").to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(1));
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains(last.file_name().unwrap().to_str().unwrap()) && err.contains("truncated"),
        "{err}"
    );
    assert!(wm_core::dataset::read_chunk(&wm_core::dataset::chunk_paths(&data).unwrap()[0]).is_ok());
}

#[test]
fn train_wm_resume_continues_the_saved_run() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let d = data.to_str().unwrap();
    run_ok(&[
        "collect",
        "--env",
        "reach",
        "--episodes",
        "6",
        "--chunk-episodes",
        "3",
        "--out",
        d,
        "--set",
        "env.observation=pixels",
        "--set",
        "env.pixel_size=64",
        "--set",
        "env.max_steps=12",
    ]);
    let train = |run: &Path, rnn_epochs: &str, resume: bool| {
        let mut args = vec![
            "train-wm",
            "--data",
            d,
            "--out",
            run.to_str().unwrap(),
            "--seq-len",
            "4",
            "--batch",
            "4",
            "--vae-epochs",
            "2",
            "--rnn-epochs",
            rnn_epochs,
            "--patience",
            "5",
            "--set",
            "latent_dim=4",
            "--set",
            "hidden=16",
            "--set",
            "vae_batch=8",
        ];
        if resume {
            args.push("--resume");
        }
        wmrun().args(&args).output().unwrap()
    };
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    };
    let log = |run: &Path| std::fs::read_to_string(run.join("train_wm.jsonl")).unwrap();
    let epochs = |text: &str| -> Vec<(String, u64)> {
        text.lines()
            .map(|l| {
                let v: serde_json::Value = serde_json::from_str(l).unwrap();
                (v["phase"].as_str().unwrap().to_string(), v["epoch"].as_u64().unwrap())
            })
            .collect()
    };
    let files = |run: &Path| -> std::collections::BTreeMap<String, Vec<u8>> {
        std::fs::read_dir(run)
            .unwrap()
            .map(|e| {
                let e = e.unwrap();
                (
                    e.file_name().to_string_lossy().into_owned(),
                    std::fs::read(e.path()).unwrap(),
                )
            })
            .collect()
    };
    let rep = |e: u64| ("representation".to_string(), e);
    let dyn_ = |e: u64| ("dynamics".to_string(), e);

    // Two epochs of each phase, then resumed with four dynamics epochs in all.
    let a = dir.path().join("a");
    ok(train(&a, "2", false));
    let before = log(&a);
    assert_eq!(epochs(&before), [rep(1), rep(2), dyn_(1), dyn_(2)]);
    let last: serde_json::Value = serde_json::from_str(before.lines().last().unwrap()).unwrap();
    assert_eq!(
        last["improved"], true,
        "this seeded run's last epoch improves, so the checkpoint holds its final weights (else pick other settings)"
    );
    let reconstructions = std::fs::read(a.join("reconstructions.png")).unwrap();
    ok(train(&a, "4", true));
    let after = log(&a);
    assert!(
        after.starts_with(&before),
        "the lines already written stay:\n{before}\n---\n{after}"
    );
    assert_eq!(
        epochs(&after),
        [rep(1), rep(2), dyn_(1), dyn_(2), dyn_(3), dyn_(4)],
        "the epochs continue, the finished representation phase is not redone"
    );
    assert_eq!(std::fs::read(a.join("reconstructions.png")).unwrap(), reconstructions);
    assert!(std::fs::read(a.join("dream.gif")).unwrap().starts_with(b"GIF89a"));
    // Resuming loaded the saved weights and optimiser state: the same run in one go logs the same.
    let b = dir.path().join("b");
    ok(train(&b, "4", false));
    assert_eq!(after, log(&b), "resumed (left) and uninterrupted (right) runs differ");
    // Nothing left to do: nothing is trained or logged.
    ok(train(&a, "4", true));
    assert_eq!(log(&a), after);

    // A corrupt checkpoint is a clear error and every file stays as it was.
    std::fs::write(a.join("world_model.safetensors"), b"not a checkpoint").unwrap();
    let kept = files(&a);
    let out = train(&a, "6", true);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(a.join("world_model.safetensors").to_str().unwrap())
            && err.contains("not a readable safetensors checkpoint"),
        "{err}"
    );
    assert!(files(&a) == kept, "files changed by a failed resume");
    // So is a missing one (rather than going on from a fresh model).
    std::fs::remove_file(a.join("world_model.safetensors")).unwrap();
    let kept = files(&a);
    let out = train(&a, "6", true);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot resume") && err.contains("world_model.safetensors"),
        "{err}"
    );
    assert!(files(&a) == kept, "files changed by a failed resume");
    // And a directory without a saved state cannot be resumed.
    let out = train(&dir.path().join("none"), "2", true);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("train_wm_state.json"));
}

/// A second fresh run into a directory that holds a run is refused, names the ways out
/// (`--resume`, another name, `--overwrite`) and touches nothing; `--overwrite` replaces it.
#[test]
fn a_second_run_into_a_run_directory_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = format!("run.out_dir={:?}", dir.path().to_str().unwrap());
    let args = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = [
            "--env",
            "reach",
            "--policy",
            "random",
            "--set",
            "run.total_steps=512",
            "--set",
            &out_dir,
            "--set",
            "run.name=\"r\"",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let ok = |a: Vec<String>| run_ok(&a.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    ok(args(&[]));
    let run = dir.path().join("r");
    let snapshot = |p: &std::path::Path| -> Vec<(String, Vec<u8>)> {
        let mut files = vec![];
        for f in ["config.toml", "metrics.jsonl", "checkpoints/latest"] {
            files.push((f.to_string(), std::fs::read(p.join(f)).unwrap()));
        }
        files
    };
    let before = snapshot(&run);
    let out = wmrun().args(args(&["--set", "run.seed=9"])).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("already holds a run")
            && err.contains("--resume")
            && err.contains("run.name")
            && err.contains("--overwrite"),
        "{err}"
    );
    assert_eq!(snapshot(&run), before, "the first run was touched");
    ok(args(&["--set", "run.seed=9", "--overwrite"]));
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("seed = 9"), "{config}");
}

/// A 512-step `random` run on `reach` (2 envs) into `out/name`, for the tests that need a run.
fn quick_run(out: &Path, name: &str) {
    run_ok(&[
        "--env",
        "reach",
        "--policy",
        "random",
        "--set",
        "run.total_steps=512",
        "--set",
        "run.num_envs=2",
        "--set",
        &format!("run.out_dir={:?}", out.to_str().unwrap()),
        "--set",
        &format!("run.name={name:?}"),
    ]);
}

/// `wmrun train --resume` takes only the keys a resumed run may change, through the same
/// parser as a fresh run's `--set` (typed values, errors naming the key, exit status 2), and
/// trains further when given a larger `run.total_steps`.
#[test]
fn resume_takes_only_its_keys_through_the_config_parser() {
    let dir = tempfile::tempdir().unwrap();
    quick_run(dir.path(), "r");
    let run = dir.path().join("r");
    let run = run.to_str().unwrap();
    for (set, says) in [
        ("policy.seed=3", "policy.seed"),
        ("run.seed=3", "only run.total_steps and run.progress"),
        ("run.total_steps=\"many\"", "run.total_steps"),
        ("run.progress=1", "run.progress"),
    ] {
        let out = wmrun().args(["train", "--resume", run, "--set", set]).output().unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(says), "{set}: {err}");
    }
    let out = run_ok(&[
        "train",
        "--resume",
        run,
        "--set",
        "run.total_steps=1024",
        "--set",
        "run.progress=false",
    ]);
    assert!(out.contains("1024 env steps"), "{out}");
}

/// `wmrun eval` writes eval.json with the summary statistics, and refuses a seed range that
/// holds one of the run's training episodes.
#[test]
fn eval_writes_json_and_refuses_training_seeds() {
    let dir = tempfile::tempdir().unwrap();
    quick_run(dir.path(), "e");
    let first = wm_core::vec_env::episode_seed(0, 0, 0).to_string();
    let run = dir.path().join("e");
    let out = run_ok(&["eval", run.to_str().unwrap(), "--episodes", "4"]);
    assert!(out.contains("4 episodes, return") && out.contains("min "), "{out}");
    let report = common::eval_report(&run);
    assert_eq!(report["returns"].as_array().unwrap().len(), 4);
    for k in ["mean", "std", "min", "max", "seed", "checkpoint"] {
        assert!(!report[k].is_null(), "eval.json has no {k}: {report}");
    }
    // The first training episode of env 0 is seeded episode_seed(0, 0, 0).
    let out = wmrun()
        .args(["eval", run.to_str().unwrap(), "--episodes", "1", "--seed", &first])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("training episode") && err.contains(&first), "{err}");
}

/// `wmrun plot`: two seeds of one config and a third run become a chart with two lines (the
/// seeds as one, by their common name); the per-run curve is drawn too; a file that is
/// neither .png nor .svg is a usage error and a directory without metrics a runtime one.
#[test]
fn plot_draws_runs_side_by_side() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = format!("run.out_dir={:?}", dir.path().to_str().unwrap());
    let train = |name: &str, seed: &str, extra: &[&str]| {
        let name = format!("run.name={name:?}");
        let mut a = vec![
            "--env",
            "reach",
            "--policy",
            "random",
            "--seed",
            seed,
            "--set",
            "run.total_steps=1024",
            "--set",
            "run.progress=false",
            "--set",
            &out_dir,
            "--set",
            &name,
        ];
        a.extend_from_slice(extra);
        common::run_ok(&a);
    };
    train("a-s0", "0", &[]);
    train("a-s1", "1", &[]);
    train("b", "0", &["--set", "run.num_envs=2"]);
    let runs = ["a-s0", "a-s1", "b"].map(|r| dir.path().join(r).to_str().unwrap().to_string());
    for r in &runs {
        let png = std::fs::read(std::path::Path::new(r).join("curve.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let svg = std::fs::read_to_string(std::path::Path::new(r).join("curve.svg")).unwrap();
        assert!(
            svg.contains("env steps") && svg.contains("episode return"),
            "axis labels missing"
        );
    }
    let out = dir.path().join("cmp.png");
    let mut args = vec!["plot".to_string()];
    args.extend(runs.iter().cloned());
    args.extend(["--out".into(), out.to_str().unwrap().into()]);
    let stdout = common::run_ok(&args);
    assert!(stdout.contains("2 lines: a (2 seeds), b"), "{stdout}");
    let png = std::fs::read(&out).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let svg_out = dir.path().join("cmp.svg");
    args.pop();
    args.push(svg_out.to_str().unwrap().into());
    common::run_ok(&args);
    let svg = std::fs::read_to_string(&svg_out).unwrap();
    for text in ["env frames", "wall time (minutes)", "a (2 seeds)", "evaluation"] {
        assert!(svg.contains(text), "{text} missing from the chart");
    }
    let bad = wmrun().args(["plot", &runs[0], "--out", "x.jpg"]).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains(".svg or .png"));
    let missing = wmrun()
        .args(["plot", dir.path().to_str().unwrap(), "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(missing.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&missing.stderr).contains("metrics.jsonl"));
}

/// `wmrun export`: the files it promises, an existing OUT refused and kept unless
/// `--overwrite`, and a policy that cannot be exported an error that leaves nothing behind.
#[test]
fn export_writes_the_agent_and_refuses_to_clobber() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = format!("run.out_dir={:?}", dir.path().to_str().unwrap());
    let train = |policy: &str| {
        let name = format!("run.name={policy:?}");
        common::run_ok(&[
            "--env",
            "reach",
            "--policy",
            policy,
            "--set",
            "run.total_steps=512",
            "--set",
            "run.progress=false",
            "--set",
            &out_dir,
            "--set",
            &name,
        ]);
        dir.path().join(policy).to_str().unwrap().to_string()
    };
    let run = train("ppo-latent");
    let out = dir.path().join("exported");
    let out_s = out.to_str().unwrap();
    let stdout = common::run_ok(&["export", &run, out_s, "--trace-steps", "20"]);
    assert!(stdout.contains("policy.safetensors"), "{stdout}");
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("agent.json")).unwrap()).unwrap();
    assert_eq!(spec["format"], "wmrun-agent-v1");
    assert_eq!(spec["policy"]["name"], "ppo-latent");
    assert!(spec["world_model"].is_null());
    for f in ["policy.safetensors", "trace.safetensors"] {
        let bytes = std::fs::read(out.join(f)).unwrap();
        // safetensors: an 8-byte header length, then the JSON header with its metadata.
        let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
        let header = std::str::from_utf8(&bytes[8..8 + n]).unwrap();
        assert!(header.contains("__metadata__"), "{f}: {header}");
    }
    let before = std::fs::read(out.join("policy.safetensors")).unwrap();
    let again = wmrun().args(["export", &run, out_s]).output().unwrap();
    assert_eq!(again.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--overwrite"));
    assert_eq!(std::fs::read(out.join("policy.safetensors")).unwrap(), before);
    common::run_ok(&["export", &run, out_s, "--overwrite"]);
    assert!(
        !out.join("trace.safetensors").exists(),
        "--overwrite replaces the whole export"
    );

    let random = train("random");
    let none = dir.path().join("none");
    let res = wmrun()
        .args(["export", &random, none.to_str().unwrap()])
        .output()
        .unwrap();
    assert_eq!(res.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&res.stderr).contains("cannot be exported"));
    assert!(!none.exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".tmp"))
        .collect();
    assert!(leftovers.is_empty(), "temporary export directories left behind");
}

/// `wmrun config` names the preset file its defaults came from (a file in the repository
/// that people can read and copy), and says so when there is none.
#[test]
fn config_names_the_preset_file() {
    let out = run_ok(&["config", "--env", "carracing", "--policy", "ppo-latent"]);
    let file = out
        .lines()
        .next()
        .and_then(|l| l.split_whitespace().find(|w| w.starts_with("src/presets/")))
        .unwrap_or_else(|| panic!("no preset named:\n{out}"));
    assert!(Path::new(env!("CARGO_MANIFEST_DIR")).join(file).exists(), "{file}");
    assert!(out.contains("frame_skip = 4"), "{out}");
    let paper = run_ok(&[
        "config",
        "--env",
        "carracing",
        "--policy",
        "ppo-latent",
        "--preset",
        "paper",
    ]);
    assert!(
        paper
            .lines()
            .next()
            .unwrap()
            .contains("carracing-ppo-latent-paper.toml"),
        "{paper}"
    );
    let none = run_ok(&["config", "--env", "reach", "--policy", "random"]);
    assert!(none.lines().next().unwrap().contains("no preset"), "{none}");
    let off = run_ok(&[
        "config",
        "--env",
        "carracing",
        "--policy",
        "ppo-pixels",
        "--set",
        "run.presets=false",
    ]);
    assert!(off.lines().next().unwrap().contains("no preset"), "{off}");
}

/// The world-model update keys: `world_model_training.replay` mixes windows of the pretraining
/// episodes into each update (as many as the rollout gives, at 1.0), and
/// `world_model_training.until` stops the updates once the run has taken that many env steps,
/// and `world_model_training.anneal` shrinks them over the run. Without pretraining episodes
/// to replay, the run refuses to start and names the key.
#[test]
fn world_model_updates_replay_pretraining_and_stop_when_told() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path();
    let train = |name: &str, extra: &[&str]| {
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
        let sets = [
            "env.observation=\"pixels\"".to_string(),
            "env.pixel_size=64".into(),
            "run.total_steps=768".into(),
            "run.num_envs=2".into(),
            "run.rollout_steps=128".into(),
            "world_model_training.every=1".into(),
            "run.progress=false".into(),
            format!("run.out_dir={:?}", out.to_str().unwrap()),
            format!("run.name={name:?}"),
        ];
        for s in sets.iter().map(String::as_str).chain(extra.iter().copied()) {
            c.args(["--set", s]);
        }
        c.output().unwrap()
    };
    let trained = |name: &str, extra: &[&str]| {
        let o = train(name, extra);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        metrics_without_timing(&out.join(name))
    };
    let m = trained(
        "replay",
        &[
            "pretrain.episodes=2",
            "world_model_training.replay=1.0",
            "world_model_training.until=512",
        ],
    );
    assert_eq!(m.len(), 3, "768 steps of 2 x 128");
    for x in &m[..2] {
        let fresh = x["world_model/sequences"].as_f64().unwrap();
        assert!(fresh > 0.0, "{x}");
        assert_eq!(x["world_model/replayed_sequences"].as_f64(), Some(fresh), "{x}");
    }
    // Iteration 3 starts at 512 env steps: no update.
    assert!(m[2].get("world_model/sequences").is_none(), "{}", m[2]);

    // `world_model_training.anneal`: the refit after iteration i of 4 trains on the first
    // round((1 - i / 4) * k) of the k batches it drew, and the last iteration has none.
    let m = trained(
        "anneal",
        &[
            "run.total_steps=1024",
            "pretrain.episodes=2",
            "world_model_training.replay=1.0",
            "world_model_training.anneal=true",
            "world_model_training.batch=2",
        ],
    );
    assert_eq!(m.len(), 4, "1024 steps of 2 x 128");
    for (i, x) in m[..3].iter().enumerate() {
        let drawn = x["world_model/batches_drawn"].as_f64().unwrap();
        assert!(drawn >= 2.0, "{x}");
        let keep = 1.0 - (i + 1) as f64 / 4.0;
        assert_eq!(x["world_model/batches"].as_f64(), Some((drawn * keep).round()), "{x}");
    }
    assert!(m[3].get("world_model/batches").is_none(), "{}", m[3]);

    // The last iteration never updates the world model (no policy update would follow it),
    // and an evaluation sees the world model its policy has just learnt from: iteration 1's
    // evaluation is the same, bit for bit, whether iteration 1 updates the world model after
    // it (`every = 1`) or not (`every = 2`).
    let evals =
        |name: &str, every: &str| trained(name, &["run.total_steps=512", every, "eval.every=1", "eval.episodes=3"]);
    let each = evals("each", "world_model_training.every=1");
    let second = evals("second", "world_model_training.every=2");
    assert_eq!(each.len(), 2);
    assert!(each[0].get("world_model/sequences").is_some(), "{}", each[0]);
    assert!(
        each[1].get("world_model/sequences").is_none(),
        "the last iteration: {}",
        each[1]
    );
    assert!(second[0].get("world_model/sequences").is_none(), "{}", second[0]);
    assert_eq!(
        each[0]["eval/return_mean"], second[0]["eval/return_mean"],
        "iteration 1's evaluation must not see its world-model update"
    );

    let o = train("none", &["world_model_training.replay=1.0"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(
        err.contains("world_model_training.replay") && err.contains("pretrain"),
        "{err}"
    );
}

/// `eval.keep` keeps every evaluated agent as `checkpoints/eval-N`, with what it scored,
/// and `run.keep_checkpoints = 0` every periodic checkpoint: each kept agent, evaluated
/// afterwards on the validation tracks, scores what it scored during the run, to the bit, and
/// track by track what the run wrote in `eval/iter-N.json`.
#[test]
fn kept_evaluations_and_checkpoints_can_be_evaluated_afterwards() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = format!("run.out_dir={:?}", dir.path().to_str().unwrap());
    let mut args = vec!["--env", "reach", "--policy", "ppo-latent"];
    for s in [
        "run.total_steps=1536",
        "run.num_envs=2",
        "run.rollout_steps=64",
        "run.name=\"k\"",
        "run.progress=false",
        "run.checkpoint_every=3",
        "run.keep_checkpoints=0",
        "eval.every=4",
        "eval.episodes=3",
        "eval.keep=true",
        out_dir.as_str(),
    ] {
        args.extend(["--set", s]);
    }
    run_ok(&args);
    let run = dir.path().join("k");
    let validation: Vec<(u64, f64)> = metrics_without_timing(&run)
        .iter()
        .filter_map(|m| Some((m["iteration"].as_u64()?, m.get("eval/return_mean")?.as_f64()?)))
        .collect();
    assert_eq!(
        validation.iter().map(|v| v.0).collect::<Vec<_>>(),
        [4, 8, 12],
        "{validation:?}"
    );
    let distinct: std::collections::BTreeSet<u64> = validation.iter().map(|v| v.1.to_bits()).collect();
    assert!(
        distinct.len() > 1,
        "the agent should change between evaluations: {validation:?}"
    );
    let ckpts = run.join("checkpoints");
    for (it, mean) in &validation {
        let name = format!("eval-{it:08}");
        let info: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(ckpts.join(&name).join("best.json")).unwrap()).unwrap();
        assert_eq!(
            (info["iteration"].as_u64(), info["validation_mean"].as_f64()),
            (Some(*it), Some(*mean))
        );
        let json = dir.path().join(format!("{name}.json"));
        run_ok(&[
            "eval",
            run.to_str().unwrap(),
            "--checkpoint",
            &name,
            "--episodes",
            "3",
            "--seed",
            "2000000",
            "--json",
            json.to_str().unwrap(),
        ]);
        let report: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(report["mean"].as_f64(), Some(*mean), "{name}: {report}");
        // The run wrote every validation track's return; they are the afterwards eval's.
        let own_file = run.join(format!("eval/iter-{it:08}.json"));
        let own: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&own_file).unwrap()).unwrap();
        assert_eq!(
            (
                &own["returns"],
                &own["lengths"],
                own["mean"].as_f64(),
                own["seed"].as_u64()
            ),
            (&report["returns"], &report["lengths"], Some(*mean), Some(2_000_000)),
            "{}",
            own_file.display()
        );
    }
    let best = validation
        .iter()
        .fold(validation[0], |b, v| if v.1 > b.1 { *v } else { b });
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ckpts.join("best/best.json")).unwrap()).unwrap();
    assert_eq!(info["iteration"].as_u64(), Some(best.0));
    for it in [3, 6, 9, 12] {
        assert!(ckpts.join(format!("iter-{it:08}/trainer.json")).exists(), "iter-{it}");
    }
}
