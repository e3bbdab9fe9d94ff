"""Reading the colour and depth images of RGB-D datasets, with errors that name the file.

Every problem with one image is a FrameError, so a source's on_bad_frame policy decides whether it stops the
run or skips the frame. OpenCV is imported on first use, not at import time.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import FrameError

__all__ = ["read_rgb", "read_depth", "check_image_size"]


def _decode(path: str | os.PathLike, index: int, flags: int) -> np.ndarray:
    """Decode an image file with OpenCV; a missing, unreadable or undecodable file is a FrameError."""
    import cv2

    path = str(path)
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except FileNotFoundError:
        raise FrameError(index, path, "file does not exist") from None
    except OSError as err:
        raise FrameError(index, path, f"cannot read file: {err.strerror or err}") from None
    if data.size == 0:
        raise FrameError(index, path, "file is empty")
    # imdecode (rather than imread) tells a corrupt file apart from a missing one and prints nothing.
    image = cv2.imdecode(data, flags)
    if image is None:
        raise FrameError(index, path, "not a readable image (corrupt or unsupported format)")
    return image


def read_rgb(path: str | os.PathLike, index: int) -> np.ndarray:
    """Colour image as HxWx3 float32 RGB in [0, 1].

    Accepts 8-bit or 16-bit images with 3 channels (BGR on disk, as OpenCV stores them) or 4 (alpha dropped).
    """
    import cv2

    image = _decode(path, index, cv2.IMREAD_UNCHANGED)
    if image.dtype == np.uint8:
        full_scale = 255.0
    elif image.dtype == np.uint16:
        full_scale = 65535.0
    else:
        raise FrameError(index, str(path), f"colour image must be 8-bit or 16-bit, got {image.dtype}")
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise FrameError(index, str(path), f"colour image must have 3 channels, got {channels}")
    rgb = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB if image.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return rgb.astype(np.float32) * np.float32(1.0 / full_scale)


def read_depth(path: str | os.PathLike, index: int, scale: float) -> np.ndarray:
    """Depth image as HxW float32 metres, 0 where missing.

    A 16-bit single-channel image holds integer units: metres = value / scale (e.g. scale 1000 for millimetres).
    A 32-bit float single-channel image (TIFF, or EXR where OpenCV is built with it) already holds metres and
    `scale` is not applied; its NaN, infinite and negative values count as missing.
    """
    import cv2

    depth = _decode(path, index, cv2.IMREAD_UNCHANGED)
    if depth.ndim != 2:
        raise FrameError(index, str(path), f"depth image must have 1 channel, got {depth.shape[2]}")
    if depth.dtype == np.uint16:
        return depth.astype(np.float32) / np.float32(scale)
    if depth.dtype == np.float32:
        return np.where(np.isfinite(depth) & (depth > 0), depth, np.float32(0.0))
    raise FrameError(index, str(path),
                     f"depth image must be 16-bit integer or 32-bit float, got {depth.dtype}")


def check_image_size(image: np.ndarray, width: int, height: int, index: int, file: str, camera: str):
    """FrameError unless `image` is width x height, the size the intrinsics named by `camera` are for."""
    h, w = image.shape[:2]
    if (w, h) != (width, height):
        raise FrameError(index, file, f"image is {w}x{h} but {camera} is for {width}x{height}; "
                                      "give this camera's intrinsics in source.intrinsics")
