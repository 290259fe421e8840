"""Running the runs of a grid: one run's subprocess commands (:func:`execute_task`), the grid
state file ``grid.json`` (:class:`GridState`) and the two backends, local worker threads and Ray
tasks. Part of :mod:`dreamer_sac.experiments.grid`, which re-exports these names."""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from dreamer_sac.config import ConfigError
from dreamer_sac.utils.atomic import atomic_write_json

RAY_RESOURCES_ENV = "DREAMER_SAC_RAY_RESOURCES"  # JSON resources of one Ray task, default {"num_cpus": 1}
STDERR_TAIL_CHARS = 2000


# ----------------------------------------------------------------------------- running one run
@dataclass
class CommandResult:
    returncode: int
    stderr_tail: str
    seconds: float


CommandRunner = Callable[[Sequence[str], Path], CommandResult]


def subprocess_runner(cmd: Sequence[str], log_path: Path) -> CommandResult:
    """Run ``cmd``; stdout to ``log_path``, stderr to ``log_path`` with suffix ``.err``."""
    log_path = Path(log_path)
    log_path.parent.mkdir(parents=True, exist_ok=True)
    err_path = log_path.with_suffix(".err")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    t0 = time.perf_counter()
    with open(log_path, "w", encoding="utf-8") as out, open(err_path, "w", encoding="utf-8") as err:
        out.write("$ " + shlex.join(cmd) + "\n")
        out.flush()
        rc = subprocess.run(list(cmd), stdout=out, stderr=err, stdin=subprocess.DEVNULL, env=env).returncode
    return CommandResult(rc, tail(err_path), time.perf_counter() - t0)


def tail(path: Path, chars: int = STDERR_TAIL_CHARS) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - chars))
            return f.read().decode("utf-8", errors="replace")
    except OSError:
        return ""


@dataclass
class RunTask:
    """Everything one worker needs to carry out one cell-seed (plain data, so Ray can ship it)."""

    key: str  # "<cell>/seed<k>"
    cell: str
    seed: int
    run_dir: str  # absolute
    log_dir: str  # absolute
    action: str  # fresh | resume | eval | skip
    commands: List[Tuple[str, List[str]]]  # (phase, argv), run in order
    expected: List[str]  # files (relative to run_dir) that must exist afterwards


def execute_task(task: RunTask, runner: Optional[CommandRunner] = None) -> Dict[str, Any]:
    """Run the task's commands in order, stopping at the first failure. Returns a status record."""
    runner = runner or subprocess_runner
    t0 = time.perf_counter()
    phases: Dict[str, float] = {}
    for phase, cmd in task.commands:
        result = runner(cmd, Path(task.log_dir) / f"{phase}.log")
        phases[phase] = round(result.seconds, 2)
        if result.returncode != 0:
            return {"key": task.key, "status": "failed", "failed_phase": phase, "returncode": result.returncode,
                    "stderr_tail": result.stderr_tail, "phases": phases, "seconds": time.perf_counter() - t0}
    missing = [name for name in task.expected if not (Path(task.run_dir) / name).exists()]
    if missing:
        return {"key": task.key, "status": "failed", "failed_phase": task.commands[-1][0] if task.commands else None,
                "returncode": 0, "stderr_tail": f"finished without writing {missing}", "phases": phases,
                "seconds": time.perf_counter() - t0}
    return {"key": task.key, "status": "done", "phases": phases, "seconds": time.perf_counter() - t0}


# ----------------------------------------------------------------------------- the grid state file
class GridState:
    """``DIR/grid.json``, rewritten atomically on every change (thread-safe)."""

    def __init__(self, path: Path, header: Dict[str, Any], tasks: Sequence[RunTask],
                 kept: Optional[Dict[str, Dict[str, Any]]] = None):
        """``kept``: the previous grid.json's run records; those of runs not among ``tasks`` (other
        cells or seeds than this invocation plans) stay as they were."""
        self.path = path
        self.lock = threading.Lock()
        self.data: Dict[str, Any] = dict(header)
        planned = {t.key for t in tasks}
        self.data["runs"] = {k: v for k, v in (kept or {}).items() if k not in planned}
        for t in tasks:
            self.data["runs"][t.key] = {
                "cell": t.cell, "seed": t.seed, "dir": t.key, "action": t.action,
                "status": "done" if t.action == "skip" else "pending",
                "commands": [shlex.join(cmd) for _phase, cmd in t.commands],
            }
        self.write()

    def update(self, key: str, **fields: Any) -> None:
        with self.lock:
            self.data["runs"][key].update(fields)
            self.write()

    def write(self) -> None:
        self.data["updated"] = time.time()
        atomic_write_json(self.path, self.data)

    def counts(self) -> Dict[str, int]:
        out: Dict[str, int] = {}
        for run in self.data["runs"].values():
            out[run["status"]] = out.get(run["status"], 0) + 1
        return out


def _read_previous(path: Path) -> Optional[Dict[str, Any]]:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):  # absent or unreadable: the grid starts a new state file
        return None


# ----------------------------------------------------------------------------- backends
def _run_local(tasks: Sequence[RunTask], workers: int, runner: Optional[CommandRunner], state: GridState) -> None:
    def one(task: RunTask) -> Dict[str, Any]:
        state.update(task.key, status="running", started=time.time())
        print(f"[experiment] {task.key}: {task.action} ({', '.join(p for p, _ in task.commands)})", flush=True)
        try:
            return execute_task(task, runner)
        except Exception as exc:  # a runner that raises is a failed run, not a failed grid
            return {"key": task.key, "status": "failed", "stderr_tail": f"{type(exc).__name__}: {exc}"}

    if workers <= 1:
        for task in tasks:
            _finish(state, one(task))
        return
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(one, task) for task in tasks]
        for fut in as_completed(futures):
            _finish(state, fut.result())


def import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError("--backend ray needs Ray, an optional dependency: pip install 'dreamer-sac[ray]'") from None
    return ray


def ray_task_resources() -> Dict[str, float]:
    text = os.environ.get(RAY_RESOURCES_ENV)
    if not text:
        return {"num_cpus": 1}
    try:
        res = json.loads(text)
        if not isinstance(res, dict):
            raise ValueError("not an object")
    except ValueError as exc:
        raise ConfigError(f"{RAY_RESOURCES_ENV}={text!r}: expected a JSON object such as "
                          f'{{"num_cpus": 2, "num_gpus": 1}} ({exc})') from None
    return res


def _run_ray(tasks: Sequence[RunTask], address: Optional[str], runner: Optional[CommandRunner],
             state: GridState) -> None:
    """Each run is one Ray task executing the same subprocess commands on some node; the output
    directory must therefore be on a filesystem every node sees (the paths are absolute)."""
    ray = import_ray()
    started_here = not ray.is_initialized()
    if started_here:
        ray.init(address=address, include_dashboard=False) if address else ray.init(include_dashboard=False)
    try:
        remote = ray.remote(**ray_task_resources())(execute_task)
        pending = {}
        for task in tasks:
            ref = remote.remote(task, runner)
            pending[ref] = task
            state.update(task.key, status="running", started=time.time(), backend="ray")
            print(f"[experiment] {task.key}: {task.action} submitted to Ray", flush=True)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                task = pending.pop(ref)
                try:
                    result = ray.get(ref)
                except Exception as exc:  # the task itself died (node lost, ...)
                    result = {"key": task.key, "status": "failed", "stderr_tail": f"{type(exc).__name__}: {exc}"[-STDERR_TAIL_CHARS:]}
                _finish(state, result)
    finally:
        if started_here:
            ray.shutdown()


def _finish(state: GridState, result: Dict[str, Any]) -> None:
    key = result.pop("key")
    state.update(key, finished=time.time(), **result)
    line = f"[experiment] {key}: {result['status']}"
    if result["status"] == "failed":
        last = (result.get("stderr_tail") or "").strip().splitlines()[-1:] or [""]
        line += f" in {result.get('failed_phase')} (rc {result.get('returncode')}): {last[0][:200]}"
    print(line, flush=True)
