"""PPO baseline: rollout recording and bootstrapping, GAE wiring, the clipped surrogate, acting."""

import math

import numpy as np
import pytest
import torch
from helpers import tiny_world_model_config
from torch.distributions import Normal

from dreamer_sac.agents.baselines_config import PPOConfig
from dreamer_sac.agents.ppo import PPOAgent, clipped_surrogate, explained_variance, gaussian_entropy, gaussian_log_prob
from dreamer_sac.utils.guards import NonFiniteError
from dreamer_sac.world_model.config import WorldModelConfig

IMAGE, VEC, ACT = (5, 32, 32), 125, 2
GAMMA, LAM = 0.99, 0.95


pytestmark = pytest.mark.usefixtures("one_thread")


wm_cfg = tiny_world_model_config


def make_agent(seed=0, **kw) -> PPOAgent:
    torch.manual_seed(seed)
    cfg = PPOConfig(**{"units": 32, "layers": 2, "rollout_steps": 3, "minibatch_size": 3, "epochs": 2,
                       "gamma": GAMMA, "gae_lambda": LAM, **kw})
    return PPOAgent(wm_cfg(), cfg, image_shape=IMAGE, vector_dim=VEC, action_dim=ACT, device="cpu")


def observations(n, seed=0):
    rng = np.random.default_rng(seed)
    return [{"image": rng.integers(0, 256, IMAGE, dtype=np.uint8), "vector": rng.normal(size=VEC).astype(np.float32)}
            for _ in range(n)]


def batched(o):
    return {k: v[None] for k, v in o.items()}


def act(agent, o, explore=True):
    a, _ = agent.act(batched(o), np.zeros((1, ACT), np.float32), np.zeros(1), None, explore=explore)
    return a[0]


def V(agent, o):
    return agent.value(torch.as_tensor(o["image"][None]), torch.as_tensor(o["vector"][None])).item()


# ----------------------------------------------------------------------------- surrogate
def test_clipped_surrogate_against_hand_numbers():
    ratio = torch.tensor([1.5, 0.5, 1.5, 0.5, 1.1], dtype=torch.float64)
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0, 2.0], dtype=torch.float64)
    old = torch.zeros(5, dtype=torch.float64)
    log_prob = ratio.log().requires_grad_(True)
    loss, clip_fraction, approx_kl = clipped_surrogate(log_prob, old, adv, 0.2)
    # per sample min(rho A, clip(rho) A): 1.2 (clipped: A > 0, rho > 1.2), 0.5, -1.5, -0.8 (clipped: A < 0, rho < 0.8), 2.2
    assert loss.item() == pytest.approx(-(1.2 + 0.5 - 1.5 - 0.8 + 2.2) / 5, abs=1e-12)
    assert clip_fraction.item() == pytest.approx(0.8)
    kl = (2 * (0.5 - math.log(1.5)) + 2 * (-0.5 - math.log(0.5)) + (0.1 - math.log(1.1))) / 5
    assert approx_kl.item() == pytest.approx(kl, abs=1e-12)
    loss.backward()
    # d loss / d log pi = -rho A / N where the unclipped term is the min, 0 where the clipped one is
    torch.testing.assert_close(log_prob.grad, torch.tensor([0.0, -0.1, 0.3, 0.0, -0.44], dtype=torch.float64))
    assert not clip_fraction.requires_grad and not approx_kl.requires_grad


def test_gaussian_helpers_match_torch_distributions():
    g = torch.Generator().manual_seed(0)
    mean, log_std, u = torch.randn(7, 3, generator=g), torch.randn(3, generator=g), torch.randn(7, 3, generator=g) * 2
    d = Normal(mean, log_std.exp())
    torch.testing.assert_close(gaussian_log_prob(u, mean, log_std.expand_as(mean)), d.log_prob(u).sum(-1))
    torch.testing.assert_close(gaussian_entropy(log_std), d.entropy()[0].sum())
    assert explained_variance(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([1.0, 2.0, 3.0])).item() == 1.0
    assert math.isnan(explained_variance(torch.ones(3), torch.ones(3)).item())


# ----------------------------------------------------------------------------- rollout + GAE
def test_record_and_update_match_hand_gae_with_truncation_and_termination(monkeypatch):
    agent = make_agent()
    o = observations(5)
    v = [V(agent, x) for x in o]
    r = [1.0, 0.5, -1.0]
    # step 0: o0 -> o1 ; step 1: o1 -> o2 truncated (time limit) ; reset ; step 2: o3 -> o4 terminated
    agent.record(o[0], act(agent, o[0]), r[0], False, False, o[1])
    assert not agent.ready()
    agent.record(o[1], act(agent, o[1]), r[1], False, True, o[2])
    agent.record(o[3], act(agent, o[3]), r[2], True, False, o[4])
    assert agent.ready()
    np.testing.assert_allclose(agent.rollout.value, [v[0], v[1], v[3]], rtol=1e-5, atol=1e-6)

    d0 = r[0] + GAMMA * v[1] - v[0]
    d1 = r[1] + GAMMA * v[2] - v[1]  # truncation: bootstrap with V(next_obs)
    d2 = r[2] - v[3]  # termination: no bootstrap
    adv = np.array([d0 + GAMMA * LAM * d1, d1, d2])
    ret = adv + np.array([v[0], v[1], v[3]])

    seen = {}
    orig = agent.compute_advantages

    def spy(data=None):
        seen["adv"], seen["ret"] = orig(data)
        return seen["adv"], seen["ret"]

    monkeypatch.setattr(agent, "compute_advantages", spy)
    metrics = agent.update(None)
    np.testing.assert_allclose(seen["adv"].numpy(), adv, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(seen["ret"].numpy(), ret, rtol=1e-5, atol=1e-5)
    assert agent.rollout.n == 0 and not agent.ready()
    for k in ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance"):
        assert math.isfinite(metrics[f"ppo/{k}"]), k
    assert metrics["ppo/rollout_steps"] == 3.0


def test_rollout_end_and_unrecorded_step_bootstrap_from_next_obs():
    agent = make_agent(rollout_steps=4)
    o = observations(5, seed=1)
    v = [V(agent, x) for x in o]
    agent.record(o[0], act(agent, o[0]), 1.0, False, False, o[1])
    agent.record(o[1], np.array([0.3, -0.2], np.float32), 2.0, False, False, o[2])  # not from act: dropped
    agent.record(o[2], act(agent, o[2]), 3.0, False, False, o[3])
    a = act(agent, o[3])
    agent.record(o[3], a * 0.5 + 0.25, 9.0, False, False, o[4])  # action differs from what act sent: dropped
    assert agent.dropped_records == 2 and agent.rollout.n == 2
    a = act(agent, o[3])
    agent.record(o[3], a, 4.0, False, False, o[4])
    assert agent.rollout.n == 3 and not agent.ready()
    adv, ret = agent.compute_advantages()
    a0 = 1.0 + GAMMA * v[1] - v[0]  # cut where the successor o1 was not recorded
    a2 = 4.0 + GAMMA * v[4] - v[3]  # rollout ends mid-episode: bootstrap from its next obs
    a1 = 3.0 + GAMMA * v[3] - v[2] + GAMMA * LAM * a2
    np.testing.assert_allclose(adv.numpy(), [a0, a1, a2], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ret.numpy(), np.array([a0, a1, a2]) + [v[0], v[2], v[3]], rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(agent.rollout.episode_end[:3], [1.0, 0.0, 0.0])


def test_trainer_order_keeps_the_step_acted_before_the_update():
    """Trainer order per step: act -> (update if ready) -> record. The step acted before the
    update belongs to the next rollout, with the behaviour policy's log-prob."""
    agent = make_agent(rollout_steps=3, minibatch_size=3, epochs=1)
    o = observations(8, seed=2)
    for t in range(7):
        a = act(agent, o[t])
        lp = agent._pending["log_prob"][0]
        if agent.ready():
            agent.update(None)
        agent.record(o[t], a, 0.1, False, False, o[t + 1])
        assert agent.rollout.log_prob[agent.rollout.n - 1] == lp
    assert agent.rollout.n == 1 and agent.dropped_records == 0  # 3 + 3 consumed, step 6 pending in the new one


def test_update_runs_epochs_of_minibatches_and_clears_buffer():
    agent = make_agent(rollout_steps=8, minibatch_size=3, epochs=2)  # 3 minibatches per epoch (3, 3, 2)
    o = observations(9, seed=3)
    for t in range(8):
        agent.record(o[t], act(agent, o[t]), float(t), t == 4, False, o[t + 1])
    before = [p.detach().clone() for p in agent.parameters()]
    steps = []
    orig_step = agent.optimizer.step
    agent.optimizer.step = lambda *a, **k: (steps.append(1), orig_step(*a, **k))[1]
    metrics = agent.update(None)
    assert len(steps) == 6
    assert any(not torch.equal(a, b) for a, b in zip(before, agent.parameters()))
    assert agent.rollout.n == 0 and not agent.ready() and agent.rollout.boot_index == []
    assert metrics["ppo/clip_fraction"] >= 0 and metrics["ppo/approx_kl"] >= -1e-6
    assert set(agent.optimizers()) == {"ppo"}
    # every parameter (encoder, heads, log_std) is in the one optimiser
    assert {id(p) for p in agent.parameters()} == {id(p) for g in agent.optimizer.param_groups for p in g["params"]}


def test_non_finite_loss_raises_before_stepping_and_discards_rollout():
    agent = make_agent()
    o = observations(4, seed=4)
    for t in range(3):
        agent.record(o[t], act(agent, o[t]), float("nan") if t == 1 else 0.0, False, False, o[t + 1])
    before = [p.detach().clone() for p in agent.parameters()]
    with pytest.raises(NonFiniteError):
        agent.update(None)
    assert all(torch.equal(a, b) for a, b in zip(before, agent.parameters()))
    assert agent.rollout.n == 0 and not agent.ready()


# ----------------------------------------------------------------------------- acting
def test_act_clips_sample_stores_unclipped_and_log_prob():
    agent = make_agent(init_log_std=1.5)  # wide Gaussian: many samples fall outside [-1, 1]
    o = observations(1, seed=5)[0]
    many = {k: np.repeat(v[None], 64, 0) for k, v in o.items()}
    a, state = agent.act(many, np.zeros((64, ACT), np.float32), np.zeros(64), None, explore=True)
    assert a.shape == (64, ACT) and a.dtype == np.float32 and state is None
    assert np.all(np.abs(a) <= 1.0)
    p = agent._pending
    assert np.abs(p["u"]).max() > 1.0
    np.testing.assert_array_equal(a, np.clip(p["u"], -1, 1))
    with torch.no_grad():
        mean, value = agent.forward_heads(torch.as_tensor(many["image"]), torch.as_tensor(many["vector"]))
    lp = gaussian_log_prob(torch.as_tensor(p["u"]), mean, agent.log_std.detach().expand_as(mean))
    np.testing.assert_allclose(p["log_prob"], lp.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(p["value"], value.numpy(), rtol=1e-6, atol=1e-6)

    a1 = act(agent, o)
    u1 = agent._pending["u"][0].copy()
    agent.record(o, a1, 0.0, False, False, o)
    np.testing.assert_array_equal(agent.rollout.u[0], u1)  # the unclipped sample is stored
    np.testing.assert_array_equal(np.clip(agent.rollout.u[0], -1, 1), a1)


def test_deterministic_eval_action_is_clipped_mean_and_does_not_touch_rollout():
    agent = make_agent()
    with torch.no_grad():
        agent.policy_net[-1].bias.copy_(torch.tensor([3.0, -0.2]))  # mean beyond the action range in dim 0
    o = observations(3, seed=6)
    obs = {k: np.stack([x[k] for x in o]) for k in o[0]}
    e1, _ = agent.act(obs, np.zeros((3, ACT), np.float32), np.zeros(3), None, explore=False)
    e2, _ = agent.act(obs, np.zeros((3, ACT), np.float32), np.zeros(3), None, explore=False)
    np.testing.assert_array_equal(e1, e2)
    with torch.no_grad():
        mean, _ = agent.forward_heads(torch.as_tensor(obs["image"]), torch.as_tensor(obs["vector"]))
    np.testing.assert_allclose(e1, mean.clamp(-1, 1).numpy(), rtol=1e-6)
    assert np.all(e1[:, 0] == 1.0) and agent._pending is None


def test_checkpoint_roundtrip_and_parameter_counts(tmp_path):
    from dreamer_sac.training.checkpoint import load_checkpoint, save_checkpoint

    agent = make_agent()
    o = observations(4, seed=7)
    for t in range(3):
        agent.record(o[t], act(agent, o[t]), 1.0, False, False, o[t + 1])
    agent.update(None)
    save_checkpoint(tmp_path, 3, {"agent": agent}, agent.optimizers(), include_rng=False)
    other = make_agent(seed=9)
    load_checkpoint(tmp_path, {"agent": other}, other.optimizers())
    for (k, a), (_, b) in zip(agent.state_dict().items(), other.state_dict().items()):
        assert torch.equal(a, b), k
    counts = other.parameter_counts()
    assert counts["log_std"] == ACT and sum(counts.values()) == sum(p.numel() for p in other.parameters())
