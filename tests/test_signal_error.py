"""benchmarks/signal_error.py (issue 46): rank correlation of each uncertainty signal with the world
model's real error along open-loop rollouts, on a debug-preset run made without the simulator."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
from fake_runs import make_untrained_run
from helpers import random_sequence_batch



def _load_benchmark():
    """benchmarks/signal_error.py by file path (the benchmarks folder is not put on sys.path: its
    module names may shadow the standard library's)."""
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "signal_error.py"
    spec = importlib.util.spec_from_file_location("benchmark_signal_error", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


signal_error = _load_benchmark()

pytestmark = pytest.mark.usefixtures("one_thread")


def test_spearman_hand_computed():
    # one swapped pair of 4: rho = 1 - 6 * sum d^2 / (n (n^2 - 1)) = 1 - 6 * 2 / 60
    assert signal_error.spearman([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(0.8)
    assert signal_error.spearman([4, 3, 2, 1], [1, 2, 3, 4]) == pytest.approx(-1.0)
    # a tie shares its mean rank: ranks (0.5, 0.5, 2) against (0, 1, 2) -> 1.5 / sqrt(1.5 * 2)
    assert signal_error.spearman([1, 1, 2], [1, 2, 3]) == pytest.approx(1.5 / np.sqrt(3.0))
    assert signal_error.average_ranks(np.array([3.0, 1.0, 3.0, 2.0])).tolist() == [2.5, 0.0, 2.5, 1.0]
    assert signal_error.spearman([1, 1, 1], [1, 2, 3]) is None  # constant side
    assert signal_error.spearman([1, 2, np.nan], [1, 2, 3]) is None  # fewer than 3 finite pairs
    # monotone transforms do not change it
    x = np.random.default_rng(0).normal(size=50)
    y = x + np.random.default_rng(1).normal(size=50)
    assert signal_error.spearman(np.exp(x), y ** 3) == pytest.approx(signal_error.spearman(x, y))


def test_signal_error_on_a_debug_run_writes_json(tmp_path):
    from dreamer_sac.replay import SequenceReplay

    run = make_untrained_run(tmp_path / "run", sets=["world_model.prior_heads=2", "world_model.kl_head=true"])
    import dreamer_sac

    agent = dreamer_sac.load(run, device="cpu").agent
    wm = agent.world_model
    image = wm.image_shape
    replay = SequenceReplay(120, image, wm.vector_dim, wm.action_dim, seed=0)
    batch = random_sequence_batch(1, 120, image, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    replay.save(run / "replay")
    out = tmp_path / "signal_error.json"
    assert signal_error.main(["--run", str(run), "--out", str(out), "--horizon", "3", "--trajectories", "12",
                              "--context", "2", "--batch-size", "5"]) == 0
    result = json.loads(out.read_text())
    assert result["signals"] == ["entropy", "disagreement", "kl_head"]
    assert result["depth"] == [0, 1, 2, 3] and result["num_trajectories"] == 12
    assert result["cosine_error_mean"][0] == 0.0  # depth 0 is the start state itself
    for name in result["signals"]:
        assert len(result["signal_mean"][name]) == 4
        for err in ("reward_error", "cosine_error"):
            sp = result["spearman"][name][err]
            assert len(sp["per_depth"]) == 4
            assert sp["pooled"] is None or -1.0 <= sp["pooled"] <= 1.0
        assert result["spearman"][name]["cosine_error"]["per_depth"][0] is None  # no error at depth 0
        assert result["signal_error_rank_correlation"][name] == result["spearman"][name]["reward_error"]["pooled"]
    assert result["step"] == 7 and result["preset"] == "debug"
    # the signals are those of imagination: depth 0 is the prior at the start's h
    from dreamer_sac.experiments.bias import load_replay

    again = signal_error.signal_error(agent, load_replay(run), horizon=3, num_trajectories=12, context=2, batch_size=12)
    for name in result["signals"]:  # the windows depend on the seed, not on the batch size
        np.testing.assert_allclose(again["signal_mean"][name], result["signal_mean"][name], rtol=1e-5, atol=1e-6)


def test_heads_fitted_post_hoc_lower_their_training_losses_and_touch_nothing_else(tmp_path):
    """A run trained without uncertainty heads gets them on its frozen model: the world model's
    own loss (which includes the heads' terms once they exist) falls for both heads, and every other
    parameter stays bit-identical."""
    import torch

    import dreamer_sac
    from dreamer_sac.replay import SequenceReplay

    # free nats 0: an untrained posterior is near its prior, so the heads' KL lies below the
    # default 1 nat, where the clamp stops the gradient (a trained model's sharp posterior does not)
    run = make_untrained_run(tmp_path / "run", sets=["world_model.free_nats=0"])
    agent = dreamer_sac.load(run, device="cpu").agent
    wm = agent.world_model
    assert wm.available_signals() == ("entropy",)
    before = {k: v.clone() for k, v in wm.state_dict().items()}
    replay = SequenceReplay(200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    batch = random_sequence_batch(1, 200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    probe = random_sequence_batch(4, 16, wm.image_shape, wm.vector_dim, wm.action_dim, seed=1)

    record = signal_error.fit_uncertainty_heads(agent, replay, prior_heads=3, steps=0, window=20, seed=0)
    assert record["fitted"] == ["prior_heads", "kl_head"] and record["prior_heads"] == 3
    assert wm.available_signals() == ("entropy", "disagreement", "kl_head")
    torch.manual_seed(0)
    start = wm.loss(probe, sample=False)[2]
    # the fit's own record and a second call: the heads exist now, nothing more is fitted
    wm.rssm.prior_ensemble, wm.rssm.kl_head = None, None
    record = signal_error.fit_uncertainty_heads(agent, replay, prior_heads=3, steps=300, batch_rows=256, window=20,
                                                lr=3e-3, seed=0)
    assert record["loss_end"]["prior_heads"] < record["loss_start"]["prior_heads"]
    assert record["loss_end"]["kl_head"] < record["loss_start"]["kl_head"]
    torch.manual_seed(0)
    end = wm.loss(probe, sample=False)[2]
    assert end["prior_heads_loss"] < start["prior_heads_loss"] and end["kl_head_loss"] < start["kl_head_loss"]
    for k, v in before.items():
        assert torch.equal(wm.state_dict()[k], v), k
    assert signal_error.fit_uncertainty_heads(agent, replay, prior_heads=3, steps=5)["fitted"] == []


def test_cli_fits_heads_on_a_run_without_them(tmp_path):
    import dreamer_sac
    from dreamer_sac.replay import SequenceReplay

    run = make_untrained_run(tmp_path / "run")
    wm = dreamer_sac.load(run, device="cpu").agent.world_model
    replay = SequenceReplay(120, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    batch = random_sequence_batch(1, 120, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    replay.save(run / "replay")
    out = tmp_path / "s.json"
    assert signal_error.main(["--run", str(run), "--out", str(out), "--horizon", "2", "--trajectories", "6",
                              "--context", "2", "--fit-heads", "2", "--fit-steps", "3"]) == 0
    result = json.loads(out.read_text())
    assert result["signals"] == ["entropy", "disagreement", "kl_head"]
    assert result["heads_fitted_post_hoc"]["fitted"] == ["prior_heads", "kl_head"]
    assert result["heads_fitted_post_hoc"]["steps"] == 3
    with pytest.raises(SystemExit):
        signal_error.main(["--run", str(run), "--out", str(out), "--fit-heads", "1"])
