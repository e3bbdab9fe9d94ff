"""What the mesh store keeps on its device besides the kernels' flags: face sets and the vertex table's columns."""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

__all__ = ["FaceSet", "VEC3_TABLES"]

# The vertex table's vec3 columns, one entry per slot: the surfel's mean as given (raw), where and how it was
# when its fan was last built (anchor, anchor_nrm), the vertex (pos, after refinement), its normal and colour.
VEC3_TABLES = ("raw", "anchor", "anchor_nrm", "pos", "nrm", "col")


@dataclass
class FaceSet:
    """Faces on the device: (n, 3) slots, their chunk ids and FACE_* states (see warpgs.kernels.mesh_store)."""

    faces: wp.array
    chunk: wp.array
    state: wp.array

    def __len__(self) -> int:
        return int(self.faces.shape[0])
