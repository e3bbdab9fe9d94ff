"""Choosing the Warp device and reading its memory use."""

from __future__ import annotations

import resource
import sys

import warp as wp

from .errors import ConfigError

__all__ = ["resolve_device", "peak_memory_mb"]


def resolve_device(name: str, file: str = "command line") -> wp.context.Device:
    """'auto' is the first CUDA device when there is one, else the CPU. Asking for a CUDA device that
    does not exist is a ConfigError, not a crash at the first launch."""
    wp.config.quiet = True
    wp.init()
    if name == "auto":
        return wp.get_device("cuda:0" if wp.is_cuda_available() else "cpu")
    if name.startswith("cuda"):
        index = int(name[5:]) if name.startswith("cuda:") else 0
        if wp.get_cuda_device_count() <= index:
            found = wp.get_cuda_device_count()
            raise ConfigError(file, "device", f"got {name!r}, but this machine has {found} CUDA device(s); use cpu or auto")
        return wp.get_device(f"cuda:{index}")
    return wp.get_device(name)


def peak_memory_mb(device: wp.context.Device) -> dict[str, float]:
    """Peak memory so far: the device's memory pool high-water mark (CUDA) and the process's peak RSS."""
    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    peak = {"host_peak_mb": rss_kb / (1024.0 * 1024.0) if sys.platform == "darwin" else rss_kb / 1024.0}
    if device.is_cuda and wp.is_mempool_enabled(device):
        peak["gpu_peak_mb"] = wp.get_mempool_used_mem_high(device) / 2**20
    return peak
