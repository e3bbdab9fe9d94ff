"""Scene-file schema: every class of error is a ConfigError (exit code 2) naming the file, the key path and
what was expected; the defaults are the paper's parameters (§3.2-3.4, §4.1)."""

from __future__ import annotations

import pytest

from warpgs.config import Config, config_from_dict, load_config
from warpgs.errors import ConfigError

SYNTHETIC = {"type": "synthetic", "scene": "room"}


def write(tmp_path, text: str, name: str = "scene.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def load_error(path) -> ConfigError:
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert err.value.exit_code == 2
    assert str(path) in str(err.value)
    return err.value


def dict_error(data, file="scenes/test.yaml") -> ConfigError:
    with pytest.raises(ConfigError) as err:
        config_from_dict(data, file=file)
    assert err.value.exit_code == 2
    assert str(err.value).startswith(f"{file}: ")
    return err.value


# ---- defaults -------------------------------------------------------------------------------------------

def test_defaults_are_the_papers_parameters():
    cfg = config_from_dict({"source": SYNTHETIC})
    m, g = cfg.mapping, cfg.meshing
    assert (cfg.resolved_window(), cfg.resolved_iterations()) == (6, 50)  # §4.1, Replica
    assert (m.lambda_color, m.lambda_depth, m.lambda_plane, m.lambda_normal, m.lambda_sparse) == (0.8, 1.0, 0.05, 0.2,
                                                                                                 0.001)
    assert (m.knn, m.init_scale, m.init_opacity, m.transparent_opacity) == (4, 1.5, 0.99, 0.1)  # §3.2, §3.3
    assert (m.n_obs, m.eps_gs) == (10, 0.1)  # freezing, §3.4 and §4.1
    assert (g.tau, g.opacity_min, g.k, g.normal_consistency, g.min_angle_deg, g.remesh_iterations) == (
        0.001, 0.9, 4, 0.9, 10.0, 3)  # geometric set and triangulation, §3.4
    assert cfg.device == "auto" and cfg.source.stride == 1 and cfg.source.on_bad_frame == "error"


def test_scannetpp_defaults_to_window_3_and_75_iterations(tmp_path):
    cfg = config_from_dict({"source": {"type": "scannetpp", "path": str(tmp_path)}})
    assert (cfg.resolved_window(), cfg.resolved_iterations()) == (3, 75)


def test_recorded_poses_are_aligned_to_the_map_unless_the_scene_file_says_otherwise(tmp_path):
    assert not config_from_dict({"source": SYNTHETIC}).resolved_align_poses()  # exact poses
    redwood = {"type": "redwood", "path": str(tmp_path)}
    assert config_from_dict({"source": redwood}).resolved_align_poses()
    assert not config_from_dict({"source": redwood, "mapping": {"align_poses": False}}).resolved_align_poses()
    assert config_from_dict({"source": SYNTHETIC, "mapping": {"align_poses": True}}).resolved_align_poses()


def test_explicit_window_and_iterations_win_over_format_defaults(tmp_path):
    cfg = config_from_dict({"source": {"type": "scannetpp", "path": str(tmp_path)},
                            "mapping": {"window": 4, "iterations": 0}})
    assert (cfg.resolved_window(), cfg.resolved_iterations()) == (4, 0)


def test_valid_file_loads_with_name_from_file_and_path_resolved_against_it(tmp_path):
    (tmp_path / "data" / "seq").mkdir(parents=True)
    path = write(tmp_path, "source:\n  type: tum\n  path: data/seq\n  stride: 2\nmapping:\n  lambda_depth: 2\n",
                 name="office.yaml")
    cfg = load_config(path)
    assert isinstance(cfg, Config)
    assert cfg.name == "office" and cfg.file == str(path)
    assert cfg.source.path == str(tmp_path / "data" / "seq")
    assert cfg.source.stride == 2 and cfg.mapping.lambda_depth == 2.0 and isinstance(cfg.mapping.lambda_depth, float)


# ---- unknown keys ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("data, key, suggestion", [
    ({"source": SYNTHETIC, "mapping": {"iteratons": 3}}, "mapping.iteratons", "iterations"),
    ({"source": {**SYNTHETIC, "strid": 2}}, "source.strid", "stride"),
    ({"source": SYNTHETIC, "meshing": {"min_angle": 5}}, "meshing.min_angle", "min_angle_deg"),
    ({"sourse": SYNTHETIC}, "sourse", "source"),
])
def test_unknown_key_names_key_path_and_suggests_close_match(data, key, suggestion):
    err = dict_error(data)
    assert err.key == key
    assert f"{key}: unknown key (did you mean '{suggestion}'?)" in str(err)


def test_unknown_key_without_close_match_lists_allowed_keys():
    err = dict_error({"source": SYNTHETIC, "output": {"zzz": 1}})
    assert "output.zzz: unknown key; allowed here: " in str(err)
    assert all(name in str(err) for name in ("folder", "usd", "ply", "layer_every"))


def test_unknown_key_in_file_names_file(tmp_path):
    path = write(tmp_path, "source:\n  type: synthetic\nmapping:\n  iteratons: 10\n")
    err = load_error(path)
    assert "mapping.iteratons" in str(err) and "'iterations'" in str(err)


# ---- wrong types ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("data, key, expected", [
    ({"source": SYNTHETIC, "mapping": {"iterations": "fifty"}}, "mapping.iterations", "expected an integer (or null)"),
    ({"source": SYNTHETIC, "mapping": {"knn": 4.0}}, "mapping.knn", "expected an integer"),
    ({"source": SYNTHETIC, "mapping": {"knn": True}}, "mapping.knn", "expected an integer"),
    ({"source": SYNTHETIC, "meshing": {"tau": "small"}}, "meshing.tau", "expected a number"),
    ({"source": SYNTHETIC, "output": {"usd": "yes"}}, "output.usd", "expected true or false"),
    ({"source": {**SYNTHETIC, "scene": 3}}, "source.scene", "expected a string"),
    ({"source": SYNTHETIC, "mapping": [1, 2]}, "mapping", "expected a mapping with keys window, iterations"),
    ({"source": "synthetic"}, "source", "expected a mapping with keys type, path"),
    ({"source": SYNTHETIC, "mapping": {"lambda_color": float("nan")}}, "mapping.lambda_color", "finite number"),
])
def test_wrong_type_names_key_value_and_expected_type(data, key, expected):
    err = dict_error(data)
    assert err.key == key
    assert expected in str(err)


def test_wrong_type_in_file_names_file(tmp_path):
    err = load_error(write(tmp_path, "source:\n  type: synthetic\nmeshing:\n  k: four\n"))
    assert "meshing.k: got 'four', expected an integer" in str(err)


def test_infinite_number_in_file_is_rejected(tmp_path):
    err = load_error(write(tmp_path, "source:\n  type: synthetic\nmapping:\n  lambda_plane: .inf\n"))
    assert "mapping.lambda_plane: got inf, expected a finite number" in str(err)


# ---- out of range ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("data, key, expected", [
    ({"source": {**SYNTHETIC, "stride": 0}}, "source.stride", "got 0, expected a value >= 1"),
    ({"source": {**SYNTHETIC, "max_frames": 0}}, "source.max_frames", "expected a value >= 1"),
    ({"source": {**SYNTHETIC, "depth_scale": 0}}, "source.depth_scale", "expected a value > 0"),
    ({"source": SYNTHETIC, "mapping": {"init_opacity": 0}}, "mapping.init_opacity", "expected a value in (0, 1]"),
    ({"source": SYNTHETIC, "mapping": {"init_opacity": 1.5}}, "mapping.init_opacity", "expected a value in (0, 1]"),
    ({"source": SYNTHETIC, "mapping": {"knn": 17}}, "mapping.knn", "expected a value in [1, 16]"),
    ({"source": SYNTHETIC, "mapping": {"lambda_sparse": -0.1}}, "mapping.lambda_sparse", "expected a value >= 0"),
    ({"source": SYNTHETIC, "mapping": {"add_spacing": -0.01}}, "mapping.add_spacing", "expected a value >= 0"),
    ({"source": SYNTHETIC, "mapping": {"add_color_spacing": -0.01}}, "mapping.add_color_spacing",
     "expected a value >= 0"),
    ({"source": SYNTHETIC, "mapping": {"pixels_per_iteration": 0}}, "mapping.pixels_per_iteration",
     "expected a value >= 1"),
    ({"source": SYNTHETIC, "meshing": {"tau": 0}}, "meshing.tau", "expected a value > 0"),
    ({"source": SYNTHETIC, "meshing": {"min_angle_deg": 61}}, "meshing.min_angle_deg", "expected a value in [0, 60]"),
    ({"source": SYNTHETIC, "meshing": {"normal_consistency": -1.5}}, "meshing.normal_consistency", "[-1, 1]"),
    ({"source": SYNTHETIC, "meshing": {"normal_filter_passes": -1}}, "meshing.normal_filter_passes", "[0, 8]"),
    ({"source": SYNTHETIC, "meshing": {"boundary_margin": 2.5}}, "meshing.boundary_margin", "[0, 2]"),
    ({"source": SYNTHETIC, "output": {"layer_every": 0}}, "output.layer_every", "expected a value >= 1"),
    ({"source": SYNTHETIC, "cpu_threads": 0}, "cpu_threads", "got 0, expected a value >= 1"),
])
def test_out_of_range_names_key_and_range(data, key, expected):
    err = dict_error(data)
    assert err.key == key
    assert expected in str(err)


# ---- bad literals and values ----------------------------------------------------------------------------

def test_bad_source_type_lists_choices_and_suggests(tmp_path):
    err = dict_error({"source": {"type": "replika", "path": str(tmp_path)}})
    assert err.key == "source.type"
    assert "'synthetic', 'replica', 'tum', 'redwood', 'scannetpp'" in str(err)
    assert "did you mean 'replica'?" in str(err)


def test_bad_on_bad_frame_value():
    err = dict_error({"source": {**SYNTHETIC, "on_bad_frame": "ignore"}})
    assert err.key == "source.on_bad_frame" and "one of 'error', 'skip'" in str(err)


def test_unknown_synthetic_scene_lists_scenes():
    err = dict_error({"source": {"type": "synthetic", "scene": "rooom"}})
    assert err.key == "source.scene" and "room" in str(err)


@pytest.mark.parametrize("device", ["gpu", "cuda:x", "CUDA"])
def test_bad_device(device):
    err = dict_error({"source": SYNTHETIC, "device": device})
    assert err.key == "device" and "auto, cpu, cuda or cuda:N" in str(err)


@pytest.mark.parametrize("device", ["auto", "cpu", "cuda", "cuda:1"])
def test_good_device(device):
    assert config_from_dict({"source": SYNTHETIC, "device": device}).device == device


# ---- required source and data folder --------------------------------------------------------------------

def test_missing_source_is_an_error():
    err = dict_error({"mapping": {"iterations": 3}})
    assert err.key == "source" and "missing" in str(err)


def test_missing_source_type_is_an_error():
    err = dict_error({"source": {"path": "/tmp"}})
    assert err.key == "source.type" and "missing" in str(err)


def test_dataset_source_without_path_is_an_error():
    err = dict_error({"source": {"type": "tum"}})
    assert err.key == "source.path" and "needs the dataset folder" in str(err)


def test_missing_data_folder_names_the_resolved_path(tmp_path):
    path = write(tmp_path, "source:\n  type: replica\n  path: no/such/folder\n")
    err = load_error(path)
    assert err.key == "source.path"
    assert str(tmp_path / "no" / "such" / "folder") in str(err) and "does not exist" in str(err)


def test_data_path_is_absolute_when_scene_file_path_is_relative(tmp_path, monkeypatch):
    (tmp_path / "data").mkdir()
    write(tmp_path, "source:\n  type: tum\n  path: data\n")
    monkeypatch.chdir(tmp_path)
    assert load_config("scene.yaml").source.path == str(tmp_path / "data")


# ---- nested optional mappings ---------------------------------------------------------------------------

INTRINSICS = {"width": 640, "height": 480, "fx": 525.0, "fy": 525.0, "cx": 319.5, "cy": 239.5}


def test_intrinsics_override_is_parsed(tmp_path):
    cfg = config_from_dict({"source": {"type": "tum", "path": str(tmp_path), "intrinsics": INTRINSICS}})
    assert (cfg.source.intrinsics.width, cfg.source.intrinsics.fx) == (640, 525.0)


@pytest.mark.parametrize("change, key, expected", [
    ({"fyy": 525.0}, "source.intrinsics.fyy", "unknown key (did you mean 'fy'?)"),
    ({"fx": -1.0}, "source.intrinsics.fx", "expected a value > 0"),
    ({"width": None}, "source.intrinsics.width", "expected an integer"),
])
def test_error_inside_intrinsics_names_the_inner_key(tmp_path, change, key, expected):
    intrinsics = {k: v for k, v in {**INTRINSICS, **change}.items() if v is not None}
    err = dict_error({"source": {"type": "tum", "path": str(tmp_path), "intrinsics": intrinsics}})
    assert err.key == key and expected in str(err)


# ---- file-level problems --------------------------------------------------------------------------------

def test_invalid_yaml_gives_line_and_column(tmp_path):
    err = load_error(write(tmp_path, "source:\n  type: synthetic\n mapping: 3\n"))
    assert "not valid YAML: line 3, column 2" in str(err)


def test_unclosed_bracket_gives_line_and_column(tmp_path):
    err = load_error(write(tmp_path, "source:\n  type: tum\n  path: [unclosed\n"))
    assert "not valid YAML: line 4, column 1" in str(err)


@pytest.mark.parametrize("text, kind", [("- 1\n- 2\n", "list"), ("just a string\n", "str"), ("42\n", "int")])
def test_non_mapping_top_level(tmp_path, text, kind):
    err = load_error(write(tmp_path, text))
    assert f"expected a mapping at the top level, got {kind}" in str(err)


def test_empty_file_is_an_error(tmp_path):
    err = load_error(write(tmp_path, ""))
    assert "scene file is empty" in str(err)


def test_missing_scene_file(tmp_path):
    err = load_error(tmp_path / "nope.yaml")
    assert "scene file does not exist" in str(err)


def test_binary_file_is_not_text(tmp_path):
    path = tmp_path / "scene.yaml"
    path.write_bytes(b"\xff\xfe\x00\x01binary")
    assert "not a text file" in str(load_error(path))


def test_python_tags_are_not_executed(tmp_path):
    err = load_error(write(tmp_path, "source: !!python/object/apply:os.system ['true']\n"))
    assert "not valid YAML" in str(err)


def test_load_config_takes_overrides_checked_like_the_file(tmp_path):
    """load_config("room", {...}): the built-in scene by name, with settings by dotted key on top; summary.json's
    scene_file (cfg.path) stays the file's path."""
    cfg = load_config("room", {"source.max_frames": 3, "mapping.iterations": 2})
    assert cfg.source.max_frames == 3 and cfg.mapping.iterations == 2 and cfg.source.scene == "room"
    assert cfg.path.endswith("room.yaml") and cfg.file == f"{cfg.path} (with options)"
    assert load_config("room").file == load_config("room").path
    with pytest.raises(ConfigError, match=r"room\.yaml \(with options\): source\.max_frames: got 0"):
        load_config("room", {"source.max_frames": 0})


def test_overrides_fill_empty_sections_and_refuse_a_value_on_the_way(tmp_path):
    path = write(tmp_path, "source: {type: synthetic}\nmapping:\n")
    assert load_config(path, {"mapping.iterations": 4}).mapping.iterations == 4
    with pytest.raises(ConfigError, match="source.type: is no section"):
        load_config(path, {"source.type.name": "room"})
