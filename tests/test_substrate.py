"""Sensor substrate (warpfinger.fem.substrate): energy, closed-form tension, effect on the finger."""

import numpy as np
import pytest

from warpfinger.errors import SceneError
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.sensing.sensors import axial_strain, paper_points_x
from warpfinger.fem.substrate import SubstrateError, SubstrateStrip

COARSE = ["mesh.max_size_mm=6", "mesh.min_layers=1"]


@pytest.fixture(scope="module")
def finger():
    scene = load_scene("pneunet", [*COARSE, "substrate.enabled=true"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, mesh, model, SubstrateStrip.from_scene(model, scene)


def test_default_scene_has_the_substrate_off_and_paper_sites():
    scene = load_scene("pneunet")
    cfg = scene.substrate
    assert not cfg.enabled and cfg.centres is None
    assert (cfg.thickness, cfg.youngs_modulus) == (1.5e-4, 4.0e9)
    with pytest.raises(SceneError, match=r"\[substrate\] width_mm = -1"):
        load_scene("pneunet", ["substrate.width_mm=-1"])


def test_strips_sit_under_the_paper_sensors(finger):
    scene, mesh, model, sub = finger
    geo = scene.geometry
    np.testing.assert_allclose(sub.centres_x, paper_points_x(geo.length, geo.fixed_length)[1:5])
    x = mesh.points
    assert np.all(np.abs(x[sub.bars, 2]) < 1e-12)               # on the bottom face z = 0
    for i, c in enumerate(sub.centres_x):
        bars = sub.bars[sub.strip == i]
        lo, hi = x[bars[:, 0], 0], x[bars[:, 1], 0]
        half = 0.5 * scene.sensors.length
        # The bars cover [c - l/2, c + l/2] and reach at most one element beyond it.
        assert lo.min() <= c - half < lo.min() + 6e-3 and hi.max() - 6e-3 < c + half <= hi.max()


def perturbed(model, sub, rng, strain=0.05):
    """Rest positions with every bar node moved by up to ``strain`` of a bar length."""
    x = model.rest_positions_np.copy()
    nodes = np.unique(sub.bars)
    x[nodes] += rng.uniform(-1, 1, (len(nodes), 3)) * strain * sub.rest_length.min()
    return x


def test_force_is_minus_the_energy_gradient(finger):
    _, _, model, sub = finger
    state = model.state()
    x = perturbed(model, sub, np.random.default_rng(3))
    state.set_positions(x)
    f = sub.forces(state)
    nodes = np.unique(sub.bars)
    others = np.setdiff1d(np.arange(model.node_count), nodes)
    assert np.all(f[others] == 0.0)
    # Central differences of the float64 energy, step h: truncation ~ k h^2 / L0 (1e-9 of
    # the force), rounding ~ eps64 E / h. The kernel's float32 force errs by about
    # ulp(L) / |L - L0| relative (L - L0 ~ 5 % of L here: 2e-6), so 1e-4 of the largest.
    h = 1e-8
    fd = np.zeros((len(nodes), 3))
    for i, n in enumerate(nodes):
        for a in range(3):
            xp, xm = x.copy(), x.copy()
            xp[n, a] += h
            xm[n, a] -= h
            state.set_positions(xp)
            ep = sub.energy(state)
            state.set_positions(xm)
            fd[i, a] = -(ep - sub.energy(state)) / (2 * h)
    scale = np.abs(fd).max()
    assert scale > 0
    np.testing.assert_allclose(f[nodes], fd, atol=1e-4 * scale)


def test_uniform_stretch_carries_e_t_w_strain(finger):
    scene, _, model, sub = finger
    state = model.state()
    eps = 0.01
    x = model.rest_positions_np.copy()
    x[:, 0] *= 1.0 + eps                                          # x -> (1 + eps) x
    state.set_positions(x)
    f = sub.forces(state)
    cfg, l = scene.substrate, scene.sensors.length
    etw = cfg.stiffness_scale * cfg.youngs_modulus * cfg.thickness * cfg.width
    assert sub.axial_stiffness == pytest.approx(etw, rel=1e-12)
    x0 = model.rest_positions_np
    for i, c in enumerate(sub.centres_x):
        bars = sub.bars[sub.strip == i]
        nodes = np.unique(bars)
        # Section force: the x-forces on the strip's nodes left of a cut through fully
        # covered bars sum to the film's tension N = E t w eps (closed form, uniaxial).
        full = bars[(x0[bars[:, 0], 0] >= c - l / 2 - 1e-12) & (x0[bars[:, 1], 0] <= c + l / 2
                                                                + 1e-12)]
        assert len(full)
        cut = 0.5 * (x0[full[0, 0], 0] + x0[full[0, 1], 0])
        left = nodes[x0[nodes, 0] < cut]
        # float32 kernel: |L - L0| = 1 % of L resolved to ulp(L) / (eps L) ~ 1e-5.
        assert f[left, 0].sum() == pytest.approx(etw * eps, rel=1e-4)
        assert np.abs(f[nodes].sum(axis=0)).max() < 1e-4 * etw * eps   # no net force
    # Energy: E = (1/2) E t w eps^2 l per film (engineering strain, every bar at eps).
    assert sub.energy(state) == pytest.approx(len(sub.centres_x) * 0.5 * etw * eps**2 * l,
                                              rel=1e-9)


def test_time_step_bound_covers_the_bars(finger):
    _, _, model, sub = finger
    from warpfinger.fem.solvers.explicit import SolverExplicit

    state = model.state()
    solver = SolverExplicit(model, None)
    plain, s = solver.stable_dt(state), solver.cfl_safety
    with_bars = SolverExplicit(model, None, substrate=sub).stable_dt(state)
    # 1 / sqrt(1 / dt^2 + (omega_s / 2)^2) applied before the safety factor s.
    expect = s / np.sqrt((s / plain) ** 2 + (0.5 * sub.omega_max()) ** 2)
    assert with_bars == pytest.approx(expect, rel=1e-12)
    # omega_s bounds the bars' true highest frequency: power iteration on M^-1 K_s.
    k = np.zeros((3 * model.node_count,) * 2)
    x0 = model.rest_positions_np
    for (a, c), kb in zip(sub.bars, sub.stiffness):
        n = (x0[c] - x0[a]) / np.linalg.norm(x0[c] - x0[a])
        block = kb * np.outer(n, n)
        for i, j, s in ((a, a, 1), (c, c, 1), (a, c, -1), (c, a, -1)):
            k[3 * i:3 * i + 3, 3 * j:3 * j + 3] += s * block
    free = np.repeat(model.fixed_mask_np == 0, 3)
    m = np.repeat(model.node_mass_np, 3)[free]
    kf = k[np.ix_(free, free)]
    used = np.flatnonzero(np.abs(kf).sum(axis=1) > 0)
    w2 = np.linalg.eigvalsh(kf[np.ix_(used, used)] / np.sqrt(np.outer(m[used], m[used])))
    assert np.sqrt(w2.max()) <= sub.omega_max() * (1 + 1e-12)


def test_strip_off_the_face_is_one_error(finger):
    scene, mesh, model, _ = finger
    with pytest.raises(SubstrateError, match="wider than the bottom face"):
        SubstrateStrip(model, centres_x=[0.05], length=0.01, width=0.03, thickness=1e-4,
                       youngs_modulus=4e9)
    bad = load_scene("pneunet", [*COARSE, "substrate.enabled=true", "substrate.centres_mm=[115]"])
    with pytest.raises(SubstrateError, match=r"centres_mm \['115'\]"):
        SubstrateStrip.from_scene(model, bad)


def test_case_runner_bonds_the_films_only_when_enabled():
    from warpfinger.errors import WarpfingerError
    from warpfinger.fem.solvers.base import term_named
    from warpfinger.run.simulate import CaseRunner

    for on in (False, True):
        scene = load_scene("pneunet", [*COARSE, f"substrate.enabled={str(on).lower()}"])
        runner = CaseRunner(scene, build_mesh(scene))
        strip = term_named(runner.solver.terms, "substrate")
        assert (strip is not None) == on
        if on:
            assert strip.bar_count == runner.substrate.bar_count > 0
    scene = load_scene("pneunet", [*COARSE, "substrate.enabled=true", "solver.kind=xpbd"])
    with pytest.raises(WarpfingerError, match=r"\[substrate\] strips: the xpbd solver"):
        CaseRunner(scene, build_mesh(scene))


@pytest.mark.slow
def test_film_holds_the_bottom_face_strain_under_pressure():
    from warpfinger.sensing.probes import make_probes
    from warpfinger.fem.solvers.explicit import SolverExplicit

    # Coarse finger from rest under gravity and 4 kPa (the gaps stay open: contact off),
    # quasi-static. The bare bottom face strains by 1-4 % at the sensors as the finger
    # bends; with a film bonded there the face may only strain as much as the film does,
    # T / (E t w), and at stiffness_scale 0.05 the film's E t w is r = 106 times the
    # axial stiffness of the silicone bottom layer under it (3 mu0 h_b w = 1.7 N), so the
    # strain under it drops to about 1 / (1 + r) = 1 % of the bare face's, plus shear lag
    # at the film's ends over an element or so. Bound: a tenth. The film's own strain
    # (mean over its bars) must agree in size: the face under it is the film.
    over = [*COARSE, "contact.enabled=false", "substrate.stiffness_scale=0.05"]
    strains, film = {}, None
    for on in (False, True):
        scene = load_scene("pneunet", [*over, f"substrate.enabled={str(on).lower()}"])
        mesh = build_mesh(scene)
        model = build_model(scene, mesh)
        sub = SubstrateStrip.from_scene(model, scene)
        if on:
            ratio = sub.axial_stiffness / (3 * scene.material.mu * scene.geometry.bottom
                                           * scene.substrate.width)
            assert ratio > 100
        solver = SolverExplicit(model, scene.solver, substrate=sub)
        state, control = model.state(), model.control()
        control.set_pressure(4e3)
        # tol 1e-2: the remaining motion bounds the strain error to about 1 % of the bare
        # strain, far inside the factor 10 tested.
        assert solver.relax(state, control, tol=1e-2).converged
        probes = make_probes(scene, mesh)
        _, _, line = probes.read(state.positions())
        x = paper_points_x(probes.length, probes.clamp_length)[1:5]
        strains[on] = axial_strain(probes.line_s, line, x, scene.sensors.length)
        if on:
            bar = sub.strains(state)
            film = np.array([bar[sub.strip == i].mean() for i in range(len(x))])
    bare, held = strains[False], strains[True]
    assert np.all(np.abs(bare) > 5e-3), bare                     # the bare face strains
    assert np.all(np.abs(held) < 0.1 * np.abs(bare)), (bare, held)
    assert np.all(np.abs(film) < 0.1 * np.abs(bare)), (bare, film)
