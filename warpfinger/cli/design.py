"""``warpfinger design``: a study over finger designs, each a simulation and a sensor sweep,
run on Dask (docs/design.md)."""

from __future__ import annotations

import math
import os

from warpfinger.errors import WarpfingerError


def register(sub) -> None:
    from warpfinger.cli import HelpFormatter, scene_args
    from warpfinger.fem.solvers.registry import SOLVERS
    from warpfinger.study.sweep import METHODS

    p = sub.add_parser("design", formatter_class=HelpFormatter,
                       help="design study: which finger, with which sensors (on Dask)",
                       description="Vary scene keys over a grid or a Latin hypercube; each "
                                   "design is simulated and swept for sensors, as one Dask "
                                   "task; write DIR/designs.csv, best.json, figures and "
                                   "report.md (docs/design.md).")
    scene_args(p)
    p.add_argument("--vary", action="append", default=[], required=True,
                   metavar="KEY=VALUES",
                   help="a scene key and its values: V1,V2,... or LO:HI:N (N values, LO and HI "
                        "included); repeatable, the grid is every combination")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="N designs from a Latin hypercube over the --vary ranges instead of "
                        "the grid")
    p.add_argument("--seed", type=int, default=0, help="seed of the Latin hypercube")
    p.add_argument("--out", required=True, metavar="DIR", help="study folder; its finished "
                   "designs of the same scene and source are kept, so a stopped study resumes")
    p.add_argument("--max-size-mm", type=float, default=None, metavar="H",
                   help="mesh grid spacing [mm] of every design (default: the scene's)")
    p.add_argument("--solver", default=None, choices=tuple(SOLVERS),
                   help="solver (default: the scene's [solver] kind)")
    p.add_argument("--quasi-static", action="store_true",
                   help="relax to equilibrium at every frame instead of integrating inertia")
    p.add_argument("--device", default=None, help="Warp device on the workers (default: the "
                   "scene's [solver] device)")
    p.add_argument("--sensor", default="deflection",
                   choices=("deflection", "bend", "curvature", "strain"), help="sensor model")
    p.add_argument("--max-sensors", type=int, default=4, metavar="K", help="largest sensor count")
    p.add_argument("--method", default=",".join(METHODS),
                   help="comma list of sweep search methods: " + ", ".join(METHODS))
    p.add_argument("--target-r2", type=float, default=0.99,
                   help="held-out R^2 (worst tip target) for the least sensor count")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster, one thread each (default: one "
                        "per core); 0 runs the designs one by one in this process")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler, tcp://HOST:PORT or a scheduler file")
    p.add_argument("--timeout-s", type=float, default=None, metavar="S",
                   help="wall-clock limit per design; a design past it is recorded as failed")
    p.add_argument("--retries", type=int, default=2,
                   help="reruns of a design task that raised (lost workers are rescheduled "
                        "by Dask in any case)")
    p.add_argument("--no-dashboard", action="store_true",
                   help="do not start the local cluster's dashboard")
    p.add_argument("--no-figures", action="store_true",
                   help="no PNG figures (study and sweeps); tables and report only")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(run=cmd_design)


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
        os.cpu_count() or 1)


def _check_numbers(args) -> None:
    from warpfinger.study.design import DesignError

    checks = [
        (args.samples is not None and args.samples < 1, f"--samples {args.samples}: must be >= 1"),
        (args.workers is not None and args.workers < 0, f"--workers {args.workers}: must be >= 0"),
        (args.max_sensors < 1, f"--max-sensors {args.max_sensors}: must be >= 1"),
        (not 0 < args.target_r2 <= 1, f"--target-r2 {args.target_r2}: must be in (0, 1]"),
        (args.retries < 0, f"--retries {args.retries}: must be >= 0"),
        (args.timeout_s is not None and not (math.isfinite(args.timeout_s)
                                             and args.timeout_s > 0),
         f"--timeout-s {args.timeout_s}: must be a positive number"),
        (args.max_size_mm is not None and not (math.isfinite(args.max_size_mm)
                                               and args.max_size_mm > 0),
         f"--max-size-mm {args.max_size_mm}: must be a positive number"),
        (args.scheduler is not None and args.workers is not None,
         "--scheduler and --workers: the cluster's workers are its own; give one of them"),
    ]
    for bad, text in checks:
        if bad:
            raise DesignError(text)


def plan(args):
    """(axes, designs, scene, options) from the command line, before any work is done.

    Raises:
        DesignError: an unknown key, a malformed value or an empty range; bad options.
    """
    from warpfinger.cli.sweep import _choices
    from warpfinger.study.design import (DesignError, StudyOptions, base_tables, grid,
                                         latin_hypercube, parse_vary, plan_designs)
    from warpfinger.study.sweep import METHODS

    _check_numbers(args)
    overrides = list(args.overrides)
    for flag, key, value in (("--max-size-mm", "mesh.max_size_mm", args.max_size_mm),
                             ("--solver", "solver.kind", args.solver),
                             ("--device", "solver.device", args.device)):
        if value is not None:
            overrides.append(f"{key}={value!r}" if flag == "--max-size-mm" else f"{key}={value}")
    name, path, text, base = base_tables(args.scene, overrides)
    axes = [parse_vary(v, base) for v in args.vary]
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise DesignError(f"--vary {dup}: the key is varied twice")
    if args.samples is not None:
        lists = [a.key for a in axes if not a.is_range]
        points = latin_hypercube(axes, args.samples, args.seed)
        if lists and len(lists) == len(axes):
            raise DesignError("--samples: a Latin hypercube needs at least one LO:HI range "
                              f"(every --vary is a list: {', '.join(lists)})")
    else:
        points = grid(axes)
    options = StudyOptions(overrides=tuple(overrides),
                           quasi_static=True if args.quasi_static else None,
                           sensor=args.sensor, max_k=args.max_sensors,
                           methods=tuple(_choices(args.method, METHODS, "--method")),
                           target_r2=args.target_r2, figures=not args.no_figures)
    return axes, plan_designs(text, points, options), (name, path, text), options


def cmd_design(args) -> int:
    import sys
    from pathlib import Path

    from warpfinger.study.design import source_hash
    from warpfinger.study.design_cluster import Execution, run_designs
    from warpfinger.study.design_report import write_csv, write_report

    axes, designs, scene, options = plan(args)
    keys = [a.key for a in axes]
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise WarpfingerError(f"--out {out}: exists and is not a folder")
    execution = Execution(workers=_cores() if args.workers is None and args.scheduler is None
                          else (args.workers or 0),
                          scheduler=args.scheduler, timeout_s=args.timeout_s,
                          retries=args.retries, dashboard=not args.no_dashboard)
    stream = None if args.quiet else sys.stderr
    if stream is not None:
        where = (args.scheduler or ("this process" if execution.workers == 0 else
                                    f"a local cluster of {execution.workers} worker(s)"))
        stream.write(f"design: {len(designs)} designs over {', '.join(keys)} on {where}\n")

    def partial_csv(records):
        write_csv(out, list(records.values()), keys)

    info = run_designs(out, designs, scene, options, execution, stream=stream,
                       on_result=partial_csv)
    records = [info["records"][d.id] for d in designs if d.id in info["records"]]
    paths = write_report(out, records, keys, target_r2=options.target_r2,
                         command=args.command_line, figures=not args.no_figures,
                         extra={"source_hash": source_hash(), "ran": info["ran"],
                                "skipped": info["skipped"]})
    counts = {s: sum(r["status"] == s for r in records) for s in ("ok", "invalid", "failed")}
    print(f"{len(records)} designs: {counts['ok']} ok, {counts['invalid']} invalid, "
          f"{counts['failed']} failed ({len(info['skipped'])} finished earlier)")
    for p in paths:
        print(f"wrote {p}")
    return 0
