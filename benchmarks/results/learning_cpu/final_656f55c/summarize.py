"""Summary of the 656f55c screen: Dreamer-SAC with train.schedule (10-step real targets and tau 0.05
from env step 30,000) against the same seeds of the 276d1e1 final measurement, at the env steps
those 60-minute runs reached (paired by seed). Reads the committed small files only:

    python benchmarks/results/learning_cpu/final_656f55c/summarize.py

writes summary.json and summary.md beside this file.
"""

from __future__ import annotations

import json
import math
import random
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent  # benchmarks/results/learning_cpu
NEW_RUNS = ROOT / "final_656f55c_runs"
KEYS = ("return_mean", "return_std", "success_rate", "end_crash_vehicle", "end_out_of_road", "end_time_out",
        "route_completion_mean", "avg_speed_kmh")


def new_points(seed: int):
    """(step, summary) of every evaluated checkpoint of the new run of ``seed``."""
    out = []
    for f in sorted((NEW_RUNS / f"dreamer-sac_s{seed}").glob("eval_test_ckpt_*.json")):
        d = json.loads(f.read_text())
        out.append((int(d["step"]), d["summary"]))
    return out


def old_points(seed: int):
    d = json.loads((ROOT / "final" / f"dreamer-sac_s{seed}.evals.json").read_text())
    return [(int(p["step"]), p) for p in d["points"]], d["counters"]


def old_final(seed: int):
    f = next((ROOT / "final_runs" / f"dreamer-sac_s{seed}").glob("eval_test_ckpt_*.json"))
    return json.loads(f.read_text())["summary"]


def boot(xs, n=10_000, seed=0):
    rng = random.Random(seed)
    means = sorted(sum(rng.choice(xs) for _ in xs) / len(xs) for _ in range(n))
    return [means[int(0.025 * n)], means[int(0.975 * n) - 1]]


def main():
    seeds = sorted(int(p.name.rsplit("_s", 1)[1]) for p in NEW_RUNS.glob("dreamer-sac_s*"))
    rows, pairs = [], []
    for s in seeds:
        new = new_points(s)
        info = json.loads((NEW_RUNS / f"dreamer-sac_s{s}" / "train_summary.json").read_text())
        old, counters = old_points(s)
        final_new = max(new, key=lambda p: p[0]) if new else None
        old_end = old_final(s)
        rows.append({"seed": s, "new": [{"step": st, **{k: m.get(k) for k in KEYS}} for st, m in new],
                     "old": [{"step": st, **{k: m.get(k) for k in KEYS if k in m}} for st, m in old],
                     "old_final": {k: old_end.get(k) for k in KEYS}, "old_counters": counters,
                     "new_counters": info.get("counters"), "schedule": info.get("schedule")})
        if final_new is not None and final_new[0] == counters["step"]:
            pairs.append((s, final_new[1], old_end))
    out = {"what": "Dreamer-SAC, cpu preset, train.schedule=[30000:dreamer_sac.real_nstep=10, 30000:sac.tau=0.05], "
                   "trained to the env steps that the 276d1e1 60-minute run of the same seed reached; "
                   "50 test scenarios, deterministic policy",
           "commit": "656f55c", "reference": "benchmarks/results/learning_cpu/final (276d1e1)", "runs": rows}
    if pairs:
        d_ret = [n["return_mean"] - o["return_mean"] for _, n, o in pairs]
        out["paired"] = {"seeds": [s for s, _, _ in pairs],
                         "new_return": [n["return_mean"] for _, n, o in pairs],
                         "old_return": [o["return_mean"] for _, n, o in pairs],
                         "new_arrivals": [n["success_rate"] for _, n, o in pairs],
                         "old_arrivals": [o["success_rate"] for _, n, o in pairs],
                         "return_difference_mean": sum(d_ret) / len(d_ret),
                         "return_difference_bootstrap95": boot(d_ret) if len(d_ret) > 1 else None}
    (HERE / "summary.json").write_text(json.dumps(out, indent=1) + "\n")

    lines = ["# Dreamer-SAC with 10-step real targets + τ 0.05 from env step 30,000 (656f55c)", "",
             "`train.schedule=[\"30000:dreamer_sac.real_nstep=10\",\"30000:sac.tau=0.05\"]`, `cpu` preset, each seed "
             "trained to the env steps its 276d1e1 60-minute run reached (`final/`), one torch thread per run, two "
             "runs at once; deterministic policy, 50 test scenarios. The reference rows are the 276d1e1 runs (2 threads, "
             "alone, 60 minutes); their 30,000-step evaluations did not record time-outs (—).", "",
             "| seed | checkpoint (env steps) | test return | arrivals | vehicle crashes | out of road | time-outs | route compl. | km/h |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]

    def fmt(m):
        pct = lambda k: "—" if m.get(k) is None else f"{100 * m[k]:.0f}%"
        return (f"{m['return_mean']:.1f} ± {m['return_std']:.1f} | {pct('success_rate')} | {pct('end_crash_vehicle')} | "
                f"{pct('end_out_of_road')} | {pct('end_time_out')} | {pct('route_completion_mean')} | "
                f"{m['avg_speed_kmh']:.1f}")

    for r in rows:
        for p in r["new"]:
            lines.append(f"| {r['seed']} | 656f55c {p['step']:,} | {fmt(p)} |")
        for p in r["old"]:
            if p["step"] == 30_000:  # the same method before the switch (276d1e1: 2 threads)
                lines.append(f"| {r['seed']} | 276d1e1 30,000 (reference) | {fmt(p)} |")
        lines.append(f"| {r['seed']} | 276d1e1 {r['old_counters']['step']:,} (reference) | {fmt(r['old_final'])} |")
    if pairs:
        p = out["paired"]
        ci = p["return_difference_bootstrap95"]
        lines += ["", f"Paired difference of the final test return (656f55c − 276d1e1) over seeds {p['seeds']}: "
                      f"**{p['return_difference_mean']:+.1f}**" + (f" [{ci[0]:+.1f}, {ci[1]:+.1f}]" if ci else "") +
                  " (95% bootstrap over seeds)."]
    (HERE / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
