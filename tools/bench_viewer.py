"""What logging to Rerun (warpgs.io.viewer) adds to the mapping loop: the same frames through two reconstructors, one
of them logged, per-frame medians after the warm-up.

    python tools/bench_viewer.py --scene room --frames 12 --device cpu --out out/bench/viewer

Each frame goes through reconstructor A (not logged) and B (logged into a recording written to <out>/bench.rrd,
as output.record does), in alternating order so that neither gets the other's leftovers more often. B's time is
its step, RerunLogger.log_frame and a flush of the recording (which waits until Rerun's background threads have
encoded and written the frame, so their work counts fully, though in a run it overlaps the next frame). The record
(JSON, also printed): medians of A's step, B's step, B's logging and its flush (milliseconds);
`overhead_percent`: the median logging and flush over A's median step, what logging adds to a frame; and
`step_difference_percent`: B's median step over A's, minus 1. Both steps do the same work (the same frames into
two reconstructors of the same settings), so this is the machine's noise, what a comparison of whole frames could
not resolve below; `load_average` is the host's over the last 5 minutes at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from scene_args import add_scene_arguments, load_scene  # noqa: E402
from tool_runs import command_line, git_commit, run_tool, write_result  # noqa: E402


def _ms(fn, device) -> float:
    """Milliseconds of fn() with the device synchronised after it."""
    start = time.perf_counter()
    fn()
    wp.synchronize_device(device)
    return 1e3 * (time.perf_counter() - start)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(p)
    p.add_argument("--device", default="cpu", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--iterations", type=int, help="mapping iterations per frame (default: the scene's)")
    p.add_argument("--warmup", type=int, default=3, help="frames left out of the medians")
    p.add_argument("--every", type=int, default=1, help="log every n-th frame (output.viewer_every)")
    p.add_argument("--out", required=True, help="output folder (bench_viewer.json, bench.rrd)")
    args = p.parse_args(argv)

    import rerun as rr

    from warpgs.api import Reconstructor
    from warpgs.device import resolve_device
    from warpgs.io.viewer import RerunLogger, blueprint
    from warpgs.sources import open_source

    cfg = load_scene(args)
    if args.iterations is not None:
        cfg.mapping.iterations = args.iterations
    device = resolve_device(args.device, "--device")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    plain, logged = Reconstructor(cfg, device=device), Reconstructor(cfg, device=device)
    recording = rr.RecordingStream("warpgs_bench")
    recording.set_sinks(rr.FileSink(out / "bench.rrd"), default_blueprint=blueprint())
    logger = RerunLogger(logged, recording=recording, every=args.every, max_surfels=cfg.output.viewer_max_surfels)
    rows = []
    for position, frame in enumerate(open_source(cfg.source, device=device)):
        row = {}

        def run_logged():
            row["logged_step"] = _ms(lambda: logger.mesh_changed(logged.step(frame)), device)
            row["log"] = _ms(lambda: logger.log_frame(frame), device)
            row["flush"] = _ms(recording.flush, device)

        def run_plain():
            row["plain_step"] = _ms(lambda: plain.step(frame), device)

        for run in (run_plain, run_logged) if position % 2 == 0 else (run_logged, run_plain):
            run()
        rows.append(row)
        print(f"frame {frame.index}: " + ", ".join(f"{k} {v:.0f} ms" for k, v in row.items()), file=sys.stderr)
    logger.finish(logged.store.finished_mesh())
    logger.close()
    warm = rows[args.warmup:] or rows
    median = {k: float(np.median([r[k] for r in warm])) for k in warm[0]}
    logged_frame = float(np.median([r["logged_step"] + r["log"] + r["flush"] for r in warm]))
    record = {
        "scene": cfg.name, "device": str(device), "cpu": platform.processor() or platform.machine(),
        "frames": len(rows), "warmup": args.warmup, "every": args.every, "iterations": cfg.resolved_iterations(),
        "size": f"{frame.width}x{frame.height}",
        "median_ms": median, "logged_frame_ms": logged_frame,
        "overhead_percent": 100 * (median["log"] + median["flush"]) / median["plain_step"],
        "step_difference_percent": 100 * (median["logged_step"] / median["plain_step"] - 1),
        "load_average": os.getloadavg()[1],
        "recording_mb": (out / "bench.rrd").stat().st_size / 2**20,
        "commit": git_commit(), "command": command_line(),
    }
    write_result(out / "bench_viewer.json", record)
    print(json.dumps(record, indent=2))
    return 0


if __name__ == "__main__":
    run_tool(main)
