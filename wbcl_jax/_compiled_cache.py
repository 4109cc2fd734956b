"""A small least-recently-used store for compiled programs shared within a process.

Why bounded: XLA's CPU runtime keeps every live executable in memory mappings of its own (about
three per kernel, ~1000 for one env-step program), and Linux caps a process at
``vm.max_map_count`` (65530 by default). An unbounded per-config cache in a long-lived process (a
notebook sweeping configs, an eval over many checkpoints) would reach that cap and crash in the
next compile; evicting the oldest entry drops its executables once nothing else holds them.
"""
from __future__ import annotations

import collections
from typing import Any, Callable, Hashable


class CompiledCache:
    """``get(key, make)``: the value stored for ``key``, built by ``make()`` on a miss; at most
    ``maxsize`` entries, the least recently used evicted first."""

    def __init__(self, maxsize: int):
        if maxsize < 1:
            raise ValueError(f"maxsize must be at least 1, got {maxsize}")
        self.maxsize = maxsize
        self._data: collections.OrderedDict[Hashable, Any] = collections.OrderedDict()

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        if key in self._data:
            self._data.move_to_end(key)
            return self._data[key]
        value = make()
        self._data[key] = value
        while len(self._data) > self.maxsize:
            self._data.popitem(last=False)
        return value

    def __contains__(self, key: Hashable) -> bool:
        return key in self._data

    def __len__(self) -> int:
        return len(self._data)
