"""The embeddable API on a few tiny frames of the synthetic room, checked against the room's ground truth
(floor at z = 0) and the input frames."""

import itertools
import subprocess
import sys

import numpy as np
import pytest
import warp as wp
from conftest import DEVICES

import warpgs
from warpgs.eval.evaluate import warp_mesh

FLOOR_FRAMES = range(12, 16)  # frames of the room's trajectory that look down at the floor


def tiny_config(device: str, *, width: int = 64, iterations: int = 5, frames: int = FLOOR_FRAMES.stop,
                output: dict | None = None) -> warpgs.Config:
    """The synthetic room at width x 3/4 width pixels (the default camera's field of view), few iterations,
    the first `frames` frames of its trajectory; `output`: the scene file's output section."""
    height = width * 3 // 4
    focal = 130.0 * width / 160.0
    return warpgs.config_from_dict({
        "source": {"type": "synthetic", "scene": "room", "max_frames": frames,
                   "intrinsics": {"width": width, "height": height, "fx": focal, "fy": focal,
                                  "cx": (width - 1) / 2, "cy": (height - 1) / 2}},
        "mapping": {"iterations": iterations}, "output": output or {}, "device": device}, "tiny room")


@pytest.fixture(scope="module", params=DEVICES)
def mapped(request):
    """(reconstructor, frames, deltas, ground-truth mesh) after mapping the floor frames; shared by the tests
    of this module because mapping is the slow part (once per device, as the `device` fixture would)."""
    cfg = tiny_config(request.param)
    source = warpgs.open_source(cfg.source, device=request.param)
    frames = list(itertools.islice(source, FLOOR_FRAMES.start, FLOOR_FRAMES.stop))
    rec = warpgs.Reconstructor(cfg, device=request.param)
    deltas = [rec.step(frame) for frame in frames]
    return rec, frames, deltas, source.ground_truth_mesh()


@wp.kernel(enable_backward=False)
def first_hit_below(mesh: wp.uint64, starts: wp.array(dtype=wp.vec3), hit_z: wp.array(dtype=float)):
    """What a simulation would do with the mesh: a ray straight down from each start; nan where it misses."""
    i = wp.tid()
    q = wp.mesh_query_ray(mesh, starts[i], wp.vec3(0.0, 0.0, -1.0), 10.0)
    hit_z[i] = wp.nan
    if q.result:
        hit_z[i] = starts[i][2] - q.t


def heights_below(mesh: wp.Mesh, starts: np.ndarray) -> np.ndarray:
    out = wp.empty(len(starts), dtype=float, device=mesh.device)
    wp.launch(first_hit_below, dim=len(starts), device=mesh.device,
              inputs=[mesh.id, wp.array(starts, dtype=wp.vec3, device=mesh.device), out])
    return out.numpy()


def test_import_is_light():
    code = "import sys, warpgs; print(sorted(m for m in ('warp', 'pxr', 'pyvista', 'trimesh') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"
    assert set(warpgs.__all__) >= {"Reconstructor", "MeshDelta", "Config", "load_config", "config_from_dict",
                                   "Frame", "open_source", "SurfelCloud", "MeshChunk", "ConfigError", "DataError"}
    with pytest.raises(AttributeError):
        warpgs.NoSuchName  # noqa: B018


def test_the_library_prints_nothing_of_warp_s_own():
    """A reconstruction in a fresh process prints neither Warp's banner, its module-load lines nor (without a GPU)
    its note that no CUDA driver was found, on stdout or stderr."""
    code = ("import warpgs\n"
            "cfg = warpgs.load_config('room', {'source.max_frames': 1, 'mapping.iterations': 1, 'source.intrinsics':"
            " {'width': 32, 'height': 24, 'fx': 26, 'fy': 26, 'cx': 15.5, 'cy': 11.5}})\n"
            "rec = warpgs.Reconstructor(cfg, device='auto')\n"
            "for frame in warpgs.open_source(cfg.source, device=rec.device):\n"
            "    rec.step(frame)\n"
            "rec.mesh()\n"
            "print('mapped')\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout == "mapped\n" and done.stderr == ""


def test_step_returns_mesh_deltas_that_cover_the_mesh(mapped):
    rec, _, deltas, _ = mapped
    assert all(isinstance(d, warpgs.MeshDelta) for d in deltas)
    touched = set().union(*(set(d.added) | set(d.changed) for d in deltas))
    assert set(cid for cid in rec.store.chunk_ids() if len(rec.store.chunk(cid).faces)) <= touched


def test_mesh_ray_from_above_hits_the_floor(mapped):
    """The triangulation itself, without the boundary margin: that one carries open edges out by about half a
    spacing (several centimetres at this resolution), past the tops' rims, by design (tests/test_margin.py)."""
    rec, _, _, (gt_vertices, gt_faces) = mapped
    assert isinstance(rec.mesh(), wp.Mesh)
    assert rec.mesh().indices.shape[0] == 3 * len(rec.store.finished_mesh().faces) > 3 * rec.counts()["triangles"]
    vertices, faces, _, _ = rec.store.mesh()
    mesh = warp_mesh(vertices, faces, rec.device)
    # A 2 cm grid of rays from 1 m over the room's floor (4 x 3 m); keep those whose ground-truth hit is
    # the floor, and is for rays 1 cm to either side too (nothing of the room between 1 m and the floor there,
    # and no wall or box side within the millimetres the mesh may lie off it).
    x, y = np.meshgrid(np.arange(-1.95, 1.95, 0.02), np.arange(-1.45, 1.45, 0.02))
    starts = np.stack([x.ravel(), y.ravel(), np.ones(x.size)], axis=1).astype(np.float32)
    gt = wp.Mesh(points=wp.array(gt_vertices.astype(np.float32), dtype=wp.vec3, device=mesh.device),
                 indices=wp.array(gt_faces.astype(np.int32).ravel(), dtype=wp.int32, device=mesh.device))
    on_floor = np.ones(len(starts), bool)
    for shift in ((0.0, 0.0), (0.01, 0.0), (-0.01, 0.0), (0.0, 0.01), (0.0, -0.01)):
        on_floor &= np.abs(heights_below(gt, starts + np.float32([*shift, 0.0]))) < 1e-4
    hits = heights_below(mesh, starts)[on_floor]
    hits = hits[np.isfinite(hits)]
    assert len(hits) > 100
    assert np.all(np.abs(hits) < 0.01), f"{np.sum(np.abs(hits) >= 0.01)} of {len(hits)} rays hit off the floor"


def test_render_gives_the_shapes_asked_for_and_the_training_depth(mapped):
    rec, frames, _, _ = mapped
    frame = frames[-1]
    rgb, depth = rec.render(frame.T_wc, frame.K * [[0.5], [0.5], [1]], 33, 17)
    assert rgb.shape == (17, 33, 3) and depth.shape == (17, 33)
    assert rgb.dtype == np.float32 and depth.dtype == np.float32
    rgb, depth = rec.render(frame.T_wc, frame.K, frame.width, frame.height)
    assert rgb.shape == frame.rgb.shape and depth.shape == frame.depth.shape
    assert rgb.min() >= 0.0 and rgb.max() <= 1.0
    both = (depth > 0) & (frame.depth > 0)
    assert both.mean() > 0.9
    assert np.median(np.abs(depth[both] - frame.depth[both])) < 0.01
    assert np.mean(np.abs(rgb - frame.rgb)) < 0.1


def test_surfels_view_matches_the_counts(mapped):
    rec, _, _, _ = mapped
    cloud = rec.surfels()
    assert isinstance(cloud, warpgs.SurfelCloud)
    assert len(cloud) == rec.counts()["surfels"] > 0
    for name, width in (("positions", 3), ("rotations", 4), ("scales", 3), ("colors", 3)):
        assert getattr(cloud, name).shape == (len(cloud), width)
    assert cloud.opacities.shape == (len(cloud),)
    np.testing.assert_allclose(np.linalg.norm(cloud.rotations, axis=1), 1.0, atol=1e-4)


def test_frames_of_another_size_are_refused(mapped):
    rec, frames, _, _ = mapped
    frame = frames[0]
    small = warpgs.Frame(frame.index, frame.timestamp, frame.rgb[:-2], frame.depth[:-2], frame.K, frame.T_wc)
    with pytest.raises(warpgs.FrameError, match="scan started at"):
        rec.step(small)


def test_chunks_freeze_only_once_no_live_region_is_within_reach():
    """A frozen region's mesh chunk stays editable while a region next to it still holds optimised surfels
    (their changes rebuild faces up to MeshStore.edit_reach around them), and freezes once none does."""
    rec = warpgs.Reconstructor(tiny_config("cpu"), device="cpu")
    x, y = np.meshgrid(np.arange(0.02, 3.0, 0.04), np.arange(0.02, 1.0, 0.04))
    points = np.stack([x.ravel(), y.ravel(), np.full(x.size, 0.5)], axis=1)
    rec.store.update(np.arange(len(points)), points, np.tile([0.0, 0.0, 1.0], (len(points), 1)),
                     np.full(points.shape, 0.5))
    assert rec.config.meshing.chunk_size == 1.0 and rec.store.edit_reach < 1.0  # one cube each way is enough
    chunk = {cell: int(rec.store.chunk_ids_at([np.add(cell, 0.5)], create=False)[0]) for cell in
             ((0, 0, 0), (1, 0, 0), (2, 0, 0))}
    assert min(chunk.values()) >= 0 and all(len(rec.store.chunk(c).faces) for c in chunk.values())
    rec._freeze_chunks({(1, 0, 0), (2, 0, 0)}, live={(0, 0, 0)})
    assert rec.store.frozen == {chunk[(2, 0, 0)]}
    rec._freeze_chunks({(1, 0, 0), (2, 0, 0)}, live=set())
    assert rec.store.frozen == {chunk[(1, 0, 0)], chunk[(2, 0, 0)]}
