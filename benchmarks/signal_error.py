"""Issue 46: does an uncertainty signal of the world model predict its real error, depth by depth?

On real replay windows of a trained run (the model-bias analysis' windows and open-loop rollouts,
``dreamer_sac/experiments/bias.py``), the world model is rolled forward through the prior with the
recorded actions from the start row s; at every depth k each available signal of
:meth:`WorldModel.uncertainty` is computed at the predicted state and compared with the real error::

    window row   0 .. s-1    s = context-1      s+1               ...   s+H
    real         context     post_s             post_{s+1}        ...   post_{s+H}       observe(o, a) over the window
    predicted                post_s             img(post_s, a_s)  ...   img(., a_{s+H-1})
    depth k                  0                  1                 ...   H
    signal                   u(h_0)             u(h_1)            ...   u(h_H)           entropy | disagreement | kl_head
    errors                   |r_pred_k - r_{s+k}|,  1 - cos(feat_pred_k, feat(post_{s+k}))

and the Spearman rank correlation between signal and error is reported per depth and pooled over
depths 1..H (the pooled number is what a threshold over every step of a rollout acts on). The
signals use the recorded actions here, the actor's in training.

    python benchmarks/signal_error.py --run RUN --out OUT.json [--horizon 15 --trajectories 512 --context 5]
                                      [--fit-heads 5 --fit-steps 3000]

A signal is available when the run's world model has its heads (``disagreement``:
world_model.prior_heads >= 2; ``kl_head``: world_model.kl_head); ``entropy`` always is. A run
trained without them (the fixed-horizon runs) gets them fitted post hoc on its frozen model with
``--fit-heads K`` (:func:`fit_uncertainty_heads`; the heads read a detached h, so the fit optimises
exactly their training losses), and all three signals are compared on one model.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# run as a script, this folder leads sys.path; its module names may shadow the standard library's
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
sys.path.insert(0, str(ROOT))

from dreamer_sac.experiments.stats import average_ranks, spearman  # noqa: E402,F401  (signal_error.spearman)


def fit_uncertainty_heads(agent_or_world_model, replay, prior_heads: int = 5, kl_head: bool = True,
                          steps: int = 3000, batch_rows: int = 1024, window: int = 64, max_rows: int = 60_000,
                          lr: float = 3e-4, seed: int = 0) -> Dict[str, Any]:
    """Give a trained world model the uncertainty heads it was trained without, fitted post hoc.

    The heads read a detached h and never shape the representation (``WorldModel._loss``), so
    fitting them afterwards on the frozen model optimises exactly their training losses: the K
    extra priors' dynamics term KL(sg(q_t) || p_i(. | sg(h_t))) with free nats, and the KL head's
    symlog MSE to KL(q_t || sg(p_t)). The posteriors of up to ``max_rows`` replay rows (windows of
    ``window`` rows, filtered from each window's first row) are computed once; the heads are then
    trained on random row batches of ``batch_rows`` for ``steps`` Adam steps. Heads the model
    already has are kept (not refitted). Returns the fit's record (losses at start and end)."""
    import torch

    from dreamer_sac.world_model.distributions import symlog
    from dreamer_sac.world_model.networks import MLP
    from dreamer_sac.world_model.rssm import PriorEnsemble

    wm = getattr(agent_or_world_model, "world_model", agent_or_world_model)
    rssm, cfg = wm.rssm, wm.cfg
    device = getattr(wm, "device", torch.device("cpu"))
    gen = torch.Generator().manual_seed(seed)
    new = []
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        if prior_heads >= 2 and rssm.prior_ensemble is None and rssm.discrete:  # disagreement: discrete latent
            rssm.prior_ensemble = PriorEnsemble(prior_heads, cfg.deter, cfg.prior_head_units or cfg.hidden,
                                                rssm.dist.stats_dim).to(device)
            new.append("prior_heads")
        if kl_head and rssm.kl_head is None:
            rssm.kl_head = MLP(cfg.deter, 1, cfg.hidden, 1).to(device)
            new.append("kl_head")
    record: Dict[str, Any] = {"fitted": new, "steps": int(steps), "batch_rows": int(batch_rows), "lr": float(lr),
                              "prior_heads": int(rssm.prior_ensemble.heads) if rssm.prior_ensemble is not None else 0}
    if not new:
        return record
    # the posteriors of the replay's rows, once (frozen model)
    first, last = replay.oldest, replay.total_added - window
    starts = np.arange(first, max(first, last) + 1, window)[: max(1, max_rows // window)]
    deter, logits, kl_rep = [], [], []
    was_training = wm.training
    wm.eval()
    with torch.no_grad():
        for i in range(0, starts.size, 16):
            b = replay.gather(starts[i: i + 16], window, device)
            post, prior = wm.observe(b.image, b.vector, b.action, b.is_first, sample=False)
            _dyn, rep = rssm.kl_balanced(post, prior)
            deter.append(post.deter.reshape(-1, post.deter.shape[-1]))
            logits.append(post.logits.reshape(-1, *post.logits.shape[-2:]))
            kl_rep.append(rep.reshape(-1))
    if was_training:
        wm.train()
    deter, logits, kl_rep = torch.cat(deter), torch.cat(logits), torch.cat(kl_rep)
    params = [q for name in new for q in (rssm.prior_ensemble if name == "prior_heads" else rssm.kl_head).parameters()]
    opt = torch.optim.Adam(params, lr=lr)

    def losses(idx):
        out = {}
        if "prior_heads" in new:
            stats = rssm.ensemble_stats(deter[idx])
            kl = rssm.dist.kl(logits[idx].unsqueeze(-3), stats["logits"])  # (rows, K)
            out["prior_heads"] = torch.clamp(kl, min=cfg.free_nats).mean()
        if "kl_head" in new:
            out["kl_head"] = (rssm.kl_prediction(deter[idx]) - symlog(kl_rep[idx])).pow(2).mean()
        return out

    probe = torch.randint(0, deter.shape[0], (min(4096, deter.shape[0]),), generator=gen)
    with torch.no_grad():
        record["loss_start"] = {k: float(v) for k, v in losses(probe).items()}
    for _ in range(steps):
        idx = torch.randint(0, deter.shape[0], (batch_rows,), generator=gen)
        opt.zero_grad(set_to_none=True)
        sum(losses(idx).values()).backward()
        opt.step()
    with torch.no_grad():
        record["loss_end"] = {k: float(v) for k, v in losses(probe).items()}
    record["rows"] = int(deter.shape[0])
    return record


def signal_error(agent_or_world_model, replay, horizon: int = 15, num_trajectories: int = 512, seed: int = 0,
                 context: int = 5, batch_size: int = 64, sample: bool = False) -> Dict[str, Any]:
    """Per depth k = 0..H: the mean of each signal and of both real errors, and the rank
    correlations signal vs error (per depth and pooled over k >= 1). JSON-able."""
    import torch

    from dreamer_sac.experiments.bias import _col, _cosine, _windows
    from dreamer_sac.experiments.imagination import rollout

    wm = getattr(agent_or_world_model, "world_model", agent_or_world_model)
    if not hasattr(wm, "uncertainty"):
        raise TypeError(f"{type(agent_or_world_model).__name__} has no world model with uncertainty signals")
    if horizon < 1 or context < 1 or num_trajectories < 1:
        raise ValueError(f"horizon, context and num_trajectories must be >= 1, got {horizon}, {context}, {num_trajectories}")
    signals = list(wm.available_signals())
    was_training = wm.training
    wm.eval()
    # head_input='next_state': the reward of depth k is read at depth k+1 (as in the bias analysis)
    extra = int(wm.cfg.head_input == "next_state")
    s, length = context - 1, context + horizon + extra
    cols: Dict[str, List[torch.Tensor]] = {name: [] for name in [*signals, "reward_error", "cosine_error"]}
    try:
        with torch.no_grad():
            for batch in _windows(replay, length, num_trajectories, seed, batch_size, wm.device):
                post, _prior = wm.observe(batch.image, batch.vector, batch.action, batch.is_first, sample=sample)
                action = batch.action.to(wm.device, torch.float32)
                pred = rollout(wm, post[:, s], action[:, s: s + horizon + extra], sample=sample)
                feat_all = wm.feature(pred)
                feat_pred, feat_real = feat_all[:, :horizon + 1], wm.feature(post[:, s: s + horizon + 1])
                nxt = feat_all[:, 1:] if extra else None
                r_pred = wm.reward(feat_pred, action[:, s: s + horizon + 1], nxt).double()
                r_real = batch.reward[:, s: s + horizon + 1].to(wm.device).double()
                cols["reward_error"].append((r_pred - r_real).abs())
                cols["cosine_error"].append(1.0 - _cosine(feat_real, feat_pred))
                deter = pred.deter[:, :horizon + 1]
                for name in signals:  # depth 0 too: the prior at the start's h, as imagination's u_0
                    cols[name].append(wm.uncertainty(deter, name).double())
    finally:
        if was_training:
            wm.train()
    if not cols["reward_error"]:
        raise ValueError(f"the replay holds no window of {length} rows inside one episode "
                         f"(context {context} + horizon {horizon}); use a smaller horizon or context")
    arr = {k: torch.cat(v).cpu().numpy() for k, v in cols.items()}  # each (N, H + 1)
    depth = list(range(horizon + 1))
    correlation: Dict[str, Dict[str, Any]] = {}
    for name in signals:
        correlation[name] = {}
        for err in ("reward_error", "cosine_error"):
            u, e = arr[name], arr[err]
            correlation[name][err] = {
                "pooled": spearman(u[:, 1:], e[:, 1:]),  # depths 1..H
                "per_depth": [spearman(u[:, k], e[:, k]) for k in depth],
            }
    return {
        "num_trajectories": int(arr["reward_error"].shape[0]), "requested_trajectories": int(num_trajectories),
        "horizon": int(horizon), "context": int(context), "seed": int(seed), "sample": bool(sample), "depth": depth,
        "signals": signals,
        "signal_mean": {name: _col(arr[name].mean(0)) for name in signals},
        "reward_error_mean": _col(arr["reward_error"].mean(0)), "cosine_error_mean": _col(arr["cosine_error"].mean(0)),
        "spearman": correlation,
        # one number per signal: rank correlation with |r_pred - r_real|, pooled over depths 1..H
        "signal_error_rank_correlation": {name: correlation[name]["reward_error"]["pooled"] for name in signals},
    }


def main(argv: Optional[Sequence[str]] = None) -> int:
    from dreamer_sac.experiments.bias import load_replay
    from dreamer_sac.training.run import load_agent
    from dreamer_sac.utils.atomic import atomic_write_json
    from dreamer_sac.utils.machine import machine_description

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", required=True, help="a trained run directory (config.json, checkpoints/, replay/)")
    ap.add_argument("--out", required=True, help="the JSON file to write")
    ap.add_argument("--horizon", type=int, default=15, help="rollout depth H (default 15, the adaptive arm's H_max)")
    ap.add_argument("--trajectories", type=int, default=512)
    ap.add_argument("--context", type=int, default=5, help="posterior rows up to and including the start row")
    ap.add_argument("--seed", type=int, default=0, help="seeds the choice of windows")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--device", default=None)
    ap.add_argument("--fit-heads", type=int, default=0, metavar="K",
                    help="fit K >= 2 extra prior heads and a KL head post hoc on the frozen model when the run has "
                         "none (fit_uncertainty_heads), so all three signals are compared on one model")
    ap.add_argument("--fit-steps", type=int, default=3000)
    args = ap.parse_args(argv)
    cfg, agent, step, run_dir = load_agent(Path(args.run), device=args.device)
    replay = load_replay(run_dir)
    fit = None
    if args.fit_heads:
        if args.fit_heads < 2:
            ap.error("--fit-heads K needs K >= 2 (disagreement is among the K heads)")
        fit = fit_uncertainty_heads(agent, replay, prior_heads=args.fit_heads, steps=args.fit_steps,
                                    lr=float(cfg.world_model.lr), seed=args.seed)
        print(f"[signal_error] heads fitted post hoc: {fit}")
    result = signal_error(agent, replay, horizon=args.horizon, num_trajectories=args.trajectories, seed=args.seed,
                          context=args.context, batch_size=args.batch_size)
    result.update(run=str(run_dir), algo=cfg.algo, preset=cfg.preset, run_seed=cfg.seed, step=step,
                  machine=machine_description(), heads_fitted_post_hoc=fit)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out, result)
    print(f"[signal_error] {run_dir} step {step}: {result['num_trajectories']} windows, H = {args.horizon}")
    for name in result["signals"]:
        sp = result["spearman"][name]
        print(f"  {name:13s} rho(|r err|) = {_fmt(sp['reward_error']['pooled'])}   "
              f"rho(1 - cos) = {_fmt(sp['cosine_error']['pooled'])}")
    print(f"wrote {out}")
    return 0


def _fmt(v: Optional[float]) -> str:
    return "  n/a" if v is None else f"{v:+.3f}"


if __name__ == "__main__":
    raise SystemExit(main())
