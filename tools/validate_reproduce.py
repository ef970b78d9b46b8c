"""`warpfinger reproduce --quick` against a medium run (same coarse mesh, schedules 2.5 times
slower) or against the full run (the default mesh and schedules), written to VALIDATION.md:
paper-protocol R^2 per pressure, and whether they agree.

    python tools/validate_reproduce.py --quick-dir runs/quick --medium-dir runs/medium
    python tools/validate_reproduce.py --quick-dir runs/quick --full-dir runs/paper

Each run reuses the finished case files already in its folder (reproduce does), so the
second call of this script only redoes the readouts, the sweeps and the report.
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

MEDIUM = ("pressure.ramp_s=0.25", "pressure.hold_s=0.15", "pressure.release_s=0.25",
          "pressure.random.duration_s=1.0", "pressure.random.step_min_s=0.15",
          "pressure.random.step_max_s=0.3", "pressure.random.ramp_s=0.1")
"""The medium run: --quick's mesh, 2.5 times its level schedule, twice its random one."""
TOLERANCE = 0.01
"""Agreement asked of the two runs' R^2 [-]: the resolution of the paper's claim (R^2 > 0.99,
so 1 - R^2 < 0.01) -- a quick run that moves a number by more could flip the claim."""


def run(out: Path, extra, jobs: int, quick: bool = True) -> tuple[dict, float]:
    argv = ["reproduce", *(["--quick"] if quick else []), "--out", str(out), "--no-export",
            "--jobs", str(jobs)]
    for item in extra:
        argv += ["--set", item]
    start = time.perf_counter()
    if cli(argv) != 0:
        raise SystemExit(f"reproduce failed: {' '.join(argv)}")
    return json.loads((out / "study.json").read_text()), time.perf_counter() - start


def sim_seconds(out: Path) -> float:
    """Summed wall time of the cases in ``out/run/summary.json`` [s]."""
    from warpfinger.runs import load_summary

    return sum(c.get("wall_s") or 0.0 for c in load_summary(out / "run").get("cases", {}).values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick-dir", type=Path, default=Path("runs/quick"))
    ap.add_argument("--medium-dir", type=Path, default=Path("runs/medium"))
    ap.add_argument("--full-dir", type=Path, default=None,
                    help="compare with the full run in this folder instead of a medium one")
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    full = args.full_dir is not None
    other_dir = args.full_dir if full else args.medium_dir
    name = "full" if full else "medium"
    quick, t_quick = run(args.quick_dir, (), args.jobs)
    medium, t_medium = run(other_dir, () if full else MEDIUM, args.jobs, quick=not full)
    levels = [c["name"] for c in quick["scene"]["cases"] if c["kind"] == "level"]
    rows = [f"| sensors | target | case | R^2 quick | R^2 {name} | difference | within "
            f"{TOLERANCE} |", "|---|---|---|---|---|---|---|"]
    agree = []
    for kind in ("deflection", "bend"):
        for target in ("z", "x"):
            for case in levels:
                a = quick["readouts"][kind]["protocols"]["paper"]["per_case"][case]["r2"][target]
                b = medium["readouts"][kind]["protocols"]["paper"]["per_case"][case]["r2"][target]
                agree.append(abs(a - b) <= TOLERANCE)
                rows.append(f"| {kind} | {target} | {case} | {a:.4f} | {b:.4f} | {a - b:+.4f} | "
                            f"{'yes' if agree[-1] else 'no'} |")
    motion = [f"| case | peak tip [mm] quick / {name} | peak tip angle [deg] | tip z turns "
              f"back [mm] |", "|---|---|---|---|"]
    for case in quick["motion"]:
        a, b = quick["motion"][case], medium["motion"][case]
        motion.append(" | ".join([f"| {case}"] + [
            f"{a[k]:.1f} / {b[k]:.1f}" for k in ("peak_displacement_mm", "peak_angle_deg",
                                                  "dz_turn_back_mm")]) + " |")
    claims = [f"| claim | quick | {name} |", "|---|---|---|"]
    for a, b in zip(quick["claims"], medium["claims"]):
        claims.append(f"| {a['id']} | {a['status']}: {a['measured']} | "
                      f"{b['status']}: {b['measured']} |")
    sq, sm = quick["scene"], medium["scene"]
    command = "python tools/validate_reproduce.py " + " ".join(sys.argv[1:])
    if full:
        runs = (f"Quick: `warpfinger reproduce --quick` ({sq['tet_count']:,} tets, "
                f"{sq['max_size_mm']:g} mm grid, {sq['min_layers']} element through the walls, "
                f"contact on), level cases {sq['ramp_s']:g} / {sq['hold_s']:g} / "
                f"{sq['release_s']:g} s, random {sq['random_duration_s']:g} s; full: "
                f"`warpfinger reproduce` ({sm['tet_count']:,} tets, {sm['max_size_mm']:g} mm "
                f"grid, {sm['min_layers']} elements through the walls, contact on), "
                f"{sm['ramp_s']:g} / {sm['hold_s']:g} / {sm['release_s']:g} s, random "
                f"{sm['random_duration_s']:g} s.")
    else:
        runs = (f"Both runs: `warpfinger reproduce --quick` ({sq['tet_count']:,} tets, "
                f"{sq['max_size_mm']:g} mm grid, {sq['min_layers']} element through the walls, "
                f"contact on). Quick: level cases {sq['ramp_s']:g} / {sq['hold_s']:g} / "
                f"{sq['release_s']:g} s, random {sq['random_duration_s']:g} s; medium: "
                f"{sm['ramp_s']:g} / {sm['hold_s']:g} / {sm['release_s']:g} s, random "
                f"{sm['random_duration_s']:g} s (`--set {' --set '.join(MEDIUM)}`).")
    text = "\n".join([
        f"Command: `{command}` ({platform.machine()}, {platform.system()}, shared 2-core "
        f"machine). {runs} Simulation wall time (the cases' wall_s in run/summary.json, "
        f"summed; the machine was loaded): quick {sim_seconds(args.quick_dir):.0f} s, "
        f"{name} {sim_seconds(other_dir):.0f} s; this call, reusing those cases: quick "
        f"{t_quick:.0f} s, {name} {t_medium:.0f} s.",
        "",
        f"Tolerance: {TOLERANCE} in R^2, the resolution of the paper's claim (R^2 > 0.99). "
        f"Paper protocol (fit and score on the same case), the four paper points 2-5. "
        f"Within tolerance: {sum(agree)} of {len(agree)}.", "", *rows, "",
        "How far the tip went (`motion` of study.json): the peak tip displacement and bending "
        "angle, and how far the tip's z came back from its lowest value while the load rose "
        "and held (`dz_turn_back_mm`; a bend readout, linear in angles that grow with "
        "pressure, cannot follow a reversing target):", "", *motion, "",
        "The claims of both reports:", "", *claims, ""])
    write_section(f"Reproduce: quick against {name}", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
