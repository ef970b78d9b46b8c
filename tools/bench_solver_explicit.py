"""Throughput of the explicit solver: tet-steps per second of SolverExplicit.step.
Default PneuNet mesh at 10 kPa, both volumetric options, one device (CPU runs on one core).

Usage: python tools/bench_solver_explicit.py [--device cpu] [--steps 300] [--max-size-mm 3]
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from warpfinger.mesher import build_mesh
from warpfinger.model import build_model
from warpfinger.scene import load_scene
from warpfinger.solver_explicit import SolverExplicit


def bench(volumetric: str, device: str, steps: int, max_size_mm: float | None) -> None:
    overrides = [f'solver.volumetric="{volumetric}"']
    if max_size_mm is not None:
        overrides.append(f"mesh.max_size_mm={max_size_mm}")
    scene = load_scene("pneunet", overrides)
    model = build_model(scene, build_mesh(scene), device=device)
    solver = SolverExplicit(model, scene.solver)
    a, b, control = model.state(), model.state(), model.control()
    control.set_pressure(10e3)
    dt = solver.stable_dt(a)
    for _ in range(20):  # warm up: compile, record launches
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(device)
    start = time.perf_counter()
    for n in range(steps):
        if n % solver.dt_refresh_steps == 0:  # as SolverExplicit.advance does
            dt = solver.stable_dt(a)
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(device)
    elapsed = time.perf_counter() - start
    solver.check(a, steps, steps * dt)
    rate = model.tet_count * steps / elapsed
    print(f"{volumetric:8s} {model.tet_count:7d} tets  {elapsed / steps * 1e3:7.3f} ms/step  "
          f"{rate / 1e6:6.2f} M tet-steps/s  (dt = {dt:.3g} s, device {device})")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--max-size-mm", type=float, default=None,
                   help="mesh size (default: the scene's)")
    args = p.parse_args()
    wp.config.quiet = True
    for volumetric in ("nodal", "element"):
        bench(volumetric, args.device, args.steps, args.max_size_mm)


if __name__ == "__main__":
    main()
