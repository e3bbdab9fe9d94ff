"""The D-SSIM term of the colour loss against a float64 NumPy reference: its value, and its colour gradient
against central finite differences of that reference."""

import numpy as np
import pytest
import warp as wp

from warpgs.eval.image_metrics import SSIM_K1, SSIM_K2, gaussian_window
from warpgs.kernels import structure as structure_kernels
from warpgs.mapping.structure import StructureTerm

W, H = 23, 17
WEIGHT = 0.2


def reference_loss(x: np.ndarray, y: np.ndarray) -> float:
    """weight (1 - SSIM) averaged over pixels and channels, the window zero outside the image (float64)."""
    taps = gaussian_window()
    r = len(taps) // 2

    def blur(a):
        p = np.pad(a, ((r, r), (r, r), (0, 0)))
        rows = sum(t * p[:, i:i + W] for i, t in enumerate(taps))
        return sum(t * rows[i:i + H] for i, t in enumerate(taps))

    mx, my = blur(x), blur(y)
    sx, sy, sxy = blur(x * x) - mx ** 2, blur(y * y) - my ** 2, blur(x * y) - mx * my
    c1, c2 = SSIM_K1 ** 2, SSIM_K2 ** 2
    s = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx ** 2 + my ** 2 + c1) * (sx + sy + c2))
    return WEIGHT * float(np.mean(1.0 - s))


def images(seed=0):
    rng = np.random.default_rng(seed)
    target = rng.random((H, W, 3))
    # a render near the target (the regime of the fit) with an edge the target lacks
    render = np.clip(target + 0.15 * rng.standard_normal((H, W, 3)), 0, 1)
    render[:, W // 2:] *= 0.6
    return render, target


def run_term(device, render, target):
    term = StructureTerm(device, W, H, WEIGHT)
    color = wp.array(render.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=device)
    tgt = wp.array(target.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=device)
    loss = wp.zeros(6, dtype=float, device=device)
    grad = wp.full(W * H, wp.vec3(0.5, -0.25, 1.0), dtype=wp.vec3, device=device)  # the term adds to it
    term.add(color, tgt, loss, grad)
    return float(loss.numpy()[structure_kernels.LOSS_SSIM]), grad.numpy().reshape(H, W, 3) - [0.5, -0.25, 1.0]


def test_the_loss_matches_the_reference(device):
    render, target = images()
    value, _ = run_term(device, render, target)
    assert value == pytest.approx(reference_loss(render, target), rel=1e-4)
    same, grad = run_term(device, target, target)
    assert same == pytest.approx(0.0, abs=1e-6)
    assert np.abs(grad).max() < 1e-5  # a minimum: no gradient where the render is the target


def test_the_gradient_matches_finite_differences(device):
    render, target = images(1)
    _, grad = run_term(device, render, target)
    rng = np.random.default_rng(2)
    # pixels inside, at the border and in the corners, where the zero padding enters the window
    picks = [(0, 0, 0), (H - 1, W - 1, 2), (0, W // 2, 1), (H // 2, 0, 2)]
    picks += [(int(rng.integers(H)), int(rng.integers(W)), int(rng.integers(3))) for _ in range(12)]
    eps = 1e-4
    for v, u, c in picks:
        up, down = render.copy(), render.copy()
        up[v, u, c] += eps
        down[v, u, c] -= eps
        fd = (reference_loss(up, target) - reference_loss(down, target)) / (2 * eps)
        assert grad[v, u, c] == pytest.approx(fd, rel=2e-3, abs=1e-7), (v, u, c)


def _mapper(width, height, **mapping):
    from warpgs.config import config_from_dict
    from warpgs.mapping.mapper import Mapper

    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room"}, "mapping": mapping})
    return Mapper(cfg, width, height, device="cpu")


def test_the_mapper_adds_the_term_where_iterations_render_whole_images():
    """The frame's own rasterizer within the pixel budget, the coarse grid's beyond it, none where only tile
    samples are rendered or the weight is 0."""
    assert _mapper(64, 48, lambda_ssim=0.0).structure_terms == {}
    within = _mapper(64, 48)
    assert list(within.structure_terms) == [within.raster]
    beyond = _mapper(64, 48, lambda_ssim=0.2, pixels_per_iteration=768)
    (term,) = beyond.structure_terms.values()
    assert list(beyond.structure_terms) == [beyond.coarse.raster] and (term.width, term.height) == (32, 24)
    assert _mapper(64, 48, lambda_ssim=0.2, pixels_per_iteration=768, coarse_share=0.0).structure_terms == {}


def test_a_mapped_frame_reports_the_term(device):
    """Two frames of the room at 64 x 48: the term enters the loss of a window iteration (off: exactly 0)."""
    from warpgs.config import config_from_dict
    from warpgs.mapping.mapper import Mapper
    from warpgs.points.pointcloud import PointCloudBuilder
    from warpgs.sources import open_source

    losses = {}
    for weight in (0.0, 0.2):
        cfg = config_from_dict({
            "source": {"type": "synthetic", "scene": "room", "max_frames": 2,
                       "intrinsics": {"width": 64, "height": 48, "fx": 52.0, "fy": 52.0, "cx": 31.5, "cy": 23.5}},
            "mapping": {"iterations": 5, "lambda_ssim": weight}})
        points, mapper = PointCloudBuilder(64, 48, device=device), Mapper(cfg, 64, 48, device=device)
        for frame in open_source(cfg.source, device=device):
            stats = mapper.step(frame, points.build(frame))
        losses[weight] = stats.loss["ssim"]
    assert losses[0.0] == 0.0
    assert 0.0 < losses[0.2] < 0.2  # weight x (1 - SSIM), SSIM of a fitted render well above 0
