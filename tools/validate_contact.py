"""Validation of self-contact on the default finger, written to VALIDATION.md.

Measures, contact on, at the default element size and one finer: the quasi-static tip
displacement and bending angle against pressure (0 to 30 kPa), the pressure at which each
gap closes, pass-through and inverted-element checks at every level, the tip's change
between the two sizes; the contact's share of a step's cost; and the wall time of one
19 kPa pressurise / hold / release case at the default size.

    python tools/validate_contact.py                      # the defaults below (hours on a CPU)
    python tools/validate_contact.py --finger-mm 6 --layers 1 --levels-kpa 2 4 10 --no-case
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import platform
import sys
import time

import numpy as np

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.gaps import gap_pairs
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SimulationError, SolverExplicit
from newton_relax import NewtonAsRelax
from validation_md import write_section

RELAX_TOL = 1e-4
CHECK_KPA = (4.0, 10.0, 19.0, 30.0)
DEFAULT_LEVELS = (2, 4, 6, 8, 10, 13, 16, 19, 24, 30)


def finger(h_mm: float, layers: int, extra=()):
    scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}",
                                   *extra])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    return scene, mesh, model, contact, SolverExplicit(model, scene.solver, contact=contact)


def _count(steps) -> str:
    return f"{steps:,}" if isinstance(steps, int) else str(steps)


def tip_angle_deg(line: np.ndarray) -> float:
    """Direction of the bottom centre line at the tip in the x-z plane [deg], from +x
    toward -z (toward the bottom face): 0 straight, 90 pointing down, 180 curled back."""
    t = line[-1] - line[-4]
    return math.degrees(math.atan2(-t[2], t[0]))


def unwrap(angle: float, previous: float) -> float:
    """``angle`` [deg] plus the multiple of 360 that puts it nearest ``previous``."""
    return previous + (angle - previous + 180.0) % 360.0 - 180.0


def sweep(h_mm: float, layers: int, levels_kpa, log=None, equilibrium="newton") -> dict:
    """Quasi-static continuation in pressure, contact on; one row per level."""
    scene, mesh, model, contact, explicit = finger(h_mm, layers)
    solver = NewtonAsRelax(model, scene, explicit, contact) if equilibrium == "newton" else explicit
    probes = make_probes(scene, mesh)
    pairs = gap_pairs(scene.geometry, mesh.points)
    plain = SolverExplicit(model, scene.solver)
    state, control = model.state(), model.control()
    rows, settled, states = [], None, {}
    start = time.perf_counter()
    for p in [0.0, *levels_kpa]:
        control.set_pressure(p * 1e3)
        t0 = time.perf_counter()
        try:
            result = solver.relax(state, control, tol=RELAX_TOL, max_steps=400_000)
        except SimulationError as exc:
            rows.append({"p_kpa": p, "failure": str(exc)})
            break
        x = state.positions()
        tip, _, line = probes.read(x)
        settled = (tip, tip_angle_deg(line)) if settled is None else settled
        u = tip - settled[0]
        opening = pairs.openings(x)
        rows.append({
            "p_kpa": p, "tip_dx_mm": u[0] * 1e3, "tip_dz_mm": u[2] * 1e3,
            "tip_mm": float(np.linalg.norm(u) * 1e3), "tip_m": u.tolist(),
            "angle_deg": unwrap(tip_angle_deg(line) - settled[1],
                                rows[-1]["angle_deg"] if rows else 0.0),
            "openings_mm": (opening * 1e3).tolist(),
            "pass_through_mm": contact.penetration(state) * 1e3,
            "min_J": min_volume_ratio(mesh, x),
            "dt_s": explicit.stable_dt(state), "dt_elastic_s": plain.stable_dt(state),
            "steps": result.steps, "converged": bool(result.converged),
            "residual": result.residual, "motion": result.motion,
            "wall_s": time.perf_counter() - t0})
        states[p] = state.positions()
        r = rows[-1]
        print(f"  h {h_mm:g} mm: p {p:5.1f} kPa  tip dz {r['tip_dz_mm']:+8.2f} dx "
              f"{r['tip_dx_mm']:+8.2f} mm  angle {r['angle_deg']:6.1f}  min gap "
              f"{min(r['openings_mm']):6.3f} mm  pass-through {r['pass_through_mm']:.3f} mm  "
              f"({result.steps} steps{'' if result.converged else ', not converged'}, "
              f"{r['wall_s']:.0f} s)", file=sys.stderr, flush=True)
        if log is not None:
            log({"h_mm": h_mm, "row": r})
    return {"h_mm": h_mm, "layers": layers, "tets": mesh.tet_count, "equilibrium": equilibrium,
            "surface_vertices": contact.vertex_count, "rows": rows, "states": states,
            "thickness_mm": contact.thickness * 1e3, "area_stiffness": contact.area_stiffness,
            "wall_s": time.perf_counter() - start}


def min_volume_ratio(mesh, x) -> float:
    p = x[mesh.tets]
    v = np.linalg.det((p[:, 1:] - p[:, :1]).transpose(0, 2, 1)) / 6.0
    return float(np.min(v / mesh.tet_volumes()))


def closure_pressures(rows, thickness_mm: float) -> list:
    """Per gap, the pressure [kPa] at which its opening first reaches the contact
    thickness (linear interpolation between levels), or None."""
    rows = [r for r in rows if "openings_mm" in r]
    out = []
    for g in range(len(rows[0]["openings_mm"])):
        value = None
        for a, b in zip(rows[:-1], rows[1:]):
            oa, ob = a["openings_mm"][g], b["openings_mm"][g]
            if oa > thickness_mm * 1.02 >= ob:
                f = (oa - thickness_mm) / (oa - ob)
                value = a["p_kpa"] + min(1.0, max(0.0, f)) * (b["p_kpa"] - a["p_kpa"])
                break
        out.append(value)
    return out


def cost(h_mm: float, layers: int, states, steps: int = 200) -> list:
    """Step time with and without the contact pass at ``states``, (label, p [kPa], x)."""
    scene, mesh, model, contact, solver = finger(h_mm, layers)
    plain = SolverExplicit(model, scene.solver)
    out = []
    for label, p, x in states:
        row = {"state": label, "p_kpa": p}
        for name, s in (("with", solver), ("without", plain)):
            a, b, control = model.state(), model.state(), model.control()
            a.set_positions(x)
            control.set_pressure(p * 1e3)
            dt = s.stable_dt(a)
            for _ in range(5):
                s.step(a, b, control, dt)
                a, b = b, a
            t0 = time.perf_counter()
            for _ in range(steps):
                s.step(a, b, control, dt)
                a, b = b, a
            row[f"step_{name}_ms"] = (time.perf_counter() - t0) / steps * 1e3
        a = model.state()
        a.set_positions(x)
        contact.add_forces(a)
        t0 = time.perf_counter()
        for _ in range(steps):
            contact.add_forces(a)
        row["pass_ms"] = (time.perf_counter() - t0) / steps * 1e3
        t0 = time.perf_counter()
        for _ in range(20):
            contact._build_lists()
        row["list_build_ms"] = (time.perf_counter() - t0) / 20 * 1e3
        t0 = time.perf_counter()
        for _ in range(20):
            solver.stable_dt(a)
        row["stable_dt_ms"] = (time.perf_counter() - t0) / 20 * 1e3
        row["active"] = int(np.count_nonzero(contact.distances(a) < contact.thickness))
        out.append(row)
        print(f"  cost at {p:g} kPa: {row}", file=sys.stderr, flush=True)
    return out


def case_19kpa(h_mm: float, layers: int, out_dir: Path | None = None) -> tuple[dict, list]:
    """One 19 kPa pressurise / hold / release case (``CaseRunner``, as ``simulate`` runs it).

    Returns its ``summary.json`` entry and two of its states for :func:`cost`: settled
    (first frame) and at the end of the hold (19 kPa, walls in contact). With ``out_dir``
    the case file is written there too (``p19kPa.npz``, docs/run-format.md).
    """
    from warpfinger.run.cases import plan_cases
    from warpfinger.run.runs import write_case
    from warpfinger.run.simulate import CaseRunner, case_summary

    scene = load_scene("pneunet", [f"mesh.max_size_mm={h_mm}", f"mesh.min_layers={layers}"])
    start = time.perf_counter()
    runner = CaseRunner(scene, build_mesh(scene))
    spec = plan_cases(scene, levels=[19e3])[0]
    result = runner.run(spec)
    entry = case_summary(spec, result)
    entry["total_wall_s"] = time.perf_counter() - start
    if out_dir is not None and result["failure"] is None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        write_case(Path(out_dir), result["arrays"])
    t, x = result["arrays"]["time_s"], result["arrays"]["node_points_m"].astype(np.float64)
    hold_end = int(np.argmin(np.abs(t - (scene.pressure.ramp + scene.pressure.hold))))
    states = [("settled", 0.0, x[0])]
    if result["failure"] is None:
        states.append((f"end of the 19 kPa hold (t = {t[hold_end]:.2f} s)", 19.0, x[hold_end]))
    return entry, states


def load_sweep(path: Path, layers: int) -> dict:
    """A sweep from a ``--json`` file: the finished one, or the rows of one that was
    stopped (its progress log; mesh and contact sizes are then rebuilt from the scene)."""
    data = json.loads(path.read_text())
    if "sweeps" in data:
        return data["sweeps"][0]
    rows = [item["row"] for item in data["progress"]]
    h_mm = data["progress"][0]["h_mm"]
    _, mesh, _, contact, _ = finger(h_mm, layers)
    return {"h_mm": h_mm, "layers": layers, "tets": mesh.tet_count,
            "surface_vertices": contact.vertex_count, "rows": rows,
            "thickness_mm": contact.thickness * 1e3, "area_stiffness": contact.area_stiffness,
            "wall_s": sum(r.get("wall_s", 0.0) for r in rows), "partial": True,
            "command": data.get("command", ""),
            # Logs written before the method was stored: the tool's default then, Newton.
            "equilibrium": data.get("equilibrium", "relax" if "--equilibrium relax" in
                                    data.get("command", "") else "newton")}


def save_case(path: Path, case: dict, states: list) -> None:
    """Keep the 19 kPa case's summary entry and its cost states in ``path`` (.npz)."""
    np.savez(path, entry=json.dumps(case, default=str),
             states=json.dumps([(label, p) for label, p, _ in states]),
             **{f"x{i}": x for i, (_, _, x) in enumerate(states)})


def tag(sweep: dict) -> str:
    return f"h {sweep['h_mm']:g} mm / {sweep['layers']} layers"


def report(args, sweeps, costs, case, command, machine, cost_mesh=None) -> str:
    base = sweeps[0]
    lines = [f"Command: `{command}` ({machine}). Default finger with the scene's `[contact]` "
             f"(thickness {base['thickness_mm']:g} mm, kappa = {base['area_stiffness']:.3g} "
             "Pa/m, vertex-triangle penalty, frictionless), quasi-static: solved to "
             f"residual {RELAX_TOL:g} at each level ({base.get('equilibrium', 'relax')}: "
             "Newton iterations or relaxation steps in the steps column), continuing from "
             "the previous one; tip "
             "displacement and bending angle (bottom centre line at the tip, from +x toward "
             "-z) from the settled state; gaps = openings of the six gaps (2.5 mm at rest, "
             "touching at the contact thickness); pass-through = deepest surface vertex "
             "inside a tet not its own; min J = smallest tet volume ratio.", ""]
    for s in sweeps:
        lines += [f"### h = {s['h_mm']:g} mm, {s['layers']} elements through the walls "
                  f"({s['tets']:,} tets, {s['surface_vertices']:,} surface vertices)", ""]
        if s.get("command", command) != command:
            lines += [f"Run as `{s['command']}` ({s['wall_s'] / 60:.0f} min)"
                      + ("; stopped after the last level shown (time)." if s.get("partial")
                         else "."), ""]
        lines += [
                  "| p [kPa] | tip dx [mm] | tip dz [mm] | angle [deg] | min gap [mm] | "
                  "pass-through [mm] | min J | dt / dt_elastic | steps | wall [s] |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for r in s["rows"]:
            if "failure" in r:
                lines.append(f"| {r['p_kpa']:g} | failed: {r['failure']} |||||||||")
                continue
            lines.append(
                f"| {r['p_kpa']:g} | {r['tip_dx_mm']:+.2f} | {r['tip_dz_mm']:+.2f} | "
                f"{r['angle_deg']:.1f} | {min(r['openings_mm']):.3f} | "
                f"{r['pass_through_mm']:.3f} | {r['min_J']:.3f} | "
                f"{r['dt_s'] / r['dt_elastic_s']:.2f} | {_count(r['steps'])}"
                f"{'' if r['converged'] else ' (not converged)'} | {r['wall_s']:.0f} |")
        closes = closure_pressures(s["rows"], s["thickness_mm"])
        top = max(r["p_kpa"] for r in s["rows"] if "openings_mm" in r)
        lines += ["", "Gap closure pressure (opening reaches the contact thickness), gaps 0-5 "
                  "from the clamp: " + ", ".join(f"open to {top:g} kPa" if c is None
                                                 else f"{c:.1f} kPa" for c in closes) + ".",
                  ""]
    lines += ["### Checks", ""]
    for s in sweeps:
        ok_rows = [r for r in s["rows"] if "failure" not in r]
        for p in CHECK_KPA:
            r = next((r for r in ok_rows if r["p_kpa"] == p), None)
            if r is None:
                lines.append(f"- {tag(s)}, {p:g} kPa: not reached.")
                continue
            lines.append(f"- {tag(s)}, {p:g} kPa: pass-through "
                         f"{r['pass_through_mm']:.3f} mm, min gap {min(r['openings_mm']):.3f} mm, "
                         f"min J {r['min_J']:.3f}, converged {r['converged']}.")
        angles = [r["angle_deg"] for r in ok_rows]
        mono = all(b > a for a, b in zip(angles[:-1], angles[1:]))
        lines.append(f"- {tag(s)}: bending angle increases monotonically with "
                     f"pressure: {'yes' if mono else 'no'} ({angles[0]:.1f} .. {angles[-1]:.1f} "
                     "deg).")
    pairs = [(a, b) for i, a in enumerate(sweeps) for b in sweeps[i + 1:]
             if a["layers"] == b["layers"] and a["h_mm"] != b["h_mm"]]
    if not pairs:
        lines.append("- Tip change under mesh refinement: not measured in this run.")
    for a, b in pairs:
        a, b = (a, b) if a["h_mm"] > b["h_mm"] else (b, a)
        for p in CHECK_KPA:
            ra = next((r for r in a["rows"] if r.get("p_kpa") == p and "tip_m" in r), None)
            rb = next((r for r in b["rows"] if r.get("p_kpa") == p and "tip_m" in r), None)
            if ra and rb:
                change = np.linalg.norm(np.subtract(ra["tip_m"], rb["tip_m"])) / max(
                    np.linalg.norm(rb["tip_m"]), 1e-12)
                lines.append(f"- Tip displacement change {a['h_mm']:g} mm -> {b['h_mm']:g} mm "
                             f"({a['layers']} layers) at {p:g} kPa: {100 * change:.2f} % (|u| {ra['tip_mm']:.2f} vs "
                             f"{rb['tip_mm']:.2f} mm): within 3 %: "
                             f"{'yes' if change <= 0.03 else 'no'}.")
    if costs:
        h_cost, layers_cost = cost_mesh or (base["h_mm"], base["layers"])
        lines += ["", f"### Cost per step, h = {h_cost:g} mm, {layers_cost} layers", "",
                  "| state | step, contact on [ms] | step, contact off [ms] | contact pass [ms] "
                  "| share of the step | vertices in contact | list build [ms] | "
                  "stable_dt [ms] |", "|---|---|---|---|---|---|---|---|"]
        for c in costs:
            lines.append(f"| {c['state']} | {c['step_with_ms']:.2f} | "
                         f"{c['step_without_ms']:.2f} | {c['pass_ms']:.3f} | "
                         f"{100 * c['pass_ms'] / c['step_with_ms']:.1f} % | {c['active']} | "
                         f"{c['list_build_ms']:.2f} | {c['stable_dt_ms']:.2f} |")
        lines += ["", "The contact pass is the Verlet-list force kernel plus the gather "
                  "that tracks motion; the lists are rebuilt (BVH refit + query) only when a "
                  "surface vertex has moved half the skin, and stable_dt (every 100 steps) "
                  "adds the contact frequency bound. The step with contact off at a contact "
                  "state is timed for a few hundred steps only (walls start to pass through)."]
    if case is not None:
        c = case["contact"] if isinstance(case.get("contact"), dict) else {}
        case = {"dt_min_s": math.nan, "dt_max_s": math.nan, "peak_stretch": math.nan,
                "peak_tip_displacement_mm": math.nan, **case}
        lines += ["", f"### One 19 kPa pressurise / hold / release case, h = "
                  f"{base['h_mm']:g} mm", "",
                  f"`simulate` (settle, then 0.5 s ramp, 0.5 s hold, 0.5 s release, transient, "
                  f"frames at 100 Hz): wall time {case['wall_s']:.0f} s, "
                  f"{case['steps']:,} steps (dt {case['dt_min_s']:.2e} .. "
                  f"{case['dt_max_s']:.2e} s) after {case.get('settle_steps', 0):,} settle steps, "
                  f"complete {case['complete']}, peak tip displacement "
                  f"{case['peak_tip_displacement_mm']:.1f} mm, peak stretch "
                  f"{case['peak_stretch']:.2f}, Verlet list builds "
                  f"{c.get('verlet_list_builds', 'n/a')}, final pass-through "
                  f"{c.get('final_pass_through_mm', float('nan')):.3f} mm."]
        if "failure" in case:
            lines.append(f"Failure: {case['failure']}")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--finger-mm", type=float, nargs="*", default=[3.0, 2.0])
    ap.add_argument("--layers", type=int, default=2)
    ap.add_argument("--levels-kpa", type=float, nargs="*", default=list(DEFAULT_LEVELS))
    ap.add_argument("--no-case", action="store_true", help="skip the 19 kPa case")
    ap.add_argument("--equilibrium", choices=("newton", "relax"), default="newton",
                    help="static solver of the quasi-static levels (default newton)")
    ap.add_argument("--no-cost", action="store_true", help="skip the cost measurement")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ap.add_argument("--load", nargs="*", default=None, metavar="FILE[:LAYERS]",
                    help="take the sweeps from these --json files instead of running them "
                         "(LAYERS: of a stopped run, default --layers)")
    ap.add_argument("--case-cache", type=Path, default=None,
                    help="keep the 19 kPa case's summary and states in this .npz, and reuse it")
    ap.add_argument("--case-only", action="store_true",
                    help="run only the 19 kPa case (with --case-cache, to reuse it later)")
    ap.add_argument("--case-dir", type=Path, default=None,
                    help="also write the 19 kPa case file (p19kPa.npz) into this directory")
    ap.add_argument("--cost-from", type=Path, default=None, metavar="CASE.npz",
                    help="time the step at this case file's settled and peak-pressure frames "
                         "(its mesh: --cost-mm, --cost-layers) instead of the 19 kPa case's")
    ap.add_argument("--cost-mm", type=float, default=None, help="mesh of --cost-from")
    ap.add_argument("--cost-layers", type=int, default=None, help="layers of --cost-from")
    ap.add_argument("--note", action="append", default=[],
                    help="a line to add at the end of the section (repeatable)")
    ap.add_argument("--section", default="Contact: the finger from 0 to 30 kPa")
    ap.add_argument("--no-md", action="store_true",
                    help="do not write VALIDATION.md (a partial run to --load later)")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    machine = f"{platform.processor() or platform.machine()}, {platform.system()}, one core"
    shown, skip = [], False
    for a in (sys.argv[1:] if argv is None else argv):
        if not skip and a != "--note":
            shown.append(a)
        skip = a == "--note"  # the notes are printed below the section, not in the command
    command = "python tools/validate_contact.py " + " ".join(shown)
    progress = [] if args.json else None

    def log(item):
        if args.json:
            progress.append(item)
            args.json.write_text(json.dumps({"progress": progress, "command": command,
                                             "equilibrium": args.equilibrium}, indent=1))

    if args.case_only:
        case, states = case_19kpa(args.finger_mm[0], args.layers, args.case_dir)
        if args.case_cache is not None:
            save_case(args.case_cache, case, states)
        print(json.dumps(case, indent=1, default=str))
        return 0
    if args.load:
        sweeps = [load_sweep(Path(f.rpartition(":")[0] if ":" in f else f),
                             int(f.rpartition(":")[2]) if ":" in f else args.layers)
                  for f in args.load]
    else:
        sweeps = [dict(sweep(h, args.layers, args.levels_kpa, log, args.equilibrium),
                       command=command) for h in args.finger_mm]
    case, states = None, []
    if not args.no_case and args.case_cache is not None and args.case_cache.exists():
        with np.load(args.case_cache) as f:
            case = json.loads(str(f["entry"]))
            states = [(str(label), float(p), f[f"x{i}"])
                      for i, (label, p) in enumerate(json.loads(str(f["states"])))]
    elif not args.no_case:
        case, states = case_19kpa(args.finger_mm[0], args.layers, args.case_dir)
        if args.case_cache is not None:
            save_case(args.case_cache, case, states)
    if not states and "states" in sweeps[0]:
        states = [(f"{p:g} kPa equilibrium", p, x) for p, x in sorted(sweeps[0]["states"].items())
                  if p in (0.0, 19.0, 30.0)]
    cost_mesh = (args.finger_mm[0], args.layers)
    if args.cost_from is not None:
        with np.load(args.cost_from) as f:
            x, p_pa = f["node_points_m"].astype(np.float64), f["pressure_pa"]
        peak = int(np.argmax(p_pa.max(axis=1)))
        states = [("settled", 0.0, x[0]),
                  (f"quasi-static {p_pa[peak].max() / 1e3:g} kPa", p_pa[peak].max() / 1e3,
                   x[peak])]
        cost_mesh = (args.cost_mm or cost_mesh[0], args.cost_layers or cost_mesh[1])
    costs = [] if args.no_cost else cost(*cost_mesh, states)
    body = report(args, sweeps, costs, case, command, machine, cost_mesh)
    if args.note:
        body += "\n" + "\n".join(args.note) + "\n"
    if not args.no_md:
        write_section(args.section, body)
    if args.json:
        for s in sweeps:
            s.pop("states", None)
        args.json.write_text(json.dumps({"sweeps": sweeps, "cost": costs, "case": case},
                                        indent=1, default=str))
    print(body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
