"""Scratch buffers: reused arrays and views, and host round trips through the pinned buffers."""

import numpy as np
import warp as wp

from warpgs.scratch import ScratchBuffers


def test_write_then_read_gives_the_host_arrays_back(device):
    buf = ScratchBuffers(device)
    rng = np.random.default_rng(0)
    arrays = [(rng.integers(-5, 5, 17).astype(np.int32), wp.int32),
              (rng.integers(0, 1 << 40, (4, 3)).astype(np.int64), wp.int64),
              (rng.normal(size=(2, 5, 3)).astype(np.float32), wp.vec3)]
    for round_ in range(2):  # the second round reuses every buffer
        for i, (a, dtype) in enumerate(arrays):
            a = a + round_
            on_device = buf.write(f"a{i}", a, dtype)
            assert on_device.device == wp.get_device(device)
            np.testing.assert_array_equal(buf.read(on_device), a)
            np.testing.assert_array_equal(on_device.numpy(), a)
    # A read is a copy: later writes to the same buffers do not change it.
    first = buf.read(buf.write("a0", arrays[0][0], wp.int32))
    buf.write("a0", arrays[0][0] * 0, wp.int32)
    np.testing.assert_array_equal(first, arrays[0][0])


def test_views_are_reused_only_for_the_same_shape(device):
    buf = ScratchBuffers(device)
    a = buf.get("x", 10, wp.int32)
    assert buf.get("x", 10, wp.int32) is a
    b = buf.get("x", 6, wp.int32)
    assert b.shape == (6,) and b.ptr == a.ptr  # the same memory, a shorter view
    c = buf.get("x", 30, wp.int32)  # grows
    assert c.shape == (30,) and buf.get("x", 30, wp.int32) is c


def test_a_multi_row_array_reuses_its_memory_when_its_rows_change_length(device):
    """Sized by element count: a (3, n) array whose n varies keeps one allocation while it fits (reallocating
    would free the old one, which on a GPU joins the streams)."""
    buf = ScratchBuffers(device)
    a = buf.get("rows", (3, 40), wp.vec3)
    b = buf.get("rows", (3, 25), wp.vec3)
    assert b.shape == (3, 25) and b.ptr == a.ptr and b.is_contiguous
    c = buf.get("rows", (2, 60), wp.vec3)
    assert c.shape == (2, 60) and c.ptr == a.ptr
    values = np.arange(2 * 60 * 3, dtype=np.float32).reshape(2, 60, 3)
    np.testing.assert_array_equal(buf.read(buf.write("rows", values, wp.vec3)), values)
    assert buf.get("rows", (4, 60), wp.vec3).shape == (4, 60)  # grows
    assert buf.get("rows", (3, 25), wp.int32).dtype == wp.int32  # another dtype replaces the array
