"""Rendering quality on the training views, tracked while the scan goes on: the figures the run prints."""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import view_quality as view_quality_kernels
from ..mapping.mapper import Mapper
from ..sources.frame import Frame

__all__ = ["TrainingViewQuality"]

# One atomic add per thread rather than per pixel; enough threads to keep a GPU's memory busy.
THREADS = 1 << 14


class TrainingViewQuality:
    """Renders each frame after it was mapped and compares it with the input: mean PSNR over the frames, and
    the absolute depth error over pixels where both the sensor and the map have depth. The sums stay on the
    device, so a frame costs a render and two launches, and no host copy. Constant memory on any scan length:
    running sums, and a log-spaced histogram of depth errors (1.2 % wide bins from 10 um to 10 m) for the
    median."""

    EDGES = np.logspace(-5, 1, 1201)

    def __init__(self, device):
        self.device = device
        self.frames = 0
        self._edges = wp.array(self.EDGES, dtype=wp.float64, device=device)
        logs = np.log10(self.EDGES)  # the bins' guess from the logarithm, computed once here
        self._log_first, self._log_step = logs[0], (logs[-1] - logs[0]) / (len(logs) - 1)
        self._squared_error = wp.zeros(1, dtype=wp.float64, device=device)  # of the frame being added
        self._psnr_sum = wp.zeros(1, dtype=wp.float64, device=device)
        self._depth_error_sum = wp.zeros(1, dtype=wp.float64, device=device)
        self._histogram = wp.zeros(len(self.EDGES) + 1, dtype=wp.int64, device=device)

    def add(self, mapper: Mapper, frame: Frame):
        """The frame mapped last, rendered from its camera."""
        out = mapper.raster.forward(mapper.surfels, frame.K, frame.T_wc, with_counts=False)
        self.add_images(out.color, out.depth, *mapper.frame_images())

    def add_images(self, rendered_rgb: wp.array, rendered_depth: wp.array, rgb: wp.array, depth: wp.array):
        """One frame's render against its input: flat H*W device arrays, colour vec3 in [0, 1] (the render's
        clamped to it), depth in metres (0 = none)."""
        threads = min(THREADS, len(depth))
        wp.launch(view_quality_kernels.accumulate_view_errors, dim=threads, device=self.device,
                  inputs=[rendered_rgb, rendered_depth, rgb, depth, self._edges, self._log_first, self._log_step],
                  outputs=[self._squared_error, self._depth_error_sum, self._histogram, threads])
        wp.launch(view_quality_kernels.add_frame_psnr, dim=1, device=self.device,
                  inputs=[self._squared_error, 3 * len(depth)], outputs=[self._psnr_sum])
        self.frames += 1

    def summary(self) -> dict[str, float]:
        if not self.frames:
            return {}
        out = {"psnr": float(self._psnr_sum.numpy()[0]) / self.frames}
        histogram = self._histogram.numpy()
        count = int(histogram.sum())
        if count:
            b = int(np.searchsorted(np.cumsum(histogram), (count + 1) / 2))
            lo, hi = self.EDGES[max(b - 1, 0)], self.EDGES[min(b, len(self.EDGES) - 1)]
            out["depth_error_median_cm"] = float(np.sqrt(lo * hi) * 100)
            out["depth_error_mean_cm"] = float(self._depth_error_sum.numpy()[0]) / count * 100
        return out

    def state_dict(self) -> dict[str, np.ndarray]:
        return {"frames": np.array(self.frames), "psnr_sum": np.array(self._psnr_sum.numpy()[0]),
                "error_sum": np.array(self._depth_error_sum.numpy()[0]), "histogram": self._histogram.numpy()}

    def load_state_dict(self, d: dict[str, np.ndarray]) -> None:
        self.frames = int(d["frames"])
        self._psnr_sum.assign(np.array([d["psnr_sum"]], np.float64))
        self._depth_error_sum.assign(np.array([d["error_sum"]], np.float64))
        self._histogram.assign(d["histogram"].astype(np.int64))
