"""The adaptive horizon's summary (results/adaptive_horizon/plan.md's rules) on hand-made run folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dreamer_sac.experiments import adaptive_summary as A
from dreamer_sac.experiments.stats import diff_ci


def _run(root: Path, cell: str, seed: int, test: float, val: float, horizon_mode: str = "fixed", horizon: int = 5,
         effective=None) -> Path:
    d = root / cell / f"seed{seed}"
    d.mkdir(parents=True)
    cfg = {"algo": "dreamer-sac", "preset": "cpu", "seed": seed,
           "dreamer_sac": {"horizon": horizon, "horizon_mode": horizon_mode, "max_horizon": 15}}
    (d / "config.json").write_text(json.dumps(cfg))
    (d / "train_summary.json").write_text(json.dumps({"counters": {"step": 40000}, "best_val": {"return_mean": val}}))
    (d / "eval_test.json").write_text(json.dumps({"summary": {"return_mean": test, "success_rate": test / 400}}))
    (d / "eval_test_best.json").write_text(json.dumps({"summary": {"return_mean": test - 1, "success_rate": 0.5}}))
    lines = [{"step": s, "train/imagine/effective_horizon_mean": e} for s, e in zip((1000, 2000), effective or ())]
    (d / "metrics.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    return d


def test_run_record_reads_final_selected_val_and_effective_horizon(tmp_path):
    r = A.run_record(A.arm_runs(_run(tmp_path, "adaptive15", 10, 300.0, 250.0, "adaptive", effective=(4.0, 6.0)).parent)[10])
    assert r == {"test_return_mean": 300.0, "success_rate": 0.75, "selected_test_return_mean": 299.0,
                 "selected_val_return_mean": 250.0, "effective_horizon_mean": 5.0, "env_steps": 40000}
    fixed = A.run_record(A.arm_runs(_run(tmp_path, "fixed15", 10, 200.0, 150.0, horizon=15).parent)[10])
    assert fixed["effective_horizon_mean"] == 15.0  # a fixed run's H
    # a run without train_summary.json (not finished) is not an arm's run
    (tmp_path / "fixed15" / "seed10" / "train_summary.json").unlink()
    assert A.arm_runs(tmp_path / "fixed15") == {}


def _records(**arms):
    return {arm: {s: {"test_return_mean": t, "selected_val_return_mean": v, "success_rate": None,
                      "selected_test_return_mean": None, "effective_horizon_mean": None}
                  for s, (t, v) in zip((10, 11, 12), vals)} for arm, vals in arms.items()}


def test_targets_follow_the_plan_best_fixed_by_val_intervals_by_diff_ci():
    adaptive = [(300.0, 0), (310.0, 0), (290.0, 0)]
    fixed5 = [(305.0, 280.0), (295.0, 270.0), (300.0, 290.0)]  # val mean 280
    fixed15 = [(200.0, 285.0), (220.0, 285.0), (210.0, 285.0)]  # val mean 285: best fixed by val, not by test
    s = A.summarize(_records(adaptive15=adaptive, fixed5=fixed5, fixed15=fixed15),
                    seconds_per_iteration={"adaptive15": 0.44, "fixed5": 0.40})
    t = s["targets"]
    assert t["at_least_best_fixed"]["best_fixed"] == "fixed15"
    d, lo, hi = diff_ci(np.array([200.0, 220.0, 210.0]), np.array([300.0, 310.0, 290.0]), n=10_000, seed=0)
    assert (t["at_least_best_fixed"]["diff"], t["at_least_best_fixed"]["low"], t["at_least_best_fixed"]["high"]) == (d, lo, hi)
    assert d == pytest.approx(90.0) and t["at_least_best_fixed"]["verdict"] == "met"
    assert t["better_than_fixed15"]["verdict"] == "met" and t["better_than_fixed15"]["low"] > 0
    assert t["time_per_iteration"]["extra"] == pytest.approx(0.10) and t["time_per_iteration"]["verdict"] == "met"
    assert s["arms"]["fixed5"]["test_return_mean"] == pytest.approx(300.0)
    assert set(s["arms"]["adaptive15"]["seeds"]) == {"10", "11", "12"}

    # adaptive clearly worse than the best fixed arm, 20% slower
    worse = [(100.0, 0), (110.0, 0), (90.0, 0)]
    t = A.summarize(_records(adaptive15=worse, fixed5=fixed5, fixed15=fixed15),
                    seconds_per_iteration={"adaptive15": 0.48, "fixed5": 0.40})["targets"]
    assert t["better_than_fixed15"]["verdict"] == "not met" and t["better_than_fixed15"]["high"] < 0
    assert t["time_per_iteration"]["verdict"] == "not met"


def test_targets_are_pending_until_every_arm_has_three_seeds():
    s = A.summarize(_records(fixed5=[(300.0, 280.0), (290.0, 270.0)]))
    t = s["targets"]
    assert t["at_least_best_fixed"]["best_fixed"] == "fixed5" and t["at_least_best_fixed"]["diff"] is None
    assert {v["verdict"] for v in t.values()} == {"pending"}
    assert s["arms"]["adaptive15"]["seeds"] == {} and s["signal_error_rank_correlation"] == {}


def test_choose_signal_takes_the_best_mean_rho_and_the_cheaper_one_within_the_tie():
    def run(**rho):
        return {"signal_error_rank_correlation": rho}

    runs = [run(entropy=0.10, disagreement=0.30, kl_head=0.20), run(entropy=0.12, disagreement=0.28, kl_head=0.25)]
    c = A.choose_signal(runs)
    assert c["signal"] == "disagreement" and c["mean_rho"]["kl_head"] == pytest.approx(0.225)
    assert c["positive_in_every_run"] and c["runs"] == 2
    # kl_head within 0.02 of disagreement: the cheaper one
    close = [run(entropy=0.1, disagreement=0.30, kl_head=0.29), run(entropy=0.1, disagreement=0.30, kl_head=0.30)]
    assert A.choose_signal(close)["signal"] == "kl_head"
    # a signal missing in one run does not compete; a negative best is flagged
    neg = [run(entropy=-0.1, kl_head=None), run(entropy=0.05, kl_head=0.4)]
    c = A.choose_signal(neg)
    assert c["signal"] == "entropy" and not c["positive_in_every_run"]
    with pytest.raises(ValueError, match="every run"):
        A.choose_signal([])


def test_summary_carries_the_signal_measurement_and_its_choice():
    runs = [{"run_seed": 10, "signal_error_rank_correlation": {"entropy": 0.10, "kl_head": 0.30, "disagreement": 0.31}},
            {"run_seed": 11, "signal_error_rank_correlation": {"entropy": 0.20, "kl_head": 0.30, "disagreement": 0.30}}]
    s = A.summarize({}, signal_results=runs)
    assert s["signal_error_rank_correlation"] == pytest.approx({"entropy": 0.15, "kl_head": 0.30, "disagreement": 0.305})
    assert s["signal"]["signal"] == "kl_head"  # within 0.02 of disagreement: the cheaper
    assert s["signal_error_rank_correlation_per_run"]["11"]["entropy"] == 0.20


def test_main_writes_summary_json_and_markdown(tmp_path):
    grid, compare = tmp_path / "adaptive_horizon", tmp_path / "compare" / "dreamer-sac"
    for seed, (t, v) in zip((10, 11), ((300.0, 280.0), (280.0, 260.0))):
        _run(compare.parent, "dreamer-sac", seed, t, v)
    _run(grid, "adaptive15", 10, 310.0, 270.0, "adaptive", effective=(3.0, 5.0))
    (grid / "signal_error_seed10.json").write_text(json.dumps({"run_seed": 10, "signal_error_rank_correlation": {"entropy": 0.2}}))
    assert A.main(["--grid", str(grid), "--fixed5", str(compare)]) == 0
    s = json.loads((grid / "summary.json").read_text())
    assert s["arms"]["fixed5"]["seeds"]["11"]["test_return_mean"] == 280.0
    assert s["arms"]["adaptive15"]["seeds"]["10"]["effective_horizon_mean"] == 4.0
    assert s["signal"]["signal"] == "entropy" and s["seconds_per_iteration"] == {}
    md = (grid / "summary.md").read_text()
    assert "| adaptive15 | 10 | 310.0 |" in md and "**pending**" in md
    with pytest.raises(SystemExit):
        A.main(["--grid", str(grid), "--fixed5", str(compare), "--timing", str(tmp_path / "missing.json")])
