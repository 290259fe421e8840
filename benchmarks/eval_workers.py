"""Wall time of one evaluation (the trainer's validation: 20 `val` episodes) with 1 and with K
simulator workers, alternating in rounds; the per-episode results must be identical.

    python benchmarks/eval_workers.py --rounds 3 --out benchmarks/results/eval_workers.json
    python benchmarks/eval_workers.py --run RUN_DIR        # a trained policy (longer episodes)

Without ``--run`` an untrained agent of the preset drives (short episodes, so resets weigh more
than for a trained policy); the seconds per env step are reported for both.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", default=None, help="run or checkpoint directory (default: an untrained agent)")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--scenarios", default="val")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)

    import torch

    import dreamer_sac
    from dreamer_sac.training.evaluation import evaluate, make_eval_task
    from dreamer_sac.utils.machine import machine_description

    torch.set_num_threads(args.threads)
    if args.run:
        run = dreamer_sac.load(args.run, device="cpu")
        cfg, agent = run.config, run.agent
    else:
        cfg = dreamer_sac.make_config("dreamer-sac", args.preset, args.set, device="cpu")
        torch.manual_seed(0)
        agent = dreamer_sac.build_agent(cfg)
    task = make_eval_task(cfg.env, args.scenarios)
    seconds = {1: [], args.workers: []}
    reference = None
    for _ in range(args.rounds):
        for k in (1, args.workers):
            t0 = time.perf_counter()
            res = evaluate(agent, task, args.episodes, workers=k)
            seconds[k].append(time.perf_counter() - t0)
            if reference is None:
                reference = res["episodes"]
            elif res["episodes"] != reference:
                raise SystemExit(f"{k} workers drove other episodes than 1 worker")
            print(f"workers={k}: {seconds[k][-1]:.1f} s", flush=True)
    steps = sum(e["length"] for e in reference)
    med = {k: statistics.median(v) for k, v in seconds.items()}
    out = {"machine": machine_description(), "torch_threads": args.threads, "policy": args.run or "untrained",
           "preset": cfg.preset, "scenarios": args.scenarios, "episodes": args.episodes, "env_steps": steps,
           "seconds": {str(k): v for k, v in seconds.items()}, "median_s": {str(k): m for k, m in med.items()},
           "ms_per_env_step": {str(k): 1000 * m / steps for k, m in med.items()},
           "speedup": med[1] / med[args.workers], "identical_episodes": True,
           "command": "python benchmarks/eval_workers.py " + " ".join(argv if argv is not None else sys.argv[1:])}
    print(json.dumps({k: out[k] for k in ("env_steps", "median_s", "ms_per_env_step", "speedup")}, indent=1))
    if args.out:
        Path(args.out).write_text(json.dumps(out, indent=1))
    return out


if __name__ == "__main__":
    main()
