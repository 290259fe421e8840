"""The replay: a ring buffer of rows (:mod:`.buffer`) saved as append-friendly chunk files
(:mod:`.persistence`). ``from dreamer_sac.replay import SequenceReplay`` is the public path."""

from dreamer_sac.replay.buffer import SequenceReplay
from dreamer_sac.data import ReplayRow
from dreamer_sac.replay.columns import COLUMNS, REWARD_COLUMNS, SCALAR_COLUMNS
from dreamer_sac.replay.persistence import FORMAT, MANIFEST_NAME

__all__ = ["COLUMNS", "FORMAT", "MANIFEST_NAME", "REWARD_COLUMNS", "ReplayRow", "SCALAR_COLUMNS", "SequenceReplay"]
