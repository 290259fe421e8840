"""benchmarks/learning.py (issue 12's final measurement), no simulator, no subprocess: which runs
are skipped, evaluated, restarted or trained; the per-run files (``OUT/<run>.train.json``,
``OUT/<run>.evals.json``) the summaries are built from, without the run directories (a fresh clone
has only the committed files); summary.json's values and minutes-to-200 against hand-computed
numbers; the difference of the means; each run evaluated right after its training, before the next.

Fake run directories are laid out as the real ones: checkpoints written by the real
``save_checkpoint`` (the trainer's state: ``counters`` with ``wall_time``), evaluations at
``RUN/evals/ckpt_*/eval_test.json`` (what ``dreamer-sac eval CKPT --scenarios test --out
RUN/evals/ckpt_*`` writes: ``step`` and a ``summary``), ``train_summary.json`` with the trainer's
``stop_reason``. Fake ``.evals.json`` files are checked against what ``build_evals`` writes from
such a directory."""

from __future__ import annotations

import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import learning  # noqa: E402

from dreamer_sac.training.checkpoint import save_checkpoint  # noqa: E402
from dreamer_sac.utils.rundir import RunDir  # noqa: E402

ALGOS = ["dreamer-sac", "sac"]


def eval_summary(ret: float, success: float = 0.0, route: float = 0.5) -> dict:
    return {"episodes": 50.0, "return_mean": ret, "return_std": 10.0, "success_rate": success, "crash_rate": 0.1,
            "out_of_road_rate": 0.0, "collision_per_km": 0.2, "out_of_road_per_km": 0.0, "avg_speed_kmh": 15.0,
            "avg_distance_m": 200.0, "route_completion_mean": route}


def fake_run(path: Path, algo: str, seed: int, ckpts, finished: str = "minutes", evaluate=None) -> Path:
    """A run directory. ckpts: (step, wall seconds, eval summary or None) in step order; ``evaluate``
    (indices) limits which checkpoints get an eval_test.json (default: every one with a summary)."""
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


def point(step: int, wall: float, summary: dict) -> dict:
    """One evaluated checkpoint as ``.evals.json`` holds it (updates = step // 4, as in fake_run)."""
    return {"checkpoint": f"ckpt_{step:09d}", "step": step, "wall_time_s": wall, "minutes": wall / 60.0,
            "updates": step // 4, "episodes": summary["episodes"], **{k: summary[k] for k in learning.POINT_KEYS}}


def fake_evals(run: "learning.Run", points, stop_reason: str = "minutes", complete: bool = True,
               chosen=None, episodes: int = 50, evaluation=None) -> None:
    """``OUT/<run>.evals.json`` by hand. points: (step, wall seconds, eval summary)."""
    pts = [point(*p) for p in points]
    last = pts[-1]
    learning.atomic_write_json(run.evals, {
        "run": run.name, "algo": run.algo, "seed": run.seed, "preset": "cpu", "stop_reason": stop_reason,
        "counters": {"step": last["step"], "wall_time": last["wall_time_s"], "updates": last["updates"], "episodes": 1},
        "checkpoints": len(pts), "max_evals": 4, "episodes": episodes,
        "chosen": chosen if chosen is not None else [p["checkpoint"] for p in pts], "complete": complete,
        "points": pts, "time_per_phase_s": {"world_model": 0.5}, "evaluation": evaluation})


def fake_record(run: "learning.Run", minutes: float = 60.0, load=(2.1, 1.9, 1.5), returncode: int = 0) -> None:
    run.record.write_text(json.dumps({"run": run.name, "minutes": minutes, "alone": True, "commit": "abcdef0123",
                                      "dirty": False, "load_start": list(load), "load_end": [2.0, 2.0, 1.9],
                                      "cpu_per_wall": 1.95, "returncode": returncode,
                                      "load_samples": [[60.0, 2.0, 1.8, 1.5], [120.0, 2.1, 1.9, 1.6], [180.0, 2.3, 2.0, 1.6]]}))


# sac seed 0: six checkpoints, --max-evals 4: the evenly spaced indices 0, 2, 3, 5 are the evaluated ones
SAC0 = [(1500, 60.0, eval_summary(0.0)), (3000, 120.0, None), (4500, 900.0, eval_summary(220.0)),
        (6000, 1500.0, eval_summary(150.0)), (7500, 2500.0, None), (9100, 3600.0, eval_summary(120.0, 0.1, 0.5))]
FINISHED = {  # run name -> (stop reason, evaluated points)
    "dreamer-sac_s0": ("minutes", [(1500, 300.0, eval_summary(50.0)), (3000, 700.0, eval_summary(210.0)),
                                   (4500, 1500.0, eval_summary(190.0)), (5200, 3600.0, eval_summary(280.0, 0.6, 0.9))]),
    "sac_s0": ("minutes", [p for p in SAC0 if p[2] is not None]),
    "dreamer-sac_s1": ("minutes", [(1500, 320.0, eval_summary(-4.0)), (3000, 800.0, eval_summary(120.0)),
                                   (4400, 3600.0, eval_summary(205.0, 0.5, 0.8))]),
    "sac_s1": ("minutes", [(1500, 70.0, eval_summary(5.0)), (3000, 3600.0, eval_summary(100.0, 0.0, 0.4))]),
    "dreamer-sac_s2": ("total_steps", [(1500, 310.0, eval_summary(10.0)), (3000, 900.0, eval_summary(150.0)),
                                       (4300, 3600.5, eval_summary(180.0, 0.2, 0.7))]),
}


def committed(tmp_path: Path) -> Path:
    """What a fresh clone has after earlier sessions: the per-run files of five finished runs
    (dreamer-sac seeds 0-2, sac seeds 0-1), no run directory; sac seed 2 not trained yet."""
    o = tmp_path / "final"
    o.mkdir()
    for run in learning.plan_runs(o, ALGOS, [0, 1, 2]):
        if run.name in FINISHED:
            reason, points = FINISHED[run.name]
            fake_evals(run, points, stop_reason=reason)
            fake_record(run)
    return o


@pytest.fixture
def out(tmp_path):
    return committed(tmp_path)


def runs_of(out: Path, seeds=(0, 1, 2)):
    return learning.plan_runs(out, ALGOS, list(seeds))


def test_runs_are_ordered_seed_by_seed_and_the_old_layout_stays(tmp_path):
    runs = learning.plan_runs(tmp_path, ALGOS, [0, 1])
    assert [r.name for r in runs] == ["dreamer-sac_s0", "sac_s0", "dreamer-sac_s1", "sac_s1"]
    assert runs[2].seed == 1 and runs[2].record == tmp_path / "dreamer-sac_s1.train.json"
    assert runs[2].evals == tmp_path / "dreamer-sac_s1.evals.json"
    legacy = learning.plan_runs(tmp_path, ALGOS)
    assert [(r.path, r.seed, r.legacy) for r in legacy] == [(tmp_path / "dreamer-sac", 0, True), (tmp_path / "sac", 0, True)]
    assert "--seed" not in learning.train_command(legacy[0], 40.0, 1500, [])  # as before --seeds existed


def test_finished_runs_are_skipped_by_their_files_alone(out):
    plan = {r.name: (action, why) for r, action, why in learning.training_plan(runs_of(out))}
    assert plan["dreamer-sac_s0"] == ("skip", "finished (minutes: 5200 env steps in 60.0 min; 4 checkpoints evaluated)")
    assert plan["dreamer-sac_s2"][0] == "skip"  # total_steps is a finished run too
    assert all(not r.path.exists() for r in runs_of(out))  # no run directory needed
    assert plan["sac_s2"] == ("train", "not started")


def test_skip_evaluate_restart_train_decisions(out):
    runs = {r.name: r for r in runs_of(out, [0, 1, 2, 3, 4, 5])}
    # a finished directory without .evals.json (trained with --train-only, or the evaluation was cut off)
    fake_run(runs["sac_s2"].path, "sac", 2, [(1500, 65.0, None), (3000, 3600.0, None)])
    fake_record(runs["sac_s2"])
    # the same with an incomplete .evals.json (the last checkpoint not evaluated)
    fake_run(runs["dreamer-sac_s3"].path, "dreamer-sac", 3, [(1500, 65.0, None), (3000, 3600.0, None)])
    fake_evals(runs["dreamer-sac_s3"], [(1500, 65.0, eval_summary(1.0))], complete=False,
               chosen=["ckpt_000001500", "ckpt_000003000"])
    fake_run(runs["sac_s3"].path, "sac", 3, [(1500, 65.0, None)], finished=None)  # killed with the session
    (runs["dreamer-sac_s4"].path).mkdir()  # an unreadable summary is a cut-off run too
    (runs["dreamer-sac_s4"].path / "train_summary.json").write_text("{trunc")
    # files of a finished run without its training record, directory gone: trained again
    fake_evals(runs["sac_s4"], FINISHED["sac_s1"][1])
    # a failed training's record beside complete evaluations, directory gone: trained again
    fake_evals(runs["dreamer-sac_s5"], FINISHED["sac_s1"][1])
    fake_record(runs["dreamer-sac_s5"], returncode=1)
    plan = {r.name: (action, why) for r, action, why in learning.training_plan(list(runs.values()))}
    assert plan["sac_s2"] == ("evaluate", "finished (minutes: 3000 env steps in 60.0 min); no sac_s2.evals.json")
    assert plan["dreamer-sac_s3"] == ("evaluate", "finished (minutes: 3000 env steps in 60.0 min); dreamer-sac_s3.evals.json: "
                                                  "1 of 2 checkpoints evaluated, not the last")
    assert plan["sac_s3"][0] == "restart" and "without train_summary.json" in plan["sac_s3"][1]
    assert plan["dreamer-sac_s4"][0] == "restart"
    assert plan["sac_s4"] == ("train", "not started (sac_s4.evals.json without sac_s4.train.json)")
    assert plan["dreamer-sac_s5"] == ("train", "not started (dreamer-sac_s5.train.json has returncode 1)")
    assert plan["sac_s5"] == ("train", "not started")
    # --max-runs 2: the first two trainings in training order, the rest later; evaluations do not count
    limited = [(r.name, a) for r, a, _ in learning.training_plan(list(runs.values()), max_runs=2) if a != "skip"]
    assert limited == [("sac_s2", "evaluate"), ("dreamer-sac_s3", "evaluate"), ("sac_s3", "restart"),
                       ("dreamer-sac_s4", "restart"), ("sac_s4", "later"), ("dreamer-sac_s5", "later"),
                       ("sac_s5", "later")]
    assert [a for _, a, _ in learning.training_plan(list(runs.values()), max_runs=0) if a not in ("skip", "evaluate")] \
        == ["later"] * 5


def test_stop_reason_other_than_the_budget_is_not_finished(tmp_path):
    fake_run(tmp_path / "x", "sac", 0, [(1500, 60.0, None)], finished="crashed")
    assert learning.train_state(tmp_path / "x")[0] == "cut"
    run = learning.Run("sac", 0, tmp_path / "y")
    fake_evals(run, [(1500, 60.0, eval_summary(1.0))], stop_reason="crashed")
    fake_record(run)
    assert learning.files_state(run) == (False, "y.evals.json has stop_reason 'crashed'")


def test_train_command_overrides(tmp_path):
    run = learning.plan_runs(tmp_path, ALGOS, [2])[0]
    algo_sets = learning.parse_algo_sets(["dreamer-sac:train.train_ratio=0.5", "dreamer-sac:dreamer_sac.horizon=10"],
                                         ALGOS)
    assert algo_sets == {"dreamer-sac": ["train.train_ratio=0.5", "dreamer_sac.horizon=10"], "sac": []}
    cmd = learning.train_command(run, 60.0, 1500, ["env.traffic_density=0.1", *algo_sets["dreamer-sac"]])
    assert cmd[cmd.index("--seed") + 1] == "2" and "--overwrite" in cmd
    assert cmd[cmd.index("--out") + 1] == str(tmp_path / "dreamer-sac_s2")
    sets = [cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"]
    assert sets[-3:] == ["env.traffic_density=0.1", "train.train_ratio=0.5", "dreamer_sac.horizon=10"]
    for bad in (["ppo:x=1"], ["dreamer-sac=x"], ["sac:novalue"]):
        with pytest.raises(SystemExit):
            learning.parse_algo_sets(bad, ALGOS)
    # a reference arm never trains here: a setting for it is an error, not silently dropped
    with pytest.raises(SystemExit, match="reference arm"):
        learning.parse_algo_sets(["sac:train.train_ratio=0.5"], ALGOS, reference={"sac": tmp_path})
    assert learning.parse_algo_sets(["dreamer-sac:x=1"], ALGOS, reference={"sac": tmp_path})["sac"] == []


def test_evaluation_jobs_only_missing_spaced_checkpoints(tmp_path):
    run = learning.plan_runs(tmp_path, ALGOS, [0])[1]
    fake_run(run.path, "sac", 0, SAC0)
    sac0 = learning.checkpoints(run.path)
    assert [c.name for c in learning.chosen_checkpoints(run.path, 4)] == [sac0[i].name for i in (0, 2, 3, 5)]
    assert learning.evaluation_jobs([run], 4, 50) == []  # all chosen ones evaluated already
    jobs = learning.evaluation_jobs([run], 6, 50)  # now every checkpoint is chosen: 1 and 4 are missing
    assert [t for _, t in jobs] == [run.path / "evals" / sac0[i].name for i in (1, 4)]
    cmd = jobs[0][0]
    assert cmd[cmd.index("eval") + 1] == str(sac0[1]) and cmd[cmd.index("--episodes") + 1] == "50"
    assert cmd[cmd.index("--threads") + 1] == "1"  # two evaluations at once: one torch thread each


def test_evals_file_from_a_run_directory_then_the_directory_is_not_needed(tmp_path):
    run = learning.plan_runs(tmp_path, ALGOS, [0])[1]
    fake_run(run.path, "sac", 0, SAC0)
    doc = learning.build_evals(run, 4, 50)
    # the hand-written fakes of the other tests have exactly this format
    assert doc["points"] == [point(*p) for p in FINISHED["sac_s0"][1]]
    assert doc["chosen"] == ["ckpt_000001500", "ckpt_000004500", "ckpt_000006000", "ckpt_000009100"]
    assert (doc["complete"], doc["checkpoints"], doc["stop_reason"], doc["preset"]) == (True, 6, "minutes", "cpu")
    assert doc["counters"] == {"step": 9100, "wall_time": 3600.0, "updates": None, "episodes": None}
    written = learning.evaluate_run(run, 4, 50)  # nothing left to evaluate: no subprocess
    assert json.loads(run.evals.read_text())["points"] == doc["points"] and written["evaluation"]["jobs"] == 0
    fake_record(run)
    shutil.rmtree(run.path)  # the next session's machine: only the committed files
    assert learning.training_plan([run])[0][1] == "skip"
    entry = learning.collect_run(run)
    assert entry["state"] == "done" and entry["final"]["return_mean"] == 120.0
    assert entry["minutes_to_200"] == pytest.approx(15.0)  # 220 at 4,500 steps, 900 s
    # the last checkpoint not evaluated: not complete
    other = learning.plan_runs(tmp_path, ALGOS, [1])[1]
    fake_run(other.path, "sac", 1, [(1500, 60.0, eval_summary(250.0)), (3000, 3600.0, eval_summary(1.0))], evaluate=[0])
    doc = learning.build_evals(other, 4, 50)
    assert not doc["complete"] and [p["step"] for p in doc["points"]] == [1500]


def test_summary_json_and_minutes_to_200(out):
    result = {"minutes": 60.0, **learning.collect(runs_of(out))}
    summary = learning.summary_json(result, 60.0)
    assert summary == {
        "dreamer-sac": {"minutes": 60.0, "preset": "cpu", "seeds": {
            # the last checkpoint's evaluation; minutes: wall_time of the first checkpoint at >= 200
            "0": {"test_return_mean": 280.0, "success_rate": 0.6, "route_completion_mean": 0.9,
                  "minutes_to_200": pytest.approx(700.0 / 60)},  # 210 at 3,000 steps (the later 190 does not matter)
            "1": {"test_return_mean": 205.0, "success_rate": 0.5, "route_completion_mean": 0.8,
                  "minutes_to_200": pytest.approx(60.0)},  # only the last checkpoint reached it
            "2": {"test_return_mean": 180.0, "success_rate": 0.2, "route_completion_mean": 0.7, "minutes_to_200": None}}},
        "sac": {"minutes": 60.0, "preset": "cpu", "seeds": {  # seed 2 not trained yet: not in the summary
            "0": {"test_return_mean": 120.0, "success_rate": 0.1, "route_completion_mean": 0.5,
                  "minutes_to_200": pytest.approx(15.0)},  # 220 at 4,500 steps, 900 s
            "1": {"test_return_mean": 100.0, "success_rate": 0.0, "route_completion_mean": 0.4, "minutes_to_200": None}}},
    }
    s0 = result["algos"]["dreamer-sac"]["seeds"]["0"]
    assert [(p["step"], p["updates"]) for p in s0["points"]] == [(1500, 375), (3000, 750), (4500, 1125), (5200, 1300)]
    assert s0["time_per_phase_s"] == {"world_model": 0.5} and s0["training"]["commit"] == "abcdef0123"
    assert result["algos"]["sac"]["seeds"]["2"]["state"] == "new" and result["algos"]["sac"]["seeds"]["2"]["final"] is None
    assert result["runs"] == 6 and result["missing"] == {"sac_s2": "not trained yet"}


def test_last_checkpoint_not_evaluated_gives_no_final(tmp_path):
    run = learning.plan_runs(tmp_path, ["sac"], [0])[0]
    fake_evals(run, [(1500, 60.0, eval_summary(250.0))], complete=False, chosen=["ckpt_000001500", "ckpt_000003000"])
    fake_record(run)
    result = learning.collect([run])
    entry = result["algos"]["sac"]["seeds"]["0"]
    assert entry["final"] is None and entry["evaluated"] == 1 and entry["to_evaluate"] == 2
    assert entry["minutes_to_200"] == pytest.approx(1.0)
    assert result["missing"] == {"sac_s0": "evaluated 1 of 2 checkpoints, not the last"}


def test_means_and_difference_of_the_means(out):
    result = learning.collect(runs_of(out))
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
    runs = runs_of(out)
    learning.check_budgets(learning.training_plan(runs), 60.0, 50)
    fake_record(runs[0], minutes=40.0)
    plan = learning.training_plan(runs[:1])
    learning.check_budgets(plan, 40.0, 50)
    with pytest.raises(SystemExit, match="dreamer-sac_s0 was trained with --minutes 40"):
        learning.check_budgets(learning.training_plan(runs), 60.0, 50)
    fake_record(runs[0])
    fake_evals(runs[1], FINISHED["sac_s0"][1], episodes=20)
    with pytest.raises(SystemExit, match="sac_s0.evals.json was evaluated with --episodes 20"):
        learning.check_budgets(learning.training_plan(runs), 60.0, 50)


def test_write_results_partial(out):
    runs = runs_of(out)
    fake_evals(runs[0], FINISHED["dreamer-sac_s0"][1], evaluation={"seconds": 930.0, "jobs": 4})
    result = {"minutes": 60.0, "preset": "cpu", "episodes": 50, "max_evals": 4, "machine": "test machine",
              **learning.collect(runs)}
    copy = out / "copy_summary.json"
    learning.write_results(result, out, copy)
    assert json.loads((out / "summary.json").read_text()) == json.loads(copy.read_text())
    assert json.loads((out / "learning.json").read_text())["algos"]["dreamer-sac"]["seeds"]["0"]["training"]["commit"] \
        == "abcdef0123"
    md = (out / "summary.md").read_text()
    assert "**Partial: 5 of 6 runs evaluated; missing: sac_s2 (not trained yet).**" in md
    assert "| dreamer-sac | 0 | 5,200 | 1,300 | 60.0 | 280.0 ± 10.0 | 60% | 10% | 90% | 11.7 | alone | 2.10 → 2.00 (2.10) | 1.95 | abcdef0 |" in md
    assert "| dreamer-sac - sac | 0, 1 | +132.5 [" in md
    assert "| sac | 2 | | | | (not trained yet) | | | | | (no record) |" in md
    assert "at 60.0 min | 15.5 (4 checkpoints) |" in md  # dreamer-sac_s0's evaluation: 930 s
    assert (out / "learning.png").stat().st_size > 0


class FakeMachine:
    """train_batch and evaluate without subprocesses: a training writes a finished run directory
    (two checkpoints, 60 min) and its record; an evaluation writes eval_test.json (return = step / 10).
    ``events`` lists what happened in order, with the summary.md written after each step."""

    def __init__(self, monkeypatch, out: Path):
        self.events, self.out = [], out
        monkeypatch.setattr(learning, "train_batch", self.train_batch)
        monkeypatch.setattr(learning, "evaluate", self.evaluate)
        monkeypatch.setattr(learning.signal, "signal", lambda *a: None)  # main's SIGTERM handler: not in pytest
        write_results = learning.write_results

        def record_write(result, out, summary_copy=None):
            write_results(result, out, summary_copy)
            self.events.append(("summary", sorted(n for n in (r.name for r in self.runs) if n not in result["missing"])))

        monkeypatch.setattr(learning, "write_results", record_write)
        self.runs = []

    def train_batch(self, jobs, minutes, out, sample_s=60.0, exclude=None):
        records = []
        for run, cmd in jobs:
            assert not run.evals.exists()  # an earlier training's evaluations were removed
            self.events.append(("train", run.name))
            if run.path.exists():
                shutil.rmtree(run.path)  # --overwrite
            fake_run(run.path, run.algo, run.seed, [(1000 * (run.seed + 1), 1800.0, None), (3000 + run.seed, 3600.0, None)])
            rec = {"run": run.name, "minutes": minutes, "returncode": 0, "alone": True, "seconds": 3600.0,
                   "load_start": [2.0], "load_end": [2.0], "cpu_per_wall": 1.9, "commit": "1234567", "dirty": False}
            learning.atomic_write_json(run.record, rec)
            records.append(rec)
        return records

    def evaluate(self, jobs, at_once=2):
        for cmd, target in jobs:
            ckpt = Path(cmd[cmd.index("eval") + 1])
            step = int(ckpt.name.split("_")[1])
            self.events.append(("eval", ckpt.parent.parent.name, step))
            target.mkdir(parents=True, exist_ok=True)
            RunDir(target).eval_json("test").write_text(json.dumps({"step": step, "summary": eval_summary(step / 10)}))


def test_each_run_is_evaluated_before_the_next_training_and_a_fresh_clone_finishes(tmp_path, monkeypatch):
    out = tmp_path / "final"
    copy = tmp_path / "summary.json"
    machine = FakeMachine(monkeypatch, out)
    machine.runs = learning.plan_runs(out, ALGOS, [0, 1])
    argv = ["--minutes", "60", "--seeds", "0", "1", "--algos", *ALGOS, "--out", str(out), "--summary", str(copy)]
    learning.main([*argv, "--max-runs", "2"])
    assert machine.events == [
        ("train", "dreamer-sac_s0"), ("eval", "dreamer-sac_s0", 1000), ("eval", "dreamer-sac_s0", 3000),
        ("summary", ["dreamer-sac_s0"]),  # partial summaries after each run's evaluation
        ("train", "sac_s0"), ("eval", "sac_s0", 1000), ("eval", "sac_s0", 3000), ("summary", ["dreamer-sac_s0", "sac_s0"]),
        ("summary", ["dreamer-sac_s0", "sac_s0"])]  # and at the end
    doc = json.loads((out / "dreamer-sac_s0.evals.json").read_text())
    assert [(p["step"], p["wall_time_s"], p["updates"], p["return_mean"]) for p in doc["points"]] == \
        [(1000, 1800.0, 250, 100.0), (3000, 3600.0, 750, 300.0)]
    assert doc["complete"] and doc["evaluation"]["jobs"] == 2
    assert "missing: dreamer-sac_s1 (not trained yet); sac_s1 (not trained yet)" in (out / "summary.md").read_text()
    # the next session: a fresh clone with the small files only (run directories and logs gone)
    for run in machine.runs:
        shutil.rmtree(run.path, ignore_errors=True)
    machine.events.clear()
    learning.main([*argv, "--max-runs", "2"])
    assert [e for e in machine.events if e[0] == "train"] == [("train", "dreamer-sac_s1"), ("train", "sac_s1")]
    assert machine.events[-1] == ("summary", ["dreamer-sac_s0", "dreamer-sac_s1", "sac_s0", "sac_s1"])
    summary = json.loads(copy.read_text())
    assert summary == json.loads((out / "summary.json").read_text())
    # seed 1: checkpoints at 2,000 (30 min) and 3,001 env steps: test returns 200 and 300.1
    assert summary["sac"]["seeds"]["1"] == {"test_return_mean": pytest.approx(300.1), "success_rate": 0.0,
                                            "route_completion_mean": 0.5, "minutes_to_200": pytest.approx(30.0)}
    assert summary["dreamer-sac"]["seeds"]["0"]["minutes_to_200"] == pytest.approx(60.0)  # 100 at 30 min, 300 at 60
    assert "All 4 runs trained and evaluated." in (out / "summary.md").read_text()
    # one more time: nothing to train or evaluate, the summary is written again from the files
    machine.events.clear()
    learning.main(argv)
    assert machine.events == [("summary", ["dreamer-sac_s0", "dreamer-sac_s1", "sac_s0", "sac_s1"])]


def test_train_only_then_skip_train(tmp_path, monkeypatch):
    out = tmp_path / "final"
    machine = FakeMachine(monkeypatch, out)
    machine.runs = learning.plan_runs(out, ["sac"], [0])
    argv = ["--minutes", "60", "--seeds", "0", "--algos", "sac", "--out", str(out)]
    learning.main([*argv, "--train-only"])
    assert machine.events == [("train", "sac_s0")] and not (out / "sac_s0.evals.json").exists()
    assert not (out / "summary.json").exists()
    assert learning.training_plan(machine.runs)[0][1] == "evaluate"
    machine.events.clear()
    learning.main([*argv, "--skip-train"])
    assert machine.events == [("eval", "sac_s0", 1000), ("eval", "sac_s0", 3000), ("summary", ["sac_s0"]),
                              ("summary", ["sac_s0"])]
    assert learning.training_plan(machine.runs)[0][1] == "skip"


def test_one_invocation_per_output_folder(tmp_path):
    lock = learning.take_lock(tmp_path)
    with pytest.raises(SystemExit, match="another learning.py"):
        learning.take_lock(tmp_path)  # this process holds it and is alive
    lock.write_text("999999999 2026-01-01T00:00:00Z\n")  # a lock left by a process that is gone
    assert learning.take_lock(tmp_path) == lock and lock.read_text().split()[0] == str(os.getpid())


def test_reference_runs_are_read_from_their_folder_and_never_trained(tmp_path, monkeypatch):
    """--reference sac=DIR: a new Dreamer-SAC measurement against the SAC runs of an earlier one.
    The SAC runs are DIR's (skip when finished there, missing when not; neither trains nor counts
    against --max-runs), the summaries and the difference of the means include them."""
    ref = committed(tmp_path)  # dreamer-sac 0-2 and sac 0-1 finished, sac 2 not trained
    new = tmp_path / "final_new"
    new.mkdir()
    runs = learning.plan_runs(new, ALGOS, [0, 1, 2], learning.parse_reference([f"sac={ref}"], ALGOS, new))
    assert [r.path for r in runs if r.reference] == [ref / "sac_s0", ref / "sac_s1", ref / "sac_s2"]
    assert [r.path for r in runs if not r.reference] == [new / "dreamer-sac_s0", new / "dreamer-sac_s1", new / "dreamer-sac_s2"]
    plan = {r.name: (a, why) for r, a, why in learning.training_plan(runs, max_runs=1)}
    assert plan["sac_s0"] == ("skip", f"reference in {ref}: finished (minutes: 9100 env steps in 60.0 min; "
                                      "4 checkpoints evaluated)")
    assert plan["sac_s2"] == ("missing", f"reference in {ref}: no sac_s2.evals.json")
    assert [plan[f"dreamer-sac_s{s}"][0] for s in range(3)] == ["train", "later", "later"]
    # the whole CLI: only the new Dreamer-SAC runs train; the summary names the reference folder
    machine = FakeMachine(monkeypatch, new)
    machine.runs = runs
    learning.main(["--minutes", "60", "--seeds", "0", "1", "2", "--algos", *ALGOS, "--out", str(new),
                   "--reference", f"sac={ref}", "--max-runs", "1"])
    assert [e for e in machine.events if e[0] in ("train", "eval")] == [
        ("train", "dreamer-sac_s0"), ("eval", "dreamer-sac_s0", 1000), ("eval", "dreamer-sac_s0", 3000)]
    assert not (ref / "sac_s2").exists() and not (new / "sac_s0").exists()
    doc = json.loads((new / "learning.json").read_text())
    assert doc["reference"] == {"sac": str(ref)}
    # dreamer-sac seed 0 here (300 at its last checkpoint) against the reference's sac seed 0 (120)
    d = doc["differences"]["dreamer-sac - sac"]["return_mean"]
    assert d["seeds"] == ["0"] and d["mean"] == pytest.approx(300.0 - 120.0)
    md = (new / "summary.md").read_text()
    assert f"The sac runs are read from `{ref}`" in md and "sac_s2 (not trained yet)" in md


def test_a_labelled_reference_arm_compares_a_change_with_the_same_algorithm(tmp_path, monkeypatch):
    """--algos dreamer-sac dreamer-sac@base --reference dreamer-sac@base=DIR: a screen of one change
    to Dreamer-SAC against an earlier measurement of Dreamer-SAC. The labelled arm reads DIR's
    dreamer-sac_s<seed> runs, never trains, and the difference is the screen minus the base."""
    ref = committed(tmp_path)  # dreamer-sac seeds 0-2 finished there: last checkpoints 280, 205, 180
    new = tmp_path / "screen"
    new.mkdir()
    algos = ["dreamer-sac", "dreamer-sac@base"]
    runs = learning.plan_runs(new, algos, [0, 1], learning.parse_reference([f"dreamer-sac@base={ref}"], algos, new))
    assert [(r.algo, r.path, r.label, r.reference) for r in runs] == [
        ("dreamer-sac", new / "dreamer-sac_s0", "dreamer-sac_s0", False),
        ("dreamer-sac@base", ref / "dreamer-sac_s0", "dreamer-sac@base_s0", True),
        ("dreamer-sac", new / "dreamer-sac_s1", "dreamer-sac_s1", False),
        ("dreamer-sac@base", ref / "dreamer-sac_s1", "dreamer-sac@base_s1", True)]
    machine = FakeMachine(monkeypatch, new)
    machine.runs = runs
    learning.main(["--minutes", "60", "--seeds", "0", "1", "--algos", *algos, "--out", str(new),
                   "--set", "env.random_start=0.25", "--reference", f"dreamer-sac@base={ref}", "--max-runs", "1"])
    # only the screen's seed 0 trains (its checkpoints 1000 and 3000 evaluate to 100 and 300)
    assert [e for e in machine.events if e[0] in ("train", "eval")] == [
        ("train", "dreamer-sac_s0"), ("eval", "dreamer-sac_s0", 1000), ("eval", "dreamer-sac_s0", 3000)]
    doc = json.loads((new / "learning.json").read_text())
    assert doc["reference"] == {"dreamer-sac@base": str(ref)}
    assert doc["algos"]["dreamer-sac@base"]["seeds"]["1"]["final"]["return_mean"] == 205.0
    d = doc["differences"]["dreamer-sac - dreamer-sac@base"]["return_mean"]
    assert d["seeds"] == ["0"] and d["mean"] == pytest.approx(300.0 - 280.0)
    md = (new / "summary.md").read_text()
    assert "missing: dreamer-sac_s1 (not trained yet)." in md and "| dreamer-sac@base | 1 | 4,400 |" in md
    assert set(json.loads((new / "summary.json").read_text())) == {"dreamer-sac", "dreamer-sac@base"}


def test_reference_flag_errors(tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    for spec, message in (("sac", "expected ALGO=DIR"), (f"ppo={tmp_path}", "'ppo' is not one of --algos"),
                          (f"sac={tmp_path / 'nope'}", "is not a folder"), (f"sac={out}", "is --out itself")):
        with pytest.raises(SystemExit, match=message):
            learning.parse_reference([spec], ALGOS, out)
    with pytest.raises(SystemExit, match="sac is named twice"):
        learning.parse_reference([f"sac={tmp_path}", f"sac={tmp_path}"], ALGOS, out)
    # a labelled arm is only ever read from earlier runs, and its name is ALGO@LABEL
    with pytest.raises(SystemExit, match="'sac@base': a labelled arm is read from earlier runs"):
        learning.parse_reference([], [*ALGOS, "sac@base"], out)
    for algo in ("@base", "sac@", "sac@a@b"):
        with pytest.raises(SystemExit, match="a labelled arm is ALGO@LABEL"):
            learning.parse_reference([f"{algo}={tmp_path}"], [*ALGOS, algo], out)


def test_a_run_with_model_selection_reports_its_selected_policy(tmp_path):
    """A run trained with train.val_every (RUN/best/): its best is evaluated with `eval --best`, the
    run is complete only once that evaluation exists, and its reported numbers (``final``, hence
    summary.json) are the selected policy's, at the step and wall time it was selected."""
    run = learning.plan_runs(tmp_path, ALGOS, [0])[0]
    fake_run(run.path, "dreamer-sac", 0, [(1500, 600.0, eval_summary(150.0)), (3000, 1800.0, eval_summary(250.0)),
                                          (4500, 3600.0, eval_summary(180.0))])
    save_checkpoint(RunDir(run.path).best, 3000, {}, state={
        "counters": {"step": 3000, "updates": 750, "episodes": 1, "wall_time": 1810.0},
        "config": {"algo": "dreamer-sac", "seed": 0}}, keep=1, include_rng=False)
    jobs = learning.evaluation_jobs([run], 10, 50)
    assert [t for _, t in jobs] == [run.path / "evals" / "best"]
    cmd = jobs[0][0]
    assert cmd[cmd.index("eval") + 1:cmd.index("eval") + 3] == [str(run.path), "--best"]
    assert not learning.build_evals(run, 10, 50)["complete"], "not complete before the selected policy is evaluated"
    target = RunDir(run.path / "evals" / "best")
    target.path.mkdir(parents=True)
    target.eval_json("test_best").write_text(json.dumps({"step": 3000, "summary": eval_summary(260.0, 0.8)}))
    assert learning.evaluation_jobs([run], 10, 50) == []
    doc = learning.build_evals(run, 10, 50)
    assert doc["complete"] and doc["selected"]["step"] == 3000 and doc["selected"]["checkpoint"] == "best/ckpt_000003000"
    assert doc["selected"]["minutes"] == pytest.approx(1810.0 / 60)
    run.evals.write_text(json.dumps(doc))
    fake_record(run)
    entry = learning.collect_run(run)
    assert entry["selected"] and entry["final"]["return_mean"] == 260.0 and entry["final"]["success_rate"] == 0.8
    assert entry["last"]["return_mean"] == 180.0 and entry["minutes_to_200"] == pytest.approx(30.0)


def test_difference_over_one_common_seed_has_no_interval():
    """One seed on both sides: the difference of the two values, and no bootstrap interval."""
    final = lambda ret: {"final": {"return_mean": ret, "success_rate": 0.5, "route_completion_mean": 0.8}}
    algos = {"dreamer-sac": {"seeds": {"0": final(280.0), "1": final(205.0)}}, "sac": {"seeds": {"1": final(100.0)}}}
    d = learning.differences(algos)["dreamer-sac - sac"]["return_mean"]
    assert d == {"mean": pytest.approx(105.0), "low": None, "high": None, "n": 1, "seeds": ["1"]}
    text_cell = learning.screen.fmt_difference(d["mean"], d["low"], d["high"])
    assert text_cell == "+105.0 (1 seed an arm: no interval)"
