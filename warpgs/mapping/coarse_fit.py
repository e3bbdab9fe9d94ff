"""Coarse iterations: fitting the map to every factor-th pixel of the frame along both axes, on a grid whose
offset each iteration draws anew.

Under a pixel budget (mapping.pixels_per_iteration) a full-resolution iteration renders a random share of the
image's tiles, and a surfel takes an Adam step only in the iterations whose tiles it touches: at 640x480 and
20,000 pixels, one in fifteen, so a frame's 50 iterations fit each surfel about three times and the map stays
underfitted (training views 28 dB, against 37 dB at 160x120 where the budget holds the whole image). A grid of
every factor-th pixel, for the smallest factor that brings the image within the budget, spreads the same
number of pixels over the whole frame: the iteration renders the frame at the grid's size and every surfel in
view takes its step. With the grid's offset drawn uniformly in [0, factor)^2 per iteration, every pixel is
sampled equally often, so the loss and its gradients estimate the full-resolution ones without bias, as the
tile samples do; block means in its place would fit the map to a blurred image (each surfel near a texture
edge to the mix of both sides), which the map then shows at full resolution.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..kernels import coarse_fit as coarse_fit_kernels
from ..kernels import splat as splat_kernels
from .splat import Rasterizer, staged_sequence

__all__ = ["CoarseFit", "coarse_factor", "coarse_intrinsics"]


def coarse_factor(width: int, height: int, pixels_per_iteration: int | None) -> int:
    """The smallest integer factor that brings a width x height image within the pixel budget (1: no budget, or
    the image is within it)."""
    if pixels_per_iteration is None or width * height <= pixels_per_iteration:
        return 1
    return math.ceil(math.sqrt(width * height / pixels_per_iteration))


def coarse_intrinsics(K: np.ndarray, factor: int, offset=(0, 0)) -> np.ndarray:
    """K of the grid of every `factor`-th pixel from `offset` (x, y): grid pixel (u, v) is full-resolution
    pixel (factor u + offset x, factor v + offset y), pixel centres at integer coordinates in both."""
    Kc = np.array(K, np.float64)
    Kc[0, 0] /= factor
    Kc[1, 1] /= factor
    Kc[0, 2] = (Kc[0, 2] - offset[0]) / factor
    Kc[1, 2] = (Kc[1, 2] - offset[1]) / factor
    return Kc


class CoarseFit:
    """A rasterizer, target images and image gradients at the grid's size (the pixels past a whole factor at the
    right and bottom edges are never sampled), and the grid offsets of a series of iterations."""

    def __init__(self, device, width: int, height: int, factor: int, **raster_options):
        """raster_options: the grid's Rasterizer's (lowpass, same_surface, ...), those of the frame's."""
        self.factor = int(factor)
        self.fine_width = int(width)
        self.width, self.height = width // self.factor, height // self.factor
        tile = splat_kernels.CPU_TILE if wp.get_device(device).is_cpu else splat_kernels.GRID_TILE
        self.raster = Rasterizer(device, self.width, self.height, tile=tile, **raster_options)
        n = self.width * self.height
        self.target_rgb = wp.zeros(n, dtype=wp.vec3, device=device)
        self.target_depth = wp.zeros(n, dtype=float, device=device)
        self.grad_color = wp.zeros(n, dtype=wp.vec3, device=device)
        self.grad_depth = wp.zeros(n, dtype=float, device=device)
        self.offset = wp.zeros(1, dtype=wp.vec2i, device=device)
        self._staged_offsets = None

    def intrinsics(self, K: np.ndarray, offset=(0, 0)) -> np.ndarray:
        return coarse_intrinsics(K, self.factor, offset)

    def draw_offsets(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """`count` grid offsets (x, y), uniform in [0, factor)^2."""
        return rng.integers(0, self.factor, size=(count, 2))

    def stage_offsets(self, offsets: np.ndarray):
        """Upload the offsets of a series of iterations at once, for `use_staged_offset` (as the rasterizer's
        stage_passes does with their cameras)."""
        self._staged_offsets = staged_sequence(self._staged_offsets, np.asarray(offsets, np.int32).reshape(-1, 2),
                                               wp.vec2i, self.raster.device)

    def use_staged_offset(self, index: int):
        """Make offset `index` of the staged series the next iteration's (a copy on the device)."""
        wp.copy(self.offset, self._staged_offsets, src_offset=index, count=1)

    def load_targets(self, rgb: wp.array, depth: wp.array):
        """Full-resolution colour and depth (flat H*W device arrays) at the grid's pixels into the targets."""
        wp.launch(coarse_fit_kernels.grid_sample, dim=self.width * self.height, device=self.raster.device, inputs=[
            rgb, depth, self.fine_width, self.factor, self.width, self.offset, self.target_rgb, self.target_depth])
