"""Issue 12: is the stop before the destination a critic that is not trained enough?

Loads a Dreamer-SAC checkpoint and its run's replay, freezes the world model, and runs K more SAC
updates (critic, actor, alpha, Polyak; the rows of ``build_sac_rows``: the real transitions of a
sampled B x T batch plus H-step imagined rollouts from its posterior states, exactly as training
builds them), then evaluates the deterministic policy on the test scenarios as ``dreamer-sac eval``
does. No new env step is collected: only the critic and actor see more updates on the data the run
already has.

    python lab/why-the-car-stands/critic_refit.py CKPT --run RUN_DIR --updates 2000 --episodes 50 --out OUT.json
    # the same with a faster target critic (Polyak tau 0.02 instead of the run's sac.tau)
    python lab/why-the-car-stands/critic_refit.py CKPT --run RUN_DIR --updates 2000 --tau 0.02 --out OUT.json
    # the same with longer imagined rollouts (H = 15 instead of the run's dreamer_sac.horizon)
    python lab/why-the-car-stands/critic_refit.py CKPT --run RUN_DIR --updates 2000 --horizon 15 --out OUT.json
    # the same with 10-step returns on the real rows (dreamer_sac.real_nstep; the run's: 1, Eq. 18)
    python lab/why-the-car-stands/critic_refit.py CKPT --run RUN_DIR --updates 2000 --real-nstep 10 --out OUT.json

The JSON holds the evaluation after the refit (``dreamer-sac eval``'s: summary and per-episode end
states; K = 0 reproduces the run's own evaluation of CKPT) and the logged SAC metrics every 250
updates.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))


def refit(agent, replay, updates: int, log_every: int = 250):
    import torch

    from dreamer_sac.agents.dreamer_sac import build_sac_rows
    from dreamer_sac.utils.precision import autocast

    wm = agent.world_model
    log = []
    for i in range(1, updates + 1):
        batch = replay.sample(agent.batch_size, agent.seq_len, agent.device)
        with torch.no_grad(), autocast(wm.precision, wm.device):
            post, _ = wm.observe(batch.image, batch.vector, batch.action, batch.is_first)
        rows = build_sac_rows(agent, post, batch)
        metrics = agent.sac.update(rows)
        if i % log_every == 0 or i == updates:
            log.append({"update": i, **{k: round(float(v), 4) for k, v in metrics.items()}})
            print(f"update {i}: q_mean {metrics.get('q_mean', float('nan')):.2f}", flush=True)
    return log


def configure(agent, tau=None, horizon=None, real_nstep=None):
    """The refit's changes to the run's settings: ``tau`` (Polyak rate of the target critic, read
    by every polyak_update), ``horizon`` (H of the imagined rows) and ``real_nstep`` (steps of the
    real rows' targets), both read by build_sac_rows at every update; None keeps the run's. Each is
    checked by its config block's own validate; the horizon must also be >= 1 here (a refit without
    imagined rows has no H to compare). Returns the (tau, horizon, real_nstep) in use."""
    from dreamer_sac.config import ConfigError

    if horizon is not None and not (isinstance(horizon, int) and horizon >= 1):
        raise SystemExit(f"--horizon {horizon}: must be an integer >= 1")
    for flag, value, cfg, name in (("--tau", tau, agent.sac.cfg, "tau"), ("--horizon", horizon, agent.cfg, "horizon"),
                                   ("--real-nstep", real_nstep, agent.cfg, "real_nstep")):
        if value is not None:
            setattr(cfg, name, value)
            try:
                cfg.validate()
            except ConfigError as exc:
                raise SystemExit(f"{flag} {value}: {exc}") from None
    return agent.sac.cfg.tau, agent.cfg.horizon, agent.cfg.real_nstep


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--run", type=Path, required=True, help="run directory whose replay the critic refits on")
    p.add_argument("--updates", type=int, default=2000)
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tau", type=float, default=None,
                   help="Polyak rate of the target critic during the refit (default: the run's sac.tau)")
    p.add_argument("--horizon", type=int, default=None,
                   help="imagination horizon H of the refit's rows (default: the run's dreamer_sac.horizon)")
    p.add_argument("--real-nstep", type=int, default=None,
                   help="steps n of the real rows' targets during the refit (default: the run's dreamer_sac.real_nstep, 1)")
    p.add_argument("--out", type=Path, required=True)
    args = p.parse_args(argv)
    import torch

    import dreamer_sac
    from dreamer_sac.replay import SequenceReplay
    from dreamer_sac.training.evaluation import evaluate, make_eval_task
    from dreamer_sac.utils.atomic import atomic_write_json, json_safe

    torch.manual_seed(args.seed)
    t0 = time.time()
    run = dreamer_sac.load(args.checkpoint)
    if getattr(run.agent, "algo", None) != "dreamer-sac":
        raise SystemExit(f"{args.checkpoint}: a dreamer-sac checkpoint is needed")
    # the whole replay of the run: meant for its last checkpoint (an earlier one would refit on rows
    # collected after it)
    replay = SequenceReplay.from_dir(args.run / "replay", seed=args.seed)
    tau, horizon, real_nstep = configure(run.agent, tau=args.tau, horizon=args.horizon, real_nstep=args.real_nstep)
    log = refit(run.agent, replay, args.updates)
    t_fit = time.time() - t0
    # the evaluation `dreamer-sac eval` and the learning benchmark run (a simulator worker)
    ev = evaluate(run.agent, make_eval_task(run.config.env, scenarios="test"), episodes=args.episodes)
    out = {"checkpoint": args.checkpoint, "step": run.step, "updates": args.updates, "seed": args.seed, "tau": tau,
           "horizon": horizon, "real_nstep": real_nstep,
           "refit_seconds": round(t_fit, 1), "seconds": round(time.time() - t0, 1), "sac_log": log,
           "evaluation": json_safe(ev)}
    atomic_write_json(args.out, out)
    print(json.dumps(json_safe(ev["summary"])))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
