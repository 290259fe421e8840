"""Configuration of the SAC learner and of the Dreamer-SAC data mix.

Defaults are the paper's (Sec. 4.1.1 "Model Configurations"); fields the paper does not state are
marked "(not in paper)" in their help text, with the source of the default.
Every field carries ``metadata["help"]``; closed sets also carry ``metadata["choices"]``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

from dreamer_sac.config import ConfigError, check_fields


@dataclass
class SACConfig:
    """Soft Actor-Critic on feature vectors (shared by Dreamer-SAC and the model-free SAC baseline)."""

    actor_lr: float = field(default=3e-4, metadata={"range": "> 0", "help": "Adam learning rate of the actor (paper: 3e-4)."})
    critic_lr: float = field(default=3e-4, metadata={"range": "> 0", "help": "Adam learning rate of the twin critics and of extra_critic_params (paper: 3e-4)."})
    alpha_lr: float = field(default=3e-4, metadata={"range": "> 0", "help": "Adam learning rate of log(alpha) (not in paper; Haarnoja et al. 2018b default 3e-4)."})
    gamma: float = field(default=0.99, metadata={"range": "(0, 1]", "help": "Discount factor (paper: 0.99)."})
    tau: float = field(default=0.005, metadata={"range": "(0, 1]", "help": "Polyak coefficient of the target critics: target <- (1-tau) target + tau online (paper: 0.005)."})
    target_entropy: Optional[float] = field(
        default=-2.0, metadata={"range": "(-inf, inf)", "help": "Target policy entropy for the alpha update (paper: -2); None means -action_dim."}
    )
    init_alpha: float = field(default=1.0, metadata={"range": "> 0", "help": "Initial entropy coefficient, i.e. log_alpha = log(init_alpha) (not in paper; 1.0 = log_alpha 0)."})
    units: int = field(default=256, metadata={"range": ">= 1", "help": "Hidden units per layer of actor and critics (paper: 256)."})
    layers: int = field(default=2, metadata={"range": ">= 1", "help": "Hidden layers (Linear-LayerNorm-SiLU) of actor and critics (paper: 2)."})
    log_std_min: float = field(default=-5.0, metadata={"help": "Lower bound of the actor's pre-tanh log std (not in paper; common SAC value)."})
    log_std_max: float = field(default=2.0, metadata={"help": "Upper bound of the actor's pre-tanh log std (not in paper; common SAC value)."})
    grad_clip: float = field(default=100.0, metadata={"range": ">= 0", "help": "Global gradient-norm clip per optimiser, 0 = off (not in paper; DreamerV3 value 100)."})
    adam_eps: float = field(default=1e-8, metadata={"range": "> 0", "help": "Adam epsilon of all three optimisers (not in paper; PyTorch default)."})

    def resolved_target_entropy(self, action_dim: int) -> float:
        """``target_entropy``, or ``-action_dim`` when it is None."""
        return float(-action_dim) if self.target_entropy is None else float(self.target_entropy)

    CONFIG_BLOCK = "sac"  # the name check_fields gives the fields in its messages

    def validate(self) -> "SACConfig":
        check_fields(self)  # target_entropy's range "(-inf, inf)": finite (or None)
        if not self.log_std_min < self.log_std_max:
            raise ConfigError(f"sac.log_std_min={self.log_std_min!r}: must be < sac.log_std_max={self.log_std_max!r}")
        return self


@dataclass
class DreamerSACConfig:
    """How SAC is fed in Dreamer-SAC: real one-step transitions plus H-step imagined rollouts."""

    horizon: int = field(default=5, metadata={"range": ">= 0", "help": "Imagination horizon H per posterior state (paper: 5); 0 = real transitions only."})
    use_real: bool = field(
        default=True, metadata={"help": "Train SAC on real replay transitions too (paper: True); False = imagined only (ablations A1, A4)."}
    )
    td_target: str = field(
        default="nstep",
        metadata={
            "help": "Target on imagined transitions: 'nstep' = Eq. 19 to the end of the rollout (paper), '1step' = Eq. 18 per transition (ablation A7).",
            "choices": ("nstep", "1step"),
        },
    )
    mask_terminal_starts: bool = field(
        default=True,
        metadata={"help": "Start no rollout from the final observation of a terminated episode, where the reward and "
                          "continue heads were never trained (as the DreamerV3 baseline). The paper is silent; "
                          "False = every posterior state starts one (the package before issue 12)."})
    imagined_weighting: str = field(
        default="none",
        metadata={"help": "Weight of imagined transition k in the critic and actor losses: 'none' = 1 (paper), "
                          "'reach' = prod_{j<k} c_j, the predicted probability that it is reached (DreamerV3-style).",
                  "choices": ("none", "reach")})
    actor_critic_updates: int = field(
        default=1,
        metadata={"range": ">= 1",
                  "help": "SAC updates (critic, actor, alpha, Polyak) per world-model update, each on fresh "
                          "imagined rollouts of the current actor from the same posterior starts and on the same "
                          "real transitions with re-computed targets (paper: 1, Algorithm 1; > 1 is the "
                          "policy-update ratio of MBPO)."})

    real_nstep: int = field(
        default=1,
        metadata={"range": ">= 1",
                  "help": "Steps of the target on real transitions: 1 = Eq. 18 (paper); n > 1 = the uncorrected "
                          "n-step return along the sampled replay segment, cut at episode ends and at the "
                          "segment's end (not in paper; Rainbow/D4PG practice, issue 12)."})

    # --- adaptive imagination horizon (not in paper; docs/adaptive_horizon.md) ---------------------------
    horizon_mode: str = field(
        default="fixed",
        metadata={"help": "'fixed' = every rollout runs dreamer_sac.horizon steps (the paper); 'adaptive' = each "
                          "rollout stops at the first state whose uncertainty signal exceeds the threshold, up to "
                          "dreamer_sac.max_horizon steps, and its n-step targets bootstrap there (horizon unused).",
                  "choices": ("fixed", "adaptive")})
    max_horizon: int = field(
        default=15, metadata={"range": ">= 1", "help": "horizon_mode='adaptive': the longest rollout H_max (fixed: unused)."})
    uncertainty: str = field(
        default="entropy",
        metadata={"help": "horizon_mode='adaptive': the signal u_k of state s_k: 'entropy' = H[p(z_k | h_k)] of the "
                          "prior (free); 'disagreement' = mean pairwise Jensen-Shannon divergence of the "
                          "world_model.prior_heads >= 2 extra priors; 'kl_head' = the predicted KL(q || p) of "
                          "world_model.kl_head. Measured on trained cpu-preset runs (docs/adaptive_horizon.md): "
                          "kl_head and disagreement predict the reward error (rho ~0.5), entropy is anti-correlated "
                          "(rho ~ -0.3); the default needs no head, the recommended is kl_head.",
                  "choices": ("entropy", "disagreement", "kl_head")})
    threshold_quantile: float = field(
        default=0.9,
        metadata={"range": "[0, 1]", "help": "horizon_mode='adaptive': the threshold's reference is this quantile of "
                                              "the signal at the rollout starts (the real rows' posterior states), "
                                              "u_0, over the batch."})
    threshold_factor: float = field(
        default=1.0, metadata={"range": "> 0", "help": "horizon_mode='adaptive': threshold = factor * reference (EMA-smoothed)."})
    threshold_ema: float = field(
        default=0.9,
        metadata={"range": "[0, 1)", "help": "horizon_mode='adaptive': tau <- ema * tau + (1 - ema) * factor * reference "
                                             "per rollout batch, starting from the first batch's value; 0 = no smoothing."})

    CONFIG_BLOCK = "dreamer_sac"  # the name check_fields gives the fields in its messages

    @property
    def rollout_horizon(self) -> int:
        """The steps an imagined rollout can run: ``horizon`` (fixed) or ``max_horizon`` (adaptive)."""
        return self.max_horizon if self.horizon_mode == "adaptive" else self.horizon

    def check_world_model(self, wm) -> "DreamerSACConfig":
        """The checks against the world model's block (``WorldModelConfig``): the adaptive horizon's
        signal needs the heads that compute it."""
        if self.horizon_mode != "adaptive":
            return self
        if self.uncertainty == "disagreement" and (wm.prior_heads < 2 or wm.latent != "discrete"):
            raise ConfigError(f"dreamer_sac.uncertainty='disagreement' needs world_model.prior_heads >= 2 and "
                              f"world_model.latent='discrete', got prior_heads={wm.prior_heads!r}, latent={wm.latent!r}")
        if self.uncertainty == "kl_head" and not wm.kl_head:
            raise ConfigError("dreamer_sac.uncertainty='kl_head' needs world_model.kl_head=True")
        return self

    def validate_in(self, cfg) -> None:
        """Checks across blocks, called by ``Config.validate`` with the whole config."""
        self.check_world_model(cfg.world_model)

    def validate(self) -> "DreamerSACConfig":
        check_fields(self)
        if self.rollout_horizon == 0 and not self.use_real:
            raise ConfigError("dreamer_sac.horizon=0 with dreamer_sac.use_real=False: leaves no data for SAC")
        if self.real_nstep > 1 and not self.use_real:
            raise ConfigError(f"dreamer_sac.real_nstep={self.real_nstep} with dreamer_sac.use_real=False: "
                              "there are no real transitions to take n-step targets on")
        return self
