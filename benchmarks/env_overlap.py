"""Env steps per second of real training: the simulator overlapped with the update or not.

Each side is a real ``dreamer-sac train`` of the ``cpu`` preset for ``--minutes`` (no evaluation),
in a fresh process, sides alternating (A B A B ...) so slow phases of the machine hit both. The
rate is measured after prefill: (last logged env step - first logged step past prefill) / (wall
time between those two metric lines), so the fast random-action prefill does not count. The
per-phase times are the medians of the logged ``train/time/*`` (seconds per env step, except the
per-update world_model / imagination / critic / actor times).

Sides (``--sides``; any ``name:key=value,key=value``):
  overlap  train.overlap_env=true   the simulator steps while the update runs; torch gets 1 of 2 cores
  serial   train.overlap_env=false  the simulator steps first, the update then gets both cores
           (the ``cpu`` preset's choice since 2026-12-16)
  overlap2 train.overlap_env=true,train.threads=2   overlapped, and torch takes both cores anyway

    python benchmarks/env_overlap.py --algos dreamer-sac sac --minutes 4 --rounds 1 \\
        --out benchmarks/results/env_overlap.json

Timing: needs the machine to itself.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Dict, List, Sequence

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DEFAULT_SIDES = ["overlap:train.overlap_env=true", "serial:train.overlap_env=false"]


def parse_side(text: str):
    name, _, sets = text.partition(":")
    if not name or not sets:
        raise SystemExit(f"env_overlap.py: --sides {text!r}: expected name:key=value[,key=value]")
    return name, [s for s in sets.split(",") if s]


def post_prefill_rate(metrics: Sequence[Dict], prefill: int) -> Dict[str, float]:
    """Env steps per second between the first train/ line at least 250 steps past prefill and the
    last one, and the medians of the logged phase times over those lines."""
    lines = [m for m in metrics if "train/steps_per_s" in m and m["step"] >= prefill + 250]
    if len(lines) < 2:
        raise ValueError(f"only {len(lines)} train/ metric lines past prefill: run longer (--minutes)")
    first, last = lines[0], lines[-1]
    out = {"env_steps_per_s": (last["step"] - first["step"]) / (last["time"] - first["time"]),
           "last_step": float(last["step"]), "lines": float(len(lines))}
    for key in sorted(k for k in first if k.startswith("train/time/")):
        out[key[len("train/"):]] = statistics.median(m[key] for m in lines if key in m)
    return out


def run_side(algo: str, sets: List[str], minutes: float, seed: int, workdir: Path) -> Dict[str, float]:
    from dreamer_sac.presets import resolve
    from dreamer_sac.training.logger import read_metrics

    base = ["train.eval_every=0", "train.final_eval_episodes=0", "train.total_steps=1000000",
            "train.checkpoint_every=0", "train.tensorboard=false"]
    cfg = resolve(algo, "cpu", base + sets, seed=seed)
    out = workdir / f"{algo}-{time.time_ns()}"
    cmd = [sys.executable, "-m", "dreamer_sac.cli", "train", "--algo", algo, "--preset", "cpu", "--seed", str(seed),
           "--minutes", str(minutes), "--no-progress", "--out", str(out)]
    for s in base + sets:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    res = post_prefill_rate(read_metrics(out), cfg.train.prefill)
    res["threads"] = float(cfg.train.resolved_threads)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--algos", nargs="+", default=["dreamer-sac"])
    ap.add_argument("--sides", nargs="+", default=DEFAULT_SIDES)
    ap.add_argument("--minutes", type=float, default=4.0)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    sides = [parse_side(s) for s in args.sides]

    from dreamer_sac.utils.atomic import atomic_write_json
    from dreamer_sac.utils.machine import machine_description

    runs: Dict[str, Dict[str, List[Dict[str, float]]]] = {a: {n: [] for n, _ in sides} for a in args.algos}
    with tempfile.TemporaryDirectory(prefix="env_overlap_") as tmp:
        for r in range(args.rounds):
            for algo in args.algos:
                for name, sets in sides:
                    res = run_side(algo, sets, args.minutes, args.seed, Path(tmp))
                    runs[algo][name].append(res)
                    print(f"[env_overlap] round {r + 1}/{args.rounds} {algo} {name}: "
                          f"{res['env_steps_per_s']:.2f} env steps/s ({res['threads']:.0f} threads)", flush=True)
    summary = {}
    for algo, per_side in runs.items():
        rates = {n: statistics.median(x["env_steps_per_s"] for x in v) for n, v in per_side.items()}
        base = rates[sides[0][0]]
        summary[algo] = {"env_steps_per_s": rates, "speedup_vs_" + sides[0][0]: {n: v / base for n, v in rates.items()}}
        print(f"[env_overlap] {algo}: " + ", ".join(f"{n} {v:.2f}/s ({v / base:.2f}x)" for n, v in rates.items()))
    result = {"command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
              "minutes": args.minutes, "rounds": args.rounds, "seed": args.seed,
              "sides": {n: s for n, s in sides}, "summary": summary, "runs": runs,
              "machine": machine_description(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    if args.out:
        atomic_write_json(Path(args.out), result)
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
