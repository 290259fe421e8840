"""Compare arms of a learning screen at one checkpoint (equal env steps) on their test evaluations.

Issue 15's learning parity ("the `cpu` preset at equal env steps, 3 seeds, fp32 vs bf16"): every run
is evaluated at the same checkpoint step, and the arms are compared there. A run directory is either
a live ``benchmarks/learning.py`` run (``RUN/evals/ckpt_<step>/eval_test.json``, ``metrics.jsonl``)
or its committed copy (``RUN/eval_test_ckpt_<step>.json``, ``metrics.jsonl.gz``), so a run of an
earlier measurement that evaluated the same checkpoint can stand in an arm::

    python benchmarks/checkpoint_screen.py --step 10500 \\
        --arm fp32=RUNS/fp32/dreamer-sac_s0,RUNS/fp32/dreamer-sac_s1,OLD_runs/dreamer-sac_s2 \\
        --arm bf16=RUNS/bf16/dreamer-sac_s0,RUNS/bf16/dreamer-sac_s1,RUNS/bf16/dreamer-sac_s2 \\
        --rule bf16 --out lab/bf16-parity/parity_bf16/summary --title "..." --command "..."

Per run: the deterministic test evaluation at ``--step`` (return, arrivals, end states), the
precision and machine it trained with (``run_info.json``), the training wall minutes to that step
and the world-model losses averaged over the log records of the last ``--window`` env steps before
it (``train/wm/*``: far less noisy than returns). Per arm: means with a 95% percentile bootstrap over
seeds; per arm after the first: the difference of the means to the first arm with its bootstrap
interval (seeds resampled per arm; ``screen.difference``: none below 2 seeds an arm). ``--rule
ARM`` states the parity rule of issue 15's screen: no loss beyond seed noise = the interval of ARM
− first reaches 0 or above (undecided below 2 seeds an arm). Writes ``OUT.json`` and ``OUT.md``.
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path
from typing import Dict, List, Optional

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import screen  # noqa: E402  (difference)
from learning import _f, _pct as pct  # noqa: E402  (None-safe cell formats)
from dreamer_sac.experiments.stats import bootstrap_ci  # noqa: E402
from dreamer_sac.utils.atomic import atomic_write_text  # noqa: E402

EVAL_KEYS = ("return_mean", "return_std", "success_rate", "end_crash_vehicle", "end_crash_object", "end_out_of_road",
             "end_time_out", "route_completion_mean", "avg_speed_kmh")
WM_KEYS = ("total_loss", "image_loss", "vector_loss", "r_eff_loss", "r_lane_loss", "r_term_loss", "cont_loss", "kl")
COMPARED = ("return_mean", "success_rate", "end_crash_vehicle")


def _json(path: Path) -> dict:
    return json.loads(path.read_text())


def read_test_eval(run: Path, step: int) -> dict:
    """The run's test evaluation of the checkpoint at ``step`` (live or committed layout)."""
    for p in (run / "evals" / f"ckpt_{step:09d}" / "eval_test.json", run / f"eval_test_ckpt_{step:09d}.json"):
        if p.is_file():
            d = _json(p)
            if int(d["step"]) != step:
                raise SystemExit(f"{p} is the evaluation of step {d['step']}, not {step}")
            return d
    raise SystemExit(f"{run}: no test evaluation of the checkpoint at env step {step:,} "
                     f"(evals/ckpt_{step:09d}/eval_test.json or eval_test_ckpt_{step:09d}.json)")


def metrics(run: Path) -> List[dict]:
    for name, opener in (("metrics.jsonl", open), ("metrics.jsonl.gz", gzip.open)):
        p = run / name
        if p.is_file():
            with opener(p, "rt") as f:
                return [json.loads(line) for line in f if line.strip()]
    raise SystemExit(f"{run}: no metrics.jsonl(.gz)")


def at_step(records: List[dict], step: int, window: int) -> dict:
    """Training wall minutes when training reached ``step`` (the last ``train/wall_time`` logged at or
    before it), the median seconds of one world-model update over the records up to it
    (``train/time/world_model``: each record's mean over its log interval) and each ``train/wm/<key>``
    averaged over the records logged in (step - window, step]."""
    wall = [r["train/wall_time"] for r in records if "train/wall_time" in r and r["step"] <= step]
    inside = [r for r in records if step - window < r["step"] <= step]
    wm = {}
    for k in WM_KEYS:
        vals = [r[f"train/wm/{k}"] for r in inside if f"train/wm/{k}" in r]
        wm[k] = float(np.mean(vals)) if vals else None
    update = [r["train/time/world_model"] for r in records if "train/time/world_model" in r and r["step"] <= step]
    return {"wall_minutes": wall[-1] / 60.0 if wall else None, "wm": wm, "wm_records": len(inside),
            "wm_update_s": float(np.median(update)) if update else None}


def read_run(run: Path, step: int, window: int) -> dict:
    ev = read_test_eval(run, step)
    info = _json(run / "run_info.json") if (run / "run_info.json").is_file() else {}
    return {"run": str(run), "seed": int(ev["seed"]), "precision": info.get("precision"), "machine": info.get("machine"),
            "episodes": int(ev["summary"]["episodes"]), **{k: ev["summary"].get(k) for k in EVAL_KEYS},
            **at_step(metrics(run), step, window)}


def _mean_ci(xs: List[float]) -> List[float]:
    mean, low, high = bootstrap_ci(np.asarray(xs, dtype=np.float64))
    return [float(mean), float(low), float(high)]


def summarise(arms: Dict[str, List[Path]], step: int, window: int = 1500, rule: Optional[str] = None) -> dict:
    if len(arms) < 2:
        raise SystemExit("give at least two --arm (the first is the reference of the differences)")
    if rule is not None and (rule not in arms or rule == next(iter(arms))):
        raise SystemExit(f"--rule {rule!r}: name an arm other than the first ({', '.join(arms)})")
    out = {"step": step, "window": window, "arms": {}}
    for name, runs in arms.items():
        rows = [read_run(r, step, window) for r in runs]
        seeds = [r["seed"] for r in rows]
        if len(set(seeds)) != len(seeds):
            raise SystemExit(f"arm {name}: a seed appears twice ({seeds})")
        means = {k: _mean_ci([r[k] for r in rows]) for k in COMPARED if all(r.get(k) is not None for r in rows)}
        for k in WM_KEYS:
            vals = [r["wm"][k] for r in rows]
            if all(v is not None for v in vals):
                means[f"wm/{k}"] = _mean_ci(vals)
        for k in ("wall_minutes", "wm_update_s"):
            vals = [r[k] for r in rows]
            if all(v is not None for v in vals):
                means[k] = _mean_ci(vals)
        out["arms"][name] = {"runs": rows, "means": means}
    ref_name, ref = next(iter(out["arms"].items()))
    out["reference"] = ref_name
    out["differences"] = {}
    for name, arm in list(out["arms"].items())[1:]:
        diffs = {}
        for k in arm["means"]:
            if k not in ref["means"]:
                continue
            a = np.asarray([_value(r, k) for r in ref["runs"]], dtype=np.float64)
            b = np.asarray([_value(r, k) for r in arm["runs"]], dtype=np.float64)
            d = screen.difference(b, a)  # arm - reference; no interval below 2 seeds an arm
            diffs[k] = [d["mean"], d["low"], d["high"]]
        out["differences"][name] = diffs
    if rule is not None:
        d = out["differences"][rule]["return_mean"]
        out["rule"] = {"arm": rule, "statement": f"no loss beyond seed noise: the 95% interval of the mean test return, "
                                                 f"{rule} - {ref_name}, reaches 0 or above (upper end >= 0)",
                       "difference": d, "holds": None if d[2] is None else bool(d[2] >= 0.0)}
    return out


def _value(row: dict, key: str):
    if key.startswith("wm/"):
        return row["wm"][key[3:]]
    return row[key]


def markdown(out: dict, title: str, command: str, note: str = "") -> str:
    lines = [f"# {title}", "", f"Every run's deterministic test evaluation (50 test scenarios) of its checkpoint at "
             f"**{out['step']:,} env steps**; world-model losses: the mean of `train/wm/*` over the log records of the "
             f"last {out['window']:,} env steps before it.", "", "Command:", "", "```bash", command, "```", "",
             "| arm | seed | precision | test return | arrivals | vehicle crashes | out of road | time-outs | "
             "route compl. | wall min to the step | wm update (s, median) | wm total / image / r_term / cont loss | run |",
             "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---|"]
    for name, arm in out["arms"].items():
        for r in arm["runs"]:
            f = lambda k: _f(r["wm"].get(k), "{:.3f}")
            wall, upd = _f(r["wall_minutes"]), _f(r["wm_update_s"], "{:.3f}")
            lines.append(f"| {name} | {r['seed']} | {r['precision'] or '—'} | {r['return_mean']:.1f} ± {r['return_std']:.1f} | "
                         f"{pct(r['success_rate'])} | {pct(r['end_crash_vehicle'])} | {pct(r['end_out_of_road'])} | "
                         f"{pct(r['end_time_out'])} | {pct(r['route_completion_mean'])} | {wall} | {upd} | "
                         f"{f('total_loss')} / {f('image_loss')} / {f('r_term_loss')} / {f('cont_loss')} | `{r['run']}` |")
    lines += ["", "Means over seeds (95% percentile bootstrap):", "",
              "| arm | n | test return | arrivals | vehicle crashes | wm total loss | wall min |", "|---|---:|---:|---:|---:|---:|---:|"]
    for name, arm in out["arms"].items():
        m = arm["means"]
        g = lambda k, s=1.0, fmt=".1f": "—" if k not in m else f"{s * m[k][0]:{fmt}} [{s * m[k][1]:{fmt}}, {s * m[k][2]:{fmt}}]"
        lines.append(f"| {name} | {len(arm['runs'])} | {g('return_mean')} | {g('success_rate', 100, '.0f')} | "
                     f"{g('end_crash_vehicle', 100, '.0f')} | {g('wm/total_loss', 1.0, '.3f')} | {g('wall_minutes')} |")
    lines += ["", f"Differences to `{out['reference']}` (95% bootstrap, seeds resampled per arm):", "",
              "| arm | test return | arrivals (pp) | vehicle crashes (pp) | wm total loss | wm image loss | wall min | wm update (s) |",
              "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, d in out["differences"].items():
        g = lambda k, s=1.0, fmt="+.1f": "—" if k not in d else screen.fmt_difference(*d[k], scale=s, fmt=fmt)
        lines.append(f"| {name} − {out['reference']} | {g('return_mean')} | {g('success_rate', 100, '+.0f')} | "
                     f"{g('end_crash_vehicle', 100, '+.0f')} | {g('wm/total_loss', 1.0, '+.3f')} | "
                     f"{g('wm/image_loss', 1.0, '+.3f')} | {g('wall_minutes')} | {g('wm_update_s', 1.0, '+.3f')} |")
    if "rule" in out:
        r = out["rule"]
        verdict = "undecided (1 seed an arm)" if r["holds"] is None else ("holds" if r["holds"] else "fails")
        lines += ["", f"**Rule** ({r['statement']}): {screen.fmt_difference(*r['difference'])} — **{verdict}**."]
    if note:
        lines += ["", note]
    return "\n".join(lines) + "\n"


def parse_arm(spec: str):
    if "=" not in spec:
        raise SystemExit(f"--arm {spec!r}: expected NAME=RUN_DIR[,RUN_DIR...]")
    name, dirs = spec.split("=", 1)
    return name, [Path(d) for d in dirs.split(",") if d]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--step", type=int, required=True, help="the checkpoint (env steps) every run is compared at")
    p.add_argument("--arm", action="append", required=True, help="NAME=RUN_DIR,RUN_DIR,... (first arm = reference)")
    p.add_argument("--rule", default=None, help="the arm whose parity with the first is the screen's rule")
    p.add_argument("--window", type=int, default=1500, help="env steps before --step whose wm losses are averaged")
    p.add_argument("--out", required=True, help="output path without extension")
    p.add_argument("--title", default="Checkpoint screen")
    p.add_argument("--command", default="(not recorded)")
    p.add_argument("--note", default="", help="markdown appended (machine, commit, caveats)")
    a = p.parse_args(argv)
    arms = dict(parse_arm(s) for s in a.arm)
    out = summarise(arms, a.step, a.window, a.rule)
    out["command"] = a.command
    base = Path(a.out)
    base.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(base.with_suffix(".json"), json.dumps(out, indent=1) + "\n")
    text = markdown(out, a.title, a.command, a.note)
    atomic_write_text(base.with_suffix(".md"), text)
    sys.stdout.write(text)


if __name__ == "__main__":
    main()
