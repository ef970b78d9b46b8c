"""Implicit (BDF2 / backward Euler) against explicit time stepping on one pressure case.

Measures, side by side in one process, the wall time, steps, Newton iterations and
factorisations of each solver, and the implicit tip error against the explicit run:
max over frames |tip - tip_ref| / peak |tip_ref - settled|. Both share one settle.

    python tools/bench_implicit.py --max-size-mm 6 --pressure-kpa 4 10
    python tools/bench_implicit.py --max-size-mm 8 --pressure-kpa 4 --ramp-s 0.2 --hold-s 0.1
"""

from __future__ import annotations

import argparse
import io
import json
import time

import numpy as np


def runner_for(scene_name: str, overrides: list[str], kind: str):
    """A ``CaseRunner`` of the scene with ``solver.kind = kind``.

    With the ``implicit`` kind registered the scene says so; otherwise the explicit
    runner's solver is swapped for :class:`SolverImplicit` on the same model and terms
    (the settle is the same Newton statics either way)."""
    from warpfinger.fem.solvers.registry import SOLVERS
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.run.simulate import CaseRunner
    from warpfinger.scene import load_scene

    registered = kind in SOLVERS
    scene = load_scene(scene_name, overrides + [f'solver.kind="{kind if registered else "explicit"}"'])
    runner = CaseRunner(scene, build_mesh(scene), stream=io.StringIO())
    if not registered:
        from warpfinger.fem.solvers.implicit import SolverImplicit

        runner.solver = SolverImplicit(runner.model, scene.solver, terms=runner.solver.terms)
    return runner


def tip_error(ref: dict, other: dict) -> float:
    """max_t |tip - tip_ref| / max_t |tip_ref - settled| [-] over the common frames."""
    a, b = ref["arrays"], other["arrays"]
    n = min(len(a["tip_m"]), len(b["tip_m"]))
    peak = np.linalg.norm(a["tip_m"][:n] - a["settled_tip_m"], axis=1).max()
    return float(np.linalg.norm(b["tip_m"][:n] - a["tip_m"][:n], axis=1).max() / peak)


def run_case(runner, level_pa: float):
    from warpfinger.run.cases import plan_cases

    runner.settle()
    spec = next(s for s in plan_cases(runner.scene) if abs(s.level - level_pa) < 1e-6)
    t0 = time.perf_counter()
    out = runner.run(spec)
    wall = time.perf_counter() - t0
    if out["failure"] is not None:
        raise out["failure"]
    return out, wall


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="pneunet")
    p.add_argument("--max-size-mm", type=float, default=6.0)
    p.add_argument("--min-layers", type=int, default=1)
    p.add_argument("--pressure-kpa", type=float, nargs="+", default=[4.0, 10.0])
    p.add_argument("--ramp-s", type=float, default=None)
    p.add_argument("--hold-s", type=float, default=None)
    p.add_argument("--release-s", type=float, default=None)
    p.add_argument("--integrator", nargs="+", default=["bdf2"])
    p.add_argument("--dt-ms", type=float, nargs="+", default=[5.0])
    p.add_argument("--set", action="append", default=[], help="extra scene override")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    levels = ",".join(f"{v:g}" for v in args.pressure_kpa)
    base = [f"mesh.max_size_mm={args.max_size_mm:g}", f"mesh.min_layers={args.min_layers}",
            f"pressure.levels_kpa=[{levels}]", *args.set]
    for key in ("ramp_s", "hold_s", "release_s"):
        if getattr(args, key) is not None:
            base.append(f"pressure.{key}={getattr(args, key):g}")
    explicit = runner_for(args.scene, base, "explicit")
    print(f"mesh {args.max_size_mm:g} mm: {explicit.mesh.node_count} nodes, "
          f"{len(explicit.mesh.tets)} tets", flush=True)
    rows = []
    for kpa in args.pressure_kpa:
        ref, wall = run_case(explicit, kpa * 1e3)
        st = ref["stats"]
        rows.append({"case": f"{kpa:g} kPa", "solver": "explicit", "wall_s": wall,
                     "steps": st["steps"], "tip_error": 0.0})
        print(json.dumps(rows[-1]), flush=True)
        for integrator in args.integrator:
            for dt in args.dt_ms:
                runner = runner_for(args.scene, base + [f'solver.integrator="{integrator}"',
                                                       f"solver.implicit_dt_ms={dt:g}"],
                                    "implicit")
                runner._settled, runner._settle_result = explicit._settled, explicit._settle_result
                out, wall = run_case(runner, kpa * 1e3)
                s = out["stats"]["solver_settings"]
                rows.append({"case": f"{kpa:g} kPa", "solver": f"implicit {integrator}",
                             "dt_ms": dt, "wall_s": wall, "steps": s["implicit_steps"],
                             "newton_iterations": s["newton_iterations"],
                             "factorizations": s["factorizations"],
                             "step_halvings": s["step_halvings"],
                             "explicit_substeps": s["explicit_substeps"],
                             "min_step_ms": s["min_step_s"] * 1e3,
                             "tip_error": tip_error(ref, out)})
                print(json.dumps(rows[-1]), flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
