"""Per-pixel and per-surfel bookkeeping of online mapping (paper §3.2-3.4): where to add surfels, how to
initialise them, what each surfel has seen, and which surfels are geometrically reliable (eq. 8)."""

import warp as wp

__all__ = ["mark_additions", "footprint_subdivisions", "init_surfels", "quat_from_normal", "observe_surfels",
           "count_observations", "accumulate_counts", "geometric_residual", "ADD_NONE", "ADD_OPAQUE",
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


@wp.kernel(enable_backward=False)
def mark_additions(
    width: int,
    stride: int,
    spacing: float,
    fx: float,
    fy: float,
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
    Candidates lie `spacing` metres apart on a surface facing the camera (see `pixel_block`), and at least
    `stride` pixels apart, so that the surfel count follows the scene, not the image resolution."""
    i = wp.tid()
    u = i % width
    v = i / width
    k = ADD_NONE
    d = depth[i]
    if valid[i] != 0 and starts_block(u, pixel_block(d, fx, stride, spacing)) and starts_block(
            v, pixel_block(d, fy, stride, spacing)):
        dr = rendered_depth[i]
        if dr <= 0.0 or wp.abs(dr - d) > depth_rel_threshold * d or rendered_alpha[i] < 0.5:
            k = ADD_OPAQUE
        else:
            r = rgb[i] - rendered_color[i]
            if (wp.abs(r[0]) + wp.abs(r[1]) + wp.abs(r[2])) / 3.0 > color_threshold:
                k = ADD_TRANSPARENT
    kind[i] = k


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
    their ends), spaced within `spacing` and turning by at most half the angle of min_cos per sample. Transparent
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
        m = wp.vec2i(
            subdivisions(n, steps[i, 0], step_normals[i, 0], steps[i, 1], step_normals[i, 1], spacing,
                         sample_turn, max_subdivisions),
            subdivisions(n, steps[i, 2], step_normals[i, 2], steps[i, 3], step_normals[i, 3], spacing,
                         sample_turn, max_subdivisions))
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
        block = whole_block(depth[i], fx, fy, stride, add_spacing)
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


@wp.func
def offset_to_pixel_plane(mu: wp.vec3, n_mu: wp.vec3, points: wp.array2d(dtype=wp.vec3),
                          normals: wp.array2d(dtype=wp.vec3), valid: wp.array2d(dtype=wp.int32), u: int, v: int,
                          min_cos: float) -> wp.vec2:
    """(signed distance of mu behind the plane of pixel (u, v) along that pixel's normal, |n . n_mu|) when the
    pixel has a normal that agrees with n_mu (|dot| above min_cos), else (0, 0)."""
    if u < 0 or v < 0 or u >= valid.shape[1] or v >= valid.shape[0]:
        return wp.vec2(0.0, 0.0)
    if valid[v, u] == 0:
        return wp.vec2(0.0, 0.0)
    n = normals[v, u]
    agreement = wp.abs(wp.dot(n, n_mu))
    if agreement <= min_cos:
        return wp.vec2(0.0, 0.0)
    return wp.vec2(-wp.dot(mu - points[v, u], n), agreement)


@wp.kernel(enable_backward=False)
def geometric_residual(
    count: int,
    means: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.quat),
    depth: wp.array2d(dtype=float),
    pixel_points: wp.array2d(dtype=wp.vec3),
    pixel_normals: wp.array2d(dtype=wp.vec3),
    pixel_valid: wp.array2d(dtype=wp.int32),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    R_cw: wp.mat33,
    t_cw: wp.vec3,
    window: int,
    occluded: float,
    min_cos: float,
    min_facing: float,
    clamp: float,
    depth_exponent: float,
    residual: wp.array(dtype=float),
    residual_count: wp.array(dtype=wp.int32),
):
    """eq. 8's depth fidelity: how far the surfel centre lies behind the surface this frame measured, for
    surfels this frame sees. `residual` is its running mean over the last `window` such views (signed):
    sensor noise averages out there, a surfel off the surface does not.

    The surface is the plane of one of the frame's oriented points (pixel point and normal) among the 3x3
    pixels around the surfel's projection: the one whose normal agrees best with the surfel's (|dot| above
    min_cos; of equals, the nearest). That is exact on planes, and at a crease (two planes meeting) it is the
    plane the surfel lies on, where interpolating the depth mixes both. Where no such pixel exists: the
    surfel's depth minus the depth interpolated at its projection (inverse depth, bilinearly: exact on planes).
    A surfel more than `occluded` x D behind the measured depth is hidden by a nearer surface in this view (the
    view says nothing about it) and keeps its residual, as do surfels out of view and surfels whose 2x2 pixels
    straddle a depth edge (their depths more than `occluded` apart, relatively); one in front of the measured
    surface is a floater and counts. So do views that see the surfel's front (its normal faces the camera at
    least at cosine `min_facing`): a view of its back, or along its plane, measures another surface. Each view's
    offset enters the mean in units of the depth noise, divided by (D / 1 m)^depth_exponent (0: metres, the
    paper), and clamped to +-`clamp`."""
    i = wp.tid()
    if i >= count:
        return
    pc = R_cw * means[i] + t_cw
    if pc[2] <= 0.0:
        return
    n_mu = wp.quat_rotate(wp.normalize(rotations[i]), wp.vec3(0.0, 0.0, 1.0))
    if -wp.dot(R_cw * n_mu, pc) < min_facing * wp.length(pc):
        return
    x = fx * pc[0] / pc[2] + cx
    y = fy * pc[1] / pc[2] + cy
    u = int(wp.floor(x))
    v = int(wp.floor(y))
    if u < 0 or v < 0 or u + 1 >= depth.shape[1] or v + 1 >= depth.shape[0]:
        return
    a = x - float(u)
    b = y - float(v)
    d00 = depth[v, u]
    d10 = depth[v, u + 1]
    d01 = depth[v + 1, u]
    d11 = depth[v + 1, u + 1]
    if d00 <= 0.0 or d10 <= 0.0 or d01 <= 0.0 or d11 <= 0.0:
        return
    # Across a depth edge the interpolation mixes two surfaces: such a view says nothing precise about the surfel.
    d_min = wp.min(wp.min(d00, d10), wp.min(d01, d11))
    d_max = wp.max(wp.max(d00, d10), wp.max(d01, d11))
    if d_max - d_min > occluded * d_min:
        return
    inv = (1.0 - b) * ((1.0 - a) / d00 + a / d10) + b * ((1.0 - a) / d01 + a / d11)
    d = 1.0 / inv
    if pc[2] - d > occluded * d:
        return
    r = pc[2] - d
    best = 0.0
    uc = int(wp.round(x))
    vc = int(wp.round(y))
    for dv in range(-1, 2):
        for du in range(-1, 2):
            plane = offset_to_pixel_plane(means[i], n_mu, pixel_points, pixel_normals, pixel_valid, uc + du,
                                          vc + dv, min_cos)
            # agreement first; the distance (squared pixels, at most 4.5 here) only breaks near-ties
            gap = (float(uc + du) - x) * (float(uc + du) - x) + (float(vc + dv) - y) * (float(vc + dv) - y)
            score = plane[1] - 1.0e-4 * gap
            if plane[1] > 0.0 and score > best:
                best = score
                r = plane[0]
    k = wp.min(residual_count[i] + 1, window)
    r = wp.clamp(r / wp.pow(d, depth_exponent), -clamp, clamp)
    residual[i] = residual[i] + (r - residual[i]) / float(k)
    residual_count[i] = residual_count[i] + 1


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
    where the median observation count of its opaque surfels reaches n_obs (the test of
    Mapper._median_reaches on the histogram of counts clipped at 2 n_obs) and its mean per-pixel loss is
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
