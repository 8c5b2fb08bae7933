//! The corpus of broken plugins: each is rejected with the expected error, and the host
//! (this test process) survives every one of them.

mod common;

use common::{cdylib, compile_c_plugin};
use wm_core::check::{EnvCheckOptions, check_env};
use wm_core::plugin::Json;
use wm_core::{EnvExt, Error, PluginKind, Tensor};
use wmrun::registry::Registry;

fn broken() -> Registry {
    let mut r = Registry::default();
    r.load_library(&cdylib("wm_broken_plugins")).unwrap();
    r
}

fn report_of(r: &Registry, name: &str) -> wm_core::check::CheckReport {
    let e = r.find(PluginKind::Env, name).unwrap();
    check_env(name, &mut || e.make_env(&Json::Null), &EnvCheckOptions::default())
}

#[test]
fn the_unbroken_original_passes() {
    let r = report_of(&broken(), "walker");
    assert!(r.passed(), "{r}");
}

#[test]
fn a_panicking_step_is_caught_and_poisons_the_instance() {
    let r = broken();
    let report = report_of(&r, "broken-panic-step");
    let f = report
        .failure("200 steps from reset(seed=0)")
        .unwrap_or_else(|| panic!("{report}"));
    assert!(f.contains("plugin panicked: walker exploded at step 3"), "{f}");

    let mut env = r
        .find(PluginKind::Env, "broken-panic-step")
        .unwrap()
        .make_env(&Json::Null)
        .unwrap();
    env.reset_owned(Some(0)).unwrap();
    let a = Tensor::vector(vec![0.1]);
    env.step_owned(&a).unwrap();
    env.step_owned(&a).unwrap();
    let e = env.step_owned(&a).unwrap_err();
    assert!(matches!(&e, Error::Panic(m) if m.contains("exploded")), "{e}");
    assert!(matches!(env.step_owned(&a).unwrap_err(), Error::Poisoned(_)));
    assert!(
        matches!(env.reset_owned(Some(0)).unwrap_err(), Error::Poisoned(_)),
        "only destroy is allowed"
    );
    drop(env); // destroy still works
}

#[test]
fn a_statically_linked_panic_is_caught_by_the_checker() {
    let p = wm_broken_plugins::PLUGINS
        .iter()
        .find(|p| p.name == "broken-panic-step")
        .unwrap();
    let wm_core::Factory::Env(make) = p.factory else {
        panic!("an env")
    };
    let report = check_env(
        "broken-panic-step",
        &mut || make(&Json::Null),
        &EnvCheckOptions::default(),
    );
    assert!(
        report
            .failure("200 steps from reset(seed=0)")
            .unwrap()
            .contains("exploded"),
        "{report}"
    );
}

#[test]
fn a_nan_reward_is_rejected_naming_the_step() {
    let report = report_of(&broken(), "broken-nan-reward");
    let f = report
        .failure("200 steps from reset(seed=0)")
        .unwrap_or_else(|| panic!("{report}"));
    assert!(f.contains("returned reward NaN at step 5"), "{f}");
}

#[test]
fn a_wrong_observation_shape_is_an_error_not_a_crash() {
    let report = report_of(&broken(), "broken-wrong-shape");
    let f = report
        .failure("200 steps from reset(seed=0)")
        .unwrap_or_else(|| panic!("{report}"));
    assert!(f.contains("wrote 3 f32 values into a buffer of shape [2]"), "{f}");
}

#[test]
fn an_env_relying_on_its_old_buffer_fails_determinism() {
    // The checker hands it buffers full of noise: the elements it leaves unwritten show up as
    // non-finite values (NaN bit patterns) or as a difference between two identical runs.
    let report = report_of(&broken(), "broken-stale-buffer");
    let failures: Vec<String> = report.failures().map(|f| format!("{:?}", f.outcome)).collect();
    assert!(
        failures
            .iter()
            .any(|f| f.contains("non-finite observation") || f.contains("differ at observation")),
        "{report}"
    );
}

#[test]
fn a_nondeterministic_env_claiming_determinism_fails() {
    let report = report_of(&broken(), "broken-nondeterministic");
    let f = report
        .failure("same seed and actions give the same episode (same instance)")
        .unwrap_or_else(|| panic!("{report}"));
    assert!(f.contains("declared deterministic"), "{f}");
}

#[test]
fn a_rejected_config_names_the_key() {
    let r = broken();
    let e = r.find(PluginKind::Env, "broken-config").unwrap();
    let err = e.make_env(&serde_json::json!({"size": 99})).err().unwrap();
    assert!(
        matches!(&err, Error::Config { key, message } if key == "size" && message.contains("1..=10")),
        "{err}"
    );
    let err = e.make_env(&serde_json::json!({"sise": 3})).err().unwrap();
    assert!(matches!(&err, Error::Config { key, .. } if key == "sise"), "{err}");
    let err = e.resolve_config(&serde_json::json!({"size": "big"})).unwrap_err();
    assert!(matches!(&err, Error::Config { key, .. } if key == "size"), "{err}");
    assert!(e.make_env(&serde_json::json!({"size": 3})).is_ok());
}

#[test]
fn loader_errors_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let mut r = Registry::builtin();

    let e = r.load_library(&dir.path().join("missing.so")).unwrap_err().to_string();
    assert!(e.contains("no such file"), "{e}");

    let text = dir.path().join("libtext.so");
    std::fs::write(&text, "this is not an ELF file").unwrap();
    let e = r.load_library(&text).unwrap_err().to_string();
    assert!(e.contains("could not be loaded as a shared library"), "{e}");

    let e = r
        .load_library(&compile_c_plugin("tests/c/no_entry.c", dir.path()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("has no `wmrun_plugin_entry` symbol"), "{e}");

    let e = r
        .load_library(&compile_c_plugin("tests/c/wrong_abi.c", dir.path()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("ABI version 99") && e.contains("speaks version 1"), "{e}");

    let added = r
        .load_library(&compile_c_plugin("tests/c/null_table.c", dir.path()))
        .unwrap();
    let e = added[0].make_env(&Json::Null).err().unwrap().to_string();
    assert!(e.contains("has no `spec` function"), "{e}");

    // Tables that lie about their layout are refused before a pointer is read from them.
    let added = r
        .load_library(&compile_c_plugin("tests/c/odd_sizes.c", dir.path()))
        .unwrap();
    let e = added[0].make_env(&Json::Null).err().unwrap().to_string();
    assert!(
        e.contains("half-pointer") && e.contains("malformed env table") && e.contains("not a whole number"),
        "{e}"
    );
    let e = r
        .load_library(&compile_c_plugin("tests/c/misaligned.c", dir.path()))
        .unwrap_err()
        .to_string();
    assert!(e.contains("malformed plugin table") && e.contains("multiple of"), "{e}");

    let e = r.load_library(&cdylib("wm_env_reach_cdylib")).unwrap_err().to_string();
    assert!(
        e.contains("duplicate env plugin name `reach`") && e.contains("built-in"),
        "{e}"
    );

    // After all of that the registry still works.
    let env = r.find(PluginKind::Env, "reach").unwrap().make_env(&Json::Null);
    assert!(env.is_ok());
}

#[test]
fn a_dynamic_plugin_outlives_its_registry() {
    // Instances keep their library loaded: the registry (and its handles) may go first.
    let env = {
        let r = broken();
        r.find(PluginKind::Env, "walker")
            .unwrap()
            .make_env(&Json::Null)
            .unwrap()
    };
    let mut env = env;
    env.reset_owned(Some(1)).unwrap();
    env.step_owned(&Tensor::vector(vec![0.5])).unwrap();
}
