"""The paper study with and without the bend sensors' substrates (paper finding 4), written
to VALIDATION.md from a finished `warpfinger reproduce --substrate` run: how the films
change the tip's motion and how well points 2-5 predict it.

    warpfinger reproduce --quick --substrate --out runs/quick_substrate
    python tools/validate_substrate_study.py runs/quick_substrate

Reads DIR/study.json (its ``substrate`` entry holds the variant's numbers, the same keys
as the base study's) and DIR/substrate/run/summary.json for the variant's wall time.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import platform
import sys
import tomllib

from validation_md import write_section

SECTION = "Reproduce: with bend-sensor substrates (paper finding 4)"


def paper_r2_rows(base: dict, variant: dict, levels) -> list[str]:
    """Paper-protocol R^2 of the four paper points, per sensor kind, target and case."""
    rows = ["| sensors | target | case | R^2 bare | R^2 substrate | change | RMSE bare / "
            "substrate [mm] |", "|---|---|---|---|---|---|---|"]
    for kind in ("deflection", "bend"):
        for target in ("z", "x"):
            for case in levels:
                a, b = (s["readouts"][kind]["protocols"]["paper"]["per_case"][case]
                        for s in (base, variant))
                rows.append(f"| {kind} | {target} | {case} | {a['r2'][target]:.4f} | "
                            f"{b['r2'][target]:.4f} | {b['r2'][target] - a['r2'][target]:+.4f} "
                            f"| {a['rmse_mm'][target]:.3f} / {b['rmse_mm'][target]:.3f} |")
    return rows


def held_out_rows(base: dict, variant: dict) -> list[str]:
    """Pooled R^2 of the paper points under the held-out protocols, and the sweep's best set."""
    rows = ["| sensors | protocol | R^2 x bare / substrate | R^2 z bare / substrate |",
            "|---|---|---|---|"]
    for kind in ("deflection", "bend"):
        for protocol in ("lopo", "heldout-schedule"):
            a, b = (s["readouts"][kind]["protocols"][protocol]["r2"] for s in (base, variant))
            rows.append(f"| {kind} | {protocol} | {a['x']:.4f} / {b['x']:.4f} | "
                        f"{a['z']:.4f} / {b['z']:.4f} |")
    rows += ["", "| sensors | sweep's best set bare (score) | substrate (score) |",
             "|---|---|---|"]
    for kind in ("deflection", "bend"):
        a, b = (s["sweeps"][kind]["best"] for s in (base, variant))
        rows.append(f"| {kind} | {', '.join(a['sites'])} ({a['selection_score']:.4f}) | "
                    f"{', '.join(b['sites'])} ({b['selection_score']:.4f}) |")
    return rows


def motion_rows(base: dict, variant: dict) -> list[str]:
    rows = ["| case | peak tip [mm] bare / substrate | peak tip angle [deg] | peak bottom-face "
            "strain | mean tip dz while pressurised [mm] |", "|---|---|---|---|---|"]
    for case, a in base["motion"].items():
        b = variant["motion"][case]
        rows.append(" | ".join([f"| {case}"] + [
            f"{a[k]:{f}} / {b[k]:{f}}" for k, f in (
                ("peak_displacement_mm", ".2f"), ("peak_angle_deg", ".1f"),
                ("peak_bottom_strain", ".4f"), ("mean_dz_while_pressurised_mm", ".2f"))]) + " |")
    return rows


def film_keys(run: Path) -> str:
    """The films of the variant's scene (its ``[substrate]``, defaults filled in), from one of
    its case files."""
    from warpfinger.run.runs import load_case
    from warpfinger.scene import scene_from_dict

    case = next(iter(sorted(run.glob("*.npz"))), None)
    if case is None:
        sys.exit(f"validate_substrate_study: {run}: no case files of the substrate variant")
    sc = scene_from_dict(tomllib.loads(str(load_case(case)["scene_toml"])), name="variant")
    f = sc.substrate
    centres = ("the paper's points 2-5" if f.centres is None else
               ", ".join(f"{c * 1e3:g}" for c in f.centres) + " mm")
    return (f"films {sc.sensors.length * 1e3:g} mm long at {centres}, t = {f.thickness * 1e3:g} "
            f"mm, E = {f.youngs_modulus / 1e9:g} GPa, w = {f.width * 1e3:g} mm, stiffness_scale "
            f"{f.stiffness_scale:g}, so E t w = "
            f"{f.stiffness_scale * f.youngs_modulus * f.thickness * f.width:.0f} N")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="folder of a finished reproduce --substrate run")
    ap.add_argument("--note", default="", help="text appended to the section")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    path = args.out / "study.json"
    if not path.is_file():
        sys.exit(f"validate_substrate_study: {path}: no study.json (run `warpfinger reproduce "
                 f"--substrate --out {args.out}` first)")
    base = json.loads(path.read_text())
    variant = base.get("substrate")
    if not variant:
        sys.exit(f"validate_substrate_study: {path}: the run has no substrate variant "
                 "(reproduce without --substrate)")
    from warpfinger.run.runs import load_summary

    def wall(folder: Path) -> float:
        cases = load_summary(folder / "run").get("cases", {}).values()
        return sum(c.get("wall_s") or 0.0 for c in cases)

    levels = [c["name"] for c in base["scene"]["cases"] if c["kind"] == "level"]
    sc = base["scene"]
    films = film_keys(args.out / "substrate" / "run")
    claim = next(c for c in base["claims"] if c["id"] == "4")
    shown = list(argv if argv is not None else sys.argv[1:])
    if "--note" in shown:
        del shown[shown.index("--note"):shown.index("--note") + 2]
    text = "\n".join([
        f"Command: `{base['command']}`, then `python tools/validate_substrate_study.py "
        f"{' '.join(shown)}` ({platform.machine()}, {platform.system()}). The study's finger "
        f"({sc['tet_count']:,} tets, {sc['max_size_mm']:g} mm grid, {sc['min_layers']} "
        f"element(s) through the walls, contact on; level cases {sc['ramp_s']:g} / "
        f"{sc['hold_s']:g} / {sc['release_s']:g} s, random {sc['random_duration_s']:g} s) "
        f"bare and with the films ({films}). Case wall time: "
        f"bare {wall(args.out):.0f} s, substrate "
        f"{wall(args.out / 'substrate'):.0f} s.",
        "",
        "How the tip moves (`motion` of study.json):", "", *motion_rows(base, variant), "",
        "Paper protocol (fit and score on the same case), the four paper points 2-5:", "",
        *paper_r2_rows(base, variant, levels), "",
        "Held out, pooled over the cases, and the sweep's best set (selected by the worst "
        "target's lopo R^2):", "", *held_out_rows(base, variant), "",
        f"Claim 4: {claim['status']}: {claim['measured']} (rule: {claim['rule']}).", "",
        *([args.note, ""] if args.note else [])])
    if not args.no_md:
        write_section(SECTION, text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
