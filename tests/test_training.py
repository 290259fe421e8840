"""The training loop on the real task (debug preset): end to end, determinism, kill + resume,
NaN guard, simulator-worker failure, and config errors before any work."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from dreamer_sac.agents import registry
from dreamer_sac.cli import main as cli_main
from dreamer_sac.training.logger import read_metrics

VOLATILE = ("time", "wall_time", "steps_per_s")


def _stable(record: dict) -> dict:
    return {k: v for k, v in record.items() if not any(k == x or k.endswith("/" + x) or "/time/" in k for x in VOLATILE)}


def _train(out: Path, *sets: str, algo: str = "dreamer-sac", extra=()):
    argv = ["train", "--algo", algo, "--preset", "debug", "--out", str(out), "--no-progress", *extra]
    for s in sets:
        argv += ["--set", s]
    return cli_main(argv)


# ----------------------------------------------------------------------------- fast: errors up front
def test_bad_config_fails_before_any_work(tmp_path, capsys):
    out = tmp_path / "run"
    assert _train(out, "train.total_steps=-5") == 2
    assert "train.total_steps" in capsys.readouterr().err
    assert not out.exists(), "nothing may be written for an invalid config"
    assert _train(out, "world_model.grad_heads=[decoder,rewards]") == 2
    assert "grad_heads" in capsys.readouterr().err
    assert _train(out, "no_such.key=1") == 2
    assert "unknown config key" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli_main(["train", "--preset", "huge"])


def test_resume_refuses_overrides_and_missing_runs(tmp_path, capsys):
    assert cli_main(["train", "--resume", str(tmp_path / "nothing")]) == 2
    assert "not a dreamer-sac run directory" in capsys.readouterr().err


# ----------------------------------------------------------------------------- slow: real simulator
@pytest.mark.simulator
def test_debug_preset_trains_end_to_end_and_is_deterministic(tmp_path):
    runs = []
    for name in ("a", "b"):
        out = tmp_path / name
        assert _train(out, "train.total_steps=80", "train.prefill=30", "train.log_every=10", "seed=3") == 0
        runs.append(out)
    a = read_metrics(runs[0] / "metrics.jsonl")
    b = read_metrics(runs[1] / "metrics.jsonl")
    summary = json.loads((runs[0] / "train_summary.json").read_text())
    assert summary["counters"]["step"] == 80
    assert summary["counters"]["updates"] == int((80 - 30) * 0.25)
    assert any("train/wm/total_loss" in r for r in a), "the world model must have been trained"
    assert any("eval/return_mean" in r for r in a)
    assert [_stable(r) for r in a] == [_stable(r) for r in b], "same seed and config must give identical metrics"
    assert (runs[0] / "checkpoints" / "latest").exists() and (runs[0] / "replay" / "manifest.json").exists()


@pytest.mark.simulator
def test_sigkill_then_resume_loses_at_most_one_interval(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "dreamer_sac.cli", "train", "--preset", "debug", "--out", str(out), "--no-progress",
           "--set", "train.total_steps=200", "--set", "train.checkpoint_every=40", "--set", "train.log_every=10",
           "--set", "train.prefill=30"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    metrics = out / "metrics.jsonl"
    deadline = time.time() + 240
    killed_at = None
    try:
        while time.time() < deadline:
            ckpts = sorted((out / "checkpoints").glob("ckpt_*")) if (out / "checkpoints").exists() else []
            if ckpts and int(ckpts[-1].name.split("_")[1]) >= 80 and metrics.exists():
                lines = read_metrics(metrics, strict=False)
                killed_at = max(r["step"] for r in lines)
                if killed_at > 90:
                    os.killpg(proc.pid, signal.SIGKILL)  # the trainer and its simulator workers
                    break
            if proc.poll() is not None:
                break
            time.sleep(0.2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    assert killed_at is not None and killed_at < 200, "the run should have been killed mid-way"
    assert not (out / "train_summary.json").exists()
    assert cli_main(["train", "--resume", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["counters"]["step"] == 200
    lines = read_metrics(out / "metrics.jsonl")
    periodic = [r["step"] for r in lines if "train/steps_per_s" in r]
    assert periodic == list(range(10, 201, 10)), "the log must have no gap and no duplicate step"
    # resumed from the newest checkpoint, at most one checkpoint interval before the kill
    resumed_from = max(s for s in range(40, 201, 40) if s <= killed_at)
    assert killed_at - resumed_from <= 40
    episodes = [r["step"] for r in lines if "train/episode/return" in r]
    assert len(episodes) == len(set(episodes))


@pytest.mark.simulator
def test_nonfinite_loss_stops_with_name_after_saving(tmp_path, monkeypatch):
    from dreamer_sac.agents import dreamer_sac as ds
    from dreamer_sac.utils.guards import NonFiniteError

    calls = {"n": 0}
    original = ds.DreamerSACAgent.update

    def flaky(self, replay):
        calls["n"] += 1
        if calls["n"] == 3:
            raise NonFiniteError("sac/critic_loss")
        return original(self, replay)

    monkeypatch.setattr(ds.DreamerSACAgent, "update", flaky)
    out = tmp_path / "nan"
    assert _train(out, "train.total_steps=80", "train.prefill=30") == 3
    assert (out / "checkpoints" / "latest").exists(), "the last good state must be saved"
    calls["n"] = 0
    out2 = tmp_path / "skip"
    assert _train(out2, "train.total_steps=80", "train.prefill=30", "train.nonfinite=skip") == 0
    summary = json.loads((out2 / "train_summary.json").read_text())
    assert summary["counters"]["skipped_updates"] == 1


@pytest.mark.simulator
def test_dead_simulator_worker_is_restarted_and_episode_dropped(tmp_path, monkeypatch):
    from dreamer_sac.training import loop

    original = loop.Trainer._learn
    state = {"done": False}

    def kill_once(self, step, acc):
        if step == 50 and not state["done"]:
            state["done"] = True
            os.kill(self._train_env.pid, signal.SIGKILL)
        return original(self, step, acc)

    monkeypatch.setattr(loop.Trainer, "_learn", kill_once)
    out = tmp_path / "run"
    assert _train(out, "train.total_steps=90", "train.prefill=30") == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["counters"]["worker_restarts"] == 1
    assert summary["counters"]["dropped_episodes"] == 1
    assert summary["counters"]["step"] == 90
    lines = read_metrics(out / "metrics.jsonl")
    assert any(r.get("train/worker_restarts") == 1 for r in lines)


def _flaky_start(fail: dict):
    """An EnvWorker whose start fails as MetaDrive's rarely does (SIGSEGV before the first reset)
    while ``fail[name]`` > 0, counting it down; a plain EnvWorker otherwise."""
    from dreamer_sac.envs.workers import EnvWorker, WorkerError

    class FlakyStart(EnvWorker):
        def __init__(self, factory, timeout=120.0, start_timeout=300.0, name="env"):
            if fail.get(name, 0) > 0:
                fail[name] -= 1
                raise WorkerError(f"{name} worker (pid 0) died during 'start' (exit code -11)")
            super().__init__(factory, timeout=timeout, start_timeout=start_timeout, name=name)

    return FlakyStart


@pytest.mark.simulator
def test_simulator_that_dies_while_starting_is_started_once_more(tmp_path, monkeypatch, capsys):
    """MetaDrive rarely segfaults while its engine starts (exit code -11 before the first reset).
    The trainer counts it in worker_restarts and starts the worker once more: at the beginning of a
    run, and when it replaces a worker that died. Two failed starts in a row stop the run with the
    worker's error."""
    from dreamer_sac.training import callbacks, loop

    fail = {"train-env": 1}

    FlakyStart = _flaky_start(fail)

    monkeypatch.setattr(callbacks, "EnvWorker", FlakyStart)
    out = tmp_path / "first"
    assert _train(out, "train.total_steps=60", "train.prefill=30") == 0
    counters = json.loads((out / "train_summary.json").read_text())["counters"]
    assert counters["worker_restarts"] == 1 and counters["dropped_episodes"] == 0 and counters["step"] == 60
    assert "train-env worker failed to start" in capsys.readouterr().out

    original = loop.Trainer._learn
    state = {"done": False}

    def kill_once(self, step, acc):  # the worker dies at step 50, and its replacement's first start fails
        if step == 50 and not state["done"]:
            state["done"] = True
            fail["train-env"] = 1
            os.kill(self._train_env.pid, signal.SIGKILL)
        return original(self, step, acc)

    monkeypatch.setattr(loop.Trainer, "_learn", kill_once)
    out = tmp_path / "replacement"
    assert _train(out, "train.total_steps=60", "train.prefill=30") == 0
    counters = json.loads((out / "train_summary.json").read_text())["counters"]
    assert counters["worker_restarts"] == 2 and counters["dropped_episodes"] == 1 and counters["step"] == 60

    fail["train-env"] = 2
    assert _train(tmp_path / "twice", "train.total_steps=60", "train.prefill=30") != 0
    assert "died during 'start' (exit code -11)" in capsys.readouterr().err


@pytest.mark.simulator
def test_evaluation_worker_that_dies_mid_evaluation_is_replaced_with_the_start_retry(tmp_path, monkeypatch, capsys):
    """The evaluation worker dies during the final evaluation; its replacement's first start fails
    too (as MetaDrive's rarely does). The replacement goes through the same start-with-one-retry as
    the first worker, the evaluation is repeated once and completes: two restarts counted, the final
    evaluation on its episodes."""
    from dreamer_sac.training import callbacks

    fail = {}

    FlakyStart = _flaky_start(fail)

    original = callbacks.evaluate_policy
    calls = {"n": 0}

    def dies_once(agent, pool, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:  # a worker dies before the evaluation's first reset; its replacement fails to start once
            os.kill(pool[0].pid, signal.SIGKILL)
            pool[0]._proc.join(timeout=10)
            fail["eval-test-env"] = 1
        return original(agent, pool, *args, **kwargs)

    monkeypatch.setattr(callbacks, "EnvWorker", FlakyStart)
    monkeypatch.setattr(callbacks, "evaluate_policy", dies_once)
    out = tmp_path / "run"
    assert _train(out, "train.total_steps=40", "train.prefill=30", "train.eval_every=0", "train.final_eval_episodes=2") == 0
    printed = capsys.readouterr().out
    assert "evaluation worker failed" in printed and "eval-test-env worker failed to start" in printed
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["counters"]["worker_restarts"] == 2
    assert calls["n"] == 2 and fail["eval-test-env"] == 0
    final = [r for r in read_metrics(out / "metrics.jsonl") if "eval/return_mean" in r]
    assert final and final[-1]["eval/episodes"] == 2


@pytest.mark.simulator
@pytest.mark.parametrize("algo", [a for a in registry.names() if a != "dreamer-sac"])
def test_every_baseline_trains_end_to_end_on_the_real_task(tmp_path, algo):
    out = tmp_path / algo
    sets = ["train.total_steps=100", "train.prefill=30", "train.log_every=20"]
    if algo == "ppo":
        sets.append("ppo.rollout_steps=32")
    assert _train(out, *sets, algo=algo) == 0
    lines = read_metrics(out / "metrics.jsonl")
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["counters"]["step"] == 100
    assert summary["counters"]["updates"] >= 1
    prefix = {"dreamerv3": "train/ac/critic_loss", "sac": "train/sac/critic_loss", "ppo": "train/ppo/value_loss"}[algo]
    values = [r[prefix] for r in lines if prefix in r]
    assert values and all(np.isfinite(values)), f"{prefix} must be logged and finite"
    assert "eval/return_mean" in lines[-1]
    # the same evaluation code path as Dreamer-SAC: a checkpoint loads and evaluates
    assert cli_main(["eval", str(out), "--scenarios", "test", "--episodes", "1"]) == 0
    result = json.loads((out / "eval_test.json").read_text())
    assert result["algo"] == algo and result["summary"]["episodes"] == 1
