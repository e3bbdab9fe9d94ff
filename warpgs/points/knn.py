"""Host side of the hash-grid neighbour queries: grid sizing, validation, and the `knn` entry point.

    idx, dist = knn(points, queries, k=4, radius=0.05)          # (Q, k) int32 / float32, -1 / inf missing
    mean, largest = knn_distance_stats(dist)                     # (Q,) float32, e.g. paper eq. 1

Lengths are metres (the units of the points).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..cpu_parts import CpuParts
from ..kernels import knn as knn_kernels

__all__ = ["MAX_K", "NeighbourGrid", "knn", "knn_distance_stats", "grid_dim_for", "query_neighbours"]

#: Largest k a query row may hold (rows live in the output arrays, so this only bounds the cost).
MAX_K = 32


def grid_dim_for(count: int) -> int:
    """Hash-grid cells per axis for `count` points: about two cells per point along each axis of a cube
    holding them, a power of two in [16, 128]. Cells beyond the grid alias (the hash wraps) and rows drop the
    repeats, so fewer cells cost only visits of aliased cells: 128^3 of them take 16 MiB on the device (each
    cell's start and end), 256^3 took 128 MiB (docs/results/h100/allocations_studio_1200.txt)."""
    want = 2.0 * max(count, 1) ** (1.0 / 3.0)
    return int(min(128, max(16, 2 ** math.ceil(math.log2(want)))))


class NeighbourGrid:
    """A `wp.HashGrid` kept alive between builds (its buffers are reused), sized for a point count."""

    def __init__(self, device, count: int = 0):
        self.device = wp.get_device(device)
        self.dim = 0
        self.grid: wp.HashGrid | None = None
        self.cell = 0.0
        self._ensure(count)

    def _ensure(self, count: int):
        dim = grid_dim_for(count)
        if self.grid is None or dim > self.dim:
            self.grid = wp.HashGrid(dim, dim, dim, device=self.device)
            self.dim = dim

    def build(self, points: wp.array, cell: float):
        """Bin `points` (vec3, metres) into cells of width `cell` metres."""
        if not cell > 0.0 or not math.isfinite(cell):
            raise ValueError(f"hash-grid cell width must be a positive number of metres, got {cell!r}")
        self._ensure(points.shape[0])
        self.cell = float(cell)
        self.grid.build(points, self.cell)

    def check_radius(self, radius: float):
        # A query box wider than the grid visits aliased cells twice: correct (rows drop repeats) but slow.
        if radius > 0.5 * self.cell * self.dim:
            raise ValueError(f"query radius {radius} m exceeds half the hash grid's extent "
                             f"({0.5 * self.cell * self.dim} m); build the grid with larger cells")


def _as_vec3_array(x, device, name: str) -> wp.array:
    if isinstance(x, wp.array):
        if x.dtype != wp.vec3:
            raise ValueError(f"{name} must be a wp.array of wp.vec3, got dtype {x.dtype}")
        return x if device is None or x.device == wp.get_device(device) else x.to(device)
    a = np.asarray(x, dtype=np.float32)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    return wp.array(a, dtype=wp.vec3, device=device)


def knn(points, queries=None, k: int = 4, radius: float = 0.1, *, start_radius: float | None = None,
        exclude_self: bool | None = None, device=None, grid: NeighbourGrid | None = None):
    """The k nearest `points` to each query within `radius` metres.

    points, queries: (N, 3) / (Q, 3) wp.array(vec3) or array-likes; queries=None queries the points
    themselves and then excludes each point from its own list (override with exclude_self).
    start_radius: the first search radius (default radius / 4); it doubles until k are found.
    Returns (idx, dist): wp.array2d (Q, k) int32 and float32, sorted by distance, -1 / +inf where fewer
    than k points lie within radius.
    """
    if not 1 <= int(k) <= MAX_K:
        raise ValueError(f"k must be in [1, {MAX_K}], got {k}")
    if not radius > 0.0:
        raise ValueError(f"radius must be positive (metres), got {radius!r}")
    device = device if device is not None else (points.device if isinstance(points, wp.array) else None)
    pts = _as_vec3_array(points, device, "points")
    device = pts.device
    if queries is None:
        qs = pts
        exclude_self = True if exclude_self is None else exclude_self
    else:
        qs = _as_vec3_array(queries, device, "queries")
        exclude_self = False if exclude_self is None else exclude_self
    if exclude_self and qs.shape[0] != pts.shape[0]:
        raise ValueError("exclude_self needs query i to be point i (same count)")
    start = float(start_radius) if start_radius is not None else 0.25 * float(radius)
    q = qs.shape[0]
    idx = wp.empty((q, int(k)), dtype=wp.int32, device=device)
    dist = wp.empty((q, int(k)), dtype=wp.float32, device=device)
    count = wp.empty(q, dtype=wp.int32, device=device)
    if q == 0:
        return idx, dist
    grid = grid or NeighbourGrid(device, pts.shape[0])
    grid.build(pts, min(start, float(radius)))
    grid.check_radius(float(radius))
    radii = wp.full(q, float(radius), dtype=wp.float32, device=device)
    query_neighbours(device, q, grid, pts, qs, radii, start, int(k), bool(exclude_self), idx, dist, count)
    return idx, dist


_PARTS: dict[str, CpuParts] = {}  # per device: the spans of a query on the CPU's cores


def query_neighbours(device, count: int, grid: NeighbourGrid, points: wp.array, queries: wp.array, radii: wp.array,
                     start_radius: float, k: int, exclude_self: bool, idx: wp.array, dist: wp.array, found: wp.array):
    """The knn_query launch over the first `count` queries, in spans on the CPU's cores (warpgs.cpu_parts):
    rows of idx / dist and found's entries as knn_kernels.knn_query fills them."""
    key = str(device)
    if key not in _PARTS:  # made once per device: a CpuParts owns a thread pool
        _PARTS[key] = CpuParts(device)
    _PARTS[key].spans(count, lambda first, size: wp.launch(knn_kernels.knn_query, dim=size, device=device, inputs=[
        first, grid.grid.id, points, queries, radii, start_radius, k, int(exclude_self)],
        outputs=[idx, dist, found]))


def knn_distance_stats(dist: wp.array, k: int | None = None) -> tuple[wp.array, wp.array]:
    """Per-row mean and max of the first k found distances of a `knn` result (0 where none found)."""
    k = dist.shape[1] if k is None else int(k)
    if not 1 <= k <= dist.shape[1]:
        raise ValueError(f"k must be in [1, {dist.shape[1]}], got {k}")
    mean = wp.empty(dist.shape[0], dtype=wp.float32, device=dist.device)
    largest = wp.empty(dist.shape[0], dtype=wp.float32, device=dist.device)
    if dist.shape[0]:
        wp.launch(knn_kernels.knn_distance_stats, dim=dist.shape[0], device=dist.device,
                  inputs=[dist, k], outputs=[mean, largest])
    return mean, largest
