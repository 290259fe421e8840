"""Model bias of the world model along open-loop rollouts (paper Sec. 4.5, Fig. 6).

Trajectories (replay windows that stay inside one episode) are filtered with the posterior; from
the state at a start row the world model is rolled forward through the PRIOR with exactly the
recorded actions, and compared with the posterior of the real continuation, depth by depth::

    window row  0 .. c-2   c-1 = s      s+1              ...   s+H
    real        context    post_s       post_{s+1}       ...   post_{s+H}      observe(o, a) over the window
    predicted              post_s       img(post_s, a_s) ...   img(., a_{s+H-1})
    depth                  0            1                ...   H
    reward      real r_{s+k} (replay R_eff + R_lane + R_term)  vs  reward_heads(feat_pred_k, a_{s+k})

Depth 0 is the start state itself, so its cosine similarity is exactly 1. The rollout never sees
the observations after row s (DreamerV3's open-loop ``report`` is the template).

    dreamer-sac experiment bias --run RUN --out DIR     ->  DIR/bias.json, DIR/figures/bias_*.png
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict, Iterator, List, Optional

import numpy as np
import torch

from dreamer_sac.agents import registry
from dreamer_sac.config import ConfigError, parse_set_args
from dreamer_sac.experiments import paper_numbers
from dreamer_sac.experiments.imagination import rollout
from dreamer_sac.experiments.stats import paired_ci
from dreamer_sac.utils.atomic import atomic_write_json
from dreamer_sac.utils.rundir import RunDir

BIAS_FILE = "bias.json"
RARE_NEGATIVE = -10.0  # a reward below this is a terminal penalty (collision, out of road: -40)
HISTOGRAM_WINDOWS = 512  # the per-window reward lists kept in bias.json (the paper's 512)


def _cosine(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Cosine similarity over the last dim, in float64 as a.b / sqrt(|a|^2 |b|^2): for a == b this
    is exactly 1.0 (sqrt of a correctly rounded square returns the operand), so depth 0 is exact."""
    a, b = a.double(), b.double()
    denom = torch.sqrt((a * a).sum(-1) * (b * b).sum(-1))
    ratio = (a * b).sum(-1) / denom.clamp_min(1e-300)
    return torch.where(denom > 0, ratio, (a == b).all(-1).double())  # zero vectors: 1 if both are


def _windows(replay, length: int, count: int, seed: int, batch_size: int, device) -> Iterator[Any]:
    """SequenceBatches of distinct windows of ``length`` rows inside one episode (no is_last in
    the window, no is_first after its first row), in a seeded random order, ``count`` in all."""
    first, last = replay.oldest, replay.total_added - length  # inclusive range of window starts
    if last < first:
        raise ValueError(f"replay holds {len(replay)} rows, fewer than one window of {length}")
    order = first + np.random.default_rng(seed).permutation(last - first + 1)
    found = 0
    for i in range(0, order.size, batch_size):
        batch = replay.gather(order[i: i + batch_size], length, device)
        ok = (batch.is_last.amax(1) < 0.5) & (batch.is_first[:, 1:].amax(1) < 0.5)
        keep = torch.nonzero(ok).flatten()[: count - found]
        if keep.numel():
            found += keep.numel()
            yield type(batch)(**{k: v[keep] for k, v in batch.as_dict().items()})
        if found >= count:
            return


@torch.no_grad()
def analyze_model_bias(agent_or_world_model, replay, num_trajectories: int = paper_numbers.BIAS_TRAJECTORIES,
                       horizon: int = paper_numbers.BIAS_HORIZON, seed: int = 0, context: int = 5,
                       sample: bool = False, batch_size: int = 64) -> Dict[str, Any]:
    """Per-depth discrepancy between open-loop world-model rollouts and the real trajectories.

    Args:
        agent_or_world_model: a :class:`WorldModel`, or an agent holding one as ``.world_model``.
        replay: a :class:`SequenceReplay` (e.g. ``SequenceReplay.from_dir(RUN/replay)``).
        num_trajectories: windows to use (fewer if the replay holds fewer valid ones).
        horizon: rollout depth H.
        seed: seeds the choice of windows (the replay's own sampler is not touched).
        context: posterior rows up to and including the start row (burn-in of the filter).
        sample: sample the latents (as in training) instead of taking their modes.
        batch_size: windows per forward pass.

    Returns a JSON-able dict; every per-depth entry is a list of length H + 1 (index = depth):
    ``cosine_deter`` / ``cosine_feature`` (mean over trajectories, and ``*_std``),
    ``reward_mae`` (mean |r_pred - r_real|, and ``reward_mae_std``), ``reward_real_mean/std``,
    ``reward_pred_mean/std``, ``reward_real`` / ``reward_pred``: per depth the list of the first
    :data:`HISTOGRAM_WINDOWS` trajectories' rewards (for histograms), and ``tests``
    (:func:`bias_tests`: the per-window differences claim 6 is judged on, with intervals).
    """
    wm = getattr(agent_or_world_model, "world_model", agent_or_world_model)
    for name in ("observe", "imagine_step", "feature", "reward"):
        if not hasattr(wm, name):
            raise TypeError(f"{type(agent_or_world_model).__name__} has no world model (no .{name}): the model-bias "
                            f"analysis needs dreamer-sac or dreamerv3")
    if horizon < 1 or context < 1 or num_trajectories < 1:
        raise ValueError(f"horizon, context and num_trajectories must be >= 1, got {horizon}, {context}, {num_trajectories}")
    was_training = getattr(wm, "training", False)
    if hasattr(wm, "eval"):
        wm.eval()
    device = getattr(wm, "device", torch.device("cpu"))
    # head_input='next_state': the reward of row s+k is read from the state of row s+k+1, so the
    # rollout (and the window) reaches one row further
    extra = int(getattr(getattr(wm, "cfg", None), "head_input", "state_action") == "next_state")
    s, length = context - 1, context + horizon + extra
    cos_h: List[torch.Tensor] = []
    cos_f: List[torch.Tensor] = []
    r_real: List[torch.Tensor] = []
    r_pred: List[torch.Tensor] = []
    try:
        for batch in _windows(replay, length, num_trajectories, seed, batch_size, device):
            post, _prior = wm.observe(batch.image, batch.vector, batch.action, batch.is_first, sample=sample)
            action = batch.action.to(device, torch.float32)
            # the state of row s+k from the state of row s+k-1 and a_{s+k-1}, open loop: (N, H+1)
            pred = rollout(wm, post[:, s], action[:, s: s + horizon + extra], sample=sample)
            real = post[:, s: s + horizon + 1]
            feat_pred_all = wm.feature(pred)  # (N, H+1+extra)
            feat_real, feat_pred = wm.feature(real), feat_pred_all[:, :horizon + 1]
            cos_h.append(_cosine(real.deter, pred.deter[:, :horizon + 1]))
            cos_f.append(_cosine(feat_real, feat_pred))
            nxt = feat_pred_all[:, 1:] if extra else None
            r_pred.append(wm.reward(feat_pred, action[:, s: s + horizon + 1], nxt).double())
            r_real.append(batch.reward[:, s: s + horizon + 1].to(device).double())
    finally:
        if was_training:
            wm.train()
    if not cos_h:
        raise ValueError(f"the replay holds no window of {length} rows inside one episode "
                         f"(context {context} + horizon {horizon}); use a smaller horizon or context")
    ch, cf = torch.cat(cos_h).cpu().numpy(), torch.cat(cos_f).cpu().numpy()
    rr, rp = torch.cat(r_real).cpu().numpy(), torch.cat(r_pred).cpu().numpy()
    err = np.abs(rp - rr)
    n = ch.shape[0]
    result: Dict[str, Any] = {
        "num_trajectories": int(n), "requested_trajectories": int(num_trajectories), "horizon": int(horizon),
        "context": int(context), "sample": bool(sample), "seed": int(seed), "depth": list(range(horizon + 1)),
        "cosine_deter": _col(ch.mean(0)), "cosine_deter_std": _col(ch.std(0)),
        "cosine_feature": _col(cf.mean(0)), "cosine_feature_std": _col(cf.std(0)),
        "reward_mae": _col(err.mean(0)), "reward_mae_std": _col(err.std(0)),
        "reward_real_mean": _col(rr.mean(0)), "reward_real_std": _col(rr.std(0)),
        "reward_pred_mean": _col(rp.mean(0)), "reward_pred_std": _col(rp.std(0)),
        "reward_real": [_col(rr[:HISTOGRAM_WINDOWS, k], 6) for k in range(horizon + 1)],
        "reward_pred": [_col(rp[:HISTOGRAM_WINDOWS, k], 6) for k in range(horizon + 1)],
        "histogram_windows": int(min(n, HISTOGRAM_WINDOWS)),
        "tests": bias_tests(ch, cf, err, rr, rp),
    }
    return result


def _ci(values: np.ndarray) -> Dict[str, Any]:
    mean, low, high = paired_ci(values, n=10_000, seed=0)
    return {"mean": _col([mean])[0], "low": _col([low])[0], "high": _col([high])[0], "n": int(np.isfinite(values).sum())}


def bias_tests(cos_deter: np.ndarray, cos_feature: np.ndarray, reward_error: np.ndarray, reward_real: np.ndarray,
               reward_pred: np.ndarray, rare: float = RARE_NEGATIVE) -> Dict[str, Any]:
    """The numbers the reproduction's claim 6 is judged on (results/reproduction/plan.md), each a
    mean over windows with a 95% bootstrap interval (windows resampled, 10,000 times, seed 0).

    Inputs are (windows, H + 1) arrays, column = depth. With d1 = depth 1 and dH = the last depth:

    - ``cosine_deter_change`` / ``cosine_feature_change``: per window cos[dH] - cos[d1] (the
      similarity falls with depth when the interval lies below 0);
    - ``reward_mae_change``: per window |err|[dH] - |err|[d1] (grows when above 0);
    - ``rare_negative_share_diff``: per window 1[r_pred[dH] < rare] - 1[r_real[dH] < rare]: the
      predicted distribution gives rare negative rewards more mass than the real one when above 0
      (depth H only: a window lies inside one episode, so a real terminal row can only be its last);
      with ``rare_negative_pred_share`` / ``rare_negative_real_share`` beside it;
    - ``rare_negative_pred_minus_real``: r_pred - r_real on the rows whose real reward is below
      ``rare`` (any depth), reported without a verdict.
    """
    last = cos_deter.shape[1] - 1
    if last < 1:
        raise ValueError("the bias tests need a horizon of at least 1")
    pred_rare = (reward_pred[:, last] < rare).astype(np.float64)
    real_rare = (reward_real[:, last] < rare).astype(np.float64)
    rare_rows = reward_real < rare
    return {
        "depths": [1, int(last)], "rare_threshold": float(rare),
        "cosine_deter_change": _ci(cos_deter[:, last] - cos_deter[:, 1]),
        "cosine_feature_change": _ci(cos_feature[:, last] - cos_feature[:, 1]),
        "reward_mae_change": _ci(reward_error[:, last] - reward_error[:, 1]),
        "rare_negative_share_diff": _ci(pred_rare - real_rare),
        "rare_negative_pred_share": float(pred_rare.mean()), "rare_negative_real_share": float(real_rare.mean()),
        "rare_negative_real_rows": int(rare_rows.sum()),
        "rare_negative_pred_minus_real": _ci((reward_pred - reward_real)[rare_rows]),
    }


def _col(values: np.ndarray, digits: Optional[int] = None) -> List[Optional[float]]:
    """Plain floats for JSON; a non-finite value (a diverged model) becomes null."""
    out: List[Optional[float]] = []
    for v in np.asarray(values, dtype=np.float64).tolist():
        if not math.isfinite(v):
            out.append(None)
        else:
            out.append(round(v, digits) if digits is not None else v)
    return out


# ----------------------------------------------------------------------------- experiment entry
_OPTIONS = {"horizon": int, "trajectories": int, "context": int, "seed": int, "batch_size": int,
            "sample": lambda v: str(v).lower() in ("1", "true", "yes", "on")}


def _options(sets) -> Dict[str, Any]:
    """``--set`` of the bias experiment: horizon=5 trajectories=512 context=5 seed=0 sample=false."""
    opts = {"horizon": paper_numbers.BIAS_HORIZON, "trajectories": paper_numbers.BIAS_TRAJECTORIES, "context": 5,
            "seed": 0, "batch_size": 64, "sample": False}
    for key, value in parse_set_args(sets or []).items():
        if key not in _OPTIONS:
            raise ConfigError(f"--set {key}: the bias experiment takes {sorted(_OPTIONS)}")
        try:
            opts[key] = _OPTIONS[key](value)
        except ValueError:
            raise ConfigError(f"--set {key}={value!r}: expected an integer") from None
    return opts


def find_bias_run(out_dir: Path) -> Optional[Path]:
    """The run a grid output's bias analysis uses by default: A3 (= the paper's Dreamer-SAC) seed 0,
    else dreamer-sac seed 0 of the compare grid, else H5 seed 0, else the first dreamer-sac run."""
    out_dir = Path(out_dir)
    for key in ("A3/seed0", "dreamer-sac/seed0", "H5/seed0", "."):
        cand = out_dir / key
        if RunDir(cand).config.exists() and RunDir(cand).checkpoints.is_dir():
            return cand
    for cfg_path in sorted(out_dir.rglob(RunDir.CONFIG)):
        try:
            algo = json.loads(cfg_path.read_text()).get("algo")
        except (OSError, ValueError):
            continue
        if algo in registry.world_model_algos() and RunDir(cfg_path.parent).checkpoints.is_dir():
            return cfg_path.parent
    return None


def load_replay(run_dir: Path):
    """The run's saved replay, in a buffer sized to what was saved (not to the training capacity)."""
    from dreamer_sac.replay import SequenceReplay

    directory = RunDir(run_dir).replay
    if not directory.is_dir():
        raise ConfigError(f"{run_dir} has no replay/ directory: the model-bias analysis reads the run's replay")
    manifest = SequenceReplay.read_manifest(directory)
    return SequenceReplay.from_dir(directory, capacity=int(manifest.get("size", 0)) or None)


def main(args) -> int:
    """``dreamer-sac experiment bias [--run RUN] --out DIR [--set horizon=5 --set trajectories=512]``."""
    from dreamer_sac.utils.machine import machine_description
    from dreamer_sac.training.run import load_agent

    out_dir = Path(args.out)
    run = Path(args.run) if getattr(args, "run", None) else find_bias_run(out_dir)
    if run is None:
        raise ConfigError(f"no trained dreamer-sac run under {out_dir}: pass --run RUN (a run directory)")
    opts = _options(getattr(args, "set", []))
    cfg, agent, step, run_dir = load_agent(run, device=getattr(args, "device", None))
    replay = load_replay(run_dir)
    print(f"[bias] {cfg.algo} run {run_dir} (preset {cfg.preset}, step {step}), replay of {len(replay)} rows; "
          f"{opts['trajectories']} trajectories, horizon {opts['horizon']}", flush=True)
    result = analyze_model_bias(agent, replay, num_trajectories=opts["trajectories"], horizon=opts["horizon"],
                                seed=opts["seed"], context=opts["context"], sample=opts["sample"],
                                batch_size=opts["batch_size"])
    result.update(run=str(run_dir), algo=cfg.algo, preset=cfg.preset, run_seed=cfg.seed, step=step,
                  machine=machine_description())
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out_dir / BIAS_FILE, result)
    from dreamer_sac.experiments.report import plot_bias

    figures = plot_bias(result, out_dir / "figures")
    print("depth  cos(h)  cos(feat)  |r_pred - r_real|")
    for k in result["depth"]:
        print(f"{k:5d}  {_fmt(result['cosine_deter'][k])}  {_fmt(result['cosine_feature'][k])}     "
              f"{_fmt(result['reward_mae'][k])}")
    tests = result["tests"]
    print(f"per window, mean [95% interval]: depth {tests['depths'][1]} minus depth 1, and at depth {tests['depths'][1]} "
          f"the predicted minus the real share of rewards below {tests['rare_threshold']:g}")
    for key in ("cosine_feature_change", "cosine_deter_change", "reward_mae_change", "rare_negative_share_diff"):
        v = tests[key]
        print(f"  {key:26s} {_fmt(v['mean'])} [{_fmt(v['low'])}, {_fmt(v['high'])}] over {v['n']} windows")
    print(f"wrote {out_dir / BIAS_FILE} and {', '.join(str(f) for f in figures)}")
    return 0


def _fmt(v: Optional[float]) -> str:
    return "  n/a " if v is None else f"{v:.3f}"
