"""``DIR/report.md`` of ``warpfinger reproduce``, and its PNG figures (matplotlib).

The report states every claim of the paper (docs/paper.md) that the study checks, with its
number and PASS / FAIL, then the tables and figures behind them. All numbers come from
the study's ``study.json`` (:func:`warpfinger.study.reproduce.study_json`); the figures also
read the case files and the readouts' predictions. Files are written to a temporary
name and renamed into place.
"""

from __future__ import annotations

import io
import math
from pathlib import Path

import numpy as np

__all__ = ["FIGURES", "write_report", "report_markdown"]

FIGURES = {"deformed": "fig3_deformed.png", "tip": "fig6_tip.png", "scores": "fig7_scores.png",
           "noise": "noise.png", "substrate": "substrate.png"}
"""Figure files in ``DIR/figures``."""
_PROTOCOL_NAMES = {"paper": "paper (in sample)", "lopo": "leave one pressure out",
                   "heldout-schedule": "held-out random schedule"}


def _publish(path: Path, data: bytes) -> Path:
    from warpfinger.run.atomic import write_bytes

    return write_bytes(path, data)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return _publish(path, buf.getvalue())


def _levels(cases):
    return [c for c in cases if c.kind == "level"]


def _hold_frame(case) -> int:
    """The last frame at the case's peak pressure (the end of the hold)."""
    p = np.asarray(case["pressure_pa"]).max(axis=1)
    return int(np.flatnonzero(p >= p.max() - 1e-9)[-1])


# --- Figures -------------------------------------------------------------------------------

def _side_view(ax, case, frame: int, vmax: float, cmap) -> None:
    """The outer surface at ``frame`` seen from -y (the x-z plane), nearest faces drawn last,
    coloured by displacement from the settled state [mm]."""
    from matplotlib.collections import PolyCollection

    pts = np.asarray(case["surface_points_m"][frame], np.float64) * 1e3
    settled = np.asarray(case["surface_points_m"][0], np.float64) * 1e3
    faces = np.asarray(case["surface_faces"])
    cavity = np.asarray(case.arrays.get("surface_face_cavity", np.full(len(faces), -1)))
    faces = faces[cavity < 0]
    disp = np.linalg.norm(pts - settled, axis=1)[faces].mean(axis=1)
    order = np.argsort(-pts[faces][:, :, 1].mean(axis=1))
    tri = pts[faces[order]][:, :, [0, 2]]
    ax.add_collection(PolyCollection(tri, facecolors=cmap(disp[order] / vmax),
                                     edgecolors="face", linewidths=0.2))
    line = np.asarray(case["settled_bottom_line_m"]) * 1e3
    ax.plot(line[:, 0], line[:, 2], "--", color="0.4", lw=1.0, label="settled bottom line")
    tip = np.asarray(case["tip_m"][: frame + 1]) * 1e3
    ax.plot(tip[:, 0], tip[:, 2], color="tab:orange", lw=1.2, label="tip path")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("x [mm]")


def figure_deformed(cases, path: Path) -> Path:
    """Side views at the end of the hold of each level case (as the paper's Fig. 3d-f)."""
    import matplotlib
    import matplotlib.pyplot as plt

    levels = _levels(cases)
    frames = [_hold_frame(c) for c in levels]
    vmax = max(float(np.linalg.norm(np.asarray(c["surface_points_m"][f], np.float64)
                                    - c["surface_points_m"][0], axis=1).max()) * 1e3
               for c, f in zip(levels, frames)) or 1.0
    cmap = matplotlib.colormaps["viridis"]
    fig, axes = plt.subplots(1, len(levels), figsize=(4.6 * len(levels), 4.4), squeeze=False)
    for ax, case, frame in zip(axes[0], levels, frames):
        _side_view(ax, case, frame, vmax, cmap)
        p = float(np.asarray(case["pressure_pa"])[frame].max()) / 1e3
        d = (np.asarray(case["tip_m"][frame]) - case["settled_tip_m"]) * 1e3
        ax.set_title(f"{p:g} kPa, t = {case.time[frame]:.2f} s\ntip x {d[0]:+.1f}, "
                     f"z {d[2]:+.1f} mm", fontsize=9)
    axes[0, 0].set_ylabel("z [mm]")
    axes[0, 0].legend(fontsize=7, loc="lower left")
    sm = matplotlib.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes[0].tolist(), shrink=0.8, label="displacement from settled [mm]")
    return _save(fig, path)


def figure_tip(cases, readouts: dict, path: Path) -> Path:
    """Measured (simulated) against predicted tip trajectory, points 2-5 (as Fig. 6)."""
    import matplotlib.pyplot as plt

    targets = ("x", "z")
    fig, axes = plt.subplots(len(cases), 2, figsize=(10.0, 2.3 * len(cases)), squeeze=False)
    for row, case in enumerate(cases):
        held = "lopo" if case.kind == "level" else "heldout-schedule"
        lines = [("deflection", "paper", "-", "C0"), ("deflection", held, ":", "C0"),
                 ("bend", "paper", "-", "C3"), ("bend", held, ":", "C3")]
        for col, target in enumerate(targets):
            ax = axes[row, col]
            ax.plot(case.time, case.tip_displacement[:, 2 * col] * 1e3, color="k", lw=2.2,
                    label="simulated tip")
            for kind, protocol, ls, colour in lines:
                pred = readouts[kind]["predictions"][protocol].get(case.name)
                if pred is not None:
                    ax.plot(case.time, pred[:, col] * 1e3, ls=ls, color=colour, lw=1.2,
                            label=f"{kind}, {protocol}")
            ax.set_title(f"{case.name}: tip {target}", fontsize=9)
            ax.set_ylabel("mm")
        axes[row, 0].legend(fontsize=6, ncol=2)
    for col in range(2):
        axes[-1, col].set_xlabel("time [s]")
    fig.suptitle("tip from the paper's points 2-5 (dotted: held out)", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def figure_scores(summary: dict, path: Path) -> Path:
    """R^2 and RMSE per pressure, paper and lopo protocols, both sensor kinds (as Fig. 7)."""
    import matplotlib.pyplot as plt

    levels = [c["name"] for c in summary["scene"]["cases"] if c["kind"] == "level"]
    bars = [(k, p) for k in ("deflection", "bend") for p in ("paper", "lopo")]
    fig, axes = plt.subplots(2, 2, figsize=(10.0, 6.0), squeeze=False)
    width = 0.8 / len(bars)
    for col, target in enumerate(("x", "z")):
        for i, (kind, protocol) in enumerate(bars):
            per = summary["readouts"][kind]["protocols"][protocol]["per_case"]
            xs = np.arange(len(levels)) + (i - (len(bars) - 1) / 2) * width
            axes[0, col].bar(xs, [max(per[c]["r2"][target], -1.0) for c in levels], width,
                             label=f"{kind}, {protocol}")
            axes[1, col].bar(xs, [per[c]["rmse_mm"][target] for c in levels], width)
        for ax in axes[:, col]:
            ax.set_xticks(range(len(levels)), levels)
        axes[0, col].axhline(summary["target_r2"], color="0.5", lw=0.8)
        lo = min(max(summary["readouts"][k]["protocols"][p]["per_case"][c]["r2"][target], -1.0)
                 for k, p in bars for c in levels)
        axes[0, col].set_ylim(min(lo, summary["target_r2"]) - 0.01, 1.002)
        axes[0, col].set_title(f"tip {target}: R^2 per pressure (clipped at -1)", fontsize=9)
        axes[1, col].set_title(f"tip {target}: RMSE per pressure [mm]", fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def figure_noise(summary: dict, path: Path) -> Path:
    """R^2 of tip z against bend-sensor noise, one line per pressure (paper protocol)."""
    import matplotlib.pyplot as plt

    rows = [r for r in summary["noise"] if r["quantum_deg"] == 0]
    levels = [c["name"] for c in summary["scene"]["cases"] if c["kind"] == "level"]
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for c in levels:
        ax.plot([r["std_deg"] for r in rows], [r["paper"][c]["r2"]["z"] for r in rows],
                marker="o", label=c)
    ax.axhline(summary["target_r2"], color="0.5", lw=0.8)
    ax.set_xlabel("bend-sensor noise std [deg]")
    ax.set_ylabel("R^2 of tip z (paper protocol)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def figure_substrate(base_cases, variant_cases, path: Path) -> Path:
    """Tip paths (x-z displacement) of each level case without and with substrates."""
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for i, (a, b) in enumerate(zip(_levels(base_cases), _levels(variant_cases))):
        for case, ls, tag in ((a, "-", "bare"), (b, "--", "substrate")):
            d = case.tip_displacement * 1e3
            ax.plot(d[:, 0], d[:, 2], ls=ls, color=f"C{i}", label=f"{case.name} {tag}")
    ax.set_xlabel("tip x displacement [mm]")
    ax.set_ylabel("tip z displacement [mm]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


# --- Markdown ------------------------------------------------------------------------------

def _f(v, digits: int = 4) -> str:
    return "nan" if v is None or not math.isfinite(float(v)) else f"{float(v):.{digits}f}"


def _claims_table(rows: list[dict]) -> list[str]:
    out = ["| id | claim | measured | rule | status |", "|---|---|---|---|---|"]
    out += [f"| {r['id']} | {r['claim']} | {r['measured']} | {r['rule']} | **{r['status']}** |"
            for r in rows]
    return out


def _setup(summary: dict) -> list[str]:
    sc = summary["scene"]
    cases = ", ".join(f"{c['name']} ({c['frames']} frames, {c['duration_s']:g} s)"
                      for c in sc["cases"])
    reused = ", ".join(sc["reused"]) or "none"
    return [
        f"Command: `{summary['command']}`" + (" (quick: the coarse mesh, the same schedules)"
                                              if summary["quick"] else ""),
        "",
        f"- Finger: the default PneuNet (docs/geometry.md), {sc['tet_count']:,} tets / "
        f"{sc['node_count']:,} nodes (grid spacing {sc['max_size_mm']:g} mm, at least "
        f"{sc['min_layers']} element(s) through the walls), wall contact "
        f"{'on' if sc['contact'] else 'off'}, device {sc['device']}.",
        f"- Cases: {cases}. Level cases: ramp {sc['ramp_s']:g} s, hold {sc['hold_s']:g} s, "
        f"release {sc['release_s']:g} s; the random schedule (seed {sc['random_seed']}) is "
        "held out of every fit except its own in-sample one.",
        f"- Reused case files: {reused}. Wall time {summary['seconds']:.0f} s ("
        + ", ".join(f"{k} {v:.0f} s" for k, v in sc["seconds"].items()) + ").",
        "- R^2 = 1 - SSE / SST about the scored series' own mean, per target (never "
        "averaged); RMSE in mm. In sample (paper protocol, ridge with an intercept) R^2 lies "
        "in [0, 1]; held out it is at most 1 and can be negative. docs/method.md has the "
        "equations.",
    ]


def _readout_table(summary: dict) -> list[str]:
    out = ["| sensors | protocol | case | R^2 x | R^2 z | RMSE x [mm] | RMSE z [mm] |",
           "|---|---|---|---|---|---|---|"]
    for kind, readout in summary["readouts"].items():
        for protocol, sc in readout["protocols"].items():
            for case, v in sc["per_case"].items():
                out.append(f"| {kind} | {protocol} | {case} | {_f(v['r2']['x'])} | "
                           f"{_f(v['r2']['z'])} | {_f(v['rmse_mm']['x'], 3)} | "
                           f"{_f(v['rmse_mm']['z'], 3)} |")
            out.append(f"| {kind} | {protocol} | **pooled** | {_f(sc['r2']['x'])} | "
                       f"{_f(sc['r2']['z'])} | {_f(sc['rmse_mm']['x'], 3)} | "
                       f"{_f(sc['rmse_mm']['z'], 3)} |")
    return out


def _sweep_table(sweep: dict) -> list[str]:
    protocols = sweep["protocols"]
    head = "| method | k | sites | " + " | ".join(f"{p} R^2 x / z" for p in protocols) + " |"
    out = [head, "|---|---|---|" + "---|" * len(protocols)]
    entries = [(m, k, item) for m, entry in sweep["methods"].items()
               for k, item in entry["k"].items()]
    if sweep.get("paper_points"):
        entries.append(("paper points 2-5", "4", sweep["paper_points"]))
    for method, k, item in entries:
        cells = [f"{_f(item['protocols'][p]['r2']['x'])} / {_f(item['protocols'][p]['r2']['z'])}"
                 for p in protocols]
        out.append(f"| {method} | {k} | {', '.join(item['sites'])} | " + " | ".join(cells) + " |")
    return out


def _max_k(sweep: dict) -> int:
    return max(int(k) for entry in sweep["methods"].values() for k in entry["k"])


def _sweep_section(summary: dict) -> list[str]:
    out = []
    for kind, sweep in summary["sweeps"].items():
        exh = sweep["methods"]["exhaustive"]
        best = sweep["best"]
        out += [f"### {kind} sensors", "",
                f"Selected by the worst target's pooled R^2 under `{sweep['select_by']}`; "
                f"minimal k reaching {sweep['target_r2']} (both targets), exhaustive: "
                + ", ".join(f"{p} {exh['minimal_k'][p] or f'none up to {_max_k(sweep)}'}"
                            for p in sweep["protocols"])
                + f". Best set: {best['method']} k = {best['k']} ({', '.join(best['sites'])}, "
                f"x = {', '.join(_f(x, 1) for x in best['x_mm'])} mm). Files: "
                f"`{sweep['folder']}/` (results.csv, best.json, sweep.rrd).", "",
                f"![R^2 and RMSE against sensor count, {kind}]({sweep['folder']}/"
                "r2_rmse_vs_k.png)", ""]
        out += _sweep_table(sweep) + [""]
    return out


def _noise_table(summary: dict) -> list[str]:
    levels = [c["name"] for c in summary["scene"]["cases"] if c["kind"] == "level"]
    out = ["| noise std [deg] | step [deg] | " + " | ".join(
        f"{c} paper / lopo" for c in levels) + " |", "|---|---|" + "---|" * len(levels)]
    for r in summary["noise"]:
        out.append(f"| {r['std_deg']:g} | {r['quantum_deg']:g} | " + " | ".join(
            f"{_f(r['paper'][c]['r2']['z'])} / {_f(r['lopo'][c]['r2']['z'])}"
            for c in levels) + " |")
    return out


def _substrate_section(summary: dict) -> list[str]:
    var = summary["substrate"]
    if var is None:
        note = next(c["measured"] for c in summary["claims"] if c["id"] == "4")
        return [f"The variant was not simulated ({note})."]
    out = [f"Same study with `--set substrate.enabled=true` (folder `substrate/`). "
           f"![tip paths without and with substrates](figures/{FIGURES['substrate']})", "",
           "| case | peak tip angle [deg] | peak tip displacement [mm] | bottom-face peak "
           "strain | paper R^2 z, deflection | lopo R^2 z, deflection |",
           "|---|---|---|---|---|---|"]
    for case, a in summary["motion"].items():
        b = var["motion"][case]
        ra = summary["readouts"]["deflection"]["protocols"]
        rb = var["readouts"]["deflection"]["protocols"]
        lopo = (f"{_f(ra['lopo']['per_case'][case]['r2']['z'])} -> "
                f"{_f(rb['lopo']['per_case'][case]['r2']['z'])}"
                if case in ra["lopo"]["per_case"] else "")
        out.append(f"| {case} | {a['peak_angle_deg']:.1f} -> {b['peak_angle_deg']:.1f} | "
                   f"{a['peak_displacement_mm']:.1f} -> {b['peak_displacement_mm']:.1f} | "
                   f"{a['peak_bottom_strain']:.4f} -> {b['peak_bottom_strain']:.4f} | "
                   f"{_f(ra['paper']['per_case'][case]['r2']['z'])} -> "
                   f"{_f(rb['paper']['per_case'][case]['r2']['z'])} | {lopo} |")
    return out


def _weights(values, digits: int = 2) -> str:
    return ", ".join(f"{v:+.{digits}f}" for v in values)


def _beam_section(summary: dict) -> list[str]:
    """Claim 1: fitted deflection weights of points 2-5 beside the beam equation's."""
    beam = summary.get("beam")
    if not beam:
        return ["No level case: claim 1 was not checked."]
    th = beam["theory"]
    out = [f"Points 2-5 at s = {', '.join(_f(p, 1) for p in beam['positions_mm'])} mm from the "
           f"clamp edge (h = {_f(beam['h_mm'], 1)} mm, free length "
           f"{_f(beam['free_length_mm'], 1)} mm). `EI w'''' = q` by the backward fourth "
           "difference gives `w_tip = -w2 + 4 w3 - 6 w4 + 4 w5 + h^4 q / EI` "
           f"(weights {_weights(th['fd'], 0)}); the clamp-constrained polynomial through the "
           f"four points gives ({_weights(th['polynomial'])}). Fitted: least squares of tip z on "
           "the four z deflections of the case's frames (intercept, no penalty). The "
           "condition number is that of the standardised readings: where it is large the frames "
           "hold almost one shape, many weight vectors predict the tip equally well, and the "
           "weights' difference matters only as the gap between the two predictions (its RMS).",
           "",
           "| case | peak tip z [mm] | peak tip angle [deg] | fitted w2..w5 | fitted - beam | "
           "condition | R^2 z fitted / beam / polynomial | RMSE z beam [mm] | gap RMS [mm] |",
           "|---|---|---|---|---|---|---|---|---|"]
    for name, c in beam["cases"].items():
        mark = " (small deflection)" if name == beam["small"] else ""
        out.append(f"| {name}{mark} | {_f(c['peak_tip_z_mm'], 2)} | {_f(c['peak_angle_deg'], 1)}"
                   f" | {_weights(c['fitted'])} | {_weights(c['difference'])} | "
                   f"{c['condition']:.3g} | {_f(c['fitted_r2'])} / {_f(c['fd_r2'])} / "
                   f"{_f(c['polynomial_r2'])} | {_f(c['fd_rmse_mm'], 3)} | "
                   f"{_f(c['difference_rms_mm'], 3)} |")
    out += ["", "What the four deflections cannot see, at each case's peak deflection:", "",
            "| case | load term h^4 q/EI [mm] | as q/EI [1/m^3] | root curvature [1/m]: "
            "measured / implied by the clamp polynomial |", "|---|---|---|---|"]
    for name, c in beam["cases"].items():
        out.append(f"| {name} | {_f(c['load_term_mm'], 3)} | {c['load_q_over_ei_per_m3']:.3g} | "
                   f"{_f(c['root_curvature_per_m'], 3)} / "
                   f"{_f(c['root_curvature_polynomial_per_m'], 3)} |")
    cases = list(beam["cases"].values())
    first, last = cases[0], cases[-1]
    out += ["", "The load term is the part of the tip the weighted sum misses (no deflection "
            "sensor sees a distributed load); the curvature at the clamp edge enters the tip "
            "through `integral (L_f - s) kappa ds` with the longest lever arm and has no sensor. "
            "The theory is linear, for small rotations: from the lowest level to the highest the "
            f"peak tip angle goes from {_f(first['peak_angle_deg'], 1)} to "
            f"{_f(last['peak_angle_deg'], 1)} deg, and the beam weights' tip RMSE from "
            f"{_f(first['fd_rmse_mm'], 3)} to {_f(last['fd_rmse_mm'], 3)} mm (R^2 "
            f"{_f(first['fd_r2'])} to {_f(last['fd_r2'])})."]
    return out


def _commands(summary: dict) -> list[str]:
    cmd = summary["command"] or "warpfinger reproduce --out DIR"
    return ["```bash", f"{cmd}        # this report, study.json and every figure",
            "warpfinger sweep DIR/run --out DIR/sweep_deflection              # the sweep alone",
            "warpfinger sweep DIR/run --sensor bend --out DIR/sweep_bend",
            "warpfinger sweep DIR/run --sensor bend --noise-std 0.2 --seed 0  # one noise row",
            "warpfinger export DIR/run --usd DIR/usd --rrd DIR/run.rrd         # viewer files",
            "```", "", "Running the same command again into the same folder reuses its "
            "finished case files (same scene and mesh only) and recomputes the rest."]


def report_markdown(summary: dict) -> str:
    """The text of ``report.md``."""
    fig = {k: f"figures/{v}" for k, v in FIGURES.items()}
    lines = ["# The paper's study, reproduced", "",
             "Ochieze, Liu and Sun, \"Distributed Sensing Enabled Embodied Intelligence for "
             "Soft Finger Manipulation\", *Actuators* 14(7), 348 (2025): the tip of a PneuNet "
             "finger as a linear readout of four sensors on its bottom face.", "",
             "## Claims", ""] + _claims_table(summary["claims"]) + [
             "", "## Setup", ""] + _setup(summary) + [
             "", "## Deformed shapes (paper Fig. 3d-f)", "",
             f"![deformed finger at the end of each hold]({fig['deformed']})", "",
             "## The tip from points 2-5 (paper Fig. 6 and 7)", "",
             "Deflection: z displacement of the material points 2-5 (the paper's simulation); "
             "bend: 10 mm bend sensors centred on them (its experiment). Targets: tip x and z "
             "displacement from the settled state.", "",
             f"![measured against predicted tip]({fig['tip']})", "",
             f"![R^2 and RMSE per pressure]({fig['scores']})", ""] + _readout_table(summary) + [
             "", "## Claim 1: beam-theory weights", ""] + _beam_section(summary) + [
             "", "## Held out: the honest gap", "",
             "The paper fitted and scored each readout on the same series. `lopo` fits on two "
             "pressures and scores the third; `heldout-schedule` fits on the three level "
             "runs and scores the random schedule, which none of them saw. The claims table "
             "gives the gap; the readout table above, every number.", "",
             "## Sensor count and placement (sweep)", ""] + _sweep_section(summary) + [
             "## Sensor noise", "",
             f"Bend sensors at points 2-5 with Gaussian noise (seed {summary['noise_seed']}) "
             "and quantisation, tip z R^2 per pressure.", "",
             f"![R^2 against bend-sensor noise]({fig['noise']})", ""] + _noise_table(summary) + [
             "", "## With bend-sensor substrates (paper finding 4)", ""] + _substrate_section(
                 summary) + [
             "", "## Checks", ""] + _claims_table(summary["checks"]) + [
             "", "## Regenerating these numbers", ""] + _commands(summary)
    return "\n".join(lines) + "\n"


def write_report(out: Path, summary: dict, base, variant=None) -> list[Path]:
    """Write ``out/figures/*.png`` and ``out/report.md``; return the paths."""
    import matplotlib

    matplotlib.use("Agg")
    figures = Path(out) / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    paths = [figure_deformed(base.cases, figures / FIGURES["deformed"]),
             figure_tip(base.cases, base.numbers["readouts"], figures / FIGURES["tip"]),
             figure_scores(summary, figures / FIGURES["scores"]),
             figure_noise(summary, figures / FIGURES["noise"])]
    if variant is not None:
        paths.append(figure_substrate(base.cases, variant.cases, figures / FIGURES["substrate"]))
    paths.append(_publish(Path(out) / "report.md", report_markdown(summary).encode()))
    return paths
