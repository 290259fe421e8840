"""Learning benchmark (issues 4 and 12): train the `cpu` preset of Dreamer-SAC and of model-free SAC
for the same wall-clock budget on this machine, one run at a time (alone), then evaluate checkpoints
of every run on the 50 test scenarios.

    # issue 12's final measurement, 3 seeds x 2 algorithms x 60 min; two runs a session, then commit
    python benchmarks/learning.py --minutes 60 --seeds 0 1 2 --max-runs 2 --train-only \\
        --out benchmarks/results/learning_cpu/final
    # ... the same command again in the next sessions until it trains nothing; then evaluate + summarise
    python benchmarks/learning.py --minutes 60 --seeds 0 1 2 --skip-train --out benchmarks/results/learning_cpu/final

    python benchmarks/learning.py --minutes 40 --parallel  # the old single-seed runs, both algorithms at once

Runs: ``OUT/<algo>_s<seed>/`` with ``--seeds``; without it one run per algorithm in ``OUT/<algo>/``
(the config's seed 0: the layout of the earlier results). The order is seed by seed, the algorithms
of one seed next to each other. ``--set`` applies to every run, ``--set-algo ALGO:KEY=VALUE`` to one
algorithm's runs. The wall-clock budget ends every run (``train.total_steps`` is set out of reach).

Resumable across invocations: a run whose ``train_summary.json`` says it stopped at its wall budget
(or total steps) is skipped; a run cut off (its directory exists without that file) is trained again
from scratch with ``--overwrite`` (a wall-time budget cannot be resumed honestly); ``--max-runs N``
trains at most N runs now. Each trained run leaves ``OUT/<run>.train.json``: the command, the git
commit of this checkout (with a dirty flag), the load average at its start and end and every minute
in between, and (trained alone) the CPU seconds of its process tree, so "alone on the machine" can
be checked. A finished run trained with another ``--minutes`` is refused.

Evaluation (not with ``--train-only``) happens afterwards, in processes of its own, two at a time,
and is not counted in the wall time: checkpoints record the training wall time. At most
``--max-evals`` evenly spaced checkpoints per finished run are evaluated (the last always); ones
already evaluated are skipped. Then it writes

- ``OUT/learning.json``: per algorithm and seed every evaluated checkpoint (env steps, training wall
  time, updates, test metrics), the time per training phase, the training records; the means over
  seeds and the differences of the means (95% percentile bootstrap over seeds);
- ``OUT/summary.json`` in issue 12's format (``--summary PATH`` writes a copy): per algorithm
  ``minutes``, ``preset`` and per seed the LAST checkpoint's ``test_return_mean``, ``success_rate``,
  ``route_completion_mean`` and ``minutes_to_200`` (training wall minutes at the first evaluated
  checkpoint whose mean test return is >= 200, else null);
- ``OUT/summary.md`` (every seed, the means with intervals, ``<first algo> - <other>``) and
  ``OUT/learning.png`` (one line per seed).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import screen  # noqa: E402  (benchmarks/screen.py: minutes_to, diff_ci, issue_summary, plot)
from dreamer_sac.experiments.stats import bootstrap_ci  # noqa: E402
from dreamer_sac.utils.atomic import atomic_write_json, atomic_write_text, json_safe  # noqa: E402
from dreamer_sac.utils.rundir import RunDir  # noqa: E402

PHASES = ("sample", "world_model", "real_targets", "imagination", "encoder", "targets", "critic", "actor")
FINISHED = ("minutes", "total_steps")  # train_summary.json stop reasons of a run that ran to its end
THRESHOLD = screen.THRESHOLD  # issue 12: minutes to a mean test return of 200
POINT_KEYS = ("return_mean", "return_std", "success_rate", "crash_rate", "out_of_road_rate", "collision_per_km",
              "out_of_road_per_km", "avg_speed_kmh", "avg_distance_m", "route_completion_mean")
MEAN_KEYS = ("return_mean", "success_rate", "route_completion_mean")
STATE_FILE = "state.json"  # a checkpoint's JSON (dreamer_sac/training/checkpoint.py)
EVAL_LABEL = "test"  # `dreamer-sac eval CKPT --scenarios test --out DIR` writes DIR/eval_test.json


def cli(*args: str) -> list:
    return [sys.executable, "-m", "dreamer_sac.cli", *args]


# ------------------------------------------------------------------------------ the runs
@dataclass(frozen=True)
class Run:
    algo: str
    seed: int
    path: Path
    legacy: bool = False  # OUT/<algo> without --seed (the config's seed 0): the layout before --seeds

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def record(self) -> Path:
        """``OUT/<run>.train.json``: the training record (beside the run directory, committable)."""
        return self.path.parent / f"{self.name}.train.json"

    @property
    def log(self) -> Path:
        return self.path.parent / f"train_{self.name}.log"


def plan_runs(out: Path, algos: Sequence[str], seeds: Optional[Sequence[int]] = None) -> List[Run]:
    """The runs in training order: seed by seed, the algorithms of one seed side by side."""
    if seeds is None:
        return [Run(a, 0, out / a, legacy=True) for a in algos]
    return [Run(a, int(s), out / f"{a}_s{int(s)}") for s in seeds for a in algos]


def train_state(run_dir: Path) -> Tuple[str, str]:
    """``("done" | "cut" | "new", why)`` of a run directory."""
    summary = RunDir(run_dir).summary
    if summary.is_file():
        try:
            doc = json.loads(summary.read_text())
        except (OSError, ValueError) as e:
            return "cut", f"unreadable {summary.name} ({e})"
        reason = doc.get("stop_reason")
        if reason in FINISHED:
            c = doc.get("counters") or {}
            wall = c.get("wall_time")
            return "done", (f"finished ({reason}: {c.get('step')} env steps in "
                            f"{'?' if wall is None else f'{wall / 60:.1f}'} min)")
        return "cut", f"{summary.name} has stop_reason {reason!r}"
    if run_dir.exists():
        return "cut", f"cut off: {run_dir.name}/ exists without {summary.name}"
    return "new", "not started"


def training_plan(runs: Sequence[Run], max_runs: Optional[int] = None) -> List[Tuple[Run, str, str]]:
    """``(run, action, why)`` per run: ``skip`` (finished), ``restart`` (cut off: trained again from
    scratch with --overwrite), ``train`` (not started), ``later`` (beyond ``max_runs`` this time)."""
    plan, n = [], 0
    for run in runs:
        state, why = train_state(run.path)
        if state == "done":
            action = "skip"
        elif max_runs is not None and n >= max_runs:
            action = "later"
        else:
            action = "restart" if state == "cut" else "train"
            n += 1
        plan.append((run, action, why))
    return plan


def read_record(run: Run) -> Optional[dict]:
    try:
        return json.loads(run.record.read_text())
    except (OSError, ValueError):
        return None


def check_budgets(plan, minutes: float) -> None:
    """Refuse finished runs whose training record names another wall budget than ``minutes``."""
    for run, action, _ in plan:
        rec = read_record(run) if action == "skip" else None
        if rec is not None and rec.get("minutes") is not None and float(rec["minutes"]) != float(minutes):
            raise SystemExit(f"{run.path} was trained with --minutes {rec['minutes']}, this invocation asks for "
                             f"{minutes}: use another --out, or the same --minutes")


def train_command(run: Run, minutes: float, checkpoint_every: int, sets: Sequence[str]) -> list:
    args = ["train", "--algo", run.algo, "--preset", "cpu", "--out", str(run.path), "--minutes", str(minutes),
            "--no-progress", "--overwrite", "--set", "train.eval_every=0", "--set", "train.final_eval_episodes=0",
            "--set", f"train.checkpoint_every={checkpoint_every}", "--set", "train.keep_checkpoints=1000",
            # the wall-clock budget, not the preset's step count, ends every run
            "--set", "train.total_steps=10000000", "--set", "train.replay_capacity=100000"]
    if not run.legacy:
        args += ["--seed", str(run.seed)]
    for s in sets:
        args += ["--set", s]
    return cli(*args)


def parse_algo_sets(specs: Sequence[str], algos: Sequence[str]) -> Dict[str, List[str]]:
    """``["dreamer-sac:KEY=VALUE", ...]`` -> ``{"dreamer-sac": ["KEY=VALUE", ...], "sac": []}``."""
    out: Dict[str, List[str]] = {a: [] for a in algos}
    for spec in specs:
        algo, sep, kv = spec.partition(":")
        if not sep or "=" not in kv:
            raise SystemExit(f"--set-algo {spec!r}: expected ALGO:KEY=VALUE")
        if algo not in out:
            raise SystemExit(f"--set-algo {spec!r}: {algo!r} is not one of --algos {' '.join(algos)}")
        out[algo].append(kv)
    return out


# ------------------------------------------------------------------------------ training
def git_commit(root: Path = ROOT, exclude: Optional[Path] = None) -> dict:
    """``{"commit": HEAD, "dirty": bool, "dirty_files": [...]}`` of ``root`` (tracked files only;
    ``exclude``, the output folder, does not count: the benchmark itself writes there)."""
    spec = ["--", "."]
    if exclude is not None:
        try:
            spec.append(f":(exclude){Path(exclude).resolve().relative_to(Path(root).resolve())}")
        except ValueError:
            pass
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", *spec],
                                capture_output=True, text=True, check=True).stdout.splitlines()
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None, "dirty_files": []}
    return {"commit": head, "dirty": bool(status), "dirty_files": [s[3:] for s in status[:20]]}


def _now() -> str:
    return datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _load() -> List[float]:
    return [round(x, 2) for x in os.getloadavg()]


def train_batch(jobs: Sequence[Tuple[Run, list]], minutes: float, out: Path, sample_s: float = 60.0) -> List[dict]:
    """Start the ``(run, command)`` jobs together, wait for all, write each run's training record
    (``OUT/<run>.train.json``) and return the records. The load average is read at the start, at
    each job's end and every ``sample_s`` seconds; a job trained alone also gets the CPU seconds of
    its process tree (trainer + simulator worker). Killing the benchmark stops its jobs."""
    commit, machine = git_commit(ROOT, out), _machine()
    started, t0, load0 = _now(), time.time(), _load()
    usage0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    logs = [open(run.log, "w") for run, _ in jobs]
    procs = []
    ends: List[Optional[tuple]] = [None] * len(jobs)
    samples = []
    try:
        procs = [_start(cmd, log) for (_, cmd), log in zip(jobs, logs)]
        next_sample = t0 + sample_s
        while any(e is None for e in ends):
            for i, p in enumerate(procs):
                if ends[i] is None and p.poll() is not None:
                    ends[i] = (p.returncode, time.time(), _load(), _now())
            now = time.time()
            if now >= next_sample:
                samples.append([round(now - t0, 1), *_load()])
                next_sample += sample_s
            time.sleep(0.5)
    finally:
        _stop(procs, logs)
    usage1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (usage1.ru_utime - usage0.ru_utime) + (usage1.ru_stime - usage0.ru_stime) if len(jobs) == 1 else None
    records = []
    for (run, cmd), (code, t_end, load_end, ended) in zip(jobs, ends):
        seconds = t_end - t0
        rec = {"run": run.name, "algo": run.algo, "seed": run.seed, "minutes": minutes, "command": cmd,
               "returncode": code, "alone": len(jobs) == 1, "parallel_with": [r.name for r, _ in jobs if r is not run],
               "started": started, "ended": ended, "seconds": round(seconds, 1), "cores": os.cpu_count(),
               "load_start": load0, "load_end": load_end, "load_samples": samples,
               "cpu_seconds": None if cpu is None else round(cpu, 1),
               "cpu_per_wall": None if cpu is None else round(cpu / max(seconds, 1e-9), 2),
               "machine": machine, **commit}
        atomic_write_json(run.record, json_safe(rec))
        records.append(rec)
    return records


def _start(cmd: list, log) -> subprocess.Popen:
    """A command in a process group of its own, so that :func:`_stop` reaches its simulator worker too."""
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True)


def _stop(procs, logs) -> None:
    """Terminate the process groups still running (the benchmark was interrupted), close the logs."""
    for p in procs:
        if p.poll() is None:
            _signal_group(p, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            _signal_group(p, signal.SIGKILL)
            p.wait()
    for log in logs:
        log.close()


def _signal_group(p: subprocess.Popen, sig: int) -> None:
    try:
        os.killpg(p.pid, sig)
    except ProcessLookupError:
        pass


def train(plan, minutes: float, checkpoint_every: int, sets: Sequence[str], algo_sets: Dict[str, List[str]],
          parallel: bool, out: Path) -> float:
    """Train the plan's ``train``/``restart`` runs, one at a time (or all at once with ``parallel``);
    returns the seconds spent. Stops at the first failed run."""
    todo = [(run, train_command(run, minutes, checkpoint_every, [*sets, *algo_sets.get(run.algo, [])]))
            for run, action, _ in plan if action in ("train", "restart")]
    batches = ([todo] if parallel else [[job] for job in todo]) if todo else []
    t0 = time.time()
    for batch in batches:
        names = ", ".join(r.name for r, _ in batch)
        print(f"[learning] {_now()} training {names} ({minutes:g} min; load average {_load()})", flush=True)
        for rec, (run, cmd) in zip(train_batch(batch, minutes, out), batch):
            print(f"[learning] {run.name}: exit {rec['returncode']} after {rec['seconds'] / 60:.1f} min; load average "
                  f"{rec['load_start']} -> {rec['load_end']}; cpu/wall {rec['cpu_per_wall']}", flush=True)
            if rec["returncode"] != 0:
                raise SystemExit(f"command failed ({rec['returncode']}): {' '.join(cmd)}; see {run.log}")
    return time.time() - t0


# ------------------------------------------------------------------------------ evaluation
def checkpoints(run_dir: Path) -> List[Path]:
    """The run's complete checkpoint directories, by step."""
    return sorted(p for p in RunDir(run_dir).checkpoints.glob("ckpt_*") if (p / STATE_FILE).is_file())


def chosen_checkpoints(run_dir: Path, max_evals: int) -> List[Path]:
    return _spaced(checkpoints(run_dir), max_evals)


def eval_target(run_dir: Path, ckpt: Path) -> Path:
    return run_dir / "evals" / ckpt.name


def eval_file(run_dir: Path, ckpt: Path) -> Path:
    return RunDir(eval_target(run_dir, ckpt)).eval_json(EVAL_LABEL)


def evaluation_jobs(runs: Sequence[Run], max_evals: int, episodes: int) -> List[Tuple[list, Path]]:
    """``(command, output dir)`` for every chosen checkpoint of ``runs`` not evaluated yet."""
    jobs = []
    for run in runs:
        for ckpt in chosen_checkpoints(run.path, max_evals):
            if not eval_file(run.path, ckpt).exists():
                jobs.append((cli("eval", str(ckpt), "--scenarios", EVAL_LABEL, "--episodes", str(episodes),
                                 "--out", str(eval_target(run.path, ckpt))), eval_target(run.path, ckpt)))
    return jobs


def evaluate(jobs: Sequence[Tuple[list, Path]], at_once: int = 2) -> None:
    for i in range(0, len(jobs), at_once):
        batch = jobs[i:i + at_once]
        for _, target in batch:
            target.mkdir(parents=True, exist_ok=True)
        logs = [open(t / "eval.log", "w") for _, t in batch]
        procs = []
        try:
            procs = [_start(c, log) for (c, _), log in zip(batch, logs)]
            codes = [p.wait() for p in procs]
        finally:
            _stop(procs, logs)
        for code, (cmd, target) in zip(codes, batch):
            if code != 0:
                raise SystemExit(f"command failed ({code}): {' '.join(cmd)}; see {target / 'eval.log'}")


# ------------------------------------------------------------------------------ results
def phase_times(run_dir: Path) -> dict:
    """Mean seconds per training iteration of each phase, and env/act seconds per env step."""
    from dreamer_sac.training.logger import read_metrics

    if not RunDir(run_dir).metrics.is_file():
        return {}
    sums, counts = {}, {}
    for rec in read_metrics(RunDir(run_dir).metrics):
        for k, v in rec.items():
            if k.startswith("train/time/") and v is not None:
                name = k[len("train/time/"):]
                sums[name] = sums.get(name, 0.0) + v
                counts[name] = counts.get(name, 0) + 1
    return {k: sums[k] / counts[k] for k in sums}


def checkpoint_point(run_dir: Path, ckpt: Path) -> Optional[dict]:
    """The checkpoint's counters and its evaluation on the test scenarios; None if not evaluated."""
    path = eval_file(run_dir, ckpt)
    if not path.is_file():
        return None
    counters = _find_counters(json.loads((ckpt / STATE_FILE).read_text()))
    ev = json.loads(path.read_text())
    wall = counters.get("wall_time")
    return {"checkpoint": ckpt.name, "step": ev["step"], "wall_time_s": wall,
            "minutes": None if wall is None else wall / 60.0, "updates": counters.get("updates"),
            "episodes": ev["summary"].get("episodes"), **{k: ev["summary"].get(k) for k in POINT_KEYS}}


def collect_run(run: Run, max_evals: int) -> dict:
    """One run's entry of learning.json: its evaluated checkpoints, the last one's evaluation
    (``final``; None until the last checkpoint is evaluated) and minutes to 200."""
    state, why = train_state(run.path)
    chosen = chosen_checkpoints(run.path, max_evals) if state == "done" else []
    points = [p for p in (checkpoint_point(run.path, c) for c in chosen) if p is not None]
    final = points[-1] if points and chosen and points[-1]["checkpoint"] == chosen[-1].name else None
    try:
        cfg = json.loads(RunDir(run.path).config.read_text())
    except (OSError, ValueError):
        cfg = {}
    return {"run": run.name, "seed": run.seed, "preset": cfg.get("preset"), "state": state, "state_why": why,
            "checkpoints": len(checkpoints(run.path)), "evaluated": len(points), "to_evaluate": len(chosen),
            "points": points, "final": final, "minutes_to_200": screen.minutes_to(points, THRESHOLD),
            "time_per_phase_s": phase_times(run.path), "training": read_record(run)}


def _values(seeds: dict, key: str, only=None) -> Tuple[List[str], np.ndarray]:
    names = [s for s, e in seeds.items() if e["final"] is not None and e["final"].get(key) is not None
             and (only is None or s in only)]
    return names, np.array([seeds[s]["final"][key] for s in names], dtype=float)


def means(algos: dict) -> dict:
    """Per algorithm and metric: the mean over seeds of the last checkpoint's value, a 95% bootstrap interval."""
    out = {}
    for algo, data in algos.items():
        out[algo] = {}
        for key in MEAN_KEYS:
            names, vals = _values(data["seeds"], key)
            if len(vals):
                mean, low, high = bootstrap_ci(vals)
                out[algo][key] = {"mean": mean, "low": low, "high": high, "n": len(vals), "seeds": names}
    return out


def differences(algos: dict) -> dict:
    """``"<first> - <other>"``: the difference of the means over the seeds present on both sides,
    with screen.diff_ci's bootstrap interval (seeds resampled per algorithm)."""
    names = list(algos)
    out = {}
    for other in names[1:]:
        ref_seeds, other_seeds = algos[names[0]]["seeds"], algos[other]["seeds"]
        d = {}
        for key in MEAN_KEYS:
            common = set(_values(ref_seeds, key)[0]) & set(_values(other_seeds, key)[0])
            if not common:
                continue
            seeds_r, b = _values(ref_seeds, key, common)
            seeds_o, a = _values(other_seeds, key, common)
            mean, low, high = screen.diff_ci(a, b)
            d[key] = {"mean": mean, "low": low, "high": high, "n": len(common), "seeds": sorted(common, key=int)}
        if d:
            out[f"{names[0]} - {other}"] = d
    return out


def collect(runs: Sequence[Run], max_evals: int) -> dict:
    algos: Dict[str, dict] = {}
    for run in runs:
        algos.setdefault(run.algo, {"seeds": {}})["seeds"][str(run.seed)] = collect_run(run, max_evals)
    return {"algos": algos, "means": means(algos), "differences": differences(algos)}


def screen_view(result: dict) -> dict:
    """``result`` in the shape benchmarks/screen.py's issue_summary and plot read: trained runs only."""
    arms = {}
    for algo, data in result["algos"].items():
        seeds = {s: {**e, "evals": e["points"]} for s, e in data["seeds"].items() if e["state"] == "done"}
        if seeds:
            arms[algo] = {"seeds": seeds}
    return {"arms": arms}


def summary_json(result: dict, minutes: float) -> dict:
    """issue 12's summary.json (screen.issue_summary over the trained runs)."""
    return screen.issue_summary(screen_view(result), minutes)


def _f(x, fmt="{:.1f}", none="—"):
    return none if x is None else fmt.format(x)


def _pct(x, none="—"):
    return none if x is None else f"{100 * x:.0f}%"


def summary_markdown(result: dict) -> str:
    minutes = result["minutes"]
    lines = [f"# Learning benchmark: `cpu` preset, {minutes:g} minutes of training wall time per run", "",
             f"Machine: {result['machine']}. Deterministic policy on the {result['episodes']} test scenarios; "
             f"the last checkpoint of each run (at its wall budget) gives its numbers; minutes to {THRESHOLD:g}: training wall "
             f"time of the first evaluated checkpoint reaching it (at most {result['max_evals']} evenly spaced checkpoints "
             f"evaluated per run). Evaluation is not counted in the wall time.", "",
             "| algo | seed | env steps | updates | wall min | test return | success | crash | route completion | "
             f"min to {THRESHOLD:g} | trained | load avg (1 min): start → end (median each minute) | cpu/wall | commit |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---|---:|---|"]
    commits = set()
    for algo, data in result["algos"].items():
        for seed, e in data["seeds"].items():
            rec, f = e["training"] or {}, e["final"]
            commit = (rec["commit"][:7] + ("+dirty" if rec.get("dirty") else "")) if rec.get("commit") else "—"
            if rec.get("commit"):
                commits.add(commit)
            trained = ("alone" if rec.get("alone") else "in parallel") if rec else "(no record)"
            load = (f"{rec['load_start'][0]:.2f} → {rec['load_end'][0]:.2f}" if rec.get("load_start") and rec.get("load_end")
                    else "—")
            if rec.get("load_samples"):
                load += f" ({np.median([x[1] for x in rec['load_samples']]):.2f})"
            if f is None:
                status = (e["state_why"] if e["state"] != "done"
                          else f"evaluated {e['evaluated']} of {e['to_evaluate']} checkpoints, not the last")
                lines.append(f"| {algo} | {seed} | | | | ({status}) | | | | | {trained} | {load} | "
                             f"{_f(rec.get('cpu_per_wall'), '{:.2f}')} | {commit} |")
                continue
            lines.append(f"| {algo} | {seed} | {f['step']:,} | {_f(f['updates'], '{:,}')} | {_f(f['minutes'])} | "
                         f"{f['return_mean']:.1f} ± {_f(f['return_std'])} | {_pct(f['success_rate'])} | "
                         f"{_pct(f.get('crash_rate'))} | {_pct(f['route_completion_mean'])} | "
                         f"{_f(e['minutes_to_200'])} | {trained} | {load} | {_f(rec.get('cpu_per_wall'), '{:.2f}')} | {commit} |")
    lines += ["", "## Mean over seeds (95% percentile-bootstrap interval over seeds)", "",
              "| algo | seeds | test return | success | route completion | reached 200 |", "|---|---:|---:|---:|---:|---:|"]
    for algo, m in result["means"].items():
        if not m:
            lines.append(f"| {algo} | 0 | | | | |")
            continue
        r, s, c = m["return_mean"], m["success_rate"], m["route_completion_mean"]
        seeds = result["algos"][algo]["seeds"]
        reached = sum(seeds[k]["minutes_to_200"] is not None for k in r["seeds"])
        lines.append(f"| {algo} | {r['n']} | **{r['mean']:.1f}** [{r['low']:.1f}, {r['high']:.1f}] | "
                     f"{100 * s['mean']:.0f}% [{100 * s['low']:.0f}, {100 * s['high']:.0f}] | "
                     f"{100 * c['mean']:.0f}% [{100 * c['low']:.0f}, {100 * c['high']:.0f}] | {reached} of {r['n']} |")
    first = next(iter(result["means"]), None)
    if first and result["means"][first]:
        r, s = result["means"][first]["return_mean"], result["means"][first]["success_rate"]
        lines += ["", f"Issue 12's targets for {first} (mean over seeds): test return >= 275: "
                  f"{'met' if r['mean'] >= 275 else 'missed'} ({r['mean']:.1f}, n={r['n']}); arrivals >= 50%: "
                  f"{'met' if s['mean'] >= 0.5 else 'missed'} ({100 * s['mean']:.0f}%)."]
    if result["differences"]:
        lines += ["", "## Differences of the means (seeds on both sides; bootstrap 95% interval, seeds resampled "
                  "per algorithm)", "", "| comparison | seeds | test return | success | route completion |",
                  "|---|---|---:|---:|---:|"]
        for name, d in result["differences"].items():
            r = d["return_mean"]
            cells = [f"{r['mean']:+.1f} [{r['low']:+.1f}, {r['high']:+.1f}]"]
            for key in ("success_rate", "route_completion_mean"):
                x = d.get(key)
                cells.append("—" if x is None else
                             f"{100 * x['mean']:+.0f} [{100 * x['low']:+.0f}, {100 * x['high']:+.0f}] pp")
            lines.append(f"| {name} | {', '.join(r['seeds'])} | " + " | ".join(cells) + " |")
    lines += ["", "## Every evaluated checkpoint (env steps: test return / success at training wall minutes)", "",
              "| algo | seed | checkpoints |", "|---|---:|---|"]
    for algo, data in result["algos"].items():
        for seed, e in data["seeds"].items():
            cells = "; ".join(f"{p['step']:,}: {p['return_mean']:.1f} / {_pct(p['success_rate'])} at "
                              f"{_f(p['minutes'])} min" for p in e["points"])
            lines.append(f"| {algo} | {seed} | {cells or '—'} |")
    notes = []
    if len(commits) > 1:
        notes.append(f"the runs were trained at different commits ({', '.join(sorted(commits))})")
    if any(c.endswith("+dirty") for c in commits):
        notes.append("some runs were trained from a checkout with uncommitted changes (see learning.json, dirty_files)")
    if any((e["training"] or {}).get("alone") is False for d in result["algos"].values() for e in d["seeds"].values()):
        notes.append("some runs were trained in parallel with others (`--parallel`): their wall times are not 'alone'")
    lines += ["", "Plot: [learning.png](learning.png); data: [learning.json](learning.json), "
              "[summary.json](summary.json). A run trained alone uses about "
              "2 cores (trainer + simulator worker): a load average well above its cpu/wall means something else ran "
              "(the start value also holds the decay of the previous run's load)."]
    if notes:
        lines += ["", "**Caveats:** " + "; ".join(notes) + "."]
    return "\n".join(lines) + "\n"


def write_results(result: dict, out: Path, summary_copy: Optional[Path] = None) -> None:
    atomic_write_json(out / "learning.json", json_safe(result))
    summary = json_safe(summary_json(result, result["minutes"]))
    atomic_write_json(out / "summary.json", summary)
    if summary_copy is not None:
        atomic_write_json(summary_copy, summary)
    atomic_write_text(out / "summary.md", summary_markdown(result))
    screen.plot(screen_view(result), out / "learning.png", wall_label="training wall minutes (evaluation not counted)",
                title=f"cpu preset, {result['minutes']:g} min per run, {result['machine']}")


def _spaced(items: list, k: int) -> list:
    """At most k evenly spaced items, always including the last."""
    if len(items) <= k:
        return items
    idx = sorted({round(i * (len(items) - 1) / (k - 1)) for i in range(k)}) if k > 1 else [len(items) - 1]
    return [items[i] for i in idx]


def _find_counters(state: dict) -> dict:
    """The trainer's counters inside a checkpoint's state.json (format of training/checkpoint.py)."""
    stack = [state]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            if "counters" in node and isinstance(node["counters"], dict) and "wall_time" in node["counters"]:
                return node["counters"]
            stack.extend(node.values())
        elif isinstance(node, list):
            stack.extend(node)
    return {}


def _machine() -> str:
    from dreamer_sac.utils.machine import machine_description

    return machine_description()


def take_lock(out: Path) -> Path:
    """``OUT/learning.lock`` with this process's id: a second invocation on the same OUT (which would
    take the first one's running run for a cut-off one and overwrite it) is refused; a lock left by
    a process that no longer exists is taken over."""
    lock = out / "learning.lock"
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                pid = int(lock.read_text().split()[0])
            except (OSError, ValueError, IndexError):
                pid = None
            if pid is not None and _alive(pid):
                raise SystemExit(f"{lock}: another learning.py (pid {pid}) works on {out}; wait for it to end")
            lock.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            f.write(f"{os.getpid()} {_now()}\n")
        return lock


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ------------------------------------------------------------------------------ command line
def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=60.0, help="training wall-clock budget per run")
    p.add_argument("--algos", nargs="+", default=["dreamer-sac", "sac"], help="the first is the reference of the differences")
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="seeds; runs in OUT/<algo>_s<seed> (default: seed 0 in OUT/<algo>, the earlier layout)")
    p.add_argument("--episodes", type=int, default=50, help="test episodes per checkpoint")
    p.add_argument("--checkpoint-every", type=int, default=1500, help="env steps between checkpoints")
    p.add_argument("--parallel", action="store_true", help="train the runs at the same time (default: one at a time)")
    p.add_argument("--max-runs", type=int, default=None, help="train at most this many runs in this invocation")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "learning_cpu"))
    p.add_argument("--set", action="append", default=[], help="extra config override for every run")
    p.add_argument("--set-algo", action="append", default=[], metavar="ALGO:KEY=VALUE",
                   help="extra config override for one algorithm's runs (repeatable)")
    p.add_argument("--skip-train", action="store_true", help="train nothing: only evaluate and summarise")
    p.add_argument("--train-only", action="store_true", help="train, then stop (no evaluation, no summary files)")
    p.add_argument("--dry-run", action="store_true", help="print what would be trained, skipped or restarted")
    p.add_argument("--max-evals", type=int, default=4, help="evaluate at most this many checkpoints per run "
                   "(evenly spaced, the last one always included)")
    p.add_argument("--summary", default=None, help="also write summary.json here")
    args = p.parse_args(argv)
    if args.skip_train and args.train_only:
        raise SystemExit("--skip-train and --train-only together do nothing")
    if args.seeds is not None and len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"--seeds {args.seeds}: a seed twice")
    algo_sets = parse_algo_sets(args.set_algo, args.algos)
    out = Path(args.out)
    runs = plan_runs(out, args.algos, args.seeds)
    if args.dry_run:
        _print_plan(args, runs)
        return
    out.mkdir(parents=True, exist_ok=True)
    # a session ending with SIGTERM stops the training it started (the next session trains alone)
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    lock = take_lock(out)
    try:
        run_and_summarise(args, out, runs, _print_plan(args, runs), algo_sets)
    finally:
        lock.unlink(missing_ok=True)


def _print_plan(args, runs: List[Run]):
    plan = training_plan(runs, 0 if args.skip_train else args.max_runs)
    check_budgets(plan, args.minutes)
    for run, action, why in plan:
        print(f"[learning] {run.name}: {action} ({why})", flush=True)
    return plan


def run_and_summarise(args, out: Path, runs: List[Run], plan, algo_sets: Dict[str, List[str]]) -> None:
    train_s = train(plan, args.minutes, args.checkpoint_every, args.set, algo_sets, args.parallel, out)
    if args.train_only:
        for run, action, why in training_plan(runs):
            print(f"[learning] {run.name}: {why if action == 'skip' else f'to train ({why})'}", flush=True)
        return
    done = [r for r in runs if train_state(r.path)[0] == "done"]
    jobs = evaluation_jobs(done, args.max_evals, args.episodes)
    print(f"[learning] {_now()} evaluating {len(jobs)} checkpoints of {len(done)} finished runs", flush=True)
    evaluate(jobs)
    result = {"minutes": args.minutes, "preset": "cpu", "episodes": args.episodes, "max_evals": args.max_evals,
              "seeds": args.seeds, "sets": args.set, "algo_sets": algo_sets, "parallel": args.parallel,
              "train_seconds_this_invocation": train_s, "machine": _machine(), "written": _now(),
              "code": git_commit(ROOT, out), **collect(runs, args.max_evals)}
    write_results(result, out, Path(args.summary) if args.summary else None)
    print((out / "summary.md").read_text())


if __name__ == "__main__":
    os.chdir(ROOT)
    main()
