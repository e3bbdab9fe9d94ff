"""Kernel of the boundary margin (warpgs.meshing.margin): whether a boundary vertex's way out is free of the mesh."""

import warp as wp

__all__ = ["way_out_is_clear"]


@wp.kernel(enable_backward=False)
def way_out_is_clear(mesh: wp.uint64, sources: wp.array(dtype=wp.vec3), directions: wp.array(dtype=wp.vec3),
                     reach: wp.array(dtype=float), start: float, closed_gap: float, clear: wp.array(dtype=wp.int32)):
    """clear[i] = 1 where the segment from sources[i] along the unit directions[i] for reach[i] crosses no face
    of the mesh (the ray leaves from start x reach out, past the vertex's own faces) and its end lies at least
    closed_gap x reach from the mesh; else 0. A zero direction is never clear."""
    i = wp.tid()
    d = directions[i]
    r = reach[i]
    clear[i] = 0
    if wp.length(d) == 0.0 or r <= 0.0:
        return
    origin = sources[i] + start * r * d
    hit = wp.mesh_query_ray(mesh, origin, d, (1.0 - start) * r)
    if hit.result:
        return
    end = sources[i] + r * d
    if wp.mesh_query_point_no_sign(mesh, end, closed_gap * r).result:  # some face within closed_gap x reach
        return
    clear[i] = 1
