"""The hand-over from the map to the mesh store (warpgs.meshing.store_feed) against a NumPy reference of its rules:
eq. 8's geometric set, frozen surfels keeping their membership, transparent ones never members, moved ones
re-sent, ids that left reported once."""

import numpy as np
import warp as wp

from warpgs.arrays import SurfelCloud
from warpgs.config import MeshingConfig
from warpgs.mapping.surfels import FROZEN, TRANSPARENT, Surfels
from warpgs.meshing.store_feed import StoreFeed

MESHING = MeshingConfig()  # opacity_min 0.9, tau 1 mm
N = 400


def random_map(rng, n=N, id_count=3 * N):
    """Surfels with opacities, residuals and moves well clear of the thresholds (no ties to rounding)."""
    cloud = SurfelCloud(rng.uniform(-2, 2, (n, 3)).astype(np.float32),
                        rng.normal(size=(n, 4)).astype(np.float32) * rng.uniform(0.5, 2, (n, 1)).astype(np.float32),
                        np.full((n, 3), 0.01, np.float32), rng.choice([0.5, 0.85, 0.95, 0.99], n).astype(np.float32),
                        rng.uniform(0, 1, (n, 3)).astype(np.float32))
    residual = rng.choice([0.0, 0.0004, -0.0006, 0.002, -0.01, np.nan], n).astype(np.float32)
    flags = rng.choice([0, 0, 0, FROZEN, TRANSPARENT], n).astype(np.int32)
    uid = rng.choice(id_count, n, replace=False).astype(np.int32)
    return cloud, residual, flags, uid


def to_device(cloud, residual, flags, uid, device):
    s = Surfels(len(cloud), device=device)
    s.append(cloud.positions, cloud.rotations, cloud.scales, cloud.opacities, cloud.colors, flags)
    return s, wp.array(residual, dtype=float, device=device), wp.array(uid, dtype=wp.int32, device=device)


def reference(cloud, residual, flags, uid, in_store, store_pos, held=()):
    """The rules, per id: (sent surfel indices in order, removed ids ascending)."""
    geometric = (cloud.opacities > MESHING.opacity_min) & (np.abs(residual) < MESHING.tau)
    geometric &= (flags & TRANSPARENT) == 0
    frozen = (flags & FROZEN) != 0
    member = np.where(frozen, in_store[uid], geometric)
    alive = np.zeros(len(in_store), bool)
    alive[uid[member]] = True
    alive[np.asarray(held, np.int64)] = True
    moved = np.linalg.norm(cloud.positions - store_pos[uid], axis=1) > MESHING.tau
    sent = np.flatnonzero(member & ~frozen & (~in_store[uid] | moved))
    return sent, np.flatnonzero(in_store & ~alive)


def check(changes, surfels, cloud, sent, removed, uid):
    np.testing.assert_array_equal(changes.ids, uid[sent])
    np.testing.assert_allclose(changes.positions, cloud.positions[sent], atol=0)
    # the host's normals: of the normalized rotations (the stored quaternions are not unit)
    np.testing.assert_allclose(changes.normals, surfels.to_cloud().normals()[sent], atol=1e-5)
    np.testing.assert_allclose(changes.colors, cloud.colors[sent], atol=0)
    np.testing.assert_array_equal(changes.removed, removed)


def test_two_frames_follow_the_rules(device):
    rng = np.random.default_rng(3)
    cloud, residual, flags, uid = random_map(rng)
    id_count = 3 * N
    in_store, store_pos = np.zeros(id_count, bool), np.zeros((id_count, 3), np.float32)
    feed = StoreFeed(device)
    for frame in range(3):
        s, res, ids = to_device(cloud, residual, flags, uid, device)
        changes = feed.changes(s, ids, res, id_count, MESHING)
        sent, removed = reference(cloud, residual, flags, uid, in_store, store_pos)
        check(changes, s, cloud, sent, removed, uid)
        if frame == 0:
            assert len(sent) > 50 and len(removed) == 0
        else:
            assert len(sent) > 0 and len(removed) > 0  # something moved, something left
        feed.commit()
        in_store[removed] = False
        in_store[uid[sent]] = True
        store_pos[uid[sent]] = cloud.positions[sent]
        # the next frame: some surfels move (by 0.3 or 5 tau), some stop being accurate, some are pruned
        n = len(uid)
        move = rng.choice([0.0, 0.0, 0.0003, 0.005], (n, 1)).astype(np.float32)
        direction = rng.normal(size=(n, 3)).astype(np.float32)
        cloud.positions += move * direction / np.linalg.norm(direction, axis=1, keepdims=True)
        residual = np.where(rng.uniform(size=n) < 0.2, np.float32(0.01), residual)
        flags = np.where(rng.uniform(size=n) < 0.2, flags | FROZEN, flags)  # frozen: kept, however accurate
        keep = rng.uniform(size=n) > 0.1
        cloud, residual, flags, uid = cloud.subset(keep), residual[keep], flags[keep], uid[keep]


def test_ids_held_off_the_device_stay_and_an_uncommitted_frame_is_sent_again(device):
    rng = np.random.default_rng(4)
    cloud, residual, flags, uid = random_map(rng)
    residual[:], flags[:] = 0.0, 0
    cloud.opacities[:] = 0.99
    feed = StoreFeed(device)
    s, res, ids = to_device(cloud, residual, flags, uid, device)
    first = feed.changes(s, ids, res, 3 * N, MESHING)
    assert len(first.ids) == N
    feed.commit()
    # half the surfels leave the device; those held elsewhere stay in the store's set
    half = N // 2
    s, res, ids = to_device(cloud.subset(slice(half, None)), residual[half:], flags[half:], uid[half:], device)
    held = uid[: half // 2]
    changes = feed.changes(s, ids, res, 3 * N, MESHING, held_elsewhere=held)
    assert len(changes.ids) == 0
    np.testing.assert_array_equal(changes.removed, np.sort(uid[half // 2: half]))
    again = feed.changes(s, ids, res, 3 * N, MESHING, held_elsewhere=held)  # not committed: the same again
    np.testing.assert_array_equal(again.removed, changes.removed)
    feed.commit()
    assert len(feed.changes(s, ids, res, 3 * N, MESHING, held_elsewhere=held).removed) == 0


def test_state_round_trip_and_growing_ids(device):
    rng = np.random.default_rng(5)
    cloud, residual, flags, uid = random_map(rng, id_count=N + 7)
    feed = StoreFeed(device)
    s, res, ids = to_device(cloud, residual, flags, uid, device)
    feed.changes(s, ids, res, N + 7, MESHING)
    feed.commit()
    state = feed.state_dict()
    assert state["in_store"].dtype == bool and state["store_pos"].shape == (len(state["in_store"]), 3)
    restored = StoreFeed(device)
    restored.load_state_dict(state)
    cloud.positions[::3] += 0.01
    s, res, ids = to_device(cloud, residual, flags, uid, device)
    a = feed.changes(s, ids, res, 10 * N, MESHING)  # more ids than before: the tables grow, none held there
    b = restored.changes(s, ids, res, N + 7, MESHING)
    np.testing.assert_array_equal(a.ids, b.ids)
    np.testing.assert_array_equal(a.removed, b.removed)
    assert len(a.ids) > 0


def test_an_empty_map_sends_nothing(device):
    feed = StoreFeed(device)
    s = Surfels(1, device=device)
    changes = feed.changes(s, wp.zeros(1, dtype=wp.int32, device=device), wp.zeros(1, dtype=float, device=device),
                           0, MESHING)
    assert changes.ids.shape == (0,) and changes.positions.shape == (0, 3) and changes.removed.shape == (0,)
    feed.commit()
