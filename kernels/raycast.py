"""Mesh ray casting for a pinhole camera, and the procedural textures and view-independent shading
of the synthetic scenes. Forward-only."""

import warp as wp

wp.set_module_options({"enable_backward": False})

# Texture kinds; the same numbers as warpgs.scenes.primitives.CHECKER / STRIPES / NOISE.
CHECKER = wp.constant(0)
STRIPES = wp.constant(1)
NOISE = wp.constant(2)


@wp.kernel(enable_backward=False)
def raycast_pinhole(
    mesh: wp.uint64,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    rot_wc: wp.mat33,
    eye: wp.vec3,
    max_distance: float,
    depth: wp.array2d(dtype=float),
    face: wp.array2d(dtype=wp.int32),
    normal: wp.array2d(dtype=wp.vec3),
    bary: wp.array2d(dtype=wp.vec2),
    point: wp.array2d(dtype=wp.vec3),
):
    """One ray through each pixel centre (row y, column x; OpenCV pinhole, camera-to-world rotation
    `rot_wc`, centre `eye`). Writes depth (z along the optical axis, metres, 0 for no hit within
    `max_distance` metres along the ray), the hit face (-1 for none), its unit normal in the world as
    wound (not flipped towards the camera), the barycentrics (u, v) such that the hit point is
    u*p0 + v*p1 + (1-u-v)*p2, and the world hit point."""
    y, x = wp.tid()
    ray_cam = wp.vec3((float(x) - cx) / fx, (float(y) - cy) / fy, 1.0)
    inv_len = 1.0 / wp.length(ray_cam)
    ray = rot_wc @ (ray_cam * inv_len)
    q = wp.mesh_query_ray(mesh, eye, ray, max_distance)
    if q.result:
        depth[y, x] = q.t * inv_len
        face[y, x] = q.face
        normal[y, x] = q.normal
        bary[y, x] = wp.vec2(q.u, q.v)
        point[y, x] = eye + ray * q.t
    else:
        depth[y, x] = 0.0
        face[y, x] = -1
        normal[y, x] = wp.vec3(0.0)
        bary[y, x] = wp.vec2(0.0)
        point[y, x] = wp.vec3(0.0)


@wp.func
def lattice_random(ix: int, iy: int, iz: int, seed: int) -> float:
    """A reproducible random number in [0, 1) for an integer lattice point (same on every device)."""
    h = wp.uint32(ix) * wp.uint32(73856093) ^ wp.uint32(iy) * wp.uint32(19349663) ^ wp.uint32(iz) * wp.uint32(83492791)
    h = h ^ (wp.uint32(seed) * wp.uint32(1103515245))
    return wp.randf(h)


@wp.func
def value_noise(p: wp.vec3, seed: int) -> float:
    """Smooth value noise in [0, 1] with unit lattice spacing: random lattice values blended by a
    smoothstep-weighted trilinear interpolation."""
    fl = wp.vec3(wp.floor(p[0]), wp.floor(p[1]), wp.floor(p[2]))
    f = p - fl
    w = wp.cw_mul(wp.cw_mul(f, f), wp.vec3(3.0) - 2.0 * f)
    ix, iy, iz = int(fl[0]), int(fl[1]), int(fl[2])
    result = float(0.0)
    for corner in range(8):
        dx, dy, dz = corner & 1, (corner >> 1) & 1, (corner >> 2) & 1
        wx = wp.where(dx == 1, w[0], 1.0 - w[0])
        wy = wp.where(dy == 1, w[1], 1.0 - w[1])
        wz = wp.where(dz == 1, w[2], 1.0 - w[2])
        result += wx * wy * wz * lattice_random(ix + dx, iy + dy, iz + dz, seed)
    return result


@wp.func
def fractal_noise(p: wp.vec3, seed: int) -> float:
    """Two octaves of value noise, in [0, 1]."""
    return 0.65 * value_noise(p, seed) + 0.35 * value_noise(2.03 * p + wp.vec3(17.1, 3.7, 9.2), seed + 1)


@wp.func
def smooth_square(x: float) -> float:
    """A square wave of period 2 in x with edges softened over about 0.16, so textures sampled once per
    pixel do not alias into view-dependent patterns."""
    return wp.clamp(4.0 * wp.sin(wp.pi * x), -1.0, 1.0)


@wp.func
def procedural_albedo(p: wp.vec3, n: wp.vec3, kind: int, colors: wp.mat33, scale: float, axis: wp.vec3, seed: int) -> wp.vec3:
    """Albedo in [0, 1] at world point p (metres) with unit normal n, for one primitive's texture:
    the three rows of `colors`, pattern size `scale` metres, stripe direction `axis`; see
    warpgs.scenes.primitives.Texture. Depends only on position and normal, never on the view."""
    q = p / scale
    if kind == CHECKER:
        # Squares across the normal's dominant axis, so every face of a box gets a full checker.
        a = q[0]
        b = q[1]
        if wp.abs(n[0]) >= wp.abs(n[1]) and wp.abs(n[0]) >= wp.abs(n[2]):
            a = q[2]
        elif wp.abs(n[1]) >= wp.abs(n[2]):
            b = q[2]
        t = 0.5 + 0.5 * smooth_square(a) * smooth_square(b)
        c = wp.lerp(colors[0], colors[1], t)
        return wp.lerp(c, colors[2], 0.6 * wp.smoothstep(0.55, 0.8, fractal_noise(q * 0.5, seed)))
    if kind == STRIPES:
        s = wp.dot(p, axis) / scale
        band = wp.floor(s)
        i = ((int(band) % 3) + 3) % 3
        c = wp.lerp(colors[i], colors[(i + 1) % 3], wp.smoothstep(0.85, 1.0, s - band))
        # A faint brightness noise, so faces lying across the stripe axis are not one flat colour.
        return wp.min(c * (0.8 + 0.35 * fractal_noise(q * 0.5, seed)), wp.vec3(1.0))
    v = wp.clamp((fractal_noise(q, seed) - 0.5) * 2.2 + 0.5, 0.0, 1.0)
    if v < 0.5:
        return wp.lerp(colors[0], colors[1], 2.0 * v)
    return wp.lerp(colors[1], colors[2], 2.0 * v - 1.0)


@wp.func
def lambert(n: wp.vec3, key_dir: wp.vec3, fill_dir: wp.vec3, ambient: float, key: float, fill: float) -> float:
    """Shading factor from an ambient term and two directional lights (unit directions towards them)."""
    return ambient + key * wp.max(wp.dot(n, key_dir), 0.0) + fill * wp.max(wp.dot(n, fill_dir), 0.0)


@wp.kernel(enable_backward=False)
def shade_hits(
    face: wp.array2d(dtype=wp.int32),
    bary: wp.array2d(dtype=wp.vec2),
    point: wp.array2d(dtype=wp.vec3),
    face_normal: wp.array2d(dtype=wp.vec3),
    indices: wp.array(dtype=wp.int32),
    vertex_normals: wp.array(dtype=wp.vec3),
    face_primitive: wp.array(dtype=wp.int32),
    tex_kind: wp.array(dtype=wp.int32),
    tex_colors: wp.array(dtype=wp.mat33),
    tex_scale: wp.array(dtype=wp.float32),
    tex_axis: wp.array(dtype=wp.vec3),
    seed: int,
    key_dir: wp.vec3,
    fill_dir: wp.vec3,
    ambient: float,
    key: float,
    fill: float,
    rgb: wp.array2d(dtype=wp.vec3),
):
    """Colour of each ray hit from raycast_pinhole: the hit primitive's procedural albedo times the
    Lambertian shading of the normal interpolated from `vertex_normals` (the face normal where that
    array is empty); black where nothing was hit. `indices` is the mesh's flat triangle index list."""
    y, x = wp.tid()
    f = face[y, x]
    if f < 0:
        rgb[y, x] = wp.vec3(0.0)
        return
    n = face_normal[y, x]
    if vertex_normals.shape[0] > 0:
        uv = bary[y, x]
        n = wp.normalize(
            uv[0] * vertex_normals[indices[3 * f]]
            + uv[1] * vertex_normals[indices[3 * f + 1]]
            + (1.0 - uv[0] - uv[1]) * vertex_normals[indices[3 * f + 2]]
        )
    prim = face_primitive[f]
    albedo = procedural_albedo(point[y, x], n, tex_kind[prim], tex_colors[prim], tex_scale[prim], tex_axis[prim], seed)
    shade = lambert(n, key_dir, fill_dir, ambient, key, fill)
    rgb[y, x] = wp.vec3(wp.clamp(albedo[0] * shade, 0.0, 1.0), wp.clamp(albedo[1] * shade, 0.0, 1.0),
                        wp.clamp(albedo[2] * shade, 0.0, 1.0))


@wp.kernel(enable_backward=False)
def pool_supersamples(
    fine_rgb: wp.array2d(dtype=wp.vec3),
    fine_depth: wp.array2d(dtype=float),
    fine_face: wp.array2d(dtype=wp.int32),
    fine_normal: wp.array2d(dtype=wp.vec3),
    s: int,
    face_primitive: wp.array(dtype=wp.int32),
    R_wc: wp.mat33,
    K_inv: wp.mat33,
    top: int,
    rgb: wp.array2d(dtype=wp.vec3),
    depth: wp.array2d(dtype=float),
    normal: wp.array2d(dtype=wp.vec3),
    primitive: wp.array2d(dtype=wp.int32),
    cos_incidence: wp.array2d(dtype=float),
):
    """Pixel (y, x) of a band of rows from image row `top` on, cast s times finer along each axis: the mean
    colour of its s x s fine pixels (the light a camera pixel integrates) and the depth, primitive (-1: no hit)
    and world normal of the middle one (the ray through the pixel's centre, as a depth sensor measures it),
    with |normal . ray| for that ray (K_inv: the pixels' inverse intrinsics). On the device, so that only the
    pixels go to the host."""
    y, x = wp.tid()
    acc = wp.vec3(0.0)
    for dy in range(s):
        for dx in range(s):
            acc += fine_rgb[s * y + dy, s * x + dx]
    rgb[y, x] = acc / float(s * s)
    cy, cx = s * y + s // 2, s * x + s // 2
    depth[y, x] = fine_depth[cy, cx]
    f = fine_face[cy, cx]
    primitive[y, x] = wp.where(f >= 0, face_primitive[wp.max(f, 0)], -1)
    n = fine_normal[cy, cx]
    normal[y, x] = n
    ray = R_wc * wp.normalize(K_inv * wp.vec3(float(x), float(top + y), 1.0))
    cos_incidence[y, x] = wp.abs(wp.dot(n, ray))


@wp.kernel(enable_backward=False)
def albedo_at_points(
    points: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    primitive: wp.array(dtype=wp.int32),
    tex_kind: wp.array(dtype=wp.int32),
    tex_colors: wp.array(dtype=wp.mat33),
    tex_scale: wp.array(dtype=wp.float32),
    tex_axis: wp.array(dtype=wp.vec3),
    seed: int,
    albedo: wp.array(dtype=wp.vec3),
):
    """Procedural albedo of surface points (world, metres) with unit normals on the given primitives."""
    i = wp.tid()
    prim = primitive[i]
    albedo[i] = procedural_albedo(points[i], normals[i], tex_kind[prim], tex_colors[prim], tex_scale[prim], tex_axis[prim], seed)
