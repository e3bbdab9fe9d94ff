"""Kernels of the mesh store's read-only views (host side: `warpgs.meshing.mesh_views`): its vertices gathered
by slot and the faces of selected chunks. Flags: kernels/mesh_store.py."""

import warp as wp

wp.set_module_options({"enable_backward": False})

__all__ = ["gather_vertices", "chunk_flags"]


@wp.kernel
def gather_vertices(index: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3), nrm: wp.array(dtype=wp.vec3),
                    col: wp.array(dtype=wp.vec3), flags: wp.array(dtype=wp.int32), out: wp.array2d(dtype=wp.vec3),
                    out_flags: wp.array(dtype=wp.int32)):
    """Rows 0, 1, 2 of `out`: position, normal and colour of each indexed slot; its flags in out_flags."""
    i = wp.tid()
    s = index[i]
    out[0, i] = pos[s]
    out[1, i] = nrm[s]
    out[2, i] = col[s]
    out_flags[i] = flags[s]


@wp.kernel
def chunk_flags(chunk: wp.array(dtype=wp.int32), selected: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.int32)):
    f = wp.tid()
    out[f] = selected[chunk[f]]
