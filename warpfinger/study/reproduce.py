"""``warpfinger reproduce``: the paper's study of the default finger, from mesh to report.

One pipeline, each phase a call into the module that owns it:

1. scene and mesh (:mod:`warpfinger.scene`, :mod:`warpfinger.geometry.mesher`): the default finger,
   or its coarse ``--quick`` version (:data:`QUICK_OVERRIDES`);
2. simulation (:func:`warpfinger.run.simulate.simulate`): pressurise / hold / release to 4, 10
   and 19 kPa, and the seeded random schedule held out from training; finished case files
   of the same scene and mesh already in ``DIR/run`` are reused, others are an error;
3. readouts (:mod:`warpfinger.study.sweep`): the paper's sensor points 2-5 predicting the tip, as
   material-point deflections (the paper's simulation) and as bend sensors (its
   experiment), scored under the ``paper``, ``lopo`` and ``heldout-schedule`` protocols;
4. the sensor-count / placement sweep of both sensor kinds, and bend-sensor noise;
5. viewer files (:mod:`warpfinger.export.usd`, :mod:`warpfinger.export.rerun`);
6. the paper's claims checked with their numbers (:func:`check_claims`), then
   ``DIR/report.md`` and its figures (:mod:`warpfinger.study.report`).

Everything a report states is also in ``DIR/study.json`` (lengths in mm, angles in deg).
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import math
from pathlib import Path
import sys
import time

import numpy as np

from warpfinger.errors import SceneError, WarpfingerError

__all__ = ["ReproduceError", "QUICK_OVERRIDES", "LEVELS_KPA", "NOISE_CASES", "TARGET_R2",
           "StudyOptions", "study_scene", "plan_study", "reusable_cases", "run_study"]

LEVELS_KPA = (4.0, 10.0, 19.0)
"""Hold pressures of the paper's simulations [kPa]."""
QUICK_OVERRIDES = ("mesh.max_size_mm=6", "mesh.min_layers=1")   # 5,892 tets, 2 mm cells
"""Scene overrides of ``--quick``: the coarse mesh (same finger, material, contact,
pressures and schedules). Against the default mesh its paper-protocol R^2 agree within 0.01
in 10 of 12 (readout, target, pressure) and within 0.02 in all, and every claim's verdict
is the same (VALIDATION.md, "Reproduce: quick against full"), at about a twentieth of the
simulation time. Shorter schedules are not a cheaper preview: the finger then lags its
load, and the readouts score a different motion."""
SUBSTRATE_OVERRIDE = "substrate.enabled=true"
SENSOR_KINDS = ("deflection", "bend")
"""The paper's simulation read deflections; its experiment, bend sensors."""
TARGET_R2 = 0.99
"""The paper's R^2 level (claim 3)."""
MAX_SENSORS = 5
NOISE_CASES = ((0.0, 0.0), (0.05, 0.0), (0.2, 0.0), (0.5, 0.0), (0.2, 0.25))
"""Bend-sensor (noise std, quantisation step) pairs [deg] of the noise study."""
NOISE_SEED = 0
_RUN, _FIGURES = "run", "figures"


class ReproduceError(WarpfingerError):
    """Options or an output folder the study cannot use."""


@dataclass(frozen=True, kw_only=True)
class StudyOptions:
    """What ``warpfinger reproduce`` was asked for.

    Attributes:
        out: Output folder (report, figures, run, sweeps, viewer files).
        quick: Apply :data:`QUICK_OVERRIDES` first.
        substrate: Also run the study with bend-sensor substrates, into ``out/substrate``.
        device: Warp device, or None for the scene's.
        overrides: Extra ``section.key=value`` scene overrides (after the quick ones).
        jobs: Cases simulated side by side (``simulate --jobs``), None for one per core.
        scheduler: A running Dask cluster for the cases (``simulate --scheduler``).
        exports: Write the USD and rerun files.
        command: The command line, for the report.
    """

    out: Path
    quick: bool = False
    substrate: bool = False
    device: str | None = None
    overrides: tuple[str, ...] = ()
    jobs: int | None = None
    scheduler: str | None = None
    exports: bool = True
    command: str = ""


# --- Scene, cases, reuse -------------------------------------------------------------------

def study_scene(options: StudyOptions, *, substrate: bool = False):
    """The scene of the study (or of its substrate variant).

    Raises:
        ReproduceError: the scene cannot carry bend-sensor substrates, or has no pressure.
        SceneError: a bad override.
    """
    from warpfinger.scene import load_scene

    overrides = list(QUICK_OVERRIDES if options.quick else ()) + list(options.overrides)
    if options.device is not None:
        overrides.append(f"solver.device={options.device}")
    overrides.append(f"pressure.levels_kpa={list(LEVELS_KPA)!r}")
    if substrate:
        try:
            scene = load_scene("pneunet", overrides + [SUBSTRATE_OVERRIDE])
        except SceneError as exc:
            if "[substrate]" in str(exc) and "unknown section" in str(exc):
                raise ReproduceError(
                    "--substrate: this warpfinger's scenes have no [substrate] section, so "
                    "the bend-sensor substrate (paper finding 4) cannot be simulated yet "
                    f"({exc})") from None
            raise
        if not getattr(getattr(scene, "substrate", None), "enabled", False):
            raise ReproduceError("--substrate: the scene took substrate.enabled = true but "
                                 "holds no enabled substrate: the variant would equal the base")
    else:
        scene = load_scene("pneunet", overrides)
    if scene.pressure is None or scene.pressure.random is None:
        raise ReproduceError("the study needs [pressure] with a [pressure.random] schedule")
    return scene


def plan_study(scene) -> list:
    """The cases: 4, 10, 19 kPa pressurise / hold / release, then the random schedule."""
    from warpfinger.run.cases import plan_cases

    return (plan_cases(scene, levels=[p * 1e3 for p in LEVELS_KPA])
            + plan_cases(scene, schedule="random"))


def reusable_cases(run_dir: Path, scene, mesh, cases) -> tuple[list, list]:
    """Split ``cases`` into (already finished in ``run_dir``, still to simulate).

    The rule of ``warpfinger simulate`` (:func:`warpfinger.run.runs.finished_cases`): a
    complete case file of this very scene (the same resolved TOML) on this very mesh (the
    same rest node positions and tets) is reused.

    Raises:
        RunError: a case file that is unreadable, or of another scene or mesh (the folder
            belongs to another study: reusing it would mix two fingers in one report).
    """
    from warpfinger.run.runs import expected_frames, finished_cases

    rate = scene.output.frame_rate
    frames = {s.name: expected_frames(s.schedule.duration_s, rate) for s in cases}
    finished = finished_cases(run_dir, scene.to_toml(), mesh, frames)
    done = [s for s in cases if s.name in finished]
    return done, [s for s in cases if s.name not in finished]


def _simulate(scene, mesh, todo, run_dir: Path, options: StudyOptions, stream) -> None:
    from warpfinger.run.simulate import simulate

    kwargs = dict(device=scene.solver.device, mesh=mesh, command=options.command,
                  stream=stream)
    kwargs["jobs"], kwargs["scheduler"] = options.jobs, options.scheduler
    simulate(scene, todo, run_dir, **kwargs)


# --- Readouts ------------------------------------------------------------------------------

def _scores_entry(data, scores) -> dict:
    """Pooled and per-case R^2 and RMSE [mm] of one sensor set under one protocol."""
    names = data.target_names
    return {"r2": {t: float(scores.r2[0, i]) for i, t in enumerate(names)},
            "rmse_mm": {t: float(scores.rmse[0, i] * 1e3) for i, t in enumerate(names)},
            "per_case": {data.case_names[c]: {
                "r2": {t: float(scores.case_r2[0, j, i]) for i, t in enumerate(names)},
                "rmse_mm": {t: float(scores.case_rmse[0, j, i] * 1e3)
                            for i, t in enumerate(names)}}
                for j, c in enumerate(scores.scored)}}


def paper_readout(data) -> dict:
    """The paper's four points 2-5 as a readout of the tip, under every protocol.

    Returns:
        ``{"sites": [...], "protocols": {protocol: scores}, "predictions": {protocol:
        {case: (F, T) [m]}}}``.
    """
    from warpfinger.study.sweep import PROTOCOLS, Evaluator

    if data.candidates.paper is None:
        raise ReproduceError(f"the paper's points 2-5 cannot carry {data.sensor_kind} sensors")
    ev = Evaluator(data)
    subset = np.asarray(data.candidates.paper)
    out = {"sites": [data.candidates.names[c] for c in subset], "protocols": {},
           "predictions": {}}
    for p in PROTOCOLS:
        out["protocols"][p] = _scores_entry(data, ev.evaluate(subset[None, :], p))
        out["predictions"][p] = {data.case_names[c]: y for c, y in ev.predict(subset, p).items()}
    return out


def nested_check(data, subsets) -> float:
    """Least squares never loses R^2 when a sensor is added: the smallest change found.

    For each set S, the in-sample least-squares R^2 (intercept, no penalty) of the level
    cases pooled is compared with that of S plus each other candidate. Adding a column
    enlarges the space the fit projects onto, so SSE cannot grow and R^2 cannot fall:
    ``R^2(S + c) - R^2(S) >= 0`` up to rounding.

    Returns:
        min over sets, added candidates and targets of ``R^2(S + c) - R^2(S)``.
    """
    from warpfinger.sensing.readout import fit_ridge, r2_score

    pool = data.cases_of_kind("level") or list(range(len(data.case_names)))
    X = np.concatenate([data.signals[i] for i in pool])
    Y = np.concatenate([data.targets[i] for i in pool])
    worst = math.inf
    for subset in subsets:
        base = r2_score(Y, fit_ridge(X[:, subset], Y).predict(X[:, subset]))
        for c in np.flatnonzero(data.candidates.searchable):
            if c in subset:
                continue
            cols = sorted(list(subset) + [int(c)])
            more = r2_score(Y, fit_ridge(X[:, cols], Y).predict(X[:, cols]))
            worst = min(worst, float(np.min(more - base)))
    return worst


def _sweep(data, out_dir: Path, case, exports: bool, stream) -> dict:
    """The sensor sweep of one kind: files in ``out_dir``, its numbers for the report."""
    from warpfinger.study.sweep import METHODS, run_sweep
    from warpfinger.study.sweep_report import best_summary, write_report

    result = run_sweep(data, max_k=MAX_SENSORS, target_r2=TARGET_R2, stream=stream)
    write_report(result, out_dir)
    if exports:
        from warpfinger.export.rerun import log_sweep_result

        log_sweep_result(out_dir / "sweep.rrd", result, case)
    summary = best_summary(result)
    exhaustive = sorted((s for s in result.sets if s.method == "exhaustive"), key=lambda s: s.k)
    summary["nested_min_r2_gain"] = nested_check(data, [list(s.subset) for s in exhaustive])
    summary["select_scores"] = {m: {str(s.k): float(s.selection_score) for s in result.sets
                                    if s.method == m} for m in (*METHODS, "paper-points")}
    summary["folder"] = out_dir.name
    return summary


def noise_study(cases) -> list[dict]:
    """Bend sensors at the paper's points with noise and quantisation (:data:`NOISE_CASES`).

    Returns:
        One row per (std, quantum) [deg]: the paper-protocol and lopo R^2 of tip z and x
        per case, keyed by case name.
    """
    from warpfinger.study.sweep import Evaluator, data_from_run

    rows = []
    for std, quantum in NOISE_CASES:
        data = data_from_run(cases, kind="bend", noise_std=math.radians(std),
                             quantum=math.radians(quantum), seed=NOISE_SEED)
        ev = Evaluator(data)
        subset = np.asarray(data.candidates.paper)[None, :]
        row = {"std_deg": std, "quantum_deg": quantum}
        for p in ("paper", "lopo"):
            row[p] = _scores_entry(data, ev.evaluate(subset, p))["per_case"]
        rows.append(row)
    return rows


# --- Motion --------------------------------------------------------------------------------

def tip_angles(case) -> np.ndarray:
    """The tip's bending angle per frame [deg]: the direction of the bottom centre line at
    the tip in the x-z plane, from +x toward -z, unwrapped over the frames and measured
    from the settled state (0 straight, 180 curled back, beyond 360 a full turn)."""
    from warpfinger.sensing.sensors import line_tangents

    s = case["bottom_line_s_m"]
    t = line_tangents(s, case["bottom_line_m"], s[-1:])[:, 0]
    t0 = line_tangents(s, case["settled_bottom_line_m"], s[-1:])[0]
    return (np.degrees(np.unwrap(np.arctan2(-t[:, 2], t[:, 0])))
            - math.degrees(math.atan2(-t0[2], t0[0])))


def tip_motion(case, clamp_length: float) -> dict:
    """How far the tip moved in a case: peak displacement [mm], the tip's bending angle,
    and the peak axial strain of the bottom face over the free length [k, L] [1].

    The angle is the direction of the bottom centre line at the tip in the x-z plane,
    from +x toward -z (toward the bottom face) [deg], unwrapped over the frames and
    measured from the settled state: it grows as the finger curls, also past 90 deg where
    the tip's z displacement turns back. ``dz_turn_back_mm``: how far the tip's z comes
    back from its lowest value while the load rises and holds (up to the last frame at
    the peak pressure), dz(last) - min dz >= 0 [mm]; 0 for a tip that only goes down.
    A linear readout of bend angles, which grow with pressure, cannot follow such a
    reversing target.
    """
    from warpfinger.sensing.sensors import axial_strain

    s = case["bottom_line_s_m"]
    free = s[-1] - clamp_length
    strain = axial_strain(s, case["bottom_line_m"], [clamp_length + 0.5 * free], free,
                          reference=case["settled_bottom_line_m"])[:, 0]
    angle = tip_angles(case)
    d = case.tip_displacement * 1e3
    p = np.asarray(case["pressure_pa"]).max(axis=1)
    rising = p > 0
    loaded = d[: int(np.flatnonzero(p >= p.max())[-1]) + 1, 2]
    return {"peak_displacement_mm": float(np.linalg.norm(d, axis=1).max()),
            "peak_angle_deg": float(angle.max()),
            "peak_bottom_strain": float(strain.max()),
            "dz_turn_back_mm": float(loaded[-1] - loaded.min()),
            "mean_dz_while_pressurised_mm": float(d[rising, 2].mean()) if rising.any()
            else 0.0,
            "final_displacement_mm": d[-1].tolist(),
            "peak_pressure_kpa": float(p.max() / 1e3)}


# --- The study -----------------------------------------------------------------------------

@dataclass
class Study:
    """One run of the study (the base finger, or its substrate variant)."""

    scene: object
    mesh: object
    cases: list
    out: Path
    reused: list[str]
    simulated: list[str]
    seconds: dict = field(default_factory=dict)
    numbers: dict = field(default_factory=dict)


class _Phases:
    """Progress over the phases of the study (:class:`warpfinger.run.progress.Progress`)."""

    def __init__(self, label: str, names: list[str], stream):
        from warpfinger.run.progress import Progress

        self.names, self.done, self.stream = names, 0, stream
        self.bar = Progress(label, len(names), "phases", stream=stream)
        self.seconds, self._t = {}, time.perf_counter()

    def next(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = now - self._t
        self._t = now
        self.done += 1
        self.bar.update(self.done, f"{name} done")

    def close(self) -> dict:
        self.bar.close()
        return self.seconds


def _study(options: StudyOptions, out: Path, *, substrate: bool, stream) -> Study:
    from warpfinger.geometry.frame import clamp_length
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.run.runs import load_case
    from warpfinger.study.claim_beam import beam_claim
    from warpfinger.study.sweep import data_from_run

    label = "reproduce (substrate)" if substrate else "reproduce"
    phases = _Phases(label, ["mesh", "simulate", "readouts", "sweeps", "noise", "exports"],
                     stream)
    scene = study_scene(options, substrate=substrate)
    mesh = build_mesh(scene)
    specs = plan_study(scene)
    run_dir = out / _RUN
    done, todo = reusable_cases(run_dir, scene, mesh, specs)
    phases.next("mesh")
    if todo:
        _simulate(scene, mesh, todo, run_dir, options, stream)
    phases.next("simulate")
    cases = [load_case(run_dir / f"{s.name}.npz") for s in specs]
    numbers = {"motion": {c.name: dict(tip_motion(c, clamp_length(scene, mesh)),
                                       pass_through_mm=_pass_through(run_dir, c.name))
                          for c in cases}, "readouts": {}, "sweeps": {}}
    datas = {k: data_from_run(cases, kind=k) for k in SENSOR_KINDS}
    for kind, data in datas.items():
        numbers["readouts"][kind] = paper_readout(data)
    numbers["beam"] = beam_claim(cases, clamp_length(scene, mesh))
    phases.next("readouts")
    for kind, data in datas.items():
        numbers["sweeps"][kind] = _sweep(data, out / f"sweep_{kind}", cases[0], options.exports,
                                         stream)
    phases.next("sweeps")
    numbers["noise"] = noise_study(cases)
    phases.next("noise")
    if options.exports:
        _export(cases, out)
    phases.next("exports")
    study = Study(scene=scene, mesh=mesh, cases=cases, out=out,
                  reused=[s.name for s in done], simulated=[s.name for s in todo],
                  numbers=numbers)
    study.seconds = phases.close()
    return study


def _pass_through(run_dir: Path, name: str) -> float | None:
    """Deepest wall pass-through at a case's last frame [mm] (summary.json), None if unknown."""
    from warpfinger.run.runs import load_summary

    contact = load_summary(run_dir).get("cases", {}).get(name, {}).get("contact")
    return contact.get("final_pass_through_mm") if isinstance(contact, dict) else None


def _export(cases, out: Path) -> None:
    """USD files (one per case) and one rerun recording of every case."""
    from warpfinger.export.rerun import export_run_rerun
    from warpfinger.export.usd import export_case_usd

    for case in cases:
        export_case_usd(case, out / "usd")
    export_run_rerun(cases, out / "run.rrd")


def check_out_dir(out: Path) -> Path:
    """The output folder, created; one clear error if it cannot be one."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ReproduceError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    return out


def run_study(options: StudyOptions, *, stream=sys.stderr) -> dict:
    """Run the study (and its substrate variant), check the claims, write the report.

    Returns:
        The numbers written to ``out/study.json``.
    """
    from warpfinger.study.report import write_report
    from warpfinger.run.runs import write_json

    out = check_out_dir(options.out)
    if options.jobs is not None and (isinstance(options.jobs, bool) or options.jobs < 1):
        raise ReproduceError(f"--jobs {options.jobs}: must be a positive whole number")
    if options.substrate:
        study_scene(options, substrate=True)    # fail before hours of simulation
    started = time.perf_counter()
    base = _study(options, out, substrate=False, stream=stream)
    variant = (_study(options, out / "substrate", substrate=True, stream=stream)
               if options.substrate else None)
    claims = check_claims(base.numbers, variant.numbers if variant else None,
                          substrate_note=None if variant else substrate_support(options))
    summary = study_json(options, base, variant, claims, time.perf_counter() - started)
    write_json(out / "study.json", summary)
    write_report(out, summary, base, variant)
    return summary


def substrate_support(options: StudyOptions) -> str:
    """Why the substrate variant was not run: not asked for, or not modelled yet."""
    try:
        study_scene(options, substrate=True)
    except ReproduceError as exc:
        return f"not available: {exc}"
    return "not run: add --substrate"


# --- Claims --------------------------------------------------------------------------------

def _claim(key: str, claim: str, measured: str, rule: str, passed: bool | None) -> dict:
    status = "N/A" if passed is None else ("PASS" if passed else "FAIL")
    return {"id": key, "claim": claim, "measured": measured, "rule": rule, "status": status}


def _level_r2(readout: dict, protocol: str, target: str, levels: list[str]) -> dict:
    per = readout["protocols"][protocol]["per_case"]
    return {c: per[c]["r2"][target] for c in levels if c in per}


def _r2_text(values: dict) -> str:
    return ", ".join(f"{c} {v:.4f}" for c, v in values.items())


def check_claims(numbers: dict, variant: dict | None = None, *,
                 substrate_note: str | None = None) -> list[dict]:
    """The paper's claims (docs/paper.md), each with its number and PASS / FAIL / N/A.

    Args:
        numbers: :attr:`Study.numbers` of the base study.
        variant: The same of the substrate variant, or None.
        substrate_note: Why there is no variant (when ``variant`` is None).
    """
    levels = [c for c, m in numbers["motion"].items() if not c.startswith("random")]
    defl, bend = numbers["readouts"]["deflection"], numbers["readouts"]["bend"]
    out = []
    if numbers.get("beam"):
        from warpfinger.study.claim_beam import claim_row

        out.append(_claim("1", "the tip deflection is a weighted sum of points 2-5 with the "
                          "discretised beam equation's weights", *claim_row(numbers["beam"],
                                                                             TARGET_R2)))
    for target, what in (("z", "tip deflection z (the paper's)"), ("x", "tip x")):
        r2 = _level_r2(defl, "paper", target, levels)
        out.append(_claim(f"3-{target}", f"R^2 > {TARGET_R2} at 4, 10 and 19 kPa: deflection "
                          f"at points 2-5 -> {what}, paper protocol (fit and score on the same "
                          "run)", _r2_text(r2), f"every R^2 > {TARGET_R2}",
                          min(r2.values()) > TARGET_R2))
    held = {p: defl["protocols"][p]["r2"]["z"] for p in ("lopo", "heldout-schedule")}
    worst_paper = min(_level_r2(defl, "paper", "z", levels).values())
    for p, v in held.items():
        out.append(_claim(f"5-{p}", f"the same readout of tip z held out ({p})",
                          f"pooled R^2 {v:.4f}; gap to the in-sample worst {worst_paper:.4f}: "
                          f"{worst_paper - v:+.4f}", f"R^2 > {TARGET_R2}", v > TARGET_R2))
    sweep = numbers["sweeps"]["deflection"]
    kmin = sweep["methods"]["exhaustive"]["minimal_k"].get(sweep["select_by"])
    out.append(_claim("2", "four sensors are enough to predict the tip trajectory (x and z)",
                      f"least k reaching R^2 {TARGET_R2} on both targets "
                      f"({sweep['select_by']}, exhaustive): "
                      + (str(kmin) if kmin is not None else f"none up to {MAX_SENSORS}"),
                      "k <= 4", kmin is not None and kmin <= 4))
    best4 = sweep["select_scores"]["exhaustive"].get("4")
    paper4 = sweep["select_scores"]["paper-points"].get("4")
    if best4 is not None and paper4 is not None:
        sites = sweep["methods"]["exhaustive"]["k"]["4"]["sites"]
        out.append(_claim("2-spacing", "the paper's equal spacing (points 2-5) is as good as the "
                          "best placement of four", f"worst-target {sweep['select_by']} R^2: "
                          f"paper {paper4:.4f}, best ({', '.join(sites)}) {best4:.4f}, gap "
                          f"{best4 - paper4:.4f}", "gap < 0.01", best4 - paper4 < 0.01))
    r2 = _level_r2(bend, "paper", "z", levels)
    out.append(_claim("3-bend", "bend sensors at points 2-5 (the experiment's kind), no noise, "
                      "paper protocol, tip z", _r2_text(r2) + _turn_back_text(numbers, levels),
                      f"every R^2 > {TARGET_R2}", min(r2.values()) > TARGET_R2))
    out.append(_noise_claim(numbers["noise"], levels))
    out.append(_substrate_claim(numbers, variant, substrate_note, levels))
    return out


TURN_BACK = 0.05
"""A case's tip z "turns back" when it comes back by more than this fraction of the
peak tip displacement while the load rises and holds (:func:`tip_motion`)."""


def _turn_back_text(numbers: dict, levels: list[str]) -> str:
    """Why a bend readout of tip z can fail: the cases whose tip z reverses under load."""
    motion = numbers["motion"]
    back = [c for c in levels if motion[c].get("dz_turn_back_mm", 0.0)
            > TURN_BACK * motion[c]["peak_displacement_mm"]]
    if not back:
        return ""
    return ("; tip z turns back under load at " + ", ".join(
        f"{c} (by {motion[c]['dz_turn_back_mm']:.1f} mm, the tip curled to "
        f"{motion[c]['peak_angle_deg']:.0f} deg)" for c in back)
        + ": bend angles grow with pressure, so no linear map of them follows it")


def _noise_claim(rows: list[dict], levels: list[str]) -> dict:
    """Noise costs the most R^2 at the smallest pressure: the drop from the noise-free R^2
    of tip z (paper protocol) is largest at 4 kPa at every noise level."""
    clean = next(r for r in rows if r["std_deg"] == 0 and r["quantum_deg"] == 0)
    noisy = [r for r in rows if r is not clean]
    drops = [{c: clean["paper"][c]["r2"]["z"] - r["paper"][c]["r2"]["z"] for c in levels}
             for r in noisy]
    worst_at_4 = all(max(d, key=d.get) == levels[0] for d in drops)
    text = "; ".join(f"std {r['std_deg']:g} deg, step {r['quantum_deg']:g} deg: "
                     + ", ".join(f"{d[c]:+.4f}" for c in levels) for r, d in zip(noisy, drops))
    return _claim("3-noise", "sensor noise hurts most at 4 kPa (small motion): bend sensors "
                  "at points 2-5, paper protocol, loss of tip z R^2 against no noise at "
                  + "/".join(levels), text, f"the largest loss is {levels[0]}'s at every "
                  "noise level", worst_at_4)


def _substrate_claim(numbers, variant, note, levels) -> dict:
    claim = ("bend-sensor substrates act as an inextensible layer and change how the finger "
             "bends")
    if variant is None:
        return _claim("4", claim, note or "not run", "the bottom face's peak strain falls "
                      "with the substrate", None)
    top = levels[-1]
    a, b = numbers["motion"][top], variant["motion"][top]
    return _claim("4", claim, f"{top}: bottom-face peak strain {a['peak_bottom_strain']:.4f} -> "
                  f"{b['peak_bottom_strain']:.4f}; peak tip angle {a['peak_angle_deg']:.1f} -> "
                  f"{b['peak_angle_deg']:.1f} deg", "the bottom face's peak strain falls "
                  "with the substrate", b["peak_bottom_strain"] < a["peak_bottom_strain"])


def physical_checks(numbers: dict) -> list[dict]:
    """Checks that the simulated motion and the readout machinery make physical sense."""
    motion = numbers["motion"]
    levels = [c for c in motion if not c.startswith("random")]
    out = []
    dz = {c: motion[c]["mean_dz_while_pressurised_mm"] for c in levels}
    out.append(_claim("motion-direction", "pressure bends the finger toward its bottom face",
                      ", ".join(f"{c} {v:+.2f} mm" for c, v in dz.items()),
                      "mean tip dz while pressurised < 0", all(v < 0 for v in dz.values())))
    for key, what in (("peak_angle_deg", "peak tip angle [deg]"),
                      ("peak_displacement_mm", "peak tip displacement [mm]")):
        v = [motion[c][key] for c in levels]
        out.append(_claim(f"motion-{key}", f"more pressure, more bending: {what}",
                          ", ".join(f"{c} {x:.2f}" for c, x in zip(levels, v)),
                          "increasing with pressure", all(np.diff(v) > 0)))
    through = {c: m["pass_through_mm"] for c, m in motion.items()}
    known = [v for v in through.values() if v is not None]
    out.append(_claim("walls", "no wall passes through another (contact), no element inverts "
                      "(every case complete)", ", ".join(
                          f"{c} {'n/a' if v is None else f'{v:.3f} mm'}" for c, v in
                          through.items()), "final pass-through 0 mm", all(v == 0 for v in known)
                      if known else None))
    for kind, sweep in numbers["sweeps"].items():
        gain = sweep["nested_min_r2_gain"]
        out.append(_claim(f"nested-{kind}", f"{kind}: adding a sensor to an exhaustive best set "
                          "never lowers the least-squares R^2", f"smallest change {gain:+.2e}",
                          ">= -1e-9 (rounding)", gain >= -1e-9))
    return out


# --- study.json ----------------------------------------------------------------------------

def _public(numbers: dict) -> dict:
    """The study's numbers without the prediction arrays."""
    out = dict(numbers)
    out["readouts"] = {k: {"sites": v["sites"], "protocols": v["protocols"]}
                       for k, v in numbers["readouts"].items()}
    return out


def _scene_facts(study: Study) -> dict:
    sc, mesh = study.scene, study.mesh
    return {"max_size_mm": sc.mesh.max_size * 1e3, "min_layers": sc.mesh.min_layers,
            "tet_count": int(mesh.tet_count), "node_count": int(mesh.node_count),
            "contact": bool(sc.contact.enabled), "device": sc.solver.device,
            "ramp_s": sc.pressure.ramp, "hold_s": sc.pressure.hold,
            "release_s": sc.pressure.release, "random_duration_s": sc.pressure.random.duration,
            "random_seed": sc.pressure.random.seed,
            "cases": [{"name": c.name, "kind": c.kind, "frames": int(len(c.time)),
                       "duration_s": float(c.time[-1])} for c in study.cases],
            "reused": study.reused, "simulated": study.simulated,
            "seconds": {k: round(v, 2) for k, v in study.seconds.items()}}


def study_json(options: StudyOptions, base: Study, variant: Study | None, claims: list,
               seconds: float) -> dict:
    """Everything the report states, JSON-ready."""
    summary = {"command": options.command, "quick": options.quick,
               "overrides": list(options.overrides), "seconds": round(seconds, 2),
               "scene": _scene_facts(base), **_public(base.numbers),
               "claims": claims, "checks": physical_checks(base.numbers),
               "target_r2": TARGET_R2, "noise_seed": NOISE_SEED, "substrate": None}
    if variant is not None:
        summary["substrate"] = {"scene": _scene_facts(variant), **_public(variant.numbers),
                                "checks": physical_checks(variant.numbers)}
    return json.loads(json.dumps(summary, default=_plain))


def _plain(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(type(value).__name__)
