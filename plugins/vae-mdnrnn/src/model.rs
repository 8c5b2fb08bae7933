//! The networks: a convolutional VAE (World Models' encoder, a mirrored decoder) and an
//! LSTM with a Gaussian-mixture head, written with candle tensor ops; the convolutions, the
//! LSTM and the optimiser run on `wm-nn`'s kernels or on plain candle ops, as the
//! [`Backend`] given at construction says (the same parameters and checkpoints either way).

use crate::params::{Params, ce};
use candle_core::{D, Tensor};
use rand_chacha::ChaCha8Rng;
use wm_core::{Error, Result};
pub use wm_nn::{Act, Backend};

/// A 2-D convolution (or transposed convolution) with bias.
pub struct Conv {
    w: Tensor,
    b: Tensor,
    stride: usize,
    output_padding: usize,
    transposed: bool,
    backend: Backend,
}

impl Conv {
    /// `Conv2d(c_in, c_out, k, stride)`, PyTorch's default initialisation.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        name: &str,
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        backend: Backend,
    ) -> Result<Self> {
        let bound = 1.0 / ((c_in * k * k) as f64).sqrt();
        let w = p.uniform(rng, &format!("{name}.weight"), &[c_out, c_in, k, k], bound)?;
        let b = p.uniform(rng, &format!("{name}.bias"), &[c_out], bound)?;
        Ok(Conv {
            w,
            b,
            stride,
            output_padding: 0,
            transposed: false,
            backend,
        })
    }

    /// `ConvTranspose2d(c_in, c_out, k, stride, output_padding)`, channels given as `(c_in, c_out)`.
    #[allow(clippy::too_many_arguments)]
    pub fn transposed(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        name: &str,
        (c_in, c_out): (usize, usize),
        k: usize,
        stride: usize,
        output_padding: usize,
        backend: Backend,
    ) -> Result<Self> {
        let bound = 1.0 / ((c_out * k * k) as f64).sqrt();
        let w = p.uniform(rng, &format!("{name}.weight"), &[c_in, c_out, k, k], bound)?;
        let b = p.uniform(rng, &format!("{name}.bias"), &[c_out], bound)?;
        Ok(Conv {
            w,
            b,
            stride,
            output_padding,
            transposed: true,
            backend,
        })
    }

    /// Applies the layer and then `act` (fused into the op) to `[B, C, H, W]`.
    pub fn forward(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        let (w, b) = (&self.w, Some(&self.b));
        if self.transposed {
            wm_nn::conv_transpose2d(x, w, b, self.stride, 0, self.output_padding, act, self.backend)
        } else {
            wm_nn::conv2d(x, w, b, self.stride, 0, act, self.backend)
        }
        .map_err(ce)
    }
}

/// A fully connected layer.
pub struct Dense {
    w: Tensor,
    b: Tensor,
    backend: Backend,
}

impl Dense {
    /// `Linear(n_in, n_out)`, PyTorch's default initialisation.
    pub fn new(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        name: &str,
        n_in: usize,
        n_out: usize,
        backend: Backend,
    ) -> Result<Self> {
        let bound = 1.0 / (n_in as f64).sqrt();
        let w = p.uniform(rng, &format!("{name}.weight"), &[n_out, n_in], bound)?;
        let b = p.uniform(rng, &format!("{name}.bias"), &[n_out], bound)?;
        Ok(Dense { w, b, backend })
    }

    /// `[B, n_in] -> [B, n_out]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        wm_nn::linear(x, &self.w, Some(&self.b), self.backend).map_err(ce)
    }
}

/// Spatial sizes through the encoder (kernel 4, stride 2, no padding), from `size` down.
pub fn encoder_sizes(size: usize) -> Result<Vec<usize>> {
    let mut sizes = vec![size];
    for _ in 0..4 {
        let s = *sizes.last().expect("non-empty");
        if s < 4 {
            return Err(Error::Shape(format!(
                "frames of {size} pixels are too small for four stride-2 convolutions"
            )));
        }
        sizes.push((s - 4) / 2 + 1);
    }
    Ok(sizes)
}

/// The convolutional VAE: encoder 32-64-128-256 channels (kernel 4, stride 2, ReLU), a mean
/// and a log-sigma head of the latent size, and a decoder that mirrors the encoder with
/// transposed convolutions (kernel 4, stride 2, output padding chosen to land on each
/// encoder size exactly) ending in a sigmoid.
pub struct Vae {
    enc: Vec<Conv>,
    mu: Dense,
    logsigma: Dense,
    dec_in: Dense,
    dec: Vec<Conv>,
    channels: usize,
    size: usize,
    last: usize,
    backend: Backend,
    /// Latent size.
    pub latent: usize,
}

const WIDTHS: [usize; 4] = [32, 64, 128, 256];

impl Vae {
    /// A VAE for `channels x size x size` frames with `latent` dimensions.
    pub fn new(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        channels: usize,
        size: usize,
        latent: usize,
        backend: Backend,
    ) -> Result<Self> {
        let sizes = encoder_sizes(size)?;
        let mut enc = Vec::new();
        let mut c = channels;
        for (i, &w) in WIDTHS.iter().enumerate() {
            enc.push(Conv::new(p, rng, &format!("vae.enc{i}"), c, w, 4, 2, backend)?);
            c = w;
        }
        let last = sizes[4];
        let flat = 256 * last * last;
        let mu = Dense::new(p, rng, "vae.mu", flat, latent, backend)?;
        let logsigma = Dense::new(p, rng, "vae.logsigma", flat, latent, backend)?;
        let dec_in = Dense::new(p, rng, "vae.dec_in", latent, flat, backend)?;
        let mut dec = Vec::new();
        let outs = [128, 64, 32, channels];
        let mut c_in = 256;
        for (i, &c_out) in outs.iter().enumerate() {
            let (from, to) = (sizes[4 - i], sizes[3 - i]);
            let natural = (from - 1) * 2 + 4;
            let op = to.checked_sub(natural).filter(|op| *op < 2).ok_or_else(|| {
                Error::Shape(format!(
                    "cannot mirror the encoder for {size}-pixel frames ({from} -> {to})"
                ))
            })?;
            dec.push(Conv::transposed(
                p,
                rng,
                &format!("vae.dec{i}"),
                (c_in, c_out),
                4,
                2,
                op,
                backend,
            )?);
            c_in = c_out;
        }
        Ok(Vae {
            enc,
            mu,
            logsigma,
            dec_in,
            dec,
            channels,
            size,
            last,
            backend,
            latent,
        })
    }

    /// `[B, C, H, W]` in [0, 1] to the posterior `(mu, logsigma)`, each `[B, L]`.
    pub fn encode(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let mut h = x.clone();
        for c in &self.enc {
            h = c.forward(&h, Act::Relu)?;
        }
        let h = h.flatten_from(1).map_err(ce)?;
        Ok((self.mu.forward(&h)?, self.logsigma.forward(&h)?))
    }

    /// `[B, L]` to frames `[B, C, H, W]` in [0, 1].
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        let b = z.dim(0).map_err(ce)?;
        let mut h = self
            .dec_in
            .forward(z)?
            .relu()
            .map_err(ce)?
            .reshape((b, 256, self.last, self.last))
            .map_err(ce)?;
        let n = self.dec.len();
        for (i, c) in self.dec.iter().enumerate() {
            h = c.forward(&h, if i + 1 < n { Act::Relu } else { Act::Sigmoid })?;
        }
        debug_assert_eq!(h.dims(), [b, self.channels, self.size, self.size]);
        Ok(h)
    }

    /// The VAE loss of a batch with reparameterisation noise `eps` (`[B, L]`): the summed
    /// squared reconstruction error per frame plus the KL divergence, floored per frame at
    /// `kl_tolerance * L` (World Models' KL tolerance), both averaged over the batch.
    /// Returns `(loss, reconstruction, kl)`.
    pub fn loss(&self, x: &Tensor, eps: &Tensor, kl_tolerance: f64) -> Result<(Tensor, Tensor, Tensor)> {
        let (mu, logsigma) = self.encode(x)?;
        let z = (&mu + (logsigma.exp().map_err(ce)? * eps).map_err(ce)?).map_err(ce)?;
        let y = self.decode(&z)?;
        let b = x.dim(0).map_err(ce)?;
        let recon = (wm_nn::squared_error_sum(&y, x, self.backend).map_err(ce)? / b as f64).map_err(ce)?;
        // KL(q || N(0, I)) = -0.5 * sum(1 + 2 logsigma - mu^2 - sigma^2)
        let two_ls = (&logsigma * 2.0).map_err(ce)?;
        let kl = ((two_ls.exp().map_err(ce)? + mu.sqr().map_err(ce)?).map_err(ce)? - two_ls).map_err(ce)?;
        let kl = ((kl - 1.0).map_err(ce)?.sum(1).map_err(ce)? * 0.5).map_err(ce)?;
        let floor = kl_tolerance * self.latent as f64;
        let kl = kl.maximum(floor).map_err(ce)?.mean_all().map_err(ce)?;
        let loss = (&recon + &kl).map_err(ce)?;
        Ok((loss, recon, kl))
    }
}

/// An LSTM cell (PyTorch's gate order i, f, g, o) over a sequence.
pub struct Lstm {
    w_ih: Tensor,
    w_hh: Tensor,
    b: Tensor,
    /// Hidden size.
    pub hidden: usize,
    backend: Backend,
}

impl Lstm {
    /// `LSTM(n_in, hidden)` with PyTorch's initialisation (one summed bias).
    pub fn new(p: &mut Params, rng: &mut ChaCha8Rng, n_in: usize, hidden: usize, backend: Backend) -> Result<Self> {
        let bound = 1.0 / (hidden as f64).sqrt();
        let w_ih = p.uniform(rng, "rnn.lstm.w_ih", &[4 * hidden, n_in], bound)?;
        let w_hh = p.uniform(rng, "rnn.lstm.w_hh", &[4 * hidden, hidden], bound)?;
        let b = p.uniform(rng, "rnn.lstm.bias", &[4 * hidden], bound)?;
        Ok(Lstm {
            w_ih,
            w_hh,
            b,
            hidden,
            backend,
        })
    }

    /// One step: `x [B, n_in]`, `(h, c) [B, H]` to the next `(h, c)`.
    pub fn step(&self, x: &Tensor, h: &Tensor, c: &Tensor) -> Result<(Tensor, Tensor)> {
        let x = x.unsqueeze(1).map_err(ce)?;
        let out = wm_nn::lstm(&x, &self.w_ih, &self.w_hh, &self.b, h, c, None, self.backend).map_err(ce)?;
        Ok((out.h.squeeze(1).map_err(ce)?, out.c.squeeze(1).map_err(ce)?))
    }

    /// A whole sequence from a zero state: `x [B, T, n_in]` to the hidden states `[B, T, H]`
    /// after every step, where after step `t` the state carried on is multiplied by
    /// `keep [B, T]` (0 at the end of an episode resets it).
    pub fn sequence(&self, x: &Tensor, keep: &Tensor) -> Result<Tensor> {
        let b = x.dim(0).map_err(ce)?;
        let z = Tensor::zeros((b, self.hidden), candle_core::DType::F32, x.device()).map_err(ce)?;
        let out = wm_nn::lstm(x, &self.w_ih, &self.w_hh, &self.b, &z, &z, Some(keep), self.backend).map_err(ce)?;
        Ok(out.h)
    }
}

/// The mixture-density head over `[B, H]` hidden states.
pub struct MdnHead {
    out: Dense,
    /// Components.
    pub k: usize,
    /// Latent size.
    pub l: usize,
    backend: Backend,
}

/// The head's outputs for a batch.
pub struct MdnOut {
    /// `[B, K + 2KL]` the mixture's raw parameters (logits, means, log standard deviations
    /// before the clamp), what [`mixture_nll`] reads.
    pub params: Tensor,
    /// `[B, K]` log mixture weights (log-softmax).
    pub log_pi: Tensor,
    /// `[B, K, L]` means.
    pub mu: Tensor,
    /// `[B, K, L]` log standard deviations (clamped to [-7, 3] for stability).
    pub logsigma: Tensor,
    /// `[B]` reward.
    pub reward: Tensor,
    /// `[B]` done logit.
    pub done_logit: Tensor,
}

impl MdnHead {
    /// A head for `k` components over `l` dimensions.
    pub fn new(
        p: &mut Params,
        rng: &mut ChaCha8Rng,
        hidden: usize,
        k: usize,
        l: usize,
        backend: Backend,
    ) -> Result<Self> {
        Ok(MdnHead {
            out: Dense::new(p, rng, "rnn.head", hidden, k + 2 * k * l + 2, backend)?,
            k,
            l,
            backend,
        })
    }

    /// The training losses of hidden states `h [N, H]` against the next latents `z [N, L]`,
    /// rewards `r [N]` and done flags `d [N]`: `[3]`, the means of the mixture negative
    /// log-likelihood per dimension, of the squared reward error and of the done logit's
    /// logistic loss (see [`wm_nn::mdn_rnn_loss`]; one op on the fast kernels).
    pub fn loss(&self, h: &Tensor, z: &Tensor, r: &Tensor, d: &Tensor) -> Result<Tensor> {
        let y = self.out.forward(h)?;
        wm_nn::mdn_rnn_loss(&y, z, r, d, self.k, LOGSIGMA_RANGE, self.backend).map_err(ce)
    }

    /// Applies the head.
    pub fn forward(&self, h: &Tensor) -> Result<MdnOut> {
        let (k, l) = (self.k, self.l);
        let y = self.out.forward(h)?;
        let b = y.dim(0).map_err(ce)?;
        let log_pi = candle_nn::ops::log_softmax(&y.narrow(1, 0, k).map_err(ce)?, D::Minus1).map_err(ce)?;
        let mu = y.narrow(1, k, k * l).map_err(ce)?.reshape((b, k, l)).map_err(ce)?;
        let logsigma = y
            .narrow(1, k + k * l, k * l)
            .map_err(ce)?
            .reshape((b, k, l))
            .map_err(ce)?
            .clamp(LOGSIGMA_RANGE.0, LOGSIGMA_RANGE.1)
            .map_err(ce)?;
        let reward = y.narrow(1, k + 2 * k * l, 1).map_err(ce)?.squeeze(1).map_err(ce)?;
        let done_logit = y.narrow(1, k + 2 * k * l + 1, 1).map_err(ce)?.squeeze(1).map_err(ce)?;
        Ok(MdnOut {
            params: y.narrow(1, 0, k + 2 * k * l).map_err(ce)?,
            log_pi,
            mu,
            logsigma,
            reward,
            done_logit,
        })
    }
}

/// `[B]` exact mixture negative log-likelihood of targets `z [B, L]`, by log-sum-exp over the
/// components: `-log sum_k pi_k prod_d N(z_d; mu_kd, sigma_kd)` (one fused op on the fast
/// kernels).
pub fn mixture_nll(out: &MdnOut, z: &Tensor, backend: Backend) -> Result<Tensor> {
    let k = out.log_pi.dim(1).map_err(ce)?;
    wm_nn::mixture_nll(&out.params, z, k, LOGSIGMA_RANGE, backend).map_err(ce)
}

/// The range the head's log standard deviations are clamped to, for stability.
pub const LOGSIGMA_RANGE: (f32, f32) = (-7.0, 3.0);
