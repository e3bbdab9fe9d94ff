"""Local isotropic remeshing of the seam between a new local mesh and the existing mesh (paper §3.4).

After Botsch & Kobbelt 2004, "A remeshing approach to multiresolution modeling": every iteration
splits edges longer than 1.5 L (each face's longest edge first, Rivara's longest-edge bisection,
which keeps angles bounded and always terminates), collapses edges shorter than 0.5 L, flips edges
where that brings the valences of the four vertices involved closer to 6 (4 on the boundary), and
moves vertices half-way to their neighbours' centroid within the tangent plane (so the surface
does not shrink), then back onto the input surface (`wp.Mesh` closest point), as Botsch and
Kobbelt do. L is `target_length`, by default the mean length of the edges that may change.

Where the change may happen (`region`)
    A vertex with region[v] True is *free*; every other vertex is *locked*: it keeps its position
    exactly and is never removed. An edge may be split, collapsed or flipped only if at least one of
    its endpoints is free, and a collapse only ever removes a free vertex. So a face changes only if
    it touches a free vertex, the faces whose three corners are locked come out unchanged (same
    corners, same winding, same relative order), and no operation creates a new all-locked face.
    The edges joining two locked vertices are kept too, which is what lets a chunked mesh store
    stitch the result back: when the input is a piece cut out of a larger mesh, lock the vertices
    on the cut (they look like boundary vertices here, and free boundary vertices may be collapsed
    along the boundary).

Boundary
    Boundary edges are never flipped, free boundary vertices are not smoothed, a boundary vertex is
    only collapsed along a boundary edge (into the other endpoint, which keeps its position), and an
    interior vertex is collapsed into a boundary neighbour, never the other way; so the number of
    boundary loops and the Euler characteristic do not change.

Attributes (normals, colours: any (V, k) float arrays)
    A split vertex gets the mean of the edge's two endpoints, a collapse keeps the kept vertex's
    value (or the mean, when both move to the midpoint). The smoothing step projects every free
    interior vertex back onto the input surface and reads its attributes there by barycentric
    interpolation, so after `remesh` it carries the input's attribute field at its own position.
    Interpolated unit vectors (normals) come out slightly shorter than 1: renormalize them.

What runs where
    Warp kernels (`warpgs.kernels.remesh`) do all per-edge and per-vertex work: edge lengths,
    valences, every candidate test (length, link condition, face flips, new edge lengths, boundary
    and lock rules), the conflict-free choice of which candidates run together (see that module),
    the in-place face rewrite of the flips, tangential smoothing with fold-back, and the projection
    onto the input surface (`wp.Mesh` closest-point queries) with attribute interpolation.
    The host does, in vectorized NumPy, what changes array sizes: rebuilding the edge and one-ring
    tables after each pass, appending split vertices and faces, removing collapsed ones. A seam is a
    few thousand faces, so one table rebuild is a few sorts over about 10^4 half-edges (about 3 ms
    of NumPy on one CPU core for 5,000 faces; a whole 3-iteration remesh of such a seam takes about
    0.3 s on "cpu"), while doing it on the device would need a scan-and-compact per table.
    `warp.geometry.tri_tri_adjacency` gives face-to-face adjacency, but the collapse test needs
    vertex one-rings, and `warp.geometry.delaunay_edge_flip` flips by the in-circle test on planar
    positions, not by valence on a surface, so neither is used; the claim/resolve scheme of the
    latter is the model for the independent sets here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpgs.errors import DataError
from warpgs.kernels import remesh as remesh_kernels

__all__ = ["RemeshResult", "SeamRemesher", "remesh"]

SPLIT_RATIO = 1.5  # split edges longer than this times the target length
COLLAPSE_RATIO = 0.5  # collapse edges shorter than this times the target length
# A face touched by a collapse, flip or smoothing move may turn by at most 60 degrees: enough
# freedom for noisy input, and far from the 90+ degrees of a fold.
MIN_NORMAL_COS = 0.5
SMOOTHING_STEP = 0.5  # fraction of the tangential offset to the neighbour centroid moved per iteration
MAX_PASSES = 100  # independent-set passes per operation; a pass does at least one operation


@dataclass
class RemeshResult:
    """vertices: (V', 3) in the input's float dtype, metres. faces: (F', 3) int32, winding as given.
    attributes: name -> (V', k), each in its input dtype. vertex_map: (V,) int32, output id of every
    input vertex (-1 when collapsed away); surviving input vertices keep their relative order and new
    vertices come after them, so vertices numbered before the first removed one keep their ids.
    region: (V',) bool, the free vertices of the output (new vertices are free).
    counts: how many splits, collapses and flips were done."""

    vertices: np.ndarray
    faces: np.ndarray
    attributes: dict[str, np.ndarray]
    vertex_map: np.ndarray
    region: np.ndarray
    counts: dict[str, int]


@dataclass
class _Topology:
    """Edge and one-ring tables of a face list over n vertices (see `warpgs.kernels.remesh`)."""

    edges: np.ndarray  # (E, 2) int32, sorted endpoints
    edge_faces: np.ndarray  # (E, 2) int32, -1 where an edge has one face
    boundary: np.ndarray  # (n,) int32
    nbr_offsets: np.ndarray  # (n + 1,) int32
    nbrs: np.ndarray  # (2E,) int32
    vf_offsets: np.ndarray  # (n + 1,) int32
    vf_faces: np.ndarray  # (3F,) int32

    @staticmethod
    def build(faces: np.ndarray, n: int) -> _Topology:
        f = len(faces)
        tail = faces.reshape(-1).astype(np.int64)
        head = faces[:, [1, 2, 0]].reshape(-1).astype(np.int64)
        half_edge_face = np.repeat(np.arange(f, dtype=np.int32), 3)
        key = np.minimum(tail, head) * n + np.maximum(tail, head)
        order = np.argsort(key, kind="stable")
        # Input validation (each directed edge once) guarantees at most two faces per edge.
        sorted_keys = key[order]
        first = np.flatnonzero(np.r_[len(sorted_keys) > 0, sorted_keys[1:] != sorted_keys[:-1]])
        keys = sorted_keys[first]
        counts = np.diff(np.r_[first, len(sorted_keys)])
        edges = np.stack([keys // n, keys % n], axis=1).astype(np.int32)
        edge_faces = np.full((len(keys), 2), -1, dtype=np.int32)
        edge_faces[:, 0] = half_edge_face[order[first]]
        two = counts == 2
        edge_faces[two, 1] = half_edge_face[order[first[two] + 1]]
        boundary = np.zeros(n, dtype=np.int32)
        boundary[edges[~two].reshape(-1)] = 1
        nbr_offsets, nbrs = _compressed_rows(np.concatenate([edges[:, 0], edges[:, 1]]),
                                             np.concatenate([edges[:, 1], edges[:, 0]]), n)
        vf_offsets, vf_faces = _compressed_rows(faces.reshape(-1), half_edge_face, n)
        return _Topology(edges, edge_faces, boundary, nbr_offsets, nbrs, vf_offsets, vf_faces)


def _compressed_rows(rows: np.ndarray, values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(rows, minlength=n), out=offsets[1:])
    # NumPy's stable sort of 16-bit keys is a radix sort, twice as fast on these small tables as on int64
    keys = rows.astype(np.uint16) if n <= np.iinfo(np.uint16).max + 1 else rows
    return offsets, values[np.argsort(keys, kind="stable")].astype(np.int32)


class SeamRemesher:
    """Isotropic remeshing of the free part of one mesh; each operation can also run on its own.

    vertices: (V, 3) float, metres. faces: (F, 3) int, a manifold (with boundary) with consistent
    winding. region: (V,) bool, the free vertices (see the module docstring). target_length: L in
    metres; default the mean length of the edges with a free endpoint. attributes: name -> (V, k)
    float arrays. device: Warp device for the kernels (default: Warp's default device).
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *, region: np.ndarray,
                 target_length: float | None = None, attributes: dict[str, np.ndarray] | None = None,
                 device=None):
        self.device = wp.get_device(device)
        vertices, faces, region, attributes = _validated(vertices, faces, region, attributes or {})
        self._vertex_dtype = vertices.dtype
        self._attribute_dtypes = {name: a.dtype for name, a in attributes.items()}
        self.positions = vertices.astype(np.float64)
        self.faces = faces
        self.free = region.copy()
        self.attributes = {name: a.astype(np.float64) for name, a in attributes.items()}
        self._input_count = len(vertices)
        self._topology_of = None  # the faces array that self._topology was built from
        self._alive = np.ones(len(vertices), dtype=bool)
        self.counts = {"splits": 0, "collapses": 0, "flips": 0}

        topology = _Topology.build(faces, len(vertices))
        editable = self.free[topology.edges].any(axis=1)
        if target_length is None:
            lengths = np.linalg.norm(self.positions[topology.edges[editable, 1]]
                                     - self.positions[topology.edges[editable, 0]], axis=1)
            target_length = float(lengths.mean()) if len(lengths) else 0.0
        elif not (np.isfinite(target_length) and target_length > 0):
            raise DataError(f"remesh: target_length must be a positive number of metres, got {target_length}")
        self.target_length = float(target_length)
        # Areas below this (in cross-product units, twice the area) count as degenerate.
        self._area_eps = 1e-8 * self.target_length**2

        # The input surface, for projecting smoothed vertices back and reading attributes there;
        # its BVH is built on the first smoothing step.
        self._reference_points = wp.array(vertices.astype(np.float32), dtype=wp.vec3, device=self.device)
        self._reference_faces = wp.array(faces, dtype=wp.int32, device=self.device)
        self._reference: wp.Mesh | None = None
        self._reference_attributes = {name: wp.array(a.astype(np.float32), dtype=float, device=self.device)
                                      for name, a in attributes.items()}

    # -- the four operations ----------------------------------------------------------------------

    def split_long_edges(self) -> int:
        """Split editable edges longer than 1.5 L at their midpoints, longest edge of each face
        first (see `warpgs.kernels.remesh.mark_splits`); returns the number of splits."""
        total = 0
        for _ in range(MAX_PASSES):
            topology, positions = self._upload()
            n_edges = len(topology.edges)
            if n_edges == 0 or self.target_length == 0.0:
                break
            split = wp.empty(n_edges, dtype=wp.int32, device=self.device)
            wp.launch(remesh_kernels.mark_splits, dim=n_edges, device=self.device,
                      inputs=[positions, self._array(self.faces, wp.int32), self._array(topology.edges, wp.int32),
                              self._array(topology.edge_faces, wp.int32), self._array(self.free, wp.int32),
                              SPLIT_RATIO * self.target_length, split])
            chosen = np.flatnonzero(split.numpy())
            if len(chosen) == 0:
                break
            self._apply_splits(topology.edges[chosen], topology.edge_faces[chosen])
            total += len(chosen)
        self.counts["splits"] += total
        return total

    def collapse_short_edges(self) -> int:
        """Collapse editable edges shorter than 0.5 L where that keeps the mesh manifold, no face
        turns by more than 60 degrees and no edge gets longer than 1.5 L; returns the number done."""
        total = 0
        for _ in range(MAX_PASSES):
            topology, positions = self._upload()
            n_edges = len(topology.edges)
            if n_edges == 0:
                break
            edges = self._array(topology.edges, wp.int32)
            nbr_offsets = self._array(topology.nbr_offsets, wp.int32)
            nbrs = self._array(topology.nbrs, wp.int32)
            removed = wp.empty(n_edges, dtype=wp.int32, device=self.device)
            keep_position = wp.empty(n_edges, dtype=wp.int32, device=self.device)
            vertex_claim = wp.zeros(len(self.positions), dtype=wp.uint32, device=self.device)
            won = wp.empty(n_edges, dtype=wp.int32, device=self.device)
            wp.launch(remesh_kernels.claim_collapses, dim=n_edges, device=self.device,
                      inputs=[positions, self._array(self.faces, wp.int32), edges,
                              self._array(topology.edge_faces, wp.int32), self._lengths(positions, edges),
                              nbr_offsets, nbrs, self._array(topology.vf_offsets, wp.int32),
                              self._array(topology.vf_faces, wp.int32), self._array(self.free, wp.int32),
                              self._array(topology.boundary, wp.int32), COLLAPSE_RATIO * self.target_length,
                              SPLIT_RATIO * self.target_length, MIN_NORMAL_COS, self._area_eps,
                              removed, keep_position, vertex_claim])
            wp.launch(remesh_kernels.resolve_collapses, dim=n_edges, device=self.device,
                      inputs=[edges, nbr_offsets, nbrs, removed, vertex_claim, won])
            chosen = np.flatnonzero(won.numpy())
            if len(chosen) == 0:
                break
            gone = removed.numpy()[chosen]
            ends = topology.edges[chosen]
            kept = np.where(ends[:, 0] == gone, ends[:, 1], ends[:, 0])
            self._apply_collapses(gone, kept, keep_position.numpy()[chosen].astype(bool))
            total += len(chosen)
        self.counts["collapses"] += total
        return total

    def equalize_valences(self) -> int:
        """Flip interior editable edges while that lowers the summed squared deviation of the four
        vertices' valences from 6 (4 on the boundary); returns the number of flips."""
        total = 0
        for _ in range(MAX_PASSES):
            topology, positions = self._upload()
            n_edges = len(topology.edges)
            if n_edges == 0:
                break
            edges = self._array(topology.edges, wp.int32)
            edge_faces = self._array(topology.edge_faces, wp.int32)
            faces = self._array(self.faces, wp.int32)
            candidate = wp.empty(n_edges, dtype=wp.int32, device=self.device)
            vertex_claim = wp.zeros(len(self.positions), dtype=wp.uint32, device=self.device)
            flip_count = wp.zeros(1, dtype=wp.int32, device=self.device)
            wp.launch(remesh_kernels.claim_flips, dim=n_edges, device=self.device,
                      inputs=[positions, faces, edges, edge_faces, self._array(topology.nbr_offsets, wp.int32),
                              self._array(topology.nbrs, wp.int32), self._array(self.free, wp.int32),
                              self._array(topology.boundary, wp.int32), MIN_NORMAL_COS, self._area_eps,
                              candidate, vertex_claim])
            wp.launch(remesh_kernels.apply_won_flips, dim=n_edges, device=self.device,
                      inputs=[edges, edge_faces, candidate, vertex_claim, faces, flip_count])
            flips = int(flip_count.numpy()[0])
            if flips == 0:
                break
            self.faces = faces.numpy()
            total += flips
        self.counts["flips"] += total
        return total

    def smooth_tangential(self) -> None:
        """Move every free interior vertex half-way to its neighbours' centroid within its tangent
        plane (undoing moves that would turn a face by more than 60 degrees), then project it onto
        the input surface and resample its attributes there. Boundary vertices do not move."""
        if len(self.faces) == 0:
            return
        if self._reference is None:
            self._reference = wp.Mesh(points=self._reference_points, indices=self._reference_faces.flatten())
        topology, positions = self._upload()
        n = len(self.positions)
        faces = self._array(self.faces, wp.int32)
        interior = self.free & self._alive & (topology.boundary == 0)
        movable = self._array(interior, wp.int32)
        normals = wp.zeros(n, dtype=wp.vec3, device=self.device)
        smoothed = wp.empty(n, dtype=wp.vec3, device=self.device)
        wp.launch(remesh_kernels.face_normal_sums, dim=len(self.faces), inputs=[positions, faces, normals],
                  device=self.device)
        wp.launch(remesh_kernels.tangential_smooth, dim=n, device=self.device,
                  inputs=[positions, normals, self._array(topology.nbr_offsets, wp.int32),
                          self._array(topology.nbrs, wp.int32), movable, SMOOTHING_STEP, smoothed])
        self._undo_folds(positions, smoothed, faces, movable)

        # Every free interior vertex goes back onto the input surface (none moved farther than
        # about L); boundary vertices lie on boundary edges of the input or on chords between them.
        on_surface = self._array(interior, wp.int32)
        projected = wp.empty(n, dtype=wp.vec3, device=self.device)
        face = wp.empty(n, dtype=wp.int32, device=self.device)
        barycentric = wp.zeros(n, dtype=wp.vec3, device=self.device)
        wp.launch(remesh_kernels.project_to_surface, dim=n, device=self.device,
                  inputs=[self._reference.id, smoothed, on_surface, 2.0 * self.target_length,
                          projected, face, barycentric])
        self._undo_folds(positions, projected, faces, on_surface)

        moved = on_surface.numpy().astype(bool)  # the free vertices whose move stands
        self.positions[moved] = projected.numpy()[moved]
        resampled = moved & (face.numpy() >= 0)
        face = self._array(np.where(resampled, face.numpy(), -1), wp.int32)
        for name, reference in self._reference_attributes.items():
            values = wp.zeros((n, reference.shape[1]), dtype=float, device=self.device)
            wp.launch(remesh_kernels.interpolate_attributes, dim=values.shape, device=self.device,
                      inputs=[reference, self._reference_faces, face, barycentric, values])
            self.attributes[name][resampled] = values.numpy()[resampled]

    def iterate(self) -> None:
        """One remeshing iteration: split, collapse, flip, smooth."""
        self.split_long_edges()
        self.collapse_short_edges()
        self.equalize_valences()
        self.smooth_tangential()

    def result(self) -> RemeshResult:
        """The current mesh with removed vertices compacted away (see `RemeshResult`)."""
        new_id = np.full(len(self.positions), -1, dtype=np.int32)
        new_id[self._alive] = np.arange(int(self._alive.sum()), dtype=np.int32)
        return RemeshResult(
            vertices=self.positions[self._alive].astype(self._vertex_dtype),
            faces=new_id[self.faces].astype(np.int32),
            attributes={name: a[self._alive].astype(self._attribute_dtypes[name])
                        for name, a in self.attributes.items()},
            vertex_map=new_id[:self._input_count].copy(),
            region=self.free[self._alive].copy(),
            counts=dict(self.counts),
        )

    # -- helpers -----------------------------------------------------------------------------------

    def _array(self, values: np.ndarray, dtype) -> wp.array:
        if values.dtype == np.bool_:
            values = values.astype(np.int32)  # the kernels take masks as int32
        # on the CPU a kernel can read the NumPy buffer itself (the host keeps it alive for the pass)
        return wp.array(np.ascontiguousarray(values), dtype=dtype, device=self.device, copy=not self.device.is_cpu)

    def _upload(self) -> tuple[_Topology, wp.array]:
        # An operation's last pass changes nothing, so the next one's first pass would rebuild the same tables:
        # they are rebuilt only when the faces array was replaced (every edit replaces it) or vertices added.
        if self._topology_of is not self.faces or len(self._topology.boundary) != len(self.positions):
            self._topology = _Topology.build(self.faces, len(self.positions))
            self._topology_of = self.faces
        return self._topology, self._array(self.positions.astype(np.float32), wp.vec3)

    def _lengths(self, positions: wp.array, edges: wp.array) -> wp.array:
        lengths = wp.empty(edges.shape[0], dtype=float, device=self.device)
        wp.launch(remesh_kernels.edge_lengths, dim=edges.shape[0], inputs=[positions, edges, lengths],
                  device=self.device)
        return lengths

    def _undo_folds(self, before: wp.array, after: wp.array, faces: wp.array, movable: wp.array) -> None:
        """Put back every moved vertex of a face the move folded, until no face is folded (each
        round undoes at least one vertex, so this ends; it usually takes one round)."""
        revert = wp.zeros(len(self.positions), dtype=wp.int32, device=self.device)
        for _ in range(len(self.positions) + 1):
            revert.zero_()
            wp.launch(remesh_kernels.mark_folded_faces, dim=len(self.faces), device=self.device,
                      inputs=[before, after, faces, MIN_NORMAL_COS, self._area_eps, revert])
            flagged = revert.numpy().astype(bool) & movable.numpy().astype(bool)
            if not flagged.any():
                return
            wp.launch(remesh_kernels.revert_marked, dim=len(self.positions), inputs=[before, revert, after, movable],
                      device=self.device)

    def _apply_splits(self, edges: np.ndarray, edge_faces: np.ndarray) -> None:
        """Insert the midpoint m of each chosen edge (a, b): face (a, b, c) -> (a, m, c) + (m, b, c)."""
        n = len(self.positions)
        mid = n + np.arange(len(edges), dtype=np.int32)
        self.positions = np.concatenate([self.positions, self.positions[edges].mean(axis=1)])
        for name, a in self.attributes.items():
            self.attributes[name] = np.concatenate([a, a[edges].mean(axis=1)])
        self.free = np.concatenate([self.free, np.ones(len(edges), dtype=bool)])
        self._alive = np.concatenate([self._alive, np.ones(len(edges), dtype=bool)])

        has_face = edge_faces >= 0
        face = edge_faces[has_face]  # each face belongs to one chosen edge
        ends = np.repeat(edges[:, None, :], 2, axis=1)[has_face]
        m = np.repeat(mid[:, None], 2, axis=1)[has_face]
        rows = self.faces[face]
        # Rotate each face so that its third corner comes last: rows become (x, y, c) with x -> y
        # the chosen edge in this face's own winding.
        apex = np.argmax((rows != ends[:, :1]) & (rows != ends[:, 1:]), axis=1)
        shift = (apex[:, None] + np.array([1, 2, 0])) % 3
        rows = np.take_along_axis(rows, shift, axis=1)
        first = np.stack([rows[:, 0], m, rows[:, 2]], axis=1)
        second = np.stack([m, rows[:, 1], rows[:, 2]], axis=1)
        self.faces = self.faces.copy()
        self.faces[face] = first
        self.faces = np.concatenate([self.faces, second]).astype(np.int32)

    def _apply_collapses(self, gone: np.ndarray, kept: np.ndarray, keep_position: np.ndarray) -> None:
        """Merge each removed vertex into its kept partner (at the midpoint unless keep_position)."""
        move = ~keep_position
        midpoint = 0.5 * (self.positions[gone[move]] + self.positions[kept[move]])
        self.positions[kept[move]] = midpoint
        for a in self.attributes.values():
            a[kept[move]] = 0.5 * (a[gone[move]] + a[kept[move]])
        self._alive[gone] = False
        remap = np.arange(len(self.positions), dtype=np.int32)
        remap[gone] = kept
        faces = remap[self.faces]
        distinct = (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])
        self.faces = np.ascontiguousarray(faces[distinct])


def _validated(vertices, faces, region, attributes):
    vertices = np.asarray(vertices)
    faces = np.asarray(faces)
    region = np.asarray(region)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.issubdtype(vertices.dtype, np.floating):
        raise DataError(f"remesh: vertices must be a (V, 3) float array, got {vertices.dtype} {vertices.shape}")
    if not np.all(np.isfinite(vertices)):
        raise DataError("remesh: vertices contain NaN or infinite coordinates")
    n = len(vertices)
    if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
        raise DataError(f"remesh: faces must be an (F, 3) integer array, got {faces.dtype} {faces.shape}")
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise DataError(f"remesh: face indices must lie in [0, {n}), got [{faces.min()}, {faces.max()}]")
    faces = faces.astype(np.int32)
    if np.any((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])):
        raise DataError("remesh: a face repeats a vertex")
    directed = faces.reshape(-1).astype(np.int64) * n + faces[:, [1, 2, 0]].reshape(-1)
    if len(np.unique(directed)) != len(directed):
        raise DataError("remesh: a directed edge occurs twice: faces are duplicated, inconsistently wound, "
                        "or an edge is shared by more than two faces")
    if region.shape != (n,) or region.dtype != np.bool_:
        raise DataError(f"remesh: region must be a ({n},) bool array, got {region.dtype} {region.shape}")
    for name, a in attributes.items():
        a = np.asarray(a)
        if a.ndim != 2 or len(a) != n or not np.issubdtype(a.dtype, np.floating):
            raise DataError(f"remesh: attribute {name!r} must be a ({n}, k) float array, got {a.dtype} {a.shape}")
    return vertices, faces, region, {name: np.asarray(a) for name, a in attributes.items()}


def remesh(vertices: np.ndarray, faces: np.ndarray, *, region: np.ndarray, target_length: float | None = None,
           iterations: int = 3, attributes: dict[str, np.ndarray] | None = None, device=None) -> RemeshResult:
    """Isotropic remeshing of the free vertices' neighbourhood (paper §3.4; see the module docstring
    for which faces may change and how ids are kept). Lengths in metres; `iterations` of split,
    collapse, flip, smooth (the paper uses 3)."""
    if iterations < 0:
        raise DataError(f"remesh: iterations must be >= 0, got {iterations}")
    remesher = SeamRemesher(vertices, faces, region=region, target_length=target_length,
                            attributes=attributes, device=device)
    if remesher.target_length > 0.0:
        for _ in range(iterations):
            remesher.iterate()
    return remesher.result()
