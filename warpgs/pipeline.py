"""One run of a scene file: stream the frames through a Reconstructor, write the outputs and a summary."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from .config import Config
from .device import peak_memory_mb, resolve_device
from .errors import WarpgsError
from .sources import open_source

__all__ = ["run_scene", "format_summary", "write_json"]


def write_json(path: Path, data: dict) -> None:
    """Write under a temporary name and rename, so a reader never sees half a file."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=_json_default) + "\n")
    os.replace(tmp, path)


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class _Progress:
    """A tqdm bar with live figures, or nothing when progress is off."""

    def __init__(self, enabled: bool, total: int, name: str):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc=name, unit="frame", dynamic_ncols=True)

    def update(self, figures: dict):
        if self.bar is not None:
            self.bar.set_postfix(figures, refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_scene(cfg: Config) -> dict:
    """Reconstruct the scene of `cfg`, writing into its output folder; returns the summary.

    If a frame fails midway, everything finished before it is still written (stage, mesh, summary
    with the error), then the error is raised again.
    """
    from .api import Reconstructor
    from .outputs import RunOutputs

    device = resolve_device(cfg.device, cfg.file)
    source = open_source(cfg.source, device=device)
    out_dir = cfg.output_folder()
    out_dir.mkdir(parents=True, exist_ok=True)
    rec = Reconstructor(cfg, device=device)
    outputs = RunOutputs(cfg, out_dir, rec, source.ground_truth_mesh())
    progress = _Progress(cfg.output.progress, len(source), cfg.name)
    frames, start, error = 0, time.perf_counter(), None
    try:
        for frame in source:
            delta = rec.step(frame)
            frames += 1
            outputs.after_frame(frame, delta)
            elapsed = time.perf_counter() - start
            progress.update({**rec.counts(), "fps": f"{frames / elapsed:.1f}", **_short_memory(device)})
    except WarpgsError as err:
        error = err
    finally:
        progress.close()
    seconds = time.perf_counter() - start
    summary = {
        "scene": cfg.name,
        "scene_file": cfg.file,
        "device": str(device),
        "frames": frames,
        "frames_skipped": len(source.skipped),
        "seconds": seconds,
        "fps": frames / seconds if seconds > 0 else 0.0,
        **rec.counts(),
        **peak_memory_mb(device),
        **rec.quality(),
    }
    summary.update(outputs.finish())
    if error is not None:
        summary["error"] = str(error)
    write_json(out_dir / "summary.json", summary)
    if error is not None:
        raise error
    return summary


def _short_memory(device) -> dict:
    peak = peak_memory_mb(device)
    return {"gpu_mb": f"{peak['gpu_peak_mb']:.0f}"} if "gpu_peak_mb" in peak else {}


def format_summary(summary: dict) -> str:
    """A few lines for the terminal; the full record is summary.json."""
    lines = [f"{summary['scene']}: {summary['frames']} frames in {summary['seconds']:.1f} s "
             f"({summary['fps']:.1f} FPS) on {summary['device']}"]
    counts = ", ".join(f"{k} {summary[k]}" for k in ("surfels", "triangles", "points") if k in summary)
    if counts:
        lines.append(counts)
    for key, label, fmt in (
        ("psnr", "PSNR (training views)", "{:.2f} dB"),
        ("depth_error_median_cm", "depth error median", "{:.2f} cm"),
        ("accuracy_cm", "mesh accuracy", "{:.2f} cm"),
        ("accuracy_ratio", "accuracy ratio <5 cm", "{:.1%}"),
        ("completion_ratio", "completion ratio <5 cm", "{:.1%}"),
        ("gpu_peak_mb", "peak GPU memory", "{:.0f} MB"),
        ("host_peak_mb", "peak host memory", "{:.0f} MB"),
    ):
        if key in summary:
            lines.append(f"  {label}: {fmt.format(summary[key])}")
    if "outputs" in summary:
        lines.append("  wrote: " + ", ".join(summary["outputs"]))
    return "\n".join(lines)
