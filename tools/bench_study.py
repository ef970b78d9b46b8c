"""The paper study of a finished `warpfinger reproduce` run: cost and checks, case by case.

Reads ``DIR/run/summary.json`` and the case files: steps, time-step range, wall time and
simulated seconds per wall second of each case (as the run measured them), and checks the
frames: the smallest element volume ratio J over all frames (from the written nodes,
float32), and the deepest pass-through of a surface vertex into the solid
(``ContactPenalty.pass_through``: a surface vertex inside a tet not its own, independent of
the contact force) over every ``--stride``-th frame and the frame of peak pressure. With
``--time-log`` (the output of ``/usr/bin/time -v`` around the run) it adds the run's wall
time and peak resident memory.

Usage: python tools/bench_study.py runs/paper [--time-log LOG] [--stride 10]
Writes the BENCHMARKS.md section "The paper study at the default mesh (warpfinger reproduce)".
"""

from __future__ import annotations

import argparse
import platform
import re
import sys
import tomllib
from pathlib import Path

import numpy as np

import validation_md

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.run.runs import load_run, load_summary
from warpfinger.scene import scene_from_dict

SECTION = "The paper study at the default mesh (warpfinger reproduce)"


def min_volume_ratio(case) -> tuple[float, int]:
    """Smallest det(Ds) / det(Dm) over all tets and frames, and its frame."""
    tets, rest = case["tets"], case["rest_points_m"]
    e0 = rest[tets[:, 1:]] - rest[tets[:, :1]]
    v0 = np.linalg.det(e0)
    worst, at = np.inf, -1
    for k, x in enumerate(case["node_points_m"]):
        x = x.astype(np.float64)
        j = np.linalg.det(x[tets[:, 1:]] - x[tets[:, :1]]) / v0
        if j.min() < worst:
            worst, at = float(j.min()), k
    return worst, at


def deepest_pass_through(case, contact, model, frames) -> tuple[float, int]:
    """Largest pass-through depth [m] over ``frames``, and its frame."""
    state = model.state()
    worst, at = 0.0, -1
    for k in frames:
        state.set_positions(case["node_points_m"][k].astype(np.float64))
        d = contact.penetration(state)
        if d > worst:
            worst, at = d, k
    return worst, at


def time_log(path: Path) -> dict:
    """Wall time [s] and peak resident memory [MiB] from ``/usr/bin/time -v`` output."""
    text = path.read_text(errors="replace")
    out = {}
    m = re.search(r"Elapsed \(wall clock\) time.*: (?:(\d+):)?(\d+):([\d.]+)", text)
    if m:
        h, mnt, s = m.groups()
        out["wall_s"] = int(h or 0) * 3600 + int(mnt) * 60 + float(s)
    m = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    if m:
        out["rss_mib"] = int(m.group(1)) / 1024
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="the reproduce output folder (holds run/)")
    ap.add_argument("--time-log", type=Path, default=None)
    ap.add_argument("--stride", type=int, default=10, help="pass-through every N-th frame")
    ap.add_argument("--note", default="", help="text appended under the table")
    ap.add_argument("--section", default=SECTION, help=f"BENCHMARKS.md section (default: {SECTION})")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    run = args.out / "run"
    summary = load_summary(run)
    cases = load_run(run)
    scene = scene_from_dict(tomllib.loads(str(cases[0]["scene_toml"])), name="study")
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    rows = []
    for case in cases:
        s = summary["cases"][case.name]
        p = np.asarray(case["pressure_pa"], dtype=np.float64).max(axis=1)
        frames = sorted(set(range(0, len(case.time), args.stride)) | {int(np.argmax(p))})
        j, j_at = min_volume_ratio(case)
        depth, d_at = (deepest_pass_through(case, contact, model, frames)
                       if contact is not None else (float("nan"), -1))
        sim = float(case.time[-1] - case.time[0])
        rows.append({"case": case.name, "sim_s": sim, "steps": s["steps"],
                     "dt": (s["dt_min_s"], s["dt_max_s"]), "wall_s": s["wall_s"],
                     "peak_kpa": p.max() / 1e3, "peak_tip_mm": s["peak_tip_displacement_mm"],
                     "stretch": s["peak_stretch"], "min_j": j, "min_j_t": case.time[j_at],
                     "pass_mm": depth * 1e3, "pass_t": case.time[d_at] if d_at >= 0 else None})
        print(rows[-1], flush=True)
    total_steps = sum(r["steps"] for r in rows)
    lines = [
        f"Command: `{summary['command'] if isinstance(summary.get('command'), str) else 'warpfinger reproduce'}`"
        f", checked by `python tools/bench_study.py {shown_args(argv)}` "
        f"({platform.machine()}, {platform.system()}, 2 cores; warpfinger "
        f"{summary.get('warpfinger_version')}, Warp {summary.get('warp_version')}, "
        f"{summary.get('device')}). The default finger, {summary['tet_count']:,} tets "
        f"({summary['node_count']:,} nodes), contact {'on' if contact is not None else 'off'}, "
        f"transient explicit solver (cfl_safety {solver_safety(scene)}); settled by "
        f"{summary['cases'][cases[0].name].get('equilibrium')} "
        f"({summary['cases'][cases[0].name].get('settle_steps')} iterations). Wall times are "
        f"the cases' own (`summary.json`), {jobs_text(summary.get('command', ''))}.",
        "",
        "| case | simulated [s] | peak p [kPa] | steps | dt min / max [us] | wall [s] | "
        "simulated s per wall s | peak tip [mm] | peak stretch | min J (t [s]) | "
        "deepest pass-through [mm] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['case']} | {r['sim_s']:.2f} | {r['peak_kpa']:.1f} | {r['steps']:,} | "
            f"{r['dt'][0] * 1e6:.2f} / {r['dt'][1] * 1e6:.2f} | {r['wall_s']:.0f} | "
            f"{r['sim_s'] / r['wall_s']:.2e} | {r['peak_tip_mm']:.2f} | {r['stretch']:.3f} | "
            f"{r['min_j']:.3f} ({r['min_j_t']:.2f}) | {r['pass_mm']:.3f} |")
    lines += ["", f"All cases: {total_steps:,} steps, {sum(r['wall_s'] for r in rows):,.0f} s "
              "of case wall time."]
    if args.time_log is not None:
        t = time_log(args.time_log)
        if t:
            lines.append(f"The whole command (`/usr/bin/time -v`): "
                         f"{t.get('wall_s', float('nan')) / 60:.1f} min wall, peak resident "
                         f"memory {t.get('rss_mib', float('nan')):.0f} MiB (largest process).")
    if args.note:
        lines += ["", args.note]
    body = "\n".join(lines)
    print(body)
    if not args.no_md:
        validation_md.write_section(args.section, body, file="BENCHMARKS.md")
    return 0


def shown_args(argv) -> str:
    """The command line as written in the section: options quoted, --note left out."""
    import shlex

    args = list(argv if argv is not None else sys.argv[1:])
    if "--note" in args:
        i = args.index("--note")
        del args[i:i + 2]
    return " ".join(shlex.quote(a) for a in args)


def jobs_text(command: str) -> str:
    m = re.search(r"--jobs[ =](\d+)", command)
    if m and int(m.group(1)) == 1:
        return "one case after another in one process"
    n = m.group(1) if m else "one per core"
    return f"cases side by side in worker processes (`--jobs`: {n})"


def solver_safety(scene) -> str:
    from warpfinger.fem.solvers.explicit import DEFAULT_CFL

    s = scene.solver.cfl_safety
    return f"{s:g}" if s is not None else f"{DEFAULT_CFL[scene.solver.volumetric]:g}, the default"


if __name__ == "__main__":
    sys.exit(main())
