"""What a sweep writes: ``results.csv``, ``best.json`` and PNG figures.

Every file is written to a temporary name in the output folder and renamed into place,
so a folder never holds a half-written result. Lengths in the files are millimetres
(``rmse_mm``, ``x_mm``); R^2 values are raw, one per target, never averaged.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np

from warpfinger.study.sweep import METHODS, SweepResult

__all__ = ["result_table", "best_summary", "write_report", "write_figures"]

FIGURES = ("r2_rmse_vs_k.png", "trajectory_best.png", "per_case_best.png")


def _atomic_bytes(path: Path, data: bytes) -> Path:
    from warpfinger.run.atomic import write_bytes

    return write_bytes(path, data)


def _num(v) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None


def _fmt(v) -> str:
    return "nan" if not math.isfinite(float(v)) else f"{float(v):.10g}"


def _set_text(result: SweepResult, subset):
    cand = result.data.candidates
    names = " ".join(cand.names[c] for c in subset)
    x = " ".join("" if not math.isfinite(cand.x[c]) else f"{cand.x[c] * 1e3:.4g}" for c in subset)
    return names, x


def result_table(result: SweepResult) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of results.csv: one row per method x k x protocol x target."""
    d = result.data
    header = ["method", "k", "protocol", "target", "sites", "x_mm", "r2", "rmse_mm",
              "r2_worst_case", "worst_case", "selection_score", "selected_by", "alpha"]
    for name in d.case_names:
        header += [f"r2:{name}", f"rmse_mm:{name}"]
    rows = []
    for s in result.sets:
        names, x = _set_text(result, s.subset)
        for p in result.protocols:
            sc = s.scores[p]
            for t, target in enumerate(d.target_names):
                case_r2 = sc.case_r2[0, :, t]
                finite = np.where(np.isfinite(case_r2), case_r2, np.inf)
                worst = int(np.argmin(finite))
                row = [s.method, str(s.k), p, target, names, x, _fmt(sc.r2[0, t]),
                       _fmt(sc.rmse[0, t] * 1e3), _fmt(case_r2[worst]),
                       d.case_names[sc.scored[worst]], _fmt(s.selection_score),
                       f"{result.select_by}/{result.select_target}",
                       ";".join(f"{a:.1e}" for a in sc.alpha[0, :, t])]
                per = {c: (sc.case_r2[0, i, t], sc.case_rmse[0, i, t] * 1e3)
                       for i, c in enumerate(sc.scored)}
                for c in range(len(d.case_names)):
                    row += [_fmt(per[c][0]), _fmt(per[c][1])] if c in per else ["", ""]
                rows.append(row)
    return header, rows


def _scores_json(result: SweepResult, s) -> dict:
    d = result.data
    out = {}
    for p in result.protocols:
        sc = s.scores[p]
        out[p] = {
            "r2": {t: _num(sc.r2[0, i]) for i, t in enumerate(d.target_names)},
            "rmse_mm": {t: _num(sc.rmse[0, i] * 1e3) for i, t in enumerate(d.target_names)},
            "per_case": {d.case_names[c]: {
                "r2": {t: _num(sc.case_r2[0, j, i]) for i, t in enumerate(d.target_names)},
                "rmse_mm": {t: _num(sc.case_rmse[0, j, i] * 1e3)
                            for i, t in enumerate(d.target_names)}}
                for j, c in enumerate(sc.scored)},
        }
    return out


def _set_json(result: SweepResult, s) -> dict:
    cand = result.data.candidates
    return {"sites": [cand.names[c] for c in s.subset],
            "x_mm": [_num(cand.x[c] * 1e3) for c in s.subset],
            "selection_score": _num(s.selection_score), "protocols": _scores_json(result, s)}


def best_summary(result: SweepResult, extra: dict | None = None) -> dict:
    """The content of best.json: per method and k the set and its scores, the minimal k,
    the gap of greedy and QR to exhaustive, the paper's points, and the best readout."""
    d, ev = result.data, result.evaluator
    methods = {}
    for m in METHODS:
        sets = [s for s in result.sets if s.method == m]
        if not sets:
            continue
        exh = {s.k: s.selection_score for s in result.sets if s.method == "exhaustive"}
        methods[m] = {
            "k": {str(s.k): _set_json(result, s) for s in sets},
            "minimal_k": {p: result.minimal_k(m, p) for p in result.protocols},
            "gap_to_exhaustive": {str(s.k): _num(exh[s.k] - s.selection_score)
                                  for s in sets if s.k in exh and m != "exhaustive"} or None,
        }
    paper = [s for s in result.sets if s.method == "paper-points"]
    best = result.best()
    model = ev.readout(best.subset)
    unit = d.sensor_unit
    cand = d.candidates
    readout = {
        "fitted_on": [d.case_names[c] for c in ev.pool],
        "alpha_from": "leave-one-run-out" if len(ev.pool) > 1 else "blocks in time",
        "degree": ev.degree,
        "alpha": {t: _num(model["alpha"][i]) for i, t in enumerate(d.target_names)},
        "intercept_mm": {t: _num(model["intercept"][i] * 1e3)
                         for i, t in enumerate(d.target_names)},
    }
    if ev.degree == 1:
        readout[f"weights_mm_per_{unit}"] = {
            cand.names[c]: {t: _num(model["weights"][j, i] * 1e3)
                            for i, t in enumerate(d.target_names)}
            for j, c in enumerate(best.subset)}
    else:
        readout["weights_mm_standardised"] = np.round(model["weights"] * 1e3, 12).tolist()
        readout["standardisation"] = {cand.names[c]: {"shift": _num(ev.shift[c]),
                                                      "scale": _num(ev.scale[c])}
                                      for c in best.subset}
    summary = {
        "sensor": {"kind": d.sensor_kind, "unit": unit,
                   "candidates": [{"name": n, "x_mm": _num(x * 1e3)}
                                  for n, x, ok in zip(cand.names, cand.x, cand.searchable) if ok],
                   "dropped": list(cand.dropped)},
        "cases": [{"name": n, "kind": k, "level_kpa": _num(lv / 1e3), "frames": int(t.size)}
                  for n, k, lv, t in zip(d.case_names, d.case_kinds, d.case_levels, d.times)],
        "targets": list(d.target_names), "protocols": list(result.protocols),
        "select_by": result.select_by, "select_target": result.select_target,
        "target_r2": result.target_r2, "degree": ev.degree,
        "methods": methods,
        "paper_points": _set_json(result, paper[0]) if paper else None,
        "best": {"method": best.method, "k": best.k, **_set_json(result, best),
                 "readout": readout},
        "notes": list(result.notes), "seconds": round(result.seconds, 3),
    }
    if extra:
        summary.update(extra)
    return summary


def write_report(result: SweepResult, out_dir, *, extra: dict | None = None,
                 figures: bool = True) -> list[Path]:
    """Write results.csv, best.json and (unless ``figures`` is False) the PNG figures."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    header, rows = result_table(result)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    paths = [_atomic_bytes(out / "results.csv", buf.getvalue().encode()),
             _atomic_bytes(out / "best.json",
                           (json.dumps(best_summary(result, extra), indent=2) + "\n").encode())]
    if figures:
        paths += write_figures(result, out)
    return paths


# --- Figures ------------------------------------------------------------------------------

_STYLE = {"exhaustive": ("C0", "o"), "greedy": ("C1", "s"), "qr": ("C2", "^"),
          "paper-points": ("k", "*")}
_LINES = ("-", "--", ":")


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return _atomic_bytes(path, buf.getvalue())


def write_figures(result: SweepResult, out_dir) -> list[Path]:
    """R^2 and RMSE against k per method; measured against predicted tip trajectory of the
    best set (as the paper's Fig. 6); R^2 and RMSE per case (as its Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    paths = [_figure_vs_k(plt, result, out / FIGURES[0]),
             _figure_trajectory(plt, result, out / FIGURES[1]),
             _figure_per_case(plt, result, out / FIGURES[2])]
    return paths


def _figure_vs_k(plt, result, path):
    d, prots = result.data, result.protocols
    fig, axes = plt.subplots(2, len(prots), figsize=(4.2 * len(prots), 6.5), squeeze=False)
    for j, p in enumerate(prots):
        for m in list(METHODS) + ["paper-points"]:
            sets = sorted((s for s in result.sets if s.method == m), key=lambda s: s.k)
            if not sets:
                continue
            colour, marker = _STYLE[m]
            ks = [s.k for s in sets]
            for t, target in enumerate(d.target_names):
                r2 = [s.scores[p].r2[0, t] for s in sets]
                rm = [s.scores[p].rmse[0, t] * 1e3 for s in sets]
                style = dict(color=colour, marker=marker, ls=_LINES[t % 3],
                             label=f"{m} {target}")
                axes[0, j].plot(ks, r2, **style)
                axes[1, j].plot(ks, rm, **style)
        axes[0, j].axhline(result.target_r2, color="0.6", lw=0.8)
        lo = np.nanmin([s.scores[p].r2[0].min() for s in result.sets] + [result.target_r2])
        axes[0, j].set_ylim(max(float(lo), -0.5) - 0.02, 1.005)
        axes[0, j].set_title(f"{p}")
        axes[1, j].set_yscale("log")
        for ax in axes[:, j]:
            ax.set_xticks(sorted({s.k for s in result.sets}))
        axes[1, j].set_xlabel("sensor count k")
        axes[0, j].set_ylabel("R^2")
        axes[1, j].set_ylabel("RMSE [mm]")
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle(f"{d.sensor_kind} sensors: best set per k (selected by {result.select_by})")
    fig.tight_layout()
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def _figure_trajectory(plt, result, path):
    d, ev, best = result.data, result.evaluator, result.best()
    preds = {p: ev.predict(best.subset, p) for p in result.protocols}
    nt = len(d.target_names)
    fig, axes = plt.subplots(len(d.case_names), nt, figsize=(5.0 * nt, 2.2 * len(d.case_names)),
                             squeeze=False, sharex="row")
    for c, name in enumerate(d.case_names):
        for t, target in enumerate(d.target_names):
            ax = axes[c, t]
            ax.plot(d.times[c], d.targets[c][:, t] * 1e3, color="k", lw=2.0, label="measured")
            for i, p in enumerate(result.protocols):
                if c in preds[p]:
                    ax.plot(d.times[c], preds[p][c][:, t] * 1e3, ls=_LINES[i % 3], lw=1.2,
                            label=f"predicted ({p})")
            ax.set_title(f"{name}: tip {target}", fontsize=9)
            ax.set_ylabel("mm")
        axes[c, 0].legend(fontsize=7)
    for t in range(nt):
        axes[-1, t].set_xlabel("time [s]")
    names = ", ".join(d.candidates.names[c] for c in best.subset)
    fig.suptitle(f"best set ({best.method}, k = {best.k}): {names}")
    fig.tight_layout()
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)


def _figure_per_case(plt, result, path):
    d, best = result.data, result.best()
    nt, prots = len(d.target_names), result.protocols
    fig, axes = plt.subplots(2, nt, figsize=(5.0 * nt, 6.0), squeeze=False)
    width = 0.8 / len(prots)
    labels = [n if not math.isfinite(lv) else f"{n}\n{lv / 1e3:g} kPa"
              for n, lv in zip(d.case_names, d.case_levels)]
    for t, target in enumerate(d.target_names):
        for i, p in enumerate(prots):
            sc = best.scores[p]
            xs = np.array(sc.scored) + (i - (len(prots) - 1) / 2) * width
            axes[0, t].bar(xs, np.clip(sc.case_r2[0, :, t], -1.0, None), width, label=p)
            axes[1, t].bar(xs, sc.case_rmse[0, :, t] * 1e3, width, label=p)
        for ax in axes[:, t]:
            ax.set_xticks(range(len(labels)), labels, fontsize=8)
        axes[0, t].set_ylim(-1.0, 1.02)
        axes[0, t].axhline(result.target_r2, color="0.6", lw=0.8)
        axes[0, t].set_title(f"tip {target}: R^2 per case (clipped at -1)")
        axes[1, t].set_title(f"tip {target}: RMSE per case [mm]")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    try:
        return _save(fig, path)
    finally:
        plt.close(fig)
