"""The replay's columns: one per :class:`~dreamer_sac.data.SequenceBatch` column, i.e. the
observation fields, one float32 column per declared reward part, and the flags."""

from __future__ import annotations

from typing import Sequence, Tuple

from dreamer_sac.data import DEFAULT_REWARD_NAMES, FIELDS, FLAG_FIELDS, OBSERVATION_FIELDS

REWARD_COLUMNS: Tuple[str, ...] = DEFAULT_REWARD_NAMES  # the default layout's reward parts
SCALAR_COLUMNS: Tuple[str, ...] = REWARD_COLUMNS + FLAG_FIELDS
COLUMNS: Tuple[str, ...] = OBSERVATION_FIELDS + SCALAR_COLUMNS
assert COLUMNS == FIELDS, "replay columns must match SequenceBatch fields"


def columns_for(reward_parts: Sequence[str]) -> Tuple[str, ...]:
    """The columns of a replay whose rows carry these reward parts (in this order)."""
    return OBSERVATION_FIELDS + tuple(reward_parts) + FLAG_FIELDS


def reward_parts_of(columns: Sequence[str]) -> Tuple[str, ...]:
    """The reward parts of a column list (a saved manifest's): every column that is neither an
    observation field nor a flag, in order."""
    return tuple(c for c in columns if c not in OBSERVATION_FIELDS + FLAG_FIELDS)
