"""Explicit FEM kernels for linear tetrahedra: elastic forces, follower pressure, time stepping.

Discretisation
--------------
Linear tets with lumped mass. For a tet (x0, x1, x2, x3) the current and rest shape
matrices are Ds = [x1 - x0, x2 - x0, x3 - x0] and Dm (the same from the rest
positions), F = Ds Dm^-1 is constant over the element, and for any energy density
W(F) of rest volume V0 the element energy V0 W(F) has the nodal gradients

    d(V0 W)/dx_i = V0 P Dm^-T e_i   (i = 1, 2, 3; column i of V0 P Dm^-T),
    d(V0 W)/dx_0 = -(sum of the other three),

with P = dW/dF the first Piola-Kirchhoff stress. The force is minus this gradient.

Volumetric term, two options (``volumetric`` = 1 nodal, 0 element):

* element: U(J_e) with J_e = det F per tet, i.e. P_vol = U'(J_e) cof(F). At
  Poisson ratio 0.49 linear tets lock (one volume constraint per tet, about 5 tets
  per node).
* nodal: the average nodal pressure tetrahedron of Bonet & Burton, "A simple average
  nodal pressure tetrahedral element for incompressible and nearly incompressible
  dynamic explicit applications", Commun. Numer. Meth. Engng 14 (1998) 437-449. The
  volume is measured per node, v_a = sum_{e owns a} v_e / 4 (rest: V_a = sum V_e / 4),
  J_a = v_a / V_a, and the energy is

      E_vol = sum_a V_a U(J_a).

  Its exact gradient is dE_vol/dx = sum_a U'(J_a) dv_a/dx
  = sum_e [ (1/4) sum_{a in e} U'(J_a) ] dv_e/dx = sum_e pbar_e dv_e/dx,
  with dv_e/dx_i read from the cross products of the current edges (v_e =
  e1 . (e2 x e3) / 6): dv_e/dx_1 = (e2 x e3)/6, dv_e/dx_2 = (e3 x e1)/6,
  dv_e/dx_3 = (e1 x e2)/6, dv_e/dx_0 = -(their sum). About one volume constraint
  per node instead of five, so no locking. Two passes: ``tet_volume_scatter_kernel``
  (pass A) then ``tet_force_kernel`` (pass B, fused with the deviatoric stress; the solver
  runs ``tet_force_metric_kernel``, the same forces from the edges and per-tet rest
  constants, 1.3-1.6x faster on one CPU core, see BENCHMARKS.md).

Since dv_e/dx_i = V0 cof(F) Dm^-T e_i, both options share one code path: the
volumetric force is -p_vol dv_e/dx with p_vol = U'(J_e) or pbar_e.

Deviatoric term, two options (``deviatoric``): ``element``, W_dev(F_e) per tet as above,
or ``edge``, W_dev of the edge-smoothed F_k (``warpfinger.fem.smoothing``), in three passes:
``tet_gradient_scatter_kernel`` (F_e into the six edge sums, fused with pass A),
``edge_stress_kernel`` (P_k per edge) and ``tet_force_smoothed_kernel`` (each tet's forces
with the mean of its edges' P_k in place of P(F_e)).

Precision: float32. Positions are compensated sums x + x_lo (see ``integrate_kernel``);
the force and volume kernels form each edge as (x_b - x_a) + (lo_b - lo_a), so an edge is
accurate to float32 rounding of its own length, not of the coordinates (ulp(0.1 m) is
7e-9 m, a strain of 5e-6 on a 1.5 mm edge). Node forces are accumulated with
``wp.atomic_add`` (CPU kernels run serially, so sums are reproducible bit for bit).
"""

import warp as wp

from warpfinger.kernels.material import (
    J_FLOOR,
    vol_energy,
    vol_pressure,
    yeoh_dev_energy,
    yeoh_dev_pk1,
)

DOF_X = wp.constant(1)
DOF_Y = wp.constant(2)
DOF_Z = wp.constant(4)
"""Bits of the per-node constraint mask (``fixed_mask``): 7 = clamped in x, y and z."""


@wp.func
def free_part(v: wp.vec3, mask: int):
    """v with the components constrained by ``mask`` (DOF_X | DOF_Y | DOF_Z bits) zeroed."""
    out = wp.vec3(v[0], v[1], v[2])
    if mask & DOF_X:
        out[0] = 0.0
    if mask & DOF_Y:
        out[1] = 0.0
    if mask & DOF_Z:
        out[2] = 0.0
    return out


# --- Element geometry ------------------------------------------------------------------


@wp.func
def tet_edges(x: wp.array(dtype=wp.vec3), i: int, j: int, k: int, l: int) -> wp.mat33:
    """Ds = [x_j - x_i, x_k - x_i, x_l - x_i] (edge vectors as columns) [m]."""
    x0 = x[i]
    return wp.matrix_from_cols(x[j] - x0, x[k] - x0, x[l] - x0)


@wp.func
def edge(x: wp.array(dtype=wp.vec3), lo: wp.array(dtype=wp.vec3), a: int, b: int) -> wp.vec3:
    """x_b - x_a [m] of compensated positions x + lo.

    The float32 difference of two nearby coordinates is exact (Sterbenz), so the edge
    is accurate to float32 rounding of its own length, not of the coordinates.
    """
    return (x[b] - x[a]) + (lo[b] - lo[a])


@wp.func
def tet_volume6(Ds: wp.mat33) -> float:
    """Six times the signed volume, e1 . (e2 x e3) = det Ds [m^3]."""
    return wp.determinant(Ds)


@wp.func
def yeoh_shear_tangent(F: wp.mat33, c10: float, c20: float, c30: float) -> float:
    """Tangent shear modulus of the Yeoh law at the current I1b [Pa].

    For W_dev(I1b) the incremental shear modulus about a state of isochoric
    invariant I1b is mu_eff = 2 dW_dev/dI1b = 2 (C10 + 2 C20 a + 3 C30 a^2),
    a = I1b - 3; it equals mu0 = 2 C10 at rest. Clamped at zero so that a
    softening fit cannot produce an imaginary wave speed.
    """
    J = wp.max(wp.determinant(F), 1.0e-6)
    a = wp.pow(J, -2.0 / 3.0) * wp.ddot(F, F) - 3.0
    return wp.max(2.0 * (c10 + a * (2.0 * c20 + 3.0 * c30 * a)), 0.0)


@wp.func
def yeoh_gradient_modulus(F: wp.mat33, c20: float, c30: float) -> float:
    """W''(I1b) |dI1b/dF|^2 [Pa]: the largest eigenvalue of the W'' part of the Yeoh tangent.

    With W_dev(I1b), dP/dF = W' d2I1b/dF2 + W'' g (x) g, g = dI1b/dF =
    J^(-2/3) (2 F - (2/3) I1 F^-T); the rank-one term has the eigenvalue W'' |g|^2,
    W'' = 2 C20 + 6 C30 a, a = I1b - 3. g vanishes at rest and grows with stretch and with
    compression (through F^-T), where it exceeds the tangent shear modulus 2 W' several
    times. Clamped at zero.
    """
    J = wp.max(wp.determinant(F), 1.0e-6)
    Jm = wp.pow(J, -2.0 / 3.0)
    I1 = wp.ddot(F, F)
    a = Jm * I1 - 3.0
    w2 = wp.max(2.0 * c20 + 6.0 * c30 * a, 0.0)
    g = Jm * (2.0 * F - (2.0 / 3.0) * I1 * wp.transpose(wp.inverse(F)))
    return w2 * wp.ddot(g, g)


# --- Forces ----------------------------------------------------------------------------


@wp.func
def mean_nodal_pressure(node_volume: wp.array(dtype=float),
                        node_inv_rest_volume: wp.array(dtype=float),
                        i: int, j: int, k: int, l: int, bulk: float) -> float:
    """pbar_e = (1/4) sum_{a in e} K (v_a / V_a - 1) [Pa], the nodal scheme's pressure."""
    return (0.25 * bulk) * ((node_volume[i] * node_inv_rest_volume[i] - 1.0)
                            + (node_volume[j] * node_inv_rest_volume[j] - 1.0)
                            + (node_volume[k] * node_inv_rest_volume[k] - 1.0)
                            + (node_volume[l] * node_inv_rest_volume[l] - 1.0))


@wp.func
def add_tet_forces(f: wp.array(dtype=wp.vec3), i: int, j: int, k: int, l: int,
                   H: wp.mat33, p_vol: float, e1: wp.vec3, e2: wp.vec3, e3: wp.vec3):
    """f[j, k, l] += columns of H - p_vol dv_e/dx (dv_e/dx_1 = (e2 x e3) / 6, ...),
    f[i] -= their sum: node 0 balances the other three exactly."""
    s = p_vol * (-1.0 / 6.0)
    f1 = wp.vec3(H[0, 0], H[1, 0], H[2, 0]) + s * wp.cross(e2, e3)
    f2 = wp.vec3(H[0, 1], H[1, 1], H[2, 1]) + s * wp.cross(e3, e1)
    f3 = wp.vec3(H[0, 2], H[1, 2], H[2, 2]) + s * wp.cross(e1, e2)
    wp.atomic_add(f, i, -(f1 + f2 + f3))
    wp.atomic_add(f, j, f1)
    wp.atomic_add(f, k, f2)
    wp.atomic_add(f, l, f3)


@wp.kernel
def tet_volume_scatter_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    node_volume: wp.array(dtype=float),
):
    """Pass A of the nodal volume scheme: node_volume[a] += v_e / 4 [m^3].

    v_e = det(Ds) / 6 is the current signed volume of tet e; ``node_volume`` must be
    zeroed before the launch. Nodal J_a = node_volume[a] / node_rest_volume[a].
    """
    e = wp.tid()
    i = tets[e, 0]
    j = tets[e, 1]
    k = tets[e, 2]
    l = tets[e, 3]
    Ds = wp.matrix_from_cols(edge(x, x_lo, i, j), edge(x, x_lo, i, k), edge(x, x_lo, i, l))
    quarter = tet_volume6(Ds) * (1.0 / 24.0)
    wp.atomic_add(node_volume, i, quarter)
    wp.atomic_add(node_volume, j, quarter)
    wp.atomic_add(node_volume, k, quarter)
    wp.atomic_add(node_volume, l, quarter)


@wp.kernel
def tet_force_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    rest_volume: wp.array(dtype=float),
    node_volume: wp.array(dtype=float),
    node_rest_volume: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    volumetric: int,
    f: wp.array(dtype=wp.vec3),
):
    """Elastic node forces of tet e, added to f [N] (pass B of the nodal scheme).

    Energy V0 W_dev(F) + (element: V0 U(J_e); nodal: its share of sum_a V_a U(J_a)).
    Deviatoric: H = -V0 P_dev Dm^-T, columns are the forces on nodes 1..3.
    Volumetric: f_i = -p_vol dv_e/dx_i with dv_e/dx_1 = (e2 x e3)/6 etc., where
    p_vol = U'(det F) (volumetric = 0) or pbar_e = (1/4) sum_{a in e} U'(v_a/V_a)
    (volumetric = 1; ``node_volume`` from pass A). Node 0 gets minus the sum, so the
    element forces sum to zero exactly in exact arithmetic (translation invariance).
    """
    e = wp.tid()
    i = tets[e, 0]
    j = tets[e, 1]
    k = tets[e, 2]
    l = tets[e, 3]
    e1 = edge(x, x_lo, i, j)
    e2 = edge(x, x_lo, i, k)
    e3 = edge(x, x_lo, i, l)
    Ds = wp.matrix_from_cols(e1, e2, e3)
    Dinv = dm_inv[e]
    F = Ds * Dinv
    H = (-rest_volume[e]) * yeoh_dev_pk1(F, c10, c20, c30) * wp.transpose(Dinv)

    p_vol = float(0.0)
    if volumetric == 1:
        p_vol = 0.25 * (vol_pressure(node_volume[i] / node_rest_volume[i], bulk)
                        + vol_pressure(node_volume[j] / node_rest_volume[j], bulk)
                        + vol_pressure(node_volume[k] / node_rest_volume[k], bulk)
                        + vol_pressure(node_volume[l] / node_rest_volume[l], bulk))
    else:
        p_vol = vol_pressure(wp.determinant(F), bulk)
    add_tet_forces(f, i, j, k, l, H, p_vol, e1, e2, e3)


TetMetric = wp.types.vector(length=8, dtype=wp.float32)
"""Per-tet rest constants of ``tet_force_metric_kernel``: (M00, M11, M22, M01, M02, M12, V0,
1 / (6 V0)) with M = Dm^-1 Dm^-T [1/m^2] (symmetric) and V0 the rest volume [m^3]."""


@wp.func
def j_pow_minus_two_thirds(J: float) -> float:
    """J^(-2/3) for J > 0, without ``pow`` near J = 1.

    For |d| < 1/8, d = J - 1: y0 = 1 - d/3 + 2 d^2/9 - 14 d^3/81 is the Taylor polynomial of
    J^(-1/3) (first omitted term 35 d^4 / 243 <= 3.5e-5 relative), and one Newton step on
    g(y) = y^-3 - J, y1 = y0 (4 - J y0^3) / 3, squares the relative error e into -2 e^2
    (<= 2.5e-9, below float32's unit roundoff 6e-8). Elsewhere (large volume change; the
    nearly incompressible body rarely gets there) ``pow`` is used.
    """
    d = J - 1.0
    if wp.abs(d) < 0.125:
        y = 1.0 + d * (-1.0 / 3.0 + d * (2.0 / 9.0 - d * (14.0 / 81.0)))
        y = y * (4.0 - J * (y * y * y)) * (1.0 / 3.0)
        return y * y
    return wp.pow(J, -2.0 / 3.0)


@wp.kernel
def tet_force_metric_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    metric: wp.array(dtype=TetMetric),
    node_volume: wp.array(dtype=float),
    node_inv_rest_volume: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    volumetric: int,
    f: wp.array(dtype=wp.vec3),
):
    """The forces of ``tet_force_kernel`` from the edges alone, without forming F [N].

    Same energy and the same forces in exact arithmetic; fewer operations and no ``pow``.
    With M = Dm^-1 Dm^-T and the Gram matrix of the current edges G = Ds^T Ds,

        I1 = tr(F^T F) = tr(Dm^-T G Dm^-1) = <G, M>,   J = det Ds / det Dm = v6 / (6 V0),
        V0 F Dm^-T = V0 Ds M,   V0 cof(F) Dm^-T = cof(Ds) / 6 = dv_e/dx (columns 1..3),

    so that -V0 P_dev Dm^-T (with P_dev = 2 J^(-2/3) W' (F - (I1 / 3) cof(F) / J)) has the
    columns -w V0 Ds M e_i + w I1 / (3 J) dv_e/dx_i, w = 2 J^(-2/3) W'(I1b), and the force on
    node i = 1..3 is f_i = -w V0 (e1 M_1i + e2 M_2i + e3 M_3i) + (w I1 / (3 J) - p_vol) dv_e/dx_i,
    f_0 = -(f_1 + f_2 + f_3). With J <= J_FLOOR the cofactor term is dropped, as in
    ``yeoh_dev_pk1``. p_vol as in ``tet_force_kernel`` (nodal J_a = v_a / V_a, here
    v_a * (1 / V_a)). Accuracy: as F's (edges exact, then about ten roundings per entry).
    """
    e = wp.tid()
    i = tets[e, 0]
    j = tets[e, 1]
    k = tets[e, 2]
    l = tets[e, 3]
    e1 = edge(x, x_lo, i, j)
    e2 = edge(x, x_lo, i, k)
    e3 = edge(x, x_lo, i, l)
    g = metric[e]
    c1 = wp.cross(e2, e3)
    c2 = wp.cross(e3, e1)
    c3 = wp.cross(e1, e2)
    J = wp.dot(e1, c1) * g[7]
    I1 = (g[0] * wp.dot(e1, e1) + g[1] * wp.dot(e2, e2) + g[2] * wp.dot(e3, e3)
          + 2.0 * (g[3] * wp.dot(e1, e2) + g[4] * wp.dot(e1, e3) + g[5] * wp.dot(e2, e3)))
    Jm = j_pow_minus_two_thirds(wp.max(J, J_FLOOR))
    a = Jm * I1 - 3.0
    w = 2.0 * Jm * (c10 + a * (2.0 * c20 + 3.0 * c30 * a))
    c = w * g[6]
    cof = float(0.0)
    if J > J_FLOOR:
        cof = w * I1 / (3.0 * J)
    p_vol = float(0.0)
    if volumetric == 1:
        p_vol = mean_nodal_pressure(node_volume, node_inv_rest_volume, i, j, k, l, bulk)
    else:
        p_vol = vol_pressure(J, bulk)
    s = (cof - p_vol) * (1.0 / 6.0)
    f1 = s * c1 - c * (g[0] * e1 + g[3] * e2 + g[4] * e3)
    f2 = s * c2 - c * (g[3] * e1 + g[1] * e2 + g[5] * e3)
    f3 = s * c3 - c * (g[4] * e1 + g[5] * e2 + g[2] * e3)
    wp.atomic_add(f, i, -(f1 + f2 + f3))
    wp.atomic_add(f, j, f1)
    wp.atomic_add(f, k, f2)
    wp.atomic_add(f, l, f3)


# --- Edge-smoothed deviatoric strain (``deviatoric = "edge"``, warpfinger.fem.smoothing) -------


@wp.kernel
def tet_gradient_scatter_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    tet_edges: wp.array2d(dtype=wp.int32),
    edge_weight: wp.array2d(dtype=float),
    volumetric: int,
    edge_F: wp.array(dtype=wp.mat33),
    node_volume: wp.array(dtype=float),
):
    """Pass A of the edge scheme: edge_F[k] += w_ke F_e for the six edges k of tet e.

    F_e = Ds Dm^-1; ``edge_F`` (zeroed before) ends as the smoothed F_k of each edge
    domain. With ``volumetric = 1`` also node_volume[a] += v_e / 4, as
    ``tet_volume_scatter_kernel`` does.
    """
    e = wp.tid()
    i = tets[e, 0]
    Ds = wp.matrix_from_cols(edge(x, x_lo, i, tets[e, 1]), edge(x, x_lo, i, tets[e, 2]),
                             edge(x, x_lo, i, tets[e, 3]))
    F = Ds * dm_inv[e]
    for c in range(6):
        wp.atomic_add(edge_F, tet_edges[e, c], edge_weight[e, c] * F)
    if volumetric == 1:
        quarter = tet_volume6(Ds) * (1.0 / 24.0)
        for c in range(4):
            wp.atomic_add(node_volume, tets[e, c], quarter)


@wp.kernel
def edge_stress_kernel(
    edge_F: wp.array(dtype=wp.mat33),
    c10: float,
    c20: float,
    c30: float,
    edge_P: wp.array(dtype=wp.mat33),
):
    """Pass B of the edge scheme: edge_P[k] = P_dev(F_k) / 6 [Pa] (the 1/6 of the mean)."""
    k = wp.tid()
    edge_P[k] = (1.0 / 6.0) * yeoh_dev_pk1(edge_F[k], c10, c20, c30)


@wp.kernel
def tet_force_smoothed_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    rest_volume: wp.array(dtype=float),
    tet_edges: wp.array2d(dtype=wp.int32),
    edge_P: wp.array(dtype=wp.mat33),
    node_volume: wp.array(dtype=float),
    node_inv_rest_volume: wp.array(dtype=float),
    bulk: float,
    volumetric: int,
    f: wp.array(dtype=wp.vec3),
):
    """Pass C of the edge scheme: the forces of tet e with P = mean of its edges' P_k [N].

    H = -V0 Pbar Dm^-T, Pbar = sum of the six ``edge_P`` (each already P_k / 6); the
    volumetric part as in ``tet_force_metric_kernel``.
    """
    e = wp.tid()
    i = tets[e, 0]
    j = tets[e, 1]
    k = tets[e, 2]
    l = tets[e, 3]
    e1 = edge(x, x_lo, i, j)
    e2 = edge(x, x_lo, i, k)
    e3 = edge(x, x_lo, i, l)
    Pbar = wp.mat33(0.0)
    for c in range(6):
        Pbar = Pbar + edge_P[tet_edges[e, c]]
    Dinv = dm_inv[e]
    H = (-rest_volume[e]) * Pbar * wp.transpose(Dinv)
    p_vol = float(0.0)
    if volumetric == 1:
        p_vol = mean_nodal_pressure(node_volume, node_inv_rest_volume, i, j, k, l, bulk)
    else:
        p_vol = vol_pressure(wp.determinant(wp.matrix_from_cols(e1, e2, e3) * Dinv), bulk)
    add_tet_forces(f, i, j, k, l, H, p_vol, e1, e2, e3)


@wp.kernel
def pressure_force_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    face_cavity: wp.array(dtype=wp.int32),
    pressure: wp.array(dtype=float),
    f: wp.array(dtype=wp.vec3),
):
    """Follower pressure on the cavity walls, added to f [N].

    Face (x0, x1, x2) is wound out of the solid, into the cavity, so its area vector
    a = (x1 - x0) x (x2 - x0) / 2 [m^2] is the solid's outward normal n times the area.
    The gas pushes the wall away from the cavity, into the solid: traction -p n, so
    each node gets -p a / 3 (total -p a, the exact integral of -p n over the flat face
    against the linear shape functions, each of which integrates to A / 3). Read from
    the current positions, so the load follows the wall. For a closed cavity these
    forces are exactly p dV_cavity/dx, V_cavity = -(1/6) sum_f x0 . (x1 x x2) (see
    tests/test_pressure.py), i.e. the gradient of the potential -p V_cavity.
    """
    t = wp.tid()
    i = faces[t, 0]
    a = wp.cross(edge(x, x_lo, i, faces[t, 1]), edge(x, x_lo, i, faces[t, 2]))
    force = (pressure[face_cavity[t]] * (-1.0 / 6.0)) * a
    wp.atomic_add(f, i, force)
    wp.atomic_add(f, faces[t, 1], force)
    wp.atomic_add(f, faces[t, 2], force)


@wp.kernel
def point_load_kernel(
    nodes: wp.array(dtype=wp.int32),
    weights: wp.array(dtype=float),
    point_force: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
):
    """A point force F [N] (``point_force[0]``) spread as f[nodes[n]] += weights[n] F.

    The weights sum to 1, so the total applied force is F.
    """
    n = wp.tid()
    wp.atomic_add(f, nodes[n], weights[n] * point_force[0])


# --- Time stepping ---------------------------------------------------------------------


@wp.func
def two_sum_lo(a: float, b: float, s: float) -> float:
    """The rounding error of s = fl(a + b): a + b = s + e exactly (Knuth's TwoSum)."""
    bb = s - a
    return (a - (s - bb)) + (b - bb)


@wp.kernel
def integrate_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
    inv_mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    target: wp.array(dtype=wp.vec3),
    gravity: wp.vec3,
    damping: float,
    dt: float,
    x_out: wp.array(dtype=wp.vec3),
    x_lo_out: wp.array(dtype=wp.vec3),
    v_out: wp.array(dtype=wp.vec3),
):
    """Symplectic Euler with mass-proportional damping, one node per thread.

    m dv/dt = f + m g - alpha m v, dx/dt = v, discretised as

        v+ = (v + dt (f / m + g)) / (1 + alpha dt),    x+ = x + dt v+,

    i.e. the elastic force is explicit at x (symplectic Euler, exact momentum,
    bounded energy error without damping) while the damping term is taken at v+
    (backward Euler for -alpha v), which is unconditionally stable in alpha:
    the factor 1 / (1 + alpha dt) is in (0, 1] for every alpha dt >= 0.

    Positions are compensated sums x + x_lo (TwoSum): a step dt v+ far below
    ulp(x) (1e-9 m at x = 0.1 m, against dt v of 1e-10 m in a slow quasi-static
    approach) still accumulates instead of rounding away.
    Constrained components (bits of ``fixed_mask``) are set to ``target`` with zero
    velocity and zero x_lo, so clamped nodes keep their rest position exactly.
    """
    a = wp.tid()
    vn = (v[a] + dt * (f[a] * inv_mass[a] + gravity)) * (1.0 / (1.0 + damping * dt))
    xa = x[a]
    d = x_lo[a] + dt * vn
    xn = xa + d
    lo = wp.vec3(two_sum_lo(xa[0], d[0], xn[0]), two_sum_lo(xa[1], d[1], xn[1]),
                 two_sum_lo(xa[2], d[2], xn[2]))
    mask = fixed_mask[a]
    if mask != 0:
        xt = target[a]
        if mask & DOF_X:
            xn[0] = xt[0]
            lo[0] = 0.0
            vn[0] = 0.0
        if mask & DOF_Y:
            xn[1] = xt[1]
            lo[1] = 0.0
            vn[1] = 0.0
        if mask & DOF_Z:
            xn[2] = xt[2]
            lo[2] = 0.0
            vn[2] = 0.0
    x_out[a] = xn
    x_lo_out[a] = lo
    v_out[a] = vn


@wp.kernel
def relax_monitor_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    x_rest: wp.array(dtype=wp.vec3),
    x_start: wp.array(dtype=wp.vec3),
    x_lo_start: wp.array(dtype=wp.vec3),
    r_start: wp.array(dtype=wp.vec3),
    x_snap: wp.array(dtype=wp.vec3),
    x_lo_snap: wp.array(dtype=wp.vec3),
    r_snap: wp.array(dtype=wp.vec3),
    f: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    out: wp.array(dtype=float),
    u_sum: wp.array(dtype=wp.vec3),
):
    """Reductions for dynamic relaxation over the free components of each node.

    With r = f + m g the out-of-balance force, u = x - x_start and r0 = r(x_start)
    (start of the relaxation), d = x - x_snap and r_s = r(x_snap) (start of the
    current window), and w = x - x_rest:

        out[0] += u . (r0 - r)   (= u . K u for a linear problem) [J]
        out[1] += m u . u        (u . M u) [kg m^2]
        out[2] = max |r| [N]
        out[3] += d . (r_s - r)  (= d . K d, secant over the window) [J]
        out[4] += m d . d        (d . M d) [kg m^2]
        out[5] += m w . w        (w . M w, size of the solution) [kg m^2]

    and u_sum[a] += u (for the window mean of u). Positions are compensated
    (x + x_lo); ``out`` must be zero on entry.
    """
    a = wp.tid()
    m = mass[a]
    u = (x[a] - x_start[a]) + (x_lo[a] - x_lo_start[a])
    d = (x[a] - x_snap[a]) + (x_lo[a] - x_lo_snap[a])
    w = (x[a] - x_rest[a]) + x_lo[a]
    r = f[a] + m * gravity
    mask = fixed_mask[a]
    u = free_part(u, mask)
    d = free_part(d, mask)
    w = free_part(w, mask)
    r = free_part(r, mask)
    wp.atomic_add(out, 0, wp.dot(u, r_start[a] - r))
    wp.atomic_add(out, 1, m * wp.dot(u, u))
    wp.atomic_max(out, 2, wp.length(r))
    wp.atomic_add(out, 3, wp.dot(d, r_snap[a] - r))
    wp.atomic_add(out, 4, m * wp.dot(d, d))
    wp.atomic_add(out, 5, m * wp.dot(w, w))
    u_sum[a] = u_sum[a] + u


@wp.kernel
def relax_window_kernel(
    u_sum: wp.array(dtype=wp.vec3),
    inv_count: float,
    u_mean_prev: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    out: wp.array(dtype=float),
):
    """End of a relaxation window: out[0] += m |mean u - previous mean u|^2 [kg m^2].

    mean u = u_sum / count over the window's monitor samples; averaging removes the
    ringing of the high modes, whose phase differs from sample to sample. Then the
    mean is stored in ``u_mean_prev`` and ``u_sum`` is cleared for the next window.
    """
    a = wp.tid()
    mean = u_sum[a] * inv_count
    d = mean - u_mean_prev[a]
    wp.atomic_add(out, 0, mass[a] * wp.dot(d, d))
    u_mean_prev[a] = mean
    u_sum[a] = wp.vec3(0.0)


@wp.kernel
def residual_kernel(
    f: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    fixed_mask: wp.array(dtype=wp.int32),
    gravity: wp.vec3,
    r: wp.array(dtype=wp.vec3),
):
    """r = f + m g [N] with constrained components zeroed (the free out-of-balance force)."""
    a = wp.tid()
    r[a] = free_part(f[a] + mass[a] * gravity, fixed_mask[a])


# --- Stability and checks --------------------------------------------------------------


@wp.kernel
def stable_dt_kernel(
    x: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    density: float,
    dt_min: wp.array(dtype=float),
):
    """dt_min[0] = min_e dt_e [s] (CFL estimate of the current configuration).

    dt_e^-2 = (c_e / l_e)^2 + W'' |g|^2 / (rho h_e^2): l_e is the element's smallest
    altitude now, 3 v / A_max = det(Ds) / max_f |2 A_f|, c_e = sqrt((K + 4/3 mu_eff) / rho)
    its dilatational wave speed with the Yeoh tangent shear modulus mu_eff at the current
    I1b; the second term adds the rank-one W'' part of the tangent
    (``yeoh_gradient_modulus``, a reference-configuration modulus, so over the rest
    altitude h_e = 1 / max_a |grad lambda_a|, the rows of Dm^-1 and minus their sum).
    It is zero at rest and sets the step only in walls ballooned and compressed far past
    the paper's pressures (VALIDATION.md, "Explicit solver: time step against the stability
    limit"). Inverted or degenerate elements are skipped (``check`` reports them).
    ``dt_min`` must hold a large value on entry.
    """
    e = wp.tid()
    Ds = tet_edges(x, tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3])
    e1 = wp.vec3(Ds[0, 0], Ds[1, 0], Ds[2, 0])
    e2 = wp.vec3(Ds[0, 1], Ds[1, 1], Ds[2, 1])
    e3 = wp.vec3(Ds[0, 2], Ds[1, 2], Ds[2, 2])
    v6 = wp.determinant(Ds)
    area2 = wp.max(wp.max(wp.length(wp.cross(e1, e2)), wp.length(wp.cross(e2, e3))),
                   wp.max(wp.length(wp.cross(e3, e1)), wp.length(wp.cross(e2 - e1, e3 - e1))))
    if v6 > 0.0 and area2 > 0.0:
        B = dm_inv[e]
        F = Ds * B
        mu = yeoh_shear_tangent(F, c10, c20, c30)
        c = wp.sqrt((bulk + (4.0 / 3.0) * mu) / density)
        l = v6 / area2
        r1 = wp.vec3(B[0, 0], B[0, 1], B[0, 2])
        r2 = wp.vec3(B[1, 0], B[1, 1], B[1, 2])
        r3 = wp.vec3(B[2, 0], B[2, 1], B[2, 2])
        grad2 = wp.max(wp.max(wp.dot(r1, r1), wp.dot(r2, r2)),
                       wp.max(wp.dot(r3, r3), wp.length_sq(r1 + r2 + r3)))
        rate2 = (c * c) / (l * l) + yeoh_gradient_modulus(F, c20, c30) * grad2 / density
        wp.atomic_min(dt_min, 0, 1.0 / wp.sqrt(rate2))


@wp.kernel
def check_tets_kernel(
    x: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    first_bad: wp.array(dtype=wp.int32),
):
    """first_bad[0] = min index of a tet with det(Ds) <= 0 or not finite (J <= 0).

    ``first_bad[0]`` must hold tet_count on entry (no offender).
    """
    e = wp.tid()
    v6 = tet_volume6(tet_edges(x, tets[e, 0], tets[e, 1], tets[e, 2], tets[e, 3]))
    if not (v6 > 0.0):  # also true for NaN
        wp.atomic_min(first_bad, 0, e)


@wp.kernel
def check_nodes_kernel(
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
    max_speed: float,
    first_bad: wp.array(dtype=wp.int32),
):
    """first_bad[1] = min node with a non-finite position or velocity,
    first_bad[2] = min node with speed > max_speed [m/s].

    Both must hold node_count on entry. ``|x| < inf`` is false for NaN and inf alike.
    """
    a = wp.tid()
    xa = x[a]
    va = v[a]
    s = wp.dot(xa, xa) + wp.dot(va, va)
    if not (wp.abs(s) < 1.0e30):
        wp.atomic_min(first_bad, 1, a)
    elif wp.dot(va, va) > max_speed * max_speed:
        wp.atomic_min(first_bad, 2, a)


# --- Energies (for tests and diagnostics; differentiable with wp.Tape) -------------------


@wp.kernel
def tet_energy_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    dm_inv: wp.array(dtype=wp.mat33),
    rest_volume: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    volumetric: int,
    energy: wp.array(dtype=float),
):
    """energy[e] = V0 W_dev(F) (+ V0 U(det F) when volumetric = 0, element option) [J]."""
    e = wp.tid()
    i = tets[e, 0]
    Ds = wp.matrix_from_cols(edge(x, x_lo, i, tets[e, 1]), edge(x, x_lo, i, tets[e, 2]),
                             edge(x, x_lo, i, tets[e, 3]))
    F = Ds * dm_inv[e]
    w = yeoh_dev_energy(F, c10, c20, c30)
    if volumetric == 0:
        w = w + vol_energy(wp.determinant(F), bulk)
    energy[e] = rest_volume[e] * w


@wp.kernel
def edge_energy_kernel(
    edge_F: wp.array(dtype=wp.mat33),
    edge_volume: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    energy: wp.array(dtype=float),
):
    """energy[k] = V_k W_dev(F_k) [J], the edge scheme's deviatoric energy (after pass A)."""
    k = wp.tid()
    energy[k] = edge_volume[k] * yeoh_dev_energy(edge_F[k], c10, c20, c30)


@wp.kernel
def node_volume_energy_kernel(
    node_volume: wp.array(dtype=float),
    node_rest_volume: wp.array(dtype=float),
    bulk: float,
    energy: wp.array(dtype=float),
):
    """energy[a] = V_a U(v_a / V_a) [J], the nodal volumetric energy (after pass A)."""
    a = wp.tid()
    V = node_rest_volume[a]
    energy[a] = V * vol_energy(node_volume[a] / V, bulk)


@wp.kernel
def kinetic_energy_kernel(
    v: wp.array(dtype=wp.vec3),
    mass: wp.array(dtype=float),
    energy: wp.array(dtype=float),
):
    """energy[a] = m_a |v_a|^2 / 2 [J]."""
    a = wp.tid()
    energy[a] = 0.5 * mass[a] * wp.dot(v[a], v[a])
