"""Incremental chunked mesh store: locality, agreement with a batch build, stable ids, freezing."""

from types import SimpleNamespace

import numpy as np
import pytest
import warp as wp

import surfaces as S
from warpgs.config import MeshingConfig
from warpgs.errors import DataError
from warpgs.meshing.half_edges import open_edges, without_edge_clashes
from warpgs.meshing.mesh_store import RETRIANGULATE_SHIFT, MeshStore
from warpgs.meshing.remesh import remesh as isotropic_remesh

MAX_EDGE = 0.03  # metres: about 2.5 spacings of 1 cm surfels


def store_for(device, chunk_size=0.1, remesh=False):
    """remesh=False: no seam remeshing (the surfel triangulation alone)."""
    return MeshStore(MeshingConfig(chunk_size=chunk_size), device=device, max_edge=MAX_EDGE, remesh=remesh)


def colours(n):
    return np.random.default_rng(0).uniform(0, 1, (n, 3)).astype(np.float32)


def batches(surface, count, axis=0):
    """Spatial batches along one axis (ids are the sample indices)."""
    x = surface.positions[:, axis]
    edges = np.linspace(x.min(), x.max() + 1e-6, count + 1)
    return [np.nonzero((x >= lo) & (x < hi))[0] for lo, hi in zip(edges[:-1], edges[1:])], edges[1:-1]


def face_set(faces):
    return {tuple(f) for f in np.sort(faces, axis=1).tolist()}


def check_mesh(surface, store):
    v, f, n, c = store.mesh()
    assert S.non_manifold_edge_count(f) == 0
    assert S.inconsistent_edge_count(f) == 0
    assert S.duplicate_face_count(f) == 0
    assert surface.distance(v).max() < 0.002
    assert np.all((S.face_normals(v, f) * n[f].sum(1)).sum(1) > 0)
    h = surface.spacing
    samples = surface.samples(200, 2 * h, np.random.default_rng(1))
    assert S.distance_to_mesh(samples, v, f, 3 * h).max() < h
    return v, f


@pytest.mark.parametrize("name", ["plane", "sphere"])
def test_incremental_matches_batch_away_from_seams(device, name):
    surface = S.plane(size=0.4) if name == "plane" else S.sphere(radius=0.12)
    col = colours(len(surface.positions))
    ids = np.arange(len(surface.positions))
    batch = store_for(device)
    batch.update(ids, surface.positions, surface.normals, col)
    inc = store_for(device)
    parts, seams = batches(surface, 4)
    for part in parts:
        delta = inc.update(part, surface.positions[part], surface.normals[part], col[part])
        assert delta.added or delta.changed
    check_mesh(surface, inc)
    check_mesh(surface, batch)
    fb, fi = batch.surfel_faces(), inc.surfel_faces()
    far = np.min(np.abs(surface.positions[:, :1] - seams[None, :]), axis=1) > 2 * surface.spacing
    near_only = lambda faces: {t for t in face_set(faces) if far[list(t)].all()}
    assert near_only(fb) == near_only(fi)
    assert len(face_set(fb) ^ face_set(fi)) < 0.02 * len(fb)


def test_update_is_local_and_ids_are_stable(device):
    surface = S.plane(size=0.4)
    col = colours(len(surface.positions))
    store = store_for(device)
    ids = np.arange(len(surface.positions))
    store.update(ids, surface.positions, surface.normals, col)
    before = {cid: store.chunk(cid) for cid in store.chunk_ids()}
    # chunks() reads several back at once and gives the same as chunk() one by one
    together = store.chunks(list(before))
    assert list(together) == list(before)
    for cid, chunk in before.items():
        for name in ("vertices", "faces", "normals", "colors"):
            np.testing.assert_array_equal(getattr(together[cid], name), getattr(chunk, name))
    bounds = {cid: store.chunk_bounds(cid) for cid in before}
    # Move a few surfels near one corner by 0.5 mm along the normal.
    corner = np.nonzero((surface.positions[:, 0] < 0.05) & (surface.positions[:, 1] < 0.05))[0]
    moved = surface.positions.copy()
    moved[corner, 2] += 0.0005
    changed = np.zeros(len(ids), bool)
    changed[corner] = True
    delta = store.update(ids, moved, surface.normals, col, changed=changed)
    touched = set(delta.added + delta.changed + delta.removed)
    assert touched and not delta.added and not delta.removed
    assert len(touched) < len(before)
    for cid, chunk in before.items():
        np.testing.assert_array_equal(store.chunk_bounds(cid), bounds[cid])  # same id, same cube
        if cid not in touched:
            np.testing.assert_array_equal(store.chunk(cid).faces, chunk.faces)
            np.testing.assert_array_equal(store.chunk(cid).vertices, chunk.vertices)
    # Faces far from the change are untouched, surfels near it moved with it.
    v, f = check_mesh(surface, store)
    assert v[:, 2].max() > 0.0003


def test_moves_along_the_normal_only_move_vertices(device):
    """Optimisation moves surfels mostly along their normals: that changes no fan, so the faces stay and
    the vertices follow the surfels exactly; re-triangulation is left to moves that can change fans."""
    surface = S.plane(size=0.3)
    col = colours(len(surface.positions))
    ids = np.arange(len(surface.positions))
    store = store_for(device)
    store.update(ids, surface.positions, surface.normals, col)
    faces = face_set(store.surfel_faces())
    v0, _, _, _ = store.mesh()
    lifted = surface.positions + [0.0, 0.0, 0.0004]
    delta = store.update(ids, lifted, surface.normals, col)
    assert store.stats["sites"] == 0 and set(delta.changed) == set(store.chunk_ids())
    assert face_set(store.surfel_faces()) == faces
    v1, _, _, _ = store.mesh()
    np.testing.assert_allclose(v1 - v0, np.tile([0.0, 0.0, 0.0004], (len(v0), 1)), atol=1e-7)
    # Tangential drift: each step is below the limit, their sum is not, so the second step re-triangulates.
    step = 0.6 * RETRIANGULATE_SHIFT * MAX_EDGE
    patch = np.nonzero(np.linalg.norm(surface.positions[:, :2] - 0.15, axis=1) < 0.03)[0]
    for k in (1, 2):
        drifted = lifted.copy()
        drifted[patch, 0] += k * step
        store.update(patch, drifted[patch], surface.normals[patch], col[patch])
        assert (store.stats["sites"] > 0) == (k == 2)
    check_mesh(surface, store)


@pytest.mark.parametrize("remesher", ["stand-in", "warpgs.meshing.remesh"])
def test_remesher_runs_only_where_the_seam_does_not_join(device, monkeypatch, remesher):
    """Re-triangulating a region whose new faces continue the kept ones edge to edge leaves nothing to
    stitch: the remesher is not called. Where the kept faces are stale (their surfels drifted without a
    rebuild), the new faces cannot join them edge to edge, and the remesher gets the faces around the seam."""
    import warpgs.meshing.mesh_store as mesh_store

    surface = S.plane(size=0.3)
    n = len(surface.positions)
    col, ids = colours(n), np.arange(n)
    calls = []

    def spy(*args, **kwargs):
        calls.append(len(args[1]))
        return (smooth_unlocked if remesher == "stand-in" else isotropic_remesh)(*args, **kwargs)

    store = store_for(device, remesh=spy)
    store.update(ids, surface.positions, surface.normals, col)
    one = np.nonzero(np.linalg.norm(surface.positions[:, :2] - 0.15, axis=1) < 0.006)[0][:1]
    step = [2 * RETRIANGULATE_SHIFT * MAX_EDGE, 0.0, 0.0]
    store.update(one, surface.positions[one] + step, surface.normals[one], col[one])
    assert calls == []
    # every surfel drifts by up to 2.5 mm in the plane while fans are kept for moves below 15 mm
    drifted = surface.positions.copy()
    drifted[:, :2] += np.random.default_rng(3).uniform(-0.0025, 0.0025, (n, 2))
    monkeypatch.setattr(mesh_store, "RETRIANGULATE_SHIFT", 0.5)
    store.update(ids, drifted, surface.normals, col)
    monkeypatch.setattr(mesh_store, "RETRIANGULATE_SHIFT", RETRIANGULATE_SHIFT)
    border = len(open_edges(store.mesh()[1]))
    store.update(one, drifted[one] + step, surface.normals[one], col[one])
    # stale faces beside the rebuilt ones are rebuilt too, so no gap opens between them
    assert len(open_edges(store.mesh()[1])) <= border
    assert len(calls) == 1 and 0 < calls[0] < len(store.surfel_faces()) / 2
    if remesher == "stand-in":
        assert (store.surfel_faces() < 0).any()  # the vertex it adds is a mesh-only vertex
    v, f, n, _ = store.mesh()
    assert S.non_manifold_edge_count(f) == 0 and S.inconsistent_edge_count(f) == 0
    assert np.abs(v[:, 2]).max() < 1e-5
    if remesher != "stand-in":  # the stand-in smooths without checking for folds
        check_mesh(surface, store)  # oriented, and the stale faces were rebuilt rather than left beside a gap


def test_frozen_chunks_never_change(device):
    surface = S.plane(size=0.4)
    col = colours(len(surface.positions))
    parts, _ = batches(surface, 3)
    store = store_for(device)
    store.update(parts[0], surface.positions[parts[0]], surface.normals[parts[0]], col[parts[0]])
    frozen = store.chunk_ids()
    snapshot = {cid: store.chunk(cid) for cid in frozen}
    store.freeze(frozen)
    for part in parts[1:]:
        delta = store.update(part, surface.positions[part], surface.normals[part], col[part])
        assert not set(delta.added + delta.changed + delta.removed) & set(frozen)
    for cid in frozen:
        np.testing.assert_array_equal(store.chunk(cid).faces, snapshot[cid].faces)
        np.testing.assert_array_equal(store.chunk(cid).vertices, snapshot[cid].vertices)
    v, f, _, _ = store.mesh()
    assert S.non_manifold_edge_count(f) == 0 and S.inconsistent_edge_count(f) == 0


def test_holes_in_frozen_chunks_fill_through_patch_chunks(device):
    """Surfels that arrive in a hole of a frozen chunk get faces: in the cube's patch chunk, while the
    frozen chunks keep their faces and vertices."""
    surface = S.plane(size=0.3)
    n = len(surface.positions)
    col, ids = colours(n), np.arange(n)
    hole = np.linalg.norm(surface.positions[:, :2] - 0.15, axis=1) < 0.03
    full = store_for(device)
    full.update(ids, surface.positions, surface.normals, col)
    store = store_for(device)
    store.update(ids[~hole], surface.positions[~hole], surface.normals[~hole], col[~hole])
    frozen = store.chunk_ids()
    snapshot = {cid: (store.chunk(cid).faces.copy(), store.chunk(cid).vertices.copy()) for cid in frozen}
    store.freeze(frozen)
    delta = store.update(ids[hole], surface.positions[hole], surface.normals[hole], col[hole])
    assert delta.added and not set(delta.added + delta.changed + delta.removed) & set(frozen)
    for cid in frozen:
        np.testing.assert_array_equal(store.chunk(cid).faces, snapshot[cid][0])
        np.testing.assert_array_equal(store.chunk(cid).vertices, snapshot[cid][1])
    for cid in delta.added:
        assert any(np.array_equal(store.chunk_bounds(cid)[0], store.chunk_bounds(f)[0]) for f in frozen)
    check_mesh(surface, store)  # manifold, oriented, and no hole wider than the spacing
    assert abs(len(store.surfel_faces()) - len(full.surfel_faces())) < 0.02 * len(full.surfel_faces())
    restored = store_for(device)
    restored.load_state_dict(store.state_dict())
    assert restored.chunk_ids() == store.chunk_ids() and restored.frozen == store.frozen
    np.testing.assert_array_equal(restored.mesh()[1], store.mesh()[1])
    # The restored store goes on exactly as the original: the same next update gives the same delta and mesh
    # (reference counts, free slots and the frozen surface's inside flags came back too).
    gone = ids[hole][:5]
    deltas = [s.update(ids[:0], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), removed=gone)
              for s in (store, restored)]
    assert deltas[0] == deltas[1]
    for a, b in zip(store.mesh(), restored.mesh()):
        np.testing.assert_array_equal(a, b)
    assert store._count == restored._count and np.array_equal(store._free, restored._free)


def test_removed_surfels_leave_the_mesh(device):
    surface = S.plane(size=0.3)
    col = colours(len(surface.positions))
    ids = np.arange(len(surface.positions))
    store = store_for(device)
    store.update(ids, surface.positions, surface.normals, col)
    hole = np.nonzero(np.linalg.norm(surface.positions[:, :2] - 0.15, axis=1) < 0.04)[0]
    delta = store.update(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), removed=hole)
    assert delta.changed
    assert not np.isin(store.surfel_faces(), hole).any()
    _, f, _, _ = store.mesh()
    assert S.non_manifold_edge_count(f) == 0


def test_edge_clash_filter_keeps_the_first_of_clashing_faces():
    faces = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4], [2, 1, 5], [6, 7, 8]])
    kept = np.array([[7, 6, 9], [8, 7, 10]])  # only reverse edges of [6, 7, 8]: a shared edge, no clash
    # [0, 1, 4] repeats the directed edge 0->1; [2, 1, 5] holds 2->1, the reverse of 1->2 (no clash)
    np.testing.assert_array_equal(without_edge_clashes(faces, kept), faces[[0, 1, 3, 4]])
    np.testing.assert_array_equal(without_edge_clashes(faces, np.array([[9, 2, 0]])), faces[[1, 3, 4]])


def test_recycled_ids_get_fresh_slots_and_the_table_stays_bounded(device):
    """Ids that leave the mesh and come back elsewhere (as a mapper recycling pruned ids does) drag no
    face along, frozen faces that used them stay as they were, and the vertex table does not grow with
    every round."""
    surface = S.plane(size=0.3)
    n = len(surface.positions)
    col = colours(n)
    left = np.nonzero(surface.positions[:, 0] < 0.15)[0]
    store = store_for(device, chunk_size=0.15)
    store.update(np.arange(n), surface.positions, surface.normals, col)
    frozen = [c for c in store.chunk_ids() if store.chunk_bounds(c)[1][0] <= 0.15 + 1e-9]
    store.freeze(frozen)
    snapshot = {cid: store.chunk(cid).faces.copy() for cid in frozen}
    sizes = []
    for round_ in range(3):
        # the left half's ids leave, then come back as a copy of the plane 1 m above, shifted each round
        store.update(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), removed=left)
        lifted = surface.positions[left] + [0.0, 0.0, 1.0 + 0.1 * round_]
        store.update(left, lifted, surface.normals[left], col[left])
        store.update(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), removed=left)
        sizes.append(store._count)
    for cid in frozen:
        np.testing.assert_array_equal(store.chunk(cid).faces, snapshot[cid])
    v, f, _, _ = store.mesh()
    assert v[:, 2].max() < 0.5, "no face may be left in the lifted copies, all of whose ids left"
    assert S.non_manifold_edge_count(f) == 0 and S.inconsistent_edge_count(f) == 0
    assert sizes[2] == sizes[1], f"vertex table grew from {sizes[1]} to {sizes[2]} slots in a repeated round"


def smooth_unlocked(vertices, faces, *, region, target_length, iterations, attributes, device):
    """Stand-in remesher with the `warpgs.meshing.remesh.remesh` contract: one Laplacian step of the free
    vertices, same faces, plus one new vertex splitting the first face."""
    v = vertices.copy()
    nbr_sum = np.zeros_like(v)
    deg = np.zeros(len(v))
    for a, b in ((0, 1), (1, 2), (2, 0)):
        np.add.at(nbr_sum, faces[:, a], vertices[faces[:, b]])
        np.add.at(deg, faces[:, a], 1)
    free = region & (deg > 0)
    v[free] = nbr_sum[free] / deg[free, None]
    a, b, c = faces[0]
    centre = len(v)
    v = np.vstack([v, v[faces[0]].mean(0)])
    faces = np.vstack([faces[1:], [[a, b, centre], [b, c, centre], [c, a, centre]]])
    attrs = {k: np.vstack([x, x[[a, b, c]].mean(0)]) for k, x in attributes.items()}
    return SimpleNamespace(vertices=v, faces=faces, vertex_map=np.arange(len(vertices)), attributes=attrs,
                           calls=(int((~region).sum()), target_length, iterations))


def test_wp_mesh_and_bad_input(device):
    surface = S.plane(size=0.2)
    store = store_for(device)
    store.update(np.arange(len(surface.positions)), surface.positions, surface.normals, colours(len(surface.positions)))
    mesh = store.wp_mesh(device)
    v, f, _, _ = store.finished_mesh().arrays()  # what ray casts and collisions see: as written, with the margin
    assert mesh.points.shape[0] == len(v) and mesh.indices.shape[0] == 3 * len(f) > 3 * len(store.mesh()[1])
    raw = store.wp_mesh(device, finished=False)  # the triangulation alone
    np.testing.assert_array_equal(raw.indices.numpy().reshape(-1, 3), store.mesh()[1])
    assert store.wp_mesh(device) is mesh and store.wp_mesh(device, finished=False) is raw  # kept
    store.update([0], surface.positions[:1] + [0.0, 0.0, 0.001], surface.normals[:1], colours(1))
    assert store.wp_mesh(device) is not mesh and store.wp_mesh(device, finished=False) is not raw  # rebuilt
    with pytest.raises(DataError, match="positions"):
        store.update([0, 1], np.zeros((3, 3)), np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(DataError, match="non-negative"):
        store.update([-1], np.zeros((1, 3)), np.ones((1, 3)), np.zeros((1, 3)))


class _UnwidenedStore(MeshStore):
    """The reference: no second rebuild around the gaps (the first one remeshes what it leaves)."""

    def _retriangulate(self, sites, moved, widen):
        return super()._retriangulate(sites, moved, False)


def test_gaps_left_by_drifted_surfels_close_in_a_local_second_rebuild(device):
    """Where the first rebuild leaves gaps against kept faces (their surfels drifted a little without a rebuild),
    a second rebuild with the gaps' vertices alone as its sites closes most of them: the plane keeps fewer than
    half the open edges away from its border that the first rebuild and the remesher alone leave."""
    surface = S.plane(size=0.8)
    rng = np.random.default_rng(3)  # (a seed under which the drift leaves gaps)
    col = colours(len(surface.positions))
    ids = np.arange(len(surface.positions))
    stores = [kind(MeshingConfig(chunk_size=0.1), device=device, max_edge=MAX_EDGE)  # with the seam remesher
              for kind in (MeshStore, _UnwidenedStore)]
    positions = surface.positions.copy()
    widened, inside_open = 0, np.zeros(2, int)
    for _ in range(6):
        for k, store in enumerate(stores):
            store.update(ids, positions, surface.normals, col)
            v, f, _, _ = store.mesh()
            ends = v[S.boundary_edges(f).ravel()]
            inside_open[k] += int((surface.border_distance(ends).reshape(-1, 2).min(axis=1) > 3 * MAX_EDGE).sum())
        widened += stores[0].stats["widened"]
        assert stores[1].stats["widened"] == 0
        # every surfel drifts a little (no fan rebuilt for that alone), a disc of them by more (rebuilt)
        positions = positions + np.c_[rng.normal(0, 0.3 * RETRIANGULATE_SHIFT * MAX_EDGE, (len(ids), 2)),
                                      np.zeros(len(ids))].astype(np.float32)
        centre = rng.uniform(0.2, 0.6, 2)
        patch = np.linalg.norm(positions[:, :2] - centre, axis=1) < 0.08
        positions[patch, :2] += 2 * RETRIANGULATE_SHIFT * MAX_EDGE
    assert widened > 0 and 2 * inside_open[0] < inside_open[1]
    check_mesh(surface, stores[0])
