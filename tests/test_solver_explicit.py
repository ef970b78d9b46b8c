"""The explicit solver (warpfinger.fem.solvers.explicit, kernels/fem.py) against closed forms.

Energy and forces (forces are minus the gradient of the discrete energy, both volumetric
options), homogeneous uniaxial tension against the compressible Yeoh closed form, the
stability limit of symplectic Euler, energy conservation without damping, clamps,
bitwise reproducibility, the run checks, and the slender cantilever against beam theory
with a measured convergence rate.

Tolerances use u = 2^-24 (float32 unit roundoff) times a count of roundings (Higham,
Accuracy and Stability of Numerical Algorithms, ch. 3), or the relaxation tolerance
where a run is relaxed to equilibrium, or the time step where one is integrated.
"""

import functools
import math

import numpy as np
import pytest
import warp as wp
from scipy.optimize import brentq

from warpfinger.kernels import fem
from warpfinger.fem.material import uniaxial_nominal_stress_compressible
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import DOF_ALL, build_model
from warpfinger.scene import load_scene
from warpfinger.fem.smoothing import edge_domains
from warpfinger.fem.solvers.explicit import DEFAULT_CFL, SimulationError, SolverExplicit
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.fem.solvers.stepping import Stepper

wp.init()
U32 = 2.0**-24  # float32 unit roundoff
NO_GRAVITY = "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"


def box(length_mm, width_mm, height_mm, h_mm, layers, *extra):
    """A box scene (cantilever scene with its geometry overridden), mesh, model, solver."""
    scene = load_scene("cantilever", [
        f"geometry.length_mm={length_mm}", f"geometry.width_mm={width_mm}",
        f"geometry.height_mm={height_mm}", f"clamp.length_mm={length_mm / 10}",
        f"sensors.length_mm={length_mm / 20}", f"mesh.max_size_mm={h_mm}",
        f"mesh.min_layers={layers}", *extra])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, mesh, model, SolverExplicit(model, scene.solver)


def yeoh_energy_f64(F, c10, c20, c30, K):
    """Split Yeoh energy density W(F) [Pa] in float64 (independent of the kernels)."""
    J = np.linalg.det(F)
    a = J ** (-2.0 / 3.0) * np.sum(F * F) - 3.0
    return c10 * a + c20 * a**2 + c30 * a**3 + 0.5 * K * (J - 1.0) ** 2


def elastic_energy_f64(model, x, volumetric, deviatoric="element"):
    """The discrete elastic energy [J] of ``compute_forces``, in float64 from positions x.

    sum_e V_e W_dev(F_e) (edge: sum_k V_k W_dev(F_k), F_k = sum_e w_ke F_e) + (nodal:
    sum_a V_a U(v_a / V_a); element: sum_e V_e U(J_e)), independent of the float32 kernels
    (whose I1b - 3 loses digits at small strain).
    """
    tets = model.mesh.tets
    X = model.rest_positions_np
    Dm = (X[tets[:, 1:]] - X[tets[:, :1]]).transpose(0, 2, 1)
    Ds = (x[tets[:, 1:]] - x[tets[:, :1]]).transpose(0, 2, 1)
    F = Ds @ np.linalg.inv(Dm)
    J = np.linalg.det(F)
    V = model.tet_rest_volume_np
    Fd, Vd = F, V
    if deviatoric == "edge":
        dom = edge_domains(tets, V)
        Fd, Vd = dom.average(F), dom.volume
    a = np.linalg.det(Fd) ** (-2.0 / 3.0) * np.sum(Fd * Fd, axis=(1, 2)) - 3.0
    energy = np.sum(Vd * (model.c10 * a + model.c20 * a**2 + model.c30 * a**3))
    if volumetric == "element":
        return energy + np.sum(V * 0.5 * model.bulk * (J - 1.0) ** 2)
    v_node = np.bincount(tets.ravel(), weights=np.repeat(J * V / 4, 4), minlength=len(X))
    V_node = np.bincount(tets.ravel(), weights=np.repeat(V / 4, 4), minlength=len(X))
    return energy + np.sum(V_node * 0.5 * model.bulk * (v_node / V_node - 1.0) ** 2)


def lowest_and_highest_omega(model, solver, iterations=300):
    """omega_max^2 = max eig M^-1 K at rest [rad/s], by power iteration on force differences."""
    X = model.rest_positions_np
    state = model.state()
    f0 = solver.compute_forces(state).numpy().astype(np.float64)
    free = (model.fixed_mask_np == 0)[:, None]
    v = np.random.default_rng(0).standard_normal(X.shape) * free
    eps, lam = 1e-7, 0.0
    for _ in range(iterations):
        v /= np.linalg.norm(v)
        state.set_positions(X + eps * v)
        Kv = -(solver.compute_forces(state).numpy().astype(np.float64) - f0) / eps
        w = Kv / model.node_mass_np[:, None] * free
        lam, v = float(np.sum(v * w)), w
    return math.sqrt(lam)


# --- Energy and forces -------------------------------------------------------------------


@pytest.mark.parametrize("deviatoric", ["edge", "element"])
@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_forces_are_minus_the_energy_gradient(volumetric, deviatoric):
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2, f'solver.volumetric="{volumetric}"',
                                     f'solver.deviatoric="{deviatoric}"')
    rng = np.random.default_rng(4)
    # Random 0.1 mm jiggle on 1.25 mm cells: J from 0.3 to 1.5, no element inverted.
    x = model.rest_positions_np + 0.1e-3 * rng.standard_normal(model.rest_positions_np.shape)
    state = model.state(requires_grad=True)
    state.set_positions(x)
    solver.check(state, 0, 0.0)
    f = solver.compute_forces(state).numpy().astype(np.float64)

    T, N = model.tet_count, model.node_count
    e_tet = wp.zeros(T, dtype=float, requires_grad=True)
    e_node = wp.zeros(N, dtype=float, requires_grad=True)
    volume = wp.zeros(N, dtype=float, requires_grad=True)
    nodal = int(volumetric == "nodal")
    edge = deviatoric == "edge"
    if edge:
        D = solver.domains.edge_count
        edge_F = wp.zeros(D, dtype=wp.mat33, requires_grad=True)
        e_edge = wp.zeros(D, dtype=float, requires_grad=True)
    c = (0.0, 0.0, 0.0) if edge else (model.c10, model.c20, model.c30)
    with wp.Tape() as tape:
        wp.launch(fem.tet_energy_kernel, dim=T,
                  inputs=[state.particle_q, state.particle_q_lo, model.tet_indices,
                          model.tet_dm_inv, model.tet_rest_volume, *c, model.bulk, nodal],
                  outputs=[e_tet])
        if edge:
            wp.launch(fem.tet_gradient_scatter_kernel, dim=T,
                      inputs=[state.particle_q, state.particle_q_lo, model.tet_indices,
                              model.tet_dm_inv, solver.forces.tet_edges,
                              solver.forces.edge_weight, 0],
                      outputs=[edge_F, volume])
            wp.launch(fem.edge_energy_kernel, dim=D,
                      inputs=[edge_F, solver.forces.edge_volume, model.c10, model.c20,
                              model.c30],
                      outputs=[e_edge])
        if nodal:
            wp.launch(fem.tet_volume_scatter_kernel, dim=T,
                      inputs=[state.particle_q, state.particle_q_lo, model.tet_indices],
                      outputs=[volume])
            wp.launch(fem.node_volume_energy_kernel, dim=N,
                      inputs=[volume, model.node_rest_volume, model.bulk], outputs=[e_node])
    grads = {e_tet: wp.ones(T, dtype=float)}
    if nodal:
        grads[e_node] = wp.ones(N, dtype=float)
    if edge:
        grads[e_edge] = wp.ones(D, dtype=float)
    tape.backward(grads=grads)
    grad = state.particle_q.grad.numpy().astype(np.float64)
    # Reference: f = -dE/dx, E = sum_e V_e W_dev(F_e) + (nodal: sum_a V_a U(J_a);
    # element: sum_e V_e U(J_e)). Both sides are float32 evaluations of ~100
    # operations per element, <= 24 elements per node: 100 * 24 * u = 1.4e-4.
    assert np.max(np.abs(f + grad)) <= 100 * 24 * U32 * np.max(np.abs(f))
    assert np.max(np.abs(f)) > 1e-3  # a deformed state with real forces [N]
    # Independent check: central differences of the float64 energy. Step 1e-8 m: the
    # truncation error ~ h^2 d3E is far below the float32 force error, the rounding
    # error ~ 1e-16 E / h is about 1e-10 N.
    x = state.positions()
    for a, i in zip(rng.integers(0, N, 12), rng.integers(0, 3, 12)):
        step = np.zeros_like(x)
        step[a, i] = 1e-8
        dE = (elastic_energy_f64(model, x + step, volumetric, deviatoric)
              - elastic_energy_f64(model, x - step, volumetric, deviatoric)) / 2e-8
        assert -dE == pytest.approx(f[a, i], abs=100 * 24 * U32 * np.max(np.abs(f)))


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_homogeneous_energy_is_volume_times_density(volumetric):
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2, f'solver.volumetric="{volumetric}"')
    F = np.array([[1.3, 0.2, 0.0], [-0.1, 0.9, 0.15], [0.05, 0.0, 1.1]])
    state = model.state()
    state.set_positions(model.rest_positions_np @ F.T)
    energy = solver.energies(state)["elastic"]
    V = model.tet_rest_volume_np.sum()
    # Reference: homogeneous F gives J_a = J_e = det F at every node and element, so
    # E = V W(F) for both options. float32 W: F from ~9 products and sums, I1b and J^-2/3
    # ~15 more, a = I1b - 3 = 0.15 amplifies by 3 / 0.15 = 20: <= 50 u relative.
    m = scene.material
    expected = V * yeoh_energy_f64(F, m.c10, m.c20, m.c30, m.bulk)
    assert energy == pytest.approx(expected, rel=50 * U32)
    # ... and the float64 reimplementation used below agrees to float64 rounding.
    assert elastic_energy_f64(model, state.positions(), volumetric) == pytest.approx(
        expected, rel=1e-12)


def test_rigid_motion_produces_no_elastic_force():
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    q, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))
    state = model.state()
    state.set_positions(model.rest_positions_np @ R.T + 0.05)
    f = solver.compute_forces(state).numpy()
    # Reference: W(R) = 0 and P(R) = 0 (frame indifference). Rounding of the rotated
    # coordinates (~u |x|) over edges h = 1.25 mm gives strains ~ u |x| / h, stresses
    # ~ K u |x| / h on faces ~ h^2: nodal forces <= 24 K u |x| h.
    bound = 24 * model.bulk * U32 * 0.07 * 1.25e-3
    assert np.max(np.abs(f)) <= bound


# --- Homogeneous uniaxial tension --------------------------------------------------------


@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_uniaxial_tension_matches_compressible_closed_form(volumetric):
    # One 10 mm cube (2 x 2 x 2 cells, 48 tets), symmetry constraints: x held on x = 0
    # and (prescribed) on x = L, y on y = 0, z on z = 0; the faces y = L and z = L are
    # free. The exact solution is homogeneous, F = diag(lam, lt, lt), which linear tets
    # (and both volumetric options: J_a = J_e = J) represent exactly.
    L = 10e-3
    scene, mesh, model, solver = box(10, 10, 10, 5, 2, NO_GRAVITY,
                                     f'solver.volumetric="{volumetric}"')
    X = model.rest_positions_np
    model.free_constraints()
    end = np.flatnonzero(np.abs(X[:, 0] - L) < 1e-9)
    model.constrain(np.flatnonzero(np.abs(X[:, 0]) < 1e-9), "x")
    model.constrain(end, "x")
    model.constrain(np.flatnonzero(np.abs(X[:, 1]) < 1e-9), "y")
    model.constrain(np.flatnonzero(np.abs(X[:, 2]) < 1e-9), "z")
    side = np.flatnonzero(np.abs(X[:, 1] - L) < 1e-9)
    state, control = model.state(), model.control()
    m = scene.material
    for lam in (1.25, 1.5, 2.0, 2.5, 3.0):
        target = X.copy()
        target[:, 0] *= lam
        control.set_target(target)
        result = solver.relax(state, control, tol=1e-6)
        assert result.converged
        f = solver.compute_forces(state).numpy().astype(np.float64)
        P11 = -f[end, 0].sum() / (L * L)  # reaction on the pulled face / rest area
        lt = state.positions()[side, 1].mean() / L
        P_ref, lt_ref = uniaxial_nominal_stress_compressible(lam, m.c10, m.c20, m.c30, m.bulk)
        # Reference: P11 = 2 W1 J^(-2/3) (lam^2 - lt^2) / lam with P22(lam, lt) = 0
        # (warpfinger.fem.material). Relaxed to 1e-6; checked to 1e-3.
        assert P11 == pytest.approx(P_ref, rel=1e-3)
        assert lt == pytest.approx(lt_ref, rel=1e-4)
        # Homogeneous: every node where F X puts it.
        x = state.positions()
        assert np.max(np.abs(x - X * [lam, lt_ref, lt_ref])) < 1e-4 * L


# --- Time stepping -----------------------------------------------------------------------


def test_symplectic_euler_is_stable_below_two_over_omega_max_only():
    scene, mesh, model, solver = box(20, 5, 5, 2.5, 2, NO_GRAVITY)
    omega = lowest_and_highest_omega(model, solver)
    # CFL estimate vs the exact limit at rest: measured 2 / omega_max >= 1.17 min l/c with
    # the nodal volume on the project's meshes (VALIDATION.md, "Explicit solver: time step
    # against the stability limit"); the default safety 0.75 then takes at most
    # 0.75 / 1.17 = 0.64 of the limit.
    assert solver.cfl_safety == DEFAULT_CFL["nodal"] == 0.75
    assert solver.stable_dt(model.state()) <= 0.75 / 1.17 * 2.0 / omega
    rng = np.random.default_rng(6)

    def amplitude_after(dt, steps=100):
        a, b, control = model.state(), model.state(), model.control()
        a.set_positions(model.rest_positions_np + 1e-6 * rng.standard_normal((model.node_count, 3)))
        for _ in range(steps):
            solver.step(a, b, control, dt, damping=0.0)
            a, b = b, a
        return np.max(np.abs(a.positions() - model.rest_positions_np))

    # Reference: v+ = v - dt w^2 x, x+ = x + dt v+ has eigenvalues lambda with
    # lambda + 1/lambda = 2 - (w dt)^2: |lambda| = 1 for w dt < 2, and at w dt = 2.1
    # lambda = -1.88, so 100 steps grow the top mode by 1.88^100 = 1e27.
    assert amplitude_after(0.95 * 2.0 / omega) < 1e-4
    grown = amplitude_after(1.05 * 2.0 / omega)
    assert not grown < 1e-2  # > 1e-2 m, or no longer finite


def test_stable_dt_follows_the_deformation():
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    state = model.state()
    dt0 = solver.stable_dt(state)
    # Uniform scaling x = s X: altitudes scale by s, I1b (so mu_eff) is unchanged:
    # dt(s X) = s dt(X).
    state.set_positions(0.5 * model.rest_positions_np)
    assert solver.stable_dt(state) == pytest.approx(0.5 * dt0, rel=20 * U32)
    # Uniform scaling leaves dI1b/dF = J^(-2/3) (2 F - (2/3) I1 F^-T) zero (F = s I), so the
    # W'' term of the estimate vanishes there. Isochoric stretch F = diag(l, 1/sqrt l,
    # 1/sqrt l): altitudes change, the tangent shear modulus rises with I1b and the W''
    # term appears; the estimate must follow all three:
    # dt_e^-2 = (c / l_e)^2 + W'' |g|^2 max_a |grad lambda_a|^2 / rho (rest gradients).
    l = 2.0
    F = np.diag([l, l**-0.5, l**-0.5])
    state.set_positions(model.rest_positions_np @ F.T)
    X = state.positions()
    tets = mesh.tets
    e = X[tets[:, 1:]] - X[tets[:, :1]]
    v6 = np.linalg.det(e)
    faces = [np.cross(e[:, 0], e[:, 1]), np.cross(e[:, 1], e[:, 2]), np.cross(e[:, 2], e[:, 0]),
             np.cross(e[:, 1] - e[:, 0], e[:, 2] - e[:, 0])]
    altitude = v6 / np.max([np.linalg.norm(a, axis=1) for a in faces], axis=0)
    m = scene.material
    a = l**2 + 2 / l - 3
    mu = 2 * (m.c10 + 2 * m.c20 * a + 3 * m.c30 * a**2)
    c2 = (m.bulk + 4 / 3 * mu) / m.density
    g = 2 * F - (2 / 3) * (l**2 + 2 / l) * np.linalg.inv(F).T
    w2g2 = (2 * m.c20 + 6 * m.c30 * a) * np.sum(g * g)
    rest = model.rest_positions_np
    dm = np.transpose(rest[tets[:, 1:]] - rest[tets[:, :1]], (0, 2, 1))   # edges as columns
    grad = np.linalg.inv(dm)   # its rows: grad lambda_1..3
    grad = np.concatenate([grad, -grad.sum(axis=1, keepdims=True)], axis=1)
    grad2 = np.max(np.sum(grad * grad, axis=2), axis=1)
    expected = solver.cfl_safety * np.min(1 / np.sqrt(c2 / altitude**2 + w2g2 * grad2 / m.density))
    assert w2g2 > 0.1 * mu   # the term matters at this stretch
    assert solver.stable_dt(state) == pytest.approx(expected, rel=1e-5)


def test_undamped_energy_error_is_bounded_and_shrinks_with_dt():
    # Coarse cantilever swinging under full gravity from an initial bending velocity.
    scene, mesh, model, solver = box(118, 10, 5, 2.5, 2,
                                     "gravity.acceleration_m_s2=[0.0, 0.0, -9.81]",
                                     "clamp.length_mm=12.0")
    X = model.rest_positions_np
    xi = np.clip((X[:, 0] - 0.012) / 0.106, 0.0, None)
    v0 = np.zeros_like(X)
    v0[:, 2] = 2.0 * xi**2  # [m/s], tip 2 m/s upward
    duration = 0.02  # [s], ~ 1/8 of the lowest period on this mesh
    dt0 = solver.stable_dt(model.state())
    g = np.array(model.gravity, dtype=np.float64)

    def energy_error(dt):
        """max |E_n - E_first| / max kinetic energy over the run."""
        a, b, control = model.state(), model.state(), model.control()
        a.particle_qd.assign(v0.astype(np.float32))
        total, kinetic = [], []
        v_prev = a.velocities()
        every = int(round(25 * dt0 / dt))
        for n in range(int(round(duration / dt))):
            solver.step(a, b, control, dt, damping=0.0)
            if n % every == 0 and n > 0:
                # Symplectic Euler is leapfrog with v_{n+1} = v_{n+1/2}; the velocity at
                # x_n is (v_{n-1/2} + v_{n+1/2}) / 2. Energies in float64 from x_n.
                x = a.positions()
                v_mid = 0.5 * (v_prev + b.velocities())
                t = 0.5 * np.sum(model.node_mass_np[:, None] * v_mid**2)
                total.append(elastic_energy_f64(model, x, "nodal", solver.deviatoric)
                             - np.sum(model.node_mass_np * (x @ g)) + t)
                kinetic.append(t)
            v_prev = b.velocities()
            a, b = b, a
        return np.max(np.abs(np.array(total) - total[0])) / max(kinetic)

    e1, e2 = energy_error(dt0), energy_error(dt0 / 2)
    # Reference: leapfrog conserves a modified energy H + O(dt^2): the error of H is
    # bounded (no drift; measured 1.7e-6 over 900 steps) and falls by 4 when dt halves
    # (measured 4.1). float32 velocities put a floor of ~ 2e-7 (u of the kinetic
    # energy, measured at dt0 / 4), hence 2.5 rather than 4.
    assert e1 < 1e-4
    assert e2 < e1 / 2.5


def test_frame_ends_exactly_and_matches_manual_steps():
    # The stepping loop (warpfinger.fem.solvers.stepping) takes a frame in equal substeps,
    # the fewest below the stable-step estimate at its start, loads set at each midpoint.
    scene, mesh, model, solver = box(20, 5, 5, 2.5, 2)
    control = model.control()
    dt = solver.stable_dt(model.state())
    duration = 10.5 * dt  # ten and a half estimated steps: 11 substeps of duration / 11

    def ramp(t, c):
        c.set_point_force([0.0, 0.0, -1e-3 * t / duration])

    model.set_point_load(np.flatnonzero(model.rest_positions_np[:, 0] > 0.0199))
    stepper = Stepper(solver, control, on_load=ramp)
    a, b = stepper.frame(model.state(), model.state(), duration)
    # Reference: n = ceil(10.5) = 11 steps of h = duration / 11 < dt, and t = duration
    # exactly at the end (the estimate is refreshed after 10 steps; this small load does
    # not lower it below h, so the plan holds).
    assert stepper.step == 11 and stepper.time == duration and stepper.replans == 0
    assert stepper.dt_min == stepper.dt_max == duration / 11
    c, d, t, h = model.state(), model.state(), 0.0, duration / 11
    for _ in range(11):
        ramp(t + 0.5 * h, control)
        solver.step(c, d, control, h)
        c, d, t = d, c, t + h
    assert np.array_equal(a.particle_q.numpy(), c.particle_q.numpy())
    # advance() is the same loop, one frame.
    e, f, t_end, n = solver.advance(model.state(), model.state(), control, duration,
                                    on_step=ramp)
    assert n == 11 and t_end == duration
    assert np.array_equal(e.particle_q.numpy(), c.particle_q.numpy())


def test_clamped_nodes_never_move():
    scene = load_scene("pneunet")
    model = build_model(scene, build_mesh(scene, max_size=6e-3))
    solver = SolverExplicit(model, scene.solver)
    a, b, control = model.state(), model.state(), model.control()
    control.set_pressure(19e3)   # at once: the walls stretch fast, dt follows (stepping)
    a, b, _, steps = solver.advance(a, b, control, 1e-3)
    assert steps > 100
    fixed = model.fixed_mask_np == DOF_ALL
    assert fixed.sum() == len(model.mesh.fixed_nodes) > 0
    # Reference: x = X and v = 0 on clamped nodes, bit for bit.
    assert np.array_equal(a.particle_q.numpy()[fixed], model.rest_positions.numpy()[fixed])
    assert not a.particle_q_lo.numpy()[fixed].any() and not a.particle_qd.numpy()[fixed].any()
    assert np.max(np.abs(a.positions() - model.rest_positions_np)) > 1e-4  # the rest moved


def test_frame_refreshes_the_step_faster_while_a_sudden_load_deforms_the_body():
    scene = load_scene("pneunet")
    model = build_model(scene, build_mesh(scene, max_size=6e-3))

    def shock(solver):
        a, b, control = model.state(), model.state(), model.control()
        control.set_pressure(19e3)   # at once, from rest
        stepper = Stepper(solver, control)
        a, b = stepper.frame(a, b, 2e-3)   # one frame: planned at rest
        return a, stepper

    # The stable-step estimate of the coarse finger falls 7 % in the first 10 steps of this
    # load and about 3 times within 100: refreshed only every 100 steps, the step taken
    # near the end of the first interval is above the limit and the run blows up ...
    fixed = SolverExplicit(model, scene.solver)
    fixed.dt_refresh_min_steps = fixed.dt_refresh_steps
    with pytest.raises(SimulationError, match="non-finite|inverted|speed"):
        shock(fixed)
    # ... while the adaptive interval (halved while the estimate falls by more than 5 %
    # per interval, from 10 steps at the start), re-planning the rest of the frame below
    # each lower estimate, keeps it below the limit.
    adaptive = SolverExplicit(model, scene.solver)
    a, stepper = shock(adaptive)
    assert np.isfinite(a.positions()).all() and stepper.step > 200
    assert stepper.replans > 0 and stepper.dt_min < stepper.dt_max / 2
    assert adaptive.dt_refresh_min_steps <= stepper.interval <= adaptive.dt_refresh_steps


def test_same_scene_twice_gives_bit_identical_positions():
    def run():
        scene = load_scene("pneunet")
        model = build_model(scene, build_mesh(scene, max_size=6e-3))
        solver = SolverExplicit(model, scene.solver)
        a, b, control = model.state(), model.state(), model.control()
        a, b, _, _ = solver.advance(a, b, control, 1e-3,
                                    on_step=lambda t, c: c.set_pressure(19e3 * t / 1e-3))
        return a.particle_q.numpy().copy(), a.particle_q_lo.numpy().copy()

    (q1, lo1), (q2, lo2) = run(), run()
    assert np.isfinite(q1).all()
    # CPU kernels run serially, so every atomic sum happens in the same order.
    assert q1.tobytes() == q2.tobytes() and lo1.tobytes() == lo2.tobytes()


# --- Checks ------------------------------------------------------------------------------


def test_check_reports_an_inverted_element():
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    state = model.state()
    x = model.rest_positions_np.copy()
    e = 7
    a, b, c, d = mesh.tets[e]
    x[a] = x[b] + x[c] + x[d] - 2 * x[a]  # reflect node a through the opposite side
    state.set_positions(x)
    with pytest.raises(SimulationError) as info:
        solver.check(state, step=12, time=3.5e-4)
    err = info.value
    assert err.step == 12 and err.time == 3.5e-4
    assert err.element is not None and err.element <= e
    v = np.linalg.det((x[mesh.tets[err.element, 1:]] - x[mesh.tets[err.element, 0]]).T) / 6
    J = v / model.tet_rest_volume_np[err.element]
    assert J <= 0
    assert f"step 12, t = 0.00035 s: element {err.element} inverted (J = {J:.4g}). Hint:" \
        in str(err)


def test_check_reports_non_finite_and_runaway_nodes():
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    state = model.state()
    v = np.zeros((model.node_count, 3), dtype=np.float32)
    v[5] = [2 * solver.max_speed, 0, 0]
    state.particle_qd.assign(v)
    with pytest.raises(SimulationError, match="node 5 moves at") as info:
        solver.check(state, 1, 1e-5)
    assert info.value.node == 5
    v[3] = [np.nan, 0, 0]
    state.particle_qd.assign(v)
    with pytest.raises(SimulationError, match="node 3 has a non-finite") as info:
        solver.check(state, 1, 1e-5)
    assert info.value.node == 3
    solver.check(model.state(), 0, 0.0)  # the rest state passes


def test_blow_up_names_where_it_began_from_the_last_check_that_passed():
    """A check every 100 steps sees a blow-up after it has spread: the lowest numbered
    non-finite node is then anywhere. The error also names the most compressed element of
    the last state that passed a check, which is where the trouble was growing."""
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    x = model.rest_positions_np.copy()
    free = np.where(model.fixed_mask_np == 0)[0]
    k = int(free[-1])                      # a high-numbered free node
    star = np.where((mesh.tets == k).any(axis=1))[0]
    centre = x[mesh.tets[star]].mean(axis=(0, 1))
    x[k] += 0.3 * (centre - x[k])          # pushed into its star: J < 1 only there
    good = model.state()
    good.set_positions(x)
    solver.check(good, step=100, time=1e-3)    # passes, and is remembered
    bad = model.state()
    y = x.copy()
    y[:3] = np.nan                         # the spread: the lowest nodes non-finite
    bad.set_positions(y)
    with pytest.raises(SimulationError) as info:
        solver.check(bad, step=200, time=2e-3)
    err = info.value
    assert err.node == 0                   # the lowest non-finite node, far from k
    assert err.suspect in set(star)        # the last good state's most compressed element
    xs = x[mesh.tets[err.suspect]]
    J = np.linalg.det((xs[1:] - xs[0]).T) / 6 / model.tet_rest_volume_np[err.suspect]
    assert J < 1.0
    assert (f"at the last check that passed (step 100, t = 0.001 s) the most compressed "
            f"element was {err.suspect} (J = {J:.4g}" in str(err))


# --- Loads -------------------------------------------------------------------------------


def test_point_load_acts_at_the_material_point():
    scene, mesh, model, solver = box(10, 5, 5, 2.5, 2)
    point = np.array([[7.3e-3, 1.9e-3, 3.1e-3]])
    model.set_point_load_at(point)
    weights = model.load_weights.numpy().astype(np.float64)
    nodes = model.load_nodes.numpy()
    # Reference: barycentric weights sum to 1 and reproduce the point (linear tets).
    assert weights.sum() == pytest.approx(1.0, abs=4 * U32)
    assert np.allclose(weights @ model.rest_positions_np[nodes], point[0], atol=1e-9)
    control = model.control()
    control.set_point_force([0.0, 0.0, -2e-3])
    f = solver.compute_forces(model.state(), control, elastic=False).numpy()
    assert np.allclose(f.sum(axis=0), [0, 0, -2e-3], atol=4 * U32 * 2e-3)


# --- The slender cantilever against beam theory -----------------------------------------
#
# Reference (docs/geometry.md, "A verification beam"): L = 106 mm free, W = 10 mm, H = 5 mm,
# q = rho g W H, E = 2 mu0 (1 + nu), I = W H^3 / 12, G = mu0, kappa = 5/6:
#     delta_EB = q L^4 / (8 E I),   delta_T = delta_EB + q L^2 / (2 kappa G W H)
# (shear adds 0.27 % here). Tip deflection = mean z-displacement of the end face x = 118 mm.
#
# Measured with this code (relax(tol=1e-3), g = 0.005 m/s^2, nu = 0.49; cells are cubes of
# h, min_layers = H / h), delta / delta_T; CPU seconds on one core:
#
#     h [mm]   layers  tets    nodal    element   (nodal relax: steps, s)
#     5.0      1       300     0.2387   0.0291    (25k, 1)
#     2.5      2       2304    0.5981   0.0951    (66k, 13)
#     1.667    3       7776    0.7539   0.1800    (117k, 90)
#     1.25     4       18240   0.8390   0.2701    (163k, 200-320; the scene default)
#     1.0      5       35400   0.8825   -         (205k, 550)
#
# Nodal errors 1 - delta / delta_T: 0.402, 0.246, 0.161, 0.118; local orders
# log(e1/e2)/log(h1/h2) = 1.21, 1.47, 1.41. A three-point fit delta = delta_0 - C h^p
# through h = 1.667, 1.25, 1.0 gives p = 1.62 and delta_0 = 0.982 delta_T: the converged
# 3D beam is 1.8 % stiffer than Timoshenko (the clamp also holds the root section's
# Poisson contraction), inside the 3 % the beam check asks for. The default mesh is 16 %
# too stiff; linear tets are stiff in bending (constant strain through few layers: at
# nu = 0 the 2-layer mesh gives 0.646), which the nodal volume scheme does not change
# and the element option makes far worse (volumetric locking). Deflection is linear in g
# to 3e-4 between g = 0.0005 and 0.05 on the 2.5 mm mesh, so float32 force noise (see
# SolverExplicit.relax) does not bias it. The tests below solve by Newton (SolverStatic,
# the same equations; 0.8392 at 1.25 mm, 0.8827 at 1.0 mm, p = 1.61, delta_0 = 0.983
# delta_T), seconds per mesh.


@functools.lru_cache(maxsize=None)
def cantilever_deflection(h_mm, volumetric, deviatoric="element"):
    """Static tip deflection [m] of the cantilever scene meshed at h_mm, and the scene.

    Solved by Newton (``SolverStatic``): the same discrete equations as ``relax`` (equal
    to 2e-4 of the deflection, tests/test_solver_static.py) in seconds instead of minutes.
    """
    layers = round(5.0 / h_mm)
    scene = load_scene("cantilever", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                      f'solver.volumetric="{volumetric}"',
                                      f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    state = model.state()
    result = SolverStatic(model, scene.solver).solve(state, model.control(), tol=1e-6)
    assert result.converged
    tip = np.abs(model.rest_positions_np[:, 0] - scene.geometry.length) < 1e-9
    return -np.mean(state.positions()[tip, 2] - model.rest_positions_np[tip, 2]), scene


def beam_theory(scene):
    g, m = scene.geometry, scene.material
    L, W, H = g.length - scene.clamp.length, g.width, g.height
    q = m.density * abs(scene.gravity.acceleration[2]) * W * H
    E = 2.0 * m.mu * (1.0 + m.poisson_ratio)
    delta_eb = q * L**4 / (8.0 * E * (W * H**3 / 12.0))
    return delta_eb, delta_eb + q * L**2 / (2.0 * (5.0 / 6.0) * m.mu * W * H)


@pytest.mark.slow
def test_cantilever_nodal_converges_to_beam_theory():
    hs = (2.5, 5.0 / 3.0)
    deltas = [cantilever_deflection(h, "nodal") for h in hs]
    scene = deltas[0][1]
    delta_eb, delta_t = beam_theory(scene)
    assert delta_eb / (scene.geometry.length - scene.clamp.length) == pytest.approx(4e-3, rel=0.1)
    (d1, _), (d2, _) = deltas
    e1, e2 = 1 - d1 / delta_t, 1 - d2 / delta_t
    rate = math.log(e1 / e2) / math.log(hs[0] / hs[1])
    # Convergence from below (linear elements are too stiff) at an order between 1 and 2:
    # measured 1.21 here, 1.4 - 1.6 on the finer meshes of the table.
    assert 0 < e2 < e1
    assert 1.0 <= rate <= 2.0
    # Richardson extrapolation from the two meshes, delta_0 = d2 + (d2 - d1) / (r^p - 1),
    # r = h1 / h2, is a lower bound with p = 2 (the optimal order of linear elements, above
    # every observed one) and an upper bound with p = 1; beam theory must lie between them.
    r = hs[0] / hs[1]
    assert d2 + (d2 - d1) / (r**2 - 1) < delta_t < d2 + (d2 - d1) / (r - 1)
    # Regression against the table above (relax tolerance 1e-3 on the deflection).
    assert d1 / delta_t == pytest.approx(0.5981, abs=3e-3)
    assert d2 / delta_t == pytest.approx(0.7538, abs=3e-3)


@pytest.mark.slow
def test_cantilever_element_option_locks():
    nodal, scene = cantilever_deflection(2.5, "nodal")
    element, _ = cantilever_deflection(2.5, "element")
    delta_t = beam_theory(scene)[1]
    # At nu = 0.49 one volume constraint per tet (about 5 per node) locks: the element
    # option deflects a sixth of the nodal one on the same mesh (0.095 vs 0.598 of
    # delta_T), and its error shrinks far more slowly (0.82 at h = 1.667 mm).
    assert element < 0.25 * nodal
    assert element / delta_t == pytest.approx(0.0951, abs=3e-3)


@pytest.mark.slow
def test_cantilever_nodal_richardson_limit_matches_beam_theory():
    hs = (5.0 / 3.0, 1.25, 1.0)
    d = [cantilever_deflection(h, "nodal")[0] for h in hs]
    delta_t = beam_theory(cantilever_deflection(hs[0], "nodal")[1])[1]
    # delta(h) = delta_0 - C h^p through three meshes: solve for p, then delta_0.
    ratio = (d[1] - d[0]) / (d[2] - d[1])
    p = brentq(lambda p: (hs[0]**p - hs[1]**p) / (hs[1]**p - hs[2]**p) - ratio, 0.5, 4.0)
    delta_0 = d[2] + (d[2] - d[1]) / ((hs[1] / hs[2]) ** p - 1)
    # Measured p = 1.62, delta_0 = 0.982 delta_T (see the table above).
    assert 1.2 < p < 2.2
    assert delta_0 == pytest.approx(delta_t, rel=0.03)


@pytest.mark.slow
def test_cantilever_edge_smoothed_meets_beam_theory_at_the_default_mesh():
    # The edge-smoothed deviatoric strain with the nodal volume, at three meshes.
    # Measured delta / delta_T: 0.9487, 0.9710, 0.9804 at h = 2.5, 1.667, 1.25 mm (and
    # 0.9790 at 0.833 mm, VALIDATION.md), against 0.598, 0.754, 0.839 for plain tets.
    hs = (2.5, 5.0 / 3.0, 1.25)
    runs = [cantilever_deflection(h, "nodal", "edge") for h in hs]
    delta_t = beam_theory(runs[0][1])[1]
    errors = [1 - d / delta_t for d, _ in runs]
    # Reference: delta_T (Timoshenko). Converges from below, monotonically, and at the
    # scene's default mesh (1.25 mm, 4 layers) lies within 3 %; the converged
    # 3D beam itself is 1.7 % stiffer than Timoshenko (the plain-tet Richardson limit
    # 0.983 delta_T, test above), so 3 % leaves 1.3 % for the discretisation.
    assert errors[0] > errors[1] > errors[2] > 0
    assert errors[2] <= 0.03
    # Strictly better than the plain element on every mesh (softer, test_smoothing.py),
    # and better at 4 layers than the plain element at 6 (0.9185 at 0.833 mm).
    for h, (d, _) in zip(hs, runs):
        assert d > cantilever_deflection(h, "nodal", "element")[0]
    assert runs[2][0] / delta_t > 0.9185
    # With the element volume term the edge scheme locks as the plain element does.
    locked, _ = cantilever_deflection(2.5, "element", "edge")
    assert locked < 0.25 * runs[0][0]
