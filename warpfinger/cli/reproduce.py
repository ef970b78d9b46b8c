"""``warpfinger reproduce``: the paper's study in one command (:mod:`warpfinger.study.reproduce`)."""

from __future__ import annotations


def register(sub) -> None:
    from warpfinger.cli import HelpFormatter

    p = sub.add_parser(
        "reproduce", formatter_class=HelpFormatter,
        help="the paper's study of the default finger: simulate, fit, sweep, report",
        description="Mesh the default finger; simulate 4, 10 and 19 kPa pressurise / hold / "
                    "release and a held-out random schedule; fit tip readouts from the "
                    "paper's points 2-5 (deflection and bend sensors) under the paper, lopo "
                    "and heldout-schedule protocols; run the sensor sweep and a noise study; "
                    "write USD and rerun files and DIR/report.md with figures, each of the "
                    "paper's claims with its number and PASS / FAIL. Finished case files in "
                    "DIR/run are reused when they come from the same scene and mesh.")
    p.add_argument("--out", default="runs/reproduce", metavar="DIR", help="output folder")
    p.add_argument("--quick", action="store_true",
                   help="coarse mesh (6 mm grid, one element through the walls), the same "
                        "schedules: the whole study in minutes, every claim's verdict as on "
                        "the default mesh (VALIDATION.md)")
    p.add_argument("--substrate", action="store_true",
                   help="also run the study with bend-sensor substrates "
                        "(--set substrate.enabled=true) into DIR/substrate and compare")
    p.add_argument("--device", default=None,
                   help="Warp device, cpu or cuda:N (default: the scene's [solver] device)")
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="cases simulated side by side on a local Dask cluster (default: "
                        "one worker per CPU core)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="simulate the cases on a running Dask cluster, tcp://HOST:PORT or a "
                        "scheduler file")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE",
                   help="override a key of the default scene (repeatable; after --quick's)")
    p.add_argument("--no-export", action="store_true", help="skip the USD and rerun files")
    p.set_defaults(run=cmd_reproduce)


def cmd_reproduce(args) -> int:
    from pathlib import Path

    from warpfinger.cli.simulate import _check_device
    from warpfinger.study.reproduce import StudyOptions, run_study

    if args.device is not None:
        _check_device(args.device)
    options = StudyOptions(out=Path(args.out), quick=args.quick, substrate=args.substrate,
                           device=args.device, overrides=tuple(args.overrides),
                           jobs=args.jobs, scheduler=args.scheduler,
                           exports=not args.no_export,
                           command=args.command_line)
    summary = run_study(options)
    for claim in summary["claims"]:
        print(f"{claim['status']:4s}  {claim['id']}: {claim['measured']}")
    print(f"wrote {Path(args.out) / 'report.md'}")
    return 0
