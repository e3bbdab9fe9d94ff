"""The incremental mesh: spatial chunks with stable ids, re-triangulated only where surfels changed.

    store = MeshStore(config.meshing, device="cuda:0")
    delta = store.update(ids, positions, normals, colors, changed=mask)   # MeshDelta
    for cid, chunk in store.chunks(delta.added + delta.changed).items(): write(chunk)   # MeshChunk
    store.freeze(converged_chunk_ids)                                    # never change again

How an update stays local (lengths in metres; R = `max_edge`, the cap on the triangulation's adaptive
radius and so on every edge):
  * vertex moves: a surfel that moved by less than `RETRIANGULATE_SHIFT` R in its tangent plane and turned by
    less than `RETRIANGULATE_TURN_DEG` since its fan was last built only moves its vertex by the same step
    (most moves during optimisation are along the normal, which changes no fan); the rest are sites.
  * core: stored vertices within 3 R of a changed surfel (new or old position). A surfel's fan depends on
    the data within 2 R (refinement of its neighbours, then the second search) and a face's votes on its
    vertices' fans, so faces with no core vertex would come out the same and are kept as they are.
  * context: surfels within 3 R + 4 R of a change. The context is triangulated (one `Triangulator` call)
    so that every core vertex sees its whole neighbourhood; of the result only faces touching a core
    vertex are used, and core surfels take their refined positions from it.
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
    `warpgs.remesh.remesh`, used by default) with the band vertices that also belong to faces outside
    the band, or to frozen faces, locked; its `vertex_map` maps surviving vertices back to their slots
    and new vertices become mesh-only vertices.
Faces belong to the chunk (a cube of `chunk_size` metres) holding their centroid; chunk ids are assigned
once per cube, in order of first use, and never reused. Frozen chunks are never edited again, and their
vertices never move. Faces that later fill a hole of a frozen chunk (the mapper adds surfels where a frozen
region shows no surface) go to that cube's patch chunk, a chunk with an id of its own that is not frozen;
new faces with a vertex inside the frozen surface (not on its border) are dropped, so nothing overlaps it.

The vertex table and the faces live on the store's device, and an update is a fixed sequence of kernels
over them (see `warpgs.kernels.mesh_store`): passes over every slot and every face, which on a GPU cost
less than keeping indices of the changed region would. The host reads back only counts, the few chunk keys
the new faces fall in, and the per-chunk tallies the `MeshDelta` comes from; only the seam band, when there
is one, goes to the host remesher.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from .arrays import MeshChunk
from .cells import pack_cells, unpack_cells
from .config import MeshingConfig
from .errors import DataError
from .half_edges import edge_clashes, open_edges, without_edge_clashes
from .holes import with_small_holes_filled
from .kernels import mesh_store as msk
from .kernels import triangulate as tk
from .knn import NeighbourGrid
from .margin import open_halfedges, open_halfedges_after, with_boundary_margin
from .mesh_delta import FinishedMesh, MeshDelta
from .remesh import COLLAPSE_RATIO, SPLIT_RATIO
from .remesh import remesh as isotropic_remesh
from .scratch import ScratchBuffers
from .triangulate import Triangulation, TriangulationOptions, Triangulator

__all__ = ["MeshStore"]

CORE_REACH = 3.0  # x max_edge: vertices whose faces may change
CONTEXT_REACH = 4.0  # x max_edge beyond the core: data the core's faces depend on
# A surfel re-triangulates when it moved further than this (x max_edge) in the tangent plane its fan was built
# in, or turned by more than this many degrees; smaller moves leave every fan as it is.
RETRIANGULATE_SHIFT = 0.05
RETRIANGULATE_TURN_DEG = 10.0


VEC3_TABLES = ("raw", "anchor", "anchor_nrm", "pos", "nrm", "col")


@dataclass
class _FaceSet:
    """Faces on the device: (n, 3) slots, their chunk ids and FACE_* states (see warpgs.kernels.mesh_store)."""

    faces: wp.array
    chunk: wp.array
    state: wp.array

    def __len__(self) -> int:
        return int(self.faces.shape[0])


class MeshStore:
    """Chunked triangle mesh over stored vertices (surfels and mesh-only vertices made by remeshing), kept on
    the store's device; the host keeps the surfel-id-to-slot map, the free slots and the chunk bookkeeping."""

    def __init__(self, meshing: MeshingConfig | None = None, *, device=None, max_edge: float | None = None,
                 remesh=None, options: TriangulationOptions | None = None):
        self.meshing = meshing or MeshingConfig()
        max_edge = self.meshing.max_edge if max_edge is None else max_edge
        self.device = wp.get_device(device)
        if not max_edge > 0:
            raise ValueError(f"max_edge must be a positive length in metres, got {max_edge!r}")
        self.max_edge = float(max_edge)
        self.options = options or TriangulationOptions.from_config(self.meshing, max_radius=self.max_edge)
        self.options.max_radius = self.max_edge
        # remesh: a callable with the warpgs.remesh.remesh contract, None for that one, False for none.
        self.remesh = isotropic_remesh if remesh is None else (remesh or None)
        self._triangulator = Triangulator(self.device, self.options)
        # The last update's context triangulations, kept until `release` or the next update: freeing device
        # memory joins all streams, which an update running beside other work should not do before it ends.
        self._held: list[Triangulation] = []
        self._buf = ScratchBuffers(self.device)
        self._grid = NeighbourGrid(self.device)
        #: What the last update did: sites, context surfels, faces the triangulation built, whether it widened
        #: (a second rebuild around the gaps the first left, with its own sites and context), faces remeshed at
        #: the seam.
        self.stats: dict[str, int] = {}
        self._clear()

    def _clear(self):
        # Vertex table (slots). Surfel slots come from surfel ids; mesh-only slots are appended.
        self._slot_of_id = np.full(0, -1, np.int64)
        self._free = np.zeros(0, np.int64)  # free slots below _count, ascending
        self._count = 0
        self._capacity = 0
        self._table = {name: wp.zeros(0, dtype=wp.vec3, device=self.device) for name in VEC3_TABLES}
        self._flags = wp.zeros(0, dtype=wp.int32, device=self.device)
        self._refs = wp.zeros(0, dtype=wp.int32, device=self.device)  # faces using each slot
        # Faces, each with its chunk id, and the chunks.
        self._faces = _FaceSet(*self._face_arrays(0))
        self._stored_buffer = 0  # which of the two scratch face buffers the next commit does not write
        self._chunk_id: dict[tuple[int, int, int], int] = {}
        self._chunk_key: list[tuple[int, int, int]] = []
        self._chunk_faces = np.zeros(0, np.int64)  # face count per chunk id
        self._frozen: set[int] = set()
        self._frozen_mask = wp.zeros(0, dtype=wp.int32, device=self.device)  # per chunk id, on the device
        self._frozen_synced = False
        self._frozen_faces = np.zeros((0, 3), np.int64)  # they never change, so the host keeps a copy
        self._patch: dict[int, int] = {}  # frozen chunk id -> the chunk id of its cube's patch (see _editable)
        self._wp_meshes = {}  # (device alias, finished) -> (wp.Mesh, its points, its indices)

    def _face_arrays(self, n: int):
        return (wp.empty((n, 3), dtype=wp.int32, device=self.device), wp.empty(n, dtype=wp.int32, device=self.device),
                wp.empty(n, dtype=wp.int32, device=self.device))

    # ---------------------------------------------------------------------------------------- helpers
    def _launch(self, kernel, dim: int, *args):
        if dim:
            wp.launch(kernel, dim=dim, device=self.device, inputs=list(args))

    def _upload(self, a: np.ndarray, dtype) -> wp.array:
        return wp.array(a, dtype=dtype, device=self.device)

    def _zeros(self, name: str, shape, dtype=wp.int32) -> wp.array:
        a = self._buf.get(name, shape, dtype)
        a.zero_()
        return a

    def _gather_faces(self, faces: _FaceSet, index: wp.array, name: str) -> _FaceSet:
        n = index.shape[0]
        out = _FaceSet(self._buf.get(name + "_faces", (n, 3), wp.int32), self._buf.get(name + "_chunk", n, wp.int32),
                       self._buf.get(name + "_state", n, wp.int32))
        self._launch(msk.gather_faces, n, faces.faces, faces.chunk, faces.state, index, 0, out.faces, out.chunk,
                     out.state)
        return out

    def _select(self, faces: _FaceSet, state: int, name: str) -> _FaceSet:
        """The faces in the given state, in order."""
        flags = self._buf.get(name + "_sel", len(faces), wp.int32)
        self._launch(tk.flag_state, len(faces), faces.state, int(state), flags)
        return self._gather_faces(faces, self._buf.flagged([flags], name + "_idx")[0], name)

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
        self._launch(msk.gather_vertices, n, index, t["pos"], t["nrm"], t["col"], self._flags, vectors, flags)
        pos, nrm, col = self._buf.read(vectors)
        return pos, nrm, col, self._buf.read(flags)

    # ----------------------------------------------------------------------------------- vertex table
    def _grow(self, need: int):
        if need <= self._capacity:
            return
        cap = max(need, 2 * self._capacity, 1024)
        for name, old in self._table.items():
            new = wp.zeros(cap, dtype=wp.vec3, device=self.device)
            wp.copy(new, old, count=self._capacity)
            self._table[name] = new
        for name in ("_flags", "_refs"):
            new = wp.zeros(cap, dtype=wp.int32, device=self.device)
            wp.copy(new, getattr(self, name), count=self._capacity)
            setattr(self, name, new)
        self._capacity = cap

    def _slots_for(self, ids: np.ndarray) -> np.ndarray:
        """Slots of surfel ids, allocating slots for ids seen for the first time."""
        if len(ids) and ids.max() >= len(self._slot_of_id):
            grown = np.full(max(int(ids.max()) + 1, 2 * len(self._slot_of_id)), -1, np.int64)
            grown[: len(self._slot_of_id)] = self._slot_of_id
            self._slot_of_id = grown
        slots = self._slot_of_id[ids]
        fresh = np.unique(ids[slots < 0])
        if len(fresh):
            self._slot_of_id[fresh] = self._new_slots(len(fresh))
            slots = self._slot_of_id[ids]
        return slots

    def _new_slots(self, count: int) -> np.ndarray:
        """`count` unused slots: freed ones first (lowest first, so a resumed run allocates alike), then new."""
        free, self._free = self._free[:count], self._free[count:]
        extra = count - len(free)
        self._grow(self._count + extra)
        slots = np.concatenate([free, np.arange(self._count, self._count + extra)])
        self._count += extra
        return slots

    # ----------------------------------------------------------------------------------------- chunks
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

    def _assign_chunks(self, new: _FaceSet) -> None:
        """Chunk ids of the live new faces (the cube holding the centroid, made on first use), the patch chunk
        where the cube's chunk is frozen; faces there with a vertex inside the frozen surface are dropped."""
        n = len(new)
        keys = self._buf.get("cell_keys", n, wp.int64)
        self._launch(msk.face_cells, n, new.faces, new.state, self._table["pos"], 1.0 / self.meshing.chunk_size,
                     keys)
        packed = np.sort(self._buf.read(keys))
        packed = packed[np.r_[True, packed[1:] != packed[:-1]]]
        packed = packed[packed != int(msk.NO_EDGE)]
        if len(packed) == 0:
            return
        cids = self._ids_for_packed(packed, create=True)
        in_frozen = np.isin(cids, list(self._frozen))
        table = np.stack([packed, self._editable(cids), in_frozen]).T.astype(np.int64)
        self._launch(msk.chunks_from_table, n, keys, self._buf.write("chunk_table", table, wp.int64), len(table),
                     new.faces, self._flags, new.chunk, new.state)
        self._sync_frozen_mask()

    # ----------------------------------------------------------------------------------------- update
    def update(self, ids, positions, normals, colors, changed=None, removed=None) -> MeshDelta:
        """Bring the mesh up to date with the geometric set of the region a frame touched.

        ids: (N,) non-negative int surfel ids (stable across calls). positions, normals, colors: (N, 3)
        metres / unit / RGB. changed: (N,) bool, the surfels that are new or moved (default: all).
        removed: ids that left the geometric set. Returns the chunks this update touched."""
        ids = np.asarray(ids, dtype=np.int64).reshape(-1)
        n = len(ids)
        arrays = []
        for name, a in (("positions", positions), ("normals", normals), ("colors", colors)):
            a = np.asarray(a, dtype=np.float32)
            if a.shape != (n, 3):
                raise DataError(f"mesh update: {name} must have shape ({n}, 3), got {a.shape}")
            if not np.isfinite(a).all():
                raise DataError(f"mesh update: {name} holds NaN or infinite values")
            arrays.append(a)
        positions, normals, colors = arrays
        if n and ids.min() < 0:
            raise DataError("mesh update: surfel ids must be non-negative")
        changed = np.ones(n, bool) if changed is None else np.asarray(changed, bool).reshape(-1)
        if changed.shape != (n,):
            raise DataError(f"mesh update: changed must have shape ({n},), got {changed.shape}")
        removed = np.asarray([] if removed is None else removed, dtype=np.int64).reshape(-1)

        # A removed id no longer owns its slot: faces that stay (frozen ones) keep it as a mesh-only vertex,
        # and a surfel that later comes with the same id gets another slot.
        known = removed[removed < len(self._slot_of_id)]
        gone = self._slot_of_id[known]
        gone = gone[gone >= 0]
        self._slot_of_id[known] = -1
        slots = self._slots_for(ids)
        self.release()
        self.stats = {"sites": 0, "context": 0, "faces_built": 0, "widened": 0, "widened_sites": 0,
                      "widened_context": 0, "band_faces": 0}
        if n == 0 and len(gone) == 0:
            return MeshDelta()
        # Write the surfels into their slots; those whose fans may change give sites (old and new positions,
        # and those of removed surfels): where the mesh is rebuilt.
        moved = self._zeros("moved", self._count)
        sites = self._buf.get("sites", 2 * n + len(gone), wp.vec3)
        site_count = self._zeros("site_count", 1)
        t = self._table
        if len(gone):
            self._launch(msk.remove_surfels, len(gone), self._buf.write("gone", gone.astype(np.int32), wp.int32),
                         self._flags, t["raw"], sites, site_count)
        if n:
            vectors = self._buf.write("surfel_vectors", np.stack([positions, normals, colors]), wp.vec3)
            ints = self._buf.write("surfel_ints", np.stack([slots, changed]).astype(np.int32), wp.int32)
            self._launch(msk.apply_update, n, ints[0], vectors[0], vectors[1], vectors[2], ints[1],
                         RETRIANGULATE_SHIFT * self.max_edge,
                         float(np.cos(np.radians(RETRIANGULATE_TURN_DEG))), self._flags, t["raw"], t["anchor"],
                         t["anchor_nrm"], t["pos"], t["nrm"], t["col"], moved, sites, site_count)
        count = int(self._buf.read(site_count)[0])
        if count == 0:
            return self._commit([], moved)
        new_sets, gaps = self._retriangulate(sites[:count], moved, widen=True)
        delta = self._commit(new_sets, moved)
        if gaps is not None:  # a second, local rebuild with the gaps' vertices as its sites
            self.stats["widened"] = 1
            new_sets, _ = self._retriangulate(gaps, moved, widen=False)
            delta = delta.then(self._commit(new_sets, moved))
        return delta

    def release(self) -> None:
        """Free what the last update kept of its temporaries (see `_held`); the next update does it anyway."""
        self._held = []

    def _retriangulate(self, sites: wp.array, moved: wp.array, widen: bool) -> tuple[list[_FaceSet], wp.array | None]:
        """Rebuild the faces around `sites` (positions where surfels appeared, moved or left); `moved` flags the
        slots whose vertices moved this update. Marks the stored faces it replaces FACE_GONE and returns the
        new face sets, and with `widen` the positions of the gaps the new faces leave against kept ones (kept
        faces that no longer match their surfels, which moved a little without a rebuild; None: no gap), for a
        second rebuild around them alone (`update`); that one remeshes what is left, this one does not."""
        R = self.max_edge
        t, count = self._table, self._count
        self.stats["sites" if widen else "widened_sites"] = sites.shape[0]
        reach = (CORE_REACH + CONTEXT_REACH) * R
        self._grid.build(sites, CORE_REACH * R)
        bounds = self._buf.get("site_bounds", 6, wp.float32)
        bounds[:3].fill_(np.inf)
        bounds[3:].fill_(-np.inf)
        self._launch(msk.site_bounds, sites.shape[0], sites, bounds)
        zone = self._buf.get("zone", count, wp.int32)
        in_context = self._buf.get("in_context", count, wp.int32)
        self._launch(msk.site_zones, count, self._grid.grid.id, sites, bounds, self._flags, t["pos"], t["raw"],
                     CORE_REACH * R, reach, zone, in_context)
        context = self._buf.flagged([in_context], "context")[0]
        m = context.shape[0]
        tri = self._triangulate_context(context)
        self._held.append(tri)
        self.stats["context" if widen else "widened_context"] = m
        nf = tri.faces.shape[0]
        new = _FaceSet(self._buf.get("new_faces", (nf, 3), wp.int32), self._buf.get("new_chunk", nf, wp.int32),
                       self._buf.get("new_state", nf, wp.int32))
        in_new = self._zeros("in_new", count)  # (before the clash filter)
        self._launch(msk.core_faces, nf, tri.faces, context, zone, new.faces, new.state, in_new)
        self._launch(msk.take_refined, m, context, tri.vertices, zone, self._flags, t["raw"], t["nrm"], t["anchor"],
                     t["anchor_nrm"], t["pos"], moved)

        # Stored faces touching the core are replaced (outside frozen chunks); kept ones with a vertex among
        # the new faces' may clash with them or share the seam.
        stored = self._faces
        in_local = self._buf.get("in_local", len(stored), wp.int32)
        self._launch(msk.classify_stored, len(stored), stored.faces, stored.chunk, self._frozen_mask, zone, in_new,
                     stored.state, in_local)
        # near new ones, replaced
        local = self._gather_faces(stored, self._buf.flagged([in_local], "local_index")[0], "local")
        # New faces: drop seam conflicts with kept faces (and among themselves) and faces over a frozen surface;
        # faces that fill a hole of a frozen chunk go to its patch chunk.
        self._drop_clashes(local, new)
        if len(new):
            self._assign_chunks(new)
        self.stats["faces_built"] += len(new)
        defects, gap_slots, defect_count = self._seam_tests(local, new)
        if widen and gap_slots.shape[0]:
            gaps = self._buf.get("gap_sites", gap_slots.shape[0], wp.vec3)
            self._launch(msk.gather_vec3, gap_slots.shape[0], t["pos"], gap_slots, gaps)
            return [new], gaps
        sets = [new]
        if self.remesh is not None and defect_count:
            sets.append(self._remesh_seam(new, defects, moved))
        return sets, None

    def _triangulate_context(self, context: wp.array) -> Triangulation:
        """The triangulation of the context surfels' raw means and normals."""
        m = context.shape[0]
        ctx = {}
        for name in ("raw", "nrm"):
            ctx[name] = self._buf.get("ctx_" + name, m, wp.vec3)
            self._launch(msk.gather_vec3, m, self._table[name], context, ctx[name])
        return self._triangulator.run(ctx["raw"], ctx["nrm"])

    def _drop_clashes(self, local: _FaceSet, new: _FaceSet) -> None:
        """Mark FACE_GONE the new faces that share a directed half-edge with a kept face near them (the live
        faces of `local`) or with an earlier new face (an overlap, a flipped orientation or a repeat), so that
        the union stays edge-manifold and consistently oriented; the first of two clashing faces wins."""
        total = 3 * (len(local) + len(new))
        if len(new) == 0:
            return
        keys = self._buf.get("clash_keys", 2 * total, wp.int64)
        values = self._buf.get("clash_values", 2 * total, wp.int32)
        self._launch(msk.halfedge_keys, len(local), local.faces, local.state, 0, keys, values)
        self._launch(msk.halfedge_keys, len(new), new.faces, new.state, len(local), keys, values)
        wp.utils.radix_sort_pairs(keys, values, total)  # stable: kept faces first, then new ones in order
        self._launch(msk.mark_clashes, total, keys, values, len(local), new.state)

    def _seam_tests(self, local: _FaceSet, new: _FaceSet):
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
        self._launch(msk.mark_vertices, len(new), new.faces, new.state, in_new)
        self._launch(msk.mark_vertices, len(local), local.faces, local.state, in_near)
        total = 3 * (len(local) + len(new))
        if len(new):
            keys = self._buf.get("seam_keys", 2 * total, wp.int64)
            values = self._buf.get("seam_values", 2 * total, wp.int32)
            offset = 0
            # tags by face state: bit 1 there after the stitch, bit 2 there before
            for faces, tags in ((local, wp.vec4i(0, 3, 2, 0)), (new, wp.vec4i(1, 1, 0, 0))):
                self._launch(msk.seam_edge_keys, len(faces), faces.faces, faces.state, tags, in_new, in_near, offset,
                             keys, values)
                offset += len(faces)
            wp.utils.radix_sort_pairs(keys, values, total)
            lengths = self._zeros("seam_lengths", 2, wp.float32)
            self._launch(msk.sum_edge_lengths, total, keys, values, self._table["pos"], lengths)
            self._launch(msk.seam_runs, total, keys, values, total, self._table["pos"], lengths, SPLIT_RATIO,
                         COLLAPSE_RATIO, in_new, in_near, gaps, defects, listed[0], listed[1], counts)
        gap_count, defect_count = self._buf.read(counts).tolist()
        return defects, listed[0][:gap_count], defect_count

    def _remesh_seam(self, new: _FaceSet, defects: wp.array, moved: wp.array) -> _FaceSet:
        """Hand the seam band (faces within two rings of the seam's defect vertices, see `_seam_tests`) to the
        remesher: those faces become FACE_BAND, and the returned face set replaces them. The band is small
        (the faces along one seam) and each remeshing pass reads back its counts: on a GPU the launches and
        round trips cost more than the work, so it is read back and remeshed on the CPU."""
        stored, count = self._faces, self._count
        near = self._zeros("band_near", count)  # the defects and their one-ring
        in_band = self._zeros("in_band", count)
        for marked, take, ring in ((defects, 0, near), (near, 1, in_band)):
            for faces in (stored, new):
                self._launch(msk.mark_around, len(faces), faces.faces, faces.chunk, self._frozen_mask, marked, take,
                             faces.state, ring)
        # read() copies: on a CPU numpy() is a view of the scratch array, which the next part would overwrite
        band = np.concatenate([self._buf.read(self._select(f, msk.FACE_BAND, "band").faces) for f in
                               (stored, new)]).astype(np.int64)
        outside = []  # live faces with a band vertex: only they can clash with the band or lock its vertices
        for faces in (stored, new):
            flags = self._buf.get("outside_flags", len(faces), wp.int32)
            self._launch(msk.touching_flags, len(faces), faces.faces, faces.state, in_band, flags)
            touching = self._gather_faces(faces, self._buf.flagged([flags], "outside_idx")[0], "outside")
            outside.append(self._buf.read(touching.faces))
        outside = np.concatenate(outside).astype(np.int64)
        band = without_edge_clashes(band, outside)
        self.stats["band_faces"] = len(band)
        if len(band) == 0:
            return _FaceSet(*self._face_arrays(0))
        verts, local = np.unique(band, return_inverse=True)
        local = local.reshape(-1, 3)
        in_outside = np.zeros(count, bool)
        in_outside[outside.ravel()] = True
        p, nrm, col, flags = self._vertex_data(verts)
        locked = in_outside[verts] | (flags & int(msk.LOCKED) != 0)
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
        self._launch(msk.write_remeshed, len(slot), ints[0], ints[1], vectors[0], vectors[1], vectors[2], self._flags,
                     t["raw"], t["pos"], t["nrm"], t["col"], moved)
        keep = ~edge_clashes(slot[out_f], outside)
        faces = slot[out_f[keep]]
        cids = self._editable(self._ids_for_keys(self._chunk_keys(out_v[out_f[keep]].mean(1)), create=True))
        self._sync_frozen_mask()
        return _FaceSet(self._buf.write("remeshed_faces", faces.astype(np.int32), wp.int32),
                        self._buf.write("remeshed_chunks", cids.astype(np.int32), wp.int32),
                        self._zeros("remeshed_state", len(faces)))

    def _commit(self, new_sets: list[_FaceSet], moved: wp.array) -> MeshDelta:
        """Replace the stored faces marked FACE_GONE or FACE_BAND by the live faces of `new_sets`, free the slots
        nothing uses any more, and report the chunks whose faces or vertex positions changed."""
        stored, dev = self._faces, self.device
        if moved.shape[0] < self._count:  # the remesher made vertices
            grown = wp.zeros(self._count, dtype=wp.int32, device=dev)
            wp.copy(grown, moved)
            moved = grown
        # Per chunk: removed count and hash sum, added count and hash sum, a moved vertex; faces the same
        # before and after (count and order-free hash) do not count as a change. The last row counts the
        # freed slots.
        chunks = len(self._chunk_key)
        tally = self._zeros("tally", (chunks + 1, 5), wp.int64)
        freed = None
        if new_sets:
            parts = [stored, *new_sets]
            flags = []
            for i, faces in enumerate(parts):
                flags.append(self._buf.get(f"live{i}", len(faces), wp.int32))
                columns = (-1, 0) if i == 0 else (2, -1)  # stored faces that go, new faces that come
                self._launch(msk.tally_faces, len(faces), faces.faces, faces.chunk, faces.state, *columns, tally,
                             self._refs, flags[-1])
            indices = self._buf.flagged(flags, "live_index")
            # two buffers in turn: the new faces are gathered from the ones in the other
            self._stored_buffer ^= 1
            total, name = sum(index.shape[0] for index in indices), f"stored{self._stored_buffer}"
            out = _FaceSet(self._buf.get(name + "_faces", (total, 3), wp.int32),
                           self._buf.get(name + "_chunk", total, wp.int32),
                           self._buf.get(name + "_state", total, wp.int32))
            offset = 0
            for faces, index in zip(parts, indices):
                self._launch(msk.gather_faces, index.shape[0], faces.faces, faces.chunk, faces.state, index, offset,
                             out.faces, out.chunk, out.state)
                offset += index.shape[0]
            self._faces = stored = out
            # Slots that no face uses and no surfel holds are freed, so the vertex table stays as large as the
            # mesh and the geometric set are, however many surfel ids a long scan goes through.
            freed = self._buf.get("freed", self._count, wp.int32)
            self._launch(msk.release_slots, self._count, self._refs, self._flags, tally, chunks, freed)
        self._launch(msk.flag_moved_chunks, len(stored), stored.faces, stored.chunk, moved, 4, tally)
        rows = self._buf.read(tally)
        if freed is not None and rows[chunks, 0]:
            self._free = np.union1d(self._free, self._buf.read(freed[: rows[chunks, 0]]).astype(np.int64))
        delta = MeshDelta()
        rows = rows[:chunks]
        for cid in np.flatnonzero(rows.any(1)).tolist():
            removed, removed_hash, added, added_hash, was_moved = rows[cid].tolist()
            if cid in self._frozen or (removed == added and removed_hash == added_hash and not was_moved):
                continue
            old = int(self._chunk_faces[cid])
            self._chunk_faces[cid] = now = old - removed + added
            if now:
                (delta.added if old == 0 else delta.changed).append(cid)
            elif old:
                delta.removed.append(cid)
        self._wp_meshes = {}
        return delta

    # ---------------------------------------------------------------------------------------- queries
    @property
    def edit_reach(self) -> float:
        """How far (metres) from a surfel that changes an update may replace faces: the core's reach, and the
        length of a face across it."""
        return (CORE_REACH + 1.0) * self.max_edge

    def freeze(self, chunk_ids) -> None:
        """Chunks whose faces and vertex positions never change again. Freeze only chunks that no surfel still
        changing lies within `edit_reach` of: faces such a surfel's rebuild would replace stay as they are in a
        frozen chunk, and the new faces beside them then leave gaps (which the update widens and remeshes)."""
        fresh = []
        for cid in np.asarray(list(chunk_ids), np.int64).tolist():
            if not 0 <= cid < len(self._chunk_key):
                raise KeyError(f"no mesh chunk with id {cid}")
            if cid not in self._frozen:
                fresh.append(cid)
        if not fresh:
            return
        self._frozen.update(fresh)
        self._frozen_synced = False
        self._sync_frozen_mask()
        faces = self._faces_of(fresh)
        if len(faces) == 0:
            return
        # Their vertices are locked; those that no open edge of the frozen faces reaches are inside the frozen
        # surface (new faces there would overlap it). Only vertices of the newly frozen faces can change.
        self._frozen_faces = np.concatenate([self._frozen_faces, faces])
        verts = np.unique(faces)
        mark = np.zeros(self._count, bool)
        mark[verts] = True
        incident = self._frozen_faces[mark[self._frozen_faces].any(1)]
        mark[open_edges(incident).ravel()] = False
        self._set_flags(verts, msk.LOCKED)
        self._set_flags(np.flatnonzero(mark), msk.INSIDE)

    def _set_flags(self, slots: np.ndarray, bits: int) -> None:
        slots = self._buf.write("flag_slots", slots.astype(np.int32), wp.int32)
        self._launch(msk.set_flags, len(slots), slots, int(bits), self._flags)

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
            self._launch(msk.chunk_flags, len(faces), faces.chunk, selected, flags)
            faces = self._gather_faces(faces, self._buf.flagged([flags], "chunk_idx")[0], "chunk")
        f = self._buf.read(faces.faces).astype(np.int64).reshape(-1, 3)
        c = self._buf.read(faces.chunk).astype(np.int64)
        order = np.argsort(c, kind="stable")
        return f[order], c[order]

    def chunk_ids_at(self, points: np.ndarray, create: bool = True) -> np.ndarray:
        """Chunk id of the cube holding each point (metres), so other per-chunk data (surfels, freezing) uses
        the mesh's ids; create=False gives -1 for cubes that have no id yet."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0, np.int64)
        ids = self._ids_for_keys(self._chunk_keys(points), create)
        self._sync_frozen_mask()
        return ids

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
        (meshing.max_hole_edges, warpgs.holes), then the boundary margin of what stays open
        (meshing.boundary_margin, warpgs.margin)."""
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

    # ------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole store as a flat dict of NumPy arrays: vertex table, chunk keys in id order, faces per chunk
        (concatenated, with their chunk ids) and the frozen chunk ids. `load_state_dict` restores it exactly."""
        n = self._count
        faces, face_chunks = self._faces_and_chunks()
        flags = self._flags.numpy()[:n]
        return {
            "count": np.array(n), "slot_of_id": self._slot_of_id.copy(),
            **{name: self._table[name].numpy()[:n] for name in VEC3_TABLES},
            "surfel": flags & int(msk.SURFEL) != 0, "used": flags & int(msk.USED) != 0,
            "locked": flags & int(msk.LOCKED) != 0,
            "chunk_keys": np.asarray(self._chunk_key, np.int64).reshape(-1, 3),
            "faces": faces, "face_chunks": face_chunks,
            "frozen": np.asarray(sorted(self._frozen), np.int64),
            "patches": np.asarray(sorted(self._patch.items()), np.int64).reshape(-1, 2),
        }

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned."""
        n = int(d["count"])
        self._clear()
        self._grow(n)
        self._count = n
        for name in VEC3_TABLES:
            self._table[name].assign(np.concatenate([np.asarray(d[name], np.float32).reshape(-1, 3),
                                                     np.zeros((self._capacity - n, 3), np.float32)]))
        flags = np.zeros(self._capacity, np.int32)
        for name, bit in (("surfel", msk.SURFEL), ("used", msk.USED), ("locked", msk.LOCKED)):
            flags[:n] |= np.where(np.asarray(d[name], bool), int(bit), 0).astype(np.int32)
        self._flags.assign(flags)
        self._free = np.flatnonzero(flags[:n] & int(msk.USED) == 0).astype(np.int64)
        self._slot_of_id = np.asarray(d["slot_of_id"], np.int64).copy()
        self._chunk_key = [tuple(int(v) for v in k) for k in d["chunk_keys"]]
        for i, k in enumerate(self._chunk_key):
            self._chunk_id.setdefault(k, i)  # a patch chunk shares its cube's key with the chunk before it
        self._patch = {int(c): int(p) for c, p in d.get("patches", np.zeros((0, 2), np.int64))}
        faces, face_chunks = np.asarray(d["faces"], np.int64).reshape(-1, 3), np.asarray(d["face_chunks"], np.int64)
        self._chunk_faces = np.bincount(face_chunks, minlength=len(self._chunk_key)).astype(np.int64)
        self._faces = _FaceSet(self._upload(faces.astype(np.int32), wp.int32),
                               self._upload(face_chunks.astype(np.int32), wp.int32),
                               wp.zeros(len(faces), dtype=wp.int32, device=self.device))
        self._launch(msk.count_refs, len(faces), self._faces.faces, self._refs)
        frozen = {int(c) for c in d["frozen"]}
        self._sync_frozen_mask()
        self.freeze(frozen)
