"""Times one Newton tangent assembly (SolverStatic.tangent_parts) on a finger mesh:
the analytic Hessians of the energy terms against the complex-step assembly."""

import argparse
import time

import numpy as np
import warp as wp

from warpfinger.fem.model import build_model
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--set", action="append", default=[], help="scene override, as the CLI's")
    ap.add_argument("--repeat", type=int, default=3, help="timed calls per method (best kept)")
    ap.add_argument("--pressure-kpa", type=float, default=4.0)
    args = ap.parse_args()
    wp.config.quiet = True
    wp.init()
    scene = load_scene("pneunet", args.set)
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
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


if __name__ == "__main__":
    main()
