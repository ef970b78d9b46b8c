"""``warpfinger simulate``: run a scene's cases and write a run directory."""

from __future__ import annotations


def register(sub) -> None:
    from warpfinger.cli import HelpFormatter

    from warpfinger.cli import scene_args

    p = sub.add_parser("simulate", help="simulate a scene's cases and write a run directory",
                       formatter_class=HelpFormatter,
                       description="Settle under gravity, then follow each load schedule; "
                                   "write DIR/<case>.npz and DIR/summary.json "
                                   "(docs/run-format.md).")
    scene_args(p)
    p.add_argument("--pressure-kpa", type=float, nargs="+", default=None, metavar="P",
                   help="hold levels [kPa] instead of the scene's [pressure] levels_kpa")
    p.add_argument("--tip-load-n", type=float, nargs="+", default=None, metavar="F",
                   help="hold levels [N] instead of the scene's [tip_load] levels_n")
    p.add_argument("--schedule", default="levels", choices=("levels", "steps", "table", "random"),
                   help="levels: pressurise/hold/release per level; random: the seeded "
                        "multi-step schedule")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of the random schedule (default: the scene's)")
    from warpfinger.fem.solvers.registry import SOLVERS

    p.add_argument("--solver", default=None, choices=tuple(SOLVERS),
                   help="solver (default: the scene's [solver] kind)")
    p.add_argument("--quasi-static", action="store_true",
                   help="relax to equilibrium at every frame instead of integrating inertia")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="simulated time after settling (default: the schedule's length)")
    p.add_argument("--device", default=None,
                   help="Warp device, cpu or cuda:N (default: the scene's [solver] device)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="cases run side by side on a local Dask cluster of N worker processes "
                        "(default: min(cases, CPU cores)); results are bit for bit those of "
                        "--jobs 1")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run the cases on a running Dask cluster, tcp://HOST:PORT or a "
                        "scheduler file, instead of a local one")
    p.add_argument("--max-size-mm", type=float, default=None, metavar="H",
                   help="mesh grid spacing [mm] (default: the scene's)")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="run directory (default: runs/<scene>); its finished cases of the same "
                        "scene and mesh are kept and skipped, so an interrupted run resumes")
    p.add_argument("--force", action="store_true",
                   help="simulate every case again, also those the run directory holds finished")
    from warpfinger.cli.export import add_output_args

    add_output_args(p)
    p.set_defaults(run=cmd_simulate)


def cmd_simulate(args) -> int:
    import math
    from pathlib import Path

    from warpfinger.run.cases import driving_load, plan_cases
    from warpfinger.cli.export import check_output_args, open_exporters
    from warpfinger.errors import WarpfingerError
    from warpfinger.scene import load_scene
    from warpfinger.run.simulate import simulate

    check_output_args(args)
    overrides = list(args.overrides)
    if args.max_size_mm is not None:
        overrides.append(f"mesh.max_size_mm={args.max_size_mm!r}")
    if args.solver is not None:
        overrides.append(f"solver.kind={args.solver}")
    if args.device is not None:
        overrides.append(f"solver.device={args.device}")
    scene = load_scene(args.scene, overrides)
    if args.duration_s is not None and not (math.isfinite(args.duration_s)
                                            and args.duration_s > 0):
        raise WarpfingerError(f"--duration-s {args.duration_s}: must be a positive number")
    if args.jobs is not None and args.jobs < 1:
        raise WarpfingerError(f"--jobs {args.jobs}: must be at least 1")
    if args.jobs is not None and args.scheduler is not None:
        raise WarpfingerError("--scheduler and --jobs: the cluster's workers are its own; "
                              "give one of them")
    load, _ = driving_load(scene)
    levels = None
    if args.pressure_kpa is not None:
        if load != "pressure":
            raise WarpfingerError(f"--pressure-kpa: scene '{scene.name}' is driven by a tip load")
        levels = [p * 1e3 for p in args.pressure_kpa]
        overrides.append(f"pressure.levels_kpa={list(args.pressure_kpa)!r}")
    if args.tip_load_n is not None:
        if load != "tip_load":
            raise WarpfingerError(f"--tip-load-n: scene '{scene.name}' is driven by pressure")
        levels = list(args.tip_load_n)
        overrides.append(f"tip_load.levels_n={list(args.tip_load_n)!r}")
    if levels is not None:
        scene = load_scene(args.scene, overrides)   # validates the levels like scene keys
    device = _check_device(scene.solver.device)
    cases = plan_cases(scene, schedule=args.schedule, levels=levels, seed=args.seed)
    out = Path(args.out) if args.out else Path("runs") / scene.name
    with open_exporters(args, [c.name for c in cases]) as exporters:
        summary = simulate(scene, cases, out, device=device,
                           quasi_static=True if args.quasi_static else None,
                           duration=args.duration_s, exporters=exporters, jobs=args.jobs,
                           command=args.command_line, force=args.force,
                           scheduler=args.scheduler)
        written = exporters.close()
    for name, case in summary["cases"].items():
        final = case["final_tip_displacement_mm"]
        done = (f"{case['steps']} steps, {case['wall_s']:.1f} s wall"
                if "steps" in case and "wall_s" in case else "finished earlier")
        print(f"{name}: {case['frames']} frames, {done}; final tip displacement "
              f"x {final[0]:+.2f} mm, z {final[2]:+.2f} mm")
    print(f"wrote {out}")
    for path in written:
        print(f"wrote {path}")
    return 0


def _check_device(name: str) -> str:
    import warp as wp

    from warpfinger.errors import WarpfingerError
    from warpfinger.warp_runtime import init_warp

    init_warp()
    names = [d.alias for d in wp.get_devices()]
    if name not in names:
        raise WarpfingerError(f"device '{name}' is not available (Warp sees: {', '.join(names)})")
    return name
