"""The ``warpfinger`` command: one entry point, one sub-command per job.

Every error a user can cause is a :class:`~warpfinger.errors.WarpfingerError`; it is
printed as one line on stderr and the command exits with status 2.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from warpfinger import __version__
from warpfinger.errors import WarpfingerError


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Shows a flag's default in ``--help`` only when it has one worth showing."""

    def _get_help_string(self, action):
        shown = "default:" in (action.help or "")
        if shown or action.default in (None, False, [], argparse.SUPPRESS):
            return action.help
        return super()._get_help_string(action)


def scene_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("scene", help="scene file, or a built-in scene name (pneunet, cantilever)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.KEY=VALUE",
                   help="override a scene key (repeatable), e.g. --set mesh.max_size_mm=2")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="warpfinger",
        description="Pneumatic soft-finger simulation in NVIDIA Warp, and sensor placement "
                    "for linear tip readouts.",
        formatter_class=HelpFormatter)
    parser.add_argument("--version", action="version", version=f"warpfinger {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _register_mesh(sub)

    # Sub-commands that live in their own modules; each has ``register(subparsers)``.
    from warpfinger.cli import design, export, reproduce, simulate, sweep

    for module in (simulate, export, sweep, reproduce, design):
        module.register(sub)
    for command in sub.choices.values():
        command.add_argument("--verbose", action="store_true",
                             help="show Warp's start-up and module-load lines")
    return parser


def _register_mesh(sub) -> None:
    mesh = sub.add_parser("mesh", help="mesh a scene's finger and print a summary",
                          formatter_class=HelpFormatter)
    scene_args(mesh)
    mesh.add_argument("--max-size-mm", type=float, default=None, metavar="H",
                      help="largest grid spacing [mm] (default: the scene's mesh.max_size_mm)")
    mesh.add_argument("--out", default=None, metavar="FILE",
                      help="write the mesh to FILE.npz (warpfinger arrays) or FILE.vtu (ParaView)")
    mesh.add_argument("--json", action="store_true", help="print the summary as JSON")
    mesh.set_defaults(run=cmd_mesh)


def cmd_mesh(args) -> int:
    from pathlib import Path

    from warpfinger.errors import MeshError
    from warpfinger.geometry.mesh import save_mesh
    from warpfinger.geometry.mesher import build_mesh, expected_volumes
    from warpfinger.scene import load_scene

    overrides = list(args.overrides)
    if args.max_size_mm is not None:
        overrides.append(f"mesh.max_size_mm={args.max_size_mm!r}")
    if args.out and Path(args.out).suffix.lower() not in (".npz", ".vtu"):
        raise MeshError(f"--out {args.out}: the extension must be .npz or .vtu")
    scene = load_scene(args.scene, overrides)
    mesh = build_mesh(scene)
    summary = {"scene": scene.name, "max_size_mm": scene.mesh.max_size * 1e3,
               "min_layers": scene.mesh.min_layers, **mesh.summary()}
    expected = expected_volumes(scene)
    if expected is not None:
        summary["expected_solid_volume_mm3"] = expected[0] * 1e9
        summary["expected_cavity_volume_mm3"] = expected[1] * 1e9
    if args.out:
        summary["out"] = str(save_mesh(mesh, args.out))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(_mesh_text(summary))
    return 0


def _mesh_text(s: dict) -> str:
    exp_solid = s.get("expected_solid_volume_mm3")
    exp_cav = s.get("expected_cavity_volume_mm3")
    lines = [
        f"{s['scene']}: {s['node_count']:,} nodes, {s['tet_count']:,} tets "
        f"(grid spacing <= {s['max_size_mm']:g} mm, >= {s['min_layers']} elements through walls)",
        f"  solid volume    {s['solid_volume_mm3']:,.3f} mm^3"
        + (f"  (closed form {exp_solid:,.3f})" if exp_solid is not None else ""),
        f"  cavity volume   {s['cavity_volume_mm3']:,.3f} mm^3 in {s['cavity_count']} cavity(ies)"
        + (f"  (closed form {exp_cav:,.3f})" if exp_cav is not None else ""),
        f"  chambers        {s['chamber_count']}",
        f"  pressure faces  {s['pressure_face_count']:,}",
        f"  fixed nodes     {s['fixed_node_count']:,}",
        f"  bottom nodes    {s['bottom_node_count']:,}",
        f"  min tet volume  {s['min_tet_volume_mm3']:.4g} mm^3",
    ]
    if "out" in s:
        lines.append(f"wrote {s['out']}")
    return "\n".join(lines)


def main(argv=None) -> int:
    """Run the command line; return the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    # The command line as given, for the records that name it (summary.json, report.md).
    args.command_line = shlex.join(["warpfinger", *(sys.argv[1:] if argv is None else argv)])
    try:
        from warpfinger.warp_runtime import init_warp

        init_warp(args.verbose)
        return args.run(args)
    except WarpfingerError as exc:
        print(f"warpfinger: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("warpfinger: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
