"""The keyframes mapping optimises over: the window of the newest frames and the pool of past frames."""

import numpy as np
import pytest
import warp as wp

from warpgs.errors import DataError
from warpgs.mapping.keyframes import Keyframes
from warpgs.sources.frame import Frame

W, H = 4, 3
K = np.array([[3.0, 0, 1.5], [0, 3.0, 1.0], [0, 0, 1]])


def _frame(i: int, x: float, turn_deg: float = 0.0) -> Frame:
    """Frame i, camera at (x, 0, 0) turned about y; its images hold i, so where a copy came from shows."""
    a = np.radians(turn_deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    T[0, 3] = x
    return Frame(i, float(i), np.full((H, W, 3), i / 100, np.float32), np.full((H, W), 1.0 + i, np.float32), K, T)


def _keyframes(device, window=2, past=3, share=0.5):
    return Keyframes(window, past, W, H, device, past_share=share, min_move=0.05, min_turn=5.0)


def _past_indices(kf: Keyframes) -> list[int]:
    """The frames in the pool, by the index their depth holds, oldest first."""
    ring = kf.past
    slots = [(ring.next + i) % len(ring) for i in range(len(ring))]
    return [int(ring.depth[s].numpy()[0]) - 1 for s in slots if ring.cameras[s] is not None]


def test_frames_leaving_the_window_join_the_pool_and_the_oldest_leave_it(device):
    kf = _keyframes(device)
    for i in range(7):
        kf.push(_frame(i, 0.1 * i))
    assert _past_indices(kf) == [2, 3, 4]  # 0..4 left the window (5, 6 in it); the pool holds 3
    window = sorted(int(kf.window.depth[s].numpy()[0]) - 1 for s in kf.window.filled())
    assert window == [5, 6]
    assert kf.past.cameras[kf.past.newest()][1][0, 3] == pytest.approx(0.4)


def test_a_loaded_frame_gives_its_images_past_frames_to_8_bits(device):
    kf = _keyframes(device)
    rng = np.random.default_rng(1)
    colours = [rng.random((H, W, 3), dtype=np.float32) for _ in range(4)]
    for i, c in enumerate(colours):
        f = _frame(i, 0.1 * i)
        kf.push(Frame(f.index, f.timestamp, c, f.depth, f.K, f.T_wc))
    rgb = wp.zeros(W * H, dtype=wp.vec3, device=device)
    depth = wp.zeros(W * H, dtype=float, device=device)
    for ring, exact in ((kf.window, True), (kf.past, False)):
        for slot in ring.filled():
            K_, T = kf.load(ring, slot, rgb, depth)
            i = int(round(T[0, 3] / 0.1))
            expected = colours[i].reshape(-1, 3)
            got = rgb.numpy()
            if exact:
                np.testing.assert_array_equal(got, expected)
            else:  # the nearest of 256 levels
                np.testing.assert_allclose(got, np.round(expected * 255) / 255, atol=1e-6)
                assert np.abs(got - expected).max() <= 0.5 / 255 + 1e-6
            np.testing.assert_array_equal(depth.numpy(), 1.0 + i)
            np.testing.assert_array_equal(K_, K)


def test_a_frame_joins_the_pool_only_where_the_camera_moved_or_turned_enough(device):
    kf = _keyframes(device, past=8)
    poses = [(0.0, 0), (0.01, 0), (0.02, 0), (0.06, 0), (0.06, 3), (0.06, 6), (0.07, 6), (0.07, 6), (0.07, 6)]
    for i, (x, turn) in enumerate(poses):
        kf.push(_frame(i, x, turn))
    # 0 joins (the first), 1-2 stay within 5 cm of it, 3 is 6 cm away, 4 turned 3 deg, 5 turned 6 deg
    assert _past_indices(kf) == [0, 3, 5]


def test_iterations_go_to_past_frames_at_their_share(device):
    kf = _keyframes(device, share=0.3)
    rng = np.random.default_rng(0)
    kf.push(_frame(0, 0.0))
    kf.push(_frame(1, 0.1))
    assert all(ring is kf.window for ring, _ in kf.choose(50, rng))  # nothing has left the window yet
    for i in range(2, 6):
        kf.push(_frame(i, 0.1 * i))
    picks = kf.choose(4000, rng)
    share = np.mean([ring is kf.past for ring, _ in picks])
    assert share == pytest.approx(0.3, abs=0.03)
    assert {slot for ring, slot in picks if ring is kf.past} == set(kf.past.filled())
    assert {slot for ring, slot in picks if ring is kf.window} == set(kf.window.filled())
    near = kf.choose(400, rng, near=(np.array([0.15, 0.0, 0.0]), 0.1))  # cameras at x = 0.1 and 0.2 of 0.1-0.3
    xs = sorted({round(kf.past.cameras[s][1][0, 3], 6) for ring, s in near if ring is kf.past})
    assert xs == [0.1, 0.2]
    none = _keyframes(device, past=0)
    for i in range(4):
        none.push(_frame(i, 0.1 * i))
    assert all(ring is none.window for ring, _ in none.choose(50, rng))


def test_state_round_trips_and_refuses_another_pool_size(device):
    kf = _keyframes(device)
    for i in range(5):
        kf.push(_frame(i, 0.1 * i))
    state = kf.state_dict()
    back = _keyframes(device)
    back.load_state_dict(state)
    assert _past_indices(back) == _past_indices(kf)
    assert back.window.next == kf.window.next and back.past.next == kf.past.next
    for a, b in ((kf.window, back.window), (kf.past, back.past)):
        for s in range(len(a)):
            np.testing.assert_array_equal(a.rgb[s].numpy(), b.rgb[s].numpy())
            assert (a.cameras[s] is None) == (b.cameras[s] is None)
    with pytest.raises(DataError, match="past-frame pool of 3 frames, the config asks for 5"):
        _keyframes(device, past=5).load_state_dict(state)
    empty = _keyframes(device, past=0)
    empty.load_state_dict(_keyframes(device, past=0).state_dict())
    assert empty.past.filled() == []
