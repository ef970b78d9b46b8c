"""Times one Newton tangent assembly (SolverStatic.tangent_parts) on a finger mesh:
the analytic Hessians of the energy terms against the complex-step assembly.

With ``--solve``: the settle and one pressure level solved with each tangent instead
(contact as the scene sets it), their assembly seconds and how far the results differ.
"""

import argparse
import time

import numpy as np

from warpfinger.fem.contact import ContactPenalty
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--set", action="append", default=[], help="scene override, as the CLI's")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per method (best kept)")
    ap.add_argument("--pressure-kpa", type=float, default=4.0)
    ap.add_argument("--solve", action="store_true", help="time whole solves instead")
    args = ap.parse_args()
    from warpfinger.warp_runtime import init_warp

    init_warp()
    scene = load_scene("pneunet", args.set)
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    if args.solve:
        return solves(scene, mesh, model, args.pressure_kpa * 1e3)
    solver = SolverStatic(model, scene.solver)
    x = mesh.points + 1e-5 * np.random.default_rng(0).standard_normal(mesh.points.shape)
    p = args.pressure_kpa * 1e3
    print(f"{model.node_count} nodes, {model.tet_count} tets, "
          f"volumetric {solver.volumetric}, deviatoric {solver.deviatoric}, p = {p:g} Pa")
    for name, fn in (("analytic", solver.tangent_parts),
                     ("complex step", solver.complex_step_tangent_parts)):
        fn(x, p)  # first call: kernel load, scatter maps
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            fn(x, p)
            times.append(time.perf_counter() - t0)
        print(f"{name:>13}: best {min(times):.3f} s, median {np.median(times):.3f} s")


def solves(scene, mesh, model, pressure):
    """Settle, then ``pressure`` [Pa] from it, with each tangent; prints the walls."""
    final = {}
    for name in ("analytic", "complex step"):
        solver = SolverStatic(model, scene.solver,
                              contact=ContactPenalty.from_config(model, scene.contact))
        if name == "complex step":
            solver.tangent_parts = solver.complex_step_tangent_parts
        state, rest = model.state(), model.control()
        loaded = model.control()
        loaded.set_pressure(pressure)
        for label, control, previous in (("settle", rest, None),
                                          (f"{pressure:g} Pa", loaded, rest)):
            r = solver.solve(state, control, tol=1e-8, previous=previous)
            walls = ", ".join(f"{k} {v:.1f} s" for k, v in r.wall_s.items())
            print(f"{name:>13} {label}: {r.iterations} its, {walls}")
        final[name] = state.positions()
    diff = np.abs(final["analytic"] - final["complex step"]).max()
    print(f"max |x_analytic - x_complex| = {diff:.3g} m")


if __name__ == "__main__":
    main()
