"""Speed of the explicit solver beside a NumPy step, Newton's semi-implicit solver and XPBD,
on meshes of about 1k to 200k tets; batching; wall time and memory of the paper study.

Usage: python tools/bench.py [--repeats 5] [--quick] [--study-duration-s 0.01] [--no-md]
Writes its tables into BENCHMARKS.md (section "Solver throughput (tools/bench.py)").
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
from pathlib import Path
import platform
import resource
import sys
import tempfile
import time

import numpy as np
import warp as wp

import validation_md

ROOT = Path(__file__).resolve().parents[1]
SECTION = "Solver throughput (tools/bench.py)"
PRESSURE = 2.0e3   # Pa, held on every cavity in the throughput runs
SIZES = [   # label, scene, overrides
    ("box 4 mm", "cantilever", ["mesh.max_size_mm=4", "mesh.min_layers=1"]),
    ("finger 6 mm", "pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1"]),
    ("finger 3 mm (default)", "pneunet", []),
    ("finger 1.5 mm", "pneunet", ["mesh.max_size_mm=1.5"]),
    ("finger 1.1 mm", "pneunet", ["mesh.max_size_mm=1.1"]),
]


# --- the machine -------------------------------------------------------------------------


def machine() -> dict:
    model = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        import newton
        newton_version = newton.__version__
    except ImportError:
        newton_version = None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {"cpu": model, "cores": cores, "python": platform.python_version(),
            "numpy": np.__version__, "warp": wp.config.version, "newton": newton_version,
            "load": os.getloadavg()[0], "date": time.strftime("%Y-%m-%d", time.gmtime())}


# --- contenders: each prepares on a mesh and then runs n steps ------------------------------


class WarpExplicit:
    """SolverExplicit.step with pressure, clamp and gravity (dt refreshed every 100 steps,
    the longest interval of the stepping loop)."""

    def __init__(self, scene, mesh, *, contact: bool = False, legacy: bool = False,
                 deviatoric: str | None = None):
        from warpfinger.fem.contact import ContactPenalty
        from warpfinger.fem.model import build_model
        from warpfinger.fem.solvers.explicit import SolverExplicit

        self.model = build_model(scene, mesh)
        cp = ContactPenalty.from_config(self.model, scene.contact) if contact else None
        cls = legacy_solver_class() if legacy else SolverExplicit
        self.solver = cls(self.model, scene.solver, contact=cp,
                          deviatoric="element" if legacy else deviatoric)
        self.a, self.b, self.control = self.model.state(), self.model.state(), self.model.control()
        self.control.set_pressure(PRESSURE)
        self.dt = self.solver.stable_dt(self.a)
        self.since = 0
        self.run(5)   # compile, record launches

    def run(self, n: int) -> None:
        s = self.solver
        for _ in range(n):
            if self.since >= s.dt_refresh_steps:
                self.dt, self.since = s.stable_dt(self.a), 0
            s.step(self.a, self.b, self.control, self.dt)
            self.a, self.b = self.b, self.a
            self.since += 1
        wp.synchronize_device(self.model.device)


def legacy_solver_class():
    """SolverExplicit with the element force pass of before (F, ``yeoh_dev_pk1``, ``pow``;
    element deviatoric strain)."""
    from warpfinger.kernels import fem
    from warpfinger.fem.solvers.explicit import _VOLUMETRIC, SolverExplicit

    class Legacy(SolverExplicit):
        def _force_launches(self, state, control, elastic, record):
            cmds = super()._force_launches(state, control, elastic, record)
            if not (record and elastic):
                raise NotImplementedError("the legacy variant is for recorded steps only")
            m = self.model
            i = next(k for k, c in enumerate(cmds) if c.kernel is fem.tet_force_metric_kernel)
            cmds[i] = wp.launch(
                fem.tet_force_kernel, dim=m.tet_count,
                inputs=[state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                        m.tet_rest_volume, state.node_volume, m.node_rest_volume, m.c10,
                        m.c20, m.c30, m.bulk, _VOLUMETRIC[self.volumetric]],
                outputs=[state.particle_f], device=m.device, record_cmd=True)
            return cmds

    return Legacy


class NumpyStep:
    """warpfinger.fem.reference_numpy.step (float64, vectorised over all tets)."""

    def __init__(self, scene, mesh):
        from warpfinger.fem import reference_numpy as rn
        from warpfinger.fem.model import build_model

        model = build_model(scene, mesh)
        self.rn, self.ref = rn, rn.ReferenceModel.from_model(model)
        self.x = model.rest_positions_np.copy()
        self.v = np.zeros_like(self.x)
        self.target = model.rest_positions_np
        from warpfinger.fem.solvers.explicit import SolverExplicit
        self.dt = SolverExplicit(model, scene.solver).stable_dt(model.state())
        self.run(1)

    def run(self, n: int) -> None:
        for _ in range(n):
            self.x, self.v = self.rn.step(self.ref, self.x, self.v, self.target, PRESSURE,
                                          self.dt)


class NewtonSemiImplicit:
    """newton.solvers.SolverSemiImplicit: neo-Hookean tets with the same mu and lambda,
    clamped nodes as zero-mass particles, gravity; no pressure, contact off."""

    def __init__(self, scene, mesh):
        import newton

        mat = scene.material
        mu = 2.0 * mat.c10
        lam = mat.bulk - 2.0 / 3.0 * mu
        g = np.asarray(scene.gravity.acceleration, dtype=float)
        builder = newton.ModelBuilder()
        builder.add_soft_mesh(pos=wp.vec3(0.0, 0.0, 0.0), rot=wp.quat_identity(), scale=1.0,
                              vel=wp.vec3(0.0, 0.0, 0.0), vertices=mesh.points.tolist(),
                              indices=mesh.tets.ravel().tolist(), density=mat.density,
                              k_mu=mu, k_lambda=lam, k_damp=0.0, add_surface_mesh_edges=False)
        for i in mesh.fixed_nodes:
            builder.particle_mass[int(i)] = 0.0
        self.model = builder.finalize(device="cpu")
        self.model.set_gravity(tuple(g))
        self.model.particle_grid = None
        self.solver = newton.solvers.SolverSemiImplicit(self.model, enable_tri_contact=False)
        self.s0, self.s1 = self.model.state(), self.model.state()
        self.control = self.model.control()
        from warpfinger.fem.model import build_model
        from warpfinger.fem.solvers.explicit import SolverExplicit
        m = build_model(scene, mesh)
        self.dt = SolverExplicit(m, scene.solver).stable_dt(m.state())
        self.run(5)

    def run(self, n: int) -> None:
        for _ in range(n):
            self.s0.clear_forces()
            self.solver.step(self.s0, self.s1, self.control, None, self.dt)
            self.s0, self.s1 = self.s1, self.s0
        wp.synchronize_device("cpu")


class XPBD:
    """warpfinger.fem.solvers.xpbd.SolverXPBD.step (one substep) with pressure, clamp, gravity."""

    def __init__(self, scene, mesh):
        from warpfinger.fem.model import build_model
        from warpfinger.fem.solvers.xpbd import SolverXPBD

        self.model = build_model(scene, mesh)
        self.solver = SolverXPBD(self.model, scene.solver)
        self.a, self.b, self.control = self.model.state(), self.model.state(), self.model.control()
        self.control.set_pressure(PRESSURE)
        self.dt = self.solver.stable_dt(self.a)
        self.run(3)

    def run(self, n: int) -> None:
        for _ in range(n):
            self.solver.step(self.a, self.b, self.control, self.dt)
            self.a, self.b = self.b, self.a
        wp.synchronize_device(self.model.device)


def contenders(scene, mesh, quick: bool) -> dict:
    out = {"warp": lambda: WarpExplicit(scene, mesh),
           "warp, edge strain": lambda: WarpExplicit(scene, mesh, deviatoric="edge"),
           "warp, before": lambda: WarpExplicit(scene, mesh, legacy=True),
           "warp + contact": lambda: WarpExplicit(scene, mesh, contact=True),
           "numpy": lambda: NumpyStep(scene, mesh)}
    try:
        import newton  # noqa: F401
        out["newton semi-implicit"] = lambda: NewtonSemiImplicit(scene, mesh)
    except ImportError:
        pass
    try:
        from warpfinger.fem.solvers.xpbd import SolverXPBD  # noqa: F401
        out["xpbd substep"] = lambda: XPBD(scene, mesh)
    except ImportError:
        pass
    if quick:
        out.pop("warp + contact")
    return out


# --- measurements ------------------------------------------------------------------------


def throughput(repeats: int, quick: bool) -> list[dict]:
    """Median tet-steps/s of every contender per mesh, interleaved run by run."""
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    rows = []
    for label, name, overrides in (SIZES[:3] if quick else SIZES):
        scene = load_scene(name, overrides)
        mesh = build_mesh(scene)
        tets = mesh.tet_count
        built = {}
        for key, make in contenders(scene, mesh, quick).items():
            try:
                built[key] = make()
            except Exception as exc:   # a peer that cannot run this scene is reported, not fatal
                print(f"  {label}: {key} skipped ({type(exc).__name__}: {exc})", file=sys.stderr)
        rates = {k: [] for k in built}
        for _ in range(repeats):
            for key, c in built.items():
                target = 2.0e5 if key == "numpy" else 4.0e6   # tet-steps per measurement
                n = max(2, int(target / tets))
                t0 = time.perf_counter()
                c.run(n)
                rates[key].append(tets * n / (time.perf_counter() - t0))
        row = {"label": label, "tets": tets, "nodes": mesh.node_count,
               "rates": {k: float(np.median(v)) for k, v in rates.items()},
               "spread": {k: (float(min(v)), float(max(v))) for k, v in rates.items()},
               "dt": {k: float(getattr(c, "dt", math.nan)) for k, c in built.items()}}
        rows.append(row)
        print(f"  {label}: {tets} tets " + ", ".join(
            f"{k} {v / 1e6:.2f}" for k, v in row["rates"].items()) + " M tet-steps/s",
            file=sys.stderr)
        del built
    return rows


def batching(repeats: int, sizes=(1, 2, 4, 8, 16)) -> list[dict]:
    """Tet-steps/s of one batched model of B coarse fingers (warpfinger.fem.batch)."""
    from warpfinger.fem.batch import build_batch
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    scene = load_scene("pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1"])
    mesh = build_mesh(scene)
    runs = {}
    for B in sizes:
        model, solver, layout = build_batch(scene, [mesh] * B)
        a, b, control = model.state(), model.state(), model.control()
        control.set_pressure(layout.cavity_pressure([PRESSURE * (1 + k % 3) for k in range(B)]))
        dt = solver.stable_dt(a)
        for _ in range(5):
            solver.step(a, b, control, dt)
            a, b = b, a
        runs[B] = [model, solver, a, b, control, dt]
    rates = {B: [] for B in sizes}
    for _ in range(repeats):
        for B, r in runs.items():
            model, solver, a, b, control, dt = r
            n = max(5, int(4.0e6 / model.tet_count))
            t0 = time.perf_counter()
            for _ in range(n):
                solver.step(a, b, control, dt)
                a, b = b, a
            r[2], r[3] = a, b
            rates[B].append(model.tet_count * n / (time.perf_counter() - t0))
    return [{"batch": B, "tets": runs[B][0].tet_count, "rate": float(np.median(rates[B]))}
            for B in sizes]


def _study_child(duration: float, queue) -> None:
    """The paper study (3 levels + random) for ``duration`` [s] of each schedule: the settle
    once, then the cases with ``jobs`` = 1 and 2 (``simulate``'s own loop), files written."""
    from warpfinger.run.cases import plan_cases
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene
    from warpfinger.run.runs import write_case
    from warpfinger.run.simulate import CaseRunner, _case_results

    from warpfinger.warp_runtime import init_warp


    init_warp()
    scene = load_scene("pneunet", [])
    mesh = build_mesh(scene)
    cases = plan_cases(scene) + plan_cases(scene, schedule="random")
    t0 = time.perf_counter()
    runner = CaseRunner(scene, mesh, duration=duration, stream=None)
    settle = runner.settle()
    out = {"settle_wall": time.perf_counter() - t0, "settle_steps": settle.steps,
           "tets": mesh.tet_count, "jobs": {}}
    for jobs in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            t1 = time.perf_counter()
            stats = {}
            for spec, result in _case_results(runner, cases, jobs, None):
                write_case(Path(tmp), result["arrays"])
                stats[spec.name] = {"full_s": spec.schedule.duration_s,
                                    "steps": result["stats"]["steps"],
                                    "wall": result["stats"]["wall_s"]}
            out["jobs"][jobs] = {"wall": time.perf_counter() - t1, "cases": stats}
    out["rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["worker_rss_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0
    queue.put(out)


def study(duration: float) -> dict:
    """Run :func:`_study_child` in a fresh process (so its peak memory is its own)."""
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    p = ctx.Process(target=_study_child, args=(duration, queue))
    p.start()
    result = queue.get()
    p.join()
    return result


def extrapolate(res: dict, jobs: int, duration: float) -> dict:
    """Whole-study wall time from the measured fraction: each case's wall scales with its
    schedule length (steps at the measured rate), the settle once, cases list-scheduled in
    order on ``jobs`` workers."""
    cases = res["jobs"][jobs]["cases"].values()
    per_case = [c["wall"] * c["full_s"] / duration for c in cases]
    workers = [0.0] * jobs
    for w in per_case:
        workers[workers.index(min(workers))] += w
    return {"steps": sum(c["steps"] * c["full_s"] / duration for c in cases),
            "wall": res["settle_wall"] + max(workers),
            "ms_per_step": 1e3 * sum(c["wall"] for c in cases) / sum(c["steps"] for c in cases)}


# --- report -------------------------------------------------------------------------------


def markdown(info, rows, batch, studies, args) -> str:
    m = info
    lines = [
        f"Command: `.venv/bin/python tools/bench.py --repeats {args.repeats}"
        + (" --quick" if args.quick else "") + f" --study-duration-s {args.study_duration_s}`.",
        f"Machine: {m['cpu']}, {m['cores']} cores (shared with other jobs; load average "
        f"{m['load']:.1f} at the start), Python {m['python']}, NumPy {m['numpy']}, Warp "
        f"{m['warp']}, Newton {m['newton'] or 'not installed'}; {m['date']}. Every CPU launch "
        "of Warp runs on one thread, so each column is one core.",
        "",
        f"### Tet-steps per second (median of {args.repeats}, contenders interleaved)",
        "",
        f"All at {PRESSURE / 1e3:g} kPa on every cavity, clamp and gravity on, stable step "
        "refreshed every 100 steps. warp: `SolverExplicit.step` (Yeoh, nodal volumetric "
        "term, the element's deviatoric strain: one fused pass from per-tet rest "
        "constants); warp, edge strain: the same with the opt-in edge-smoothed deviatoric "
        "strain (three passes); warp, before: the element strain with the force pass of "
        "before the fused one (F formed, `pow`); numpy: `warpfinger.fem.reference_numpy.step`, float64; newton: "
        "`SolverSemiImplicit` (neo-Hookean, same mu and lambda, no pressure, contact off; its "
        "surface triangles, with zero stiffness, are still evaluated); xpbd: one "
        "`SolverXPBD` substep.",
        ""]
    keys = list(rows[0]["rates"])
    lines.append("| mesh | tets | " + " | ".join(f"{k} [M/s]" for k in keys)
                 + " | warp / before | warp / numpy | warp / newton |")
    lines.append("|---|---|" + "---|" * (len(keys) + 3))
    for r in rows:
        rt = r["rates"]
        ratio = (lambda k: f"{rt['warp'] / rt[k]:.2f}" if k in rt else "n/a")
        lines.append(f"| {r['label']} | {r['tets']:,} | "
                     + " | ".join(f"{rt[k] / 1e6:.3g}" for k in keys)
                     + f" | {ratio('warp, before')} | {ratio('numpy')} | "
                     f"{ratio('newton semi-implicit')} |")
    if "xpbd substep" in keys:
        dts = [f"{r['label']}: xpbd {r['dt']['xpbd substep'] * 1e6:.3g} us, explicit "
               f"{r['dt']['warp'] * 1e6:.3g} us" for r in rows]
        lines += ["", "Step sizes at rest (XPBD takes longer substeps): " + "; ".join(dts) + "."]
    lines += ["", "### Batching (`warpfinger.fem.batch`): B coarse fingers in one model",
              "", "| B | tets | M tet-steps/s | per finger [steps/s] |", "|---|---|---|---|"]
    for b in batch:
        lines.append(f"| {b['batch']} | {b['tets']:,} | {b['rate'] / 1e6:.3g} | "
                     f"{b['rate'] / (b['tets'] / b['batch']):.0f} |")
    if not studies:
        return "\n".join(lines + ([""] + [args.note] if args.note else [])) + "\n"
    lines += ["", "### Paper study at the default resolution (3 levels + random schedule)", "",
              f"Measured: the settle in full, then the first {args.study_duration_s:g} s of "
              "every case through `simulate()` (all of `CaseRunner.run`: loads, steps, "
              "checks, frames, files); the rest extrapolated by schedule length at the "
              "measured steps per simulated second. The stable step falls as the walls "
              "stretch (2.7 us at 10 kPa applied at once against 9.1 us at rest), so the "
              "extrapolation is a lower bound.", "",
              "| jobs | settle [s] (steps) | fraction wall [s] | ms/step | study steps (est.) "
              "| study wall (est.) [min] |", "|---|---|---|---|---|---|"]
    for jobs, (res, ext) in studies.items():
        lines.append(f"| {jobs} | {res['settle_wall']:.0f} ({res['settle_steps']:,}) | "
                     f"{res['jobs'][jobs]['wall']:.1f} | {ext['ms_per_step']:.2f} | "
                     f"{ext['steps']:,.0f} | {ext['wall'] / 60:.1f} |")
    if studies:
        res = next(iter(studies.values()))[0]
        lines += ["", f"Peak resident memory: {res['rss_mib']:.0f} MiB for the process that "
                  f"settles and runs the cases, {res['worker_rss_mib']:.0f} MiB for the largest "
                  f"worker ({res['tets']:,} tets)."]
    if args.note:
        lines += ["", args.note]
    return "\n".join(lines) + "\n"


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``## name`` of BENCHMARKS.md."""
    validation_md.write_section(name, "\n" + body, file="BENCHMARKS.md")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--quick", action="store_true", help="three smaller meshes, no contact")
    p.add_argument("--study-duration-s", type=float, default=0.01,
                   help="simulated time of each case measured in the paper study (0: skip)")
    p.add_argument("--note", default="", help="text appended to the section")
    p.add_argument("--no-md", action="store_true", help="print only; leave BENCHMARKS.md")
    args = p.parse_args()
    from warpfinger.warp_runtime import init_warp

    init_warp()
    info = machine()
    print(info, file=sys.stderr)
    rows = throughput(args.repeats, args.quick)
    batch = batching(args.repeats)
    studies = {}
    if args.study_duration_s > 0:
        res = study(args.study_duration_s)
        print(f"  study: {res}", file=sys.stderr)
        studies = {jobs: (res, extrapolate(res, jobs, args.study_duration_s)) for jobs in (1, 2)}
    body = markdown(info, rows, batch, studies, args)
    print(body)
    if not args.no_md:
        write_section(SECTION, body)


if __name__ == "__main__":
    main()
