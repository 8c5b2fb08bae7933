"""PyTorch (CPU) side of benches/nn.sh: the same rows as the Rust `nn_bench` example, on the
same architecture (vae-mdnrnn's VAE at 64x64x3: conv 32-64-128-256 k4 s2, z 32, a decoder
mirroring the encoder with k4 s2 transposed convs; LSTM 256 over [z, a] with a 5-component
mixture head) and the same loops. One JSON object per line on stdout, as the Rust side prints.

Run in the benchmark venv: target/torch-venv/bin/python benches/nn_torch.py --threads 2
"""

import argparse
import json
import math
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

LAYERS = [  # name, transposed, c_in, c_out, input size, output padding
    ("enc0", False, 3, 32, 64, 0),
    ("enc1", False, 32, 64, 31, 0),
    ("enc2", False, 64, 128, 14, 0),
    ("enc3", False, 128, 256, 6, 0),
    ("dec0", True, 256, 128, 2, 0),
    ("dec1", True, 128, 64, 6, 0),
    ("dec2", True, 64, 32, 14, 1),
    ("dec3", True, 32, 3, 31, 0),
]


class Vae(nn.Module):
    def __init__(self, channels=3, latent=32):
        super().__init__()
        self.latent = latent
        self.enc = nn.ModuleList(
            [nn.Conv2d(c, w, 4, 2) for c, w in [(channels, 32), (32, 64), (64, 128), (128, 256)]]
        )
        self.mu = nn.Linear(1024, latent)
        self.logsigma = nn.Linear(1024, latent)
        self.dec_in = nn.Linear(latent, 1024)
        self.dec = nn.ModuleList(
            [
                nn.ConvTranspose2d(256, 128, 4, 2),
                nn.ConvTranspose2d(128, 64, 4, 2),
                nn.ConvTranspose2d(64, 32, 4, 2, output_padding=1),
                nn.ConvTranspose2d(32, channels, 4, 2),
            ]
        )

    def encode(self, x):
        for c in self.enc:
            x = F.relu(c(x))
        x = x.flatten(1)
        return self.mu(x), self.logsigma(x)

    def decode(self, z):
        h = F.relu(self.dec_in(z)).view(-1, 256, 2, 2)
        for i, c in enumerate(self.dec):
            h = c(h)
            h = F.relu(h) if i + 1 < len(self.dec) else torch.sigmoid(h)
        return h

    def loss(self, x, eps, kl_tolerance=0.5):
        mu, ls = self.encode(x)
        y = self.decode(mu + ls.exp() * eps)
        recon = (y - x).pow(2).flatten(1).sum(1).mean()
        kl = 0.5 * ((2 * ls).exp() + mu.pow(2) - 2 * ls - 1).sum(1)
        kl = kl.clamp(min=kl_tolerance * self.latent).mean()
        return recon + kl, recon, kl


class MdnRnn(nn.Module):
    def __init__(self, latent=32, actions=3, hidden=256, k=5):
        super().__init__()
        self.k, self.l = k, latent
        self.lstm = nn.LSTM(latent + actions, hidden, batch_first=True)
        self.head = nn.Linear(hidden, k + 2 * k * latent + 2)

    def loss(self, z, a, r, d):
        b, t1, l = z.shape
        t, k = t1 - 1, self.k
        h, _ = self.lstm(torch.cat([z[:, :t], a], 2))
        y = self.head(h.reshape(b * t, -1))
        log_pi = F.log_softmax(y[:, :k], 1)
        mu = y[:, k : k + k * l].view(-1, k, l)
        ls = y[:, k + k * l : k + 2 * k * l].view(-1, k, l).clamp(-7, 3)
        target = z[:, 1:].reshape(b * t, 1, l)
        comp = (-0.5 * ((target - mu) / ls.exp()).pow(2) - ls - 0.5 * math.log(2 * math.pi)).sum(2)
        nll = -torch.logsumexp(comp + log_pi, 1).mean() / l
        mse = (y[:, -2] - r.reshape(-1)).pow(2).mean()
        bce = F.binary_cross_entropy_with_logits(y[:, -1], d.reshape(-1))
        return nll + mse + bce, nll


def adam(params, lr):
    try:
        return torch.optim.Adam(params, lr=lr, fused=True)
    except (RuntimeError, TypeError, ValueError):
        return torch.optim.Adam(params, lr=lr, foreach=True)


def step(opt, params, loss):
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = nn.utils.clip_grad_norm_(params, 1.0)
    opt.step()
    return norm


def timed(warmup, repeats, f):
    for _ in range(warmup):
        f()
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        out.append((time.perf_counter() - t) * 1e3)
    return out


def report(row, samples, items=None):
    j = {"row": row, "ms": float(np.median(samples)), "samples_ms": samples}
    if items is not None:
        j["items"] = items
    print(json.dumps(j), flush=True)


def frames_u8(n):
    """Image-like frames u8 [n, 64, 64, 3] (content does not change the speed)."""
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, size=(n, 64, 64, 3), dtype=np.uint8)


def to_frames(u8):
    return torch.from_numpy(u8).permute(0, 3, 1, 2).float().div(255.0).contiguous()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--frames", type=int, default=10_000)
    ap.add_argument("--rows", default=None)
    o = ap.parse_args()
    torch.set_num_threads(o.threads)
    torch.manual_seed(0)
    rows = o.rows.split(",") if o.rows else None
    want = lambda r: rows is None or any(r.startswith(x) for x in rows)  # noqa: E731
    print(
        f"nn_torch: torch {torch.__version__}, {torch.get_num_threads()} threads, "
        f"{torch.backends.cpu.get_cpu_capability()}, {o.repeats} repeats",
        file=sys.stderr,
    )
    reps = o.repeats
    u8 = frames_u8(max(o.frames, 128))

    if want("gemm"):
        a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
        report("gemm_1024", timed(2, reps, lambda: torch.mm(a, b)))

    for name, transposed, cin, cout, size, op in LAYERS:
        row = f"conv_{name}"
        if not want(row):
            continue
        x = torch.randn(32, cin, size, size, requires_grad=True)
        wshape = (cin, cout, 4, 4) if transposed else (cout, cin, 4, 4)
        w = (torch.randn(*wshape) * 0.1).requires_grad_()
        bias = torch.randn(cout, requires_grad=True)

        def run(x):
            if transposed:
                return F.conv_transpose2d(x, w, bias, stride=2, output_padding=op)
            return F.conv2d(x, w, bias, stride=2)

        r = torch.randn_like(run(x))
        x0 = x.detach()

        def fwd():
            with torch.no_grad():
                run(x0)

        def fwdbwd():
            w.grad = bias.grad = x.grad = None
            (run(x) * r).sum().backward()

        report(f"{row}_fwd", timed(2, reps, fwd))
        report(f"{row}_fwdbwd", timed(2, reps, fwdbwd))

    for batch in (32, 128):
        row = f"vae_train_b{batch}"
        if want(row):
            vae = Vae()
            params = list(vae.parameters())
            opt = adam(params, 1e-4)
            x = to_frames(u8[:batch])

            def train():
                for idx in torch.randperm(batch).split(batch):
                    loss, recon, kl = vae.loss(x[idx], torch.randn(len(idx), 32))
                    step(opt, params, loss)
                    recon.item(), kl.item()

            report(row, timed(2, reps, train))

    if want("vae_fwd_b32"):
        vae = Vae()
        x = to_frames(u8[:32])

        def fwd():
            with torch.no_grad():
                _, recon, kl = vae.loss(x, torch.randn(32, 32))
                recon.item(), kl.item()

        report("vae_fwd_b32", timed(2, reps, fwd))

    if want("adam_vae"):
        vae = Vae()
        params = list(vae.parameters())
        opt = adam(params, 1e-4)
        vae.loss(to_frames(u8[:32]), torch.randn(32, 32))[0].backward()

        def adam_step():
            nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()

        report("adam_vae", timed(3, max(reps, 10), adam_step), sum(p.numel() for p in params))

    if want("lstm_fwdbwd"):
        lstm = nn.LSTM(35, 256, batch_first=True)
        x = torch.randn(16, 32, 35)

        def run():
            lstm.zero_grad(set_to_none=True)
            lstm(x)[0].sum().backward()

        report("lstm_fwdbwd", timed(3, max(reps, 10), run))

    vae = Vae()
    for batch in (8, 16):
        row = f"encode_b{batch}"
        if want(row):
            obs = u8[:batch].copy()

            def enc():
                with torch.no_grad():
                    vae.encode(to_frames(obs))[0].numpy().copy()

            report(row, timed(3, max(reps, 20), enc), batch)

    n = o.frames
    if want("vae_epoch") or want("encode_all") or want("lstm_epoch"):
        params = list(vae.parameters())
        opt = adam(params, 1e-4)
        frames = to_frames(u8[:n])

        def epoch():
            for idx in torch.randperm(n).split(32):
                loss, recon, kl = vae.loss(frames[idx], torch.randn(len(idx), 32))
                step(opt, params, loss)
                recon.item(), kl.item()

        if want("vae_epoch"):
            report("vae_epoch", timed(0, 3, epoch), n)
        latents = []

        def encode_all():
            latents.clear()
            with torch.no_grad():
                for s in range(0, n, 528):
                    latents.append(vae.encode(to_frames(u8[s : s + 528]))[0].numpy().copy())

        samples = timed(0, 3, encode_all)
        if want("encode_all"):
            report("encode_all", samples, n)
        if want("lstm_epoch"):
            seqs = n // 33
            z = torch.from_numpy(np.concatenate(latents)[: seqs * 33]).view(seqs, 33, 32)
            a = torch.randn(seqs, 32, 3) * 0.5
            rw = torch.randn(seqs, 32) * 0.1
            d = torch.zeros(seqs, 32)
            rnn = MdnRnn()
            rparams = list(rnn.parameters())
            ropt = adam(rparams, 1e-3)

            def lstm_epoch():
                for s in range(0, seqs, 16):
                    loss, nll = rnn.loss(z[s : s + 16], a[s : s + 16], rw[s : s + 16], d[s : s + 16])
                    step(ropt, rparams, loss)
                    nll.item()

            report("lstm_epoch", timed(0, 3, lstm_epoch), seqs)


if __name__ == "__main__":
    main()
