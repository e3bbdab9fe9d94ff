"""Integer cells (chunks of the mesh, freezing regions) packed into one int64 each.

NumPy's row-wise `np.unique(..., axis=0)` sorts structured views and is slow on the hundreds of thousands of
rows a map has; one int64 per cell sorts and hashes fast. 21 bits per axis hold cell indices in
[-2**20, 2**20): a million cells each way, 1000 km at the default 1 m chunks.
"""

from __future__ import annotations

import numpy as np

__all__ = ["pack_cells", "unpack_cells", "unique_cells"]

_OFFSET = 1 << 20
_MASK = (1 << 21) - 1


def pack_cells(cells: np.ndarray) -> np.ndarray:
    """(N, 3) integer cells -> (N,) int64."""
    c = np.asarray(cells, np.int64).reshape(-1, 3) + _OFFSET
    return (c[:, 0] << 42) | (c[:, 1] << 21) | c[:, 2]


def unpack_cells(packed: np.ndarray) -> np.ndarray:
    """Inverse of pack_cells: (N,) int64 -> (N, 3) int64."""
    p = np.asarray(packed, np.int64)
    return np.stack([(p >> 42) & _MASK, (p >> 21) & _MASK, p & _MASK], axis=1) - _OFFSET


def unique_cells(cells: np.ndarray, return_counts: bool = False):
    """Like np.unique(cells, axis=0, return_inverse=True[, return_counts]): (unique cells, inverse[, counts]),
    unique cells in the order of their packed keys."""
    result = np.unique(pack_cells(cells), return_inverse=True, return_counts=return_counts)
    return (unpack_cells(result[0]), result[1].reshape(-1), *result[2:])
