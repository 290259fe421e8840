"""Reading the logs of runs and grids for the report: :class:`RunLog` (one run directory:
config, metrics, summary, evaluations), :class:`GridLog`, :func:`collect` and :func:`grouped`.
Part of :mod:`dreamer_sac.experiments.report`, which re-exports these names."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from dreamer_sac.experiments.stats import finite_or_nan
from dreamer_sac.utils.atomic import TMP_MARK
from dreamer_sac.utils.rundir import RunDir

REPORT_FILE = "report.md"
FIGURE_DIR = "figures"
RETURN_KEY = "train/episode/return"
STAT_KEYS = {"q_mean": "train/sac/q_mean", "q_std": "train/sac/q_std", "wm_loss": "train/wm/total_loss"}
STAT_TITLES = {"q_mean": "Q-value mean", "q_std": "Q-value std", "wm_loss": "World-model loss"}
LAST_FRACTION = 0.2  # Fig. 5 statistics: mean over the last 20% of training
SMOOTH_EPISODES = 10  # training curves: running mean over this many episodes per seed
_SEED_DIR = re.compile(r"^seed\d+$")
_MACHINE_LINE = re.compile(r"\[dreamer-sac\] machine: (.+)")


# ----------------------------------------------------------------------------- reading the logs
@dataclass
class RunLog:
    path: Path
    rel: str
    config: Dict[str, Any]
    metrics: List[Dict[str, Any]]
    summary: Optional[Dict[str, Any]]
    evals: Dict[str, Dict[str, Any]]
    gifs: List[Path]
    imaginations: List[Path] = field(default_factory=list)  # imagine_*.gif (dreamer-sac imagine)
    group: str = ""
    experiment: Optional[str] = None  # the grid it belongs to, if any
    status: Optional[str] = None  # from grid.json

    @property
    def algo(self) -> str:
        return str(self.config.get("algo", "?"))

    @property
    def seed(self) -> int:
        return int(self.config.get("seed", 0))

    @property
    def preset(self) -> str:
        return str(self.config.get("preset", "?"))

    @property
    def horizon(self) -> Optional[int]:
        return (self.config.get("dreamer_sac") or {}).get("horizon")

    @property
    def final_step(self) -> int:
        if self.summary and "counters" in self.summary:
            return int(self.summary["counters"].get("step", 0))
        return max((r["step"] for r in self.metrics), default=0)

    def series(self, key: str) -> Tuple[np.ndarray, np.ndarray]:
        pts = [(r["step"], finite_or_nan(r[key])) for r in self.metrics if key in r]
        if not pts:
            return np.zeros(0), np.zeros(0)
        steps, values = zip(*pts)
        return np.asarray(steps, np.float64), np.asarray(values, np.float64)

    def wall_minutes(self, steps: np.ndarray) -> np.ndarray:
        """Training wall time (minutes) at the given env steps, interpolated from the periodic
        ``train/wall_time`` lines (evaluation pauses included, as the trainer measures it)."""
        at, wall = self.series("train/wall_time")
        keep = np.isfinite(wall)
        if not keep.any():
            return np.full(np.shape(steps), np.nan)
        return np.interp(steps, np.concatenate([[0.0], at[keep]]), np.concatenate([[0.0], wall[keep]])) / 60.0

    def final_return(self, scenarios: str = "test") -> float:
        """Final evaluation return: eval_<set>.json, else the training run's final eval, else the
        last eval/ line of the metrics."""
        if scenarios in self.evals:
            return finite_or_nan(self.evals[scenarios].get("summary", {}).get("return_mean"))
        if scenarios == "test" and self.summary and self.summary.get("final_eval"):
            return finite_or_nan(self.summary["final_eval"].get("return_mean"))
        if scenarios == "test":
            _, values = self.series("eval/return_mean")
            if values.size:
                return float(values[-1])
        return float("nan")

    def eval_value(self, label: str, key: str) -> Optional[float]:
        """``summary[key]`` of ``eval_<label>.json`` as a float; None if absent or not finite."""
        value = ((self.evals.get(label) or {}).get("summary") or {}).get(key)
        return None if value is None or not np.isfinite(float(value)) else float(value)

    def late_mean(self, key: str, fraction: float = LAST_FRACTION) -> float:
        """Mean of a metric over the last ``fraction`` of training (the last line if none falls there)."""
        steps, values = self.series(key)
        keep = np.isfinite(values)
        steps, values = steps[keep], values[keep]
        if not values.size:
            return float("nan")
        late = steps >= (1.0 - fraction) * max(self.final_step, steps[-1])
        return float(values[late].mean() if late.any() else values[-1])


def _read_json(path: Path) -> Optional[Dict[str, Any]]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _visible(path: Path, root: Path) -> bool:
    """Not inside a temporary (half-written) or checkpoint directory."""
    parts = path.relative_to(root).parts
    return not any(TMP_MARK in p or p in RunDir.INTERNAL_DIRS + (FIGURE_DIR,) for p in parts)


def _rel(path: Path, root: Path) -> str:
    rel = path.relative_to(root).as_posix()
    return rel if rel else "."


def load_run(path: Path, root: Path) -> Optional[RunLog]:
    from dreamer_sac.training.logger import read_metrics

    run = RunDir(path)
    config = _read_json(run.config)
    if config is None:
        return None
    metrics: List[Dict[str, Any]] = []
    if run.metrics.exists():
        try:
            metrics = read_metrics(path, strict=False)
        except OSError:
            metrics = []
    evals = {}
    for p in run.eval_jsons():
        data = _read_json(p)
        if data is not None and isinstance(data.get("summary"), dict):
            # keyed by the file's label: eval_test_best.json / eval_test_stochastic.json hold the same
            # scenarios as eval_test.json and must not replace it
            evals[RunDir.eval_label(p)] = data
    return RunLog(path=path, rel=_rel(path, root), config=config, metrics=metrics,
                  summary=_read_json(run.summary), evals=evals, gifs=run.eval_videos(),
                  imaginations=run.imagine_videos())


@dataclass
class GridLog:
    path: Path
    rel: str
    data: Dict[str, Any]

    @property
    def experiment(self) -> str:
        return str(self.data.get("experiment", "?"))

    @property
    def cell_order(self) -> List[str]:
        return [c["name"] for c in self.data.get("cells", [])]

    def labels(self) -> Dict[str, str]:
        return {c["name"]: c.get("label") or c["name"] for c in self.data.get("cells", [])}


@dataclass
class Logs:
    root: Path
    runs: List[RunLog]
    grids: List[GridLog]
    biases: List[Tuple[str, Dict[str, Any]]]
    machines: List[str] = field(default_factory=list)

    def of_experiment(self, name: str) -> List[RunLog]:
        return [r for r in self.runs if r.experiment == name]


def collect(root) -> Logs:
    """Every run, grid and bias analysis under ``root``, runs grouped (see the module docstring)."""
    root = Path(root)
    run_dirs = sorted({p.parent for p in root.rglob(RunDir.CONFIG) if _visible(p, root)})
    runs = [r for r in (load_run(p, root) for p in run_dirs) if r is not None]
    grids = []
    for p in sorted(root.rglob("grid.json")):
        data = _read_json(p) if _visible(p, root) else None
        if data is not None:
            grids.append(GridLog(p.parent, _rel(p.parent, root), data))
    by_path = {r.path.resolve(): r for r in runs}
    experiments = [g.experiment for g in grids]
    for g in grids:
        # two grids of one experiment (say a cpu and a paper horizon grid) keep their cells apart
        prefix = f"{g.rel}/" if experiments.count(g.experiment) > 1 else ""
        for key, info in (g.data.get("runs") or {}).items():
            run = by_path.get((g.path / info.get("dir", key)).resolve())
            if run is not None:
                run.group = prefix + str(info.get("cell", key.split("/")[0]))
                run.experiment = g.experiment
                run.status = info.get("status")
    for r in runs:
        if not r.group:
            if _SEED_DIR.match(r.path.name) and r.path != root:
                r.group = _rel(r.path.parent, root)
                r.group = r.algo if r.group == "." else r.group
            else:
                r.group = r.algo if r.rel == "." else r.rel
    biases = []
    for p in sorted(root.rglob("bias.json")):
        data = _read_json(p) if _visible(p, root) else None
        if data is not None and "depth" in data:
            biases.append((_rel(p.parent, root), data))
    logs = Logs(root, runs, grids, biases)
    logs.machines = _machines(logs)
    return logs


def _machines(logs: Logs) -> List[str]:
    """Machine descriptions from grid.json, train_summary.json, bias.json or a training log's machine line."""
    found: List[str] = []
    for g in logs.grids:
        found.append(g.data.get("machine"))
    for r in logs.runs:
        if r.summary:
            found.append(r.summary.get("machine"))
    for _where, b in logs.biases:
        found.append(b.get("machine"))
    for p in sorted(logs.root.rglob("*.log")):
        if not _visible(p, logs.root):
            continue
        try:
            with open(p, encoding="utf-8", errors="replace") as f:
                head = [next(f, "") for _ in range(40)]
        except OSError:
            continue
        for line in head:
            m = _MACHINE_LINE.search(line)
            if m:
                found.append(m.group(1).strip())
    out: List[str] = []
    for m in found:
        if m and m not in out:
            out.append(str(m))
    return out


def grouped(runs: Iterable[RunLog], order: Sequence[str] = ()) -> Dict[str, List[RunLog]]:
    """Runs by group, groups in ``order`` first, then by name; seeds sorted."""
    out: Dict[str, List[RunLog]] = {}
    for r in runs:
        out.setdefault(r.group, []).append(r)
    rank = {name: i for i, name in enumerate(order)}
    keys = sorted(out, key=lambda k: (rank.get(k, len(rank)), k))
    return {k: sorted(out[k], key=lambda r: (r.seed, r.rel)) for k in keys}
