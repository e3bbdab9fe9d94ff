"""Coarse iterations (warpgs.mapping.coarse_fit): the block-mean targets against NumPy, the intrinsics of the
downsampled image against projecting with the full-resolution ones, the factor the pixel budget sets, and the mapper
using them only where the budget asks."""

import numpy as np
import pytest
import warp as wp

from warpgs.config import ConfigError, config_from_dict
from warpgs.mapping.coarse_fit import CoarseFit, coarse_factor, coarse_intrinsics
from warpgs.mapping.mapper import Mapper
from warpgs.sources.frame import intrinsics_matrix


def _block_means_reference(rgb, depth, factor, same_surface):
    h, w = depth.shape
    ch, cw = h // factor, w // factor
    blocks = depth[: ch * factor, : cw * factor].reshape(ch, factor, cw, factor).transpose(0, 2, 1, 3)
    blocks = blocks.reshape(ch, cw, -1)
    colors = rgb[: ch * factor, : cw * factor].reshape(ch, factor, cw, factor, 3).mean(axis=(1, 3))
    nearest, farthest = blocks.min(axis=2), blocks.max(axis=2)
    one_surface = (nearest > 0) & (farthest - nearest <= same_surface * nearest)
    return colors, np.where(one_surface, blocks.mean(axis=2), 0.0)


def test_targets_are_block_means_with_depth_only_on_one_surface(device):
    """Colour: the mean of each block. Depth: the mean where every pixel of the block has depth within 5 % of
    the nearest, else none. 23 x 17 pixels in blocks of 3: the last 2 columns and 2 rows are left out."""
    rng = np.random.default_rng(4)
    w, h, factor = 23, 17, 3
    rgb = rng.random((h, w, 3)).astype(np.float32)
    depth = rng.uniform(2.0, 2.08, (h, w)).astype(np.float32)  # about half the blocks span more than 5 %
    depth[rng.random((h, w)) < 0.05] = 0.0
    fit = CoarseFit(device, w, h, factor, lowpass=0.0, same_surface=0.05)
    assert (fit.width, fit.height) == (7, 5)
    fit.load_targets(wp.array(rgb.reshape(-1, 3), dtype=wp.vec3, device=device),
                     wp.array(depth.reshape(-1), dtype=float, device=device))
    colors, depths = _block_means_reference(rgb, depth, factor, 0.05)
    np.testing.assert_allclose(fit.target_rgb.numpy().reshape(5, 7, 3), colors, rtol=0, atol=1e-6)
    np.testing.assert_allclose(fit.target_depth.numpy().reshape(5, 7), depths, rtol=0, atol=1e-6)
    assert 0 < np.count_nonzero(depths) < depths.size  # both cases occur


@pytest.mark.parametrize("factor", [2, 3, 8])
def test_coarse_intrinsics_put_a_point_at_its_blocks_position(factor):
    """A point that projects to full-resolution pixel coordinates (u, v), pixel centres at integers, lands in the
    downsampled image at ((u - (f - 1) / 2) / f, ...): block j, covering pixels f j .. f j + f - 1, has its centre
    at integer coordinate j."""
    K = intrinsics_matrix(525.0, 520.0, 319.5, 239.5)
    points = np.random.default_rng(1).uniform([-1, -1, 1], [1, 1, 4], (50, 3))

    def project(k):
        p = points @ k.T
        return p[:, :2] / p[:, 2:]

    np.testing.assert_allclose(project(coarse_intrinsics(K, factor)), (project(K) - (factor - 1) / 2) / factor,
                               atol=1e-9)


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
