"""The whole paper study per solver and mesh, side by side in one run.

Runs ``warpfinger reproduce --no-export --jobs 1`` once per configuration (solver, element
order, grid spacing, elements through the walls) under ``/usr/bin/time -v``, one after
another, and tabulates per case the wall time, steps, Newton iterations, factorisations,
halvings, explicit substeps and the final pass-through of a wall into the solid
(``summary.json``), the whole command's wall time and peak
resident memory, and each case's tip error against the explicit run of the same mesh and
element (the temporal reference, when one is in the run):
max over frames |tip - tip_ref| / max over frames |tip_ref - settled tip|.

    python tools/bench_study_solvers.py --out runs/bench_solvers \
        --configs explicit:1:6:1 implicit:1:6:1 implicit:1:3:2

A configuration is ``solver:order:grid_mm:layers``, with ``:implicit_dt_ms`` for the
implicit solver's step (default: the scene's). Finished runs in ``--out`` are
reused (``reproduce`` keeps finished cases; the time log of the earlier run is kept), so
an interrupted benchmark resumes. Writes the BENCHMARKS.md section given by ``--section``.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np
import validation_md

SECTION = "The paper study per solver (tools/bench_study_solvers.py)"
CASES = ("p04kPa", "p10kPa", "p19kPa", "random_s0")


def parse_config(text: str) -> dict:
    """``solver:order:grid_mm:layers[:implicit_dt_ms]`` -> dict with a folder label."""
    try:
        solver, order, grid, layers, *dt = text.split(":")
        cfg = {"solver": solver, "order": int(order), "grid_mm": float(grid),
               "layers": int(layers), "dt_ms": float(dt[0]) if dt else None}
        if len(dt) > 1:
            raise ValueError
    except ValueError:
        raise SystemExit(f"--configs {text!r}: expected solver:order:grid_mm:layers"
                         "[:implicit_dt_ms], e.g. implicit:1:6:1") from None
    cfg["label"] = f"{solver}_p{cfg['order']}_{grid}mm_{layers}" + (
        f"_dt{dt[0]}ms" if dt else "")
    return cfg


def run_config(cfg: dict, out: Path) -> dict:
    """Run (or reuse) one configuration; its time log's wall time and peak memory."""
    folder = out / cfg["label"]
    log = out / f"{cfg['label']}.time.log"
    summary = folder / "run" / "summary.json"
    done = summary.exists() and all(
        json.loads(summary.read_text())["cases"].get(c, {}).get("complete")
        for c in CASES)
    if not (done and log.exists()):
        cmd = ["/usr/bin/time", "-v", sys.executable, "-m", "warpfinger", "reproduce",
               "--no-export", "--jobs", "1", "--out", str(folder),
               "--set", f'solver.kind="{cfg["solver"]}"',
               "--set", f"mesh.order={cfg['order']}",
               "--set", f"mesh.max_size_mm={cfg['grid_mm']}",
               "--set", f"mesh.min_layers={cfg['layers']}"]
        if cfg["dt_ms"] is not None:
            cmd += ["--set", f"solver.implicit_dt_ms={cfg['dt_ms']}"]
        print(" ".join(cmd[2:]), flush=True)
        with open(log, "w") as f:
            rc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, check=False).returncode
        if rc != 0:
            raise SystemExit(f"{cfg['label']}: reproduce exited {rc}; see {log}")
    text = log.read_text()
    return {"wall_s": _elapsed(text), "rss_mib": _field(text, "Maximum resident set size") / 1024.0}


def _field(text: str, name: str) -> float:
    for line in text.splitlines():
        if line.strip().startswith(name):
            return float(line.rsplit(":", 1)[1])
    return float("nan")


def _elapsed(text: str) -> float:
    for line in text.splitlines():
        if "Elapsed (wall clock)" in line:
            parts = [float(p) for p in line.rsplit(" ", 1)[1].split(":")]
            return sum(p * 60.0 ** i for i, p in enumerate(reversed(parts)))
    return float("nan")


def tip_error(ref: np.lib.npyio.NpzFile, other: np.lib.npyio.NpzFile) -> float:
    """max_t |tip - tip_ref| / max_t |tip_ref - settled_ref| over the common frames."""
    n = min(len(ref["tip_m"]), len(other["tip_m"]))
    peak = np.linalg.norm(ref["tip_m"][:n] - ref["settled_tip_m"], axis=1).max()
    return float(np.linalg.norm(other["tip_m"][:n] - ref["tip_m"][:n], axis=1).max() / peak)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench_solvers"))
    ap.add_argument("--configs", nargs="+", required=True, type=parse_config)
    ap.add_argument("--section", default=SECTION)
    ap.add_argument("--file", default="BENCHMARKS.md")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    whole = {c["label"]: run_config(c, args.out) for c in args.configs}
    rows, totals = [], []
    for cfg in args.configs:
        folder = args.out / cfg["label"] / "run"
        summary = json.loads((folder / "summary.json").read_text())
        ref_cfg = next((r for r in args.configs if r["solver"] == "explicit"
                        and (r["order"], r["grid_mm"], r["layers"])
                        == (cfg["order"], cfg["grid_mm"], cfg["layers"])), None)
        case_wall = 0.0
        for name in CASES:
            case = summary["cases"][name]
            s = case.get("solver_settings", {})
            err = ""
            if ref_cfg is not None and ref_cfg is not cfg:
                with np.load(args.out / ref_cfg["label"] / "run" / f"{name}.npz") as a, \
                        np.load(folder / f"{name}.npz") as b:
                    err = f"{100.0 * tip_error(a, b):.2f} %"
            rows.append([cfg["label"], name, f"{case['wall_s']:.1f}", f"{case['steps']:,}",
                         _int(s.get("newton_iterations")), _int(s.get("factorizations")),
                         _int(s.get("step_halvings")), _int(s.get("explicit_substeps")),
                         f"{case['dt_min_s'] * 1e3:.4g}", f"{case['peak_tip_displacement_mm']:.2f}",
                         f"{case.get('contact', {}).get('final_pass_through_mm', 0.0):.3f}",
                         err])
            case_wall += case["wall_s"]
        w = whole[cfg["label"]]
        totals.append([cfg["label"], f"{summary['node_count']:,}", f"{summary['tet_count']:,}",
                       f"{case_wall:.0f}", f"{w['wall_s'] / 60.0:.1f}", f"{w['rss_mib']:.0f}"])
    head = ("Command: `python tools/bench_study_solvers.py "
            + " ".join(_shown(argv or sys.argv[1:])) + f"` ({platform.machine()}, "
            f"{platform.system()}, {_cores()} cores). Each configuration is "
            "`warpfinger reproduce --no-export --jobs 1` of the default scene with "
            "`solver.kind`, `mesh.order`, `mesh.max_size_mm` and `mesh.min_layers` set, "
            "run one after another under `/usr/bin/time -v`: the four cases one after "
            "another in one worker, then the readout fits and the report. Tip error: "
            "against the explicit run of the same mesh and element, max over frames "
            "|tip - tip_ref| / peak |tip_ref - settled|.")
    table1 = _table(
        ["configuration", "nodes", "tets", "cases [s]", "whole command [min]",
         "peak memory [MiB]"], totals)
    table2 = _table(
        ["configuration", "case", "wall [s]", "steps", "Newton iterations",
         "factorisations", "halvings", "explicit substeps", "min step [ms]",
         "peak tip [mm]", "final pass-through [mm]", "tip error"], rows)
    validation_md.write_section(args.section, head + "\n\n" + table1 + "\n\n" + table2 + "\n",
                                args.file)
    print(table1 + "\n\n" + table2)
    return 0


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(r) + " |" for r in rows])


def _int(v) -> str:
    return "" if v is None else f"{int(v):,}"


def _cores() -> int:
    import os

    return len(os.sched_getaffinity(0))


def _shown(argv) -> list[str]:
    out = []
    for a in argv:
        out.append(a if " " not in a else repr(a))
    return out


if __name__ == "__main__":
    raise SystemExit(main())
