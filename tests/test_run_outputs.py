"""What a run writes, read back with pxr, trimesh and PIL: a tiny synthetic scene through `warpgs.run.main`."""

import json

import numpy as np
import pytest
import trimesh
import yaml
from conftest import DEVICES
from PIL import Image
from pxr import UsdGeom, UsdVol
from test_api import tiny_config
from test_usd import open_stage, validation_errors

import warpgs
from warpgs.outputs import RunOutputs
from warpgs.run import main
from warpgs.usd import CAMERA_PATH, read_surfels

FRAMES = 4
LAYER_EVERY = 2
SCENE = {"source": {"type": "synthetic", "scene": "room", "max_frames": FRAMES,
                    "intrinsics": {"width": 64, "height": 48, "fx": 52, "fy": 52, "cx": 31.5, "cy": 23.5}},
         "mapping": {"iterations": 5}, "output": {"layer_every": LAYER_EVERY}}


@pytest.fixture(scope="module", params=DEVICES)
def run(request, tmp_path_factory):
    """(output folder, exit code, summary) of one run of the tiny scene, once per device."""
    folder = tmp_path_factory.mktemp("run")
    scene_file = folder / "tiny.yaml"
    scene_file.write_text(yaml.safe_dump(SCENE))
    code = main([str(scene_file), "--out", str(folder / "out"), "--device", request.param, "--no-progress"])
    out = folder / "out"
    return out, code, json.loads((out / "summary.json").read_text())


def stage_prims(stage, kind) -> list:
    return [p for p in stage.Traverse() if p.IsA(kind)]  # Traverse skips inactive prims


def test_run_succeeds_and_summarises(run):
    _, code, summary = run
    assert code == 0
    assert summary["frames"] == FRAMES and summary["fps"] > 0
    assert summary["surfels"] > 0 and summary["triangles"] > 0
    for key in ("accuracy_cm", "completion_cm", "accuracy_ratio", "completion_ratio", "fscore", "psnr"):
        assert np.isfinite(summary[key]), key
    assert summary["usd_layers"] == FRAMES // LAYER_EVERY


def test_stage_metrics_mesh_particle_fields_and_camera(run):
    out, _, summary = run
    stage = open_stage(out / "scene.usda")
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert str(stage.GetDefaultPrim().GetPath()) == "/World"
    meshes = stage_prims(stage, UsdGeom.Mesh)
    assert meshes and all(str(p.GetPath()).startswith("/World/Mesh/chunk_") for p in meshes)
    fields = stage_prims(stage, UsdVol.ParticleField)
    assert fields and all(p.HasAPI(UsdVol.ParticleFieldKernelGaussianSurfletAPI) for p in fields)
    transform = UsdGeom.Xformable(stage.GetPrimAtPath(CAMERA_PATH)).GetOrderedXformOps()[0]
    assert len(transform.GetTimeSamples()) == summary["frames"]
    assert validation_errors(stage) == []


def test_particle_count_equals_the_surfel_count(run):
    out, _, summary = run
    stage = open_stage(out / "scene.usda")
    total = sum(len(UsdVol.ParticleFieldPositionAttributeAPI(p).GetPositionsAttr().Get())
                for p in stage_prims(stage, UsdVol.ParticleField))
    assert total == summary["surfels"]
    assert len(read_surfels(out / "scene.usda")) == summary["surfels"]


def triangle_set(vertices: np.ndarray, faces: np.ndarray) -> set:
    """Triangles as sets of rounded corner positions: the same surface whatever the vertex numbering."""
    corners = np.round(np.asarray(vertices, np.float64)[faces] * 1e5).astype(np.int64)
    return {frozenset(map(tuple, tri)) for tri in corners}


def test_mesh_ply_matches_the_stage_mesh(run):
    out, _, summary = run
    ply = trimesh.load(out / "mesh.ply", process=False)
    assert len(ply.faces) == summary["triangles"]
    stage = open_stage(out / "scene.usda")
    usd_triangles = set()
    for prim in stage_prims(stage, UsdGeom.Mesh):
        mesh = UsdGeom.Mesh(prim)
        faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
        usd_triangles |= triangle_set(np.array(mesh.GetPointsAttr().Get()), faces)
    assert len(usd_triangles) == summary["triangles"]
    assert triangle_set(ply.vertices, ply.faces) == usd_triangles


def test_summary_png_is_written(run):
    out, _, summary = run
    assert str(out / "summary.png") in summary["outputs"]
    with Image.open(out / "summary.png") as image:
        assert image.format == "PNG" and image.width >= 480 and image.height >= 360
        assert np.asarray(image.convert("L")).std() > 5  # not a blank canvas


def test_stage_opened_between_updates_is_valid_and_complete(tmp_path, device):
    """Reconstructor and RunOutputs driven by hand: after every layer the composed stage is valid and
    holds exactly the map of that moment."""
    cfg = tiny_config(device, frames=FRAMES, output={"layer_every": LAYER_EVERY, "folder": str(tmp_path)})
    rec = warpgs.Reconstructor(cfg, device=device)
    outputs = RunOutputs(cfg, tmp_path, rec)
    layers = 0
    for frame in warpgs.open_source(cfg.source, device=device):
        outputs.after_frame(frame, rec.step(frame))
        if outputs.updates == layers:
            continue
        layers = outputs.updates
        stage = open_stage(tmp_path / "scene.usda")
        assert validation_errors(stage) == []
        assert len(stage.GetRootLayer().subLayerPaths) == layers + 1  # the updates and the camera path
        faces = sum(len(UsdGeom.Mesh(p).GetFaceVertexIndicesAttr().Get()) // 3 for p in stage_prims(stage, UsdGeom.Mesh))
        assert faces == rec.counts()["triangles"]
        assert len(read_surfels(tmp_path / "scene.usda")) == rec.counts()["surfels"]
    assert layers == FRAMES // LAYER_EVERY
