"""Scratch device arrays reused between calls."""

from __future__ import annotations

import warp as wp

__all__ = ["ScratchBuffers"]


class ScratchBuffers:
    """Arrays that grow by doubling and are otherwise reused between calls."""

    def __init__(self, device):
        self.device = device
        self._arrays: dict[str, wp.array] = {}

    def get(self, name: str, shape, dtype) -> wp.array:
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        a = self._arrays.get(name)
        if a is None or a.shape[0] < shape[0] or a.shape[1:] != shape[1:]:
            cap = max(shape[0], 2 * a.shape[0] if a is not None and a.shape[1:] == shape[1:] else 0, 1)
            a = wp.empty((cap, *shape[1:]), dtype=dtype, device=self.device)
            self._arrays[name] = a
        return a[: shape[0]]
