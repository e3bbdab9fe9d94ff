"""The boundary margin (warpgs.meshing.margin) on meshes built by hand, so the expected strip is known exactly."""

import numpy as np
import pytest
import trimesh

from conftest import DEVICES
from warpgs.meshing.margin import with_boundary_margin


def grid(n: int, h: float, to_world=lambda u, v: np.stack([u, v, np.zeros_like(u)], axis=1)):
    """An n x n vertex grid of spacing h (two counter-clockwise triangles per cell, seen from +z in the grid's
    own frame), mapped by to_world; normals from trimesh, colours a ramp."""
    u, v = np.meshgrid(np.arange(n) * h, np.arange(n) * h, indexing="xy")
    vertices = to_world(u.ravel(), v.ravel()).astype(np.float32)
    i = np.arange(n - 1)
    c = (i[None, :] + n * i[:, None]).ravel()
    faces = np.concatenate([np.stack([c, c + 1, c + n + 1], 1), np.stack([c, c + n + 1, c + n], 1)]).astype(np.int32)
    normals = trimesh.Trimesh(vertices, faces, process=False).vertex_normals.astype(np.float32)
    colors = np.linspace(0, 1, 3 * len(vertices), dtype=np.float32).reshape(-1, 3)
    return vertices, faces, normals, colors


def directed_edges(faces: np.ndarray) -> np.ndarray:
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


@pytest.mark.parametrize("device", DEVICES)
def test_an_open_square_grows_by_half_a_spacing_as_one_manifold_oriented_mesh(device):
    n, h = 9, 0.02
    square = grid(n, h)
    vertices, faces, normals, colors = with_boundary_margin(*square, 0.5, device=device)
    # the input comes first, unchanged; one copy per boundary vertex, two triangles per open edge
    assert np.array_equal(vertices[: n * n], square[0]) and np.array_equal(faces[: len(square[1])], square[1])
    boundary = 4 * (n - 1)
    assert len(vertices) == n * n + boundary and len(faces) == len(square[1]) + 2 * boundary
    lo, hi = vertices.min(axis=0), vertices.max(axis=0)
    np.testing.assert_allclose(lo[:2], -0.5 * h, atol=1e-6)
    np.testing.assert_allclose(hi[:2], (n - 1) * h + 0.5 * h, atol=1e-6)
    assert np.all(vertices[:, 2] == 0)  # in the tangent plane
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    # each directed edge once (manifold, consistently oriented), every face facing +z like the input's
    assert len(np.unique(directed_edges(faces), axis=0)) == 3 * len(faces)
    assert np.all(mesh.face_normals[:, 2] > 0.99)
    # the strip is the ring between the square and the one half a spacing out, corners cut diagonally:
    # each side: n - 3 quads h x h/2, and at both ends one reaching to the corner's copy (-d, -d), d = h/2 / sqrt 2,
    # of area h^2/4 + 3 h d / 4 (shoelace)
    d = 0.5 * h / np.sqrt(2)
    assert mesh.area == pytest.approx(((n - 1) * h) ** 2 + 4 * ((n - 3) * h * h / 2 + 2 * (h * h / 4 + 0.75 * h * d)))
    # copies take their vertex's normal and colour
    copies = np.arange(n * n, len(vertices))
    nearest = np.argmin(np.linalg.norm(vertices[copies, None] - square[0][None], axis=2), axis=1)
    np.testing.assert_array_equal(colors[copies], square[3][nearest])
    np.testing.assert_array_equal(normals[copies], square[2][nearest])


@pytest.mark.parametrize("device", DEVICES)
def test_nothing_to_add_to_a_closed_mesh_or_with_no_margin(device):
    box = trimesh.creation.box()
    closed = (box.vertices.astype(np.float32), box.faces.astype(np.int32), box.vertex_normals.astype(np.float32),
              np.zeros((len(box.vertices), 3), np.float32))
    for mesh, margin in ((closed, 0.5), (grid(4, 0.1), 0.0)):
        out = with_boundary_margin(*mesh, margin, device=device)
        assert all(a is b for a, b in zip(out, mesh))


@pytest.mark.parametrize("device", DEVICES)
def test_where_two_boundaries_touch_each_open_edge_gets_its_own_copies(device):
    """Two squares sharing one corner vertex: a pinch vertex with four open edges. The strips stay manifold."""
    a_vertices, a_faces, a_normals, a_colors = grid(3, 0.1)
    b_vertices = a_vertices + np.float32([0.2, 0.2, 0])
    shared = 8  # a's corner (0.2, 0.2) is b's corner 0
    b_map = np.concatenate([[shared], np.arange(1, 9) + 9 - 1])
    vertices = np.concatenate([a_vertices, b_vertices[1:]])
    faces = np.concatenate([a_faces, b_map[a_faces]]).astype(np.int32)
    normals = np.tile(np.float32([0, 0, 1]), (len(vertices), 1))
    colors = np.zeros_like(vertices)
    out_v, out_f, _, _ = with_boundary_margin(vertices, faces, normals, colors, 0.5, device=device)
    assert len(np.unique(directed_edges(out_f), axis=0)) == 3 * len(out_f)
    # the four open edges at the shared corner would reach into the other square there; the other twelve grow
    assert len(out_f) - len(faces) == 2 * 12
    assert np.array_equal(np.unique(out_f), np.arange(len(out_v)))  # no copy that no face uses
    assert np.all(trimesh.Trimesh(out_v, out_f, process=False).face_normals[:, 2] > 0.99)


@pytest.mark.parametrize("device", DEVICES)
def test_no_strip_into_a_surface_just_ahead(device):
    """A wall beyond a floor's edge. Where the strip (reach h/2) would cut into it or end within h/4 of it,
    that edge does not grow; a wall farther away leaves it to grow; the far edge grows always."""
    n, h = 5, 0.04
    floor = grid(n, h)
    for gap, grows in ((0.05, False), (0.25, False), (0.45, False), (0.7, False), (0.8, True), (1.5, True)):
        x_wall = (n - 1) * h + gap * h
        wall = grid(n + 2, h, lambda u, v: np.stack([np.full_like(u, x_wall), u - h, v - h], axis=1))
        edge = check_floor_beside_wall(floor, wall, h, device)
        assert edge == pytest.approx((n - 1) * h + (0.5 * h if grows else 0.0), abs=1e-6), gap


def check_floor_beside_wall(floor, wall, h, device) -> float:
    """The floor's extent towards the wall after the margin, beside the edge (the corners' copies point
    diagonally); checks that its far edge grew."""
    vertices = np.concatenate([floor[0], wall[0]])
    faces = np.concatenate([floor[1], wall[1] + len(floor[0])]).astype(np.int32)
    normals = np.concatenate([floor[2], wall[2]])
    colors = np.concatenate([floor[3], wall[3]])
    out_v, out_f, _, _ = with_boundary_margin(vertices, faces, normals, colors, 0.5, device=device)
    strip = out_f[len(faces):]
    on_floor = out_v[np.unique(strip[np.any(strip < len(floor[0]), axis=1)])]  # the floor's strips
    assert np.all(np.abs(on_floor[:, 2]) < 1e-6)
    assert on_floor[:, 0].min() == pytest.approx(-0.5 * h, abs=1e-6)  # the far edge grew
    beside = on_floor[(on_floor[:, 1] >= 0) & (on_floor[:, 1] <= floor[0][:, 1].max())]  # not the corners' copies
    return max(beside[:, 0].max(), floor[0][:, 0].max())


@pytest.mark.parametrize("device", DEVICES)
def test_on_a_curved_unevenly_spaced_patch_copies_stay_tangent_at_local_reach(device):
    """A patch of a cylinder (radius 0.5 m, axis y) with columns 1 and 3 cm apart in turn: each copy lies in its
    vertex's tangent plane, half the mean length of that vertex's open edges away, with its normal and colour."""
    n = 8
    angles = np.cumsum(np.r_[0.0, np.tile([0.02, 0.06], n)[: n - 1]])  # radians: 1 and 3 cm of arc
    cylinder = grid(n, 0.02, lambda u, v: np.stack([0.5 * np.sin(angles[np.rint(u / 0.02).astype(int)]), v,
                                                    0.5 * np.cos(angles[np.rint(u / 0.02).astype(int)])], axis=1))
    vertices, faces, _, colors = cylinder
    normals = (vertices * np.float32([2, 0, 2])).astype(np.float32)  # the cylinder's own, not its facets'
    out_v, out_f, out_n, out_c = with_boundary_margin(vertices, faces, normals, colors, 0.5, device=device)
    strip = out_f[len(faces):]
    # in each strip triangle (b, a, a') or (b, a', b') the copy a' of a follows a, b' of b follows a'
    first, second = strip[: len(strip) // 2], strip[len(strip) // 2:]
    pairs = np.concatenate([first[:, [1, 2]], second[:, [0, 2]]])  # (vertex, its copy)
    pairs = np.unique(pairs, axis=0)
    assert len(np.unique(pairs[:, 1])) == len(pairs) == len(out_v) - len(vertices)  # one copy per boundary vertex
    source, copy = pairs[:, 0], pairs[:, 1]
    offset = out_v[copy] - vertices[source]
    np.testing.assert_allclose(np.einsum("ij,ij->i", offset, normals[source]), 0, atol=1e-6)  # tangent
    edges = directed_edges(faces)
    lo, hi = edges.min(axis=1), edges.max(axis=1)
    _, inverse, count = np.unique(lo * len(vertices) + hi, return_inverse=True, return_counts=True)
    open_edges = edges[count[inverse] == 1]
    lengths = np.linalg.norm(vertices[open_edges[:, 0]] - vertices[open_edges[:, 1]], axis=1)
    mean_length = np.array([lengths[np.any(open_edges == v, axis=1)].mean() for v in source])
    np.testing.assert_allclose(np.linalg.norm(offset, axis=1), 0.5 * mean_length, rtol=1e-5)
    np.testing.assert_array_equal(out_n[copy], normals[source])
    np.testing.assert_array_equal(out_c[copy], colors[source])
