"""Checkpoints and resuming: a reconstruction saved and loaded continues as if never stopped, and a run killed
with SIGKILL at random moments leaves a stage that opens and a checkpoint that `--resume` finishes from."""

import errno
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from warpgs.api import Reconstructor
from warpgs.config import config_from_dict
from warpgs.errors import ConfigError, DataError
from warpgs.io.checkpoint import CHECKPOINT_NAME, read_checkpoint, write_checkpoint
from warpgs.io.export import read_surfels_ply
from warpgs.sources import open_source

# A tiny scene (CPU CI): 48x36 pixels, 5 iterations, edges up to 20 cm so even 12 frames give ~1000 triangles.
TINY = {"source": {"type": "synthetic", "scene": "room", "max_frames": 12,
                   "intrinsics": {"width": 48, "height": 36, "fx": 40, "fy": 40, "cx": 23.5, "cy": 17.5}},
        "mapping": {"iterations": 5}, "meshing": {"max_edge": 0.2}, "output": {"layer_every": 2, "progress": False}}

# Tolerances of a resumed run against an uninterrupted one. On the CPU a resumed run is bit-identical; on a
# GPU the order of atomic additions in the backward pass varies, so only these bounds hold.
TRIANGLE_COUNT_TOLERANCE = 0.05
SURFEL_COUNT_TOLERANCE = 0.02
MEAN_DISTANCE_TOLERANCE = 0.001  # metres


def _config(**output):
    data = {**TINY, "output": {**TINY["output"], **output}}
    return config_from_dict(data)


def _mean_vertex_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-vertex distance between two vertex sets (metres), brute force (they are small)."""
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    return 0.5 * (d.min(1).mean() + d.min(0).mean())


def _assert_meshes_match(vertices_a, faces_a, vertices_b, faces_b):
    assert len(faces_a) > 100
    assert abs(len(faces_a) - len(faces_b)) <= TRIANGLE_COUNT_TOLERANCE * len(faces_a)
    assert _mean_vertex_distance(vertices_a, vertices_b) < MEAN_DISTANCE_TOLERANCE


def test_saved_and_loaded_reconstructor_continues_like_an_uninterrupted_one(tmp_path, device):
    # a window of 2, so that frames have left it by the save and the past frames travel in the checkpoint
    cfg = config_from_dict({**TINY, "mapping": {**TINY["mapping"], "window": 2}})
    frames = list(open_source(cfg.source, device=device))
    whole = Reconstructor(cfg, device=device)
    for f in frames:
        whole.step(f)
    first = Reconstructor(cfg, device=device)
    for f in frames[:5]:
        first.step(f)
    assert len(first._mapper.keyframes.past.filled()) >= 2
    path = first.save(tmp_path / "rec.npz")
    resumed = Reconstructor.load(path, cfg, device=device)
    assert resumed.counts() == first.counts()
    for f in frames[5:]:
        resumed.step(f)
    va, fa, _, _ = whole.store.mesh()
    vb, fb, _, _ = resumed.store.mesh()
    _assert_meshes_match(va, fa, vb, fb)
    if device == "cpu":  # serial kernels: nothing differs at all
        assert np.array_equal(fa, fb) and np.array_equal(va, vb)
        assert np.array_equal(whole.surfels().positions, resumed.surfels().positions)
        assert whole.quality() == resumed.quality()


def test_resumed_reconstructor_keeps_the_surfels_moved_off_the_device(tmp_path):
    """With a device budget far below the map, frozen regions live in host memory and on disk; a saved and
    loaded reconstructor has them all and continues like an uninterrupted one."""
    def config(spill):
        return config_from_dict({**TINY, "mapping": {"iterations": 5, "n_obs": 2},
                                 "memory": {"device_budget_mb": 0.01, "host_budget_mb": 0.01, "keep_radius": 0.5,
                                            "spill_folder": str(tmp_path / spill)}})

    cfg = config("spill")
    frames = list(open_source(cfg.source, device="cpu"))
    whole = Reconstructor(config("spill_whole"), device="cpu")
    for f in frames:
        whole.step(f)
    first = Reconstructor(cfg, device="cpu")
    for f in frames[:8]:
        first.step(f)
    counts = first.counts()
    assert counts["surfels_on_host"] + counts["surfels_on_disk"] > 0
    resumed = Reconstructor.load(first.save(tmp_path / "rec.npz"), cfg, device="cpu")
    assert resumed.counts() == counts
    np.testing.assert_array_equal(resumed.surfels().positions, first.surfels().positions)
    for f in frames[8:]:
        resumed.step(f)
    assert resumed.counts() == whole.counts()
    np.testing.assert_array_equal(resumed.surfels().positions, whole.surfels().positions)


def test_load_refuses_a_config_that_maps_differently(tmp_path):
    cfg = _config()
    rec = Reconstructor(cfg, device="cpu")
    rec.step(next(iter(open_source(cfg.source, device="cpu"))))
    path = rec.save(tmp_path / "rec.npz")
    other = config_from_dict({**TINY, "mapping": {"iterations": 7}})
    with pytest.raises(ConfigError, match="mapping.iterations"):
        Reconstructor.load(path, other, device="cpu")
    longer = config_from_dict({**TINY, "source": {**TINY["source"], "max_frames": 40}})
    assert Reconstructor.load(path, longer, device="cpu").frames == 1  # a longer scan may continue


def test_checkpoint_of_another_version_or_garbage_is_a_data_error(tmp_path):
    path = write_checkpoint(tmp_path / "c.npz", {"x": np.arange(3)})
    assert read_checkpoint(path)["x"].tolist() == [0, 1, 2]
    with np.load(path) as data:
        entries = dict(data)
    entries["version"] = np.array(99)
    np.savez(tmp_path / "v.npz", **entries)
    with pytest.raises(DataError, match="version 99"):
        read_checkpoint(tmp_path / "v.npz")
    (tmp_path / "g.npz").write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(DataError, match="not a readable checkpoint"):
        read_checkpoint(tmp_path / "g.npz")
    with pytest.raises(DataError, match="does not exist"):
        read_checkpoint(tmp_path / "none.npz")


# ---- a whole run, interrupted and resumed ---------------------------------------------------------------------

# memory budgets far below the map: frozen regions go to host memory (and on to disk) within the first frames
ON_HOST = {"device_budget_mb": 0.01, "keep_radius": 0.5}
ON_DISK = {**ON_HOST, "host_budget_mb": 0.01}
# what differs between two runs that made the same thing: timing, memory use, where they resumed, their paths
_RUN_FIGURES = ("seconds", "fps", "gpu_peak_mb", "host_peak_mb", "resumed_at_frame", "outputs", "files",
                "files_mb", "checkpoint", "scene_file")


def _run_files(out: Path) -> dict[str, bytes]:
    """Every output file by its path in the folder, but the picture (drawn through VTK) and the summary."""
    return {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in ("summary.png", "summary.json")}


@pytest.mark.parametrize("memory", [{}, ON_HOST, ON_DISK], ids=["on_device", "on_host", "on_disk"])
def test_interrupted_and_resumed_run_writes_the_same_files_as_an_uninterrupted_one(tmp_path, monkeypatch, memory):
    """On the CPU, bit for bit: the USD layers, mesh.ply and surfels.ply and the summary's figures; with memory
    budgets also while frozen regions are held in host memory or spilled to disk at the checkpoint."""
    from warpgs.pipeline import run_scene

    data = {**TINY, "mapping": {"iterations": 5, "n_obs": 2}, "memory": memory, "device": "cpu"}

    def config(out):
        return config_from_dict({**data, "output": {**TINY["output"], "folder": str(out)}})

    whole = run_scene(config(tmp_path / "whole"))
    step = Reconstructor.step

    def interrupted(rec, frame):  # Ctrl-C as frame 7 is mapped: the checkpoint holds frames 0-5
        if rec.frames == 6:
            raise KeyboardInterrupt
        return step(rec, frame)

    monkeypatch.setattr(Reconstructor, "step", interrupted)
    out = tmp_path / "resumed"
    with pytest.raises(KeyboardInterrupt):
        run_scene(config(out))
    monkeypatch.undo()
    saved = read_checkpoint(out / CHECKPOINT_NAME)
    assert int(saved["run/frames"]) == 6
    if memory:  # the checkpoint holds host regions by value, spilled ones by the files, still there
        held = len(saved["reconstructor/mapper/offload/host_keys"])
        spilled = [Path(str(p)) for p in saved["reconstructor/mapper/offload/disk_paths"]]
        assert (held > 0, len(spilled) > 0) == ((False, True) if memory is ON_DISK else (True, False))
        assert all(p.is_file() for p in spilled)
    from warpgs.sources.synthetic import SyntheticSource

    loaded, load = [], SyntheticSource._load
    monkeypatch.setattr(SyntheticSource, "_load", lambda source, i: loaded.append(i) or load(source, i))
    resumed = run_scene(config(out), resume=True)
    assert resumed["resumed_at_frame"] == 6
    assert loaded == list(range(6, 12))  # the source seeks to the checkpoint's frame
    assert {k: v for k, v in resumed.items() if k not in _RUN_FIGURES} == \
        {k: v for k, v in whole.items() if k not in _RUN_FIGURES}
    files = _run_files(out)
    assert files.keys() == _run_files(tmp_path / "whole").keys() and "mesh.ply" in files
    for name, content in _run_files(tmp_path / "whole").items():
        assert files[name] == content, name
    assert not (out / "spill").exists() and not (out / CHECKPOINT_NAME).exists()  # a finished run keeps neither


# ---- the command line, killed and resumed ----------------------------------------------------------------------

def _scene_file(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    return path


def _command(scene: Path, out: Path, device: str, *extra) -> list[str]:
    return [sys.executable, "-m", "warpgs.run", str(scene), "--out", str(out), "--device", device, *extra]


def _stage_layers(root: Path) -> list[str]:
    """Open the stage as a viewer would; every sublayer it lists must open too. Returns the layer paths."""
    from pxr import Sdf, Usd

    stage = Usd.Stage.Open(str(root))
    assert stage is not None and stage.GetPrimAtPath("/World")
    layers = list(Sdf.Layer.FindOrOpen(str(root)).subLayerPaths)
    for rel in layers:
        assert Sdf.Layer.FindOrOpen(str(root.parent / rel)) is not None, rel
    return layers


def _run_and_kill(command, out: Path, delay: float) -> bool:
    """Start a run, wait until the output folder holds a checkpoint, wait `delay` s more and SIGKILL it.
    Returns whether the kill came before the run ended by itself. (Waiting for the checkpoint rather than a
    fixed time makes sure that, however slow the machine, the last `--resume` has something to resume from.)"""
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    checkpoint = out / CHECKPOINT_NAME
    while proc.poll() is None and not checkpoint.exists() and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(delay)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    proc.stderr.close()
    return killed


def test_run_killed_at_random_moments_keeps_a_valid_stage_and_resumes_to_the_same_mesh(tmp_path, device):
    scene = _scene_file(tmp_path)
    reference = tmp_path / "reference"
    done = subprocess.run(_command(scene, reference, device), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    out = tmp_path / "killed"
    rng = np.random.default_rng(3)
    kills = 0
    for attempt in range(3):
        extra = ("--resume",) if attempt else ()
        kills += _run_and_kill(_command(scene, out, device, *extra), out, float(rng.uniform(0.0, 1.0)))
        layers_on_stage = _stage_layers(out / "scene.usda")
        if (out / CHECKPOINT_NAME).exists():
            saved = read_checkpoint(out / CHECKPOINT_NAME)
            # every layer the checkpoint counts was on the stage before the checkpoint was written
            assert len([p for p in layers_on_stage if "update_" in p]) >= int(saved["outputs/updates"])
    assert kills >= 1
    done = subprocess.run(_command(scene, out, device, "--resume"), capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == TINY["source"]["max_frames"] and summary["resumed_at_frame"] > 0
    import trimesh

    a = trimesh.load(reference / "mesh.ply", process=False)
    b = trimesh.load(out / "mesh.ply", process=False)
    _assert_meshes_match(np.asarray(a.vertices), np.asarray(a.faces), np.asarray(b.vertices), np.asarray(b.faces))
    assert len(_stage_layers(out / "scene.usda")) == len(_stage_layers(reference / "scene.usda"))
    resumed, whole = len(read_surfels_ply(out / "surfels.ply")), len(read_surfels_ply(reference / "surfels.ply"))
    assert abs(resumed - whole) <= SURFEL_COUNT_TOLERANCE * whole


# ---- faults injected at random moments ------------------------------------------------------------------------

KILLS = 20  # kill moments over one run
KILL_SEED = 5
# (kind of file, phase) that a kill must come at, whatever the draw: during the write of a layer, a checkpoint
# and a spilled region; during the summary's, the last moment a finished run still needs its checkpoint, and
# right after it, before the checkpoint and spilled surfels are deleted
MUST_KILL = (("layer", "during"), ("checkpoint", "during"), ("spill", "during"), ("summary", "during"),
             ("summary", "after"))


class _RunServer:
    """tests/kill_points.py serving runs of the command line, each in a process forked for it."""

    def __init__(self, folder: Path):
        self.folder, self.runs = folder, 0
        script = Path(__file__).with_name("kill_points.py")
        self.proc = subprocess.Popen([sys.executable, str(script)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"})

    def run(self, argv: list[str], *, moment=None, record=False) -> tuple[int, list[dict], str]:
        """(exit code, the points its log got, its stdout and stderr)."""
        self.runs += 1
        log, output = self.folder / f"points_{self.runs}.jsonl", self.folder / f"output_{self.runs}.txt"
        self.proc.stdin.write(json.dumps({"argv": argv, "log": str(log), "output": str(output), "moment": moment,
                                          "record": record}) + "\n")
        self.proc.stdin.flush()
        code = json.loads(self.proc.stdout.readline())["returncode"]
        points = [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []
        return code, points, output.read_text() if output.exists() else ""

    def close(self):
        self.proc.stdin.close()
        self.proc.wait(timeout=60)
        self.proc.stdout.close()


def _kill_moments(points: list[dict], rng: np.random.Generator) -> list[dict]:
    """KILLS moments among the points of a run (tests/kill_points.py) and their phases, in the order of the run:
    one at each (kind, phase) of MUST_KILL, at a random write of that kind, and the rest each of a kind drawn
    first (a frame's start, a spilled region, a layer, the root, a checkpoint, a final output...: spills are
    most of the points), then a point of that kind and a phase."""
    from kill_points import PHASES

    moments = [(i, phase) for i, p in enumerate(points) for phase in ((None,) if p["kind"] == "map" else PHASES)]
    forced = []
    for kind, phase in MUST_KILL:
        writes = [i for i, p in enumerate(points) if p["kind"] == kind]
        assert writes, f"the run writes no {kind}"
        forced.append((writes[rng.integers(len(writes))], phase))
    by_kind: dict[str, list] = {}
    for m in moments:
        by_kind.setdefault(points[m[0]]["kind"], []).append(m)
    drawn = forced
    while len(drawn) < KILLS:
        kinds = [k for k, ms in by_kind.items() if any(m not in drawn for m in ms)]
        left = [m for m in by_kind[kinds[rng.integers(len(kinds))]] if m not in drawn]
        drawn.append(left[rng.integers(len(left))])
    order = {None: 0, **{phase: k for k, phase in enumerate(PHASES)}}
    drawn.sort(key=lambda m: (m[0], order[m[1]]))
    return [{**points[i], "phase": phase, "share": float(rng.uniform())} for i, phase in drawn]


def _done_before(points: list[dict], moment: dict, kind: str) -> bool:
    """Whether a rename of that kind finished in the run before the kill at moment."""
    key = (moment["frame"], moment["ordinal"])
    return any(p["kind"] == kind and ((p["frame"], p["ordinal"]) < key or
                                      ((p["frame"], p["ordinal"]) == key and moment["phase"] == "after"))
               for p in points)


def test_run_killed_at_random_moments_of_every_kind_resumes_to_the_same_files(tmp_path):
    """kill -9 at KILLS moments of one run drawn at random (seeded) among every file's write and every frame's
    start: during a write (the temporary file cut short), before or after its rename; those of MUST_KILL always
    among them (during a layer's, a checkpoint's, a spilled region's and the summary's write, right after the
    summary's). Each kill's run is the `--resume` of the kill before, and each dies exactly at its moment (the
    resumed runs meet the points of the run never killed). After each kill the stage opens with every layer
    it lists, every layer on disk is byte for byte that of the run never killed, and from the first checkpoint
    on there is one, readable and naming only spilled files that exist, until the summary says the run
    finished. The last `--resume` ends with the files of the run never killed, bit for bit (CPU), and nothing
    else: no checkpoint, spilled surfel or temporary file."""
    data = {**TINY, "source": {**TINY["source"], "max_frames": 8}, "mapping": {"iterations": 5, "n_obs": 2},
            "memory": ON_DISK, "device": "cpu"}
    scene = tmp_path / "faults.yaml"
    scene.write_text(yaml.safe_dump(data))
    server = _RunServer(tmp_path)
    try:
        whole = tmp_path / "whole"
        code, points, output = server.run([str(scene), "--out", str(whole)], record=True)
        assert code == 0, output
        reference = _run_files(whole)
        out = tmp_path / "killed"
        moments = _kill_moments(points, np.random.default_rng(KILL_SEED))
        hit = []
        for moment in moments:
            code, logged, output = server.run([str(scene), "--out", str(out), *(("--resume",) if hit else ())],
                                              moment=moment)
            assert code == -signal.SIGKILL and "Traceback" not in output, output
            point = {k: moment[k] for k in ("frame", "ordinal", "kind", "file")}
            assert logged[-1] == {**point, "phase": moment["phase"]}
            # from its first frame on, the run wrote what the run never killed wrote there, in the same order
            mapped = [p for p in logged[:-1] if p["frame"] >= 0]
            if mapped:
                assert mapped == points[points.index(mapped[0]):points.index(point)]
            hit.append(logged[-1])
            layers_on_stage = []
            if _done_before(points, moment, "root"):
                layers_on_stage = [p for p in _stage_layers(out / "scene.usda") if "update_" in p]
            for layer in (out / "layers").glob("update_*.usdc"):
                assert layer.read_bytes() == reference[f"layers/{layer.name}"], layer.name
            if _done_before(points, moment, "summary"):  # finished: --resume only deletes what is left
                assert "error" not in json.loads((out / "summary.json").read_text())
            elif _done_before(points, moment, "checkpoint"):
                saved = read_checkpoint(out / CHECKPOINT_NAME)
                assert all(Path(str(p)).is_file() for p in saved["reconstructor/mapper/offload/disk_paths"])
                assert len(layers_on_stage) >= int(saved["outputs/updates"])
        code, _, output = server.run([str(scene), "--out", str(out), "--resume"])
        assert code == 0 and "Traceback" not in output, output
    finally:
        server.close()
    for kind, phase in MUST_KILL:
        assert any(h["kind"] == kind and h["phase"] == phase for h in hit), (kind, phase)
    files = _run_files(out)
    assert sorted(files) == sorted(reference)
    for name, content in reference.items():
        assert files[name] == content, name


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS], ids=["disk_full", "read_only"])
def test_a_folder_that_stops_taking_files_mid_run_ends_in_a_named_error_and_resumes_once_it_does(
        tmp_path, monkeypatch, capsys, code):
    """From the third layer on every file fails to land (simulated: the rename raises the error a full disk or a
    folder turned read-only gives). The run ends in one error line naming the layer, with exit code 1 and the two
    complete layers on the stage; once files land again, `--resume` ends with the files of a run never stopped."""
    from warpgs.run import main

    data = {**TINY, "source": {**TINY["source"], "max_frames": 8}, "device": "cpu"}
    scene = tmp_path / "scene.yaml"
    scene.write_text(yaml.safe_dump(data))
    assert main([str(scene), "--out", str(tmp_path / "whole")]) == 0
    out, real, refused = tmp_path / "stopped", os.replace, []

    def replace(src, dst, *args, **kwargs):
        if refused or os.fspath(dst).endswith("update_0002.usdc"):
            refused.append(dst)
            raise OSError(code, os.strerror(code), os.fspath(dst))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(os, "replace", replace)
    capsys.readouterr()
    assert main([str(scene), "--out", str(out)]) == 1
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("warpgs: error:")]
    assert len(errors) == 1 and str(out / "layers" / "update_0002.usdc") in errors[0]
    assert os.strerror(code) in errors[0]
    monkeypatch.undo()
    assert [p for p in _stage_layers(out / "scene.usda") if "update_" in p] == [
        "./layers/update_0001.usdc", "./layers/update_0000.usdc"]
    assert not list(out.rglob(".tmp*"))
    assert main([str(scene), "--out", str(out), "--resume"]) == 0
    files, whole = _run_files(out), _run_files(tmp_path / "whole")
    assert sorted(files) == sorted(whole)
    for name, content in whole.items():
        assert files[name] == content, name
