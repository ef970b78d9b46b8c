"""The sensor sweep on a simulated finger run, written to VALIDATION.md.

Simulates the finger (levels and the random schedule; coarse by default, contact as the
scene says) into a run directory, runs `warpfinger sweep` on it, and records the best
set per k with its R^2 under each protocol, next to the paper's four points.

    python tools/validate_sweep.py --levels-kpa 1 2 3 --random-max-kpa 3 --max-size-mm 6 --layers 1
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import platform
import sys
import time

from validation_md import write_section

from warpfinger.cli import main as cli


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--levels-kpa", type=float, nargs="+", default=[4.0, 10.0, 19.0])
    ap.add_argument("--random-max-kpa", type=float, default=19.0)
    ap.add_argument("--max-size-mm", type=float, default=3.0)
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--contact", choices=("on", "off"), default="on")
    ap.add_argument("--run-dir", type=Path, default=Path("runs/validate_sweep"))
    args = ap.parse_args(argv)
    common = ["pneunet", "--max-size-mm", str(args.max_size_mm),
              "--set", f"mesh.min_layers={args.layers}",
              "--set", f"contact.enabled={'true' if args.contact == 'on' else 'false'}",
              "--set", f"pressure.random.level_max_kpa={args.random_max_kpa}",
              "--out", str(args.run_dir)]
    start = time.perf_counter()
    if cli(["simulate", *common, "--pressure-kpa", *map(str, args.levels_kpa)]) != 0:
        return 1
    if cli(["simulate", *common, "--schedule", "random"]) != 0:
        return 1
    simulated = time.perf_counter() - start
    start = time.perf_counter()
    if cli(["sweep", str(args.run_dir), "--out", str(args.run_dir / "sweep"), "--quiet"]) != 0:
        return 1
    swept = time.perf_counter() - start
    best = json.loads((args.run_dir / "sweep" / "best.json").read_text())
    command = "python tools/validate_sweep.py " + " ".join(sys.argv[1:])
    lines = [f"Command: `{command}` ({platform.machine()}, {platform.system()}). Default "
             f"finger, {args.max_size_mm:g} mm grid, {args.layers} element(s) through the "
             f"walls, contact {args.contact}; levels {args.levels_kpa} kPa "
             f"(pressurise / hold / release) and the random schedule (seed 0, up to "
             f"{args.random_max_kpa:g} kPa); deflection sensors, the sweep's defaults. "
             f"Simulation {simulated:.0f} s, sweep {swept:.1f} s.", "",
             "| method | k | sites | protocol | R^2 x | R^2 z | RMSE z [mm] |",
             "|---|---|---|---|---|---|---|"]
    for method, entry in best["methods"].items():
        for k, item in entry["k"].items():
            for protocol, score in item["protocols"].items():
                lines.append(f"| {method} | {k} | {', '.join(item['sites'])} | {protocol} | "
                             f"{score['r2']['x']:.4f} | {score['r2']['z']:.4f} | "
                             f"{score['rmse_mm']['z']:.3f} |")
    paper = best["paper_points"]
    for protocol, score in paper["protocols"].items():
        lines.append(f"| paper points 2-5 | 4 | {', '.join(paper['sites'])} | {protocol} | "
                     f"{score['r2']['x']:.4f} | {score['r2']['z']:.4f} | "
                     f"{score['rmse_mm']['z']:.3f} |")
    write_section("Sensor sweep on a simulated run", "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
