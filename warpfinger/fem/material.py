"""Host-side (numpy, float64) reference formulas for the compressible Yeoh material.

The device implementation lives in ``warpfinger.kernels.material``; this module
gives the material constants and the closed-form uniaxial responses that tests
and validation tools compare it against. Energy (split form, all moduli [Pa]):

    W(F) = C10 a + C20 a^2 + C30 a^3 + (K/2) (J - 1)^2,
    a = I1b - 3,  I1b = J^(-2/3) tr(F^T F),  J = det F.
"""

import numpy as np
from scipy.optimize import brentq


def _check_poisson_ratio(poisson_ratio: float) -> None:
    if not -1.0 < poisson_ratio < 0.5:
        raise ValueError(
            f"poisson_ratio = {poisson_ratio!r}: must satisfy -1 < poisson_ratio < 0.5"
        )


def bulk_modulus(c10: float, poisson_ratio: float) -> float:
    """Bulk modulus K consistent with the small-strain limit of the Yeoh model.

    Linearising at F = I gives the shear modulus mu0 = 2 C10, and
    U''(1) = K for U = (K/2)(J - 1)^2, so isotropic linear elasticity gives
    K = 2 mu0 (1 + nu) / (3 (1 - 2 nu)).

    Args:
        c10: Yeoh coefficient C10 [Pa].
        poisson_ratio: Small-strain Poisson ratio nu [-], -1 < nu < 0.5.

    Returns:
        K [Pa].

    Raises:
        ValueError: If ``poisson_ratio`` is outside (-1, 0.5).
    """
    _check_poisson_ratio(poisson_ratio)
    mu0 = 2.0 * c10
    return 2.0 * mu0 * (1.0 + poisson_ratio) / (3.0 * (1.0 - 2.0 * poisson_ratio))


def youngs_modulus(c10: float, poisson_ratio: float) -> float:
    """Small-strain Young's modulus E = 2 mu0 (1 + nu), with mu0 = 2 C10.

    Args:
        c10: Yeoh coefficient C10 [Pa].
        poisson_ratio: Small-strain Poisson ratio nu [-], -1 < nu < 0.5.

    Returns:
        E [Pa].

    Raises:
        ValueError: If ``poisson_ratio`` is outside (-1, 0.5).
    """
    _check_poisson_ratio(poisson_ratio)
    return 2.0 * (2.0 * c10) * (1.0 + poisson_ratio)


def uniaxial_nominal_stress_incompressible(lam, c10: float, c20: float, c30: float):
    """Nominal (first Piola-Kirchhoff) uniaxial stress of incompressible Yeoh.

    With F = diag(lam, lam^-1/2, lam^-1/2), J = 1, I1 = lam^2 + 2/lam and the
    lateral traction-free condition fixing the pressure,

        P11 = 2 (lam - lam^-2) (C10 + 2 C20 (I1 - 3) + 3 C30 (I1 - 3)^2).

    Args:
        lam: Axial stretch [-], scalar or array.
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].

    Returns:
        P11 [Pa] (force per reference area), same shape as ``lam``.
    """
    lam = np.asarray(lam, dtype=np.float64)
    a = lam**2 + 2.0 / lam - 3.0
    return 2.0 * (lam - lam**-2) * (c10 + 2.0 * c20 * a + 3.0 * c30 * a**2)


def uniaxial_pk1_components(lam, lt, c10: float, c20: float, c30: float, K: float):
    """Closed-form P11 and P22 = P33 of the split Yeoh energy at F = diag(lam, lt, lt).

    With J = lam lt^2, I1 = lam^2 + 2 lt^2, a = J^(-2/3) I1 - 3,
    W1 = dW_dev/dI1b = C10 + 2 C20 a + 3 C30 a^2, cof(F) = diag(lt^2, lam lt, lam lt)
    and P = 2 W1 J^(-2/3) (F - (I1/3) F^-T) + K (J - 1) cof(F):

        P11 = (4/3) W1 J^(-2/3) (lam^2 - lt^2) / lam + K (J - 1) lt^2
        P22 = (2/3) W1 J^(-2/3) (lt^2 - lam^2) / lt  + K (J - 1) lam lt

    using lam - I1/(3 lam) = 2 (lam^2 - lt^2) / (3 lam) and
    lt - I1/(3 lt) = (lt^2 - lam^2) / (3 lt).

    Args:
        lam: Axial stretch [-], scalar or array.
        lt: Lateral stretch [-], broadcastable with ``lam``.
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].
        K: Bulk modulus [Pa].

    Returns:
        Tuple (P11, P22) [Pa] (nominal stresses).
    """
    lam = np.asarray(lam, dtype=np.float64)
    lt = np.asarray(lt, dtype=np.float64)
    J = lam * lt**2
    Jm = J ** (-2.0 / 3.0)
    a = Jm * (lam**2 + 2.0 * lt**2) - 3.0
    W1 = c10 + 2.0 * c20 * a + 3.0 * c30 * a**2
    p = K * (J - 1.0)
    P11 = (4.0 / 3.0) * W1 * Jm * (lam**2 - lt**2) / lam + p * lt**2
    P22 = (2.0 / 3.0) * W1 * Jm * (lt**2 - lam**2) / lt + p * lam * lt
    return P11, P22


def _lateral_stretch(lam: float, c10: float, c20: float, c30: float, K: float) -> float:
    """Root lt of P22(lam, lt) = 0, bracketed outward from the isochoric lam^-1/2."""

    def p22(lt: float) -> float:
        return float(uniaxial_pk1_components(lam, lt, c10, c20, c30, K)[1])

    lt0 = lam**-0.5
    f0 = p22(lt0)
    if f0 == 0.0:
        return lt0
    # P22 -> -inf as lt -> 0 and -> +inf as lt -> inf; at lt0 (J = 1) it has the
    # sign of lam^-1 - lam, so the root lies above lt0 in tension, below in compression.
    lo, hi = lt0, lt0
    for _ in range(200):
        if f0 < 0.0:
            hi *= 1.25
            if p22(hi) > 0.0:
                break
        else:
            lo /= 1.25
            if p22(lo) < 0.0:
                break
    else:
        raise RuntimeError(f"no lateral-stretch bracket found for lam = {lam!r}")
    if f0 < 0.0:
        lo = hi / 1.25
    else:
        hi = lo * 1.25
    return brentq(p22, lo, hi, xtol=1e-15, rtol=4.0 * np.finfo(float).eps, maxiter=200)


def uniaxial_nominal_stress_compressible(
    lam, c10: float, c20: float, c30: float, K: float
):
    """Nominal uniaxial stress of compressible (split-form) Yeoh, laterally free.

    Solves P22(lam, lt) = 0 for the lateral stretch lt (``scipy.optimize.brentq``)
    with P11, P22 from ``uniaxial_pk1_components`` at F = diag(lam, lt, lt).
    Eliminating K (J - 1) with P22 = 0 gives the reduced form

        P11 = 2 W1 J^(-2/3) (lam^2 - lt^2) / lam,   J = lam lt^2,

    which tends to ``uniaxial_nominal_stress_incompressible`` as K/mu0 -> inf
    (then lt^2 -> 1/lam, J -> 1); the deviation is O(mu0/K).

    Args:
        lam: Axial stretch [-] (> 0), scalar or 1-D array.
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].
        K: Bulk modulus [Pa].

    Returns:
        Tuple (P11 [Pa], lt [-]), scalars or arrays of the shape of ``lam``.

    Raises:
        ValueError: If any stretch is not positive.
    """
    lam_arr = np.asarray(lam, dtype=np.float64)
    if np.any(lam_arr <= 0.0):
        raise ValueError(f"lam = {lam!r}: stretches must be > 0")
    lt = np.array([_lateral_stretch(float(x), c10, c20, c30, K) for x in lam_arr.ravel()])
    lt = lt.reshape(lam_arr.shape)
    P11, _ = uniaxial_pk1_components(lam_arr, lt, c10, c20, c30, K)
    if lam_arr.ndim == 0:
        return float(P11), float(lt)
    return P11, lt


# --- Stress of a deformation gradient, vectorised over (..., 3, 3) ------------------------
# Post-processing (ParaView export, summaries) evaluates these on every element of every
# frame, so they take stacks of F; they are the float64 twins of warpfinger.kernels.material.


def _yeoh_w1(F: np.ndarray, c10: float, c20: float, c30: float):
    """(J, I1, W1 = dW_dev/dI1b, J^(-2/3)) for a stack of F; NaN where J <= 0."""
    J = np.linalg.det(F)
    with np.errstate(invalid="ignore", divide="ignore"):
        Jm = np.where(J > 0.0, np.abs(J) ** (-2.0 / 3.0), np.nan)
    I1 = np.einsum("...ij,...ij->...", F, F)
    a = Jm * I1 - 3.0
    return J, I1, c10 + a * (2.0 * c20 + 3.0 * c30 * a), Jm


def yeoh_energy_density(F, c10: float, c20: float, c30: float, K: float):
    """Split Yeoh energy density W(F) = sum_i C_i0 (I1b - 3)^i + (K/2)(J - 1)^2.

    Args:
        F: Deformation gradients [-], shape (..., 3, 3).
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].
        K: Bulk modulus [Pa].

    Returns:
        W [Pa] (J/m^3 of reference volume), shape (...); NaN where det F <= 0.
    """
    F = np.asarray(F, dtype=np.float64)
    J, I1, _, Jm = _yeoh_w1(F, c10, c20, c30)
    a = Jm * I1 - 3.0
    return a * (c10 + a * (c20 + a * c30)) + 0.5 * K * (J - 1.0) ** 2


def yeoh_pk1(F, c10: float, c20: float, c30: float, K: float):
    """First Piola-Kirchhoff stress P = dW/dF of :func:`yeoh_energy_density`.

    P = 2 W1 J^(-2/3) (F - (I1/3) F^-T) + K (J - 1) J F^-T, W1 = C10 + 2 C20 a + 3 C30 a^2,
    a = J^(-2/3) I1 - 3 (the derivation is in ``warpfinger.kernels.material``).

    Args:
        F: Deformation gradients [-], shape (..., 3, 3).
        c10, c20, c30: Yeoh coefficients [Pa].
        K: Bulk modulus [Pa].

    Returns:
        P [Pa] (force per reference area), shape (..., 3, 3); NaN where det F <= 0.
    """
    F = np.asarray(F, dtype=np.float64)
    J, I1, W1, Jm = _yeoh_w1(F, c10, c20, c30)
    F_invT = np.swapaxes(np.linalg.inv(F), -1, -2)
    s = (2.0 * W1 * Jm)[..., None, None]
    return s * (F - (I1 / 3.0)[..., None, None] * F_invT) \
        + (K * (J - 1.0) * J)[..., None, None] * F_invT


def yeoh_cauchy(F, c10: float, c20: float, c30: float, K: float):
    """Cauchy (true) stress sigma = P F^T / J of the split Yeoh material.

    With B = F F^T, P_dev F^T = 2 W1 J^(-2/3) (B - (I1/3) I) and cof(F) F^T = J I, so

        sigma = 2 W1 J^(-5/3) (B - (I1/3) I) + K (J - 1) I,

    which needs no inverse: the first term is the deviator, the second the mean stress.

    Args:
        F: Deformation gradients [-], shape (..., 3, 3).
        c10, c20, c30: Yeoh coefficients [Pa].
        K: Bulk modulus [Pa].

    Returns:
        sigma [Pa] (force per current area), symmetric, shape (..., 3, 3); NaN where
        det F <= 0.
    """
    F = np.asarray(F, dtype=np.float64)
    J, I1, W1, Jm = _yeoh_w1(F, c10, c20, c30)
    B = F @ np.swapaxes(F, -1, -2)
    eye = np.eye(3)
    with np.errstate(invalid="ignore", divide="ignore"):
        s = 2.0 * W1 * Jm / J
    return s[..., None, None] * (B - (I1 / 3.0)[..., None, None] * eye) \
        + (K * (J - 1.0))[..., None, None] * eye


def von_mises(sigma):
    """Von Mises equivalent stress sqrt(3/2 s:s), s = sigma - tr(sigma)/3 I.

    Args:
        sigma: Symmetric stresses [Pa], shape (..., 3, 3).

    Returns:
        sigma_vM [Pa], shape (...); 0 for any hydrostatic stress.
    """
    sigma = np.asarray(sigma, dtype=np.float64)
    mean = np.trace(sigma, axis1=-2, axis2=-1) / 3.0
    s = sigma - mean[..., None, None] * np.eye(3)
    return np.sqrt(1.5 * np.einsum("...ij,...ij->...", s, s))


def principal_stretches(F):
    """Principal stretches, the singular values of F (square roots of eig(F^T F)).

    Args:
        F: Deformation gradients [-], shape (..., 3, 3).

    Returns:
        lambda_1 >= lambda_2 >= lambda_3 [-], shape (..., 3).
    """
    return np.linalg.svd(np.asarray(F, dtype=np.float64), compute_uv=False)
