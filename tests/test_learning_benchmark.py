"""benchmarks/learning.py (issue 12's final measurement) on fake run directories, no simulator, no
subprocess: which runs are skipped, restarted or trained; summary.json's values and minutes-to-200
against hand-computed numbers; the difference of the means.

The fakes are laid out as the real ones: checkpoints written by the real ``save_checkpoint`` (the
trainer's state: ``counters`` with ``wall_time``), evaluations at ``RUN/evals/ckpt_*/eval_test.json``
(what ``dreamer-sac eval CKPT --scenarios test --out RUN/evals/ckpt_*`` writes: ``step`` and a
``summary``), ``train_summary.json`` with the trainer's ``stop_reason``."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import learning  # noqa: E402

from dreamer_sac.training.checkpoint import save_checkpoint  # noqa: E402
from dreamer_sac.utils.rundir import RunDir  # noqa: E402


def eval_summary(ret: float, success: float = 0.0, route: float = 0.5) -> dict:
    return {"episodes": 50.0, "return_mean": ret, "return_std": 10.0, "success_rate": success, "crash_rate": 0.1,
            "out_of_road_rate": 0.0, "collision_per_km": 0.2, "out_of_road_per_km": 0.0, "avg_speed_kmh": 15.0,
            "avg_distance_m": 200.0, "route_completion_mean": route}


def fake_run(path: Path, algo: str, seed: int, ckpts, finished: str = "minutes", evaluate=None) -> Path:
    """ckpts: (step, wall seconds, eval summary or None) in step order; ``evaluate`` (indices) limits
    which checkpoints get an eval_test.json (default: every one with a summary)."""
    run = RunDir(path)
    path.mkdir(parents=True)
    run.config.write_text(json.dumps({"algo": algo, "preset": "cpu", "seed": seed}))
    for i, (step, wall, summary) in enumerate(ckpts):
        ckpt = save_checkpoint(run.checkpoints, step, {}, state={
            "counters": {"step": step, "updates": step // 4, "episodes": 1, "wall_time": wall},
            "config": {"algo": algo, "seed": seed}}, keep=1000, include_rng=False)
        if summary is not None and (evaluate is None or i in evaluate):
            target = RunDir(path / "evals" / ckpt.name)
            target.path.mkdir(parents=True)
            target.eval_json("test").write_text(json.dumps({"path": str(ckpt), "algo": algo, "preset": "cpu",
                                                            "seed": seed, "step": step, "scenarios": "test",
                                                            "summary": summary, "episodes": []}))
    if finished:
        last_step, last_wall = ckpts[-1][0], ckpts[-1][1]
        run.summary.write_text(json.dumps({"stop_reason": finished, "algo": algo, "seed": seed, "preset": "cpu",
                                           "counters": {"step": last_step, "wall_time": last_wall}, "final_eval": {}}))
    return path


def fake_record(run: "learning.Run", minutes: float = 60.0, load=(2.1, 1.9, 1.5)) -> None:
    run.record.write_text(json.dumps({"run": run.name, "minutes": minutes, "alone": True, "commit": "abcdef0123",
                                      "dirty": False, "load_start": list(load), "load_end": [2.0, 2.0, 1.9],
                                      "cpu_per_wall": 1.95, "returncode": 0,
                                      "load_samples": [[60.0, 2.0, 1.8, 1.5], [120.0, 2.1, 1.9, 1.6], [180.0, 2.3, 2.0, 1.6]]}))


def half_way(tmp_path: Path) -> Path:
    """Issue 12's layout, half-way: dreamer-sac seeds 0-2 and sac seeds 0-1 finished, sac seed 2 cut off."""
    o = tmp_path / "final"
    fake_run(o / "dreamer-sac_s0", "dreamer-sac", 0, [(1500, 300.0, eval_summary(50.0)), (3000, 700.0, eval_summary(210.0)),
                                                      (4500, 1500.0, eval_summary(190.0)),
                                                      (5200, 3600.0, eval_summary(280.0, 0.6, 0.9))])
    fake_run(o / "dreamer-sac_s1", "dreamer-sac", 1, [(1500, 320.0, eval_summary(-4.0)), (3000, 800.0, eval_summary(120.0)),
                                                      (4400, 3600.0, eval_summary(205.0, 0.5, 0.8))])
    fake_run(o / "dreamer-sac_s2", "dreamer-sac", 2, [(1500, 310.0, eval_summary(10.0)), (3000, 900.0, eval_summary(150.0)),
                                                      (4300, 3600.5, eval_summary(180.0, 0.2, 0.7))], finished="total_steps")
    # six checkpoints, --max-evals 4: the evenly spaced indices 0, 2, 3, 5 are the evaluated ones
    sac0 = [(1500, 60.0, eval_summary(0.0)), (3000, 120.0, None), (4500, 900.0, eval_summary(220.0)),
            (6000, 1500.0, eval_summary(150.0)), (7500, 2500.0, None), (9100, 3600.0, eval_summary(120.0, 0.1, 0.5))]
    fake_run(o / "sac_s0", "sac", 0, sac0)
    fake_run(o / "sac_s1", "sac", 1, [(1500, 70.0, eval_summary(5.0)), (3000, 3600.0, eval_summary(100.0, 0.0, 0.4))])
    fake_run(o / "sac_s2", "sac", 2, [(1500, 65.0, None)], finished=None)  # killed with the session
    return o


@pytest.fixture
def out(tmp_path):
    return half_way(tmp_path)


def test_runs_are_ordered_seed_by_seed_and_the_old_layout_stays(tmp_path):
    runs = learning.plan_runs(tmp_path, ["dreamer-sac", "sac"], [0, 1])
    assert [r.name for r in runs] == ["dreamer-sac_s0", "sac_s0", "dreamer-sac_s1", "sac_s1"]
    assert runs[2].seed == 1 and runs[2].record == tmp_path / "dreamer-sac_s1.train.json"
    legacy = learning.plan_runs(tmp_path, ["dreamer-sac", "sac"])
    assert [(r.path, r.seed, r.legacy) for r in legacy] == [(tmp_path / "dreamer-sac", 0, True), (tmp_path / "sac", 0, True)]
    assert "--seed" not in learning.train_command(legacy[0], 40.0, 1500, [])  # as before --seeds existed


def test_skip_restart_train_decisions(out):
    (out / "sac_s3").mkdir()  # an unreadable summary is a cut-off run too
    (out / "sac_s3" / "train_summary.json").write_text("{trunc")
    runs = learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2, 3, 4])
    plan = {r.name: (action, why) for r, action, why in learning.training_plan(runs)}
    assert plan["dreamer-sac_s0"] == ("skip", "finished (minutes: 5200 env steps in 60.0 min)")
    assert plan["dreamer-sac_s2"][0] == "skip"  # total_steps is a finished run too
    assert plan["sac_s2"][0] == "restart" and "without train_summary.json" in plan["sac_s2"][1]
    assert plan["sac_s3"][0] == "restart"
    assert plan["dreamer-sac_s3"] == ("train", "not started")
    assert [plan[n][0] for n in ("dreamer-sac_s4", "sac_s4")] == ["train", "train"]
    # --max-runs 2: the first two unfinished runs in training order, the rest later
    limited = [(r.name, a) for r, a, _ in learning.training_plan(runs, max_runs=2) if a != "skip"]
    assert limited == [("sac_s2", "restart"), ("dreamer-sac_s3", "train"), ("sac_s3", "later"),
                       ("dreamer-sac_s4", "later"), ("sac_s4", "later")]
    assert [a for _, a, _ in learning.training_plan(runs, max_runs=0) if a != "skip"] == ["later"] * 5


def test_stop_reason_other_than_the_budget_is_not_finished(tmp_path):
    fake_run(tmp_path / "x", "sac", 0, [(1500, 60.0, None)], finished="crashed")
    assert learning.train_state(tmp_path / "x")[0] == "cut"


def test_train_command_overrides(tmp_path):
    run = learning.plan_runs(tmp_path, ["dreamer-sac", "sac"], [2])[0]
    algo_sets = learning.parse_algo_sets(["dreamer-sac:train.train_ratio=0.5", "dreamer-sac:dreamer_sac.horizon=10"],
                                         ["dreamer-sac", "sac"])
    assert algo_sets == {"dreamer-sac": ["train.train_ratio=0.5", "dreamer_sac.horizon=10"], "sac": []}
    cmd = learning.train_command(run, 60.0, 1500, ["env.traffic_density=0.1", *algo_sets["dreamer-sac"]])
    assert cmd[cmd.index("--seed") + 1] == "2" and "--overwrite" in cmd
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / "dreamer-sac_s2")
    sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    assert sets[-3:] == ["env.traffic_density=0.1", "train.train_ratio=0.5", "dreamer_sac.horizon=10"]
    for bad in (["ppo:x=1"], ["dreamer-sac=x"], ["sac:novalue"]):
        with pytest.raises(SystemExit):
            learning.parse_algo_sets(bad, ["dreamer-sac", "sac"])


def test_evaluation_jobs_only_missing_spaced_checkpoints(out):
    runs = {r.name: r for r in learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2])}
    sac0 = learning.checkpoints(out / "sac_s0")
    assert [c.name for c in learning.chosen_checkpoints(out / "sac_s0", 4)] == [sac0[i].name for i in (0, 2, 3, 5)]
    assert learning.evaluation_jobs([runs["sac_s0"]], 4, 50) == []  # all chosen ones evaluated already
    jobs = learning.evaluation_jobs([runs["sac_s0"]], 6, 50)  # now every checkpoint is chosen: 1 and 4 are missing
    assert [t for _, t in jobs] == [out / "sac_s0" / "evals" / sac0[i].name for i in (1, 4)]
    cmd = jobs[0][0]
    assert cmd[cmd.index("eval") + 1] == str(sac0[1]) and cmd[cmd.index("--episodes") + 1] == "50"


def test_summary_json_and_minutes_to_200(out):
    runs = learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2])
    result = {"minutes": 60.0, **learning.collect(runs, 4)}
    summary = learning.summary_json(result, 60.0)
    assert summary == {
        "dreamer-sac": {"minutes": 60.0, "preset": "cpu", "seeds": {
            # the last checkpoint's evaluation; minutes: wall_time of the first checkpoint at >= 200
            "0": {"test_return_mean": 280.0, "success_rate": 0.6, "route_completion_mean": 0.9,
                  "minutes_to_200": pytest.approx(700.0 / 60)},  # 210 at 3,000 steps (the later 190 does not matter)
            "1": {"test_return_mean": 205.0, "success_rate": 0.5, "route_completion_mean": 0.8,
                  "minutes_to_200": pytest.approx(60.0)},  # only the last checkpoint reached it
            "2": {"test_return_mean": 180.0, "success_rate": 0.2, "route_completion_mean": 0.7, "minutes_to_200": None}}},
        "sac": {"minutes": 60.0, "preset": "cpu", "seeds": {  # seed 2 was cut off: not in the summary
            "0": {"test_return_mean": 120.0, "success_rate": 0.1, "route_completion_mean": 0.5,
                  "minutes_to_200": pytest.approx(15.0)},  # 220 at 4,500 steps, 900 s
            "1": {"test_return_mean": 100.0, "success_rate": 0.0, "route_completion_mean": 0.4, "minutes_to_200": None}}},
    }
    s0 = result["algos"]["dreamer-sac"]["seeds"]["0"]
    assert [(p["step"], p["updates"]) for p in s0["points"]] == [(1500, 375), (3000, 750), (4500, 1125), (5200, 1300)]
    assert result["algos"]["sac"]["seeds"]["2"]["state"] == "cut" and result["algos"]["sac"]["seeds"]["2"]["final"] is None


def test_last_checkpoint_not_evaluated_gives_no_final(tmp_path):
    fake_run(tmp_path / "sac_s0", "sac", 0, [(1500, 60.0, eval_summary(250.0)), (3000, 3600.0, eval_summary(1.0))],
             evaluate=[0])
    entry = learning.collect_run(learning.plan_runs(tmp_path, ["sac"], [0])[0], 4)
    assert entry["final"] is None and entry["evaluated"] == 1 and entry["to_evaluate"] == 2
    assert entry["minutes_to_200"] == pytest.approx(1.0)


def test_means_and_difference_of_the_means(out):
    result = learning.collect(learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2]), 4)
    m = result["means"]["dreamer-sac"]["return_mean"]
    assert m["mean"] == pytest.approx((280.0 + 205.0 + 180.0) / 3) and m["n"] == 3
    assert m["low"] <= m["mean"] <= m["high"]
    assert result["means"]["sac"]["return_mean"]["mean"] == pytest.approx(110.0)
    d = result["differences"]["dreamer-sac - sac"]
    # seeds present on both sides only (0 and 1): (280 + 205) / 2 - (120 + 100) / 2
    assert d["return_mean"]["mean"] == pytest.approx(132.5) and d["return_mean"]["seeds"] == ["0", "1"]
    assert d["return_mean"]["low"] <= 132.5 <= d["return_mean"]["high"]
    assert d["success_rate"]["mean"] == pytest.approx(0.55 - 0.05)
    assert d["route_completion_mean"]["mean"] == pytest.approx(0.85 - 0.45)
    # the same numbers as screen.diff_ci gives on the hand-listed values
    assert d["return_mean"]["low"] == pytest.approx(learning.screen.diff_ci(np.array([120.0, 100.0]),
                                                                            np.array([280.0, 205.0]))[1])


def test_budget_of_finished_runs_is_checked(out):
    runs = learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2])
    fake_record(runs[0], minutes=40.0)
    plan = learning.training_plan(runs)
    learning.check_budgets(plan, 40.0)
    with pytest.raises(SystemExit, match="--minutes 40"):
        learning.check_budgets(plan, 60.0)


def test_write_results(out):
    runs = learning.plan_runs(out, ["dreamer-sac", "sac"], [0, 1, 2])
    fake_record(runs[0])
    result = {"minutes": 60.0, "preset": "cpu", "episodes": 50, "max_evals": 4, "machine": "test machine",
              **learning.collect(runs, 4)}
    copy = out / "copy_summary.json"
    learning.write_results(result, out, copy)
    assert json.loads((out / "summary.json").read_text()) == json.loads(copy.read_text())
    assert json.loads((out / "learning.json").read_text())["algos"]["dreamer-sac"]["seeds"]["0"]["training"]["commit"] \
        == "abcdef0123"
    md = (out / "summary.md").read_text()
    assert "| dreamer-sac | 0 | 5,200 | 1,300 | 60.0 | 280.0 ± 10.0 | 60% | 10% | 90% | 11.7 | alone | 2.10 → 2.00 (2.10) | 1.95 | abcdef0 |" in md
    assert "| dreamer-sac - sac | 0, 1 | +132.5 [" in md
    assert "| sac | 2 | | | | (cut off: sac_s2/ exists without train_summary.json)" in md
    assert (out / "learning.png").stat().st_size > 0


def test_one_invocation_per_output_folder(tmp_path):
    lock = learning.take_lock(tmp_path)
    with pytest.raises(SystemExit, match="another learning.py"):
        learning.take_lock(tmp_path)  # this process holds it and is alive
    lock.write_text("999999999 2026-01-01T00:00:00Z\n")  # a lock left by a process that is gone
    assert learning.take_lock(tmp_path) == lock and lock.read_text().split()[0] == str(os.getpid())
