"""The scene options shared by the evaluation tools (bench.py, baseline_tsdf.py, score.py).

A scene is a scene file, a built-in scene name, or a Redwood / ICL-NUIM folder (one holding trajectory.log).
Options narrow it the same way in every tool, so a method and its baseline see the same frames and poses:
--frames (after --stride), --noise (synthetic depth noise), --width (smaller images: synthetic scenes render
at that size, real frames are resized with the intrinsics scaled), --holdout N (every N-th frame, positions
N-1, 2N-1, ..., is held back from mapping and only used to score renderings).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
from collections.abc import Iterator
from pathlib import Path

import warp as wp

from warpgs.config import Config, builtin_scene_path, config_from_dict
from warpgs.errors import ConfigError, WarpgsError
from warpgs.evaluate import CULLING
from warpgs.frame import Frame

__all__ = ["add_scene_arguments", "load_scene", "scene_frames", "is_held_out", "score_held_out", "score_mesh_against",
           "run_tool", "write_result", "git_commit", "command_line"]


def _incidence_degrees(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0.0 < value <= 90.0:
        raise argparse.ArgumentTypeError(f"{text!r} is no angle in (0, 90] degrees")
    return value


def _positive_metres(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r} is no length in metres above 0")
    return value


def add_scene_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", required=True,
                        help="scene file (YAML), built-in scene name (room, studio) or a Redwood/ICL-NUIM folder")
    parser.add_argument("--frames", type=int, help="use at most this many frames (after --stride)")
    parser.add_argument("--stride", type=int, help="use every n-th frame of the sequence")
    parser.add_argument("--noise", action="store_true", help="synthetic scenes: Kinect-like depth noise")
    parser.add_argument("--width", type=int, help="image width in pixels (height and intrinsics scale with it)")
    parser.add_argument("--holdout", type=int, default=0,
                        help="hold back every N-th frame (positions N-1, 2N-1, ...) from mapping, "
                             "for rendering metrics")
    parser.add_argument("--culling", choices=CULLING, default="depth",
                        help="how ground truth no mapped camera saw is found: 'depth' (its depth against the "
                             "frame's, 5 cm; the results tables' method) or 'line_of_sight' (a ray cast against "
                             "the ground truth, 5 mm)")
    parser.add_argument("--max-incidence", type=_incidence_degrees, metavar="DEG",
                        help="with either culling, count only views that see the surface at most this obliquely "
                             "(degrees between its normal and the ray; default: any)")
    parser.add_argument("--front-facing", action="store_true",
                        help="with either culling, count only views from the side the ground truth's faces point "
                             "to (an oriented ground truth: outwards from objects, into rooms)")
    parser.add_argument("--tolerance", type=_positive_metres, metavar="M",
                        help="the culling's tolerance in metres (default 0.05 for 'depth', 0.005 for "
                             "'line_of_sight')")
    parser.add_argument("--set", action="append", default=[], type=_setting, metavar="SECTION.KEY=VALUE",
                        help="override a scene-file setting (VALUE read as YAML), e.g. "
                             "--set mapping.pixels_per_iteration=40000; may be repeated")


def _setting(text: str) -> tuple[str, str, object]:
    """'section.key=value' as (section, key, value), the value read as YAML; the config validates it."""
    import yaml

    name, sep, value = text.partition("=")
    section, dot, key = name.strip().partition(".")
    if not sep or not dot or not section or not key or "." in key:
        raise argparse.ArgumentTypeError(f"{text!r} is not SECTION.KEY=VALUE")
    try:
        return section, key, yaml.safe_load(value)
    except yaml.YAMLError:
        raise argparse.ArgumentTypeError(f"{text!r}: the value is not YAML") from None


def mesh_edges(faces) -> dict:
    """The mesh's open, non-manifold and flipped edge counts as record fields (mesh_open_edges, ...)."""
    from warpgs.evaluate import edge_topology

    return {f"mesh_{k}": v for k, v in edge_topology(faces).items()}


def score_mesh_against(ground_truth, vertices, faces, mapped, args, device) -> dict:
    """Mesh metrics of (vertices, faces) against the ground truth (vertices, faces) culled to what the mapped
    frames saw (args.culling), with the culling, the fraction of ground-truth samples seen and how much of the
    seen ground truth the mapped frames' depth samples came near (measured ratios: the same for every method)."""
    from warpgs.evaluate import GT_SAMPLES, measured_ratios, mesh_metrics, seen_ground_truth

    samples = getattr(args, "samples", GT_SAMPLES)
    options = {"max_incidence_deg": getattr(args, "max_incidence", None),
               "front_facing": getattr(args, "front_facing", False) or None,
               "tolerance": getattr(args, "tolerance", None)}
    options = {k: v for k, v in options.items() if v is not None}  # only those given
    seen, drawn = seen_ground_truth(*ground_truth, mapped, samples=samples, device=device, culling=args.culling,
                                    **options)
    named = {"tolerance": "culling_tolerance_m"}  # record fields: the options' names, tolerance with its unit
    return {"culling": args.culling, **{named.get(k, k): v for k, v in options.items()},
            **mesh_metrics(vertices, faces, *ground_truth, gt_points=seen, samples=samples, device=device),
            "ground_truth_seen_fraction": len(seen) / drawn, **measured_ratios(seen, mapped, device=device)}


def load_scene(args: argparse.Namespace) -> Config:
    """The scene's Config with the command-line options applied (validated like a scene file)."""
    import yaml

    path = Path(args.scene)
    if path.is_dir():
        if not (path / "trajectory.log").is_file():
            raise ConfigError("command line", "--scene", f"folder {str(path)!r} has no trajectory.log (Redwood layout)")
        data = {"source": {"type": "redwood", "path": str(path.resolve())}}
        file, base, name = str(path), Path.cwd(), path.name
    else:
        if not path.exists():
            path = builtin_scene_path(args.scene)
            if not path.is_file():
                raise ConfigError("command line", "--scene",
                                  f"{args.scene!r} is no scene file, folder or built-in scene")
        data, file, base, name = yaml.safe_load(path.read_text()) or {}, str(path), path.parent, path.stem
    source = data.setdefault("source", {})
    if args.frames is not None:
        source["max_frames"] = args.frames
    if args.stride is not None:
        source["stride"] = args.stride
    if args.noise:
        source["depth_noise"] = True
        name += "_noisy"
    if args.width is not None and source.get("type") == "synthetic":
        source["intrinsics"] = _scaled_synthetic_camera(source.get("scene", "room"), args.width)
    for section, key, value in getattr(args, "set", []):
        if not isinstance(data.setdefault(section, {}), dict):
            raise ConfigError("command line", "--set", f"{section!r} is no section of the scene file")
        data[section][key] = value
    cfg = config_from_dict(data, f"{file} (with command-line options)", base, name=name)
    if args.holdout == 1 or args.holdout < 0:
        raise ConfigError("command line", "--holdout", f"got {args.holdout}, expected 0 (none) or at least 2")
    return cfg


def _scaled_synthetic_camera(scene: str, width: int) -> dict:
    from warpgs.scenes import get_scene

    cam = get_scene(scene).camera
    s = width / cam["width"]
    return {"width": width, "height": max(1, round(cam["height"] * s)), "fx": cam["fx"] * s, "fy": cam["fy"] * s,
            "cx": (cam["cx"] + 0.5) * s - 0.5, "cy": (cam["cy"] + 0.5) * s - 0.5}


def _resized(frame: Frame, width: int) -> Frame:
    """The frame at `width` pixels: colour area-averaged, depth nearest (no mixed depths at edges), K scaled."""
    import cv2

    s = width / frame.width
    size = (width, max(1, round(frame.height * s)))
    K = frame.K.copy()
    K[0, 0] *= s
    K[1, 1] *= s
    K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
    rgb = cv2.resize(frame.rgb, size, interpolation=cv2.INTER_AREA)
    depth = cv2.resize(frame.depth, size, interpolation=cv2.INTER_NEAREST)
    return Frame(frame.index, frame.timestamp, rgb, depth, K, frame.T_wc, frame.files)


def is_held_out(position: int, holdout: int) -> bool:
    return holdout > 0 and position % holdout == holdout - 1


def scene_frames(cfg: Config, args: argparse.Namespace, source) -> Iterator[tuple[Frame, bool]]:
    """(frame, held_out) for every frame of the source, resized to --width for real data."""
    resize = args.width is not None and cfg.source.type != "synthetic"
    for position, frame in enumerate(source):
        if resize and frame.width != args.width:
            frame = _resized(frame, args.width)
        yield frame, is_held_out(position, args.holdout)


def score_held_out(out_dir: Path, frames: list[Frame], renders: list) -> dict:
    """Rendering metrics of the held-out frames (warpgs.image_metrics, over the pixels with sensor depth),
    keyed heldout_*; the renders and targets are kept in out_dir/heldout.npz for re-scoring."""
    import numpy as np

    from warpgs.image_metrics import mean_view_metrics

    if not frames:
        return {}
    targets, valid = [f.rgb for f in frames], [f.depth > 0 for f in frames]
    np.savez_compressed(out_dir / "heldout.npz", render=np.stack(renders), target=np.stack(targets),
                        valid=np.stack(valid), index=np.array([f.index for f in frames]))
    return {f"heldout_{k}": v for k, v in mean_view_metrics(renders, targets, valid).items()}


def run_tool(main) -> None:
    """Run a tool's main(); input errors end in one line on stderr and the error's exit code."""
    try:
        sys.exit(main())
    except WarpgsError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(err.exit_code)


def write_result(path: Path, result: dict | list) -> Path:
    from warpgs.pipeline import write_json

    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, result)
    return path


def git_commit() -> str:
    """The repository's HEAD commit (short), with '+dirty' if tracked files differ; 'unknown' outside git.
    WARPGS_COMMIT, when set, is taken as it is: for a copy of the tree whose .git is not the checkout's."""
    import os
    import subprocess

    if os.environ.get("WARPGS_COMMIT"):
        return os.environ["WARPGS_COMMIT"]
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def command_line() -> str:
    """The command that ran, for the results table."""
    import shlex

    return "python " + " ".join(shlex.quote(a) for a in sys.argv)


def write_profile(profiler: cProfile.Profile, path: Path) -> None:
    """The profile by own time, then the package's functions by cumulative time (waiting for the GPU shows up in
    the calls that read results back)."""
    with open(path, "w") as f:
        pstats.Stats(profiler, stream=f).sort_stats("tottime").print_stats(60)
        pstats.Stats(profiler, stream=f).sort_stats("cumtime").print_stats("warpgs", 60)


class GpuActivity:
    """Stands in for a cProfile.Profile (`runcall`): records the CUDA activity (kernels, copies, memsets) of each
    call with Warp's timing API and sums it by name."""

    def __init__(self):
        self.elapsed_ms: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.calls_made = 0

    def runcall(self, function, *args, **kwargs):
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        try:
            return function(*args, **kwargs)
        finally:
            for r in wp.timing_end():
                self.elapsed_ms[r.name] = self.elapsed_ms.get(r.name, 0.0) + r.elapsed
                self.calls[r.name] = self.calls.get(r.name, 0) + 1
            self.calls_made += 1

    def report(self) -> dict:
        """Per call: busy milliseconds in all, and each activity's milliseconds and count, largest first."""
        n = max(self.calls_made, 1)
        names = sorted(self.elapsed_ms, key=self.elapsed_ms.get, reverse=True)
        return {"busy_ms_per_call": sum(self.elapsed_ms.values()) / n,
                "per_call": {k: {"ms": self.elapsed_ms[k] / n, "count": self.calls[k] / n} for k in names}}
