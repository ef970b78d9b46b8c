"""Self-contact of the boundary surface: a penalty on the point-triangle distance.

Energy
------
Every boundary vertex s (position x_s) is kept at least the contact thickness delta
[m] away from every boundary triangle t it may touch. With d_st the distance from x_s
to triangle t, the contact energy sums over every pair closer than the thickness,

    E_c = sum_(s, t) (k_s / 2) (delta - d_st)^2    for d_st < delta, else 0,

k_s [N/m] the vertex's penalty stiffness (host side: k_s = kappa A_s, kappa [Pa/m] the
area stiffness, A_s the vertex's share of the rest surface area). "May touch" excludes
every triangle whose rest distance to s is below an exclusion distance (the triangles
that contain s, and any that touch it at rest), a fixed set. The distance to one triangle
is C1 off the triangle, and each term is C1 where it starts (a quadratic from zero), so
E_c is C1 and Newton converges on it. (The penalty of the nearest triangle alone, a
minimum over the family, has a kink wherever two triangles are equally near, as in the
dent a pressed vertex makes in the facing wall: the implicit solver's line search stalled
there, BENCHMARKS.md. The price of the sum: near an edge or a corner of the facing
surface, within the thickness, two or more triangles push, so the penalty is locally
stiffer there, by the number of triangles, at the 1e-3-of-delta penetrations it works at.)
Its force is the exact gradient.

Derivative
----------
The closest point is c = sum_i w_i x_i (barycentric weights w of the triangle's nodes
x_0, x_1, x_2), d = |x_s - c|, n = (x_s - c) / d. The weights minimise the distance, so
their own derivative drops out (envelope theorem) and

    dd/dx_s = n,   dd/dx_i = -w_i n,

    f_s = -dE/dx_s = k (delta - d) n,   f_i = -w_i f_s.

The forces sum to zero (sum w_i = 1) and their moment about c is (x_s - c) x f_s = 0:
contact conserves linear and angular momentum, and the reaction on the triangle is
equal and opposite to the action on the vertex.

Stiffness, for the time step
----------------------------
Along n the pair's Hessian is k g g^T (x) n n^T with g = (1, -w_0, -w_1, -w_2); its
curvature terms, -k (delta - d) d^2d/dx^2, are zero on a triangle's face and negative
(softening, of size k (delta - d) / d) at an edge or corner, so they do not tighten the
limit. Gershgorin on M^-1 K bounds the highest contact frequency by

    omega_c^2 <= max_a (1 / m_a) sum_{pairs p with a} 2 k_p |g_a|

(row sum of |K_ab| is k |g_a| sum_b |g_b| = 2 k |g_a|), accumulated by
``contact_stiffness_kernel`` over the pairs within a search radius.

Broad phase
-----------
The energy, the time-step bound, the step limit and the pass-through diagnostics query the
BVH of a ``wp.Mesh`` over the current surface (``wp.mesh_query_aabb``). The force pass, which runs every step, reads Verlet
lists instead: ``build_candidates_kernel`` stores, per vertex, the admissible triangles
within thickness + skin, and they stay exact until some surface vertex has moved skin / 2
(``gather_points_kernel`` tracks the largest motion). With nothing near, a step's contact
cost is one pass over the surface vertices.

Precision: float32; x_s - c is formed from differences of nearby coordinates, exact to
about ulp(0.1 m) = 7e-9 m, 4e-5 of a 0.2 mm thickness.
"""

import warp as wp

NO_FACE = wp.constant(-1)


@wp.func
def triangle_closest_weights(p: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """Barycentric weights (w_a, w_b, w_c) of the point of triangle abc closest to p.

    Ericson, Real-Time Collision Detection (2005), 5.1.5: the Voronoi regions of the
    vertices, then the edges, then the face. Weights are >= 0 and sum to 1.
    """
    ab = b - a
    ac = c - a
    ap = p - a
    d1 = wp.dot(ab, ap)
    d2 = wp.dot(ac, ap)
    if d1 <= 0.0 and d2 <= 0.0:
        return wp.vec3(1.0, 0.0, 0.0)
    bp = p - b
    d3 = wp.dot(ab, bp)
    d4 = wp.dot(ac, bp)
    if d3 >= 0.0 and d4 <= d3:
        return wp.vec3(0.0, 1.0, 0.0)
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        v = d1 / (d1 - d3)
        return wp.vec3(1.0 - v, v, 0.0)
    cp = p - c
    d5 = wp.dot(ab, cp)
    d6 = wp.dot(ac, cp)
    if d6 >= 0.0 and d5 <= d6:
        return wp.vec3(0.0, 0.0, 1.0)
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        w = d2 / (d2 - d6)
        return wp.vec3(1.0 - w, 0.0, w)
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        w = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        return wp.vec3(0.0, 1.0 - w, w)
    denom = 1.0 / (va + vb + vc)
    v = vb * denom
    w = vc * denom
    return wp.vec3(1.0 - v - w, v, w)


@wp.func
def weighted_point(w: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3) -> wp.vec3:
    """sum_i w_i x_i [m]."""
    return w[0] * a + w[1] * b + w[2] * c


@wp.func
def pair_closest(x: wp.vec3, points: wp.array(dtype=wp.vec3), tris: wp.array2d(dtype=wp.int32),
                 t: int):
    """(closest-point weights, distance [m]) of point x to triangle t."""
    a = points[tris[t, 0]]
    b = points[tris[t, 1]]
    c = points[tris[t, 2]]
    w = triangle_closest_weights(x, a, b, c)
    return w, wp.length(x - weighted_point(w, a, b, c))


@wp.func
def nearest_face(
    mesh: wp.uint64,
    s: int,
    radius: float,
    points: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    exclusion: float,
):
    """Nearest admissible triangle to surface vertex s within ``radius`` [m].

    Candidates come from the BVH (triangles whose box overlaps the box of half-width
    ``radius`` around x_s); a triangle is admissible when its rest distance to s is at
    least ``exclusion`` (this drops the triangles that contain s and any that touch it
    at rest). Returns (face, weights, distance, rest distance) [-, -, m, m]; face = -1 when
    none is within radius.
    """
    x = points[s]
    r = wp.vec3(radius, radius, radius)
    query = wp.mesh_query_aabb(mesh, x - r, x + r)
    best = int(NO_FACE)
    best_w = wp.vec3(0.0)
    best_d = float(radius)
    best_rest = float(0.0)
    for t in query:
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i == s or j == s or k == s:
            continue
        w = triangle_closest_weights(x, points[i], points[j], points[k])
        d = wp.length(x - weighted_point(w, points[i], points[j], points[k]))
        if d < best_d:
            X = rest[s]
            w0 = triangle_closest_weights(X, rest[i], rest[j], rest[k])
            d0 = wp.length(X - weighted_point(w0, rest[i], rest[j], rest[k]))
            if d0 >= exclusion:
                best = t
                best_w = w
                best_d = d
                best_rest = d0
    return best, best_w, best_d, best_rest


@wp.func
def contact_normal(x: wp.vec3, c: wp.vec3, d: float, a: wp.vec3, b: wp.vec3,
                   e: wp.vec3) -> wp.vec3:
    """(x - c) / d, or the triangle's unit normal when d is too small to give a direction."""
    if d > 1.0e-12:
        return (x - c) / d
    return wp.normalize(wp.cross(b - a, e - a))


@wp.kernel
def gather_points_kernel(
    q: wp.array(dtype=wp.vec3),
    q_lo: wp.array(dtype=wp.vec3),
    nodes: wp.array(dtype=wp.int32),
    built: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    max_move: wp.array(dtype=float),
):
    """points[s] = q + q_lo of node nodes[s] [m]; max_move[0] = max_s |points[s] - built[s]|.

    ``built`` holds the positions the candidate lists were built at; ``max_move`` must be
    zeroed when they are (it only grows).
    """
    s = wp.tid()
    n = nodes[s]
    x = q[n] + q_lo[n]
    points[s] = x
    wp.atomic_max(max_move, 0, wp.length(x - built[s]))


@wp.kernel
def build_candidates_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    radius: float,
    exclusion: float,
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    overflow: wp.array(dtype=wp.int32),
):
    """Verlet lists: the admissible triangles within ``radius`` [m] of each surface vertex.

    With radius = thickness + skin the list of vertex s holds every triangle that can come
    within the thickness while no surface vertex has moved more than skin / 2 since (the
    distance of a pair changes by at most the motion of its vertex plus that of its
    triangle). ``overflow[0]`` gets the largest count that did not fit.
    """
    s = wp.tid()
    x = points[s]
    X = rest[s]
    r = wp.vec3(radius, radius, radius)
    query = wp.mesh_query_aabb(mesh, x - r, x + r)
    capacity = candidates.shape[1]
    n = int(0)
    for t in query:
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i != s and j != s and k != s:
            w = triangle_closest_weights(x, points[i], points[j], points[k])
            if wp.length(x - weighted_point(w, points[i], points[j], points[k])) < radius:
                w0 = triangle_closest_weights(X, rest[i], rest[j], rest[k])
                if wp.length(X - weighted_point(w0, rest[i], rest[j], rest[k])) >= exclusion:
                    if n < capacity:
                        candidates[s, n] = t
                    n += 1
    count[s] = wp.min(n, capacity)
    if n > capacity:
        wp.atomic_max(overflow, 0, n)


@wp.func
def nearest_candidate(
    s: int,
    radius: float,
    points: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
):
    """Nearest triangle of vertex s's Verlet list within ``radius`` [m]: (face, weights,
    distance), face = -1 when none. The same pair as :func:`nearest_face` while the list
    is valid."""
    x = points[s]
    best = int(NO_FACE)
    best_w = wp.vec3(0.0)
    best_d = float(radius)
    for c in range(count[s]):
        t = candidates[s, c]
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        w = triangle_closest_weights(x, points[i], points[j], points[k])
        d = wp.length(x - weighted_point(w, points[i], points[j], points[k]))
        if d < best_d:
            best = t
            best_w = w
            best_d = d
    return best, best_w, best_d


@wp.kernel
def contact_force_kernel(
    points: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    nodes: wp.array(dtype=wp.int32),
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    stiffness: wp.array(dtype=float),
    thickness: float,
    f: wp.array(dtype=wp.vec3),
):
    """Contact forces f_s = k (delta - d) n on vertex s, -w_i f_s on the triangle, added to
    f [N], for every triangle of s's Verlet list closer than the thickness.

    One thread per surface vertex; ``f`` is indexed by model node (``nodes[s]``).
    """
    s = wp.tid()
    x = points[s]
    for c in range(count[s]):
        t = candidates[s, c]
        w, d = pair_closest(x, points, tris, t)
        if d < thickness:
            i = tris[t, 0]
            j = tris[t, 1]
            k = tris[t, 2]
            cp = weighted_point(w, points[i], points[j], points[k])
            n = contact_normal(x, cp, d, points[i], points[j], points[k])
            fs = (stiffness[s] * (thickness - d)) * n
            wp.atomic_add(f, nodes[s], fs)
            wp.atomic_add(f, nodes[i], -w[0] * fs)
            wp.atomic_add(f, nodes[j], -w[1] * fs)
            wp.atomic_add(f, nodes[k], -w[2] * fs)


@wp.kernel
def contact_pair_kernel(
    points: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    thickness: float,
    face: wp.array(dtype=wp.int32),
    weights: wp.array(dtype=wp.vec3),
):
    """face[s], weights[s]: the nearest of s's triangles within ``thickness`` (face -1 if
    none), so s is in contact where face[s] >= 0."""
    s = wp.tid()
    face[s] = NO_FACE
    if count[s] == 0:
        return
    t, w, d = nearest_candidate(s, thickness, points, tris, candidates, count)
    face[s] = t
    weights[s] = w


@wp.func
def admissible(X: wp.vec3, rest: wp.array(dtype=wp.vec3), i: int, j: int, k: int,
               exclusion: float) -> float:
    """Rest distance [m] of rest point X to triangle ijk if at least ``exclusion``, else -1."""
    w0 = triangle_closest_weights(X, rest[i], rest[j], rest[k])
    d0 = wp.length(X - weighted_point(w0, rest[i], rest[j], rest[k]))
    if d0 >= exclusion:
        return d0
    return -1.0


@wp.kernel
def step_limit_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    moves: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    radius: float,
    exclusion: float,
    limit: wp.array(dtype=float),
):
    """limit[s]: the largest alpha <= 1 for which the motion alpha * moves keeps surface
    vertex s from closing more than 0.9 of its distance to any admissible triangle within
    ``radius`` [m], the approach measured along the pair's current normal (linearised;
    not an exact continuous collision test)."""
    s = wp.tid()
    x = points[s]
    dx = moves[s]
    r = wp.vec3(radius, radius, radius)
    best = float(1.0)
    for t in wp.mesh_query_aabb(mesh, x - r, x + r):
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i != s and j != s and k != s:
            w, d = pair_closest(x, points, tris, t)
            if d < radius:
                if admissible(rest[s], rest, i, j, k, exclusion) >= 0.0:
                    cp = weighted_point(w, points[i], points[j], points[k])
                    n = contact_normal(x, cp, d, points[i], points[j], points[k])
                    rel = dx - weighted_point(w, moves[i], moves[j], moves[k])
                    m = -wp.dot(rel, n)
                    if m > 0.0:
                        best = wp.min(best, 0.9 * d / m)
    limit[s] = best


@wp.kernel
def contact_energy_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    stiffness: wp.array(dtype=float),
    thickness: float,
    exclusion: float,
    energy: wp.array(dtype=float),
    distance: wp.array(dtype=float),
):
    """energy[s] = sum over admissible triangles t closer than delta of (k_s / 2)
    (delta - d_st)^2 [J]; distance[s] = the nearest such d_st [m] (-1 if none)."""
    s = wp.tid()
    x = points[s]
    r = wp.vec3(thickness, thickness, thickness)
    query = wp.mesh_query_aabb(mesh, x - r, x + r)
    e = float(0.0)
    nearest = float(-1.0)
    for t in query:
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i != s and j != s and k != s:
            w, d = pair_closest(x, points, tris, t)
            if d < thickness:
                if admissible(rest[s], rest, i, j, k, exclusion) >= 0.0:
                    g = thickness - d
                    e += 0.5 * stiffness[s] * g * g
                    if nearest < 0.0 or d < nearest:
                        nearest = d
    energy[s] = e
    distance[s] = nearest


@wp.func
def squeezed(d: float, d0: float, thickness: float, margin: float) -> int:
    """1 if a pair at distance d (rest distance d0) [m] is within ``margin`` of touching
    and has closed half its rest distance to the thickness, else 0: a pair merely near at
    rest (two triangles apart on a fine surface) does not tighten the step until it is
    really squeezed."""
    if d0 >= 0.0 and d < thickness + wp.min(margin, 0.5 * (d0 - thickness)):
        return 1
    return 0


@wp.kernel
def contact_stiffness_kernel(
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    stiffness: wp.array(dtype=float),
    thickness: float,
    margin: float,
    exclusion: float,
    row: wp.array(dtype=float),
):
    """Gershgorin row sums row[a] += 2 k |g_a| [N/m] of the pairs about to touch.

    ``row`` is indexed by surface vertex. A vertex's nearest admissible triangle counts,
    as if active, once within ``thickness + margin`` [m] (so the bound holds before the
    pair closes, at closing speeds up to margin per refresh of the step); each other
    triangle within that reach counts if it is less than ``2 thickness`` farther than the
    nearest. Only those can press on the vertex together with the nearest: approaching a
    surface, a triangle at lateral offset s from the nearest feature is sqrt(d^2 + s^2) - d
    <= s farther, and it touches only if s < thickness; the second thickness leaves room
    for sliding. (Counting every triangle within the margin halved the step on the coarse
    finger at 6 kPa, with no pair touching.)
    """
    s = wp.tid()
    x = points[s]
    radius = thickness + margin
    r = wp.vec3(radius, radius, radius)
    nearest = float(radius)
    for t in wp.mesh_query_aabb(mesh, x - r, x + r):
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i != s and j != s and k != s:
            w, d = pair_closest(x, points, tris, t)
            if d < nearest:
                if squeezed(d, admissible(rest[s], rest, i, j, k, exclusion), thickness,
                            margin) == 1:
                    nearest = d
    if nearest >= radius:
        return
    two_k = 2.0 * stiffness[s]
    for t in wp.mesh_query_aabb(mesh, x - r, x + r):
        i = tris[t, 0]
        j = tris[t, 1]
        k = tris[t, 2]
        if i != s and j != s and k != s:
            w, d = pair_closest(x, points, tris, t)
            if d < nearest + 2.0 * thickness:
                if squeezed(d, admissible(rest[s], rest, i, j, k, exclusion), thickness,
                            margin) == 1:
                    wp.atomic_add(row, s, two_k)
                    wp.atomic_add(row, i, two_k * w[0])
                    wp.atomic_add(row, j, two_k * w[1])
                    wp.atomic_add(row, k, two_k * w[2])


@wp.kernel
def tet_bounds_kernel(
    q: wp.array(dtype=wp.vec3),
    q_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    lowers: wp.array(dtype=wp.vec3),
    uppers: wp.array(dtype=wp.vec3),
):
    """Axis-aligned box of each tet at the positions q + q_lo [m], for a ``wp.Bvh``."""
    e = wp.tid()
    lo = q[tets[e, 0]] + q_lo[tets[e, 0]]
    hi = lo
    for a in range(1, 4):
        x = q[tets[e, a]] + q_lo[tets[e, a]]
        lo = wp.min(lo, x)
        hi = wp.max(hi, x)
    lowers[e] = lo
    uppers[e] = hi


@wp.func
def inside_tet(x: wp.vec3, a: wp.vec3, b: wp.vec3, c: wp.vec3, d: wp.vec3,
               margin: float) -> bool:
    """True when all four barycentric coordinates of x in tet abcd exceed ``margin``."""
    m = wp.mat33(b[0] - a[0], c[0] - a[0], d[0] - a[0],
                 b[1] - a[1], c[1] - a[1], d[1] - a[1],
                 b[2] - a[2], c[2] - a[2], d[2] - a[2])
    det = wp.determinant(m)
    if det == 0.0:
        return False
    lam = wp.inverse(m) * (x - a)
    return (lam[0] > margin and lam[1] > margin and lam[2] > margin
            and 1.0 - lam[0] - lam[1] - lam[2] > margin)


@wp.kernel
def overlap_kernel(
    bvh: wp.uint64,
    q: wp.array(dtype=wp.vec3),
    q_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    nodes: wp.array(dtype=wp.int32),
    margin: float,
    mesh: wp.uint64,
    points: wp.array(dtype=wp.vec3),
    rest: wp.array(dtype=wp.vec3),
    tris: wp.array2d(dtype=wp.int32),
    radius: float,
    exclusion: float,
    inside: wp.array(dtype=wp.int32),
    depth: wp.array(dtype=float),
):
    """Material overlap at each surface vertex: the tet (not one of its own) that holds it.

    A surface vertex lies in the closure of its own tets and, while no two parts of the
    body overlap, in no other: a vertex strictly inside another tet (all barycentric
    coordinates > ``margin``) is material of one part occupying the space of another, a
    wall gone into its neighbour or a fold gone into itself. ``inside[s]`` gets that tet
    (-1 when none) and ``depth[s]`` the vertex's distance to the nearest admissible surface
    triangle within ``radius`` (``radius`` if none), 0 when outside. A diagnostic, not a
    force. ``mesh`` is the refitted surface mesh over ``points``.
    """
    s = wp.tid()
    n = nodes[s]
    x = q[n] + q_lo[n]
    inside[s] = -1
    depth[s] = 0.0
    query = wp.bvh_query_aabb(bvh, x, x)
    e = int(0)
    while wp.bvh_query_next(query, e):
        i = tets[e, 0]
        j = tets[e, 1]
        k = tets[e, 2]
        m = tets[e, 3]
        if i != n and j != n and k != n and m != n:
            if inside_tet(x, q[i] + q_lo[i], q[j] + q_lo[j], q[k] + q_lo[k],
                          q[m] + q_lo[m], margin):
                inside[s] = e
    if inside[s] >= 0:
        t, w, d, d0 = nearest_face(mesh, s, radius, points, rest, tris, exclusion)
        depth[s] = d
