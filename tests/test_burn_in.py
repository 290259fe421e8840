"""Burn-in rows of the world model's segments (``train.burn_in``; issue 12, cause 4).

The sampled segment has K + T rows; the first K are filtered without gradient or loss, the T
trained rows continue from their last state (docs/world_model.md, *Burn-in*)."""

from __future__ import annotations

import math

import pytest
import torch

import dreamer_sac
from helpers import random_sequence_batch
from dreamer_sac.config import ConfigError
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.world_model import WorldModel, WorldModelConfig
from dreamer_sac.world_model.networks import preprocess_image

IMG = (3, 16, 16)
VEC, ACT = 7, 2
B, K, T = 3, 4, 6


def small_model(seed: int = 0) -> WorldModel:
    torch.manual_seed(seed)
    cfg = WorldModelConfig(cnn_depth=4, mlp_units=32, mlp_layers=2, deter=32, stoch=4, classes=4, hidden=32)
    return WorldModel(cfg, IMG, VEC, ACT)


def segment(seed: int = 1):
    """(B, K + T) rows; random_sequence_batch puts an episode start on row e + 1 = 3 + b % 7, so
    segment 1 starts a new episode exactly on row K = 4 and segments 0 and 2 do not."""
    bt = random_sequence_batch(B, K + T, IMG, VEC, ACT, seed=seed)
    assert bt.is_first[:, K].tolist() == [0.0, 1.0, 0.0]
    return bt


def test_time_slice_takes_the_same_rows_of_every_column():
    bt = segment()
    rows = bt.time_slice(K)
    assert rows.shape == (B, T) and rows.reward_parts == bt.reward_parts
    for name, col in rows.as_dict().items():
        assert torch.equal(col, bt.as_dict()[name][:, K:]), name
    assert bt.time_slice(1, 3).shape == (B, 2)


def test_trained_rows_continue_the_filter_of_the_whole_segment():
    """With burn-in the T posteriors are the last T of one filter over all K + T rows (modes, so
    deterministic); without it they start fresh, which differs wherever row K is no episode start."""
    wm = small_model()
    bt = segment()
    _, post, _ = wm.loss(bt, sample=False, burn_in=K)
    with torch.no_grad():
        full, _ = wm.observe(bt.image, bt.vector, bt.action, bt.is_first, sample=False)
    assert post.batch_shape == (B, T)
    torch.testing.assert_close(post.deter, full.deter[:, K:])
    torch.testing.assert_close(post.stoch, full.stoch[:, K:])
    _, fresh, _ = wm.loss(bt.time_slice(K), sample=False)
    gap = (fresh.deter - post.deter).abs().amax(-1)  # (B, T)
    assert gap[0, 0] > 1e-3 and gap[2, 0] > 1e-3  # context changed the state
    assert gap[1].max() == 0.0  # segment 1 resets on row K: its burn-in is another episode's


def test_losses_are_over_the_trained_rows_only():
    """The image term by hand: the decoder of the returned posteriors against the last T images,
    summed over pixels, averaged over B * T; and the burn-in images change the loss only through
    the state (segment 1, which resets on row K, not at all)."""
    wm = small_model()
    bt = segment()
    losses, post, _ = wm.loss(bt, sample=False, burn_in=K)
    with torch.no_grad():
        pred = wm.image_decoder(wm.feature(post))
        target = preprocess_image(bt.image[:, K:].reshape(-1, *IMG)).reshape(B, T, *IMG)
        by_hand = (pred - target).pow(2).sum() / (B * T) * wm.cfg.loss_scales["image"]
    torch.testing.assert_close(losses["image"], by_hand)
    other = bt.replace(image=torch.cat([torch.zeros_like(bt.image[:, :K]), bt.image[:, K:]], 1))
    _, post2, _ = wm.loss(other, sample=False, burn_in=K)
    assert (post2.deter[0] - post.deter[0]).abs().max() > 1e-4
    assert torch.equal(post2.deter[1], post.deter[1])


def test_burn_in_rows_run_forward_only_and_the_trained_rows_get_the_gradient():
    wm = small_model()
    seen = {"encoder": [], "decoder": []}
    hooks = [wm.image_encoder.register_forward_hook(
                 lambda m, i, o: seen["encoder"].append((torch.is_grad_enabled(), math.prod(i[0].shape[:-3])))),
             wm.image_decoder.register_forward_hook(
                 lambda m, i, o: seen["decoder"].append((torch.is_grad_enabled(), math.prod(i[0].shape[:-1]))))]
    before = [p.detach().clone() for p in wm.parameters()]
    post, metrics = wm.train_step(segment(), burn_in=K)
    for h in hooks:
        h.remove()
    assert seen["encoder"] == [(False, B * K), (True, B * T)]
    assert seen["decoder"] == [(True, B * T)]
    assert post.batch_shape == (B, T) and not post.deter.requires_grad
    assert metrics["grad_norm"] > 0 and any(not torch.equal(a, p) for a, p in zip(before, wm.parameters()))


@pytest.mark.parametrize("burn_in", [-1, K + T])
def test_a_burn_in_that_leaves_no_trained_rows_is_refused(burn_in):
    with pytest.raises(ValueError, match=f"burn_in={burn_in}"):
        small_model().loss(segment(), burn_in=burn_in)


@pytest.mark.parametrize("algo", ["dreamer-sac", "dreamerv3"])
def test_train_burn_in_reaches_both_world_model_agents(algo):
    """The agents sample K + T rows (terminal segments placed after the burn-in) and hand their
    actor-critic the last T rows, aligned with the T posteriors."""
    cfg = dreamer_sac.make_config(algo, "debug", ["train.burn_in=3"])
    agent = dreamer_sac.build_agent(cfg, "cpu")
    assert agent.burn_in == 3 and dreamer_sac.build_agent(dreamer_sac.make_config(algo, "debug"), "cpu").burn_in == 0
    wm = agent.world_model
    Bc, Tc = cfg.train.batch_size, cfg.train.seq_len
    replay = SequenceReplay(120, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    rows = random_sequence_batch(1, 120, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in rows.as_dict().items()})
    calls = []
    sample = replay.sample

    def spy(*args, **kwargs):
        out = sample(*args, **kwargs)
        calls.append((args[:2], kwargs.get("burn_in"), out))
        return out

    replay.sample = spy
    batch, post, _ = agent.world_model_step(replay)
    (shape, burn_in, sampled), = calls
    assert shape == (Bc, 3 + Tc) and burn_in == 3
    assert batch.shape == (Bc, Tc) and post.batch_shape == (Bc, Tc)
    assert torch.equal(batch.vector, sampled.vector[:, 3:]) and torch.equal(batch.action, sampled.action[:, 3:])
    assert agent.update(replay)  # the whole iteration runs on the T rows


def test_burn_in_config_is_checked():
    with pytest.raises(ConfigError, match="burn_in"):
        dreamer_sac.make_config("dreamer-sac", "debug", ["train.burn_in=-1"])
    with pytest.raises(ConfigError, match=r"replay_capacity=20.*burn_in \+ train.seq_len = 12"):
        dreamer_sac.make_config("dreamer-sac", "debug", ["train.burn_in=4", "train.replay_capacity=20"])
    assert dreamer_sac.make_config("dreamer-sac", "paper").train.burn_in == 0  # the paper: no burn-in
