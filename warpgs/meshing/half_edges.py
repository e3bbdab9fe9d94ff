"""Edges of triangle meshes given as (F, 3) vertex-index arrays, on the host: half-edge keys, open edges, and
faces whose half-edges clash with others (what keeps the mesh store's union of faces edge-manifold)."""

from __future__ import annotations

import numpy as np

__all__ = ["halfedge_keys", "edge_ids", "undirected_edges", "open_edges", "edge_clashes", "without_edge_clashes"]


def halfedge_keys(faces: np.ndarray) -> np.ndarray:
    """Directed half-edge keys (u << 32 | v) of (F, 3) int64 faces, shape (F, 3)."""
    f = faces.astype(np.int64)
    return np.stack([(f[:, 0] << 32) | f[:, 1], (f[:, 1] << 32) | f[:, 2], (f[:, 2] << 32) | f[:, 0]], axis=1)


def edge_ids(edges: np.ndarray) -> np.ndarray:
    """Keys (u << 32 | v) of (E, 2) vertex pairs."""
    return (edges[:, 0].astype(np.int64) << 32) | edges[:, 1]


def undirected_edges(faces: np.ndarray) -> np.ndarray:
    """The three edges of each (F, 3) face as (3F, 2) vertex pairs, smaller vertex first."""
    return np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)


def open_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges (E, 2), smaller vertex first, that only one of the (F, 3) faces has."""
    edges = undirected_edges(faces)
    _, first, count = np.unique(edge_ids(edges), return_index=True, return_counts=True)
    return edges[first[count == 1]]


def edge_clashes(faces: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """(F,) bool: the `faces` that share a directed half-edge with a `kept` face or with an earlier face of
    `faces` (an overlap, a flipped orientation or a repeat); the first of two clashing faces wins."""
    if len(faces) == 0:
        return np.zeros(0, bool)
    if len(kept):
        # only kept faces with two vertices among those of `faces` can share an edge with them (cheap to find)
        mine = np.zeros(int(max(faces.max(), kept.max())) + 1, bool)
        mine[faces.ravel()] = True
        kept = kept[mine[kept].sum(1) >= 2]
    # One stable sort of the kept faces' half-edges followed by the new ones': every half-edge that is not the
    # first of its key repeats a kept or an earlier half-edge.
    keys = np.concatenate([halfedge_keys(kept).ravel(), halfedge_keys(faces).ravel()])
    order = np.argsort(keys, kind="stable")
    later = order[1:][keys[order[1:]] == keys[order[:-1]]] - 3 * len(kept)
    clash = np.zeros(len(faces), bool)
    clash[later[later >= 0] // 3] = True
    return clash


def without_edge_clashes(faces: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """`faces` less those `edge_clashes` finds, so that the union with `kept` stays edge-manifold and
    consistently oriented."""
    return faces[~edge_clashes(faces, kept)]
