"""Second derivatives of the elastic energy of linear tetrahedra, float64.

The Newton solver needs the Hessian of the total potential; this module holds the
elastic parts as Warp functions and kernels in double precision (``wp.float64``,
``wp.mat33d``), the formulas of ``warpfinger.kernels.material`` carried one derivative
further.

Deviatoric Yeoh
---------------
With s = J^(-2/3), I1 = F : F, a = s I1 - 3 and Psi(a) = C10 a + C20 a^2 + C30 a^3,

    W_dev(F)   = Psi(a)
    da/dF      = D = 2 s (F - (I1 / 3) F^-T)                    (P_dev = Psi'(a) D)
    d2a[X, Y]  = 2 s X:Y - (4/3) s ((F^-T:X)(F:Y) + (F:X)(F^-T:Y))
                 + (4/9) s I1 (F^-T:X)(F^-T:Y) + (2/3) s I1 tr(F^-1 Y F^-1 X)
    d2W[X, Y]  = Psi''(a) (D:X)(D:Y) + Psi'(a) d2a[X, Y]

using ds/dF = -(2/3) s F^-T and d(F^-T)[Y] = -F^-T Y^T F^-T. On a P1 tet F = sum_a x_a g_a^T
(g_a = dN_a/dX, constant), so a node's direction i is X = e_i g_a^T, and with
f_a = F g_a, h_a = F^-T g_a, d_a = D g_a the 3 x 3 block of nodes (a, b) of V W_dev is

    H_ab = V [Psi'' d_a d_b^T + Psi' (2 s (g_a . g_b) I - (4/3) s (f_a h_b^T + h_a f_b^T)
              + (4/9) s I1 h_a h_b^T + (2/3) s I1 h_b h_a^T)].

Volumetric
----------
The element's current volume v = det(Ds) / 6 (Ds columns e_i = x_i - x_0) has the gradient
dv/dx_i = (e_j x e_k) / 6 over the cyclic (i, j, k) of (1, 2, 3), dv/dx_0 = -sum, and the
constant-coefficient Hessian d2v/de_1 de_2 = -[e_3]_x / 6, d2v/de_1 de_3 = [e_2]_x / 6,
d2v/de_2 de_3 = -[e_1]_x / 6 (zero diagonal, transposes below it). A volumetric energy
U(v / V') with U(J) = K/2 (J - 1)^2 then has

    H = (K / V') dv dv^T + U'(J) d2v,

the first part (rank one per volume) and the geometric part p d2v, p = U'(J). The element
scheme takes V' = 1 / (6 det Dm^-1), so J = v / V' = det F; the nodal scheme (v_a summed
over elements, ``warpfinger.fem.terms.volumetric``) keeps only p_e d2v_e here, its rank-one
part coupling the second ring.
"""

import warp as wp

# Loops stay loops (unrolled, the 4 x 4 node pairs times 3 x 3 components multiplied the
# generated code and its compile time) and no adjoints: nothing differentiates these.
wp.set_module_options({"enable_backward": False, "max_unroll": 1})

THIRD = wp.constant(wp.float64(1.0 / 3.0))
SIXTH = wp.constant(wp.float64(1.0 / 6.0))


@wp.func
def cofactor_d(F: wp.mat33d) -> wp.mat33d:
    """cof(F) = dJ/dF, columns (f1 x f2, f2 x f0, f0 x f1) of F's columns f_j."""
    f0 = wp.vec3d(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3d(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3d(F[0, 2], F[1, 2], F[2, 2])
    c0 = wp.cross(f1, f2)
    c1 = wp.cross(f2, f0)
    c2 = wp.cross(f0, f1)
    return wp.mat33d(c0[0], c1[0], c2[0], c0[1], c1[1], c2[1], c0[2], c1[2], c2[2])


@wp.func
def yeoh_invariant_d(F: wp.mat33d) -> wp.float64:
    """a = J^(-2/3) I1 - 3, the isochoric first invariant less its rest value (J > 0)."""
    J = wp.determinant(F)
    return wp.pow(J, wp.float64(-2.0) * THIRD) * wp.ddot(F, F) - wp.float64(3.0)


@wp.func
def yeoh_dev_energy_d(F: wp.mat33d, c10: wp.float64, c20: wp.float64,
                      c30: wp.float64) -> wp.float64:
    """W_dev = C10 a + C20 a^2 + C30 a^3 [Pa]."""
    a = yeoh_invariant_d(F)
    return a * (c10 + a * (c20 + a * c30))


@wp.func
def yeoh_dev_pk1_d(F: wp.mat33d, c10: wp.float64, c20: wp.float64,
                   c30: wp.float64) -> wp.mat33d:
    """P_dev = Psi'(a) 2 J^(-2/3) (F - (I1 / 3) F^-T) [Pa]."""
    J = wp.determinant(F)
    s = wp.pow(J, wp.float64(-2.0) * THIRD)
    I1 = wp.ddot(F, F)
    a = s * I1 - wp.float64(3.0)
    dpsi = c10 + a * (wp.float64(2.0) * c20 + wp.float64(3.0) * c30 * a)
    D = wp.float64(2.0) * s * (F - (I1 * THIRD / J) * cofactor_d(F))
    return dpsi * D


@wp.func
def yeoh_dev_second_d(F: wp.mat33d, c10: wp.float64, c20: wp.float64, c30: wp.float64,
                      X: wp.mat33d, Y: wp.mat33d) -> wp.float64:
    """d2W_dev[X, Y] [Pa]: the second derivative of ``yeoh_dev_energy_d`` along X and Y."""
    J = wp.determinant(F)
    s = wp.pow(J, wp.float64(-2.0) * THIRD)
    I1 = wp.ddot(F, F)
    a = s * I1 - wp.float64(3.0)
    dpsi = c10 + a * (wp.float64(2.0) * c20 + wp.float64(3.0) * c30 * a)
    ddpsi = wp.float64(2.0) * c20 + wp.float64(6.0) * c30 * a
    Fit = cofactor_d(F) / J
    Fi = wp.transpose(Fit)
    D = wp.float64(2.0) * s * (F - (I1 * THIRD) * Fit)
    tX = wp.ddot(Fit, X)
    tY = wp.ddot(Fit, Y)
    d2a = (wp.float64(2.0) * s * wp.ddot(X, Y)
           - wp.float64(4.0) * THIRD * s * (tX * wp.ddot(F, Y) + wp.ddot(F, X) * tY)
           + wp.float64(4.0) * THIRD * THIRD * s * I1 * tX * tY
           + wp.float64(2.0) * THIRD * s * I1 * wp.trace(Fi * Y * Fi * X))
    return ddpsi * wp.ddot(D, X) * wp.ddot(D, Y) + dpsi * d2a


@wp.func
def vol_energy_d(J: wp.float64, bulk: wp.float64) -> wp.float64:
    """U(J) = K/2 (J - 1)^2 [Pa]."""
    return wp.float64(0.5) * bulk * (J - wp.float64(1.0)) * (J - wp.float64(1.0))


@wp.func
def vol_pressure_d(J: wp.float64, bulk: wp.float64) -> wp.float64:
    """U'(J) = K (J - 1) [Pa]."""
    return bulk * (J - wp.float64(1.0))


@wp.func
def volume_hessian_block(e1: wp.vec3d, e2: wp.vec3d, e3: wp.vec3d, a: int,
                         b: int) -> wp.mat33d:
    """d2v / dx_a dx_b (nodes a, b in 0..3) of v = e_1 . (e_2 x e_3) / 6, e_i = x_i - x_0.

    Between edge nodes: d2v/de_1 de_2 = -[e_3]_x / 6, d2v/de_1 de_3 = [e_2]_x / 6,
    d2v/de_2 de_3 = -[e_1]_x / 6, zero diagonal, skew so the transposes flip sign;
    node 0 enters every edge with -1, so its blocks are minus the row (column) sums.
    """
    h01 = -wp.skew(e3) * SIXTH
    h02 = wp.skew(e2) * SIXTH
    h12 = -wp.skew(e1) * SIXTH
    # rows: edge i's blocks against edges 0, 1, 2 (H_ji = -H_ij)
    out = wp.mat33d()
    if a == 0 and b == 0:
        return out
    if a == 0:
        if b == 1:
            out = h01 + h02          # -(H_00 + H_10 + H_20) with H_10 = -h01, H_20 = -h02
        if b == 2:
            out = -h01 + h12         # -(H_01 + H_11 + H_21)
        if b == 3:
            out = -h02 - h12         # -(H_02 + H_12 + H_22)
        return out
    if b == 0:
        if a == 1:
            out = -h01 - h02
        if a == 2:
            out = h01 - h12
        if a == 3:
            out = h02 + h12
        return out
    if a == 1 and b == 2:
        out = h01
    if a == 1 and b == 3:
        out = h02
    if a == 2 and b == 3:
        out = h12
    if a == 2 and b == 1:
        out = -h01
    if a == 3 and b == 1:
        out = -h02
    if a == 3 and b == 2:
        out = -h12
    return out


@wp.func
def shape_gradient(Dinv: wp.mat33d, a: int) -> wp.vec3d:
    """g_a = dN_a/dX of a P1 tet: row a - 1 of Dm^-1, node 0 minus the sum of the rows."""
    if a == 0:
        return -wp.vec3d(Dinv[0, 0] + Dinv[1, 0] + Dinv[2, 0],
                         Dinv[0, 1] + Dinv[1, 1] + Dinv[2, 1],
                         Dinv[0, 2] + Dinv[1, 2] + Dinv[2, 2])
    return wp.vec3d(Dinv[a - 1, 0], Dinv[a - 1, 1], Dinv[a - 1, 2])


@wp.kernel
def tet_hessian_kernel(
    x: wp.array(dtype=wp.vec3d),
    tets: wp.array(dtype=wp.int32, ndim=2),
    dm_inv: wp.array(dtype=wp.mat33d),
    rest_volume: wp.array(dtype=wp.float64),
    volume_scale: wp.array(dtype=wp.float64),
    p_held: wp.array(dtype=wp.float64),
    c10: wp.float64, c20: wp.float64, c30: wp.float64, bulk: wp.float64,
    deviatoric: int, volumetric: int,
    blocks: wp.array(dtype=wp.float64, ndim=3),
    grad_v: wp.array(dtype=wp.vec3d, ndim=2),
):
    """Element Hessian blocks (12 x 12, node-major) of V W_dev(F) (``deviatoric`` = 1) plus
    a volumetric part (module docstring): ``volumetric`` = 1 the element scheme
    V' U(v / V') with V' = ``volume_scale``, 2 the nodal scheme's geometric part
    p d2v with p = ``p_held``, 0 none. Also writes dv/dx_a (4 per tet) to ``grad_v``.
    """
    e = wp.tid()
    n0 = tets[e, 0]
    e1 = x[tets[e, 1]] - x[n0]
    e2 = x[tets[e, 2]] - x[n0]
    e3 = x[tets[e, 3]] - x[n0]
    Ds = wp.mat33d(e1[0], e2[0], e3[0], e1[1], e2[1], e3[1], e1[2], e2[2], e3[2])
    Dinv = dm_inv[e]
    F = Ds * Dinv
    # dv/dx per node.
    gv1 = wp.cross(e2, e3) * SIXTH
    gv2 = wp.cross(e3, e1) * SIXTH
    gv3 = wp.cross(e1, e2) * SIXTH
    gv0 = -(gv1 + gv2 + gv3)
    grad_v[e, 0] = gv0
    grad_v[e, 1] = gv1
    grad_v[e, 2] = gv2
    grad_v[e, 3] = gv3
    # Deviatoric invariants (J > 0: the solver rejects inverted elements first).
    J = wp.determinant(F)
    s = wp.pow(J, wp.float64(-2.0) * THIRD)
    I1 = wp.ddot(F, F)
    a = s * I1 - wp.float64(3.0)
    dpsi = c10 + a * (wp.float64(2.0) * c20 + wp.float64(3.0) * c30 * a)
    ddpsi = wp.float64(2.0) * c20 + wp.float64(6.0) * c30 * a
    Fit = cofactor_d(F) / J
    V = rest_volume[e]
    p = wp.float64(0.0)
    k_vol = wp.float64(0.0)
    if volumetric == 1:
        Vs = volume_scale[e]
        J_vol = (wp.dot(e1, gv1)) / Vs
        p = vol_pressure_d(J_vol, bulk)
        k_vol = bulk / Vs
    if volumetric == 2:
        p = p_held[e]
    eye = wp.identity(n=3, dtype=wp.float64)
    # H is symmetric: the pairs b >= a, mirrored.
    for na in range(4):
        ga = shape_gradient(Dinv, na)
        fa = F * ga
        ha = Fit * ga
        da = wp.float64(2.0) * s * (fa - (I1 * THIRD) * ha)
        for nb in range(na, 4):
            gb = shape_gradient(Dinv, nb)
            H = wp.mat33d()
            if deviatoric != 0:
                fb = F * gb
                hb = Fit * gb
                db = wp.float64(2.0) * s * (fb - (I1 * THIRD) * hb)
                d2a = (wp.float64(2.0) * s * wp.dot(ga, gb) * eye
                       - wp.float64(4.0) * THIRD * s * (wp.outer(fa, hb) + wp.outer(ha, fb))
                       + wp.float64(4.0) * THIRD * THIRD * s * I1 * wp.outer(ha, hb)
                       + wp.float64(2.0) * THIRD * s * I1 * wp.outer(hb, ha))
                H = V * (ddpsi * wp.outer(da, db) + dpsi * d2a)
            if volumetric != 0:
                H = H + p * volume_hessian_block(e1, e2, e3, na, nb)
                if volumetric == 1:
                    H = H + k_vol * wp.outer(grad_v[e, na], grad_v[e, nb])
            for i in range(3):
                for k in range(3):
                    blocks[e, 3 * na + i, 3 * nb + k] = H[i, k]
                    blocks[e, 3 * nb + k, 3 * na + i] = H[i, k]


@wp.kernel
def dev_tangent_kernel(
    F: wp.array(dtype=wp.mat33d),
    volume: wp.array(dtype=wp.float64),
    c10: wp.float64, c20: wp.float64, c30: wp.float64,
    out: wp.array(dtype=wp.float64, ndim=3),
):
    """out[k] (9 x 9) = V_k d2W_dev / dF dF at F_k, row 3 i + j, column 3 m + n:
    ``yeoh_dev_second_d`` along X = e_i e_j^T and Y = e_m e_n^T (the edge scheme's C)."""
    k = wp.tid()
    Fk = F[k]
    for r in range(9):
        X = wp.mat33d()
        X[r // 3, r % 3] = wp.float64(1.0)
        for c in range(r, 9):
            Y = wp.mat33d()
            Y[c // 3, c % 3] = wp.float64(1.0)
            value = volume[k] * yeoh_dev_second_d(Fk, c10, c20, c30, X, Y)
            out[k, r, c] = value
            out[k, c, r] = value
