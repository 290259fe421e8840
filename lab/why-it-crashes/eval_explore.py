"""Issue 12, cause 6 probe: the same checkpoint evaluated with its deterministic policy
(``tanh(mean)``, what every evaluation reports) and with its exploring policy (sampled actions,
what collected the training data), on the same test scenarios.

    python lab/why-it-crashes/eval_explore.py CKPT [CKPT ...] --episodes 50 --out lab/why-it-crashes/eval_explore.json

The sampled policy is seeded (``torch.manual_seed(0)`` before each checkpoint) so a rerun repeats it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))  # screen.py

import torch  # noqa: E402

from dreamer_sac.training.evaluation import evaluate, make_eval_task  # noqa: E402
from dreamer_sac.training.run import load_agent  # noqa: E402
from screen import KEYS  # noqa: E402  (the screens' metrics; benchmarks/screen.py)



def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoints", nargs="+")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    out = {"what": "deterministic vs exploring (sampled) policy of the same checkpoint, same test scenarios",
           "command": "python lab/why-it-crashes/eval_explore.py " + " ".join(sys.argv[1:]), "results": {}}
    for ckpt in args.checkpoints:
        cfg, agent, step, _ = load_agent(ckpt)
        torch.set_num_threads(1)
        task = make_eval_task(cfg.env, "test")
        row = {"step": step}
        for mode, explore in (("deterministic", False), ("exploring", True)):
            torch.manual_seed(0)
            res = evaluate(agent, task, args.episodes, timeout=cfg.train.env_timeout, worker_name=f"eval-{mode}",
                           explore=explore)
            row[mode] = {k: res["summary"].get(k) for k in KEYS}
            print(ckpt, mode, {k: round(v, 3) for k, v in row[mode].items()}, flush=True)
        out["results"][ckpt] = row
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
