"""Dreamer-SAC's iteration (paper Alg. 1) at tiny sizes, without the simulator."""

from __future__ import annotations

import gc
import weakref

import numpy as np
import pytest
import torch
from helpers import filled_replay, random_sequence_batch

from dreamer_sac.agents import dreamer_sac as ds
from dreamer_sac.agents.config import DreamerSACConfig, SACConfig
from dreamer_sac.agents.dreamer_sac import DreamerSACAgent, build_sac_rows, real_transitions
from dreamer_sac.agents.world_model_agent import Rollout
from dreamer_sac.data import start_mask
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.utils import timing

IMAGE = (5, 16, 16)
B, T = 3, 6


pytestmark = pytest.mark.usefixtures("one_thread")


def tiny_agent(horizon=3, use_real=True, td_target="nstep", seed=0, **wm_fields) -> DreamerSACAgent:
    torch.manual_seed(seed)
    wm = WorldModelConfig(cnn_depth=2, mlp_units=16, mlp_layers=1, deter=16, stoch=4, classes=4, hidden=16,
                          reward_bins=31, decoder_proj="bottleneck", **wm_fields)
    return DreamerSACAgent(wm, SACConfig(units=16, layers=1), DreamerSACConfig(horizon, use_real, td_target),
                           IMAGE, 125, 2, batch_size=B, seq_len=T, device="cpu")




def test_real_transitions_pick_valid_rows_and_next_states():
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=1)
    feat = torch.arange(B * T, dtype=torch.float32).reshape(B, T, 1)
    real = real_transitions(feat, batch)
    s, a, r, c, s_next = real.state, real.action, real.reward, real.cont, real.next_state
    valid = (batch.is_last[:, :-1] == 0) & (batch.is_first[:, 1:] == 0)
    assert s.shape[0] == int(valid.sum())
    torch.testing.assert_close(s_next.squeeze(-1), s.squeeze(-1) + 1)  # s_{t+1} is the next row
    torch.testing.assert_close(r, batch.reward[:, :-1][valid])
    torch.testing.assert_close(c, 1.0 - batch.terminated[:, :-1][valid])
    assert (c == 0).any(), "the helper batch has terminations; they must reach the targets"


def test_imagined_rows_count_and_real_targets(monkeypatch):
    agent = tiny_agent(horizon=4)
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=2)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    monkeypatch.setattr(agent.sac, "soft_value", lambda feat: torch.full(feat.shape[:-1], 2.0))
    rows = build_sac_rows(agent, post, batch)
    valid = (batch.is_last[:, :-1] == 0) & (batch.is_first[:, 1:] == 0)
    assert rows.n_real == int(valid.sum())
    live = int(start_mask(batch).sum())
    assert 0 < live < B * T, "the helper batch must hold terminal observations"
    assert rows.n_starts_masked == B * T - live
    assert rows.n_imagined == live * 4  # every live posterior state starts an H-step rollout
    assert rows.critic_feat.shape == (rows.n_real + rows.n_imagined, agent.world_model.feature_dim)
    assert rows.critic_feat.requires_grad is False  # SAC sees stop-gradient latents
    # Eq. 18 with V = 2: y = r + 0.99 c 2
    expected = batch.reward[:, :-1][valid] + 0.99 * (1 - batch.terminated[:, :-1][valid]) * 2.0
    torch.testing.assert_close(rows.critic_target[: rows.n_real], expected)


@pytest.mark.parametrize("n", [2, 4])
def test_real_nstep_targets_follow_the_stored_rows(monkeypatch, n):
    """dreamer_sac.real_nstep = n: each real row's target against a loop over the stored rows, in
    real_transitions' order; the imagined rows keep Eq. 19."""
    agent = tiny_agent(horizon=2)
    agent.cfg.real_nstep = n
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=2)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    monkeypatch.setattr(agent.sac, "soft_value", lambda feat: torch.full(feat.shape[:-1], 2.0))
    rows = build_sac_rows(agent, post, batch)
    link = (batch.is_last[:, :-1] == 0) & (batch.is_first[:, 1:] == 0)
    expected = []
    for b in range(B):
        for t in range(T - 1):
            if not link[b, t]:
                continue
            y, disc, i = 0.0, 1.0, t
            while i < T - 1 and link[b, i] and i - t < n:
                y += disc * float(batch.reward[b, i])
                disc *= 0.99 * float(batch.cont[b, i])
                i += 1
            expected.append(y + disc * 2.0)
    assert rows.n_real == len(expected) == int(link.sum())
    torch.testing.assert_close(rows.critic_target[: rows.n_real], torch.tensor(expected))
    assert (batch.terminated[:, :-1][link] == 1).any(), "the helper batch must cut a return with a termination"
    agent.cfg.real_nstep = 1
    ref = build_sac_rows(agent, post, batch)
    one = batch.reward[:, :-1][link] + 0.99 * batch.cont[:, :-1][link] * 2.0
    torch.testing.assert_close(ref.critic_target[: ref.n_real], one)  # n = 1: Eq. 18


def test_real_nstep_needs_real_rows():
    from dreamer_sac.config import ConfigError
    with pytest.raises(ConfigError, match="real_nstep=3 with dreamer_sac.use_real=False"):
        DreamerSACConfig(horizon=5, use_real=False, real_nstep=3).validate()
    with pytest.raises(ConfigError, match="real_nstep"):
        DreamerSACConfig(real_nstep=0).validate()


@pytest.mark.parametrize("horizon,use_real,n_real_zero,per_start", [(0, True, False, 0), (2, False, True, 2)])
def test_horizon_zero_is_real_only_and_use_real_false_is_imagined_only(horizon, use_real, n_real_zero, per_start):
    agent = tiny_agent(horizon=horizon, use_real=use_real)
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=3)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    rows = build_sac_rows(agent, post, batch)
    assert (rows.n_real == 0) == n_real_zero
    assert rows.n_imagined == int(start_mask(batch).sum()) * per_start
    assert rows.critic_feat.shape[0] == rows.n_real + rows.n_imagined


def test_imagined_targets_wiring_hand_computed(monkeypatch):
    """Fixed rollout with a continue of 0 in the middle: targets must be Eq. 19 per start, N_k = H - k."""
    agent = tiny_agent(horizon=3)
    batch = random_sequence_batch(1, 4, IMAGE, 125, 2, seed=4)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    N, F = 4, agent.world_model.feature_dim
    rewards = torch.tensor([[1.0] * N, [2.0] * N, [3.0] * N])
    conts = torch.tensor([[1.0] * N, [0.0] * N, [1.0] * N])
    conts[:, 0] = 1.0  # start 0 never terminates
    feats = torch.zeros(4, N, F)
    fixed = Rollout(feats, torch.zeros(3, N, 2), torch.zeros(3, N, 2), rewards, conts)
    monkeypatch.setattr(agent, "imagine", lambda policy, start, h: fixed)
    monkeypatch.setattr(agent.sac, "soft_value", lambda feat: torch.full(feat.shape[:-1], 10.0))
    agent.cfg.use_real = False
    rows = build_sac_rows(agent, post, batch)
    y = rows.critic_target.reshape(3, N)
    g = 0.99
    # start 0 (all continues 1): y_0 = 1 + g 2 + g^2 3 + g^3 10; y_1 = 2 + g 3 + g^2 10; y_2 = 3 + g 10
    torch.testing.assert_close(y[:, 0], torch.tensor([1 + g * 2 + g ** 2 * 3 + g ** 3 * 10, 2 + g * 3 + g ** 2 * 10,
                                                      3 + g * 10]))
    # other starts (c_1 = 0): y_0 = 1 + g 2 (nothing after the termination), y_1 = 2, y_2 = 3 + g 10
    torch.testing.assert_close(y[:, 1], torch.tensor([1 + g * 2, 2.0, 3 + g * 10]))
    # ablation A7 (1-step): y_k = r_k + g c_k V(s_{k+1})
    agent.cfg.td_target = "1step"
    y1 = build_sac_rows(agent, post, batch).critic_target.reshape(3, N)
    torch.testing.assert_close(y1[:, 1], torch.tensor([1 + g * 10, 2.0, 3 + g * 10]))


def test_update_runs_and_imagined_data_is_discarded(monkeypatch):
    agent = tiny_agent(horizon=2)
    replay = filled_replay()
    captured = []
    original = ds.build_sac_rows

    def spy(*args, **kwargs):
        rows = original(*args, **kwargs)
        captured.append(weakref.ref(rows.critic_feat))
        return rows

    monkeypatch.setattr(ds, "build_sac_rows", spy)
    before = [p.detach().clone() for p in agent.sac.critic.parameters()]
    metrics = agent.update(replay)
    timing.clear()
    metrics = agent.update(replay)
    phases = timing.pop()
    gc.collect()
    assert len(captured) == 2 and all(ref() is None for ref in captured), "imagined rows must not outlive the update"
    assert metrics["sac/imagined_rows"] == B * T * 2
    assert all(np.isfinite(v) for v in metrics.values())
    for key in ("wm/total_loss", "sac/critic_loss", "sac/q_mean", "sac/q_std", "sac/alpha", "sac/entropy"):
        assert key in metrics, key
    assert {"sample", "world_model", "real_targets", "imagination", "critic", "actor"} == set(phases)
    assert any(not torch.equal(b, p) for b, p in zip(before, agent.sac.critic.parameters()))


def test_actor_critic_updates_repeat_the_sac_step_on_one_world_model_batch(monkeypatch):
    """dreamer_sac.actor_critic_updates=3: one world-model update, then three SAC updates, each on rows
    built anew (fresh rollouts of the current actor, so the critic's inputs differ between them)."""
    agent = tiny_agent(horizon=2)
    agent.cfg.actor_critic_updates = 3
    replay = filled_replay()
    wm_steps, sac_rows = [], []
    wm_step, sac_update = agent.world_model.train_step, agent.sac.update
    monkeypatch.setattr(agent.world_model, "train_step", lambda batch, **kw: wm_steps.append(1) or wm_step(batch, **kw))
    monkeypatch.setattr(agent.sac, "update", lambda rows: sac_rows.append(rows.critic_feat.clone()) or sac_update(rows))
    metrics = agent.update(replay)
    assert len(wm_steps) == 1 and len(sac_rows) == 3
    n_real = int(metrics["sac/real_rows"])
    assert all(r.shape == sac_rows[0].shape for r in sac_rows) and sac_rows[0].shape[0] == n_real + B * T * 2
    # the real rows are the same posterior features every time; the imagined ones come from the actor
    # after each update (its parameters changed), so they differ
    assert all(torch.equal(r[:n_real], sac_rows[0][:n_real]) for r in sac_rows)
    assert not torch.equal(sac_rows[1][n_real:], sac_rows[2][n_real:])
    with pytest.raises(Exception, match="actor_critic_updates"):
        DreamerSACConfig(actor_critic_updates=0).validate()


def test_act_filters_state_and_eval_is_deterministic():
    agent = tiny_agent()
    rng = np.random.default_rng(0)
    obs = {"image": rng.integers(0, 255, (2, *IMAGE), dtype=np.uint8), "vector": rng.normal(size=(2, 125)).astype(np.float32)}
    a1, state = agent.act(obs, np.zeros((2, 2), np.float32), np.array([True, True]), None, explore=False)
    assert a1.shape == (2, 2) and np.all(np.abs(a1) <= 1)
    assert state.deter.shape == (2, agent.world_model.cfg.deter)
    a2, _ = agent.act(obs, np.zeros((2, 2), np.float32), np.array([True, True]), None, explore=False)
    # the posterior sample is stochastic, but the actor's mean on the same latent is deterministic
    torch.manual_seed(0)
    b1, s1 = agent.act(obs, a1, np.array([False, False]), state, explore=False)
    torch.manual_seed(0)
    b2, s2 = agent.act(obs, a1, np.array([False, False]), state, explore=False)
    np.testing.assert_array_equal(b1, b2)
    torch.testing.assert_close(s1.deter, s2.deter)
    # the recurrent state moved on from the first step
    assert not torch.allclose(s1.deter, state.deter)


def test_keep_freed_memory_switch(monkeypatch):
    import sys

    from dreamer_sac.utils.memory import keep_freed_memory

    monkeypatch.setenv("DREAMER_SAC_KEEP_FREED_MEMORY", "0")
    assert keep_freed_memory() is False  # opt-out honoured
    monkeypatch.delenv("DREAMER_SAC_KEEP_FREED_MEMORY")
    assert keep_freed_memory() is sys.platform.startswith("linux")  # glibc accepts both mallopt calls


def test_terminal_starts_are_masked_and_the_switch_restores_every_start():
    """Issue 12, cause 2: no rollout starts at the final observation of a terminated episode."""
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=2)
    dead = (start_mask(batch) == 0)
    # the dead starts are exactly the is_last rows whose previous row terminated
    expected = torch.zeros(B, T, dtype=torch.bool)
    expected[:, 1:] = (batch.is_last[:, 1:] > 0) & (batch.terminated[:, :-1] > 0)
    assert torch.equal(dead, expected) and dead.any()
    agent = tiny_agent(horizon=2)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    masked = build_sac_rows(agent, post, batch)
    # the imagined rows at k = 0 are the features of exactly the live starts, in order
    feat = agent.world_model.feature(post).detach().reshape(B * T, -1)
    k0 = masked.critic_feat[masked.n_real: masked.n_real + masked.n_imagined // 2]
    torch.testing.assert_close(k0, feat[~dead.reshape(-1)])
    agent.cfg.mask_terminal_starts = False
    full = build_sac_rows(agent, post, batch)
    assert full.n_imagined == B * T * 2 and full.n_starts_masked == 0


def test_reach_weighting_weighs_imagined_rows_by_the_product_of_earlier_continues(monkeypatch):
    """Issue 12, cause 3: imagined row k weighs prod_{j<k} c_j; real rows weigh 1."""
    agent = tiny_agent(horizon=3)
    agent.cfg.imagined_weighting = "reach"
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=4)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    conts = torch.tensor([0.5, 0.2, 0.9])

    def heads(feat, action, next_feat=None):  # continue 0.5, 0.2, 0.9 at k = 0, 1, 2 for every start
        shape = feat.shape[:-1]
        c = conts.view(-1, *([1] * (len(shape) - 1))).expand(shape)
        return {"reward": torch.zeros(shape), "cont": c}

    monkeypatch.setattr(agent.world_model, "heads", heads)
    rows = build_sac_rows(agent, post, batch)
    n = rows.n_imagined // 3
    assert torch.all(rows.weight[: rows.n_real] == 1.0)
    imag = rows.weight[rows.n_real:].reshape(3, n)
    for k, w in enumerate([1.0, 0.5, 0.5 * 0.2]):
        torch.testing.assert_close(imag[k], torch.full((n,), w))
    agent.cfg.imagined_weighting = "none"
    assert build_sac_rows(agent, post, batch).weight is None


def test_configs_saved_before_issue_12_load_with_the_old_behaviour():
    """A saved config without the issue-12 fields rebuilds the old decode, starts and SAC target."""
    from dreamer_sac.presets import LEGACY_DEFAULTS, config_from_dict, resolve

    new = resolve("dreamer-sac", "debug").to_dict()
    assert new["world_model"]["twohot_decode"] == "expected" and new["dreamer_sac"]["mask_terminal_starts"]
    old = {k: dict(v) if isinstance(v, dict) else v for k, v in new.items()}
    for dotted in LEGACY_DEFAULTS:
        block, name = dotted.split(".")
        del old[block][name]
    cfg = config_from_dict(old)
    assert cfg.world_model.twohot_decode == "symexp_mean"
    assert cfg.dreamer_sac.mask_terminal_starts is False and cfg.sac_baseline.target_encoder is False
    assert new["world_model"]["norm_precision"] == "auto" and cfg.world_model.norm_precision == "autocast"  # issue 15
    assert config_from_dict(new).to_dict() == new  # a current config is rebuilt exactly


def test_next_state_heads_score_each_imagined_transition_at_the_state_it_leads_to():
    """world_model.head_input='next_state': r_k, c_k of the rollout come from the heads at s_{k+1}
    (not at s_k), and a whole Dreamer-SAC iteration runs on them."""
    agent = tiny_agent(horizon=3, head_input="next_state")
    wm = agent.world_model
    with torch.no_grad():
        for head in (wm.r_eff_head, wm.r_lane_head, wm.r_term_head):
            head.out.weight.normal_(0.0, 0.3)
    batch = random_sequence_batch(1, 4, IMAGE, 125, 2, seed=4)
    post, _ = wm.observe(batch.image, batch.vector, batch.action, batch.is_first)
    start = post.flatten().detach()
    torch.manual_seed(0)
    roll = agent.imagine(agent.imagination_policy, start, 3)
    with torch.no_grad():
        at_next = wm.heads(None, None, roll.feat[1:])
        at_start = wm.heads(None, None, roll.feat[:-1])
    torch.testing.assert_close(roll.reward, at_next["reward"])
    torch.testing.assert_close(roll.cont, at_next["cont"])
    assert not torch.allclose(roll.reward, at_start["reward"])
    metrics = agent.update(filled_replay())
    assert all(np.isfinite(v) for v in metrics.values())
    assert metrics["sac/imagined_rows"] == B * T * 3
