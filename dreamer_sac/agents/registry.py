"""The algorithm registry: one :class:`AlgoSpec` per algorithm, read by everything that lists or
builds algorithms (``presets.ALGOS`` and ``Config.algo``, the CLI's ``--algo`` choices, the
algorithm's own config block ``cfg.<block>``, its preset blocks, the compare grid, the
parametrised tests, :func:`make_agent`).

A new algorithm is one module with an :class:`~dreamer_sac.agents.base.Agent` subclass (and, if it
has settings of its own, a config dataclass) plus one ``register(AlgoSpec(...))`` call
(docs/architecture.md, "Adding an algorithm")::

    register(AlgoSpec("my-algo", build=lambda cfg, device, shape: MyAgent(cfg.my_algo, device=device, **shape),
                      summary="SAC with a twist", config=("my_algo", MyAlgoConfig),
                      presets={"cpu": {"my_algo": {"units": 128}, "train": {"train_ratio": 0.5}}}))

From then on ``--set my_algo.units=64`` works, ``dreamer-sac config`` lists the block, and every
saved config holds it.

Importing this module imports neither torch nor any agent: ``build`` imports its agent when called.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Mapping, Optional, Tuple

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
    # the algorithm's own config block: (name, dataclass with validate()), reachable as cfg.<name>
    config: Optional[Tuple[str, type]] = None
    world_model: bool = False  # has a world model: `dreamer-sac imagine` and the bias analysis apply
    compare: bool = True  # a method of the compare grid (Fig. 3, Table 2)
    # config keys the agent reads afresh at every update, so train.schedule may change them mid-run
    live_keys: Tuple[str, ...] = ()


_REGISTRY: Dict[str, AlgoSpec] = {}


def register(spec: AlgoSpec, replace: bool = False) -> AlgoSpec:
    """Add ``spec``; a second spec of the same name is an error unless ``replace``."""
    if spec.name in _REGISTRY and not replace:
        raise ValueError(f"algorithm {spec.name!r} is already registered")
    if spec.config is not None:
        block, cls = spec.config
        owner = next((s for s in _REGISTRY.values() if s.name != spec.name and s.config and s.config[0] == block), None)
        if owner is not None and owner.config[1] is not cls:
            raise ValueError(f"algorithm {spec.name!r}: config block {block!r} is already {owner.name!r}'s "
                             f"({owner.config[1].__name__})")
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


def config_blocks() -> Dict[str, type]:
    """The registered algorithms' own config blocks, {block name: dataclass}, in registration order."""
    out: Dict[str, type] = {}
    for spec in _REGISTRY.values():
        if spec.config is not None:
            out.setdefault(spec.config[0], spec.config[1])
    return out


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


# The presets' measured choices and their evidence: docs/presets.md.
from dreamer_sac.agents.baselines_config import DreamerV3Config, ModelFreeSACConfig, PPOConfig  # noqa: E402
from dreamer_sac.agents.config import DreamerSACConfig  # noqa: E402

register(AlgoSpec("dreamer-sac", _dreamer_sac, "SAC on world-model latents, real + imagined (the paper's method)",
                  world_model=True, live_keys=("dreamer_sac.real_nstep", "dreamer_sac.horizon", "sac.tau"),
                  config=("dreamer_sac", DreamerSACConfig),
                  presets={"paper": {"dreamer_sac": {"horizon": 5}},
                           "cpu": {"env": {"random_start": 0.25, "image_size": 48}, "world_model": {"lr": 3e-4}},
                           "debug": {"dreamer_sac": {"horizon": 3}}}))
register(AlgoSpec("dreamerv3", _dreamerv3, "DreamerV3 actor-critic on the same world model", world_model=True,
                  config=("dreamerv3", DreamerV3Config),
                  presets={"cpu": {"dreamerv3": {"units": 128}},
                           "debug": {"dreamerv3": {"units": 32, "layers": 1, "horizon": 4, "critic_bins": 31}}}))
register(AlgoSpec("sac", _sac, "model-free SAC on the same encoder", config=("sac_baseline", ModelFreeSACConfig),
                  # validations about as far apart in wall time as Dreamer-SAC's (SAC steps ~2.2x faster)
                  presets={"cpu": {"train": {"train_ratio": 0.25, "val_every": 6_000, "val_from": 30_000},
                                   "sac_baseline": {"batch_size": 128}},
                           "debug": {"sac_baseline": {"batch_size": 16}}}))
register(AlgoSpec("ppo", _ppo, "PPO on the same encoder", config=("ppo", PPOConfig),
                  presets={"cpu": {"ppo": {"units": 128, "rollout_steps": 1024}},
                           "debug": {"ppo": {"units": 32, "layers": 1, "rollout_steps": 64, "minibatch_size": 16,
                                             "epochs": 2}}}))
