"""The command line on bad input: one clear line on stderr, the documented exit code, never a traceback, and the
output written before a failure stays readable."""

import dataclasses
import json
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml

from fixtures import intrinsics_config, write_replica
from warpgs.run import main

ROOM = {"source": {"type": "synthetic", "scene": "room", "max_frames": 2,
                   "intrinsics": {"width": 32, "height": 24, "fx": 28, "fy": 28, "cx": 15.5, "cy": 11.5}},
        "mapping": {"iterations": 2}, "meshing": {"max_edge": 0.2}, "output": {"progress": False}, "device": "cpu"}


def _write(tmp_path, data, name="scene.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def _cli(*args, timeout=120):
    """Run `python -m warpgs.run` in a fresh process: (exit code, stderr)."""
    done = subprocess.run([sys.executable, "-m", "warpgs.run", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout)
    assert "Traceback" not in done.stderr, done.stderr
    return done.returncode, done.stderr


def _main(capsys, *args):
    """Run `warpgs.run.main` in this process: (exit code, stderr)."""
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return code, err


def _replica(tmp_path, n=4, meshing=None, output=None, **source):
    """A tiny Replica-format dataset and a scene file reading it (CPU, 2 iterations, a layer per frame; meshing,
    output: more settings of those sections). Depth is a wall 1.5 m in front of every camera, so the run has a
    mesh to write."""
    frames = write_replica(tmp_path / "data", n=n)
    for f in frames:
        cv2.imwrite(f.files[1], np.full(f.depth.shape, round(1.5 * 6553.5), np.uint16))
    intr = {k: (int(v) if k in ("width", "height") else float(v))
            for k, v in dataclasses.asdict(intrinsics_config(frames[0])).items()}
    scene = _write(tmp_path, {"source": {"type": "replica", "path": "data", "intrinsics": intr, **source},
                              "mapping": {"iterations": 2}, "meshing": {"max_edge": 0.2, **(meshing or {})},
                              "output": {"progress": False, "layer_every": 1, **(output or {})},
                              "device": "cpu"})
    return scene, frames


def test_misspelt_key_exits_2_and_names_the_key(tmp_path, capsys):
    scene = _write(tmp_path, {**ROOM, "maping": {"iterations": 2}})
    for code, err in (_cli(scene), _main(capsys, scene)):
        assert code == 2
        assert "maping" in err and "did you mean 'mapping'" in err and str(scene) in err


def test_missing_data_folder_names_the_path(tmp_path, capsys):
    scene = _write(tmp_path, {"source": {"type": "tum", "path": "no/such/folder"}})
    for code, err in (_cli(scene), _main(capsys, scene)):
        assert code == 2
        assert str(tmp_path / "no" / "such" / "folder") in err


def test_missing_scene_file_exits_2(tmp_path, capsys):
    code, err = _main(capsys, tmp_path / "nothing.yaml")
    assert code == 2 and "does not exist" in err


def test_built_in_scene_names_resolve_to_their_shipped_files(capsys):
    """`python -m warpgs.run room_kinect` reads the shipped scene file (shown by the error an out-of-range
    option gets, which names the file)."""
    for name in ("room", "studio_kinect"):
        code, err = _main(capsys, name, "--max-frames", "0")
        assert code == 2 and f"{name}.yaml" in err and "max_frames" in err


def test_built_in_scene_names_load_from_python_too():
    import warpgs

    cfg = warpgs.load_config("studio_kinect")
    assert cfg.source.scene == "studio" and cfg.source.depth_noise


def test_version_and_usage_name_the_program(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--version"])
    assert exit_info.value.code == 0
    import warpgs

    assert capsys.readouterr().out.strip() == f"warpgs {warpgs.__version__}"
    code, err = _main(capsys)
    assert code == 2 and err.startswith("usage: python -m warpgs.run")


def test_the_console_script_names_itself_in_its_usage(capsys, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["/usr/local/bin/warpgs"])
    code, err = _main(capsys)
    assert code == 2 and err.startswith("usage: warpgs ")


def test_set_options_are_checked_like_the_scene_file(tmp_path, capsys):
    scene = _write(tmp_path, ROOM)
    code, err = _main(capsys, scene, "--set", "mapping.iterations=-1", "--out", tmp_path / "o")
    assert code == 2 and f"{scene} (with options)" in err and "mapping.iterations" in err and ">= 0" in err
    code, err = _main(capsys, scene, "--set", "device.name=cpu", "--out", tmp_path / "o")
    assert code == 2 and "device" in err and "no section" in err
    code, err = _main(capsys, scene, "--set", "iterations=3")
    assert code == 2 and "SECTION.KEY=VALUE" in err


def test_a_cpu_run_prints_only_its_summary_and_names_its_scene_file(tmp_path):
    """With --device cpu neither Warp's banner, its module-load lines nor its note that no CUDA driver was found
    are printed; summary.json's scene_file stays the file's path when options are given."""
    scene, out = _write(tmp_path, ROOM), tmp_path / "out"
    done = subprocess.run([sys.executable, "-m", "warpgs.run", str(scene), "--device", "cpu", "--out", str(out),
                           "--no-progress", "--set", "mapping.iterations=1"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0 and done.stderr == ""
    assert done.stdout.startswith("scene: 2 frames") and "Warp" not in done.stdout and "Module" not in done.stdout
    assert json.loads((out / "summary.json").read_text())["scene_file"] == str(scene)


def test_a_missing_cuda_device_is_a_config_error_in_the_api_too():
    import warpgs
    from warpgs.errors import ConfigError

    with pytest.raises(ConfigError, match="cuda:7"):
        warpgs.Reconstructor(warpgs.load_config("room"), device="cuda:7")


def test_an_output_that_cannot_be_written_exits_1_and_keeps_the_rest(tmp_path, capsys):
    """summary.json blocked (a folder of that name): exit 1 naming it, the mesh and the stage written."""
    out = tmp_path / "o"
    (out / "summary.json").mkdir(parents=True)
    code, err = _main(capsys, _write(tmp_path, ROOM), "--out", out)
    assert code == 1 and str(out / "summary.json") in err and "cannot write" in err
    assert (out / "mesh.ply").is_file() and (out / "scene.usda").is_file()


@pytest.mark.parametrize("device", ["cuda:7", "tpu"])
def test_unknown_device_exits_2_with_a_message(tmp_path, capsys, device):
    # cuda:7 exists on no machine this runs on; tpu is not a device name at all
    scene = _write(tmp_path, ROOM)
    for code, err in (_cli(scene, "--device", device, "--out", tmp_path / "o"),
                      _main(capsys, scene, "--device", device, "--out", tmp_path / "o")):
        assert code == 2
        assert device in err and "device" in err


@pytest.mark.parametrize("value, expected", [("abc", "invalid int value"), ("0", "max_frames"),
                                             ("-3", "max_frames"), ("1.5", "invalid int value")])
def test_bad_max_frames_exits_2(tmp_path, capsys, value, expected):
    scene = _write(tmp_path, ROOM)
    code, err = _main(capsys, scene, "--max-frames", value, "--out", tmp_path / "o")
    assert code == 2 and expected in err


def test_bad_max_frames_from_a_subprocess(tmp_path):
    code, err = _cli(_write(tmp_path, ROOM), "--max-frames", "zero")
    assert code == 2 and "--max-frames" in err


def test_corrupt_frame_stops_with_the_file_named_and_keeps_valid_outputs(tmp_path):
    from pxr import Usd

    scene, frames = _replica(tmp_path)
    bad = tmp_path / "data" / "results" / "frame000002.jpg"
    bad.write_bytes(b"\xff\xd8\xff\xe0 this is not the rest of a JPEG")
    out = tmp_path / "out"
    code, err = _cli(scene, "--out", out)
    assert code == 3
    assert str(bad) in err and "frame 2" in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == 2 and str(bad) in summary["error"]
    stage = Usd.Stage.Open(str(out / "scene.usda"))
    assert stage.GetPrimAtPath("/World/Surfels")
    assert len([p for p in stage.GetRootLayer().subLayerPaths if "update_" in p]) >= 2


def test_a_corrupt_frame_after_an_overlapped_update_keeps_that_update(tmp_path, capsys):
    """meshing.overlap: frame 1's mesh update waits for frame 2's step, which never comes (no checkpoint
    flushed it: one layer per 10 frames); the run still writes it."""
    meshes = []
    for overlap in (False, True):
        scene, _ = _replica(tmp_path / str(overlap), meshing={"overlap": overlap}, output={"layer_every": 10})
        (tmp_path / str(overlap) / "data" / "results" / "frame000002.jpg").write_bytes(b"\xff\xd8 not a JPEG")
        code, err = _main(capsys, scene, "--out", tmp_path / str(overlap) / "out")
        assert code == 3 and "frame 2" in err
        summary = json.loads((tmp_path / str(overlap) / "out" / "summary.json").read_text())
        assert summary["frames"] == 2 and summary["triangles"] > 0
        meshes.append((tmp_path / str(overlap) / "out" / "mesh.ply").read_bytes())
    assert meshes[0] == meshes[1]


def test_on_bad_frame_skip_continues_past_a_corrupt_frame(tmp_path, capsys):
    scene, frames = _replica(tmp_path, on_bad_frame="skip")
    bad = tmp_path / "data" / "results" / "depth000001.png"
    bad.write_bytes(bad.read_bytes()[:40])  # truncated
    out = tmp_path / "out"
    code, err = _main(capsys, scene, "--out", out)
    assert code == 0
    assert "skipping" in err and str(bad) in err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["frames"] == len(frames) - 1 and summary["frames_skipped"] == 1


def test_resume_without_a_checkpoint_starts_from_the_first_frame(tmp_path, capsys):
    scene = _write(tmp_path, ROOM)
    code, err = _main(capsys, scene, "--resume", "--out", tmp_path / "o")
    assert code == 0 and "no checkpoint" in err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["frames"] == 2


def test_resume_with_other_settings_exits_2_naming_the_setting(tmp_path, capsys):
    out = tmp_path / "o"
    kept = {"progress": False, "layer_every": 1, "keep_checkpoint": True}
    assert _main(capsys, _write(tmp_path, {**ROOM, "output": kept}), "--out", out)[0] == 0
    changed = _write(tmp_path, {**ROOM, "mapping": {"iterations": 3}, "output": kept}, "changed.yaml")
    code, err = _main(capsys, changed, "--resume", "--out", out, "--max-frames", 3)  # longer: not finished yet
    assert code == 2 and "mapping.iterations" in err and "checkpoint" in err


def _files_on_disk(folder):
    return sorted(str(p) for p in folder.rglob("*") if p.is_file())


@pytest.mark.parametrize("keep", [False, True])
def test_a_finished_run_lists_every_file_it_left_and_keeps_a_checkpoint_only_when_asked(tmp_path, capsys, keep):
    out = tmp_path / "o"
    scene = _write(tmp_path, {**ROOM, "output": {"progress": False, "layer_every": 1, "keep_checkpoint": keep}})
    assert main([str(scene), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["files"] == _files_on_disk(out)  # the folder as a listing of it finds it
    assert (out / "checkpoint.npz").is_file() == keep
    assert summary["checkpoint"] == (str(out / "checkpoint.npz") if keep else None)
    assert str(out / "mesh.ply") in summary["files"] and str(out / "layers" / "update_0000.usdc") in summary["files"]
    sizes = sum((out / p).stat().st_size for p in summary["files"] if not p.endswith("summary.json"))
    assert summary["files_mb"] == pytest.approx(sizes / 2**20)
    line = next(line for line in printed.splitlines() if "left on disk" in line)
    assert f"{len(summary['files'])} files" in line and ("checkpoint kept" in line) == keep


def test_resume_of_a_finished_run_says_so_in_one_line_and_changes_nothing(tmp_path, capsys):
    out = tmp_path / "o"
    scene = _write(tmp_path, {**ROOM, "output": {"progress": False, "layer_every": 1}})
    assert main([str(scene), "--out", str(out)]) == 0
    capsys.readouterr()
    before = {p: (out / p).read_bytes() for p in _files_on_disk(out)}
    assert main([str(scene), "--out", str(out), "--resume"]) == 0
    printed = capsys.readouterr()
    assert printed.out == "" and len(printed.err.splitlines()) == 1 and "already finished (2 frames)" in printed.err
    assert {p: (out / p).read_bytes() for p in _files_on_disk(out)} == before
    # asked for more frames than it mapped: it says the checkpoint that would continue it is gone
    assert main([str(scene), "--out", str(out), "--resume", "--max-frames", "3"]) == 0
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "keep_checkpoint" in err
