"""Mesh accuracy and completion as the RGB-D reconstruction literature computes them (NICE-SLAM, RTG-SLAM).

Both meshes are sampled uniformly by area (200,000 points each by default). Accuracy: mean distance from
the reconstruction's samples to the ground-truth mesh; completion: mean distance from the ground-truth
samples to the reconstruction; both in cm. Ratios are the fractions of those distances below 1, 3 and 5 cm;
the F-score at a threshold is the harmonic mean of the two ratios there. Distances are exact
point-to-triangle distances (wp.Mesh closest-point queries), not sample-to-sample nearest neighbours, so a
mesh scored against itself gives exactly zero.

Ground truth that no camera saw would count as incomplete for every method; it is culled first. A
ground-truth sample is kept when at least one frame saw it: it lies in front of that camera, projects inside
its image (frustum test), and its depth along the optical axis agrees with the frame's depth at its pixel
to within `tolerance` (5 cm; occlusion test: a point behind the visible surface, or where the sensor gave
no depth, is not seen). `culling="line_of_sight"` instead casts a ray from the camera to the point against
the ground-truth mesh (hidden where a surface crosses it more than 5 mm before the point): exact, where the
depth test counts the far side of objects thinner than its tolerance as seen. See `VisibilityTracker` and
`seen_ground_truth`. `max_incidence_deg` (either test) also requires the seeing frame to view the surface
at most that obliquely: at 160x120 px a surface seen edge-on (88 deg) spans less than a pixel, and what a
method makes of it there measures its interpolation, not what the sensor saw. `front_facing` (either test)
counts only frames in front of the surface (the ground truth's faces oriented outwards): the depth test also
takes the back of a box's top or side for seen where it lies within the tolerance of the front edge's depth.
The reconstruction is not culled: surface it adds where the ground truth has none lowers its accuracy.

What the frames measured bounds what a method can complete from them: `measured_ratios` gives, for the seen
ground truth, the share within 1, 3 and 5 cm of some depth sample (a pixel with depth, back-projected) of those
frames: the completion ratios of the raw measurements. The depth test counts as seen points that no pixel
landed near (a box's side seen edge-on, its top just behind the front edge); a method covers them only by
carrying surface beyond its measurements, as TSDF fusion's truncation band does.

`edge_topology` says how clean a mesh is, whatever the truth: its open edges (one face), edges with three or
more faces (non-manifold), and edges whose two faces use them in the same direction (flipped orientation).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ..kernels import evaluate as evaluate_kernels

__all__ = ["sample_surface", "distance_to_mesh", "warp_mesh", "VisibilityTracker", "seen_ground_truth", "mesh_metrics",
           "measured_ratios", "edge_face_counts", "edge_topology", "THRESHOLDS_CM", "GT_SAMPLES", "CULLING"]

THRESHOLDS_CM = (1.0, 3.0, 5.0)
GT_SAMPLES = 200_000


def _suffix(threshold_cm: float) -> str:
    """The record key's suffix of a ratio at this threshold: none at 5 cm (the usual ratio), else "_1cm" etc."""
    return "" if threshold_cm == 5.0 else f"_{threshold_cm:g}cm"


def edge_face_counts(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(undirected edges (E, 2), smaller vertex first; faces per edge; how many of them run it from the smaller
    vertex to the larger) of (F, 3) faces."""
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    edges, inverse, counts = np.unique(np.sort(directed, axis=1), axis=0, return_inverse=True, return_counts=True)
    forward = np.bincount(inverse.ravel(), weights=directed[:, 0] < directed[:, 1], minlength=len(edges))
    return edges, counts, forward.astype(np.int64)


def edge_topology(faces: np.ndarray) -> dict[str, int]:
    """open_edges (one face), non_manifold_edges (three or more), inconsistent_edges (two faces that run the edge
    the same way: one of them is flipped) of (F, 3) faces."""
    _, counts, forward = edge_face_counts(faces)
    return {"open_edges": int((counts == 1).sum()), "non_manifold_edges": int((counts > 2).sum()),
            "inconsistent_edges": int(((counts == 2) & (forward != 1)).sum())}


def sample_surface(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0, *,
                   with_normals: bool = False):
    """`count` points uniformly distributed over the mesh surface (area-weighted), Nx3 float32; with_normals:
    (points, the unit normals of the faces they lie on)."""
    v = np.asarray(vertices, np.float64)
    tri = v[np.asarray(faces, np.int64)].reshape(-1, 3, 3)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    if len(tri) == 0 or area.sum() <= 0:
        empty = np.zeros((0, 3), np.float32)
        return (empty, empty) if with_normals else empty
    rng = np.random.default_rng(seed)
    face = rng.choice(len(tri), size=count, p=area / area.sum())
    r1, r2 = rng.random(count), rng.random(count)
    s = np.sqrt(r1)
    a, b, c = 1 - s, s * (1 - r2), s * r2
    t = tri[face]
    points = (a[:, None] * t[:, 0] + b[:, None] * t[:, 1] + c[:, None] * t[:, 2]).astype(np.float32)
    if not with_normals:
        return points
    return points, (cross[face] / (2.0 * area[face])[:, None]).astype(np.float32)


def warp_mesh(vertices, faces, device) -> wp.Mesh:
    """(V, 3) vertices and (F, 3) faces as a wp.Mesh on `device` (for point and ray queries)."""
    return wp.Mesh(points=wp.array(np.asarray(vertices, np.float32), dtype=wp.vec3, device=device),
                   indices=wp.array(np.asarray(faces, np.int32).reshape(-1), dtype=wp.int32, device=device))


def distance_to_mesh(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *, device=None,
                     max_distance: float = 10.0) -> np.ndarray:
    """Unsigned distance in metres from each point to the mesh (max_distance where farther or no mesh)."""
    points = np.asarray(points, np.float32).reshape(-1, 3)
    if len(faces) == 0:
        return np.full(len(points), max_distance, np.float32)
    mesh = warp_mesh(vertices, faces, device)
    out = wp.zeros(len(points), dtype=float, device=mesh.device)
    if len(points):
        wp.launch(evaluate_kernels.distance_to_mesh, dim=len(points), device=mesh.device,
                  inputs=[mesh.id, wp.array(points, dtype=wp.vec3, device=mesh.device), max_distance, out])
    return out.numpy()


CULLING = ("depth", "line_of_sight")
TOLERANCE = {"depth": 0.05, "line_of_sight": 0.005}  # metres


class VisibilityTracker:
    """Marks the ground-truth samples that some frame saw; call `observe` once per frame (cheap: one kernel).

    occluders: None for the depth test (a sample is hidden where the frame's depth at its pixel disagrees by
    more than `tolerance`, default 5 cm), or the ground-truth mesh (vertices, faces) for the line-of-sight
    test (hidden where it crosses the ray to the sample more than `tolerance`, default 5 mm, before it).
    max_incidence_deg with normals (the samples' surface normals): a frame that sees a sample's surface more
    obliquely than this (angle between its normal and the ray) does not count. front_facing with normals
    (oriented: pointing out of solids, into rooms): a frame behind a sample's surface does not count, where the
    depth test would take the back of an object for seen when it lies within the tolerance of its front."""

    def __init__(self, points: np.ndarray, *, device=None, occluders=None, tolerance: float | None = None,
                 normals: np.ndarray | None = None, max_incidence_deg: float | None = None,
                 front_facing: bool = False):
        self.device = wp.get_device(device)
        self.points = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=self.device)
        self.seen = wp.zeros(len(points), dtype=wp.int32, device=self.device)
        self._occluders = None if occluders is None else warp_mesh(*occluders, self.device)
        default = TOLERANCE["depth" if occluders is None else "line_of_sight"]
        self.tolerance = default if tolerance is None else tolerance
        uses_normals = max_incidence_deg is not None or front_facing
        if uses_normals and normals is None:
            raise ValueError("max_incidence_deg and front_facing need the samples' normals")
        # the incidence cosine a view needs (0 with front_facing alone: any view from the front); -1: any view
        # (a zero-length normals array is never read then)
        self._min_cos = (float(np.cos(np.radians(max_incidence_deg))) if max_incidence_deg is not None
                         else 0.0 if front_facing else -1.0)
        self._front_only = int(front_facing)
        normals = np.asarray(normals, np.float32) if uses_normals else np.zeros((0, 3), np.float32)
        self._normals = wp.array(normals, dtype=wp.vec3, device=self.device)

    def observe(self, depth: np.ndarray, K: np.ndarray, T_wc: np.ndarray):
        R_cw = T_wc[:3, :3].T
        t_cw = -R_cw @ T_wc[:3, 3]
        occluders = wp.uint64(0) if self._occluders is None else self._occluders.id
        wp.launch(evaluate_kernels.mark_visible, dim=self.points.shape[0], device=self.device, inputs=[
            self.points, wp.array(np.asarray(depth, np.float32), dtype=float, device=self.device),
            float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), wp.mat33(R_cw.astype(np.float32)),
            wp.vec3(t_cw.astype(np.float32)), occluders, self.tolerance, self._normals, self._min_cos,
            self._front_only, self.seen])

    def visible_points(self) -> np.ndarray:
        return self.points.numpy()[self.seen.numpy().astype(bool)]


def seen_ground_truth(gt_vertices: np.ndarray, gt_faces: np.ndarray, frames, *, samples: int = GT_SAMPLES,
                      seed: int = 0, device=None, culling: str = "depth", tolerance: float | None = None,
                      max_incidence_deg: float | None = None, front_facing: bool = False
                      ) -> tuple[np.ndarray, int]:
    """The ground-truth samples some frame saw, and how many were drawn.

    frames: an iterable of objects with `depth` (HxW metres, 0 = none), `K` (3x3) and `T_wc` (4x4
    camera-to-world), e.g. warpgs Frames: the frames the method mapped. culling: "depth" or "line_of_sight"
    (see the module's text). max_incidence_deg: only views at most this oblique to the surface count;
    front_facing: only views from the side the ground truth's faces point to (it must be oriented)."""
    if culling not in CULLING:
        raise ValueError(f"culling must be one of {CULLING}, not {culling!r}")
    occluders = (gt_vertices, gt_faces) if culling == "line_of_sight" else None
    points, normals = sample_surface(gt_vertices, gt_faces, samples, seed, with_normals=True)
    tracker = VisibilityTracker(points, device=device, occluders=occluders, tolerance=tolerance, normals=normals,
                                max_incidence_deg=max_incidence_deg, front_facing=front_facing)
    for frame in frames:
        tracker.observe(frame.depth, frame.K, frame.T_wc)
    return tracker.visible_points(), samples


def depth_sample_distances(points: np.ndarray, frames, *, reach: float = 0.01 * max(THRESHOLDS_CM),
                           device=None, batch: int = 1 << 20) -> np.ndarray:
    """Distance (metres) from each point to the nearest depth sample of the frames (every pixel with depth,
    back-projected by its frame's K and T_wc), `reach` where none lies within it. The samples of consecutive
    frames are searched together, up to `batch` of them at a time (one neighbour grid each)."""
    from ..points.knn import NeighbourGrid, knn

    device = wp.get_device(device)
    nearest = np.full(len(points), reach, np.float32)
    if len(points) == 0:
        return nearest
    queries = wp.array(np.asarray(points, np.float32), dtype=wp.vec3, device=device)
    grid = NeighbourGrid(device, batch)

    def search(pending: list[np.ndarray]):
        samples = wp.array(np.concatenate(pending), dtype=wp.vec3, device=device)
        _, dist = knn(samples, queries, k=1, radius=reach, device=device, grid=grid)
        np.minimum(nearest, dist.numpy()[:, 0], out=nearest)

    pending, held = [], 0
    for frame in frames:
        v, u = np.nonzero(frame.depth > 0)
        z = frame.depth[v, u].astype(np.float64)
        K, T = frame.K, frame.T_wc
        camera = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        if held + len(z) > batch and pending:
            search(pending)
            pending, held = [], 0
        pending.append((camera @ T[:3, :3].T + T[:3, 3]).astype(np.float32))
        held += len(z)
    if held:
        search(pending)
    return nearest


def measured_ratios(points: np.ndarray, frames, *, device=None) -> dict[str, float]:
    """The share of `points` (the seen ground truth) within 1, 3 and 5 cm of some depth sample of the frames:
    `measured_ratio_1cm`, `measured_ratio_3cm`, `measured_ratio` (5 cm, like `completion_ratio`)."""
    nearest = depth_sample_distances(points, frames, device=device) * 100.0
    return {f"measured_ratio{_suffix(t)}": float((nearest < t).mean()) if len(nearest) else 0.0
            for t in THRESHOLDS_CM}


def mesh_metrics(vertices: np.ndarray, faces: np.ndarray, gt_vertices: np.ndarray, gt_faces: np.ndarray, *,
                 gt_points: np.ndarray | None = None, samples: int = GT_SAMPLES, seed: int = 0,
                 device=None) -> dict[str, float]:
    """Accuracy / completion (cm), their ratios below 1, 3 and 5 cm (fractions in [0, 1]) and F-scores.

    gt_points: the (culled) ground-truth samples to complete against; default: `samples` points of the
    whole ground truth. The reconstruction is sampled with `samples` points.
    """
    if gt_points is None:
        gt_points = sample_surface(gt_vertices, gt_faces, samples, seed)
    rec_points = sample_surface(vertices, faces, samples, seed + 1)
    if len(rec_points) == 0 or len(gt_points) == 0:
        out = {"accuracy_cm": float("nan"), "completion_cm": float("nan")}
        for t in THRESHOLDS_CM:
            suffix = _suffix(t)
            out.update({f"accuracy_ratio{suffix}": 0.0, f"completion_ratio{suffix}": 0.0, f"fscore{suffix}": 0.0})
        return out
    acc = distance_to_mesh(rec_points, gt_vertices, gt_faces, device=device) * 100.0
    comp = distance_to_mesh(gt_points, vertices, faces, device=device) * 100.0
    out = {"accuracy_cm": float(acc.mean()), "completion_cm": float(comp.mean())}
    for t in THRESHOLDS_CM:
        a, c = float((acc < t).mean()), float((comp < t).mean())
        suffix = _suffix(t)
        out[f"accuracy_ratio{suffix}"] = a
        out[f"completion_ratio{suffix}"] = c
        out[f"fscore{suffix}"] = 2 * a * c / (a + c) if a + c > 0 else 0.0
    return out
