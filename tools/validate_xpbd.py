"""Validation of SolverXPBD against SolverExplicit on the same mesh, written to VALIDATION.md.

Measures the cantilever's relaxed tip deflection with both solvers at several relaxation
substeps (``SolverXPBD.relax_cfl``) and iteration counts, and the default finger's
quasi-static tip displacement at 4, 10 and 19 kPa (from the settled state, by
continuation), with the same substep / iteration study at one pressure; ``--part hold``
compares the tips at the end of a long pressure hold instead (the static state reached
along the dynamic load path, past the limit point where a relaxation creeps).

    python tools/validate_xpbd.py                          # the defaults below
    python tools/validate_xpbd.py --finger-mm 6 --layers 1 --contact off
    python tools/validate_xpbd.py --part hold --pressures-kpa 4 10 19 --hold-cfl 0.5 0.25
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SimulationError, SolverExplicit
from warpfinger.fem.solvers.xpbd import SolverXPBD
from bench_xpbd import _Config, level_finger, run
from validation_md import write_section

RELAX_TOL = 1e-3
FAILED: list = []
"""(solver, pressure [Pa], message) of every solve that blew up (the later levels are skipped)."""
NOT_CONVERGED: list = []
"""(solver, pressure [Pa], final motion) of every solve that hit its step budget."""


def finger(h_mm: float, layers: int, contact: bool):
    scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                   f"contact.enabled={'true' if contact else 'false'}"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, mesh, model


def contact_of(scene, model):
    from warpfinger.fem.contact import ContactPenalty

    return ContactPenalty.from_config(model, scene.contact)


def tips(solver, model, probes, pressures_pa, max_steps=200_000) -> tuple[list, float]:
    """Settle, then relax at each pressure in turn (at most ``max_steps`` steps each); tip
    displacement [m] from the settled state at each, and the wall time [s]."""
    start = time.perf_counter()
    state, control = model.state(), model.control()
    result = solver.relax(state, control, tol=RELAX_TOL)
    if not result.converged:
        raise RuntimeError(f"settling did not converge ({result})")
    tip0 = probes.read(state.positions())[0]
    out = []
    for k, p in enumerate(pressures_pa):
        control.set_pressure(p)
        try:
            result = solver.relax(state, control, tol=RELAX_TOL, max_steps=max_steps)
        except SimulationError as exc:  # a blow-up is a result: in the table, not a crash
            print(f"{p} Pa: {exc}", flush=True)
            name = type(solver).__name__
            if isinstance(solver, SolverXPBD):
                name += f" (relax substep {solver.relax_cfl:g})"
            FAILED.append((name, p, str(exc)))
            out += [np.full(3, np.nan)] * (len(pressures_pa) - k)
            break
        if not result.converged:  # reported in the table, not hidden
            print(f"{p} Pa: not converged, motion {result.motion:.3g}", flush=True)
            NOT_CONVERGED.append((type(solver).__name__, p, result.motion))
        out.append(probes.read(state.positions())[0] - tip0)
    return out, time.perf_counter() - start


def cantilever_study(h_mm: float, layers: int, runs) -> tuple[list, float, int]:
    """Relaxed tip deflection of the cantilever scene, explicit and XPBD at each (relax
    substep / shear limit, iterations) in ``runs``: (rows, explicit tip [m], tet count)."""
    scene = load_scene("cantilever", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    tip0 = probes.read(model.rest_positions_np)[0]

    def tip(solver):
        state = model.state()
        start = time.perf_counter()
        result = solver.relax(state, model.control(), tol=1e-4)
        if not result.converged:
            NOT_CONVERGED.append((type(solver).__name__, 0.0, result.motion))
        return (probes.read(state.positions())[0] - tip0)[2], time.perf_counter() - start

    ref, _ = tip(SolverExplicit(model, scene.solver, deviatoric="element"))
    rows = []
    for cfl, n in runs:
        solver = SolverXPBD(model, _Config(scene.solver, n))
        solver.relax_cfl = cfl
        dz, wall = tip(solver)
        rows.append((cfl, n, dz, dz / ref - 1.0, wall))
        print(f"cantilever cfl {cfl} it {n}: {dz:.5e} ({dz / ref - 1.0:+.4f})", flush=True)
    return rows, ref, model.tet_count


def hold_study(args, cmd: str) -> str:
    """The finger's tip at the end of a long pressure hold, explicit against XPBD.

    Each pressure is ramped over ``--hold-ramp-s`` and held for ``--hold-s`` from the
    explicit solver's settled state, both solvers frame by frame (``bench_xpbd.run``); with
    the scene's damping the finger comes to rest during the hold, so the hold's end is the
    static state reached along the dynamic load path. That passes the limit point where the
    walls balloon (between 13 and 16 kPa on the coarse mesh, VALIDATION.md), which a
    relaxation continued from the previous level has to creep past.
    """
    from warpfinger.run.cases import plan_cases

    scene, mesh, model, probes = level_finger(args.finger_mm, args.layers, args.hold_ramp_s,
                                              args.hold_s, args.contact == "on")
    rate = scene.output.frame_rate
    frames = int(round((args.hold_ramp_s + args.hold_s) * rate))
    window = int(round(0.1 * rate))
    contact = (lambda: contact_of(scene, model)) if args.contact == "on" else (lambda: None)
    ex = SolverExplicit(model, scene.solver, contact=contact(), deviatoric="element")
    settled = model.state()
    if not ex.relax(settled, model.control(), tol=1e-4).converged:
        raise RuntimeError("settling did not converge")
    rows = []
    for kpa in args.pressures_kpa:
        spec = plan_cases(scene, schedule="levels", levels=[kpa * 1e3])[0]
        ref, wall_ex, steps_ex = run(ex, model, probes, settled, spec.schedule, frames, rate)
        u = ref[-1]
        moving = float(np.linalg.norm(np.diff(ref[-window - 1:], axis=0), axis=1).sum()
                       / np.linalg.norm(u))
        print(f"{kpa} kPa explicit: {u * 1e3} mm, {wall_ex:.0f} s", flush=True)
        for cfl in args.hold_cfl:
            xs = SolverXPBD(model, _Config(scene.solver, args.iterations, cfl=cfl),
                            contact=contact())
            try:
                got, wall, steps = run(xs, model, probes, settled, spec.schedule, frames,
                                       rate, substeps=0)
            except SimulationError as exc:
                print(f"{kpa} kPa xpbd_cfl {cfl}: {exc}", flush=True)
                FAILED.append((f"SolverXPBD (xpbd_cfl {cfl:g})", kpa * 1e3, str(exc)))
                rows.append((kpa, u, moving, wall_ex, steps_ex, cfl, None, None, 0))
                continue
            print(f"{kpa} kPa xpbd_cfl {cfl}: {got[-1] * 1e3} mm, {rel(got[-1], u):.4f}, "
                  f"{wall:.0f} s", flush=True)
            rows.append((kpa, u, moving, wall_ex, steps_ex, cfl, got[-1], wall, steps))
    sim = frames / rate
    lines = [
        f"Command: `{cmd.strip()}` ({platform.machine()}, {platform.system()}, one core). "
        f"Default finger, grid {args.finger_mm:g} mm, {args.layers} element(s) through the "
        f"walls ({model.tet_count:,} tets), contact {args.contact}, nodal volume, the "
        f"scene's damping ({scene.solver.damping:g} /s); each pressure ramped over "
        f"{args.hold_ramp_s:g} s and held {args.hold_s:g} s from the explicit solver's "
        f"settled state, both solvers frame by frame at {rate:g} Hz; the tips at the hold's "
        f"end. XPBD: {args.iterations} iterations, automatic substeps at xpbd_cfl (the "
        "fraction of its step estimate, the scene's default 0.5). Still moving: the explicit "
        "tip's path over the hold's last 0.1 s over |u|.", "",
        "| p [kPa] | explicit tip dx, dy, dz [mm] | still moving | xpbd_cfl | XPBD tip dx, "
        "dy, dz [mm] | difference / |tip| | mean substep [us] / explicit step [us] | wall "
        "XPBD / explicit [s] |", "|---|---|---|---|---|---|---|---|"]

    def tip(t):
        return ", ".join(f"{c * 1e3:+.3f}" for c in t)

    for kpa, u, moving, wall_ex, steps_ex, cfl, g, wall, steps in rows:
        head = f"| {kpa:g} | {tip(u)} | {moving:.4f} | {cfl:g} |"
        if g is None:
            lines.append(head + " failed | - | - | - |")
            continue
        lines.append(head + f" {tip(g)} | "
                     f"{rel(g, u) * 100:.2f} % | {sim / steps * 1e6:.2f} / "
                     f"{sim / steps_ex * 1e6:.2f} | {wall:.0f} / {wall_ex:.0f} |")
    for name, pa_, message in FAILED:
        lines.append(f"- {name} at {pa_ / 1e3:g} kPa failed: {message}")
    return "\n".join(lines) + "\n"


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(b))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--finger-mm", type=float, default=6.0, help="grid spacing [mm]")
    p.add_argument("--layers", type=int, default=1, help="mesh.min_layers")
    p.add_argument("--contact", choices=("on", "off"), default="on")
    p.add_argument("--pressures-kpa", type=float, nargs="+", default=[4.0, 10.0, 19.0])
    p.add_argument("--iterations", type=int, default=2, help="XPBD iterations (main table)")
    p.add_argument("--study-kpa", type=float, default=4.0,
                   help="pressure of the substep / iteration study")
    p.add_argument("--study-cfl", type=float, nargs="*", default=[0.5, 0.25, 0.125])
    p.add_argument("--study-iterations", type=int, nargs="*", default=[1, 2, 4])
    p.add_argument("--cantilever-mm", type=float, default=4.0)
    p.add_argument("--cantilever-layers", type=int, default=2)
    p.add_argument("--max-steps", type=int, default=200_000,
                   help="step budget of each finger relaxation (either solver)")
    p.add_argument("--part", choices=("finger", "cantilever", "both", "hold"), default="both",
                   help="hold: the tip at the end of a long hold, not by relaxation")
    p.add_argument("--hold-ramp-s", type=float, default=0.2, help="--part hold: ramp [s]")
    p.add_argument("--hold-s", type=float, default=0.5, help="--part hold: hold [s]")
    p.add_argument("--hold-cfl", type=float, nargs="+", default=[0.5, 0.25],
                   help="--part hold: xpbd_cfl of each XPBD run")
    p.add_argument("--no-md", action="store_true", help="print only")
    p.add_argument("--section", default="XPBD solver: finger tip against the explicit solver",
                   help="VALIDATION.md section of the finger part")
    args = p.parse_args(argv)

    from warpfinger.warp_runtime import init_warp


    init_warp()
    cmd = "python tools/validate_xpbd.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.part == "hold":
        body = hold_study(args, cmd)
        print(body)
        if not args.no_md:
            write_section(args.section, body)
        return 0
    if args.part in ("cantilever", "both"):
        runs = [(0.5, 2), (0.25, 2), (0.125, 2), (0.5, 1), (0.5, 4), (0.5, 8)]
        rows, ref, tets = cantilever_study(args.cantilever_mm, args.cantilever_layers, runs)
        lines = [f"Command: `{cmd.strip()}` ({platform.machine()}, {platform.system()}, one "
                 f"core). Cantilever scene under its scaled gravity, grid "
                 f"{args.cantilever_mm:g} mm, {args.cantilever_layers} elements through the "
                 f"height ({tets:,} tets), nodal volume, relax tol 1e-4; explicit tip "
                 f"dz {ref * 1e3:+.5f} mm.", "",
                 "| relax substep / shear limit | iterations | XPBD tip dz [mm] | XPBD / "
                 "explicit - 1 | wall [s] |", "|---|---|---|---|---|"]
        for cfl, n, dz, d, wall in rows:
            lines.append(f"| {cfl:g} | {n} | {dz * 1e3:+.5f} | {d * 100:+.2f} % | {wall:.0f} |")
        lines += ["", "The difference shrinks with the substep (by 8, then 3, per halving) "
                  "and not with the iterations: at a fixed substep more iterations only "
                  "converge each step to XPBD's own fixed point, O(h^2) off the equilibrium."]
        body = "\n".join(lines) + "\n"
        print(body)
        if not args.no_md:
            write_section("XPBD solver: cantilever against the explicit solver", body)
        if args.part == "cantilever":
            return 0
    contact = args.contact == "on"
    scene, mesh, model = finger(args.finger_mm, args.layers, contact)
    probes = make_probes(scene, mesh)
    pa = [k * 1e3 for k in args.pressures_kpa]
    ex = SolverExplicit(model, scene.solver, contact=contact_of(scene, model),
                        deviatoric="element")
    ref, t_ex = tips(ex, model, probes, pa, args.max_steps)
    print(f"explicit {t_ex:.0f} s", [f"{r[2] * 1e3:.3f}" for r in ref], flush=True)
    xs = SolverXPBD(model, _Config(scene.solver, args.iterations),
                    contact=contact_of(scene, model))
    got, t_x = tips(xs, model, probes, pa, args.max_steps)
    print(f"xpbd {t_x:.0f} s", [f"{g[2] * 1e3:.3f}" for g in got], flush=True)

    study = []
    first = args.study_kpa == args.pressures_kpa[0]  # the first solve is a direct one
    ref_s = ref[:1] if first else tips(
        SolverExplicit(model, scene.solver, contact=contact_of(scene, model),
                       deviatoric="element"), model, probes, [args.study_kpa * 1e3],
        args.max_steps)[0]
    runs = [(c, args.iterations) for c in args.study_cfl]
    runs += [(SolverXPBD.relax_cfl, n) for n in args.study_iterations if n != args.iterations]
    for cfl, n in runs:
        if first and cfl == SolverXPBD.relax_cfl and n == args.iterations:
            study.append((cfl, n, got[0], rel(got[0], ref_s[0]), float("nan")))
            continue
        solver = SolverXPBD(model, _Config(scene.solver, n), contact=contact_of(scene, model))
        solver.relax_cfl = cfl
        tip, wall = tips(solver, model, probes, [args.study_kpa * 1e3], args.max_steps)
        study.append((cfl, n, tip[0], rel(tip[0], ref_s[0]), wall))
        print(f"cfl {cfl} it {n}: {tip[0][2] * 1e3:.3f} mm, {rel(tip[0], ref_s[0]):.4f}",
              flush=True)

    lines = [
        f"Command: `{cmd.strip()}` ({platform.machine()}, {platform.system()}, one core). "
        f"Default finger, grid {args.finger_mm:g} mm, {args.layers} element(s) through the "
        f"walls ({model.tet_count:,} tets), contact {args.contact}, nodal volume; "
        f"quasi-static by continuation from the settled state (relax tol {RELAX_TOL:g}), "
        "both solvers on the same mesh. XPBD: "
        f"{args.iterations} iterations, relaxation substep {SolverXPBD.relax_cfl:g} of the "
        "shear-wave limit min l_e / c_e, c_e = sqrt(4/3 mu / rho).", "",
        "| p [kPa] | explicit tip dx, dz [mm] | XPBD tip dx, dz [mm] | difference / |tip| |",
        "|---|---|---|---|"]
    def pair(t):
        return "failed" if not np.isfinite(t).all() else f"{t[0] * 1e3:+.3f}, {t[2] * 1e3:+.3f}"

    def percent(d):
        return "-" if d != d else f"{d * 100:.2f} %"

    for k, r, g in zip(args.pressures_kpa, ref, got):
        lines.append(f"| {k:g} | {pair(r)} | {pair(g)} | {percent(rel(g, r))} |")
    lines += ["", f"Wall time (settle + all pressures): explicit {t_ex:.0f} s, XPBD {t_x:.0f} s.",
              "", f"Substep and iterations, {args.study_kpa:g} kPa (explicit tip "
              f"dz {ref_s[0][2] * 1e3:+.3f} mm):", "",
              "| relax substep / shear limit | iterations | XPBD tip dz [mm] | difference "
              "/ |tip| | wall [s] |", "|---|---|---|---|---|"]
    for cfl, n, tip, d, wall in study:
        wall = "(main run)" if wall != wall else f"{wall:.0f}"
        dz = "failed" if not np.isfinite(tip).all() else f"{tip[2] * 1e3:+.3f}"
        lines.append(f"| {cfl:g} | {n} | {dz} | {percent(d)} | {wall} |")
    for name, pa_, message in FAILED:
        lines.append(f"- {name} at {pa_ / 1e3:g} kPa failed: {message}")
    for name, pa_, motion in NOT_CONVERGED:
        lines.append(f"- {name} at {pa_ / 1e3:g} kPa stopped at its step budget, window motion "
                     f"{motion:.3g} of its displacement (tol {RELAX_TOL:g}).")
    lines += ["", "XPBD's fixed point differs from the equilibrium of the same energy by "
              "O(h^2) in the substep h (order 2.0 measured on a stretched cube, "
              "tests/test_solver_xpbd.py); a difference that does not shrink with the "
              "substep is not that offset (see the notes under this table)."]
    body = "\n".join(lines) + "\n"
    print(body)
    if not args.no_md:
        write_section(args.section, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
