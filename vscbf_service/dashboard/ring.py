"""Bounded histories: a ring of the newest items and a ring of fixed-period buckets.

Both are bounded by count, so a dashboard left open for hours holds the same memory
as after a minute. Neither is thread-safe: :class:`~vscbf_service.dashboard.fleet.Fleet`
guards them with its lock.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from typing import Generic, TypeVar

T = TypeVar("T")

__all__ = ["BucketRing", "RingBuffer"]


class RingBuffer(Generic[T]):
    """The newest ``capacity`` items, each with an index that counts every item ever added.

    Indices let a reader ask for what is new since its last read (:meth:`since`); a
    reader that fell further behind than ``capacity`` gets what is left and can tell
    from the first index that it missed some.
    """

    def __init__(self, capacity: int):
        if capacity < 1:
            raise ValueError(f"ring capacity must be >= 1, got {capacity}")
        self._items: deque[T] = deque(maxlen=capacity)
        self._next = 0  # index of the next item to be added

    @property
    def capacity(self) -> int:
        """The most items held."""
        assert self._items.maxlen is not None
        return self._items.maxlen

    @property
    def next_index(self) -> int:
        """The index the next item will get (= the number of items ever added)."""
        return self._next

    @property
    def first_index(self) -> int:
        """The index of the oldest item held (= :attr:`next_index` when empty)."""
        return self._next - len(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[T]:
        return iter(self._items)

    def append(self, item: T) -> int:
        """Add ``item`` (dropping the oldest when full); returns its index."""
        self._items.append(item)
        self._next += 1
        return self._next - 1

    def clear(self) -> None:
        """Forget every item; indices go on counting."""
        self._items.clear()

    def since(self, index: int, limit: int | None = None) -> list[tuple[int, T]]:
        """``(index, item)`` of the items after ``index`` (-1: all), at most the newest ``limit``."""
        start = max(index + 1, self.first_index)
        if limit is not None:
            start = max(start, self._next - limit)
        offset = start - self.first_index
        return [(start + k, item) for k, item in enumerate(list(self._items)[offset:])]

    def latest(self) -> T | None:
        """The newest item, or None."""
        return self._items[-1] if self._items else None


class BucketRing(Generic[T]):
    """One aggregate per ``period`` of a time axis, the newest ``capacity`` of them.

    ``merge(items)`` folds items into one (e.g. the worst of a second); it must be
    associative, because the open bucket is folded as items arrive (so a time axis
    that stands still costs no memory either). A bucket is closed when an item of a
    later bucket arrives; :meth:`items` includes the open one.
    """

    def __init__(self, period: float, capacity: int, merge: Callable[[Sequence[T]], T]):
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"bucket period must be finite and > 0, got {period}")
        self.period = period
        self._closed: RingBuffer[T] = RingBuffer(capacity)
        self._merge = merge
        self._open: T | None = None
        self._open_bucket: int | None = None

    def __len__(self) -> int:
        return len(self._closed) + (0 if self._open is None else 1)

    def add(self, t: float, item: T) -> None:
        """Add ``item`` at time ``t`` (same unit as ``period``); times must not go back."""
        bucket = math.floor(t / self.period)
        if self._open is not None and bucket != self._open_bucket:
            self._closed.append(self._open)
            self._open = None
        self._open_bucket = bucket
        self._open = item if self._open is None else self._merge((self._open, item))

    def clear(self) -> None:
        """Forget everything."""
        self._closed.clear()
        self._open = None
        self._open_bucket = None

    def items(self) -> list[T]:
        """The aggregates, oldest first, the open bucket's (merged so far) last."""
        out = list(self._closed)
        if self._open is not None:
            out.append(self._open)
        return out
