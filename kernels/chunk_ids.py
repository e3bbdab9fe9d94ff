"""Kernels of chunk ids (host side: `warpgs.meshing.chunk_ids`): the chunk cube of each face and the chunk it
takes from the table of cubes. Flags and face states: kernels/mesh_store.py."""

import warp as wp

from .mesh_store import CELL_MASK, CELL_OFFSET, FACE_GONE, INSIDE, NO_EDGE

wp.set_module_options({"enable_backward": False})

__all__ = ["face_cells", "chunks_from_table"]


@wp.func
def cell_key(p: wp.vec3, inv_size: float):
    x = wp.int64(wp.floor(p[0] * inv_size)) + CELL_OFFSET
    y = wp.int64(wp.floor(p[1] * inv_size)) + CELL_OFFSET
    z = wp.int64(wp.floor(p[2] * inv_size)) + CELL_OFFSET
    return ((x & CELL_MASK) << wp.int64(42)) | ((y & CELL_MASK) << wp.int64(21)) | (z & CELL_MASK)


@wp.kernel
def face_cells(faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3),
               inv_size: float, keys: wp.array(dtype=wp.int64)):
    """Packed key of the chunk cube holding each live face's centroid (NO_EDGE for other faces)."""
    f = wp.tid()
    key = NO_EDGE
    if state[f] < FACE_GONE:
        c = (pos[faces[f, 0]] + pos[faces[f, 1]] + pos[faces[f, 2]]) / 3.0
        key = cell_key(c, inv_size)
    keys[f] = key


@wp.kernel
def chunks_from_table(keys: wp.array(dtype=wp.int64), table: wp.array2d(dtype=wp.int64), rows: int,
                      faces: wp.array2d(dtype=wp.int32), flags: wp.array(dtype=wp.int32),
                      chunk: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32)):
    """Chunk of each live face from the table of its cube (rows sorted by key: key, chunk id, 1 if the cube's
    own chunk is frozen). A face in a frozen chunk's cube with a vertex inside the frozen surface would
    overlap it and is dropped (the chunk id is then that cube's patch chunk)."""
    f = wp.tid()
    key = keys[f]
    if key == NO_EDGE:
        return
    lo = int(0)
    hi = rows - 1
    while lo < hi:
        mid = (lo + hi) // 2
        if table[mid, 0] < key:
            lo = mid + 1
        else:
            hi = mid
    chunk[f] = int(table[lo, 1])
    if table[lo, 2] != wp.int64(0):
        for e in range(3):
            if (flags[faces[f, e]] & INSIDE) != 0:
                state[f] = FACE_GONE
