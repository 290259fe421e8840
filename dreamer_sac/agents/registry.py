"""The algorithm registry: one :class:`AlgoSpec` per algorithm, read by everything that lists or
builds algorithms (``presets.ALGOS`` and ``Config.algo``, the CLI's ``--algo`` choices, the
per-algorithm preset blocks, the compare grid, the parametrised tests, :func:`make_agent`).

A new algorithm is one module with an :class:`~dreamer_sac.agents.base.Agent` subclass plus one
``register(AlgoSpec(...))`` call (docs/architecture.md, "Adding an algorithm")::

    register(AlgoSpec("my-algo", build=lambda cfg, device, shape: MyAgent(cfg.sac, device=device, **shape),
                      summary="SAC with a twist", presets={"cpu": {"train": {"train_ratio": 0.5}}}))

Importing this module imports neither torch nor any agent: ``build`` imports its agent when called.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Mapping, Tuple

from dreamer_sac.utils.names import LiveNames

# build(cfg, device, shape) -> Agent, with shape = {"image_shape", "vector_dim", "action_dim"}
Builder = Callable[[Any, Any, Dict[str, Any]], Any]


@dataclass(frozen=True)
class AlgoSpec:
    name: str  # the value of --algo / Config.algo
    build: Builder
    summary: str = ""
    # per-preset override blocks applied on top of the preset (same mechanism as presets.PRESETS)
    presets: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    world_model: bool = False  # has a world model: `dreamer-sac imagine` and the bias analysis apply
    compare: bool = True  # a method of the compare grid (Fig. 3, Table 2)
    # config keys the agent reads afresh at every update, so train.schedule may change them mid-run
    live_keys: Tuple[str, ...] = ()


_REGISTRY: Dict[str, AlgoSpec] = {}


def register(spec: AlgoSpec, replace: bool = False) -> AlgoSpec:
    """Add ``spec``; a second spec of the same name is an error unless ``replace``."""
    if spec.name in _REGISTRY and not replace:
        raise ValueError(f"algorithm {spec.name!r} is already registered")
    _REGISTRY[spec.name] = spec
    return spec


def unregister(name: str) -> None:
    _REGISTRY.pop(name, None)


def get(name: str) -> AlgoSpec:
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown algo {name!r}: registered are {list(_REGISTRY)}") from None


def names() -> Tuple[str, ...]:
    return tuple(_REGISTRY)


def world_model_algos() -> Tuple[str, ...]:
    return tuple(n for n, s in _REGISTRY.items() if s.world_model)


def compare_algos() -> Tuple[str, ...]:
    return tuple(n for n, s in _REGISTRY.items() if s.compare)


class AlgoNames(LiveNames):
    """A live, read-only view of the registered names (so a registration made after import shows
    up in ``ALGOS``, ``Config.algo``'s choices and the CLI's ``--algo`` choices)."""

    def __init__(self):
        super().__init__(names)


# ----------------------------------------------------------------------------- the paper's four
def _dreamer_sac(cfg, device, shape):
    from dreamer_sac.agents.dreamer_sac import DreamerSACAgent

    return DreamerSACAgent(cfg.world_model, cfg.sac, cfg.dreamer_sac, batch_size=cfg.train.batch_size,
                           seq_len=cfg.train.seq_len, device=device, reward_parts=cfg.env.reward_parts,
                           terminal_fraction=cfg.train.terminal_fraction, burn_in=cfg.train.burn_in, **shape)


def _dreamerv3(cfg, device, shape):
    from dreamer_sac.agents.dreamerv3 import DreamerV3Agent

    return DreamerV3Agent(cfg.world_model, cfg.dreamerv3, batch_size=cfg.train.batch_size,
                          seq_len=cfg.train.seq_len, device=device, reward_parts=cfg.env.reward_parts,
                          terminal_fraction=cfg.train.terminal_fraction, burn_in=cfg.train.burn_in, **shape)


def _sac(cfg, device, shape):
    from dreamer_sac.agents.model_free_sac import ModelFreeSACAgent

    return ModelFreeSACAgent(cfg.world_model, cfg.sac, cfg.sac_baseline, device=device, **shape)


def _ppo(cfg, device, shape):
    from dreamer_sac.agents.ppo import PPOAgent

    return PPOAgent(cfg.world_model, cfg.ppo, device=device, **shape)


# The cpu preset keeps the paper's 1-step real targets and tau 0.005 for Dreamer-SAC too: 10-step real
# targets with tau 0.05 fixed a stopping checkpoint in a critic refit but, trained with from the
# start, gave 98.4 (2% arrivals) at 60 minutes against 284.5 (benchmarks/results/learning_cpu/README.md)
# Issue 12 (2026-12-20): a quarter of Dreamer-SAC's cpu training resets start at a random point of the
# route (env.random_start; val and test always start at the beginning). 60 minutes on the 2-core AMD
# EPYC (fp32), 3 seeds: 285.7 [259.2, 306.0] test return, 82% arrivals, against 243.8 / 61% without
# (benchmarks/results/learning_cpu/README.md). Dreamer-SAC only: the baselines were not screened with it.
# Issue 12, cause 4 (2026-12-21): the cpu preset makes 1/4 of the paper's world-model updates per env
# step, each on half the rows, so its world model learns at 3e-4 (the paper and the other presets: 1e-4).
# 60 minutes on the same AMD EPYC, 3 seeds, pre-registered rule (final_wmlr3e4_6c8a999/plan.md): 306.4
# [303.1, 312.7] test return, 94% arrivals, 6% crashes, against 285.7 / 82% / 18% at 1e-4
# (benchmarks/results/learning_cpu/README.md). Dreamer-SAC only: the DreamerV3 baseline shares the
# world model but was not screened with it.
# Issue 12, cause 4 (2026-12-21): Dreamer-SAC's cpu preset sees a 48x48 top-down image (the view stays
# 60 m wide). The world-model update costs ~0.33 s instead of ~0.50 s, so the hour holds ~27,000 env
# steps instead of ~21,000. 60 minutes on the same AMD EPYC, 3 seeds, pre-registered rule
# (final_img48_030b857/plan.md): 303.6 [300.8, 306.1] test return, 93% arrivals, 4% crashes, against
# 306.4 / 94% / 6% at 64x64: a tie at equal wall time, at 1.5x less compute per env step
# (benchmarks/results/learning_cpu/README.md). Dreamer-SAC only: the baselines keep 64x64 (not screened).
register(AlgoSpec("dreamer-sac", _dreamer_sac, "SAC on world-model latents, real + imagined (the paper's method)",
                  world_model=True, live_keys=("dreamer_sac.real_nstep", "dreamer_sac.horizon", "sac.tau"),
                  presets={"cpu": {"env": {"random_start": 0.25, "image_size": 48}, "world_model": {"lr": 3e-4}}}))
register(AlgoSpec("dreamerv3", _dreamerv3, "DreamerV3 actor-critic on the same world model", world_model=True))
register(AlgoSpec("sac", _sac, "model-free SAC on the same encoder",
                  # SAC steps ~2.2x faster than Dreamer-SAC on 2 cores: validating every 6,000 env steps from
                  # 30,000 on spaces its validations about as far apart in wall time (~4 min, from ~20 min)
                  presets={"cpu": {"train": {"train_ratio": 0.25, "val_every": 6_000, "val_from": 30_000},
                                   "sac_baseline": {"batch_size": 128}}}))
register(AlgoSpec("ppo", _ppo, "PPO on the same encoder"))
