"""Online mapping, one frame at a time (paper §3.2-3.3 and the freezing of §3.4).

    render the map from the new pose -> count observations -> add opaque / transparent surfels where it
    disagrees with the frame -> optimise over the keyframes (one random frame per iteration, of the window
    or now and then of the past frames: render, losses, backward, Adam) -> prune -> freeze converged regions
    -> residuals for eq. 8.

All per-pixel and per-surfel work runs in Warp kernels on the map's device. The host reads a few numbers
per frame (how many surfels to add, what to prune, which regions froze), never inside the iteration loop.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..cells import pack_cells, unpack_cells
from ..config import Config
from ..io.checkpoint import nest, section
from ..kernels import losses as losses_kernels
from ..kernels import mapping as mapping_kernels
from ..kernels import splat as splat_kernels
from ..points.knn import NeighbourGrid, knn, knn_distance_stats
from ..points.pointcloud import OrientedPoints
from ..scratch import ScratchBuffers
from ..sources.frame import Frame
from .coarse_fit import CoarseFit, coarse_factor
from .keyframes import Keyframes
from .optimizer import SurfelAdam
from .per_surfel import PerSurfelArrays
from .splat import Rasterizer, camera_values
from .surfels import FROZEN, TRANSPARENT, SurfelGrads, Surfels

__all__ = ["Mapper", "FrameStats", "RESIDUAL_WINDOW"]

RESIDUAL_WINDOW = 10
"""Views over which the depth residual of eq. 8 is averaged (running mean, then exponential)."""

RESIDUAL_MIN_FACING = 0.35
"""Views that see a surfel's front at a cosine below this (about 70 deg from its normal), or its back, say
nothing about its depth: at a silhouette its projection lands on pixels of the background, behind a thin
object's near side a pixel shows that near side, a few centimetres in front (within the occlusion test), and
on a surface seen that obliquely a pixel spans three times its frontal footprint, so the plane or depth it
gives is another surface's beyond a crease (the studio's shelf top, seen from across the room: surfels on it
to 0.1 mm failed eq. 8 from one such view; 0.2, 78 deg, gave 30-frame studio 99.40 % within 5 cm, this 99.45 %,
room and studio_kinect unchanged)."""

PAST_FRAME_REACH = 0.25
"""With memory budgets, past frames count only where their camera lies within this share of the offload's
keep_radius of the newest camera (see Mapper._optimise)."""

RESIDUAL_CLAMP = 1.5
"""One view's contribution to the residual's mean is clamped to this many meshing.tau: a view that measures
another surface (a near-parallel one within the occlusion test, a pixel plane beside a curved silhouette) cannot
outvote the views that measured the surfel, while a surfel consistently more than tau off still fails."""

MIN_TRANSPARENT_OPACITY = 0.005
"""Transparent surfels fainter than this are pruned, however often they contributed."""


@dataclass
class FrameStats:
    """What one mapping step did. loss: mean total loss per iteration of the last iteration's terms."""

    added_opaque: int
    added_transparent: int
    pruned: int
    frozen: int
    loss: dict[str, float]


def _quat_from_normals(n: np.ndarray) -> np.ndarray:
    """(x, y, z, w) quaternions taking local +Z to each normal (the shortest arc), as in kernels/mapping.py."""
    q = np.stack([-n[:, 1], n[:, 0], np.zeros(len(n)), 1.0 + n[:, 2]], axis=1)
    flipped = n[:, 2] < -0.999999
    q[flipped] = [1.0, 0.0, 0.0, 0.0]
    return (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)


def _offload_for(config: Config):
    """The memory manager for the budgets of config.memory, or None when there are none."""
    mem = config.memory
    if mem.device_budget_mb is None and mem.host_budget_mb is None:
        return None
    from .offload import SurfelOffload

    spill = mem.spill_folder or str(config.output_folder() / "spill")
    return SurfelOffload(device_budget_mb=mem.device_budget_mb, host_budget_mb=mem.host_budget_mb,
                         spill_folder=spill, keep_radius=mem.keep_radius, region_size=config.meshing.chunk_size)


class Mapper:
    """The surfel map and everything that optimises it, for frames of one size on one device."""

    def __init__(self, config: Config, width: int, height: int, *, device=None, capacity: int = 1 << 16):
        self.cfg = config.mapping
        self.device = wp.get_device(device)
        self.width, self.height = width, height
        self.iterations = config.resolved_iterations()
        self.region_size = config.meshing.chunk_size
        self.normal_consistency = config.meshing.normal_consistency
        self.residual_clamp = RESIDUAL_CLAMP * config.meshing.tau
        self.tau_depth_exponent = config.meshing.tau_depth_exponent
        self.surfel_spacing = config.resolved_surfel_spacing()
        self._prune_grid = NeighbourGrid(self.device)
        self._scratch = ScratchBuffers(self.device)  # per-frame arrays of pruning and freezing
        self.surfels = Surfels(capacity, device=self.device)
        self.grads = SurfelGrads(self.surfels)
        self.max_scale = config.resolved_max_scale()
        # Colours stay reflectances in [0, 1]: unbounded, overlapping surfels fit the window's views with colours
        # far outside it that cancel in the blend there and show as speckle from any other view.
        self.optimizer = SurfelAdam(self.surfels, self.grads,
                                    bounds={"log_scales": (-float("inf"), float(np.log(self.max_scale))),
                                            "colors": (0.0, 1.0)})
        # a surfel within the relative depth that triggers an addition lies on the surface that gave the depth
        self.raster = Rasterizer(self.device, width, height, lowpass=self.cfg.lowpass_px,
                                 same_surface=self.cfg.add_depth_threshold)
        factor = coarse_factor(width, height, self.cfg.pixels_per_iteration)
        self.coarse = None if factor == 1 or self.cfg.coarse_share == 0 else CoarseFit(
            self.device, width, height, factor, lowpass=self.cfg.lowpass_px, same_surface=self.cfg.add_depth_threshold)
        self.keyframes = Keyframes(config.resolved_window(), self.cfg.past_frames, width, height, self.device,
                                   past_share=self.cfg.past_share, min_move=self.cfg.past_min_move,
                                   min_turn=self.cfg.past_min_turn)
        # Per-surfel state beside the parameters: a stable id (slots move when pruning compacts the
        # arrays, the mesh store needs ids that do not), the oriented point each surfel came from (eq. 5, 6),
        # observation bookkeeping (freezing) and the depth residual of eq. 8.
        self.state = PerSurfelArrays(self.device, {
            "uid": wp.int32, "anchor_points": wp.vec3, "anchor_normals": wp.vec3, "observations": wp.int32,
            "loss_sum": float, "loss_hits": wp.int32,
            "total_contrib": wp.int32, "total_depth_win": wp.int32, "total_hidden": wp.int32, "geo_residual": float,
            "geo_residual_count": wp.int32})
        self.state.match(self.surfels.capacity, 0)
        n = width * height
        self._kind = wp.zeros(n, dtype=wp.int32, device=self.device)
        self._footprint_steps = wp.zeros((n, 4), dtype=wp.vec3, device=self.device)
        self._footprint_step_normals = wp.zeros((n, 4), dtype=wp.vec3, device=self.device)
        self._footprint_grid = wp.zeros(n, dtype=wp.vec2i, device=self.device)
        self._additions = wp.zeros(n, dtype=wp.int32, device=self.device)
        self._offsets = wp.zeros(n, dtype=wp.int32, device=self.device)
        # the new surfels of one frame: one per marked pixel, more where footprints are subdivided (grown then)
        self._new = PerSurfelArrays(self.device, {"pixel": wp.int32, "points": wp.vec3, "normals": wp.vec3,
                                                  "colors": wp.vec3, "transparent": wp.int32})
        self._new.match(n, 0)
        self._grad_color = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._grad_depth = wp.zeros(n, dtype=float, device=self.device)
        self._loss = wp.zeros(5, dtype=float, device=self.device)
        self._past_loss = wp.zeros(5, dtype=float, device=self.device)
        self._target_rgb = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._target_depth = wp.zeros(n, dtype=float, device=self.device)
        self._key_capacity = 0
        self._coarse_key_capacity = 0
        self._window_iterations = 0  # of the last frame's iterations, those on window frames
        # graphs replay an iteration for the cost of one launch; CPU graphs run the same kernels in order
        self.use_graphs = True
        self._rng = np.random.default_rng(self.cfg.seed)
        self.frozen_regions: set[tuple[int, int, int]] = set()
        # regions (cells of region_size) that hold an opaque surfel still optimised, as of the last step
        self.live_regions: set[tuple[int, int, int]] = set()
        # Surfel ids: ids of pruned surfels are given out again, so per-id tables (the mesh store's, the
        # reconstructor's) stay as large as the map is, not as the number of surfels a long scan ever made.
        # An id pruned in one step is reused from the next one on (the store's update of the step that pruned it,
        # which may run later with meshing.overlap, removes the old surfel before the new one is sent).
        self.next_uid = 0  # ids below this have been given out
        self._free_uids = np.zeros(0, np.int32)
        self._released_uids = np.zeros(0, np.int32)
        self.offload = _offload_for(config)

    # ---- one frame --------------------------------------------------------------------------------------------

    def step(self, frame: Frame, points: OrientedPoints, beside: Callable[[], None] | None = None) -> FrameStats:
        """Map one frame. beside: work of the caller's to run once while the device optimises (after the
        iterations are queued, before the first read-back of their results), so that host work and work on
        another stream overlap the optimisation (the reconstructor's mesh update of the frame before)."""
        if self.offload is not None:
            self.offload.before_step(self, frame.T_wc)
        self._free_uids = np.concatenate([self._free_uids, self._released_uids])
        self._released_uids = np.zeros(0, np.int32)
        slot = self._latest_slot = self.keyframes.push(frame)
        rgb, depth = self.frame_images()
        rendered = self.raster.forward(self.surfels, frame.K, frame.T_wc, target_depth=depth)
        self._observe(rendered, rgb, depth)
        added_opaque, added_transparent = self._add(frame, points, rendered, rgb, depth)
        loss = self._optimise(beside)
        pruned = self._prune()
        self._update_residuals(frame, points, slot)
        frozen = self._freeze()
        if self.offload is not None:
            self.offload.after_step(self, frame.T_wc)
        return FrameStats(added_opaque, added_transparent, pruned, frozen, loss)

    def frame_images(self) -> tuple[wp.array, wp.array]:
        """The device colour (vec3, [0, 1]) and depth (metres, 0 = none) of the frame mapped last, flat H*W."""
        return self.keyframes.window.rgb[self._latest_slot], self.keyframes.window.depth[self._latest_slot]

    def _sync_capacity(self):
        self.optimizer.sync_capacity()
        self.state.match(self.surfels.capacity, self.surfels.count)

    def _observe(self, rendered, rgb, depth):
        """Count, per surfel, the frames that see it (see `count_observations`), and the loss it shows where it is
        the visible surface."""
        n = self.surfels.count
        if n == 0:
            return
        st = self.state
        st.loss_hits.zero_()
        st.loss_sum.zero_()
        wp.launch(mapping_kernels.observe_surfels, dim=self.width * self.height, device=self.device, inputs=[
            rendered.front_id, rendered.depth, rendered.color, depth, rgb, self.cfg.lambda_color,
            self.cfg.lambda_depth, st.loss_hits, st.loss_sum])
        wp.launch(mapping_kernels.count_observations, dim=n, device=self.device, inputs=[
            st.loss_hits, rendered.contrib_count, rendered.hidden_count, st.observations])

    def _add(self, frame: Frame, points: OrientedPoints, rendered, rgb, depth) -> tuple[int, int]:
        """Surfels where the map misses the frame's geometry (opaque) or colour (transparent), eq. 1 scales; an
        opaque one per sub-pixel sample where the pixel's footprint is wider than the surfel spacing."""
        n_pix = self.width * self.height
        valid = points.pixel_valid.flatten()
        density = (self.cfg.add_stride, self.cfg.add_spacing, float(frame.K[0, 0]), float(frame.K[1, 1]))
        wp.launch(mapping_kernels.mark_additions, dim=n_pix, device=self.device, inputs=[
            self.width, *density, valid, depth, rgb, rendered.depth, rendered.alpha, rendered.color,
            self.cfg.add_depth_threshold, self.cfg.add_color_threshold, self._kind])
        pixel_points, pixel_normals = points.pixel_points.flatten(), points.pixel_normals.flatten()
        wp.launch(mapping_kernels.footprint_subdivisions, dim=n_pix, device=self.device, inputs=[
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
        wp.launch(mapping_kernels.init_surfels, dim=n_pix, device=self.device, inputs=[
            self.width, self.height, *density, depth, valid, self.cfg.add_depth_threshold, self._offsets,
            self._additions, self._footprint_grid, self._footprint_steps, self._footprint_step_normals, self._kind,
            pixel_points, pixel_normals, rgb, new.pixel, new.points, new.normals, new.colors, new.transparent])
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

    def _optimise(self, beside: Callable[[], None] | None = None) -> dict[str, float]:
        """`iterations` steps, each on one random keyframe (warpgs.mapping.keyframes); returns the loss terms of the
        last step on a window frame. `beside` runs once, while the device works through the queued steps.

        One iteration (render, losses, backward, Adam) is captured once per frame as a graph (one for window
        frames, one for past frames) and replayed: between replays the host only writes the chosen frame's
        camera and copies its images into the target buffers (device copies: the cameras and tile samples of all
        the iterations are uploaded before the first), so there is no host sync inside the loop and one launch
        per iteration. The tile-key buffer has a fixed capacity for that (twice what the newest frame
        needs); if an iteration needed more, keys were dropped there and the capacity doubles for the next frame.
        """
        n = self.surfels.count
        st = self.state
        st.total_contrib.zero_()
        st.total_depth_win.zero_()
        st.total_hidden.zero_()
        self._window_iterations = 0
        if n == 0 or self.iterations == 0:
            if beside is not None:
                beside()
            return {}
        window = self.keyframes.window
        K, T = window.cameras[window.newest()]
        keys = self.raster.tile_keys_needed(self.surfels, K, T)  # (over every tile: no sample is set yet)
        self.raster.sample_tiles(self._tiles_per_iteration())
        # (a sample of tiles holds about its share of the keys)
        self._key_capacity = max(self._key_capacity, int(2 * keys * self.raster.sampled_share))
        self.raster.use_fixed_keys(self._key_capacity)
        if self.coarse is not None:
            keys = self.coarse.raster.tile_keys_needed(self.surfels, self.coarse.intrinsics(K), T)
            self._coarse_key_capacity = max(self._coarse_key_capacity, 2 * keys)
            self.coarse.raster.use_fixed_keys(self._coarse_key_capacity)
        graphs = {}
        self._loss.zero_()
        # With memory budgets, regions beyond offload.keep_radius of the camera may be off the device, and a
        # view that saw them would be fitted without them: past frames count only from near the camera, so
        # that what they see is on the device about as far out as in the window's views.
        near = None if self.offload is None else (T[:3, 3], self.offload.keep_radius * PAST_FRAME_REACH)
        picks = self.keyframes.choose(self.iterations, self._rng, near)
        self._window_iterations = sum(ring is window for ring, _ in picks)  # what the pruning counts saw
        tiles = None
        if self.raster.sampled_share < 1.0:
            sample = self.raster.tile_list.shape[0]
            tiles = [self._rng.choice(self.raster.num_tiles, sample, replace=False) for _ in picks]
        self.raster.stage_passes(np.stack([camera_values(*ring.cameras[slot]) for ring, slot in picks]), tiles)
        coarse = np.zeros(len(picks), bool)
        if self.coarse is not None:
            coarse = self._rng.random(len(picks)) < self.cfg.coarse_share
            self.coarse.raster.stage_passes(np.stack([
                camera_values(self.coarse.intrinsics(ring.cameras[slot][0]), ring.cameras[slot][1])
                for ring, slot in picks]))
        for i, (ring, slot) in enumerate(picks):
            self.keyframes.load(ring, slot, self._target_rgb, self._target_depth)
            (self.coarse.raster if coarse[i] else self.raster).use_staged_pass(i)
            kind = (ring is self.keyframes.past, bool(coarse[i]))
            if not self.use_graphs:
                self._iteration(*kind)
                continue
            if kind not in graphs:
                graphs[kind] = self._capture(lambda: self._iteration(*kind))
            wp.capture_launch(graphs[kind])
        if beside is not None:
            beside()
        if self.raster.overflow_count() > 0:
            self._key_capacity *= 2
        self.raster.use_sized_keys()
        if self.coarse is not None:
            if self.coarse.raster.overflow_count() > 0:
                self._coarse_key_capacity *= 2
            self.coarse.raster.use_sized_keys()
        sampled = self.raster.sampled_share < 1.0
        self.raster.sample_tiles(None)
        if sampled or coarse.any():
            self._count_window_views()
        terms = self._loss.numpy()
        return dict(zip(("color", "depth", "plane", "normal", "sparse"), (float(t) for t in terms)))

    def _count_window_views(self):
        """The pruning counts from a whole render of each window frame. Iterations over a sample of tiles cannot
        give them: a surfel whose footprint straddles the sample could show its faint edge there and win its
        depth outside, and would be pruned as a surfel that never gives depth."""
        st, window = self.state, self.keyframes.window
        for total in (st.total_contrib, st.total_depth_win, st.total_hidden):
            total.zero_()
        slots = window.filled()
        for slot in slots:
            K, T = window.cameras[slot]
            out = self.raster.forward(self.surfels, K, T, target_depth=window.depth[slot])
            self._accumulate_counts(out)
        self._window_iterations = len(slots)

    def _accumulate_counts(self, out):
        st, n = self.state, self.surfels.count
        wp.launch(mapping_kernels.accumulate_counts, dim=n, device=self.device, inputs=[
            n, out.contrib_count, out.depth_win_count, out.hidden_count, st.total_contrib, st.total_depth_win,
            st.total_hidden])

    def _tiles_per_iteration(self) -> int | None:
        """Tiles each iteration renders under mapping.pixels_per_iteration (None: all of them)."""
        budget = self.cfg.pixels_per_iteration
        if budget is None or budget >= self.width * self.height:  # (not the tiles' pixels: edge tiles overhang)
            return None
        return max(1, -(-budget // self.raster.tile**2))

    def _capture(self, body):
        with wp.ScopedCapture(device=self.device) as capture:
            body()
        return capture.graph

    def _iteration(self, past: bool = False, coarse: bool = False):
        """One optimisation step against the camera and target images already in place, at full resolution or
        with `coarse` on the block means of the targets (warpgs.mapping.coarse_fit). past (a past frame):
        every parameter but the positions takes the step, and the view does not count for pruning: the
        window's views place and keep surfels, as in the paper's mapping, and surfels out of their view do
        not move (a surfel that moves is re-meshed; moving them there grew the mesh store's rebuilt region by
        35-70 % for a smaller gain: room 30 frames, held-out PSNR 28.8 dB, this 29.2 dB, colours alone 27.9)."""
        n = self.surfels.count
        s, st, cfg = self.surfels, self.state, self.cfg
        loss = self._past_loss if past else self._loss  # the terms reported are a window frame's
        loss.zero_()
        raster, rgb, depth, grad_color, grad_depth = (self.raster, self._target_rgb, self._target_depth,
                                                      self._grad_color, self._grad_depth)
        if coarse:
            c = self.coarse
            c.load_targets(rgb, depth)
            raster, rgb, depth = c.raster, c.target_rgb, c.target_depth
            grad_color, grad_depth = c.grad_color, c.grad_depth
        sampled = raster.sampled_share < 1.0
        # (then, and after coarse iterations, the pruning counts come from whole renders after the iterations)
        counting = not (sampled or coarse)
        out = raster.forward(s, with_counts=counting, target_depth=depth)
        pixels, pass_inputs = raster.pixel_pass()
        # the image terms are means over the whole image, estimated from the tiles rendered
        inv_pixels = 1.0 / (raster.width * raster.height * raster.sampled_share)
        wp.launch(losses_kernels.image_loss_grad, dim=pixels, device=self.device, inputs=[
            *pass_inputs, out.color, out.depth, rgb, depth, cfg.lambda_color,
            cfg.lambda_depth, inv_pixels, loss, grad_color, grad_depth])
        raster.backward(out, self.grads, grad_color=grad_color, grad_depth=grad_depth)
        wp.launch(losses_kernels.surfel_loss_grad, dim=n, device=self.device, inputs=[
            n, s.means, s.rotations, s.opacity_logits, s.flags, FROZEN, st.anchor_points, st.anchor_normals,
            cfg.lambda_plane, cfg.lambda_normal, cfg.lambda_sparse, 1.0 / n, loss,
            self.grads.means, self.grads.rotations, self.grads.opacity_logits])
        if past:
            self.optimizer.step(keep=("means",), skip_unseen=sampled)
            return
        self.optimizer.step(skip_unseen=sampled)
        if counting:
            self._accumulate_counts(out)

    def _prune(self) -> int:
        """Among the surfels being optimised (frozen ones stay), drop opaque surfels that were in view in this
        frame's iterations on window frames but never gave the depth, and transparent ones that barely
        contributed there.

        Except opaque surfels that showed through behind a correct depth (one that agrees with the sensor):
        they are a surface hidden by a nearer one in these views, the only record of what other views saw,
        and dropping them erodes the map as the camera moves on. One behind a wrong depth stays prunable, or
        a view that the map gets wrong would keep adding surfels behind the error. And except opaque surfels
        with no other opaque surfel that stays within half the surfel spacing: views that see a surface at a
        grazing angle, one pixel spanning several surfels, give its depth to one of them only, yet the mesh
        needs them all (surfel centres are its vertices), while a copy of a surfel beside it still goes."""
        n = self.surfels.count
        if n == 0 or self._window_iterations == 0:
            return 0
        s, st, dev, scratch = self.surfels, self.state, self.device, self._scratch
        mark, keep, drop = (scratch.get(name, n, wp.int32) for name in ("prune_mark", "prune_keep", "prune_drop"))
        wp.launch(mapping_kernels.prune_marks, n, device=dev, inputs=[
            st.total_contrib, st.total_depth_win, st.total_hidden, s.flags, s.opacity_logits,
            self._window_iterations, FROZEN, TRANSPARENT, MIN_TRANSPARENT_OPACITY, mark])
        radius = 0.5 * self.surfel_spacing  # one neighbour is enough: cells of the radius, searched at once
        self._prune_grid.build(s.means[:n], radius)
        wp.launch(mapping_kernels.prune_kept, n, device=dev, inputs=[
            self._prune_grid.grid.id, s.means, s.flags, mark, TRANSPARENT, radius, keep, drop])
        index, dropped = scratch.flagged([keep, drop], "prune")
        if dropped.shape[0] == 0:
            return 0
        dropped_uids = scratch.get("prune_uids", dropped.shape[0], wp.int32)
        wp.launch(splat_kernels.gather, dropped.shape[0], device=dev, inputs=[st.uid, dropped, dropped_uids])
        self._released_uids = np.concatenate([self._released_uids, scratch.read(dropped_uids)])
        kept = index.shape[0]
        s.keep(index, kept)
        self.optimizer.state.compact(index, kept)
        st.compact(index, kept)
        return n - kept

    def _update_residuals(self, frame: Frame, points: OrientedPoints, slot: int):
        """Eq. 8's depth residual from this frame; a pixel's plane counts for surfels whose normal agrees with
        its own as the triangulation's neighbours must (meshing.normal_consistency)."""
        n = self.surfels.count
        if n == 0:
            return
        K, T = frame.K, frame.T_wc
        R_cw = T[:3, :3].T
        t_cw = -R_cw @ T[:3, 3]
        wp.launch(mapping_kernels.geometric_residual, dim=self.surfels.capacity, device=self.device, inputs=[
            n, self.surfels.means, self.surfels.rotations, self.keyframes.window.depth2d[slot], points.pixel_points,
            points.pixel_normals, points.pixel_valid, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
            float(K[1, 2]), wp.mat33(R_cw.astype(np.float32)), wp.vec3(t_cw.astype(np.float32)),
            RESIDUAL_WINDOW, self.cfg.add_depth_threshold, float(self.normal_consistency), RESIDUAL_MIN_FACING,
            float(self.residual_clamp), float(self.tau_depth_exponent),
            self.state.geo_residual, self.state.geo_residual_count])

    def _freeze(self) -> int:
        """Freeze every region whose opaque surfels were observed n_obs times (median) and whose mean
        per-pixel loss is below eps_gs: its opaque surfels observed n_obs times themselves leave the
        optimisation. The others, and surfels added later, freeze once observed as often; transparent ones
        never do. Returns the number of regions frozen for the first time; `live_regions` becomes the regions
        still holding an opaque surfel that is optimised."""
        n = self.surfels.count
        if n == 0:
            self.live_regions = set()
            return 0
        s, st, dev, cfg, scratch = self.surfels, self.state, self.device, self.cfg, self._scratch
        # the surfels sorted by region (stable: by index within one), the regions numbered in key order
        keys = scratch.get("region_keys", 2 * n, wp.int64)  # (the sort's room)
        order = scratch.get("region_order", 2 * n, wp.int32)
        wp.launch(mapping_kernels.region_keys, n, device=dev, inputs=[s.means, float(self.region_size), keys, order])
        wp.utils.radix_sort_pairs(keys, order, n)
        starts, scan = (scratch.get(name, n, wp.int32) for name in ("region_starts", "region_scan"))
        wp.launch(mapping_kernels.region_starts, n, device=dev, inputs=[keys, starts])
        wp.utils.array_scan(starts, scan, inclusive=True)
        regions = int(scratch.read(scan[n - 1:])[0])
        first = scratch.get("region_first", regions, wp.int32)
        region_key = scratch.get("region_key", regions, wp.int64)
        wp.launch(mapping_kernels.region_first, n, device=dev, inputs=[keys, starts, scan, first, region_key])
        # the median, not the mean: surfels just added to fill a hole must not hold a well-seen region back
        # (counts clipped at twice n_obs decide it the same way: a middle pair (a, b) with a < n_obs reaches
        # it only if b >= 2 n_obs - a, which the clipping keeps)
        histogram = scratch.get("region_histogram", (regions, 2 * cfg.n_obs + 1), wp.int32)
        histogram.zero_()
        wp.launch(mapping_kernels.region_histogram, n, device=dev, inputs=[
            scan, order, s.flags, st.observations, TRANSPARENT, histogram])
        ready = scratch.get("region_ready", regions, wp.int32)
        wp.launch(mapping_kernels.region_ready, regions, device=dev, inputs=[
            first, n, order, st.loss_sum, st.loss_hits, histogram, cfg.n_obs, float(cfg.eps_gs), ready])
        # only the region's well-observed opaque surfels: one just added to fill a hole must stay prunable, and
        # transparent ones (view-dependent colour, never the front surface) stay prunable for good, or each
        # revisit's would freeze in turn and a long scan of the same place would grow without bound
        frozen_count = scratch.get("frozen_count", 1, wp.int32)
        frozen_count.zero_()
        live = scratch.get("region_live", regions, wp.int32)
        live.zero_()
        wp.launch(mapping_kernels.freeze_ready, n, device=dev, inputs=[
            scan, order, ready, st.observations, cfg.n_obs, FROZEN, TRANSPARENT, s.flags, frozen_count, live])
        keys = scratch.read(region_key)
        self.live_regions = {tuple(k) for k in unpack_cells(keys[scratch.read(live).astype(bool)]).tolist()}
        if int(scratch.read(frozen_count)[0]) == 0:
            return 0
        ready_keys = keys[scratch.read(ready).astype(bool)]
        newly = {tuple(k) for k in unpack_cells(ready_keys).tolist()} - self.frozen_regions
        self.frozen_regions |= newly
        return len(newly)

    # ---- checkpoints ------------------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, np.ndarray]:
        """Everything a resumed run needs to continue exactly as this one would: parameters, gradients, Adam
        moments and per-surfel state (whole capacity, so slot contents match), the keyframes (window and past
        frames), the keyframe-choice RNG, frozen regions, the surfel ids free to give out and the surfels moved
        off the device (warpgs.mapping.offload). Flat dict of NumPy arrays (see checkpoint.py)."""
        import json

        s = self.surfels
        out = {"count": np.array(s.count), "capacity": np.array(s.capacity), "next_uid": np.array(self.next_uid),
               "free_uids": self._free_uids.copy(), "released_uids": self._released_uids.copy(),
               "size": np.array([self.width, self.height]),
               "rng": np.array(json.dumps(self._rng.bit_generator.state)),
               "frozen_regions": np.array(sorted(self.frozen_regions), np.int64).reshape(-1, 3),
               **self.keyframes.state_dict()}
        for name in ("means", "rotations", "log_scales", "opacity_logits", "colors", "flags"):
            out[f"surfels/{name}"] = getattr(s, name).numpy()
        for name in ("means", "rotations", "log_scales", "opacity_logits", "colors"):
            out[f"grads/{name}"] = getattr(self.grads, name).numpy()
        for prefix, arrays in (("adam", self.optimizer.state), ("state", self.state)):
            for name in arrays.specs:
                out[f"{prefix}/{name}"] = getattr(arrays, name).numpy()
        if self.offload is not None:
            out.update(nest("offload", self.offload.state_dict()))
        return out

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        """Restore what `state_dict` returned (same frame size, window and past-frame pool; DataError otherwise)."""
        import json

        from ..errors import DataError

        if tuple(int(v) for v in d["size"]) != (self.width, self.height):
            raise DataError(f"checkpoint is for {tuple(d['size'])} frames, this mapper for {self.width}x{self.height}")
        self.keyframes.load_state_dict(d)
        def put(dest: wp.array, values: np.ndarray):  # the saved slots; a larger capacity keeps zeros past them
            dest.zero_()
            wp.copy(dest, wp.array(values, dtype=dest.dtype, device=self.device), count=len(values))

        s = self.surfels
        s.count = 0
        s.reserve(int(d["capacity"]))
        for name in ("means", "rotations", "log_scales", "opacity_logits", "colors", "flags"):
            put(getattr(s, name), d[f"surfels/{name}"])
        s.count = int(d["count"])
        self._sync_capacity()
        for name in ("means", "rotations", "log_scales", "opacity_logits", "colors"):
            put(getattr(self.grads, name), d[f"grads/{name}"])
        for prefix, arrays in (("adam", self.optimizer.state), ("state", self.state)):
            for name in arrays.specs:
                put(getattr(arrays, name), d[f"{prefix}/{name}"])
        self.next_uid = int(d["next_uid"])
        offload = section(d, "offload")
        if self.offload is not None and offload:
            self.offload.load_state_dict(offload)
        self._free_uids = np.asarray(d["free_uids"], np.int32).copy()
        self._released_uids = np.asarray(d["released_uids"], np.int32).copy()
        self._rng.bit_generator.state = json.loads(str(d["rng"]))
        self.frozen_regions = {tuple(int(v) for v in r) for r in d["frozen_regions"]}
