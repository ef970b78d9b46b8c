"""`warpfinger reproduce --quick` (the coarse mesh) against the full run (the default mesh),
written to VALIDATION.md: paper-protocol R^2 per pressure and whether they agree, how far
the tip went, and the claims of both reports.

    python tools/validate_reproduce.py --quick-dir runs/quick --full-dir runs/paper

Each run reuses the finished case files already in its folder (reproduce does), so with
both runs done this only redoes the readouts, the sweeps and the reports.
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

TOLERANCE = 0.01
"""Agreement asked of the two runs' R^2 [-]: the resolution of the paper's claim (R^2 > 0.99,
so 1 - R^2 < 0.01) -- a quick run that moves a number by more could flip the claim."""


def run(out: Path, jobs: int, quick: bool) -> tuple[dict, float]:
    argv = ["reproduce", *(["--quick"] if quick else []), "--out", str(out), "--no-export",
            "--jobs", str(jobs)]
    start = time.perf_counter()
    if cli(argv) != 0:
        raise SystemExit(f"reproduce failed: {' '.join(argv)}")
    return json.loads((out / "study.json").read_text()), time.perf_counter() - start


def sim_seconds(out: Path) -> float:
    """Summed wall time of the cases in ``out/run/summary.json`` [s]."""
    from warpfinger.run.runs import load_summary

    return sum(c.get("wall_s") or 0.0 for c in load_summary(out / "run").get("cases", {}).values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick-dir", type=Path, default=Path("runs/quick"))
    ap.add_argument("--full-dir", type=Path, default=Path("runs/paper"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--note", default="", help="text appended to the section")
    args = ap.parse_args(argv)
    quick, t_quick = run(args.quick_dir, args.jobs, quick=True)
    full, t_full = run(args.full_dir, args.jobs, quick=False)
    levels = [c["name"] for c in quick["scene"]["cases"] if c["kind"] == "level"]
    rows = [f"| sensors | target | case | R^2 quick | R^2 full | difference | within "
            f"{TOLERANCE} |", "|---|---|---|---|---|---|---|"]
    agree, diffs = [], []
    for kind in ("deflection", "bend"):
        for target in ("z", "x"):
            for case in levels:
                a = quick["readouts"][kind]["protocols"]["paper"]["per_case"][case]["r2"][target]
                b = full["readouts"][kind]["protocols"]["paper"]["per_case"][case]["r2"][target]
                agree.append(abs(a - b) <= TOLERANCE)
                diffs.append(abs(a - b))
                rows.append(f"| {kind} | {target} | {case} | {a:.4f} | {b:.4f} | {a - b:+.4f} | "
                            f"{'yes' if agree[-1] else 'no'} |")
    motion = ["| case | peak tip [mm] quick / full | peak tip angle [deg] | tip z turns "
              "back [mm] |", "|---|---|---|---|"]
    for case in quick["motion"]:
        a, b = quick["motion"][case], full["motion"][case]
        motion.append(" | ".join([f"| {case}"] + [
            f"{a[k]:.1f} / {b[k]:.1f}" for k in ("peak_displacement_mm", "peak_angle_deg",
                                                  "dz_turn_back_mm")]) + " |")
    claims = ["| claim | quick | full |", "|---|---|---|"]
    same = sum(a["status"] == b["status"] for a, b in zip(quick["claims"], full["claims"]))
    for a, b in zip(quick["claims"], full["claims"]):
        claims.append(f"| {a['id']} | {a['status']}: {a['measured']} | "
                      f"{b['status']}: {b['measured']} |")
    sq, sf = quick["scene"], full["scene"]
    shown = list(sys.argv[1:])
    if "--note" in shown:
        del shown[shown.index("--note"):shown.index("--note") + 2]
    command = "python tools/validate_reproduce.py " + " ".join(shown)

    def described(sc, layers):
        return (f"{sc['tet_count']:,} tets, {sc['max_size_mm']:g} mm grid, {sc['min_layers']} "
                f"{layers} through the walls, contact on; level cases {sc['ramp_s']:g} / "
                f"{sc['hold_s']:g} / {sc['release_s']:g} s, random {sc['random_duration_s']:g} s")

    runs = (f"Quick: `warpfinger reproduce --quick` ({described(sq, 'element')}); full: "
            f"`warpfinger reproduce` ({described(sf, 'elements')}).")
    text = "\n".join([
        f"Command: `{command}` ({platform.machine()}, {platform.system()}, shared 2-core "
        f"machine). {runs} Simulation wall time (the cases' wall_s in run/summary.json, "
        f"summed; the machine was loaded): quick {sim_seconds(args.quick_dir):.0f} s, "
        f"full {sim_seconds(args.full_dir):.0f} s; this call, reusing those cases: quick "
        f"{t_quick:.0f} s, full {t_full:.0f} s.",
        "",
        f"Tolerance: {TOLERANCE} in R^2, the resolution of the paper's claim (R^2 > 0.99). "
        f"Paper protocol (fit and score on the same case), the four paper points 2-5. "
        f"Within tolerance: {sum(agree)} of {len(agree)}; largest difference "
        f"{max(diffs):.4f}.", "", *rows, "",
        "How far the tip went (`motion` of study.json): the peak tip displacement and bending "
        "angle, and how far the tip's z came back from its lowest value while the load rose "
        "and held (`dz_turn_back_mm`; a bend readout, linear in angles that grow with "
        "pressure, cannot follow a reversing target):", "", *motion, "",
        f"The claims of both reports (the same verdict: {same} of {len(claims) - 2}):", "",
        *claims, "", *([args.note, ""] if args.note else [])])
    write_section("Reproduce: quick against full", text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
