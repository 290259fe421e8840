"""Experiment grids: definitions against the paper, resumability, failures, the local/Ray backends,
and (slow) one real debug-preset grid followed by a report."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dreamer_sac.config import ConfigError
from dreamer_sac.experiments import grid, paper_numbers
from dreamer_sac.experiments.grid import GRIDS, CommandResult, GridOptions, run_grid
from dreamer_sac.presets import resolve

pytestmark = pytest.mark.usefixtures("one_thread")


# ----------------------------------------------------------------------------- a fake `dreamer-sac`
def _flag(argv, name):
    return argv[argv.index(name) + 1] if name in argv else None


def fake_cli(argv, log_path, interrupt=(), fail_eval=()):
    """Stands in for `python -m dreamer_sac.cli train|eval ...`: writes the files a real run writes.
    Train runs in ``interrupt`` stop after their first checkpoint (as if killed)."""
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_path.write_text("$ " + " ".join(argv) + "\n[dreamer-sac] machine: fake machine, 2 CPU cores\n")
    cmd = argv[argv.index("dreamer_sac.cli") + 1]
    if cmd == "train":
        run = Path(_flag(argv, "--resume") or _flag(argv, "--out"))
        key = f"{run.parent.name}/{run.name}"
        if _flag(argv, "--resume") is None:
            run.mkdir(parents=True, exist_ok=True)
            sets = {argv[i + 1].split("=", 1)[0]: argv[i + 1].split("=", 1)[1] for i, a in enumerate(argv) if a == "--set"}
            (run / "config.json").write_text(json.dumps({
                "algo": _flag(argv, "--algo"), "preset": _flag(argv, "--preset"), "seed": int(_flag(argv, "--seed")),
                "dreamer_sac": {"horizon": int(sets.get("dreamer_sac.horizon", 5))}}))
        ckpt = run / "checkpoints" / "ckpt_000000030"
        ckpt.mkdir(parents=True, exist_ok=True)
        (ckpt / "state.json").write_text("{}")
        (run / "checkpoints" / "latest").write_text("ckpt_000000030")
        if key in interrupt:
            return CommandResult(137, "Traceback ...\nKilled", 0.01)
        with open(run / "metrics.jsonl", "a") as f:
            for step, ret in ((20, 1.0), (40, 2.0), (60, 3.0)):
                f.write(json.dumps({"step": step, "train/episode/return": ret, "train/sac/q_mean": 0.5}) + "\n")
        (run / "train_summary.json").write_text(json.dumps(
            {"stop_reason": "total_steps", "counters": {"step": 60, "updates": 5, "wall_time": 1.0},
             "final_eval": {"return_mean": 3.0}}))
        return CommandResult(0, "", 0.01)
    if cmd == "eval":
        run, scenarios = Path(argv[argv.index("eval") + 1]), _flag(argv, "--scenarios")
        if f"{run.parent.name}/{run.name}" in fail_eval:
            return CommandResult(1, "dreamer-sac: config error: boom", 0.01)
        label = scenarios + ("_best" if "--best" in argv else "")
        (run / f"eval_{label}.json").write_text(json.dumps(
            {"scenarios": label, "summary": {"return_mean": 3.0, "episodes": float(_flag(argv, "--episodes"))}}))
        return CommandResult(0, "", 0.01)
    raise AssertionError(f"unexpected command {argv}")


class Recorder:
    def __init__(self, **kw):
        self.calls = []
        self.kw = kw

    def __call__(self, argv, log_path):
        self.calls.append(list(argv))
        return fake_cli(argv, log_path, **self.kw)

    def runs(self, cmd):
        out = []
        for argv in self.calls:
            if argv[argv.index("dreamer_sac.cli") + 1] == cmd:
                path = Path(_flag(argv, "--resume") or _flag(argv, "--out") or argv[argv.index(cmd) + 1])
                out.append(f"{path.parent.name}/{path.name}")
        return sorted(out)


def opts(**kw):
    base = dict(preset="debug", seeds=2, cells=["H0", "H5"])
    base.update(kw)
    return GridOptions(**base)


# ----------------------------------------------------------------------------- definitions
def test_grids_are_the_papers_cells():
    assert [c.algo for c in GRIDS["compare"].cells] == ["dreamer-sac", "dreamerv3", "sac", "ppo"]
    assert GRIDS["compare"].eval_sets == ("test", "long", "fresh")
    assert [c.overrides["dreamer_sac.horizon"] for c in GRIDS["horizon"].cells] == [0, 1, 3, 5, 10, 15, 20]
    assert [c.name for c in GRIDS["ablation"].cells] == [f"A{i}" for i in range(1, 9)]
    # every ablation cell resolves to exactly the configuration of its Table 3 row
    for cell in GRIDS["ablation"].cells:
        cfg = resolve(cell.algo, "debug", cell.set_args())
        row = paper_numbers.TABLE3[cell.name]
        got = (cfg.dreamer_sac.horizon, cfg.dreamer_sac.use_real, cfg.dreamer_sac.td_target,
               tuple(cfg.world_model.grad_heads), cfg.world_model.latent)
        assert got == (row["horizon"], row["use_real"], row["td_target"], tuple(row["grad_heads"]), row["latent"]), cell.name
    a1 = {c.name: c for c in GRIDS["ablation"].cells}["A1"].overrides
    assert a1 == {"dreamer_sac.horizon": 1, "dreamer_sac.use_real": False, "dreamer_sac.td_target": "1step"}


def test_seeds_are_a_count_a_range_or_a_list():
    assert grid.parse_seeds(3) == [0, 1, 2] and grid.parse_seeds("3") == [0, 1, 2]
    assert grid.parse_seeds("10-12") == [10, 11, 12] and grid.parse_seeds("10,11,12") == [10, 11, 12]
    for bad in ("0", "x", "12-10", "1,1", "-3"):
        with pytest.raises(ConfigError, match="--seeds"):
            grid.parse_seeds(bad)


def test_every_cell_of_the_compare_grid_drives_one_task_and_both_policies_are_evaluated(tmp_path):
    """The protocol of the reproduction: the same observation, starts and world model for every
    algorithm (Dreamer-SAC's cpu task), fresh seeds, and with model selection the final and the
    selected policy on test, long and the fresh maps."""
    _cells, tasks, episodes = grid.plan(GRIDS["compare"], tmp_path, GridOptions(preset="cpu", seeds="10-12"))
    assert sorted({t.seed for t in tasks}) == [10, 11, 12] and len(tasks) == 12
    for task in tasks:
        name, train = task.commands[0]
        assert name == "train"
        sets = [train[i + 1] for i, a in enumerate(train) if a == "--set"]
        assert {"env.image_size=48", "env.random_start=0.25", "world_model.lr=0.0003"} <= set(sets)
        cfg = resolve(train[train.index("--algo") + 1], "cpu", sets)
        assert cfg.env.image_size == 48 and cfg.env.random_start == 0.25 and cfg.world_model.lr == 3e-4
        assert cfg.train.val_every > 0
        labels = [name[len("eval_"):] for name, _ in task.commands[1:]]
        assert labels == ["test", "test_best", "long", "long_best", "fresh", "fresh_best"]
        assert all(("--best" in cmd) == name.endswith("_best") for name, cmd in task.commands[1:])
    assert set(episodes.values()) == {50}
    from dreamer_sac.envs.config import SCENARIO_SETS

    assert SCENARIO_SETS["fresh"] == (3000, 50)


def test_bad_cell_or_set_is_reported_before_any_work(tmp_path):
    rec = Recorder()
    with pytest.raises(ConfigError, match="unknown cell"):
        run_grid("horizon", tmp_path, opts(cells=["H7"]), runner=rec)
    with pytest.raises(ConfigError, match="nope"):
        run_grid("horizon", tmp_path, opts(sets=["train.nope=1"]), runner=rec)
    assert rec.calls == [] and not (tmp_path / "grid.json").exists()


# ----------------------------------------------------------------------------- resumability
def test_grid_runs_skips_finished_and_resumes_the_interrupted_run(tmp_path):
    first = Recorder(interrupt={"H5/seed1"})
    data = run_grid("horizon", tmp_path, opts(sets=["train.total_steps=60"]), runner=first)
    status = {k: v["status"] for k, v in data["runs"].items()}
    assert status == {"H0/seed0": "done", "H0/seed1": "done", "H5/seed0": "done", "H5/seed1": "failed"}
    assert data["runs"]["H5/seed1"]["stderr_tail"].endswith("Killed")
    assert data["runs"]["H5/seed1"]["returncode"] == 137
    # every train command carries the grid's --set before the cell's own value, seed and preset
    train = [c for c in first.calls if "train" in c]
    assert len(train) == 4 and all("--overwrite" in c and "--resume" not in c for c in train)
    h5 = next(c for c in train if c[c.index("--out") + 1].endswith("H5/seed1"))
    assert h5[h5.index("--seed") + 1] == "1" and h5[h5.index("--preset") + 1] == "debug"
    sets = [h5[i + 1] for i, a in enumerate(h5) if a == "--set"]
    # the trainer skips its own final test evaluation: the grid's `eval` is the one that counts
    assert sets == ["train.final_eval_episodes=0", "train.total_steps=60", "dreamer_sac.horizon=5"]
    # the interrupted run got no evaluation; the others one per set, test and fresh (video on seed 0's
    # first only), 1 episode (debug preset); no selection in debug, so no _best evaluations
    assert first.runs("eval") == ["H0/seed0", "H0/seed0", "H0/seed1", "H0/seed1", "H5/seed0", "H5/seed0"]
    assert sorted({c[c.index("--scenarios") + 1] for c in first.calls if "eval" in c}) == ["fresh", "test"]
    evals = [c for c in first.calls if "eval" in c]
    assert all(c[c.index("--episodes") + 1] == "1" for c in evals)
    assert sorted(Path(c[c.index("eval") + 1]).name for c in evals if "--video" in c) == ["seed0", "seed0"]
    on_disk = json.loads((tmp_path / "grid.json").read_text())
    assert on_disk["runs"]["H5/seed1"]["status"] == "failed" and on_disk["preset"] == "debug"

    second = Recorder()
    data = run_grid("horizon", tmp_path, opts(sets=["train.total_steps=60"]), runner=second)
    assert second.runs("train") == ["H5/seed1"] and second.runs("eval") == ["H5/seed1", "H5/seed1"]
    resumed = next(c for c in second.calls if "train" in c)
    assert resumed[resumed.index("--resume") + 1] == str((tmp_path / "H5" / "seed1").resolve())
    assert "--set" not in resumed and "--overwrite" not in resumed  # --resume keeps the saved config
    assert data["runs"]["H5/seed1"]["action"] == "resume"
    assert all(v["status"] == "done" for v in data["runs"].values())
    assert data["runs"]["H0/seed0"]["action"] == "skip"

    third = Recorder()
    run_grid("horizon", tmp_path, opts(sets=["train.total_steps=60"]), runner=third)
    assert third.calls == []


def test_missing_evaluation_only_reruns_the_evaluation_and_failures_do_not_stop_the_grid(tmp_path):
    first = Recorder(fail_eval={"H0/seed0"})
    data = run_grid("horizon", tmp_path, opts(seeds=1), runner=first)
    assert data["runs"]["H0/seed0"]["status"] == "failed"
    assert data["runs"]["H0/seed0"]["failed_phase"] == "eval_test"
    assert "boom" in data["runs"]["H0/seed0"]["stderr_tail"]
    assert data["runs"]["H5/seed0"]["status"] == "done"  # the grid went on
    second = Recorder()
    data = run_grid("horizon", tmp_path, opts(seeds=1), runner=second)
    assert second.runs("train") == [] and second.runs("eval") == ["H0/seed0", "H0/seed0"]
    assert data["runs"]["H0/seed0"]["action"] == "eval" and data["runs"]["H0/seed0"]["status"] == "done"


def test_grid_refuses_an_output_directory_of_another_grid_or_preset(tmp_path):
    run_grid("horizon", tmp_path, opts(seeds=1, cells=["H0"]), runner=Recorder())
    with pytest.raises(ConfigError, match="another --out"):
        run_grid("horizon", tmp_path, opts(seeds=1, cells=["H0"], preset="cpu"), runner=Recorder())
    with pytest.raises(ConfigError, match="another --out"):
        run_grid("ablation", tmp_path, opts(seeds=1, cells=["A1"]), runner=Recorder())


def test_parallel_local_workers_finish_every_run(tmp_path):
    rec = Recorder()
    data = run_grid("horizon", tmp_path, opts(workers=2), runner=rec)
    assert all(v["status"] == "done" for v in data["runs"].values()) and len(data["runs"]) == 4
    assert rec.runs("train") == ["H0/seed0", "H0/seed1", "H5/seed0", "H5/seed1"]


def test_main_reads_the_cell_subset_from_the_environment(tmp_path, monkeypatch):
    import argparse

    monkeypatch.setenv(grid.CELLS_ENV, "H0")
    args = argparse.Namespace(name="horizon", preset="debug", seeds=1, out=str(tmp_path), backend="local",
                              address=None, workers=1, minutes=2.0, set=[], episodes=3, run=None)
    o = grid.options_from_args(args)
    assert o.cells == ["H0"] and o.minutes == 2.0 and o.episodes == 3
    _cells, tasks, episodes = grid.plan(GRIDS["horizon"], tmp_path, o)
    assert [t.key for t in tasks] == ["H0/seed0"] and episodes == {"H0": 3}
    train = tasks[0].commands[0][1]
    assert train[train.index("--minutes") + 1] == "2.0"
    # a final evaluation asked for with --set is kept, and sets the grid's evaluation episodes
    _cells, tasks, episodes = grid.plan(GRIDS["horizon"], tmp_path, GridOptions(
        preset="cpu", seeds=1, cells=["H0"], sets=["train.final_eval_episodes=7"]))
    train = tasks[0].commands[0][1]
    # every cell drives Dreamer-SAC's cpu task (its env and world_model blocks), before --set
    assert [train[i + 1] for i, a in enumerate(train) if a == "--set"] == [
        "env.random_start=0.25", "env.image_size=48", "world_model.lr=0.0003", "train.final_eval_episodes=7",
        "dreamer_sac.horizon=0"]
    assert episodes == {"H0": 7}
    assert grid.plan(GRIDS["horizon"], tmp_path, GridOptions(preset="cpu", seeds=1, cells=["H0"]))[2] == {"H0": 50}


# ----------------------------------------------------------------------------- Ray
def test_ray_backend_missing_gives_the_install_hint(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # makes `import ray` raise ImportError
    with pytest.raises(ConfigError, match=r"pip install 'dreamer-sac\[ray\]'"):
        run_grid("horizon", tmp_path, opts(backend="ray"), runner=Recorder())


def ray_fake_runner(argv, log_path):  # module level: Ray workers import it by name
    return fake_cli(argv, log_path)


def start_ray(ray, tries: int = 2) -> None:
    """ray.init, retried once: Ray waits a hard-coded 30 s for its raylet to register, which an
    overloaded machine can miss (seen at load average ~9 with the suite at nice 19). Not our code;
    a second failure skips with the reason instead of failing the suite."""
    for attempt in range(tries):
        try:
            ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
            return
        except Exception as exc:  # ray raises a bare Exception for this
            if "timed out during startup" not in str(exc):
                raise
            ray.shutdown()
    pytest.skip("Ray's node did not start within its 30 s startup wait twice (machine overloaded)")


def test_ray_backend_runs_the_same_commands_as_ray_tasks(tmp_path, monkeypatch):
    ray = pytest.importorskip("ray")
    tests_dir = str(Path(__file__).parent)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([tests_dir] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    start_ray(ray)
    try:
        data = run_grid("horizon", tmp_path, opts(seeds=1, backend="ray"), runner=ray_fake_runner)
    finally:
        ray.shutdown()
    assert {k: v["status"] for k, v in data["runs"].items()} == {"H0/seed0": "done", "H5/seed0": "done"}
    assert all(v["backend"] == "ray" for v in data["runs"].values())
    for key in ("H0/seed0", "H5/seed0"):
        assert (tmp_path / key / "train_summary.json").exists() and (tmp_path / key / "eval_test.json").exists()
    assert json.loads((tmp_path / "grid.json").read_text())["backend"] == "ray"


# ----------------------------------------------------------------------------- the real thing
@pytest.mark.simulator
def test_debug_horizon_grid_then_report_end_to_end(tmp_path):
    """One real cell (MetaDrive, debug preset, 60 env steps) through the CLI, then the report."""
    env = dict(os.environ, **{grid.CELLS_ENV: "H1", "OMP_NUM_THREADS": "1"})
    cli = [sys.executable, "-m", "dreamer_sac.cli"]
    out = tmp_path / "horizon"
    r = subprocess.run(cli + ["experiment", "horizon", "--preset", "debug", "--seeds", "1", "--out", str(out),
                              "--set", "train.total_steps=60"], env=env, capture_output=True, text=True, timeout=150)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    data = json.loads((out / "grid.json").read_text())
    assert data["runs"]["H1/seed0"]["status"] == "done"
    run = out / "H1" / "seed0"
    assert json.loads((run / "config.json").read_text())["dreamer_sac"]["horizon"] == 1
    assert json.loads((run / "train_summary.json").read_text())["counters"]["step"] == 60
    ev = json.loads((run / "eval_test.json").read_text())
    assert ev["scenarios"] == "test" and ev["summary"]["episodes"] == 1.0
    r = subprocess.run(cli + ["report", str(out)], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr[-2000:]
    text = (out / "report.md").read_text()
    assert "## Effect of the rollout horizon" in text and "figures/horizon_return.png" in text
    assert f"{ev['summary']['return_mean']:.1f}" in text
    assert (out / "figures" / "training_horizon.png").stat().st_size > 0
    assert "H1/seed0/eval_test.gif" in text


def test_a_grid_continued_with_other_cells_keeps_the_other_runs_records(tmp_path):
    """DREAMER_SAC_GRID_CELLS=H5, then H0, then H5 with another seed, on one folder: grid.json holds
    every call's runs, the union of the seeds and of the cells, and a finished run is not run again."""
    run_grid("horizon", tmp_path, opts(seeds="0-0", cells=["H5"]), runner=Recorder())
    assert run_grid("horizon", tmp_path, opts(seeds="0-0", cells=["H0"]), runner=Recorder())["planned"] == ["H0/seed0"]
    second = Recorder()
    data = run_grid("horizon", tmp_path, opts(seeds="0-1", cells=["H5"]), runner=second)
    assert second.runs("train") == ["H5/seed1"]  # H5/seed0 finished in the first call
    on_disk = json.loads((tmp_path / "grid.json").read_text())
    assert sorted(on_disk["runs"]) == ["H0/seed0", "H5/seed0", "H5/seed1"]
    assert on_disk["runs"]["H0/seed0"]["status"] == "done" and on_disk["seeds"] == [0, 1]
    assert [c["name"] for c in on_disk["cells"]] == ["H0", "H5"]  # the grid's order, not the calls'
    assert on_disk["runs"]["H5/seed0"]["action"] == "skip"
    assert data["planned"] == ["H5/seed0", "H5/seed1"] and "planned" not in on_disk
    # a failed record of another cell does not make this invocation fail
    on_disk["runs"]["H0/seed0"]["status"] = "failed"
    (tmp_path / "grid.json").write_text(json.dumps(on_disk))
    data = run_grid("horizon", tmp_path, opts(seeds="0-1", cells=["H5"]), runner=Recorder())
    assert data["runs"]["H0/seed0"]["status"] == "failed"
    assert not any(data["runs"][k]["status"] == "failed" for k in data["planned"])


def test_adaptive_horizon_grid_cells_resolve_to_the_rule_and_its_heads():
    cells = {c.name: c for c in GRIDS["adaptive_horizon"].cells}
    assert sorted(cells) == ["adaptive15", "fixed15"] and GRIDS["adaptive_horizon"].eval_sets == ("test", "long", "fresh")
    cfg = resolve("dreamer-sac", "cpu", cells["fixed15"].set_args())
    assert cfg.dreamer_sac.horizon_mode == "fixed" and cfg.dreamer_sac.horizon == 15
    for signal, heads in (("entropy", (0, False)), ("kl_head", (0, True)), ("disagreement", (5, False))):
        adaptive = grid.adaptive_horizon_cells(signal)[0]
        cfg = resolve("dreamer-sac", "cpu", adaptive.set_args())
        assert (cfg.dreamer_sac.horizon_mode, cfg.dreamer_sac.max_horizon, cfg.dreamer_sac.uncertainty) == ("adaptive", 15, signal)
        assert (cfg.world_model.prior_heads, cfg.world_model.kl_head) == heads
