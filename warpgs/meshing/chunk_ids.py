"""The mesh store's chunks: which chunk id each cube of space has and where new faces go.

Faces belong to the chunk (a cube of `chunk_size` metres) holding their centroid; chunk ids are assigned
once per cube, in order of first use, and never reused. Frozen chunks are never edited again, and their
vertices never move. Faces that later fill a hole of a frozen chunk (the mapper adds surfels where a frozen
region shows no surface) go to that cube's patch chunk, a chunk with an id of its own that is not frozen;
new faces with a vertex inside the frozen surface (not on its border) are dropped, so nothing overlaps it.

ChunkIds is a base of warpgs.meshing.mesh_store.MeshStore and works on its tables: the chunk bookkeeping (`_chunk_id`,
`_chunk_key`, `_chunk_faces`, `_frozen`, `_patch`, the device's `_frozen_mask`) and, to place new faces, the
vertex positions and flags.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..cells import pack_cells, unpack_cells
from ..kernels import chunk_ids as chunk_ids_kernels
from ..kernels import mesh_store as mesh_store_kernels
from .mesh_tables import FaceSet

__all__ = ["ChunkIds"]


class ChunkIds:
    """Chunk ids by cube of `meshing.chunk_size` metres, made in order of first use and never reused."""

    def _chunk_keys(self, points: np.ndarray) -> np.ndarray:
        return np.floor(points / self.meshing.chunk_size).astype(np.int64)

    def _new_chunk(self, key: tuple[int, int, int]) -> int:
        cid = len(self._chunk_key)
        self._chunk_key.append(key)
        self._chunk_faces = np.append(self._chunk_faces, 0)
        return cid

    def _ids_for_packed(self, packed: np.ndarray, create: bool) -> np.ndarray:
        """Chunk ids of unique packed cube keys (`warpgs.cells`), -1 for cubes without one unless `create`."""
        ids = []
        for k in map(tuple, unpack_cells(packed).tolist()):
            cid = self._chunk_id.get(k, -1)
            if cid < 0 and create:
                cid = self._chunk_id[k] = self._new_chunk(k)
            ids.append(cid)
        return np.asarray(ids, np.int64)

    def _ids_for_keys(self, keys: np.ndarray, create: bool) -> np.ndarray:
        packed, inverse = np.unique(pack_cells(keys), return_inverse=True)
        return self._ids_for_packed(packed, create)[inverse.reshape(-1)]

    def _editable(self, cids: np.ndarray) -> np.ndarray:
        """The chunk ids with each frozen one replaced by its patch chunk: a chunk of the same cube, made on
        first use and never frozen by the mapper, that takes the faces filling the frozen chunk's holes."""
        out = cids.copy()
        for cid in np.unique(cids).tolist():
            patch = cid
            while patch in self._frozen:
                if patch not in self._patch:
                    self._patch[patch] = self._new_chunk(self._chunk_key[patch])
                patch = self._patch[patch]
            out[cids == cid] = patch
        return out

    def _sync_frozen_mask(self):
        """The device copy of the frozen flags per chunk id, brought up to date when chunks were made or frozen."""
        if self._frozen_mask.shape[0] == max(len(self._chunk_key), 1) and self._frozen_synced:
            return
        mask = np.zeros(max(len(self._chunk_key), 1), np.int32)
        mask[list(self._frozen)] = 1
        self._frozen_mask = self._buf.write("frozen_mask", mask, wp.int32)  # in place: no free mid-update
        self._frozen_synced = True

    def _assign_chunks(self, new: FaceSet) -> None:
        """Chunk ids of the live new faces (the cube holding the centroid, made on first use), the patch chunk
        where the cube's chunk is frozen; faces there with a vertex inside the frozen surface are dropped."""
        n = len(new)
        keys = self._buf.get("cell_keys", n, wp.int64)
        self._launch(chunk_ids_kernels.face_cells, n, new.faces, new.state, self._table["pos"],
                     1.0 / self.meshing.chunk_size, keys)
        packed = np.sort(self._buf.read(keys))
        packed = packed[np.r_[True, packed[1:] != packed[:-1]]]
        packed = packed[packed != int(mesh_store_kernels.NO_EDGE)]
        if len(packed) == 0:
            return
        cids = self._ids_for_packed(packed, create=True)
        in_frozen = np.isin(cids, list(self._frozen))
        table = np.stack([packed, self._editable(cids), in_frozen]).T.astype(np.int64)
        self._launch(chunk_ids_kernels.chunks_from_table, n, keys, self._buf.write("chunk_table", table, wp.int64),
                     len(table), new.faces, self._flags, new.chunk, new.state)
        self._sync_frozen_mask()

    def chunk_ids_at(self, points: np.ndarray, create: bool = True) -> np.ndarray:
        """Chunk id of the cube holding each point (metres), so other per-chunk data (surfels, freezing) uses
        the mesh's ids; create=False gives -1 for cubes that have no id yet."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0, np.int64)
        ids = self._ids_for_keys(self._chunk_keys(points), create)
        self._sync_frozen_mask()
        return ids
