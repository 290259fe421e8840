"""benchmarks/screen.py: the wall minutes per evaluation, minutes-to-200 and issue 12's summary.json,
on hand-written metrics files (hand-computed expectations)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import screen  # noqa: E402


def fake_run(path: Path, seed: int, evals, algo="dreamer-sac"):
    """evals: (step, wall seconds at that step, return, episodes)."""
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"seed": seed, "algo": algo, "preset": "cpu"}))
    lines = []
    for step, wall, ret, episodes in evals:
        lines.append({"step": step - 250, "train/wall_time": wall - 30.0})
        lines.append({"step": step, "train/wall_time": wall})
        lines.append({"step": step, "eval/return_mean": ret, "eval/episodes": episodes, "eval/success_rate": 0.5,
                      "eval/crash_rate": 0.1, "eval/out_of_road_rate": 0.0, "eval/route_completion_mean": 0.9,
                      "eval/avg_speed_kmh": 12.0})
    (path / "metrics.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    return path


def test_minutes_per_eval_and_minutes_to_200(tmp_path):
    run = fake_run(tmp_path / "a", 0, [(2500, 600.0, 150.0, 10), (5000, 1500.0, 210.0, 10), (7500, 2400.0, 190.0, 50)])
    evals = screen.read_evals(run)
    # the wall time logged at the evaluated step, before the evaluation ran
    assert [e["minutes"] for e in evals] == pytest.approx([10.0, 25.0, 40.0])
    assert screen.minutes_to(evals, 200.0) == pytest.approx(25.0)  # the first evaluation at >= 200
    assert screen.minutes_to(evals, 300.0) is None


def test_issue_summary_format(tmp_path):
    runs = [fake_run(tmp_path / f"s{s}", s, [(2500, 600.0, 100.0 + 100 * s, 10), (5000, 1200.0, 250.0, 50)])
            for s in range(3)]
    result = screen.summarise({"dreamer-sac": runs})
    summary = screen.issue_summary(result, 60.0)
    assert list(summary) == ["dreamer-sac"]
    entry = summary["dreamer-sac"]
    assert entry["minutes"] == 60.0 and entry["preset"] == "cpu"
    assert set(entry["seeds"]) == {"0", "1", "2"}
    s0, s1, s2 = (entry["seeds"][k] for k in "012")
    assert s0 == {"test_return_mean": 250.0, "success_rate": 0.5, "route_completion_mean": 0.9,
                  "minutes_to_200": pytest.approx(20.0)}  # reached 200 only at the final evaluation (1200 s)
    assert s1["minutes_to_200"] == pytest.approx(10.0)  # 200 at the first periodic evaluation
    assert s2["minutes_to_200"] == pytest.approx(10.0)


def test_differences_have_no_interval_while_an_arm_has_one_seed(tmp_path):
    """Arm minus the first arm: mean(arm) - mean(first) with diff_ci's interval at two seeds an arm;
    a one-seed arm gives the difference alone (resampling one seed would describe only the other arm)."""
    first = [fake_run(tmp_path / f"a{s}", s, [(5000, 1200.0, ret, 50)]) for s, ret in ((0, 250.0), (1, 270.0))]
    two = [fake_run(tmp_path / f"b{s}", s, [(5000, 1200.0, ret, 50)]) for s, ret in ((0, 200.0), (1, 240.0))]
    one = [fake_run(tmp_path / "c0", 0, [(5000, 1200.0, 300.0, 50)])]
    result = screen.summarise({"a": first, "b": two, "c": one})
    d2, d1 = result["differences"]["b - a"]["return_mean"], result["differences"]["c - a"]["return_mean"]
    assert d2["mean"] == pytest.approx(220.0 - 260.0)
    mean, low, high = screen.diff_ci([250.0, 270.0], [200.0, 240.0], n=4000, seed=0)
    assert (d2["low"], d2["high"]) == (low, high) and -70.0 <= low <= -40.0 <= high <= -10.0  # extreme pairs
    assert d1 == {"mean": pytest.approx(300.0 - 260.0), "low": None, "high": None}
    text = screen.markdown(result, "T", "cmd")
    assert "| c - a | +40.0 (1 seed an arm: no interval) | +0 pp (1 seed an arm: no interval) |" in text
    assert f"| b - a | -40.0 [{low:+.1f}, {high:+.1f}] |" in text
