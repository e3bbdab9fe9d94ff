"""Redwood / Augmented ICL-NUIM sequences (the layout Open3D's reconstruction system reads).

Files read, relative to `source.path`:
- `trajectory.log`: per frame a line `id id id+1` and then 4 lines of the 4x4 camera-to-world pose (OpenCV
  camera axes, metres). `id` numbers the frame's images.
- colour `image/%05d.jpg` or `color/%05d.jpg` (or `.png`): whichever folder exists, and the extension found in it.
- depth `depth/%05d.png`: uint16 millimetres (1000 units per metre), 0 where missing.
- `camera_primesense.json` or `camera.json` if present: Open3D PinholeCameraIntrinsic JSON (`width`, `height`,
  `intrinsic_matrix` as 9 numbers in column-major order). Without one the camera is 640x480, fx = fy = 525,
  cx = 319.5, cy = 239.5 (the ICL-NUIM camera).
Frames are 30 per second: frame id n gets timestamp n / 30 s.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..config import SourceConfig
from ..errors import DataError
from .base import FrameSource
from .frame import Frame, intrinsics_matrix
from .imageio import check_image_size, read_depth, read_rgb

__all__ = ["RedwoodSource", "read_trajectory_log", "read_open3d_intrinsics"]

DEPTH_SCALE = 1000.0
DEFAULT_CAMERA = (640, 480, intrinsics_matrix(525.0, 525.0, 319.5, 239.5))
CAMERA_FILES = ("camera_primesense.json", "camera.json")
COLOUR_FOLDERS = ("image", "color")
COLOUR_EXTENSIONS = (".jpg", ".png")
FPS = 30.0


def read_trajectory_log(path: Path) -> list[tuple[int, np.ndarray]]:
    """(frame id, 4x4 camera-to-world pose) of each block of a Redwood trajectory.log."""
    if not path.is_file():
        raise DataError(f"{path}: trajectory file does not exist")
    lines = [(n, line.split()) for n, line in enumerate(path.read_text().splitlines(), start=1) if line.strip()]
    if not lines:
        raise DataError(f"{path}: no poses in file")
    if len(lines) % 5:
        raise DataError(f"{path}: line {lines[-1][0]}: file ends inside a pose "
                        f"(each frame is a line 'id id id+1' and 4 matrix rows)")
    frames = []
    for b in range(0, len(lines), 5):
        number, header = lines[b]
        try:
            ids = [int(v) for v in header]
        except ValueError:
            ids = []
        if len(ids) != 3:
            raise DataError(f"{path}: line {number}: expected a frame header of 3 integers, got {' '.join(header)!r}")
        frame_id = ids[0]
        rows = []
        for number, fields in lines[b + 1:b + 5]:
            try:
                row = [float(v) for v in fields]
            except ValueError:
                row = []
            if len(row) != 4:
                raise DataError(f"{path}: line {number}: expected a matrix row of 4 numbers, got {' '.join(fields)!r}")
            rows.append(row)
        frames.append((frame_id, np.array(rows, dtype=np.float64)))
    return frames


def read_open3d_intrinsics(path: Path) -> tuple[int, int, np.ndarray]:
    """(width, height, K) of an Open3D PinholeCameraIntrinsic JSON file."""
    try:
        data = json.loads(path.read_text())
        width, height = int(data["width"]), int(data["height"])
        values = np.array(data["intrinsic_matrix"], dtype=np.float64)
        if values.shape != (9,):
            raise ValueError(f"intrinsic_matrix has {values.size} numbers, expected 9")
    except (OSError, ValueError, KeyError, TypeError) as err:
        what = f"missing key {err}" if isinstance(err, KeyError) else str(err)
        raise DataError(f"{path}: not an Open3D camera file (width, height, intrinsic_matrix): {what}") from None
    return width, height, values.reshape(3, 3).T  # stored column-major


def _find_colour_folder(root: Path) -> tuple[Path, str]:
    """The colour folder and the image extension used in it."""
    for name in COLOUR_FOLDERS:
        folder = root / name
        if folder.is_dir():
            with os.scandir(folder) as entries:
                for entry in entries:
                    ext = os.path.splitext(entry.name)[1].lower()
                    if ext in COLOUR_EXTENSIONS:
                        return folder, os.path.splitext(entry.name)[1]
            raise DataError(f"{folder}: no {' or '.join(COLOUR_EXTENSIONS)} colour images in folder")
    raise DataError(f"{root}: no colour folder ({' or '.join(COLOUR_FOLDERS)}/)")


class RedwoodSource(FrameSource):
    """Frames of a Redwood / ICL-NUIM sequence (see the module docstring for the files read)."""

    def __init__(self, config: SourceConfig):
        super().__init__(config)
        root = Path(config.path)
        self._frames = read_trajectory_log(root / "trajectory.log")
        self._colour, self._ext = _find_colour_folder(root)
        self._depth = root / "depth"
        if not self._depth.is_dir():
            raise DataError(f"{self._depth}: depth folder does not exist")
        self._camera, self._camera_name = DEFAULT_CAMERA, "the default ICL-NUIM camera"
        for name in CAMERA_FILES:
            if (root / name).is_file():
                self._camera, self._camera_name = read_open3d_intrinsics(root / name), str(root / name)
                break
        self._scale = config.depth_scale or DEPTH_SCALE

    def _count(self) -> int:
        return len(self._frames)

    def _load(self, i: int) -> Frame:
        frame_id, T_wc = self._frames[i]
        rgb_path = str(self._colour / f"{frame_id:05d}{self._ext}")
        depth_path = str(self._depth / f"{frame_id:05d}.png")
        depth = read_depth(depth_path, i, self._scale)
        width, height, K = self._camera
        if self.config.intrinsics is None:
            check_image_size(depth, width, height, i, depth_path, self._camera_name)
        return Frame(index=i, timestamp=frame_id / FPS, rgb=read_rgb(rgb_path, i), depth=depth, K=K.copy(),
                     T_wc=T_wc.copy(), files=(rgb_path, depth_path))
