"""The coarse quadratic finger against the refined reference of tools/validate_p2.py.

The reference (P2, 3 mm grid, two elements through the walls, quasi-static Newton to 1e-6)
is too large for CI; its tip motions u(p) = tip(p) - tip(0) are recorded in
tests/fixtures/p2_finger_reference.json by ``python tools/validate_p2.py finger`` (the run
that writes VALIDATION.md, "Quadratic tetrahedra: finger"). Here the 6 mm finger with one
element through the walls follows the same load path and must be within 1 % of it at 2 and
4 kPa with contact off (the issue's accuracy bar; the measured errors are in VALIDATION.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene
from warpfinger.sensing.probes import make_probes

FIXTURE = Path(__file__).parent / "fixtures" / "p2_finger_reference.json"


def test_coarse_p2_finger_is_within_one_percent_of_the_reference():
    ref = json.loads(FIXTURE.read_text())
    scene = load_scene("pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1", "mesh.order=2",
                                   'solver.kind="implicit"', "contact.enabled=false"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverStatic(model, scene.solver)
    probes = make_probes(scene, mesh)
    state, previous, tip0 = model.state(), None, None
    for p in [0.0, *ref["off_kpa"]]:
        control = model.control()
        control.set_pressure(p * 1e3)
        solver.solve(state, control, tol=ref["tolerance"], previous=previous)
        previous = control
        tip = probes.read(state.positions())[0]
        tip0 = tip if tip0 is None else tip0
        if p == 0.0:
            continue
        u, u_ref = (tip - tip0) * 1e3, np.array(ref["u_mm"][f"{p:g}"])
        # |u - u_ref| / |u_ref| <= 1 %: the bar of the coarse mesh against the reference.
        assert np.linalg.norm(u - u_ref) <= 0.01 * np.linalg.norm(u_ref), (p, u, u_ref)
