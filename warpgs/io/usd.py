"""Incremental USD output of the map: a root stage whose sublayers grow as the reconstruction runs.

Layout of the output folder:
    scene.usda                  root: stage metrics, /World with its scopes, the sublayer list (newest first)
    layers/update_0007.usdc     one per update: new or changed mesh chunks and surfels, removed chunks made inactive
    layers/camera_path.usdc     the whole camera path so far, rewritten with every update that brings cameras

Prims:
    /World/Mesh/chunk_<id>      UsdGeom.Mesh, world coordinates, per-vertex normals and displayColor
    /World/Mesh/boundary_margin UsdGeom.Mesh, what the finished mesh adds along the chunks' open boundary: faces
                                closing small holes (warpgs.meshing.holes) and the strip along the rest
                                (warpgs.meshing.margin), written with the run's last layer
    /World/Surfels/chunk_<id>   UsdVol.ParticleField with the Gaussian surflet kernel (or UsdGeom.Points)
    /World/CameraPath           UsdGeom.Camera with a time-sampled transform, one time code per frame index

The camera path lives in a layer of its own because time samples do not merge across layers: the
strongest layer with samples for an attribute hides all samples of the weaker ones.

Every file is written under a temporary name in its destination folder and renamed over the final
name, and the root is rewritten last, so a stage opened at any moment composes only complete layers.
pxr is imported inside the functions that use it, so `import warpgs` does not load USD.
warpgs.io.usd_read reads the surfels of such a stage back.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from warpgs.arrays import MeshChunk, SurfelCloud
from warpgs.errors import ConfigError, DataError, WarpgsError
from warpgs.io.export import checked_mesh, checked_surfels, sh_dc_from_rgb, temporary_path

__all__ = ["StageWriter", "usd_quaternions", "quaternions_from_usd", "ROOT_NAME", "MESH_SCOPE", "MARGIN_PATH",
           "SURFEL_SCOPE", "CAMERA_PATH", "POINTS_ORIENTATIONS", "POINTS_SCALES"]

ROOT_NAME = "scene.usda"
LAYER_FOLDER = "layers"
CAMERA_LAYER_NAME = "camera_path.usdc"
MESH_SCOPE = "/World/Mesh"
MARGIN_PATH = f"{MESH_SCOPE}/boundary_margin"
SURFEL_SCOPE = "/World/Surfels"
CAMERA_PATH = "/World/CameraPath"

# OpenCV camera axes (x right, y down, z forward) -> USD camera axes (x right, y up, looking down -z).
_USD_CAMERA_FROM_OPENCV = np.diag([1.0, -1.0, -1.0, 1.0])
# USD measures focal length and apertures in the same lens unit, so only their ratio shapes the
# projection; a 36-unit horizontal aperture (a full-frame sensor, in mm) makes focalLength read as
# the familiar 35 mm-equivalent focal length.
_HORIZONTAL_APERTURE = 36.0
_CLIPPING_RANGE = (0.01, 1000.0)  # metres: USD's default near plane of 1 would clip indoor scenes
# The Gaussian surflet kernel keeps 99.7 % of its weight within 3 standard deviations (schema doc).
_EXTENT_SIGMAS = 3.0
# Points fallback: a disk as wide as the Gaussian's full width at half maximum, 2 sqrt(2 ln 2) sigma.
_FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
# Points fallback: per-point primvars that carry what Points cannot say, so read_surfels stays exact.
POINTS_ORIENTATIONS = "warpgs:orientations"
POINTS_SCALES = "warpgs:scales"


def usd_quaternions(rotations_xyzw: np.ndarray):
    """Nx4 (x, y, z, w) quaternions -> Vt.QuatfArray: the one place our quaternions become USD's.

    GfQuatf is built and printed real part first, Gf.Quatf(w, x, y, z), but stores its imaginary
    part before its real part, so an (x, y, z, w) float32 buffer is exactly an array of GfQuatf
    and needs no reordering here (the tests check GetReal() and GetImaginary() on written prims).
    """
    from pxr import Vt

    return Vt.QuatfArray.FromNumpy(np.ascontiguousarray(rotations_xyzw, dtype=np.float32).reshape(-1, 4))


def quaternions_from_usd(quaternions) -> np.ndarray:
    """Inverse of usd_quaternions: a Vt.QuatfArray or Vt.QuathArray -> Nx4 float32 (x, y, z, w)."""
    return np.asarray(quaternions, dtype=np.float32).reshape(-1, 4)


def _rotation_matrices(rotations_xyzw: np.ndarray) -> np.ndarray:
    """Nx4 unit (x, y, z, w) quaternions -> Nx3x3 rotation matrices (float64)."""
    x, y, z, w = (rotations_xyzw[:, i].astype(np.float64) for i in range(4))
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=1),
    ], axis=1)


def _extent(lower: np.ndarray, upper: np.ndarray):
    from pxr import Gf, Vt

    return Vt.Vec3fArray([Gf.Vec3f(*map(float, lower)), Gf.Vec3f(*map(float, upper))])


def _surfel_extent(cloud: SurfelCloud):
    """Axis-aligned box around every surfel's 3-sigma ellipse: half-width along world axis i is
    3 * |row i of R diag(s)|."""
    axes = _rotation_matrices(cloud.rotations) * cloud.scales[:, None, :].astype(np.float64)
    half = _EXTENT_SIGMAS * np.linalg.norm(axes, axis=2)
    return _extent((cloud.positions - half).min(axis=0), (cloud.positions + half).max(axis=0))


def _vec3f_array(values: np.ndarray):
    from pxr import Vt

    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(values, dtype=np.float32))


def _author_mesh(stage, path: str, chunk: MeshChunk) -> None:
    from pxr import UsdGeom, Vt

    vertices, faces, normals, colors = checked_mesh(chunk.vertices, chunk.faces, chunk.normals, chunk.colors, path)
    mesh = UsdGeom.Mesh.Define(stage, path)
    mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)  # counter-clockwise faces seen from the normals' side
    mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)  # a scanned triangle mesh, not a subdivision cage
    mesh.CreatePointsAttr(_vec3f_array(vertices))
    mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
    mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
    mesh.CreateNormalsAttr(_vec3f_array(normals))
    mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f_array(colors[:, :3]))
    mesh.CreateExtentAttr(_extent(vertices.min(axis=0), vertices.max(axis=0)))


def _author_particle_field(stage, path: str, cloud: SurfelCloud) -> None:
    """Surfels as a ParticleField: the Gaussian surflet kernel is a standard-deviation-1 Gaussian disk
    on the local XY plane, so orientation maps local Z to the surfel normal and scales are the
    standard deviations (s1, s2, s3) in metres, exactly as SurfelCloud holds them. Opacities are
    linear in [0, 1] and scales linear (not log), as the schema asks."""
    from pxr import UsdVol, Vt

    field = UsdVol.ParticleField.Define(stage, path)
    prim = field.GetPrim()
    UsdVol.ParticleFieldPositionAttributeAPI.Apply(prim).CreatePositionsAttr(_vec3f_array(cloud.positions))
    UsdVol.ParticleFieldOrientationAttributeAPI.Apply(prim).CreateOrientationsAttr(usd_quaternions(cloud.rotations))
    UsdVol.ParticleFieldScaleAttributeAPI.Apply(prim).CreateScalesAttr(_vec3f_array(cloud.scales))
    UsdVol.ParticleFieldOpacityAttributeAPI.Apply(prim).CreateOpacitiesAttr(Vt.FloatArray.FromNumpy(cloud.opacities))
    UsdVol.ParticleFieldKernelGaussianSurfletAPI.Apply(prim)
    # The DC coefficient c = (rgb - 0.5) / C0 as in 3DGS (the schema agrees: a particle without coefficients
    # shows the DC signal (0.5, 0.5, 0.5), i.e. c = 0), then for view-dependent colours the three of degree 1
    # in the schema's order (m = -1, 0, 1), 3DGS's: a block of (degree + 1)^2 per particle.
    blocks = [sh_dc_from_rgb(cloud.colors)[:, None]]
    if cloud.sh_rest is not None:
        blocks.append(cloud.sh_rest)
    radiance = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI.Apply(prim)
    radiance.CreateRadianceSphericalHarmonicsDegreeAttr(len(blocks) - 1)
    radiance.CreateRadianceSphericalHarmonicsCoefficientsAttr(
        _vec3f_array(np.concatenate(blocks, axis=1).reshape(-1, 3)))
    field.CreateExtentAttr(_surfel_extent(cloud))


def _author_points(stage, path: str, cloud: SurfelCloud) -> None:
    """Surfels as UsdGeom.Points for viewers without ParticleField: oriented disks one FWHM wide,
    coloured and translucent, plus primvars with the exact orientations and scales."""
    from pxr import Sdf, UsdGeom, Vt

    points = UsdGeom.Points.Define(stage, path)
    widths = Vt.FloatArray.FromNumpy(
        (_FWHM_PER_SIGMA * np.sqrt(cloud.scales[:, 0].astype(np.float64) * cloud.scales[:, 1])).astype(np.float32))
    positions = _vec3f_array(cloud.positions)
    points.CreatePointsAttr(positions)
    points.CreateNormalsAttr(_vec3f_array(cloud.normals()))
    points.CreateWidthsAttr(widths)
    points.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex).Set(_vec3f_array(cloud.colors))
    points.CreateDisplayOpacityPrimvar(UsdGeom.Tokens.vertex).Set(Vt.FloatArray.FromNumpy(cloud.opacities))
    primvars = UsdGeom.PrimvarsAPI(points)
    primvars.CreatePrimvar(POINTS_ORIENTATIONS, Sdf.ValueTypeNames.QuatfArray,
                           UsdGeom.Tokens.vertex).Set(usd_quaternions(cloud.rotations))
    primvars.CreatePrimvar(POINTS_SCALES, Sdf.ValueTypeNames.Float3Array,
                           UsdGeom.Tokens.vertex).Set(_vec3f_array(cloud.scales))
    points.CreateExtentAttr(UsdGeom.Points.ComputeExtent(positions, widths))


def _usd_camera_matrix(T_wc: np.ndarray):
    """Camera-to-world in OpenCV axes -> the Gf.Matrix4d of a USD camera (row-vector convention)."""
    from pxr import Gf

    return Gf.Matrix4d((np.asarray(T_wc, np.float64) @ _USD_CAMERA_FROM_OPENCV).T.tolist())


def _lens(K: np.ndarray, width: int, height: int) -> dict[str, float]:
    """Pinhole intrinsics (pixels) -> USD camera lens attributes. With aperture A per image width W:
    focalLength = fx A / W; the aperture offsets move the window centre onto the principal point
    (horizontal: (W/2 - cx), vertical: (cy - H/2) because USD's y points up), in aperture units."""
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    focal = fx * _HORIZONTAL_APERTURE / width
    vertical = focal * height / fy  # keeps non-square pixels: vertical aperture / focal = H / fy
    return {"focalLength": focal, "horizontalAperture": _HORIZONTAL_APERTURE, "verticalAperture": vertical,
            "horizontalApertureOffset": (0.5 * width - cx) * _HORIZONTAL_APERTURE / width,
            "verticalApertureOffset": (cy - 0.5 * height) * vertical / height}


def _checked_camera(camera) -> tuple[int, np.ndarray, np.ndarray, int, int]:
    try:
        frame, T_wc, K, width, height = camera
    except (TypeError, ValueError) as err:
        raise DataError(f"camera entries must be (frame, T_wc, K, width, height), got {camera!r}") from err
    T_wc, K = np.asarray(T_wc, np.float64), np.asarray(K, np.float64)
    if T_wc.shape != (4, 4) or K.shape != (3, 3) or not (np.isfinite(T_wc).all() and np.isfinite(K).all()):
        raise DataError(f"camera of frame {frame}: T_wc must be a finite 4x4 and K a finite 3x3 matrix")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or int(width) <= 0 or int(height) <= 0:
        raise DataError(f"camera of frame {frame}: focal lengths and image size must be positive")
    return int(frame), T_wc, K, int(width), int(height)


def _author_camera_path(stage, cameras: list) -> None:
    from pxr import Gf, UsdGeom

    camera = UsdGeom.Camera.Define(stage, CAMERA_PATH)
    camera.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    camera.CreateClippingRangeAttr(Gf.Vec2f(*_CLIPPING_RANGE))
    transform = camera.MakeMatrixXform()
    lens_attrs = {name: camera.GetPrim().GetAttribute(name) for name in _lens(np.eye(3), 1, 1)}
    for frame, T_wc, K, width, height in cameras:
        transform.Set(_usd_camera_matrix(T_wc), frame)
        for name, value in _lens(K, width, height).items():
            lens_attrs[name].Set(value, frame)


def _new_layer_stage(suffix: str, up_axis: str, frames_per_second: float):
    """An in-memory stage on an anonymous layer of the given format, with the stage metrics authored
    so that each layer opened on its own reads the same (and its time codes are not rescaled)."""
    from pxr import Sdf, Usd, UsdGeom

    stage = Usd.Stage.Open(Sdf.Layer.CreateAnonymous(suffix))
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdGeom.SetStageUpAxis(stage, up_axis)
    stage.SetTimeCodesPerSecond(frames_per_second)
    stage.SetFramesPerSecond(frames_per_second)
    return stage


def _export_layer(layer, path: Path) -> None:
    """Write a layer to path atomically: export under a temporary name with the same extension (which
    picks the file format), then os.replace."""
    tmp = temporary_path(path)
    try:
        ok = layer.Export(str(tmp))
    except Exception as err:  # pxr raises Tf.ErrorException with the reason
        ok, reason = False, str(err)
    else:
        reason = "USD could not export the layer"
    if ok:
        try:
            os.replace(tmp, path)
            return
        except OSError as err:
            reason = err.strerror or str(err)
    tmp.unlink(missing_ok=True)
    raise WarpgsError(f"{path}: cannot write: {reason}")


class StageWriter:
    """Writes the growing map as a USD stage in `folder`, one sublayer per update.

    folder: output folder (created). up_axis: "Z" or "Y", the world's up axis. surfels_as_points:
    write surfels as UsdGeom.Points instead of UsdVol.ParticleField (for viewers without ParticleField;
    one type only, so no viewer draws them twice). frames_per_second: time codes per second; the camera
    path uses the frame index as time code. A new writer writes an empty root at once; `reopen` continues
    a stage already on disk.
    """

    def __init__(self, folder, *, up_axis: str = "Z", surfels_as_points: bool = False,
                 frames_per_second: float = 30.0):
        self._open(folder, up_axis, surfels_as_points, frames_per_second, {}, ())
        self._write_root()

    @classmethod
    def reopen(cls, folder, layers: dict[int, str], cameras, *, up_axis: str = "Z", surfels_as_points: bool = False,
               frames_per_second: float = 30.0) -> StageWriter:
        """A writer that takes over the stage in `folder` (a resumed run), given what `layers` and `cameras` of
        the writer that wrote it returned. The root stays as it is until the next update, instead of an empty
        root that would briefly list no layers."""
        writer = cls.__new__(cls)
        writer._open(folder, up_axis, surfels_as_points, frames_per_second, layers, cameras)
        return writer

    def _open(self, folder, up_axis, surfels_as_points, frames_per_second, layers, cameras) -> None:
        if up_axis not in ("Y", "Z"):
            raise ConfigError(str(folder), "up_axis", f"expected 'Y' or 'Z', got {up_axis!r}")
        if not frames_per_second > 0:
            raise ConfigError(str(folder), "frames_per_second", f"must be positive, got {frames_per_second}")
        self.folder = Path(folder)
        self.up_axis = up_axis
        self.surfels_as_points = surfels_as_points
        self.frames_per_second = float(frames_per_second)
        self._layers: dict[int, str] = {int(k): v for k, v in layers.items()}  # update index -> path from the root
        self._cameras: dict[int, tuple] = {c[0]: c for c in cameras}  # frame index -> checked camera
        try:
            (self.folder / LAYER_FOLDER).mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise WarpgsError(f"{self.folder}: cannot create the output folder: {err.strerror or err}") from err

    @property
    def layers(self) -> dict[int, str]:
        """The sublayers on the stage: update index -> path relative to the root."""
        return dict(self._layers)

    @property
    def cameras(self) -> list[tuple]:
        """The cameras on the stage's camera path, (frame index, T_wc, K, width, height), in frame order."""
        return [self._cameras[i] for i in sorted(self._cameras)]

    @property
    def root_path(self) -> Path:
        return self.folder / ROOT_NAME

    def write_update(self, update_index: int, chunks: dict[int, MeshChunk], removed=(),
                     surfels: dict[int, SurfelCloud] | None = None, cameras=(),
                     margin: MeshChunk | None = None) -> Path:
        """Write one update as `layers/update_<index>.usdc` and put it on top of the root's sublayers.

        chunks: new or changed mesh chunks by id (only these are written; an empty chunk is made
        inactive). removed: ids of mesh chunks to make inactive. surfels: the surfels of changed
        chunks by chunk id (an empty cloud makes that chunk's surfel prim inactive). cameras:
        (frame index, T_wc 4x4 camera-to-world in OpenCV axes, K 3x3 pixels, width, height) tuples
        appended to the camera path. margin: the boundary margin of the whole mesh (an empty one makes its
        prim inactive; None leaves it as the layers below have it). Writing an update index again replaces
        that layer. Returns the path of the layer written.
        """
        if int(update_index) < 0:
            raise DataError(f"update index must be non-negative, got {update_index}")
        update_index = int(update_index)
        cameras = [_checked_camera(camera) for camera in cameras]
        stage = _new_layer_stage(".usdc", self.up_axis, self.frames_per_second)
        for chunk_id, chunk in sorted(chunks.items()):
            path = f"{MESH_SCOPE}/chunk_{int(chunk_id)}"
            if len(chunk.faces):
                _author_mesh(stage, path, chunk)
            self._set_active(stage, path, len(chunk.faces) > 0)
        for chunk_id in sorted(int(i) for i in removed):
            self._set_active(stage, f"{MESH_SCOPE}/chunk_{chunk_id}", False)
        if margin is not None:
            if len(margin.faces):
                _author_mesh(stage, MARGIN_PATH, margin)
            self._set_active(stage, MARGIN_PATH, len(margin.faces) > 0)
        author_surfels = _author_points if self.surfels_as_points else _author_particle_field
        for chunk_id, cloud in sorted((surfels or {}).items()):
            path = f"{SURFEL_SCOPE}/chunk_{int(chunk_id)}"
            cloud = checked_surfels(cloud, path)
            if len(cloud):
                author_surfels(stage, path, cloud)
            self._set_active(stage, path, len(cloud) > 0)

        name = f"update_{update_index:04d}.usdc"
        layer_path = self.folder / LAYER_FOLDER / name
        _export_layer(stage.GetRootLayer(), layer_path)
        if cameras:
            self._cameras.update((camera[0], camera) for camera in cameras)
            self._write_camera_layer()
        self._layers[update_index] = f"./{LAYER_FOLDER}/{name}"
        self._write_root()
        return layer_path

    def finish(self, flatten: bool = False, *, flat_name: str = "scene_flat.usdc") -> Path:
        """Rewrite the root and, with flatten, compose the whole layer stack into one file
        `flat_name` (.usdc or .usda) beside it. Returns the flattened file, else the root."""
        self._write_root()
        if not flatten:
            return self.root_path
        from pxr import Usd

        stage = Usd.Stage.Open(str(self.root_path))
        stage.Reload()  # layers this process already holds open may predate the latest files
        flat_path = self.folder / flat_name
        _export_layer(stage.Flatten(), flat_path)
        return flat_path

    @staticmethod
    def _set_active(stage, path: str, active: bool) -> None:
        # Authored explicitly also when true: a chunk made inactive by an older layer and written
        # again must override that older opinion.
        stage.OverridePrim(path).SetActive(active)

    def _write_camera_layer(self) -> None:
        stage = _new_layer_stage(".usdc", self.up_axis, self.frames_per_second)
        _author_camera_path(stage, [self._cameras[frame] for frame in sorted(self._cameras)])
        _export_layer(stage.GetRootLayer(), self.folder / LAYER_FOLDER / CAMERA_LAYER_NAME)

    def _write_root(self) -> None:
        """The root through the Sdf API: no stage is composed while its sublayers change."""
        from pxr import Sdf

        layer = Sdf.Layer.CreateAnonymous(".usda")
        layer.pseudoRoot.SetInfo("metersPerUnit", 1.0)
        layer.pseudoRoot.SetInfo("upAxis", self.up_axis)
        layer.defaultPrim = "World"
        layer.timeCodesPerSecond = self.frames_per_second
        layer.framesPerSecond = self.frames_per_second
        if self._cameras:
            layer.startTimeCode, layer.endTimeCode = float(min(self._cameras)), float(max(self._cameras))
        world = Sdf.PrimSpec(layer, "World", Sdf.SpecifierDef, "Xform")
        Sdf.PrimSpec(world, MESH_SCOPE.rsplit("/", 1)[1], Sdf.SpecifierDef, "Scope")
        Sdf.PrimSpec(world, SURFEL_SCOPE.rsplit("/", 1)[1], Sdf.SpecifierDef, "Scope")
        # Newest first: earlier sublayers are stronger, so a later update's opinions win.
        camera_layer = [f"./{LAYER_FOLDER}/{CAMERA_LAYER_NAME}"] if self._cameras else []
        layer.subLayerPaths = camera_layer + [self._layers[i] for i in sorted(self._layers, reverse=True)]
        _export_layer(layer, self.root_path)
