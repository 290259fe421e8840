"""The paper's claims, each with our number, its interval and a verdict, by the rules of
``results/reproduction/plan.md`` (written before the runs).

- **Primary number:** a run's final policy's mean return on the ``test`` maps (``eval_test.json``);
  Table 2 reads the final policy on ``long`` (``eval_long.json``).
- **Ordering "A > B":** the 95% percentile-bootstrap interval of mean(A) - mean(B), seeds resampled
  within each arm, 10,000 resamples, generator seed 0 (:func:`stats.mean_difference`): **reproduced** if it
  lies above 0, **not reproduced** if below 0, **inconclusive** otherwise. An arm with fewer seeds
  than the plan gives it is **pending** (its numbers are shown, the verdict waits).
- A claim of several orderings is reproduced if all are, not reproduced if any is reversed,
  pending while any waits, inconclusive otherwise.
- Claim 4 (Fig. 5): Spearman's rho of each quantity's mean over the last 4,000 env steps against H
  over the horizon runs, with a permutation p-value (10,000 permutations, seed 0).
- Claim 6 (Fig. 6): the per-window intervals of ``bias.json``'s ``tests`` (:func:`bias.bias_tests`).

The report prints :func:`claims_markdown` first and writes :func:`evaluate_claims` as ``claims.json``.
"""

from __future__ import annotations

import math
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np

from dreamer_sac.experiments import paper_numbers as paper
from dreamer_sac.experiments.report_logs import Logs, RunLog
from dreamer_sac.experiments.stats import bootstrap_ci, mean_difference, permutation_p, spearman

CLAIMS_FILE = "claims.json"
# seeds per arm the plan gives each grid; an arm with fewer is pending
PLANNED_SEEDS = {"compare": 3, "horizon": 2, "ablation": 2}
RESAMPLES, GENERATOR_SEED = 10_000, 0
LATE_STEPS = 4_000  # claim 4: a quantity's mean over the last 4,000 env steps of training
FIG5_KEYS = {"Q mean": "train/sac/q_mean", "Q std": "train/sac/q_std", "world-model loss": "train/wm/total_loss"}
COMPARE_ORDER = ("dreamer-sac", "dreamerv3", "sac", "ppo")
NAMES = {"dreamer-sac": "Dreamer-SAC", "dreamerv3": "DreamerV3", "sac": "SAC", "ppo": "PPO"}
PENDING, REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "pending", "reproduced", "not reproduced", "inconclusive"


# ----------------------------------------------------------------------------- pure rules
def interval_verdict(low: float, high: float) -> str:
    """Above 0: reproduced; below 0: not reproduced; else (or undefined) inconclusive."""
    if not (math.isfinite(low) and math.isfinite(high)):
        return INCONCLUSIVE
    return REPRODUCED if low > 0 else NOT_REPRODUCED if high < 0 else INCONCLUSIVE


def combine(verdicts: Sequence[str]) -> str:
    """A claim of several parts: reversed anywhere -> not reproduced; all reproduced -> reproduced;
    any part pending -> pending; else inconclusive."""
    if not verdicts or (PENDING in verdicts and NOT_REPRODUCED not in verdicts):
        return PENDING
    if NOT_REPRODUCED in verdicts:
        return NOT_REPRODUCED
    return REPRODUCED if all(v == REPRODUCED for v in verdicts) else INCONCLUSIVE


def ordering(a_values: Sequence[float], b_values: Sequence[float], planned: int, name: str = "",
             higher_is_better: bool = True) -> Dict[str, Any]:
    """The rule for "A better than B" on one number per seed: mean(A) - mean(B) with its interval;
    better is larger unless ``higher_is_better`` is False (then the interval must lie below 0)."""
    a, b = np.asarray(a_values, np.float64), np.asarray(b_values, np.float64)
    out: Dict[str, Any] = {"name": name, "a": arm_summary(a), "b": arm_summary(b), "higher_is_better": higher_is_better}
    d = mean_difference(a, b, n=RESAMPLES, seed=GENERATOR_SEED)  # no interval while an arm has one seed
    if d["diff"] is None or min(a.size, b.size) < planned:
        return {**out, **d, "verdict": PENDING}
    low, high = (math.nan, math.nan) if d["low"] is None else (d["low"], d["high"])
    verdict = interval_verdict(low, high) if higher_is_better else interval_verdict(-high, -low)
    return {**out, **d, "verdict": verdict}


def arm_summary(values: np.ndarray) -> Dict[str, Any]:
    if values.size == 0:
        return {"n": 0, "mean": None, "low": None, "high": None, "values": []}
    mean, low, high = bootstrap_ci(values, n=RESAMPLES, seed=GENERATOR_SEED)
    return {"n": int(values.size), "mean": mean, "low": low, "high": high, "values": [float(v) for v in values]}


def rank_trend(h: Sequence[float], y: Sequence[float], planned_runs: int) -> Dict[str, Any]:
    """Claim 4's rule: rho > 0 and p < 0.05 reproduced, rho < 0 and p < 0.05 not, else inconclusive."""
    rho, p = spearman(h, y), permutation_p(h, y, n=RESAMPLES, seed=GENERATOR_SEED)
    if len(h) < planned_runs:
        verdict = PENDING
    elif rho is None or p is None or p >= 0.05:
        verdict = INCONCLUSIVE
    else:
        verdict = REPRODUCED if rho > 0 else NOT_REPRODUCED
    return {"rho": rho, "p": p, "runs": len(h), "verdict": verdict}


# ----------------------------------------------------------------------------- reading the arms
def _cell(run: RunLog) -> str:
    return run.group.split("/")[-1]


def _arm(logs: Logs, experiment: str, cell: str, seeds: Optional[set] = None) -> List[RunLog]:
    return sorted((r for r in logs.of_experiment(experiment) if _cell(r) == cell and (seeds is None or r.seed in seeds)),
                  key=lambda r: r.seed)


def _values(runs: Sequence[RunLog], scenarios: str = "test", key: str = "return_mean") -> List[float]:
    return [v for v in (r.eval_value(scenarios, key) for r in runs) if v is not None]


def _seeds_of(logs: Logs, experiment: str) -> set:
    return {r.seed for r in logs.of_experiment(experiment)}


def _shared_arm(logs: Logs, experiment: str) -> List[RunLog]:
    """H = 5 and A3: the compare grid's Dreamer-SAC runs of the seeds the horizon/ablation grid uses
    (all of them while that grid has no run)."""
    seeds = _seeds_of(logs, experiment) or None
    return _arm(logs, "compare", "dreamer-sac", seeds)


# ----------------------------------------------------------------------------- the claims
def _claim1(logs: Logs) -> Dict[str, Any]:
    planned = PLANNED_SEEDS["compare"]
    parts = []
    for a, b in zip(COMPARE_ORDER, COMPARE_ORDER[1:]):
        part = ordering(_values(_arm(logs, "compare", a)), _values(_arm(logs, "compare", b)), planned, f"{NAMES[a]} > {NAMES[b]}")
        part["paper_values"] = [paper.FINAL_RETURN[a], paper.FINAL_RETURN[b]]
        parts.append(part)
    return {"id": 1, "title": "Fig. 3: Dreamer-SAC > DreamerV3 > SAC > PPO (final policy, test return)",
            "paper": " / ".join(f"{paper.FINAL_RETURN[a]:.1f}" for a in COMPARE_ORDER), "parts": parts,
            "verdict": combine([p["verdict"] for p in parts])}


TABLE2_RULES = (("collision_per_km", False), ("out_of_road_per_km", False), ("avg_distance_m", True),
                ("max_distance_m", True))  # (metric, higher is better)


def _claim2(logs: Logs) -> Dict[str, Any]:
    planned = PLANNED_SEEDS["compare"]
    parts = []
    for key, higher in TABLE2_RULES:
        ours = _values(_arm(logs, "compare", "dreamer-sac"), "long", key)
        for other in COMPARE_ORDER[1:]:
            theirs = _values(_arm(logs, "compare", other), "long", key)
            part = ordering(ours, theirs, planned, f"{paper.TABLE2_METRICS[key]}: Dreamer-SAC vs {NAMES[other]}", higher)
            part["paper_values"] = [paper.TABLE2["dreamer-sac"][key], paper.TABLE2[other][key]]
            parts.append(part)
    return {"id": 2, "title": "Table 2 (long road, final policy): Dreamer-SAC has the fewest collisions and out-of-road "
            "events per km and the longest average and maximum distance",
            "paper": " / ".join(f"{paper.TABLE2['dreamer-sac'][k]}" for k, _ in TABLE2_RULES), "parts": parts,
            "verdict": combine([p["verdict"] for p in parts])}


def _horizon_arm(logs: Logs, h: int) -> List[RunLog]:
    if h == 5:
        return _shared_arm(logs, "horizon")
    return [r for r in logs.of_experiment("horizon") if r.horizon == h]


def _claim3(logs: Logs) -> Dict[str, Any]:
    planned = PLANNED_SEEDS["horizon"]
    h5 = _values(_horizon_arm(logs, 5))
    parts = []
    for h in (0, 20):
        part = ordering(h5, _values(_horizon_arm(logs, h)), planned, f"H=5 > H={h}")
        part["paper_values"] = [paper.HORIZON_RETURN[5], paper.HORIZON_RETURN[h]]
        parts.append(part)
    h0 = arm_summary(np.asarray(_values(_horizon_arm(logs, 0)), np.float64))
    return {"id": 3, "title": "Fig. 4: return is an inverted U in H (H=5 > H=0 and H=5 > H=20)",
            "paper": f"H=0 {paper.HORIZON_RETURN[0]}, H=5 {paper.HORIZON_RETURN[5]}, H=20 {paper.HORIZON_RETURN[20]}",
            "parts": parts, "h0": h0, "verdict": combine([p["verdict"] for p in parts])}


CLAIM4_HORIZONS = (0, 1, 5, 10, 20)


def _late(run: RunLog, key: str) -> float:
    final = max(run.final_step, 1)
    return run.late_mean(key, fraction=min(1.0, LATE_STEPS / final))


def _claim4(logs: Logs) -> Dict[str, Any]:
    runs = [(h, r) for h in CLAIM4_HORIZONS for r in _horizon_arm(logs, h)]
    planned = len(CLAIM4_HORIZONS) * PLANNED_SEEDS["horizon"]
    parts = []
    for title, key in FIG5_KEYS.items():
        pairs = [(h, _late(r, key)) for h, r in runs]
        pairs = [(h, v) for h, v in pairs if math.isfinite(v)]
        part = rank_trend([h for h, _ in pairs], [v for _, v in pairs], planned)
        part["name"] = f"{title} grows with H"
        part["values"] = [[h, v] for h, v in pairs]
        parts.append(part)
    return {"id": 4, "title": "Fig. 5: Q mean, Q std and the world-model loss grow with H (last 4,000 env steps)",
            "paper": "grow with H (figure only)", "parts": parts, "verdict": combine([p["verdict"] for p in parts])}


TABLE3_ORDERINGS = (("A3", "A5"), ("A3", "A4"), ("A2", "A1"), ("A3", "A7"), ("A3", "A6"), ("A3", "A8"))


def _ablation_arm(logs: Logs, row: str) -> List[RunLog]:
    return _shared_arm(logs, "ablation") if row == "A3" else _arm(logs, "ablation", row)


def _claim5(logs: Logs) -> Dict[str, Any]:
    planned = PLANNED_SEEDS["ablation"]
    parts = []
    for a, b in TABLE3_ORDERINGS:
        part = ordering(_values(_ablation_arm(logs, a)), _values(_ablation_arm(logs, b)), planned, f"{a} > {b}")
        part["paper_values"] = [paper.TABLE3[a]["return"], paper.TABLE3[b]["return"]]
        if (a, b) == ("A3", "A5"):  # "collapses": also below a quarter of A3's mean
            part["name"] = "A5 collapses (A3 > A5 and mean(A5) < mean(A3) / 4)"
            if part["verdict"] == REPRODUCED and not part["b"]["mean"] < part["a"]["mean"] / 4:
                part["verdict"] = INCONCLUSIVE
        parts.append(part)
    return {"id": 5, "title": "Table 3: A5 collapses; real data helps (A3 > A4, A2 > A1); n-step beats 1-step (A3 > A7); "
            "decoder-only is worse (A3 > A6); discrete beats Gaussian (A3 > A8); each its own verdict",
            "paper": ", ".join(f"{k} {v['return']}" for k, v in paper.TABLE3.items()), "parts": parts,
            "verdict": combine([p["verdict"] for p in parts])}


def _claim6(logs: Logs) -> Dict[str, Any]:
    bias = next((b for _w, b in logs.biases if b.get("algo") == "dreamer-sac" and b.get("tests")), None)
    # the feature [h, z]: in this RSSM h of depth 1 is the real one (h_{t+1} = f(h_t, z_t, a_t) is
    # shared by prior and posterior), so cos(h) is exactly 1 there (plan.md, amendment 3)
    rules = (("cosine_feature_change", "latent (feature [h, z]) cosine similarity falls from depth 1 to 5", -1),
             ("reward_mae_change", "reward error grows from depth 1 to 5", 1),
             ("rare_negative_share_diff", "rare negative rewards (< -10) get more mass predicted than real, depth 5", 1))
    parts = []
    for key, name, sign in rules:
        t = (bias or {}).get("tests", {}).get(key)
        if not t or t.get("mean") is None:
            parts.append({"name": name, "verdict": PENDING, "mean": None, "low": None, "high": None})
            continue
        low, high = (t["low"], t["high"]) if sign > 0 else (-t["high"], -t["low"])
        parts.append({"name": name, "verdict": interval_verdict(low, high), "mean": t["mean"], "low": t["low"],
                      "high": t["high"], "n": t.get("n")})
    out = {"id": 6, "title": "Sec. 4.5 / Fig. 6: model bias grows with rollout depth; rare negative rewards over-predicted",
           "paper": f"cos {paper.BIAS['cosine_deter'][1]} -> {paper.BIAS['cosine_deter'][5]}, MAE "
                    f"{paper.BIAS['reward_mae'][1]} -> {paper.BIAS['reward_mae'][5]}",
           "parts": parts, "verdict": combine([p["verdict"] for p in parts])}
    if bias:
        out["bias"] = {k: bias.get(k) for k in ("run", "step", "num_trajectories")}
        out["bias"].update({k: bias["tests"].get(k) for k in ("rare_negative_pred_share", "rare_negative_real_share",
                                                               "rare_negative_real_rows")})
    return out


CLAIMS: Sequence[Callable[[Logs], Dict[str, Any]]] = (_claim1, _claim2, _claim3, _claim4, _claim5, _claim6)


def evaluate_claims(logs: Logs) -> List[Dict[str, Any]]:
    """Every claim of the paper with its parts, numbers and verdicts (JSON-able)."""
    return [claim(logs) for claim in CLAIMS]


# ----------------------------------------------------------------------------- markdown
def _n(v: Optional[float], digits: int = 1) -> str:
    return "—" if v is None or not math.isfinite(float(v)) else f"{v:.{digits}f}"


def _arm_text(arm: Dict[str, Any], digits: int) -> str:
    if not arm["n"]:
        return "no run"
    if arm["n"] == 1:
        return f"{_n(arm['mean'], digits)} (1 seed)"
    return f"{_n(arm['mean'], digits)} [{_n(arm['low'], digits)}, {_n(arm['high'], digits)}] ({arm['n']} seeds)"


def _part_text(part: Dict[str, Any], digits: int = 1) -> str:
    if "rho" in part:
        return f"rho {_n(part['rho'], 2)}, p {_n(part['p'], 3)} over {part['runs']} runs"
    if "a" in part:
        if part["diff"] is None:
            diff = ""
        elif part["low"] is None:
            diff = f"; difference {_n(part['diff'], digits)} (no interval below 2 seeds an arm)"
        else:
            diff = f"; difference {_n(part['diff'], digits)} [{_n(part['low'], digits)}, {_n(part['high'], digits)}]"
        return f"{_arm_text(part['a'], digits)} vs {_arm_text(part['b'], digits)}{diff}"
    if part.get("mean") is None:
        return "no bias.json with tests"
    return f"{_n(part['mean'], 3)} [{_n(part['low'], 3)}, {_n(part['high'], 3)}] over {part.get('n')} windows"


def claims_markdown(claims: Sequence[Dict[str, Any]]) -> str:
    rows = ["| claim | paper | ours: mean [95% interval] | verdict |", "|---|---|---|---|"]
    for c in claims:
        rows.append(f"| **{c['id']}. {c['title']}** | {c['paper']} | | **{c['verdict']}** |")
        for p in c["parts"]:
            digits = 2 if "per km" in p.get("name", "") or "(/km)" in p.get("name", "") else 1
            paper_cell = " vs ".join(_n(v, digits) for v in p["paper_values"]) if p.get("paper_values") else ""
            rows.append(f"| {p['name']} | {paper_cell} | {_part_text(p, digits)} | {p['verdict']} |")
        if "h0" in c:  # shown, not judged
            rows.append(f"| H=0 fails (shown, no verdict) | {paper.HORIZON_RETURN[0]} | {_arm_text(c['h0'], 1)} | — |")
    notes = ("Verdicts by the rules of the plan (results/reproduction/plan.md): an ordering A > B is reproduced when "
             "the 95% bootstrap interval of mean(A) − mean(B) over seeds lies above 0, not reproduced when below, "
             "inconclusive otherwise; pending while an arm has fewer seeds than planned "
             f"({', '.join(f'{k} {v}' for k, v in PLANNED_SEEDS.items())}). Ours are deterministic evaluations of "
             "the final policy of the `cpu` preset at 40,000 env steps; the paper's are training returns of its GPU "
             "setup, a reference column only. Claim 6's intervals are over overlapping replay windows of one run.")
    return "\n".join(rows) + "\n\n" + notes
