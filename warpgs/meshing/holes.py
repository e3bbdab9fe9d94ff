"""Small holes in the mesh closed: boundary loops of a few edges triangulated as the mesher could have.

The fans of neighbouring surfels do not always agree on the faces between them, and a face that too few of
its vertices' fans vote for is left out: the mesh gets pinholes of three to a dozen edges inside surfaces
it otherwise covers. Such a hole is a short boundary loop (where loops touch at a vertex, faces meeting
only there, each takes the open edges that bound its own gap around it); it is filled where it can be cut into
triangles whose new edges are no longer than `max_edge` (the mesher's own limit: gaps wider than that stay
open) and whose normals agree with those of their vertices (`min_cos`, the triangulation's normal
consistency): so a gap across a sharp crease stays open, and so does the outline of a small piece of mesh
standing alone, which runs the other way round (filling it would face against its normals).

Loops are cut by ear clipping in the plane of their vertices' mean normal, each time the ear whose new edge
is shortest; a loop any of whose cuts fails the tests is left as it is. No vertex is added, the faces keep
the orientation of the faces around them, and a cut never adds an edge the mesh already has elsewhere, so
the mesh stays edge-manifold. The loops are cut in array operations, all of one length together; a loop that
shares two vertices with an earlier one waits for it (`_rounds`), which gives the faces of cutting them one
after the other.
"""

from __future__ import annotations

from collections import Counter
from itertools import combinations

import numpy as np

from .margin import open_halfedges

__all__ = ["with_small_holes_filled"]


def _small_loops(edges: np.ndarray, p: np.ndarray, normals: np.ndarray, max_edges: int) -> list[np.ndarray]:
    """The loops of at most max_edges of the open half-edges `edges` (E, 2), each as its vertices in the order
    of the half-edges (the faces beside them to the left), a vertex at most once per loop."""
    following = _following_edges(edges, p, normals)
    start = np.arange(len(edges))
    walk = [start]
    length = np.zeros(len(start), np.int64)
    for k in range(1, max_edges + 1):  # follow each open half-edge round its loop, up to max_edges steps
        step = following[np.maximum(walk[-1], 0)]
        step[walk[-1] < 0] = -1
        closed = (step == start) & (length == 0)
        length[closed] = k
        step[length > 0] = -1
        walk.append(step)
    path = np.stack(walk[:-1], axis=1)  # (edges, max_edges): the loop's half-edges from each, -1 past its end
    lowest = np.where(path >= 0, path, np.iinfo(np.int64).max).min(axis=1)
    keep = (length > 0) & (lowest == start)  # one copy of each loop: the one from its lowest half-edge
    loops = [edges[row[:n], 0] for row, n in zip(path[keep], length[keep])]
    return [loop for loop in loops if len(loop) >= 3 and len(set(loop.tolist())) == len(loop)]


def _following_edges(edges: np.ndarray, p: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """For each open half-edge (x, v), the open half-edge (v, y) that continues its loop (-1: none known).
    Where v has one open edge out, that one; where several loops meet at v (faces touching only there), the
    loop's gap around v runs counter-clockwise (seen along v's normal) from the way back to x to the way on
    to y, so the one whose direction follows first counter-clockwise."""
    a, b = edges[:, 0], edges[:, 1]
    count = len(p)
    out_degree, in_degree = np.bincount(a, minlength=count), np.bincount(b, minlength=count)
    leaving = np.full(count, -1, np.int64)
    leaving[a] = np.arange(len(edges))  # the only one where out_degree is 1
    following = np.where(out_degree[b] == 1, leaving[b], -1)
    by_start, by_end = np.argsort(a, kind="stable"), np.argsort(b, kind="stable")
    first_out, first_in = np.searchsorted(a[by_start], np.arange(count)), np.searchsorted(b[by_end], np.arange(count))
    meeting = np.flatnonzero((out_degree > 1) & (out_degree == in_degree) & np.any(normals != 0.0, axis=1))
    frames = zip(meeting.tolist(), *_tangent_frames(normals[meeting]))
    for v, u, w in frames:
        outs = by_start[first_out[v]:first_out[v] + out_degree[v]]
        ins = by_end[first_in[v]:first_in[v] + in_degree[v]]
        angle = lambda d: np.arctan2(d @ w, d @ u)  # noqa: E731
        turn = np.mod(angle(p[b[outs]] - p[v])[None, :] - angle(p[a[ins]] - p[v])[:, None], 2 * np.pi)
        pick = outs[np.argmin(turn, axis=1)]
        if len(set(pick.tolist())) == len(pick):  # a consistent pairing; else the loops there stay open
            following[ins] = pick
    return following


def _cut_all(rings: np.ndarray, p: np.ndarray, normals: np.ndarray, unit: np.ndarray, known: np.ndarray,
             boundary: _Cubes, max_edge: float, min_cos: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cuts closing G loops of one length L at once: (ok (G,) bool, faces (G, L - 2, 3), new edge keys (G, L - 3)),
    the faces and keys meaningful where ok. rings: (G, L) the loops' vertices against the order of their open
    half-edges (so the faces around keep their side). A loop stays open where, seen along its normals, it is no
    simple counter-clockwise polygon (it folds, or outlines a piece of mesh standing alone), where it holds a
    vertex of another boundary (`boundary`: the open-boundary vertices by cube; an island of mesh, which the fill
    would cover twice), or where a cut fails: each cut takes the ear whose new edge is shortest (of equals, the
    last round the ring) among those no longer than max_edge, not already an edge (`known`: sorted edge keys)
    and whose face agrees with its vertices' unit normals (`unit`)."""
    count, length = rings.shape
    rows = np.arange(count)
    axis = normals[rings].sum(axis=1)
    ok = np.linalg.norm(axis, axis=1) >= 1e-6 * length  # normals that cancel: no plane to cut in
    u, w = _tangent_frames(np.where(ok[:, None], axis, [0.0, 0.0, 1.0]))
    corners = p[rings]
    flat = np.stack([np.einsum("gkj,gj->gk", corners, u), np.einsum("gkj,gj->gk", corners, w)], axis=2)
    ok &= _simple_and_counter_clockwise(flat)
    ok &= ~_holds_other_boundary(rings, p, axis, u, w, flat, boundary)
    ring, points, normal = rings.copy(), corners, unit[rings]
    faces = np.zeros((count, length - 2, 3), np.int64)
    keys = np.zeros((count, max(length - 3, 0)), np.int64)
    for step in range(length - 3):
        before, after = np.roll(ring, 1, axis=1), np.roll(ring, -1, axis=1)
        diagonal = np.linalg.norm(np.roll(points, 1, axis=1) - np.roll(points, -1, axis=1), axis=2)
        key = (np.minimum(before, after) << 32) | np.maximum(before, after)
        free = ~_contains(known, key)
        face_points = np.stack([np.roll(points, 1, axis=1), points, np.roll(points, -1, axis=1)], axis=2)
        face_normals = np.stack([np.roll(normal, 1, axis=1), normal, np.roll(normal, -1, axis=1)], axis=2)
        valid = (diagonal <= max_edge) & free & _ears(flat) & _agree(face_points, face_normals, min_cos)
        shortest = np.where(valid, diagonal, np.inf).min(axis=1, keepdims=True)
        chosen = valid & (diagonal == shortest)
        ok &= chosen.any(axis=1)
        best = ring.shape[1] - 1 - np.argmax(chosen[:, ::-1], axis=1)  # the last of equals
        faces[:, step] = np.stack([before[rows, best], ring[rows, best], after[rows, best]], axis=1)
        keys[:, step] = key[rows, best]
        kept = np.ones(ring.shape, bool)
        kept[rows, best] = False
        ring, points, normal, flat = (a[kept].reshape(count, ring.shape[1] - 1, *a.shape[2:])
                                      for a in (ring, points, normal, flat))
    ok &= _agree(points[:, None], normal[:, None], min_cos)[:, 0]
    faces[:, -1] = ring
    return ok, faces, keys


def _tangent_frames(normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (u, w) per row with (u, w, normal) right-handed: angles from u towards w run
    counter-clockwise seen along the normal."""
    n = normals / np.linalg.norm(normals, axis=1, keepdims=True)
    x, y, z = n.T
    zero = np.zeros_like(x)
    u = np.where((np.abs(x) < 0.9)[:, None], np.stack([zero, -z, y], 1), np.stack([z, zero, -x], 1))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(n, u)


def _turns(a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Twice the signed areas of the plane triangles abc (last axis: x, y; > 0: counter-clockwise)."""
    return (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (c[..., 0] - a[..., 0])


def _simple_and_counter_clockwise(flat: np.ndarray) -> np.ndarray:
    """(G,) whether each plane polygon (G, L, 2) encloses a positive area and no two of its sides cross."""
    count, length = flat.shape[:2]
    start = np.roll(flat, 1, axis=1)  # side k runs from corner k - 1 to corner k
    area = _turns(np.zeros(2), start, flat).sum(axis=1)
    i, j = np.triu_indices(length, 2)
    apart = ~((i == 0) & (j == length - 1))  # (neighbours share a corner)
    i, j = i[apart], j[apart]
    a, b, c, d = start[:, i], flat[:, i], start[:, j], flat[:, j]
    crossing = (_turns(a, b, c) * _turns(a, b, d) < 0.0) & (_turns(c, d, a) * _turns(c, d, b) < 0.0)
    return (area > 0.0) & ~crossing.any(axis=1)


def _ears(flat: np.ndarray) -> np.ndarray:
    """(G, L) whether corner k of each counter-clockwise plane polygon is convex with no other corner inside the
    triangle it cuts off."""
    x, y, z = np.roll(flat, 1, axis=1), flat, np.roll(flat, -1, axis=1)
    q = flat[:, None, :, :]  # every corner against every ear: (G, k, q, 2)
    inside = ((_turns(x[:, :, None], y[:, :, None], q) >= 0.0) & (_turns(y[:, :, None], z[:, :, None], q) >= 0.0)
              & (_turns(z[:, :, None], x[:, :, None], q) >= 0.0))
    k = np.arange(flat.shape[1])
    own = (k[None, :] - k[:, None] + 1) % len(k) <= 2  # the ear's own three corners: q - k in {-1, 0, 1}
    return (_turns(x, y, z) > 0.0) & ~(inside & ~own).any(axis=2)


def _agree(points: np.ndarray, normals: np.ndarray, min_cos: float) -> np.ndarray:
    """(...) whether each face (points (..., 3, 3)) is not degenerate and its normal agrees with each of its
    vertices' unit normals (..., 3, 3) to cosine min_cos."""
    n = np.cross(points[..., 1, :] - points[..., 0, :], points[..., 2, :] - points[..., 0, :])
    length = np.linalg.norm(n, axis=-1)
    along = np.einsum("...j,...vj->...v", n, normals)
    return (length > 1e-12) & (along >= min_cos * length[..., None]).all(axis=-1)


def _contains(sorted_keys: np.ndarray, keys: np.ndarray) -> np.ndarray:
    at = np.minimum(np.searchsorted(sorted_keys, keys), max(len(sorted_keys) - 1, 0))
    return sorted_keys[at] == keys if len(sorted_keys) else np.zeros(keys.shape, bool)


class _Cubes:
    """Vertices by the cube of `size` metres they lie in, for box queries: sorted by cube, x major."""

    def __init__(self, p: np.ndarray, vertices: np.ndarray, size: float):
        self.size = size
        cube = np.floor(p[vertices] / size).astype(np.int64)
        # cube coordinates shifted to start at 1, so that boxes one cube wider stay inside the packing
        self.origin = cube.min(axis=0) - 1 if len(cube) else np.zeros(3, np.int64)
        self.extent = (cube.max(axis=0) - self.origin + 2) if len(cube) else np.ones(3, np.int64)
        keys = self._pack(cube)
        order = np.argsort(keys, kind="stable")
        self.keys, self.vertices = keys[order], vertices[order]

    def _pack(self, cube: np.ndarray) -> np.ndarray:
        c = np.clip(cube - self.origin, 0, self.extent - 1)
        return (c[..., 0] * self.extent[1] + c[..., 1]) * self.extent[2] + c[..., 2]

    def in_boxes(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(box, vertex) pairs: the vertices in the cubes that each box's points (B, K, 3) span, one cube wider
        each way."""
        lo = np.floor(points.min(axis=1) / self.size).astype(np.int64) - 1
        hi = np.floor(points.max(axis=1) / self.size).astype(np.int64) + 1
        nx, ny = hi[:, 0] - lo[:, 0] + 1, hi[:, 1] - lo[:, 1] + 1
        box = np.repeat(np.arange(len(points)), nx * ny)  # one (x, y) column of cubes each
        column = np.arange(len(box)) - np.repeat(np.cumsum(nx * ny) - nx * ny, nx * ny)
        x, y = lo[box, 0] + column // ny[box], lo[box, 1] + column % ny[box]
        first = np.searchsorted(self.keys, self._pack(np.stack([x, y, lo[box, 2]], axis=1)))
        last = np.searchsorted(self.keys, self._pack(np.stack([x, y, hi[box, 2]], axis=1)), side="right")
        # columns outside the packing's x or y range were clipped onto its edge: they hold none of these
        inside = ((x >= self.origin[0]) & (x < self.origin[0] + self.extent[0]) & (y >= self.origin[1])
                  & (y < self.origin[1] + self.extent[1]))
        count = np.where(inside, last - first, 0)
        index = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count) + np.repeat(first, count)
        return np.repeat(box, count), self.vertices[index]


def _holds_other_boundary(rings, p, axis, u, w, flat, cubes: _Cubes) -> np.ndarray:
    """(G,) whether a vertex of another boundary lies inside each loop: among the boundary vertices in the
    cubes its bounding box (one cube wider each way) touches, one outside the loop within its reach of its
    centre (the farthest corner's distance), both along its axis and in all, inside its plane polygon."""
    loop, q = cubes.in_boxes(p[rings])
    outside = ~(rings[loop] == q[:, None]).any(axis=1)
    loop, q = loop[outside], q[outside]
    centre = p[rings].mean(axis=1)
    reach = np.linalg.norm(p[rings] - centre[:, None], axis=2).max(axis=1)
    offset = p[q] - centre[loop]
    close = ((np.abs(np.einsum("ij,ij->i", offset, axis[loop])) < reach[loop])
             & (np.linalg.norm(offset, axis=1) < reach[loop]))
    loop, q = loop[close], q[close]
    qx = np.einsum("ij,ij->i", p[q], u[loop])[:, None]
    qy = np.einsum("ij,ij->i", p[q], w[loop])[:, None]
    polygon = flat[loop]
    start = np.roll(polygon, 1, axis=1)
    x0, y0, x1, y1 = start[..., 0], start[..., 1], polygon[..., 0], polygon[..., 1]
    with np.errstate(divide="ignore", invalid="ignore"):  # (sides level with q do not count either way)
        crosses = ((y0 > qy) != (y1 > qy)) & (qx < x0 + (qy - y0) * (x1 - x0) / (y1 - y0))
    inside = np.zeros(len(rings), bool)
    inside[loop[crosses.sum(axis=1) % 2 == 1]] = True
    return inside


def _rounds(loops: list[np.ndarray]) -> np.ndarray:
    """(loops,) the round in which each loop is cut. A cut never repeats an edge, so a loop that shares two
    vertices with an earlier one (and could draw the same diagonal) is cut after it; the others cannot affect
    each other and are cut together, which gives what cutting the loops one after the other would."""
    holding: dict[int, list[int]] = {}
    for i, loop in enumerate(loops):
        for v in loop.tolist():
            holding.setdefault(v, []).append(i)
    shared = Counter(pair for ids in holding.values() if len(ids) > 1 for pair in combinations(ids, 2))
    rounds = np.zeros(len(loops), np.int64)
    for earlier, later in sorted((pair for pair, count in shared.items() if count >= 2), key=lambda pair: pair[1]):
        rounds[later] = max(rounds[later], rounds[earlier] + 1)
    return rounds


def with_small_holes_filled(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                            max_edge: float, min_cos: float, max_edges: int, *, open_edges: np.ndarray | None = None):
    """(vertices, faces, normals, colors) with faces closing the small holes appended (module docstring); the
    input's vertices and faces come first, unchanged, and no vertex is added. Loops of up to max_edges edges
    count as holes (longer ones outline regions no surfel covers); max_edges <= 2 returns the input.
    open_edges: the mesh's open half-edges (`warpgs.meshing.margin.open_halfedges(faces)[0]`) where the caller has
    them."""
    if max_edges < 3 or len(faces) == 0:
        return vertices, faces, normals, colors
    if open_edges is None:
        open_edges, _ = open_halfedges(faces)
    if len(open_edges) == 0:
        return vertices, faces, normals, colors
    p = vertices.astype(np.float64)
    n = normals.astype(np.float64)
    loops = _small_loops(open_edges, p, n, max_edges)
    if not loops:
        return vertices, faces, normals, colors
    # the edges a cut could repeat join two boundary vertices; other boundary vertices could lie in a hole
    boundary = np.zeros(len(p), bool)
    boundary[open_edges.ravel()] = True
    f = faces.astype(np.int64)
    lo, hi = np.minimum(f, np.roll(f, -1, axis=1)).ravel(), np.maximum(f, np.roll(f, -1, axis=1)).ravel()
    joins = boundary[lo] & boundary[hi]
    known = np.unique((lo[joins] << 32) | hi[joins])
    unit = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    cubes = _Cubes(p, np.flatnonzero(boundary), max_edge)
    rounds, lengths = _rounds(loops), np.array([len(x) for x in loops])
    cuts = {}
    for r in range(int(rounds.max()) + 1):
        added = []
        for length in np.unique(lengths[rounds == r]):
            members = np.flatnonzero((rounds == r) & (lengths == length))
            rings = np.stack([loops[i][::-1] for i in members]).astype(np.int64)
            ok, cut, keys = _cut_all(rings, p, n, unit, known, cubes, max_edge, min_cos)
            cuts.update(zip(members[ok].tolist(), cut[ok]))
            added.append(keys[ok].ravel())
        known = np.union1d(known, np.concatenate(added))
    if not cuts:
        return vertices, faces, normals, colors
    fill = np.concatenate([cuts[i] for i in sorted(cuts)])
    return vertices, np.concatenate([faces, fill.astype(faces.dtype)]), normals, colors
