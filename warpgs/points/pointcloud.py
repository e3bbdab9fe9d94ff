"""Oriented point clouds from depth frames, on the device, into buffers allocated once per image size."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..kernels import pointcloud as pointcloud_kernels
from ..sources.frame import Frame

__all__ = ["OrientedPoints", "PointCloudBuilder"]


@dataclass
class OrientedPoints:
    """`count` valid points of one frame. points/normals (world, metres / unit), colors (RGB [0, 1]) and
    pixel (v * width + u) are device arrays whose first `count` entries are valid; the per-pixel images
    (pixel_points, pixel_normals, pixel_valid, shape HxW) stay available for image-space lookups."""

    count: int
    points: wp.array
    normals: wp.array
    colors: wp.array
    pixel: wp.array
    pixel_points: wp.array
    pixel_normals: wp.array
    pixel_valid: wp.array

    def numpy(self) -> dict[str, np.ndarray]:
        n = self.count
        return {
            "points": self.points.numpy()[:n],
            "normals": self.normals.numpy()[:n],
            "colors": self.colors.numpy()[:n],
            "pixel": self.pixel.numpy()[:n],
        }


class PointCloudBuilder:
    """Turns frames of one size into oriented points. Buffers are reused between frames: the returned
    arrays are overwritten by the next call to `build`.

    min_depth / max_depth: metres; pixels outside are ignored. max_rel_step: the largest depth step between
    neighbouring pixels, relative to depth, that still counts as the same surface (a depth edge otherwise).
    """

    def __init__(self, width: int, height: int, *, device=None, min_depth: float = 0.1, max_depth: float = 20.0,
                 max_rel_step: float = 0.05):
        self.width, self.height, self.device = width, height, wp.get_device(device)
        self.min_depth, self.max_depth, self.max_rel_step = min_depth, max_depth, max_rel_step
        shape, n = (height, width), height * width
        with wp.ScopedDevice(self.device):
            self._depth = wp.zeros(shape, dtype=float)
            self._rgb = wp.zeros(shape, dtype=wp.vec3)
            self._pixel_points = wp.zeros(shape, dtype=wp.vec3)
            self._pixel_normals = wp.zeros(shape, dtype=wp.vec3)
            self._pixel_colors = wp.zeros(shape, dtype=wp.vec3)
            self._valid = wp.zeros(shape, dtype=wp.int32)
            self._offsets = wp.zeros(n, dtype=wp.int32)
            self._points = wp.zeros(n, dtype=wp.vec3)
            self._normals = wp.zeros(n, dtype=wp.vec3)
            self._colors = wp.zeros(n, dtype=wp.vec3)
            self._pixel = wp.zeros(n, dtype=wp.int32)

    def build(self, frame: Frame) -> OrientedPoints:
        if (frame.width, frame.height) != (self.width, self.height):
            raise ValueError(f"frame is {frame.width}x{frame.height}, builder expects {self.width}x{self.height}")
        self._depth.assign(np.ascontiguousarray(frame.depth, dtype=np.float32))
        self._rgb.assign(np.ascontiguousarray(frame.rgb, dtype=np.float32))
        K, T = frame.K, frame.T_wc
        wp.launch(
            pointcloud_kernels.oriented_points,
            dim=(self.height, self.width),
            inputs=[self._depth, self._rgb, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                    wp.mat33(T[:3, :3].astype(np.float32)), wp.vec3(T[:3, 3].astype(np.float32)),
                    self.min_depth, self.max_depth, self.max_rel_step],
            outputs=[self._pixel_points, self._pixel_normals, self._pixel_colors, self._valid],
            device=self.device,
        )
        flat_valid = self._valid.flatten()
        wp.utils.array_scan(flat_valid, self._offsets, inclusive=False)
        wp.launch(
            pointcloud_kernels.compact_points,
            dim=self.width * self.height,
            inputs=[flat_valid, self._offsets, self._pixel_points.flatten(), self._pixel_normals.flatten(),
                    self._pixel_colors.flatten()],
            outputs=[self._points, self._normals, self._colors, self._pixel],
            device=self.device,
        )
        # The one host sync of this stage: the number of valid points sizes everything downstream.
        count = int(self._offsets[-1:].numpy()[0] + flat_valid[-1:].numpy()[0])
        return OrientedPoints(count, self._points, self._normals, self._colors, self._pixel,
                              self._pixel_points, self._pixel_normals, self._valid)
