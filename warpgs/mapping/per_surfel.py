"""Per-surfel arrays that live beside `Surfels` and must follow its capacity growth and pruning."""

from __future__ import annotations

import warp as wp

from ..kernels import splat as splat_kernels

__all__ = ["PerSurfelArrays"]


class PerSurfelArrays:
    """Named device arrays of one entry per surfel slot (e.g. optimizer moments, observation counts).

    `match(capacity, count)` grows them with the surfels (keeping the first `count` entries, zeroing the
    rest); `compact(index, count)` keeps the entries at `index` (a device int32 array of old slots, as
    returned by pruning) in order. New slots start at zero; `fill` sets a value for a range.
    """

    def __init__(self, device, specs: dict[str, type]):
        self.device = wp.get_device(device)
        self.specs = dict(specs)
        self.capacity = 0

    def match(self, capacity: int, count: int):
        if capacity == self.capacity:
            return
        for name, dtype in self.specs.items():
            new = wp.zeros(capacity, dtype=dtype, device=self.device)
            if self.capacity and count:
                wp.copy(new, getattr(self, name), count=min(count, capacity, self.capacity))
            setattr(self, name, new)
        self.capacity = capacity

    def compact(self, index: wp.array, count: int):
        if count == 0:
            for name in self.specs:
                getattr(self, name).zero_()
            return
        for name, dtype in self.specs.items():
            arr = getattr(self, name)
            kept = wp.empty(count, dtype=dtype, device=self.device)
            wp.launch(splat_kernels.gather, dim=count, inputs=[arr, index, kept], device=self.device)
            arr.zero_()
            wp.copy(arr, kept, count=count)
