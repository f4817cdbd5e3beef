"""The planner's one cache policy: least recently used first, bounded by bytes.

Three caches use it, each sized in bytes where it is made:

* a planner's QP structures by durations (:class:`~wosplan.planning.Planner`, ``cache_bytes``;
  a structure's bytes include its fast maps, sample rows and OSQP set-up, re-measured after use);
* the equality/cost cores by duration ratios, shared by every planner of the process
  (:data:`wosplan.planning.qp.CORES`);
* the set-up OSQP problems of the screened solver, one pool per planning thread
  (:func:`wosplan.planning.screened.thread_pool`).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Hashable, Iterator
from typing import Generic, TypeVar

__all__ = ["ByteLRU"]

V = TypeVar("V")


class ByteLRU(Generic[V]):
    """A mapping that evicts its least recently used entries while they hold more than ``budget``
    bytes (the newest entry always stays, whatever its size).

    Entries are sized by the caller (:meth:`put`, :meth:`resize`: values grow as they are used).
    ``hits`` and ``misses`` count :meth:`get`. ``locked``: guard every operation with a lock (a
    cache shared between threads).
    """

    def __init__(self, budget: int, *, locked: bool = False) -> None:
        self.budget = int(budget)
        self.hits = 0
        self.misses = 0
        self._items: OrderedDict[Hashable, V] = OrderedDict()
        self._sizes: dict[Hashable, int] = {}
        self._total = 0
        self._lock = threading.Lock() if locked else None

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        """Bytes held by the entries, as last sized."""
        return self._total

    def values(self) -> Iterator[V]:
        return iter(list(self._items.values()))

    def sizes(self) -> Iterator[int]:
        return iter(list(self._sizes.values()))

    def peek(self, key: Hashable) -> V | None:
        """The entry, or None, leaving the order and the counts as they are."""
        return self._items.get(key)

    def get(self, key: Hashable) -> V | None:
        """The entry (now the most recently used), or None."""
        if self._lock is None:
            return self._get(key)
        with self._lock:
            return self._get(key)

    def put(self, key: Hashable, value: V, nbytes: int) -> V:
        """Keep ``value`` under ``key`` (an entry already there stays and is returned), then evict."""
        if self._lock is None:
            return self._put(key, value, nbytes)
        with self._lock:
            return self._put(key, value, nbytes)

    def resize(self, key: Hashable, value: V, nbytes: int) -> None:
        """Record that ``value`` under ``key`` now holds ``nbytes``, then evict (nothing if it was
        evicted already)."""
        if self._lock is None:
            self._resize(key, value, nbytes)
            return
        with self._lock:
            self._resize(key, value, nbytes)

    def _get(self, key: Hashable) -> V | None:
        value = self._items.get(key)
        if value is None:
            self.misses += 1
            return None
        self._items.move_to_end(key)
        self.hits += 1
        return value

    def _put(self, key: Hashable, value: V, nbytes: int) -> V:
        old = self._items.get(key)
        if old is not None:
            return old
        self._items[key] = value
        self._sizes[key] = 0
        self._resize(key, value, nbytes)
        return value

    def _resize(self, key: Hashable, value: V, nbytes: int) -> None:
        if self._items.get(key) is not value:
            return
        self._total += int(nbytes) - self._sizes[key]
        self._sizes[key] = int(nbytes)
        while len(self._items) > 1 and self._total > self.budget:
            gone, _ = self._items.popitem(last=False)
            self._total -= self._sizes.pop(gone)
