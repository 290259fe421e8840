"""The replay's columns: one per :class:`~dreamer_sac.data.SequenceBatch` field."""

from __future__ import annotations

from typing import Tuple

from dreamer_sac.data import FIELDS

REWARD_COLUMNS: Tuple[str, ...] = ("r_eff", "r_lane", "r_term")
SCALAR_COLUMNS: Tuple[str, ...] = REWARD_COLUMNS + ("terminated", "truncated", "is_first", "is_last")
COLUMNS: Tuple[str, ...] = ("image", "vector", "action") + SCALAR_COLUMNS
assert set(COLUMNS) == set(FIELDS), "replay columns must match SequenceBatch fields"
