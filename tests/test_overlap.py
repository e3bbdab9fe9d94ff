"""meshing.overlap: a frame's mesh update runs during the next step, beside the optimisation. Checked against
the same frames mapped with the update in its own step: the same deltas one step later, the same mesh."""

import itertools

import numpy as np
import pytest
from same_runs import assert_same_mesh, assert_same_points, same_count
from test_api import FLOOR_FRAMES, tiny_config

import warpgs
from warpgs import MeshDelta

FRAMES = 4


def _reconstructor(device: str, overlap: bool) -> warpgs.Reconstructor:
    cfg = tiny_config(device, iterations=3)
    cfg.meshing.overlap = overlap
    return warpgs.Reconstructor(cfg, device=device)


@pytest.fixture(scope="module")
def frames():
    cfg = tiny_config("cpu")
    source = warpgs.open_source(cfg.source, device="cpu")
    return list(itertools.islice(source, FLOOR_FRAMES.start, FLOOR_FRAMES.start + FRAMES))


def _mesh(rec: warpgs.Reconstructor):
    return rec.store.finished_mesh().arrays()


def test_overlapped_updates_make_the_same_mesh_one_step_later(device, frames):
    alone, overlapped = _reconstructor(device, False), _reconstructor(device, True)
    expected = [alone.step(f) for f in frames]
    got = [overlapped.step(f) for f in frames]
    assert got[0] == MeshDelta()  # nothing to update before the first frame was mapped
    assert got[1:] == expected[:-1]
    assert any(expected)
    assert same_count(alone.counts()["surfels"], overlapped.counts()["surfels"], device)
    trailing = overlapped.counts()["triangles"]
    assert overlapped.flush() == expected[-1]
    assert overlapped.flush() == MeshDelta()  # nothing waits any more
    assert overlapped.counts()["triangles"] != trailing
    assert same_count(overlapped.counts()["triangles"], alone.counts()["triangles"], device)
    assert_same_mesh(_mesh(alone), _mesh(overlapped), device)


def test_views_and_checkpoints_bring_the_mesh_up_to_date_and_report_it_later(frames):
    """state_dict() and mesh() run the waiting update; what it changed comes with the next delta."""
    alone, overlapped = _reconstructor("cpu", False), _reconstructor("cpu", True)
    expected = [alone.step(f) for f in frames[:2]]
    overlapped.step(frames[0])
    assert overlapped.counts()["triangles"] == 0
    overlapped.state_dict()  # runs frame 0's update
    assert overlapped.counts()["triangles"] > 0
    assert overlapped.step(frames[1]) == expected[0]  # nothing waited during this step: frame 0's, reported now
    overlapped.mesh(finished=False)  # runs frame 1's update
    assert overlapped.flush() == expected[1]
    for a, b in zip(_mesh(alone), _mesh(overlapped)):
        np.testing.assert_array_equal(a, b)


def test_a_failed_map_step_keeps_the_waiting_update(frames, monkeypatch):
    rec = _reconstructor("cpu", True)
    rec.step(frames[0])
    waiting = rec._pending

    def fails(*args, **kwargs):
        raise warpgs.DataError("a map step that fails before its optimisation")

    monkeypatch.setattr(rec._mapper, "step", fails)
    with pytest.raises(warpgs.DataError):
        rec.step(frames[1])
    assert rec._pending is waiting
    assert rec.flush()  # frame 0's update still runs


def test_a_step_failing_after_the_update_ran_keeps_its_delta(frames, monkeypatch):
    alone = _reconstructor("cpu", False)
    expected = alone.step(frames[0])
    rec = _reconstructor("cpu", True)
    rec.step(frames[0])

    def fails(*args, **kwargs):
        raise warpgs.DataError("a failure after the map step")

    monkeypatch.setattr(rec._quality, "add", fails)
    with pytest.raises(warpgs.DataError):
        rec.step(frames[1])
    monkeypatch.undo()
    assert rec.flush() == expected  # frame 0's update ran during the failed step: reported now


def test_a_failed_overlapped_update_lets_the_frame_finish_and_is_sent_again(frames, monkeypatch):
    alone, rec = _reconstructor("cpu", False), _reconstructor("cpu", True)
    for f in frames[:3]:
        alone.step(f)
    rec.step(frames[0])
    update = rec.store.update

    def fails_once(*args, **kwargs):
        monkeypatch.setattr(rec.store, "update", update)
        raise warpgs.DataError("a store update that fails")

    monkeypatch.setattr(rec.store, "update", fails_once)
    with pytest.raises(warpgs.DataError):
        rec.step(frames[1])
    assert rec.frames == 2 and not rec._mapper.raster.fixed_keys  # the map step finished
    rec.step(frames[2])
    rec.flush()
    # frame 0's surfels came with frame 1's: the store holds the same surfels (their faces may differ, as
    # one update over both frames' changes rebuilds differently from two)
    np.testing.assert_array_equal(rec._feed.state_dict()["in_store"], alone._feed.state_dict()["in_store"])
    assert rec.counts()["triangles"] > 0


def test_loading_a_state_drops_a_waiting_update(frames):
    rec = _reconstructor("cpu", True)
    rec.step(frames[0])
    state = rec.state_dict()  # frame 0's mesh
    rec.step(frames[1])  # frame 1's update waits
    rec.load_state_dict(state)
    assert rec.flush() == MeshDelta()


@pytest.mark.parametrize("first, later, expected", [
    (MeshDelta([1], [2], [3]), MeshDelta(), MeshDelta([1], [2], [3])),
    (MeshDelta(), MeshDelta([1], [2], [3]), MeshDelta([1], [2], [3])),
    (MeshDelta(added=[1]), MeshDelta(changed=[1]), MeshDelta(added=[1])),
    (MeshDelta(added=[1]), MeshDelta(removed=[1]), MeshDelta(removed=[1])),  # as taking both in turn would
    (MeshDelta(removed=[1]), MeshDelta(added=[1]), MeshDelta(changed=[1])),  # there before and after
    (MeshDelta(changed=[1]), MeshDelta(removed=[1]), MeshDelta(removed=[1])),
    (MeshDelta(changed=[2, 1]), MeshDelta(changed=[1], added=[4]), MeshDelta([4], [1, 2], [])),
])
def test_deltas_compose(first, later, expected):
    assert first.then(later) == expected


def test_overlapped_updates_with_surfels_moving_off_the_device_make_the_same_mesh():
    """With a device budget far below the map, frozen regions leave the device and come back while updates
    wait; an update works from its own host copy of the changes, so the mesh is still the sequential one."""
    meshes = []
    for overlap in (False, True):
        cfg = warpgs.config_from_dict({
            "source": {"type": "synthetic", "scene": "room", "max_frames": 6,
                       "intrinsics": {"width": 32, "height": 24, "fx": 26, "fy": 26, "cx": 15.5, "cy": 11.5}},
            "mapping": {"iterations": 5, "n_obs": 2}, "meshing": {"overlap": overlap},
            "memory": {"device_budget_mb": 0.01, "keep_radius": 0.5}, "device": "cpu"})
        rec = warpgs.Reconstructor(cfg, device="cpu")
        for frame in warpgs.open_source(cfg.source, device="cpu"):
            rec.step(frame)
        rec.flush()
        assert rec.counts()["surfels_on_host"] > 0
        meshes.append(_mesh(rec))
    for a, b in zip(*meshes):
        np.testing.assert_array_equal(a, b)


def test_the_cuda_comparison_allows_rounding_and_catches_a_misplaced_share():
    """tests/same_runs.py on CUDA: rounding-sized moves and one surfel more pass; 5 % of the points 1 cm off fail."""
    rng = np.random.default_rng(0)
    points = rng.uniform(0.0, 2.0, (2000, 3))
    colours = rng.uniform(0.0, 1.0, (2000, 3))
    rounded = (points[1:] + rng.uniform(-2e-4, 2e-4, (1999, 3)), colours[1:])
    assert_same_points((points, colours), rounded, "cuda:0")
    misplaced = points.copy()
    misplaced[::20] += 0.01
    with pytest.raises(AssertionError, match="100 of 2000 points unmatched"):
        assert_same_points((misplaced, colours), (points, colours), "cuda:0")
    with pytest.raises(AssertionError):
        assert_same_points((points, colours), (points[1:], colours[1:]), "cpu")
