"""Static (Newton) cost of quadratic tets against linear ones on the finger, contact off,
and the explicit study cost per simulated second. Writes the BENCHMARKS.md section
"Quadratic tetrahedra: static solves and study cost".

    python tools/bench_p2.py [--cases 1:6:1 2:6:1 1:3:2 2:3:2] [--load NOTE]

A case is order:max_size_mm:min_layers; finished cases are kept in --cache.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_p2_explicit import best_ms, machine
from validation_md import write_section

from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene
from warpfinger.sensing.probes import make_probes

SECTION = "Quadratic tetrahedra: static solves and study cost (tools/bench_p2.py)"
TOL = 1e-6
LEVELS_KPA = (2.0, 4.0)
EXPLICIT = {"1:6:1", "2:6:1", "1:3:2"}   # cases that get the explicit study-cost estimate


def case(spec: str, log) -> dict:
    order, h, layers = spec.split(":")
    scene = load_scene("pneunet", [f"mesh.max_size_mm={h}", f"mesh.min_layers={layers}",
                                   f"mesh.order={order}", 'solver.kind="implicit"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    probes = make_probes(scene, mesh)
    state = model.state()
    solver = SolverStatic(model, scene.solver)
    out = {"order": int(order), "h_mm": float(h), "layers": int(layers),
           "nodes": model.node_count, "tets": model.tet_count,
           "unknowns": int(3 * np.count_nonzero(model.fixed_mask_np == 0)), "solves": []}
    previous, tip0 = None, None
    for p in (0.0, *LEVELS_KPA):
        control = model.control()
        control.set_pressure(p * 1e3)
        t, c = time.perf_counter(), time.process_time()
        res = solver.solve(state, control, tol=TOL, previous=previous)
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        previous = control
        tip = probes.read(state.positions())[0]
        tip0 = tip if tip0 is None else tip0
        out["solves"].append({"kpa": p, "its": res.iterations, "wall_s": wall, "cpu_s": cpu,
                              "converged": bool(res.converged), "parts_s": dict(res.wall_s),
                              "u_mm": ((tip - tip0) * 1e3).tolist()})
        log(f"  {spec}: {p:g} kPa, {res.iterations} its, {wall:.1f} s wall, {cpu:.1f} s CPU, "
            f"converged {res.converged}, u = {np.round((tip - tip0) * 1e3, 3)} mm")
        if p == 0.0 and spec in EXPLICIT:   # explicit cost at the settled state (p = 0)
            ex = SolverExplicit(model, scene.solver)
            a, b, c0 = model.state(), model.state(), model.control()
            a.set_positions(state.positions())
            c0.set_pressure(2000.0)
            dt = ex.stable_dt(a)
            step = best_ms(lambda: ex.step(a, b, c0, 1e-9), 200)  # noqa: B023
            out["explicit"] = {"cfl_safety": ex.cfl_safety, "element_dt": dt / ex.cfl_safety,
                               "stable_dt": dt, "step_ms": step[0], "step_cpu_ms": step[1]}
            log(f"  {spec}: explicit stable_dt {dt * 1e6:.3f} us (cfl_safety "
                f"{ex.cfl_safety:g}), step {step[0]:.3f} ms ({step[1]:.3f} ms CPU)")
    return out


def table(done: dict, specs, args) -> str:
    cases = " ".join(specs)
    load = f"; {args.load}" if args.load else ""
    lines = [
        (f"Command: `python tools/bench_p2.py --cases {cases}` ({machine()}{load}); "
         f"the cases took {sum(done[k].get('case_wall_s', 0.0) for k in specs):.0f} s wall "
         f"in all (column 'case'){'; ' + args.note if args.note else ''}. Default finger, contact off, gravity on, "
         f"`solver.kind=\"implicit\"` (P2: consistent pressure mass), Newton to {TOL:g}. "
         "Settle: gravity at p = 0 from the rest shape; then 0 -> 2 -> 4 kPa, each from the "
         "previous state (`previous=`). Wall and CPU seconds of `solve`; 'assembly / "
         "linear' are the solver's own wall split over all three solves; 'case' is the whole "
         "case with mesh and model build. s / it = all wall seconds / all iterations. u = tip(4 kPa) - "
         "tip(0) [mm] at the default tip probe."),
        "",
        ("| element | grid [mm] | layers | nodes | unknowns | settle its | settle wall / CPU "
         "[s] | 0->2->4 kPa its | 0->2->4 wall / CPU [s] | assembly / linear [s] | s / it | "
         "\\|u(4 kPa)\\| [mm] | u (x, y, z) [mm] | case [s] |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for spec in specs:
        r = done[spec]
        s0, rest = r["solves"][0], r["solves"][1:]
        its = sum(s["its"] for s in rest)
        w, c = sum(s["wall_s"] for s in rest), sum(s["cpu_s"] for s in rest)
        asm = sum(s["parts_s"].get("assembly", 0.0) for s in r["solves"])
        lin = sum(s["parts_s"].get("solve", 0.0) for s in r["solves"])
        per = (s0["wall_s"] + w) / max(1, s0["its"] + its)
        u = np.array(r["solves"][-1]["u_mm"])
        ok = "" if all(s["converged"] for s in r["solves"]) else " (not converged)"
        lines.append(
            f"| P{r['order']} | {r['h_mm']:g} | {r['layers']} | {r['nodes']:,} | "
            f"{r['unknowns']:,} | {s0['its']} | {s0['wall_s']:.1f} / {s0['cpu_s']:.1f} | "
            f"{' + '.join(str(s['its']) for s in rest)} = {its} | {w:.1f} / {c:.1f} | "
            f"{asm:.1f} / {lin:.1f} | {per:.2f} | {np.linalg.norm(u):.3f}{ok} | "
            f"{', '.join(f'{x:.3f}' for x in u)} | {r.get('case_wall_s', math.nan):.0f} |")
    ex = [s for s in specs if "explicit" in done[s]]
    if ex:
        lines += [
            "",
            ("Explicit study cost per simulated second = (1 / stable step) x step cost, the "
             "stable step `stable_dt` = cfl_safety x element estimate read at the settled "
             "state (gravity, p = 0; at rest), the step (`SolverExplicit.step`, contact off, "
             "lumped pressure as the explicit kind uses, 2 kPa) best of 3 x 200; a study "
             "refreshes the step as the finger deforms and adds its own per-step overhead."),
            "",
            ("| element | grid [mm] | layers | nodes | cfl_safety | estimate [us] | stable "
             "step [us] | steps / s | step [ms] (CPU) | wall s per simulated s |"),
            "|---|---|---|---|---|---|---|---|---|---|",
        ]
        for spec in ex:
            r, e = done[spec], done[spec]["explicit"]
            steps = 1.0 / e["stable_dt"]
            lines.append(
                f"| P{r['order']} | {r['h_mm']:g} | {r['layers']} | {r['nodes']:,} | "
                f"{e['cfl_safety']:g} | {e['element_dt'] * 1e6:.3f} | "
                f"{e['stable_dt'] * 1e6:.3f} | {steps:,.0f} | {e['step_ms']:.3f} "
                f"({e['step_cpu_ms']:.3f}) | {steps * e['step_ms'] * 1e-3:.1f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", nargs="+", default=["1:6:1", "2:6:1", "1:3:2", "2:3:2"])
    ap.add_argument("--cache", default="/tmp/bench_p2.json")
    ap.add_argument("--load", default="", help="note on other load, for the section text")
    ap.add_argument("--note", default="", help="free text for the section's first paragraph")
    ap.add_argument("--no-write", action="store_true")
    args = ap.parse_args(argv)
    cache = Path(args.cache)
    done = json.loads(cache.read_text()) if cache.exists() else {}

    def log(text):
        print(text, flush=True)

    for spec in args.cases:
        if spec not in done:
            t = time.perf_counter()
            done[spec] = case(spec, log)
            done[spec]["case_wall_s"] = time.perf_counter() - t
            cache.write_text(json.dumps(done))
            log(f"{spec}: {done[spec]['case_wall_s']:.0f} s with build")
    text = table(done, args.cases, args)
    print(text)
    if not args.no_write:
        write_section(SECTION, text, file="BENCHMARKS.md")
    return 0 if all(math.isfinite(s["wall_s"]) for k in args.cases
                    for s in done[k]["solves"]) else 1


if __name__ == "__main__":
    sys.exit(main())
