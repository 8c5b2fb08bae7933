use super::*;
use crate::model::mixture_nll;
use wm_core::check::check_world_model;

fn ctx(action_space: Space) -> WorldModelContext {
    WorldModelContext {
        observation_space: Space::uniform_box(&[64, 64, 3], DType::U8, 0.0, 255.0),
        action_space,
        seed: 1,
    }
}

fn small() -> Config {
    Config {
        latent_dim: 8,
        hidden: 32,
        mixtures: 3,
        vae_batch: 8,
        ..Config::default()
    }
}

/// Frames of a bright disc at a position that moves with `t`.
fn disc_frames(n: usize, offset: usize) -> Vec<u8> {
    let mut v = vec![0u8; n * 64 * 64 * 3];
    for i in 0..n {
        let t = (i + offset) as f64 * 0.7;
        let (cx, cy) = (32.0 + 18.0 * t.cos(), 32.0 + 18.0 * t.sin());
        for y in 0..64 {
            for x in 0..64 {
                let d = ((x as f64 - cx).powi(2) + (y as f64 - cy).powi(2)).sqrt();
                let p = &mut v[((i * 64 + y) * 64 + x) * 3..][..3];
                let on = (8.0 - d).clamp(0.0, 1.0);
                p[0] = (40.0 + 200.0 * on) as u8;
                p[1] = (90.0 * (1.0 - on)) as u8;
                p[2] = 60;
            }
        }
    }
    v
}

#[test]
fn mixture_nll_matches_the_closed_form() {
    // Two components over two dimensions, written out by hand.
    let log_pi = CTensor::from_vec(vec![0.3f32.ln(), 0.7f32.ln()], (1, 2), &Device::Cpu).unwrap();
    let mu = CTensor::from_vec(vec![0.0f32, 1.0, -1.0, 2.0], (1, 2, 2), &Device::Cpu).unwrap();
    let sig = [0.5f64, 2.0, 1.0, 0.25];
    let logsigma = CTensor::from_vec(
        sig.iter().map(|s| s.ln() as f32).collect::<Vec<_>>(),
        (1, 2, 2),
        &Device::Cpu,
    )
    .unwrap();
    let zero = CTensor::zeros(1, CDType::F32, &Device::Cpu).unwrap();
    // The raw parameters: log-probabilities are logits too (their softmax is the same).
    let params = CTensor::cat(
        &[
            &log_pi,
            &mu.flatten_from(1).unwrap(),
            &logsigma.flatten_from(1).unwrap(),
        ],
        1,
    )
    .unwrap();
    let out = model::MdnOut {
        params,
        log_pi,
        mu,
        logsigma,
        reward: zero.clone(),
        done_logit: zero,
    };
    let z = [0.4f64, 1.5];
    let zt = CTensor::from_vec(z.iter().map(|&v| v as f32).collect::<Vec<_>>(), (1, 2), &Device::Cpu).unwrap();
    for backend in [Backend::Fast, Backend::Candle] {
        let got = mixture_nll(&out, &zt, backend).unwrap().to_vec1::<f32>().unwrap()[0] as f64;
        let pdf = |x: f64, m: f64, s: f64| {
            (-(x - m).powi(2) / (2.0 * s * s)).exp() / (s * (2.0 * std::f64::consts::PI).sqrt())
        };
        let p = 0.3 * pdf(z[0], 0.0, 0.5) * pdf(z[1], 1.0, 2.0) + 0.7 * pdf(z[0], -1.0, 1.0) * pdf(z[1], 2.0, 0.25);
        assert!((got + p.ln()).abs() < 1e-4, "{backend}: {got} vs {}", -p.ln());
        // A far-away target stays finite (log-sum-exp, not a log of a sum of underflowed terms).
        let far = CTensor::from_vec(vec![60f32, -80.0], (1, 2), &Device::Cpu).unwrap();
        let v = mixture_nll(&out, &far, backend).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(v.is_finite() && v > 1000.0, "{backend}: {v}");
    }
}

#[test]
fn the_vae_loss_falls_on_generated_frames() {
    let mut m = VaeMdnRnn::new(
        Config {
            vae_lr: 1e-3,
            ..small()
        },
        &ctx(Space::discrete(3)),
    )
    .unwrap();
    let frames = CTensor::from_vec(disc_frames(16, 0), (16, 64, 64, 3), &Device::Cpu).unwrap();
    let frames = (frames.to_dtype(CDType::F32).unwrap().permute((0, 3, 1, 2)).unwrap() / 255.0).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let first = m.vae_step(&frames, &mut rng, true).unwrap().0;
    let mut last = first;
    for _ in 0..40 {
        last = m.vae_step(&frames, &mut rng, true).unwrap().0;
    }
    assert!(last < 0.5 * first, "reconstruction error {first} -> {last}");
}

#[test]
fn the_lstm_learns_a_deterministic_latent_sequence() {
    let mut m = VaeMdnRnn::new(
        Config {
            rnn_lr: 1e-2,
            grad_clip: 10.0,
            ..small()
        },
        &ctx(Space::discrete(2)),
    )
    .unwrap();
    // z_{t+1} = rotate(z_t) in the first two dimensions, others constant; action ignored.
    let (b, t) = (8, 12);
    let mut z = Vec::new();
    for s in 0..b {
        let mut ang = s as f32 * 0.5;
        for _ in 0..=t {
            z.extend([ang.cos(), ang.sin(), 0.5, -0.5, 0.0, 0.0, 0.0, 0.0]);
            ang += 0.4;
        }
    }
    let zt = CTensor::from_vec(z, (b, t + 1, 8), &Device::Cpu).unwrap();
    let mut a = vec![0f32; b * t * 2];
    a.iter_mut().step_by(2).for_each(|x| *x = 1.0);
    let at = CTensor::from_vec(a, (b, t, 2), &Device::Cpu).unwrap();
    let r = CTensor::zeros((b, t), CDType::F32, &Device::Cpu).unwrap();
    let first = m.rnn_step(&zt, &at, &r, &r, true).unwrap()["rnn/nll_per_dim"];
    let mut last = first;
    for _ in 0..400 {
        last = m.rnn_step(&zt, &at, &r, &r, true).unwrap()["rnn/nll_per_dim"];
    }
    assert!(last < first - 2.0, "NLL per dimension {first} -> {last}");
    // The mixture mean predicts the next latent closely.
    let state = m.initial_state(1).unwrap();
    let z0 = Tensor::from_f32(&[1, 8], vec![1.0, 0.0, 0.5, -0.5, 0.0, 0.0, 0.0, 0.0]).unwrap();
    let p = m
        .predict(state.view(), z0.view(), Tensor::from_i64(&[1], vec![0]).unwrap().view())
        .unwrap();
    let mean = p.mixture.mean().unwrap();
    let mv = mean.as_f32().unwrap();
    assert!(
        (mv[0] - 0.4f32.cos()).abs() < 0.15 && (mv[1] - 0.4f32.sin()).abs() < 0.15,
        "{mv:?}"
    );
}

#[test]
fn passes_the_conformance_suite() {
    for action_space in [Space::uniform_box(&[3], DType::F32, -1.0, 1.0), Space::discrete(5)] {
        let c = ctx(action_space);
        let cfg = serde_json::to_value(small()).unwrap();
        let report = check_world_model("vae-mdnrnn", &c, &mut || make(&cfg, &c));
        assert!(report.passed(), "{report}");
    }
}

#[test]
fn same_seed_same_model_and_checkpoints_round_trip() {
    let c = ctx(Space::discrete(3));
    let mut a = VaeMdnRnn::new(small(), &c).unwrap();
    let mut b = VaeMdnRnn::new(small(), &c).unwrap();
    let obs = Tensor::from_u8(&[2, 64, 64, 3], disc_frames(2, 3)).unwrap();
    assert!(a.encode(obs.view()).unwrap().bitwise_eq(&b.encode(obs.view()).unwrap()));

    let seq = TensorDict::new()
        .with(
            sequences::OBS,
            Tensor::from_u8(&[1, 3, 64, 64, 3], disc_frames(3, 0)).unwrap(),
        )
        .with(sequences::ACTIONS, Tensor::from_i64(&[1, 2], vec![0, 2]).unwrap())
        .with(sequences::REWARDS, Tensor::from_f32(&[1, 2], vec![0.1, 0.2]).unwrap())
        .with(sequences::DONES, Tensor::from_u8(&[1, 2], vec![0, 1]).unwrap());
    a.train(&seq).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wm.safetensors");
    a.save(&path).unwrap();
    b.load(&path).unwrap();
    assert!(a.encode(obs.view()).unwrap().bitwise_eq(&b.encode(obs.view()).unwrap()));
    // Training continues identically: the optimiser state came along.
    let ma = a.train(&seq).unwrap();
    let mb = b.train(&seq).unwrap();
    assert_eq!(ma, mb);

    // A corrupt file and one of another shape are refused and change nothing.
    let before = b.encode(obs.view()).unwrap();
    std::fs::write(dir.path().join("bad"), b"not a checkpoint").unwrap();
    let e = b.load(&dir.path().join("bad")).unwrap_err().to_string();
    assert!(e.contains("not a readable safetensors checkpoint"), "{e}");
    let other = VaeMdnRnn::new(
        Config {
            latent_dim: 4,
            ..small()
        },
        &c,
    )
    .unwrap();
    other.save(&path).unwrap();
    let e = b.load(&path).unwrap_err().to_string();
    assert!(e.contains("latent_dim is 4"), "{e}");
    assert!(b.encode(obs.view()).unwrap().bitwise_eq(&before));
}

/// Corrupted checkpoints (mostly in the safetensors header: sizes, offsets, names) load or
/// are refused, never panic; a refused one leaves the model as it was.
#[test]
fn corrupted_checkpoints_never_panic_and_change_nothing_when_refused() {
    let c = ctx(Space::discrete(3));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("world_model.safetensors");
    VaeMdnRnn::new(small(), &c).unwrap().save(&path).unwrap();
    let valid = vec![std::fs::read(&path).unwrap()];
    let mut m = VaeMdnRnn::new(small(), &c).unwrap();
    let obs = Tensor::from_u8(&[1, 64, 64, 3], disc_frames(1, 2)).unwrap();
    let mut before = m.encode(obs.view()).unwrap();
    let file = dir.path().join("mutated.safetensors");
    let t = wm_core::mutate::fuzz("vae-mdnrnn checkpoint", &valid, 300, 41, |b| {
        std::fs::write(&file, b).unwrap();
        let ok = m.load(&file).is_ok();
        let now = m.encode(obs.view()).unwrap();
        if ok {
            before = now;
        } else {
            assert!(now.bitwise_eq(&before), "a refused checkpoint changed the model");
        }
        ok
    });
    assert!(t.refused > 100, "{t}");
}

#[test]
fn refuses_vector_observations() {
    let c = WorldModelContext {
        observation_space: Space::uniform_box(&[4], DType::F32, -1.0, 1.0),
        action_space: Space::discrete(2),
        seed: 0,
    };
    let e = VaeMdnRnn::new(Config::default(), &c).err().unwrap().to_string();
    assert!(e.contains("use `linear`"), "{e}");
}

#[test]
fn evaluate_changes_nothing_and_phases_pick_the_part() {
    let c = ctx(Space::discrete(3));
    let mut m = VaeMdnRnn::new(small(), &c).unwrap();
    let obs = Tensor::from_u8(&[1, 64, 64, 3], disc_frames(1, 5)).unwrap();
    let seq = |phase: u8| {
        TensorDict::new()
            .with(
                sequences::OBS,
                Tensor::from_u8(&[1, 3, 64, 64, 3], disc_frames(3, 0)).unwrap(),
            )
            .with(sequences::ACTIONS, Tensor::from_i64(&[1, 2], vec![0, 2]).unwrap())
            .with(sequences::REWARDS, Tensor::from_f32(&[1, 2], vec![0.1, 0.2]).unwrap())
            .with(sequences::DONES, Tensor::from_u8(&[1, 2], vec![0, 0]).unwrap())
            .with(sequences::PHASE, Tensor::from_u8(&[1], vec![phase]).unwrap())
    };
    let z0 = m.encode(obs.view()).unwrap();
    let e1 = m.evaluate(&seq(0)).unwrap();
    assert_eq!(e1, m.evaluate(&seq(0)).unwrap());
    assert!(e1.contains_key("vae/reconstruction") && e1.contains_key("rnn/nll_per_dim"));
    assert!(
        m.encode(obs.view()).unwrap().bitwise_eq(&z0),
        "evaluate must not update"
    );

    let state = m.initial_state(1).unwrap();
    let a = Tensor::from_i64(&[1], vec![1]).unwrap();
    let p0 = m.predict(state.view(), z0.view(), a.view()).unwrap();
    let dyn_only = m.train(&seq(sequences::PHASE_DYNAMICS)).unwrap();
    assert!(!dyn_only.contains_key("vae/reconstruction"));
    assert!(
        m.encode(obs.view()).unwrap().bitwise_eq(&z0),
        "the dynamics phase leaves the VAE alone"
    );
    let p1 = m.predict(state.view(), z0.view(), a.view()).unwrap();
    assert!(
        !p1.mixture.means.bitwise_eq(&p0.mixture.means),
        "the dynamics phase updates the LSTM"
    );
    let rep_only = m.train(&seq(sequences::PHASE_REPRESENTATION)).unwrap();
    assert!(!rep_only.contains_key("rnn/nll_per_dim"));
    assert!(!m.encode(obs.view()).unwrap().bitwise_eq(&z0));
    let p2 = m.predict(state.view(), z0.view(), a.view()).unwrap();
    assert!(
        p2.mixture.means.bitwise_eq(&p1.mixture.means),
        "the representation phase leaves the LSTM alone"
    );
}

fn sequence_batch(done_at_1: bool) -> TensorDict {
    TensorDict::new()
        .with(
            sequences::OBS,
            Tensor::from_u8(&[2, 4, 64, 64, 3], disc_frames(8, 0)).unwrap(),
        )
        .with(
            sequences::ACTIONS,
            Tensor::from_i64(&[2, 3], vec![0, 2, 1, 1, 0, 2]).unwrap(),
        )
        .with(
            sequences::REWARDS,
            Tensor::from_f32(&[2, 3], vec![0.1, 0.2, -0.3, 0.0, 0.5, 1.0]).unwrap(),
        )
        .with(
            sequences::DONES,
            Tensor::from_u8(&[2, 3], vec![0, u8::from(done_at_1), 0, 0, 0, 1]).unwrap(),
        )
}

fn close_tensors(a: &Tensor, b: &Tensor, tol: f32) {
    let (a, b) = (a.as_f32().unwrap(), b.as_f32().unwrap());
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol * scale, "{x} vs {y} (scale {scale})");
    }
}

#[test]
fn fast_and_candle_kernels_train_alike() {
    let c = ctx(Space::discrete(3));
    let with = |kernels| Config { kernels, ..small() };
    let mut fast = VaeMdnRnn::new(with(Backend::Fast), &c).unwrap();
    let mut reference = VaeMdnRnn::new(with(Backend::Candle), &c).unwrap();
    let obs = Tensor::from_u8(&[3, 64, 64, 3], disc_frames(3, 9)).unwrap();
    close_tensors(
        &fast.encode(obs.view()).unwrap(),
        &reference.encode(obs.view()).unwrap(),
        1e-5,
    );
    for step in 0..4 {
        let batch = sequence_batch(step % 2 == 0);
        let (mf, mr) = (fast.train(&batch).unwrap(), reference.train(&batch).unwrap());
        assert_eq!(mf.keys().collect::<Vec<_>>(), mr.keys().collect::<Vec<_>>());
        for (k, v) in &mf {
            let want = mr[k];
            assert!(
                (v - want).abs() <= 1e-3 * want.abs().max(1.0),
                "step {step} {k}: {v} vs {want}"
            );
        }
    }
    close_tensors(
        &fast.encode(obs.view()).unwrap(),
        &reference.encode(obs.view()).unwrap(),
        1e-3,
    );
    let z = fast.encode(obs.view()).unwrap();
    let (sf, sr) = (fast.initial_state(3).unwrap(), reference.initial_state(3).unwrap());
    let a = Tensor::from_i64(&[3], vec![0, 1, 2]).unwrap();
    let (pf, pr) = (
        fast.predict(sf.view(), z.view(), a.view()).unwrap(),
        reference.predict(sr.view(), z.view(), a.view()).unwrap(),
    );
    close_tensors(&pf.mixture.means, &pr.mixture.means, 1e-3);
    close_tensors(&pf.state, &pr.state, 1e-3);
}

#[test]
fn checkpoints_load_across_kernels() {
    let c = ctx(Space::discrete(3));
    let mut fast = VaeMdnRnn::new(small(), &c).unwrap();
    fast.train(&sequence_batch(true)).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wm.safetensors");
    fast.save(&path).unwrap();
    let mut reference = VaeMdnRnn::new(
        Config {
            kernels: Backend::Candle,
            ..small()
        },
        &c,
    )
    .unwrap();
    reference.load(&path).unwrap();
    let obs = Tensor::from_u8(&[2, 64, 64, 3], disc_frames(2, 4)).unwrap();
    close_tensors(
        &reference.encode(obs.view()).unwrap(),
        &fast.encode(obs.view()).unwrap(),
        1e-5,
    );
    // And back: the candle model's checkpoint loads into a fast one, bit for bit.
    reference.save(&path).unwrap();
    let mut again = VaeMdnRnn::new(small(), &c).unwrap();
    again.load(&path).unwrap();
    assert!(
        again
            .encode(obs.view())
            .unwrap()
            .bitwise_eq(&fast.encode(obs.view()).unwrap())
    );
}

#[test]
fn kernels_is_a_config_key() {
    let cfg: Config = serde_json::from_value(serde_json::json!({"kernels": "candle"})).unwrap();
    assert_eq!(cfg.kernels, Backend::Candle);
    assert_eq!(Config::default().kernels, Backend::Fast);
    let e = serde_json::from_value::<Config>(serde_json::json!({"kernels": "gpu"})).unwrap_err();
    assert!(e.to_string().contains("unknown variant"), "{e}");
}

/// `[n, 64, 64, 3]` frames moved to `[n, 3, 64, 64]`.
fn to_channels_first(hwc: &[u8], n: usize) -> Vec<u8> {
    let mut v = vec![0u8; hwc.len()];
    for i in 0..n {
        for y in 0..64 {
            for x in 0..64 {
                for c in 0..3 {
                    v[((i * 3 + c) * 64 + y) * 64 + x] = hwc[((i * 64 + y) * 64 + x) * 3 + c];
                }
            }
        }
    }
    v
}

#[test]
fn channels_first_frames_give_the_same_model() {
    // highway-env's Grayscale observation is [stack, H, W]: the same weights must see the
    // same pixels whichever axis carries the channels.
    let last = ctx(Space::discrete(3));
    let first = WorldModelContext {
        observation_space: Space::uniform_box(&[3, 64, 64], DType::U8, 0.0, 255.0),
        ..ctx(Space::discrete(3))
    };
    let mut a = VaeMdnRnn::new(small(), &last).unwrap();
    let mut b = VaeMdnRnn::new(small(), &first).unwrap();
    let hwc = disc_frames(2, 5);
    let za = a
        .encode(Tensor::from_u8(&[2, 64, 64, 3], hwc.clone()).unwrap().view())
        .unwrap();
    let chw = Tensor::from_u8(&[2, 3, 64, 64], to_channels_first(&hwc, 2)).unwrap();
    let zb = b.encode(chw.view()).unwrap();
    assert!(za.bitwise_eq(&zb));
    // Decoded frames come back in the observation's own layout.
    let da = a.decode(za.view()).unwrap();
    let db = b.decode(zb.view()).unwrap();
    assert_eq!(db.shape(), [2, 3, 64, 64]);
    let da_first = to_channels_first(da.as_u8().unwrap(), 2);
    assert_eq!(db.as_u8().unwrap(), &da_first[..]);
    // A channels-last frame given to the channels-first model is a shape error.
    let e = b
        .encode(Tensor::from_u8(&[2, 64, 64, 3], hwc).unwrap().view())
        .unwrap_err();
    assert!(e.to_string().contains("expected [B, [3, 64, 64]"), "{e}");
    let cfg = serde_json::to_value(small()).unwrap();
    let report = check_world_model("vae-mdnrnn", &first, &mut || make(&cfg, &first));
    assert!(report.passed(), "{report}");
    // Neither square layout: refused with a hint.
    let odd = WorldModelContext {
        observation_space: Space::uniform_box(&[4, 128, 64], DType::U8, 0.0, 255.0),
        ..ctx(Space::discrete(3))
    };
    let e = VaeMdnRnn::new(small(), &odd).err().unwrap().to_string();
    assert!(e.contains("observation_shape"), "{e}");
}

#[test]
fn frames_convert_exactly_as_candle_ops_do() {
    // `frames` is one hand-written pass; it must give the very values of candle's
    // `to_dtype`, `permute` and `/ 255` (bit for bit), in both layouts.
    let m = VaeMdnRnn::new(small(), &ctx(Space::discrete(3))).unwrap();
    let px: Vec<u8> = (0..3 * 64 * 64 * 3).map(|i| (i * 7 % 256) as u8).collect();
    let got = m
        .frames(Tensor::from_u8(&[3, 64, 64, 3], px.clone()).unwrap().view())
        .unwrap();
    let t = CTensor::from_vec(px.clone(), (3, 64, 64, 3), &Device::Cpu).unwrap();
    let want = (t.to_dtype(CDType::F32).unwrap().permute((0, 3, 1, 2)).unwrap() / 255.0).unwrap();
    assert_eq!(got.dims(), [3, 3, 64, 64]);
    let bits = |t: &CTensor| -> Vec<u32> {
        t.flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|v| v.to_bits())
            .collect()
    };
    assert_eq!(bits(&got), bits(&want));
    let first = WorldModelContext {
        observation_space: Space::uniform_box(&[3, 64, 64], DType::U8, 0.0, 255.0),
        ..ctx(Space::discrete(3))
    };
    let m = VaeMdnRnn::new(small(), &first).unwrap();
    let got = m
        .frames(Tensor::from_u8(&[3, 3, 64, 64], px.clone()).unwrap().view())
        .unwrap();
    let t = CTensor::from_vec(px, (3, 3, 64, 64), &Device::Cpu).unwrap();
    let want = (t.to_dtype(CDType::F32).unwrap() / 255.0).unwrap();
    assert_eq!(bits(&got), bits(&want));
}

/// Every `features` choice: its width, `[z, ...]` first, the `h` part is the hidden state
/// `predict` reaches on `[z_t, a_prev]` (the memory the policy sees), the `ẑ` part is the
/// paper's, `z_h_prev`'s `h` is the state's own; and the choice changes no parameter, so
/// one checkpoint serves all four.
#[test]
fn feature_choices_share_the_model_and_agree() {
    let space = Space::uniform_box(&[2], DType::F32, -1.0, 1.0);
    let mk = |f: Features| VaeMdnRnn::new(Config { features: f, ..small() }, &ctx(space.clone())).unwrap();
    let (mut a, mut b, mut c, mut d) = (
        mk(Features::ZZhat),
        mk(Features::ZH),
        mk(Features::ZHZhat),
        mk(Features::ZHPrev),
    );
    let (l, h) = (8, 32);
    assert_eq!(a.spec().feature_dim, 2 * l);
    assert_eq!(b.spec().feature_dim, l + h);
    assert_eq!(c.spec().feature_dim, 2 * l + h);
    assert_eq!(d.spec().feature_dim, l + h);
    let frames = Tensor::from_u8(&[2, 64, 64, 3], disc_frames(2, 0)).unwrap();
    let z = a.encode(frames.view()).unwrap();
    // A state one step into an episode, with a previous action.
    let s0 = a.initial_state(2).unwrap();
    let act = Tensor::from_f32(&[2, 2], vec![0.5, -0.25, 1.0, 0.0]).unwrap();
    let s1 = a.predict(s0.view(), z.view(), act.view()).unwrap().state;
    let fa = a.features(z.view(), s1.view()).unwrap();
    let fb = b.features(z.view(), s1.view()).unwrap();
    let fc = c.features(z.view(), s1.view()).unwrap();
    let fd = d.features(z.view(), s1.view()).unwrap();
    let expect_h = a.predict(s1.view(), z.view(), act.view()).unwrap().state;
    let (fa, fb, fc, fd, zv, sh, s1v) = (
        fa.as_f32().unwrap(),
        fb.as_f32().unwrap(),
        fc.as_f32().unwrap(),
        fd.as_f32().unwrap(),
        z.as_f32().unwrap(),
        expect_h.as_f32().unwrap(),
        s1.as_f32().unwrap(),
    );
    let width = 2 * h + 2;
    for r in 0..2 {
        let (ra, rb, rc) = (
            &fa[r * 2 * l..][..2 * l],
            &fb[r * (l + h)..][..l + h],
            &fc[r * (2 * l + h)..][..2 * l + h],
        );
        assert_eq!(&ra[..l], &zv[r * l..][..l]);
        assert_eq!(&rb[..l], &zv[r * l..][..l]);
        assert_eq!(&rc[..l + h], rb);
        assert_eq!(&rc[l + h..], &ra[l..]);
        for k in 0..h {
            assert!((rb[l + k] - sh[r * width + k]).abs() < 1e-5, "h[{k}]");
        }
        // `z_h_prev`: z, then the state's own h, bit for bit (the LSTM is not stepped).
        let rd = &fd[r * (l + h)..][..l + h];
        assert_eq!(&rd[..l], &zv[r * l..][..l]);
        assert_eq!(&rd[l..], &s1v[r * width..][..h]);
        assert_ne!(&rd[l..], &rb[l..], "h and h' differ after a step");
    }
}
