"""``dreamer-sac experiment {compare,horizon,ablation,bias}``: the paper's experiment grids.

A grid is a list of cells (name, algorithm, config overrides) times seeds. Every cell-seed is one
ordinary training run, made by the same code path as ``dreamer-sac train``, followed by
``dreamer-sac eval`` on the grid's scenario sets. Each is a SUBPROCESS of its own because
MetaDrive allows one engine per process::

    DIR/grid.json                         cells, seeds, preset, machine, status of every run
    DIR/<cell>/seed<k>/                   a normal run directory (config.json, metrics.jsonl, ...)
    DIR/<cell>/seed<k>/eval_<set>.json    written by `dreamer-sac eval`
    DIR/logs/<cell>/seed<k>/<phase>.log   stdout of each subprocess (<phase>.err: its stderr)

Resumable: a run with ``train_summary.json`` and all its eval JSONs is skipped; one with only the
summary gets its missing evaluations; one with a checkpoint but no summary is continued with
``--resume``; anything else starts afresh. A failing run is recorded as failed (with its stderr
tail) and the grid goes on. Runs execute one at a time, ``--workers K`` at a time locally, or as
Ray tasks (``--backend ray``) that run the very same commands.
"""

from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from dreamer_sac.agents import registry
from dreamer_sac.config import ConfigError, parse_set_args
from dreamer_sac.experiments import paper_numbers
from dreamer_sac.utils.rundir import RunDir
from dreamer_sac.experiments.grid_runner import (RAY_RESOURCES_ENV, STDERR_TAIL_CHARS, CommandResult,
                                                 CommandRunner, subprocess_runner, tail, RunTask,
                                                 execute_task, GridState, _read_previous, _run_local,
                                                 import_ray, ray_task_resources, _run_ray, _finish)  # noqa: F401 (re-exported)

GRID_FILE = "grid.json"
LOG_DIR = "logs"
CELLS_ENV = "DREAMER_SAC_GRID_CELLS"  # comma-separated cell names: run only these (e.g. a quick check)
FINAL_EVAL_KEY = "train.final_eval_episodes"


# ----------------------------------------------------------------------------- grid definitions
@dataclass(frozen=True)
class Cell:
    """One configuration of a grid: ``overrides`` are dotted config keys (as for ``--set``)."""

    name: str
    algo: str
    overrides: Mapping[str, Any] = field(default_factory=dict)
    label: str = ""

    def set_args(self) -> List[str]:
        return [f"{k}={format_value(v)}" for k, v in self.overrides.items()]


@dataclass(frozen=True)
class GridSpec:
    name: str
    cells: Tuple[Cell, ...]
    eval_sets: Tuple[str, ...]
    description: str
    # every cell drives the task of this algorithm's preset: its env and world_model blocks apply to
    # all cells (same observation, reward, scenario sets and starts; one world-model configuration)
    task_from: str = "dreamer-sac"


TASK_BLOCKS = ("env", "world_model")


def task_sets(spec: GridSpec, preset: str) -> List[str]:
    """The ``--set`` items that give every cell of ``spec`` the task of ``spec.task_from`` at ``preset``."""
    block = registry.get(spec.task_from).presets.get(preset, {})
    out: List[str] = []
    for name in TASK_BLOCKS:
        for key, value in block.get(name, {}).items():
            out.append(f"{name}.{key}={format_value(value)}")
    return out


def parse_seeds(text: Any) -> List[int]:
    """``3`` -> seeds 0, 1, 2 (a count); ``10-12`` -> 10, 11, 12; ``10,11,12`` -> those."""
    s = str(text).strip()
    try:
        if "," in s:
            seeds = [int(x) for x in s.split(",") if x.strip()]
        elif "-" in s.lstrip("-"):
            first, last = (int(x) for x in s.split("-", 1))
            if last < first:
                raise ValueError
            seeds = list(range(first, last + 1))
        else:
            count = int(s)
            if count < 1:
                raise ConfigError(f"--seeds {s}: must be >= 1 (a count), A-B or a comma list")
            seeds = list(range(count))
    except ValueError:
        raise ConfigError(f"--seeds {s!r}: give a count (3), a range (10-12) or a list (10,11,12)") from None
    if not seeds or min(seeds) < 0 or len(set(seeds)) != len(seeds):
        raise ConfigError(f"--seeds {s!r}: seeds must be distinct and >= 0")
    return seeds


def format_value(value: Any) -> str:
    """A Python value as a ``--set`` string: booleans as true/false, sequences comma-joined."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(str(v) for v in value)
    return str(value)


def _ablation_cells() -> Tuple[Cell, ...]:
    """Table 3 rows as cells, built from the table's own configuration columns (paper_numbers)."""
    full_heads = ("decoder", "reward", "cont")
    cells = []
    for row_id, row in paper_numbers.TABLE3.items():
        overrides: Dict[str, Any] = {"dreamer_sac.horizon": row["horizon"], "dreamer_sac.use_real": row["use_real"],
                                     "dreamer_sac.td_target": row["td_target"]}
        if tuple(row["grad_heads"]) != full_heads:
            overrides["world_model.grad_heads"] = list(row["grad_heads"])
        if row["latent"] != "discrete":
            overrides["world_model.latent"] = row["latent"]
        label = (f"H={row['horizon']}, real={'yes' if row['use_real'] else 'no'}, heads={'+'.join(row['grad_heads'])}, "
                 f"{row['td_target']}" + (f", {row['latent']} latent" if row["latent"] != "discrete" else ""))
        cells.append(Cell(row_id, "dreamer-sac", overrides, label))
    return tuple(cells)


GRIDS: Dict[str, GridSpec] = {
    "compare": GridSpec(
        "compare",
        tuple(Cell(algo, algo, {}, algo) for algo in registry.compare_algos()),
        ("test", "long", "fresh"),
        "Fig. 3 (training return) and Table 2 (generalization on the long road): the four methods",
    ),
    "horizon": GridSpec(
        "horizon",
        tuple(Cell(f"H{h}", "dreamer-sac", {"dreamer_sac.horizon": h}, f"H={h}") for h in paper_numbers.HORIZONS),
        ("test", "fresh"),
        "Fig. 4 (return vs rollout horizon H) and Fig. 5 (Q mean, Q std, world-model loss vs H)",
    ),
    "ablation": GridSpec("ablation", _ablation_cells(), ("test", "fresh"), "Table 3: ablations A1-A8"),
}

# the adaptive horizon (docs/adaptive_horizon.md): its signal, chosen by results/adaptive_horizon/plan.md's
# rule, and the heads each signal needs trained along
ADAPTIVE_SIGNAL = "kl_head"  # the plan's rule on the compare runs of seeds 10, 11 (results/adaptive_horizon/summary.json)
SIGNAL_HEADS: Dict[str, Dict[str, Any]] = {"entropy": {}, "kl_head": {"world_model.kl_head": True},
                                           "disagreement": {"world_model.prior_heads": 5}}


def adaptive_horizon_cells(signal: str = ADAPTIVE_SIGNAL, max_horizon: int = 15) -> Tuple[Cell, ...]:
    """adaptive<H_max> (stop where the signal crosses its threshold) and fixed<H_max>; fixed H = 5
    is the compare grid's Dreamer-SAC."""
    adaptive = {"dreamer_sac.horizon_mode": "adaptive", "dreamer_sac.max_horizon": max_horizon,
                "dreamer_sac.uncertainty": signal, **SIGNAL_HEADS[signal]}
    return (Cell(f"adaptive{max_horizon}", "dreamer-sac", adaptive, f"adaptive, H_max={max_horizon}, {signal}"),
            Cell(f"fixed{max_horizon}", "dreamer-sac", {"dreamer_sac.horizon": max_horizon}, f"H={max_horizon}"))


GRIDS["adaptive_horizon"] = GridSpec(
    "adaptive_horizon", adaptive_horizon_cells(), ("test", "long", "fresh"),
    "Beyond the paper: an imagination horizon that adapts to the world model's uncertainty, against fixed H = 15 "
    "(fixed H = 5 is the compare grid's Dreamer-SAC)")
EXPERIMENTS = tuple(GRIDS) + ("bias",)


# ----------------------------------------------------------------------------- planning
def cli_prefix() -> List[str]:
    return [sys.executable, "-m", "dreamer_sac.cli"]


def eval_labels(eval_sets: Sequence[str], selection: bool) -> List[str]:
    """The evaluations a run of a grid gets: the final policy on every set (``eval_<set>.json``, the
    paper's), and with model selection the validation-selected one too (``eval_<set>_best.json``)."""
    return [label for s in eval_sets for label in ([s, f"{s}_best"] if selection else [s])]


def run_action(run_dir: Path, labels: Sequence[str]) -> str:
    """What a run directory needs: skip (finished and evaluated), eval, resume or fresh."""
    from dreamer_sac.training.checkpoint import CheckpointError, latest_checkpoint

    run = RunDir(run_dir)
    if run.summary.exists():
        return "skip" if all(run.eval_json(s).exists() for s in labels) else "eval"
    try:
        has_ckpt = latest_checkpoint(run.checkpoints) is not None
    except CheckpointError:  # a dangling pointer: no usable checkpoint
        has_ckpt = False
    return "resume" if has_ckpt else "fresh"


@dataclass
class GridOptions:
    preset: str = "cpu"
    seeds: Any = 3  # a count (seeds 0..n-1), "A-B" or "a,b,c" (parse_seeds)
    sets: Sequence[str] = ()
    minutes: Optional[float] = None
    episodes: Optional[int] = None
    workers: int = 1
    backend: str = "local"
    address: Optional[str] = None
    cells: Optional[Sequence[str]] = None  # subset of cell names (None: all)
    device: Optional[str] = None


def plan(spec: GridSpec, out_dir: Path, opts: GridOptions) -> Tuple[List[Cell], List[RunTask], Dict[str, int]]:
    """Validate every cell's config (all errors before any work) and build one task per run."""
    from dreamer_sac.presets import resolve

    cells = list(spec.cells)
    if opts.cells:
        unknown = sorted(set(opts.cells) - {c.name for c in cells})
        if unknown:
            raise ConfigError(f"unknown cell(s) {unknown} for grid {spec.name!r}: known {[c.name for c in cells]}")
        cells = [c for c in cells if c.name in set(opts.cells)]
    seeds = parse_seeds(opts.seeds)
    global_keys = set(parse_set_args(opts.sets))
    # the trainer's own final evaluation would repeat the grid's `eval` on the test set (50
    # episodes): skip it, unless --set asks for it; the task comes first, so --set may change it
    task = task_sets(spec, opts.preset)
    global_sets = task + ([] if FINAL_EVAL_KEY in global_keys else [f"{FINAL_EVAL_KEY}=0"]) + list(opts.sets)
    episodes: Dict[str, int] = {}
    labels: Dict[str, List[str]] = {}
    for cell in cells:
        clash = sorted(global_keys & set(cell.overrides))
        if clash:
            print(f"[experiment] note: cell {cell.name} defines {clash}; its own value wins over --set", flush=True)
        resolve(cell.algo, opts.preset, global_sets + cell.set_args())  # validates, raising ConfigError
        cfg = resolve(cell.algo, opts.preset, task + list(opts.sets) + cell.set_args())
        episodes[cell.name] = opts.episodes or cfg.train.final_eval_episodes or cfg.train.eval_episodes
        labels[cell.name] = eval_labels(spec.eval_sets, cfg.train.val_every > 0)
    device = ["--device", opts.device] if opts.device else []
    minutes = ["--minutes", str(opts.minutes)] if opts.minutes is not None else []
    tasks = []
    for cell in cells:
        for seed in seeds:
            key = f"{cell.name}/seed{seed}"
            run_dir, log_dir = (out_dir / key).resolve(), (out_dir / LOG_DIR / key).resolve()
            _check_existing_run(run_dir, cell, opts.preset)
            action = run_action(run_dir, labels[cell.name])
            commands: List[Tuple[str, List[str]]] = []
            if action == "fresh":
                sets = [a for s in global_sets + cell.set_args() for a in ("--set", s)]
                commands.append(("train", cli_prefix() + ["train", "--algo", cell.algo, "--preset", opts.preset,
                                                          "--seed", str(seed), "--out", str(run_dir), "--overwrite",
                                                          "--no-progress"] + sets + minutes + device))
            elif action == "resume":
                commands.append(("train", cli_prefix() + ["train", "--resume", str(run_dir), "--no-progress"]
                                 + minutes + device))
            if action == "skip":
                todo: List[str] = []
            elif action == "eval":  # trained: only the evaluations that are missing
                todo = [s for s in labels[cell.name] if not RunDir(run_dir).eval_json(s).exists()]
            else:  # (re)trained: evaluate the new weights on every set
                todo = list(labels[cell.name])
            for label in todo:
                scenarios, best = (label[:-len("_best")], ["--best"]) if label.endswith("_best") else (label, [])
                video = ["--video"] if (seed == seeds[0] and label == labels[cell.name][0]) else []
                commands.append((f"eval_{label}", cli_prefix() + [
                    "eval", str(run_dir), "--scenarios", scenarios, "--episodes", str(episodes[cell.name])]
                    + best + video + device))
            expected = [RunDir.SUMMARY] + [RunDir(run_dir).eval_json(s).name for s in labels[cell.name]]
            tasks.append(RunTask(key, cell.name, seed, str(run_dir), str(log_dir), action, commands, expected))
    return cells, tasks, episodes


def _check_existing_run(run_dir: Path, cell: Cell, preset: str) -> None:
    path = RunDir(run_dir).config
    if not path.exists():
        return
    try:
        saved = json.loads(path.read_text())
    except (OSError, ValueError):
        return  # unreadable: the run starts afresh (--overwrite)
    if saved.get("algo") != cell.algo or saved.get("preset") != preset:
        raise ConfigError(f"{run_dir} holds a {saved.get('algo')} run of preset {saved.get('preset')}, but this grid "
                          f"runs {cell.algo} with preset {preset}: use another --out")


# ----------------------------------------------------------------------------- entry points
def run_grid(name: str, out_dir, opts: GridOptions, runner: Optional[CommandRunner] = None) -> Dict[str, Any]:
    """Run (or continue) grid ``name`` under ``out_dir``; returns the final grid.json content and,
    as ``planned``, the keys of the runs this invocation planned (the others' records are kept from
    the previous grid.json)."""
    from dreamer_sac.utils.machine import machine_description

    if name not in GRIDS:
        raise ConfigError(f"unknown experiment grid {name!r}: known {list(GRIDS)}")
    if opts.backend not in ("local", "ray"):
        raise ConfigError(f"--backend {opts.backend!r}: allowed values are ['local', 'ray']")
    if opts.backend == "ray":
        import_ray()  # fail before any work when Ray is missing
    spec = GRIDS[name]
    out_dir = Path(out_dir)
    previous = _read_previous(out_dir / GRID_FILE)
    if previous and (previous.get("experiment") != name or previous.get("preset") != opts.preset):
        raise ConfigError(f"{out_dir} holds the {previous.get('experiment')!r} grid of preset "
                          f"{previous.get('preset')!r}: use another --out for {name!r} with preset {opts.preset!r}")
    cells, tasks, episodes = plan(spec, out_dir, opts)
    out_dir.mkdir(parents=True, exist_ok=True)
    header = {
        "experiment": name, "description": spec.description, "preset": opts.preset, "seeds": parse_seeds(opts.seeds),
        "sets": list(opts.sets), "task_sets": task_sets(spec, opts.preset), "eval_sets": list(spec.eval_sets),
        "episodes": episodes, "minutes": opts.minutes,
        "backend": opts.backend, "workers": opts.workers, "machine": machine_description(),
        "cells": [{"name": c.name, "algo": c.algo, "overrides": dict(c.overrides), "label": c.label} for c in cells],
        "started": time.time(),
    }
    if previous:  # a grid continued with other cells or seeds keeps the records of the runs it does not plan
        header["seeds"] = sorted(set(header["seeds"]) | {int(s) for s in previous.get("seeds") or []})
        names = {c["name"] for c in header["cells"]}
        order = {c.name: i for i, c in enumerate(spec.cells)}  # the grid's own order of cells
        header["cells"] = sorted([c for c in previous.get("cells") or [] if c.get("name") not in names] + header["cells"],
                                 key=lambda c: order.get(c.get("name"), len(order)))
        header["started"] = previous.get("started", header["started"])
    state = GridState(out_dir / GRID_FILE, header, tasks, kept=(previous or {}).get("runs"))
    todo = [t for t in tasks if t.action != "skip"]
    print(f"[experiment] {name} ({opts.preset}, {len(cells)} cells x seeds {header['seeds']}) in {out_dir}: "
          f"{len(tasks) - len(todo)} finished, {len(todo)} to run", flush=True)
    try:
        if opts.backend == "ray":
            _run_ray(todo, opts.address, runner, state)
        else:
            _run_local(todo, opts.workers, runner, state)
    except KeyboardInterrupt:
        for key, run in state.data["runs"].items():
            if run["status"] in ("running", "pending"):
                run["status"] = "interrupted"
        state.write()
        raise
    print(f"[experiment] {name}: {state.counts()}; next: dreamer-sac report {out_dir}", flush=True)
    return dict(state.data, planned=[t.key for t in tasks])


def options_from_args(args) -> GridOptions:
    cells_env = os.environ.get(CELLS_ENV, "")
    cells = getattr(args, "cells", None) or ([c.strip() for c in cells_env.split(",") if c.strip()] or None)
    return GridOptions(preset=args.preset, seeds=args.seeds, sets=list(args.set or []), minutes=args.minutes,
                       episodes=args.episodes, workers=max(1, int(args.workers)), backend=args.backend,
                       address=args.address, cells=cells, device=getattr(args, "device", None))


def main(args) -> int:
    """``dreamer-sac experiment NAME ...``: 0 when every run finished, 1 when some failed."""
    if args.name == "bias":
        from dreamer_sac.experiments import bias

        return bias.main(args)
    data = run_grid(args.name, args.out, options_from_args(args))
    return 1 if any(data["runs"][k]["status"] == "failed" for k in data["planned"]) else 0
