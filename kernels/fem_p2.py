"""Explicit FEM kernels for quadratic (10-node, P2) tetrahedra: forces, pressure, energy, step.

Discretisation (the energy the host Newton terms use, ``warpfinger.fem.terms``)
-----------------------------------------------------------------------------
Nodes in VTK order (``warpfinger.fem.elements.p2``); at each of the 4 points q of the degree-2
rule, F_eq = sum_a x_a (outer) G_eqa with G_eqa = dN_a/dX (``Model.qp_gradients``, index
(e * 4 + q) * 10 + a) and weight w_eq = w_q det(dX/dxi) (``Model.qp_weights``). Since
sum_a G_eqa = 0, F_eq = sum_{a >= 1} (x_a - x_0) (outer) G_eqa: the kernels build F from the
compensated edges x_a - x_0 (``fem.edge``), and node 0 gets minus the sum of the other nine
forces, so an element's forces sum to zero (translation invariance) and are the exact
gradient of the energy as evaluated (dF/dx_0 = -sum_{a >= 1} G_a).

* Deviatoric: E_dev = sum_e sum_q w_eq W_dev(F_eq) (``material.yeoh_dev_*``, J floor there).
* Volumetric, corner-averaged (P2/P1, the nodal analogue of Bonet & Burton): for a corner
  node c, v_c = sum_{e owns c} sum_q w_eq L_c(xi_q) J_eq, L_c the element's barycentric
  coordinate of corner c (``bary[q, c]``), V_c = ``Model.node_rest_volume`` and
  E_vol = sum_c V_c K/2 (v_c / V_c - 1)^2. With dJ/dF = cof(F) its gradient on node b is
  sum_e sum_q w_eq p_eq cof(F_eq) G_eqb, p_eq = sum_{c in e} L_c(xi_q) U'(v_c / V_c).
  Two passes, as for P1: ``p2_volume_scatter_kernel`` (which also stores the F_eq) then
  ``p2_force_kernel`` (stresses and node forces from the stored F_eq).
* Follower pressure on the curved 6-node cavity faces (wound out of the solid):
  E_p = sum_f (p_f / 3) sum_q w_q x . (x_u x x_v) (degree-4 rule, exact: minus p times the
  enclosed volume for a closed cavity), whose gradient over a closed cavity is the
  follower load: face node a gets -p sum_q w_q N_a (x_u x x_v) (``p2_pressure_force_kernel``;
  the host term's form, ``fem.terms.pressure_curved``). It needs only edge vectors, so it
  is free of the float32 cancellation of absolute positions.

Also: the deviatoric energy per element (``p2_energy_kernel``), the current-state step of
the eight linear sub-tets (``p2_step_rate_kernel``, ``solvers.explicit.P2StepEstimate``) and
the quadrature-point inversion check (``p2_check_kernel``).

Precision: float32, as ``kernels/fem.py``. Loops over the ten nodes stay loops
(``max_unroll = 1``; unrolled they compiled in 4.4 s instead of 3.0 s and ran no faster on
the CPU) and no adjoints are generated: the module compiles in about 2-3 s on one CPU core
(``tools/bench_p2_explicit.py``).
"""

import warp as wp
from warpfinger.kernels.fem import (
    edge,
    j_pow_minus_two_thirds,
    yeoh_gradient_modulus,
    yeoh_shear_tangent,
)
from warpfinger.kernels.material import J_FLOOR, det_grad, vol_pressure, yeoh_dev_energy

wp.set_module_options({"enable_backward": False, "max_unroll": 1})

QP = wp.constant(4)
"""Quadrature points per element (the degree-2 rule of ``TetP2.quadrature``)."""
NODES = wp.constant(10)


@wp.func
def qp_F(x: wp.array(dtype=wp.vec3), x_lo: wp.array(dtype=wp.vec3),
         tets: wp.array2d(dtype=wp.int32), grads: wp.array(dtype=wp.vec3), e: int, q: int):
    """F_eq = sum_{a >= 1} (x_a - x_0) (outer) G_eqa [-] (compensated edges)."""
    i0 = tets[e, 0]
    base = (e * QP + q) * NODES
    F = wp.mat33(0.0)
    for a in range(1, NODES):
        F = F + wp.outer(edge(x, x_lo, i0, tets[e, a]), grads[base + a])
    return F


@wp.func
def element_F(x: wp.array(dtype=wp.vec3), x_lo: wp.array(dtype=wp.vec3),
              tets: wp.array2d(dtype=wp.int32), grads: wp.array(dtype=wp.vec3), e: int):
    """(F_e0, F_e1, F_e2, F_e3) of ``qp_F``, each edge read once."""
    i0 = tets[e, 0]
    base = e * QP * NODES
    F0 = wp.mat33(0.0)
    F1 = wp.mat33(0.0)
    F2 = wp.mat33(0.0)
    F3 = wp.mat33(0.0)
    for a in range(1, NODES):
        d = edge(x, x_lo, i0, tets[e, a])
        F0 = F0 + wp.outer(d, grads[base + a])
        F1 = F1 + wp.outer(d, grads[base + NODES + a])
        F2 = F2 + wp.outer(d, grads[base + 2 * NODES + a])
        F3 = F3 + wp.outer(d, grads[base + 3 * NODES + a])
    return F0, F1, F2, F3


@wp.kernel
def p2_volume_scatter_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    grads: wp.array(dtype=wp.vec3),
    weights: wp.array(dtype=float),
    bary: wp.mat44,
    node_volume: wp.array(dtype=float),
    qp_F_out: wp.array(dtype=wp.mat33),
):
    """Pass A: node_volume[c] += sum_q w_eq L_c(xi_q) J_eq [m^3] at the element's corners,
    and qp_F_out[4 e + q] = F_eq (read by pass B instead of forming F again).

    ``bary[q, c]`` = L_c(xi_q); ``node_volume`` must be zeroed before (edge nodes stay 0).
    """
    e = wp.tid()
    F0, F1, F2, F3 = element_F(x, x_lo, tets, grads, e)
    q0 = e * QP
    qp_F_out[q0] = F0
    qp_F_out[q0 + 1] = F1
    qp_F_out[q0 + 2] = F2
    qp_F_out[q0 + 3] = F3
    J = wp.vec4(weights[q0] * wp.determinant(F0), weights[q0 + 1] * wp.determinant(F1),
                weights[q0 + 2] * wp.determinant(F2), weights[q0 + 3] * wp.determinant(F3))
    for c in range(4):
        wp.atomic_add(node_volume, tets[e, c], bary[0, c] * J[0] + bary[1, c] * J[1]
                      + bary[2, c] * J[2] + bary[3, c] * J[3])


@wp.func
def qp_stress(F: wp.mat33, w: float, bary: wp.mat44, u: wp.vec4, q: int, c10: float,
              c20: float, c30: float):
    """-w (P_dev(F) + p cof(F)) with p = sum_c L_c(xi_q) u_c [Pa m^3].

    P_dev = 2 J^(-2/3) W'(I1b) (F - (I1 / 3) cof(F) / J) as ``material.yeoh_dev_pk1`` (the
    cofactor term dropped where J <= J_FLOOR), sharing one cofactor with the pressure term
    and taking J^(-2/3) from ``fem.j_pow_minus_two_thirds`` (no ``pow`` near J = 1).
    """
    p = bary[q, 0] * u[0] + bary[q, 1] * u[1] + bary[q, 2] * u[2] + bary[q, 3] * u[3]
    cof = det_grad(F)
    J = F[0, 0] * cof[0, 0] + F[1, 0] * cof[1, 0] + F[2, 0] * cof[2, 0]
    Jm = j_pow_minus_two_thirds(wp.max(J, J_FLOOR))
    I1 = wp.ddot(F, F)
    a = Jm * I1 - 3.0
    s = 2.0 * Jm * (c10 + a * (2.0 * c20 + 3.0 * c30 * a))
    c = p
    if J > J_FLOOR:
        c = p - s * I1 / (3.0 * J)
    return (-w) * (s * F + c * cof)


@wp.kernel
def p2_force_kernel(
    qp_F: wp.array(dtype=wp.mat33),
    tets: wp.array2d(dtype=wp.int32),
    grads: wp.array(dtype=wp.vec3),
    weights: wp.array(dtype=float),
    bary: wp.mat44,
    node_volume: wp.array(dtype=float),
    node_inv_rest_volume: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    f: wp.array(dtype=wp.vec3),
):
    """Pass B: elastic forces of element e (deviatoric + corner-averaged volumetric) [N].

    At each point q, S_q = -w_eq (P_dev(F_eq) + p_eq cof(F_eq)), p_eq = sum_c L_c(xi_q)
    U'(v_c / V_c) (``node_volume`` and F_eq = ``qp_F[4 e + q]`` from pass A); node
    a = 1..9 gets sum_q S_q G_eqa and node 0 minus their sum.
    """
    e = wp.tid()
    u = wp.vec4(0.0)
    for c in range(4):
        n = tets[e, c]
        u[c] = vol_pressure(node_volume[n] * node_inv_rest_volume[n], bulk)
    q0 = e * QP
    S0 = qp_stress(qp_F[q0], weights[q0], bary, u, 0, c10, c20, c30)
    S1 = qp_stress(qp_F[q0 + 1], weights[q0 + 1], bary, u, 1, c10, c20, c30)
    S2 = qp_stress(qp_F[q0 + 2], weights[q0 + 2], bary, u, 2, c10, c20, c30)
    S3 = qp_stress(qp_F[q0 + 3], weights[q0 + 3], bary, u, 3, c10, c20, c30)
    base = e * QP * NODES
    total = wp.vec3(0.0)
    for a in range(1, NODES):
        fa = (S0 * grads[base + a] + S1 * grads[base + NODES + a]
              + S2 * grads[base + 2 * NODES + a] + S3 * grads[base + 3 * NODES + a])
        wp.atomic_add(f, tets[e, a], fa)
        total = total + fa
    wp.atomic_add(f, tets[e, 0], -total)


@wp.kernel
def p2_pressure_force_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    faces: wp.array2d(dtype=wp.int32),
    face_cavity: wp.array(dtype=wp.int32),
    pressure: wp.array(dtype=float),
    tri_N: wp.array2d(dtype=float),
    tri_Nu: wp.array2d(dtype=float),
    tri_Nv: wp.array2d(dtype=float),
    tri_w: wp.array(dtype=float),
    f: wp.array(dtype=wp.vec3),
):
    """Follower pressure on a curved 6-node cavity face, added to f [N].

    At rule point q (``tri_*[q, a]``: N_a, dN_a/du, dN_a/dv; weights ``tri_w``, sum 1/2):
    x_u = sum_{a >= 1} N_a,u (x_a - x_0) (likewise x_v), and face node a gets
    -p w_q N_a (x_u x x_v): the load p n dA with the quadratic shape functions, each
    face's resultant -p times its curved area vector (``tri_N`` unused but for N_a).
    """
    t = wp.tid()
    i0 = faces[t, 0]
    s = -pressure[face_cavity[t]]
    for q in range(tri_w.shape[0]):
        xu = wp.vec3(0.0)
        xv = wp.vec3(0.0)
        for a in range(1, 6):
            d = edge(x, x_lo, i0, faces[t, a])
            xu = xu + tri_Nu[q, a] * d
            xv = xv + tri_Nv[q, a] * d
        n = (s * tri_w[q]) * wp.cross(xu, xv)
        for a in range(6):
            wp.atomic_add(f, faces[t, a], tri_N[q, a] * n)


@wp.kernel
def p2_energy_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    grads: wp.array(dtype=wp.vec3),
    weights: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    energy: wp.array(dtype=float),
):
    """energy[e] = sum_q w_eq W_dev(F_eq) [J]; the volumetric part is per corner node
    (``fem.node_volume_energy_kernel`` over nodes 0 .. corner_count - 1, after pass A)."""
    e = wp.tid()
    F0, F1, F2, F3 = element_F(x, x_lo, tets, grads, e)
    q0 = e * QP
    energy[e] = (weights[q0] * yeoh_dev_energy(F0, c10, c20, c30)
                 + weights[q0 + 1] * yeoh_dev_energy(F1, c10, c20, c30)
                 + weights[q0 + 2] * yeoh_dev_energy(F2, c10, c20, c30)
                 + weights[q0 + 3] * yeoh_dev_energy(F3, c10, c20, c30))


@wp.kernel
def p2_step_rate_kernel(
    x: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    sub_tets: wp.array2d(dtype=wp.int32),
    sub_dm_inv: wp.array(dtype=wp.mat33),
    kappa: wp.array(dtype=float),
    c10: float,
    c20: float,
    c30: float,
    bulk: float,
    density: float,
    rate2: wp.array(dtype=float),
    dt_min: wp.array(dtype=float),
):
    """Current-state step of element e from its eight linear sub-tetrahedra [s].

    rate2[e] = max over sub-tets s of r_s = (c_s / l_s)^2 + W'' |g|^2 grad2_s / rho, the
    quantity of ``fem.stable_dt_kernel`` for the sub-tet (current smallest altitude l_s,
    dilatational speed with the Yeoh tangent shear modulus, rank-one W'' part over the rest
    gradients ``sub_dm_inv[8 e + s]``); dt_min[0] = min_e sqrt(kappa[e] / rate2[e]), kappa_e
    calibrated at rest so that this is the element eigenvalue bound 2 / sqrt(lambda_max)
    there. ``sub_tets`` (8, 4): local node indices (``p2.SUB_TETS``). A degenerate or
    inverted sub-tet is skipped (``check`` reports inversions); ``dt_min`` must hold a large
    value on entry.
    """
    e = wp.tid()
    worst = float(0.0)
    for s in range(8):
        i = tets[e, sub_tets[s, 0]]
        x0 = x[i]
        e1 = x[tets[e, sub_tets[s, 1]]] - x0
        e2 = x[tets[e, sub_tets[s, 2]]] - x0
        e3 = x[tets[e, sub_tets[s, 3]]] - x0
        Ds = wp.matrix_from_cols(e1, e2, e3)
        v6 = wp.determinant(Ds)
        area2 = wp.max(wp.max(wp.length(wp.cross(e1, e2)), wp.length(wp.cross(e2, e3))),
                       wp.max(wp.length(wp.cross(e3, e1)),
                              wp.length(wp.cross(e2 - e1, e3 - e1))))
        if v6 > 0.0 and area2 > 0.0:
            B = sub_dm_inv[e * 8 + s]
            F = Ds * B
            mu = yeoh_shear_tangent(F, c10, c20, c30)
            c2 = (bulk + (4.0 / 3.0) * mu) / density
            l = v6 / area2
            r1 = wp.vec3(B[0, 0], B[0, 1], B[0, 2])
            r2 = wp.vec3(B[1, 0], B[1, 1], B[1, 2])
            r3 = wp.vec3(B[2, 0], B[2, 1], B[2, 2])
            grad2 = wp.max(wp.max(wp.dot(r1, r1), wp.dot(r2, r2)),
                           wp.max(wp.dot(r3, r3), wp.length_sq(r1 + r2 + r3)))
            r = c2 / (l * l) + yeoh_gradient_modulus(F, c20, c30) * grad2 / density
            worst = wp.max(worst, r)
    rate2[e] = worst
    if worst > 0.0:
        wp.atomic_min(dt_min, 0, wp.sqrt(kappa[e] / worst))


@wp.kernel
def p2_check_kernel(
    x: wp.array(dtype=wp.vec3),
    x_lo: wp.array(dtype=wp.vec3),
    tets: wp.array2d(dtype=wp.int32),
    grads: wp.array(dtype=wp.vec3),
    first_bad: wp.array(dtype=wp.int32),
):
    """first_bad[0] = min index of an element with det F_eq <= 0 (or not finite) at one of
    its quadrature points: an element curved past inversion whose corner tet is still
    positive (``fem.check_tets_kernel`` sees only that). ``first_bad[0]`` must hold
    tet_count or a smaller offender on entry."""
    e = wp.tid()
    F0, F1, F2, F3 = element_F(x, x_lo, tets, grads, e)
    J = wp.min(wp.min(wp.determinant(F0), wp.determinant(F1)),
               wp.min(wp.determinant(F2), wp.determinant(F3)))
    if not (J > 0.0):  # also true for NaN
        wp.atomic_min(first_bad, 0, e)
