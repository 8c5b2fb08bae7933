//! The vector env's SAME_STEP autoreset contract and its thread-independence, on `reach`.

use wm_core::plugin::Json;
use wm_core::{EnvExt, PluginKind, Tensor, VecEnv};
use wmrun::registry::Registry;

fn reach_envs(n: usize, cfg: Json) -> Vec<Box<dyn wm_core::Env>> {
    let r = Registry::builtin();
    let e = r.find(PluginKind::Env, "reach").unwrap();
    (0..n).map(|_| e.make_env(&cfg).unwrap()).collect()
}

#[test]
fn same_step_autoreset_keeps_the_final_observation() {
    let cfg = serde_json::json!({"max_steps": 5});
    let mut v = VecEnv::new(reach_envs(2, cfg.clone()), 1).unwrap();
    v.reset(Some(3)).unwrap();
    // A single env driven with the same actions shows what the final observation must be.
    let mut single = reach_envs(1, cfg).remove(0);
    single.reset_owned(Some(3)).unwrap();
    let actions = Tensor::from_f32(&[2, 2], vec![0.0; 4]).unwrap();
    let mut last = None;
    for step in 1..=5 {
        let s = v.step(actions.view()).unwrap();
        let (obs, t) = single.step_owned(&Tensor::vector(vec![0.0, 0.0])).unwrap();
        last = Some(obs);
        assert_eq!(s.truncated[0], step == 5);
        assert_eq!(t.truncated, step == 5);
    }
    let fin = v.final_observations().view().row(0).unwrap().to_tensor();
    assert!(
        fin.bitwise_eq(last.as_ref().unwrap()),
        "final observation of the finished episode"
    );
    let now = v.observations().view().row(0).unwrap().to_tensor();
    assert!(
        !now.bitwise_eq(&fin),
        "the returned observation is already the next episode's first"
    );
    let eps = v.drain_episodes();
    assert_eq!(eps.len(), 2);
    assert!(eps.iter().all(|e| e.length == 5 && !e.terminated));
    assert!(v.drain_episodes().is_empty());
}

#[test]
fn threads_do_not_change_results() {
    let run = |threads: usize| {
        let mut v = VecEnv::new(
            reach_envs(
                4,
                serde_json::json!({"observation": "pixels", "pixel_size": 12, "max_steps": 7}),
            ),
            threads,
        )
        .unwrap();
        v.reset(Some(9)).unwrap();
        let mut obs = Vec::new();
        let mut rewards = Vec::new();
        for k in 0..30 {
            let a = Tensor::from_f32(&[4, 2], (0..8).map(|i| (((i + k) % 5) as f32 - 2.0) / 2.0).collect()).unwrap();
            let s = v.step(a.view()).unwrap();
            rewards.extend(s.rewards);
            obs.push(v.observations().clone());
        }
        (obs, rewards, v.drain_episodes())
    };
    let (o1, r1, e1) = run(1);
    let (o2, r2, e2) = run(3);
    assert_eq!(
        r1.iter().map(|r| r.to_bits()).collect::<Vec<_>>(),
        r2.iter().map(|r| r.to_bits()).collect::<Vec<_>>()
    );
    assert!(o1.iter().zip(&o2).all(|(a, b)| a.bitwise_eq(b)));
    assert_eq!(e1, e2);
}

#[test]
fn wrong_action_batch_is_an_error() {
    let mut v = VecEnv::new(reach_envs(2, Json::Null), 1).unwrap();
    v.reset(Some(0)).unwrap();
    let e = v
        .step(Tensor::from_f32(&[3, 2], vec![0.0; 6]).unwrap().view())
        .unwrap_err();
    assert!(e.to_string().contains("leading axis must be 2"), "{e}");
    let e = v.step(Tensor::from_i64(&[2], vec![0, 1]).unwrap().view()).unwrap_err();
    assert!(e.to_string().contains("wants f32 [2]"), "{e}");
}

#[test]
fn a_panic_in_a_worker_thread_is_an_error_naming_the_env() {
    let p = wm_broken_plugins::PLUGINS
        .iter()
        .find(|p| p.name == "broken-panic-step")
        .unwrap();
    let wm_core::Factory::Env(make) = p.factory else {
        panic!("an env")
    };
    let envs = (0..4).map(|_| make(&Json::Null).unwrap()).collect();
    let mut v = VecEnv::new(envs, 2).unwrap();
    v.reset(Some(0)).unwrap();
    let a = Tensor::from_f32(&[4, 1], vec![0.1; 4]).unwrap();
    v.step(a.view()).unwrap();
    v.step(a.view()).unwrap();
    let e = v.step(a.view()).unwrap_err();
    assert!(
        matches!(&e, wm_core::Error::Panic(m) if m.contains("env 0") && m.contains("exploded")),
        "{e}"
    );
    // The worker that owns envs 2 and 3 caught its panics too: the vector is still usable to
    // report errors (each env is now poisoned or needs a reset) rather than hanging.
    let e = v.step(a.view()).unwrap_err();
    assert!(!e.to_string().is_empty());
    drop(v); // joins the worker thread
}

#[test]
fn rendering_reaches_envs_on_worker_threads() {
    let mut v = VecEnv::new(reach_envs(3, serde_json::json!({"pixel_size": 16})), 3).unwrap();
    v.reset(Some(4)).unwrap();
    let mut single = reach_envs(1, serde_json::json!({"pixel_size": 16})).remove(0);
    single.reset_owned(Some(6)).unwrap();
    assert!(v.render(2).unwrap().bitwise_eq(&single.render_owned().unwrap()));
    assert!(v.render(3).is_err());
    v.close().unwrap();
}

/// Episode-seed mode: a vector rebuilt with `VecEnv::resume` from each env's episode index
/// and the actions of its current episode continues exactly like the original, on 1 and 2
/// threads, across automatic resets (carracing, whose episodes depend on their seed).
#[test]
fn resume_from_replays_continues_exactly() {
    use wm_core::vec_env::Replay;
    let r = Registry::builtin();
    let e = r.find(PluginKind::Env, "carracing").unwrap();
    let cfg = serde_json::json!({"observation": "vector", "max_steps": 7});
    let make = |n: usize| (0..n).map(|_| e.make_env(&cfg).unwrap()).collect::<Vec<_>>();
    let action = |t: usize, i: usize| Tensor::vector(vec![((t * 7 + i * 3) % 5) as f32 / 2.5 - 1.0, 0.6, 0.0]);
    for threads in [1, 2] {
        let n = 3;
        let mut a = VecEnv::with_episode_seeds(make(n), threads).unwrap();
        a.reset(Some(11)).unwrap();
        let mut replays: Vec<Replay> = (0..n)
            .map(|_| Replay {
                episode: 0,
                actions: vec![],
            })
            .collect();
        let batch = |t: usize| {
            let rows: Vec<Tensor> = (0..n).map(|i| action(t, i)).collect();
            Tensor::stack(&rows.iter().map(|x| x.view()).collect::<Vec<_>>()).unwrap()
        };
        for t in 0..17 {
            let s = a.step(batch(t).view()).unwrap();
            for (i, rep) in replays.iter_mut().enumerate() {
                if s.done(i) {
                    rep.episode += 1;
                    rep.actions.clear();
                } else {
                    rep.actions.push(action(t, i));
                }
            }
        }
        a.drain_episodes();
        let mut b = VecEnv::resume(make(n), threads, 11, &replays).unwrap();
        assert!(b.diverged().is_empty());
        assert!(a.observations().bitwise_eq(b.observations()), "threads {threads}");
        for t in 17..40 {
            let sa = a.step(batch(t).view()).unwrap();
            let sb = b.step(batch(t).view()).unwrap();
            assert_eq!(sa.rewards, sb.rewards, "step {t}");
            assert!(a.observations().bitwise_eq(b.observations()), "step {t}");
        }
        assert_eq!(a.drain_episodes(), b.drain_episodes());
    }
}

/// In episode-seed mode episodes differ from each other and do not depend on the thread count.
#[test]
fn episode_seeds_differ_per_env_and_episode() {
    use wm_core::vec_env::episode_seed;
    let s: std::collections::BTreeSet<u64> = (0..4)
        .flat_map(|i| (0..4).map(move |k| episode_seed(5, i, k)))
        .collect();
    assert_eq!(s.len(), 16);
    assert_ne!(episode_seed(5, 0, 0), episode_seed(6, 0, 0));
}

/// Two vectors of 2 envs seeded as slices 0..2 and 2..4 play exactly the episodes of one
/// vector of 4 (what rollout workers rely on); a slice seeded from 0 is not the second half.
#[test]
fn slices_of_a_vector_play_its_episodes() {
    let cfg = serde_json::json!({"max_steps": 7});
    let mut whole = VecEnv::with_episode_seeds(reach_envs(4, cfg.clone()), 1).unwrap();
    let mut lo = VecEnv::with_episode_seeds_from(reach_envs(2, cfg.clone()), 1, 0).unwrap();
    let mut hi = VecEnv::with_episode_seeds_from(reach_envs(2, cfg.clone()), 1, 2).unwrap();
    let mut wrong = VecEnv::with_episode_seeds_from(reach_envs(2, cfg), 1, 0).unwrap();
    for v in [&mut whole, &mut lo, &mut hi, &mut wrong] {
        v.reset(Some(11)).unwrap();
    }
    let half = |t: &Tensor, first: usize| -> Tensor {
        let rows: Vec<_> = (first..first + 2).map(|i| t.view().row(i).unwrap()).collect();
        Tensor::stack(&rows).unwrap()
    };
    let mut differs = false;
    // 20 steps cross two automatic resets of every env.
    for step in 0..20 {
        let a = Tensor::from_f32(&[4, 2], (0..8).map(|k| ((k + step) % 3) as f32 - 1.0).collect()).unwrap();
        let w = whole.step(a.view()).unwrap();
        let l = lo.step(half(&a, 0).view()).unwrap();
        let h = hi.step(half(&a, 2).view()).unwrap();
        wrong.step(half(&a, 2).view()).unwrap();
        assert_eq!(w.rewards[..2], l.rewards[..], "step {step}");
        assert_eq!(w.rewards[2..], h.rewards[..], "step {step}");
        assert!(
            half(whole.observations(), 0).bitwise_eq(lo.observations()),
            "step {step}"
        );
        assert!(
            half(whole.observations(), 2).bitwise_eq(hi.observations()),
            "step {step}"
        );
        differs |= !half(whole.observations(), 2).bitwise_eq(wrong.observations());
    }
    assert!(differs, "a slice seeded from env 0 must not replay envs 2..4");
}
