"""A live, read-only view of a registry's names (the algorithm registry's ``ALGOS``, the
environment kinds): a registration made after import shows up wherever the view is held, e.g. in
a config field's ``choices``."""

from __future__ import annotations

from typing import Callable, Iterator, Sequence, Tuple


class LiveNames(Sequence):
    """``names()`` read afresh on every use."""

    def __init__(self, names: Callable[[], Tuple[str, ...]]):
        self._names = names

    def __getitem__(self, index):
        return self._names()[index]

    def __len__(self) -> int:
        return len(self._names())

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __contains__(self, name: object) -> bool:
        return name in self._names()

    def __repr__(self) -> str:
        return repr(self._names())
