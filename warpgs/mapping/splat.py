"""Host side of the differentiable surfel rasterizer: owns the buffers and orders the launches.

    raster = Rasterizer(device, width, height)
    out = raster.forward(surfels, K, T_wc, background=(0, 0, 0))
    raster.backward(out, grads, grad_color=..., grad_depth=..., grad_alpha=None)

Images are flat row-major wp.arrays of length H*W (pixel (x, y) at y * W + x; `.numpy().reshape(H, W, ...)`):
  color   vec3   RGB, composited over the background (eq. 2)
  alpha   float  accumulated opacity 1 - T
  depth   float  metres, z in the camera frame of the front opaque surfel's plane hit (eq. 3); 0 = none
  normal  vec3   world-frame unit normal of that surfel, oriented towards the camera; 0 where none
  front_id int32 index of that surfel, -1 where none
Per surfel (length = surfel capacity, first `count` live), filled when `with_counts=True`:
  contrib_count   pixels where the surfel's blending weight alpha * T was >= `count_weight`
  depth_win_count pixels where it gave the depth
  hidden_count    with a measured depth image (`target_depth`): pixels where it contributed (as above), could give
                  depth itself and lies more than `same_surface` (relative) behind a depth that agrees with the
                  measured one to within `same_surface`: a surface hidden by the true one, not a copy of it
See kernels/splat.py for the exact model (ray-plane hit, low-pass filter, cut-offs, opaque threshold, grazing
rule).

Host syncs: `forward` reads one int (the number of tile keys) to size the sort. With `max_keys=N` it never
syncs: keys beyond N are dropped, the sort runs over all N slots, and `keys_wanted()` (read lazily) tells the
most keys a pass needed since the capacity was set where that was more than N. In that mode `forward` +
`backward` are capture-safe (wp.ScopedCapture) as long as the surfel capacity and count stay the same between
capture and replay; write the camera for a replay with `set_camera(K, T_wc, background)` (an in-place copy into
the device camera buffer) before `wp.capture_launch`, or upload a series of replays' cameras and tiles at once
(`stage_passes`) and pick each with `use_staged_pass`, which queues device copies only, so the host never waits
for the device between replays.
On CUDA the radix sort takes scratch memory from the stream-ordered mempool (on by default), which capture allows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpgs.config import MappingConfig
from warpgs.cpu_parts import CpuParts
from warpgs.errors import DataError
from warpgs.kernels import splat as splat_kernels
from warpgs.kernels import splat_grad as splat_grad_kernels
from warpgs.mapping.surfels import FROZEN, TRANSPARENT, SurfelGrads, Surfels

__all__ = ["Rasterizer", "RenderOutputs", "raster_camera", "staged_sequence"]


def raster_camera(K, T_wc, background=(0.0, 0.0, 0.0)) -> splat_kernels.Camera:
    """The rasterizer's camera for intrinsics K (3x3, pixels), pose T_wc (4x4 camera-to-world, metres) and
    background RGB."""
    K = np.asarray(K, np.float64)
    T_wc = np.asarray(T_wc, np.float64)
    if K.shape != (3, 3) or T_wc.shape != (4, 4) or not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DataError(f"camera needs K 3x3 with positive focal lengths and T_wc 4x4, got {K.shape}, {T_wc.shape}")
    cam = splat_kernels.Camera()  # float32 fields: each value rounded once from float64
    cam.fx, cam.fy, cam.cx, cam.cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cam.r_cw = wp.mat33(T_wc[:3, :3].T)
    cam.centre = wp.vec3(T_wc[:3, 3])
    cam.background = wp.vec3(np.asarray(background, np.float64).reshape(3))
    return cam


def staged_sequence(buffer: wp.array | None, values, dtype, device) -> wp.array:
    """The sequence `values` in a device buffer of `dtype`, reusing `buffer` where it has the size (a series of
    passes per frame, uploaded at once)."""
    if buffer is None or buffer.shape[0] != len(values):
        return wp.array(values, dtype=dtype, device=device)
    buffer.assign(values)
    return buffer


@dataclass
class RenderOutputs:
    """Device images and per-surfel counts of one forward pass (buffers owned by the Rasterizer, reused)."""

    color: wp.array
    alpha: wp.array
    depth: wp.array
    normal: wp.array
    front_id: wp.array
    contrib_count: wp.array
    depth_win_count: wp.array
    hidden_count: wp.array
    width: int
    height: int
    surfels: Surfels

    def color_image(self) -> np.ndarray:
        return self.color.numpy().reshape(self.height, self.width, 3)

    def depth_image(self) -> np.ndarray:
        return self.depth.numpy().reshape(self.height, self.width)


class Rasterizer:
    """Tile-based surfel rasterizer for W x H images on one device.

    near: metres; surfels whose footprint reaches closer are culled. lowpass: sigma (pixels) of the screen-space
    low-pass filter, whose weight a surfel uses at a pixel where it is larger than the ray-plane one (0: off;
    default mapping.lowpass_px's, the model the map is fitted with). opaque_threshold: opacity from which a
    (non-transparent) surfel gives depth. grazing_cos: |cos| between ray and normal below which eq. 3 falls
    back to the centre depth. count_weight: blending weight from which a pixel counts as contributed to.
    same_surface: relative depth difference within which two depths are the same surface (hidden_count).
    max_keys: fixed tile-key capacity with no host sync (see the module docstring); None sizes it per frame.
    tile: edge of the square pixel tiles whose surfel lists each pixel walks (default: kernels.splat.TILE on CUDA
    devices, kernels.splat.CPU_TILE on the CPU; every tile size renders the same images).
    parts: on the CPU, the walks of a pass run in this many parts at once (warpgs.cpu_parts; default one
    per available core, at most 8). Images and counts are the same for any number; gradients to float rounding.
    view_dependent: the backward pass gives the colours' degree-1 coefficients (Surfels.sh_rest) their
    gradients too; renders always show them.
    """

    def __init__(self, device, width: int, height: int, *, near: float = 0.01,
                 lowpass: float = MappingConfig.lowpass_px, opaque_threshold: float = 0.5,
                 grazing_cos: float = 0.5, count_weight: float = 1.0 / 255.0, same_surface: float = 0.05,
                 max_keys: int | None = None, tile: int | None = None, parts: int | None = None,
                 view_dependent: bool = False):
        if width <= 0 or height <= 0:
            raise DataError(f"render size must be positive, got {width}x{height}")
        self.device = wp.get_device(device)
        self.width, self.height = int(width), int(height)
        if not lowpass >= 0.0:
            raise DataError(f"low-pass filter width must be >= 0 pixels, got {lowpass}")
        self.near, self.opaque_threshold, self.grazing_cos = float(near), float(opaque_threshold), float(grazing_cos)
        self.lowpass = float(lowpass)
        self.view_dependent = bool(view_dependent)
        self.count_weight, self.same_surface = float(count_weight), float(same_surface)
        if tile is None:
            tile = splat_kernels.CPU_TILE if self.device.is_cpu else splat_kernels.TILE
        self.use_tile(tile)
        self.parts = CpuParts(self.device, parts)
        self.fixed_keys = max_keys is not None
        n = self.width * self.height
        dev = self.device
        self.camera = wp.zeros(1, dtype=splat_kernels.Camera, device=dev)
        self._staged_cameras = None  # a series of passes' cameras (stage_passes)
        self.color = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.alpha = wp.zeros(n, dtype=float, device=dev)
        self.depth = wp.zeros(n, dtype=float, device=dev)
        self.normal = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.front_id = wp.zeros(n, dtype=wp.int32, device=dev)
        self.final_t = wp.zeros(n, dtype=float, device=dev)
        self.n_contrib = wp.zeros(n, dtype=wp.int32, device=dev)
        self.zero_alpha_grad = wp.zeros(n, dtype=float, device=dev)
        self.zero_color_grad = wp.zeros(n, dtype=wp.vec3, device=dev)
        self.no_depth = wp.zeros(0, dtype=float, device=dev)
        self.wanted = wp.zeros(1, dtype=wp.int32, device=dev)
        self.surfel_capacity = 0
        self.key_capacity = 0
        self.num_keys = 0
        self._grow_keys(max_keys if max_keys is not None else 1 << 16)

    # ---- buffers -------------------------------------------------------------------------------------------

    def use_tile(self, tile: int):
        """From the next forward on, walk tiles of tile x tile pixels (see the class docstring)."""
        if tile <= 0:
            raise DataError(f"tile size must be positive, got {tile}")
        self.tile = int(tile)
        # CUDA blocks of one tile each (of at least a warp): in Warp's default 256 threads, a coarse grid of 17k
        # pixels fills 68 blocks, half of an H100's 132 SMs
        self._block_dim = min(max(self.tile**2, 32), 1024)
        self.tiles_x = -(-self.width // self.tile)
        self.tiles_y = -(-self.height // self.tile)
        self.num_tiles = self.tiles_x * self.tiles_y
        # keys sort on the depth bits and just enough tile bits to hold the sentinel tile id num_tiles
        self._end_bit = 32 + int(self.num_tiles).bit_length()
        self._sentinel = self.num_tiles << 32
        self.tile_start = wp.zeros(self.num_tiles, dtype=wp.int32, device=self.device)
        self.tile_end = wp.zeros(self.num_tiles, dtype=wp.int32, device=self.device)
        # a pass renders the tiles of tile_list, those where tile_on is 1 (all of them, or a sample)
        self._all_tiles = wp.array(np.arange(self.num_tiles, dtype=np.int32), device=self.device)
        self._all_on = wp.ones(self.num_tiles, dtype=wp.int32, device=self.device)
        self.tile_list, self.tile_on = self._all_tiles, self._all_on
        self._sampled_tiles = None
        self._sampled_on = wp.zeros(self.num_tiles, dtype=wp.int32, device=self.device)
        self._staged_tiles = self._staged_on = None  # a series of passes' tiles (stage_passes)

    # ---- which tiles a pass renders ------------------------------------------------------------------------

    def sample_tiles(self, count: int | None):
        """From the next forward on, render `count` tiles (their ids written by `choose_tiles` before each pass:
        a fixed launch size, so passes stay capture-safe), or every tile with None or a count that reaches them
        all. Images hold the current pass only on its tiles (`pixel_pass`)."""
        if count is None or count >= self.num_tiles:
            self.tile_list, self.tile_on = self._all_tiles, self._all_on
            return
        if self._sampled_tiles is None or self._sampled_tiles.shape[0] != count:
            self._sampled_tiles = wp.zeros(count, dtype=wp.int32, device=self.device)
        self.tile_list, self.tile_on = self._sampled_tiles, self._sampled_on
        self.choose_tiles(np.arange(count))

    def choose_tiles(self, tile_ids: np.ndarray):
        """Write the ids of the tiles the next passes render (as many as `sample_tiles` set, all different) in
        place."""
        ids = np.asarray(tile_ids, np.int32)
        on = np.zeros(self.num_tiles, np.int32)
        on[ids] = 1
        self.tile_list.assign(ids)
        self.tile_on.assign(on)

    @property
    def sampled_share(self) -> float:
        """The share of the image's tiles a pass renders: a sum over its pixels divided by this estimates the
        sum over the whole image (each tile is in a uniform sample with this probability)."""
        return self.tile_list.shape[0] / self.num_tiles

    def pixel_pass(self) -> tuple[int, tuple]:
        """Launch size and leading inputs (width, height, tile, tiles_x, tile ids) of a per-pixel kernel over the
        tiles the passes render, for kernels that read `splat_kernels.listed_pixel`."""
        return (self.tile_list.shape[0] * self.tile**2,
                (self.width, self.height, self.tile, self.tiles_x, self.tile_list))

    def _grow_keys(self, capacity: int):
        self.key_capacity = int(capacity)
        self.keys = wp.zeros(2 * self.key_capacity, dtype=wp.int64, device=self.device)
        self.values = wp.zeros(2 * self.key_capacity, dtype=wp.int32, device=self.device)
        self.key_rect = wp.zeros(self.key_capacity, dtype=wp.vec4i, device=self.device)

    def _grow_surfels(self, capacity: int):
        if capacity == self.surfel_capacity:
            return
        dev = self.device
        self.surfel_capacity = capacity
        self.proj = wp.zeros(capacity, dtype=splat_kernels.Projected, device=dev)
        self.tile_rect = wp.zeros(capacity, dtype=wp.vec4i, device=dev)
        self.tile_count = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.pixel_rect = wp.zeros(capacity, dtype=wp.vec4i, device=dev)
        self.tile_offset = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.contrib_count = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.depth_win_count = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.hidden_count = wp.zeros(capacity, dtype=wp.int32, device=dev)
        self.grad_p = wp.zeros(capacity, dtype=wp.vec3, device=dev)
        self.grad_a = wp.zeros(capacity, dtype=wp.vec3, device=dev)
        self.grad_b = wp.zeros(capacity, dtype=wp.vec3, device=dev)
        self.grad_n = wp.zeros(capacity, dtype=wp.vec3, device=dev)
        self.grad_opacity = wp.zeros(capacity, dtype=float, device=dev)
        self.grad_rgb = wp.zeros(capacity, dtype=wp.vec3, device=dev)
        # each further part of a pass sums into buffers of its own (warpgs.cpu_parts)
        self._part_counts = [self._counts()] + [
            [wp.zeros(capacity, dtype=wp.int32, device=dev) for _ in range(3)] for _ in range(self.parts.count - 1)]
        self._part_grads = [self._grads()] + [
            [wp.zeros_like(g) for g in self._grads()] for _ in range(self.parts.count - 1)]

    def _counts(self) -> list[wp.array]:
        return [self.contrib_count, self.depth_win_count, self.hidden_count]

    def _grads(self) -> list[wp.array]:
        """The per-surfel sums of the backward walks: grad_p, grad_a, grad_b, grad_n (what surfel_param_grad
        turns into parameter gradients), grad_opacity, grad_rgb."""
        return [self.grad_p, self.grad_a, self.grad_b, self.grad_n, self.grad_opacity, self.grad_rgb]

    def _add_parts(self, sums: list[list[wp.array]], parts: int, n: int):
        """Add the per-surfel sums of parts 1.. of a pass into part 0's (the rasterizer's own buffers)."""
        for part in sums[1:parts]:
            for mine, total in zip(part, sums[0]):
                wp.launch(splat_kernels.add_into, dim=n, device=self.device, inputs=[mine, total])

    def use_fixed_keys(self, capacity: int):
        """From now on sort a fixed `capacity` of tile keys: no host sync, so forward + backward can be
        captured in a graph (keys past the capacity are dropped, see keys_wanted)."""
        # rounded up to a sixteenth of its power of two: few reallocations, and every iteration sorts the whole
        # capacity, so at most 1/8 more keys than asked for (a power of two would sort up to twice as many)
        step = 1 << max(int(capacity).bit_length() - 4, 0)
        capacity = max(-(-int(capacity) // step) * step, 1)
        if capacity != self.key_capacity:
            self._grow_keys(capacity)
        self.fixed_keys = True
        self.wanted.zero_()

    def use_sized_keys(self):
        """From now on size the key buffer to each frame (one host sync per forward)."""
        self.fixed_keys = False

    def keys_wanted(self) -> int:
        """The most tile keys one pass needed since the fixed capacity was set, where that was more than it holds
        (so that the pass dropped some); 0 where every pass fitted. It spans the passes rather than the last one,
        as a graph's replays run many between two reads (host sync)."""
        return int(self.wanted.numpy()[0])

    # ---- camera --------------------------------------------------------------------------------------------

    def set_camera(self, K, T_wc, background=(0.0, 0.0, 0.0)):
        """Copy intrinsics K (3x3, pixels), pose T_wc (4x4 camera-to-world, metres) and background RGB into
        the device camera buffer in place."""
        self.camera.assign([raster_camera(K, T_wc, background)])

    def stage_passes(self, cameras: list[splat_kernels.Camera], tile_ids: np.ndarray | None = None):
        """Upload the cameras (of raster_camera) and, under a tile sample, the tile ids (rows of
        `sample_tiles`' count, each all different) of a series of passes at once, for `use_staged_pass`. The
        host can then queue the whole series without waiting for the device: an upload from pageable host
        memory first waits for the work queued before it, a copy between device buffers does not."""
        self._staged_cameras = staged_sequence(self._staged_cameras, list(cameras), splat_kernels.Camera, self.device)
        if tile_ids is None:
            return
        ids = np.asarray(tile_ids, np.int32)
        on = np.zeros((len(ids), self.num_tiles), np.int32)
        np.put_along_axis(on, ids, 1, axis=1)
        self._staged_tiles = staged_sequence(self._staged_tiles, ids.reshape(-1), wp.int32, self.device)
        self._staged_on = staged_sequence(self._staged_on, on.reshape(-1), wp.int32, self.device)

    def use_staged_pass(self, index: int):
        """Make pass `index` of the series `stage_passes` uploaded the next one: its camera, and its tiles under a
        tile sample (copies on the device, queued like the passes)."""
        wp.copy(self.camera, self._staged_cameras, src_offset=index, count=1)
        if self.tile_list is self._sampled_tiles:
            count = self.tile_list.shape[0]
            wp.copy(self.tile_list, self._staged_tiles, src_offset=index * count, count=count)
            wp.copy(self.tile_on, self._staged_on, src_offset=index * self.num_tiles, count=self.num_tiles)

    # ---- passes --------------------------------------------------------------------------------------------

    def forward(self, surfels: Surfels, K=None, T_wc=None, background=(0.0, 0.0, 0.0), *,
                with_counts: bool = True, target_depth: wp.array | None = None) -> RenderOutputs:
        """Render `surfels` from camera (K, T_wc); with K and T_wc None, the camera buffer is used as set.
        target_depth: the measured depth (flat H*W, metres, 0 = none) for hidden_count; without it that stays 0."""
        if target_depth is not None and target_depth.shape[0] != self.width * self.height:
            raise DataError(f"target depth has {target_depth.shape[0]} pixels, the image {self.width * self.height}")
        if surfels.device != self.device:
            raise DataError(f"surfels live on {surfels.device}, rasterizer on {self.device}")
        if K is not None or T_wc is not None:
            self.set_camera(K, T_wc, background)
        self._grow_surfels(surfels.capacity)
        dev, n = self.device, surfels.count
        if with_counts:
            self.contrib_count.zero_()
            self.depth_win_count.zero_()
            self.hidden_count.zero_()
        self.tile_start.zero_()
        self.tile_end.zero_()
        if n > 0:
            self._project(surfels)
            if self.fixed_keys:
                self.num_keys = self.key_capacity
                self.keys.fill_(self._sentinel)
            else:
                self.num_keys = int(self.tile_offset[n - 1 : n].numpy()[0])  # the one host sync
                if self.num_keys > self.key_capacity:
                    self._grow_keys(max(self.num_keys, self.key_capacity * 3 // 2))
            wp.launch(splat_kernels.emit_tile_keys, dim=n, device=dev, inputs=[
                self.tile_rect, self.tile_count, self.tile_offset, self.proj, self.tiles_x, self.tile_on,
                self.key_capacity,
                self.keys, self.values, self.wanted])
            if self.num_keys > 0:
                wp.utils.radix_sort_pairs(self.keys, self.values, self.num_keys, end_bit=self._end_bit)
                wp.launch(splat_kernels.tile_ranges_from_keys, dim=self.num_keys, device=dev,
                          inputs=[self.keys, self.num_keys, self.num_tiles, self.values, self.pixel_rect,
                                  self.tile_start, self.tile_end, self.key_rect])

        def walk(part: int, tiles: wp.array):
            counts = self._part_counts[part]
            if with_counts and part > 0:
                for c in counts:
                    c.zero_()
            self._launch_walk(splat_kernels.rasterize_tiles, tiles.shape[0] * self.tile**2, [
                self.camera, self.width, self.height, self.tile, self.tiles_x, tiles, self.tile_start,
                self.tile_end, self.values,
                self.key_rect, self.proj, surfels.rotations, self.lowpass, self.grazing_cos, self.opaque_threshold,
                self.count_weight, self.same_surface, int(with_counts),
                target_depth if target_depth is not None else self.no_depth,
                self.color, self.alpha, self.depth, self.normal, self.front_id, self.final_t, self.n_contrib,
                *counts])

        parts = self.parts.tiles(self.tile_list, walk)
        if with_counts:
            self._add_parts(self._part_counts, parts, n)
        return RenderOutputs(self.color, self.alpha, self.depth, self.normal, self.front_id, self.contrib_count,
                             self.depth_win_count, self.hidden_count, self.width, self.height, surfels)

    def _launch_walk(self, kernel, pixels: int, inputs: list):
        """A kernel that walks the listed tiles' surfel lists, a thread a pixel, in CUDA blocks of a tile each."""
        wp.launch(kernel, dim=pixels, device=self.device, block_dim=self._block_dim, inputs=inputs)

    def tile_keys_needed(self, surfels: Surfels, K, T_wc) -> int:
        """How many tile keys a forward from camera (K, T_wc) makes over the tiles it renders: the projection
        alone, and one host sync (what a fixed key capacity must hold, see `use_fixed_keys`)."""
        self.set_camera(K, T_wc)
        self._grow_surfels(surfels.capacity)
        n = surfels.count
        if n == 0:
            return 0
        self._project(surfels)
        return int(self.tile_offset[n - 1 : n].numpy()[0])

    def _project(self, surfels: Surfels):
        """Screen footprints of the surfels and, in tile_offset, the running count of their tile keys."""
        n = surfels.count
        wp.launch(splat_kernels.project_surfels, dim=n, device=self.device, inputs=[
            surfels.means, surfels.rotations, surfels.log_scales, surfels.opacity_logits, surfels.colors,
            surfels.sh_rest, surfels.flags, self.camera, self.width, self.height, self.tile, self.near, self.lowpass,
            self.opaque_threshold, TRANSPARENT, self.tiles_x, self.tile_on, self.proj, self.tile_rect, self.tile_count,
            self.pixel_rect])
        wp.utils.array_scan(self.tile_count[:n], self.tile_offset[:n], inclusive=True)

    def backward(self, outputs: RenderOutputs, grads: SurfelGrads, grad_color: wp.array | None = None,
                 grad_depth: wp.array | None = None, grad_alpha: wp.array | None = None):
        """Add dL/d(parameters) into `grads` given dL/d(color) (vec3 per pixel), dL/d(depth) (per pixel,
        per metre) and optionally dL/d(alpha), flat H*W arrays like the outputs. Must follow the forward
        that produced `outputs` with no other forward in between (it reuses its sorted lists). The normal map,
        front ids and counts carry no gradient; depth carries it only to the front surfel's mean and rotation.
        Frozen surfels receive nothing. Gradients add up: zero `grads` before a new iteration."""
        surfels = outputs.surfels
        dev, n = self.device, surfels.count
        if grads.capacity != surfels.capacity:
            raise DataError(f"gradient capacity {grads.capacity} does not match surfel capacity {surfels.capacity}")
        if n == 0:
            return

        def walk(part: int, tiles: wp.array):
            sums = self._part_grads[part]
            for g in sums:
                g.zero_()
            pixels = tiles.shape[0] * self.tile**2
            if grad_color is not None or grad_alpha is not None:
                self._launch_walk(splat_grad_kernels.rasterize_tiles_grad, pixels, [
                    self.camera, self.width, self.height, self.tile, self.tiles_x, tiles, self.tile_start,
                    self.values,
                    self.key_rect, self.proj, self.lowpass, self.final_t, self.n_contrib,
                    grad_color if grad_color is not None else self.zero_color_grad,
                    grad_alpha if grad_alpha is not None else self.zero_alpha_grad,
                    *sums])
            if grad_depth is not None:
                self._launch_walk(splat_grad_kernels.depth_grad, pixels, [
                    self.camera, self.width, self.height, self.tile, self.tiles_x, tiles, self.proj, self.front_id,
                    self.lowpass, self.grazing_cos, grad_depth, *sums[:4]])

        self._add_parts(self._part_grads, self.parts.tiles(self.tile_list, walk), n)
        wp.launch(splat_grad_kernels.surfel_param_grad, dim=n, device=dev, inputs=[
            surfels.means, surfels.rotations, surfels.log_scales, surfels.opacity_logits, surfels.flags, FROZEN,
            self.camera, *self._grads(), int(self.view_dependent),
            grads.means, grads.rotations, grads.log_scales, grads.opacity_logits, grads.colors, grads.sh_rest])
