"""What a design study writes: ``designs.csv``, ``best.json``, PNG figures and ``report.md``.

All from the designs' records (``designs/<id>/design.json``), so the report of a study
that was interrupted and resumed is that of one that never stopped. Numbers in the CSV
are written in full precision (``repr``), so two runs of one study compare bit for bit;
lengths are mm, angles deg, R^2 the worst of the tip targets on the held-out schedule.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

__all__ = ["design_table", "best_designs", "write_report", "FIGURES"]

FIGURES = ("r2_vs_k.png", "front.png", "effects.png")


def _num(v) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else repr(v)


def _ok(records) -> list[dict]:
    return [r for r in records if r["status"] == "ok"]


def _levels(records) -> list[str]:
    names = []
    for r in _ok(records):
        for name in r["metrics"]["motion"]:
            if name not in names:
                names.append(name)
    return sorted(names)


def _max_k(records) -> int:
    return max((r["metrics"]["max_k"] for r in _ok(records)), default=0)


def _r2(record, k) -> float | None:
    entry = record["metrics"]["k"].get(str(k))
    return None if entry is None else entry["r2_heldout"]


def _reach(record) -> float | None:
    """Peak tip displacement at the highest level [mm]."""
    motion = record["metrics"].get("motion") or {}
    return motion[max(motion)]["peak_tip_mm"] if motion else None


def min_k_text(record) -> str:
    """The least k reaching the target, or ``none up to K``."""
    m = record["metrics"]
    return str(m["min_k"]) if m["min_k"] is not None else f"none up to {m['max_k']}"


def design_table(records: list[dict], keys: list[str]) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of designs.csv, one row per design in id order."""
    levels, kmax = _levels(records), _max_k(records)
    header = ["id", "status", *keys, "node_count", "tet_count"]
    header += [f"{q}:{c}" for c in levels for q in ("peak_tip_mm", "peak_angle_deg")]
    for k in range(1, kmax + 1):
        header += [f"r2_heldout_k{k}", f"sites_mm_k{k}"]
    header += ["min_k", "wall_s", "message"]
    rows = []
    for r in sorted(records, key=lambda r: r["id"]):
        row = [r["id"], r["status"], *(json.dumps(r["values"].get(k)) for k in keys)]
        m = r["metrics"] if r["status"] == "ok" else None
        row += [str(m["node_count"]), str(m["tet_count"])] if m else ["", ""]
        for c in levels:
            mo = m["motion"].get(c) if m else None
            row += [_num(mo["peak_tip_mm"]), _num(mo["peak_angle_deg"])] if mo else ["", ""]
        for k in range(1, kmax + 1):
            entry = m["k"].get(str(k)) if m else None
            row += ([_num(entry["r2_heldout"]), " ".join(f"{x:.6g}" for x in entry["sites_mm"])]
                    if entry else ["", ""])
        row += [min_k_text(r) if m else "", _num(r.get("wall_s")), r.get("message", "")]
        rows.append(row)
    return header, rows


def best_designs(records: list[dict], target_r2: float) -> dict:
    """best.json: per k the design with the highest held-out R^2, and the design that
    reaches ``target_r2`` with the fewest sensors (highest R^2 there), or null."""
    ok = _ok(records)

    def entry(r, k):
        e = r["metrics"]["k"][str(k)]
        return {"id": r["id"], "values": r["values"], "r2_heldout": e["r2_heldout"],
                "sites_mm": e["sites_mm"], "method": e["method"], "peak_tip_mm": _reach(r)}

    per_k = {}
    for k in range(1, _max_k(records) + 1):
        scored = [r for r in ok if _r2(r, k) is not None]
        if scored:
            per_k[str(k)] = entry(max(scored, key=lambda r: (_r2(r, k), r["id"])), k)
    reaching = [r for r in ok if r["metrics"]["min_k"] is not None]
    fewest = None
    if reaching:
        r = min(reaching, key=lambda r: (r["metrics"]["min_k"], -_r2(r, r["metrics"]["min_k"])))
        fewest = dict(entry(r, r["metrics"]["min_k"]), k=r["metrics"]["min_k"])
    counts = {s: sum(r["status"] == s for r in records) for s in ("ok", "invalid", "failed")}
    return {"target_r2": target_r2, "protocol": "heldout-schedule", "target": "worst of x, z",
            "counts": counts, "k": per_k, "fewest_sensors": fewest}


def _bytes(path: Path, data: bytes) -> Path:
    from warpfinger.run.atomic import write_bytes

    return write_bytes(path, data)


def write_csv(out: Path, records: list[dict], keys: list[str]) -> Path:
    header, rows = design_table(records, keys)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return _bytes(out / "designs.csv", buf.getvalue().encode())


def write_report(out: Path, records: list[dict], keys: list[str], *, target_r2: float,
                 command: str = "", figures: bool = True, extra: dict | None = None
                 ) -> list[Path]:
    """Write designs.csv, best.json, the figures and report.md into ``out``."""
    best = best_designs(records, target_r2)
    paths = [write_csv(out, records, keys),
             _bytes(out / "best.json", (json.dumps(dict(best, **(extra or {})), indent=2)
                                       + "\n").encode())]
    shown = []
    if figures and _ok(records):
        shown = write_figures(out, records, keys)
        paths += shown
    paths.append(_bytes(out / "report.md", _markdown(records, keys, best, command,
                                                     [p.name for p in shown]).encode()))
    return paths


# --- Figures ---------------------------------------------------------------------------------

def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return _bytes(path, buf.getvalue())


def write_figures(out: Path, records: list[dict], keys: list[str]) -> list[Path]:
    """Held-out R^2 against k per design; the front of sensor count, R^2 and tip reach;
    each varied key's effect."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = _ok(records)
    paths = []
    for name, draw in zip(FIGURES, (_figure_r2_vs_k, _figure_front, _figure_effects)):
        fig = draw(plt, ok, keys)
        try:
            paths.append(_save(fig, out / name))
        finally:
            plt.close(fig)
    return paths


def _label(r, keys) -> str:
    return r["id"] + " " + ", ".join(f"{k.split('.')[-1]}={r['values'][k]}" for k in keys)


def _figure_r2_vs_k(plt, ok, keys):
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for r in ok:
        ks = sorted(int(k) for k in r["metrics"]["k"])
        ax.plot(ks, [_r2(r, k) if _r2(r, k) is not None else math.nan for k in ks], "o-",
                label=_label(r, keys) if len(ok) <= 12 else None)
    ax.set_xlabel("sensor count k")
    ax.set_ylabel("held-out R$^2$ (worst of tip x, z)")
    ax.set_title("held-out schedule R$^2$ against sensor count")
    if len(ok) <= 12:
        ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def front(ok) -> list[tuple[str, int]]:
    """(id, k) points no other point beats in all of: fewer sensors, higher held-out R^2,
    larger tip reach (and is strictly better in one)."""
    pts = [(r["id"], int(k), v["r2_heldout"], _reach(r)) for r in ok
           for k, v in r["metrics"]["k"].items() if v["r2_heldout"] is not None]

    def beats(a, b):
        no_worse = a[1] <= b[1] and a[2] >= b[2] and a[3] >= b[3]
        return no_worse and (a[1] < b[1] or a[2] > b[2] or a[3] > b[3])

    return [(p[0], p[1]) for p in pts if not any(beats(q, p) for q in pts)]


def _figure_front(plt, ok, keys):
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    kmax = max(r["metrics"]["max_k"] for r in ok)
    on_front = set(front(ok))
    for k in range(1, kmax + 1):
        pts = [(_r2(r, k), _reach(r), r["id"]) for r in ok if _r2(r, k) is not None]
        if not pts:
            continue
        ax.scatter([p[0] for p in pts], [p[1] for p in pts], s=20 + 18 * k, alpha=0.7,
                   label=f"k = {k}")
        for x, y, i in pts:
            if (i, k) in on_front:
                ax.annotate(f"{i} k{k}", (x, y), fontsize=6, xytext=(3, 3),
                            textcoords="offset points")
    ax.set_xlabel("held-out R$^2$ (worst of tip x, z)")
    ax.set_ylabel("tip reach at the highest level [mm]")
    ax.set_title("front: fewer sensors, higher R$^2$, more reach (labelled)")
    ax.legend(fontsize=7)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def _figure_effects(plt, ok, keys):
    fig, axes = plt.subplots(1, len(keys), figsize=(3.6 * len(keys), 3.6), squeeze=False)
    kmax = max(r["metrics"]["max_k"] for r in ok)
    for ax, key in zip(axes[0], keys):
        values = sorted({json.dumps(r["values"][key]) for r in ok},
                        key=lambda t: (not isinstance(json.loads(t), (int, float)), json.loads(t)
                                       if isinstance(json.loads(t), (int, float)) else t))
        numeric = all(isinstance(json.loads(v), (int, float)) for v in values)
        pos = {v: (json.loads(v) if numeric else i) for i, v in enumerate(values)}
        for k, style in ((1, "s--"), (kmax, "o-")):
            xs = [pos[json.dumps(r["values"][key])] for r in ok]
            ys = [_r2(r, k) if _r2(r, k) is not None else math.nan for r in ok]
            ax.scatter(xs, ys, s=14, alpha=0.5)
            means = [(pos[v], _mean([y for x, y in zip(xs, ys) if x == pos[v]])) for v in values]
            ax.plot([m[0] for m in means], [m[1] for m in means], style, label=f"k = {k}")
        if not numeric:
            ax.set_xticks(list(pos.values()), [str(json.loads(v)) for v in values])
        ax.set_xlabel(key)
        ax.set_ylabel("held-out R$^2$")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle("effect of each varied key (mean over the other keys)")
    fig.tight_layout()
    return fig


def _mean(v) -> float:
    v = [x for x in v if math.isfinite(x)]
    return sum(v) / len(v) if v else math.nan


# --- report.md -------------------------------------------------------------------------------

def _markdown(records, keys, best, command, figures) -> str:
    kmax = _max_k(records)
    c = best["counts"]
    lines = ["# Design study", "",
             (f"{len(records)} designs over {', '.join(f'`{k}`' for k in keys)}: "
              f"{c['ok']} ok, {c['invalid']} invalid, {c['failed']} failed. Each design: mesh, "
              "settle, the scene's level cases and its random schedule, then the sensor sweep. "
              "R^2 is the worst of tip x and z on the held-out random schedule (readout fitted "
              "on the level runs, sets chosen by the level runs only); target "
              f"R^2 >= {best['target_r2']:g}."), ""]
    if command:
        lines += ["```", command, "```", ""]
    head = ["id", *keys, *(f"R^2 k={k}" for k in range(1, kmax + 1)), "least k",
            "tip reach [mm]", "status"]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in sorted(records, key=lambda r: r["id"]):
        ok = r["status"] == "ok"
        cells = [r["id"], *(json.dumps(r["values"].get(k)) for k in keys)]
        cells += [(f"{_r2(r, k):.4f}" if ok and _r2(r, k) is not None else "")
                  for k in range(1, kmax + 1)]
        cells += [min_k_text(r) if ok else "",
                  f"{_reach(r):.1f}" if ok and _reach(r) is not None else "",
                  r["status"] if ok else f"{r['status']}: {r.get('message', '')}"]
        lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
    lines += ["", "## Best design per sensor count", ""]
    for k, e in best["k"].items():
        vals = ", ".join(f"{a} = {json.dumps(b)}" for a, b in e["values"].items())
        sites = ", ".join(f"{x:.1f}" for x in e["sites_mm"])
        lines.append(f"- k = {k}: {e['id']} ({vals}), R^2 {e['r2_heldout']:.4f}, sites at "
                     f"x = {sites} mm")
    f = best["fewest_sensors"]
    lines += ["", f"Fewest sensors reaching the target: {f['id']} with k = {f['k']} "
              f"(R^2 {f['r2_heldout']:.4f})." if f else
              f"No design reaches R^2 {best['target_r2']:g} with up to {kmax} sensors."]
    if figures:
        lines += ["", "## Figures", ""] + [f"![{n}]({n})" for n in figures]
    lines += ["", ("Per design: `designs/<id>/run/` (case files, docs/run-format.md), "
                   "`designs/<id>/sweep/` (docs/sweep.md), `designs/<id>/design.json`."), ""]
    return "\n".join(lines)
