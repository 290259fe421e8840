"""Dreamer-SAC (paper Sec. 3.4, Algorithm 1): SAC on world-model latents, from real transitions
and short imagined rollouts started at every posterior state of the batch.

One iteration (:meth:`DreamerSACAgent.update`):

1. sample B segments of T rows from the real replay; update the world model on them;
2. take the posterior state at every (b, t) -- except the final observation of a terminated
   episode, where the reward and continue heads were never trained (``mask_terminal_starts``;
   the paper is silent) -- stop gradient, and roll out H steps through the prior with the current
   actor, predicting reward (sum of the three heads, R_term decoded as the two-hot mixture's
   mean) and continue, batched over all starts at once;
3. critic rows = real transitions (one-step target, Eq. 18, or with ``real_nstep=n`` the n-step
   return along the segment; not in the paper) U imagined transitions (n-step target to the end of
   the rollout, Eq. 19, or one-step for ablation A7);
4. actor and alpha losses on the states of both sources; Polyak update of the target critics.
   Every row weighs 1 (the paper); ``imagined_weighting='reach'`` weighs imagined row k by
   prod_{j<k} c_j in the critic, actor and alpha losses;
5. the imagined data is local to this call and is discarded when it returns.
   ``actor_critic_updates=U`` repeats steps 2-4 U times on the same world-model batch (the paper: 1).

Real : imagined = (B*(T-1) valid rows) : (B*T*H) ~ 1 : H by construction.

Time alignment of the rows used for real transitions (see dreamer_sac/data.py)::

    row      t          t+1
    state    s_t        s_{t+1}      posterior features of rows t and t+1 (same episode by layout)
    action   a_t                     stored on row t
    reward   r_t = R_eff+R_lane+R_term of row t
    cont     c_t = 1 - terminated_t (a truncation keeps c_t = 1 and bootstraps from s_{t+1})
    used if  is_last[t] == 0 and t + 1 < T

With ``real_nstep = n > 1`` the target of row t follows the stored rows for m steps::

    row      t        t+1        ...   t+m-1        t+m
    reward   r_t      r_{t+1}    ...   r_{t+m-1}
    target   y_t = sum_{i<m} g^i (prod_{j<i} c_{t+j}) r_{t+i} + g^m (prod_{j<m} c_{t+j}) V(s_{t+m})
             m = min(n, linked rows from t): it stops at an episode's final observation (row L,
             bootstrapped there on a time-out, zeroed by c = 0 on a termination) and at row T-1

Imagined rollout of length H from start s_0 = sg(posterior(b, t))::

    k        0      1      ...   H-1      H
    state    s_0    s_1    ...   s_{H-1}  s_H
    action   a_0    a_1    ...   a_{H-1}  (a_H ~ pi inside V(s_H))
    reward   r_0    r_1    ...   r_{H-1}           r_k = reward_heads(s_k, a_k)
    cont     c_0    c_1    ...   c_{H-1}           c_k = P(continue | s_k, a_k)
    target   y_k = sum_{i<N_k} g^i (prod_{j<i} c_{k+j}) r_{k+i} + g^{N_k} (prod_{j<N_k} c_{k+j}) V(s_H),  N_k = H - k

Adaptive horizon (``horizon_mode='adaptive'``, not in the paper; docs/adaptive_horizon.md): the
rollout runs up to H_max = ``max_horizon`` steps; each start stops at S = the first k whose signal
u_k (of state s_k; u_0 at the start's h_0) exceeds the threshold tau, and Eq. 19 bootstraps there::

    k        0      1      ...   S-1       S       ...   L         (L <= H_max: the loop ends once every rollout stopped)
    signal   u_0    u_1    ...   u_{S-1}   u_S > tau
    kept     yes    yes    ...   yes       no      ...             critic, actor and alpha rows
    target   y_k with N_k = S - k, bootstrap V(s_S)                 (targets.stopped_nstep_targets)

    tau <- ema * tau + (1 - ema) * factor * quantile_q(u_0 over the batch's starts)   (per rollout batch)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Dict, Mapping, Optional

import torch

from dreamer_sac.agents.config import DreamerSACConfig, SACConfig
from dreamer_sac.agents.sac import SAC, SACRows  # SACRows: re-exported (it lived here)
from dreamer_sac.agents.targets import (imagined_nstep_targets, imagined_onestep_targets, one_step_target,
                                        real_nstep_targets, rollout_stops, rollout_weights, stopped_nstep_targets)
from dreamer_sac.agents.world_model_agent import ImaginationPolicy, Rollout, WorldModelAgent
from dreamer_sac.data import SequenceBatch, start_mask
from dreamer_sac.utils import timing
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.rssm import RSSMState


@dataclass(frozen=True)
class RealTransitions:
    """The real transitions of a (B, T) batch, each flattened to (N, .) over the valid rows:
    ``state`` s_t (N, F), ``action`` a_t (N, A), ``reward`` r_t (N,), ``cont`` c_t = 1 - terminated_t
    (N,), ``next_state`` s_{t+1} (N, F)."""

    state: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    cont: torch.Tensor
    next_state: torch.Tensor


@dataclass
class AdaptiveRollout(Rollout):
    """A :class:`Rollout` of the adaptive horizon with L <= H_max steps: ``signal`` (L+1, N) the
    uncertainty u_k of each state, ``stops`` (N,) long in [0, L] (``targets.rollout_stops``),
    ``threshold`` the tau applied (0-dim), ``reference`` this batch's factor-free quantile of u_0."""

    signal: torch.Tensor = None
    stops: torch.Tensor = None
    threshold: torch.Tensor = None
    reference: torch.Tensor = None


class HorizonThreshold:
    """The adaptive horizon's threshold, smoothed over rollout batches (MACURA-style)::

        tau_1 = factor * q_1,   tau_i = ema * tau_{i-1} + (1 - ema) * factor * q_i,   q_i = quantile(u_0 of batch i)

    State is one 0-dim tensor (checkpointed by the agent's ``extra_state``)."""

    def __init__(self, quantile: float, factor: float, ema: float):
        self.quantile, self.factor, self.ema = float(quantile), float(factor), float(ema)
        self.value: Optional[torch.Tensor] = None

    @torch.no_grad()
    def update(self, start_signal: torch.Tensor):
        """Fold this batch's u_0 (any shape) in; returns (tau, reference quantile), 0-dim tensors."""
        flat = start_signal.detach().reshape(-1).float()
        ref = torch.quantile(flat, self.quantile)
        new = self.factor * ref
        self.value = new if self.value is None else self.ema * self.value.to(new.device) + (1.0 - self.ema) * new
        return self.value, ref


def transition_links(batch: SequenceBatch, device) -> torch.Tensor:
    """(B, T-1) bool: row t carries a real transition to row t+1. Row t counts when it is not a
    final-observation row and row t+1 does not start a new episode (the latter only happens after
    an episode was cut off, e.g. by a dead simulator)."""
    return ((batch.valid[:, :-1] > 0.5) & (batch.is_first[:, 1:] < 0.5)).to(device)


def real_transitions(feat: torch.Tensor, batch: SequenceBatch) -> RealTransitions:
    """Rows t = 0..T-2 with a transition (``transition_links``): (s_t, a_t, r_t, c_t, s_{t+1}), each
    flattened to (N, .)."""
    valid = transition_links(batch, feat.device)
    s = feat[:, :-1][valid]
    s_next = feat[:, 1:][valid]
    a = batch.action[:, :-1].to(feat.device)[valid]
    r = batch.reward[:, :-1].to(feat.device)[valid]
    c = batch.cont[:, :-1].to(feat.device)[valid]
    return RealTransitions(state=s, action=a, reward=r, cont=c, next_state=s_next)


def real_nstep_rows(feat: torch.Tensor, batch: SequenceBatch, sac: SAC, gamma: float, n: int) -> torch.Tensor:
    """``targets.real_nstep_targets`` for the rows ``real_transitions`` picks, in its order (N,).

    The soft value is evaluated at every row 1..T-1 (B*(T-1) states, about as many as Eq. 18's
    next states), so that a return cut short by the segment or an episode end can bootstrap there."""
    B, T, F = feat.shape
    links = transition_links(batch, feat.device)
    next_v = sac.soft_value(feat[:, 1:].reshape(B * (T - 1), F)).reshape(B, T - 1)
    y, _ = real_nstep_targets(batch.reward[:, :-1].to(feat.device), batch.cont[:, :-1].to(feat.device), links,
                              next_v, gamma, n)
    return y[links]


def imagination_starts(posterior, batch: SequenceBatch, mask_terminal: bool, device):
    """Every posterior state of the batch, stop-gradient and flattened, as a rollout start; with
    ``mask_terminal`` none at the final observation of a terminated episode (its reward and
    continue heads were never trained there). Returns (starts, how many were masked)."""
    start = posterior.detach().flatten() if hasattr(posterior, "flatten") else posterior
    if not mask_terminal:
        return start, 0
    keep = start_mask(batch).reshape(-1).to(device) > 0.5
    n_masked = int(keep.numel() - keep.sum())
    return (start[keep] if n_masked else start), n_masked


def build_sac_rows(agent: "DreamerSACAgent", posterior, batch: SequenceBatch) -> SACRows:
    """Steps 2-3 of the iteration: the critic targets and the actor states of both sources."""
    world_model, sac, cfg = agent.world_model, agent.sac, agent.cfg
    gamma = sac.cfg.gamma
    feat = world_model.feature(posterior).detach()  # (B, T, F); SAC sees stop-gradient latents
    B, T, F = feat.shape
    parts_feat, parts_action, parts_target = [], [], []
    n_real = n_imag = n_masked = 0
    imag_reward = imag_cont = weight = None
    if cfg.use_real:
        with timing.phase("real_targets"):
            real = real_transitions(feat, batch)
            if cfg.real_nstep == 1:
                y = one_step_target(real.reward, real.cont, sac.soft_value(real.next_state), gamma)  # Eq. 18
            else:
                y = real_nstep_rows(feat, batch, sac, gamma, cfg.real_nstep)
        parts_feat.append(real.state)
        parts_action.append(real.action)
        parts_target.append(y)
        n_real = real.state.shape[0]
    agent.last_horizon_stats = None
    if cfg.horizon_mode == "adaptive":
        with timing.phase("imagination"):
            start, n_masked = imagination_starts(posterior, batch, cfg.mask_terminal_starts, feat.device)
            roll = agent.imagine_adaptive(agent.imagination_policy, start, cfg.max_horizon)
            ifeat, iaction, ireward, icont, stops = roll.feat, roll.action, roll.reward, roll.cont, roll.stops
            L, N = ireward.shape
            if cfg.td_target == "nstep":
                # Eq. 19 to each rollout's stop: the soft value at s_S only (N states)
                boot_feat = ifeat.gather(0, stops.view(1, N, 1).expand(1, N, F)).squeeze(0)
                y, kept = stopped_nstep_targets(ireward, icont, sac.soft_value(boot_feat), stops, gamma)
            else:
                y = imagined_onestep_targets(ireward, icont, sac.soft_value(ifeat), gamma)  # ablation A7
                kept = torch.arange(L, device=stops.device).view(L, 1) < stops.view(1, N)
            sel = kept.reshape(L * N)
        parts_feat.append(ifeat[:-1].reshape(L * N, F)[sel])
        parts_action.append(iaction.reshape(L * N, iaction.shape[-1])[sel])
        parts_target.append(y.reshape(L * N)[sel])
        n_imag = parts_target[-1].shape[0]
        if n_imag:
            imag_reward, imag_cont = ireward[kept], icont[kept]  # the kept transitions, for metrics
        if cfg.imagined_weighting == "reach":
            imag_weight = rollout_weights(icont).reshape(L * N)[sel]
            weight = torch.cat([torch.ones(n_real, device=feat.device, dtype=imag_weight.dtype), imag_weight])
        agent.last_horizon_stats = horizon_stats(roll, cfg.max_horizon)
    elif cfg.horizon > 0:
        with timing.phase("imagination"):
            start, n_masked = imagination_starts(posterior, batch, cfg.mask_terminal_starts, feat.device)
            roll = agent.imagine(agent.imagination_policy, start, cfg.horizon)
            ifeat, iaction, ireward, icont = roll.feat, roll.action, roll.reward, roll.cont
            if cfg.td_target == "nstep":
                # Eq. 19 bootstraps from V(s_H) only: evaluate the soft value there alone (the
                # other H rows would be H*N unused actor + target-critic passes); NaN marks them unused
                values = torch.full(ifeat.shape[:-1], float("nan"), dtype=ifeat.dtype, device=ifeat.device)
                values[-1] = sac.soft_value(ifeat[-1])
                y = imagined_nstep_targets(ireward, icont, values, gamma)  # Eq. 19
            else:
                values = sac.soft_value(ifeat)  # (H+1, N)
                y = imagined_onestep_targets(ireward, icont, values, gamma)  # ablation A7
        H, N = y.shape
        parts_feat.append(ifeat[:-1].reshape(H * N, F))
        parts_action.append(iaction.reshape(H * N, -1))
        parts_target.append(y.reshape(H * N))
        n_imag = H * N
        imag_reward, imag_cont = ireward, icont
        if cfg.imagined_weighting == "reach":  # w_k = prod_{j<k} c_j: imagined after a predicted end counts less
            imag_weight = rollout_weights(icont).reshape(H * N)
            weight = torch.cat([torch.ones(n_real, device=feat.device, dtype=imag_weight.dtype), imag_weight])
    critic_feat = torch.cat(parts_feat) if len(parts_feat) > 1 else parts_feat[0]
    return SACRows(
        critic_feat=critic_feat,
        critic_action=torch.cat(parts_action) if len(parts_action) > 1 else parts_action[0],
        critic_target=torch.cat(parts_target) if len(parts_target) > 1 else parts_target[0],
        actor_feat=critic_feat,  # the states of both sources
        n_real=n_real, n_imagined=n_imag, imagined_reward=imag_reward, imagined_cont=imag_cont,
        weight=weight, n_starts_masked=n_masked,
    )


def horizon_stats(roll: AdaptiveRollout, max_horizon: int) -> Dict[str, torch.Tensor]:
    """The adaptive horizon's metrics (0-dim tensors; ``imagine/<name>`` in the update's metrics):
    the effective horizon S over the rollouts (mean, p10/p50/p90, the shares with S = 0,
    S <= H_max/2, S = H_max and S < H_max = ``cut_early_share``), the threshold and its reference,
    the signal at the starts and at the imagined states, and the steps computed (L)."""
    S = roll.stops.float()
    if S.numel() == 0:
        S = torch.zeros(1, device=roll.stops.device)
    q = torch.quantile(S, torch.tensor([0.1, 0.5, 0.9], device=S.device))
    imagined = roll.signal[1:]
    return {
        "effective_horizon_mean": S.mean(), "effective_horizon_p10": q[0], "effective_horizon_p50": q[1],
        "effective_horizon_p90": q[2], "horizon_zero_share": (S == 0).float().mean(),
        "horizon_half_share": (S <= max_horizon / 2).float().mean(), "horizon_full_share": (S == max_horizon).float().mean(),
        "cut_early_share": (S < max_horizon).float().mean(), "threshold": roll.threshold.float(),
        "threshold_reference": roll.reference.float(), "signal_start_mean": roll.signal[0].float().mean(),
        "signal_mean": imagined.float().mean() if imagined.numel() else torch.zeros((), device=S.device),
        "steps_computed": torch.tensor(float(roll.action.shape[0]), device=S.device),
    }


class DreamerSACAgent(WorldModelAgent):
    algo = "dreamer-sac"

    def __init__(self, wm_cfg: WorldModelConfig, sac_cfg: SACConfig, cfg: DreamerSACConfig,
                 image_shape, vector_dim: int, action_dim: int, batch_size: int, seq_len: int, device,
                 reward_parts=None, terminal_fraction: float = 0.0, burn_in: int = 0):
        cfg.validate()
        cfg.check_world_model(wm_cfg)
        super().__init__(wm_cfg, image_shape, vector_dim, action_dim, batch_size, seq_len, device, reward_parts,
                         terminal_fraction, burn_in)
        self.cfg = cfg
        self.sac = SAC(sac_cfg, self.world_model.feature_dim, action_dim)
        self.horizon_threshold = HorizonThreshold(cfg.threshold_quantile, cfg.threshold_factor, cfg.threshold_ema)
        self.last_horizon_stats: Optional[Dict[str, torch.Tensor]] = None
        self.to(self.device)
        # optimisers were created before .to(); Adam state is lazily created so this is safe

    # ------------------------------------------------------------------ policy
    def policy_act(self, feat: torch.Tensor, deterministic: bool) -> torch.Tensor:
        """The SAC actor: a tanh-squashed sample when exploring, tanh(mean) when evaluating (the
        world model filters with the most likely posterior then, as the DreamerV3 baseline does)."""
        return self.sac.act(feat, deterministic=deterministic)

    def imagination_policy(self, feat: torch.Tensor):
        """A sample of the current actor (its log-density is not needed here), for :meth:`imagine`."""
        action = self.sac.act(feat)
        return action, action

    @torch.no_grad()
    def imagine_adaptive(self, policy: ImaginationPolicy, start: RSSMState, max_horizon: int) -> AdaptiveRollout:
        """:meth:`imagine` with the adaptive horizon's signal and stops, without gradient.

        Per step (the same draws as :meth:`imagine`: policy sample, then prior sample)::

            k        0          1          ...   L
            state    s_0        s_1        ...   s_L        s_0 = start (posterior), s_{k+1} = prior step
            signal   u_0        u_1        ...   u_L        u_k = uncertainty(h_k); u_0 sets tau's reference
            alive    u_0 <= tau and ... and u_k <= tau      the loop ends at L = H_max or when none is alive

        so ``L`` is the largest stop; the heads then score the L*N transitions at once."""
        wm, kind = self.world_model, self.cfg.uncertainty
        state = start
        feats = [wm.feature(state)]
        signals = [wm.uncertainty(state.deter, kind)]  # the prior at the real row's h_0
        tau, ref = self.horizon_threshold.update(signals[0])
        alive = signals[0] <= tau
        actions = []
        for _ in range(max_horizon):
            if not bool(alive.any()):  # every rollout has stopped: no later step is used
                break
            action, _raw = policy(feats[-1])
            state = wm.imagine_step(state, action)
            actions.append(action)
            feats.append(wm.feature(state))
            signals.append(wm.uncertainty(state.deter, kind, state.logits))  # entropy: the step's own logits
            alive = alive & (signals[-1] <= tau)
        feat, signal = torch.stack(feats), torch.stack(signals)
        N = feat.shape[1]
        if actions:
            action = torch.stack(actions)
            heads = wm.heads(feat[:-1], action, feat[1:])
            reward, cont = heads["reward"], heads["cont"]
        else:  # every start stopped at step 0
            action = feat.new_zeros(0, N, self.action_dim)
            reward = cont = feat.new_zeros(0, N)
        stops = rollout_stops(signal, tau)
        return AdaptiveRollout(feat, action, action, reward, cont, signal=signal, stops=stops, threshold=tau,
                               reference=ref)

    def extra_state(self) -> Dict[str, torch.Tensor]:
        """The adaptive horizon's smoothed threshold, once it has one (nothing in fixed mode)."""
        tau = self.horizon_threshold.value
        return {} if tau is None else {"horizon_threshold": tau.detach().clone()}

    def load_extra_state(self, tensors: Mapping[str, torch.Tensor]) -> None:
        if "horizon_threshold" in tensors:
            self.horizon_threshold.value = torch.as_tensor(tensors["horizon_threshold"]).float().reshape(()).to(self.device)

    # ------------------------------------------------------------------ learning
    def update(self, replay) -> Dict[str, float]:
        batch, posterior, wm_metrics = self.world_model_step(replay)
        # dreamer_sac.actor_critic_updates SAC updates on this world-model batch: each builds its rows
        # anew (targets from the current target critics, rollouts of the current actor); the
        # metrics are the last update's
        for _ in range(self.cfg.actor_critic_updates):
            rows = build_sac_rows(self, posterior, batch)
            sac_metrics = self.sac.update(rows)
        metrics = {f"wm/{k}": v for k, v in wm_metrics.items()}
        metrics.update({f"sac/{k}": v for k, v in sac_metrics.items()})
        metrics["sac/real_rows"] = float(rows.n_real)
        metrics["sac/imagined_rows"] = float(rows.n_imagined)
        metrics["sac/masked_starts"] = float(rows.n_starts_masked)
        if rows.imagined_reward is not None:
            stats = torch.stack([rows.imagined_reward.mean(), rows.imagined_cont.mean()]).tolist()
            metrics["imagine/reward_mean"], metrics["imagine/cont_mean"] = stats
        if self.last_horizon_stats is not None:  # adaptive horizon
            keys = list(self.last_horizon_stats)
            values = torch.stack([self.last_horizon_stats[k].reshape(()) for k in keys]).tolist()
            metrics.update({f"imagine/{k}": v for k, v in zip(keys, values)})
        return metrics

    def optimizers(self):
        return {"world_model": self.world_model.optimizer, "actor": self.sac.actor_opt,
                "critic": self.sac.critic_opt, "alpha": self.sac.alpha_opt}
