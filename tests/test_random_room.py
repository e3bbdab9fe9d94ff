"""The random room family (warpgs.scenes.random_room), its scene-file form and a short run on one of its rooms."""

import json

import numpy as np
import pytest
import yaml

from warpgs.config import Intrinsics, SourceConfig, config_from_dict, load_config
from warpgs.errors import ConfigError
from warpgs.run import main
from warpgs.scenes import get_scene, random_room
from warpgs.scenes.primitives import Rect
from warpgs.scenes.random_room import (CLEARANCE, EYE_HEIGHTS, OBJECT_COUNTS, ROOM_HEIGHTS, ROOM_SIDES,
                                       TEXTURE_SCALES, VIEWS, _palette)
from warpgs.sources.synthetic import SyntheticSource

SEEDS = range(24)
TINY = {"width": 64, "height": 48, "fx": 52.0, "fy": 52.0, "cx": 31.5, "cy": 23.5}  # the default field of view


def test_a_seed_builds_the_same_room_every_time_and_seeds_differ():
    a, b, c = random_room(7), random_room(7), random_room(8)
    np.testing.assert_array_equal(a.vertices, b.vertices)
    np.testing.assert_array_equal(a.faces, b.faces)
    np.testing.assert_array_equal(a.trajectory.poses(), b.trajectory.poses())
    assert a.texture_table()["scale"].tolist() == b.texture_table()["scale"].tolist()
    assert (a.view, a.objects) == (b.view, b.objects)
    assert a.vertices.shape != c.vertices.shape or not np.array_equal(a.vertices, c.vertices)


@pytest.mark.parametrize("seed", SEEDS)
def test_rooms_objects_textures_and_paths_stay_in_their_ranges(seed):
    scene = get_scene("random", seed)
    assert all(isinstance(p, Rect) for p in scene.primitives[:6]) and not any(isinstance(p, Rect) for p in scene.primitives[6:])
    lo, hi = scene.vertices.min(axis=0), scene.vertices.max(axis=0)
    sides, height = hi[:2] - lo[:2], hi[2] - lo[2]
    assert np.all((ROOM_SIDES[0] <= sides) & (sides <= ROOM_SIDES[1]))
    assert ROOM_HEIGHTS[0] <= height <= ROOM_HEIGHTS[1]
    assert OBJECT_COUNTS[0] <= len(scene.objects) <= OBJECT_COUNTS[1] and scene.view in VIEWS
    # every texture is one of the built-in scenes' at a scale within the range
    palette = {(t.kind, t.colors, t.axis): t.scale for t in _palette()}
    for p in scene.primitives:
        factor = p.texture.scale / palette[(p.texture.kind, p.texture.colors, p.texture.axis)]
        assert TEXTURE_SCALES[0] <= factor <= TEXTURE_SCALES[1]
    eyes = scene.trajectory.poses()[:, :3, 3]
    assert np.all((EYE_HEIGHTS[0] <= eyes[:, 2]) & (eyes[:, 2] <= EYE_HEIGHTS[1]))
    assert scene.distance(eyes).min() >= CLEARANCE - 1e-9
    poses = scene.trajectory.poses()
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).max() < 0.2
    R = poses[:, :3, :3]
    step = np.degrees(np.arccos(np.clip((np.einsum("nji,nji->n", R[:-1], R[1:]) - 1) / 2, -1, 1)))
    assert step.max() < 15


def test_the_cameras_look_at_walls_one_to_six_metres_away_and_some_graze():
    shares, grazing = [], []
    for seed in SEEDS:
        scene = get_scene("random", seed)
        poses = scene.trajectory.poses()
        t, prim = scene.first_hit(poses[:, :3, 3], poses[:, :3, 2])  # the optical axes
        assert np.all(prim >= 0)
        shares.append(np.mean((1.0 <= t) & (t <= 6.0)))
        grazing.append(scene.view == "along")
    assert min(shares) >= 0.75 and np.median(shares) >= 0.95
    assert any(grazing) and not all(grazing)


@pytest.mark.parametrize("seed", [2, 9])
def test_rendered_frames_have_depth_almost_everywhere(device, seed):
    src = SyntheticSource(SourceConfig(type="synthetic", scene="random", seed=seed, stride=10,
                                       intrinsics=Intrinsics(**TINY)), device=device)
    assert src.scene.name == f"random_{seed}"
    frames = list(src)
    valid = np.mean([np.mean(f.depth > 0) for f in frames])
    assert len(frames) >= 9 and valid > 0.999
    assert np.median([np.median(f.depth) for f in frames]) > 1.0


def test_scene_file_form_selects_the_room_and_rejects_a_bad_seed(tmp_path):
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "random", "seed": 12}})
    assert (cfg.source.scene, cfg.source.seed) == ("random", 12)
    shipped = load_config("random_kinect")
    assert shipped.source.scene == "random" and shipped.source.depth_noise
    with pytest.raises(ConfigError) as err:
        config_from_dict({"source": {"type": "synthetic", "scene": "random", "seed": -3}}, "rooms.yaml")
    assert "rooms.yaml" in str(err.value) and "source.seed" in str(err.value) and "-3" in str(err.value)
    assert "\n" not in str(err.value)
    with pytest.raises(ConfigError, match="source.seed"):
        config_from_dict({"source": {"type": "synthetic", "scene": "random", "seed": "one"}})
    with pytest.raises(ValueError, match="seed"):
        random_room(-1)


def test_a_bad_seed_on_the_command_line_exits_2_with_one_line(tmp_path, capsys):
    scene = tmp_path / "bad.yaml"
    scene.write_text(yaml.safe_dump({"source": {"type": "synthetic", "scene": "random", "seed": -1}}))
    assert main([str(scene), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "source.seed" in err and "Traceback" not in err


def test_a_short_run_on_a_random_room_meshes_it_close_to_the_ground_truth(tmp_path, device):
    # 6 frames, every 4th, at 64x48 and 10 iterations: a few seconds on a CPU. Measured on the CPU: accuracy
    # 0.02 cm, completion within 5 cm of what the frames saw 100 %.
    scene = tmp_path / "random3.yaml"
    scene.write_text(yaml.safe_dump({
        "source": {"type": "synthetic", "scene": "random", "seed": 3, "max_frames": 6, "stride": 4,
                   "intrinsics": TINY},
        "mapping": {"iterations": 10}, "output": {"progress": False, "usd": False}}))
    assert main([str(scene), "--out", str(tmp_path / "out"), "--device", device]) == 0
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["triangles"] > 1000
    assert summary["accuracy_cm"] < 0.5 and summary["completion_ratio"] > 0.95
