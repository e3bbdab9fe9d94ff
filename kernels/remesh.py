"""Warp kernels for local isotropic remeshing (split / collapse / flip / tangential smoothing).

Splits choose edges that are the longest of their faces, which never share a face. Collapses and
flips run as "claim, then resolve" (the scheme of `warp.geometry.delaunay_edge_flip`): each
candidate edge writes a priority into the vertices it would read or change (`wp.atomic_max` on a
uint32 claim array), and a candidate wins only if it holds every one of them afterwards. Winners
therefore touch disjoint vertex neighbourhoods, so applying them all at once gives the same mesh
as applying them one after another. Priorities are bit-reversed edge ids: unique, never 0 (the
"unclaimed" value), and not correlated with the spatial order of the ids, so long chains of
conflicting candidates resolve in parallel instead of one winner per pass.

Topology comes from the host as compressed rows: `nbr_offsets`/`nbrs` list each vertex's neighbour
vertices and `vf_offsets`/`vf_faces` its faces; `edges` are sorted pairs (lo, hi) and
`edge_faces[e, 1]` is -1 on a boundary edge. `free[v]` is 1 for vertices that may change,
`boundary[v]` is 1 on the mesh boundary. Lengths are in the units of the positions (metres).
"""

import warp as wp

__all__ = [
    "edge_lengths",
    "mark_splits",
    "claim_collapses",
    "resolve_collapses",
    "claim_flips",
    "apply_won_flips",
    "face_normal_sums",
    "tangential_smooth",
    "mark_folded_faces",
    "revert_marked",
    "project_to_surface",
    "interpolate_attributes",
]


@wp.func
def edge_priority(e: wp.int32) -> wp.uint32:
    """Unique nonzero claim priority of edge e: the bit reversal of e + 1 (a bijection on uint32)."""
    x = wp.uint32(e + 1)
    x = ((x >> wp.uint32(1)) & wp.uint32(0x55555555)) | ((x & wp.uint32(0x55555555)) << wp.uint32(1))
    x = ((x >> wp.uint32(2)) & wp.uint32(0x33333333)) | ((x & wp.uint32(0x33333333)) << wp.uint32(2))
    x = ((x >> wp.uint32(4)) & wp.uint32(0x0F0F0F0F)) | ((x & wp.uint32(0x0F0F0F0F)) << wp.uint32(4))
    x = ((x >> wp.uint32(8)) & wp.uint32(0x00FF00FF)) | ((x & wp.uint32(0x00FF00FF)) << wp.uint32(8))
    return (x >> wp.uint32(16)) | (x << wp.uint32(16))


@wp.func
def valence(nbr_offsets: wp.array(dtype=wp.int32), v: wp.int32) -> wp.int32:
    return nbr_offsets[v + 1] - nbr_offsets[v]


@wp.func
def is_neighbor(
    nbr_offsets: wp.array(dtype=wp.int32), nbrs: wp.array(dtype=wp.int32), a: wp.int32, b: wp.int32
) -> bool:
    for i in range(nbr_offsets[a], nbr_offsets[a + 1]):
        if nbrs[i] == b:
            return True
    return False


@wp.func
def common_neighbor_count(
    nbr_offsets: wp.array(dtype=wp.int32), nbrs: wp.array(dtype=wp.int32), a: wp.int32, b: wp.int32
) -> wp.int32:
    count = wp.int32(0)
    for i in range(nbr_offsets[a], nbr_offsets[a + 1]):
        if is_neighbor(nbr_offsets, nbrs, b, nbrs[i]):
            count += 1
    return count


@wp.func
def third_vertex(faces: wp.array2d(dtype=wp.int32), f: wp.int32, a: wp.int32, b: wp.int32) -> wp.int32:
    result = wp.int32(-1)
    for j in range(3):
        x = faces[f, j]
        if x != a and x != b:
            result = x
    return result


@wp.func
def face_has(faces: wp.array2d(dtype=wp.int32), f: wp.int32, v: wp.int32) -> bool:
    return faces[f, 0] == v or faces[f, 1] == v or faces[f, 2] == v


@wp.func
def triangle_normal(p0: wp.vec3, p1: wp.vec3, p2: wp.vec3) -> wp.vec3:
    """Unnormalized normal (length = twice the area), following the winding p0 -> p1 -> p2."""
    return wp.cross(p1 - p0, p2 - p0)


@wp.func
def normals_agree(old_n: wp.vec3, new_n: wp.vec3, min_cos: float, area_eps: float) -> bool:
    """A changed face is acceptable if it is not degenerate and did not turn by more than acos(min_cos).

    A face that was already degenerate has no direction to keep, so only its new area is checked."""
    new_len = wp.length(new_n)
    if new_len <= area_eps:
        return False
    old_len = wp.length(old_n)
    if old_len <= area_eps:
        return True
    return wp.dot(old_n, new_n) >= min_cos * old_len * new_len


@wp.func
def target_valence(boundary: wp.array(dtype=wp.int32), v: wp.int32) -> wp.int32:
    if boundary[v] != 0:
        return 4
    return 6


@wp.func
def min_valence(boundary: wp.array(dtype=wp.int32), v: wp.int32) -> wp.int32:
    """Fewest neighbours a vertex may keep: an interior vertex needs 3, a boundary vertex 2."""
    if boundary[v] != 0:
        return 2
    return 3


@wp.func
def squared(x: wp.int32) -> wp.int32:
    return x * x


@wp.kernel(enable_backward=False)
def edge_lengths(positions: wp.array(dtype=wp.vec3), edges: wp.array2d(dtype=wp.int32), lengths: wp.array(dtype=float)):
    e = wp.tid()
    lengths[e] = wp.length(positions[edges[e, 1]] - positions[edges[e, 0]])


# ---------------------------------------------------------------------------------------------
# Split: longest-edge bisection (Rivara). An edge is split only when it is the longest edge of each
# of its faces, so splitting never makes slivers and always terminates: bisecting a face's shorter
# edge while a longer one stays (say a locked one) would make a new edge about as long as the one
# split, again and again. A face has one longest edge, so the chosen edges never share a face.
# ---------------------------------------------------------------------------------------------


@wp.func
def longer_edge(positions: wp.array(dtype=wp.vec3), a: wp.int32, b: wp.int32, c: wp.int32, d: wp.int32) -> bool:
    """Whether edge (a, b) is longer than edge (c, d); equal lengths are ordered by the sorted
    endpoint ids, so every face has exactly one longest edge."""
    la = wp.length(positions[b] - positions[a])
    lc = wp.length(positions[d] - positions[c])
    if la != lc:
        return la > lc
    a_lo = wp.min(a, b)
    c_lo = wp.min(c, d)
    if a_lo != c_lo:
        return a_lo > c_lo
    return wp.max(a, b) > wp.max(c, d)


@wp.kernel(enable_backward=False)
def mark_splits(
    positions: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    edges: wp.array2d(dtype=wp.int32),
    edge_faces: wp.array2d(dtype=wp.int32),
    free: wp.array(dtype=wp.int32),
    max_length: float,
    split: wp.array(dtype=wp.int32),
):
    """split[e] = 1 for every edge with a free endpoint, longer than max_length, that is the longest
    edge of each of its faces."""
    e = wp.tid()
    split[e] = 0
    a = edges[e, 0]
    b = edges[e, 1]
    if free[a] == 0 and free[b] == 0:
        return
    if wp.length(positions[b] - positions[a]) <= max_length:
        return
    for k in range(2):
        f = edge_faces[e, k]
        if f >= 0:
            c = third_vertex(faces, f, a, b)
            if longer_edge(positions, a, c, a, b) or longer_edge(positions, b, c, a, b):
                return
    split[e] = 1


# ---------------------------------------------------------------------------------------------
# Collapse: an edge shorter than min_length merges its removed vertex v into the kept vertex u.
# ---------------------------------------------------------------------------------------------


@wp.func
def collapse_face_ok(
    positions: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    free: wp.array(dtype=wp.int32),
    f: wp.int32,
    v: wp.int32,
    u: wp.int32,
    p: wp.vec3,
    min_cos: float,
    area_eps: float,
) -> bool:
    """Whether face f, which keeps its three corners after v -> u, stays valid once u and v sit at p."""
    i0 = faces[f, 0]
    i1 = faces[f, 1]
    i2 = faces[f, 2]
    o0 = positions[i0]
    o1 = positions[i1]
    o2 = positions[i2]
    n0 = o0
    n1 = o1
    n2 = o2
    # The face's other two corners (those that are neither u nor v) must not all be locked
    # when u is: the faces with three locked corners are exactly the input's, never new ones.
    others_free = wp.int32(0)
    if i0 == u or i0 == v:
        n0 = p
    else:
        others_free += free[i0]
    if i1 == u or i1 == v:
        n1 = p
    else:
        others_free += free[i1]
    if i2 == u or i2 == v:
        n2 = p
    else:
        others_free += free[i2]
    if free[u] == 0 and others_free == 0:
        return False
    return normals_agree(triangle_normal(o0, o1, o2), triangle_normal(n0, n1, n2), min_cos, area_eps)


@wp.func
def collapse_outcome(
    positions: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    edge_faces: wp.array2d(dtype=wp.int32),
    nbr_offsets: wp.array(dtype=wp.int32),
    nbrs: wp.array(dtype=wp.int32),
    vf_offsets: wp.array(dtype=wp.int32),
    vf_faces: wp.array(dtype=wp.int32),
    free: wp.array(dtype=wp.int32),
    boundary: wp.array(dtype=wp.int32),
    e: wp.int32,
    v: wp.int32,
    u: wp.int32,
    max_length: float,
    min_cos: float,
    area_eps: float,
) -> wp.int32:
    """Whether edge e may collapse by merging free vertex v into u: -1 no, 0 yes with both moving to
    the midpoint, 1 yes with u staying where it is (u locked or on the boundary)."""
    boundary_edge = edge_faces[e, 1] < 0
    # A boundary vertex may only slide along the boundary, else the collapse pinches the surface.
    if boundary[v] != 0 and not boundary_edge:
        return -1

    # Link condition: u and v share exactly the apexes of the edge's faces.
    apex_count = wp.int32(2)
    if boundary_edge:
        apex_count = 1
    if common_neighbor_count(nbr_offsets, nbrs, u, v) != apex_count:
        return -1
    for k in range(2):
        f = edge_faces[e, k]
        if f >= 0:
            w = third_vertex(faces, f, u, v)
            # Each apex loses one neighbour and must still span a proper fan (this also rejects
            # the tetrahedron, the one closed case the link condition lets through).
            if valence(nbr_offsets, w) - 1 < min_valence(boundary, w):
                return -1

    keep = wp.int32(1)
    p = positions[u]
    if free[u] != 0 and boundary[u] == 0 and boundary[v] == 0:
        keep = 0
        p = 0.5 * (positions[u] + positions[v])

    for i in range(vf_offsets[v], vf_offsets[v + 1]):
        f = vf_faces[i]
        if not face_has(faces, f, u):
            if not collapse_face_ok(positions, faces, free, f, v, u, p, min_cos, area_eps):
                return -1
    if keep == 0:
        for i in range(vf_offsets[u], vf_offsets[u + 1]):
            f = vf_faces[i]
            if not face_has(faces, f, v):
                if not collapse_face_ok(positions, faces, free, f, v, u, p, min_cos, area_eps):
                    return -1

    # No edge around the merged vertex may come out longer than max_length.
    for i in range(nbr_offsets[v], nbr_offsets[v + 1]):
        w = nbrs[i]
        if w != u and wp.length(positions[w] - p) > max_length:
            return -1
    if keep == 0:
        for i in range(nbr_offsets[u], nbr_offsets[u + 1]):
            w = nbrs[i]
            if w != v and wp.length(positions[w] - p) > max_length:
                return -1
    return keep


@wp.kernel(enable_backward=False)
def claim_collapses(
    positions: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    edges: wp.array2d(dtype=wp.int32),
    edge_faces: wp.array2d(dtype=wp.int32),
    lengths: wp.array(dtype=float),
    nbr_offsets: wp.array(dtype=wp.int32),
    nbrs: wp.array(dtype=wp.int32),
    vf_offsets: wp.array(dtype=wp.int32),
    vf_faces: wp.array(dtype=wp.int32),
    free: wp.array(dtype=wp.int32),
    boundary: wp.array(dtype=wp.int32),
    min_length: float,
    max_length: float,
    min_cos: float,
    area_eps: float,
    removed: wp.array(dtype=wp.int32),
    keep_position: wp.array(dtype=wp.int32),
    vertex_claim: wp.array(dtype=wp.uint32),
):
    """removed[e] = the vertex that disappears (-1: no collapse); keep_position[e] as in
    `collapse_outcome`. Only free vertices are removed; of a free interior and a free boundary
    endpoint the interior one goes, so the boundary keeps its shape; two equally placed free
    endpoints try both directions (keeping one boundary vertex may be allowed where the other is not)."""
    e = wp.tid()
    removed[e] = -1
    keep_position[e] = 0
    if lengths[e] >= min_length:
        return
    a = edges[e, 0]
    b = edges[e, 1]
    if free[a] == 0 and free[b] == 0:
        return
    v = b
    u = a
    if free[b] == 0 or (free[a] != 0 and boundary[a] == 0 and boundary[b] != 0):
        v = a
        u = b
    keep = collapse_outcome(positions, faces, edge_faces, nbr_offsets, nbrs, vf_offsets, vf_faces, free, boundary,
                            e, v, u, max_length, min_cos, area_eps)
    if keep < 0 and free[u] != 0 and boundary[u] == boundary[v]:
        v = u
        u = edges[e, 0] + edges[e, 1] - v
        keep = collapse_outcome(positions, faces, edge_faces, nbr_offsets, nbrs, vf_offsets, vf_faces, free,
                                boundary, e, v, u, max_length, min_cos, area_eps)
    if keep < 0:
        return

    removed[e] = v
    keep_position[e] = keep
    # Everything read above lies in the closed one-rings of u and v: claim them.
    prio = edge_priority(e)
    wp.atomic_max(vertex_claim, u, prio)
    wp.atomic_max(vertex_claim, v, prio)
    for i in range(nbr_offsets[u], nbr_offsets[u + 1]):
        wp.atomic_max(vertex_claim, nbrs[i], prio)
    for i in range(nbr_offsets[v], nbr_offsets[v + 1]):
        wp.atomic_max(vertex_claim, nbrs[i], prio)


@wp.kernel(enable_backward=False)
def resolve_collapses(
    edges: wp.array2d(dtype=wp.int32),
    nbr_offsets: wp.array(dtype=wp.int32),
    nbrs: wp.array(dtype=wp.int32),
    removed: wp.array(dtype=wp.int32),
    vertex_claim: wp.array(dtype=wp.uint32),
    won: wp.array(dtype=wp.int32),
):
    e = wp.tid()
    won[e] = 0
    if removed[e] < 0:
        return
    prio = edge_priority(e)
    for k in range(2):
        x = edges[e, k]
        if vertex_claim[x] != prio:
            return
        for i in range(nbr_offsets[x], nbr_offsets[x + 1]):
            if vertex_claim[nbrs[i]] != prio:
                return
    won[e] = 1


# ---------------------------------------------------------------------------------------------
# Flip: interior edge (x, y) between faces (x, y, c) and (y, x, d) becomes (c, d).
# ---------------------------------------------------------------------------------------------


@wp.func
def oriented_corner(faces: wp.array2d(dtype=wp.int32), f: wp.int32, c: wp.int32, offset: wp.int32) -> wp.int32:
    """The corner `offset` steps after corner c along the winding of face f."""
    j = wp.int32(0)
    if faces[f, 1] == c:
        j = 1
    elif faces[f, 2] == c:
        j = 2
    return faces[f, (j + offset) % 3]


@wp.kernel(enable_backward=False)
def claim_flips(
    positions: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    edges: wp.array2d(dtype=wp.int32),
    edge_faces: wp.array2d(dtype=wp.int32),
    nbr_offsets: wp.array(dtype=wp.int32),
    nbrs: wp.array(dtype=wp.int32),
    free: wp.array(dtype=wp.int32),
    boundary: wp.array(dtype=wp.int32),
    min_cos: float,
    area_eps: float,
    candidate: wp.array(dtype=wp.int32),
    vertex_claim: wp.array(dtype=wp.uint32),
):
    e = wp.tid()
    candidate[e] = 0
    f0 = edge_faces[e, 0]
    f1 = edge_faces[e, 1]
    if f1 < 0:
        return  # boundary edges never flip
    a = edges[e, 0]
    b = edges[e, 1]
    if free[a] == 0 and free[b] == 0:
        return
    c = third_vertex(faces, f0, a, b)
    d = third_vertex(faces, f1, a, b)
    if is_neighbor(nbr_offsets, nbrs, c, d):
        return
    va = valence(nbr_offsets, a)
    vb = valence(nbr_offsets, b)
    vc = valence(nbr_offsets, c)
    vd = valence(nbr_offsets, d)
    if va - 1 < min_valence(boundary, a) or vb - 1 < min_valence(boundary, b):
        return
    ta = target_valence(boundary, a)
    tb = target_valence(boundary, b)
    tc = target_valence(boundary, c)
    td = target_valence(boundary, d)
    before = squared(va - ta) + squared(vb - tb) + squared(vc - tc) + squared(vd - td)
    after = squared(va - 1 - ta) + squared(vb - 1 - tb) + squared(vc + 1 - tc) + squared(vd + 1 - td)
    if after >= before:
        return
    # The new faces (a, d, c) and (d, b, c) (in some winding) must each keep a free corner.
    if free[c] == 0 and free[d] == 0 and (free[a] == 0 or free[b] == 0):
        return

    x = oriented_corner(faces, f0, c, 1)
    y = oriented_corner(faces, f0, c, 2)
    px = positions[x]
    py = positions[y]
    pc = positions[c]
    pd = positions[d]
    old_n = triangle_normal(px, py, pc) + triangle_normal(py, px, pd)
    n0 = triangle_normal(px, pd, pc)
    n1 = triangle_normal(pd, py, pc)
    # A non-convex quad folds: the new faces would point away from each other and from the old pair.
    if not normals_agree(old_n, n0, min_cos, area_eps) or not normals_agree(old_n, n1, min_cos, area_eps):
        return
    if not normals_agree(n0, n1, min_cos, area_eps):
        return

    candidate[e] = 1
    prio = edge_priority(e)
    wp.atomic_max(vertex_claim, a, prio)
    wp.atomic_max(vertex_claim, b, prio)
    wp.atomic_max(vertex_claim, c, prio)
    wp.atomic_max(vertex_claim, d, prio)


@wp.kernel(enable_backward=False)
def apply_won_flips(
    edges: wp.array2d(dtype=wp.int32),
    edge_faces: wp.array2d(dtype=wp.int32),
    candidate: wp.array(dtype=wp.int32),
    vertex_claim: wp.array(dtype=wp.uint32),
    faces: wp.array2d(dtype=wp.int32),
    flip_count: wp.array(dtype=wp.int32),
):
    """Rewrite the two faces of every winning flip in place. Winners share no vertex, hence no face,
    and every valence they read is their own, so the flips commute."""
    e = wp.tid()
    if candidate[e] == 0:
        return
    a = edges[e, 0]
    b = edges[e, 1]
    f0 = edge_faces[e, 0]
    f1 = edge_faces[e, 1]
    c = third_vertex(faces, f0, a, b)
    d = third_vertex(faces, f1, a, b)
    prio = edge_priority(e)
    if vertex_claim[a] != prio or vertex_claim[b] != prio or vertex_claim[c] != prio or vertex_claim[d] != prio:
        return
    x = oriented_corner(faces, f0, c, 1)
    y = oriented_corner(faces, f0, c, 2)
    faces[f0, 0] = x
    faces[f0, 1] = d
    faces[f0, 2] = c
    faces[f1, 0] = d
    faces[f1, 1] = y
    faces[f1, 2] = c
    wp.atomic_add(flip_count, 0, 1)


# ---------------------------------------------------------------------------------------------
# Tangential smoothing and projection back onto the input surface.
# ---------------------------------------------------------------------------------------------


@wp.kernel(enable_backward=False)
def face_normal_sums(
    positions: wp.array(dtype=wp.vec3), faces: wp.array2d(dtype=wp.int32), normals: wp.array(dtype=wp.vec3)
):
    """Area-weighted vertex normals (unnormalized): each face adds twice its area times its unit normal."""
    f = wp.tid()
    i0 = faces[f, 0]
    i1 = faces[f, 1]
    i2 = faces[f, 2]
    n = triangle_normal(positions[i0], positions[i1], positions[i2])
    wp.atomic_add(normals, i0, n)
    wp.atomic_add(normals, i1, n)
    wp.atomic_add(normals, i2, n)


@wp.kernel(enable_backward=False)
def tangential_smooth(
    positions: wp.array(dtype=wp.vec3),
    normals: wp.array(dtype=wp.vec3),
    nbr_offsets: wp.array(dtype=wp.int32),
    nbrs: wp.array(dtype=wp.int32),
    movable: wp.array(dtype=wp.int32),
    step: float,
    smoothed: wp.array(dtype=wp.vec3),
):
    """Move each movable vertex by `step` times the neighbour centroid's offset, with the normal
    component removed so the surface does not shrink (Botsch & Kobbelt 2004)."""
    v = wp.tid()
    p = positions[v]
    smoothed[v] = p
    start = nbr_offsets[v]
    count = nbr_offsets[v + 1] - start
    if movable[v] == 0 or count == 0:
        return
    centroid = wp.vec3(0.0)
    for i in range(start, start + count):
        centroid += positions[nbrs[i]]
    offset = centroid / float(count) - p
    n = normals[v]
    n_len = wp.length(n)
    if n_len > 0.0:
        n = n / n_len
        offset = offset - wp.dot(offset, n) * n
    smoothed[v] = p + step * offset


@wp.kernel(enable_backward=False)
def mark_folded_faces(
    before: wp.array(dtype=wp.vec3),
    after: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    min_cos: float,
    area_eps: float,
    revert: wp.array(dtype=wp.int32),
):
    """Flag the corners of every face that a vertex move turned too far or made degenerate."""
    f = wp.tid()
    i0 = faces[f, 0]
    i1 = faces[f, 1]
    i2 = faces[f, 2]
    old_n = triangle_normal(before[i0], before[i1], before[i2])
    if wp.length(old_n) <= area_eps:
        return  # already degenerate: no direction to keep, and moving may only help
    new_n = triangle_normal(after[i0], after[i1], after[i2])
    if not normals_agree(old_n, new_n, min_cos, area_eps):
        # Same value from every writer: a plain store is race-free enough.
        revert[i0] = 1
        revert[i1] = 1
        revert[i2] = 1


@wp.kernel(enable_backward=False)
def revert_marked(
    before: wp.array(dtype=wp.vec3),
    revert: wp.array(dtype=wp.int32),
    after: wp.array(dtype=wp.vec3),
    movable: wp.array(dtype=wp.int32),
):
    v = wp.tid()
    if revert[v] != 0:
        after[v] = before[v]
        movable[v] = 0


@wp.kernel(enable_backward=False)
def project_to_surface(
    surface: wp.uint64,
    positions: wp.array(dtype=wp.vec3),
    movable: wp.array(dtype=wp.int32),
    max_distance: float,
    projected: wp.array(dtype=wp.vec3),
    face: wp.array(dtype=wp.int32),
    barycentric: wp.array(dtype=wp.vec3),
):
    """Closest point on the reference surface for every movable vertex (face = -1: left as is)."""
    v = wp.tid()
    p = positions[v]
    projected[v] = p
    face[v] = -1
    if movable[v] == 0:
        return
    q = wp.mesh_query_point_no_sign(surface, p, max_distance)
    if q.result:
        projected[v] = wp.mesh_eval_position(surface, q.face, q.u, q.v)
        face[v] = q.face
        barycentric[v] = wp.vec3(q.u, q.v, 1.0 - q.u - q.v)


@wp.kernel(enable_backward=False)
def interpolate_attributes(
    reference: wp.array2d(dtype=float),
    reference_faces: wp.array2d(dtype=wp.int32),
    face: wp.array(dtype=wp.int32),
    barycentric: wp.array(dtype=wp.vec3),
    values: wp.array2d(dtype=float),
):
    """values[v, k] = the reference attribute at vertex v's projected point (rows with face -1 kept)."""
    v, k = wp.tid()
    f = face[v]
    if f < 0:
        return
    w = barycentric[v]
    values[v, k] = (
        w[0] * reference[reference_faces[f, 0], k]
        + w[1] * reference[reference_faces[f, 1], k]
        + w[2] * reference[reference_faces[f, 2], k]
    )
