"""A thin pipe seen by the built-in scenes' camera: at this pixel spacing its surface turns by more between
neighbouring pixels than the mesher's normal consistency joins. The map must sample it along its arc, finely
enough in angle for the triangulation, and on it, yet not round off a corner."""

import numpy as np

from warpgs.config import config_from_dict
from warpgs.eval.evaluate import distance_to_mesh
from warpgs.mapping.mapper import Mapper
from warpgs.meshing.triangulate import TriangulationOptions, triangulate
from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources.frame import Frame, intrinsics_matrix

W, H, FOCAL = 160, 120, 130.0
RADIUS, DISTANCE = 0.04, 3.0  # a pipe along the camera's x axis, 3 m in front of it
K = intrinsics_matrix(FOCAL, FOCAL, (W - 1) / 2, (H - 1) / 2)


def _pipe_frame() -> Frame:
    """Depth of the pipe (axis along x through (0, 0, DISTANCE)), 0 where a ray misses it."""
    v = (np.arange(H, dtype=np.float64)[:, None] - K[1, 2]) / FOCAL * np.ones((1, W))
    a = v * v + 1.0
    disc = DISTANCE**2 - a * (DISTANCE**2 - RADIUS**2)
    depth = np.where(disc > 0, (DISTANCE - np.sqrt(np.maximum(disc, 0))) / a, 0.0)
    return Frame(0, 0.0, np.full((H, W, 3), 0.5, np.float32), depth.astype(np.float32), K, np.eye(4))


def _config(**mapping):
    return config_from_dict({"source": {"type": "synthetic"}, "mapping": mapping})


def _radial(points):
    """Unit vectors from the pipe's axis to the points (its outward normals there)."""
    r = points * [0.0, 1.0, 1.0] - [0.0, 0.0, DISTANCE]
    return r / np.linalg.norm(r, axis=1, keepdims=True)


def _front_samples(count=3000, seed=0):
    """Points of the pipe's side that faces the camera at under 60 deg, away from the image's left and right
    borders."""
    rng = np.random.default_rng(seed)
    angle = rng.uniform(-np.pi / 3, np.pi / 3, count)
    x = rng.uniform(-0.8, 0.8, count) * DISTANCE * (W / 2 - 3) / FOCAL
    return np.stack([x, RADIUS * np.sin(angle), DISTANCE - RADIUS * np.cos(angle)], axis=1)


def _new_surfels(device, iterations=0):
    frame = _pipe_frame()
    cfg = _config(iterations=iterations)
    mapper = Mapper(cfg, W, H, device=device)
    mapper.step(frame, PointCloudBuilder(W, H, device=device).build(frame))
    return cfg, mapper.surfels


def test_the_case_turns_beyond_the_normal_consistency():
    spacing = DISTANCE / FOCAL  # a pixel's footprint on the pipe's front
    assert np.cos(spacing / RADIUS) < _config().meshing.normal_consistency


def test_new_surfels_lie_on_the_arc_with_its_normals(device):
    _, surfels = _new_surfels(device)
    cloud = surfels.to_cloud()
    means, normals = cloud.positions, cloud.normals()
    radial = _radial(means)
    off_surface = np.abs(np.linalg.norm(means[:, 1:] - [0.0, DISTANCE], axis=1) - RADIUS)
    # the pixels beside the silhouette see the pipe at 60 deg, and their normals are chords to one neighbour
    front = -radial[:, 2] > np.cos(np.radians(30))
    assert off_surface[front].max() < 1.5e-3 and off_surface.max() < 3e-3
    cosine = np.einsum("ij,ij->i", normals[front], radial[front])
    assert np.degrees(np.arccos(np.clip(cosine, -1, 1))).max() < 5.0
    # consecutive samples around the pipe's front turn by less than the mesher's normal consistency angle
    angle = np.degrees(np.arctan2(radial[:, 1], -radial[:, 2]))
    angle = np.sort(np.unique(np.round(angle[np.abs(angle) < 45], 1)))
    assert np.diff(angle).max() < np.degrees(np.arccos(_config().meshing.normal_consistency))


def test_the_mesh_of_a_thin_pipe_covers_its_front(device):
    cfg, surfels = _new_surfels(device)
    cloud = surfels.to_cloud()
    options = TriangulationOptions.from_config(cfg.meshing, max_radius=cfg.meshing.max_edge)
    vertices, faces, _, _ = triangulate(cloud.positions, cloud.normals(), device=device, options=options).numpy()
    distance = distance_to_mesh(_front_samples(), vertices, faces, device=device)
    assert np.mean(distance < 0.005) > 0.95


def test_no_arc_samples_round_a_corner(device):
    """Two walls meeting in a right-angled corner 3 m away: their normals turn by more than an arc may, and every
    new surfel lies on one of the walls (none cut across the corner)."""
    n_left, n_right = np.array([1.0, 0.0, -1.0]) / np.sqrt(2), np.array([-1.0, 0.0, -1.0]) / np.sqrt(2)
    u = (np.arange(W, dtype=np.float64)[None, :] - K[0, 2]) / FOCAL * np.ones((H, 1))
    v = (np.arange(H, dtype=np.float64)[:, None] - K[1, 2]) / FOCAL * np.ones((1, W))
    rays = np.stack([u, v, np.ones_like(u)], axis=-1)
    offset = -DISTANCE / np.sqrt(2)  # both walls pass through (0, 0, DISTANCE)
    depth = np.minimum(offset / (rays @ n_left), offset / (rays @ n_right))
    frame = Frame(0, 0.0, np.full((H, W, 3), 0.5, np.float32), depth.astype(np.float32), K, np.eye(4))
    mapper = Mapper(_config(iterations=0), W, H, device=device)
    mapper.step(frame, PointCloudBuilder(W, H, device=device).build(frame))
    means = mapper.surfels.to_cloud().positions
    off_wall = np.minimum(np.abs(means @ n_left - offset), np.abs(means @ n_right - offset))
    assert len(means) > W * H / 2 and off_wall.max() < 1e-3
