"""Targets of the coarse iterations: the frame's pixels on a grid of every factor-th pixel, at an offset."""

import warp as wp


@wp.kernel
def grid_sample(
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    width: int,
    factor: int,
    coarse_width: int,
    offset: wp.array(dtype=wp.vec2i),
    coarse_rgb: wp.array(dtype=wp.vec3),
    coarse_depth: wp.array(dtype=float),
):
    """One thread per coarse pixel (cx, cy): colour and depth of full-resolution pixel (factor cx + offset.x,
    factor cy + offset.y). `offset` (a one-element device array, so a captured graph reads each iteration's)
    lies in [0, factor) along both axes."""
    i = wp.tid()
    cy = i / coarse_width
    cx = i - cy * coarse_width
    o = offset[0]
    j = (cy * factor + o[1]) * width + cx * factor + o[0]
    coarse_rgb[i] = rgb[j]
    coarse_depth[i] = depth[j]
