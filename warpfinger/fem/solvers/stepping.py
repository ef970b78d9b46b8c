"""The stepping loop: a solver through output frames, with loads, step refresh and checks.

``warpfinger simulate`` (``CaseRunner.run``), the solver tests and the benchmarks all step
through :class:`Stepper`. A frame from t0 to t1 is taken in equal substeps: ``substeps``
when the caller gives them, else ``solver.frame_substeps`` (the explicit solver: the fewest
below its stable-step estimate at t0). Before each substep the loads are set at its
midpoint (``on_load(t, control)``; at ``solver.load_fraction`` of it, the end for implicit
solvers); the solver's ``check`` runs every ``check_steps`` and
at the end of the frame, which ends at t1 exactly.

Within a frame a solver whose step is a stability limit (``follows_stable_dt``) has the
estimate refreshed every ``interval`` steps (by ``refresh_dt``, a cheaper estimate taken
relative to its value at the frame's start: for the explicit solver the element estimate
alone, the force terms' bounds being evaluated once a frame): where it fell by more than ``dt_drift`` since
the last refresh the interval halves (down to ``dt_refresh_min_steps``), else it doubles
back (up to ``dt_refresh_steps``); and where it fell more than ``dt_drift`` below the
substep, the rest of the frame is re-planned in equal substeps below it. A substep up to
``dt_drift`` (5 %) above the estimate is still inside the safety factor's margin (0.75 of
the estimated limit: at most 0.79 of it), and a frame whose estimate drifts by less steps
exactly as one planned once at its start. In 100 steps at dt about 1e-5 s even a strain
rate of 100 /s changes an element's l_e / c_e by only about 10 %, inside that margin; a
load applied at once deforms faster, which the halved interval follows
(tests/test_solver_explicit.py). The substep never grows within a frame.
"""

from __future__ import annotations

import math


class Stepper:
    """Advances one solver, one control, frame by frame.

    Args:
        solver: A :class:`~warpfinger.fem.solvers.base.Solver`.
        control: The control the loads are written into.
        on_load: Called as ``on_load(t, control)`` before each substep, t its midpoint [s];
            None for fixed loads.
        time: Simulated time at the start [s].
        step: Step count at the start.

    Attributes:
        time, step: Where the run is.
        dt_min, dt_max: Smallest and largest substep taken so far [s].
        interval: Steps between stable-step refreshes within a frame (adaptive).
        replans: Times a refresh shortened the substep within a frame.
    """

    def __init__(self, solver, control, *, on_load=None, time: float = 0.0, step: int = 0):
        self.solver, self.control, self.on_load = solver, control, on_load
        self.time, self.step = float(time), int(step)
        self.dt_min, self.dt_max = math.inf, 0.0
        self.interval = solver.dt_refresh_min_steps
        self.replans = 0

    def frame(self, state, other, end: float, *, substeps: int | None = None):
        """Step from :attr:`time` to ``end`` [s]; return (state, other), ``state`` holding
        the result (the two are swapped once per substep)."""
        s, control, on_load = self.solver, self.control, self.on_load
        t, span = self.time, end - self.time
        if span <= 0.0:
            return state, other
        follow = s.follows_stable_dt and not substeps
        if follow:
            estimate = s.stable_dt(state)
            # Within the frame the solver's cheaper estimate is followed, scaled to this one.
            scale = estimate / s.refresh_dt(state)
            left = max(1, math.ceil(span / estimate))
        else:
            left = int(substeps) if substeps else s.frame_substeps(state, span)
        h = span / left
        self._seen(h)
        since = 0
        while left > 0:
            if on_load is not None:
                on_load(t + s.load_fraction * h, control)
            s.step(state, other, control, h)
            state, other = other, state
            self.step += 1
            left -= 1
            since += 1
            t += h
            if self.step % s.check_steps == 0:
                s.check(state, self.step, t)
            if follow and left > 0 and since >= self.interval:
                estimate, since = self._refresh(state, estimate, scale), 0
                if estimate < (1.0 - s.dt_drift) * h:
                    # The body stiffened faster than the frame's plan allowed for: the
                    # rest of the frame in equal substeps below the new estimate.
                    rest = end - t
                    left = max(1, math.ceil(rest / estimate))
                    h = rest / left
                    self._seen(h)
                    self.replans += 1
        self.time = end
        s.check(state, self.step, end)
        return state, other

    def _refresh(self, state, previous: float, scale: float) -> float:
        s = self.solver
        new = scale * s.refresh_dt(state)
        if new < (1.0 - s.dt_drift) * previous:
            self.interval = max(s.dt_refresh_min_steps, self.interval // 2)
        else:
            self.interval = min(s.dt_refresh_steps, 2 * self.interval)
        return new

    def _seen(self, h: float) -> None:
        self.dt_min, self.dt_max = min(self.dt_min, h), max(self.dt_max, h)
