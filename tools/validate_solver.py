"""Validation of the explicit solver at full resolution, written to VALIDATION.md.

Measures (1) the cantilever's tip deflection under its own weight against
Euler-Bernoulli / Timoshenko at several element sizes, for the edge-smoothed and the
element deviatoric strain, nodal and element volumetric options, with the observed
convergence order; (2) the finger's quasi-static tip
displacement against pressure, from 0 to the pressure at which facing gap walls first
touch, at two resolutions, contact off.

    python tools/validate_solver.py                       # the defaults below
    python tools/validate_solver.py --cantilever-mm 2.5 1.667 1.25 --finger-mm 3 2
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time

import numpy as np

from warpfinger.geometry.gaps import gap_pairs
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit
from newton_relax import NewtonAsRelax
from validation_md import write_section

RELAX_TOL = 1e-3
NEWTON_TOL = 1e-6
"""Newton's residual tolerance: cheap near its quadratic convergence, and 1e-3 is not
tight enough for the finger's soft bending (measured on the 8 mm finger at 2 kPa: tip
1.05 % short at 1e-3, 1e-6 of it at 1e-4)."""


def _tol(equilibrium: str) -> float:
    return NEWTON_TOL if equilibrium == "newton" else RELAX_TOL


def cantilever(h_mm: float, volumetric: str, equilibrium: str = "newton",
               deviatoric: str = "edge") -> dict:
    """Static tip deflection of the cantilever scene at grid spacing h_mm."""
    layers = max(1, round(5.0 / h_mm))
    scene = load_scene("cantilever", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                      f'solver.volumetric="{volumetric}"',
                                      f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverExplicit(model, scene.solver)
    if equilibrium == "newton":
        solver = NewtonAsRelax(model, scene, solver)
    state = model.state()
    start = time.perf_counter()
    result = solver.relax(state, model.control(), tol=_tol(equilibrium))
    wall = time.perf_counter() - start
    tip = np.abs(mesh.points[:, 0] - scene.geometry.length) < 1e-9
    delta = -np.mean(state.positions()[tip, 2] - mesh.points[tip, 2])
    g, m = scene.geometry, scene.material
    L, W, H = g.length - scene.clamp.length, g.width, g.height
    q = m.density * abs(scene.gravity.acceleration[2]) * W * H
    E = 2.0 * m.mu * (1.0 + m.poisson_ratio)
    # Euler-Bernoulli delta = q L^4 / (8 E I); Timoshenko adds q L^2 / (2 kappa G A).
    eb = q * L**4 / (8.0 * E * W * H**3 / 12.0)
    timo = eb + q * L**2 / (2.0 * (5.0 / 6.0) * m.mu * W * H)
    return {"h_mm": h_mm, "layers": layers, "tets": mesh.tet_count, "volumetric": volumetric,
            "deviatoric": deviatoric,
            "delta_mm": delta * 1e3, "eb_mm": eb * 1e3, "timoshenko_mm": timo * 1e3,
            "ratio": delta / timo, "steps": result.steps, "converged": result.converged,
            "wall_s": wall}


def finger_sweep(h_mm: float, layers: int, pressures_kpa, equilibrium="newton",
                 deviatoric="auto") -> dict:
    """Quasi-static tip displacement and gap openings of the finger, contact off."""
    scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                   "contact.enabled=false", f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverExplicit(model, scene.solver)
    if equilibrium == "newton":
        solver = NewtonAsRelax(model, scene, solver)
    probes = make_probes(scene, mesh)
    pairs = gap_pairs(scene.geometry, mesh.points)
    state, control = model.state(), model.control()
    rows, settled_tip = [], None
    start = time.perf_counter()
    for p in [0.0, *pressures_kpa]:
        control.set_pressure(p * 1e3)
        result = solver.relax(state, control, tol=_tol(equilibrium))
        x = state.positions()
        tip, _, _ = probes.read(x)
        settled_tip = tip if settled_tip is None else settled_tip
        opening = pairs.openings(x)
        rows.append({"p_kpa": p, "tip_dx_mm": (tip - settled_tip)[0] * 1e3,
                     "tip_dz_mm": (tip - settled_tip)[2] * 1e3,
                     "min_opening_mm": float(opening.min() * 1e3),
                     "steps": result.steps, "converged": result.converged})
        print(f"  h {h_mm} mm: p {p:5.1f} kPa  tip dz {rows[-1]['tip_dz_mm']:+8.3f} mm  "
              f"min gap {rows[-1]['min_opening_mm']:6.3f} mm  ({result.steps} steps)",
              file=sys.stderr)
        if opening.min() <= 0.0:
            break
    return {"h_mm": h_mm, "layers": layers, "tets": mesh.tet_count, "rows": rows,
            "wall_s": time.perf_counter() - start}


def touch_pressure(rows) -> float | None:
    """Pressure [kPa] where the smallest gap opening reaches zero (linear interpolation)."""
    for a, b in zip(rows[:-1], rows[1:]):
        if a["min_opening_mm"] > 0 >= b["min_opening_mm"]:
            f = a["min_opening_mm"] / (a["min_opening_mm"] - b["min_opening_mm"])
            return a["p_kpa"] + f * (b["p_kpa"] - a["p_kpa"])
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cantilever-mm", type=float, nargs="*", default=[5.0, 2.5, 5 / 3, 1.25])
    ap.add_argument("--cantilever-deviatoric", choices=("edge", "element"), nargs="+",
                    default=["edge", "element"], help="deviatoric schemes of the cantilever")
    ap.add_argument("--element-mm", type=float, nargs="*", default=[2.5])
    ap.add_argument("--finger-mm", type=float, nargs="*", default=[3.0, 2.0])
    ap.add_argument("--finger-layers", type=int, default=2)
    ap.add_argument("--equilibrium", choices=("newton", "relax"), default="newton",
                    help="static solver of the finger levels (default newton)")
    ap.add_argument("--deviatoric", choices=("auto", "edge", "element"), default="auto",
                    help="deviatoric strain of the finger sweep (default: the scene's)")
    ap.add_argument("--pressures-kpa", type=float, nargs="*",
                    default=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0])
    args = ap.parse_args(argv)
    machine = f"{platform.processor() or platform.machine()}, {platform.system()}, one core"
    command = "python tools/validate_solver.py " + " ".join(sys.argv[1:])

    if args.cantilever_mm or args.element_mm:
        rows = [cantilever(h, "nodal", args.equilibrium, dev)
                for dev in args.cantilever_deviatoric for h in args.cantilever_mm]
        rows += [cantilever(h, "element", args.equilibrium, dev)
                 for dev in args.cantilever_deviatoric for h in args.element_mm]
        lines = [f"Command: `{command}` ({machine}). Cantilever scene, g = 0.005 m/s^2, "
                 f"nu = 0.49, static ({args.equilibrium}) to residual {_tol(args.equilibrium):g}. "
                 "delta_T is Timoshenko (Euler-Bernoulli q L^4 / (8 E I) plus "
                 "q L^2 / (2 kappa G A)).", "",
                 "| h [mm] | layers | tets | deviatoric | volumetric | delta [mm] | "
                 "delta_EB [mm] | delta / delta_T | steps | wall [s] |",
                 "|---|---|---|---|---|---|---|---|---|---|"]
        for r in rows:
            lines.append(f"| {r['h_mm']:.3g} | {r['layers']} | {r['tets']:,} | {r['deviatoric']} "
                         f"| {r['volumetric']} "
                         f"| {r['delta_mm']:.5f} | {r['eb_mm']:.5f} | {r['ratio']:.4f} | "
                         f"{r['steps']}{'' if r['converged'] else ' (not converged)'} | "
                         f"{r['wall_s']:.0f} |")
        lines.append("")
        for dev in ("edge", "element"):
            nodal = [r for r in rows if r["volumetric"] == "nodal" and r["deviatoric"] == dev]
            orders = []
            for a, b in zip(nodal[:-1], nodal[1:]):
                ea, eb = 1 - a["ratio"], 1 - b["ratio"]
                if ea > 0 and eb > 0:
                    orders.append(f"{math.log(ea / eb) / math.log(a['h_mm'] / b['h_mm']):.2f} "
                                  f"({a['h_mm']:.3g} -> {b['h_mm']:.3g} mm)")
            if orders:
                lines.append(f"- Observed order of the error 1 - delta / delta_T, {dev} "
                             "deviatoric, nodal volume: " + ", ".join(orders) + ".")
        lines.append("- delta_T is not the exact 3D answer: the plain element's three-mesh "
                     "Richardson limit (1.667 / 1.25 / 1.0 mm, tests/test_solver_explicit.py) is "
                     "0.983 delta_T (the clamp also holds the root's Poisson contraction), so an "
                     "error near 0.02 is converged; the edge scheme's stops falling there.")
        write_section("Explicit solver: cantilever against beam theory", "\n".join(lines) + "\n")

    if args.finger_mm:
        sweeps = [finger_sweep(h, args.finger_layers, args.pressures_kpa, args.equilibrium,
                               args.deviatoric) for h in args.finger_mm]
        dev = "element" if args.deviatoric == "auto" else args.deviatoric
        lines = [f"Command: `{command}` ({machine}). Default finger, contact off, {dev} "
                 "deviatoric strain, quasi-static "
                 f"({args.equilibrium}, residual tol {_tol(args.equilibrium):g}), "
                 f"{args.finger_layers} elements through the walls; "
                 "tip displacement from the settled state; min gap = smallest opening of "
                 "the six gaps (2.5 mm at rest).", "",
                 "| p [kPa] | " + " | ".join(f"tip dz, h {s['h_mm']:g} mm [mm] | min gap [mm]"
                                             for s in sweeps) + " |",
                 "|---|" + "---|---|" * len(sweeps)]
        pressures = sorted({r["p_kpa"] for s in sweeps for r in s["rows"]})
        for p in pressures:
            cells = []
            for s in sweeps:
                r = next((r for r in s["rows"] if r["p_kpa"] == p), None)
                cells += ([f"{r['tip_dz_mm']:+.3f}", f"{r['min_opening_mm']:.3f}"] if r
                          else ["", ""])
            lines.append(f"| {p:g} | " + " | ".join(cells) + " |")
        lines.append("")
        for s in sweeps:
            tp = touch_pressure(s["rows"])
            lines.append(f"- h {s['h_mm']:g} mm ({s['tets']:,} tets): walls first touch at "
                         + (f"{tp:.2f} kPa" if tp is not None else "above the last pressure")
                         + f"; wall time {s['wall_s']:.0f} s.")
        if len(sweeps) >= 2:
            a, b = sweeps[0]["rows"], sweeps[1]["rows"]
            common = [(x, y) for x in a for y in b if x["p_kpa"] == y["p_kpa"] and x["p_kpa"] > 0
                      and x["min_opening_mm"] > 0 and y["min_opening_mm"] > 0]
            if common:
                worst = max(abs(x["tip_dz_mm"] / y["tip_dz_mm"] - 1) for x, y in common)
                lines.append(f"- Largest relative change of the tip dz between the two sizes "
                             f"below touch: {100 * worst:.2f} %.")
        title = "Explicit solver: finger tip against pressure, contact off"
        if args.finger_layers != 2:  # the default meshes' sections stay as they are
            title += f", {args.finger_layers} elements through the walls"
        write_section(title + ("" if dev == "element" else ", edge-smoothed deviatoric strain"),
                      "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
