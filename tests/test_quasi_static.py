"""Quasi-static solves of the finger: continuation agrees with a direct solve, and the
finger bends toward its bottom face, more with more pressure (coarse mesh, contact off)."""

import numpy as np
import pytest

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit

TOL = 1e-3


@pytest.fixture(scope="module")
def coarse_finger():
    scene = load_scene("pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1",
                                   "contact.enabled=false"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverExplicit(model, scene.solver)
    state, control = model.state(), model.control()
    assert solver.relax(state, control, tol=TOL).converged
    settled = model.state()
    settled.assign(state)
    return model, solver, make_probes(scene, mesh), settled


def tip_after(model, solver, probes, start, pressures_pa):
    state, control = model.state(), model.control()
    state.assign(start)
    tip0 = probes.read(start.positions())[0]
    tips = []
    for p in pressures_pa:
        control.set_pressure(p)
        result = solver.relax(state, control, tol=TOL)
        assert result.converged
        tips.append(probes.read(state.positions())[0] - tip0)
    return np.array(tips)


@pytest.mark.slow
def test_continuation_matches_direct_solve_and_bends_down(coarse_finger):
    model, solver, probes, settled = coarse_finger
    direct = tip_after(model, solver, probes, settled, [4e3])[-1]
    steps = tip_after(model, solver, probes, settled, [2e3, 4e3])
    # Each solve stops when what is left of its slowest mode is below TOL of its
    # displacement (SolverExplicit.relax), so two solves of the same equilibrium differ
    # by at most about 2 TOL of the displacement.
    assert np.linalg.norm(steps[-1] - direct) <= 2 * TOL * np.linalg.norm(direct)
    # Inflated chambers push on each other above the strain-limiting bottom layer:
    # the tip moves toward the bottom face (-z), more at 4 kPa than at 2 kPa.
    assert steps[0][2] < 0 and steps[1][2] < steps[0][2]
