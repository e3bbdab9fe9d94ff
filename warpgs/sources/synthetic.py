"""Frames of a built-in procedural scene, rendered on the fly by Warp ray casting.

Defaults (per scene, see warpgs.scenes.rooms): 160x120 pixels with fx = fy = 130 px (about 63 deg
horizontal field of view), one smooth lap around the room plus a revisit of the start (90 frames for
`room`, 100 for `studio`), 30 frames per second. `source.intrinsics` replaces the camera;
`source.max_frames` sets the sequence length (the camera keeps lapping past the default length).

Colour is the procedural albedo of the hit surface times a view-independent Lambertian shading (an
ambient term and two fixed directional lights), so every surface point has the same colour in every
view. With `source.depth_noise` the depth gets Kinect-like noise, reproducible for `source.seed`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from ..config import Intrinsics, SourceConfig
from ..device import resolve_device
from ..errors import ConfigError
from ..scenes import Scene, get_scene, scene_names
from .base import FrameSource
from .frame import Frame, intrinsics_matrix
from .raycast import MeshRaycaster

__all__ = ["SyntheticSource", "SceneRenderer", "RenderedView", "kinect_depth_noise", "depth_noise_sigma"]

# View-independent lighting: unit directions towards a key light (from above) and a fill light.
KEY_LIGHT = np.array([0.35, 0.55, 1.0]) / np.linalg.norm([0.35, 0.55, 1.0])
FILL_LIGHT = np.array([-0.6, -0.4, 0.3]) / np.linalg.norm([-0.6, -0.4, 0.3])
AMBIENT, KEY, FILL = 0.5, 0.4, 0.2
# Fine (supersampled) pixels a view is cast in at once: a band of image rows at a time, so the renderer's device
# buffers (52 bytes a fine pixel) stay near 52 MiB whatever the resolution (at 1200x900, supersampled 3x, the whole
# image took 486 MB), beside the map's own memory on the same device.
BAND_FINE_PIXELS = 2**20


def _warp_seed(seed: int) -> int:
    """A user seed folded into the non-negative int32 range the texture kernels take."""
    return int(seed) % 2**31


@dataclass
class RenderedView:
    """One rendered view, host arrays: rgb HxWx3 float32 in [0, 1]; depth HxW float32 (metres along the
    optical axis, 0 = no hit); normal HxWx3 float32 (unit face normal in the world); primitive HxW int32
    (id of the hit analytic primitive, -1 = none); cos_incidence HxW float32 (|normal . ray|)."""

    rgb: np.ndarray
    depth: np.ndarray
    normal: np.ndarray
    primitive: np.ndarray
    cos_incidence: np.ndarray


class SceneRenderer:
    """Renders a Scene for a pinhole camera; device buffers are allocated once and reused per view.

    intrinsics: the camera (pixels); device: Warp device (default: Warp's default device);
    seed: selects the texture noise (the geometry never changes).
    supersample: colour is the mean of supersample x supersample rays spread over each pixel, as a camera
    integrates light over the pixel's area; without it, textures finer than a pixel alias differently in
    every view and no map could be photo-consistent with them. Depth, normals and incidence come from the
    ray through the pixel centre (the middle one of an odd supersample), as a depth sensor measures them.
    """

    def __init__(self, scene: Scene, intrinsics: Intrinsics, device=None, seed: int = 0, supersample: int = 3):
        if supersample < 1 or supersample % 2 == 0:
            raise ValueError(f"supersample must be a positive odd number, got {supersample}")
        self.scene = scene
        self.width, self.height = intrinsics.width, intrinsics.height
        self.K = intrinsics_matrix(intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy)
        self.supersample = s = supersample
        # the camera of the fine grid: pixel (x, y) covers fine pixels s x .. s x + s - 1
        self.K_fine = intrinsics_matrix(s * intrinsics.fx, s * intrinsics.fy, s * (intrinsics.cx + 0.5) - 0.5,
                                        s * (intrinsics.cy + 0.5) - 0.5)
        self.device = resolve_device(device, "source")
        self.seed = _warp_seed(seed)
        self.band_rows = max(1, min(self.height, BAND_FINE_PIXELS // (s * s * self.width)))
        self.raycaster = MeshRaycaster((scene.vertices, scene.faces), s * self.width, s * self.band_rows,
                                       self.device)
        tex = scene.texture_table()
        with wp.ScopedDevice(self.device):
            self.indices = self.raycaster.mesh.indices
            self.vertex_normals = wp.array(scene.vertex_normals.astype(np.float32), dtype=wp.vec3)
            self.face_primitive = wp.array(scene.face_primitive, dtype=wp.int32)
            self.tex_kind = wp.array(tex["kind"], dtype=wp.int32)
            self.tex_colors = wp.array(tex["colors"], dtype=wp.mat33)
            self.tex_scale = wp.array(tex["scale"], dtype=wp.float32)
            self.tex_axis = wp.array(tex["axis"], dtype=wp.vec3)
            self.rgb = wp.zeros((s * self.band_rows, s * self.width), dtype=wp.vec3)
            band = (self.band_rows, self.width)
            self.K_inv = wp.mat33(np.linalg.inv(self.K).astype(np.float32))
            # a band's pixels, as RenderedView holds them
            self.pooled = (wp.zeros(band, dtype=wp.vec3), wp.zeros(band, dtype=float), wp.zeros(band, dtype=wp.vec3),
                           wp.zeros(band, dtype=wp.int32), wp.zeros(band, dtype=float))

    def render(self, T_wc: np.ndarray) -> RenderedView:
        """Render the view of camera-to-world pose T_wc (4x4, OpenCV axes), a band of band_rows rows at a time."""
        h, w = self.height, self.width
        images = (np.empty((h, w, 3), np.float32), np.empty((h, w), np.float32), np.empty((h, w, 3), np.float32),
                  np.empty((h, w), np.int32), np.empty((h, w), np.float32))  # in self.pooled's order
        for top in range(0, h, self.band_rows):
            rows = min(h, top + self.band_rows) - top
            self._render_band(T_wc, top, rows)
            for image, band in zip(images, self.pooled):
                image[top:top + rows] = band.numpy()[:rows]
        return RenderedView(*images)

    def _render_band(self, T_wc: np.ndarray, top: int, rows: int):
        """Cast and pool `rows` image rows from row `top` on into self.pooled (RenderedView's arrays, a band)."""
        from ..kernels import raycast as raycast_kernels

        s = self.supersample
        K_band = self.K_fine.copy()
        K_band[1, 2] -= s * top  # the band's first fine row is row 0 of the raycaster's image
        hits = self.raycaster.cast(K_band, T_wc)
        wp.launch(
            raycast_kernels.shade_hits,
            dim=(s * self.band_rows, s * self.width),
            inputs=[hits.face, hits.bary, hits.point, hits.normal, self.indices, self.vertex_normals,
                    self.face_primitive, self.tex_kind, self.tex_colors, self.tex_scale, self.tex_axis,
                    self.seed, wp.vec3(*KEY_LIGHT), wp.vec3(*FILL_LIGHT), AMBIENT, KEY, FILL],
            outputs=[self.rgb],
            device=self.device,
        )
        R_wc = np.asarray(T_wc, dtype=np.float32)[:3, :3]
        wp.launch(raycast_kernels.pool_supersamples, dim=(rows, self.width), device=self.device,
                  inputs=[self.rgb, hits.depth, hits.face, hits.normal, s, self.face_primitive, wp.mat33(R_wc),
                          self.K_inv, top], outputs=list(self.pooled))

    def albedo(self, points: np.ndarray, normals: np.ndarray, primitive: np.ndarray) -> np.ndarray:
        """Procedural albedo (Nx3 float32 in [0, 1]) of world points (Nx3, metres) with unit normals on
        the given primitive ids (N): the scene's texture function, e.g. to colour its mesh vertices."""
        from ..kernels import raycast as raycast_kernels

        n = len(points)
        with wp.ScopedDevice(self.device):
            out = wp.zeros(n, dtype=wp.vec3)
            wp.launch(raycast_kernels.albedo_at_points, dim=n,
                      inputs=[wp.array(np.asarray(points, np.float32), dtype=wp.vec3),
                              wp.array(np.asarray(normals, np.float32), dtype=wp.vec3),
                              wp.array(np.asarray(primitive, np.int32), dtype=wp.int32),
                              self.tex_kind, self.tex_colors, self.tex_scale, self.tex_axis, self.seed],
                      outputs=[out])
        return out.numpy()


def depth_noise_sigma(z: np.ndarray) -> np.ndarray:
    """Standard deviation (metres) of the depth noise at depth z (metres): 0.0012 + 0.0019 (z - 0.4)^2,
    the axial noise model of Kinect-type structured-light sensors (Nguyen et al. 2012)."""
    return 0.0012 + 0.0019 * (np.asarray(z) - 0.4) ** 2


def kinect_depth_noise(depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noisy copy of a depth image (metres, 0 = missing): Gaussian noise of std depth_noise_sigma(z),
    pixels dropped (set to 0) with a probability rising from 0 at |normal . ray| = 0.25 to 1 at 0.05
    (grazing surfaces) and with probability 0.6 at depth edges (a 4-neighbour more than 5 % of the
    depth away, as structured light loses the pattern there)."""
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0
    noisy = depth + rng.standard_normal(depth.shape).astype(np.float32) * depth_noise_sigma(depth).astype(np.float32)
    padded = np.pad(depth, 1, mode="edge")
    jump = np.max([np.abs(padded[1:-1, 1:-1] - padded[1 + dy:depth.shape[0] + 1 + dy, 1 + dx:depth.shape[1] + 1 + dx])
                   for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1))], axis=0)
    edge = jump > 0.05 * depth
    p_drop = np.clip((0.25 - np.asarray(cos_incidence)) / 0.2, 0.0, 1.0)
    p_drop = np.where(edge, np.maximum(p_drop, 0.6), p_drop)
    keep = valid & (rng.random(depth.shape) >= p_drop) & (noisy > 0)
    return np.where(keep, noisy, 0.0).astype(np.float32)


class SyntheticSource(FrameSource):
    """Frames of the built-in scene `config.scene` (of `random`, the room `config.seed`), each rendered when it
    is read (streaming).

    device: the Warp device that renders (default: Warp's default device). Same config (seed
    included) -> bit-identical frames on a given device.
    """

    def __init__(self, config: SourceConfig, device=None):
        super().__init__(config)
        if config.scene not in scene_names():
            raise ConfigError("<source>", "source.scene",
                              f"got {config.scene!r}, expected one of {', '.join(scene_names())}")
        self.scene = get_scene(config.scene, config.seed)
        self.renderer = SceneRenderer(self.scene, config.intrinsics or Intrinsics(**self.scene.camera), device,
                                      config.seed)

    def _count(self) -> int:
        # The trajectory is periodic, so max_frames may ask for more than the default length.
        count = len(self.scene.trajectory)
        if self.config.max_frames is not None:
            count = max(count, self.config.max_frames * self.config.stride)
        return count

    def _load(self, i: int) -> Frame:
        T_wc = self.scene.trajectory.pose(i)
        view = self.renderer.render(T_wc)
        depth = view.depth
        if self.config.depth_noise:
            rng = np.random.default_rng([int(self.config.seed) % 2**32, i])
            depth = kinect_depth_noise(depth, view.cos_incidence, rng)
        return Frame(index=i, timestamp=i / self.scene.fps, rgb=view.rgb, depth=depth, K=self.renderer.K.copy(),
                     T_wc=T_wc, files=(f"synthetic scene {self.scene.name!r} frame {i}",))

    def held_out_view(self, last: int) -> tuple[str, Frame] | None:
        """The scene rendered from the trajectory halfway between frame `last` and the mapped one before it (the
        camera passes there between two frames, whatever the stride), noise-free; None for the first frame."""
        if last < self.config.stride:
            return None
        position = last - 0.5 * self.config.stride
        T_wc = self.scene.trajectory.pose(position)
        view = self.renderer.render(T_wc)
        frame = Frame(index=last, timestamp=position / self.scene.fps, rgb=view.rgb, depth=view.depth,
                      K=self.renderer.K.copy(), T_wc=T_wc,
                      files=(f"synthetic scene {self.scene.name!r} at frame position {position:g}",))
        return f"held-out view (frame position {position:g})", frame

    def ground_truth_mesh(self) -> tuple[np.ndarray, np.ndarray]:
        """The scene's triangle mesh: vertices Vx3 float64 (metres, world frame), faces Fx3 int32."""
        return self.scene.vertices.copy(), self.scene.faces.copy()
