"""Seam repair: where a local rebuild's new faces meet the faces the mesh store keeps.

  * stitch: old faces touching a core vertex are replaced by the new ones, except in frozen chunks. A new
    face that shares a directed half-edge with a kept face (a seam conflict: overlap or flipped
    orientation) is dropped, so the union stays edge-manifold and consistently oriented. Where new faces
    meet kept ones (the seam: vertices both share) and leave a gap (an edge open now that was not before:
    the kept faces there belong to surfels that moved a little without a rebuild), the first rebuild is
    committed and a second one runs with the gaps' vertices alone as its sites, which replaces those kept faces
    too (its context is the gaps' neighbourhood, not the first one's again).
  * seam remesh: where the stitch made an edge (one the mesh did not have) that the remesher would split or
    collapse, or a gap is still left, the faces within two rings of those defects (the band) are handed to
    `remesh(vertices, faces, region=free, target_length=, iterations=, attributes=)` (the contract of
    `warpgs.meshing.remesh.remesh`, used by default) with the band vertices that also belong to faces outside
    the band, or to frozen faces, locked; its `vertex_map` maps surviving vertices back to their slots
    and new vertices become mesh-only vertices.

SeamRepair is a base of warpgs.meshing.mesh_store.MeshStore and works on its tables: the stored faces, the vertex table
and the frozen mask, through the store's scratch buffers.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import mesh_seam as mesh_seam_kernels
from ..kernels import mesh_store as mesh_store_kernels
from .half_edges import edge_clashes, without_edge_clashes
from .mesh_tables import FaceSet
from .remesh import COLLAPSE_RATIO, SPLIT_RATIO

__all__ = ["SeamRepair"]


class SeamRepair:
    """The seam steps of MeshStore.update: drop clashing new faces, find gaps and bad edges, remesh the band."""

    def _drop_clashes(self, local: FaceSet, new: FaceSet) -> None:
        """Mark FACE_GONE the new faces that share a directed half-edge with a kept face near them (the live
        faces of `local`) or with an earlier new face (an overlap, a flipped orientation or a repeat), so that
        the union stays edge-manifold and consistently oriented; the first of two clashing faces wins."""
        total = 3 * (len(local) + len(new))
        if len(new) == 0:
            return
        keys = self._buf.get("clash_keys", 2 * total, wp.int64)
        values = self._buf.get("clash_values", 2 * total, wp.int32)
        self._launch(mesh_seam_kernels.halfedge_keys, len(local), local.faces, local.state, 0, keys, values)
        self._launch(mesh_seam_kernels.halfedge_keys, len(new), new.faces, new.state, len(local), keys, values)
        wp.utils.radix_sort_pairs(keys, values, total)  # stable: kept faces first, then new ones in order
        self._launch(mesh_seam_kernels.mark_clashes, total, keys, values, len(local), new.state)

    def _seam_tests(self, local: FaceSet, new: FaceSet):
        """Where the stitch fails at the seam (the vertices the surviving new faces share with kept ones):
        (defect flags (slots,), gap slots, defect count). A gap: an edge open after the stitch that was not
        open before (the new faces do not reach a kept face they should). A defect: a gap, or an edge the
        stitch made that the remesher would split or collapse (outside [COLLAPSE_RATIO, SPLIT_RATIO] x the
        mean edge length at the seam). Only faces with a seam vertex can hold such an edge; kept faces count
        both after and before the stitch, new ones after, replaced ones before."""
        count = self._count
        marks = self._zeros("seam_marks", (4, count))  # one memset for the four flag rows
        in_new, in_near, gaps, defects = marks[0], marks[1], marks[2], marks[3]
        listed = self._buf.get("seam_listed", (2, count), wp.int32)
        counts = self._zeros("seam_counts", 2)
        self._launch(mesh_seam_kernels.mark_vertices, len(new), new.faces, new.state, in_new)
        self._launch(mesh_seam_kernels.mark_vertices, len(local), local.faces, local.state, in_near)
        total = 3 * (len(local) + len(new))
        if len(new):
            keys = self._buf.get("seam_keys", 2 * total, wp.int64)
            values = self._buf.get("seam_values", 2 * total, wp.int32)
            offset = 0
            # tags by face state: bit 1 there after the stitch, bit 2 there before
            for faces, tags in ((local, wp.vec4i(0, 3, 2, 0)), (new, wp.vec4i(1, 1, 0, 0))):
                self._launch(mesh_seam_kernels.seam_edge_keys, len(faces), faces.faces, faces.state, tags, in_new,
                             in_near, offset, keys, values)
                offset += len(faces)
            wp.utils.radix_sort_pairs(keys, values, total)
            lengths = self._zeros("seam_lengths", 2, wp.float32)
            self._launch(mesh_seam_kernels.sum_edge_lengths, total, keys, values, self._table["pos"], lengths)
            self._launch(mesh_seam_kernels.seam_runs, total, keys, values, total, self._table["pos"], lengths,
                         SPLIT_RATIO, COLLAPSE_RATIO, in_new, in_near, gaps, defects, listed[0], listed[1], counts)
        gap_count, defect_count = self._buf.read(counts).tolist()
        return defects, listed[0][:gap_count], defect_count

    def _remesh_seam(self, new: FaceSet, defects: wp.array, moved: wp.array) -> FaceSet:
        """Hand the seam band (faces within two rings of the seam's defect vertices, see `_seam_tests`) to the
        remesher: those faces become FACE_BAND, and the returned face set replaces them. The band is small
        (the faces along one seam) and each remeshing pass reads back its counts: on a GPU the launches and
        round trips cost more than the work, so it is read back and remeshed on the CPU."""
        stored, count = self._faces, self._count
        near = self._zeros("band_near", count)  # the defects and their one-ring
        in_band = self._zeros("in_band", count)
        for marked, take, ring in ((defects, 0, near), (near, 1, in_band)):
            for faces in (stored, new):
                self._launch(mesh_seam_kernels.mark_around, len(faces), faces.faces, faces.chunk, self._frozen_mask,
                             marked, take, faces.state, ring)
        # read() copies: on a CPU numpy() is a view of the scratch array, which the next part would overwrite
        band = np.concatenate([self._buf.read(self._select(f, mesh_store_kernels.FACE_BAND, "band").faces) for f in
                               (stored, new)]).astype(np.int64)
        outside = []  # live faces with a band vertex: only they can clash with the band or lock its vertices
        for faces in (stored, new):
            flags = self._buf.get("outside_flags", len(faces), wp.int32)
            self._launch(mesh_seam_kernels.touching_flags, len(faces), faces.faces, faces.state, in_band, flags)
            touching = self._gather_faces(faces, self._buf.flagged([flags], "outside_idx")[0], "outside")
            outside.append(self._buf.read(touching.faces))
        outside = np.concatenate(outside).astype(np.int64)
        band = without_edge_clashes(band, outside)
        self.stats["band_faces"] = len(band)
        if len(band) == 0:
            return FaceSet(*self._face_arrays(0))
        verts, local = np.unique(band, return_inverse=True)
        local = local.reshape(-1, 3)
        in_outside = np.zeros(count, bool)
        in_outside[outside.ravel()] = True
        p, nrm, col, flags = self._vertex_data(verts)
        locked = in_outside[verts] | (flags & int(mesh_store_kernels.LOCKED) != 0)
        target = float(np.mean(np.linalg.norm(p[local] - p[np.roll(local, 1, axis=1)], axis=2)))
        result = self.remesh(p.copy(), local.astype(np.int32), region=~locked, target_length=target,
                             iterations=self.meshing.remesh_iterations, attributes={"normals": nrm, "colors": col},
                             device="cpu")
        out_v = np.asarray(result.vertices, np.float32).reshape(-1, 3)
        out_f = np.asarray(result.faces, np.int64).reshape(-1, 3)
        # Surviving input vertices keep their slots (free ones may have moved); new ones get slots.
        slot = np.full(len(out_v), -1, np.int64)
        survived = result.vertex_map >= 0
        slot[result.vertex_map[survived]] = verts[survived]
        fresh = slot < 0
        if fresh.any():
            slot[fresh] = self._new_slots(int(fresh.sum()))
        t = self._table
        ints = self._buf.write("remeshed_ints", np.stack([slot, fresh]).astype(np.int32), wp.int32)
        vectors = self._buf.write("remeshed_vectors", np.stack([out_v, result.attributes["normals"],
                                                                 result.attributes["colors"]]).astype(np.float32),
                                  wp.vec3)
        self._launch(mesh_seam_kernels.write_remeshed, len(slot), ints[0], ints[1], vectors[0], vectors[1], vectors[2],
                     self._flags, t["raw"], t["pos"], t["nrm"], t["col"], moved)
        keep = ~edge_clashes(slot[out_f], outside)
        faces = slot[out_f[keep]]
        cids = self._editable(self._ids_for_keys(self._chunk_keys(out_v[out_f[keep]].mean(1)), create=True))
        self._sync_frozen_mask()
        return FaceSet(self._buf.write("remeshed_faces", faces.astype(np.int32), wp.int32),
                        self._buf.write("remeshed_chunks", cids.astype(np.int32), wp.int32),
                        self._zeros("remeshed_state", len(faces)))
