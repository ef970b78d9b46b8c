"""XPBD kernels for linear tetrahedra: the Yeoh material and the volume term as constraints.

XPBD (Macklin, Mueller, Chentanez, "XPBD: position-based simulation of compliant
constrained dynamics", MIG 2016) solves one implicit Euler step of a body whose potential
is a sum of quadratic constraint energies U_j = C_j(x)^2 / (2 alpha_j): from the
prediction x~ = x + h v + h^2 M^-1 f_ext it iterates, one constraint at a time,

    dlambda_j = -(C_j + alpha~_j lambda_j) / (sum_a w_a |grad_a C_j|^2 + alpha~_j),
    x_a += w_a grad_a C_j dlambda_j,     lambda_j += dlambda_j,     alpha~_j = alpha_j / h^2,

w_a = 1 / m_a (per axis: zero on a clamped axis, which therefore never moves). At the
converged point C_j + alpha~_j lambda_j = 0 and M (x - x~) = sum_j grad C_j lambda_j, i.e.
M (x - x~) / h^2 = -sum_j grad U_j: the implicit Euler equations. Any C with
C^2 / (2 alpha) equal to the energy up to a constant gives the same equations; the choice
only changes how fast the iteration gets there.

Deviatoric Yeoh term, one constraint per tet
--------------------------------------------
V0 W_dev = V0 (C10 a + C20 a^2 + C30 a^3), a = I1b - 3 (``kernels/material.py``), is written

    C_e = sqrt((W_dev + 3 C10) / C10) = sqrt(I1b + (C20 a^2 + C30 a^3) / C10),
    alpha_e = 1 / (2 C10 V0) = 1 / (mu0 V0),

so C_e^2 / (2 alpha_e) = V0 W_dev + 3 C10 V0 (a constant off); for neo-Hookean C_e =
sqrt(I1b). Gradient: dC/dF = P_dev / (2 C10 C_e) with P_dev = ``yeoh_dev_pk1``, and
grad_i C = (dC/dF) Dm^-T e_i (i = 1..3), grad_0 = -(their sum), as for the forces in
``kernels/fem.py``. Why this form: C_e >= sqrt(3) is smooth everywhere (no square root of
a vanishing energy, whose gradient has no limit at rest), one lambda per tet covers all
three Yeoh terms, and the compliance is the initial shear modulus. Why not one
constraint per term (C = sqrt(I1b), I1b - 3, (I1b - 3)^(3/2)): the same energy with three
lambdas, three times the work, and a negative C20 would need a negative compliance.
What it costs: every function of I1b has zero gradient at rest (I1b is stationary at
F = I), so the denominator holds only alpha~_e there, and this constraint acts as an
explicit force within the iteration (dx = h^2 M^-1 f_dev, less what was applied).
The substep must then resolve the shear waves, h < 1 / omega_shear (see
``warpfinger.fem.solvers.xpbd``); the stiff part of the body, the volume term, is implicit.

Volumetric term, two options (the explicit solver's)
----------------------------------------------------
* nodal (Bonet-Burton average nodal pressure, ``kernels/fem.py``): one constraint per
  node on its star volume, C_a = v_a / V_a - 1, v_a = sum_{e owns a} v_e / 4,
  alpha_a = 1 / (K V_a), so C_a^2 / (2 alpha_a) = V_a U(J_a) with U = K/2 (J - 1)^2.
  grad_b C_a = (1 / V_a) sum_{e owns a and b} (1/4) dv_e/dx_b, dv_e/dx_1 = (e2 x e3) / 6 etc.
  The per-neighbour sums are gathered into a scratch slot per (node, neighbour) pair
  (``G``, a CSR built on the host), so the denominator is exact.
* element: C_e = J_e - 1 per tet, alpha = 1 / (K V0), grad_i C = (dv_e/dx_i) / V0.

Contact (``kernels/contact.py``)
--------------------------------
Surface vertex s closer than the thickness delta to its nearest admissible triangle
(from the penalty model's Verlet lists): C_s = d_s - delta >= 0, an inequality, with
grad_s C = n, grad_i C = -w_i n (barycentric weights w, the envelope theorem as in
``kernels/contact.py``) and alpha_s = 1 / k_s, so C_s^2 / (2 alpha_s) is the penalty
energy (k_s / 2) (delta - d_s)^2 while active. The multiplier only pushes (lambda >= 0:
clamped after each update). Pairs may share nodes in any order, so contact is a Jacobi
pass: every pair's correction is summed into a buffer and applied at once. Where n_a pairs
share node a, each pair sees that node's mass as n_a m_a (mass splitting; Tonge, Benevolenski,
Voroshilov, "Mass splitting for jitter-free parallel rigid body simulation", SIGGRAPH 2012),
so the summed corrections of a node are at most its Gauss-Seidel correction, while
multipliers and positions stay consistent (forces equal and opposite). n_a is counted once
per step over the pairs within thickness + margin.

Parallel Gauss-Seidel: constraints run in colours in which no two share a node (tets) or
a neighbour (nodes: distance-2 colouring of the node graph), so the in-place updates
within a launch never touch the same position; the colours are fixed on the host, so the
result is the same on every device and bitwise the same from run to run on the CPU.

Precision: float32 with compensated positions x + x_lo (``kernels/fem.py``); every
correction is added with TwoSum, and edges are formed from differences.
"""

import warp as wp

from warpfinger.kernels.contact import (NO_FACE, contact_normal, triangle_closest_weights,
                                       weighted_point)
from warpfinger.kernels.fem import DOF_X, DOF_Y, DOF_Z, edge, free_part, two_sum_lo
from warpfinger.kernels.material import yeoh_dev_energy, yeoh_dev_pk1


@wp.func
def axis_weights(inv_mass: wp.array(dtype=float), fixed_mask: wp.array(dtype=wp.int32),
                 a: int) -> wp.vec3:
    """Inverse mass per axis of node a [1/kg]: zero on the clamped axes."""
    w = inv_mass[a]
    return free_part(wp.vec3(w, w, w), fixed_mask[a])


@wp.func
def add_position(x: wp.array(dtype=wp.vec3), x_lo: wp.array(dtype=wp.vec3), a: int,
                 d: wp.vec3):
    """x_a + x_lo_a += d [m], compensated (TwoSum per component)."""
    xa = x[a]
    s = x_lo[a] + d
    xn = xa + s
    x_lo[a] = wp.vec3(two_sum_lo(xa[0], s[0], xn[0]), two_sum_lo(xa[1], s[1], xn[1]),
                      two_sum_lo(xa[2], s[2], xn[2]))
    x[a] = xn


@wp.func
def weighted_norm2(w: wp.vec3, g: wp.vec3) -> float:
    """sum_k w_k g_k^2: one node's share of grad C M^-1 grad C^T [m^2/kg]."""
    return w[0] * g[0] * g[0] + w[1] * g[1] * g[1] + w[2] * g[2] * g[2]


@wp.func
def deviatoric_constraint(F: wp.mat33, c10: float, c20: float, c30: float):
    """C_e = sqrt((W_dev + 3 C10) / C10) [-] and dC_e/dF [-] (see the module docstring)."""
    inner = wp.max(yeoh_dev_energy(F, c10, c20, c30) / c10 + 3.0, 1.0e-12)
    C = wp.sqrt(inner)
    return C, yeoh_dev_pk1(F, c10, c20, c30) * (1.0 / (2.0 * c10 * C))


@wp.func
def cols(H: wp.mat33, k: int) -> wp.vec3:
    return wp.vec3(H[0, k], H[1, k], H[2, k])


# --- Prediction and velocity -----------------------------------------------------------


@wp.kernel
def predict_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    target: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    params: wp.array(dtype=float),
    x_out: wp.array(dtype=wp.vec3),
    x_lo_out: wp.array(dtype=wp.vec3),
):
    """x~ = x + h v~, v~ = (v + h (f / m + g)) / (1 + alpha h) [m], the XPBD prediction.

    f: external forces at x (follower pressure, point load) [N]; gravity g [m/s^2];
    mass-proportional damping alpha [1/s] taken implicitly as in ``fem.integrate_kernel``.
    params = (h [s], 1 / h^2 [1/s^2], alpha [1/s]). Clamped axes go to ``target``.
    """
    a = wp.tid()
    h = params[0]
    vn = (v[a] + h * (f[a] * inv_mass[a] + gravity)) * (1.0 / (1.0 + params[2] * h))
    xa = x[a]
    d = x_lo[a] + h * vn
    xn = xa + d
    lo = wp.vec3(two_sum_lo(xa[0], d[0], xn[0]), two_sum_lo(xa[1], d[1], xn[1]),
                 two_sum_lo(xa[2], d[2], xn[2]))
    mask = fixed_mask[a]
    if mask != 0:
        xt = target[a]
        if mask & DOF_X:
            xn[0] = xt[0]
            lo[0] = 0.0
        if mask & DOF_Y:
            xn[1] = xt[1]
            lo[1] = 0.0
        if mask & DOF_Z:
            xn[2] = xt[2]
            lo[2] = 0.0
    x_out[a] = xn
    x_lo_out[a] = lo


@wp.kernel
def velocity_kernel(
    x0: wp.array(dtype=wp.vec3),
    x0_lo: wp.array(dtype=wp.vec3),
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    fixed_mask: wp.array(dtype=wp.int32),
    params: wp.array(dtype=float),
    v: wp.array(dtype=wp.vec3),
):
    """v = (x - x0) / h [m/s] after the constraint iterations; zero on clamped axes."""
    a = wp.tid()
    v[a] = free_part(((x[a] - x0[a]) + (x_lo[a] - x0_lo[a])) * (1.0 / params[0]), fixed_mask[a])


# --- Constraint projections ------------------------------------------------------------


@wp.kernel
def tet_project_kernel(
    color_tets: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    rest_volume: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    volumetric: int,
    params: wp.array(dtype=float),
    lam_dev: wp.array(dtype=float),
    lam_vol: wp.array(dtype=float),
):
    """Project the deviatoric constraint of tet e (and, element option, C = J - 1).

    One thread per tet of one colour (``color_tets``); positions updated in place.
    lam_dev, lam_vol: accumulated multipliers of this step [-] (zeroed at its start).
    """
    e = color_tets[wp.tid()]
    i = tets[e, 0]
    j = tets[e, 1]
    k = tets[e, 2]
    l = tets[e, 3]
    wi = axis_weights(inv_mass, fixed_mask, i)
    wj = axis_weights(inv_mass, fixed_mask, j)
    wk = axis_weights(inv_mass, fixed_mask, k)
    wl = axis_weights(inv_mass, fixed_mask, l)
    V0 = rest_volume[e]
    Dinv = dm_inv[e]
    inv_h2 = params[1]

    Ds = wp.matrix_from_cols(edge(x, x_lo, i, j), edge(x, x_lo, i, k), edge(x, x_lo, i, l))
    C, dCdF = deviatoric_constraint(Ds * Dinv, c10, c20, c30)
    H = dCdF * wp.transpose(Dinv)
    g1 = cols(H, 0)
    g2 = cols(H, 1)
    g3 = cols(H, 2)
    g0 = -(g1 + g2 + g3)
    at = inv_h2 / (2.0 * c10 * V0)
    den = (weighted_norm2(wi, g0) + weighted_norm2(wj, g1) + weighted_norm2(wk, g2)
           + weighted_norm2(wl, g3) + at)
    dl = -(C + at * lam_dev[e]) / den
    lam_dev[e] = lam_dev[e] + dl
    add_position(x, x_lo, i, wp.cw_mul(wi, g0) * dl)
    add_position(x, x_lo, j, wp.cw_mul(wj, g1) * dl)
    add_position(x, x_lo, k, wp.cw_mul(wk, g2) * dl)
    add_position(x, x_lo, l, wp.cw_mul(wl, g3) * dl)

    if volumetric == 0:
        e1 = edge(x, x_lo, i, j)
        e2 = edge(x, x_lo, i, k)
        e3 = edge(x, x_lo, i, l)
        s = 1.0 / (6.0 * V0)
        J = wp.dot(e1, wp.cross(e2, e3)) * s
        h1 = wp.cross(e2, e3) * s
        h2 = wp.cross(e3, e1) * s
        h3 = wp.cross(e1, e2) * s
        h0 = -(h1 + h2 + h3)
        av = inv_h2 / (bulk * V0)
        den = (weighted_norm2(wi, h0) + weighted_norm2(wj, h1) + weighted_norm2(wk, h2)
               + weighted_norm2(wl, h3) + av)
        dl = -((J - 1.0) + av * lam_vol[e]) / den
        lam_vol[e] = lam_vol[e] + dl
        add_position(x, x_lo, i, wp.cw_mul(wi, h0) * dl)
        add_position(x, x_lo, j, wp.cw_mul(wj, h1) * dl)
        add_position(x, x_lo, k, wp.cw_mul(wk, h2) * dl)
        add_position(x, x_lo, l, wp.cw_mul(wl, h3) * dl)


@wp.kernel
def node_volume_project_kernel(
    color_nodes: wp.array(dtype=wp.int32),
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    star_start: wp.array(dtype=wp.int32),
    star_tet: wp.array(dtype=wp.int32),
    star_slot: wp.array2d(dtype=wp.int32),
    nbr_start: wp.array(dtype=wp.int32),
    nbr_node: wp.array(dtype=wp.int32),
    node_rest_volume: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    bulk: float,
    params: wp.array(dtype=float),
    G: wp.array(dtype=wp.vec3),
    lam_node: wp.array(dtype=float),
):
    """Project the nodal volume constraint C_a = v_a / V_a - 1 of node a, in place.

    Star of a: tets star_tet[star_start[a]:star_start[a + 1]]; star_slot[s, k] is the
    slot (in nbr_node / G) of local vertex k of that tet. G[slot] accumulates
    V_a grad_b C_a = sum_e (1/4) dv_e/dx_b [m^2]. One thread per node of one colour.
    """
    a = color_nodes[wp.tid()]
    for s in range(nbr_start[a], nbr_start[a + 1]):
        G[s] = wp.vec3(0.0)
    va = float(0.0)
    for s in range(star_start[a], star_start[a + 1]):
        e = star_tet[s]
        i = tets[e, 0]
        e1 = edge(x, x_lo, i, tets[e, 1])
        e2 = edge(x, x_lo, i, tets[e, 2])
        e3 = edge(x, x_lo, i, tets[e, 3])
        va += wp.dot(e1, wp.cross(e2, e3)) * (1.0 / 24.0)
        g1 = wp.cross(e2, e3) * (1.0 / 24.0)
        g2 = wp.cross(e3, e1) * (1.0 / 24.0)
        g3 = wp.cross(e1, e2) * (1.0 / 24.0)
        G[star_slot[s, 0]] = G[star_slot[s, 0]] - (g1 + g2 + g3)
        G[star_slot[s, 1]] = G[star_slot[s, 1]] + g1
        G[star_slot[s, 2]] = G[star_slot[s, 2]] + g2
        G[star_slot[s, 3]] = G[star_slot[s, 3]] + g3
    Va = node_rest_volume[a]
    inv_V = 1.0 / Va
    den = float(0.0)
    for s in range(nbr_start[a], nbr_start[a + 1]):
        den += weighted_norm2(axis_weights(inv_mass, fixed_mask, nbr_node[s]), G[s])
    at = params[1] / (bulk * Va)
    dl = -((va * inv_V - 1.0) + at * lam_node[a]) / (den * inv_V * inv_V + at)
    lam_node[a] = lam_node[a] + dl
    for s in range(nbr_start[a], nbr_start[a + 1]):
        b = nbr_node[s]
        add_position(x, x_lo, b, wp.cw_mul(axis_weights(inv_mass, fixed_mask, b), G[s])
                     * (dl * inv_V))


@wp.kernel
def contact_project_kernel(
    x: wp.array(dtype=wp.vec3),
    nodes: wp.array(dtype=wp.int32),
    tris: wp.array2d(dtype=wp.int32),
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    stiffness: wp.array(dtype=float),
    thickness: float,
    inv_mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    params: wp.array(dtype=float),
    split: wp.array(dtype=float),
    lam: wp.array(dtype=float),
    dx: wp.array(dtype=wp.vec3),
):
    """Jacobi pass of the contact constraints: sum each pair's correction into dx [m].

    One thread per surface vertex s over its Verlet list (surface-vertex indices, mapped
    to model nodes by ``nodes``); lam[s] >= 0 is its accumulated multiplier [m]; split[a]
    is the pair count of model node a (``contact_count_kernel``; read as at least 1);
    dx (per model node) must be zero on entry and is applied by ``apply_correction_kernel``.
    """
    s = wp.tid()
    if count[s] == 0:
        return
    a = nodes[s]
    xs = x[a]
    best = int(NO_FACE)
    best_w = wp.vec3(0.0)
    best_d = float(thickness)
    for c in range(count[s]):
        t = candidates[s, c]
        w = triangle_closest_weights(xs, x[nodes[tris[t, 0]]], x[nodes[tris[t, 1]]],
                                     x[nodes[tris[t, 2]]])
        d = wp.length(xs - weighted_point(w, x[nodes[tris[t, 0]]], x[nodes[tris[t, 1]]],
                                          x[nodes[tris[t, 2]]]))
        if d < best_d:
            best = t
            best_w = w
            best_d = d
    if best == NO_FACE:
        return
    i = nodes[tris[best, 0]]
    j = nodes[tris[best, 1]]
    k = nodes[tris[best, 2]]
    n = contact_normal(xs, weighted_point(best_w, x[i], x[j], x[k]), best_d, x[i], x[j], x[k])
    ws = axis_weights(inv_mass, fixed_mask, a)
    wi = axis_weights(inv_mass, fixed_mask, i)
    wj = axis_weights(inv_mass, fixed_mask, j)
    wk = axis_weights(inv_mass, fixed_mask, k)
    at = params[1] / stiffness[s]
    den = (wp.max(split[a], 1.0) * weighted_norm2(ws, n)
           + wp.max(split[i], 1.0) * weighted_norm2(wi, -best_w[0] * n)
           + wp.max(split[j], 1.0) * weighted_norm2(wj, -best_w[1] * n)
           + wp.max(split[k], 1.0) * weighted_norm2(wk, -best_w[2] * n) + at)
    dl = -((best_d - thickness) + at * lam[s]) / den
    dl = wp.max(dl, -lam[s])  # lambda + dlambda >= 0: contact only pushes
    lam[s] = lam[s] + dl
    wp.atomic_add(dx, a, wp.cw_mul(ws, n) * dl)
    wp.atomic_add(dx, i, wp.cw_mul(wi, n) * (-best_w[0] * dl))
    wp.atomic_add(dx, j, wp.cw_mul(wj, n) * (-best_w[1] * dl))
    wp.atomic_add(dx, k, wp.cw_mul(wk, n) * (-best_w[2] * dl))


@wp.kernel
def contact_count_kernel(
    x: wp.array(dtype=wp.vec3),
    nodes: wp.array(dtype=wp.int32),
    tris: wp.array2d(dtype=wp.int32),
    candidates: wp.array2d(dtype=wp.int32),
    count: wp.array(dtype=wp.int32),
    radius: float,
    split: wp.array(dtype=float),
):
    """split[a] += 1 for each node a of each pair closer than ``radius`` [m] (zeroed first)."""
    s = wp.tid()
    if count[s] == 0:
        return
    xs = x[nodes[s]]
    best = int(NO_FACE)
    best_d = float(radius)
    for c in range(count[s]):
        t = candidates[s, c]
        w = triangle_closest_weights(xs, x[nodes[tris[t, 0]]], x[nodes[tris[t, 1]]],
                                     x[nodes[tris[t, 2]]])
        d = wp.length(xs - weighted_point(w, x[nodes[tris[t, 0]]], x[nodes[tris[t, 1]]],
                                          x[nodes[tris[t, 2]]]))
        if d < best_d:
            best = t
            best_d = d
    if best == NO_FACE:
        return
    wp.atomic_add(split, nodes[s], 1.0)
    wp.atomic_add(split, nodes[tris[best, 0]], 1.0)
    wp.atomic_add(split, nodes[tris[best, 1]], 1.0)
    wp.atomic_add(split, nodes[tris[best, 2]], 1.0)


@wp.kernel
def apply_correction_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    dx: wp.array(dtype=wp.vec3),
):
    """x_a += dx_a [m] (compensated) where nonzero, then dx is cleared."""
    a = wp.tid()
    d = dx[a]
    if d[0] != 0.0 or d[1] != 0.0 or d[2] != 0.0:
        add_position(x, x_lo, a, d)
        dx[a] = wp.vec3(0.0)


# --- Test helpers ----------------------------------------------------------------------


@wp.kernel
def eval_deviatoric_constraint_kernel(
    F: wp.array(dtype=wp.mat33),
    c10: float,
    c20: float,
    c30: float,
    C_out: wp.array(dtype=float),
    dCdF_out: wp.array(dtype=wp.mat33),
):
    """C_out[i], dCdF_out[i] = ``deviatoric_constraint(F[i])`` (for the tests)."""
    i = wp.tid()
    C, g = deviatoric_constraint(F[i], c10, c20, c30)
    C_out[i] = C
    dCdF_out[i] = g
