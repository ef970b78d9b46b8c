"""Self-contact (warpfinger.fem.contact, kernels/contact.py) against closed forms and invariants.

The geometry, the energy and its gradient, momentum, two blocks pressed together by a
known force, energy behaviour through an undamped impact, the time-step bound, the scene
section, "contact does nothing when nothing touches", and (slow) the coarse finger up to
30 kPa. Tolerances use u = 2^-24 (float32 unit roundoff) times a count of roundings, the
relaxation residual where a run is relaxed, or the time step where one is integrated.
"""

import math

import numpy as np
import pytest
import warp as wp

from warpfinger.fem.contact import ContactPenalty
from warpfinger.errors import SceneError
from warpfinger.kernels import contact as kc
from warpfinger.geometry.mesh import TetMesh, boundary_faces, orient_tets
from warpfinger.geometry.mesher import _KUHN
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit

wp.init()
U32 = 2.0**-24
H = 1.0e-3  # block cell size [m]


def grid_block(origin, cells, h=H):
    """Kuhn-subdivided box of ``cells`` cubes of edge h [m] at ``origin``: (points, tets)."""
    axes = [np.linspace(o, o + n * h, n + 1) for o, n in zip(origin, cells)]
    X, Y, Z = np.meshgrid(*axes, indexing="ij")
    points = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])
    shape = [n + 1 for n in cells]
    cell = np.argwhere(np.ones(cells, dtype=bool))
    offsets = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
    corner = cell[:, None, :] + offsets[None]
    ids = (corner[..., 0] * shape[1] + corner[..., 1]) * shape[2] + corner[..., 2]
    return points, ids[:, _KUHN].reshape(-1, 4)


def two_blocks(gap, shift=(0.3e-3, 0.2e-3)):
    """Block A, 6 x 6 x 3 mm on z = 0 (its bottom clamped), and block B, 4 x 4 x 3 mm, a
    ``gap`` [m] above it, shifted in x and y so that B's nodes are not over A's.

    Returns:
        (scene, mesh, model, node count of A).
    """
    pa, ta = grid_block((0.0, 0.0, 0.0), (6, 6, 3))
    pb, tb = grid_block((H + shift[0], H + shift[1], 3 * H + gap), (4, 4, 3))
    points = np.vstack([pa, pb])
    tets = orient_tets(points, np.vstack([ta, tb + len(pa)]))
    bottom = np.flatnonzero(points[:, 2] < 1e-12).astype(np.int32)
    mesh = TetMesh(points=points, tets=tets, surface_faces=boundary_faces(tets),
                   pressure_faces=np.zeros((0, 3), np.int32),
                   pressure_face_cavity=np.zeros(0, np.int32), fixed_nodes=bottom,
                   bottom_nodes=bottom, cavity_count=0)
    scene = load_scene("cantilever", ["gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"])
    return scene, mesh, build_model(scene, mesh), len(pa)


def moved(model, n_a, dz):
    """A state with block B moved down rigidly by dz [m] (stress free)."""
    state = model.state()
    x = model.rest_positions_np.copy()
    x[n_a:, 2] -= dz
    state.set_positions(x)
    return state


def point_triangle_distance(p, a, b, c):
    """Exact distance [m] in float64, independently of the kernel's Voronoi-region walk:
    the plane distance when the projection is inside, else the nearest edge segment."""
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n)
    q = p - np.dot(p - a, n) * n
    inside = all(np.dot(np.cross(v1 - v0, q - v0), n) >= 0 for v0, v1 in ((a, b), (b, c), (c, a)))
    if inside:
        return abs(np.dot(p - a, n))

    def segment(p, u, v):
        t = np.clip(np.dot(p - u, v - u) / np.dot(v - u, v - u), 0.0, 1.0)
        return np.linalg.norm(p - (u + t * (v - u)))

    return min(segment(p, a, b), segment(p, b, c), segment(p, c, a))


@wp.kernel
def _closest_kernel(p: wp.array(dtype=wp.vec3), tri: wp.array(dtype=wp.vec3),
                    w_out: wp.array(dtype=wp.vec3), d_out: wp.array(dtype=float)):
    i = wp.tid()
    a = tri[3 * i]
    b = tri[3 * i + 1]
    c = tri[3 * i + 2]
    w = kc.triangle_closest_weights(p[i], a, b, c)
    w_out[i] = w
    d_out[i] = wp.length(p[i] - kc.weighted_point(w, a, b, c))


# --- Geometry, energy, forces -----------------------------------------------------------


def test_closest_point_on_triangle():
    rng = np.random.default_rng(0)
    n = 2000
    tri = rng.uniform(-1e-3, 1e-3, (n, 3, 3))
    p = rng.uniform(-2e-3, 2e-3, (n, 3))
    w, d = wp.zeros(n, dtype=wp.vec3), wp.zeros(n, dtype=float)
    wp.launch(_closest_kernel, dim=n, inputs=[wp.array(p.astype(np.float32), dtype=wp.vec3),
                                              wp.array(tri.reshape(-1, 3).astype(np.float32),
                                                       dtype=wp.vec3)], outputs=[w, d])
    w, d = w.numpy().astype(np.float64), d.numpy().astype(np.float64)
    exact = np.array([point_triangle_distance(p[i], *tri[i]) for i in range(n)])
    # Weights are a convex combination; the distance is exact to float32 rounding of
    # coordinates ~2e-3 m through ~20 operations: 20 u 2e-3.
    assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0, atol=8 * U32)
    assert np.max(np.abs(d - exact)) <= 20 * U32 * 2e-3


def test_forces_are_minus_the_energy_gradient():
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    rng = np.random.default_rng(1)
    # B 0.1 mm above A (inside the 0.2 mm skin), every node jiggled by up to 20 um.
    x = moved(model, n_a, 0.9e-3).positions() + 20e-6 * rng.uniform(-1, 1, (model.node_count, 3))
    state = model.state()
    state.set_positions(x)
    f = contact.forces(state)
    assert np.count_nonzero(contact.distances(state) < contact.thickness) > 20
    # Reference: f = -dE/dx. Central differences along random directions v (|v_a| <= 1):
    # truncation h^2 |d3E| ~ h^2 k / delta stays below the float32 error of E,
    # ~ n_active E_s 8 u, divided by h.
    h = 1e-7
    k_max = contact.vertex_stiffness.max()
    for _ in range(6):
        v = rng.uniform(-1, 1, x.shape)
        state.set_positions(x + h * v)
        e_plus = contact.energy(state)
        state.set_positions(x - h * v)
        e_minus = contact.energy(state)
        slope = (e_plus - e_minus) / (2 * h)
        energy_noise = contact.vertex_count * 0.5 * k_max * contact.thickness**2 * 8 * U32
        assert -slope == pytest.approx(np.sum(f * v), abs=energy_noise / h + 1e-4 * np.abs(f).sum())


def test_contact_conserves_momentum():
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    rng = np.random.default_rng(2)
    x = moved(model, n_a, 0.92e-3).positions() + 10e-6 * rng.uniform(-1, 1, (model.node_count, 3))
    state = model.state()
    state.set_positions(x)
    f = contact.forces(state)
    scale = np.abs(f).sum()
    assert scale > 1.0  # [N]
    # Each pair's forces are (f, -w0 f, -w1 f, -w2 f) with sum w = 1 and moment
    # (x_s - c) x f = 0: both sums vanish to float32 rounding of ~4 terms per pair.
    assert np.linalg.norm(f.sum(axis=0)) <= 8 * U32 * scale
    moment = np.cross(x - x.mean(axis=0), f).sum(axis=0)
    assert np.linalg.norm(moment) <= 8 * U32 * scale * 6e-3 + 4 * U32 * scale * contact.thickness
    # Action on B equals minus the reaction on A.
    assert np.allclose(f[n_a:].sum(axis=0), -f[:n_a].sum(axis=0), atol=8 * U32 * scale)


def test_nothing_touches_at_rest():
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    state = model.state()
    # Triangles around a vertex (rest distance 0) are excluded, the nearest other
    # triangles of a 1 mm grid are >= 0.7 mm away: no force, no energy, no pass-through.
    assert not np.any(contact.forces(state))
    assert contact.energy(state) == 0.0 and contact.penetration(state) == 0.0
    assert contact.omega_max(state) == 0.0


def test_pass_through_finds_material_inside_another_part():
    # B moved down 1.3 mm from 1 mm above A: B's bottom face lies 0.3 mm inside A, A's top
    # face 0.3 mm inside B. Reference: the 25 bottom vertices of B (5 x 5, all over A) and
    # the 16 top vertices of A under B's interior (x, y in 2..5 mm) are each inside a tet of
    # the other block. The depth is the distance to the nearest surface of the other block
    # (its own triangles not around it are >= 0.7 mm off on the 1 mm grid): 0.3 mm to the
    # face it went through, except A's vertices at y = 5 mm, 0.2 mm from B's side y = 5.2 mm
    # (B spans x 1.3..5.3, y 1.2..5.2 mm). Tolerance: float32 positions, 8 ulp of 6 mm.
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    into, depth = contact.overlaps(moved(model, n_a, 1.3e-3))
    passed = contact.surface_nodes[into >= 0]
    assert np.count_nonzero(passed >= n_a) == 25 and np.count_nonzero(passed < n_a) == 16
    y = model.rest_positions_np[passed, 1]
    expected = np.where((passed < n_a) & np.isclose(y, 5e-3), 0.2e-3, 0.3e-3)
    assert np.allclose(depth[into >= 0], expected, rtol=0, atol=8 * U32 * 6e-3)
    assert np.all(depth[into < 0] == 0.0)
    # Every tet named holds its vertex and belongs to the other block.
    tets = np.asarray(mesh.tets)
    owner = tets[into[into >= 0]].min(axis=1) >= n_a
    assert np.array_equal(owner, passed < n_a)
    # 0.1 mm apart, inside the skin but not through: nothing has passed.
    assert contact.penetration(moved(model, n_a, 0.9e-3)) == 0.0


def test_verlet_lists_follow_the_motion_and_grow():
    # One contact object follows B down in 0.05 mm steps (lists rebuilt whenever a vertex
    # has moved skin / 2 = 0.15 mm); a fresh one, and one whose lists start one triangle
    # long (so every build overflows and grows), must give the same forces at every stage.
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    rng = np.random.default_rng(5)
    jiggle = 10e-6 * rng.uniform(-1, 1, (model.node_count, 3))
    follower = ContactPenalty(model)

    class Short(ContactPenalty):
        capacity = 1

    for dz in np.arange(0.0, 0.96e-3, 0.05e-3):
        state = model.state()
        state.set_positions(moved(model, n_a, dz).positions() + jiggle)
        f = follower.forces(state)
        scale = max(np.abs(f).max(), 1e-30)
        for fresh in (ContactPenalty(model), Short(model)):
            # Same pairs; only the order of equally near candidates can differ.
            assert np.allclose(fresh.forces(state), f, rtol=0, atol=8 * U32 * scale)
    assert 3 <= follower.list_builds <= 19
    assert np.abs(f).sum() > 1.0  # the last stage is in contact [N]


# --- Two blocks pressed together ---------------------------------------------------------


def test_two_blocks_pressed_by_a_known_force():
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    X = model.rest_positions_np
    top = np.flatnonzero((np.arange(len(X)) >= n_a) & (X[:, 2] > X[:, 2].max() - 1e-9))
    model.constrain(top, "xy")  # B may not slide on the frictionless contact
    model.set_point_load(top)
    contact = ContactPenalty(model)
    solver = SolverExplicit(model, contact=contact)
    F = 0.05  # [N] on a 4 x 4 mm face: 3.1 kPa
    control = model.control()
    control.set_point_force([0.0, 0.0, -F])
    state = moved(model, n_a, 0.9e-3)  # start 0.1 mm apart, inside the skin
    result = solver.relax(state, control, tol=1e-5)
    assert result.converged
    fc = contact.forces(state)
    on_b, on_a = fc[n_a:].sum(axis=0), fc[:n_a].sum(axis=0)
    # Reference: B's elastic forces sum to zero (translation invariance), so at
    # equilibrium sum_B f_contact + F = sum_B r, |sum_B r_z| <= N_B max|r|
    # = N_B residual f_ref (relax's own bound on the out-of-balance force).
    bound = (model.node_count - n_a) * result.residual * result.reference_force
    assert on_b[2] == pytest.approx(F, abs=bound)
    assert abs(on_b[2] - F) <= 1e-3 * F  # and the bound is tight enough to mean it
    assert np.allclose(on_a, -on_b, atol=8 * U32 * np.abs(fc).sum())
    # No penetration beyond the thickness: every vertex stays outside the other block.
    d = contact.distances(state)
    assert contact.thickness <= 0.2e-3
    assert d.min() > 0.0 and np.count_nonzero(d < contact.thickness) >= 16
    assert contact.penetration(state) == 0.0
    # The skin closes by about p / kappa (3.1 kPa / 1.96e9 Pa/m = 1.6 um); no vertex
    # closes more than twice the uniform value (load sharing between the two sides).
    p = F / (4 * H) ** 2
    assert contact.thickness - d.min() <= 2 * p / contact.area_stiffness


# --- Time integration --------------------------------------------------------------------


def test_undamped_impact_energy_error_shrinks_with_dt():
    scene, mesh, model, n_a = two_blocks(0.6e-3)
    model.free_constraints()  # a closed system: no clamp, no gravity, no load
    contact = ContactPenalty(model)
    solver = SolverExplicit(model, contact=contact)
    # The step bound in contact (B 0.1 mm into the skin), for every run.
    dt0 = solver.stable_dt(moved(model, n_a, 0.5e-3))
    assert dt0 < SolverExplicit(model).stable_dt(model.state())  # contact tightened it

    def total(state):
        e = solver.energies(state)
        return e["elastic"] + e["kinetic"] + contact.energy(state)

    gains, momenta = [], []
    for div in (1, 2, 4):
        dt = dt0 / div
        a, b, control = model.state(), model.state(), model.control()
        v = np.zeros((model.node_count, 3))
        v[n_a:, 2] = -1.0  # B hits A at 1 m/s, rebounds within the 1.5 ms
        a.particle_qd.assign(v.astype(np.float32))
        e0, p0 = total(a), model.node_mass_np @ v
        gain = 0.0
        for i in range(int(round(1.5e-3 / dt))):
            solver.step(a, b, control, dt)
            a, b = b, a
            if i % div == 0:
                gain = max(gain, (total(a) - e0) / e0)
        gains.append(gain)
        momenta.append(np.linalg.norm(model.node_mass_np @ a.velocities() - p0)
                       / np.linalg.norm(p0))
    # Reference: symplectic Euler on a C1 potential has an energy error of first order
    # in dt (the measured energy oscillates by about omega dt / 2 of the energy in the
    # fastest modes, here the contact's): bounded at the stable step, halved with dt.
    assert gains[0] < 0.05
    assert gains[1] <= 0.65 * gains[0] and gains[2] <= 0.65 * gains[1]
    # Contact forces are equal and opposite: momentum is kept to float32 rounding.
    assert max(momenta) < 1e-4


def test_stable_dt_bounds_the_contact_frequency():
    scene, mesh, model, n_a = two_blocks(1.0e-3)
    contact = ContactPenalty(model)
    state = moved(model, n_a, 0.9e-3)
    # omega_c: Gershgorin bound of M^-1 K_c; the true highest frequency of the contact
    # stiffness alone, by power iteration on differences of contact forces, is below it.
    bound = contact.omega_max(state)
    x, f0 = state.positions(), contact.forces(state)
    free = (model.fixed_mask_np == 0)[:, None]
    v = np.random.default_rng(3).standard_normal(x.shape) * free
    lam, eps = 0.0, 1e-9
    for _ in range(200):
        v /= np.linalg.norm(v)
        state.set_positions(x + eps * v)
        w = -(contact.forces(state) - f0) / eps / model.node_mass_np[:, None] * free
        lam, v = float(np.sum(v * w)), w
    # The bound of the touching pairs alone (margin 0) holds and is within Gershgorin's
    # usual factor of the truth; the margin's pairs (every triangle within thickness +
    # dt_margin, counted before they touch) only add to it.
    active = contact.omega_max(state, margin=0.0)
    assert 0.3 * active < math.sqrt(lam) <= active <= bound
    # The solver's step combines both: 1 / dt^2 = 1 / dt_e^2 + (omega_c / 2)^2.
    plain = SolverExplicit(model)
    dt_e = plain.stable_dt(state) / plain.cfl_safety
    with_contact = SolverExplicit(model, contact=contact)
    expected = plain.cfl_safety / math.sqrt(dt_e**-2 + (0.5 * bound) ** 2)
    assert with_contact.stable_dt(state) == pytest.approx(expected, rel=1e-6)


# --- Scene -------------------------------------------------------------------------------


def test_scene_contact_section():
    s = load_scene("pneunet")
    c = s.contact
    assert c.enabled and c.thickness == 2e-4 and c.exclusion == 5e-4
    # The skin is thin against the 2.5 mm gaps between chambers (docs/geometry.md).
    assert c.thickness <= 0.2e-3 and c.thickness < s.geometry.gap / 10
    model = build_model(s, __import__("warpfinger.geometry.mesher", fromlist=["x"]).build_mesh(
        load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1"])))
    contact = ContactPenalty.from_config(model, c)
    # kappa = factor K / delta [Pa/m]: K = 1.5698 MPa, factor 0.25, delta 0.2 mm.
    assert contact.area_stiffness == pytest.approx(0.25 * s.material.bulk / 2e-4, rel=1e-12)
    explicit = load_scene("pneunet", ["contact.area_stiffness_mpa_per_mm=3.0"])
    assert explicit.contact.area_stiffness == pytest.approx(3.0e9, rel=1e-15)
    assert ContactPenalty.from_config(model, load_scene(
        "pneunet", ["contact.enabled=false"]).contact) is None


@pytest.mark.parametrize("override,fragment", [
    ("contact.thickness_mm=0", "must be > 0"),
    ("contact.exclusion_mm=0.2", "must exceed thickness_mm"),
    ("contact.exclusion_mm=2.5", "below the gap between chambers"),
    ("contact.stiffness_factor=-1", "must be > 0"),
    ("contact.enabled=1", "true or false"),
    ("contact.thicknes_mm=0.1", "unknown key"),
])
def test_scene_contact_rules(override, fragment):
    with pytest.raises(SceneError, match=fragment):
        load_scene("pneunet", [override])


def test_scene_without_contact_section_gets_the_defaults(pneunet_tables):
    from warpfinger.scene import scene_from_dict

    del pneunet_tables["contact"]
    assert scene_from_dict(pneunet_tables).contact == load_scene("pneunet").contact


# --- The finger --------------------------------------------------------------------------

COARSE = ["mesh.max_size_mm=6", "mesh.min_layers=1"]  # 5,892 tets, 2 mm cells


def finger(*overrides):
    from warpfinger.geometry.mesher import build_mesh

    scene = load_scene("pneunet", [*COARSE, *overrides])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    return scene, mesh, model, contact


def test_contact_changes_nothing_below_the_touch_pressure():
    # Ramp to 1.5 kPa in 20 ms from rest: the walls stay over 1.5 mm apart (measured),
    # beyond thickness + dt_margin, so no pair is active or near: the contact pass adds
    # nothing and the step bound is the elastic one, and the trajectories agree bit for bit.
    from warpfinger.geometry.gaps import gap_pairs

    scene, mesh, model, contact = finger()
    runs = {}
    for name, c in (("on", contact), ("off", None)):
        solver = SolverExplicit(model, scene.solver, contact=c)
        a, b, control = model.state(), model.state(), model.control()
        ramp = lambda t, ctl: ctl.set_pressure(1.5e3 * min(1.0, t / 0.02))
        a, b, t, steps = solver.advance(a, b, control, 0.02, on_step=ramp)
        runs[name] = (a.positions(), a.velocities(), steps)
    assert runs["on"][2] == runs["off"][2] > 500
    np.testing.assert_array_equal(runs["on"][0], runs["off"][0])
    np.testing.assert_array_equal(runs["on"][1], runs["off"][1])
    openings = gap_pairs(scene.geometry, mesh.points).openings(runs["on"][0])
    assert openings.min() > contact.thickness + contact.dt_margin
    assert contact.list_builds >= 1 and np.all(np.isinf(contact.distances(
        _state_at(model, runs["on"][0]))))


def _state_at(model, x):
    state = model.state()
    state.set_positions(x)
    return state


def _bend_angle(probes, x):
    """Direction of the bottom centre line at the tip [deg], from +x toward -z."""
    line = probes.read(x)[2]
    t = line[-1] - line[-4]
    return math.degrees(math.atan2(-t[2], t[0]))


@pytest.mark.slow
def test_coarse_finger_quasi_static_walls_touch_and_hold():
    # The CI version of tools/validate_contact.py: 2 mm cells, one element through the
    # walls; settled under gravity, then relaxed at 4 and 10 kPa (measured: the gaps
    # close between 6 and 10 kPa on this mesh). Without contact five of the six gaps
    # pass through by 10 kPa (measured openings down to -1.7 mm in a 0.5 s ramp).
    from warpfinger.geometry.gaps import gap_pairs
    from warpfinger.sensing.probes import make_probes

    scene, mesh, model, contact = finger()
    solver = SolverExplicit(model, scene.solver, contact=contact)
    probes = make_probes(scene, mesh)
    pairs = gap_pairs(scene.geometry, mesh.points)
    state, control = model.state(), model.control()
    assert solver.relax(state, control, tol=1e-4).converged
    x0 = state.positions()
    tip0, angle0 = probes.read(x0)[0], _bend_angle(probes, x0)
    rows = []
    for p in (4e3, 10e3):
        control.set_pressure(p)
        result = solver.relax(state, control, tol=1e-4)  # raises on an inverted element
        x = state.positions()
        rows.append({"converged": result.converged, "dz": (probes.read(x)[0] - tip0)[2],
                     "angle": _bend_angle(probes, x) - angle0, "open": pairs.openings(x),
                     "pass": contact.penetration(state),
                     "force": np.abs(contact.forces(state)).sum()})
    four, ten = rows
    assert four["converged"] and ten["converged"]
    # No wall passes through its neighbour; the pairs across each gap stay apart.
    assert four["pass"] == 0.0 and ten["pass"] == 0.0
    assert ten["open"].min() > 0.0
    # At 10 kPa most gaps are closed down to the skin and the contact carries load.
    assert np.count_nonzero(ten["open"] < 1.05 * contact.thickness) >= 4
    assert four["force"] == 0.0 < ten["force"]
    # Bends toward the bottom face, more at the higher pressure.
    assert 0.0 < four["angle"] < ten["angle"] and ten["dz"] < four["dz"] < 0.0


@pytest.mark.slow
def test_coarse_finger_transient_ramp_to_16_kpa():
    # A 0.16 s ramp to 16 kPa, transient, default damping: checked at 4, 10 and 16 kPa.
    # (This one-element-thick mesh stops short of 19 kPa: the floor of the first gap is a
    # single element across, and it folds onto the wall. 19 and 30 kPa are checked at the
    # default resolution by tools/validate_contact.py, see VALIDATION.md.)
    from warpfinger.sensing.probes import make_probes

    scene, mesh, model, contact = finger()
    solver = SolverExplicit(model, scene.solver, contact=contact)
    probes = make_probes(scene, mesh)
    a, b, control = model.state(), model.state(), model.control()
    x0 = a.positions()
    angle0 = _bend_angle(probes, x0)
    ramp = lambda t, ctl: ctl.set_pressure(16e3 * min(1.0, t / 0.16))
    t, steps, angles = 0.0, 0, []
    for p_kpa in (4.0, 10.0, 16.0):
        a, b, t, steps = solver.advance(a, b, control, p_kpa / 100.0 - t, time=t,
                                        step=steps, on_step=ramp)  # checks inversion
        assert contact.penetration(a) == 0.0
        angles.append(_bend_angle(probes, a.positions()) - angle0)
    assert 0.0 < angles[0] < angles[1] < angles[2]
