"""Issue 12, cause 6: is a vehicle crash one decision ahead *predictable* from what the agent has?

The continue head of a trained world model gives ~0.98-0.999 at the transitions that end test
episodes in a crash (``degradation.py probe``), although the crash is visible in the observation
(``crash_data.py geometry``). This probe tells a representation limit from a head / loss limit:

    python lab/why-it-crashes/crash_probe.py CKPT --train RUN_A --test RUN_B RUN_C [--out OUT.json]

- CKPT's world model filters every episode of each run's replay (``RUN/replay/chunk_*.npz``) from
  its first row (the posterior an acting agent has: whole-episode filtering, latent mode).
- Labels per transition row t (``is_last == 0``; layout of dreamer_sac/data.py, row t: o_t, a_t,
  r_t, terminated_t): ``crash`` = the transition ends the episode with the terminal penalty
  (``terminated_t`` and ``r_term_t < 0``) while a LiDAR ray of o_t hits within 6 m (a vehicle
  crash, as ``crash_data.py``); ``crash_within_3`` = a vehicle crash at row t, t+1 or t+2 of the
  same episode.
- Scores of each row, each ranked by its AUC (Mann-Whitney: the probability that a random
  positive row scores above a random negative one) on the ``--train`` replay and on each held-out
  ``--test`` replay (other runs' episodes, never seen by the probes):
  ``head``: 1 - cont(s_t, a_t), the world model's own continue head as imagination reads it;
  ``post_linear`` / ``post_mlp``: logistic regression / a 2x128 MLP on concat(feature(s_t), a_t);
  ``raw_linear`` / ``raw_mlp``: the same on concat(vector o_t (LiDAR, speed, ...), a_t).
  The probes are fitted on the ``--train`` replay with class-balanced weights (positives weighted
  by #neg / #pos), standardised inputs, Adam, full batch, L2.
- Also per scorer its mean predicted probability at held-out crash rows (head: 1 - cont, which is
  calibrated to the replay's base rate; the probes are balanced, so only their ranking compares).

Reading: post ~ raw >> head  -> the features hold the crash; the head (loss / data balance) misses it.
          raw >> post        -> the representation loses it.   all low -> too few examples.
"""

from __future__ import annotations

import argparse
import glob
import json
import sys
import time
from pathlib import Path
from typing import Dict

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))  # crash_data.py

from crash_data import vehicle_crash_rows  # noqa: E402

KEYS = ("image", "vector", "action", "r_term", "terminated", "is_first", "is_last")


def load_replay(run: Path) -> Dict[str, np.ndarray]:
    files = sorted(glob.glob(str(Path(run) / "replay" / "chunk_*.npz")))
    if not files:
        raise SystemExit(f"{run}/replay holds no chunk_*.npz")
    return {k: np.concatenate([np.load(f)[k] for f in files]) for k in KEYS}


def labels(rep: Dict[str, np.ndarray], within: int = 3) -> Dict[str, np.ndarray]:
    """Per row: valid (a transition row), crash (vehicle crash at this transition), crash_within_k."""
    valid = rep["is_last"] < 0.5
    crash = valid & vehicle_crash_rows(rep["vector"], rep["r_term"], rep["terminated"])
    episode = np.cumsum(rep["is_first"] > 0.5)
    soon = crash.copy()
    for k in range(1, within):  # row t is positive if row t+k (same episode) is a crash
        shifted = np.zeros_like(crash)
        shifted[:-k] = crash[k:] & (episode[k:] == episode[:-k])
        soon |= shifted
    return {"valid": valid, "crash": crash, f"crash_within_{within}": soon & valid}


def features(wm, rep: Dict[str, np.ndarray], chunk: int = 512):
    """Posterior features (whole-episode filtering from each is_first, latent mode) and the head's
    continue probability cont(s_t, a_t) of every row, as numpy float32."""
    import torch

    from dreamer_sac.utils.precision import autocast

    if wm.cfg.head_input == "next_state":
        raise SystemExit("crash_probe.py scores the heads at (s_t, a_t): a world_model.head_input='state_action' model")
    n = len(rep["action"])
    with torch.no_grad(), autocast(wm.precision, wm.device):
        embed = torch.cat([wm.encode(torch.as_tensor(rep["image"][i:i + chunk]), torch.as_tensor(rep["vector"][i:i + chunk]))
                           for i in range(0, n, chunk)]).float()
        action = torch.as_tensor(rep["action"], dtype=torch.float32, device=wm.device)
        post, _ = wm.rssm.observe(embed[None], action[None], torch.as_tensor(rep["is_first"], device=wm.device)[None],
                                  sample=False)
        feat = wm.feature(post)[0].float()
        cont = wm.cont(feat, action).float()
    return feat.cpu().numpy(), cont.cpu().numpy()


def auc(score: np.ndarray, y: np.ndarray) -> float | None:
    """Mann-Whitney AUC with ties counted half; None without both classes."""
    pos, neg = score[y], score[~y]
    if not len(pos) or not len(neg):
        return None
    order = np.argsort(np.concatenate([pos, neg]), kind="mergesort")
    allv = np.concatenate([pos, neg])[order]
    ranks = np.empty(len(allv))
    i = 0
    while i < len(allv):  # average ranks over ties
        j = i
        while j + 1 < len(allv) and allv[j + 1] == allv[i]:
            j += 1
        ranks[i:j + 1] = (i + j) / 2 + 1
        i = j + 1
    r = np.empty(len(allv))
    r[order] = ranks
    return float((r[:len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def fit_probe(x: np.ndarray, y: np.ndarray, hidden: int, seed: int = 0, steps: int = 400, l2: float = 1e-3):
    """Class-balanced logistic regression (hidden=0) or 2-layer MLP on standardised x; returns a
    scorer x -> P(positive) (balanced, so a ranking, not a calibrated probability)."""
    import torch
    import torch.nn as nn

    torch.manual_seed(seed)
    mu, sd = x.mean(0), x.std(0) + 1e-6
    X = torch.as_tensor((x - mu) / sd, dtype=torch.float32)
    Y = torch.as_tensor(y, dtype=torch.float32)
    d = X.shape[1]
    net = nn.Linear(d, 1) if hidden == 0 else nn.Sequential(nn.Linear(d, hidden), nn.SiLU(), nn.Linear(hidden, hidden),
                                                            nn.SiLU(), nn.Linear(hidden, 1))
    pos_weight = torch.tensor((len(y) - y.sum()) / max(y.sum(), 1))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3, weight_decay=l2)
    loss_fn = nn.BCEWithLogitsLoss(pos_weight=pos_weight)
    for _ in range(steps):
        opt.zero_grad()
        loss_fn(net(X).squeeze(-1), Y).backward()
        opt.step()

    def score(z: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return torch.sigmoid(net(torch.as_tensor((z - mu) / sd, dtype=torch.float32)).squeeze(-1)).numpy()

    return score


def probe(ckpt: str, train_run: Path, test_runs, within: int = 3) -> dict:
    import torch

    import dreamer_sac

    torch.set_num_threads(1)
    t0 = time.time()
    run = dreamer_sac.load(ckpt, device="cpu")
    wm = run.agent.world_model
    sets = {}
    for name, path in [("train", train_run)] + [(f"test:{Path(p).name}", p) for p in test_runs]:
        rep = load_replay(Path(path))
        feat, cont = features(wm, rep)
        lab = labels(rep, within)
        v = lab["valid"]
        sets[name] = {"run": str(path), "post": np.concatenate([feat, rep["action"]], 1)[v],
                      "raw": np.concatenate([rep["vector"], rep["action"]], 1)[v], "head": 1.0 - cont[v],
                      **{k: lab[k][v] for k in lab if k != "valid"}}
        print(f"{name}: {v.sum()} rows, {lab['crash'].sum()} vehicle crashes ({time.time() - t0:.0f}s)", flush=True)
    out = {"checkpoint": ckpt, "step": run.step, "train": str(train_run), "labels": {}}
    for target in ("crash", f"crash_within_{within}"):
        tr = sets["train"]
        scorers = {"head": lambda s: s["head"]}
        for kind in ("post", "raw"):
            for tag, hidden in (("linear", 0), ("mlp", 128)):
                f = fit_probe(tr[kind], tr[target], hidden)
                scorers[f"{kind}_{tag}"] = (lambda s, f=f, kind=kind: f(s[kind]))
        res = {}
        for name, s in sets.items():
            y = s[target]
            row = {"rows": int(len(y)), "positives": int(y.sum())}
            for sc, fn in scorers.items():
                p = fn(s)
                row[sc] = {"auc": auc(p, y), "mean_at_positives": float(p[y].mean()) if y.any() else None,
                           "mean_at_negatives": float(p[~y].mean())}
            res[name] = row
        out["labels"][target] = res
        print(target, json.dumps({n: {k: (v["auc"] if isinstance(v, dict) else v) for k, v in r.items()}
                                  for n, r in res.items()}), flush=True)
    out["seconds"] = round(time.time() - t0, 1)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("checkpoint")
    p.add_argument("--train", type=Path, required=True, help="run directory whose replay fits the probes")
    p.add_argument("--test", type=Path, nargs="*", default=[], help="run directories whose replays are held out")
    p.add_argument("--within", type=int, default=3, help="decisions ahead for the crash_within_k label")
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    out = probe(args.checkpoint, args.train, args.test, args.within)
    if args.out:
        from dreamer_sac.utils.atomic import atomic_write_json

        atomic_write_json(args.out, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
