//! Training through the gym bridge (issue 7), as a user runs it: highway-env's Grayscale
//! observation (channels-first stacked frames) through the paper's loop with `vae-mdnrnn`.
//! Needs the project venv and the bridge library beside the binary
//! (`target/debug/libwm_env_gym_cdylib.so`); `bash .ci/test` makes both.

mod common;

use common::run_ok;

#[test]
fn highway_grayscale_trains_through_ppo_latent_with_a_world_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let stdout = run_ok(&[
        "train",
        "--env",
        "gym:highway-fast-v0",
        "--policy",
        "ppo-latent",
        "--world-model",
        "vae-mdnrnn",
        "--set",
        "env.config={observation={type=\"GrayscaleObservation\", observation_shape=[64, 64], \
         stack_size=4, weights=[0.2989, 0.5870, 0.1140]}}",
        "--set",
        "pretrain.episodes=3",
        "--set",
        "world_model_training.seq_len=4",
        "--set",
        "world_model_training.batch=4",
        "--set",
        "run.num_envs=1",
        "--set",
        "run.rollout_steps=32",
        "--set",
        "run.total_steps=64",
        "--set",
        "run.progress=false",
        "--set",
        &format!("run.out_dir={out:?}"),
        "--set",
        "run.name=\"hw\"",
    ]);
    assert!(stdout.contains("trained 2 iterations, 64 env steps"), "{stdout}");
    let run = dir.path().join("hw");
    // The world model was made for the channels-first frames and pretrained on them.
    let config = std::fs::read_to_string(run.join("config.toml")).unwrap();
    assert!(config.contains("vae-mdnrnn"), "{config}");
    for f in [
        "pretrain/world_model.safetensors",
        "pretrain/reconstructions.png",
        "metrics.jsonl",
    ] {
        assert!(run.join(f).exists(), "{f} missing");
    }
    let metrics = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let last: serde_json::Value = serde_json::from_str(metrics.lines().last().unwrap()).unwrap();
    assert_eq!(last["env_steps"], 64);
    assert!(last["policy/loss/value"].as_f64().unwrap().is_finite(), "{last}");
}

/// `wmrun eval RUN --env gym:CarRacing-v3`: a run trained on wmrun's carracing (64-pixel
/// frames, an action repeat of 4, the `[steer, throttle]` head) drives Gymnasium's own
/// CarRacing through the bridge, seeded (the same seeds give the same returns, other seeds
/// others); a run of another env is refused, naming the option.
#[test]
fn a_carracing_run_drives_gymnasiums_carracing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    let train = |env: &str, name: &str, extra: &[&str]| {
        let mut a = vec![
            "train".to_string(),
            "--env".into(),
            env.into(),
            "--policy".into(),
            "random".into(),
            "--set".into(),
            "run.total_steps=16".into(),
            "--set".into(),
            "run.num_envs=1".into(),
            "--set".into(),
            "run.progress=false".into(),
            "--set".into(),
            format!("run.out_dir={out:?}"),
            "--set".into(),
            format!("run.name={name:?}"),
        ];
        for e in extra {
            a.extend(["--set".to_string(), e.to_string()]);
        }
        run_ok(&a);
        dir.path().join(name)
    };
    let car = train(
        "carracing",
        "car",
        &[
            "env.frame_size=64",
            "env.frame_skip=4",
            "env.max_steps=250",
            "env.throttle_axis=true",
        ],
    );
    let eval = |seed: &str, json: &str| {
        let json = dir.path().join(json);
        let stdout = run_ok(&[
            "eval",
            car.to_str().unwrap(),
            "--env",
            "gym:CarRacing-v3",
            "--episodes",
            "2",
            "--max-steps",
            "12",
            "--seed",
            seed,
            "--json",
            json.to_str().unwrap(),
        ]);
        assert!(stdout.contains("2 episodes, return"), "{stdout}");
        let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
        assert!(
            r["env"]
                .as_str()
                .unwrap()
                .starts_with("gym:CarRacing-v3 (as trained: 64 px, 4 frames"),
            "{r}"
        );
        assert_eq!(r["lengths"], serde_json::json!([12, 12]), "{r}");
        r["returns"].clone()
    };
    let a = eval("1000000", "a.json");
    assert_eq!(a, eval("1000000", "b.json"), "the same seeds, the same returns");
    assert_ne!(a, eval("1000005", "c.json"), "other seeds, other tracks");
    let reach = train("reach", "reach", &[]);
    let o = common::wmrun()
        .args([
            "eval",
            reach.to_str().unwrap(),
            "--env",
            "gym:CarRacing-v3",
            "--episodes",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--env") && err.contains("reach"), "{err}");
}
