//! # wm-nn: fast CPU kernels for candle
//!
//! The layers that dominate training the world model and the pixel policies, as candle ops
//! with a backward, so they mix freely with candle's own ops and autograd:
//!
//! - [`conv2d`] and [`conv_transpose2d`] (NCHW, square kernels, bias and activation fused):
//!   im2col / col2im around one GEMM per block of samples, forward and backward, except the
//!   forward of [`conv2d`] on a CPU with AVX2 and FMA but not AVX-512, which is a direct
//!   convolution (a GEMM microkernel that reads the image through a table of offsets: no
//!   im2col matrix; on AVX-512 the `gemm` crate's 512-bit kernels keep it);
//! - [`linear`]: a fully connected layer as one op;
//! - [`squared_error_sum`]: a reconstruction loss as one op;
//! - [`mixture_nll`]: a mixture-density network's loss as one op, and [`mdn_rnn_loss`]: the
//!   whole loss of a world model's recurrent head (mixture, reward, done) as one op;
//! - [`lstm`]: the LSTM recurrence over a whole sequence as one op, with its backward through
//!   time and per-step state resets;
//! - [`adamw_step`] (and its parts [`grad_norm`], [`adamw_update`]): AdamW with global
//!   gradient-norm clipping, updating parameters and moments in place.
//!
//! Every function takes a [`Backend`]: [`Backend::Fast`] runs these kernels, and
//! [`Backend::Candle`] runs the same computation in plain candle ops (the reference the tests
//! compare against, and the fallback). Tensors that are not `f32` on the CPU always take the
//! candle path.
//!
//! GEMMs go through the `gemm` crate (what candle uses), which picks the widest SIMD the CPU
//! has at run time (AVX-512 on the first development machines, AVX2 on the later ones); the
//! direct convolution is AVX2 and FMA intrinsics (a 16 x 6 tile, as the `gemm` crate's AVX2
//! microkernel); the element-wise loops here are
//! compiled for AVX-512, AVX2 and the baseline and chosen the same way. Threads are rayon's
//! global pool, so `RAYON_NUM_THREADS` sets them; an op splits its batch into parts that the
//! threads pull (the calling thread among them), the LSTM splits its hidden units between the
//! threads, which step through the sequence together, and small ops run on one thread. How
//! the work is split depends on the number of threads, and so can the last bits of a sum;
//! which thread runs which part does not (the same inputs and thread count give the same bits).
//! Scratch buffers are kept per thread and reused: the kernels allocate only their outputs.

mod act;
mod adam;
mod conv;
mod direct;
pub mod export;
mod gemm;
mod geom;
mod linear;
mod lstm;
mod mdn;
mod ops;
mod par;
mod simd;

pub use adam::{AdamWConfig, adamw_update, grad_norm};
pub use par::threads;

/// Keeps freed memory for reuse instead of handing it back to the kernel: sets glibc's
/// `M_MMAP_MAX` to 0 (no block gets its own `mmap`; all come from the heap, whatever their
/// size: a thread's arena still falls back to `mmap` for a block larger than its 64 MiB heap),
/// `M_MMAP_THRESHOLD` to 32 MiB (its largest allowed value, for that fallback) and
/// `M_TRIM_THRESHOLD` to 1 GiB, once per process (later calls do nothing; elsewhere than glibc
/// it does nothing). Training allocates and frees the same large activation and gradient
/// buffers every step; with glibc's defaults each of them is a fresh `mmap` whose pages are
/// faulted in and zeroed again, which costs as much as the arithmetic on this kind of machine
/// (see docs/RESULTS.md: `ppo-pixels` learned 1.6x faster with it, with 10% more resident
/// memory). The price: up to 1 GiB of freed memory stays with the process. The world model
/// and the PPO CNN call this when they use the fast kernels.
pub fn tune_allocator() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        {
            unsafe extern "C" {
                fn mallopt(param: std::ffi::c_int, value: std::ffi::c_int) -> std::ffi::c_int;
            }
            const M_TRIM_THRESHOLD: std::ffi::c_int = -1;
            const M_MMAP_THRESHOLD: std::ffi::c_int = -3;
            const M_MMAP_MAX: std::ffi::c_int = -4;
            // SAFETY: mallopt only changes three of glibc's malloc tunables; any value is valid
            // (it returns 0 and changes nothing for one it refuses).
            unsafe {
                mallopt(M_MMAP_MAX, 0);
                mallopt(M_MMAP_THRESHOLD, 32 << 20);
                mallopt(M_TRIM_THRESHOLD, 1 << 30);
            }
        }
    });
}

/// What [`use_candle_threads_default`] sets `CANDLE_NUM_THREADS` to: `"1"`, so candle's own
/// element-wise thread pool has no workers and its element-wise ops run on the calling
/// thread.
pub const CANDLE_THREADS_DEFAULT: &str = "1";

/// Sets `CANDLE_NUM_THREADS` to [`CANDLE_THREADS_DEFAULT`] unless it is set already.
///
/// candle 0.11 runs large element-wise ops on a thread pool of its own (besides rayon's).
/// Its workers are pinned to cores and spin (25,000 `pause` instructions, about a
/// millisecond) after every op. On a 2-core machine that takes a core away from this crate's
/// kernels, which run on rayon's threads. The heavy work is in this crate's kernels, and
/// candle's remaining element-wise ops are small, so one thread costs them little (VAE
/// training step at batch 32 on 2 threads: median 76 ms with candle's pool, 69 ms without;
/// docs/RESULTS.md, "Neural-network speed"). candle reads the variable once, at its first
/// element-wise op.
///
/// # Safety
/// Changes the process environment: call it first thing in `main`, before any other thread
/// starts (the `wmrun` binary and the benchmarks do).
pub unsafe fn use_candle_threads_default() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        // SAFETY: the caller guarantees no other thread runs yet.
        unsafe { std::env::set_var("CANDLE_NUM_THREADS", CANDLE_THREADS_DEFAULT) };
    }
}

use candle_core::{DType, Device, Result, Tensor, bail};
use serde::{Deserialize, Serialize};

/// Which implementation an op uses (config value `"fast"` or `"candle"`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    /// This crate's kernels (f32 CPU tensors; anything else falls back to candle).
    #[default]
    Fast,
    /// Plain candle ops.
    Candle,
}

impl Backend {
    /// Whether this is [`Backend::Candle`].
    pub fn is_candle(self) -> bool {
        self == Backend::Candle
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Backend::Fast => "fast",
            Backend::Candle => "candle",
        })
    }
}

/// Whether the fast kernels can take `t`: f32 on the CPU.
pub(crate) fn fast_ok(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && matches!(t.device(), Device::Cpu)
}

fn bias_or_zeros(b: Option<&Tensor>, n: usize, like: &Tensor) -> Result<Tensor> {
    match b {
        Some(b) => {
            if b.dims() != [n] {
                bail!("bias of shape {:?}, expected [{n}]", b.dims())
            }
            Ok(b.clone())
        }
        None => Tensor::zeros(n, like.dtype(), like.device()),
    }
}

/// An activation fused into a layer's output ([`conv2d`], [`conv_transpose2d`]): applied as
/// the output is written, and its derivative applied to the incoming gradient inside the op's
/// backward, so it costs no tensor op (and no pass over memory) of its own either way.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum Act {
    /// No activation.
    #[default]
    Identity,
    /// `max(x, 0)` (NaN stays NaN).
    Relu,
    /// The logistic function `1 / (1 + e^-x)`.
    Sigmoid,
}

impl Act {
    /// Applies the activation with candle ops (the reference of the fused one).
    pub fn apply_candle(self, t: Tensor) -> Result<Tensor> {
        match self {
            Act::Identity => Ok(t),
            Act::Relu => t.relu(),
            Act::Sigmoid => candle_nn::ops::sigmoid(&t),
        }
    }
}

/// 2-D convolution followed by `act`: `x [B, C_in, H, W]`, `w [C_out, C_in, K, K]`, optional
/// `bias [C_out]`, to `[B, C_out, (H + 2p - K) / s + 1, (W + 2p - K) / s + 1]` (PyTorch's
/// `conv2d` with one group and no dilation).
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    act: Act,
    backend: Backend,
) -> Result<Tensor> {
    if backend.is_candle() || !fast_ok(x) || !fast_ok(w) || bias.is_some_and(|b| !fast_ok(b)) {
        let y = x.conv2d(w, padding, stride, 1, 1)?;
        let y = match bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
            None => y,
        };
        return act.apply_candle(y);
    }
    let b = bias_or_zeros(bias, w.dim(0)?, w)?;
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, ops::Conv2d { stride, padding, act })
}

/// 2-D transposed convolution followed by `act`: `x [B, C_in, H, W]`, `w [C_in, C_out, K, K]`,
/// optional `bias [C_out]`, to `[B, C_out, (H - 1) s - 2p + K + op, (W - 1) s - 2p + K + op]`
/// (PyTorch's `conv_transpose2d` with one group and no dilation; `output_padding < stride`).
#[allow(clippy::too_many_arguments)]
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    act: Act,
    backend: Backend,
) -> Result<Tensor> {
    if backend.is_candle() || !fast_ok(x) || !fast_ok(w) || bias.is_some_and(|b| !fast_ok(b)) {
        let y = x.conv_transpose2d(w, padding, output_padding, stride, 1)?;
        let y = match bias {
            Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
            None => y,
        };
        return act.apply_candle(y);
    }
    let b = bias_or_zeros(bias, w.dim(1)?, w)?;
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &b.contiguous()?,
        ops::ConvTranspose2d {
            stride,
            padding,
            output_padding,
            act,
        },
    )
}

/// `sum((y - target)^2)` over every element, as a scalar tensor (summed in f64): the
/// reconstruction error of an autoencoder in one op, forward and backward (gradients to `y`,
/// and to `target` when it is a variable), instead of a subtraction, a square and a sum with
/// their three backward passes.
pub fn squared_error_sum(y: &Tensor, target: &Tensor, backend: Backend) -> Result<Tensor> {
    if y.dims() != target.dims() {
        bail!(
            "squared_error_sum: shapes {:?} and {:?} differ",
            y.dims(),
            target.dims()
        )
    }
    if backend.is_candle() || !fast_ok(y) || !fast_ok(target) {
        return (y - target)?.sqr()?.sum_all();
    }
    y.contiguous()?.apply_op2(&target.contiguous()?, ops::SquaredErrorSum)
}

/// A fully connected layer: `x [N, I]`, `w [O, I]`, optional `bias [O]` to
/// `x w^T + bias` (`[N, O]`, PyTorch's `linear`). On the fast kernels, one GEMM each way per
/// wanted gradient; gradients flow to every input that is a variable.
pub fn linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, backend: Backend) -> Result<Tensor> {
    let (_, i) = x.dims2()?;
    let (o, wi) = w.dims2()?;
    if wi != i {
        bail!(
            "linear: input {:?} and weight {:?} do not fit (expected [N, I] and [O, I])",
            x.dims(),
            w.dims()
        )
    }
    let b = bias_or_zeros(bias, o, w)?;
    if backend.is_candle() || !fast_ok(x) || !fast_ok(w) || !fast_ok(&b) {
        return x.matmul(&w.t()?)?.broadcast_add(&b);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, linear::Linear)
}

/// The negative log-likelihood of targets `z [N, L]` under diagonal Gaussian mixtures of `k`
/// components (a mixture-density network's loss), one per row: `params [N, K + 2KL]` holds
/// per row the `K` mixture logits, then the `K x L` means, then the `K x L` log standard
/// deviations, which are clamped to `logsigma_range` first (a gradient flows only inside the
/// range). Returns `[N]`: `-log sum_k pi_k prod_d N(z_d; mu_kd, sigma_kd)` by log-sum-exp,
/// finite however far the target. Gradients flow to `params`, and to `z` when it is a
/// variable.
pub fn mixture_nll(
    params: &Tensor,
    z: &Tensor,
    k: usize,
    logsigma_range: (f32, f32),
    backend: Backend,
) -> Result<Tensor> {
    let (n, w) = params.dims2()?;
    let (nz, l) = z.dims2()?;
    if n != nz || k == 0 || w != k * (1 + 2 * l) {
        bail!(
            "mixture_nll: parameters {:?} and targets {:?} do not fit {k} components (expected [N, K + 2KL] and [N, L])",
            params.dims(),
            z.dims()
        )
    }
    let (lo, hi) = logsigma_range;
    if lo.is_nan() || hi.is_nan() || lo > hi {
        bail!("mixture_nll: empty log-sigma range ({lo}, {hi})")
    }
    if backend.is_candle() || !fast_ok(params) || !fast_ok(z) {
        let mu = params.narrow(1, k, k * l)?.reshape((n, k, l))?;
        let ls = params.narrow(1, k + k * l, k * l)?.reshape((n, k, l))?.clamp(lo, hi)?;
        let log_pi = candle_nn::ops::log_softmax(&params.narrow(1, 0, k)?, candle_core::D::Minus1)?;
        let x = (z.unsqueeze(1)?.broadcast_sub(&mu)? / ls.exp()?)?;
        let comp = ((x.sqr()? * -0.5)? - &ls)?;
        let comp = (comp - 0.5 * (2.0 * std::f64::consts::PI).ln())?.sum(2)?;
        return (comp + log_pi)?.log_sum_exp(1)?.neg();
    }
    params
        .contiguous()?
        .apply_op2(&z.contiguous()?, mdn::MixtureNll { k, lo, hi })
}

/// The loss of a world model's recurrent head (World Models' MDN-RNN) as one op, over `N`
/// rows: `y [N, K + 2KL + 2]` holds per row the mixture's parameters as [`mixture_nll`] reads
/// them (`K` logits, `K x L` means, `K x L` raw log standard deviations, clamped to
/// `logsigma_range`), then the predicted reward and the done logit; the targets are the next
/// latents `z [N, L]`, the rewards `r [N]` and the done flags `d [N]`. Returns `[3]`: the
/// means over the rows of the mixture negative log-likelihood divided by `L`, of the squared
/// reward error and of the logistic loss of the done logit (so the training loss is their
/// sum). On the fast kernels this is one op, forward and backward, instead of some thirty
/// tensor ops each way; gradients flow to `y`, and to the targets when they are variables
/// (that case takes the candle ops).
#[allow(clippy::too_many_arguments)]
pub fn mdn_rnn_loss(
    y: &Tensor,
    z: &Tensor,
    r: &Tensor,
    d: &Tensor,
    k: usize,
    logsigma_range: (f32, f32),
    backend: Backend,
) -> Result<Tensor> {
    let (n, w) = y.dims2()?;
    let (nz, l) = z.dims2()?;
    if n != nz || k == 0 || w != k * (1 + 2 * l) + 2 || r.dims() != [n] || d.dims() != [n] {
        bail!(
            "mdn_rnn_loss: head outputs {:?}, latents {:?}, rewards {:?} and dones {:?} do not fit {k} components (expected [N, K + 2KL + 2], [N, L], [N] and [N])",
            y.dims(),
            z.dims(),
            r.dims(),
            d.dims()
        )
    }
    let (lo, hi) = logsigma_range;
    if lo.is_nan() || hi.is_nan() || lo > hi {
        bail!("mdn_rnn_loss: empty log-sigma range ({lo}, {hi})")
    }
    let targets = [z, r, d];
    if backend.is_candle() || !fast_ok(y) || targets.iter().any(|t| !fast_ok(t) || t.track_op()) {
        let w = w - 2;
        let nll = mixture_nll(&y.narrow(1, 0, w)?, z, k, logsigma_range, Backend::Candle)?;
        let nll = (nll.mean_all()? / l as f64)?;
        let se = (y.narrow(1, w, 1)?.squeeze(1)? - r)?.sqr()?.mean_all()?;
        // The logistic loss, stable: max(x, 0) - x d + ln(1 + e^-|x|).
        let x = y.narrow(1, w + 1, 1)?.squeeze(1)?;
        let soft = (x.abs()?.neg()?.exp()? + 1.0)?.log()?;
        let bce = ((x.relu()? - (&x * d)?)? + soft)?.mean_all()?;
        return Tensor::stack(&[nll, se, bce], 0);
    }
    let targets = Tensor::cat(&[z, &r.unsqueeze(1)?, &d.unsqueeze(1)?], 1)?;
    y.contiguous()?.apply_op2(
        &targets,
        mdn::MdnRnnLoss {
            mdn: mdn::MixtureNll { k, lo, hi },
        },
    )
}

/// What [`lstm`] returns.
pub struct LstmOutput {
    /// `[B, T, H]` the hidden state after every step (before any reset by `keep`).
    pub h: Tensor,
    /// `[B, T, H]` the cell state after every step (before any reset by `keep`). A constant:
    /// no gradient flows back through it (it is there to carry the state on).
    pub c: Tensor,
}

/// An LSTM (PyTorch's gate order i, f, g, o; one summed bias) over a whole sequence:
/// `x [B, T, I]`, `w_ih [4H, I]`, `w_hh [4H, H]`, `bias [4H]`, initial state `h0`, `c0`
/// (`[B, H]`), and an optional `keep [B, T]`: after step `t` the state carried on is
/// `keep[b, t] * (h_t, c_t)` (0 resets it, e.g. at the end of an episode). Gradients flow
/// from `h` to `x` and the weights; the initial state, `keep` and the returned `c` are
/// constants on both backends.
#[allow(clippy::too_many_arguments)]
pub fn lstm(
    x: &Tensor,
    w_ih: &Tensor,
    w_hh: &Tensor,
    bias: &Tensor,
    h0: &Tensor,
    c0: &Tensor,
    keep: Option<&Tensor>,
    backend: Backend,
) -> Result<LstmOutput> {
    let (b, t, i) = x.dims3()?;
    let (g4, h) = w_hh.dims2()?;
    if g4 != 4 * h || w_ih.dims() != [4 * h, i] || bias.dims() != [4 * h] {
        bail!(
            "lstm: x {:?}, w_ih {:?}, w_hh {:?}, bias {:?} do not fit",
            x.dims(),
            w_ih.dims(),
            w_hh.dims(),
            bias.dims()
        )
    }
    if h0.dims() != [b, h] || c0.dims() != [b, h] || keep.is_some_and(|k| k.dims() != [b, t]) {
        bail!("lstm: initial state must be [{b}, {h}] and keep [{b}, {t}]")
    }
    let all = [x, w_ih, w_hh, bias, h0, c0];
    if backend.is_candle() || all.iter().any(|t| !fast_ok(t)) || keep.is_some_and(|k| !fast_ok(k)) {
        return lstm_candle(x, w_ih, w_hh, bias, h0, c0, keep);
    }
    // The bias as one more column of W_ih: the op has room for three inputs.
    let wib = Tensor::cat(&[w_ih, &bias.unsqueeze(1)?], 1)?;
    let values = |t: &Tensor| t.flatten_all()?.to_vec1::<f32>();
    let op = lstm::LstmSeq::new(values(h0)?, values(c0)?, keep.map(values).transpose()?);
    let cells = op.cells();
    let hs = x.contiguous()?.apply_op3(&wib, &w_hh.contiguous()?, op)?;
    let c = lstm::cells(&cells).ok_or_else(|| candle_core::Error::Msg("wm-nn lstm: no cell states".into()))?;
    Ok(LstmOutput {
        h: hs,
        c: Tensor::from_vec(c, (b, t, h), x.device())?,
    })
}

fn lstm_candle(
    x: &Tensor,
    w_ih: &Tensor,
    w_hh: &Tensor,
    bias: &Tensor,
    h0: &Tensor,
    c0: &Tensor,
    keep: Option<&Tensor>,
) -> Result<LstmOutput> {
    let t = x.dim(1)?;
    let (mut h, mut c) = (h0.detach(), c0.detach());
    let (w_ih_t, w_hh_t) = (w_ih.t()?, w_hh.t()?);
    let (mut hs, mut cs) = (Vec::with_capacity(t), Vec::with_capacity(t));
    for s in 0..t {
        let xs = x.narrow(1, s, 1)?.squeeze(1)?;
        let gates = (xs.matmul(&w_ih_t)? + h.matmul(&w_hh_t)?)?.broadcast_add(bias)?;
        let g = gates.chunk(4, 1)?;
        let sig = candle_nn::ops::sigmoid;
        let (i, f, gg, o) = (sig(&g[0])?, sig(&g[1])?, g[2].tanh()?, sig(&g[3])?);
        let c2 = ((f * &c)? + (i * gg)?)?;
        let h2 = (o * c2.tanh()?)?;
        hs.push(h2.clone());
        cs.push(c2.detach());
        (h, c) = match keep {
            Some(k) => {
                let ks = k.narrow(1, s, 1)?.detach();
                (h2.broadcast_mul(&ks)?, c2.broadcast_mul(&ks)?)
            }
            None => (h2, c2),
        };
    }
    Ok(LstmOutput {
        h: Tensor::stack(&hs, 1)?,
        c: Tensor::stack(&cs, 1)?,
    })
}

/// One AdamW step with global gradient-norm clipping over `params` (variables' tensors,
/// updated in place) from `grads`: computes the global norm, refuses a non-finite one
/// (nothing is changed), scales the gradients by `clip / norm` when the norm exceeds `clip`,
/// and applies [`adamw_update`] as update number `step` (1-based). Returns the norm before
/// clipping.
#[allow(clippy::too_many_arguments)]
pub fn adamw_step(
    params: &[&Tensor],
    grads: &[Option<&Tensor>],
    m: &mut [Tensor],
    v: &mut [Tensor],
    step: u64,
    clip: Option<f64>,
    cfg: &AdamWConfig,
    backend: Backend,
) -> Result<f64> {
    let norm = grad_norm(grads, backend)?;
    if !norm.is_finite() {
        bail!("gradient norm is {norm}; the update was skipped")
    }
    let scale = match clip {
        Some(c) if norm > c => c / norm,
        _ => 1.0,
    };
    adamw_update(params, grads, m, v, step, scale, cfg, backend)?;
    Ok(norm)
}
