"""The boundary margin (warpgs.margin) on meshes built by hand, so the expected strip is known exactly."""

import numpy as np
import pytest
import trimesh

from conftest import DEVICES
from warpgs.margin import with_boundary_margin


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
    """A wall a little beyond a floor's edge (closer, and farther, than the strip would reach): the floor's
    strip there would cut into it, so that edge does not grow, while the far edge does."""
    n, h = 5, 0.04
    floor = grid(n, h)
    for gap in (0.05 * h, 0.25 * h, 0.45 * h):
        x_wall = (n - 1) * h + gap
        wall = grid(n + 2, h, lambda u, v: np.stack([np.full_like(u, x_wall), u - h, v - h], axis=1))
        check_floor_beside_wall(floor, wall, h, device)


def check_floor_beside_wall(floor, wall, h, device):
    vertices = np.concatenate([floor[0], wall[0]])
    faces = np.concatenate([floor[1], wall[1] + len(floor[0])]).astype(np.int32)
    normals = np.concatenate([floor[2], wall[2]])
    colors = np.concatenate([floor[3], wall[3]])
    out_v, out_f, _, _ = with_boundary_margin(vertices, faces, normals, colors, 0.5, device=device)
    strip = out_f[len(faces):]
    on_floor = out_v[np.unique(strip[np.any(strip < len(floor[0]), axis=1)])]  # the floor's strips
    assert np.all(np.abs(on_floor[:, 2]) < 1e-6)
    assert on_floor[:, 0].min() == pytest.approx(-0.5 * h, abs=1e-6)  # the far edge grew
    assert on_floor[:, 0].max() <= floor[0][:, 0].max() + 1e-6  # the edge at the wall did not
