"""A floor seen from 1 m above it by a camera looking level: its far rows are seen at grazing angles, where
one pixel spans more of the floor than the mesher joins (the footprint along the floor grows as depth^2 /
(focal x height)). The map must still sample it densely enough for the triangulation, on the floor."""

import numpy as np
import pytest
from scipy.spatial import cKDTree

from warpgs.config import config_from_dict
from warpgs.eval.evaluate import distance_to_mesh
from warpgs.kernels import additions as additions_kernels
from warpgs.mapping.mapper import Mapper
from warpgs.meshing.triangulate import TriangulationOptions, triangulate
from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources.frame import Frame, intrinsics_matrix

W, H, FOCAL = 160, 120, 130.0  # the built-in scenes' camera
HEIGHT = 1.0  # metres from the camera down to the floor (camera y points down)
NEAR, FAR = 3.0, 5.0  # floor depths checked: the footprint along the floor is 7 to 19 cm there


def _floor_frame() -> Frame:
    K = intrinsics_matrix(FOCAL, FOCAL, (W - 1) / 2, (H - 1) / 2)
    rows = np.arange(H, dtype=np.float64)[:, None] - K[1, 2]
    depth = np.where(rows > 0, HEIGHT * FOCAL / np.maximum(rows, 1e-9), 0.0) * np.ones((1, W))
    return Frame(0, 0.0, np.full((H, W, 3), 0.5, np.float32), depth.astype(np.float32), K, np.eye(4))


def _config(**mapping):
    return config_from_dict({"source": {"type": "synthetic"}, "mapping": mapping})


def _floor_samples(count=4000, seed=0) -> np.ndarray:
    """Points of the floor between NEAR and FAR, away from the image's left and right borders."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(NEAR, FAR, count)
    x = rng.uniform(-1.0, 1.0, count) * z * (W / 2 - 3) / FOCAL
    return np.stack([x, np.full(count, HEIGHT), z], axis=1)


def _map(cfg, device, frames=1):
    frame = _floor_frame()
    mapper = Mapper(cfg, W, H, device=device)
    points = PointCloudBuilder(W, H, device=device)
    for _ in range(frames):
        mapper.step(frame, points.build(frame))
    return mapper


def test_the_case_is_grazing():
    """At FAR the pixel footprint along the floor is wider than any triangle edge the mesher makes."""
    assert FAR**2 / (FOCAL * HEIGHT) > _config().meshing.max_edge


def test_new_surfels_sample_a_grazing_floor_at_the_surfel_spacing(device):
    cfg = _config(iterations=0)
    spacing = cfg.resolved_surfel_spacing()
    assert spacing <= cfg.meshing.max_edge / 2
    mapper = _map(cfg, device)
    means = mapper.surfels.means.numpy()[: mapper.surfels.count]
    assert np.abs(means[:, 1] - HEIGHT).max() < 1e-3  # on the floor
    # every floor point has a centre within half the diagonal of a spacing x spacing grid cell
    gap, _ = cKDTree(means[:, [0, 2]]).query(_floor_samples()[:, [0, 2]])
    assert gap.max() < spacing / np.sqrt(2)


@pytest.mark.parametrize("width, focal, per_candidate", [(640, 4 * FOCAL, 2), (W, FOCAL, 1)])
def test_grazing_rows_are_sampled_down_to_the_pixels(device, width, focal, per_candidate):
    """Between 2.35 and 2.45 m the floor's candidates (blocks of pixels spanning add_spacing across it) lie about
    depth / height = 2.35 to 2.45 times as far apart along the floor as across it, within the surfel spacing: at
    640x480 each candidate's footprint takes two samples along the floor (its block holds 3 rows of pixels),
    which brings the rows within ANISOTROPY times the spacing along them; at 160x120 a candidate is one pixel,
    and a row of pixels is not split (no sub-pixel surfels for this)."""
    height = width * 3 // 4
    K = intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    rows = np.arange(height, dtype=np.float64)[:, None] - K[1, 2]
    depth = np.where(rows > 0, HEIGHT * focal / np.maximum(rows, 1e-9), 0.0) * np.ones((1, width))
    frame = Frame(0, 0.0, np.full((height, width, 3), 0.5, np.float32), depth.astype(np.float32), K, np.eye(4))
    cfg = _config(iterations=0)
    near, far = 2.35, 2.45
    assert far / HEIGHT / additions_kernels.ANISOTROPY <= 2 and near / HEIGHT / additions_kernels.ANISOTROPY > 1
    block = max(1, round(cfg.mapping.add_spacing * focal / near))
    assert block >= per_candidate
    # the spacing alone splits nothing (the step to the next candidate beyond is 5 % longer at most)
    assert 1.05 * block * far**2 / (focal * HEIGHT) < cfg.resolved_surfel_spacing()
    mapper = Mapper(cfg, width, height, device=device)
    mapper.step(frame, PointCloudBuilder(width, height, device=device).build(frame))
    kind = mapper._kind.numpy().reshape(height, width)
    counts = mapper._additions.numpy().reshape(height, width)
    centre = np.abs(np.arange(width) - K[0, 2]) < width / 4  # away from the borders, where steps turn sideways
    band = (kind == additions_kernels.ADD_OPAQUE) & (depth > near) & (depth < far) & centre[None, :]
    assert band.sum() > 20
    np.testing.assert_array_equal(counts[band], per_candidate)


def test_no_sub_pixel_surfels_hang_between_parallel_planes(device):
    """A floor whose far part is a platform 5 cm higher: the step between the two is under the depth-edge
    threshold at these depths, and the normals agree, yet every new surfel lies on one of the two planes."""
    K = intrinsics_matrix(FOCAL, FOCAL, (W - 1) / 2, (H - 1) / 2)
    rows = np.arange(H, dtype=np.float64)[:, None] - K[1, 2]
    low = HEIGHT * FOCAL / np.maximum(rows, 1e-9)
    high = (HEIGHT - 0.05) * FOCAL / np.maximum(rows, 1e-9)
    depth = np.where(rows > 0, np.where(high > 4.0, high, low), 0.0) * np.ones((1, W))
    frame = Frame(0, 0.0, np.full((H, W, 3), 0.5, np.float32), depth.astype(np.float32), K, np.eye(4))
    mapper = Mapper(_config(iterations=0), W, H, device=device)
    mapper.step(frame, PointCloudBuilder(W, H, device=device).build(frame))
    y = mapper.surfels.means.numpy()[: mapper.surfels.count, 1]
    assert np.minimum(np.abs(y - HEIGHT), np.abs(y - (HEIGHT - 0.05))).max() < 1e-3


def test_the_mesh_of_a_grazing_floor_has_no_holes(device):
    """After optimisation and pruning (two steps on the same view), the surfels triangulate into a mesh that
    covers the floor and lies on it."""
    cfg = _config(iterations=10)
    cloud = _map(cfg, device, frames=2).surfels.to_cloud()
    options = TriangulationOptions.from_config(cfg.meshing, max_radius=cfg.meshing.max_edge)
    vertices, faces, _, _ = triangulate(cloud.positions, cloud.normals(), device=device, options=options).numpy()
    used = vertices[np.unique(faces)]
    # 2 mm: the farthest vertex sits 0.5 mm off the floor on the CPU and 1.05 mm on an H200, whose atomics
    # sum the gradients in another order
    assert np.abs(used[:, 1] - HEIGHT).max() < 2e-3
    distance = distance_to_mesh(_floor_samples(), vertices, faces, device=device)
    assert np.mean(distance < 0.01) > 0.98
