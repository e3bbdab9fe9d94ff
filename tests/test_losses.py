"""Gradients of the mapping loss terms (eq. 5-7 and the L1 image terms) against central finite differences,
and the Adam step against a NumPy reference."""

import numpy as np
import pytest
import warp as wp
from warpgs.kernels import losses as losses_kernels

from warpgs.mapping.optimizer import SurfelAdam
from warpgs.mapping.surfels import FROZEN, SurfelGrads, Surfels

N = 7


def _random_state(seed, count=N):
    rng = np.random.default_rng(seed)
    normals = rng.normal(size=(count, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return {
        "means": rng.normal(size=(count, 3)).astype(np.float32),
        # unnormalized on purpose: the gradient includes the normalization
        "rotations": (rng.normal(size=(count, 4)) * 1.3).astype(np.float32),
        "logits": rng.normal(size=count).astype(np.float32),
        "anchors": rng.normal(size=(count, 3)).astype(np.float32),
        "anchor_normals": normals.astype(np.float32),
    }


def _surfel_loss(state, device, flags=None, weights=(0.05, 0.2, 0.001)):
    """(total loss, grad means, grad rotations, grad logits) from the kernel, its stripes summed."""
    n = len(state["means"])
    arr = lambda a, t: wp.array(a, dtype=t, device=device)
    loss = wp.zeros(5, dtype=float, device=device)
    stripes = wp.zeros((losses_kernels.LOSS_STRIPES, 5), dtype=float, device=device)
    g_means = wp.zeros(n, dtype=wp.vec3, device=device)
    g_rot = wp.zeros(n, dtype=wp.quat, device=device)
    g_logit = wp.zeros(n, dtype=float, device=device)
    flags = np.zeros(n, np.int32) if flags is None else flags
    wp.launch(losses_kernels.surfel_loss_grad, dim=n, device=device, inputs=[
        n, arr(state["means"], wp.vec3), arr(state["rotations"], wp.quat), arr(state["logits"], float),
        arr(flags, wp.int32), FROZEN, arr(state["anchors"], wp.vec3), arr(state["anchor_normals"], wp.vec3),
        *weights, 1.0 / n, stripes, g_means, g_rot, g_logit])
    wp.launch(losses_kernels.sum_loss_stripes, dim=5, device=device, inputs=[stripes, loss])
    assert not stripes.numpy().any()  # zeroed for the next pass
    return float(loss.numpy().sum()), g_means.numpy(), g_rot.numpy(), g_logit.numpy()


def _reference_loss(state, weights=(0.05, 0.2, 0.001)):
    """The same loss in float64 NumPy, written from the paper's equations."""
    lp, ln, ls = weights
    q = state["rotations"].astype(np.float64)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    n_g = np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], axis=1)
    n_p = state["anchor_normals"].astype(np.float64)
    plane = np.abs(np.einsum("ij,ij->i", n_p, state["means"] - state["anchors"].astype(np.float64)))
    normal = 1 - np.abs(np.einsum("ij,ij->i", n_g, n_p))
    a = 1 / (1 + np.exp(-state["logits"].astype(np.float64)))
    sparse = np.log(a) + np.log(1 - a)
    return (lp * plane.sum() + ln * normal.sum() + ls * sparse.sum()) / len(plane)


@pytest.mark.parametrize("count", [N, 3 * 256 + 5])  # fewer surfels than stripes, and several per stripe
def test_surfel_loss_value_matches_reference(device, count):
    state = _random_state(0, count)
    value, *_ = _surfel_loss(state, device)
    assert value == pytest.approx(_reference_loss(state), rel=1e-5, abs=1e-6)


@pytest.mark.parametrize("name, grad_index", [("means", 1), ("rotations", 2), ("logits", 3)])
def test_surfel_loss_gradients_match_finite_differences(device, name, grad_index):
    state = _random_state(1)
    weights = (1.0, 1.0, 1.0)  # unit weights so that every term's gradient is well above round-off
    grad = _surfel_loss(state, device, weights=weights)[grad_index].reshape(N, -1)
    h = 1e-4
    numeric = np.zeros_like(grad, dtype=np.float64)
    for i in range(N):
        for c in range(grad.shape[1]):
            plus = {k: v.astype(np.float64).copy() for k, v in state.items()}
            minus = {k: v.astype(np.float64).copy() for k, v in state.items()}
            plus[name].reshape(N, -1)[i, c] += h
            minus[name].reshape(N, -1)[i, c] -= h
            numeric[i, c] = (_reference_loss(plus, weights) - _reference_loss(minus, weights)) / (2 * h)
    assert np.abs(grad - numeric).max() < 2e-4 * np.abs(numeric).max()
    assert np.abs(numeric).max() > 1e-2  # the check is not vacuous


def test_frozen_surfels_get_no_gradient(device):
    state = _random_state(2)
    flags = np.zeros(N, np.int32)
    flags[3] = FROZEN
    _, gm, gr, gl = _surfel_loss(state, device, flags=flags)
    assert not gm[3].any() and not gr[3].any() and gl[3] == 0
    assert gm[2].any()


@pytest.mark.parametrize("tiles", [[0, 1], [1]])
def test_image_loss_gradient_is_sign_of_residual(device, tiles):
    """On the listed 5 x 5 tiles of a 10 x 5 image: the L1 terms and their sign gradients; pixels of tiles not
    listed keep what their gradient buffers held."""
    rng = np.random.default_rng(3)
    width, height, tile = 10, 5, 5
    n = width * height
    color, target = rng.random((n, 3)).astype(np.float32), rng.random((n, 3)).astype(np.float32)
    depth, target_depth = rng.random(n).astype(np.float32) + 0.5, rng.random(n).astype(np.float32) + 0.5
    depth[:5] = 0.0  # no render: no depth term
    target_depth[5:10] = 0.0  # no sensor depth: no depth term
    arr = lambda a, t: wp.array(a, dtype=t, device=device)
    loss = wp.zeros(5, dtype=float, device=device)
    gc, gd = arr(np.full((n, 3), 7.0), wp.vec3), arr(np.full(n, 7.0), float)
    wp.launch(losses_kernels.image_loss_grad, dim=len(tiles) * tile**2, device=device, inputs=[
        width, height, tile, 2, arr(np.int32(tiles), wp.int32),
        arr(color, wp.vec3), arr(depth, float), arr(target, wp.vec3), arr(target_depth, float), 0.8, 1.0, 1.0 / n,
        loss, gc, gd])
    listed = np.isin(np.arange(n) % width // tile, tiles)
    both = (depth > 0) & (target_depth > 0)
    expected_loss = (0.8 * np.abs(color - target)[listed].sum() / (3 * n)
                     + np.abs(depth - target_depth)[both & listed].sum() / n)
    assert loss.numpy()[:2].sum() == pytest.approx(expected_loss, rel=1e-5)
    assert np.allclose(gc.numpy(), np.where(listed[:, None], 0.8 / (3 * n) * np.sign(color - target), 7.0))
    assert np.allclose(gd.numpy(), np.where(listed, np.where(both, np.sign(depth - target_depth) / n, 0.0), 7.0))


def test_image_loss_over_a_sample_of_tiles_estimates_the_whole_images(device):
    """Scaled by the sampled share as the mapper scales it, the loss and gradients of samples that partition the
    tiles average to the whole image's: a uniform sample of tiles is an unbiased estimate."""
    from warpgs.mapping.splat import Rasterizer

    rng = np.random.default_rng(5)
    width, height = 24, 16
    raster = Rasterizer(device, width, height, tile=4)  # 6 x 4 tiles, in samples of 8
    n = width * height
    arr = lambda a, t: wp.array(a, dtype=t, device=device)
    color, target = arr(rng.random((n, 3)), wp.vec3), arr(rng.random((n, 3)), wp.vec3)
    depth, target_depth = arr(rng.random(n) + 0.5, float), arr(rng.random(n) + 0.5, float)

    def loss_and_grads():
        loss = wp.zeros(5, dtype=float, device=device)
        gc, gd = wp.zeros(n, dtype=wp.vec3, device=device), wp.zeros(n, dtype=float, device=device)
        pixels, pass_inputs = raster.pixel_pass()
        wp.launch(losses_kernels.image_loss_grad, dim=pixels, device=device, inputs=[
            *pass_inputs, color, depth, target, target_depth, 0.8, 1.0, 1.0 / (n * raster.sampled_share), loss,
            gc, gd])
        return loss.numpy()[:2].sum(), gc.numpy(), gd.numpy()

    full_loss, full_gc, full_gd = loss_and_grads()
    raster.sample_tiles(8)
    estimates = []
    for sample in rng.permutation(raster.num_tiles).reshape(3, 8):
        raster.choose_tiles(sample)
        estimates.append(loss_and_grads())
    assert np.mean([e[0] for e in estimates]) == pytest.approx(full_loss, rel=1e-5)
    # each pixel lies in one sample, where its gradient is the whole image's scaled by 1 / share
    np.testing.assert_allclose(sum(e[1] for e in estimates) / 3, full_gc, rtol=1e-5)
    np.testing.assert_allclose(sum(e[2] for e in estimates) / 3, full_gd, rtol=1e-5)


@pytest.mark.parametrize("bound", [None, 0.3])
def test_adam_step_matches_reference(device, bound):
    """Adam with per-surfel bias correction, frozen surfels skipped, and optional bounds on the parameter."""
    rng = np.random.default_rng(4)
    surfels = Surfels(8, device=device)
    surfels.append(rng.normal(size=(5, 3)), rng.normal(size=(5, 4)), rng.random((5, 2)) + 0.1,
                   rng.random(5) * 0.8 + 0.1, rng.random((5, 3)), flags=np.array([0, 0, FROZEN, 0, 0]))
    grads = SurfelGrads(surfels)
    opt = SurfelAdam(surfels, grads, learning_rates={"means": 0.01},
                     bounds=None if bound is None else {"means": (-bound, bound)})
    means0 = surfels.means.numpy()[:5].astype(np.float64)
    m = v = np.zeros((5, 3))
    p = means0.copy()
    for t in range(1, 4):
        g = rng.normal(size=(5, 3))
        grads.means.assign(np.concatenate([g, np.zeros((3, 3))]).astype(np.float32))
        opt.step()
        m = 0.9 * m + 0.1 * g
        v = 0.999 * v + 0.001 * g * g
        p = p - 0.01 * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-15)
        if bound is not None:
            p = np.clip(p, -bound, bound)
    got = surfels.means.numpy()[:5]
    assert np.allclose(got[[0, 1, 3, 4]], p[[0, 1, 3, 4]], atol=1e-5)
    assert np.array_equal(got[2], means0[2].astype(np.float32))  # frozen: untouched
    assert not grads.means.numpy()[[0, 1, 3, 4]].any()  # consumed


def test_adam_skips_unseen_surfels_only_when_asked(device):
    """With skip_unseen a surfel whose gradient is zero keeps its colour and moments while the others step as
    usual; without it, its moments carry it on."""
    surfels = Surfels(4, device=device)
    surfels.append(np.zeros((2, 3)), np.tile([0.0, 0.0, 0.0, 1.0], (2, 1)), np.full((2, 2), 0.01), np.full(2, 0.9),
                   np.full((2, 3), 0.5))
    grads = SurfelGrads(surfels)
    opt = SurfelAdam(surfels, grads)
    for skip in (True, False):  # (the second round starts where the first ended)
        grads.colors.assign(np.float32([[1, 1, 1], [1, 1, 1], [0, 0, 0], [0, 0, 0]]))
        opt.step()  # both seen: both step and gather moments
        before = surfels.colors.numpy()[:2].copy()
        moments = opt.state.m_colors.numpy()[:2].copy()
        grads.colors.assign(np.float32([[1, 1, 1], [0, 0, 0], [0, 0, 0], [0, 0, 0]]))
        opt.step(skip_unseen=skip)
        after = surfels.colors.numpy()[:2]
        assert after[0, 0] < before[0, 0]  # seen: steps
        if skip:
            assert np.array_equal(after[1], before[1])
            assert np.array_equal(opt.state.m_colors.numpy()[1], moments[1])
        else:
            assert after[1, 0] < before[1, 0] - 0.25 * opt.lr["colors"]  # its momentum moved it on


def test_per_surfel_arrays_keep_their_entries_when_the_map_grows_past_them(device):
    """Growing to a capacity while the surfel count already exceeds the old capacity copies what exists."""
    from warpgs.mapping.per_surfel import PerSurfelArrays

    arrays = PerSurfelArrays(device, {"value": wp.int32})
    arrays.match(4, 0)
    arrays.value.assign(np.arange(4, dtype=np.int32))
    arrays.match(16, 10)  # ten surfels now live, only four of them existed before
    assert arrays.value.numpy()[:4].tolist() == [0, 1, 2, 3] and not arrays.value.numpy()[4:].any()
