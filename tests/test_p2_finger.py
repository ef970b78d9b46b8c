"""The quick finger mesh against the refined quadratic reference of tools/validate_p2.py.

The reference (P2, 3 mm grid, two elements through the walls, quasi-static Newton to 1e-6)
is too large for CI; its tip motions u(p) = tip(p) - tip(0) are recorded in
tests/fixtures/p2_finger_reference.json by ``python tools/validate_p2.py finger`` (the run
that writes VALIDATION.md, "Quadratic tetrahedra: finger"). On the quick mesh (6 mm, one
element through the walls) quadratic elements must bring the tip at least twice as close
to the reference as linear ones at 2 and 4 kPa, contact off: measured 6.6 % against about
20 % (VALIDATION.md); the issue's 1 % bar for this mesh is not met, and this test does not
claim it.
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


def tip_motions(order: int, pressures, tol: float, grid_mm: float = 6.0) -> dict:
    """u(p) [mm] of the one-layer finger, quasi-static from the gravity settle."""
    scene = load_scene("pneunet", [f"mesh.max_size_mm={grid_mm}", "mesh.min_layers=1",
                                   f"mesh.order={order}", 'solver.kind="implicit"',
                                   "contact.enabled=false"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverStatic(model, scene.solver)
    probes = make_probes(scene, mesh)
    state, previous, tip0, out = model.state(), None, None, {}
    for p in [0.0, *pressures]:
        control = model.control()
        control.set_pressure(p * 1e3)
        solver.solve(state, control, tol=tol, previous=previous)
        previous = control
        tip = probes.read(state.positions())[0]
        tip0 = tip if tip0 is None else tip0
        out[p] = (tip - tip0) * 1e3
    return out


def test_quadratic_elements_halve_the_quick_mesh_error_at_least():
    ref = json.loads(FIXTURE.read_text())
    p1 = tip_motions(1, ref["off_kpa"], ref["tolerance"])
    p2 = tip_motions(2, ref["off_kpa"], ref["tolerance"])
    for p in ref["off_kpa"]:
        u_ref = np.array(ref["u_mm"][f"{p:g}"])
        e1 = np.linalg.norm(p1[p] - u_ref) / np.linalg.norm(u_ref)
        e2 = np.linalg.norm(p2[p] - u_ref) / np.linalg.norm(u_ref)
        # err(P2) <= err(P1) / 2 (the Newton tolerance moves either tip by ~1e-4 of itself).
        assert e2 <= 0.5 * e1, (p, e1, e2)


def test_quadratic_3_mm_one_layer_meets_the_two_percent_bar():
    """P2 at 3 mm with one element through the walls (24,624 nodes, a third of the
    reference's): within 2 % of the reference at 2 and 4 kPa, contact off (the accuracy
    bar of the study's configuration; measured 1.6 %, VALIDATION.md)."""
    ref = json.loads(FIXTURE.read_text())
    u = tip_motions(2, ref["off_kpa"], ref["tolerance"], grid_mm=3.0)
    for p in ref["off_kpa"]:
        u_ref = np.array(ref["u_mm"][f"{p:g}"])
        # |u - u_ref| / |u_ref| <= 2 %.
        assert np.linalg.norm(u[p] - u_ref) <= 0.02 * np.linalg.norm(u_ref), (p, u[p], u_ref)
