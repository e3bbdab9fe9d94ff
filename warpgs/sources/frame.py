"""The one frame type every source yields."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import FrameError

__all__ = ["Frame", "intrinsics_matrix"]


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """3x3 pinhole matrix in pixels (OpenCV convention: pixel centres at integer coordinates)."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=np.float64)


@dataclass
class Frame:
    """One posed RGB-D frame.

    rgb: HxWx3 float32 in [0, 1]. depth: HxW float32 in metres, 0 where missing.
    K: 3x3 float64 pinhole intrinsics. T_wc: 4x4 float64 camera-to-world pose, camera in OpenCV axes
    (x right, y down, z forward). index: position in the source's sequence. timestamp: seconds.
    files: the files this frame came from, for error messages.
    """

    index: int
    timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_wc: np.ndarray
    files: tuple[str, ...] = field(default=())

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    def describe(self) -> str:
        return ", ".join(self.files) if self.files else f"frame {self.index}"

    def validate(self, min_depth: float = 0.0, max_depth: float = float("inf")) -> Frame:
        """Raise FrameError naming the frame and its files if anything in it is unusable, including a depth
        map with no pixel in [min_depth, max_depth] metres."""
        where = self.describe()

        def fail(message: str):
            raise FrameError(self.index, where, message)

        if self.depth.ndim != 2:
            fail(f"depth must be HxW, got shape {self.depth.shape}")
        if self.rgb.shape != (self.height, self.width, 3):
            fail(f"colour image is {self.rgb.shape[:2]} but depth is {self.depth.shape}: sizes must match")
        if self.K.shape != (3, 3) or not np.all(np.isfinite(self.K)) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            fail(f"intrinsics must be a finite 3x3 matrix with positive focal lengths, got {self.K.tolist()}")
        if self.T_wc.shape != (4, 4) or not np.all(np.isfinite(self.T_wc)):
            fail("pose contains NaN or inf" if self.T_wc.shape == (4, 4) else f"pose must be 4x4, got {self.T_wc.shape}")
        R = self.T_wc[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            fail("pose rotation is not orthonormal with determinant +1")
        if not np.any(self.depth > 0):
            fail("depth map is empty (no pixel has depth > 0)")
        if not np.all(np.isfinite(self.depth)):
            fail("depth map contains NaN or inf")
        if not np.any((self.depth >= min_depth) & (self.depth <= max_depth)):
            fail(f"no depth within the usable range [{min_depth}, {max_depth}] m "
                 f"(depth spans {self.depth[self.depth > 0].min():.3g} to {self.depth.max():.3g} m; "
                 "see source.min_depth / source.max_depth and source.depth_scale)")
        return self
