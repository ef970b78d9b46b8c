"""``warpfinger export RUN_DIR``: USD, rerun and ParaView files from a saved run.

Reads the cases of a run directory (docs/run-format.md) and replays their frames into
the exporters, without re-simulating. Every output is written atomically.

The same flags serve ``warpfinger simulate``: :func:`add_output_args` adds them to a
parser, :func:`check_output_args` validates them, :func:`open_exporters` returns an
:class:`Exporters` that fans ``begin`` / ``add_frame`` / ``end`` out to every requested
format.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

from warpfinger.export.frames import ExportError


def add_output_args(p: argparse.ArgumentParser, *, vtk: bool = True) -> None:
    """Add ``--usd --usd-format --rrd --spawn --connect [--vtk] --frame-stride`` to ``p``."""
    p.add_argument("--usd", metavar="DIR", default=None,
                   help="write DIR/<case>.usdc (or .usda), one per case")
    p.add_argument("--usd-format", choices=("usdc", "usda"), default=argparse.SUPPRESS,
                   help="USD encoding: usdc (binary, the default) or usda (text)")
    p.add_argument("--rrd", metavar="FILE", default=None,
                   help="write all cases into one rerun recording FILE.rrd")
    p.add_argument("--spawn", action="store_true", help="stream to a newly started rerun viewer")
    p.add_argument("--connect", metavar="ADDR", default=None,
                   help="stream to a running rerun viewer at HOST:PORT or a rerun+http:// URL")
    if vtk:
        p.add_argument("--vtk", metavar="DIR", default=None,
                       help="write DIR/<case>.pvd over per-frame .vtu files (ParaView)")
    p.add_argument("--frame-stride", type=int, default=1, metavar="N",
                   help="keep every N-th output frame in these files")


def register(sub) -> None:
    from warpfinger.cli import HelpFormatter

    p = sub.add_parser(
        "export", help="write USD / rerun / ParaView files of a saved run",
        description="Write a saved run's cases as USD animations (one file per case), one "
                    "rerun recording, and/or ParaView .pvd/.vtu series.",
        formatter_class=HelpFormatter)
    p.add_argument("run_dir", metavar="RUN_DIR", help="a run directory from warpfinger simulate")
    add_output_args(p)
    p.add_argument("--case", dest="cases", action="append", default=argparse.SUPPRESS,
                   metavar="NAME", help="export only this case (repeatable; all when not given)")
    p.set_defaults(run=cmd_export)


def wants_output(args) -> bool:
    """Whether any export flag of :func:`add_output_args` was given."""
    return bool(args.usd or args.rrd or getattr(args, "vtk", None) or args.spawn
                or args.connect)


def check_output_args(args, *, required: bool = False) -> None:
    """Reject contradictory (or, if ``required``, empty) requests with one :class:`ExportError`."""
    from warpfinger.export.frames import check_stride
    from warpfinger.export.rerun import check_rrd_path, grpc_url

    usd_format = getattr(args, "usd_format", None)
    if usd_format is not None and not args.usd:
        raise ExportError(f"--usd-format {usd_format}: needs --usd DIR")
    if required and not wants_output(args):
        raise ExportError("export: nothing to write: give --usd DIR, --rrd FILE, --vtk DIR, "
                          "--spawn or --connect ADDR")
    if args.spawn and args.connect:
        raise ExportError("--spawn and --connect: give at most one of them")
    check_stride(args.frame_stride)
    if args.rrd:
        check_rrd_path(args.rrd)
    if args.connect:
        grpc_url(args.connect)
    for flag, value in (("--usd", args.usd), ("--vtk", getattr(args, "vtk", None))):
        if value and Path(value).exists() and not Path(value).is_dir():
            raise ExportError(f"{flag} {value}: exists and is not a directory")


class Exporters:
    """Several exporters driven as one: ``begin`` / ``add_frame`` / ``end``, then ``close``.

    Used as a context manager, an exception (or Ctrl-C) aborts them all: no USD or rerun
    file appears, and a ParaView series keeps only its complete frames.
    """

    def __init__(self, exporters: list):
        self.exporters = exporters
        self.needs_volume = any(type(e).__name__ == "ExporterVTK" for e in exporters)
        """True when some exporter needs ``Frame.node_points`` (every node's position)."""

    def begin(self, info) -> None:
        for e in self.exporters:
            e.begin(info)

    def add_frame(self, frame) -> None:
        for e in self.exporters:
            e.add_frame(frame)

    def end(self) -> None:
        for e in self.exporters:
            e.end()

    def abort(self) -> None:
        for e in self.exporters:
            e.abort()

    def close(self) -> list[Path]:
        """Close every exporter; return the files written (USD, ParaView, then rerun)."""
        written = []
        for e in self.exporters:
            result = e.close()
            written += [p for p in (result if isinstance(result, list) else [result])
                        if p is not None]
        return written

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.abort()
        return False


def open_exporters(args, case_names) -> Exporters:
    """The exporters the flags of :func:`add_output_args` ask for (maybe none).

    Args:
        args: Parsed arguments (``check_output_args`` first).
        case_names: File stems of the cases to come (for the rerun blueprint).
    """
    exporters = []
    stride = args.frame_stride
    if args.usd:
        from warpfinger.export.usd import ExporterUSD

        exporters.append(ExporterUSD(args.usd, usd_format=getattr(args, "usd_format", "usdc"),
                                     frame_stride=stride))
    if getattr(args, "vtk", None):
        from warpfinger.export.vtk import ExporterVTK

        exporters.append(ExporterVTK(args.vtk, frame_stride=stride))
    if args.rrd or args.spawn or args.connect:
        from warpfinger.export.rerun import ExporterRerun

        exporters.append(ExporterRerun(args.rrd, spawn=args.spawn, connect=args.connect,
                                       frame_stride=stride, case_names=list(case_names)))
    return Exporters(exporters)


def select_cases(cases, names):
    """The cases named in ``names`` (by case name or file stem), all when empty."""
    if not names:
        return cases
    by_name = {}
    for c in cases:
        by_name[c.name] = by_name[c.path.name.removesuffix(".npz")] = c
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ExportError(f"--case {unknown[0]}: not in the run (cases: "
                          f"{', '.join(sorted({c.name for c in cases}))})")
    return [by_name[n] for n in dict.fromkeys(names)]


def cmd_export(args, stream=None, out=None) -> int:
    """Run ``warpfinger export``; progress goes to ``stream``, the written paths to ``out``."""
    from warpfinger.export.frames import case_frames, case_info
    from warpfinger.run.runs import load_run

    stream = sys.stderr if stream is None else stream
    out = sys.stdout if out is None else out
    check_output_args(args, required=True)
    cases = select_cases(load_run(args.run_dir), getattr(args, "cases", []))
    infos = [case_info(c) for c in cases]
    if args.vtk:
        missing = [c.name for c, i in zip(cases, infos) if i.rest_points is None or i.tets is None
                   or i.material is None or "node_points_m" not in c.arrays]
        if missing:
            raise ExportError(f"--vtk: case {missing[0]} lacks node_points_m, rest_points_m, "
                              "tets or a readable scene_toml")
    with open_exporters(args, [i.file_stem for i in infos]) as exporters:
        for case, info in zip(cases, infos):
            exporters.begin(info)
            for frame in case_frames(case, volume=exporters.needs_volume):
                exporters.add_frame(frame)
            exporters.end()
            kept = (f" (kept every {args.frame_stride})" if args.frame_stride > 1 else "")
            print(f"exported {case.name}: {len(case.time)} frames{kept}", file=stream)
        written = exporters.close()
    for path in written:
        print(f"wrote {path}", file=out)
    return 0
