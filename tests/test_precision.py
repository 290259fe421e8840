"""bf16 mixed precision (issue 15): precision selection, config validation, float32 parameters /
gradients / losses under bf16 autocast, bf16 losses close to float32, deterministic bf16
evaluation, float32 checkpoints that load in either precision. Debug-preset sizes, no simulator."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from helpers import random_sequence_batch

from dreamer_sac.agents import make_agent, registry
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import resolve
from dreamer_sac.training.checkpoint import load_checkpoint, save_checkpoint
from dreamer_sac.utils import precision as prec

pytestmark = pytest.mark.usefixtures("one_thread")
CPU = torch.device("cpu")


# ------------------------------------------------------------------ selection logic (capability mocked)
@pytest.fixture
def caps(monkeypatch):
    """Set what the machine can do: caps(amx=..., cuda_bf16=...)."""

    def set_caps(amx: bool = False, cuda_bf16: bool = False):
        monkeypatch.setattr(prec, "cpu_has_amx_bf16", lambda: amx)
        monkeypatch.setattr(prec, "cuda_bf16_supported", lambda: cuda_bf16)

    return set_caps


def test_auto_is_fp32_on_a_cpu_without_amx(caps):
    caps(amx=False)
    assert prec.resolve_precision("auto", "cpu") == "fp32"


def test_auto_is_bf16_on_a_cpu_with_amx(caps):
    caps(amx=True)
    assert prec.resolve_precision("auto", "cpu") == "bf16"


def test_auto_on_cuda_follows_bf16_support(caps):
    caps(amx=False, cuda_bf16=True)
    assert prec.resolve_precision("auto", "cuda") == "bf16"
    caps(amx=True, cuda_bf16=False)
    assert prec.resolve_precision("auto", "cuda") == "fp32"  # the CPU's AMX says nothing about the GPU


def test_explicit_choices(caps):
    caps(amx=True, cuda_bf16=True)
    assert prec.resolve_precision("fp32", "cpu") == "fp32"
    assert prec.resolve_precision("fp32", "cuda") == "fp32"
    assert prec.resolve_precision("bf16", "cuda") == "bf16"
    caps(amx=False, cuda_bf16=False)
    with pytest.warns(RuntimeWarning, match="without AMX"):
        assert prec.resolve_precision("bf16", "cpu") == "bf16"  # runs (slowly): allowed with a warning
    with pytest.raises(ConfigError, match="does not support bfloat16"):
        prec.resolve_precision("bf16", "cuda")
    with pytest.raises(ConfigError, match="allowed values"):
        prec.resolve_precision("fp16", "cpu")


def test_amx_probe_reads_cpuinfo_flags(monkeypatch, tmp_path):
    import builtins

    real_open = builtins.open
    for flags, expected in (("fpu sse avx512f amx_bf16 amx_tile", True), ("fpu sse avx512f avx512_bf16", False)):
        info = tmp_path / "cpuinfo"
        info.write_text(f"processor\t: 0\nflags\t\t: {flags}\n")
        monkeypatch.setattr(builtins, "open", lambda p, *a, **k: real_open(info if p == "/proc/cpuinfo" else p, *a, **k))
        prec.cpu_has_amx_bf16.cache_clear()
        assert prec.cpu_has_amx_bf16() is expected
    monkeypatch.setattr(builtins, "open", real_open)
    prec.cpu_has_amx_bf16.cache_clear()


def test_autocast_context():
    with prec.autocast("bf16", CPU):
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype == torch.bfloat16
    with prec.autocast("fp32", CPU):
        assert torch.nn.functional.linear(torch.ones(2, 3), torch.ones(4, 3)).dtype == torch.float32
    with pytest.raises(ValueError):
        prec.autocast("auto", CPU)


# ------------------------------------------------------------------ config
def test_config_field_default_and_validation():
    assert resolve("dreamer-sac", "debug").train.precision == "auto"
    assert resolve("dreamer-sac", "debug", ["train.precision=bf16"]).train.precision == "bf16"
    with pytest.raises(ConfigError, match=r"train\.precision='fp16'.*allowed values"):
        resolve("dreamer-sac", "debug", ["train.precision=fp16"])


def test_make_agent_resolves_precision(caps):
    caps(amx=False)
    assert make_agent(resolve("dreamer-sac", "debug"), CPU).precision == "fp32"
    caps(amx=True)
    agent = make_agent(resolve("dreamer-sac", "debug"), CPU)
    assert agent.precision == agent.world_model.precision == "bf16"
    agent = make_agent(resolve("dreamerv3", "debug", ["train.precision=fp32"]), CPU)
    assert agent.precision == agent.world_model.precision == "fp32"


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_model_free_agents_report_the_float32_they_compute_in(caps, algo):
    # no part of SAC or PPO runs under autocast, so neither auto nor an explicit bf16 may be reported
    # (and saved in run_info.json) as bf16
    caps(amx=True)
    for requested in ("auto", "bf16"):
        agent = make_agent(resolve(algo, "debug", [f"train.precision={requested}"]), CPU)
        assert agent.precision == "fp32" and not agent.has_mixed_precision
    assert make_agent(resolve("dreamer-sac", "debug"), CPU).has_mixed_precision


# ------------------------------------------------------------------ numerics
def build(algo="dreamer-sac", precision="bf16", seed=0):
    cfg = resolve(algo, "debug", [f"train.precision={precision}"])
    torch.manual_seed(seed)
    with _quiet():  # bf16 on a CPU without AMX warns (it still runs)
        agent = make_agent(cfg, CPU)
    return cfg, agent


class _quiet:
    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.simplefilter("ignore", RuntimeWarning)

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def debug_batch(cfg, seed=0):
    e = cfg.env
    return random_sequence_batch(cfg.train.batch_size, cfg.train.seq_len, e.image_shape, e.vector_dim, e.action_dim,
                                 seed=seed, structured=True)


@pytest.mark.parametrize("algo", registry.world_model_algos())
def test_bf16_world_model_step_keeps_float32_params_grads_losses(algo):
    cfg, agent = build(algo, "bf16")
    wm = agent.world_model
    batch = debug_batch(cfg)
    post, metrics = wm.train_step(batch)
    assert all(np.isfinite(v) for v in metrics.values()), metrics
    for name, p in wm.named_parameters():
        assert p.dtype == torch.float32, name
        assert p.grad is None or (p.grad.dtype == torch.float32 and torch.isfinite(p.grad).all()), name
    for state in wm.optimizer.state.values():
        assert all(v.dtype == torch.float32 for v in state.values() if torch.is_tensor(v) and v.is_floating_point())
    for v in post.as_dict().values():
        assert v.dtype == torch.float32
    losses, _, _ = wm.loss(batch)
    assert all(v.dtype == torch.float32 for v in losses.values())
    # imagination and heads hand float32 to the actor-critic
    start = post.flatten()
    nxt = wm.imagine_step(start, torch.zeros(start.batch_shape[0], 2))
    assert all(v.dtype == torch.float32 for v in nxt.as_dict().values())
    heads = wm.heads(wm.feature(nxt), torch.zeros(start.batch_shape[0], 2))
    assert all(v.dtype == torch.float32 and torch.isfinite(v).all() for v in heads.values())
    assert wm.decode(wm.feature(nxt))["image"].dtype == torch.float32


def test_bf16_losses_close_to_fp32_on_the_same_batch():
    cfg, a32 = build("dreamer-sac", "fp32")
    _, a16 = build("dreamer-sac", "bf16")
    a16.load_state_dict(a32.state_dict())
    batch = debug_batch(cfg, seed=3)
    torch.manual_seed(1)
    l32, _, _ = a32.world_model.loss(batch, sample=False)
    torch.manual_seed(1)
    l16, _, _ = a16.world_model.loss(batch, sample=False)
    for k in l32:
        ref, got = float(l32[k].detach()), float(l16[k].detach())
        assert abs(got - ref) <= 0.03 * abs(ref) + 0.02, (k, ref, got)


def test_bf16_training_steps_stay_finite_and_learn():
    cfg, agent = build("dreamer-sac", "bf16")
    batch = debug_batch(cfg, seed=4)
    first = agent.world_model.train_step(batch)[1]["total_loss"]
    for _ in range(15):
        last = agent.world_model.train_step(batch)[1]
    assert np.isfinite(last["total_loss"]) and np.isfinite(last["grad_norm"])
    assert last["total_loss"] < first


@pytest.mark.parametrize("algo", registry.world_model_algos())
def test_bf16_evaluation_acting_is_deterministic(algo):
    cfg, agent = build(algo, "bf16")
    agent.eval()
    batch = debug_batch(cfg, seed=5)
    n = batch.image.shape[0]

    def rollout():
        state, prev, out = None, np.zeros((n, 2), np.float32), []
        for t in range(batch.image.shape[1]):
            obs = {"image": batch.image[:, t].numpy(), "vector": batch.vector[:, t].numpy()}
            torch.manual_seed(100 + t)  # a different RNG state must not matter when not exploring
            prev, state = agent.act(obs, prev, batch.is_first[:, t].numpy(), state, explore=False)
            out.append(prev.copy())
        return np.stack(out)

    a, b = rollout(), rollout()
    assert a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_array_equal(a, b)


# ------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("save_in,load_in", [("bf16", "fp32"), ("fp32", "bf16")])
def test_checkpoint_is_float32_and_loads_in_either_precision(tmp_path, save_in, load_in):
    cfg, src = build("dreamer-sac", save_in)
    batch = debug_batch(cfg, seed=6)
    src.world_model.train_step(batch)
    save_checkpoint(tmp_path, 7, {"agent": src}, src.optimizers())
    from safetensors import safe_open

    files = list(tmp_path.rglob("*.safetensors"))
    assert files
    for f in files:
        with safe_open(str(f), "pt") as fh:
            for key in fh.keys():
                t = fh.get_tensor(key)
                assert not t.is_floating_point() or t.dtype == torch.float32, (f.name, key, t.dtype)
    _, dst = build("dreamer-sac", load_in, seed=1)
    load_checkpoint(tmp_path, {"agent": dst}, dst.optimizers())
    for (k, p), q in zip(src.state_dict().items(), dst.state_dict().values()):
        assert q.dtype == p.dtype and torch.equal(p, q), k
    assert dst.precision == load_in
    _, metrics = dst.world_model.train_step(batch)  # the optimiser state continues in the other precision
    assert np.isfinite(metrics["total_loss"])


# ------------------------------------------------------------------ LayerNorm numerics under bf16
@pytest.fixture(scope="module")
def ln_bench():
    """benchmarks/layer_norm_bf16.py: its test case (ln_case) and error measure (rel)."""
    import sys
    from pathlib import Path

    bench = str(Path(__file__).resolve().parents[1] / "benchmarks")
    sys.path.insert(0, bench)
    try:
        import layer_norm_bf16
    finally:
        sys.path.remove(bench)
    return layer_norm_bf16


def _ln_grads(norm, x, dy, affine=None):
    """Output and gradients of sum(dy * norm(x)) for x and the weight and bias of ``affine``
    (default ``norm``; a ChannelLayerNorm's are in ``norm.norm``), under bf16 autocast."""
    affine = norm if affine is None else affine
    xg = x.clone().requires_grad_()
    norm.zero_grad()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = norm(xg)
    y.backward(dy)
    return y.detach(), xg.grad, affine.weight.grad.clone(), affine.bias.grad.clone()


def test_layer_norm_weight_and_bias_gradients_are_float32_accurate_under_bf16(ln_bench):
    """65,536 rows x 16 channels (a channel LayerNorm of 64 images at 32 x 32): against float64 on
    the same bf16 inputs the weight and bias gradients are float32-accurate (torch's bf16 kernel,
    norm_precision='autocast', sums them in bf16: ~20-30% error here on torch 2.13)."""
    from dreamer_sac.world_model.networks import LayerNorm

    x, w, b, dy = ln_bench.ln_case(65_536, 16)
    _rel = ln_bench.rel
    ref = torch.nn.LayerNorm(16).double()
    with torch.no_grad():
        ref.weight.copy_(w)
        ref.bias.copy_(b)
    xr = x.double().requires_grad_()
    ref(xr).backward(dy.double())
    norm = LayerNorm(16)
    with torch.no_grad():
        norm.weight.copy_(w)
        norm.bias.copy_(b)
    y, gx, gw, gb = _ln_grads(norm, x, dy)
    assert y.dtype == torch.bfloat16  # bf16 out, as the next bf16 layer expects
    assert _rel(gw, ref.weight.grad) < 1e-4 and _rel(gb, ref.bias.grad) < 1e-4
    assert _rel(gx, xr.grad) < 1e-2  # the input gradient is bf16 (rounding only)
    assert _rel(y, ref(x.double()).detach()) < 1e-2


def test_norm_precision_auto_is_float32_inside_on_cpu_only():
    """'auto' (the default): float32 inside for bf16/fp16 inputs on CPU, torch's kernel on CUDA
    (its layer_norm accumulates the weight/bias gradients in float32); float32 inputs never."""
    from dreamer_sac.world_model.networks import LayerNorm

    norm = LayerNorm(8)
    assert norm.fp32 and norm.auto  # the defaults = norm_precision 'auto'
    assert norm.fp32_inside(torch.bfloat16, "cpu") and norm.fp32_inside(torch.float16, "cpu")
    assert not norm.fp32_inside(torch.bfloat16, "cuda") and not norm.fp32_inside(torch.float32, "cpu")
    norm.auto = False  # 'fp32'
    assert norm.fp32_inside(torch.bfloat16, "cuda") and norm.fp32_inside(torch.bfloat16, "cpu")
    norm.fp32 = False  # 'autocast'
    assert not norm.fp32_inside(torch.bfloat16, "cpu") and not norm.fp32_inside(torch.bfloat16, "cuda")


def test_autocast_norm_precision_is_torchs_bf16_layer_norm_exactly(ln_bench):
    from dreamer_sac.world_model.networks import LayerNorm

    x, w, b, dy = ln_bench.ln_case(512, 32, seed=1)
    ours, torchs = LayerNorm(32), torch.nn.LayerNorm(32)
    for m in (ours, torchs):
        with torch.no_grad():
            m.weight.copy_(w)
            m.bias.copy_(b)
    ours.fp32 = False
    for a, t in zip(_ln_grads(ours, x, dy), _ln_grads(torchs, x, dy)):
        assert torch.equal(a, t)
    # a float32 input is nn.LayerNorm's path in either setting
    ours.fp32 = True
    xf = x.float()
    assert torch.equal(ours(xf), torchs(xf))


def test_world_model_sets_the_norm_options_from_its_config():
    from dreamer_sac.world_model.networks import ChannelLayerNorm, LayerNorm

    for norm_precision, compiled in (("auto", False), ("fp32", False), ("autocast", True)):
        cfg = resolve("dreamer-sac", "debug", [f"world_model.norm_precision={norm_precision}",
                                               f"world_model.compile_channel_norm={str(compiled).lower()}"])
        wm = make_agent(cfg, CPU).world_model
        norms = [m for m in wm.modules() if isinstance(m, LayerNorm)]
        channel = [m for m in wm.modules() if isinstance(m, ChannelLayerNorm)]
        # every LayerNorm of the model is ours: 4 encoder + 3 decoder channel norms, the MLPs, the RSSM's
        assert len(channel) == 7 and len(norms) >= len(channel) + 3
        assert not any(isinstance(m, torch.nn.LayerNorm) and not isinstance(m, LayerNorm) for m in wm.modules())
        assert all(m.fp32 == (norm_precision != "autocast") and m.auto == (norm_precision == "auto") for m in norms)
        assert all(m.compiled == compiled for m in channel)
    with pytest.raises(ConfigError, match="world_model.norm_precision='half'"):
        resolve("dreamer-sac", "debug", ["world_model.norm_precision=half"])


def _channel_case():
    from dreamer_sac.world_model.networks import ChannelLayerNorm

    g = torch.Generator().manual_seed(2)
    x = torch.randn(8, 16, 8, 8, generator=g).to(torch.bfloat16).contiguous(memory_format=torch.channels_last)
    dy = torch.randn(8, 16, 8, 8, generator=g).to(torch.bfloat16)
    norm = ChannelLayerNorm(16)
    with torch.no_grad():
        norm.norm.weight.copy_(torch.randn(16, generator=g) * 0.3 + 1)
        norm.norm.bias.copy_(torch.randn(16, generator=g) * 0.1)
    return norm, x, dy


def _channel_grads(norm, x, dy):
    return _ln_grads(norm, x, dy, affine=norm.norm)


def test_compiled_channel_norm_matches_the_eager_float32_path():
    pytest.importorskip("torch._inductor")
    norm, x, dy = _channel_case()
    eager = _channel_grads(norm, x, dy)
    norm.compiled = True
    compiled = _channel_grads(norm, x, dy)
    for e, c in zip(eager, compiled):
        assert e.dtype == c.dtype and e.shape == c.shape
        torch.testing.assert_close(c.float(), e.float(), rtol=2e-2, atol=2e-2)  # bf16 outputs / input grads
    torch.testing.assert_close(compiled[2], eager[2], rtol=1e-4, atol=1e-4)  # float32 weight / bias grads
    torch.testing.assert_close(compiled[3], eager[3], rtol=1e-4, atol=1e-4)


def test_compiled_channel_norm_is_eager_without_grad_and_falls_back_when_compiling_fails(monkeypatch):
    from dreamer_sac.world_model import networks

    norm, x, dy = _channel_case()
    eager = _channel_grads(norm, x, dy)
    norm.compiled = True
    calls = []

    def broken(*args):
        calls.append(1)
        raise RuntimeError("no C++ compiler found\nmore detail")

    monkeypatch.setattr(networks, "_compiled_channel_norm", lambda: broken)
    monkeypatch.setattr(networks, "_COMPILE_FAILED", False)
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        norm(x)  # acting: never the compiled kernel
    assert calls == []
    with pytest.warns(RuntimeWarning, match="compile_channel_norm: torch.compile failed .*no C\\+\\+ compiler found"):
        fallback = _channel_grads(norm, x, dy)
    assert calls == [1]
    for e, f in zip(eager, fallback):
        assert torch.equal(e, f)
    _channel_grads(norm, x, dy)  # later calls go straight to the eager path
    assert calls == [1]
