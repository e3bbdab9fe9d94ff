"""The Gaussian surfel map on the device: structure-of-arrays with a fixed capacity and a count.

Parametrization (what the optimizer sees and what `SurfelGrads` holds gradients of):
  means          vec3   metres, world frame.
  rotations      quat   (x, y, z, w), rotating the local frame into the world; local Z is the normal.
                        Stored unnormalized is allowed: every kernel normalizes before use, and the
                        rotation gradient includes that normalization.
  log_scales     vec2   natural log of the two tangential standard deviations (s1 along local X,
                        s2 along local Y) in metres. The third scale is fixed at `FLAT_SCALE` and not stored.
  opacity_logits float  opacity = sigmoid(logit).
  colors         vec3   linear RGB, nominally [0, 1] (not clamped by the renderer).
  sh_rest        mat33  degree-1 spherical-harmonic coefficients of the colour, row k = basis k, column =
                        channel (warpgs.arrays.SurfelCloud); zero for a view-independent colour.
  flags          int32  bit field: `FROZEN` (no gradients, no updates), `TRANSPARENT` (never gives depth).

Only the first `count` entries are live. Capacity grows by reallocation and copy (by at least half of
itself) when an append does not fit, so a steady stream of appends reallocates rarely.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpgs.arrays import SurfelCloud
from warpgs.errors import DataError
from warpgs.kernels import splat as splat_kernels

__all__ = ["FLAT_SCALE", "FROZEN", "TRANSPARENT", "PARAMETERS", "Surfels", "SurfelGrads"]

FLAT_SCALE = 1e-6
"""Thickness (third standard deviation, metres) reported for every surfel; the renderer treats surfels as flat."""

FROZEN = 1
TRANSPARENT = 2

_FIELDS = (("means", wp.vec3), ("rotations", wp.quat), ("log_scales", wp.vec2),
           ("opacity_logits", wp.float32), ("colors", wp.vec3), ("sh_rest", wp.mat33))
PARAMETERS = tuple(name for name, _ in _FIELDS)
"""The optimised per-surfel arrays (what SurfelGrads holds); `flags` is the one other."""
_WIDTH = {"means": 3, "rotations": 4, "log_scales": 2, "opacity_logits": 1, "colors": 3, "sh_rest": 9, "flags": 1}


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, np.float64), 1e-6, 1.0 - 1e-6)
    return np.log(p / (1.0 - p)).astype(np.float32)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return (1.0 / (1.0 + np.exp(-np.asarray(x, np.float64)))).astype(np.float32)


def _as_numpy(name: str, value, n: int) -> np.ndarray:
    a = value.numpy() if isinstance(value, wp.array) else np.asarray(value)
    a = a.astype(np.float32 if name != "flags" else np.int32).reshape(n, -1) if n else a.reshape(0, _WIDTH[name])
    if a.shape != (n, _WIDTH[name]):
        raise DataError(f"surfel {name}: expected {n}x{_WIDTH[name]} values, got shape {a.shape}")
    return a if _WIDTH[name] > 1 else a[:, 0]


class Surfels:
    """N flat Gaussian surfels on one device (see the module docstring for units and parametrization)."""

    def __init__(self, capacity: int = 1024, device=None):
        self.device = wp.get_device(device)
        self.count = 0
        self.capacity = 0
        self._allocate(max(int(capacity), 1))

    def _allocate(self, capacity: int):
        old = {name: getattr(self, name) for name, _ in _FIELDS + (("flags", wp.int32),)} if self.capacity else {}
        for name, dtype in _FIELDS + (("flags", wp.int32),):
            new = wp.zeros(capacity, dtype=dtype, device=self.device)
            if self.count:
                wp.copy(new, old[name], count=self.count)
            setattr(self, name, new)
        self.capacity = capacity

    def reserve(self, capacity: int):
        """Make room for `capacity` surfels without changing the count (reallocates only if it grows)."""
        if capacity > self.capacity:
            self._allocate(max(int(capacity), self.capacity + self.capacity // 2))

    def __len__(self) -> int:
        return self.count

    def append(self, means, rotations, scales, opacities, colors, flags=None, sh_rest=None) -> slice:
        """Append M surfels given in natural units (numpy or wp arrays).

        means Mx3 metres, rotations Mx4 (x, y, z, w), scales Mx2 (or Mx3, third ignored) standard
        deviations in metres (> 0), opacities M in (0, 1), colors Mx3 RGB, flags M int32 (default 0),
        sh_rest Mx3x3 (default zeros: view-independent colours). Returns the index range of the new surfels.
        """
        scales = scales.numpy() if isinstance(scales, wp.array) else np.asarray(scales, np.float32)
        n = int(scales.shape[0]) if scales.ndim else 0
        scales = scales.reshape(n, -1)[:, :2] if n else scales.reshape(0, 2)
        if np.any(~(scales > 0)):
            raise DataError("surfel scales must be positive and finite")
        opacities = _as_numpy("opacity_logits", opacities, n)
        return self.append_params(means, rotations, np.log(scales), _logit(opacities), colors, flags, sh_rest)

    def append_params(self, means, rotations, log_scales, opacity_logits, colors, flags=None, sh_rest=None) -> slice:
        """Append M surfels given in the stored parametrization (log-scales Mx2, opacity logits M)."""
        n = int(np.shape(log_scales.numpy() if isinstance(log_scales, wp.array) else log_scales)[0])
        values = {
            "means": _as_numpy("means", means, n),
            "rotations": _as_numpy("rotations", rotations, n),
            "log_scales": _as_numpy("log_scales", log_scales, n),
            "opacity_logits": _as_numpy("opacity_logits", opacity_logits, n),
            "colors": _as_numpy("colors", colors, n),
            "sh_rest": np.zeros((n, 9), np.float32) if sh_rest is None else _as_numpy("sh_rest", sh_rest, n),
            "flags": np.zeros(n, np.int32) if flags is None else _as_numpy("flags", flags, n),
        }
        if np.any(np.linalg.norm(values["rotations"], axis=1) < 1e-12):
            raise DataError("surfel rotations must be non-zero quaternions")
        if not all(np.all(np.isfinite(v)) for v in values.values()):
            raise DataError("surfel parameters must be finite")
        start = self.count
        self.reserve(start + n)
        for name, value in values.items():
            if n:
                wp.copy(getattr(self, name), wp.array(value, dtype=getattr(self, name).dtype, device=self.device),
                        dest_offset=start, count=n)
        self.count = start + n
        return slice(start, start + n)

    def compact(self, keep_mask) -> np.ndarray:
        """Keep only the surfels where keep_mask (length count, bool) is true, preserving order.

        Returns the old indices of the kept surfels (so callers can remap per-surfel state).
        """
        keep = keep_mask.numpy() if isinstance(keep_mask, wp.array) else np.asarray(keep_mask)
        if keep.shape != (self.count,):
            raise DataError(f"keep mask must have {self.count} entries, got shape {keep.shape}")
        index = np.flatnonzero(keep.astype(bool))
        self.keep(wp.array(index.astype(np.int32), dtype=wp.int32, device=self.device), len(index))
        return index

    def keep(self, index: wp.array, count: int):
        """Keep only the surfels at the first `count` slots of `index` (a device int32 array, ascending)."""
        for name in (*(f for f, _ in _FIELDS), "flags"):
            src = getattr(self, name)
            kept = wp.empty(max(count, 1), dtype=src.dtype, device=self.device)
            if count:
                wp.launch(splat_kernels.gather, dim=count, inputs=[src, index, kept], device=self.device)
                wp.copy(src, kept, count=count)
        self.count = count

    def to_cloud(self) -> SurfelCloud:
        """Host copy of the live surfels in natural units (normalized rotations, scales with s3 = FLAT_SCALE)."""
        n = self.count
        rot = self.rotations.numpy()[:n].astype(np.float32)
        rot /= np.linalg.norm(rot, axis=1, keepdims=True)
        scales = np.concatenate([np.exp(self.log_scales.numpy()[:n]), np.full((n, 1), FLAT_SCALE)], axis=1)
        rest = self.sh_rest.numpy()[:n].copy()
        return SurfelCloud(self.means.numpy()[:n].copy(), rot, scales.astype(np.float32),
                           _sigmoid(self.opacity_logits.numpy()[:n]), self.colors.numpy()[:n].copy(),
                           rest if np.any(rest) else None)  # (a view-independent map: no coefficients)

    @staticmethod
    def from_cloud(cloud: SurfelCloud, device=None, capacity: int | None = None) -> Surfels:
        surfels = Surfels(max(capacity or 0, len(cloud), 1), device=device)
        surfels.append(cloud.positions, cloud.rotations, cloud.scales, cloud.opacities, cloud.colors,
                       sh_rest=cloud.sh_rest)
        return surfels

    def opacities(self) -> np.ndarray:
        """Host copy of the live opacities in (0, 1)."""
        return _sigmoid(self.opacity_logits.numpy()[: self.count])


class SurfelGrads:
    """Gradients of a scalar loss with respect to the `Surfels` parameters, same layout and capacity:
    means (vec3, per metre), rotations (quat, w.r.t. the stored unnormalized quaternion), log_scales (vec2),
    opacity_logits (float), colors (vec3), sh_rest (mat33). Renderer and losses accumulate into these; `zero_()`
    clears them."""

    def __init__(self, surfels: Surfels):
        self.device = surfels.device
        self.capacity = 0
        self.resize(surfels.capacity)

    def resize(self, capacity: int):
        """Match a grown surfel capacity (contents are zeroed)."""
        if capacity != self.capacity:
            for name, dtype in _FIELDS:
                setattr(self, name, wp.zeros(capacity, dtype=dtype, device=self.device))
            self.capacity = capacity

    def zero_(self):
        for name, _ in _FIELDS:
            getattr(self, name).zero_()
