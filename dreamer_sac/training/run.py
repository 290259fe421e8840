"""Starting and restoring runs: the run directory's config, torch setup, and :func:`load_agent`
(a trained agent from a run or checkpoint directory). The ``train`` command is
:mod:`dreamer_sac.commands.train`.

Run directory layout::

    RUN/config.json          resolved config (written before training starts)
    RUN/metrics.jsonl        train/ and eval/ metrics, one JSON object per line
    RUN/tb/                  TensorBoard events (same names)
    RUN/checkpoints/ckpt_*/  safetensors weights + optimiser state + counters/RNG (latest -> newest)
    RUN/replay/              the real replay, chunked (for --resume)
    RUN/run_info.json        resolved precision and device of the latest start (written before training)
    RUN/train_summary.json   counters and the final evaluation
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import torch

from dreamer_sac.agents import make_agent
from dreamer_sac.agents.base import resolve_device
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import Config, config_from_dict
from dreamer_sac.training.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, resolve_checkpoint
from dreamer_sac.training.loop import CHECKPOINT_DIR, seed_everything

CONFIG_FILE = "config.json"
RUN_INFO_FILE = "run_info.json"  # how this (latest) start of the run executes: resolved precision, device


def default_run_dir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.algo}-{cfg.preset}-seed{cfg.seed}"


def read_run_config(run_dir: Path) -> Config:
    path = Path(run_dir) / CONFIG_FILE
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} not found: {run_dir} is not a dreamer-sac run directory") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path} is not valid JSON ({exc})") from None
    return config_from_dict(data)


def setup_torch(cfg: Config) -> torch.device:
    torch.set_num_threads(cfg.train.resolved_threads)
    if cfg.train.deterministic:
        torch.use_deterministic_algorithms(True)
    seed_everything(cfg.seed)
    return resolve_device(cfg.device)


def load_agent(path, device: Optional[str] = None):
    """(config, agent with weights, step, run_dir) from a run directory or a checkpoint directory.
    Never executes code from the files (safetensors + JSON only)."""
    path = Path(path)
    if not path.exists():
        raise ConfigError(f"{path} does not exist")
    if (path / CONFIG_FILE).exists():
        run_dir = path
        ckpt = latest_checkpoint(path / CHECKPOINT_DIR)
        if ckpt is None:
            raise ConfigError(f"{path} has no checkpoint under {path / CHECKPOINT_DIR}")
    else:
        try:
            ckpt = resolve_checkpoint(path)
        except CheckpointError as exc:
            raise ConfigError(str(exc)) from None
        run_dir = ckpt.parent.parent if ckpt.parent.name == CHECKPOINT_DIR else ckpt.parent
    probe = load_checkpoint(ckpt, None, None, strict=False)
    cfg = config_from_dict(probe["state"]["config"])
    if device:
        cfg.device = device
    agent = make_agent(cfg, resolve_device(cfg.device))
    loaded = load_checkpoint(ckpt, {"agent": agent}, None, strict=False)
    agent.load_extra_state(loaded["extra_tensors"])
    agent.eval()
    return cfg, agent, int(loaded["step"]), run_dir
