"""Verification of the compressible Yeoh material (warpfinger.kernels.material).

Checks the float32 Warp stress against the gradient of the float32 Warp energy
(wp.Tape), against a float64 finite difference of an independent numpy energy,
against the closed-form uniaxial responses in warpfinger.fem.material, and against
the rest-state and frame-indifference identities.

Tolerances. Every float32 comparison uses ``f32_error_bound``: a first-order,
worst-case rounding-error bound (Higham, *Accuracy and Stability of Numerical
Algorithms*, 2nd ed., ch. 3: a chain of n roundings has relative error at most
gamma_n = n u / (1 - n u), u = 2^-24) propagated through the same sequence of
operations the Warp functions perform, at the actual F. It scales with u times
the conditioning of the evaluation at that F (cancellation in I1b - 3, J - 1 and
F - (I1/3) F^-T), so no number in it is fitted to the measurements.
"""

import numpy as np
import pytest
import warp as wp

from warpfinger.kernels import material as mk
from warpfinger.fem.material import (
    bulk_modulus,
    uniaxial_nominal_stress_compressible,
    uniaxial_nominal_stress_incompressible,
    uniaxial_pk1_components,
    youngs_modulus,
)

wp.init()
DEVICE = "cpu"

# Paper constants (Yeoh, SI units) and the small-strain Poisson ratio.
C10 = 1.58e4  # [Pa]  (1.58e-2 MPa)
C20 = 4.8e2  # [Pa]   (4.8e-4 MPa)
C30 = 1.13e2  # [Pa]  (1.13e-4 MPa)
NU = 0.49
K_049 = bulk_modulus(C10, NU)  # [Pa], ~1.57e6
MU0 = 2.0 * C10  # [Pa]

MATERIALS = {
    "yeoh": (C10, C20, C30, K_049),
    "neo_hookean": (C10, 0.0, 0.0, K_049),
}

U32 = 2.0**-24  # unit roundoff of float32, round to nearest
U64 = 2.0**-53  # unit roundoff of float64
J_FLOOR = float(np.float32(1.0e-6))  # mirrors kernels/material.J_FLOOR (a float32 constant)


def gamma(n: int) -> float:
    """gamma_n = n u / (1 - n u): relative error bound of n float32 roundings."""
    return n * U32 / (1.0 - n * U32)


def f32(x: float) -> float:
    """The float64 value of x rounded to float32 (what the kernels receive)."""
    return float(np.float32(x))


def f32_params(c10, c20, c30, K):
    return f32(c10), f32(c20), f32(c30), f32(K)


# ---------------------------------------------------------------------------
# float64 numpy reference (written independently of the Warp code)
# ---------------------------------------------------------------------------


def energy_np(F, c10, c20, c30, K):
    """W = sum_i Ci0 (J^-2/3 tr F^T F - 3)^i + K/2 (J-1)^2, float64, J > 0."""
    J = np.linalg.det(F)
    a = J ** (-2.0 / 3.0) * np.sum(F * F) - 3.0
    return c10 * a + c20 * a**2 + c30 * a**3 + 0.5 * K * (J - 1.0) ** 2


def pk1_np(F, c10, c20, c30, K):
    """P = dW/dI1b 2 J^-2/3 (F - I1/3 F^-T) + K (J-1) J F^-T, float64, J > 0."""
    J = np.linalg.det(F)
    I1 = np.sum(F * F)
    a = J ** (-2.0 / 3.0) * I1 - 3.0
    W1 = c10 + 2.0 * c20 * a + 3.0 * c30 * a**2
    FinvT = np.linalg.inv(F).T
    return 2.0 * W1 * J ** (-2.0 / 3.0) * (F - I1 / 3.0 * FinvT) + K * (J - 1.0) * J * FinvT


def fd_gradient(energy, F, h):
    """Central difference dW/dF_ij ~ (W(F + h e_ij) - W(F - h e_ij)) / (2h)."""
    D = np.zeros((3, 3))
    for i in range(3):
        for j in range(3):
            E = np.zeros((3, 3))
            E[i, j] = h
            D[i, j] = (energy(F + E) - energy(F - E)) / (2.0 * h)
    return D


# ---------------------------------------------------------------------------
# float32 rounding-error bound for one evaluation of yeoh_energy / yeoh_pk1
# ---------------------------------------------------------------------------


def _cross_abs(a, b):
    """|a| x |b| with every product added: bounds the terms of a cross product."""
    a, b = np.abs(a), np.abs(b)
    return np.array(
        [a[1] * b[2] + a[2] * b[1], a[2] * b[0] + a[0] * b[2], a[0] * b[1] + a[1] * b[0]]
    )


def f32_error_bound(F, c10, c20, c30, K):
    """First-order worst-case rounding bound of the float32 Warp evaluation at F.

    F and the constants must already be float32-representable, so the bound is
    for the arithmetic only. Each line follows one operation of
    kernels/material.py (gamma_n for n roundings; pow is taken as <= 2 ulp = 4u,
    the CUDA powf bound, which covers the CPU libm):

        J    = r0 . (r1 x r2)        dJ   = gamma_5 perm(|F|)
        cof  = columns f_i x f_j     dcof = gamma_2 |f_i| x |f_j|
        I1   = sum F_ij^2 (fma)      dI1  = gamma_9 I1
        Jm   = pow(J, -fl(2/3))      eJm  = 4u + (2/3)|ln J| u + (2/3) dJ/|J|
        a    = Jm I1 - 3             da   = I1b (eJm + gamma_9 + u) + u |a|
        W1   = C10 + a(2C20 + 3C30a)  dW1  = |W1'| da + gamma_5 sum|terms|
        G    = F - (I1 fl(1/3)/J) cof
        P    = 2 Jm W1 G + K (J-1) cof
    and products/sums propagate as d(xy) = |x|dy + |y|dx + u|xy|.

    The reverse-mode gradient (wp.Tape) forms the same three terms
    2 Jm W1 F, -(2/3) W1 I1 J^-5/3 cof and K (J-1) cof with the same rounding
    depth per term, so this bound applies to it as well.

    Returns:
        (dW [Pa], dP [Pa] entrywise (3, 3)).
    """
    A = np.abs(F)
    cols = [F[:, j] for j in range(3)]
    cof = np.column_stack([np.cross(cols[1], cols[2]), np.cross(cols[2], cols[0]),
                           np.cross(cols[0], cols[1])])
    cof_abs = np.column_stack([_cross_abs(cols[1], cols[2]), _cross_abs(cols[2], cols[0]),
                               _cross_abs(cols[0], cols[1])])
    J = float(np.linalg.det(F))
    J_abs = float(A[0] @ _cross_abs(A[1], A[2]))  # permanent of |F|
    dJ = gamma(5) * J_abs
    dcof = gamma(2) * cof_abs
    I1 = float(np.sum(F * F))

    active = J > J_FLOOR
    Jc = J if active else J_FLOOR
    Jm = Jc ** (-2.0 / 3.0)
    eJm = 4.0 * U32 + (2.0 / 3.0) * abs(np.log(Jc)) * U32
    if active:
        eJm += (2.0 / 3.0) * dJ / abs(J)
    I1b = Jm * I1
    a = I1b - 3.0
    da = I1b * (eJm + gamma(9) + U32) + U32 * abs(a)
    W1 = c10 + 2.0 * c20 * a + 3.0 * c30 * a**2
    W1_abs = c10 + 2.0 * c20 * abs(a) + 3.0 * c30 * a**2
    dW1 = abs(2.0 * c20 + 6.0 * c30 * a) * da + gamma(5) * W1_abs

    # Energy.
    Wdev = c10 * a + c20 * a**2 + c30 * a**3
    dWdev = W1_abs * da + gamma(5) * (c10 * abs(a) + c20 * a**2 + c30 * abs(a) ** 3)
    U = 0.5 * K * (J - 1.0) ** 2
    dU = K * abs(J - 1.0) * (dJ + U32 * abs(J - 1.0)) + gamma(3) * U
    dW = dWdev + dU + U32 * (abs(Wdev) + U)

    # Stress.
    if active:
        s = I1 / (3.0 * J)
        ds = abs(s) * (gamma(9) + 3.0 * U32 + dJ / abs(J))
        sc = s * cof
        dsc = abs(s) * dcof + ds * np.abs(cof) + U32 * np.abs(sc)
        G = F - sc
        dG = dsc + U32 * (A + np.abs(sc))
    else:
        G = F.copy()
        dG = np.zeros((3, 3))
    c = 2.0 * Jm * W1
    dc = 2.0 * Jm * (dW1 + abs(W1) * eJm) + U32 * abs(c)
    Pdev = c * G
    dPdev = abs(c) * dG + dc * np.abs(G) + U32 * np.abs(Pdev)
    p = K * (J - 1.0)
    dp = K * (dJ + U32 * abs(J - 1.0)) + U32 * abs(p)
    Pvol = p * cof
    dPvol = abs(p) * dcof + dp * np.abs(cof) + U32 * np.abs(Pvol)
    dP = dPdev + dPvol + U32 * (np.abs(Pdev) + np.abs(Pvol))
    return dW, dP


# ---------------------------------------------------------------------------
# Warp evaluation helpers
# ---------------------------------------------------------------------------


def warp_energy_pk1(F32, params):
    """(W, P) from mk.yeoh_energy / mk.yeoh_pk1, F32 of shape (n, 3, 3) float32."""
    F = wp.array(F32, dtype=wp.mat33, device=DEVICE)
    W = wp.zeros(len(F32), dtype=float, device=DEVICE)
    P = wp.zeros(len(F32), dtype=wp.mat33, device=DEVICE)
    wp.launch(mk.eval_energy_pk1_kernel, dim=len(F32), inputs=[F, *params], outputs=[W, P],
              device=DEVICE)
    return W.numpy().astype(np.float64), P.numpy().astype(np.float64)


def warp_energy_grad(F32, params):
    """dW/dF of mk.yeoh_energy by reverse-mode autodiff (wp.Tape)."""
    F = wp.array(F32, dtype=wp.mat33, device=DEVICE, requires_grad=True)
    W = wp.zeros(len(F32), dtype=float, device=DEVICE, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(mk.eval_energy_kernel, dim=len(F32), inputs=[F, *params], outputs=[W],
                  device=DEVICE)
    tape.backward(grads={W: wp.ones(len(F32), dtype=float, device=DEVICE)})
    return F.grad.numpy().astype(np.float64)


def random_deformation_gradients(seed, n=256, min_det=0.2):
    """n samples of F = I + 0.3 randn, those with det F < min_det rejected, as float32."""
    rng = np.random.default_rng(seed)
    F = np.eye(3) + 0.3 * rng.standard_normal((4 * n, 3, 3))
    F = F[np.linalg.det(F) >= min_det][:n]
    assert len(F) == n
    return F.astype(np.float32)


def random_rotations(seed, n):
    """n Haar-distributed proper rotations (QR of a Gaussian, sign-fixed, det +1)."""
    rng = np.random.default_rng(seed)
    Q, R = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    Q = Q * np.sign(np.diagonal(R, axis1=1, axis2=2))[:, None, :]
    Q[np.linalg.det(Q) < 0, :, 0] *= -1.0
    return Q


# ---------------------------------------------------------------------------
# 1. stress == gradient of energy (autodiff)
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(MATERIALS))
def test_pk1_matches_tape_gradient_of_energy(name):
    params = MATERIALS[name]
    p32 = f32_params(*params)
    F32 = random_deformation_gradients(seed=1)
    _, P = warp_energy_pk1(F32, params)
    G = warp_energy_grad(F32, params)
    rel = []
    for k, F in enumerate(F32.astype(np.float64)):
        _, dP = f32_error_bound(F, *p32)
        err = np.linalg.norm(P[k] - G[k])
        # P = dW/dF: both are float32 evaluations, each within dP of the exact value.
        assert err <= 2.0 * np.linalg.norm(dP), (k, err, np.linalg.norm(dP))
        rel.append(err / (np.linalg.norm(P[k]) + C10))
    print(f"{name}: max ||P - dW/dF||_F / (||P||_F + C10) = {max(rel):.3e}")


# ---------------------------------------------------------------------------
# 2. stress == float64 finite difference of an independent numpy energy
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(MATERIALS))
def test_pk1_matches_float64_finite_difference(name):
    params = MATERIALS[name]
    p32 = f32_params(*params)
    F32 = random_deformation_gradients(seed=2, n=64)
    _, P = warp_energy_pk1(F32, params)
    h = 2.0**-17  # ~ (eps64)^(1/3): balances h^2 truncation against eps64/h rounding
    rel_fd, rel_w = [], []
    for k, F in enumerate(F32.astype(np.float64)):
        def W(X):
            return energy_np(X, *p32)

        D = fd_gradient(W, F, h)
        dW32, dP = f32_error_bound(F, *p32)
        # Truncation of the central difference is c h^2, so D(h) - D(2h) = 3 c h^2 and
        # ||D(h) - D(2h)|| over-estimates it 3x. Rounding: numpy's W has the operation
        # structure of the float32 bound, so |dW64| <= dW32 u64/u32 per evaluation and
        # each FD entry carries <= 2 dW64 / (2h); 3 = sqrt(9 entries) for the norm.
        fd_err = np.linalg.norm(D - fd_gradient(W, F, 2.0 * h)) + 3.0 * dW32 * (U64 / U32) / h
        scale = np.linalg.norm(D) + C10
        # FD reference quality: ||dW/dF - D||_F <= 1e-4 (||D||_F + C10).
        assert fd_err <= 1.0e-4 * scale, (k, fd_err / scale)
        # numpy analytic P = dW/dF (float64), within the FD error.
        assert np.linalg.norm(pk1_np(F, *p32) - D) <= fd_err, k
        # Warp float32 P = dW/dF within its rounding bound plus the FD reference error.
        err = np.linalg.norm(P[k] - D)
        assert err <= np.linalg.norm(dP) + fd_err, (k, err, np.linalg.norm(dP), fd_err)
        rel_fd.append(fd_err / scale)
        rel_w.append(err / scale)
    print(f"{name}: FD reference max rel err estimate {max(rel_fd):.3e}; "
          f"warp vs FD max ||dP||_F / (||P||_F + C10) = {max(rel_w):.3e}")


# ---------------------------------------------------------------------------
# 3. uniaxial material point
# ---------------------------------------------------------------------------

LAMBDAS = np.linspace(1.0, 3.0, 9)


def test_uniaxial_warp_pk1_matches_compressible_closed_form():
    params = MATERIALS["yeoh"]
    p32 = f32_params(*params)
    P11_host, lt = uniaxial_nominal_stress_compressible(LAMBDAS, *params)
    F32 = np.zeros((len(LAMBDAS), 3, 3), dtype=np.float32)
    F32[:, 0, 0] = LAMBDAS
    F32[:, 1, 1] = lt
    F32[:, 2, 2] = lt
    _, P = warp_energy_pk1(F32, params)
    for k, lam in enumerate(LAMBDAS):
        F = F32[k].astype(np.float64)
        # Exact stresses at the float32-rounded stretches (input rounding only).
        P11_r, P22_r = uniaxial_pk1_components(F[0, 0], F[1, 1], *p32)
        _, dP = f32_error_bound(F, *p32)
        # Off-diagonal P of a diagonal F: products with exact zeros, so exactly 0.
        assert np.all(P[k][~np.eye(3, dtype=bool)] == 0.0), k
        # Lateral traction-free: P22 = P33 = 0 at the solved lt (Pii = 0 up to rounding).
        for i in (1, 2):
            assert abs(P[k][i, i]) <= dP[i, i] + abs(P22_r), (lam, i, P[k][i, i], dP[i, i])
        # P11 = (4/3) W1 J^-2/3 (lam^2 - lt^2)/lam + K (J-1) lt^2 (host closed form).
        assert abs(P[k][0, 0] - P11_host[k]) <= dP[0, 0] + abs(P11_r - P11_host[k]), lam
        assert abs(P[k][0, 0] - P11_host[k]) <= 0.01 * abs(P11_host[k]) + dP[0, 0], lam
        if lam > 1.0:
            print(f"lam={lam:.2f}: |P22|/P11={abs(P[k][1, 1]) / P[k][0, 0]:.2e}, "
                  f"|P11-host|/host={abs(P[k][0, 0] - P11_host[k]) / P11_host[k]:.2e}")


def _lateral_residual_bound(lam, lt, params):
    """|P22| allowed at brentq's root: |dP22/dlt| (xtol + rtol lt) + 2 float64 rounding.

    brentq returns lt within xtol + rtol |lt| of the root (xtol = 1e-15,
    rtol = 4 eps64 in warpfinger.fem.material); rounding of P22 itself is the float32
    bound rescaled by u64/u32 (same operation structure), counted for the
    evaluation at the root and the one that decided the bracket.
    """
    step = 1e-6 * lt
    dP22 = (uniaxial_pk1_components(lam, lt + step, *params)[1]
            - uniaxial_pk1_components(lam, lt - step, *params)[1]) / (2.0 * step)
    _, dP = f32_error_bound(np.diag([lam, lt, lt]), *params)
    return abs(dP22) * (1e-15 + 4.0 * np.finfo(float).eps * lt) + 2.0 * dP[1, 1] * U64 / U32


def test_host_compressible_solution_is_traction_free_and_reduces():
    params = MATERIALS["yeoh"]
    lams = np.concatenate([[0.5, 0.8], LAMBDAS])  # compression brackets downward from lam^-1/2
    P11, lt = uniaxial_nominal_stress_compressible(lams, *params)
    _, P22 = uniaxial_pk1_components(lams, lt, *params)
    for k, lam in enumerate(lams):
        # P22(lam, lt) = 0 at the solved lateral stretch.
        assert abs(P22[k]) <= _lateral_residual_bound(lam, lt[k], params), (lam, P22[k])
    # Reduced form at P22 = 0: P11 = 2 W1 J^-2/3 (lam^2 - lt^2) / lam. The two forms differ
    # by (lt/lam) P22 + rounding, i.e. by <= 1e-9 relative here.
    J = lams * lt**2
    a = J ** (-2.0 / 3.0) * (lams**2 + 2 * lt**2) - 3.0
    W1 = C10 + 2 * C20 * a + 3 * C30 * a**2
    reduced = 2.0 * W1 * J ** (-2.0 / 3.0) * (lams**2 - lt**2) / lams
    np.testing.assert_allclose(P11, reduced, rtol=1e-9, atol=1e-9 * C10)
    assert P11[0] < 0.0 < P11[-1] and P11[2] == 0.0 and lt[2] == 1.0


def _incompressible_deviation(lam, K):
    Pc, _ = uniaxial_nominal_stress_compressible(lam, C10, C20, C30, K)
    Pi = uniaxial_nominal_stress_incompressible(lam, C10, C20, C30)
    return (Pi - Pc) / Pi


def test_uniaxial_compressible_tends_to_incompressible():
    lam = LAMBDAS[1:]  # P = 0 at lam = 1, relative deviation undefined
    # K/mu0 >= 5000: compressible P11 = incompressible closed form +- 1 %,
    # P11_inc = 2 (lam - lam^-2)(C10 + 2 C20 (I1-3) + 3 C30 (I1-3)^2), I1 = lam^2 + 2/lam.
    dev = _incompressible_deviation(lam, 5000.0 * MU0)
    assert np.all(np.abs(dev) <= 0.01), dev
    # The deviation is first order in mu0/K (J - 1 = O(P/K)): log-log slope 1 between
    # K/mu0 = 5e3 and 5e4. The O((mu0/K)^2) term shifts the slope by ~ dev(5e3) ~ 0.2 %;
    # 0.05 allows 25x that.
    d1 = _incompressible_deviation(3.0, 5.0e3 * MU0)
    d2 = _incompressible_deviation(3.0, 5.0e4 * MU0)
    slope = np.log(d1 / d2) / np.log(10.0)
    assert abs(slope - 1.0) <= 0.05, slope
    print(f"K/mu0=5000 max deviation {np.max(np.abs(dev)):.3e}; slope {slope:.4f}")


def test_uniaxial_model_facts_at_nu_049():
    # Documented model fact, K/mu0 = 49.7 at nu = 0.49: compressibility lowers the uniaxial
    # nominal stress by ~3 % at lam = 2 and ~14 % at lam = 3 relative to the incompressible form.
    d2 = float(_incompressible_deviation(2.0, K_049))
    d3 = float(_incompressible_deviation(3.0, K_049))
    print(f"nu=0.49: (P_inc - P_comp)/P_inc = {d2:.4f} at lam=2, {d3:.4f} at lam=3")
    assert 0.01 <= d2 <= 0.06, d2
    assert 0.08 <= d3 <= 0.20, d3
    # Paper sanity: incompressible P11(lam=2) = 2 (2 - 1/4)(C10 + 2 C20 2 + 3 C30 4) ~ 67 kPa.
    P2 = float(uniaxial_nominal_stress_incompressible(2.0, C10, C20, C30))
    assert abs(P2 - 67.0e3) <= 0.02 * 67.0e3, P2


def test_material_constants():
    # K = 2 mu0 (1 + nu) / (3 (1 - 2 nu)), E = 2 mu0 (1 + nu) = 3 K (1 - 2 nu).
    E = youngs_modulus(C10, NU)
    assert E == pytest.approx(2.0 * MU0 * (1.0 + NU), rel=1e-15)
    assert E == pytest.approx(3.0 * K_049 * (1.0 - 2.0 * NU), rel=1e-12)
    assert K_049 == pytest.approx(2.0 * MU0 * 1.49 / (3.0 * 0.02), rel=1e-12)
    with pytest.raises(ValueError, match="poisson_ratio"):
        bulk_modulus(C10, 0.5)


# ---------------------------------------------------------------------------
# 4. rest state, pure dilation, frame indifference, inversion
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(MATERIALS))
def test_rest_state_and_pure_dilation(name):
    params = MATERIALS[name]
    p32 = f32_params(*params)
    scales = np.array([1.0, 0.8, 0.95, 1.1, 1.3])
    F32 = (scales[:, None, None] * np.eye(3)).astype(np.float32)
    W, P = warp_energy_pk1(F32, params)
    # W(I) = 0 and P(I) = 0; exact in float32 (J = 1, I1 = 3, 3 fl(1/3) rounds to 1).
    assert W[0] == 0.0
    assert np.all(P[0] == 0.0)
    for k in range(1, len(scales)):
        s = float(F32[k, 0, 0])
        dW, dP = f32_error_bound(F32[k].astype(np.float64), *p32)
        # Split form: I1b = 3 under F = s I, so W = K/2 (s^3 - 1)^2 and P = K (s^3 - 1) s^2 I.
        assert abs(W[k] - 0.5 * p32[3] * (s**3 - 1.0) ** 2) <= dW, (s, W[k])
        assert np.all(np.abs(P[k] - p32[3] * (s**3 - 1.0) * s**2 * np.eye(3)) <= dP), s


@pytest.mark.parametrize("name", list(MATERIALS))
def test_frame_indifference(name):
    params = MATERIALS[name]
    p32 = f32_params(*params)
    F32 = random_deformation_gradients(seed=3, n=64)
    R = random_rotations(seed=4, n=len(F32))
    F64 = F32.astype(np.float64)
    RF = R @ F64
    G32 = RF.astype(np.float32)
    W_F, P_F = warp_energy_pk1(F32, params)
    W_G, P_G = warp_energy_pk1(G32, params)
    for k in range(len(F32)):
        G64 = G32[k].astype(np.float64)
        dW_F, dP_F = f32_error_bound(F64[k], *p32)
        dW_G, dP_G = f32_error_bound(G64, *p32)
        # Input rounding RF -> fl(RF) changes the exact W and P; measured in float64.
        dW_in = abs(energy_np(G64, *p32) - energy_np(RF[k], *p32))
        dP_in = np.linalg.norm(pk1_np(G64, *p32) - pk1_np(RF[k], *p32))
        # W(R F) = W(F)
        assert abs(W_G[k] - W_F[k]) <= dW_F + dW_G + dW_in, k
        # P(R F) = R P(F)   (||R X||_F = ||X||_F, so the bounds carry over unchanged)
        err = np.linalg.norm(P_G[k] - R[k] @ P_F[k])
        assert err <= np.linalg.norm(dP_F) + np.linalg.norm(dP_G) + dP_in, k


@pytest.mark.parametrize("name", list(MATERIALS))
def test_inverted_element_is_finite_and_consistent(name):
    params = MATERIALS[name]
    p32 = f32_params(*params)
    F32 = np.array([np.diag([-0.9, 1.0, 1.1]), np.diag([1.0, 1.0, 0.0]),
                    np.diag([1.2, -0.5, -0.7]) @ np.diag([1.0, 1.0, -1.0])], dtype=np.float32)
    F32[0, 0, 1] = 0.2
    W, P = warp_energy_pk1(F32, params)
    G = warp_energy_grad(F32, params)
    assert np.all(np.isfinite(W)) and np.all(np.isfinite(P)) and np.all(np.isfinite(G))
    for k, F in enumerate(F32.astype(np.float64)):
        J = np.linalg.det(F)
        assert J <= J_FLOOR
        _, dP = f32_error_bound(F, *p32)
        # Clamp active (J <= J_FLOOR): P = 2 J_FLOOR^-2/3 W1 F + K (J - 1) cof(F) = dW/dF.
        assert np.linalg.norm(P[k] - G[k]) <= 2.0 * np.linalg.norm(dP), k
        cof = J * np.linalg.inv(F).T if abs(J) > 0 else np.diag([0.0, 0.0, 1.0])
        a = J_FLOOR ** (-2.0 / 3.0) * np.sum(F * F) - 3.0
        W1 = p32[0] + 2 * p32[1] * a + 3 * p32[2] * a**2
        expected = 2.0 * J_FLOOR ** (-2.0 / 3.0) * W1 * F + p32[3] * (J - 1.0) * cof
        assert np.linalg.norm(P[k] - expected) <= np.linalg.norm(dP), k


def test_det_grad_is_cofactor():
    # det_grad(F) = J F^-T for invertible F, checked through the pressure term of yeoh_pk1:
    # with C10 = C20 = C30 = 0, P = K (J - 1) cof(F).
    F32 = random_deformation_gradients(seed=5, n=32)
    K = 1.0e3
    _, P = warp_energy_pk1(F32, (0.0, 0.0, 0.0, K))
    for k, F in enumerate(F32.astype(np.float64)):
        J = np.linalg.det(F)
        expected = K * (J - 1.0) * J * np.linalg.inv(F).T
        _, dP = f32_error_bound(F, 0.0, 0.0, 0.0, K)
        assert np.all(np.abs(P[k] - expected) <= dP), k
