"""Kernels of mesh evaluation: point-to-mesh distances and which ground-truth points a camera saw."""

import warp as wp

__all__ = ["distance_to_mesh", "mark_visible"]


@wp.kernel(enable_backward=False)
def distance_to_mesh(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), max_distance: float,
                     distance: wp.array(dtype=float)):
    """Unsigned distance (metres) from each point to the closest point of the mesh; max_distance where farther."""
    i = wp.tid()
    p = points[i]
    q = wp.mesh_query_point_no_sign(mesh, p, max_distance)
    d = max_distance
    if q.result:
        d = wp.length(wp.mesh_eval_position(mesh, q.face, q.u, q.v) - p)
    distance[i] = d


@wp.kernel(enable_backward=False)
def mark_visible(
    points: wp.array(dtype=wp.vec3),
    depth: wp.array2d(dtype=float),
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    R_cw: wp.mat33,
    t_cw: wp.vec3,
    occluders: wp.uint64,
    tolerance: float,
    normals: wp.array(dtype=wp.vec3),
    min_cos: float,
    front_only: int,
    seen: wp.array(dtype=wp.int32),
):
    """A point is seen by a frame when it projects inside the image, in front of the camera, where the sensor
    measured depth, and nothing hides it: without `occluders` (0) its depth agrees with the frame's depth at its
    pixel to within `tolerance` metres; with them (a wp.Mesh id: the ground truth) no surface crosses the line
    of sight from the camera to it short of `tolerance` metres before it. With min_cos > -1, only where the
    ray meets the surface (normals[i]) at an incidence cosine of at least min_cos: from either side, or with
    front_only (1) from the side the normal points to alone (a camera behind an opaque surface cannot see it)."""
    i = wp.tid()
    pc = R_cw * points[i] + t_cw
    if pc[2] <= 0.0:
        return
    if min_cos > -1.0:
        facing = -wp.dot(R_cw * normals[i], pc)  # > 0: the normal points towards the camera
        if front_only == 0:
            facing = wp.abs(facing)
        if facing < min_cos * wp.length(pc) or facing <= 0.0:
            return
    u = int(wp.floor(fx * pc[0] / pc[2] + cx + 0.5))
    v = int(wp.floor(fy * pc[1] / pc[2] + cy + 0.5))
    if u < 0 or v < 0 or u >= depth.shape[1] or v >= depth.shape[0]:
        return
    d = depth[v, u]
    if d <= 0.0:
        return
    if occluders == wp.uint64(0):
        if wp.abs(d - pc[2]) < tolerance:
            seen[i] = 1
        return
    camera = -(wp.transpose(R_cw) * t_cw)
    ray = points[i] - camera
    reach = wp.length(ray)
    if reach <= tolerance:
        seen[i] = 1
        return
    if not wp.mesh_query_ray(occluders, camera, ray / reach, reach - tolerance).result:
        seen[i] = 1
