"""Which elements set the explicit solver's time step, and what selective mass scaling
would cost to lift it.

The step estimate is min_e dt_e (``SolverExplicit.stable_dt``: mostly the smallest altitude
l_e of tet e over its dilatational wave speed c_e = sqrt((K + 4/3 mu_eff) / rho) with the
Yeoh tangent shear modulus at its current I1b, plus the rank-one W'' part of the tangent,
``kernels.fem.stable_dt_kernel``). At states of a run (the settled finger, each case's
peak-pressure frame) this tool computes every element's dt_e (NumPy, the same formula;
its minimum is checked against the solver's own estimate) and reports

- how much of the body lies close to the limit: the tets and the mass whose dt_e is
  below a target step T;
- the mass selective scaling would add to run at T: an element's density scaled by
  (T / dt_e)^2 where that exceeds 1 raises its dt_e to T, so the added mass is
  sum_e m_e ((T / dt_e)^2 - 1) over those elements (the rule of explicit codes' "mass
  scaling to a target step"; lumped masses only gain from their neighbours' share, so
  this is what the estimate needs, not more);
- the elements' place and shape: the share of the limiting mass in the bottom layer
  (rest centroid below the bottom layer's top face) and how thin they have become
  (l_e now over l_e at rest).

Usage: python tools/validate_step_limiters.py --run RUN_DIR [RUN_DIR ...] [--targets-us 4 8 17.2]
Writes the section "Explicit solver: which elements set the step".
"""

from __future__ import annotations

import argparse
import platform
import sys
import tomllib

import numpy as np

import validation_md

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.run.runs import load_run
from warpfinger.scene import scene_from_dict
from warpfinger.fem.solvers.explicit import SolverExplicit

SECTION = "Explicit solver: which elements set the step"


def element_steps(model, x: np.ndarray, dm_inv: np.ndarray):
    """(dt_e [s], l_e [m]) of every tet at positions x [m]: the formula of
    ``kernels.fem.stable_dt_kernel``, dt_e^-2 = (c_e / l_e)^2 + W'' |dI1b/dF|^2 / (rho h_e^2)."""
    tets = model.mesh.tets
    e = [x[tets[:, i]] - x[tets[:, 0]] for i in (1, 2, 3)]
    v6 = np.linalg.det(np.stack(e, axis=-1))
    faces = (np.cross(e[0], e[1]), np.cross(e[1], e[2]), np.cross(e[2], e[0]),
             np.cross(e[1] - e[0], e[2] - e[0]))
    area2 = np.max([np.linalg.norm(f, axis=1) for f in faces], axis=0)
    F = np.stack(e, axis=-1) @ dm_inv
    J = np.linalg.det(F)
    a = np.einsum("eij,eij->e", F, F) * np.cbrt(J) ** -2 - 3.0
    mu = 2.0 * (model.c10 + 2.0 * model.c20 * a + 3.0 * model.c30 * a * a)
    c = np.sqrt((model.bulk + 4.0 / 3.0 * mu) / model.density)
    height = np.where(v6 > 0, v6 / np.maximum(area2, 1e-300), np.inf)
    w2 = np.maximum(2.0 * model.c20 + 6.0 * model.c30 * a, 0.0)
    Jm = np.cbrt(np.maximum(J, 1e-6)) ** -2
    g = Jm[:, None, None] * (2.0 * F - (2.0 / 3.0) * np.einsum("eij,eij->e", F, F)[:, None, None]
                             * np.transpose(np.linalg.inv(F), (0, 2, 1)))
    rows = np.concatenate([dm_inv, -dm_inv.sum(axis=1, keepdims=True)], axis=1)
    grad2 = np.max(np.einsum("eaj,eaj->ea", rows, rows), axis=1)
    rate2 = (c / height) ** 2 + w2 * np.einsum("eij,eij->e", g, g) * grad2 / model.density
    return np.where(v6 > 0, 1.0 / np.sqrt(rate2), np.inf), height


def setup(case):
    scene = scene_from_dict(tomllib.loads(str(case["scene_toml"])), name=case.name)
    mesh = build_mesh(scene)
    if len(mesh.points) != case["node_points_m"].shape[1]:
        sys.exit("validate_step_limiters: the run's scene meshes to "
                 f"{len(mesh.points)} nodes, its frames have {case['node_points_m'].shape[1]}")
    model = build_model(scene, mesh)
    return scene, model, SolverExplicit(model, scene.solver)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", nargs="+", required=True,
                    help="run directories with the cases' .npz files")
    ap.add_argument("--targets-us", type=float, nargs="+", default=[4.0, 8.0, 17.2],
                    help="target steps T [us] of the mass-scaling columns")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    targets = [t * 1e-6 for t in args.targets_us]
    rows, meshes = [], []
    for run in args.run:
        cases = load_run(run)
        if not cases:
            sys.exit(f"validate_step_limiters: no case in {run}")
        meshes.append(run_rows(run, cases, targets, rows))
    if not args.no_md:
        write_md(args, meshes, rows, targets)
    return 0


def run_rows(run, cases, targets, rows) -> str:
    """Append the rows of one run's states; return its mesh's label."""
    scene, model, solver = setup(cases[0])
    label = (f"{scene.mesh.max_size * 1e3:g} mm / {scene.mesh.min_layers} layers, "
             f"{model.tet_count:,} tets")
    rest = np.asarray(cases[0]["rest_points_m"], np.float64)
    tets = model.mesh.tets
    dm = np.stack([rest[tets[:, i]] - rest[tets[:, 0]] for i in (1, 2, 3)], axis=-1)
    dm_inv = np.linalg.inv(dm)
    mass = model.density * np.abs(np.linalg.det(dm)) / 6.0
    total = mass.sum()
    _, height0 = element_steps(model, rest, dm_inv)
    bottom = getattr(scene.geometry, "bottom", None)
    in_bottom = (rest[tets].mean(axis=1)[:, 2] < bottom) if bottom else np.zeros(len(tets), bool)
    state = model.state()
    states = [("settled (0 kPa)", cases[0], 0)]
    for case in cases:
        p = np.asarray(case["pressure_pa"], np.float64).max(axis=1)
        k = int(np.argmax(p))
        states.append((f"{case.name}, t = {case.time[k]:.2f} s ({p[k] / 1e3:.1f} kPa)", case, k))
    for name, case, k in states:
        x = case["node_points_m"][k].astype(np.float64)
        dt, height = element_steps(model, x, dm_inv)
        state.set_positions(x)
        solver_dt = solver.stable_dt(state) / solver.cfl_safety
        near = dt < 2.0 * dt.min()
        row = {"mesh": label, "state": name, "min_us": dt.min() * 1e6,
               "solver_us": solver_dt * 1e6, "near_mass": mass[near].sum() / total,
               "near_bottom": mass[near & in_bottom].sum() / max(mass[near].sum(), 1e-300),
               "near_thin": float(np.median(height[near] / height0[near])), "cols": []}
        for T in targets:
            below = dt < T
            added = (mass[below] * ((T / dt[below]) ** 2 - 1.0)).sum()
            row["cols"].append((below.sum(), mass[below].sum() / total, added / total))
        rows.append(row)
        print(f"{label}, {name}: min dt_e {row['min_us']:.3f} us (solver "
              f"{row['solver_us']:.3f}); within 2x of it {row['near_mass']:.1%} of the mass, "
              + "; ".join(f"T {t * 1e6:g} us: {n} tets, {m:.1%} of the mass, adds {a:.1%}"
                          for t, (n, m, a) in zip(targets, row["cols"])), flush=True)
    return f"{label} ({run})"


def write_md(args, meshes, rows, targets) -> None:
    cmd = "python tools/validate_step_limiters.py --run " + " ".join(args.run) + (
        " --targets-us " + " ".join(f"{t:g}" for t in args.targets_us))
    head = "".join(f" below {t * 1e6:g} us: tets / mass / mass added |" for t in targets)
    lines = [
        f"Command: `{cmd}` ({platform.machine()}, {platform.system()}). Runs: "
        + "; ".join(meshes) + ". States: frames of the runs (nodes as written); "
        "dt_e of every element (the stable-step estimate before the safety "
        "factor; its minimum equals the solver's `stable_dt / cfl_safety` without contact, "
        "the column 'solver').",
        "",
        "Near the limit: elements with dt_e below twice the minimum, their share of the "
        "mass, how much of that lies in the bottom layer, and their median altitude now over "
        "at rest. Mass added: selective mass scaling to a step T, sum_e m_e ((T / dt_e)^2 - 1) "
        "over the elements below T, as a share of the finger's mass.",
        "",
        "| mesh | state | min dt_e [us] | solver [us] | near the limit: mass | of it in the bottom "
        "layer | thinning l / l0 |" + head,
        "|---|---|---|---|---|---|---|" + "---|" * len(targets),
    ]
    for r in rows:
        cols = "".join(f" {n:,} / {m:.1%} / {a:.1%} |" for n, m, a in r["cols"])
        lines.append(f"| {r['mesh']} | {r['state']} | {r['min_us']:.3f} | {r['solver_us']:.3f} | "
                     f"{r['near_mass']:.1%} | {r['near_bottom']:.1%} | {r['near_thin']:.2f} |"
                     + cols)
    validation_md.write_section(SECTION, "\n".join(lines))


if __name__ == "__main__":
    sys.exit(main())
