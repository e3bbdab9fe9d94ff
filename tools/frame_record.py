"""Per-frame figures of a run: the memory readers the benchmarks sample after each frame, and the line plot
of such a record against frame index (OpenCV, no plotting library needed)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np


def rss_mb() -> float:
    """Current resident set size of this process in MiB (Linux /proc; peak RSS elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def device_mb(device) -> float | None:
    """The Warp memory pool in use on a CUDA device (MiB); None elsewhere."""
    import warp as wp

    if device.is_cuda and wp.is_mempool_enabled(device):
        return wp.get_mempool_used_mem_current(device) / 2**20
    return None


def draw_plot(records: list[dict], series: list[tuple[str, str, tuple[int, int, int]]], path: Path,
              width: int = 900, height: int = 420):
    """Lines of records[i][key] against records[i]["frame"], each scaled to its own maximum (given in the
    legend); series: (label, key, BGR colour). Series with no positive value are left out."""
    import cv2

    image = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 40, 40
    cv2.rectangle(image, (left, top), (width - right, height - bottom), (0, 0, 0), 1)
    frames = np.array([r["frame"] for r in records], np.float64)
    legend_x = left
    for label, key, colour in series:
        values = np.array([r.get(key) if r.get(key) is not None else np.nan for r in records], np.float64)
        if not np.isfinite(values).any() or np.nanmax(values) <= 0:
            continue
        peak = np.nanmax(values)
        x = left + (frames - frames.min()) / max(np.ptp(frames), 1) * (width - left - right)
        y = height - bottom - np.nan_to_num(values / peak) * (height - top - bottom)
        pts = np.stack([x, y], 1).round().astype(np.int32)
        cv2.polylines(image, [pts], False, colour, 1, cv2.LINE_AA)
        text = f"{label} (max {peak:.0f})" if peak >= 100 else f"{label} (max {peak:.3g})"
        cv2.putText(image, text, (legend_x, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
        legend_x += cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)[0][0] + 15
    cv2.putText(image, f"frame {int(frames.min())}", (left, height - 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    cv2.putText(image, f"frame {int(frames.max())}", (width - right - 90, height - 15), cv2.FONT_HERSHEY_SIMPLEX,
                0.45, (0, 0, 0), 1)
    cv2.imwrite(str(path), image)
