"""The Python examples of README.md and docs/API.md run as written, on any machine (device "auto": the CPU where
there is no GPU). Each file's blocks run in order in one namespace, as a reader pastes them; to keep them fast,
the scenes they load are made small (32x24 pixels, two iterations a frame) under the settings they give, and the
viewer that `rr.init(..., spawn=True)` would start is a recording in memory."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import warpgs

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"source.intrinsics": {"width": 32, "height": 24, "fx": 26.0, "fy": 26.0, "cx": 15.5, "cy": 11.5},
         "mapping.iterations": 2}


def python_blocks(path: Path) -> list[str]:
    return re.findall(r"```python\n(.*?)```", path.read_text(), flags=re.DOTALL)


@pytest.fixture
def small_scenes(monkeypatch):
    """warpgs.load_config, with SMALL under the settings the example gives."""
    load = warpgs.load_config
    monkeypatch.setattr(warpgs, "load_config", lambda path, overrides=None: load(path, {**SMALL, **(overrides or {})}))


@pytest.fixture
def no_viewer(monkeypatch):
    """rr.init records into memory instead of starting a viewer."""
    rr = pytest.importorskip("rerun")
    init = rr.init

    def init_in_memory(application_id, *, spawn=False, **options):
        init(application_id, spawn=False, **options)
        rr.memory_recording()

    monkeypatch.setattr(rr, "init", init_in_memory)


def run_blocks(path: Path) -> dict:
    blocks = python_blocks(path)
    assert blocks, f"{path} has no python blocks"
    namespace: dict = {}
    for block in blocks:
        exec(compile(block, str(path), "exec"), namespace)  # noqa: S102 - the documentation's own examples
    return namespace


def test_readme_example_runs(small_scenes):
    ns = run_blocks(ROOT / "README.md")
    frame, rgb = ns["frame"], ns["rgb"]
    assert ns["rec"].frames == 10 and len(ns["mesh"].indices) > 0
    assert rgb.shape == (frame.height, frame.width, 3)


def test_api_examples_run_and_the_larger_render_shows_the_same_view(small_scenes, no_viewer):
    ns = run_blocks(ROOT / "docs" / "API.md")
    rec, frame, depth = ns["rec"], ns["frame"], ns["depth"]
    assert rec.frames == 10 and len(ns["cloud"]) == rec.counts()["surfels"]
    assert depth.shape == (2 * frame.height, 2 * frame.width)
    # The same view at twice the size: each quarter of the picture covers what it covers at the frame's size
    # (with the smaller camera's K the picture would fill only the top-left quarter).
    _, small = rec.render(frame.T_wc, frame.K, frame.width, frame.height)
    h, w = small.shape
    for rows, cols in ((slice(0, h // 2), slice(0, w // 2)), (slice(0, h // 2), slice(w // 2, w)),
                       (slice(h // 2, h), slice(0, w // 2)), (slice(h // 2, h), slice(w // 2, w))):
        large = depth[2 * rows.start:2 * rows.stop, 2 * cols.start:2 * cols.stop]
        assert abs((large > 0).mean() - (small[rows, cols] > 0).mean()) < 0.1
    near = (small > 0) & (depth[::2, ::2] > 0)
    assert np.median(np.abs(depth[::2, ::2][near] - small[near])) < 0.02
