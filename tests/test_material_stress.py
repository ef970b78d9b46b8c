"""Host (numpy) Yeoh stress used by the exports: PK1 is the energy's gradient, Cauchy and
von Mises follow from it, and the uniaxial closed form of warpfinger.fem.material agrees."""

import numpy as np
import pytest

from warpfinger.fem.material import (
    bulk_modulus,
    principal_stretches,
    uniaxial_pk1_components,
    von_mises,
    yeoh_cauchy,
    yeoh_energy_density,
    yeoh_pk1,
)

C10, C20, C30 = 1.58e4, 4.8e2, 1.13e2  # [Pa], the paper's Ecoflex 00-50
K = bulk_modulus(C10, 0.49)  # [Pa]
MAT = (C10, C20, C30, K)


def random_gradients(n=64, spread=0.3, seed=1):
    """Stack of F = I + spread * noise with det F > 0.2."""
    rng = np.random.default_rng(seed)
    F = np.eye(3) + spread * rng.standard_normal((n, 3, 3))
    return F[np.linalg.det(F) > 0.2]


def test_pk1_is_the_gradient_of_the_energy():
    # Central differences: error <= h^2/6 |W'''| + 2 eps |W| / h; with h = 1e-6 and the
    # moduli ~ K ~ 1.6e6 Pa both terms are below 1e-2 Pa, against stresses of 1e4-1e6 Pa.
    F = random_gradients()
    P = yeoh_pk1(F, *MAT)
    h = 1e-6
    fd = np.zeros_like(F)
    for i in range(3):
        for j in range(3):
            dF = np.zeros((3, 3))
            dF[i, j] = h
            fd[:, i, j] = (yeoh_energy_density(F + dF, *MAT)
                           - yeoh_energy_density(F - dF, *MAT)) / (2 * h)
    np.testing.assert_allclose(P, fd, atol=0.05 + 1e-7 * np.abs(P).max())


def test_cauchy_is_pk1_pushed_forward_and_symmetric():
    F = random_gradients()
    J = np.linalg.det(F)[:, None, None]
    sigma = yeoh_cauchy(F, *MAT)
    np.testing.assert_allclose(sigma, yeoh_pk1(F, *MAT) @ np.swapaxes(F, 1, 2) / J,
                               rtol=1e-10, atol=1e-8 * np.abs(sigma).max())
    np.testing.assert_allclose(sigma, np.swapaxes(sigma, 1, 2), atol=1e-9 * np.abs(sigma).max())


def test_uniaxial_pk1_matches_the_closed_form():
    lam, lt = np.array([0.8, 1.0, 1.3, 2.0]), np.array([1.1, 1.0, 0.88, 0.72])
    F = np.zeros((4, 3, 3))
    F[:, 0, 0], F[:, 1, 1], F[:, 2, 2] = lam, lt, lt
    P = yeoh_pk1(F, *MAT)
    P11, P22 = uniaxial_pk1_components(lam, lt, *MAT)
    np.testing.assert_allclose(P[:, 0, 0], P11, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(P[:, 1, 1], P22, rtol=1e-12, atol=1e-9)


def test_von_mises_is_zero_for_pressure_and_rotation_free_of_it():
    # Pure dilation F = s I: B = s^2 I is isotropic, dev(B) = 0, so sigma is hydrostatic.
    for s in (0.9, 1.0, 1.2):
        assert von_mises(yeoh_cauchy(s * np.eye(3), *MAT)) == pytest.approx(0.0, abs=1e-8)
    # Frame indifference: sigma(R F) = R sigma(F) R^T leaves sigma_vM and the stretches alone.
    F = random_gradients(8)
    theta = 0.7
    R = np.array([[np.cos(theta), -np.sin(theta), 0], [np.sin(theta), np.cos(theta), 0],
                  [0, 0, 1]])
    vm = von_mises(yeoh_cauchy(F, *MAT))
    np.testing.assert_allclose(von_mises(yeoh_cauchy(R @ F, *MAT)), vm, rtol=1e-10)
    np.testing.assert_allclose(principal_stretches(R @ F), principal_stretches(F), rtol=1e-12)


def test_von_mises_of_uniaxial_stress():
    # sigma = diag(s, 0, 0) has sigma_vM = |s|; simple shear tau has sqrt(3) |tau|.
    assert von_mises(np.diag([5.0, 0.0, 0.0])) == pytest.approx(5.0)
    shear = np.zeros((3, 3))
    shear[0, 1] = shear[1, 0] = 2.0
    assert von_mises(shear) == pytest.approx(2.0 * np.sqrt(3.0))


def test_principal_stretches_are_sorted_singular_values():
    F = np.diag([0.9, 1.4, 1.1])
    np.testing.assert_allclose(principal_stretches(F), [1.4, 1.1, 0.9])
    lam = principal_stretches(random_gradients())
    assert np.all(np.diff(lam, axis=1) <= 0)
