"""A small bounded cache: the most recently used entries, by key."""

from __future__ import annotations

from collections import OrderedDict


class BoundedCache:
    """Keeps the ``size`` most recently used values; ``get(key, make)`` builds a missing one."""

    def __init__(self, size: int):
        self.size = int(size)
        self._items: OrderedDict = OrderedDict()

    def get(self, key, make):
        if key in self._items:
            self._items.move_to_end(key)
            return self._items[key]
        value = make()
        self._items[key] = value
        while len(self._items) > self.size:
            self._items.popitem(last=False)
        return value

    def clear(self) -> None:
        self._items.clear()
