"""The scene options shared by the evaluation tools (bench.py, baseline_tsdf.py, score.py).

A scene is a scene file, a built-in scene name, or a Redwood / ICL-NUIM folder (one holding trajectory.log).
Options narrow it the same way in every tool, so a method and its baseline see the same frames and poses:
--frames (after --stride), --noise (synthetic depth noise), --width (smaller images: synthetic scenes render
at that size, real frames are resized with the intrinsics scaled), --holdout N (every N-th frame, positions
N-1, 2N-1, ..., is held back from mapping and only used to score renderings).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path

from warpgs.config import Config, builtin_scene_path, config_from_dict, read_scene_file
from warpgs.errors import ConfigError
from warpgs.overrides import SET_HELP, setting_argument
from warpgs.sources.frame import Frame

__all__ = ["add_scene_arguments", "load_scene", "scene_frames", "is_held_out"]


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
    parser.add_argument("--set", action="append", default=[], type=setting_argument, metavar="SECTION.KEY=VALUE",
                        help=SET_HELP)


def load_scene(args: argparse.Namespace) -> Config:
    """The scene's Config with the command-line options applied as the command line applies its own
    (warpgs.overrides: validated like a scene file)."""
    path = Path(args.scene)
    if path.is_dir():
        if not (path / "trajectory.log").is_file():
            raise ConfigError("command line", "--scene", f"folder {str(path)!r} has no trajectory.log (Redwood layout)")
        data = {"source": {"type": "redwood", "path": str(path.resolve())}}
        base, name = Path.cwd(), path.name
    else:
        if not path.exists():
            path = builtin_scene_path(args.scene)
            if not path.is_file():
                raise ConfigError("command line", "--scene",
                                  f"{args.scene!r} is no scene file, folder or built-in scene")
        data, base, name = read_scene_file(path), path.parent, path.stem
    if args.holdout == 1 or args.holdout < 0:
        raise ConfigError("command line", "--holdout", f"got {args.holdout}, expected 0 (none) or at least 2")
    overrides = dict(args.set)
    for key, value in (("source.max_frames", args.frames), ("source.stride", args.stride),
                       ("source.depth_noise", True if args.noise else None)):
        if value is not None:
            overrides[key] = value
    if args.noise:
        name += "_noisy"
    source = data.get("source") if isinstance(data, dict) else None
    if args.width is not None and isinstance(source, dict) and source.get("type") == "synthetic":
        overrides["source.intrinsics"] = _scaled_synthetic_camera(source.get("scene", "room"), args.width)
    return config_from_dict(data, str(path), base, name=name, overrides=overrides)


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
