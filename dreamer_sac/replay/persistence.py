"""Chunked, append-friendly persistence of a :class:`~dreamer_sac.replay.buffer.SequenceReplay`.

``save(dir)`` writes rows in chunk files indexed by absolute row number (chunk k holds absolute rows
``[k * chunk_rows, (k + 1) * chunk_rows)``) plus ``manifest.json``, written atomically *last*.
Full chunks already present from a previous save of the same buffer are never rewritten, so
periodic saves only write the new rows. See ``docs/infrastructure.md``.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import time
import zipfile
from pathlib import Path
from typing import Dict, Optional, Tuple, Union

import numpy as np

from dreamer_sac.replay.columns import reward_parts_of
from dreamer_sac.utils.atomic import TMP_MARK, atomic_path, atomic_write_json

PathLike = Union[str, os.PathLike]

MANIFEST_NAME = "manifest.json"
FORMAT = "dreamer_sac.replay/1"
_CHUNK_PREFIX = "chunk_"


class ChunkPersistence:
    """``save``/``load``/``from_dir`` of the replay's rows as chunk files plus a manifest (mixed into
    :class:`~dreamer_sac.replay.buffer.SequenceReplay`, whose ring state it reads and writes)."""

    def _chunk_name(self, k: int, start: int, stop: int) -> str:
        base = k * self.chunk_rows
        if start == base and stop == base + self.chunk_rows:
            return f"{_CHUNK_PREFIX}{k:06d}_{self._lineage}.npz"
        return f"{_CHUNK_PREFIX}{k:06d}_{self._lineage}_{start - base}-{stop - base}.npz"

    def _previous_files(self, directory: Path) -> Dict[int, Tuple[str, int, int]]:
        """chunk index -> (file, start, stop) listed by an existing manifest of this same row
        history (same lineage): their content is exactly our rows of that range, safe to reuse."""
        try:
            m = json.loads((directory / MANIFEST_NAME).read_text())
            if m.get("format") != FORMAT or m.get("lineage") != self._lineage:
                return {}
            if int(m.get("chunk_rows", -1)) != self.chunk_rows:
                return {}
            # rows past our total would belong to a different future: do not reuse anything then
            if int(m.get("total", -1)) > self._total:
                return {}
            out = {}
            for c in m["chunks"]:
                a, b = int(c["start"]), int(c["stop"])
                if isinstance(c["file"], str) and c["file"].startswith(_CHUNK_PREFIX) and "/" not in c["file"]:
                    out[a // self.chunk_rows] = (c["file"], a, b)
            return out
        except (OSError, ValueError, KeyError, TypeError, AttributeError):
            return {}

    def save(self, directory: PathLike) -> dict:
        """Write the held rows to ``directory`` (created); returns the manifest written.

        Only chunks not already present from a previous save of this buffer are written; the
        manifest is replaced atomically last and unreferenced chunk files are removed after it.
        A crash at any point leaves the previous manifest valid and pointing at complete files.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        reusable = self._previous_files(d)
        n = self.chunk_rows
        chunks = []
        written = 0
        if self._size > 0:
            for k in range(self.oldest // n, math.ceil(self._total / n)):
                a, b = max(k * n, self.oldest), min((k + 1) * n, self._total)
                if a >= b:
                    continue
                prev = reusable.get(k)
                if prev is not None and prev[1] <= a and prev[2] == b and (d / prev[0]).is_file():
                    # already on disk (possibly with older rows we no longer hold: kept, skipped on load)
                    chunks.append({"file": prev[0], "start": prev[1], "stop": prev[2]})
                    continue
                name = self._chunk_name(k, a, b)
                arrays = self._read_abs(a, b)
                with atomic_path(d / name) as tmp:
                    with open(tmp, "wb") as f:
                        np.savez(f, **arrays)
                written += 1
                chunks.append({"file": name, "start": a, "stop": b})
        manifest = {
            "format": FORMAT,
            "lineage": self._lineage,
            "capacity": self.capacity,
            "chunk_rows": n,
            "total": self._total,
            "size": self._size,
            "columns": {k: {"dtype": self._dtypes[k].name, "shape": list(self._shapes[k])} for k in self.columns},
            "chunks": chunks,
            "rng_state": self.rng_state(),
            "saved_at": time.time(),
        }
        atomic_write_json(d / MANIFEST_NAME, manifest)
        keep = {c["file"] for c in chunks}
        for f in d.iterdir():
            stale_tmp = f.name.startswith("." + _CHUNK_PREFIX) and TMP_MARK in f.name
            if (f.name.startswith(_CHUNK_PREFIX) and f.suffix == ".npz" and f.name not in keep) or stale_tmp:
                try:
                    f.unlink()
                except OSError:
                    pass
        manifest["chunks_written"] = written
        return manifest

    @staticmethod
    def read_manifest(directory: PathLike) -> dict:
        """Parse and sanity-check ``directory/manifest.json``; ValueError naming the file otherwise."""
        path = Path(directory) / MANIFEST_NAME
        if not path.is_file():
            raise ValueError(f"{path}: replay manifest not found")
        try:
            m = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ValueError(f"{path}: corrupt replay manifest ({e})") from None
        if not isinstance(m, dict) or m.get("format") != FORMAT:
            raise ValueError(f"{path}: not a {FORMAT} manifest")
        try:
            total, size = int(m["total"]), int(m["size"])
            chunks = sorted(m["chunks"], key=lambda c: int(c["start"]))
            for c in chunks:
                c["start"], c["stop"] = int(c["start"]), int(c["stop"])
                if not isinstance(c["file"], str) or "/" in c["file"] or "\\" in c["file"] or c["file"].startswith("."):
                    raise ValueError(f"bad chunk file name {c['file']!r}")
            if not isinstance(m["columns"], dict) or int(m["chunk_rows"]) <= 0:
                raise ValueError("bad columns/chunk_rows")
            if not (isinstance(m["lineage"], str) and re.fullmatch(r"[0-9a-f]{1,32}", m["lineage"])):
                raise ValueError(f"bad lineage {m['lineage']!r}")
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{path}: corrupt replay manifest ({e!r})") from None
        if chunks:
            for prev, nxt in zip(chunks, chunks[1:]):
                if prev["stop"] != nxt["start"]:
                    raise ValueError(f"{path}: chunks are not contiguous ({prev['file']} -> {nxt['file']})")
            held_from = total - size  # chunk files may start earlier (rows evicted since they were written)
            if chunks[-1]["stop"] != total or size <= 0 or not chunks[0]["start"] <= held_from < chunks[0]["stop"]:
                raise ValueError(f"{path}: chunks cover [{chunks[0]['start']}, {chunks[-1]['stop']}) but total={total}, size={size}")
        elif size != 0:
            raise ValueError(f"{path}: size={size} but no chunks listed")
        m["chunks"] = chunks
        return m

    def _validate_layout(self, m: dict, where: Path) -> None:
        cols = m["columns"]
        saved_parts = reward_parts_of(list(cols))
        if saved_parts != self.reward_parts:
            raise ValueError(f"{where}: the replay on disk holds the reward parts {list(saved_parts)} but this buffer "
                             f"(the environment) declares {list(self.reward_parts)}")
        for k in self.columns:
            if k not in cols:
                raise ValueError(f"{where}: column {k!r} missing")
            shape, dtype = tuple(cols[k].get("shape", ())), cols[k].get("dtype")
            if shape != self._shapes[k] or dtype != self._dtypes[k].name:
                raise ValueError(
                    f"{where}: column {k!r} is {dtype}{list(shape)} on disk but this buffer expects "
                    f"{self._dtypes[k].name}{list(self._shapes[k])}"
                )

    def _load_chunk(self, path: Path, start: int, stop: int) -> Dict[str, np.ndarray]:
        if not path.is_file():
            raise ValueError(f"{path}: replay chunk listed in the manifest is missing")
        n = stop - start
        try:
            z = np.load(path, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise ValueError("not an .npz archive")
            with z:
                out = {}
                for k in self.columns:
                    if k not in z.files:
                        raise ValueError(f"column {k!r} missing")
                    arr = z[k]
                    want = (n,) + self._shapes[k]
                    if arr.dtype != self._dtypes[k] or tuple(arr.shape) != want:
                        raise ValueError(f"column {k!r} is {arr.dtype}{arr.shape}, expected {self._dtypes[k]}{want}")
                    out[k] = arr
        except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
            raise ValueError(f"{path}: corrupt replay chunk ({e})") from None
        return out

    def load(self, directory: PathLike, upto: Optional[int] = None) -> None:
        """Replace the content with the rows saved in ``directory`` (keeps the newest ``capacity``).

        Args:
            upto: if given, keep only rows with absolute index < ``upto`` (e.g. the row count
                recorded in a training checkpoint that is older than the replay save).

        Raises ValueError naming the file for a missing/corrupt manifest or chunk or a layout
        (shape/dtype) mismatch; the buffer is left empty in that case. Never unpickles.
        """
        d = Path(directory)
        m = self.read_manifest(d)
        self._validate_layout(m, d / MANIFEST_NAME)
        saved_total, chunks = int(m["total"]), m["chunks"]
        total = saved_total if upto is None else int(upto)
        first = saved_total - int(m["size"])  # oldest row that was held when saved
        if not first <= total <= saved_total:
            raise ValueError(f"{d / MANIFEST_NAME}: upto={upto} outside the saved rows [{first}, {saved_total}]")
        keep_from = max(first, total - self.capacity)
        self._reset_counters()
        try:
            self._total = keep_from
            for c in chunks:
                a, b = max(c["start"], keep_from), min(c["stop"], total)
                if a >= b:
                    continue
                arrays = self._load_chunk(d / c["file"], c["start"], c["stop"])
                self._write_abs(a, {k: v[a - c["start"] : b - c["start"]] for k, v in arrays.items()})
                self._total = b
            self._total, self._size = total, total - keep_from
            if "rng_state" in m:
                self.set_rng_state(m["rng_state"])
        except BaseException:
            self._reset_counters()
            raise
        # Keep the lineage only if our rows are exactly the saved history; after truncating with
        # `upto` new rows would reuse absolute indices, so start a new lineage (next save rewrites).
        # (A different chunk_rows would map the same file names to other row ranges: new lineage too.)
        same = total == saved_total and int(m["chunk_rows"]) == self.chunk_rows
        self._lineage = str(m["lineage"]) if same else secrets.token_hex(4)
        self._invalidate_derived()

    @classmethod
    def from_dir(cls, directory: PathLike, capacity: Optional[int] = None, seed: int = 0, upto: Optional[int] = None) -> "SequenceReplay":
        """Build a buffer with the saved layout (capacity defaults to the saved one) and load it."""
        m = cls.read_manifest(directory)
        cols = m["columns"]
        try:
            image_shape = tuple(cols["image"]["shape"])
            vector_dim = int(cols["vector"]["shape"][0])
            action_dim = int(cols["action"]["shape"][0])
        except (KeyError, IndexError, TypeError, ValueError) as e:
            raise ValueError(f"{Path(directory) / MANIFEST_NAME}: corrupt column layout ({e!r})") from None
        buf = cls(capacity or int(m["capacity"]), image_shape, vector_dim, action_dim, seed=seed,
                  chunk_rows=int(m["chunk_rows"]), reward_parts=reward_parts_of(list(cols)))
        buf.load(directory, upto=upto)
        return buf
