//! The gym bridge as a plugin library loaded into a host that does not link Python itself
//! (like `wmrun` built with `--no-default-features`): the library brings its own libpython,
//! opened `RTLD_LOCAL` by the loader, and numpy's C extensions must still resolve Python's
//! symbols.

use std::path::{Path, PathBuf};
use wm_core::check::{EnvCheckOptions, check_env};

/// `libwm_env_gym_cdylib.so` of this build (`target/<profile>/`), built by `cargo build --workspace`.
fn library() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/deps/<test>");
    let lib = dir.join("libwm_env_gym_cdylib.so");
    assert!(
        lib.exists(),
        "{} is missing: the plugin libraries are built by `cargo build --workspace`, which the test command (.ci/test) runs before `cargo test`",
        lib.display()
    );
    lib
}

#[test]
fn cartpole_through_the_plugin_library_passes_the_suite() {
    let handles = wm_abi::load_library(&library()).unwrap();
    let gym = handles.iter().find(|h| h.name == "gym:").expect("the gym: family");
    let config = serde_json::json!({"id": "CartPole-v1"});
    let resolved = gym.resolve_config(&config).unwrap();
    assert_eq!(resolved["deterministic"], serde_json::Value::Bool(true));
    let mut make = || gym.create_env(&config);
    let report = check_env("gym:CartPole-v1", &mut make, &EnvCheckOptions::default());
    assert!(report.passed(), "{report}");
    let e = gym
        .create_env(&serde_json::json!({"id": "CartPol-v1"}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("Close matches: CartPole-v1"), "{e}");
}
