"""Depth image -> oriented point cloud in the world frame.

One thread per pixel: back-project with the pinhole model, estimate the normal from the neighbouring
pixels, orient it towards the camera and transform both to the world frame. At depth edges the central
difference would mix two surfaces, so each axis uses the one-sided difference (left or right, up or down)
whose depth step is smaller, and a pixel whose both one-sided steps exceed the edge threshold gets no normal.
"""

import warp as wp

__all__ = ["oriented_points", "compact_points"]


@wp.func
def backproject(u: int, v: int, z: float, fx: float, fy: float, cx: float, cy: float):
    return wp.vec3((float(u) - cx) * z / fx, (float(v) - cy) * z / fy, z)


@wp.func
def smoother_neighbour(
    depth: wp.array2d(dtype=float), u: int, v: int, du: int, dv: int, z: float, max_rel_step: float
):
    """Offset (+1 or -1, along (du, dv)) of the neighbour whose depth is closest to z; 0 if both are edges or missing."""
    h = depth.shape[0]
    w = depth.shape[1]
    best = int(0)
    best_step = max_rel_step * z
    for s in range(2):
        sign = 1 - 2 * s
        uu = u + sign * du
        vv = v + sign * dv
        if uu >= 0 and uu < w and vv >= 0 and vv < h:
            zn = depth[vv, uu]
            if zn > 0.0:
                step = wp.abs(zn - z)
                if step <= best_step:
                    best_step = step
                    best = sign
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
