"""A long synthetic scan with its memory recorded per frame: does memory stay bounded as the scan goes on?

    python tools/long_scan.py --frames 3000 --width 24 --height 18 --iterations 2 --device cpu --out out/long_scan
    python tools/long_scan.py --frames 3000 --device cuda:0 --device-budget-mb 500 --out out/long_scan_gpu

The built-in room's camera laps the room again and again (`source.max_frames` past one lap keeps lapping),
so a long scan revisits the same surfaces: a map whose memory keeps growing there is not bounded.
Per frame it records host RSS (MiB, current, from /proc), the device memory pool in use (MiB, CUDA only),
surfels on the device and, with --device-budget-mb, surfels moved to host memory / disk by
`warpgs.offload.SurfelOffload`, triangles and seconds per frame. It writes `memory.json` (rewritten every
500 frames, so a long run killed midway still leaves its record) and `memory.png` (drawn with OpenCV).

With a device budget the offload runs around `Reconstructor.step` (moved surfels keep their place in the mesh).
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

COLUMNS = ("frame", "seconds", "host_rss_mb", "device_mb", "surfels", "triangles", "offloaded", "on_disk")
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

    import warp as wp

    wp.config.quiet = True
    from warpgs.api import Reconstructor
    from warpgs.config import config_from_dict
    from warpgs.device import resolve_device
    from warpgs.offload import SurfelOffload
    from warpgs.sources import open_source

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    focal = 0.8 * args.width
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": args.scene, "max_frames": args.frames,
                                       "intrinsics": {"width": args.width, "height": args.height, "fx": focal,
                                                      "fy": focal, "cx": (args.width - 1) / 2,
                                                      "cy": (args.height - 1) / 2}},
                            "mapping": {"iterations": args.iterations}, "meshing": {"max_edge": args.max_edge}})
    device = resolve_device(args.device)
    rec = Reconstructor(cfg, device=device)
    offload = None
    if args.device_budget_mb is not None:
        offload = SurfelOffload(device_budget_mb=args.device_budget_mb, host_budget_mb=args.host_budget_mb,
                                spill_folder=out / "spill", keep_radius=args.keep_radius,
                                region_size=cfg.meshing.chunk_size)
    # Per-frame figures go into one preallocated array, so the record itself does not grow the memory it
    # measures (a dict per frame would add about 1 kB per frame); memory.json is rewritten every 500 frames.
    table = np.full((args.frames, len(COLUMNS)), np.nan)
    count = 0
    start = time.perf_counter()

    def records() -> list[dict]:
        return [{k: (None if np.isnan(v) else (float(v) if k in FLOAT_COLUMNS else int(v)))
                 for k, v in zip(COLUMNS, row)} for row in table[:count]]

    def save():
        rows = records()
        summary = {"frames": count, "device": str(device), "width": args.width, "height": args.height,
                   "iterations": args.iterations, "device_budget_mb": args.device_budget_mb,
                   "seconds": time.perf_counter() - start,
                   "peak_host_rss_mb": max(r["host_rss_mb"] for r in rows),
                   "final_host_rss_mb": rows[-1]["host_rss_mb"], "final_surfels": rows[-1]["surfels"],
                   "final_triangles": rows[-1]["triangles"]}
        if rows[-1]["device_mb"] is not None:
            summary["peak_device_mb"] = max(r["device_mb"] for r in rows)
            summary["final_device_mb"] = rows[-1]["device_mb"]
        tmp = out / ".memory.json.tmp"
        tmp.write_text(json.dumps({"summary": summary, "per_frame": rows}, indent=1))
        os.replace(tmp, out / "memory.json")
        return summary

    for frame in open_source(cfg.source, device=device):
        t = time.perf_counter()
        if offload is not None and rec._mapper is not None:
            offload.before_step(rec._mapper, frame.T_wc)
        rec.step(frame)
        if offload is not None:
            offload.after_step(rec._mapper, frame.T_wc)
        counts = rec.counts()
        off = offload.counts() if offload is not None else {"host": 0, "disk": 0}
        dev = device_mb(device)
        table[count] = (frame.index, time.perf_counter() - t, rss_mb(), np.nan if dev is None else dev,
                        counts["surfels"], counts["triangles"], off["host"] + off["disk"], off["disk"])
        count += 1
        if count % 500 == 0:
            save()
            print(f"frame {frame.index}: {records()[-1]}", file=sys.stderr, flush=True)
        if args.max_seconds is not None and time.perf_counter() - start > args.max_seconds:
            break
    summary = save()
    draw_plot(records(), PLOT_SERIES, out / "memory.png")
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
