"""A long synthetic scan with its memory recorded per frame: does memory stay bounded as the scan goes on?

    python tools/long_scan.py --frames 3000 --width 24 --height 18 --iterations 2 --device cpu --out out/long_scan
    python tools/long_scan.py --frames 3000 --scene random --seed 37 --max-depth 3.0 --keep-radius 5.0 \
        --device-budget-mb 0.05 --host-budget-mb 0.02 --max-edge 0.2 --device cpu --out out/long_scan_offload

The camera laps its scene again and again (`source.max_frames` past one lap keeps lapping), so a long scan
revisits the same surfaces: a map whose memory keeps growing there is not bounded.
Per frame it records host RSS (MiB, current, from /proc), the device memory pool in use (MiB, CUDA only),
surfels on the device and, with --device-budget-mb, surfels held in host memory / on disk by
`warpgs.mapping.offload.SurfelOffload` (the scene file's `memory:` section, as a run sets it), how many it has moved off
the device and brought back so far, and the spilled files on disk; triangles and seconds per frame. It writes
`memory.json` (rewritten every 500 frames, so a long run killed midway still leaves its record; its summary
has the slope of host RSS over the last 2000 frames) and `memory.png` (drawn with OpenCV).

Offloading is tested only where the sensor sees less far than `--keep-radius`: a region still in view that
leaves the device is mapped again. The tool says so when --max-depth (`source.max_depth`), seen at the
image's corner and widened by a region's half diagonal, reaches past the keep radius, and needs a scene
larger than the sensor's range (scene `random`, seed 37: a walk along the walls of a 7.6 x 7.3 m room).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from frame_record import device_mb, draw_plot, rss_mb  # noqa: E402

COLUMNS = ("frame", "seconds", "host_rss_mb", "device_mb", "surfels", "triangles", "offloaded", "on_disk",
           "moved_out", "restored", "spill_files")
SLOPE_FRAMES = 2000  # the summary's RSS slope is fitted over this many last frames
FLOAT_COLUMNS = {"seconds", "host_rss_mb", "device_mb"}


#: the lines of memory.png: (label, record key, BGR colour)
PLOT_SERIES = [("host RSS MiB", "host_rss_mb", (200, 60, 0)), ("device pool MiB", "device_mb", (0, 0, 200)),
               ("surfels on device", "surfels", (0, 150, 0)), ("surfels off device", "offloaded", (150, 0, 150))]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=3000)
    p.add_argument("--width", type=int, default=24)
    p.add_argument("--height", type=int, default=18)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--scene", default="room")
    p.add_argument("--seed", type=int, default=0, help="source.seed: for scene random, the room")
    p.add_argument("--max-depth", type=float, default=20.0, help="source.max_depth: metres of depth the sensor sees")
    # At 24x18 pixels a pixel spans about 15 cm at 3 m: a finer mesh is not to be had, and surfels capped
    # well below a pixel's footprint (mapping.max_scale = max_edge / 4) would leave gaps that every view refills.
    p.add_argument("--max-edge", type=float, default=0.6, help="meshing.max_edge in metres (coarse: low resolution)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--device-budget-mb", type=float, default=None, help="move frozen regions off the device past this")
    p.add_argument("--host-budget-mb", type=float, default=None, help="spill moved regions to disk past this")
    p.add_argument("--keep-radius", type=float, default=4.0,
                   help="with a device budget: frozen regions farther than this (metres) from the camera may move")
    p.add_argument("--max-seconds", type=float, default=None, help="stop after this long (the record is kept)")
    p.add_argument("--out", default="out/long_scan")
    args = p.parse_args(argv)

    from warpgs.api import Reconstructor
    from warpgs.config import config_from_dict
    from warpgs.device import resolve_device
    from warpgs.sources import open_source

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    focal = 0.8 * args.width
    memory = {}
    if args.device_budget_mb is not None:
        memory = {"device_budget_mb": args.device_budget_mb, "host_budget_mb": args.host_budget_mb,
                  "keep_radius": args.keep_radius, "spill_folder": str(out / "spill")}
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": args.scene, "seed": args.seed,
                                       "max_frames": args.frames, "max_depth": args.max_depth,
                                       "intrinsics": {"width": args.width, "height": args.height, "fx": focal,
                                                      "fy": focal, "cx": (args.width - 1) / 2,
                                                      "cy": (args.height - 1) / 2}},
                            "mapping": {"iterations": args.iterations}, "meshing": {"max_edge": args.max_edge},
                            "memory": memory})
    # The farthest a region still in view can be: depth max_depth at the image's corner, then to the centre of
    # a region (a cube of meshing.chunk_size) the point lies in.
    corner = np.hypot((args.width - 1) / 2, (args.height - 1) / 2) / focal
    reach = args.max_depth * np.hypot(1.0, corner) + np.sqrt(3) / 2 * cfg.meshing.chunk_size
    if memory and reach > args.keep_radius:
        print(f"long_scan: note: regions up to {reach:.1f} m away are in view, past --keep-radius "
              f"{args.keep_radius} m: they may leave the device while seen (lower --max-depth)", file=sys.stderr)
    device = resolve_device(args.device)
    rec = Reconstructor(cfg, device=device)
    # Per-frame figures go into one preallocated array, so the record itself does not grow the memory it
    # measures (a dict per frame would add about 1 kB per frame); memory.json is rewritten every 500 frames.
    table = np.full((args.frames, len(COLUMNS)), np.nan)
    count = 0
    start = time.perf_counter()

    def record(row) -> dict:
        return {k: (None if np.isnan(v) else (float(v) if k in FLOAT_COLUMNS else int(v)))
                for k, v in zip(COLUMNS, row)}

    def rss_slope() -> float:
        """kB per frame, least squares over the last SLOPE_FRAMES frames (all of them in a shorter scan)."""
        last = table[max(0, count - SLOPE_FRAMES):count]
        if len(last) < 2:
            return 0.0
        return float(np.polyfit(last[:, 0], last[:, COLUMNS.index("host_rss_mb")], 1)[0] * 1024)

    def save():
        last, column = record(table[count - 1]), dict(zip(COLUMNS, table[:count].T))
        summary = {"frames": count, "device": str(device), "width": args.width, "height": args.height,
                   "iterations": args.iterations, "scene": args.scene, "seed": args.seed,
                   "max_depth": args.max_depth, "device_budget_mb": args.device_budget_mb,
                   "host_budget_mb": args.host_budget_mb, "keep_radius": args.keep_radius, "reach_m": float(reach),
                   "seconds": time.perf_counter() - start,
                   "peak_host_rss_mb": float(column["host_rss_mb"].max()),
                   "final_host_rss_mb": last["host_rss_mb"], "final_surfels": last["surfels"],
                   "final_triangles": last["triangles"], "rss_slope_kb_per_frame": rss_slope(),
                   "spill_files": len(rec.spilled_files()),
                   "spill_mb": sum(p.stat().st_size for p in rec.spilled_files() if p.is_file()) / 2**20}
        if last["device_mb"] is not None:
            summary["peak_device_mb"] = float(np.nanmax(column["device_mb"]))
            summary["final_device_mb"] = last["device_mb"]
        # Written row by row: the whole record as a list of dicts and one string would take memory in step with
        # the frames so far, and the allocator keeps it, so RSS would rise at every save (1.5 kB per frame).
        tmp = out / ".memory.json.tmp"
        with open(tmp, "w") as f:
            f.write('{"summary": ' + json.dumps(summary, indent=1) + ',\n "per_frame": [')
            for i, row in enumerate(table[:count]):
                f.write((",\n  " if i else "\n  ") + json.dumps(record(row)))
            f.write("\n ]\n}\n")
        os.replace(tmp, out / "memory.json")
        return summary

    for frame in open_source(cfg.source, device=device):
        t = time.perf_counter()
        rec.step(frame)
        counts = rec.counts()
        offload = rec._mapper.offload
        off = offload.counts() if offload is not None else {"host": 0, "disk": 0}
        held = off["host"] + off["disk"]
        moved = offload.moved_out if offload is not None else 0
        dev = device_mb(device)
        # surfels leave the store off the device only by coming back: what came back is what left less what is out
        table[count] = (frame.index, time.perf_counter() - t, rss_mb(), np.nan if dev is None else dev,
                        counts.get("surfels_on_device", counts["surfels"]), counts["triangles"], held, off["disk"],
                        moved, moved - held, len(rec.spilled_files()))
        count += 1
        if count % 500 == 0:
            save()
            print(f"frame {frame.index}: {record(table[count - 1])}", file=sys.stderr, flush=True)
        if args.max_seconds is not None and time.perf_counter() - start > args.max_seconds:
            break
    summary = save()
    draw_plot([record(row) for row in table[:count]], PLOT_SERIES, out / "memory.png")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
