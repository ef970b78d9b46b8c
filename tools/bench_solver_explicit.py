"""Throughput of the explicit solver: tet-steps per second of SolverExplicit.step.
Default PneuNet mesh at 10 kPa, the edge-smoothed and the element deviatoric strain (nodal
volume) and the element volume option, interleaved, median of ``--repeats`` runs; one
device (a CPU launch runs on one core).

With ``--kernels``: the cost of each launch of one step (the default scheme at 2 kPa),
each recorded launch replayed ``--steps`` times.

Usage: python tools/bench_solver_explicit.py [--device cpu] [--steps 300] [--repeats 3]
       [--max-size-mm 3] [--kernels]
"""

from __future__ import annotations

import argparse
import time

import warp as wp

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.stepping import Stepper


def warmed_up(overrides, device: str, max_size_mm: float | None, pressure: float):
    """The default finger's solver at ``pressure`` [Pa] after 20 steps (compiled, launches
    recorded): (model, solver, state, other state, control, dt)."""
    if max_size_mm is not None:
        overrides = [*overrides, f"mesh.max_size_mm={max_size_mm}"]
    scene = load_scene("pneunet", overrides)
    model = build_model(scene, build_mesh(scene), device=device)
    solver = SolverExplicit(model, scene.solver)
    a, b, control = model.state(), model.state(), model.control()
    control.set_pressure(pressure)
    dt = solver.stable_dt(a)
    for _ in range(20):
        solver.step(a, b, control, dt)
        a, b = b, a
    wp.synchronize_device(device)
    return model, solver, a, b, control, dt


def bench(volumetric: str, deviatoric: str, device: str, steps: int,
          max_size_mm: float | None) -> dict:
    model, solver, a, b, control, dt = warmed_up(
        [f'solver.volumetric="{volumetric}"', f'solver.deviatoric="{deviatoric}"'],
        device, max_size_mm, 10e3)
    # One frame of ``steps`` estimated steps through the stepping loop of ``simulate``: the
    # estimate refreshed within it, the rest re-planned where it falls (a sudden load).
    stepper = Stepper(solver, control)
    start = time.perf_counter()
    a, b = stepper.frame(a, b, steps * dt)
    wp.synchronize_device(device)
    elapsed = time.perf_counter() - start
    n = stepper.step
    return {"tets": model.tet_count, "ms": elapsed / n * 1e3,
            "rate": model.tet_count * n / elapsed, "dt": stepper.dt_min}


def kernels(device: str, steps: int, max_size_mm: float | None) -> None:
    """Print the time of each launch of one step [ms], replayed ``steps`` times."""
    model, solver, a, b, control, dt = warmed_up([], device, max_size_mm, 2e3)

    def timed(run) -> float:
        wp.synchronize_device(device)
        start = time.perf_counter()
        for _ in range(steps):
            run()
        wp.synchronize_device(device)
        return (time.perf_counter() - start) / steps * 1e3

    def step():
        nonlocal a, b
        solver.step(a, b, control, dt)
        a, b = b, a

    total = timed(step)
    forces, integrate = solver._step_launches(a, b, control)
    print(f"| launch | ms per step ({model.tet_count:,} tets, {model.node_count:,} nodes) |")
    print("|---|---|")
    for cmd in forces:
        print(f"| {cmd.kernel.key} | {timed(cmd.launch):.3f} |")
    print(f"| {integrate.kernel.key} | {timed(integrate.launch):.3f} |")
    print(f"| whole step (`SolverExplicit.step`) | {total:.3f} |")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--max-size-mm", type=float, default=None,
                   help="mesh size (default: the scene's)")
    p.add_argument("--kernels", action="store_true", help="time each launch of one step")
    args = p.parse_args()
    from warpfinger.warp_runtime import init_warp

    init_warp()
    if args.kernels:
        kernels(args.device, args.steps, args.max_size_mm)
        return
    combos = [("nodal", "edge"), ("nodal", "element"), ("element", "edge")]
    runs = {c: [] for c in combos}
    for _ in range(args.repeats):
        for c in combos:
            runs[c].append(bench(*c, args.device, args.steps, args.max_size_mm))
    print("| volumetric | deviatoric | tets | ms per step (median) | M tet-steps/s | dt [us] |")
    print("|---|---|---|---|---|---|")
    for (vol, dev), rs in runs.items():
        ms = sorted(r["ms"] for r in rs)[len(rs) // 2]
        print(f"| {vol} | {dev} | {rs[0]['tets']:,} | {ms:.3f} | "
              f"{rs[0]['tets'] / ms / 1e3:.2f} | {rs[-1]['dt'] * 1e6:.3g} |")


if __name__ == "__main__":
    main()
