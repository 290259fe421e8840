"""Typed containers shared by the replay, the world model and the agents.

Time alignment of one stored episode (the convention every module follows)
==========================================================================

An episode with L actions is stored as L + 1 rows. Row t holds the observation the agent saw
*before* acting, the action it took there, and what that action produced::

    row t      :   0        1        2      ...    L-1       L   (final observation)
    obs        :   o_0      o_1      o_2    ...    o_{L-1}   o_L
    action     :   a_0      a_1      a_2    ...    a_{L-1}   0     (no action from o_L)
    r_eff/lane/
    term, reward:  r_0      r_1      r_2    ...    r_{L-1}   0     r_t = R(o_t, a_t)   (paper Eq. 6)
    terminated :   0        0        0      ...    d         0     d = 1 for crash/out/arrive
    cont       :   1        1        1      ...    1-d       1     c_t = 1 - terminated_t
    is_first   :   1        0        0      ...    0         0
    is_last    :   0        0        0      ...    0         1     row L carries no transition

The paper writes reward and continue as functions of (s_t, a_t) (Sec. 3.1, Eq. 3), so the heads
read ``concat(feature_t, a_t)`` and are trained on rows with ``is_last == 0`` only. The RSSM
consumes the *previous* action: ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})`` (Eq. 2), i.e. the action
stored one row earlier, and zero (with a state reset) where ``is_first`` is set.

A time limit is not a termination: a truncated episode ends with ``terminated = 0`` on row L-1
(so ``cont = 1`` and the critic bootstraps from the posterior of o_L), and the env's
``truncated`` flag is kept separately on row L-1 for logging only.

A real SAC transition (s_t, a_t, r_t, c_t, s_{t+1}) exists for every row t with ``is_last[t] == 0``
and t + 1 inside the sampled segment; s_{t+1} is the posterior of row t + 1, which by the layout
above always belongs to the same episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch

# the declaration of an environment's reward parts (torch-free, so the envs can import it)
from dreamer_sac.envs.rewards import DEFAULT_REWARD_PARTS, RESERVED_NAMES, RewardPart

OBSERVATION_FIELDS = ("image", "vector", "action")
FLAG_FIELDS = ("terminated", "truncated", "is_first", "is_last")
assert set(OBSERVATION_FIELDS + FLAG_FIELDS) == set(RESERVED_NAMES), "a reward part may not take a column's name"
DEFAULT_REWARD_NAMES = tuple(p.name for p in DEFAULT_REWARD_PARTS)


def sum_parts(parts: Mapping[str, torch.Tensor]) -> torch.Tensor:
    """The sum of reward-part tensors, in declaration order (paper Eq. 6); at least one part."""
    values = iter(parts.values())
    total = next(values)
    for v in values:
        total = total + v
    return total


def reward_names(parts: Sequence) -> Tuple[str, ...]:
    """Names of reward parts given as RewardPart declarations or names."""
    return tuple(p.name if isinstance(p, RewardPart) else str(p) for p in parts)


class SequenceBatch:
    """B segments of T consecutive replay rows, laid out as in the module docstring.

    Shapes: ``image`` (B, T, C, H, W) uint8; ``vector`` (B, T, V) float32; ``action`` (B, T, A);
    every other field (B, T) float32 (flags are 0/1 floats so they can be used as masks).
    ``rewards`` maps each reward part the environment declares to its (B, T) tensor, in
    declaration order; a part is also an attribute (``batch.r_eff``). Build it with keywords:
    every keyword besides the observation and flag fields is a reward part.
    """

    def __init__(self, *, image: torch.Tensor, vector: torch.Tensor, action: torch.Tensor, terminated: torch.Tensor,
                 truncated: torch.Tensor, is_first: torch.Tensor, is_last: torch.Tensor,
                 rewards: Optional[Mapping[str, torch.Tensor]] = None, **parts: torch.Tensor):
        self.image, self.vector, self.action = image, vector, action
        self.terminated, self.truncated, self.is_first, self.is_last = terminated, truncated, is_first, is_last
        self.rewards: Dict[str, torch.Tensor] = {**(rewards or {}), **parts}

    def __getattr__(self, name: str) -> torch.Tensor:
        rewards = self.__dict__.get("rewards")
        if rewards is not None and name in rewards:
            return rewards[name]
        raise AttributeError(f"SequenceBatch has no field or reward part {name!r}")

    @property
    def reward_parts(self) -> Tuple[str, ...]:
        return tuple(self.rewards)

    @property
    def reward(self) -> torch.Tensor:
        """Total reward, the sum of the parts (paper Eq. 6: R = R_eff + R_lane + R_term)."""
        return sum_parts(self.rewards)

    @property
    def cont(self) -> torch.Tensor:
        """Continuation flag c_t = 1 - terminated_t (a truncation keeps c_t = 1)."""
        return 1.0 - self.terminated

    @property
    def valid(self) -> torch.Tensor:
        """1 where the row carries a transition (an action was taken), 0 on final-observation rows."""
        return 1.0 - self.is_last

    @property
    def shape(self) -> tuple:
        return tuple(self.action.shape[:2])

    def to(self, device: torch.device | str) -> "SequenceBatch":
        return SequenceBatch(**{k: v.to(device, non_blocking=True) for k, v in self.as_dict().items()})

    def as_dict(self) -> Dict[str, torch.Tensor]:
        """Every column by name: observation fields, reward parts, flags (the replay's column order)."""
        out = {k: getattr(self, k) for k in OBSERVATION_FIELDS}
        out.update(self.rewards)
        out.update({k: getattr(self, k) for k in FLAG_FIELDS})
        return out

    def replace(self, **changes: torch.Tensor) -> "SequenceBatch":
        """A copy with some columns (fields or reward parts) replaced."""
        cols = self.as_dict()
        unknown = [k for k in changes if k not in cols]
        if unknown:
            raise KeyError(f"SequenceBatch.replace: unknown columns {unknown}; columns are {list(cols)}")
        return SequenceBatch(**{**cols, **changes})

    def time_slice(self, start: int, stop: Optional[int] = None) -> "SequenceBatch":
        """Rows ``[start, stop)`` of every segment, every column alike (views, no copy): the
        burn-in split of a sampled segment (``train.burn_in``, :meth:`WorldModel.loss`)."""
        return SequenceBatch(**{k: v[:, start:stop] for k, v in self.as_dict().items()})

    def validate(self) -> None:
        """Shape checks at the module boundary, with messages naming the field."""
        B, T = self.shape
        assert self.image.dim() == 5 and tuple(self.image.shape[:2]) == (B, T), f"image {tuple(self.image.shape)} vs (B,T)=({B},{T})"
        assert self.image.dtype == torch.uint8, f"image must be uint8, got {self.image.dtype}"
        assert self.vector.dim() == 3 and tuple(self.vector.shape[:2]) == (B, T), f"vector {tuple(self.vector.shape)}"
        assert self.rewards, "a SequenceBatch needs at least one reward part"
        for name in self.reward_parts + FLAG_FIELDS:
            t = getattr(self, name)
            assert tuple(t.shape) == (B, T), f"{name} has shape {tuple(t.shape)}, expected ({B}, {T})"


# the columns of the default layout (the paper's three reward parts)
FIELDS = OBSERVATION_FIELDS + DEFAULT_REWARD_NAMES + FLAG_FIELDS


@dataclass
class ReplayRow:
    """One replay row, laid out as in the module docstring: the observation seen before acting,
    the action taken there and what it produced. ``rewards`` maps each reward part (``r_eff``, ...)
    to its value; a final-observation row (``is_last``, made by :meth:`final`) carries none."""

    image: np.ndarray
    vector: np.ndarray
    action: np.ndarray
    rewards: Mapping[str, float] = field(default_factory=dict)
    terminated: bool = False
    truncated: bool = False
    is_first: bool = False
    is_last: bool = False

    @classmethod
    def final(cls, obs: Mapping[str, np.ndarray], action_dim: int) -> "ReplayRow":
        """The final-observation row of an episode: ``obs``, zero action, no reward, ``is_last``."""
        return cls(obs["image"], obs["vector"], np.zeros(action_dim, np.float32), is_last=True)

    def columns(self, reward_parts: Sequence[str]) -> Dict[str, object]:
        """The row as replay columns; every part of ``reward_parts`` must be given (absent ones
        are 0 on a final-observation row only), and no other."""
        unknown = [k for k in self.rewards if k not in reward_parts]
        missing = [] if self.is_last else [k for k in reward_parts if k not in self.rewards]
        if unknown or missing:
            raise KeyError(f"replay row rewards: missing {missing}, unknown {unknown}; expected {list(reward_parts)}")
        out: Dict[str, object] = {"image": self.image, "vector": self.vector, "action": self.action}
        out.update({k: float(self.rewards.get(k, 0.0)) for k in reward_parts})
        out.update(terminated=float(self.terminated), truncated=float(self.truncated), is_first=float(self.is_first),
                   is_last=float(self.is_last))
        return out


def start_mask(batch: SequenceBatch) -> torch.Tensor:
    """(B, T) weight of each row as an imagination start: 0 for the final observation of a
    *terminated* episode, else 1.

    The terminal flag sits on the transition row ``L-1`` and the terminal observation is row
    ``L`` (``is_last``), so row ``t`` is a dead start when ``is_last[t]`` and ``terminated[t-1]``.
    The reward and continue heads are never trained on such rows (they carry no transition), so
    a rollout from there reads untrained heads. DreamerV3 weights every imagined step by the
    continue *including* that of the start state, ``1 - is_terminal`` (Hafner et al., 2023,
    arXiv:2301.04104, "Actor Critic Learning"). Row 0 cannot see its predecessor and always counts;
    truncated episodes keep their final observation as a live start.
    """
    mask = torch.ones_like(batch.is_last)
    mask[:, 1:] = 1.0 - batch.is_last[:, 1:] * batch.terminated[:, :-1]
    return mask
