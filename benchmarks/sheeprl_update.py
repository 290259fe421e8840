"""SheepRL 0.8.4 DreamerV3: time one gradient step (``train()``) on random batches (issue 8 anchor).

Runs INSIDE the benchmark-only environment (``.bench_env``, made by ``benchmarks/iteration.py
--sheeprl``); of ``dreamer_sac`` it loads only the standard-library file
``dreamer_sac/utils/memory.py`` (by path, for ``--keep-freed-memory``). Sizes are the issue's: batch 16 x 32, 64x64x3 image
+ 125-d vector, CNN 32-64-128-256, RSSM 256 deterministic + 32x32 stochastic, hidden 256, MLPs
2 x 256, horizon 15, continuous 2-d action, CPU, eager; float32 (``--precision 32-true``, SheepRL's
default) or bf16 mixed precision (``--precision bf16-mixed``: Lightning Fabric's
``torch.autocast(dtype=torch.bfloat16)`` around every module call, SheepRL's own setting, e.g. its
``dreamer_v3_dmc_walker_walk`` experiment), issue 15. Other Hydra overrides with ``--set``, e.g.
``--set algo.compile.enabled=True`` (SheepRL's ``torch.compile`` of the losses).

SheepRL's ``train()`` calls ``world_model_learning`` then ``behaviour_learning`` (imagination +
actor + critic) through the module's globals; both are wrapped here with timers, so one call of
the real ``train()`` yields the full time and its split. The target-critic Polyak update of the
main loop is included in "full".

Two modes:

    .bench_env/bin/python benchmarks/sheeprl_update.py --iters 10            # prints one JSON
    .bench_env/bin/python benchmarks/sheeprl_update.py --iters 10 --precision bf16-mixed
    .bench_env/bin/python benchmarks/sheeprl_update.py --serve               # worker for iteration.py

``--serve`` prints one JSON line ``{"ready": ..., "params": ...}``, then answers each stdin line
``run N`` with a JSON line of N per-iteration timings; ``quit`` ends it.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

OVERRIDES = [
    "exp=dreamer_v3", "env=dummy", "env.id=continuous_dummy", "env.screen_size={size}", "fabric.accelerator=cpu",
    "fabric.precision={precision}", "algo.per_rank_batch_size={batch}", "algo.per_rank_sequence_length={seq}",
    "algo.cnn_keys.encoder=[rgb]", "algo.mlp_keys.encoder=[state]", "algo.dense_units=256", "algo.mlp_layers=2",
    "algo.world_model.encoder.cnn_channels_multiplier=32",
    "algo.world_model.recurrent_model.recurrent_state_size=256",
    "algo.world_model.transition_model.hidden_size=256", "algo.world_model.representation_model.hidden_size=256",
    "algo.world_model.stochastic_size=32", "algo.world_model.discrete_size=32", "algo.horizon={horizon}",
]

PRECISIONS = ("32-true", "bf16-mixed")  # the two fabric.precision values SheepRL documents for its algorithms


def build(args):
    import gymnasium as gym
    import numpy as np
    import torch
    from hydra import compose, initialize_config_module
    from lightning.fabric import Fabric
    from omegaconf import OmegaConf

    import hydra as _hydra
    from sheeprl.algos.dreamer_v3 import dreamer_v3 as dv3
    from sheeprl.algos.dreamer_v3.agent import build_agent
    from sheeprl.algos.dreamer_v3.utils import Moments
    from sheeprl.utils.metric import MetricAggregator
    from sheeprl.utils.utils import dotdict

    torch.set_num_threads(args.threads)
    overrides = [o.format(size=args.image_size, batch=args.batch, seq=args.seq, horizon=args.horizon,
                          precision=args.precision) for o in OVERRIDES]
    overrides += list(args.set or [])
    with initialize_config_module(config_module="sheeprl.configs", version_base="1.3"):
        cfg = compose(config_name="config", overrides=overrides)
    cfg = dotdict(OmegaConf.to_container(cfg, resolve=True, throw_on_missing=False))
    # as sheeprl.cli.run_algorithm does with the default metric config (log_level 1): metrics on
    MetricAggregator.disabled = cfg.metric.log_level == 0 or len(cfg.metric.aggregator.metrics) == 0
    torch.set_float32_matmul_precision(cfg.float32_matmul_precision)
    fabric = Fabric(accelerator="cpu", devices=1, precision=cfg.fabric.precision)
    fabric.seed_everything(cfg.seed)

    S, V, A = args.image_size, args.vector_dim, args.action_dim
    obs_space = gym.spaces.Dict({
        "rgb": gym.spaces.Box(0, 255, shape=(3, S, S), dtype=np.uint8),
        "state": gym.spaces.Box(-20, 20, shape=(V,), dtype=np.float32),
    })
    world_model, actor, critic, target_critic, _player = build_agent(fabric, (A,), True, cfg, obs_space)
    inst = _hydra.utils.instantiate
    world_opt = inst(cfg.algo.world_model.optimizer, params=world_model.parameters(), _convert_="all")
    actor_opt = inst(cfg.algo.actor.optimizer, params=actor.parameters(), _convert_="all")
    critic_opt = inst(cfg.algo.critic.optimizer, params=critic.parameters(), _convert_="all")
    world_opt, actor_opt, critic_opt = fabric.setup_optimizers(world_opt, actor_opt, critic_opt)
    m = cfg.algo.actor.moments
    moments = Moments(m.decay, m.max, m.percentile.low, m.percentile.high)

    params = {
        "world_model": sum(p.numel() for p in world_model.parameters() if p.requires_grad),
        "actor": sum(p.numel() for p in actor.parameters() if p.requires_grad),
        "critic": sum(p.numel() for p in critic.parameters() if p.requires_grad),
    }
    params["total"] = sum(params.values())

    # random batches, as sample_batches() hands them to train(): (T, B, ...) float tensors
    g = torch.Generator().manual_seed(0)
    T, B = args.seq, args.batch

    def batch():
        return {
            "rgb": torch.randint(0, 256, (T, B, 3, S, S), generator=g, dtype=torch.uint8).float(),
            "state": torch.randn(T, B, V, generator=g),
            "actions": torch.rand(T, B, A, generator=g) * 2 - 1,
            "rewards": torch.randn(T, B, 1, generator=g),
            "terminated": (torch.rand(T, B, 1, generator=g) < 0.01).float(),
            "truncated": torch.zeros(T, B, 1),
            "is_first": (torch.rand(T, B, 1, generator=g) < 0.01).float(),
        }

    batches = [batch() for _ in range(2)]

    # timed wrappers of the two halves train() calls through the module's globals
    split = {}
    orig_wm, orig_beh = dv3.world_model_learning, dv3.behaviour_learning

    def timed(name, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            split[name] = time.perf_counter() - t0
            return out
        return wrapper

    dv3.world_model_learning = timed("world_model", orig_wm)
    dv3.behaviour_learning = timed("actor_critic", orig_beh)
    state = {"step": 0}

    def step():
        data = {k: v.clone() for k, v in batches[state["step"] % len(batches)].items()}
        t0 = time.perf_counter()
        tau = 1 if state["step"] == 0 else cfg.algo.critic.tau  # the main loop's target update
        if state["step"] % cfg.algo.critic.per_rank_target_network_update_freq == 0:
            for cp, tcp in zip(critic.module.parameters(), target_critic.parameters()):
                tcp.data.copy_(tau * cp.data + (1 - tau) * tcp.data)
        dv3.train(fabric, world_model, actor, critic, target_critic, world_opt, actor_opt, critic_opt, data, None, cfg,
                  True, (A,), moments)
        full = time.perf_counter() - t0
        state["step"] += 1
        return {"full": full, "world_model": split["world_model"], "actor_critic": split["actor_critic"]}

    plugin = fabric._precision  # what Fabric runs: e.g. MixedPrecision('bf16-mixed') = torch.autocast(bfloat16)
    info = {"sheeprl": __import__("sheeprl").__version__, "precision": getattr(plugin, "precision", cfg.fabric.precision),
            "precision_plugin": type(plugin).__name__, "precision_requested": args.precision, "keep_freed_memory": bool(args.keep_freed_memory), "torch": torch.__version__, "threads": torch.get_num_threads(),
            "params": params, "overrides": overrides, "image_size": S, "batch": B, "seq": T, "horizon": args.horizon}
    return step, info


def _load_memory_module():
    """dreamer_sac/utils/memory.py by path: the same allocator setting as our agents, without the package."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "dreamer_sac" / "utils" / "memory.py"
    spec = importlib.util.spec_from_file_location("dreamer_sac_memory", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--seq", type=int, default=32)
    ap.add_argument("--horizon", type=int, default=15)
    ap.add_argument("--vector-dim", type=int, default=125)
    ap.add_argument("--action-dim", type=int, default=2)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--precision", default="32-true", choices=PRECISIONS,
                    help="Lightning Fabric precision of SheepRL (fabric.precision): 32-true (default) or bf16-mixed")
    ap.add_argument("--set", action="append", help="extra Hydra override")
    ap.add_argument("--serve", action="store_true", help="worker mode (see module docstring)")
    ap.add_argument("--keep-freed-memory", action="store_true",
                    help="the glibc malloc setting Dreamer-SAC's agent applies on CPU (mmap off, high trim threshold)")
    args = ap.parse_args(argv)
    os.environ.setdefault("HYDRA_FULL_ERROR", "1")
    if args.keep_freed_memory and not _load_memory_module().keep_freed_memory():
        raise SystemExit("--keep-freed-memory: glibc's mallopt was refused (or DREAMER_SAC_KEEP_FREED_MEMORY=0 is set)")
    step, info = build(args)
    for _ in range(args.warmup):
        step()
    if not args.serve:
        runs = [step() for _ in range(args.iters)]
        print(json.dumps({**info, "runs": runs}))
        return
    out = sys.stdout
    out.write(json.dumps({"ready": True, **info}) + "\n")
    out.flush()
    for line in sys.stdin:
        cmd = line.split()
        if not cmd or cmd[0] == "quit":
            break
        if cmd[0] == "run":
            runs = [step() for _ in range(int(cmd[1]))]
            out.write(json.dumps({"runs": runs}) + "\n")
            out.flush()


if __name__ == "__main__":
    main()
