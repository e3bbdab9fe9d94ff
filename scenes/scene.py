"""A procedural scene: analytic primitives, their triangle mesh, textures, camera and trajectory."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .primitives import Box, Cylinder, Sphere, TriangleSoup
from .trajectory import OrbitTrajectory

__all__ = ["Scene", "DEFAULT_CAMERA"]

# 160x120 with fx = fy = 130 px: about 63 deg horizontal and 49 deg vertical field of view, small
# enough that a CPU renders and maps the default run quickly. In pixels, as a scene file's source.intrinsics
# gives a camera (the scenes know nothing of the scene-file schema built on top of them).
DEFAULT_CAMERA = {"width": 160, "height": 120, "fx": 130.0, "fy": 130.0, "cx": 79.5, "cy": 59.5}


def _contains(prim, points: np.ndarray, eps: float) -> np.ndarray:
    """Whether points lie in the closed volume of a solid primitive (within eps metres)."""
    if isinstance(prim, Box):
        c, s = np.cos(prim.yaw), np.sin(prim.yaw)
        axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        local = (points - np.asarray(prim.center)) @ axes.T
        return np.all(np.abs(local) <= np.asarray(prim.size) / 2.0 + eps, axis=1)
    if isinstance(prim, Sphere):
        return np.linalg.norm(points - prim.center, axis=1) <= prim.radius + eps
    if isinstance(prim, Cylinder):
        p = points - prim.base
        z = p @ prim.axis
        rho = np.linalg.norm(p - z[:, None] * prim.axis, axis=1)
        return (rho <= prim.radius + eps) & (z >= -eps) & (z <= prim.height + eps)
    return np.zeros(len(points), dtype=bool)  # a Rect bounds no volume


@dataclass
class Scene:
    """A built-in procedural scene in the world frame (Z up, metres).

    primitives: the analytic description (Rect, Box, Sphere, Cylinder), each with its Texture; a
    primitive's index is its id. The triangle mesh tessellates them within `tolerance` metres of
    chordal error, planar faces split into cells of at most about `max_edge` metres; triangles hidden
    inside another solid (wall behind a bookcase, floor under a cabinet) are left out.
    vertices Vx3 float64, faces Fx3 int32 (wound so normals face the free space), vertex_normals Vx3
    (analytic unit normals), face_primitive F int32 (the id of the primitive each face belongs to).
    camera: the default intrinsics (width, height, fx, fy, cx, cy); trajectory: the default camera path; fps: frame rate for timestamps.
    """

    name: str
    primitives: list
    trajectory: OrbitTrajectory
    camera: dict = field(default_factory=lambda: dict(DEFAULT_CAMERA))
    tolerance: float = 3e-4
    max_edge: float = 0.1
    fps: float = 30.0

    def __post_init__(self):
        if any(p.texture is None for p in self.primitives):
            raise ValueError(f"scene {self.name!r}: every primitive needs a texture")
        parts, prim_ids = [], []
        for pid, prim in enumerate(self.primitives):
            soup = prim.tessellate(self.tolerance, self.max_edge)
            tri = soup.vertices[soup.faces]  # F x 3 x 3
            hidden = np.zeros(len(soup.faces), dtype=bool)
            for other_id, other in enumerate(self.primitives):
                if other_id != pid:
                    hidden |= _contains(other, tri.reshape(-1, 3), 1e-6).reshape(-1, 3).all(axis=1)
            parts.append(TriangleSoup(soup.vertices, soup.faces[~hidden], soup.normals))
            prim_ids.append(np.full(int((~hidden).sum()), pid, dtype=np.int32))
        mesh = TriangleSoup.concatenate(parts)
        # Drop vertices that no face uses any more.
        used = np.unique(mesh.faces)
        remap = np.full(len(mesh.vertices), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        self.vertices = mesh.vertices[used]
        self.faces = remap[mesh.faces].astype(np.int32)
        self.vertex_normals = mesh.normals[used]
        self.face_primitive = np.concatenate(prim_ids)

    @property
    def face_areas(self) -> np.ndarray:
        """Area of each mesh face in m^2."""
        v = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0]), axis=1)

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact first crossing of unit rays with the analytic primitives: (distance along the ray in
        metres, inf for a miss; primitive id, -1 for a miss)."""
        origins = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        dirs = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        t = np.stack([p.intersect(origins, dirs) for p in self.primitives])
        prim = np.argmin(t, axis=0)
        best = t[prim, np.arange(len(prim))]
        return best, np.where(np.isfinite(best), prim, -1).astype(np.int32)

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Exact distance in metres from points (Nx3) to the nearest analytic surface."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.min([p.distance(points) for p in self.primitives], axis=0)

    def texture_table(self) -> dict[str, np.ndarray]:
        """The primitives' textures as arrays for warpgs.kernels.raycast.procedural_albedo:
        kind (P,) int32, colors (P,3,3) float32 (rows are the three colours), scale (P,) float32,
        axis (P,3) float32 (unit)."""
        tex = [p.texture for p in self.primitives]
        axis = np.array([t.axis for t in tex], dtype=np.float64)
        return {
            "kind": np.array([t.kind for t in tex], dtype=np.int32),
            "colors": np.array([t.colors for t in tex], dtype=np.float32),
            "scale": np.array([t.scale for t in tex], dtype=np.float32),
            "axis": (axis / np.linalg.norm(axis, axis=1, keepdims=True)).astype(np.float32),
        }
