"""Read-only views of the mesh store: its chunks, the whole mesh as stored and as a run writes it (small holes
closed, the boundary margin), a wp.Mesh of either, and the whole store as arrays for a checkpoint.

MeshViews is a base of warpgs.meshing.mesh_store.MeshStore and reads its tables: the stored faces and their chunks, the
vertex table, the surfel-id-to-slot map and the chunk bookkeeping. Reading changes nothing of the mesh.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..arrays import MeshChunk
from ..kernels import mesh_store as mesh_store_kernels
from ..kernels import mesh_views as mesh_views_kernels
from .holes import with_small_holes_filled
from .margin import open_halfedges, open_halfedges_after, with_boundary_margin
from .mesh_delta import FinishedMesh
from .mesh_tables import VEC3_TABLES

__all__ = ["MeshViews"]


class MeshViews:
    """What the store's mesh looks like, read back from its device."""

    def _vertex_data(self, slots: np.ndarray):
        """(positions, normals, colours, flags) of the given slots, read back."""
        n = len(slots)
        if n == 0:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32), \
                np.zeros(0, np.int32)
        index = self._buf.write("vertex_index", slots.astype(np.int32), wp.int32)
        vectors = self._buf.get("vertex_vectors", (3, n), wp.vec3)
        flags = self._buf.get("vertex_flags", n, wp.int32)
        t = self._table
        self._launch(mesh_views_kernels.gather_vertices, n, index, t["pos"], t["nrm"], t["col"], self._flags, vectors,
                     flags)
        pos, nrm, col = self._buf.read(vectors)
        return pos, nrm, col, self._buf.read(flags)

    def _faces_of(self, cids) -> np.ndarray:
        """(F, 3) int64 slots of the faces of the given chunks, in store order."""
        return self._faces_and_chunks(cids)[0]

    def _faces_and_chunks(self, cids=None) -> tuple[np.ndarray, np.ndarray]:
        """Faces (slots) and their chunk ids, of the given chunks (default all), ordered by chunk id."""
        faces = self._faces
        if cids is not None:
            selected = np.zeros(max(len(self._chunk_key), 1), np.int32)
            selected[np.asarray(list(cids), np.int64)] = 1
            flags = self._buf.get("chunk_sel", len(faces), wp.int32)
            selected = self._buf.write("chunk_selected", selected, wp.int32)
            self._launch(mesh_views_kernels.chunk_flags, len(faces), faces.chunk, selected, flags)
            faces = self._gather_faces(faces, self._buf.flagged([flags], "chunk_idx")[0], "chunk")
        f = self._buf.read(faces.faces).astype(np.int64).reshape(-1, 3)
        c = self._buf.read(faces.chunk).astype(np.int64)
        order = np.argsort(c, kind="stable")
        return f[order], c[order]

    @property
    def frozen(self) -> frozenset[int]:
        return frozenset(self._frozen)

    def chunk_ids(self) -> list[int]:
        """Ids of the non-empty chunks."""
        return np.flatnonzero(self._chunk_faces).tolist()

    def triangle_count(self) -> int:
        return len(self._faces)

    def chunk_bounds(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        """(min corner, max corner) of chunk `cid` in metres."""
        lo = np.asarray(self._chunk_key[cid], np.float64) * self.meshing.chunk_size
        return lo, lo + self.meshing.chunk_size

    def chunk(self, cid: int) -> MeshChunk:
        """The mesh of one chunk with its own compact vertex arrays (vertices on chunk borders repeat)."""
        return self.chunks([cid])[cid]

    def chunks(self, cids) -> dict[int, MeshChunk]:
        """`chunk(cid)` for several chunks, read back together."""
        cids = [int(c) for c in cids]
        for cid in cids:
            if not 0 <= cid < len(self._chunk_key):
                raise KeyError(f"no mesh chunk with id {cid}")
        faces, chunk = self._faces_and_chunks(cids)
        verts, local = np.unique(faces, return_inverse=True)
        pos, nrm, col, _ = self._vertex_data(verts)
        local = local.reshape(-1, 3)
        out = {}
        starts = np.searchsorted(chunk, cids, side="left")
        ends = np.searchsorted(chunk, cids, side="right")
        for cid, lo, hi in zip(cids, starts, ends):
            used, index = np.unique(local[lo:hi], return_inverse=True)
            out[cid] = MeshChunk(pos[used], index.reshape(-1, 3).astype(np.int32), nrm[used], col[used])
        return out

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The whole map as stored: (vertices (V, 3), faces (F, 3) int32, normals (V, 3), colors (V, 3))."""
        faces, _ = self._faces_and_chunks()
        verts, local = np.unique(faces, return_inverse=True)
        pos, nrm, col, _ = self._vertex_data(verts)
        return pos, local.reshape(-1, 3).astype(np.int32), nrm, col

    def finished_mesh(self) -> FinishedMesh:
        """The whole map as a run writes it: the stored faces, then faces closing its small holes
        (meshing.max_hole_edges, warpgs.meshing.holes), then the boundary margin of what stays open
        (meshing.boundary_margin, warpgs.meshing.margin)."""
        stored = self.mesh()
        open_edges = open_halfedges(stored[1])  # found once: the hole faces only close some of them
        filled = with_small_holes_filled(*stored, self.max_edge, self.meshing.normal_consistency,
                                         self.meshing.max_hole_edges, open_edges=open_edges[0])
        final = with_boundary_margin(*filled, self.meshing.boundary_margin, device=self.device,
                                     open_edges=open_halfedges_after(*open_edges, filled[1][len(stored[1]):]))
        return FinishedMesh(*final, hole_faces=len(filled[1]) - len(stored[1]),
                            margin_faces=len(final[1]) - len(filled[1]))

    def surfel_faces(self) -> np.ndarray:
        """All faces as (F, 3) surfel ids (-1 for mesh-only vertices), for tests and diagnostics."""
        faces, _ = self._faces_and_chunks()
        id_of_slot = np.full(self._count, -1, np.int64)
        valid = self._slot_of_id >= 0
        id_of_slot[self._slot_of_id[valid]] = np.nonzero(valid)[0]
        return id_of_slot[faces]

    def wp_mesh(self, device=None, finished: bool = True) -> wp.Mesh:
        """The whole map as a run writes it (`finished_mesh`), or with finished=False the triangulation alone
        (`mesh`: no hole faces or margin, and none of their host work), as a `wp.Mesh` (for ray casts and
        collision queries); each kept until the next update changes the mesh."""
        device = wp.get_device(device or self.device)
        key = (device.alias, bool(finished))
        if key not in self._wp_meshes:
            v, f, _, _ = self.finished_mesh().arrays() if finished else self.mesh()
            points = wp.array(v, dtype=wp.vec3, device=device)
            indices = wp.array(np.asarray(f, np.int32).ravel(), dtype=wp.int32, device=device)
            self._wp_meshes[key] = (wp.Mesh(points=points, indices=indices), points, indices)
        return self._wp_meshes[key][0]

    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole store as a flat dict of NumPy arrays: vertex table, chunk keys in id order, faces per chunk
        (concatenated, with their chunk ids) and the frozen chunk ids. `load_state_dict` restores it exactly."""
        n = self._count
        faces, face_chunks = self._faces_and_chunks()
        flags = self._flags.numpy()[:n]
        return {
            "count": np.array(n), "slot_of_id": self._slot_of_id.copy(),
            **{name: self._table[name].numpy()[:n] for name in VEC3_TABLES},
            "surfel": flags & int(mesh_store_kernels.SURFEL) != 0, "used": flags & int(mesh_store_kernels.USED) != 0,
            "locked": flags & int(mesh_store_kernels.LOCKED) != 0,
            "chunk_keys": np.asarray(self._chunk_key, np.int64).reshape(-1, 3),
            "faces": faces, "face_chunks": face_chunks,
            "frozen": np.asarray(sorted(self._frozen), np.int64),
            "patches": np.asarray(sorted(self._patch.items()), np.int64).reshape(-1, 2),
        }
