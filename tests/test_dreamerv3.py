"""DreamerV3 baseline: the pure loss math against hand-computed numbers, and the agent's update,
gradient isolation from the world model, return normalisation, slow critic and acting."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import torch
from helpers import tiny_world_model_config

import dreamer_sac.agents.dreamerv3 as dv3
from helpers import random_sequence_batch
from dreamer_sac.agents.baselines_config import DreamerV3Config
from dreamer_sac.agents.dreamerv3 import (BoundedNormalActor, DreamerV3Agent, TwoHotCritic, actor_loss,
                                          continue_weights, critic_loss, start_mask)
from dreamer_sac.replay import SequenceReplay
from dreamer_sac.utils.guards import NonFiniteError
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.distributions import make_bins, symexp, twohot_decode
from dreamer_sac.utils import timing

IMG, VEC, ACT = (5, 32, 32), 125, 2
B, T = 2, 8
LOG2 = math.log(2.0)


pytestmark = pytest.mark.usefixtures("one_thread")


wm_cfg = tiny_world_model_config


def make_agent(seed: int = 0, **kw) -> DreamerV3Agent:
    torch.manual_seed(seed)
    cfg = DreamerV3Config(**{"units": 32, "layers": 1, "horizon": 4, "critic_bins": 31, **kw})
    return DreamerV3Agent(wm_cfg(), cfg, image_shape=IMG, vector_dim=VEC, action_dim=ACT, batch_size=B,
                          seq_len=T, device="cpu")


@pytest.fixture(scope="module")
def replay() -> SequenceReplay:
    buf = SequenceReplay(128, IMG, VEC, ACT, seed=0)
    seg = random_sequence_batch(4, 12, IMG, VEC, ACT, seed=1)
    for b in range(4):  # the segments' rows, one after the other (episode flags as in data.py)
        buf.add_batch(**{k: v[b].numpy() for k, v in seg.as_dict().items()})
    return buf


def posterior_and_batch(agent: DreamerV3Agent, replay: SequenceReplay):
    batch = replay.sample(B, T, agent.device)
    post, _ = agent.world_model.train_step(batch)
    return post, batch


def params(module) -> list:
    return [p.detach().clone() for p in module.parameters()]


# ================================================================================ pure math
def test_continue_weights_hand_computed():
    conts = torch.tensor([[0.9, 1.0], [0.5, 0.0], [0.2, 1.0]])
    w = continue_weights(conts)
    assert torch.allclose(w, torch.tensor([[1.0, 1.0], [0.9, 1.0], [0.45, 0.0]]))
    w = continue_weights(conts, start=torch.tensor([0.0, 1.0]))
    assert torch.allclose(w, torch.tensor([[0.0, 1.0], [0.0, 1.0], [0.0, 0.0]]))
    assert not continue_weights(conts.requires_grad_()).requires_grad


def test_start_mask_zeroes_only_post_terminal_final_observations():
    batch = random_sequence_batch(6, 8, (3, 4, 4), 3, ACT, seed=0)
    m = start_mask(batch)
    for b in range(6):
        e = 2 + b % 5  # helpers: episode end row; b % 3 in (0, 1) terminated, 2 truncated
        expected = torch.ones(8)
        if b % 3 != 2:
            expected[e] = 0.0
        assert torch.equal(m[b], expected), b


def test_actor_loss_hand_computed_and_gradient_only_through_log_prob():
    log_prob = torch.tensor([[-1.0, -2.0]], requires_grad=True)
    entropy = torch.tensor([[0.5, 1.0]], requires_grad=True)
    returns = torch.tensor([[3.0, 1.0]], requires_grad=True)
    values = torch.tensor([[1.0, 2.0]], requires_grad=True)
    weights = torch.tensor([[1.0, 0.5]])
    loss, adv = actor_loss(log_prob, entropy, returns, values, weights, torch.tensor(2.0), eta=0.1)
    # adv = (R - v) / 2 = [1, -0.5];  w (-adv lp - eta H) = [1 - 0.05, 0.5 (-1 - 0.1)] = [0.95, -0.55]
    assert torch.allclose(adv, torch.tensor([[1.0, -0.5]]))
    assert loss.item() == pytest.approx(0.2, abs=1e-6)
    loss.backward()
    assert torch.allclose(log_prob.grad, torch.tensor([[-0.5, 0.125]]))  # -w adv / n
    assert torch.allclose(entropy.grad, torch.tensor([[-0.05, -0.025]]))  # -w eta / n
    assert returns.grad is None and values.grad is None  # sg(adv)


def test_critic_loss_hand_computed():
    bins = torch.tensor([-1.0, 0.0, 1.0])
    # row 0: probs [.25, .5, .25]; target symlog(R) = 0.5 -> two-hot [0, .5, .5]: CE = 1.5 log 2;
    #        slow logits 0 -> mean 0 -> two-hot [0, 1, 0]: CE = log 2.            total 2.5 log 2, w = 1
    # row 1: same probs; target -1 -> [1, 0, 0]: CE = 2 log 2; slow probs [3, 1, 1]/5 -> mean -0.4
    #        -> two-hot [.4, .6, 0]: CE = .8 log 2 + .6 log 2 = 1.4 log 2.       total 3.4 log 2, w = .5
    logits = torch.log(torch.tensor([[0.25, 0.5, 0.25], [0.25, 0.5, 0.25]])).requires_grad_()
    slow = torch.log(torch.tensor([[1.0, 1.0, 1.0], [3.0, 1.0, 1.0]]))
    returns = symexp(torch.tensor([0.5, -1.0]))
    w = torch.tensor([1.0, 0.5])
    loss = critic_loss(logits, returns, slow, w, bins, slow_scale=1.0, mode="symexp_mean")
    assert loss.item() == pytest.approx((2.5 + 1.7) / 2 * LOG2, rel=1e-5)
    loss0 = critic_loss(logits, returns, slow, w, bins, slow_scale=0.0, mode="symexp_mean")
    assert loss0.item() == pytest.approx((1.5 + 1.0) / 2 * LOG2, rel=1e-5)
    # default "expected": two-hot in value space over symexp(bins) = [-(e-1), 0, e-1]
    # row 0: R = symexp(.5) = e^.5 - 1 -> weight (e^.5 - 1)/(e - 1) = .37754 on bin 2: CE = (1 + .37754) log 2;
    #        slow: uniform -> value 0 -> [0, 1, 0]: CE = log 2                    total 2.37754 log 2, w = 1
    # row 1: R = -(e - 1) -> [1, 0, 0]: CE = 2 log 2; slow value -.4 (e - 1) -> [.4, .6, 0]: 1.4 log 2, w = .5
    a = (math.exp(0.5) - 1) / (math.e - 1)
    loss = critic_loss(logits, returns, slow, w, bins, slow_scale=1.0)
    assert loss.item() == pytest.approx((2 + a + 1.7) / 2 * LOG2, rel=1e-5)


def test_bounded_normal_actor_density_entropy_and_bounds():
    torch.manual_seed(0)
    actor = BoundedNormalActor(6, ACT, 16, 1, min_std=0.1, max_std=1.0)
    with torch.no_grad():
        actor.net[-1].weight.mul_(50.0)  # push the pre-activations far out: bounds must still hold
    feat = torch.randn(64, 6)
    mean, std = actor.dist_params(feat)
    assert mean.abs().max() <= 1.0 and std.min() >= 0.1 and std.max() <= 1.0
    u = actor.sample(feat)
    ref = torch.distributions.Normal(mean, std)
    assert torch.allclose(actor.log_prob(mean, std, u), ref.log_prob(u).sum(-1), atol=1e-5)
    assert torch.allclose(actor.entropy(std), ref.entropy().sum(-1), atol=1e-5)
    a = actor.act(feat, deterministic=False)
    assert a.abs().max() <= 1.0
    assert torch.equal(actor.act(feat, deterministic=True), mean.detach())


def test_reinforce_moves_actor_mean_toward_the_better_action():
    """Fixed rollout and fixed critic: u = +0.6 earns R = 1, u = -0.6 earns R = 0, v = 0.5."""
    torch.manual_seed(0)
    actor = BoundedNormalActor(8, 1, 16, 1, min_std=0.1, max_std=1.0)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    feat = torch.randn(2, 32, 8)  # (H, N, F)
    u = torch.where(torch.arange(32) % 2 == 0, 0.6, -0.6).expand(2, 32).unsqueeze(-1)
    returns = (u.squeeze(-1) > 0).float()
    values = torch.full_like(returns, 0.5)
    weights = torch.ones_like(returns)
    mean0 = actor.dist_params(feat)[0].mean().item()
    for _ in range(20):
        mean, std = actor.dist_params(feat)
        loss, _ = actor_loss(actor.log_prob(mean, std, u), actor.entropy(std), returns, values, weights, 1.0, 3e-4)
        opt.zero_grad()
        loss.backward()
        opt.step()
    mean1 = actor.dist_params(feat)[0].mean().item()
    assert mean1 > mean0 + 0.1
    assert abs(mean1 - 0.6) < abs(mean0 - 0.6)


def test_critic_fits_a_fixed_return_with_slow_regulariser():
    torch.manual_seed(0)
    bins = make_bins(31, -20.0, 20.0)
    critic = TwoHotCritic(8, 32, 1, 31)
    slow = TwoHotCritic(8, 32, 1, 31).requires_grad_(False)
    slow.load_state_dict(critic.state_dict())
    opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    feat = torch.randn(4, 16, 8)
    target = torch.full((4, 16), 7.0)
    assert torch.all(critic(feat) == 0.0)  # zero-initialised output layer: uniform logits, value ~ 0
    assert twohot_decode(critic(feat), bins).abs().max() < 1e-5
    for _ in range(400):
        loss = critic_loss(critic(feat), target, slow(feat), torch.ones(4, 16), bins, slow_scale=1.0)
        opt.zero_grad()
        loss.backward()
        opt.step()
        with torch.no_grad():
            torch._foreach_lerp_(list(slow.parameters()), list(critic.parameters()), 0.02)
    value = twohot_decode(critic(feat), bins).detach()
    assert (value - 7.0).abs().max() < 0.15, value


# ================================================================================ agent
def test_update_returns_finite_metrics_with_documented_keys(replay):
    agent = make_agent()
    for _ in range(2):
        timing.clear()
        m = agent.update(replay)
    required = ["ac/actor_loss", "ac/critic_loss", "ac/entropy", "ac/return_mean", "ac/return_scale",
                "ac/value_mean", "ac/adv_mean", "wm/total_loss", "wm/grad_norm"]
    for k in required:
        assert k in m, k
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values()), m
    assert all(k.split("/")[0] in ("wm", "ac") for k in m)
    assert set(timing.pop()) == {"sample", "world_model", "imagination", "critic", "actor"}  # read by the trainer
    assert m["ac/return_scale"] >= 1.0
    assert set(agent.optimizers()) == {"world_model", "actor", "critic"}
    assert agent.optimizers()["world_model"] is agent.world_model.optimizer


def test_actor_critic_step_sends_no_gradient_into_the_world_model(replay):
    agent = make_agent()
    post, batch = posterior_and_batch(agent, replay)
    agent.world_model.zero_grad(set_to_none=True)
    wm0, actor0, critic0 = params(agent.world_model), params(agent.actor), params(agent.critic)
    agent.train_actor_critic(post, batch)
    assert all(p.grad is None for p in agent.world_model.parameters())
    assert all(torch.equal(a, b) for a, b in zip(wm0, agent.world_model.parameters()))
    # the step was not vacuous: the actor and the critic did get gradients and move
    assert any(not torch.equal(a, b) for a, b in zip(actor0, agent.actor.parameters()))
    assert any(not torch.equal(a, b) for a, b in zip(critic0, agent.critic.parameters()))
    assert all(p.grad is not None for p in agent.actor.parameters())


def _percentile(x: torch.Tensor, q: float) -> float:
    """Linear-interpolation percentile by sorting (numpy's default definition), by hand."""
    s = sorted(x.reshape(-1).tolist())
    pos = q * (len(s) - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, len(s) - 1)
    return s[lo] + (pos - lo) * (s[hi] - s[lo])


def test_return_scale_is_max_one_ema_of_percentile_range(replay, monkeypatch):
    agent = make_agent()
    post, batch = posterior_and_batch(agent, replay)
    H, N = agent.cfg.horizon, B * T
    g = torch.Generator().manual_seed(0)
    perm = torch.randperm(H * N, generator=g).float().reshape(H, N)
    plan = [perm / 100.0, perm * 10.0, perm * 10.0]  # small returns first: the scale stays 1
    seen = []

    def fake_returns(rewards, conts, values, gamma, lam):
        assert rewards.shape == (H, N) and values.shape == (H + 1, N)
        return plan[len(seen)].clone()

    def spy_actor_loss(log_prob, entropy, returns, values, weights, scale, eta):
        loss, adv = actor_loss(log_prob, entropy, returns, values, weights, scale, eta)
        seen.append((returns.clone(), values.clone(), scale.clone(), adv.clone()))
        return loss, adv

    monkeypatch.setattr(dv3, "lambda_returns", fake_returns)
    monkeypatch.setattr(dv3, "actor_loss", spy_actor_loss)
    low = high = 0.0
    for step in range(3):
        out = agent.train_actor_critic(post, batch)
        low = 0.99 * low + 0.01 * _percentile(plan[step], 0.05)
        high = 0.99 * high + 0.01 * _percentile(plan[step], 0.95)
        R, v, scale, adv = seen[step]
        assert scale.item() == pytest.approx(max(1.0, high - low), rel=1e-5)
        assert out["return_scale"].item() == pytest.approx(max(1.0, high - low), rel=1e-5)
        assert torch.allclose(adv, (R - v) / max(1.0, high - low), atol=1e-6)
    assert seen[0][2].item() == 1.0  # clamp: small returns are never amplified
    # by hand: 64 values 0..63 (x 1/100, then x 10): P95 - P5 = 0.567, then 567 twice
    assert _percentile(plan[1], 0.05) == pytest.approx(31.5) and _percentile(plan[1], 0.95) == pytest.approx(598.5)
    by_hand = 0.01 * 0.99 ** 2 * 0.567 + 0.01 * 0.99 * 567.0 + 0.01 * 567.0
    assert agent.return_norm.scale.item() == pytest.approx(by_hand, rel=1e-5)
    state = agent.extra_state()
    fresh = make_agent(seed=1)
    fresh.load_extra_state(state)
    assert fresh.return_norm.scale.item() == pytest.approx(agent.return_norm.scale.item())


def test_slow_critic_moves_by_exactly_the_fraction(replay):
    agent = make_agent(slow_critic_fraction=0.02)
    assert not any(p.requires_grad for p in agent.slow_critic.parameters())
    assert any(k.startswith("slow_critic.") for k in agent.state_dict())
    # direct: perturb the online critic, one EMA step
    with torch.no_grad():
        for p in agent.critic.parameters():
            p.add_(torch.randn_like(p))
    slow0 = params(agent.slow_critic)
    agent.update_slow_critic()
    for s0, s1, c in zip(slow0, agent.slow_critic.parameters(), agent.critic.parameters()):
        assert torch.allclose(s1, s0 + 0.02 * (c - s0), atol=1e-7)
    # inside a full update: towards the critic after its optimiser step
    slow0 = params(agent.slow_critic)
    agent.update(replay)
    for s0, s1, c in zip(slow0, agent.slow_critic.parameters(), agent.critic.parameters()):
        assert torch.allclose(s1, s0 + 0.02 * (c.detach() - s0), atol=1e-7)


def test_nonfinite_actor_loss_raises_and_keeps_the_return_statistics(replay):
    agent = make_agent()
    post, batch = posterior_and_batch(agent, replay)
    agent.train_actor_critic(post, batch)
    before = agent.extra_state()
    with torch.no_grad():
        agent.actor.net[0].weight.fill_(float("nan"))
    with pytest.raises(NonFiniteError) as info:
        agent.train_actor_critic(post, batch)
    assert info.value.name == "actor_loss"
    after = agent.extra_state()
    assert all(torch.equal(before[k], after[k]) for k in before)


def test_act_shapes_range_and_deterministic_evaluation():
    agent = make_agent()
    rng = np.random.default_rng(0)
    n = 3
    obs = {"image": rng.integers(0, 256, (n, *IMG), dtype=np.uint8),
           "vector": rng.normal(size=(n, VEC)).astype(np.float32)}
    prev = np.zeros((n, ACT), np.float32)
    first = np.ones(n, bool)
    a1, s1 = agent.act(obs, prev, first, None, explore=False)
    a2, _ = agent.act(obs, prev, first, None, explore=False)
    assert a1.shape == (n, ACT) and a1.dtype == np.float32
    assert np.array_equal(a1, a2)
    a3, _ = agent.act(obs, a1, np.zeros(n, bool), s1, explore=False)
    a4, _ = agent.act(obs, a1, np.zeros(n, bool), s1, explore=False)
    assert np.array_equal(a3, a4)
    for _ in range(3):
        a, s1 = agent.act(obs, prev, first, s1, explore=True)
        assert a.shape == (n, ACT) and np.all(np.abs(a) <= 1.0)


def test_update_runs_with_next_state_heads(replay):
    """world_model.head_input='next_state' is a world-model switch: the DreamerV3 baseline's
    imagination reads its rewards and continues at s_{k+1} through the shared rollout."""
    torch.manual_seed(0)
    cfg = DreamerV3Config(units=32, layers=1, horizon=4, critic_bins=31)
    wm = dataclasses.replace(wm_cfg(), head_input="next_state")
    agent = DreamerV3Agent(wm, cfg, image_shape=IMG, vector_dim=VEC, action_dim=ACT, batch_size=B, seq_len=T,
                           device="cpu")
    assert agent.world_model.cont_head.in_dim == agent.world_model.feature_dim
    m = agent.update(replay)
    assert all(math.isfinite(v) for v in m.values()), m
