"""Reading the surfels of a USD stage back: the ParticleField prims StageWriter writes (warpgs.io.usd), or the
Points prims of its fallback, as one SurfelCloud in world coordinates.

pxr is imported inside the functions that use it, so `import warpgs` does not load USD.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from warpgs.arrays import SurfelCloud
from warpgs.errors import DataError
from warpgs.io.export import rgb_from_sh_dc
from warpgs.io.usd import POINTS_ORIENTATIONS, POINTS_SCALES, quaternions_from_usd

__all__ = ["read_surfels"]


def _natural_key(prim) -> list:
    """Sort key for prim paths with chunk ids in numeric order (chunk_2 before chunk_10)."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", str(prim.GetPath()))]


def _first_authored(attributes):
    """The value of the first attribute holding a non-empty array, or None. The float attribute comes
    before its half twin, as the ParticleField schema asks readers to prefer it."""
    for attribute in attributes:
        values = attribute.Get() if attribute else None
        if values is not None and len(values):
            return values
    return None


def _per_particle(values, count: int, width: int, default) -> np.ndarray:
    """values as a count x width float32 array (width 0: a flat array), following the ParticleField
    rules: data longer than the particle count is truncated, shorter (or missing) data is ignored
    and the default used."""
    if values is not None:
        array = np.asarray(values, dtype=np.float32)
        array = array.reshape(-1, width) if width else array.reshape(-1)
        if len(array) >= count:
            return array[:count]
    return np.broadcast_to(np.asarray(default, np.float32), (count, width) if width else (count,)).copy()


def _cloud_from_particle_field(prim) -> SurfelCloud:
    from pxr import UsdVol

    position = UsdVol.ParticleFieldPositionAttributeAPI(prim)
    positions = _first_authored([position.GetPositionsAttr(), position.GetPositionshAttr()])
    positions = np.zeros((0, 3), np.float32) if positions is None else np.asarray(positions, np.float32)
    count = len(positions)
    orientation = UsdVol.ParticleFieldOrientationAttributeAPI(prim)
    quaternions = _first_authored([orientation.GetOrientationsAttr(), orientation.GetOrientationshAttr()])
    scale = UsdVol.ParticleFieldScaleAttributeAPI(prim)
    opacity = UsdVol.ParticleFieldOpacityAttributeAPI(prim)
    radiance = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(prim)
    stride = (int(radiance.GetRadianceSphericalHarmonicsDegreeAttr().Get() or 0) + 1) ** 2  # coefficients each
    coefficients = _per_particle(_first_authored([radiance.GetRadianceSphericalHarmonicsCoefficientsAttr(),
                                                  radiance.GetRadianceSphericalHarmonicsCoefficientshAttr()]),
                                 count * stride, 3, 0.0)
    return SurfelCloud(
        positions=positions.reshape(-1, 3),
        rotations=_per_particle(None if quaternions is None else quaternions_from_usd(quaternions),
                                count, 4, [0.0, 0.0, 0.0, 1.0]),
        scales=_per_particle(_first_authored([scale.GetScalesAttr(), scale.GetScaleshAttr()]), count, 3, 1.0),
        opacities=_per_particle(_first_authored([opacity.GetOpacitiesAttr(), opacity.GetOpacitieshAttr()]),
                                count, 0, 1.0),
        colors=rgb_from_sh_dc(coefficients[::stride]),  # the DC term leads each particle's block
        # (degree 1 follows it; higher degrees are dropped)
        sh_rest=coefficients.reshape(count, stride, 3)[:, 1:4].copy() if stride >= 4 else None,
    )


def _cloud_from_points(prim) -> SurfelCloud:
    from pxr import UsdGeom

    points = UsdGeom.Points(prim)
    primvars = UsdGeom.PrimvarsAPI(prim)
    positions = np.asarray(points.GetPointsAttr().Get(), np.float32).reshape(-1, 3)
    count = len(positions)

    def primvar(name, width, default, convert=np.asarray):
        values = _first_authored([primvars.GetPrimvar(name).GetAttr()])
        return _per_particle(None if values is None else convert(values), count, width, default)

    return SurfelCloud(positions=positions,
                       rotations=primvar(POINTS_ORIENTATIONS, 4, [0.0, 0.0, 0.0, 1.0], quaternions_from_usd),
                       scales=primvar(POINTS_SCALES, 3, 1.0),
                       opacities=primvar("displayOpacity", 0, 1.0),
                       colors=primvar("displayColor", 3, 0.5))


def read_surfels(stage_path) -> SurfelCloud:
    """All surfels of a stage (composed, active prims only) as one SurfelCloud, inverting the
    conventions of StageWriter: the ParticleField prims, or where the stage has none, the Points
    prims written by the fallback (Points without the surfel primvars are not surfels and are
    skipped). Prims come in path order with chunk ids in numeric order. Prims must not carry a
    transform: surfels are read in the stage's world frame."""
    from pxr import Gf, Usd, UsdGeom, UsdVol

    path = Path(stage_path)
    if not path.is_file():
        raise DataError(f"{path}: no such USD stage")
    try:
        stage = Usd.Stage.Open(str(path))
    except Exception as err:  # pxr raises Tf.ErrorException with the reason
        raise DataError(f"{path}: USD cannot open this stage: {str(err).strip()}") from err
    stage.Reload()  # layers this process already holds open may predate the latest files
    prims = [prim for prim in stage.Traverse() if prim.IsA(UsdVol.ParticleField)]
    reader = _cloud_from_particle_field
    if not prims:
        prims = [prim for prim in stage.Traverse() if prim.IsA(UsdGeom.Points)
                 and UsdGeom.PrimvarsAPI(prim).HasPrimvar(POINTS_ORIENTATIONS)]
        reader = _cloud_from_points
    clouds = []
    for prim in sorted(prims, key=_natural_key):
        transform = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        if not Gf.IsClose(transform, Gf.Matrix4d(1.0), 1e-12):
            raise DataError(f"{path}: {prim.GetPath()} has a transform; surfels must be authored in world space")
        clouds.append(reader(prim))
    if not clouds:
        return SurfelCloud(np.zeros((0, 3), np.float32), np.zeros((0, 4), np.float32),
                           np.zeros((0, 3), np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32))
    return SurfelCloud.concatenate(clouds)
