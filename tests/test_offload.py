"""Moving frozen surfels off the device: the device map stays under its budget, nothing is lost, and a region that
comes back is exactly what left (same parameters, state and ids, so the same rendering)."""

import numpy as np
import pytest

from warpgs.config import config_from_dict
from warpgs.mapping.mapper import Mapper
from warpgs.mapping.offload import LOW_WATER, SurfelOffload, device_bytes_per_surfel
from warpgs.mapping.surfels import FROZEN
from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources import open_source

# Freezes regions after one observation, so a few frames give frozen regions to move.
SCENE = {"source": {"type": "synthetic", "scene": "room", "max_frames": 4,
                    "intrinsics": {"width": 48, "height": 36, "fx": 40, "fy": 40, "cx": 23.5, "cy": 17.5}},
         "mapping": {"iterations": 2, "n_obs": 1, "eps_gs": 10.0}}


@pytest.fixture
def mapped(device):
    cfg = config_from_dict(SCENE)
    frames = list(open_source(cfg.source, device=device))
    mapper = Mapper(cfg, 48, 36, device=device)
    points = PointCloudBuilder(48, 36, device=device)
    for f in frames:
        mapper.step(f, points.build(f))
    return mapper, frames


def _all_rows(mapper) -> dict[str, np.ndarray]:
    """Every per-surfel array of the live surfels, sorted by stable id."""
    from warpgs.mapping.offload import _rows

    rows = _rows(mapper, np.ones(mapper.surfels.count, bool))
    order = np.argsort(rows["state/uid"])
    return {k: v[order] for k, v in rows.items()}


def test_over_budget_frozen_regions_leave_the_device_and_come_back_exactly(mapped, tmp_path):
    mapper, frames = mapped
    n = mapper.surfels.count
    assert ((mapper.surfels.flags.numpy()[:n] & FROZEN) != 0).sum() > n // 3
    before = _all_rows(mapper)
    far_away = np.eye(4)
    far_away[:3, 3] = [100.0, 0.0, 0.0]  # every region is far from this camera
    budget_mb = 0.8 * n * device_bytes_per_surfel(mapper) / 2**20
    offload = SurfelOffload(device_budget_mb=budget_mb, keep_radius=1.0)
    moved = offload.after_step(mapper, far_away)
    assert moved > 0 and mapper.surfels.count == n - moved
    assert mapper.surfels.count * device_bytes_per_surfel(mapper) <= LOW_WATER * budget_mb * 2**20
    assert offload.counts() == {"host": moved, "disk": 0}
    live = mapper.state.uid.numpy()[: mapper.surfels.count]
    assert sorted(np.concatenate([live, offload.uids()]).tolist()) == sorted(before["state/uid"].tolist())
    assert len(offload.cloud()) == moved
    # a camera at the map comes back to every region within the keep radius: here the whole room
    home = np.eye(4)
    home[:3, 3] = frames[0].T_wc[:3, 3]
    offload.keep_radius = 100.0
    assert offload.before_step(mapper, home) == moved
    after = _all_rows(mapper)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)


def test_regions_near_the_camera_stay_on_the_device(mapped):
    mapper, frames = mapped
    n = mapper.surfels.count
    offload = SurfelOffload(device_budget_mb=1e-6, keep_radius=100.0)
    assert offload.after_step(mapper, frames[-1].T_wc) == 0
    assert mapper.surfels.count == n and offload.over_budget


def test_past_the_host_budget_regions_go_to_disk_and_come_back(mapped, tmp_path):
    mapper, frames = mapped
    before = _all_rows(mapper)
    far_away = np.eye(4)
    far_away[:3, 3] = [100.0, 0.0, 0.0]
    offload = SurfelOffload(device_budget_mb=1e-6, host_budget_mb=1e-6, spill_folder=tmp_path, keep_radius=1.0)
    moved = offload.after_step(mapper, far_away)
    assert offload.counts() == {"host": 0, "disk": moved} and offload.host_bytes() == 0
    files = list(tmp_path.glob("region_*.npz"))
    assert files and len(offload.cloud()) == moved
    offload.keep_radius = 1000.0
    offload.before_step(mapper, far_away)
    assert offload.counts() == {"host": 0, "disk": 0}
    assert not list(tmp_path.glob("region_*.npz")), "read back before any checkpoint named them: deleted at once"
    after = _all_rows(mapper)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)


def test_spilled_files_a_checkpoint_names_stay_until_the_next_one(mapped, tmp_path):
    mapper, frames = mapped
    far_away = np.eye(4)
    far_away[:3, 3] = [100.0, 0.0, 0.0]
    offload = SurfelOffload(device_budget_mb=1e-6, host_budget_mb=1e-6, spill_folder=tmp_path, keep_radius=1.0)
    offload.after_step(mapper, far_away)
    offload.drop_stale()  # a checkpoint was written: it names the spilled files
    files = list(tmp_path.glob("region_*.npz"))
    offload.keep_radius = 1000.0
    offload.before_step(mapper, far_away)
    assert files and sorted(tmp_path.glob("region_*.npz")) == sorted(files), "read back, kept for the checkpoint"
    assert offload.spilled_files() == sorted(files)
    offload.drop_stale()  # the next checkpoint no longer names them
    assert not list(tmp_path.glob("region_*.npz"))


@pytest.mark.parametrize("where", ["host", "disk"])
def test_a_region_that_leaves_the_device_twice_keeps_both_parts(mapped, tmp_path, where):
    """Surfels mapped into a region while it is off the device (seen from beyond keep_radius) leave it later on
    their own; they join what left before instead of replacing it, in host memory and on disk."""
    from warpgs.mapping.offload import _rows

    mapper, _ = mapped
    far_away = np.eye(4)
    far_away[:3, 3] = [100.0, 0.0, 0.0]
    offload = SurfelOffload(device_budget_mb=1e-6, host_budget_mb=1e-6 if where == "disk" else None,
                            spill_folder=tmp_path, keep_radius=1.0)
    first = _rows(mapper, np.ones(mapper.surfels.count, bool))
    moved = offload.after_step(mapper, far_away)
    # the same surfels again under new ids, as if mapped anew into the regions now off the device
    frozen = (first["surfels/flags"] & FROZEN) != 0
    again = {k: v[frozen] for k, v in first.items()}
    again["state/uid"] = again["state/uid"] + first["state/uid"].max() + 1
    SurfelOffload._append(mapper, again)
    assert offload.after_step(mapper, far_away) == moved == frozen.sum()
    assert offload.counts()[where] == 2 * moved
    expected = np.concatenate([first["state/uid"][frozen], again["state/uid"]])
    np.testing.assert_array_equal(np.sort(offload.uids()), np.sort(expected))
    assert sorted(tmp_path.glob("region_*.npz")) == offload.spilled_files()  # every file on disk is one it holds
    offload.keep_radius = 1000.0
    assert offload.before_step(mapper, far_away) == 2 * moved


def test_a_run_with_a_tiny_device_budget_moves_frozen_regions_and_keeps_them_in_the_outputs(tmp_path):
    """End to end: with a device budget far below the map, frozen regions leave the device, the run goes on,
    and the summary's surfel count (device + host + disk) equals what the USD stage holds."""
    from warpgs.run import main

    scene = tmp_path / "scene.yaml"
    scene.write_text(
        "source: {type: synthetic, scene: room, max_frames: 6, intrinsics: {width: 32, height: 24, fx: 26, fy: 26,"
        " cx: 15.5, cy: 11.5}}\nmapping: {iterations: 5, n_obs: 2}\noutput: {layer_every: 3}\n"
        "memory: {device_budget_mb: 0.01, keep_radius: 0.5}\ndevice: cpu\n")
    assert main([str(scene), "--out", str(tmp_path / "out"), "--no-progress"]) == 0
    import json

    summary = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert summary["surfels_on_host"] > 0
    assert summary["surfels"] == summary["surfels_on_device"] + summary["surfels_on_host"] + summary["surfels_on_disk"]
    from warpgs.io.usd_read import read_surfels

    assert len(read_surfels(tmp_path / "out" / "scene.usda")) == summary["surfels"]



@pytest.mark.parametrize("where", ["host", "disk"])
def test_checkpoint_holds_the_surfels_off_the_device(mapped, tmp_path, where):
    """Regions held in host memory or spilled to disk survive a state_dict round trip into a fresh offload and
    come back exactly; a spilled file read back stays until drop_stale, so an earlier checkpoint still resumes."""
    mapper, _ = mapped
    before = _all_rows(mapper)
    far_away = np.eye(4)
    far_away[:3, 3] = [100.0, 0.0, 0.0]

    def fresh():
        return SurfelOffload(device_budget_mb=1e-6, host_budget_mb=1e-6 if where == "disk" else None,
                             spill_folder=tmp_path, keep_radius=1.0)

    offload = fresh()
    moved = offload.after_step(mapper, far_away)
    assert moved > 0 and offload.counts()[where] == moved
    saved = {k: v.copy() for k, v in offload.state_dict().items()}
    restored = fresh()
    restored.load_state_dict(saved)
    assert restored.counts() == offload.counts()
    np.testing.assert_array_equal(np.sort(restored.uids()), np.sort(offload.uids()))
    restored.keep_radius = 1000.0
    restored.before_step(mapper, far_away)
    after = _all_rows(mapper)
    for key in before:
        np.testing.assert_array_equal(before[key], after[key], err_msg=key)
    if where == "disk":
        fresh().load_state_dict(saved)  # the files it read back are still there for that checkpoint
        restored.drop_stale()
        from warpgs.errors import DataError

        with pytest.raises(DataError, match="spilled surfels"):
            fresh().load_state_dict(saved)
