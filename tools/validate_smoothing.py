"""Large-strain behaviour of the edge-smoothed deviatoric strain against the plain element.

The coarse finger (6 mm grid, one element through the walls, contact on) is ramped
transiently to ``--to-kpa`` over ``--to-kpa / 100`` s (the ramp of tests/test_contact.py)
with each scheme; at each checkpoint the smallest element volume ratio J_e, the number of
elements below J = 0.3 and the stable step are recorded. The material is nearly
incompressible (nu = 0.49), so an element at J = 0.3 is a collapsed element, not physics.
Written to VALIDATION.md ("Edge-smoothed strain at large strain").

    python tools/validate_smoothing.py                       # 8 .. 12.5 kPa
"""

from __future__ import annotations

import argparse
import platform
import sys
import time

import numpy as np

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit
from validation_md import write_section


def ramp(deviatoric: str, checkpoints_kpa, to_kpa: float) -> dict:
    scene = load_scene("pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1",
                                   f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    solver = SolverExplicit(model, scene.solver, contact=contact)
    a, b, control = model.state(), model.state(), model.control()
    duration = to_kpa / 100.0

    def load(t, ctl):
        ctl.set_pressure(to_kpa * 1e3 * min(1.0, t / duration))

    X, tets = model.rest_positions_np, mesh.tets
    v0 = np.linalg.det(np.swapaxes(X[tets[:, 1:]] - X[tets[:, :1]], 1, 2))
    t, steps, rows, start = 0.0, 0, [], time.perf_counter()
    for p in checkpoints_kpa:
        a, b, t, steps = solver.advance(a, b, control, p / 100.0 - t, time=t, step=steps,
                                        on_step=load)
        x = a.positions()
        J = np.linalg.det(np.swapaxes(x[tets[:, 1:]] - x[tets[:, :1]], 1, 2)) / v0
        rows.append({"p_kpa": p, "steps": steps, "min_j": float(J.min()),
                     "collapsed": int(np.count_nonzero(J < 0.3)),
                     "dt_us": solver.stable_dt(a) * 1e6,
                     "wall_s": time.perf_counter() - start})
        print(f"  {deviatoric}: {p:5.1f} kPa  min J {J.min():.3f}  dt {rows[-1]['dt_us']:.3g} us",
              file=sys.stderr)
    return {"deviatoric": deviatoric, "tets": model.tet_count, "rows": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoints-kpa", type=float, nargs="+",
                    default=[8.0, 10.0, 11.0, 12.0, 12.5])
    ap.add_argument("--to-kpa", type=float, default=16.0)
    args = ap.parse_args(argv)
    command = ("python tools/validate_smoothing.py " + " ".join(sys.argv[1:])).strip()
    machine = f"{platform.processor() or platform.machine()}, {platform.system()}, one core"
    runs = [ramp(d, args.checkpoints_kpa, args.to_kpa) for d in ("element", "edge")]
    lines = [f"Command: `{command}` ({machine}). Finger, 6 mm grid, 1 element through the "
             f"walls ({runs[0]['tets']:,} tets), contact on, transient ramp to "
             f"{args.to_kpa:g} kPa over {args.to_kpa / 100:g} s from rest, default damping; "
             "nodal volume term in both. min J: smallest element volume ratio; J < 0.3: "
             "elements below it (nu = 0.49: collapsed elements); dt: stable step.", "",
             "| p [kPa] | " + " | ".join(f"{r['deviatoric']}: min J | J < 0.3 | dt [us]"
                                         for r in runs) + " |",
             "|---|" + "---|---|---|" * len(runs)]
    for i, p in enumerate(args.checkpoints_kpa):
        cells = []
        for r in runs:
            row = r["rows"][i]
            cells += [f"{row['min_j']:.3f}", f"{row['collapsed']}", f"{row['dt_us']:.3g}"]
        lines.append(f"| {p:g} | " + " | ".join(cells) + " |")
    lines += ["", "Wall time: " + ", ".join(f"{r['deviatoric']} {r['rows'][-1]['wall_s']:.0f} s"
                                            for r in runs) + "."]
    write_section("Edge-smoothed strain at large strain", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
