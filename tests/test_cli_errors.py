"""Issue 14: `import dreamer_sac` registers the env; every expected CLI error is one line on stderr
and a non-zero exit (no traceback), before any simulator starts; eval's task overrides."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dreamer_sac.cli import main as cli_main
from dreamer_sac.config import ConfigError
from dreamer_sac.envs.config import (BLOCK_LETTERS, EnvConfig, ScenarioSet, check_block_sequence,
                                     check_metadrive_options, parse_seed_range)
from dreamer_sac.training.evaluation import END_STATES, EpisodeStats, end_state, make_eval_task, summarize_episodes
from fake_runs import make_untrained_run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_untrained_run(tmp_path_factory.mktemp("runs") / "dsac")


@pytest.fixture
def no_simulator(monkeypatch):
    """Any attempt to start a simulator worker fails the test: errors must come before it."""
    import dreamer_sac.envs.workers as workers

    def refuse(*args, **kwargs):
        raise AssertionError("a simulator worker was started before the error was reported")

    monkeypatch.setattr(workers.EnvWorker, "__init__", refuse)


def _one_line_error(capsys, rc, *needles):
    err = capsys.readouterr().err
    assert rc != 0
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1, f"expected one line on stderr, got:\n{err}"
    assert "Traceback" not in err and lines[0].startswith("dreamer-sac: ")
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


# ----------------------------------------------------------------------------- registration
def test_import_dreamer_sac_registers_the_env_cheaply():
    code = ("import sys, gymnasium, dreamer_sac\n"
            "assert 'DreamerSAC/MetaDrive-CC-v0' in gymnasium.registry\n"
            "assert dreamer_sac.ENV_ID == 'DreamerSAC/MetaDrive-CC-v0'\n"
            "assert gymnasium.spec(dreamer_sac.ENV_ID).entry_point == 'dreamer_sac.envs.driving:MetaDriveCCEnv'\n"
            "heavy = [m for m in ('torch', 'metadrive', 'panda3d', 'pygame') if m in sys.modules]\n"
            "assert not heavy, heavy\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT)


@pytest.mark.simulator
def test_gymnasium_make_after_import_dreamer_sac():
    code = ("import gymnasium, dreamer_sac\n"
            "env = gymnasium.make('DreamerSAC/MetaDrive-CC-v0', scenarios='test')\n"
            "obs, info = env.reset(options={'scenario': 0})\n"
            "assert obs['image'].dtype.name == 'uint8' and info['map_seed'] == 1000\n"
            "env.close()\n")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT, timeout=300)


# ----------------------------------------------------------------------------- one-line errors
def test_truncated_safetensors_is_one_line_without_traceback(run_dir, tmp_path):
    """As a user sees it: a real process, stderr captured whole."""
    import shutil

    bad = tmp_path / "bad"
    shutil.copytree(run_dir, bad)
    model = next((bad / "checkpoints").glob("ckpt_*/model.safetensors"))
    model.write_bytes(model.read_bytes()[:100])
    proc = subprocess.run([sys.executable, "-m", "dreamer_sac.cli", "eval", str(bad)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert proc.returncode != 0 and len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr and "model.safetensors" in lines[0] and "truncated" in lines[0]


def test_checkpoint_errors(run_dir, tmp_path, capsys, no_simulator):
    _one_line_error(capsys, cli_main(["eval", str(tmp_path / "nowhere")]), "does not exist")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "config.json").write_text((run_dir / "config.json").read_text())
    _one_line_error(capsys, cli_main(["eval", str(empty)]), "no checkpoint")
    _one_line_error(capsys, cli_main(["imagine", str(empty)]), "no checkpoint")
    notrun = tmp_path / "notrun"
    notrun.mkdir()
    _one_line_error(capsys, cli_main(["eval", str(notrun)]), "no checkpoint")


_READS_METADRIVE = pytest.mark.simulator  # checked against MetaDrive's own config: imports metadrive


@pytest.mark.parametrize("argv, needles", [
    (["--seeds", "5049-5000"], ["--seeds", "first"]),
    (["--seeds", "a-b"], ["--seeds", "5000-5049"]),
    (["--seeds", "-3"], ["--seeds"]),
    (["--map", "CQ"], ["--map", "unknown block letter", "'Q'"]),
    (["--set", "env.map=CZ"], ["env.map", "'Z'"]),
    (["--traffic-density", "1.5"], ["traffic_density"]),
    (["--set", "env.no_such=1"], ["unknown config key"]),
    (["--set", "world_model.deter=8"], ["only the task", "env.*"]),
    (["--set", "env.image_size=48"], ["trained on env.image_size=32"]),
    pytest.param(["--set", "env.metadrive.acident_prob=0.5"], ["not a MetaDrive", "accident_prob"],
                 marks=_READS_METADRIVE),
    pytest.param(["--set", "env.metadrive.map=CCC"], ["set by this package", "env.map"], marks=_READS_METADRIVE),
    pytest.param(["--set", "env.metadrive.accident_prob=lots"], ["expected a number"], marks=_READS_METADRIVE),
    (["--set", "horizon"], ["key=value"]),
    (["--episodes", "0"], ["--episodes"]),
])
def test_bad_eval_task_fails_in_one_line_before_the_simulator(run_dir, capsys, no_simulator, argv, needles):
    _one_line_error(capsys, cli_main(["eval", str(run_dir), *argv]), *needles)


def test_bad_imagine_flags_and_model_free_runs(run_dir, tmp_path, capsys, no_simulator):
    _one_line_error(capsys, cli_main(["imagine", str(run_dir), "--scenario", "50"]), "--scenario 50", "0..49")
    _one_line_error(capsys, cli_main(["imagine", str(run_dir), "--horizon", "0"]), "--horizon")
    sac = make_untrained_run(tmp_path / "sac", algo="sac")
    _one_line_error(capsys, cli_main(["imagine", str(sac)]), "no world model")


@pytest.mark.simulator  # checks options against MetaDrive's own config (imports metadrive)
def test_train_and_config_take_metadrive_options(tmp_path, capsys):
    assert cli_main(["config", "--preset", "debug", "--set", "env.metadrive.accident_prob=0.25"]) == 0
    printed = capsys.readouterr().out
    assert '"accident_prob": 0.25' in printed  # typed like MetaDrive's default (a float)
    out = tmp_path / "r"
    _one_line_error(capsys, cli_main(["train", "--preset", "debug", "--out", str(out),
                                      "--set", "env.metadrive.no_such_option=1"]), "no_such_option")
    assert not out.exists()


# ----------------------------------------------------------------------------- the pieces
def test_seed_ranges_and_block_sequences():
    assert parse_seed_range("5000-5049") == (5000, 50)
    assert parse_seed_range(" 7 ") == (7, 1)
    for bad in ("", "5-", "1-2-3", "x", "9-3"):
        with pytest.raises(ConfigError):
            parse_seed_range(bad)
    check_block_sequence("SCrRXTO$")
    with pytest.raises(ConfigError, match="'Q'"):
        check_block_sequence("CQ")
    with pytest.raises(ConfigError):
        EnvConfig(long_map="").validate()


def test_metadrive_options_checked_and_typed_against_given_defaults():
    defaults = {"accident_prob": 0.0, "random_traffic": False, "num_buffering_objects": 200,
                "vehicle_config": {"max_speed_km_h": 80}, "daytime": "19:00"}
    got = check_metadrive_options({"accident_prob": "0.5", "random_traffic": "true", "num_buffering_objects": "10",
                                   "vehicle_config": '{"max_speed_km_h": 60}', "daytime": "08:00"}, defaults)
    assert got == {"accident_prob": 0.5, "random_traffic": True, "num_buffering_objects": 10,
                   "vehicle_config": {"max_speed_km_h": 60}, "daytime": "08:00"}
    with pytest.raises(ConfigError, match="did you mean accident_prob"):
        check_metadrive_options({"accident_prop": "1"}, defaults)
    with pytest.raises(ConfigError, match="env.traffic_density"):
        check_metadrive_options({"traffic_density": "1"}, defaults)


@pytest.mark.simulator  # imports MetaDrive (a few seconds)
def test_block_letters_and_option_check_match_the_installed_metadrive():
    from metadrive.component.algorithm.blocks_prob_dist import PGBlockDistConfig
    from metadrive.utils.registry import get_metadrive_class

    assert BLOCK_LETTERS == {get_metadrive_class(b).ID: b for b in PGBlockDistConfig.all_blocks()}
    assert check_metadrive_options({"accident_prob": "0.5", "random_traffic": "1"}) == \
        {"accident_prob": 0.5, "random_traffic": True}


@pytest.mark.simulator  # checks options against MetaDrive's own config (imports metadrive)
def test_eval_task_records_exactly_what_is_evaluated():
    base = EnvConfig(image_size=32)
    plain = make_eval_task(base, "test")
    assert plain.label == "test" and plain.describe()["seeds"] == [1000, 1049] and plain.describe()["map"] == "CC"
    assert make_eval_task(base, "long").describe()["map"] == "CCCCCCCC"
    task = make_eval_task(base, "test", seeds="5000-5009", map="CSC", traffic_density=0.3,
                          sets=["env.horizon=100", "env.metadrive={\"random_traffic\": true}"])
    d = task.describe()
    assert task.scenarios == ScenarioSet("test", 5000, 10, "CSC")
    assert (d["seeds"], d["num_scenarios"], d["map"], d["traffic_density"], d["horizon"]) == \
        ([5000, 5009], 10, "CSC", 0.3, 100)
    assert d["env"]["traffic_density"] == 0.3 and base.traffic_density == 0.1  # the run's config is untouched
    assert d["metadrive"] == {"random_traffic": True}
    assert task.label.startswith("test-seeds5000-5009-horizon=100-") and len(task.label) <= 80  # long: hashed
    assert make_eval_task(base, "test", traffic_density=0.3, map="CSC").label == "test-mapCSC-traffic0.3"
    assert "--seeds 5000-5009" in d["overrides"] and "map seeds 5000-5009" in task.markdown()
    assert make_eval_task(base, "train", name="mine").label == "mine"
    with pytest.raises(ConfigError):
        make_eval_task(base, "nope")


def test_end_states_and_their_rates():
    assert end_state({"arrive_dest": True, "crash": True}) == "arrival"
    assert end_state({"crash": True, "crash_vehicle": True, "out_of_road": True}) == "crash_vehicle"
    assert end_state({"crash": True, "crash_vehicle": False}) == "crash_object"
    assert end_state({"out_of_road": True, "truncated": False}) == "out_of_road"
    assert end_state({"truncated": True}) == "time_out"
    assert end_state({"truncated": False, "terminated": True}) == "other"
    episodes = []
    for info in ({"arrive_dest": True}, {"crash": True, "crash_vehicle": True}, {"truncated": True},
                 {"truncated": True}):
        stats = EpisodeStats()
        stats.add(1.0, {"distance": 10.0, "speed_kmh": 12.5, "map_seed": 1003, "route_completion": 0.9, **info})
        episodes.append({**stats.summary(), **stats.end_state()})
    assert episodes[0]["last_speed_kmh"] == 12.5 and episodes[0]["map_seed"] == 1003
    s = summarize_episodes(episodes)
    assert s["end_arrival"] == 0.25 and s["end_crash_vehicle"] == 0.25 and s["end_time_out"] == 0.5
    assert sum(s[f"end_{k}"] for k in END_STATES) == pytest.approx(1.0)
    assert all(isinstance(v, float) for v in s.values())  # still loggable as metrics


# ----------------------------------------------------------------------------- slow: real simulator
@pytest.mark.simulator
def test_eval_with_overrides_records_the_task_and_keeps_stderr_clean(run_dir, tmp_path):
    """One real evaluation (2 short episodes) in a fresh process: the JSON records the task and the
    end states, and the simulator worker prints no ALSA / SDL lines."""
    env = {k: v for k, v in os.environ.items() if k not in ("SDL_AUDIODRIVER", "SDL_VIDEODRIVER")}
    proc = subprocess.run([sys.executable, "-m", "dreamer_sac.cli", "eval", str(run_dir), "--scenarios", "test",
                           "--seeds", "5000-5001", "--traffic-density", "0.2", "--set", "env.horizon=15",
                           "--set", "env.metadrive.accident_prob=0.5", "--out", str(tmp_path)],
                          cwd=ROOT, capture_output=True, text=True, timeout=400, env=env)
    assert proc.returncode == 0, proc.stderr
    assert "ALSA" not in proc.stderr and "Unknown PCM" not in proc.stderr and "XDG_RUNTIME_DIR" not in proc.stderr, \
        proc.stderr
    (path,) = tmp_path.glob("eval_test-seeds5000-5001*.json")
    result = json.loads(path.read_text())
    task = result["task"]
    assert task["seeds"] == [5000, 5001] and task["traffic_density"] == 0.2 and task["horizon"] == 15
    assert task["metadrive"] == {"accident_prob": 0.5} and task["map"] == "CC"
    assert [e["map_seed"] for e in result["episodes"]] == [5000, 5001]
    for e in result["episodes"]:
        assert e["end"] in END_STATES and e["length"] <= 15 and "last_speed_kmh" in e and "route_completion" in e
    assert "map seeds 5000-5001" in path.with_suffix(".md").read_text()


def test_eval_stochastic_samples_the_policy_and_names_its_files(run_dir, tmp_path, monkeypatch):
    """``eval --stochastic`` hands explore=True to the evaluation and writes eval_<set>_stochastic.*,
    so it never overwrites the deterministic evaluation; without it, explore=False."""
    import dreamer_sac.commands.evaluate as evaluate_cmd

    seen = []

    def fake_evaluate(agent, task, episodes, video_path=None, timeout=120.0, worker_name="eval", explore=False,
                      workers=1):
        seen.append((explore, worker_name))
        stats = EpisodeStats()
        stats.add(1.0, {"distance": 10.0, "speed_kmh": 12.5, "route_completion": 0.9, "truncated": True})
        eps = [{**stats.summary(), **stats.end_state()}]
        return {"task": task.describe(), "summary": summarize_episodes(eps), "episodes": eps, "seconds": 0.0,
                "workers": workers}

    monkeypatch.setattr(evaluate_cmd, "evaluate", fake_evaluate)
    assert cli_main(["eval", str(run_dir), "--out", str(tmp_path / "s"), "--stochastic"]) == 0
    assert cli_main(["eval", str(run_dir), "--out", str(tmp_path / "d")]) == 0
    assert seen == [(True, "eval-test_stochastic"), (False, "eval-test")]
    stoch = json.loads((tmp_path / "s" / "eval_test_stochastic.json").read_text())
    det = json.loads((tmp_path / "d" / "eval_test.json").read_text())
    assert stoch["policy"] == "stochastic" and det["policy"] == "deterministic"
    assert "sampled policy" in (tmp_path / "s" / "eval_test_stochastic.md").read_text()
    assert not (tmp_path / "s" / "eval_test.json").exists()


def test_eval_threads_sets_torch_threads_and_rejects_zero(run_dir, tmp_path, monkeypatch, capsys, no_simulator):
    import torch

    import dreamer_sac.commands.evaluate as evaluate_cmd

    def fake_evaluate(agent, task, episodes, **kwargs):
        stats = EpisodeStats()
        stats.add(1.0, {"distance": 10.0, "speed_kmh": 12.5, "route_completion": 0.9, "truncated": True})
        eps = [{**stats.summary(), **stats.end_state()}]
        return {"task": task.describe(), "summary": summarize_episodes(eps), "episodes": eps, "seconds": 0.0,
                "workers": kwargs.get("workers", 1)}

    monkeypatch.setattr(evaluate_cmd, "evaluate", fake_evaluate)
    before = torch.get_num_threads()
    try:
        assert cli_main(["eval", str(run_dir), "--out", str(tmp_path), "--threads", "1"]) == 0
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    capsys.readouterr()
    _one_line_error(capsys, cli_main(["eval", str(run_dir), "--threads", "0"]), "--threads 0", "at least 1")
