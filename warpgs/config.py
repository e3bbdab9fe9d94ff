"""Scene files: a typed schema whose defaults are the paper's parameters, and a loader whose errors
name the file, the key path, the bad value and what was expected."""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from . import scenes
from .errors import ConfigError
from .overrides import apply_overrides

__all__ = [
    "Intrinsics",
    "SourceConfig",
    "MappingConfig",
    "MeshingConfig",
    "OutputConfig",
    "MemoryConfig",
    "Config",
    "load_config",
    "config_from_dict",
    "read_scene_file",
    "builtin_scene_path",
    "scene_file",
]

VIEWER_MAX_SURFELS = 100_000  # output.viewer_max_surfels: a room at the default spacing; the viewer stays fluid
SOURCE_TYPES = ("synthetic", "replica", "tum", "redwood", "scannetpp")


def _range(lo=None, hi=None, lo_open=False):
    """Field metadata: the value must lie in [lo, hi] (or (lo, hi] with lo_open)."""
    return {"range": (lo, hi, lo_open)}


@dataclass
class Intrinsics:
    """Pinhole camera in pixels; overrides a format's built-in intrinsics."""

    width: int = field(metadata=_range(1))
    height: int = field(metadata=_range(1))
    fx: float = field(metadata=_range(0, lo_open=True))
    fy: float = field(metadata=_range(0, lo_open=True))
    cx: float = field()
    cy: float = field()


@dataclass
class SourceConfig:
    """Where frames come from.

    type: synthetic | replica | tum | redwood | scannetpp. path: the dataset folder (not for synthetic).
    scene: the built-in procedural scene for `synthetic`. stride: use every n-th frame.
    max_frames: stop after this many frames (after the stride). depth_scale: depth-image units per metre
    (the format's default when omitted). intrinsics: override the format's camera.
    on_bad_frame: error (stop with a message) or skip (warn and go on).
    min_depth / max_depth: metres; depth outside is ignored, and a frame with none inside is a bad frame.
    depth_noise: synthetic only, add realistic sensor noise. seed: synthetic only, for noise and texture, and for
    scene `random` also the room (>= 0: warpgs.scenes.random_room).
    """

    type: Literal["synthetic", "replica", "tum", "redwood", "scannetpp"]
    path: str | None = None
    scene: str = "room"
    stride: int = field(default=1, metadata=_range(1))
    max_frames: int | None = field(default=None, metadata=_range(1))
    depth_scale: float | None = field(default=None, metadata=_range(0, lo_open=True))
    intrinsics: Intrinsics | None = None
    on_bad_frame: Literal["error", "skip"] = "error"
    min_depth: float = field(default=0.1, metadata=_range(0))
    max_depth: float = field(default=20.0, metadata=_range(0, lo_open=True))
    depth_noise: bool = False
    seed: int = 0


@dataclass
class MappingConfig:
    """Online mapping (paper §3.2-3.3, §4.1). window/iterations default to 6/50, and to 3/75 for ScanNet++.

    lambda_*: loss weights (eq. 4-7). knn / init_scale: eq. 1 (scale = init_scale x the largest distance to
    the knn nearest new points, searched within knn_radius metres). n_obs / eps_gs: a region freezes once its
    surfels were observed n_obs times on average and its mean per-pixel loss is below eps_gs; a frozen region
    takes new (opaque) surfels only where the map shows no surface.
    add_depth_threshold: relative depth disagreement (of the sensor depth) above which an opaque surfel is added;
    add_color_threshold: mean absolute RGB residual above which a transparent one is added (opacity
    transparent_opacity). add_spacing: the smallest spacing (metres) of new surfel centres on a surface facing
    the camera: a pixel may add a surfel only where it starts a run of pixels that spans add_spacing at its depth
    (along each image axis), so the map's density, its surfel count and the mesh's vertex count follow the scene
    and not the image resolution; where one pixel spans more, every pixel may add. add_color_spacing: the same
    for transparent additions (default add_spacing): they carry texture finer than the surface's geometry needs,
    and never become mesh vertices. 0.005 with add_color_threshold 0.05 (chosen on studio at 640x480, every 5th
    frame: LPIPS 0.082 -> 0.080) gave room there SSIM 0.899 -> 0.902 and LPIPS 0.157 -> 0.148 for 9 % more surfels,
    but livingroom1 (real, every 3rd frame) 25.00 / 0.789 / 0.376 -> 25.11 / 0.790 / 0.381 for 36 % more: not the
    default (docs/results/cpu/color_spacing/). add_stride: at least every n-th pixel in each direction, whatever
    the depth.
    max_scale: largest surfel scale (metres) at creation and through optimisation; default a quarter of
    meshing.max_edge. Surfel centres are the mesh's vertices: where a few wide surfels cover a surface, their
    centres lie further apart than the triangulation connects and the mesh has holes there, so surfels are
    kept narrow enough that covering a surface takes centres the mesher can join.
    surfel_spacing: largest spacing (metres) of new surfel centres along the surface; default half of
    meshing.max_edge. A pixel's footprint on the surface grows with depth and, seen at a grazing angle, with
    1 / |cos| of the view angle: where it is wider, an opaque addition samples the footprint with up to
    max_subdivisions surfels along each image axis, at sub-pixel positions between its point and its
    neighbours' on the same surface (within add_depth_threshold in depth, normals agreeing as
    meshing.normal_consistency asks, the step along the tangent plane within that angle), so that the mesher
    joins surfaces seen only at grazing angles; and where it is more than 1.5 times as long along one image axis
    as along the other, along that axis as well, down to a sample per pixel of its block, so that the centres
    lie about as close across the rows of candidates as along them (kernels.additions.ANISOTROPY: the mesher
    joins nearest neighbours). Where the surface turns between neighbouring pixels by more
    than half that angle (up to 60 deg, along an arc through both oriented points: a thin pipe), the samples
    follow the arc with their normals turned in step, finely enough for the mesher's normal test.
    past_frames / past_share: earlier frames that left the window, kept in host memory (at most past_frames),
    and the share of the iterations that fit one of them instead of a window frame (every parameter but the
    positions: the window places surfels); 0 frames: the window alone, as the paper optimises. Without them
    the map forgets what view-dependent surfaces looked like from before (warpgs.mapping.keyframes; docs/RESULTS.md).
    A frame joins them where the camera moved past_min_move metres or turned past_min_turn degrees since the
    last one that joined. With memory budgets (memory.*) only past frames taken near the
    camera count, as regions farther than memory.keep_radius may be off the device.
    converge_tol / converge_every: fewer iterations once the frame's loss has converged: every converge_every-th
    iteration fits the newest frame, and after the second such one the frame's iterations end where the newest
    frame's loss fell by less than converge_tol (relative) since the one before; `iterations` stay the most.
    0: always `iterations`, the paper's.
    pixels_per_iteration: each iteration renders and fits a uniform random sample of the image's tiles holding
    at least this many pixels (the image terms then estimate the whole image's mean, unbiased), so an
    iteration's cost is bounded whatever the resolution; None, or a budget the image does not exceed: every
    pixel. coarse_share: the share of the iterations that, where the image exceeds that budget, fit every f-th pixel
    of the frame along both axes, for the smallest integer f that brings them within it, on a grid whose offset
    each iteration draws anew (so every pixel is sampled equally often, the estimate unbiased as the tiles'),
    rendering the whole frame so that every surfel in view takes a step (warpgs.mapping.coarse_fit); the others
    fit full-resolution tiles. Default 1.0: on studio at 640x480 every iteration on the grid fitted the views
    between the mapped ones better than 0.8 (docs/RESULTS.md). seed: the choice of keyframe per iteration, of
    the tiles sampled and of the coarse iterations.
    lambda_ssim: weight of a structural term lambda_ssim (1 - SSIM) beside the L1 colour term, as 3D Gaussian
    splatting adds it (warpgs.mapping.structure), on the iterations that render the whole image (those on the
    coarse grid, and every iteration of an image within pixels_per_iteration); 0: off, the paper's loss. Default
    0.2, 3D Gaussian splatting's: on studio at 640x480, every 5th frame, the held-out views went from 27.40 dB /
    SSIM 0.966 / LPIPS 0.096 with 0 to 27.44 / 0.968 / 0.082 with 0.2 and 27.41 / 0.968 / 0.081 with 0.4
    (docs/RESULTS.md).
    sh_degree: 0, each surfel's colour is the same from every side (the paper's); 1, it varies with the viewing
    direction by degree-1 spherical harmonics (3 x 3 coefficients a surfel, warpgs.arrays.SurfelCloud), for
    glossy surfaces; the files carry them (surfels.ply's f_rest, the ParticleField's coefficients). Default 0:
    on livingroom1 at 640x480 degree 1 gained 0.05 dB / 0.0025 SSIM / 0.005 LPIPS between the views, on the
    Lambertian studio nothing, for Adam's moments of the coefficients (72 bytes a surfel) and their steps; the
    coefficients and their gradients (72 bytes) are kept at either degree (docs/RESULTS.md).
    lowpass_px: sigma (pixels) of the screen-space low-pass filter of the renders the map is fitted with and
    rendered by, as in 2D Gaussian splatting: a surfel's weight at a pixel is the larger of its ray-plane
    Gaussian and a Gaussian of the pixel's distance to its projected centre, so one seen edge-on or smaller
    than a pixel still covers the pixels about its centre. 0: off, the default: 2D Gaussian splatting's 0.7 px
    blurred the built-in studio at 160x120, whose surfels span about a pixel (35 frames: held-out PSNR 31.26
    against 32.28 dB, training views 39.4 against 41.7 dB; docs/RESULTS.md), and at 640x480 as well (every 5th
    frame: 26.18 / 0.918 / 0.192 held out against 27.44 / 0.968 / 0.082, training views 31.2 against 35.4 dB).
    align_poses: before a frame is mapped, align its given pose to the map's surface (point-to-plane ICP of its
    depth, warpgs.mapping.pose_alignment), for recorded poses that drift. Default None: on for every source but
    the synthetic scenes, whose poses are exact (the paper maps the poses it is given). On livingroom1 at
    640x480, every 3rd frame, the views between the mapped ones went from 25.00 / 0.789 / 0.376 to
    26.29 / 0.818 / 0.348 (docs/RESULTS.md)."""

    window: int | None = field(default=None, metadata=_range(1))
    iterations: int | None = field(default=None, metadata=_range(0))
    lambda_color: float = field(default=0.8, metadata=_range(0))
    lambda_depth: float = field(default=1.0, metadata=_range(0))
    lambda_plane: float = field(default=0.05, metadata=_range(0))
    lambda_normal: float = field(default=0.2, metadata=_range(0))
    lambda_sparse: float = field(default=0.001, metadata=_range(0))
    lambda_ssim: float = field(default=0.2, metadata=_range(0))
    sh_degree: Literal[0, 1] = 0
    knn: int = field(default=4, metadata=_range(1, 16))
    init_scale: float = field(default=1.5, metadata=_range(0, lo_open=True))
    init_opacity: float = field(default=0.99, metadata=_range(0, 1, lo_open=True))
    transparent_opacity: float = field(default=0.1, metadata=_range(0, 1, lo_open=True))
    n_obs: int = field(default=10, metadata=_range(1))
    eps_gs: float = field(default=0.1, metadata=_range(0))
    add_depth_threshold: float = field(default=0.05, metadata=_range(0, lo_open=True))
    add_color_threshold: float = field(default=0.1, metadata=_range(0, lo_open=True))
    add_spacing: float = field(default=0.015, metadata=_range(0))
    add_color_spacing: float | None = field(default=None, metadata=_range(0))
    pixels_per_iteration: int | None = field(default=20000, metadata=_range(1))
    coarse_share: float = field(default=1.0, metadata=_range(0, 1))
    add_stride: int = field(default=1, metadata=_range(1))
    knn_radius: float = field(default=0.25, metadata=_range(0, lo_open=True))
    max_scale: float | None = field(default=None, metadata=_range(0, lo_open=True))
    surfel_spacing: float | None = field(default=None, metadata=_range(0, lo_open=True))
    max_subdivisions: int = field(default=4, metadata=_range(1, 16))
    past_frames: int = field(default=64, metadata=_range(0))
    past_share: float = field(default=0.3, metadata=_range(0, 1))
    past_min_move: float = field(default=0.05, metadata=_range(0))
    past_min_turn: float = field(default=5.0, metadata=_range(0))
    converge_tol: float = field(default=0.0, metadata=_range(0, 1))
    converge_every: int = field(default=10, metadata=_range(1))
    seed: int = 0
    lowpass_px: float = field(default=0.0, metadata=_range(0))
    align_poses: bool | None = None


@dataclass
class MeshingConfig:
    """Gaussian triangulation and local remeshing (paper §3.4, §4.1). Lengths in metres, angles in degrees.

    tau / opacity_min: the geometric set (eq. 8). tau_depth_exponent: tau holds at 1 m of depth and grows as
    depth to this power in each view (0: the same everywhere, the paper; 2: as the noise of structured-light and
    stereo depth sensors grows, so one setting suits near and far surfaces). k: neighbours setting the adaptive
    radius. normal_filter_passes: times each surfel normal is averaged with its neighbours' before the
    triangulation (a bilateral filter that steadies noisy normals; 0: off, the paper). chunk_size: the mesh
    chunks (and freezing regions). max_edge: no triangle edge is longer, so gaps wider than this stay open.
    max_hole_edges: the exported mesh's holes of up to this many edges are closed where faces no longer than
    max_edge and agreeing with their vertices' normals (normal_consistency) can fill them (warpgs.meshing.holes; the
    pinholes where neighbouring fans disagree; 0: left open, the paper). boundary_margin: the exported mesh's
    open boundary is carried outward by this many local edge lengths, the reach of the boundary surfels' cover
    beyond their centres (warpgs.meshing.margin; 0: the mesh ends at the centres, the paper). overlap: each frame's
    mesh update runs while the device optimises the next frame (on CUDA its kernels on a stream of their own),
    so the mesh trails the map by one frame until `Reconstructor.flush()`; the mesh is the same, only later."""

    tau: float = field(default=0.001, metadata=_range(0, lo_open=True))
    tau_depth_exponent: float = field(default=0.0, metadata=_range(0, 4))
    opacity_min: float = field(default=0.9, metadata=_range(0, 1))
    k: int = field(default=4, metadata=_range(1, 16))
    normal_consistency: float = field(default=0.9, metadata=_range(-1, 1))
    normal_filter_passes: int = field(default=2, metadata=_range(0, 8))
    min_angle_deg: float = field(default=10.0, metadata=_range(0, 60))
    remesh_iterations: int = field(default=3, metadata=_range(0))
    chunk_size: float = field(default=1.0, metadata=_range(0, lo_open=True))
    max_edge: float = field(default=0.1, metadata=_range(0, lo_open=True))
    max_hole_edges: int = field(default=12, metadata=_range(0, 64))
    boundary_margin: float = field(default=0.5, metadata=_range(0, 2))
    overlap: bool = False


@dataclass
class OutputConfig:
    """What a run writes. folder: output folder (default out/<scene file stem>).
    layer_every: a USD sublayer every this many frames (and one at the end).
    keep_checkpoint: keep checkpoint.npz (and the spilled surfels it names) after a run that finished.
    viewer: rerun streams the run to a Rerun viewer (one the run starts, or the one listening at `connect`, a
    rerun+http://HOST:PORT/proxy address) and records it to <folder>/run.rrd; record: true records it without a
    viewer (warpgs.io.viewer; both need the viewer extra, rerun-sdk). viewer_every: log every this many frames
    (the mesh changes in between come with the next logged frame). viewer_max_surfels: at most this many
    surfels are logged per logged frame (an even sample of the map beyond it)."""

    folder: str | None = None
    usd: bool = True
    ply: bool = True
    layer_every: int = field(default=10, metadata=_range(1))
    surfels_as_points: bool = False
    flatten: bool = False
    progress: bool = True
    keep_checkpoint: bool = False
    viewer: Literal["none", "rerun"] = "none"
    record: bool = False
    connect: str | None = None
    viewer_every: int = field(default=1, metadata=_range(1))
    viewer_max_surfels: int = field(default=VIEWER_MAX_SURFELS, metadata=_range(0))

    def uses_rerun(self) -> bool:
        """Whether the run logs to Rerun (a viewer, a recording or both)."""
        return self.viewer == "rerun" or self.record


@dataclass
class MemoryConfig:
    """Memory budgets (MiB, null for none). Past device_budget_mb, frozen regions farther than keep_radius
    metres from the camera move to host memory; past host_budget_mb, on to disk in spill_folder (default
    <output folder>/spill). They stay in the mesh and the exports, and come back when the camera returns."""

    device_budget_mb: float | None = field(default=None, metadata=_range(0, lo_open=True))
    host_budget_mb: float | None = field(default=None, metadata=_range(0, lo_open=True))
    keep_radius: float = field(default=4.0, metadata=_range(0, lo_open=True))
    spill_folder: str | None = None


@dataclass
class Config:
    """A whole scene file. Only `source` is required. `file` is what messages name: the scene file, with a note where
options were applied on top; `path` is the scene file (or folder) as given, whatever the options. `cpu_threads`: on
the CPU, how many cores the mapper's renders and optimizer steps share (warpgs.cpu_parts; default every core the
process may run on, at most 8; neighbour searches use as many)."""

    source: SourceConfig
    mapping: MappingConfig = field(default_factory=MappingConfig)
    meshing: MeshingConfig = field(default_factory=MeshingConfig)
    output: OutputConfig = field(default_factory=OutputConfig)
    memory: MemoryConfig = field(default_factory=MemoryConfig)
    device: str = "auto"
    cpu_threads: int | None = field(default=None, metadata=_range(1))
    name: str = "scene"
    file: str = field(default="<dict>", metadata={"internal": True})
    path: str = field(default="<dict>", metadata={"internal": True})

    def resolved_window(self) -> int:
        if self.mapping.window is not None:
            return self.mapping.window
        return 3 if self.source.type == "scannetpp" else 6

    def resolved_max_scale(self) -> float:
        return self.mapping.max_scale if self.mapping.max_scale is not None else self.meshing.max_edge / 4

    def resolved_surfel_spacing(self) -> float:
        return self.mapping.surfel_spacing if self.mapping.surfel_spacing is not None else self.meshing.max_edge / 2

    def resolved_color_spacing(self) -> float:
        spacing = self.mapping.add_color_spacing
        return spacing if spacing is not None else self.mapping.add_spacing

    def resolved_align_poses(self) -> bool:
        if self.mapping.align_poses is not None:
            return self.mapping.align_poses
        return self.source.type != "synthetic"

    def resolved_iterations(self) -> int:
        if self.mapping.iterations is not None:
            return self.mapping.iterations
        return 75 if self.source.type == "scannetpp" else 50

    def output_folder(self) -> Path:
        return Path(self.output.folder) if self.output.folder else Path("out") / self.name


def _describe_type(tp) -> str:
    origin = typing.get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        parts = [a for a in typing.get_args(tp) if a is not type(None)]
        return " or ".join(_describe_type(a) for a in parts) + " (or null)"
    if dataclasses.is_dataclass(tp):
        return "a mapping with keys " + ", ".join(f.name for f in _user_fields(tp))
    return {int: "an integer", float: "a number", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _user_fields(cls):
    return [f for f in dataclasses.fields(cls) if not f.metadata.get("internal")]


def _convert(value: Any, tp, file: str, key: str):
    """Check `value` against the annotation `tp` and return it converted; raise ConfigError otherwise."""

    def bad():
        raise ConfigError(file, key, f"got {value!r}, expected {_describe_type(tp)}")

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            try:
                return _convert(value, inner[0], file, key)
            except ConfigError as err:
                if err.key != key:  # the problem is deeper inside (e.g. source.intrinsics.fx): keep its message
                    raise
                bad()
        bad()
    if origin is Literal:
        if value in typing.get_args(tp):
            return value
        close = difflib.get_close_matches(str(value), [str(a) for a in typing.get_args(tp)], n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(file, key, f"got {value!r}, expected {_describe_type(tp)}{hint}")
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            bad()
        return _build(tp, value, file, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        bad()
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        bad()
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(file, key, f"got {value!r}, expected a finite number")
            return float(value)
        bad()
    if tp is str:
        if isinstance(value, str):
            return value
        bad()
    raise TypeError(f"unsupported schema type {tp!r}")


def _check_range(value, spec, file: str, key: str):
    if value is None:
        return
    lo, hi, lo_open = spec
    below = lo is not None and (value <= lo if lo_open else value < lo)
    above = hi is not None and value > hi
    if below or above:
        if lo is not None and hi is not None:
            expected = f"a value in {'(' if lo_open else '['}{lo}, {hi}]"
        elif lo is not None:
            expected = f"a value {'>' if lo_open else '>='} {lo}"
        else:
            expected = f"a value <= {hi}"
        raise ConfigError(file, key, f"got {value!r}, expected {expected}")


def _build(cls, data: dict, file: str, prefix: str):
    fields = {f.name: f for f in _user_fields(cls)}
    hints = typing.get_type_hints(cls)
    for name in data:
        if name not in fields:
            close = difflib.get_close_matches(str(name), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            where = f"{prefix}.{name}" if prefix else str(name)
            raise ConfigError(file, where, f"unknown key{hint}; allowed here: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(file, key, f"missing, expected {_describe_type(hints[name])}")
            continue
        value = _convert(data[name], hints[name], file, key)
        if "range" in f.metadata:
            _check_range(value, f.metadata["range"], file, key)
        kwargs[name] = value
    return cls(**kwargs)


def _check_device(device: str, file: str):
    if device in ("auto", "cpu", "cuda") or (device.startswith("cuda:") and device[5:].isdigit()):
        return
    raise ConfigError(file, "device", f"got {device!r}, expected auto, cpu, cuda or cuda:N")


def _check_source(src: SourceConfig, file: str, base: Path):
    if src.type == "synthetic":
        names = scenes.scene_names()
        if src.scene not in names:
            raise ConfigError(file, "source.scene", f"got {src.scene!r}, expected one of {', '.join(names)}")
        if src.scene == "random" and src.seed < 0:
            raise ConfigError(file, "source.seed", f"got {src.seed}, expected a value >= 0: the random room's number")
        return
    if src.path is None:
        raise ConfigError(file, "source.path", f"missing: a {src.type} source needs the dataset folder")
    path = Path(os.path.expanduser(src.path))
    if not path.is_absolute():
        path = (base / path).absolute()
    if not path.is_dir():
        raise ConfigError(file, "source.path", f"folder {str(path)!r} does not exist")
    src.path = str(path)


VIEWER_URL_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")


def _check_output(out: OutputConfig, file: str):
    """A viewer address Rerun can connect to, only with a viewer; and rerun-sdk installed where it is used (found,
    not imported: importing it is left to the run)."""
    import importlib.util

    if out.connect is not None:
        if out.viewer != "rerun":
            raise ConfigError(file, "output.connect", "needs output.viewer: rerun")
        if not out.connect.startswith(VIEWER_URL_SCHEMES):
            raise ConfigError(file, "output.connect", f"got {out.connect!r}, expected an address starting with "
                              f"{', '.join(VIEWER_URL_SCHEMES)} (e.g. rerun+http://127.0.0.1:9876/proxy)")
    if out.uses_rerun() and importlib.util.find_spec("rerun") is None:
        key = "output.viewer" if out.viewer == "rerun" else "output.record"
        raise ConfigError(file, key, "needs rerun-sdk, which is not installed: pip install 'warpgs[viewer]'")


def config_from_dict(data: Any, file: str = "<dict>", base: Path | None = None, name: str | None = None,
                     overrides: Mapping[str, Any] | None = None) -> Config:
    """Validate a parsed scene file. Relative data paths resolve against `base` (the file's folder). overrides:
    settings by dotted key ({"source.max_frames": 10}) put over the file's and checked like them
    (warpgs.overrides)."""
    if data is None:
        raise ConfigError(file, "", "the scene file is empty; it needs at least `source: {type: ..., path: ...}`")
    if not isinstance(data, dict):
        raise ConfigError(file, "", f"expected a mapping at the top level, got {type(data).__name__}")
    path = file
    if overrides:
        data, file = apply_overrides(data, overrides, file), f"{file} (with options)"
    data = dict(data)
    if name is not None:
        data.setdefault("name", name)
    cfg = _build(Config, data, file, "")
    cfg.file, cfg.path = file, path
    _check_device(cfg.device, file)
    _check_output(cfg.output, file)
    _check_source(cfg.source, file, base or Path.cwd())
    return cfg


def builtin_scene_path(name: str) -> Path:
    """The scene file shipped with warpgs for a built-in scene name (e.g. 'room', 'room_kinect'); a path that
    does not exist for other names."""
    return Path(scenes.__file__).resolve().parent / f"{Path(name).name}.yaml"


def scene_file(path: str | os.PathLike) -> Path:
    """The scene file at `path`, or the shipped one of the built-in scene of that name (room, studio_kinect, ...)."""
    path = Path(path)
    if not path.exists() and builtin_scene_path(str(path)).is_file():
        return builtin_scene_path(str(path))
    return path


def load_config(path: str | os.PathLike, overrides: Mapping[str, Any] | None = None) -> Config:
    """Read and validate a scene file, or the file of a built-in scene given by name ('room', 'studio', ...), with
    `overrides` by dotted key on top ({"source.max_frames": 10}); every problem raises ConfigError naming the file
    and key."""
    path = scene_file(path)
    return config_from_dict(read_scene_file(path), str(path), path.parent, name=path.stem, overrides=overrides)


def read_scene_file(path: Path) -> Any:
    """The parsed YAML of a scene file, not yet validated (ConfigError where it is missing or no YAML)."""
    import yaml

    if not path.is_file():
        raise ConfigError(str(path), "", "scene file does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        raise ConfigError(str(path), "", f"not valid YAML: {where}{getattr(exc, 'problem', exc)}") from None
    except UnicodeDecodeError:
        raise ConfigError(str(path), "", "not a text file") from None
    return data
