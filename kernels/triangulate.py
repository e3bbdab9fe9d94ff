"""Geometric-set selection (paper eq. 8) and the per-surfel fast Gaussian triangulation (paper §3.4).

Every kernel is one thread per surfel (or per candidate face) of the *active* set: the host compacts the
masked surfels first. Row i of the (M, K) scratch arrays belongs to surfel i only, so no thread writes
another's row.

Visibility on the tangent plane (figure (b), after Gopi et al. 2000). The candidates of surfel i are
projected onto its tangent plane, q_j in R^2 with the surfel at the origin. Candidate j is *visible* when
its perpendicular bisector is an edge of the centre's 2-D Voronoi cell among the candidates, i.e. when no
set of closer neighbours' bisector half-planes {x : x.q_m <= |q_m|^2 / 2} already hides it; these are
exactly the centre's neighbours in the Delaunay triangulation of the projected candidate set. It is
computed by inversion: the bisector constraint of q_j is x.a_j <= 1/2 with a_j = q_j / |q_j|^2, and the
non-redundant constraints are the vertices of conv({0} u {a_j}). Since a_j lies on the ray of q_j, the
angular order of the candidates is the angular order of the a_j, and one Graham scan over it, started at a
known hull vertex (the origin when an angular gap >= 180 deg leaves the centre on the boundary, else the
nearest candidate), gives the hull in O(K) after the angular sort. Points on a hull edge (cocircular
candidates) count as visible; the face-level conflict resolution below settles the diagonal.

Face acceptance (manifoldness). Each surfel emits its fan (centre, s_c, s_c+1) over angularly adjacent
visible neighbours whose angle at the centre lies in [min_angle, max_angle] (a wider gap is a boundary).
Faces are keyed by their sorted vertex triple and counted: `votes` is the number of fans that produced the
face (1..3). Faces are oriented counter-clockwise seen from the summed vertex normals. A face's priority is
votes + 0.5 * (smallest interior angle in 3-D / 60 deg), so agreement dominates and shape breaks ties.
Two faces conflict when they hold the same *directed* half-edge (they overlap on the same side of an edge,
or disagree in orientation). Conflicts are resolved in synchronous rounds (a parallel greedy maximal
independent set): an undecided face is accepted when it beats every undecided competitor (priority, then
lower face index), and rejected as soon as a competitor is accepted. The result equals the sequential
greedy by priority, and every directed half-edge lies in at most one face, so every edge has at most two
faces and those two run in opposite directions: the mesh is edge-manifold and consistently oriented.
"""

import warp as wp

wp.set_module_options({"enable_backward": False})

#: Candidates per surfel: the nearest MAX_CANDIDATES within the adaptive radius.
MAX_CANDIDATES = 16
#: Empty fan slot; larger than every face key so sorting puts it last.
SENTINEL_KEY = wp.constant(wp.int64(0x7FFFFFFFFFFFFFFF))
#: Vertex indices per face key field (21 bits: at most 2,097,152 surfels per triangulation call).
KEY_BITS = 21
FACE_UNDECIDED = wp.constant(0)
FACE_ACCEPTED = wp.constant(1)
FACE_REJECTED = wp.constant(2)
TWO_PI = wp.constant(6.283185307179586)
PI = wp.constant(3.141592653589793)
#: Relative tolerance of the hull turn test: near-collinear inverted points (cocircular) are kept.
HULL_EPS = wp.constant(1.0e-6)


@wp.func
def is_geometric(opacity: float, depth_residual: float, opacity_min: float, tau: float) -> bool:
    """Paper eq. 8: surfel g is geometric when alpha_g > opacity_min and |(T_cw mu_g)_z - D| < tau
    (residual in metres; NaN or inf, e.g. unobserved, fails)."""
    return opacity > opacity_min and wp.abs(depth_residual) < tau


@wp.kernel
def select_geometric(opacity: wp.array(dtype=wp.float32), depth_residual: wp.array(dtype=wp.float32),
                     opacity_min: float, tau: float, out_mask: wp.array(dtype=wp.int32)):
    i = wp.tid()
    out_mask[i] = wp.where(is_geometric(opacity[i], depth_residual[i], opacity_min, tau), 1, 0)


@wp.kernel
def gather_active(mask: wp.array(dtype=wp.int32), inclusive_scan: wp.array(dtype=wp.int32), all_active: int,
                  positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                  out_positions: wp.array(dtype=wp.vec3), out_normals: wp.array(dtype=wp.vec3),
                  out_index: wp.array(dtype=wp.int32)):
    """Compact the masked surfels (all of them when all_active: mask and scan are not read); normals are
    renormalized (unit length is assumed downstream)."""
    i = wp.tid()
    a = i
    if all_active == 0:
        if mask[i] == 0:
            return
        a = inclusive_scan[i] - 1
    out_positions[a] = positions[i]
    out_normals[a] = wp.normalize(normals[i])
    out_index[a] = i


@wp.kernel
def neighbourhood_scale(cand_dist: wp.array2d(dtype=wp.float32), cand_idx: wp.array2d(dtype=wp.int32),
                        k: int, duplicate_distance: float, radius_factor: float, max_radius: float,
                        out_keep: wp.array(dtype=wp.int32), out_spacing: wp.array(dtype=wp.float32),
                        out_radius: wp.array(dtype=wp.float32)):
    """From the k nearest (excluding self): drop a surfel that repeats a lower-indexed one (closer than
    duplicate_distance), the local spacing = mean distance to the k nearest non-duplicates, and the
    adaptive search radius = radius_factor * spacing, capped at max_radius (0 when none found)."""
    i = wp.tid()
    keep = int(1)
    total = float(0.0)
    n = int(0)
    for c in range(k):
        d = cand_dist[i, c]
        if d <= duplicate_distance:
            if cand_idx[i, c] < i:
                keep = 0
        elif d < wp.inf:
            total += d
            n += 1
    spacing = wp.where(n > 0, total / float(wp.max(n, 1)), 0.0)
    out_keep[i] = keep
    out_spacing[i] = spacing
    out_radius[i] = wp.min(radius_factor * spacing, max_radius)


@wp.func
def tangent_u(n: wp.vec3):
    """First unit tangent of normal n (branchless orthonormal basis, Duff et al. 2017)."""
    s = wp.where(n[2] >= 0.0, 1.0, -1.0)
    a = -1.0 / (s + n[2])
    return wp.vec3(1.0 + s * n[0] * n[0] * a, s * n[0] * n[1] * a, -s * n[0])


@wp.func
def inverted(c: int, row: int, su: wp.array2d(dtype=wp.float32), sv: wp.array2d(dtype=wp.float32)):
    """The inverted point a = q / |q|^2 of sorted candidate c; c = -1 is the origin (the centre)."""
    if c < 0:
        return wp.vec2(0.0, 0.0)
    q = wp.vec2(su[row, c], sv[row, c])
    return q / wp.dot(q, q)


@wp.func
def visible_neighbours(i: int, positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                       keep: wp.array(dtype=wp.int32), cand_idx: wp.array2d(dtype=wp.int32), k: int,
                       normal_consistency: float,
                       su: wp.array2d(dtype=wp.float32), sv: wp.array2d(dtype=wp.float32),
                       sang: wp.array2d(dtype=wp.float32), sidx: wp.array2d(dtype=wp.int32),
                       sstack: wp.array2d(dtype=wp.int32)):
    """Project surfel i's candidates onto its tangent plane, drop normal-inconsistent ones
    (n_i . n_j <= normal_consistency), sort the rest by polar angle into row i of su/sv/sang/sidx, and
    keep the visible ones (module docstring). Returns m; sstack[i, 0:m] are the sorted positions of the
    visible neighbours in counter-clockwise order."""
    p = positions[i]
    n = normals[i]
    t1 = tangent_u(n)
    t2 = wp.cross(n, t1)
    count = int(0)
    for c in range(k):
        j = cand_idx[i, c]
        if j < 0:
            break
        nj = normals[j]
        if keep[j] != 0 and wp.dot(n, nj) > normal_consistency:
            d = positions[j] - p
            u = wp.dot(d, t1)
            v = wp.dot(d, t2)
            if u * u + v * v > 1.0e-16:
                ang = wp.atan2(v, u)
                pos = count
                while pos > 0:
                    if sang[i, pos - 1] <= ang:
                        break
                    su[i, pos] = su[i, pos - 1]
                    sv[i, pos] = sv[i, pos - 1]
                    sang[i, pos] = sang[i, pos - 1]
                    sidx[i, pos] = sidx[i, pos - 1]
                    pos -= 1
                su[i, pos] = u
                sv[i, pos] = v
                sang[i, pos] = ang
                sidx[i, pos] = j
                count += 1
    if count < 3:
        for c in range(count):
            sstack[i, c] = c
        return count
    # Largest angular gap: >= 180 deg means the centre lies on the hull of its neighbourhood.
    gap_max = float(-1.0)
    gap_at = int(0)
    for c in range(count):
        g = float(0.0)
        if c == count - 1:
            g = sang[i, 0] + TWO_PI - sang[i, c]
        else:
            g = sang[i, c + 1] - sang[i, c]
        if g > gap_max:
            gap_max = g
            gap_at = c
    origin_on_hull = gap_max >= PI
    start = int(0)
    if origin_on_hull:
        start = (gap_at + 1) % count
    else:
        best = float(wp.inf)
        for c in range(count):
            r2 = su[i, c] * su[i, c] + sv[i, c] * sv[i, c]
            if r2 < best:
                best = r2
                start = c
    top = int(0)
    if origin_on_hull:
        sstack[i, 0] = -1
        top = 1
    for s in range(count + 1):
        c = int(0)
        if s < count:
            c = (start + s) % count
        elif origin_on_hull:
            c = -1
        else:
            c = start
        pc = inverted(c, i, su, sv)
        while top >= 2:
            pa = inverted(sstack[i, top - 2], i, su, sv)
            pb = inverted(sstack[i, top - 1], i, su, sv)
            e1 = pb - pa
            e2 = pc - pb
            turn = e1[0] * e2[1] - e1[1] * e2[0]
            if turn >= -HULL_EPS * wp.length(e1) * wp.length(e2):
                break
            top -= 1
        sstack[i, top] = c
        top += 1
    # Drop the closing repeat (and the leading origin) so the row lists neighbours only.
    m = top - 1
    if origin_on_hull:
        m = top - 2
        for c in range(m):
            sstack[i, c] = sstack[i, c + 1]
    return m


@wp.kernel
def filter_normals(positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                   keep: wp.array(dtype=wp.int32), cand_idx: wp.array2d(dtype=wp.int32), k: int,
                   spacing: wp.array(dtype=wp.float32), min_cos: float, out_normals: wp.array(dtype=wp.vec3)):
    """Bilateral normal filter: n_i' = normalize(n_i + sum of w_j n_j over the candidates with n_i . n_j > min_cos),
    w_j = exp(-|mu_j - mu_i|^2 / (2 s^2)) with s the local spacing. Depth noise tilts each surfel's normal on its
    own (Kinect-like noise: 15 deg median on the studio's far walls, where the fans' consistency test allows 26
    deg between neighbours); the weighted mean over the nearest ring is steadier, neighbours across a crease,
    beyond min_cos, stay out of it, and on a curved surface the near weights keep the mean's tilt small."""
    i = wp.tid()
    n = wp.normalize(normals[i])
    out_normals[i] = n
    s = spacing[i]
    if keep[i] == 0 or s <= 0.0:
        return
    total = n
    for c in range(k):
        j = cand_idx[i, c]
        if j < 0:
            break
        nj = wp.normalize(normals[j])
        if keep[j] != 0 and wp.dot(n, nj) > min_cos:
            d = positions[j] - positions[i]
            total += wp.exp(-wp.dot(d, d) / (2.0 * s * s)) * nj
    out_normals[i] = wp.normalize(total)


@wp.kernel
def refine_positions(positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                     keep: wp.array(dtype=wp.int32), cand_idx: wp.array2d(dtype=wp.int32), k: int,
                     normal_consistency: float, spacing: wp.array(dtype=wp.float32),
                     su: wp.array2d(dtype=wp.float32), sv: wp.array2d(dtype=wp.float32),
                     sang: wp.array2d(dtype=wp.float32), sidx: wp.array2d(dtype=wp.int32),
                     sstack: wp.array2d(dtype=wp.int32), out_positions: wp.array(dtype=wp.vec3)):
    """Figure (c): move the mean along its own normal onto the weighted average of its visible
    neighbours' local planes. Neighbour j's plane passes through mu_j with the bisecting normal
    normalize(n_i + n_j) (on a sphere or cylinder every sample lies on it exactly, so curved surfaces do
    not shrink); t_j is the signed distance along n_i from mu_i to that plane. The weights are
    w_j = exp(-|q_j|^2 / (2 s^2)) with q_j the tangent-plane offset and s the local spacing, plus weight 1
    for the centre itself (t = 0), so an isolated surfel stays put. mu_i' = mu_i + n_i sum(w t) / sum(w)."""
    i = wp.tid()
    p = positions[i]
    out_positions[i] = p
    s = spacing[i]
    if keep[i] == 0 or s <= 0.0:
        return
    n = normals[i]
    m = visible_neighbours(i, positions, normals, keep, cand_idx, k, normal_consistency, su, sv, sang, sidx, sstack)
    w_sum = float(1.0)
    t_sum = float(0.0)
    for c in range(m):
        a = sstack[i, c]
        j = sidx[i, a]
        nij = wp.normalize(n + normals[j])
        t = wp.dot(positions[j] - p, nij) / wp.dot(n, nij)
        q2 = su[i, a] * su[i, a] + sv[i, a] * sv[i, a]
        w = wp.exp(-q2 / (2.0 * s * s))
        w_sum += w
        t_sum += w * t
    out_positions[i] = p + n * (t_sum / w_sum)


@wp.func
def face_key(a: int, b: int, c: int):
    """Sorted vertex triple packed into 63 bits (KEY_BITS per index)."""
    lo = wp.min(a, wp.min(b, c))
    hi = wp.max(a, wp.max(b, c))
    mid = a + b + c - lo - hi
    return (wp.int64(lo) << wp.int64(42)) | (wp.int64(mid) << wp.int64(21)) | wp.int64(hi)


@wp.kernel
def fan_triangles(positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3),
                  keep: wp.array(dtype=wp.int32), cand_idx: wp.array2d(dtype=wp.int32), k: int,
                  normal_consistency: float, min_angle: float, max_angle: float,
                  su: wp.array2d(dtype=wp.float32), sv: wp.array2d(dtype=wp.float32),
                  sang: wp.array2d(dtype=wp.float32), sidx: wp.array2d(dtype=wp.int32),
                  sstack: wp.array2d(dtype=wp.int32), out_keys: wp.array(dtype=wp.int64)):
    """Figures (d)-(e): surfel i's fan over its angularly sorted visible neighbours on the refined
    positions; a triangle between consecutive neighbours is emitted when the angle it subtends at the
    centre lies in [min_angle, max_angle] (radians). Slots out_keys[i*K : (i+1)*K] hold face keys or
    SENTINEL_KEY."""
    i = wp.tid()
    base = i * MAX_CANDIDATES
    for t in range(MAX_CANDIDATES):
        out_keys[base + t] = SENTINEL_KEY
    if keep[i] == 0:
        return
    m = visible_neighbours(i, positions, normals, keep, cand_idx, k, normal_consistency, su, sv, sang, sidx, sstack)
    if m < 2:
        return
    pairs = wp.where(m >= 3, m, 1)
    for c in range(pairs):
        a = sstack[i, c]
        b = sstack[i, (c + 1) % m]
        g = sang[i, b] - sang[i, a]
        if g < 0.0:
            g += TWO_PI
        if m == 2 and g > PI:
            g = TWO_PI - g
        if g >= min_angle and g <= max_angle:
            out_keys[base + c] = face_key(i, sidx[i, a], sidx[i, b])


@wp.kernel
def mark_run_heads(keys: wp.array(dtype=wp.int64), out_heads: wp.array(dtype=wp.int32)):
    """1 at the first slot of each run of equal (non-sentinel) keys in a sorted key array."""
    s = wp.tid()
    key = keys[s]
    head = int(0)
    if key != SENTINEL_KEY:
        head = 1
        if s > 0:
            if keys[s - 1] == key:
                head = 0
    out_heads[s] = head


@wp.func
def min_interior_angle(pa: wp.vec3, pb: wp.vec3, pc: wp.vec3):
    """Smallest interior angle of triangle (pa, pb, pc) in radians (0 when degenerate)."""
    ab = wp.normalize(pb - pa)
    ac = wp.normalize(pc - pa)
    bc = wp.normalize(pc - pb)
    a0 = wp.acos(wp.clamp(wp.dot(ab, ac), -1.0, 1.0))
    a1 = wp.acos(wp.clamp(-wp.dot(ab, bc), -1.0, 1.0))
    return wp.min(wp.min(a0, a1), PI - a0 - a1)


@wp.kernel
def gather_faces(keys: wp.array(dtype=wp.int64), heads: wp.array(dtype=wp.int32),
                 inclusive_scan: wp.array(dtype=wp.int32), count: int,
                 positions: wp.array(dtype=wp.vec3), normals: wp.array(dtype=wp.vec3), min_votes: int,
                 out_faces: wp.array(dtype=wp.vec3i), out_votes: wp.array(dtype=wp.int32),
                 out_priority: wp.array(dtype=wp.float32), out_state: wp.array(dtype=wp.int32)):
    """One candidate face per key run: its vertices oriented counter-clockwise about the summed vertex
    normals, its votes (run length), its priority and its initial state (rejected below min_votes)."""
    s = wp.tid()
    if heads[s] == 0:
        return
    f = inclusive_scan[s] - 1
    key = keys[s]
    votes = int(1)
    while s + votes < count:
        if keys[s + votes] != key:
            break
        votes += 1
    mask = (wp.int64(1) << wp.int64(21)) - wp.int64(1)
    a = int(key >> wp.int64(42))
    b = int((key >> wp.int64(21)) & mask)
    c = int(key & mask)
    pa = positions[a]
    pb = positions[b]
    pc = positions[c]
    n = normals[a] + normals[b] + normals[c]
    if wp.dot(wp.cross(pb - pa, pc - pa), n) < 0.0:
        tmp = b
        b = c
        c = tmp
    out_faces[f] = wp.vec3i(a, b, c)
    out_votes[f] = votes
    quality = min_interior_angle(pa, pb, pc) / (PI / 3.0)
    out_priority[f] = float(votes) + 0.5 * quality
    out_state[f] = wp.where(votes >= min_votes, FACE_UNDECIDED, FACE_REJECTED)


@wp.kernel
def halfedge_keys(faces: wp.array(dtype=wp.vec3i), out_keys: wp.array(dtype=wp.int64),
                  out_values: wp.array(dtype=wp.int32)):
    """Directed half-edge e of face f: key (u << 21) | v, value 3 f + e."""
    f = wp.tid()
    tri = faces[f]
    for e in range(3):
        u = tri[e]
        v = tri[(e + 1) % 3]
        out_keys[3 * f + e] = (wp.int64(u) << wp.int64(21)) | wp.int64(v)
        out_values[3 * f + e] = 3 * f + e


@wp.kernel
def halfedge_slots(sorted_values: wp.array(dtype=wp.int32), out_slot: wp.array(dtype=wp.int32)):
    """Where each half-edge landed in the sorted order."""
    s = wp.tid()
    out_slot[sorted_values[s]] = s


@wp.func
def competitor_verdict(g: int, f: int, state: wp.array(dtype=wp.int32), priority: wp.array(dtype=wp.float32)):
    """2: competitor g is accepted (f must go); 1: g is undecided and beats f; 0: g does not matter."""
    sg = state[g]
    if sg == FACE_ACCEPTED:
        return 2
    if sg == FACE_UNDECIDED:
        if priority[g] > priority[f] or (priority[g] == priority[f] and g < f):
            return 1
    return 0


@wp.kernel
def resolve_round(priority: wp.array(dtype=wp.float32), state_in: wp.array(dtype=wp.int32),
                  sorted_keys: wp.array(dtype=wp.int64), sorted_values: wp.array(dtype=wp.int32),
                  slot: wp.array(dtype=wp.int32), count: int, round_index: int, state_out: wp.array(dtype=wp.int32),
                  undecided: wp.array(dtype=wp.int32)):
    """One synchronous round of the greedy maximal independent set over half-edge conflicts; counts the faces
    still undecided after it in undecided[round_index]."""
    f = wp.tid()
    st = state_in[f]
    if st != FACE_UNDECIDED:
        state_out[f] = st
        return
    verdict = int(0)
    for e in range(3):
        s = slot[3 * f + e]
        key = sorted_keys[s]
        t = s - 1
        while t >= 0:
            if sorted_keys[t] != key:
                break
            verdict = wp.max(verdict, competitor_verdict(sorted_values[t] // 3, f, state_in, priority))
            t -= 1
        t = s + 1
        while t < count:
            if sorted_keys[t] != key:
                break
            verdict = wp.max(verdict, competitor_verdict(sorted_values[t] // 3, f, state_in, priority))
            t += 1
    if verdict == 2:
        state_out[f] = FACE_REJECTED
    elif verdict == 0:
        state_out[f] = FACE_ACCEPTED
    else:
        state_out[f] = FACE_UNDECIDED
        wp.atomic_add(undecided, round_index, 1)


@wp.kernel
def flag_state(state: wp.array(dtype=wp.int32), value: int, out_flags: wp.array(dtype=wp.int32)):
    f = wp.tid()
    out_flags[f] = wp.where(state[f] == value, 1, 0)


@wp.kernel
def write_accepted(faces: wp.array(dtype=wp.vec3i), flags: wp.array(dtype=wp.int32),
                   inclusive_scan: wp.array(dtype=wp.int32), active_index: wp.array(dtype=wp.int32),
                   out_faces: wp.array2d(dtype=wp.int32)):
    """Accepted faces, with vertex indices mapped back from the active set to the caller's indexing."""
    f = wp.tid()
    if flags[f] != 0:
        o = inclusive_scan[f] - 1
        tri = faces[f]
        for e in range(3):
            out_faces[o, e] = active_index[tri[e]]


@wp.kernel
def scatter_positions(active_index: wp.array(dtype=wp.int32), refined: wp.array(dtype=wp.vec3),
                      out_vertices: wp.array(dtype=wp.vec3)):
    a = wp.tid()
    out_vertices[active_index[a]] = refined[a]
