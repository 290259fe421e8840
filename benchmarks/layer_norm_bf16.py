"""LayerNorm under bf16 autocast: accuracy of the gradients and time, torch's bf16 kernel against
the package's float32-inside LayerNorm (``world_model.norm_precision``) and its compiled channel
norm (``world_model.compile_channel_norm``). Issue 15.

Accuracy: the same bf16 input and bf16 upstream gradient, the max relative error (max |err| /
max |ref|) of the input, weight and bias gradients against float64. Time: forward + backward of
the channel LayerNorms at the shapes of the ``cpu`` and ``paper`` presets' image encoders
(channels-last bf16 maps, B*T images), median of ``--iters`` after 3 warm-up calls.

    python benchmarks/layer_norm_bf16.py --out benchmarks/results/layer_norm_bf16.json
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (rows, channels): MLP / RSSM norms (B*T rows) and channel norms (images x pixels)
ACCURACY_SHAPES = [(256, 128), (256, 384), (4096, 16), (65_536, 16), (262_144, 16)]
# (images, channels, size): the channel LayerNorms of the cpu (depth 16, 64x64, B16 x T16) and
# paper (depth 32, 84x84, B16 x T32) image encoders
TIME_SHAPES = {"cpu": [(256, 16, 32), (256, 32, 16), (256, 64, 8), (256, 128, 4)],
               "paper": [(512, 32, 42), (512, 64, 21), (512, 128, 10), (512, 256, 5)]}


def ln_case(rows: int, channels: int, seed: int = 0):
    """A LayerNorm test case (also used by tests/test_precision.py): bf16 input x of mean 0.5 and
    std 2, weight ~ 1 + N(0, 0.3), bias ~ N(0, 0.1), bf16 upstream gradient dy."""
    import torch

    g = torch.Generator().manual_seed(seed)
    x = (torch.randn(rows, channels, generator=g) * 2 + 0.5).to(torch.bfloat16)
    w = torch.randn(channels, generator=g) * 0.3 + 1
    b = torch.randn(channels, generator=g) * 0.1
    dy = torch.randn(rows, channels, generator=g).to(torch.bfloat16)
    return x, w, b, dy


def rel(a, ref) -> float:
    """max |a - ref| / max |ref|, in float64."""
    return float((a.detach().double() - ref).abs().max() / ref.abs().max())


def accuracy(rows: int, channels: int, seed: int = 0):
    import torch

    from dreamer_sac.world_model.networks import LayerNorm

    x, w, b, dy = ln_case(rows, channels, seed)
    xr = x.double().requires_grad_()
    wr, br = w.double().requires_grad_(), b.double().requires_grad_()
    torch.nn.functional.layer_norm(xr, (channels,), wr, br).backward(dy.double())

    out = {}
    for name, fp32 in (("torch_bf16", False), ("ours_fp32", True)):
        norm = LayerNorm(channels)
        norm.fp32 = fp32
        with torch.no_grad():
            norm.weight.copy_(w)
            norm.bias.copy_(b)
        xg = x.clone().requires_grad_()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = norm(xg)
        y.backward(dy)
        out[name] = {"grad_input": rel(xg.grad, xr.grad), "grad_weight": rel(norm.weight.grad, wr.grad),
                     "grad_bias": rel(norm.bias.grad, br.grad)}
    return out


def timing(images: int, channels: int, size: int, iters: int):
    import torch

    from dreamer_sac.world_model.networks import ChannelLayerNorm

    x = torch.randn(images, channels, size, size).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    x.requires_grad_()
    dy = torch.randn(images, channels, size, size).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    norm = ChannelLayerNorm(channels)
    sides = {"torch_bf16": (False, False), "ours_fp32": (True, False), "ours_compiled": (True, True)}
    times = {k: [] for k in sides}

    def call(fp32, compiled):
        norm.norm.fp32, norm.compiled = fp32, compiled
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = norm(x)
        y.backward(dy)

    for fp32, compiled in sides.values():
        for _ in range(3):
            call(fp32, compiled)
    for _ in range(iters):  # alternating
        for name, (fp32, compiled) in sides.items():
            t0 = time.perf_counter()
            call(fp32, compiled)
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=15)
    ap.add_argument("--out", type=Path)
    ap.add_argument("--skip-time", action="store_true", help="accuracy only (it does not need the machine to itself)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    result = {"what": __doc__.split("\n\n")[0], "torch": torch.__version__, "threads": args.threads,
              "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "accuracy": [], "time_s": {}}
    print("max relative error against float64 (same bf16 input and upstream gradient)")
    print(f"{'rows x C':>14} | {'torch bf16: dx / dw / db':>28} | {'ours fp32: dx / dw / db':>28}")
    for rows, c in ACCURACY_SHAPES:
        acc = accuracy(rows, c)
        result["accuracy"].append({"rows": rows, "channels": c, **acc})
        t, o = acc["torch_bf16"], acc["ours_fp32"]
        print(f"{rows:>8} x {c:<4} | {t['grad_input']:8.2e} {t['grad_weight']:8.2e} {t['grad_bias']:8.2e} | "
              f"{o['grad_input']:8.2e} {o['grad_weight']:8.2e} {o['grad_bias']:8.2e}")
    if not args.skip_time:
        print("\nchannel LayerNorm forward + backward, median s (bf16 channels-last maps)")
    for preset, shapes in ({} if args.skip_time else TIME_SHAPES).items():
        rows = []
        for images, c, size in shapes:
            t = timing(images, c, size, args.iters)
            rows.append({"images": images, "channels": c, "size": size, **t})
            print(f"{preset:>6} {images} x {c:>3} x {size:>2}^2: torch bf16 {t['torch_bf16']:.4f}  ours fp32 "
                  f"{t['ours_fp32']:.4f}  ours compiled {t['ours_compiled']:.4f}")
        total = {k: sum(r[k] for r in rows) for k in ("torch_bf16", "ours_fp32", "ours_compiled")}
        print(f"{preset:>6} encoder total: " + "  ".join(f"{k} {v:.4f}" for k, v in total.items()))
        result["time_s"][preset] = {"shapes": rows, "encoder_total": total}
    if args.out:
        from dreamer_sac.utils.atomic import atomic_write_json

        atomic_write_json(args.out, result)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
