"""Work cut into parts on the CPU's cores (a render's walks, the optimizer's steps, the neighbour search)
against the same work in one part."""

import threading
import time

import numpy as np
import pytest
import warp as wp
from splat_reference import random_scene
from test_splat import FIELDS, H, W, upload

from warpgs import cpu_parts
from warpgs.config import config_from_dict
from warpgs.cpu_parts import CpuParts
from warpgs.errors import DataError
from warpgs.mapping.mapper import Mapper
from warpgs.mapping.optimizer import SurfelAdam
from warpgs.mapping.splat import Rasterizer
from warpgs.mapping.surfels import SurfelGrads
from warpgs.points import knn as knn_module

TILE = 8  # 4 x 3 tiles: three parts take 4 tiles each


def render_and_differentiate(device, parts, sample=None, seed=5):
    """Images, counts and gradients of one pass with the walks in `parts` parts (optionally over a sample of
    tiles)."""
    rng = np.random.default_rng(seed)
    params, K, T_wc, bg = random_scene(rng, 40, W, H)
    surfels = upload(params, device)
    raster = Rasterizer(device, W, H, tile=TILE, lowpass=0.7, parts=parts, view_dependent=True)
    if sample is not None:
        raster.sample_tiles(len(sample))
        raster.choose_tiles(sample)
    measured = wp.array(rng.uniform(1.0, 4.0, H * W).astype(np.float32), dtype=float, device=device)
    out = raster.forward(surfels, K, T_wc, bg, target_depth=measured)
    result = {name: getattr(out, name).numpy()[: surfels.count].copy()
              for name in ("contrib_count", "depth_win_count", "hidden_count")}
    result.update(color=out.color_image().copy(), depth=out.depth_image().copy(), front=out.front_id.numpy().copy())
    grads = SurfelGrads(surfels)
    raster.backward(out, grads,
                    grad_color=wp.array(rng.normal(size=(H * W, 3)).astype(np.float32), dtype=wp.vec3, device=device),
                    grad_depth=wp.array(rng.normal(size=H * W).astype(np.float32), dtype=float, device=device),
                    grad_alpha=wp.array(rng.normal(size=H * W).astype(np.float32), dtype=float, device=device))
    result.update({f: getattr(grads, f).numpy()[: surfels.count].copy() for f in FIELDS})
    return result, raster


@pytest.mark.parametrize("parts", [2, 3, 5])
@pytest.mark.parametrize("sample", [None, [4, 0, 7, 11, 2]])
def test_parts_render_and_differentiate_as_one(parts, sample):
    expected, single = render_and_differentiate("cpu", 1, sample)
    got, split = render_and_differentiate("cpu", parts, sample)
    assert single.parts.count == 1 and split.parts.count == parts
    for name in ("color", "depth", "front", "contrib_count", "depth_win_count", "hidden_count"):
        np.testing.assert_array_equal(got[name], expected[name], err_msg=name)
    assert expected["contrib_count"].sum() > 0 and expected["hidden_count"].sum() > 0
    for field in FIELDS:  # to float rounding: each part adds its pixels' share in its own order
        scale = np.abs(expected[field]).max()
        assert scale > 1e-3, field
        np.testing.assert_allclose(got[field], expected[field], rtol=1e-5, atol=1e-6 * scale, err_msg=field)


def test_the_parts_run_at_once_and_each_sees_every_parts_th_tile():
    parts = CpuParts("cpu", 3)
    tiles = wp.array(np.arange(10, dtype=np.int32), device="cpu")
    seen, together = {}, threading.Barrier(3, timeout=10)  # breaks unless all three parts run at once

    def walk(part, view):
        seen[part] = view.numpy().tolist()
        together.wait()

    assert parts.tiles(tiles, walk) == 3
    assert seen == {0: [0, 3, 6, 9], 1: [1, 4, 7], 2: [2, 5, 8]}
    together = threading.Barrier(1)  # (one part: nothing to wait for)
    assert parts.tiles(wp.array([7], dtype=wp.int32, device="cpu"), walk) == 1  # fewer tiles than parts


def test_a_failing_part_raises_after_every_part_is_done():
    parts = CpuParts("cpu", 2)
    finished = []

    def walk(part, view):
        if part == 1:
            raise ValueError("part 1")
        time.sleep(0.05)
        finished.append(part)

    with pytest.raises(ValueError, match="part 1"):
        parts.tiles(wp.array(np.arange(4, dtype=np.int32), device="cpu"), walk)
    assert finished == [0]


def test_part_counts_are_validated_and_cuda_runs_one(monkeypatch):
    with pytest.raises(DataError, match="at least one part"):
        CpuParts("cpu", 0)
    assert CpuParts("cpu").count == min(cpu_parts.available_cores(), cpu_parts.DEFAULT_MAX_PARTS)
    monkeypatch.setattr(cpu_parts, "available_cores", lambda: 64)
    assert CpuParts("cpu").count == cpu_parts.DEFAULT_MAX_PARTS and CpuParts("cpu", 12).count == 12
    if wp.is_cuda_available():
        assert CpuParts("cuda:0", 4).count == 1


def test_each_runs_every_call_once_side_by_side():
    parts = CpuParts("cpu", 2)
    together = threading.Barrier(2, timeout=10)  # breaks unless two calls run at once
    ran = []

    def call(i):
        if i < 2:
            together.wait()
        ran.append(i)

    parts.each([lambda i=i: call(i) for i in range(5)])
    assert sorted(ran) == list(range(5))


def test_adam_steps_in_parts_as_in_one():
    rng = np.random.default_rng(3)
    params, _, _, _ = random_scene(rng, 50, W, H)
    results = []
    for parts in (1, 2):
        surfels = upload(params, "cpu")
        grads = SurfelGrads(surfels)
        optimizer = SurfelAdam(surfels, grads, parts=parts)
        for step in range(3):
            for f in FIELDS:
                g = getattr(grads, f)
                g.assign(np.random.default_rng(step).normal(size=g.numpy().shape).astype(np.float32))
            optimizer.step(keep=("means",) if step == 1 else ())
        results.append({f: getattr(surfels, f).numpy()[:50].copy() for f in FIELDS})
    for f in FIELDS:
        np.testing.assert_array_equal(results[1][f], results[0][f], err_msg=f)
    assert not np.array_equal(results[0]["colors"], params["colors"].astype(np.float32))


@pytest.mark.parametrize("count", [0, 1, 7, 100])
def test_spans_cover_every_element_once_in_order(count):
    spans = []
    CpuParts("cpu", 3).spans(count, lambda first, size: spans.append((first, size)))
    covered = [i for first, size in sorted(spans) for i in range(first, first + size)]
    assert covered == list(range(count))
    assert len(spans) == max(1, min(3, count))


def test_neighbour_search_in_spans_as_in_one(monkeypatch):
    rng = np.random.default_rng(4)
    points = rng.uniform(0.0, 1.0, (500, 3)).astype(np.float32)
    results = []
    for parts in (1, 3):
        monkeypatch.setitem(knn_module._PARTS, "cpu", CpuParts("cpu", parts))
        idx, dist = knn_module.knn(points, k=6, radius=0.3, device="cpu")
        results.append((idx.numpy(), dist.numpy()))
    np.testing.assert_array_equal(results[1][0], results[0][0])
    np.testing.assert_array_equal(results[1][1], results[0][1])
    assert (results[0][0] >= 0).all()


@pytest.mark.parametrize("threads", [1, 3])
def test_the_mappers_renders_and_steps_take_cpu_threads(threads):
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room"}, "cpu_threads": threads,
                            "mapping": {"pixels_per_iteration": 2000}})
    mapper = Mapper(cfg, 160, 120, device="cpu")
    assert mapper.coarse is not None
    assert mapper.raster.parts.count == mapper.coarse.raster.parts.count == mapper.optimizer.parts.count == threads
