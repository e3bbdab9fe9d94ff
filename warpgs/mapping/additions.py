"""Adding surfels (paper §3.2): where the map misses the frame's geometry (opaque) or colour (transparent), with
the scales of eq. 1, one per sub-pixel sample where a pixel's footprint is wider than the surfel spacing; frozen
regions take new surfels only where the map shows no surface."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..cells import pack_cells
from ..kernels import additions as additions_kernels
from ..points.knn import knn, knn_distance_stats
from ..points.pointcloud import OrientedPoints
from ..sources.frame import Frame
from .surfels import TRANSPARENT

__all__ = ["SurfelAdditions"]


def _quat_from_normals(n: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternions taking local +Z to each normal (the shortest arc), as in kernels/additions.py."""
    q = np.stack([-n[:, 1], n[:, 0], np.zeros(len(n)), 1.0 + n[:, 2]], axis=1)
    flipped = n[:, 2] < -0.999999
    q[flipped] = [1.0, 0.0, 0.0, 0.0]
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


class SurfelAdditions:
    """The Mapper's additions: its surfels, per-surfel state, the per-pixel buffers of a frame's additions
    (_kind, _footprint_*, _additions, _offsets, _new) and the surfel ids it gives out."""

    def _add(self, frame: Frame, points: OrientedPoints, rendered, rgb, depth) -> tuple[int, int]:
        """Surfels where the map misses the frame's geometry (opaque) or colour (transparent), eq. 1 scales; an
        opaque one per sub-pixel sample where the pixel's footprint is wider than the surfel spacing."""
        n_pix = self.width * self.height
        valid = points.pixel_valid.flatten()
        density = (self.cfg.add_stride, self.cfg.add_spacing, float(frame.K[0, 0]), float(frame.K[1, 1]))
        wp.launch(additions_kernels.mark_additions, dim=n_pix, device=self.device, inputs=[
            self.width, *density, self.color_spacing, valid, depth, rgb, rendered.depth, rendered.alpha, rendered.color,
            self.cfg.add_depth_threshold, self.cfg.add_color_threshold, self._kind])
        pixel_points, pixel_normals = points.pixel_points.flatten(), points.pixel_normals.flatten()
        wp.launch(additions_kernels.footprint_subdivisions, dim=n_pix, device=self.device, inputs=[
            self.width, self.height, *density, self._kind, depth, pixel_points, pixel_normals, valid,
            self.cfg.add_depth_threshold, float(self.normal_consistency), self.surfel_spacing,
            self.cfg.max_subdivisions, self._footprint_steps, self._footprint_step_normals, self._footprint_grid,
            self._additions])
        wp.utils.array_scan(self._additions, self._offsets, inclusive=False)
        count = int(self._offsets[-1:].numpy()[0] + self._additions[-1:].numpy()[0])
        if count == 0:
            return 0, 0
        new = self._new
        if count > new.capacity:
            new.match(2 * count, 0)
        wp.launch(additions_kernels.init_surfels, dim=n_pix, device=self.device, inputs=[
            self.width, self.height, *density, self.color_spacing, depth, valid, self.cfg.add_depth_threshold,
            self._offsets, self._additions, self._footprint_grid, self._footprint_steps,
            self._footprint_step_normals, self._kind, pixel_points, pixel_normals, rgb, new.pixel, new.points, new.normals, new.colors, new.transparent])
        # eq. 1 over all new points: where a footprint is subdivided, the scale follows the sub-pixel spacing
        _, dist = knn(new.points[:count], k=self.cfg.knn, radius=self.cfg.knn_radius)
        _, largest = knn_distance_stats(dist)
        pts = new.points[:count].numpy()
        normals = new.normals[:count].numpy()
        transparent = new.transparent[:count].numpy().astype(bool)
        scale = self.cfg.init_scale * largest.numpy()
        # An isolated point has no neighbours within the radius: give it the footprint of its pixel block.
        focal = 0.5 * (frame.K[0, 0] + frame.K[1, 1])
        pixel_size = np.maximum(np.linalg.norm(pts - frame.T_wc[:3, 3], axis=1) / focal * self.cfg.add_stride,
                                self.cfg.add_spacing)
        scale = np.where(scale > 0, scale, self.cfg.init_scale * pixel_size)
        scale = np.minimum(scale, self.max_scale).astype(np.float32)
        opacity = np.where(transparent, self.cfg.transparent_opacity, self.cfg.init_opacity).astype(np.float32)
        colors = new.colors[:count].numpy()
        keep = self._allowed_additions(pts, transparent, rendered.depth)
        pts, normals, transparent, scale, opacity, colors = (
            a[keep] for a in (pts, normals, transparent, scale, opacity, colors))
        count = len(pts)
        if count == 0:
            return 0, 0
        start = self.surfels.count
        self.surfels.append(pts, _quat_from_normals(normals), np.stack([scale, scale], axis=1), opacity, colors,
                            np.where(transparent, TRANSPARENT, 0).astype(np.int32))
        self._sync_capacity()
        wp.copy(self.state.anchor_points, wp.array(pts, dtype=wp.vec3, device=self.device), dest_offset=start)
        wp.copy(self.state.anchor_normals, wp.array(normals, dtype=wp.vec3, device=self.device), dest_offset=start)
        self.state.observations[start : start + count].fill_(1)  # the frame it is made from is its first observation
        wp.copy(self.state.uid, wp.array(self._take_uids(count), dtype=wp.int32, device=self.device),
                dest_offset=start, count=count)
        n_transparent = int(transparent.sum())
        return count - n_transparent, n_transparent

    def _allowed_additions(self, points: np.ndarray, transparent: np.ndarray, rendered_depth: wp.array) -> np.ndarray:
        """Which new surfels may join the map. A frozen region is final (§3.4): it only takes opaque surfels where
        the map shows no surface at all. Adding there where the depth merely disagrees would let each revisit add
        surfels that freeze in turn, and a long scan of the same place would grow without bound."""
        frozen = self._in_frozen_region(points)
        if not frozen.any():
            return np.ones(len(points), bool)
        hole = rendered_depth.numpy()[self._new.pixel[: len(points)].numpy()] <= 0.0
        return ~frozen | (hole & ~transparent)

    def _in_frozen_region(self, points: np.ndarray) -> np.ndarray:
        if not self.frozen_regions:
            return np.zeros(len(points), bool)
        cells = pack_cells(np.floor(points / self.region_size).astype(np.int64))
        return np.isin(cells, pack_cells(np.asarray(sorted(self.frozen_regions), np.int64)))

    def _take_uids(self, count: int) -> np.ndarray:
        reused, self._free_uids = self._free_uids[:count], self._free_uids[count:]
        fresh = np.arange(self.next_uid, self.next_uid + count - len(reused), dtype=np.int32)
        self.next_uid += len(fresh)
        return np.concatenate([reused, fresh])
