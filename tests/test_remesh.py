"""Local isotropic remeshing: each operation alone and the whole loop, on meshes of known geometry.

The truth is independent of the code under test: validity, Euler characteristic and boundary loops
are recomputed here from the face list; planes and spheres give the surface analytically; the
attributes are a linear function of position, which every correct interpolation on a flat triangle
reproduces exactly.
"""

import numpy as np
import pytest
from scipy.spatial import Delaunay

from warpgs.errors import DataError
from warpgs.meshing.remesh import SeamRemesher, remesh

L = 0.1  # target edge length, metres
RADIUS = 1.0


def linear_field(p):
    """A per-vertex attribute (k = 2) linear in position: what barycentric interpolation keeps exact."""
    return np.stack([0.5 + 2.0 * p[:, 0] - p[:, 1], 1.0 + p[:, 2] + 0.3 * p[:, 1]], axis=1)


def grid(xs, ys, union_jack=False):
    """Planar grid at z = 0, counter-clockwise seen from +z. union_jack alternates the diagonals,
    which gives interior valences 8 and 4 instead of 6."""
    x, y = np.meshgrid(xs, ys, indexing="xy")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    nx = len(xs)
    faces = []
    for j in range(len(ys) - 1):
        for i in range(nx - 1):
            a, b, c, d = j * nx + i, j * nx + i + 1, (j + 1) * nx + i, (j + 1) * nx + i + 1
            if union_jack and (i + j) % 2:
                faces += [[a, b, c], [b, d, c]]
            else:
                faces += [[a, b, d], [a, d, c]]
    return vertices, np.array(faces, dtype=np.int32)


def uneven_grid():
    """10 x 13 vertices; columns 0.25 and 0.3 apart (long edges) and 0.02 and 0.03 apart (short)."""
    xs = np.cumsum([0, 0.1, 0.1, 0.25, 0.02, 0.1, 0.1, 0.3, 0.1, 0.03, 0.1, 0.1, 0.1])
    return grid(xs, np.arange(10) * 0.1)


def sphere_patch(count=220, seed=3):
    """Delaunay triangulation of random points on the cap z > 0.78 of the unit sphere, rimmed by
    evenly spaced points (no slivers on the hull): irregular valences and edge lengths, outward winding."""
    rng = np.random.default_rng(seed)
    r = 0.57 * np.sqrt(rng.random(count))
    angle = rng.random(count) * 2 * np.pi
    rim = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    r, angle = np.concatenate([r, np.full(len(rim), 0.62)]), np.concatenate([angle, rim])
    xy = np.stack([r * np.cos(angle), r * np.sin(angle)], axis=1)
    faces = Delaunay(xy).simplices.astype(np.int32)
    d1, d2 = xy[faces[:, 1]] - xy[faces[:, 0]], xy[faces[:, 2]] - xy[faces[:, 0]]
    clockwise = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0] < 0
    faces[clockwise] = faces[clockwise][:, [0, 2, 1]]
    vertices = np.concatenate([xy, np.sqrt(RADIUS**2 - (xy**2).sum(axis=1))[:, None]], axis=1)
    return vertices, faces


def edges_of(faces):
    return np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)


def boundary_edges(faces):
    e, counts = np.unique(np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0, return_counts=True)
    return e[counts == 1]


def boundary_loops(faces):
    """Number of closed boundary loops (each boundary vertex must have exactly two boundary edges)."""
    e = boundary_edges(faces)
    ids, degree = np.unique(e, return_counts=True)
    assert np.all(degree == 2), "a boundary vertex is not on exactly one boundary loop"
    parent = {int(v): int(v) for v in ids}

    def root(v):
        while parent[v] != v:
            v = parent[v]
        return v

    for a, b in e:
        parent[root(int(a))] = root(int(b))
    return len({root(int(v)) for v in ids})


def euler_characteristic(faces):
    return len(np.unique(faces)) - len(edges_of(faces)) + len(faces)


def assert_valid(vertices, faces):
    """No degenerate or duplicate faces, every edge in at most two faces with opposite directions
    (a consistent orientation), no unreferenced vertex."""
    assert faces.dtype == np.int32 and faces.min() >= 0 and faces.max() < len(vertices)
    assert np.all((faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0]))
    assert len(np.unique(np.sort(faces, axis=1), axis=0)) == len(faces), "duplicate faces"
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    assert len(np.unique(directed, axis=0)) == len(directed), "inconsistent orientation or edge in > 2 faces"
    area = 0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                         vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1)
    assert area.min() > 1e-6 * L**2, "degenerate face"
    assert len(np.unique(faces)) == len(vertices), "unreferenced vertex"


def min_angle(vertices, faces):
    """Smallest interior angle of any face, radians."""
    p = vertices[faces]
    angles = []
    for k in range(3):
        u, w = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        cos = np.einsum("ij,ij->i", u, w) / (np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1))
        angles.append(np.arccos(np.clip(cos, -1, 1)))
    return float(np.min(angles))


def face_normals(vertices, faces):
    return np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])


def region_edge_lengths(vertices, faces, region):
    e = edges_of(faces)
    e = e[region[e].any(axis=1)]
    return np.linalg.norm(vertices[e[:, 1]] - vertices[e[:, 0]], axis=1)


def in_range(lengths, target):
    """Fraction of the lengths within [0.5, 1.5] times the target."""
    return float(np.mean((lengths >= 0.5 * target) & (lengths <= 1.5 * target)))


def free_interior(faces, free):
    """The free vertices that are not on the boundary."""
    return free & ~np.isin(np.arange(len(free)), boundary_edges(faces))


def valence_deviation(faces, vertex_count, mask):
    """Mean squared deviation of the valences of the masked vertices from 6 (4 on the boundary)."""
    e = edges_of(faces)
    valence = np.bincount(e.reshape(-1), minlength=vertex_count)
    target = np.full(vertex_count, 6)
    target[np.unique(boundary_edges(faces))] = 4
    return float(np.mean((valence - target)[mask] ** 2))


def canonical(faces):
    """Each face rotated so its smallest id comes first: keeps the winding, forgets the start."""
    shift = np.argmin(faces, axis=1)
    return np.stack([faces[np.arange(len(faces)), (shift + k) % 3] for k in range(3)], axis=1)


def assert_locked_kept(vertices, faces, region, result):
    """Locked vertices keep their exact positions; the all-locked faces come out unchanged, in order."""
    locked = np.flatnonzero(~region)
    new = result.vertex_map[locked]
    assert np.all(new >= 0)
    np.testing.assert_array_equal(result.vertices[new], vertices[locked])
    assert not result.region[new].any()
    locked_faces = faces[(~region)[faces].all(axis=1)]
    out_locked = result.faces[(~result.region)[result.faces].all(axis=1)]
    np.testing.assert_array_equal(canonical(out_locked), canonical(result.vertex_map[locked_faces]))


# -- each operation on its own ---------------------------------------------------------------------


def test_split_shortens_long_edges_and_interpolates(device):
    vertices, faces = uneven_grid()
    region = vertices[:, 0] < 1.0  # the right part (with the short 0.03 column) stays locked
    attributes = {"field": linear_field(vertices)}
    remesher = SeamRemesher(vertices, faces, region=region, target_length=L, attributes=attributes, device=device)
    splits = remesher.split_long_edges()
    result = remesher.result()

    assert splits > 0 and splits == len(result.vertices) - len(vertices)
    assert_valid(result.vertices, result.faces)
    assert region_edge_lengths(result.vertices, result.faces, result.region).max() <= 1.5 * L + 1e-9
    assert np.all(face_normals(result.vertices, result.faces)[:, 2] > 0)
    assert np.all(result.vertices[:, 2] == 0)
    # Every midpoint carries the mean of its edge's ends: on a linear field that is the field itself.
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-12)
    np.testing.assert_array_equal(result.vertex_map, np.arange(len(vertices)))
    assert euler_characteristic(result.faces) == 1 and boundary_loops(result.faces) == 1
    assert_locked_kept(vertices, faces, region, result)
    # Longest-edge bisection keeps at least half the smallest angle (Rivara).
    assert min_angle(result.vertices, result.faces) >= 0.5 * min_angle(vertices, faces) - 1e-9


def test_split_stops_at_a_long_locked_edge(device):
    """Free faces on a locked 0.6 m edge: once the locked edge is the longest of its face nothing
    there is split, instead of bisecting the free edges toward it without end (which would squeeze
    the new vertices together: the angle bound catches that)."""
    vertices, faces = grid(np.array([0.0, 0.6]), np.arange(7) * 0.1)
    region = vertices[:, 1] > 0.05
    remesher = SeamRemesher(vertices, faces, region=region, target_length=L, device=device)
    splits = remesher.split_long_edges()
    result = remesher.result()
    assert splits > 0
    assert_valid(result.vertices, result.faces)
    assert_locked_kept(vertices, faces, region, result)
    assert min_angle(result.vertices, result.faces) >= 0.5 * min_angle(vertices, faces) - 1e-9
    lengths = region_edge_lengths(result.vertices, result.faces, result.region)
    assert np.mean(lengths <= 1.5 * L) > 0.9


def test_collapse_removes_short_edges_and_keeps_the_disc(device):
    # Columns 0.02 and 0.03 apart between columns 0.08 apart: every short edge can go without
    # making an edge longer than 1.5 L.
    vertices, faces = grid(np.cumsum([0, 0.1, 0.08, 0.02, 0.08, 0.1, 0.1, 0.08, 0.03, 0.07, 0.1]), np.arange(10) * 0.1)
    region = np.ones(len(vertices), dtype=bool)
    region[vertices[:, 1] > 0.75] = False  # the top row stays locked
    attributes = {"field": linear_field(vertices)}
    remesher = SeamRemesher(vertices, faces, region=region, target_length=L, attributes=attributes, device=device)
    short_before = (region_edge_lengths(vertices, faces, region) < 0.5 * L).sum()
    collapses = remesher.collapse_short_edges()
    result = remesher.result()

    assert short_before > 0 and collapses > 0 and collapses == len(vertices) - len(result.vertices)
    assert_valid(result.vertices, result.faces)
    assert (region_edge_lengths(result.vertices, result.faces, result.region) < 0.5 * L).sum() == 0
    # No collapse makes an edge longer than 1.5 L: the long ones are the input's own, untouched.
    e = edges_of(result.faces)
    long_out = e[np.linalg.norm(result.vertices[e[:, 1]] - result.vertices[e[:, 0]], axis=1) > 1.5 * L]
    e = edges_of(faces)
    long_in = e[np.linalg.norm(vertices[e[:, 1]] - vertices[e[:, 0]], axis=1) > 1.5 * L]
    assert {tuple(x) for x in long_out} <= {tuple(sorted(x)) for x in result.vertex_map[long_in]}
    assert np.all(face_normals(result.vertices, result.faces)[:, 2] > 0)
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-12)
    assert euler_characteristic(result.faces) == 1 and boundary_loops(result.faces) == 1
    assert_locked_kept(vertices, faces, region, result)


def test_flips_equalize_valences_without_moving_anything(device):
    vertices, faces = grid(np.arange(9) * L, np.arange(9) * L, union_jack=True)
    region = np.ones(len(vertices), dtype=bool)
    remesher = SeamRemesher(vertices, faces, region=region, target_length=L, device=device)
    flips = remesher.equalize_valences()
    result = remesher.result()

    assert flips > 0
    assert_valid(result.vertices, result.faces)
    np.testing.assert_array_equal(result.vertices, vertices)
    assert len(result.faces) == len(faces)
    everything = np.ones(len(vertices), dtype=bool)
    before = valence_deviation(faces, len(vertices), everything)
    after = valence_deviation(result.faces, len(vertices), everything)
    assert after < 0.5 * before
    # Boundary edges are never flipped, no face folds over.
    np.testing.assert_array_equal(boundary_edges(result.faces), boundary_edges(faces))
    assert np.all(face_normals(result.vertices, result.faces)[:, 2] > 0)


def test_flips_respect_locked_faces(device):
    vertices, faces = grid(np.arange(9) * L, np.arange(9) * L, union_jack=True)
    region = vertices[:, 0] > 0.35
    remesher = SeamRemesher(vertices, faces, region=region, target_length=L, device=device)
    assert remesher.equalize_valences() > 0
    result = remesher.result()
    assert_valid(result.vertices, result.faces)
    assert_locked_kept(vertices, faces, region, result)


def test_tangential_smoothing_keeps_plane_boundary_and_topology(device):
    vertices, faces = grid(np.arange(11) * L, np.arange(11) * L)
    rng = np.random.default_rng(0)
    boundary = np.zeros(len(vertices), dtype=bool)
    boundary[np.unique(boundary_edges(faces))] = True
    jittered = vertices.copy()
    jittered[~boundary, :2] += rng.uniform(-0.3 * L, 0.3 * L, size=(int((~boundary).sum()), 2))
    region = jittered[:, 0] < 0.75
    attributes = {"field": linear_field(jittered)}
    remesher = SeamRemesher(jittered, faces, region=region, target_length=L, attributes=attributes, device=device)
    remesher.smooth_tangential()
    result = remesher.result()

    np.testing.assert_array_equal(result.faces, faces)
    assert np.all(result.vertices[:, 2] == 0)
    np.testing.assert_array_equal(result.vertices[boundary], jittered[boundary])
    assert_locked_kept(jittered, faces, region, result)
    moved = region & ~boundary
    assert np.all(np.linalg.norm(result.vertices[moved] - jittered[moved], axis=1) > 0)
    # Half-way to the neighbour centroid evens out the lengths.
    assert (region_edge_lengths(result.vertices, faces, region).std()
            < 0.8 * region_edge_lengths(jittered, faces, region).std())
    assert np.all(face_normals(result.vertices, faces)[:, 2] > 0)
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-5)


def test_tangential_smoothing_stays_on_the_sphere(device):
    vertices, faces = sphere_patch()
    region = np.linalg.norm(vertices[:, :2], axis=1) < 0.5
    remesher = SeamRemesher(vertices, faces, region=region, attributes={"field": linear_field(vertices)}, device=device)
    remesher.smooth_tangential()
    result = remesher.result()

    np.testing.assert_array_equal(result.faces, faces)
    moved = np.linalg.norm(result.vertices - vertices, axis=1)
    assert moved[region].max() > 0.1 * remesher.target_length and moved[~region].max() == 0
    # Back on the input surface: within the chord sag of its longest edges (L^2 / 8R, L < 0.25).
    assert np.abs(np.linalg.norm(result.vertices, axis=1) - RADIUS).max() < 0.25**2 / 8
    assert np.all(np.einsum("ij,ij->i", face_normals(result.vertices, faces), result.vertices[faces[:, 0]]) > 0)
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-5)


# -- the whole loop ----------------------------------------------------------------------------------


def test_remesh_plane_seam(device):
    vertices, faces = uneven_grid()
    region = (vertices[:, 0] > 0.15) & (vertices[:, 0] < 1.3)
    result = remesh(vertices, faces, region=region, target_length=L, attributes={"field": linear_field(vertices)},
                    device=device)

    assert_valid(result.vertices, result.faces)
    assert min(result.counts.values()) > 0
    lengths = region_edge_lengths(result.vertices, result.faces, result.region)
    assert in_range(lengths, L) > 0.95 and in_range(region_edge_lengths(vertices, faces, region), L) < 0.85
    assert np.all(result.vertices[:, 2] == 0)
    assert np.all(face_normals(result.vertices, result.faces)[:, 2] > 0)
    assert euler_characteristic(result.faces) == 1 and boundary_loops(result.faces) == 1
    assert_locked_kept(vertices, faces, region, result)
    # Locked vertices come first in the input here, so they keep their ids.
    first_free = np.argmax(region)
    np.testing.assert_array_equal(result.vertex_map[:first_free], np.arange(first_free))
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-5)


def test_remesh_irregular_sphere_patch(device):
    vertices, faces = sphere_patch()
    region = np.linalg.norm(vertices[:, :2], axis=1) < 0.5
    result = remesh(vertices, faces, region=region, attributes={"field": linear_field(vertices)}, device=device)

    assert_valid(result.vertices, result.faces)
    assert euler_characteristic(result.faces) == 1 and boundary_loops(result.faces) == 1
    target = region_edge_lengths(vertices, faces, region).mean()
    lengths = region_edge_lengths(result.vertices, result.faces, result.region)
    assert in_range(lengths, target) > 0.95 and in_range(region_edge_lengths(vertices, faces, region), target) < 0.8
    before = valence_deviation(faces, len(vertices), free_interior(faces, region))
    after = valence_deviation(result.faces, len(result.vertices), free_interior(result.faces, result.region))
    assert after < 0.5 * before
    assert np.abs(np.linalg.norm(result.vertices, axis=1) - RADIUS).max() < 0.25**2 / 8
    normals = face_normals(result.vertices, result.faces)
    assert np.all(np.einsum("ij,ij->i", normals, result.vertices[result.faces[:, 0]]) > 0)
    assert_locked_kept(vertices, faces, region, result)
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-5)


def test_remesh_free_boundary_keeps_one_loop(device):
    """All vertices free, boundary included: the boundary may lose and gain vertices but stays one
    loop on the original outline."""
    vertices, faces = uneven_grid()
    result = remesh(vertices, faces, region=np.ones(len(vertices), dtype=bool), target_length=L, device=device)
    assert_valid(result.vertices, result.faces)
    assert euler_characteristic(result.faces) == 1 and boundary_loops(result.faces) == 1
    outline = np.unique(boundary_edges(result.faces))
    x, y = result.vertices[outline, 0], result.vertices[outline, 1]
    on_outline = np.isclose(x, 0) | np.isclose(x, vertices[:, 0].max()) | np.isclose(y, 0) | np.isclose(y, 0.9)
    assert np.all(on_outline)
    lengths = region_edge_lengths(result.vertices, result.faces, result.region)
    assert in_range(lengths, L) > 0.95


def test_remesh_annulus_keeps_both_boundary_loops(device):
    """A plane with a square hole (Euler characteristic 0, two boundary loops), every vertex free."""
    xs = np.cumsum([0, 0.1, 0.25, 0.02, 0.1, 0.1, 0.1, 0.3, 0.03, 0.1, 0.1])
    vertices, faces = grid(xs, xs)
    cell_centre = np.repeat(vertices[faces].reshape(-1, 6, 3).mean(axis=1), 2, axis=0)  # two faces a cell
    hole = np.all(np.abs(cell_centre[:, :2] - xs[-1] / 2) < 0.25, axis=1)
    used = np.unique(faces[~hole])
    renumber = np.zeros(len(vertices), dtype=np.int32)
    renumber[used] = np.arange(len(used))
    vertices, faces = vertices[used], renumber[faces[~hole]]
    assert euler_characteristic(faces) == 0 and boundary_loops(faces) == 2
    region = np.ones(len(vertices), dtype=bool)
    result = remesh(vertices, faces, region=region, target_length=L, attributes={"field": linear_field(vertices)},
                    device=device)
    assert_valid(result.vertices, result.faces)
    assert euler_characteristic(result.faces) == 0 and boundary_loops(result.faces) == 2
    assert np.all(face_normals(result.vertices, result.faces)[:, 2] > 0)
    lengths = region_edge_lengths(result.vertices, result.faces, result.region)
    assert in_range(lengths, L) > 0.95
    np.testing.assert_allclose(result.attributes["field"], linear_field(result.vertices), atol=1e-5)


def test_empty_region_changes_nothing(device):
    vertices, faces = uneven_grid()
    result = remesh(vertices, faces, region=np.zeros(len(vertices), dtype=bool), device=device)
    np.testing.assert_array_equal(result.vertices, vertices)
    np.testing.assert_array_equal(result.faces, faces)
    assert sum(result.counts.values()) == 0


def test_float32_input_keeps_dtype_and_locked_ids_through_vertex_map(device):
    """Free vertices numbered before locked ones: a collapse shifts the locked ids, vertex_map says where."""
    vertices, faces = grid(np.cumsum([0, 0.1, 0.08, 0.02, 0.08, 0.1]), np.arange(6) * 0.1)
    vertices = vertices.astype(np.float32)
    region = vertices[:, 1] < 0.25
    result = remesh(vertices, faces, region=region, target_length=L, iterations=1, device=device)
    assert result.vertices.dtype == np.float32 and result.counts["collapses"] > 0
    assert_valid(result.vertices, result.faces)
    assert_locked_kept(vertices, faces, region, result)
    assert np.all(result.vertex_map[~region] < np.flatnonzero(~region))


def test_no_faces_gives_the_input_back(device):
    vertices = np.zeros((3, 3))
    result = remesh(vertices, np.zeros((0, 3), dtype=np.int32), region=np.ones(3, dtype=bool), device=device)
    assert len(result.faces) == 0 and sum(result.counts.values()) == 0


@pytest.mark.parametrize("case", ["inconsistent winding", "edge in three faces", "region shape", "index range",
                                  "bad target"])
def test_bad_input_raises_data_error(case):
    vertices, faces = grid(np.arange(3) * L, np.arange(3) * L)
    region = np.ones(len(vertices), dtype=bool)
    kwargs = {}
    if case == "inconsistent winding":
        faces = faces.copy()
        faces[0] = faces[0, [0, 2, 1]]
    elif case == "edge in three faces":
        a, b = faces[0, 0], faces[0, 1]  # a boundary edge of face 0; add two more faces on it
        vertices = np.concatenate([vertices, [[0.05, -0.05, 0.1], [0.05, -0.05, -0.1]]])
        region = np.ones(len(vertices), dtype=bool)
        faces = np.concatenate([faces, [[b, a, 9], [b, a, 10]]]).astype(np.int32)
    elif case == "region shape":
        region = region[:-1]
    elif case == "index range":
        faces = faces.copy()
        faces[0, 0] = len(vertices)
    else:
        kwargs["target_length"] = -1.0
    with pytest.raises(DataError):
        remesh(vertices, faces, region=region, device="cpu", **kwargs)
