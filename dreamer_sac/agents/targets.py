"""Bootstrapped value targets and return statistics (pure, batched functions).

Index convention (shared with :mod:`dreamer_sac.data`)
=======================================================

Transition ``k`` goes from state ``s_k`` with action ``a_k`` to ``s_{k+1}`` and carries the reward
``r_k = R(s_k, a_k)`` and the continue flag ``c_k`` (0 when that transition ends the episode).
An imagined rollout of horizon ``H`` therefore has ``H`` transitions (``rewards``/``conts`` of shape
``(H, *batch)``) and ``H + 1`` states (``values``/``soft_values`` of shape ``(H + 1, *batch)``); row 0
is the real posterior the rollout started from. Time is always the leading axis, any number of
batch axes may follow.

Every recursion here has the form ``y_k = x_k + beta_k * y_{k+1}`` with a known ``y_T``. It is
evaluated without a Python loop over steps by :func:`linear_recurrence`, which multiplies ``x`` by an
upper-triangular discount matrix ``G[k, m] = prod_{k <= j < m} beta_j`` built with ``cumprod`` (no
division, so a continue of exactly 0 is exact). Long sequences (GAE over a PPO rollout) are split
into blocks so memory stays ``O(block * T * batch)``; the loop is over blocks, never over samples.
"""

from __future__ import annotations

from typing import Dict, Tuple

import torch

Tensor = torch.Tensor

__all__ = [
    "linear_recurrence",
    "one_step_target",
    "real_nstep_targets",
    "imagined_nstep_targets",
    "imagined_onestep_targets",
    "rollout_stops",
    "stopped_nstep_targets",
    "rollout_weights",
    "lambda_returns",
    "gae",
    "ReturnNormalizer",
]


def _check_rollout(rewards: Tensor, conts: Tensor, values: Tensor, vname: str) -> int:
    assert rewards.dim() >= 1, f"rewards must be (H, *batch), got {tuple(rewards.shape)}"
    H = rewards.shape[0]
    assert conts.shape == rewards.shape, f"conts {tuple(conts.shape)} must match rewards {tuple(rewards.shape)}"
    assert values.shape == (H + 1, *rewards.shape[1:]), (
        f"{vname} must be (H+1, *batch) = {(H + 1, *rewards.shape[1:])}, got {tuple(values.shape)}"
    )
    return H


def _discount_matrix(beta: Tensor) -> Tensor:
    """``G[k, m] = prod_{j=k}^{m-1} beta_j`` for ``m >= k`` (1 on the diagonal), 0 below it.

    ``beta``: (L, *batch) -> G: (L, L + 1, *batch). Column ``m = L`` is the weight of the bootstrap.
    """
    L = beta.shape[0]
    rest = beta.shape[1:]
    idx = torch.arange(L, device=beta.device)
    # X[k, j] = beta_j where j >= k else 1, so cumprod over j gives prod_{k <= j' <= j} beta_j'.
    keep = (idx[None, :] >= idx[:, None]).view(L, L, *([1] * len(rest)))
    X = torch.where(keep, beta.unsqueeze(0).expand(L, L, *rest), torch.ones((), dtype=beta.dtype, device=beta.device))
    C = torch.cumprod(X, dim=1)
    # Exclusive product: shift right by one and put 1 at m = 0; then zero the m < k triangle.
    G = torch.cat([torch.ones_like(C[:, :1]), C], dim=1)  # (L, L + 1, *rest)
    cols = torch.arange(L + 1, device=beta.device)
    upper = (cols[None, :] >= idx[:, None]).view(L, L + 1, *([1] * len(rest)))
    return G * upper.to(G.dtype)


def linear_recurrence(x: Tensor, beta: Tensor, bootstrap: Tensor, block: int = 64) -> Tensor:
    """Solve ``y_k = x_k + beta_k * y_{k+1}`` for ``k = L-1 .. 0`` with ``y_L = bootstrap``.

    Closed form: ``y_k = sum_{m=k}^{L-1} (prod_{j=k}^{m-1} beta_j) x_m + (prod_{j=k}^{L-1} beta_j) y_L``.

    Args:
        x, beta: (L, *batch). bootstrap: (*batch).
        block: sequences longer than this are processed in blocks from the end (the carried
            ``y`` of a block is the bootstrap of the one before it).
    Returns:
        y: (L, *batch), differentiable w.r.t. all inputs.
    """
    assert x.shape == beta.shape, f"x {tuple(x.shape)} and beta {tuple(beta.shape)} must match"
    assert bootstrap.shape == x.shape[1:], f"bootstrap {tuple(bootstrap.shape)} must be {tuple(x.shape[1:])}"
    assert block >= 1, "block must be >= 1"
    L = x.shape[0]
    if L == 0:
        return x.clone()
    outs = []
    carry = bootstrap
    for end in range(L, 0, -block):  # loop over blocks of steps (one iteration when L <= block)
        start = max(0, end - block)
        G = _discount_matrix(beta[start:end])  # (l, l + 1, *batch)
        ext = torch.cat([x[start:end], carry.unsqueeze(0)], dim=0)  # (l + 1, *batch)
        y = (G * ext.unsqueeze(0)).sum(dim=1)  # (l, *batch)
        outs.append(y)
        carry = y[0]
    return torch.cat(outs[::-1], dim=0)


def one_step_target(reward: Tensor, cont: Tensor, next_soft_value: Tensor, gamma: float) -> Tensor:
    """Real-data one-step soft TD target, paper Eq. 18.

    ``y_t = r_t + gamma * c_t * (min_i Qbar_i(s_{t+1}, a_{t+1}) - alpha log pi(a_{t+1} | s_{t+1}))``
    with ``a_{t+1} ~ pi(. | s_{t+1})``; ``next_soft_value`` is the bracket (see ``SAC.soft_value``).
    All three tensors share one shape.
    """
    assert reward.shape == cont.shape == next_soft_value.shape, (
        f"reward {tuple(reward.shape)}, cont {tuple(cont.shape)}, next_soft_value {tuple(next_soft_value.shape)} must match"
    )
    return reward + gamma * cont * next_soft_value


def real_nstep_targets(rewards: Tensor, conts: Tensor, links: Tensor, next_soft_values: Tensor, gamma: float,
                       n: int) -> Tuple[Tensor, Tensor]:
    """n-step soft targets on the real transitions of a (B, T) replay segment (not in the paper,
    whose real rows use Eq. 18; ``n = 1`` is exactly Eq. 18).

    Column ``t`` (rows 0..T-2 of the segment) holds the stored transition
    ``(s_t, a_t, r_t, c_t, s_{t+1})`` where ``links[:, t]`` is set (``real_transitions``: row t is not
    a final observation and row t+1 does not start a new episode). From row t the return follows
    the stored transitions for ``m_t`` steps, ``m_t = min(n, consecutive links from t)``::

        y_t = sum_{i<m} gamma^i (prod_{j<i} c_{t+j}) r_{t+i} + gamma^m (prod_{j<m} c_{t+j}) V(s_{t+m})

    so the sum stops at the end of the segment and at the final observation of an episode: a
    time-out (c = 1) bootstraps from that final observation, a termination (c = 0) zeroes the rest.
    The actions a_{t+1..t+m-1} are the behaviour policy's and the entropy bonus of the intermediate
    steps is left out (uncorrected n-step returns as in Rainbow and D4PG); the bootstrap keeps the
    soft value ``V(s) = min_i Qbar_i(s, a') - alpha log pi(a'|s)``.

    Args:
        rewards, conts, links: (B, L) with L = T - 1 columns, one per row that may carry a transition.
        next_soft_values: (B, L), ``V(s_{t+1})`` in column t.
        n: steps, >= 1.
    Returns:
        ``(targets, steps)``, both (B, L): the targets (0 where there is no transition) and ``m_t``.
    """
    assert rewards.dim() == 2 and rewards.shape == conts.shape == links.shape == next_soft_values.shape, (
        f"rewards {tuple(rewards.shape)}, conts {tuple(conts.shape)}, links {tuple(links.shape)}, "
        f"next_soft_values {tuple(next_soft_values.shape)} must be one (B, T-1) shape")
    assert isinstance(n, int) and n >= 1, f"n must be an integer >= 1, got {n!r}"
    B, L = rewards.shape
    links = links > 0.5 if links.dtype != torch.bool else links

    def pad(x: Tensor, value) -> Tensor:  # n - 1 columns past the segment, where no link exists
        return torch.cat([x, x.new_full((B, n - 1), value)], dim=1) if n > 1 else x

    r, c, k = pad(rewards, 0.0), pad(conts, 0.0), pad(links, False)
    acc = torch.zeros_like(rewards)
    disc = torch.ones_like(rewards)  # gamma^i prod_{j<i} c_{t+j}
    steps = torch.zeros_like(rewards, dtype=torch.long)
    alive = links
    for i in range(n):  # over the n offsets, never over samples
        step = alive & k[:, i: i + L]
        acc = acc + torch.where(step, disc * r[:, i: i + L], torch.zeros_like(acc))
        disc = torch.where(step, disc * gamma * c[:, i: i + L], disc)
        steps = steps + step.long()
        alive = step
    col = (torch.arange(L, device=rewards.device) + steps - 1).clamp(0, L - 1)  # V(s_{t+m}) is column t+m-1
    boot = next_soft_values.gather(1, col)
    # a zero discount (termination inside the window) ignores the bootstrap whatever it holds
    y = acc + torch.where(disc != 0, disc * boot, torch.zeros_like(boot))
    return torch.where(links, y, torch.zeros_like(y)), steps


def imagined_nstep_targets(rewards: Tensor, conts: Tensor, soft_values: Tensor, gamma: float) -> Tensor:
    """n-step soft targets for every transition of an imagined rollout, paper Eq. 19.

    For transition ``k`` (0-based) of an ``H``-step rollout, ``N_k = H - k`` is the remaining
    rollout length and::

        y_k = sum_{i=0}^{N_k-1} gamma^i (prod_{j<i} c_{k+j}) r_{k+i}
              + gamma^{N_k} (prod_{j<N_k} c_{k+j}) V(s_H)

    where ``V(s) = min_i Qbar_i(s, a') - alpha log pi(a'|s)``, ``a' ~ pi(.|s)``. Equivalently
    ``y_k = r_k + gamma c_k y_{k+1}``, ``y_H = V(s_H)``; a continue of 0 at step ``k`` removes all
    later rewards and the bootstrap from ``y_0..y_k``.

    Args:
        rewards, conts: (H, *batch), ``c_k`` the predicted continue of transition k.
        soft_values: (H + 1, *batch), ``V(s_k)`` for k = 0..H; only ``V(s_H)`` is used here
            (the full tensor is taken so the call matches :func:`imagined_onestep_targets`).
    Returns:
        (H, *batch) targets.
    """
    _check_rollout(rewards, conts, soft_values, "soft_values")
    return linear_recurrence(rewards, gamma * conts, soft_values[-1])


def rollout_stops(signal: Tensor, threshold: Tensor | float) -> Tensor:
    """Where each rollout of the adaptive horizon stops: the first step whose signal exceeds the threshold.

    ``signal``: (L + 1, *batch), ``u_k`` = uncertainty of state ``s_k`` (k = 0 the start). Returns
    ``S`` (*batch), long, in [0, L]: ``S = min{k : u_k > threshold}``, or ``L`` when no step of
    0..L-1 crosses (a crossing at ``s_L`` changes nothing: the rollout ends there anyway). A NaN
    signal counts as a crossing. Transitions ``k < S`` are kept and the target bootstraps at
    ``s_S`` (:func:`stopped_nstep_targets`)."""
    L = signal.shape[0] - 1
    assert L >= 0, f"signal must be (L+1, *batch), got {tuple(signal.shape)}"
    below = ~(signal[:L] > threshold) & ~torch.isnan(signal[:L])  # (L, *batch)
    return torch.cumprod(below.long(), dim=0).sum(dim=0)  # leading run of steps below the threshold


def stopped_nstep_targets(rewards: Tensor, conts: Tensor, bootstrap: Tensor, stops: Tensor,
                          gamma: float) -> Tuple[Tensor, Tensor]:
    """Paper Eq. 19 on a rollout cut at a per-rollout stop ``S`` (the adaptive horizon): the
    n-step target of transition ``k < S`` runs to the stop, ``N_k = S - k``, and bootstraps there::

        y_k = sum_{i=0}^{N_k-1} gamma^i (prod_{j<i} c_{k+j}) r_{k+i}
              + gamma^{N_k} (prod_{j<N_k} c_{k+j}) V(s_S),                  N_k = S - k,  k < S

    Timing of one rollout with L computed steps and stop S (here L = 5, S = 3)::

        k          0      1      2      3      4      5
        state      s_0    s_1    s_2    s_3    s_4    s_5       u_3 > threshold: S = 3
        reward     r_0    r_1    r_2    r_3    r_4              r_3, r_4 unused
        kept       yes    yes    yes    no     no               mask[k] = k < S
        N_k        3      2      1      -      -
        bootstrap                       V(s_3)

    ``S = L`` is exactly :func:`imagined_nstep_targets` (same inputs to the same recurrence, so the
    same bits); ``S = 0`` keeps no transition of that rollout. Evaluated as the recurrence
    ``y_k = x_k + beta_k y_{k+1}`` with ``(x_k, beta_k) = (r_k, gamma c_k)`` for ``k < S`` and
    ``(V(s_S), 0)`` for ``k >= S``, so ``y_S = V(s_S)`` whatever follows.

    Args:
        rewards, conts: (L, *batch). bootstrap: (*batch), ``V(s_S)`` of each rollout (the caller
            evaluates the soft value at the stop state only). stops: (*batch) integers in [0, L].
    Returns:
        ``(targets, mask)``, both (L, *batch): the targets (0 where masked) and ``k < S`` (bool).
        Differentiable w.r.t. rewards, conts and bootstrap; a masked row depends on nothing, and no
        kept row depends on ``r_k, c_k`` with ``k >= S``.
    """
    assert rewards.shape == conts.shape and rewards.dim() >= 1, (
        f"rewards {tuple(rewards.shape)} and conts {tuple(conts.shape)} must be one (L, *batch) shape")
    L, rest = rewards.shape[0], rewards.shape[1:]
    assert bootstrap.shape == rest and stops.shape == rest, (
        f"bootstrap {tuple(bootstrap.shape)} and stops {tuple(stops.shape)} must be the batch shape {tuple(rest)}")
    k = torch.arange(L, device=rewards.device).view(L, *([1] * len(rest)))
    mask = k < stops.to(rewards.device).unsqueeze(0)
    x = torch.where(mask, rewards, bootstrap.unsqueeze(0).to(rewards.dtype).expand_as(rewards))
    beta = torch.where(mask, gamma * conts, torch.zeros_like(conts))
    y = linear_recurrence(x, beta, bootstrap.to(rewards.dtype))
    return torch.where(mask, y, torch.zeros_like(y)), mask


def imagined_onestep_targets(rewards: Tensor, conts: Tensor, soft_values: Tensor, gamma: float) -> Tensor:
    """One-step soft targets on imagined transitions (ablation A7): ``y_k = r_k + gamma c_k V(s_{k+1})``.

    This is paper Eq. 18 applied to each imagined transition. Shapes as in
    :func:`imagined_nstep_targets`; ``V(s_0)`` is unused.
    """
    _check_rollout(rewards, conts, soft_values, "soft_values")
    return rewards + gamma * conts * soft_values[1:]


def rollout_weights(conts: Tensor) -> Tensor:
    """Probability that transition ``k`` of a rollout is reached: ``w_k = prod_{j<k} c_j`` (w_0 = 1).

    The paper's critic loss weighs every imagined transition equally; Dreamer-SAC uses this weight
    with ``dreamer_sac.imagined_weighting='reach'`` and the DreamerV3 baseline always (DreamerV3).
    """
    return torch.cat([torch.ones_like(conts[:1]), torch.cumprod(conts[:-1], dim=0)], dim=0)


def lambda_returns(rewards: Tensor, conts: Tensor, values: Tensor, gamma: float, lam: float) -> Tensor:
    """DreamerV3 bootstrapped lambda-returns over an imagined trajectory.

    ``R_k = r_k + gamma c_k ((1 - lam) v_{k+1} + lam R_{k+1})``, ``R_H = v_H``
    (Hafner et al., "Mastering diverse domains through world models", Sec. "Critic learning",
    Eq. 5 as numbered in arXiv:2301.04104v2; DreamerV3 indexes the reward by the state it arrives in,
    so its ``v_t`` is the value of the state *after* the transition, ``v_{k+1}`` here).
    ``lam = 1`` gives :func:`imagined_nstep_targets`, ``lam = 0`` gives :func:`imagined_onestep_targets`.

    Args:
        rewards, conts: (H, *batch). values: (H + 1, *batch).
    Returns:
        (H, *batch) returns, differentiable w.r.t. rewards/conts/values (detach for critic targets).
    """
    _check_rollout(rewards, conts, values, "values")
    x = rewards + gamma * conts * (1.0 - lam) * values[1:]
    return linear_recurrence(x, gamma * lam * conts, values[-1])


def gae(
    rewards: Tensor,
    values: Tensor,
    next_values: Tensor,
    terminated: Tensor,
    episode_end: Tensor,
    gamma: float,
    lam: float,
) -> Tuple[Tensor, Tensor]:
    """Generalised advantage estimation (Schulman et al., 2016, Eq. 16) over a (T, N) rollout.

    ``delta_t = r_t + gamma (1 - terminated_t) V'_t - V_t``,
    ``A_t = delta_t + gamma lam (1 - episode_end_t) A_{t+1}``, ``A_T = 0``; returns ``A_t + V_t``.

    Args:
        rewards, values: (T, *batch); ``values[t] = V(o_t)``.
        next_values: (T, *batch), ``V(o_{t+1})``. On a truncated step it must be the value of the
            env's final observation (so truncation bootstraps); on the rollout's last step the value of
            the observation after it. Ignored (may hold anything finite or not) where terminated.
        terminated: (T, *batch) 0/1, zeroes the bootstrap.
        episode_end: (T, *batch) 0/1, terminated OR truncated; cuts the advantage recursion.
    Returns:
        (advantages, returns), both (T, *batch).
    """
    for name, t in (("values", values), ("next_values", next_values), ("terminated", terminated), ("episode_end", episode_end)):
        assert t.shape == rewards.shape, f"{name} {tuple(t.shape)} must match rewards {tuple(rewards.shape)}"
    boot = torch.where(terminated > 0, torch.zeros_like(next_values), next_values)
    delta = rewards + gamma * boot - values
    adv = linear_recurrence(delta, gamma * lam * (1.0 - episode_end.to(delta.dtype)), torch.zeros_like(delta[0]))
    return adv, adv + values


class ReturnNormalizer:
    """DreamerV3 return scale: EMA of the 5th/95th return percentiles, ``S = max(1, p95 - p5)``.

    ``low <- decay * low + (1 - decay) * quantile(R, 0.05)`` (same for ``high`` at 0.95), starting
    from 0 without bias correction (Hafner et al., DreamerV3, "return normalization"). The actor
    divides advantages by ``S``, which shrinks large returns but never amplifies small ones.
    State lives in 0-dim tensors on the device of the returns (no host sync on ``update``).
    """

    def __init__(self, decay: float = 0.99, low_q: float = 0.05, high_q: float = 0.95, min_scale: float = 1.0):
        if not 0.0 <= decay < 1.0:
            raise ValueError(f"decay must be in [0, 1), got {decay}")
        if not 0.0 <= low_q < high_q <= 1.0:
            raise ValueError(f"need 0 <= low_q < high_q <= 1, got {low_q}, {high_q}")
        self.decay = decay
        self.low_q = low_q
        self.high_q = high_q
        self.min_scale = min_scale
        self.low = torch.zeros(())
        self.high = torch.zeros(())

    @torch.no_grad()
    def update(self, returns: Tensor) -> None:
        """Fold the percentiles of a batch of returns (any shape) into the EMA."""
        flat = returns.detach().reshape(-1).float()
        assert flat.numel() > 0, "ReturnNormalizer.update needs at least one return"
        q = torch.quantile(flat, torch.tensor([self.low_q, self.high_q], device=flat.device))
        low, high = self.low.to(flat.device), self.high.to(flat.device)
        self.low = self.decay * low + (1.0 - self.decay) * q[0]
        self.high = self.decay * high + (1.0 - self.decay) * q[1]

    @property
    def scale(self) -> Tensor:
        """``max(min_scale, high - low)`` as a 0-dim tensor."""
        return torch.clamp(self.high - self.low, min=self.min_scale)

    def __call__(self, x: Tensor | None = None) -> Tensor:
        """Without an argument return :attr:`scale`; with one return ``x / scale``."""
        s = self.scale
        return s if x is None else x / s.to(x.device, x.dtype)

    def state_dict(self) -> Dict[str, Tensor]:
        return {"low": self.low.clone(), "high": self.high.clone()}

    def load_state_dict(self, state: Dict[str, Tensor]) -> None:
        self.low = torch.as_tensor(state["low"]).clone().float().reshape(())
        self.high = torch.as_tensor(state["high"]).clone().float().reshape(())

    def to(self, device: torch.device | str) -> "ReturnNormalizer":
        self.low, self.high = self.low.to(device), self.high.to(device)
        return self
