"""Kernels of stream compaction (host side: `warpgs.scratch`): the indices of the nonzero entries of a flag
array, from its inclusive scan."""

import warp as wp

__all__ = ["flagged_indices", "scan_total"]


@wp.kernel
def flagged_indices(flags: wp.array(dtype=wp.int32), inclusive_scan: wp.array(dtype=wp.int32),
                    out: wp.array(dtype=wp.int32)):
    i = wp.tid()
    if flags[i] != 0:
        out[inclusive_scan[i] - 1] = i


@wp.kernel
def scan_total(inclusive_scan: wp.array(dtype=wp.int32), n: int, out: wp.array(dtype=wp.int32), i: int):
    """out[i] = the count of flags an inclusive scan of n entries summed (one thread)."""
    out[i] = wp.where(n > 0, inclusive_scan[n - 1], 0)
