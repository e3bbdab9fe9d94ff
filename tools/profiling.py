"""Profiles of a tool's timed calls: the Python profile (cProfile) and the CUDA activity by kernel (GpuActivity)."""

from __future__ import annotations

import cProfile
import pstats
from pathlib import Path

import warp as wp

__all__ = ["write_profile", "GpuActivity"]


def write_profile(profiler: cProfile.Profile, path: Path) -> None:
    """The profile by own time, then the package's functions by cumulative time (waiting for the GPU shows up in
    the calls that read results back)."""
    with open(path, "w") as f:
        pstats.Stats(profiler, stream=f).sort_stats("tottime").print_stats(60)
        pstats.Stats(profiler, stream=f).sort_stats("cumtime").print_stats("warpgs", 60)


class GpuActivity:
    """Stands in for a cProfile.Profile (`runcall`): records the CUDA activity (kernels, copies, memsets) of each
    call with Warp's timing API and sums it by name."""

    def __init__(self):
        self.elapsed_ms: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.calls_made = 0

    def runcall(self, function, *args, **kwargs):
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        try:
            return function(*args, **kwargs)
        finally:
            for r in wp.timing_end():
                self.elapsed_ms[r.name] = self.elapsed_ms.get(r.name, 0.0) + r.elapsed
                self.calls[r.name] = self.calls.get(r.name, 0) + 1
            self.calls_made += 1

    def report(self) -> dict:
        """Per call: busy milliseconds in all, and each activity's milliseconds and count, largest first."""
        n = max(self.calls_made, 1)
        names = sorted(self.elapsed_ms, key=self.elapsed_ms.get, reverse=True)
        return {"busy_ms_per_call": sum(self.elapsed_ms.values()) / n,
                "per_call": {k: {"ms": self.elapsed_ms[k] / n, "count": self.calls[k] / n} for k in names}}
