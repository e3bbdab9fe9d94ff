"""Kernels of freezing (host side: `warpgs.mapping.freezing`; paper §3.4): what each surfel has seen, and the
regions whose surfels are observed often enough with a low enough loss to freeze."""

import warp as wp

__all__ = ["observe_surfels", "count_observations", "region_keys", "region_starts", "region_first", "region_histogram",
           "region_ready", "freeze_ready"]


@wp.kernel(enable_backward=False)
def observe_surfels(
    front_id: wp.array(dtype=wp.int32),
    rendered_depth: wp.array(dtype=float),
    rendered_color: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    lambda_color: float,
    lambda_depth: float,
    pixel_hits: wp.array(dtype=wp.int32),
    pixel_loss: wp.array(dtype=float),
):
    """Per surfel: the pixels where it is the front surface in this frame and their summed image loss
    (the paper's colour and depth terms), the raw material of observation counts and convergence."""
    i = wp.tid()
    s = front_id[i]
    if s < 0 or depth[i] <= 0.0:
        return
    r = rgb[i] - rendered_color[i]
    l = lambda_color * (wp.abs(r[0]) + wp.abs(r[1]) + wp.abs(r[2])) / 3.0
    l = l + lambda_depth * wp.abs(rendered_depth[i] - depth[i])
    wp.atomic_add(pixel_hits, s, 1)
    wp.atomic_add(pixel_loss, s, l)


@wp.kernel(enable_backward=False)
def count_observations(pixel_hits: wp.array(dtype=wp.int32), contrib: wp.array(dtype=wp.int32),
                       hidden: wp.array(dtype=wp.int32), observations: wp.array(dtype=wp.int32)):
    """One more observation for every surfel this frame sees: the front surface of at least one pixel, or one
    that contributes to more pixels than it lies hidden behind the measured surface in (seen at a grazing
    angle, a pixel's footprint holds several surfels side by side, and only one of them gives its depth)."""
    i = wp.tid()
    if pixel_hits[i] > 0 or contrib[i] > hidden[i]:
        observations[i] = observations[i] + 1


CELL_OFFSET = wp.constant(wp.int64(1 << 20))  # warpgs.cells' packing: 21 bits per axis, offset by 2^20


@wp.kernel(enable_backward=False)
def region_keys(means: wp.array(dtype=wp.vec3), region_size: float, keys: wp.array(dtype=wp.int64),
                order: wp.array(dtype=wp.int32)):
    """Each surfel's region (cell of region_size metres) packed as warpgs.cells.pack_cells does, and its index
    (the values a sort by region carries along)."""
    i = wp.tid()
    p = means[i]
    x = wp.int64(int(wp.floor(p[0] / region_size))) + CELL_OFFSET
    y = wp.int64(int(wp.floor(p[1] / region_size))) + CELL_OFFSET
    z = wp.int64(int(wp.floor(p[2] / region_size))) + CELL_OFFSET
    keys[i] = (x << wp.int64(42)) | (y << wp.int64(21)) | z
    order[i] = i


@wp.kernel(enable_backward=False)
def region_starts(keys: wp.array(dtype=wp.int64), starts: wp.array(dtype=wp.int32)):
    """1 where a run of equal keys (sorted) begins."""
    j = wp.tid()
    start = 1
    if j > 0:  # (Warp's `or` evaluates both sides: keys[j - 1] only where it exists)
        start = wp.where(keys[j] != keys[j - 1], 1, 0)
    starts[j] = start


@wp.kernel(enable_backward=False)
def region_first(keys: wp.array(dtype=wp.int64), starts: wp.array(dtype=wp.int32), scan: wp.array(dtype=wp.int32),
                 first: wp.array(dtype=wp.int32), region_key: wp.array(dtype=wp.int64)):
    """The sorted position where each region (numbered by the inclusive scan of starts) begins, and its key."""
    j = wp.tid()
    if starts[j] != 0:
        first[scan[j] - 1] = j
        region_key[scan[j] - 1] = keys[j]


@wp.kernel(enable_backward=False)
def region_histogram(scan: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32),
                     observations: wp.array(dtype=wp.int32), transparent_bit: int,
                     histogram: wp.array2d(dtype=wp.int32)):
    """Per region (row scan[j] - 1 of the surfel at sorted position j), how many opaque surfels have each
    observation count, the counts clipped at the last column."""
    j = wp.tid()
    i = order[j]
    if (flags[i] & transparent_bit) == 0:
        wp.atomic_add(histogram, scan[j] - 1, wp.min(observations[i], histogram.shape[1] - 1), 1)


@wp.kernel(enable_backward=False)
def region_ready(first: wp.array(dtype=wp.int32), count: int, order: wp.array(dtype=wp.int32),
                 loss_sum: wp.array(dtype=float), loss_hits: wp.array(dtype=wp.int32),
                 histogram: wp.array2d(dtype=wp.int32), n_obs: int, eps_gs: float, ready: wp.array(dtype=wp.int32)):
    """Per region (its surfels at sorted positions first[g] up to the next region's first, count in all): 1
    where the median observation count of its opaque surfels reaches n_obs (tested on the
    histogram of counts clipped at 2 n_obs, as Mapper._freeze explains) and its mean per-pixel loss is
    below eps_gs (sums in float64, in the order of the sort, as deterministic as the host's)."""
    g = wp.tid()
    end = count
    if g + 1 < first.shape[0]:
        end = first[g + 1]
    hits = wp.float64(0.0)
    loss = wp.float64(0.0)
    for j in range(first[g], end):
        hits += wp.float64(loss_hits[order[j]])
        loss += wp.float64(loss_sum[order[j]])
    size = int(0)
    for v in range(histogram.shape[1]):
        size += histogram[g, v]
    lo = int(-1)
    hi = int(-1)
    below = int(0)
    for v in range(histogram.shape[1]):  # the values of the two middle ranks: the first with more at or below
        below += histogram[g, v]
        if lo < 0 and below > (size - 1) // 2:
            lo = v
        if hi < 0 and below > size // 2:
            hi = v
    r = int(0)
    if size > 0 and lo + hi >= 2 * n_obs and hits > wp.float64(0.0):
        if loss / hits < wp.float64(eps_gs):
            r = 1
    ready[g] = r


@wp.kernel(enable_backward=False)
def freeze_ready(scan: wp.array(dtype=wp.int32), order: wp.array(dtype=wp.int32), ready: wp.array(dtype=wp.int32),
                 observations: wp.array(dtype=wp.int32), n_obs: int, frozen_bit: int, transparent_bit: int,
                 flags: wp.array(dtype=wp.int32), frozen_count: wp.array(dtype=wp.int32),
                 live: wp.array(dtype=wp.int32)):
    """In ready regions, the opaque surfels observed n_obs times themselves freeze (counted); regions keeping an
    opaque surfel that is still optimised are marked live (zeroed beforehand)."""
    j = wp.tid()
    i = order[j]
    f = flags[i]
    if (f & frozen_bit) != 0 or (f & transparent_bit) != 0:
        return
    if ready[scan[j] - 1] != 0 and observations[i] >= n_obs:
        flags[i] = f | frozen_bit
        wp.atomic_add(frozen_count, 0, 1)
    else:
        live[scan[j] - 1] = 1
