"""The explicit solver's calibrated P2 step against the element bound alone, on the finger.

``SolverExplicit.stable_dt`` multiplies the quadratic element bound (carried to the
current shape through the linear sub-tets) by g = (2 / omega_max) / bound measured at rest
(warpfinger/fem/solvers/explicit.py). g is measured at rest and
kept as the finger inflates and its walls touch; this runs the same level cases with g
(the default) and with g = 1 (the bound alone, about half the step), from one settle, and
reports steps, wall time and the largest tip difference over the frames, relative to the
peak tip motion: the calibrated step must stay stable and change the answer by no more
than the time step's own error.

    python tools/validate_p2_step.py [--max-size-mm 6] [--pressure-kpa 4 10]

Writes the VALIDATION.md section "Quadratic tetrahedra: calibrated explicit step".
"""

from __future__ import annotations

import argparse
import io
import os
import platform
import time

import numpy as np

import validation_md

SECTION = "Quadratic tetrahedra: calibrated explicit step"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-size-mm", type=float, default=6.0)
    ap.add_argument("--min-layers", type=int, default=1)
    ap.add_argument("--pressure-kpa", type=float, nargs="+", default=[4.0, 10.0])
    ap.add_argument("--ramp-s", type=float, default=0.1)
    ap.add_argument("--hold-s", type=float, default=0.05)
    ap.add_argument("--release-s", type=float, default=0.1)
    args = ap.parse_args(argv)

    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.run.cases import plan_cases
    from warpfinger.run.simulate import CaseRunner
    from warpfinger.scene import load_scene
    from warpfinger.warp_runtime import init_warp

    init_warp()
    overrides = [f"mesh.max_size_mm={args.max_size_mm}", f"mesh.min_layers={args.min_layers}",
                 "mesh.order=2", f"pressure.levels_kpa={list(args.pressure_kpa)!r}",
                 f"pressure.ramp_s={args.ramp_s}", f"pressure.hold_s={args.hold_s}",
                 f"pressure.release_s={args.release_s}"]
    scene = load_scene("pneunet", overrides)
    runner = CaseRunner(scene, build_mesh(scene), stream=io.StringIO())
    runner.settle()
    gain = runner.solver.step_gain
    rows = []
    for spec in plan_cases(scene):
        out = {}
        for label, g in (("calibrated", gain), ("bound", 1.0)):
            runner.solver._gain = g
            t0 = time.perf_counter()
            result = runner.run(spec)
            wall = time.perf_counter() - t0
            if result["failure"] is not None:
                raise result["failure"]
            out[label] = (result, wall)
        runner.solver._gain = gain
        # The step against the true limit where the load peaks (the state the case wrote).
        from warpfinger.fem.solvers.explicit import rest_omega_max

        arr = out["calibrated"][0]["arrays"]
        pressure = np.asarray(arr["pressure_pa"]).reshape(len(arr["time_s"]), -1)
        k = int(np.argmax(pressure.max(axis=1)))
        state = runner.model.state()
        state.set_positions(arr["node_points_m"][k].astype(np.float64))
        control = runner.model.control()
        control.set_pressure(pressure[k])
        est = runner.solver.element_dt(state, runner.model.bulk) * gain
        limit = 2.0 / rest_omega_max(runner.model, runner.solver, 1e-4,
                                     arr["node_points_m"][k], control)
        a, b = out["bound"][0]["arrays"], out["calibrated"][0]["arrays"]
        peak = np.linalg.norm(a["tip_m"] - a["settled_tip_m"], axis=1).max()
        diff = np.linalg.norm(b["tip_m"] - a["tip_m"], axis=1).max() / peak
        rows.append((spec.name, out["bound"][0]["stats"]["steps"], out["bound"][1],
                     out["calibrated"][0]["stats"]["steps"], out["calibrated"][1], peak, diff,
                     est, limit))
        print(rows[-1], flush=True)
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}; load "
               f"average at the end {os.getloadavg()[0]:.2f}")
    lines = [
        f"Command: `python tools/validate_p2_step.py --max-size-mm {args.max_size_mm:g} "
        f"--pressure-kpa {' '.join(f'{p:g}' for p in args.pressure_kpa)}` ({machine}). Default "
        f"finger, P2 at {args.max_size_mm:g} mm with {args.min_layers} element(s) through the "
        f"walls ({runner.model.node_count:,} nodes), contact on, explicit solver; pressurise "
        f"{args.ramp_s:g} s / hold {args.hold_s:g} s / release {args.release_s:g} s from one "
        f"settle. g = (2 / omega_max) / bound at rest = {gain:.3f}. Difference = max over "
        "frames |tip_calibrated - tip_bound| / peak |tip_bound - settled|. At the frame of "
        "peak pressure: the calibrated estimate g x bound (before cfl_safety and the contact "
        "term's limit) against the true limit 2 / omega_max there (Lanczos on central "
        "differences of the forces, contact included).", "",
        "| case | steps, bound | wall, bound [s] | steps, calibrated | wall, calibrated [s] | "
        "peak tip motion [mm] | difference | estimate at peak [us] | limit at peak [us] | "
        "estimate / limit |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, sb, wb, sc, wc, peak, diff, est, limit in rows:
        lines.append(f"| {name} | {sb:,} | {wb:.1f} | {sc:,} | {wc:.1f} | {1e3 * peak:.2f} | "
                     f"{100 * diff:.3f} % | {1e6 * est:.2f} | {1e6 * limit:.2f} | "
                     f"{est / limit:.2f} |")
    lines.append("")
    validation_md.write_section(SECTION, "\n" + "\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
