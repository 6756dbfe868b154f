"""One rule for the per-process caches of built CasADi structures.

Building a symbolic problem (and loading its compiled library) costs 0.1-20 s, so each kind of
structure (a fit's chunk function, a tuning NLP, a linearisation) is built once per process and
key. Every such cache is a :class:`StructureCache`: thread-safe, bounded, least recently used
evicted first.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Generic, TypeVar

__all__ = ["StructureCache", "DEFAULT_CAPACITY"]

# A process holds a handful of structures at once (one per model option set and problem shape);
# 16 covers a batch worker's groups while bounding the memory of long-lived lab sessions.
DEFAULT_CAPACITY = 16

T = TypeVar("T")


class StructureCache(Generic[T]):
    """Bounded least-recently-used cache of built structures, safe to share between threads.

    Parameters
    ----------
    name : str
        What the cache holds (for messages and :meth:`__repr__`).
    capacity : int
        Most entries kept; the least recently used one is dropped beyond it.
    """

    def __init__(self, name: str, capacity: int = DEFAULT_CAPACITY):
        if capacity < 1:
            raise ValueError(f"StructureCache {name!r}: capacity must be >= 1, got {capacity}")
        self.name = name
        self.capacity = int(capacity)
        self._items: OrderedDict[Hashable, T] = OrderedDict()
        self._lock = threading.RLock()

    def get(self, key: Hashable, build: Callable[[], T]) -> T:
        """The entry for ``key``, built with ``build()`` on first use.

        Two threads asking for the same new key build it once: the build runs under the lock.
        """
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            value = build()
            self._items[key] = value
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)
            return value

    def clear(self) -> None:
        """Drop every entry."""
        with self._lock:
            self._items.clear()

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._items

    def __repr__(self) -> str:
        return f"StructureCache({self.name!r}, {len(self)}/{self.capacity})"
