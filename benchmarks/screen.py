"""Summarise a learning screen: several arms (configs) x seeds of finished runs, compared at equal
env steps on their evaluations (issue 12: "a table with every seed's numbers per change").

    python benchmarks/screen.py --arm new=/work/runs/new_s0,/work/runs/new_s1,/work/runs/new_s2 \
        --arm old=/work/runs/old_s0,/work/runs/old_s1,/work/runs/old_s2 \
        --out lab/early-screens/screen_decode_mask --title "..." --command "..."

Reads each run's ``metrics.jsonl`` (``eval/*`` records: the periodic evaluations and the final
one) and ``config.json``; writes ``OUT.json`` (every seed's numbers at every evaluated step, the
mean over seeds with a 95% percentile-bootstrap interval, and the difference of the arms' means
with its bootstrap interval, seeds resampled independently per arm), ``OUT.md`` and ``OUT.png``.
The first arm is the reference of the differences. A run without a final evaluation is reported
with what it has (``final`` null).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from dreamer_sac.experiments.stats import bootstrap_ci, diff_ci, mean_difference  # noqa: E402,F401  (other scripts use them)

THRESHOLD = 200.0
KEYS = ("return_mean", "success_rate", "crash_rate", "out_of_road_rate", "route_completion_mean", "avg_speed_kmh")


def read_evals(run: Path) -> List[Dict[str, float]]:
    """The run's evaluations in order, each with ``minutes``: the run's wall time (training, earlier
    evaluations included) when training reached the evaluated step, i.e. before that evaluation ran
    -- the ``train/wall_time`` logged at that step (``log_every`` divides ``eval_every``), else the
    latest one logged before it."""
    out, wall = [], []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if "train/wall_time" in rec:
            wall.append((rec["step"], rec["train/wall_time"]))
        ev = {k[5:]: v for k, v in rec.items() if k.startswith("eval/")}
        if ev:
            ev["step"] = rec["step"]
            before = [w for s, w in wall if s <= rec["step"]]
            ev["minutes"] = before[-1] / 60.0 if before else None
            out.append(ev)
    return out


def minutes_to(evals: List[Dict[str, float]], threshold: float):
    """Wall minutes to the first evaluation (periodic or final) whose mean return reaches
    ``threshold``; None if none does (issue 12: "the wall time to reach a mean test return of 200")."""
    for e in evals:
        if e.get("return_mean") is not None and e["return_mean"] >= threshold:
            return e.get("minutes")
    return None


def final_values(seeds: dict, key: str, only=None):
    """The seeds (names, in order) whose final evaluation has ``key``, and those values; ``only``
    restricts to a set of seed names."""
    names = [s for s, e in seeds.items() if e["final"] is not None and e["final"].get(key) is not None
             and (only is None or s in only)]
    return names, np.array([seeds[s]["final"][key] for s in names], dtype=float)


def final_means(seeds: dict, keys=KEYS) -> dict:
    """Per metric: the mean over seeds of the final evaluation, a 95% percentile-bootstrap interval,
    the number of seeds and their names."""
    out = {}
    for key in keys:
        names, vals = final_values(seeds, key)
        if len(vals):
            mean, low, high = bootstrap_ci(vals)
            out[key] = {"mean": mean, "low": low, "high": high, "n": len(vals), "seeds": names}
    return out


def summarise(arms: Dict[str, List[Path]]) -> dict:
    result = {"arms": {}, "differences": {}}
    for name, runs in arms.items():
        seeds = {}
        for run in runs:
            cfg = json.loads((run / "config.json").read_text())
            evals = read_evals(run)
            final = evals[-1] if evals and evals[-1].get("episodes", 0) >= 50 else None
            seeds[str(cfg["seed"])] = {
                "run": run.name,
                "algo": cfg.get("algo"),
                "preset": cfg.get("preset"),
                "evals": [{k: e.get(k) for k in ("step", "minutes", "episodes", *KEYS)} for e in evals],
                "final": None if final is None else {k: final.get(k) for k in ("step", "minutes", "episodes", *KEYS)},
                "minutes_to_200": minutes_to(evals, THRESHOLD),
            }
        result["arms"][name] = {"seeds": seeds, "final_mean": final_means(seeds)}
    names = list(arms)
    ref = result["arms"][names[0]]
    for other in names[1:]:
        arm = result["arms"][other]
        diffs = {key: difference(final_values(arm["seeds"], key)[1], final_values(ref["seeds"], key)[1])
                 for key in KEYS if key in ref["final_mean"] and key in arm["final_mean"]}
        if diffs:
            result["differences"][f"{other} - {names[0]}"] = diffs
    return result


def difference(a, b) -> dict:
    """``{"mean": mean(a) - mean(b), "low", "high"}``: diff_ci's interval (4,000 resamples, seed 0),
    None while an arm has fewer than 2 seeds (resampling one seed describes only the other arm)."""
    d = mean_difference(a, b, n=4000, seed=0)
    return {"mean": d["diff"], "low": d["low"], "high": d["high"]}


def fmt_difference(mean, low, high, scale: float = 1.0, fmt: str = "+.1f", unit: str = "") -> str:
    """``+12.3 [+1.0, +20.5]`` (times ``scale``), or ``+12.3 (1 seed an arm: no interval)``."""
    if low is None or high is None:
        return f"{scale * mean:{fmt}}{unit} (1 seed an arm: no interval)"
    return f"{scale * mean:{fmt}} [{scale * low:{fmt}}, {scale * high:{fmt}}]{unit}"


def issue_summary(result: dict, minutes: float) -> dict:
    """``summary.json`` in issue 12's format: ``{"<arm>": {"minutes", "preset", "seeds": {"<seed>":
    {"test_return_mean", "success_rate", "route_completion_mean", "minutes_to_200"}}}}`` -- the arm
    names are the algorithms' (``--arm dreamer-sac=... --arm sac=...``)."""
    out = {}
    for name, arm in result["arms"].items():
        presets = {s["preset"] for s in arm["seeds"].values()}
        seeds = {}
        for seed, s in sorted(arm["seeds"].items()):
            f = s["final"] or {}
            seeds[seed] = {"test_return_mean": f.get("return_mean"), "success_rate": f.get("success_rate"),
                           "route_completion_mean": f.get("route_completion_mean"),
                           "minutes_to_200": s["minutes_to_200"]}
        out[name] = {"minutes": minutes, "preset": presets.pop() if len(presets) == 1 else sorted(presets),
                     "seeds": seeds}
    return out


def markdown(result: dict, title: str, command: str) -> str:
    lines = [f"# {title}", "", "Command:", "", "```bash", command, "```", ""]
    lines += ["## Final evaluation (deterministic policy, 50 test scenarios), every seed", "",
              "| arm | seed | env steps | wall min | test return | success | crash | out of road | route completion | speed (km/h) | min to 200 |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, arm in result["arms"].items():
        for seed, s in sorted(arm["seeds"].items()):
            f = s["final"]
            if f is None:
                lines.append(f"| {name} | {seed} | — | — | (no final evaluation) | | | | | | |")
                continue
            wall = "—" if f.get("minutes") is None else f"{f['minutes']:.0f}"
            m200 = "—" if s["minutes_to_200"] is None else f"{s['minutes_to_200']:.0f}"
            lines.append(f"| {name} | {seed} | {f['step']:,} | {wall} | {f['return_mean']:.1f} | {100 * f['success_rate']:.0f}% | "
                         f"{100 * f['crash_rate']:.0f}% | {100 * f['out_of_road_rate']:.0f}% | "
                         f"{100 * f['route_completion_mean']:.0f}% | {f['avg_speed_kmh']:.1f} | {m200} |")
        m = arm["final_mean"]
        if m:
            r, sr = m["return_mean"], m["success_rate"]
            lines.append(f"| **{name} mean** (95% CI over seeds) | n={r['n']} | | | **{r['mean']:.1f}** [{r['low']:.1f}, {r['high']:.1f}] | "
                         f"{100 * sr['mean']:.0f}% [{100 * sr['low']:.0f}, {100 * sr['high']:.0f}] | "
                         f"{100 * m['crash_rate']['mean']:.0f}% | {100 * m['out_of_road_rate']['mean']:.0f}% | "
                         f"{100 * m['route_completion_mean']['mean']:.0f}% | {m['avg_speed_kmh']['mean']:.1f} | |")
    if result["differences"]:
        lines += ["", "## Differences of the means (bootstrap 95% interval, seeds resampled per arm)", "",
                  "| comparison | test return | success | crash |", "|---|---:|---:|---:|"]
        for name, d in result["differences"].items():
            r, s, c = d["return_mean"], d["success_rate"], d["crash_rate"]
            lines.append(f"| {name} | {fmt_difference(r['mean'], r['low'], r['high'])} | "
                         f"{fmt_difference(s['mean'], s['low'], s['high'], 100, '+.0f', ' pp')} | "
                         f"{fmt_difference(c['mean'], c['low'], c['high'], 100, '+.0f', ' pp')} |")
    lines += ["", "## Periodic evaluations (10 test scenarios; the last row of each run is the final 50-scenario one)", "",
              "| arm | seed | " + " | ".join(["step: return / success / crash"]) + " |", "|---|---:|---|"]
    for name, arm in result["arms"].items():
        for seed, s in sorted(arm["seeds"].items()):
            cells = "; ".join(f"{e['step']:,}: {e['return_mean']:.0f} / {100 * e['success_rate']:.0f}% / "
                              f"{100 * (e.get('crash_rate') or 0):.0f}%" for e in s["evals"])
            lines.append(f"| {name} | {seed} | {cells} |")
    return "\n".join(lines) + "\n"


def plot(result: dict, path: Path, wall_label: str = "wall minutes (as measured; shared machine unless stated)",
         title: str = "") -> None:
    """Test return against env steps and against wall minutes, one line per seed, a colour per arm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
    for i, (name, arm) in enumerate(result["arms"].items()):
        for j, s in enumerate(arm["seeds"].values()):
            rets = [e["return_mean"] for e in s["evals"]]
            axes[0].plot([e["step"] for e in s["evals"]], rets, color=f"C{i}", alpha=0.8, marker="o", ms=3,
                         label=name if j == 0 else None)
            mins = [e.get("minutes") for e in s["evals"]]
            if all(m is not None for m in mins):
                axes[1].plot(mins, rets, color=f"C{i}", alpha=0.8, marker="o", ms=3)
    axes[0].set_xlabel("env steps")
    axes[1].set_xlabel(wall_label)
    axes[0].set_ylabel("test return (deterministic)")
    for ax in axes:
        ax.axhline(THRESHOLD, color="grey", lw=0.8, ls=":")
        ax.grid(alpha=0.3)
    axes[0].legend()
    if title:
        fig.suptitle(title, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--arm", action="append", required=True, help="NAME=RUN_DIR,RUN_DIR,... (first arm = reference)")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("--title", default="Learning screen")
    p.add_argument("--command", default="(not recorded)")
    p.add_argument("--note", default="", help="extra markdown appended (machine, commit, caveats)")
    p.add_argument("--summary", default=None, help="also write issue 12's summary.json here (arm names = algos)")
    p.add_argument("--minutes", type=float, default=None, help="the runs' wall budget, for --summary")
    args = p.parse_args(argv)
    arms = {}
    for spec in args.arm:
        name, _, runs = spec.partition("=")
        if not runs:
            raise SystemExit(f"--arm {spec!r}: expected NAME=RUN_DIR,RUN_DIR,...")
        arms[name] = [Path(r) for r in runs.split(",")]
        for r in arms[name]:
            if not (r / "metrics.jsonl").is_file():
                raise SystemExit(f"--arm {name}: {r} has no metrics.jsonl")
    result = summarise(arms)
    result["title"], result["command"] = args.title, args.command
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(result, indent=1) + "\n")
    out.with_suffix(".md").write_text(markdown(result, args.title, args.command) + ("\n" + args.note + "\n" if args.note else ""))
    plot(result, out.with_suffix(".png"))
    if args.summary:
        if args.minutes is None:
            raise SystemExit("--summary needs --minutes (the runs' wall budget)")
        Path(args.summary).write_text(json.dumps(issue_summary(result, args.minutes), indent=1) + "\n")
    print(out.with_suffix(".md").read_text())


if __name__ == "__main__":
    main()
