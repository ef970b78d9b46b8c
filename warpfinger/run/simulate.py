"""Running cases: settle under gravity, follow a load schedule, record frames, write files.

Each case starts from the rest shape, relaxes to static equilibrium under gravity at
zero load (the settled state, from which all displacements are measured), and then
follows its schedule: transient (symplectic Euler at a stable step, several steps per
output frame) or quasi-static (relaxed to equilibrium at every frame). Every frame is
checked for blow-up before it is recorded, so a failed case keeps its good frames in
``<case>.partial.npz`` and nothing non-finite reaches disk.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
import math
import os
from pathlib import Path
import sys
import time

import numpy as np

from warpfinger.run.cases import CaseSpec
from warpfinger.errors import WarpfingerError
from warpfinger.geometry.mesh import cavity_volumes
from warpfinger.sensing.probes import make_probes, tip_face_weights
from warpfinger.run.progress import Progress
from warpfinger.fem.solvers.equilibrium import Equilibrium, equilibrium_for  # noqa: F401
from warpfinger.fem.solvers.stepping import Stepper
from warpfinger.run.runs import write_case, write_summary
from warpfinger.warp_runtime import init_warp

RELAX_TOL = 1e-4
"""Equilibrium tolerance of the settle and quasi-static solves: largest free-node residual
force over the largest nodal load (gravity, pressure or tip force)."""


@dataclass
class Recording:
    """Frames of one case, appended one by one (lists until :meth:`arrays`)."""

    time: list = field(default_factory=list)
    load: list = field(default_factory=list)
    positions: list = field(default_factory=list)
    reaction: list = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.time)


class CaseRunner:
    """Simulates the cases of one scene on one model; the mesh and model are built once."""

    def __init__(self, scene, mesh, *, device: str = "cpu", quasi_static: bool | None = None,
                 duration: float | None = None, stream=sys.stderr):
        from warpfinger.fem.contact import ContactPenalty
        from warpfinger.fem.model import build_model
        from warpfinger.fem.solvers import solver_class
        from warpfinger.fem.solvers.base import device_terms
        from warpfinger.fem.substrate import SubstrateStrip

        if quasi_static is not None and quasi_static != scene.solver.quasi_static:
            # The case files' scene must say how they were made.
            from warpfinger.scene import apply_override, scene_from_dict

            data = copy.deepcopy(scene.data)
            apply_override(data, f"solver.quasi_static={str(bool(quasi_static)).lower()}")
            scene = scene_from_dict(data, name=scene.name, path=scene.path)
        self.scene, self.mesh = scene, mesh
        self.quasi_static = scene.solver.quasi_static
        self.duration, self.stream = duration, stream
        self.probes = make_probes(scene, mesh)
        self.model = build_model(scene, mesh, device=device)
        if scene.tip_load is not None:
            nodes, weights = tip_face_weights(mesh)
            self.model.set_point_load(nodes, weights)
        self.contact = ContactPenalty.from_config(self.model, scene.contact)
        self.substrate = SubstrateStrip.from_scene(self.model, scene)
        terms = device_terms(self.contact, self.substrate)
        self.solver = solver_class(scene.solver.kind)(self.model, scene.solver, terms=terms)
        self.equilibrium = equilibrium_for(scene.solver, self.solver)
        self.static = getattr(self.equilibrium, "static", None)   # the Newton solver, if any
        self.node_mass = self.model.node_mass.numpy().astype(np.float64)
        self.gravity = np.asarray(scene.gravity.acceleration, dtype=np.float64)
        self.surface_ids, self.surface_faces = _surface_subset(mesh)
        if mesh.order == 1:
            self._dm_inv = self.model.tet_dm_inv.numpy().astype(np.float64)
        else:   # F at the corners of each quadratic element (sensing.deformation)
            from warpfinger.sensing.deformation import CORNERS, ElementGradients

            self._corner_F = ElementGradients(self.model.rest_positions_np, mesh.tets, CORNERS)
        self._settled, self._settle_result = None, None

    # --- loads --------------------------------------------------------------------------

    def _apply(self, control, spec: CaseSpec | None, t: float) -> float:
        value = 0.0 if spec is None else float(spec.schedule.value(t))
        if spec is not None and spec.load == "tip_load":
            d = np.asarray(self.scene.tip_load.direction, dtype=np.float64)
            self._write(control.point_force, control.set_point_force,
                        (value * d / np.linalg.norm(d)).reshape(1, 3))
        elif self.model.cavity_count:
            self._write(control.pressure, control.set_pressure, value)
        return value

    def _write(self, array, setter, value) -> None:
        """``setter(value)``; on the CPU through a cached view of ``array``'s memory: the
        same float32 rounding (NumPy's cast), without a temporary array per step
        (BENCHMARKS.md, "Explicit step inside simulate")."""
        if not array.device.is_cpu:
            setter(value)
            return
        views = self.__dict__.setdefault("_host_views", {})
        entry = views.get(id(array))
        if entry is None or entry[0] is not array:
            if len(views) > 8:
                views.clear()
            entry = views[id(array)] = (array, array.numpy())
        entry[1][...] = value

    # --- settling ------------------------------------------------------------------------

    def settle(self):
        """Relax to equilibrium under gravity at zero load, once for all cases of a run.

        Every case starts from this state (zero velocity), so the settled state and the
        displacements measured from it are the same in every case of a run.

        Raises:
            WarpfingerError: if the relaxation does not converge within its step budget.
        """
        if self._settled is None:
            state, control = self.model.state(), self.model.control()
            self._apply(control, None, 0.0)
            result = self.equilibrate(state, control)
            self.solver.check(state, 0, 0.0)
            if not result.converged:
                raise WarpfingerError(
                    f"settling under gravity did not converge in {result.steps} steps "
                    f"(residual {result.residual:.3g}, motion {result.motion:.3g}); hint: try a "
                    "coarser mesh")
            self._settled, self._settle_result = state, result
        return self._settle_result

    def equilibrate(self, state, control, previous=None) -> Equilibrium:
        """Static equilibrium under ``control`` in place on ``state``, by the scene's
        ``solver.equilibrium`` method (see :class:`warpfinger.scene.SolverConfig`);
        ``previous``: the loads ``state`` is in equilibrium under (Newton follows the load
        path from them)."""
        return self.equilibrium.solve(state, control, tol=RELAX_TOL, previous=previous)

    # --- one case -----------------------------------------------------------------------

    def run(self, spec: CaseSpec) -> dict:
        """Simulate one case; return its arrays (docs/run-format.md) and statistics."""
        solver, model = self.solver, self.model
        a, b = model.state(), model.state()
        control, previous = model.control(), model.control()
        started = time.perf_counter()
        settle = self.settle()
        a.assign(self._settled)
        # Rounded as the frames are stored (float32), so that frame 0 is the settled state.
        settled = a.positions().astype(np.float32).astype(np.float64)
        rate = self.scene.output.frame_rate
        duration = spec.schedule.duration_s if self.duration is None else self.duration
        frame_count = int(math.floor(duration * rate + 1e-9)) + 1
        rec = Recording()
        stats = {"steps": 0, "equilibrium": settle.method, "settle_steps": int(settle.steps),
                 "settle_residual": float(settle.residual),
                 "settle_motion": float(settle.motion), "dt_min_s": math.inf,
                 "dt_max_s": 0.0, "relax_steps": 0}
        self._record(rec, a, control, 0.0, self._apply(control, spec, 0.0))
        bar = Progress(spec.name, duration, "s", stream=self.stream)
        stepper = Stepper(solver, control, on_load=lambda t_, c: self._apply(c, spec, t_))
        t = 0.0
        failure = None
        try:
            for frame in range(1, frame_count):
                t_frame = frame / rate
                if self.quasi_static:
                    for name in ("pressure", "point_force", "target"):
                        getattr(previous, name).assign(getattr(control, name))
                    value = self._apply(control, spec, t_frame)
                    result = self.equilibrate(a, control, previous)
                    stats["relax_steps"] += int(result.steps)
                    if result.method == "newton+relax":
                        stats["frames_relaxed_past_limit"] = (
                            stats.get("frames_relaxed_past_limit", 0) + 1)
                    if not result.converged:
                        raise WarpfingerError(
                            f"frame {frame} (t = {t_frame:g} s, load {value:g}): the "
                            f"quasi-static solve did not converge in {result.steps} steps "
                            f"(residual {result.residual:.3g}); hint: run it transient")
                    t = t_frame
                    solver.check(a, stepper.step, t)
                else:
                    a, b = stepper.frame(a, b, t_frame)
                    t = t_frame
                    value = self._apply(control, spec, t)
                self._record(rec, a, control, t, value)
                bar.update(t, f"load {value:.4g}")
        except WarpfingerError as exc:
            failure = exc
        stats.update(steps=stepper.step, dt_min_s=stepper.dt_min, dt_max_s=stepper.dt_max,
                     substep_replans=stepper.replans, solver_settings=solver.summary_fields())
        stats["contact"] = self._contact_stats(a)
        stats["wall_s"] = bar.close("" if failure is None else "(failed)")
        stats["wall_s"] = time.perf_counter() - started
        arrays = self._arrays(spec, rec, settled)
        arrays["complete"] = np.bool_(failure is None)
        return {"arrays": arrays, "stats": stats, "failure": failure}

    def _contact_stats(self, state) -> dict | str:
        """What the contact did in a case, for ``summary.json``."""
        c = self.contact
        if c is None:
            return "off"
        return {"model": "penalty, vertex-triangle, frictionless",
                "thickness_mm": c.thickness * 1e3,
                "area_stiffness_pa_per_m": c.area_stiffness,
                "verlet_list_builds": c.list_builds,
                "final_pass_through_mm": c.penetration(state) * 1e3}

    def _record(self, rec: Recording, state, control, t: float, value: float) -> None:
        positions = state.positions()
        forces = self.solver.compute_forces(state, control).numpy().astype(np.float64)
        fixed = self.mesh.fixed_nodes
        # Clamp reaction: what holds the fixed nodes in place against every other force.
        reaction = -(forces[fixed].sum(axis=0)
                     + self.node_mass[fixed].sum() * self.gravity)
        rec.time.append(t)
        rec.load.append(value)
        rec.positions.append(positions.astype(np.float32))
        rec.reaction.append(reaction)

    def _arrays(self, spec: CaseSpec, rec: Recording, settled: np.ndarray) -> dict:
        mesh, probes = self.mesh, self.probes
        pos = np.stack(rec.positions) if rec.positions else np.zeros((0, mesh.node_count, 3),
                                                                        np.float32)
        pos64 = pos.astype(np.float64)
        reads = [probes.read(p) for p in pos64]
        tip0, paper0, line0 = probes.read(settled)
        load = np.asarray(rec.load, dtype=np.float64)
        cavity_count = mesh.cavity_count
        pressure = (np.repeat(load[:, None], cavity_count, axis=1) if spec.load == "pressure"
                    else np.zeros((len(load), cavity_count)))
        vols = np.array([self._cavity_volumes(p) for p in pos64]).reshape(len(load),
                                                                          cavity_count)
        direction = (np.asarray(self.scene.tip_load.direction) / np.linalg.norm(
            self.scene.tip_load.direction) if spec.load == "tip_load" else np.zeros(3))
        surface_cavity = _surface_face_cavity(mesh)
        return {
            "case": np.str_(spec.name), "kind": np.str_(spec.kind),
            "level_pa": np.float64(spec.level if spec.load == "pressure" else math.nan),
            "seed": np.int64(spec.seed),
            "time_s": np.asarray(rec.time, dtype=np.float64),
            "pressure_pa": pressure,
            "tip_force_n": load[:, None] * direction[None, :],
            "tip_m": np.array([r[0] for r in reads]).reshape(-1, 3),
            "settled_tip_m": tip0,
            "paper_points_m": np.array([r[1] for r in reads]).reshape(-1, 6, 3),
            "bottom_line_s_m": probes.line_s,
            "bottom_line_m": np.array([r[2] for r in reads]).reshape(-1, len(probes.line_s), 3),
            "settled_bottom_line_m": line0,
            "surface_faces": self.surface_faces,
            "surface_face_cavity": surface_cavity,
            "surface_node_ids": self.surface_ids,
            "surface_rest_m": mesh.points[self.surface_ids],
            "surface_points_m": pos[:, self.surface_ids],
            "node_points_m": pos,
            "rest_points_m": mesh.points,
            "tets": mesh.tets,
            "element_order": np.int64(mesh.order),
            "cavity_volume_m3": vols,
            "clamp_reaction_n": np.asarray(rec.reaction, dtype=np.float64).reshape(-1, 3),
            "peak_stretch": np.array([self._peak_stretch(p) for p in pos64]),
            "scene_toml": np.str_(self.scene.to_toml()),
        }

    def _cavity_volumes(self, positions: np.ndarray) -> np.ndarray:
        """Volume of each cavity [m^3] at node ``positions``: enclosed by its flat pressure
        faces (linear tets), or exactly by its curved 6-node faces (quadratic tets, the
        volume the pressure works on, ``fem.terms.pressure_curved``)."""
        mesh = self.mesh
        if mesh.order == 1 or mesh.pressure_faces6 is None or not mesh.cavity_count:
            return cavity_volumes(positions, mesh.pressure_faces, mesh.pressure_face_cavity,
                                  mesh.cavity_count)
        from warpfinger.fem.terms.pressure_curved import enclosed_volume6

        return -enclosed_volume6(positions, np.asarray(mesh.pressure_faces6),
                                 np.asarray(mesh.pressure_face6_cavity), mesh.cavity_count)

    def _peak_stretch(self, positions: np.ndarray) -> float:
        """Largest principal stretch over all elements, sqrt(max eig(F^T F)); for quadratic
        elements over their corners, where a straight-sided element's peak is
        (``warpfinger.sensing.deformation``)."""
        if self.mesh.order != 1:
            from warpfinger.sensing.deformation import largest_stretch

            return float(largest_stretch(self._corner_F.at(positions)).max())
        x = positions[self.mesh.tets]
        ds = (x[:, 1:] - x[:, :1]).transpose(0, 2, 1)
        F = ds @ self._dm_inv
        return float(np.sqrt(np.linalg.eigvalsh(np.swapaxes(F, 1, 2) @ F).max()))


def _surface_subset(mesh) -> tuple[np.ndarray, np.ndarray]:
    """(surface vertex ids (V,), surface faces in them (K, 3)): every node of a boundary
    triangle, so on a quadratic mesh (whose ``surface_faces`` are the four flat
    sub-triangles of each 6-node face) the edge nodes on the surface too."""
    ids, faces = np.unique(mesh.surface_faces, return_inverse=True)
    return ids.astype(np.int32), faces.reshape(-1, 3).astype(np.int32)


def _surface_face_cavity(mesh) -> np.ndarray:
    """Cavity id of each boundary face, -1 on the outer surface."""
    out = np.full(len(mesh.surface_faces), -1, dtype=np.int32)
    if len(mesh.pressure_faces):
        key = {tuple(sorted(f)): c for f, c in zip(mesh.pressure_faces.tolist(),
                                                    mesh.pressure_face_cavity.tolist())}
        for i, f in enumerate(mesh.surface_faces.tolist()):
            out[i] = key.get(tuple(sorted(f)), -1)
    return out


def _reused_cases(runner: CaseRunner, cases: list[CaseSpec], out_dir: Path, force: bool,
                  stream) -> tuple[dict, list[CaseSpec]]:
    """(summary entries of the finished cases ``out_dir`` already holds, cases to simulate).

    The rule is :func:`warpfinger.run.runs.finished_cases`: finished case files of this
    resolved scene and mesh are kept (``force``: those of ``cases`` are simulated again);
    a file of another scene or mesh stops the run before anything is written. Each
    skipped case is said on ``stream``, one line each.
    """
    from warpfinger.run.runs import expected_frames, finished_cases, load_summary

    rate = runner.scene.output.frame_rate
    frames = {spec.name: expected_frames(spec.schedule.duration_s if runner.duration is None
                                         else runner.duration, rate) for spec in cases}
    found = finished_cases(out_dir, runner.scene.to_toml(), runner.mesh, frames)
    old = load_summary(out_dir).get("cases", {}) if found else {}
    planned = {spec.name for spec in cases}
    entries, todo = {}, []
    for name, done in found.items():
        if not (force and name in planned):
            entries[name] = done.entry(old.get(name))
    for spec in cases:
        if spec.name in entries:
            if stream is not None:
                print(f"{spec.name}: finished in {found[spec.name].path} (same scene and "
                      "mesh), skipped; --force simulates it again", file=stream)
        else:
            todo.append(spec)
    return entries, todo


def _export_case(exporters, path: Path) -> None:
    from warpfinger.export.frames import case_frames, case_info
    from warpfinger.run.runs import load_case

    case = load_case(path)
    exporters.begin(case_info(case))
    for frame in case_frames(case, volume=exporters.needs_volume):
        exporters.add_frame(frame)
    exporters.end()


def case_summary(spec: CaseSpec, result: dict) -> dict:
    """The ``summary.json`` entry of one case."""
    arrays, stats = result["arrays"], result["stats"]
    disp = arrays["tip_m"] - arrays["settled_tip_m"]
    mag = np.linalg.norm(disp, axis=1) if len(disp) else np.zeros(1)
    entry = {
        "kind": spec.kind, "load": spec.load, "frames": int(len(arrays["time_s"])),
        "complete": bool(arrays["complete"]),
        **{k: (None if isinstance(v, float) and not math.isfinite(v) else v)
           for k, v in stats.items()},
        "final_tip_displacement_mm": (disp[-1] * 1e3).tolist() if len(disp) else None,
        "peak_tip_displacement_mm": float(mag.max() * 1e3),
        "peak_stretch": float(arrays["peak_stretch"].max()) if len(disp) else None,
        "contact": stats.get("contact", "off"),
    }
    if spec.kind == "level":
        entry["level"] = spec.level
    if spec.seed >= 0:
        entry["seed"] = spec.seed
    if result["failure"] is not None:
        entry["failure"] = str(result["failure"])
    return entry


def simulate(scene, cases: list[CaseSpec], out_dir, *, device: str = "cpu",
             quasi_static: bool | None = None, duration: float | None = None,
             mesh=None, command: str = "", stream=sys.stderr, exporters=None,
             jobs: int | None = 1, force: bool = False,
             scheduler: str | None = None) -> dict:
    """Simulate ``cases`` of ``scene`` and write ``out_dir/<case>.npz`` and ``summary.json``.

    Args:
        exporters: A :class:`warpfinger.cli.export.Exporters` (USD, rerun, ParaView); each
            finished case is written to them from its saved file, exactly as
            ``warpfinger export`` would.
        jobs: Dask worker processes of a LocalCluster running cases side by side (None:
            min(cases, CPU cores)). The settled state is computed once here and handed to
            every worker, so each case's arrays are bit for bit those of ``jobs=1``; files,
            exports and the summary are still written here, in case order.
        scheduler: A running Dask cluster (``tcp://HOST:PORT`` or a scheduler file) for
            the cases instead of a LocalCluster (``jobs`` is then ignored).
        force: Simulate every case of ``cases`` again, also those ``out_dir`` holds
            finished (by default those are skipped, see :func:`_reused_cases`).

    Returns:
        The summary (also written to ``summary.json`` after every case): every finished
        case of the folder, the skipped ones read back from their files.

    Raises:
        WarpfingerError: a case that blew up (after its good frames were written).
        RunError: a case file of ``out_dir`` that is unreadable, or of another scene or
            mesh (before anything is written).
    """
    import warp as wp

    from warpfinger import __version__
    from warpfinger.geometry.mesher import build_mesh

    out_dir = Path(out_dir)
    mesh = build_mesh(scene) if mesh is None else mesh
    runner = CaseRunner(scene, mesh, device=device, quasi_static=quasi_static,
                        duration=duration, stream=stream)
    planned = cases
    earlier, cases = _reused_cases(runner, cases, out_dir, force, stream)
    job_count = _job_count(jobs, len(cases))
    # Workers first: an unreachable cluster stops the run before anything is computed
    # or written.
    with _workers(job_count, scheduler, len(cases)) as client:
        out_dir.mkdir(parents=True, exist_ok=True)
        if exporters is not None:   # the skipped cases, from their files, as if just run
            to_run = {spec.name for spec in cases}
            for spec in planned:
                if spec.name not in to_run:
                    _export_case(exporters, out_dir / f"{spec.name}.npz")
        summary = {"scene": scene.name, "warpfinger_version": __version__,
                   "warp_version": wp.config.version, "device": device,
                   "solver": scene.solver.kind, "quasi_static": runner.quasi_static,
                   "linear_solver": None if runner.static is None else runner.static.linear.name,
                   "command": command, "node_count": mesh.node_count, "tet_count": mesh.tet_count,
                   "element_order": mesh.order, "cases": earlier}
        for spec, result in _case_results(runner, cases, client, stream):
            summary["cases"][spec.name] = dict(case_summary(spec, result), command=command)
            if result["failure"] is None:
                path = write_case(out_dir, result["arrays"])
                if exporters is not None:
                    _export_case(exporters, path)
            elif len(result["arrays"]["time_s"]):
                write_case(out_dir, result["arrays"], partial=True)
            write_summary(out_dir, summary)
            if result["failure"] is not None:
                raise result["failure"]
        if not cases:   # every case was finished already: the summary still lists them all
            write_summary(out_dir, summary)
    return summary


# --- cases side by side on Dask workers ---------------------------------------------------


def _job_count(jobs: int | None, case_count: int) -> int:
    """Worker count: ``jobs``, or min(cases, usable CPU cores) for None; at least 1."""
    if jobs is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        return max(1, min(case_count, cores))
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise WarpfingerError(f"jobs = {jobs!r}: must be a positive whole number")
    return min(jobs, max(case_count, 1))


def _workers(jobs: int, scheduler: str | None, case_count: int):
    """A Dask client for the cases (``warpfinger.run.cluster.connect``): a LocalCluster of
    ``jobs`` processes, or the cluster at ``scheduler``; None (this process) for one job
    without a scheduler or nothing to run."""
    import contextlib

    if case_count == 0 or (jobs <= 1 and scheduler is None):
        return contextlib.nullcontext(None)
    from warpfinger.run.cluster import connect

    return connect(jobs, scheduler)


def _case_results(runner: CaseRunner, cases: list[CaseSpec], client, stream):
    """Yield (spec, result) in case order: from this process (``client`` None), or from
    the Dask workers of ``client`` (:func:`_workers`).

    The settle runs once, here; every worker gets the settled state's very bits (scattered
    once to each worker), so its cases are bit for bit those of this process. A worker lost
    mid-case has its case rerun on another (``retries``); results are taken in case order.
    """
    if client is None:
        for spec in cases:
            yield spec, runner.run(spec)
        return
    import uuid

    runner.settle()   # once, here: every worker starts from these very bits
    settled = {name: getattr(runner._settled, name).numpy() for name in _STATE_ARRAYS}
    init = {"key": uuid.uuid4().hex, "scene": runner.scene, "mesh": runner.mesh,
            "device": str(runner.model.device), "quasi_static": runner.quasi_static,
            "duration": runner.duration, "show_progress": stream is not None,
            "settled": settled, "settle_result": runner._settle_result}
    [setup] = client.scatter([init], broadcast=True, hash=False)
    futures = [client.submit(_dask_case, setup, spec, key=f"case-{spec.name}-{init['key']}",
                             pure=False, retries=2) for spec in cases]
    try:
        for spec, future in zip(cases, futures):
            result = future.result()
            result["failure"] = _rebuild_failure(result["failure"])
            yield spec, result
    finally:
        client.cancel([f for f in futures if not f.done()])


_STATE_ARRAYS = ("particle_q", "particle_q_lo", "particle_qd", "particle_f", "node_volume")
_worker_runner: CaseRunner | None = None
_worker_key: str | None = None


class _LineStream:
    """Progress for a worker: line by line (no terminal redraws mixing with other workers)."""

    def __init__(self, stream):
        self._stream = stream

    def isatty(self) -> bool:
        return False

    def write(self, text: str) -> None:
        self._stream.write(text)

    def flush(self) -> None:
        self._stream.flush()


def _dask_case(setup: dict, spec: CaseSpec) -> dict:
    """One case on a Dask worker. The worker builds its runner (model, solver, the settled
    state) once per ``simulate`` call (``setup["key"]``) and keeps it for that call's
    other cases."""
    global _worker_runner, _worker_key

    if _worker_key != setup["key"]:
        init_warp()
        runner = CaseRunner(setup["scene"], setup["mesh"], device=setup["device"],
                            quasi_static=setup["quasi_static"], duration=setup["duration"],
                            stream=_LineStream(sys.stderr) if setup["show_progress"]
                            else None)
        state = runner.model.state()
        for name in _STATE_ARRAYS:
            getattr(state, name).assign(setup["settled"][name])
        runner._settled, runner._settle_result = state, setup["settle_result"]
        _worker_runner, _worker_key = runner, setup["key"]
    return _worker_run(spec)


def _worker_run(spec: CaseSpec) -> dict:
    """Run one case in a worker; its failure travels as (class, message, attributes)."""
    result = _worker_runner.run(spec)
    exc = result["failure"]
    if exc is not None:
        result["failure"] = (type(exc), str(exc), dict(vars(exc)))
    return result


def _rebuild_failure(failure):
    """The exception a worker reported, rebuilt with its message and attributes."""
    if failure is None:
        return None
    cls, message, attrs = failure
    exc = cls.__new__(cls)
    Exception.__init__(exc, message)
    exc.__dict__.update(attrs)
    return exc
