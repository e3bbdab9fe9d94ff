"""The boundary margin: the mesh's open boundary carried outward by what its surfels cover.

The triangles join surfel centres, so the mesh ends at the outermost centres, while the surface those surfels
stand for (each one's share of it, its cell among its neighbours) reaches about half a spacing further. Where
the mesh is open, a strip of two triangles per open edge extends it in the tangent plane by `margin` times
the local edge length (0.5: half a spacing, the cells' reach). Surfaces seen only obliquely, one or two
surfels wide, gain the most: their cover is mostly that outer half.

Each boundary vertex with one open edge in and one out (a simple boundary) gets one outward copy, shared
by the strips of both edges, so the strip is manifold and keeps the faces' orientation. At a vertex where
boundaries touch (more open edges), each open edge gets copies of its own: a small notch, never a
non-manifold edge. The direction at a vertex is the mean of its open edges' outward directions (in the
plane of each edge's face, away from it), projected onto the vertex normal's tangent plane.

Where another part of the mesh lies ahead, the gap is already closed (a wall just beyond a floor's edge, the
other face of a crease): a strip there would cut into that surface or stick out past it. A copy is dropped,
with the strips that use it, where its way out crosses a face or ends nearer to the mesh than half its
reach (its own boundary stays the reach away, or sin 45 deg of it at a right-angled inner corner).
Copies are tested against the mesh, not against each other's strips: across a gap of 1.5 to 2 reaches two
facing strips overlap (by at most half a reach), and in a notch narrower than the strips they may cross.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..eval.evaluate import warp_mesh
from ..kernels import margin as margin_kernels

__all__ = ["with_boundary_margin", "open_halfedges", "open_halfedges_after"]

#: A copy whose end lies nearer to the mesh than this fraction of its reach is dropped (module docstring).
CLOSED_GAP = 0.5
#: The ray along a copy's way out leaves from this fraction of its reach out, clear of the vertex's own faces.
RAY_START = 1e-3


def open_halfedges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The directed edges (a, b) of faces whose undirected edge no other face has, and each one's third
    vertex (the face's corner opposite it)."""
    return _unshared(*_halfedges(faces))


def open_halfedges_after(edges: np.ndarray, third: np.ndarray, added: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """open_halfedges of a mesh with the faces `added` appended, from those of the mesh before (edges,
    third): for faces that share edges only with its open edges and with one another, as faces closing its
    holes do, without going over all its faces again."""
    added_edges, added_third = _halfedges(added)
    return _unshared(np.concatenate([edges, added_edges]), np.concatenate([third, added_third]))


def _halfedges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).astype(np.int64)
    third = np.concatenate([faces[:, 2], faces[:, 0], faces[:, 1]]).astype(np.int64)
    return edges, third


def _unshared(edges: np.ndarray, third: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The half-edges whose undirected edge occurs once in the list (a sorted key equal to neither neighbour:
    half the time of np.unique's inverse and counts)."""
    key = (edges.min(axis=1) << 32) | edges.max(axis=1)
    order = np.argsort(key)
    ordered = key[order]
    repeat = ordered[1:] == ordered[:-1]
    alone = np.ones(len(key), bool)
    alone[1:] &= ~repeat
    alone[:-1] &= ~repeat
    single = np.empty(len(key), bool)
    single[order] = alone
    return edges[single], third[single]


def _unit(v: np.ndarray) -> np.ndarray:
    length = np.linalg.norm(v, axis=1, keepdims=True)
    return np.divide(v, length, out=np.zeros_like(v), where=length > 0)


def _clear_ways(vertices, faces, sources, directions, reach, device) -> np.ndarray:
    """(C,) bool: copy c's way out (sources[c] + t directions[c], t up to reach[c]) crosses no face and ends
    at least CLOSED_GAP x reach from the mesh."""
    mesh = warp_mesh(vertices, faces, device)
    device = mesh.device
    clear = wp.empty(len(sources), dtype=wp.int32, device=device)
    wp.launch(margin_kernels.way_out_is_clear, dim=len(sources), device=device, inputs=[
        mesh.id, wp.array(sources.astype(np.float32), dtype=wp.vec3, device=device),
        wp.array(directions.astype(np.float32), dtype=wp.vec3, device=device),
        wp.array(reach.astype(np.float32), dtype=float, device=device), RAY_START, CLOSED_GAP, clear])
    return clear.numpy().astype(bool)


def with_boundary_margin(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, colors: np.ndarray,
                         margin: float, *, device=None, open_edges: tuple[np.ndarray, np.ndarray] | None = None):
    """(vertices, faces, normals, colors) with the boundary strip appended (module docstring); the input's
    vertices and faces come first, unchanged. margin <= 0 or a closed mesh returns the input. device: where
    the copies' ways out are tested. open_edges: `open_halfedges(faces)` where the caller has it."""
    if margin <= 0:
        return vertices, faces, normals, colors
    edges, third = open_halfedges(faces) if open_edges is None else open_edges
    if len(edges) == 0:
        return vertices, faces, normals, colors
    p = vertices.astype(np.float64)
    a, b = edges[:, 0], edges[:, 1]
    along = p[b] - p[a]
    length = np.linalg.norm(along, axis=1)
    outward = _unit(np.cross(along, np.cross(along, p[third] - p[a])))  # in the face's plane, away from it

    # Copies: one per vertex on a simple boundary (one open edge starts there, one ends), else one per
    # open-edge end. copy_of[e, j] is the copy for end j (0: a, 1: b) of open edge e.
    starts = np.bincount(a, minlength=len(p))
    ends = np.bincount(b, minlength=len(p))
    simple = (starts == 1) & (ends == 1)
    ends_at = np.stack([a, b], axis=1)
    owner = np.where(simple[ends_at], ends_at, -1 - np.arange(2 * len(edges)).reshape(-1, 2))
    keys, copy_of = np.unique(owner, return_inverse=True)
    copy_of = copy_of.reshape(-1, 2)
    direction = np.zeros((len(keys), 3))
    reach = np.zeros(len(keys))
    count = np.zeros(len(keys))
    for j in range(2):
        np.add.at(direction, copy_of[:, j], outward)
        np.add.at(reach, copy_of[:, j], length)
        np.add.at(count, copy_of[:, j], 1)
    source = np.empty(len(keys), np.int64)
    source[copy_of.ravel()] = ends_at.ravel()
    n = _unit(normals[source].astype(np.float64))
    direction = _unit(direction - np.sum(direction * n, axis=1, keepdims=True) * n)
    reach = margin * reach / count
    copies = p[source] + reach[:, None] * direction
    valid = _clear_ways(vertices, faces, p[source], direction, reach, device)

    # an edge gets its strip where both its copies are clear; copies no strip uses are left out
    kept = valid[copy_of].all(axis=1)
    used, local = np.unique(copy_of[kept], return_inverse=True)
    a, b = a[kept], b[kept]
    a2, b2 = (len(vertices) + local.reshape(-1, 2)).T
    strip = np.concatenate([np.stack([b, a, a2], axis=1), np.stack([b, a2, b2], axis=1)])
    return (np.concatenate([vertices, copies[used].astype(vertices.dtype)]),
            np.concatenate([faces, strip.astype(faces.dtype)]),
            np.concatenate([normals, normals[source[used]]]),
            np.concatenate([colors, colors[source[used]]]))
