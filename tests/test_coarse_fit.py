"""Coarse iterations (warpgs.mapping.coarse_fit): the grid's targets against NumPy, its offsets uniform, its
intrinsics against projecting with the full-resolution ones, the factor the pixel budget sets, and the mapper
using them only where the budget asks."""

import numpy as np
import pytest
import warp as wp

from warpgs.config import ConfigError, config_from_dict
from warpgs.mapping.coarse_fit import CoarseFit, coarse_factor, coarse_intrinsics
from warpgs.mapping.mapper import Mapper
from warpgs.sources.frame import intrinsics_matrix


@pytest.mark.parametrize("offset", [(0, 0), (2, 1)])
def test_targets_are_the_pixels_of_the_offset_grid(device, offset):
    """Colour and depth of full-resolution pixel (3 u + x, 3 v + y) at grid pixel (u, v). 23 x 17 pixels in a grid of
    every 3rd: 7 x 5, whatever the offset (the last 2 columns and 2 rows are never sampled)."""
    rng = np.random.default_rng(4)
    w, h, factor = 23, 17, 3
    rgb = rng.random((h, w, 3)).astype(np.float32)
    depth = rng.uniform(2.0, 2.08, (h, w)).astype(np.float32)
    fit = CoarseFit(device, w, h, factor, lowpass=0.0, same_surface=0.05)
    assert (fit.width, fit.height) == (7, 5)
    fit.stage_offsets(np.array([(1, 1), offset]))
    fit.use_staged_offset(1)
    fit.load_targets(wp.array(rgb.reshape(-1, 3), dtype=wp.vec3, device=device),
                     wp.array(depth.reshape(-1), dtype=float, device=device))
    rows, cols = slice(offset[1], offset[1] + 3 * 5, 3), slice(offset[0], offset[0] + 3 * 7, 3)
    np.testing.assert_array_equal(fit.target_rgb.numpy().reshape(5, 7, 3), rgb[rows, cols])
    np.testing.assert_array_equal(fit.target_depth.numpy().reshape(5, 7), depth[rows, cols])


def test_offsets_are_uniform_over_the_grid_cell():
    """Every pixel of a factor x factor cell is the sampled one equally often (so the grid's loss estimates the
    full image's without bias): 9 cells of 3 x 3, 90,000 draws, each within 3 % of a ninth."""
    fit = CoarseFit("cpu", 12, 9, 3, lowpass=0.0, same_surface=0.05)
    offsets = fit.draw_offsets(np.random.default_rng(0), 90_000)
    assert offsets.min() == 0 and offsets.max() == 2
    counts = np.bincount(offsets[:, 1] * 3 + offsets[:, 0], minlength=9)
    np.testing.assert_allclose(counts / 10_000, 1.0, atol=0.03)


@pytest.mark.parametrize("factor, offset", [(2, (0, 0)), (3, (2, 1)), (8, (5, 7))])
def test_coarse_intrinsics_put_a_point_at_its_grid_position(factor, offset):
    """A point that projects to full-resolution pixel coordinates (u, v), pixel centres at integers, lands on the
    grid of every f-th pixel from offset (x, y) at ((u - x) / f, (v - y) / f): grid pixel j is pixel f j + x."""
    K = intrinsics_matrix(525.0, 520.0, 319.5, 239.5)
    points = np.random.default_rng(1).uniform([-1, -1, 1], [1, 1, 4], (50, 3))

    def project(k):
        p = points @ k.T
        return p[:, :2] / p[:, 2:]

    np.testing.assert_allclose(project(coarse_intrinsics(K, factor, offset)),
                               (project(K) - np.array(offset)) / factor, atol=1e-9)


def test_the_factor_is_the_smallest_that_meets_the_budget():
    assert coarse_factor(160, 120, 20000) == 1
    assert coarse_factor(640, 480, None) == 1
    for w, h, budget in ((640, 480, 20000), (1200, 900, 20000), (1200, 680, 20000), (1280, 960, 5000)):
        f = coarse_factor(w, h, budget)
        assert (w // f) * (h // f) <= budget < (w // (f - 1)) * (h // (f - 1))


def _mapper(width, height, **mapping):
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room"}, "mapping": mapping})
    return Mapper(cfg, width, height, device="cpu")


def test_the_mapper_fits_coarse_images_only_under_a_budget_and_a_share():
    assert _mapper(64, 48).coarse is None  # within the default budget
    assert _mapper(64, 48, pixels_per_iteration=768, coarse_share=0.0).coarse is None
    coarse = _mapper(64, 48, pixels_per_iteration=768).coarse
    assert (coarse.factor, coarse.width, coarse.height) == (2, 32, 24)


@pytest.mark.parametrize("share", [-0.1, 1.5])
def test_a_coarse_share_outside_0_1_is_a_named_error(share):
    with pytest.raises(ConfigError, match="mapping.coarse_share"):
        config_from_dict({"source": {"type": "synthetic", "scene": "room"}, "mapping": {"coarse_share": share}})


def _training_view_psnrs(device, coarse_share):
    """Four frames of the room at 128 x 96, under a budget of a sixteenth of the image (a factor of 4), with
    surfels 3 cm apart (2-6 pixels at the room's depths): each frame's render right after it was mapped."""
    from warpgs.points.pointcloud import PointCloudBuilder
    from warpgs.sources import open_source

    w, h = 128, 96
    cfg = config_from_dict({
        "source": {"type": "synthetic", "scene": "room", "max_frames": 4,
                   "intrinsics": {"width": w, "height": h, "fx": 104.0, "fy": 104.0, "cx": 63.5, "cy": 47.5}},
        "mapping": {"iterations": 10, "pixels_per_iteration": w * h // 16, "coarse_share": coarse_share,
                    "add_spacing": 0.03}})
    points, mapper = PointCloudBuilder(w, h, device=device), Mapper(cfg, w, h, device=device)
    psnrs = []
    for frame in open_source(cfg.source, device=device):
        mapper.step(frame, points.build(frame))
        out = mapper.raster.forward(mapper.surfels, frame.K, frame.T_wc, with_counts=False)
        psnrs.append(10 * np.log10(1.0 / np.mean((np.clip(out.color_image(), 0, 1) - frame.rgb) ** 2)))
    return np.array(psnrs)


def test_coarse_iterations_fit_surfels_wider_than_a_pixel_better(device):
    """The same iterations and budget: where the tiles of a full-resolution iteration hold a sixteenth of the
    image, the coarse ones step every surfel in view, and the training views come out closer (about 0.5 dB
    on average on the CPU)."""
    sampled, coarse = _training_view_psnrs(device, 0.0), _training_view_psnrs(device, 1.0)
    assert coarse.mean() > sampled.mean() + 0.25
    assert np.all(coarse > sampled - 0.1)
