"""Packed integer cells agree with NumPy's row-wise unique."""

import numpy as np


def test_packed_cells_round_trip_and_sort_like_rows():
    from warpgs.cells import pack_cells, unique_cells, unpack_cells

    rng = np.random.default_rng(0)
    cells = rng.integers(-2**20, 2**20, (500, 3))
    cells[250:] = cells[:250]  # repeats
    np.testing.assert_array_equal(unpack_cells(pack_cells(cells)), cells)
    uniq, inverse, counts = unique_cells(cells, return_counts=True)
    ref_uniq, ref_inverse, ref_counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(uniq, ref_uniq)
    np.testing.assert_array_equal(inverse, ref_inverse.reshape(-1))
    np.testing.assert_array_equal(counts, ref_counts)
