"""Online mapping on a built-in synthetic scene (small images): render quality on the training views,
bounded surfel count when the camera stays, freezing of regions observed often enough."""

import numpy as np
import pytest
import warp as wp
from same_runs import assert_same_points

from warpgs.config import config_from_dict
from warpgs.mapping.mapper import Mapper
from warpgs.mapping.surfels import FROZEN, TRANSPARENT
from warpgs.points.pointcloud import PointCloudBuilder
from warpgs.sources import open_source
from warpgs.sources.frame import Frame

W, H = 64, 48
CAMERA = {"width": W, "height": H, "fx": 52.0, "fy": 52.0, "cx": 31.5, "cy": 23.5}


def _config(frames, **mapping):
    return config_from_dict({"source": {"type": "synthetic", "scene": "room", "max_frames": frames,
                                        "intrinsics": CAMERA}, "mapping": mapping})


def _map(cfg, frames, device):
    points = PointCloudBuilder(W, H, device=device)
    mapper = Mapper(cfg, W, H, device=device)
    stats = [mapper.step(frame, points.build(frame)) for frame in frames]
    return mapper, stats


def _render_errors(mapper, frame):
    out = mapper.raster.forward(mapper.surfels, frame.K, frame.T_wc, with_counts=False)
    rgb = np.clip(out.color_image(), 0, 1)
    psnr = 10 * np.log10(1.0 / np.mean((rgb - frame.rgb) ** 2))
    depth = out.depth_image()
    both = (depth > 0) & (frame.depth > 0)
    return psnr, np.abs(depth[both] - frame.depth[both]), both.sum() / (frame.depth > 0).sum()


def test_training_views_are_reproduced(device):
    """Every frame, rendered right after it was mapped (paper defaults: window 6, 50 iterations)."""
    cfg = _config(24)
    points = PointCloudBuilder(W, H, device=device)
    mapper = Mapper(cfg, W, H, device=device)
    psnrs, errors, coverage = [], [], []
    for frame in open_source(cfg.source, device=device):
        mapper.step(frame, points.build(frame))
        psnr, err, cov = _render_errors(mapper, frame)
        psnrs.append(psnr)
        errors.append(err)
        coverage.append(cov)
    errors = np.concatenate(errors)
    assert np.median(errors) < 0.01  # metres
    assert np.mean(psnrs) > 30.0
    assert min(coverage) > 0.95  # the render has depth wherever the sensor has


def test_colours_stay_reflectances(device):
    """However hard the gradient pushes, an optimisation step keeps every colour channel within [0, 1]."""
    cfg = _config(2, iterations=2)
    mapper, _ = _map(cfg, list(open_source(cfg.source, device=device)), device)
    n = mapper.surfels.count
    for push in (-1e3, 1e3):  # the gradient: descent raises colours, then lowers them
        mapper.grads.colors.fill_(wp.vec3(push, push, push))
        for _ in range(int(2.0 / mapper.optimizer.lr["colors"])):  # steps of about the learning rate
            mapper.optimizer.step()
            mapper.grads.colors.fill_(wp.vec3(push, push, push))
        colours = mapper.surfels.colors.numpy()[:n]
        assert colours.min() >= 0.0 and colours.max() <= 1.0
        assert np.allclose(colours, 1.0 if push < 0 else 0.0)


def test_past_frames_move_no_surfel(device):
    """Iterations on past frames fit every parameter but the positions (a surfel that moves is re-meshed) and
    do not count for pruning; on window frames surfels move and count."""
    for share, window_frames in ((1.0, False), (0.0, True)):
        cfg = _config(4, iterations=3, window=1, past_share=share)
        mapper, _ = _map(cfg, list(open_source(cfg.source, device=device)), device)
        assert len(mapper.keyframes.past.filled()) >= 2
        n = mapper.surfels.count
        names = ("means", "rotations", "log_scales", "opacity_logits", "colors")
        before = {name: getattr(mapper.surfels, name).numpy()[:n].copy() for name in names}
        mapper._optimise()
        after = {name: getattr(mapper.surfels, name).numpy()[:n] for name in names}
        for name in names[1:]:
            assert not np.array_equal(after[name], before[name]), name
        assert (not np.array_equal(after["means"], before["means"])) == window_frames
        assert (mapper.state.total_contrib.numpy()[:n].sum() > 0) == window_frames


def _static_frames(count, device):
    cfg = _config(1)
    frame = next(iter(open_source(cfg.source, device=device)))
    return [Frame(i, i / 30.0, frame.rgb, frame.depth, frame.K, frame.T_wc) for i in range(count)]


def _first_frame_surfels(device, scale, **mapping):
    """Surfels that the first frame of room adds at `scale` times the test camera's resolution (no iterations)."""
    camera = {k: v * scale if k != "cx" and k != "cy" else (v + 0.5) * scale - 0.5 for k, v in CAMERA.items()}
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room", "max_frames": 1, "intrinsics": camera},
                            "mapping": {"iterations": 0, **mapping}})
    frame = next(iter(open_source(cfg.source, device=device)))
    mapper = Mapper(cfg, frame.width, frame.height, device=device)
    mapper.step(frame, PointCloudBuilder(frame.width, frame.height, device=device).build(frame))
    return mapper.surfels.count


def test_surfel_count_follows_the_scene_not_the_resolution(device):
    """With add_spacing wider than a pixel's footprint, four times the resolution (sixteen times the pixels)
    adds about as many surfels; without it, about one per pixel."""
    # metres: wider than the 128 x 96 camera's pixels (1 cm at 1 m) up to 4 m, narrower than the 5 cm
    # meshing.max_edge / 2 from which a candidate's footprint is subdivided
    spacing = 0.04
    coarse, fine = (_first_frame_surfels(device, scale, add_spacing=spacing) for scale in (2, 8))
    assert 0.67 * coarse <= fine <= 1.5 * coarse
    per_pixel = _first_frame_surfels(device, 8, add_spacing=0.0)
    assert per_pixel > 8 * fine


def test_a_pixel_budget_the_image_does_not_exceed_fits_every_pixel(device):
    """mapping.pixels_per_iteration at the image's pixel count fits the whole image each iteration, as without a
    budget, also where the tiles overhang the image (10-pixel tiles: 3500 tile pixels for 3072 image pixels)."""
    maps = []
    for budget in (None, W * H):
        cfg = _config(3, iterations=4, pixels_per_iteration=budget)
        points = PointCloudBuilder(W, H, device=device)
        mapper = Mapper(cfg, W, H, device=device)
        mapper.raster.use_tile(10)
        for frame in open_source(cfg.source, device=device):
            mapper.step(frame, points.build(frame))
        maps.append(mapper.surfels.means.numpy()[: mapper.surfels.count])
    assert_same_points((maps[1],), (maps[0],), device)


def test_a_surfel_for_a_block_of_pixels_takes_their_mean_colour(device):
    """A wall 2 m ahead with a one-pixel checkerboard: where a new surfel stands for 4 x 4 pixels (0.625 cm
    each, add_spacing 2.5 cm) it is the blocks' grey; one per pixel, the pixels' black or white."""
    from warpgs.sources.frame import intrinsics_matrix

    w, h = 64, 48
    checker = ((np.arange(h)[:, None] + np.arange(w)[None, :]) % 2).astype(np.float32)
    frame = Frame(0, 0.0, np.repeat(checker[..., None], 3, axis=2), np.full((h, w), 2.0, np.float32),
                  intrinsics_matrix(320.0, 320.0, 31.5, 23.5), np.eye(4))
    for spacing, expected in ((0.025, 0.5), (0.0, None)):
        cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room"},
                                "mapping": {"iterations": 0, "add_spacing": spacing}})
        mapper = Mapper(cfg, w, h, device=device)
        mapper.step(frame, PointCloudBuilder(w, h, device=device).build(frame))
        colors = mapper.surfels.colors.numpy()[: mapper.surfels.count, 0]
        if expected is None:
            assert set(np.unique(colors)) == {0.0, 1.0}
        else:  # (blocks cut by the image's edge hold a few pixels more of one colour)
            inner = np.abs(colors - 0.5) < 0.01
            assert inner.mean() > 0.8 and np.all(np.abs(colors - 0.5) <= 0.25)


def test_transparent_additions_take_the_colour_spacing(device):
    """A wall 2 m ahead (0.625 cm pixels) mapped black, then seen white from the same pose: the geometry is right
    and the colour wrong everywhere, so the second frame adds transparent surfels only, one per block of pixels
    spanning add_color_spacing (4 x 4 pixels by default, add_spacing 2.5 cm; every pixel at 0.625 cm), while the
    opaque ones of the first frame keep add_spacing."""
    from warpgs.sources.frame import intrinsics_matrix

    w, h = 64, 48
    K, depth = intrinsics_matrix(320.0, 320.0, 31.5, 23.5), np.full((h, w), 2.0, np.float32)
    frames = [Frame(i, i / 30.0, np.full((h, w, 3), float(i), np.float32), depth, K, np.eye(4)) for i in (0, 1)]
    added = {}
    for color_spacing in (None, 0.00625):
        cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room"},
                                "mapping": {"iterations": 0, "add_spacing": 0.025,
                                            "add_color_spacing": color_spacing}})
        mapper = Mapper(cfg, w, h, device=device)
        points = PointCloudBuilder(w, h, device=device)
        added[color_spacing] = [mapper.step(frame, points.build(frame)) for frame in frames]
    for first, second in added.values():
        assert (first.added_opaque, first.added_transparent) == (w * h // 16, 0)
        assert second.added_opaque == 0
    assert added[None][1].added_transparent == w * h // 16
    assert added[0.00625][1].added_transparent == w * h


def test_surfel_count_stays_bounded_when_the_camera_stays(device):
    cfg = _config(1)
    mapper, stats = _map(cfg, [], device)
    points = PointCloudBuilder(W, H, device=device)
    counts = []
    for frame in _static_frames(8, device):
        mapper.step(frame, points.build(frame))
        counts.append(mapper.surfels.count)
    assert counts[-1] <= 1.1 * counts[1]
    assert counts[-1] <= 1.1 * counts[0]  # never much more than the one view made of an empty map


def test_freezing_follows_its_rules(device):
    """Mapper._freeze on the device against the rules in NumPy: a region (cell of chunk_size) is ready when
    the median observation count of its opaque surfels (np.median, the mean of the middle pair for an even
    count) reaches n_obs and its mean per-pixel loss is below eps_gs; there the opaque surfels observed n_obs
    times themselves freeze. Middle pairs that straddle n_obs, far larger counts and transparent surfels
    included. The regions left with an opaque surfel not frozen are the live ones."""
    rng = np.random.default_rng(5)
    cfg = _config(1)
    mapper = Mapper(cfg, W, H, device=device)
    t, eps = cfg.mapping.n_obs, cfg.mapping.eps_gs
    size = mapper.region_size
    regions = rng.integers(-3, 3, (40, 3))
    region = rng.integers(0, len(regions), 4000)
    obs = rng.choice([0, t - 1, t, t + 1, 2 * t, 500], len(region))
    # even regions whose middle pair straddles n_obs: (t - 1, t + 1) reaches it, (t - 2, t + 1) not, (0, 2t) does;
    # (t, 2t): every opaque surfel of the region freezes, so it is not live after
    for pair in ((t - 1, t + 1), (t - 2, t + 1), (0, 2 * t), (t, 2 * t)):
        regions = np.r_[regions, [[9 + len(regions), 0, 0]]]
        region, obs = np.r_[region, [len(regions) - 1] * 2], np.r_[obs, pair]
    n = len(region)
    means = ((regions[region] + rng.uniform(0.05, 0.95, (n, 3))) * size).astype(np.float32)
    flags = rng.choice([0, 0, 0, FROZEN, TRANSPARENT], n).astype(np.int32)
    flags[-8:] = 0
    loss_hits = rng.integers(0, 5, n)
    loss_sum = (loss_hits * rng.choice([0.2 * eps, 0.9 * eps, 3 * eps], len(regions))[region]).astype(np.float32)
    loss_hits[-8:], loss_sum[-8:] = 1, 0.2 * eps  # the straddling regions: well fitted
    mapper.surfels.append(means, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.full((n, 2), 0.01), np.full(n, 0.9),
                          np.full((n, 3), 0.5), flags)
    mapper._sync_capacity()
    for name, v in (("observations", obs), ("loss_hits", loss_hits), ("loss_sum", loss_sum)):
        array = getattr(mapper.state, name)
        array.assign(np.r_[v, np.zeros(array.shape[0] - n)].astype(array.numpy().dtype))

    keys = np.floor(means / size).astype(np.int64)
    ready = []
    for g in range(len(regions)):
        member = np.all(keys == regions[g], axis=1)
        opaque = member & ((flags & TRANSPARENT) == 0)
        hits = loss_hits[member].sum()
        ready.append(opaque.any() and np.median(obs[opaque]) >= t and hits > 0 and
                     loss_sum[member].astype(np.float64).sum() / hits < eps)
    ready = np.array(ready)
    expected = ready[region] & ((flags & FROZEN) == 0) & ((flags & TRANSPARENT) == 0) & (obs >= t)
    assert ready[-4:].tolist() == [True, False, True, True] and 0 < expected.sum() and not ready.all()

    assert mapper._freeze() == ready.sum()
    after = np.where(expected, flags | FROZEN, flags)
    np.testing.assert_array_equal(mapper.surfels.flags.numpy()[:n], after)
    assert mapper.frozen_regions == {tuple(r) for r in regions[ready].tolist()}
    # live regions: those keeping an opaque surfel that is still optimised
    live = {tuple(k) for k in keys[(after & (FROZEN | TRANSPARENT)) == 0].tolist()}
    assert mapper.live_regions == live and tuple(regions[-1]) not in live and tuple(regions[-2]) in live


def test_pruning_follows_its_rules(device):
    """Mapper._prune on the device against the rules in NumPy with brute-force distances: opaque surfels in
    view that never gave the depth go where another opaque surfel that stays lies within half the spacing,
    faint or idle transparent ones go, frozen ones stay; what stays keeps its order and its state."""
    rng = np.random.default_rng(11)
    cfg = _config(1)
    mapper = Mapper(cfg, W, H, device=device)
    n = 3000
    spacing = mapper.surfel_spacing
    means = rng.uniform(0, 40 * spacing, (n, 3)).astype(np.float32)
    means[:, 2] = 0.0
    rotations = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)).astype(np.float32)
    opacities = rng.choice([0.002, 0.5, 0.95], n).astype(np.float32)
    flags = rng.choice([0, 0, 0, FROZEN, TRANSPARENT], n).astype(np.int32)
    mapper.surfels.append(means, rotations, np.full((n, 2), 0.01, np.float32), opacities,
                          rng.uniform(0, 1, (n, 3)).astype(np.float32), flags)
    mapper._sync_capacity()
    iterations = 7
    values = {"total_contrib": rng.choice([0, 3, iterations, 20], n), "total_depth_win": rng.choice([0, 0, 2], n),
              "total_hidden": rng.choice([0, 0, 0, 1], n), "uid": rng.permutation(10 * n)[:n]}
    for name, v in values.items():
        getattr(mapper.state, name).assign(np.r_[v, np.zeros(mapper.state.capacity - n, int)].astype(np.int32))
    mapper._window_iterations = iterations

    active, transparent = (flags & FROZEN) == 0, (flags & TRANSPARENT) != 0
    contrib = values["total_contrib"]
    candidate = active & ~transparent & (contrib > 0) & (values["total_depth_win"] == 0)
    candidate &= values["total_hidden"] == 0
    others = ~transparent & ~candidate
    distance = np.linalg.norm(means[:, None, :] - means[None, others, :], axis=2)
    candidate &= (distance <= 0.5 * spacing).any(axis=1)
    drop = candidate | (active & transparent & ((contrib < iterations) | (opacities < 0.005)))
    assert 0 < drop.sum() < n and candidate.any()

    assert mapper._prune() == drop.sum()
    assert mapper.surfels.count == n - drop.sum()
    np.testing.assert_array_equal(mapper.state.uid.numpy()[: n - drop.sum()], values["uid"][~drop])
    np.testing.assert_array_equal(np.sort(mapper._released_uids), np.sort(values["uid"][drop]))
    np.testing.assert_allclose(mapper.surfels.means.numpy()[: n - drop.sum()], means[~drop])
    np.testing.assert_array_equal(mapper.surfels.flags.numpy()[: n - drop.sum()], flags[~drop])


def test_regions_freeze_after_enough_observations(device):
    cfg = _config(1, iterations=20, n_obs=4)
    mapper, stats = _map(cfg, _static_frames(7, device), device)
    assert sum(s.frozen for s in stats) > 0 and mapper.frozen_regions
    flags = mapper.surfels.flags.numpy()[: mapper.surfels.count]
    frozen = (flags & FROZEN) != 0
    assert frozen.mean() > 0.2
    # frozen surfels are no longer optimised: another frame leaves their parameters untouched
    n = mapper.surfels.count
    uid = mapper.state.uid.numpy()[:n]
    before = dict(zip(uid[frozen], mapper.surfels.means.numpy()[:n][frozen]))
    frame = _static_frames(1, device)[0]
    mapper.step(frame, PointCloudBuilder(W, H, device=device).build(frame))
    n = mapper.surfels.count
    after = dict(zip(mapper.state.uid.numpy()[:n], mapper.surfels.means.numpy()[:n]))
    assert all(u in after and np.array_equal(after[u], m) for u, m in before.items())


def test_frozen_regions_stay_closed_on_revisits(device):
    """Laps over regions that froze: transparent surfels never freeze (they would pile up, one lap's after
    another's), and the surfels inside the regions frozen after the first lap stay within 10 % of their number
    then. (At this size pruning alone keeps that bound; the growth that the closed frozen regions stop shows on
    long low-resolution scans, tools/long_scan.py.)"""
    from warpgs.mapping.surfels import TRANSPARENT

    cfg = _config(12, iterations=10, n_obs=3, eps_gs=10.0)
    frames = list(open_source(cfg.source, device=device))
    mapper, _ = _map(cfg, frames, device)
    assert mapper.frozen_regions

    regions = set(mapper.frozen_regions)  # those of the first lap; more may freeze later

    def inside(regions):
        n = mapper.surfels.count
        flags = mapper.surfels.flags.numpy()[:n]
        assert not np.any((flags & FROZEN != 0) & (flags & TRANSPARENT != 0)), "a transparent surfel froze"
        cells = np.floor(mapper.surfels.means.numpy()[:n] / mapper.region_size).astype(np.int64)
        return sum(tuple(c) in regions for c in cells.tolist())

    first_lap = inside(regions)
    points = PointCloudBuilder(W, H, device=device)
    for _ in range(2):
        for frame in frames:
            mapper.step(frame, points.build(frame))
    assert inside(regions) <= 1.1 * first_lap


def test_convergence_ends_the_iterations_where_the_loss_fell_by_less_than_the_tolerance():
    from warpgs.mapping.fitting import _Convergence

    converged = _Convergence(0.1)
    assert [converged(loss) for loss in (1.0, 0.8, 0.75)] == [False, False, True]  # fell 20 %, then 6 %
    rising = _Convergence(0.1)
    assert [rising(loss) for loss in (0.5, 0.6)] == [False, True]


def test_a_converged_frame_runs_two_blocks_each_ending_on_the_newest_frame(device):
    """mapping.converge_tol 1 takes any fall as too small: each frame stops after its second check, the
    checks' iterations fit the newest frame, and the frame reports the iterations it ran; 0 runs them all."""
    frames = list(open_source(_config(3).source, device=device))
    for tol, expected in ((1.0, 10), (0.0, 30)):
        cfg = _config(3, iterations=30, converge_every=5, converge_tol=tol)
        points = PointCloudBuilder(W, H, device=device)
        mapper = Mapper(cfg, W, H, device=device)
        loaded = []
        load = mapper.keyframes.load

        def recording(ring, slot, *images):
            loaded.append((ring is mapper.keyframes.window, slot))
            return load(ring, slot, *images)

        mapper.keyframes.load = recording
        for frame in frames:
            loaded.clear()
            stats = mapper.step(frame, points.build(frame))
            assert stats.iterations == expected == len(loaded)
            newest = (True, mapper.keyframes.window.newest())
            if tol > 0:
                assert loaded[4] == loaded[9] == newest


def test_the_convergence_checks_fit_the_same_pixels(device):
    """Where iterations fit a coarse grid or full-resolution tiles (a pixel budget below the image), each check
    fits the grid at the first check's offset, so that the checks' losses differ only by the fitting between."""
    cfg = _config(3, iterations=20, converge_every=5, converge_tol=1e-9, pixels_per_iteration=800,
                  coarse_share=0.5)
    points = PointCloudBuilder(W, H, device=device)
    mapper = Mapper(cfg, W, H, device=device)
    assert mapper.coarse is not None
    staged, used = [], []
    stage, use = mapper.coarse.stage_offsets, mapper.coarse.use_staged_offset
    mapper.coarse.stage_offsets = lambda offsets: (staged.append(np.array(offsets)), stage(offsets))[1]
    mapper.coarse.use_staged_offset = lambda i: (used.append(i), use(i))[1]
    checked = 0
    for frame in open_source(cfg.source, device=device):
        used.clear()
        ran = mapper.step(frame, points.build(frame)).iterations
        checks = [i for i in (4, 9, 14, 19) if i < ran]
        assert set(checks) <= set(used)  # on the coarse grid
        assert all(np.array_equal(staged[-1][i], staged[-1][checks[0]]) for i in checks)
        assert len({tuple(o) for o in staged[-1]}) > 1  # the other iterations draw their offsets
        checked += len(checks)
    assert checked >= 4


def test_a_frame_whose_iterations_overflowed_the_tile_keys_sizes_the_next_frames_to_their_need(device):
    """Captured iterations sort a fixed capacity of tile keys, sized from the newest camera. Where it was too
    small (here: told that one key will do), the next frame's holds what the frame's passes needed, measured
    over all of its iterations, not only the last; every pixel is fitted, so a pass needs what its camera sees."""
    cfg = config_from_dict({"source": {"type": "synthetic", "scene": "room", "max_frames": 2,
                                       "intrinsics": CAMERA}, "cpu_threads": 1,
                            "mapping": {"iterations": 6, "pixels_per_iteration": None}})
    frames = list(open_source(cfg.source, device=device))
    points = PointCloudBuilder(W, H, device=device)
    mapper = Mapper(cfg, W, H, device=device)
    assert mapper.raster.parts.count == 1  # (so that the iterations are captured)
    mapper.step(frames[0], points.build(frames[0]))  # (to have surfels: the first frame's iterations start out)
    mapper._key_capacity = 0  # (it keeps the largest capacity so far)
    mapper.raster.tile_keys_needed = lambda *camera: 1
    mapper.step(frames[1], points.build(frames[1]))
    del mapper.raster.tile_keys_needed
    window = mapper.keyframes.window
    needed = max(mapper.raster.tile_keys_needed(mapper.surfels, *window.cameras[slot]) for slot in window.filled())
    assert needed <= mapper._key_capacity <= 2 * needed
