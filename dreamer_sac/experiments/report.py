"""``dreamer-sac report DIR``: every figure and table of the paper's Sec. 4 from the logs in DIR.

Reads only logs -- ``config.json``, ``metrics.jsonl``, ``train_summary.json``, ``eval_*.json``,
``grid.json``, ``bias.json`` (and links ``eval_*.gif``) -- anywhere under DIR, which may be a grid
output, a single run, or a folder of runs. Writes ``DIR/report.md`` and ``DIR/figures/*.png``.
Every paper table is printed with the paper's numbers (:mod:`paper_numbers`) in a column beside
ours; means over seeds carry a 95% percentile-bootstrap interval (:mod:`stats`). A section whose
logs are missing is skipped with a one-line note.

Runs are grouped by their grid cell (``grid.json``); a run outside a grid is grouped by its folder
(``X/seed<k>`` -> ``X``) or, for DIR itself, by its algorithm.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

import numpy as np

from dreamer_sac.experiments import paper_numbers as paper
from dreamer_sac.training.evaluation import END_STATES
from dreamer_sac.experiments.stats import bootstrap_ci, common_grid, finite_or_nan, fmt_ci, smooth
from dreamer_sac.utils.atomic import TMP_MARK, atomic_write_text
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
            evals[str(data.get("scenarios") or RunDir.eval_label(p))] = data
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


# ----------------------------------------------------------------------------- figures
def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}{TMP_MARK}{path.suffix}")
    fig.savefig(tmp, dpi=110)
    tmp.replace(path)
    _pyplot().close(fig)
    return path


def training_curve(runs: Sequence[RunLog], key: str = RETURN_KEY, window: int = SMOOTH_EPISODES, x: str = "step"):
    """(x, mean, low, high) of ``key`` over seeds: each seed smoothed over ``window`` points
    and interpolated onto the x range all seeds cover, then a bootstrap CI per point.
    ``x="step"`` (env steps) or ``"wall"`` (training wall time in minutes)."""
    curves = []
    for r in runs:
        steps, values = r.series(key)
        keep = np.isfinite(values)
        xs = steps[keep] if x == "step" else r.wall_minutes(steps[keep])
        if keep.any() and np.isfinite(xs).all():
            curves.append((xs, smooth(values[keep], window)))
    grid, ys = common_grid(curves)
    if not grid.size:
        return None
    mean, low, high = bootstrap_ci(ys)
    return grid, mean, low, high


def plot_training_curves(groups: Dict[str, List[RunLog]], path: Path, title: str,
                         labels: Optional[Dict[str, str]] = None, x: str = "step") -> Optional[Path]:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    drawn = 0
    for i, (name, runs) in enumerate(groups.items()):
        curve = training_curve(runs, x=x)
        if curve is None:
            continue
        steps, mean, low, high = curve
        color = f"C{i % 10}"
        label = f"{(labels or {}).get(name, name)} (n={len(runs)})"
        if steps.size == 1:
            ax.errorbar(steps, mean, yerr=[mean - low, high - mean], fmt="o", color=color, label=label)
        else:
            ax.plot(steps, mean, color=color, label=label)
            ax.fill_between(steps, low, high, color=color, alpha=0.2, linewidth=0)
        algo = runs[0].algo
        if name == algo and algo in paper.FINAL_RETURN:
            ax.axhline(paper.FINAL_RETURN[algo], color=color, linestyle=":", linewidth=1)
        drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment step" if x == "step" else "training wall time (min)")
    ax.set_ylabel("episode return")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_horizon(rows: List[Dict[str, Any]], path: Path) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    hs = np.array([r["horizon"] for r in rows], np.float64)
    mean = np.array([r["return"][0] for r in rows])
    err = np.array([[r["return"][0] - r["return"][1], r["return"][2] - r["return"][0]] for r in rows]).T
    ax.errorbar(hs, mean, yerr=err, fmt="-o", capsize=3, label="ours (mean, 95% CI)")
    ph = sorted(paper.HORIZON_RETURN)
    ax.plot(ph, [paper.HORIZON_RETURN[h] for h in ph], "kx", markersize=8, label="paper (quoted values)")
    ax.set_xlabel("rollout horizon H")
    ax.set_ylabel("final test return")
    ax.set_title("Return vs rollout horizon (paper Fig. 4)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_horizon_stats(rows: List[Dict[str, Any]], path: Path) -> Path:
    plt = _pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    hs = [r["horizon"] for r in rows]
    for ax, key in zip(axes, STAT_KEYS):
        m = np.array([r[key][0] for r in rows])
        err = np.array([[r[key][0] - r[key][1], r[key][2] - r[key][0]] for r in rows]).T
        ax.errorbar(hs, m, yerr=err, fmt="-o", capsize=3)
        ax.set_xlabel("rollout horizon H")
        ax.set_title(f"{STAT_TITLES[key]} (last {int(100 * LAST_FRACTION)}% of training)", fontsize=9)
        ax.grid(alpha=0.3)
    fig.suptitle("Training statistics vs rollout horizon (paper Fig. 5)", fontsize=10)
    return _save(fig, path)


def _floats(values: Sequence[Optional[float]]) -> np.ndarray:
    return np.array([finite_or_nan(v) for v in values], np.float64)


def _bias_panel(ax, result: Dict[str, Any], series: Sequence[Tuple[str, str]], paper_key: str, ylabel: str) -> None:
    """Per-depth means with a ±1 std band over trajectories, and the paper's quoted points."""
    depth = np.asarray(result["depth"])
    for key, label in series:
        m = _floats(result[key])
        sd = _floats(result.get(key + "_std", [0.0] * len(m)))
        ax.plot(depth, m, "-o", label=label)
        ax.fill_between(depth, m - sd, m + sd, alpha=0.15, linewidth=0)
    quoted = paper.BIAS[paper_key]
    ax.plot(sorted(quoted), [quoted[d] for d in sorted(quoted)], "kx", markersize=8, label="paper")
    ax.set_xlabel("rollout depth")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)


def plot_bias(result: Dict[str, Any], fig_dir: Path, suffix: str = "") -> List[Path]:
    """Fig. 6: cosine similarity and reward MAE vs depth; real vs predicted reward histograms."""
    plt = _pyplot()
    fig_dir = Path(fig_dir)
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.8))
    _bias_panel(ax1, result, (("cosine_deter", "ours: hidden state h"), ("cosine_feature", "ours: feature [h, z]")),
                "cosine_deter", "cosine similarity real vs predicted")
    _bias_panel(ax2, result, (("reward_mae", "ours"),), "reward_mae", "|r_pred - r_real|")
    fig.suptitle(f"Model bias over {result.get('num_trajectories', '?')} replay trajectories (paper Fig. 6)", fontsize=10)
    curves = _save(fig, fig_dir / f"bias_curves{suffix}.png")

    shown = [d for d in result["depth"] if d >= 1] or list(result["depth"])
    fig, axes = plt.subplots(1, len(shown), figsize=(2.6 * len(shown), 3.0), squeeze=False)
    for ax, d in zip(axes[0], shown):
        real, pred = _floats(result["reward_real"][d]), _floats(result["reward_pred"][d])
        both = np.concatenate([real[np.isfinite(real)], pred[np.isfinite(pred)]])
        bins = np.linspace(both.min(), both.max(), 31) if both.size and both.max() > both.min() else 30
        ax.hist(real[np.isfinite(real)], bins=bins, alpha=0.5, label="real", log=True)
        ax.hist(pred[np.isfinite(pred)], bins=bins, alpha=0.5, label="predicted", log=True)
        ax.set_title(f"depth {d}", fontsize=9)
        ax.set_xlabel("reward")
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Real vs predicted reward distribution per rollout depth", fontsize=10)
    hist = _save(fig, fig_dir / f"bias_hist{suffix}.png")
    return [curves, hist]


# ----------------------------------------------------------------------------- tables
def _ci_of(values: Sequence[float]) -> Tuple[float, float, float]:
    return bootstrap_ci(np.asarray(values, np.float64))


def _paper_cell(value: Optional[float], digits: int) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


EVAL_COLUMNS = (("return_mean", "Return", 1), ("success_rate", "Success", 2), ("collision_per_km", "Collision (/km)", 2),
                ("out_of_road_per_km", "Out-of-road (/km)", 2), ("avg_speed_kmh", "Avg speed (km/h)", 1),
                ("avg_distance_m", "Avg dist (m)", 1), ("max_distance_m", "Max dist (m)", 1))


def _eval_values(runs: Sequence[RunLog], scenarios: str, key: str) -> List[float]:
    return [finite_or_nan(r.evals[scenarios]["summary"].get(key)) for r in runs if scenarios in r.evals]


def _paper_algo(name: str, runs: Sequence[RunLog]) -> Optional[str]:
    """The paper row a group stands for: a method's default configuration (compare cell or lone run)."""
    algo = runs[0].algo
    if algo not in paper.FINAL_RETURN:
        return None
    if all(r.experiment == "compare" for r in runs) or (name == algo and all(r.experiment is None for r in runs)):
        return algo
    return None


# ----------------------------------------------------------------------------- the report
class Report:
    def __init__(self, logs: Logs):
        self.logs = logs
        self.root = logs.root
        self.fig_dir = self.root / FIGURE_DIR
        self.parts: List[str] = []
        self.skipped: List[str] = []
        self.figures: List[Path] = []

    # helpers
    def add(self, text: str) -> None:
        """One markdown block (heading, paragraph, list or table); blocks are separated by a blank line."""
        self.parts.append(text.strip("\n"))

    def skip(self, section: str, why: str) -> None:
        self.skipped.append(section)
        self.add(f"_Skipped: {why}._")

    def figure(self, path: Optional[Path], caption: str) -> None:
        if path is None:
            return
        self.figures.append(path)
        self.add(f"![{caption}]({path.relative_to(self.root).as_posix()})\n\n*{caption}*")

    # sections
    def header(self) -> None:
        logs = self.logs
        presets = sorted({r.preset for r in logs.runs} | {str(g.data.get("preset")) for g in logs.grids if g.data.get("preset")})
        self.add(f"# Dreamer-SAC report: `{self.root.name or self.root}`")
        self.add("Generated by `dreamer-sac report` from the logs only (config.json, metrics.jsonl, train_summary.json, "
                 "eval_*.json, grid.json, bias.json). Intervals are 95% percentile-bootstrap intervals of the mean "
                 "over seeds (2000 resamples); a single seed shows its value alone. Paper numbers: "
                 "/work/shared/paper/dreamer-sac.tex Sec. 4 (40k env steps, `paper` preset).")
        bullets = [f"- **Preset:** {', '.join(f'`{p}`' for p in presets) or 'unknown'}"
                   + ("" if presets == ["paper"] else " (numbers are not expected to match the paper's unless the "
                                                      "preset is `paper`)"),
                   f"- **Machine:** {'; '.join(logs.machines) if logs.machines else 'not recorded in these logs'}"]
        grids = ", ".join(f"`{g.experiment}` in `{g.rel}` (seeds: {g.data.get('seeds')})" for g in logs.grids)
        bullets.append(f"- **Runs:** {len(logs.runs)}" + (f"; grids: {grids}" if grids else ""))
        if logs.biases:
            bullets.append(f"- **Model-bias analyses:** {', '.join(f'`{w}/bias.json`' for w, _ in logs.biases)}")
        self.add("\n".join(bullets))

    def runs_table(self) -> None:
        self.add("## Runs")
        if not self.logs.runs:
            self.skip("runs", "no run directory (a folder with config.json) under this directory")
            return
        rows = []
        for r in sorted(self.logs.runs, key=lambda r: (r.experiment or "", r.group, r.seed)):
            counters = (r.summary or {}).get("counters", {})
            steps_s = r.series("train/steps_per_s")[1]
            wall = counters.get("wall_time")
            rows.append([f"`{r.rel}`", r.group, r.algo, r.preset, r.seed, counters.get("step", r.final_step),
                         counters.get("updates", "—"), f"{wall / 60:.1f}" if wall is not None else "—",
                         f"{np.nanmean(steps_s):.1f}" if steps_s.size and np.isfinite(steps_s).any() else "—",
                         (r.summary or {}).get("stop_reason", "unfinished"), r.status or "—",
                         ", ".join(sorted(r.evals)) or "—"])
        self.add(_table(["Run", "Group", "Algo", "Preset", "Seed", "Env steps", "Updates", "Wall (min)", "Steps/s",
                         "Stop", "Grid status", "Evals"], rows))
        failed = [(g, k, v) for g in self.logs.grids for k, v in (g.data.get("runs") or {}).items() if v.get("status") == "failed"]
        lines = []
        for g, key, info in failed:
            last = (info.get("stderr_tail") or "").strip().splitlines()[-1:] or ["(no stderr)"]
            lines.append(f"- failed: `{g.rel}/{key}` in {info.get('failed_phase')} (rc {info.get('returncode')}): "
                         f"`{last[0][:200]}`")
        self.add("\n".join(lines))

    def training_curves(self) -> None:
        self.add("## Training curves (paper Fig. 3)")
        sets: List[Tuple[str, List[RunLog], Sequence[str], Dict[str, str]]] = []
        for g in self.logs.grids:
            runs = [r for r in self.logs.runs if r.experiment == g.experiment and r.path.is_relative_to(g.path)]
            if runs:
                sets.append((f"{g.experiment}", runs, g.cell_order, g.labels()))
        loose = [r for r in self.logs.runs if r.experiment is None]
        if loose:
            sets.append(("runs", loose, (), {}))
        drawn = False
        for name, runs, order, labels in sets:
            groups = grouped(runs, order)
            path = plot_training_curves(groups, self.fig_dir / f"training_{_slug(name)}.png",
                                        f"Training return ({name}), mean and 95% CI over seeds", labels)
            if path is not None:
                drawn = True
                self.figure(path, f"Training episode return vs env step ({name}); each seed smoothed over "
                                  f"{SMOOTH_EPISODES} episodes; dotted lines: the paper's final returns")
            if len(groups) > 1:  # the same curves at equal wall time (the cpu presets' fair comparison)
                wall = plot_training_curves(groups, self.fig_dir / f"training_{_slug(name)}_wall.png",
                                            f"Training return vs wall time ({name})", labels, x="wall")
                if wall is not None:
                    self.figure(wall, f"The same runs against training wall time ({name}), for the comparison "
                                      "at equal wall time on this machine")
        if not drawn:
            self.skip("training curves", f"no `{RETURN_KEY}` in any metrics.jsonl")
            return
        rows = []
        for name, runs, order, labels in sets:
            for group, gruns in grouped(runs, order).items():
                late = [r.late_mean(RETURN_KEY, 0.1) for r in gruns]
                test = [r.final_return("test") for r in gruns]
                key = _paper_algo(group, gruns)
                rows.append([group, len(gruns), fmt_ci(*_ci_of(late)), fmt_ci(*_ci_of(test)),
                             _paper_cell(paper.FINAL_RETURN.get(key) if key else None, 1)])
        self.add("Final return: training episodes of the last 10% of steps, and the final deterministic evaluation "
                 "on the test scenarios, beside the paper's final returns (Sec. 4.2).")
        self.add(_table(["Group", "Seeds", "Train return (last 10%)", "Test return", "Paper"], rows))

    def evaluations(self) -> None:
        self.add("## Evaluation")
        sets = sorted({s for r in self.logs.runs for s in r.evals})
        if not sets:
            self.skip("evaluation", "no eval_*.json (run `dreamer-sac eval RUN --scenarios test`)")
            return
        for scenarios in sets:
            runs = [r for r in self.logs.runs if scenarios in r.evals]
            rows = []
            for group, gruns in grouped(runs, self._order()).items():
                episodes = int(np.nansum(_eval_values(gruns, scenarios, "episodes")))
                rows.append([group, len(gruns), episodes] + [fmt_ci(*_ci_of(_eval_values(gruns, scenarios, k)), d)
                                                             for k, _title, d in EVAL_COLUMNS])
            self.add(f"### `{scenarios}` scenarios (deterministic policy)")
            task = next((r.evals[scenarios].get("task") for r in runs if r.evals[scenarios].get("task")), None)
            if task:
                self.add(f"Road `{task.get('map')}`, map seeds {task['seeds'][0]}-{task['seeds'][1]}, traffic density "
                         f"{task.get('traffic_density')}, horizon {task.get('horizon')}"
                         + (f", MetaDrive options `{json.dumps(task['metadrive'])}`" if task.get("metadrive") else "")
                         + (f" (overrides: `{' '.join(task['overrides'])}`)" if task.get("overrides") else "") + ".")
            self.add(_table(["Group", "Seeds", "Episodes"] + [t for _k, t, _d in EVAL_COLUMNS], rows))
            ends = [(group, gruns) for group, gruns in grouped(runs, self._order()).items()
                    if any("end_time_out" in r.evals[scenarios]["summary"] for r in gruns)]
            if ends:
                self.add("How the episodes ended (share of episodes, mean over seeds):")
                self.add(_table(["Group"] + [k.replace("_", " ") for k in END_STATES],
                                [[group] + [f"{100 * np.nanmean(_eval_values(gruns, scenarios, f'end_{k}')):.0f}%"
                                            for k in END_STATES] for group, gruns in ends]))

    def table2(self) -> None:
        self.add("## Table 2: generalization on the long road (`long` scenarios)")
        runs = [r for r in self.logs.runs if "long" in r.evals]
        if not runs:
            self.skip("Table 2", "no eval_long.json (run `dreamer-sac experiment compare`)")
            return
        header = ["Method", "Seeds"]
        for _key, title in paper.TABLE2_METRICS.items():
            header += [title, "paper"]
        rows = []
        for group, gruns in grouped(runs, self._order()).items():
            key = _paper_algo(group, gruns)
            row = [group, len(gruns)]
            for metric in paper.TABLE2_METRICS:
                digits = 2 if metric.endswith("per_km") else 1
                row.append(fmt_ci(*_ci_of(_eval_values(gruns, "long", metric)), digits))
                row.append(_paper_cell(paper.TABLE2.get(key, {}).get(metric) if key else None, digits))
            rows.append(row)
        self.add(_table(header, rows))

    def horizon(self) -> None:
        self.add("## Effect of the rollout horizon (paper Figs. 4 and 5)")
        runs = self.logs.of_experiment("horizon")
        if not runs:  # runs outside a grid: the default Dreamer-SAC config at several horizons
            runs = [r for r in self.logs.runs if r.experiment is None and r.algo == "dreamer-sac" and _is_default_mix(r)]
            if len({r.horizon for r in runs}) < 2:
                runs = []
        if not runs:
            self.skip("horizon", "no horizon grid (run `dreamer-sac experiment horizon`)")
            return
        by_h: Dict[int, List[RunLog]] = {}
        for r in runs:
            if r.horizon is not None:
                by_h.setdefault(int(r.horizon), []).append(r)
        rows = []
        for h in sorted(by_h):
            hr = by_h[h]
            row = {"horizon": h, "seeds": len(hr), "return": _ci_of([r.final_return("test") for r in hr])}
            for key, metric in STAT_KEYS.items():
                row[key] = _ci_of([r.late_mean(metric) for r in hr])
            rows.append(row)
        self.figure(plot_horizon(rows, self.fig_dir / "horizon_return.png"),
                    "Final test return vs rollout horizon H (mean, 95% CI over seeds); crosses: the paper's quoted values")
        self.figure(plot_horizon_stats(rows, self.fig_dir / "horizon_stats.png"),
                    f"Q-value mean, Q-value std and world-model loss vs H, averaged over the last "
                    f"{int(100 * LAST_FRACTION)}% of training")
        table = [[r["horizon"], r["seeds"], fmt_ci(*r["return"]),
                  _paper_cell(paper.HORIZON_RETURN.get(r["horizon"]), 1),
                  fmt_ci(*r["q_mean"], 2), fmt_ci(*r["q_std"], 2), fmt_ci(*r["wm_loss"], 1)] for r in rows]
        self.add(_table(["H", "Seeds", "Test return", "Paper", "Q mean", "Q std", "WM loss"], table))

    def table3(self) -> None:
        self.add("## Table 3: ablations")
        runs = self.logs.of_experiment("ablation")
        if not runs:
            self.skip("Table 3", "no ablation grid (run `dreamer-sac experiment ablation`)")
            return
        rows = []
        for row_id, spec in paper.TABLE3.items():
            gruns = [r for r in runs if r.group.split("/")[-1] == row_id]
            ours = fmt_ci(*_ci_of([r.final_return("test") for r in gruns])) if gruns else "not run"
            rows.append([row_id, spec["horizon"], "yes" if spec["use_real"] else "no", " + ".join(spec["grad_heads"]),
                         spec["td_target"], spec["latent"], len(gruns), ours, _paper_cell(spec["return"], 1)])
        self.add(_table(["ID", "H", "Real data", "Gradient heads", "TD target", "Latent", "Seeds", "Return (test)",
                         "Paper"], rows))

    def bias(self) -> None:
        self.add("## Model bias in rollouts (paper Fig. 6)")
        if not self.logs.biases:
            self.skip("model bias", "no bias.json (run `dreamer-sac experiment bias --run RUN --out DIR`)")
            return
        for i, (where, b) in enumerate(self.logs.biases):
            suffix = "" if len(self.logs.biases) == 1 else f"_{_slug(where)}"
            self.add(f"From `{where}/bias.json`: {b.get('algo', '?')} run `{b.get('run', '?')}` (step {b.get('step', '?')}), "
                     f"{b.get('num_trajectories')} replay trajectories, context {b.get('context')}, "
                     f"{'sampled' if b.get('sample') else 'mode'} latents, exactly the recorded actions.")
            curves, hist = plot_bias(b, self.fig_dir, suffix)
            self.figure(curves, "Cosine similarity of real vs predicted latents, and reward MAE, vs rollout depth "
                                "(bands: ±1 std over trajectories); crosses: the paper's quoted values")
            self.figure(hist, "Real vs predicted reward distributions per depth (log counts)")
            rows = []
            for d in b["depth"]:
                rows.append([d, _num(b["cosine_deter"][d], 3), _num(b["cosine_feature"][d], 3),
                             _paper_cell(paper.BIAS["cosine_deter"].get(d), 3), _num(b["reward_mae"][d], 3),
                             _paper_cell(paper.BIAS["reward_mae"].get(d), 3), _num(b["reward_real_std"][d], 3),
                             _num(b["reward_pred_std"][d], 3)])
            self.add(_table(["Depth", "cos(h)", "cos(feature)", "paper cos", "Reward MAE", "paper MAE",
                             "std r_real", "std r_pred"], rows))
            self.add("Depth 0 is the start state itself. The RSSM's h_{t+1} = f(h_t, z_t, a_t) is shared by prior "
                     "and posterior, so cos(h) is 1 at depth 1 as well; the paper's first-step value is best "
                     "compared with cos(feature).")

    def gifs(self) -> None:
        self.add("## Driving videos and world-model imagination")
        runs = [r for r in self.logs.runs if r.gifs or r.imaginations]
        if not runs:
            self.skip("videos", "no eval_*.gif or imagine_*.gif (made by `dreamer-sac eval RUN --video` and "
                                "`dreamer-sac imagine RUN`)")
            return
        for r in runs:
            cells, heads = [], []
            for g in r.gifs:
                rel = g.relative_to(self.root).as_posix()
                heads.append(f"driving, `{g.stem[len('eval_'):]}` scenarios (first episode)")
                cells.append(f"![{r.group} seed {r.seed} driving]({rel})<br>[{rel}]({rel})")
            for g in r.imaginations:
                rel = g.relative_to(self.root).as_posix()
                meta = _read_json(g.with_suffix(".json")) or {}
                what = (f"context {meta.get('context')}, {meta.get('horizon')} open-loop steps, "
                        f"|r_pred - r_real| {meta.get('reward_mae', float('nan')):.3f}/step") if meta else "open loop"
                heads.append(f"imagination, `{RunDir.eval_label(g)}` ({what})")
                cells.append(f"![{r.group} seed {r.seed} imagination]({rel})<br>[{rel}]({rel})")
            self.add(f"{r.group} seed {r.seed}:")
            self.add(_table(heads, [cells]))
        if any(r.imaginations for r in runs):
            self.add("Imagination: real top-down frames (top) above the world model's (bottom) from the same start; "
                     "the first frames are the filtered context (posterior reconstructions), then the model "
                     "rolls forward open loop under the real actions without seeing another observation. "
                     "Beneath: real vs predicted reward per open-loop step.")

    def _order(self) -> List[str]:
        order: List[str] = []
        for g in self.logs.grids:
            order += g.cell_order
        return order

    def render(self) -> str:
        self.header()
        for section in (self.runs_table, self.training_curves, self.evaluations, self.table2, self.horizon,
                        self.table3, self.bias, self.gifs):
            section()
        if self.skipped:
            self.add(f"_Sections without logs here: {', '.join(self.skipped)}._")
        return "\n\n".join(p for p in self.parts if p) + "\n"


def _is_default_mix(r: RunLog) -> bool:
    ds, wm = r.config.get("dreamer_sac") or {}, r.config.get("world_model") or {}
    return (ds.get("use_real", True) and ds.get("td_target", "nstep") == "nstep" and wm.get("latent", "discrete") == "discrete"
            and len(wm.get("grad_heads", ("decoder", "reward", "cont"))) == 3 and r.horizon is not None)


def _num(v: Optional[float], digits: int) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{digits}f}"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "root"


def write_report(directory) -> Tuple[Path, List[Path]]:
    """Write ``DIR/report.md`` and its figures; returns (report path, figure paths)."""
    root = Path(directory)
    if not root.is_dir():
        from dreamer_sac.config import ConfigError

        raise ConfigError(f"{root} is not a directory")
    report = Report(collect(root))
    text = report.render()
    path = root / REPORT_FILE
    atomic_write_text(path, text)
    return path, report.figures


def main(args) -> int:
    path, figures = write_report(args.dir)
    print(f"wrote {path} ({len(figures)} figures under {path.parent / FIGURE_DIR})")
    return 0
