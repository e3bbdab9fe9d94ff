"""Hand-written backward of kernels/splat.py.

Two stages, as in the forward:
1. Per pixel (`rasterize_tiles_grad`, `depth_grad`): walk the pixel's contributors back to front from the
   stored final transmittance and contributor count, and accumulate (atomics) gradients with respect to each
   surfel's camera-frame record: centre p, scaled axes a = tu / s1 and b = tv / s2, normal n, opacity, colour.
2. Per surfel (`surfel_param_grad`): chain those to the stored parameters (means, unnormalized quaternion,
   log-scales, opacity logit, colour and its degree-1 coefficients) and add them to the `SurfelGrads` arrays.

Derivation of the per-pixel terms, with dn = d . n, t = (p . n) / dn, u = t (d . a) - p . a, v likewise:
  dC/dalpha_i = T_i (c_i - C_behind_i), dA/dalpha_i = T_i (1 - A_behind_i), where T_i is the transmittance in
  front of i and C_behind_i the colour (incl. background) composited behind i, seen from just behind i.
  alpha = opacity G unless clamped at ALPHA_MAX (then no gradient). Where the ray-plane weight is used,
  dG/du = -u G, dG/dv = -v G, du/da = t d - p, du/dt = d . a, dt/dp = n / dn, dt/dn = (p - t d) / dn,
  du/dp|t = -a. Where the low-pass filter's weight G = exp(-|q - xy|^2 / (2 sigma^2)) is used (q the pixel, xy the
  projected centre fx p.x / p.z + cx, fy p.y / p.z + cy), dG/dxy = G (q - xy) / sigma^2 and only p gets a
  gradient; the depth there is the centre's z-depth, as at grazing angles.
"""

import warp as wp

from warpgs.kernels.splat import (
    ALPHA_MAX,
    ALPHA_MIN,
    Camera,
    Projected,
    inside,
    listed_pixel,
    lowpass_inv_var,
    pixel_ray,
    rotation_matrix,
    sh1_basis,
    surfel_hit,
)

wp.set_module_options({"enable_backward": False})


@wp.func
def add_hit_grad(
    sid: int,
    s: Projected,
    d: wp.vec3,
    t: float,
    gu: float,
    gv: float,
    gt: float,
    grad_p: wp.array(dtype=wp.vec3),
    grad_a: wp.array(dtype=wp.vec3),
    grad_b: wp.array(dtype=wp.vec3),
    grad_n: wp.array(dtype=wp.vec3),
):
    """Accumulate gradients given dL/du, dL/dv (at fixed t) and dL/dt of the hit of ray d on surfel s."""
    dn = wp.dot(d, s.n)
    gt_total = gt + gu * wp.dot(d, s.a) + gv * wp.dot(d, s.b)
    rel = t * d - s.p
    wp.atomic_add(grad_p, sid, -gu * s.a - gv * s.b + (gt_total / dn) * s.n)
    wp.atomic_add(grad_n, sid, (-gt_total / dn) * rel)
    wp.atomic_add(grad_a, sid, gu * rel)
    wp.atomic_add(grad_b, sid, gv * rel)


@wp.func
def add_screen_grad(
    sid: int,
    s: Projected,
    cam: wp.array(dtype=Camera),
    x: int,
    y: int,
    inv_var: float,
    g_g: float,
    grad_p: wp.array(dtype=wp.vec3),
):
    """Accumulate the gradient given dL/dG * G of the low-pass filter's weight at pixel (x, y): through the
    projected centre to p."""
    c = cam[0]
    gx = g_g * inv_var * (float(x) - s.xy[0]) * c.fx  # dL/d(p.x / p.z), and likewise for y
    gy = g_g * inv_var * (float(y) - s.xy[1]) * c.fy
    iz = 1.0 / s.p[2]
    wp.atomic_add(grad_p, sid, wp.vec3(gx * iz, gy * iz, -(gx * s.p[0] + gy * s.p[1]) * iz * iz))


@wp.kernel
def rasterize_tiles_grad(
    cam: wp.array(dtype=Camera),
    width: int,
    height: int,
    tile: int,
    tiles_x: int,
    tile_ids: wp.array(dtype=wp.int32),
    tile_start: wp.array(dtype=wp.int32),
    sorted_ids: wp.array(dtype=wp.int32),
    key_rect: wp.array(dtype=wp.vec4i),
    proj: wp.array(dtype=Projected),
    lowpass: float,
    final_t: wp.array(dtype=float),
    n_contrib: wp.array(dtype=wp.int32),
    grad_color: wp.array(dtype=wp.vec3),
    grad_alpha: wp.array(dtype=float),
    grad_p: wp.array(dtype=wp.vec3),
    grad_a: wp.array(dtype=wp.vec3),
    grad_b: wp.array(dtype=wp.vec3),
    grad_n: wp.array(dtype=wp.vec3),
    grad_opacity: wp.array(dtype=float),
    grad_rgb: wp.array(dtype=wp.vec3),
):
    """Colour and alpha gradients of one pixel, contributors walked back to front."""
    tp = listed_pixel(wp.tid(), tile_ids, tiles_x, tile, width, height)
    x = tp[1]
    y = tp[2]
    pix = tp[3]
    if pix < 0:
        return
    gc = grad_color[pix]
    ga = grad_alpha[pix]
    d = pixel_ray(cam, x, y)
    inv_var = lowpass_inv_var(lowpass)
    start = tile_start[tp[0]]
    T = final_t[pix]
    behind = cam[0].background
    behind_a = float(0.0)
    for j in range(n_contrib[pix]):
        k = start + n_contrib[pix] - 1 - j
        if not inside(key_rect[k], x, y):
            continue
        sid = sorted_ids[k]
        s = proj[sid]
        hit = surfel_hit(s, d, x, y, inv_var)
        raw = s.opacity * hit.g
        a = wp.min(raw, ALPHA_MAX)
        if a < ALPHA_MIN:
            continue
        T = T / (1.0 - a)
        wp.atomic_add(grad_rgb, sid, gc * (a * T))
        g_alpha = T * (wp.dot(gc, s.color - behind) + ga * (1.0 - behind_a))
        behind = a * s.color + (1.0 - a) * behind
        behind_a = a + (1.0 - a) * behind_a
        if raw < ALPHA_MAX:
            wp.atomic_add(grad_opacity, sid, g_alpha * hit.g)
            g_g = g_alpha * s.opacity * hit.g  # dL/dG * G
            if hit.screen != 0:
                add_screen_grad(sid, s, cam, x, y, inv_var, g_g, grad_p)
            else:
                add_hit_grad(sid, s, d, hit.t, -g_g * hit.u, -g_g * hit.v, 0.0, grad_p, grad_a, grad_b, grad_n)


@wp.kernel
def depth_grad(
    cam: wp.array(dtype=Camera),
    width: int,
    height: int,
    tile: int,
    tiles_x: int,
    tile_ids: wp.array(dtype=wp.int32),
    proj: wp.array(dtype=Projected),
    front_id: wp.array(dtype=wp.int32),
    lowpass: float,
    grazing_cos: float,
    grad_depth: wp.array(dtype=float),
    grad_p: wp.array(dtype=wp.vec3),
    grad_a: wp.array(dtype=wp.vec3),
    grad_b: wp.array(dtype=wp.vec3),
    grad_n: wp.array(dtype=wp.vec3),
):
    """Eq. 3 gradient: through the plane hit t of the front opaque surfel, or its centre depth when grazing or
    where the low-pass filter's weight is the one used; on the pixels of the listed tiles."""
    tp = listed_pixel(wp.tid(), tile_ids, tiles_x, tile, width, height)
    x = tp[1]
    y = tp[2]
    pix = tp[3]
    if pix < 0:
        return
    sid = front_id[pix]
    g = grad_depth[pix]
    if sid < 0 or g == 0.0:
        return
    d = pixel_ray(cam, x, y)
    s = proj[sid]
    hit = surfel_hit(s, d, x, y, lowpass_inv_var(lowpass))
    if hit.screen == 0 and wp.abs(wp.dot(d, s.n)) >= grazing_cos * wp.length(d):
        add_hit_grad(sid, s, d, hit.t, 0.0, 0.0, g, grad_p, grad_a, grad_b, grad_n)
    else:
        wp.atomic_add(grad_p, sid, wp.vec3(0.0, 0.0, g))


@wp.func
def quat_grad_from_matrix_grad(q: wp.quat, gr: wp.mat33):
    """dL/dq for the raw quaternion q given dL/dR of R = rotation_matrix(q) (normalization included)."""
    qn = wp.normalize(q)
    x = qn[0]
    y = qn[1]
    z = qn[2]
    w = qn[3]
    gx = 2.0 * (y * (gr[0, 1] + gr[1, 0]) + z * (gr[0, 2] + gr[2, 0]) + w * (gr[2, 1] - gr[1, 2])
                - 2.0 * x * (gr[1, 1] + gr[2, 2]))
    gy = 2.0 * (x * (gr[0, 1] + gr[1, 0]) + z * (gr[1, 2] + gr[2, 1]) + w * (gr[0, 2] - gr[2, 0])
                - 2.0 * y * (gr[0, 0] + gr[2, 2]))
    gz = 2.0 * (x * (gr[0, 2] + gr[2, 0]) + y * (gr[1, 2] + gr[2, 1]) + w * (gr[1, 0] - gr[0, 1])
                - 2.0 * z * (gr[0, 0] + gr[1, 1]))
    gw = 2.0 * (x * (gr[2, 1] - gr[1, 2]) + y * (gr[0, 2] - gr[2, 0]) + z * (gr[1, 0] - gr[0, 1]))
    gn = wp.quat(gx, gy, gz, gw)
    radial = gx * x + gy * y + gz * z + gw * w
    return (gn - radial * qn) * (1.0 / wp.length(q))


@wp.kernel
def surfel_param_grad(
    means: wp.array(dtype=wp.vec3),
    rotations: wp.array(dtype=wp.quat),
    log_scales: wp.array(dtype=wp.vec2),
    opacity_logits: wp.array(dtype=float),
    flags: wp.array(dtype=wp.int32),
    frozen_flag: int,
    cam: wp.array(dtype=Camera),
    grad_p: wp.array(dtype=wp.vec3),
    grad_a: wp.array(dtype=wp.vec3),
    grad_b: wp.array(dtype=wp.vec3),
    grad_n: wp.array(dtype=wp.vec3),
    grad_opacity: wp.array(dtype=float),
    grad_rgb: wp.array(dtype=wp.vec3),
    view_dependent: int,
    out_means: wp.array(dtype=wp.vec3),
    out_rotations: wp.array(dtype=wp.quat),
    out_log_scales: wp.array(dtype=wp.vec2),
    out_opacity_logits: wp.array(dtype=float),
    out_colors: wp.array(dtype=wp.vec3),
    out_sh_rest: wp.array(dtype=wp.mat33),
):
    """Chain camera-frame record gradients to the stored parameters and add them (frozen surfels get none);
    view_dependent: the colour's degree-1 coefficients get theirs too (not the centre through the direction:
    a colour gradient would move surfels off the surface they were measured on)."""
    i = wp.tid()
    if (flags[i] & frozen_flag) != 0:
        return
    r_wc = wp.transpose(cam[0].r_cw)
    r = rotation_matrix(rotations[i])
    ls = log_scales[i]
    s = wp.vec2(wp.exp(ls[0]), wp.exp(ls[1]))
    ga = r_wc * grad_a[i]  # world-frame gradients of a = tu / s1, b = tv / s2, n = tz
    gb = r_wc * grad_b[i]
    gn = r_wc * grad_n[i]
    tu = wp.vec3(r[0, 0], r[1, 0], r[2, 0])
    tv = wp.vec3(r[0, 1], r[1, 1], r[2, 1])
    gtu = ga / s[0]
    gtv = gb / s[1]
    gr = wp.mat33(gtu[0], gtv[0], gn[0], gtu[1], gtv[1], gn[1], gtu[2], gtv[2], gn[2])
    out_means[i] = out_means[i] + r_wc * grad_p[i]
    out_rotations[i] = out_rotations[i] + quat_grad_from_matrix_grad(rotations[i], gr)
    out_log_scales[i] = out_log_scales[i] + wp.vec2(-wp.dot(gtu, tu), -wp.dot(gtv, tv))
    opacity = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
    out_opacity_logits[i] = out_opacity_logits[i] + grad_opacity[i] * opacity * (1.0 - opacity)
    out_colors[i] = out_colors[i] + grad_rgb[i]
    if view_dependent != 0:
        out_sh_rest[i] = out_sh_rest[i] + wp.outer(sh1_basis(cam[0].centre, means[i]), grad_rgb[i])
