"""The settle under gravity of a finger, before and after a change, side by side in one run.

Runs ``warpfinger simulate SCENE --pressure-kpa 4 --duration-s 0.0005 --jobs 1`` (a settle
and a handful of explicit steps) once per tree, in a fresh process each, and prints the
process wall time, the case's own wall time (``summary.json``: mesh excluded, settle and
steps included) and the settle's Newton iterations and residual. ``--before TREE`` names a
checkout of an earlier commit (its ``kernels/`` and ``scenes/`` linked into its package, as
an installed wheel has them); the current tree is always run.

    python tools/bench_settle.py --before /tmp/old [--max-size-mm 3] [--repeat 1]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time


def run_once(tree: Path | None, scene: str, size: float, extra: list[str]) -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(os.environ)
        if tree is not None:
            env["PYTHONPATH"] = str(tree)
        cmd = [sys.executable, "-m", "warpfinger", "simulate", scene, "--pressure-kpa", "4",
               "--duration-s", "0.0005", "--jobs", "1", "--max-size-mm", f"{size:g}",
               "--out", tmp, *extra]
        t0 = time.perf_counter()
        subprocess.run(cmd, env=env, cwd=tmp, check=True, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t0
        summary = json.loads((Path(tmp) / "summary.json").read_text())
    (case,) = summary["cases"].values()
    return {"process_s": wall, "case_s": case["wall_s"], "settle_iterations": case["settle_steps"],
            "settle_residual": case["settle_residual"],
            "linear_solver": summary.get("linear_solver", case.get("linear_solver", "splu"))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--before", type=Path, default=None, help="checkout of the earlier commit")
    p.add_argument("--scene", default="pneunet")
    p.add_argument("--max-size-mm", type=float, default=3.0)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   help="scene override for the current tree only (e.g. solver.linear=...)")
    args = p.parse_args()
    print(f"# {args.scene}, max_size_mm {args.max_size_mm:g}; load average "
          f"{os.getloadavg()[0]:.1f} at the start")
    variants = ([("before", args.before, [])] if args.before else []) + [
        ("after", None, [a for o in args.overrides for a in ("--set", o)])]
    for _ in range(args.repeat):
        for name, tree, extra in variants:
            r = run_once(tree, args.scene, args.max_size_mm, extra)
            print(f"{name:7s} process {r['process_s']:7.1f} s  case {r['case_s']:7.1f} s  "
                  f"settle {r['settle_iterations']} iterations, residual "
                  f"{r['settle_residual']:.2e}  linear {r['linear_solver']}", flush=True)
    print(f"# load average {os.getloadavg()[0]:.1f} at the end")


if __name__ == "__main__":
    main()
