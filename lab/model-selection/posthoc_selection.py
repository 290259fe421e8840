"""Issue 12: would model selection on the ``val`` scenarios (``train.val_every``) have helped
runs that already finished? Replays the trainer's rule on their saved checkpoints.

For each run directory: the checkpoints at ``--from`` and every ``--every`` env steps after it,
and the final one, are evaluated (deterministic policy) on ``--val-episodes`` scenarios of the
``val`` set; :class:`dreamer_sac.training.selection.Selection` picks the best, exactly as the
trainer would; the best and the final checkpoint are evaluated on the 50 test scenarios. Writes
OUT.json and OUT.md: per run the validation history, the best step, and the test numbers of the
best against the final checkpoint, with the mean paired difference and its 95% bootstrap interval.

    python lab/model-selection/posthoc_selection.py RUN [RUN ...] --from 15000 --every 3000 \\
        --cache DIR --out benchmarks/results/learning_cpu/selection_posthoc --jobs 2

Each evaluation is one ``dreamer-sac eval`` process (one MetaDrive engine each, one torch thread,
``--jobs`` at once); its JSON goes to ``CACHE/<run name>/<checkpoint>/eval_<set>.json`` and is
reused when present, so an interrupted call continues where it stopped. A worker that dies while
starting (MetaDrive rarely segfaults there) is run once more.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Dict, List

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dreamer_sac.experiments.stats import bootstrap_ci  # noqa: E402
from dreamer_sac.training.checkpoint import list_checkpoints  # noqa: E402
from dreamer_sac.training.selection import Selection  # noqa: E402

KEYS = ("return_mean", "success_rate", "end_time_out", "end_crash_vehicle", "end_out_of_road",
        "route_completion_mean", "avg_speed_kmh")


def candidates(steps: List[int], start: int, every: int) -> List[int]:
    """The steps the trainer validates (``step >= val_from`` and ``step % val_every == 0``) and the final step."""
    if not steps:
        return []
    chosen = [s for s in steps if s >= start and s % every == 0]
    return sorted(set(chosen) | {max(steps)})


def name_of(run: Path) -> str:
    return f"{run.parent.name}_{run.name}"


def evaluate(run: Path, step: int, scenarios: str, episodes: int, cache: Path) -> Dict[str, float]:
    """Summary of one checkpoint on one set, from the cache or a fresh ``dreamer-sac eval``."""
    ckpt = run / "checkpoints" / f"ckpt_{step:09d}"
    out = cache / name_of(run) / ckpt.name
    path = out / f"eval_{scenarios}.json"
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "dreamer_sac.cli", "eval", str(ckpt), "--scenarios", scenarios, "--episodes",
               str(episodes), "--threads", "1", "--out", str(out)]
        for _attempt in range(2):
            done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if done.returncode == 0:
                break
        else:
            raise RuntimeError(f"{' '.join(cmd)} failed twice:\n{done.stderr[-2000:]}")
    data = json.loads(path.read_text())
    if data["summary"]["episodes"] != episodes:
        raise RuntimeError(f"{path} holds {data['summary']['episodes']} episodes, not {episodes}")
    return data["summary"]


def select_run(run: Path, args, pool: ThreadPoolExecutor) -> Dict:
    steps = candidates([s for s, _ in list_checkpoints(run / "checkpoints")], args.start, args.every)
    if not steps:
        raise SystemExit(f"{run}: no checkpoint under {run / 'checkpoints'}")
    vals = list(pool.map(lambda s: evaluate(run, s, "val", args.val_episodes, args.cache), steps))
    sel = Selection()
    for s, m in zip(steps, vals):
        sel.add(s, m)
    best, final = sel.best_step, steps[-1]
    tests = dict(zip((best, final), pool.map(lambda s: evaluate(run, s, "test", args.test_episodes, args.cache),
                                              (best, final))))
    return {"run": str(run), "seed": json.loads((run / "config.json").read_text())["seed"],
            "selection": sel.to_dict("val", args.val_episodes), "best_step": best, "final_step": final,
            "best_test": {k: tests[best].get(k) for k in KEYS}, "final_test": {k: tests[final].get(k) for k in KEYS}}


def summarize(rows: List[Dict]) -> Dict:
    out = {}
    for key in ("return_mean", "success_rate"):
        best = [r["best_test"][key] for r in rows]
        final = [r["final_test"][key] for r in rows]
        diff = [b - f for b, f in zip(best, final)]
        out[key] = {name: dict(zip(("mean", "low", "high"), bootstrap_ci(xs))) for name, xs in
                    (("best", best), ("final", final), ("best_minus_final", diff))}
    return out


def markdown(doc: Dict) -> str:
    lines = [f"# Post-hoc model selection on the `val` scenarios ({doc['commit']})", "",
             f"Validation: {doc['val_episodes']} `val` episodes at env step {doc['from']} and every {doc['every']} "
             f"after it, and the final checkpoint; the best by mean return is evaluated on {doc['test_episodes']} "
             f"test episodes beside the final checkpoint. Command: `{doc['command']}`", "",
             "| run | seed | validated (step: val return / arrivals) | best step | best: test return, arrivals, "
             "time-outs | final: test return, arrivals, time-outs |", "|---|---:|---|---:|---|---|"]
    for r in doc["runs"]:
        hist = ", ".join(f"{e['step'] // 1000}k: {e['return_mean']:.0f}/{100 * e['success_rate']:.0f}%"
                         for e in r["selection"]["history"])
        b, f = r["best_test"], r["final_test"]
        lines.append(f"| {Path(r['run']).parent.name}/{Path(r['run']).name} | {r['seed']} | {hist} | {r['best_step']:,} "
                     f"| **{b['return_mean']:.1f}**, {100 * b['success_rate']:.0f}%, {100 * b['end_time_out']:.0f}% "
                     f"| {f['return_mean']:.1f}, {100 * f['success_rate']:.0f}%, {100 * f['end_time_out']:.0f}% |")
    s = doc["summary"]
    lines += ["", "| over runs | best | final | best − final |", "|---|---|---|---|"]
    for key, scale, unit in (("return_mean", 1, ""), ("success_rate", 100, " pp")):
        cells = [f"{scale * v['mean']:.1f} [{scale * v['low']:.1f}, {scale * v['high']:.1f}]"
                 for v in (s[key]["best"], s[key]["final"], s[key]["best_minus_final"])]
        lines.append(f"| {key} | {cells[0]} | {cells[1]} | {cells[2]}{unit} |")
    lines += ["", "Means over runs with 95% percentile-bootstrap intervals (`dreamer_sac.experiments.stats.bootstrap_ci`)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", type=Path)
    p.add_argument("--from", dest="start", type=int, default=15000)
    p.add_argument("--every", type=int, default=3000)
    p.add_argument("--val-episodes", type=int, default=20)
    p.add_argument("--test-episodes", type=int, default=50)
    p.add_argument("--cache", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md are written")
    p.add_argument("--commit", default="?", help="the commit the runs trained at (recorded)")
    p.add_argument("--jobs", type=int, default=2)
    args = p.parse_args(argv)
    if args.every < 1 or args.start < 0:
        raise SystemExit("--every must be >= 1 and --from >= 0")
    with ThreadPoolExecutor(args.jobs) as pool:
        rows = [select_run(run, args, pool) for run in args.runs]
    doc = {"what": "post-hoc model selection on the val scenarios (training/selection.py)", "commit": args.commit,
           "command": "python lab/model-selection/posthoc_selection.py " + " ".join(sys.argv[1:] if argv is None else argv),
           "from": args.start, "every": args.every, "val_episodes": args.val_episodes,
           "test_episodes": args.test_episodes, "runs": rows, "summary": summarize(rows)}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    args.out.with_suffix(".md").write_text(markdown(doc))
    print(markdown(doc))


if __name__ == "__main__":
    main()
