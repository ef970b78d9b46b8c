"""The explicit solver on quadratic (10-node, P2) tets (kernels/fem_p2.py, solvers/elastic.py,
solvers/explicit.py) against a float64 reference of the discrete energy and closed forms.

The discrete energy (the one the host Newton terms use): with F_eq = sum_a x_a G_eqa^T at the
four points of the degree-2 rule (G = ``model.qp_gradients_np``, w = ``model.qp_weights_np``),

    E = sum_e sum_q w_eq W_dev(F_eq)                                     (deviatoric)
      + sum_c V_c K/2 (v_c / V_c - 1)^2,  v_c = sum_{e, q} w_eq L_c(xi_q) J_eq   (corners)
      + sum_f (p / 3) sum_q w_q x . (x_u x x_v)                          (curved faces)

``p2_reference`` evaluates it and its analytic gradient in float64, independently of the
kernels; the reference gradient is checked against central differences of the reference
energy, and the device forces against minus the reference gradient.

Tolerances use u = 2^-24 (float32 unit roundoff) times a count of roundings (Higham,
Accuracy and Stability of Numerical Algorithms, ch. 3); each assertion states its reasoning.
"""

import math

import numpy as np
import pytest
import warp as wp
from warpfinger.kernels import fem_p2

from warpfinger.fem.elements.p2 import TRIANGLE_RULE_DEGREE_4, TetP2, triangle6_shape
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.elastic import ElasticForces
from warpfinger.fem.solvers.explicit import (SimulationError, SolverExplicit, p2_element_dt,
                                            rest_omega_max)
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene

wp.init()
U32 = 2.0**-24  # float32 unit roundoff
NO_GRAVITY = "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"
FINGER = ["mesh.max_size_mm=6", "mesh.min_layers=1", "mesh.order=2"]
CANTILEVER = ["mesh.max_size_mm=5", "mesh.min_layers=2", "mesh.order=2"]

_CACHE: dict = {}


def setup(name, overrides):
    """(scene, mesh, model, solver) of a built-in scene, built once per test session."""
    key = (name, tuple(overrides))
    if key not in _CACHE:
        scene = load_scene(name, list(overrides))
        mesh = build_mesh(scene)
        model = build_model(scene, mesh)
        _CACHE[key] = (scene, mesh, model, SolverExplicit(model, scene.solver))
    return _CACHE[key]


# --- float64 reference -------------------------------------------------------------------


def bary_at_rule():
    """L_c(xi_q) (4 points, 4 corners) of the degree-2 rule: L_0 = 1 - sum xi, L_i = xi_i."""
    xi, _ = TetP2.quadrature(2)
    return np.column_stack([1.0 - xi.sum(axis=1), xi])


def p2_reference(model, x, pressure=0.0):
    """(energy [J] as a dict of the three parts, gradient dE/dx [N], (N, 3)) in float64.

    Formulas of the module docstring; V_c = sum_{e owns c} V_e / 4 from the float64 corner
    volumes. The gradient: sum_q w_eq P_eq G_eqa with P = P_dev + p_eq cof(F_eq),
    p_eq = sum_c L_c(xi_q) K (v_c / V_c - 1); on face node a, the follower load
    p sum_q w_q N_a (x_u x x_v) (the energy's gradient over a closed cavity).
    """
    tets = np.asarray(model.mesh.tets, dtype=np.int64)
    G, W = model.qp_gradients_np, model.qp_weights_np
    c10, c20, c30, K = model.c10, model.c20, model.c30, model.bulk
    F = np.einsum("eai,eqaj->eqij", x[tets], G)
    J = np.linalg.det(F)
    I1 = np.sum(F * F, axis=(2, 3))
    Jm = J ** (-2.0 / 3.0)
    a = Jm * I1 - 3.0
    Finv_T = np.swapaxes(np.linalg.inv(F), 2, 3)
    cof = J[..., None, None] * Finv_T
    dW = c10 + 2 * c20 * a + 3 * c30 * a**2
    P = (2 * Jm * dW)[..., None, None] * (F - (I1 / 3)[..., None, None] * Finv_T)
    e_dev = float(np.sum(W * (c10 * a + c20 * a**2 + c30 * a**3)))
    L = bary_at_rule()
    n = len(x)
    corners = tets[:, :4]
    v = np.bincount(corners.ravel(), weights=np.einsum("eq,qc,eq->ec", W, L, J).ravel(),
                    minlength=n)
    V = np.bincount(corners.ravel(), weights=np.repeat(model.tet_rest_volume_np / 4, 4),
                    minlength=n)
    c = V > 0
    Jc = np.ones(n)
    Jc[c] = v[c] / V[c]
    e_vol = float(np.sum(V[c] * 0.5 * K * (Jc[c] - 1.0) ** 2))
    p_eq = np.einsum("qc,ec->eq", L, K * (Jc[corners] - 1.0))
    P = P + p_eq[..., None, None] * cof
    g_e = np.einsum("eq,eqij,eqaj->eai", W, P, G)
    grad = np.zeros((n, 3))
    np.add.at(grad, tets.ravel(), g_e.reshape(-1, 3))
    e_p = 0.0
    if pressure and model.pressure_faces6 is not None:
        faces = model.pressure_faces6.numpy().astype(np.int64)
        uv, w = TRIANGLE_RULE_DEGREE_4
        N, Nu, Nv = triangle6_shape(uv)
        xf = x[faces]
        xq = np.einsum("qa,fai->fqi", N, xf)
        xu = np.einsum("qa,fai->fqi", Nu, xf)
        xv = np.einsum("qa,fai->fqi", Nv, xf)
        nq = np.cross(xu, xv)
        e_p = float(pressure / 3 * np.einsum("q,fqi,fqi->", w, xq, nq))
        g_f = pressure * np.einsum("q,qa,fqi->fai", w, N, nq)
        np.add.at(grad, faces.ravel(), g_f.reshape(-1, 3))
    return {"dev": e_dev, "vol": e_vol, "pressure": e_p}, grad


def jiggled(model, amplitude, seed):
    """Rest positions plus a random displacement of ``amplitude`` [m] per component."""
    rng = np.random.default_rng(seed)
    return model.rest_positions_np + amplitude * rng.standard_normal((model.node_count, 3))


def device_forces(model, forces, x, pressure=None, elastic=True):
    """particle_f [N] of one force pass of ``forces`` at positions x, float64 host copy."""
    state = model.state()
    state.set_positions(x)
    control = None
    if pressure is not None:
        control = model.control()
        control.set_pressure(pressure)
    forces.zero_scratch(state, elastic)
    forces.launches(state, control, elastic)
    return state.forces(), state


# --- forces against the reference energy ----------------------------------------------------


def test_reference_gradient_matches_central_differences():
    _, _, model, _ = setup("pneunet", FINGER)
    # 0.03 mm on edges of 2-4 mm (midpoints 1-2 mm apart): J from 0.75 to 1.3 at the points.
    x = jiggled(model, 0.03e-3, 1)
    p = 2000.0
    _, g = p2_reference(model, x, p)
    rng = np.random.default_rng(2)
    for _ in range(3):
        d = rng.standard_normal(x.shape)
        d /= np.linalg.norm(d)
        h = 1e-7
        Ep = sum(p2_reference(model, x + h * d, p)[0].values())
        Em = sum(p2_reference(model, x - h * d, p)[0].values())
        # Reference: dE/dh = g . d. Truncation h^2 |d3E| / 6 and rounding 1e-16 E / h
        # (E ~ 1e-3 J: 1e-12 N) are both far below 1e-6 of |g . d| ~ 1e-2 N.
        assert (Ep - Em) / (2 * h) == pytest.approx(float(np.sum(g * d)), rel=1e-6)


def test_device_forces_are_minus_the_reference_gradient():
    _, _, model, solver = setup("pneunet", FINGER)
    x = jiggled(model, 0.03e-3, 1)
    p = 2000.0
    f, state = device_forces(model, solver.forces, x, p)
    solver.check(state, 0, 0.0)
    energy, g = p2_reference(model, x, p)
    # Reference: f = -dE/dx. Float32 error budget: F_eq from nine products e_a G_a^T whose
    # entries reach |e_a| |G_a| <= 3 (|G_a| <= 3 / h), about 10 roundings each, so
    # |dF| <= 30 u; the stress error (K + 4/3 mu) |dF| is 30 u K against stresses of order
    # K |J - 1| ~ 0.05 K: relative 600 u = 4e-5 of the largest force, plus the summation of
    # up to ~30 element contributions per node: 1000 u = 6e-5.
    scale = np.max(np.abs(g))
    assert scale > 1e-2  # real forces [N]
    assert np.max(np.abs(f + g)) <= 1000 * U32 * scale
    # Pressure alone (elastic=False): the curved-face kernel against its own reference term.
    fp, _ = device_forces(model, solver.forces, x, p, elastic=False)
    _, g0 = p2_reference(model, x, 0.0)
    gp = g - g0
    # 36 terms per face of magnitude ~ p |x| |x_u| w (|x| ~ 0.1 m against faces of ~5 mm:
    # a 20-fold cancellation): 36 * 20 u relative, 4e-5 (measured 100 u).
    assert np.max(np.abs(fp + gp)) <= 36 * 20 * U32 * np.max(np.abs(gp))
    # Energies: the device's elastic energy against the reference's dev + vol parts. The
    # deviatoric density is formed from a = I1b - 3 ~ 1e-3 here, whose float32 value is
    # exact to about 10 u |I1b| / a = 3e4 u: relative 2e-3 (the forces do not difference it).
    e = solver.energies(state)["elastic"]
    assert e == pytest.approx(energy["dev"] + energy["vol"], rel=3e4 * U32)


# --- patch test ------------------------------------------------------------------------------


@wp.kernel
def qp_F_kernel(x: wp.array(dtype=wp.vec3), x_lo: wp.array(dtype=wp.vec3),
                tets: wp.array2d(dtype=wp.int32), grads: wp.array(dtype=wp.vec3),
                out: wp.array(dtype=wp.mat33)):
    """out[4 e + q] = F_eq of ``fem_p2.qp_F`` (the kernels' deformation gradient)."""
    t = wp.tid()
    out[t] = fem_p2.qp_F(x, x_lo, tets, grads, t // 4, t % 4)


def test_affine_patch_test():
    _, mesh, model, solver = setup("cantilever", CANTILEVER)
    rng = np.random.default_rng(3)
    A = np.eye(3) + 0.05 * rng.standard_normal((3, 3))
    x = model.rest_positions_np @ A.T + np.array([0.01, -0.02, 0.03])
    f, state = device_forces(model, solver.forces, x)
    out = wp.zeros(model.tet_count * 4, dtype=wp.mat33)
    wp.launch(qp_F_kernel, dim=model.tet_count * 4,
              inputs=[state.particle_q, state.particle_q_lo, model.tet_indices,
                      model.qp_gradients], outputs=[out])
    F = out.numpy().astype(np.float64).reshape(model.tet_count, 4, 3, 3)
    tets = np.asarray(mesh.tets, dtype=np.int64)
    G = model.qp_gradients_np
    e = x[tets] - x[tets[:, :1]]
    # Reference: F = A exactly at every point (the P2 basis reproduces linear fields).
    # Rounding: F = sum_a e_a G_a^T over 9 nodes, each product and sum rounded (10 u) with
    # the float32 G (one more u): |dF_ij| <= 11 u sum_a |e_a| |G_a| per point.
    bound = 11 * U32 * np.einsum("eai,eqaj->eqij", np.abs(e), np.abs(G))
    assert np.all(np.abs(F - A) <= bound + 1e-12)
    # Reference: uniform F gives uniform P, so each interior node's force
    # -P sum_{e, q} w_eq G_eqa = -P int grad N_a = 0 (the rule integrates the linear
    # grad N_a exactly); the nodal J is det A at every corner, so the pressure is uniform
    # too. Rounding: the stress error (K + 4/3 mu) |dF| per point (the bound above) times
    # w_eq |G_eqa|, summed over the node's elements and points, plus 10 u of the gross sum.
    surface = np.unique(mesh.surface_faces)
    interior = np.setdiff1d(np.arange(model.node_count), surface)
    assert len(interior) > 20
    Pmag = 2 * model.c10 * 0.3 + model.bulk * abs(np.linalg.det(A) - 1) + 1.0
    dP = (model.bulk + 8 / 3 * model.c10) * np.max(bound, axis=(2, 3))  # (E, 4)
    absG = np.linalg.norm(G, axis=3)  # (E, 4, 10)
    per = np.einsum("eq,eq,eqa->ea", model.qp_weights_np, dP + 10 * U32 * Pmag, absG)
    tol = np.bincount(tets.ravel(), weights=per.ravel(), minlength=model.node_count)
    gross = np.bincount(tets.ravel(), weights=np.einsum("eq,eqa->ea", model.qp_weights_np,
                                                        absG).ravel() * Pmag,
                        minlength=model.node_count)
    fi = np.linalg.norm(f[interior], axis=1)
    assert np.all(fi <= 3 * tol[interior])
    assert np.max(fi / gross[interior]) < 1e-4  # the bound is about 1e-5 of the gross force


# --- pressure, mass ---------------------------------------------------------------------------


def curved_face_integrals(x, faces):
    """Per 6-node face, in float64: area vector int (x_u x x_v) du dv (F, 3) and the
    consistent nodal tractions int N_a (x_u x x_v) (F, 6, 3) (degree-4 rule, exact)."""
    uv, w = TRIANGLE_RULE_DEGREE_4
    N, Nu, Nv = triangle6_shape(uv)
    xf = x[faces]
    n = np.cross(np.einsum("qa,fai->fqi", Nu, xf), np.einsum("qa,fai->fqi", Nv, xf))
    return np.einsum("q,fqi->fi", w, n), np.einsum("q,qa,fqi->fai", w, N, n)


def cavity_volume(x, faces):
    """Enclosed volume [m^3] of the curved cavity, -(1/3) sum_f int x . (x_u x x_v) du dv."""
    uv, w = TRIANGLE_RULE_DEGREE_4
    N, Nu, Nv = triangle6_shape(uv)
    xf = x[faces]
    n = np.cross(np.einsum("qa,fai->fqi", Nu, xf), np.einsum("qa,fai->fqi", Nv, xf))
    return -float(np.einsum("q,fqi,fqi->", w, np.einsum("qa,fai->fqi", N, xf), n)) / 3.0


def test_closed_cavity_pressure_forces():
    _, _, model, solver = setup("pneunet", FINGER)
    x = jiggled(model, 0.03e-3, 5)   # curved faces: midpoints off their chords
    p = 2000.0
    fp, _ = device_forces(model, solver.forces, x, p, elastic=False)
    faces = model.pressure_faces6.numpy().astype(np.int64)
    area, traction = curved_face_integrals(x, faces)
    gross = p * np.sum(np.linalg.norm(area, axis=1))
    # Reference: sum_a N_a = 1, so the resultant is -p sum_f int (x_u x x_v) = 0 over a
    # closed cavity. Rounding: 36 atomic terms
    # per face of size ~ p |x| |x_u| w, |x| / h ~ 20 times the face force: 1e3 u of gross.
    assert np.linalg.norm(fp.sum(axis=0)) <= 1e3 * U32 * gross
    # Reference: the follower load f_a = -p sum_f int N_a n dA, which on a closed surface
    # is minus the gradient of p times the enclosed volume. Same rounding budget per node.
    expected = np.zeros_like(x)
    np.add.at(expected, faces.ravel(), (-p * traction).reshape(-1, 3))
    assert np.max(np.abs(fp - expected)) <= 1e3 * U32 * np.max(np.abs(expected))
    # One face on its own: its resultant is -p times its curved area vector (p A on a
    # curved face), to the same rounding.
    one = wp.array(faces[:1].astype(np.int32), dtype=wp.int32)
    cav = wp.zeros(1, dtype=wp.int32)
    state = model.state()
    state.set_positions(x)
    f1 = wp.zeros(model.node_count, dtype=wp.vec3)
    wp.launch(fem_p2.p2_pressure_force_kernel, dim=1,
              inputs=[state.particle_q, state.particle_q_lo, one, cav,
                      wp.array([p], dtype=float), *solver.forces.tri], outputs=[f1])
    r = f1.numpy().astype(np.float64).sum(axis=0)
    assert np.allclose(r, -p * area[0], rtol=0, atol=1e3 * U32 * p * np.linalg.norm(area[0]))


def test_hrz_masses_are_positive_and_sum_to_the_body_mass():
    _, _, model, _ = setup("pneunet", FINGER)
    m = model.node_mass.numpy().astype(np.float64)
    # Reference: HRZ gives corners rho V_e / 36 and edge nodes 4 rho V_e / 27 per element,
    # 4 / 36 + 6 * 4 / 27 = 1: the element mass rho V_e, all shares positive. The body
    # volume is sum_e V_e = sum_{e, q} w_eq (the rule integrates 1 exactly). float32
    # masses: one rounding each, then a float64 sum: relative u.
    assert np.all(m > 0)
    volume = float(np.sum(model.qp_weights_np))
    assert volume == pytest.approx(float(np.sum(model.tet_rest_volume_np)), rel=1e-12)
    assert float(np.sum(m)) == pytest.approx(model.density * volume, rel=4 * U32)


# --- stable step ------------------------------------------------------------------------------


def reference_omega_max(model, iterations=150):
    """omega_max [rad/s] of M^-1 K at rest, K the Hessian of the float64 reference energy
    (central differences of its gradient), by power iteration on the free DOFs."""
    X = model.rest_positions_np
    free = (model.fixed_mask_np == 0)[:, None]
    m = model.node_mass_np[:, None]
    s = 1.0 / np.sqrt(m)
    v = np.random.default_rng(0).standard_normal(X.shape) * free
    lam, h = 0.0, 1e-9
    for _ in range(iterations):
        v /= np.linalg.norm(v)
        u = s * v   # M^-1/2 v
        Ku = (p2_reference(model, X + h * u)[1] - p2_reference(model, X - h * u)[1]) / (2 * h)
        w = s * Ku * free
        lam, v = float(np.sum(v * w)), w
    return math.sqrt(lam), v / np.linalg.norm(v)


def test_stable_step_is_a_lower_bound_of_the_limit_and_runs_below_it():
    _, _, model, solver = setup("cantilever", CANTILEVER + [NO_GRAVITY])
    omega, mode = reference_omega_max(model)
    limit = 2.0 / omega
    estimate = solver.element_dt(model.state(), model.bulk)
    # Reference: the element eigenvalue bound lambda_max(K, M) <= max_e lambda_max(K_e, M_e)
    # (Irons), K_e bounding the element's share of the stiffness at rest (the corner-averaged
    # volume term by Cauchy-Schwarz over the corner's elements, ``p2_element_dt``), so
    # 2 / omega_max >= min_e 2 / sqrt(lambda_e). Power iteration approaches omega from below;
    # measured converged to 1e-9 by 100 iterations (36.186 us, as Lanczos on the device
    # forces, tools/bench_p2_explicit.py), so 1e-6 of slack.
    assert estimate <= limit * (1 + 1e-6)
    # Not uselessly low: measured limit / estimate = 1.876 here (2.05 on the 6 mm finger;
    # P1 on the same grid 1.20 against its l / c estimate).
    assert estimate >= 0.5 * limit
    assert estimate == pytest.approx(np.min(p2_element_dt(model, model.bulk)), rel=4 * U32)
    # The step follows the bound times g = limit / bound at rest (Lanczos on the device
    # forces, rounded down to 3 digits): at rest it is cfl_safety of the limit, to within
    # the rounding (1e-3 of g, g near 2: 5e-4) and the device forces' difference from the
    # float64 reference (1e-6).
    g = solver.step_gain
    assert g == pytest.approx(math.floor(1e3 * 2.0 / rest_omega_max(model, solver) / estimate)
                              / 1e3, rel=1e-12)
    assert solver.stable_dt(model.state()) == pytest.approx(solver.cfl_safety * g * estimate,
                                                            rel=1e-6)
    assert limit * (1 - 1e-3) <= g * estimate <= limit * (1 + 1e-6)

    def amplitude_after(dt, steps=100):
        a, b, control = model.state(), model.state(), model.control()
        u = 1e-7 * mode / np.max(np.abs(mode))
        a.set_positions(model.rest_positions_np + u)
        for _ in range(steps):
            solver.step(a, b, control, dt, damping=0.0)
            a, b = b, a
        return np.max(np.abs(a.positions() - model.rest_positions_np))

    # Reference: symplectic Euler on a mode of frequency w has eigenvalues lambda with
    # lambda + 1/lambda = 2 - (w dt)^2: bounded for w dt < 2, and at w dt = 2.1 |lambda| =
    # 1.88, 1.88^100 = 1e27; the top mode starts at 1e-7 m.
    assert amplitude_after(estimate) < 1e-5
    assert amplitude_after(solver.stable_dt(model.state())) < 1e-5
    assert amplitude_after(0.95 * limit) < 1e-5
    assert not amplitude_after(1.05 * limit) < 1e-3   # grown, or no longer finite


def test_stable_step_follows_uniform_scaling():
    _, _, model, solver = setup("cantilever", CANTILEVER)
    state = model.state()
    dt0 = solver.element_dt(state, model.bulk)
    # Reference: x = s X scales every altitude by s and leaves I1b (so the tangent shear
    # modulus) and the W'' term (zero at F = s I) unchanged: dt(s X) = s dt(X).
    state.set_positions(0.5 * model.rest_positions_np)
    assert solver.element_dt(state, model.bulk) == pytest.approx(0.5 * dt0, rel=20 * U32)


# --- a run, and the refusals -------------------------------------------------------------------


def test_coarse_finger_run_stays_finite_and_inflates():
    _, _, model, solver = setup("pneunet", FINGER)
    control = model.control()
    control.set_pressure(2000.0)
    # The stepping loop (``advance``: substeps below ``stable_dt``, refreshed by
    # ``refresh_dt``, ``check`` on the way): 3 ms at 2 kPa applied at once.
    a, _, t_end, steps = solver.advance(model.state(), model.state(), control, 3e-3)
    solver.check(a, steps, t_end)
    assert t_end == pytest.approx(3e-3, rel=1e-12)
    assert steps >= 3e-3 / solver.stable_dt(model.state())
    u = a.positions() - model.rest_positions_np
    assert np.all(np.isfinite(u))
    # Reference: 2 kPa on walls of mu0 = 32 kPa moves them by well under 5 mm in 3 ms.
    assert 1e-6 < np.max(np.abs(u)) < 5e-3
    faces = model.pressure_faces6.numpy().astype(np.int64)
    # Reference: the cavity volume -(1/3) sum_f int x . (x_u x x_v) (faces wound into the
    # cavity) grows under pressure.
    assert cavity_volume(a.positions(), faces) > cavity_volume(model.rest_positions_np, faces)
    assert solver.stable_dt(a) > 0.5 * solver.stable_dt(model.state())  # 2 kPa: small change


def test_check_reports_an_element_inverted_at_a_quadrature_point():
    _, mesh, model, solver = setup("cantilever", CANTILEVER)
    e = 300
    m = int(mesh.tets[e, 4])  # the midpoint node of edge (0, 1)
    G = model.qp_gradients_np[e, 0, 4]
    x = model.rest_positions_np.copy()
    # Reference: moving one edge node by d gives F = I + d G_m^T at every point of the
    # element, det F = 1 + G_m . d: d = -2 G_m / |G_m|^2 turns point 0 inside out
    # (det = -1) while every corner tet keeps its rest volume.
    x[m] -= 2.0 * G / np.dot(G, G)
    state = model.state()
    state.set_positions(x)
    with pytest.raises(SimulationError) as info:
        solver.check(state, step=3, time=1e-4)
    err = info.value
    assert err.element is not None and err.element <= e
    J = np.min(np.linalg.det(np.einsum("ai,qaj->qij", x[mesh.tets[err.element]],
                                       model.qp_gradients_np[err.element])))
    assert J <= 0
    assert f"element {err.element} inverted (J = {J:.4g})" in str(err)


def test_check_reports_an_element_inverted_through_a_sub_tet():
    """An edge node moved just across the plane of the other three nodes of the sub-tet
    (m01, 1, m12, m13) (SUB_TETS[1]): that sub-tet is inside out while det F stays positive
    at every quadrature point of every element around the node and every corner tet keeps
    its rest volume, so only the sub-tet test sees it; the check names the element
    (sub-tet index // 8)."""
    from warpfinger.fem.elements.p2 import SUB_TETS

    _, mesh, model, solver = setup("cantilever", CANTILEVER)
    e = 300
    x = model.rest_positions_np.copy()
    a, b, c, d = mesh.tets[e, SUB_TETS[1]]
    n = np.cross(x[c] - x[b], x[d] - x[b])
    h = np.dot(x[a] - x[b], n) / np.linalg.norm(n)          # signed height of m01
    x[a] -= 1.05 * h * n / np.linalg.norm(n)                 # to -h/20 across the plane
    sub = x[mesh.tets[e, SUB_TETS[1]]]
    assert np.linalg.det(np.stack([sub[1] - sub[0], sub[2] - sub[0], sub[3] - sub[0]])) < 0
    around = np.flatnonzero((mesh.tets == a).any(axis=1))
    J = np.linalg.det(np.einsum("kai,kqaj->kqij", x[mesh.tets[around]],
                                model.qp_gradients_np[around]))
    assert J.min() > 0
    state = model.state()
    state.set_positions(x)
    with pytest.raises(SimulationError) as info:
        solver.check(state, step=1, time=1e-5)
    assert info.value.element is not None and info.value.element <= e


def test_p2_refuses_the_linear_only_schemes():
    _, _, model, _ = setup("cantilever", CANTILEVER)
    with pytest.raises(ValueError, match="linear tets only"):
        ElasticForces(model, "nodal", "edge")
    with pytest.raises(ValueError, match="linear tets only"):
        ElasticForces(model, "element", "element")


def test_undamped_energy_error_is_bounded_and_shrinks_with_dt():
    _, _, model, solver = setup("cantilever", CANTILEVER + [NO_GRAVITY])
    X = model.rest_positions_np
    v0 = np.zeros_like(X)
    v0[:, 2] = 2.0 * (X[:, 0] / X[:, 0].max()) ** 2 * (model.fixed_mask_np == 0)  # tip 2 m/s
    dt0 = solver.stable_dt(model.state())
    duration = 120 * dt0

    def energy_error(dt):
        """max |E_n - E_first| / max kinetic energy, E from the float64 reference."""
        a, b, control = model.state(), model.state(), model.control()
        a.particle_qd.assign(v0.astype(np.float32))
        total, kinetic = [], []
        v_prev = a.velocities()
        every = round(10 * dt0 / dt)
        for n in range(round(duration / dt)):
            solver.step(a, b, control, dt, damping=0.0)
            if n % every == 0 and n > 0:
                # Symplectic Euler is leapfrog with v_{n+1} = v_{n+1/2}: the velocity at x_n
                # is (v_{n-1/2} + v_{n+1/2}) / 2.
                v_mid = 0.5 * (v_prev + b.velocities())
                t = 0.5 * np.sum(model.node_mass_np[:, None] * v_mid**2)
                total.append(sum(p2_reference(model, a.positions())[0].values()) + t)
                kinetic.append(t)
            v_prev = b.velocities()
            a, b = b, a
        return np.max(np.abs(np.array(total) - total[0])) / max(kinetic)

    e1, e2 = energy_error(dt0), energy_error(dt0 / 2)
    # Reference: leapfrog conserves a modified energy H + O(dt^2), so the error of the
    # reference energy is bounded (no drift; measured 3.6e-7 over 120 steps) and falls by 4
    # when dt halves (measured 3.7); float32 velocities put a floor of about u of the kinetic
    # energy, hence 2.5 rather than 4. It holds only if the device forces are minus the
    # gradient of the reference energy.
    assert e1 < 1e-5
    assert e2 < e1 / 2.5
