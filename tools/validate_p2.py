"""Quadratic against linear tetrahedra under refinement, written to VALIDATION.md.

``cantilever``: the cantilever scene's quasi-static deflection under its own weight (tip =
the material point at the end face's centre), P2 with 2, 3, 4 elements through the height
and P1 with 4, 6, 8, at Poisson ratios 0.3, 0.49, 0.499; the reference is each family's
Richardson extrapolation d(h) = d0 + C h^p through its three meshes (p solved from them),
with Euler-Bernoulli + Timoshenko shear beside it. Section "Quadratic tetrahedra: cantilever".

``finger``: the finger's quasi-static tip under pressure (Newton, ``SolverStatic``) on
several (order, grid, layers) meshes; the error of a mesh at p is |u(p) - u_ref(p)| /
|u_ref(p)| with u(p) = tip(p) - tip(0) the motion the pressure makes (the gravity settle
taken out) and the reference the first mesh given (default P2, 3 mm, 2 elements through
the walls). Contact off up to 4 kPa, on at 10 kPa. Section "Quadratic tetrahedra: finger".

    python tools/validate_p2.py cantilever
    python tools/validate_p2.py infsup
    python tools/validate_p2.py finger --meshes 2:3:2 2:6:1 1:6:1 1:3:2 1:2:2

``contact``: where Newton statics with contact is out of reach (the walls touch from about
8 kPa; the P2 6 mm solve from 9 to 10 kPa stalls), the level case's dynamic run stands in
for the quasi-static one: ``simulate --pressure-kpa 10 --duration-s 1`` (0.5 s ramp, then
the 0.5 s hold, damping 20 /s: a transient decays by exp(-5) over the hold) on each mesh;
u = tip(end of the hold) - settled tip, error |u - u_ref| / |u_ref| against the first
folder. Section "Quadratic tetrahedra: finger at 10 kPa with contact".

    python tools/validate_p2.py contact --runs runs/p2_3_2 runs/p2_6_1 --labels "P2 3/2" "P2 6/1"
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

from warpfinger.fem.contact import ContactPenalty
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.gaps import gap_pairs
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene
from warpfinger.sensing.probes import make_probes
from validation_md import write_section

TOL = 1e-7
"""Newton tolerance (largest out-of-balance force over the reference force): far below
the differences measured here."""


def _machine() -> str:
    return f"{platform.processor() or platform.machine()}, {platform.system()}"


def cantilever(order: int, layers: int, nu: float, mass: str = "consistent") -> dict:
    """Static deflection at the end face's centre under gravity [mm]."""
    h = 5.0 / layers
    scene = load_scene("cantilever", [f"mesh.max_size_mm={h}", f"mesh.min_layers={layers}",
                                      f"mesh.order={order}",
                                      f"material.poisson_ratio={nu}",
                                      'solver.deviatoric="element"',
                                      f'solver.pressure_mass="{mass}"', 'solver.kind="implicit"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    solver = SolverStatic(model, scene.solver)
    state, control = model.state(), model.control()
    start = time.perf_counter()
    solver.solve(state, control, tol=TOL)
    g = scene.geometry
    point = np.array([[g.length, 0.5 * g.width, 0.5 * g.height]])
    elems, w = mesh.locator().locate(point)
    u = mesh.locator().interpolate(state.positions() - model.rest_positions_np, elems, w)[0]
    m = scene.material
    L, W, H = g.length - scene.clamp.length, g.width, g.height
    q = m.density * abs(scene.gravity.acceleration[2]) * W * H
    E = 2.0 * m.mu * (1.0 + m.poisson_ratio)
    eb = q * L**4 / (8.0 * E * W * H**3 / 12.0)        # Euler-Bernoulli q L^4 / (8 E I)
    timo = eb + q * L**2 / (2.0 * (5.0 / 6.0) * m.mu * W * H)   # + q L^2 / (2 kappa G A)
    return {"order": order, "layers": layers, "nu": nu, "nodes": model.node_count, "mass": mass,
            "tets": model.tet_count, "delta_mm": -u[2] * 1e3, "timoshenko_mm": timo * 1e3,
            "wall_s": time.perf_counter() - start}


def richardson(h, d) -> tuple[float, float]:
    """(d0, p) of d = d0 + C h^p through three (h, d), h decreasing (bisection on p)."""
    h, d = np.asarray(h, float), np.asarray(d, float)
    target = (d[0] - d[1]) / (d[1] - d[2])

    def ratio(p):
        return (h[0] ** p - h[1] ** p) / (h[1] ** p - h[2] ** p)

    lo, hi = 0.05, 12.0
    if not (ratio(lo) - target) * (ratio(hi) - target) < 0:
        return float("nan"), float("nan")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if (ratio(lo) - target) * (ratio(mid) - target) <= 0:
            hi = mid
        else:
            lo = mid
    p = 0.5 * (lo + hi)
    C = (d[1] - d[2]) / (h[1] ** p - h[2] ** p)
    return float(d[2] - C * h[2] ** p), float(p)


FAMILIES = (("P2", 2, "consistent", (2, 3, 4)), ("P2 lumped", 2, "lumped", (2, 3, 4)),
            ("P1", 1, "lumped", (6, 9, 12)))
"""(label, order, pressure mass, elements through the height) of the cantilever table."""


def run_cantilever(args) -> int:
    rows = {}
    for nu in args.nu:
        for label, order, mass, layer_set in FAMILIES:
            for n in layer_set:
                r = cantilever(order, n, nu, mass)
                rows.setdefault((nu, label), []).append(r)
                print(f"  {label} nu {nu} layers {n}: {r['delta_mm']:.5f} mm "
                      f"({r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    lines = [f"Command: `python tools/validate_p2.py cantilever` ({_machine()}). The "
             "cantilever scene (118 x 10 x 5 mm, clamp 12 mm, gravity 0.005 m/s^2), grid "
             "5/n mm for n elements through the height, Newton to 1e-7; deflection at the "
             "end face's centre. P2: quadratic tets with the consistent pressure mass "
             "(Taylor-Hood P2/P1); P2 lumped: the corner volume v_a / V_a (what the "
             "explicit solver steps); P1: linear tets, nodal volume, element strain. d0: "
             "each family's Richardson extrapolation through its three meshes (observed "
             "order p). Theory: Euler-Bernoulli + Timoshenko shear.", "",
             "| nu | element | n: deflection [mm] | d0 [mm] | p | coarsest / P2's d0 "
             "| theory [mm] |", "|---|---|---|---|---|---|---|"]
    notes = []
    for nu in args.nu:
        d0_ref = None
        for label, *_ in FAMILIES:
            sel = rows[(nu, label)]
            d0, p = richardson([1.0 / r["layers"] for r in sel], [r["delta_mm"] for r in sel])
            d0_ref = d0 if d0_ref is None else d0_ref
            cells = ", ".join(f"{r['layers']}: {r['delta_mm']:.4f}" for r in sel)
            lines.append(f"| {nu} | {label} | {cells} | {d0:.4f} | {p:.2f} | "
                         f"{sel[0]['delta_mm'] / d0_ref:.4f} | {sel[0]['timoshenko_mm']:.4f} |")
            if label == "P1":
                notes.append(f"- nu = {nu}: P1's extrapolation / P2's = {d0 / d0_ref:.4f}; "
                             f"P2 with 2 elements through the height / P2's extrapolation "
                             f"= {rows[(nu, 'P2')][0]['delta_mm'] / d0_ref:.4f}.")
    lines += ["", *notes, "", "Meshes (nu = %g): " % args.nu[0] + "; ".join(
        f"{label} n={r['layers']}: {r['nodes']:,} nodes, {r['wall_s']:.0f} s"
        for label, *_ in FAMILIES for r in rows[(args.nu[0], label)]) + "."]
    write_section("Quadratic tetrahedra: cantilever", "\n".join(lines) + "\n")
    return 0


FINGER_TOL = 1e-6
"""Newton tolerance of the finger solves (1e-7 costs a third more iterations; the tip
moves by under 1e-4 of itself between the two, measured on the 6 mm P2 finger)."""


def finger(order: int, h_mm: float, layers: int, off_kpa, on_kpa, log,
           mass: str = "consistent") -> dict:
    """Tip motion u(p) = tip(p) - tip(0) [mm] of the finger, quasi-static: contact off
    through ``off_kpa``, then contact on from there through ``on_kpa``. The switch is
    exact while no facing walls are within the contact thickness (the smallest gap
    opening there is recorded)."""
    axes = [float(v) for v in str(h_mm).split("x")]   # "6x3x3": x, y, z spacings [mm]
    scene = load_scene("pneunet", [f"mesh.max_size_mm={max(axes)}", f"mesh.min_layers={layers}",
                                   f"mesh.order={order}",
                                   f'solver.pressure_mass="{mass}"', 'solver.kind="implicit"'])
    mesh = build_mesh(scene, max_size=[a * 1e-3 for a in axes] if len(axes) == 3 else None)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    pairs = gap_pairs(scene.geometry, mesh.points)
    state = model.state()
    previous, tip0, out, its = None, None, {}, {}
    start = time.perf_counter()
    solver = SolverStatic(model, scene.solver)
    gap_at_switch = None
    for contact, pressures in ((False, [0.0, *off_kpa]), (True, on_kpa)):
        if contact and not pressures:
            break
        if contact:
            gap_at_switch = float(pairs.openings(state.positions()).min() * 1e3)
            solver = SolverStatic(model, scene.solver,
                                  contact=ContactPenalty.from_config(model, scene.contact))
        for p in pressures:
            control = model.control()
            control.set_pressure(p * 1e3)
            res = solver.solve(state, control, tol=FINGER_TOL, previous=previous)
            previous = control
            tip = probes.read(state.positions())[0]
            tip0 = tip if tip0 is None else tip0
            out[f"{p:g}"] = ((tip - tip0) * 1e3).tolist()
            its[f"{p:g}"] = res.iterations
            log(f"  P{order} {mass} {h_mm} mm x{layers} contact {contact}: {p:5.1f} kPa  u = "
                f"{np.round(out[f'{p:g}'], 3)} mm  ({res.iterations} its, "
                f"{time.perf_counter() - start:.0f} s)")
    return {"order": order, "h_mm": h_mm, "layers": layers, "nodes": model.node_count,
            "tets": model.tet_count, "u_mm": out, "iterations": its,
            "gap_at_switch_mm": gap_at_switch, "wall_s": time.perf_counter() - start}


def _gap(r) -> str:
    g = r.get("gap_at_switch_mm")
    return "-" if g is None else f"{g:.2f}"


def run_finger(args) -> int:
    cache = Path(args.cache)
    done = json.loads(cache.read_text()) if cache.exists() else {}

    def log(text):
        print(text, file=sys.stderr, flush=True)

    for spec in args.meshes:
        order, h, layers, *mass = spec.split(":")
        if spec not in done:
            done[spec] = finger(int(order), h, int(layers), args.off_kpa, args.on_kpa,
                                log, *mass)
            cache.write_text(json.dumps(done))   # finished meshes survive an interrupt
    ref_spec = args.meshes[0]
    r_order, r_h, r_layers, *_ = ref_spec.split(":")
    lines = [f"Command: `python tools/validate_p2.py finger --meshes {' '.join(args.meshes)} "
             f"--off-kpa {' '.join(f'{p:g}' for p in args.off_kpa)} --on-kpa "
             f"{' '.join(f'{p:g}' for p in args.on_kpa)} --report-kpa "
             f"{' '.join(f'{p:g}' for p in args.report_kpa)}` "
             f"({_machine()}). Quasi-static (Newton, tolerance 1e-6), the default finger "
             "geometry; u(p) = tip(p) - tip(0), the motion pressure makes after the gravity "
             "settle. P2: consistent pressure mass unless marked lumped. A grid 6x3x3 has its x, "
             "y and z spacings apart. Error = |u - u_ref| / "
             f"|u_ref| against the reference P{r_order} at {r_h} mm with {r_layers} elements "
             "through the walls (first row). Contact off up to "
             f"{args.off_kpa[-1]:g} kPa, then on (from that state) through the higher "
             "pressures where a row has them; 'gap' is the smallest opening of the facing "
             "chamber walls at the switch (contact acts below 0.2 mm). A value without an "
             "error has no reference value at that pressure.", ""]
    cols = list(args.report_kpa)
    lines.append("| element | grid [mm] | layers | nodes | " + " | ".join(
        f"{p:g} kPa{' contact' if p > args.off_kpa[-1] else ''}: |u| [mm] (error)"
        for p in cols) + " | gap [mm] | Newton its | wall [s] |")
    lines.append("|---|---|---|---|" + "---|" * len(cols) + "---|---|---|")
    for spec in args.meshes:
        order, h, layers, *mass = spec.split(":")
        r, ref = done[spec], done[ref_spec]
        cells = []
        for p in cols:
            if f"{p:g}" not in r["u_mm"]:
                cells.append("-")
                continue
            u = np.array(r["u_mm"][f"{p:g}"])
            if f"{p:g}" not in ref["u_mm"]:
                cells.append(f"{np.linalg.norm(u):.3f}")
                continue
            ur = np.array(ref["u_mm"][f"{p:g}"])
            err = np.linalg.norm(u - ur) / np.linalg.norm(ur)
            cells.append(f"{np.linalg.norm(u):.3f} ({100 * err:.2f} %)")
        label = f"P{order}" + (f" {mass[0]}" if mass and order == "2" else "")
        lines.append(f"| {label} | {h} | {layers} | {r['nodes']:,} | " + " | ".join(cells)
                     + f" | {_gap(r)} | {sum(r['iterations'].values())} "
                     f"| {r['wall_s']:.0f} |")
    write_section("Quadratic tetrahedra: finger", "\n".join(lines) + "\n")
    if args.fixture:
        ref = done[ref_spec]
        Path(args.fixture).write_text(json.dumps({
            "reference": ref_spec, "command": "python tools/validate_p2.py finger",
            "off_kpa": args.off_kpa, "on_kpa": args.on_kpa, "tolerance": FINGER_TOL,
            "nodes": ref["nodes"], "u_mm": ref["u_mm"]}, indent=1) + "\n")
    return 0


def run_infsup(args) -> int:
    from warpfinger.fem.terms.volumetric_corner import inf_sup_constant
    from warpfinger.geometry.boxes import BoxSolid
    from warpfinger.geometry.mesh import elevate
    from warpfinger.geometry.mesher import mesh_solid

    scene = load_scene("cantilever", ["geometry.length_mm=20", "clamp.length_mm=1"])
    rows = []
    for n in args.n:
        solid = BoxSolid(extent=((0.0, 0.0, 0.0), (1.0, 1.0, 1.0)), voids=(),
                         breaks=tuple(np.array([0.0, 1.0]) for _ in range(3)), chamber_count=0)
        model = build_model(scene, elevate(mesh_solid(solid, max_size=1.0 / n, min_layers=n)))
        rows.append((n, model.node_count, *(inf_sup_constant(model, m)
                                            for m in ("lumped", "consistent"))))
        print(f"  n {n}: {rows[-1]}", file=sys.stderr, flush=True)
    lines = [f"Command: `python tools/validate_p2.py infsup` ({_machine()}). The discrete "
             "inf-sup constant beta_h of P2 displacements with the corner-node (P1) volume "
             "field on the unit cube, n x n x n cells of six tets, every boundary node held "
             "(`warpfinger/fem/terms/volumetric_corner.py`, `inf_sup_constant`): the square "
             "root of the smallest non-zero eigenvalue of B A^-1 B^T q = beta^2 M q. A "
             "stable pair keeps it away from 0 as h falls.", "",
             "| n (h = 1/n) | nodes | beta_h, lumped M | beta_h, consistent M |",
             "|---|---|---|---|"]
    lines += [f"| {n} | {nodes:,} | {a:.4f} | {b:.4f} |" for n, nodes, a, b in rows]
    write_section("Quadratic tetrahedra: inf-sup", "\n".join(lines) + "\n")
    return 0


def run_contact(args) -> int:
    from warpfinger.run.runs import load_run, load_summary

    rows = []
    for folder, label in zip(args.runs, args.labels or args.runs):
        [case] = [c for c in load_run(folder) if c.name == args.case]
        summary = load_summary(folder)
        tip = case["tip_m"][-1] - case["settled_tip_m"]
        rows.append((label, summary["node_count"], summary["cases"][args.case]["steps"],
                     summary["cases"][args.case].get("wall_s"), 1e3 * tip,
                     float(case["time_s"][-1])))
    ref = rows[0][4]
    lines = [f"Command: `python tools/validate_p2.py contact --runs {' '.join(args.runs)}` "
             f"({_machine()}); the runs: `warpfinger simulate pneunet --pressure-kpa 10 "
             "--duration-s 1.0 --set mesh.order=2 --set mesh.min_layers=L --max-size-mm H` "
             "(explicit, contact on, damping 20 /s: 0.5 s ramp to 10 kPa, then 0.5 s hold). "
             "u = tip at the end of the hold - settled tip; error |u - u_ref| / |u_ref| "
             "against the first row.", "",
             "| mesh | nodes | steps | wall [s] | u [mm] | |u| [mm] | error |",
             "|---|---|---|---|---|---|---|"]
    for label, nodes, steps, wall, u, t in rows:
        err = np.linalg.norm(u - ref) / np.linalg.norm(ref)
        lines.append(f"| {label} | {nodes:,} | {steps:,} | "
                     f"{'-' if wall is None else f'{wall:.0f}'} | "
                     f"({u[0]:.3f}, {u[1]:.3f}, {u[2]:.3f}) | {np.linalg.norm(u):.3f} | "
                     f"{100 * err:.2f} % |")
    write_section("Quadratic tetrahedra: finger at 10 kPa with contact", "\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("cantilever")
    c.add_argument("--nu", type=float, nargs="+", default=[0.3, 0.49, 0.499])
    f = sub.add_parser("finger")
    f.add_argument("--meshes", nargs="+", default=["2:3:2", "2:6:1", "2:6:1:lumped", "1:6:1", "1:3:2", "1:2:2"],
                   help="order:grid_mm:layers[:lumped|consistent] (grid_mm one spacing or "
                        "x, y, z ones as 6x3x3; P2's pressure mass, default consistent), the "
                        "reference first")
    f.add_argument("--off-kpa", type=float, nargs="+", default=[2.0, 4.0])
    f.add_argument("--on-kpa", type=float, nargs="*", default=[6.0, 8.0, 9.0, 10.0],
                   help="contact-on pressures after the contact-off ones (none: stop there)")
    f.add_argument("--report-kpa", type=float, nargs="+", default=[2.0, 4.0, 10.0])
    f.add_argument("--fixture", default=str(Path(__file__).resolve().parents[1] / "tests"
                                            / "fixtures" / "p2_finger_reference.json"),
                   help="where the reference's tip motions go for tests/test_p2_finger.py "
                        "('' for nowhere)")
    f.add_argument("--cache", default="validate_p2_finger.json",
                   help="finished meshes are kept here and not rerun")
    k = sub.add_parser("contact")
    k.add_argument("--runs", nargs="+", required=True, help="simulate folders, reference first")
    k.add_argument("--labels", nargs="*", default=None)
    k.add_argument("--case", default="p10kPa")
    i = sub.add_parser("infsup")
    i.add_argument("--n", type=int, nargs="+", default=[2, 3, 4, 6])
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    return {"cantilever": run_cantilever, "finger": run_finger,
            "infsup": run_infsup, "contact": run_contact}[args.what](args)


if __name__ == "__main__":
    sys.exit(main())
