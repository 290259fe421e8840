"""Acting cost and memory benchmark (issue 8, targets 2 and 3).

Acting: the agent's own time per env step -- ``agent.act`` on one observation (encoder +
posterior step + actor) plus ``replay.add`` -- against ``env.step`` of MetaDrive with the
top-down image, measured in the same loop (act, add, step, act, add, step ...), so both see the
same machine state. One MetaDrive engine per process, so each (image size) runs in its own
child process.

Memory: replay bytes of the paper's 40k steps at 84x84x5 (``SequenceReplay.estimate_bytes``),
and the peak resident memory of a short ``cpu``-preset training run (trainer + simulator worker,
sampled with psutil over the process tree).

    python benchmarks/acting.py --out benchmarks/results/acting.json
    python benchmarks/acting.py --memory --out benchmarks/results/memory.json
    # float32 vs bf16 mixed precision acting (issue 15), one process per image size
    python benchmarks/acting.py --precision both --out benchmarks/results/acting_precision.json

``--precision fp32 | bf16 | both`` (default fp32, the issue-8 measurement): the agents' compute
precision (``train.precision``). ``both``: every case acts twice per env step on the same
observation, once with a float32 agent and once with a bf16 agent holding the same weights
(``load_state_dict`` of the float32 one), in alternating order (fp32 first on even steps, bf16
first on odd ones), in the same process, with the float32 agent's action driving the env. Each
agent's act + replay.add time is reported, as a fraction (percent) of the env step of the same
loop, and the speedup fp32 / bf16 of the medians per case.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# (label, preset, extra overrides): which agents act in the process of each image size
# every case of one size renders the same env, so each sets its image size when its preset's differs
CASES = {
    84: [("paper", "paper", [])],
    64: [("cpu@64", "cpu", ["env.image_size=64"]), ("paper@64", "paper", ["env.image_size=64"])],
    48: [("cpu", "cpu", [])],
}


def summary(xs):
    xs = sorted(float(x) for x in xs)
    return {"median": statistics.median(xs), "mean": statistics.fmean(xs), "min": xs[0], "max": xs[-1], "n": len(xs)}


def child(size: int, steps: int, threads: int, warmup: int, precision: str = "fp32"):
    """Runs in its own process: one MetaDrive env at ``size``; agents of CASES[size] act in turn
    (with ``precision`` both: a float32 and a bf16 agent per case, same weights, alternating order)."""
    import warnings

    import numpy as np
    import torch

    from dreamer_sac.agents import make_agent
    from dreamer_sac.envs.driving import MetaDriveCCEnv
    from dreamer_sac.presets import resolve
    from dreamer_sac.replay import ReplayRow, SequenceReplay

    torch.set_num_threads(threads)
    precisions = ("fp32", "bf16") if precision == "both" else (precision,)
    agents = []
    env_cfg = None
    for label, preset, sets in CASES[size]:
        reference = None
        for p in precisions:
            cfg = resolve("dreamer-sac", preset, list(sets) + [f"train.precision={p}"], device="cpu")
            env_cfg = env_cfg or cfg.env
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RuntimeWarning)  # bf16 on a CPU without AMX: runs, with a warning
                agent = make_agent(cfg, torch.device("cpu")).eval()
            if agent.precision != p:
                raise SystemExit(f"{label}: asked for {p}, the agent resolved {agent.precision}")
            if reference is None:
                reference = agent
            else:
                agent.load_state_dict(reference.state_dict())  # the same weights in both precisions
            replay = SequenceReplay(steps + warmup + 10, cfg.env.image_shape, cfg.env.vector_dim, cfg.env.action_dim)
            name = label if precision != "both" else f"{label}/{p}"
            agents.append({"label": name, "case": label, "precision": p, "agent": agent, "replay": replay,
                           "state": None, "act": [], "add": []})
    env = MetaDriveCCEnv(env_cfg)
    obs, _ = env.reset(seed=0)
    prev = np.zeros(2, np.float32)
    first = True
    env_times = []
    for i in range(warmup + steps):
        actions = {}
        # every agent acts on the same observation; the first one's action drives the env. With both
        # precisions, each case's pair flips its order every step (fp32 first on even steps).
        order = agents if precision != "both" or i % 2 == 0 else [
            a for k in range(0, len(agents), 2) for a in (agents[k + 1], agents[k])]
        for a in order:
            t0 = time.perf_counter()
            action, a["state"] = a["agent"].act({k: v[None] for k, v in obs.items()}, prev[None], np.array([first]),
                                                a["state"], explore=True)
            t1 = time.perf_counter()
            a["replay"].add(ReplayRow(obs["image"], obs["vector"], action[0], dict.fromkeys(a["replay"].reward_parts, 0.0),
                                      is_first=first))
            t2 = time.perf_counter()
            if i >= warmup:
                a["act"].append(t1 - t0)
                a["add"].append(t2 - t1)
            actions[a["label"]] = action[0]
        drive = actions[agents[0]["label"]]
        t0 = time.perf_counter()
        obs, _, terminated, truncated, _ = env.step(drive)
        if i >= warmup:
            env_times.append(time.perf_counter() - t0)
        prev, first = drive.astype(np.float32), False
        if terminated or truncated:
            obs, _ = env.reset()
            prev, first = np.zeros(2, np.float32), True
            for a in agents:
                a["state"] = None
    env.close()
    env_s = summary(env_times)
    out = {"image_size": size, "threads": threads, "precision": precision, "env_step": env_s,
           "env_steps_per_s": 1.0 / env_s["mean"], "agents": {}}
    for a in agents:
        per_step = [x + y for x, y in zip(a["act"], a["add"])]
        agent_s = summary(per_step)
        out["agents"][a["label"]] = {
            "case": a["case"], "precision": a["agent"].precision,
            "act": summary(a["act"]), "replay_add": summary(a["add"]), "act_plus_add": agent_s,
            "percent_of_env_step_median": 100.0 * agent_s["median"] / env_s["median"],
            "percent_of_env_step_mean": 100.0 * agent_s["mean"] / env_s["mean"],
        }
    if precision == "both":  # per case: fp32 vs bf16 of the same loop
        out["precision_cases"] = {}
        for label, _, _ in CASES[size]:
            f32, b16 = out["agents"][f"{label}/fp32"], out["agents"][f"{label}/bf16"]
            out["precision_cases"][label] = {
                "act_median_s": {"fp32": f32["act"]["median"], "bf16": b16["act"]["median"]},
                "act_plus_add_median_s": {"fp32": f32["act_plus_add"]["median"], "bf16": b16["act_plus_add"]["median"]},
                "percent_of_env_step_median": {"fp32": f32["percent_of_env_step_median"],
                                               "bf16": b16["percent_of_env_step_median"]},
                "speedup_act_plus_add": f32["act_plus_add"]["median"] / b16["act_plus_add"]["median"],
            }
    print(json.dumps(out))


def acting(args):
    results = []
    for size in args.sizes:
        cmd = [sys.executable, str(Path(__file__).resolve()), "--child", str(size), "--steps", str(args.steps),
               "--threads", str(args.threads), "--warmup", str(args.warmup), "--precision", args.precision]
        p = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        lines = [line for line in p.stdout.splitlines() if line.startswith("{")]
        if p.returncode != 0 or not lines:
            raise SystemExit(f"acting child {size} failed ({p.returncode}):\n{p.stderr[-3000:]}")
        r = json.loads(lines[-1])
        results.append(r)
        print(f"[acting] {size}x{size}: env.step median {r['env_step']['median'] * 1e3:.1f} ms "
              f"({r['env_steps_per_s']:.1f} steps/s)")
        for label, a in r["agents"].items():
            print(f"[acting]   {label:14s} act {a['act']['median'] * 1e3:.2f} ms + replay.add {a['replay_add']['median'] * 1e3:.3f} ms"
                  f" = {a['percent_of_env_step_median']:.1f} % of env.step (median)")
        for label, c in r.get("precision_cases", {}).items():
            pct = c["percent_of_env_step_median"]
            print(f"[acting]   {label}: fp32 {pct['fp32']:.1f} % -> bf16 {pct['bf16']:.1f} % of env.step, "
                  f"speedup fp32/bf16 {c['speedup_act_plus_add']:.2f}x")
    return {"what": "agent time per env step (act + replay.add) vs MetaDrive env.step with the top-down image"
                    + ("; float32 and bf16 agents (same weights) acting alternately on the same observations"
                       if args.precision == "both" else ""),
            "precision": args.precision, "steps": args.steps, "threads": args.threads, "results": results}


def memory(args):
    import psutil

    from dreamer_sac.presets import resolve
    from dreamer_sac.replay import SequenceReplay

    paper = resolve("dreamer-sac", "paper")
    env = paper.env
    per_row = SequenceReplay.bytes_per_row(env.image_shape, env.vector_dim, env.action_dim)
    out = {"replay": {
        "image_shape": list(env.image_shape), "bytes_per_row": per_row,
        "rows_40k": SequenceReplay.estimate_bytes(40_000, env.image_shape, env.vector_dim, env.action_dim),
        "default_capacity_rows": paper.train.replay_rows,
        "default_capacity_bytes": SequenceReplay.estimate_bytes(paper.train.replay_rows, env.image_shape, env.vector_dim,
                                                                env.action_dim),
    }}
    cpu = resolve("dreamer-sac", "cpu")
    out["replay"]["cpu_preset"] = {"image_shape": list(cpu.env.image_shape), "rows": cpu.train.replay_rows,
                                   "bytes": SequenceReplay.estimate_bytes(cpu.train.replay_rows, cpu.env.image_shape,
                                                                          cpu.env.vector_dim, cpu.env.action_dim)}
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "dreamer_sac.cli", "train", "--algo", "dreamer-sac", "--preset", "cpu", "--out",
               str(Path(tmp) / "run"), "--no-progress", "--overwrite", "--set", f"train.total_steps={args.rss_steps}",
               "--set", "train.eval_every=0", "--set", "train.final_eval_episodes=0", "--set", "train.tensorboard=false",
               "--set", f"train.checkpoint_every={args.rss_steps}"]
        t0 = time.time()
        p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        proc = psutil.Process(p.pid)
        peak_tree = peak_main = 0
        while p.poll() is None:
            try:
                main_rss = proc.memory_info().rss
                tree = main_rss + sum(c.memory_info().rss for c in proc.children(recursive=True))
            except psutil.Error:
                time.sleep(0.2)
                continue
            peak_main, peak_tree = max(peak_main, main_rss), max(peak_tree, tree)
            time.sleep(0.2)
        err = p.stderr.read()
        if p.returncode != 0:
            raise SystemExit(f"training run failed ({p.returncode}):\n{err[-3000:]}")
    out["rss_cpu_run"] = {"command": " ".join(cmd[1:]), "env_steps": args.rss_steps, "wall_s": time.time() - t0,
                          "peak_rss_trainer_bytes": peak_main, "peak_rss_tree_bytes": peak_tree,
                          "note": "trainer = main process (agent + replay); tree adds the simulator worker. The replay is "
                                  "allocated with np.zeros, so only the rows written are resident."}
    # the replay is the only part that grows with the run: project the peak to the preset's full run
    cpu_per_row = SequenceReplay.bytes_per_row(cpu.env.image_shape, cpu.env.vector_dim, cpu.env.action_dim)
    written = args.rss_steps + args.rss_steps // max(1, cpu.env.horizon)  # env steps + at most one final row per episode
    out["rss_cpu_run"]["projected_full_run_tree_bytes"] = peak_tree + cpu_per_row * max(0, cpu.train.replay_rows - written)
    out["rss_cpu_run"]["full_run_rows"] = cpu.train.replay_rows
    mib = 2 ** 20
    print(f"[memory] replay 40k rows at {env.image_shape}: {out['replay']['rows_40k'] / mib:.0f} MiB "
          f"({per_row} B/row); default capacity {paper.train.replay_rows} rows = "
          f"{out['replay']['default_capacity_bytes'] / mib:.0f} MiB")
    print(f"[memory] cpu run of {args.rss_steps} steps: peak RSS trainer {peak_main / mib:.0f} MiB, "
          f"with simulator worker {peak_tree / mib:.0f} MiB; projected to the preset's full run "
          f"({cpu.train.replay_rows} replay rows): {out['rss_cpu_run']['projected_full_run_tree_bytes'] / mib:.0f} MiB")
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[84, 64, 48], choices=sorted(CASES))
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (training acts with 1: the simulator has its own worker)")
    ap.add_argument("--precision", default="fp32", choices=("fp32", "bf16", "both"),
                    help="the agents' train.precision; both = a float32 and a bf16 agent per case, alternating (issue 15)")
    ap.add_argument("--memory", action="store_true", help="replay size and peak RSS of a short cpu run instead")
    ap.add_argument("--rss-steps", type=int, default=1500, help="env steps of the cpu run (prefill is 1000)")
    ap.add_argument("--out", type=Path)
    ap.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(args.child, args.steps, args.threads, args.warmup, args.precision)
        return
    result = memory(args) if args.memory else acting(args)
    result["date_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    result["load_average_1min_at_end"] = os.getloadavg()[0]
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"[acting] wrote {args.out}")


if __name__ == "__main__":
    main()
