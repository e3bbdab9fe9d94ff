"""ScanNet++ scenes: the undistorted DSLR images or the iPhone stream. `source.path` is the scene folder
(`data/<scene id>`). The DSLR set is used when its undistorted transforms and depth maps exist, else the iPhone
stream; a DataError says what was looked for when neither is there.

DSLR files read (made by the ScanNet++ toolkit's `dslr.undistort` and depth rendering, then undistorted):
- `dslr/nerfstudio/transforms_undistorted.json`: pinhole `fl_x`, `fl_y`, `cx`, `cy`, `w`, `h` and the
  `frames` and `test_frames` lists, each entry with `file_path` and `transform_matrix`. Frames are used in the
  order of their file names (the capture order). No timestamps are stored: frame i gets i seconds.
- `dslr/undistorted_images/<file_path>`: colour; `dslr/undistorted_depths/<file_path stem>.png`: depth rendered
  from the scan mesh, uint16 millimetres, 0 where missing.
  Axes: `transform_matrix` is camera-to-world in the nerfstudio convention, camera x right, y up, z backward,
  and a world whose axes nerfstudio's COLMAP import permuted (world x and y swapped, z negated). Both are undone:
  T_wc = P @ transform_matrix @ diag(1, -1, -1, 1) with P that world permutation (its own inverse), giving the
  OpenCV camera in the frame of the COLMAP poses and the laser-scan mesh (`scans/mesh_aligned_0.05.ply`).

iPhone files read (made by the toolkit's `iphone.prepare_iphone_data`):
- `iphone/pose_intrinsic_imu.json`: per frame a key `frame_%06d` with `aligned_pose` (4x4 camera-to-world in
  OpenCV camera axes, in the scan mesh's frame), `intrinsic` (3x3, for the full-size colour video) and
  `timestamp` (seconds; frame number / 60 where missing).
- `iphone/rgb/frame_%06d.jpg` (1920x1440) and `iphone/depth/frame_%06d.png` (LiDAR depth, 256x192, uint16
  millimetres). Only frames whose colour and depth images both exist are used, since the colour images are
  often extracted for a subset of the video.
  The depth is far smaller than the colour, so the colour is shrunk to the depth's size (cv2.INTER_AREA) and
  the intrinsics scaled with it, keeping pixel centres aligned: f' = f * s, c' = (c + 0.5) * s - 0.5 with
  s = depth size / colour size per axis. A `source.intrinsics` override is therefore for the depth's size.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from ..config import SourceConfig
from ..errors import DataError, FrameError
from .base import FrameSource
from .frame import Frame, intrinsics_matrix
from .imageio import check_image_size, read_depth, read_rgb

__all__ = ["ScannetppSource", "scale_intrinsics", "nerfstudio_to_opencv"]

DEPTH_SCALE = 1000.0
IPHONE_FPS = 60.0

# nerfstudio's COLMAP import maps world (x, y, z) to (y, x, -z); applying it again undoes it.
_WORLD_PERMUTATION = np.array([[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, 1]], dtype=np.float64)
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


def nerfstudio_to_opencv(transform_matrix: np.ndarray) -> np.ndarray:
    """Camera-to-world of a ScanNet++ nerfstudio transform, as an OpenCV camera in the scan mesh's world frame."""
    return _WORLD_PERMUTATION @ np.asarray(transform_matrix, dtype=np.float64) @ _FLIP_YZ


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by (sx, sy), with pixel centres at integer coordinates before and after."""
    return intrinsics_matrix(K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx - 0.5, (K[1, 2] + 0.5) * sy - 0.5)


def _load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as err:
        raise DataError(f"{path}: cannot read file: {err}") from None
    except json.JSONDecodeError as err:
        raise DataError(f"{path}: line {err.lineno}, column {err.colno}: not valid JSON: {err.msg}") from None


def _matrix(value, shape: tuple[int, int], path: Path, where: str) -> np.ndarray:
    try:
        m = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        m = None
    if m is None or m.shape != shape:
        raise DataError(f"{path}: {where}: expected a {shape[0]}x{shape[1]} matrix of numbers")
    return m


class ScannetppSource(FrameSource):
    """Frames of a ScanNet++ scene (see the module docstring for the files read and the axis conventions)."""

    def __init__(self, config: SourceConfig):
        super().__init__(config)
        root = Path(config.path)
        dslr = root / "dslr"
        transforms = dslr / "nerfstudio" / "transforms_undistorted.json"
        depths = dslr / "undistorted_depths"
        iphone = root / "iphone" / "pose_intrinsic_imu.json"
        self._scale = config.depth_scale or DEPTH_SCALE
        if transforms.is_file() and depths.is_dir():
            self.capture = "dslr"
            self._index_dslr(transforms, dslr / "undistorted_images", depths)
        elif iphone.is_file():
            self.capture = "iphone"
            self._index_iphone(iphone)
        else:
            raise DataError(f"{root}: not a ScanNet++ scene: found neither {transforms} with {depths}/ "
                            f"(undistorted DSLR images and depth) nor {iphone}")

    def _index_dslr(self, transforms: Path, images: Path, depths: Path):
        meta = _load_json(transforms)
        try:
            self._size = (int(meta["w"]), int(meta["h"]))
            self._K = intrinsics_matrix(float(meta["fl_x"]), float(meta["fl_y"]), float(meta["cx"]), float(meta["cy"]))
            entries = list(meta["frames"]) + list(meta.get("test_frames", []))
            entries.sort(key=lambda e: e["file_path"])
        except (KeyError, TypeError, ValueError) as err:
            what = f"missing key {err}" if isinstance(err, KeyError) else str(err)
            raise DataError(f"{transforms}: expected fl_x, fl_y, cx, cy, w, h and frames with file_path: {what}") from None
        if not entries:
            raise DataError(f"{transforms}: no frames")
        self._frames = []  # (timestamp, rgb path, depth path, T_wc, K)
        for i, entry in enumerate(entries):
            name = entry["file_path"]
            T = _matrix(entry.get("transform_matrix"), (4, 4), transforms, f"frame {name!r}: transform_matrix")
            self._frames.append((float(i), str(images / name), str(depths / (os.path.splitext(name)[0] + ".png")),
                                 nerfstudio_to_opencv(T), self._K))

    def _index_iphone(self, poses: Path):
        meta = _load_json(poses)
        if not isinstance(meta, dict):
            raise DataError(f"{poses}: expected a mapping from frame names to poses")
        rgb_dir, depth_dir = poses.parent / "rgb", poses.parent / "depth"
        rgb_names = set(os.listdir(rgb_dir)) if rgb_dir.is_dir() else set()
        depth_names = set(os.listdir(depth_dir)) if depth_dir.is_dir() else set()
        self._size = None
        self._frames = []
        for key in sorted(meta):
            if f"{key}.jpg" not in rgb_names or f"{key}.png" not in depth_names:
                continue
            entry = meta[key]
            if not isinstance(entry, dict):
                raise DataError(f"{poses}: frame {key!r}: expected a mapping with aligned_pose and intrinsic")
            T = _matrix(entry.get("aligned_pose"), (4, 4), poses, f"frame {key!r}: aligned_pose")
            K = _matrix(entry.get("intrinsic"), (3, 3), poses, f"frame {key!r}: intrinsic")
            self._frames.append((self._timestamp(entry, key, poses), str(rgb_dir / f"{key}.jpg"),
                                 str(depth_dir / f"{key}.png"), T, K))
        if not self._frames:
            raise DataError(f"{poses}: no frame has both {rgb_dir}/<frame>.jpg and {depth_dir}/<frame>.png")

    @staticmethod
    def _timestamp(entry: dict, key: str, poses: Path) -> float:
        """The frame's `timestamp`, or its number in the video over the video's frame rate."""
        if "timestamp" in entry:
            t = entry["timestamp"]
            if isinstance(t, (int, float)) and not isinstance(t, bool):
                return float(t)
            raise DataError(f"{poses}: frame {key!r}: timestamp {t!r} is not a number")
        number = key.rsplit("_", 1)[-1]
        if not number.isdigit():
            raise DataError(f"{poses}: frame {key!r} has no timestamp and no frame number")
        return int(number) / IPHONE_FPS

    def _count(self) -> int:
        return len(self._frames)

    def _load(self, i: int) -> Frame:
        t, rgb_path, depth_path, T_wc, K = self._frames[i]
        depth = read_depth(depth_path, i, self._scale)
        rgb = read_rgb(rgb_path, i)
        if self._size is None:  # iPhone: bring the colour down to the depth's size
            rgb, K = self._resize_to_depth(rgb, K, depth, i, rgb_path)
        elif self.config.intrinsics is None:
            check_image_size(rgb, *self._size, i, rgb_path, "transforms_undistorted.json")
        return Frame(index=i, timestamp=t, rgb=rgb, depth=depth, K=K.copy(), T_wc=T_wc.copy(),
                     files=(rgb_path, depth_path))

    @staticmethod
    def _resize_to_depth(rgb: np.ndarray, K: np.ndarray, depth: np.ndarray, i: int, rgb_path: str):
        import cv2

        (h, w), (dh, dw) = rgb.shape[:2], depth.shape
        if (h, w) == (dh, dw):
            return rgb, K
        if abs(w / h - dw / dh) > 0.01:
            raise FrameError(i, rgb_path, f"colour image is {w}x{h} but depth is {dw}x{dh}: aspect ratios differ")
        rgb = cv2.resize(rgb, (dw, dh), interpolation=cv2.INTER_AREA)
        return rgb, scale_intrinsics(K, dw / w, dh / h)
