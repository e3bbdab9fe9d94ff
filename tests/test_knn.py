"""hash-grid k-NN and radius queries against a brute-force NumPy reference."""

import numpy as np
import pytest
import warp as wp

from warpgs.points.knn import knn, knn_distance_stats


def brute_knn(points, queries, k, radius, exclude_self):
    """Reference: full distance matrix, ties by index, -1 / inf beyond radius."""
    d = np.linalg.norm(queries[:, None, :].astype(np.float64) - points[None, :, :], axis=2)
    if exclude_self:
        np.fill_diagonal(d, np.inf)
    d[d > radius] = np.inf
    order = np.lexsort((np.broadcast_to(np.arange(len(points)), d.shape), d), axis=1)[:, :k]
    dist = np.take_along_axis(d, order, axis=1)
    idx = np.where(np.isfinite(dist), order, -1)
    return idx, dist


def point_sets():
    rng = np.random.default_rng(3)
    uniform = rng.uniform(-1.0, 1.0, (600, 3))
    clusters = np.concatenate([c + 0.01 * rng.standard_normal((150, 3)) for c in rng.uniform(-1, 1, (4, 3))])
    dup = rng.uniform(0.0, 0.2, (200, 3))
    dup = np.concatenate([dup, dup[:60], dup[:20]])  # exact duplicates, some three times
    return {"uniform": uniform, "clustered": clusters, "duplicates": dup}


@pytest.mark.parametrize("name", ["uniform", "clustered", "duplicates"])
@pytest.mark.parametrize("k", [1, 4, 16])
def test_knn_self_matches_brute_force(device, name, k):
    pts = point_sets()[name].astype(np.float32)
    radius = 0.3
    idx, dist = knn(wp.array(pts, dtype=wp.vec3, device=device), k=k, radius=radius)
    ref_idx, ref_dist = brute_knn(pts, pts, k, radius, exclude_self=True)
    dist = dist.numpy()
    np.testing.assert_allclose(np.where(np.isfinite(dist), dist, -1), np.where(np.isfinite(ref_dist), ref_dist, -1),
                               rtol=1e-5, atol=1e-6)
    # Indices may differ only between neighbours at equal float32 distance (duplicates of one point).
    idx = idx.numpy()
    same = idx == ref_idx
    assert np.all(same | np.isclose(dist, ref_dist, atol=1e-7))
    assert same.mean() > 0.98


def test_knn_separate_queries_and_missing(device):
    rng = np.random.default_rng(5)
    pts = rng.uniform(0, 1, (400, 3)).astype(np.float32)
    queries = np.concatenate([rng.uniform(0, 1, (50, 3)), [[5.0, 5.0, 5.0]]]).astype(np.float32)
    idx, dist = knn(wp.array(pts, dtype=wp.vec3, device=device), wp.array(queries, dtype=wp.vec3, device=device),
                    k=8, radius=0.15)
    ref_idx, ref_dist = brute_knn(pts, queries, 8, 0.15, exclude_self=False)
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    assert np.all(idx.numpy()[-1] == -1) and np.all(np.isinf(dist.numpy()[-1]))


def test_distance_stats(device):
    rng = np.random.default_rng(9)
    pts = rng.uniform(0, 1, (300, 3)).astype(np.float32)
    _, dist = knn(wp.array(pts, dtype=wp.vec3, device=device), k=4, radius=0.5)
    mean, largest = knn_distance_stats(dist)
    _, ref = brute_knn(pts, pts, 4, 0.5, exclude_self=True)
    np.testing.assert_allclose(mean.numpy(), ref.mean(1), rtol=1e-5)
    np.testing.assert_allclose(largest.numpy(), ref.max(1), rtol=1e-5)


def test_bad_arguments_raise_clear_errors(device):
    pts = wp.zeros(10, dtype=wp.vec3, device=device)
    with pytest.raises(ValueError, match="k must be"):
        knn(pts, k=0, radius=1.0)
    with pytest.raises(ValueError, match="radius"):
        knn(pts, k=2, radius=-1.0)
    with pytest.raises(ValueError, match="shape"):
        knn(np.zeros((4, 2)), k=2, radius=1.0)


def test_widest_query_matches_brute_force(device):
    """Sparse points, so that searches grow to the full radius: at half the grid's extent a query box spans
    17 cells of a 16-cell grid, where two of them alias one grid cell. Rows still hold each neighbour once,
    as brute force finds them (the kernel relies on the query visiting each grid cell once)."""
    rng = np.random.default_rng(11)
    pts = rng.uniform(0.0, 1.6, (300, 3)).astype(np.float32)  # 300 points: a 16^3 grid
    cell = 0.05
    radius = 0.5 * cell * 16
    idx, dist = knn(wp.array(pts, dtype=wp.vec3, device=device), k=16, radius=radius, start_radius=cell)
    ref_idx, ref_dist = brute_knn(pts, pts, 16, radius, exclude_self=True)
    assert (ref_idx >= 0).sum(1).mean() < 16  # most rows are not full: their search reached the radius
    np.testing.assert_array_equal(idx.numpy(), ref_idx)
    np.testing.assert_allclose(dist.numpy(), ref_dist, rtol=1e-5)
