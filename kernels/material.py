"""Compressible Yeoh hyperelasticity (split form) as Warp functions, float32.

Derivation
----------
Energy density per unit reference volume [Pa], for a deformation gradient F
(dimensionless, 3x3):

    W(F)  = W_dev(F) + U(J)
    W_dev = C10 a + C20 a^2 + C30 a^3,        a   = I1b - 3
    I1b   = J^(-2/3) I1,   I1 = tr(F^T F),     J   = det F
    U(J)  = (K/2) (J - 1)^2

C10, C20, C30 [Pa] are the Yeoh coefficients and K [Pa] the bulk modulus;
neo-Hookean is C20 = C30 = 0.

First Piola-Kirchhoff stress [Pa], P = dW/dF:

    dW_dev/dI1b = C10 + 2 C20 a + 3 C30 a^2
    dJ/dF       = cof(F) = J F^-T                (valid for any F, see det_grad)
    dI1/dF      = 2 F
    dI1b/dF     = 2 J^(-2/3) F - (2/3) I1 J^(-5/3) cof(F)
                = 2 J^(-2/3) (F - (I1/3) F^-T)
    P_dev       = dW_dev/dI1b * dI1b/dF
    P_vol       = U'(J) cof(F),   U'(J) = K (J - 1)      (the pressure term)
    P           = P_dev + P_vol

Material constants. Linearising at F = I gives the shear modulus mu0 = 2 C10
(the C20, C30 terms are of higher order in a) and U''(1) = K, so the
small-strain Poisson ratio nu is matched by

    mu0 = 2 C10,   K = 2 mu0 (1 + nu) / (3 (1 - 2 nu)).

(Host helpers: ``warpfinger.fem.material.bulk_modulus``.)

Why the split form. W_dev depends on F only through the isochoric invariant
I1b, which is invariant under F -> s F, so all volume change is carried by
U(J) alone. The volumetric term can therefore be swapped, without touching
the deviatoric response, for one evaluated from a nodal-averaged J (the
locking-free nodal scheme); ``yeoh_dev_*``, ``vol_*`` and ``det_grad`` are
exposed separately for that use, and ``yeoh_energy`` / ``yeoh_pk1`` give the
element-local total used when the nodal scheme is off.

Inverted elements. J^(-2/3) is undefined for J <= 0. Inside the deviatoric
terms J is clamped to J_FLOOR = 1e-6; where the clamp is active J^(-2/3) is a
constant, so the stress returned is still the exact gradient of the (clamped)
energy returned. The volumetric term uses the raw J and stays smooth. The
solver detects J <= 0 separately and stops the run; the clamp only keeps the
arithmetic finite until it does.
"""

import warp as wp

J_FLOOR = wp.constant(wp.float32(1.0e-6))
"""Lower bound on J used inside the deviatoric terms [-]."""

TWO_THIRDS = wp.constant(wp.float32(2.0 / 3.0))
ONE_THIRD = wp.constant(wp.float32(1.0 / 3.0))


@wp.func
def det_grad(F: wp.mat33) -> wp.mat33:
    """dJ/dF = cof(F), built from cross products of the columns of F.

    With F = [f0 f1 f2] (columns), J = f0 . (f1 x f2), so
    dJ/df0 = f1 x f2, dJ/df1 = f2 x f0, dJ/df2 = f0 x f1. This equals
    J F^-T where F is invertible but, unlike it, is defined for every F
    (including J <= 0 and singular F).

    Args:
        F: Deformation gradient [-].

    Returns:
        Cofactor matrix of F [-], whose column j is dJ/d(column j of F).
    """
    f0 = wp.vec3(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3(F[0, 2], F[1, 2], F[2, 2])
    return wp.matrix_from_cols(wp.cross(f1, f2), wp.cross(f2, f0), wp.cross(f0, f1))


@wp.func
def yeoh_dev_energy(F: wp.mat33, c10: float, c20: float, c30: float) -> float:
    """Deviatoric Yeoh energy density W_dev = sum_i C_i0 (I1b - 3)^i.

    Args:
        F: Deformation gradient [-].
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].

    Returns:
        W_dev [Pa] = [J/m^3 of reference volume]; J is clamped to J_FLOOR.
    """
    J = wp.max(wp.determinant(F), J_FLOOR)
    a = wp.pow(J, -TWO_THIRDS) * wp.ddot(F, F) - 3.0
    return a * (c10 + a * (c20 + a * c30))


@wp.func
def yeoh_dev_pk1(F: wp.mat33, c10: float, c20: float, c30: float) -> wp.mat33:
    """First Piola-Kirchhoff stress of W_dev: dW_dev/dI1b * dI1b/dF.

    dI1b/dF = 2 J^(-2/3) (F - (I1/3) F^-T) for J > J_FLOOR and
    2 J_FLOOR^(-2/3) F where the clamp is active (J^(-2/3) is then constant),
    so this is the exact gradient of ``yeoh_dev_energy`` everywhere.

    Args:
        F: Deformation gradient [-].
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].

    Returns:
        P_dev [Pa].
    """
    J = wp.determinant(F)
    Jc = wp.max(J, J_FLOOR)
    Jm = wp.pow(Jc, -TWO_THIRDS)
    I1 = wp.ddot(F, F)
    a = Jm * I1 - 3.0
    dW_dI1b = c10 + a * (2.0 * c20 + 3.0 * c30 * a)
    G = F
    if J > J_FLOOR:
        # F^-T = cof(F) / J; the cofactor route avoids a separate inverse.
        G = F - (I1 * ONE_THIRD / J) * det_grad(F)
    return (2.0 * Jm * dW_dI1b) * G


@wp.func
def vol_energy(J: float, K: float) -> float:
    """Volumetric energy density U(J) = (K/2) (J - 1)^2.

    Args:
        J: Volume ratio det F [-] (element-local or nodal-averaged).
        K: Bulk modulus [Pa].

    Returns:
        U [Pa].
    """
    d = J - 1.0
    return 0.5 * K * d * d


@wp.func
def vol_pressure(J: float, K: float) -> float:
    """U'(J) = K (J - 1), the (negative of the) hydrostatic pressure [Pa].

    Args:
        J: Volume ratio det F [-].
        K: Bulk modulus [Pa].

    Returns:
        dU/dJ [Pa]; positive in dilation.
    """
    return K * (J - 1.0)


@wp.func
def yeoh_energy(F: wp.mat33, c10: float, c20: float, c30: float, K: float) -> float:
    """Element-local total energy density W = W_dev(F) + U(det F).

    Args:
        F: Deformation gradient [-].
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].
        K: Bulk modulus [Pa].

    Returns:
        W [Pa].
    """
    return yeoh_dev_energy(F, c10, c20, c30) + vol_energy(wp.determinant(F), K)


@wp.func
def yeoh_pk1(F: wp.mat33, c10: float, c20: float, c30: float, K: float) -> wp.mat33:
    """Element-local total first Piola-Kirchhoff stress P = P_dev + U'(J) cof(F).

    Args:
        F: Deformation gradient [-].
        c10: Yeoh coefficient C10 [Pa].
        c20: Yeoh coefficient C20 [Pa].
        c30: Yeoh coefficient C30 [Pa].
        K: Bulk modulus [Pa].

    Returns:
        P [Pa], the gradient dW/dF of ``yeoh_energy``.
    """
    p = vol_pressure(wp.determinant(F), K)
    return yeoh_dev_pk1(F, c10, c20, c30) + p * det_grad(F)


# Test helpers: evaluate the functions above over arrays of F.


@wp.kernel
def eval_energy_kernel(
    F: wp.array(dtype=wp.mat33),
    c10: float,
    c20: float,
    c30: float,
    K: float,
    W_out: wp.array(dtype=float),
):
    """W_out[i] = yeoh_energy(F[i]) [Pa]; differentiable w.r.t. F for wp.Tape."""
    i = wp.tid()
    W_out[i] = yeoh_energy(F[i], c10, c20, c30, K)


@wp.kernel
def eval_energy_pk1_kernel(
    F: wp.array(dtype=wp.mat33),
    c10: float,
    c20: float,
    c30: float,
    K: float,
    W_out: wp.array(dtype=float),
    P_out: wp.array(dtype=wp.mat33),
):
    """W_out[i] = yeoh_energy(F[i]) [Pa], P_out[i] = yeoh_pk1(F[i]) [Pa]."""
    i = wp.tid()
    W_out[i] = yeoh_energy(F[i], c10, c20, c30, K)
    P_out[i] = yeoh_pk1(F[i], c10, c20, c30, K)
