//! The bridge end to end, through the plugin's factory as the host uses it: space conversion
//! for each kind of space, values in both directions, seeding, errors (Python exceptions with
//! their tracebacks, unknown ids, missing modules) and the conformance suite on real
//! gymnasium envs.
//!
//! Needs a Python with gymnasium (and box2d, highway-env for the slow tests): the project's
//! `.venv` (made by `.ci/test` from `requirements.txt`) is found automatically.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::{Value, json};
use std::path::PathBuf;
use wm_core::check::{EnvCheckOptions, check_env};
use wm_core::plugin::Factory;
use wm_core::space::Bounds;
use wm_core::{DType, Env, EnvExt, EnvGuard, Error, Info, Json, Result, Space, Tensor};

fn factory() -> fn(&Json) -> Result<Box<dyn Env>> {
    match wm_env_gym::PLUGINS[0].factory {
        Factory::Env(f) => f,
        _ => unreachable!("gym: is an env plugin"),
    }
}

fn test_py_dir() -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/py")
        .display()
        .to_string()
}

/// Makes `gym:<id>` with `extra` config keys, as `--env gym:<id>` would.
fn make(id: &str, extra: Value) -> Result<Box<dyn Env>> {
    let mut cfg = json!({"id": id, "sys_path": [test_py_dir()]});
    for (k, v) in extra.as_object().cloned().unwrap_or_default() {
        cfg[k] = v;
    }
    factory()(&cfg)
}

fn spaces_env(obs: &str, action: &str) -> Box<dyn Env> {
    make(
        "wm_test_envs:WmTest/Spaces-v0",
        json!({"kwargs": {"obs": obs, "action": action}}),
    )
    .unwrap_or_else(|e| panic!("obs={obs} action={action}: {e}"))
}

fn values(t: &Tensor) -> Vec<f64> {
    let v = t.view();
    (0..v.numel()).map(|i| v.get_f64(i)).collect()
}

fn flat_list(v: &Value) -> Vec<f64> {
    match v {
        Value::Array(a) => a.iter().flat_map(flat_list).collect(),
        Value::Number(n) => vec![n.as_f64().unwrap()],
        Value::Bool(b) => vec![*b as u8 as f64],
        other => panic!("not a number: {other}"),
    }
}

/// Resets and steps a few times, checking every observation against what the Python env
/// says it produced (`raw` or gymnasium's own `flatten`), through `f`.
fn check_observations(env: &mut Box<dyn Env>, expect: impl Fn(&Info) -> Vec<f64>) {
    let spec = env.spec();
    let (obs, info) = env.reset_owned(Some(3)).unwrap();
    assert!(
        spec.observation_space.contains(obs.view()),
        "{:?}",
        spec.observation_space.why_not_contains(obs.view())
    );
    assert_eq!(values(&obs), expect(&info), "after reset");
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for step in 0..5 {
        let a = spec.action_space.sample(&mut rng);
        let (obs, t) = env.step_owned(&a).unwrap();
        assert!(spec.observation_space.contains(obs.view()), "step {step}");
        assert_eq!(values(&obs), expect(&t.info), "step {step}");
    }
}

#[test]
fn box_spaces_convert_and_cast() {
    let _serial = serial();
    let mut env = spaces_env("box_f64", "discrete");
    let spec = env.spec();
    let Space::Box(b) = &spec.observation_space else {
        panic!()
    };
    assert_eq!((b.dtype, b.shape.clone()), (DType::F32, vec![2]));
    assert_eq!(b.low.at(1), 0.1f32 as f64, "float64 bounds are rounded to f32");
    assert_eq!(b.high.at(1), f64::INFINITY);
    check_observations(&mut env, |info| {
        flat_list(&info["raw"]).into_iter().map(|x| x as f32 as f64).collect()
    });

    let mut env = spaces_env("box_u8", "discrete");
    assert_eq!(
        env.spec().observation_space,
        Space::uniform_box(&[2, 3, 3], DType::U8, 0.0, 255.0)
    );
    check_observations(&mut env, |info| flat_list(&info["raw"]));

    let mut env = spaces_env("box_i32", "discrete");
    assert_eq!(
        env.spec().observation_space,
        Space::uniform_box(&[4], DType::I64, -5.0, 5.0)
    );
    check_observations(&mut env, |info| flat_list(&info["raw"]));
}

#[test]
fn discrete_and_multi_discrete_observations() {
    let _serial = serial();
    let mut env = spaces_env("discrete", "discrete");
    assert_eq!(env.spec().observation_space, Space::Discrete { n: 7, start: -3 });
    check_observations(&mut env, |info| flat_list(&info["raw"]));

    // nvec [[3, 4], [2, 5]] with start [[1, 0], [0, -2]]: flattened, shifted to start at 0.
    let mut env = spaces_env("multi_discrete", "discrete");
    assert_eq!(
        env.spec().observation_space,
        Space::MultiDiscrete { nvec: vec![3, 4, 2, 5] }
    );
    let start = [1.0, 0.0, 0.0, -2.0];
    check_observations(&mut env, |info| {
        flat_list(&info["raw"]).iter().zip(start).map(|(v, s)| v - s).collect()
    });
}

#[test]
fn dict_and_tuple_observations_flatten_like_gymnasium() {
    let _serial = serial();
    let mut env = spaces_env("dict", "discrete");
    let spec = env.spec();
    // Sorted keys: angle (1), gear (one-hot 4), sensors (3 bytes, one-hots 2 + 3), velocity (2).
    assert_eq!(spec.observation_space.shape(), vec![1 + 4 + 3 + 5 + 2]);
    let layout = &spec.metadata["observation_layout"];
    let paths: Vec<&str> = layout
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e["path"].as_str().unwrap())
        .collect();
    assert_eq!(paths, ["angle", "gear", "sensors.0", "sensors.1", "velocity"]);
    check_observations(&mut env, |info| {
        flat_list(&info["flat"]).into_iter().map(|x| x as f32 as f64).collect()
    });

    let mut env = spaces_env("tuple", "discrete");
    assert_eq!(env.spec().observation_space.shape(), vec![3 + 4]);
    check_observations(&mut env, |info| {
        flat_list(&info["flat"]).into_iter().map(|x| x as f32 as f64).collect()
    });
}

#[test]
fn unsupported_spaces_are_named() {
    let _serial = serial();
    let e = make(
        "wm_test_envs:WmTest/Spaces-v0",
        json!({"kwargs": {"obs": "multi_binary"}}),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("MultiBinary space MultiBinary(4) is not supported"), "{e}");
    let e = make("wm_test_envs:WmTest/Spaces-v0", json!({"kwargs": {"action": "dict"}}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("Dict and Tuple action spaces are not supported"), "{e}");
}

/// Steps once with `action` and returns what the Python env received.
fn received(obs: &str, action_space: &str, action: Tensor) -> (Value, String, String, Value) {
    let mut env = EnvGuard::new(spaces_env(obs, action_space)).unwrap();
    let mut buf = env.spec_ref().observation_space.zeros();
    env.reset(Some(0), &Info::new(), buf.view_mut()).unwrap();
    let t = env.step(action.view(), buf.view_mut()).unwrap();
    (
        t.info["action"].clone(),
        t.info["action_type"].as_str().unwrap().to_string(),
        t.info["action_dtype"].as_str().unwrap().to_string(),
        t.info["action_shape"].clone(),
    )
}

#[test]
fn actions_reach_python_in_the_env_dtype_and_shape() {
    let _serial = serial();
    let (a, ty, _, _) = received("box_f64", "discrete", Tensor::scalar_i64(12));
    assert_eq!((a, ty.as_str()), (json!(12), "int"));

    let (a, ty, dtype, shape) = received("box_f64", "box_f32", Tensor::vector(vec![0.25, -0.5, 1.0]));
    assert_eq!(
        (a, ty.as_str(), dtype.as_str(), shape),
        (json!([0.25, -0.5, 1.0]), "ndarray", "float32", json!([3]))
    );

    let action = Tensor::from_f32(&[2, 2], vec![0.5, -0.25, 0.125, 1.0]).unwrap();
    let (a, _, dtype, shape) = received("box_f64", "box_f64", action);
    assert_eq!(
        (a, dtype.as_str(), shape),
        (json!([[0.5, -0.25], [0.125, 1.0]]), "float64", json!([2, 2]))
    );

    // MultiDiscrete([3, 4], start=[-1, 2]): the host's [2, 0] is Python's [1, 2].
    let env = spaces_env("box_f64", "multi_discrete");
    assert_eq!(env.spec().action_space, Space::MultiDiscrete { nvec: vec![3, 4] });
    let (a, _, dtype, _) = received("box_f64", "multi_discrete", Tensor::from_i64(&[2], vec![2, 0]).unwrap());
    assert_eq!((a, dtype.as_str()), (json!([1, 2]), "int64"));
}

#[test]
fn wrong_buffers_and_actions_are_errors_not_panics() {
    let _serial = serial();
    let mut env = spaces_env("box_f64", "box_f32");
    let mut wrong = Tensor::zeros(DType::U8, &[2]);
    let e = env.reset(Some(0), &Info::new(), wrong.view_mut()).unwrap_err();
    assert!(matches!(e, Error::Shape(_)), "{e}");
    let mut obs = env.spec().observation_space.zeros();
    env.reset(Some(0), &Info::new(), obs.view_mut()).unwrap();
    let e = env.step(Tensor::scalar_i64(1).view(), obs.view_mut()).unwrap_err();
    assert!(matches!(e, Error::Shape(_)), "{e}");
    let e = env.render(wrong.view_mut()).unwrap_err();
    assert!(matches!(e, Error::Shape(_)), "{e}");
}

#[test]
fn reset_options_and_render_cross() {
    let _serial = serial();
    let mut env = spaces_env("box_f64", "discrete");
    let mut options = Info::new();
    options.insert("level".into(), json!(3));
    let mut obs = env.spec().observation_space.zeros();
    let info = env.reset(Some(1), &options, obs.view_mut()).unwrap();
    assert_eq!(info["options"], json!({"level": 3}));
    assert_eq!(env.spec().render_size, Some([4, 6]));
    let frame = env.render_owned().unwrap();
    assert_eq!(frame.as_u8().unwrap()[(6 + 2) * 3], 200);
    let no_render = make("wm_test_envs:WmTest/Spaces-v0", json!({"render": false})).unwrap();
    assert_eq!(no_render.spec().render_size, None);
}

fn rollout(env: &mut Box<dyn Env>, seed: u64, steps: usize) -> Vec<Tensor> {
    let spec = env.spec();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut out = vec![env.reset_owned(Some(seed)).unwrap().0];
    for _ in 0..steps {
        let a = spec.action_space.sample(&mut rng);
        let (obs, t) = env.step_owned(&a).unwrap();
        out.push(obs);
        if t.done() {
            out.push(env.reset_owned(None).unwrap().0);
        }
    }
    out
}

#[test]
fn cartpole_is_deterministic_under_seeding() {
    let _serial = serial();
    let mut a = make("CartPole-v1", json!({})).unwrap();
    let mut b = make("CartPole-v1", json!({})).unwrap();
    assert!(a.spec().deterministic);
    assert_eq!(a.spec().max_episode_steps, Some(500));
    assert_eq!(a.spec().action_space, Space::discrete(2));
    let ra = rollout(&mut a, 11, 300);
    let rb = rollout(&mut b, 11, 300);
    assert!(
        ra.iter().zip(&rb).all(|(x, y)| x.bitwise_eq(y)),
        "same seed, same episode"
    );
    let rc = rollout(&mut a, 12, 300);
    assert!(
        !ra.iter().zip(&rc).all(|(x, y)| x.bitwise_eq(y)),
        "another seed, another episode"
    );
    // The first reset without a seed uses the config's seed.
    let mut c = make("CartPole-v1", json!({"seed": 11})).unwrap();
    let (first, _) = c.reset_owned(None).unwrap();
    assert!(first.bitwise_eq(&ra[0]));
}

#[test]
fn python_exception_in_step_carries_its_traceback_and_the_host_survives() {
    let _serial = serial();
    let env = make("wm_test_envs:WmTest/Failing-v0", json!({"kwargs": {"fail_at": 3}})).unwrap();
    let mut env = EnvGuard::new(env).unwrap();
    let mut obs = env.spec_ref().observation_space.zeros();
    let a = Tensor::scalar_i64(1);
    for round in 0..2 {
        env.reset(Some(round), &Info::new(), obs.view_mut()).unwrap();
        env.step(a.view(), obs.view_mut()).unwrap();
        env.step(a.view(), obs.view_mut()).unwrap();
        let e = env.step(a.view(), obs.view_mut()).unwrap_err();
        let Error::Other(text) = &e else {
            panic!("expected Error::Other, got {e:?}")
        };
        for needle in [
            "Python raised an exception in step()",
            "Traceback (most recent call last)",
            "wm_test_envs.py",
            "in _explode",
            "ValueError: boom at step 3",
        ] {
            assert!(text.contains(needle), "missing {needle:?} in:\n{text}");
        }
        // The guard demands a reset after a failed step; the env works again after it.
        assert!(matches!(env.step(a.view(), obs.view_mut()), Err(Error::NeedsReset(_))));
    }
    assert!(make("CartPole-v1", json!({})).is_ok(), "the interpreter still works");
}

#[test]
fn unknown_ids_list_close_matches() {
    let _serial = serial();
    let e = make("CartPol-v1", json!({})).err().unwrap().to_string();
    assert!(e.contains("unknown gymnasium id `CartPol-v1`"), "{e}");
    assert!(e.contains("Close matches: CartPole-v1"), "{e}");
    let e = make("carracing-v3", json!({})).err().unwrap().to_string();
    assert!(e.contains("CarRacing-v3"), "{e}");
}

#[test]
fn missing_modules_name_their_pip_package() {
    let _serial = serial();
    let e = make("wm_test_envs:WmTest/NeedsBox2D-v0", json!({}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("DependencyNotInstalled"), "{e}");
    assert!(e.contains("pip install \"gymnasium[box2d]\""), "{e}");
    assert!(e.contains("Python module `Box2D` is missing"), "{e}");
    let e = make("wm_test_envs:WmTest/NeedsHighway-v0", json!({}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("pip install \"highway-env\""), "{e}");
    let e = make("wm_no_such_module:Thing-v0", json!({})).err().unwrap().to_string();
    assert!(e.contains("Python module `wm_no_such_module` is missing"), "{e}");
    assert!(e.contains("pip install wm_no_such_module"), "{e}");
}

#[test]
fn bad_python_setting_is_a_config_error() {
    let _serial = serial();
    // The interpreter may already be set up by another test; either way a python path that
    // does not exist is refused and names the key.
    let e = make("CartPole-v1", json!({"python": "/nonexistent/venv"}))
        .err()
        .unwrap();
    assert!(matches!(&e, Error::Config { key, .. } if key == "python"), "{e}");
}

/// One test at a time: they share one interpreter, and gymnasium's envs share pygame's
/// global state. An env's `close()` calls `pygame.quit()`, so another env resetting at that
/// moment in another thread fails (`pygame.error: font not initialized`), and
/// `CarRacing-v3` frames differ by 1 in a few pixels while another env runs beside it (two
/// CarRacing instances in two Python threads do it in plain Python too; seen on an AMD EPYC
/// machine). Each test holds this lock for as long as its envs live.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Takes [`SERIAL`] (a test that panicked still leaves it usable).
fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|e| e.into_inner())
}

fn conformance(id: &str, extra: Value) {
    let mut build = || make(id, extra.clone());
    let report = check_env(&format!("gym:{id}"), &mut build, &EnvCheckOptions::default());
    assert!(report.passed(), "{report}");
    eprintln!("{report}");
}

#[test]
fn conformance_cartpole() {
    let _serial = serial();
    conformance("CartPole-v1", json!({}));
}

/// Every env of `KNOWN_DETERMINISTIC` but CarRacing (its own test) passes the suite with
/// determinism declared, which is what backs that list.
#[test]
fn conformance_known_deterministic_envs() {
    let _serial = serial();
    for id in [
        "MountainCar-v0",
        "MountainCarContinuous-v0",
        "Acrobot-v1",
        "Pendulum-v1",
        "LunarLander-v3",
        "FrozenLake-v1",
        "FrozenLake8x8-v1",
        "Taxi-v4",
        "Blackjack-v1",
    ] {
        let env = make(id, json!({})).unwrap_or_else(|e| panic!("{id}: {e}"));
        assert!(env.spec().deterministic, "{id}");
        conformance(id, json!({}));
    }
}

/// Slow (about half a minute: gymnasium renders every CarRacing frame in Python).
#[test]
fn slow_conformance_carracing() {
    let _serial = serial();
    let env = make("CarRacing-v3", json!({})).unwrap();
    let spec = env.spec();
    assert_eq!(
        spec.observation_space,
        Space::uniform_box(&[96, 96, 3], DType::U8, 0.0, 255.0)
    );
    assert_eq!(
        spec.action_space,
        Space::Box(wm_core::BoxSpace {
            shape: vec![3],
            dtype: DType::F32,
            low: Bounds::PerElement(vec![-1.0, 0.0, 0.0]),
            high: Bounds::Scalar(1.0),
        })
    );
    assert!(spec.deterministic);
    drop(env);
    conformance("CarRacing-v3", json!({}));
}

/// Slow (highway-env steps at about 20/s). Not declared deterministic.
#[test]
fn slow_conformance_highway_fast() {
    let _serial = serial();
    let env = make("highway-fast-v0", json!({})).unwrap();
    assert!(!env.spec().deterministic);
    assert_eq!(env.spec().action_space, Space::discrete(5));
    drop(env);
    conformance("highway-fast-v0", json!({}));
}

/// highway-env's `config` table is applied before the spaces are read.
#[test]
fn slow_highway_config_changes_the_spaces() {
    let _serial = serial();
    let env = make(
        "highway-fast-v0",
        json!({"config": {"observation": {"type": "Kinematics", "vehicles_count": 7}, "action": {"type": "ContinuousAction"}}}),
    )
    .unwrap();
    let spec = env.spec();
    assert_eq!(spec.observation_space.shape(), vec![7, 5]);
    assert_eq!(spec.action_space.shape(), vec![2]);
    assert_eq!(spec.action_space.dtype(), DType::F32);
    let e = make("CartPole-v1", json!({"config": {"x": 1}}))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("has no configure() method"), "{e}");
}
