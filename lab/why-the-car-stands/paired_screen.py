"""Summary of an issue-12 screen paired by seed with the 276d1e1 final measurement.

A screen trains Dreamer-SAC (one change) on the seeds of ``lab/cpu-preset-learning/final_276d1e1`` (was ``learning_cpu/final``) to exactly the env
steps each seed's 60-minute 276d1e1 run reached, evaluates its checkpoints on the 50 test scenarios,
and copies each run's small files into ``RUNS/dreamer-sac_s<seed>/`` (config.json, run_info.json,
train_summary.json, metrics.jsonl.gz, ``eval_test_ckpt_<step>.json``). This script reads only those
committed files and the reference's, pairs the final checkpoints by seed, and writes
``summary.json`` and ``summary.md`` into OUT:

    python lab/why-the-car-stands/paired_screen.py --runs lab/why-the-car-stands/final_656f55c_runs \\
        --out lab/why-the-car-stands/final_656f55c --commit 656f55c \\
        --title "Dreamer-SAC with 10-step real targets + τ 0.05 from env step 30,000 (656f55c)" \\
        --what "train.schedule=[30000:dreamer_sac.real_nstep=10, 30000:sac.tau=0.05]" \\
        --note "one torch thread per run, two runs at once"

Also checkpoints the reference evaluated at the same step (30,000; seed 0's 27,000) are shown
beside the screen's own.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from dreamer_sac.experiments.stats import bootstrap_ci  # noqa: E402

LEARNING = ROOT / "lab" / "cpu-preset-learning"  # the 276d1e1 reference runs
REFERENCE_COMMIT = "276d1e1"
KEYS = ("return_mean", "return_std", "success_rate", "end_crash_vehicle", "end_out_of_road", "end_time_out",
        "route_completion_mean", "avg_speed_kmh", "crash_rate")


def run_points(run_dir: Path):
    """(step, summary) of every evaluated checkpoint of one screen run, by step."""
    out = []
    for f in run_dir.glob("eval_test_ckpt_*.json"):
        d = json.loads(f.read_text())
        out.append((int(d["step"]), d["summary"]))
    return sorted(out, key=lambda p: p[0])


def reference(seed: int, root: Path = LEARNING):
    """The 276d1e1 run of ``seed``: its evaluated points, counters and final evaluation summary."""
    d = json.loads((root / "final_276d1e1" / f"dreamer-sac_s{seed}.evals.json").read_text())
    final = next((root / "final_276d1e1_runs" / f"dreamer-sac_s{seed}").glob("eval_test_ckpt_*.json"))
    return [(int(p["step"]), p) for p in d["points"]], d["counters"], json.loads(final.read_text())["summary"]


def bootstrap_mean(xs):
    """95% percentile-bootstrap interval of the mean of ``xs`` over seeds (the report's bootstrap_ci)."""
    _, low, high = bootstrap_ci(xs)
    return [low, high]


def summarize(runs: Path, commit: str, what: str, root: Path = LEARNING):
    """The summary dict: every run's evaluated points beside the reference's, and the paired finals."""
    seeds = sorted(int(p.name.rsplit("_s", 1)[1]) for p in runs.glob("dreamer-sac_s*"))
    if not seeds:
        raise SystemExit(f"no dreamer-sac_s<seed> run directories under {runs}")
    rows, pairs = [], []
    for s in seeds:
        new = run_points(runs / f"dreamer-sac_s{s}")
        info = json.loads((runs / f"dreamer-sac_s{s}" / "train_summary.json").read_text())
        old, counters, old_end = reference(s, root)
        rows.append({"seed": s, "new": [{"step": st, **{k: m.get(k) for k in KEYS}} for st, m in new],
                     "old": [{"step": st, **{k: m.get(k) for k in KEYS if k in m}} for st, m in old],
                     "old_final": {k: old_end.get(k) for k in KEYS}, "old_counters": counters,
                     "new_counters": info.get("counters"), "schedule": info.get("schedule")})
        if new and new[-1][0] == counters["step"]:
            pairs.append((s, new[-1][1], old_end))
    out = {"what": what + "; each seed trained to the env steps that the 276d1e1 60-minute run of the same seed "
                          "reached; 50 test scenarios, deterministic policy",
           "commit": commit, "reference": f"lab/cpu-preset-learning/final_276d1e1 ({REFERENCE_COMMIT})", "runs": rows}
    if pairs:
        d_ret = [n["return_mean"] - o["return_mean"] for _, n, o in pairs]
        d_arr = [n["success_rate"] - o["success_rate"] for _, n, o in pairs]
        new_ret = [n["return_mean"] for _, n, _ in pairs]
        out["paired"] = {"seeds": [s for s, _, _ in pairs],
                         "new_return": new_ret, "old_return": [o["return_mean"] for _, _, o in pairs],
                         "new_arrivals": [n["success_rate"] for _, n, _ in pairs],
                         "old_arrivals": [o["success_rate"] for _, _, o in pairs],
                         "new_return_mean": sum(new_ret) / len(new_ret),
                         "new_return_bootstrap95": bootstrap_mean(new_ret) if len(new_ret) > 1 else None,
                         "new_arrivals_mean": sum(n["success_rate"] for _, n, _ in pairs) / len(pairs),
                         "return_difference_mean": sum(d_ret) / len(d_ret),
                         "return_difference_bootstrap95": bootstrap_mean(d_ret) if len(d_ret) > 1 else None,
                         "arrivals_difference_mean": sum(d_arr) / len(d_arr),
                         "arrivals_difference_bootstrap95": bootstrap_mean(d_arr) if len(d_arr) > 1 else None}
    return out


def render(out: dict, title: str, note: str) -> str:
    lines = [f"# {title}", "",
             f"{out['what']}. {note}. The reference rows are the {REFERENCE_COMMIT} runs (2 threads, alone, "
             "60 minutes); their intermediate evaluations did not record end states (—; in brackets: all "
             "collisions).", "",
             "| seed | checkpoint (env steps) | test return | arrivals | vehicle crashes | out of road | time-outs | route compl. | km/h |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]

    def fmt(m):
        pct = lambda k: "—" if m.get(k) is None else f"{100 * m[k]:.0f}%"
        crash = pct("end_crash_vehicle") if m.get("end_crash_vehicle") is not None or m.get("crash_rate") is None \
            else f"({100 * m['crash_rate']:.0f}%)"
        return (f"{m['return_mean']:.1f} ± {m['return_std']:.1f} | {pct('success_rate')} | {crash} | "
                f"{pct('end_out_of_road')} | {pct('end_time_out')} | {pct('route_completion_mean')} | "
                f"{m['avg_speed_kmh']:.1f}")

    for r in out["runs"]:
        new_steps = {p["step"] for p in r["new"]}
        for p in r["new"]:
            lines.append(f"| {r['seed']} | {out['commit']} {p['step']:,} | {fmt(p)} |")
        for p in r["old"]:
            if p["step"] in new_steps and p["step"] != r["old_counters"]["step"]:
                lines.append(f"| {r['seed']} | {REFERENCE_COMMIT} {p['step']:,} (reference) | {fmt(p)} |")
        lines.append(f"| {r['seed']} | {REFERENCE_COMMIT} {r['old_counters']['step']:,} (reference) | {fmt(r['old_final'])} |")
    if "paired" in out:
        p = out["paired"]
        ci = lambda k, f="+.1f": "" if p[k] is None else f" [{p[k][0]:{f}}, {p[k][1]:{f}}]"
        lines += ["", f"Final checkpoints, seeds {p['seeds']} (95% bootstrap over seeds):", "",
                  f"- test return {out['commit']}: **{p['new_return_mean']:.1f}**{ci('new_return_bootstrap95', '.1f')} "
                  f"(seeds: {', '.join(f'{x:.1f}' for x in p['new_return'])}); {REFERENCE_COMMIT}: "
                  f"{', '.join(f'{x:.1f}' for x in p['old_return'])}",
                  f"- arrivals {out['commit']}: {100 * p['new_arrivals_mean']:.0f}% "
                  f"({', '.join(f'{100 * x:.0f}%' for x in p['new_arrivals'])}); {REFERENCE_COMMIT}: "
                  f"{', '.join(f'{100 * x:.0f}%' for x in p['old_arrivals'])}",
                  f"- paired difference of the test return ({out['commit']} − {REFERENCE_COMMIT}): "
                  f"**{p['return_difference_mean']:+.1f}**{ci('return_difference_bootstrap95')}; of the arrivals: "
                  f"{100 * p['arrivals_difference_mean']:+.0f} pp"
                  + ("" if p["arrivals_difference_bootstrap95"] is None else
                     f" [{100 * p['arrivals_difference_bootstrap95'][0]:+.0f}, "
                     f"{100 * p['arrivals_difference_bootstrap95'][1]:+.0f}]")]
    return "\n".join(lines) + "\n"


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--runs", required=True, type=Path, help="directory of the screen's dreamer-sac_s<seed> run files")
    p.add_argument("--out", required=True, type=Path, help="where summary.json and summary.md go")
    p.add_argument("--commit", required=True, help="the commit the screen's runs trained at")
    p.add_argument("--title", required=True)
    p.add_argument("--what", required=True, help="the change, e.g. the --set switches")
    p.add_argument("--note", default="", help="how the runs trained (threads, runs at once)")
    a = p.parse_args(argv)
    out = summarize(a.runs, a.commit, a.what)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "summary.json").write_text(json.dumps(out, indent=1) + "\n")
    text = render(out, a.title, a.note)
    (a.out / "summary.md").write_text(text)
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
