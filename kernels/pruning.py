"""Kernels of pruning (host side: `warpgs.mapping.pruning`): the per-surfel counts over a frame's window
iterations, and which surfels the pruning rules drop."""

import warp as wp

__all__ = ["accumulate_counts", "prune_marks", "prune_kept"]


@wp.kernel(enable_backward=False)
def accumulate_counts(
    count: int,
    contrib: wp.array(dtype=wp.int32),
    depth_win: wp.array(dtype=wp.int32),
    hidden: wp.array(dtype=wp.int32),
    total_contrib: wp.array(dtype=wp.int32),
    total_depth_win: wp.array(dtype=wp.int32),
    total_hidden: wp.array(dtype=wp.int32),
):
    i = wp.tid()
    if i < count:
        total_contrib[i] = total_contrib[i] + contrib[i]
        total_depth_win[i] = total_depth_win[i] + depth_win[i]
        total_hidden[i] = total_hidden[i] + hidden[i]


PRUNE_KEEP = wp.constant(0)
PRUNE_OPAQUE = wp.constant(1)  # an opaque surfel that was in view but never gave the depth: pruned unless alone
PRUNE_TRANSPARENT = wp.constant(2)  # a transparent surfel that barely contributed: pruned


@wp.kernel(enable_backward=False)
def prune_marks(contrib: wp.array(dtype=wp.int32), depth_wins: wp.array(dtype=wp.int32),
                hidden: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32),
                opacity_logits: wp.array(dtype=float), window_iterations: int, frozen_bit: int, transparent_bit: int,
                min_opacity: float, mark: wp.array(dtype=wp.int32)):
    """What the pruning rules (Mapper._prune) make of each surfel over the window iterations of a frame; frozen
    surfels are kept."""
    i = wp.tid()
    f = flags[i]
    m = int(PRUNE_KEEP)
    if (f & frozen_bit) == 0:
        if (f & transparent_bit) != 0:
            opacity = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
            if contrib[i] < window_iterations or opacity < min_opacity:
                m = PRUNE_TRANSPARENT
        elif contrib[i] > 0 and depth_wins[i] == 0 and hidden[i] == 0:
            m = PRUNE_OPAQUE
    mark[i] = m


@wp.kernel(enable_backward=False)
def prune_kept(grid: wp.uint64, means: wp.array(dtype=wp.vec3), flags: wp.array(dtype=wp.int32),
               mark: wp.array(dtype=wp.int32), transparent_bit: int, radius: float, keep: wp.array(dtype=wp.int32),
               drop: wp.array(dtype=wp.int32)):
    """keep 1 (drop 0) for the surfels that stay: unmarked ones, and marked opaque ones with no opaque surfel
    that stays (an unmarked one) within `radius` (the hash grid holds every surfel, cells of at least radius)."""
    i = wp.tid()
    k = int(1)
    if mark[i] == PRUNE_TRANSPARENT:
        k = 0
    elif mark[i] == PRUNE_OPAQUE:
        p = means[i]
        query = wp.hash_grid_query(grid, p, radius)
        j = int(0)
        while wp.hash_grid_query_next(query, j):
            if mark[j] != PRUNE_OPAQUE and (flags[j] & transparent_bit) == 0:
                if wp.length(means[j] - p) <= radius:
                    k = 0
    keep[i] = k
    drop[i] = 1 - k
