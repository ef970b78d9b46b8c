"""Times the default `warpfinger sweep` on a run of the default finger's size.
20 deflection candidates, K = 4, exhaustive + greedy + QR, 3 levels + random schedule, figures.
"""

from __future__ import annotations

import argparse
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def phases(run_dir: Path, out: Path) -> dict[str, float]:
    """Wall time [s] of each phase of one in-process sweep."""
    from warpfinger.run.runs import load_run
    from warpfinger.study.sweep import data_from_run, run_sweep
    from warpfinger.study.sweep_report import write_report

    t = {}
    t0 = time.perf_counter()
    cases = load_run(run_dir)
    t["load run"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    data = data_from_run(cases)
    t["sensor signals"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = run_sweep(data, stream=None)
    t["search + scores"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    write_report(result, out)
    t["results + figures"] = time.perf_counter() - t0
    t["total in-process"] = sum(t.values())
    return t


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run-dir", default=None,
                   help="a run directory to sweep (default: write a synthetic one)")
    p.add_argument("--mesh-cells", default="60,8,20",
                   help="synthetic box mesh cells nx,ny,nz (60,8,20: 11,529 nodes, about the "
                        "default finger's 9,562, so case files are as large)")
    p.add_argument("--repeat", type=int, default=3, help="timed repetitions (best is kept)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tests"))
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(args.run_dir) if args.run_dir else Path(tmp) / "run"
        if not args.run_dir:
            import synthetic_runs

            cells = tuple(int(v) for v in args.mesh_cells.split(","))
            synthetic_runs.write_finger_run(run_dir, cells=cells)
        best: dict[str, float] = {}
        for i in range(args.repeat):
            for k, v in phases(run_dir, Path(tmp) / f"out{i}").items():
                best[k] = min(v, best.get(k, v))
        cmd = [sys.executable, "-m", "warpfinger", "sweep", str(run_dir), "--out",
               str(Path(tmp) / "cli"), "--quiet"]
        wall = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, capture_output=True)
            wall.append(time.perf_counter() - t0)
    print(f"machine: {platform.processor() or platform.machine()}, {_cpus()} CPUs, "
          f"Python {platform.python_version()}")
    for k, v in best.items():
        print(f"  {k:<20} {v:7.3f} s")
    print(f"  {'command line':<20} {min(wall):7.3f} s  (warpfinger sweep RUN_DIR, best of "
          f"{args.repeat}, interpreter start and imports included)")
    return 0


def _cpus() -> str:
    import os

    return str(len(os.sched_getaffinity(0))) if hasattr(os, "sched_getaffinity") else \
        str(os.cpu_count())


if __name__ == "__main__":
    sys.exit(main())
