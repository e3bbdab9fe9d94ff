"""Online mapping, one frame at a time (paper §3.2-3.3 and the freezing of §3.4).

    render the map from the new pose -> count observations -> add opaque / transparent surfels where it
    disagrees with the frame -> optimise over the keyframes (one random frame per iteration, of the window
    or now and then of the past frames: render, losses, backward, Adam) -> prune -> freeze converged regions
    -> residuals for eq. 8.

All per-pixel and per-surfel work runs in Warp kernels on the map's device. The host reads a few numbers
per frame (how many surfels to add, what to prune, which regions froze), never inside the iteration loop.

`Mapper` holds the map and its state and runs the step; each job of the step is a module of its own, whose
class Mapper takes its methods from: additions (SurfelAdditions), fitting (MapFitting, the optimisation),
pruning (Pruning), freezing (Freezing) and residuals (GeometricResiduals, eq. 8).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import warp as wp

from ..config import Config
from ..io.checkpoint import nest, section
from ..kernels import losses as losses_kernels
from ..points.knn import NeighbourGrid
from ..points.pointcloud import OrientedPoints
from ..scratch import ScratchBuffers
from ..sources.frame import Frame
from .additions import SurfelAdditions
from .coarse_fit import CoarseFit, coarse_factor
from .fitting import LOSS_TERMS, MapFitting
from .freezing import Freezing
from .keyframes import Keyframes
from .optimizer import SurfelAdam
from .per_surfel import PerSurfelArrays
from .pruning import Pruning
from .residuals import RESIDUAL_CLAMP, GeometricResiduals
from .splat import Rasterizer
from .structure import StructureTerm
from .surfels import PARAMETERS, SurfelGrads, Surfels

__all__ = ["Mapper", "FrameStats"]


@dataclass
class FrameStats:
    """What one mapping step did. loss: the loss terms of the last iteration on a window frame. iterations: those
    run (fewer than mapping.iterations where the frame's loss converged, mapping.converge_tol)."""

    added_opaque: int
    added_transparent: int
    pruned: int
    frozen: int
    loss: dict[str, float]
    iterations: int



def _offload_for(config: Config):
    """The memory manager for the budgets of config.memory, or None when there are none."""
    mem = config.memory
    if mem.device_budget_mb is None and mem.host_budget_mb is None:
        return None
    from .offload import SurfelOffload

    spill = mem.spill_folder or str(config.output_folder() / "spill")
    return SurfelOffload(device_budget_mb=mem.device_budget_mb, host_budget_mb=mem.host_budget_mb,
                         spill_folder=spill, keep_radius=mem.keep_radius, region_size=config.meshing.chunk_size)


class Mapper(SurfelAdditions, MapFitting, Pruning, Freezing, GeometricResiduals):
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
        self.color_spacing = config.resolved_color_spacing()
        self._prune_grid = NeighbourGrid(self.device)
        self._scratch = ScratchBuffers(self.device)  # per-frame arrays of pruning and freezing
        self.surfels = Surfels(capacity, device=self.device)
        self.grads = SurfelGrads(self.surfels)
        self.max_scale = config.resolved_max_scale()
        view_dependent = self.cfg.sh_degree == 1
        # Colours stay reflectances in [0, 1]: unbounded, overlapping surfels fit the window's views with colours
        # far outside it that cancel in the blend there and show as speckle from any other view.
        self.optimizer = SurfelAdam(self.surfels, self.grads,
                                    bounds={"log_scales": (-float("inf"), float(np.log(self.max_scale))),
                                            "colors": (0.0, 1.0)}, parts=config.cpu_threads,
                                    fixed=() if view_dependent else ("sh_rest",))
        # a surfel within the relative depth that triggers an addition lies on the surface that gave the depth
        raster_options = dict(lowpass=self.cfg.lowpass_px, same_surface=self.cfg.add_depth_threshold,
                              parts=config.cpu_threads, view_dependent=view_dependent)
        self.raster = Rasterizer(self.device, width, height, **raster_options)
        factor = coarse_factor(width, height, self.cfg.pixels_per_iteration)
        self.coarse = None if factor == 1 or self.cfg.coarse_share == 0 else CoarseFit(
            self.device, width, height, factor, **raster_options)
        # the structural term where iterations render a whole image: the coarse grid's, or the frame's when
        # the frame is within the pixel budget (tile samples are not images a window can slide over)
        whole = self.coarse.raster if self.coarse is not None else self.raster if factor == 1 else None
        self.structure_terms = {} if whole is None or self.cfg.lambda_ssim == 0 else {
            whole: StructureTerm(self.device, whole.width, whole.height, self.cfg.lambda_ssim)}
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
        self._loss = wp.zeros(len(LOSS_TERMS), dtype=float, device=self.device)
        self._past_loss = wp.zeros(len(LOSS_TERMS), dtype=float, device=self.device)
        self._loss_stripes = wp.zeros((losses_kernels.LOSS_STRIPES, len(LOSS_TERMS)), dtype=float,
                                      device=self.device)
        self._target_rgb = wp.zeros(n, dtype=wp.vec3, device=self.device)
        self._target_depth = wp.zeros(n, dtype=float, device=self.device)
        self._key_capacity = 0
        self._coarse_key_capacity = 0
        self._window_iterations = 0  # of the last frame's iterations, those on window frames
        self.iterations_run = 0  # the last frame's iterations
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
        iterations are queued, before the first read-back of their results; with mapping.converge_tol after the
        first block of them, which is all it overlaps), so that host work and work on another stream overlap the
        optimisation (the reconstructor's mesh update of the frame before)."""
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
        return FrameStats(added_opaque, added_transparent, pruned, frozen, loss, self.iterations_run)

    def frame_images(self) -> tuple[wp.array, wp.array]:
        """The device colour (vec3, [0, 1]) and depth (metres, 0 = none) of the frame mapped last, flat H*W."""
        return self.keyframes.window.rgb[self._latest_slot], self.keyframes.window.depth[self._latest_slot]

    def _sync_capacity(self):
        self.optimizer.sync_capacity()
        self.state.match(self.surfels.capacity, self.surfels.count)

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
        for name in (*PARAMETERS, "flags"):
            out[f"surfels/{name}"] = getattr(s, name).numpy()
        for name in PARAMETERS:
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
        def put(dest: wp.array, key: str):  # the saved slots; a larger capacity keeps zeros past them
            dest.zero_()
            # a checkpoint from before view-dependent colours, or of a map with sh_degree 0, has no coefficients
            # or no moments of them: its colours are view-independent, and Adam starts them afresh
            if key in d or "sh_rest" not in key:
                values = d[key]
                wp.copy(dest, wp.array(values, dtype=dest.dtype, device=self.device), count=len(values))

        s = self.surfels
        s.count = 0
        s.reserve(int(d["capacity"]))
        for name in (*PARAMETERS, "flags"):
            put(getattr(s, name), f"surfels/{name}")
        s.count = int(d["count"])
        self._sync_capacity()
        for name in PARAMETERS:
            put(getattr(self.grads, name), f"grads/{name}")
        for prefix, arrays in (("adam", self.optimizer.state), ("state", self.state)):
            for name in arrays.specs:
                put(getattr(arrays, name), f"{prefix}/{name}")
        self.next_uid = int(d["next_uid"])
        offload = section(d, "offload")
        if self.offload is not None and offload:
            self.offload.load_state_dict(offload)
        self._free_uids = np.asarray(d["free_uids"], np.int32).copy()
        self._released_uids = np.asarray(d["released_uids"], np.int32).copy()
        self._rng.bit_generator.state = json.loads(str(d["rng"]))
        self.frozen_regions = {tuple(int(v) for v in r) for r in d["frozen_regions"]}
