"""Tile-based forward rasterization of flat Gaussian surfels (colour, alpha, first-opaque depth, normal, ids).

Model (paper §3.1, eq. 2 and eq. 3):
- Pixel (x, y) (integer pixel coordinates, the OpenCV convention that K maps a pixel centre to an integer)
  shoots the camera ray d = ((x - cx) / fx, (y - cy) / fy, 1). Because d.z = 1, the ray parameter t of a hit
  is the hit's z-depth in metres.
- A surfel with camera-frame centre p, unit tangent axes tu, tv, normal n and scales s1, s2 is hit where the
  ray meets its plane: t = (n . p) / (n . d) (exact ray-plane intersection as in 2D Gaussian splatting, so flat
  surfels stay correct at grazing angles). In the tangent frame the hit is u = (t d - p) . tu / s1,
  v = (t d - p) . tv / s2, and the ray-plane weight is exp(-(u^2 + v^2) / 2).
- Screen-space low-pass filter (2D Gaussian splatting's object-space filter): the weight G is the larger of the
  ray-plane weight and exp(-r^2 / (2 sigma^2)), r the pixel's distance (pixels) to the projected centre and sigma
  the filter's width `lowpass` (0: off). A surfel seen edge-on or smaller than a pixel still covers the pixels
  around its centre, so it neither falls between pixel centres nor aliases into single bright or dark pixels.
- alpha = min(opacity * G, ALPHA_MAX); contributions with alpha < ALPHA_MIN are skipped. The screen footprint
  is bounded exactly by the region where opacity * G >= ALPHA_MIN: for the ray-plane weight the ellipse of
  radius k = sqrt(2 ln(opacity / ALPHA_MIN)) in (u, v), enclosed by the rectangle +-k s1, +-k s2 whose four
  projected corners bound it on screen; for the filter the disk of radius k sigma about the projected centre.
  Surfels whose rectangle reaches behind the near plane are culled.
- Colour: a surfel's colour seen from the camera is its colour plus a degree-1 spherical-harmonic term of the
  unit direction d from the camera centre to its centre, SH_C1 (-d_y r_0 + d_z r_1 - d_x r_2) with the
  coefficient rows r_k of `sh_rest` (zero: view-independent; see warpgs.arrays.SurfelCloud).
- Colour: front-to-back blending in the order of the centres' z-depth (eq. 2), background behind.
  Blending stops before a contribution that would bring the transmittance below T_MIN.
- Depth (eq. 3): the first contributing surfel that is opaque where the ray meets it (alpha = opacity * G >= the
  opaque threshold, and not flagged transparent). Requiring opacity at the hit point rather than only at the
  centre keeps a foreground surfel's faint Gaussian tail from claiming the depth of background pixels beside it.
  If the ray meets its plane at |cos| = |n . d| / |d| >= the grazing cosine and the ray-plane weight is the one
  used, the depth is t; at more grazing angles the intersection is ill-conditioned, and where the filter's weight
  wins the pixel sees the surfel's centre rather than a point of its plane: the depth is the centre's z-depth.
  Pixels without an opaque surfel get depth 0 (the depth-image convention: 0 = missing) and front id -1.

The camera (`Camera`: intrinsics, R_cw, centre, background) is read from a device array of one, not passed by
value, so a captured graph can be replayed for another camera by copying into that array.
"""

from typing import Any

import warp as wp

TILE = 16
"""Tile edge in pixels on CUDA devices, the one the GPU benchmarks in docs/RESULTS.md ran with."""
CPU_TILE = 8
"""Tile edge on the CPU: each pixel walks its tile's surfel list, and the mapper's surfels are one to a few
pixels wide, so smaller tiles mean shorter lists: the room's optimisation stage 13-19 % faster than with 16
(160x120 and 640x480, 2-core x86_64), the renders 20-30 %."""
GRID_TILE = 4
"""Tile edge of the coarse grid's rasterizer (warpgs.mapping.coarse_fit) on CUDA devices (CPU_TILE on the CPU):
the grid holds at most mapping.pixels_per_iteration pixels, so a surfel spans one or two of them, and with
16-pixel tiles a 150 x 113 grid has 80 tiles, too few to fill a GPU, each with a long list. Room at 1200x900 on an
H100 (docs/results/h100/compare/): 30 frames, 118 ms a frame with 8, 137 with 16, 190 with 32; 40 frames, 97 ms
with 4 against 108 with 8. On the CPU, where a pixel's walk is not waiting for idle SMs but for its list, 4-pixel
tiles make more keys to sort: room at 640x480 every 5th frame took 11.0 s a frame against 9.5 s with 8."""
ALPHA_MIN = 1.0 / 255.0
SH_C1 = wp.constant(0.4886025119029199)
"""Real spherical harmonics of degree 1: sqrt(3) / (2 sqrt(pi))."""
ALPHA_MAX = 0.99
T_MIN = 1.0e-4

wp.set_module_options({"enable_backward": False})


@wp.struct
class Camera:
    """The camera a pass renders from (kernels read it as element 0 of a wp.array(dtype=Camera))."""

    fx: float  # focal lengths (pixels)
    fy: float
    cx: float  # principal point (pixels)
    cy: float
    r_cw: wp.mat33  # world directions into camera axes
    centre: wp.vec3  # camera centre in the world (metres)
    background: wp.vec3  # RGB behind every surfel


@wp.struct
class Projected:
    """One surfel in the camera frame, as the per-pixel loops need it."""

    p: wp.vec3  # centre (metres)
    a: wp.vec3  # tangent X axis / s1 (1/metre)
    b: wp.vec3  # tangent Y axis / s2 (1/metre)
    n: wp.vec3  # unit normal (not oriented)
    pa: float  # p . a
    pb: float  # p . b
    pn: float  # p . n (metres)
    opacity: float
    color: wp.vec3
    opaque: int  # 1 if this surfel can give depth
    xy: wp.vec2  # projected centre (pixels)


@wp.struct
class Hit:
    """A pixel's ray against one surfel: its plane hit and the weight G the pixel uses."""

    t: float  # ray parameter (z-depth, metres) of the plane hit; <= 0 where it is behind the camera or none
    u: float  # plane hit in the tangent frame, in scales
    v: float
    g: float  # Gaussian weight
    screen: int  # 1 where the low-pass filter's weight is the larger (G does not depend on u, v then)


@wp.func
def rotation_matrix(q: wp.quat):
    """Rotation matrix of the normalized (x, y, z, w) quaternion; columns are local X, Y, Z (normal)."""
    qn = wp.normalize(q)
    x = qn[0]
    y = qn[1]
    z = qn[2]
    w = qn[3]
    return wp.mat33(
        1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - w * z), 2.0 * (x * z + w * y),
        2.0 * (x * y + w * z), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - w * x),
        2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y),
    )


@wp.func
def project(cam: wp.array(dtype=Camera), p: wp.vec3):
    """Pixel coordinates of a point p in camera axes (p.z > 0)."""
    c = cam[0]
    return wp.vec2(c.fx * p[0] / p[2] + c.cx, c.fy * p[1] / p[2] + c.cy)


@wp.func
def pixel_ray(cam: wp.array(dtype=Camera), x: int, y: int):
    c = cam[0]
    return wp.vec3((float(x) - c.cx) / c.fx, (float(y) - c.cy) / c.fy, 1.0)


@wp.func
def inside(rect: wp.vec4i, x: int, y: int):
    """Whether pixel (x, y) lies in the inclusive rectangle (x0, y0, x1, y1): outside it alpha < ALPHA_MIN."""
    return x >= rect[0] and x <= rect[2] and y >= rect[1] and y <= rect[3]


@wp.func
def lowpass_inv_var(lowpass: float):
    """1 / sigma^2 (1/pixel^2) of a low-pass filter of width `lowpass` pixels; 0 for none."""
    if lowpass > 0.0:
        return 1.0 / (lowpass * lowpass)
    return 0.0


@wp.func
def surfel_hit(s: Projected, d: wp.vec3, x: int, y: int, inv_var: float):
    """The ray d of pixel (x, y) against surfel s, with the low-pass filter of 1 / sigma^2 = inv_var (0: off).
    The ray-plane weight is 0 where the ray is parallel to the plane or hits it behind the camera."""
    h = Hit()
    h.t = 0.0
    h.u = 0.0
    h.v = 0.0
    h.g = 0.0
    h.screen = 0
    plane_rho = float(1.0e30)  # squared distances (in sigmas) the weights fall off with
    dn = wp.dot(d, s.n)
    if wp.abs(dn) >= 1.0e-12:
        h.t = s.pn / dn
        if h.t > 0.0:
            h.u = h.t * wp.dot(d, s.a) - s.pa
            h.v = h.t * wp.dot(d, s.b) - s.pb
            plane_rho = h.u * h.u + h.v * h.v
    rho = plane_rho
    if inv_var > 0.0:
        dx = float(x) - s.xy[0]
        dy = float(y) - s.xy[1]
        screen_rho = (dx * dx + dy * dy) * inv_var
        if screen_rho < plane_rho:
            rho = screen_rho
            h.screen = 1
    if rho < 1.0e30:
        h.g = wp.exp(-0.5 * rho)
    return h


@wp.func
def plane_depth(s: Projected, d: wp.vec3, h: Hit, grazing_cos: float):
    """Eq. 3: the plane hit's depth t, or the centre depth where the ray grazes the plane or the low-pass
    filter's weight is the one used."""
    if h.screen == 0 and wp.abs(wp.dot(d, s.n)) >= grazing_cos * wp.length(d):
        return h.t
    return s.p[2]


@wp.func
def sh1_basis(centre: wp.vec3, mean: wp.vec3):
    """The degree-1 basis (k = 0, 1, 2) along the unit direction from the camera centre to a surfel's centre."""
    d = wp.normalize(mean - centre)
    return SH_C1 * wp.vec3(-d[1], d[2], -d[0])


@wp.kernel
def project_surfels(
    means: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.quat),
    log_scales: wp.array(dtype=wp.vec2),
    opacity_logits: wp.array(dtype=float),
    colors: wp.array(dtype=wp.vec3),
    sh_rest: wp.array(dtype=wp.mat33),
    flags: wp.array(dtype=wp.int32),
    cam: wp.array(dtype=Camera),
    width: int,
    height: int,
    tile: int,
    near: float,
    lowpass: float,
    opaque_threshold: float,
    transparent_flag: int,
    tiles_x: int,
    tile_on: wp.array(dtype=wp.int32),
    proj: wp.array(dtype=Projected),
    tile_rect: wp.array(dtype=wp.vec4i),
    tile_count: wp.array(dtype=wp.int32),
    pixel_rect: wp.array(dtype=wp.vec4i),
):
    """Camera-frame record, pixel and tile rectangles (x0, y0, x1, y1 inclusive) and count of the tiles it
    overlaps that the pass renders (tile_on, per tile: 1 where rendered; 0 = culled). The pixel rectangle lets the
    per-pixel loops skip a surfel with four integer compares."""
    i = wp.tid()
    tile_count[i] = 0
    opacity = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
    if opacity < ALPHA_MIN:
        return
    r_cw = cam[0].r_cw
    r = rotation_matrix(rotations[i])
    ls = log_scales[i]
    s = wp.vec2(wp.exp(ls[0]), wp.exp(ls[1]))
    tu = r_cw * wp.vec3(r[0, 0], r[1, 0], r[2, 0])
    tv = r_cw * wp.vec3(r[0, 1], r[1, 1], r[2, 1])
    n = r_cw * wp.vec3(r[0, 2], r[1, 2], r[2, 2])
    p = r_cw * (means[i] - cam[0].centre)

    k = wp.sqrt(2.0 * wp.log(opacity / ALPHA_MIN))
    eu = tu * (k * s[0])
    ev = tv * (k * s[1])
    xmin = float(1.0e30)
    ymin = float(1.0e30)
    xmax = float(-1.0e30)
    ymax = float(-1.0e30)
    for c in range(4):
        su = float(c % 2) * 2.0 - 1.0
        sv = float(c / 2) * 2.0 - 1.0
        q = p + su * eu + sv * ev
        if q[2] < near:
            return
        corner = project(cam, q)
        xmin = wp.min(xmin, corner[0])
        xmax = wp.max(xmax, corner[0])
        ymin = wp.min(ymin, corner[1])
        ymax = wp.max(ymax, corner[1])
    xy = project(cam, p)
    reach = k * lowpass  # the filter's footprint: a disk about the projected centre
    xmin = wp.min(xmin, xy[0] - reach)
    xmax = wp.max(xmax, xy[0] + reach)
    ymin = wp.min(ymin, xy[1] - reach)
    ymax = wp.max(ymax, xy[1] + reach)
    # pixels whose integer coordinates lie inside the box, clipped to the image
    px0 = wp.max(int(wp.ceil(wp.max(xmin, -1.0))), 0)
    py0 = wp.max(int(wp.ceil(wp.max(ymin, -1.0))), 0)
    px1 = wp.min(int(wp.floor(wp.min(xmax, float(width)))), width - 1)
    py1 = wp.min(int(wp.floor(wp.min(ymax, float(height)))), height - 1)
    if px0 > px1 or py0 > py1:
        return

    rec = Projected()
    rec.p = p
    rec.a = tu / s[0]
    rec.b = tv / s[1]
    rec.n = n
    rec.pa = wp.dot(p, rec.a)
    rec.pb = wp.dot(p, rec.b)
    rec.pn = wp.dot(p, n)
    rec.opacity = opacity
    rec.color = colors[i] + wp.transpose(sh_rest[i]) * sh1_basis(cam[0].centre, means[i])
    rec.xy = xy
    rec.opaque = 0
    if opacity >= opaque_threshold and (flags[i] & transparent_flag) == 0:
        rec.opaque = 1
    proj[i] = rec
    pixel_rect[i] = wp.vec4i(px0, py0, px1, py1)
    rect = wp.vec4i(px0 / tile, py0 / tile, px1 / tile, py1 / tile)
    tile_rect[i] = rect
    count = int(0)
    for ty in range(rect[1], rect[3] + 1):
        for tx in range(rect[0], rect[2] + 1):
            count += tile_on[ty * tiles_x + tx]
    tile_count[i] = count


@wp.kernel
def emit_tile_keys(
    tile_rect: wp.array(dtype=wp.vec4i),
    tile_count: wp.array(dtype=wp.int32),
    tile_offset_inclusive: wp.array(dtype=wp.int32),
    proj: wp.array(dtype=Projected),
    tiles_x: int,
    tile_on: wp.array(dtype=wp.int32),
    max_keys: int,
    keys: wp.array(dtype=wp.int64),
    values: wp.array(dtype=wp.int32),
    keys_wanted: wp.array(dtype=wp.int32),
):
    """One (tile << 32 | depth bits) key per overlapped tile that the pass renders; keys past max_keys are
    dropped, and keys_wanted[0] raised to the number the pass needed (only by the surfels whose keys overflow)."""
    i = wp.tid()
    n = tile_count[i]
    if n == 0:
        return
    off = tile_offset_inclusive[i] - n
    if off + n > max_keys:
        wp.atomic_max(keys_wanted, 0, tile_offset_inclusive[i])
    rect = tile_rect[i]
    # positive floats sort like their bit patterns; the mask keeps a sign bit (a NaN's) out of the tile bits
    depth_bits = wp.int64(wp.cast(proj[i].p[2], wp.int32)) & wp.int64(0xFFFFFFFF)
    for ty in range(rect[1], rect[3] + 1):
        for tx in range(rect[0], rect[2] + 1):
            t = ty * tiles_x + tx
            if tile_on[t] != 0:
                if off < max_keys:
                    keys[off] = (wp.int64(t) << wp.int64(32)) | depth_bits
                    values[off] = i
                off += 1


@wp.kernel
def tile_ranges_from_keys(
    keys: wp.array(dtype=wp.int64),
    num_keys: int,
    num_tiles: int,
    sorted_ids: wp.array(dtype=wp.int32),
    pixel_rect: wp.array(dtype=wp.vec4i),
    tile_start: wp.array(dtype=wp.int32),
    tile_end: wp.array(dtype=wp.int32),
    key_rect: wp.array(dtype=wp.vec4i),
):
    """[tile_start, tile_end) of each tile's keys in the sorted list (both zeroed beforehand), and each key's
    pixel rectangle in that order (`key_rect`): the per-pixel walks test it from consecutive memory and read a
    surfel's id and record only where it covers the pixel (most entries of a tile's list do not). Start and
    end are separate arrays because the first and the last key of a tile are written by different threads."""
    k = wp.tid()
    if k >= num_keys:
        return
    tile = int(keys[k] >> wp.int64(32))
    if tile < 0 or tile >= num_tiles:
        return
    key_rect[k] = pixel_rect[sorted_ids[k]]
    if k == 0:
        tile_start[tile] = k
    elif int(keys[k - 1] >> wp.int64(32)) != tile:
        tile_start[tile] = k
    if k == num_keys - 1:
        tile_end[tile] = k + 1
    elif int(keys[k + 1] >> wp.int64(32)) != tile:
        tile_end[tile] = k + 1


@wp.func
def listed_pixel(tid: int, tile_ids: wp.array(dtype=wp.int32), tiles_x: int, size: int, width: int,
                 height: int):
    """Thread -> (tile, x, y, flat pixel index): consecutive runs of size x size threads cover one tile of the
    list `tile_ids` row by row (a pass renders the tiles listed, all of them or a sample); the index is -1 where
    the tile overhangs the image."""
    run = tid / (size * size)
    local = tid - run * size * size
    tile = tile_ids[run]
    ty = tile / tiles_x
    x = (tile - ty * tiles_x) * size + local % size
    y = ty * size + local / size
    return wp.vec4i(tile, x, y, wp.where(x < width and y < height, y * width + x, -1))


@wp.kernel
def rasterize_tiles(
    cam: wp.array(dtype=Camera),
    width: int,
    height: int,
    tile: int,
    tiles_x: int,
    tile_ids: wp.array(dtype=wp.int32),
    tile_start: wp.array(dtype=wp.int32),
    tile_end: wp.array(dtype=wp.int32),
    sorted_ids: wp.array(dtype=wp.int32),
    key_rect: wp.array(dtype=wp.vec4i),
    proj: wp.array(dtype=Projected),
    rotations: wp.array(dtype=wp.quat),
    lowpass: float,
    grazing_cos: float,
    opaque_threshold: float,
    count_weight: float,
    same_surface: float,
    with_counts: int,
    target_depth: wp.array(dtype=float),
    color: wp.array(dtype=wp.vec3),
    alpha: wp.array(dtype=float),
    depth: wp.array(dtype=float),
    normal: wp.array(dtype=wp.vec3),
    front_id: wp.array(dtype=wp.int32),
    final_t: wp.array(dtype=float),
    n_contrib: wp.array(dtype=wp.int32),
    contrib_count: wp.array(dtype=wp.int32),
    depth_win_count: wp.array(dtype=wp.int32),
    hidden_count: wp.array(dtype=wp.int32),
):
    """Blend one pixel front to back; images are flat row-major (y * width + x), written on the listed tiles."""
    tp = listed_pixel(wp.tid(), tile_ids, tiles_x, tile, width, height)
    x = tp[1]
    y = tp[2]
    pix = tp[3]
    if pix < 0:
        return
    d = pixel_ray(cam, x, y)
    inv_var = lowpass_inv_var(lowpass)
    T = float(1.0)
    c = wp.vec3(0.0)
    last = int(0)
    front = int(-1)
    z = float(0.0)
    # hidden counts need the measured depth: with it, is the depth given so far the true surface?
    measured = float(0.0)
    if with_counts != 0 and target_depth.shape[0] > 0:
        measured = target_depth[pix]
    front_true = int(0)
    start = tile_start[tp[0]]
    for k in range(start, tile_end[tp[0]]):
        if not inside(key_rect[k], x, y):
            continue
        sid = sorted_ids[k]
        s = proj[sid]
        hit = surfel_hit(s, d, x, y, inv_var)
        a = wp.min(s.opacity * hit.g, ALPHA_MAX)
        if a < ALPHA_MIN:
            continue
        t_next = T * (1.0 - a)
        if t_next < T_MIN:
            break
        c += s.color * (a * T)
        if with_counts != 0 and a * T >= count_weight:
            wp.atomic_add(contrib_count, sid, 1)
            # a surface hidden behind the true one (not a copy of it on the same surface)
            if front_true != 0 and s.opaque != 0:
                if plane_depth(s, d, hit, grazing_cos) > z * (1.0 + same_surface):
                    wp.atomic_add(hidden_count, sid, 1)
        if front < 0 and s.opaque != 0 and a >= opaque_threshold:
            front = sid
            z = plane_depth(s, d, hit, grazing_cos)
            if measured > 0.0 and wp.abs(z - measured) <= same_surface * measured:
                front_true = 1
        T = t_next
        last = k - start + 1
    bg = cam[0].background
    color[pix] = c + T * bg
    alpha[pix] = 1.0 - T
    final_t[pix] = T
    n_contrib[pix] = last
    front_id[pix] = front
    depth[pix] = z
    nrm = wp.vec3(0.0)
    if front >= 0:
        r = rotation_matrix(rotations[front])
        nrm = wp.vec3(r[0, 2], r[1, 2], r[2, 2])
        if wp.dot(proj[front].n, d) > 0.0:  # face the camera
            nrm = -nrm
        if with_counts != 0:
            wp.atomic_add(depth_win_count, front, 1)
    normal[pix] = nrm


@wp.kernel
def gather(src: wp.array(dtype=Any), index: wp.array(dtype=wp.int32), out: wp.array(dtype=Any)):
    """out[i] = src[index[i]]: compacts per-surfel arrays when surfels are pruned."""
    i = wp.tid()
    out[i] = src[index[i]]


for _dtype in (wp.vec3, wp.quat, wp.vec2, wp.float32, wp.mat33, wp.int32):  # the Surfels field types
    wp.overload(gather, {"src": wp.array(dtype=_dtype), "out": wp.array(dtype=_dtype)})


@wp.kernel
def add_into(part: wp.array(dtype=Any), total: wp.array(dtype=Any)):
    """total[i] += part[i]: the per-surfel sums of a pass's parts on the CPU (warpgs.cpu_parts)."""
    i = wp.tid()
    total[i] = total[i] + part[i]


for _dtype in (wp.vec3, wp.float32, wp.int32):  # the per-surfel counts and gradients
    wp.overload(add_into, {"part": wp.array(dtype=_dtype), "total": wp.array(dtype=_dtype)})
