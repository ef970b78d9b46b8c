"""The explicit solver on quadratic tets: compile time, force-pass cost, stable step against
the true limit (P2 and P1 on the same corner grid).

    python tools/bench_p2_explicit.py [--skip-finger-limit]

Prints: the compile time of ``warpfinger.kernels.fem_p2`` (a fresh kernel cache directory,
so a real compile); the force pass, step and step refresh on the 6 mm finger (best of 3 x
300 calls, one process); the host eigenvalue calibration of the P2 estimate; and, on the
5 mm / 2-layer cantilever (no gravity) and the 6 mm finger, the estimate (``element_dt``,
before ``cfl_safety``) against 2 / omega_max at rest (Lanczos on forward differences of the
device forces, ``scipy.sparse.linalg.eigsh``), plus undamped runs from a 1e-7 m random
perturbation at multiples of the estimate: the largest displacement after 2000 steps.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time

import numpy as np


def best_ms(fn, n=300, repeats=3):
    fn()
    best = math.inf
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t) / n)
    return best * 1e3


def omega_max(model, solver):
    """omega_max [rad/s] of M^-1 K at rest from forward differences of the device forces."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    X = model.rest_positions_np
    free = (model.fixed_mask_np == 0)[:, None]
    s = 1.0 / np.sqrt(model.node_mass_np)[:, None]
    state = model.state()
    h = 1e-6  # [m] largest node displacement of a probe: strain ~1e-3, linear to ~1e-6

    def mv(v):
        u = s * (v.reshape(X.shape) * free)
        n = np.max(np.abs(u))
        if n == 0.0:
            return np.zeros(X.size)
        fs = []
        for sign in (1.0, -1.0):
            state.set_positions(X + sign * h * u / n)
            fs.append(solver.compute_forces(state).numpy().astype(np.float64))
        Ku = -(fs[0] - fs[1]) / (2 * h) * n
        return (s * Ku * free).ravel()

    op = LinearOperator((X.size, X.size), matvec=mv, dtype=np.float64)
    lam = eigsh(op, k=1, which="LA", tol=1e-6, ncv=40)[0][0]
    return math.sqrt(lam)


def growth(model, solver, dt, steps=2000, seed=0):
    a, b, control = model.state(), model.state(), model.control()
    rng = np.random.default_rng(seed)
    X = model.rest_positions_np
    a.set_positions(X + 1e-7 * rng.standard_normal(X.shape))
    for _ in range(steps):
        solver.step(a, b, control, dt, damping=0.0)
        a, b = b, a
    d = np.max(np.abs(a.positions() - X))
    return d if math.isfinite(d) else math.inf


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--skip-finger-limit", action="store_true",
                    help="skip the finger's 2 / omega_max (about a minute)")
    args = ap.parse_args(argv)
    cache = tempfile.mkdtemp(prefix="warp_cache_")
    import warp as wp

    wp.config.kernel_cache_dir = cache
    wp.config.quiet = True
    wp.init()
    from warpfinger.kernels import fem, fem_p2

    from warpfinger.fem.model import build_model
    from warpfinger.fem.solvers.explicit import SolverExplicit, p2_element_dt
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    t = time.perf_counter()
    wp.load_module(fem_p2, device="cpu")
    print(f"compile fem_p2 (fresh cache): {time.perf_counter() - t:.2f} s")
    wp.load_module(fem, device="cpu")

    finger = ["mesh.max_size_mm=6", "mesh.min_layers=1"]
    beam = ["mesh.max_size_mm=5", "mesh.min_layers=2",
            "gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"]
    for order in (1, 2):
        scene = load_scene("pneunet", finger + [f"mesh.order={order}"])
        model = build_model(scene, build_mesh(scene))
        solver = SolverExplicit(model, scene.solver)
        a, b, c = model.state(), model.state(), model.control()
        c.set_pressure(2000.0)
        f = solver.forces
        t_force = best_ms(lambda: (f.zero_scratch(a), f.launches(a, c)))  # noqa: B023
        t_step = best_ms(lambda: solver.step(a, b, c, 1e-9))  # noqa: B023
        t_dt = best_ms(lambda: solver.refresh_dt(a), 100)  # noqa: B023
        print(f"finger 6 mm P{order}: {model.tet_count} tets, {model.node_count} nodes: force "
              f"pass {t_force:.3f} ms, step {t_step:.3f} ms, refresh_dt {t_dt:.3f} ms")
        if order == 2:
            t = time.perf_counter()
            p2_element_dt(model, model.bulk)
            print(f"  host eigenvalue calibration (E x 30 x 30): "
                  f"{(time.perf_counter() - t) * 1e3:.0f} ms")

    cases = [("cantilever 5 mm / 2 layers", "cantilever", beam, True)]
    if not args.skip_finger_limit:
        cases.append(("finger 6 mm / 1 layer", "pneunet", finger, False))
    for label, name, over, runs in cases:
        for order in (1, 2):
            scene = load_scene(name, over + [f"mesh.order={order}"])
            model = build_model(scene, build_mesh(scene))
            solver = SolverExplicit(model, scene.solver)
            est = solver.element_dt(model.state(), model.bulk)
            limit = 2.0 / omega_max(model, solver)
            print(f"{label} P{order} ({model.tet_count} tets, {model.node_count} nodes): "
                  f"estimate {est * 1e6:.3f} us, 2/omega_max {limit * 1e6:.3f} us, ratio "
                  f"{limit / est:.3f}; default step {solver.stable_dt(model.state()) * 1e6:.3f}"
                  f" us = {solver.stable_dt(model.state()) / limit:.3f} of the limit")
            if runs:
                for k in (0.9, 1.0, 1.1, 1.3, 0.98 * limit / est, 1.02 * limit / est):
                    print(f"    dt = {k:.3f} x estimate ({k * est / limit:.3f} x limit): max "
                          f"|u| after 2000 undamped steps {growth(model, solver, k * est):.3g} m")
    sys.stdout.flush()


if __name__ == "__main__":
    main()
