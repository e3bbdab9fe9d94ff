"""Kernels of the device-resident incremental mesh store (host side: `warpgs.meshing.mesh_store`), and the
slot flags and face states its parts share (kernels/chunk_ids.py, mesh_seam.py, mesh_views.py).

The store keeps its vertex table (one slot per surfel or mesh-only vertex) and its faces (slot triples,
each with the id of the chunk it belongs to) on the device. An update rescans these tables whole: one
thread per slot or per face costs microseconds on a GPU, far less than keeping host-side indices up to
date. Face sets are (faces (F, 3) int32, chunk (F,) int32, state (F,) int32); states:

  FACE_KEPT      a stored face that stays
  FACE_NEAR      a stored face that stays and has a vertex among the new faces' (it may clash with them
                 or share the seam)
  FACE_GONE      a stored face replaced by the new ones, or a new face dropped (clash, frozen surface)
  FACE_BAND      handed to the seam remesher, whose output replaces it

Live faces are those with state below FACE_GONE. Slot flags are bits: SURFEL (a surfel of the geometric
set holds the slot), USED (the slot holds a vertex), LOCKED (vertex of a frozen face: never moves),
INSIDE (inside a frozen surface, on no open edge of the frozen faces: new faces there would overlap it).
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

SURFEL = wp.constant(1)
USED = wp.constant(2)
LOCKED = wp.constant(4)
INSIDE = wp.constant(8)

FACE_KEPT = wp.constant(0)
FACE_NEAR = wp.constant(1)
FACE_GONE = wp.constant(2)
FACE_BAND = wp.constant(3)

ZONE_CONTEXT = wp.constant(1)  # within the context reach of a site
ZONE_CORE = wp.constant(2)  # within the core reach: its faces are rebuilt

NO_EDGE = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))  # sorts after every edge key

# Cells of chunks packed like `warpgs.cells`: 21 bits per axis, offset by 2**20.
CELL_OFFSET = wp.constant(wp.int64(1 << 20))
CELL_MASK = wp.constant(wp.int64((1 << 21) - 1))


# --------------------------------------------------------------------------------------- vertex table
@wp.kernel
def remove_surfels(gone: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32), raw: wp.array(dtype=wp.vec3),
                   sites: wp.array(dtype=wp.vec3), site_count: wp.array(dtype=wp.int32)):
    """Slots whose surfel left the geometric set: no longer a surfel; its last mean is a site (sites are
    appended in any order: only their set matters)."""
    s = gone[wp.tid()]
    flags[s] = flags[s] & ~SURFEL
    sites[wp.atomic_add(site_count, 0, 1)] = raw[s]


@wp.kernel
def apply_update(slots: wp.array(dtype=wp.int32), positions: wp.array(dtype=wp.vec3),
                 normals: wp.array(dtype=wp.vec3), colors: wp.array(dtype=wp.vec3),
                 changed: wp.array(dtype=wp.int32), max_shift: float, min_cos_turn: float,
                 flags: wp.array(dtype=wp.int32), raw: wp.array(dtype=wp.vec3), anchor: wp.array(dtype=wp.vec3),
                 anchor_nrm: wp.array(dtype=wp.vec3), pos: wp.array(dtype=wp.vec3), nrm: wp.array(dtype=wp.vec3),
                 col: wp.array(dtype=wp.vec3), moved: wp.array(dtype=wp.int32), sites: wp.array(dtype=wp.vec3),
                 site_count: wp.array(dtype=wp.int32)):
    """Write surfel i's new data into its slot. A changed surfel whose fan still holds (it moved less than
    max_shift in the tangent plane of its fan and turned less than the limit) only moves its vertex by the
    same step; the others are sites (new position, and old one if it was a surfel) for re-triangulation."""
    i = wp.tid()
    s = slots[i]
    f = flags[s]
    p = positions[i]
    n = wp.normalize(normals[i])
    was_surfel = (f & SURFEL) != 0
    stays = False
    if changed[i] != 0 and was_surfel:
        step = p - anchor[s]
        n0 = anchor_nrm[s]
        tangential = step - wp.dot(step, n0) * n0
        stays = wp.length(tangential) <= max_shift and wp.dot(n, n0) >= min_cos_turn
    if stays and (f & LOCKED) == 0:
        pos[s] = pos[s] + (p - raw[s])
        moved[s] = 1
    if changed[i] != 0 and not stays:
        sites[wp.atomic_add(site_count, 0, 1)] = p
        if was_surfel:
            sites[wp.atomic_add(site_count, 0, 1)] = raw[s]
    raw[s] = p
    nrm[s] = n
    col[s] = colors[i]
    if (f & USED) == 0:
        pos[s] = p
    flags[s] = f | SURFEL | USED


@wp.kernel
def site_bounds(sites: wp.array(dtype=wp.vec3), bounds: wp.array(dtype=wp.float32)):
    """bounds = (min x, y, z, max x, y, z) of the sites; start from (+inf, -inf)."""
    p = sites[wp.tid()]
    for a in range(3):
        wp.atomic_min(bounds, a, p[a])
        wp.atomic_max(bounds, 3 + a, p[a])


@wp.func
def site_within(grid: wp.uint64, sites: wp.array(dtype=wp.vec3), p: wp.vec3, m: wp.vec3, r: float):
    """Whether a site lies within r of p or of m (one query around p, widened by their distance)."""
    query = wp.hash_grid_query(grid, p, r + wp.length(m - p))
    j = int(0)
    found = bool(False)
    while wp.hash_grid_query_next(query, j):
        if wp.min(wp.length(sites[j] - p), wp.length(sites[j] - m)) <= r:
            found = True
            break
    return found


@wp.func
def near_bounds(q: wp.vec3, bounds: wp.array(dtype=wp.float32), r: float):
    inside = bool(True)
    for a in range(3):
        inside = inside and q[a] >= bounds[a] - r and q[a] <= bounds[3 + a] + r
    return inside


@wp.kernel
def site_zones(grid: wp.uint64, sites: wp.array(dtype=wp.vec3), bounds: wp.array(dtype=wp.float32),
               flags: wp.array(dtype=wp.int32), pos: wp.array(dtype=wp.vec3), raw: wp.array(dtype=wp.vec3),
               core_reach: float, reach: float, zone: wp.array(dtype=wp.int32), in_context: wp.array(dtype=wp.int32)):
    """Zone of each used slot by its distance to the nearest site (from its vertex position or its raw mean,
    whichever is nearer): ZONE_CORE within core_reach, ZONE_CONTEXT within reach, else 0; in_context: the
    surfels of either zone. Most slots lie far outside the sites' bounding box and stop at that test."""
    s = wp.tid()
    z = int(0)
    if (flags[s] & USED) != 0:
        p = pos[s]
        m = raw[s]
        if near_bounds(p, bounds, reach) or near_bounds(m, bounds, reach):
            if site_within(grid, sites, p, m, core_reach):
                z = ZONE_CORE
            elif site_within(grid, sites, p, m, reach):
                z = ZONE_CONTEXT
    zone[s] = z
    in_context[s] = wp.where(z != 0 and (flags[s] & SURFEL) != 0, 1, 0)


@wp.kernel
def take_refined(context: wp.array(dtype=wp.int32), refined: wp.array(dtype=wp.vec3), zone: wp.array(dtype=wp.int32),
                 flags: wp.array(dtype=wp.int32), raw: wp.array(dtype=wp.vec3), nrm: wp.array(dtype=wp.vec3),
                 anchor: wp.array(dtype=wp.vec3), anchor_nrm: wp.array(dtype=wp.vec3), pos: wp.array(dtype=wp.vec3),
                 moved: wp.array(dtype=wp.int32)):
    """Core surfels: their fans are rebuilt now (new anchors), and they take the refined means unless a frozen
    face pins them."""
    i = wp.tid()
    s = context[i]
    if zone[s] == ZONE_CORE:
        anchor[s] = raw[s]
        anchor_nrm[s] = nrm[s]
        if (flags[s] & LOCKED) == 0:
            p = refined[i]
            if p[0] != pos[s][0] or p[1] != pos[s][1] or p[2] != pos[s][2]:
                moved[s] = 1
            pos[s] = p


@wp.kernel
def set_flags(slots: wp.array(dtype=wp.int32), bits: int, flags: wp.array(dtype=wp.int32)):
    s = slots[wp.tid()]
    flags[s] = flags[s] | bits


@wp.kernel
def count_refs(faces: wp.array2d(dtype=wp.int32), refs: wp.array(dtype=wp.int32)):
    f = wp.tid()
    for e in range(3):
        wp.atomic_add(refs, faces[f, e], 1)


@wp.kernel
def release_slots(refs: wp.array(dtype=wp.int32), flags: wp.array(dtype=wp.int32), table: wp.array2d(dtype=wp.int64),
                  row: int, freed: wp.array(dtype=wp.int32)):
    """A used slot that no face uses and no surfel holds becomes free; freed slots are listed (in any order) in
    `freed`, their count in table[row, 0]."""
    s = wp.tid()
    if (flags[s] & USED) != 0 and (flags[s] & SURFEL) == 0 and refs[s] == 0:
        flags[s] = 0
        freed[int(wp.atomic_add(table, row, 0, wp.int64(1)))] = s


@wp.kernel
def gather_vec3(src: wp.array(dtype=wp.vec3), index: wp.array(dtype=wp.int32), out: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    out[i] = src[index[i]]


@wp.kernel
def gather_faces(faces: wp.array2d(dtype=wp.int32), chunk: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32),
                 index: wp.array(dtype=wp.int32), offset: int, out_faces: wp.array2d(dtype=wp.int32),
                 out_chunk: wp.array(dtype=wp.int32), out_state: wp.array(dtype=wp.int32)):
    i = wp.tid()
    f = index[i]
    for e in range(3):
        out_faces[offset + i, e] = faces[f, e]
    out_chunk[offset + i] = chunk[f]
    out_state[offset + i] = state[f]


# ----------------------------------------------------------------------------------------------- faces
@wp.kernel
def core_faces(tri_faces: wp.array2d(dtype=wp.int32), context: wp.array(dtype=wp.int32),
               zone: wp.array(dtype=wp.int32), out_faces: wp.array2d(dtype=wp.int32), state: wp.array(dtype=wp.int32),
               in_new: wp.array(dtype=wp.int32)):
    """The context triangulation's faces in slots; those without a core vertex are FACE_GONE, the others'
    vertices are marked in in_new."""
    f = wp.tid()
    s = FACE_GONE
    for e in range(3):
        v = context[tri_faces[f, e]]
        out_faces[f, e] = v
        if zone[v] == ZONE_CORE:
            s = FACE_KEPT
    state[f] = s
    if s == FACE_KEPT:
        for e in range(3):
            in_new[out_faces[f, e]] = 1


@wp.kernel
def classify_stored(faces: wp.array2d(dtype=wp.int32), chunk: wp.array(dtype=wp.int32),
                    frozen: wp.array(dtype=wp.int32), zone: wp.array(dtype=wp.int32), in_new: wp.array(dtype=wp.int32),
                    state: wp.array(dtype=wp.int32), local: wp.array(dtype=wp.int32)):
    """Stored faces touching the core are replaced (except in frozen chunks); kept ones with a vertex among
    the new faces' are FACE_NEAR; `local` flags both kinds."""
    f = wp.tid()
    core = bool(False)
    near = bool(False)
    for e in range(3):
        v = faces[f, e]
        core = core or zone[v] == ZONE_CORE
        near = near or in_new[v] != 0
    s = FACE_KEPT
    if core and frozen[chunk[f]] == 0:
        s = FACE_GONE
    elif near:
        s = FACE_NEAR
    state[f] = s
    local[f] = wp.where(s == FACE_KEPT, 0, 1)


@wp.func
def has_marked_vertex(faces: wp.array2d(dtype=wp.int32), f: int, marked: wp.array(dtype=wp.int32)):
    return marked[faces[f, 0]] != 0 or marked[faces[f, 1]] != 0 or marked[faces[f, 2]] != 0


# ---------------------------------------------------------------------------------------------- commit
@wp.func
def face_hash(faces: wp.array2d(dtype=wp.int32), f: int):
    """A 40-bit hash of the face's vertex set (any order), so that sums of up to 2**23 of them cannot overflow."""
    a = faces[f, 0]
    b = faces[f, 1]
    c = faces[f, 2]
    lo = wp.min(a, wp.min(b, c))
    hi = wp.max(a, wp.max(b, c))
    mid = a + b + c - lo - hi
    h = wp.uint64(lo) * wp.uint64(0x9E3779B97F4A7C15)
    h = (h ^ wp.uint64(mid)) * wp.uint64(0xBF58476D1CE4E5B9)
    h = (h ^ wp.uint64(hi)) * wp.uint64(0x94D049BB133111EB)
    h = h ^ (h >> wp.uint64(31))
    return wp.int64(h >> wp.uint64(24))


@wp.kernel
def tally_faces(faces: wp.array2d(dtype=wp.int32), chunk: wp.array(dtype=wp.int32), state: wp.array(dtype=wp.int32),
                live_column: int, gone_column: int, table: wp.array2d(dtype=wp.int64), refs: wp.array(dtype=wp.int32),
                live_flags: wp.array(dtype=wp.int32)):
    """Per chunk: count and hash sum of the live faces (columns live_column, +1: faces that join the mesh) and
    of the gone or band ones (gone_column, +1: faces that leave it); a column < 0 is not tallied. The faces'
    vertices gain or lose a reference. live_flags: 1 for the live faces."""
    f = wp.tid()
    live = state[f] < FACE_GONE
    live_flags[f] = wp.where(live, 1, 0)
    column = wp.where(live, live_column, gone_column)
    if column >= 0:
        c = chunk[f]
        wp.atomic_add(table, c, column, wp.int64(1))
        wp.atomic_add(table, c, column + 1, face_hash(faces, f))
        for e in range(3):
            wp.atomic_add(refs, faces[f, e], wp.where(live, 1, -1))


@wp.kernel
def flag_moved_chunks(faces: wp.array2d(dtype=wp.int32), chunk: wp.array(dtype=wp.int32),
                      moved: wp.array(dtype=wp.int32), column: int, table: wp.array2d(dtype=wp.int64)):
    f = wp.tid()
    if has_marked_vertex(faces, f, moved):
        table[chunk[f], column] = wp.int64(1)

