"""tools/pose_drift.py: ICP between two frames finds the error of their given relative pose, against the synthetic
scene's exact poses."""

import dataclasses
import itertools
import sys
from pathlib import Path

import numpy as np
import pytest

import warpgs
from warpgs.mapping.pose_alignment import rotation_from_vector

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))


def test_icp_finds_no_error_in_exact_poses_and_the_offset_given_to_one():
    o3d = pytest.importorskip("open3d", reason="Open3D not installed (optional: pip install open3d-cpu==0.19.0)")
    from pose_drift import correction

    cfg = warpgs.load_config("room", {"source.max_frames": 12, "source.intrinsics": {
        "width": 160, "height": 120, "fx": 130.0, "fy": 130.0, "cx": 79.5, "cy": 59.5}})
    frames = list(itertools.islice(warpgs.open_source(cfg.source, device="cpu"), 12))
    a, b = frames[4], frames[10]
    turn, shift, fitness = correction(o3d, a, b, 0.01, 0.05)
    assert turn < 0.1 and shift < 0.003 and fitness > 0.25
    off = b.T_wc.copy()
    off[:3, :3] = rotation_from_vector(np.radians(1.0) * np.array([0.0, 1.0, 0.0])) @ b.T_wc[:3, :3]
    turn, shift, _ = correction(o3d, a, dataclasses.replace(b, T_wc=off), 0.01, 0.05)
    assert turn == pytest.approx(1.0, abs=0.15)
