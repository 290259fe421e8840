"""Starting and restoring runs: :func:`start_run` (the one way a run starts, for the ``train``
command and :func:`dreamer_sac.train` alike), the run directory's config, torch setup, and
:func:`load_agent` (a trained agent from a run or checkpoint directory).

The run directory's files are named by :class:`~dreamer_sac.utils.rundir.RunDir`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Dict, Optional

import torch

from dreamer_sac.agents import make_agent
from dreamer_sac.agents.base import resolve_device
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import Config, config_from_dict
from dreamer_sac.training.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, resolve_checkpoint
from dreamer_sac.training.loop import build_trainer, seed_everything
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


def _quiet(_: str) -> None:
    pass


def start_run(cfg: Config, run_dir, *, resume: bool = False, overwrite: bool = False, held: Optional[str] = None,
              minutes: Optional[float] = None, progress: bool = True,
              log: Callable[[str], None] = _quiet) -> Dict[str, Any]:
    """Train ``cfg`` into ``run_dir`` and return the summary the trainer saves (train_summary.json).

    The one way a run starts: validate (config, MetaDrive options, the precision on this device)
    before anything is written; a fresh run directory holding config.json (or, with ``resume``,
    the run's own, continued from its newest checkpoint); torch threads, determinism and seeds;
    the agent; ``run_info.json`` (precision, device, torch, machine); the trainer; run; close.
    A directory that already holds a run is a ConfigError with the message ``held`` unless
    ``overwrite``. ``log`` receives the lines a user should see (the CLI prints them)."""
    from dreamer_sac.envs.config import check_metadrive_options
    from dreamer_sac.utils.machine import machine_description
    from dreamer_sac.utils.precision import resolve_precision

    run_dir = Path(run_dir)
    cfg.validate()
    if not resume:
        cfg.env.metadrive = check_metadrive_options(cfg.env.metadrive)
        # an impossible precision for this device (bf16 on a CUDA card without it) fails before anything is written
        resolve_precision(cfg.train.precision, resolve_device(cfg.device))
        new_run_dir(cfg, run_dir, overwrite, held or f"{run_dir} already holds a run: resume it or overwrite it")
    device = setup_torch(cfg)
    files = RunDir(run_dir)
    log(f"[dreamer-sac] {'resuming' if resume else 'training'} {cfg.algo} (preset {cfg.preset}, seed {cfg.seed}) "
        f"on {device}; run directory {run_dir}")
    log(f"[dreamer-sac] machine: {machine_description()}")
    log(f"[dreamer-sac] resolved config saved to {files.config}:")
    log(json.dumps(cfg.to_dict(), indent=None)[:4000])
    agent = make_agent(cfg, device)
    why = "" if agent.has_mixed_precision else f"; {cfg.algo} has no bf16 path and computes in float32"
    log(f"[dreamer-sac] precision: {agent.precision} (train.precision={cfg.train.precision} on {device}{why}; "
        f"saved in {files.run_info} and {RunDir.SUMMARY})")
    atomic_write_json(files.run_info, {"precision": agent.precision, "precision_requested": cfg.train.precision,
                                       "device": str(device), "torch": torch.__version__,
                                       "machine": machine_description(), "resumed": resume})
    counts = agent.parameter_counts()
    log(f"[dreamer-sac] trainable parameters: {sum(counts.values()):,} ({counts})")
    trainer = build_trainer(cfg, agent, run_dir, progress=progress, minutes=minutes, resume=resume)
    try:
        return trainer.run()
    finally:
        trainer.close()
