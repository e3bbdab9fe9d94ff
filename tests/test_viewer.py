"""Rerun logging (warpgs.io.viewer): a command-line run's run.rrd read back with Rerun's own reader against the run's
other outputs and its source, the logger on hand-made mesh deltas, and the one-line errors without rerun-sdk."""

import importlib.util
import itertools
import json
import sys

import numpy as np
import pytest
import trimesh
import yaml
from test_run_outputs import triangle_set

import warpgs
from warpgs.arrays import MeshChunk, SurfelCloud
from warpgs.meshing.mesh_delta import MeshDelta
from warpgs.run import main

HAVE_READER = all(importlib.util.find_spec(m) is not None for m in ("rerun", "datafusion"))
needs_rerun = pytest.mark.skipif(not HAVE_READER, reason="needs rerun-sdk and datafusion (pip install -e '.[dev]')")

FRAMES = 3
SCENE = {"source": {"type": "synthetic", "scene": "room", "max_frames": FRAMES,
                    "intrinsics": {"width": 32, "height": 24, "fx": 26, "fy": 26, "cx": 15.5, "cy": 11.5}},
         "mapping": {"iterations": 2}, "meshing": {"max_edge": 0.2},
         "output": {"progress": False, "record": True, "usd": False}, "device": "cpu"}


def _write_scene(tmp_path, data=SCENE):
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _main(capsys, *args):
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


# ---- without rerun-sdk ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("options", [["--viewer", "rerun"], ["--connect", "rerun+http://127.0.0.1:9876/proxy"]])
def test_viewer_without_rerun_sdk_is_a_one_line_error_naming_the_extra(tmp_path, capsys, monkeypatch, options):
    monkeypatch.setitem(sys.modules, "rerun", None)  # what an environment without the package looks like
    scene = _write_scene(tmp_path, {**SCENE, "output": {"progress": False}})
    code, err = _main(capsys, scene, "--out", tmp_path / "out", *options)
    assert code == 2
    assert err.count("\n") == 1 and "output.viewer" in err and "pip install 'warpgs[viewer]'" in err
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_a_run_without_rerun_sdk_or_viewer_settings_writes_no_recording(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    scene = _write_scene(tmp_path, {**SCENE, "output": {"progress": False, "usd": False}})
    code, _ = _main(capsys, scene, "--out", tmp_path / "out")
    assert code == 0 and (tmp_path / "out" / "mesh.ply").is_file() and not (tmp_path / "out" / "run.rrd").exists()


def test_record_without_rerun_sdk_names_the_key(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "rerun", None)
    code, err = _main(capsys, _write_scene(tmp_path), "--out", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1 and "output.record" in err and "warpgs[viewer]" in err


@pytest.mark.parametrize("output, key", [({"viewer": "rerunn"}, "output.viewer"),
                                         ({"viewer": "rerun", "connect": "localhost:9876"}, "output.connect"),
                                         ({"connect": "rerun+http://127.0.0.1:9876/proxy"}, "output.connect"),
                                         ({"viewer_every": 0}, "output.viewer_every")])
def test_bad_viewer_settings_are_one_line_errors(tmp_path, capsys, output, key):
    scene = _write_scene(tmp_path, {**SCENE, "output": {"progress": False, **output}})
    code, err = _main(capsys, scene, "--out", tmp_path / "out")
    assert code == 2 and err.count("\n") == 1 and key in err


# ---- a recorded run, read back ----------------------------------------------------------------------------------


def _table(path, contents) -> dict:
    """Columns of `path`'s recording on the frame timeline (Rerun's dataframe reader): a row per frame that logged
    any of `contents`, None in the columns of entities it did not log, log_time left out."""
    import rerun as rr

    store = rr.chunk.RrdReader(path).stream().collect()
    table = store.reader(index="frame", contents=contents).to_arrow_table()
    return table.drop_columns([c for c in table.column_names if c == "log_time"]).to_pydict()


def _last(rows: list):
    return next(r for r in reversed(rows) if r is not None)


def _last_meshes(path) -> dict[str, tuple]:
    """Entity -> (vertices, faces) of every mesh entity as the last frame shows it, cleared ones left out. (A Clear
    shows as empty components in its own row; the reader's fill_latest_at does not carry it to later rows.)"""
    cols = _table(path, "/world/mesh/**")
    out = {}
    for name, rows in cols.items():
        entity = name.split(":")[0]
        if name.endswith(":Mesh3D:triangle_indices") and _last(rows):
            out[entity] = (np.array(_last(cols[f"{entity}:Mesh3D:vertex_positions"])), np.array(_last(rows)))
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(output folder, summary, the source's frames) of one CLI run of the tiny room with output.record."""
    folder = tmp_path_factory.mktemp("recorded")
    scene = _write_scene(folder)
    assert main([str(scene), "--out", str(folder / "out")]) == 0
    cfg = warpgs.load_config(scene)
    frames = list(itertools.islice(warpgs.open_source(cfg.source, device="cpu"), FRAMES))
    return folder / "out", json.loads((folder / "out" / "summary.json").read_text()), frames


@needs_rerun
def test_recording_has_the_camera_of_every_frame(recorded):
    out, _, frames = recorded
    cols = _table(out / "run.rrd", ["/world/camera", "/world/camera/image"])
    assert cols["frame"] == [f.index for f in frames]
    for i, f in enumerate(frames):
        rotation = np.array(cols["/world/camera:Transform3D:mat3x3"][i][0]).reshape(3, 3).T  # stored column-major
        np.testing.assert_allclose(rotation, f.T_wc[:3, :3], atol=1e-6)
        np.testing.assert_allclose(cols["/world/camera:Transform3D:translation"][i][0], f.T_wc[:3, 3], atol=1e-6)
        K = np.array(cols["/world/camera/image:Pinhole:image_from_camera"][i][0]).reshape(3, 3).T
        np.testing.assert_allclose(K, f.K, atol=1e-6)
        assert cols["/world/camera/image:Pinhole:resolution"][i][0] == [f.width, f.height]


def _assert_recorded_mesh_is_mesh_ply(out, summary):
    """At the last frame the chunk entities hold the store's triangles and world/mesh/finish the rest of mesh.ply
    (holes closed, the boundary margin)."""
    meshes = _last_meshes(out / "run.rrd")
    finish = meshes.pop("/world/mesh/finish")
    assert meshes and all(e.startswith("/world/mesh/chunk_") for e in meshes)
    chunks = set().union(*(triangle_set(v, f) for v, f in meshes.values()))
    assert sum(len(f) for _, f in meshes.values()) == len(chunks) == summary["triangles"]
    assert len(finish[1]) == summary["hole_triangles"] + summary["margin_triangles"]
    ply = trimesh.load(out / "mesh.ply", process=False)
    assert chunks | triangle_set(*finish) == triangle_set(ply.vertices, ply.faces)


@needs_rerun
def test_recorded_mesh_chunks_make_mesh_ply(recorded):
    out, summary, _ = recorded
    _assert_recorded_mesh_is_mesh_ply(out, summary)


@needs_rerun
def test_a_resumed_run_records_the_whole_mesh_from_where_it_resumed(tmp_path):
    scene = _write_scene(tmp_path, {**SCENE, "output": {**SCENE["output"], "layer_every": 2, "keep_checkpoint": True}})
    out = tmp_path / "out"
    assert main([str(scene), "--out", str(out), "--max-frames", "2"]) == 0  # its kept checkpoint holds frames 0-1
    assert main([str(scene), "--out", str(out), "--max-frames", "4", "--resume"]) == 0
    assert _table(out / "run.rrd", "/world/camera")["frame"] == [2, 3]
    _assert_recorded_mesh_is_mesh_ply(out, json.loads((out / "summary.json").read_text()))


@needs_rerun
def test_recorded_surfels_and_scalars_match_the_summary(recorded):
    out, summary, frames = recorded
    surfels = _table(out / "run.rrd", "/world/surfels")
    assert surfels["frame"] == [f.index for f in frames]
    assert len(surfels["/world/surfels:Points3D:positions"][-1]) == summary["surfels"]
    assert len(surfels["/world/surfels:Points3D:radii"][-1]) == summary["surfels"]
    stats = _table(out / "run.rrd", "/stats/**")
    assert stats["frame"] == [f.index for f in frames]
    assert stats["/stats/surfels:Scalars:scalars"][-1] == [summary["surfels"]]
    assert stats["/stats/triangles:Scalars:scalars"][-1] == [summary["triangles"]]
    psnr = [row[0] for row in stats["/stats/psnr:Scalars:scalars"]]
    assert np.mean(psnr) == pytest.approx(summary["psnr"], rel=1e-5)  # the summary's mean over the frames
    for stage in ("points", "map", "quality", "mesh"):
        assert all(row[0] >= 0 for row in stats[f"/stats/ms/{stage}:Scalars:scalars"]), stage
    images = _table(out / "run.rrd", ["/world/camera/image/**", "/map/**"])
    for entity in ("/world/camera/image/rgb", "/world/camera/image/depth", "/map/rgb", "/map/depth"):
        assert sum(row is not None for row in next(v for k, v in images.items() if k.startswith(entity))) == FRAMES


# ---- the logger on hand-made deltas -----------------------------------------------------------------------------


class _FakeStore:
    """The part of a MeshStore the logger reads: one triangle per chunk id, shifted by the id."""

    def __init__(self):
        self.ids: list[int] = []

    def chunk_ids(self):
        return list(self.ids)

    def chunks(self, cids):
        tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
        return {c: MeshChunk(tri + c, np.array([[0, 1, 2]], np.int32), np.tile([0, 0, 1.0], (3, 1)),
                             np.full((3, 3), 0.5)) for c in cids}


class _FakeReconstructor:
    def __init__(self, surfels: int = 10):
        self.store = _FakeStore()
        self.last_ms = {"map": 1.0}
        n = surfels
        self.cloud = SurfelCloud(np.arange(3 * n, dtype=np.float32).reshape(n, 3), np.tile([0, 0, 0, 1.0], (n, 1)),
                                 np.full((n, 3), 0.01, np.float32), np.ones(n), np.full((n, 3), 0.5))

    def render(self, T_wc, K, width, height):
        return np.zeros((height, width, 3), np.float32), np.zeros((height, width), np.float32)

    def surfels(self, on_device_only=False):
        return self.cloud

    def counts(self):
        return {"surfels": len(self.cloud), "triangles": len(self.store.ids)}


def _frame(index: int) -> warpgs.Frame:
    return warpgs.Frame(index, 0.0, np.zeros((4, 6, 3), np.float32), np.ones((4, 6), np.float32),
                        np.array([[5.0, 0, 3], [0, 5, 2], [0, 0, 1]]), np.eye(4))


def _log(tmp_path, deltas, **options):
    """Log one frame per (store's chunk ids after it, delta) pair into a file; returns its path."""
    import rerun as rr

    from warpgs.io.viewer import RerunLogger

    path = tmp_path / "log.rrd"
    recording = rr.RecordingStream("warpgs_test")
    recording.set_sinks(rr.FileSink(path))
    rec = _FakeReconstructor()
    logger = RerunLogger(rec, recording=recording, **options)
    for index, (ids, delta) in enumerate(deltas):
        rec.store.ids = ids
        logger.log_frame(_frame(index), delta)
    logger.finish()
    logger.close()
    return path


CHUNK_HISTORY = [([0, 1], MeshDelta(added=[0, 1])), ([1], MeshDelta(changed=[1], removed=[0])), ([1], MeshDelta())]


@needs_rerun
def test_chunks_are_logged_where_a_delta_changed_them_and_cleared_when_removed(tmp_path):
    path = _log(tmp_path, CHUNK_HISTORY)
    logged = _table(path, "/world/mesh/**")
    assert logged["frame"] == [0, 1]  # nothing changed in frame 2
    assert logged["/world/mesh/chunk_0:Mesh3D:triangle_indices"] == [[[0, 1, 2]], []]  # added, then cleared
    assert logged["/world/mesh/chunk_1:Mesh3D:triangle_indices"] == [[[0, 1, 2]]] * 2  # added, changed
    assert list(_last_meshes(path)) == ["/world/mesh/chunk_1"]


@needs_rerun
def test_every_nth_frame_carries_the_deltas_between(tmp_path):
    """With every=2 frames 0 and 2 are logged; frame 1's removal comes with frame 2, and finish logs a last frame
    that was skipped."""
    path = _log(tmp_path, [*CHUNK_HISTORY, ([1, 3], MeshDelta(added=[3]))], every=2)
    assert _table(path, "/world/camera")["frame"] == [0, 2, 3]
    logged = _table(path, "/world/mesh/**")
    assert logged["frame"] == [0, 2, 3]
    assert logged["/world/mesh/chunk_0:Mesh3D:triangle_indices"] == [[[0, 1, 2]], [], None]
    assert sorted(_last_meshes(path)) == ["/world/mesh/chunk_1", "/world/mesh/chunk_3"]


@needs_rerun
def test_surfels_are_capped_by_an_even_sample(tmp_path):
    path = _log(tmp_path, [([], MeshDelta())], max_surfels=4)
    positions = np.array(_table(path, "/world/surfels")["/world/surfels:Points3D:positions"][0])
    cloud = _FakeReconstructor().cloud.positions
    np.testing.assert_array_equal(positions, cloud[[0, 3, 6, 9]])
