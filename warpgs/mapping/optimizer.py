"""Adam over the surfel parameters, one fused launch per parameter kind, moments kept per surfel slot.

Learning rates (per step, in the parameter's own units):
  means           1e-5 m        surfels start on the measured surface; a faster walk would take them
                                off it by more than the 1 mm of the geometric set (eq. 8)
  rotations       2e-3          on the stored (unnormalized) quaternion
  log_scales      2e-2          about 2 % of the size per step: eq. 1 starts surfels at 1.5x the point
                                spacing, and 50 iterations must be able to sharpen them
  opacity_logits  5e-2
  colors          1e-3          linear RGB. New surfels start at the colour measured over their footprint, and
                                Adam steps each channel by about the learning rate whatever the gradient's size,
                                also where the gradient is only the noise of overlapping surfels' residuals: the
                                colours then walk apart, fitting the window's views by contrasts that show as
                                mottle from every other view (held-out PSNR on the built-in room at 160x120:
                                30.6 dB at 2e-2, 34.8 at 5e-3, 36.3 at 1e-3; LPIPS of studio at 640x480, every
                                5th frame: 0.290 at 5e-3, 0.153 at 1e-3; docs/RESULTS.md)
  sh_rest         2.5e-4        the colours' degree-1 coefficients (mapping.sh_degree 1): a quarter of the
                                colours' rate, so that the view-dependent part, which each view constrains only
                                along its own direction, drifts slower than the colour it modulates
The others follow the usual 3D Gaussian splatting choices, scaled for surfels that start on the measured surface.
"""

from __future__ import annotations

import warp as wp

from ..cpu_parts import CpuParts
from ..kernels import optimizer as optimizer_kernels
from .per_surfel import PerSurfelArrays
from .surfels import FROZEN, SurfelGrads, Surfels

__all__ = ["SurfelAdam", "DEFAULT_LEARNING_RATES"]

DEFAULT_LEARNING_RATES = {"means": 1e-5, "rotations": 2e-3, "log_scales": 2e-2, "opacity_logits": 5e-2,
                          "colors": 1e-3, "sh_rest": 2.5e-4}
_PARAMS = {"means": wp.vec3, "rotations": wp.quat, "log_scales": wp.vec2, "opacity_logits": wp.float32,
           "colors": wp.vec3, "sh_rest": wp.mat33}


def _flat(a: wp.array) -> wp.array:
    """The same memory seen as floats, so one scalar kernel serves every parameter kind."""
    width = wp.types.type_size(a.dtype)
    return wp.array(ptr=a.ptr, dtype=wp.float32, shape=(a.shape[0] * width,), device=a.device, copy=False)


class SurfelAdam:
    """Adam for `Surfels` using the gradients in `SurfelGrads`; the gradients are zeroed by each step."""

    def __init__(self, surfels: Surfels, grads: SurfelGrads, *, learning_rates: dict | None = None,
                 beta1: float = 0.9, beta2: float = 0.999, eps: float = 1e-15, bounds: dict | None = None,
                 parts: int | None = None, fixed: tuple[str, ...] = ()):
        """bounds: {parameter name: (lower, upper)} that every step keeps each of its floats within. parts: on
        the CPU, the parameter kinds step side by side on this many cores (default: every available one, at most 8).
        fixed: parameter kinds that never step and keep no moments (their gradients are not read)."""
        self.parts = CpuParts(surfels.device, parts)
        self.surfels, self.grads = surfels, grads
        self.lr = {**DEFAULT_LEARNING_RATES, **(learning_rates or {})}
        self.bounds = {name: (-float("inf"), float("inf")) for name in _PARAMS}
        self.bounds.update({name: (float(lo), float(hi)) for name, (lo, hi) in (bounds or {}).items()})
        self.beta1, self.beta2, self.eps = beta1, beta2, eps
        self.stepped = {name: dtype for name, dtype in _PARAMS.items() if name not in fixed}
        specs = {"steps": wp.int32}
        for name, dtype in self.stepped.items():
            specs[f"m_{name}"] = dtype
            specs[f"v_{name}"] = dtype
        self.state = PerSurfelArrays(surfels.device, specs)
        self._views_for = None
        self.sync_capacity()

    def sync_capacity(self):
        """Follow a grown surfel capacity (gradients and moments), keeping the live moments."""
        s = self.surfels
        self.grads.resize(s.capacity)
        self.state.match(s.capacity, s.count)
        key = (s.capacity, self.surfels.means.ptr, self.grads.means.ptr, self.state.steps.ptr)
        if key != self._views_for:
            self._views = {
                name: (_flat(getattr(s, name)), _flat(getattr(self.grads, name)),
                       _flat(getattr(self.state, f"m_{name}")), _flat(getattr(self.state, f"v_{name}")),
                       wp.types.type_size(dtype))
                for name, dtype in self.stepped.items()
            }
            self._views_for = key

    def step(self, keep: tuple[str, ...] = (), skip_unseen: bool = False):
        """One step of every parameter kind but those named in `keep`: their gradients are dropped, their
        values and moments stay. skip_unseen: surfels with a zero gradient in a parameter keep its value and
        moments (for steps over a sample of the image, see kernels.optimizer)."""
        s = self.surfels
        n = s.count
        if n == 0:
            return

        def kind_step(name, p, g, m, v, width):
            if name in keep:
                g.zero_()
                return
            wp.launch(optimizer_kernels.adam_step, dim=n, device=s.device, inputs=[
                n, width, p, g, m, v, self.state.steps, s.flags, FROZEN, self.lr[name],
                self.beta1, self.beta2, self.eps, *self.bounds[name], int(skip_unseen)])

        # each kind writes its own parameters, gradients and moments, and reads the step counts only
        self.parts.each([lambda name=name, views=views: kind_step(name, *views) for name, views in self._views.items()])
        wp.launch(optimizer_kernels.count_steps, dim=n, device=s.device, inputs=[n, self.state.steps, s.flags, FROZEN])
