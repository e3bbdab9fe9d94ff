"""Small holes in the mesh closed: boundary loops of a few edges triangulated as the mesher could have.

The fans of neighbouring surfels do not always agree on the faces between them, and a face that too few of
its vertices' fans vote for is left out: the mesh gets pinholes of three to a dozen edges inside surfaces
it otherwise covers (the default room: about a thousand, a third of its open edges). Such a hole is a
boundary loop whose every vertex has one open edge in and one out; it is filled where it can be cut into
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


def _simple_loops(faces: np.ndarray, vertex_count: int, max_edges: int) -> list[np.ndarray]:
    """The boundary loops of at most max_edges edges whose vertices each have one open edge in and one out,
    each as its vertices in the order of the open half-edges (the faces beside them to the left)."""
    edges, _ = open_halfedges(faces)
    if len(edges) == 0:
        return []
    a, b = edges[:, 0], edges[:, 1]
    simple = (np.bincount(a, minlength=vertex_count) == 1) & (np.bincount(b, minlength=vertex_count) == 1)
    following = np.full(vertex_count, -1, np.int64)
    following[a] = b
    following[~simple] = -1
    start = a[simple[a]]
    walk = [start]
    length = np.zeros(len(start), np.int64)
    for k in range(1, max_edges + 1):  # follow each start round its loop, up to max_edges steps
        step = following[np.maximum(walk[-1], 0)]
        step[walk[-1] < 0] = -1
        closed = (step == start) & (length == 0)
        length[closed] = k
        step[length > 0] = -1
        walk.append(step)
    path = np.stack(walk[:-1], axis=1)  # (starts, max_edges): the loop from each start, -1 past its end
    lowest = np.where(path >= 0, path, np.iinfo(np.int64).max).min(axis=1)
    # one copy of each loop: the one starting at its lowest vertex
    keep = (length > 0) & (lowest == start)
    return [row[:n] for row, n in zip(path[keep], length[keep])]


def _cut(loop: np.ndarray, p: np.ndarray, normals: np.ndarray, edges: set, max_edge: float,
         min_cos: float) -> list[tuple[int, int, int]] | None:
    """Faces closing the loop (given in the order of its open half-edges), or None where no cut passes."""
    ring = [int(i) for i in loop[::-1]]  # the fill runs against the open half-edges: the faces around keep their side
    axis = normals[ring].sum(axis=0)
    if np.linalg.norm(axis) < 1e-6 * len(ring):  # normals that cancel: no plane to cut in, nor faces to agree
        return None
    axis /= np.linalg.norm(axis)
    u = np.cross(axis, [1.0, 0.0, 0.0] if abs(axis[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    # plain floats from here: the loops are short, and NumPy's per-call cost would dominate
    point = {i: tuple(p[i].tolist()) for i in ring}
    normal = {i: tuple((normals[i] / max(np.linalg.norm(normals[i]), 1e-30)).tolist()) for i in ring}
    flat = {i: (float(p[i] @ u), float(p[i] @ v)) for i in ring}
    faces = []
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
        del ring[best]
    if not _agrees(point, normal, tuple(ring), min_cos):
        return None
    return faces + [tuple(ring)]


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


def with_small_holes_filled(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                            max_edge: float, min_cos: float, max_edges: int):
    """(vertices, faces, normals, colors) with faces closing the small holes appended (module docstring); the
    input's vertices and faces come first, unchanged, and no vertex is added. Loops of up to max_edges edges
    count as holes (longer ones outline regions no surfel covers); max_edges <= 2 returns the input."""
    if max_edges < 3 or len(faces) == 0:
        return vertices, faces, normals, colors
    loops = _simple_loops(faces, len(vertices), max_edges)
    if not loops:
        return vertices, faces, normals, colors
    p = vertices.astype(np.float64)
    n = normals.astype(np.float64)
    f = faces.astype(np.int64)
    edges = set(((np.minimum(f, np.roll(f, -1, axis=1)) << 32) | np.maximum(f, np.roll(f, -1, axis=1))).ravel()
                .tolist())
    fill = []
    for loop in loops:
        cut = _cut(loop, p, n, edges, max_edge, min_cos)
        if cut is not None:
            fill += cut
    if not fill:
        return vertices, faces, normals, colors
    return vertices, np.concatenate([faces, np.asarray(fill, faces.dtype)]), normals, colors
