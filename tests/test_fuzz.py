"""Seeded random corruption of every kind of input: images, depth images, pose files and scene files.

Each case must end in one of warpgs' own errors (ConfigError, DataError, FrameError) or, with
on_bad_frame: skip, in a recorded skip, and frames that do load must map without a kernel failing. A case
may not hang: each runs under an alarm. 30 cases per kind, on 32x24 images, keep the whole file near 30 s.
"""

import contextlib
import dataclasses
import shutil
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from fixtures import intrinsics_config, write_replica, write_tum
from warpgs.api import Reconstructor
from warpgs.config import SourceConfig, config_from_dict, load_config
from warpgs.errors import ConfigError, DataError, FrameError, WarpgsError
from warpgs.sources import open_source

CASES = 30
CASE_SECONDS = 30  # far above what a case takes; only a hang gets there


@contextlib.contextmanager
def _no_hang(seconds=CASE_SECONDS):
    def fail(*_):
        raise TimeoutError(f"case took more than {seconds} s")

    previous = signal.signal(signal.SIGALRM, fail)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def _truncate(data: bytes, rng) -> bytes:
    return data[: int(rng.integers(0, len(data)))]


def _random_bytes(data: bytes, rng) -> bytes:
    return rng.integers(0, 256, size=int(rng.integers(1, 2 * len(data)))).astype(np.uint8).tobytes()


def _flip_bytes(data: bytes, rng) -> bytes:
    a = np.frombuffer(data, np.uint8).copy()
    at = rng.integers(0, len(a), size=max(1, len(a) // 50))
    a[at] = rng.integers(0, 256, size=len(at))
    return a.tobytes()


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def _corrupt_colour(data: bytes, rng, shape) -> bytes:
    h, w = shape
    kind = rng.integers(0, 5)
    if kind == 0:
        return _truncate(data, rng)
    if kind == 1:
        return _random_bytes(data, rng)
    if kind == 2:
        return _flip_bytes(data, rng)
    if kind == 3:  # grey: one channel, 8 or 16 bits
        return _png(rng.integers(0, 256, size=(h, w)).astype(rng.choice([np.uint8, np.uint16])))
    return _png(rng.integers(0, 256, size=(int(rng.integers(1, 2 * h)), int(rng.integers(1, 2 * w)), 3))
                .astype(np.uint8))  # another size


def _corrupt_depth(data: bytes, rng, shape) -> bytes:
    h, w = shape
    kind = rng.integers(0, 6)
    if kind == 0:
        return _truncate(data, rng)
    if kind == 1:
        return _random_bytes(data, rng)
    if kind == 2:
        return _flip_bytes(data, rng)
    if kind == 3:  # 8-bit depth
        return _png(rng.integers(0, 256, size=(h, w)).astype(np.uint8))
    if kind == 4:  # three channels
        return _png(rng.integers(0, 65535, size=(h, w, 3)).astype(np.uint16))
    return _png(np.zeros((h, w), np.uint16))  # no depth anywhere


def _replica_config(root, frames, on_bad_frame):
    cfg = config_from_dict({"source": {"type": "replica", "path": str(root), "on_bad_frame": on_bad_frame},
                            "mapping": {"iterations": 1}})
    cfg.source.intrinsics = intrinsics_config(frames[0])
    return cfg


def _read_and_map(cfg, device, mapped: bool):
    """Read every frame (and map those that load); returns (frames read, the source)."""
    source = open_source(cfg.source)
    rec = Reconstructor(cfg, device=device) if mapped else None
    count = 0
    for frame in source:
        if rec is not None:
            rec.step(frame)
        count += 1
    return count, source


def _expect_clean_outcome(cfg, device, mapped=False):
    """The case either loads (each bad frame skipped under on_bad_frame: skip) or fails with warpgs' errors."""
    with _no_hang():
        try:
            return _read_and_map(cfg, device, mapped)
        except (ConfigError, DataError) as err:
            assert str(err) and "\n" not in str(err)
            return err


@pytest.mark.parametrize("on_bad_frame", ["error", "skip"])
def test_corrupt_colour_and_depth_images_end_in_a_frame_error_or_a_skip(tmp_path, device, on_bad_frame):
    rng = np.random.default_rng(11)
    pristine = tmp_path / "pristine"
    frames = write_replica(pristine, n=3)
    shape = frames[0].depth.shape
    for case in range(CASES):
        root = tmp_path / f"case{case}"
        shutil.copytree(pristine, root)
        cfg = _replica_config(root, frames, on_bad_frame)
        victim = int(rng.integers(0, len(frames)))
        colour, depth = frames[victim].files
        colour, depth = root / "results" / colour.rsplit("/", 1)[1], root / "results" / depth.rsplit("/", 1)[1]
        if rng.random() < 0.5:
            colour.write_bytes(_corrupt_colour(colour.read_bytes(), rng, shape))
            bad = colour
        else:
            depth.write_bytes(_corrupt_depth(depth.read_bytes(), rng, shape))
            bad = depth
        outcome = _expect_clean_outcome(cfg, device, mapped=case % 5 == 0)
        if isinstance(outcome, WarpgsError):
            assert on_bad_frame == "error" and isinstance(outcome, FrameError), outcome
            assert str(bad) in str(outcome) and outcome.index == victim
        else:
            count, source = outcome
            assert count + len(source.skipped) == len(frames)
            assert all(str(bad) in s for s in source.skipped)
            if on_bad_frame == "error":
                assert count == len(frames)


def _corrupt_pose_lines(lines: list[str], rng) -> list[str]:
    lines = list(lines)
    i = int(rng.integers(0, len(lines)))
    kind = rng.integers(0, 6)
    fields = lines[i].split()
    if kind == 0:
        fields[int(rng.integers(0, len(fields)))] = str(rng.choice(["nan", "inf", "-inf", "NaN"]))
    elif kind == 1:
        fields[int(rng.integers(0, len(fields)))] = "".join(rng.choice(list("abc,;#x?"), size=4))
    elif kind == 2:
        fields = fields[: int(rng.integers(0, len(fields)))] if rng.random() < 0.5 else fields + ["1.0"]
    elif kind == 3:
        return lines[:i] + lines[i + 1:]  # a missing line
    elif kind == 4:
        fields[int(rng.integers(0, len(fields)))] = f"{rng.uniform(-1e6, 1e6):.3f}"  # breaks the rotation
    else:
        return lines[:i] + ["".join(chr(c) for c in rng.integers(32, 127, size=20))] + lines[i + 1:]
    lines[i] = " ".join(fields)
    return lines


def test_corrupt_replica_pose_files_end_in_a_data_error(tmp_path, device):
    rng = np.random.default_rng(12)
    pristine = tmp_path / "pristine"
    frames = write_replica(pristine, n=3)
    for case in range(CASES):
        root = tmp_path / f"case{case}"
        shutil.copytree(pristine, root)
        traj = root / "traj.txt"
        traj.write_text("\n".join(_corrupt_pose_lines(traj.read_text().splitlines(), rng)) + "\n")
        cfg = _replica_config(root, frames, "error")
        outcome = _expect_clean_outcome(cfg, device)
        if isinstance(outcome, WarpgsError):
            assert "traj.txt" in str(outcome) or isinstance(outcome, FrameError)
        else:  # a dropped last line leaves fewer frames, all of them valid
            assert outcome[0] <= len(frames)


TUM_COLUMNS = {"rgb.txt": 2, "depth.txt": 2, "groundtruth.txt": 8}
TUM_MAX_TIME_DIFFERENCE = 0.02  # seconds, the association window the TUM tools use
UNIT_QUATERNION_TOLERANCE = 1e-2


def _tum_lines(path):
    """(fields) of each data line of a TUM list, or None if a line is malformed: wrong field count, a timestamp
    or pose value that is not a finite number, a quaternion that is not of unit length."""
    rows = []
    for line in path.read_text().splitlines():
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != TUM_COLUMNS[path.name]:
            return None
        numeric = fields if path.name == "groundtruth.txt" else fields[:1]
        try:
            values = [float(v) for v in numeric]
        except ValueError:
            return None
        if not np.all(np.isfinite(values)):
            return None
        if path.name == "groundtruth.txt" and abs(np.linalg.norm(values[4:]) - 1) > UNIT_QUATERNION_TOLERANCE:
            return None
        rows.append(fields)
    return rows


def _tum_expected(root):
    """What a correct reader gives for the TUM folder `root`: the name of the malformed list, or the frames as
    (timestamp, colour file, depth file, T_wc): every depth image paired with the colour image and the pose
    nearest in time, each within TUM_MAX_TIME_DIFFERENCE (a brute-force association, independent of the
    reader's search)."""
    lists = {name: _tum_lines(root / name) for name in TUM_COLUMNS}
    for name, rows in lists.items():
        if rows is None:
            return name
    rgb = sorted((float(t), str(root / p)) for t, p in lists["rgb.txt"])
    poses = []
    for t, *v in sorted(lists["groundtruth.txt"], key=lambda f: float(f[0])):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_quat([float(x) for x in v[3:]]).as_matrix()
        T[:3, 3] = [float(x) for x in v[:3]]
        poses.append((float(t), T))
    frames = []
    for t, path in sorted((float(t), str(root / p)) for t, p in lists["depth.txt"]):
        colour = min(rgb, key=lambda r: abs(r[0] - t), default=None)
        pose = min(poses, key=lambda r: abs(r[0] - t), default=None)
        if colour is None or pose is None or max(abs(colour[0] - t), abs(pose[0] - t)) > TUM_MAX_TIME_DIFFERENCE:
            continue
        frames.append((t, colour[1], path, pose[1]))
    return frames


def test_corrupt_tum_files_end_in_a_data_error(tmp_path, device):
    """A malformed list ends in a one-line DataError naming it; a list that is still well formed (a line
    dropped, a number changed to another number) is harmless: the frames read are exactly what it describes,
    or a FrameError naming the missing image it lists."""
    rng = np.random.default_rng(13)
    pristine = tmp_path / "pristine"
    frames = write_tum(pristine, n=3)
    errors = 0
    for case in range(CASES):
        root = tmp_path / f"case{case}"
        shutil.copytree(pristine, root)
        name = str(rng.choice(list(TUM_COLUMNS)))
        path = root / name
        head, body = [], []
        for line in path.read_text().splitlines():
            (head if line.startswith("#") else body).append(line)
        path.write_text("\n".join(head + _corrupt_pose_lines(body, rng)) + "\n")
        cfg = config_from_dict({"source": {"type": "tum", "path": str(root)}, "mapping": {"iterations": 1}})
        cfg.source.intrinsics = intrinsics_config(frames[0])
        expected = _tum_expected(root)
        with _no_hang():
            try:
                read = [(f.timestamp, *f.files, f.T_wc) for f in open_source(cfg.source)]
            except DataError as err:
                read = err
        if isinstance(expected, str):
            assert isinstance(read, DataError) and not isinstance(read, FrameError), (case, expected, read)
            assert str(path) in str(read) and "\n" not in str(read), read
            errors += 1
        elif isinstance(read, FrameError):  # only an image that the list names and that is not there
            missing = [f for f in expected if not all(Path(p).is_file() for p in f[1:3])]
            assert missing and read.index == expected.index(missing[0]), (case, read)
            assert any(p in str(read) for p in missing[0][1:3]) and "\n" not in str(read)
        else:
            assert not isinstance(read, Exception), (case, read)
            assert [r[:3] for r in read] == [e[:3] for e in expected], case
            for r, e in zip(read, expected):
                np.testing.assert_allclose(r[3], e[3], atol=1e-9)
    assert errors > CASES // 3  # most corruptions are malformed lists, or the cases prove little


# ---- scene files -----------------------------------------------------------------------------------------------

VALID = {"source": {"type": "synthetic", "scene": "room", "max_frames": 3, "stride": 1,
                    "intrinsics": {"width": 32, "height": 24, "fx": 28.0, "fy": 28.0, "cx": 15.5, "cy": 11.5}},
         "mapping": {"iterations": 2, "window": 3, "lambda_color": 0.8},
         "meshing": {"tau": 0.001, "max_edge": 0.05}, "output": {"layer_every": 2, "usd": True}, "device": "cpu"}
WRONG_VALUES = [None, "text", -1, 0, 1e30, float("nan"), True, [1, 2], {"a": 1}, "2024-01-01", 3.5]


def _paths(d, prefix=()):
    for key, value in d.items():
        yield prefix + (key,)
        if isinstance(value, dict):
            yield from _paths(value, prefix + (key,))


def _mutate(rng) -> str:
    data = yaml.safe_load(yaml.safe_dump(VALID))
    paths = list(_paths(data))
    path = paths[int(rng.integers(0, len(paths)))]
    parent = data
    for key in path[:-1]:
        parent = parent[key]
    kind = rng.integers(0, 3)
    if kind == 0:  # a typo in a key
        key = path[-1]
        chars = list(key)
        chars[int(rng.integers(0, len(chars)))] = str(rng.choice(list("abcdefghijklmnopqrstuvwxyz_")))
        parent["".join(chars)] = parent.pop(key)
    elif kind == 1:  # a value of the wrong type or range
        parent[path[-1]] = WRONG_VALUES[int(rng.integers(0, len(WRONG_VALUES)))]
    else:  # garbage in the text
        text = yaml.safe_dump(data)
        at = int(rng.integers(0, len(text)))
        junk = "".join(chr(c) for c in rng.integers(32, 127, size=int(rng.integers(1, 12))))
        return text[:at] + junk + text[at:]
    return yaml.safe_dump(data)


def test_mutated_scene_files_load_or_end_in_a_config_error(tmp_path):
    rng = np.random.default_rng(14)
    errors = 0
    for case in range(3 * CASES):
        path = tmp_path / f"case{case}.yaml"
        path.write_text(_mutate(rng))
        with _no_hang(5):
            try:
                cfg = load_config(path)
            except ConfigError as err:
                errors += 1
                assert str(path) in str(err)
                continue
        assert isinstance(cfg.source, SourceConfig)  # a harmless change (e.g. a typo that YAML ignores)
    assert errors > CASES


def test_random_bytes_as_a_scene_file_end_in_a_config_error(tmp_path):
    rng = np.random.default_rng(15)
    for case in range(CASES):
        path = tmp_path / f"case{case}.yaml"
        if case % 2:
            path.write_bytes(rng.integers(0, 256, size=int(rng.integers(1, 400))).astype(np.uint8).tobytes())
        else:
            path.write_text("".join(chr(c) for c in rng.integers(32, 127, size=int(rng.integers(1, 200)))))
        with _no_hang(5), pytest.raises(ConfigError):
            load_config(path)


def test_the_unmutated_scene_file_is_valid():
    # guard: VALID must stay a valid scene file, or the mutation test proves nothing
    cfg = config_from_dict(VALID)
    assert dataclasses.asdict(cfg.mapping)["iterations"] == 2
