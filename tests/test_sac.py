"""SAC learner on feature vectors: policy density, twin critics, Polyak, temperature, gradient routing."""

import copy
import dataclasses
import math

import pytest
import torch
from torch import nn
from torch.distributions import Normal, TanhTransform, TransformedDistribution

from dreamer_sac.agents.config import DreamerSACConfig, SACConfig
from dreamer_sac.agents.sac import SAC, Actor, SACRows, TwinCritic

F_DIM, A_DIM = 6, 2


pytestmark = pytest.mark.usefixtures("one_thread")


def small_cfg(**kw) -> SACConfig:
    return SACConfig(**{"units": 16, "layers": 2, **kw})


def batch(n=32, seed=0):
    g = torch.Generator().manual_seed(seed)
    feat = torch.randn(n, F_DIM, generator=g)
    action = torch.rand(n, A_DIM, generator=g) * 2 - 1
    target = torch.randn(n, generator=g)
    return feat, action, target


# ----------------------------------------------------------------------------- actor
def test_actor_range_and_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    actor = Actor(F_DIM, 3, units=32, layers=2).double()
    feat = torch.randn(512, F_DIM, dtype=torch.float64)
    action, log_prob = actor(feat)
    assert action.shape == (512, 3) and log_prob.shape == (512,)
    assert action.abs().max() <= 1.0
    mean, log_std = actor.dist_params(feat)
    ref = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()]).log_prob(action).sum(-1)
    torch.testing.assert_close(log_prob, ref, rtol=1e-7, atol=1e-7)

    det, det_lp = actor(feat, deterministic=True)
    torch.testing.assert_close(det, torch.tanh(mean))
    ref_det = TransformedDistribution(Normal(mean, log_std.exp()), [TanhTransform()]).log_prob(det).sum(-1)
    torch.testing.assert_close(det_lp, ref_det, rtol=1e-7, atol=1e-7)


def test_actor_log_std_bounds_and_saturated_stability():
    actor = Actor(F_DIM, A_DIM, units=8, layers=1, log_std_min=-5, log_std_max=2)
    with torch.no_grad():
        last = actor.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([60.0, -60.0, 1e4, -1e4]))  # means +-60 (tanh saturates), raw log std +-1e4
    feat = torch.randn(4, F_DIM)
    mean, log_std = actor.dist_params(feat)
    torch.testing.assert_close(log_std[:, 0], torch.full((4,), 2.0))
    torch.testing.assert_close(log_std[:, 1], torch.full((4,), -5.0))
    with torch.no_grad():
        last.bias.copy_(torch.tensor([60.0, -60.0, -1e4, -1e4]))
    action, log_prob = actor(feat)
    assert torch.isfinite(log_prob).all(), "tanh log-det must stay finite when tanh(u) rounds to +-1"
    assert action.abs().max() <= 1.0
    # log(1 - tanh(u)^2) ~ 2 log 2 - 2|u| for large |u|: per dim ~ -0.5 eps^2 + 5 - 0.919 - (1.386 - 120)
    assert (log_prob > 200).all()


# ----------------------------------------------------------------------------- critics
def test_twin_critics_independent():
    torch.manual_seed(0)
    critic = TwinCritic(F_DIM, A_DIM, units=16, layers=2)
    p1 = {p.data_ptr() for p in critic.q1.parameters()}
    p2 = {p.data_ptr() for p in critic.q2.parameters()}
    assert p1.isdisjoint(p2)
    ids1, ids2 = {id(p) for p in critic.q1.parameters()}, {id(p) for p in critic.q2.parameters()}
    assert ids1.isdisjoint(ids2)
    feat, action, _ = batch()
    q1, q2 = critic(feat, action)
    assert q1.shape == q2.shape == (32,)
    assert not torch.allclose(q1, q2)
    # leading batch dims other than one are allowed
    q1b, _ = critic(feat.view(4, 8, F_DIM), action.view(4, 8, A_DIM))
    torch.testing.assert_close(q1b.reshape(-1), q1)


def test_target_critic_is_frozen_copy():
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    for pt, p in zip(sac.critic_target.parameters(), sac.critic.parameters()):
        assert not pt.requires_grad
        assert pt.data_ptr() != p.data_ptr()
        torch.testing.assert_close(pt, p)


# ----------------------------------------------------------------------------- polyak
def test_polyak_moves_by_exactly_tau():
    sac = SAC(small_cfg(tau=0.005), F_DIM, A_DIM)
    with torch.no_grad():
        for p in sac.critic.parameters():
            p.fill_(1.0)
        for p in sac.critic_target.parameters():
            p.fill_(0.0)
    sac.polyak_update()
    # hand check: 0 + 0.005 * (1 - 0) = 0.005 ; again: 0.005 + 0.005 * (1 - 0.005) = 0.009975
    assert sac.critic_target.q1[0].weight[0, 0].item() == pytest.approx(0.005, abs=1e-9)
    sac.polyak_update()
    for p in sac.critic_target.parameters():
        torch.testing.assert_close(p, torch.full_like(p, 0.009975))


def test_update_polyak_uses_post_step_online_weights():
    torch.manual_seed(0)
    sac = SAC(small_cfg(tau=0.1), F_DIM, A_DIM)
    before = [p.detach().clone() for p in sac.critic_target.parameters()]
    feat, action, target = batch()
    sac.update(SACRows(feat, action, target, feat))
    for p0, pt, po in zip(before, sac.critic_target.parameters(), sac.critic.parameters()):
        torch.testing.assert_close(pt, p0 + 0.1 * (po.detach() - p0))
    w0, wo, wt = before[0][0, 0].item(), sac.critic.q1[0].weight[0, 0].item(), sac.critic_target.q1[0].weight[0, 0].item()
    assert wt == pytest.approx(0.9 * w0 + 0.1 * wo, abs=1e-7)
    assert wo != w0


# ----------------------------------------------------------------------------- temperature
@pytest.mark.parametrize("target_entropy,direction", [(-10.0, -1), (10.0, +1)])
def test_alpha_moves_toward_target_entropy(target_entropy, direction):
    # max entropy of a tanh-Gaussian on [-1, 1]^2 is 2 log 2 ~ 1.39 < 10, and the policy entropy is far above -10.
    torch.manual_seed(0)
    sac = SAC(small_cfg(target_entropy=target_entropy, alpha_lr=1e-2), F_DIM, A_DIM)
    feat, action, target = batch()
    alphas = [sac.alpha.item()]
    for _ in range(5):
        m = sac.update(SACRows(feat, action, target, feat))
        assert m["entropy"] < 10 and m["entropy"] > -10
        alphas.append(sac.alpha.item())
    steps = [b - a for a, b in zip(alphas, alphas[1:])]
    assert all(direction * s > 0 for s in steps), alphas


def test_target_entropy_none_means_minus_action_dim():
    assert SAC(small_cfg(target_entropy=None), F_DIM, 3).target_entropy == -3.0
    assert SAC(small_cfg(), F_DIM, 3).target_entropy == -2.0


# ----------------------------------------------------------------------------- critic fitting & gradient routing
def test_critic_fits_fixed_target():
    torch.manual_seed(0)
    sac = SAC(small_cfg(critic_lr=3e-3, units=32), F_DIM, A_DIM)
    feat, action, _ = batch(64)
    target = feat[:, 0] * 2.0 + action[:, 1]
    losses = [sac.update(SACRows(feat, action, target, feat))["critic_loss"] for _ in range(100)]
    assert losses[-1] < 0.05 * losses[0], (losses[0], losses[-1])


def test_row_weights_scale_the_critic_actor_and_alpha_losses_hand_computed():
    """Weighted losses (issue 12, ``imagined_weighting='reach'``): mean over rows of w * term."""
    torch.manual_seed(0)
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    feat, action, _ = batch(4)
    target = torch.tensor([1.0, -2.0, 0.5, 3.0])
    w = torch.tensor([1.0, 0.5, 0.0, 0.25])
    with torch.no_grad():
        q1, q2 = sac.critic(feat, action)
    expect = (w * 0.5 * ((q1 - target) ** 2 + (q2 - target) ** 2)).mean()
    stats = sac.update_critic(feat, action, target, weight=w)
    assert stats["critic_loss"].item() == pytest.approx(expect.item(), rel=1e-5)
    # actor and alpha: all-zero weights give exactly zero losses and leave the actor unchanged
    before = [p.detach().clone() for p in sac.actor.parameters()]
    a_stats = sac.update_actor(feat, weight=torch.zeros(4))
    assert a_stats["actor_loss"].item() == 0.0 and a_stats["alpha_loss"].item() == 0.0
    assert all(torch.equal(p0, p1) for p0, p1 in zip(before, sac.actor.parameters()))


def test_zero_weight_rows_do_not_change_the_critic_update():
    torch.manual_seed(0)
    feat, action, _ = batch(6)
    target = torch.randn(6)
    base = SAC(small_cfg(), F_DIM, A_DIM)
    a, b = SAC(small_cfg(), F_DIM, A_DIM), SAC(small_cfg(), F_DIM, A_DIM)
    a.load_state_dict(base.state_dict())
    b.load_state_dict(base.state_dict())
    w = torch.tensor([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    a.update_critic(feat, action, target, weight=w)
    # same gradient direction as the unweighted loss over the first three rows, at half the size
    # (the weighted mean divides by 6 rows, the unweighted by 3); with Adam the step is identical
    b.update_critic(feat[:3], action[:3], target[:3])
    for pa, pb in zip(a.critic.parameters(), b.critic.parameters()):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6)


def test_extra_critic_params_trained_by_critic_loss_only():
    torch.manual_seed(0)
    enc = nn.Linear(5, F_DIM)
    sac = SAC(small_cfg(grad_clip=0.0), F_DIM, A_DIM, extra_critic_params=enc.parameters())
    x = torch.randn(16, 5)
    _, action, target = batch(16)

    # expected gradients of the critic loss alone, before the update
    q1, q2 = sac.critic(enc(x), action)
    loss = 0.5 * ((q1 - target) ** 2 + (q2 - target) ** 2).mean()
    critic_params = list(sac.critic.parameters())
    g_all = torch.autograd.grad(loss, list(enc.parameters()) + critic_params)
    enc_w0 = enc.weight.detach().clone()
    actor_w0 = [p.detach().clone() for p in sac.actor.parameters()]

    feat = enc(x)
    m = sac.update(SACRows(feat, action, target, actor_feat=feat))  # actor gets the SAME non-detached tensor
    assert m["critic_loss"] == pytest.approx(loss.item(), rel=1e-6)
    got = [p.grad for p in list(enc.parameters()) + critic_params]
    for g, e in zip(got, g_all):
        assert g is not None
        torch.testing.assert_close(g, e)  # no contribution from the actor loss
    assert not torch.equal(enc.weight.detach(), enc_w0), "critic optimiser must step the extra params"
    assert any(not torch.equal(p, p0) for p, p0 in zip(sac.actor.parameters(), actor_w0))
    # the extra params are not part of the SAC state_dict
    assert all(not k.startswith("_extra") for k in sac.state_dict())


def test_actor_loss_does_not_change_critic_weights():
    torch.manual_seed(0)
    sac = SAC(small_cfg(critic_lr=1e-3), F_DIM, A_DIM)
    feat, action, target = batch()
    ref = copy.deepcopy(sac.critic)
    opt = torch.optim.Adam(ref.parameters(), lr=1e-3, eps=sac.cfg.adam_eps)
    q1, q2 = ref(feat, action)
    l = 0.5 * ((q1 - target) ** 2 + (q2 - target) ** 2).mean()
    l.backward()
    torch.nn.utils.clip_grad_norm_(ref.parameters(), sac.cfg.grad_clip)
    opt.step()
    sac.update(SACRows(feat, action, target, feat))
    for p, r in zip(sac.critic.parameters(), ref.parameters()):
        torch.testing.assert_close(p, r)


# ----------------------------------------------------------------------------- soft value / act
def test_soft_value_uses_target_critics():
    torch.manual_seed(0)
    sac = SAC(small_cfg(init_alpha=0.5), F_DIM, A_DIM)
    feat, _, _ = batch(8)
    torch.manual_seed(1)
    v = sac.soft_value(feat)
    assert v.shape == (8,) and not v.requires_grad
    # manual: same actor sample, target critics
    torch.manual_seed(1)
    a, lp = sac.actor(feat)
    tq1, tq2 = sac.critic_target(feat, a)
    torch.testing.assert_close(v, torch.minimum(tq1, tq2).detach() - 0.5 * lp.detach())

    with torch.no_grad():
        for p in sac.critic.parameters():
            p.add_(1.0)
    torch.manual_seed(1)
    torch.testing.assert_close(sac.soft_value(feat), v)
    with torch.no_grad():
        for p in sac.critic_target.parameters():
            p.add_(1.0)
    torch.manual_seed(1)
    assert not torch.allclose(sac.soft_value(feat), v)


def test_act_inference_mode_and_td_target():
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    feat, action, _ = batch(8)
    with torch.inference_mode():
        a = sac.act(feat)
        ad = sac.act(feat.view(2, 4, F_DIM), deterministic=True)
        y = sac.td_target(torch.ones(8), torch.zeros(8), feat)
    assert a.shape == (8, A_DIM) and ad.shape == (2, 4, A_DIM) and a.abs().max() <= 1
    torch.testing.assert_close(y, torch.ones(8))  # c = 0 -> y = r
    # inference-mode targets are accepted by update
    m = sac.update(SACRows(feat, action, y, feat))
    assert set(m) >= {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean", "q_std", "target_mean"}
    assert all(isinstance(v, float) and math.isfinite(v) for v in m.values())
    assert m["target_mean"] == pytest.approx(1.0)


def test_update_shape_asserts():
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    feat, action, target = batch(8)
    with pytest.raises(AssertionError, match="critic_target"):
        sac.update(SACRows(feat, action, target[:, None], feat))
    with pytest.raises(AssertionError, match="critic_action"):
        sac.update(SACRows(feat, action[:, :1], target, feat))
    with pytest.raises(AssertionError, match="actor_feat"):
        sac.update(SACRows(feat, action, target, feat[:, :3]))


def test_optimizer_state_roundtrip():
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    feat, action, target = batch(8)
    sac.update(SACRows(feat, action, target, feat))
    other = SAC(small_cfg(), F_DIM, A_DIM)
    other.load_state_dict(sac.state_dict())
    other.load_optimizers_state_dict(sac.optimizers_state_dict())
    torch.manual_seed(3)
    m1 = sac.update(SACRows(feat, action, target, feat))
    torch.manual_seed(3)
    m2 = other.update(SACRows(feat, action, target, feat))
    assert m1 == pytest.approx(m2)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_smoke():
    sac = SAC(small_cfg(), F_DIM, A_DIM).cuda()
    feat, action, target = (t.cuda() for t in batch(8))
    m = sac.update(SACRows(feat, action, target, feat))
    assert math.isfinite(m["critic_loss"])


# ----------------------------------------------------------------------------- config
def test_sac_config_defaults_are_the_paper():
    c = SACConfig()
    assert (c.actor_lr, c.critic_lr, c.gamma, c.tau, c.target_entropy, c.units, c.layers) == (3e-4, 3e-4, 0.99, 0.005, -2.0, 256, 2)
    for cls in (SACConfig, DreamerSACConfig):
        for f in dataclasses.fields(cls):
            assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help"
    d = DreamerSACConfig()
    assert (d.horizon, d.use_real, d.td_target) == (5, True, "nstep")
    assert dataclasses.fields(DreamerSACConfig)[2].metadata["choices"] == ("nstep", "1step")
    c.validate(), d.validate()


@pytest.mark.parametrize("kw,name", [
    ({"tau": 0.0}, "tau"), ({"gamma": 1.5}, "gamma"), ({"actor_lr": 0.0}, "actor_lr"), ({"units": 0}, "units"),
    ({"log_std_min": 3.0}, "log_std_min"), ({"grad_clip": -1.0}, "grad_clip"), ({"init_alpha": 0.0}, "init_alpha"),
    ({"target_entropy": float("nan")}, "target_entropy"),
])
def test_sac_config_validation_names_field(kw, name):
    with pytest.raises(ValueError, match=name):
        SACConfig(**kw).validate()


def test_dreamer_sac_config_validation():
    DreamerSACConfig(horizon=0).validate()  # real only (model-free-like) is fine
    DreamerSACConfig(horizon=1, use_real=False, td_target="1step").validate()  # A1
    with pytest.raises(ValueError, match="no data for SAC"):
        DreamerSACConfig(horizon=0, use_real=False).validate()
    with pytest.raises(ValueError, match="horizon"):
        DreamerSACConfig(horizon=-1).validate()
    with pytest.raises(ValueError, match="td_target"):
        DreamerSACConfig(td_target="lambda").validate()


def test_act_is_the_actor_sample_without_log_density():
    torch.manual_seed(0)
    actor = Actor(F_DIM, A_DIM, 16, 2)
    sac = SAC(small_cfg(), F_DIM, A_DIM)
    sac.actor.load_state_dict(actor.state_dict())
    feat = torch.randn(6, F_DIM)
    for deterministic in (False, True):
        torch.manual_seed(3)
        want, _ = actor(feat, deterministic)
        torch.manual_seed(3)
        torch.testing.assert_close(sac.act(feat, deterministic), want.detach())


def test_critic_column_split_equals_concat():
    """The actor-loss path (first Linear column-split) is the same map and the same action gradient."""
    torch.manual_seed(0)
    critic = TwinCritic(F_DIM, A_DIM, 16, 2)
    feat, action = torch.randn(5, F_DIM), torch.randn(5, A_DIM)
    a1 = action.clone().requires_grad_(True)
    q_split = critic(feat, a1)  # feat needs no grad, action does -> split path
    a2 = action.clone().requires_grad_(True)
    f2 = feat.clone().requires_grad_(True)
    q_cat = critic(f2, a2)  # concat path
    for qs, qc in zip(q_split, q_cat):
        torch.testing.assert_close(qs, qc)
    torch.testing.assert_close(torch.autograd.grad(sum(q.sum() for q in q_split), a1)[0],
                               torch.autograd.grad(sum(q.sum() for q in q_cat), a2)[0])
