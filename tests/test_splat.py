"""Forward rasterizer against the slow NumPy reference, the surfel map's bookkeeping, and graph capture."""

import numpy as np
import pytest
import warp as wp
from splat_reference import quat_to_matrix, random_scene, render

from warpgs.errors import DataError
from warpgs.mapping.splat import Rasterizer, raster_camera
from warpgs.mapping.surfels import FROZEN, Surfels

W, H = 32, 24
FIELDS = ("means", "rotations", "log_scales", "opacity_logits", "colors", "sh_rest")


def upload(params, device, capacity=None) -> Surfels:
    surfels = Surfels(capacity or len(params["means"]), device=device)
    surfels.append_params(**{f: params[f] for f in (*FIELDS, "flags")})
    return surfels


def stored(surfels: Surfels) -> dict:
    """The float32 parameters as stored, for the reference to render exactly what the kernels see."""
    params = {f: getattr(surfels, f).numpy()[: surfels.count].astype(np.float64) for f in FIELDS}
    params["flags"] = surfels.flags.numpy()[: surfels.count]
    return params


def render_both(device, seed, n=40, tile=16, scene=None, **options):
    params, K, T_wc, bg = random_scene(np.random.default_rng(seed), n, W, H, **(scene or {}))
    surfels = upload(params, device)
    raster = Rasterizer(device, W, H, tile=tile, **options)
    out = raster.forward(surfels, K, T_wc, bg)
    ref = render(stored(surfels), K, T_wc, W, H, bg, **options)
    return out, ref, raster


@pytest.mark.parametrize("tile", [16, 8, 5])
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_forward_matches_reference(device, seed, tile):
    """Every pixel, except the few where a cut-off is met within float32 rounding (either outcome is right), at
    any tile size (5: tiles that overhang the image's edges)."""
    out, ref, _ = render_both(device, seed, tile=tile)
    ok = ~ref["borderline"]
    assert ok.mean() > 0.99
    np.testing.assert_allclose(out.color_image()[ok], ref["color"][ok], atol=2e-4)
    np.testing.assert_allclose(out.alpha.numpy().reshape(H, W)[ok], ref["alpha"][ok], atol=2e-4)
    np.testing.assert_array_equal(out.front_id.numpy().reshape(H, W)[ok], ref["front_id"][ok])
    np.testing.assert_allclose(out.depth_image()[ok], ref["depth"][ok], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out.normal.numpy().reshape(H, W, 3)[ok], ref["normal"][ok], atol=1e-4)
    assert (ref["front_id"] >= 0).mean() > 0.1, "scene should cover a good part of the image with depth"


@pytest.mark.parametrize("lowpass", [0.0, 0.7, 2.0])
@pytest.mark.parametrize("seed", [0, 1])
def test_small_surfels_match_reference(device, seed, lowpass):
    """Surfels from a sixth of a pixel wide, many edge-on, with the low-pass filter off, at its default and
    wide: the tile lists hold the filter's whole footprint (tiles of 5 pixels, with edges near most surfels)."""
    out, ref, _ = render_both(device, seed, tile=5, scene={"scales": (0.02, 0.3), "n_grazing": 8}, lowpass=lowpass)
    ok = ~ref["borderline"]
    assert ok.mean() > 0.99
    assert (ref["lowpass_count"].sum() > 0) == (lowpass > 0)
    np.testing.assert_allclose(out.color_image()[ok], ref["color"][ok], atol=2e-4)
    np.testing.assert_allclose(out.alpha.numpy().reshape(H, W)[ok], ref["alpha"][ok], atol=2e-4)
    np.testing.assert_array_equal(out.front_id.numpy().reshape(H, W)[ok], ref["front_id"][ok])
    np.testing.assert_allclose(out.depth_image()[ok], ref["depth"][ok], rtol=1e-4, atol=1e-5)


def test_switching_the_tile_size_renders_the_same(device):
    out, _, raster = render_both(device, 0)
    before = (out.color_image().copy(), out.depth_image().copy(), out.front_id.numpy().copy())
    raster.use_tile(5)
    again = raster.forward(out.surfels)
    np.testing.assert_allclose(again.color_image(), before[0], atol=1e-6)
    np.testing.assert_allclose(again.depth_image(), before[1], atol=1e-6)
    np.testing.assert_array_equal(again.front_id.numpy(), before[2])
    with pytest.raises(DataError):
        raster.use_tile(0)


@pytest.mark.parametrize("seed", [2, 4])
def test_counts_match_reference(device, seed):
    """Counts against the reference, hidden counts with a measured depth that is the rendered one (true) on the
    left half of the image and 30 % off on the right half."""
    params, K, T_wc, bg = random_scene(np.random.default_rng(seed), 40, W, H)
    options = {"count_weight": 0.01, "same_surface": 0.1}
    depth = render(params, K, T_wc, W, H, bg)["depth"]
    measured = np.where(np.arange(W) < W // 2, depth, 1.3 * depth)
    surfels = upload(params, device)
    out = Rasterizer(device, W, H, **options).forward(
        surfels, K, T_wc, bg, target_depth=wp.array(measured.ravel().astype(np.float32), dtype=float, device=device))
    ref = render(stored(surfels), K, T_wc, W, H, bg, target_depth=measured.astype(np.float32), **options)
    for name in ("contrib_count", "depth_win_count", "hidden_count"):
        np.testing.assert_array_equal(getattr(out, name).numpy()[:40], ref[name], err_msg=name)
    assert ref["depth_win_count"].sum() == (ref["front_id"] >= 0).sum()


def test_hidden_count_tells_a_surface_hidden_by_the_true_one(device):
    """Three facing surfels straight ahead at 2 m, 2.002 m and 3 m. Measured depth 2 m: the first gives the true
    depth, the second is a copy of that surface (not hidden), the third a surface it hides. Measured 3 m: the
    depth the first gives is wrong, so what it covers is not known to be hidden."""
    K = np.array([[20.0, 0, (W - 1) / 2], [0, 20.0, (H - 1) / 2], [0, 0, 1]])
    surfels = Surfels(3, device=device)
    facing = [[1.0, 0, 0, 0]] * 3  # half turn about x: normal along -z
    # opacity 0.6 leaves enough transmittance for the ones behind to count
    surfels.append([[0, 0, 2.0], [0, 0, 2.002], [0, 0, 3.0]], facing, [[0.3, 0.3]] * 3, [0.6] * 3, [[1.0, 1, 1]] * 3)
    raster = Rasterizer(device, W, H)
    for measured, expect_hidden in ((2.0, [0, 0, 1]), (3.0, [0, 0, 0])):
        target = wp.array(np.full(W * H, measured, np.float32), dtype=float, device=device)
        out = raster.forward(surfels, K, np.eye(4), target_depth=target)
        wins, hidden, contrib = (a.numpy()[:3] for a in (out.depth_win_count, out.hidden_count, out.contrib_count))
        assert wins[0] > 0 and wins[1] == 0 and wins[2] == 0 and (contrib > 0).all()
        assert list(hidden > 0) == [bool(e) for e in expect_hidden]
    assert raster.forward(surfels, K, np.eye(4)).hidden_count.numpy().sum() == 0, "no measured depth, no hidden count"


def test_grazing_rule_and_opaque_threshold(device):
    """One opaque surfel 2 m ahead, filling the view: facing the camera, depth is the plane hit; tilted so that every ray
    meets it beyond the grazing cosine, depth is its centre's depth; below the opaque threshold, no depth."""
    f = 60.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    ys, xs = np.mgrid[0:H, 0:W]
    rays = np.stack([(xs - K[0, 2]) / f, (ys - K[1, 2]) / f, np.ones((H, W))], -1)
    raster = Rasterizer(device, W, H)
    # (the facing surfel is wide so that it is opaque, alpha >= 0.5, over the whole view)
    for angle, opacity, size, expect in ((0.0, 0.9, 3.0, "plane"), (np.radians(75), 0.9, 0.5, "centre"),
                                         (0.0, 0.4, 0.5, "none")):
        surfels = Surfels(1, device=device)
        # a half turn about the camera's x axis makes the normal (local Z) face the camera; angle tilts it
        q = np.array([[np.sin((np.pi + angle) / 2), 0, 0, np.cos((np.pi + angle) / 2)]])
        surfels.append([[0.0, 0.0, 2.0]], q, [[size, size]], [opacity], [[1.0, 0.5, 0.2]])
        out = raster.forward(surfels, K, np.eye(4))
        depth, hit = out.depth_image(), out.front_id.numpy().reshape(H, W) == 0
        n = quat_to_matrix(q)[0, :, 2]
        plane = 2.0 * n[2] / (rays @ n)
        cos = np.abs(rays @ n) / np.linalg.norm(rays, axis=-1)
        if expect == "plane":
            assert hit.all()
            np.testing.assert_allclose(depth, plane, rtol=1e-5)
        elif expect == "centre":
            assert hit.mean() > 0.1 and cos.max() < 0.5
            np.testing.assert_allclose(depth[hit], 2.0, rtol=1e-5)
            assert np.abs(plane[hit] - 2.0).max() > 0.1
        else:
            assert not hit.any() and np.all(depth == 0.0) and out.alpha.numpy().min() > 0.1


def test_transparent_flag_gives_no_depth(device):
    params, K, T_wc, bg = random_scene(np.random.default_rng(7), 30, W, H)
    params["flags"][:] = 2
    out = Rasterizer(device, W, H).forward(upload(params, device), K, T_wc, bg)
    assert np.all(out.front_id.numpy() == -1) and np.all(out.depth.numpy() == 0.0)
    assert out.alpha.numpy().max() > 0.5


def test_surfels_behind_or_across_the_near_plane_are_culled(device):
    """Behind the camera, closer than the near plane, or tilted across it: none of them may show."""
    K = np.array([[20.0, 0, 15.5], [0, 20.0, 11.5], [0, 0, 1]])
    surfels = Surfels(4, device=device)
    facing = [1.0, 0, 0, 0]  # half turn about x: normal along -z
    tilted = [np.sin(np.radians(120)), 0, 0, np.cos(np.radians(120))]  # 60 degrees further
    surfels.append([[0, 0, -1.0], [0, 0, 0.005], [0, 0, 0.2], [0.0, 0.0, 3.0]], [facing, facing, tilted, facing],
                   [[0.5, 0.5]] * 3 + [[3.0, 3.0]], [0.9] * 4, [[1, 0, 0]] * 4)
    out = Rasterizer(device, W, H).forward(surfels, K, np.eye(4))
    assert set(np.unique(out.front_id.numpy())) == {3}
    np.testing.assert_allclose(out.depth.numpy(), 3.0, rtol=1e-5)


def test_key_buffer_grows_and_fixed_capacity_reports_what_overflowing_passes_wanted(device):
    """A fixed capacity reports the most keys a pass needed where some were dropped, over all the passes since
    it was set (a graph replays many between two reads), not only the last one."""
    params, K, T_wc, bg = random_scene(np.random.default_rng(3), 40, W, H)
    surfels = upload(params, device)
    grown = Rasterizer(device, W, H)
    grown._grow_keys(4)
    ref = grown.forward(surfels, K, T_wc, bg).color_image()
    needed = grown.num_keys
    assert grown.key_capacity >= needed > 4
    fixed = Rasterizer(device, W, H, max_keys=needed)
    np.testing.assert_allclose(fixed.forward(surfels, K, T_wc, bg).color_image(), ref, atol=1e-6)
    assert fixed.keys_wanted() == 0
    small = Rasterizer(device, W, H, max_keys=needed - 3)
    small.forward(surfels, K, T_wc, bg)
    looking_away = T_wc @ np.diag([1.0, -1.0, -1.0, 1.0])  # a km back and turned round: no surfel in view
    looking_away[:3, 3] -= 1000.0 * T_wc[:3, 2]
    np.testing.assert_array_equal(small.forward(surfels, K, looking_away, bg).color_image(),
                                  np.broadcast_to(np.float32(bg), (H, W, 3)))
    assert small.keys_wanted() == needed
    small.use_fixed_keys(needed - 3)
    assert small.keys_wanted() == 0


def test_fixed_key_capacity_holds_what_was_asked_for_and_at_most_an_eighth_more(device):
    """Every captured iteration sorts the whole fixed capacity, so it is rounded up only a little: to a
    sixteenth of its power of two (sizes like 2**k + 1 would otherwise double)."""
    raster = Rasterizer(device, W, H)
    for asked in (1, 5, 100, 1000, 4097, 134_814, 262_144, 262_145):
        raster.use_fixed_keys(asked)
        assert asked <= raster.key_capacity <= max(asked * 9 // 8, asked + 1)
        assert raster.keys.shape[0] == 2 * raster.key_capacity and raster.key_rect.shape[0] == raster.key_capacity


@pytest.mark.parametrize("staged", [False, True])
def test_captured_forward_replays_for_a_new_camera(device, staged):
    """The camera written in place (set_camera) or copied from a staged series (use_staged_pass) between replays."""
    rng = np.random.default_rng(11)
    params, K, T_wc, bg = random_scene(rng, 30, W, H)
    surfels = upload(params, device)
    raster = Rasterizer(device, W, H, max_keys=4096)
    raster.set_camera(K, T_wc, bg)
    raster.forward(surfels)  # compile and warm up outside the capture
    with wp.ScopedCapture(device=device) as capture:
        out = raster.forward(surfels)
    T_other = T_wc.copy()
    T_other[:3, 3] += 0.1 * rng.normal(size=3)
    if staged:
        raster.stage_passes([raster_camera(K, T, bg) for T in (T_wc, T_other, T_wc)])
        raster.use_staged_pass(1)
    else:
        raster.set_camera(K, T_other, bg)
    wp.capture_launch(capture.graph)
    ref = render(stored(surfels), K, T_other, W, H, bg)
    np.testing.assert_allclose(out.color_image(), ref["color"], atol=2e-4)


@pytest.mark.parametrize("K, T_wc", [
    (np.eye(2), np.eye(4)),  # K not 3x3
    (np.eye(3), np.eye(3)),  # T_wc not 4x4
    (np.diag([0.0, 1.0, 1.0]), np.eye(4)),  # fx not positive
    (np.diag([1.0, -1.0, 1.0]), np.eye(4)),  # fy not positive
])
def test_camera_rejects_bad_intrinsics_or_pose(K, T_wc):
    with pytest.raises(DataError, match="camera needs"):
        raster_camera(K, T_wc)


def test_cpu_and_cuda_agree():
    if not wp.is_cuda_available():
        pytest.skip("no CUDA device")
    images = []
    for device in ("cpu", "cuda:0"):
        out, _, _ = render_both(device, 4)
        images.append((out.color_image(), out.depth_image(), out.contrib_count.numpy()))
    for a, b in zip(*images):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_surfels_append_compact_and_cloud_round_trip(device):
    rng = np.random.default_rng(0)
    params, *_ = random_scene(rng, 10, W, H)
    surfels = Surfels(2, device=device)
    surfels.append_params(**{f: params[f] for f in FIELDS})
    assert surfels.count == 10 and surfels.capacity >= 10
    cloud = surfels.to_cloud()
    again = Surfels.from_cloud(cloud, device=device)
    np.testing.assert_allclose(again.to_cloud().positions, cloud.positions)
    np.testing.assert_allclose(again.to_cloud().scales, cloud.scales, rtol=1e-5)
    np.testing.assert_allclose(again.to_cloud().opacities, cloud.opacities, rtol=1e-5)
    np.testing.assert_allclose(np.abs(np.sum(cloud.rotations * again.to_cloud().rotations, 1)), 1.0, rtol=1e-5)
    np.testing.assert_allclose(cloud.normals(), again.to_cloud().normals(), atol=1e-5)
    surfels.flags.assign(np.arange(surfels.capacity, dtype=np.int32) % 2 * FROZEN)
    keep = np.arange(10) % 3 != 0
    old = surfels.compact(keep)
    np.testing.assert_array_equal(old, np.flatnonzero(keep))
    assert surfels.count == keep.sum()
    np.testing.assert_allclose(surfels.to_cloud().positions, cloud.positions[keep])
    np.testing.assert_array_equal(surfels.flags.numpy()[: surfels.count], np.flatnonzero(keep) % 2 * FROZEN)


def test_surfels_reject_bad_input(device):
    surfels = Surfels(4, device=device)
    with pytest.raises(DataError, match="scales"):
        surfels.append([[0, 0, 1.0]], [[0, 0, 0, 1.0]], [[-1.0, 1.0]], [0.5], [[1, 1, 1]])
    with pytest.raises(DataError, match="means"):
        surfels.append([[0, 0]], [[0, 0, 0, 1.0]], [[1.0, 1.0]], [0.5], [[1, 1, 1]])
    with pytest.raises(DataError, match="keep mask"):
        surfels.compact(np.ones(3, bool))


def test_kernels_compile_for_cuda(tmp_path):
    """CUDA-only compile errors show up here even on machines without a GPU (sm_90 cubins)."""
    from warpgs.kernels import splat as splat_kernels
    from warpgs.kernels import splat_grad as splat_grad_kernels

    for module in (splat_kernels, splat_grad_kernels):
        files = wp.compile_aot_module(module, arch=90, module_dir=tmp_path)
        assert files and all(f.exists() for f in files)
