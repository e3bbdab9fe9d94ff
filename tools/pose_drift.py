"""How far a recording's poses are off between two of its frames: point-to-plane ICP (Open3D) of one frame's depth
onto the other's, from the relative pose that the given poses imply; the correction ICP makes is their error.

    python tools/pose_drift.py --scene ../shared/data/livingroom1 --step 3 --pairs 18:186 24:168

--step N: every frame against the one N later, summarised (median, 90th percentile, largest); --pairs I:J: the
frames with those indices, each on its own (frames far apart in time that see the same surfaces show the
drift that accumulated between them). Prints one JSON record (and writes it to --out).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from baseline_tsdf import import_open3d  # noqa: E402
from scene_args import add_scene_arguments, load_scene, scene_frames  # noqa: E402
from tool_runs import command_line, run_tool, write_result  # noqa: E402

from warpgs.errors import ConfigError  # noqa: E402
from warpgs.mapping.pose_alignment import turn_degrees  # noqa: E402
from warpgs.sources import open_source  # noqa: E402


def _pair(text: str) -> tuple[int, int]:
    try:
        first, second = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}, expected two frame indices as I:J") from None
    return first, second


def _cloud(o3d, frame, voxel: float):
    """The frame's depth as an Open3D point cloud in its camera frame, thinned to `voxel`, with normals."""
    K = frame.K
    v, u = np.nonzero(frame.depth > 0)
    z = frame.depth[v, u].astype(np.float64)
    points = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=1)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points)).voxel_down_sample(voxel)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=30))
    return cloud


def correction(o3d, a, b, voxel: float, max_distance: float) -> tuple[float, float, float]:
    """(degrees, metres, ICP fitness) of the correction that point-to-plane ICP makes to the relative pose of
    frames a and b that their given camera-to-world poses imply."""
    given = np.linalg.inv(b.T_wc) @ a.T_wc  # a's camera -> b's camera
    fit = o3d.pipelines.registration.registration_icp(
        _cloud(o3d, a, voxel), _cloud(o3d, b, voxel), max_distance, given,
        o3d.pipelines.registration.TransformationEstimationPointToPlane(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=80))
    d = fit.transformation @ np.linalg.inv(given)
    return turn_degrees(d[:3, :3]), float(np.linalg.norm(d[:3, 3])), float(fit.fitness)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(p)
    p.add_argument("--step", type=int, help="every frame against the one this many indices later")
    p.add_argument("--pairs", type=_pair, nargs="*", default=[], help="frame index pairs I:J")
    p.add_argument("--voxel", type=float, default=0.01, help="point spacing for ICP in metres (default 0.01)")
    p.add_argument("--max-distance", type=float, default=0.05, help="ICP correspondence distance, metres")
    p.add_argument("--out", help="also write the record here (JSON)")
    args = p.parse_args(argv)
    if not args.step and not args.pairs:
        raise ConfigError("command line", "--step", "give --step N, --pairs I:J or both")
    o3d = import_open3d()
    cfg = load_scene(args)
    # what ICP needs of each frame (the colour is not kept)
    frames = {f.index: SimpleNamespace(depth=f.depth, K=f.K, T_wc=f.T_wc)
              for f, _ in scene_frames(cfg, args, open_source(cfg.source, device="cpu"))}
    record = {"command": command_line(), "pairs": []}
    for i, j in args.pairs:
        missing = [k for k in (i, j) if k not in frames]
        if missing:
            raise ConfigError("command line", "--pairs", f"frame {missing[0]} is not in the scene's frames")
        turn, shift, fitness = correction(o3d, frames[i], frames[j], args.voxel, args.max_distance)
        record["pairs"].append({"frames": [i, j], "turn_deg": turn, "shift_m": shift, "fitness": fitness})
    if args.step:
        steps = [correction(o3d, frames[i], frames[i + args.step], args.voxel, args.max_distance)[:2]
                 for i in sorted(frames) if i + args.step in frames]
        turns, shifts = np.array([s[0] for s in steps]), np.array([s[1] for s in steps])
        record["step"] = {"frames_apart": args.step, "pairs": len(steps),
                          **{f"turn_deg_{k}": float(f(turns)) for k, f in _SUMMARIES.items()},
                          **{f"shift_m_{k}": float(f(shifts)) for k, f in _SUMMARIES.items()}}
    print(write_result(Path(args.out), record) if args.out else record)
    return 0


_SUMMARIES = {"median": np.median, "p90": lambda x: np.percentile(x, 90), "max": np.max}

if __name__ == "__main__":
    run_tool(main)
