"""``dreamer-sac train``: resolve the config, prepare the run directory, build the agent, train."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Tuple

import torch

from dreamer_sac.agents import make_agent
from dreamer_sac.agents.base import resolve_device
from dreamer_sac.config import ConfigError
from dreamer_sac.presets import Config, resolve
from dreamer_sac.training.checkpoint import latest_checkpoint
from dreamer_sac.training.loop import TrainingStopped, build_trainer
from dreamer_sac.training.run import default_run_dir, new_run_dir, read_run_config, setup_torch
from dreamer_sac.utils.atomic import atomic_write_json
from dreamer_sac.utils.machine import machine_description
from dreamer_sac.utils.precision import resolve_precision
from dreamer_sac.utils.rundir import RunDir


def prepare(args) -> Tuple[Config, Path, bool]:
    """Config and run directory for a train invocation; every problem is a ConfigError up front."""
    if args.resume:
        if args.set or args.seed is not None or args.out:
            raise ConfigError("--resume continues a run with its saved config: drop --set/--seed/--out")
        run_dir = Path(args.resume)
        cfg = read_run_config(run_dir)
        if args.device:
            cfg.device = args.device
        if latest_checkpoint(RunDir(run_dir).checkpoints) is None:
            raise ConfigError(f"--resume {run_dir}: it has no checkpoint yet; start it again without --resume")
        return cfg, run_dir, True
    cfg = resolve(args.algo, args.preset, args.set, seed=args.seed, device=args.device)
    # an impossible precision for this device (bf16 on a CUDA card without it) fails before anything is written
    resolve_precision(cfg.train.precision, resolve_device(cfg.device))
    run_dir = Path(args.out) if args.out else default_run_dir(cfg)
    new_run_dir(cfg, run_dir, args.overwrite, f"--out {run_dir} already holds a run: use --resume {run_dir} to "
                                              f"continue it or --overwrite to start afresh")
    return cfg, run_dir, False


def main(args) -> int:
    cfg, run_dir, resume = prepare(args)
    device = setup_torch(cfg)
    print(f"[dreamer-sac] {'resuming' if resume else 'training'} {cfg.algo} (preset {cfg.preset}, seed {cfg.seed}) "
          f"on {device}; run directory {run_dir}", flush=True)
    print(f"[dreamer-sac] machine: {machine_description()}", flush=True)
    print(f"[dreamer-sac] resolved config saved to {RunDir(run_dir).config}:", flush=True)
    print(json.dumps(cfg.to_dict(), indent=None)[:4000], flush=True)
    agent = make_agent(cfg, device)
    why = "" if agent.has_mixed_precision else f"; {cfg.algo} has no bf16 path and computes in float32"
    print(f"[dreamer-sac] precision: {agent.precision} (train.precision={cfg.train.precision} on {device}{why}; "
          f"saved in {RunDir(run_dir).run_info} and {RunDir.SUMMARY})", flush=True)
    atomic_write_json(RunDir(run_dir).run_info, {"precision": agent.precision, "precision_requested": cfg.train.precision,
                                                "device": str(device), "torch": torch.__version__,
                                                "machine": machine_description(), "resumed": resume})
    counts = agent.parameter_counts()
    print(f"[dreamer-sac] trainable parameters: {sum(counts.values()):,} ({counts})", flush=True)
    trainer = build_trainer(cfg, agent, run_dir, progress=not getattr(args, "no_progress", False),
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
