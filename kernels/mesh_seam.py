"""Kernels of the mesh store's seam repair (host side: `warpgs.meshing.mesh_seam`): half-edge clashes between new
and kept faces, the seam's edges and runs, the band handed to the remesher and the remeshed vertices written
back. Flags and face states: kernels/mesh_store.py."""

import warp as wp

from .mesh_store import FACE_BAND, FACE_GONE, NO_EDGE, USED, has_marked_vertex

wp.set_module_options({"enable_backward": False})

__all__ = ["halfedge_keys", "mark_clashes", "mark_vertices", "seam_edge_keys", "sum_edge_lengths", "seam_runs",
           "mark_around", "touching_flags", "write_remeshed"]


@wp.kernel
def halfedge_keys(faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32), offset: int,
                  keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32)):
    """Directed half-edges (u << 32 | v) of live face f, with value offset + f (NO_EDGE for other faces)."""
    f = wp.tid()
    for e in range(3):
        u = faces[f, e]
        v = faces[f, (e + 1) % 3]
        key = NO_EDGE
        if state[f] < FACE_GONE:
            key = (wp.int64(u) << wp.int64(32)) | wp.int64(v)
        keys[3 * (offset + f) + e] = key
        values[3 * (offset + f) + e] = offset + f


@wp.kernel
def mark_clashes(keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), first_new: int,
                 state: wp.array(dtype=wp.int32)):
    """After a stable sort of (kept faces', then new faces') half-edges: a new face whose half-edge repeats an
    earlier one (a kept face's or an earlier new face's) is dropped; the first of clashing faces wins."""
    i = wp.tid()
    if i > 0:
        if keys[i] == keys[i - 1] and keys[i] != NO_EDGE and values[i] >= first_new:
            state[values[i] - first_new] = FACE_GONE


@wp.kernel
def mark_vertices(faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32), mark: wp.array(dtype=wp.int32)):
    """mark[v] = 1 for the vertices of live faces."""
    f = wp.tid()
    if state[f] < FACE_GONE:
        for e in range(3):
            mark[faces[f, e]] = 1


@wp.func
def on_seam(v: int, in_new: wp.array(dtype=wp.int32), in_near: wp.array(dtype=wp.int32)):
    """The seam: vertices that new faces share with kept ones."""
    return in_new[v] != 0 and in_near[v] != 0


@wp.kernel
def seam_edge_keys(faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32), tags: wp.vec4i,
                   in_new: wp.array(dtype=wp.int32), in_near: wp.array(dtype=wp.int32), offset: int,
                   keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32)):
    """Undirected edges (smaller slot first) of the faces with a seam vertex, valued by tags[state]: bit 1 the
    face is there after the stitch, bit 2 before it. Other faces' slots get NO_EDGE."""
    f = wp.tid()
    tag = tags[state[f]]
    seam = (on_seam(faces[f, 0], in_new, in_near) or on_seam(faces[f, 1], in_new, in_near)
            or on_seam(faces[f, 2], in_new, in_near))
    for e in range(3):
        u = faces[f, e]
        v = faces[f, (e + 1) % 3]
        key = NO_EDGE
        if tag != 0 and seam:
            key = (wp.int64(wp.min(u, v)) << wp.int64(32)) | wp.int64(wp.max(u, v))
        keys[3 * (offset + f) + e] = key
        values[3 * (offset + f) + e] = tag


@wp.func
def edge_length(key: wp.int64, pos: wp.array(dtype=wp.vec3)):
    u = int(key >> wp.int64(32))
    v = int(key & wp.int64(0xFFFFFFFF))
    return wp.length(pos[u] - pos[v])


@wp.kernel
def sum_edge_lengths(keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3),
                     total: wp.array(dtype=wp.float32)):
    """Sum and count of the lengths of the edges of the faces there after the stitch."""
    i = wp.tid()
    if keys[i] != NO_EDGE and (values[i] & 1) != 0:
        wp.atomic_add(total, 0, edge_length(keys[i], pos))
        wp.atomic_add(total, 1, 1.0)


@wp.func
def mark_once(v: int, flag: wp.array(dtype=wp.int32), listed: wp.array(dtype=wp.int32),
              counts: wp.array(dtype=wp.int32), which: int):
    """flag[v] = 1, and v appended to `listed` (count in counts[which]) the first time."""
    if wp.atomic_max(flag, v, 1) == 0:
        listed[wp.atomic_add(counts, which, 1)] = v


@wp.kernel
def seam_runs(keys: wp.array(dtype=wp.int64), values: wp.array(dtype=wp.int32), n: int, pos: wp.array(dtype=wp.vec3),
              total: wp.array(dtype=wp.float32), split_ratio: float, collapse_ratio: float,
              in_new: wp.array(dtype=wp.int32), in_near: wp.array(dtype=wp.int32), gap: wp.array(dtype=wp.int32),
              defect: wp.array(dtype=wp.int32), gap_slots: wp.array(dtype=wp.int32),
              defect_slots: wp.array(dtype=wp.int32), counts: wp.array(dtype=wp.int32)):
    """One thread per run of equal edge keys (sorted). A gap: an edge open after the stitch (one face) that was
    not open before. A defect: a gap, or an edge the stitch made (no face had it before) whose length the
    remesher would change (outside [collapse_ratio, split_ratio] x the mean edge length there). Both flag
    the edge's seam ends, listed in gap_slots and defect_slots (in any order; counts[0], counts[1])."""
    i = wp.tid()
    key = keys[i]
    if key == NO_EDGE:
        return
    if i > 0:
        if keys[i - 1] == key:
            return
    after = int(0)
    before = int(0)
    j = i
    while j < n:
        if keys[j] != key:
            break
        after += values[j] & 1
        before += (values[j] >> 1) & 1
        j += 1
    is_gap = after == 1 and before != 1
    bad = is_gap
    if after > 0 and before == 0:
        mean = total[0] / wp.max(total[1], 1.0)
        length = edge_length(key, pos)
        bad = bad or length > split_ratio * mean or length < collapse_ratio * mean
    ends = wp.vec2i(int(key >> wp.int64(32)), int(key & wp.int64(0xFFFFFFFF)))
    for e in range(2):
        v = ends[e]
        if on_seam(v, in_new, in_near):
            if is_gap:
                mark_once(v, gap, gap_slots, counts, 0)
            if bad:
                mark_once(v, defect, defect_slots, counts, 1)


@wp.kernel
def mark_around(faces: wp.array2d(dtype=wp.int32), chunk: wp.array(dtype=wp.int32), frozen: wp.array(dtype=wp.int32),
                marked: wp.array(dtype=wp.int32), take: int, state: wp.array(dtype=wp.int32),
                ring: wp.array(dtype=wp.int32)):
    """ring[v] = 1 for the vertices of the live faces outside frozen chunks that have a marked vertex; with
    `take`, those faces also go to the remesher (FACE_BAND)."""
    f = wp.tid()
    if state[f] < FACE_GONE and frozen[chunk[f]] == 0 and has_marked_vertex(faces, f, marked):
        if take != 0:
            state[f] = FACE_BAND
        for e in range(3):
            ring[faces[f, e]] = 1


@wp.kernel
def touching_flags(faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32), marked: wp.array(dtype=wp.int32),
                   out: wp.array(dtype=wp.int32)):
    """1 for live faces with a marked vertex."""
    f = wp.tid()
    out[f] = wp.where(state[f] < FACE_GONE and has_marked_vertex(faces, f, marked), 1, 0)


@wp.kernel
def write_remeshed(slots: wp.array(dtype=wp.int32), fresh: wp.array(dtype=wp.int32), p: wp.array(dtype=wp.vec3),
                   n: wp.array(dtype=wp.vec3), c: wp.array(dtype=wp.vec3), flags: wp.array(dtype=wp.int32),
                   raw: wp.array(dtype=wp.vec3), pos: wp.array(dtype=wp.vec3), nrm: wp.array(dtype=wp.vec3),
                   col: wp.array(dtype=wp.vec3), moved: wp.array(dtype=wp.int32)):
    """The remesher's vertices: new ones become mesh-only vertices, surviving ones take its positions."""
    i = wp.tid()
    s = slots[i]
    if fresh[i] != 0:
        raw[s] = p[i]
        flags[s] = USED
    elif p[i][0] != pos[s][0] or p[i][1] != pos[s][1] or p[i][2] != pos[s][2]:
        moved[s] = 1
    pos[s] = p[i]
    nrm[s] = wp.normalize(n[i])
    col[s] = c[i]
