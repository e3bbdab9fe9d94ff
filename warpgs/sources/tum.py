"""TUM RGB-D sequences.

Files read, relative to `source.path`:
- `rgb.txt`, `depth.txt`: lines `timestamp path` (seconds, path relative to the folder); `#` starts a comment.
- `groundtruth.txt`: lines `timestamp tx ty tz qx qy qz qw`, the camera-to-world pose of the colour camera's
  optical frame (OpenCV axes) in metres, quaternion (x, y, z, w) of unit length. A value that is not a finite
  number, or a quaternion of another length, is a DataError naming the file and line.
- the PNG images those lists name; depth is uint16 at 5000 units per metre.

The streams are not synchronised: each depth image is paired with the colour image and the pose nearest in
time, and dropped when either is more than 0.02 s away. A frame's timestamp is its depth image's.

Intrinsics default to the ROS default for the Kinect the sequences were recorded with (640x480, fx = fy = 525,
cx = 319.5, cy = 239.5). The fr1, fr2 and fr3 sequences each have their own calibration, published with the
dataset; give it in `source.intrinsics` for accurate results. The images of TUM are not undistorted.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import SourceConfig
from ..errors import DataError
from .base import FrameSource
from .frame import Frame, intrinsics_matrix
from .imageio import check_image_size, read_depth, read_rgb

__all__ = ["TumSource", "quaternion_to_matrix"]

DEPTH_SCALE = 5000.0
WIDTH, HEIGHT = 640, 480
K_DEFAULT = intrinsics_matrix(525.0, 525.0, 319.5, 239.5)
MAX_TIME_DIFFERENCE = 0.02  # seconds
# groundtruth.txt prints unit quaternions to 4 decimals; a length further from 1 is a damaged line, not rounding
UNIT_QUATERNION_TOLERANCE = 1e-2


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """3x3 rotation of a quaternion (x, y, z, w), normalised first; NaN where the quaternion has no length."""
    with np.errstate(invalid="ignore", divide="ignore"):
        x, y, z, w = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _data_lines(path: Path, columns: int):
    """(line number, fields) of each non-comment line of a TUM list file that has `columns` fields."""
    if not path.is_file():
        raise DataError(f"{path}: file does not exist")
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = line.split()
        if len(fields) != columns:
            raise DataError(f"{path}: line {number}: expected {columns} fields, got {len(fields)}: {line!r}")
        yield number, fields


def _number(text: str, path: Path, number: int) -> float:
    try:
        value = float(text)
    except ValueError:
        raise DataError(f"{path}: line {number}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise DataError(f"{path}: line {number}: {text!r} is not a finite number")
    return value


def _read_image_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """Timestamps (sorted, seconds) and image paths of rgb.txt or depth.txt."""
    rows = sorted((_number(f[0], path, n), str(path.parent / f[1])) for n, f in _data_lines(path, 2))
    return np.array([t for t, _ in rows], dtype=np.float64), [p for _, p in rows]


def _read_groundtruth(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """Timestamps (sorted, seconds) and 4x4 camera-to-world poses of groundtruth.txt."""
    rows = []
    for number, fields in _data_lines(path, 8):
        t, tx, ty, tz, qx, qy, qz, qw = (_number(f, path, number) for f in fields)
        length = float(np.linalg.norm([qx, qy, qz, qw]))
        if abs(length - 1) > UNIT_QUATERNION_TOLERANCE:
            raise DataError(f"{path}: line {number}: the quaternion (qx qy qz qw) has length {length:.6g}, "
                            "expected 1")
        T = np.eye(4)
        T[:3, :3] = quaternion_to_matrix([qx, qy, qz, qw])
        T[:3, 3] = (tx, ty, tz)
        rows.append((t, T))
    rows.sort(key=lambda row: row[0])
    return np.array([t for t, _ in rows], dtype=np.float64), [T for _, T in rows]


def _nearest(times: np.ndarray, t: float) -> int | None:
    """Index of the entry of sorted `times` nearest to t, or None if none is within MAX_TIME_DIFFERENCE."""
    j = int(np.searchsorted(times, t))
    best = min((k for k in (j - 1, j) if 0 <= k < len(times)), key=lambda k: abs(times[k] - t), default=None)
    if best is None or abs(times[best] - t) > MAX_TIME_DIFFERENCE:
        return None
    return best


class TumSource(FrameSource):
    """Frames of a TUM RGB-D sequence (see the module docstring for the files read and the association)."""

    def __init__(self, config: SourceConfig):
        super().__init__(config)
        root = Path(config.path)
        rgb_times, rgb_paths = _read_image_list(root / "rgb.txt")
        depth_times, depth_paths = _read_image_list(root / "depth.txt")
        pose_times, poses = _read_groundtruth(root / "groundtruth.txt")
        # (timestamp, rgb path, depth path, pose) of every depth image with a colour image and a pose close in time
        self._frames = []
        for t, depth_path in zip(depth_times, depth_paths):
            j, k = _nearest(rgb_times, t), _nearest(pose_times, t)
            if j is not None and k is not None:
                self._frames.append((float(t), rgb_paths[j], depth_path, poses[k]))
        if not self._frames:
            raise DataError(f"{root}: no depth image in depth.txt has both a colour image (rgb.txt) and a pose "
                            f"(groundtruth.txt) within {MAX_TIME_DIFFERENCE} s")
        self._scale = config.depth_scale or DEPTH_SCALE

    def _count(self) -> int:
        return len(self._frames)

    def _load(self, i: int) -> Frame:
        t, rgb_path, depth_path, T_wc = self._frames[i]
        depth = read_depth(depth_path, i, self._scale)
        if self.config.intrinsics is None:
            check_image_size(depth, WIDTH, HEIGHT, i, depth_path, "the default TUM camera")
        return Frame(index=i, timestamp=t, rgb=read_rgb(rgb_path, i), depth=depth, K=K_DEFAULT.copy(),
                     T_wc=T_wc.copy(), files=(rgb_path, depth_path))
