"""The incremental mesh: spatial chunks with stable ids, re-triangulated only where surfels changed.

    store = MeshStore(config.meshing, device="cuda:0")
    delta = store.update(ids, positions, normals, colors, changed=mask)   # MeshDelta
    for cid in delta.added + delta.changed: write(store.chunk(cid))     # MeshChunk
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
    the kept faces there belong to surfels that moved a little without a rebuild), the rebuild runs once
    more with the gap's vertices as sites, which replaces those kept faces too.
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

Host work per update is proportional to the touched chunks (NumPy, no Python loop over surfels); the
triangulation runs on the device.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from .arrays import MeshChunk
from .cells import pack_cells, unique_cells, unpack_cells
from .config import MeshingConfig
from .errors import DataError
from .knn import knn
from .remesh import COLLAPSE_RATIO, SPLIT_RATIO
from .remesh import remesh as isotropic_remesh
from .triangulate import Triangulator, TriangulationOptions

__all__ = ["MeshDelta", "MeshStore"]

CORE_REACH = 3.0  # x max_edge: vertices whose faces may change
CONTEXT_REACH = 4.0  # x max_edge beyond the core: data the core's faces depend on
# A surfel re-triangulates when it moved further than this (x max_edge) in the tangent plane its fan was built
# in, or turned by more than this many degrees; smaller moves leave every fan as it is.
RETRIANGULATE_SHIFT = 0.05
RETRIANGULATE_TURN_DEG = 10.0


@dataclass
class MeshDelta:
    """Chunk ids touched by one update: added (became non-empty), changed (faces or vertex positions
    changed), removed (became empty). Fetch the content with `MeshStore.chunk(id)`."""

    added: list[int] = field(default_factory=list)
    changed: list[int] = field(default_factory=list)
    removed: list[int] = field(default_factory=list)

    def __bool__(self) -> bool:
        return bool(self.added or self.changed or self.removed)


def _edge_keys(faces: np.ndarray) -> np.ndarray:
    """Directed half-edge keys (u << 32 | v) of (F, 3) int64 faces, shape (F, 3)."""
    f = faces.astype(np.int64)
    return np.stack([(f[:, 0] << 32) | f[:, 1], (f[:, 1] << 32) | f[:, 2], (f[:, 2] << 32) | f[:, 0]], axis=1)


def _edge_ids(edges: np.ndarray) -> np.ndarray:
    """Keys (u << 32 | v) of (E, 2) vertex pairs."""
    return (edges[:, 0].astype(np.int64) << 32) | edges[:, 1]


def _undirected_edges(faces: np.ndarray) -> np.ndarray:
    """The three edges of each (F, 3) face as (3F, 2) vertex pairs, smaller vertex first."""
    return np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)


def _open_edges(faces: np.ndarray) -> np.ndarray:
    """Undirected edges (E, 2), smaller vertex first, that only one of the (F, 3) faces has."""
    edges = _undirected_edges(faces)
    _, first, count = np.unique(_edge_ids(edges), return_index=True, return_counts=True)
    return edges[first[count == 1]]


def _same_faces(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two (F, 3) face arrays hold the same faces, in any order and rotation."""
    if len(a) != len(b):
        return False
    a, b = np.sort(a, axis=1), np.sort(b, axis=1)
    return np.array_equal(a[np.lexsort(a.T[::-1])], b[np.lexsort(b.T[::-1])])


def _without_edge_clashes(faces: np.ndarray, kept: np.ndarray) -> np.ndarray:
    """`faces` less those that share a directed half-edge with a `kept` face or with an earlier face of
    `faces` (an overlap, a flipped orientation or a repeat), so that the union stays edge-manifold and
    consistently oriented; the first of two clashing faces wins."""
    if len(faces) == 0:
        return faces
    if len(kept):
        # only kept faces with two vertices among those of `faces` can share an edge with them (cheap to find)
        mine = np.zeros(int(max(faces.max(), kept.max())) + 1, bool)
        mine[faces.ravel()] = True
        kept = kept[mine[kept].sum(1) >= 2]
    # One stable sort of the kept faces' half-edges followed by the new ones': every half-edge that is not the
    # first of its key repeats a kept or an earlier half-edge.
    keys = np.concatenate([_edge_keys(kept).ravel(), _edge_keys(faces).ravel()])
    order = np.argsort(keys, kind="stable")
    later = order[1:][keys[order[1:]] == keys[order[:-1]]] - 3 * len(kept)
    clash = np.zeros(len(faces), bool)
    clash[later[later >= 0] // 3] = True
    return faces[~clash]


def _grouped(cids: np.ndarray, faces: np.ndarray) -> dict[int, np.ndarray]:
    """The faces of each chunk id, in their given order."""
    order = np.argsort(cids, kind="stable")
    uniq, starts = np.unique(cids[order], return_index=True)
    return dict(zip(uniq.tolist(), np.split(faces[order], starts[1:])))


class MeshStore:
    """Chunked triangle mesh over stored vertices (surfels and mesh-only vertices made by remeshing)."""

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
        # Vertex table (slots). Surfel slots come from surfel ids; mesh-only slots are appended.
        self._slot_of_id = np.full(0, -1, np.int64)
        self._raw = np.zeros((0, 3), np.float32)  # surfel means as given (triangulation input)
        self._anchor = np.zeros((0, 3), np.float32)  # surfel mean when its fan was last built
        self._anchor_nrm = np.zeros((0, 3), np.float32)  # and its normal then
        self._pos = np.zeros((0, 3), np.float32)  # vertex positions (refined means)
        self._nrm = np.zeros((0, 3), np.float32)
        self._col = np.zeros((0, 3), np.float32)
        self._surfel = np.zeros(0, bool)  # slot is a surfel currently in the geometric set
        self._used = np.zeros(0, bool)  # slot holds a vertex (surfel or mesh-only)
        self._locked = np.zeros(0, bool)  # vertex of a frozen face: never moves
        self._refs = np.zeros(0, np.int64)  # faces using the slot: a slot no face uses and no surfel holds is free
        self._count = 0
        # Chunks.
        self._chunk_id: dict[tuple[int, int, int], int] = {}
        self._chunk_key: list[tuple[int, int, int]] = []
        self._faces: dict[int, np.ndarray] = {}  # chunk id -> (F, 3) int64 slots
        self._frozen: set[int] = set()
        self._patch: dict[int, int] = {}  # frozen chunk id -> the chunk id of its cube's patch (see _editable)
        self._wp_mesh = None

    # ----------------------------------------------------------------------------------- vertex table
    def _grow(self, need: int):
        cap = len(self._raw)
        if need <= cap:
            return
        cap = max(need, 2 * cap, 1024)
        for name, fill in (("_raw", 0.0), ("_anchor", 0.0), ("_anchor_nrm", 0.0), ("_pos", 0.0), ("_nrm", 0.0),
                           ("_col", 0.0)):
            old = getattr(self, name)
            new = np.full((cap, 3), fill, np.float32)
            new[: len(old)] = old
            setattr(self, name, new)
        for name in ("_surfel", "_used", "_locked", "_refs"):
            old = getattr(self, name)
            new = np.zeros(cap, old.dtype)
            new[: len(old)] = old
            setattr(self, name, new)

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
        free = np.flatnonzero(~self._used[: self._count])[:count]
        extra = count - len(free)
        self._grow(self._count + extra)
        slots = np.concatenate([free, np.arange(self._count, self._count + extra)])
        self._count += extra
        return slots

    def _release(self, slots: np.ndarray) -> None:
        """Free the given slots that no face uses and no surfel holds, so the vertex table stays as large as
        the mesh and the geometric set are, however many surfel ids a long scan goes through."""
        slots = np.unique(slots)
        slots = slots[(self._refs[slots] == 0) & ~self._surfel[slots]]
        self._used[slots] = False
        self._locked[slots] = False

    # ----------------------------------------------------------------------------------------- chunks
    def _chunk_keys(self, points: np.ndarray) -> np.ndarray:
        return np.floor(points / self.meshing.chunk_size).astype(np.int64)

    def _ids_for_keys(self, keys: np.ndarray, create: bool) -> np.ndarray:
        out = np.empty(len(keys), np.int64)
        uniq, inverse = unique_cells(keys)
        ids = []
        for k in map(tuple, uniq.tolist()):
            cid = self._chunk_id.get(k, -1)
            if cid < 0 and create:
                cid = len(self._chunk_key)
                self._chunk_id[k] = cid
                self._chunk_key.append(k)
            ids.append(cid)
        out[:] = np.asarray(ids, np.int64)[inverse.ravel()]
        return out

    def _chunks_near(self, points: np.ndarray, reach: float) -> np.ndarray:
        """Existing chunk ids of the cubes that the boxes of half-side `reach` around the points overlap."""
        if len(points) == 0:
            return np.zeros(0, np.int64)
        # The points' bounding box within each cube they lie in, grown by `reach`, and the cubes it overlaps.
        packed = pack_cells(self._chunk_keys(points))
        order = np.argsort(packed, kind="stable")
        packed = packed[order]
        starts = np.flatnonzero(np.r_[True, packed[1:] != packed[:-1]])
        lo = self._chunk_keys(np.minimum.reduceat(points[order], starts, axis=0) - reach)
        hi = self._chunk_keys(np.maximum.reduceat(points[order], starts, axis=0) + reach)
        span = hi - lo + 1
        offsets = np.stack(np.meshgrid(*[np.arange(s) for s in span.max(0)], indexing="ij"), -1).reshape(-1, 3)
        inside = np.all(offsets[None] < span[:, None], axis=2)
        cells = (lo[:, None] + offsets[None])[inside]
        ids = self._ids_for_keys(unpack_cells(np.unique(pack_cells(cells))), create=False)
        return np.unique(ids[ids >= 0])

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

        # Where changes happened: old and new positions of changed surfels, positions of removed ones.
        known = removed[removed < len(self._slot_of_id)]
        gone = self._slot_of_id[known]
        gone = gone[gone >= 0]
        # A removed id no longer owns its slot: faces that stay (frozen ones) keep it as a mesh-only vertex,
        # and a surfel that later comes with the same id gets another slot.
        self._slot_of_id[known] = -1
        self._surfel[gone] = False
        slots = self._slots_for(ids)
        normals = normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        stays = changed & self._keeps_fan(slots, positions, normals)
        follow = stays & ~self._locked[slots]  # vertices of frozen faces never move
        shifted = slots[follow]
        self._pos[shifted] += positions[follow] - self._raw[shifted]
        rebuild = changed & ~stays
        was = slots[rebuild][self._surfel[slots[rebuild]]]
        sites = np.concatenate([positions[rebuild], self._raw[was], self._raw[gone]])
        self._raw[slots] = positions
        self._nrm[slots] = normals
        self._col[slots] = colors
        fresh = ~self._used[slots]
        self._pos[slots[fresh]] = positions[fresh]
        self._surfel[slots] = True
        self._used[slots] = True
        if len(sites):
            delta = self._retriangulate(sites, shifted)
        elif len(shifted):
            delta = self._commit({}, {}, shifted)
        else:
            return MeshDelta()
        self._release(gone)
        return delta

    def _keeps_fan(self, slots: np.ndarray, positions: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Which surfels (already in the set) moved so little since their fan was built that it still holds:
        less than RETRIANGULATE_SHIFT max_edge in that fan's tangent plane, less than RETRIANGULATE_TURN_DEG."""
        step = positions - self._anchor[slots]
        n0 = self._anchor_nrm[slots]
        tangential = step - np.sum(step * n0, axis=1, keepdims=True) * n0
        return (self._surfel[slots]
                & (np.linalg.norm(tangential, axis=1) <= RETRIANGULATE_SHIFT * self.max_edge)
                & (np.sum(normals * n0, axis=1) >= np.cos(np.radians(RETRIANGULATE_TURN_DEG))))

    def _near_sites(self, sites: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """Used slots within `reach` of any site, and their distance to the nearest site."""
        # (padded by max_edge: a vertex's position and raw mean differ by its refinement)
        lo, hi = sites.min(0) - reach - self.max_edge, sites.max(0) + reach + self.max_edge
        pos = self._pos[: self._count]
        # one axis at a time, each on the survivors of the last (most vertices fail the first test)
        cand = np.flatnonzero((pos[:, 0] >= lo[0]) & (pos[:, 0] <= hi[0]))
        for axis in (1, 2):
            p = pos[cand, axis]
            cand = cand[(p >= lo[axis]) & (p <= hi[axis])]
        cand = cand[self._used[cand]]
        if len(cand) == 0:
            return cand, np.zeros(0, np.float32)
        # Distance from both the vertex position and the raw mean, whichever is nearer.
        q = np.concatenate([self._pos[cand], self._raw[cand]])
        _, d = knn(wp.array(sites, dtype=wp.vec3, device=self.device), wp.array(q, dtype=wp.vec3, device=self.device),
                   k=1, radius=reach, start_radius=min(reach, 4.0 * self.max_edge))
        d = d.numpy()[:, 0]
        d = np.minimum(d[: len(cand)], d[len(cand):])
        keep = d <= reach
        return cand[keep], d[keep]

    def _retriangulate(self, sites: np.ndarray, shifted: np.ndarray, widened: bool = False) -> MeshDelta:
        """Rebuild the faces around `sites` (positions where surfels appeared, moved or left); `shifted`: slots
        whose vertices already moved this update. Where the new faces leave a gap against kept ones (kept faces
        that no longer match their surfels, which moved a little without a rebuild), the rebuild runs once more
        with the gap's vertices as sites too, so that those faces are rebuilt as well (`widened`)."""
        R = self.max_edge
        region, dist = self._near_sites(sites, (CORE_REACH + CONTEXT_REACH) * R)
        core_mask = np.zeros(self._count, bool)
        core_mask[region[dist <= CORE_REACH * R]] = True
        context = region[self._surfel[region]]
        # Triangulate the context on the device.
        dev = self.device
        tri = self._triangulator.run(wp.array(self._raw[context], dtype=wp.vec3, device=dev),
                                     wp.array(self._nrm[context], dtype=wp.vec3, device=dev))
        refined = tri.vertices.numpy()
        new_faces = context[tri.faces.numpy().reshape(-1, 3)]
        new_faces = new_faces[core_mask[new_faces].any(1)]
        # Core surfels take their refined means unless a frozen face pins them.
        rebuilt = context[core_mask[context]]
        self._anchor[rebuilt] = self._raw[rebuilt]
        self._anchor_nrm[rebuilt] = self._nrm[rebuilt]
        movable = core_mask[context] & ~self._locked[context]
        moved_slots = context[movable]
        moved = np.any(self._pos[moved_slots] != refined[movable], axis=1)
        self._pos[moved_slots] = refined[movable]
        moved_slots = np.concatenate([moved_slots[moved], shifted])

        # Chunks whose faces may touch the core, and (wider) those whose faces may conflict at the seam.
        core_pts = self._pos[core_mask[: self._count].nonzero()[0]]
        examined = self._with_patches(self._chunks_near(np.concatenate([core_pts, sites]), 2.0 * R))
        before = {cid: self._faces.get(cid, np.zeros((0, 3), np.int64)) for cid in examined.tolist()}
        kept, replaced = {}, [np.zeros((0, 3), np.int64)]
        for cid, faces in before.items():
            touched = np.zeros(len(faces), bool) if cid in self._frozen else core_mask[faces].any(1)
            # an untouched chunk keeps its very array, which tells `_commit` that nothing changed there
            kept[cid] = faces[~touched] if touched.any() else faces
            replaced.append(faces[touched])
        # Only kept faces with a vertex among the new faces' can clash with them or share the seam.
        near_new = np.zeros(self._count, bool)
        near_new[new_faces.ravel()] = True
        near_kept = [faces[near_new[faces].any(1)] for faces in kept.values()]
        near_kept = np.concatenate(near_kept) if near_kept else np.zeros((0, 3), np.int64)
        # New faces: drop seam conflicts with kept faces (and among themselves) and faces over a frozen surface;
        # faces that fill a hole of a frozen chunk go to its patch chunk.
        new_faces = _without_edge_clashes(new_faces, near_kept)
        new_cids = self._ids_for_keys(self._chunk_keys(self._pos[new_faces].mean(1)), create=True) \
            if len(new_faces) else np.zeros(0, np.int64)
        if self._frozen:
            frozen_faces = [faces for cid, faces in kept.items() if cid in self._frozen]
            over = self._inside(np.concatenate(frozen_faces) if frozen_faces else np.zeros((0, 3), np.int64))
            drop = np.isin(new_cids, list(self._frozen)) & over[new_faces].any(1)
            new_faces, new_cids = new_faces[~drop], self._editable(new_cids[~drop])
        after = dict(kept)
        for cid, faces in _grouped(new_cids, new_faces).items():
            old = after.get(cid, self._faces.get(cid, np.zeros((0, 3), np.int64)))
            after[cid] = np.concatenate([old, faces])
        seam = self._seam(near_kept, new_faces)
        now, then = self._faces_at(seam, near_kept, new_faces, np.concatenate(replaced))
        gaps = self._seam_gaps(now, then, seam)
        if not widened and gaps.any():
            return self._retriangulate(np.concatenate([sites, self._pos[np.flatnonzero(gaps)]]), moved_slots,
                                       widened=True)
        if self.remesh is not None and seam.any():
            defects = self._seam_defects(now, then, seam, gaps)
            moved_slots = np.concatenate([moved_slots, self._remesh_seam(after, defects)])
        return self._commit(before, after, moved_slots)

    def _seam(self, kept: np.ndarray, new_faces: np.ndarray) -> np.ndarray:
        """(slots,) bool: the vertices new faces share with kept ones."""
        seam = np.zeros(self._count, bool)
        seam[kept.ravel()] = True
        in_new = np.zeros(self._count, bool)
        in_new[new_faces.ravel()] = True
        return seam & in_new

    def _faces_at(self, seam: np.ndarray, kept: np.ndarray, new_faces: np.ndarray,
                  replaced: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The faces with a seam vertex after the stitch (kept and new ones) and before it (kept and replaced
        ones). Every face holding an edge with a seam end holds that seam vertex, so these are all the seam
        tests need; `kept` need only hold the kept faces with a vertex among the new faces'."""
        kept = kept[seam[kept].any(1)]
        return (np.concatenate([kept, new_faces[seam[new_faces].any(1)]]),
                np.concatenate([kept, replaced[seam[replaced].any(1)]]))

    def _seam_gaps(self, now: np.ndarray, then: np.ndarray, seam: np.ndarray) -> np.ndarray:
        """The seam vertices on an edge that is open now but was not before: a gap the stitch left."""
        now_open = _open_edges(now)
        gaps = now_open[~np.isin(_edge_ids(now_open), _edge_ids(_open_edges(then)))]
        on_gap = np.zeros(self._count, bool)
        on_gap[gaps.ravel()] = True
        return on_gap & seam

    def _seam_defects(self, now: np.ndarray, then: np.ndarray, seam: np.ndarray, gaps: np.ndarray) -> np.ndarray:
        """The seam vertices where new and kept faces do not join cleanly: on a gap (`gaps`, from `_seam_gaps`),
        or on an edge the stitch made (the mesh had no such edge) that the remesher would split or collapse
        (outside [COLLAPSE_RATIO, SPLIT_RATIO] times the mean edge length at the seam). Where the new faces
        continue the old ones edge to edge there is nothing to stitch."""
        edges = _undirected_edges(now)
        lengths = np.linalg.norm(self._pos[edges[:, 0]] - self._pos[edges[:, 1]], axis=1)
        mean = lengths.mean() if len(lengths) else 0.0
        made = ~np.isin(_edge_ids(edges), _edge_ids(_undirected_edges(then)))
        badly_sized = edges[made & ((lengths > SPLIT_RATIO * mean) | (lengths < COLLAPSE_RATIO * mean))]
        defect = gaps.copy()
        defect[badly_sized.ravel()] = True
        return defect & seam

    def _remesh_seam(self, after: dict[int, np.ndarray], defect: np.ndarray) -> np.ndarray:
        """Hand the seam band (faces within two rings of the seam's `defect` vertices, see `_seam_defects`) to
        the remesher; returns the slots of the existing vertices it moved."""
        none = np.zeros(0, np.int64)
        if not defect.any():
            return none
        editable = [cid for cid in after if cid not in self._frozen]
        near = np.zeros(self._count, bool)  # the defects and their one-ring
        for cid in editable:
            f = after[cid]
            near[f[defect[f].any(1)].ravel()] = True
        band_parts, rest_parts = {}, []
        for cid in editable:
            f = after[cid]
            in_band = near[f].any(1)
            band_parts[cid] = f[in_band]
            after[cid] = f[~in_band]
            rest_parts.append(after[cid])
        rest_parts += [after[cid] for cid in after if cid in self._frozen]
        outside = np.concatenate(rest_parts) if rest_parts else np.zeros((0, 3), np.int64)
        band = _without_edge_clashes(np.concatenate(list(band_parts.values())), outside)
        if len(band) == 0:
            return none
        verts, local = np.unique(band, return_inverse=True)
        local = local.reshape(-1, 3)
        in_outside = np.zeros(self._count, bool)
        in_outside[outside.ravel()] = True
        locked = in_outside[verts] | self._locked[verts]
        p = self._pos[verts]
        target = float(np.mean(np.linalg.norm(p[local] - p[np.roll(local, 1, axis=1)], axis=2)))
        # The band is small (the faces along one seam) and lives on the host, and each remeshing pass reads
        # back its counts: on a GPU the launches and round trips cost more than the work, so it runs on the CPU.
        result = self.remesh(p.copy(), local.astype(np.int32), region=~locked, target_length=target,
                             iterations=self.meshing.remesh_iterations,
                             attributes={"normals": self._nrm[verts], "colors": self._col[verts]},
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
            self._raw[slot[fresh]] = out_v[fresh]
            self._used[slot[fresh]] = True
        nrm = np.asarray(result.attributes["normals"], np.float32)
        moved = slot[~fresh][np.any(self._pos[slot[~fresh]] != out_v[~fresh], axis=1)]
        self._pos[slot] = out_v
        self._nrm[slot] = nrm / np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        self._col[slot] = result.attributes["colors"]
        faces = _without_edge_clashes(slot[out_f], outside)
        cids = self._editable(self._ids_for_keys(self._chunk_keys(self._pos[faces].mean(1)), create=True))
        for cid, added in _grouped(cids, faces).items():
            old = after.get(cid, self._faces.get(cid, np.zeros((0, 3), np.int64)))
            after[cid] = np.concatenate([old, added])
        return moved

    def _inside(self, faces: np.ndarray) -> np.ndarray:
        """(slots,) bool: the vertices of `faces` that no open edge of them reaches (interior vertices)."""
        inside = np.zeros(self._count, bool)
        inside[faces.ravel()] = True
        inside[_open_edges(faces).ravel()] = False
        return inside

    def _editable(self, cids: np.ndarray) -> np.ndarray:
        """The chunk ids with each frozen one replaced by its patch chunk: a chunk of the same cube, made on
        first use and never frozen by the mapper, that takes the faces filling the frozen chunk's holes."""
        out = cids.copy()
        for cid in np.unique(cids).tolist():
            patch = cid
            while patch in self._frozen:
                if patch not in self._patch:
                    self._patch[patch] = len(self._chunk_key)
                    self._chunk_key.append(self._chunk_key[patch])
                patch = self._patch[patch]
            out[cids == cid] = patch
        return out

    def _with_patches(self, cids: np.ndarray) -> np.ndarray:
        """The chunk ids and the patch chunks of their cubes."""
        found, todo = [], cids.tolist()
        while todo:
            found += todo
            todo = [self._patch[c] for c in todo if c in self._patch]
        return np.unique(np.asarray(found, np.int64))

    def _commit(self, before, after, moved_slots) -> MeshDelta:
        delta = MeshDelta()
        moved = np.zeros(self._count, bool)
        moved[moved_slots] = True
        # A moved vertex also changes chunks outside the re-triangulated ones whose faces share it. A face's
        # centroid lies within its longest edge (at most about max_edge, 1.5 x that after remeshing) of each of
        # its vertices, so only the chunks within 2 max_edge of a moved vertex can hold such a face.
        sharing = set()
        if len(moved_slots):
            near = self._with_patches(self._chunks_near(self._pos[moved_slots], 2.0 * self.max_edge))
            sharing = {cid for cid in near.tolist() if cid not in before and cid not in after
                       and cid in self._faces and moved[self._faces[cid]].any()}
        empty = np.zeros((0, 3), np.int64)
        dropped = []  # slots of replaced faces: freed if nothing uses them any more
        for cid in sorted(set(before) | set(after) | sharing):
            old = before.get(cid, self._faces.get(cid, empty))
            new = after.get(cid, old)
            if cid in self._frozen:
                continue
            if new is old or _same_faces(old, new):
                if not moved[new].any():
                    continue
            else:
                np.subtract.at(self._refs, old.ravel(), 1)
                np.add.at(self._refs, new.ravel(), 1)
                dropped.append(old.ravel())
            if len(new):
                self._faces[cid] = new
                (delta.added if len(old) == 0 else delta.changed).append(cid)
            elif len(old):
                self._faces.pop(cid, None)
                delta.removed.append(cid)
        if dropped:
            dropped = np.concatenate(dropped)
            self._release(dropped[self._refs[dropped] == 0])
        self._wp_mesh = None
        return delta

    # ---------------------------------------------------------------------------------------- queries
    def freeze(self, chunk_ids) -> None:
        """Chunks whose faces and vertex positions never change again."""
        for cid in np.asarray(list(chunk_ids), np.int64).tolist():
            if not 0 <= cid < len(self._chunk_key):
                raise KeyError(f"no mesh chunk with id {cid}")
            self._frozen.add(cid)
            faces = self._faces.get(cid)
            if faces is not None:
                self._locked[faces.ravel()] = True

    def chunk_ids_at(self, points: np.ndarray, create: bool = True) -> np.ndarray:
        """Chunk id of the cube holding each point (metres), so other per-chunk data (surfels, freezing) uses
        the mesh's ids; create=False gives -1 for cubes that have no id yet."""
        points = np.asarray(points, np.float64).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0, np.int64)
        return self._ids_for_keys(self._chunk_keys(points), create)

    @property
    def frozen(self) -> frozenset[int]:
        return frozenset(self._frozen)

    def chunk_ids(self) -> list[int]:
        """Ids of the non-empty chunks."""
        return sorted(self._faces)

    def triangle_count(self) -> int:
        return int(sum(len(f) for f in self._faces.values()))

    def chunk_bounds(self, cid: int) -> tuple[np.ndarray, np.ndarray]:
        """(min corner, max corner) of chunk `cid` in metres."""
        lo = np.asarray(self._chunk_key[cid], np.float64) * self.meshing.chunk_size
        return lo, lo + self.meshing.chunk_size

    def chunk(self, cid: int) -> MeshChunk:
        """The mesh of one chunk with its own compact vertex arrays (vertices on chunk borders repeat)."""
        if not 0 <= cid < len(self._chunk_key):
            raise KeyError(f"no mesh chunk with id {cid}")
        faces = self._faces.get(cid, np.zeros((0, 3), np.int64))
        verts, local = np.unique(faces, return_inverse=True)
        return MeshChunk(self._pos[verts].copy(), local.reshape(-1, 3).astype(np.int32),
                         self._nrm[verts].copy(), self._col[verts].copy())

    def mesh(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The whole map: (vertices (V, 3), faces (F, 3) int32, normals (V, 3), colors (V, 3))."""
        faces = np.concatenate([self._faces[c] for c in sorted(self._faces)]) if self._faces \
            else np.zeros((0, 3), np.int64)
        verts, local = np.unique(faces, return_inverse=True)
        return (self._pos[verts].copy(), local.reshape(-1, 3).astype(np.int32), self._nrm[verts].copy(),
                self._col[verts].copy())

    def surfel_faces(self) -> np.ndarray:
        """All faces as (F, 3) surfel ids (-1 for mesh-only vertices), for tests and diagnostics."""
        faces = np.concatenate([self._faces[c] for c in sorted(self._faces)]) if self._faces \
            else np.zeros((0, 3), np.int64)
        id_of_slot = np.full(self._count, -1, np.int64)
        valid = self._slot_of_id >= 0
        id_of_slot[self._slot_of_id[valid]] = np.nonzero(valid)[0]
        return id_of_slot[faces]

    def wp_mesh(self, device=None) -> wp.Mesh:
        """The whole map as a `wp.Mesh` (for ray casts and collision queries); rebuilt after updates."""
        device = wp.get_device(device or self.device)
        if self._wp_mesh is None or self._wp_mesh[0] != device:
            v, f, _, _ = self.mesh()
            points = wp.array(v, dtype=wp.vec3, device=device)
            indices = wp.array(f.ravel(), dtype=wp.int32, device=device)
            self._wp_mesh = (device, wp.Mesh(points=points, indices=indices), points, indices)
        return self._wp_mesh[1]

    # ------------------------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, np.ndarray]:
        """The whole store as a flat dict of NumPy arrays: vertex table, chunk keys in id order, faces per chunk
        (concatenated, with their chunk ids) and the frozen chunk ids. `load_state_dict` restores it exactly."""
        n = self._count
        cids = sorted(self._faces)
        faces = [self._faces[c] for c in cids]
        return {
            "count": np.array(n), "slot_of_id": self._slot_of_id.copy(),
            "raw": self._raw[:n].copy(), "anchor": self._anchor[:n].copy(),
            "anchor_nrm": self._anchor_nrm[:n].copy(), "pos": self._pos[:n].copy(), "nrm": self._nrm[:n].copy(),
            "col": self._col[:n].copy(), "surfel": self._surfel[:n].copy(), "used": self._used[:n].copy(),
            "locked": self._locked[:n].copy(),
            "chunk_keys": np.asarray(self._chunk_key, np.int64).reshape(-1, 3),
            "faces": np.concatenate(faces).astype(np.int64) if faces else np.zeros((0, 3), np.int64),
            "face_chunks": np.repeat(np.asarray(cids, np.int64), [len(f) for f in faces]),
            "frozen": np.asarray(sorted(self._frozen), np.int64),
            "patches": np.asarray(sorted(self._patch.items()), np.int64).reshape(-1, 2),
        }

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned."""
        n = int(d["count"])
        self._count = 0
        self._raw, self._anchor, self._anchor_nrm = (np.zeros((0, 3), np.float32) for _ in range(3))
        self._pos, self._nrm, self._col = (np.zeros((0, 3), np.float32) for _ in range(3))
        self._surfel, self._used, self._locked = (np.zeros(0, bool) for _ in range(3))
        self._refs = np.zeros(0, np.int64)
        self._grow(n)
        self._count = n
        for name in ("raw", "anchor", "anchor_nrm", "pos", "nrm", "col", "surfel", "used", "locked"):
            getattr(self, f"_{name}")[:n] = d[name]
        self._slot_of_id = np.asarray(d["slot_of_id"], np.int64).copy()
        self._chunk_key = [tuple(int(v) for v in k) for k in d["chunk_keys"]]
        self._chunk_id = {}
        for i, k in enumerate(self._chunk_key):
            self._chunk_id.setdefault(k, i)  # a patch chunk shares its cube's key with the chunk before it
        self._patch = {int(c): int(p) for c, p in d.get("patches", np.zeros((0, 2), np.int64))}
        faces, face_chunks = np.asarray(d["faces"], np.int64), np.asarray(d["face_chunks"], np.int64)
        self._faces = {int(c): faces[face_chunks == c] for c in np.unique(face_chunks)}
        self._refs[:n] = np.bincount(faces.ravel(), minlength=n)[:n]
        self._frozen = {int(c) for c in d["frozen"]}
        self._wp_mesh = None
