"""Starting and restoring runs: the run directory's config, torch setup, and :func:`load_agent`
(a trained agent from a run or checkpoint directory). The ``train`` command is
:mod:`dreamer_sac.commands.train`.

The run directory's files are named by :class:`~dreamer_sac.utils.rundir.RunDir`.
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
from dreamer_sac.training.loop import seed_everything
from dreamer_sac.utils.atomic import atomic_write_json
from dreamer_sac.utils.rundir import RunDir


def default_run_dir(cfg: Config) -> Path:
    return Path("runs") / f"{cfg.algo}-{cfg.preset}-seed{cfg.seed}"


def read_run_config(run_dir: Path) -> Config:
    path = RunDir(run_dir).config
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"{path} not found: {run_dir} is not a dreamer-sac run directory") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path} is not valid JSON ({exc})") from None
    return config_from_dict(data)


def new_run_dir(cfg: Config, run_dir, overwrite: bool, held: str) -> RunDir:
    """Make ``run_dir`` a fresh run directory holding ``cfg`` as its config.json. One that already
    holds a run is deleted with ``overwrite``, else a ConfigError with the message ``held``."""
    run = RunDir(run_dir)
    if run.holds_run():
        if not overwrite:
            raise ConfigError(held)
        run.clear()
    run.path.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run.config, cfg.to_dict())
    return run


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
    if RunDir(path).config.exists():
        run_dir = path
        ckpt = latest_checkpoint(RunDir(path).checkpoints)
        if ckpt is None:
            raise ConfigError(f"{path} has no checkpoint under {RunDir(path).checkpoints}")
    else:
        try:
            ckpt = resolve_checkpoint(path)
        except CheckpointError as exc:
            raise ConfigError(str(exc)) from None
        run_dir = ckpt.parent.parent if ckpt.parent.name in (RunDir.CHECKPOINTS, RunDir.BEST) else ckpt.parent
    probe = load_checkpoint(ckpt, None, None, strict=False)
    cfg = config_from_dict(probe["state"]["config"])
    if device:
        cfg.device = device
    agent = make_agent(cfg, resolve_device(cfg.device))
    loaded = load_checkpoint(ckpt, {"agent": agent}, None, strict=False)
    agent.load_extra_state(loaded["extra_tensors"])
    agent.eval()
    return cfg, agent, int(loaded["step"]), run_dir
