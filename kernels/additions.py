"""Kernels of adding surfels (host side: `warpgs.mapping.additions`; paper §3.2): where the map misses the
frame, how many surfels each pixel's footprint needs, and their initial positions, normals and colours."""

import warp as wp

__all__ = ["mark_additions", "footprint_subdivisions", "init_surfels", "quat_from_normal", "ADD_NONE", "ADD_OPAQUE",
           "ADD_TRANSPARENT"]

ADD_NONE = wp.constant(0)
ADD_OPAQUE = wp.constant(1)
ADD_TRANSPARENT = wp.constant(2)


@wp.func
def pixel_block(depth: float, focal: float, stride: int, spacing: float):
    """Pixels (along one image axis, of focal length `focal`) that one new surfel stands for at this depth: as
    many as span `spacing` metres on a surface facing the camera, at least `stride` and at least one."""
    return wp.max(float(stride), spacing * focal / depth)


@wp.func
def whole_block(depth: float, fx: float, fy: float, stride: int, spacing: float):
    """`pixel_block` along u and v rounded to whole pixels: the neighbourhood a candidate stands for."""
    return wp.vec2i(int(wp.round(pixel_block(depth, fx, stride, spacing))),
                    int(wp.round(pixel_block(depth, fy, stride, spacing))))


@wp.func
def starts_block(u: int, block: float):
    """Whether pixel u is the first of a run of `block` pixels (block may be fractional: runs of floor or ceil
    pixels, `block` on average; for an integer block, every block-th pixel)."""
    return u == 0 or int(wp.floor(float(u) / block)) != int(wp.floor(float(u - 1) / block))


@wp.func
def starts_pixel_block(u: int, v: int, depth: float, fx: float, fy: float, stride: int, spacing: float):
    """Whether pixel (u, v) is a candidate: the first of its block along both image axes (`starts_block`)."""
    return starts_block(u, pixel_block(depth, fx, stride, spacing)) and starts_block(
        v, pixel_block(depth, fy, stride, spacing))


@wp.kernel(enable_backward=False)
def mark_additions(
    width: int,
    stride: int,
    spacing: float,
    fx: float,
    fy: float,
    color_spacing: float,
    valid: wp.array(dtype=wp.int32),
    depth: wp.array(dtype=float),
    rgb: wp.array(dtype=wp.vec3),
    rendered_depth: wp.array(dtype=float),
    rendered_alpha: wp.array(dtype=float),
    rendered_color: wp.array(dtype=wp.vec3),
    depth_rel_threshold: float,
    color_threshold: float,
    kind: wp.array(dtype=wp.int32),
):
    """Opaque where the map gives no depth, a depth far from the sensor's, or an uncovered pixel;
    transparent where the geometry is right but the colour residual (mean over RGB) is large.
    Opaque candidates lie `spacing` metres apart on a surface facing the camera (see `pixel_block`), transparent
    ones `color_spacing` apart (texture is finer than the geometry the mesh needs), both at least `stride` pixels
    apart, so that the surfel count follows the scene, not the image resolution."""
    i = wp.tid()
    u = i % width
    v = i / width
    k = ADD_NONE
    d = depth[i]
    if valid[i] != 0:
        dr = rendered_depth[i]
        if dr <= 0.0 or wp.abs(dr - d) > depth_rel_threshold * d or rendered_alpha[i] < 0.5:
            if starts_pixel_block(u, v, d, fx, fy, stride, spacing):
                k = ADD_OPAQUE
        elif starts_pixel_block(u, v, d, fx, fy, stride, color_spacing):
            r = rgb[i] - rendered_color[i]
            if (wp.abs(r[0]) + wp.abs(r[1]) + wp.abs(r[2])) / 3.0 > color_threshold:
                k = ADD_TRANSPARENT
    kind[i] = k


@wp.func
def kind_spacing(k: int, spacing: float, color_spacing: float):
    """The candidates' spacing of an addition of kind k (see `mark_additions`)."""
    return wp.where(k == ADD_TRANSPARENT, color_spacing, spacing)


@wp.func
def quat_from_normal(n: wp.vec3):
    """A unit quaternion (x, y, z, w) whose rotation maps local +Z onto n (the shortest arc)."""
    c = n[2]
    if c < -0.999999:
        return wp.quat(1.0, 0.0, 0.0, 0.0)  # half turn about X
    axis = wp.vec3(-n[1], n[0], 0.0)  # cross(z, n)
    q = wp.quat(axis[0], axis[1], axis[2], 1.0 + c)
    return wp.normalize(q)


# A curved surface (a pipe, a lamp stem) seen at a coarse pixel spacing turns between neighbouring pixels by more
# than the mesher's normal consistency allows: up to this turn (cosine) the footprint is still sampled, along
# the arc through both pixels' oriented points, when the chord meets both tangent planes as an arc does (each
# at half the turn, to within ARC_TOLERANCE in sine). Sharper turns are creases, left to each side's plane.
MAX_ARC_TURN_COS = wp.constant(0.5)
ARC_TOLERANCE = wp.constant(0.1)


@wp.func
def along_tangent_plane(n: wp.vec3, step: wp.vec3, min_cos: float):
    """Whether `step` makes at most the angle of min_cos with the plane of normal n."""
    return wp.abs(wp.dot(n, step)) <= wp.sqrt(1.0 - min_cos * min_cos) * wp.length(step)


@wp.func
def arc_sine(n: wp.vec3, n_next: wp.vec3, step: wp.vec3):
    """Sine of the angle between the chord `step` and the tangent planes at its ends (mean of both; positive
    where the surface bends away from its normals, a convex arc)."""
    s = wp.normalize(step)
    return 0.5 * (wp.dot(n_next, s) - wp.dot(n, s))


@wp.func
def continues_surface(depth: wp.array(dtype=float), points: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                      valid: wp.array(dtype=wp.int32), i: int, j: int, rel_depth: float, min_cos: float):
    """How pixel j continues the surface of pixel i: 0 not at all, 1 on its plane, 2 along an arc.
    j must be an oriented point whose depth lies within rel_depth (relative) of i's. On i's plane: its normal
    agrees with i's (dot above min_cos) as the mesher's neighbours must, and the step from i lies along i's
    tangent plane (within the angle of min_cos): two parallel planes a small step apart, a shelf's front and
    the wall behind it, pass the first two tests, and samples between them would hang in the air. Along an arc:
    the normals turn by up to MAX_ARC_TURN_COS, in the direction of the step, with the chord at half the turn
    from both tangent planes."""
    if valid[j] == 0:
        return 0
    if wp.abs(depth[j] - depth[i]) > rel_depth * depth[i]:
        return 0
    step = points[j] - points[i]
    turn_cos = wp.dot(normals[i], normals[j])
    if turn_cos > min_cos:
        return wp.where(along_tangent_plane(normals[i], step, min_cos), 1, 0)
    if turn_cos <= MAX_ARC_TURN_COS:
        return 0
    half_turn_sine = wp.sqrt(0.5 * (1.0 - turn_cos))
    s = wp.normalize(step)
    from_i = -wp.dot(normals[i], s)
    from_j = wp.dot(normals[j], s)
    if wp.abs(from_i - from_j) > ARC_TOLERANCE or wp.abs(wp.abs(0.5 * (from_i + from_j))
                                                           - half_turn_sine) > ARC_TOLERANCE:
        return 0
    return 2


@wp.func
def footprint_step(depth: wp.array(dtype=float), points: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                   valid: wp.array(dtype=wp.int32), i: int, j: int, rel_depth: float, min_cos: float):
    """The surface step from pixel i to pixel j and the normal at its end: the vector to j's point and, along
    an arc, j's normal (on i's plane, i's own: the samples keep i's normal); zero and i's normal where j does
    not continue the surface."""
    kind = continues_surface(depth, points, normals, valid, i, j, rel_depth, min_cos)
    if kind == 0:
        return wp.vec3(0.0), normals[i]
    return points[j] - points[i], wp.where(kind == 2, normals[j], normals[i])


@wp.func
def footprint_steps(depth: wp.array(dtype=float), points: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                    valid: wp.array(dtype=wp.int32), width: int, height: int, u: int, v: int, du: int, dv: int,
                    rel_depth: float, min_cos: float, steps: wp.array2d(dtype=wp.vec3),
                    step_normals: wp.array2d(dtype=wp.vec3), slot: int):
    """The surface steps from pixel (u, v) to its neighbours at +(du, dv) and -(du, dv) into steps[i, slot] and
    steps[i, slot + 1] (see `footprint_step`; beyond a depth edge or the image border nothing says where the
    surface goes: samples stay on this pixel's side of its point there)."""
    i = v * width + u
    plus = wp.vec3(0.0)
    minus = wp.vec3(0.0)
    n_plus = normals[i]
    n_minus = normals[i]
    if u + du < width and v + dv < height:
        plus, n_plus = footprint_step(depth, points, normals, valid, i, (v + dv) * width + u + du, rel_depth, min_cos)
    if u - du >= 0 and v - dv >= 0:
        minus, n_minus = footprint_step(depth, points, normals, valid, i, (v - dv) * width + u - du, rel_depth,
                                        min_cos)
    steps[i, slot] = plus
    steps[i, slot + 1] = minus
    step_normals[i, slot] = n_plus
    step_normals[i, slot + 1] = n_minus


@wp.func
def subdivisions(n: wp.vec3, plus: wp.vec3, n_plus: wp.vec3, minus: wp.vec3, n_minus: wp.vec3, spacing: float,
                 max_turn: float, max_subdivisions: int):
    """Samples along one image axis of a pixel's footprint (half the step to either neighbour on each side) so
    that consecutive samples, this pixel's and its neighbours', lie at most `spacing` apart on the surface and
    their normals turn by at most `max_turn` radians."""
    reach = wp.max(wp.length(plus), wp.length(minus))
    turn = wp.acos(wp.clamp(wp.min(wp.dot(n, n_plus), wp.dot(n, n_minus)), -1.0, 1.0))
    by_turn = int(wp.ceil(turn / max_turn))
    return wp.clamp(wp.max(int(wp.ceil(reach / spacing)), by_turn), 1, max_subdivisions)


# Neighbouring centres along one image axis at most this many times as far apart as along the other. The mesher
# joins each surfel to its nearest neighbours: on a surface seen at a grazing angle, rows of centres 1.5 cm apart
# along the rows and 4 cm across them (every candidate row of pixels, laid on the surface) give each centre its
# nearest neighbours within its own row, and the mesh leaves the strips between rows open. At 1.5 times, a
# centre's two nearest across-row neighbours come before its second neighbours along the row.
ANISOTROPY = wp.constant(1.5)


@wp.func
def row_subdivisions(reach: float, other_reach: float, block: int):
    """Samples along one image axis that bring its step (`reach`) within ANISOTROPY times the other axis's,
    at most one per pixel of the candidate's block: finer than the pixels, the rows would be sampled more
    finely than the sensor saw them (sub-pixel surfels, fitted to no pixel of their own)."""
    if reach <= 0.0 or other_reach <= 0.0:
        return 1
    return wp.clamp(int(wp.ceil(reach / (ANISOTROPY * other_reach))), 1, wp.max(block, 1))


@wp.kernel(enable_backward=False)
def footprint_subdivisions(
    width: int,
    height: int,
    stride: int,
    add_spacing: float,
    fx: float,
    fy: float,
    kind: wp.array(dtype=wp.int32),
    depth: wp.array(dtype=float),
    pixel_points: wp.array(dtype=wp.vec3),
    pixel_normals: wp.array(dtype=wp.vec3),
    pixel_valid: wp.array(dtype=wp.int32),
    rel_depth: float,
    min_cos: float,
    spacing: float,
    max_subdivisions: int,
    steps: wp.array2d(dtype=wp.vec3),
    step_normals: wp.array2d(dtype=wp.vec3),
    grid: wp.array(dtype=wp.vec2i),
    additions: wp.array(dtype=wp.int32),
):
    """How many surfels each marked pixel adds. A pixel's footprint on the surface (its block of candidates,
    `pixel_block` with stride and add_spacing as `mark_additions` took them, stretched
    by 1 / |cos| of the view angle) can be wider than the spacing the mesher joins, and on a tightly curved
    surface its normal can turn across it by more than the mesher's normal consistency: an opaque addition then
    samples its footprint on a grid of sub-pixel positions between its point and its neighbours' on the same
    surface (`grid`: samples along u and v; `steps`: +u, -u, +v, -v surface steps, `step_normals` the normals at
    their ends), spaced within `spacing`, within ANISOTROPY times the other axis's step down to a sample per pixel
    of the block (`row_subdivisions`), and turning by at most half the angle of min_cos per sample. Transparent
    additions fix colour, not geometry, and stay one surfel."""
    i = wp.tid()
    k = kind[i]
    n = pixel_normals[i]
    for slot in range(4):
        steps[i, slot] = wp.vec3(0.0)
        step_normals[i, slot] = n
    m = wp.vec2i(wp.where(k != ADD_NONE, 1, 0), 1)
    if k == ADD_OPAQUE:
        u = i % width
        v = i / width
        block = whole_block(depth[i], fx, fy, stride, add_spacing)
        footprint_steps(depth, pixel_points, pixel_normals, pixel_valid, width, height, u, v, block[0], 0,
                        rel_depth, min_cos, steps, step_normals, 0)
        footprint_steps(depth, pixel_points, pixel_normals, pixel_valid, width, height, u, v, 0, block[1],
                        rel_depth, min_cos, steps, step_normals, 2)
        sample_turn = 0.5 * wp.acos(min_cos)
        reach_u = wp.max(wp.length(steps[i, 0]), wp.length(steps[i, 1]))
        reach_v = wp.max(wp.length(steps[i, 2]), wp.length(steps[i, 3]))
        along_u = subdivisions(n, steps[i, 0], step_normals[i, 0], steps[i, 1], step_normals[i, 1], spacing,
                               sample_turn, max_subdivisions)
        along_v = subdivisions(n, steps[i, 2], step_normals[i, 2], steps[i, 3], step_normals[i, 3], spacing,
                               sample_turn, max_subdivisions)
        m = wp.vec2i(wp.min(wp.max(along_u, row_subdivisions(reach_u, reach_v, block[0])), max_subdivisions),
                     wp.min(wp.max(along_v, row_subdivisions(reach_v, reach_u, block[1])), max_subdivisions))
    grid[i] = m
    additions[i] = m[0] * m[1]


@wp.func
def along_step(n: wp.vec3, step: wp.vec3, n_end: wp.vec3, f: float):
    """Offset and normal at fraction f of a footprint step: on the chord where the normal does not turn (n_end
    equal to n), else on the arc (a parabola through both ends, bulging by the sagitta the turn gives) with the
    normal turned by the same fraction."""
    if f == 0.0 or wp.length(step) == 0.0:
        return wp.vec3(0.0), n
    a = arc_sine(n, n_end, step)
    sagitta = 0.5 * wp.length(step) * a / (1.0 + wp.sqrt(wp.max(1.0 - a * a, 0.0)))
    bulge = wp.normalize(n + n_end) * (4.0 * sagitta * f * (1.0 - f))
    return f * step + bulge, wp.normalize((1.0 - f) * n + f * n_end)


@wp.func
def footprint_offset(sample: int, count: int, n: wp.vec3, plus: wp.vec3, n_plus: wp.vec3, minus: wp.vec3,
                     n_minus: wp.vec3):
    """Offset from the pixel's point and normal of sample `sample` of `count` evenly spaced across the footprint
    (-1/2 to +1/2 of the steps); where one side has no step, across the other half only, from the pixel's
    point on."""
    t = (float(sample) + 0.5) / float(count) - 0.5
    if wp.length(minus) == 0.0:
        t = 0.5 * float(sample) / float(count)
    elif wp.length(plus) == 0.0:
        t = -0.5 * float(sample) / float(count)
    if t >= 0.0:
        return along_step(n, plus, n_plus, t)
    return along_step(n, minus, n_minus, -t)


@wp.func
def block_color(rgb: wp.array(dtype=wp.vec3), depth: wp.array(dtype=float), valid: wp.array(dtype=wp.int32),
                width: int, height: int, i: int, du: int, dv: int, rel_depth: float):
    """The mean colour over the du x dv pixels centred on pixel i that show the same surface (valid, depth
    within rel_depth of i's): what the sensor saw over the surface a new surfel stands for, not one pixel's
    sample of it (which aliases the texture once a surfel spans several pixels)."""
    u = i % width
    v = i / width
    d = depth[i]
    total = wp.vec3(0.0)
    count = float(0.0)
    for y in range(wp.max(v - (dv - 1) / 2, 0), wp.min(v + dv / 2, height - 1) + 1):
        for x in range(wp.max(u - (du - 1) / 2, 0), wp.min(u + du / 2, width - 1) + 1):
            j = y * width + x
            if valid[j] != 0 and wp.abs(depth[j] - d) <= rel_depth * d:
                total += rgb[j]
                count += 1.0
    if count == 0.0:
        return rgb[i]
    return total / count


@wp.kernel(enable_backward=False)
def init_surfels(
    width: int,
    height: int,
    stride: int,
    add_spacing: float,
    fx: float,
    fy: float,
    color_spacing: float,
    depth: wp.array(dtype=float),
    pixel_valid: wp.array(dtype=wp.int32),
    rel_depth: float,
    offsets: wp.array(dtype=wp.int32),
    additions: wp.array(dtype=wp.int32),
    grid: wp.array(dtype=wp.vec2i),
    steps: wp.array2d(dtype=wp.vec3),
    step_normals: wp.array2d(dtype=wp.vec3),
    kind: wp.array(dtype=wp.int32),
    pixel_points: wp.array(dtype=wp.vec3),
    pixel_normals: wp.array(dtype=wp.vec3),
    rgb: wp.array(dtype=wp.vec3),
    point_index: wp.array(dtype=wp.int32),
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    colors: wp.array(dtype=wp.vec3),
    transparent: wp.array(dtype=wp.int32),
):
    """Gather the marked pixels into the new surfels' point, normal, colour and kind (dense, by offsets): one per
    sample of the pixel's footprint grid, at its offsets along u and v (their normals' turns combined), each with
    the colour the sensor measured over that footprint (the mean over the candidate's block of pixels where it
    stands for several, see `pixel_block`)."""
    i = wp.tid()
    m = grid[i]
    n = pixel_normals[i]
    color = rgb[i]
    if additions[i] > 0:
        block = whole_block(depth[i], fx, fy, stride, kind_spacing(kind[i], add_spacing, color_spacing))
        if block[0] > 1 or block[1] > 1:
            color = block_color(rgb, depth, pixel_valid, width, height, i, block[0], block[1], rel_depth)
    for s in range(additions[i]):
        j = offsets[i] + s
        du, nu = footprint_offset(s % m[0], m[0], n, steps[i, 0], step_normals[i, 0], steps[i, 1],
                                  step_normals[i, 1])
        dv, nv = footprint_offset(s / m[0], m[1], n, steps[i, 2], step_normals[i, 2], steps[i, 3],
                                  step_normals[i, 3])
        point_index[j] = i
        points[j] = pixel_points[i] + du + dv
        normals[j] = wp.normalize(nu + nv - n)
        colors[j] = color
        transparent[j] = wp.where(kind[i] == ADD_TRANSPARENT, 1, 0)
