"""Analytic surface primitives of the procedural scenes, in NumPy.

Each primitive knows three things about itself, all in the world frame (metres):
  * `tessellate(tol, max_edge)`: a triangle mesh whose winding makes the face normals point into the
    free space the camera moves in, with every point of every triangle within `tol` of the analytic
    surface (the chordal error) and flat faces split so no edge is much longer than `max_edge`;
  * `intersect(origins, dirs)`: the exact distance along unit rays to the first crossing of the analytic
    surface (two-sided, like mesh ray casting), inf where the ray misses;
  * `distance(points)`: the exact unsigned distance from points to the surface.
The last two are the independent truth the ray caster and the tessellation are tested against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Texture", "Rect", "Box", "Sphere", "Cylinder", "TriangleSoup", "CHECKER", "STRIPES", "NOISE"]

# Texture kinds understood by warpgs.kernels.raycast.procedural_albedo.
CHECKER, STRIPES, NOISE = 0, 1, 2


@dataclass(frozen=True)
class Texture:
    """A procedural albedo: a pattern of `scale` metres mixing three linear-RGB colours in [0, 1].

    CHECKER: squares of side `scale` in the plane across the surface normal's dominant axis.
    STRIPES: bands of width `scale` along `axis`, cycling through the three colours.
    NOISE: smooth value noise with features of about `scale`, mapped onto the three colours.
    Every kind also carries a faint noise of its own so that no surface is a flat colour.
    """

    kind: int
    colors: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    scale: float
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass
class TriangleSoup:
    """Vertices Vx3 float64, faces Fx3 int32 and unit vertex normals Vx3 float64."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray

    @staticmethod
    def concatenate(parts: list[TriangleSoup]) -> TriangleSoup:
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return TriangleSoup(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.faces + o for p, o in zip(parts, offsets)]).astype(np.int32),
            np.concatenate([p.normals for p in parts]),
        )


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _grid_faces(nu: int, nv: int) -> np.ndarray:
    """Two triangles per cell of an (nu+1) x (nv+1) vertex grid indexed i*(nv+1)+j, wound so the
    normal is d/du x d/dv."""
    i, j = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    a = (i * (nv + 1) + j).ravel()
    b, c, d = a + (nv + 1), a + 1, a + nv + 2
    return np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)]).astype(np.int32)


def _steps(angle: float, radius: float, tol: float, diagonal: bool) -> int:
    """Segments splitting `angle` so that the sagitta of a chord (or of a square cell's diagonal, for
    doubly curved cells) stays under `tol` on a circle of `radius`."""
    half = math.acos(max(-1.0, 1.0 - tol / radius))  # half-angle of a chord with sagitta tol
    step = 2.0 * half / (math.sqrt(2.0) if diagonal else 1.0)
    return max(3, math.ceil(angle / step))


@dataclass
class Rect:
    """A planar rectangle centred at `center`, spanning +-`u` and +-`v` (half-extent vectors, metres,
    orthogonal). Its front (normal u x v) faces the free space."""

    center: tuple[float, float, float]
    u: tuple[float, float, float]
    v: tuple[float, float, float]
    texture: Texture | None = None

    def __post_init__(self):
        self.center, self.u, self.v = (np.asarray(x, dtype=np.float64) for x in (self.center, self.u, self.v))
        if abs(self.u @ self.v) > 1e-9 * np.linalg.norm(self.u) * np.linalg.norm(self.v):
            raise ValueError("Rect half-extent vectors u and v must be orthogonal")
        self.normal = _unit(np.cross(self.u, self.v))

    @property
    def area(self) -> float:
        return 4.0 * float(np.linalg.norm(self.u) * np.linalg.norm(self.v))

    def tessellate(self, tol: float, max_edge: float) -> TriangleSoup:
        nu = max(1, math.ceil(2.0 * np.linalg.norm(self.u) / max_edge))
        nv = max(1, math.ceil(2.0 * np.linalg.norm(self.v) / max_edge))
        a, b = np.meshgrid(np.linspace(-1, 1, nu + 1), np.linspace(-1, 1, nv + 1), indexing="ij")
        verts = self.center + a.reshape(-1, 1) * self.u + b.reshape(-1, 1) * self.v
        return TriangleSoup(verts, _grid_faces(nu, nv), np.tile(self.normal, (len(verts), 1)))

    def intersect(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        denom = dirs @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the plane: t is inf or nan
            t = ((self.center - origins) @ self.normal) / denom
            q = origins + t[:, None] * dirs - self.center
            inside = (np.abs(q @ self.u) <= self.u @ self.u) & (np.abs(q @ self.v) <= self.v @ self.v)
        return np.where(inside & (t > 0) & (denom != 0), t, np.inf)

    def distance(self, points: np.ndarray) -> np.ndarray:
        d = points - self.center
        lu, lv = np.linalg.norm(self.u), np.linalg.norm(self.v)
        eu = np.maximum(np.abs(d @ self.u) / lu - lu, 0.0)
        ev = np.maximum(np.abs(d @ self.v) / lv - lv, 0.0)
        return np.sqrt(eu**2 + ev**2 + (d @ self.normal) ** 2)


_BOX_FACES = {  # face name -> (axis of the normal, sign)
    "+x": (0, 1), "-x": (0, -1), "+y": (1, 1), "-y": (1, -1), "+z": (2, 1), "-z": (2, -1),
}


@dataclass
class Box:
    """A solid box of full `size` (metres) centred at `center`, turned by `yaw` radians about world Z.
    `open_faces` names faces left out because nothing can see them (e.g. "-z" resting on the floor,
    "-y" against a wall); names are in the box's own axes before the yaw."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float = 0.0
    texture: Texture | None = None
    open_faces: tuple[str, ...] = ()

    def __post_init__(self):
        unknown = set(self.open_faces) - set(_BOX_FACES)
        if unknown:
            raise ValueError(f"unknown box faces {sorted(unknown)}; use {', '.join(_BOX_FACES)}")
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        axes = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # rows: the box's x, y, z in the world
        half = np.asarray(self.size, dtype=np.float64) / 2.0
        centre = np.asarray(self.center, dtype=np.float64)
        self.rects = []
        for name, (k, sign) in _BOX_FACES.items():
            if name in self.open_faces:
                continue
            i, j = (k + 1) % 3, (k + 2) % 3  # cyclic, so axes[i] x axes[j] = axes[k]
            self.rects.append(Rect(centre + sign * half[k] * axes[k], sign * half[i] * axes[i], half[j] * axes[j]))

    @property
    def area(self) -> float:
        return sum(r.area for r in self.rects)

    def tessellate(self, tol: float, max_edge: float) -> TriangleSoup:
        return TriangleSoup.concatenate([r.tessellate(tol, max_edge) for r in self.rects])

    def intersect(self, origins, dirs):
        return np.min([r.intersect(origins, dirs) for r in self.rects], axis=0)

    def distance(self, points):
        return np.min([r.distance(points) for r in self.rects], axis=0)


@dataclass
class Sphere:
    """A sphere of `radius` metres; its normals point outwards."""

    center: tuple[float, float, float]
    radius: float
    texture: Texture | None = None

    def __post_init__(self):
        self.center = np.asarray(self.center, dtype=np.float64)

    @property
    def area(self) -> float:
        return 4.0 * math.pi * self.radius**2

    def tessellate(self, tol: float, max_edge: float) -> TriangleSoup:
        # A latitude-longitude grid; the worst triangle sits on the equator, where cells are square.
        n_lat = _steps(math.pi, self.radius, tol, diagonal=True)
        n_lon = _steps(2.0 * math.pi, self.radius, tol, diagonal=True)
        theta = np.linspace(0.0, math.pi, n_lat + 1)  # polar angle from +Z
        phi = np.linspace(0.0, 2.0 * math.pi, n_lon + 1)
        phi[-1] = 0.0  # the seam's two columns must be bit-identical so rays cannot slip through it
        th, ph = np.meshgrid(theta, phi, indexing="ij")
        normals = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], -1).reshape(-1, 3)
        faces = _grid_faces(n_lat, n_lon)  # d/dtheta x d/dphi points outwards
        # Drop the degenerate triangles at the poles (two equal vertices once theta is 0 or pi).
        verts = self.center + self.radius * normals
        keep = np.linalg.norm(np.cross(verts[faces[:, 1]] - verts[faces[:, 0]],
                                       verts[faces[:, 2]] - verts[faces[:, 0]]), axis=1) > 1e-14
        return TriangleSoup(verts, faces[keep], normals)

    def intersect(self, origins, dirs):
        oc = origins - self.center
        b = np.einsum("ij,ij->i", oc, dirs)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius**2
        disc = b * b - c
        root = np.sqrt(np.maximum(disc, 0.0))
        t0, t1 = -b - root, -b + root
        t = np.where(t0 > 0, t0, np.where(t1 > 0, t1, np.inf))
        return np.where(disc >= 0, t, np.inf)

    def distance(self, points):
        return np.abs(np.linalg.norm(points - self.center, axis=1) - self.radius)


@dataclass
class Cylinder:
    """A solid circular cylinder of `radius` and `height` metres standing on the disk centred at `base`,
    along `axis`. `caps` names the flat ends present ("bottom", "top"); its normals point outwards."""

    base: tuple[float, float, float]
    radius: float
    height: float
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    texture: Texture | None = None
    caps: tuple[str, ...] = ("bottom", "top")

    def __post_init__(self):
        self.base = np.asarray(self.base, dtype=np.float64)
        self.axis = _unit(self.axis)
        helper = np.array([1.0, 0.0, 0.0]) if abs(self.axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        self.e1 = _unit(np.cross(self.axis, helper))
        self.e2 = np.cross(self.axis, self.e1)  # (e1, e2, axis) right-handed

    @property
    def area(self) -> float:
        return 2.0 * math.pi * self.radius * self.height + len(self.caps) * math.pi * self.radius**2

    def _ring(self, phi: np.ndarray) -> np.ndarray:
        return np.cos(phi)[:, None] * self.e1 + np.sin(phi)[:, None] * self.e2

    def tessellate(self, tol: float, max_edge: float) -> TriangleSoup:
        n = _steps(2.0 * math.pi, self.radius, tol, diagonal=False)
        phi = np.linspace(0.0, 2.0 * math.pi, n + 1)
        phi[-1] = 0.0  # the seam's two columns must be bit-identical so rays cannot slip through it
        ring = self._ring(phi)
        n_h = max(1, math.ceil(self.height / max_edge))
        h = np.linspace(0.0, self.height, n_h + 1)
        # Side grid indexed (phi, h): d/dphi x d/dh points outwards.
        side_v = (self.base + h[None, :, None] * self.axis + self.radius * ring[:, None, :]).reshape(-1, 3)
        side_n = np.repeat(ring, n_h + 1, axis=0)
        parts = [TriangleSoup(side_v, _grid_faces(n, n_h), side_n)]
        for cap in self.caps:
            top = cap == "top"
            centre = self.base + (self.height if top else 0.0) * self.axis
            verts = np.vstack([centre, centre + self.radius * ring[:-1]])
            k = np.arange(n)
            faces = np.stack([np.zeros(n, int), 1 + k, 1 + (k + 1) % n], 1)
            if not top:
                faces = faces[:, [0, 2, 1]]
            normal = self.axis if top else -self.axis
            parts.append(TriangleSoup(verts, faces.astype(np.int32), np.tile(normal, (len(verts), 1))))
        return TriangleSoup.concatenate(parts)

    def _local(self, x: np.ndarray) -> np.ndarray:
        return np.stack([x @ self.e1, x @ self.e2, x @ self.axis], 1)

    def intersect(self, origins, dirs):
        o, d = self._local(origins - self.base), self._local(dirs)
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = o[:, 0] * d[:, 0] + o[:, 1] * d[:, 1]
        c = o[:, 0] ** 2 + o[:, 1] ** 2 - self.radius**2
        disc = b * b - a * c
        root = np.sqrt(np.maximum(disc, 0.0))
        hits = []
        with np.errstate(divide="ignore", invalid="ignore"):
            for t in ((-b - root) / a, (-b + root) / a):
                z = o[:, 2] + t * d[:, 2]
                hits.append(np.where((disc >= 0) & (a > 0) & (t > 0) & (z >= 0) & (z <= self.height), t, np.inf))
            for cap in self.caps:
                t = ((self.height if cap == "top" else 0.0) - o[:, 2]) / d[:, 2]
                x, y = o[:, 0] + t * d[:, 0], o[:, 1] + t * d[:, 1]
                hits.append(np.where((t > 0) & (x * x + y * y <= self.radius**2), t, np.inf))
        return np.min(hits, axis=0)

    def distance(self, points):
        p = self._local(points - self.base)
        rho, z = np.hypot(p[:, 0], p[:, 1]), p[:, 2]
        dz_out = np.maximum(np.maximum(-z, z - self.height), 0.0)
        side = np.hypot(rho - self.radius, dz_out)
        dists = [side]
        for cap in self.caps:
            dz = z - (self.height if cap == "top" else 0.0)
            dists.append(np.hypot(np.maximum(rho - self.radius, 0.0), dz))
        return np.min(dists, axis=0)
