"""Coarse iterations: fitting the map to the frame's images averaged over factor x factor pixel blocks.

Under a pixel budget (mapping.pixels_per_iteration) a full-resolution iteration renders a random share of the
image's tiles, and a surfel takes an Adam step only in the iterations whose tiles it touches: at 640x480 and
20,000 pixels, one in fifteen, so a frame's 50 iterations fit each surfel about three times and the map stays
underfitted (training views 28 dB, against 37 dB at 160x120 where the budget holds the whole image). Downsampled
by the smallest factor that brings the image within the budget, an iteration renders the whole frame and every
surfel in view takes its step. The map's own detail is set by its surfel spacing (mapping.add_spacing), which at
the usual depths spans about one such coarse pixel, so the block means lose little of what the map can show; the
full-resolution iterations that remain (1 - mapping.coarse_share of them) fit the texture and edges within a
surfel.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from ..kernels import coarse_fit as coarse_fit_kernels
from .splat import Rasterizer

__all__ = ["CoarseFit", "coarse_factor", "coarse_intrinsics"]


def coarse_factor(width: int, height: int, pixels_per_iteration: int | None) -> int:
    """The smallest integer factor that brings a width x height image within the pixel budget (1: no budget, or
    the image is within it)."""
    if pixels_per_iteration is None or width * height <= pixels_per_iteration:
        return 1
    return math.ceil(math.sqrt(width * height / pixels_per_iteration))


def coarse_intrinsics(K: np.ndarray, factor: int) -> np.ndarray:
    """K of the image downsampled by `factor` (block means): pixel centres lie at integer coordinates, so the
    block of pixels f*u .. f*u + f - 1 is centred on f*u + (f - 1) / 2."""
    Kc = np.array(K, np.float64)
    Kc[0, 0] /= factor
    Kc[1, 1] /= factor
    Kc[0, 2] = (Kc[0, 2] - (factor - 1) / 2.0) / factor
    Kc[1, 2] = (Kc[1, 2] - (factor - 1) / 2.0) / factor
    return Kc


class CoarseFit:
    """A rasterizer, target images and image gradients at the downsampled size (the pixels past a whole block at
    the right and bottom edges are left out)."""

    def __init__(self, device, width: int, height: int, factor: int, *, lowpass: float, same_surface: float):
        self.factor = int(factor)
        self.fine_width = int(width)
        self.width, self.height = width // self.factor, height // self.factor
        self.same_surface = float(same_surface)
        self.raster = Rasterizer(device, self.width, self.height, lowpass=lowpass, same_surface=same_surface)
        n = self.width * self.height
        self.target_rgb = wp.zeros(n, dtype=wp.vec3, device=device)
        self.target_depth = wp.zeros(n, dtype=float, device=device)
        self.grad_color = wp.zeros(n, dtype=wp.vec3, device=device)
        self.grad_depth = wp.zeros(n, dtype=float, device=device)

    def intrinsics(self, K: np.ndarray) -> np.ndarray:
        return coarse_intrinsics(K, self.factor)

    def load_targets(self, rgb: wp.array, depth: wp.array):
        """The block means of full-resolution colour and depth (flat H*W device arrays) into the targets."""
        wp.launch(coarse_fit_kernels.box_downsample, dim=self.width * self.height, device=self.raster.device, inputs=[
            rgb, depth, self.fine_width, self.factor, self.width, self.same_surface,
            self.target_rgb, self.target_depth])
