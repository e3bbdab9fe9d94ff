"""Hand-written rasterizer backward against central finite differences of the float64 reference, and a fit."""

import numpy as np
import pytest
import warp as wp
from splat_reference import random_scene, render
from test_splat import FIELDS, H, W, stored, upload

from warpgs.mapping.splat import Rasterizer
from warpgs.mapping.surfels import FROZEN, SurfelGrads

WIDTH = {"means": 3, "rotations": 4, "log_scales": 2, "opacity_logits": 1, "colors": 3, "sh_rest": 9}
STEP = 1e-6
LOWPASS = 0.7  # the screen-space low-pass filter (pixels) of these tests, on as in 2D Gaussian splatting
# parameters an output does not depend on (the plane-hit depth depends on them only through which surfel
# wins a pixel, a step): their finite differences are exactly zero, so checking them proves nothing
INDEPENDENT = {"color": (), "depth": ("colors", "sh_rest", "opacity_logits", "log_scales"),
               "alpha": ("colors", "sh_rest")}


def losses(out: dict, target: dict, term: str) -> float:
    """Sum of squares against the target of one output ('color', 'depth' or 'alpha')."""
    return float(np.sum((out[term] - target[term]) ** 2))


def analytic_grads(device, surfels, K, T_wc, bg, target, term, tile=16):
    raster = Rasterizer(device, W, H, tile=tile, lowpass=LOWPASS, view_dependent=True)
    out = raster.forward(surfels, K, T_wc, bg)
    images = {"color": out.color_image(), "depth": out.depth_image(), "alpha": out.alpha.numpy().reshape(H, W)}
    g = 2.0 * (images[term] - target[term])
    kwargs = {"color": {"grad_color": wp.array(g.reshape(-1, 3).astype(np.float32), dtype=wp.vec3, device=device)},
              "depth": {"grad_depth": wp.array(g.reshape(-1).astype(np.float32), dtype=float, device=device)},
              "alpha": {"grad_alpha": wp.array(g.reshape(-1).astype(np.float32), dtype=float, device=device)}}[term]
    grads = SurfelGrads(surfels)
    raster.backward(out, grads, **kwargs)
    return {f: getattr(grads, f).numpy()[: surfels.count].reshape(surfels.count, -1) for f in FIELDS}, out


# scenes (surfel count, options): surfels of 0.1-0.4 m, most wider than a pixel; and "small": 2-30 cm, from a
# sixth of a pixel wide, and more of them seen edge-on: the low-pass filter's weight wins at most pixels of the
# smaller ones
SCENES = {"wide": (25, {}), "small": (40, {"scales": (0.02, 0.3), "n_grazing": 8})}


@pytest.mark.parametrize("term", ["color", "depth", "alpha"])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("scene", list(SCENES))
def test_gradients_match_finite_differences(device, term, seed, scene):
    rng = np.random.default_rng(100 + seed)
    params, K, T_wc, bg = random_scene(rng, SCENES[scene][0], W, H, **SCENES[scene][1])
    surfels = upload(params, device)
    base = stored(surfels)
    reference = render(base, K, T_wc, W, H, bg, lowpass=LOWPASS)
    target = {k: v + 0.3 * rng.normal(size=v.shape) for k, v in reference.items() if k in ("color", "depth", "alpha")}
    analytic, out = analytic_grads(device, surfels, K, T_wc, bg, target, term)
    # check surfels that matter for this term: contributors, or depth winners for the depth loss; in the small
    # scene two that take the low-pass filter's weight at most of their pixels, and three others
    counts = (out.depth_win_count if term == "depth" else out.contrib_count).numpy()[: surfels.count]
    candidates = np.flatnonzero(counts > 0)
    if scene == "small":
        filtered = 2 * reference["lowpass_count"][candidates] > reference["contrib_count"][candidates]
        assert filtered.sum() >= 2 and (~filtered).sum() >= 3
        chosen = np.concatenate([rng.choice(candidates[filtered], size=2, replace=False),
                                 rng.choice(candidates[~filtered], size=3, replace=False)])
    else:
        assert len(candidates) >= 5
        chosen = rng.choice(candidates, size=5, replace=False)
    for field in FIELDS:
        if field in INDEPENDENT[term]:
            continue
        fd, an = [], []
        for i in chosen:
            for c in range(WIDTH[field]):
                values = []
                for sign in (1.0, -1.0):
                    p = {k: v.copy() for k, v in base.items()}
                    p[field].reshape(len(p[field]), -1)[i, c] += sign * STEP
                    # (the colours' view directions held at the unmoved centres, as the backward holds them)
                    values.append(losses(render(p, K, T_wc, W, H, bg, lowpass=LOWPASS, view_means=base["means"]),
                                         target, term))
                fd.append((values[0] - values[1]) / (2 * STEP))
                an.append(analytic[field][i, c])
        fd, an = np.array(fd), np.array(an)
        scale = np.abs(fd).max()
        assert scale > 1e-3, f"{field}: finite differences are all ~0, the check would be vacuous"
        np.testing.assert_allclose(an, fd, rtol=2e-3, atol=2e-3 * scale, err_msg=f"{term} gradient of {field}")


@pytest.mark.parametrize("tile", [8, 5])
def test_gradients_do_not_depend_on_the_tile_size(device, tile):
    """The same gradients as with 16-pixel tiles (which the finite differences above check)."""
    rng = np.random.default_rng(7)
    params, K, T_wc, bg = random_scene(rng, 25, W, H)
    surfels = upload(params, device)
    target = {k: v + 0.3 * rng.normal(size=v.shape) for k, v in render(stored(surfels), K, T_wc, W, H, bg).items()
              if k in ("color", "depth", "alpha")}
    for term in ("color", "depth", "alpha"):
        expected, _ = analytic_grads(device, surfels, K, T_wc, bg, target, term)
        got, _ = analytic_grads(device, surfels, K, T_wc, bg, target, term, tile=tile)
        assert any(np.abs(expected[f]).max() > 1e-3 for f in FIELDS), term
        for field in FIELDS:  # to float rounding of the field's largest gradient: CUDA's atomics add in any order
            atol = 1e-5 * np.abs(expected[field]).max()
            np.testing.assert_allclose(got[field], expected[field], rtol=1e-5, atol=atol, err_msg=f"{term}, {field}")


def test_a_sample_of_tiles_renders_and_differentiates_its_pixels_alone(device):
    """A pass over a sample of tiles: on those tiles the images of a full pass, and the gradients of a full pass
    whose pixel gradients are zero off them (the full pass is the one the finite differences above check)."""
    rng = np.random.default_rng(11)
    params, K, T_wc, bg = random_scene(rng, 25, W, H)
    surfels = upload(params, device)
    raster = Rasterizer(device, W, H, tile=8, lowpass=LOWPASS)
    full = raster.forward(surfels, K, T_wc, bg)
    full_color, full_depth = full.color_image().copy(), full.depth_image().copy()
    sample = np.array([4, 0, 7])  # of the 4 x 3 tiles
    tile_of_pixel = (np.arange(H)[:, None] // 8) * 4 + np.arange(W)[None, :] // 8
    on = np.isin(tile_of_pixel, sample)
    g_color = rng.normal(size=(H, W, 3)).astype(np.float32)
    g_depth = rng.normal(size=(H, W)).astype(np.float32)

    def grads_of(pass_color, pass_depth):
        grads = SurfelGrads(surfels)
        raster.backward(raster.forward(surfels, K, T_wc, bg), grads,
                        grad_color=wp.array(pass_color.reshape(-1, 3), dtype=wp.vec3, device=device),
                        grad_depth=wp.array(pass_depth.reshape(-1), dtype=float, device=device))
        return {f: getattr(grads, f).numpy()[: surfels.count] for f in FIELDS}

    expected = grads_of(np.where(on[..., None], g_color, 0), np.where(on, g_depth, 0))
    raster.sample_tiles(len(sample))
    raster.choose_tiles(sample)
    assert raster.sampled_share == pytest.approx(3 / 12)
    part = raster.forward(surfels, K, T_wc, bg)
    np.testing.assert_allclose(part.color_image()[on], full_color[on], atol=1e-6)
    np.testing.assert_allclose(part.depth_image()[on], full_depth[on], atol=1e-6)
    got = grads_of(g_color, g_depth)  # the pixels off the sample are not read
    assert any(np.abs(expected[f]).max() > 1e-3 for f in FIELDS)
    for field in FIELDS:
        np.testing.assert_allclose(got[field], expected[field], rtol=1e-5, atol=1e-6, err_msg=field)


def test_frozen_surfels_get_no_gradient(device):
    rng = np.random.default_rng(3)
    params, K, T_wc, bg = random_scene(rng, 20, W, H)
    params["flags"][:] = FROZEN
    surfels = upload(params, device)
    target = {"color": np.zeros((H, W, 3))}
    grads, _ = analytic_grads(device, surfels, K, T_wc, bg, target, "color")
    assert all(np.all(g == 0.0) for g in grads.values())


# depth is per metre and changes in steps where the front surfel changes: weight it like a photometric term
DEPTH_WEIGHT = 0.1


def adam_fit(device, surfels, K, T_wc, bg, target, iterations):
    """Plain Adam in NumPy on the stored parameters; returns the loss history: colour L2 + DEPTH_WEIGHT * depth L2
    on the pixels where both the render and the target have depth, as a depth loss on sensor data would be."""
    raster = Rasterizer(device, W, H)
    grads = SurfelGrads(surfels)
    lr = {"means": 0.01, "rotations": 0.02, "log_scales": 0.02, "opacity_logits": 0.05, "colors": 0.02, "sh_rest": 0.02}
    state = {f: [0.0, 0.0] for f in FIELDS}
    history = []
    for step in range(1, iterations + 1):
        out = raster.forward(surfels, K, T_wc, bg, with_counts=False)
        dc = out.color_image() - target["color"]
        depth = out.depth_image()
        dd = np.where((depth > 0) & (target["depth"] > 0), depth - target["depth"], 0.0)
        history.append(float(np.sum(dc**2) + DEPTH_WEIGHT * np.sum(dd**2)))
        grads.zero_()
        raster.backward(out, grads, grad_color=wp.array(2 * dc.reshape(-1, 3), dtype=wp.vec3, device=device),
                        grad_depth=wp.array(2 * DEPTH_WEIGHT * dd.reshape(-1).astype(np.float32), dtype=float, device=device))
        for f in FIELDS:
            g = getattr(grads, f).numpy()[: surfels.count]
            m, v = state[f]
            m = 0.9 * m + 0.1 * g
            v = 0.999 * v + 0.001 * g * g
            state[f] = [m, v]
            update = lr[f] * (m / (1 - 0.9**step)) / (np.sqrt(v / (1 - 0.999**step)) + 1e-8)
            arr = getattr(surfels, f)
            arr.assign(np.concatenate([arr.numpy()[: surfels.count] - update, arr.numpy()[surfels.count :]]))
    return history


def test_fitting_reduces_loss(device):
    rng = np.random.default_rng(21)
    params, K, T_wc, bg = random_scene(rng, 30, W, H, n_grazing=0, n_behind=0)
    params["flags"][:] = 0
    target = render(params, K, T_wc, W, H, bg)
    start = {k: v.copy() for k, v in params.items()}
    start["means"] += rng.normal(scale=0.05, size=start["means"].shape)
    start["colors"] = rng.uniform(0, 1, start["colors"].shape)
    start["log_scales"] += rng.normal(scale=0.2, size=start["log_scales"].shape)
    start["opacity_logits"] += rng.normal(scale=0.5, size=start["opacity_logits"].shape)
    history = adam_fit(device, upload(start, device), K, T_wc, bg, target, iterations=150)
    assert history[-1] < 0.1 * history[0], f"loss {history[0]:.3f} -> {history[-1]:.3f}"
