"""Targets of the coarse iterations: the frame's images averaged over factor x factor pixel blocks."""

import warp as wp


@wp.kernel
def box_downsample(
    rgb: wp.array(dtype=wp.vec3),
    depth: wp.array(dtype=float),
    width: int,
    factor: int,
    coarse_width: int,
    same_surface: float,
    coarse_rgb: wp.array(dtype=wp.vec3),
    coarse_depth: wp.array(dtype=float),
):
    """One thread per coarse pixel: the mean colour of its block, and its mean depth where every pixel of the
    block has depth on one surface (depths within `same_surface` of the nearest, relative), else 0 (none): a
    block across a depth edge averages to a depth no surface has, which would pull surfels off both."""
    i = wp.tid()
    cy = i / coarse_width
    cx = i - cy * coarse_width
    color = wp.vec3(0.0)
    depth_sum = float(0.0)
    nearest = float(1.0e30)
    farthest = float(0.0)
    for dy in range(factor):
        for dx in range(factor):
            j = (cy * factor + dy) * width + cx * factor + dx
            color += rgb[j]
            d = depth[j]
            depth_sum += d
            nearest = wp.min(nearest, d)  # (0 where a pixel has no depth)
            farthest = wp.max(farthest, d)
    n = float(factor * factor)
    coarse_rgb[i] = color / n
    one_surface = nearest > 0.0 and farthest - nearest <= same_surface * nearest
    coarse_depth[i] = wp.where(one_surface, depth_sum / n, 0.0)
