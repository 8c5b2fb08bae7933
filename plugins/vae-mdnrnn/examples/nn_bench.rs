//! Speed of the world model's layers and training loops, on the real model code (not a
//! benchmark copy). `benches/nn.sh` runs this next to `benches/nn_torch.py` (PyTorch, the
//! same architecture and loops) and prints the table; see docs/RESULTS.md.
//!
//! `cargo run --release -p wm-vae-mdnrnn --example nn_bench -- [--kernels fast|candle]
//! [--repeats N] [--rows a,b,...] [--frames N]`. One JSON object per line on stdout:
//! `{"row", "ms" (median), "samples_ms", "flops"?, "items"?}`. Threads: `RAYON_NUM_THREADS`.

use candle_core::{DType as CDType, Device, Tensor as CTensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;
use wm_core::{DType, Space, Tensor, WorldModel, WorldModelContext};
use wm_vae_mdnrnn::model::{Backend, Lstm, Vae};
use wm_vae_mdnrnn::params::{Adam, Params, init_rng};
use wm_vae_mdnrnn::{Config, VaeMdnRnn};

struct Opts {
    kernels: Backend,
    repeats: usize,
    rows: Option<Vec<String>>,
    frames: usize,
}

fn opts() -> Opts {
    let mut o = Opts {
        kernels: Backend::Fast,
        repeats: 7,
        rows: None,
        frames: 10_000,
    };
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut i = 0;
    while i < args.len() {
        let v = args.get(i + 1).cloned().unwrap_or_default();
        match args[i].as_str() {
            "--kernels" => o.kernels = serde_json::from_value(serde_json::json!(v)).expect("--kernels fast|candle"),
            "--repeats" => o.repeats = v.parse().expect("--repeats N"),
            "--rows" => o.rows = Some(v.split(',').map(str::to_string).collect()),
            "--frames" => o.frames = v.parse().expect("--frames N"),
            other => panic!("unknown argument {other}"),
        }
        i += 2;
    }
    o
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Runs `f` `warmup` times, then `repeats` timed times; milliseconds.
fn time(warmup: usize, repeats: usize, mut f: impl FnMut()) -> Vec<f64> {
    for _ in 0..warmup {
        f();
    }
    (0..repeats)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect()
}

fn report(row: &str, samples: Vec<f64>, flops: Option<f64>, items: Option<usize>) {
    let mut j = serde_json::json!({"row": row, "ms": median(samples.clone()), "samples_ms": samples});
    if let Some(f) = flops {
        j["flops"] = serde_json::json!(f);
    }
    if let Some(n) = items {
        j["items"] = serde_json::json!(n);
    }
    println!("{j}");
}

fn ctx() -> WorldModelContext {
    WorldModelContext {
        observation_space: Space::uniform_box(&[64, 64, 3], DType::U8, 0.0, 255.0),
        action_space: Space::uniform_box(&[3], DType::F32, -1.0, 1.0),
        seed: 0,
    }
}

fn model(kernels: Backend, vae_batch: usize) -> VaeMdnRnn {
    VaeMdnRnn::new(
        Config {
            kernels,
            vae_batch,
            ..Config::default()
        },
        &ctx(),
    )
    .expect("model")
}

/// `n` frames `u8 [n, 64, 64, 3]` of a disc moving over a gradient (content does not change
/// the speed; it only has to be image-like).
fn frames_u8(n: usize) -> Vec<u8> {
    let mut v = vec![0u8; n * 64 * 64 * 3];
    for i in 0..n {
        let t = i as f32 * 0.05;
        let (cx, cy) = (32.0 + 20.0 * t.cos(), 32.0 + 20.0 * (1.3 * t).sin());
        for y in 0..64 {
            for x in 0..64 {
                let d = ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)).sqrt();
                let on = (10.0 - d).clamp(0.0, 1.0);
                let p = &mut v[((i * 64 + y) * 64 + x) * 3..][..3];
                p[0] = (60.0 + 180.0 * on) as u8;
                p[1] = (2 * y + x) as u8;
                p[2] = 100;
            }
        }
    }
    v
}

/// `f32 [n, 3, 64, 64]` in [0, 1], as the model's `frames` makes them.
fn frames_f32(u8s: &[u8], n: usize) -> CTensor {
    let t = CTensor::from_slice(&u8s[..n * 64 * 64 * 3], (n, 64, 64, 3), &Device::Cpu).unwrap();
    let t = (t.to_dtype(CDType::F32).unwrap().permute((0, 3, 1, 2)).unwrap() / 255.0).unwrap();
    t.contiguous().unwrap()
}

fn randn(rng: &mut ChaCha8Rng, shape: &[usize]) -> CTensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    CTensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

/// `(name, transposed, c_in, c_out, input size, output padding)` of the VAE's conv layers at 64 pixels.
const LAYERS: [(&str, bool, usize, usize, usize, usize); 8] = [
    ("enc0", false, 3, 32, 64, 0),
    ("enc1", false, 32, 64, 31, 0),
    ("enc2", false, 64, 128, 14, 0),
    ("enc3", false, 128, 256, 6, 0),
    ("dec0", true, 256, 128, 2, 0),
    ("dec1", true, 128, 64, 6, 0),
    ("dec2", true, 64, 32, 14, 1),
    ("dec3", true, 32, 3, 31, 0),
];

fn main() {
    let o = opts();
    // As the world model does when it is made with the fast kernels (before any allocation
    // here), and as `wmrun` does first thing. The plain-candle rows keep candle's own
    // element-wise thread pool: the best setting for candle's ops alone.
    if o.kernels == Backend::Fast {
        // SAFETY: no other thread runs yet.
        unsafe { wm_nn::use_candle_threads_default() };
        wm_nn::tune_allocator();
    }
    let want = |row: &str| {
        o.rows
            .as_ref()
            .is_none_or(|r| r.iter().any(|x| row.starts_with(x.as_str())))
    };
    let k = o.kernels;
    let reps = o.repeats;
    eprintln!(
        "nn_bench: kernels {k}, {} rayon threads, {reps} repeats",
        wm_nn::threads()
    );
    let u8s = frames_u8(o.frames.max(128));
    let mut rng = ChaCha8Rng::seed_from_u64(0);

    // The machine's GEMM rate: a 1024^3 product through candle's matmul (the `gemm` crate).
    if want("gemm") {
        let (a, b) = (randn(&mut rng, &[1024, 1024]), randn(&mut rng, &[1024, 1024]));
        report(
            "gemm_1024",
            time(2, reps, || {
                a.matmul(&b).unwrap();
            }),
            Some(2.0 * 1024f64.powi(3)),
            None,
        );
    }

    // Per conv layer, batch 32: forward, and forward + backward (x, w, b all variables).
    for (name, transposed, cin, cout, size, op) in LAYERS {
        let row = format!("conv_{name}");
        if !want(&row) {
            continue;
        }
        let b = 32;
        let x = Var::from_tensor(&randn(&mut rng, &[b, cin, size, size])).unwrap();
        let wshape = if transposed {
            [cin, cout, 4, 4]
        } else {
            [cout, cin, 4, 4]
        };
        let w = Var::from_tensor(&(randn(&mut rng, &wshape) * 0.1).unwrap()).unwrap();
        let bias = Var::from_tensor(&randn(&mut rng, &[cout])).unwrap();
        let run = |x: &CTensor| {
            if transposed {
                wm_nn::conv_transpose2d(x, &w, Some(&bias), 2, 0, op, wm_nn::Act::Identity, k)
            } else {
                wm_nn::conv2d(x, &w, Some(&bias), 2, 0, wm_nn::Act::Identity, k)
            }
            .unwrap()
        };
        let y = run(x.as_tensor());
        let (_, _, oh, ow) = y.dims4().unwrap();
        let (small, _) = if transposed {
            (size * size, oh * ow)
        } else {
            (oh * ow, size * size)
        };
        let flops = 2.0 * (b * cin * cout * 16 * small) as f64;
        let r = randn(&mut rng, y.dims());
        let x0 = x.as_tensor().detach();
        report(
            &format!("{row}_fwd"),
            time(2, reps, || {
                run(&x0);
            }),
            Some(flops),
            None,
        );
        report(
            &format!("{row}_fwdbwd"),
            time(2, reps, || {
                (run(x.as_tensor()) * &r)
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .backward()
                    .unwrap();
            }),
            Some(3.0 * flops),
            None,
        );
    }

    // The VAE: forward + backward + Adam (one update of `batch` frames), and forward only.
    for batch in [32, 128] {
        let row = format!("vae_train_b{batch}");
        if want(&row) {
            let mut m = model(k, batch);
            let x = frames_f32(&u8s, batch);
            let mut r = ChaCha8Rng::seed_from_u64(1);
            report(
                &row,
                time(2, reps, || {
                    m.vae_step(&x, &mut r, true).unwrap();
                }),
                None,
                None,
            );
        }
    }
    if want("vae_fwd_b32") {
        let mut m = model(k, 32);
        let x = frames_f32(&u8s, 32);
        let mut r = ChaCha8Rng::seed_from_u64(1);
        report(
            "vae_fwd_b32",
            time(2, reps, || {
                m.vae_step(&x, &mut r, false).unwrap();
            }),
            None,
            None,
        );
    }

    // AdamW (global-norm clipped) alone over the VAE's parameters, with the gradients of one batch.
    if want("adam_vae") {
        let mut p = Params::default();
        let mut r = init_rng(0);
        let vae = Vae::new(&mut p, &mut r, 3, 64, 32, k).unwrap();
        let mut opt = Adam::new(p.with_prefix("vae."), 1e-4, 0.0, Some(1.0), k).unwrap();
        let x = frames_f32(&u8s, 32);
        let eps = randn(&mut rng, &[32, 32]);
        let grads = vae.loss(&x, &eps, 0.5).unwrap().0.backward().unwrap();
        report(
            "adam_vae",
            time(3, reps.max(10), || {
                opt.step(&grads).unwrap();
            }),
            None,
            Some(p.count()),
        );
    }

    // LSTM(35 -> 256), sequence 32, batch 16: forward + backward of sum(h).
    if want("lstm_fwdbwd") {
        let mut p = Params::default();
        let mut r = init_rng(0);
        let lstm = Lstm::new(&mut p, &mut r, 35, 256, k).unwrap();
        let x = randn(&mut rng, &[16, 32, 35]);
        let keep = CTensor::ones((16, 32), CDType::F32, &Device::Cpu).unwrap();
        report(
            "lstm_fwdbwd",
            time(3, reps.max(10), || {
                lstm.sequence(&x, &keep).unwrap().sum_all().unwrap().backward().unwrap();
            }),
            None,
            None,
        );
    }

    // Encoding during rollouts: `WorldModel::encode` of u8 frames, batches of 8 and 16.
    for batch in [8, 16] {
        let row = format!("encode_b{batch}");
        if want(&row) {
            let mut m = model(k, 32);
            let obs = Tensor::from_u8(&[batch, 64, 64, 3], u8s[..batch * 64 * 64 * 3].to_vec()).unwrap();
            report(
                &row,
                time(3, reps.max(20), || {
                    m.encode(obs.view()).unwrap();
                }),
                None,
                Some(batch),
            );
        }
    }

    // The pipeline: one VAE epoch over `frames` frames (shuffled, Adam steps of 32), encoding
    // them all (batches of 528 = 16 sequences of 33, as train-wm does), then one LSTM epoch
    // over the latents (sequences of 33 latents, batches of 16: 16 x 32 steps per update).
    let n = o.frames;
    if want("vae_epoch") || want("encode_all") || want("lstm_epoch") {
        let mut m = model(k, 32);
        let frames = frames_f32(&u8s, n);
        let epoch_reps = 3;
        if want("vae_epoch") {
            let mut r = ChaCha8Rng::seed_from_u64(2);
            report(
                "vae_epoch",
                time(0, epoch_reps, || {
                    m.vae_step(&frames, &mut r, true).unwrap();
                }),
                None,
                Some(n),
            );
        }
        let mut latents = Vec::new();
        let samples = time(0, epoch_reps, || {
            latents.clear();
            for s in (0..n).step_by(528) {
                let len = 528.min(n - s);
                let obs = Tensor::from_u8(&[len, 64, 64, 3], u8s[s * 12288..(s + len) * 12288].to_vec()).unwrap();
                latents.extend_from_slice(m.encode(obs.view()).unwrap().as_f32().unwrap());
            }
        });
        if want("encode_all") {
            report("encode_all", samples, None, Some(n));
        }
        if want("lstm_epoch") {
            let seqs = n / 33;
            let z = CTensor::from_vec(latents[..seqs * 33 * 32].to_vec(), (seqs, 33, 32), &Device::Cpu).unwrap();
            let a = (randn(&mut rng, &[seqs, 32, 3]) * 0.5).unwrap();
            let rw = (randn(&mut rng, &[seqs, 32]) * 0.1).unwrap();
            let d = CTensor::zeros((seqs, 32), CDType::F32, &Device::Cpu).unwrap();
            report(
                "lstm_epoch",
                time(0, epoch_reps, || {
                    for s in (0..seqs).step_by(16) {
                        let len = 16.min(seqs - s);
                        let nr = |t: &CTensor| t.narrow(0, s, len).unwrap();
                        m.rnn_step(&nr(&z), &nr(&a), &nr(&rw), &nr(&d), true).unwrap();
                    }
                }),
                None,
                Some(seqs),
            );
        }
    }
}
