"""Issue-15 benchmark plumbing (benchmarks/iteration.py): ours / SheepRL ratios at equal and at each
side's best precision, and a SheepRL side that cannot run is recorded, not fatal. No torch work,
no SheepRL environment: synthetic numbers and tiny stand-in worker processes."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture(scope="module")
def iteration():
    sys.path.insert(0, str(BENCH))
    try:
        import iteration
    finally:
        sys.path.remove(str(BENCH))
    return iteration


def side(wm, full):
    return {"world_model": {"median": wm}, "full": {"median": full}}


def test_ratios_equal_and_best(iteration):
    entry = {"sides": {"fp32": side(1.0, 1.5), "bf16": side(0.6, 1.0),
                       "sheeprl_fp32": side(2.0, 3.0), "sheeprl_bf16": side(1.5, 2.5)}}
    r = iteration.sheeprl_ratios(entry)
    assert r["ratio_world_model_equal_fp32"] == pytest.approx(0.5)
    assert r["ratio_world_model_equal_bf16"] == pytest.approx(0.4)
    assert r["ratio_world_model_best"] == pytest.approx(0.6 / 1.5)  # our fastest / SheepRL's fastest
    assert r["ratio_world_model_best_sides"] == ["bf16", "sheeprl_bf16"]
    assert r["ratio_full_best"] == pytest.approx(1.0 / 2.5)


def test_ratios_skip_a_sheeprl_side_that_failed(iteration):
    entry = {"sides": {"fp32": side(1.0, 1.5), "bf16": side(0.6, 1.0),
                       "sheeprl_fp32": side(2.0, 3.0), "sheeprl_bf16": {"error": "boom", "info": None}}}
    r = iteration.sheeprl_ratios(entry)
    assert r["ratio_world_model_equal_bf16"] is None
    assert r["ratio_world_model_best"] == pytest.approx(0.6 / 2.0)
    assert r["ratio_world_model_best_sides"] == ["bf16", "sheeprl_fp32"]


OK_WORKER = """
import json, sys
print(json.dumps({"ready": True, "name": "ok"}), flush=True)
for line in sys.stdin:
    cmd = line.split()
    if not cmd or cmd[0] == "quit":
        break
    print(json.dumps({"runs": [{"full": 0.1}] * int(cmd[1])}), flush=True)
"""
BAD_WORKER = "import sys; sys.stderr.write('RuntimeError: no bf16 here\\n'); sys.exit(3)"


@pytest.mark.parametrize("fresh", [False, True])
def test_alternate_records_a_tolerated_failure(iteration, fresh):
    specs = [("ok", [sys.executable, "-c", OK_WORKER], None), ("bad", [sys.executable, "-c", BAD_WORKER], None)]
    errors = {}
    runs, _, infos = iteration.alternate(specs, rounds=2, iters=2, fresh=fresh, pause=0, tolerant={"bad"},
                                         errors=errors)
    assert len(runs["ok"]) == 4 and runs["bad"] == []
    assert "exited (3)" in errors["bad"] and "no bf16 here" in errors["bad"]
    assert infos["ok"]["name"] == "ok"
    with pytest.raises(SystemExit, match="no bf16 here"):  # an intolerant side still ends the run
        iteration.alternate(specs, rounds=1, iters=1, fresh=fresh, pause=0)
