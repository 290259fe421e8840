"""Sequence replay buffer: a ring of replay rows laid out as in :mod:`dreamer_sac.data`.

One row per observation (an episode of L actions is L + 1 rows, the last one with ``is_last = 1``
and zero action/rewards). Rows are kept in insertion order in preallocated numpy arrays; once the
buffer is full the oldest rows are overwritten.

Indexing
--------
Every row has an *absolute* index: the number of rows added before it (0, 1, 2, ... forever).
It lives at physical slot ``absolute % capacity``. The rows currently held are the absolute range
``[total - size, total)``, so a segment ``[s, s + T)`` is valid iff it lies inside that range --
which is exactly "consecutive in insertion order and never joining the newest row to the oldest".
Segments may cross episode boundaries (``is_first`` marks the resets).

Persistence (``save``/``load``/``from_dir``) is :mod:`dreamer_sac.replay.persistence`.
"""

from __future__ import annotations

import secrets
from typing import Dict, Optional, Sequence, Tuple, Union

import numpy as np
import torch

from dreamer_sac.data import ReplayRow, SequenceBatch
from dreamer_sac.data import FLAG_FIELDS, reward_names
from dreamer_sac.replay.columns import REWARD_COLUMNS, columns_for
from dreamer_sac.replay.persistence import ChunkPersistence


class SequenceReplay(ChunkPersistence):
    """Ring buffer of replay rows with vectorised segment sampling and append-friendly persistence.

    Args:
        capacity: maximum number of rows (observations, including final-observation rows).
        image_shape: ``(C, H, W)`` of the uint8 image.
        vector_dim: length of the float32 vector observation (may be 0).
        action_dim: length of the float32 action.
        seed: seed of the buffer's own ``numpy.random.Generator`` (PCG64) used for sampling.
        chunk_rows: rows per chunk file written by :meth:`save`.
        reward_parts: the reward parts a row carries, one float32 column each (names or
            :class:`~dreamer_sac.data.RewardPart` declarations; default the paper's three).

    Not thread-safe: add and sample from one thread (or guard with a lock).
    """

    def __init__(
        self,
        capacity: int,
        image_shape: Tuple[int, int, int],
        vector_dim: int,
        action_dim: int,
        seed: int = 0,
        chunk_rows: int = 1024,
        reward_parts: Sequence = REWARD_COLUMNS,
    ) -> None:
        if int(capacity) <= 0:
            raise ValueError(f"capacity must be positive, got {capacity}")
        if len(tuple(image_shape)) != 3:
            raise ValueError(f"image_shape must be (C, H, W), got {image_shape}")
        if int(chunk_rows) <= 0:
            raise ValueError(f"chunk_rows must be positive, got {chunk_rows}")
        self.capacity = int(capacity)
        self.image_shape = tuple(int(x) for x in image_shape)
        self.vector_dim = int(vector_dim)
        self.action_dim = int(action_dim)
        self.chunk_rows = int(chunk_rows)
        self._reward_parts = reward_names(reward_parts)
        if not self._reward_parts or len(set(self._reward_parts)) != len(self._reward_parts):
            raise ValueError(f"reward_parts must be distinct names, at least one, got {list(self._reward_parts)}")
        self.columns = columns_for(self._reward_parts)
        self._shapes: Dict[str, tuple] = {
            "image": self.image_shape,
            "vector": (self.vector_dim,),
            "action": (self.action_dim,),
            **{k: () for k in self._reward_parts + FLAG_FIELDS},
        }
        self._dtypes: Dict[str, np.dtype] = {k: np.dtype(np.float32) for k in self.columns}
        self._dtypes["image"] = np.dtype(np.uint8)
        # np.zeros reserves the memory; pages are committed as rows are written.
        self._data: Dict[str, np.ndarray] = {
            k: np.zeros((self.capacity,) + self._shapes[k], dtype=self._dtypes[k]) for k in self.columns
        }
        self._rng = np.random.default_rng(seed)
        self._reset_counters()

    # ------------------------------------------------------------------ bookkeeping
    def _reset_counters(self) -> None:
        self._total = 0  # absolute index of the next row to be written
        self._size = 0  # rows currently held: absolute range [total - size, total)
        self._lineage = secrets.token_hex(4)  # identifies this row history for incremental saves
        self._invalidate_derived()

    def _invalidate_derived(self) -> None:
        """Forget the index arrays derived from the rows (valid transition starts, terminal rows);
        each is also recomputed whenever rows were added since (keyed by ``_total``)."""
        self._trans_cache: Tuple[int, Optional[np.ndarray]] = (-1, None)
        self._term_cache: Tuple[int, Optional[np.ndarray]] = (-1, None)

    def __len__(self) -> int:
        return self._size

    @property
    def total_added(self) -> int:
        """Number of rows ever added (the absolute index of the next row)."""
        return self._total

    @property
    def oldest(self) -> int:
        """Absolute index of the oldest row held."""
        return self._total - self._size

    @property
    def nbytes(self) -> int:
        """Bytes of the preallocated storage arrays."""
        return int(sum(a.nbytes for a in self._data.values()))

    @staticmethod
    def bytes_per_row(image_shape: Tuple[int, int, int], vector_dim: int, action_dim: int,
                      reward_parts: Sequence = REWARD_COLUMNS) -> int:
        c, h, w = image_shape
        return int(c * h * w + 4 * vector_dim + 4 * action_dim + 4 * (len(reward_parts) + len(FLAG_FIELDS)))

    @staticmethod
    def estimate_bytes(capacity: int, image_shape: Tuple[int, int, int], vector_dim: int, action_dim: int,
                       reward_parts: Sequence = REWARD_COLUMNS) -> int:
        """Storage bytes of a buffer with this layout (equals ``nbytes`` of such a buffer)."""
        return int(capacity) * SequenceReplay.bytes_per_row(image_shape, vector_dim, action_dim, reward_parts)

    def __repr__(self) -> str:
        return (
            f"SequenceReplay(size={self._size}/{self.capacity}, total_added={self._total}, "
            f"image={self.image_shape}, vector={self.vector_dim}, action={self.action_dim}, "
            f"{self.nbytes / 2**20:.1f} MiB)"
        )

    # ------------------------------------------------------------------ rng
    def rng_state(self) -> dict:
        """JSON-able state of the sampling generator."""
        return self._rng.bit_generator.state

    def set_rng_state(self, state: dict) -> None:
        expected = type(self._rng.bit_generator).__name__
        if not isinstance(state, dict) or state.get("bit_generator") != expected:
            raise ValueError(f"rng state is not a {expected} state: {str(state)[:80]}")
        self._rng.bit_generator.state = state

    def state_dict(self) -> dict:
        """Small JSON-able summary (counters + rng), handy to embed in a training checkpoint."""
        return {"total_added": self._total, "size": self._size, "lineage": self._lineage, "rng": self.rng_state()}

    # ------------------------------------------------------------------ writing
    def _check_columns(self, columns: Dict[str, object], batched: bool) -> Dict[str, np.ndarray]:
        missing = [k for k in self.columns if k not in columns]
        unknown = [k for k in columns if k not in self.columns]
        if missing or unknown:
            raise KeyError(f"replay columns: missing {missing}, unknown {unknown}; expected {list(self.columns)}")
        out: Dict[str, np.ndarray] = {}
        n = None
        for k in self.columns:
            v = columns[k]
            if isinstance(v, torch.Tensor):
                v = v.detach().cpu().numpy()
            arr = np.asarray(v)
            if k == "image":
                if arr.dtype != np.uint8:
                    raise TypeError(f"image must be uint8, got {arr.dtype}")
            else:
                arr = arr.astype(np.float32, copy=False)
            shape = self._shapes[k]
            if batched:
                if arr.ndim != len(shape) + 1 or tuple(arr.shape[1:]) != shape:
                    raise ValueError(f"{k} has shape {arr.shape}, expected (N,) + {shape}")
                if n is None:
                    n = arr.shape[0]
                elif arr.shape[0] != n:
                    raise ValueError(f"{k} has {arr.shape[0]} rows, image has {n}")
            elif tuple(arr.shape) != shape:
                raise ValueError(f"{k} has shape {arr.shape}, expected {shape}")
            out[k] = arr
        return out

    def _write_abs(self, start: int, arrays: Dict[str, np.ndarray]) -> None:
        """Write n rows at absolute indices [start, start + n) (n <= capacity), in at most two slices."""
        n = len(arrays["image"])
        p = start % self.capacity
        first = min(n, self.capacity - p)
        for k in self.columns:
            dst, src = self._data[k], arrays[k]
            dst[p : p + first] = src[:first]
            if first < n:
                dst[: n - first] = src[first:]

    def _read_abs(self, start: int, stop: int) -> Dict[str, np.ndarray]:
        """Copy of the rows at absolute indices [start, stop) (must be held)."""
        assert self.oldest <= start <= stop <= self._total
        n = stop - start
        p = start % self.capacity
        first = min(n, self.capacity - p)
        out = {}
        for k in self.columns:
            src = self._data[k]
            if first == n:
                out[k] = src[p : p + n].copy()
            else:
                out[k] = np.concatenate([src[p:], src[: n - first]])
        return out

    def newest_is_last(self) -> bool:
        """Whether the newest row is a final-observation row (True for an empty buffer)."""
        if self._size == 0:
            return True
        return bool(self._data["is_last"][(self._total - 1) % self.capacity] > 0.5)

    def mark_newest_last(self) -> None:
        """Close an episode that was cut off (killed run, dead simulator) at its newest row: the row
        keeps its observation but becomes a final-observation row (zero action and rewards,
        is_last = 1), so the transition whose result never arrived is dropped."""
        if self._size == 0:
            return
        p = (self._total - 1) % self.capacity
        for k in ("action",) + self.reward_parts + ("terminated", "truncated"):
            self._data[k][p] = 0
        self._data["is_last"][p] = 1.0
        self._invalidate_derived()

    @property
    def reward_parts(self) -> Tuple[str, ...]:
        """The reward parts a row carries (one column each)."""
        return self._reward_parts

    def add(self, row: ReplayRow) -> None:
        """Append one row (a :class:`~dreamer_sac.data.ReplayRow`; layout in :mod:`dreamer_sac.data`)."""
        cols = self._check_columns(row.columns(self.reward_parts), batched=False)
        p = self._total % self.capacity
        for k in self.columns:
            self._data[k][p] = cols[k]
        self._total += 1
        self._size = min(self._size + 1, self.capacity)

    def add_batch(self, **columns) -> None:
        """Append N rows at once; every column has a leading axis of N (vectorised copy)."""
        cols = self._check_columns(columns, batched=True)
        n = len(cols["image"])
        if n == 0:
            return
        if n > self.capacity:  # only the last `capacity` rows survive
            skip = n - self.capacity
            cols = {k: v[skip:] for k, v in cols.items()}
            self._total += skip
            n = self.capacity
        self._write_abs(self._total, cols)
        self._total += n
        self._size = min(self._size + n, self.capacity)

    # ------------------------------------------------------------------ sampling
    def sample_starts(self, batch_size: int, seq_len: int) -> np.ndarray:
        """Absolute start indices of ``batch_size`` uniformly drawn valid segments of ``seq_len`` rows."""
        if seq_len <= 0 or batch_size <= 0:
            raise ValueError(f"batch_size and seq_len must be positive, got {batch_size}, {seq_len}")
        n_starts = self._size - seq_len + 1
        if n_starts <= 0:
            raise ValueError(f"replay holds {self._size} rows, need at least seq_len={seq_len}")
        return self.oldest + self._rng.integers(0, n_starts, size=batch_size)

    def gather(self, starts: np.ndarray, seq_len: int, device: Union[str, torch.device] = "cpu") -> SequenceBatch:
        """SequenceBatch of the segments ``[s, s + seq_len)`` for absolute starts ``s`` (B,)."""
        starts = np.asarray(starts, dtype=np.int64)
        if starts.size and (starts.min() < self.oldest or starts.max() + seq_len > self._total):
            raise IndexError(f"segments must lie in the held range [{self.oldest}, {self._total})")
        idx = (starts[:, None] + np.arange(seq_len, dtype=np.int64)[None, :]) % self.capacity  # (B, T)
        device = torch.device(device)
        pin = device.type == "cuda"
        out = {}
        for k in self.columns:
            t = torch.from_numpy(self._data[k][idx])
            if pin:
                t = t.pin_memory().to(device, non_blocking=True)
            elif device.type != "cpu":
                t = t.to(device)
            out[k] = t
        return SequenceBatch(**out)

    def terminal_rows(self) -> np.ndarray:
        """Absolute indices (ascending) of the held rows whose transition terminated (``terminated == 1``:
        collision, out of road, arrival; the row before the episode's final observation), once that
        final observation row is held too."""
        total, cached = self._term_cache
        if total == self._total and cached is not None:
            return cached
        phys = np.flatnonzero(self._data["terminated"])  # unwritten slots are zero
        rows = np.sort(self.oldest + (phys - self.oldest) % self.capacity)  # physical slot -> absolute index
        rows = rows[rows + 1 < self._total]  # its final observation row is held too
        self._term_cache = (self._total, rows)
        return rows

    def sample_terminal_starts(self, batch_size: int, seq_len: int, burn_in: int = 0) -> np.ndarray:
        """Absolute starts of ``batch_size`` valid segments of ``seq_len`` rows that each hold a
        terminated transition row e and its final observation e + 1.

        The terminal row is drawn uniformly among the held ones and its position in the segment
        uniformly from 0 .. T - 2 (so it is followed by its final observation), the way a uniform
        segment would place it; a start that would leave the held range is moved back inside it,
        which keeps both rows in the segment (a segment never holds fewer than the two). With no
        terminal row held yet the starts are uniform (:meth:`sample_starts`).

        ``burn_in`` = K > 0: the segment's first K rows are burn-in (``train.burn_in``), so the
        position is drawn from K .. T - 2 instead and a start is kept at or after ``oldest``; only a
        terminal row among the first K held rows can then land in the burn-in.
        """
        rows = self.terminal_rows()
        if len(rows) == 0:
            return self.sample_starts(batch_size, seq_len)
        if seq_len - burn_in < 2 or burn_in < 0:
            raise ValueError(f"seq_len must be >= burn_in + 2 to hold a terminal transition and its final row "
                             f"after the burn-in, got seq_len={seq_len}, burn_in={burn_in}")
        if self._size < seq_len:
            raise ValueError(f"replay holds {self._size} rows, need at least seq_len={seq_len}")
        e = rows[self._rng.integers(0, len(rows), size=batch_size)]
        pos = self._rng.integers(burn_in, seq_len - 1, size=batch_size)
        return np.clip(e - pos, self.oldest, self._total - seq_len)

    def sample(self, batch_size: int, seq_len: int, device: Union[str, torch.device] = "cpu",
               terminal_fraction: float = 0.0, burn_in: int = 0) -> SequenceBatch:
        """B segments of T consecutive rows, start uniform over all valid starts. Shapes as SequenceBatch.

        ``terminal_fraction`` > 0: the last ``round(B * terminal_fraction)`` segments each hold a
        terminated transition (:meth:`sample_terminal_starts`), the others stay uniform.
        ``burn_in``: how many of the T rows are burn-in (``train.burn_in``; the terminal
        segments place their terminal row after them); T counts them.
        """
        if not 0.0 <= float(terminal_fraction) <= 1.0:
            raise ValueError(f"terminal_fraction must be in [0, 1], got {terminal_fraction}")
        n_term = int(round(batch_size * float(terminal_fraction)))
        if n_term == 0:
            return self.gather(self.sample_starts(batch_size, seq_len), seq_len, device)
        starts = self.sample_terminal_starts(n_term, seq_len, burn_in)
        if n_term < batch_size:
            starts = np.concatenate([self.sample_starts(batch_size - n_term, seq_len), starts])
        return self.gather(starts, seq_len, device)

    def _transition_starts(self) -> np.ndarray:
        total, cached = self._trans_cache
        if total == self._total and cached is not None:
            return cached
        starts = np.arange(self.oldest, self._total - 1, dtype=np.int64)
        phys = starts % self.capacity
        nxt = (starts + 1) % self.capacity
        # Row t carries a transition iff it is not a final observation; also refuse t+1 being a
        # fresh episode start (guards against an episode that was cut without its final row).
        ok = (self._data["is_last"][phys] == 0) & (self._data["is_first"][nxt] == 0)
        starts = starts[ok]
        self._trans_cache = (self._total, starts)
        return starts

    def sample_transitions(self, batch_size: int, device: Union[str, torch.device] = "cpu") -> SequenceBatch:
        """B transitions as T=2 segments: row 0 has is_last == 0 and row 1 is its next observation."""
        starts = self._transition_starts()
        if len(starts) == 0:
            raise ValueError("replay holds no complete transition yet")
        if batch_size <= 0:
            raise ValueError(f"batch_size must be positive, got {batch_size}")
        chosen = starts[self._rng.integers(0, len(starts), size=batch_size)]
        return self.gather(chosen, 2, device)
