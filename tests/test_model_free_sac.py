"""Model-free SAC baseline: encoder trained by the critic only, Eq. 18 targets on replay transitions."""

import math

import numpy as np
import pytest
import torch
from helpers import tiny_world_model_config

from dreamer_sac.agents.baselines_config import ModelFreeSACConfig
from dreamer_sac.agents.config import SACConfig
from dreamer_sac.agents.model_free_sac import ModelFreeSACAgent
from dreamer_sac.replay import ReplayRow, SequenceReplay
from dreamer_sac.training.checkpoint import load_checkpoint, save_checkpoint
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.utils import timing

IMAGE, VEC, ACT = (5, 32, 32), 125, 2


pytestmark = pytest.mark.usefixtures("one_thread")


wm_cfg = tiny_world_model_config


def make_agent(seed=0, **kw) -> ModelFreeSACAgent:
    torch.manual_seed(seed)
    return ModelFreeSACAgent(wm_cfg(), SACConfig(units=32, layers=2), ModelFreeSACConfig(batch_size=16, **kw),
                             image_shape=IMAGE, vector_dim=VEC, action_dim=ACT, device="cpu")


def filled_replay(episodes=4, length=8, terminate=True, seed=0) -> SequenceReplay:
    """Episodes of ``length`` actions (+ final row); the last transition terminates (or truncates)."""
    rng = np.random.default_rng(seed)
    rep = SequenceReplay(episodes * (length + 1), IMAGE, VEC, ACT, seed=seed)
    for _ in range(episodes):
        for t in range(length):
            last = t == length - 1
            image, vector = rng.integers(0, 256, IMAGE, dtype=np.uint8), rng.normal(size=VEC).astype(np.float32)
            action = rng.uniform(-1, 1, ACT).astype(np.float32)
            rewards = {"r_eff": rng.uniform(), "r_lane": -rng.uniform(), "r_term": -40.0 if last and terminate else 0.0}
            rep.add(ReplayRow(image, vector, action, rewards, terminated=last and terminate,
                              truncated=last and not terminate, is_first=t == 0))
        final = {"image": rng.integers(0, 256, IMAGE, dtype=np.uint8), "vector": rng.normal(size=VEC).astype(np.float32)}
        rep.add(ReplayRow.final(final, ACT))
    return rep


def obs(n=3, seed=0):
    rng = np.random.default_rng(seed)
    return {"image": rng.integers(0, 256, (n, *IMAGE), dtype=np.uint8),
            "vector": rng.normal(size=(n, VEC)).astype(np.float32)}


def test_update_returns_finite_prefixed_metrics_and_timings():
    agent = make_agent()
    timing.clear()
    metrics = agent.update(filled_replay())
    for k in ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", "target_mean",
              "critic_grad_norm", "actor_grad_norm"):
        assert math.isfinite(metrics[f"sac/{k}"]), k
    assert all(k.startswith("sac/") for k in metrics)
    phases = timing.pop()  # the phases go to the module timer, which the trainer reads
    for k in ("sample", "encoder", "targets", "critic", "actor"):
        assert phases[k] >= 0.0, k


def test_encoder_trained_by_critic_not_by_actor(monkeypatch):
    agent = make_agent()
    before = [p.detach().clone() for p in agent.encoder.parameters()]
    seen = {}
    orig_update, orig_actor = agent.sac.update, agent.sac.update_actor

    def spy_update(rows, **kwargs):
        seen["critic_feat_grad"] = rows.critic_feat.requires_grad
        seen["actor_feat_grad"] = rows.actor_feat.requires_grad
        return orig_update(rows, **kwargs)

    def spy_actor(actor_feat, weight=None):
        # the critic step has already moved the encoder; the actor step must not touch it
        seen["enc_after_critic"] = [p.detach().clone() for p in agent.encoder.parameters()]
        seen["enc_grad_after_critic"] = [None if p.grad is None else p.grad.clone() for p in agent.encoder.parameters()]
        out = orig_actor(actor_feat, weight)
        seen["enc_after_actor"] = [p.detach().clone() for p in agent.encoder.parameters()]
        seen["enc_grad_after_actor"] = [None if p.grad is None else p.grad.clone() for p in agent.encoder.parameters()]
        return out

    monkeypatch.setattr(agent.sac, "update", spy_update)
    monkeypatch.setattr(agent.sac, "update_actor", spy_actor)
    agent.update(filled_replay())

    assert seen["critic_feat_grad"] and not seen["actor_feat_grad"]
    changed = [not torch.equal(a, b) for a, b in zip(before, seen["enc_after_critic"])]
    assert all(changed), "every encoder tensor should move with the critic step"
    for a, b in zip(seen["enc_after_critic"], seen["enc_after_actor"]):
        assert torch.equal(a, b)
    for g0, g1 in zip(seen["enc_grad_after_critic"], seen["enc_grad_after_actor"]):
        assert g0 is not None and torch.equal(g0, g1)  # the actor loss added no gradient to the encoder

    # directly: the actor loss on the agent's detached embeddings gives the encoder no gradient
    agent.zero_grad(set_to_none=True)
    o = obs(8)
    feat = agent.encode(torch.as_tensor(o["image"]), torch.as_tensor(o["vector"])).detach()
    action, log_prob = agent.sac.actor(feat)
    q1, q2 = agent.sac.critic(feat, action)
    (agent.sac.alpha * log_prob - torch.minimum(q1, q2)).mean().backward()
    assert all(p.grad is None for p in agent.encoder.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in agent.sac.actor.parameters())


def _capture(monkeypatch, agent, replay):
    got = {}
    orig_sample, orig_update = replay.sample_transitions, agent.sac.update

    def sample(batch_size, device="cpu"):
        got["batch"] = orig_sample(batch_size, device)
        return got["batch"]

    def update(rows, **kwargs):
        got["target"], got["action"] = rows.critic_target.detach().clone(), rows.critic_action.detach().clone()
        return orig_update(rows, **kwargs)

    monkeypatch.setattr(replay, "sample_transitions", sample)
    monkeypatch.setattr(agent.sac, "update", update)
    return got


def test_target_is_reward_where_every_row_terminates(monkeypatch):
    agent = make_agent()
    replay = filled_replay(episodes=12, length=1, terminate=True)  # every transition terminates
    got = _capture(monkeypatch, agent, replay)
    agent.update(replay)
    b = got["batch"]
    assert b.terminated[:, 0].eq(1).all()
    torch.testing.assert_close(got["target"], b.reward[:, 0])
    torch.testing.assert_close(got["action"], b.action[:, 0])


def test_target_bootstraps_with_soft_value_of_next_obs(monkeypatch):
    agent = make_agent()
    replay = filled_replay(episodes=6, length=3, terminate=False)  # truncations keep c = 1
    got = _capture(monkeypatch, agent, replay)
    torch.manual_seed(123)
    agent.update(replay)
    b = got["batch"]
    assert b.terminated.eq(0).all() and b.truncated[:, 0].sum() > 0
    # recompute with the pre-update networks (fresh agent, same seed) and the same actor noise
    ref = make_agent()
    torch.manual_seed(123)
    with torch.no_grad():
        s_next = ref.encode(b.image[:, 1], b.vector[:, 1])
        y = b.reward[:, 0] + ref.sac.cfg.gamma * ref.sac.soft_value(s_next)
    torch.testing.assert_close(got["target"], y)


def test_critic_optimiser_holds_encoder_at_encoder_lr():
    agent = make_agent(encoder_lr=1e-3)
    opts = agent.optimizers()
    assert set(opts) == {"actor", "critic", "alpha"}
    groups = opts["critic"].param_groups
    enc_ids = {id(p) for p in agent.encoder.parameters()}
    crit_ids = {id(p) for p in agent.sac.critic.parameters()}
    assert {id(p) for p in groups[1]["params"]} == enc_ids and groups[1]["lr"] == 1e-3
    assert {id(p) for p in groups[0]["params"]} == crit_ids and groups[0]["lr"] == agent.sac.cfg.critic_lr
    assert not enc_ids & {id(p) for g in opts["actor"].param_groups for p in g["params"]}
    assert agent.embed_dim == agent.encoder.image_encoder.out_dim + agent.encoder.vector_encoder.out_dim


def test_act_shapes_range_and_deterministic_eval():
    agent = make_agent()
    o = obs(3)
    a, state = agent.act(o, np.zeros((3, ACT), np.float32), np.ones(3), None, explore=True)
    assert a.shape == (3, ACT) and a.dtype == np.float32 and np.all(np.abs(a) <= 1.0) and state is None
    e1, _ = agent.act(o, np.zeros((3, ACT), np.float32), np.ones(3), None, explore=False)
    e2, _ = agent.act(o, np.zeros((3, ACT), np.float32), np.ones(3), None, explore=False)
    np.testing.assert_array_equal(e1, e2)
    with torch.no_grad():
        mean, _ = agent.sac.actor.dist_params(agent.encode(torch.as_tensor(o["image"]), torch.as_tensor(o["vector"])))
    np.testing.assert_allclose(e1, torch.tanh(mean).numpy(), rtol=1e-6, atol=1e-6)
    single = {"image": o["image"][0], "vector": o["vector"][0]}
    a1, _ = agent.act(single, np.zeros(ACT, np.float32), np.ones(1), None, explore=True)
    assert a1.shape == (1, ACT)


def test_checkpoint_roundtrip_restores_modules_and_optimisers(tmp_path):
    agent = make_agent()
    replay = filled_replay()
    agent.update(replay)
    save_checkpoint(tmp_path, 1, {"agent": agent}, agent.optimizers(), include_rng=False)
    other = make_agent(seed=5)
    load_checkpoint(tmp_path, {"agent": other}, other.optimizers())
    for (k, a), (_, b) in zip(agent.state_dict().items(), other.state_dict().items()):
        assert torch.equal(a, b), k
    assert other.sac.critic_opt.state_dict()["param_groups"][1]["lr"] == agent.cfg.encoder_lr
    assert math.isfinite(other.update(replay)["sac/critic_loss"])


def test_target_encoder_is_a_polyak_average_and_encodes_the_next_observation(monkeypatch):
    """Issue 12, cause 5: s' comes from a Polyak target encoder (SAC-AE / DrQ), not the online one."""
    agent = make_agent()
    replay = filled_replay(episodes=6, length=3, terminate=False)
    enc0 = [p.detach().clone() for p in agent.encoder.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(enc0, agent.target_encoder.parameters()))
    assert all(not p.requires_grad for p in agent.target_encoder.parameters())
    agent.update(replay)
    tau = agent.cfg.encoder_tau
    for p0, p1, pt in zip(enc0, agent.encoder.parameters(), agent.target_encoder.parameters()):
        torch.testing.assert_close(pt, p0 + tau * (p1.detach() - p0))
    # the Eq. 18 target reads s' from the target encoder: perturb it so the two encoders differ
    with torch.no_grad():
        for p in agent.target_encoder.parameters():
            p.add_(0.1)
    seen = {}
    orig = agent.sac.td_target

    def td_target(reward, cont, next_feat):
        seen["next_feat"] = next_feat.detach().clone()
        return orig(reward, cont, next_feat)

    monkeypatch.setattr(agent.sac, "td_target", td_target)
    got = _capture(monkeypatch, agent, replay)
    frozen = [p.detach().clone() for p in agent.target_encoder.parameters()]
    ref = make_agent()
    with torch.no_grad():
        for p, s in zip(ref.encoder.parameters(), frozen):
            p.copy_(s)
    agent.update(replay)
    b = got["batch"]
    with torch.no_grad():
        expect = ref.encoder(b.image[:, 1], b.vector[:, 1])  # an encoder holding the target weights
        online = agent.encoder(b.image[:, 1], b.vector[:, 1])
    torch.testing.assert_close(seen["next_feat"], expect)
    assert not torch.allclose(seen["next_feat"], online)


def test_online_encoder_target_is_the_opt_out():
    agent = make_agent(target_encoder=False)
    assert agent.target_encoder is None
    assert not any(k.startswith("target_encoder") for k in agent.state_dict())
    agent.update(filled_replay(episodes=6, length=3, terminate=False))


def test_parameter_counts_leave_out_frozen_targets():
    """`train` prints these as the trainable parameters: the Polyak target encoder and the target
    critics are copies that no optimiser updates."""
    agent = make_agent()
    counts = agent.parameter_counts()
    assert "target_encoder" not in counts
    trainable = sum(p.numel() for p in agent.parameters() if p.requires_grad)
    assert sum(counts.values()) == trainable
    frozen = sum(p.numel() for p in agent.parameters() if not p.requires_grad)
    assert frozen >= sum(p.numel() for p in agent.target_encoder.parameters()) > 0
