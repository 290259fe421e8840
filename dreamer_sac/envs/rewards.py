"""The paper's three reward parts (Sec. 3.3, Eqs. 3-6) as pure functions.

MetaDrive's own reward differs in two ways that matter for the heads: it *replaces* the dense reward
by the terminal bonus/penalty (the paper adds them) and returns one scalar. These functions give
the three parts separately, so the world model can learn one head for each.
"""

from __future__ import annotations

from dataclasses import dataclass

# the replay's other columns (dreamer_sac/data.py: observation fields and flags)
RESERVED_NAMES = ("image", "vector", "action", "terminated", "truncated", "is_first", "is_last")


@dataclass(frozen=True)
class RewardPart:
    """One reward term an environment declares (its ``info`` carries it under ``name`` every step;
    the class attribute ``reward_parts`` of an env lists them, docs/adding_an_environment.md).

    ``loss``: how the world model's head for it is trained: ``mse`` (one output, squared error) or
    ``twohot`` (``world_model.reward_bins`` logits, two-hot cross-entropy: for sparse, large
    values). ``scale``: its loss scale; the paper's three names take theirs from the config
    (``world_model.reward_eff_scale`` / ``reward_lane_scale`` / ``reward_term_scale``) instead."""

    name: str
    loss: str = "mse"
    scale: float = 1.0

    LOSSES = ("mse", "twohot")

    def __post_init__(self):
        if not (isinstance(self.name, str) and self.name.isidentifier()) or self.name in RESERVED_NAMES:
            raise ValueError(f"reward part name {self.name!r}: must be an identifier other than {list(RESERVED_NAMES)}")
        if self.loss not in self.LOSSES:
            raise ValueError(f"reward part {self.name!r}: loss={self.loss!r}, allowed values are {list(self.LOSSES)}")


# the paper's three parts (Eqs. 3-5): R_eff and R_lane dense (MSE heads), R_term sparse and large (two-hot)
DEFAULT_REWARD_PARTS = (RewardPart("r_eff", "mse"), RewardPart("r_lane", "mse"), RewardPart("r_term", "twohot"))


def efficiency_reward(delta_long: float, speed: float, v_max: float, forward: bool, beta_d: float, beta_s: float) -> float:
    """R_eff = beta_d (x_t - x_{t-1}) 1_pos + beta_s (v / v_max) 1_pos   (paper Eq. 3).

    ``delta_long`` is the change of the longitudinal lane coordinate over the step, ``forward`` the
    indicator 1_pos of driving in the route's direction.
    """
    if not forward:
        return 0.0
    return beta_d * delta_long + beta_s * (speed / v_max)


def lane_reward(lateral: float, lane_width: float, beta_c: float) -> float:
    """R_lane = -beta_c |y_t| / w_lane   (paper Eq. 4), with |y_t| / w_lane capped at 1.

    On the road the car's offset from the centre of its own lane is at most about half a lane
    width, so the cap never binds there; it bounds the penalty (at -beta_c per step, as MetaDrive's
    own lateral factor is clipped to [0, 1]) if the simulator ever reports a lane the car is not in.
    """
    return -beta_c * min(abs(lateral) / lane_width, 1.0)


def terminal_reward(arrived: bool, crashed: bool, out_of_road: bool,
                    success_reward: float, crash_penalty: float, out_of_road_penalty: float) -> float:
    """R_term (paper Eq. 5): +r_success on arrival, -p_crash on collision, -p_out off road, else 0.

    If a step both crashes and leaves the road, the penalty is counted once (MetaDrive's order:
    arrival, then out of road, then collision).
    """
    if arrived:
        return success_reward
    if out_of_road:
        return -out_of_road_penalty
    if crashed:
        return -crash_penalty
    return 0.0


@dataclass(frozen=True)
class RewardParts:
    r_eff: float
    r_lane: float
    r_term: float

    @property
    def total(self) -> float:
        """R = R_eff + R_lane + R_term (paper Eq. 6): terminal rewards are added, not substituted."""
        return self.r_eff + self.r_lane + self.r_term
