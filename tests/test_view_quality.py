"""The training-view figures summed on the device, against the same sums in NumPy (float64 throughout)."""

import numpy as np
import warp as wp

from warpgs.eval.view_quality import TrainingViewQuality

W, H = 37, 23  # fewer pixels than threads per launch in one case, more in the other (see test below)


def _reference(frames):
    """PSNR sum, depth-error sum and histogram as NumPy computes them: np.searchsorted on the bin edges."""
    edges = TrainingViewQuality.EDGES
    psnr, error, histogram = 0.0, 0.0, np.zeros(len(edges) + 1, np.int64)
    for rendered_rgb, rendered_depth, rgb, depth in frames:
        mse = np.mean((np.clip(rendered_rgb, 0, 1).astype(np.float64) - rgb) ** 2)
        psnr += 10 * np.log10(1 / max(mse, 1e-12))
        both = (rendered_depth > 0) & (depth > 0)
        err = np.abs(rendered_depth[both] - depth[both]).astype(np.float64)
        error += err.sum()
        histogram += np.bincount(np.searchsorted(edges, err), minlength=len(histogram))
    return psnr, error, histogram


def _frame(rng, n):
    rendered_rgb = rng.uniform(-0.2, 1.2, (n, 3)).astype(np.float32)  # the render is clamped, the input not
    rgb = rng.uniform(0, 1, (n, 3)).astype(np.float32)
    depth = rng.uniform(0.5, 5, n).astype(np.float32)
    rendered_depth = depth + rng.normal(0, 0.01, n).astype(np.float32)
    rendered_depth[rng.random(n) < 0.2] = 0.0  # the map shows nothing there
    depth[rng.random(n) < 0.2] = 0.0  # the sensor measured nothing there
    # errors on and around bin edges, below the first (10 um) and above the last (10 m)
    edges = TrainingViewQuality.EDGES.astype(np.float32)
    k = min(n // 4, 50)
    depth[:k], rendered_depth[:k] = 1.0, 1.0 + rng.choice(edges[::37], k)
    depth[k:2 * k], rendered_depth[k:2 * k] = 2.0, 2.0 + rng.choice([0.0, 1e-7, 4e-6, 12.0, 30.0], k)
    return rendered_rgb, rendered_depth, rgb, depth


def test_device_sums_equal_numpy_sums(device):
    rng = np.random.default_rng(3)
    frames = [_frame(rng, W * H), _frame(rng, 200 * 100)]  # the second has more pixels than threads
    quality = TrainingViewQuality(device)
    for rendered_rgb, rendered_depth, rgb, depth in frames:
        quality.add_images(wp.array(rendered_rgb, dtype=wp.vec3, device=device),
                           wp.array(rendered_depth, dtype=float, device=device),
                           wp.array(rgb, dtype=wp.vec3, device=device), wp.array(depth, dtype=float, device=device))
    psnr, error, histogram = _reference(frames)
    state = quality.state_dict()
    np.testing.assert_array_equal(state["histogram"], histogram)
    assert histogram[0] > 0 and histogram[-1] > 0  # values below the first edge and beyond the last were binned
    np.testing.assert_allclose(float(state["psnr_sum"]), psnr, rtol=1e-9)
    np.testing.assert_allclose(float(state["error_sum"]), error, rtol=1e-9)
    summary = quality.summary()
    np.testing.assert_allclose(summary["psnr"], psnr / 2, rtol=1e-9)
    np.testing.assert_allclose(summary["depth_error_mean_cm"], error / histogram.sum() * 100, rtol=1e-9)

    resumed = TrainingViewQuality(device)
    resumed.load_state_dict(state)
    assert resumed.summary() == summary
