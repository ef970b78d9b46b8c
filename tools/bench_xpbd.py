"""Simulated seconds per wall second of SolverXPBD and SolverExplicit at matched accuracy.
A finger pressurise / hold / release case from one settled state; tip error per frame.

Both solvers start from the explicit solver's settled state and follow the same pressure
schedule frame by frame (100 Hz). The explicit run is the reference; an XPBD run matches it
when its tip is within 3 % of the explicit run's peak tip displacement at every frame
(a per-frame relative error has no meaning at the frames where the tip passes zero).
Writes the section "XPBD solver against the explicit solver (tools/bench_xpbd.py)".

Usage: python tools/bench_xpbd.py [--max-size-mm 6] [--layers 1] [--substeps 0 64 32 16]
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np
import warp as wp

import validation_md

from warpfinger.run.cases import plan_cases
from warpfinger.fem.contact import ContactPenalty
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.sensing.probes import make_probes
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.stepping import Stepper
from warpfinger.fem.solvers.xpbd import SolverXPBD

ROOT = Path(__file__).resolve().parents[1]
SECTION = "XPBD solver against the explicit solver (tools/bench_xpbd.py)"


def write_section(name: str, body: str) -> None:
    """Replace (or append) the section ``## name`` of BENCHMARKS.md."""
    validation_md.write_section(name, body, file="BENCHMARKS.md")


class _Config:
    """The scene's solver settings with the XPBD ones replaced (substeps 0: automatic)."""

    def __init__(self, base, iterations, substeps=0, cfl=None):
        for name in ("volumetric", "xpbd_cfl", "damping"):
            setattr(self, name, getattr(base, name))
        self.xpbd_iterations, self.xpbd_substeps = iterations, substeps
        if cfl is not None:
            self.xpbd_cfl = cfl


def level_finger(max_size_mm, layers, ramp_s, hold_s, contact: bool, device="cpu"):
    """The default finger's scene (grid, layers, a level case's ramp / hold / release = ramp,
    contact on or off), its mesh, model and probes."""
    scene = load_scene("pneunet", [
        f"mesh.max_size_mm={max_size_mm}", f"mesh.min_layers={layers}",
        f"pressure.ramp_s={ramp_s}", f"pressure.hold_s={hold_s}",
        f"pressure.release_s={ramp_s}", f"contact.enabled={'true' if contact else 'false'}"])
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh, device=device), make_probes(scene, mesh)


def run(solver, model, probes, settled, schedule, frames, rate, substeps=None):
    """Tip displacement per frame [m], shape (frames + 1, 3); wall time [s]; steps."""
    a, b, control = model.state(), model.state(), model.control()
    a.assign(settled)
    tip0 = probes.read(settled.positions())[0]

    def on_step(t, c):
        c.set_pressure(float(schedule.value(t)))

    tips = [np.zeros(3)]
    stepper = Stepper(solver, control, on_load=on_step)   # the loop of ``simulate``
    wp.synchronize_device(model.device)
    start = time.perf_counter()
    for frame in range(1, frames + 1):
        a, b = stepper.frame(a, b, frame / rate, substeps=substeps or None)
        tips.append(probes.read(a.positions())[0] - tip0)
    wp.synchronize_device(model.device)
    return np.array(tips), time.perf_counter() - start, stepper.step


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--max-size-mm", type=float, default=6.0)
    p.add_argument("--layers", type=int, default=1)
    p.add_argument("--pressure-kpa", type=float, default=10.0)
    p.add_argument("--ramp-s", type=float, default=0.2)
    p.add_argument("--hold-s", type=float, default=0.1)
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--substeps", type=int, nargs="+", default=[0, 64, 32, 16],
                   help="XPBD substeps per frame (0: automatic, SolverXPBD.frame_substeps)")
    p.add_argument("--auto-cfl", type=float, nargs="+", default=None,
                   help="xpbd_cfl of the automatic substep (--substeps 0), one run each; "
                        "default the scene's")
    p.add_argument("--contact", choices=("on", "off"), default="on")
    p.add_argument("--device", default="cpu")
    p.add_argument("--section", default=SECTION,
                   help="BENCHMARKS.md section to write (another pressure or mesh: its own)")
    p.add_argument("--no-md", action="store_true")
    args = p.parse_args(argv)
    from warpfinger.warp_runtime import init_warp

    init_warp()
    scene, mesh, model, probes = level_finger(args.max_size_mm, args.layers, args.ramp_s,
                                              args.hold_s, args.contact == "on", args.device)
    spec = plan_cases(scene, schedule="levels", levels=[args.pressure_kpa * 1e3])[0]
    rate = scene.output.frame_rate
    frames = int(round(spec.schedule.duration_s * rate))

    def contact():
        return ContactPenalty.from_config(model, scene.contact)

    ex = SolverExplicit(model, scene.solver, contact=contact(), deviatoric="element")
    settled, control = model.state(), model.control()
    assert ex.relax(settled, control, tol=1e-4).converged
    ref, wall_ex, steps_ex = run(ex, model, probes, settled, spec.schedule, frames, rate)
    peak = float(np.linalg.norm(ref, axis=1).max())
    sim = frames / rate
    rows = [("explicit", "-", steps_ex, wall_ex, 0.0)]
    failures = []
    print(f"explicit: {steps_ex} steps, {wall_ex:.1f} s, peak tip {peak * 1e3:.2f} mm",
          flush=True)
    runs = []
    for n in args.substeps:
        runs += [(n, c) for c in (args.auto_cfl or [None])] if n == 0 else [(n, None)]
    for n, cfl in runs:
        xs = SolverXPBD(model, _Config(scene.solver, args.iterations, n, cfl), contact=contact())
        label = n or (f"auto, xpbd_cfl {xs.cfl_safety:g}" if args.auto_cfl else "auto")
        try:
            tips, wall, steps = run(xs, model, probes, settled, spec.schedule, frames, rate,
                                    substeps=n)
            err = float(np.linalg.norm(tips - ref, axis=1).max() / peak)
        except Exception as exc:  # a blow-up is a result here: report it
            print(f"xpbd substeps {label}: {exc}", flush=True)
            rows.append((f"XPBD, {args.iterations} it", label, 0, float("nan"), float("nan")))
            failures.append((label, str(exc).split(". Hint")[0]))
            continue
        rows.append((f"XPBD, {args.iterations} it",
                     n or f"{label} ({math.ceil(steps / frames)} mean)", steps, wall, err))
        print(f"xpbd substeps {label}: {steps} steps, {wall:.1f} s, max error {err:.4f}",
              flush=True)
    cmd = "python tools/bench_xpbd.py " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = [f"Command: `{cmd.strip()}`. Default finger, grid {args.max_size_mm:g} mm, "
             f"{args.layers} element(s) through the walls ({model.tet_count:,} tets), "
             f"contact {args.contact}, nodal volume; {args.pressure_kpa:g} kPa pressurise "
             f"{args.ramp_s:g} s / hold {args.hold_s:g} s / release {args.ramp_s:g} s, "
             f"{frames} frames at {rate:g} Hz, both from the explicit solver's settled state. "
             f"Error: largest tip distance to the explicit run over all frames / the explicit "
             f"run's peak tip displacement ({peak * 1e3:.2f} mm). Warp {wp.config.version} on "
             f"{args.device} ({platform.machine()}, one core; shared machine, timings noisy). "
             f"{time.strftime('%Y-%m-%d')}.", "",
             "| solver | substeps per frame | substep [us] | wall [s] | simulated s per "
             "wall s | max tip error |", "|---|---|---|---|---|---|"]
    for name, n, steps, wall, err in rows:
        if not steps:
            h = f"{sim / frames / n * 1e6:.1f}" if isinstance(n, int) else "-"
            lines.append(f"| {name} | {n} | {h} | failed | - | - |")
            continue
        h = sim / steps * 1e6
        lines.append(f"| {name} | {n} | {h:.1f} | {wall:.1f} | {sim / wall:.4f} | "
                     f"{err * 100:.2f} % |")
    if failures:
        lines += ["", *(f"- XPBD at {n} substeps per frame failed: {msg}." for n, msg in failures)]
    body = "\n".join(lines) + "\n"
    print(body)
    if not args.no_md:
        write_section(args.section, body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
