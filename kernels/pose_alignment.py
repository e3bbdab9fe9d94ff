"""The normal equations of point-to-plane alignment of a depth frame to the map's rendered surface. Forward-only."""

import warp as wp

wp.set_module_options({"enable_backward": False})

vec6 = wp.types.vector(length=6, dtype=float)

# system's layout: the 21 entries of J^T J's upper triangle row by row, then the 6 of J^T r, the squared
# residuals' sum and the count of pixels that took part
SYSTEM_SIZE = 29


@wp.kernel(enable_backward=False)
def point_to_plane_system(
    sensor_depth: wp.array(dtype=float),
    map_depth: wp.array(dtype=float),
    map_normal: wp.array(dtype=wp.vec3),
    width: int,
    height: int,
    step: int,
    K: wp.mat33,
    K_inv: wp.mat33,
    R_frame: wp.mat33,
    t_frame: wp.vec3,
    R_map: wp.mat33,
    t_map: wp.vec3,
    max_distance: float,
    system: wp.array(dtype=wp.float64),
):
    """One sampled pixel (every step-th along both axes) of a frame with camera-to-world pose (R_frame,
    t_frame): its sensor point in the world, p, found by projection in the map's depth and world normals
    rendered from pose (R_map, t_map), gives the residual r = n . (p - q) to the map's point q there. Pixels
    without depth on either side, or with |r| above max_distance, take no part. Adds r's row of the
    Gauss-Newton system in the twist (w, v) of a world-frame correction p -> exp(w) p + v: J = (p x n, n)."""
    i = wp.tid()
    cols = (width + step - 1) // step
    x = (i % cols) * step
    y = (i // cols) * step
    if y >= height:
        return
    d = sensor_depth[y * width + x]
    if d <= 0.0:
        return
    p = R_frame * (d * (K_inv * wp.vec3(float(x), float(y), 1.0))) + t_frame
    c = wp.transpose(R_map) * (p - t_map)
    if c[2] <= 0.0:
        return
    h = K * c
    u = int(wp.round(h[0] / h[2]))
    v = int(wp.round(h[1] / h[2]))
    if u < 0 or u >= width or v < 0 or v >= height:
        return
    z = map_depth[v * width + u]
    n = map_normal[v * width + u]
    if z <= 0.0:
        return
    q = R_map * (z * (K_inv * wp.vec3(float(u), float(v), 1.0))) + t_map
    r = wp.dot(n, p - q)
    if wp.abs(r) > max_distance:
        return
    pn = wp.cross(p, n)
    J = vec6(pn[0], pn[1], pn[2], n[0], n[1], n[2])
    k = int(0)
    for a in range(6):
        for b in range(a, 6):
            wp.atomic_add(system, k, wp.float64(J[a] * J[b]))
            k += 1
    for a in range(6):
        wp.atomic_add(system, 21 + a, wp.float64(J[a] * r))
    wp.atomic_add(system, 27, wp.float64(r * r))
    wp.atomic_add(system, 28, wp.float64(1.0))
