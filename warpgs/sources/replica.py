"""Replica sequences as prepared by NICE-SLAM.

Files read, relative to `source.path`:
- `traj.txt`: one line per frame, 16 numbers, the row-major 4x4 camera-to-world pose (OpenCV camera axes).
- `results/frame%06d.jpg`: colour; `results/depth%06d.png`: uint16 depth, 6553.5 units per metre.
Frame i uses line i+1 of traj.txt and the images numbered i. The camera is fixed for every sequence
(1200x680, fx = fy = 600, cx = 599.5, cy = 339.5); no camera file is read. The sequences are rendered at a
nominal 30 frames per second, so frame i gets timestamp i / 30 s.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import SourceConfig
from ..errors import DataError
from .base import FrameSource
from .frame import Frame, intrinsics_matrix
from .imageio import check_image_size, read_depth, read_rgb

__all__ = ["ReplicaSource"]

DEPTH_SCALE = 6553.5
WIDTH, HEIGHT = 1200, 680
K_DEFAULT = intrinsics_matrix(600.0, 600.0, 599.5, 339.5)
FPS = 30.0


def _read_pose_rows(path: Path) -> list[np.ndarray]:
    """Poses from a file of one row-major 4x4 matrix per line (16 numbers); blank lines are ignored."""
    if not path.is_file():
        raise DataError(f"{path}: pose file does not exist")
    poses = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            values = [float(v) for v in line.split()]
        except ValueError:
            raise DataError(f"{path}: line {number}: expected 16 numbers, got {line.strip()!r}") from None
        if len(values) != 16:
            raise DataError(f"{path}: line {number}: expected 16 numbers, got {len(values)}")
        poses.append(np.array(values, dtype=np.float64).reshape(4, 4))
    if not poses:
        raise DataError(f"{path}: no poses in file")
    return poses


class ReplicaSource(FrameSource):
    """Frames of a NICE-SLAM Replica sequence (see the module docstring for the files read)."""

    def __init__(self, config: SourceConfig):
        super().__init__(config)
        root = Path(config.path)
        self._results = root / "results"
        self._poses = _read_pose_rows(root / "traj.txt")
        self._scale = config.depth_scale or DEPTH_SCALE

    def _count(self) -> int:
        return len(self._poses)

    def _load(self, i: int) -> Frame:
        rgb_path = str(self._results / f"frame{i:06d}.jpg")
        depth_path = str(self._results / f"depth{i:06d}.png")
        depth = read_depth(depth_path, i, self._scale)
        if self.config.intrinsics is None:
            check_image_size(depth, WIDTH, HEIGHT, i, depth_path, "the Replica camera")
        return Frame(index=i, timestamp=i / FPS, rgb=read_rgb(rgb_path, i), depth=depth, K=K_DEFAULT.copy(),
                     T_wc=self._poses[i].copy(), files=(rgb_path, depth_path))
