"""Small holes closed at export: which loops are filled, and that the mesh stays clean."""

import warnings

import numpy as np

from warpgs.eval.evaluate import edge_topology
from warpgs.meshing.holes import _cut_all, _Cubes, _rounds, _simple_and_counter_clockwise, with_small_holes_filled
from warpgs.meshing.margin import open_halfedges, open_halfedges_after

SPACING = 0.02  # metres between grid vertices
MAX_EDGE = 0.05
MIN_COS = 0.9


def grid(n=10, bump=0.0):
    """An n x n vertex grid in the plane z = 0 (z = bump * (x^2 + y^2) for a gently curved one), faces facing
    +z, with the vertices' normals."""
    u = np.arange(n) * SPACING
    x, y = np.meshgrid(u, u, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), bump * (x.ravel() ** 2 + y.ravel() ** 2)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    normals = np.stack([-2 * bump * v[:, 0], -2 * bump * v[:, 1], np.ones(len(v))], 1)
    return v, faces, normals / np.linalg.norm(normals, axis=1, keepdims=True)


def without(faces, vertices, centre, radius):
    """The faces whose centroid lies farther than radius from centre (x, y)."""
    c = vertices[faces].mean(axis=1)[:, :2]
    return faces[np.linalg.norm(c - np.asarray(centre), axis=1) > radius]


def fill(v, f, n, max_edges=12):
    return with_small_holes_filled(v, f, n, np.zeros_like(v), MAX_EDGE, MIN_COS, max_edges)


def outer_boundary_only(v, faces):
    whole = edge_topology(grid()[1])["open_edges"]
    return edge_topology(faces) == {"open_edges": whole, "non_manifold_edges": 0, "inconsistent_edges": 0}


def test_pinholes_are_closed_with_the_faces_around_them_kept_first():
    v, full, n = grid(bump=2.0)
    holed = without(full, v, (8 / 3 * SPACING, 7 / 3 * SPACING), 0.003)  # one face
    holed = without(holed, v, (6.5 * SPACING, 5.5 * SPACING), 0.006)  # a grid square: a four-edge hole
    assert len(holed) == len(full) - 3
    out_v, out_f, out_n, _ = fill(v, holed, n)
    assert out_v is v and out_n is n  # no vertex added
    np.testing.assert_array_equal(out_f[:len(holed)], holed)
    assert len(out_f) == len(full) and outer_boundary_only(v, out_f)
    normals = np.cross(v[out_f[:, 1]] - v[out_f[:, 0]], v[out_f[:, 2]] - v[out_f[:, 0]])
    assert np.all(normals[len(holed):, 2] > 0)  # facing like the faces around


def test_the_open_edges_after_filling_follow_from_those_before():
    """The export finds the open half-edges once and updates them for the faces that close holes: the same
    half-edges, with the same opposite corners, as going over the filled mesh again."""
    v, full, n = grid(bump=2.0)
    holed = without(without(full, v, (8 / 3 * SPACING, 7 / 3 * SPACING), 0.003), v, (6.5 * SPACING, 5.5 * SPACING),
                    0.006)
    holed = without(holed, v, (3 * SPACING, 6 * SPACING), 1.2 * SPACING)  # and a hole too wide to close
    before = open_halfedges(holed)
    _, filled, _, _ = with_small_holes_filled(v, holed, n, np.zeros_like(v), MAX_EDGE, MIN_COS, 12,
                                              open_edges=before[0])
    assert len(filled) > len(holed)
    edges, third = open_halfedges_after(*before, filled[len(holed):])
    expected_edges, expected_third = open_halfedges(filled)
    assert len(edges) == len(expected_edges) < len(before[0])
    as_rows = lambda e, c: {tuple(r) for r in np.c_[e, c].tolist()}  # noqa: E731
    assert as_rows(edges, third) == as_rows(expected_edges, expected_third)


def test_holes_that_touch_at_a_vertex_are_both_closed():
    """Two missing faces that share one vertex: two open edges leave it and two arrive, and each hole keeps
    the pair that bounds its own gap there."""
    v, full, n = grid()
    first = 33
    second = next(i for i, f in enumerate(full.tolist()) if len(set(f) & set(full[first].tolist())) == 1)
    holed = np.delete(full, [first, second], axis=0)
    shared = np.intersect1d(full[first], full[second])
    assert len(shared) == 1
    out_f = fill(v, holed, n)[1]
    assert len(out_f) == len(full) and outer_boundary_only(v, out_f)


def test_a_hole_wider_than_max_edge_stays_open():
    v, full, n = grid()
    holed = without(full, v, (0.09, 0.09), 0.03)  # about 6 cm across: every cut is longer than 5 cm
    loop_edges = edge_topology(holed)["open_edges"] - edge_topology(full)["open_edges"]
    assert 3 <= loop_edges <= 12
    assert len(fill(v, holed, n)[1]) == len(holed)


def test_loops_longer_than_max_edges_stay_open():
    v, full, n = grid()
    holed = without(full, v, (4.5 * SPACING, 4.5 * SPACING), 0.016)  # a square and the halves of its four
    loop_edges = edge_topology(holed)["open_edges"] - edge_topology(full)["open_edges"]
    assert len(fill(v, holed, n, max_edges=loop_edges)[1]) > len(holed)
    assert len(fill(v, holed, n, max_edges=loop_edges - 1)[1]) == len(holed)
    assert len(fill(v, holed, n, max_edges=0)[1]) == len(holed)


def test_a_hole_whose_normals_disagree_stays_open():
    """Vertex normals around the hole turned by 45 deg (as across a crease): no face could agree with them
    within the normal consistency."""
    v, full, n = grid()
    holed = without(full, v, (2.5 * SPACING, 2.5 * SPACING), 0.006)
    gone = np.array([f for f in full.tolist() if f not in holed.tolist()])
    turned = n.copy()
    turned[gone.ravel()] = [np.sqrt(0.5), 0.0, np.sqrt(0.5)]
    assert len(fill(v, holed, turned)[1]) == len(holed)
    opposed = n.copy()
    opposed[gone[0, 0]] *= -1.0  # normals of the corners summing to zero
    opposed[gone[0, 1:]] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no division by a zero axis
        assert len(fill(v, holed, opposed)[1]) == len(holed)
    assert len(fill(v, holed, n)[1]) == len(full)


def test_a_small_piece_standing_alone_is_not_doubled():
    """A lone triangle's outline is a three-edge loop too, but it runs the other way round: closing it would
    give a face against the normals."""
    v, full, n = grid()
    lone = full[:1]
    assert len(fill(v, lone, n)[1]) == 1
    pair = full[[0, len(full) // 2]]  # the two faces of one grid square: a four-edge outline
    assert len(fill(v, pair, n)[1]) == 2


def test_a_hole_around_an_island_of_mesh_stays_open():
    """The ring of faces around one face removed: the outer loop would be short enough to close, but a fill
    would lie over the face left inside it."""
    v, full, n = grid()
    keep = 33
    ring = [i for i, f in enumerate(full.tolist()) if i != keep and set(f) & set(full[keep].tolist())]
    holed = np.delete(full, ring, axis=0)
    assert len(fill(v, holed, n)[1]) == len(holed)


def test_loops_that_fold_seen_along_their_normals_are_not_cut():
    square = np.array([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)])
    # clockwise: a piece of mesh standing alone
    np.testing.assert_array_equal(_simple_and_counter_clockwise(np.stack([square, square[::-1]])), [True, False])
    crossing = np.array([(0.543, 0.625), (0.582, 0.072), (0.622, 0.752), (0.142, 0.595), (0.819, 0.194)])
    assert not _simple_and_counter_clockwise(crossing[None])[0]


def test_faces_with_a_repeated_vertex_do_not_stop_the_export():
    v, _, n = grid()
    for degenerate in ([[0, 0, 1]], [[0, 1, 11], [0, 0, 1]]):
        faces = np.array(degenerate, np.int32)
        assert len(fill(v, faces, n)[1]) == len(faces)


def as_set(faces: np.ndarray) -> set:
    """The faces, each turned to start at its lowest vertex (the same face, the same way round)."""
    return {tuple(np.roll(f, -int(np.argmin(f))).tolist()) for f in faces}


def test_the_cut_takes_the_shortest_ear_and_fails_as_a_whole():
    """A square hole is cut along a diagonal into two faces that keep the turn of the faces around; where the
    last triangle would face against one corner's normal the whole loop stays open; a diagonal already in the
    mesh is not drawn again, so that square takes the other one."""
    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    ring = np.array([[0, 1, 2, 3]])  # against the open half-edges' order: counter-clockwise seen from +z
    up = np.tile([0.0, 0.0, 1.0], (4, 1))
    boundary = _Cubes(square, np.arange(4), 2.0)
    ok, faces, keys = _cut_all(ring, square, up, up, np.zeros(0, np.int64), boundary, 2.0, 0.9)
    assert ok[0] and as_set(faces[0]) == {(0, 2, 3), (0, 1, 2)} and keys[0, 0] == 2
    ok, faces, keys = _cut_all(ring, square, up, up, np.array([2], np.int64), boundary, 2.0, 0.9)
    assert ok[0] and as_set(faces[0]) == {(0, 1, 3), (1, 2, 3)} and keys[0, 0] == (1 << 32) | 3
    tilted = up.copy()
    tilted[3] = [1.0, 0.0, 0.2]
    unit = tilted / np.linalg.norm(tilted, axis=1, keepdims=True)
    assert not _cut_all(ring, square, tilted, unit, np.zeros(0, np.int64), boundary, 2.0, 0.9)[0][0]


def test_loops_that_could_draw_the_same_diagonal_are_cut_one_after_the_other():
    """Loops sharing two vertices (which a diagonal of either could join) wait for the earlier one; sharing one
    vertex, or none, they are cut together."""
    loops = [np.array(x) for x in ([0, 1, 2, 3], [2, 5, 0, 6], [7, 8, 9], [5, 6, 10], [3, 7, 11])]
    np.testing.assert_array_equal(_rounds(loops), [0, 1, 0, 2, 0])
