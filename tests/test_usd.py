"""The incremental USD stage, checked by composing the written files with pxr."""

import subprocess
import sys

import numpy as np
import pytest
from pxr import Gf, Sdf, Usd, UsdGeom, UsdValidation, UsdVol
from test_export import random_surfels

from warpgs.arrays import MeshChunk
from warpgs.errors import ConfigError, DataError
from warpgs.io.export import SH_C0
from warpgs.io.usd import CAMERA_PATH, StageWriter
from warpgs.io.usd_read import read_surfels

SURFEL_FIELDS = ("positions", "rotations", "scales", "opacities", "colors")


def grid_chunk(cells: int, height: float) -> MeshChunk:
    """A cells x cells grid of 0.1 m squares at z = height, two triangles per square, counter-clockwise
    seen from +z (the normals' side)."""
    n = cells + 1
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    vertices = np.stack([0.1 * i.ravel(), 0.1 * j.ravel(), np.full(n * n, height)], axis=1).astype(np.float32)
    corner = (i[:-1, :-1] * n + j[:-1, :-1]).ravel()
    faces = np.concatenate([np.stack([corner, corner + n, corner + n + 1], axis=1),
                            np.stack([corner, corner + n + 1, corner + 1], axis=1)]).astype(np.int32)
    normals = np.tile(np.float32([0, 0, 1]), (n * n, 1))
    colors = np.random.default_rng(cells).uniform(0, 1, (n * n, 3)).astype(np.float32)
    return MeshChunk(vertices, faces, normals, colors)


def rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * cross + (1 - np.cos(angle)) * cross @ cross


K = np.array([[60.0, 0.0, 30.0], [0.0, 55.0, 26.0], [0.0, 0.0, 1.0]])  # fx != fy, off-centre principal point
WIDTH, HEIGHT = 64, 48


def camera(frame: int):
    T_wc = np.eye(4)
    T_wc[:3, :3] = rotation([0.3, -1.0, 0.4], 0.2 + 0.1 * frame)
    T_wc[:3, 3] = [0.1 * frame, -1.0, 1.5]
    return frame, T_wc, K, WIDTH, HEIGHT


def open_stage(path):
    stage = Usd.Stage.Open(str(path))
    stage.Reload()  # pxr shares open layers within a process; the files may be newer
    return stage


def validation_errors(stage) -> list[str]:
    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    errors = UsdValidation.ValidationContext(validators).Validate(stage)
    return [e.GetErrorAsString() for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]


def test_root_stage_metrics_and_mesh_prims(tmp_path):
    writer = StageWriter(tmp_path)
    chunks = {3: grid_chunk(2, 0.0), 12: grid_chunk(3, 1.0)}
    writer.write_update(0, chunks, surfels={3: random_surfels(5, seed=0)})
    stage = open_stage(tmp_path / "scene.usda")
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/World")
    for chunk_id, chunk in chunks.items():
        mesh = UsdGeom.Mesh(stage.GetPrimAtPath(f"/World/Mesh/chunk_{chunk_id}"))
        assert mesh and mesh.GetPrim().IsActive()
        points = np.array(mesh.GetPointsAttr().Get())
        indices = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
        assert len(points) == len(chunk.vertices) and len(indices) == len(chunk.faces)
        assert list(mesh.GetFaceVertexCountsAttr().Get()) == [3] * len(chunk.faces)
        np.testing.assert_array_equal(points, chunk.vertices)
        np.testing.assert_array_equal(np.array(mesh.GetDisplayColorPrimvar().Get()), chunk.colors)
        assert mesh.GetDisplayColorPrimvar().GetInterpolation() == UsdGeom.Tokens.vertex
        assert mesh.GetNormalsInterpolation() == UsdGeom.Tokens.vertex
        np.testing.assert_array_equal(np.array(mesh.GetNormalsAttr().Get()), chunk.normals)
        # rightHanded orientation: the right-hand-rule face normal agrees with the vertex normals
        assert mesh.GetOrientationAttr().Get() == UsdGeom.Tokens.rightHanded
        a, b, c = (points[indices[:, k]] for k in range(3))
        assert np.all(np.cross(b - a, c - a) @ np.float32([0, 0, 1]) > 0)
        np.testing.assert_array_equal(np.array(mesh.GetExtentAttr().Get()),
                                      [chunk.vertices.min(axis=0), chunk.vertices.max(axis=0)])
    assert UsdGeom.Scope(stage.GetPrimAtPath("/World/Surfels"))
    assert validation_errors(stage) == []


def test_removed_chunk_is_inactive_and_a_rewritten_one_active_again(tmp_path):
    writer = StageWriter(tmp_path)
    writer.write_update(0, {1: grid_chunk(1, 0.0), 2: grid_chunk(2, 0.0)})
    writer.write_update(1, {}, removed=[1])
    stage = open_stage(tmp_path / "scene.usda")
    assert not stage.GetPrimAtPath("/World/Mesh/chunk_1").IsActive()
    assert stage.GetPrimAtPath("/World/Mesh/chunk_2").IsActive()
    assert [p.GetName() for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)] == ["chunk_2"]
    writer.write_update(2, {1: grid_chunk(3, 0.5)})
    stage = open_stage(tmp_path / "scene.usda")
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh/chunk_1"))
    assert mesh.GetPrim().IsActive() and len(mesh.GetPointsAttr().Get()) == 16


def test_newer_layer_wins_and_chunks_not_passed_are_not_rewritten(tmp_path):
    writer = StageWriter(tmp_path)
    writer.write_update(0, {1: grid_chunk(1, 0.0), 2: grid_chunk(1, 0.0)})
    layer_path = writer.write_update(1, {2: grid_chunk(4, 2.0)})
    stage = open_stage(tmp_path / "scene.usda")
    layers = stage.GetRootLayer().subLayerPaths
    assert list(layers) == ["./layers/update_0001.usdc", "./layers/update_0000.usdc"]
    assert len(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh/chunk_2")).GetPointsAttr().Get()) == 25
    assert len(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh/chunk_1")).GetPointsAttr().Get()) == 4
    layer = Sdf.Layer.FindOrOpen(str(layer_path))
    layer.Reload()
    assert layer.GetPrimAtPath("/World/Mesh/chunk_2") and not layer.GetPrimAtPath("/World/Mesh/chunk_1")


def test_stage_opened_between_updates_is_valid_and_complete(tmp_path):
    writer = StageWriter(tmp_path)
    first = random_surfels(6, seed=3)
    writer.write_update(0, {1: grid_chunk(2, 0.0)}, surfels={1: first}, cameras=[camera(0), camera(1)])
    stage = open_stage(tmp_path / "scene.usda")  # a viewer opens the stage now
    assert validation_errors(stage) == []
    assert len(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Mesh/chunk_1")).GetPointsAttr().Get()) == 9
    assert len(read_surfels(tmp_path / "scene.usda")) == 6
    assert len(stage.GetPrimAtPath(CAMERA_PATH).GetAttribute("xformOp:transform").GetTimeSamples()) == 2
    assert not [p for p in tmp_path.rglob("*") if p.name.startswith(".")]  # no temporary files left

    writer.write_update(1, {2: grid_chunk(1, 1.0)}, surfels={2: random_surfels(4, seed=4)}, cameras=[camera(2)])
    stage.Reload()  # the viewer refreshes and sees both updates
    assert stage.GetPrimAtPath("/World/Mesh/chunk_1") and stage.GetPrimAtPath("/World/Mesh/chunk_2")
    assert len(read_surfels(tmp_path / "scene.usda")) == 10
    assert validation_errors(stage) == []


def assert_same_surfels(actual, expected):
    assert len(actual) == len(expected)
    for field in SURFEL_FIELDS:
        np.testing.assert_allclose(getattr(actual, field), getattr(expected, field), atol=1e-5, rtol=0,
                                   err_msg=field)


@pytest.mark.parametrize("as_points", [False, True], ids=["particle_field", "points"])
def test_surfel_round_trip(tmp_path, as_points):
    clouds = {2: random_surfels(20, seed=5), 10: random_surfels(30, seed=6), 7: random_surfels(1, seed=7)}
    writer = StageWriter(tmp_path, surfels_as_points=as_points)
    writer.write_update(0, {}, surfels={2: clouds[2], 10: clouds[10]})
    writer.write_update(1, {}, surfels={7: clouds[7]})
    back = read_surfels(tmp_path / "scene.usda")
    assert_same_surfels(back, type(clouds[2]).concatenate([clouds[2], clouds[7], clouds[10]]))  # numeric id order


def test_particle_field_schemas_and_conventions(tmp_path):
    cloud = random_surfels(8, seed=8)
    StageWriter(tmp_path).write_update(0, {}, surfels={4: cloud})
    stage = open_stage(tmp_path / "scene.usda")
    prim = stage.GetPrimAtPath("/World/Surfels/chunk_4")
    assert prim.IsA(UsdVol.ParticleField)
    assert set(prim.GetAppliedSchemas()) >= {
        "ParticleFieldPositionAttributeAPI", "ParticleFieldOrientationAttributeAPI", "ParticleFieldScaleAttributeAPI",
        "ParticleFieldOpacityAttributeAPI", "ParticleFieldKernelGaussianSurfletAPI",
        "ParticleFieldSphericalHarmonicsAttributeAPI"}
    # quaternions: Gf real part is our w, imaginary part our (x, y, z)
    quats = UsdVol.ParticleFieldOrientationAttributeAPI(prim).GetOrientationsAttr().Get()
    np.testing.assert_array_equal([q.GetReal() for q in quats], cloud.rotations[:, 3])
    np.testing.assert_array_equal([list(q.GetImaginary()) for q in quats], cloud.rotations[:, :3])
    radiance = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(prim)
    assert radiance.GetRadianceSphericalHarmonicsDegreeAttr().Get() == 0
    coefficients = np.array(radiance.GetRadianceSphericalHarmonicsCoefficientsAttr().Get())
    np.testing.assert_allclose(0.5 + SH_C0 * coefficients, cloud.colors, atol=1e-6)
    np.testing.assert_array_equal(
        np.array(UsdVol.ParticleFieldScaleAttributeAPI(prim).GetScalesAttr().Get()), cloud.scales)
    # the extent holds every surfel's 3-sigma ellipse, sampled on its rim in the rotated local XY plane
    lower, upper = np.array(UsdGeom.Boundable(prim).GetExtentAttr().Get())
    angle = np.linspace(0, 2 * np.pi, 64)
    for q, s, p, normal in zip(quats, cloud.scales, cloud.positions, cloud.normals()):
        R = np.array(Gf.Matrix3d(Gf.Rotation(Gf.Quatd(q))).GetTranspose())  # Gf matrices act on row vectors
        np.testing.assert_allclose(R[:, 2], normal, atol=1e-5)  # local Z is the surfel normal
        rim = p + 3 * (np.cos(angle)[:, None] * s[0] * R[:, 0] + np.sin(angle)[:, None] * s[1] * R[:, 1])
        assert np.all(rim >= lower - 1e-5) and np.all(rim <= upper + 1e-5)


def test_points_fallback_prims(tmp_path):
    cloud = random_surfels(9, seed=9)
    StageWriter(tmp_path, surfels_as_points=True).write_update(0, {}, surfels={1: cloud})
    stage = open_stage(tmp_path / "scene.usda")
    points = UsdGeom.Points(stage.GetPrimAtPath("/World/Surfels/chunk_1"))
    assert points and not [p for p in stage.Traverse() if p.IsA(UsdVol.ParticleField)]
    np.testing.assert_array_equal(np.array(points.GetPointsAttr().Get()), cloud.positions)
    np.testing.assert_allclose(np.array(points.GetNormalsAttr().Get()), cloud.normals(), atol=1e-6)
    np.testing.assert_allclose(np.array(points.GetWidthsAttr().Get()),  # full width at half maximum
                               2 * np.sqrt(2 * np.log(2)) * np.sqrt(cloud.scales[:, 0] * cloud.scales[:, 1]), rtol=1e-5)
    np.testing.assert_array_equal(np.array(points.GetDisplayColorPrimvar().Get()), cloud.colors)
    assert validation_errors(stage) == []


def test_surfel_scope_can_be_switched_off(tmp_path):
    StageWriter(tmp_path).write_update(0, {1: grid_chunk(1, 0.0)}, surfels={1: random_surfels(3, seed=10)})
    stage = open_stage(tmp_path / "scene.usda")
    UsdGeom.Imageable(stage.GetPrimAtPath("/World/Surfels")).MakeInvisible()
    assert UsdGeom.Imageable(stage.GetPrimAtPath("/World/Surfels/chunk_1")).ComputeVisibility() == "invisible"
    assert UsdGeom.Imageable(stage.GetPrimAtPath("/World/Mesh/chunk_1")).ComputeVisibility() == "inherited"
    stage.GetPrimAtPath("/World/Surfels").SetActive(False)
    assert not [p for p in stage.Traverse() if p.IsA(UsdVol.ParticleField)]


def test_reopened_writer_keeps_the_stage_and_continues_it(tmp_path):
    """A writer reopened with the layers and cameras of a stage on disk (as a resumed run does) leaves the root as
    it is until its first update, which then lists every layer, old and new, and the whole camera path."""
    writer = StageWriter(tmp_path)
    writer.write_update(0, {1: grid_chunk(1, 0.0)}, cameras=[camera(0), camera(1)])
    writer.write_update(1, {2: grid_chunk(2, 0.0)}, cameras=[camera(2)])
    root_before = (tmp_path / "scene.usda").read_bytes()
    reopened = StageWriter.reopen(tmp_path, writer.layers, writer.cameras)
    assert (tmp_path / "scene.usda").read_bytes() == root_before
    reopened.write_update(2, {3: grid_chunk(1, 1.0)}, cameras=[camera(3)])
    stage = open_stage(tmp_path / "scene.usda")
    assert list(stage.GetRootLayer().subLayerPaths)[1:] == [
        "./layers/update_0002.usdc", "./layers/update_0001.usdc", "./layers/update_0000.usdc"]
    assert {p.GetName() for p in stage.Traverse() if p.IsA(UsdGeom.Mesh)} == {"chunk_1", "chunk_2", "chunk_3"}
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, 3)


def test_camera_path_samples_pose_and_projection(tmp_path):
    writer = StageWriter(tmp_path, frames_per_second=15.0)
    writer.write_update(0, {}, cameras=[camera(f) for f in range(4)])
    writer.write_update(1, {}, cameras=[camera(f) for f in range(4, 7)])
    stage = open_stage(tmp_path / "scene.usda")
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode(), stage.GetTimeCodesPerSecond()) == (0, 6, 15)
    usd_camera = UsdGeom.Camera(stage.GetPrimAtPath(CAMERA_PATH))
    assert usd_camera.GetPrim().GetAttribute("xformOp:transform").GetTimeSamples() == list(range(7))
    p_camera = np.array([0.3, -0.2, 2.0])  # in front of the camera, off its axis
    for frame in (0, 5):
        _, T_wc, _, _, _ = camera(frame)
        transform = usd_camera.ComputeLocalToWorldTransform(Usd.TimeCode(frame))
        np.testing.assert_allclose(np.array(transform.ExtractTranslation()), T_wc[:3, 3], atol=1e-12)
        # USD cameras look down -Z with +Y up: OpenCV's +Z forward and -Y
        np.testing.assert_allclose(np.array(transform.TransformDir(Gf.Vec3d(0, 0, -1))), T_wc[:3, 2], atol=1e-12)
        np.testing.assert_allclose(np.array(transform.TransformDir(Gf.Vec3d(0, 1, 0))), -T_wc[:3, 1], atol=1e-12)
        # the USD frustum projects a world point to the same pixel as K
        point = T_wc[:3, :3] @ p_camera + T_wc[:3, 3]
        frustum = usd_camera.GetCamera(Usd.TimeCode(frame)).frustum
        ndc = (frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()).Transform(Gf.Vec3d(*point))
        pixel = [(ndc[0] + 1) / 2 * WIDTH, (1 - ndc[1]) / 2 * HEIGHT]
        np.testing.assert_allclose(pixel, (K @ p_camera)[:2] / p_camera[2], atol=1e-6)


def test_finish_flattens_the_layer_stack(tmp_path):
    writer = StageWriter(tmp_path)
    cloud = random_surfels(5, seed=11)
    writer.write_update(0, {1: grid_chunk(1, 0.0), 2: grid_chunk(2, 0.0)}, surfels={1: cloud}, cameras=[camera(0)])
    writer.write_update(1, {}, removed=[2], cameras=[camera(1)])
    assert writer.finish() == tmp_path / "scene.usda"
    flat_path = writer.finish(flatten=True)
    assert flat_path == tmp_path / "scene_flat.usdc"
    flat = open_stage(flat_path)
    assert not flat.GetRootLayer().subLayerPaths
    assert [p.GetName() for p in flat.Traverse() if p.IsA(UsdGeom.Mesh)] == ["chunk_1"]  # chunk_2 was removed
    assert len(flat.GetPrimAtPath(CAMERA_PATH).GetAttribute("xformOp:transform").GetTimeSamples()) == 2
    assert UsdGeom.GetStageMetersPerUnit(flat) == 1.0 and flat.GetDefaultPrim().GetName() == "World"
    assert_same_surfels(read_surfels(flat_path), cloud)
    assert validation_errors(flat) == []


def test_bad_input_raises_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="up_axis"):
        StageWriter(tmp_path, up_axis="X")
    writer = StageWriter(tmp_path)
    chunk = grid_chunk(1, 0.0)
    with pytest.raises(DataError, match="chunk_5: face indices"):
        writer.write_update(0, {5: MeshChunk(chunk.vertices, chunk.faces + 10, chunk.normals, chunk.colors)})
    cloud = random_surfels(3, seed=12)
    with pytest.raises(DataError, match="chunk_6: rotations"):
        writer.write_update(0, {}, surfels={6: type(cloud)(cloud.positions, cloud.rotations[:2], cloud.scales,
                                                            cloud.opacities, cloud.colors)})
    with pytest.raises(DataError, match="frame 3"):
        writer.write_update(0, {}, cameras=[(3, np.eye(4), np.zeros((3, 3)), WIDTH, HEIGHT)])
    with pytest.raises(DataError, match="no such USD stage"):
        read_surfels(tmp_path / "missing.usda")
    (tmp_path / "broken.usda").write_text("#usda 1.0\ndef Xform (\n")
    with pytest.raises(DataError, match="cannot open"):
        read_surfels(tmp_path / "broken.usda")


def test_read_surfels_refuses_transformed_prims(tmp_path):
    StageWriter(tmp_path).write_update(0, {}, surfels={1: random_surfels(3, seed=13)})
    stage = open_stage(tmp_path / "scene.usda")
    UsdGeom.Xformable(stage.GetPrimAtPath("/World")).AddTranslateOp().Set(Gf.Vec3d(1, 0, 0))
    stage.GetRootLayer().Save()
    with pytest.raises(DataError, match="chunk_1 has a transform"):
        read_surfels(tmp_path / "scene.usda")


def test_importing_the_writers_loads_neither_usd_nor_trimesh():
    code = "import sys, warpgs.io.usd, warpgs.io.export; print(sorted({'pxr', 'trimesh'} & set(sys.modules)))"
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"


def test_view_dependent_surfels_write_degree_1_and_read_back(tmp_path):
    """Degree 1: per particle the DC coefficient, then those of m = -1, 0, 1 (the schema's order); read back
    exactly, and a degree-0 chunk beside it reads back with zero coefficients in the composed cloud."""
    from test_export import view_dependent

    shiny, plain = view_dependent(random_surfels(6, seed=9), seed=10), random_surfels(3, seed=11)
    StageWriter(tmp_path).write_update(0, {}, surfels={1: shiny, 2: plain})
    stage = open_stage(tmp_path / "scene.usda")
    radiance = UsdVol.ParticleFieldSphericalHarmonicsAttributeAPI(stage.GetPrimAtPath("/World/Surfels/chunk_1"))
    assert radiance.GetRadianceSphericalHarmonicsDegreeAttr().Get() == 1
    blocks = np.array(radiance.GetRadianceSphericalHarmonicsCoefficientsAttr().Get()).reshape(6, 4, 3)
    np.testing.assert_allclose(0.5 + SH_C0 * blocks[:, 0], shiny.colors, atol=1e-6)
    np.testing.assert_array_equal(blocks[:, 1:], shiny.sh_rest)
    back = read_surfels(tmp_path / "scene.usda")
    assert_same_surfels(back, type(shiny).concatenate([shiny, plain]))
    np.testing.assert_array_equal(back.sh_rest[:6], shiny.sh_rest)
    np.testing.assert_array_equal(back.sh_rest[6:], 0.0)
