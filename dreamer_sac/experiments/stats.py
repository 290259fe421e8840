"""Statistics for the report: percentile-bootstrap confidence intervals over seeds, and curves of
different seeds brought onto one step grid so they can be averaged point by point.

    mean, low, high = bootstrap_ci([371.0, 362.5, 380.1])        # 95% CI of the mean over seeds
    grid, ys = common_grid([(steps0, ret0), (steps1, ret1)])      # ys: (seeds, points)
    mean, low, high = bootstrap_ci(ys)                            # one interval per grid point
    diff, low, high = diff_ci(a, b)            # mean(b) - mean(a), seeds resampled within each arm
    d = mean_difference(a, b)                  # {"diff": mean(a) - mean(b), "low", "high"}; no interval under 2 seeds
    mean, low, high = paired_ci(x - y)         # mean of paired differences, units resampled
    rho = spearman(x, y); p = permutation_p(x, y)                 # rank correlation, its p-value
"""

from __future__ import annotations

import math
import warnings
from typing import Optional, Sequence, Tuple

import numpy as np


def bootstrap_ci(values, n: int = 2000, seed: int = 0, confidence: float = 0.95):
    """Mean over seeds and a percentile-bootstrap interval of that mean.

    ``values`` is 1-D (one number per seed) or 2-D (seeds, points): seeds are resampled with
    replacement ``n`` times (the same resampled seed sets for every point, so a curve's band is
    consistent along its length). NaNs are dropped per point. Returns ``(mean, low, high)`` as
    floats for 1-D input and as arrays of length ``points`` for 2-D input. One seed gives a
    zero-width interval; no finite value gives NaNs.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    arr = np.asarray(values, dtype=np.float64)
    scalar = arr.ndim == 1
    if scalar:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ValueError(f"values must be 1-D (seeds) or 2-D (seeds, points), got shape {arr.shape}")
    seeds, points = arr.shape
    if seeds == 0:
        nan = np.full(points, np.nan)
        mean = low = high = nan
    else:
        counts = np.isfinite(arr).sum(0)
        idx = np.random.default_rng(seed).integers(0, seeds, size=(n, seeds))  # resampled seed sets
        alpha = (1.0 - confidence) / 2.0
        with warnings.catch_warnings():  # all-NaN points / resamples are expected: they stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(arr, 0)
            boot = np.nanmean(arr[idx], axis=1)  # (n, points)
            low, high = np.nanquantile(boot, [alpha, 1.0 - alpha], axis=0)
            # a constant point gives exactly zero width (quantile interpolation could drift by an ulp)
            const = (counts > 0) & (np.nanmin(arr, 0) == np.nanmax(arr, 0))
        low = np.where(const, mean, low)
        high = np.where(const, mean, high)
    if scalar:
        return float(mean[0]), float(low[0]), float(high[0])
    return mean, low, high


def smooth(values: Sequence[float], window: int) -> np.ndarray:
    """Trailing running mean over the last ``window`` values (the first ones average what exists)."""
    y = np.asarray(values, dtype=np.float64)
    if window <= 1 or y.size == 0:
        return y
    csum = np.cumsum(np.insert(y, 0, 0.0))
    idx = np.arange(1, y.size + 1)
    start = np.maximum(idx - window, 0)
    return (csum[idx] - csum[start]) / (idx - start)


def common_grid(curves: Sequence[Tuple[Sequence[float], Sequence[float]]], num: int = 100,
                overlap: bool = True) -> Tuple[np.ndarray, np.ndarray]:
    """Interpolate each seed's curve ``(steps, values)`` onto one grid of ``num`` steps.

    With ``overlap`` the grid spans only the steps every seed covers (so every point averages all
    seeds); otherwise it spans their union and a seed is NaN outside its own range. Returns
    ``(grid (P,), values (seeds, P))``; curves with no point are dropped, and no usable curve
    gives empty arrays.
    """
    usable = []
    for xs, ys in curves:
        x = np.asarray(xs, dtype=np.float64)
        y = np.asarray(ys, dtype=np.float64)
        if x.shape != y.shape:
            raise ValueError(f"curve steps {x.shape} and values {y.shape} differ in shape")
        keep = np.isfinite(x) & np.isfinite(y)
        x, y = x[keep], y[keep]
        if x.size == 0:
            continue
        order = np.argsort(x, kind="stable")
        usable.append((x[order], y[order]))
    if not usable:
        return np.zeros(0), np.zeros((0, 0))
    starts = [x[0] for x, _ in usable]
    stops = [x[-1] for x, _ in usable]
    lo, hi = (max(starts), min(stops)) if overlap else (min(starts), max(stops))
    if hi < lo:  # the seeds share no step range: fall back to the union
        lo, hi = min(starts), max(stops)
        overlap = False
    grid = np.linspace(lo, hi, num) if hi > lo else np.array([lo])
    rows = []
    for x, y in usable:
        row = np.interp(grid, x, y)
        if not overlap:
            row = np.where((grid < x[0]) | (grid > x[-1]), np.nan, row)
        rows.append(row)
    return grid, np.stack(rows)


def fmt_ci(mean: float, low: float, high: float, digits: int = 1) -> str:
    """``"371.4 [360.2, 380.9]"``; a single seed (zero width) prints just the mean; NaN prints "n/a"."""
    if mean is None or not math.isfinite(mean):
        return "n/a"
    if not (math.isfinite(low) and math.isfinite(high)) or high - low == 0.0:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def finite_or_nan(value: Optional[float]) -> float:
    """JSON ``null`` (how the logger writes NaN/inf) and missing values as NaN."""
    if value is None:
        return float("nan")
    try:
        return float(value)
    except (TypeError, ValueError):
        return float("nan")


def diff_ci(a, b, n: int = 4000, seed: int = 0, confidence: float = 0.95) -> Tuple[float, float, float]:
    """``mean(b) - mean(a)`` and a percentile-bootstrap interval of it: each arm's seeds are
    resampled with replacement within the arm, ``n`` times (arm ``a`` first, from one generator
    seeded ``seed``). One value per arm gives a zero-width interval."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    if a.size == 0 or b.size == 0:
        raise ValueError(f"diff_ci needs a value in each arm, got {a.size} and {b.size}")
    rng = np.random.default_rng(seed)
    ia = rng.integers(0, len(a), (n, len(a)))
    ib = rng.integers(0, len(b), (n, len(b)))
    boot = b[ib].mean(1) - a[ia].mean(1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    return float(b.mean() - a.mean()), float(low), float(high)


def mean_difference(a, b, n: int = 10_000, seed: int = 0, min_seeds: int = 2) -> dict:
    """``mean(a) - mean(b)`` as ``{"diff", "low", "high"}`` with :func:`diff_ci`'s interval (``b``'s
    seeds resampled first). Everything is None while an arm is empty; the interval is None while an
    arm has fewer than ``min_seeds`` values, since resampling one seed gives no spread and the
    interval would then describe only the other arm's seeds."""
    a, b = np.asarray(a, dtype=np.float64).reshape(-1), np.asarray(b, dtype=np.float64).reshape(-1)
    if a.size == 0 or b.size == 0:
        return {"diff": None, "low": None, "high": None}
    if min(a.size, b.size) < min_seeds:
        return {"diff": float(a.mean() - b.mean()), "low": None, "high": None}
    diff, low, high = diff_ci(b, a, n=n, seed=seed)
    return {"diff": diff, "low": low, "high": high}


def paired_ci(differences, n: int = 10_000, seed: int = 0, confidence: float = 0.95) -> Tuple[float, float, float]:
    """Mean of per-unit (paired) differences and its percentile-bootstrap interval, units
    resampled with replacement (non-finite units dropped). Returns NaNs when none is finite."""
    d = np.asarray(differences, dtype=np.float64).reshape(-1)
    d = d[np.isfinite(d)]
    if d.size == 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, d.size, size=(n, d.size))
    boot = d[idx].mean(1)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.quantile(boot, [alpha, 1.0 - alpha])
    if d.min() == d.max():
        low = high = float(d[0])
    return float(d.mean()), float(low), float(high)


def average_ranks(x) -> np.ndarray:
    """Ranks 0..n-1 of ``x`` with ties sharing their mean rank (the ranks Spearman's rho uses)."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    starts = np.r_[0, np.flatnonzero(np.diff(xs)) + 1]
    ends = np.r_[starts[1:], xs.size]
    ranks = np.empty(xs.size)
    ranks[order] = np.repeat((starts + ends - 1) / 2.0, ends - starts)
    return ranks


def spearman(x, y) -> Optional[float]:
    """Spearman's rank correlation (Pearson's r of the average ranks); None when it is undefined
    (fewer than 3 finite pairs, or a constant side)."""
    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    ok = np.isfinite(x) & np.isfinite(y)
    if ok.sum() < 3:
        return None
    rx, ry = average_ranks(x[ok]), average_ranks(y[ok])
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = np.sqrt((rx * rx).sum() * (ry * ry).sum())
    return None if denom == 0 else float((rx * ry).sum() / denom)


def permutation_p(x, y, n: int = 10_000, seed: int = 0) -> Optional[float]:
    """Two-sided permutation p-value of Spearman's rho: the share of ``n`` random permutations of
    ``x`` over the pairs whose |rho| reaches the observed |rho| (with the observed one counted, so
    p >= 1/(n+1)). None when rho is undefined."""
    x, y = np.asarray(x, dtype=np.float64).reshape(-1), np.asarray(y, dtype=np.float64).reshape(-1)
    ok = np.isfinite(x) & np.isfinite(y)
    rho = spearman(x[ok], y[ok])
    if rho is None:
        return None
    rx, ry = average_ranks(x[ok]), average_ranks(y[ok])
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = np.sqrt((rx * rx).sum() * (ry * ry).sum())
    rng = np.random.default_rng(seed)
    perms = np.argsort(rng.random((n, rx.size)), axis=1)  # n independent permutations of the pairs
    rhos = (rx[perms] * ry).sum(1) / denom
    hits = int((np.abs(rhos) >= abs(rho) - 1e-12).sum())
    return (hits + 1) / (n + 1)
