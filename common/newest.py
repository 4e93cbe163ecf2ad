"""A set of the newest items added, at most ``maxlen`` of them: the oldest goes first."""

from __future__ import annotations

import collections
from collections.abc import Hashable, Iterator, Set
from typing import TypeVar

__all__ = ["NewestSet"]

K = TypeVar("K", bound=Hashable)


class NewestSet(Set[K]):
    """The newest ``maxlen`` items added (an item added again keeps its first place); membership
    in O(1), and compared as a set. :meth:`add` returns the item that made room, if one did."""

    def __init__(self, maxlen: int) -> None:
        self.maxlen = maxlen
        self._order: collections.deque[K] = collections.deque()
        self._members: set[K] = set()

    def add(self, item: K) -> K | None:
        if item in self._members:
            return None
        self._order.append(item)
        self._members.add(item)
        if len(self._order) > self.maxlen:
            oldest = self._order.popleft()
            self._members.discard(oldest)
            return oldest
        return None

    def __contains__(self, item: object) -> bool:
        return item in self._members

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[K]:
        return iter(self._order)
