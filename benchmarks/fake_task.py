"""Learning checks on the simulator-free task (``env.kind=fake``): seeds x precisions, and how the
evaluated policy's latent/action choice changes the return.

    python benchmarks/fake_task.py --seeds 0 1 2 --precision fp32 bf16 --out benchmarks/results/fake_task.json

Each (seed, precision) trains the learning regression test's config (tests/test_learning.py: the
`debug` preset, SAC on imagined rows only, 1000 updates) in its own process, then evaluates the
final agent on the 50 test scenarios four ways: posterior mode or sample x policy mean or sample
(the package's evaluation = mode + mean). Learning parity of bf16 (issue 15) and the eval-mode
question of issue 12 on a task that runs in minutes; says nothing about driving.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

MODES = {"mode+mean": (False, True), "sample+mean": (True, True), "mode+sample": (False, False),
         "sample+sample": (True, False)}


def evaluate_modes(run_dir: Path, episodes: int = 50) -> dict:
    import torch

    import dreamer_sac
    from dreamer_sac.envs.fake import FakeDrivingEnv

    run = dreamer_sac.load(run_dir, device="cpu")
    agent = run.agent
    env = FakeDrivingEnv(run.config.env, "test")
    out = {}
    for name, (sample_latent, mean_action) in MODES.items():
        torch.manual_seed(0)
        rets, succ = [], []
        for i in range(episodes):
            obs, _ = env.reset(options={"scenario": i})
            state, prev, first, total = None, np.zeros((1, 2), np.float32), True, 0.0
            while True:
                with torch.inference_mode():
                    image = torch.as_tensor(obs["image"][None])
                    vector = torch.as_tensor(obs["vector"][None])
                    state = agent.world_model.obs_step(state, torch.as_tensor(prev), image, vector,
                                                       torch.tensor([float(first)]), sample=sample_latent)
                    action = agent.sac.act(agent.world_model.feature(state), deterministic=mean_action).numpy()
                obs, r, term, trunc, info = env.step(action[0])
                total += r
                prev, first = action.astype(np.float32), False
                if term or trunc:
                    break
            rets.append(total)
            succ.append(float(info["arrive_dest"]))
        out[name] = {"return_mean": float(np.mean(rets)), "success_rate": float(np.mean(succ))}
    return out


def one(seed: int, precision: str) -> dict:
    import dreamer_sac
    from test_learning import SETS

    sets = [s for s in SETS if not s.startswith("train.precision")] + [f"train.precision={precision}",
                                                                        "train.final_eval_episodes=50"]
    cfg = dreamer_sac.make_config("dreamer-sac", "debug", sets, seed=seed, device="cpu")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = dreamer_sac.train(cfg, Path(tmp) / "run")
        seconds = time.perf_counter() - t0
        modes = evaluate_modes(Path(tmp) / "run")
    return {"seed": seed, "precision": precision, "train_and_eval_seconds": seconds,
            "updates": summary["counters"]["updates"], "final_eval": {k: summary["final_eval"][k] for k in
                                                                      ("return_mean", "success_rate", "out_of_road_rate")},
            "eval_modes": modes}


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--precision", nargs="+", default=["fp32", "bf16"], choices=["fp32", "bf16"])
    p.add_argument("--out", default=str(ROOT / "benchmarks/results/fake_task.json"))
    p.add_argument("--one", nargs=2, metavar=("SEED", "PRECISION"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.one:
        print("RESULT " + json.dumps(one(int(args.one[0]), args.one[1])))
        return
    results = []
    for seed in args.seeds:
        for precision in args.precision:  # a fresh process per run (one torch/thread setup each)
            res = subprocess.run([sys.executable, __file__, "--one", str(seed), precision], capture_output=True,
                                 text=True, cwd=ROOT)
            line = [l for l in res.stdout.splitlines() if l.startswith("RESULT ")]
            if res.returncode != 0 or not line:
                raise SystemExit(f"seed {seed} {precision} failed:\n{res.stderr[-3000:]}")
            results.append(json.loads(line[0][7:]))
            print(json.dumps(results[-1]))
    from dreamer_sac.experiments.stats import bootstrap_ci

    summary = {}
    for precision in args.precision:
        vals = [r["final_eval"]["return_mean"] for r in results if r["precision"] == precision]
        mean, low, high = bootstrap_ci(vals)
        summary[precision] = {"return_mean": mean, "ci95": [low, high], "per_seed": vals}
        for mode in MODES:
            v = [r["eval_modes"][mode]["return_mean"] for r in results if r["precision"] == precision]
            summary[precision][f"eval_{mode}"] = float(np.mean(v))
    doc = {"what": __doc__.strip().splitlines()[0], "command": " ".join(["python", "benchmarks/fake_task.py", *sys.argv[1:]]),
           "runs": results, "summary": summary}
    Path(args.out).write_text(json.dumps(doc, indent=1) + "\n")
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
