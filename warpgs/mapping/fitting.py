"""The optimisation of the map (paper §3.3): iterations over the keyframes, each rendering one frame, its loss
terms and their gradients, the rasterizer's backward pass and an Adam step, replayed as graphs."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import warp as wp

from ..kernels import losses as losses_kernels
from .splat import raster_camera
from .surfels import FROZEN

__all__ = ["MapFitting", "PAST_FRAME_REACH", "LOSS_TERMS"]

LOSS_TERMS = ("color", "depth", "plane", "normal", "sparse", "ssim")
"""The slots of the loss buffers (kernels/losses.py LOSS_*, kernels/structure.py LOSS_SSIM)."""

FRAME_TERMS = [LOSS_TERMS.index(term) for term in ("color", "depth", "ssim")]
"""The slots of the frame's own loss, its image terms, whose convergence mapping.converge_tol watches (the surfel
terms are the map's, and the sparse one falls without end as opacities saturate)."""

KEY_HEADROOM = 1.25
"""Where a frame's iterations needed more tile keys than the fixed capacity held, the next frame's holds this
times the most they needed (their tile samples and cameras vary from frame to frame)."""

PAST_FRAME_REACH = 0.25
"""With memory budgets, past frames count only where their camera lies within this share of the offload's
keep_radius of the newest camera (see MapFitting._optimise)."""


class MapFitting:
    """The Mapper's optimisation loop: its rasterizers (full-resolution and coarse), keyframes, optimizer and
    the target, gradient and loss buffers of one iteration, and the structural term of each rasterizer whose
    iterations render the whole image (`structure_terms`)."""

    def _optimise(self, beside: Callable[[], None] | None = None) -> dict[str, float]:
        """`iterations` steps, each on one random keyframe (warpgs.mapping.keyframes); returns the loss terms of the
        last step on a window frame. `beside` runs once, while the device works through the queued steps.

        One iteration (render, losses, backward, Adam) is captured once per frame as a graph (one for window
        frames, one for past frames) and replayed: between replays the host only writes the chosen frame's
        camera and copies its images into the target buffers (device copies: the cameras and tile samples of all
        the iterations are uploaded before the first), so there is no host sync inside the loop (with
        mapping.converge_tol, one per block: the newest frame's loss) and one launch per iteration. The tile-key
        buffer has a fixed capacity for that (twice what the newest frame needs); if an iteration needed more,
        keys were dropped there and the next frame's capacity holds a quarter more than it needed
        (KEY_HEADROOM).
        On the CPU with passes in parts (warpgs.cpu_parts) nothing is captured and each pass sizes its keys.
        """
        n = self.surfels.count
        st = self.state
        st.total_contrib.zero_()
        st.total_depth_win.zero_()
        st.total_hidden.zero_()
        self._window_iterations = self.iterations_run = 0
        if n == 0 or self.iterations == 0:
            if beside is not None:
                beside()
            return {}
        window = self.keyframes.window
        K, T = window.cameras[window.newest()]
        # a pass in parts launches from threads of its own, which a graph would replay one after the other
        captures = self.use_graphs and self.raster.parts.count == 1
        if captures:
            self._fix_key_capacities(K, T)
        else:  # each pass sizes its keys: a host sync, which costs nothing without a graph on the CPU
            self.raster.sample_tiles(self._tiles_per_iteration())
        graphs = {}
        self._loss.zero_()
        # With memory budgets, regions beyond offload.keep_radius of the camera may be off the device, and a
        # view that saw them would be fitted without them: past frames count only from near the camera, so
        # that what they see is on the device about as far out as in the window's views.
        near = None if self.offload is None else (T[:3, 3], self.offload.keep_radius * PAST_FRAME_REACH)
        picks = self.keyframes.choose(self.iterations, self._rng, near)
        every = self.cfg.converge_every if self.cfg.converge_tol > 0 else 0
        checks = list(range(every - 1, len(picks), every)) if every else []
        for i in checks:  # each block of iterations ends on the newest frame
            picks[i] = (window, window.newest())
        converged = _Convergence(self.cfg.converge_tol)
        read_back = set(checks) - {len(picks) - 1}  # (after the last iteration there is nothing left to end)
        tiles = None
        if self.raster.sampled_share < 1.0:
            sample = self.raster.tile_list.shape[0]
            tiles = [self._rng.choice(self.raster.num_tiles, sample, replace=False) for _ in picks]
        coarse = np.zeros(len(picks), bool)
        if self.coarse is not None:
            coarse = self._rng.random(len(picks)) < self.cfg.coarse_share
            offsets = self.coarse.draw_offsets(self._rng, len(picks))
        # the checks' losses are compared with each other, so each check fits the same pixels: the coarse grid
        # (the whole image, the structural term with it) at one offset where there is one, else the same tiles
        for i in checks:
            if tiles is not None:
                tiles[i] = tiles[checks[0]]
            if self.coarse is not None:
                coarse[i], offsets[i] = True, offsets[checks[0]]
        self.raster.stage_passes([raster_camera(*ring.cameras[slot]) for ring, slot in picks], tiles)
        if self.coarse is not None:
            self.coarse.raster.stage_passes([
                raster_camera(self.coarse.intrinsics(ring.cameras[slot][0], offset), ring.cameras[slot][1])
                for (ring, slot), offset in zip(picks, offsets)])
            self.coarse.stage_offsets(offsets)
        for i, (ring, slot) in enumerate(picks):
            self.keyframes.load(ring, slot, self._target_rgb, self._target_depth)
            (self.coarse.raster if coarse[i] else self.raster).use_staged_pass(i)
            if coarse[i]:
                self.coarse.use_staged_offset(i)
            kind = (ring is self.keyframes.past, bool(coarse[i]))
            if not captures:
                self._iteration(*kind)
            else:
                if kind not in graphs:
                    graphs[kind] = self._capture(lambda: self._iteration(*kind))
                wp.capture_launch(graphs[kind])
            if i in read_back:
                if beside is not None:  # while the device works through the first block
                    beside()
                    beside = None
                if converged(float(self._loss.numpy()[FRAME_TERMS].sum())):
                    picks = picks[: i + 1]
                    break
        self.iterations_run = len(picks)
        self._window_iterations = sum(ring is window for ring, _ in picks)  # what the pruning counts saw
        if beside is not None:
            beside()
        self._key_capacity = _capacity_after(self._key_capacity, self.raster.keys_wanted())
        self.raster.use_sized_keys()
        if self.coarse is not None:
            self._coarse_key_capacity = _capacity_after(self._coarse_key_capacity, self.coarse.raster.keys_wanted())
            self.coarse.raster.use_sized_keys()
        sampled = self.raster.sampled_share < 1.0
        self.raster.sample_tiles(None)
        if sampled or coarse[: self.iterations_run].any():
            self._count_window_views()
        terms = self._loss.numpy()
        return dict(zip(LOSS_TERMS, (float(t) for t in terms)))

    def _fix_key_capacities(self, K, T):
        """Tile-key buffers of a fixed size for the frame's iterations, so that their passes can be captured:
        twice what the newest frame's camera needs (see _optimise), and the tile sample set."""
        keys = self.raster.tile_keys_needed(self.surfels, K, T)  # (over every tile: no sample is set yet)
        self.raster.sample_tiles(self._tiles_per_iteration())
        # (a sample of tiles holds about its share of the keys)
        self._key_capacity = max(self._key_capacity, int(2 * keys * self.raster.sampled_share))
        self.raster.use_fixed_keys(self._key_capacity)
        if self.coarse is not None:
            keys = self.coarse.raster.tile_keys_needed(self.surfels, self.coarse.intrinsics(K), T)
            self._coarse_key_capacity = max(self._coarse_key_capacity, 2 * keys)
            self.coarse.raster.use_fixed_keys(self._coarse_key_capacity)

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
        with `coarse` on a grid of every factor-th pixel of the targets (warpgs.mapping.coarse_fit). past (a past
        frame): every parameter but the positions takes the step, and the view does not count for pruning: the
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
        structure = self.structure_terms.get(raster)
        if structure is not None and not sampled:
            structure.add(out.color, rgb, loss, grad_color)
        raster.backward(out, self.grads, grad_color=grad_color, grad_depth=grad_depth)
        wp.launch(losses_kernels.surfel_loss_grad, dim=n, device=self.device, inputs=[
            n, s.means, s.rotations, s.opacity_logits, s.flags, FROZEN, st.anchor_points, st.anchor_normals,
            cfg.lambda_plane, cfg.lambda_normal, cfg.lambda_sparse, 1.0 / n, self._loss_stripes,
            self.grads.means, self.grads.rotations, self.grads.opacity_logits])
        wp.launch(losses_kernels.sum_loss_stripes, dim=len(LOSS_TERMS), device=self.device,
                  inputs=[self._loss_stripes, loss])
        if past:
            self.optimizer.step(keep=("means",), skip_unseen=sampled)
            return
        self.optimizer.step(skip_unseen=sampled)
        if counting:
            self._accumulate_counts(out)


def _capacity_after(capacity: int, wanted: int) -> int:
    """The tile-key capacity for the next frame, where this frame's passes at `capacity` needed at most `wanted`
    keys where they overflowed (0: none did): the need and a margin, as every captured iteration sorts the whole
    capacity (doubling it could hold up to four times what a frame needs)."""
    return capacity if wanted <= capacity else int(wanted * KEY_HEADROOM)


class _Convergence:
    """Whether a frame's optimisation has converged (mapping.converge_tol): called with the newest frame's loss at
    the end of each block of iterations, true once it fell by less than `tol` of itself over the last block."""

    def __init__(self, tol: float):
        self.tol, self.last = tol, None

    def __call__(self, loss: float) -> bool:
        last, self.last = self.last, loss
        return last is not None and last - loss < self.tol * last
