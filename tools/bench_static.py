"""Static equilibrium by Newton (SolverStatic) against dynamic relaxation (SolverExplicit.relax).

Both solve the same discrete equations r(x) = 0 of the default finger (the scene's
contact), from the same start: the settle under gravity from the rest shape, then each
pressure level from the previous level's equilibrium (each method continuing from its own).
"At the same residual": the relaxation runs to the project's tolerance (1e-4, motion
criterion) and its result's residual is measured in float64 (max |r| over free
components, in newtons); Newton's time is read at its first iterate whose residual is at
least as small. The tip of each is compared with a Newton solve driven to 1e-8.
Writes the section "Static solves: Newton against dynamic relaxation (tools/bench_static.py)".

Usage: python tools/bench_static.py [--max-size-mm 3] [--layers 2] [--levels-kpa 4]
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np

import validation_md

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.run.simulate import RELAX_TOL
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.static import SolverStatic

SECTION = "Static solves: Newton against dynamic relaxation (tools/bench_static.py)"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--max-size-mm", type=float, default=3.0)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--levels-kpa", type=float, nargs="*", default=[4.0])
    ap.add_argument("--contact", choices=("scene", "off"), default="scene")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    extra = [] if args.contact == "scene" else ["contact.enabled=false"]
    scene = load_scene("pneunet", [f"mesh.max_size_mm={args.max_size_mm}",
                                   f"mesh.min_layers={args.layers}", *extra])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    c_relax = ContactPenalty.from_config(model, scene.contact)
    c_newton = ContactPenalty.from_config(model, scene.contact)
    c_ref = ContactPenalty.from_config(model, scene.contact)
    relax = SolverExplicit(model, scene.solver, contact=c_relax)
    newton = SolverStatic(model, scene.solver, contact=c_newton)
    judge = SolverStatic(model, scene.solver, contact=c_ref)
    tight = SolverStatic(model, scene.solver, contact=c_ref)
    s_relax, s_newton, s_tight = model.state(), model.state(), model.state()
    control, previous = model.control(), None
    rows, settled = [], None
    for p in [0.0, *args.levels_kpa]:
        control.set_pressure(p * 1e3)
        pressure, f_const = judge._loads(control)
        t0 = time.perf_counter()
        rr = relax.relax(s_relax, control, tol=RELAX_TOL)
        t_relax = time.perf_counter() - t0
        r_relax = float(np.abs(judge.residual(s_relax.positions(), pressure, f_const)).max())
        trace = []
        t0 = time.perf_counter()

        def on_iteration(info, start=t0):
            trace.append((time.perf_counter() - start, info["residual"]))

        rn = newton.solve(s_newton, control, tol=1e-8, on_iteration=on_iteration,
                          previous=previous)
        t_newton_tight = time.perf_counter() - t0
        reached = [(t, r * rn.reference_force) for t, r in trace
                   if r * rn.reference_force <= r_relax]
        t_newton = reached[0][0] if reached else float("nan")
        its_same = next((i + 1 for i, (t, r) in enumerate(trace)
                         if r * rn.reference_force <= r_relax), None)
        tight.solve(s_tight, control, tol=1e-8, previous=previous)
        previous = model.control()
        previous.pressure.assign(control.pressure)
        tips = [probes.read(s.positions())[0] for s in (s_relax, s_newton, s_tight)]
        # Displacements from the settled state (the settle's own: from the rest shape).
        base = [probes.read(mesh.points)[0]] * 3 if p == 0.0 else settled
        if p == 0.0:
            settled = tips
        u = [t - s for t, s in zip(tips, base)]
        scale = max(float(np.linalg.norm(u[2])), 1e-12)
        rows.append({"p": p, "relax_steps": rr.steps, "relax_converged": rr.converged,
                     "t_relax": t_relax, "r_relax": r_relax, "its_same": its_same,
                     "t_newton": t_newton, "its": rn.iterations, "t_tight": t_newton_tight,
                     "r_tight": rn.residual * rn.reference_force,
                     "err_relax": float(np.linalg.norm(u[0] - u[2])) / scale,
                     "tip_dz_mm": u[2][2] * 1e3})
        r = rows[-1]
        print(f"p {p:5.1f} kPa: relax {rr.steps} steps {t_relax:.1f} s residual {r_relax:.3g} N"
              f" | newton {its_same} its {t_newton:.1f} s to that residual, {rn.iterations} its"
              f" {t_newton_tight:.1f} s to {r['r_tight']:.2g} N | tip dz {r['tip_dz_mm']:+.3f}"
              f" mm, relax tip error {100 * r['err_relax']:.3f} %", file=sys.stderr, flush=True)
    machine = f"{platform.processor() or platform.machine()}, {platform.system()}, one core"
    command = "python tools/bench_static.py " + " ".join(sys.argv[1:] if argv is None else argv)
    lines = [f"Command: `{command}` ({machine}). Default finger at {args.max_size_mm:g} mm, "
             f"{args.layers} elements through the walls ({mesh.tet_count:,} tets, "
             f"{mesh.node_count:,} nodes), contact {'on' if c_ref is not None else 'off'}; "
             "0 kPa is the settle under gravity from the rest shape, each level continues "
             "from the previous one. Residual: max |r| over free components [N], float64. "
             "Newton's time is at its first iterate at or below the relaxation's residual; "
             "the relaxation's tip error is against Newton at 1e-8 of the load, relative to "
             "the tip displacement from the settled state (at 0 kPa: from the rest shape).", "",
             "| p [kPa] | relax steps | relax [s] | relax residual [N] | Newton its to it | "
             "Newton [s] to it | speed-up | Newton its to 1e-8 | [s] | relax tip error |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['p']:g} | {r['relax_steps']:,}{'' if r['relax_converged'] else ' (not conv.)'}"
            f" | {r['t_relax']:.1f} | {r['r_relax']:.3g} | {r['its_same']} | "
            f"{r['t_newton']:.1f} | {r['t_relax'] / r['t_newton']:.1f}x | {r['its']} | "
            f"{r['t_tight']:.1f} | {100 * r['err_relax']:.3f} % |")
    body = "\n".join(lines) + "\n"
    print(body)
    if not args.no_md:
        validation_md.write_section(SECTION, body, file="BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
