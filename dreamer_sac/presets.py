"""The top-level config tree and the named presets ``paper``, ``cpu`` and ``debug``.

Defaults are the paper's values, so ``paper`` changes nothing but is spelled out for clarity.
A preset is an ordered block of overrides; ``--set`` overrides are applied after it. The resolved
config is printed and saved by every run.

    resolve("dreamer-sac", "cpu", ["dreamer_sac.horizon=10"])   # -> Config
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any, Dict, List, Mapping, Optional, Sequence

from dreamer_sac.agents import registry
from dreamer_sac.agents.config import SACConfig
from dreamer_sac.config import ConfigError, apply_overrides, config_fields, describe_fields, parse_set_args, to_dict
from dreamer_sac.envs.config import EnvConfig
from dreamer_sac.training.config import TrainConfig
from dreamer_sac.world_model.config import WorldModelConfig

ALGOS = registry.AlgoNames()  # the registered algorithms, live (dreamer_sac/agents/registry.py)


@dataclass
class Config:
    """The shared blocks are fields; each registered algorithm adds its own block (``cfg.dreamer_sac``,
    ``cfg.dreamerv3``, ``cfg.sac_baseline``, ``cfg.ppo``: its :class:`~dreamer_sac.agents.registry.AlgoSpec`'s
    ``config``), present in every config so that any saved config loads whatever its algorithm."""

    algo: str = field(default="dreamer-sac", metadata={"help": "Algorithm (agents/registry.py).", "choices": ALGOS})
    preset: str = field(default="paper", metadata={"help": "Preset the config was built from (informational)."})
    seed: int = field(default=0, metadata={"help": "Random seed of torch, numpy, replay sampling and env scenario order."})
    device: str = field(default="auto", metadata={"help": "torch device: auto (cuda if available), cpu, cuda, cuda:N."})
    env: EnvConfig = field(default_factory=EnvConfig)
    world_model: WorldModelConfig = field(default_factory=WorldModelConfig)
    sac: SACConfig = field(default_factory=SACConfig)  # the SAC learner, shared by Dreamer-SAC and model-free SAC
    train: TrainConfig = field(default_factory=TrainConfig)

    EXTRA_BLOCKS_BEFORE = "train"  # where the algorithms' blocks sit in listings and config.json

    @staticmethod
    def extra_blocks() -> Dict[str, type]:
        return registry.config_blocks()

    def __getattr__(self, name: str):  # only called when normal lookup fails: an algorithm's block, made on first use
        blocks = registry.config_blocks()
        if name in blocks:
            value = blocks[name]()
            object.__setattr__(self, name, value)
            return value
        raise AttributeError(f"{type(self).__name__!s} has no attribute {name!r}")

    def validate(self) -> "Config":
        if self.algo not in ALGOS:
            raise ConfigError(f"algo={self.algo!r}: allowed values are {list(ALGOS)}")
        if not (self.device in ("auto", "cpu", "cuda", "mps") or self.device.startswith("cuda:")):
            raise ConfigError(f"device={self.device!r}: allowed values are auto, cpu, cuda, cuda:N, mps")
        for f in config_fields(self):
            block = getattr(self, f.name)
            if not hasattr(block, "validate"):
                continue
            try:
                block.validate()
            except ConfigError:
                raise
            except (ValueError, TypeError) as exc:  # blocks raise ValueError naming their field
                raise ConfigError(f"{f.name}: {exc}") from None
        for f in config_fields(self):  # checks that relate a block to others (e.g. a signal to its heads)
            check = getattr(getattr(self, f.name), "validate_in", None)
            if check is not None:
                check(self)
        from dreamer_sac.training.schedule import check_schedule

        check_schedule(self, registry.get(self.algo).live_keys)
        return self

    def to_dict(self) -> Dict[str, Any]:
        return to_dict(self)


# Ordered override blocks. Keys are dotted paths or nested dicts of the Config tree.
PRESETS: Dict[str, Dict[str, Any]] = {
    # The paper's Sec. 4.1 hyperparameters (all of them are already the defaults).
    "paper": {
        "train": {"total_steps": 40_000, "train_ratio": 1.0, "batch_size": 16, "seq_len": 32},
        "env": {"image_size": 84},
    },
    # Learns on 2 CPU cores in about an hour: smaller image and networks, fewer updates per step
    # (measured choices: docs/presets.md and benchmarks/results/).
    "cpu": {
        "env": {"image_size": 64},
        "world_model": {"cnn_depth": 16, "mlp_units": 128, "deter": 128, "stoch": 16, "classes": 16, "hidden": 128,
                        "decoder_proj": "bottleneck"},
        # fewer updates than the paper: a lower start alpha, so the entropy bonus does not swamp the reward (docs/presets.md)
        "sac": {"units": 128, "init_alpha": 0.1},
        # One iteration every 4 env steps; the policy is chosen on the val maps (the test maps only report),
        # so no test evaluation runs inside the training time: `train --preset cpu --minutes 60` is the
        # protocol of benchmarks/learning.py (docs/presets.md)
        "train": {"total_steps": 40_000, "prefill": 1_000, "train_ratio": 0.25, "batch_size": 16, "seq_len": 16,
                  "eval_every": 0, "eval_episodes": 10, "final_eval_episodes": 50, "checkpoint_every": 2_500,
                  "log_every": 250,
                  # rare terminal rows reach the heads; the late policy swings, so keep the val-best (docs/presets.md)
                  "terminal_fraction": 0.25, "val_every": 3_000, "val_from": 15_000, "val_episodes": 20,
                  # the update dominates an env step on 2 cores: step the simulator first, then update on all cores
                  "overlap_env": False},
    },
    # Seconds; for tests and smoke runs. Not meant to learn.
    "debug": {
        "env": {"image_size": 32, "horizon": 40},
        "world_model": {"cnn_depth": 4, "mlp_units": 32, "mlp_layers": 1, "deter": 32, "stoch": 4, "classes": 4,
                        "hidden": 32, "reward_bins": 31, "decoder_proj": "bottleneck"},
        "sac": {"units": 32, "layers": 1},
        "train": {"total_steps": 120, "prefill": 40, "train_ratio": 0.25, "batch_size": 4, "seq_len": 8,
                  "eval_every": 0, "eval_episodes": 1, "checkpoint_every": 60, "log_every": 20,
                  "tensorboard": False, "env_timeout": 60.0},
    },
}

def algo_preset(preset: str, algo: str) -> Mapping[str, Any]:
    """The per-algorithm adjustments on top of ``preset`` (the algorithm's registry entry holds them)."""
    return registry.get(algo).presets.get(preset, {})


def resolve(algo: str, preset: str, sets: Sequence[str] | Mapping[str, Any] = (), seed: Optional[int] = None,
            device: Optional[str] = None) -> Config:
    """Defaults -> preset -> per-algo preset -> ``--set`` overrides -> seed/device flags; validated."""
    if algo not in ALGOS:
        raise ConfigError(f"--algo {algo!r}: allowed values are {list(ALGOS)}")
    if preset not in PRESETS:
        raise ConfigError(f"--preset {preset!r}: allowed values are {sorted(PRESETS)}")
    cfg = Config()
    apply_overrides(cfg, PRESETS[preset])
    apply_overrides(cfg, algo_preset(preset, algo))
    cfg.algo = algo
    cfg.preset = preset
    overrides = parse_set_args(sets) if not isinstance(sets, Mapping) else dict(sets)
    apply_overrides(cfg, overrides)
    if seed is not None:
        cfg.seed = int(seed)
    if device is not None:
        cfg.device = device
    return cfg.validate()


# Fields added after runs were already saved, with the value that reproduces what those runs did.
# A saved config without the field predates it, so it is rebuilt with the old behaviour (its
# checkpoints load and evaluate as before; a resumed run continues as it started).
LEGACY_DEFAULTS: Dict[str, Any] = {
    "world_model.twohot_decode": "symexp_mean",  # issue 12: two-hot decode/encode pair
    "dreamer_sac.mask_terminal_starts": False,  # issue 12: rollouts from terminal observations
    "sac_baseline.target_encoder": False,  # issue 12: no target encoder (its checkpoints lack one)
    "world_model.norm_precision": "autocast",  # issue 15: LayerNorms in torch's bf16 kernel (runs saved before the float32-inside norms)
}


def config_from_dict(data: Mapping[str, Any]) -> Config:
    """Rebuild a saved config (e.g. ``config.json`` of a run), validating every key. Fields the
    saved config lacks take their :data:`LEGACY_DEFAULTS` value where one exists."""
    cfg = Config()
    for dotted, value in LEGACY_DEFAULTS.items():
        block, name = dotted.split(".")
        if isinstance(data.get(block), Mapping) and name not in data[block]:
            apply_overrides(cfg, {dotted: value})
    apply_overrides(cfg, data)
    return cfg.validate()


def print_config(cfg: Config) -> None:
    print(json.dumps(cfg.to_dict(), indent=2))
    print("\n# every field (key = value  help):")
    for line in describe_fields(Config):
        print("  " + line)

