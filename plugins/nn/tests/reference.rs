//! Every fast op against candle's own ops (the `Backend::Candle` path): outputs and gradients,
//! on random shapes with odd sizes, strides, padding and batch sizes large enough to use
//! several threads and several samples per GEMM block.

use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use wm_nn::{Act, AdamWConfig, Backend};

fn randn(rng: &mut ChaCha8Rng, shape: &[usize]) -> Tensor {
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random::<f32>() * 2.0 - 1.0).collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

/// Asserts `got` is within `tol` of `want`, relative to `want`'s largest magnitude.
fn close(what: &str, got: &Tensor, want: &Tensor, tol: f32) {
    assert_eq!(got.dims(), want.dims(), "{what}: shapes");
    let (g, w) = (values(got), values(want));
    let scale = w.iter().fold(1e-3f32, |m, v| m.max(v.abs()));
    for (i, (a, b)) in g.iter().zip(&w).enumerate() {
        assert!(
            (a - b).abs() <= tol * scale && a.is_finite(),
            "{what}: element {i} of {:?}: {a} vs {b} (scale {scale})",
            got.dims()
        );
    }
}

/// An op's output, the gradient of its first input and (when wanted) of its second.
type OpResult = (Tensor, Tensor, Option<Tensor>);

/// Asserts two [`OpResult`]s agree within `tol` (see [`close`]).
fn close_op(what: &str, got: &OpResult, want: &OpResult, tol: f32) {
    close(&format!("{what} output"), &got.0, &want.0, tol);
    close(&format!("{what} first gradient"), &got.1, &want.1, tol);
    assert_eq!(
        got.2.is_some(),
        want.2.is_some(),
        "{what}: second gradient on one side only"
    );
    if let (Some(a), Some(b)) = (&got.2, &want.2) {
        close(&format!("{what} second gradient"), a, b, tol);
    }
}

#[derive(Debug, Clone, Copy)]
struct ConvCase {
    b: usize,
    cin: usize,
    cout: usize,
    h: usize,
    w: usize,
    k: usize,
    s: usize,
    p: usize,
    op: usize,
}

fn conv_cases(rng: &mut ChaCha8Rng, transposed: bool) -> Vec<ConvCase> {
    let mut cases = vec![
        // The VAE's layers at 64 pixels, small batches (several threads, blocks of samples).
        ConvCase {
            b: 5,
            cin: 3,
            cout: 32,
            h: 64,
            w: 64,
            k: 4,
            s: 2,
            p: 0,
            op: 0,
        },
        ConvCase {
            b: 7,
            cin: 64,
            cout: 128,
            h: 14,
            w: 14,
            k: 4,
            s: 2,
            p: 0,
            op: 0,
        },
        ConvCase {
            b: 9,
            cin: 128,
            cout: 256,
            h: 6,
            w: 6,
            k: 4,
            s: 2,
            p: 0,
            op: 0,
        },
        // 1x1 kernel, stride 1, no padding; and padding as large as the kernel allows.
        ConvCase {
            b: 2,
            cin: 5,
            cout: 3,
            h: 7,
            w: 9,
            k: 1,
            s: 1,
            p: 0,
            op: 0,
        },
        ConvCase {
            b: 3,
            cin: 2,
            cout: 4,
            h: 5,
            w: 6,
            k: 3,
            s: 1,
            p: 2,
            op: 0,
        },
    ];
    if transposed {
        cases = vec![
            ConvCase {
                b: 5,
                cin: 256,
                cout: 128,
                h: 2,
                w: 2,
                k: 4,
                s: 2,
                p: 0,
                op: 0,
            },
            ConvCase {
                b: 7,
                cin: 64,
                cout: 32,
                h: 14,
                w: 14,
                k: 4,
                s: 2,
                p: 0,
                op: 1,
            },
            ConvCase {
                b: 6,
                cin: 32,
                cout: 3,
                h: 31,
                w: 31,
                k: 4,
                s: 2,
                p: 0,
                op: 0,
            },
            ConvCase {
                b: 2,
                cin: 5,
                cout: 3,
                h: 7,
                w: 9,
                k: 1,
                s: 1,
                p: 0,
                op: 0,
            },
            ConvCase {
                b: 3,
                cin: 4,
                cout: 2,
                h: 5,
                w: 6,
                k: 3,
                s: 3,
                p: 1,
                op: 2,
            },
        ];
    }
    for _ in 0..14 {
        let k: usize = rng.random_range(1..=5);
        let s = rng.random_range(1..=3);
        let p = rng.random_range(0..k);
        let op = if transposed { rng.random_range(0..s) } else { 0 };
        // The smallest input with a non-empty output.
        let lo = if transposed {
            1 + (2 * p + 1).saturating_sub(k).div_ceil(s)
        } else {
            k.saturating_sub(2 * p).max(1)
        };
        cases.push(ConvCase {
            b: rng.random_range(1..=6),
            cin: rng.random_range(1..=7),
            cout: rng.random_range(1..=9),
            h: rng.random_range(lo..=lo + 11),
            w: rng.random_range(lo..=lo + 11),
            k,
            s,
            p,
            op,
        });
    }
    cases
}

/// The inputs of a conv test case: `x`, `w`, `b` and the loss weights `r` (`loss = sum(y * r)`).
fn conv_inputs(c: ConvCase, transposed: bool, seed: u64) -> [Tensor; 4] {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = randn(&mut rng, &[c.b, c.cin, c.h, c.w]);
    let wshape = if transposed {
        [c.cin, c.cout, c.k, c.k]
    } else {
        [c.cout, c.cin, c.k, c.k]
    };
    let w = randn(&mut rng, &wshape);
    let b = randn(&mut rng, &[c.cout]);
    let (oh, ow) = out_size(c, transposed);
    let r = randn(&mut rng, &[c.b, c.cout, oh, ow]);
    [x, w, b, r]
}

fn out_size(c: ConvCase, transposed: bool) -> (usize, usize) {
    let f = |n: usize| {
        if transposed {
            (n - 1) * c.s + c.k + c.op - 2 * c.p
        } else {
            (n + 2 * c.p - c.k) / c.s + 1
        }
    };
    (f(c.h), f(c.w))
}

/// Output and gradients of one conv layer (then `act`) through `wm_nn` with `backend`, with
/// `x`, `w` and `b` all variables (or `x` a constant). The gradients are an error where candle's own
/// backward fails (its conv2d backward assumes the same output padding along both axes).
#[allow(clippy::type_complexity)]
fn conv_run(
    c: ConvCase,
    transposed: bool,
    act: Act,
    backend: Backend,
    x_grad: bool,
    seed: u64,
) -> (Tensor, candle_core::Result<Vec<(String, Tensor)>>) {
    let [x, w, b, r] = conv_inputs(c, transposed, seed);
    let (xv, w, b) = (
        Var::from_tensor(&x).unwrap(),
        Var::from_tensor(&w).unwrap(),
        Var::from_tensor(&b).unwrap(),
    );
    let xin = if x_grad { xv.as_tensor().clone() } else { x.clone() };
    let y = if transposed {
        wm_nn::conv_transpose2d(&xin, &w, Some(&b), c.s, c.p, c.op, act, backend)
    } else {
        wm_nn::conv2d(&xin, &w, Some(&b), c.s, c.p, act, backend)
    }
    .unwrap();
    let grads = (&y * &r).unwrap().sum_all().unwrap().backward().map(|grads| {
        let mut out = vec![];
        if x_grad {
            out.push(("dx".to_string(), grads.get(&xv).unwrap().clone()));
        } else if backend == Backend::Fast {
            assert!(grads.get(&x).is_none(), "no gradient is computed for a constant input");
        }
        out.push(("dw".into(), grads.get(&w).unwrap().clone()));
        out.push(("db".into(), grads.get(&b).unwrap().clone()));
        out
    });
    (y, grads)
}

/// A direct-loop reference in f64: `(y, dx, dw, db)` of `loss = sum(act(conv(x)) * r)`.
fn conv_naive(c: ConvCase, transposed: bool, act: Act, seed: u64) -> [Tensor; 4] {
    let [x, w, b, r] = conv_inputs(c, transposed, seed).map(|t| values(&t));
    let (oh, ow) = out_size(c, transposed);
    let (mut y, mut dx, mut dw) = (
        vec![0f64; c.b * c.cout * oh * ow],
        vec![0f64; x.len()],
        vec![0f64; w.len()],
    );
    // (small, big) spatial sizes: the conv reads the big grid, the transposed conv writes it.
    let (sh, sw, bh, bw) = if transposed {
        (c.h, c.w, oh, ow)
    } else {
        (oh, ow, c.h, c.w)
    };
    // Every (x index, w index, y index) product of the layer, in order.
    let mut taps = vec![];
    for n in 0..c.b {
        for ci in 0..c.cin {
            for co in 0..c.cout {
                for ki in 0..c.k {
                    for kj in 0..c.k {
                        let wi = if transposed {
                            ((ci * c.cout + co) * c.k + ki) * c.k + kj
                        } else {
                            ((co * c.cin + ci) * c.k + ki) * c.k + kj
                        };
                        for sy in 0..sh {
                            for sx in 0..sw {
                                let (by, bx) = (
                                    (sy * c.s + ki) as isize - c.p as isize,
                                    (sx * c.s + kj) as isize - c.p as isize,
                                );
                                if by < 0 || bx < 0 || by as usize >= bh || bx as usize >= bw {
                                    continue;
                                }
                                let (by, bx) = (by as usize, bx as usize);
                                let (xi, yi) = if transposed {
                                    (
                                        ((n * c.cin + ci) * c.h + sy) * c.w + sx,
                                        ((n * c.cout + co) * oh + by) * ow + bx,
                                    )
                                } else {
                                    (
                                        ((n * c.cin + ci) * c.h + by) * c.w + bx,
                                        ((n * c.cout + co) * oh + sy) * ow + sx,
                                    )
                                };
                                taps.push((xi, wi, yi));
                            }
                        }
                    }
                }
            }
        }
    }
    for &(xi, wi, yi) in &taps {
        y[yi] += x[xi] as f64 * w[wi] as f64;
    }
    // The activation and the gradient before it.
    let mut g = vec![0f64; y.len()];
    let mut db = vec![0f64; c.cout];
    for (i, v) in y.iter_mut().enumerate() {
        let co = (i / (oh * ow)) % c.cout;
        let z = *v + b[co] as f64;
        let (a, da) = match act {
            Act::Identity => (z, 1.0),
            Act::Relu => (z.max(0.0), if z > 0.0 { 1.0 } else { 0.0 }),
            Act::Sigmoid => {
                let s = 1.0 / (1.0 + (-z).exp());
                (s, s * (1.0 - s))
            }
        };
        *v = a;
        g[i] = r[i] as f64 * da;
        db[co] += g[i];
    }
    for &(xi, wi, yi) in &taps {
        dx[xi] += g[yi] * w[wi] as f64;
        dw[wi] += g[yi] * x[xi] as f64;
    }
    let t = |v: Vec<f64>, shape: &[usize]| {
        Tensor::from_vec(v.into_iter().map(|v| v as f32).collect::<Vec<_>>(), shape, &Device::Cpu).unwrap()
    };
    let wshape = if transposed {
        [c.cin, c.cout, c.k, c.k]
    } else {
        [c.cout, c.cin, c.k, c.k]
    };
    [
        t(y, &[c.b, c.cout, oh, ow]),
        t(dx, &[c.b, c.cin, c.h, c.w]),
        t(dw, &wshape),
        t(db, &[c.cout]),
    ]
}

fn check_conv(transposed: bool) {
    let mut rng = ChaCha8Rng::seed_from_u64(if transposed { 7 } else { 3 });
    let mut candle_grads = 0;
    let cases = conv_cases(&mut rng, transposed);
    for (i, c) in cases.iter().copied().enumerate() {
        let x_grad = i % 4 != 3;
        // Every activation on every kind of case (the cases come in no order of kind).
        let act = [Act::Identity, Act::Relu, Act::Sigmoid][i % 3];
        let (y, grads) = conv_run(c, transposed, act, Backend::Fast, x_grad, i as u64);
        let grads = grads.unwrap();
        // Against candle's op: the output always, the gradients where candle can compute them.
        let (y_ref, grads_ref) = conv_run(c, transposed, act, Backend::Candle, x_grad, i as u64);
        close(&format!("{c:?} {act:?} y (candle)"), &y, &y_ref, 1e-4);
        if let Ok(grads_ref) = grads_ref {
            candle_grads += 1;
            for ((name, got), (_, want)) in grads.iter().zip(&grads_ref) {
                close(&format!("{c:?} {act:?} {name} (candle)"), got, want, 1e-4);
            }
        }
        // Against the direct loops: everything.
        let [yn, dxn, dwn, dbn] = conv_naive(c, transposed, act, i as u64);
        close(&format!("{c:?} {act:?} y (loops)"), &y, &yn, 1e-4);
        let naive = if x_grad { vec![dxn, dwn, dbn] } else { vec![dwn, dbn] };
        for ((name, got), want) in grads.iter().zip(&naive) {
            close(&format!("{c:?} {act:?} {name} (loops)"), got, want, 1e-4);
        }
    }
    assert!(
        candle_grads >= cases.len() / 2,
        "candle's backward ran on only {candle_grads} cases"
    );
}

#[test]
fn conv2d_matches_candle_forward_and_backward() {
    check_conv(false);
}

#[test]
fn conv_transpose2d_matches_candle_forward_and_backward() {
    check_conv(true);
}

#[test]
fn conv_takes_strided_inputs_and_no_bias() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // A permuted (non-contiguous) input, and no bias.
    let x = randn(&mut rng, &[3, 9, 8, 4]).permute((0, 3, 1, 2)).unwrap();
    assert!(!x.is_contiguous());
    let w = randn(&mut rng, &[5, 4, 3, 3]);
    let got = wm_nn::conv2d(&x, &w, None, 2, 1, Act::Identity, Backend::Fast).unwrap();
    let want = x.conv2d(&w, 1, 2, 1, 1).unwrap();
    close("strided conv2d", &got, &want, 1e-5);
    let wt = randn(&mut rng, &[4, 6, 3, 3]);
    let got = wm_nn::conv_transpose2d(&x, &wt, None, 2, 1, 1, Act::Identity, Backend::Fast).unwrap();
    let want = x.conv_transpose2d(&wt, 1, 1, 2, 1).unwrap();
    close("strided conv_transpose2d", &got, &want, 1e-5);
}

#[test]
fn conv_refuses_shapes_that_do_not_fit() {
    let x = Tensor::zeros((1, 3, 8, 8), DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::zeros((4, 2, 3, 3), DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::conv2d(&x, &w, None, 1, 0, Act::Relu, Backend::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("do not fit"), "{e}");
    let w = Tensor::zeros((4, 3, 9, 9), DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::conv2d(&x, &w, None, 1, 0, Act::Relu, Backend::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("larger than the padded input"), "{e}");
    let w = Tensor::zeros((3, 4, 3, 3), DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::conv_transpose2d(&x, &w, None, 2, 0, 2, Act::Sigmoid, Backend::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("smaller than the stride"), "{e}");
}

#[test]
fn fused_relu_keeps_nan() {
    // An activation must not hide a NaN that reached the layer (say, from an env).
    let mut rng = ChaCha8Rng::seed_from_u64(12);
    let mut v = values(&randn(&mut rng, &[2, 3, 6, 6]));
    v[40] = f32::NAN;
    let x = Tensor::from_vec(v, (2, 3, 6, 6), &Device::Cpu).unwrap();
    let w = randn(&mut rng, &[4, 3, 3, 3]);
    let y = values(&wm_nn::conv2d(&x, &w, None, 1, 0, Act::Relu, Backend::Fast).unwrap());
    assert!(
        y.iter().any(|v| v.is_nan()),
        "the NaN input was hidden by the fused ReLU"
    );
}

#[test]
fn squared_error_sum_matches_candle() {
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    // Odd sizes (a tail after the 16-lane blocks) and more than one 4096-value block.
    for shape in [vec![3usize, 5, 7], vec![2, 3, 41, 43], vec![1]] {
        for target_grad in [false, true] {
            let run = |backend: Backend| {
                let mut rng = ChaCha8Rng::seed_from_u64(shape.iter().product::<usize>() as u64);
                let y = Var::from_tensor(&randn(&mut rng, &shape)).unwrap();
                let t = Var::from_tensor(&randn(&mut rng, &shape)).unwrap();
                let tin = if target_grad {
                    t.as_tensor().clone()
                } else {
                    t.as_tensor().detach()
                };
                let loss = wm_nn::squared_error_sum(y.as_tensor(), &tin, backend).unwrap();
                assert_eq!(loss.dims(), [0usize; 0], "a scalar");
                let g = (&loss * 0.37).unwrap().backward().unwrap();
                let dt = g.get(&t).cloned();
                assert_eq!(
                    dt.is_some(),
                    target_grad,
                    "gradient of the target only when it is a variable"
                );
                (loss, g.get(&y).unwrap().clone(), dt)
            };
            close_op(&format!("{shape:?}"), &run(Backend::Fast), &run(Backend::Candle), 1e-5);
        }
    }
    let a = randn(&mut rng, &[2, 3]);
    let b = randn(&mut rng, &[3, 2]);
    let e = wm_nn::squared_error_sum(&a, &b, Backend::Fast).unwrap_err().to_string();
    assert!(e.contains("differ"), "{e}");
}

#[test]
fn mixture_nll_matches_candle() {
    for (case, &(n, k, l, z_grad)) in [(7usize, 5usize, 32usize, false), (3, 1, 3, true), (64, 4, 5, true)]
        .iter()
        .enumerate()
    {
        let run = |backend: Backend| {
            let mut rng = ChaCha8Rng::seed_from_u64(40 + case as u64);
            // Log-sigmas spread over [-9, 5], so some fall outside the clamp range [-7, 3].
            let mut v = values(&randn(&mut rng, &[n, k * (1 + 2 * l)]));
            for row in v.chunks_exact_mut(k * (1 + 2 * l)) {
                for s in &mut row[k + k * l..] {
                    *s = *s * 7.0 - 2.0;
                }
            }
            let p = Var::from_tensor(&Tensor::from_vec(v, (n, k * (1 + 2 * l)), &Device::Cpu).unwrap()).unwrap();
            let z = Var::from_tensor(&(randn(&mut rng, &[n, l]) * 2.0).unwrap()).unwrap();
            let zin = if z_grad {
                z.as_tensor().clone()
            } else {
                z.as_tensor().detach()
            };
            let nll = wm_nn::mixture_nll(p.as_tensor(), &zin, k, (-7.0, 3.0), backend).unwrap();
            assert_eq!(nll.dims(), [n]);
            let r = randn(&mut rng, &[n]);
            let g = (&nll * &r).unwrap().sum_all().unwrap().backward().unwrap();
            let dz = g.get(&z).cloned();
            assert_eq!(
                dz.is_some(),
                z_grad,
                "a gradient of the targets only when they are a variable"
            );
            (nll, g.get(&p).unwrap().clone(), dz)
        };
        close_op(
            &format!("case {case}"),
            &run(Backend::Fast),
            &run(Backend::Candle),
            1e-4,
        );
    }
    let p = Tensor::zeros((2, 11), DType::F32, &Device::Cpu).unwrap();
    let z = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::mixture_nll(&p, &z, 2, (-7.0, 3.0), Backend::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("do not fit"), "{e}");
}

#[test]
fn linear_matches_candle() {
    // (N, I, O, bias, x is a variable): sizes around the GEMM tiles and one large enough for
    // several threads.
    for (case, &(n, i, o, bias, x_grad)) in [
        (1usize, 1usize, 1usize, true, true),
        (7, 13, 5, false, true),
        (512, 256, 327, true, false),
        (33, 1024, 32, true, true),
    ]
    .iter()
    .enumerate()
    {
        let run = |backend: Backend| {
            let mut rng = ChaCha8Rng::seed_from_u64(70 + case as u64);
            let x = Var::from_tensor(&randn(&mut rng, &[n, i])).unwrap();
            let w = Var::from_tensor(&randn(&mut rng, &[o, i])).unwrap();
            let b = Var::from_tensor(&randn(&mut rng, &[o])).unwrap();
            let xin = if x_grad {
                x.as_tensor().clone()
            } else {
                x.as_tensor().detach()
            };
            let y = wm_nn::linear(&xin, w.as_tensor(), bias.then_some(b.as_tensor()), backend).unwrap();
            assert_eq!(y.dims(), [n, o]);
            let r = randn(&mut rng, &[n, o]);
            let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
            assert_eq!(
                g.get(&x).is_some(),
                x_grad,
                "case {case}: input gradient only for a variable"
            );
            assert_eq!(g.get(&b).is_some(), bias, "case {case}: bias gradient only with a bias");
            let dw = g.get(&w).unwrap().clone();
            let db = g.get(&b).cloned();
            let dx = g.get(&x).cloned();
            (y, dw, db, dx)
        };
        let (got, want) = (run(Backend::Fast), run(Backend::Candle));
        close_op(
            &format!("case {case}"),
            &(got.0, got.1, got.2),
            &(want.0, want.1, want.2),
            1e-4,
        );
        if let (Some(a), Some(b)) = (&got.3, &want.3) {
            close(&format!("case {case} input gradient"), a, b, 1e-4);
        }
    }
    let x = Tensor::zeros((2, 3), DType::F32, &Device::Cpu).unwrap();
    let w = Tensor::zeros((4, 5), DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::linear(&x, &w, None, Backend::Fast).unwrap_err().to_string();
    assert!(e.contains("do not fit"), "{e}");
}

#[test]
fn mdn_rnn_loss_matches_candle() {
    // (N, K, L, targets are variables): the last takes the candle path on both sides, and
    // must still give the targets' gradients.
    for (case, &(n, k, l, t_grad)) in [(512usize, 5usize, 32usize, false), (3, 1, 3, false), (9, 4, 5, true)]
        .iter()
        .enumerate()
    {
        let w = k * (1 + 2 * l) + 2;
        let run = |backend: Backend| {
            let mut rng = ChaCha8Rng::seed_from_u64(80 + case as u64);
            // Log-sigmas spread over [-9, 5], so some fall outside the clamp range [-7, 3];
            // done logits over [-12, 12].
            let mut v = values(&randn(&mut rng, &[n, w]));
            for row in v.chunks_exact_mut(w) {
                for s in &mut row[k + k * l..w - 2] {
                    *s = *s * 7.0 - 2.0;
                }
                row[w - 1] *= 12.0;
            }
            let y = Var::from_tensor(&Tensor::from_vec(v, (n, w), &Device::Cpu).unwrap()).unwrap();
            let z = Var::from_tensor(&(randn(&mut rng, &[n, l]) * 2.0).unwrap()).unwrap();
            let r = randn(&mut rng, &[n]);
            let d = Tensor::from_vec(
                (0..n).map(|_| f32::from(rng.random::<bool>())).collect::<Vec<_>>(),
                n,
                &Device::Cpu,
            )
            .unwrap();
            let zin = if t_grad {
                z.as_tensor().clone()
            } else {
                z.as_tensor().detach()
            };
            let out = wm_nn::mdn_rnn_loss(y.as_tensor(), &zin, &r, &d, k, (-7.0, 3.0), backend).unwrap();
            assert_eq!(out.dims(), [3]);
            // Weights that tell the three parts' gradients apart.
            let mix = Tensor::new(&[1.0f32, 0.5, 2.0], &Device::Cpu).unwrap();
            let g = (&out * &mix).unwrap().sum_all().unwrap().backward().unwrap();
            let dz = g.get(&z).cloned();
            assert_eq!(dz.is_some(), t_grad, "case {case}: target gradients only for variables");
            (out, g.get(&y).unwrap().clone(), dz)
        };
        let (got, want) = (run(Backend::Fast), run(Backend::Candle));
        close_op(&format!("case {case}"), &got, &want, 1e-4);
        // The mixture's gradients (up to 1e6 where sigma is e^-7) would hide errors in the
        // reward and done columns: those are compared on their own scale too.
        let cols = |t: &Tensor, at: usize| t.narrow(1, at, 1).unwrap();
        for (at, what) in [(w - 2, "reward"), (w - 1, "done")] {
            close(
                &format!("case {case} {what} gradient"),
                &cols(&got.1, at),
                &cols(&want.1, at),
                1e-4,
            );
        }
    }
    // Its parts are the per-row losses' means.
    let mut rng = ChaCha8Rng::seed_from_u64(89);
    let (n, k, l) = (6, 2, 3);
    let y = randn(&mut rng, &[n, k * (1 + 2 * l) + 2]);
    let (z, r) = (randn(&mut rng, &[n, l]), randn(&mut rng, &[n]));
    let d = Tensor::zeros(n, DType::F32, &Device::Cpu).unwrap();
    let out = values(&wm_nn::mdn_rnn_loss(&y, &z, &r, &d, k, (-7.0, 3.0), Backend::Fast).unwrap());
    let p = y.narrow(1, 0, k * (1 + 2 * l)).unwrap();
    let nll = values(&wm_nn::mixture_nll(&p, &z, k, (-7.0, 3.0), Backend::Fast).unwrap());
    let want = nll.iter().sum::<f32>() / n as f32 / l as f32;
    assert!(
        (out[0] - want).abs() < 1e-5 * want.abs().max(1.0),
        "{} vs {want}",
        out[0]
    );
    let yv = values(&y);
    let rv = values(&r);
    let se: f32 = (0..n)
        .map(|i| (yv[i * (k * (1 + 2 * l) + 2) + k * (1 + 2 * l)] - rv[i]).powi(2))
        .sum();
    assert!((out[1] - se / n as f32).abs() < 1e-5, "{} vs {}", out[1], se / n as f32);
    let e = wm_nn::mdn_rnn_loss(&y, &z, &r, &d, 3, (-7.0, 3.0), Backend::Fast)
        .unwrap_err()
        .to_string();
    assert!(e.contains("do not fit"), "{e}");
}

/// Outputs and gradients (of `sum(h * r1)`) of an LSTM over a sequence.
fn lstm_run(dims: (usize, usize, usize, usize), with_keep: bool, backend: Backend, seed: u64) -> Vec<(String, Tensor)> {
    let (b, t, i, h) = dims;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = Var::from_tensor(&randn(&mut rng, &[b, t, i])).unwrap();
    let w_ih = Var::from_tensor(&randn(&mut rng, &[4 * h, i])).unwrap();
    let w_hh = Var::from_tensor(&(randn(&mut rng, &[4 * h, h]) * 0.5).unwrap()).unwrap();
    let bias = Var::from_tensor(&randn(&mut rng, &[4 * h])).unwrap();
    let h0 = randn(&mut rng, &[b, h]);
    let c0 = randn(&mut rng, &[b, h]);
    let keep: Vec<f32> = (0..b * t)
        .map(|_| if rng.random::<f32>() < 0.2 { 0.0 } else { 1.0 })
        .collect();
    let keep = Tensor::from_vec(keep, (b, t), &Device::Cpu).unwrap();
    let out = wm_nn::lstm(&x, &w_ih, &w_hh, &bias, &h0, &c0, with_keep.then_some(&keep), backend).unwrap();
    let r1 = randn(&mut rng, out.h.dims());
    let loss = (&out.h * &r1).unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    vec![
        ("h".into(), out.h.clone()),
        ("c".into(), out.c.clone()),
        ("dx".into(), g.get(&x).unwrap().clone()),
        ("dw_ih".into(), g.get(&w_ih).unwrap().clone()),
        ("dw_hh".into(), g.get(&w_hh).unwrap().clone()),
        ("dbias".into(), g.get(&bias).unwrap().clone()),
    ]
}

#[test]
fn lstm_matches_candle_forward_and_backward() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut cases = vec![(16, 32, 35, 256), (1, 1, 3, 2), (3, 7, 1, 5)];
    for _ in 0..6 {
        cases.push((
            rng.random_range(1..=9),
            rng.random_range(1..=12),
            rng.random_range(1..=10),
            rng.random_range(1..=33),
        ));
    }
    for (n, dims) in cases.into_iter().enumerate() {
        for with_keep in [false, true] {
            let fast = lstm_run(dims, with_keep, Backend::Fast, n as u64);
            let reference = lstm_run(dims, with_keep, Backend::Candle, n as u64);
            for ((name, got), (_, want)) in fast.iter().zip(&reference) {
                close(&format!("lstm {dims:?} keep {with_keep} {name}"), got, want, 2e-4);
            }
        }
    }
}

#[test]
fn lstm_keep_mask_resets_the_state() {
    // With keep = 0 after step 0, step 1 starts from zeros: its output equals a fresh run's.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let (b, i, h) = (2, 3, 4);
    let x = randn(&mut rng, &[b, 2, i]);
    let (w_ih, w_hh, bias) = (
        randn(&mut rng, &[4 * h, i]),
        randn(&mut rng, &[4 * h, h]),
        randn(&mut rng, &[4 * h]),
    );
    let z = Tensor::zeros((b, h), DType::F32, &Device::Cpu).unwrap();
    let keep = Tensor::from_vec(vec![0f32, 1.0, 0.0, 1.0], (b, 2), &Device::Cpu).unwrap();
    let both = wm_nn::lstm(&x, &w_ih, &w_hh, &bias, &z, &z, Some(&keep), Backend::Fast).unwrap();
    let second = x.narrow(1, 1, 1).unwrap();
    let fresh = wm_nn::lstm(&second, &w_ih, &w_hh, &bias, &z, &z, None, Backend::Fast).unwrap();
    close("reset", &both.h.narrow(1, 1, 1).unwrap(), &fresh.h, 1e-6);
}

/// Three AdamW steps over a few parameters (one without a gradient), returning everything.
fn adam_run(backend: Backend, clip: Option<f64>, weight_decay: f64) -> (Vec<Tensor>, Vec<f64>) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let shapes: [&[usize]; 4] = [&[300, 700], &[33], &[4, 5, 3, 3], &[17, 1]];
    let vars: Vec<Var> = shapes
        .iter()
        .map(|s| Var::from_tensor(&randn(&mut rng, s)).unwrap())
        .collect();
    let mut m: Vec<Tensor> = vars.iter().map(|v| v.zeros_like().unwrap()).collect();
    let mut v: Vec<Tensor> = vars.iter().map(|v| v.zeros_like().unwrap()).collect();
    let cfg = AdamWConfig {
        lr: 1e-2,
        weight_decay,
        ..AdamWConfig::default()
    };
    let mut norms = Vec::new();
    for step in 1..=3u64 {
        let grads: Vec<Tensor> = shapes
            .iter()
            .map(|s| (randn(&mut rng, s) * step as f64).unwrap())
            .collect();
        // The gradient of parameter 3 is missing, and parameter 0's is strided.
        let g0 = grads[0].t().unwrap().contiguous().unwrap().t().unwrap();
        let gs = [Some(&g0), Some(&grads[1]), Some(&grads[2]), None];
        let params: Vec<&Tensor> = vars.iter().map(|v| v.as_tensor()).collect();
        norms.push(wm_nn::adamw_step(&params, &gs, &mut m, &mut v, step, clip, &cfg, backend).unwrap());
    }
    let mut all: Vec<Tensor> = vars.iter().map(|v| v.as_tensor().copy().unwrap()).collect();
    all.extend(m);
    all.extend(v);
    (all, norms)
}

#[test]
fn adamw_matches_candle() {
    for (clip, wd) in [(None, 0.0), (Some(5.0), 0.0), (Some(1e9), 0.01)] {
        let (fast, nf) = adam_run(Backend::Fast, clip, wd);
        let (reference, nr) = adam_run(Backend::Candle, clip, wd);
        for (a, b) in nf.iter().zip(&nr) {
            assert!((a - b).abs() < 1e-6 * b, "norm {a} vs {b}");
        }
        for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
            close(&format!("adamw clip {clip:?} wd {wd}: tensor {i}"), a, b, 1e-5);
        }
    }
}

#[test]
fn adamw_refuses_a_non_finite_gradient_and_changes_nothing() {
    let p = Var::from_tensor(&Tensor::ones(4, DType::F32, &Device::Cpu).unwrap()).unwrap();
    let mut m = vec![p.zeros_like().unwrap()];
    let mut v = vec![p.zeros_like().unwrap()];
    let g = Tensor::from_vec(vec![1f32, f32::NAN, 0.0, 1.0], 4, &Device::Cpu).unwrap();
    for backend in [Backend::Fast, Backend::Candle] {
        let e = wm_nn::adamw_step(
            &[p.as_tensor()],
            &[Some(&g)],
            &mut m,
            &mut v,
            1,
            None,
            &AdamWConfig::default(),
            backend,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("gradient norm is NaN"), "{e}");
        assert_eq!(values(&p), vec![1.0; 4]);
        assert_eq!(values(&m[0]), vec![0.0; 4]);
    }
    // Moments that share memory with the parameter are refused (they would be updated twice).
    let mut same = vec![p.as_tensor().clone()];
    let mut v = vec![p.zeros_like().unwrap()];
    let g = Tensor::ones(4, DType::F32, &Device::Cpu).unwrap();
    let e = wm_nn::adamw_step(
        &[p.as_tensor()],
        &[Some(&g)],
        &mut same,
        &mut v,
        1,
        None,
        &AdamWConfig::default(),
        Backend::Fast,
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("shares memory"), "{e}");
}

#[test]
fn gradients_do_not_depend_on_thread_timing() {
    // Large enough to be split into several parts pulled by the threads in any order.
    let mut rng = ChaCha8Rng::seed_from_u64(21);
    let x = randn(&mut rng, &[24, 16, 14, 14]);
    let w = Var::from_tensor(&randn(&mut rng, &[32, 16, 4, 4])).unwrap();
    let wt = Var::from_tensor(&randn(&mut rng, &[16, 8, 4, 4])).unwrap();
    let run = || {
        let y = wm_nn::conv2d(&x, &w, None, 2, 0, Act::Relu, Backend::Fast).unwrap();
        let yt = wm_nn::conv_transpose2d(&x, &wt, None, 2, 0, 1, Act::Sigmoid, Backend::Fast).unwrap();
        let loss = (y.sqr().unwrap().sum_all().unwrap() + yt.sqr().unwrap().sum_all().unwrap()).unwrap();
        let g = loss.backward().unwrap();
        (values(g.get(&w).unwrap()), values(g.get(&wt).unwrap()))
    };
    let first = run();
    for _ in 0..6 {
        assert!(run() == first, "weight gradients differ between identical runs");
    }
}
