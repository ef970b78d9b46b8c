"""The solver protocol (warpfinger.fem.solvers.base), its registry, the equilibrium choice,
force terms through the protocol, and the stepping loop's frame arithmetic."""

import math

import numpy as np
import pytest
import warp as wp

from warpfinger.errors import SceneError, WarpfingerError
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers import SOLVERS, solver_class
from warpfinger.fem.solvers.base import Solver, SolverTermError, device_terms
from warpfinger.fem.solvers.equilibrium import (NewtonEquilibrium, RelaxEquilibrium,
                                                equilibrium_for)
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.stepping import Stepper
from warpfinger.fem.solvers.xpbd import SolverXPBD
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene

COARSE = ["mesh.max_size_mm=6", "mesh.min_layers=1"]


@pytest.fixture(scope="module")
def beam():
    scene = load_scene("cantilever", COARSE)
    return scene, build_model(scene, build_mesh(scene))


@wp.kernel
def add_kernel(src: wp.array(dtype=wp.vec3), dst: wp.array(dtype=wp.vec3)):
    i = wp.tid()
    dst[i] = dst[i] + src[i]


class UniformForce:
    """A device term adding the same force to every node, and halving the stable step."""

    name = "uniform"
    has_tangent = True

    def __init__(self, model, force):
        self.f = wp.array(np.tile(np.asarray(force, np.float32), (model.node_count, 1)),
                          dtype=wp.vec3, device=model.device)

    def add_forces(self, state, control, f):
        wp.launch(add_kernel, dim=f.shape[0], inputs=[self.f], outputs=[f], device=f.device)

    def limit_dt(self, state, dt):
        return 0.5 * dt


def test_registry_is_what_the_scene_and_the_cli_accept():
    assert solver_class("explicit") is SolverExplicit and solver_class("xpbd") is SolverXPBD
    for kind in SOLVERS:
        assert issubclass(solver_class(kind), Solver) and solver_class(kind).kind == kind
        assert load_scene("cantilever", [f'solver.kind="{kind}"']).solver.kind == kind
    with pytest.raises(SceneError, match="'explicit', 'xpbd', 'implicit'"):
        load_scene("cantilever", ['solver.kind="verlet"'])
    import argparse

    from warpfinger.cli import simulate as cli_simulate

    parser = argparse.ArgumentParser()
    cli_simulate.register(parser.add_subparsers())
    action = next(a for a in parser._subparsers._group_actions[0].choices["simulate"]._actions
                  if "--solver" in a.option_strings)
    assert tuple(action.choices) == tuple(SOLVERS)


def test_equilibrium_method_follows_the_solver(beam):
    scene, model = beam
    explicit = SolverExplicit(model, scene.solver)
    assert isinstance(equilibrium_for(scene.solver, explicit), NewtonEquilibrium)
    xpbd = SolverXPBD(model, scene.solver)
    assert isinstance(equilibrium_for(scene.solver, xpbd), RelaxEquilibrium)
    newton = load_scene("cantilever", [*COARSE, 'solver.equilibrium="newton"']).solver
    with pytest.raises(WarpfingerError, match="the xpbd solver \\(no tangent\\)"):
        equilibrium_for(newton, xpbd)
    strip = device_terms(substrate=object())
    with pytest.raises(WarpfingerError, match="\\[substrate\\] strips \\(no tangent\\)"):
        equilibrium_for(newton, SolverExplicit(model, scene.solver, terms=strip))
    assert isinstance(equilibrium_for(scene.solver, SolverExplicit(model, scene.solver,
                                                                   terms=strip)),
                      RelaxEquilibrium)
    with pytest.raises(SolverTermError, match="\\[substrate\\] strips: the xpbd solver"):
        SolverXPBD(model, scene.solver, terms=strip)


def test_a_term_joins_the_forces_and_the_step_bound(beam):
    scene, model = beam
    plain = SolverExplicit(model, scene.solver)
    force = [1e-4, -2e-4, 3e-4]
    with_term = SolverExplicit(model, scene.solver, terms=[UniformForce(model, force)])
    rng = np.random.default_rng(0)
    state = model.state()
    state.set_positions(model.rest_positions_np + 1e-5 * rng.standard_normal(
        model.rest_positions_np.shape))
    f0 = plain.compute_forces(state).numpy().astype(np.float64)
    f1 = with_term.compute_forces(state).numpy().astype(np.float64)
    # Reference: f1 = fl(f0 + F), one float32 rounding of the sum (F as the float32 the
    # term holds): |f1 - f0 - F| <= u |f1|, u = 2^-24.
    u = 2.0**-24
    f32 = np.asarray(force, np.float32).astype(np.float64)
    assert np.all(np.abs(f1 - f0 - f32) <= np.abs(f1) * u)
    # Reference: the term halves min_e dt_e before the safety factor.
    assert with_term.stable_dt(state) == 0.5 * plain.stable_dt(state)
    # The step takes the term's force too: one step from rest, symplectic Euler with
    # damping alpha, x1 - x0 = dt^2 (f/m + g) / (1 + alpha dt): the difference is the term's.
    a, b, c, d, control = model.state(), model.state(), model.state(), model.state(), \
        model.control()
    dt = plain.stable_dt(a)
    plain.step(a, b, control, dt)
    with_term.step(c, d, control, dt)
    free = model.fixed_mask_np == 0
    moved = (d.positions() - b.positions())[free]
    expected = (dt * dt * f32 / model.node_mass_np[free, None]) / (1.0 + plain.damping * dt)
    # Tolerance: the two positions (about 0.1 m, compensated to ~1e-15 m) differ by ~1e-8 m,
    # each rounded in float32 velocity and position updates: relative u of the increment
    # times a few roundings; 1e-5 is 100 times that.
    assert np.allclose(moved, expected, rtol=1e-5, atol=0.0)


def test_frame_arithmetic(beam):
    scene, model = beam
    solver = SolverExplicit(model, scene.solver)
    control = model.control()
    times = []
    stepper = Stepper(solver, control, on_load=lambda t, c: times.append(t))
    a, b = model.state(), model.state()
    dt = solver.stable_dt(a)
    a, b = stepper.frame(a, b, 0.0)   # an empty frame takes no step
    assert stepper.step == 0 and not times
    a, b = stepper.frame(a, b, 7.0 * dt, substeps=8)   # given substeps: no refresh
    # Reference: 8 equal substeps of 7 dt / 8, loads at their midpoints, ending at 7 dt.
    assert stepper.step == 8 and stepper.time == 7.0 * dt
    assert np.allclose(times, (np.arange(8) + 0.5) * 7.0 * dt / 8, rtol=1e-12)
    estimate = solver.stable_dt(a)
    a, b = stepper.frame(a, b, 10.0 * dt)
    # Reference: the fewest equal substeps below the estimate at the frame's start (fewer
    # than the 10 steps after which it would be refreshed).
    n = math.ceil(3.0 * dt / estimate)
    assert n < 10 and stepper.step == 8 + n and stepper.time == 10.0 * dt
    assert stepper.dt_min == pytest.approx(min(7.0 * dt / 8, 3.0 * dt / n), rel=1e-12)
