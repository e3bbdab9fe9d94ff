"""Mesh metrics against analytic geometry: a mesh against itself, a 2 cm shift, culling of unseen ground truth;
and the TSDF baseline's fusion where Open3D is installed."""

import numpy as np
import pytest
import trimesh

from warpgs.errors import ConfigError, DataError
from warpgs.eval.evaluate import (VisibilityTracker, depth_sample_distances, edge_topology, measured_ratios,
                                  mesh_metrics, sample_surface, seen_ground_truth)
from warpgs.sources.frame import intrinsics_matrix

SAMPLES = 20_000


def grid_plane(z: float, half: float = 0.5, n: int = 8, normal_sign: float = -1.0):
    """A square (2 half metres wide) in the plane z, as an n x n grid of triangle pairs."""
    u = np.linspace(-half, half, n + 1)
    x, y = np.meshgrid(u, u, indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    if normal_sign > 0:
        faces = faces[:, ::-1]
    return vertices, faces.astype(np.int32)


def merge(*meshes):
    vertices, faces, offset = [], [], 0
    for v, f in meshes:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(faces)


def test_mesh_against_itself_scores_zero(device):
    v, f = grid_plane(1.0)
    m = mesh_metrics(v, f, v, f, samples=SAMPLES, device=device)
    assert m["accuracy_cm"] < 1e-4 and m["completion_cm"] < 1e-4
    for key in ("accuracy_ratio_1cm", "completion_ratio_1cm", "fscore_1cm", "fscore_3cm", "fscore"):
        assert m[key] == 1.0


def test_shift_by_2cm_is_measured_as_2cm(device):
    gt_v, gt_f = grid_plane(1.0)
    v = gt_v + [0.0, 0.0, 0.02]  # along the plane's normal: every point is exactly 2 cm from the other plane
    m = mesh_metrics(v, gt_f, gt_v, gt_f, samples=SAMPLES, device=device)
    assert m["accuracy_cm"] == pytest.approx(2.0, abs=1e-3)
    assert m["completion_cm"] == pytest.approx(2.0, abs=1e-3)
    assert m["accuracy_ratio_1cm"] == 0.0 and m["completion_ratio_1cm"] == 0.0 and m["fscore_1cm"] == 0.0
    assert m["accuracy_ratio_3cm"] == 1.0 and m["completion_ratio_3cm"] == 1.0 and m["fscore"] == 1.0


def test_distances_are_point_to_triangle_not_point_to_sample(device):
    # a coarse reconstruction (2 triangles) of the same square: sample-to-sample distances would not be zero
    gt_v, gt_f = grid_plane(1.0, n=16)
    v, f = grid_plane(1.0, n=1)
    m = mesh_metrics(v, f, gt_v, gt_f, samples=2000, device=device)
    assert m["accuracy_cm"] < 1e-4 and m["completion_cm"] < 1e-4


class _View:
    def __init__(self, depth, K, T_wc):
        self.depth, self.K, self.T_wc = depth, K, T_wc


def _front_camera(z_wall: float, width=32, height=24, focal=20.0):
    """A camera at the origin looking along +z at a wall at z_wall that fills its view (exact depth image)."""
    K = intrinsics_matrix(focal, focal, (width - 1) / 2, (height - 1) / 2)
    return _View(np.full((height, width), z_wall, np.float32), K, np.eye(4))


def test_edge_topology_counts_open_non_manifold_and_flipped_edges():
    tetra = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])  # closed, faces outward
    assert edge_topology(tetra) == {"open_edges": 0, "non_manifold_edges": 0, "inconsistent_edges": 0}
    flipped = tetra.copy()
    flipped[0] = flipped[0, ::-1]  # each of its three edges now runs the same way as its neighbour's
    assert edge_topology(flipped) == {"open_edges": 0, "non_manifold_edges": 0, "inconsistent_edges": 3}
    square = np.array([[0, 1, 2], [0, 2, 3]])
    assert edge_topology(square) == {"open_edges": 4, "non_manifold_edges": 0, "inconsistent_edges": 0}
    book = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # three pages on the spine 0-1
    assert edge_topology(book) == {"open_edges": 6, "non_manifold_edges": 1, "inconsistent_edges": 0}


def test_culling_keeps_only_what_a_camera_saw(device):
    wall = grid_plane(2.0, half=3.0)          # fills the view
    hidden = grid_plane(3.0, half=0.5)        # right behind the wall: occluded
    behind = grid_plane(-1.0, half=0.5)       # behind the camera: outside the frustum
    gt_v, gt_f = merge(wall, hidden, behind)
    view = _front_camera(2.0)
    seen, drawn = seen_ground_truth(gt_v, gt_f, [view], samples=SAMPLES, device=device)
    assert drawn == SAMPLES
    assert np.all(np.abs(seen[:, 2] - 2.0) < 1e-5)  # nothing of the hidden or the rear square
    # of the wall, exactly what the frustum covers: |x| / z < (w/2) / f, |y| / z < (h/2) / f
    x_lim, y_lim = 2.0 * 16 / 20.0, 2.0 * 12 / 20.0
    wall_points = sample_surface(*merge(wall, hidden, behind), SAMPLES, 0)
    on_wall = np.abs(wall_points[:, 2] - 2.0) < 1e-5
    expected = on_wall & (np.abs(wall_points[:, 0]) < x_lim) & (np.abs(wall_points[:, 1]) < y_lim)
    assert len(seen) == pytest.approx(expected.sum(), rel=0.01)
    # a reconstruction of just the visible wall is complete against the culled ground truth only
    rec_v, rec_f = grid_plane(2.0, half=3.0)
    culled = mesh_metrics(rec_v, rec_f, gt_v, gt_f, gt_points=seen, samples=SAMPLES, device=device)
    whole = mesh_metrics(rec_v, rec_f, gt_v, gt_f, samples=SAMPLES, device=device)
    assert culled["completion_ratio"] == 1.0
    assert whole["completion_ratio"] < 0.95


def test_occlusion_tolerance_and_missing_depth(device):
    points = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, 2.04], [0.0, 0.0, 2.2], [0.3, 0.0, 2.0]], np.float32)
    view = _front_camera(2.0)
    view.depth[:, 19] = 0.0  # no sensor depth where the last point projects: u = 15.5 + 20 * 0.3 / 2 = 18.5 -> 19
    tracker = VisibilityTracker(points, device=device, tolerance=0.05)
    tracker.observe(view.depth, view.K, view.T_wc)
    np.testing.assert_array_equal(tracker.visible_points(), points[:2])


def _back_projected(view) -> np.ndarray:
    """Every pixel with depth of a view, in world coordinates, one pixel at a time (the slow reference)."""
    K, T = view.K, view.T_wc
    out = []
    for v in range(view.depth.shape[0]):
        for u in range(view.depth.shape[1]):
            z = float(view.depth[v, u])
            if z > 0:
                ray = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
                out.append(T[:3, :3] @ (z * ray) + T[:3, 3])
    return np.array(out)


def test_measured_ratios_are_the_share_of_points_near_some_depth_sample(device):
    """Against brute-force nearest distances to every back-projected pixel: two views of a wall, one turned
    and moved, each with a block of pixels without depth, searched in batches smaller than one view."""
    first = _front_camera(2.0)
    first.depth[:, :14] = 0.0  # the left of the first view measured nothing
    second = _front_camera(1.5)
    angle = np.radians(20.0)
    second.T_wc = np.eye(4)
    second.T_wc[:3, :3] = [[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]
    second.T_wc[:3, 3] = [0.4, 0.1, 0.2]
    second.depth[10:, :] = 0.0
    samples = np.concatenate([_back_projected(first), _back_projected(second)])
    rng = np.random.default_rng(3)
    points = np.concatenate([samples[rng.integers(0, len(samples), 1000)] + rng.normal(0.0, 0.03, (1000, 3)),
                             rng.uniform([-2.0, -1.5, 1.9], [2.0, 1.5, 2.1], (500, 3))])
    reference = np.min(np.linalg.norm(points[:, None] - samples[None], axis=2), axis=1)
    found = depth_sample_distances(points, [first, second], device=device, batch=500)
    near = reference < 0.05
    assert 0.2 < near.mean() < 0.8  # both kinds are there
    np.testing.assert_allclose(found[near], reference[near], atol=1e-5)
    assert np.all(found[~near] == np.float32(0.05))
    ratios = measured_ratios(points, [first, second], device=device)
    for key, t in (("measured_ratio_1cm", 0.01), ("measured_ratio_3cm", 0.03), ("measured_ratio", 0.05)):
        assert ratios[key] == pytest.approx((reference < t).mean(), abs=1.5 / len(points))


def test_an_incidence_limit_leaves_out_views_along_the_surface(device):
    """Two samples on the wall 2 m ahead, one facing the camera, one on a surface the ray meets at 85 deg: both
    are seen, but only the first by views within 80 deg of its normal."""
    points = np.array([[0.0, 0.0, 2.0], [0.1, 0.0, 2.0]], np.float32)
    grazing = np.radians(85.0)
    normals = np.array([[0.0, 0.0, -1.0], [np.sin(grazing), 0.0, -np.cos(grazing)]], np.float32)
    normals[1] = _rotate_y(normals[1], np.arctan2(0.1, 2.0))  # measured from the ray to that sample
    view = _front_camera(2.0)
    for limit, expected in ((None, points), (80.0, points[:1]), (86.0, points)):
        tracker = VisibilityTracker(points, device=device, normals=normals, max_incidence_deg=limit)
        tracker.observe(view.depth, view.K, view.T_wc)
        np.testing.assert_array_equal(tracker.visible_points(), expected)
    with pytest.raises(ValueError, match="normals"):
        VisibilityTracker(points, device=device, max_incidence_deg=80.0)


def _rotate_y(v, angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]], np.float32)


def _plate_view():
    """The front camera's view of a 60 cm square plate 2 m ahead, centred on its axis, before a wall at 3 m."""
    view = _front_camera(2.0)
    x = (np.arange(32) - 15.5) / 20.0  # x / z and y / z of each pixel's ray
    y = (np.arange(24) - 11.5) / 20.0
    on_plate = (np.abs(y)[:, None] * 2.0 < 0.3) & (np.abs(x)[None, :] * 2.0 < 0.3)
    view.depth = np.where(on_plate, 2.0, 3.0).astype(np.float32)
    return view


def test_line_of_sight_culling_hides_the_far_side_of_a_thin_plate(device):
    """A 2 cm plate (front face at z = 2.0, back face at z = 2.02) and a wall at z = 3: the depth test with its
    5 cm tolerance counts the plate's back face as seen, a ray cast against the ground truth does not; both
    see the front face and the wall around the plate."""
    front, back, wall = grid_plane(2.0, half=0.3), grid_plane(2.02, half=0.3), grid_plane(3.0, half=3.0)
    gt_v, gt_f = merge(front, back, wall)
    view = _plate_view()
    by_depth, _ = seen_ground_truth(gt_v, gt_f, [view], samples=SAMPLES, device=device)
    by_ray, _ = seen_ground_truth(gt_v, gt_f, [view], samples=SAMPLES, device=device, culling="line_of_sight")
    back_face = lambda p: np.abs(p[:, 2] - 2.02) < 1e-5  # noqa: E731
    front_face = lambda p: np.abs(p[:, 2] - 2.0) < 1e-5  # noqa: E731
    assert back_face(by_depth).sum() > 100 and back_face(by_ray).sum() == 0
    assert front_face(by_ray).sum() == pytest.approx(front_face(by_depth).sum(), rel=0.02)
    wall_seen = np.abs(by_ray[:, 2] - 3.0) < 1e-5
    assert wall_seen.sum() > 100 and np.all(np.maximum(np.abs(by_ray[wall_seen, 0]), np.abs(by_ray[wall_seen, 1]))
                                            > 0.3 * 1.5 - 0.05)  # none behind the plate's shadow
    with pytest.raises(ValueError, match="culling"):
        seen_ground_truth(gt_v, gt_f, [view], samples=10, device=device, culling="frustum")


def _facing(mesh, z_sign):
    """The mesh with its faces turned so that their normals point along z_sign * z."""
    v, f = mesh
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    return v, np.where((n[:, 2] * z_sign > 0)[:, None], f, f[:, ::-1])


def test_front_facing_culling_leaves_out_the_back_of_a_plate(device):
    """The 2 cm plate of the test above, its faces oriented outwards (front towards the camera, back away) and
    the wall's towards the camera: the depth test counts the back face as seen, within its tolerance of the
    front; counting only views from the front leaves it out and keeps the rest."""
    front = _facing(grid_plane(2.0, half=0.3), -1.0)
    back = _facing(grid_plane(2.02, half=0.3), 1.0)
    wall = _facing(grid_plane(3.0, half=3.0), -1.0)
    gt_v, gt_f = merge(front, back, wall)
    view = _plate_view()
    both, _ = seen_ground_truth(gt_v, gt_f, [view], samples=SAMPLES, device=device)
    ahead, _ = seen_ground_truth(gt_v, gt_f, [view], samples=SAMPLES, device=device, front_facing=True)
    back_face = np.abs(both[:, 2] - 2.02) < 1e-5
    assert back_face.sum() > 100
    np.testing.assert_array_equal(ahead, both[~back_face])
    # turned inside out, only the back face has the camera in front of it
    flipped, _ = seen_ground_truth(gt_v, gt_f[:, ::-1], [view], samples=SAMPLES, device=device, front_facing=True)
    assert len(flipped) > 100 and np.all(np.abs(flipped[:, 2] - 2.02) < 1e-5)
    with pytest.raises(ValueError, match="normals"):
        VisibilityTracker(both, device=device, front_facing=True)


def test_baseline_tsdf_fuses_a_wall_at_the_right_place():
    pytest.importorskip("open3d", reason="Open3D not installed (optional baseline: pip install open3d-cpu==0.19.0)")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
    from baseline_tsdf import TsdfFusion, render_mesh

    view = _front_camera(1.0, width=48, height=36, focal=30.0)
    fusion = TsdfFusion(voxel=0.02)
    fusion.integrate(np.full((36, 48, 3), 0.5, np.float32), view.depth, view.K, view.T_wc)
    vertices, faces, colors = fusion.mesh()
    assert len(faces) > 0
    assert np.abs(vertices[:, 2] - 1.0).max() < 0.011  # the zero crossing, to half a voxel
    np.testing.assert_allclose(colors, 0.5, atol=0.01)
    rgb = render_mesh(vertices, faces, colors, view.K, view.T_wc, 48, 36, "cpu")
    covered = rgb.sum(-1) > 0
    assert covered.mean() > 0.9
    np.testing.assert_allclose(rgb[covered], 0.5, atol=0.01)


def _tools():
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))


def test_held_out_frames_are_every_nth_after_the_first_n_minus_one():
    _tools()
    from scene_args import is_held_out

    assert [i for i in range(20) if is_held_out(i, 8)] == [7, 15]
    assert not any(is_held_out(i, 0) for i in range(20))


def test_bench_writes_a_complete_record_on_a_tiny_scene(tmp_path):
    _tools()
    import json

    import bench

    out = tmp_path / "bench"
    assert bench.main(["--scene", "room", "--device", "cpu", "--frames", "4", "--width", "48", "--iterations", "2",
                       "--holdout", "4", "--warmup", "1", "--out", str(out)]) == 0
    record = json.loads((out / "bench.json").read_text())
    assert record["settings"]["frames"] == 3 and record["settings"]["held_out"] == 1
    assert record["settings"]["width"] == 48 and record["settings"]["height"] == 36
    assert (record["settings"]["past_frames"], record["settings"]["past_share"]) == (64, 0.3)
    assert {"optimise", "mesh", "store_update", "points"} <= set(record["stage_ms_median"])
    store = record["store_update_median"]
    assert {"sites", "context", "faces_built", "band_faces"} <= set(store) and store["context"] > 0
    assert record["fps"] > 0 and record["mesh_mb"] == pytest.approx((out / "mesh.ply").stat().st_size / 2**20)
    assert 0.0 <= record["completion_ratio"] <= 1.0 and np.isfinite(record["heldout_psnr"])
    mesh = trimesh.load(out / "mesh.ply", process=False)  # the mesh a run writes: the chunks and their margin
    assert record["margin_triangles"] > 0 and record["margin_triangles"] % 2 == 0  # two per open edge
    assert len(mesh.faces) == record["triangles"] + record["hole_triangles"] + record["margin_triangles"]
    open_edges = len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))
    assert record["mesh_open_edges"] == open_edges > 0
    assert record["mesh_non_manifold_edges"] == 0 and record["mesh_inconsistent_edges"] == 0
    saved = np.load(out / "heldout.npz")
    assert saved["render"].shape == (1, 36, 48, 3) and saved["index"].tolist() == [3]
    frames = json.loads((out / "frames.json").read_text())  # per mapped frame, and their plot
    assert [f["frame"] for f in frames] == [0, 1, 2] and frames[-1]["triangles"] == record["triangles"]
    assert all(f["ms"] > 0 and f["fps"] == pytest.approx(1e3 / f["ms"]) and f["host_rss_mb"] > 0 for f in frames)
    assert (out / "frames.png").stat().st_size > 1000
    assert record["settings"]["tile"] == 8  # the CPU's
    # the finishing of that mesh timed again: the same hole and margin faces as the run made
    import bench_finish

    finish = tmp_path / "finish.json"
    assert bench_finish.main(["--run", str(out), "--runs", "1", "--warmup", "0", "--json", str(finish)]) == 0
    timing = json.loads(finish.read_text())
    assert (timing["hole_faces"], timing["margin_faces"]) == (record["hole_triangles"], record["margin_triangles"])
    assert set(timing["median_ms"]) == {"open_edges", "holes", "margin", "wp_mesh"} and timing["total_ms"] > 0
    # the mesh file scored again, the culling recomputed from the same frames, gives the same figures
    import score

    again = tmp_path / "again.json"
    assert score.main(["--mesh", str(out / "mesh.ply"), "--scene", "room", "--frames", "4", "--width", "48",
                          "--holdout", "4", "--device", "cpu", "--json", str(again)]) == 0
    rescored = json.loads(again.read_text())
    for key in ("completion_cm", "completion_ratio", "ground_truth_seen_fraction", "measured_ratio"):
        assert rescored[key] == pytest.approx(record[key], rel=1e-6)
    # a stricter culling sees less, and the record names it
    assert score.main(["--mesh", str(out / "mesh.ply"), "--scene", "room", "--frames", "4", "--width", "48",
                          "--holdout", "4", "--device", "cpu", "--front-facing", "--tolerance", "0.02",
                          "--json", str(again)]) == 0
    strict = json.loads(again.read_text())
    assert strict["front_facing"] is True and strict["culling_tolerance_m"] == 0.02
    assert 0 < strict["ground_truth_seen_fraction"] < record["ground_truth_seen_fraction"]
    with pytest.raises(SystemExit) as exit_info:
        score.main(["--mesh", str(out / "mesh.ply"), "--scene", "room", "--tolerance", "0"])
    assert exit_info.value.code == 2


def test_bench_scores_the_mapped_frames_beside_each_held_out_one(tmp_path):
    """--neighbour-views: with every 3rd of 7 frames held out (positions 2 and 5), the mapped frames 1, 3, 4 and 6
    are scored too, each once, from the final map: views it was fitted to, so no worse than those it was not."""
    _tools()
    import json

    import bench

    out = tmp_path / "bench"
    assert bench.main(["--scene", "room", "--device", "cpu", "--frames", "7", "--width", "48", "--iterations", "3",
                       "--holdout", "3", "--neighbour-views", "--out", str(out)]) == 0
    record = json.loads((out / "bench.json").read_text())
    assert np.load(out / "neighbour.npz")["index"].tolist() == [1, 3, 4, 6]
    assert np.load(out / "heldout.npz")["index"].tolist() == [2, 5]
    assert record["neighbour_views"] == 4 and record["neighbour_psnr"] > record["heldout_psnr"]


def test_eight_bit_renders_score_as_the_run_did_and_fill_a_record_s_missing_figures(tmp_path):
    """bench.py --renders-8bit keeps the held-out views as 8-bit images; tools/score.py scores them to within the
    rounding of the run's own figures and, with --into, adds to a record the figures it lacks (as a record from a
    machine without LPIPS weights), keeping those it has."""
    _tools()
    import json

    import bench
    import score

    out = tmp_path / "bench"
    assert bench.main(["--scene", "room", "--device", "cpu", "--frames", "4", "--width", "48", "--iterations", "2",
                       "--holdout", "4", "--warmup", "1", "--renders-8bit", "--out", str(out)]) == 0
    saved = np.load(out / "heldout.npz")
    assert saved["render"].dtype == saved["target"].dtype == np.uint8
    run = json.loads((out / "bench.json").read_text())
    lacking = {**run, "heldout_psnr": None, "note": "from a GPU machine"}
    (tmp_path / "record.json").write_text(json.dumps(lacking))
    assert score.main(["--renders", str(out / "heldout.npz"), "--into", str(tmp_path / "record.json")]) == 0
    filled = json.loads((tmp_path / "record.json").read_text())
    assert filled["heldout_psnr"] == pytest.approx(run["heldout_psnr"], abs=0.1)  # (8-bit rounding)
    assert filled["heldout_ssim"] == run["heldout_ssim"]  # kept
    assert filled["note"].startswith("from a GPU machine; heldout_psnr") and "8 bits" in filled["note"]
    with pytest.raises(ConfigError, match="--into: needs --renders"):
        score.main(["--into", str(tmp_path / "record.json")])


def test_bench_writes_the_aligned_poses_and_the_baseline_reads_them(tmp_path):
    """With mapping.align_poses bench.py writes where each frame was mapped or rendered (poses.npz); the
    baseline's --poses reads such a file, and names a file that is not one."""
    _tools()
    import bench
    from baseline_tsdf import _read_poses

    out = tmp_path / "bench"
    assert bench.main(["--scene", "room", "--device", "cpu", "--frames", "4", "--width", "48", "--iterations", "2",
                       "--holdout", "4", "--set", "mapping.align_poses=true", "--out", str(out)]) == 0
    poses = _read_poses(str(out / "poses.npz"))
    assert sorted(poses) == [0, 1, 2, 3] and all(T.shape == (4, 4) for T in poses.values())
    np.testing.assert_array_equal(poses[0][3], [0, 0, 0, 1])
    (tmp_path / "bad.npz").write_bytes(b"not an archive")
    with pytest.raises(DataError, match="bad.npz: not an .npz of frame index and T_wc poses"):
        _read_poses(str(tmp_path / "bad.npz"))


def test_bench_reports_the_live_allocations_every_n_frames(tmp_path):
    """--allocations: Warp's tracker lists the map's arrays by call site, here the surfels' parameters."""
    _tools()
    import bench

    out = tmp_path / "bench"
    assert bench.main(["--scene", "room", "--device", "cpu", "--frames", "4", "--width", "48", "--iterations", "1",
                       "--allocations", "2", "--out", str(out)]) == 0
    reports = (out / "allocations.txt").read_text().split("# after mapped frame ")[1:]
    assert [r.split(" ")[0] for r in reports] == ["2", "4"]
    assert all("Live cpu allocations" in r and "surfels.py" in r for r in reports)


def test_bench_sets_the_coarse_grid_s_tile_where_there_is_a_grid(tmp_path, capsys):
    """--coarse-tile: 48x36 pixels over a budget of 400 fit a grid of every 3rd pixel, rasterized in 4-pixel tiles;
    within the budget there is no grid, and the option is an error."""
    _tools()
    import json

    import bench

    out = tmp_path / "bench"
    common = ["--scene", "room", "--device", "cpu", "--frames", "3", "--width", "48", "--iterations", "2"]
    assert bench.main([*common, "--set", "mapping.pixels_per_iteration=400", "--coarse-tile", "4",
                       "--out", str(out)]) == 0
    settings = json.loads((out / "bench.json").read_text())["settings"]
    assert (settings["tile"], settings["coarse_tile"]) == (8, 4)
    with pytest.raises(SystemExit) as exit_info:
        bench.main([*common, "--coarse-tile", "4", "--out", str(tmp_path / "none")])
    assert exit_info.value.code == 2 and "no coarse grid" in capsys.readouterr().err


def test_bench_gpu_activity_needs_a_cuda_device(tmp_path, capsys):
    _tools()
    import bench

    with pytest.raises(SystemExit) as exit_info:
        bench.main(["--scene", "room", "--device", "cpu", "--out", str(tmp_path), "--gpu-activity", "a.json"])
    assert exit_info.value.code == 2 and "needs a CUDA device" in capsys.readouterr().err


def test_results_table_rows_and_document_update(tmp_path):
    _tools()
    import json

    import results

    base = {"settings": {"width": 160, "height": 120, "frames": 27, "held_out": 3, "stride": 3}, "device": "cpu",
            "commit": "abc1234", "command": "python tools/bench.py --scene room"}
    paths = []
    for name, record in (("a", {"scene": "room", "method": "open3d_tsdf_1cm", "accuracy_cm": 0.63, "fps": 9.5}),
                         ("b", {"scene": "room", "method": "warpgs", "accuracy_cm": 0.0181, "heldout_psnr": 21.3,
                                "stage_ms_median": {"optimise": 3565.5}}),
                         ("c", {"scene": "room", "method": "warpgs", "accuracy_cm": 0.0123, "culling": "line_of_sight",
                                "settings": {**base["settings"], "width": 640, "height": 480, "past_frames": 64,
                                             "past_share": 0.3}})):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps({**base, **record}))
    text = results.tables(results.load_records(paths))
    mesh_table = text.split("**Held-out")[0]
    mesh_rows = [line for line in mesh_table.splitlines() if line.startswith("| room ")]
    # by image size, then warpgs before the baseline; the Scene column names the image size and the stride
    assert mesh_rows[0].startswith("| room 160x120, stride 3 | warpgs (cpu) | 0.02 |")
    assert mesh_rows[1].startswith("| room 160x120, stride 3 | open3d_tsdf_1cm (cpu) | 0.63 |")
    assert mesh_rows[2].startswith("| room 640x480, stride 3 | warpgs (cpu) | 0.01 |")
    assert "| room 160x120, stride 3 | warpgs (cpu) | 21.30 |" in text and "3565.5" in text
    assert "`python tools/bench.py --scene room`" in text
    assert text.count("culling: line of sight") == 1  # only the record that says so; older ones used the depth test
    assert text.count("64 past frames at 30 %") == 1
    doc = tmp_path / "RESULTS.md"
    doc.write_text(f"intro\n\n{results.BEGIN}\nold\n{results.END}\n\noutro\n")
    results.update_document(doc, text)
    updated = doc.read_text()
    assert updated.startswith("intro") and updated.rstrip().endswith("outro") and "old" not in updated
    assert text in updated


def test_results_labels_name_the_settings_that_tell_rows_apart(tmp_path):
    _tools()
    import json

    import results

    settings = {"width": 160, "height": 120, "frames": 79, "held_out": 11, "stride": 1, "iterations": 50, "tile": 8}
    paths = []
    for name, record in (("cpu", {"method": "warpgs", "device": "cpu", "settings": settings,
                                  "note": "scene file: room with mapping.add_spacing 0.015"}),
                         ("gpu", {"method": "warpgs", "device": "cuda:0 (NVIDIA H200)",
                                  "settings": {**settings, "tile": 16}}),
                         ("short", {"method": "warpgs", "device": "cpu",
                                    "settings": {**settings, "frames": 30, "held_out": 4, "width": 640,
                                                 "height": 480}}),
                         ("tsdf", {"method": "open3d_tsdf_1cm", "device": "cpu",
                                   "settings": {**settings, "voxel_m": 0.01, "tile": None}})):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps({"scene": "room", "accuracy_cm": 0.04, "commit": "abc1234",
                                         "command": "python tools/bench.py", **record}))
    rows = [line for line in results.tables(results.load_records(paths)).split("**Held-out")[0].splitlines()
            if line.startswith("| room")]
    # the two warpgs rows at 160x120 differ only in their tiles; the 640x480 row and the baseline have no twin
    assert [row.split(" | ")[0] for row in rows] == ["| room 160x120, 8 px tiles", "| room 160x120, 16 px tiles",
                                                    "| room 160x120", "| room 640x480"]
    made = results.tables(results.load_records(paths)).split("**How each row was made**")[1]
    assert made.count("scene file: room with mapping.add_spacing 0.015") == 1 and made.count("16 px tiles") == 2


def test_records_name_the_commit_given_for_a_copied_tree(monkeypatch):
    _tools()
    import tool_runs

    monkeypatch.setenv("WARPGS_COMMIT", "0123abc")
    assert tool_runs.git_commit() == "0123abc"
    monkeypatch.delenv("WARPGS_COMMIT")
    assert tool_runs.git_commit() != "0123abc"


def test_tools_override_scene_settings_and_the_config_checks_them():
    _tools()
    import argparse

    import scene_args

    from warpgs.errors import ConfigError

    parser = argparse.ArgumentParser()
    scene_args.add_scene_arguments(parser)
    args = parser.parse_args(["--scene", "room", "--set", "mapping.pixels_per_iteration=40000",
                              "--set", "meshing.overlap=true"])
    cfg = scene_args.load_scene(args)
    assert cfg.mapping.pixels_per_iteration == 40000 and cfg.meshing.overlap is True
    with pytest.raises(ConfigError, match="pixels_per_iteration"):
        scene_args.load_scene(parser.parse_args(["--scene", "room", "--set", "mapping.pixels_per_iteration=-3"]))
    with pytest.raises(SystemExit):  # argparse's own one-line usage error
        parser.parse_args(["--scene", "room", "--set", "pixels_per_iteration=3"])


def test_summaries_agree_within_the_tolerances_and_name_what_differs(tmp_path, capsys):
    _tools()
    import json

    import summaries_agree

    first = {"surfels": 1000, "triangles": 2000, "psnr": 36.1, "completion_ratio": 0.999}
    near = {"surfels": 1040, "triangles": 1950, "psnr": 35.9, "completion_ratio": 0.9985}
    far = {**near, "triangles": 2200}
    paths = []
    for name, summary in (("a", first), ("b", near), ("c", far)):
        paths.append(tmp_path / f"{name}.json")
        paths[-1].write_text(json.dumps(summary))
    assert summaries_agree.main([str(paths[0]), str(paths[1])]) == 0
    assert summaries_agree.main([str(paths[0]), str(paths[2])]) == 1
    assert "triangles" in [line.split()[0] for line in capsys.readouterr().out.splitlines() if "DIFFER" in line]
    assert summaries_agree.main([str(paths[0]), str(tmp_path / "missing.json")]) == 2
