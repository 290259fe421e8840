"""Soft Actor-Critic on feature vectors (paper Sec. 2.3 and 3.4; Haarnoja et al. 2018).

The learner knows nothing about world models: it sees features (RSSM latents for Dreamer-SAC,
encoder outputs for the model-free SAC baseline), actions in [-1, 1]^A and precomputed critic
targets. Targets are built by the caller from :meth:`SAC.soft_value` and
:mod:`dreamer_sac.agents.targets` (Eq. 18 for real rows, Eq. 19 for imagined rows).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Dict, Iterable, List, Optional, Tuple

import torch
import torch.nn.functional as F
from torch import nn

from dreamer_sac.utils import timing
from dreamer_sac.utils.guards import check_finite
from dreamer_sac.utils.optim import clip_grad_norm, polyak_update
from dreamer_sac.world_model.networks import hidden_layers

from .config import SACConfig
from .targets import one_step_target

Tensor = torch.Tensor

_LOG2 = math.log(2.0)
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)

__all__ = ["mlp", "Actor", "TwinCritic", "SAC", "SACRows", "tanh_log_det"]


@dataclass
class SACRows:
    """The rows of one SAC update (:meth:`SAC.update`).

    ``critic_feat`` (B, F) / ``critic_action`` (B, A) / ``critic_target`` (B,): the critic rows
    (features may carry gradient into ``extra_critic_params``; targets are constants);
    ``actor_feat`` (M, F): the states of the actor and temperature losses (detached by the update);
    ``weight``: optional per-row loss weight of the critic rows and of the actor states (then M = B;
    None = 1, the paper). The remaining fields describe where the rows came from, for metrics:
    ``n_real`` + ``n_imagined`` = B for Dreamer-SAC (real transitions first, then imagined ones).
    """

    critic_feat: Tensor
    critic_action: Tensor
    critic_target: Tensor
    actor_feat: Tensor
    n_real: int = 0
    n_imagined: int = 0
    imagined_reward: Optional[Tensor] = None  # (H, N) for metrics
    imagined_cont: Optional[Tensor] = None
    weight: Optional[Tensor] = None  # per critic/actor row; None = 1 (the paper)
    n_starts_masked: int = 0  # posterior states not used as rollout starts (terminal observations)


def mlp(in_dim: int, out_dim: int, units: int, layers: int) -> nn.Sequential:
    """(Linear -> LayerNorm -> SiLU) x layers, then a Linear output layer (paper: 2 x 256, LN, SiLU):
    the actor-critic MLP of SAC, DreamerV3 and PPO. The body is the world model's
    :func:`~dreamer_sac.world_model.networks.hidden_layers` with biases; the flat ``nn.Sequential``
    layout (``0.weight, 0.bias, ...``) is kept for checkpoints and ``TwinCritic._q_split``."""
    mods: List[nn.Module] = hidden_layers(in_dim, units, layers, bias=True)
    mods.append(nn.Linear(units if layers > 0 else in_dim, out_dim))
    return nn.Sequential(*mods)


def tanh_log_det(u: Tensor) -> Tensor:
    """``log(1 - tanh(u)^2) = 2 (log 2 - u - softplus(-2u))``, elementwise, stable for large |u|."""
    return 2.0 * (_LOG2 - u - F.softplus(-2.0 * u))


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy ``a = tanh(u)``, ``u ~ N(mu(s), sigma(s)^2)``."""

    def __init__(self, feature_dim: int, action_dim: int, units: int = 256, layers: int = 2,
                 log_std_min: float = -5.0, log_std_max: float = 2.0):
        super().__init__()
        assert log_std_min < log_std_max, f"log_std_min {log_std_min} must be < log_std_max {log_std_max}"
        self.feature_dim, self.action_dim = feature_dim, action_dim
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.net = mlp(feature_dim, 2 * action_dim, units, layers)

    def dist_params(self, feat: Tensor) -> Tuple[Tensor, Tensor]:
        """Pre-tanh mean and log std, each (..., A); log std squashed smoothly into [min, max]."""
        assert feat.shape[-1] == self.feature_dim, f"actor expects (..., {self.feature_dim}) features, got {tuple(feat.shape)}"
        mean, raw = self.net(feat).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (torch.tanh(raw) + 1.0)
        return mean, log_std

    def forward(self, feat: Tensor, deterministic: bool = False) -> Tuple[Tensor, Tensor]:
        """Sample (reparameterised) or take the mode; returns ``action`` (..., A) in [-1, 1] and ``log_prob`` (...).

        ``log pi(a|s) = sum_d [log N(u_d; mu_d, sigma_d) - log(1 - tanh(u_d)^2)]``; in deterministic
        mode ``u = mu`` and the log-density is evaluated there.
        """
        mean, log_std = self.dist_params(feat)
        if deterministic:
            eps = torch.zeros_like(mean)
        else:
            eps = torch.randn_like(mean)
        u = mean + log_std.exp() * eps
        gauss = -0.5 * eps.pow(2) - log_std - _HALF_LOG_2PI  # log N(u; mean, std) via eps = (u - mean) / std
        log_prob = (gauss - tanh_log_det(u)).sum(dim=-1)
        return torch.tanh(u), log_prob


class TwinCritic(nn.Module):
    """Two independent Q-networks on ``concat(feat, action)`` (clipped double-Q, paper Sec. 2.3)."""

    def __init__(self, feature_dim: int, action_dim: int, units: int = 256, layers: int = 2):
        super().__init__()
        self.feature_dim, self.action_dim = feature_dim, action_dim
        self.q1 = mlp(feature_dim + action_dim, 1, units, layers)
        self.q2 = mlp(feature_dim + action_dim, 1, units, layers)

    def forward(self, feat: Tensor, action: Tensor) -> Tuple[Tensor, Tensor]:
        """``feat`` (..., F), ``action`` (..., A) -> ``(q1, q2)``, each (...)."""
        assert feat.shape[-1] == self.feature_dim, f"critic expects (..., {self.feature_dim}) features, got {tuple(feat.shape)}"
        assert action.shape[-1] == self.action_dim, f"critic expects (..., {self.action_dim}) actions, got {tuple(action.shape)}"
        assert feat.shape[:-1] == action.shape[:-1], f"feat {tuple(feat.shape)} and action {tuple(action.shape)} batch dims differ"
        action = action.to(feat.dtype)
        if action.requires_grad and not feat.requires_grad:  # the actor loss
            return self._q_split(self.q1, feat, action), self._q_split(self.q2, feat, action)
        x = torch.cat([feat, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)

    def _q_split(self, net: nn.Sequential, feat: Tensor, action: Tensor) -> Tensor:
        """``net(concat(feat, action))`` with the first Linear applied column-split,
        ``W_f feat + W_a action + b`` (the same map). When only the action needs a gradient (the
        actor loss on stop-gradient states) the backward pass then skips the (rows x F) product
        that the concat would send back to the features (measured: benchmarks/README.md)."""
        first = net[0]
        w = first.weight
        x = F.linear(feat, w[:, :self.feature_dim], first.bias) + F.linear(action, w[:, self.feature_dim:])
        for layer in list(net)[1:]:
            x = layer(x)
        return x.squeeze(-1)


class SAC(nn.Module):
    """Actor, twin critics, Polyak target critics, learned temperature and their optimisers.

    Args:
        cfg: :class:`SACConfig` (validated here).
        feature_dim, action_dim: input feature width and action width.
        extra_critic_params: parameters outside this module trained by the critic loss only
            (e.g. the model-free baseline's observation encoder). They are stepped by the critic
            optimiser and included in its gradient clipping.
    """

    def __init__(self, cfg: SACConfig, feature_dim: int, action_dim: int, extra_critic_params: Iterable[nn.Parameter] = ()):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.feature_dim, self.action_dim = int(feature_dim), int(action_dim)
        self.target_entropy = cfg.resolved_target_entropy(action_dim)
        self.actor = Actor(feature_dim, action_dim, cfg.units, cfg.layers, cfg.log_std_min, cfg.log_std_max)
        self.critic = TwinCritic(feature_dim, action_dim, cfg.units, cfg.layers)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.tensor(math.log(cfg.init_alpha), dtype=torch.float32))

        own = {id(p) for p in self.parameters()}
        extra, seen = [], set()
        for p in extra_critic_params:
            assert isinstance(p, torch.Tensor) and p.requires_grad, "extra_critic_params must be tensors that require grad"
            assert id(p) not in own, "extra_critic_params must not include parameters of this SAC module"
            if id(p) not in seen:
                seen.add(id(p))
                extra.append(p)
        self._extra_critic_params = extra  # plain list: not registered, not in this module's state_dict
        self._critic_params = list(self.critic.parameters()) + extra
        self._actor_params = list(self.actor.parameters())

        self.actor_opt = torch.optim.Adam(self._actor_params, lr=cfg.actor_lr, eps=cfg.adam_eps)
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=cfg.critic_lr, eps=cfg.adam_eps)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=cfg.alpha_lr, eps=cfg.adam_eps)

    # ------------------------------------------------------------------ inference
    @property
    def alpha(self) -> Tensor:
        """Entropy coefficient ``exp(log_alpha)`` (detached 0-dim tensor)."""
        return self.log_alpha.detach().exp()

    @torch.no_grad()
    def act(self, feat: Tensor, deterministic: bool = False) -> Tensor:
        """Action (..., A) in [-1, 1]; works under ``torch.inference_mode`` too. The same action
        (and random draw) as ``self.actor(feat, deterministic)[0]``, without its log-density."""
        mean, log_std = self.actor.dist_params(feat)
        eps = torch.zeros_like(mean) if deterministic else torch.randn_like(mean)
        return torch.tanh(mean + log_std.exp() * eps)

    @torch.no_grad()
    def soft_value(self, feat: Tensor) -> Tensor:
        """``V(s) = min_i Qbar_i(s, a') - alpha log pi(a'|s)``, ``a' ~ pi(.|s)``: the bracket of Eqs. 18/19.

        Uses the *target* critics, no gradient. ``feat`` (..., F) -> (...).
        """
        action, log_prob = self.actor(feat)
        q1, q2 = self.critic_target(feat, action)
        return torch.minimum(q1, q2) - self.alpha.to(log_prob.dtype) * log_prob

    def td_target(self, reward: Tensor, cont: Tensor, next_feat: Tensor) -> Tensor:
        """Eq. 18 on real transitions: ``r + gamma c V(s')`` with ``V`` from :meth:`soft_value`."""
        return one_step_target(reward, cont, self.soft_value(next_feat), self.cfg.gamma)

    # ------------------------------------------------------------------ training
    def _clip(self, params: List[Tensor]) -> Tensor:
        return clip_grad_norm(params, self.cfg.grad_clip)  # grad_clip <= 0: the norm only

    def update(self, rows: SACRows) -> Dict[str, float]:
        """One SAC step (Algorithm 1, lines "Update critics" .. "Soft-update target critics") on
        ``rows`` (:class:`SACRows`): critic regression of ``critic_feat``/``critic_action`` on
        ``critic_target`` (Eq. 18 / 19 targets, real and imagined rows concatenated), actor and
        temperature losses on ``actor_feat``, both weighted by ``rows.weight`` (e.g. the
        probability that an imagined row is reached; None = 1).

        Returns:
            floats: critic_loss, actor_loss, alpha_loss, alpha (before the alpha step), entropy,
            q_mean, q_std, target_mean, critic_grad_norm, actor_grad_norm (pre-clip norms).
        """
        critic_feat, critic_action, critic_target, actor_feat = (rows.critic_feat, rows.critic_action,
                                                                 rows.critic_target, rows.actor_feat)
        critic_weight = actor_weight = rows.weight
        B = critic_feat.shape[0]
        assert critic_feat.dim() == 2 and critic_feat.shape[1] == self.feature_dim, (
            f"critic_feat must be (B, {self.feature_dim}), got {tuple(critic_feat.shape)}")
        assert critic_action.shape == (B, self.action_dim), f"critic_action must be ({B}, {self.action_dim}), got {tuple(critic_action.shape)}"
        assert critic_target.shape == (B,), f"critic_target must be ({B},), got {tuple(critic_target.shape)}"
        assert actor_feat.dim() == 2 and actor_feat.shape[1] == self.feature_dim, (
            f"actor_feat must be (M, {self.feature_dim}), got {tuple(actor_feat.shape)}")
        assert critic_weight is None or critic_weight.shape == (B,), f"critic_weight must be ({B},)"
        assert actor_weight is None or actor_weight.shape == actor_feat.shape[:1], f"actor_weight must be ({actor_feat.shape[0]},)"

        with timing.phase("critic"):
            critic_stats = self.update_critic(critic_feat, critic_action, critic_target, critic_weight)
        with timing.phase("actor"):
            actor_stats = self.update_actor(actor_feat, actor_weight)
        stats = torch.stack([*critic_stats.values(), *actor_stats.values()]).tolist()  # the single host sync
        return dict(zip([*critic_stats, *actor_stats], stats))

    def update_critic(self, critic_feat: Tensor, critic_action: Tensor, critic_target: Tensor,
                      weight: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """(a) Twin-critic regression mean_rows w 0.5 [(Q1 - y)^2 + (Q2 - y)^2] (w = 1: equal weight
        per row, the paper); returns 0-dim tensors (no host sync)."""
        y = critic_target.detach().clone()  # clone: also accepts inference-mode tensors
        q1, q2 = self.critic(critic_feat, critic_action)
        per_row = 0.5 * ((q1 - y).pow(2) + (q2 - y).pow(2))
        critic_loss = (per_row if weight is None else weight.detach().clone() * per_row).mean()
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_norm = self._clip(self._critic_params)
        check_finite({"critic_loss": critic_loss, "critic_grad_norm": critic_norm})
        self.critic_opt.step()
        q1 = q1.detach()
        return {"critic_loss": critic_loss.detach(), "q_mean": q1.mean(), "q_std": q1.std(correction=0),
                "target_mean": y.mean(), "critic_grad_norm": critic_norm.detach()}

    def update_actor(self, actor_feat: Tensor, weight: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """(b) actor, (c) temperature, (d) Polyak target update; returns 0-dim tensors. ``weight``
        (M,) scales each state's term of the actor and temperature losses (None = 1)."""
        # (b) actor: alpha log pi - min Q on detached states; gradients reach the actor only.
        feat = actor_feat.detach()
        w = None if weight is None else weight.detach().clone()
        alpha = self.alpha
        action, log_prob = self.actor(feat)
        a_q1, a_q2 = self.critic(feat, action)
        per_state = alpha * log_prob - torch.minimum(a_q1, a_q2)
        actor_loss = (per_state if w is None else w * per_state).mean()
        grads = torch.autograd.grad(actor_loss, self._actor_params)
        for p, g in zip(self._actor_params, grads):
            p.grad = g
        actor_norm = self._clip(self._actor_params)
        check_finite({"actor_loss": actor_loss, "actor_grad_norm": actor_norm})
        self.actor_opt.step()
        self.actor_opt.zero_grad(set_to_none=True)

        # (c) temperature: -log_alpha (log pi + target_entropy), policy term detached.
        lp = log_prob.detach()
        alpha_term = lp + self.target_entropy
        alpha_loss = -(self.log_alpha * (alpha_term if w is None else w * alpha_term)).mean()
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        # (d) Polyak: target <- target + tau (online - target).
        self.polyak_update()
        return {"actor_loss": actor_loss.detach(), "alpha_loss": alpha_loss.detach(), "alpha": alpha,
                "entropy": -lp.mean(), "actor_grad_norm": actor_norm.detach()}

    @torch.no_grad()
    def polyak_update(self, tau: float | None = None) -> None:
        """``theta_bar <- (1 - tau) theta_bar + tau theta`` for every target-critic tensor."""
        polyak_update(self.critic_target, self.critic, self.cfg.tau if tau is None else tau)

    # ------------------------------------------------------------------ checkpointing
    def optimizers_state_dict(self) -> Dict[str, dict]:
        return {"actor": self.actor_opt.state_dict(), "critic": self.critic_opt.state_dict(), "alpha": self.alpha_opt.state_dict()}

    def load_optimizers_state_dict(self, state: Dict[str, dict]) -> None:
        # deepcopy: torch's Optimizer.load_state_dict keeps same-device/dtype state tensors by
        # reference, so loading another live learner's state would otherwise alias its Adam moments.
        state = copy.deepcopy(state)
        self.actor_opt.load_state_dict(state["actor"])
        self.critic_opt.load_state_dict(state["critic"])
        self.alpha_opt.load_state_dict(state["alpha"])
