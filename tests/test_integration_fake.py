"""Every registered algorithm, end to end on the simulator-free task (``env.kind=fake``), fast:
it trains a few dozen steps through ``dreamer-sac train``, is deterministic (same seed -> same
metrics), and survives a kill after its first checkpoint: ``--resume`` continues from there to the
end with no gap or duplicate in the log, and the checkpoint evaluates through ``dreamer-sac eval``.

Parametrised over ``registry.names()``, so a newly registered algorithm is covered too."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dreamer_sac.agents import registry
from dreamer_sac.cli import main as cli_main
from dreamer_sac.training.logger import read_metrics
from helpers import train_killed_after_checkpoint

STEPS, PREFILL, CHECKPOINT, LOG = 48, 16, 24, 8
SETS = ["env.kind=fake", "env.horizon=20", "train.async_env=false", "train.threads=1", "train.precision=fp32",
        "train.tensorboard=false", f"train.total_steps={STEPS}", f"train.prefill={PREFILL}",
        f"train.checkpoint_every={CHECKPOINT}", f"train.log_every={LOG}", "train.eval_every=0",
        "train.final_eval_episodes=1", "train.train_ratio=0.25", "seed=5"]
# PPO updates once per rollout: make one fit into the run after the checkpoint
ALGO_SETS = {"ppo": ["ppo.rollout_steps=16", "ppo.minibatch_size=8", "ppo.epochs=1"]}
VOLATILE = ("time", "wall_time", "steps_per_s")


def _stable(record: dict) -> dict:
    return {k: v for k, v in record.items() if not any(k == x or k.endswith("/" + x) or "/time/" in k for x in VOLATILE)}


def _train(out: Path, algo: str) -> int:
    argv = ["train", "--algo", algo, "--preset", "debug", "--out", str(out), "--no-progress"]
    for s in SETS + ALGO_SETS.get(algo, []):
        argv += ["--set", s]
    return cli_main(argv)


@pytest.mark.parametrize("algo", registry.names())
def test_trains_and_is_deterministic_on_the_fake_task(tmp_path, algo):
    runs = [tmp_path / "a", tmp_path / "b"]
    for out in runs:
        assert _train(out, algo) == 0
    a, b = (read_metrics(out / "metrics.jsonl") for out in runs)
    summary = json.loads((runs[0] / "train_summary.json").read_text())
    assert summary["algo"] == algo and summary["counters"]["step"] == STEPS
    assert summary["counters"]["updates"] >= 1, "the run must have trained"
    losses = [v for r in a for k, v in r.items() if k.endswith("_loss")]
    assert losses and all(np.isfinite(losses))
    assert any(k.startswith("train/time/") for r in a for k in r), "the trainer logs the phase times"
    assert [_stable(r) for r in a] == [_stable(r) for r in b], "same seed and config must give identical metrics"


@pytest.mark.parametrize("algo", registry.names())
def test_killed_after_a_checkpoint_resumes_to_the_end_and_evaluates(tmp_path, algo, monkeypatch):
    out = tmp_path / "run"
    train_killed_after_checkpoint(monkeypatch, lambda: _train(out, algo), CHECKPOINT)
    assert not (out / "train_summary.json").exists()
    assert (out / "checkpoints" / "latest").read_text().strip().endswith(str(CHECKPOINT))

    assert cli_main(["train", "--resume", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["counters"]["step"] == STEPS
    lines = read_metrics(out / "metrics.jsonl")
    periodic = [r["step"] for r in lines if "train/steps_per_s" in r]
    assert periodic == list(range(LOG, STEPS + 1, LOG)), "the log must have no gap and no duplicate step"
    assert cli_main(["eval", str(out), "--scenarios", "test", "--episodes", "1"]) == 0
    result = json.loads((out / "eval_test.json").read_text())
    assert result["algo"] == algo and result["summary"]["episodes"] == 1


def test_random_starts_reach_training_episodes_only(tmp_path):
    """``env.random_start=1``: every training episode starts along the road (logged as
    ``train/episode/start_m``), while the evaluation drives from the start as always."""
    out = tmp_path / "rs"
    argv = ["train", "--algo", "sac", "--preset", "debug", "--out", str(out), "--no-progress"]
    for s in SETS + ["env.random_start=1.0", "train.final_eval_episodes=2"]:
        argv += ["--set", s]
    assert cli_main(argv) == 0
    records = read_metrics(out / "metrics.jsonl")
    episodes = [r for r in records if "train/episode/return" in r]
    assert episodes and all(0.0 < r["train/episode/start_m"] <= 40.0 for r in episodes)
    evaluation = [r for r in records if "eval/return_mean" in r]
    assert evaluation and not any("start_m" in k for r in evaluation for k in r)
    assert json.loads((out / "config.json").read_text())["env"]["random_start"] == 1.0


def test_the_api_and_the_cli_start_a_run_the_same_way(tmp_path):
    """``dreamer_sac.train`` and ``dreamer-sac train`` share one start (training.run.start_run): the
    same config trains to the same metrics, and both write config.json and run_info.json."""
    import dreamer_sac

    algo = "dreamer-sac"
    assert _train(tmp_path / "cli", algo) == 0
    cfg = dreamer_sac.make_config(algo, "debug", SETS + ALGO_SETS.get(algo, []))
    summary = dreamer_sac.train(cfg, tmp_path / "api")
    assert summary["counters"]["step"] == STEPS
    runs = [tmp_path / "cli", tmp_path / "api"]
    cli_rows, api_rows = (read_metrics(out / "metrics.jsonl") for out in runs)
    assert [_stable(r) for r in cli_rows] == [_stable(r) for r in api_rows]
    cli_cfg, api_cfg = (json.loads((out / "config.json").read_text()) for out in runs)
    assert cli_cfg == api_cfg
    cli_info, api_info = (json.loads((out / "run_info.json").read_text()) for out in runs)
    assert set(cli_info) == set(api_info) >= {"precision", "device", "torch", "machine", "resumed"}
    assert cli_info["precision"] == api_info["precision"] == "fp32" and api_info["resumed"] is False


def test_validation_on_two_simulator_workers_is_validation_on_one(tmp_path):
    """train.eval_workers only changes wall time: the validations (3 episodes, 2 workers) and the
    final evaluation give the metrics one worker gives, so the same policy is selected."""
    extra = ["train.val_every=16", "train.val_from=16", "train.val_episodes=3", "train.final_eval_episodes=3"]
    for workers in (1, 2):
        argv = ["train", "--algo", "dreamer-sac", "--preset", "debug", "--out", str(tmp_path / f"w{workers}"),
                "--no-progress"]
        for s in SETS + extra + [f"train.eval_workers={workers}"]:
            argv += ["--set", s]
        assert cli_main(argv) == 0
    one, two = (read_metrics(tmp_path / f"w{w}" / "metrics.jsonl") for w in (1, 2))
    vals = [r for r in one if "val/return_mean" in r]
    assert len(vals) >= 2 and vals[0]["val/episodes"] == 3
    assert [_stable(r) for r in one] == [_stable(r) for r in two]
    assert (json.loads((tmp_path / "w1" / "selection.json").read_text())
            == json.loads((tmp_path / "w2" / "selection.json").read_text()))
