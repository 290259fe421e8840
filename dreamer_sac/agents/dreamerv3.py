"""DreamerV3 baseline (paper Sec. 4.2): the shared world model plus an actor-critic trained ONLY on
imagined rollouts (Hafner et al., 2023, "Mastering Diverse Domains through World Models",
arXiv:2301.04104, Sec. "Actor Critic Learning").

One iteration (:meth:`DreamerV3Agent.update`):

1. sample B segments of T rows from the real replay; one world-model step on them (exactly as
   Dreamer-SAC, :meth:`WorldModel.train_step`);
2. from every posterior state of the batch (detached, B*T starts) roll out H steps through the prior
   with the current actor, under ``no_grad``; predict reward and continue from ``(s_k, a_k)``;
3. lambda-returns bootstrapped with the online critic's decoded value at every state;
4. actor: REINFORCE on the stored actions with advantages divided by the return scale
   ``max(1, EMA(P95 - P5))`` and an entropy bonus; critic: two-hot cross-entropy against
   ``symlog(R^lambda)`` plus the slow-critic regulariser; both weighted by the cumulative continue;
5. slow critic <- EMA of the critic (fraction 0.02).

Nothing the actor or critic computes flows back into the world model: the rollout runs under
``torch.no_grad`` and the actor's log-probabilities are re-evaluated on the stored (detached)
features and raw actions.

Indexing of one imagined rollout (same convention as :mod:`dreamer_sac.agents.targets`)::

    k        0      1      ...   H-1      H
    state    s_0    s_1    ...   s_{H-1}  s_H        s_0 = sg(posterior(b, t))
    action   a_0    a_1    ...   a_{H-1}             a_k = clip(u_k, -1, 1),  u_k ~ pi(. | s_k)
    reward   r_0    r_1    ...   r_{H-1}             r_k = world_model.reward(s_k, a_k)
    cont     c_0    c_1    ...   c_{H-1}             c_k = world_model.cont(s_k, a_k)
    value    v_0    v_1    ...   v_{H-1}  v_H        v_k = E[critic(s_k)]   (online critic)
    return   R_0    R_1    ...   R_{H-1}             R_k = r_k + g c_k ((1 - lam) v_{k+1} + lam R_{k+1}), R_H = v_H
    weight   w_0    w_1    ...   w_{H-1}             w_k = m * prod_{j<k} c_j,  m = 0 for post-terminal starts

Action distribution (DreamerV3's bounded normal): ``u ~ N(tanh(mu(s)), sigma(s))`` with
``sigma = (max_std - min_std) * sigmoid(raw + 2) + min_std``. The action sent to the world model
and to the environment is ``clip(u, -1, 1)``; the REINFORCE log-probability is that of the raw
sample ``u`` under the Gaussian. Treating the clip as part of the environment, this is an unbiased
score-function gradient of ``E[R(clip(u))]``. Evaluation takes the mean ``tanh(mu)`` (inside (-1, 1)).
"""

from __future__ import annotations

import copy
import math
from typing import Dict, Mapping, Optional, Tuple

import torch
from torch import nn

from dreamer_sac.agents.baselines_config import DreamerV3Config
from dreamer_sac.agents.sac import mlp
from dreamer_sac.agents.targets import ReturnNormalizer, lambda_returns, rollout_weights
from dreamer_sac.agents.world_model_agent import Rollout, WorldModelAgent
from dreamer_sac.data import SequenceBatch, start_mask
from dreamer_sac.utils import timing
from dreamer_sac.utils.guards import NonFiniteError, check_finite
from dreamer_sac.utils.optim import clip_grad_norm, polyak_update
from dreamer_sac.world_model.config import WorldModelConfig
from dreamer_sac.world_model.distributions import make_bins, twohot_cross_entropy, twohot_decode
from dreamer_sac.world_model.rssm import RSSMState

Tensor = torch.Tensor

__all__ = [
    "DreamerV3Agent",
    "BoundedNormalActor",
    "TwoHotCritic",
    "Rollout",
    "start_mask",
    "continue_weights",
    "actor_loss",
    "critic_loss",
]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# ============================================================================ pure math
def continue_weights(conts: Tensor, start: Optional[Tensor] = None) -> Tensor:
    """Loss weight of imagined step ``k``: ``w_k = start * prod_{j<k} c_j`` (``w_0 = start``), detached.

    The probability that the imagined trajectory is still alive when it reaches ``s_k``
    (DreamerV3, Hafner et al., 2023, arXiv:2301.04104: actor and critic losses are weighted by the
    cumulative predicted continue flags). ``conts`` (H, *batch); ``start`` (*batch) or None (= 1).
    Returns (H, *batch). Unlike DreamerV3's code this weight carries no extra ``gamma^k`` factor.
    """
    w = rollout_weights(conts.detach())
    if start is not None:
        w = w * start.detach().to(w.dtype).unsqueeze(0)
    return w


def actor_loss(log_prob: Tensor, entropy: Tensor, returns: Tensor, values: Tensor, weights: Tensor,
               scale: Tensor | float, eta: float) -> Tuple[Tensor, Tensor]:
    """DreamerV3 REINFORCE actor loss (Hafner et al., 2023, arXiv:2301.04104, Sec. "Actor Critic Learning")::

        adv_k  = sg((R_k - v_k) / max(1, S))
        L      = mean_k w_k * ( -adv_k * log pi(a_k | s_k) - eta * H[pi(. | s_k)] )

    ``scale`` is the already-clamped ``max(1, S)`` (:attr:`ReturnNormalizer.scale`); ``returns``,
    ``values`` and ``weights`` are treated as constants. All tensors share one shape (H, *batch).
    Returns ``(loss, adv)`` with ``adv`` detached.
    """
    assert log_prob.shape == entropy.shape == returns.shape == values.shape == weights.shape, (
        f"shapes differ: log_prob {tuple(log_prob.shape)}, entropy {tuple(entropy.shape)}, returns "
        f"{tuple(returns.shape)}, values {tuple(values.shape)}, weights {tuple(weights.shape)}")
    if not isinstance(scale, Tensor):
        scale = torch.tensor(float(scale))
    adv = ((returns - values) / scale.to(returns.device, returns.dtype)).detach()
    loss = (weights.detach() * (-adv * log_prob - eta * entropy)).mean()
    return loss, adv


def critic_loss(logits: Tensor, returns: Tensor, slow_logits: Tensor, weights: Tensor, bins: Tensor,
                slow_scale: float, mode: str = "expected") -> Tensor:
    """DreamerV3 critic loss (Hafner et al., 2023, arXiv:2301.04104, Sec. "Actor Critic Learning", critic)::

        L = mean_k w_k * ( CE(logits_k, twohot(symlog R_k))
                           + slow_scale * CE(logits_k, twohot(E_slow[symlog v](s_k))) )

    The second term is DreamerV3's regulariser towards the slow (EMA) critic's prediction
    (``critic_slowreg = logprob``: the two-hot of the slow critic's mean, in symlog space).
    ``logits``/``slow_logits`` (..., K); ``returns``/``weights`` (...); ``bins`` (K,) in symlog space.
    Targets are constants. ``mode`` (``world_model.twohot_decode``) picks the two-hot encoding
    and decode pair: ``"expected"`` encodes R and the slow critic's decoded value in value space
    (unbiased mean, issue 12), ``"symexp_mean"`` in symlog space as written above.
    """
    assert logits.shape == slow_logits.shape, f"logits {tuple(logits.shape)} vs slow_logits {tuple(slow_logits.shape)}"
    assert returns.shape == weights.shape == logits.shape[:-1], (
        f"returns {tuple(returns.shape)} and weights {tuple(weights.shape)} must be logits.shape[:-1]={tuple(logits.shape[:-1])}")
    ce = twohot_cross_entropy(logits, returns.detach(), bins, mode)
    ce_slow = twohot_cross_entropy(logits, twohot_decode(slow_logits.detach(), bins, mode), bins, mode)
    return (weights.detach() * (ce + slow_scale * ce_slow)).mean()


# ============================================================================ networks
class BoundedNormalActor(nn.Module):
    """DreamerV3's bounded-normal policy: ``N(tanh(mu), (max_std - min_std) sigmoid(raw + 2) + min_std)``.

    MLP ``layers x (Linear -> LayerNorm -> SiLU)`` then Linear(2A) (the builder of :mod:`.sac`).
    """

    def __init__(self, feature_dim: int, action_dim: int, units: int, layers: int, min_std: float, max_std: float):
        super().__init__()
        assert 0 < min_std < max_std, f"need 0 < min_std ({min_std}) < max_std ({max_std})"
        self.feature_dim, self.action_dim = int(feature_dim), int(action_dim)
        self.min_std, self.max_std = float(min_std), float(max_std)
        self.net = mlp(feature_dim, 2 * action_dim, units, layers)

    def dist_params(self, feat: Tensor) -> Tuple[Tensor, Tensor]:
        """Mean in (-1, 1) and std in (min_std, max_std), each (..., A)."""
        assert feat.shape[-1] == self.feature_dim, f"actor expects (..., {self.feature_dim}) features, got {tuple(feat.shape)}"
        raw_mean, raw_std = self.net(feat).chunk(2, dim=-1)
        std = (self.max_std - self.min_std) * torch.sigmoid(raw_std + 2.0) + self.min_std
        return torch.tanh(raw_mean), std

    @staticmethod
    def log_prob(mean: Tensor, std: Tensor, u: Tensor) -> Tensor:
        """Diagonal-Gaussian log-density of the raw sample ``u``, summed over action dims -> (...)."""
        z = (u - mean) / std
        return (-0.5 * z.pow(2) - torch.log(std) - _HALF_LOG_2PI).sum(-1)

    @staticmethod
    def entropy(std: Tensor) -> Tensor:
        """Differential entropy of the diagonal Gaussian, summed over action dims -> (...)."""
        return (0.5 + _HALF_LOG_2PI + torch.log(std)).sum(-1)

    def sample(self, feat: Tensor) -> Tensor:
        """Raw (unclipped) sample u (..., A)."""
        mean, std = self.dist_params(feat)
        return mean + std * torch.randn_like(mean)

    @torch.no_grad()
    def act(self, feat: Tensor, deterministic: bool) -> Tensor:
        """Environment action in [-1, 1]: the mean, or a clipped sample."""
        if deterministic:
            return self.dist_params(feat)[0]
        return self.sample(feat).clamp(-1.0, 1.0)


class TwoHotCritic(nn.Module):
    """State-value critic: MLP -> ``bins`` logits of a symlog two-hot distribution, zero-initialised
    output layer so the first prediction is 0 (DreamerV3, Hafner et al., 2023)."""

    def __init__(self, feature_dim: int, units: int, layers: int, num_bins: int):
        super().__init__()
        self.net = mlp(feature_dim, num_bins, units, layers)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feat: Tensor) -> Tensor:
        return self.net(feat)


# ============================================================================ agent
class DreamerV3Agent(WorldModelAgent):
    """DreamerV3 actor-critic on the shared :class:`WorldModel` (see the module docstring)."""

    algo = "dreamerv3"

    def __init__(self, wm_cfg: WorldModelConfig, cfg: DreamerV3Config, image_shape, vector_dim: int,
                 action_dim: int, batch_size: int, seq_len: int, device, reward_parts=None,
                 terminal_fraction: float = 0.0, burn_in: int = 0):
        cfg.validate()  # (critic_bins >= 2, units >= 1, layers >= 0 among the fields' ranges)
        super().__init__(wm_cfg, image_shape, vector_dim, action_dim, batch_size, seq_len, device, reward_parts,
                         terminal_fraction, burn_in)
        self.cfg = cfg
        F = self.world_model.feature_dim
        self.actor = BoundedNormalActor(F, action_dim, cfg.units, cfg.layers, cfg.min_std, cfg.max_std)
        self.critic = TwoHotCritic(F, cfg.units, cfg.layers, cfg.critic_bins)
        self.slow_critic = copy.deepcopy(self.critic).requires_grad_(False)
        # critic bins: same symlog range as the world model's two-hot reward head (DreamerV3: [-20, 20])
        self.register_buffer("critic_bins", make_bins(cfg.critic_bins, wm_cfg.bins_low, wm_cfg.bins_high),
                             persistent=False)
        self.return_norm = ReturnNormalizer(cfg.return_norm_decay, cfg.return_norm_low, cfg.return_norm_high)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=cfg.actor_lr, eps=cfg.adam_eps)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=cfg.critic_lr, eps=cfg.adam_eps)
        self.to(self.device)
        self.return_norm.to(self.device)
        # optimisers were created before .to(); Adam state is created lazily so this is safe

    # ------------------------------------------------------------------ policy
    def policy_act(self, feat: Tensor, deterministic: bool) -> Tensor:
        """The policy mean ``tanh(mu)`` when evaluating, else a clipped sample."""
        return self.actor.act(feat, deterministic=deterministic)

    def imagination_policy(self, feat: Tensor) -> Tuple[Tensor, Tensor]:
        """``(clip(u, -1, 1), u)`` with ``u ~ pi(. | s)``: the world model is stepped with the
        clipped action, the REINFORCE log-probability is that of the raw sample."""
        u = self.actor.sample(feat)
        return u.clamp(-1.0, 1.0), u

    # ------------------------------------------------------------------ learning
    def value(self, feat: Tensor, slow: bool = False) -> Tensor:
        """Decoded value of the online (or slow) critic, (...): ``sum_i p_i symexp(b_i)`` by default
        (``world_model.twohot_decode``; the same decode as the R_term head)."""
        net = self.slow_critic if slow else self.critic
        return twohot_decode(net(feat), self.critic_bins, self.world_model.cfg.twohot_decode)

    def update_slow_critic(self) -> None:
        """``slow <- slow + fraction * (critic - slow)`` for every slow-critic tensor (DreamerV3: 0.02)."""
        polyak_update(self.slow_critic, self.critic, self.cfg.slow_critic_fraction)

    def _clip(self, params) -> Tensor:
        return clip_grad_norm(params, self.cfg.grad_clip)  # <= 0: measured, not clipped

    def train_actor_critic(self, posterior: RSSMState, batch: Optional[SequenceBatch] = None) -> Dict[str, Tensor]:
        """Steps 2-5 of the iteration from posterior states (any batch shape, detached here).

        ``batch`` (same (B, T) as ``posterior``) only supplies the :func:`start_mask`; without it
        every start counts. Returns 0-dim tensors (no host sync apart from the finiteness guards).
        """
        cfg = self.cfg
        with timing.phase("imagination"):
            start = posterior.detach().flatten()
            roll = self.imagine(self.imagination_policy, start, cfg.horizon)
            with torch.no_grad():
                values = self.value(roll.feat)  # (H+1, N), online critic
                returns = lambda_returns(roll.reward, roll.cont, values, cfg.gamma, cfg.lam)  # (H, N)
                mask = start_mask(batch).reshape(-1).to(roll.cont) if batch is not None else None
                weights = continue_weights(roll.cont, mask)
                norm_before = self.return_norm.state_dict()
                self.return_norm.update(returns)
                scale = self.return_norm.scale
        feat = roll.feat[:-1]  # (H, N, F) detached: produced under no_grad
        try:
            with timing.phase("actor"):
                mean, std = self.actor.dist_params(feat)
                log_prob = self.actor.log_prob(mean, std, roll.raw_action)
                entropy = self.actor.entropy(std)
                a_loss, adv = actor_loss(log_prob, entropy, returns, values[:-1], weights, scale, cfg.entropy_scale)
                self.actor_opt.zero_grad(set_to_none=True)
                a_loss.backward()
                a_norm = self._clip(self.actor.parameters())
                check_finite({"actor_loss": a_loss, "actor_grad_norm": a_norm})
                self.actor_opt.step()
        except NonFiniteError:
            # non-finite returns must not poison the percentile EMA for the rest of the run
            self.return_norm.load_state_dict(norm_before)
            self.return_norm.to(self.device)
            raise
        with timing.phase("critic"):
            logits = self.critic(feat)
            with torch.no_grad():
                slow_logits = self.slow_critic(feat)
            c_loss = critic_loss(logits, returns, slow_logits, weights, self.critic_bins, cfg.slow_critic_scale,
                                 self.world_model.cfg.twohot_decode)
            self.critic_opt.zero_grad(set_to_none=True)
            c_loss.backward()
            c_norm = self._clip(self.critic.parameters())
            check_finite({"critic_loss": c_loss, "critic_grad_norm": c_norm})
            self.critic_opt.step()
            self.update_slow_critic()
        return {
            "actor_loss": a_loss.detach(), "critic_loss": c_loss.detach(), "entropy": entropy.detach().mean(),
            "return_mean": returns.mean(), "return_scale": scale, "value_mean": values[:-1].mean(),
            "adv_mean": adv.mean(), "actor_grad_norm": a_norm.detach(), "critic_grad_norm": c_norm.detach(),
            "action_std": std.detach().mean(), "weight_mean": weights.mean(),
            "imagined_reward_mean": roll.reward.mean(), "imagined_cont_mean": roll.cont.mean(),
        }

    def update(self, replay) -> Dict[str, float]:
        batch, posterior, wm_metrics = self.world_model_step(replay)
        ac = self.train_actor_critic(posterior, batch)
        metrics = {f"wm/{k}": v for k, v in wm_metrics.items()}
        keys = list(ac)
        vals = torch.stack([ac[k].float().reshape(()) for k in keys]).tolist()  # the single host sync
        metrics.update({f"ac/{k}": v for k, v in zip(keys, vals)})
        return metrics

    # ------------------------------------------------------------------ checkpointing
    def optimizers(self) -> Dict[str, torch.optim.Optimizer]:
        return {"world_model": self.world_model.optimizer, "actor": self.actor_opt, "critic": self.critic_opt}

    def extra_state(self) -> Dict[str, Tensor]:
        s = self.return_norm.state_dict()
        return {"return_norm_low": s["low"], "return_norm_high": s["high"]}

    def load_extra_state(self, tensors: Mapping[str, Tensor]) -> None:
        missing = [k for k in ("return_norm_low", "return_norm_high") if k not in tensors]
        if missing:
            raise KeyError(f"DreamerV3 checkpoint lacks the return-normaliser statistics {missing}")
        self.return_norm.load_state_dict({"low": tensors["return_norm_low"], "high": tensors["return_norm_high"]})
        self.return_norm.to(self.device)
