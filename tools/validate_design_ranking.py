"""Does a design study's ranking hold on a finer mesh?

A design study ranks fingers by the held-out R^2 of their best sensor sets (docs/design.md).
It is run on a cheap mesh; this tool takes the best and the worst design of such a study
(by the held-out R^2 at the largest sensor count, the study's best.json criterion), reads
the same two designs rerun on a finer configuration (the reference, P2 at 3 mm with two
elements through the walls, or P2 at 3 mm with one, which is within 1.0-1.6 % of it:
VALIDATION.md "Quadratic tetrahedra: finger"), and reports, per k, both designs' held-out
R^2 and reach on both meshes and whether their order holds.

    python tools/validate_design_ranking.py --study runs/design_wall_bottom \\
        --finer runs/fine_best runs/fine_worst

Each finer folder is a ``warpfinger design`` run of one design (the same --vary
values, schedules and sensors as the study, with the finer mesh keys set).
Writes the VALIDATION.md section "Design ranking on a finer mesh".
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import validation_md

SECTION = "Design ranking on a finer mesh"


def records(folder: Path) -> list[dict]:
    """The design.json records of a study folder, in id order."""
    out = []
    for path in sorted((folder / "designs").glob("*/design.json")):
        r = json.loads(path.read_text())
        if r["status"] == "ok":
            out.append(r)
    if not out:
        raise SystemExit(f"{folder}: no finished design")
    return out


def _key(values: dict) -> str:
    return json.dumps(values, sort_keys=True)


def _r2(r: dict, k: int):
    e = r["metrics"]["k"].get(str(k))
    return None if e is None else e["r2_heldout"]


def _reach(r: dict) -> float:
    return max(m["peak_tip_mm"] for m in r["metrics"]["motion"].values())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--study", type=Path, required=True, help="the study on the cheap mesh")
    ap.add_argument("--finer", type=Path, nargs="+", required=True,
                    help="design folders of the same designs on the finer mesh")
    ap.add_argument("--command", default="", help="the commands that made the folders")
    args = ap.parse_args(argv)

    study = records(args.study)
    kmax = max(r["metrics"]["max_k"] for r in study)
    ranked = sorted(study, key=lambda r: (_r2(r, kmax) is None, -(_r2(r, kmax) or 0.0)))
    best, worst = ranked[0], ranked[-1]
    ref = {_key(r["values"]): r for folder in args.finer for r in records(folder)}
    missing = [d["id"] for d in (best, worst) if _key(d["values"]) not in ref]
    if missing:
        raise SystemExit(f"no finer run of {', '.join(missing)}: rerun them with the "
                         "finer mesh keys")
    rb, rw = ref[_key(best["values"])], ref[_key(worst["values"])]
    keys = list(best["values"])

    def label(r):
        return ", ".join(f"{k.split('.')[-1]} {r['values'][k]:g}" for k in keys)

    lines = [
        "Command: `python tools/validate_design_ranking.py --study "
        f"{args.study} --finer {' '.join(map(str, args.finer))}`"
        + (f"; the runs: {args.command}" if args.command else "") + ".",
        "",
        f"The study on {best['metrics']['node_count']:,} nodes ranks {len(study)} designs by "
        f"the held-out R^2 at k = {kmax} (worst of tip x and z on the random schedule). Its "
        f"best ({best['id']}: {label(best)}) and worst ({worst['id']}: {label(worst)}) rerun "
        f"on the finer mesh ({rb['metrics']['node_count']:,} nodes), same schedules "
        "and sensors:", "",
        "| k | best, study | worst, study | best, finer | worst, finer | order holds |",
        "|---|---|---|---|---|---|"]
    held = []
    for k in range(1, kmax + 1):
        vals = [_r2(best, k), _r2(worst, k), _r2(rb, k), _r2(rw, k)]
        if None in vals:
            continue
        same = (vals[0] > vals[1]) == (vals[2] > vals[3])
        held.append(same)
        lines.append(f"| {k} | {vals[0]:.3f} | {vals[1]:.3f} | {vals[2]:.3f} | {vals[3]:.3f} | "
                     f"{'yes' if same else 'no'} |")
    lines += ["", "| design | reach, study [mm] | reach, finer [mm] | change |",
              "|---|---|---|---|"]
    for name, a, b in (("best", best, rb), ("worst", worst, rw)):
        lines.append(f"| {name} ({label(a)}) | {_reach(a):.2f} | {_reach(b):.2f} | "
                     f"{100 * (_reach(a) / _reach(b) - 1):+.1f} % |")
    verdict = ("holds at every k" if all(held) else
               f"holds at {sum(held)} of {len(held)} sensor counts")
    lines += ["", f"The order of the two designs by held-out R^2 {verdict}; at k = {kmax} "
              f"(the study's criterion) it {'holds' if held[-1] else 'is reversed'}.", ""]
    body = "\n".join(lines)
    validation_md.write_section(SECTION, "\n" + body)
    print(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
