"""Host-side (NumPy) views of the map, the currency between the device code and the file writers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SurfelCloud", "MeshChunk"]


@dataclass
class SurfelCloud:
    """N flat Gaussian surfels.

    positions: Nx3 float32 metres (world). rotations: Nx4 float32 unit quaternions in (x, y, z, w)
    order, rotating the surfel's local frame into the world; local Z is the surfel normal and local
    X, Y carry scales[:, 0], scales[:, 1]. scales: Nx3 float32 standard deviations in metres
    (scales[:, 2] is about 1e-6). opacities: N float32 in (0, 1). colors: Nx3 float32 linear RGB in [0, 1].
    sh_rest: None (view-independent colour), or Nx3x3 float32 degree-1 spherical-harmonic coefficients,
    [surfel, basis k, channel], so that the colour seen along the unit direction d from the eye to the surfel is
    colors + SH_C1 (-d_y sh_rest[:, 0] + d_z sh_rest[:, 1] - d_x sh_rest[:, 2]) (3D Gaussian splatting's
    convention; its f_rest are these coefficients channel by channel).
    """

    positions: np.ndarray
    rotations: np.ndarray
    scales: np.ndarray
    opacities: np.ndarray
    colors: np.ndarray
    sh_rest: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.positions.shape[0])

    def normals(self) -> np.ndarray:
        """Nx3 unit normals: the third column of each rotation matrix."""
        x, y, z, w = (self.rotations[:, i].astype(np.float64) for i in range(4))
        n = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
        return (n / np.linalg.norm(n, axis=1, keepdims=True)).astype(np.float32)

    def subset(self, index) -> SurfelCloud:
        return SurfelCloud(self.positions[index], self.rotations[index], self.scales[index],
                           self.opacities[index], self.colors[index],
                           None if self.sh_rest is None else self.sh_rest[index])

    def sh_rest_or_zeros(self) -> np.ndarray:
        """sh_rest, or the zero coefficients of a view-independent colour."""
        return np.zeros((len(self), 3, 3), np.float32) if self.sh_rest is None else self.sh_rest

    @staticmethod
    def concatenate(clouds: list[SurfelCloud]) -> SurfelCloud:
        fields = [np.concatenate([getattr(c, f) for c in clouds]) for f in
                  ("positions", "rotations", "scales", "opacities", "colors")]
        # a view-dependent part keeps every surfel's (zeros for the clouds without one)
        rest = None if all(c.sh_rest is None for c in clouds) else np.concatenate(
            [c.sh_rest_or_zeros() for c in clouds])
        return SurfelCloud(*fields, rest)


@dataclass
class MeshChunk:
    """One spatial chunk of the mesh. vertices: Vx3 float32 metres. faces: Fx3 int32, counter-clockwise
    seen from the side the normals point to. normals: Vx3 float32 unit. colors: Vx3 float32 RGB in [0, 1]."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
