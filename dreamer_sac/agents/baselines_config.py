"""Configuration of the baselines (paper Sec. 4.2). Where the paper is silent the default is the
published default of the original method, named in the help text."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class DreamerV3Config:
    """Actor-critic trained only on imagined rollouts (Hafner et al. 2023, 'DreamerV3')."""

    horizon: int = field(default=15, metadata={"range": ">= 1", "help": "Imagination horizon (DreamerV3 default 15)."})
    gamma: float = field(default=0.99, metadata={"range": "(0, 1]", "help": "Discount (paper: 0.99 for all methods; DreamerV3 uses 0.997)."})
    lam: float = field(default=0.95, metadata={"range": "[0, 1]", "help": "lambda of the lambda-returns (DreamerV3: 0.95)."})
    actor_lr: float = field(default=3e-5, metadata={"help": "Actor Adam lr (DreamerV3: 3e-5)."})
    critic_lr: float = field(default=3e-5, metadata={"help": "Critic Adam lr (DreamerV3: 3e-5)."})
    adam_eps: float = field(default=1e-5, metadata={"help": "Adam epsilon of actor and critic (DreamerV3: 1e-5)."})
    grad_clip: float = field(default=100.0, metadata={"help": "Gradient-norm clip of actor and critic (DreamerV3: 100)."})
    entropy_scale: float = field(default=3e-4, metadata={"help": "Entropy bonus eta (DreamerV3: 3e-4)."})
    return_norm_decay: float = field(default=0.99, metadata={"help": "EMA decay of the 5th/95th return percentiles (DreamerV3: 0.99)."})
    return_norm_low: float = field(default=0.05, metadata={"range": "[0, 1]", "help": "Lower return percentile (DreamerV3: 5%)."})
    return_norm_high: float = field(default=0.95, metadata={"range": "[0, 1]", "help": "Upper return percentile (DreamerV3: 95%)."})
    slow_critic_fraction: float = field(default=0.02, metadata={"help": "EMA rate of the slow critic (DreamerV3: 0.02 per update)."})
    slow_critic_scale: float = field(default=1.0, metadata={"help": "Weight of the slow-critic regulariser (DreamerV3: 1.0)."})
    units: int = field(default=256, metadata={"range": ">= 1", "help": "Hidden units of actor and critic (paper: 2x256 for all methods)."})
    layers: int = field(default=2, metadata={"range": ">= 0", "help": "Hidden layers of actor and critic."})
    min_std: float = field(default=0.1, metadata={"help": "Lower bound of the actor's std (DreamerV3: 0.1)."})
    max_std: float = field(default=1.0, metadata={"help": "Upper bound of the actor's std (DreamerV3: 1.0)."})
    critic_bins: int = field(default=255, metadata={"range": ">= 2", "help": "Two-hot bins of the symlog critic (DreamerV3: 255)."})

    CONFIG_BLOCK = "dreamerv3"  # the name check_fields gives the fields in its messages

    def validate(self) -> None:
        from dreamer_sac.config import ConfigError, check_fields

        check_fields(self)
        if not self.return_norm_low < self.return_norm_high:
            raise ConfigError(f"dreamerv3.return_norm_low={self.return_norm_low!r}: must be < "
                              f"dreamerv3.return_norm_high={self.return_norm_high!r}")


@dataclass
class ModelFreeSACConfig:
    """Model-free SAC on the shared image+vector encoder (Haarnoja et al. 2018); the SAC
    hyperparameters themselves come from the `sac` block, shared with Dreamer-SAC."""

    batch_size: int = field(default=256, metadata={"range": ">= 1", "help": "Transitions per update (Stable-Baselines3 SAC default 256)."})
    encoder_lr: float = field(default=3e-4, metadata={"help": "Adam lr of the encoder, trained by the critic loss (SAC-AE practice)."})
    target_encoder: bool = field(
        default=True, metadata={"help": "Encode s' for the target with a Polyak-averaged copy of the encoder (SAC-AE, Yarats "
                                        "et al. 2019; DrQ), as the target critics are; False = the online encoder (this "
                                        "baseline before issue 12; checkpoints of such runs need False to load)."})
    encoder_tau: float = field(default=0.05, metadata={"range": "(0, 1]", "help": "Polyak rate of the target encoder per update (SAC-AE: 0.05)."})

    CONFIG_BLOCK = "sac_baseline"  # the name check_fields gives the fields in its messages

    def validate(self) -> None:
        from dreamer_sac.config import check_fields

        check_fields(self)


@dataclass
class PPOConfig:
    """PPO with GAE (Schulman et al. 2017); defaults of Stable-Baselines3's PPO where the paper is silent."""

    rollout_steps: int = field(default=2048, metadata={"help": "Env steps per rollout (SB3: n_steps 2048)."})
    epochs: int = field(default=10, metadata={"range": ">= 1", "help": "Epochs over each rollout (SB3: 10)."})
    minibatch_size: int = field(default=64, metadata={"range": ">= 1", "help": "Minibatch size (SB3: 64)."})
    lr: float = field(default=3e-4, metadata={"help": "Adam lr (SB3: 3e-4)."})
    gamma: float = field(default=0.99, metadata={"help": "Discount (paper: 0.99)."})
    gae_lambda: float = field(default=0.95, metadata={"help": "GAE lambda (SB3: 0.95)."})
    clip: float = field(default=0.2, metadata={"help": "Clip range of the surrogate (SB3: 0.2)."})
    entropy_coef: float = field(default=0.0, metadata={"help": "Entropy bonus (SB3: 0.0)."})
    value_coef: float = field(default=0.5, metadata={"help": "Value-loss weight (SB3: 0.5)."})
    max_grad_norm: float = field(default=0.5, metadata={"help": "Gradient clip (SB3: 0.5; <= 0: off)."})
    units: int = field(default=256, metadata={"help": "Hidden units of the policy and value MLPs (paper: 2x256)."})
    layers: int = field(default=2, metadata={"help": "Hidden layers of the policy and value MLPs."})
    normalize_advantage: bool = field(default=True, metadata={"help": "Normalise advantages per minibatch (SB3: True)."})
    init_log_std: float = field(default=0.0, metadata={"help": "Initial log std of the Gaussian policy (SB3: 0.0)."})

    CONFIG_BLOCK = "ppo"  # the name check_fields gives the fields in its messages

    def validate(self) -> None:
        from dreamer_sac.config import ConfigError, check_fields

        check_fields(self)
        if self.rollout_steps < self.minibatch_size:
            raise ConfigError(f"ppo.rollout_steps={self.rollout_steps}: must be >= ppo.minibatch_size={self.minibatch_size}")
