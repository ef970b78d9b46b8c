"""The Newton static solver (warpfinger.fem.solvers.static) against derivatives and the relaxation.

Its tangent is checked against central differences of its residual, its residual against
central differences of its energy, its residual against the Warp force kernels, and its
equilibria against ``SolverExplicit.relax`` on the cantilever, the coarse finger and two
blocks in contact. Tolerances: a central difference of step eps has truncation error
(eps |v| / h)^2 relative (h the element size) plus rounding u / eps relative (u = 2^-53
times the sum's magnitude); the relaxation's tip error is bounded by its tolerance.
"""

import numpy as np
import pytest
import warp as wp

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SimulationError, SolverExplicit
from warpfinger.fem.solvers.static import SolverStatic

wp.init()


def coarse_finger(volumetric="nodal", contact=False, deviatoric="auto"):
    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   f"contact.enabled={str(contact).lower()}",
                                   f'solver.volumetric="{volumetric}"',
                                   f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh)


def perturbed(mesh, scale=1e-4, seed=0):
    rng = np.random.default_rng(seed)
    return mesh.points + scale * rng.standard_normal(mesh.points.shape)


@pytest.mark.parametrize("deviatoric", ["edge", "element"])
@pytest.mark.parametrize("volumetric", ["nodal", "element"])
@pytest.mark.parametrize("pressure", [0.0, 3.0e3])
def test_tangent_is_the_derivative_of_the_residual(volumetric, pressure, deviatoric):
    scene, mesh, model = coarse_finger(volumetric, deviatoric=deviatoric)
    solver = SolverStatic(model, scene.solver)
    solver.ref.fixed[:] = False  # every component, the clamp's too
    x = perturbed(mesh)
    rng = np.random.default_rng(1)
    v = rng.standard_normal(x.shape)
    f0 = np.zeros_like(x)
    eps = 1e-7  # [m]: eps |v|_node / h = 2e-7 / 8e-3, truncation about 1e-9
    fd = -(solver.residual(x + eps * v, pressure, f0)
           - solver.residual(x - eps * v, pressure, f0)) / (2 * eps)
    kv = (solver.tangent(x, pressure) @ v.ravel()).reshape(x.shape)
    # Reference: K v = -dr/dx v. Rounding: u |r| / eps with |r| / |K v| about h / |v|:
    # 1e-16 * 8e-3 / 1e-7 ~ 1e-11; truncation 1e-9. Measured 4e-9 to 7e-9.
    assert np.linalg.norm(kv - fd) <= 1e-7 * np.linalg.norm(fd)
    assert np.abs(solver.tangent(x, pressure) - solver.tangent(x, pressure).T).max() \
        <= 1e-12 * np.abs(kv).max() or pressure != 0.0  # symmetric without pressure


@pytest.mark.parametrize("deviatoric", ["edge", "element"])
@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_residual_is_minus_the_energy_gradient(volumetric, deviatoric):
    scene, mesh, model = coarse_finger(volumetric, deviatoric=deviatoric)
    solver = SolverStatic(model, scene.solver)
    pressure, f_const = solver._loads(model.control())
    x = perturbed(mesh)
    rng = np.random.default_rng(2)
    for p in (0.0, 3.0e3):
        v = rng.standard_normal(x.shape)
        v[solver.ref.fixed] = 0.0
        exact = float(np.sum(solver.residual(x, p, f_const) * v))
        errors = []
        for eps in (1e-6, 1e-7):
            fd = -(solver.energy(x + eps * v, p, f_const)
                   - solver.energy(x - eps * v, p, f_const)) / (2 * eps)
            errors.append(abs(fd - exact) / abs(exact))
        # Reference: r = -dPi/dx, so the central difference converges to r . v as eps^2
        # (measured 1.9e-5 -> 1.9e-7 over a decade): an inconsistent term would leave a
        # floor. A hundred times smaller per decade, with 30 % slack, down to the floor the
        # model itself has: the element volume term uses V_e and Dm^-1 rounded to float32
        # separately, so d(V_e U(J))/dx and its force differ by a few u32 = 2^-24
        # (measured 1e-7).
        assert errors[1] <= 0.013 * errors[0] + 4 * 2.0**-24
        assert errors[1] <= 1e-6


def test_residual_matches_the_warp_forces():
    scene, mesh, model = coarse_finger()
    static = SolverStatic(model, scene.solver)
    explicit = SolverExplicit(model, scene.solver)
    state, control = model.state(), model.control()
    x = perturbed(mesh)
    state.set_positions(x)
    control.set_pressure(5.0e3)
    explicit.compute_forces(state, control)
    pressure, f_const = static._loads(control)
    r = static.residual(x, pressure, f_const)
    f = state.particle_f.numpy().astype(np.float64) + f_const
    f[static.ref.fixed] = 0.0
    # Reference: the same formulas in float32: |f32 - f64| <= a few u32 times the sum of
    # the magnitudes of the terms (bulk stress dominates: K |grad v| per node).
    assert np.abs(f - r).max() <= 1e-4 * np.abs(r).max()


def test_newton_equals_relax_on_the_cantilever():
    scene = load_scene("cantilever", ["mesh.max_size_mm=5", "mesh.min_layers=1"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    a, b = model.state(), model.state()
    control = model.control()
    relax = SolverExplicit(model, scene.solver).relax(a, control, tol=1e-4)
    result = SolverStatic(model, scene.solver).solve(b, control, tol=1e-6)
    # The float64 residual floor of this beam is about 1e-7 of its nodal weight (forces of
    # K h^2 |F| u64 = 7e-14 N against m g = 7e-7 N).
    assert relax.converged and result.converged and result.residual <= 1e-6
    tip = np.abs(mesh.points[:, 0] - scene.geometry.length) < 1e-9
    da = (a.positions() - mesh.points)[tip, 2].mean()
    db = (b.positions() - mesh.points)[tip, 2].mean()
    # Reference: relax's remaining error is bounded by its tolerance (measured 0.5 tol on
    # this beam); Newton's by its residual 1e-8 over the beam's stiffness. 2 tol.
    assert da == pytest.approx(db, rel=2e-4)


def test_newton_equals_relax_on_the_coarse_finger():
    scene, mesh, model = coarse_finger()
    probes = make_probes(scene, mesh)
    explicit, static = SolverExplicit(model, scene.solver), SolverStatic(model, scene.solver)
    a, b = model.state(), model.state()
    control = model.control()
    tips, previous = [], None
    for p in (0.0, 4.0e3):
        control.set_pressure(p)
        assert explicit.relax(a, control, tol=1e-4).converged
        # From the settled state along the physical load path, as the quasi-static
        # frames do (the homotopy alone stalls here with the edge scheme).
        result = static.solve(b, control, tol=1e-8, previous=previous)
        assert result.converged
        previous = model.control()
        tips.append((probes.read(a.positions())[0], probes.read(b.positions())[0]))
    (a0, b0), (a1, b1) = tips
    ua, ub = a1 - a0, b1 - b0
    # Reference: both solve r(x) = 0 of one discrete model; relax stops with its slowest
    # mode within about tol of the solution (measured 0.5 tol), Newton at 1e-8.
    # 11 mm of tip travel; 1e-3 of it allows 2 tol plus float32 rounding of the frames.
    assert np.linalg.norm(ua - ub) <= 1e-3 * np.linalg.norm(ub)
    assert ub[2] < -5e-3  # bends toward the bottom face by millimetres


def test_contact_tangent_and_two_blocks_pressed_by_a_known_force():
    from tests.test_contact import moved, two_blocks

    scene, mesh, model, n_a = two_blocks(1.0e-3)
    X = model.rest_positions_np
    top = np.flatnonzero((np.arange(len(X)) >= n_a) & (X[:, 2] > X[:, 2].max() - 1e-9))
    model.constrain(top, "xy")
    model.set_point_load(top)
    contact = ContactPenalty(model)
    static = SolverStatic(model, scene.solver, contact=contact)
    F = 0.05  # [N], as in tests/test_contact.py
    control = model.control()
    control.set_point_force([0.0, 0.0, -F])
    state = moved(model, n_a, 0.9e-3)
    result = static.solve(state, control, tol=1e-8)
    assert result.converged
    x = state.positions()
    fc = static._contact_forces(x)
    # Reference: at equilibrium the contact force on B balances F (B's elastic forces sum
    # to zero): |sum_B f_c,z - F| <= N_B max|r| = N_B residual f_ref.
    bound = (model.node_count - n_a) * result.residual * result.reference_force
    assert fc[n_a:, 2].sum() == pytest.approx(F, abs=bound)
    assert np.allclose(fc[:n_a].sum(axis=0), -fc[n_a:].sum(axis=0), atol=1e-12)
    # The device's float32 contact force agrees to its resolution of the skin's closure:
    # ulp(3 mm) / (delta - d) = 2.3e-10 m / 1.6e-6 m = 1.4e-4 per vertex.
    assert contact.forces(state)[n_a:, 2].sum() == pytest.approx(F, rel=1e-3)
    d = contact.distances(state)
    assert d.min() > 0.0 and np.count_nonzero(d < contact.thickness) >= 16
    # The Gauss-Newton contact tangent: exact along the normal on a face, so K v matches
    # the difference of the residual for a motion of B along z (the pairs stay on faces).
    pressure, f_const = static._loads(control)
    v = np.zeros_like(x)
    v[n_a:, 2] = 1.0
    v[static.ref.fixed] = 0.0
    eps = 1e-9
    fd = -(static.residual(x + eps * v, pressure, f_const)
           - static.residual(x - eps * v, pressure, f_const)) / (2 * eps)
    kv = (static.tangent(x, pressure) @ v.ravel()).reshape(x.shape)
    kv[static.ref.fixed] = 0.0
    # float32 pair weights (u32 = 6e-8) and the dropped curvature (zero on a face).
    assert np.linalg.norm(kv - fd) <= 1e-3 * np.linalg.norm(fd)


def test_same_numbers_twice_and_bad_input():
    scene, mesh, model = coarse_finger()
    control = model.control()
    control.set_pressure(2.0e3)
    runs = []
    for _ in range(2):
        state = model.state()
        SolverStatic(model, scene.solver).solve(state, control, tol=1e-8)
        runs.append(state.positions())
    assert np.array_equal(runs[0], runs[1])
    state = model.state()
    x = mesh.points.copy()
    free_tets = np.flatnonzero(~np.isin(mesh.tets, mesh.fixed_nodes).any(axis=1))
    t = mesh.tets[free_tets[0]]  # away from the clamp (held nodes go back to the target)
    x[t[0]] = x[t[1:]].mean(axis=0) * 2 - x[t[0]]  # reflected through the face: inverted
    state.set_positions(x)
    with pytest.raises(SimulationError, match="element"):
        SolverStatic(model, scene.solver).solve(state, control)
    with pytest.raises(ValueError, match="substrate"):
        SolverStatic(model, scene.solver, substrate=object())


def test_closest_weights_match_the_kernel_and_the_distance():
    from tests.test_contact import _closest_kernel, point_triangle_distance

    from warpfinger.fem.solvers.static import closest_weights

    rng = np.random.default_rng(3)
    n = 400
    p = rng.uniform(-1.0, 2.0, (n, 3))
    tri = rng.uniform(0.0, 1.0, (n, 3, 3))
    w = closest_weights(p, tri[:, 0], tri[:, 1], tri[:, 2])
    w_out = wp.zeros(n, dtype=wp.vec3)
    d_out = wp.zeros(n, dtype=float)
    wp.launch(_closest_kernel, dim=n, inputs=[wp.array(p, dtype=wp.vec3),
                                               wp.array(tri.reshape(-1, 3), dtype=wp.vec3)],
              outputs=[w_out, d_out])
    d = np.linalg.norm(p - np.einsum("pi,pij->pj", w, tri), axis=1)
    exact = np.array([point_triangle_distance(p[i], *tri[i]) for i in range(n)])
    # Reference: the exact distance (plane or nearest edge); float64 walk to 1e-12, the
    # float32 kernel's weights to a few u32 (the same regions, so the same point).
    assert np.allclose(d, exact, rtol=1e-12, atol=1e-12)
    assert np.all(w >= -1e-12) and np.allclose(w.sum(axis=1), 1.0)
    assert np.allclose(w, w_out.numpy(), atol=1e-5)


# --- The driver's choice of method ---------------------------------------------------------


def test_scene_equilibrium_selects_the_method():
    from warpfinger.errors import SceneError, WarpfingerError
    from warpfinger.run.simulate import CaseRunner

    coarse = ["mesh.max_size_mm=8", "mesh.min_layers=1", "contact.enabled=false"]
    runs = {}
    for extra in ([], ['solver.equilibrium="relax"'], ['solver.kind="xpbd"']):
        scene = load_scene("pneunet", coarse + extra)
        runs[tuple(extra)] = CaseRunner(scene, build_mesh(scene), stream=None).equilibrium.name
    assert list(runs.values()) == ["newton", "relax", "relax"]
    scene = load_scene("pneunet", coarse + ['solver.kind="xpbd"', 'solver.equilibrium="newton"'])
    with pytest.raises(WarpfingerError, match="equilibrium"):
        CaseRunner(scene, build_mesh(scene), stream=None)
    with pytest.raises(SceneError, match="equilibrium"):
        load_scene("pneunet", ['solver.equilibrium="direct"'])


def test_quasi_static_frames_by_newton_are_linear_in_a_small_load(tmp_path):
    from warpfinger.run.cases import plan_cases
    from warpfinger.run.runs import load_case
    from warpfinger.run.simulate import simulate

    scene = load_scene("cantilever", ["mesh.max_size_mm=5", "mesh.min_layers=1"])
    summary = simulate(scene, plan_cases(scene, levels=[2e-5]), tmp_path, duration=0.05,
                       quasi_static=True, stream=None)
    entry = summary["cases"]["tip20uN"]
    assert entry["equilibrium"] == "newton" and entry["complete"]
    case = load_case(tmp_path / "tip20uN.npz")
    dz = (case["tip_m"] - case["settled_tip_m"])[1:, 2]
    t = case["time_s"][1:]
    # Reference: delta = F L^3 / (3 E I) is linear in F, and the ramp makes F linear in t
    # (0.5 s to 2e-5 N): dz / t is constant. Deflection / L is 3e-4 here, so geometric
    # nonlinearity is (delta / L)^2 ~ 1e-7; Newton's residual 1e-4 of the load bounds each
    # frame's error to about 1e-4; float32 storage of positions near 0.1 m adds
    # ulp(0.1) / dz = 7e-9 / 4e-5 = 2e-4 at the first frame.
    ratio = dz / t
    assert np.all(dz < 0.0)
    assert np.ptp(ratio) <= 1e-3 * np.abs(ratio).max()


def test_a_frame_past_a_limit_point_is_relaxed(tmp_path, monkeypatch):
    from warpfinger.run.cases import plan_cases
    from warpfinger.run.simulate import simulate
    from warpfinger.fem.solvers.static import NewtonFailure

    real = SolverStatic.solve

    def fail_on_frames(self, state, control, tol=1e-6, *, previous=None, on_iteration=None):
        if previous is None:  # the settle
            return real(self, state, control, tol, on_iteration=on_iteration)
        raise NewtonFailure("static solve: Newton failed (test)", step=0, time=0.0)

    monkeypatch.setattr(SolverStatic, "solve", fail_on_frames)
    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   "contact.enabled=false"])
    summary = simulate(scene, plan_cases(scene, levels=[2e3]), tmp_path, duration=0.02,
                       quasi_static=True, stream=None)
    entry = summary["cases"]["p02kPa"]
    # Both frames after the first were relaxed by damped dynamics instead, and say so.
    assert entry["complete"] and entry["frames_relaxed_past_limit"] == 2
    assert entry["equilibrium"] == "newton"  # the settle


def test_pseudo_transient_continuation_reaches_newtons_equilibrium():
    # Newton allowed no iterations fails every increment, so the solve turns to the
    # pseudo-transient continuation from the settled state under the full 4 kPa: it must
    # find the equilibrium that Newton reaches along the load path.
    scene, mesh, model = coarse_finger()
    probes = make_probes(scene, mesh)
    newton, fallback = SolverStatic(model, scene.solver), SolverStatic(model, scene.solver)
    fallback.max_iterations = 0
    a, control, previous = model.state(), model.control(), model.control()
    assert newton.solve(a, control, tol=1e-8).converged
    tip0 = probes.read(a.positions())[0]
    b = model.state()
    b.assign(a)
    control.set_pressure(4.0e3)
    assert newton.solve(a, control, tol=1e-8, previous=previous).converged
    result = fallback.solve(b, control, tol=1e-8, previous=previous)
    assert result.converged and fallback.continuations == 1 and newton.continuations == 0
    ua, ub = (probes.read(s.positions())[0] - tip0 for s in (a, b))
    # Reference: one stable equilibrium of one discrete model, both at a residual of 1e-8
    # of the largest nodal load; the tip's error is that residual over the finger's
    # bending stiffness, amplified at most by the ratio of the largest nodal load to the
    # typical one (about 10 here): 1e-6 of 11 mm of tip travel is far above it.
    assert np.linalg.norm(ua - ub) <= 1e-6 * np.linalg.norm(ua)
    assert ua[2] < -5e-3


def test_contact_pairs_are_the_float64_nearest_admissible_triangles():
    from tests.test_contact import moved, point_triangle_distance, two_blocks

    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    static = SolverStatic(model, scene.solver, contact=contact)
    x = moved(model, n_a, 1.1e-3).positions()  # B's bottom 0.1 mm into the 0.2 mm skin
    x[n_a:, 0] += 0.37e-3  # B's vertices over the middle of A's triangles and edges
    s, tri, w, k, gap, n = static._contact_pairs(x)
    X = model.rest_positions_np
    nodes, tris = contact.surface_nodes, contact.surface_nodes[contact.surface_tris]
    # Reference: the exact distance to every triangle that may interact with the vertex
    # (rest distance at least the exclusion), by the independent plane-or-edge formula.
    nearest = {}
    for v in nodes:
        best = np.inf
        for t in tris:
            if v in t or point_triangle_distance(X[v], *X[t]) < contact.exclusion:
                continue
            best = min(best, point_triangle_distance(x[v], *x[t]))
        nearest[int(v)] = best
    touching = {v for v, d in nearest.items() if d < contact.thickness}
    # Every vertex that touches is found (the device's float32 test alone, at the skin's
    # edge, could drop one) ...
    assert len(touching) >= 16 and touching <= set(s.tolist())
    # ... and each pair's gap is thickness - (the minimum distance), so that the contact
    # energy is continuous where the nearest triangle changes: float64 on mm coordinates,
    # exact to about 1e3 ulp of 3 mm, 4e-16 m; 1e-15 m allows it.
    expected = np.array([max(contact.thickness - nearest[int(v)], 0.0) for v in s])
    assert np.allclose(gap, expected, rtol=0.0, atol=1e-15)
