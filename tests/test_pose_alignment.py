"""mapping.align_poses: a frame whose given pose is off is aligned to the map, against the synthetic scene's
exact poses."""

import dataclasses
import itertools

import numpy as np
import pytest

import warpgs
from warpgs.mapping.pose_alignment import rotation_from_vector, turn_degrees

WIDTH, HEIGHT, FOCAL = 96, 72, 78.0


def _config(device, align: bool) -> warpgs.Config:
    return warpgs.config_from_dict({
        "source": {"type": "synthetic", "scene": "room", "max_frames": 8,
                   "intrinsics": {"width": WIDTH, "height": HEIGHT, "fx": FOCAL, "fy": FOCAL,
                                  "cx": (WIDTH - 1) / 2, "cy": (HEIGHT - 1) / 2}},
        "mapping": {"iterations": 3, "align_poses": align}, "device": device}, "room, poses aligned")


def _off(T_wc: np.ndarray, turn_deg: float, shift: float) -> np.ndarray:
    """T_wc moved in the world by a turn about a tilted axis through the camera and a shift."""
    axis = np.array([0.3, 1.0, -0.2]) / np.linalg.norm([0.3, 1.0, -0.2])
    off = T_wc.copy()
    off[:3, :3] = rotation_from_vector(np.radians(turn_deg) * axis) @ T_wc[:3, :3]
    off[:3, 3] += shift * np.array([0.6, -0.3, 0.74])
    return off


def _pose_error(T: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """Degrees and metres between two camera-to-world poses."""
    return turn_degrees((T @ np.linalg.inv(truth))[:3, :3]), float(np.linalg.norm(T[:3, 3] - truth[:3, 3]))


@pytest.fixture(scope="module")
def frames():
    source = warpgs.open_source(_config("cpu", True).source, device="cpu")
    return list(itertools.islice(source, 8))


def test_a_frame_given_off_is_aligned_to_the_map(device, frames):
    """After six frames mapped at their exact poses, the next frame given 2 deg and 3 cm off comes back to
    where the same frame given exactly goes: the pose that fits the map best, which lies within the map's own
    error of the exact one (this small, briefly fitted map renders about 5 mm in front of the sensor's depth).
    With alignment off the given pose stays."""
    rec = warpgs.Reconstructor(_config(device, True), device=device)
    for frame in frames[:6]:
        rec.step(frame)
    truth = frames[6].T_wc
    given = dataclasses.replace(frames[6], T_wc=_off(truth, 2.0, 0.03))
    assert min(_pose_error(given.T_wc, truth)) > 0.02
    aligned, best = rec.aligned_pose(given), rec.aligned_pose(frames[6])
    turn, shift = _pose_error(aligned, best)
    assert turn < 0.02 and shift < 0.001, (turn, shift)
    turn, shift = _pose_error(aligned, truth)
    assert turn < 0.25 and shift < 0.012, (turn, shift)
    plain = warpgs.Reconstructor(_config(device, False), device=device)
    plain.step(frames[0])
    np.testing.assert_array_equal(plain.aligned_pose(given), given.T_wc)


def test_a_correction_carries_to_the_frames_after_it(device, frames):
    """A scan whose poses all drift by the same offset from frame 3 on: the map's frames after it are aligned
    to the first frames' map, and a frame that was not mapped starts from its predecessor's correction."""
    rec = warpgs.Reconstructor(_config(device, True), device=device)
    for frame in frames[:3]:
        rec.step(frame)
    for frame in frames[3:5]:
        rec.step(dataclasses.replace(frame, T_wc=_off(frame.T_wc, 1.5, 0.02)))
    held_out = dataclasses.replace(frames[6], T_wc=_off(frames[6].T_wc, 1.5, 0.02))
    np.testing.assert_allclose(rec._alignment.start(6, held_out.T_wc), rec._alignment.start(4, held_out.T_wc))
    turn, shift = _pose_error(rec._alignment.start(6, held_out.T_wc), frames[6].T_wc)
    assert turn < 0.3 and shift < 0.015, (turn, shift)
    turn, shift = _pose_error(rec.aligned_pose(held_out), rec.aligned_pose(frames[6]))
    assert turn < 0.02 and shift < 0.001, (turn, shift)


def test_a_resumed_scan_keeps_its_corrections(tmp_path, frames):
    """The corrections travel in the checkpoint: resumed after drifting frames, the next frame starts where
    it would have without the interruption."""
    rec = warpgs.Reconstructor(_config("cpu", True), device="cpu")
    for frame in frames[:3]:
        rec.step(frame)
    rec.step(dataclasses.replace(frames[3], T_wc=_off(frames[3].T_wc, 1.5, 0.02)))
    resumed = warpgs.Reconstructor.load(rec.save(tmp_path / "rec.npz"), _config("cpu", True), device="cpu")
    given = _off(frames[6].T_wc, 1.5, 0.02)
    np.testing.assert_array_equal(resumed._alignment.start(6, given), rec._alignment.start(6, given))
    assert _pose_error(resumed._alignment.start(6, given), given)[0] > 1.0
