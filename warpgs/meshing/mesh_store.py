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
  * stitch and seam repair: old faces touching a core vertex are replaced by the new ones, except in frozen
    chunks; where new faces meet kept ones, clashes are dropped, gaps get a second rebuild and badly shaped
    edges a local remesh (warpgs.meshing.mesh_seam).
Faces belong to the chunk (a cube of `chunk_size` metres) holding their centroid (warpgs.meshing.chunk_ids).

The vertex table and the faces live on the store's device, and an update is a fixed sequence of kernels
over them (see `warpgs.kernels.mesh_store`): passes over every slot and every face, which on a GPU cost
less than keeping indices of the changed region would. The host reads back only counts, the few chunk keys
the new faces fall in, and the per-chunk tallies the `MeshDelta` comes from; only the seam band, when there
is one, goes to the host remesher. The read-only views (chunks, the whole and the finished mesh, the state as
arrays) are in warpgs.meshing.mesh_views.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..config import MeshingConfig
from ..errors import DataError
from ..kernels import mesh_store as mesh_store_kernels
from ..kernels import triangulate as triangulate_kernels
from ..points.knn import NeighbourGrid
from ..scratch import ScratchBuffers
from .chunk_ids import ChunkIds
from .half_edges import open_edges
from .mesh_delta import MeshDelta
from .mesh_seam import SeamRepair
from .mesh_tables import VEC3_TABLES, FaceSet
from .mesh_views import MeshViews
from .remesh import remesh as isotropic_remesh
from .triangulate import Triangulation, TriangulationOptions, Triangulator

__all__ = ["MeshStore"]

CORE_REACH = 3.0  # x max_edge: vertices whose faces may change
CONTEXT_REACH = 4.0  # x max_edge beyond the core: data the core's faces depend on
# A surfel re-triangulates when it moved further than this (x max_edge) in the tangent plane its fan was built
# in, or turned by more than this many degrees; smaller moves leave every fan as it is.
RETRIANGULATE_SHIFT = 0.05
RETRIANGULATE_TURN_DEG = 10.0


class MeshStore(ChunkIds, SeamRepair, MeshViews):
    """Chunked triangle mesh over stored vertices (surfels and mesh-only vertices made by remeshing), kept on
    the store's device; the host keeps the surfel-id-to-slot map, the free slots and the chunk bookkeeping.
    Its chunk ids, its seam repair and its read-only views are the base classes' (each module says which of
    the store's tables it reads and writes)."""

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
        # remesh: a callable with the warpgs.meshing.remesh.remesh contract, None for that one, False for none.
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
        self._faces = FaceSet(*self._face_arrays(0))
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

    def _gather_faces(self, faces: FaceSet, index: wp.array, name: str) -> FaceSet:
        n = index.shape[0]
        out = FaceSet(self._buf.get(name + "_faces", (n, 3), wp.int32), self._buf.get(name + "_chunk", n, wp.int32),
                       self._buf.get(name + "_state", n, wp.int32))
        self._launch(mesh_store_kernels.gather_faces, n, faces.faces, faces.chunk, faces.state, index, 0, out.faces,
                     out.chunk, out.state)
        return out

    def _select(self, faces: FaceSet, state: int, name: str) -> FaceSet:
        """The faces in the given state, in order."""
        flags = self._buf.get(name + "_sel", len(faces), wp.int32)
        self._launch(triangulate_kernels.flag_state, len(faces), faces.state, int(state), flags)
        return self._gather_faces(faces, self._buf.flagged([flags], name + "_idx")[0], name)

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
            self._launch(mesh_store_kernels.remove_surfels, len(gone),
                         self._buf.write("gone", gone.astype(np.int32), wp.int32), self._flags, t["raw"], sites,
                         site_count)
        if n:
            vectors = self._buf.write("surfel_vectors", np.stack([positions, normals, colors]), wp.vec3)
            ints = self._buf.write("surfel_ints", np.stack([slots, changed]).astype(np.int32), wp.int32)
            self._launch(mesh_store_kernels.apply_update, n, ints[0], vectors[0], vectors[1], vectors[2], ints[1],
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

    def _retriangulate(self, sites: wp.array, moved: wp.array, widen: bool) -> tuple[list[FaceSet], wp.array | None]:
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
        self._launch(mesh_store_kernels.site_bounds, sites.shape[0], sites, bounds)
        zone = self._buf.get("zone", count, wp.int32)
        in_context = self._buf.get("in_context", count, wp.int32)
        self._launch(mesh_store_kernels.site_zones, count, self._grid.grid.id, sites, bounds, self._flags, t["pos"],
                     t["raw"], CORE_REACH * R, reach, zone, in_context)
        context = self._buf.flagged([in_context], "context")[0]
        m = context.shape[0]
        tri = self._triangulate_context(context)
        self._held.append(tri)
        self.stats["context" if widen else "widened_context"] = m
        nf = tri.faces.shape[0]
        new = FaceSet(self._buf.get("new_faces", (nf, 3), wp.int32), self._buf.get("new_chunk", nf, wp.int32),
                       self._buf.get("new_state", nf, wp.int32))
        in_new = self._zeros("in_new", count)  # (before the clash filter)
        self._launch(mesh_store_kernels.core_faces, nf, tri.faces, context, zone, new.faces, new.state, in_new)
        self._launch(mesh_store_kernels.take_refined, m, context, tri.vertices, zone, self._flags, t["raw"], t["nrm"],
                     t["anchor"], t["anchor_nrm"], t["pos"], moved)

        # Stored faces touching the core are replaced (outside frozen chunks); kept ones with a vertex among
        # the new faces' may clash with them or share the seam.
        stored = self._faces
        in_local = self._buf.get("in_local", len(stored), wp.int32)
        self._launch(mesh_store_kernels.classify_stored, len(stored), stored.faces, stored.chunk, self._frozen_mask,
                     zone, in_new, stored.state, in_local)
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
            self._launch(mesh_store_kernels.gather_vec3, gap_slots.shape[0], t["pos"], gap_slots, gaps)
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
            self._launch(mesh_store_kernels.gather_vec3, m, self._table[name], context, ctx[name])
        return self._triangulator.run(ctx["raw"], ctx["nrm"])

    def _commit(self, new_sets: list[FaceSet], moved: wp.array) -> MeshDelta:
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
                self._launch(mesh_store_kernels.tally_faces, len(faces), faces.faces, faces.chunk, faces.state,
                             *columns, tally, self._refs, flags[-1])
            indices = self._buf.flagged(flags, "live_index")
            # two buffers in turn: the new faces are gathered from the ones in the other
            self._stored_buffer ^= 1
            total, name = sum(index.shape[0] for index in indices), f"stored{self._stored_buffer}"
            out = FaceSet(self._buf.get(name + "_faces", (total, 3), wp.int32),
                           self._buf.get(name + "_chunk", total, wp.int32),
                           self._buf.get(name + "_state", total, wp.int32))
            offset = 0
            for faces, index in zip(parts, indices):
                self._launch(mesh_store_kernels.gather_faces, index.shape[0], faces.faces, faces.chunk, faces.state,
                             index, offset, out.faces, out.chunk, out.state)
                offset += index.shape[0]
            self._faces = stored = out
            # Slots that no face uses and no surfel holds are freed, so the vertex table stays as large as the
            # mesh and the geometric set are, however many surfel ids a long scan goes through.
            freed = self._buf.get("freed", self._count, wp.int32)
            self._launch(mesh_store_kernels.release_slots, self._count, self._refs, self._flags, tally, chunks, freed)
        self._launch(mesh_store_kernels.flag_moved_chunks, len(stored), stored.faces, stored.chunk, moved, 4, tally)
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

    # ------------------------------------------------------------------------------------- freezing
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
        self._set_flags(verts, mesh_store_kernels.LOCKED)
        self._set_flags(np.flatnonzero(mark), mesh_store_kernels.INSIDE)

    def _set_flags(self, slots: np.ndarray, bits: int) -> None:
        slots = self._buf.write("flag_slots", slots.astype(np.int32), wp.int32)
        self._launch(mesh_store_kernels.set_flags, len(slots), slots, int(bits), self._flags)

    # ------------------------------------------------------------------------------------ checkpoints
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
        for name, bit in (("surfel", mesh_store_kernels.SURFEL), ("used", mesh_store_kernels.USED),
                          ("locked", mesh_store_kernels.LOCKED)):
            flags[:n] |= np.where(np.asarray(d[name], bool), int(bit), 0).astype(np.int32)
        self._flags.assign(flags)
        self._free = np.flatnonzero(flags[:n] & int(mesh_store_kernels.USED) == 0).astype(np.int64)
        self._slot_of_id = np.asarray(d["slot_of_id"], np.int64).copy()
        self._chunk_key = [tuple(int(v) for v in k) for k in d["chunk_keys"]]
        for i, k in enumerate(self._chunk_key):
            self._chunk_id.setdefault(k, i)  # a patch chunk shares its cube's key with the chunk before it
        self._patch = {int(c): int(p) for c, p in d.get("patches", np.zeros((0, 2), np.int64))}
        faces, face_chunks = np.asarray(d["faces"], np.int64).reshape(-1, 3), np.asarray(d["face_chunks"], np.int64)
        self._chunk_faces = np.bincount(face_chunks, minlength=len(self._chunk_key)).astype(np.int64)
        self._faces = FaceSet(self._upload(faces.astype(np.int32), wp.int32),
                               self._upload(face_chunks.astype(np.int32), wp.int32),
                               wp.zeros(len(faces), dtype=wp.int32, device=self.device))
        self._launch(mesh_store_kernels.count_refs, len(faces), self._faces.faces, self._refs)
        frozen = {int(c) for c in d["frozen"]}
        self._sync_frozen_mask()
        self.freeze(frozen)
