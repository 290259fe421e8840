"""The report's figures (matplotlib, Agg): training curves, the horizon sweep, the bias plots.
Part of :mod:`dreamer_sac.experiments.report`, which re-exports these names."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from dreamer_sac.experiments import paper_numbers as paper
from dreamer_sac.experiments.stats import bootstrap_ci, common_grid, finite_or_nan, smooth
from dreamer_sac.utils.atomic import TMP_MARK
from dreamer_sac.experiments.report_logs import RETURN_KEY, STAT_KEYS, STAT_TITLES, LAST_FRACTION, SMOOTH_EPISODES, RunLog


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
                         labels: Optional[Dict[str, str]] = None, x: str = "step", key: str = RETURN_KEY,
                         ylabel: str = "episode return", window: int = SMOOTH_EPISODES) -> Optional[Path]:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4.2))
    drawn = 0
    for i, (name, runs) in enumerate(groups.items()):
        runs = [r for r in runs if np.isfinite(r.series(key)[1]).any()]
        if not runs:
            continue
        curve = training_curve(runs, key=key, window=window, x=x)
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
        if key == RETURN_KEY and name == algo and algo in paper.FINAL_RETURN:
            ax.axhline(paper.FINAL_RETURN[algo], color=color, linestyle=":", linewidth=1)
        drawn += 1
    if not drawn:
        plt.close(fig)
        return None
    ax.set_xlabel("environment step" if x == "step" else "training wall time (min)")
    ax.set_ylabel(ylabel)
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
