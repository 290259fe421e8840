"""``dreamer-sac train``: resolve the config (or read the run's own with ``--resume``), then
:func:`~dreamer_sac.training.run.start_run`, which :func:`dreamer_sac.train` uses too."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Tuple

from dreamer_sac.config import ConfigError
from dreamer_sac.presets import Config, resolve
from dreamer_sac.training.checkpoint import latest_checkpoint
from dreamer_sac.training.loop import TrainingStopped
from dreamer_sac.training.run import default_run_dir, read_run_config, start_run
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
    return cfg, Path(args.out) if args.out else default_run_dir(cfg), False


def main(args) -> int:
    cfg, run_dir, resume = prepare(args)
    try:
        result = start_run(cfg, run_dir, resume=resume, overwrite=args.overwrite,
                           held=f"--out {run_dir} already holds a run: use --resume {run_dir} to continue it or "
                                f"--overwrite to start afresh",
                           minutes=getattr(args, "minutes", None), progress=not getattr(args, "no_progress", False),
                           log=lambda line: print(line, flush=True))
    except TrainingStopped as exc:
        print(f"dreamer-sac: training stopped: {exc}", file=sys.stderr)
        return 3
    final = result["final_eval"]
    if not final:
        print(f"[dreamer-sac] done after {result['counters']['step']} env steps ({result['stop_reason']})", flush=True)
        return 0
    print(f"[dreamer-sac] done after {result['counters']['step']} env steps ({result['stop_reason']}); "
          f"test return {final['return_mean']:.1f} ± {final['return_std']:.1f}, success {100 * final['success_rate']:.0f}% "
          f"over {final['episodes']:.0f} episodes", flush=True)
    return 0
