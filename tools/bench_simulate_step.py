"""Marginal cost of one explicit step inside ``warpfinger simulate``, beside the bare step.
Two cases of one run (same mesh, same settled state) that differ only in duration.

The difference of their wall times over the difference of their step counts is what one
more step costs inside ``CaseRunner.run`` (the stepping loop, loads, checks, the contact
list, per-frame recording and probes), free of the settle and of everything a case does
once. Beside it, in the same process, the kernel-level step that
tools/bench_solver_explicit.py times (``SolverExplicit.step`` replayed with the stable
step refreshed every 100 steps), with the run's contact and without it. ``--profile``
prints where the longer case spends its time (cProfile, by own time).

Usage: python tools/bench_simulate_step.py [--max-size-mm 6] [--pressure-kpa 4]
       [--durations 0.02 0.06] [--kernel-steps 300] [--profile] [--md]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import os
import platform
import pstats
import time

import warp as wp

import validation_md

from warpfinger.geometry.mesher import build_mesh
from warpfinger.run.cases import plan_cases
from warpfinger.run.simulate import CaseRunner
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit

SECTION = "Explicit step inside simulate (tools/bench_simulate_step.py)"


def case_wall(runner: CaseRunner, spec, duration: float) -> tuple[float, int]:
    """(wall time [s], steps) of one case of ``duration`` [s] (the settle already done)."""
    runner.duration = duration
    start = time.perf_counter()
    result = runner.run(spec)
    wall = time.perf_counter() - start
    if result["failure"] is not None:
        raise result["failure"]
    return wall, int(result["stats"]["steps"])


def bare_step_ms(solver, settled, pressure: float, steps: int) -> float:
    """ms per ``solver.step`` from ``settled`` at ``pressure`` [Pa], replayed as
    tools/bench_solver_explicit.py does (estimate refreshed every 100 steps)."""
    model = solver.model
    a, b, control = model.state(), model.state(), model.control()
    a.assign(settled)
    control.set_pressure(pressure)
    dt = solver.stable_dt(a)
    for _ in range(20):   # record the launches
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(model.device)
    start = time.perf_counter()
    for n in range(steps):
        if n % solver.dt_refresh_steps == 0:
            dt = solver.stable_dt(a)
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(model.device)
    return (time.perf_counter() - start) / steps * 1e3


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--max-size-mm", type=float, default=None,
                   help="mesh size (default: the scene's)")
    p.add_argument("--pressure-kpa", type=float, default=4.0, help="the level case's level")
    p.add_argument("--durations", type=float, nargs=2, default=[0.02, 0.06], metavar="S",
                   help="simulated time of the two cases [s]")
    p.add_argument("--kernel-steps", type=int, default=300)
    p.add_argument("--profile", action="store_true", help="profile the longer case")
    p.add_argument("--md", action="store_true", help=f"write BENCHMARKS.md section '{SECTION}'")
    p.add_argument("--label", default="", help="what this run measures (a table row label)")
    args = p.parse_args(argv)
    wp.config.quiet = True
    overrides = [] if args.max_size_mm is None else [f"mesh.max_size_mm={args.max_size_mm}"]
    scene = load_scene("pneunet", overrides)
    mesh = build_mesh(scene)
    runner = CaseRunner(scene, mesh, stream=None)
    spec = plan_cases(scene, levels=[args.pressure_kpa * 1e3])[0]
    start = time.perf_counter()
    runner.settle()
    settle_s = time.perf_counter() - start
    case_wall(runner, spec, 0.01)   # compile and record once
    d1, d2 = sorted(args.durations)
    w1, s1 = case_wall(runner, spec, d1)
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
    w2, s2 = case_wall(runner, spec, d2)
    if args.profile:
        prof.disable()
    marginal = (w2 - w1) / (s2 - s1) * 1e3
    settled = runner._settled
    level = float(spec.schedule.value(d2))
    with_terms = bare_step_ms(runner.solver, settled, level, args.kernel_steps)
    plain = bare_step_ms(SolverExplicit(runner.model, scene.solver), settled, level,
                         args.kernel_steps)
    contact = "on" if runner.contact is not None else "off"
    rows = [
        ("case 1", f"{d1:g} s simulated, {s1:,} steps, {w1:.2f} s wall"),
        ("case 2", f"{d2:g} s simulated, {s2:,} steps, {w2:.2f} s wall"),
        ("marginal step inside simulate", f"{marginal:.3f} ms"),
        (f"bare SolverExplicit.step, contact {contact}", f"{with_terms:.3f} ms"),
        ("bare SolverExplicit.step, no contact", f"{plain:.3f} ms"),
        ("simulate / bare (same terms)", f"{marginal / with_terms:.2f}"),
    ]
    print(f"mesh: {mesh.tet_count:,} tets, {mesh.node_count:,} nodes; settle {settle_s:.1f} s; "
          f"level {args.pressure_kpa:g} kPa (pressure at the end of case 2: {level:.4g} Pa)")
    for name, value in rows:
        print(f"{name}: {value}")
    if args.profile:
        out = io.StringIO()
        pstats.Stats(prof, stream=out).sort_stats("tottime").print_stats(18)
        print(out.getvalue())
    if args.md:
        label = args.label or "run"
        body = (f"Command: `python tools/bench_simulate_step.py"
                f"{'' if args.max_size_mm is None else f' --max-size-mm {args.max_size_mm:g}'}"
                f" --pressure-kpa {args.pressure_kpa:g} --durations {d1:g} {d2:g}`. "
                f"{mesh.tet_count:,} tets, contact {contact}; Warp {wp.config.version} on "
                f"{platform.machine()} CPU, {os.cpu_count()} cores, load average "
                f"{os.getloadavg()[0]:.1f}; {time.strftime('%Y-%m-%d', time.gmtime())}.\n\n"
                f"| {label} | value |\n|---|---|\n"
                + "".join(f"| {n} | {v} |\n" for n, v in rows))
        validation_md.write_section(SECTION, body, file="BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
