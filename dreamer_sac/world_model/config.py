"""Configuration of the world model (defaults = the paper's "Model Configurations" section).

Every field carries ``metadata["help"]``; fields with a closed set of values also carry
``metadata["choices"]``. ``grad_heads`` is a *subset* of its choices and is marked with
``metadata["multiple"] = True``. Derived sizes are properties, never stored.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, Dict, Mapping, Tuple

GRAD_HEAD_GROUPS: Tuple[str, ...] = ("decoder", "reward", "cont")


@dataclass
class WorldModelConfig:
    # --- encoder / decoder -------------------------------------------------------------------
    cnn_depth: int = field(default=32, metadata={"range": ">= 1", "help": "CNN base depth; the 4 conv layers use depth*(1,2,4,8) channels (32,64,128,256)."})
    decoder_depth: int = field(default=0, metadata={"range": ">= 0", "help": "Base depth of the image decoder's transposed convs, depth*(8,4,2,1) channels; 0 = cnn_depth (DreamerV3: the decoder mirrors the encoder)."})
    cnn_kernel: int = field(default=4, metadata={"range": ">= 1", "help": "Kernel size of every (transposed) conv layer; stride is 2."})
    mlp_units: int = field(default=256, metadata={"range": ">= 1", "help": "Hidden units of every MLP (vector encoder/decoder, reward/continue heads)."})
    mlp_layers: int = field(default=2, metadata={"range": ">= 0", "help": "Hidden layers (Linear-LayerNorm-SiLU) of every MLP."})
    decoder_proj: str = field(
        default="full",
        metadata={
            "help": "How the image decoder maps the feature to the smallest feature map: 'full' = one Linear "
            "(DreamerV3; ~8.2M params at 84x84), 'bottleneck' = Linear to mlp_units, LayerNorm, SiLU, then Linear.",
            "choices": ["full", "bottleneck"],
        },
    )
    # --- RSSM ----------------------------------------------------------------------------------
    deter: int = field(default=256, metadata={"range": ">= 1", "help": "Size of the deterministic recurrent state h (LayerNorm-GRU)."})
    stoch: int = field(default=32, metadata={"range": ">= 1", "help": "Number of categorical latent variables (discrete latent)."})
    classes: int = field(default=32, metadata={"range": ">= 1", "help": "Classes per categorical variable. The Gaussian latent uses stoch*classes dims."})
    hidden: int = field(default=256, metadata={"range": ">= 1", "help": "Hidden units of the RSSM's input, prior and posterior layers."})
    latent: str = field(
        default="discrete",
        metadata={"help": "Stochastic latent: 32x32 categorical (default) or a diagonal Gaussian of the same size (ablation A8).",
                  "choices": ["discrete", "gaussian"]},
    )
    unimix: float = field(default=0.01, metadata={"range": "[0, 1)", "help": "Uniform mix of the categorical latent: probs = (1-unimix)*softmax + unimix/classes."})
    min_std: float = field(default=0.1, metadata={"range": "> 0", "help": "Gaussian latent: std = softplus(raw) + min_std."})
    initial_state: str = field(
        default="learned",
        metadata={"help": "State that is_first resets to: 'learned' (deter = tanh(param), stoch = prior mode) or 'zero'.",
                  "choices": ["learned", "zero"]},
    )
    # --- uncertainty heads (adaptive imagination horizon, docs/adaptive_horizon.md; not in paper) ----------
    prior_heads: int = field(
        default=0,
        metadata={"range": ">= 0",
                  "help": "K extra prior heads p_i(z_t | sg(h_t)), each shaped like the prior, trained by "
                          "kl_dyn_scale * max(free_nats, KL(sg(q) || p_i)) on the real rows; their mean pairwise "
                          "Jensen-Shannon divergence is the 'disagreement' signal of dreamer_sac.uncertainty "
                          "(needs K >= 2 and the discrete latent). They read a detached h, so they never shape "
                          "the representation. 0 = none (the paper; adds no parameters)."})
    prior_head_units: int = field(
        default=0,
        metadata={"range": ">= 0", "help": "Hidden units of each extra prior head; 0 = hidden (the prior's own width)."})
    kl_head: bool = field(
        default=False,
        metadata={"help": "Train a head g(sg(h_t)) that predicts symlog KL(q(z_t | h_t, e_t) || p(z_t | h_t)) on the "
                          "real rows (symlog MSE, scale 1); its symexp is the 'kl_head' signal of "
                          "dreamer_sac.uncertainty. False = none (the paper; adds no parameters)."})
    # --- loss scales -----------------------------------------------------------------------------
    kl_dyn_scale: float = field(default=0.5, metadata={"range": ">= 0", "help": "Scale of the dynamics KL, max(free_nats, KL(sg(q) || p))."})
    kl_rep_scale: float = field(default=0.1, metadata={"range": ">= 0", "help": "Scale of the representation KL, max(free_nats, KL(q || sg(p)))."})
    free_nats: float = field(default=1.0, metadata={"range": ">= 0", "help": "Free bits: each KL term is clamped from below at this value (per step)."})
    image_loss_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "Scale of the image reconstruction loss (MSE summed over pixels)."})
    vector_loss_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "Scale of the vector reconstruction loss (symlog MSE summed over dims)."})
    reward_eff_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "lambda_1 of paper Eq. 16: scale of the R_eff MSE."})
    reward_lane_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "lambda_2 of paper Eq. 16: scale of the R_lane MSE."})
    reward_term_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "lambda_3 of paper Eq. 16: scale of the R_term two-hot cross-entropy."})
    cont_loss_scale: float = field(default=1.0, metadata={"range": ">= 0", "help": "Scale of the continue head's Bernoulli NLL."})
    terminal_weight: float = field(
        default=1.0,
        metadata={"range": ">= 1", "help": "Weight of the rows that end an episode (terminated_t = 1: crash, "
                                            "out of road, arrival) in the reward-head and continue-head losses, "
                                            "a weighted mean over the transition rows; 1 = every row alike (the "
                                            "paper; DreamerV3). Screened harmful at 10 (docs/world_model.md)."})
    head_input: str = field(
        default="state_action",
        metadata={"help": "What the reward and continue heads read for the transition (s_t, a_t) -> s_{t+1}: "
                          "'state_action' = concat(feature(s_t), a_t), the paper's R(s_t, a_t) (Eq. 3); "
                          "'next_state' = feature(s_{t+1}), the state the transition leads to (DreamerV3's "
                          "alignment: in training the posterior of o_{t+1}, which shows a crash that happened; "
                          "in imagination the prior). Screened, not adopted (docs/world_model.md).",
                  "choices": ("state_action", "next_state")})
    # --- two-hot bins (symlog space) -------------------------------------------------------------
    reward_bins: int = field(default=255, metadata={"range": ">= 2", "help": "Number of two-hot bins of the R_term head."})
    bins_low: float = field(default=-20.0, metadata={"help": "Lowest bin, in symlog space."})
    bins_high: float = field(default=20.0, metadata={"help": "Highest bin, in symlog space."})
    twohot_decode: str = field(
        default="expected",
        metadata={"help": "How two-hot heads (R_term, the DreamerV3 baseline's critic) are decoded: 'expected' = "
                          "sum_i p_i symexp(b_i), the mixture's mean (current DreamerV3 code; issue 12); "
                          "'symexp_mean' = symexp(sum_i p_i b_i), biased towards the larger mode (the package's "
                          "decode before issue 12). The paper is silent.",
                  "choices": ["expected", "symexp_mean"]})
    # --- numerics ---------------------------------------------------------------------------------
    norm_precision: str = field(
        default="auto",
        metadata={"help": "LayerNorms under bf16 mixed precision: 'fp32' = computed in float32 (bf16 in and out; "
                          "statistics and weight/bias gradients in float32); 'autocast' = torch's bf16 layer_norm, "
                          "whose CPU kernel sums the weight/bias gradients in bf16 (34% error on the bias gradient "
                          "of the first channel LayerNorm at the cpu preset's sizes; issue 15); 'auto' = fp32 on CPU, "
                          "autocast on CUDA (whose kernel accumulates them in float32). No effect in fp32.",
                  "choices": ["auto", "fp32", "autocast"]})
    compile_channel_norm: bool = field(
        default=False,
        metadata={"help": "Run the image encoder's and decoder's channel LayerNorms as torch.compile'd kernels while "
                          "training (needs a C++ compiler on CPU; first update ~10-20 s slower; falls back to eager "
                          "with a warning where compiling fails). Same math as norm_precision='fp32'."})
    # --- gradient routing (ablations A5/A6) ------------------------------------------------------
    grad_heads: Tuple[str, ...] = field(
        default=GRAD_HEAD_GROUPS,
        metadata={"help": "Head groups whose loss gradients reach the representation (encoder + RSSM); "
                          "a group left out reads feature.detach(). A5 = ('reward','cont'), A6 = ('decoder',).",
                  "choices": list(GRAD_HEAD_GROUPS), "multiple": True},
    )
    # --- optimiser ---------------------------------------------------------------------------------
    lr: float = field(default=1e-4, metadata={"range": "> 0", "help": "Adam learning rate of the world model."})
    eps: float = field(default=1e-8, metadata={"range": "> 0", "help": "Adam epsilon."})
    grad_clip: float = field(default=1000.0, metadata={"help": "Clip the global gradient norm at this value (<= 0 disables clipping)."})

    def __post_init__(self) -> None:
        if isinstance(self.grad_heads, str):
            self.grad_heads = tuple(s for s in self.grad_heads.replace(",", " ").split() if s)
        else:
            self.grad_heads = tuple(self.grad_heads)

    # --- derived sizes ------------------------------------------------------------------------
    @property
    def stoch_dim(self) -> int:
        """Flattened size of z: stoch*classes (1024) for both latent kinds."""
        return self.stoch * self.classes

    @property
    def feature_dim(self) -> int:
        """Size of concat(h, z): deter + stoch*classes (1280)."""
        return self.deter + self.stoch_dim

    @property
    def cnn_channels(self) -> Tuple[int, ...]:
        return tuple(self.cnn_depth * m for m in (1, 2, 4, 8))

    @property
    def loss_scales(self) -> Dict[str, float]:
        """The ONE mapping from loss name to its scale (used by WorldModel.loss)."""
        return {
            "image": self.image_loss_scale,
            "vector": self.vector_loss_scale,
            "r_eff": self.reward_eff_scale,
            "r_lane": self.reward_lane_scale,
            "r_term": self.reward_term_scale,
            "cont": self.cont_loss_scale,
            "kl_dyn": self.kl_dyn_scale,
            "kl_rep": self.kl_rep_scale,
        }

    # --- checks / (de)serialisation -------------------------------------------------------------
    CONFIG_BLOCK = "world_model"  # the name check_fields gives the fields in its messages

    def validate(self) -> "WorldModelConfig":
        from dreamer_sac.config import ConfigError, check_fields

        check_fields(self)  # choices (grad_heads: a subset) and ranges of the fields' metadata
        if self.cnn_kernel % 2 != 0:
            raise ConfigError(f"world_model.cnn_kernel={self.cnn_kernel!r}: must be even (stride 2, padding kernel/2-1)")
        if not self.bins_low < self.bins_high:
            raise ConfigError(f"world_model.bins_low={self.bins_low!r}: must be < world_model.bins_high={self.bins_high!r}")
        return self

    def to_dict(self) -> Dict[str, Any]:
        d = asdict(self)
        d["grad_heads"] = list(self.grad_heads)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "WorldModelConfig":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"WorldModelConfig got unknown field(s) {unknown}; known fields: {sorted(known)}")
        return cls(**dict(d))
