"""Learning benchmark (issues 4 and 12): train the `cpu` preset of Dreamer-SAC and of model-free SAC
for the same wall-clock budget on this machine, one run at a time (alone), and evaluate each run's
checkpoints on the 50 test scenarios right after its training (before the next one starts).

    # issue 12's final measurement, 3 seeds x 2 algorithms x 60 min; two runs a session, then commit
    # the small files (lab/README.md); the same command every session
    python benchmarks/learning.py --minutes 60 --seeds 0 1 2 --algos dreamer-sac sac --max-runs 2 \\
        --out lab/cpu-preset-learning/final_276d1e1 --summary benchmarks/results/learning_cpu/summary.json

    # a new Dreamer-SAC against the SAC runs of the measurement above (SAC's code unchanged)
    python benchmarks/learning.py --minutes 60 --seeds 0 1 2 --algos dreamer-sac sac --max-runs 1 \
        --reference sac=lab/cpu-preset-learning/final_276d1e1 --out lab/QUESTION/final_<commit>

    # a screen of one change to Dreamer-SAC against an earlier measurement of the same algorithm:
    # the arm `dreamer-sac@base` is read from DIR's dreamer-sac_s<seed> runs (labelled, never trained)
    python benchmarks/learning.py --minutes 60 --seeds 0 1 2 --algos dreamer-sac dreamer-sac@base --max-runs 2 \
        --set env.random_start=0.25 --reference dreamer-sac@base=lab/cpu-preset-learning/final_sac_91f16e1 \
        --out lab/QUESTION/final_rs025_<commit>

    python benchmarks/learning.py --minutes 40 --parallel  # the old single-seed runs, both algorithms at once

Runs: ``OUT/<algo>_s<seed>/`` with ``--seeds``; without it one run per algorithm in ``OUT/<algo>/``
(the config's seed 0: the layout of the earlier results). The order is seed by seed, the algorithms
of one seed next to each other. ``--set`` applies to every run, ``--set-algo ALGO:KEY=VALUE`` to one
algorithm's runs (not to a ``--reference`` arm, which never trains here: that is an error). The
wall-clock budget ends every run (``train.total_steps`` is set out of reach).

Per run two small files beside its (git-ignored) directory are what survives a session:
``OUT/<run>.train.json``, the training record (the command, the git commit of this checkout with a
dirty flag, the load average at its start and end and every minute in between, and, trained alone,
the CPU seconds of its process tree, so "alone on the machine" can be checked), and
``OUT/<run>.evals.json``, its evaluated checkpoints (env steps, training wall time, updates, the
test metrics), the trainer's stop reason, the time per training phase and how long the evaluation
took. Every summary is built from these files alone, so a fresh clone with only the committed files
of earlier sessions trains the remaining runs and writes the complete summary.

Resumable across invocations, one at a time per OUT (a lock):

- ``skip``: the run's ``.train.json`` and ``.evals.json`` show it finished (stopped at its wall
  budget or total steps) and its last checkpoint evaluated; its directory may be missing. A run
  trained with another ``--minutes`` (or evaluated on another ``--episodes``) is refused.
- ``evaluate``: its directory finished training but ``.evals.json`` is missing or incomplete (e.g.
  trained with ``--train-only``): evaluated before anything is trained; not counted in ``--max-runs``.
- ``restart``: cut off (directory without ``train_summary.json``): trained again from scratch with
  ``--overwrite`` (a wall-time budget cannot be resumed honestly). ``train``: not started (no
  directory, whatever files it has). ``later``: beyond ``--max-runs N`` (at most N trainings now).

Evaluation (not with ``--train-only``) runs in processes of its own, two at a time, after each
training and never beside one; it is not counted in the wall time: checkpoints record the training
wall time. At most ``--max-evals`` evenly spaced checkpoints per run are evaluated (the last
always); ones already evaluated (``RUN/evals/``) are skipped. After each run's evaluation (and at
the end) it rewrites, from the per-run files of every run so far (partial summaries name the runs
still missing):

- ``OUT/learning.json``: per algorithm and seed every evaluated checkpoint (env steps, training wall
  time, updates, test metrics), the time per training phase, the training records; the means over
  seeds and the differences of the means (95% percentile bootstrap over seeds); ``missing``;
- ``OUT/summary.json`` in issue 12's format (``--summary PATH`` writes a copy): per algorithm
  ``minutes``, ``preset`` and per evaluated seed the LAST checkpoint's ``test_return_mean``,
  ``success_rate``, ``route_completion_mean`` and ``minutes_to_200`` (training wall minutes at the
  first evaluated checkpoint whose mean test return is >= 200, else null);
- ``OUT/summary.md`` (every seed, the means with intervals, ``<first algo> - <other>``) and
  ``OUT/learning.png`` (one line per seed).

``--train-only`` trains and stops (no evaluation, no summaries: the run directories must then
survive until a later ``--skip-train``, which evaluates and summarises without training).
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
from typing import Callable, Collection, Dict, List, Optional, Sequence, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import screen  # noqa: E402  (benchmarks/screen.py: minutes_to, difference, issue_summary, plot)
from dreamer_sac.utils.atomic import atomic_write_json, atomic_write_text, json_safe  # noqa: E402
from dreamer_sac.utils.rundir import RunDir  # noqa: E402

PHASES = ("sample", "world_model", "real_targets", "imagination", "encoder", "targets", "critic", "actor")
FINISHED = ("minutes", "total_steps")  # train_summary.json stop reasons of a run that ran to its end
THRESHOLD = screen.THRESHOLD  # issue 12: minutes to a mean test return of 200
POINT_KEYS = ("return_mean", "return_std", "success_rate", "crash_rate", "out_of_road_rate", "collision_per_km",
              "out_of_road_per_km", "avg_speed_kmh", "avg_distance_m", "route_completion_mean")
MEAN_KEYS = ("return_mean", "success_rate", "route_completion_mean")
STATE_FILE = "state.json"  # a checkpoint's JSON (dreamer_sac/training/checkpoint.py)
EVAL_THREADS = 1  # torch threads per evaluation process (two run at once, each with a simulator worker)
LABEL_SEP = "@"  # --algos dreamer-sac dreamer-sac@base --reference dreamer-sac@base=DIR: the same algorithm twice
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
    reference: bool = False  # --reference: read from another measurement's files, never trained or evaluated here

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def label(self) -> str:
        """What the summaries call the run: ``<algo>_s<seed>`` (``<algo>`` in the legacy layout), its
        directory's name except for a labelled reference arm (``dreamer-sac@base_s0`` in ``dreamer-sac_s0``)."""
        return self.algo if self.legacy else f"{self.algo}_s{self.seed}"

    @property
    def record(self) -> Path:
        """``OUT/<run>.train.json``: the training record (beside the run directory, committable)."""
        return self.path.parent / f"{self.name}.train.json"

    @property
    def evals(self) -> Path:
        """``OUT/<run>.evals.json``: its evaluated checkpoints (beside the run directory, committable)."""
        return self.path.parent / f"{self.name}.evals.json"

    @property
    def log(self) -> Path:
        return self.path.parent / f"train_{self.name}.log"


def plan_runs(out: Path, algos: Sequence[str], seeds: Optional[Sequence[int]] = None,
              reference: Optional[Dict[str, Path]] = None) -> List[Run]:
    """The runs in training order: seed by seed, the algorithms of one seed side by side. The runs of
    an algorithm in ``reference`` (``{algo: DIR}``) are DIR's, with the same names."""
    reference = reference or {}

    def where(a: str) -> Path:
        return Path(reference[a]) if a in reference else out

    def base(a: str) -> str:  # a labelled reference arm's runs have the algorithm's own directory names
        return a.partition(LABEL_SEP)[0]

    if seeds is None:
        return [Run(a, 0, where(a) / base(a), legacy=True, reference=a in reference) for a in algos]
    return [Run(a, int(s), where(a) / f"{base(a)}_s{int(s)}", reference=a in reference) for s in seeds for a in algos]


def parse_reference(specs: Sequence[str], algos: Sequence[str], out: Path) -> Dict[str, Path]:
    """``["sac=DIR", ...]`` -> ``{"sac": Path(DIR)}``: the algorithm must be one of ``algos``, DIR an
    existing folder other than ``out``, each algorithm named once.

    ``ALGO@LABEL=DIR`` (named so in ``algos`` too) reads ALGO's runs of DIR as an arm of their own, so
    a changed configuration of one algorithm is compared with an earlier measurement of the same
    algorithm (``--algos dreamer-sac dreamer-sac@base --set ... --reference dreamer-sac@base=DIR``:
    the differences are ``dreamer-sac - dreamer-sac@base``). Every labelled arm must be a reference:
    there is no such algorithm to train."""
    ref: Dict[str, Path] = {}
    for spec in specs:
        algo, sep, folder = spec.partition("=")
        if not sep or not folder:
            raise SystemExit(f"--reference {spec!r}: expected ALGO=DIR, e.g. sac=lab/cpu-preset-learning/final_276d1e1")
        if algo not in algos:
            raise SystemExit(f"--reference {spec!r}: {algo!r} is not one of --algos {' '.join(algos)}")
        if algo in ref:
            raise SystemExit(f"--reference {spec!r}: {algo} is named twice")
        path = Path(folder)
        if not path.is_dir():
            raise SystemExit(f"--reference {spec!r}: {folder} is not a folder")
        if path.resolve() == out.resolve():
            raise SystemExit(f"--reference {spec!r}: {folder} is --out itself")
        ref[algo] = path
    for algo in algos:
        base, sep, label = algo.partition(LABEL_SEP)
        if sep and (not base or not label or LABEL_SEP in label):
            raise SystemExit(f"--algos {algo!r}: a labelled arm is ALGO{LABEL_SEP}LABEL, e.g. dreamer-sac{LABEL_SEP}base")
        if sep and algo not in ref:
            raise SystemExit(f"--algos {algo!r}: a labelled arm is read from earlier runs, never trained; "
                             f"give --reference {algo}=DIR")
    return ref


def _finished_why(reason, counters: dict) -> str:
    wall = counters.get("wall_time")
    return f"{reason}: {counters.get('step')} env steps in {'?' if wall is None else f'{wall / 60:.1f}'} min"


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
            return "done", f"finished ({_finished_why(reason, doc.get('counters') or {})})"
        return "cut", f"{summary.name} has stop_reason {reason!r}"
    if run_dir.exists():
        return "cut", f"cut off: {run_dir.name}/ exists without {summary.name}"
    return "new", "not started"


def _read_json(path: Path) -> Optional[dict]:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def read_record(run: Run) -> Optional[dict]:
    return _read_json(run.record)


def read_evals(run: Run) -> Optional[dict]:
    return _read_json(run.evals)


def files_state(run: Run) -> Tuple[bool, str]:
    """``(finished, why)`` from the run's committable files alone (its directory is not looked at):
    finished when ``.evals.json`` says the training stopped at its budget and the last checkpoint
    was evaluated, and a successful ``.train.json`` is beside it."""
    ev, rec = read_evals(run), read_record(run)
    if ev is None:
        return False, f"no {run.evals.name}" if not run.evals.exists() else f"unreadable {run.evals.name}"
    reason = ev.get("stop_reason")
    if reason not in FINISHED:
        return False, f"{run.evals.name} has stop_reason {reason!r}"
    if not ev.get("complete"):
        return False, (f"{run.evals.name}: {len(ev.get('points') or [])} of {len(ev.get('chosen') or [])} "
                       "checkpoints evaluated, not the last")
    if rec is None:
        return False, f"{run.evals.name} without {run.record.name}"
    if rec.get("returncode") not in (0, None):
        return False, f"{run.record.name} has returncode {rec.get('returncode')}"
    return True, (f"finished ({_finished_why(reason, ev.get('counters') or {})}; "
                  f"{len(ev.get('points') or [])} checkpoints evaluated)")


def training_plan(runs: Sequence[Run], max_runs: Optional[int] = None) -> List[Tuple[Run, str, str]]:
    """``(run, action, why)`` per run: ``skip`` (finished and evaluated, by its files), ``evaluate``
    (its directory finished training, its evaluation is missing or incomplete), ``restart`` (cut off:
    trained again from scratch with --overwrite), ``train`` (not started: no directory), ``later``
    (beyond ``max_runs`` trainings this time), ``missing`` (a ``--reference`` run that is not
    finished in its folder: it stays out of the summaries' means)."""
    plan, n = [], 0
    for run in runs:
        finished, files_why = files_state(run)
        if run.reference:  # another measurement's run: used as it is, never trained or evaluated here
            plan.append((run, "skip", f"reference in {run.path.parent}: {files_why}") if finished else
                        (run, "missing", f"reference in {run.path.parent}: {files_why}"))
            continue
        if finished:
            plan.append((run, "skip", files_why))
            continue
        state, why = train_state(run.path)
        if state == "done":
            action, why = "evaluate", f"{why}; {files_why}"
        else:
            if state == "new" and (run.evals.exists() or run.record.exists()):
                why = f"{why} ({files_why})"
            if max_runs is not None and n >= max_runs:
                action = "later"
            else:
                action = "restart" if state == "cut" else "train"
                n += 1
        plan.append((run, action, why))
    return plan


def check_budgets(plan, minutes: float, episodes: Optional[int] = None) -> None:
    """Refuse finished runs whose training record names another wall budget than ``minutes``, or
    whose evaluations used another number of test episodes than ``episodes``."""
    for run, action, _ in plan:
        if action not in ("skip", "evaluate"):
            continue
        rec = read_record(run)
        if rec is not None and rec.get("minutes") is not None and float(rec["minutes"]) != float(minutes):
            raise SystemExit(f"{run.path} was trained with --minutes {rec['minutes']}, this invocation asks for "
                             f"{minutes}: use another --out, or the same --minutes")
        ev = read_evals(run) if action == "skip" else None
        if (ev is not None and episodes is not None and ev.get("episodes") is not None
                and int(ev["episodes"]) != int(episodes)):
            raise SystemExit(f"{run.evals} was evaluated with --episodes {ev['episodes']}, this invocation asks for "
                             f"{episodes}: use another --out, or the same --episodes")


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


def parse_algo_sets(specs: Sequence[str], algos: Sequence[str],
                    reference: Collection[str] = ()) -> Dict[str, List[str]]:
    """``["dreamer-sac:KEY=VALUE", ...]`` -> ``{"dreamer-sac": ["KEY=VALUE", ...], "sac": []}``.
    An arm in ``reference`` is never trained here, so a setting for it is refused, not ignored."""
    out: Dict[str, List[str]] = {a: [] for a in algos}
    for spec in specs:
        algo, sep, kv = spec.partition(":")
        if not sep or "=" not in kv:
            raise SystemExit(f"--set-algo {spec!r}: expected ALGO:KEY=VALUE")
        if algo not in out:
            raise SystemExit(f"--set-algo {spec!r}: {algo!r} is not one of --algos {' '.join(algos)}")
        if algo in reference:
            raise SystemExit(f"--set-algo {spec!r}: {algo} is a --reference arm, read from another "
                             "measurement's files and never trained here, so the setting would have no effect")
        out[algo].append(kv)
    return out


# ------------------------------------------------------------------------------ training
def git_commit(root: Path = ROOT, exclude=None) -> dict:
    """``{"commit": HEAD, "dirty": bool, "dirty_files": [...]}`` of ``root`` (tracked files only;
    ``exclude``, a path or paths: the output folder and the --summary copy, does not count: the
    benchmark itself writes there, also between the runs of one invocation)."""
    spec = ["--", "."]
    for path in ([] if exclude is None else [exclude] if isinstance(exclude, (str, Path)) else exclude):
        try:
            spec.append(f":(exclude){Path(path).resolve().relative_to(Path(root).resolve())}")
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


def train_batch(jobs: Sequence[Tuple[Run, list]], minutes: float, out: Path, sample_s: float = 60.0,
                exclude=None) -> List[dict]:
    """Start the ``(run, command)`` jobs together, wait for all, write each run's training record
    (``OUT/<run>.train.json``) and return the records. The load average is read at the start, at
    each job's end and every ``sample_s`` seconds; a job trained alone also gets the CPU seconds of
    its process tree (trainer + simulator worker). Killing the benchmark stops its jobs. ``exclude``:
    the paths the dirty flag ignores (default ``out``)."""
    commit, machine = git_commit(ROOT, out if exclude is None else exclude), _machine()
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
          parallel: bool, out: Path, after: Optional[Callable[[List[Run]], None]] = None, exclude=None) -> float:
    """Train the plan's ``train``/``restart`` runs, one at a time (or all at once with ``parallel``),
    calling ``after(runs)`` after each batch (the evaluation: before the next training starts);
    returns the seconds spent training. Stops at the first failed run. A run's old ``.evals.json``
    (of an earlier training) is removed when it starts."""
    todo = [(run, train_command(run, minutes, checkpoint_every, [*sets, *algo_sets.get(run.algo, [])]))
            for run, action, _ in plan if action in ("train", "restart")]
    batches = ([todo] if parallel else [[job] for job in todo]) if todo else []
    seconds = 0.0
    for batch in batches:
        names = ", ".join(r.name for r, _ in batch)
        for run, _ in batch:
            run.evals.unlink(missing_ok=True)
        print(f"[learning] {_now()} training {names} ({minutes:g} min; load average {_load()})", flush=True)
        t0 = time.time()
        records = train_batch(batch, minutes, out, exclude=exclude)
        seconds += time.time() - t0
        for rec, (run, cmd) in zip(records, batch):
            print(f"[learning] {run.name}: exit {rec['returncode']} after {rec['seconds'] / 60:.1f} min; load average "
                  f"{rec['load_start']} -> {rec['load_end']}; cpu/wall {rec['cpu_per_wall']}", flush=True)
            if rec["returncode"] != 0:
                raise SystemExit(f"command failed ({rec['returncode']}): {' '.join(cmd)}; see {run.log}")
        if after is not None:
            after([run for run, _ in batch])
    return seconds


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


def best_target(run_dir: Path) -> Path:
    return run_dir / "evals" / RunDir.BEST


def best_file(run_dir: Path) -> Path:
    """``dreamer-sac eval RUN --best --out DIR`` writes DIR/eval_test_best.json."""
    return RunDir(best_target(run_dir)).eval_json(f"{EVAL_LABEL}_best")


def evaluation_jobs(runs: Sequence[Run], max_evals: int, episodes: int) -> List[Tuple[list, Path]]:
    """``(command, output dir)`` for every chosen checkpoint of ``runs`` not evaluated yet, and for
    the validation-selected policy (RUN/best/, train.val_every) where the run has one."""
    jobs = []
    for run in runs:
        if RunDir(run.path).best.is_dir() and not best_file(run.path).exists():
            jobs.append((cli("eval", str(run.path), "--best", "--scenarios", EVAL_LABEL, "--episodes", str(episodes),
                             "--threads", str(EVAL_THREADS), "--out", str(best_target(run.path))),
                         best_target(run.path)))
        for ckpt in chosen_checkpoints(run.path, max_evals):
            if not eval_file(run.path, ckpt).exists():
                # two evaluations run at once (evaluate): one torch thread each, so that they and their
                # simulator workers do not oversubscribe the cores
                jobs.append((cli("eval", str(ckpt), "--scenarios", EVAL_LABEL, "--episodes", str(episodes),
                                 "--threads", str(EVAL_THREADS),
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


def build_evals(run: Run, max_evals: int, episodes: int) -> dict:
    """The content of ``OUT/<run>.evals.json`` from the run directory: the trainer's stop reason and
    counters, the chosen checkpoints and the evaluated ones' points, ``complete`` (the last chosen
    checkpoint is evaluated), the time per training phase. Everything a summary needs of the run."""
    summary = _read_json(RunDir(run.path).summary) or {}
    cfg = _read_json(RunDir(run.path).config) or {}
    chosen = chosen_checkpoints(run.path, max_evals)
    points = [p for p in (checkpoint_point(run.path, c) for c in chosen) if p is not None]
    complete = bool(points) and points[-1]["checkpoint"] == chosen[-1].name
    selected = selected_point(run.path)
    if RunDir(run.path).best.is_dir() and selected is None:
        complete = False  # the selected policy is what the run reports: not complete before it is evaluated
    c = summary.get("counters") or {}
    return {"run": run.name, "algo": run.algo, "seed": run.seed, "preset": cfg.get("preset"),
            "stop_reason": summary.get("stop_reason"),
            "counters": {k: c.get(k) for k in ("step", "wall_time", "updates", "episodes")},
            "checkpoints": len(checkpoints(run.path)), "max_evals": max_evals, "episodes": episodes,
            "chosen": [ckpt.name for ckpt in chosen], "complete": complete, "points": points,
            "selected": selected, "selection": _read_json(RunDir(run.path).selection),
            "time_per_phase_s": phase_times(run.path)}


def evaluate_run(run: Run, max_evals: int, episodes: int, exclude=None) -> dict:
    """Evaluate the run's chosen checkpoints not evaluated yet (two processes at a time), then write
    ``OUT/<run>.evals.json`` (with how long this evaluation took) and return its content."""
    jobs = evaluation_jobs([run], max_evals, episodes)
    old = read_evals(run) or {}
    print(f"[learning] {_now()} evaluating {len(jobs)} checkpoints of {run.name} ({episodes} episodes each; "
          f"load average {_load()})", flush=True)
    started, t0, load0 = _now(), time.time(), _load()
    evaluate(jobs)
    info = {"started": started, "ended": _now(), "seconds": round(time.time() - t0, 1), "jobs": len(jobs),
            "at_once": 2, "load_start": load0, "load_end": _load()}
    doc = {**build_evals(run, max_evals, episodes),
           "evaluation": info if jobs or not old.get("evaluation") else old["evaluation"],
           "written": _now(), "code": git_commit(ROOT, exclude if exclude is not None else run.path.parent)}
    atomic_write_json(run.evals, json_safe(doc))
    print(f"[learning] {run.name}: {len(doc['points'])} checkpoints evaluated in {info['seconds'] / 60:.1f} min "
          f"({'complete' if doc['complete'] else 'NOT complete'}) -> {run.evals}", flush=True)
    return doc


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
    return _point(ckpt.name, ckpt, path) if path.is_file() else None


def _point(name: str, ckpt: Path, eval_path: Path) -> dict:
    """One evaluated policy: the counters its checkpoint saved, the test metrics of ``eval_path``."""
    counters = _find_counters(json.loads((ckpt / STATE_FILE).read_text()))
    ev = json.loads(eval_path.read_text())
    wall = counters.get("wall_time")
    return {"checkpoint": name, "step": ev["step"], "wall_time_s": wall,
            "minutes": None if wall is None else wall / 60.0, "updates": counters.get("updates"),
            "episodes": ev["summary"].get("episodes"), **{k: ev["summary"].get(k) for k in POINT_KEYS}}


def selected_point(run_dir: Path) -> Optional[dict]:
    """The validation-selected policy's point (as :func:`checkpoint_point`; its counters are those
    of the step it was selected at, wall time included); None without one or before its evaluation."""
    best = RunDir(run_dir).best
    path = best_file(run_dir)
    if not best.is_dir() or not path.is_file():
        return None
    from dreamer_sac.training.checkpoint import latest_checkpoint

    ckpt = latest_checkpoint(best)
    return _point(f"{RunDir.BEST}/{ckpt.name}", ckpt, path)


def collect_run(run: Run) -> dict:
    """One run's entry of learning.json, from its files (``.evals.json``, ``.train.json``) alone: the
    evaluated checkpoints, the last one's evaluation (``final``; None until the last chosen checkpoint
    is evaluated) and minutes to 200. ``state``: ``done`` (evaluated after a finished training),
    ``trained`` (its directory here finished, not evaluated yet), ``cut``, ``new``."""
    ev, rec = read_evals(run), read_record(run)
    if ev is not None and ev.get("stop_reason") in FINISHED:
        state, why = "done", files_state(run)[1]
        points = list(ev.get("points") or [])
        # what the run reports: its validation-selected policy (train.val_every), else its last checkpoint
        final = (ev.get("selected") or points[-1]) if points and ev.get("complete") else None
    else:
        state, why = train_state(run.path)
        if state == "done":
            state, why = "trained", f"trained ({why}), not evaluated yet"
        elif state == "new":
            why = "not trained yet"
        ev, points, final = {}, [], None  # an .evals.json of an unfinished training says nothing
    return {"run": run.label, "seed": run.seed, "preset": ev.get("preset"), "state": state, "state_why": why,
            "checkpoints": ev.get("checkpoints"), "evaluated": len(points), "to_evaluate": len(ev.get("chosen") or []),
            "points": points, "final": final, "selected": bool(ev.get("selected")),
            "last": points[-1] if points else None, "minutes_to_200": screen.minutes_to(points, THRESHOLD),
            "time_per_phase_s": ev.get("time_per_phase_s") or {}, "evaluation": ev.get("evaluation"),
            "training": rec}


def means(algos: dict) -> dict:
    """Per algorithm and metric: the mean over seeds of the last checkpoint's value, a 95% bootstrap interval."""
    return {algo: screen.final_means(data["seeds"], MEAN_KEYS) for algo, data in algos.items()}


def differences(algos: dict) -> dict:
    """``"<first> - <other>"``: the difference of the means over the seeds present on both sides,
    with screen.difference's bootstrap interval (seeds resampled per algorithm; none below 2 seeds)."""
    names = list(algos)
    out = {}
    for other in names[1:]:
        ref_seeds, other_seeds = algos[names[0]]["seeds"], algos[other]["seeds"]
        d = {}
        for key in MEAN_KEYS:
            common = set(screen.final_values(ref_seeds, key)[0]) & set(screen.final_values(other_seeds, key)[0])
            if not common:
                continue
            _, b = screen.final_values(ref_seeds, key, common)
            _, a = screen.final_values(other_seeds, key, common)
            d[key] = {**screen.difference(b, a), "n": len(common), "seeds": sorted(common, key=int)}
        if d:
            out[f"{names[0]} - {other}"] = d
    return out


def collect(runs: Sequence[Run]) -> dict:
    """Every run's entry (from its files), the means over seeds, the differences, and ``missing``:
    ``{run: why}`` of the runs without a final evaluation yet."""
    algos: Dict[str, dict] = {}
    missing = {}
    for run in runs:
        entry = collect_run(run)
        algos.setdefault(run.algo, {"seeds": {}})["seeds"][str(run.seed)] = entry
        if entry["final"] is None:
            missing[run.label] = (entry["state_why"] if entry["state"] != "done" else
                                 f"evaluated {entry['evaluated']} of {entry['to_evaluate']} checkpoints, not the last")
    return {"algos": algos, "means": means(algos), "differences": differences(algos), "runs": len(runs),
            "missing": missing}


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
             f"the last checkpoint of each run (at its wall budget) gives its numbers, or, for a run trained with "
             f"`train.val_every`, the policy its validations on the `val` scenarios selected (step and wall minutes "
             f"are then the selected policy's; the validations are inside the wall time); minutes to {THRESHOLD:g}: training wall "
             f"time of the first evaluated checkpoint reaching it (at most {result['max_evals']} evenly spaced checkpoints "
             f"evaluated per run). Evaluation is not counted in the wall time.", ""]
    for algo, folder in (result.get("reference") or {}).items():
        lines += [f"The {algo} runs are read from `{folder}` (another measurement's files; not trained or evaluated "
                  "here): their commit column says which code trained them.", ""]
    missing, n_runs = result.get("missing") or {}, result.get("runs")
    if missing:
        lines += [f"**Partial: {n_runs - len(missing) if n_runs is not None else '?'} of "
                  f"{'?' if n_runs is None else n_runs} runs evaluated; missing: "
                  + "; ".join(f"{name} ({why})" for name, why in missing.items()) + ".**", ""]
    elif n_runs is not None:
        lines += [f"All {n_runs} run{'s' if n_runs != 1 else ''} trained and evaluated.", ""]
    lines += ["| algo | seed | env steps | updates | wall min | test return | success | crash | route completion | "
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
            sel = " (selected)" if e.get("selected") else ""
            lines.append(f"| {algo} | {seed} | {f['step']:,}{sel} | {_f(f['updates'], '{:,}')} | {_f(f['minutes'])} | "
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
            cells = [screen.fmt_difference(r["mean"], r["low"], r["high"])]
            for key in ("success_rate", "route_completion_mean"):
                x = d.get(key)
                cells.append("—" if x is None else
                             screen.fmt_difference(x["mean"], x["low"], x["high"], 100, "+.0f", " pp"))
            lines.append(f"| {name} | {', '.join(r['seeds'])} | " + " | ".join(cells) + " |")
    lines += ["", "## Every evaluated checkpoint (env steps: test return / success at training wall minutes)", "",
              "| algo | seed | checkpoints | evaluation (wall min, after the training) |", "|---|---:|---|---:|"]
    for algo, data in result["algos"].items():
        for seed, e in data["seeds"].items():
            cells = "; ".join(f"{p['step']:,}: {p['return_mean']:.1f} / {_pct(p['success_rate'])} at "
                              f"{_f(p['minutes'])} min" for p in e["points"])
            ev = e.get("evaluation") or {}
            took = "—" if ev.get("seconds") is None else f"{ev['seconds'] / 60:.1f} ({ev.get('jobs')} checkpoints)"
            lines.append(f"| {algo} | {seed} | {cells or '—'} | {took} |")
    notes = []
    if len(commits) > 1:
        notes.append(f"the runs were trained at different commits ({', '.join(sorted(commits))})")
    if any(c.endswith("+dirty") for c in commits):
        notes.append("some runs were trained from a checkout with uncommitted changes (see learning.json, dirty_files)")
    if any((e["training"] or {}).get("alone") is False for d in result["algos"].values() for e in d["seeds"].values()):
        notes.append("some runs were trained in parallel with others (`--parallel`): their wall times are not 'alone'")
    lines += ["", "Plot: [learning.png](learning.png); data: [learning.json](learning.json), "
              "[summary.json](summary.json), per run `<run>.train.json` and `<run>.evals.json`. A run trained "
              "alone uses about 2 cores (trainer + simulator worker): a load average well above its cpu/wall means something else ran "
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
    p.add_argument("--skip-train", action="store_true", help="train nothing: only evaluate the trained runs not "
                   "evaluated yet and summarise")
    p.add_argument("--train-only", action="store_true", help="train, then stop (no evaluation, no summary files: "
                   "the run directories must survive until a --skip-train)")
    p.add_argument("--dry-run", action="store_true", help="print what would be trained, skipped or restarted")
    p.add_argument("--max-evals", type=int, default=4, help="evaluate at most this many checkpoints per run "
                   "(evenly spaced, the last one always included)")
    p.add_argument("--summary", default=None, help="also write summary.json here")
    p.add_argument("--reference", action="append", default=[], metavar="ALGO=DIR",
                   help="take ALGO's runs from DIR (another measurement's committed files, e.g. a baseline "
                        "whose code did not change), never training or evaluating them here")
    args = p.parse_args(argv)
    if args.skip_train and args.train_only:
        raise SystemExit("--skip-train and --train-only together do nothing")
    if args.seeds is not None and len(set(args.seeds)) != len(args.seeds):
        raise SystemExit(f"--seeds {args.seeds}: a seed twice")
    out = Path(args.out)
    reference = parse_reference(args.reference, args.algos, out)
    algo_sets = parse_algo_sets(args.set_algo, args.algos, reference)
    runs = plan_runs(out, args.algos, args.seeds, reference)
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
    check_budgets(plan, args.minutes, args.episodes)
    for run, action, why in plan:
        if action == "evaluate" and args.train_only:
            action, why = "skip", f"{why}; --train-only: not evaluated"
        print(f"[learning] {run.label}: {action} ({why})", flush=True)
    return plan


def write_summaries(args, out: Path, runs: List[Run], algo_sets: Dict[str, List[str]], exclude=None) -> dict:
    """learning.json, summary.json (and the --summary copy), summary.md and learning.png from the
    per-run files of ``runs`` (whatever exists so far)."""
    result = {"minutes": args.minutes, "preset": "cpu", "episodes": args.episodes, "max_evals": args.max_evals,
              "seeds": args.seeds, "sets": args.set, "algo_sets": algo_sets, "parallel": args.parallel,
              "reference": {r.algo: str(r.path.parent) for r in runs if r.reference},
              "machine": _machine(), "written": _now(), "code": git_commit(ROOT, exclude if exclude else out),
              **collect(runs)}
    write_results(result, out, Path(args.summary) if args.summary else None)
    done = result["runs"] - len(result["missing"])
    print(f"[learning] {_now()} summaries written from {done} of {result['runs']} evaluated runs"
          + (f" (missing: {', '.join(result['missing'])})" if result["missing"] else ""), flush=True)
    return result


def run_and_summarise(args, out: Path, runs: List[Run], plan, algo_sets: Dict[str, List[str]]) -> None:
    """Evaluate the trained-but-unevaluated runs first, then train the rest one at a time, each
    evaluated right after its training (before the next starts), the summaries rewritten after each
    evaluation. ``--train-only``: train, nothing else."""
    exclude = [out] + ([Path(args.summary)] if args.summary else [])

    def evaluate_and_summarise(batch: List[Run]) -> None:
        for run in batch:
            evaluate_run(run, args.max_evals, args.episodes, exclude)
            write_summaries(args, out, runs, algo_sets, exclude)

    if not args.train_only:
        evaluate_and_summarise([run for run, action, _ in plan if action == "evaluate"])
    train(plan, args.minutes, args.checkpoint_every, args.set, algo_sets, args.parallel, out,
          after=None if args.train_only else evaluate_and_summarise, exclude=exclude)
    if args.train_only:
        for run, action, why in training_plan(runs):
            status = why if action in ("skip", "evaluate", "missing") else f"to train ({why})"
            print(f"[learning] {run.label}: {status}", flush=True)
        return
    write_summaries(args, out, runs, algo_sets, exclude)
    print((out / "summary.md").read_text())


if __name__ == "__main__":
    os.chdir(ROOT)
    main()
