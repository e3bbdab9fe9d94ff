"""End-to-end benchmark of one scene: speed, memory, output size and quality, as one JSON record.

    python tools/bench.py --scene room --device cuda:0 --holdout 8 --out out/bench/room
    python tools/bench.py --scene room --device cpu --frames 5 --width 64 --iterations 5   # quick check

Frames stream through a Reconstructor exactly as `python -m warpgs.run` does. Each stage of
Reconstructor.step is timed with the device synchronised before and after it (so stages do not hide
asynchronous work of the one before); per-frame figures are medians over the frames after `--warmup`
(the first frames compile kernels). Stages, milliseconds per frame:
  points       oriented point cloud of the frame (PointCloudBuilder.build)
  map_render   the map rendered from the new pose (the rest of Mapper.step besides the stages below)
  observe      observation counts; add: new surfels (with their knn scales); optimise: the iterations over
               the keyframe window; prune; residuals (eq. 8); freeze (converged regions)
  quality      the training-view render behind the run's PSNR figure
  mesh         the geometric set handed to the mesh store (includes store_update)
  store_update MeshStore.update: local re-triangulation and remeshing
With --overlap (meshing.overlap) each frame's mesh update runs during the next frame's optimise stage, on a
stream of its own on CUDA: the update (store_update and its part of mesh) is then timed without synchronising
the device (the host's time in it, which the optimise stage includes), the store's counts of a frame are those
of the update that ran during its step (the frame before's), and the last frame's update, run after the loop,
counts towards the last frame.
store_update_median: per-frame medians of the store's counts (sites, context: surfels re-triangulated around
them, faces_built, band_faces; widened: 1 where a second rebuild ran around the first one's gaps, with
widened_sites and widened_context), which the store_update time follows.
FPS is mapped frames over the summed step time (frame loading and rendering of held-out views excluded).
Memory: the Warp memory pool's high-water mark on CUDA (gpu_peak_mb) and the process's peak RSS; on CUDA also
what the frame source holds in the pool once opened (gpu_source_mb: a synthetic scene's renderer, about 490 MB at
1200x900, where a sensor's frames would take nothing) and the high-water mark less that (gpu_map_peak_mb: the
reconstruction's own). Afterwards mesh.ply and
surfels.ply are written (their sizes reported, and the mesh's open, non-manifold and flipped edges:
warpgs.eval.evaluate.edge_topology), the mesh is scored against the ground truth where the source
has one (warpgs.eval.evaluate, culled by the mapped frames), and held-out frames (--holdout) are rendered from
the final map (with mapping.align_poses, from their poses aligned to it as a mapped frame's would be) and scored
with PSNR / SSIM / LPIPS (warpgs.eval.image_metrics) over the pixels with sensor depth; the renders are kept in
heldout.npz; with mapping.align_poses the poses each frame was mapped or rendered at are in poses.npz (index,
T_wc). --neighbour-views scores the mapped frames beside them alike (neighbour_*, neighbour.npz): how well
the map fits the views it was fitted to, against those it was not. Per mapped frame, frames.json records the
frame's milliseconds and FPS, host RSS and device pool in use (MiB, after the frame), surfels and triangles, and
frames.png plots them against the frame index. --profile adds profile.txt, the Python profile of the frames after
--warmup (time spent waiting for the GPU shows up in the calls that read results back). --gpu-activity FILE
records the CUDA activity (kernels, copies, memsets) of those frames instead and writes the busy milliseconds
per frame by name to FILE (JSON); the timing itself slows the frames, so such a run's FPS is not a figure.
"""

from __future__ import annotations

import argparse
import cProfile
import functools
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

sys.path.insert(0, str(Path(__file__).resolve().parent))

from frame_record import device_mb, draw_plot, rss_mb  # noqa: E402
from profiling import GpuActivity, write_profile  # noqa: E402
from scene_args import add_scene_arguments, load_scene, scene_frames  # noqa: E402
from scoring import add_scoring_arguments, mesh_edges, score_held_out, score_mesh_against  # noqa: E402
from tool_runs import command_line, git_commit, run_tool, write_result  # noqa: E402

ALLOCATIONS_LISTED = 40  # per device in each --allocations report

# Mapper methods timed inside Mapper.step, and their stage names
MAPPER_STAGES = {"_observe": "observe", "_add": "add", "_optimise": "optimise", "_prune": "prune",
                 "_update_residuals": "residuals", "_freeze": "freeze"}


class StageTimer:
    """Milliseconds per named stage of the current frame; wraps bound methods of live objects."""

    def __init__(self, device):
        self.device = device
        self.frame: dict[str, float] = {}
        self.frames: list[dict[str, float]] = []

    def wrap(self, obj, attr: str, name: str, sync: bool = True):
        """Time obj.attr() as stage `name` (sync: with the device synchronised before and after); a method the
        code no longer has is left out of the figures."""
        inner = getattr(obj, attr, None)
        if inner is None:
            print(f"bench: no {type(obj).__name__}.{attr}: stage {name!r} not timed", file=sys.stderr)
            return

        @functools.wraps(inner)
        def timed(*args, **kwargs):
            if sync:
                wp.synchronize_device(self.device)
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                if sync:
                    wp.synchronize_device(self.device)
                self.frame[name] = self.frame.get(name, 0.0) + 1e3 * (time.perf_counter() - start)

        setattr(obj, attr, timed)

    def end_frame(self):
        f = self.frame
        inner = sum(f.get(name, 0.0) for name in MAPPER_STAGES.values())
        f["map_render"] = f.pop("mapper_step", 0.0) - inner
        self.frames.append(f)
        self.frame = {}

    def medians(self, skip: int) -> dict[str, float]:
        frames = self.frames[skip:] or self.frames
        keys = sorted({k for f in frames for k in f})
        return {k: float(np.median([f.get(k, 0.0) for f in frames])) for k in keys}


#: the lines of frames.png: (label, per-frame record key, BGR colour)
FRAME_SERIES = [("FPS", "fps", (0, 0, 200)), ("device pool MiB", "device_mb", (200, 60, 0)),
                ("host RSS MiB", "host_rss_mb", (150, 0, 150)), ("surfels", "surfels", (0, 150, 0)),
                ("triangles", "triangles", (0, 120, 200))]


def _memory_figures(peaks: dict[str, float], source_mb: float | None) -> dict[str, float]:
    """The peaks (warpgs.device.peak_memory_mb) and on CUDA the device peak less what the frame source held
    before the reconstruction started (its allocations stay for the run: a renderer's textures and buffers)."""
    figures = dict(peaks)
    if source_mb is not None and "gpu_peak_mb" in figures:
        figures["gpu_source_mb"] = source_mb
        figures["gpu_map_peak_mb"] = figures["gpu_peak_mb"] - source_mb
    return figures


def instrument(rec, timer: StageTimer):
    timer.wrap(rec._points, "build", "points")
    timer.wrap(rec._mapper, "step", "mapper_step")
    for method, name in MAPPER_STAGES.items():
        timer.wrap(rec._mapper, method, name)
    timer.wrap(rec._quality, "add", "quality")
    timer.wrap(rec, "_mesh_changes", "mesh")
    # an overlapped update runs beside the optimisation: a device sync around it would wait for that
    sync = not rec.config.meshing.overlap
    timer.wrap(rec, "_update_mesh", "mesh", sync=sync)
    timer.wrap(rec.store, "update", "store_update", sync=sync)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(p)
    add_scoring_arguments(p)
    p.add_argument("--device", default="auto", help="auto, cpu, cuda or cuda:N")
    p.add_argument("--iterations", type=int, help="mapping iterations per frame (default: the scene's)")
    p.add_argument("--warmup", type=int, default=3, help="frames left out of the per-frame medians")
    p.add_argument("--out", required=True,
                   help="output folder (bench.json, frames.json / .png, mesh.ply, surfels.ply, heldout.npz)")
    p.add_argument("--no-graphs", action="store_true",
                   help="launch each iteration's kernels one by one instead of replaying a captured graph (with "
                        "--gpu-activity: the kernels inside the iterations by name)")
    p.add_argument("--tile", type=int, help="the rasterizer's tile edge in pixels (default: the device's)")
    p.add_argument("--coarse-tile", type=int,
                   help="the coarse grid's rasterizer's tile edge in pixels (default: the device's), where the image "
                        "exceeds mapping.pixels_per_iteration")
    p.add_argument("--overlap", action="store_true",
                   help="meshing.overlap: each frame's mesh update runs while the device optimises the next frame")
    recorders = p.add_mutually_exclusive_group()
    recorders.add_argument("--profile", action="store_true",
                           help="also write profile.txt: the Python profile of the mapped frames (cProfile, "
                                "by own time)")
    recorders.add_argument("--gpu-activity", metavar="FILE",
                           help="write the GPU's busy time per frame by kernel, copy and memset here (JSON; CUDA only)")
    p.add_argument("--neighbour-views", action="store_true",
                   help="also score the final map on the mapped frames just before and after each held-out one "
                        "(neighbour_* keys, neighbour.npz): views it was fitted to, beside those it was not")
    p.add_argument("--renders-8bit", action="store_true",
                   help="keep the held-out renders and targets as 8-bit images (for a machine whose results "
                        "travel under a size limit; tools/score.py --renders scores them)")
    p.add_argument("--allocations", type=int, metavar="N",
                   help="every N mapped frames append Warp's report of the live allocations (largest first, by "
                        "call site) to allocations.txt; tracking slows allocation")
    args = p.parse_args(argv)
    # tracks what is allocated from here on, whether or not Warp was initialised before (as in the tests)
    with wp.ScopedMemoryTracker("bench", active=bool(args.allocations), print=False) as tracker:
        return _bench(p, args, tracker)


def _bench(p: argparse.ArgumentParser, args: argparse.Namespace, tracker: wp.ScopedMemoryTracker) -> int:
    from warpgs.api import Reconstructor
    from warpgs.device import peak_memory_mb, resolve_device
    from warpgs.io.export import write_mesh, write_surfels_ply
    from warpgs.sources import open_source

    commit = git_commit()  # of the code this run loads, before anything can change the tree
    cfg = load_scene(args)
    if args.iterations is not None:
        cfg.mapping.iterations = args.iterations
    cfg.meshing.overlap = cfg.meshing.overlap or args.overlap
    device = resolve_device(args.device)
    if args.gpu_activity and not device.is_cuda:
        p.error(f"--gpu-activity needs a CUDA device, not {device}")
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    source = open_source(cfg.source, device=device)
    source_mb = device_mb(device)  # before the reconstruction allocates anything
    rec = Reconstructor(cfg, device=device)
    timer = StageTimer(device)
    mapped, held_out, step_seconds, store_stats, per_frame = [], [], [], [], []
    profiler = cProfile.Profile() if args.profile else None
    recorder = GpuActivity() if args.gpu_activity else profiler
    neighbours, after_held_out = [], False  # with --neighbour-views: mapped frames next to held-out ones
    poses = {}  # by frame index, where each frame was mapped or rendered
    for frame, hold in scene_frames(cfg, args, source):
        if hold:
            held_out.append(frame)
            if args.neighbour_views and mapped and not (neighbours and neighbours[-1] is last_mapped):
                neighbours.append(last_mapped)
            after_held_out = True
            continue
        if args.neighbour_views and after_held_out:
            neighbours.append(frame)
        after_held_out, last_mapped = False, frame
        if rec.frames == 0:
            rec._ensure_size(frame)
            rec._mapper.use_graphs = not args.no_graphs
            if args.tile is not None:
                rec._mapper.raster.use_tile(args.tile)
            if args.coarse_tile is not None:
                if rec._mapper.coarse is None:
                    p.error(f"--coarse-tile: {frame.width}x{frame.height} fits mapping.pixels_per_iteration, "
                            "so there is no coarse grid")
                rec._mapper.coarse.raster.use_tile(args.coarse_tile)
            instrument(rec, timer)
        wp.synchronize_device(device)
        start = time.perf_counter()
        if recorder is not None and rec.frames >= args.warmup:
            recorder.runcall(rec.step, frame)
        else:
            rec.step(frame)
        wp.synchronize_device(device)
        step_seconds.append(time.perf_counter() - start)
        timer.end_frame()
        store_stats.append(dict(rec.store.stats))
        per_frame.append({"frame": frame.index, "ms": 1e3 * step_seconds[-1], "fps": 1.0 / step_seconds[-1],
                          "iterations": rec.last_stats.iterations, "host_rss_mb": rss_mb(),
                          "device_mb": device_mb(device), **rec.counts()})
        # what culling needs of a mapped frame; colour is not kept
        mapped.append(_DepthView(frame.depth, frame.K, frame.T_wc))
        poses[frame.index] = rec.last_pose
        print(f"frame {frame.index}: {1e3 * step_seconds[-1]:.0f} ms, {rec.counts()}", file=sys.stderr)
        if args.allocations and rec.frames % args.allocations == 0:
            with open(out_dir / "allocations.txt", "a") as report:
                report.write(f"# after mapped frame {rec.frames} (frame {frame.index}), {rec.counts()}\n")
                tracker.report(file=report, max_items=ALLOCATIONS_LISTED)

    if step_seconds:  # the update still waiting with meshing.overlap belongs to the last frame
        start = time.perf_counter()
        rec.flush()
        wp.synchronize_device(device)
        step_seconds[-1] += time.perf_counter() - start
        per_frame[-1].update(ms=1e3 * step_seconds[-1], fps=1.0 / step_seconds[-1], **rec.counts())
    warm = step_seconds[args.warmup:] or step_seconds
    if profiler is not None:
        write_profile(profiler, out_dir / "profile.txt")
    if args.gpu_activity:
        write_result(Path(args.gpu_activity), recorder.report())
    write_result(out_dir / "frames.json", per_frame)
    draw_plot(per_frame, FRAME_SERIES, out_dir / "frames.png")
    result = {
        "method": "warpgs",
        "scene": cfg.name,
        "device": f"{device} ({_device_name(device)})",
        "commit": commit,
        "command": command_line(),
        "settings": {"frames": len(mapped), "held_out": len(held_out), "stride": cfg.source.stride,
                     "width": mapped[0].depth.shape[1] if mapped else None,
                     "height": mapped[0].depth.shape[0] if mapped else None,
                     "iterations": cfg.resolved_iterations(), "window": cfg.resolved_window(),
                     "past_frames": cfg.mapping.past_frames, "past_share": cfg.mapping.past_share,
                     "converge_tol": cfg.mapping.converge_tol,
                     "depth_noise": cfg.source.depth_noise, "warmup": args.warmup,
                     "overlap": cfg.meshing.overlap,
                     "poses": "aligned" if cfg.resolved_align_poses() else "given",
                     "tile": rec._mapper.raster.tile if rec._mapper is not None else None,
                     "coarse_tile": rec._mapper.coarse.raster.tile
                     if rec._mapper is not None and rec._mapper.coarse is not None else None},
        "fps": len(step_seconds) / sum(step_seconds) if step_seconds else 0.0,
        "frame_ms_median": 1e3 * float(np.median(warm)) if warm else 0.0,
        # iterations run per frame, a mean: fewer than settings.iterations where frames converged
        "iterations_mean": float(np.mean([f["iterations"] for f in per_frame])) if per_frame else 0.0,
        "stage_ms_median": timer.medians(args.warmup),
        "store_update_median": _store_medians(store_stats[args.warmup:] or store_stats),
        **_memory_figures(peak_memory_mb(device), source_mb),
        **rec.counts(),
        **{f"train_{k}": v for k, v in rec.quality().items()},
    }
    finished = rec.store.finished_mesh()  # what a run writes as mesh.ply
    vertices, faces, normals, colors = finished.arrays()
    mesh_path = write_mesh(out_dir / "mesh.ply", vertices, faces, normals, colors)
    surfel_path = write_surfels_ply(out_dir / "surfels.ply", rec.surfels())
    result["hole_triangles"], result["margin_triangles"] = finished.hole_faces, finished.margin_faces
    result.update(mesh_edges(faces))
    result["mesh_mb"] = mesh_path.stat().st_size / 2**20
    result["surfels_mb"] = surfel_path.stat().st_size / 2**20
    gt = source.ground_truth_mesh()
    if gt is not None:
        result.update(score_mesh_against(gt, vertices, faces, mapped, args, device))
    # with mapping.align_poses a held-out view is rendered where its depth aligns to the map, as a mapped frame
    poses.update((f.index, rec.aligned_pose(f)) for f in held_out)
    renders = [rec.render(poses[f.index], f.K, f.width, f.height)[0] for f in held_out]
    result.update(score_held_out(out_dir, held_out, renders, eight_bit=args.renders_8bit))
    if cfg.resolved_align_poses():  # for tools/baseline_tsdf.py --poses
        np.savez(out_dir / "poses.npz", index=np.array(sorted(poses)), T_wc=np.array([poses[i] for i in sorted(poses)]))
    renders = [rec.render(rec.aligned_pose(f), f.K, f.width, f.height)[0] for f in neighbours]
    result.update(score_held_out(out_dir, neighbours, renders, "neighbour", eight_bit=args.renders_8bit))
    print(write_result(out_dir / "bench.json", result))
    return 0


def _store_medians(frames: list[dict]) -> dict[str, float]:
    """Per-frame medians of MeshStore.update's counts: sites (positions where surfels appeared, moved or left),
    context (surfels triangulated around them), faces_built, band_faces (handed to the seam remesher), widened,
    widened_sites and widened_context (the second rebuild around the first one's gaps)."""
    keys = sorted({k for f in frames for k in f})
    return {k: float(np.median([f.get(k, 0) for f in frames])) for k in keys}


class _DepthView:
    def __init__(self, depth, K, T_wc):
        self.depth, self.K, self.T_wc = depth, K, T_wc


def _device_name(device) -> str:
    return device.name if device.is_cuda else (platform.processor() or platform.machine())


if __name__ == "__main__":
    run_tool(main)
