"""Analytic surfaces sampled as oriented surfels, and mesh checks measured against them.

Each sampler returns a `Surface`: jittered-grid samples (positions, unit normals, spacing h), the exact
unsigned distance of any point to the surface, random points on the surface at least `margin` from
the patch border (for hole checks) and the distance of a point from the border (for boundary edges).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from warpgs.eval.evaluate import edge_face_counts, edge_topology


@dataclass
class Surface:
    positions: np.ndarray  # (N, 3) float32 metres
    normals: np.ndarray  # (N, 3) float32 unit, outward
    spacing: float  # metres
    distance: Callable[[np.ndarray], np.ndarray]  # unsigned distance to the surface
    border_distance: Callable[[np.ndarray], np.ndarray]  # distance of surface points from the patch border
    samples: Callable[[int, float, np.random.Generator], np.ndarray]  # points >= margin from the border


def _jittered_grid(nu, nv, h, jitter, rng):
    u, v = np.meshgrid((np.arange(nu) + 0.5) * h, (np.arange(nv) + 0.5) * h, indexing="ij")
    uv = np.stack([u.ravel(), v.ravel()], 1)
    return uv + rng.uniform(-jitter * h, jitter * h, uv.shape)


def plane(size=0.4, h=0.01, jitter=0.3, seed=0, noise=0.0) -> Surface:
    """Square patch [0, size]^2 of z = 0, normal +z; optional Gaussian noise (std, metres) along z."""
    rng = np.random.default_rng(seed)
    n = int(round(size / h))
    uv = _jittered_grid(n, n, h, jitter, rng)
    pos = np.column_stack([uv, noise * rng.standard_normal(len(uv))])
    nrm = np.tile([0.0, 0.0, 1.0], (len(uv), 1))

    def border(p):
        return np.min(np.stack([p[:, 0], size - p[:, 0], p[:, 1], size - p[:, 1]]), axis=0)

    def samples(count, margin, rng):
        return np.column_stack([rng.uniform(margin, size - margin, (count, 2)), np.zeros(count)])

    return Surface(pos.astype(np.float32), nrm.astype(np.float32), h, lambda p: np.abs(p[:, 2]), border, samples)


def sphere(radius=0.15, h=0.01, seed=0) -> Surface:
    """Closed sphere about the origin: a Fibonacci spiral with about h spacing, slightly jittered."""
    rng = np.random.default_rng(seed)
    count = int(4 * np.pi * radius**2 / h**2)
    i = np.arange(count) + 0.5
    z = 1 - 2 * i / count
    # Jitter of about 0.25 h along the surface in both directions.
    z = np.clip(z + rng.uniform(-0.25, 0.25, count) * h / radius * np.sqrt(1 - z * z), -1, 1)
    r = np.sqrt(1 - z * z)
    phi = np.pi * (1 + 5**0.5) * i + rng.uniform(-0.25, 0.25, count) * h / (radius * np.maximum(r, 0.05))
    nrm = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])

    def samples(count, margin, rng):
        d = rng.standard_normal((count, 3))
        return radius * d / np.linalg.norm(d, axis=1, keepdims=True)

    return Surface((radius * nrm).astype(np.float32), nrm.astype(np.float32), h,
                   lambda p: np.abs(np.linalg.norm(p, axis=1) - radius),
                   lambda p: np.full(len(p), np.inf), samples)


def cylinder(radius=0.1, height=0.3, h=0.01, jitter=0.3, seed=0) -> Surface:
    """Open cylinder about the z axis, z in [0, height], outward normals."""
    rng = np.random.default_rng(seed)
    nu = int(round(2 * np.pi * radius / h))
    nv = int(round(height / h))
    uv = _jittered_grid(nu, nv, 2 * np.pi * radius / nu, jitter, rng)
    uv[:, 1] *= (height / nv) / (2 * np.pi * radius / nu)
    theta = uv[:, 0] / radius
    nrm = np.column_stack([np.cos(theta), np.sin(theta), np.zeros_like(theta)])
    pos = np.column_stack([radius * nrm[:, :2], uv[:, 1]])

    def samples(count, margin, rng):
        t = rng.uniform(0, 2 * np.pi, count)
        return np.column_stack([radius * np.cos(t), radius * np.sin(t), rng.uniform(margin, height - margin, count)])

    return Surface(pos.astype(np.float32), nrm.astype(np.float32), h,
                   lambda p: np.abs(np.linalg.norm(p[:, :2], axis=1) - radius),
                   lambda p: np.minimum(p[:, 2], height - p[:, 2]), samples)


def box_corner(size=0.25, h=0.01, jitter=0.3, seed=0) -> Surface:
    """Inside corner of a box: the three faces x=0, y=0, z=0 over [0, size]^2, normals into the box.
    The creases are borders: normal consistency keeps triangles from bridging them."""
    rng = np.random.default_rng(seed)
    n = int(round(size / h))
    parts, normals = [], []
    for axis in range(3):
        uv = _jittered_grid(n, n, h, jitter, rng)
        p = np.zeros((len(uv), 3))
        others = [a for a in range(3) if a != axis]
        p[:, others[0]], p[:, others[1]] = uv[:, 0], uv[:, 1]
        nn = np.zeros((len(uv), 3))
        nn[:, axis] = 1.0
        parts.append(p)
        normals.append(nn)

    def distance(p):
        # Distance to the union of the three quarter planes inside [0, size]^3.
        q = np.clip(p, 0, size)
        d = [np.linalg.norm(p - np.where(np.arange(3) == a, 0.0, q), axis=1) for a in range(3)]
        return np.min(d, axis=0)

    def border(p):
        return np.min(np.stack([np.where(np.abs(p[:, a]) < 1e-6, np.inf, np.minimum(p[:, a], size - p[:, a]))
                                for a in range(3)]), axis=0)

    def samples(count, margin, rng):
        axis = rng.integers(0, 3, count)
        uv = rng.uniform(margin, size - margin, (count, 3))
        uv[np.arange(count), axis] = 0.0
        return uv

    return Surface(np.concatenate(parts).astype(np.float32), np.concatenate(normals).astype(np.float32), h,
                   distance, border, samples)


# ---------------------------------------------------------------------------------------------------
# Mesh checks


def non_manifold_edge_count(faces) -> int:
    return edge_topology(faces)["non_manifold_edges"]


def inconsistent_edge_count(faces) -> int:
    """Interior edges (two faces) not used once in each direction."""
    return edge_topology(faces)["inconsistent_edges"]


def boundary_edges(faces):
    edges, counts, _ = edge_face_counts(faces)
    return edges[counts == 1]


def duplicate_face_count(faces) -> int:
    f = np.sort(np.asarray(faces).reshape(-1, 3), axis=1)
    return len(f) - len(np.unique(f, axis=0))


def face_normals(vertices, faces):
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces).reshape(-1, 3)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-30)


def point_triangle_distance(p, a, b, c):
    """Exact distance from points p (N, 3) to triangles (a, b, c) (N, 3 each), row by row
    (Ericson, Real-Time Collision Detection, 5.1.5)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = np.where(va + vb + vc == 0, 1e-30, va + vb + vc)
    v, w = vb / denom, vc / denom
    closest = a + ab * v[:, None] + ac * w[:, None]  # interior
    # Edge and vertex regions, from least to most specific.
    bc_t = np.clip((d4 - d3) / np.where((d4 - d3) + (d5 - d6) == 0, 1e-30, (d4 - d3) + (d5 - d6)), 0, 1)
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    closest = np.where(on_bc[:, None], b + (c - b) * bc_t[:, None], closest)
    ac_t = np.clip(d2 / np.where(d2 - d6 == 0, 1e-30, d2 - d6), 0, 1)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    closest = np.where(on_ac[:, None], a + ac * ac_t[:, None], closest)
    ab_t = np.clip(d1 / np.where(d1 - d3 == 0, 1e-30, d1 - d3), 0, 1)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    closest = np.where(on_ab[:, None], a + ab * ab_t[:, None], closest)
    closest = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, closest)
    closest = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, closest)
    closest = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, closest)
    return np.linalg.norm(p - closest, axis=1)


def distance_to_mesh(points, vertices, faces, reach):
    """Distance from each point to the nearest face whose centroid lies within `reach` (inf if none)."""
    from scipy.spatial import cKDTree

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces).reshape(-1, 3)
    out = np.full(len(points), np.inf)
    if len(f) == 0:
        return out
    tree = cKDTree(v[f].mean(1))
    for i, near in enumerate(tree.query_ball_point(points, reach)):
        if near:
            near = np.asarray(near)
            p = np.repeat(points[i : i + 1], len(near), 0)
            out[i] = point_triangle_distance(p, v[f[near, 0]], v[f[near, 1]], v[f[near, 2]]).min()
    return out
