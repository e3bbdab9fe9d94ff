"""Oriented points from depth against analytic planes: positions on the plane, normals equal to it."""

import numpy as np
import pytest

from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources.frame import Frame, intrinsics_matrix

W, H = 40, 30
K = intrinsics_matrix(35.0, 35.0, 19.5, 14.5)


def _rays():
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], axis=-1)


def _plane_depth(n, d):
    """Depth (camera z) of the plane n.x = d for every pixel ray (camera frame)."""
    rays = _rays()
    return (d / (rays @ n)).astype(np.float32)


def _pose(seed):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def _frame(depth, T):
    rgb = np.full((H, W, 3), 0.5, np.float32)
    return Frame(0, 0.0, rgb, depth, K, T)


def test_tilted_plane_points_and_normals(device):
    n_cam = np.array([0.3, -0.2, -1.0])
    n_cam /= np.linalg.norm(n_cam)
    depth = _plane_depth(n_cam, -2.0)
    T = _pose(1)
    pts = PointCloudBuilder(W, H, device=device).build(_frame(depth, T)).numpy()
    assert len(pts["points"]) >= (W - 2) * (H - 2)
    n_world, p0_world = T[:3, :3] @ n_cam, T[:3, :3] @ (n_cam * -2.0) + T[:3, 3]
    # Every point lies on the plane (float32 round-off only).
    assert np.abs((pts["points"] - p0_world) @ n_world).max() < 1e-4
    # Normals equal the plane normal, oriented towards the camera centre.
    to_cam = T[:3, 3] - pts["points"]
    sign = np.sign(np.einsum("ij,j->i", to_cam, n_world))
    expected = n_world[None] * sign[:, None]
    assert np.abs(pts["normals"] - expected).max() < 1e-3
    assert np.all(np.einsum("ij,ij->i", pts["normals"], to_cam) > 0)


def test_depth_step_keeps_each_side_normal(device):
    """A step between two fronto-parallel planes: no normal mixes the two surfaces."""
    depth = np.full((H, W), 1.0, np.float32)
    depth[:, W // 2:] = 2.0
    pts = PointCloudBuilder(W, H, device=device).build(_frame(depth, np.eye(4))).numpy()
    assert np.abs(pts["normals"] - [0.0, 0.0, -1.0]).max() < 1e-5
    columns = pts["pixel"] % W
    # Pixels on both sides of the step keep their points (one-sided differences), only the image border is lost.
    assert set(columns) >= {W // 2 - 1, W // 2}


def test_crease_keeps_each_side_normal(device):
    """Two walls meeting in a concave corner, seen from in front of it: the depth is continuous across the
    crease, yet every normal is that of its own wall, the pixels beside the crease included."""
    n_left, n_right = np.array([0.7, 0.0, -0.7]), np.array([-0.7, 0.0, -0.7])
    n_left, n_right = n_left / np.linalg.norm(n_left), n_right / np.linalg.norm(n_right)
    left, right = _plane_depth(n_left, -2.0), _plane_depth(n_right, -2.0)
    depth = np.minimum(left, right)  # the corner is the farther point: the visible wall is the nearer one
    pts = PointCloudBuilder(W, H, device=device).build(_frame(depth, np.eye(4))).numpy()
    on_left = left[pts["pixel"] // W, pts["pixel"] % W] <= right[pts["pixel"] // W, pts["pixel"] % W]
    expected = np.where(on_left[:, None], n_left, n_right)
    assert np.abs(pts["normals"] - expected).max() < 1e-3
    assert len(pts["points"]) >= (W - 2) * (H - 2)


def test_missing_depth_and_range_are_invalid(device):
    depth = np.full((H, W), 1.5, np.float32)
    depth[5:10, 5:10] = 0.0
    depth[20, 20] = 50.0
    builder = PointCloudBuilder(W, H, device=device, max_depth=10.0)
    out = builder.build(_frame(depth, np.eye(4)))
    valid = out.pixel_valid.numpy()
    assert valid[5:10, 5:10].sum() == 0 and valid[20, 20] == 0
    assert out.count == int(valid.sum())
    pixels = out.numpy()["pixel"]
    assert np.array_equal(np.sort(pixels), np.flatnonzero(valid.ravel()))


def test_size_mismatch_is_rejected(device):
    builder = PointCloudBuilder(W, H, device=device)
    with pytest.raises(ValueError, match="expects 40x30"):
        builder.build(_frame(np.ones((H, W + 1), np.float32), np.eye(4)))


def _cylinder_depth(radius, distance):
    """Depth of a vertical cylinder (axis along camera y through (0, 0, distance)) for every pixel ray, 0 where
    the ray misses it, and the true normal at each hit (towards the camera)."""
    rays = _rays()
    x = rays[..., 0]
    a = x * x + 1.0
    disc = distance ** 2 - a * (distance ** 2 - radius ** 2)
    t = np.where(disc > 0, (distance - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    hit = rays * t[..., None]
    normal = np.stack([hit[..., 0], np.zeros_like(t), hit[..., 2] - distance], axis=-1) / radius
    return t.astype(np.float32), normal


def test_curved_surface_normals_are_not_tilted_by_the_pixel_spacing(device):
    """On a cylinder each one-sided difference is a chord, tilted by half the turn between neighbouring pixels
    (3-4 deg here); where the surface bends alike on both sides the normal is the surface's."""
    depth, truth = _cylinder_depth(0.2, 1.0)
    pts = PointCloudBuilder(W, H, device=device).build(_frame(depth, np.eye(4))).numpy()
    v, u = pts["pixel"] // W, pts["pixel"] % W
    rays = _rays()[v, u]
    n_true = truth[v, u]
    facing = -np.einsum("ij,ij->i", n_true, rays / np.linalg.norm(rays, axis=1, keepdims=True))
    # two pixels on either side on the cylinder too, and away from its silhouette (where the depth steps exceed
    # the edge threshold and one side is all there is)
    on = depth > 0
    both_sides = np.zeros_like(on)
    both_sides[:, 2:-2] = on[:, :-4] & on[:, 4:]
    front = (facing > 0.5) & both_sides[v, u]
    assert front.sum() > 5 * H
    angle = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", pts["normals"][front], n_true[front]), -1, 1)))
    assert angle.max() < 1.0  # one-sided differences: 3.3 to 4.1 deg


def test_noisy_plane_normals_use_the_longer_chords(device):
    """Depth noise bends the two sides of a pixel as often opposite ways: there the normal spans four pixels
    or two, and its error shrinks with the chord (a fronto-parallel plane 2 m away, 3 mm of noise at 5.7 cm
    pixel spacing: 1.9 deg median error; one-sided differences everywhere give 3.7 deg, the central difference
    over one pixel on each side where both sides bend alike 2.6 deg)."""
    rng = np.random.default_rng(3)
    depth = (2.0 + rng.normal(0.0, 0.003, (H, W))).astype(np.float32)
    pts = PointCloudBuilder(W, H, device=device).build(_frame(depth, np.eye(4))).numpy()
    angle = np.degrees(np.arccos(np.clip(-pts["normals"][:, 2], -1, 1)))
    assert np.median(angle) < 2.2
