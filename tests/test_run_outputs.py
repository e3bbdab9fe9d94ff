"""What a run writes, read back with pxr, trimesh and PIL: a tiny synthetic scene through `warpgs.run.main`."""

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml
from conftest import DEVICES
from PIL import Image
from pxr import UsdGeom, UsdVol
from same_runs import assert_same_mesh, same_count
from test_api import tiny_config
from test_usd import open_stage, validation_errors

import warpgs
from warpgs.io.outputs import RunOutputs
from warpgs.io.usd import CAMERA_PATH, MARGIN_PATH
from warpgs.io.usd_read import read_surfels
from warpgs.run import main

TOOLS = Path(__file__).resolve().parents[1] / "tools"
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


def stage_triangles(stage) -> int:
    """Triangles of all mesh prims the composed stage shows."""
    return sum(len(UsdGeom.Mesh(p).GetFaceVertexIndicesAttr().Get()) // 3 for p in stage_prims(stage, UsdGeom.Mesh))


def stage_prims(stage, kind) -> list:
    return [p for p in stage.Traverse() if p.IsA(kind)]  # Traverse skips inactive prims


def test_run_succeeds_and_summarises(run):
    _, code, summary = run
    assert code == 0
    assert summary["frames"] == FRAMES and summary["fps"] > 0
    assert summary["surfels"] > 0 and summary["triangles"] > 0
    for key in ("accuracy_cm", "completion_cm", "accuracy_ratio", "completion_ratio", "fscore", "psnr"):
        assert np.isfinite(summary[key]), key
    assert summary["usd_layers"] == FRAMES // LAYER_EVERY + 1  # and the last, with the boundary margin


def test_stage_metrics_mesh_particle_fields_and_camera(run):
    out, _, summary = run
    stage = open_stage(out / "scene.usda")
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert str(stage.GetDefaultPrim().GetPath()) == "/World"
    meshes = stage_prims(stage, UsdGeom.Mesh)
    paths = [str(p.GetPath()) for p in meshes]
    assert MARGIN_PATH in paths and all(p.startswith("/World/Mesh/chunk_") for p in paths if p != MARGIN_PATH)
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
    """mesh.ply is the stage's chunks and boundary margin together; the summary counts the chunks' triangles."""
    out, _, summary = run
    ply = trimesh.load(out / "mesh.ply", process=False)
    stage = open_stage(out / "scene.usda")
    usd_triangles, margin_triangles = set(), 0
    for prim in stage_prims(stage, UsdGeom.Mesh):
        mesh = UsdGeom.Mesh(prim)
        faces = np.array(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
        usd_triangles |= triangle_set(np.array(mesh.GetPointsAttr().Get()), faces)
        margin_triangles += len(faces) if str(prim.GetPath()) == MARGIN_PATH else 0
    assert margin_triangles == summary["margin_triangles"] + summary["hole_triangles"] > 0
    assert len(ply.faces) == len(usd_triangles) == summary["triangles"] + margin_triangles
    assert triangle_set(ply.vertices, ply.faces) == usd_triangles


def test_summary_png_is_written(run):
    pytest.importorskip("pyvista")  # a required dependency; absent only on machines set up by hand
    out, _, summary = run
    assert str(out / "summary.png") in summary["outputs"]
    with Image.open(out / "summary.png") as image:
        assert image.format == "PNG" and image.width >= 480 and image.height >= 360
        assert np.asarray(image.convert("L")).std() > 5  # not a blank canvas


def test_summary_pictures_show_a_held_out_view_beside_its_render(tmp_path, device):
    """Beside the last input frame and its render, summary.png shows the source's held-out view next to that
    frame and the surfel render of its pose, titled with its PSNR: the render is close to the view (the tiny
    scene's four frames: above 15 dB) and not the input frame again."""
    cfg = tiny_config(device, frames=FRAMES, output={"folder": str(tmp_path)})
    rec = warpgs.Reconstructor(cfg, device=device)
    source = warpgs.open_source(cfg.source, device=device)
    outputs = RunOutputs(cfg, tmp_path, rec, held_out_view=source.held_out_view)
    for frame in source:
        outputs.after_frame(frame, rec.step(frame))
    views = outputs.summary_views()
    titles = [title for title, _ in views]
    assert titles[:3] == [f"input frame {FRAMES - 1}", "surfel render of its pose",
                          f"held-out view (frame position {FRAMES - 1.5:g})"]
    held_out, render = views[2][1], views[3][1]
    psnr = -10 * np.log10(np.mean((np.clip(render, 0, 1) - held_out) ** 2))
    assert titles[3] == f"surfel render of it ({psnr:.1f} dB)" and psnr > 15
    assert not np.array_equal(held_out, views[0][1])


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
        assert stage_triangles(stage) == rec.counts()["triangles"]
        assert len(read_surfels(tmp_path / "scene.usda")) == rec.counts()["surfels"]
    assert layers == FRAMES // LAYER_EVERY


def test_a_run_with_overlapped_mesh_updates_writes_the_same_files(tmp_path, device):
    """meshing.overlap: the updates trail the map by a frame, and the run brings them in before each layer and
    checkpoint and at the end, so the files hold the same mesh, its chunks numbered alike (small chunks: many
    are made along the run)."""
    outputs = []
    for overlap in (False, True):
        scene_file = tmp_path / f"tiny_{overlap}.yaml"
        scene_file.write_text(yaml.safe_dump({**SCENE, "meshing": {"chunk_size": 0.25, "overlap": overlap}}))
        out = tmp_path / f"out_{overlap}"
        assert main([str(scene_file), "--out", str(out), "--device", device, "--no-progress"]) == 0
        outputs.append((out, json.loads((out / "summary.json").read_text())))
    (alone, expected), (overlapped, summary) = outputs
    assert summary["usd_layers"] == expected["usd_layers"]
    for key in ("triangles", "surfels"):
        assert same_count(summary[key], expected[key], device), (key, summary[key], expected[key])
    if device == "cpu":  # (on CUDA the few hole and margin faces vary from run to run as well)
        for key in ("hole_triangles", "margin_triangles"):
            assert summary[key] == expected[key], key
    layers = sorted(layer.name for layer in (alone / "layers").glob("*.usd*"))
    assert sorted(layer.name for layer in (overlapped / "layers").glob("*.usd*")) == layers
    if device == "cpu":  # the CPU's runs are bit-identical
        assert (overlapped / "mesh.ply").read_bytes() == (alone / "mesh.ply").read_bytes()
        for name in layers:
            assert (overlapped / "layers" / name).read_bytes() == (alone / "layers" / name).read_bytes(), name
    else:  # CUDA's runs differ from run to run (tests/same_runs.py)
        a, b = (trimesh.load(out / "mesh.ply", process=False) for out in (alone, overlapped))
        assert_same_mesh((a.vertices, a.faces), (b.vertices, b.faces), device)
    stage = open_stage(overlapped / "scene.usda")
    assert stage_triangles(stage) == summary["triangles"] + summary["hole_triangles"] + summary["margin_triangles"]


def test_pictures_tool_draws_an_output_folder(run, tmp_path):
    pytest.importorskip("pyvista")
    out, _, _ = run
    spec = importlib.util.spec_from_file_location("pictures_tool", TOOLS / "draw_pictures.py")
    tool = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tool)
    target = tmp_path / "room.png"
    assert tool.main([str(out), "--scene", "room", "--size", "160", "120", "--out", str(target)]) == 0
    with Image.open(target) as image:
        assert image.format == "PNG" and image.width >= 2 * 160  # the mesh and its error side by side
    assert tool.main([str(tmp_path / "missing"), "--out", str(target)]) == 3  # DataError: no mesh.ply


def test_error_picture_colours_follow_the_scale():
    """A level square seen from above: zero error draws the bottom colour of the map, the scale's top the top."""
    import matplotlib

    from warpgs.io.pictures import MAX_ERROR_CM, mesh_image

    vertices = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    cmap = matplotlib.colormaps["viridis"]
    for error, expected in ((0.0, cmap(0.0)), (MAX_ERROR_CM, cmap(1.0))):
        image = mesh_image(vertices, faces, errors_cm=np.full(4, error), size=(160, 120)).astype(np.float64)
        centre = image[50:70, 70:90].reshape(-1, 3).mean(axis=0) / 255.0
        # lit from the viewer, so the colour keeps its hue but not exactly its brightness
        direction = np.asarray(expected[:3]) / np.linalg.norm(expected[:3])
        assert centre @ direction / np.linalg.norm(centre) > 0.98
