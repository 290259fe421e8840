"""``dreamer-sac train``: resolve the config, prepare the run directory, build the agent, train.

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
import shutil
import sys
from pathlib import Path
from typing import Optional, Tuple

import torch

from dreamer_sac.agents import make_agent
from dreamer_sac.agents.base import resolve_device
from dreamer_sac.utils.precision import resolve_precision
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import Config, config_from_dict, machine_description, resolve
from dreamer_sac.training.checkpoint import CheckpointError, latest_checkpoint, load_checkpoint, resolve_checkpoint
from dreamer_sac.training.loop import CHECKPOINT_DIR, Trainer, TrainingStopped, seed_everything
from dreamer_sac.utils.atomic import atomic_write_json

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


def prepare(args) -> Tuple[Config, Path, bool]:
    """Config and run directory for a train invocation; every problem is a ConfigError up front."""
    if args.resume:
        if args.set or args.seed is not None or args.out:
            raise ConfigError("--resume continues a run with its saved config: drop --set/--seed/--out")
        run_dir = Path(args.resume)
        cfg = read_run_config(run_dir)
        if args.device:
            cfg.device = args.device
        if latest_checkpoint(run_dir / CHECKPOINT_DIR) is None:
            raise ConfigError(f"--resume {run_dir}: it has no checkpoint yet; start it again without --resume")
        return cfg, run_dir, True
    cfg = resolve(args.algo, args.preset, args.set, seed=args.seed, device=args.device)
    # an impossible precision for this device (bf16 on a CUDA card without it) fails before anything is written
    resolve_precision(cfg.train.precision, resolve_device(cfg.device))
    run_dir = Path(args.out) if args.out else default_run_dir(cfg)
    if (run_dir / CONFIG_FILE).exists() or (run_dir / CHECKPOINT_DIR).exists():
        if not args.overwrite:
            raise ConfigError(f"--out {run_dir} already holds a run: use --resume {run_dir} to continue it "
                              f"or --overwrite to start afresh")
        shutil.rmtree(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(run_dir / CONFIG_FILE, cfg.to_dict())
    return cfg, run_dir, False


def main(args) -> int:
    cfg, run_dir, resume = prepare(args)
    device = setup_torch(cfg)
    print(f"[dreamer-sac] {'resuming' if resume else 'training'} {cfg.algo} (preset {cfg.preset}, seed {cfg.seed}) "
          f"on {device}; run directory {run_dir}", flush=True)
    print(f"[dreamer-sac] machine: {machine_description()}", flush=True)
    print(f"[dreamer-sac] resolved config saved to {run_dir / CONFIG_FILE}:", flush=True)
    print(json.dumps(cfg.to_dict(), indent=None)[:4000], flush=True)
    agent = make_agent(cfg, device)
    print(f"[dreamer-sac] precision: {agent.precision} (train.precision={cfg.train.precision} on {device}; "
          f"saved in {run_dir / RUN_INFO_FILE} and train_summary.json)", flush=True)
    atomic_write_json(run_dir / RUN_INFO_FILE, {"precision": agent.precision, "precision_requested": cfg.train.precision,
                                                "device": str(device), "torch": torch.__version__,
                                                "machine": machine_description(), "resumed": resume})
    counts = agent.parameter_counts()
    print(f"[dreamer-sac] trainable parameters: {sum(counts.values()):,} ({counts})", flush=True)
    trainer = Trainer(cfg, agent, run_dir, progress=not getattr(args, "no_progress", False),
                      minutes=getattr(args, "minutes", None), resume=resume)
    try:
        result = trainer.run()
    except TrainingStopped as exc:
        print(f"dreamer-sac: training stopped: {exc}", file=sys.stderr)
        return 3
    finally:
        trainer.close()
    final = result["final_eval"]
    if not final:
        print(f"[dreamer-sac] done after {result['counters']['step']} env steps ({result['stop_reason']})", flush=True)
        return 0
    print(f"[dreamer-sac] done after {result['counters']['step']} env steps ({result['stop_reason']}); "
          f"test return {final['return_mean']:.1f} ± {final['return_std']:.1f}, success {100 * final['success_rate']:.0f}% "
          f"over {final['episodes']:.0f} episodes", flush=True)
    return 0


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
