"""Slow float64 NumPy reference of the surfel rasterizer: the test oracle for kernels/splat.py.

It sorts all surfels by camera-frame centre depth and composites them for every pixel at once, with no tiles,
no footprint bounds and no key sort, so it checks the tiling, the bounds and the sorting as well as the maths.
The model (documented in kernels/splat.py) is restated here from the paper's eq. 2 and eq. 3.
"""

from __future__ import annotations

import numpy as np

from warpgs.config import MappingConfig

ALPHA_MIN = 1.0 / 255.0
SH_C1 = np.sqrt(3.0 / (4.0 * np.pi))  # the real degree-1 spherical harmonics' factor
ALPHA_MAX = 0.99
T_MIN = 1.0e-4
TRANSPARENT = 2


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Nx4 (x, y, z, w), any norm -> Nx3x3 rotation matrices (columns: local X, Y, Z)."""
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def _near(x: np.ndarray, cut: float) -> np.ndarray:
    return np.abs(x - cut) <= 1e-4 * cut


def render(params: dict, K, T_wc, width: int, height: int, background=(0, 0, 0), *, near=0.01,
           lowpass=MappingConfig.lowpass_px, opaque_threshold=0.5, grazing_cos=0.5, count_weight=1.0 / 255.0,
           same_surface=0.05, target_depth=None, view_means=None) -> dict:
    """params: means Nx3, rotations Nx4, log_scales Nx2, opacity_logits N, colors Nx3, flags N (int), and
    optionally sh_rest Nx3x3 (degree-1 coefficients, warpgs.arrays.SurfelCloud), their directions from the camera
    to view_means (default: the means; the kernels' backward holds the directions constant);
    target_depth: HxW measured depth (0 = none) for hidden_count, which stays 0 without it; lowpass: sigma
    (pixels) of the screen-space low-pass filter (0: none).

    Returns color HxWx3, alpha HxW, depth HxW (0 = none), normal HxWx3 (world, facing the camera),
    front_id HxW (-1 = none), contrib_count N, depth_win_count N, hidden_count N, lowpass_count N (the pixels
    counted in contrib_count where the filter's weight was the larger), and borderline HxW: pixels where a
    cut-off (alpha against ALPHA_MIN or the opaque threshold, transmittance against T_MIN) is met, or the
    filter's weight equals the ray-plane one, within float32 rounding, so the kernel may decide either way
    there.
    """
    K = np.asarray(K, np.float64)
    T_wc = np.asarray(T_wc, np.float64)
    r_cw = T_wc[:3, :3].T
    means = np.asarray(params["means"], np.float64)
    n_surfels = len(means)
    rot = quat_to_matrix(np.asarray(params["rotations"], np.float64))
    scales = np.exp(np.asarray(params["log_scales"], np.float64))
    opacity = 1.0 / (1.0 + np.exp(-np.asarray(params["opacity_logits"], np.float64)))
    colors = np.asarray(params["colors"], np.float64)
    if "sh_rest" in params:
        d = np.asarray(means if view_means is None else view_means, np.float64) - T_wc[:3, 3]
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        basis = SH_C1 * np.stack([-d[:, 1], d[:, 2], -d[:, 0]], axis=1)
        colors = colors + np.einsum("nk,nkc->nc", basis, np.asarray(params["sh_rest"], np.float64))
    flags = np.asarray(params["flags"])

    p = (means - T_wc[:3, 3]) @ r_cw.T
    tu, tv, nrm = (rot[:, :, c] @ r_cw.T for c in range(3))

    # culled: too transparent to ever pass the alpha cut, or footprint rectangle reaching the near plane
    visible = opacity >= ALPHA_MIN
    k = np.sqrt(2.0 * np.log(np.maximum(opacity, ALPHA_MIN) / ALPHA_MIN))
    for su in (-1, 1):
        for sv in (-1, 1):
            corner_z = p[:, 2] + su * k * scales[:, 0] * tu[:, 2] + sv * k * scales[:, 1] * tv[:, 2]
            visible &= corner_z >= near
    order = [i for i in np.argsort(p[:, 2], kind="stable") if visible[i]]

    ys, xs = np.mgrid[0:height, 0:width]
    d = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs, np.float64)], -1)
    T = np.ones((height, width))
    done = np.zeros((height, width), bool)
    borderline = np.zeros((height, width), bool)
    color = np.zeros((height, width, 3))
    depth = np.zeros((height, width))
    front = np.full((height, width), -1)
    contrib = np.zeros(n_surfels, np.int64)
    wins = np.zeros(n_surfels, np.int64)
    hidden = np.zeros(n_surfels, np.int64)
    screen_wins = np.zeros(n_surfels, np.int64)
    measured = np.zeros((height, width)) if target_depth is None else np.asarray(target_depth, np.float64)
    for i in order:
        dn = d @ nrm[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(np.abs(dn) >= 1e-12, (p[i] @ nrm[i]) / dn, -1.0)
        hit = t[..., None] * d - p[i]
        u = hit @ tu[i] / scales[i, 0]
        v = hit @ tv[i] / scales[i, 1]
        plane_rho = np.where(t > 0, u * u + v * v, np.inf)
        # the low-pass filter: a Gaussian of the pixel's distance to the projected centre
        centre = K[:2, :2] @ (p[i, :2] / p[i, 2]) + K[:2, 2]
        screen_rho = np.full_like(plane_rho, np.inf)
        if lowpass > 0:
            screen_rho = ((xs - centre[0]) ** 2 + (ys - centre[1]) ** 2) / lowpass**2
        screen = screen_rho < plane_rho
        g = np.exp(-0.5 * np.minimum(plane_rho, screen_rho))
        a = np.minimum(opacity[i] * g, ALPHA_MAX)
        use = (a >= ALPHA_MIN) & ~done
        t_next = T * (1.0 - a)
        tie = np.isfinite(plane_rho) & _near(screen_rho, np.where(np.isfinite(plane_rho), plane_rho, 0.0))
        borderline |= ~done & (_near(a, ALPHA_MIN) | _near(a, opaque_threshold) | (use & _near(t_next, T_MIN))
                               | (use & tie))
        stop = use & (t_next < T_MIN)
        done |= stop
        use &= ~stop
        weight = np.where(use, a * T, 0.0)
        color += weight[..., None] * colors[i]
        contrib[i] = np.count_nonzero(use & (weight >= count_weight))
        screen_wins[i] = np.count_nonzero(use & (weight >= count_weight) & screen)
        if not (int(flags[i]) & TRANSPARENT) and opacity[i] >= opaque_threshold:
            grazing = np.abs(dn) < grazing_cos * np.linalg.norm(d, axis=-1)
            own_depth = np.where(grazing | screen, p[i, 2], t)
            true_front = (front >= 0) & (measured > 0) & (np.abs(depth - measured) <= same_surface * measured)
            behind_it = own_depth > depth * (1 + same_surface)
            hidden[i] = np.count_nonzero(use & (weight >= count_weight) & true_front & behind_it)
            wins_here = use & (front < 0) & (a >= opaque_threshold)
            depth = np.where(wins_here, own_depth, depth)
            front = np.where(wins_here, i, front)
            wins[i] = np.count_nonzero(wins_here)
        T = np.where(use, t_next, T)
    color += T[..., None] * np.asarray(background, np.float64)
    normal = np.zeros((height, width, 3))
    hit_any = front >= 0
    n_world = rot[front[hit_any], :, 2]
    facing = np.sum(n_world * (d[hit_any] @ r_cw), axis=-1) > 0  # d in world: r_wc d = d @ r_cw
    normal[hit_any] = np.where(facing[:, None], -n_world, n_world)
    return {"color": color, "alpha": 1.0 - T, "depth": depth, "normal": normal, "front_id": front,
            "contrib_count": contrib, "depth_win_count": wins, "hidden_count": hidden,
            "lowpass_count": screen_wins, "borderline": borderline}


def look_rotation(normals: np.ndarray, rng) -> np.ndarray:
    """Nx4 (x, y, z, w) quaternions whose local Z is the given unit normal, random spin about it."""
    out = []
    for n in normals:
        a = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
        a /= np.linalg.norm(a)
        b = np.cross(n, a)
        phi = rng.uniform(0, 2 * np.pi)
        x = np.cos(phi) * a + np.sin(phi) * b
        m = np.stack([x, np.cross(n, x), n], 1)
        w = np.sqrt(max(1.0 + np.trace(m), 1e-12)) / 2
        q = np.array([(m[2, 1] - m[1, 2]) / (4 * w), (m[0, 2] - m[2, 0]) / (4 * w), (m[1, 0] - m[0, 1]) / (4 * w), w])
        out.append(q)
    return np.array(out)


def random_pose(rng) -> np.ndarray:
    """A camera-to-world 4x4 with a random rotation and translation."""
    q = rng.normal(size=(1, 4))
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix(q)[0]
    T[:3, 3] = rng.uniform(-1, 1, 3)
    return T


def random_scene(rng, n: int, width: int, height: int, *, n_grazing: int = 3, n_behind: int = 3,
                 scales=(0.1, 0.4)):
    """Random surfels in front of a random camera, with some viewed edge-on and some behind or across the
    near plane. Returns (params dict, K, T_wc, background). Scales are 0.1-0.4 m (or `scales`) at 1.5-4 m
    depth, where a pixel spans 0.06-0.15 m (width 32)."""
    f = 0.9 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    T_wc = random_pose(rng)
    z = rng.uniform(1.5, 4.0, n)
    x = rng.uniform(-0.6, 0.6, n) * z * width / f
    y = rng.uniform(-0.6, 0.6, n) * z * height / f
    p_cam = np.stack([x, y, z], 1)
    normals = rng.normal(size=(n, 3))
    normals[:, 2] = -np.abs(normals[:, 2]) - 0.5  # mostly facing the camera
    # edge-on: normal orthogonal to the ray through the centre, tilted by a few degrees
    ray = p_cam[:n_grazing] / np.linalg.norm(p_cam[:n_grazing], axis=1, keepdims=True)
    side = np.cross(ray, rng.normal(size=(n_grazing, 3)))
    normals[:n_grazing] = side / np.linalg.norm(side, axis=1, keepdims=True) + 0.05 * ray
    # behind the camera, or straddling the near plane
    p_cam[n_grazing:n_grazing + n_behind, 2] = rng.uniform(-0.6, 0.3, n_behind)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    means = p_cam @ T_wc[:3, :3].T + T_wc[:3, 3]
    rotations = look_rotation(normals @ T_wc[:3, :3].T, rng)
    rotations *= rng.uniform(0.7, 1.4, (n, 1))  # unnormalized quaternions are allowed
    opacity = rng.uniform(0.2, 0.99, n)
    flags = np.where(rng.uniform(size=n) < 0.15, TRANSPARENT, 0)
    params = {
        "means": means, "rotations": rotations, "log_scales": np.log(rng.uniform(*scales, (n, 2))),
        "opacity_logits": np.log(opacity / (1 - opacity)), "colors": rng.uniform(0, 1, (n, 3)), "flags": flags,
    }
    background = rng.uniform(0, 1, 3)
    params["sh_rest"] = rng.normal(0.0, 0.2, (n, 3, 3))  # view-dependent colours of a glossy scene
    return params, K, T_wc, background
