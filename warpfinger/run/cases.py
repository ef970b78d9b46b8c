"""What a run simulates: the cases of a scene, each a named load schedule.

A case is one load history after settling: pressurise / hold / release to one level,
the scene's step sequence, its CSV table, or the seeded random multi-step schedule.
The driving load is the chamber pressure (``[pressure]``, values in Pa) or a tip force
(``[tip_load]``, values in N).
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from pathlib import Path

from warpfinger.errors import SceneError
from warpfinger.run.schedule import (PressurizeHoldRelease, RandomSteps, Schedule, StepSequence,
                                 Table)

SCHEDULES = ("levels", "steps", "table", "random")


@dataclass(frozen=True, kw_only=True)
class CaseSpec:
    """One case of a run.

    Attributes:
        name: File stem of the case (``p04kPa``, ``random_s0``, ...).
        kind: ``"level"`` (pressurise / hold / release) or ``"schedule"``.
        load: ``"pressure"`` (Pa) or ``"tip_load"`` (N).
        schedule: The load against time after settling.
        level: Hold level of a level case (Pa or N), NaN otherwise.
        seed: Seed of a random schedule, -1 otherwise.
    """

    name: str
    kind: str
    load: str
    schedule: Schedule
    level: float = math.nan
    seed: int = -1


def level_name(load: str, level: float) -> str:
    """``p04kPa`` for 4 kPa; ``tip10uN`` for a 10 micronewton tip load."""
    if load == "pressure":
        kpa = level / 1e3
        sign = "m" if kpa < 0 else ""
        whole = round(abs(kpa))
        text = f"{whole:02d}" if math.isclose(abs(kpa), whole, abs_tol=1e-9) else f"{abs(kpa):g}"
        return f"p{sign}{text}kPa"
    micro = level * 1e6
    sign = "m" if micro < 0 else ""
    return f"tip{sign}{abs(micro):g}uN"


def plan_cases(scene, *, schedule: str = "levels", levels=None, seed: int | None = None
               ) -> list[CaseSpec]:
    """The cases a ``simulate`` run makes of a scene.

    Args:
        scene: A :class:`warpfinger.scene.Scene` with ``[pressure]`` or ``[tip_load]``.
        schedule: One of :data:`SCHEDULES`.
        levels: Hold levels (Pa or N) instead of the scene's, for ``levels``.
        seed: Seed instead of the scene's, for ``random``.
    """
    load, cfg = driving_load(scene)
    if schedule not in SCHEDULES:
        raise SceneError(f"--schedule {schedule}: must be one of {', '.join(SCHEDULES)}")
    if schedule == "levels":
        chosen = cfg.levels if levels is None else tuple(levels)
        specs = [CaseSpec(name=level_name(load, lv), kind="level", load=load, level=lv,
                          schedule=PressurizeHoldRelease(level=lv, ramp_s=cfg.ramp,
                                                         hold_s=cfg.hold,
                                                         release_s=cfg.release))
                 for lv in chosen]
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise SceneError(f"levels {list(chosen)} give repeated case names {names}")
        return specs
    if schedule == "steps":
        if cfg.steps is None:
            raise SceneError(f"--schedule steps: [{load}] has no steps (steps_* and step_s)")
        ramp = min(cfg.step_ramp, cfg.step)
        return [CaseSpec(name="steps", kind="schedule", load=load,
                         schedule=StepSequence(levels=cfg.steps, step_s=cfg.step, ramp_s=ramp))]
    if schedule == "table":
        if cfg.table_csv is None:
            raise SceneError(f"--schedule table: [{load}] has no table_csv")
        path = Path(cfg.table_csv)
        if not path.is_absolute() and scene.path is not None:
            path = scene.path.parent / path
        scale = 1e3 if load == "pressure" else 1.0
        return [CaseSpec(name="table", kind="schedule", load=load,
                         schedule=Table.from_csv(path, value_scale=scale))]
    r = cfg.random
    if r is None:
        raise SceneError(f"--schedule random: [{load}] has no [{load}.random] table")
    seed = r.seed if seed is None else seed
    if not isinstance(seed, int) or seed < 0:
        raise SceneError(f"--seed {seed}: must be a non-negative integer")
    return [CaseSpec(name=f"random_s{seed}", kind="schedule", load=load, seed=seed,
                     schedule=RandomSteps(seed=seed, duration_s=r.duration,
                                          step_min_s=r.step_min, step_max_s=r.step_max,
                                          level_min=r.level_min, level_max=r.level_max,
                                          ramp_s=r.ramp))]


def driving_load(scene):
    """(``"pressure"`` or ``"tip_load"``, its config) of a scene."""
    if scene.pressure is not None:
        return "pressure", scene.pressure
    if scene.tip_load is not None:
        return "tip_load", scene.tip_load
    raise SceneError(f"scene '{scene.name}' has neither [pressure] nor [tip_load]: "
                     "nothing drives it")
