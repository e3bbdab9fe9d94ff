"""Depth image -> oriented point cloud in the world frame.

One thread per pixel: back-project with the pinhole model, estimate the normal from the neighbouring
pixels, orient it towards the camera and transform both to the world frame. At depth edges and creases the
central difference would mix two surfaces, so each axis uses the one-sided difference (left or right, up or
down) towards the neighbour on the pixel's own plane, the central one where the surface bends there (see
`tangent_span`), and a pixel whose both one-sided steps exceed the edge threshold gets no normal.
"""

import warp as wp

__all__ = ["oriented_points", "compact_points"]

# Bend (relative second difference of inverse depth) below which a side counts as flat: float32 round-off on a
# plane stays under 1e-6, a 5 cm-radius pipe 2.5 m away seen at 2 cm pixel spacing bends by about 3e-3.
MIN_BEND = wp.constant(1.0e-5)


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
def tangent_span(
    depth: wp.array2d(dtype=float), u: int, v: int, du: int, dv: int, z: float, max_rel_step: float
):
    """Pixel offsets (lo, hi) along (du, dv) whose points span the surface tangent at the pixel.

    Inverse depth is affine in the pixel coordinates on a plane, so where the next pixel on a side is there too,
    that side's bend is the second difference of inverse depth. Beside a crease both neighbours are near in
    depth, but the one across it lies on the other plane: one side bends and the other does not, and the
    one-sided difference, (0, +1) or (-1, 0), goes to the side that bends least. Where both sides bend alike
    (within a factor 4) the surface is curved or the depth noisy: a curved surface bends the same way on both
    sides and takes the central difference (-1, +1) (each one-sided chord tilts by half the turn between
    neighbouring pixels; a longer one, or a one-sided one over two pixels, tilts more: on clean depth that
    cost completion on the studio's cylinders); noise bends the two sides as often opposite ways, and takes
    (-2, +2), whose longer chord divides the noise by four. Where both neighbours continue the surface but the
    bend of one side at most is known (an object a few pixels wide) and that side bends, or no side's is
    known, the central difference (-1, +1) is taken; where one neighbour is missing the other side is all
    there is. (0, 0): both neighbours are edges or missing."""
    best = int(0)
    best_planar = False
    best_score = float(1.0e30)
    joined = int(0)
    known = int(0)
    bends = wp.vec2(0.0)
    for s in range(2):
        sign = 1 - 2 * s
        zn = depth_at(depth, u + sign * du, v + sign * dv)
        if joins(z, zn, max_rel_step):
            joined += 1
            z2 = depth_at(depth, u + 2 * sign * du, v + 2 * sign * dv)
            planar = joins(zn, z2, max_rel_step)
            score = wp.abs(zn - z) / z
            if planar:
                bends[s] = (1.0 / z2 - 2.0 / zn + 1.0 / z) * z
                score = wp.abs(bends[s])
                known += 1
            if (planar and not best_planar) or (planar == best_planar and score < best_score):
                best = sign
                best_planar = planar
                best_score = score
    if joined == 2 and (known == 0 or (known == 1 and wp.abs(bends[0] + bends[1]) > MIN_BEND)):
        return wp.vec2i(-1, 1)
    if known == 2:
        small = wp.min(wp.abs(bends[0]), wp.abs(bends[1]))
        if small > MIN_BEND and small >= 0.25 * wp.max(wp.abs(bends[0]), wp.abs(bends[1])):
            reach = wp.where(bends[0] * bends[1] > 0.0, 1, 2)
            return wp.vec2i(-reach, reach)
    return wp.vec2i(wp.min(best, 0), wp.max(best, 0))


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
    su = tangent_span(depth, u, v, 1, 0, z, max_rel_step)
    sv = tangent_span(depth, u, v, 0, 1, z, max_rel_step)
    if su[0] == su[1] or sv[0] == sv[1]:
        return
    p = backproject(u, v, z, fx, fy, cx, cy)
    tu = (backproject(u + su[1], v, depth[v, u + su[1]], fx, fy, cx, cy)
          - backproject(u + su[0], v, depth[v, u + su[0]], fx, fy, cx, cy))
    tv = (backproject(u, v + sv[1], depth[v + sv[1], u], fx, fy, cx, cy)
          - backproject(u, v + sv[0], depth[v + sv[0], u], fx, fy, cx, cy))
    n = wp.cross(tu, tv)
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
