"""Validation of the bend-sensor substrate (warpfinger.fem.substrate), written to VALIDATION.md.

Measures the time-step cost of the films' axial stiffness on the default mesh for several
``stiffness_scale`` values, and, on a coarse finger under pressure (quasi-static), how the
films' effect (strain under the sensors, tip displacement) converges as the scale grows.

    python tools/validate_substrate.py                                   # defaults below
    python tools/validate_substrate.py --finger-mm 6 --scales 0.05 1 --pressure-kpa 4
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.sensing.sensors import axial_strain, paper_points_x
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.substrate import SubstrateStrip
from validation_md import write_section



def silicone_axial(scene) -> float:
    """Axial stiffness of the silicone bottom layer under a film, E_s h_b w [N], with the
    small-strain Young's modulus E_s = 3 mu0 (incompressible limit)."""
    return 3.0 * scene.material.mu * scene.geometry.bottom * scene.substrate.width


def dt_costs(h_mm: float, layers: int, scales) -> list[dict]:
    """stable_dt with the films at each scale against without, at rest."""
    rows = []
    for scale in scales:
        scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                       "substrate.enabled=true",
                                       f"substrate.stiffness_scale={scale}"])
        mesh = build_mesh(scene)
        model = build_model(scene, mesh)
        sub = SubstrateStrip.from_scene(model, scene)
        state = model.state()
        plain = SolverExplicit(model, scene.solver).stable_dt(state)
        with_films = SolverExplicit(model, scene.solver, substrate=sub).stable_dt(state)
        rows.append({"scale": scale, "tets": mesh.tet_count, "bars": sub.bar_count,
                     "etw": sub.axial_stiffness, "ratio": sub.axial_stiffness
                     / silicone_axial(scene), "omega": sub.omega_max(), "dt": with_films,
                     "dt_plain": plain})
        print(f"  dt h {h_mm:g} mm scale {scale:g}: {with_films:.3e} s vs {plain:.3e} s",
              file=sys.stderr, flush=True)
    return rows


def effect(h_mm: float, layers: int, scales, pressure_kpa: float, tol: float) -> list[dict]:
    """Quasi-static state under gravity and ``pressure_kpa`` from rest, films off and on."""
    rows = []
    for scale in [None, *scales]:
        extra = [] if scale is None else ["substrate.enabled=true",
                                          f"substrate.stiffness_scale={scale}"]
        scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                       "contact.enabled=false", *extra])
        mesh = build_mesh(scene)
        model = build_model(scene, mesh)
        sub = SubstrateStrip.from_scene(model, scene)
        solver = SolverExplicit(model, scene.solver, substrate=sub)
        state, control = model.state(), model.control()
        control.set_pressure(pressure_kpa * 1e3)
        t0 = time.perf_counter()
        result = solver.relax(state, control, tol=tol, max_steps=2_000_000)
        probes = make_probes(scene, mesh)
        tip, _, line = probes.read(state.positions())
        x = paper_points_x(probes.length, probes.clamp_length)[1:5]
        strain = axial_strain(probes.line_s, line, x, scene.sensors.length)
        film = (None if sub is None else
                [float(sub.strains(state)[sub.strip == i].mean()) for i in range(len(x))])
        rows.append({"scale": scale, "tets": mesh.tet_count, "steps": result.steps,
                     "converged": bool(result.converged), "tip_mm": ((tip - probes.tip) * 1e3)
                     .tolist(), "strain": strain.tolist(), "film_strain": film,
                     "ratio": None if sub is None else sub.axial_stiffness
                     / silicone_axial(scene), "wall_s": time.perf_counter() - t0})
        print(f"  effect scale {scale}: {rows[-1]}", file=sys.stderr, flush=True)
    return rows


def report(dt_rows, effect_rows, args, command, machine) -> str:
    lines = [f"Command: `{command}` ({machine}). Films of the paper's bend sensors "
             "(warpfinger.fem.substrate: axial bars on the bottom-face nodes under each film, "
             "stiffness E t w, bending neglected) at the paper's points 2-5, "
             "`sensors.length_mm` long; E t w / (silicone E_s h_b w, E_s = 3 mu0) is the "
             "film's axial stiffness relative to the 3 mm silicone bottom layer under it.", "",
             f"### Time-step cost, h = {args.dt_mm:g} mm ({dt_rows[0]['tets']:,} tets, "
             f"{dt_rows[0]['bars']} bars)", "",
             "| stiffness_scale | E t w [N] | / silicone | omega_s [rad/s] | stable dt [s] | "
             "dt / dt without films |", "|---|---|---|---|---|---|"]
    for r in dt_rows:
        lines.append(f"| {r['scale']:g} | {r['etw']:.4g} | {r['ratio']:.0f} | "
                     f"{r['omega']:.3g} | {r['dt']:.3e} | {r['dt'] / r['dt_plain']:.3f} |")
    if not effect_rows:
        return "\n".join(lines) + "\n"
    base = effect_rows[0]
    lines += ["", f"### Effect against stiffness, h = {args.finger_mm:g} mm, "
              f"{args.layers} layer(s) ({base['tets']:,} tets), {args.pressure_kpa:g} kPa "
              f"from rest under gravity, quasi-static (tol {args.tol:g}), contact off", "",
              "| stiffness_scale | / silicone | tip dx [mm] | tip dz [mm] | bottom strain at "
              "P2..P5 [1e-3] | film strain P2..P5 [1e-3] | relax steps | wall [s] |",
              "|---|---|---|---|---|---|---|---|"]
    for r in effect_rows:
        film = "-" if r["film_strain"] is None else " ".join(
            f"{1e3 * v:+.2f}" for v in r["film_strain"])
        lines.append(
            f"| {'off' if r['scale'] is None else format(r['scale'], 'g')} | "
            f"{'-' if r['ratio'] is None else format(r['ratio'], '.0f')} | "
            f"{r['tip_mm'][0]:+.3f} | {r['tip_mm'][2]:+.3f} | "
            + " ".join(f"{1e3 * v:+.2f}" for v in r["strain"]) + f" | {film} | "
            f"{r['steps']:,}{'' if r['converged'] else ' (not converged)'} | "
            f"{r['wall_s']:.0f} |")
    on = [r for r in effect_rows if r["scale"] is not None]
    if len(on) >= 2:
        ref = max(on, key=lambda r: r["scale"])
        effect_dz = ref["tip_mm"][2] - base["tip_mm"][2]
        lines.append("")
        for r in on:
            if r is ref:
                continue
            off = r["tip_mm"][2] - ref["tip_mm"][2]
            lines.append(f"- scale {r['scale']:g}: tip dz differs from scale {ref['scale']:g} "
                         f"by {off:+.3f} mm, {100 * abs(off) / max(abs(effect_dz), 1e-12):.1f} % "
                         f"of the films' effect on it ({effect_dz:+.3f} mm).")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dt-mm", type=float, default=3.0, help="mesh of the dt measurement")
    ap.add_argument("--dt-layers", type=int, default=2)
    ap.add_argument("--finger-mm", type=float, default=6.0, help="mesh of the effect runs")
    ap.add_argument("--layers", type=int, default=1)
    ap.add_argument("--scales", type=float, nargs="*", default=[0.0125, 0.05, 0.2, 1.0],
                    help="stiffness_scale values of the effect runs (none: skip them)")
    ap.add_argument("--dt-scales", type=float, nargs="+", default=[0.0125, 0.05, 0.2, 1.0],
                    help="stiffness_scale values of the dt measurement")
    ap.add_argument("--pressure-kpa", type=float, default=4.0)
    ap.add_argument("--tol", type=float, default=1e-3)
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    machine = f"{platform.processor() or platform.machine()}, {platform.system()}, one core"
    command = "python tools/validate_substrate.py " + " ".join(sys.argv[1:] if argv is None
                                                             else argv)
    dt_rows = dt_costs(args.dt_mm, args.dt_layers, args.dt_scales)
    effect_rows = (effect(args.finger_mm, args.layers, args.scales, args.pressure_kpa, args.tol)
                   if args.scales else [])
    body = report(dt_rows, effect_rows, args, command, machine)
    if not args.no_md:
        write_section("Sensor substrate: time-step cost and convergence of its effect", body)
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
