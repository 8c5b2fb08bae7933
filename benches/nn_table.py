"""Prints benches/nn.sh's tables from the JSON lines of the Rust and PyTorch runs.

python3 benches/nn_table.py --threads 2 --ours ours-r1.jsonl [ours-r2.jsonl ...]
    --torch torch-r1.jsonl [torch-r2.jsonl ...] [--candle candle.jsonl]

With several rounds (ours and PyTorch run back to back in each, the rounds one after the
other), a time is the median over the rounds of each round's median, and a ratio is the
median over the rounds of the ratio within each round, with its range: pairing the runs of
a round cancels the slow drift of a shared machine's speed. Standard library only.
"""

import argparse
import json
import os


def load(path):
    out = {}
    if path and os.path.exists(path):
        with open(path) as f:
            for line in f:
                line = line.strip()
                if line.startswith("{"):
                    j = json.loads(line)
                    out[j["row"]] = j
    return out


def median(v):
    v = sorted(v)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def merge(runs):
    """One dict of rows from several rounds: each row's `ms` is the median of the rounds'."""
    out = {}
    for key in {k for r in runs for k in r}:
        have = [r[key] for r in runs if key in r]
        j = dict(have[0])
        j["ms"] = median([h["ms"] for h in have])
        out[key] = j
    return out


def paired_ratio(ours_runs, torch_runs, key):
    """Median (and range) over the rounds of ours / PyTorch within each round, as text."""
    rs = [o[key]["ms"] / t[key]["ms"] for o, t in zip(ours_runs, torch_runs) if key in o and key in t and t[key]["ms"]]
    if not rs:
        return "-"
    if len(rs) == 1:
        return f"{rs[0]:.2f}"
    return f"{median(rs):.2f} ({min(rs):.2f}-{max(rs):.2f})"


def cpu():
    """(model, MHz, flags) from /proc/cpuinfo."""
    model, mhz, flags = "?", 0.0, set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                k, _, v = line.partition(":")
                k, v = k.strip(), v.strip()
                if k == "model name":
                    model = v
                elif k == "cpu MHz":
                    mhz = float(v)
                elif k == "flags":
                    flags = set(v.split())
    except OSError:
        pass
    return model, mhz, flags


def fmt_ms(ms):
    if ms is None:
        return "-"
    if ms >= 10_000:
        return f"{ms / 1e3:.1f} s"
    if ms >= 1_000:
        return f"{ms / 1e3:.2f} s"
    if ms >= 100:
        return f"{ms:.0f} ms"
    if ms >= 10:
        return f"{ms:.1f} ms"
    return f"{ms:.2f} ms"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, required=True)
    ap.add_argument("--ours", required=True, nargs="+", help="one JSON-lines file per round")
    ap.add_argument("--torch", required=True, nargs="+", help="one per round, in the same order")
    ap.add_argument("--candle")
    o = ap.parse_args()
    if len(o.ours) != len(o.torch):
        ap.error(f"{len(o.ours)} rounds of ours but {len(o.torch)} of PyTorch")
    ours_runs, torch_runs = [load(p) for p in o.ours], [load(p) for p in o.torch]
    ours, torch, candle = merge(ours_runs), merge(torch_runs), load(o.candle)
    ratio_of = lambda key: paired_ratio(ours_runs, torch_runs, key)  # noqa: E731
    rounds = len(o.ours)
    get = lambda d, r: d.get(r, {}).get("ms")  # noqa: E731

    model, mhz, flags = cpu()
    lanes = 16 if "avx512f" in flags else 8 if "avx2" in flags else 4
    fma = 2 if "fma" in flags else 1
    # Peak single-precision rate: lanes x 2 (FMA) x 2 FMA units per core x clock x threads.
    # Two 512-bit FMA units per core is the server-part (Xeon) figure; a one-unit part has half.
    peak_core = lanes * fma * 2 * mhz / 1e3
    peak = peak_core * o.threads
    print(f"\n### {o.threads} thread(s); CPU: {model}, {mhz:.0f} MHz (nominal), "
          f"{'AVX-512' if lanes == 16 else 'AVX2' if lanes == 8 else 'SSE'}; "
          f"peak {peak:.0f} GFLOP/s f32 on {o.threads} core(s) ({peak_core:.0f} per core, 2 FMA units assumed)")
    if rounds > 1:
        print(f"\n{rounds} rounds, ours then PyTorch in each: times are medians over the rounds; "
              "ratios are the median (range) of the rounds' ratios")
    print()

    rows = [
        ("vae_train_b32", "VAE forward+backward+Adam, batch 32"),
        ("vae_train_b128", "VAE forward+backward+Adam, batch 128"),
        ("vae_fwd_b32", "VAE forward only, batch 32"),
        ("adam_vae", "AdamW step alone (global-norm clip), VAE params"),
        ("lstm_fwdbwd", "LSTM(35->256), seq 32, batch 16, fwd+bwd"),
    ]
    has_candle = bool(candle)
    head = "| step | ours (fast) |" + (" ours (candle kernels) |" if has_candle else "") + " PyTorch | ours / PyTorch |"
    print(head)
    print("|" + " --- |" * (head.count("|") - 1))
    for key, name in rows:
        a, t = get(ours, key), get(torch, key)
        if key == "adam_vae" and key in ours:
            name += f" ({ours[key].get('items', 0) / 1e6:.2f}M)"
        ratio = ratio_of(key)
        c = f" {fmt_ms(get(candle, key))} |" if has_candle else ""
        print(f"| {name} | {fmt_ms(a)} |{c} {fmt_ms(t)} | {ratio} |")

    print("\nWhole pipeline (issue 4), 10,000 frames unless noted:\n")
    print("| figure | ours (fast) | PyTorch | ours / PyTorch (time) |")
    print("| --- | --- | --- | --- |")
    for key, name in [("vae_epoch", "VAE epoch (Adam steps of 32)"), ("lstm_epoch", "LSTM epoch on the latents")]:
        a, t = get(ours, key), get(torch, key)
        n = ours.get(key, {}).get("items")
        unit = f" ({n} frames)" if key == "vae_epoch" else f" ({n} sequences of 32 steps, batches of 16)"
        ratio = ratio_of(key)
        print(f"| {name}{unit if n else ''} | {fmt_ms(a)} | {fmt_ms(t)} | {ratio} |")
    for key, name in [
        ("encode_all", "encoding all frames (batches of 528)"),
        ("encode_b8", "encoding during rollouts, batch 8"),
        ("encode_b16", "encoding during rollouts, batch 16"),
    ]:
        fps = []
        for d in (ours, torch):
            j = d.get(key)
            fps.append(j["items"] / j["ms"] * 1e3 if j and j.get("items") else None)
        # PyTorch's rate over ours is our time over PyTorch's: the same ratio as above.
        ratio = ratio_of(key) if all(fps) else "-"
        show = lambda v: f"{v:,.0f} frames/s" if v else "-"  # noqa: E731
        print(f"| {name} | {show(fps[0])} | {show(fps[1])} | {ratio} |")

    print("\nConv layers, batch 32 (forward; forward+backward counted as 3x the forward's FLOPs):\n")
    print("| layer | GFLOP fwd | ours fwd | PyTorch fwd | ours fwd GFLOP/s | PyTorch fwd GFLOP/s "
          "| ours fwd+bwd | PyTorch fwd+bwd | ours fwd+bwd GFLOP/s |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    tot = {"f": 0.0, "of": 0.0, "tf": 0.0, "ob": 0.0, "tb": 0.0}
    for name in ["enc0", "enc1", "enc2", "enc3", "dec0", "dec1", "dec2", "dec3"]:
        f = ours.get(f"conv_{name}_fwd", {})
        flops = f.get("flops")
        if not flops:
            continue
        of, tf = get(ours, f"conv_{name}_fwd"), get(torch, f"conv_{name}_fwd")
        ob, tb = get(ours, f"conv_{name}_fwdbwd"), get(torch, f"conv_{name}_fwdbwd")
        g = lambda ms, k=1: f"{k * flops / ms / 1e6:.0f}" if ms else "-"  # noqa: E731
        print(f"| {name} | {flops / 1e9:.3f} | {fmt_ms(of)} | {fmt_ms(tf)} | {g(of)} | {g(tf)} "
              f"| {fmt_ms(ob)} | {fmt_ms(tb)} | {g(ob, 3)} |")
        tot["f"] += flops
        for k, v in (("of", of), ("tf", tf), ("ob", ob), ("tb", tb)):
            tot[k] += v or 0
    if tot["f"]:
        g = lambda ms, k=1: f"{k * tot['f'] / ms / 1e6:.0f}" if ms else "-"  # noqa: E731
        print(f"| all 8 | {tot['f'] / 1e9:.3f} | {fmt_ms(tot['of'])} | {fmt_ms(tot['tf'])} | {g(tot['of'])} "
              f"| {g(tot['tf'])} | {fmt_ms(tot['ob'])} | {fmt_ms(tot['tb'])} | {g(tot['ob'], 3)} |")
    gm, gt = ours.get("gemm_1024"), get(torch, "gemm_1024")
    if gm:
        torch_rate = f", PyTorch (MKL) {gm['flops'] / gt / 1e6:.0f} GFLOP/s" if gt else ""
        print(f"\nGEMM 1024^3: ours (the gemm crate through candle) {gm['flops'] / gm['ms'] / 1e6:.0f} GFLOP/s"
              f"{torch_rate}; peak {peak:.0f} GFLOP/s")


if __name__ == "__main__":
    main()
