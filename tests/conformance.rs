//! The conformance suite against every in-tree plugin, statically linked and loaded from its
//! cdylib, plus the C example plugin and the example user plugins.

mod common;

use common::{cdylib, compile_c_plugin};
use wm_core::check::{
    EnvCheckOptions, check_env, check_policy, check_world_model, default_spaces, default_world_model_spaces,
};
use wm_core::plugin::Json;
use wm_core::{EnvExt, PluginKind, PolicyContext, Tensor, WorldModelContext};
use wmrun::registry::{Entry, Registry};

/// Runs the suite on `e`. Family plugins (`gym:`) need a member name and are checked by
/// their own crates' tests.
fn check_entry(e: &Entry, spaces: &[(wm_core::Space, wm_core::Space)]) -> Vec<String> {
    let mut failures = Vec::new();
    if e.name.ends_with(':') {
        return failures;
    }
    let mut reports = Vec::new();
    match e.kind {
        PluginKind::Env => reports.push(check_env(
            &e.name,
            &mut || e.make_env(&Json::Null),
            &EnvCheckOptions::default(),
        )),
        PluginKind::Policy => {
            for (i, a) in spaces {
                let ctx = PolicyContext {
                    input_space: i.clone(),
                    action_space: a.clone(),
                    seed: 3,
                    planned_updates: None,
                };
                reports.push(check_policy(&e.name, &ctx, &mut || e.make_policy(&Json::Null, &ctx)));
            }
        }
        PluginKind::WorldModel => {
            for (o, a) in &default_world_model_spaces() {
                let ctx = WorldModelContext {
                    observation_space: o.clone(),
                    action_space: a.clone(),
                    seed: 3,
                };
                reports.push(check_world_model(&e.name, &ctx, &mut || {
                    e.make_world_model(&Json::Null, &ctx)
                }));
            }
        }
    }
    if !reports.is_empty() && reports.iter().all(|r| r.unsupported()) {
        failures.push(format!("{} ({}) supports none of the spaces tried", e.name, e.origin));
    }
    for r in reports {
        if !r.passed() {
            failures.push(format!("{} ({}):\n{r}", e.name, e.origin));
        }
    }
    failures
}

#[test]
fn every_builtin_plugin_passes_statically() {
    let r = Registry::builtin();
    assert!(r.entries().len() >= 3);
    let failures: Vec<String> = r
        .entries()
        .iter()
        .flat_map(|e| check_entry(e, &policy_spaces()))
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// Vector inputs and 64x64 frames (for pixel policies such as `ppo-pixels`), each with Box
/// and Discrete actions.
fn policy_spaces() -> Vec<(wm_core::Space, wm_core::Space)> {
    default_world_model_spaces()
}

#[test]
fn every_builtin_plugin_passes_from_its_cdylib() {
    let mut r = Registry::default();
    let libs = [
        "wm_env_reach_cdylib",
        "wm_env_carracing_cdylib",
        "wm_policy_random_cdylib",
        "wm_linear_wm_cdylib",
        "wm_vae_mdnrnn_cdylib",
        "wm_ppo_cdylib",
        "wm_env_gym_cdylib",
    ];
    for lib in libs {
        r.load_library(&cdylib(lib)).unwrap();
    }
    // `dream:` is the host's own family (it builds on the other plugins), not a library's;
    // `zenoh:` is linked into the binary only (no cdylib, so zenoh is built once).
    let names = |r: &Registry| -> Vec<(PluginKind, String)> {
        r.entries()
            .iter()
            .filter(|e| e.name != "dream:" && e.name != "zenoh:")
            .map(|e| (e.kind, e.name.clone()))
            .collect()
    };
    let (builtin_names, loaded) = (names(&Registry::builtin()), names(&r));
    assert_eq!(
        loaded, builtin_names,
        "the cdylibs provide the same plugins under the same names"
    );
    let failures: Vec<String> = r
        .entries()
        .iter()
        .flat_map(|e| check_entry(e, &policy_spaces()))
        .collect();
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

#[test]
fn static_and_dynamic_reach_give_bit_identical_episodes() {
    let mut dynamic = Registry::default();
    dynamic.load_library(&cdylib("wm_env_reach_cdylib")).unwrap();
    let cfg = serde_json::json!({"observation": "pixels", "pixel_size": 16});
    let mut a = Registry::builtin()
        .find(PluginKind::Env, "reach")
        .unwrap()
        .make_env(&cfg)
        .unwrap();
    let mut b = dynamic.find(PluginKind::Env, "reach").unwrap().make_env(&cfg).unwrap();
    let (oa, _) = a.reset_owned(Some(11)).unwrap();
    let (ob, _) = b.reset_owned(Some(11)).unwrap();
    assert!(oa.bitwise_eq(&ob));
    for k in 0..60 {
        let act = Tensor::vector(vec![((k % 7) as f32 - 3.0) / 3.0, 0.5]);
        let (oa, ta) = a.step_owned(&act).unwrap();
        let (ob, tb) = b.step_owned(&act).unwrap();
        assert!(oa.bitwise_eq(&ob), "step {k}");
        assert_eq!(ta.reward.to_bits(), tb.reward.to_bits());
        if ta.done() {
            break;
        }
    }
}

#[test]
fn the_c_plugin_passes() {
    let dir = tempfile::tempdir().unwrap();
    let lib = compile_c_plugin("examples/c-plugin/corridor.c", dir.path());
    let mut r = Registry::default();
    let added = r.load_library(&lib).unwrap();
    assert_eq!(added.len(), 1);
    assert_eq!(added[0].name, "corridor");
    let failures = check_entry(&added[0], &[]);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    // Its config goes through the C resolver.
    let resolved = added[0].resolve_config(&serde_json::json!({"length": 12})).unwrap();
    assert_eq!(resolved, serde_json::json!({"length": 12, "max_steps": 50}));
    let e = added[0].make_env(&serde_json::json!({"length": 1})).err().unwrap();
    assert!(
        matches!(&e, wm_core::Error::Config { key, .. } if key == "length"),
        "{e}"
    );
}

#[test]
fn the_example_user_plugins_pass() {
    let mut r = Registry::builtin();
    r.load_library(&cdylib("wmrun_example_custom_env")).unwrap();
    r.load_library(&cdylib("wmrun_example_custom_policy")).unwrap();
    let env = r.find(PluginKind::Env, "mountain-car").unwrap();
    assert!(check_entry(env, &[]).is_empty(), "{:?}", check_entry(env, &[]));
    let spec = env.make_env(&Json::Null).unwrap().spec();
    let mut spaces = default_spaces();
    spaces.push((spec.observation_space, spec.action_space));
    let policy = r.find(PluginKind::Policy, "hill-climb").unwrap();
    let failures = check_entry(policy, &spaces);
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}
