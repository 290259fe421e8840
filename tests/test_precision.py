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
