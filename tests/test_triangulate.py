"""Geometric set (eq. 8) and fast Gaussian triangulation, measured against analytic surfaces."""

import numpy as np
import pytest
import warp as wp

import surfaces as S
from warpgs.config import MeshingConfig
from warpgs.meshing.triangulate import Triangulator, TriangulationOptions, geometric_set, triangulate

SURFACES = {"plane": lambda: S.plane(noise=0.0005), "sphere": S.sphere, "cylinder": S.cylinder,
            "box_corner": S.box_corner}


def run(surface, device, **options):
    tri = Triangulator(device, TriangulationOptions(**options))
    res = tri.run(wp.array(surface.positions, dtype=wp.vec3, device=device),
                  wp.array(surface.normals, dtype=wp.vec3, device=device),
                  wp.array(np.random.default_rng(0).uniform(0, 1, surface.positions.shape).astype(np.float32),
                           dtype=wp.vec3, device=device))
    return tri, res


def test_geometric_set_matches_eq8(device):
    rng = np.random.default_rng(1)
    opacity = rng.uniform(0.5, 1.0, 500).astype(np.float32)
    residual = rng.uniform(-0.003, 0.003, 500).astype(np.float32)
    residual[:5] = np.nan
    mask = geometric_set(wp.array(opacity, device=device), wp.array(residual, device=device), MeshingConfig())
    expected = (opacity > 0.9) & (np.abs(residual) < 0.001)
    np.testing.assert_array_equal(mask.numpy().astype(bool), expected)
    loose = geometric_set(wp.array(opacity, device=device), wp.array(residual, device=device), tau=0.01)
    assert loose.numpy().sum() > mask.numpy().sum()


@pytest.mark.parametrize("name", list(SURFACES))
def test_mesh_is_manifold_oriented_and_on_the_surface(device, name):
    surface = SURFACES[name]()
    tri, res = run(surface, device)
    v, f, n, c = res.numpy()
    assert len(f) > 1.5 * len(v)
    assert S.non_manifold_edge_count(f) == 0
    assert S.inconsistent_edge_count(f) == 0
    assert S.duplicate_face_count(f) == 0
    assert tri.diagnostics()["undecided"] == 0
    # Counter-clockwise seen from the normal side.
    assert np.all((S.face_normals(v, f) * surface.normals[f].sum(1)).sum(1) > 0)
    # Within 2 mm of the analytic surface (vertices and face centroids).
    assert surface.distance(v).max() < 0.002
    assert surface.distance(v[f].mean(1)).max() < 0.002
    # No hole: points on the surface are close to the mesh, boundary edges only at the patch border.
    h = surface.spacing
    samples = surface.samples(300, 2 * h, np.random.default_rng(2))
    assert S.distance_to_mesh(samples, v, f, 3 * h).max() < h
    border = S.boundary_edges(f)
    assert np.all(surface.border_distance(v[border].mean(1)) < 2.5 * h)
    # Colours and normals travel with the vertices.
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)


def test_sphere_is_closed(device):
    _, res = run(S.sphere(), device)
    v, f, _, _ = res.numpy()
    assert len(S.boundary_edges(f)) == 0
    assert len(f) == 2 * len(v) - 4  # Euler: a closed genus-0 triangulation


def test_plane_is_covered_exactly_once(device):
    """Every interior point of the plane lies in exactly one triangle: no holes, no overlaps."""
    surface = S.plane(jitter=0.35, seed=4)
    _, res = run(surface, device)
    v, f, _, _ = res.numpy()
    p = surface.samples(2000, 2 * surface.spacing, np.random.default_rng(3))[:, :2]
    a, b, c = (v[f[:, i], :2] for i in range(3))

    def side(x, y, q):
        return (y[None, :, 0] - x[None, :, 0]) * (q[:, None, 1] - x[None, :, 1]) - \
               (y[None, :, 1] - x[None, :, 1]) * (q[:, None, 0] - x[None, :, 0])

    inside = (side(a, b, p) >= 0) & (side(b, c, p) >= 0) & (side(c, a, p) >= 0)
    np.testing.assert_array_equal(inside.sum(1), 1)


def test_refinement_reduces_noise(device):
    surface = S.plane(noise=0.001, seed=5)
    _, res = run(surface, device)
    v = res.vertices.numpy()
    interior = surface.border_distance(surface.positions) > 3 * surface.spacing
    assert np.abs(v[interior, 2]).mean() < 0.7 * np.abs(surface.positions[interior, 2]).mean()
    # Refinement moves along the normal only: the tangential sampling is untouched.
    np.testing.assert_allclose(v[:, :2], surface.positions[:, :2], atol=1e-6)


@pytest.mark.parametrize("name", ["plane", "box_corner"])
def test_noisy_normals_are_filtered_before_the_fans(device, name):
    """Normals tilted at random by 17 deg (median; depth noise does this to surfels on far walls) fail the
    fans' consistency test between many neighbours: the bilateral filter averages them first, and keeps the
    corner's three faces apart."""
    surface = SURFACES[name]()
    rng = np.random.default_rng(7)
    tilted = surface.normals + 0.3 * rng.standard_normal(surface.normals.shape)
    tilted -= 0.3 * (tilted * surface.normals).sum(1, keepdims=True) * surface.normals  # no length bias along n
    tilted = (tilted / np.linalg.norm(tilted, axis=1, keepdims=True)).astype(np.float32)
    noisy = S.Surface(surface.positions, tilted, surface.spacing, surface.distance, surface.border_distance,
                      surface.samples)
    _, res = run(noisy, device)
    v, f, _, _ = res.numpy()
    _, unfiltered = run(noisy, device, normal_filter_passes=0)
    assert len(unfiltered.faces.numpy()) < 0.8 * len(f)
    assert S.non_manifold_edge_count(f) == 0
    assert surface.distance(v[f].mean(1)).max() < 0.3 * surface.spacing  # refinement follows the tilts a little
    h = surface.spacing
    samples = surface.samples(300, 2 * h, np.random.default_rng(2))
    assert S.distance_to_mesh(samples, v, f, 3 * h).max() < h


def test_mask_duplicates_and_normal_consistency(device):
    surface = S.plane(size=0.2)
    pos = np.concatenate([surface.positions, surface.positions[:50]])
    nrm = np.concatenate([surface.normals, surface.normals[:50]])
    mask = np.ones(len(pos), np.int32)
    mask[100:120] = 0
    res = triangulate(wp.array(pos, dtype=wp.vec3, device=device), wp.array(nrm, dtype=wp.vec3, device=device),
                      mask=mask, device=device)
    f = res.faces.numpy()
    assert not np.isin(f, np.arange(100, 120)).any()
    assert not np.isin(f, np.arange(len(surface.positions), len(pos))).any()  # duplicates dropped
    assert S.non_manifold_edge_count(f) == 0
    # Flipped normals on one half: no face joins surfels whose normals disagree.
    flipped = surface.normals.copy()
    flipped[surface.positions[:, 0] > 0.1] *= -1
    _, res = run(S.Surface(surface.positions, flipped, surface.spacing,
                           surface.distance, surface.border_distance, surface.samples), device)
    f = res.faces.numpy()
    dots = (flipped[f[:, 0]] * flipped[f[:, 1]]).sum(1)
    assert len(f) > 0 and np.all(dots > 0.9)


def test_bad_options_raise():
    with pytest.raises(ValueError, match="min_votes"):
        TriangulationOptions(min_votes=4).check()
    with pytest.raises(ValueError, match="max_angle"):
        TriangulationOptions(min_angle_deg=50, max_angle_deg=40).check()
    with pytest.raises(ValueError, match="normal_filter_passes"):
        TriangulationOptions(normal_filter_passes=-1).check()
    assert TriangulationOptions.from_config(MeshingConfig(normal_filter_passes=0)).normal_filter_passes == 0
