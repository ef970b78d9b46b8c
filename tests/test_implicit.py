"""The implicit solver (warpfinger.fem.solvers.implicit) and its inertia term.

The inertia term against finite differences; the BDF2 step coefficients against exact
polynomials; free vibration of the cantilever in its first mode against the closed-form
amplification of backward Euler and BDF2 on x'' = -omega^2 x; the step control (halving and
growing back); a long backward-Euler step against the static solver; the coarse finger at
4 kPa against the explicit solver; and bad settings.
"""

import io
import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla
import warp as wp

from warpfinger.errors import SceneError
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.base import SimulationError
from warpfinger.fem.solvers.implicit import SolverImplicit, bdf2_coefficients
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.fem.terms import TERMS, Inertia
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene

wp.init()

U = 2.0 ** -53


# --- the inertia term ----------------------------------------------------------------------


def inertia_case(seed=0, n=40, damping=0.0):
    rng = np.random.default_rng(seed)
    mass = rng.uniform(1e-5, 1e-4, n)                       # [kg]
    x_n = rng.standard_normal((n, 3)) * 1e-2                # [m]
    v_n = rng.standard_normal((n, 3)) * 1e-1                # [m/s]
    term = Inertia(None, mass)
    c = 3.3e-3                                              # [s]
    term.set_step(c, x_n + c * v_n, damping=damping, anchor=x_n)
    x = x_n + rng.standard_normal((n, 3)) * 1e-3
    return term, x, x_n, v_n, c, mass, rng


@pytest.mark.parametrize("damping", [0.0, 20.0])
def test_inertia_gradient_and_hessian_against_differences(damping):
    term, x, _, _, _, _, rng = inertia_case(damping=damping)
    assert TERMS["inertia"] is Inertia
    v = rng.standard_normal(x.shape)
    # E is quadratic in x: the central difference of E along v is exact but for rounding,
    # about u |E| / eps per evaluation (and the gradient's difference likewise, u |g| /
    # eps); allow 1e2 times that for the summation over the nodes.
    eps = 1e-6
    fd = (term.energy(x + eps * v) - term.energy(x - eps * v)) / (2 * eps)
    exact = float(np.sum(term.gradient(x) * v))
    assert abs(fd - exact) <= 1e2 * U * term.energy(x) / eps + 1e-14 * abs(exact)
    part = term.hessian(x)
    rows = (3 * part.conn[:, :, None] + np.arange(3)).reshape(len(part.conn), -1)
    H = sp.coo_matrix((part.blocks.ravel(), (np.repeat(rows, 3, 1).ravel(),
                                             np.tile(rows, (1, 3)).ravel())),
                      shape=(x.size, x.size)).tocsr()
    fd_g = (term.gradient(x + eps * v) - term.gradient(x - eps * v)).ravel() / (2 * eps)
    g = np.linalg.norm(term.gradient(x))
    assert np.linalg.norm(H @ v.ravel() - fd_g) <= 1e2 * U * g / eps
    # The Hessian is w M: diagonal and positive.
    assert (H - sp.diags(H.diagonal())).count_nonzero() == 0 and H.diagonal().min() > 0


def test_inertia_gradient_is_mass_times_acceleration_plus_damping():
    alpha = 20.0                                            # [1/s]
    term, x, x_n, v_n, c, mass, _ = inertia_case(damping=alpha)
    # Reference (module docstring): with v = (x - x^) / c and a = (v - v^) / c,
    # dE/dx = M a + alpha M v.
    v = (x - x_n) / c
    a = (v - v_n) / c
    expected = mass[:, None] * (a + alpha * v)
    # Rounding: the differences x - x~ lose about u |x| / |x - x~| (1e-16 * 10: x ~ 1e-2 m,
    # x - x~ ~ 1e-3 m) relative to the typical entry; bound the norm at 1e-12.
    err = np.linalg.norm(term.gradient(x) - expected)
    assert err <= 1e-12 * np.linalg.norm(expected), err / np.linalg.norm(expected)


@pytest.mark.parametrize("h,h_prev", [(1e-3, 1e-3), (1e-3, 2e-3), (2e-3, 1e-3), (0.7e-3, 1.3e-3)])
def test_bdf2_coefficients_are_exact_for_quadratics(h, h_prev):
    a, b, c = bdf2_coefficients(h, h_prev)
    if h == h_prev:
        assert np.allclose((a, b, c), (4 / 3, 1 / 3, 2 * h / 3), rtol=1e-15)
    # Reference: BDF2 is exact for polynomials of degree 2: x(t1) - (a x(t0) - b x(t-1))
    # = c x'(t1), with t1 = t0 + h, t-1 = t0 - h_prev; likewise applied to v = x'.
    rng = np.random.default_rng(3)
    p = np.polynomial.Polynomial(rng.standard_normal(3))
    t0 = 0.37
    lhs = p(t0 + h) - (a * p(t0) - b * p(t0 - h_prev))
    assert math.isclose(lhs, c * p.deriv()(t0 + h), rel_tol=1e-9, abs_tol=1e-15)
    assert bdf2_coefficients(h, None) == (1.0, 0.0, h)


# --- free vibration ------------------------------------------------------------------------


def cantilever(integrator, extra=()):
    scene = load_scene("cantilever", ["mesh.max_size_mm=8", "mesh.min_layers=2",
                                      "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]",
                                      "solver.damping_per_s=0.0", "solver.newton_tol=1e-9",
                                      f'solver.integrator="{integrator}"', *extra])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, model, SolverImplicit(model, scene.solver)


def first_mode(solver):
    """(omega [rad/s], shape (node_count, 3)) of K v = omega^2 M v at rest, free components."""
    st = solver.static
    x0 = solver.model.rest_positions_np.astype(np.float64)
    free = st.free
    K = st.tangent(x0, np.zeros(1))[free][:, free]
    M = sp.diags(np.repeat(st.mass, 3)[free])
    w2, V = spla.eigsh(K.tocsc(), k=1, M=M.tocsc(), sigma=0.0, which="LM")
    phi = np.zeros(x0.size)
    phi[free] = V[:, 0]
    return math.sqrt(w2[0]), phi.reshape(x0.shape)


def modal_history(solver, phi, h, steps, amplitude=1e-4):
    """Modal coordinate q_n = phi . M (x_n - x_rest) of ``steps`` steps of ``h`` from
    x_rest + amplitude phi / max|phi| at rest."""
    model = solver.model
    x0 = model.rest_positions_np.astype(np.float64)
    phi = phi * (amplitude / np.abs(phi).max())
    a, b = model.state(), model.state()
    a.set_positions(x0 + phi)
    a.particle_qd.zero_()
    control = model.control()
    q = []
    for _ in range(steps):
        solver.step(a, b, control, h)
        a, b = b, a
        q.append(float(np.sum(solver.static.mass[:, None] * (solver._x - x0) * phi)))
    return np.array(q)


def fitted_root(q, skip):
    """|z| and arg z of the dominant root pair of q, from the least-squares two-term
    recurrence q_(n+1) = 2 Re z q_n - |z|^2 q_(n-1) after ``skip`` steps."""
    A = np.stack([q[skip:-1], q[skip - 1:-2]], axis=1)
    a1, a2 = np.linalg.lstsq(A, q[skip + 1:], rcond=None)[0]
    modulus = math.sqrt(-a2)
    return modulus, math.acos(a1 / (2 * modulus))


@pytest.mark.parametrize("integrator", ["backward-euler", "bdf2"])
def test_free_vibration_matches_the_integrators_amplification(integrator):
    _, _, solver = cantilever(integrator)
    omega, phi = first_mode(solver)
    qh = 0.3                                      # omega_h h, above the required 0.1
    h = qh / omega
    q = modal_history(solver, phi, h, 60)
    if integrator == "backward-euler":
        # x_(n+1) - x_n = h v_(n+1), v_(n+1) - v_n = -h omega^2 x_(n+1): z = 1 / (1 - i q).
        z = 1.0 / (1.0 - 1j * qh)
        assert math.isclose(abs(z), (1 + qh * qh) ** -0.5) and math.isclose(np.angle(z),
                                                                             math.atan(qh))
    else:
        # BDF2 on y' = lambda y, lambda = i omega: (3/2 - h lambda) z^2 - 2 z + 1/2 = 0, so
        # z = (2 +- sqrt(1 + 2 i q)) / (3 - 2 i q); the principal root (+) has
        # |z| = 1 - q^4/4 + O(q^6) (0.998346 at q = 0.3) and arg z = q - q^3/3 + ...; the
        # parasitic root (-) has |z| ~ 1/3 and is gone after 12 steps (3^-12 = 2e-6).
        z = (2.0 + np.sqrt(1.0 + 2j * qh)) / (3.0 - 2j * qh)
        parasitic = (2.0 - np.sqrt(1.0 + 2j * qh)) / (3.0 - 2j * qh)
        assert abs(parasitic) < 0.4
    modulus, angle = fitted_root(q, skip=12)
    period, period_ref = 2 * math.pi * h / angle, 2 * math.pi * h / np.angle(z)
    # Errors left: the amplitude (1e-3 of the beam's length: geometric nonlinearity shifts
    # omega by about (1e-3)^2) and the Newton tolerance (1e-9 of the force); measured
    # 0.02 % on the period and 0.05 % on the decrement 1 - |z| (both integrators).
    assert abs(period / period_ref - 1.0) <= 0.01
    assert abs(modulus / abs(z) - 1.0) <= 0.05
    assert abs((1.0 - modulus) / (1.0 - abs(z)) - 1.0) <= 0.05


# --- step control --------------------------------------------------------------------------


def test_a_failed_step_is_halved_and_the_step_grows_back(monkeypatch):
    _, model, solver = cantilever("bdf2", ["solver.implicit_dt_ms=40"])
    _, phi = first_mode(solver)
    original = SolverImplicit._attempt
    calls = []

    def attempt(self, h, loads, target, alpha):
        calls.append(h)
        if len(calls) == 1:
            return "made to fail"                # the first try only
        return original(self, h, loads, target, alpha)

    monkeypatch.setattr(SolverImplicit, "_attempt", attempt)
    a, b = model.state(), model.state()
    a.set_positions(model.rest_positions_np + 1e-5 * phi / np.abs(phi).max())
    control = model.control()
    dt = solver.stable_dt(a)
    assert math.isclose(dt, 0.04, rel_tol=1e-8)
    solver.step(a, b, control, 0.04)
    # One failure: the step is taken as two halves, and the step stays halved.
    assert calls == [0.04, 0.02, 0.02]
    assert solver.totals["step_halvings"] == 1 and solver.totals["implicit_steps"] == 2
    assert math.isclose(solver.stable_dt(b), 0.02, rel_tol=1e-8)
    a, b = b, a
    for _ in range(solver.grow_after - 1):
        solver.step(a, b, control, 0.02)
        a, b = b, a
    # grow_after steps without a failure (the halved one counts): back to implicit_dt,
    # never above it.
    assert math.isclose(solver.stable_dt(a), 0.04, rel_tol=1e-8)
    for _ in range(2 * solver.grow_after):
        solver.step(a, b, control, 0.04)
        a, b = b, a
    assert math.isclose(solver.stable_dt(a), 0.04, rel_tol=1e-8)


def test_a_step_that_keeps_failing_is_crossed_explicitly(monkeypatch):
    _, model, solver = cantilever("backward-euler")
    monkeypatch.setattr(SolverImplicit, "_attempt", lambda self, *a: "made to fail")
    a, b = model.state(), model.state()
    control = model.control()
    dt_explicit = solver.relaxer.stable_dt(a)
    solver.step(a, b, control, 0.01)
    # Halving goes on until a half is at most explicit_fallback explicit steps; each such
    # leaf is then taken by the explicit solver: 2^k leaves of 0.01 / 2^k s, k the first
    # halving count with 0.01 / 2^k <= 64 dt_explicit.
    k = max(0, math.ceil(math.log2(0.01 / (solver.explicit_fallback * dt_explicit))))
    t = solver.totals
    assert t["implicit_steps"] == 0 and t["step_halvings"] == 2 ** k - 1
    leaf = 0.01 / 2 ** k
    assert t["explicit_substeps"] == 2 ** k * math.ceil(leaf / dt_explicit)
    # At rest with no load the explicit substeps keep the beam at rest, up to the float32
    # force noise of the explicit step (high modes ringing at about 1e-8 m, explicit.py;
    # measured 1.7e-8 m).
    assert np.abs(b.positions() - model.rest_positions_np).max() <= 1e-7


def test_without_the_explicit_fallback_a_failing_step_stops_the_run(monkeypatch):
    _, model, solver = cantilever("backward-euler")
    monkeypatch.setattr(SolverImplicit, "_attempt", lambda self, *a: "made to fail")
    monkeypatch.setattr(solver, "explicit_fallback", 0)
    a, b = model.state(), model.state()
    with pytest.raises(SimulationError, match="made to fail.*12 halvings"):
        solver.step(a, b, model.control(), 0.01)


# --- the coarse finger ---------------------------------------------------------------------


def coarse_finger(extra=()):
    return load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1", *extra])


def test_long_backward_euler_steps_reach_the_static_equilibrium():
    scene = coarse_finger(['solver.integrator="backward-euler"', "solver.newton_tol=1e-8"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverImplicit(model, scene.solver)
    static = SolverStatic(model, scene.solver)
    settled, control = model.state(), model.control()
    static.solve(settled, control, tol=1e-9)
    control.set_pressure(4.0e3)
    ref = model.state()
    ref.assign(settled)
    static.solve(ref, control, tol=1e-9, previous=model.control())
    a, b = model.state(), model.state()
    a.assign(settled)
    for _ in range(6):
        solver.step(a, b, control, 1.0)
        a, b = b, a
    x, x_ref, x0 = a.positions(), ref.positions(), settled.positions()
    # Backward Euler at h = 1 s damps the finger's slowest mode (omega_1 h >> 1, amplitude
    # 1 / (omega_1 h) per step) and its damping (alpha = 20 /s) by 1 / (1 + alpha h) per
    # step on top: after 6 steps nothing of the 4 kPa transient is left above 21^-6 =
    # 1e-8, and the incremental potential's minimiser is the static equilibrium of the
    # same potential (the inertia weight (1 + alpha h) / h^2 times |x - x_n| vanishes
    # there). Both solves stop at residuals below 1e-8 of the force, so the displacement
    # from the settled state agrees to about that relative to its size (measured 3e-9,
    # after 4.6e-3, 6.9e-5, 3.0e-5, 2.8e-6, 1.6e-7 at the earlier steps); allow 1e-5.
    u, u_ref = x - x0, x_ref - x0
    assert np.abs(u - u_ref).max() <= 1e-5 * np.abs(u_ref).max()


def runner(extra):
    from warpfinger.fem.solvers.registry import SOLVERS
    from warpfinger.run.simulate import CaseRunner

    if "implicit" not in SOLVERS:
        pytest.skip("solver kind 'implicit' not registered")
    scene = coarse_finger(["pressure.levels_kpa=[4.0]", *extra])
    return CaseRunner(scene, build_mesh(scene), stream=io.StringIO())


def run_level(r):
    from warpfinger.run.cases import plan_cases

    out = r.run(plan_cases(r.scene)[0])
    assert out["failure"] is None
    return out


@pytest.mark.slow
def test_coarse_finger_at_4kpa_follows_the_explicit_solver():
    short = ["pressure.ramp_s=0.2", "pressure.hold_s=0.1", "pressure.release_s=0.2"]
    ref = run_level(runner(short))
    implicit = runner(short + ['solver.kind="implicit"'])
    out = run_level(implicit)
    a, b = ref["arrays"], out["arrays"]
    assert np.array_equal(a["time_s"], b["time_s"])
    # The same settle (Newton statics on the same potential): the same frame 0.
    assert np.abs(a["tip_m"][0] - b["tip_m"][0]).max() <= 1e-9
    peak = np.linalg.norm(a["tip_m"] - a["settled_tip_m"], axis=1).max()
    error = np.linalg.norm(b["tip_m"] - a["tip_m"], axis=1).max() / peak
    # Tip error = max over frames |tip - tip_ref| / peak |tip_ref - settled|. Measured
    # 0.36 % with BDF2 at 5 ms (1.0 % at 10 ms: the error grows about as h^1.5 here,
    # BENCHMARKS.md), so at the default 2.5 ms below that; the required bound is 2 %.
    assert error <= 0.02, error
    s = out["stats"]["solver_settings"]
    assert s["integrator"] == "bdf2" and s["implicit_steps"] == 200    # 0.5 s / 2.5 ms
    assert s["newton_iterations"] >= s["implicit_steps"] >= 1
    assert 1 <= s["factorizations"] <= s["newton_iterations"]


def test_quasi_static_frames_are_the_static_solvers():
    short = ["pressure.ramp_s=0.05", "pressure.hold_s=0.0", "pressure.release_s=0.03",
             "solver.quasi_static=true"]
    ref = run_level(runner(short))
    out = run_level(runner(short + ['solver.kind="implicit"']))
    # Quasi-static frames are solved by the scene's equilibrium method, Newton statics for
    # either kind, from the same start: bit for bit the same.
    assert np.array_equal(ref["arrays"]["node_points_m"], out["arrays"]["node_points_m"])


# --- bad settings ----------------------------------------------------------------------------


@pytest.mark.parametrize("override,fragment", [
    ("solver.implicit_dt_ms=0", "[solver] implicit_dt_ms = 0: must be > 0"),
    ("solver.implicit_dt_ms=-5", "[solver] implicit_dt_ms = -5: must be > 0"),
    ('solver.integrator="rk4"',
     "[solver] integrator = 'rk4': must be one of 'bdf2', 'backward-euler'"),
    ("solver.newton_tol=0", "[solver] newton_tol = 0: must be > 0"),
    ("solver.newton_max_iterations=0", "[solver] newton_max_iterations = 0: must be >= 1"),
])
def test_bad_settings_name_key_and_value(override, fragment):
    with pytest.raises(SceneError) as err:
        load_scene("pneunet", [override])
    assert fragment in str(err.value)


def test_bad_settings_exit_2_with_one_line():
    from test_cli import run_cli

    result = run_cli("simulate", "pneunet", "--set", 'solver.integrator="rk4"',
                     "--max-size-mm", "8")
    assert result.returncode == 2
    assert "integrator = 'rk4'" in result.stderr and "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0


def test_substrate_is_refused():
    scene = coarse_finger(["substrate.enabled=true"])
    from warpfinger.fem.solvers.base import SolverTermError
    from warpfinger.fem.substrate import SubstrateStrip

    model = build_model(scene, build_mesh(scene))
    with pytest.raises(SolverTermError, match="implicit.*substrate"):
        SolverImplicit(model, scene.solver, substrate=SubstrateStrip.from_scene(model, scene))


def test_factors_are_kept_across_steps_that_differ_by_rounding():
    """Modified Newton reuses the kept factors while the inertia weight is the one they were
    built with; frame substeps that differ in the last bit ((t_end - t_start) / n) must
    count as the same weight, or every step refactors (seen on the 6 mm P2 finger: 2.2
    factorisations a step), while a halved step must not reuse them."""
    _, model, solver = cantilever("bdf2", ["solver.implicit_dt_ms=40"])
    _, phi = first_mode(solver)
    x = model.rest_positions_np + 1e-4 * phi / np.abs(phi).max()
    pressure, f_const = solver.static._loads(model.control())
    rf = solver.static.residual(x, pressure, f_const).ravel()[solver.static.free]
    c = 2.0 * 0.04 / 3.0
    solver.inertia.set_step(c, x, anchor=x)
    d = solver._factor(x, pressure, rf)
    assert d is not None and np.dot(rf, d) > 0.0
    # BDF2's c = h (1 + w) / (1 + 2 w) with w = 1 + 2 ulp: the weight moves by a few ulp.
    solver.inertia.set_step(c * (1.0 + 4.0 * U), x, anchor=x)
    again = solver._reuse(rf)
    assert again is not None
    # The same factors solve the same system: the same step to rounding.
    assert np.abs(again - d).max() <= 1e-9 * np.abs(d).max()
    solver.inertia.set_step(0.5 * c, x, anchor=x)              # a halved step
    assert solver._reuse(rf) is None


def test_a_fast_block_is_stopped_by_contact_not_carried_through():
    # Block B falls onto block A at 2 m/s; one 5 ms step would carry B 10 mm, through A
    # (3 mm thick, 1 mm below). The predictor x_n + h v_n is limited like a Newton step
    # (no surface vertex through its nearest triangle), so Newton starts on the right side
    # of the wall and the penalty stops B: no vertex of B ends inside A.
    from tests.test_contact import two_blocks
    from warpfinger.fem.contact import ContactPenalty

    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model, stiffness_factor=0.25)
    solver = SolverImplicit(model, scene.solver, contact=contact)
    a, b = model.state(), model.state()
    v = np.zeros((model.node_count, 3))
    v[n_a:, 2] = -2.0
    a.particle_qd.assign(v.astype(np.float32))
    control = model.control()
    solver.step(a, b, control, 5.0e-3, damping=0.0)
    x = b.positions()
    assert contact.penetration(b) == 0.0
    # B has not gone past A's top face (z = 3 mm), and it has come down onto it.
    assert x[n_a:, 2].min() > 3.0e-3
    assert x[n_a:, 2].min() < 3.0e-3 + 1.0e-3
