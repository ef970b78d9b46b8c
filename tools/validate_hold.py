"""The default finger at the end of a pressure hold, 4 to 30 kPa, and its change under mesh
refinement: the transient counterpart of the quasi-static contact checks.

A level case pressurises over ``pressure.ramp_s`` and holds; with the scene's damping
(20 /s, mass-proportional) the finger comes to rest during the hold, so the hold's last
frame approximates the static equilibrium at that pressure reached along the physical
(dynamic) load path -- which also passes the limit point where the walls balloon, where
the quasi-static continuation of ``SolverStatic`` stalls. For each case file this tool
reports, at the last frame at the peak pressure:

- the tip displacement from the settled state and the tip's bending angle (bottom centre
  line at the tip, from +x toward -z, unwrapped over the frames);
- how far from rest the finger still is: the tip's distance travelled over the last
  ``--window`` s of the hold, over |u|;
- the smallest element volume ratio J over the frames up to then, and the deepest
  pass-through of a surface vertex into a tet not its own (``ContactPenalty.penetration``)
  over every ``--stride``-th of those frames and the last one, and where it lies (the
  vertices that passed at that frame, the deepest one's feature and the tet it went into);

and, for cases of equal pressure on different meshes, the relative change of the tip
displacement |u_a - u_b| / |u_b|, against the 3 % asked of the quasi-static tip; and the
contact at the same frames, gap by gap: total force, where on the walls it acts (the
force-weighted rest height of the touching vertices) and how many vertices carry it. A
quasi-static case file (``warpfinger simulate --quasi-static``, Newton at every frame) is
read at its last frame at the peak pressure, the same way.

Usage: python tools/validate_hold.py CASE.npz [CASE.npz ...] [--window 0.1]
Writes the section "Contact: the default finger at the end of a pressure hold".
"""

from __future__ import annotations

import argparse
from pathlib import Path
import platform
import sys
import tomllib

import numpy as np

import validation_md
from bench_study import deepest_pass_through, min_volume_ratio

from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.gaps import gap_pairs
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.study.reproduce import tip_angles, tip_motion
from warpfinger.run.runs import load_case, load_summary
from warpfinger.scene import scene_from_dict

SECTION = "Contact: the default finger at the end of a pressure hold"
TOLERANCE = 0.03
"""Tip change asked between the default element size and one finer (the contact issue's
quasi-static criterion, applied here to the hold's end)."""


def hold_end(case) -> int:
    """Index of the last frame at the case's peak pressure."""
    p = np.asarray(case["pressure_pa"], np.float64).max(axis=1)
    return int(np.flatnonzero(p >= p.max())[-1])


def deepest_vertex(case, contact, model, frame: int) -> str:
    """Where the pass-through of ``frame`` lies: the rest positions [mm] of the vertices that
    passed (up to ten, deepest first), the rest normals of the deepest one's triangles
    (which feature of the body it is on), and the rest centroid of the tet it went into
    (``ContactPenalty.overlaps``)."""
    state = model.state()
    state.set_positions(case["node_points_m"][frame].astype(np.float64))
    into, depth = contact.overlaps(state)
    passed = np.flatnonzero(depth > 0.0)
    passed = passed[np.argsort(depth[passed])[::-1]]
    s = int(passed[0])
    rest = model.rest_positions_np[contact.surface_nodes] * 1e3
    faces = contact.surface_tris[(contact.surface_tris == s).any(axis=1)]
    p = rest[faces]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    n = np.unique(np.round(n / np.linalg.norm(n, axis=1, keepdims=True), 2), axis=0)
    normals = ", ".join("(" + ", ".join(f"{c:+.2g}" for c in v) + ")" for v in n)
    tet = model.rest_positions_np[model.mesh.tets[into[s]]].mean(axis=0) * 1e3
    where = "; ".join(f"({r[0]:.1f}, {r[1]:.1f}, {r[2]:.1f}) {depth[v] * 1e3:.3f}"
                      for v, r in zip(passed[:10], rest[passed[:10]]))
    return (f"t = {case.time[frame]:.2f} s, {len(passed)} vertices passed; rest position "
            f"[mm] and depth [mm] of each: {where}{' ...' if len(passed) > 10 else ''}; "
            f"the deepest one's triangles have the rest normals {normals}; it went into "
            f"the tet whose rest centroid is ({tet[0]:.1f}, {tet[1]:.1f}, {tet[2]:.1f}) mm")


def gap_contact(scene, mesh, model, contact, x) -> list[tuple[float, float, int]]:
    """Contact at positions ``x`` [m], gap by gap: (force [N], force-weighted rest height z of
    the touching vertices [m], touching vertices), then one entry for every other pair.

    The force of a pair is k_s (delta - d) (``ContactPenalty.pairs``, float64 distance); a
    pair belongs to gap i when its vertex lies on one of the gap's two facing faces.
    """
    state = model.state()
    state.set_positions(x)
    s, tri, w, k = contact.pairs(state)
    c = np.einsum("pi,pij->pj", w, x[tri])
    f = k * np.maximum(contact.thickness - np.linalg.norm(x[s] - c, axis=1), 0.0)
    pairs = gap_pairs(scene.geometry, mesh.points)
    owner = np.full(model.node_count, -1)
    owner[pairs.a], owner[pairs.b] = pairs.gap, pairs.gap
    z = model.rest_positions_np[s, 2]
    out = []
    for g in list(range(pairs.gap_count)) + [-1]:
        m = owner[s] == g
        force = float(f[m].sum())
        out.append((force, float((f[m] * z[m]).sum() / force) if force > 0 else float("nan"),
                    int(np.count_nonzero(m))))
    return out


def check_case(path, window: float, stride: int) -> dict:
    case = load_case(path)
    scene = scene_from_dict(tomllib.loads(str(case["scene_toml"])), name=case.name)
    mesh = build_mesh(scene)
    if len(mesh.points) != case["node_points_m"].shape[1]:
        sys.exit(f"validate_hold: {path}: its scene meshes to {len(mesh.points)} nodes, its "
                 f"frames have {case['node_points_m'].shape[1]}")
    model = build_model(scene, mesh)
    contact = ContactPenalty.from_config(model, scene.contact)
    complete = bool(case.arrays.get("complete", True))
    # Case files written before their scene recorded a --quasi-static run: the summary says.
    quasi = bool(scene.solver.quasi_static
                 or load_summary(Path(path).parent).get("quasi_static", False))
    k = hold_end(case) if complete else len(case.time) - 1
    time = case.time
    back = int(np.searchsorted(time, time[k] - window - 1e-9))
    tip = case.tip_displacement
    u = tip[k]
    path_len = float(np.linalg.norm(np.diff(tip[back:k + 1], axis=0), axis=1).sum())
    upto = type(case)(case.name, case.path, dict(case.arrays))
    upto.arrays["node_points_m"] = case["node_points_m"][: k + 1]
    j, j_at = min_volume_ratio(upto)
    frames = sorted(set(range(0, k + 1, stride)) | {k})
    depth, at = (deepest_pass_through(case, contact, model, frames) if contact is not None
                 else (float("nan"), -1))
    where = deepest_vertex(case, contact, model, at) if depth > 0.0 else ""
    gaps = (gap_contact(scene, mesh, model, contact, case["node_points_m"][k].astype(np.float64))
            if contact is not None and scene.geometry.kind == "pneunet" else [])
    peak = float(np.asarray(case["pressure_pa"]).max())
    p = peak / 1e3
    failure = None
    if not complete:
        summary = load_summary(Path(path).parent)
        failure = summary.get("cases", {}).get(case.name, {}).get("failure", "incomplete")
        p = float(case["level_pa"]) / 1e3
    return {"path": str(path), "case": case.name, "p_kpa": p, "t_end": float(time[k]),
            "failure": failure, "p_last_kpa": float(np.asarray(case["pressure_pa"])[k].max()) / 1e3,
            "volume_ratio": float(np.asarray(case["cavity_volume_m3"])[k].sum()
                                  / np.asarray(case["cavity_volume_m3"])[0].sum()),
            "stretch": float(np.asarray(case["peak_stretch"])[: k + 1].max()),
            "hold_s": float(time[k] - time[int(np.flatnonzero(
                np.asarray(case["pressure_pa"]).max(axis=1) >= peak)[0])]),
            "mesh": f"{scene.mesh.max_size * 1e3:g} mm / {scene.mesh.min_layers} layers"
                    + ("" if scene.solver.deviatoric == "auto" else
                       f" / {scene.solver.deviatoric} strain"),
            "tets": model.tet_count, "u_mm": u * 1e3, "angle": float(tip_angles(case)[k]),
            "moving": (float("nan") if quasi else
                       path_len / max(float(np.linalg.norm(u)), 1e-300)),
            "quasi_static": quasi, "gaps": gaps, "scheme": scene.solver.deviatoric,
            "min_j": j, "min_j_t": float(time[j_at]), "pass_mm": depth * 1e3,
            "pass_where": where,
            "turn_back_mm": tip_motion(case, scene.clamp.length)["dz_turn_back_mm"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", nargs="+", help="level-case files (.npz) of finished runs")
    ap.add_argument("--window", type=float, default=0.1,
                    help="end of the hold over which the tip's remaining motion is summed [s]")
    ap.add_argument("--stride", type=int, default=10, help="pass-through every N-th frame")
    ap.add_argument("--note", default="", help="text appended under the checks")
    ap.add_argument("--no-md", action="store_true", help="print only")
    args = ap.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    rows = []
    for path in args.cases:
        rows.append(check_case(path, args.window, args.stride))
        print(rows[-1], flush=True)
    lines = [
        f"Command: `python tools/validate_hold.py {' '.join(args.cases)}` "
        f"({platform.machine()}, {platform.system()}). Level cases of the default finger "
        "(contact on, the scene's explicit solver and damping), each at the last frame of its "
        "hold at the peak pressure; a case with hold 'quasi-static' was solved by Newton at "
        "every frame, read at its last. Tip from the settled state; angle of the bottom centre "
        "line at the tip (from +x toward -z, unwrapped); still moving: the tip's path over "
        f"the last {args.window:g} s of the hold over |u| (0 at rest); min J and the deepest "
        "pass-through (a surface vertex inside a tet not its own) over the frames up to the "
        f"hold's end (pass-through: every {args.stride}th and the last).",
        "",
        "| case file | mesh | tets | p [kPa] | hold [s] | tip dx [mm] | tip dz [mm] | |u| [mm] "
        "| angle [deg] | tip z turned back [mm] | still moving | min J (t [s]) | "
        "pass-through [mm] | cavity volume / settled | peak stretch |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        u = r["u_mm"]
        hold = (f"failed (last frame t = {r['t_end']:.2f} s, {r['p_last_kpa']:.1f} kPa)"
                if r["failure"] is not None else
                "quasi-static" if r["quasi_static"] else f"{r['hold_s']:.2f}")
        lines.append(f"| {r['path']} | {r['mesh']} | {r['tets']:,} | {r['p_kpa']:.1f} | "
                     f"{hold} | {u[0]:+.2f} | {u[2]:+.2f} | {np.linalg.norm(u):.2f} | "
                     f"{r['angle']:.1f} | {r['turn_back_mm']:.1f} | "
                     f"{'-' if np.isnan(r['moving']) else format(r['moving'], '.4f')} | "
                     f"{r['min_j']:.3f} ({r['min_j_t']:.2f}) | {r['pass_mm']:.3f} | "
                     f"{r['volume_ratio']:.1f} | {r['stretch']:.2f} |")
    lines += ["", "Checks:", ""]
    for r in rows:
        if r["failure"] is not None:
            lines.append(f"- {r['path']} ({r['mesh']}, {r['p_kpa']:g} kPa): did not reach the "
                         f"hold: {r['failure']}")
    rows = [r for r in rows if r["failure"] is None]
    by_mesh: dict[str, list] = {}
    for r in rows:
        by_mesh.setdefault(r["mesh"], []).append(r)
    for mesh, rs in by_mesh.items():
        rs = sorted(rs, key=lambda r: r["p_kpa"])
        angles = [r["angle"] for r in rs]
        mono = all(a < b for a, b in zip(angles, angles[1:]))
        trend = (f"{'increases' if mono else 'does not increase'} monotonically with "
                 "pressure" if len(rs) > 1 else "one pressure")
        lines.append(f"- {mesh}: bending angle at the hold's end "
                     + " / ".join(f"{a:.1f}" for a in angles) + " deg at "
                     + " / ".join(f"{r['p_kpa']:g}" for r in rs)
                     + f" kPa: {trend}; no inverted element: "
                     + ("yes" if all(r["min_j"] > 0 for r in rs) else "no")
                     + "; deepest pass-through "
                     + f"{max(r['pass_mm'] for r in rs):.3f} mm.")
        for r in rs:
            if r["pass_where"]:
                lines.append(f"- {r['path']}: deepest pass-through at {r['pass_where']}.")
    for a in rows:
        for b in rows:
            if (a is b or a["p_kpa"] != b["p_kpa"] or a["tets"] <= b["tets"]
                    or a["scheme"] != b["scheme"]):
                continue
            d = float(np.linalg.norm(a["u_mm"] - b["u_mm"]) / np.linalg.norm(b["u_mm"]))
            mag = float(np.linalg.norm(a["u_mm"]) / np.linalg.norm(b["u_mm"]) - 1.0)
            lines.append(f"- {b['mesh']} -> {a['mesh']} at {a['p_kpa']:g} kPa: tip displacement "
                         f"changes by {d:.2%} (|u| {np.linalg.norm(b['u_mm']):.2f} -> "
                         f"{np.linalg.norm(a['u_mm']):.2f} mm, {mag:+.2%}; angle "
                         f"{b['angle']:.1f} -> {a['angle']:.1f} deg): within "
                         f"{TOLERANCE:.0%}: {'yes' if d <= TOLERANCE else 'no'}.")
    with_gaps = [r for r in rows if r["gaps"]]
    if with_gaps:
        count = len(with_gaps[0]["gaps"]) - 1
        lines += ["", "Contact at the same frames, gap by gap from the clamp (`ContactPenalty."
                  "pairs`): total force [mN] / force-weighted rest height z of the touching "
                  "vertices [mm] / touching vertices; 'other': pairs off the gaps' facing "
                  "faces.", "",
                  "| case file | p [kPa] | " + " | ".join(f"gap {g}" for g in range(count))
                  + " | other |", "|---|---|" + "---|" * (count + 1)]
        for r in with_gaps:
            cells = [f"{f * 1e3:.1f} / {z * 1e3:.2f} / {n}" if n else "-"
                     for f, z, n in r["gaps"][:-1]]
            f, _, n = r["gaps"][-1]
            cells.append(f"{f * 1e3:.1f} / {n}" if n else "-")
            lines.append(f"| {r['path']} | {r['p_kpa']:g} | " + " | ".join(cells) + " |")
    if args.note:
        lines += ["", args.note]
    body = "\n".join(lines)
    print(body)
    if not args.no_md:
        validation_md.write_section(SECTION, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
