"""Issue 12, cause 4: what each part of one world-model update costs (image encoder, image decoder,
the rest), at a preset's sizes, so that a knob that shrinks one part can be priced before it is
screened.

    # Dreamer-SAC's cpu preset (48x48 image, B 16 x T 16), both cores, machine alone
    python benchmarks/wm_components.py --preset cpu --threads 2 --out benchmarks/results/wm_components_cpu.json
    # the same at 64x64
    python benchmarks/wm_components.py --preset cpu --threads 2 --set env.image_size=64

Timed, alternating in rounds (A B C A B C ...) so that slow phases of the machine hit all alike:

- ``world_model``: one ``WorldModel.train_step`` on a B x T batch sampled from a replay of random
  rows (the phase ``train/time/world_model`` of training);
- ``image_encoder``: the encoder's forward and backward on the same B*T images (the scaled input,
  as in ``WorldModel.loss``; gradients to its parameters only);
- ``image_decoder``: the decoder's forward, the summed squared error of the image loss, and the
  backward to its parameters and to its input feature (as in the update, where the gradient flows
  on into the RSSM).

Medians over all timed repetitions; ``share`` = part / world_model. The parts are timed alone, so
their sum is not exactly the update's (the update also runs the RSSM, the other heads, the KL and
the optimiser step). To compare two configs (a knob's saving), run them against each other instead:
``python benchmarks/iteration.py --preset cpu --image-size 48 --ab-set KEY=VALUE --fresh``. Sequential
calls of this script on a noisy host overstated ``decoder_depth=8``'s saving about 3x (issue 12).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent
sys.path.insert(0, str(ROOT.parent))
sys.path.insert(0, str(ROOT))


def build(preset: str, sets, threads: int, seed: int = 0, device: str = "cpu"):
    """(the timed callables by name, info, (world model, decoder input feature)) at ``preset`` +
    ``sets`` for Dreamer-SAC's world model."""
    import torch
    import torch.nn.functional as F

    from dreamer_sac.utils.precision import autocast
    from dreamer_sac.world_model.networks import preprocess_image
    from iteration import build_ours

    agent, _, info, replay = build_ours(preset, sets, threads, seed=seed, device=device)
    wm = agent.world_model
    batch = replay.sample(agent.batch_size, agent.seq_len, agent.device)
    B, T = batch.shape
    images = batch.image.reshape(B * T, *batch.image.shape[-3:]).to(wm.device)
    if wm.image_encoder.channels_last:
        images = images.contiguous(memory_format=torch.channels_last)
    target = preprocess_image(images)
    feature = torch.randn(B * T, wm.cfg.feature_dim, device=wm.device, requires_grad=True)

    def world_model():
        wm.train_step(batch)

    def image_encoder():  # in the update's precision (train_step autocasts the same way)
        wm.image_encoder.zero_grad(set_to_none=True)
        with autocast(wm.precision, wm.device):
            out = wm.image_encoder(target).float().sum()
        out.backward()

    def image_decoder():
        wm.image_decoder.zero_grad(set_to_none=True)
        feature.grad = None
        with autocast(wm.precision, wm.device):
            loss = F.mse_loss(wm.image_decoder(feature), target, reduction="sum")
        loss.backward()

    info = {**info, "rows": B * T, "image_shape": list(batch.image.shape[-3:]),
            "encoder_params": sum(p.numel() for p in wm.image_encoder.parameters()),
            "decoder_params": sum(p.numel() for p in wm.image_decoder.parameters())}
    parts = {"world_model": world_model, "image_encoder": image_encoder, "image_decoder": image_decoder}
    return parts, info, (wm, feature)


def measure(parts, rounds: int, iters: int, warmup: int):
    from iteration import summary

    for fn in parts.values():
        for _ in range(warmup):
            fn()
    times = {k: [] for k in parts}
    for _ in range(rounds):
        for name, fn in parts.items():
            for _ in range(iters):
                t0 = time.perf_counter()
                fn()
                times[name].append(time.perf_counter() - t0)
    out = {k: summary(v) for k, v in times.items()}
    for v in out.values():
        v["share"] = v["median"] / out["world_model"]["median"]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", action="append", default=[], help="KEY=VALUE config override (repeatable)")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--iters", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    for name, value in (("--rounds", args.rounds), ("--iters", args.iters), ("--threads", args.threads)):
        if value < 1:
            raise SystemExit(f"{name} {value}: must be >= 1")
    if args.warmup < 0:
        raise SystemExit(f"--warmup {args.warmup}: must be >= 0")
    from iteration import load_average, machine

    parts, info, _ = build(args.preset, args.set, args.threads, device=args.device)
    load_start = load_average()
    res = measure(parts, args.rounds, args.iters, args.warmup)
    out = {"machine": machine(), "load_average": [load_start, load_average()], **info, "parts": res}
    for k, v in res.items():
        print(f"{k:14s} {v['median'] * 1e3:8.1f} ms  (min {v['min'] * 1e3:.1f}, max {v['max'] * 1e3:.1f}, "
              f"n {v['n']})  share {v['share']:.2f}")
    print(f"encoder params {info['encoder_params']:,}, decoder params {info['decoder_params']:,}, "
          f"rows {info['rows']}, image {info['image_shape']}, precision {info['precision']}")
    if args.out:
        from dreamer_sac.utils.atomic import atomic_write_json

        atomic_write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
