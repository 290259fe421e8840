"""The adaptive horizon's measurement (issue layout of ``results/adaptive_horizon/summary.json``)
and the rules of ``results/adaptive_horizon/plan.md``, written before the runs:

- **Signal:** :func:`choose_signal`: the signal with the highest Spearman correlation with the reward
  error |r_pred - r_real|, pooled over depths, averaged over the measured runs; within 0.02 of the
  best, the cheapest per iteration (:data:`COST_ORDER`).
- **Arms:** ``adaptive15``, ``fixed15`` (the ``adaptive_horizon`` grid) and ``fixed5`` (the
  reproduction's ``compare`` Dreamer-SAC runs, shared). A run's primary number is its final
  policy's mean ``test`` return (``eval_test.json``).
- **Best fixed arm:** the fixed arm with the higher mean ``val`` return of its selected policies
  (``train_summary.json``'s ``best_val``), never the test maps.
- **Targets:** (1) adaptive15 at least as good as the best fixed arm: the 95% bootstrap interval of
  mean(adaptive15) - mean(best fixed) reaches 0 or above (its upper end >= 0); (2) better than
  fixed15: that interval for fixed15 lies above 0; (3) at most 15% extra time per iteration against
  fixed H = 5. Intervals: :func:`stats.mean_difference` (seeds resampled within each arm, 10,000 resamples,
  seed 0). A target is ``pending`` while an arm has fewer than :data:`PLANNED_SEEDS` seeds.

``python -m dreamer_sac.experiments.adaptive_summary`` writes the file (``--help``).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence

import numpy as np

from dreamer_sac.experiments.report_logs import RunLog, load_run
from dreamer_sac.experiments.stats import mean_difference

COST_ORDER = ("entropy", "kl_head", "disagreement")  # cheapest first (docs/adaptive_horizon.md, cost per iteration)
ARMS = ("adaptive15", "fixed5", "fixed15")
FIXED_ARMS = ("fixed5", "fixed15")
PLANNED_SEEDS = 3
MAX_EXTRA_TIME = 0.15
RESAMPLES, GENERATOR_SEED = 10_000, 0
PENDING, MET, NOT_MET = "pending", "met", "not met"
EFFECTIVE_HORIZON = "train/imagine/effective_horizon_mean"


def choose_signal(results: Sequence[Dict[str, Any]], tie: float = 0.02) -> Dict[str, Any]:
    """The plan's signal rule over ``benchmarks/signal_error.py`` results (one per run): the signal
    with the highest pooled rank correlation with the reward error, averaged over the runs; within
    ``tie`` of the best, the cheapest. Only signals measured in every run compete. Returns the
    choice, the mean per signal, and whether every run gave the chosen signal rho > 0."""
    names = [s for s in COST_ORDER if results and all(r["signal_error_rank_correlation"].get(s) is not None
                                                      for r in results)]
    if not names:
        raise ValueError("no signal was measured in every run")
    mean = {s: float(np.mean([r["signal_error_rank_correlation"][s] for r in results])) for s in names}
    best = max(mean.values())
    chosen = next(s for s in names if mean[s] >= best - tie)  # names are cheapest first
    positive = all(r["signal_error_rank_correlation"][chosen] > 0 for r in results)
    return {"signal": chosen, "mean_rho": mean, "positive_in_every_run": positive, "runs": len(results)}


# ----------------------------------------------------------------------------- one run
def run_record(run: RunLog) -> Dict[str, Any]:
    """A run's numbers: the final policy on ``test`` (return, arrivals), the selected policy's
    ``test`` return and ``val`` return, and the mean effective horizon over training (a fixed-H
    run's H)."""
    _, eff = run.series(EFFECTIVE_HORIZON)
    eff = eff[np.isfinite(eff)]
    horizon = None
    if eff.size:
        horizon = float(eff.mean())
    elif (run.config.get("dreamer_sac") or {}).get("horizon_mode", "fixed") == "fixed" and run.horizon is not None:
        horizon = float(run.horizon)
    best_val = ((run.summary or {}).get("best_val") or {}).get("return_mean")
    return {"test_return_mean": run.eval_value("test", "return_mean"),
            "success_rate": run.eval_value("test", "success_rate"),
            "selected_test_return_mean": run.eval_value("test_best", "return_mean"),
            "selected_val_return_mean": None if best_val is None or not math.isfinite(float(best_val)) else float(best_val),
            "effective_horizon_mean": horizon, "env_steps": run.final_step}


def arm_runs(cell_dir: Path) -> Dict[int, RunLog]:
    """The finished runs (``train_summary.json`` present) under ``cell_dir``/seed<k>, by seed."""
    out: Dict[int, RunLog] = {}
    for d in sorted(Path(cell_dir).glob("seed*")):
        run = load_run(d, d.parent)
        if run is not None and run.summary is not None:
            out[run.seed] = run
    return out


# ----------------------------------------------------------------------------- the summary
def _values(records: Mapping[str, Dict[str, Any]], key: str) -> List[float]:
    return [r[key] for r in records.values() if r.get(key) is not None]


def _difference(a: Sequence[float], b: Sequence[float]) -> Dict[str, Any]:
    """mean(a) - mean(b) with its 95% interval (None while an arm is empty; no interval below 2 seeds)."""
    return mean_difference(a, b, n=RESAMPLES, seed=GENERATOR_SEED)


def summarize(arms: Mapping[str, Mapping[int, Dict[str, Any]]], signal_results: Sequence[Dict[str, Any]] = (),
              seconds_per_iteration: Optional[Mapping[str, float]] = None, planned_seeds: int = PLANNED_SEEDS) -> Dict[str, Any]:
    """The issue's layout (``arms``, ``seconds_per_iteration``, ``signal_error_rank_correlation``)
    plus ``signal`` (the rule's choice) and ``targets`` (each with its numbers and met / not met /
    pending). ``arms`` maps arm -> seed -> :func:`run_record`."""
    records = {arm: {str(s): rec for s, rec in sorted(arms.get(arm, {}).items())} for arm in ARMS}
    out: Dict[str, Any] = {"arms": {arm: {"seeds": records[arm]} for arm in ARMS},
                           "seconds_per_iteration": dict(seconds_per_iteration or {})}
    for arm in ARMS:
        vals = _values(records[arm], "test_return_mean")
        out["arms"][arm]["test_return_mean"] = float(np.mean(vals)) if vals else None
    if signal_results:
        signals = sorted({s for r in signal_results for s in r["signal_error_rank_correlation"]})
        out["signal_error_rank_correlation"] = {
            s: float(np.mean([r["signal_error_rank_correlation"][s] for r in signal_results
                              if r["signal_error_rank_correlation"].get(s) is not None])) for s in signals}
        out["signal_error_rank_correlation_per_run"] = {
            str(r.get("run_seed", i)): r["signal_error_rank_correlation"] for i, r in enumerate(signal_results)}
        out["signal"] = choose_signal(signal_results)
    else:
        out["signal_error_rank_correlation"] = {}
    out["targets"] = targets(records, seconds_per_iteration, planned_seeds)
    return out


def targets(records: Mapping[str, Mapping[str, Dict[str, Any]]], seconds: Optional[Mapping[str, float]],
            planned_seeds: int = PLANNED_SEEDS) -> Dict[str, Any]:
    """The plan's three targets (see the module docstring)."""
    full = {arm: len(_values(records.get(arm, {}), "test_return_mean")) >= planned_seeds for arm in ARMS}
    val = {arm: _values(records.get(arm, {}), "selected_val_return_mean") for arm in FIXED_ARMS}
    have_val = [arm for arm in FIXED_ARMS if val[arm]]
    best = max(have_val, key=lambda a: float(np.mean(val[a]))) if have_val else None
    adaptive = _values(records.get("adaptive15", {}), "test_return_mean")

    vs_best: Dict[str, Any] = {"best_fixed": best, "best_fixed_by": "mean val return of the selected policies",
                               "val_return_mean": {a: float(np.mean(val[a])) for a in have_val}}
    if best is not None:
        vs_best.update(_difference(adaptive, _values(records[best], "test_return_mean")))
    ready = full["adaptive15"] and all(full[a] for a in FIXED_ARMS) and vs_best.get("high") is not None
    vs_best["verdict"] = PENDING if not ready else MET if vs_best["high"] >= 0 else NOT_MET

    vs15 = _difference(adaptive, _values(records.get("fixed15", {}), "test_return_mean"))
    ready = full["adaptive15"] and full["fixed15"] and vs15["low"] is not None
    vs15["verdict"] = PENDING if not ready else MET if vs15["low"] > 0 else NOT_MET

    time: Dict[str, Any] = {"max_extra": MAX_EXTRA_TIME, "extra": None, "verdict": PENDING}
    if seconds and seconds.get("adaptive15") and seconds.get("fixed5"):
        time["extra"] = float(seconds["adaptive15"]) / float(seconds["fixed5"]) - 1.0
        time["verdict"] = MET if time["extra"] <= MAX_EXTRA_TIME else NOT_MET
    return {"at_least_best_fixed": vs_best, "better_than_fixed15": vs15, "time_per_iteration": time}


def markdown(summary: Dict[str, Any]) -> str:
    """The learning table (one row per arm and seed) and the targets, for docs/adaptive_horizon.md."""
    def n(v: Optional[float], fmt: str = "{:.1f}") -> str:
        return "—" if v is None else fmt.format(v)

    rows = ["| arm | seed | test return (final) | arrivals | test return (selected) | val return (selected) | "
            "effective H |", "|---|---:|---:|---:|---:|---:|---:|"]
    for arm in ARMS:
        for seed, r in summary["arms"][arm]["seeds"].items():
            rows.append(f"| {arm} | {seed} | {n(r['test_return_mean'])} | {n(r['success_rate'], '{:.0%}')} | "
                        f"{n(r['selected_test_return_mean'])} | {n(r['selected_val_return_mean'])} | "
                        f"{n(r['effective_horizon_mean'], '{:.2f}')} |")
    t = summary["targets"]
    b, f, tm = t["at_least_best_fixed"], t["better_than_fixed15"], t["time_per_iteration"]
    lines = ["", f"- adaptive15 − best fixed arm ({b['best_fixed'] or '—'}, by val): {n(b.get('diff'))} "
             f"[{n(b.get('low'))}, {n(b.get('high'))}]: **{b['verdict']}** (target: upper end ≥ 0)",
             f"- adaptive15 − fixed15: {n(f['diff'])} [{n(f['low'])}, {n(f['high'])}]: **{f['verdict']}** "
             "(target: interval above 0)",
             f"- extra time per iteration against fixed H = 5: {n(tm['extra'], '{:+.1%}')}: **{tm['verdict']}** "
             f"(target: ≤ {MAX_EXTRA_TIME:.0%})"]
    return "\n".join(rows + lines) + "\n"


def main(argv: Optional[Sequence[str]] = None) -> int:
    from dreamer_sac.utils.atomic import atomic_write_json, atomic_write_text

    ap = argparse.ArgumentParser(description="Write results/adaptive_horizon/summary.json (and summary.md) from "
                                             "the runs, the signal measurements and the iteration timing.")
    ap.add_argument("--grid", default="results/adaptive_horizon", help="the adaptive_horizon grid's folder "
                    "(cells adaptive15/ and fixed15/)")
    ap.add_argument("--fixed5", default="results/reproduction/compare/dreamer-sac",
                    help="the fixed H = 5 arm: the compare grid's Dreamer-SAC cell")
    ap.add_argument("--signal", nargs="*", default=None, help="benchmarks/signal_error.py JSONs (default: "
                    "GRID/signal_error_seed*.json)")
    ap.add_argument("--timing", default=None, help="a JSON {arm: seconds per iteration} (default: GRID/iteration.json "
                    "if present)")
    ap.add_argument("--out", default=None, help="default: GRID/summary.json")
    args = ap.parse_args(argv)
    grid = Path(args.grid)
    arms = {"adaptive15": arm_runs(grid / "adaptive15"), "fixed15": arm_runs(grid / "fixed15"),
            "fixed5": arm_runs(Path(args.fixed5))}
    records = {arm: {s: run_record(r) for s, r in runs.items()} for arm, runs in arms.items()}
    signal_paths = [Path(p) for p in args.signal] if args.signal is not None else sorted(grid.glob("signal_error_seed*.json"))
    try:
        signal_results = [json.loads(p.read_text(encoding="utf-8")) for p in signal_paths]
    except (OSError, ValueError) as exc:
        ap.error(f"cannot read a signal-error JSON: {exc}")
    timing_path = Path(args.timing) if args.timing else grid / "iteration.json"
    seconds = None
    if timing_path.exists():
        seconds = json.loads(timing_path.read_text(encoding="utf-8")).get("seconds_per_iteration")
    elif args.timing:
        ap.error(f"--timing {timing_path}: no such file")
    summary = summarize(records, signal_results, seconds)
    summary["sources"] = {"grid": grid.as_posix(), "fixed5": Path(args.fixed5).as_posix(),
                          "signal": [p.as_posix() for p in signal_paths]}
    out = Path(args.out) if args.out else grid / "summary.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    text = markdown(summary)
    atomic_write_json(out, summary)
    atomic_write_text(out.with_suffix(".md"), text)
    print(text)
    print(f"wrote {out} and {out.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
