"""The explicit solver on quadratic tets (P2 against P1): compile time, force pass, step and
step refresh on the 6 mm finger, and the stable-step estimate against the true limit
2 / omega_max on a cantilever and the finger. Prints and writes the BENCHMARKS.md section
"Quadratic tetrahedra: cost".

    python tools/bench_p2_explicit.py [--skip-finger-limit] [--load NOTE]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from validation_md import write_section

SECTION = "Quadratic tetrahedra: cost (tools/bench_p2_explicit.py)"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = f"{cpu}, {line.split(':', 1)[1].strip()}"
                    break
    except OSError:
        pass
    return f"{cpu}, {platform.system()}, {os.cpu_count()} cores"


def best_ms(fn, n=300, repeats=3):
    """(wall, CPU) [ms] per call of the best of ``repeats`` x ``n`` calls (by wall)."""
    fn()
    best = (math.inf, math.inf)
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        for _ in range(n):
            fn()
        best = min(best, ((time.perf_counter() - t) / n, (time.process_time() - c) / n))
    return best[0] * 1e3, best[1] * 1e3


def omega_max(model, solver):
    """omega_max [rad/s] of M^-1 K at rest from central differences of the device forces."""
    from warpfinger.fem.solvers.explicit import rest_omega_max

    return rest_omega_max(model, solver)


def growth(model, solver, dt, steps=2000, seed=0):
    a, b, control = model.state(), model.state(), model.control()
    rng = np.random.default_rng(seed)
    X = model.rest_positions_np
    a.set_positions(X + 1e-7 * rng.standard_normal(X.shape))
    for _ in range(steps):
        solver.step(a, b, control, dt, damping=0.0)
        a, b = b, a
    d = np.max(np.abs(a.positions() - X))
    return d if math.isfinite(d) else math.inf


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--skip-finger-limit", action="store_true",
                    help="skip the finger's 2 / omega_max (a few minutes)")
    ap.add_argument("--load", default="",
                    help="note on other load on the machine, for the section text")
    ap.add_argument("--no-write", action="store_true", help="print only")
    args = ap.parse_args(argv)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    cache = tempfile.mkdtemp(prefix="warp_cache_")
    import warp as wp

    wp.config.kernel_cache_dir = cache
    from warpfinger.warp_runtime import init_warp

    init_warp()
    from warpfinger.kernels import fem, fem_p2

    from warpfinger.fem.model import build_model
    from warpfinger.fem.solvers.explicit import SolverExplicit, p2_element_dt
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    t, c = time.perf_counter(), time.process_time()
    wp.load_module(fem_p2, device="cpu")
    compile_s = (time.perf_counter() - t, time.process_time() - c)
    print(f"compile fem_p2 (fresh cache): {compile_s[0]:.2f} s wall, {compile_s[1]:.2f} s CPU")
    wp.load_module(fem, device="cpu")

    finger = ["mesh.max_size_mm=6", "mesh.min_layers=1"]
    beam = ["mesh.max_size_mm=5", "mesh.min_layers=2",
            "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"]
    cost_rows, calib_ms = [], None
    for order in (1, 2):
        scene = load_scene("pneunet", finger + [f"mesh.order={order}"])
        model = build_model(scene, build_mesh(scene))
        solver = SolverExplicit(model, scene.solver)
        a, b, c = model.state(), model.state(), model.control()
        c.set_pressure(2000.0)
        f = solver.forces
        t_force = best_ms(lambda: (f.zero_scratch(a), f.launches(a, c)))  # noqa: B023
        t_step = best_ms(lambda: solver.step(a, b, c, 1e-9))  # noqa: B023
        t_dt = best_ms(lambda: solver.refresh_dt(a), 100)  # noqa: B023
        cost_rows.append((order, model.tet_count, model.node_count, t_force, t_step, t_dt))
        print(f"finger 6 mm P{order}: {model.tet_count} tets, {model.node_count} nodes: force "
              f"pass {t_force[0]:.3f} ms, step {t_step[0]:.3f} ms, refresh_dt {t_dt[0]:.3f} ms"
              f" (CPU {t_force[1]:.3f} / {t_step[1]:.3f} / {t_dt[1]:.3f} ms)")
        if order == 2:
            t = time.perf_counter()
            p2_element_dt(model, model.bulk)
            calib_ms = (time.perf_counter() - t) * 1e3
            print(f"  host eigenvalue calibration (E x 30 x 30): {calib_ms:.0f} ms")

    cases = [("cantilever 5 mm / 2 layers", "cantilever", beam, True)]
    if not args.skip_finger_limit:
        cases.append(("finger 6 mm / 1 layer", "pneunet", finger, False))
    limit_rows, growth_lines = [], []
    for label, name, over, runs in cases:
        for order in (1, 2):
            scene = load_scene(name, over + [f"mesh.order={order}"])
            model = build_model(scene, build_mesh(scene))
            solver = SolverExplicit(model, scene.solver)
            est = solver.element_dt(model.state(), model.bulk)
            t = time.perf_counter()
            limit = 2.0 / omega_max(model, solver)
            t_lim = time.perf_counter() - t
            dflt = solver.stable_dt(model.state())
            limit_rows.append((label, order, model.tet_count, model.node_count, est, limit,
                               dflt, solver.cfl_safety, t_lim))
            print(f"{label} P{order} ({model.tet_count} tets, {model.node_count} nodes): "
                  f"estimate {est * 1e6:.3f} us, 2/omega_max {limit * 1e6:.3f} us, ratio "
                  f"{limit / est:.3f}; default step {dflt * 1e6:.3f}"
                  f" us = {dflt / limit:.3f} of the limit ({t_lim:.0f} s for the limit)")
            if runs:
                cells = []
                for k in (0.9, 1.0, 1.1, 1.3, 0.98 * limit / est, 1.02 * limit / est):
                    g = growth(model, solver, k * est)
                    print(f"    dt = {k:.3f} x estimate ({k * est / limit:.3f} x limit): max "
                          f"|u| after 2000 undamped steps {g:.3g} m")
                    cells.append(f"{k:.3f} x estimate ({k * est / limit:.3f} x limit): {g:.3g} m")
                growth_lines.append(f"- {label} P{order}, max |u| after 2000 undamped steps "
                                    "from a 1e-7 m random perturbation: " + "; ".join(cells))
    sys.stdout.flush()
    wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
    print(f"total {wall:.0f} s wall, {cpu:.0f} s CPU")
    if args.no_write:
        return

    cmd = "python tools/bench_p2_explicit.py" + (" --skip-finger-limit"
                                                  if args.skip_finger_limit else "")
    load = f"; {args.load}" if args.load else ""
    p1, p2 = cost_rows
    lines = [
        (f"Command: `{cmd}` ({machine()}{load}); the whole run {wall:.0f} s wall, {cpu:.0f} s "
         "CPU. Warp CPU kernels, one process, float32. Compile of `warpfinger.kernels.fem_p2` "
         f"into a fresh kernel cache: {compile_s[0]:.1f} s wall ({compile_s[1]:.1f} s CPU)."),
        "",
        ("Default finger at 6 mm, 1 element through the walls, 2 kPa; best of 3 x 300 calls "
         "(refresh: 3 x 100), wall ms per call (CPU ms in brackets). Force pass: scratch zero "
         "+ element force launches, issued one by one; step: forces, force terms and the "
         "integration, replayed from recorded launches (so it can be below the force pass); "
         "refresh: `refresh_dt` (the element stable-step estimate on the device)."),
        "",
        "| element | tets | nodes | force pass [ms] | step [ms] | refresh_dt [ms] |",
        "|---|---|---|---|---|---|",
        *(f"| P{o} | {tets:,} | {nodes:,} | {tf[0]:.3f} ({tf[1]:.3f}) | "
          f"{ts[0]:.3f} ({ts[1]:.3f}) | {td[0]:.3f} ({td[1]:.3f}) |"
          for o, tets, nodes, tf, ts, td in cost_rows),
        "",
        (f"P2 / P1: nodes x{p2[2] / p1[2]:.2f}, force pass x{p2[3][0] / p1[3][0]:.2f}, "
         f"step x{p2[4][0] / p1[4][0]:.2f}, refresh x{p2[5][0] / p1[5][0]:.2f}. The P2 host "
         f"eigenvalue calibration (`p2_element_dt`, once per model): {calib_ms:.0f} ms."),
        "",
        ("Stable step at rest: the estimate (`element_dt`, before `cfl_safety`) against the "
         "true limit 2 / omega_max (Lanczos, `eigsh`, on forward differences of the device "
         "forces); default step = `stable_dt` = cfl_safety x estimate. Cantilever 5 mm / 2 "
         "layers without gravity."),
        "",
        ("| case | element | tets | nodes | estimate [us] | 2/omega_max [us] | "
         "limit / estimate | cfl_safety | default step [us] | default / limit |"),
        "|---|---|---|---|---|---|---|---|---|---|",
        *(f"| {label} | P{o} | {tets:,} | {nodes:,} | {est * 1e6:.3f} | {lim * 1e6:.3f} | "
          f"{lim / est:.3f} | {cfl:g} | {dflt * 1e6:.3f} | {dflt / lim:.3f} |"
          for label, o, tets, nodes, est, lim, dflt, cfl, _ in limit_rows),
    ]
    if args.skip_finger_limit:
        lines += ["", "The finger's 2 / omega_max was skipped (`--skip-finger-limit`)."]
    lines += ["", *growth_lines]
    write_section(SECTION, "\n".join(lines) + "\n", file="BENCHMARKS.md")


if __name__ == "__main__":
    main()
