"""``dreamer-sac eval``: the deterministic policy of a run or checkpoint on a chosen task
(``--stochastic``: its sampled, exploring policy, for analysis)."""

from __future__ import annotations

from pathlib import Path

import torch

from dreamer_sac.config import ConfigError
from dreamer_sac.training.evaluation import evaluate, make_eval_task, markdown_table
from dreamer_sac.training.run import load_agent
from dreamer_sac.utils.atomic import atomic_write_json, atomic_write_text, json_safe
from dreamer_sac.utils.rundir import RunDir


def main(args) -> int:
    """``dreamer-sac eval RUN_OR_CHECKPOINT --scenarios {train,test,val,long} [--best] [--seeds A-B] [--map CC]
    [--traffic-density D] [--set env.KEY=VALUE ...] [--episodes N] [--video] [--name NAME] [--stochastic]``."""
    threads = getattr(args, "threads", None)
    if threads is not None and threads < 1:
        raise ConfigError(f"--threads {threads}: must be at least 1")
    path = Path(args.path)
    best, selected = bool(getattr(args, "best", False)), bool(getattr(args, "selected", False))
    if best and selected:
        raise ConfigError("--best and --selected: give one (--selected falls back to the newest checkpoint)")
    if best or selected:
        flag = "--best" if best else "--selected"
        if not RunDir(path).config.exists():
            raise ConfigError(f"{flag} {path}: give the run directory (it holds {RunDir.CONFIG} and {RunDir.BEST}/)")
        if RunDir(path).best.is_dir():  # the policy the run reports: its validation-selected one
            path = RunDir(path).best
        elif best:
            raise ConfigError(f"--best: {args.path} has no {RunDir.BEST}/ checkpoint; it is written by training "
                              f"with train.val_every > 0 (model selection on the val scenarios)")
    from_best = path.name == RunDir.BEST or path.parent.name == RunDir.BEST
    checkpoint_kind = "best" if from_best else "latest"
    cfg, agent, step, run_dir = load_agent(path, device=args.device)
    task = make_eval_task(cfg.env, args.scenarios, seeds=args.seeds, map=args.map,
                          traffic_density=args.traffic_density, sets=args.set, name=args.name)
    # the simulator runs in its own worker and steps between two actions, so acting may use the
    # run's threads; evaluations side by side (benchmarks/learning.py runs two) pass --threads 1
    torch.set_num_threads(threads or cfg.train.resolved_threads)
    out = RunDir(args.out if args.out else run_dir)
    stochastic = bool(getattr(args, "stochastic", False))
    # --selected names its files as the plain evaluation does: they hold what the run reports
    label = task.label + ("_stochastic" if stochastic else "") + ("_best" if from_best and not selected else "")
    video = out.eval_video(label) if args.video else None
    workers = getattr(args, "workers", None) or cfg.train.eval_workers
    same = _same_policy_evaluated(out, task, label, step, args.episodes) if (from_best and not stochastic
                                                                             and not args.video) else None
    res = same or evaluate(agent, task, args.episodes, video_path=video, timeout=cfg.train.env_timeout,
                           worker_name=f"eval-{label}", explore=stochastic, workers=workers)
    summary = res["summary"]
    result = {"path": str(path), "checkpoint_kind": checkpoint_kind, "algo": cfg.algo, "preset": cfg.preset,
              "seed": cfg.seed, "step": step,
              "scenarios": task.label, "policy": "stochastic" if stochastic else "deterministic", "task": res["task"],
              "seconds": res["seconds"], "workers": res["workers"], "summary": summary,
              **({"same_as": res["same_as"]} if "same_as" in res else {}), "episodes": res["episodes"]}
    atomic_write_json(out.eval_json(label), json_safe(result))
    policy = ", sampled policy" if stochastic else ""
    md = markdown_table(summary, f"{cfg.algo} ({cfg.preset}, seed {cfg.seed}, step {step}{policy}) on `{task.label}`")
    md += "\n" + task.markdown()
    atomic_write_text(out.eval_markdown(label), md)
    print(md)
    print(f"wrote {out.eval_json(label)}")
    return 0


def _same_policy_evaluated(out: RunDir, task, label: str, step: int, episodes) -> "dict | None":
    """``--best`` when the best policy is the final one (the last validation won): the newest
    checkpoint's evaluation of the same task, if there is one, is this evaluation (the weights are
    the same), so it is reused instead of driven again; the JSON names the file (``same_as``)."""
    plain = out.eval_json(label[:-len("_best")]) if label.endswith("_best") else None
    if plain is None or not plain.exists():
        return None
    import json

    try:
        done = json.loads(plain.read_text())
    except (OSError, ValueError):
        return None
    wanted = task.scenarios.num_scenarios if episodes is None else int(episodes)
    if (done.get("step") != step or done.get("checkpoint_kind") != "latest" or done.get("policy") != "deterministic"
            or done.get("task") != json.loads(json.dumps(json_safe(task.describe())))
            or len(done.get("episodes", [])) != wanted):
        return None
    return {"task": done["task"], "summary": done["summary"], "episodes": done["episodes"], "seconds": 0.0,
            "workers": done.get("workers", 1), "same_as": plain.name}
