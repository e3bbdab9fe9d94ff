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
the mesh stays edge-manifold.
"""

from __future__ import annotations

import math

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
    meeting = (out_degree > 1) & (out_degree == in_degree) & np.any(normals != 0.0, axis=1)
    for v in np.nonzero(meeting)[0]:
        outs = by_start[first_out[v]:first_out[v] + out_degree[v]]
        ins = by_end[first_in[v]:first_in[v] + in_degree[v]]
        u, w = _tangent_frame(normals[v])
        angle = lambda d: np.arctan2(d @ w, d @ u)  # noqa: E731
        turn = np.mod(angle(p[b[outs]] - p[v])[None, :] - angle(p[a[ins]] - p[v])[:, None], 2 * np.pi)
        pick = outs[np.argmin(turn, axis=1)]
        if len(np.unique(pick)) == len(pick):  # a consistent pairing; else the loops there stay open
            following[ins] = pick
    return following


def _cut(loop: np.ndarray, p: np.ndarray, normals: np.ndarray, unit: np.ndarray, edges: set, near: list[int],
         max_edge: float, min_cos: float) -> list[tuple[int, int, int]] | None:
    """Faces closing the loop (given in the order of its open half-edges), or None where no cut passes: where
    the loop seen along its normals is no simple counter-clockwise polygon (it folds, or outlines a piece of
    mesh standing alone), or holds a vertex of another boundary (`near`: open-boundary vertices about it) in
    it: an island of mesh, which the fill would cover twice. unit: the normals scaled to unit length. A cut that
    closes the loop adds its new edges to `edges`."""
    ring = [int(i) for i in loop[::-1]]  # the fill runs against the open half-edges: the faces around keep their side
    axis = normals[ring].sum(axis=0)
    if np.linalg.norm(axis) < 1e-6 * len(ring):  # normals that cancel: no plane to cut in, nor faces to agree
        return None
    u, v = _tangent_frame(axis)
    # plain floats from here: the loops are short, and NumPy's per-call cost would dominate
    corners = p[ring]
    point = dict(zip(ring, map(tuple, corners.tolist())))
    normal = dict(zip(ring, map(tuple, unit[ring].tolist())))
    flat = dict(zip(ring, zip((corners @ u).tolist(), (corners @ v).tolist())))
    polygon = [flat[i] for i in ring]
    if not _is_simple_and_counter_clockwise(polygon):
        return None
    others = np.array([q for q in near if q not in point], np.int64)
    if len(others):
        centre = p[ring].mean(axis=0)
        reach = np.linalg.norm(p[ring] - centre, axis=1).max()
        offset = p[others] - centre
        close = (np.abs(offset @ axis) < reach) & (np.linalg.norm(offset, axis=1) < reach)
        for q in zip((p[others[close]] @ u).tolist(), (p[others[close]] @ v).tolist()):
            if _inside(polygon, q):
                return None
    faces, diagonals = [], set()
    while len(ring) > 3:
        best, best_length = None, max_edge
        for k in range(len(ring)):
            x, y, z = ring[k - 1], ring[k], ring[(k + 1) % len(ring)]
            diagonal = math.dist(point[x], point[z])
            if diagonal > best_length or _key(x, z) in edges or not _is_ear(flat, ring, k):
                continue
            if _agrees(point, normal, (x, y, z), min_cos):
                best, best_length = k, diagonal
        if best is None:
            return None
        faces.append((ring[best - 1], ring[best], ring[(best + 1) % len(ring)]))
        diagonals.add(_key(ring[best - 1], ring[(best + 1) % len(ring)]))
        del ring[best]
    if not _agrees(point, normal, tuple(ring), min_cos):
        return None
    edges |= diagonals  # only a cut that closes the loop adds edges
    return faces + [tuple(ring)]


def _is_simple_and_counter_clockwise(polygon: list) -> bool:
    """Whether the plane polygon encloses a positive area and no two of its sides cross."""
    count = len(polygon)
    if sum(_turn((0.0, 0.0), polygon[k - 1], polygon[k]) for k in range(count)) <= 0.0:
        return False
    sides = [(polygon[k - 1], polygon[k]) for k in range(count)]
    for i in range(count):
        for j in range(i + 2, count):
            if i == 0 and j == count - 1:
                continue  # neighbours: they share a corner
            (a, b), (c, d) = sides[i], sides[j]
            if _turn(a, b, c) * _turn(a, b, d) < 0.0 and _turn(c, d, a) * _turn(c, d, b) < 0.0:
                return False
    return True


def _inside(polygon: list, q) -> bool:
    """Whether the plane point q lies inside the polygon (crossings of a ray towards +x)."""
    inside = False
    for k in range(len(polygon)):
        (x0, y0), (x1, y1) = polygon[k - 1], polygon[k]
        if (y0 > q[1]) != (y1 > q[1]) and q[0] < x0 + (q[1] - y0) * (x1 - x0) / (y1 - y0):
            inside = not inside
    return inside


def _tangent_frame(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors (u, w) with (u, w, normal) a right-handed frame: angles from u towards w run
    counter-clockwise seen along the normal. Plain floats: NumPy's cross costs more than the sum here."""
    x, y, z = (normal / np.linalg.norm(normal)).tolist()
    # u = e x normal, with e the axis least along the normal (x, else y)
    u = (0.0, -z, y) if abs(x) < 0.9 else (z, 0.0, -x)
    length = math.hypot(*u)
    u = (u[0] / length, u[1] / length, u[2] / length)
    w = (y * u[2] - z * u[1], z * u[0] - x * u[2], x * u[1] - y * u[0])
    return np.array(u), np.array(w)


def _key(i: int, j: int) -> int:
    return (min(i, j) << 32) | max(i, j)


def _is_ear(flat: dict, ring: list, k: int) -> bool:
    """Whether the corner k of the polygon (counter-clockwise in the plane) is convex with no other corner
    inside the triangle it cuts off."""
    corner = (ring[k - 1], ring[k], ring[(k + 1) % len(ring)])
    x, y, z = (flat[i] for i in corner)
    if _turn(x, y, z) <= 0.0:
        return False
    return not any(_turn(x, y, flat[q]) >= 0.0 and _turn(y, z, flat[q]) >= 0.0 and _turn(z, x, flat[q]) >= 0.0
                   for q in ring if q not in corner)


def _turn(a, b, c) -> float:
    """Twice the signed area of the plane triangle abc (> 0: counter-clockwise)."""
    return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])


def _agrees(point: dict, normal: dict, face: tuple, min_cos: float) -> bool:
    """Whether the face is not degenerate and its normal agrees with each of its vertices' unit normals
    (cosine min_cos)."""
    a, b, c = (point[i] for i in face)
    e = [b[j] - a[j] for j in range(3)]
    f = [c[j] - a[j] for j in range(3)]
    n = (e[1] * f[2] - e[2] * f[1], e[2] * f[0] - e[0] * f[2], e[0] * f[1] - e[1] * f[0])
    length = math.hypot(*n)
    if length <= 1e-12:
        return False
    return all(sum(n[j] * normal[i][j] for j in range(3)) >= min_cos * length for i in face)


def _cells(p: np.ndarray, vertices: np.ndarray, size: float) -> dict:
    """The vertices by cube of `size` metres they lie in: {(i, j, k): [vertex, ...]}."""
    cells: dict = {}
    for v, key in zip(vertices.tolist(), np.floor(p[vertices] / size).astype(np.int64).tolist()):
        cells.setdefault(tuple(key), []).append(v)
    return cells


def _near(cells: dict, points: np.ndarray, size: float) -> list[int]:
    """The vertices in the cubes that the points' bounding box (one cube wider each way) touches."""
    lo = np.floor(points.min(axis=0) / size).astype(np.int64) - 1
    hi = np.floor(points.max(axis=0) / size).astype(np.int64) + 1
    return [v for i in range(lo[0], hi[0] + 1) for j in range(lo[1], hi[1] + 1) for k in range(lo[2], hi[2] + 1)
            for v in cells.get((i, j, k), ())]


def with_small_holes_filled(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                            max_edge: float, min_cos: float, max_edges: int, *, open_edges: np.ndarray | None = None):
    """(vertices, faces, normals, colors) with faces closing the small holes appended (module docstring); the
    input's vertices and faces come first, unchanged, and no vertex is added. Loops of up to max_edges edges
    count as holes (longer ones outline regions no surfel covers); max_edges <= 2 returns the input.
    open_edges: the mesh's open half-edges (`warpgs.margin.open_halfedges(faces)[0]`) where the caller has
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
    edges = set(((lo[joins] << 32) | hi[joins]).tolist())
    cells = _cells(p, np.nonzero(boundary)[0], max_edge)
    unit = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)
    fill = []
    for loop in loops:
        cut = _cut(loop, p, n, unit, edges, _near(cells, p[loop], max_edge), max_edge, min_cos)
        if cut is not None:
            fill += cut
    if not fill:
        return vertices, faces, normals, colors
    return vertices, np.concatenate([faces, np.asarray(fill, faces.dtype)]), normals, colors
