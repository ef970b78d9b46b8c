"""simulate's cases in this process against a Dask LocalCluster, side by side in one run.

Measures what a user waits for: the wall time of ``simulate`` over the same cases with
``jobs=1`` (this process, no Dask) and ``jobs=2`` (a LocalCluster of two single-threaded
worker processes: start, scatter of the settled state, the cases, shutdown), and the
cluster's own cost alone (start, version check and close of an idle cluster; one trivial
task's round trip). The case files of the two runs are compared bit for bit.

    python tools/bench_executor.py [--max-size-mm 8] [--cases 4] [--duration-s 0.1]

Writes the BENCHMARKS.md section "simulate on Dask (tools/bench_executor.py)".
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

import validation_md

SECTION = "simulate on Dask (tools/bench_executor.py)"


def _noop(x):
    return x


def cluster_cost(repeats: int) -> dict:
    """Median wall [s] of starting + checking + closing a 2-worker LocalCluster, and of one
    trivial task's round trip on it."""
    from warpfinger.run.cluster import connect

    starts, trips = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        with connect(2) as client:
            t1 = time.perf_counter()
            client.submit(_noop, 1, pure=False).result()
            for _ in range(20):
                t = time.perf_counter()
                client.submit(_noop, 1, pure=False).result()
                trips.append(time.perf_counter() - t)
            t2 = time.perf_counter()
        starts.append(time.perf_counter() - t2 + (t1 - t0))
    return {"start_close_s": statistics.median(starts), "round_trip_s": statistics.median(trips)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--max-size-mm", type=float, default=8.0)
    ap.add_argument("--cases", type=int, default=4, help="pressure levels (cases) to run")
    ap.add_argument("--duration-s", type=float, default=0.1)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)

    from warpfinger.run.cases import plan_cases
    from warpfinger.run.runs import load_run
    from warpfinger.run.simulate import simulate
    from warpfinger.scene import load_scene
    from warpfinger.warp_runtime import init_warp

    init_warp()
    levels = [float(v) for v in np.linspace(2.0, 8.0, args.cases)]
    scene = load_scene("pneunet", [f"mesh.max_size_mm={args.max_size_mm}",
                                   f"pressure.levels_kpa={levels!r}"])
    cases = plan_cases(scene)
    walls = {}
    with tempfile.TemporaryDirectory() as tmp:
        for jobs in (1, 2):
            t0 = time.perf_counter()
            simulate(scene, cases, Path(tmp) / f"j{jobs}", duration=args.duration_s,
                     stream=None, jobs=jobs)
            walls[jobs] = time.perf_counter() - t0
        one, two = load_run(Path(tmp) / "j1"), load_run(Path(tmp) / "j2")
        same = all(np.array_equal(a[k], b[k]) for a, b in zip(one, two) for k in a.arrays)
    cost = cluster_cost(args.repeats)
    machine = (f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()}; load "
               f"average at the end {os.getloadavg()[0]:.2f}")
    body = "\n".join([
        f"Command: `python tools/bench_executor.py --max-size-mm {args.max_size_mm:g} --cases "
        f"{args.cases} --duration-s {args.duration_s:g}` ({machine}). Default finger on the "
        f"{args.max_size_mm:g} mm grid, {args.cases} pressure levels ({levels[0]:g} to "
        f"{levels[-1]:g} kPa), {args.duration_s:g} s of each case after the settle, explicit "
        "solver. 'jobs 1' runs the cases in this process; 'jobs 2' on a LocalCluster of two "
        "single-threaded worker processes (start, scatter of the settled state, the cases, "
        "close). Both include the mesh, model and settle.", "",
        "| run | wall [s] |", "|---|---|",
        f"| simulate, jobs 1 (this process) | {walls[1]:.1f} |",
        f"| simulate, jobs 2 (LocalCluster) | {walls[2]:.1f} |",
        f"| LocalCluster of 2: start, version check, close (median of {args.repeats}) | "
        f"{cost['start_close_s']:.2f} |",
        f"| one trivial task's round trip (median of {20 * args.repeats}) | "
        f"{1e3 * cost['round_trip_s']:.1f} ms |", "",
        f"Case files of the two runs bit for bit equal: {'yes' if same else 'NO'}. Speed-up "
        f"{walls[1] / walls[2]:.2f}x with two workers on this machine.", ""])
    validation_md.write_section(SECTION, "\n" + body, file="BENCHMARKS.md")
    print(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
