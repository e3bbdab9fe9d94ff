"""Ray casting a triangle mesh from a pinhole camera: synthetic frames and mesh-depth checks.

`MeshRaycaster` allocates its per-pixel buffers once and casts one ray per pixel centre for any pose;
`render_depth` is the one-call form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

__all__ = ["RaycastHits", "MeshRaycaster", "render_depth", "as_warp_mesh"]


def as_warp_mesh(mesh, device=None) -> wp.Mesh:
    """A wp.Mesh from a wp.Mesh (returned as is) or a (vertices Vx3, faces Fx3) pair of arrays."""
    if isinstance(mesh, wp.Mesh):
        return mesh
    vertices, faces = mesh
    vertices = np.asarray(vertices, dtype=np.float32)
    faces = np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3 or len(faces) == 0:
        raise ValueError(f"mesh must be vertices Vx3 and at least one face Fx3, got {vertices.shape} and {faces.shape}")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(f"mesh faces index vertices 0..{len(vertices) - 1}, got {faces.min()}..{faces.max()}")
    return wp.Mesh(points=wp.array(vertices, dtype=wp.vec3, device=device),
                   indices=wp.array(faces.astype(np.int32).ravel(), dtype=wp.int32, device=device))


@dataclass
class RaycastHits:
    """Per-pixel results of one cast, HxW device arrays owned by the raycaster (overwritten by the next
    cast): depth (z along the optical axis, metres, 0 = no hit), face (-1 = no hit), normal (unit face
    normal in the world, as wound), bary (u, v with hit = u*p0 + v*p1 + (1-u-v)*p2), point (world hit)."""

    depth: wp.array
    face: wp.array
    normal: wp.array
    bary: wp.array
    point: wp.array


class MeshRaycaster:
    """Casts one ray per pixel centre of a width x height pinhole camera at a mesh.

    mesh: a wp.Mesh or (vertices, faces); device: where to run (the wp.Mesh's device when given one).
    max_distance: rays longer than this (metres) count as misses.
    """

    def __init__(self, mesh, width: int, height: int, device=None, max_distance: float = 1.0e3):
        if isinstance(mesh, wp.Mesh) and device is None:
            device = mesh.device
        self.device = wp.get_device(device)
        self.mesh = as_warp_mesh(mesh, self.device)
        self.width, self.height = int(width), int(height)
        self.max_distance = float(max_distance)
        shape = (self.height, self.width)
        with wp.ScopedDevice(self.device):
            self.hits = RaycastHits(
                depth=wp.zeros(shape, dtype=float),
                face=wp.zeros(shape, dtype=wp.int32),
                normal=wp.zeros(shape, dtype=wp.vec3),
                bary=wp.zeros(shape, dtype=wp.vec2),
                point=wp.zeros(shape, dtype=wp.vec3),
            )

    def cast(self, K: np.ndarray, T_wc: np.ndarray) -> RaycastHits:
        """Cast for intrinsics K (3x3, pixels) and camera-to-world pose T_wc (4x4, OpenCV axes)."""
        from ..kernels import raycast as raycast_kernels

        K = np.asarray(K, dtype=np.float64)
        T_wc = np.asarray(T_wc, dtype=np.float64)
        if K.shape != (3, 3) or T_wc.shape != (4, 4):
            raise ValueError(f"K must be 3x3 and T_wc 4x4, got {K.shape} and {T_wc.shape}")
        h = self.hits
        wp.launch(
            raycast_kernels.raycast_pinhole,
            dim=(self.height, self.width),
            inputs=[self.mesh.id, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                    wp.mat33(*T_wc[:3, :3].ravel()), wp.vec3(*T_wc[:3, 3]), self.max_distance],
            outputs=[h.depth, h.face, h.normal, h.bary, h.point],
            device=self.device,
        )
        return h


def render_depth(mesh, K: np.ndarray, T_wc: np.ndarray, width: int, height: int, device=None) -> np.ndarray:
    """Depth image (height x width float32, metres along the optical axis, 0 = no hit) of a mesh (a
    wp.Mesh or (vertices, faces)) seen by a pinhole camera K with camera-to-world pose T_wc."""
    return MeshRaycaster(mesh, width, height, device).cast(K, T_wc).depth.numpy()
