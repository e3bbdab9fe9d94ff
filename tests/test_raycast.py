"""Mesh ray casting (kernels/raycast.py through warpgs.sources.raycast) against analytic geometry."""

import numpy as np
import pytest
import warp as wp

from warpgs.scenes import get_scene
from warpgs.scenes.primitives import Box, Cylinder, Rect, Sphere
from warpgs.scenes.trajectory import look_along
from warpgs.sources.frame import intrinsics_matrix
from warpgs.sources.raycast import MeshRaycaster, render_depth

W, H = 64, 48
K = intrinsics_matrix(52.0, 52.0, 31.5, 23.5)  # the default camera's field of view at 64x48


def _unit_rays(K, T_wc, width, height):
    """World unit ray directions through the pixel centres (HxWx3) and the z of each unit camera ray."""
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)
    cam /= np.linalg.norm(cam, axis=-1, keepdims=True)
    return cam @ T_wc[:3, :3].T, cam[..., 2]


def _room_views():
    """Trajectory poses plus close looks at the room's ball, bin, lamp and sideboard."""
    scene = get_scene("room")
    poses = [scene.trajectory.pose(i) for i in (0, 23, 50, 71)]
    for eye, target in [((0.2, 0.0, 1.1), (1.25, 0.35, 0.25)), ((-0.3, 0.0, 1.3), (-1.3, 1.05, 0.35)),
                        ((-0.4, -0.2, 1.2), (-1.1, -1.0, 0.9)), ((0.3, 0.2, 1.4), (0.5, 1.2, 0.7))]:
        poses.append(look_along(eye, np.subtract(target, eye)))
    return scene, poses


def test_depth_matches_analytic_first_hit(device):
    scene, poses = _room_views()
    caster = MeshRaycaster((scene.vertices, scene.faces), W, H, device)
    errors = {Rect: [], Box: [], Sphere: [], Cylinder: []}
    compared = total = 0
    for T_wc in poses:
        hits = caster.cast(K, T_wc)
        depth, face, normal = hits.depth.numpy(), hits.face.numpy(), hits.normal.numpy()
        rays, z_per_t = _unit_rays(K, T_wc, W, H)
        t, prim = scene.first_hit(np.broadcast_to(T_wc[:3, 3], rays.shape).reshape(-1, 3), rays.reshape(-1, 3))
        t, prim = t.reshape(H, W), prim.reshape(H, W)
        assert np.all(face >= 0) and np.all(prim >= 0), "a closed room: every ray hits"
        # Every hit is on the front of a face: the camera is in free space and normals face it.
        assert np.all(np.sum(normal * rays, axis=-1) < 0)
        # Compare where mesh and analytic surfaces agree on the primitive (all but silhouette pixels).
        # Planar faces are exact at any incidence; the inscribed tessellation of curved ones is off by
        # up to its chordal error over the cosine of the incidence angle, so those skip grazing views.
        same = scene.face_primitive[face] == prim
        steep = np.abs(np.sum(normal * rays, axis=-1)) > 0.5
        planar = np.isin(prim, [i for i, p in enumerate(scene.primitives) if isinstance(p, (Rect, Box))])
        ok = same & (steep | planar)
        total += ok.size
        compared += ok.sum()
        err = np.abs(depth - t * z_per_t)
        for p in np.unique(prim[ok]):
            errors[type(scene.primitives[p])].append(err[ok & (prim == p)])
    assert compared / total > 0.9
    for kind, errs in errors.items():
        assert errs, f"no pixel saw a {kind.__name__}"
        err = np.concatenate(errs)
        limit = 1e-4 if kind in (Rect, Box) else 1e-3  # planes: float32 rounding only
        assert err.max() < limit, f"{kind.__name__}: max depth error {err.max():.2e} m over {err.size} pixels"


def test_hit_outputs_are_consistent(device):
    scene, poses = _room_views()
    caster = MeshRaycaster((scene.vertices, scene.faces), W, H, device)
    T_wc = poses[4]
    hits = caster.cast(K, T_wc)
    depth, face, normal = hits.depth.numpy(), hits.face.numpy(), hits.normal.numpy()
    bary, point = hits.bary.numpy(), hits.point.numpy()
    rays, z_per_t = _unit_rays(K, T_wc, W, H)
    # The hit point lies at the depth along the ray and at the barycentric point of the face.
    np.testing.assert_allclose(point, T_wc[:3, 3] + rays * (depth / z_per_t)[..., None], atol=1e-5)
    tri = scene.vertices[scene.faces[face]]  # H x W x 3 x 3
    from_bary = bary[..., :1] * tri[..., 0, :] + bary[..., 1:] * tri[..., 1, :] + (1 - bary.sum(-1, keepdims=True)) * tri[..., 2, :]
    np.testing.assert_allclose(from_bary, point, atol=1e-5)
    # The normal is the face's unit winding normal.
    wound = np.cross(tri[..., 1, :] - tri[..., 0, :], tri[..., 2, :] - tri[..., 0, :])
    np.testing.assert_allclose(normal, wound / np.linalg.norm(wound, axis=-1, keepdims=True), atol=1e-5)


def test_render_depth_of_a_quad_and_misses(device):
    # A 2 x 2 m square 3 m in front of a camera at the origin looking down +z: depth is exactly 3 on
    # the pixels whose rays pass inside it and 0 (no hit) elsewhere.
    vertices = np.array([[-1, -1, 3], [1, -1, 3], [1, 1, 3], [-1, 1, 3]], dtype=np.float64)
    faces = np.array([[0, 2, 1], [0, 3, 2]], dtype=np.int32)
    depth = render_depth((vertices, faces), K, np.eye(4), W, H, device)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    inside = (np.abs((u - K[0, 2]) / K[0, 0] * 3) < 1) & (np.abs((v - K[1, 2]) / K[1, 1] * 3) < 1)
    assert depth.shape == (H, W) and depth.dtype == np.float32
    assert inside.any() and (~inside).any()
    np.testing.assert_allclose(depth[inside], 3.0, atol=1e-6)
    assert np.all(depth[~inside] == 0)


def test_raycaster_takes_a_warp_mesh_and_its_device(device):
    vertices = np.array([[-1, -1, 2], [1, -1, 2], [0, 1, 2]], dtype=np.float32)
    mesh = wp.Mesh(points=wp.array(vertices, dtype=wp.vec3, device=device),
                   indices=wp.array(np.array([0, 1, 2], dtype=np.int32), dtype=wp.int32, device=device))
    caster = MeshRaycaster(mesh, W, H)
    assert caster.device == wp.get_device(device)
    assert caster.cast(K, np.eye(4)).depth.numpy()[H // 2, W // 2] == pytest.approx(2.0, abs=1e-6)


def test_bad_mesh_and_pose_raise():
    with pytest.raises(ValueError, match="at least one face"):
        MeshRaycaster((np.zeros((3, 3)), np.zeros((0, 3), dtype=np.int32)), W, H, "cpu")
    with pytest.raises(ValueError, match="faces index vertices"):
        MeshRaycaster((np.zeros((3, 3)), np.array([[0, 1, 3]])), W, H, "cpu")
    caster = MeshRaycaster((np.eye(3), np.array([[0, 1, 2]])), W, H, "cpu")
    with pytest.raises(ValueError, match="T_wc 4x4"):
        caster.cast(K, np.eye(3))


def test_kernels_compile_for_cuda(tmp_path):
    # CUDA-only compile errors show up on machines without a GPU too.
    from warpgs.kernels import raycast as raycast_kernels

    assert wp.compile_aot_module(raycast_kernels, arch=90, module_dir=str(tmp_path))
