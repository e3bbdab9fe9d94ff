"""Initialising Warp, choosing its device and reading its memory use."""

from __future__ import annotations

import os
import resource
import sys
import tempfile

import warp as wp

from .errors import ConfigError

__all__ = ["init_warp", "resolve_device", "peak_memory_mb"]

# What Warp's native library prints on stderr when it initialises on a machine without a CUDA driver. warpgs asks
# for CUDA devices by name, and one that is not there is a ConfigError (resolve_device), so the note tells a run
# on the CPU nothing; Warp has no setting to leave it out.
NO_CUDA_DRIVER_NOTE = "Warp CUDA warning: Could not find or load the NVIDIA CUDA driver."


def init_warp() -> None:
    """Initialise Warp without its chatter: its banner and a line per kernel module loaded (Warp's info level,
    raised to warnings where the caller left Warp's default), and its note that no CUDA driver was found.
    Everything else Warp prints while it initialises still reaches stderr."""
    if wp.config.log_level == wp.LOG_INFO:
        wp.config.log_level = wp.LOG_WARNING
    sys.stderr.flush()
    try:
        saved = os.dup(2)
    except OSError:  # no stderr to filter
        wp.init()
        return
    with tempfile.TemporaryFile(mode="w+") as captured:
        os.dup2(captured.fileno(), 2)
        try:
            wp.init()
        finally:
            os.dup2(saved, 2)
            os.close(saved)
        captured.seek(0)
        kept = [line for line in captured if not line.startswith(NO_CUDA_DRIVER_NOTE)]
    sys.stderr.write("".join(kept))


def resolve_device(name, file: str = "command line") -> wp.context.Device:
    """The Warp device `name` names, Warp initialised by init_warp: 'auto' is the first CUDA device when there is
    one, else the CPU; asking for a CUDA device that does not exist is a ConfigError naming `file`, not a crash
    at the first launch. A Warp device, or None for Warp's default, is taken as it is."""
    init_warp()
    if not isinstance(name, str):
        return wp.get_device(name)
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
