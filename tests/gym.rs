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
