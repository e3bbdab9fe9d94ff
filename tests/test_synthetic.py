"""The procedural scenes (warpgs.scenes) and their frame source (warpgs.sources.synthetic)."""

import numpy as np
import pytest

from warpgs.config import Intrinsics, SourceConfig, builtin_scene_path, load_config
from warpgs.errors import ConfigError
from warpgs.scenes import get_scene, scene_names
from warpgs.scenes.primitives import Box, Cylinder, Rect, Sphere
from warpgs.sources import open_source
from warpgs.sources import synthetic
from warpgs.sources.synthetic import SceneRenderer, SyntheticSource, depth_noise_sigma, kinect_depth_noise

SMALL = Intrinsics(width=64, height=48, fx=52.0, fy=52.0, cx=31.5, cy=23.5)  # the default field of view


def _source(device, **kw):
    return SyntheticSource(SourceConfig(type="synthetic", intrinsics=SMALL, **kw), device=device)


def _mesh_samples(scene, n, seed=0):
    """n points drawn uniformly by area on the scene mesh, with the face each lies on."""
    rng = np.random.default_rng(seed)
    area = scene.face_areas
    face = rng.choice(len(area), n, p=area / area.sum())
    bary = rng.dirichlet([1.0, 1.0, 1.0], n)
    return np.einsum("ij,ijk->ik", bary, scene.vertices[scene.faces[face]]), face


def test_every_scene_ships_a_scene_file():
    assert scene_names() == ["random", "room", "studio"]
    for name in scene_names():
        cfg = load_config(builtin_scene_path(name))
        assert (cfg.source.type, cfg.source.scene) == ("synthetic", name)


@pytest.mark.parametrize("name", ["room", "studio"])
def test_mesh_lies_on_the_analytic_surfaces(name):
    scene = get_scene(name)
    assert scene.vertices.dtype == np.float64 and scene.faces.dtype == np.int32
    assert scene.faces.min() >= 0 and scene.faces.max() < len(scene.vertices)
    # Vertices sit on their primitive; every point of every triangle is within the 0.5 mm chordal error.
    points, face = _mesh_samples(scene, 20000)
    prim = scene.face_primitive[face]
    for pid in np.unique(prim):
        at = prim == pid
        assert scene.primitives[pid].distance(points[at]).max() < 5e-4
        verts = np.unique(scene.faces[scene.face_primitive == pid])
        assert scene.primitives[pid].distance(scene.vertices[verts]).max() < 1e-9


@pytest.mark.parametrize("name", ["room", "studio"])
def test_normals_face_the_free_space(name):
    scene = get_scene(name)
    tri = scene.vertices[scene.faces]
    centroid = tri.mean(axis=1)
    wound = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    room_centre = scene.vertices.min(0) / 2 + scene.vertices.max(0) / 2
    for pid, prim in enumerate(scene.primitives):
        at = scene.face_primitive == pid
        if isinstance(prim, Rect):  # the room's floor, walls and ceiling face the room's centre
            towards_free_space = room_centre - centroid[at]
        else:  # solids face away from a point inside them
            interior = {Box: lambda p: p.center, Sphere: lambda p: p.center,
                        Cylinder: lambda p: p.base + p.axis * p.height / 2}[type(prim)](prim)
            towards_free_space = centroid[at] - np.asarray(interior)
        assert np.all(np.sum(wound[at] * towards_free_space, axis=1) > 0), \
            f"primitive {pid} ({type(prim).__name__}) is wound inside out"
    # The stored vertex normals agree with the winding.
    mean_vn = scene.vertex_normals[scene.faces].sum(axis=1)
    assert np.all(np.sum(mean_vn * wound, axis=1) > 0)


@pytest.mark.parametrize("name", ["room", "studio"])
def test_trajectory_is_smooth_keeps_its_distance_and_revisits_the_start(name):
    scene = get_scene(name)
    traj = scene.trajectory
    poses = traj.poses()
    assert poses.shape == (len(traj), 4, 4) and 60 <= len(traj) <= 100
    R = poses[:, :3, :3]
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert scene.distance(poses[:, :3, 3]).min() >= 0.5
    step_angle = np.degrees(np.arccos(np.clip((np.einsum("nji,nji->n", R[:-1], R[1:]) - 1) / 2, -1, 1)))
    assert step_angle.max() < 15 and np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() < 0.15
    assert len(traj) > traj.period
    np.testing.assert_allclose(traj.pose(traj.period), traj.pose(0), atol=1e-12)


def test_trajectory_sees_most_of_the_room(device):
    # Fraction of the mesh area seen by at least one frame: a point counts as seen when it projects
    # into a frame and the rendered depth there agrees with its own depth. Measured: 90% here
    # (64x48, every 2nd frame), 91% at the default 160x120 with every frame.
    src = _source(device, stride=2)
    points, _ = _mesh_samples(src.scene, 20000)
    seen = np.zeros(len(points), dtype=bool)
    for frame in src:
        T_cw = np.linalg.inv(frame.T_wc)
        p = points @ T_cw[:3, :3].T + T_cw[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.round(frame.K[0, 0] * p[:, 0] / z + frame.K[0, 2]).astype(int)
            v = np.round(frame.K[1, 1] * p[:, 1] / z + frame.K[1, 2]).astype(int)
        inside = (z > 0.1) & (u >= 0) & (u < frame.width) & (v >= 0) & (v < frame.height)
        depth = np.zeros(len(points))
        depth[inside] = frame.depth[v[inside], u[inside]]
        seen |= inside & (np.abs(depth - z) < 0.01 + 0.01 * z)
    assert seen.mean() > 0.85


def test_frames_validate(device):
    src = _source(device, max_frames=3)
    frames = list(src)
    assert len(frames) == len(src) == 3
    for i, frame in enumerate(frames):
        assert frame.index == i and frame.timestamp == pytest.approx(i / 30.0)
        assert frame.rgb.shape == (48, 64, 3) and frame.rgb.dtype == np.float32
        assert frame.depth.shape == (48, 64) and frame.depth.dtype == np.float32
        assert 0.0 <= frame.rgb.min() and frame.rgb.max() <= 1.0 and frame.rgb.std() > 0.05
        assert np.all(frame.depth > 0.3)  # a closed room, the camera keeps its distance
        np.testing.assert_array_equal(frame.K, [[52.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
        np.testing.assert_allclose(frame.T_wc, src.scene.trajectory.pose(i))
    assert not np.array_equal(frames[0].rgb, frames[1].rgb)  # frames do not share a buffer
    vertices, faces = src.ground_truth_mesh()
    assert vertices.shape[1] == 3 and faces.dtype == np.int32


def test_max_frames_and_stride_follow_the_lapping_trajectory(device):
    src = _source(device, max_frames=120, stride=2)
    assert len(src) == 120
    assert src._count() == 240
    default = _source(device)
    assert len(default) == len(default.scene.trajectory) == 90


@pytest.mark.parametrize("stride", [1, 3])
def test_the_held_out_view_lies_halfway_from_the_frame_before(device, stride):
    """Beside frame 6 the held-out view is the render of the trajectory's pose at 6 - stride / 2: its camera
    between frames 6 - stride and 6 (the midpoint of their centres to within the path's curvature), its image
    neither frame's. Beside the first frame there is none."""
    src = _source(device, stride=stride)
    title, view = src.held_out_view(6)
    assert title == f"held-out view (frame position {6 - stride / 2:g})"
    np.testing.assert_array_equal(view.T_wc, src.scene.trajectory.pose(6 - stride / 2))
    a, b = (src._load(i) for i in (6 - stride, 6))
    midpoint = 0.5 * (a.T_wc[:3, 3] + b.T_wc[:3, 3])
    assert np.linalg.norm(view.T_wc[:3, 3] - midpoint) < 0.1 * np.linalg.norm(b.T_wc[:3, 3] - a.T_wc[:3, 3])
    np.testing.assert_array_equal(view.rgb, src.renderer.render(view.T_wc).rgb)
    assert not np.array_equal(view.rgb, a.rgb) and not np.array_equal(view.rgb, b.rgb)
    assert src.held_out_view(0) is None


def test_opened_through_the_source_registry(device):
    src = open_source(SourceConfig(type="synthetic", scene="studio", intrinsics=SMALL, max_frames=1), device=device)
    assert isinstance(src, SyntheticSource) and src.scene.name == "studio"
    assert len(list(src)) == 1


def test_unknown_scene_is_a_config_error():
    with pytest.raises(ConfigError, match="source.scene.*expected one of random, room, studio"):
        SyntheticSource(SourceConfig(type="synthetic", scene="attic"))


def test_same_seed_same_frames(device):
    def frames(seed):
        return list(_source(device, max_frames=2, depth_noise=True, seed=seed))

    a, b, c = frames(7), frames(7), frames(8)
    for fa, fb in zip(a, b):
        np.testing.assert_array_equal(fa.depth, fb.depth)
        np.testing.assert_array_equal(fa.rgb, fb.rgb)
    assert not np.array_equal(a[0].depth, c[0].depth)
    assert not np.array_equal(a[0].rgb, c[0].rgb)  # the seed also picks the texture noise


def test_noise_model_statistics():
    rng = np.random.default_rng(0)
    for z in (0.8, 2.0, 3.5):
        depth = np.full((200, 200), z, dtype=np.float32)
        noisy = kinect_depth_noise(depth, np.ones_like(depth), rng)
        assert np.all(noisy > 0)  # no edges, no grazing: nothing dropped
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        assert np.std(noisy - depth) == pytest.approx(sigma, rel=0.03)
        assert abs(np.mean(noisy - depth)) < 4 * sigma / 200
    depth = np.full((100, 100), 2.0, dtype=np.float32)
    assert np.all(kinect_depth_noise(depth, np.full_like(depth, 0.03), rng) == 0)  # grazing: all dropped
    half = kinect_depth_noise(depth, np.full_like(depth, 0.15), rng)
    assert (half == 0).mean() == pytest.approx(0.5, abs=0.03)
    step = depth.copy()
    step[:, 50:] = 3.0  # a depth edge between columns 49 and 50
    dropped = kinect_depth_noise(step, np.ones_like(step), rng) == 0
    assert dropped[:, 49:51].mean() == pytest.approx(0.6, abs=0.06) and not dropped[:, :48].any()


def test_noisy_frames_follow_the_model(device):
    clean = next(iter(_source(device, max_frames=1)))
    noisy = next(iter(_source(device, max_frames=1, depth_noise=True, seed=3)))
    kept = noisy.depth > 0
    assert 0.8 < kept.mean() < 1.0
    residual = (noisy.depth - clean.depth)[kept] / depth_noise_sigma(clean.depth[kept])
    assert np.std(residual) == pytest.approx(1.0, abs=0.1)


def test_colour_does_not_depend_on_the_view(device):
    # Surface points seen by two cameras get the same colour: render view A, project its hit points
    # into view B, and compare where B sees the same point (depth agrees). Fine images keep the
    # bilinear lookup error small.
    scene = get_scene("room")
    intr = Intrinsics(width=320, height=240, fx=260.0, fy=260.0, cx=159.5, cy=119.5)
    renderer = SceneRenderer(scene, intr, device)
    T_a, T_b = scene.trajectory.pose(10), scene.trajectory.pose(12)
    a, b = renderer.render(T_a), renderer.render(T_b)
    K = renderer.K
    v, u = np.mgrid[0:240, 0:320]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1) * a.depth[..., None]
    world = rays.reshape(-1, 3) @ T_a[:3, :3].T + T_a[:3, 3]
    T_bw = np.linalg.inv(T_b)
    p = world @ T_bw[:3, :3].T + T_bw[:3, 3]
    x, y = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
    inside = (x >= 0) & (x < 319) & (y >= 0) & (y < 239)
    x0, y0 = np.floor(x[inside]).astype(int), np.floor(y[inside]).astype(int)
    fx, fy = (x[inside] - x0)[:, None], (y[inside] - y0)[:, None]

    def bilinear(img):
        return ((1 - fx) * (1 - fy) * img[y0, x0] + fx * (1 - fy) * img[y0, x0 + 1]
                + (1 - fx) * fy * img[y0 + 1, x0] + fx * fy * img[y0 + 1, x0 + 1])

    visible = np.abs(bilinear(b.depth[..., None])[:, 0] - p[inside, 2]) < 0.005
    assert visible.mean() > 0.3
    diff = np.abs(bilinear(b.rgb) - a.rgb.reshape(-1, 3)[inside])[visible]
    assert np.median(diff) < 0.002 and np.mean(diff) < 0.01


@pytest.mark.parametrize("name", ["room", "studio"])
def test_every_surface_is_textured(name, device):
    # The mapper's colour loss needs signal: the albedo varies across every primitive.
    scene = get_scene(name)
    renderer = SceneRenderer(scene, SMALL, device)
    points, face = _mesh_samples(scene, 20000)
    normals = scene.vertex_normals[scene.faces[face]].mean(axis=1)
    prim = scene.face_primitive[face]
    albedo = renderer.albedo(points, normals / np.linalg.norm(normals, axis=1, keepdims=True), prim)
    assert albedo.min() >= 0 and albedo.max() <= 1
    for pid in np.unique(prim):
        if (prim == pid).sum() > 50:
            assert albedo[prim == pid].std(axis=0).max() > 0.02, f"primitive {pid} is nearly a flat colour"


def test_colour_is_albedo_times_lambert_shading(device):
    scene = get_scene("room")
    renderer = SceneRenderer(scene, SMALL, device, supersample=1)
    T_wc = scene.trajectory.pose(5)
    view = renderer.render(T_wc)
    hits = renderer.raycaster.cast(renderer.K, T_wc)
    planar = np.isin(view.primitive, [i for i, p in enumerate(scene.primitives) if isinstance(p, (Rect, Box))])
    points, normals = hits.point.numpy()[planar], view.normal[planar]
    albedo = renderer.albedo(points, normals, view.primitive[planar])
    shade = (synthetic.AMBIENT + synthetic.KEY * np.maximum(normals @ synthetic.KEY_LIGHT, 0)
             + synthetic.FILL * np.maximum(normals @ synthetic.FILL_LIGHT, 0))
    np.testing.assert_allclose(view.rgb[planar], np.clip(albedo * shade[:, None], 0, 1), atol=1e-5)


def test_supersampled_colour_is_the_pixel_area_mean(device):
    """Colour averages 3x3 rays over each pixel (a camera integrates over its pixels); depth is the centre ray's."""
    scene = get_scene("room")
    T_wc = scene.trajectory.pose(12)
    view = SceneRenderer(scene, SMALL, device, supersample=3).render(T_wc)
    fine_camera = type(SMALL)(width=3 * SMALL.width, height=3 * SMALL.height, fx=3 * SMALL.fx, fy=3 * SMALL.fy,
                              cx=3 * (SMALL.cx + 0.5) - 0.5, cy=3 * (SMALL.cy + 0.5) - 0.5)
    fine = SceneRenderer(scene, fine_camera, device, supersample=1).render(T_wc)
    block_mean = fine.rgb.reshape(SMALL.height, 3, SMALL.width, 3, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(view.rgb, block_mean, atol=1e-5)
    np.testing.assert_array_equal(view.depth, fine.depth[1::3, 1::3])
    centre = SceneRenderer(scene, SMALL, device, supersample=1).render(T_wc)
    np.testing.assert_allclose(view.depth, centre.depth, atol=1e-5)


def test_primitive_and_incidence_are_those_of_the_centre_ray(device):
    """Each pixel's primitive is its hit face's, and cos_incidence the |cosine| between the face normal and the
    ray through the pixel's centre, computed here from the intrinsics and the pose in float64."""
    scene = get_scene("studio")
    renderer = SceneRenderer(scene, SMALL, device)
    T_wc = scene.trajectory.pose(40)
    view = renderer.render(T_wc)
    face = SceneRenderer(scene, SMALL, device, supersample=1).raycaster.cast(renderer.K, T_wc).face.numpy()
    np.testing.assert_array_equal(view.primitive, np.where(face >= 0, scene.face_primitive[np.maximum(face, 0)], -1))
    u, v = np.meshgrid(np.arange(SMALL.width), np.arange(SMALL.height))
    rays = np.stack([(u - SMALL.cx) / SMALL.fx, (v - SMALL.cy) / SMALL.fy, np.ones(u.shape)], -1)
    rays_world = rays / np.linalg.norm(rays, axis=-1, keepdims=True) @ T_wc[:3, :3].T
    np.testing.assert_allclose(view.cos_incidence, np.abs(np.sum(view.normal * rays_world, axis=-1)), atol=1e-6)
    assert (view.primitive >= 0).all() and view.cos_incidence.min() < 0.5 < view.cos_incidence.max()


def test_a_view_rendered_in_bands_of_rows_is_the_whole_view(device, monkeypatch):
    """Bands of 7 rows (the last one shorter) cast the same rays as one band of the whole image."""
    scene = get_scene("studio")
    T_wc = scene.trajectory.pose(30)
    whole = SceneRenderer(scene, SMALL, device).render(T_wc)
    monkeypatch.setattr(synthetic, "BAND_FINE_PIXELS", 9 * SMALL.width * 7)
    renderer = SceneRenderer(scene, SMALL, device)
    assert renderer.band_rows == 7 and SMALL.height % 7 != 0
    banded = renderer.render(T_wc)
    for name in ("rgb", "depth", "normal", "primitive", "cos_incidence"):
        np.testing.assert_array_equal(getattr(banded, name), getattr(whole, name), err_msg=name)
    assert (whole.depth > 0).mean() > 0.9
