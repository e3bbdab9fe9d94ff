"""Smooth camera paths for the procedural scenes: camera-to-world poses in OpenCV axes."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["look_along", "OrbitTrajectory"]


def look_along(eye, forward, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4x4 camera-to-world pose of a camera at `eye` looking along `forward`, image rows going down the
    world `up` axis (OpenCV axes: x right, y down, z forward)."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(forward, dtype=np.float64)
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=np.float64))
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("camera forward direction is parallel to the up axis")
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, eye
    return T


@dataclass(frozen=True)
class OrbitTrajectory:
    """A camera circling the room's centre on an ellipse and looking inwards across the room, so that
    one lap sees every wall from the far side, the floor and ceiling across the middle, and the
    furniture from the front; yaw swings to either side of the inward direction (showing the sides of
    things), pitch swings down to the floor and up to the ceiling, and the height bobs.

    The pose is a periodic function of the frame index with `period` frames per lap, so frames past
    one lap revisit the start (loop re-observation); `frames` is the default sequence length.
    Lengths in metres, angles in radians, pitch positive upwards; `yaw_offset` turns the view from the
    outward radial direction (pi: inwards).
    """

    center: tuple[float, float]
    radii: tuple[float, float]
    height: float
    period: int
    frames: int
    height_swing: float = 0.1
    yaw_offset: float = math.pi
    yaw_swing: float = 0.4
    yaw_cycles: int = 3
    pitch_mean: float = -0.2
    pitch_swing: float = 0.6
    pitch_cycles: int = 3

    def __len__(self) -> int:
        return self.frames

    def pose(self, i: float) -> np.ndarray:
        """T_wc (4x4 float64) of frame i; any i >= 0, laps repeat, and a fractional i lies on the path between
        two frames."""
        phi = 2.0 * math.pi * i / self.period
        eye = (self.center[0] + self.radii[0] * math.cos(phi),
               self.center[1] + self.radii[1] * math.sin(phi),
               self.height + self.height_swing * math.sin(3.0 * phi))
        yaw = phi + self.yaw_offset + self.yaw_swing * math.sin(self.yaw_cycles * phi)
        pitch = self.pitch_mean + self.pitch_swing * math.sin(self.pitch_cycles * phi + 0.5)
        forward = (math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), math.sin(pitch))
        return look_along(eye, forward)

    def poses(self, count: int | None = None) -> np.ndarray:
        """The first `count` (default: `frames`) poses as a (count, 4, 4) array."""
        return np.stack([self.pose(i) for i in range(self.frames if count is None else count)])
