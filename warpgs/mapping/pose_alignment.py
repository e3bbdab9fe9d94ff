"""Aligning each frame's given pose to the map before the frame is mapped (mapping.align_poses).

Poses that come with a recording drift: a room scanned once round and seen again at the end meets its own
start a degree or more off (livingroom1: ICP between frames 18 and 186 moves one by 1.5 deg and 2.5 cm).
Mapped at its given pose, such a frame lays a second copy of what the map holds beside the first, and the
views between come out doubled. So the frame's depth is first aligned to the map's surface, rendered from
where the frame would be: point-to-plane ICP (each sensor point against the rendered surface it projects
onto, KinectFusion's projective association), a few Gauss-Newton steps of the world-frame correction.

Each frame starts from its given pose carried by the last aligned frame's correction, so that the drift
already corrected is not found again; each correction is kept by frame index, so that a frame that is not
mapped (a held-out view) starts from its mapped predecessor's. A correction is refused, and the start kept,
where too few pixels agree or the steps run away (MAX_TURN_DEG, MAX_SHIFT): a view of one wall or a map
that does not cover the frame cannot fix all six degrees of freedom.
"""

from __future__ import annotations

import bisect

import numpy as np
import warp as wp

from ..kernels import pose_alignment as pose_alignment_kernels
from .splat import Rasterizer
from .surfels import Surfels

ITERATIONS = 12
STEPS_PER_RENDER = 4  # Gauss-Newton steps against one render of the map; the first render is from the start
MAX_DISTANCE = 0.05  # metres: sensor points farther than this from the map's surface are not the same surface
SAMPLED_PIXELS = 20_000  # about this many pixels on a regular grid
MIN_SHARE = 0.2  # of the sampled pixels with depth that must meet the map's surface
MAX_TURN_DEG = 5.0  # a correction larger than this (of the start) is a failure, not drift
MAX_SHIFT = 0.2  # metres
CONVERGED = 1e-6  # steps smaller than this (radians and metres) end the iterations


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """exp of the rotation vector w (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k = w / angle
    cross = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


def turn_degrees(R: np.ndarray) -> float:
    """The angle (degrees) of the rotation matrix R."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


class PoseAlignment:
    """Frame-to-map ICP for one image size on one device; keeps the corrections it found by frame index."""

    def __init__(self, device, width: int, height: int):
        self.device, self.width, self.height = device, width, height
        self.step = max(1, int(np.ceil(np.sqrt(width * height / SAMPLED_PIXELS))))
        self._samples = ((width + self.step - 1) // self.step) * ((height + self.step - 1) // self.step)
        self._system = wp.zeros(pose_alignment_kernels.SYSTEM_SIZE, dtype=wp.float64, device=device)
        self._depth = wp.zeros(width * height, dtype=float, device=device)
        self._indices: list[int] = []  # frame indices with a correction, ascending
        self._corrections: list[np.ndarray] = []  # 4x4 world-frame corrections: aligned = C @ given

    def start(self, index: int, T_wc: np.ndarray) -> np.ndarray:
        """The given pose carried by the correction of the last aligned frame before `index` (or at it)."""
        at = bisect.bisect_right(self._indices, index) - 1
        return T_wc if at < 0 else self._corrections[at] @ T_wc

    def align(self, raster: Rasterizer, surfels: Surfels, index: int, depth: np.ndarray, K: np.ndarray,
              T_wc: np.ndarray) -> np.ndarray:
        """The pose of frame `index` (depth HxW metres, K, given camera-to-world T_wc) aligned to the map that
        `raster` renders of `surfels`; the start (see `start`) where the alignment fails."""
        start = self.start(index, np.asarray(T_wc, np.float64))
        if surfels.count == 0:
            return start
        self._depth.assign(np.ascontiguousarray(depth, np.float32).reshape(-1))
        valid = int(np.count_nonzero(depth[::self.step, ::self.step] > 0))
        K32 = np.asarray(K, np.float32)
        K_wp, K_inv_wp = wp.mat33(K32), wp.mat33(np.linalg.inv(K32))
        pose = start.copy()
        for iteration in range(ITERATIONS):
            if iteration % STEPS_PER_RENDER == 0:  # the map's surface as seen from the pose so far
                out = raster.forward(surfels, K, pose, with_counts=False)
                R_map, t_map = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
            self._system.zero_()
            wp.launch(pose_alignment_kernels.point_to_plane_system, dim=self._samples, device=self.device,
                      inputs=[self._depth, out.depth, out.normal, self.width, self.height, self.step,
                              K_wp, K_inv_wp, wp.mat33(pose[:3, :3].astype(np.float32)),
                              wp.vec3(*pose[:3, 3].astype(np.float32)), wp.mat33(R_map), wp.vec3(*t_map),
                              MAX_DISTANCE],
                      outputs=[self._system])
            system = self._system.numpy()
            if system[28] < max(6, MIN_SHARE * valid):
                return start
            A = np.zeros((6, 6))
            A[np.triu_indices(6)] = system[:21]
            A = A + np.triu(A, 1).T
            twist = -np.linalg.solve(A + 1e-9 * np.trace(A) * np.eye(6), system[21:27])
            step = np.eye(4)
            step[:3, :3], step[:3, 3] = rotation_from_vector(twist[:3]), twist[3:]
            pose = step @ pose
            if np.abs(twist).max() < CONVERGED:
                break
        correction = pose @ np.linalg.inv(start)
        if turn_degrees(correction[:3, :3]) > MAX_TURN_DEG or np.linalg.norm(correction[:3, 3]) > MAX_SHIFT:
            return start
        return pose

    def keep(self, index: int, T_wc: np.ndarray, aligned: np.ndarray):
        """Keep frame `index`'s correction (aligned pose against given T_wc) for the frames after it."""
        at = bisect.bisect_left(self._indices, index)
        correction = aligned @ np.linalg.inv(T_wc)
        if at < len(self._indices) and self._indices[at] == index:
            self._corrections[at] = correction
        else:
            self._indices.insert(at, index)
            self._corrections.insert(at, correction)

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"indices": np.array(self._indices, np.int64),
                "corrections": np.array(self._corrections, np.float64).reshape(-1, 4, 4)}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self._indices = [int(i) for i in d["indices"]]
        self._corrections = [np.array(c) for c in d["corrections"]]
