use super::*;
use crate::config::{Anneal, BoxHead};
use wm_core::{DType, Tensor, check};

fn ctx(input: Space, action: Space) -> PolicyContext {
    PolicyContext {
        input_space: input,
        action_space: action,
        seed: 7,
        planned_updates: None,
    }
}

fn vector(n: usize) -> Space {
    Space::uniform_box(&[n], DType::F32, f64::NEG_INFINITY, f64::INFINITY)
}

fn t1(v: Vec<f32>) -> CTensor {
    let n = v.len();
    CTensor::from_vec(v, n, &Device::Cpu).unwrap()
}

fn s(x: &CTensor) -> f64 {
    scalar(x).unwrap()
}

/// The clipped surrogate and the clipped value loss on hand-made numbers.
#[test]
fn clipped_objective_by_hand() {
    let cfg = PpoConfig {
        clip_coef: 0.2,
        ..PpoConfig::latent()
    };
    // ratios e^0.5 = 1.6487 (clipped to 1.2 when A > 0), e^-0.5 = 0.6065 (clipped to 0.8 when A < 0),
    // and 1.0.
    let logp = t1(vec![0.5, -0.5, 0.0]);
    let old = t1(vec![0.0, 0.0, 0.0]);
    let adv = t1(vec![1.0, -2.0, 3.0]);
    let v = t1(vec![1.0, 0.0, 5.0]);
    let old_v = t1(vec![0.0, 0.0, 5.0]);
    let ret = t1(vec![2.0, 1.0, 5.0]);
    let (pg, vl, _) = losses(&cfg, &logp, &old, &adv, &v, &old_v, &ret).unwrap();
    // element 0: max(-1*1.6487, -1*1.2) = -1.2; element 1: max(2*0.6065, 2*0.8) = 1.6;
    // element 2: -3.
    let want = (-1.2 + 1.6 - 3.0) / 3.0;
    assert!((s(&pg) - want).abs() < 1e-5, "{} vs {want}", s(&pg));
    // values: element 0: unclipped (1-2)^2 = 1, clipped v = 0 + clip(1, -.2, .2) = 0.2: (0.2-2)^2 = 3.24 -> 3.24
    // element 1: (0-1)^2 = 1 both; element 2: 0.
    let want_v = 0.5 * (3.24 + 1.0 + 0.0) / 3.0;
    assert!((s(&vl) - want_v).abs() < 1e-5, "{} vs {want_v}", s(&vl));
    let unclipped = PpoConfig {
        clip_vloss: false,
        ..cfg
    };
    let (_, vl2, _) = losses(&unclipped, &logp, &old, &adv, &v, &old_v, &ret).unwrap();
    assert!((s(&vl2) - 0.5 * 2.0 / 3.0).abs() < 1e-5);
}

/// The squashed Gaussian's log-probability against the change-of-variables formula.
#[test]
fn gaussian_log_prob_by_hand() {
    let space = Space::box_per_element(&[2], DType::F32, vec![-1.0, 0.0], vec![1.0, 4.0]);
    let head = Head::new(&space, BoxHead::SquashedGaussian).unwrap();
    let mu = [0.3f32, -0.2];
    let log_std = [-0.5f32, 0.1];
    let action = [0.25f32, 3.0];
    let out = CTensor::from_vec(mu.to_vec(), (1, 2), &Device::Cpu).unwrap();
    let ls = t1(log_std.to_vec());
    let a = Tensor::from_f32(&[1, 2], action.to_vec()).unwrap();
    let got = head.log_probs(&out, Some(&ls), &a.view()).unwrap()[0] as f64;
    let mut want = 0.0f64;
    for (j, (c, h)) in [(0.0f64, 1.0f64), (2.0, 2.0)].iter().enumerate() {
        let y = (action[j] as f64 - c) / h;
        let u = y.atanh();
        let sd = (log_std[j] as f64).exp();
        let normal = -0.5 * ((u - mu[j] as f64) / sd).powi(2) - sd.ln() - 0.5 * (2.0 * std::f64::consts::PI).ln();
        want += normal - (h * (1.0 - y * y)).ln();
    }
    assert!((got - want).abs() < 1e-4, "{got} vs {want}");
}

/// `ln Gamma` and digamma of the Beta head against tabulated values.
#[test]
fn ln_gamma_and_digamma_match_tables() {
    let x = t1(vec![1.0, 1.5, 2.0, 2.5, 10.0, 37.25]);
    let lg = to_vec(&dist::ln_gamma(&x).unwrap()).unwrap();
    // ln Gamma(37.25): ln(36.25!) by ln Gamma(x + 1) = ln Gamma(x) + ln x from ln Gamma(10).
    let ln_g_37_25 = {
        // Lanczos-free check: sum of logs from a tabulated ln Gamma(1.25) = -0.0982718364.
        let mut v = -0.098_271_836_421_813_2f64;
        let mut y = 1.25f64;
        while y < 37.0 {
            v += y.ln();
            y += 1.0;
        }
        v
    };
    let want = [
        0.0,
        -0.120_782_237_635_245_2,
        0.0,
        0.284_682_870_472_919_2,
        12.801_827_480_081_469,
        ln_g_37_25,
    ];
    for (g, w) in lg.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 2e-5 * w.abs().max(1.0), "ln Gamma: {g} vs {w}");
    }
    let dg = to_vec(&dist::digamma(&x).unwrap()).unwrap();
    let want = [
        -0.577_215_664_901_532_9,
        0.036_489_973_978_576_5,
        0.422_784_335_098_467_1,
        0.703_156_640_645_243_2,
        2.251_752_589_066_721,
        (37.25f64).ln() - 0.5 / 37.25 - 1.0 / (12.0 * 37.25 * 37.25),
    ];
    for (g, w) in dg.iter().zip(want) {
        assert!((*g as f64 - w).abs() < 2e-5, "digamma: {g} vs {w}");
    }
}

/// The scaled Beta head: its density integrates to 1 over the bounds, its entropy is
/// `-E[log p]` by quadrature, its seeded samples average to the deterministic action (the
/// mean), and unbounded spaces are refused with a config error.
#[test]
fn beta_head_is_a_density_on_the_bounds() {
    let space = Space::box_per_element(&[2], DType::F32, vec![-1.0, 0.0], vec![1.0, 4.0]);
    let head = Head::new(&space, BoxHead::Beta).unwrap();
    assert_eq!((head.param_dim(), head.std_dim()), (4, 0));
    // raw outputs: alpha_0, alpha_1, beta_0, beta_1.
    let raw = [0.3f32, 2.0, -1.2, 0.5];
    let (alpha, beta) = (
        [dist::concentration(raw[0]), dist::concentration(raw[1])],
        [dist::concentration(raw[2]), dist::concentration(raw[3])],
    );
    let k = 4000;
    let bounds = [(-1.0f32, 2.0f32), (0.0, 4.0)];
    let rows: Vec<usize> = (0..k).collect();
    // Each element alone (a one-element head over its bounds), on a grid of midpoints.
    let (mut one_ent, mut one_logp) = (Vec::new(), Vec::new());
    for j in 0..2 {
        let (lo, w) = bounds[j];
        let one = Space::box_per_element(&[1], DType::F32, vec![lo as f64], vec![(lo + w) as f64]);
        let h1 = Head::new(&one, BoxHead::Beta).unwrap();
        let xs: Vec<f32> = (0..k).map(|i| lo + w * (i as f32 + 0.5) / k as f32).collect();
        let o1 = CTensor::from_vec([raw[j], raw[2 + j]].repeat(k), (k, 2), &Device::Cpu).unwrap();
        let a1 = Tensor::from_f32(&[k, 1], xs).unwrap();
        let (lp, en) = h1
            .log_prob_entropy(&o1, None, &h1.targets(&a1.view(), &rows).unwrap())
            .unwrap();
        let lp = to_vec(&lp).unwrap();
        let dx = w as f64 / k as f64;
        let mass: f64 = lp.iter().map(|&l| (l as f64).exp() * dx).sum();
        let entropy: f64 = lp.iter().map(|&l| -(l as f64) * (l as f64).exp() * dx).sum();
        assert!(
            (mass - 1.0).abs() < 2e-3,
            "element {j}: the density integrates to {mass}"
        );
        let e = to_vec(&en).unwrap()[0] as f64;
        assert!(
            (e - entropy).abs() < 5e-3,
            "element {j}: entropy {e} vs quadrature {entropy}"
        );
        one_ent.push(e);
        one_logp.push(lp);
    }
    // Both elements together: log-probabilities and entropies add up over elements.
    let acts: Vec<f32> = (0..k)
        .flat_map(|i| bounds.iter().map(move |&(lo, w)| lo + w * (i as f32 + 0.5) / k as f32))
        .collect();
    let out = CTensor::from_vec(raw.repeat(k), (k, 4), &Device::Cpu).unwrap();
    let a = Tensor::from_f32(&[k, 2], acts).unwrap();
    let (logp, ent) = head
        .log_prob_entropy(&out, None, &head.targets(&a.view(), &rows).unwrap())
        .unwrap();
    let (logp, ent) = (to_vec(&logp).unwrap(), to_vec(&ent).unwrap());
    for i in [0, k / 3, k - 1] {
        assert!((logp[i] - one_logp[0][i] - one_logp[1][i]).abs() < 1e-4);
    }
    assert!((ent[0] as f64 - one_ent[0] - one_ent[1]).abs() < 1e-4);
    // Samples: seeded, inside the bounds, averaging to the deterministic action.
    let n = 20_000;
    let flat = raw.repeat(n);
    let mut g = ChaCha8Rng::seed_from_u64(11);
    let draws = head.choose(&flat, &[], n, Some(&mut g)).unwrap();
    let mut g2 = ChaCha8Rng::seed_from_u64(11);
    assert!(draws.bitwise_eq(&head.choose(&flat, &[], n, Some(&mut g2)).unwrap()));
    let det = head.choose(&raw, &[], 1, None).unwrap();
    let det = det.as_f32().unwrap();
    let d = draws.as_f32().unwrap();
    for j in 0..2 {
        let (lo, w) = bounds[j];
        let m = d.iter().skip(j).step_by(2).map(|&v| v as f64).sum::<f64>() / n as f64;
        assert!(d.iter().skip(j).step_by(2).all(|&v| v >= lo && v <= lo + w));
        let want = lo + w * alpha[j] / (alpha[j] + beta[j]);
        assert!((det[j] - want).abs() < 1e-6);
        assert!(
            (m - want as f64).abs() < 0.01 * w as f64,
            "element {j}: sample mean {m} vs {want}"
        );
    }
    let open = Space::uniform_box(&[1], DType::F32, f64::NEG_INFINITY, f64::INFINITY);
    let err = Head::new(&open, BoxHead::Beta).unwrap_err().to_string();
    assert!(err.contains("box_head") && err.contains("bounded"), "{err}");
}

/// PPO with the Beta head learns the continuous bandit's best action too.
#[test]
fn beta_head_learns_a_continuous_bandit() {
    let cfg = PpoConfig {
        learning_rate: 3e-3,
        num_minibatches: 4,
        update_epochs: 4,
        box_head: BoxHead::Beta,
        ..PpoConfig::latent()
    };
    let mut p = Ppo::new(
        Kind::Latent,
        cfg,
        &ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0)),
    )
    .unwrap();
    let x = Tensor::from_f32(&[1, 1], vec![1.0]).unwrap();
    let det = |p: &mut Ppo| {
        p.act(x.view(), ActMode::Deterministic)
            .unwrap()
            .actions
            .as_f32()
            .unwrap()[0]
    };
    let before = det(&mut p);
    for it in 0..40 {
        let batch = bandit_rollout(&mut p, it, 16, 8);
        let m = p.learn(&batch).unwrap();
        for (k, v) in &m {
            assert!(v.is_finite() || k == "explained_variance", "{k} = {v}");
        }
    }
    let after = det(&mut p);
    assert!(
        (after - 0.5).abs() < 0.1,
        "mean action {before} -> {after}, should approach 0.5"
    );
    // A checkpoint of a Beta policy loads back into one and acts the same.
    let dir = tempfile::tempdir().unwrap();
    p.save(&dir.path().join("p.ckpt")).unwrap();
    let mut q = Ppo::new(
        Kind::Latent,
        PpoConfig {
            box_head: BoxHead::Beta,
            ..PpoConfig::latent()
        },
        &ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0)),
    )
    .unwrap();
    q.load(&dir.path().join("p.ckpt")).unwrap();
    assert_eq!(det(&mut q), after);
}

/// Categorical log-probabilities and entropies against log-softmax by hand, with a `start`.
#[test]
fn categorical_log_prob_by_hand() {
    let head = Head::new(&Space::Discrete { n: 3, start: 5 }, BoxHead::SquashedGaussian).unwrap();
    let logits = [1.0f32, 2.0, 0.5];
    let out = CTensor::from_vec(logits.to_vec(), (1, 3), &Device::Cpu).unwrap();
    let a = Tensor::from_i64(&[1], vec![6]).unwrap();
    let lse = logits.iter().map(|&x| (x as f64).exp()).sum::<f64>().ln();
    let got = head.log_probs(&out, None, &a.view()).unwrap()[0] as f64;
    assert!((got - (2.0 - lse)).abs() < 1e-5);
    let t = head.targets(&a.view(), &[0]).unwrap();
    let (_, ent) = head.log_prob_entropy(&out, None, &t).unwrap();
    let want: f64 = logits
        .iter()
        .map(|&x| {
            let lp = x as f64 - lse;
            -lp.exp() * lp
        })
        .sum();
    assert!((to_vec(&ent).unwrap()[0] as f64 - want).abs() < 1e-5);
    // An action outside the space is refused.
    let bad = Tensor::from_i64(&[1], vec![4]).unwrap();
    assert!(head.targets(&bad.view(), &[0]).is_err());
}

/// The paper's actor-critic: Linear(64, 64) trunks of 4160 weights.
#[test]
fn latent_network_has_the_papers_trunk() {
    let p = Ppo::new(
        Kind::Latent,
        PpoConfig::latent(),
        &ctx(vector(64), Space::uniform_box(&[3], DType::F32, -1.0, 1.0)),
    )
    .unwrap();
    assert_eq!(p.first_layer_parameters(), 4160);
    // actor 4160 + 64*3+3, critic 4160 + 65, log-std 3
    assert_eq!(p.parameter_count(), 4160 + 195 + 4160 + 65 + 3);
}

/// Seeded: the same seed gives the same actions, another seed other ones; actions are in
/// the space and the stored log-probabilities are those `learn` recomputes.
#[test]
fn act_is_seeded_and_in_space() {
    let space = Space::uniform_box(&[2], DType::F32, -1.0, 1.0);
    let mut p = Ppo::new(Kind::Latent, PpoConfig::latent(), &ctx(vector(4), space.clone())).unwrap();
    let x = Tensor::from_f32(&[3, 4], (0..12).map(|i| i as f32 / 10.0).collect()).unwrap();
    let a = p.act(x.view(), ActMode::Stochastic { seed: 3 }).unwrap();
    let b = p.act(x.view(), ActMode::Stochastic { seed: 3 }).unwrap();
    let c = p.act(x.view(), ActMode::Stochastic { seed: 4 }).unwrap();
    assert!(a.actions.bitwise_eq(&b.actions));
    assert!(!a.actions.bitwise_eq(&c.actions));
    for i in 0..3 {
        assert!(space.contains(a.actions.view().row(i).unwrap()));
    }
    let d1 = p.act(x.view(), ActMode::Deterministic).unwrap();
    let d2 = p.act(x.view(), ActMode::Deterministic).unwrap();
    assert!(d1.actions.bitwise_eq(&d2.actions));
}

/// `init_action` makes the first policy's deterministic action the value asked for (the
/// actor's output weights are small, so every input gives nearly that action); a wrong
/// length, a non-finite value or a head without a mean bias is a config error naming the key.
#[test]
fn init_action_sets_the_first_deterministic_action() {
    let space = Space::box_per_element(&[2], DType::F32, vec![-1.0, 0.0], vec![1.0, 2.0]);
    let cfg = PpoConfig {
        init_action: vec![0.0, 1.6],
        ..PpoConfig::latent()
    };
    let mut p = Ppo::new(Kind::Latent, cfg.clone(), &ctx(vector(4), space.clone())).unwrap();
    let x = Tensor::from_f32(&[3, 4], (0..12).map(|i| i as f32 / 10.0).collect()).unwrap();
    let d = p.act(x.view(), ActMode::Deterministic).unwrap();
    let a = d.actions.as_f32().unwrap();
    for r in 0..3 {
        assert!(a[2 * r].abs() < 0.05, "steer {}", a[2 * r]);
        assert!((a[2 * r + 1] - 1.6).abs() < 0.05, "throttle {}", a[2 * r + 1]);
    }
    let mut plain = Ppo::new(Kind::Latent, PpoConfig::latent(), &ctx(vector(4), space.clone())).unwrap();
    let b = plain.act(x.view(), ActMode::Deterministic).unwrap();
    assert!(
        (b.actions.as_f32().unwrap()[1] - 1.0).abs() < 0.05,
        "the default starts in the middle"
    );
    for bad in [
        PpoConfig {
            init_action: vec![0.0],
            ..cfg.clone()
        },
        PpoConfig {
            init_action: vec![0.0, f64::NAN],
            ..cfg.clone()
        },
        PpoConfig {
            box_head: BoxHead::Beta,
            ..cfg.clone()
        },
    ] {
        let e = Ppo::new(Kind::Latent, bad, &ctx(vector(4), space.clone()))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("init_action"), "{e}");
    }
    let e = Ppo::new(Kind::Latent, cfg, &ctx(vector(4), Space::discrete(3)))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("init_action"), "{e}");
}

/// A rollout on a one-step bandit: reward = -(a - 0.5)^2 for a scalar action.
fn bandit_rollout(p: &mut Ppo, seed: u64, t: usize, n: usize) -> TensorDict {
    let x = Tensor::from_f32(&[n, 1], vec![1.0; n]).unwrap();
    let (mut inputs, mut actions, mut lps, mut vals, mut rews) = (vec![], vec![], vec![], vec![], vec![]);
    for step in 0..t {
        let out = p
            .act(
                x.view(),
                ActMode::Stochastic {
                    seed: seed * 1000 + step as u64,
                },
            )
            .unwrap();
        let a = out.actions.as_f32().unwrap();
        rews.extend(a.iter().map(|&a| -(a - 0.5) * (a - 0.5) * 10.0));
        inputs.extend(vec![1.0f32; n]);
        actions.extend_from_slice(a);
        lps.extend(out.log_probs);
        vals.extend(out.values);
    }
    one_step_batch(
        t,
        n,
        inputs,
        Tensor::from_f32(&[t, n, 1], actions).unwrap(),
        lps,
        vals,
        rews,
    )
}

/// A rollout of one-step episodes (every step terminates) on the constant input 1.
fn one_step_batch(
    t: usize,
    n: usize,
    inputs: Vec<f32>,
    actions: Tensor,
    lps: Vec<f32>,
    vals: Vec<f32>,
    rews: Vec<f32>,
) -> TensorDict {
    TensorDict::new()
        .with(rollout::INPUTS, Tensor::from_f32(&[t, n, 1], inputs).unwrap())
        .with(rollout::ACTIONS, actions)
        .with(rollout::LOG_PROBS, Tensor::from_f32(&[t, n], lps).unwrap())
        .with(rollout::VALUES, Tensor::from_f32(&[t, n], vals).unwrap())
        .with(rollout::REWARDS, Tensor::from_f32(&[t, n], rews).unwrap())
        .with(rollout::TERMINATED, Tensor::from_u8(&[t, n], vec![1; t * n]).unwrap())
        .with(rollout::TRUNCATED, Tensor::from_u8(&[t, n], vec![0; t * n]).unwrap())
        .with(rollout::NEXT_INPUTS, Tensor::from_f32(&[n, 1], vec![1.0; n]).unwrap())
        .with(rollout::TRUNCATED_INDEX, Tensor::from_i64(&[0], vec![]).unwrap())
        .with(rollout::TRUNCATED_INPUTS, Tensor::from_f32(&[0, 1], vec![]).unwrap())
}

fn bandit_policy() -> Ppo {
    let cfg = PpoConfig {
        learning_rate: 3e-3,
        num_minibatches: 4,
        update_epochs: 4,
        ..PpoConfig::latent()
    };
    Ppo::new(
        Kind::Latent,
        cfg,
        &ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0)),
    )
    .unwrap()
}

/// PPO learns the bandit's best action (0.5), the first ratio is 1 (KL 0 before the first
/// step is taken shows in a small approximate KL), and the metrics are finite.
#[test]
fn learns_a_continuous_bandit() {
    let mut p = bandit_policy();
    let x = Tensor::from_f32(&[1, 1], vec![1.0]).unwrap();
    let before = p
        .act(x.view(), ActMode::Deterministic)
        .unwrap()
        .actions
        .as_f32()
        .unwrap()[0];
    for it in 0..40 {
        let batch = bandit_rollout(&mut p, it, 16, 8);
        let m = p.learn(&batch).unwrap();
        for (k, v) in &m {
            assert!(v.is_finite() || k == "explained_variance", "{k} = {v}");
        }
    }
    let after = p
        .act(x.view(), ActMode::Deterministic)
        .unwrap()
        .actions
        .as_f32()
        .unwrap()[0];
    assert!(
        (after - 0.5).abs() < 0.15,
        "mean action {before} -> {after}, should approach 0.5"
    );
    assert!((after - 0.5).abs() < (before - 0.5).abs());
}

/// Discrete: a 3-armed bandit whose arm 2 pays; the policy learns to pick it.
#[test]
fn learns_a_discrete_bandit() {
    let cfg = PpoConfig {
        learning_rate: 1e-2,
        num_minibatches: 2,
        update_epochs: 4,
        ..PpoConfig::latent()
    };
    let mut p = Ppo::new(Kind::Latent, cfg, &ctx(vector(1), Space::discrete(3))).unwrap();
    let (t, n) = (8, 8);
    let x = Tensor::from_f32(&[n, 1], vec![1.0; n]).unwrap();
    for it in 0..30u64 {
        let (mut actions, mut lps, mut vals, mut rews) = (vec![], vec![], vec![], vec![]);
        for step in 0..t {
            let out = p
                .act(
                    x.view(),
                    ActMode::Stochastic {
                        seed: it * 100 + step as u64,
                    },
                )
                .unwrap();
            let a = out.actions.as_i64().unwrap();
            rews.extend(a.iter().map(|&a| if a == 2 { 1.0 } else { 0.0 }));
            actions.extend_from_slice(a);
            lps.extend(out.log_probs);
            vals.extend(out.values);
        }
        let actions = Tensor::from_i64(&[t, n], actions).unwrap();
        let batch = one_step_batch(t, n, vec![1.0; t * n], actions, lps, vals, rews);
        p.learn(&batch).unwrap();
    }
    let one = Tensor::from_f32(&[1, 1], vec![1.0]).unwrap();
    let a = p.act(one.view(), ActMode::Deterministic).unwrap();
    assert_eq!(a.actions.as_i64().unwrap(), &[2]);
}

/// Save, learn more, reload the save, learn the same again: identical parameters, which
/// needs the weights, Adam's moments and the minibatch generator's position all restored.
#[test]
fn save_load_continues_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.ckpt");
    let mut p = bandit_policy();
    let first = bandit_rollout(&mut p, 0, 8, 4);
    p.learn(&first).unwrap();
    p.save(&path).unwrap();
    let batch = bandit_rollout(&mut p, 1, 8, 4);
    let m1 = p.learn(&batch).unwrap();
    let x = Tensor::from_f32(&[2, 1], vec![1.0, -1.0]).unwrap();
    let a1 = p.act(x.view(), ActMode::Stochastic { seed: 9 }).unwrap();

    let mut q = bandit_policy();
    q.load(&path).unwrap();
    let m2 = q.learn(&batch).unwrap();
    let a2 = q.act(x.view(), ActMode::Stochastic { seed: 9 }).unwrap();
    assert!(a1.actions.bitwise_eq(&a2.actions));
    assert_eq!(a1.values, a2.values);
    assert_eq!(m1, m2);
}

/// Corrupt, truncated and mismatched checkpoints are clear errors that change nothing.
#[test]
fn bad_checkpoints_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.ckpt");
    let p = bandit_policy();
    p.save(&path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let cut = dir.path().join("cut.ckpt");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let mut q = Ppo::new(
        Kind::Latent,
        PpoConfig {
            hidden: vec![8],
            ..PpoConfig::latent()
        },
        &ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0)),
    )
    .unwrap();
    let x = Tensor::from_f32(&[1, 1], vec![0.3]).unwrap();
    let before = q.act(x.view(), ActMode::Deterministic).unwrap();
    let e = q.load(&cut).unwrap_err().to_string();
    assert!(e.contains("cut.ckpt"), "{e}");
    let e = q.load(&path).unwrap_err().to_string();
    assert!(e.contains("shape"), "{e}");
    let pixels = Ppo::new(
        Kind::Pixels,
        PpoConfig {
            conv_kernels: vec![3],
            conv_strides: vec![1],
            conv_channels: vec![2],
            hidden: vec![4],
            ..PpoConfig::pixels()
        },
        &ctx(
            Space::uniform_box(&[4, 4, 1], DType::U8, 0.0, 255.0),
            Space::discrete(2),
        ),
    )
    .unwrap();
    let e = q.load(&{
        let p2 = dir.path().join("px.ckpt");
        pixels.save(&p2).unwrap();
        p2
    });
    assert!(e.unwrap_err().to_string().contains("ppo-pixels"));
    assert_eq!(q.act(x.view(), ActMode::Deterministic).unwrap(), before);
    // No temporary files are left behind by saving.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert!(names.iter().all(|n| !n.to_string_lossy().contains(".tmp")), "{names:?}");
}

/// Corrupted checkpoints (bytes overwritten, cut, inserted; sizes in the safetensors header
/// made huge) load or are refused, never panic; a refused one leaves the policy as it was.
#[test]
fn corrupted_checkpoints_never_panic_and_change_nothing_when_refused() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = PpoConfig {
        hidden: vec![8],
        ..PpoConfig::latent()
    };
    let space = || ctx(vector(2), Space::discrete(3));
    let path = dir.path().join("policy.safetensors");
    Ppo::new(Kind::Latent, cfg.clone(), &space())
        .unwrap()
        .save(&path)
        .unwrap();
    let valid = vec![std::fs::read(&path).unwrap()];
    let mut q = Ppo::new(Kind::Latent, cfg, &ctx(vector(2), Space::discrete(3))).unwrap();
    let x = Tensor::from_f32(&[2, 2], vec![0.3, -1.0, 2.0, 0.5]).unwrap();
    let probe = |q: &mut Ppo| q.act(x.view(), ActMode::Deterministic).unwrap();
    let mut before = probe(&mut q);
    let file = dir.path().join("mutated.safetensors");
    let t = wm_core::mutate::fuzz("ppo checkpoint", &valid, 1_500, 31, |b| {
        std::fs::write(&file, b).unwrap();
        let ok = q.load(&file).is_ok();
        let now = probe(&mut q);
        if ok {
            before = now;
        } else {
            assert_eq!(now, before, "a refused checkpoint changed the policy");
        }
        ok
    });
    assert!(t.refused > 500 && t.accepted > 0, "{t}");
}

/// NaN in a rollout is an error naming the tensor, and the policy is unchanged.
#[test]
fn nan_rewards_are_refused() {
    let mut p = bandit_policy();
    let mut batch = bandit_rollout(&mut p, 0, 4, 2);
    let mut r = batch.get(rollout::REWARDS).unwrap().clone();
    r.as_f32_mut().unwrap()[3] = f32::NAN;
    batch.insert(rollout::REWARDS, r);
    let x = Tensor::from_f32(&[1, 1], vec![1.0]).unwrap();
    let before = p.act(x.view(), ActMode::Deterministic).unwrap();
    let e = p.learn(&batch).unwrap_err().to_string();
    assert!(e.contains("rewards") && e.contains("NaN"), "{e}");
    assert_eq!(p.act(x.view(), ActMode::Deterministic).unwrap(), before);
}

/// The pixel CNN acts on u8 frames; config keys are validated with their names.
#[test]
fn pixels_policy_and_config_errors() {
    let frames = Space::uniform_box(&[16, 16, 2], DType::U8, 0.0, 255.0);
    let cfg = pixels_config(
        &serde_json::json!({"conv_kernels": [4, 3], "conv_strides": [2, 1], "conv_channels": [4, 4], "hidden": [16]}),
    )
    .unwrap();
    let mut p = Ppo::new(
        Kind::Pixels,
        cfg,
        &ctx(frames.clone(), Space::uniform_box(&[3], DType::F32, -1.0, 1.0)),
    )
    .unwrap();
    let x = Tensor::from_u8(&[2, 16, 16, 2], (0..1024).map(|i| (i % 251) as u8).collect()).unwrap();
    let out = p.act(x.view(), ActMode::Stochastic { seed: 1 }).unwrap();
    assert_eq!(out.actions.shape(), &[2, 3]);
    // The Nature CNN does not fit 16x16 frames: the error names the key to change.
    let e = make_pixels(&Json::Null, &ctx(frames, Space::discrete(2)))
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("conv_kernels"), "{e}");
    let e = latent_config(&serde_json::json!({"learning_rat": 1.0}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("learning_rat"), "{e}");
    let e = latent_config(&serde_json::json!({"gamma": 2.0}))
        .unwrap_err()
        .to_string();
    assert!(e.contains("gamma"), "{e}");
    assert_eq!(pixels_config(&Json::Null).unwrap().hidden, vec![512]);
    assert_eq!(latent_config(&Json::Null).unwrap().hidden, vec![64]);
}

/// The fast and the candle convolutions give the same policy (outputs within rounding).
#[test]
fn fast_and_candle_kernels_agree() {
    let frames = Space::uniform_box(&[20, 20, 3], DType::U8, 0.0, 255.0);
    let x = Tensor::from_u8(&[3, 20, 20, 3], (0..3600).map(|i| (i * 7 % 256) as u8).collect()).unwrap();
    let mut outs = Vec::new();
    for k in ["fast", "candle"] {
        let cfg = pixels_config(&serde_json::json!({"conv_kernels": [5, 3], "conv_strides": [2, 1], "conv_channels": [6, 8], "hidden": [16], "kernels": k})).unwrap();
        let mut p = Ppo::new(
            Kind::Pixels,
            cfg,
            &ctx(frames.clone(), Space::uniform_box(&[2], DType::F32, -1.0, 1.0)),
        )
        .unwrap();
        outs.push(p.act(x.view(), ActMode::Deterministic).unwrap());
    }
    for (a, b) in outs[0].values.iter().zip(&outs[1].values) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
    let (a, b) = (outs[0].actions.as_f32().unwrap(), outs[1].actions.as_f32().unwrap());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() < 1e-4, "{x} vs {y}");
    }
}

/// The conformance suite on both policies (ppo-pixels on small frames).
#[test]
fn conformance() {
    check::assert_policy_conforms("ppo-latent", |c| make_latent(&Json::Null, c));
    let small = serde_json::json!({"conv_kernels": [3], "conv_strides": [2], "conv_channels": [4], "hidden": [8]});
    for action in [Space::uniform_box(&[2], DType::F32, -1.0, 1.0), Space::discrete(4)] {
        let c = ctx(Space::uniform_box(&[12, 12, 3], DType::U8, 0.0, 255.0), action);
        let report = check::check_policy("ppo-pixels", &c, &mut || make_pixels(&small, &c));
        assert!(report.passed(), "{report}");
    }
}

/// The running input statistics: Chan's update of two batches equals the statistics of the
/// two together, and `apply` standardises and clips.
#[test]
fn input_statistics_merge_and_standardise() {
    let a: Vec<f32> = vec![1.0, 10.0, 3.0, 30.0, 5.0, 20.0];
    let b: Vec<f32> = vec![7.0, 40.0, 9.0, 0.0];
    let mut st = InputStat::new(2);
    st.count = 0.0;
    st.update(&a);
    st.update(&b);
    let all: Vec<f32> = a.iter().chain(&b).copied().collect();
    for j in 0..2 {
        let col: Vec<f64> = all.iter().skip(j).step_by(2).map(|&x| x as f64).collect();
        let m = col.iter().sum::<f64>() / col.len() as f64;
        let v = col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / col.len() as f64;
        assert!((st.mean[j] - m).abs() < 1e-9 && (st.var[j] - v).abs() < 1e-9, "{st:?}");
    }
    let mut x = vec![st.mean[0] as f32, 1e9];
    st.apply(&mut x);
    assert!(x[0].abs() < 1e-6 && x[1] == INPUT_CLIP, "{x:?}");
}

/// With `normalize_inputs`, a rollout is learnt from under the statistics it was collected
/// with (the first ratio is 1: the update's first KL is tiny), the statistics move after
/// the update, and a checkpoint carries them so a loaded policy acts the same.
#[test]
fn normalised_inputs_are_frozen_within_an_update_and_saved() {
    let cfg = PpoConfig {
        normalize_inputs: true,
        update_epochs: 1,
        num_minibatches: 1,
        learning_rate: 1e-12,
        ..PpoConfig::latent()
    };
    let mk = || Ppo::new(Kind::Latent, cfg.clone(), &ctx(vector(1), Space::discrete(2))).unwrap();
    let mut p = mk();
    let (t, n) = (8, 4);
    let inputs: Vec<f32> = (0..t * n).map(|i| 100.0 + i as f32).collect();
    let x = Tensor::from_f32(&[t * n, 1], inputs.clone()).unwrap();
    let out = p.act(x.view(), ActMode::Stochastic { seed: 1 }).unwrap();
    let actions = Tensor::from_i64(&[t, n], out.actions.as_i64().unwrap().to_vec()).unwrap();
    let batch = one_step_batch(t, n, inputs, actions, out.log_probs, out.values, vec![1.0; t * n]);
    let m = p.learn(&batch).unwrap();
    assert!(m["approx_kl"] < 1e-9, "first ratio is not 1: kl {}", m["approx_kl"]);
    let st = p.input_stat.clone().unwrap();
    assert!((st.mean[0] - 115.5).abs() < 0.01, "{st:?}");
    // Imagined batches (another width) do not move the statistics.
    let m8: Vec<f32> = vec![0.0; 8];
    let acts = Tensor::from_i64(&[1, 8], vec![0; 8]).unwrap();
    let b8 = one_step_batch(1, 8, m8, acts, vec![-0.7; 8], vec![0.0; 8], vec![0.0; 8]);
    let b8 = b8.with(rollout::NEXT_INPUTS, Tensor::from_f32(&[8, 1], vec![1.0; 8]).unwrap());
    p.learn(&b8).unwrap();
    assert_eq!(p.input_stat.as_ref().unwrap(), &st);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.ckpt");
    p.save(&path).unwrap();
    let mut q = mk();
    q.load(&path).unwrap();
    assert_eq!(q.input_stat.as_ref().unwrap(), &st);
    let probe = Tensor::from_f32(&[2, 1], vec![110.0, 120.0]).unwrap();
    let (a, b) = (
        p.act(probe.view(), ActMode::Deterministic).unwrap(),
        q.act(probe.view(), ActMode::Deterministic).unwrap(),
    );
    assert_eq!(a.values, b.values);
    // A checkpoint saved without statistics is refused by a policy that needs them.
    let plain = Ppo::new(Kind::Latent, PpoConfig::latent(), &ctx(vector(1), Space::discrete(2))).unwrap();
    plain.save(&path).unwrap();
    let e = q.load(&path).unwrap_err();
    assert!(e.to_string().contains("normalize_inputs"), "{e}");
}

/// Unclipped value loss lets the critic move all the way to returns of hundreds in one
/// step's loss (the clipped one sees only 0.1 of it).
#[test]
fn unclipped_value_loss_sees_the_whole_error() {
    let cfg = PpoConfig {
        clip_vloss: false,
        ..PpoConfig::latent()
    };
    let z = t1(vec![0.0, 0.0]);
    let v = t1(vec![0.0, 0.0]);
    let ret = t1(vec![300.0, -100.0]);
    let (_, vl, _) = losses(&cfg, &z, &z, &z, &v, &z, &ret).unwrap();
    assert!((s(&vl) - 0.5 * (90000.0 + 10000.0) / 2.0).abs() < 1e-2, "{}", s(&vl));
    // Its gradient with respect to v is (v - R) / B, whole: clipping would make it 0 once v
    // leaves old_v +- clip.
    let clipped = PpoConfig {
        clip_vloss: true,
        ..PpoConfig::latent()
    };
    let far = t1(vec![5.0, 5.0]);
    let (_, c1, _) = losses(&clipped, &z, &z, &z, &far, &z, &ret).unwrap();
    let (_, u1, _) = losses(&cfg, &z, &z, &z, &far, &z, &ret).unwrap();
    assert!(s(&c1) > s(&u1), "clipping keeps the loss of the clipped value");
}

/// `anneal_updates`: a count or "auto" (the host's planned updates) in TOML and JSON, the
/// learning rate falling linearly to 0 at the last planned update, and "auto" without a
/// plan refused at the first update (before any state changes) but fine for acting.
#[test]
fn anneal_schedule_follows_the_planned_updates() {
    let parse = |v: serde_json::Value| serde_json::from_value::<PpoConfig>(serde_json::json!({ "anneal_updates": v }));
    let cfg = parse("auto".into()).unwrap();
    assert_eq!(cfg.anneal_updates, Anneal::Auto);
    let cfg = parse(7.into()).unwrap();
    assert_eq!(cfg.anneal_updates, Anneal::Updates(7));
    let json = serde_json::to_value(PpoConfig {
        anneal_updates: Anneal::Auto,
        ..PpoConfig::latent()
    })
    .unwrap();
    assert_eq!(json["anneal_updates"], "auto");
    let back: PpoConfig = serde_json::from_value(json).unwrap();
    assert_eq!(back.anneal_updates, Anneal::Auto);
    let bad = parse("sometimes".into()).unwrap_err();
    assert!(bad.to_string().contains("\"auto\""), "{bad}");
    assert!(parse((-3).into()).is_err());

    let make = |planned| {
        let cfg = PpoConfig {
            learning_rate: 1e-3,
            anneal_updates: Anneal::Auto,
            num_minibatches: 1,
            update_epochs: 1,
            ..PpoConfig::latent()
        };
        let context = PolicyContext {
            planned_updates: planned,
            ..ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0))
        };
        Ppo::new(Kind::Latent, cfg, &context).unwrap()
    };
    // Five updates of a 4-update plan at `anneal_power` `power` against the rates wanted.
    let check = |power: f64, want: [f64; 5]| {
        let mut p = make(Some(4));
        p.cfg.anneal_power = power;
        let mut lrs = Vec::new();
        for i in 0..5 {
            let batch = bandit_rollout(&mut p, i, 4, 2);
            lrs.push(p.learn(&batch).unwrap()["learning_rate"]);
        }
        for (got, want) in lrs.iter().zip(want) {
            assert!((got - want).abs() < 1e-12, "power {power}: {lrs:?}");
        }
    };
    check(1.0, [1e-3, 0.75e-3, 0.5e-3, 0.25e-3, 0.0]);
    // `anneal_power = 2`: the same start, the square of the linear fraction after it.
    check(2.0, [1e-3, 0.5625e-3, 0.25e-3, 0.0625e-3, 0.0]);
    let bad = PpoConfig {
        anneal_power: 0.0,
        ..PpoConfig::latent()
    };
    assert!(bad.validate().unwrap_err().to_string().contains("anneal_power"));

    let mut p = make(None);
    let x = Tensor::from_f32(&[1, 1], vec![1.0]).unwrap();
    p.act(x.view(), ActMode::Deterministic).unwrap();
    let batch = bandit_rollout(&mut p, 0, 4, 2);
    let err = p.learn(&batch).unwrap_err().to_string();
    assert!(err.contains("anneal_updates") && err.contains("planned"), "{err}");
    assert_eq!(p.updates, 0);
}

#[test]
fn final_log_std_lowers_the_ceiling_over_the_anneal() {
    let ctx1 = || ctx(vector(1), Space::uniform_box(&[1], DType::F32, -1.0, 1.0));
    // A strong entropy bonus pushes the log std up at every update; the ceiling, falling from
    // 0 to -1 over 4 updates, is what holds it down.
    let make = |final_log_std| {
        let cfg = PpoConfig {
            learning_rate: 1e-2,
            anneal_updates: Anneal::Updates(4),
            ent_coef: 1.0,
            init_log_std: 0.0,
            final_log_std,
            num_minibatches: 1,
            update_epochs: 2,
            ..PpoConfig::latent()
        };
        Ppo::new(Kind::Latent, cfg, &ctx1()).unwrap()
    };
    let stds = |mut p: Ppo| {
        (0..6)
            .map(|i| {
                let batch = bandit_rollout(&mut p, i, 4, 2);
                p.learn(&batch).unwrap()["action_std"]
            })
            .collect::<Vec<f64>>()
    };
    let free = stds(make(None));
    assert!(
        free.iter().all(|&s| s > 1.0),
        "the bonus alone raises the std: {free:?}"
    );
    let capped = stds(make(Some(-1.0)));
    for (u, s) in capped.iter().enumerate() {
        let cap = -((u + 1) as f64 / 4.0).min(1.0);
        assert!((s - cap.exp()).abs() < 1e-5, "after update {}: {capped:?}", u + 1);
    }

    // It needs an anneal to fall over, a Gaussian head, and a finite value.
    let cfg = PpoConfig {
        final_log_std: Some(-1.0),
        ..PpoConfig::latent()
    };
    let err = Ppo::new(Kind::Latent, cfg.clone(), &ctx1()).err().unwrap().to_string();
    assert!(err.contains("final_log_std") && err.contains("anneal_updates"), "{err}");
    let cfg = PpoConfig {
        anneal_updates: Anneal::Updates(4),
        ..cfg
    };
    let err = Ppo::new(Kind::Latent, cfg, &ctx(vector(1), Space::Discrete { n: 3, start: 0 }))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("final_log_std"), "{err}");
    let bad = PpoConfig {
        final_log_std: Some(f64::NAN),
        ..PpoConfig::latent()
    };
    assert!(bad.validate().unwrap_err().to_string().contains("final_log_std"));
}
