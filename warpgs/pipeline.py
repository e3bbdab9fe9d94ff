"""One run of a scene file: stream the frames through a Reconstructor, write the outputs and a summary."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from .config import Config
from .device import peak_memory_mb, resolve_device
from .errors import WarpgsError
from .io.checkpoint import CHECKPOINT_NAME, nest, read_checkpoint, section, write_checkpoint
from .io.export import remove_temporaries, write_atomically
from .sources import open_source

__all__ = ["run_scene", "format_summary", "write_json", "SUMMARY_NAME"]

SUMMARY_NAME = "summary.json"


def write_json(path: Path, data: dict) -> None:
    """Write under a temporary name and rename, so a reader never sees half a file (WarpgsError where it
    cannot be written)."""
    write_atomically(path, (json.dumps(data, indent=2, default=_json_default) + "\n").encode())


def _json_default(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


class _Progress:
    """A tqdm bar with live figures, or nothing when progress is off."""

    def __init__(self, enabled: bool, total: int, name: str, initial: int = 0):
        self.bar = None
        if enabled:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=name, unit="frame", dynamic_ncols=True)

    def update(self, figures: dict):
        if self.bar is not None:
            self.bar.set_postfix(figures, refresh=False)
            self.bar.update(1)

    def close(self):
        if self.bar is not None:
            self.bar.close()


def run_scene(cfg: Config, *, resume: bool = False) -> dict:
    """Reconstruct the scene of `cfg`, writing into its output folder; returns the summary.

    If a frame fails midway, everything finished before it is still written (stage, mesh, summary
    with the error), then the error is raised again. Every `output.layer_every` frames, right after the
    USD layer, the whole run state goes into `checkpoint.npz` in the output folder; with `resume` the run
    continues from that checkpoint (from the first frame, with a note, if there is none). A run without
    `resume` deletes an earlier run's checkpoint and summary first, so it cannot be resumed into the wrong
    stage. A run that finishes deletes its checkpoint and spilled surfels unless `output.keep_checkpoint`;
    its summary lists every file left in the output folder. Resuming a run that finished changes nothing:
    the summary returned is the one on disk, with `already_finished` set.
    """
    from .api import Reconstructor
    from .io.outputs import RunOutputs

    device = resolve_device(cfg.device, cfg.file)
    source = open_source(cfg.source, device=device)
    out_dir = cfg.output_folder()
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise WarpgsError(f"{out_dir}: cannot create the output folder: {err.strerror or err}") from None
    checkpoint_path, summary_path = out_dir / CHECKPOINT_NAME, out_dir / SUMMARY_NAME
    remove_temporaries(out_dir)  # files a killed run did not get to rename: never part of the outputs
    saved = None
    if resume:
        finished = _finished_run(cfg, summary_path, len(source), checkpoint_path)
        if finished is not None:
            return finished
        if checkpoint_path.is_file():
            saved = read_checkpoint(checkpoint_path)
        else:
            print(f"warpgs: no checkpoint in {out_dir}; starting from the first frame", file=sys.stderr)
    else:
        for path in (checkpoint_path, summary_path):
            if path.is_file():  # anything else in the way is reported when the run writes there
                path.unlink()
    rec = Reconstructor(cfg, device=device)
    if saved is not None:
        rec.load_state_dict(section(saved, "reconstructor"))
    outputs = RunOutputs(cfg, out_dir, rec, source.ground_truth_mesh(),
                         state=section(saved, "outputs") if saved is not None else None,
                         held_out_view=source.held_out_view)
    frames = int(saved["run/frames"]) if saved is not None else 0
    done_index = int(saved["run/last_index"]) if saved is not None else -1
    seconds_before = float(saved["run/seconds"]) if saved is not None else 0.0
    progress = _Progress(cfg.output.progress, len(source), cfg.name, initial=frames)
    start, error = time.perf_counter(), None
    fresh = 0
    try:
        for frame in source.frames_after(done_index):
            delta = rec.step(frame)
            frames += 1
            fresh += 1
            layer_frame = frames % cfg.output.layer_every == 0
            if layer_frame:  # the layer and the checkpoint hold every frame's mesh
                delta = delta.then(rec.flush())
            outputs.after_frame(frame, delta)
            if layer_frame:
                _write_run_checkpoint(checkpoint_path, rec, outputs, frames, frame.index,
                                      seconds_before + time.perf_counter() - start)
            elapsed = time.perf_counter() - start
            progress.update({**rec.counts(), "fps": f"{fresh / elapsed:.1f}", **_short_memory(device)})
        outputs.after_update(rec.flush())
    except WarpgsError as err:
        error = err
        _flush_after(rec, outputs)
    finally:
        progress.close()
    seconds = seconds_before + time.perf_counter() - start
    summary = {
        "scene": cfg.name,
        "scene_file": cfg.path,
        "device": str(device),
        "frames": frames,
        "frames_skipped": len(source.skipped),
        "seconds": seconds,
        "fps": frames / seconds if seconds > 0 else 0.0,
        **rec.counts(),
        **peak_memory_mb(device),
        **rec.quality(),
    }
    if saved is not None:
        summary["resumed_at_frame"] = int(saved["run/frames"])
    finished = _unless_failed_before(error, outputs.finish, "the final outputs")
    summary.update(finished or {"outputs": []})
    if error is not None:
        summary["error"] = str(error)
    # Nothing is left to resume: what only a resume needs goes, but only once the summary saying the run
    # finished is written, so that a run killed before has its checkpoint still and one killed after leaves
    # the rest to the next --resume (_finished_run).
    clean_up = error is None and not cfg.output.keep_checkpoint
    going = {checkpoint_path, *rec.spilled_files()} if clean_up else set()
    summary["outputs"].append(str(summary_path))
    summary["checkpoint"] = str(checkpoint_path) if checkpoint_path.is_file() and not clean_up else None
    summary["files"] = _files_left(out_dir, rec.spilled_files(), summary_path, going)
    summary["files_mb"] = sum(Path(f).stat().st_size for f in summary["files"] if Path(f) != summary_path) / 2**20
    _unless_failed_before(error, lambda: write_json(summary_path, summary), SUMMARY_NAME)
    if clean_up:
        checkpoint_path.unlink(missing_ok=True)
        rec.remove_spilled()
    if error is not None:
        raise error
    return summary


def _finished_run(cfg: Config, summary_path: Path, frames_asked: int, checkpoint_path: Path) -> dict | None:
    """The summary of a run in that folder that finished (no error) and either mapped every frame asked for or
    kept no checkpoint to continue from, after a one-line note; None if there is something to resume."""
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or "error" in summary or "frames" not in summary:
        return None
    if summary.get("checkpoint") is None:
        _remove_leftovers(cfg, summary, checkpoint_path)
    done = int(summary["frames"]) + int(summary.get("frames_skipped", 0))
    if done < frames_asked and checkpoint_path.is_file():
        return None
    more = "" if done >= frames_asked else (f"; {frames_asked} frames asked for, but its checkpoint was removed "
                                             "(output.keep_checkpoint: true keeps it)")
    print(f"warpgs: {summary_path.parent}: the run already finished ({done} frames); nothing to resume{more}",
          file=sys.stderr)
    return {**summary, "already_finished": True}


def _remove_leftovers(cfg: Config, summary: dict, checkpoint_path: Path) -> None:
    """Delete the checkpoint and spilled surfels that a run killed between writing the summary that says it
    finished (and keeps no checkpoint) and deleting them left behind: what that summary does not list."""
    listed = set(summary.get("files", []))
    spill = Path(cfg.memory.spill_folder or cfg.output_folder() / "spill")  # as warpgs.mapping.mapper places it
    for path in [checkpoint_path, *spill.glob("region_*.npz")]:  # the names warpgs.mapping.offload gives them
        if str(path) not in listed:
            path.unlink(missing_ok=True)
    if spill.is_dir() and not any(spill.iterdir()):
        spill.rmdir()


def _files_left(out_dir: Path, spilled: list[Path], summary_path: Path, going: set[Path]) -> list[str]:
    """Every file in the output folder once the summary is written and those in `going` are deleted, and
    spilled files outside it."""
    inside = {p for p in out_dir.rglob("*") if p.is_file()} | {summary_path}
    return sorted(str(p) for p in (inside | set(spilled)) - going)


def _unless_failed_before(error, action, what: str):
    """action(); where the run failed already (a full disk, say), its failure costs only `what`, with a note: the
    first error stands."""
    if error is None:
        return action()
    try:
        return action()
    except WarpgsError as err:
        print(f"warpgs: {what} could not be written either: {err}", file=sys.stderr)
        return None


def _flush_after(rec, outputs) -> None:
    """After a failed frame, the mesh update of the frame before it (meshing.overlap) still goes into the
    outputs; if that update fails too, the outputs keep the mesh as it was, and the first error stands."""
    try:
        outputs.after_update(rec.flush())
    except Exception as err:  # noqa: BLE001 - whatever it is, the first error stands and the outputs are written
        print(f"warpgs: the last mesh update failed too: {err}", file=sys.stderr)


def _write_run_checkpoint(path: Path, rec, outputs, frames: int, last_index: int, seconds: float):
    write_checkpoint(path, {**nest("reconstructor", rec.state_dict()), **nest("outputs", outputs.state_dict()),
                            "run/frames": np.array(frames), "run/last_index": np.array(last_index),
                            "run/seconds": np.array(seconds)})
    rec.checkpoint_written()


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
    if "files" in summary:
        kept = f"checkpoint kept: {summary['checkpoint']}" if summary.get("checkpoint") else "no checkpoint"
        lines.append(f"  left on disk: {len(summary['files'])} files, {summary['files_mb']:.1f} MB ({kept}); "
                     f"listed in {SUMMARY_NAME}")
    return "\n".join(lines)
