"""Tests of dreamer_sac.world_model (small sizes except the paper-size parameter count)."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from helpers import random_sequence_batch
from dreamer_sac.world_model import (DiscreteLatent, GaussianLatent, ImageDecoder, ImageEncoder, RSSMState,
                                     WorldModel, WorldModelConfig, make_bins, symexp, symlog, twohot_decode,
                                     twohot_encode)
from dreamer_sac.world_model.distributions import twohot_cross_entropy, twohot_encode_value, twohot_targets
from dreamer_sac.world_model.networks import ChannelLayerNorm

IMG = (3, 16, 16)
VEC, ACT = 7, 2
B, T = 3, 6


def small_cfg(**kw) -> WorldModelConfig:
    base = dict(cnn_depth=4, mlp_units=32, mlp_layers=2, deter=32, stoch=4, classes=4, hidden=32)
    base.update(kw)
    return WorldModelConfig(**base)


def small_model(seed: int = 0, **kw) -> WorldModel:
    torch.manual_seed(seed)
    return WorldModel(small_cfg(**kw), IMG, VEC, ACT)


def randomize_zero_heads(wm: WorldModel) -> None:
    """Reward heads start with zero output layers; give them weights so gradients flow upstream."""
    with torch.no_grad():
        for head in (wm.r_eff_head, wm.r_lane_head, wm.r_term_head):
            head.out.weight.normal_(0.0, 0.3)


def batch(seed: int = 0, **kw):
    return random_sequence_batch(B, T, IMG, VEC, ACT, seed=seed, **kw)


def twin(wm: WorldModel, **kw) -> WorldModel:
    """A model with ``wm``'s weights and other config fields ``kw`` (loss settings)."""
    other = small_model(**kw)
    other.load_state_dict(wm.state_dict())
    return other


def seeded_loss(wm: WorldModel, bt, seed: int = 0):
    """``wm.loss(bt)`` with the latent samples drawn from ``seed``, so twins see the same samples."""
    torch.manual_seed(seed)
    return wm.loss(bt)


# ------------------------------------------------------------------------------------------------
# config
# ------------------------------------------------------------------------------------------------
def test_config_defaults_metadata_and_validate():
    cfg = WorldModelConfig()
    assert cfg.cnn_channels == (32, 64, 128, 256)
    assert (cfg.deter, cfg.stoch, cfg.classes, cfg.feature_dim, cfg.stoch_dim) == (256, 32, 32, 1280, 1024)
    assert cfg.grad_heads == ("decoder", "reward", "cont") and cfg.lr == 1e-4
    for f in dataclasses.fields(cfg):
        assert f.metadata.get("help"), f"{f.name} has no help"
    assert not {"feature_dim", "stoch_dim"} & {f.name for f in dataclasses.fields(cfg)}  # derived = properties
    choices = {f.name: f.metadata.get("choices") for f in dataclasses.fields(cfg)}
    assert choices["latent"] == ["discrete", "gaussian"] and choices["initial_state"] == ["learned", "zero"]
    assert set(choices["grad_heads"]) == {"decoder", "reward", "cont"}
    cfg.validate()
    with pytest.raises(ValueError, match=r"latent.*discrete.*gaussian"):
        WorldModelConfig(latent="beta").validate()
    with pytest.raises(ValueError, match=r"grad_heads.*subset"):
        WorldModelConfig(grad_heads=("decoder", "policy")).validate()
    with pytest.raises(ValueError, match="initial_state"):
        WorldModelConfig(initial_state="random").validate()
    assert WorldModelConfig(grad_heads=["reward", "cont"]).grad_heads == ("reward", "cont")
    assert WorldModelConfig(grad_heads="decoder").grad_heads == ("decoder",)
    assert WorldModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown"):
        WorldModelConfig.from_dict({"nope": 1})


# ------------------------------------------------------------------------------------------------
# distributions
# ------------------------------------------------------------------------------------------------
def test_symlog_symexp_and_twohot_roundtrip():
    x = torch.tensor([-40.0, -10.0, -1.5, 0.0, 0.3, 1.0, 10.0, 123.0])
    assert torch.allclose(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)
    bins = make_bins(255, -20.0, 20.0)
    w = twohot_encode(symlog(x), bins)
    assert w.shape == (8, 255)
    assert torch.allclose(w.sum(-1), torch.ones(8))
    assert ((w > 0).sum(-1) <= 2).all()
    # exact in symlog space: sum(w * bins) == symlog(x)
    assert torch.allclose((w * bins).sum(-1), symlog(x), atol=1e-5)
    # decode takes logits: log(w) reproduces w under softmax
    # symexp of the symlog-space mean inverts the encoding exactly ...
    dec = twohot_decode(torch.log(w), bins, mode="symexp_mean")
    assert torch.allclose(dec, x, rtol=1e-4, atol=1e-4)
    assert dec[3].abs() < 1e-5 and torch.isclose(dec[0], torch.tensor(-40.0), rtol=1e-4)
    # ... but its value-space expectation overshoots (symexp is convex): 0.3 -> 0.3035
    dec = twohot_decode(torch.log(w), bins)
    assert (dec.abs() > x.abs() + 1e-3)[[0, 2, 4, 5, 6, 7]].all()
    # the value-space encoding pairs with the expectation decode: exact for point targets
    wv = twohot_encode_value(x, bins)
    assert torch.allclose(wv.sum(-1), torch.ones(8)) and ((wv > 0).sum(-1) <= 2).all()
    torch.testing.assert_close((wv * symexp(bins)).sum(-1), x, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(twohot_decode(torch.log(wv), bins), x, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(twohot_targets(x, bins, "symexp_mean"), w)
    torch.testing.assert_close(twohot_targets(x, bins), wv)


def test_twohot_decode_of_a_mixture_is_its_mean_hand_computed():
    """Issue 12, cause 1: P(crash) = p at R = -40, else R = 0. The mean is -40 p; the old decode
    symexp(E[symlog R]) = symexp(-p * symlog 40) shrinks it (-0.45 instead of -4.0 at p = 0.1)."""
    a = symlog(torch.tensor(40.0))
    bins = torch.stack([-a, torch.tensor(0.0), a])  # bins exactly at symlog(-40), 0, symlog(40)
    for p, mean, old in [(0.1, -4.0, -0.44966), (0.5, -20.0, -5.40312)]:
        logits = torch.log(torch.tensor([p, 1.0 - p, 1e-30]))
        assert torch.isclose(twohot_decode(logits, bins), torch.tensor(mean), atol=1e-4)
        assert torch.isclose(twohot_decode(logits, bins, "symexp_mean"), torch.tensor(old), atol=1e-4)
    # real head bins: the cross-entropy optimum for targets -40 (10%) / 0 (90%) is the mixture of
    # their two-hot weights; it decodes to -4.0 exactly, and the symlog-space pair to -0.45
    bins = make_bins(255, -20.0, 20.0)
    for mode, expect in [("expected", -4.0), ("symexp_mean", -0.4497)]:
        targets = twohot_targets(torch.tensor([-40.0, 0.0]), bins, mode)
        w = 0.1 * targets[0] + 0.9 * targets[1]
        torch.testing.assert_close(twohot_decode(torch.log(w), bins, mode), torch.tensor(expect), rtol=1e-3, atol=1e-4)
        # and a head trained by cross-entropy on such samples gets there
        logits = torch.zeros(255, requires_grad=True)
        opt = torch.optim.Adam([logits], lr=0.1)
        samples = torch.tensor([-40.0] * 10 + [0.0] * 90)
        for _ in range(300):
            opt.zero_grad()
            twohot_cross_entropy(logits.expand(100, 255), samples, bins, mode).mean().backward()
            opt.step()
        assert abs(twohot_decode(logits.detach(), bins, mode).item() - expect) < 0.05 * abs(expect)
    # a zero-initialised head (uniform over symmetric bins up to symexp(20) ~ 5e8) decodes to exactly 0
    assert torch.equal(bins, -bins.flip(0))
    assert twohot_decode(torch.zeros(4, 255), bins).abs().max() == 0.0
    # computed in float32 from bf16 logits
    assert twohot_decode(torch.zeros(2, 255, dtype=torch.bfloat16), bins).dtype == torch.float32
    with pytest.raises(ValueError, match="mode"):
        twohot_decode(torch.zeros(255), bins, mode="median")
    # out-of-range values clamp to the edge bin
    edge = twohot_encode(torch.tensor([30.0, -30.0]), bins)
    assert edge[0, -1] == 1.0 and edge[1, 0] == 1.0


def test_unimix_floor_and_straight_through_sample():
    dist = DiscreteLatent(32, 32, unimix=0.01)
    logits = 100.0 * torch.randn(5, 32, 32)
    probs = dist.probs(logits)
    assert probs.min() >= 0.01 / 32 * (1 - 1e-5)
    assert torch.allclose(probs.sum(-1), torch.ones(5, 32))
    logits.requires_grad_(True)
    z = dist.sample(logits)
    hard = z.detach()
    assert torch.allclose(hard.sum(-1), torch.ones(5, 32), atol=1e-5)
    assert ((hard > 0.5).sum(-1) == 1).all()
    (z * torch.randn_like(z)).sum().backward()
    assert logits.grad.abs().sum() > 0
    # KL: zero for identical, positive otherwise
    a, b = torch.randn(4, 32, 32), torch.randn(4, 32, 32)
    assert torch.allclose(dist.kl(a, a), torch.zeros(4), atol=1e-5)
    assert (dist.kl(a, b) > 0).all()


def test_sample_is_gumbel_max_with_straight_through_probs():
    """The draw is argmax(log p + Gumbel) from one uniform per class; the gradient is that of p."""
    dist = DiscreteLatent(4, 6, unimix=0.01)
    logits = torch.randn(3, 4, 6, requires_grad=True)
    torch.manual_seed(7)
    z = dist.sample(logits)
    torch.manual_seed(7)
    u = torch.rand(3, 4, 6).clamp_(1e-20, 1.0 - 1e-7)
    p = dist.probs(logits)
    want = torch.nn.functional.one_hot(torch.argmax(torch.log(p) - torch.log(-torch.log(u)), -1), 6).float()
    torch.testing.assert_close(z.detach(), want)
    w = torch.randn(3, 4, 6)
    g, = torch.autograd.grad((z * w).sum(), logits)
    g_ref, = torch.autograd.grad((p * w).sum(), logits)
    torch.testing.assert_close(g, g_ref)


@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_kl_balanced_equals_two_detached_kls(latent):
    wm = small_model(latent=latent)
    b = batch()
    embed = wm.encode(b.image, b.vector)
    post, prior = wm.rssm.observe(embed, b.action, b.is_first)
    dyn, rep = wm.rssm.kl_balanced(post, prior)
    dyn_ref, rep_ref = wm.rssm.kl(post.detach(), prior), wm.rssm.kl(post, prior.detach())
    torch.testing.assert_close(dyn, dyn_ref)
    torch.testing.assert_close(rep, rep_ref)
    params = [p for p in wm.rssm.parameters() if p.requires_grad]
    for got, ref in ((dyn, dyn_ref), (rep, rep_ref), (0.5 * dyn + 0.1 * rep, 0.5 * dyn_ref + 0.1 * rep_ref)):
        g = torch.autograd.grad(got.mean(), params, retain_graph=True, allow_unused=True)
        g_ref = torch.autograd.grad(ref.mean(), params, retain_graph=True, allow_unused=True)
        for a, c in zip(g, g_ref):
            if a is None or c is None:
                assert a is None and c is None or (a if a is not None else c).abs().max() == 0
            else:
                torch.testing.assert_close(a, c)


def test_gaussian_kl_matches_torch():
    g = GaussianLatent(6, min_std=0.1)
    mean, std = g.params(torch.randn(3, 12))
    assert (std > 0.1).all()
    m2, s2 = g.params(torch.randn(3, 12))
    ref = torch.distributions.kl_divergence(torch.distributions.Normal(mean, std), torch.distributions.Normal(m2, s2)).sum(-1)
    assert torch.allclose(g.kl(mean, std, m2, s2), ref, atol=1e-5)


# ------------------------------------------------------------------------------------------------
# networks
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("hw,final,flat", [((84, 84), (5, 5), 6400), ((64, 64), (4, 4), 4096), ((37, 50), (2, 3), 1536)])
def test_encoder_decoder_shapes(hw, final, flat):
    enc = ImageEncoder((5, *hw), depth=32, kernel=4)
    assert enc.sizes[-1] == final and enc.out_dim == flat
    dec = ImageDecoder(20, enc, kernel=4)
    x = torch.zeros(2, 20)
    assert dec(x).shape == (2, 5, *hw)


@pytest.mark.parametrize("channels_last", [True, False])
def test_encoder_decoder_layouts_compute_the_same_map(channels_last, monkeypatch):
    """The channels-last fast path (and the cached inference weights) is the same function as NCHW."""
    torch.manual_seed(0)
    enc = ImageEncoder((5, 20, 20), depth=4, kernel=4)
    dec = ImageDecoder(12, enc, kernel=4)
    img, feat = torch.rand(3, 5, 20, 20) - 0.5, torch.randn(3, 12)
    monkeypatch.setattr(ImageEncoder, "channels_last", False)
    monkeypatch.setattr(ImageDecoder, "channels_last", False)
    ref_e, ref_d = enc(img), dec(feat)
    monkeypatch.setattr(ImageEncoder, "channels_last", channels_last)
    monkeypatch.setattr(ImageDecoder, "channels_last", channels_last)
    torch.testing.assert_close(enc(img), ref_e, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(dec(feat), ref_d, rtol=1e-5, atol=1e-5)
    with torch.no_grad():  # acting path: cached channels-last weights
        torch.testing.assert_close(enc(img), ref_e, rtol=1e-5, atol=1e-5)


def test_encoder_inference_weight_cache_follows_optimiser_steps():
    """The cached channels-last copies are refreshed after every in-place weight change."""
    torch.manual_seed(0)
    enc = ImageEncoder((3, 16, 16), depth=4, kernel=4)
    img = torch.rand(2, 3, 16, 16)
    opt = torch.optim.SGD(enc.parameters(), lr=0.5)
    for _ in range(3):
        with torch.no_grad():
            cached = enc(img)
        torch.testing.assert_close(cached, enc(img).detach(), rtol=1e-5, atol=1e-5)
        opt.zero_grad()
        enc(img).pow(2).sum().backward()
        opt.step()
        with torch.no_grad():
            assert not torch.allclose(enc(img), cached)  # not served from the stale cache
    enc.load_state_dict({k: torch.zeros_like(v) for k, v in enc.state_dict().items()})
    with torch.no_grad():
        torch.testing.assert_close(enc(img), enc.convs(img).reshape(2, -1))


def test_channel_layernorm_normalises_each_pixel():
    x = torch.randn(2, 8, 5, 5) * 3 + 1
    y = ChannelLayerNorm(8)(x)
    assert torch.allclose(y.mean(1), torch.zeros(2, 5, 5), atol=1e-5)
    assert torch.allclose(y.var(1, unbiased=False), torch.ones(2, 5, 5), atol=1e-3)


# ------------------------------------------------------------------------------------------------
# RSSM / world model shapes
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("latent", ["discrete", "gaussian"])
def test_observe_imagine_shapes(latent):
    wm = small_model(latent=latent)
    bt = batch()
    post, prior = wm.observe(bt.image, bt.vector, bt.action, bt.is_first)
    Fd = wm.feature_dim
    assert Fd == 32 + 16
    assert isinstance(post, RSSMState) and post.batch_shape == (B, T) and prior.batch_shape == (B, T)
    assert wm.feature(post).shape == (B, T, Fd)
    if latent == "discrete":
        assert post.logits.shape == (B, T, 4, 4)
        hard = post.stoch.detach().reshape(B, T, 4, 4)
        assert torch.allclose(hard.sum(-1), torch.ones(B, T, 4), atol=1e-5)
    else:
        assert post.mean.shape == post.std.shape == (B, T, 16)
    # B*T imagined starts
    start = post.detach().flatten()
    assert start.batch_shape == (B * T,)
    nxt = wm.imagine_step(start, torch.rand(B * T, ACT) * 2 - 1)
    assert nxt.batch_shape == (B * T,) and wm.feature(nxt).shape == (B * T, Fd)
    assert not torch.allclose(nxt.deter, start.deter)
    h = wm.heads(wm.feature(nxt), torch.zeros(B * T, ACT))
    for k in ("r_eff", "r_lane", "r_term", "reward", "cont"):
        assert h[k].shape == (B * T,)
    assert ((h["cont"] > 0) & (h["cont"] < 1)).all()
    # zero-initialised reward heads predict exactly 0 at init
    assert torch.equal(h["r_eff"], torch.zeros(B * T)) and h["r_term"].abs().max() < 1e-4
    assert torch.allclose(wm.reward(wm.feature(nxt), torch.zeros(B * T, ACT)), h["reward"])
    # online step
    st = wm.obs_step(None, torch.zeros(B, ACT), bt.image[:, 0], bt.vector[:, 0], torch.ones(B))
    assert st.batch_shape == (B,)
    rec = wm.decode(wm.feature(st))
    assert rec["image"].shape == (B, *IMG) and rec["vector"].shape == (B, VEC)


def test_is_first_resets_state_and_prev_action():
    wm = small_model()
    bt = batch(seed=3)
    k = 3
    is_first = torch.zeros(B, T)
    is_first[:, k] = 1.0
    with torch.no_grad():
        full, _ = wm.observe(bt.image, bt.vector, bt.action, is_first, sample=False)
        fresh, _ = wm.observe(bt.image[:, k:], bt.vector[:, k:], bt.action[:, k:], torch.zeros(B, T - k), sample=False)
        # the reset row ignores the history and the previous action: identical to a fresh start
        assert torch.allclose(full.deter[:, k:], fresh.deter, atol=1e-6)
        assert torch.allclose(full.logits[:, k:], fresh.logits, atol=1e-5)
        # a different previous action (row k-1) does not matter at a reset row
        act2 = bt.action.clone()
        act2[:, k - 1] = 0.9
        full2, _ = wm.observe(bt.image, bt.vector, act2, is_first, sample=False)
        assert torch.allclose(full2.deter[:, k], full.deter[:, k])
        # ... but does without the reset
        nores, _ = wm.observe(bt.image, bt.vector, act2, torch.zeros(B, T), sample=False)
        assert not torch.allclose(nores.deter[:, k], full.deter[:, k])
        # with sampling: the deter at every first row equals deter of a step from the initial state
        post, _ = wm.observe(bt.image, bt.vector, bt.action, is_first)
        d0 = wm.rssm._recur(wm.initial_state(B), torch.zeros(B, 32), wm.rssm._split_weights()[0])
        assert torch.allclose(post.deter[:, 0], d0, atol=1e-6) and torch.allclose(post.deter[:, k], d0, atol=1e-6)


def test_obs_step_matches_observe():
    wm = small_model()
    bt = batch(seed=4)
    with torch.no_grad():
        seq, _ = wm.observe(bt.image, bt.vector, bt.action, bt.is_first, sample=False)
        state, prev = None, torch.zeros(B, ACT)
        for t in range(T):
            first = bt.is_first[:, t].clone()
            if t == 0:
                first[:] = 1.0
            state = wm.obs_step(state, prev, bt.image[:, t], bt.vector[:, t], first, sample=False)
            prev = bt.action[:, t]
            assert torch.allclose(state.deter, seq.deter[:, t], atol=1e-5)
            assert torch.allclose(state.logits, seq.logits[:, t], atol=1e-4)


def test_zero_initial_state():
    wm = small_model(initial_state="zero")
    s = wm.initial_state(4)
    assert torch.equal(s.deter, torch.zeros(4, 32)) and torch.equal(s.stoch, torch.zeros(4, 16))
    assert not any("init_deter" in n for n, _ in wm.named_parameters())
    learned = small_model().initial_state(4)
    assert learned.stoch.detach().sum(-1).allclose(torch.full((4,), 4.0), atol=1e-5)  # one-hot mode per variable


def test_straight_through_gradient_reaches_encoder():
    wm = small_model()
    bt = batch()
    post, _ = wm.observe(bt.image, bt.vector, bt.action, bt.is_first)
    (post.stoch * torch.randn_like(post.stoch)).sum().backward()
    g = wm.image_encoder.convs[0].weight.grad
    assert g is not None and g.abs().sum() > 0


def test_model_posterior_respects_unimix():
    wm = small_model()
    with torch.no_grad():
        wm.rssm.post_out.weight.mul_(200.0)
    bt = batch()
    post, _ = wm.observe(bt.image, bt.vector, bt.action, bt.is_first)
    assert wm.rssm.dist.probs(post.logits).min() >= 0.01 / 4 * (1 - 1e-5)


# ------------------------------------------------------------------------------------------------
# losses
# ------------------------------------------------------------------------------------------------
KEYS = {"image", "vector", "r_eff", "r_lane", "r_term", "cont", "kl_dyn", "kl_rep", "total"}


def test_loss_keys_scales_and_masking():
    bt = batch(seed=2)
    wm = small_model(seed=1)
    randomize_zero_heads(wm)
    torch.manual_seed(0)
    losses, post, metrics = wm.loss(bt)
    assert set(losses) == KEYS and all(v.dim() == 0 for v in losses.values())
    assert torch.allclose(losses["total"], sum(v for k, v in losses.items() if k != "total"))
    assert isinstance(metrics["total_loss"], float) and abs(metrics["total_loss"] - losses["total"].item()) < 1e-4
    assert post.batch_shape == (B, T)
    # scales multiply the raw terms exactly
    wm2 = twin(wm, image_loss_scale=2.0, reward_term_scale=3.0, kl_rep_scale=0.7, free_nats=0.0)
    wm0 = twin(wm, free_nats=0.0)
    l2, _, _ = seeded_loss(wm2, bt)
    l0, _, _ = seeded_loss(wm0, bt)
    assert torch.allclose(l2["image"], 2.0 * l0["image"]) and torch.allclose(l2["r_term"], 3.0 * l0["r_term"])
    assert torch.allclose(l2["kl_rep"], 0.7 / 0.1 * l0["kl_rep"])
    # image loss = per-pixel squared error summed over (C,H,W), mean over (B,T)
    with torch.no_grad():
        torch.manual_seed(0)
        p, _ = wm0.observe(bt.image, bt.vector, bt.action, bt.is_first)
        rec = wm0.image_decoder(wm0.feature(p))
        ref = (rec - (bt.image.float() / 255 - 0.5)).pow(2).sum((2, 3, 4)).mean()
    assert torch.allclose(l0["image"], ref, rtol=1e-5)
    # reward / cont losses ignore is_last rows (no transition there)
    bt2 = bt.replace(r_eff=bt.r_eff + 50.0 * bt.is_last, r_term=bt.r_term + 40.0 * bt.is_last,
                    terminated=torch.where(bt.is_last.bool(), 1.0, bt.terminated))
    l3, _, _ = seeded_loss(wm0, bt2)
    for k in ("r_eff", "r_term", "cont"):
        assert torch.allclose(l3[k], l0[k]), k
    # the reward heads read the action a_t
    feat = wm.feature(post.detach())[:, 1]
    assert not torch.allclose(wm.reward(feat, torch.ones(B, ACT)), wm.reward(feat, -torch.ones(B, ACT)))


def test_free_bits_clamp_gives_constant_and_zero_grad():
    wm = small_model(free_nats=1e4)
    losses, _, metrics = wm.loss(batch())
    assert losses["kl_dyn"].item() == pytest.approx(0.5 * 1e4) and losses["kl_rep"].item() == pytest.approx(0.1 * 1e4)
    assert metrics["kl"] < 1e4
    (losses["kl_dyn"] + losses["kl_rep"]).backward()
    for n, p in wm.named_parameters():
        assert p.grad is None or torch.count_nonzero(p.grad) == 0, n
    # without free bits the KL sends gradients into the representation
    wm0 = small_model(free_nats=0.0)
    l0, _, _ = wm0.loss(batch())
    assert l0["kl_rep"] > 0
    (l0["kl_dyn"] + l0["kl_rep"]).backward()
    assert wm0.rssm.post_out.weight.grad.abs().sum() > 0 and wm0.rssm.prior_net.out.weight.grad.abs().sum() > 0


def test_balanced_kl_special_case_equals_plain_kl_gradient():
    """kl_dyn_scale = kl_rep_scale = 1 and free_nats = 0 give exactly the gradient of KL(q || p)."""
    bt = batch(seed=6)
    wm = small_model(seed=3, kl_dyn_scale=1.0, kl_rep_scale=1.0, free_nats=0.0)
    torch.manual_seed(0)
    losses, _, _ = wm.loss(bt)
    (losses["kl_dyn"] + losses["kl_rep"]).backward()
    balanced = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in wm.parameters()]
    wm.zero_grad(set_to_none=True)
    torch.manual_seed(0)
    post, prior = wm.observe(bt.image, bt.vector, bt.action, bt.is_first)
    plain = wm.rssm.kl(post, prior).mean()
    assert torch.allclose(2 * plain, losses["kl_dyn"] + losses["kl_rep"], rtol=1e-5)
    plain.backward()
    for g1, p in zip(balanced, wm.parameters()):
        g2 = p.grad if p.grad is not None else torch.zeros_like(p)
        assert torch.allclose(g1, g2, atol=1e-6, rtol=1e-4)


GROUP_LOSSES = {"decoder": ("image", "vector"), "reward": ("r_eff", "r_lane", "r_term"), "cont": ("cont",)}


@pytest.mark.parametrize("group", ["decoder", "reward", "cont"])
def test_grad_heads_detach(group):
    bt = batch(seed=5)
    for attached in (False, True):
        heads = ("decoder", "reward", "cont") if attached else tuple(g for g in ("decoder", "reward", "cont") if g != group)
        wm = small_model(seed=2, grad_heads=heads)
        randomize_zero_heads(wm)
        losses, _, _ = wm.loss(bt)
        sum(losses[k] for k in GROUP_LOSSES[group]).backward()
        rep = [p.grad for p in wm.representation_parameters()]
        rep_norm = sum(float(g.abs().sum()) for g in rep if g is not None)
        head_norm = sum(float(p.grad.abs().sum()) for p in wm.head_parameters(group) if p.grad is not None)
        assert head_norm > 0, f"{group} head gets no gradient"
        if attached:
            assert rep_norm > 0, f"{group} attached but no gradient reaches the representation"
            assert wm.image_encoder.convs[0].weight.grad.abs().sum() > 0
        else:
            assert rep_norm == 0.0, f"{group} detached but representation got gradient {rep_norm}"


# ------------------------------------------------------------------------------------------------
# training
# ------------------------------------------------------------------------------------------------
def test_train_step_updates_and_reports():
    wm = small_model()
    assert isinstance(wm.optimizer, torch.optim.Adam) and wm.optimizer.param_groups[0]["lr"] == 1e-4
    before = wm.rssm.gru.linear.weight.detach().clone()
    post, m = wm.train_step(batch())
    assert post.batch_shape == (B, T) and not post.deter.requires_grad
    assert all(isinstance(v, float) for v in m.values())
    assert m["grad_norm"] > 0 and {"total_loss", "kl", "post_entropy", "prior_entropy"} <= set(m)
    assert not torch.equal(before, wm.rssm.gru.linear.weight)
    assert len(wm.optimizer.state) > 0


def test_gaussian_variant_trains():
    wm = small_model(seed=0, latent="gaussian", cnn_depth=8, lr=3e-3)
    bt = batch(seed=1, structured=True)
    first = None
    for _ in range(15):
        _, m = wm.train_step(bt)
        first = first if first is not None else m["total_loss"]
    assert m["total_loss"] < 0.6 * first


def test_overfit_fixed_batch():
    wm = small_model(seed=0, cnn_depth=8, lr=3e-3)
    bt = batch(seed=0, structured=True)
    first = None
    for _ in range(120):
        _, m = wm.train_step(bt)
        first = first if first is not None else m["total_loss"]
    assert m["total_loss"] < first / 5.0, (first, m)
    assert m["r_eff_loss"] < 0.02 and m["r_term_loss"] < 0.5


# ------------------------------------------------------------------------------------------------
# paper size
# ------------------------------------------------------------------------------------------------
def test_paper_size_parameter_count():
    torch.manual_seed(0)
    wm = WorldModel(WorldModelConfig(), (5, 84, 84), 125, 2)
    n = sum(p.numel() for p in wm.parameters())
    assert wm.feature_dim == 1280 and wm.embed_dim == 6400 + 256
    assert n == 14_771_972, n  # documented in docs/world_model.md
    assert wm.image_decoder(torch.zeros(1, 1280)).shape == (1, 5, 84, 84)


def test_terminal_weight_weights_terminal_rows_in_reward_and_cont_losses():
    """world_model.terminal_weight = w: the reward/continue losses are the mean over transition rows
    with weight w on terminated rows and 1 elsewhere, Σ m_i l_i / Σ m_i (hand-computed from the
    per-row losses); the image loss and the metrics are unweighted; w = 1 is the plain mean."""
    import torch.nn.functional as F

    bt = batch(seed=2)
    term = torch.zeros(B, T)
    term[0, 1] = term[1, 4] = 1.0  # two terminated rows that carry a transition (valid there)
    bt = bt.replace(terminated=term * (1.0 - bt.is_last))
    assert (bt.terminated * bt.valid).sum() == 2
    w1 = small_model(seed=1)
    randomize_zero_heads(w1)
    w5 = twin(w1, terminal_weight=5.0)
    l1, _, m1 = seeded_loss(w1, bt)
    l5, _, m5 = seeded_loss(w5, bt)
    with torch.no_grad():
        torch.manual_seed(0)
        post, _ = w1.observe(bt.image, bt.vector, bt.action, bt.is_first)
        x = w1._head_input(w1.feature(post), bt.action)
        bce = F.binary_cross_entropy_with_logits(w1.cont_head(x).squeeze(-1), bt.cont, reduction="none")
    valid = bt.valid
    weight = valid * (1.0 + 4.0 * bt.terminated)
    assert torch.allclose(l1["cont"], (bce * valid).sum() / valid.sum(), rtol=1e-5)
    assert torch.allclose(l5["cont"], (bce * weight).sum() / weight.sum(), rtol=1e-5)
    assert not torch.allclose(l5["cont"], l1["cont"]) and not torch.allclose(l5["r_term"], l1["r_term"])
    assert torch.allclose(l5["image"], l1["image"])  # only the reward/continue heads are weighted
    assert m5["cont_acc"] == pytest.approx(m1["cont_acc"]) and m5["reward_mae"] == pytest.approx(m1["reward_mae"])


def test_next_state_heads_read_the_successor_state_in_the_loss():
    """world_model.head_input='next_state': row t's reward and continue targets (r_t, c_t of the
    transition o_t, a_t -> o_{t+1}) are predicted from feature(s_{t+1}), the posterior of row t+1;
    the segment's last row trains no head. Hand-computed from the heads on the shifted features."""
    import torch.nn.functional as F

    bt = batch(seed=2)
    term = torch.zeros(B, T)
    term[0, 1] = term[1, 4] = 1.0
    bt = bt.replace(terminated=term * (1.0 - bt.is_last))
    wm = small_model(seed=1, head_input="next_state")
    randomize_zero_heads(wm)
    # the heads read the feature only
    assert wm.cont_head.in_dim == wm.r_term_head.in_dim == wm.feature_dim
    assert small_model(seed=1).cont_head.in_dim == wm.feature_dim + ACT  # the paper's (s_t, a_t)
    losses, _, metrics = seeded_loss(wm, bt)
    with torch.no_grad():
        torch.manual_seed(0)
        post, _ = wm.observe(bt.image, bt.vector, bt.action, bt.is_first)
        nxt = wm.feature(post)[:, 1:]  # s_{t+1} for rows t = 0..T-2
        valid = bt.valid[:, :-1]
        bce = F.binary_cross_entropy_with_logits(wm.cont_head(nxt).squeeze(-1), bt.cont[:, :-1], reduction="none")
        r_eff = wm.r_eff_head(nxt).squeeze(-1)
        expected = wm.heads(None, None, nxt)
    assert torch.allclose(losses["cont"], (bce * valid).sum() / valid.sum(), rtol=1e-5)
    ref_eff = ((r_eff - bt.r_eff[:, :-1]).pow(2) * valid).sum() / valid.sum()
    assert torch.allclose(losses["r_eff"], ref_eff, rtol=1e-5)
    # the metrics compare the same rows
    ref_mae = ((expected["reward"] - bt.reward[:, :-1]).abs() * valid).sum() / valid.sum()
    assert metrics["reward_mae"] == pytest.approx(ref_mae.item(), rel=1e-4)
    # the targets of the last row do not enter (it has no successor in the segment)
    last = torch.zeros(B, T)
    last[:, -1] = 1.0
    bt2 = bt.replace(r_eff=bt.r_eff + 50.0 * last, terminated=torch.where(last.bool(), 1.0 - bt.is_last, bt.terminated))
    l2, _, _ = seeded_loss(wm, bt2)
    for k in ("r_eff", "cont"):
        assert torch.allclose(l2[k], losses[k]), k


def test_next_state_heads_need_the_next_feature_and_ignore_the_action():
    wm = small_model(seed=3, head_input="next_state")
    randomize_zero_heads(wm)
    f0, f1 = torch.randn(4, wm.feature_dim), torch.randn(4, wm.feature_dim)
    with pytest.raises(ValueError, match="head_input='next_state'"):
        wm.heads(f0, torch.zeros(4, ACT))
    a, b = wm.heads(f0, torch.ones(4, ACT), f1), wm.heads(f0, -torch.ones(4, ACT), f1)
    assert torch.allclose(a["reward"], b["reward"]) and torch.allclose(a["cont"], b["cont"])
    assert torch.allclose(a["reward"], wm.heads(None, None, f1)["reward"])
    assert torch.allclose(wm.reward(f0, torch.ones(4, ACT), f1), a["reward"])
    assert torch.allclose(wm.cont(f0, torch.ones(4, ACT), f1), a["cont"])
    assert not torch.allclose(wm.heads(f1, torch.ones(4, ACT), f0)["reward"], a["reward"])
    # the paper's alignment reads (s_t, a_t) and ignores next_feature
    paper = small_model(seed=3)
    assert paper.cfg.head_input == "state_action"
    assert torch.allclose(paper.heads(f0, torch.ones(4, ACT), f1)["cont"], paper.heads(f0, torch.ones(4, ACT))["cont"])


def test_memory_order_flat_pairs_elements_and_views_dense_layouts():
    from dreamer_sac.world_model.model import memory_order_flat

    g = torch.Generator().manual_seed(0)
    a = torch.randn(2, 3, 5, 4, 6, generator=g)
    b = torch.randn(2, 3, 5, 4, 6, generator=g)
    cl = lambda t: t.reshape(6, 5, 4, 6).contiguous(memory_format=torch.channels_last).reshape(2, 3, 5, 4, 6)
    for x, y in ((a, b), (cl(a), cl(b)), (cl(a), b), (a, cl(b))):
        fx, fy = memory_order_flat(x, y)
        assert fx.dim() == 1 and fx.numel() == a.numel()
        # same elements, paired index by index: the summed squared error is the unflattened one
        torch.testing.assert_close((fx - fy).pow(2).sum(), (a - b).pow(2).sum())
        torch.testing.assert_close(torch.sort(fx).values, torch.sort(a.reshape(-1)).values)
    shares = lambda f, t: f.untyped_storage().data_ptr() == t.untyped_storage().data_ptr()
    for x, y in ((cl(a), cl(b)), (a, b)):  # same dense layout: both flattened as views, no copy
        fx, fy = memory_order_flat(x, y)
        assert shares(fx, x) and shares(fy, y)
    fx, fy = memory_order_flat(cl(a), b)  # another layout: the second is copied
    assert not shares(fy, b)
    with pytest.raises(ValueError, match="shapes differ"):
        memory_order_flat(a, b[:, :2])
