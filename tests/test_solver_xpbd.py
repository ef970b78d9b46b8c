"""SolverXPBD: the constraint derivatives, a homogeneous stretch against the closed form and
the explicit solver, the coarse cantilever and finger against the explicit solver, the clamp,
reproducibility, blow-up reports and the scene keys."""

import math

import numpy as np
import pytest
import warp as wp
from scipy.optimize import brentq

from warpfinger.errors import SceneError
from warpfinger.kernels import xpbd as kx
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SimulationError, SolverExplicit
from warpfinger.fem.solvers.stepping import Stepper
from warpfinger.fem.solvers.xpbd import SolverXPBD, greedy_colours

wp.init()
U32 = 2.0**-24  # float32 unit roundoff
NO_GRAVITY = "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"
C10, C20, C30 = 1.58e4, 4.8e2, 1.13e2  # Ecoflex 00-50 [Pa] (scenes/pneunet.toml)
TOL = 1e-4  # relaxation tolerance of the quasi-static comparisons


class Config:
    """A SolverConfig stand-in with the XPBD keys (the solver reads attributes)."""

    def __init__(self, iterations=8, volumetric="nodal", substeps=0, damping=0.0, cfl=0.5):
        self.volumetric, self.xpbd_cfl, self.damping = volumetric, cfl, damping
        self.xpbd_iterations, self.xpbd_substeps = iterations, substeps


def dev_constraint_f64(F, c10, c20, c30):
    """C_e = sqrt((W_dev + 3 C10) / C10) in float64 (kernels/xpbd.py, independent code)."""
    J = np.linalg.det(F)
    a = J ** (-2.0 / 3.0) * np.sum(F * F) - 3.0
    return math.sqrt((c10 * a + c20 * a**2 + c30 * a**3) / c10 + 3.0)


# --- Constraint functions ------------------------------------------------------------------


def test_deviatoric_constraint_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    F = np.eye(3) + 0.3 * rng.standard_normal((64, 3, 3))
    F = F[np.linalg.det(F) > 0.2]
    C = wp.zeros(len(F), dtype=float)
    G = wp.zeros(len(F), dtype=wp.mat33)
    wp.launch(kx.eval_deviatoric_constraint_kernel, dim=len(F),
              inputs=[wp.array(F.astype(np.float32), dtype=wp.mat33), C10, C20, C30],
              outputs=[C, G])
    C, G = C.numpy(), G.numpy()
    for n, Fn in enumerate(F):
        Fn = Fn.astype(np.float32).astype(np.float64)
        c_ref = dev_constraint_f64(Fn, C10, C20, C30)
        # C^2 / (2 alpha) = V0 W_dev + 3 C10 V0 with alpha = 1 / (2 C10 V0): per unit V0,
        # C10 C^2 = W_dev + 3 C10. float32: C = sqrt(...) carries ~ 10 U32 of rounding.
        assert abs(C[n] - c_ref) <= 20 * U32 * c_ref
        # Central differences, step 1e-5: truncation O(eps^2 C''') ~ 1e-10, cancellation
        # 1e-16 / 1e-5 = 1e-11; the kernel's float32 gradient carries ~ 1e-6 of |F| |dC/dF|.
        eps = 1e-5
        fd = np.zeros((3, 3))
        for i in range(3):
            for j in range(3):
                d = np.zeros((3, 3))
                d[i, j] = eps
                fd[i, j] = (dev_constraint_f64(Fn + d, C10, C20, C30)
                            - dev_constraint_f64(Fn - d, C10, C20, C30)) / (2 * eps)
        scale = np.abs(fd).max() + np.linalg.norm(Fn) * 1e-3
        assert np.abs(G[n] - fd).max() <= 1e-4 * scale, n


def test_nodal_volume_constraint_gradient_matches_finite_differences():
    from warpfinger.fem.solvers.xpbd import _Stars

    _, model = stretched_cube(1.0)
    model.free_constraints()
    rng = np.random.default_rng(5)
    X = model.rest_positions_np
    x = X + 2e-4 * rng.standard_normal(X.shape)  # 4 % of the 5 mm cells
    tets = model.mesh.tets
    stars = _Stars(tets, model.node_count, model.device)
    a = int(np.argmax(np.bincount(tets.ravel())))  # the node with the largest star
    state = model.state()
    state.set_positions(x)
    before = state.positions()
    h = 1e-3
    params = wp.array(np.array([h, 1 / h**2, 0.0], np.float32), dtype=float)
    lam = wp.zeros(model.node_count, dtype=float)
    wp.launch(kx.node_volume_project_kernel, dim=1,
              inputs=[wp.array([a], dtype=wp.int32), state.particle_q, state.particle_q_lo,
                      model.tet_indices, stars.star_start, stars.star_tet, stars.star_slot,
                      stars.nbr_start, stars.nbr_node, model.node_rest_volume,
                      model.node_inv_mass, model.fixed_mask, model.bulk, params],
              outputs=[stars.G, lam])
    dl = float(lam.numpy()[a])
    # One projection moves node b by w_b grad_b C_a dlambda, so grad C = dx / (w dlambda).
    w = model.node_inv_mass.numpy().astype(np.float64)[:, None]
    grad = (state.positions() - before) / (w * dl)
    Va = model.node_rest_volume.numpy().astype(np.float64)[a]
    star = np.flatnonzero(np.any(tets == a, axis=1))

    def C(xx):  # C_a = v_a / V_a - 1, float64
        d = xx[tets[star, 1:]] - xx[tets[star, :1]]
        return np.sum(np.linalg.det(d) / 24.0) / Va - 1.0

    fd = np.zeros_like(x)
    eps = 1e-7  # C is cubic in x: central differences are exact but for rounding
    for b in np.unique(tets[star]):
        for k in range(3):
            xp, xm = before.copy(), before.copy()
            xp[b, k] += eps
            xm[b, k] -= eps
            fd[b, k] = (C(xp) - C(xm)) / (2 * eps)
    # float32 edges and cross products: a few U32 (6e-8) of |grad C|; positions are
    # compensated sums, so the recovered dx carries no coordinate rounding (measured 7e-8).
    assert np.abs(grad - fd).max() <= 100 * U32 * np.abs(fd).max()
    # dlambda = -C / (grad C M^-1 grad C^T + alpha / h^2), alpha = 1 / (K V_a).
    den = np.sum(w * fd * fd) + 1 / (h**2 * model.bulk * Va)
    assert dl == pytest.approx(-C(before) / den, rel=1e-3)


def test_greedy_colours_separate_every_shared_node():
    groups = [np.array([0, 1, 2]), np.array([2, 3]), np.array([4, 5]), np.array([1, 5])]
    c = greedy_colours(groups)
    # Greedy in order: 0 -> 0; shares node 2 with group 0 -> 1; disjoint -> 0; shares
    # node 1 (colour 0) and node 5 (colour 0) -> 1.
    assert c.tolist() == [0, 1, 0, 1]


# --- Homogeneous uniaxial stretch ---------------------------------------------------------


def uniaxial_closed_form(stretch, c10, c20, c30, K):
    """Lateral stretch s and P11 [Pa] of uniaxial stress at axial stretch lambda.

    F = diag(lambda, s, s), J = lambda s^2, I1b = J^(-2/3) (lambda^2 + 2 s^2); the split
    Yeoh law gives P = 2 J^(-2/3) W'(I1b) (F - I1/3 F^-T) + K (J - 1) J F^-T, and the free
    lateral faces need P22 = 0, a scalar root in s.
    """
    def p(s):
        J = stretch * s * s
        I1 = stretch**2 + 2 * s * s
        a = J ** (-2.0 / 3.0) * I1 - 3.0
        dW = c10 + 2 * c20 * a + 3 * c30 * a * a
        P = 2 * J ** (-2.0 / 3.0) * dW * (np.array([stretch, s]) - I1 / 3.0
                                          / np.array([stretch, s]))
        return P + K * (J - 1.0) * J / np.array([stretch, s])

    s = brentq(lambda s: p(s)[1], 0.5, 1.0, xtol=1e-15)
    return s, p(s)[0]


def stretched_cube(stretch):
    """A 10 mm cube meshed with 96 tets, symmetry planes x = y = z = 0 held normal, the face
    x = L pulled to lambda L; the exact solution is homogeneous uniaxial stress."""
    scene = load_scene("cantilever", [
        "geometry.length_mm=10", "geometry.width_mm=10", "geometry.height_mm=10",
        "clamp.length_mm=1", "sensors.length_mm=1", "mesh.max_size_mm=5",
        "mesh.min_layers=2", NO_GRAVITY])
    model = build_model(scene, build_mesh(scene))
    X = model.rest_positions_np
    L = X.max(axis=0)
    model.free_constraints()
    for axis, name in enumerate("xyz"):
        model.constrain(np.flatnonzero(X[:, axis] == 0.0), name)
    model.constrain(np.flatnonzero(X[:, 0] == L[0]), "x")
    return scene, model


def relaxed_gradient(solver, model, stretch, tol):
    """F of every tet [-], shape (tet_count, 3, 3), after relaxing from x = diag(lambda, 1, 1) X."""
    state, control = model.state(), model.control()
    x = model.rest_positions_np * np.array([stretch, 1.0, 1.0])
    state.set_positions(x)
    control.set_target(x)
    assert solver.relax(state, control, tol=tol, max_steps=100_000).converged
    x = state.positions()
    ds = (x[model.mesh.tets[:, 1:]] - x[model.mesh.tets[:, :1]]).transpose(0, 2, 1)
    return ds @ model.tet_dm_inv.numpy().astype(np.float64)


def test_uniaxial_stretch_matches_closed_form_and_explicit():
    stretch = 1.3
    scene, model = stretched_cube(stretch)
    m = scene.material
    s_ref, p11_ref = uniaxial_closed_form(stretch, m.c10, m.c20, m.c30, m.bulk)
    assert p11_ref > 0.0  # tension
    F_ref = np.diag([stretch, s_ref, s_ref])
    # Explicit: the relaxation leaves about tol = 1e-6 of the 1.2 mm lateral motion, and
    # float32 F (1e-7) is amplified by K / mu0 = 50 in the lateral strain: 1e-5 of F.
    explicit = SolverExplicit(model, scene.solver, deviatoric="element")
    F = relaxed_gradient(explicit, model, stretch, 1e-6)
    assert np.abs(F - F_ref).max() <= 1e-5
    # XPBD: its fixed point differs from the equilibrium by O(h^2) (the sweeps move each
    # node by h^2 f_j / m per constraint, along gradients taken at different iterates;
    # Macklin et al. 2016 drop that term). Measure the order at three substeps.
    errors = []
    safeties = (0.2, 0.1, 0.05)
    for cfl in safeties:
        solver = SolverXPBD(model, Config(iterations=4))
        solver.relax_cfl = cfl
        F = relaxed_gradient(solver, model, stretch, 1e-6)
        errors.append(np.abs(F - F_ref).max())
    slope = np.polyfit(np.log(safeties), np.log(errors), 1)[0]
    assert 1.8 <= slope <= 2.2, (errors, slope)
    # And the same state once the substep is small: F to 1e-3 (0.2 % of the stretch).
    assert errors[-1] <= 1e-3


# --- Coarse cantilever ------------------------------------------------------------------


@pytest.fixture(scope="module")
def cantilever():
    scene = load_scene("cantilever", ["mesh.max_size_mm=6", "mesh.min_layers=1"])
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh)


def tip_deflection(solver, scene, mesh, model):
    probes = make_probes(scene, mesh)
    state, control = model.state(), model.control()
    result = solver.relax(state, control, tol=TOL)
    assert result.converged
    return (probes.read(state.positions())[0] - probes.read(model.rest_positions_np)[0])[2]


@pytest.mark.slow
def test_cantilever_tip_matches_explicit(cantilever):
    scene, mesh, model = cantilever
    explicit = SolverExplicit(model, scene.solver, deviatoric="element")
    ref = tip_deflection(explicit, scene, mesh, model)
    tip = tip_deflection(SolverXPBD(model, Config(iterations=2)), scene, mesh, model)
    # The same discrete energy; XPBD's fixed point is O(h^2) off its equilibrium
    # (test_uniaxial_stretch...), 0.3 % at the relaxation's substep on a finer beam
    # (tools/validate_xpbd.py); 3 % is the accuracy asked of XPBD against the explicit run.
    assert ref < 0.0 and abs(tip / ref - 1.0) <= 0.03


@pytest.mark.slow
def test_finger_quasi_static_tip_matches_explicit_by_continuation():
    """Coarse finger (8 mm, one layer, no contact: 4 kPa is below wall touch), settled by
    the explicit solver, then 4 kPa by each solver from that state: the continuation in
    which the old XPBD stopping test (true-force Rayleigh quotients, omega 100-270 rad/s
    against the bending's 13-16) stopped with the tip 10-16 % short."""
    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   "contact.enabled=false"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    tol = 1e-3
    state, control = model.state(), model.control()
    explicit = SolverExplicit(model, scene.solver, deviatoric="element")
    assert explicit.relax(state, control, tol=tol).converged
    settled = state.positions()
    tip0 = probes.read(settled)[0]
    control.set_pressure(4.0e3)
    assert explicit.relax(state, control, tol=tol).converged
    ref = probes.read(state.positions())[0] - tip0
    solver = SolverXPBD(model, Config(iterations=2))
    state.set_positions(settled)
    state.particle_qd.zero_()
    result = solver.relax(state, control, tol=tol)
    assert result.converged
    tip = probes.read(state.positions())[0] - tip0
    # Same energy: |tip - ref| <= XPBD's O(h^2) offset at the default relax_cfl = 0.125
    # (0.29 % on the 6 mm finger, where it falls 10.3 -> 1.75 -> 0.29 % over substeps 0.5,
    # 0.25, 0.125: VALIDATION.md) + both solves' remaining motion (tol each, 0.2 %); 3 % is
    # the project's XPBD-to-explicit bound (cantilever above), a quarter of the 12.0 % the
    # premature stop left on this mesh.
    assert np.linalg.norm(ref) > 5e-3  # a real bend [m]: the tip moves about 11 mm
    assert np.linalg.norm(tip - ref) <= 0.03 * np.linalg.norm(ref)


def test_finger_at_the_end_of_a_hold_with_contact_converges_to_explicit():
    """The coarse finger (8 mm, one layer) ramped to 10 kPa over 0.1 s and held 0.3 s, contact
    on (the 6 mm mesh's gaps close at 8-10 kPa, VALIDATION.md): the tip at the hold's end,
    XPBD against the explicit solver from the same settled state, at two automatic substeps
    (xpbd_cfl 0.25, 0.125).
    The CI version of ``tools/validate_xpbd.py --part hold`` (VALIDATION.md: 6 mm at 4, 10
    and 19 kPa within 3 % at 0.25)."""
    from warpfinger.run.cases import plan_cases
    from warpfinger.fem.contact import ContactPenalty

    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   "pressure.ramp_s=0.1", "pressure.hold_s=0.3",
                                   "pressure.release_s=0.1"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    schedule = plan_cases(scene, schedule="levels", levels=[10e3])[0].schedule
    settled = model.state()
    explicit = SolverExplicit(model, scene.solver, deviatoric="element",
                              contact=ContactPenalty.from_config(model, scene.contact))
    assert explicit.relax(settled, model.control(), tol=TOL).converged
    tip0 = probes.read(settled.positions())[0]
    frames = 40  # 0.4 s at 100 Hz: the ramp and the hold

    def hold_end(solver):
        # The stepping loop of ``warpfinger simulate``, frame by frame at 100 Hz.
        a, b, control = model.state(), model.state(), model.control()
        a.assign(settled)
        stepper = Stepper(solver, control,
                          on_load=lambda time, c: c.set_pressure(float(schedule.value(time))))
        for k in range(1, frames + 1):
            a, b = stepper.frame(a, b, k / 100)
        return probes.read(a.positions())[0] - tip0

    ref = hold_end(explicit)
    errors = []
    for cfl in (0.25, 0.125):
        xpbd = SolverXPBD(model, Config(iterations=2, damping=scene.solver.damping, cfl=cfl),
                          contact=ContactPenalty.from_config(model, scene.contact))
        errors.append(float(np.linalg.norm(hold_end(xpbd) - ref) / np.linalg.norm(ref)))
    assert np.linalg.norm(ref) > 0.03  # a large bend [m]: the tip moves about 38 mm
    # Measured 4.03 % and 0.85 %: the fixed point's O(h^2) offset falls 4 times per halving
    # of the substep; at least 2 (first order, the dynamic path's share) is asked, and
    # 3 % at the finer one.
    assert errors[1] <= errors[0] / 2.0
    assert errors[1] <= 0.03


def transient(model, solver, steps, dt):
    state, other, control = model.state(), model.state(), model.control()
    state, other, _, _ = solver.advance(state, other, control, steps * dt, substeps=steps)
    return state


def test_clamped_nodes_never_move_and_same_numbers(cantilever):
    scene, mesh, model = cantilever
    scene_g = load_scene("cantilever", ["mesh.max_size_mm=6", "mesh.min_layers=1",
                                        "gravity.acceleration_m_s2=[0.0, 0.0, -9.81]"])
    model = build_model(scene_g, mesh)
    solver = SolverXPBD(model, Config(iterations=2))
    dt = solver.stable_dt(model.state())
    a = transient(model, solver, 200, dt)
    b = transient(model, SolverXPBD(model, Config(iterations=2)), 200, dt)
    fixed = mesh.fixed_nodes
    assert len(fixed) > 0
    # Clamped axes have zero inverse mass and are set to the target in the prediction.
    assert np.array_equal(a.particle_q.numpy()[fixed],
                          model.rest_positions.numpy()[fixed])
    assert not np.any(a.particle_q_lo.numpy()[fixed])
    # It moved (so the test means something): the free end fell under gravity.
    assert a.positions()[:, 2].min() < model.rest_positions_np[:, 2].min() - 1e-5
    for name in ("particle_q", "particle_q_lo", "particle_qd"):
        assert np.array_equal(getattr(a, name).numpy(), getattr(b, name).numpy())


def test_blow_up_is_reported_with_step_and_element(cantilever):
    scene, mesh, model = cantilever
    solver = SolverXPBD(model, Config(iterations=1))
    state, other, control = model.state(), model.state(), model.control()
    x = state.positions()
    tip = np.argmax(x[:, 0])
    x[tip, 0] -= 0.02  # drag a tip node back through its elements: they invert
    state.set_positions(x)
    with pytest.raises(SimulationError) as err:
        solver.advance(state, other, control, 1e-6, substeps=1)
    assert err.value.step == 1 and err.value.time == pytest.approx(1e-6)
    assert err.value.element is not None and "step 1" in str(err.value)
    assert "inverted" in str(err.value)


# --- Scene keys ---------------------------------------------------------------------------


def test_scene_keys_validated():
    scene = load_scene("cantilever", ["solver.kind=xpbd", "solver.xpbd_iterations=3",
                                      "solver.xpbd_substeps_per_frame=20"])
    assert scene.solver.kind == "xpbd" and scene.solver.xpbd_iterations == 3
    assert scene.solver.xpbd_substeps == 20
    with pytest.raises(SceneError, match="xpbd_iterations"):
        load_scene("cantilever", ["solver.xpbd_iterations=0"])
    with pytest.raises(SceneError, match="xpbd_substeps_per_frame"):
        load_scene("cantilever", ["solver.xpbd_substeps_per_frame=-1"])


# --- Contact ------------------------------------------------------------------------------


def test_two_blocks_pressed_by_a_known_force():
    from test_contact import moved, two_blocks  # the explicit solver's contact fixture

    from warpfinger.fem.contact import ContactPenalty

    scene, mesh, model, n_a = two_blocks(1.0e-3)
    X = model.rest_positions_np
    top = np.flatnonzero((np.arange(len(X)) >= n_a) & (X[:, 2] > X[:, 2].max() - 1e-9))
    model.constrain(top, "xy")  # B may not slide on the frictionless contact
    model.set_point_load(top)
    contact = ContactPenalty(model)
    solver = SolverXPBD(model, Config(iterations=2), contact=contact)
    F = 0.05  # [N] on a 4 x 4 mm face: 3.1 kPa
    control = model.control()
    control.set_point_force([0.0, 0.0, -F])
    a, b = moved(model, n_a, 0.9e-3), model.state()  # 0.1 mm apart, inside the skin
    dt = solver.stable_dt(a)
    for _ in range(2000):  # damped to rest (omega_1 of B on the contact ~ 5e3 rad/s)
        solver.step(a, b, control, dt, damping=2000.0)
        a, b = b, a
    assert np.abs(a.velocities()).max() < 1e-4  # at rest: 1e-4 m/s, 3e-9 m per step
    # Momentum balance of block B over one more step: the elastic constraints are
    # internal (their gradients sum to zero), so at rest B's contact impulses carry F.
    solver.step(a, b, control, dt, damping=2000.0)
    lam = solver.constraints[0].lam.numpy().astype(np.float64)
    assert np.all(lam >= 0.0)  # contact only pushes
    impulse_b = np.sum(model.node_mass_np[n_a:, None] * (b.velocities()[n_a:]
                                                         - a.velocities()[n_a:]), axis=0)
    assert abs(impulse_b[2]) <= 1e-3 * F * dt
    d = contact.distances(b)
    # Held apart, as by the penalty: every vertex outside the other block, within the
    # skin, the pressed area (4 x 4 mm, 16 or more vertices) in touch.
    assert d.min() > 0.0 and np.count_nonzero(d < contact.thickness) >= 16
    assert contact.penetration(b) == 0.0
    # The same contact as the explicit solver's, whose skin closes by p / kappa = 1.6 um
    # at this load: the XPBD state is within 1 um of the thickness too, where the
    # converged XPBD fixed point sits O(h^2) off the penalty equilibrium.
    assert contact.thickness - d.min() <= 1e-6
