"""``warpfinger sweep`` and ``warpfinger sweep-measured``: sensor count and placement sweeps.

``sweep RUN_DIR`` reads a run directory (docs/run-format.md), places sensors of one
kind at the scene's candidate sites and writes ``results.csv``, ``best.json`` and
figures; ``sweep-measured MANIFEST`` does the same for measured recordings (sensor CSV
plus DeepLabCut tip track, see :func:`warpfinger.sensing.measured.load_manifest`).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

from warpfinger.errors import WarpfingerError

DISPLAY_UNITS = {"deflection": ("mm", 1e-3), "bend": ("deg", math.pi / 180.0),
                 "curvature": ("1/m", 1.0), "strain": ("1", 1.0)}
"""CLI unit of each sensor's noise and quantum flags, and its factor to SI."""


class SweepArgumentError(WarpfingerError):
    """A command-line value the sweep cannot use."""


def _choices(text: str, allowed, flag: str) -> list[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    bad = [t for t in items if t not in allowed]
    if bad or not items or len(set(items)) != len(items):
        raise SweepArgumentError(f"{flag} {text}: must be a comma list of distinct values among "
                                 f"{', '.join(allowed)}")
    return items


def _floats(text: str, flag: str) -> list[float]:
    try:
        values = [float(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise SweepArgumentError(f"{flag} {text}: must be a comma list of numbers") from None
    if not values or not all(math.isfinite(v) for v in values):
        raise SweepArgumentError(f"{flag} {text}: must be a comma list of finite numbers")
    return values


def _search_args(p: argparse.ArgumentParser) -> None:
    from warpfinger.study.sweep import METHODS

    p.add_argument("--max-sensors", type=int, default=4, metavar="K",
                   help="largest sensor count k")
    p.add_argument("--method", default=",".join(METHODS),
                   help="comma list of search methods: " + ", ".join(METHODS))
    p.add_argument("--protocol", default=None,
                   help="comma list of paper, lopo, heldout-schedule (default: every one the "
                        "data allows)%(default).0s")
    p.add_argument("--select-by", default=None, metavar="PROTOCOL",
                   help="protocol whose R^2 chooses the sets (default: lopo, else "
                        "paper)%(default).0s")
    p.add_argument("--select-target", default="worst",
                   help="'worst' (lowest R^2 over the targets) or a target name")
    p.add_argument("--target-r2", type=float, default=0.99, help="R^2 for the minimal k")
    p.add_argument("--degree", type=int, default=1, help="polynomial degree of the readout")
    p.add_argument("--budget", type=int, default=200_000,
                   help="largest C(N, k) the exhaustive search enumerates")
    p.add_argument("--time-blocks", type=int, default=5,
                   help="contiguous blocks per case for the paper protocol's alpha")
    p.add_argument("--no-figures", action="store_true", help="write results.csv and best.json only")
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def register(sub) -> None:
    """Add the ``sweep`` and ``sweep-measured`` sub-commands."""
    from warpfinger.cli import HelpFormatter

    fmt = HelpFormatter
    p = sub.add_parser("sweep", formatter_class=fmt,
                       help="sensor count / placement sweep on a run directory")
    p.add_argument("run_dir", metavar="RUN_DIR", help="run directory of warpfinger simulate")
    p.add_argument("--sensor", default="deflection",
                   choices=("deflection", "bend", "curvature", "strain"), help="sensor model")
    p.add_argument("--sensor-length-mm", type=float, default=None, metavar="L",
                   help="bend / strain sensor length [mm] (default: the scene's "
                        "sensors.length_mm)%(default).0s")
    p.add_argument("--candidates", type=int, default=None, metavar="N",
                   help="number of candidate sites (default: the scene's "
                        "sensors.candidate_count)%(default).0s")
    p.add_argument("--near-tip", action="store_true", default=None,
                   help="also offer the sites beyond the paper's point 5 (default: the scene's "
                        "sensors.near_tip)%(default).0s")
    p.add_argument("--sites-mm", default=None, metavar="X,...",
                   help="explicit candidate positions (rest x [mm]) instead of the "
                        "sites%(default).0s")
    p.add_argument("--targets", default="x,z", help="tip displacement components to predict")
    p.add_argument("--noise-std", type=float, default=0.0, metavar="X",
                   help="Gaussian sensor noise std, in mm (deflection), deg (bend), 1/m "
                        "(curvature) or 1 (strain)")
    p.add_argument("--quantum", type=float, default=0.0, metavar="Q",
                   help="quantisation step, in the same unit as --noise-std")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: RUN_DIR/sweep)%(default).0s")
    p.add_argument("--rrd", default=None, metavar="FILE.rrd",
                   help="also write the scores against sensor count and the chosen sites as "
                        "a rerun recording%(default).0s")
    _search_args(p)
    p.set_defaults(run=cmd_sweep)

    m = sub.add_parser("sweep-measured", formatter_class=fmt,
                       help="sensor sweep on measured recordings (sensor CSV + DeepLabCut CSV)")
    m.add_argument("manifest", metavar="MANIFEST", help="TOML file naming the recordings")
    m.add_argument("--out", default=None, metavar="DIR",
                   help="output folder (default: next to the manifest, <name>_sweep)%(default).0s")
    _search_args(m)
    m.set_defaults(run=cmd_sweep_measured)


def _sweep_options(args, data) -> dict:
    from warpfinger.study.sweep import METHODS, PROTOCOLS

    if args.max_sensors < 1:
        raise SweepArgumentError(f"--max-sensors {args.max_sensors}: must be >= 1")
    if args.degree < 1 or args.degree > 3:
        raise SweepArgumentError(f"--degree {args.degree}: must be 1, 2 or 3")
    if args.budget < 1:
        raise SweepArgumentError(f"--budget {args.budget}: must be >= 1")
    if not 0 < args.target_r2 <= 1:
        raise SweepArgumentError(f"--target-r2 {args.target_r2}: must be in (0, 1]")
    if args.time_blocks < 2:
        raise SweepArgumentError(f"--time-blocks {args.time_blocks}: must be >= 2")
    protocols = None if args.protocol is None else _choices(args.protocol, PROTOCOLS,
                                                            "--protocol")
    if args.select_by is not None and args.select_by not in PROTOCOLS:
        raise SweepArgumentError(f"--select-by {args.select_by}: must be one of "
                                 f"{', '.join(PROTOCOLS)}")
    return dict(max_k=args.max_sensors, methods=_choices(args.method, METHODS, "--method"),
                protocols=protocols, select_by=args.select_by,
                select_target=args.select_target, target_r2=args.target_r2,
                degree=args.degree, budget=args.budget, blocks=args.time_blocks,
                stream=None if args.quiet else sys.stderr)


def _rrd_target(text: str) -> Path:
    """The ``--rrd`` path, checked before the sweep runs: one clear error if unusable."""
    from warpfinger.export.rerun import check_rrd_path

    path = check_rrd_path(text)
    folder = path.parent
    while not folder.exists():
        folder = folder.parent
    if not folder.is_dir():
        raise SweepArgumentError(f"--rrd {text}: {folder} is not a directory")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise SweepArgumentError(f"--rrd {text}: cannot write into {folder}")
    return path


def _finish(args, data, out: Path, extra: dict, rrd=None) -> int:
    """Run the sweep, write its report (and, with ``rrd = (path, case)``, the recording)."""
    from warpfinger.study.sweep import run_sweep
    from warpfinger.study.sweep_report import write_report

    result = run_sweep(data, **_sweep_options(args, data))
    paths = write_report(result, out, extra=extra, figures=not args.no_figures)
    if rrd is not None:
        from warpfinger.export.rerun import log_sweep_result

        try:
            paths.append(log_sweep_result(rrd[0], result, rrd[1]))
        except OSError as exc:
            raise SweepArgumentError(f"--rrd {rrd[0]}: {exc.strerror or exc}") from None
    best = result.best()
    names = ", ".join(data.candidates.names[c] for c in best.subset)
    r2 = best.scores[result.select_by].r2[0]
    scores = ", ".join(f"{t} {v:.4f}" for t, v in zip(data.target_names, r2))
    print(f"best: {best.method} k = {best.k} ({names}); {result.select_by} R^2 {scores}")
    for path in paths:
        print(f"wrote {path}")
    return 0


def cmd_sweep(args) -> int:
    from warpfinger.run.runs import load_run
    from warpfinger.study.sweep import data_from_run

    rrd = None if args.rrd is None else _rrd_target(args.rrd)
    cases = load_run(args.run_dir)
    unit, factor = DISPLAY_UNITS[args.sensor]
    for flag, value in (("--noise-std", args.noise_std), ("--quantum", args.quantum)):
        if not (math.isfinite(value) and value >= 0):
            raise SweepArgumentError(f"{flag} {value}: must be >= 0 ({unit})")
    if args.candidates is not None and args.candidates < 1:
        raise SweepArgumentError(f"--candidates {args.candidates}: must be >= 1")
    if args.sensor_length_mm is not None and not args.sensor_length_mm > 0:
        raise SweepArgumentError(f"--sensor-length-mm {args.sensor_length_mm}: must be > 0")
    explicit = None if args.sites_mm is None else [v / 1e3 for v in
                                                    _floats(args.sites_mm, "--sites-mm")]
    data = data_from_run(
        cases, kind=args.sensor,
        sensor_length=None if args.sensor_length_mm is None else args.sensor_length_mm / 1e3,
        count=args.candidates, near_tip=args.near_tip, explicit_x=explicit,
        targets=tuple(t.strip() for t in args.targets.split(",") if t.strip()),
        noise_std=args.noise_std * factor, quantum=args.quantum * factor, seed=args.seed)
    out = Path(args.out) if args.out else Path(args.run_dir) / "sweep"
    extra = {"run_dir": str(args.run_dir), "command": args.command_line}
    return _finish(args, data, out, extra, None if rrd is None else (rrd, cases[0]))


def cmd_sweep_measured(args) -> int:
    from warpfinger.sensing.measured import load_manifest, sweep_data

    recordings, x_mm, unit = load_manifest(args.manifest)
    data = sweep_data(recordings, sensor_x_mm=x_mm, sensor_unit=unit)
    manifest = Path(args.manifest)
    out = Path(args.out) if args.out else manifest.with_name(f"{manifest.stem}_sweep")
    extra = {"manifest": str(manifest), "command": args.command_line}
    return _finish(args, data, out, extra)
