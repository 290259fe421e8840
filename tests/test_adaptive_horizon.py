"""Issue 46: the adaptive imagination horizon (docs/adaptive_horizon.md) -- the masked Eq. 19
targets, the stopping rule, the threshold, the uncertainty heads and the agent's wiring."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import filled_replay, random_sequence_batch, tiny_world_model_config

import dreamer_sac
from dreamer_sac.agents.config import DreamerSACConfig, SACConfig
from dreamer_sac.agents.dreamer_sac import (AdaptiveRollout, DreamerSACAgent, HorizonThreshold, build_sac_rows,
                                            horizon_stats)
from dreamer_sac.agents.targets import imagined_nstep_targets, rollout_stops, stopped_nstep_targets
from dreamer_sac.config import ConfigError
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.model import WorldModel
from dreamer_sac.world_model.rssm import PriorEnsemble, mean_pairwise_jsd

pytestmark = pytest.mark.usefixtures("one_thread")

G = 0.99
IMAGE = (5, 16, 16)
B, T = 3, 6


# ----------------------------------------------------------------------------- targets (Eq. 19 cut at S)
def batch_of_stops():
    """Five rollouts of L = 3 steps, r = (1, 2, 3) each, with stops 3 (= H_max), 0, 2, 2 (c_0 = 0), 1."""
    rewards = torch.tensor([[1.0], [2.0], [3.0]]).expand(3, 5).clone()
    conts = torch.ones(3, 5)
    conts[0, 3] = 0.0
    stops = torch.tensor([3, 0, 2, 2, 1])
    boot = torch.tensor([10.0, 4.0, 7.0, 7.0, 5.0])  # V(s_S) of each rollout
    return rewards, conts, boot, stops


def test_stopped_targets_hand_computed_with_mixed_stops():
    rewards, conts, boot, stops = batch_of_stops()
    y, mask = stopped_nstep_targets(rewards, conts, boot, stops, G)
    expected = torch.tensor([
        # S = 3: the fixed-H target, N_k = 3 - k
        [1 + G * 2 + G ** 2 * 3 + G ** 3 * 10, 2 + G * 3 + G ** 2 * 10, 3 + G * 10],
        # S = 0: no imagined row from this start
        [0.0, 0.0, 0.0],
        # S = 2: N_0 = 2, N_1 = 1, bootstrap V(s_2) = 7; row 2 masked
        [1 + G * 2 + G ** 2 * 7, 2 + G * 7, 0.0],
        # S = 2 with c_0 = 0: y_0 = r_0, nothing after the predicted end
        [1.0, 2 + G * 7, 0.0],
        # S = 1: y_0 = r_0 + g V(s_1)
        [1 + G * 5, 0.0, 0.0],
    ]).T
    torch.testing.assert_close(y, expected)
    assert mask.T.tolist() == [[True] * 3, [False] * 3, [True, True, False], [True, True, False], [True, False, False]]


def test_a_stop_at_h_max_is_bitwise_the_fixed_horizon_target():
    g = torch.Generator().manual_seed(0)
    r, c = torch.randn(5, 7, generator=g), (torch.rand(5, 7, generator=g) > 0.2).float()
    v = torch.randn(6, 7, generator=g)
    y, mask = stopped_nstep_targets(r, c, v[-1], torch.full((7,), 5), G)
    assert torch.equal(y, imagined_nstep_targets(r, c, v, G)) and bool(mask.all())


def test_stopped_targets_against_a_loop_per_rollout():
    g = torch.Generator().manual_seed(1)
    L, N = 6, 40
    r, c = torch.randn(L, N, generator=g), (torch.rand(L, N, generator=g) > 0.15).float()
    boot, stops = torch.randn(N, generator=g), torch.randint(0, L + 1, (N,), generator=g)
    y, mask = stopped_nstep_targets(r, c, boot, stops, G)
    for n in range(N):
        S = int(stops[n])
        for k in range(L):
            if k >= S:
                assert y[k, n] == 0.0 and not mask[k, n]
                continue
            acc, disc = 0.0, 1.0
            for i in range(S - k):
                acc += disc * float(r[k + i, n])
                disc *= G * float(c[k + i, n])
            assert float(y[k, n]) == pytest.approx(acc + disc * float(boot[n]), rel=1e-5, abs=1e-5)


def test_no_gradient_reaches_the_masked_steps():
    rewards, conts, boot, stops = batch_of_stops()
    rewards, conts, boot = (x.clone().requires_grad_(True) for x in (rewards, conts, boot))
    y, mask = stopped_nstep_targets(rewards, conts, boot, stops, G)
    y[mask].sum().backward()
    after = ~mask  # k >= S
    assert torch.all(rewards.grad[after] == 0) and torch.all(conts.grad[after] == 0)
    assert torch.all(rewards.grad[mask] > 0)
    assert boot.grad[1] == 0 and torch.all(boot.grad[[0, 2, 4]] > 0)  # S = 0: its bootstrap is unused
    assert boot.grad[3] == pytest.approx(G)  # c_0 = 0: only y_1 = 2 + g V reads it


def test_rollout_stops_take_the_first_crossing():
    tau = 1.0
    u = torch.tensor([[0.5, 2.0, 0.5, 0.5, 0.5, float("nan")],
                      [0.5, 0.5, 3.0, 0.5, 0.5, 0.5],
                      [0.5, 0.5, 0.5, 0.5, 0.5, 0.5],
                      [0.5, 0.5, 0.5, 9.0, 0.5, 0.5]])  # (L + 1 = 4, 6)
    # crossing at 1, at 0, at 2 (later ones ignored), none, at 3 = L (nothing left to cut), NaN at 0
    assert rollout_stops(u, tau).tolist() == [3, 0, 1, 3, 3, 0]
    assert rollout_stops(u[:1], tau).tolist() == [0] * 6  # L = 0


def test_threshold_is_an_ema_of_the_scaled_quantile():
    th = HorizonThreshold(quantile=0.5, factor=2.0, ema=0.9)
    tau, ref = th.update(torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0]))
    assert (float(tau), float(ref)) == (6.0, 3.0)  # the first batch: factor * median
    tau, ref = th.update(torch.tensor([[1.0, 1.0], [1.0, 1.0]]))
    assert float(ref) == 1.0 and float(tau) == pytest.approx(0.9 * 6.0 + 0.1 * 2.0)
    assert float(HorizonThreshold(0.9, 1.0, 0.0).update(torch.arange(11.0))[0]) == pytest.approx(9.0)


# ----------------------------------------------------------------------------- uncertainty heads
def test_mean_pairwise_jsd_hand_computed():
    ln = math.log
    one_hot = torch.tensor([[[1.0, 0.0]], [[0.0, 1.0]]])  # K = 2, one variable, two classes
    assert float(mean_pairwise_jsd(one_hot)) == pytest.approx(ln(2))
    p, q = [0.5, 0.5], [1.0, 0.0]  # M = (0.75, 0.25)
    jsd_pq = 0.5 * (0.5 * ln(0.5 / 0.75) + 0.5 * ln(0.5 / 0.25)) + 0.5 * ln(1 / 0.75)
    three = torch.tensor([[p], [q], [p]])  # pairs (p, q), (p, p), (q, p)
    assert float(mean_pairwise_jsd(three)) == pytest.approx(2 * jsd_pq / 3)
    # independent variables add; equal heads agree exactly; batch dims lead
    two_vars = torch.tensor([[p, [1.0, 0.0]], [q, [0.0, 1.0]]])
    assert float(mean_pairwise_jsd(two_vars)) == pytest.approx(jsd_pq + ln(2))
    same = torch.softmax(torch.randn(4, 1, 3, 5), -1).expand(4, 3, 3, 5)
    assert torch.all(mean_pairwise_jsd(same).abs() < 1e-5) and mean_pairwise_jsd(same).shape == (4,)
    with pytest.raises(ValueError, match="K >= 2"):
        mean_pairwise_jsd(one_hot[:1])


def test_prior_ensemble_is_k_independent_heads():
    torch.manual_seed(0)
    ens = PriorEnsemble(3, 8, 6, 5)
    x = torch.randn(2, 4, 8)
    out = ens(x)
    assert out.shape == (2, 4, 3, 5)
    for i in range(3):
        h = torch.nn.functional.linear(x, ens.inp.weight[i * 6:(i + 1) * 6])
        h = torch.nn.functional.silu(torch.nn.functional.layer_norm(h, (6,), ens.norm_weight[i], ens.norm_bias[i]))
        torch.testing.assert_close(out[..., i, :], h @ ens.out_weight[i] + ens.out_bias[i])


def wm_with(**fields) -> WorldModel:
    torch.manual_seed(0)
    return WorldModel(dataclasses.replace(tiny_world_model_config(), **fields), IMAGE, 125, 2)


def test_uncertainty_heads_train_on_real_rows_and_leave_the_representation_alone():
    wm = wm_with(prior_heads=3, kl_head=True, free_nats=0.0)
    assert wm.available_signals() == ("entropy", "disagreement", "kl_head")
    batch = random_sequence_batch(2, 6, IMAGE, 125, 2, seed=0)
    losses, post, _ = wm.loss(batch)
    # the extra priors' loss is the dynamics term of each head, scaled like the prior's
    kl_i = wm.rssm.dist.kl(post.logits.detach().unsqueeze(-3), wm.rssm.ensemble_stats(post.deter.detach())["logits"])
    torch.testing.assert_close(losses["prior_heads"], wm.cfg.kl_dyn_scale * kl_i.mean())
    for name, module in (("prior_heads", wm.rssm.prior_ensemble), ("kl_head", wm.rssm.kl_head)):
        wm.zero_grad(set_to_none=True)
        losses[name].backward(retain_graph=True)
        assert all(p.grad is None for p in wm.representation_parameters()
                   if not any(p is q for q in module.parameters())), name
        assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters()), name


def test_heads_off_add_no_parameters_and_on_leave_the_other_initialisation_unchanged():
    plain, heads = wm_with(), wm_with(prior_heads=2, kl_head=True)
    extra = set(heads.state_dict()) - set(plain.state_dict())
    assert extra and all(k.startswith(("rssm.prior_ensemble.", "rssm.kl_head.")) for k in extra)
    assert not any("prior_ensemble" in k or "kl_head" in k for k in plain.state_dict())
    for k, v in plain.state_dict().items():
        assert torch.equal(v, heads.state_dict()[k]), k  # built under a forked RNG
    assert plain.available_signals() == ("entropy",)
    with pytest.raises(ValueError, match="prior_heads >= 2"):
        plain.uncertainty(torch.zeros(3, plain.cfg.deter), "disagreement")


# ----------------------------------------------------------------------------- config
@pytest.mark.parametrize("sets,match", [
    (["dreamer_sac.horizon_mode=sometimes"], r"dreamer_sac.horizon_mode='sometimes': allowed values are \['fixed', 'adaptive'\]"),
    (["dreamer_sac.max_horizon=0"], r"dreamer_sac.max_horizon=0: must be >= 1"),
    (["dreamer_sac.uncertainty=ensemble"], r"dreamer_sac.uncertainty='ensemble': allowed values"),
    (["dreamer_sac.threshold_quantile=1.5"], r"dreamer_sac.threshold_quantile=1.5: must be in \[0, 1\]"),
    (["dreamer_sac.threshold_factor=0"], r"dreamer_sac.threshold_factor=0(.0)?: must be > 0"),
    (["dreamer_sac.threshold_ema=1"], r"dreamer_sac.threshold_ema=1(.0)?: must be in \[0, 1\)"),
    (["world_model.prior_heads=-1"], r"world_model.prior_heads=-1: must be >= 0"),
])
def test_config_errors_name_the_field(sets, match):
    with pytest.raises(ConfigError, match=match):
        dreamer_sac.make_config("dreamer-sac", "debug", sets, device="cpu")


@pytest.mark.parametrize("sets,match", [
    (["dreamer_sac.uncertainty=disagreement", "world_model.prior_heads=1"],
     r"^dreamer_sac.uncertainty='disagreement' needs world_model.prior_heads >= 2 and world_model.latent='discrete', "
     r"got prior_heads=1, latent='discrete'$"),
    (["dreamer_sac.uncertainty=disagreement", "world_model.prior_heads=2", "world_model.latent=gaussian"],
     r"latent='gaussian'$"),
    (["dreamer_sac.uncertainty=kl_head"], r"^dreamer_sac.uncertainty='kl_head' needs world_model.kl_head=True$"),
])
def test_adaptive_signal_without_its_heads_fails_with_one_message(sets, match):
    # when the config is checked (Config.validate), before anything is built or written
    with pytest.raises(ConfigError, match=match):
        dreamer_sac.make_config("dreamer-sac", "debug", ["dreamer_sac.horizon_mode=adaptive", *sets], device="cpu")
    # and by the agent, for a config assembled by hand
    cfg = dreamer_sac.make_config("dreamer-sac", "debug", sets, device="cpu")
    cfg.dreamer_sac.horizon_mode = "adaptive"
    with pytest.raises(ConfigError, match=match):
        dreamer_sac.build_agent(cfg)
    # the fixed horizon uses no signal: the same fields build
    fixed = dreamer_sac.make_config("dreamer-sac", "debug", sets, device="cpu")
    fixed.dreamer_sac.check_world_model(fixed.world_model)
    assert DreamerSACConfig(horizon_mode="adaptive", max_horizon=3, horizon=0, use_real=False).validate()


# ----------------------------------------------------------------------------- the agent
def tiny_agent(seed=0, wm_fields=None, **cfg_fields) -> DreamerSACAgent:
    torch.manual_seed(seed)
    wm = WorldModelConfig(cnn_depth=2, mlp_units=16, mlp_layers=1, deter=16, stoch=4, classes=4, hidden=16,
                          reward_bins=31, decoder_proj="bottleneck", **(wm_fields or {}))
    return DreamerSACAgent(wm, SACConfig(units=16, layers=1), DreamerSACConfig(**cfg_fields),
                           IMAGE, 125, 2, batch_size=B, seq_len=T, device="cpu")




def fixed_rollout(N, F, stops, leaf=False):
    """L = 3 steps, r = (1, 2, 3), c = 1, state features k + n / 100 (so each row names itself)."""
    L = 3
    feat = (torch.arange(L + 1.0).view(L + 1, 1, 1) + torch.arange(N).view(1, N, 1) / 100.0).expand(L + 1, N, F).clone()
    if leaf:
        feat.requires_grad_(True)
    rewards = torch.tensor([[1.0], [2.0], [3.0]]).expand(L, N).clone()
    roll = AdaptiveRollout(feat, torch.zeros(L, N, 2), torch.zeros(L, N, 2), rewards, torch.ones(L, N),
                           signal=torch.zeros(L + 1, N), stops=torch.tensor(stops), threshold=torch.tensor(1.0),
                           reference=torch.tensor(1.0))
    return roll


def agent_with_fixed_rollout(monkeypatch, stops, leaf=False, **cfg_fields):
    agent = tiny_agent(horizon_mode="adaptive", max_horizon=3, use_real=False, **cfg_fields)
    batch = random_sequence_batch(1, 4, IMAGE, 125, 2, seed=4)
    agent.cfg.mask_terminal_starts = False
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    roll = fixed_rollout(len(stops), agent.world_model.feature_dim, stops, leaf)
    monkeypatch.setattr(agent, "imagine_adaptive", lambda policy, start, h: roll)
    # V(s) = 10 * the state's step index k (its first feature), so the bootstrap shows which state it was
    monkeypatch.setattr(agent.sac, "soft_value", lambda feat: 10.0 * torch.floor(feat[..., 0].detach()))
    return agent, post, batch, roll


def test_agent_rows_drop_the_masked_steps_and_bootstrap_at_the_stop(monkeypatch):
    agent, post, batch, roll = agent_with_fixed_rollout(monkeypatch, [3, 0, 2, 1])
    rows = build_sac_rows(agent, post, batch)
    assert rows.n_real == 0 and rows.n_imagined == 3 + 0 + 2 + 1
    # rows in (k, n) order, kept only: k = 0 of starts 0, 2, 3; k = 1 of 0, 2; k = 2 of 0
    assert rows.critic_feat[:, 0].tolist() == pytest.approx([0.0, 0.02, 0.03, 1.0, 1.02, 2.0])
    assert torch.equal(rows.actor_feat, rows.critic_feat)  # the actor and alpha losses see the kept states only
    expected = [1 + G * 2 + G ** 2 * 3 + G ** 3 * 30,  # S = 3: V(s_3) = 30
                1 + G * 2 + G ** 2 * 20,  # S = 2: V(s_2) = 20
                1 + G * 10,  # S = 1: V(s_1) = 10
                2 + G * 3 + G ** 2 * 30, 2 + G * 20,
                3 + G * 30]
    torch.testing.assert_close(rows.critic_target, torch.tensor(expected))
    stats = {k: float(v) for k, v in agent.last_horizon_stats.items()}
    assert stats["effective_horizon_mean"] == 1.5 and stats["horizon_zero_share"] == 0.25
    assert stats["horizon_full_share"] == 0.25 and stats["cut_early_share"] == 0.75
    assert stats["horizon_half_share"] == 0.5  # S <= H_max / 2 = 1.5: the stops 0 and 1
    # reach weighting keeps its weights on the kept rows (c = 1: all 1)
    agent.cfg.imagined_weighting = "reach"
    assert torch.equal(build_sac_rows(agent, post, batch).weight, torch.ones(6))


def test_masked_rows_get_no_gradient_from_the_critic_loss(monkeypatch):
    agent, post, batch, roll = agent_with_fixed_rollout(monkeypatch, [3, 0, 2, 1], leaf=True)
    rows = build_sac_rows(agent, post, batch)
    agent.sac.update_critic(rows.critic_feat, rows.critic_action, rows.critic_target)
    grad = roll.feat.grad.abs().sum(-1)  # (L + 1, N)
    kept = torch.arange(4).view(4, 1) < torch.tensor([3, 0, 2, 1]).view(1, 4)
    assert torch.all(grad[kept] > 0) and torch.all(grad[~kept] == 0)


def test_adaptive_with_no_cut_is_bitwise_the_fixed_horizon():
    """An unreachable threshold (every S = H_max) draws the same random numbers as the fixed
    rollout, so the rows are the same bits."""
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=2)
    rows = {}
    for mode in ("fixed", "adaptive"):
        agent = tiny_agent(horizon=3, horizon_mode=mode, max_horizon=3, threshold_factor=1e9)
        post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
        torch.manual_seed(5)
        rows[mode] = build_sac_rows(agent, post, batch)
    for name in ("critic_feat", "critic_action", "critic_target"):
        assert torch.equal(getattr(rows["fixed"], name), getattr(rows["adaptive"], name)), name
    assert rows["fixed"].n_imagined == rows["adaptive"].n_imagined


@pytest.mark.parametrize("signal,wm_fields", [("entropy", {}), ("disagreement", {"prior_heads": 3}),
                                              ("kl_head", {"kl_head": True})])
def test_adaptive_update_runs_and_reports_the_horizon(signal, wm_fields):
    agent = tiny_agent(horizon_mode="adaptive", max_horizon=4, uncertainty=signal, wm_fields=wm_fields)
    replay = filled_replay()
    agent.update(replay)
    metrics = agent.update(replay)
    assert all(np.isfinite(v) for v in metrics.values())
    for key in ("effective_horizon_mean", "effective_horizon_p10", "effective_horizon_p50", "effective_horizon_p90",
                "horizon_zero_share", "horizon_half_share", "horizon_full_share", "cut_early_share", "threshold",
                "threshold_reference", "signal_mean", "signal_start_mean", "steps_computed"):
        assert f"imagine/{key}" in metrics, key
    assert 0 <= metrics["imagine/effective_horizon_mean"] <= 4
    # the imagined rows are the sum of the stops
    assert metrics["sac/imagined_rows"] == pytest.approx(metrics["imagine/effective_horizon_mean"] *
                                                         (B * T - metrics["sac/masked_starts"]))
    # the threshold is checkpointed and restored
    state = agent.extra_state()
    assert float(state["horizon_threshold"]) == pytest.approx(metrics["imagine/threshold"])
    other = tiny_agent(horizon_mode="adaptive", max_horizon=4, uncertainty=signal, wm_fields=wm_fields)
    other.load_extra_state(state)
    assert torch.equal(other.horizon_threshold.value, agent.horizon_threshold.value)


def test_the_threshold_survives_a_checkpoint(tmp_path):
    from dreamer_sac.training.checkpoint import load_checkpoint, save_checkpoint

    agent = tiny_agent(horizon_mode="adaptive", max_horizon=3, wm_fields={"prior_heads": 2})
    agent.update(filled_replay())
    save_checkpoint(tmp_path / "ckpt", 1, {"agent": agent}, agent.optimizers(), agent.extra_state(), {}, keep=1)
    other = tiny_agent(seed=1, horizon_mode="adaptive", max_horizon=3, wm_fields={"prior_heads": 2})
    loaded = load_checkpoint(tmp_path / "ckpt", {"agent": other}, other.optimizers())
    other.load_extra_state(loaded["extra_tensors"])
    assert torch.equal(other.horizon_threshold.value, agent.horizon_threshold.value)
    for (k, a), b in zip(agent.state_dict().items(), other.state_dict().values()):
        assert torch.equal(a, b), k  # the extra priors are saved and restored with the model


def test_imagination_stops_when_every_rollout_has_stopped():
    agent = tiny_agent(horizon_mode="adaptive", max_horizon=5, threshold_factor=1e-6)
    metrics = agent.update(filled_replay())  # entropy >= 0: tau ~ 0 stops every start at step 0
    assert metrics["imagine/steps_computed"] == 0 and metrics["sac/imagined_rows"] == 0
    assert metrics["imagine/horizon_zero_share"] == 1.0 and metrics["sac/real_rows"] > 0
    agent = tiny_agent(horizon_mode="adaptive", max_horizon=5, threshold_quantile=0.5)
    batch = random_sequence_batch(B, T, IMAGE, 125, 2, seed=2)
    post, _ = agent.world_model.observe(batch.image, batch.vector, batch.action, batch.is_first)
    roll = agent.imagine_adaptive(agent.imagination_policy, post.detach().flatten(), 5)
    L = roll.action.shape[0]
    assert int(roll.stops.max()) == L or L == 5
    assert torch.equal(roll.stops, rollout_stops(roll.signal, roll.threshold))
    assert bool((roll.stops == 0).any())  # the median: half the starts exceed it at u_0 already
    torch.testing.assert_close(roll.signal[0], agent.world_model.uncertainty(post.flatten().deter, "entropy"))


# ----------------------------------------------------------------------------- fixed mode unchanged
# metrics of the second update of a seeded debug-preset agent (torch.manual_seed(3), one thread),
# recorded with the code before the adaptive horizon (float.hex, so the numbers are exact). CPUs
# round float32 matmuls and the fused Adam step differently (AMX, AVX-512, AVX2; measured: up to
# 2e-7 relative on a metric, 2e-10 on the parameter sum), so the check allows 2e-6 and 1e-8. A change
# of the math moves them further: tau 0.005 -> 0.006 by 2e-5 and 2e-7, horizon 5 -> 4 by 0.8 and
# 5e-5. Counts stay exact.
REFERENCE_METRICS = {
    "imagine/cont_mean": "0x1.0ecfaa0000000p-1",
    "imagine/reward_mean": "0x1.409f6e0000000p-13",
    "sac/actor_grad_norm": "0x1.0fac480000000p+4",
    "sac/actor_loss": "0x1.69888c0000000p+0",
    "sac/alpha": "0x1.ffd8b00000000p-1",
    "sac/alpha_loss": "-0x1.c1796c0000000p-13",
    "sac/critic_grad_norm": "0x1.8813ce0000000p+1",
    "sac/critic_loss": "0x1.0230e60000000p+0",
    "sac/entropy": "-0x1.491bc20000000p+0",
    "sac/imagined_rows": "0x1.8000000000000p+6",
    "sac/masked_starts": "0x0.0p+0",
    "sac/q_mean": "0x1.57d8100000000p-5",
    "sac/q_std": "0x1.9f5cb60000000p-3",
    "sac/real_rows": "0x1.c000000000000p+4",
    "sac/target_mean": "-0x1.03fadc0000000p-1",
    "wm/cont_acc": "0x1.a000000000000p-1",
    "wm/cont_loss": "0x1.4885dc0000000p-1",
    "wm/grad_norm": "0x1.05761c0000000p+9",
    "wm/image_loss": "0x1.1a77a80000000p+9",
    "wm/kl": "0x1.748a680000000p-2",
    "wm/kl_dyn_loss": "0x1.0000000000000p-1",
    "wm/kl_rep_loss": "0x1.99999a0000000p-4",
    "wm/post_entropy": "0x1.56640a0000000p+2",
    "wm/prior_entropy": "0x1.5653620000000p+2",
    "wm/r_eff_loss": "0x1.4e185c0000000p-2",
    "wm/r_lane_loss": "0x1.72e0c80000000p-2",
    "wm/r_term_loss": "0x1.b74efe0000000p+1",
    "wm/reward_mae": "0x1.486ce40000000p-2",
    "wm/total_loss": "0x1.7f303c0000000p+9",
    "wm/vector_loss": "0x1.8828dc0000000p+7",
}
REFERENCE_PARAM_SUM = "0x1.3c7182f9d97e4p+9"


EXACT_METRICS = ("sac/imagined_rows", "sac/masked_starts", "sac/real_rows")


def test_fixed_horizon_reproduces_the_code_before_the_adaptive_horizon():
    cfg = dreamer_sac.make_config("dreamer-sac", "debug", ["dreamer_sac.horizon_mode=fixed"], device="cpu")
    torch.manual_seed(3)
    agent = dreamer_sac.build_agent(cfg)
    wm = agent.world_model
    replay = SequenceReplay(200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    batch = random_sequence_batch(1, 200, wm.image_shape, wm.vector_dim, wm.action_dim, seed=0)
    replay.add_batch(**{k: v[0].numpy() for k, v in batch.as_dict().items()})
    agent.update(replay)
    metrics = agent.update(replay)
    assert sorted(metrics) == sorted(REFERENCE_METRICS)
    for key, hexed in REFERENCE_METRICS.items():
        expected = float.fromhex(hexed)
        if key in EXACT_METRICS:
            assert float(metrics[key]) == expected, key
        else:
            assert float(metrics[key]) == pytest.approx(expected, rel=2e-6, abs=1e-12), key
    param_sum = float(sum(p.detach().double().sum() for p in agent.parameters()))
    assert param_sum == pytest.approx(float.fromhex(REFERENCE_PARAM_SUM), rel=1e-8)
    assert agent.extra_state() == {} and agent.last_horizon_stats is None
