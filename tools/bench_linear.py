"""Sparse direct solvers of the Newton systems: MKL PARDISO against SciPy's SuperLU.

Measures, on the finger's augmented systems [[K, B^T], [B, -C]] at the rest shape (the
settle's first Newton system), analysis, factorisation and solve times of each library
(SuperLU with each ordering); then the settle under gravity and a quasi-static
0 -> 10 kPa sweep with each. Results gather in a JSON file (parts can run apart) and
write the section "Sparse direct solvers of the Newton systems (tools/bench_linear.py)".

Usage: python tools/bench_linear.py [--part systems settle sweep] [--systems-mm 6 3]
           [--settle-mm 3] [--settle-solvers pardiso superlu:COLAMD]
           [--sweep-mm 6 3] [--sweep-solvers pardiso superlu:COLAMD] [--sweep-frames 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import validation_md

from warpfinger.fem.contact import ContactPenalty
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.linear import (
    LinearPardiso,
    LinearSuperLU,
    backward_error,
    make_linear_solver,
)
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.run.cases import plan_cases
from warpfinger.run.simulate import RELAX_TOL, CaseRunner
from warpfinger.scene import load_scene

SECTION = "Sparse direct solvers of the Newton systems (tools/bench_linear.py)"
SWEEP_KPA = 10.0


def _solver(spec: str):
    """``pardiso[:nospread]``, ``superlu`` or ``superlu:ORDERING[:sym]`` -> a LinearSolver."""
    kind, _, rest = spec.partition(":")
    if kind == "pardiso" and rest == "nospread":
        solver = LinearPardiso()
        solver.spread = False
        return solver
    if kind == "superlu" and rest:
        ordering, _, sym = rest.partition(":")
        return LinearSuperLU(ordering, symmetric_mode=sym == "sym")
    return make_linear_solver(kind)


LAYERS = []
"""Extra scene overrides for every mesh (``--layers``)."""


def _finger(h, kind="auto", extra=()):
    scene = load_scene("pneunet", [f"mesh.max_size_mm={h}", f'solver.linear="{kind}"',
                                   *LAYERS, *extra])
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh)


def _timed(fn, repeat=1):
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, statistics.median(times)


def part_systems(h) -> dict:
    """Times of each library on the rest-shape augmented system of the h mm finger."""
    scene, mesh, model = _finger(h)
    static = SolverStatic(model, scene.solver,
                          contact=ContactPenalty.from_config(model, scene.contact))
    x = model.rest_positions_np.astype(np.float64)
    pressure, f_const = static._loads(model.control())
    K, B = static.tangent_parts(x, pressure)
    free = static.free
    K, B = K.tocsr()[free][:, free], B[:, free]
    A = sp.bmat([[K, B.T], [B, -sp.diags(1.0 / static._node_stiffness)]], format="csr")
    b = np.concatenate([static.residual(x, pressure, f_const).ravel()[free],
                        np.zeros(B.shape[0])])
    out = {"h_mm": h, "tets": mesh.tet_count, "free_dof": int(free.sum()), "n": A.shape[0],
           "nnz": int(A.nnz), "solvers": {}}
    p = LinearPardiso()
    _, t_an = _timed(lambda: p.analyse(A))
    _, t_fac = _timed(lambda: p.factor(A), repeat=3)
    xp, t_sol = _timed(lambda: p.solve(b), repeat=3)
    out["solvers"]["pardiso"] = {"analyse_s": t_an, "factor_s": t_fac, "solve_s": t_sol,
                                 "factor_nnz": p.factor_nonzeros,
                                 "perturbed_pivots": p.perturbed_pivots,
                                 "backward_error": backward_error(A, xp, b)}
    p.release()
    print(h, "pardiso", out["solvers"]["pardiso"], flush=True)
    for spec in ("superlu:COLAMD", "superlu:COLAMD:sym", "superlu:MMD_AT_PLUS_A",
                 "superlu:MMD_AT_PLUS_A:sym"):
        s = _solver(spec)
        _, t_fac = _timed(lambda s=s: s.factor(A))
        xs, t_sol = _timed(lambda s=s: s.solve(b), repeat=3)
        out["solvers"][spec] = {"factor_s": t_fac, "solve_s": t_sol,
                                "factor_nnz": int(s._lu.L.nnz + s._lu.U.nnz),
                                "backward_error": backward_error(A, xs, b),
                                "max_diff_to_pardiso": float(np.abs(xs - xp).max()
                                                             / np.abs(xp).max())}
        print(h, spec, out["solvers"][spec], flush=True)
        s.release()
    return out


def part_settle(h, spec) -> dict:
    """The settle under gravity (tol = RELAX_TOL, as a run makes it) with one library."""
    scene, mesh, model = _finger(h)
    static = SolverStatic(model, scene.solver,
                          contact=ContactPenalty.from_config(model, scene.contact))
    static.linear = _solver(spec)
    state = model.state()
    result, wall = _timed(lambda: static.solve(state, model.control(), tol=RELAX_TOL))
    tip = state.positions()[mesh.points[:, 0] >= mesh.points[:, 0].max() - 1e-9].mean(axis=0)
    out = {"h_mm": h, "solver": spec, "name": static.linear.name, "wall_s": wall,
           "iterations": result.iterations, "converged": bool(result.converged),
           "parts_s": result.wall_s, "analyses": getattr(static.linear, "analyses", None),
           "tip_m": tip.tolist(), "tets": mesh.tet_count}
    print(out, flush=True)
    return out


def part_sweep(h, spec, frames) -> dict:
    """A quasi-static 0 -> 10 kPa ramp in ``frames`` frames after the settle."""
    rate = 100.0
    ramp = frames / rate
    scene, mesh, _ = _finger(h, extra=[f"pressure.levels_kpa=[{SWEEP_KPA}]",
                                       f"pressure.ramp_s={ramp}",
                                       f"output.frame_rate_hz={rate}"])
    runner = CaseRunner(scene, mesh, quasi_static=True, duration=ramp, stream=None)
    runner.static.linear = _solver(spec)
    (case,) = plan_cases(scene)
    _, t_settle = _timed(runner.settle)
    result, t_run = _timed(lambda: runner.run(case))
    arrays, stats = result["arrays"], result["stats"]
    disp = (arrays["tip_m"] - arrays["settled_tip_m"])[-1]
    out = {"h_mm": h, "solver": spec, "name": runner.static.linear.name,
           "tets": mesh.tet_count, "frames": int(len(arrays["time_s"]) - 1),
           "settle_s": t_settle, "sweep_s": t_run, "newton_iterations": stats["relax_steps"],
           "equilibrium": stats["equilibrium"], "complete": bool(arrays["complete"]),
           "failure": None if result["failure"] is None else str(result["failure"]),
           "final_tip_mm": (disp * 1e3).tolist(),
           "analyses": getattr(runner.static.linear, "analyses", None),
           "factor_nnz": getattr(runner.static.linear, "factor_nonzeros", None)}
    print(out, flush=True)
    return out


def _machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version()}


def _fmt(v, nd=2):
    return "-" if v is None else f"{v:.{nd}f}"


def render(res: dict) -> str:
    m = res.get("machine", {})
    lines = ["", (f"Machine: {m.get('cpu', '?')}, {m.get('cores', '?')} cores, Python "
                  f"{m.get('python', '?')}; MKL pinned to one thread. Load average (1 min) "
                  f"over the runs: {', '.join(f'{x:.1f}' for x in res.get('loads', []))} "
                  "(other work ran on the machine, the other core busy: times are upper "
                  "bounds)."), ""]
    if res.get("systems"):
        lines += [("Rest-shape augmented system of the finger (first Newton system of the "
                  "settle; `n` unknowns, nonzeros of the full matrix); times in seconds, "
                  "factorisation and solve the median of three for PARDISO:"), "",
                  ("| h [mm] | tets | n | nnz | solver | analyse | factor | solve | "
                  "nnz(factor) | backward error |"), "|---|---|---|---|---|---|---|---|---|---|"]
        for sysm in sorted(res["systems"].values(), key=lambda s: -s["h_mm"]):
            for name, s in sysm["solvers"].items():
                lines.append(f"| {sysm['h_mm']:g} | {sysm['tets']} | {sysm['n']} | "
                             f"{sysm['nnz']} | {name} | {_fmt(s.get('analyse_s'))} | "
                             f"{_fmt(s['factor_s'])} | {_fmt(s['solve_s'], 3)} | "
                             f"{s['factor_nnz']} | {s['backward_error']:.1e} |")
        lines.append("")
    if res.get("settle"):
        lines += [("Settle under gravity from the rest shape (`SolverStatic.solve`, "
                  "tol 1e-4 as a run uses):"), "",
                  ("| h [mm] | tets | solver | wall [s] | Newton iterations | assembly [s] | "
                  "linear solves [s] | residuals [s] | analyses |"),
                  "|---|---|---|---|---|---|---|---|---|"]
        for s in res["settle"].values():
            p = s["parts_s"]
            lines.append(f"| {s['h_mm']:g} | {s['tets']} | {s['name']} | {s['wall_s']:.1f} | "
                         f"{s['iterations']} | {p['assembly']:.1f} | {p['solve']:.1f} | "
                         f"{p['residual']:.1f} | {s['analyses'] or '-'} |")
        lines.append("")
    if res.get("sweep"):
        lines += [(f"Quasi-static 0 -> {SWEEP_KPA:g} kPa ramp after the settle (CaseRunner, "
                  "one Newton solve per frame along the load path):"), "",
                  ("| h [mm] | tets | solver | frames | settle [s] | sweep [s] | "
                  "Newton iterations | final tip x, z [mm] | analyses |"),
                  "|---|---|---|---|---|---|---|---|---|"]
        for s in res["sweep"].values():
            tip = s["final_tip_mm"]
            label = s["name"] + (", no spread" if s["solver"].endswith("nospread") else "")
            lines.append(f"| {s['h_mm']:g} | {s['tets']} | {label} | {s['frames']} | "
                         f"{s['settle_s']:.1f} | {s['sweep_s']:.1f} | "
                         f"{s['newton_iterations']} | {tip[0]:+.3f}, {tip[2]:+.3f} | "
                         f"{s['analyses'] or '-'} |")
        lines.append("")
    lines.extend(res.get("notes", []))
    return "\n".join(lines).rstrip() + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--part", nargs="+", default=["systems", "settle", "sweep"],
                    choices=("systems", "settle", "sweep", "write"))
    ap.add_argument("--systems-mm", type=float, nargs="*", default=[6.0, 3.0])
    ap.add_argument("--settle-mm", type=float, nargs="*", default=[3.0])
    ap.add_argument("--settle-solvers", nargs="*", default=["pardiso", "superlu:COLAMD"])
    ap.add_argument("--sweep-mm", type=float, nargs="*", default=[6.0, 3.0])
    ap.add_argument("--sweep-solvers", nargs="*", default=["pardiso", "superlu:COLAMD"])
    ap.add_argument("--sweep-frames", type=int, default=5)
    ap.add_argument("--results", default=str(Path(tempfile.gettempdir())
                                             / "bench_linear.json"))
    ap.add_argument("--layers", type=int, default=None,
                    help="mesh.min_layers (default: the scene's)")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    if args.layers is not None:
        LAYERS.append(f"mesh.min_layers={args.layers}")
    from warpfinger.warp_runtime import init_warp

    init_warp()
    path = Path(args.results)
    res = json.loads(path.read_text()) if path.exists() else {}
    res["machine"] = _machine()
    res.setdefault("loads", [])

    def save():
        res["loads"].append(os.getloadavg()[0])
        path.write_text(json.dumps(res, indent=1))

    if "systems" in args.part:
        for h in args.systems_mm:
            res.setdefault("systems", {})[f"{h:g}"] = part_systems(h)
            save()
    if "settle" in args.part:
        for h in args.settle_mm:
            for spec in args.settle_solvers:
                res.setdefault("settle", {})[f"{h:g} {spec}"] = part_settle(h, spec)
                save()
    if "sweep" in args.part:
        for h in args.sweep_mm:
            for spec in args.sweep_solvers:
                res.setdefault("sweep", {})[f"{h:g} {spec}"] = part_sweep(
                    h, spec, args.sweep_frames)
                save()
    text = render(res)
    print(text)
    if not args.no_md:
        validation_md.write_section(SECTION, text, file="BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
