"""Learning benchmark (issue 4): train the `cpu` preset of Dreamer-SAC and of model-free SAC for the
same wall-clock budget on this machine, then evaluate every checkpoint on the 50 test scenarios.

Writes ``OUT/learning.json`` (return on the test set against env steps and wall time, and the time
per iteration split into world model, imagination, critic, actor and env) and ``OUT/learning.png``.

    python benchmarks/learning.py --minutes 60 --out benchmarks/results/learning_cpu
    python benchmarks/learning.py --minutes 40 --parallel        # both algorithms at once (each gets ~1 core)

Evaluation time is not counted in the wall time: checkpoints record the training wall time and are
evaluated afterwards, in their own processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PHASES = ("sample", "world_model", "real_targets", "imagination", "encoder", "targets", "critic", "actor")


def cli(*args: str) -> list:
    return [sys.executable, "-m", "dreamer_sac.cli", *args]


def train_command(algo: str, out: Path, minutes: float, checkpoint_every: int, sets) -> list:
    args = ["train", "--algo", algo, "--preset", "cpu", "--out", str(out), "--minutes", str(minutes), "--no-progress",
            "--overwrite", "--set", "train.eval_every=0", "--set", "train.final_eval_episodes=0",
            "--set", f"train.checkpoint_every={checkpoint_every}", "--set", "train.keep_checkpoints=1000",
            # the wall-clock budget, not the preset's step count, ends every run
            "--set", "train.total_steps=10000000", "--set", "train.replay_capacity=100000"]
    for s in sets:
        args += ["--set", s]
    return cli(*args)


def run_all(commands, parallel: bool, logs):
    if parallel:
        procs = [subprocess.Popen(c, stdout=open(l, "w"), stderr=subprocess.STDOUT, cwd=ROOT) for c, l in zip(commands, logs)]
        codes = [p.wait() for p in procs]
    else:
        codes = [subprocess.call(c, stdout=open(l, "w"), stderr=subprocess.STDOUT, cwd=ROOT) for c, l in zip(commands, logs)]
    for code, cmd, log in zip(codes, commands, logs):
        if code != 0:
            raise SystemExit(f"command failed ({code}): {' '.join(cmd)}; see {log}")


def phase_times(run_dir: Path) -> dict:
    """Mean seconds per training iteration of each phase, and env/act seconds per env step."""
    from dreamer_sac.training.logger import read_metrics

    sums, counts = {}, {}
    for rec in read_metrics(run_dir / "metrics.jsonl"):
        for k, v in rec.items():
            if k.startswith("train/time/") and v is not None:
                name = k[len("train/time/"):]
                sums[name] = sums.get(name, 0.0) + v
                counts[name] = counts.get(name, 0) + 1
    return {k: sums[k] / counts[k] for k in sums}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=60.0, help="training wall-clock budget per algorithm")
    p.add_argument("--algos", nargs="+", default=["dreamer-sac", "sac"])
    p.add_argument("--episodes", type=int, default=50, help="test episodes per checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=1500, help="env steps between evaluated checkpoints")
    p.add_argument("--parallel", action="store_true", help="train the algorithms at the same time")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "learning_cpu"))
    p.add_argument("--set", action="append", default=[], help="extra config overrides for every run")
    p.add_argument("--skip-train", action="store_true", help="only (re)evaluate existing runs")
    p.add_argument("--max-evals", type=int, default=4, help="evaluate at most this many checkpoints per run "
                   "(evenly spaced, the last one always included)")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    runs = {a: out / a for a in args.algos}
    t0 = time.time()
    if not args.skip_train:
        run_all([train_command(a, runs[a], args.minutes, args.checkpoint_every, args.set) for a in args.algos],
                args.parallel, [out / f"train_{a}.log" for a in args.algos])
    train_s = None if args.skip_train else time.time() - t0

    # evaluate every checkpoint of every run (both algorithms' evaluations side by side)
    jobs = []
    chosen = {algo: _spaced(sorted((run / "checkpoints").glob("ckpt_*")), args.max_evals) for algo, run in runs.items()}
    for algo, run in runs.items():
        for ckpt in chosen[algo]:
            target = run / "evals" / ckpt.name
            if not (target / "eval_test.json").exists():
                jobs.append((cli("eval", str(ckpt), "--scenarios", "test", "--episodes", str(args.episodes),
                                 "--out", str(target)), target))
    for i in range(0, len(jobs), 2):
        batch = jobs[i:i + 2]
        for _, target in batch:
            target.mkdir(parents=True, exist_ok=True)
        run_all([c for c, _ in batch], True, [t / "eval.log" for _, t in batch])

    result = {"minutes": args.minutes, "parallel": args.parallel, "episodes": args.episodes, "train_seconds": train_s,
              "machine": _machine(), "algos": {}}
    for algo, run in runs.items():
        points = []
        for ckpt in chosen[algo]:
            state = json.loads((ckpt / "state.json").read_text())
            counters = _find_counters(state)
            ev = json.loads((run / "evals" / ckpt.name / "eval_test.json").read_text())
            points.append({"step": ev["step"], "wall_time_s": counters.get("wall_time"),
                           "updates": counters.get("updates"), **{k: ev["summary"][k] for k in
                           ("return_mean", "return_std", "success_rate", "collision_per_km", "out_of_road_per_km",
                            "avg_speed_kmh", "avg_distance_m", "route_completion_mean")}})
        result["algos"][algo] = {"points": points, "time_per_phase_s": phase_times(run)}
    (out / "learning.json").write_text(json.dumps(result, indent=1))
    _plot(result, out / "learning.png")
    _table(result)


def _spaced(items: list, k: int) -> list:
    """At most k evenly spaced items, always including the last."""
    if len(items) <= k:
        return items
    idx = sorted({round(i * (len(items) - 1) / (k - 1)) for i in range(k)}) if k > 1 else [len(items) - 1]
    return [items[i] for i in idx]


def _find_counters(state: dict) -> dict:
    """The trainer's counters inside a checkpoint's state.json (format of training/checkpoint.py)."""
    stack = [state]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            if "counters" in node and isinstance(node["counters"], dict) and "wall_time" in node["counters"]:
                return node["counters"]
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return {}


def _machine() -> str:
    sys.path.insert(0, str(ROOT))
    from dreamer_sac.utils.machine import machine_description

    return machine_description()


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for algo, data in result["algos"].items():
        pts = data["points"]
        steps = [p["step"] for p in pts]
        minutes = [(p["wall_time_s"] or 0) / 60 for p in pts]
        ret = [p["return_mean"] for p in pts]
        axes[0].plot(steps, ret, marker="o", label=algo)
        axes[1].plot(minutes, ret, marker="o", label=algo)
    axes[0].set_xlabel("env steps")
    axes[1].set_xlabel("training wall time (min)")
    for ax in axes:
        ax.set_ylabel(f"test return ({result['episodes']} scenarios)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle(f"cpu preset, {result['machine']}", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _table(result: dict) -> None:
    print(f"| algo | env steps | wall min | test return | success |")
    print("|---|---|---|---|---|")
    for algo, data in result["algos"].items():
        for p in data["points"]:
            print(f"| {algo} | {p['step']} | {(p['wall_time_s'] or 0) / 60:.1f} | {p['return_mean']:.1f} ± {p['return_std']:.1f} "
                  f"| {100 * p['success_rate']:.0f}% |")
    for algo, data in result["algos"].items():
        print(algo, {k: round(v, 4) for k, v in data["time_per_phase_s"].items()})


if __name__ == "__main__":
    os.chdir(ROOT)
    main()
