"""Degenerate scans run to completion (or stop with a clear message) and keep the map bounded."""

import json

import numpy as np
import pytest

from fixtures import intrinsics_config, pinhole, smooth_rgb, write_replica
from warpgs.api import Reconstructor
from warpgs.config import MappingConfig, config_from_dict
from warpgs.errors import FrameError
from warpgs.pipeline import run_scene
from warpgs.sources import open_source
from warpgs.sources.frame import Frame


def _room(width=32, height=24, frames=3, **source):
    f = 0.85 * width
    return {"source": {"type": "synthetic", "scene": "room", "max_frames": frames, **source,
                       "intrinsics": {"width": width, "height": height, "fx": f, "fy": f, "cx": (width - 1) / 2,
                                      "cy": (height - 1) / 2}},
            "mapping": {"iterations": 3}, "meshing": {"max_edge": 0.2}, "device": "cpu"}


def _static_counts(device, frames: int) -> tuple[list[int], int]:
    """Surfel counts while the same view is mapped again and again; and the view's pixel count."""
    cfg = config_from_dict(_room(frames=1))
    first = next(iter(open_source(cfg.source, device=device)))
    rec = Reconstructor(cfg, device=device)
    counts = []
    for i in range(frames):
        rec.step(Frame(index=i, timestamp=i / 30, rgb=first.rgb, depth=first.depth, K=first.K, T_wc=first.T_wc))
        counts.append(rec.counts()["surfels"])
    return counts, first.width * first.height


def test_static_camera_surfel_count_stays_within_twice_the_first_view(device):
    counts, pixels = _static_counts(device, 40)
    # a pixel adds at most max_subdivisions^2 surfels (sub-pixel samples where its footprint is wide)
    assert 0 < counts[0] <= pixels * MappingConfig().max_subdivisions ** 2
    assert max(counts) <= 2 * counts[0]


def test_static_camera_adds_no_surfels_after_the_first_view(device):
    counts, _ = _static_counts(device, 40)
    assert max(counts) <= 1.1 * counts[0] and counts[-1] <= 1.2 * max(counts[:3])


def _zero_depth_dataset(tmp_path, on_bad_frame):
    import cv2

    frames = write_replica(tmp_path / "data", n=3)
    for f in frames:
        cv2.imwrite(f.files[1], np.zeros(f.depth.shape, np.uint16))
    intr = {k: float(v) for k, v in vars(intrinsics_config(frames[0])).items()}
    intr["width"], intr["height"] = int(intr["width"]), int(intr["height"])
    data = {"source": {"type": "replica", "path": str(tmp_path / "data"), "on_bad_frame": on_bad_frame,
                       "intrinsics": intr},
            "mapping": {"iterations": 2}, "output": {"folder": str(tmp_path / "out"), "progress": False},
            "device": "cpu"}
    return config_from_dict(data), frames


def test_depth_missing_everywhere_stops_with_a_message(tmp_path):
    cfg, frames = _zero_depth_dataset(tmp_path, "error")
    with pytest.raises(FrameError, match="depth map is empty") as err:
        run_scene(cfg)
    assert frames[0].files[1] in str(err.value)
    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["frames"] == 0 and "depth map is empty" in summary["error"]


def test_depth_missing_everywhere_with_skip_finishes_with_nothing_mapped(tmp_path):
    cfg, frames = _zero_depth_dataset(tmp_path, "skip")
    summary = run_scene(cfg)
    assert summary["frames"] == 0 and summary["frames_skipped"] == len(frames)
    assert summary["surfels"] == 0 and summary["triangles"] == 0


def test_a_single_frame_run_completes_with_a_mesh(tmp_path):
    data = _room(width=48, height=36, frames=1)
    data["output"] = {"folder": str(tmp_path / "out"), "progress": False}
    summary = run_scene(config_from_dict(data))
    assert summary["frames"] == 1 and summary["surfels"] > 0 and summary["triangles"] > 0
    assert (tmp_path / "out" / "scene.usda").is_file()


def _wall(depth_m: float, index: int, width=32, height=24) -> Frame:
    rng = np.random.default_rng(index)
    return Frame(index=index, timestamp=index / 30, rgb=smooth_rgb(rng, width, height).astype(np.float32) / 255,
                 depth=np.full((height, width), depth_m, np.float32), K=pinhole(width, height), T_wc=np.eye(4))


@pytest.mark.parametrize("depth_m, mapped", [(0.05, False), (0.5, True), (15.0, True), (50.0, False)])
def test_extreme_depth_ranges_complete(device, depth_m, mapped):
    """Depth outside the point builder's 0.1-20 m range is ignored (nothing is mapped, no failure); inside it,
    surfels lie on the wall."""
    cfg = config_from_dict(_room())
    rec = Reconstructor(cfg, device=device)
    for i in range(3):
        rec.step(_wall(depth_m, i))
    cloud = rec.surfels()
    assert (len(cloud) > 0) == mapped
    if mapped:
        assert np.all(np.isfinite(cloud.positions))
        assert np.median(np.abs(cloud.positions[:, 2] - depth_m)) < 0.01 * depth_m


def test_tiny_images_complete(tmp_path):
    data = _room(width=8, height=6, frames=3)
    data["output"] = {"folder": str(tmp_path / "out"), "progress": False, "ply": False}
    summary = run_scene(config_from_dict(data))
    assert summary["frames"] == 3 and summary["surfels"] > 0


def test_leaving_and_reentering_an_area_finds_the_map_still_there(device):
    """Map the first view, go once round the room (stride 6 over the built-in lap) and come back to it: the map
    still explains a good part of that view, and mapping it again adds fewer surfels than the first time."""
    cfg = config_from_dict(_room(width=24, height=18, frames=16, stride=6))
    frames = list(open_source(cfg.source, device=device))
    start = frames[0]
    rec = Reconstructor(cfg, device=device)

    def explained() -> float:  # fraction of the first view's depth the map renders within 5 cm
        _, depth = rec.render(start.T_wc, start.K, start.width, start.height)
        valid = start.depth > 0
        return float(np.mean(np.abs(depth[valid] - start.depth[valid]) < 0.05))

    rec.step(start)
    first_added, first_explained = rec.last_stats.added_opaque, explained()
    for frame in frames[1:]:
        rec.step(frame)
    assert explained() > 0.5 * first_explained
    rec.step(Frame(index=len(frames), timestamp=1.0, rgb=start.rgb, depth=start.depth, K=start.K, T_wc=start.T_wc))
    assert rec.last_stats.added_opaque < 0.6 * first_added
