"""PPO baseline (paper Sec. 4.2; Schulman et al. 2017) with GAE (Schulman et al. 2016), following
Stable-Baselines3's PPO where the paper is silent.

Network: the shared observation encoder (the world model's CNN + MLP encoder,
:class:`~dreamer_sac.agents.encoder.ObservationEncoder`) -> embedding shared by

* the policy MLP (``layers`` x [Linear, LayerNorm, SiLU] of ``units``, then Linear to A) giving the
  mean of a diagonal Gaussian ``N(mu(o), exp(log_std)^2)`` with a state-independent ``log_std``
  parameter (SB3 ``DiagGaussianDistribution``);
* the value MLP (same layout, Linear to 1).

One Adam optimises encoder + heads + ``log_std``.

Acting: ``u ~ N(mu, sigma)``; the env receives ``clip(u, -1, 1)`` while ``u`` itself (and its
log-probability) is stored, as SB3 does for Box actions. Evaluation sends ``clip(mu, -1, 1)``.

Rollout and bootstrapping (one env; the trainer calls ``act`` -> ``record`` every step)::

    entry t : o_t, u_t, log pi_old(u_t|o_t), V_old(o_t), r_t, terminated_t, episode_end_t
    next value V'_t = V(o_{t+1}) = value of entry t+1            if entry t did not end an episode
                    = V(next_obs_t) computed at update time      if truncated_t (time limit), if the
                      rollout's last entry is not an episode end, or if the next recorded entry does
                      not continue from next_obs_t (a step that was not recorded, e.g. a random
                      prefill action or a simulator restart)
                    = unused                                     if terminated_t
    A, R = gae(r, V, V', terminated, episode_end, gamma, lambda)     (targets.gae; R = A + V)

Update: ``epochs`` passes over the rollout in shuffled minibatches of ``minibatch_size``; per
minibatch the advantages are normalised, and the loss is::

    L = -mean(min(rho A, clip(rho, 1 - eps, 1 + eps) A)) + value_coef mean((V(o) - R)^2) - entropy_coef mean(H)
    rho = exp(log pi(u|o) - log pi_old(u|o))

then the global gradient norm is clipped at ``max_grad_norm`` and one Adam step is taken (after a
non-finite check). The rollout is discarded afterwards.
"""

from __future__ import annotations

import math
from typing import Dict, List, Mapping, Optional, Tuple

import numpy as np
import torch
from torch import nn

from dreamer_sac.agents.base import Agent, obs_to_tensors
from dreamer_sac.agents.baselines_config import PPOConfig
from dreamer_sac.agents.encoder import ObservationEncoder
from dreamer_sac.agents.sac import mlp
from dreamer_sac.agents.targets import gae
from dreamer_sac.utils import timing
from dreamer_sac.utils.guards import check_finite
from dreamer_sac.utils.optim import clip_grad_norm
from dreamer_sac.world_model.config import WorldModelConfig

Tensor = torch.Tensor

__all__ = ["PPOAgent", "clipped_surrogate", "gaussian_log_prob", "gaussian_entropy", "explained_variance",
           "ADAM_EPS"]

ADAM_EPS = 1e-5  # SB3 ActorCriticPolicy sets Adam's eps to 1e-5 ("small values to avoid NaN in Adam")
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


# ----------------------------------------------------------------------------- pure functions
def gaussian_log_prob(u: Tensor, mean: Tensor, log_std: Tensor) -> Tensor:
    """``sum_d log N(u_d; mean_d, exp(log_std_d)^2)``: (..., A) -> (...)."""
    z = (u - mean) * torch.exp(-log_std)
    return (-0.5 * z.pow(2) - log_std - _HALF_LOG_2PI).sum(-1)


def gaussian_entropy(log_std: Tensor) -> Tensor:
    """``sum_d (0.5 + 0.5 log(2 pi) + log_std_d)``: (..., A) -> (...)."""
    return (0.5 + _HALF_LOG_2PI + log_std).sum(-1)


def clipped_surrogate(log_prob: Tensor, old_log_prob: Tensor, advantages: Tensor, clip: float
                      ) -> Tuple[Tensor, Tensor, Tensor]:
    """PPO-clip policy loss (Schulman et al. 2017, Eq. 7, negated for minimisation).

    ``loss = -mean(min(rho A, clip(rho, 1 - clip, 1 + clip) A))``, ``rho = exp(log_prob - old_log_prob)``.
    Returns ``(loss, clip_fraction, approx_kl)``: the fraction of samples with ``|rho - 1| > clip`` and
    the KL estimate ``mean((rho - 1) - log rho)`` (SB3's, always >= 0); the last two carry no gradient.
    """
    assert log_prob.shape == old_log_prob.shape == advantages.shape, (
        f"log_prob {tuple(log_prob.shape)}, old_log_prob {tuple(old_log_prob.shape)}, advantages {tuple(advantages.shape)}")
    log_ratio = log_prob - old_log_prob
    ratio = torch.exp(log_ratio)
    surr = torch.minimum(ratio * advantages, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages)
    loss = -surr.mean()
    with torch.no_grad():
        clip_fraction = ((ratio - 1.0).abs() > clip).float().mean()
        approx_kl = ((ratio - 1.0) - log_ratio).mean()
    return loss, clip_fraction, approx_kl


def explained_variance(pred: Tensor, target: Tensor) -> Tensor:
    """``1 - Var(target - pred) / Var(target)``; NaN when ``Var(target) == 0`` (as SB3)."""
    var = target.var(correction=0)
    ev = 1.0 - (target - pred).var(correction=0) / var
    return torch.where(var > 0, ev, torch.full_like(ev, float("nan")))


# ----------------------------------------------------------------------------- rollout storage
class _Rollout:
    """Preallocated host arrays of one rollout of ``size`` single-env steps (images uint8)."""

    def __init__(self, size: int, image_shape, vector_dim: int, action_dim: int):
        self.size = int(size)
        self.image = np.zeros((size, *image_shape), np.uint8)
        self.vector = np.zeros((size, vector_dim), np.float32)
        self.u = np.zeros((size, action_dim), np.float32)  # unclipped Gaussian sample
        self.log_prob = np.zeros(size, np.float32)
        self.value = np.zeros(size, np.float32)
        self.reward = np.zeros(size, np.float32)
        self.terminated = np.zeros(size, np.float32)
        self.episode_end = np.zeros(size, np.float32)
        self.clear()

    def clear(self) -> None:
        self.n = 0
        self.boot_index: List[int] = []  # entries whose V' is V(boot_obs), computed at update time
        self.boot_image: List[np.ndarray] = []
        self.boot_vector: List[np.ndarray] = []
        self.last_next: Optional[Tuple[np.ndarray, np.ndarray]] = None  # next_obs of entry n-1

    def add_boot(self, index: int, image: np.ndarray, vector: np.ndarray) -> None:
        self.boot_index.append(index)
        self.boot_image.append(image)
        self.boot_vector.append(vector)


def _single_obs(obs: Mapping[str, np.ndarray]) -> Tuple[np.ndarray, np.ndarray]:
    image, vector = np.asarray(obs["image"]), np.asarray(obs["vector"], dtype=np.float32)
    if image.ndim == 4:
        assert image.shape[0] == 1, f"PPOAgent.record takes one env, got image {image.shape}"
        image, vector = image[0], vector.reshape(-1)
    assert image.dtype == np.uint8, f"image must be uint8, got {image.dtype}"
    return image, vector


# ----------------------------------------------------------------------------- agent
class PPOAgent(Agent):
    algo = "ppo"
    on_policy = True

    def __init__(self, wm_cfg: WorldModelConfig, cfg: PPOConfig, image_shape, vector_dim: int, action_dim: int,
                 device):
        super().__init__(device)
        cfg.validate()
        self.cfg = cfg
        self.image_shape = tuple(int(v) for v in image_shape)
        self.vector_dim, self.action_dim = int(vector_dim), int(action_dim)
        self.encoder = ObservationEncoder(wm_cfg, self.image_shape, self.vector_dim)
        E = self.encoder.embed_dim
        self.policy_net = mlp(E, self.action_dim, cfg.units, cfg.layers)
        self.value_net = mlp(E, 1, cfg.units, cfg.layers)
        self.log_std = nn.Parameter(torch.full((self.action_dim,), float(cfg.init_log_std)))
        # SB3 output-layer initialisation: orthogonal, gain 0.01 (policy mean) and 1 (value), zero bias
        nn.init.orthogonal_(self.policy_net[-1].weight, gain=0.01)
        nn.init.zeros_(self.policy_net[-1].bias)
        nn.init.orthogonal_(self.value_net[-1].weight, gain=1.0)
        nn.init.zeros_(self.value_net[-1].bias)
        self.optimizer = torch.optim.Adam(self.parameters(), lr=cfg.lr, eps=ADAM_EPS)
        self.to(self.device)
        self.rollout = _Rollout(cfg.rollout_steps, self.image_shape, self.vector_dim, self.action_dim)
        self._pending: Optional[Dict[str, np.ndarray]] = None  # what the last exploring act produced
        self.dropped_records = 0

    # ------------------------------------------------------------------ network
    def forward_heads(self, image: Tensor, vector: Tensor) -> Tuple[Tensor, Tensor]:
        """Policy mean (..., A) and value (...) from one shared embedding."""
        e = self.encoder(image, vector)
        return self.policy_net(e), self.value_net(e).squeeze(-1)

    @torch.no_grad()
    def value(self, image: Tensor, vector: Tensor) -> Tensor:
        return self.value_net(self.encoder(image, vector)).squeeze(-1)

    # ------------------------------------------------------------------ acting
    @torch.no_grad()
    def act(self, obs: Mapping[str, np.ndarray], prev_action: np.ndarray, is_first: np.ndarray, state,
            explore: bool):
        """(N, A) actions in [-1, 1]: ``clip(u)`` with ``u ~ N(mu, sigma)`` when exploring (and the
        step is remembered for :meth:`record`), ``clip(mu)`` when evaluating. Stateless."""
        image, vector = obs_to_tensors(obs, self.device)
        mean, value = self.forward_heads(image, vector)
        if not explore:
            return mean.clamp(-1.0, 1.0).cpu().numpy(), None
        log_std = self.log_std.expand_as(mean)
        u = mean + log_std.exp() * torch.randn_like(mean)
        log_prob = gaussian_log_prob(u, mean, log_std)
        action = u.clamp(-1.0, 1.0)
        a, u_np, lp, v = (t.cpu().numpy() for t in (action, u, log_prob, value))
        self._pending = {"action": a, "u": u_np, "log_prob": lp, "value": v}
        return a, None

    # ------------------------------------------------------------------ rollout
    def record(self, obs, action, reward: float, terminated: bool, truncated: bool, next_obs) -> None:
        """Append the step just taken by the last exploring :meth:`act` to the rollout.

        A step that did not come from that act (no pending act, or a different action: e.g. the
        trainer's random prefill actions) is dropped and counted in ``dropped_records``; the episode
        piece before it then bootstraps from its own next observation.
        """
        ro, pending = self.rollout, self._pending
        self._pending = None
        action = np.asarray(action, np.float32).reshape(-1)
        if pending is None or pending["action"].shape[0] != 1 or not np.allclose(action, pending["action"][0], atol=1e-6):
            if pending is not None and pending["action"].shape[0] != 1:
                raise ValueError(f"PPOAgent.record supports one env; the last act had {pending['action'].shape[0]}")
            self.dropped_records += 1
            return
        if ro.n >= ro.size:
            raise RuntimeError(f"PPO rollout is full ({ro.size} steps): call update() when ready() is True")
        image, vector = _single_obs(obs)
        next_image, next_vector = _single_obs(next_obs)
        t = ro.n
        if t > 0 and ro.episode_end[t - 1] == 0:
            prev_image, prev_vector = ro.last_next
            if not (np.array_equal(prev_image, image) and np.array_equal(prev_vector, vector)):
                # the previous entry's successor was not recorded: cut there and bootstrap from it
                ro.episode_end[t - 1] = 1.0
                ro.add_boot(t - 1, prev_image, prev_vector)
        ro.image[t], ro.vector[t] = image, vector
        ro.u[t], ro.log_prob[t], ro.value[t] = pending["u"][0], pending["log_prob"][0], pending["value"][0]
        ro.reward[t] = float(reward)
        ro.terminated[t] = float(bool(terminated))
        ro.episode_end[t] = float(bool(terminated) or bool(truncated))
        if truncated and not terminated:  # time limit: bootstrap from the env's final observation
            ro.add_boot(t, next_image.copy(), next_vector.copy())
        ro.last_next = (next_image.copy(), next_vector.copy())
        ro.n = t + 1

    def ready(self) -> bool:
        return self.rollout.n >= self.rollout.size

    def rollout_tensors(self) -> Dict[str, Tensor]:
        """The first ``n`` rollout entries as device tensors (images uint8)."""
        ro, dev, n = self.rollout, self.device, self.rollout.n
        names = ("image", "vector", "u", "log_prob", "value", "reward", "terminated", "episode_end")
        return {k: torch.as_tensor(getattr(ro, k)[:n]).to(dev) for k in names}

    @torch.no_grad()
    def compute_advantages(self, data: Optional[Dict[str, Tensor]] = None) -> Tuple[Tensor, Tensor]:
        """GAE advantages and returns (n,) of the current rollout (does not clear it)."""
        ro, cfg = self.rollout, self.cfg
        assert ro.n > 0, "PPO rollout is empty"
        data = self.rollout_tensors() if data is None else data
        boot_index, boot_image, boot_vector = list(ro.boot_index), list(ro.boot_image), list(ro.boot_vector)
        if ro.episode_end[ro.n - 1] == 0:  # rollout ends inside an episode: bootstrap from its next obs
            boot_index.append(ro.n - 1)
            boot_image.append(ro.last_next[0])
            boot_vector.append(ro.last_next[1])
        values = data["value"]
        next_values = torch.cat([values[1:], torch.zeros_like(values[:1])])
        if boot_index:
            img = torch.as_tensor(np.stack(boot_image)).to(self.device)
            vec = torch.as_tensor(np.stack(boot_vector)).to(self.device)
            idx = torch.as_tensor(boot_index, device=self.device)
            next_values[idx] = self.value(img, vec).to(values.dtype)
        adv, ret = gae(data["reward"][:, None], values[:, None], next_values[:, None], data["terminated"][:, None],
                       data["episode_end"][:, None], cfg.gamma, cfg.gae_lambda)
        return adv[:, 0], ret[:, 0]

    # ------------------------------------------------------------------ learning
    def update(self, replay=None) -> Dict[str, float]:
        """``epochs`` x shuffled minibatches on the collected rollout; clears it. ``replay`` is ignored.

        The rollout is discarded also when a non-finite loss raises (on-policy data cannot be reused
        after the policy moved); the step that :meth:`act` already took is still recorded next.
        """
        try:
            return self._update()
        finally:
            self.rollout.clear()

    def _update(self) -> Dict[str, float]:
        cfg = self.cfg
        with timing.phase("gae"):
            data = self.rollout_tensors()
            adv_all, ret_all = self.compute_advantages(data)
        n = adv_all.shape[0]
        params = [p for group in self.optimizer.param_groups for p in group["params"]]
        sums = torch.zeros(6, device=self.device)
        count = 0
        with timing.phase("optimize"):
            for _ in range(cfg.epochs):
                perm = torch.randperm(n, device=self.device)
                for start in range(0, n, cfg.minibatch_size):
                    idx = perm[start:start + cfg.minibatch_size]
                    mean, value = self.forward_heads(data["image"][idx], data["vector"][idx])
                    log_std = self.log_std.expand_as(mean)
                    log_prob = gaussian_log_prob(data["u"][idx], mean, log_std)
                    entropy = gaussian_entropy(log_std).mean()
                    adv = adv_all[idx]
                    if cfg.normalize_advantage and adv.numel() > 1:
                        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
                    policy_loss, clip_fraction, approx_kl = clipped_surrogate(log_prob, data["log_prob"][idx], adv, cfg.clip)
                    value_loss = (value - ret_all[idx]).pow(2).mean()
                    loss = policy_loss + cfg.value_coef * value_loss - cfg.entropy_coef * entropy
                    self.optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    grad_norm = clip_grad_norm(params, cfg.max_grad_norm)
                    check_finite({"ppo/loss": loss, "ppo/grad_norm": grad_norm})
                    self.optimizer.step()
                    sums += torch.stack([policy_loss.detach(), value_loss.detach(), entropy.detach(), approx_kl,
                                         clip_fraction, grad_norm.detach()])
                    count += 1
        stats = (sums / count).tolist() + [explained_variance(data["value"], ret_all).item()]
        names = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "grad_norm", "explained_variance")
        metrics = {f"ppo/{k}": float(v) for k, v in zip(names, stats)}
        metrics["ppo/std"] = float(self.log_std.detach().exp().mean())
        metrics["ppo/rollout_steps"] = float(n)
        metrics["ppo/dropped_records"] = float(self.dropped_records)
        return metrics

    def optimizers(self) -> Dict[str, torch.optim.Optimizer]:
        return {"ppo": self.optimizer}

    def parameter_counts(self) -> Dict[str, int]:
        counts = super().parameter_counts()
        counts["log_std"] = self.log_std.numel()
        return counts
