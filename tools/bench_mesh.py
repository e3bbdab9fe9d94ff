"""Gaussian-to-mesh benchmark: batch triangulation of a room's surfels and incremental store updates.

    python tools/bench_mesh.py --device cuda:0                 # 1M surfels, targets: < 0.5 s, < 10 ms/frame
    python tools/bench_mesh.py --device cpu --surfels 20000    # quick check
    python tools/bench_mesh.py --device cuda:0 --gpu-activity activity.json   # where the GPU time goes

Surfels are sampled from the six walls of a box room (jittered grid, spacing chosen so the room holds
`--surfels`). Batch: median wall time of `Triangulator.run` over `--runs` after one warm-up (includes
its three count read-backs). Incremental: the room's surfels are put into a MeshStore, then a camera-sized
window sweeps along the walls; each frame a tenth (--churn) of the surfels inside it are replaced by new
ones (as pruning and densification do) and the rest move by up to 0.2 mm along their normals (as the
optimizer moves them), and `MeshStore.update` runs; median per-frame time after warm-up frames.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

from warpgs.config import MeshingConfig
from warpgs.device import init_warp
from warpgs.meshing.mesh_store import MeshStore
from warpgs.meshing.triangulate import TriangulationOptions, Triangulator

sys.path.insert(0, str(Path(__file__).resolve().parent))
from profiling import GpuActivity, write_profile  # noqa: E402


def room_surfels(count: int, size=(5.0, 4.0, 2.6), jitter=0.3, seed=0):
    """Jittered-grid surfels on the inside of a box room; returns positions, normals, colours, spacing."""
    rng = np.random.default_rng(seed)
    sx, sy, sz = size
    area = 2 * (sx * sy + sx * sz + sy * sz)
    h = float(np.sqrt(area / count))
    pos, nrm = [], []
    for axis, (a, b) in enumerate(((sy, sz), (sx, sz), (sx, sy))):
        for side in (0.0, size[axis]):
            u, v = np.meshgrid(np.arange(0.5 * h, a, h), np.arange(0.5 * h, b, h), indexing="ij")
            uv = np.stack([u.ravel(), v.ravel()], 1) + rng.uniform(-jitter * h, jitter * h, (u.size, 2))
            p = np.empty((len(uv), 3))
            others = [i for i in range(3) if i != axis]
            p[:, axis] = side
            p[:, others[0]], p[:, others[1]] = uv[:, 0], uv[:, 1]
            n = np.zeros_like(p)
            n[:, axis] = 1.0 if side == 0.0 else -1.0
            pos.append(p)
            nrm.append(n)
    pos = np.concatenate(pos).astype(np.float32)
    return pos, np.concatenate(nrm).astype(np.float32), rng.uniform(0, 1, pos.shape).astype(np.float32), h


def bench_batch(device, pos, nrm, col, h, runs):
    options = TriangulationOptions(max_radius=3.0 * h)
    tri = Triangulator(device, options)
    arrays = [wp.array(a, dtype=wp.vec3, device=device) for a in (pos, nrm, col)]
    times = []
    for r in range(runs + 1):
        wp.synchronize_device(device)
        t = time.perf_counter()
        res = tri.run(*arrays)
        wp.synchronize_device(device)
        if r:
            times.append(time.perf_counter() - t)
    return float(np.median(times)), res.stats


def bench_incremental(device, pos, nrm, col, h, frames, window, churn, remesh=True, warmup=3, profiler=None):
    """The whole room is in the store; a window of `window` metres slides along the walls, and each frame
    the surfels inside it change as a mapping frame changes them: a `churn` fraction leaves the geometric
    set and as many new ones (fresh ids, re-sampled positions) join it, the rest move along their normals."""
    store = MeshStore(MeshingConfig(), device=device, max_edge=3.0 * h, remesh=None if remesh else False)
    ids = np.arange(len(pos))
    store.update(ids, pos, nrm, col)
    rng = np.random.default_rng(1)
    # Sweep the window centre along the room's perimeter at mid height, 5 cm per frame.
    lo, hi = pos.min(0), pos.max(0)
    perimeter = np.concatenate([np.linspace([lo[0], lo[1]], [hi[0], lo[1]], 100),
                                np.linspace([hi[0], lo[1]], [hi[0], hi[1]], 80)])
    times, touched = [], []
    current, next_id = pos.copy(), len(pos)
    for f in range(frames + warmup):
        cx, cy = perimeter[(5 * f) % len(perimeter)]
        centre = np.array([cx, cy, 0.5 * (lo[2] + hi[2])])
        inside = np.flatnonzero(np.all(np.abs(current - centre) < 0.5 * window, axis=1))
        replaced = inside[rng.random(len(inside)) < churn]
        removed = ids[replaced].copy()
        ids[replaced] = np.arange(next_id, next_id + len(replaced))
        next_id += len(replaced)
        tangent = rng.uniform(-0.3 * h, 0.3 * h, (len(replaced), 3)).astype(np.float32)
        tangent -= np.sum(tangent * nrm[replaced], axis=1, keepdims=True) * nrm[replaced]
        current[replaced] = pos[replaced] + tangent
        current[inside] += nrm[inside] * rng.uniform(-2e-4, 2e-4, (len(inside), 1)).astype(np.float32)
        wp.synchronize_device(device)
        t = time.perf_counter()
        args = (ids[inside], current[inside], nrm[inside], col[inside])
        if profiler is not None and f >= warmup:
            profiler.runcall(store.update, *args, removed=removed)
        else:
            store.update(*args, removed=removed)
        wp.synchronize_device(device)
        if f >= warmup:
            times.append(time.perf_counter() - t)
            touched.append(len(inside))
    return float(np.median(times)), int(np.median(touched)), len(store.mesh()[1])


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda:0")
    parser.add_argument("--surfels", type=int, default=1_000_000)
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--window", type=float, default=None,
                        help="side of the per-frame update window in metres (default: 100 spacings, at most 1 m)")
    parser.add_argument("--churn", type=float, default=0.1,
                        help="fraction of the window's surfels replaced per frame (a default-room run at "
                             "160x120 replaces about a tenth of the surfels in view per frame)")
    parser.add_argument("--no-remesh", action="store_true", help="skip the seam remeshing in the store")
    parser.add_argument("--profile", help="write the Python profile of the incremental frames after warm-up here")
    parser.add_argument("--gpu-activity",
                        help="write the GPU's busy time per update by kernel, copy and memset (JSON) here; these "
                             "frames run a second time, after the timed ones (CUDA devices only)")
    args = parser.parse_args(argv)
    init_warp()
    device = wp.get_device(args.device)
    if args.gpu_activity and not device.is_cuda:
        parser.error(f"--gpu-activity needs a CUDA device, not {device}")
    pos, nrm, col, h = room_surfels(args.surfels)
    batch_s, stats = bench_batch(device, pos, nrm, col, h, args.runs)
    window = args.window or float(min(100.0 * h, 1.0))
    profiler = cProfile.Profile() if args.profile else None
    inc_s, per_frame, faces = bench_incremental(device, pos, nrm, col, h, args.frames, window, args.churn,
                                                  remesh=not args.no_remesh, profiler=profiler)
    if profiler is not None:
        write_profile(profiler, Path(args.profile))
    if args.gpu_activity:
        activity = GpuActivity()
        bench_incremental(device, pos, nrm, col, h, args.frames, window, args.churn, remesh=not args.no_remesh,
                          profiler=activity)
        Path(args.gpu_activity).write_text(json.dumps(activity.report(), indent=2))
    report = {"device": str(device), "surfels": len(pos), "spacing_m": h, "batch_s": batch_s,
              "faces": stats["faces"], "candidate_faces": stats.get("candidate_faces"),
              "incremental_ms_per_frame": 1e3 * inc_s, "surfels_per_frame": per_frame, "churn": args.churn,
              "store_faces": faces,
              "seam_remesh": not args.no_remesh}
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
