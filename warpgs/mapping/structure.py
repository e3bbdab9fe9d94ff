"""The structural (D-SSIM) term of the colour loss, lambda_ssim (1 - SSIM) over a whole render, as 3D Gaussian
splatting adds it to the L1 term: L1 alone fits each pixel's mean colour and leaves a texture edge that the
surfels cannot follow as a ragged or blurred band, which costs SSIM and LPIPS between the views more than it
costs PSNR. The window and constants are the evaluation's (warpgs.eval.image_metrics); the window sees zeros
outside the image here, so that its adjoint is the same filter (kernels/structure.py)."""

from __future__ import annotations

import warp as wp

from ..eval.image_metrics import SSIM_K1, SSIM_K2, gaussian_window
from ..kernels import structure as structure_kernels

__all__ = ["StructureTerm"]


class StructureTerm:
    """Buffers for the term on renders of one size; `add` accumulates its loss and colour gradient."""

    def __init__(self, device, width: int, height: int, weight: float):
        self.device = device
        self.width, self.height = int(width), int(height)
        self.weight = float(weight)
        n = self.width * self.height
        self._taps = wp.array(gaussian_window().astype("float32"), dtype=float, device=device)
        # per pixel: the products, their row sums and their window sums; then the same for the partials
        self._moments, self._moment_rows, self._stats = (
            wp.zeros(n, dtype=structure_kernels.Moments, device=device) for _ in range(3))
        self._partials, self._partial_rows, self._windowed = (
            wp.zeros(n, dtype=structure_kernels.Partials, device=device) for _ in range(3))

    def add(self, color: wp.array, target: wp.array, loss: wp.array, grad_color: wp.array):
        """Adds weight x (1 - mean SSIM) into loss[LOSS_SSIM] and its gradient into grad_color (both images of
        this term's size, every pixel rendered)."""
        n = self.width * self.height
        dev = self.device
        wp.launch(structure_kernels.moments, dim=n, device=dev, inputs=[color, target, self._moments])
        self._blur(self._moments, self._moment_rows, self._stats)
        wp.launch(structure_kernels.ssim_partials, dim=n, device=dev, inputs=[
            self._stats, SSIM_K1 ** 2, SSIM_K2 ** 2, self.weight / (3.0 * n), loss, self._partials])
        self._blur(self._partials, self._partial_rows, self._windowed)
        wp.launch(structure_kernels.ssim_color_grad, dim=n, device=dev,
                  inputs=[color, target, self._windowed, grad_color])

    def _blur(self, src: wp.array, rows: wp.array, dst: wp.array):
        """dst = src under the window: along the rows into `rows`, then along the columns."""
        wp.launch(structure_kernels.blur_rows, dim=src.shape, device=self.device,
                  inputs=[self.width, self._taps, src, rows])
        wp.launch(structure_kernels.blur_columns, dim=src.shape, device=self.device,
                  inputs=[self.width, self.height, self._taps, rows, dst])
