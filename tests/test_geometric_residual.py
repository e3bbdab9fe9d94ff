"""Eq. 8's depth residual: running mean of (surfel depth - measured depth) over the views that see the surfel,
with surfels hidden by a nearer surface, and surfels out of view, left as they were."""

import numpy as np
import warp as wp

from warpgs.kernels import mapping

W, H, F = 16, 12, 10.0


def _views(device, means, depths, window=10, occluded=0.05):
    """Apply one residual update per depth image (a value or an HxW array) seen from the identity camera."""
    n = len(means)
    means = wp.array(np.asarray(means, np.float32), dtype=wp.vec3, device=device)
    residual = wp.zeros(n, dtype=float, device=device)
    count = wp.zeros(n, dtype=wp.int32, device=device)
    for d in depths:
        image = wp.array(np.broadcast_to(np.asarray(d, np.float32), (H, W)).copy(), dtype=float, device=device)
        wp.launch(mapping.geometric_residual, dim=n, device=device, inputs=[
            n, means, image, F, F, (W - 1) / 2, (H - 1) / 2, wp.mat33(np.eye(3, dtype=np.float32)), wp.vec3(0.0),
            window, occluded, residual, count])
    return residual.numpy(), count.numpy()


def test_residual_counts_visible_surfels_and_floaters_but_not_hidden_ones(device):
    on_surface, floater, hidden, outside = [0, 0, 2.0005], [0, 0, 1.5], [0, 0, 2.5], [10.0, 0, 2.0]
    residual, count = _views(device, [on_surface, floater, hidden, outside], [2.0])
    np.testing.assert_allclose(residual[:2], [0.0005, -0.5], atol=2e-6)
    assert list(count) == [1, 1, 0, 0]
    assert residual[2] == 0.0 and residual[3] == 0.0


def test_residual_is_the_mean_over_the_window_of_views(device):
    residual, count = _views(device, [[0, 0, 2.0]], [2.001, 1.999, 2.002], window=3)
    np.testing.assert_allclose(residual, [(-0.001 + 0.001 - 0.002) / 3], atol=2e-6)
    residual, _ = _views(device, [[0, 0, 2.0]], [2.010, 2.001, 2.002], window=2)
    np.testing.assert_allclose(residual, [(-0.010 - 0.001) / 4 - 0.002 / 2], atol=2e-6)
    assert count[0] == 3


def test_views_across_a_depth_edge_leave_the_residual_as_it_was(device):
    """A step from 2 m (left columns) to 3 m (right columns): a surfel whose pixel neighbourhood straddles the step
    gets nothing from the view; one well inside the near side does."""
    step = np.where(np.arange(W) < W // 2, 2.0, 3.0)[None, :].repeat(H, axis=0)
    cx = (W - 1) / 2
    at_edge = [(W // 2 - 0.5 - cx) * 2.0 / F, 0.0, 2.0]  # projects between the last near and the first far column
    inside = [(2 - cx) * 2.0 / F, 0.0, 2.001]
    residual, count = _views(device, [at_edge, inside], [step])
    assert list(count) == [0, 1] and residual[0] == 0.0
    np.testing.assert_allclose(residual[1], 0.001, atol=2e-6)
