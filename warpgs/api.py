"""The embeddable API: feed posed RGB-D frames, get a growing mesh and a renderable surfel map.

    rec = Reconstructor(config, device="cuda:0")
    for frame in frames:
        delta = rec.step(frame)          # MeshDelta: chunk ids added / changed / removed
    mesh = rec.mesh()                    # wp.Mesh for wp.mesh_query_point / wp.mesh_query_ray
    rgb, depth = rec.render(T_wc, K, width, height)
"""

from __future__ import annotations

import numpy as np
import warp as wp

from .arrays import SurfelCloud
from .config import Config
from .frame import Frame
from .mapper import FrameStats, Mapper
from .mesh_store import MeshDelta, MeshStore
from .pointcloud import PointCloudBuilder
from .render import Rasterizer
from .surfels import FROZEN, TRANSPARENT
from .triangulate import geometric_set

__all__ = ["Reconstructor", "MeshDelta"]


class Reconstructor:
    """Online reconstruction of one scene on one device (`device`: a Warp device or its name; default: Warp's).

    Frames must all have the same size. Lengths are metres, poses camera-to-world in OpenCV axes.
    """

    def __init__(self, config: Config, *, device=None):
        self.config = config
        self.device = wp.get_device(device)
        self._points: PointCloudBuilder | None = None
        self._mapper: Mapper | None = None
        self.store = MeshStore(config.meshing, device=self.device)
        self.frames = 0
        self.last_stats: FrameStats | None = None
        self._quality = _QualityTracker()
        # per surfel id: in the mesh store's geometric set, and the position the store last got
        self._in_store = np.zeros(0, bool)
        self._store_pos = np.zeros((0, 3), np.float32)
        self._frozen_regions: set = set()

    def _ensure_size(self, frame: Frame):
        if self._mapper is None:
            self._points = PointCloudBuilder(frame.width, frame.height, device=self.device)
            self._mapper = Mapper(self.config, frame.width, frame.height, device=self.device)
        elif (frame.width, frame.height) != (self._mapper.width, self._mapper.height):
            from .errors import FrameError

            raise FrameError(frame.index, frame.describe(), f"frame is {frame.width}x{frame.height} but the "
                             f"scan started at {self._mapper.width}x{self._mapper.height}")

    def step(self, frame: Frame) -> MeshDelta:
        """Map one frame and update the mesh where it changed."""
        self._ensure_size(frame)
        points = self._points.build(frame)
        self.last_stats = self._mapper.step(frame, points)
        self.frames += 1
        self._quality.add(self._mapper, frame)
        return self._update_mesh()

    def _update_mesh(self) -> MeshDelta:
        """Hand the store the geometric set (eq. 8) where it changed: surfels that joined it or moved by
        more than tau since the mesh last saw them, and the ids that left it (pruned or no longer accurate).
        Frozen surfels keep their membership; regions the mapper froze become frozen chunks."""
        m = self._mapper
        s, st = m.surfels, m.state
        n = s.count
        cloud = s.to_cloud()
        flags = s.flags.numpy()[:n]
        uid = st.uid.numpy()[:n].astype(np.int64)
        self._grow_uid_tables(m.next_uid)
        opacity = wp.array(cloud.opacities, dtype=float, device=self.device)
        geo = geometric_set(opacity, st.geo_residual[:n], self.config.meshing).numpy()[:n].astype(bool)
        geo &= (flags & TRANSPARENT) == 0  # transparent surfels serve colour only
        frozen = (flags & FROZEN) != 0
        member = np.where(frozen, self._in_store[uid], geo)
        alive = np.zeros(len(self._in_store), bool)
        alive[uid[member]] = True
        removed = np.flatnonzero(self._in_store & ~alive)
        moved = np.linalg.norm(cloud.positions - self._store_pos[uid], axis=1) > self.config.meshing.tau
        send = member & ~frozen & (~self._in_store[uid] | moved)
        normals = cloud.normals()
        delta = self.store.update(uid[send], cloud.positions[send], normals[send], cloud.colors[send],
                                  removed=removed)
        self._in_store[removed] = False
        self._in_store[uid[send]] = True
        self._store_pos[uid[send]] = cloud.positions[send]
        self._freeze_chunks(m.frozen_regions)
        return delta

    def _grow_uid_tables(self, size: int):
        if size > len(self._in_store):
            size = max(size, 2 * len(self._in_store))
            self._in_store = np.concatenate([self._in_store, np.zeros(size - len(self._in_store), bool)])
            self._store_pos = np.concatenate([self._store_pos, np.zeros((size - len(self._store_pos), 3), np.float32)])

    def _freeze_chunks(self, regions):
        fresh = [r for r in regions if r not in self._frozen_regions]
        if not fresh:
            return
        centres = (np.asarray(fresh, np.float64) + 0.5) * self.config.meshing.chunk_size
        ids = self.store.chunk_ids_at(centres)
        self.store.freeze(ids)
        self._frozen_regions.update(fresh)

    # ---- views ---------------------------------------------------------------------------------------------------

    def counts(self) -> dict[str, int]:
        surfels = self._mapper.surfels.count if self._mapper else 0
        return {"surfels": surfels, "triangles": self.store.triangle_count()}

    def surfels(self) -> SurfelCloud:
        """Host copy of the whole surfel map."""
        if self._mapper is None:
            return SurfelCloud(*(np.zeros((0, w), np.float32) for w in (3, 4, 3)), np.zeros(0, np.float32),
                               np.zeros((0, 3), np.float32))
        return self._mapper.surfels.to_cloud()

    def mesh(self) -> wp.Mesh:
        """The whole mesh as a wp.Mesh on the reconstructor's device (for collision and ray queries)."""
        return self.store.wp_mesh(self.device)

    def render(self, T_wc, K, width: int, height: int, background=(0.0, 0.0, 0.0)):
        """Render the surfel map: (rgb HxWx3 float32 in [0, 1], depth HxW float32 metres, 0 where empty)."""
        if self._mapper is None:
            return np.zeros((height, width, 3), np.float32), np.zeros((height, width), np.float32)
        raster = self._mapper.raster
        if (raster.width, raster.height) != (width, height):
            raster = Rasterizer(self.device, width, height)
        out = raster.forward(self._mapper.surfels, np.asarray(K), np.asarray(T_wc), background, with_counts=False)
        return np.clip(out.color_image(), 0.0, 1.0), out.depth_image()

    def quality(self) -> dict[str, float]:
        """Rendering quality on the training views seen so far (PSNR, depth error), see _QualityTracker."""
        return self._quality.summary()


class _QualityTracker:
    """Renders each frame after it was mapped and compares it with the input: PSNR over all pixels and the
    absolute depth error over pixels where both the sensor and the map have depth."""

    def __init__(self):
        self.mse: list[float] = []
        self.depth_errors: list[np.ndarray] = []

    def add(self, mapper: Mapper, frame: Frame):
        out = mapper.raster.forward(mapper.surfels, frame.K, frame.T_wc, with_counts=False)
        rgb = np.clip(out.color_image(), 0.0, 1.0)
        self.mse.append(float(np.mean((rgb - frame.rgb) ** 2)))
        depth = out.depth_image()
        both = (depth > 0) & (frame.depth > 0)
        err = np.abs(depth[both] - frame.depth[both])
        # keep a bounded sample per frame so long scans do not grow memory
        self.depth_errors.append(err[:: max(1, err.size // 4096)])

    def summary(self) -> dict[str, float]:
        if not self.mse:
            return {}
        errors = np.concatenate(self.depth_errors) if self.depth_errors else np.zeros(0)
        psnr = float(np.mean([10 * np.log10(1.0 / max(m, 1e-12)) for m in self.mse]))
        out = {"psnr": psnr}
        if errors.size:
            out["depth_error_median_cm"] = float(np.median(errors) * 100)
            out["depth_error_mean_cm"] = float(np.mean(errors) * 100)
        return out
