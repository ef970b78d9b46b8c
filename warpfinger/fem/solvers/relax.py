"""Dynamic relaxation to static equilibrium: the one driver every solver's ``relax`` runs.

Method: viscous dynamic relaxation with adaptive critical damping. The solver's own step
integrates the motion at ``relax_cfl`` of its stable-step estimate (refreshed every
``dt_refresh_steps`` so that it follows walls that balloon), with mass-proportional
damping alpha = 2 omega, omega the estimated lowest eigenfrequency of the motion that is
left. Any Rayleigh quotient omega^2 = v.K v / v.M v is >= omega_1^2, and K v comes from
residual differences, -K v = r(x + v) - r(x) (exact for a linear problem), so omega is the
smaller of two such quotients: of the displacement u since the start (good while the load
shape dominates) and the secant over windows (late in the relaxation the slowest mode still
moving, whose frequency it then measures). Damping the slowest mode critically makes it
decay like exp(-omega_1 t); overdamping it (alpha = 2 omega_u alone, with a stiff axial and
a soft bending part, as the hanging finger has) would make it creep at omega_1^2 / alpha.

Convergence is judged at the end of each window, which lasts 1 / omega, from the second
window on: the motion of the window-mean displacement since the previous window,
|mean_k u - mean_(k-1) u|_M, over the displacement of this solve |x - x_start|_M (at least
1e-7 of the body's size, the float32 resolution of a position; |v|_M^2 = v . M v), must be
below ``tol``. A critically damped mode, e ~ (1 + omega t) exp(-omega t), shrinks by a
factor (1 + 1 / (1 + omega t)) / e < 1/2 per window once omega t > 2, so what is left of it
is smaller than the last window's motion. With ``relax_extrapolate`` the test is on that
motion extrapolated from the ratio q of the last two, motion * max(1, q / (1 - q)) (a
geometric series; never converged for q >= 1), which holds it off while a mode creeps,
whatever omega is. Window means average out the high modes that float32 rounding keeps
ringing (about 1e-8 m); the max-norm residual over free components (relative to the larger
of the largest external nodal load and the largest initial out-of-balance force) is
reported, but a soft mode is far from equilibrium at a small residual, so it does not stop
the solve. A start already balanced to ``tol`` of the external load returns at once.

What differs between solvers is their step and their residual, given by
``solver.relax_probe(control)``: an object with

- ``samples_input``: True when the residual of a step's *input* state is a by-product of
  that step (the explicit solver's forces), False when it is measured on the output;
- ``start(state, dt) -> (external peak, residual peak)`` [N], before the first step;
- ``sample(state, dt) -> (k_u, m_u, r_max)``: u . (r0 - r) [J], u . M u [kg m^2] and
  max |r| [N] at a monitor, accumulating u for the window mean;
- ``window(state) -> (moved, secant)``: |mean_k u - mean_(k-1) u|_M^2 [kg m^2] at a window
  end, and the window's secant frequency [rad/s] (None where not positive).

Measurements behind these choices: VALIDATION.md, "Solvers: measurements behind the
defaults".
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np


@dataclass(frozen=True)
class RelaxResult:
    """Outcome of a relaxation (:func:`relax`)."""

    steps: int
    """Steps taken."""
    residual: float
    """Final max out-of-balance force over free components / ``reference_force`` [-]."""
    motion: float
    """Motion of the last window's mean displacement / size of the solution [-]: a bound
    on the remaining displacement of the slowest mode."""
    converged: bool
    """Whether a convergence criterion was met within ``max_steps``."""
    reference_force: float
    """Reference force [N]: the largest external nodal load or initial out-of-balance force."""
    omega: float
    """Last estimate of the slowest remaining mode's angular frequency [rad/s]."""


def relax(solver, state, control, tol: float = 1e-3, max_steps: int = 500_000, *,
          monitor_steps: int = 10, check_steps: int = 1000, on_window=None) -> RelaxResult:
    """Relax ``state`` to static equilibrium under ``control`` in place (module docstring).

    Constrained components are first moved to ``control.target``; ``state`` holds the
    equilibrium on return, at zero velocity.

    Args:
        solver: A :class:`~warpfinger.fem.solvers.base.Solver`.
        tol: Relative tolerance of the motion test.
        max_steps: Step budget.
        monitor_steps: Steps between monitor samples (damping updates).
        check_steps: Steps between ``solver.check`` calls.
        on_window: Called with a dict (steps, time, omega_u, omega_secant, residual,
            motion) at the end of every judged window, for progress or diagnostics.
    """
    m = solver.model
    solver.apply_targets(state, control)
    state.particle_qd.zero_()
    dt = solver.relax_cfl / solver.cfl_safety * solver.stable_dt(state)
    probe = solver.relax_probe(control)
    external, initial = probe.start(state, dt)
    f_ref = max(external, initial)
    if initial <= tol * external or f_ref == 0.0:
        # Already in equilibrium (e.g. a quasi-static frame whose load did not change).
        return RelaxResult(0, initial / f_ref if f_ref else 0.0, 0.0, True, f_ref, 0.0)
    size = float(np.ptp(m.rest_positions_np, axis=0).max())
    m_floor = float(m.node_mass_np.sum()) * (1e-7 * size) ** 2
    cur, nxt = state, solver.scratch_state()
    secants: list[float] = []
    alpha, omega, omega_u, omega_sec, time = 0.0, 0.0, 0.0, math.inf, 0.0
    window_start, window_length, worst, motion_prev = 0.0, 0.0, 0.0, math.inf
    residual, motion, converged, steps, judged, m_u = 1.0, math.inf, False, 0, 0, 0.0
    final = None
    for steps in range(1, max_steps + 1):
        solver.step(cur, nxt, control, dt, damping=alpha)
        at, t_at = (cur, time) if probe.samples_input else (nxt, time + dt)
        if steps % monitor_steps == 0:
            k_u, m_u, r_max = probe.sample(at, dt)
            residual = r_max / f_ref
            worst = max(worst, residual)
            if k_u > 0.0 and m_u > 0.0:
                omega_u = math.sqrt(k_u / m_u)
                omega = min(omega_u, omega_sec)
                alpha = min(2.0 * omega, 2.0 / dt)
            if omega > 0.0 and t_at - window_start >= window_length:
                moved, secant = probe.window(at)
                if window_length > 0.0:  # a full window: judge it
                    motion = math.sqrt(moved / max(m_u, m_floor))
                    judged += 1
                    if on_window is not None:
                        on_window({"steps": steps, "time": t_at, "omega_u": omega_u,
                                   "omega_secant": omega_sec, "residual": worst,
                                   "motion": motion})
                    left = motion
                    if solver.relax_extrapolate:
                        q = motion / motion_prev
                        left = motion * max(1.0, q / (1.0 - q)) if q < 1.0 else math.inf
                    # Only the motion test bounds the error that is left, and only once the
                    # damping has followed the slowest moving mode (a full window's secant).
                    if left < tol and judged >= 2:
                        converged, residual, final, time = True, worst, at, t_at
                        break
                    motion_prev = motion
                    if secant is not None:
                        secants = (secants + [secant])[-solver.relax_secants:]
                        omega_sec = min(secants)
                window_start, window_length, worst = t_at, 1.0 / omega, 0.0
        cur, nxt = nxt, cur
        time += dt
        if steps % check_steps == 0:
            solver.check(cur, steps, time)
        if steps % solver.dt_refresh_steps == 0:
            dt = solver.relax_cfl / solver.cfl_safety * solver.stable_dt(cur)
    final = cur if final is None else final
    if final is not state:
        state.assign(final)
    state.particle_qd.zero_()
    solver.check(state, steps, time)
    return RelaxResult(steps, residual, motion, converged, f_ref, omega)
