"""The explicit solver's time step against the true stability limit, at rest and deformed.

Symplectic Euler is stable for dt < 2 / omega_max, omega_max^2 the largest eigenvalue of
M^-1 K(x), K(x) = -df/dx the tangent of every force the solver applies at x: elastic,
follower pressure and wall contact. ``SolverExplicit.stable_dt`` estimates the limit as
``cfl_safety`` times an estimate E(x): min_e l_e / c_e (smallest altitude over the
dilatational wave speed with the Yeoh tangent shear modulus), combined with the contact
bound (``ContactPenalty.limit_dt``, Weyl's inequality). This tool measures omega_max at
states of a run (frame 0, the settled finger, and the frame of each case's peak pressure,
its nodes as written, float32, with that frame's pressure) and reports

    rho = (2 / omega_max) / E(x),

so that a safety s runs at s / rho of the limit. omega_max comes from Arnoldi iteration
(``scipy.sparse.linalg.eigs``, largest magnitude) on the M-symmetrised operator
M^-1/2 K M^-1/2, each product a forward difference of the solver's own float32 forces
(free components only; the largest nodal displacement of a probe is ``--eps`` m, a strain
of about 1e-4 in the smallest element, small against every load and far above the
float32 noise of the forces). The pressure's follower stiffness makes K slightly
unsymmetric, hence ``eigs`` and not ``eigsh``; the eigenvalue taken is the one of largest
magnitude, its real part reported.

Usage: python tools/validate_timestep.py --run RUN_DIR [RUN_DIR ...] [--cases p10kPa ...]
Writes the section "Explicit solver: time step against the stability limit".
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
import tomllib

import numpy as np
import scipy.sparse.linalg as sla

import validation_md

from warpfinger.fem.contact import ContactPenalty
from warpfinger.scene import apply_override, scene_from_dict
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.run.runs import load_case, load_run
from warpfinger.fem.solvers.explicit import SolverExplicit

SECTION = "Explicit solver: time step against the stability limit"


def omega_max(solver, state, control, x, free, mass, eps, tol=1e-4):
    """Largest |eigenvalue|^(1/2) of M^-1 K at x [rad/s], K by forward differences."""
    state.set_positions(x)
    f0 = solver.compute_forces(state, control).numpy().astype(np.float64)[free]
    m_half = np.sqrt(mass)
    n = int(free.sum())

    def matvec(u):
        u = np.real(np.asarray(u, dtype=np.float64)).ravel()
        scale = np.max(np.abs(u / m_half))
        if scale == 0.0:
            return np.zeros(n)
        dx = np.zeros_like(x)
        dx[free] = (eps / scale) * u / m_half
        state.set_positions(x + dx)
        df = solver.compute_forces(state, control).numpy().astype(np.float64)[free] - f0
        return -(df / m_half) * (scale / eps)

    op = sla.LinearOperator((n, n), matvec=matvec, dtype=np.float64)
    v0 = np.random.default_rng(0).standard_normal(n)
    vals, vecs = sla.eigs(op, k=1, which="LM", v0=v0, tol=tol, maxiter=2000)
    lam = float(np.real(vals[0]))
    mode = np.zeros_like(x)
    mode[free] = np.real(vecs[:, 0]) / m_half
    return math.sqrt(max(lam, 0.0)), float(np.imag(vals[0])), mode / np.max(np.abs(mode))


def growth(solver, model, control, x, delta, dt, steps):
    """How much the perturbation ``delta`` of x grows in ``steps`` undamped steps of ``dt``.

    Two runs from x and x + delta (zero velocity, the frame's load); returns
    max |x_a - x_b| at the end over max |delta|. Along the top mode, below the limit it
    stays of order one (|lambda| = 1); above it it grows by |lambda|^steps,
    lambda + 1/lambda = 2 - (omega dt)^2 (1.37^steps at omega dt = 2.1).
    """
    runs = []
    for start in (x, x + delta):
        a, b = model.state(), model.state()
        a.set_positions(start)
        for _ in range(steps):
            solver.step(a, b, control, dt, damping=0.0)
            a, b = b, a
        runs.append(a.positions())
    diff = np.max(np.abs(runs[0] - runs[1]))
    return float(diff / np.max(np.abs(delta))) if np.isfinite(diff) else math.inf


def states_of(case, cases):
    """(label, frame index) of the states to check in one case."""
    p = np.asarray(case["pressure_pa"], dtype=np.float64)
    out = []
    if not cases:   # the first case also gives the settled state
        out.append(("settled (0 kPa)", 0))
    if p.shape[1] == 0:   # no cavity (a tip-load scene): the settled state only
        return out
    p = p.max(axis=1)
    k = int(np.argmax(p))
    out.append((f"{case.name}, t = {case.time[k]:.2f} s ({p[k] / 1e3:.1f} kPa)", k))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", nargs="+", required=True,
                    help="run directories with the cases' .npz files")
    ap.add_argument("--cases", nargs="*", default=None, help="case names (default: all)")
    ap.add_argument("--eps", type=float, default=1e-7,
                    help="largest nodal displacement of a probe [m] (default 1e-7)")
    ap.add_argument("--steps", type=int, default=40,
                    help="steps of the direct stability probe (default 40)")
    ap.add_argument("--probe", type=float, default=1e-7,
                    help="largest nodal amplitude of the probe's top-mode perturbation [m]")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a key of the run's scene (solver or contact settings; "
                         "the mesh must stay the run's)")
    ap.add_argument("--compare", nargs=2, metavar=("RUN_A", "RUN_B"), default=None,
                    help="also compare the same cases of two runs of one scene at two "
                         "safeties: steps and largest tip difference")
    ap.add_argument("--partial", nargs="*", default=[], metavar="CASE.partial.npz",
                    help="also check the last frame of these failed cases (each with the "
                         "solver of its own scene)")
    ap.add_argument("--note", default="", help="text appended to the section")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    rows, meshes, t0 = [], [], time.perf_counter()
    for run in args.run:
        cases = [c for c in load_run(run) if args.cases is None or c.name in args.cases]
        if not cases:
            sys.exit(f"validate_timestep: no case of {run} matches {args.cases}")
        solver, model, label = setup(cases[0], args.set)
        meshes.append(f"{label} ({run})")
        check_run(args, cases, solver, model, label, rows, t0)
    for path in args.partial:
        case = load_case(path)
        solver, model, label = setup(case, args.set)
        meshes.append(f"{label} ({path}, a run that failed: its last frame)")
        check_run(args, [case], solver, model, label, rows, t0, last=True)
    compared = compare(*args.compare) if args.compare else []
    if not args.no_md:
        write_md(args, meshes, rows, compared)
    return 0


def compare(run_a, run_b) -> list[dict]:
    """Steps, cfl_safety and the largest tip difference of the cases two runs share."""
    from warpfinger.run.runs import load_summary

    out = []
    sa, sb = load_summary(run_a)["cases"], load_summary(run_b)["cases"]
    b_cases = {c.name: c for c in load_run(run_b)}
    for a in load_run(run_a):
        b = b_cases.get(a.name)
        if b is None or a.name not in sa or a.name not in sb:
            continue
        ta, tb = a["tip_m"] - a["settled_tip_m"], b["tip_m"] - b["settled_tip_m"]
        peak = float(np.linalg.norm(ta, axis=1).max())
        diff = float(np.linalg.norm(ta - tb, axis=1).max())
        safety = [tomllib.loads(str(c["scene_toml"])).get("solver", {}).get("cfl_safety")
                  for c in (a, b)]
        out.append({"case": a.name, "steps": (sa[a.name]["steps"], sb[b.name]["steps"]),
                    "safety": safety, "peak_mm": peak * 1e3, "diff_mm": diff * 1e3})
        print(f"{a.name}: steps {out[-1]['steps']}, safety {safety}, peak tip "
              f"{peak * 1e3:.3f} mm, largest difference {diff * 1e3:.4f} mm", flush=True)
    return out


def setup(case, overrides):
    """The explicit solver of a case's scene at the current default safety (unless set)."""
    data = tomllib.loads(str(case["scene_toml"]))
    data.get("solver", {}).pop("cfl_safety", None)   # runs of older scenes set it
    for item in overrides:
        apply_override(data, item)
    scene = scene_from_dict(data, name=case.name)
    mesh = build_mesh(scene)
    if len(mesh.points) != case["node_points_m"].shape[1]:
        sys.exit("validate_timestep: the scene of the run meshes to "
                 f"{len(mesh.points)} nodes, its frames have {case['node_points_m'].shape[1]}")
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    solver = SolverExplicit(model, scene.solver, contact=contact)
    kind = "finger" if scene.pressure is not None else "box"
    label = (f"{kind} {scene.mesh.max_size * 1e3:g} mm / "
             f"{scene.mesh.min_layers} layer(s), {len(mesh.tets):,} tets")
    return solver, model, label


def check_run(args, cases, solver, model, label, rows, t0, last: bool = False) -> None:
    state, control = model.state(), model.control()
    # Free components: bit c of a node's fixed mask holds its component c.
    bits = np.asarray(model.fixed_mask_np, dtype=np.int64)[:, None] >> np.arange(3)
    free = (bits & 1) == 0
    mass = np.repeat(model.node_mass_np[:, None], 3, axis=1)[free]
    done: list[str] = []
    for case in cases:
        states = states_of(case, done) if not last else [(
            f"{case.name}, t = {case.time[-1]:.2f} s ({case['pressure_pa'][-1].max() / 1e3:.1f} "
            "kPa), the last frame before a blow-up", len(case.time) - 1)]
        for name, k in states:
            x = case["node_points_m"][k].astype(np.float64)
            if model.cavity_count:
                control.set_pressure(case["pressure_pa"][k])
            state.set_positions(x)
            solver.compute_forces(state, control)   # the contact lists follow the state
            estimate = solver.stable_dt(state) / solver.cfl_safety
            elastic = estimate if not solver.terms else _elastic_only(solver, state)
            w, _, mode = omega_max(solver, state, control, x, free, mass, args.eps)
            rho = (2.0 / w) / estimate
            delta = args.probe * mode
            below = growth(solver, model, control, x, delta, 0.95 * 2.0 / w, args.steps)
            above = growth(solver, model, control, x, delta, 1.05 * 2.0 / w, args.steps)
            rows.append({"mesh": label, "state": name, "estimate_us": estimate * 1e6,
                         "elastic_us": elastic * 1e6, "limit_us": 2e6 / w, "rho": rho,
                         "safety": solver.cfl_safety, "at_safety": solver.cfl_safety / rho,
                         "below": below, "above": above})
            print(f"{label}, {name}: estimate {estimate * 1e6:.3f} us (elastic "
                  f"{elastic * 1e6:.3f}), 2/omega_max {2e6 / w:.3f} us, rho {rho:.3f}, "
                  f"safety {solver.cfl_safety} runs at {solver.cfl_safety / rho:.3f} of the "
                  f"limit; growth in {args.steps} steps at 0.95 / 1.05 of it: {below:.3g} / "
                  f"{above:.3g} ({time.perf_counter() - t0:.0f} s)", flush=True)
        done.append(case.name)


def _elastic_only(solver, state) -> float:
    """The element estimate min l_e / c_e alone [s] (without the contact bound)."""
    return solver.element_dt(state, solver.model.bulk)


def write_md(args, meshes, rows, compared) -> None:
    cmd = "python tools/validate_timestep.py " + " ".join(
        a for a in (f"--run {' '.join(args.run)}",
                    f"--partial {' '.join(args.partial)}" if args.partial else "",
                    f"--cases {' '.join(args.cases)}" if args.cases else "",
                    *(f"--set {s}" for s in args.set),
                    f"--compare {' '.join(args.compare)}" if args.compare else "") if a)
    lines = [
        f"Command: `{cmd}` ({platform.machine()}, {platform.system()}). Runs: "
        + "; ".join(meshes) + ". States are frames of the runs (nodes as written, float32) "
        "with their pressure; the solver is the explicit one of each run's scene (contact as "
        "in the scene) at the current default `cfl_safety`.",
        "",
        "E: `stable_dt / cfl_safety`, the element estimate min l/c combined with the contact "
        "bound; E elastic: min l/c alone; 2/omega_max by Arnoldi iteration on forward "
        "differences of the solver's forces (elastic + pressure + contact); rho = "
        "(2/omega_max) / E, so stability needs cfl_safety < rho. Growth: a perturbation "
        f"along the top mode ({args.probe:g} m at its largest node) after {args.steps} "
        "undamped steps at 0.95 and 1.05 of 2/omega_max, over its start (reference: order "
        "one below the limit; above it |lambda|^n, lambda + 1/lambda = 2 - (omega dt)^2, "
        f"1.37^{args.steps} = {1.37 ** args.steps:.2g} at omega dt = 2.1, unless the mode "
        "is a contact pair's, whose stiffness vanishes once the pair opens).",
        "",
        "| mesh | state | E [us] | E elastic [us] | 2/omega_max [us] | rho | "
        "cfl_safety | dt / limit | growth at 0.95 | growth at 1.05 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(f"| {r['mesh']} | {r['state']} | {r['estimate_us']:.3f} | "
                     f"{r['elastic_us']:.3f} | {r['limit_us']:.3f} | {r['rho']:.3f} | "
                     f"{r['safety']:g} | {r['at_safety']:.3f} | {r['below']:.3g} | "
                     f"{r['above']:.3g} |")
    study = [r for r in rows if "before a blow-up" not in r["state"]]
    worst = max(study, key=lambda r: r["at_safety"])
    lines += ["", f"Largest dt / limit at the default safety in the runs' states: "
              f"{worst['at_safety']:.3f} ({worst['mesh']}, {worst['state']}; rho "
              f"{worst['rho']:.3f})."]
    for r in rows:
        if r not in study:
            lines.append(f"Failed run ({r['mesh']}, {r['state']}): dt / limit "
                         f"{r['at_safety']:.3f} at the default safety (rho {r['rho']:.3f}).")
    if compared:
        lines += ["", f"The same cases at two safeties ({args.compare[0]} against "
                  f"{args.compare[1]}; a run's scene without the key ran at the default, "
                  "0.75): steps, and the largest distance between the two tip trajectories "
                  "over all frames against the peak tip displacement.", "",
                  "| case | cfl_safety | steps | peak tip [mm] | largest difference [mm] | "
                  "relative |", "|---|---|---|---|---|---|"]
        for c in compared:
            s = " / ".join("0.75" if v is None else f"{v:g}" for v in c["safety"])
            lines.append(f"| {c['case']} | {s} | {c['steps'][0]:,} / {c['steps'][1]:,} | "
                         f"{c['peak_mm']:.3f} | {c['diff_mm']:.4f} | "
                         f"{c['diff_mm'] / c['peak_mm']:.1e} |")
    if args.note:
        lines += ["", args.note]
    validation_md.write_section(SECTION, "\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
