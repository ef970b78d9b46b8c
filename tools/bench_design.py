"""Times `warpfinger design` on Dask: the scheduler's cost per task (no-op tasks, and a
design-sized result), and design throughput with 0 (in process), 1 and 2 workers.

    python tools/bench_design.py [--designs 4] [--noop 400] [--payload-mb 16]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

# The tiny schedules of tests/test_design.py: coarse mesh, 0.025 s levels, 0.03 s schedule
# up to 10 kPa.
TINY = ["--set", "mesh.min_layers=1", "--max-size-mm", "8",
        "--set", "pressure.levels_kpa=[4.0, 10.0]", "--set", "pressure.ramp_s=0.01",
        "--set", "pressure.hold_s=0.005", "--set", "pressure.release_s=0.01",
        "--set", "pressure.random.duration_s=0.03", "--set", "pressure.random.step_min_s=0.01",
        "--set", "pressure.random.step_max_s=0.015", "--set", "pressure.random.ramp_s=0.005",
        "--set", "pressure.random.level_max_kpa=10.0", "--set", "output.frame_rate_hz=400",
        "--max-sensors", "2", "--no-dashboard",
        "--no-figures", "--quiet"]


def noop(i):
    return i


def payload(i, size):
    return bytes(size)


def scheduler_overhead(workers: int, count: int, payload_mb: float) -> dict:
    """Per-task cost of the scheduler on a LocalCluster like the one `design` starts."""
    import dask
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=40)
    client = Client(cluster)
    client.run(noop, 0)
    start = time.perf_counter() - t0
    try:
        t0 = time.perf_counter()
        for i in range(20):   # one at a time: the round trip
            client.submit(noop, i, pure=False).result()
        latency = (time.perf_counter() - t0) / 20
        t0 = time.perf_counter()
        client.gather(client.map(noop, range(count), pure=False))
        per_task = (time.perf_counter() - t0) / count
        size = int(payload_mb * 2**20)
        t0 = time.perf_counter()
        for i in range(5):
            client.submit(payload, i, size, pure=False).result()
        transfer = (time.perf_counter() - t0) / 5
    finally:
        client.close()
        cluster.close()
    return {"workers": workers, "cluster_start_s": start, "round_trip_ms": latency * 1e3,
            "per_task_ms": per_task * 1e3, "payload_mb": payload_mb,
            "payload_round_trip_ms": transfer * 1e3}


def study(workers: int, designs: int, out: Path) -> dict:
    """Wall time of one `design` command over ``designs`` designs (cluster start included)."""
    from warpfinger.cli import main

    walls = ",".join(f"{2 + 0.125 * i:g}" for i in range(designs))
    t0 = time.perf_counter()
    rc = main(["design", "pneunet", "--vary", f"geometry.wall_mm={walls}", *TINY,
               "--out", str(out), "--workers", str(workers)])
    wall = time.perf_counter() - t0
    if rc != 0:
        raise SystemExit(f"design with --workers {workers} exited {rc}")
    records = [json.loads(p.read_text()) for p in sorted(out.glob("designs/*/design.json"))]
    task = sum(r["wall_s"] for r in records)
    size = sum(f.stat().st_size for f in out.glob("designs/*/*/*") if f.is_file())
    return {"workers": workers, "designs": designs, "wall_s": wall,
            "designs_per_min": 60 * designs / wall, "task_s_mean": task / designs,
            "result_mb_per_design": size / designs / 2**20}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--designs", type=int, default=4)
    ap.add_argument("--noop", type=int, default=400)
    ap.add_argument("--payload-mb", type=float, default=16.0)
    args = ap.parse_args()
    print(f"# {platform.machine()}, {platform.system()}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}, Python {platform.python_version()}", file=sys.stderr)
    rows = [scheduler_overhead(w, args.noop, args.payload_mb) for w in (1, 2)]
    print("| workers | cluster start [s] | round trip, one task [ms] | per task, "
          f"{args.noop} no-ops [ms] | round trip, {args.payload_mb:g} MB result [ms] |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['workers']} | {r['cluster_start_s']:.1f} | {r['round_trip_ms']:.1f} | "
              f"{r['per_task_ms']:.2f} | {r['payload_round_trip_ms']:.0f} |")
    print()
    with tempfile.TemporaryDirectory() as tmp:
        runs = [study(w, args.designs, Path(tmp) / f"w{w}") for w in (0, 1, 2)]
    print("| workers | designs | wall [s] | designs / min | mean task [s] | result per "
          "design [MB] |")
    print("|---|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['workers'] or '0 (in process)'} | {r['designs']} | {r['wall_s']:.1f} | "
              f"{r['designs_per_min']:.2f} | {r['task_s_mean']:.1f} | "
              f"{r['result_mb_per_design']:.2f} |")
    print(f"# load average after: {os.getloadavg()[0]:.1f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
