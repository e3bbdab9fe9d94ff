"""Frame readers: each format read back against the frames its fixture wrote, the base policies (stride,
max_frames, intrinsics override, on_bad_frame) through real readers, index-file errors, and real frames of
ICL-NUIM / Redwood and TUM RGB-D (README, Test data: the folder WARPGS_TEST_DATA names, else ../shared/data beside
the repository; these tests skip without it)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import fixtures
from warpgs.config import Intrinsics, SourceConfig
from warpgs.errors import DataError, FrameError
from warpgs.sources import open_source
from warpgs.sources.frame import intrinsics_matrix
from warpgs.sources.imageio import read_depth, read_rgb
from warpgs.sources.scannetpp import nerfstudio_to_opencv

DATA = Path(os.environ.get("WARPGS_TEST_DATA") or Path(__file__).resolve().parents[2] / "shared" / "data")
JPEG_TOLERANCE = 0.03  # largest per-channel error of a smooth image at quality 100, in [0, 1] units


def open_(type_, root, **options):
    return open_source(SourceConfig(type=type_, path=str(root), **options))


def assert_frames_equal(read, truth, rgb_atol=0.0):
    assert len(read) == len(truth)
    for got, want in zip(read, truth):
        assert got.index == want.index
        assert got.timestamp == pytest.approx(want.timestamp, abs=1e-9)
        assert got.files == want.files
        assert got.rgb.dtype == np.float32 and got.rgb.shape == want.rgb.shape
        np.testing.assert_allclose(got.rgb, want.rgb, atol=rgb_atol + 1e-6)
        assert got.depth.dtype == np.float32
        np.testing.assert_allclose(got.depth, want.depth, rtol=1e-6, atol=0)
        np.testing.assert_allclose(got.K, want.K, atol=1e-9)
        assert got.T_wc.dtype == np.float64
        np.testing.assert_allclose(got.T_wc, want.T_wc, atol=1e-6)


# ---- each format round-trips ------------------------------------------------------------------------------

def test_replica_round_trip(tmp_path):
    truth = fixtures.write_replica(tmp_path)
    read = list(open_("replica", tmp_path, intrinsics=fixtures.intrinsics_config(truth[0])))
    assert_frames_equal(read, truth, rgb_atol=JPEG_TOLERANCE)


def test_replica_default_camera(tmp_path):
    K = intrinsics_matrix(600.0, 600.0, 599.5, 339.5)
    truth = fixtures.write_replica(tmp_path, n=1, width=1200, height=680, K=K)
    assert_frames_equal(list(open_("replica", tmp_path)), truth, rgb_atol=JPEG_TOLERANCE)


def test_tum_round_trip_associates_by_nearest_timestamp(tmp_path):
    truth = fixtures.write_tum(tmp_path)  # jittered streams, one unmatched depth and one lonely colour image
    source = open_("tum", tmp_path, intrinsics=fixtures.intrinsics_config(truth[0]))
    assert len(source) == len(truth)
    assert_frames_equal(list(source), truth)


def test_tum_default_camera_on_real_frame(tmp_path):
    folder = _real("tum_frame")
    for name in ("TUM_color.png", "TUM_depth.png"):
        os.symlink(folder / name, tmp_path / name)
    (tmp_path / "rgb.txt").write_text("# color images\n1.000000 TUM_color.png\n")
    (tmp_path / "depth.txt").write_text("1.010000 TUM_depth.png\n")
    (tmp_path / "groundtruth.txt").write_text("0.9950 0.1 0.2 0.3 0 0 0 1\n")
    (frame,) = list(open_("tum", tmp_path))
    np.testing.assert_array_equal(frame.K, intrinsics_matrix(525.0, 525.0, 319.5, 239.5))
    assert frame.timestamp == pytest.approx(1.01)
    np.testing.assert_allclose(frame.T_wc[:3, 3], [0.1, 0.2, 0.3])
    np.testing.assert_allclose(frame.T_wc[:3, :3], np.eye(3))


def test_tum_without_any_match_is_a_data_error(tmp_path):
    fixtures.write_tum(tmp_path)
    lines = (tmp_path / "groundtruth.txt").read_text().splitlines()
    shifted = [ln if ln.startswith("#") else f"{float(ln.split()[0]) + 5:.4f} " + ln.split(" ", 1)[1] for ln in lines]
    (tmp_path / "groundtruth.txt").write_text("\n".join(shifted) + "\n")
    with pytest.raises(DataError, match="within 0.02 s"):
        open_("tum", tmp_path)


@pytest.mark.parametrize("colour_folder, ext", [("image", ".png"), ("color", ".jpg")])
def test_redwood_round_trip(tmp_path, colour_folder, ext):
    truth = fixtures.write_redwood(tmp_path, colour_folder=colour_folder, ext=ext, first_id=3)
    read = list(open_("redwood", tmp_path))  # intrinsics from camera.json
    assert_frames_equal(read, truth, rgb_atol=JPEG_TOLERANCE if ext == ".jpg" else 0.0)


def test_redwood_camera_primesense_json_is_column_major(tmp_path):
    K = intrinsics_matrix(40.0, 41.0, 15.0, 12.5)
    truth = fixtures.write_redwood(tmp_path, n=1, camera_file="camera_primesense.json", K=K)
    (frame,) = list(open_("redwood", tmp_path))
    np.testing.assert_array_equal(frame.K, truth[0].K)


def test_redwood_without_camera_file_uses_icl_nuim_camera(tmp_path):
    fixtures.write_redwood(tmp_path, n=1, camera_file=None)
    with pytest.raises(FrameError, match="32x24 but the default ICL-NUIM camera is for 640x480"):
        list(open_("redwood", tmp_path))


def test_scannetpp_dslr_round_trip(tmp_path):
    truth = fixtures.write_scannetpp_dslr(tmp_path)
    source = open_("scannetpp", tmp_path)
    assert source.capture == "dslr"
    assert_frames_equal(list(source), truth, rgb_atol=JPEG_TOLERANCE)


def test_scannetpp_dslr_prefers_dslr_over_iphone(tmp_path):
    fixtures.write_scannetpp_iphone(tmp_path)
    truth = fixtures.write_scannetpp_dslr(tmp_path)
    assert open_("scannetpp", tmp_path).capture == "dslr"
    (tmp_path / "dslr" / "undistorted_depths").rename(tmp_path / "dslr" / "render_depth")
    assert open_("scannetpp", tmp_path).capture == "iphone"  # DSLR without undistorted depth is unusable
    assert len(truth) == 4


def test_scannetpp_nerfstudio_pose_matches_published_colmap_pose():
    # Scene 56a0ec536c, image DSC03534: the camera-to-world from colmap/images.txt and the transform_matrix of
    # nerfstudio/transforms.json, as quoted in nerfstudio pull request 2498.
    colmap = np.array([[-0.74302961, 0.32258907, -0.58638137, 3.327299],
                       [0.66483297, 0.45637146, -0.59137312, 2.70114165],
                       [0.07683719, -0.82925348, -0.55356532, 1.35660008],
                       [0.0, 0.0, 0.0, 1.0]])
    nerfstudio = np.array([[0.66483301, -0.45637144, 0.591373122, 2.70114157],
                           [-0.74302967, -0.322589057, 0.586381441, 3.32729927],
                           [-0.07683724, -0.829253521, -0.55356538, -1.35660021],
                           [0.0, 0.0, 0.0, 1.0]])
    np.testing.assert_allclose(nerfstudio_to_opencv(nerfstudio), colmap, atol=1e-6)


def test_scannetpp_iphone_round_trip_shrinks_colour_to_depth(tmp_path):
    truth = fixtures.write_scannetpp_iphone(tmp_path)  # colour 64x48, depth 32x24
    source = open_("scannetpp", tmp_path)
    assert source.capture == "iphone"
    read = list(source)
    assert_frames_equal(read, truth, rgb_atol=JPEG_TOLERANCE)
    # a full-size K with the principal point at the image centre keeps it at the centre of the small image
    np.testing.assert_allclose(read[0].K[:2, 2], [15.5 + 0.5, 11.5 - 1.0])


def test_scannetpp_without_either_capture_is_a_data_error(tmp_path):
    with pytest.raises(DataError, match="transforms_undistorted.json.*pose_intrinsic_imu.json"):
        open_("scannetpp", tmp_path)


# ---- stride, max_frames, intrinsics override -------------------------------------------------------------

@pytest.mark.parametrize("stride, max_frames, expected", [(1, None, [0, 1, 2, 3, 4]), (2, None, [0, 2, 4]),
                                                          (1, 2, [0, 1]), (2, 2, [0, 2]), (3, 10, [0, 3])])
def test_stride_and_max_frames(tmp_path, stride, max_frames, expected):
    truth = fixtures.write_redwood(tmp_path, n=5)
    source = open_("redwood", tmp_path, stride=stride, max_frames=max_frames)
    read = list(source)
    assert len(source) == len(expected)
    assert_frames_equal(read, [truth[i] for i in expected])


def test_the_held_out_view_is_the_frame_the_stride_skips(tmp_path):
    """Stride 2 maps frames 0, 2, 4: the view held out beside frame 4 is frame 3, read as the frames are; with
    every frame mapped, or beside the first, there is none."""
    truth = fixtures.write_redwood(tmp_path, n=5)
    title, frame = open_("redwood", tmp_path, stride=2).held_out_view(4)
    assert title == "held-out frame 3"
    assert_frames_equal([frame], [truth[3]])
    assert open_("redwood", tmp_path).held_out_view(4) is None
    assert open_("redwood", tmp_path, stride=2).held_out_view(0) is None


def test_intrinsics_override_replaces_format_camera(tmp_path):
    fixtures.write_redwood(tmp_path, n=2)
    override = Intrinsics(width=32, height=24, fx=20.0, fy=21.0, cx=16.0, cy=11.0)
    for frame in open_("redwood", tmp_path, intrinsics=override):
        np.testing.assert_array_equal(frame.K, intrinsics_matrix(20.0, 21.0, 16.0, 11.0))


def test_intrinsics_override_of_another_size_is_a_frame_error(tmp_path):
    truth = fixtures.write_redwood(tmp_path, n=1)
    override = Intrinsics(width=640, height=480, fx=525.0, fy=525.0, cx=319.5, cy=239.5)
    with pytest.raises(FrameError, match="32x24 but source.intrinsics says 640x480") as err:
        list(open_("redwood", tmp_path, intrinsics=override))
    assert truth[0].files[1] in str(err.value)


# ---- bad frames -----------------------------------------------------------------------------------------

def _corrupt_bytes(frame):
    Path(frame.files[0]).write_bytes(b"\x89PNG\r\n\x1a\n this is not really an image")
    return frame.files[0], "not a readable image"


def _missing_image(frame):
    os.remove(frame.files[1])
    return frame.files[1], "does not exist"


def _size_mismatch(frame):
    colour = cv2.imread(frame.files[0], cv2.IMREAD_UNCHANGED)
    cv2.imwrite(frame.files[0], colour[:-2, :-2])
    return frame.files[0], "sizes must match"


def _all_zero_depth(frame):
    cv2.imwrite(frame.files[1], np.zeros((24, 32), np.uint16))
    return frame.files[1], "depth map is empty"


def _eight_bit_depth(frame):
    cv2.imwrite(frame.files[1], np.full((24, 32), 200, np.uint8))
    return frame.files[1], "16-bit integer or 32-bit float, got uint8"


def _grey_colour(frame):
    cv2.imwrite(frame.files[0], np.full((24, 32), 200, np.uint8))
    return frame.files[0], "3 channels, got 1"


def _nan_pose(frame):
    log = Path(frame.files[0]).parents[1] / "trajectory.log"
    lines = log.read_text().splitlines()
    lines[5 * frame.index + 2] = "nan 0 0 0"
    log.write_text("\n".join(lines) + "\n")
    return frame.files[0], "pose contains NaN or inf"


BAD_FRAMES = [_corrupt_bytes, _missing_image, _size_mismatch, _all_zero_depth, _eight_bit_depth, _grey_colour,
              _nan_pose]


@pytest.mark.parametrize("spoil", BAD_FRAMES, ids=lambda f: f.__name__.strip("_"))
def test_bad_frame_is_an_error_naming_the_file(tmp_path, spoil):
    truth = fixtures.write_redwood(tmp_path, n=3)
    file, message = spoil(truth[1])
    frames = iter(open_("redwood", tmp_path, on_bad_frame="error"))
    assert next(frames).index == 0
    with pytest.raises(FrameError, match=message) as err:
        next(frames)
    assert err.value.index == 1 and file in str(err.value)


@pytest.mark.parametrize("spoil", BAD_FRAMES, ids=lambda f: f.__name__.strip("_"))
def test_bad_frame_is_skipped_under_skip(tmp_path, spoil, capsys):
    truth = fixtures.write_redwood(tmp_path, n=3)
    file, message = spoil(truth[1])
    source = open_("redwood", tmp_path, on_bad_frame="skip")
    assert_frames_equal(list(source), [truth[0], truth[2]])
    assert len(source.skipped) == 1 and file in source.skipped[0] and message.split(",")[0] in source.skipped[0]
    assert "skipping frame 1" in capsys.readouterr().err


# ---- index files ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("type_, write, index_file", [
    ("replica", fixtures.write_replica, "traj.txt"),
    ("tum", fixtures.write_tum, "rgb.txt"),
    ("tum", fixtures.write_tum, "depth.txt"),
    ("tum", fixtures.write_tum, "groundtruth.txt"),
    ("redwood", fixtures.write_redwood, "trajectory.log"),
    ("scannetpp", fixtures.write_scannetpp_iphone, "iphone/pose_intrinsic_imu.json"),
])
def test_missing_index_file_is_a_data_error_naming_it(tmp_path, type_, write, index_file):
    write(tmp_path, n=2)
    os.remove(tmp_path / index_file)
    with pytest.raises(DataError, match=str(tmp_path / index_file).replace(".", r"\.")):
        open_(type_, tmp_path)


@pytest.mark.parametrize("type_, write, index_file, line, bad, message", [
    ("replica", fixtures.write_replica, "traj.txt", 2, "1 0 0 0 0 1 0 0", "line 2: expected 16 numbers, got 8"),
    ("replica", fixtures.write_replica, "traj.txt", 1, "x " * 16, "line 1: expected 16 numbers"),
    ("tum", fixtures.write_tum, "groundtruth.txt", 5, "1.0 2.0 3.0", "line 5: expected 8 fields, got 3"),
    ("tum", fixtures.write_tum, "rgb.txt", 4, "abc rgb/x.png", "line 4: 'abc' is not a number"),
    ("redwood", fixtures.write_redwood, "trajectory.log", 1, "0 0", "line 1: expected a frame header of 3 integers"),
    ("redwood", fixtures.write_redwood, "trajectory.log", 8, "1 0 0", "line 8: expected a matrix row of 4 numbers"),
])
def test_malformed_index_line_is_a_data_error_naming_file_and_line(tmp_path, type_, write, index_file, line, bad,
                                                                   message):
    write(tmp_path, n=2)
    path = tmp_path / index_file
    lines = path.read_text().splitlines()
    lines[line - 1] = bad
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DataError, match=message) as err:
        open_(type_, tmp_path)
    assert str(path) in str(err.value)


def test_truncated_trajectory_log_is_a_data_error(tmp_path):
    fixtures.write_redwood(tmp_path, n=2)
    path = tmp_path / "trajectory.log"
    path.write_text("\n".join(path.read_text().splitlines()[:-1]) + "\n")
    with pytest.raises(DataError, match="ends inside a pose"):
        open_("redwood", tmp_path)


def test_malformed_json_is_a_data_error_naming_file(tmp_path):
    fixtures.write_scannetpp_dslr(tmp_path, n=2)
    path = tmp_path / "dslr" / "nerfstudio" / "transforms_undistorted.json"
    path.write_text(path.read_text()[:-5])
    with pytest.raises(DataError, match="transforms_undistorted.json: line .* not valid JSON"):
        open_("scannetpp", tmp_path)
    path.write_text(json.dumps({"fl_x": 1.0, "frames": []}))
    with pytest.raises(DataError, match="missing key 'w'"):
        open_("scannetpp", tmp_path)


def test_malformed_iphone_pose_is_a_data_error_naming_file_and_frame(tmp_path):
    fixtures.write_scannetpp_iphone(tmp_path, n=2)
    path = tmp_path / "iphone" / "pose_intrinsic_imu.json"
    meta = json.loads(path.read_text())
    meta["frame_000010"]["aligned_pose"] = [[1, 0, 0], [0, 1, 0]]
    path.write_text(json.dumps(meta))
    with pytest.raises(DataError, match="pose_intrinsic_imu.json: frame 'frame_000010': aligned_pose: expected a 4x4"):
        open_("scannetpp", tmp_path)


def test_bad_camera_json_is_a_data_error_naming_file(tmp_path):
    fixtures.write_redwood(tmp_path, n=1)
    (tmp_path / "camera.json").write_text(json.dumps({"width": 32, "height": 24, "intrinsic_matrix": [1, 2]}))
    with pytest.raises(DataError, match="camera.json: .*9"):
        open_("redwood", tmp_path)


# ---- imageio --------------------------------------------------------------------------------------------

def test_read_depth_float_tiff_is_metres_and_non_finite_is_missing(tmp_path):
    depth = np.array([[1.25, np.nan], [np.inf, -1.0]], np.float32)
    cv2.imwrite(str(tmp_path / "d.tiff"), depth)
    np.testing.assert_array_equal(read_depth(tmp_path / "d.tiff", 0, 1000.0), [[1.25, 0], [0, 0]])


def test_read_rgb_converts_bgr_and_16_bit(tmp_path):
    bgr = np.zeros((2, 3, 3), np.uint16)
    bgr[..., 0] = 65535  # blue
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    rgb = read_rgb(tmp_path / "c.png", 0)
    np.testing.assert_array_equal(rgb[..., 2], 1.0)
    np.testing.assert_array_equal(rgb[..., :2], 0.0)


def test_read_of_empty_file_is_a_frame_error(tmp_path):
    (tmp_path / "e.png").write_bytes(b"")
    with pytest.raises(FrameError, match="e.png.*empty"):
        read_rgb(tmp_path / "e.png", 7)


# ---- real data ------------------------------------------------------------------------------------------

def _real(name):
    if not (DATA / name).is_dir():
        pytest.skip(f"{DATA / name} not present: set WARPGS_TEST_DATA to the test data folder (README, Test data)")
    return DATA / name


def _reprojection_error(a, b, step=4):
    """Median |depth of b's points seen from a - a's depth| over pixels both see: small if poses are T_wc."""
    v, u = np.mgrid[0:b.height:step, 0:b.width:step]
    z = b.depth[v, u]
    keep = z > 0
    pix = np.stack([u[keep] * 1.0, v[keep] * 1.0, np.ones(keep.sum())])
    cam_b = np.linalg.inv(b.K) @ pix * z[keep]
    world = b.T_wc[:3, :3] @ cam_b + b.T_wc[:3, 3:]
    T_cw = np.linalg.inv(a.T_wc)
    cam_a = T_cw[:3, :3] @ world + T_cw[:3, 3:]
    proj = a.K @ cam_a
    ua, va = np.round(proj[0] / proj[2]).astype(int), np.round(proj[1] / proj[2]).astype(int)
    inside = (cam_a[2] > 0) & (ua >= 0) & (ua < a.width) & (va >= 0) & (va < a.height)
    seen = a.depth[va[inside], ua[inside]]
    diff = np.abs(seen - cam_a[2][inside])[seen > 0]
    return float(np.median(diff)), diff.size


def test_livingroom1_real_sequence():
    root = _real("livingroom1")
    assert len(open_("redwood", root)) == 211
    frames = list(open_("redwood", root, stride=20, max_frames=2))
    first = frames[0]
    assert (first.width, first.height) == (640, 480)
    np.testing.assert_allclose(first.T_wc, np.eye(4), atol=1e-6)
    np.testing.assert_array_equal(first.K, intrinsics_matrix(525.0, 525.0, 319.5, 239.5))
    valid = first.depth[first.depth > 0]
    assert valid.size > 0.5 * first.depth.size
    assert 0.3 < valid.min() and valid.max() < 10.0
    assert 0.0 < first.rgb.mean() < 1.0
    error, count = _reprojection_error(frames[0], frames[1])
    assert count > 1000 and error < 0.02  # frames 0 and 20 agree to 2 cm: poses are camera-to-world, OpenCV axes


def test_redwood_gt5_real_sequence():
    root = _real("redwood_gt5")
    frames = list(open_("redwood", root))
    assert len(frames) == 5 and frames[4].files[0].endswith("color/00004.jpg")
    error, count = _reprojection_error(frames[0], frames[4])
    assert count > 1000 and error < 0.03  # noisy depth, ground-truth poses


def test_tum_real_frame_through_imageio():
    root = _real("tum_frame")
    depth = read_depth(root / "TUM_depth.png", 0, 5000.0)
    rgb = read_rgb(root / "TUM_color.png", 0)
    assert depth.shape == (480, 640) and rgb.shape == (480, 640, 3)
    raw = cv2.imread(str(root / "TUM_depth.png"), cv2.IMREAD_UNCHANGED)
    np.testing.assert_allclose(depth, raw / 5000.0, rtol=1e-6)
    valid = depth[depth > 0]
    assert valid.size > 0.5 * depth.size and 0.3 < np.median(valid) < 10.0


def _synthetic(tmp_path, **options):
    from warpgs.config import config_from_dict

    return open_source(config_from_dict({"source": {
        "type": "synthetic", "scene": "room", "max_frames": 6, **options,
        "intrinsics": {"width": 16, "height": 12, "fx": 13, "fy": 13, "cx": 7.5, "cy": 5.5}}}).source, device="cpu")


SOURCES = {  # a source of each kind, opened on a folder its fixture wrote
    "synthetic": _synthetic,
    "replica": lambda root, **o: open_("replica", root, intrinsics=fixtures.intrinsics_config(
        fixtures.write_replica(root, n=6)[0]), **o),
    "tum": lambda root, **o: open_("tum", root, intrinsics=fixtures.intrinsics_config(
        fixtures.write_tum(root, n=6)[0]), **o),
    "redwood": lambda root, **o: fixtures.write_redwood(root, n=6) and open_("redwood", root, **o),
    "scannetpp_dslr": lambda root, **o: fixtures.write_scannetpp_dslr(root, n=6) and open_("scannetpp", root, **o),
    "scannetpp_iphone": lambda root, **o: fixtures.write_scannetpp_iphone(root, n=6) and open_("scannetpp", root, **o),
}


@pytest.mark.parametrize("kind", sorted(SOURCES))
@pytest.mark.parametrize("stride", [1, 2])
def test_frames_after_an_index_are_the_rest_of_a_full_read_and_nothing_before_is_loaded(tmp_path, kind, stride):
    source = SOURCES[kind](tmp_path, stride=stride)
    full = list(source)
    assert len(full) >= 3 and [f.index for f in full] == list(range(0, stride * len(full), stride))
    loaded = []
    load = source._load
    source._load = lambda i: loaded.append(i) or load(i)
    for k in range(len(full) + 1):
        loaded.clear()
        after = list(source.frames_after(full[k - 1].index if k else -1))
        assert loaded == [f.index for f in full[k:]]  # the frames before are not even opened
        assert len(after) == len(full) - k
        for got, want in zip(after, full[k:]):
            assert (got.index, got.timestamp, got.files) == (want.index, want.timestamp, want.files)
            for name in ("rgb", "depth", "K", "T_wc"):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
