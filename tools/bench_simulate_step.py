"""Marginal cost of one explicit step inside ``warpfinger simulate``, beside the bare step.
Two cases of one run (same mesh, same settled state) that differ only in duration.

The difference of their wall times over the difference of their step counts is what one
more step costs inside ``CaseRunner.run`` (the stepping loop, loads, checks, the contact
list, per-frame recording and probes), free of the settle and of everything a case does
once. Beside it, in the same process, the kernel-level step that
tools/bench_solver_explicit.py times (``SolverExplicit.step`` replayed with the stable
step refreshed every 100 steps), with the run's contact and without it, and the cost of
the stable-step estimates the case made. Times are the process's CPU time (Warp runs a CPU
launch on the calling thread), which another job on the machine does not inflate; wall
times are shown beside. ``--profile`` prints where the longer case spends its time
(cProfile, by own time).

Usage: python tools/bench_simulate_step.py [--max-size-mm 6] [--pressure-kpa 4]
       [--durations 0.02 0.06] [--kernel-steps 300] [--repeats 3] [--profile] [--md]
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


def clocks() -> tuple[float, float]:
    """(wall, CPU time of this process) [s]. Warp runs a CPU launch on the calling thread,
    so the process's CPU time is the work done, whatever else the machine runs."""
    return time.perf_counter(), time.process_time()


def case_time(runner: CaseRunner, spec, duration: float) -> tuple[float, float, int, int]:
    """(wall [s], CPU [s], steps, stable-step estimates, contact list builds so far) of one
    case of ``duration`` [s] (the settle already done)."""
    runner.duration = duration
    solver = runner.solver
    calls = [0]
    estimate = type(solver).stable_dt

    def counted(state):
        calls[0] += 1
        return estimate(solver, state)

    solver.stable_dt = counted
    try:
        w0, c0 = clocks()
        result = runner.run(spec)
        w1, c1 = clocks()
    finally:
        del solver.stable_dt
    if result["failure"] is not None:
        raise result["failure"]
    contact = result["stats"].get("contact")
    builds = contact.get("verlet_list_builds", 0) if isinstance(contact, dict) else 0
    return w1 - w0, c1 - c0, int(result["stats"]["steps"]), calls[0], builds


def bare_step_ms(solver, settled, pressure: float, steps: int) -> tuple[float, float]:
    """(wall, CPU) ms per ``solver.step`` from ``settled`` at ``pressure`` [Pa], replayed as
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
    w0, c0 = clocks()
    for n in range(steps):
        if n % solver.dt_refresh_steps == 0:
            dt = solver.stable_dt(a)
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(model.device)
    w1, c1 = clocks()
    return (w1 - w0) / steps * 1e3, (c1 - c0) / steps * 1e3


def estimate_ms(solver, state, repeats: int = 20) -> float:
    """CPU ms of one ``solver.stable_dt`` (with the solver's terms)."""
    c0 = time.process_time()
    for _ in range(repeats):
        solver.stable_dt(state)
    return (time.process_time() - c0) / repeats * 1e3


def median(values):
    return sorted(values)[len(values) // 2]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--max-size-mm", type=float, default=None,
                   help="mesh size (default: the scene's)")
    p.add_argument("--pressure-kpa", type=float, default=4.0, help="the level case's level")
    p.add_argument("--durations", type=float, nargs=2, default=[0.02, 0.06], metavar="S",
                   help="simulated time of the two cases [s]")
    p.add_argument("--kernel-steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3, help="bare-step timings (median)")
    p.add_argument("--profile", action="store_true", help="profile the longer case")
    p.add_argument("--compare-refresh", action="store_true",
                   help="also time the cases with one stable-step estimate per frame")
    p.add_argument("--md", action="store_true", help=f"write BENCHMARKS.md section '{SECTION}'")
    p.add_argument("--label", default="", help="what this run measures (a table row label)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="scene override, as for warpfinger simulate")
    args = p.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    overrides = [] if args.max_size_mm is None else [f"mesh.max_size_mm={args.max_size_mm}"]
    overrides += args.overrides
    scene = load_scene("pneunet", overrides)
    mesh = build_mesh(scene)
    runner = CaseRunner(scene, mesh, stream=None)
    spec = plan_cases(scene, levels=[args.pressure_kpa * 1e3])[0]
    start = time.perf_counter()
    runner.settle()
    settle_s = time.perf_counter() - start
    _, _, _, _, b0 = case_time(runner, spec, 0.01)   # compile and record once
    d1, d2 = sorted(args.durations)
    w1, c1, s1, e1, b1 = case_time(runner, spec, d1)
    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
    w2, c2, s2, e2, b2 = case_time(runner, spec, d2)
    if args.profile:
        prof.disable()
    marginal_wall = (w2 - w1) / (s2 - s1) * 1e3
    marginal = (c2 - c1) / (s2 - s1) * 1e3
    settled = runner._settled
    level = float(spec.schedule.value(d2))
    plain_solver = SolverExplicit(runner.model, scene.solver)
    bare, plain = [], []
    for _ in range(args.repeats):   # interleaved, median
        bare.append(bare_step_ms(runner.solver, settled, level, args.kernel_steps))
        plain.append(bare_step_ms(plain_solver, settled, level, args.kernel_steps))
    with_terms, without = median([c for _, c in bare]), median([c for _, c in plain])
    per_estimate = estimate_ms(runner.solver, settled)
    contact = "on" if runner.contact is not None else "off"
    rows = [
        ("case 1", f"{d1:g} s simulated, {s1:,} steps, {e1} full estimates, {c1:.2f} s CPU "
                   f"({w1:.2f} s wall)"),
        ("case 2", f"{d2:g} s simulated, {s2:,} steps, {e2} full estimates, {c2:.2f} s CPU "
                   f"({w2:.2f} s wall)"),
        ("contact list builds in case 1 / case 2", f"{b1 - b0} / {b2 - b1}"),
        ("marginal step inside simulate [ms CPU]", f"{marginal:.3f} (wall {marginal_wall:.3f})"),
        (f"bare SolverExplicit.step, contact {contact} [ms CPU]", f"{with_terms:.3f}"),
        ("bare SolverExplicit.step, no contact [ms CPU]", f"{without:.3f}"),
        ("simulate / bare (same terms)", f"{marginal / with_terms:.3f}"),
        ("one stable-step estimate, with the terms [ms CPU]",
         f"{per_estimate:.3f} ({(e2 - e1) / (s2 - s1) * per_estimate:.3f} per step)"),
    ]
    print(f"mesh: {mesh.tet_count:,} tets, {mesh.node_count:,} nodes; settle {settle_s:.1f} s; "
          f"level {args.pressure_kpa:g} kPa (pressure at the end of case 2: {level:.4g} Pa)")
    for name, value in rows:
        print(f"{name}: {value}")
    if args.compare_refresh:
        # The in-frame stable-step refresh of the stepping loop against one estimate per
        # frame (the solver's ``follows_stable_dt`` off), interleaved in this process.
        marginals = {True: [], False: []}
        for _ in range(args.repeats):
            for follow in (True, False):
                runner.solver.follows_stable_dt = follow
                a = case_time(runner, spec, d1)
                b = case_time(runner, spec, d2)
                marginals[follow].append((b[1] - a[1]) / (b[2] - a[2]) * 1e3)
        del runner.solver.follows_stable_dt
        for follow in (True, False):
            name = ("marginal step, refresh within frames [ms CPU]" if follow else
                    "marginal step, one estimate per frame [ms CPU]")
            values = ", ".join(f"{v:.3f}" for v in marginals[follow])
            rows.append((name, f"{median(marginals[follow]):.3f} (runs: {values})"))
            print(f"{name}: {rows[-1][1]}")
    if args.profile:
        out = io.StringIO()
        stats = pstats.Stats(prof, stream=out)
        total = sum(v[2] for v in stats.stats.values())
        for (path, _, name), v in sorted(stats.stats.items(), key=lambda kv: -kv[1][3]):
            if name in ("step", "frame", "_record", "_arrays", "stable_dt", "add_forces",
                        "check", "_apply") and "warpfinger" in path:
                print(f"profile: {path.split('warpfinger/')[-1]}:{name}: {v[3]:.2f} s of "
                      f"{total:.2f} s ({v[1]} calls)")
        stats.sort_stats("tottime").print_stats(18)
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
