"""Depth image -> oriented point cloud in the world frame.

One thread per pixel: back-project with the pinhole model, estimate the normal from the neighbouring
pixels, orient it towards the camera and transform both to the world frame. At depth edges and creases the
central difference would mix two surfaces, so each axis uses the one-sided difference (left or right, up or
down) towards the neighbour on the pixel's own plane (see `smoother_neighbour`), and a pixel whose both
one-sided steps exceed the edge threshold gets no normal.
"""

import warp as wp

__all__ = ["oriented_points", "compact_points"]


@wp.func
def backproject(u: int, v: int, z: float, fx: float, fy: float, cx: float, cy: float):
    return wp.vec3((float(u) - cx) * z / fx, (float(v) - cy) * z / fy, z)


@wp.func
def depth_at(depth: wp.array2d(dtype=float), u: int, v: int):
    """Depth at pixel (u, v); 0 (none) outside the image."""
    if u < 0 or v < 0 or u >= depth.shape[1] or v >= depth.shape[0]:
        return 0.0
    return depth[v, u]


@wp.func
def joins(z: float, zn: float, max_rel_step: float):
    """Whether a neighbour's depth zn continues the surface at depth z (no depth edge between them)."""
    return zn > 0.0 and wp.abs(zn - z) <= max_rel_step * z


@wp.func
def smoother_neighbour(
    depth: wp.array2d(dtype=float), u: int, v: int, du: int, dv: int, z: float, max_rel_step: float
):
    """Offset (+1 or -1, along (du, dv)) of the neighbour on the same plane as the pixel; 0 if both are edges or
    missing. Inverse depth is affine in the pixel coordinates on a plane, so where the next pixel on that side
    is there too, the side whose inverse depth bends least (second difference) wins: beside a crease both
    neighbours are near in depth, but the one across it lies on the other plane. Otherwise (image border) the
    neighbour nearer in depth wins."""
    best = int(0)
    best_planar = False
    best_score = float(1.0e30)
    for s in range(2):
        sign = 1 - 2 * s
        zn = depth_at(depth, u + sign * du, v + sign * dv)
        if joins(z, zn, max_rel_step):
            z2 = depth_at(depth, u + 2 * sign * du, v + 2 * sign * dv)
            planar = joins(zn, z2, max_rel_step)
            score = wp.abs(zn - z) / z
            if planar:
                score = wp.abs(1.0 / z2 - 2.0 / zn + 1.0 / z) * z
            if (planar and not best_planar) or (planar == best_planar and score < best_score):
                best = sign
                best_planar = planar
                best_score = score
    return best


@wp.kernel(enable_backward=False)
def oriented_points(
    depth: wp.array2d(dtype=float),
    rgb: wp.array2d(dtype=wp.vec3),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    R_wc: wp.mat33,
    t_wc: wp.vec3,
    min_depth: float,
    max_depth: float,
    max_rel_step: float,
    points: wp.array2d(dtype=wp.vec3),
    normals: wp.array2d(dtype=wp.vec3),
    colors: wp.array2d(dtype=wp.vec3),
    valid: wp.array2d(dtype=wp.int32),
):
    """Per pixel: world point, world normal facing the camera, colour, and 1 where all three are usable.

    max_rel_step: the largest depth step between neighbours, relative to depth, still taken as one surface.
    """
    v, u = wp.tid()
    z = depth[v, u]
    valid[v, u] = 0
    if z < min_depth or z > max_depth:
        return
    ou = smoother_neighbour(depth, u, v, 1, 0, z, max_rel_step)
    ov = smoother_neighbour(depth, u, v, 0, 1, z, max_rel_step)
    if ou == 0 or ov == 0:
        return
    p = backproject(u, v, z, fx, fy, cx, cy)
    pu = backproject(u + ou, v, depth[v, u + ou], fx, fy, cx, cy)
    pv = backproject(u, v + ov, depth[v + ov, u], fx, fy, cx, cy)
    n = wp.cross((pu - p) * float(ou), (pv - p) * float(ov))
    length = wp.length(n)
    if length == 0.0:
        return
    n = n / length
    # Face the camera: the viewing ray is +p in camera coordinates.
    if wp.dot(n, p) > 0.0:
        n = -n
    points[v, u] = R_wc * p + t_wc
    normals[v, u] = R_wc * n
    colors[v, u] = rgb[v, u]
    valid[v, u] = 1


@wp.kernel(enable_backward=False)
def compact_points(
    valid: wp.array(dtype=wp.int32),
    offsets: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    colors: wp.array(dtype=wp.vec3),
    out_points: wp.array(dtype=wp.vec3),
    out_normals: wp.array(dtype=wp.vec3),
    out_colors: wp.array(dtype=wp.vec3),
    out_pixel: wp.array(dtype=wp.int32),
):
    """Gather the valid pixels (offsets: exclusive scan of valid) into dense arrays; out_pixel is v * W + u."""
    i = wp.tid()
    if valid[i] != 0:
        j = offsets[i]
        out_points[j] = points[i]
        out_normals[j] = normals[i]
        out_colors[j] = colors[i]
        out_pixel[j] = i
