"""Kernels of the hand-over from the map to the mesh store: which surfels the store gets at a frame."""

import warp as wp

from .triangulate import is_geometric

__all__ = ["mark_members", "mark_alive", "mark_left", "gather_sent", "record_sent", "forget_left"]


@wp.kernel(enable_backward=False)
def mark_members(
    means: wp.array(dtype=wp.vec3),
    opacity_logits: wp.array(dtype=float),
    geo_residual: wp.array(dtype=float),
    flags: wp.array(dtype=wp.int32),
    uid: wp.array(dtype=wp.int32),
    opacity_min: float,
    tau: float,
    frozen_bit: int,
    transparent_bit: int,
    in_store: wp.array(dtype=wp.int32),
    store_pos: wp.array(dtype=wp.vec3),
    alive: wp.array(dtype=wp.int32),
    send: wp.array(dtype=wp.int32),
):
    """A surfel belongs to the store's geometric set when it is geometric (eq. 8) and not transparent, or,
    frozen, when the store already holds it (frozen surfels keep their membership). Members mark their id
    alive; those the store does not hold yet, or that moved more than tau since it last got them, are sent
    (frozen ones never: their faces do not change)."""
    i = wp.tid()
    u = uid[i]
    f = flags[i]
    frozen = (f & frozen_bit) != 0
    opacity = 1.0 / (1.0 + wp.exp(-opacity_logits[i]))
    member = is_geometric(opacity, geo_residual[i], opacity_min, tau) and (f & transparent_bit) == 0
    if frozen:
        member = in_store[u] != 0
    sent = 0
    if member:
        alive[u] = 1
        if not frozen:
            if in_store[u] == 0:
                sent = 1
            elif wp.length(means[i] - store_pos[u]) > tau:
                sent = 1
    send[i] = sent


@wp.kernel(enable_backward=False)
def mark_alive(ids: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32)):
    """Ids held elsewhere (surfels moved off the device) stay members."""
    alive[ids[wp.tid()]] = 1


@wp.kernel(enable_backward=False)
def mark_left(in_store: wp.array(dtype=wp.int32), alive: wp.array(dtype=wp.int32), left: wp.array(dtype=wp.int32)):
    """Ids the store holds that are no longer members."""
    u = wp.tid()
    left[u] = wp.where(in_store[u] != 0 and alive[u] == 0, 1, 0)


@wp.kernel(enable_backward=False)
def gather_sent(index: wp.array(dtype=wp.int32), uid: wp.array(dtype=wp.int32), means: wp.array(dtype=wp.vec3),
                rotations: wp.array(dtype=wp.quat), colors: wp.array(dtype=wp.vec3), out_ids: wp.array(dtype=wp.int32),
                out_vectors: wp.array2d(dtype=wp.vec3)):
    """The sent surfels (index: their slots): their ids and, as columns of out_vectors, positions, unit
    normals (the local Z axis of the normalized rotation) and colours."""
    k = wp.tid()
    i = index[k]
    out_ids[k] = uid[i]
    out_vectors[k, 0] = means[i]
    out_vectors[k, 1] = wp.normalize(wp.quat_rotate(wp.normalize(rotations[i]), wp.vec3(0.0, 0.0, 1.0)))
    out_vectors[k, 2] = colors[i]


@wp.kernel(enable_backward=False)
def record_sent(ids: wp.array(dtype=wp.int32), vectors: wp.array2d(dtype=wp.vec3),
                in_store: wp.array(dtype=wp.int32), store_pos: wp.array(dtype=wp.vec3)):
    """The store now holds these ids at these positions (vectors[:, 0], as gather_sent wrote them)."""
    k = wp.tid()
    in_store[ids[k]] = 1
    store_pos[ids[k]] = vectors[k, 0]


@wp.kernel(enable_backward=False)
def forget_left(ids: wp.array(dtype=wp.int32), in_store: wp.array(dtype=wp.int32)):
    in_store[ids[wp.tid()]] = 0
