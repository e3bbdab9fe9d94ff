"""Two runs of the same frames, compared. The CPU's runs are bit-identical. CUDA's differ from run to run: its float
atomics add the gradients in no fixed order, and Adam's normalised steps make a rounding difference in a near-zero
gradient a whole step (up to 0.17 mm on the tiny scene, docs/results/h100/cuda_tests.txt). Carried on, such a
difference can tip a local choice: a surfel added or not, the other diagonal of a quad, a few faces in another order
(docs/GPU.md). A race between streams would misplace far more than CUDA_UNSHARED of the map."""

import numpy as np
from scipy.spatial import cKDTree

# metres; unit normals; RGB in [0, 1]: how far a CUDA run's point, normal and colour may be from the other run's
CUDA_TOLERANCES = (1e-3, 1e-3, 1e-3)
# share of one CUDA run's points (surfels, vertices, faces) the other run may lack
CUDA_UNSHARED = 0.01


def same_count(a: int, b: int, device: str) -> bool:
    return a == b if device == "cpu" else abs(a - b) <= CUDA_UNSHARED * max(a, b)


def assert_same_points(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...], device: str) -> None:
    """a and b: points (N, 3) followed by per-point arrays (normals, colours, in CUDA_TOLERANCES' order). On the
    CPU all equal; on CUDA nearly all points of each run have one of the other's within the tolerances."""
    if device == "cpu":
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(x, y)
        return
    for (points, *values), (others, *other_values) in ((a, b), (b, a)):
        gap, nearest = cKDTree(others).query(points)
        matched = gap <= CUDA_TOLERANCES[0]
        for value, other, tolerance in zip(values, other_values, CUDA_TOLERANCES[1:]):
            difference = np.abs(value - other[nearest]).reshape(len(points), -1)
            matched &= np.all(difference <= tolerance, axis=1)
        assert matched.mean() >= 1 - CUDA_UNSHARED, f"{np.count_nonzero(~matched)} of {len(points)} points unmatched"


def assert_same_mesh(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...], device: str) -> None:
    """a and b: vertices, faces and per-vertex arrays (normals, colours). On the CPU all equal; on CUDA nearly all
    vertices and face centres of each mesh near one of the other's."""
    (vertices_a, faces_a, *per_vertex_a), (vertices_b, faces_b, *per_vertex_b) = a, b
    if device == "cpu":
        np.testing.assert_array_equal(faces_a, faces_b)
    assert_same_points((vertices_a, *per_vertex_a), (vertices_b, *per_vertex_b), device)
    assert_same_points((vertices_a[faces_a].mean(axis=1),), (vertices_b[faces_b].mean(axis=1),), device)
