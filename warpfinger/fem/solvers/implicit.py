"""Implicit dynamics: each time step minimises the incremental potential by Newton.

The explicit solver's step is bounded by the fastest mode of the body (the dilatational
wave through a chamber wall: 1.6 us at 19 kPa on the default finger); an implicit step
is bounded only by the accuracy wanted of the motion. One step of length h solves the
equations of motion at the new positions, M a = f(x) - alpha M v, written with the
integrator's v = (x - x^) / c and a = (v - v^) / c (``warpfinger.fem.terms.inertia``):

    x = argmin E(x),   E(x) = (1 + alpha c) / (2 c^2) |x - x~|_M^2 + Pi(x),

Pi the static solver's total potential (deviatoric Yeoh, the volumetric scheme, follower
pressure -p V, gravity, point load, contact): the inertia term joins the energy terms of a
:class:`~warpfinger.fem.solvers.static.SolverStatic`, and each step runs Newton on their
sum with that solver's tangent, descent direction (symmetric indefinite LDL^T of the
augmented nodal-volume system, shifted only where a step is not a descent direction),
Armijo line search on E, contact step limit and inversion check. Integrators:

- backward Euler: x^ = x_n, v^ = v_n, c = h. On x'' = -omega^2 x its root is
  z = 1 / (1 - i omega h): amplitude (1 + omega^2 h^2)^(-1/2) per step, period
  2 pi h / atan(omega h); first order, strongly damping (about exp(-omega^2 h / 2) per
  unit time at small omega h).
- BDF2 (default), applied to x' = v and v' = a alike, with the step ratio
  w = h_n / h_(n-1): x^ = ((1 + w)^2 x_n - w^2 x_(n-1)) / (1 + 2 w), the same for v^, and
  c = h (1 + w) / (1 + 2 w) (2 h / 3 at a constant step). Its principal root on
  x'' = -omega^2 x is z = (2 + sqrt(1 + 2 i omega h)) / (3 - 2 i omega h): amplitude
  1 - (omega h)^4 / 4 + O((omega h)^6) per step, second order; the parasitic root
  (about 1/3) dies within a few steps. Its first step, and the first after the history
  breaks (a new case, a relaxation, a state assigned from outside), is backward Euler.

Loads are taken at the end of each step (``load_fraction = 1``): the implicit methods
balance forces at t_(n+1).

Step control. ``[solver] implicit_dt_ms`` is the step the solver starts with and grows back
to; the stepping loop (``stepping.py``) divides each output frame into equal substeps no
longer than :meth:`SolverImplicit.stable_dt`, the current step, so a substep never crosses a
frame's end. A step whose Newton solve fails (no descent direction, the line search
exhausted, an element that would invert, no convergence within
``newton_max_iterations``, or a surface vertex that would end deeper inside the solid than
before the step: ``ContactPenalty.penetration``) is retried as two half steps (recursively), and the current
step becomes the half; after ``grow_after`` steps without a failure it doubles, up to
``implicit_dt``. A failed step no longer than ``explicit_fallback`` (64) explicit stable
steps is taken by the explicit solver's substeps instead (contact kinks, where no step
length lets Newton converge); the run stops only if halving goes on ``halvings_max`` (12)
times without reaching that length.

Convergence (``newton_tol``): the largest nodal out-of-balance force below tol times the
reference force (the larger of the largest external nodal load and the largest
out-of-balance force at the predictor x^ + c v^), or a full Newton step that moves no
node by more than tol times the time step's motion. The second test is for contact: where
a pair touches at an edge or a vertex of its triangle the tangent holds only the
penalty's Gauss-Newton part (the distance's curvature k g / d is dropped to keep it
positive semi-definite), and Newton converges linearly at a rate near 1 while the
residual is already small (0.997 per iteration measured on the 6 mm finger at 7.2 kPa,
with steps of 5e-10 m against a time step's motion of 1e-4 m).

Modified Newton. A factorisation is kept while it keeps converging: the next iteration
(also the first of the next step, when the inertia weight w is unchanged) solves with the
factors of an earlier tangent, and the tangent is assembled and factored anew only where
that step is not a descent direction, its line search fails, or the iteration reduced
max |r| by less than ``contraction`` (``stalled_contraction`` once a fresh factorisation
itself converged that slowly). ``summary_fields`` reports steps, Newton iterations
(accepted linear solves) and factorisations per case.

Relaxation (a frame past a limit point where Newton statics fails) is the explicit
solver's on the same model; the checks and energies are the shared ones
(``base.Solver``).
"""

from __future__ import annotations

import math

import numpy as np

from warpfinger.errors import WarpfingerError
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.reference_numpy import pressure_forces
from warpfinger.fem.solvers.base import (
    SimulationError,
    Solver,
    SolverTermError,
    device_terms,
    term_named,
)
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.linear import SingularSystem, single_threaded_blas
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.fem.terms.inertia import Inertia

__all__ = ["INTEGRATORS", "SolverImplicit", "bdf2_coefficients"]

INTEGRATORS = ("bdf2", "backward-euler")
"""The ``[solver] integrator`` values."""


def bdf2_coefficients(h: float, h_prev: float | None) -> tuple[float, float, float]:
    """(a, b, c) of one step: x^ = a x_n - b x_(n-1), v^ likewise, v = (x - x^) / c.

    Variable-step BDF2 with w = h / h_prev: a = (1 + w)^2 / (1 + 2 w), b = w^2 / (1 + 2 w),
    c = h (1 + w) / (1 + 2 w); without a previous step (``h_prev`` None), backward Euler
    (1, 0, h).
    """
    if h_prev is None:
        return 1.0, 0.0, h
    w = h / h_prev
    return (1.0 + w) ** 2 / (1.0 + 2.0 * w), w * w / (1.0 + 2.0 * w), h * (1.0 + w) / (1.0 + 2.0 * w)


class _CountedLinear:
    """The static solver's linear solver, counting numerical factorisations."""

    def __init__(self, inner):
        self.inner, self.count = inner, 0

    def factor(self, A, **kw):
        self.count += 1
        return self.inner.factor(A, **kw)

    def __getattr__(self, name):
        return getattr(self.inner, name)


class SolverImplicit(Solver):
    """Implicit time stepping (backward Euler or BDF2) by Newton on the incremental potential.

    Args:
        model: The model to integrate.
        config: A :class:`warpfinger.scene.SolverConfig` (``integrator``, ``implicit_dt``,
            ``newton_tol``, ``newton_max_iterations``, ``damping``, ``volumetric``,
            ``deviatoric``, ``linear``); None for the defaults.
        max_speed: Node speed [m/s] above which ``check`` reports a runaway.
        terms: Device force terms (``base.device_terms``); each must have a tangent.
        contact, substrate: Added to ``terms`` (the substrate strip is refused: no tangent).

    Raises:
        SolverTermError: a term without a tangent (the substrate strip).
        WarpfingerError: an unknown integrator or a non-positive step.
    """

    kind = "implicit"
    follows_stable_dt = True
    """The stepping loop plans each frame's substeps below :meth:`stable_dt`, the current
    (adaptive) step, and re-plans a frame when it has been halved."""
    load_fraction = 1.0
    grow_after: int = 3
    """Steps without a failure after which a halved step doubles again."""
    halvings_max: int = 12
    """A step is halved at most this often below ``implicit_dt`` before the run stops."""
    explicit_fallback: int = 64
    """A failed step no longer than this many explicit stable steps is taken by the
    explicit solver instead of being halved (:meth:`_explicit_over`)."""
    contraction: float = 0.5
    """Modified Newton keeps a factorisation while each iteration reduces max |r| at least
    by this factor (linear convergence at that rate costs fewer factorisations than the
    quadratic steps they would buy)."""

    stalled_contraction: float = 0.9
    """Where a fresh factorisation contracted max |r| by less than ``contraction`` (linear
    convergence that a new tangent does not cure: touching pairs whose distance curvature
    the Gauss-Newton tangent leaves out), the factors are kept while each iteration
    reduces max |r| at least by this factor."""

    def __init__(self, model: Model, config=None, *, max_speed: float | None = None,
                 terms=(), contact=None, substrate=None):
        super().__init__(model, max_speed=max_speed,
                         terms=device_terms(contact, substrate, terms))
        missing = self.tangent_missing()
        if missing is not None:
            raise SolverTermError(f"solver.kind = \"implicit\" needs the tangent of every "
                                  f"term, and {missing}; use solver.kind = \"explicit\"")
        self.integrator = getattr(config, "integrator", "bdf2")
        if self.integrator not in INTEGRATORS:
            raise WarpfingerError(f"[solver] integrator = {self.integrator!r}: must be one "
                                  f"of {', '.join(map(repr, INTEGRATORS))}")
        self.dt_max = float(getattr(config, "implicit_dt", 2.5e-3))
        if not self.dt_max > 0.0:
            raise WarpfingerError(f"[solver] implicit_dt_ms = {self.dt_max * 1e3!r}: "
                                  "must be > 0")
        self.tol = float(getattr(config, "newton_tol", 1.0e-5))
        self.max_iterations = int(getattr(config, "newton_max_iterations", 25))
        self.damping = float(getattr(config, "damping", 0.0))
        self.relaxer = SolverExplicit(model, config, max_speed=max_speed, terms=self.terms)
        """The explicit solver on the same model: its forces, energies and relaxation."""
        self.forces = self.relaxer.forces
        self.cfl_safety = self.relaxer.cfl_safety
        self._contact = term_named(self.terms, "contact")
        self._probe, self._through = None, 0.0
        self.static = SolverStatic(model, config, contact=self._contact)
        """Newton's machinery: terms (with :attr:`inertia` added), tangent, descent, line
        search, contact step limit, inversion check."""
        self.inertia = Inertia(model.element, self.static.mass)
        self.static.terms.append(self.inertia)
        self._linear = self.static.linear = _CountedLinear(self.static.linear)
        self.h = self.dt_max
        """Current step [s] (:meth:`stable_dt`)."""
        self._run = 0
        self._x = self._v = self._prev = self._written = None
        self._scratch_pair = None
        self._factored = None   # (inertia weight, augmented rows) of the kept factors
        self._totals = self._zero_counts()
        self._counts = self._zero_counts()

    # --- protocol ------------------------------------------------------------------------

    def stable_dt(self, state: State) -> float:
        """The current step [s]: ``implicit_dt``, or less after a failed solve.

        One part in 1e9 above it, so that a frame that is a whole number of steps up to
        rounding (10 ms / 5 ms = 2.0000000000000018) is not given one more.
        """
        return self.h * (1.0 + 1e-9)

    def relax(self, state: State, control: Control, tol: float = 1e-3,
              max_steps: int | None = None, **kw):
        """Damped dynamic relaxation by the explicit solver on the same model."""
        return self.relaxer.relax(state, control, tol, max_steps, **kw)

    def relax_probe(self, control: Control):
        return self.relaxer.relax_probe(control)

    def summary_fields(self) -> dict:
        """Settings, and the work since the previous call (``CaseRunner`` calls it once per
        case, at its end): steps, Newton iterations, factorisations, halvings."""
        counts, self._counts = self._counts, self._zero_counts()
        return {"integrator": self.integrator, "implicit_dt_s": self.dt_max,
                "newton_tol": self.tol, "damping_per_s": self.damping,
                "linear_solver": self._linear.name,
                "volumetric": self.static.volumetric, "deviatoric": self.static.deviatoric,
                **counts}

    @property
    def totals(self) -> dict:
        """Steps, Newton iterations, factorisations and halvings since construction."""
        return dict(self._totals)

    @staticmethod
    def _zero_counts() -> dict:
        return {"implicit_steps": 0, "newton_iterations": 0, "factorizations": 0,
                "step_halvings": 0, "min_step_s": float("inf"), "explicit_substeps": 0}

    def _count(self, **inc) -> None:
        for c in (self._counts, self._totals):
            for k, v in inc.items():
                c[k] = min(c[k], v) if k == "min_step_s" else c[k] + v

    # --- a step ----------------------------------------------------------------------------

    @single_threaded_blas
    def step(self, state_in: State, state_out: State, control: Control, dt: float,
             damping: float | None = None) -> None:
        """Advance ``dt`` [s] from ``state_in`` into ``state_out`` (halving inside the step
        where a solve fails); ``damping``: alpha [1/s], default the config's."""
        alpha = self.damping if damping is None else float(damping)
        self._resume(state_in)
        pressure, f_const = self.static._loads(control)
        target = control.target.numpy().astype(np.float64)
        self._advance(dt, (pressure, f_const), target, alpha, 0, control)
        state_out.set_positions(self._x)
        state_out.particle_qd.assign(self._v.astype(np.float32))
        self._written = state_out.positions()
        self._run += 1
        if self._run >= self.grow_after and self.h < self.dt_max:
            self.h, self._run = min(2.0 * self.h, self.dt_max), 0

    def _resume(self, state: State) -> None:
        """Continue from the solver's own float64 history if ``state`` is what it last
        wrote; else start anew from ``state`` (BDF2 restarts with backward Euler)."""
        x = state.positions()
        if self._written is None or not np.array_equal(x, self._written):
            self._x, self._v, self._prev = x, state.velocities(), None
            self._through = self._pass_through(x)

    def _advance(self, h: float, loads, target, alpha: float, depth: int, control) -> None:
        failure = self._attempt(h, loads, target, alpha)
        if failure is None:
            return
        if self._explicit_over(h, control, alpha):
            return
        if depth >= self.halvings_max:
            raise SimulationError(
                f"implicit step: {failure} at a step of {h:.4g} s, {depth} halvings below "
                f"the frame's substep. Hint: lower the load rate, raise solver.newton_tol "
                f"or solver.newton_max_iterations, or use solver.kind = \"explicit\"",
                step=self._totals["implicit_steps"], time=0.0)
        self.h, self._run = min(self.h, 0.5 * h), 0
        self._count(step_halvings=1)
        self._advance(0.5 * h, loads, target, alpha, depth + 1, control)
        self._advance(0.5 * h, loads, target, alpha, depth + 1, control)

    def _explicit_over(self, h: float, control: Control, alpha: float) -> bool:
        """Take ``h`` [s] by the explicit solver's substeps if it is at most
        ``explicit_fallback`` of them (True), else leave it (False).

        Where Newton cannot converge at any step length (seen on the 6 mm finger at
        10 kPa with walls in contact, down to 1.2 us; most likely a kink of the penalty
        energy, where a vertex's nearest triangle switches or a pair comes and goes, so
        that the residual cannot fall below the jump of the contact force) halving ends
        at steps this short, and the explicit method, which needs no solve, crosses the
        interval. The BDF2 history restarts after it.
        """
        if self._scratch_pair is None:
            self._scratch_pair = (self.model.state(), self.model.state())
        a, b = self._scratch_pair
        a.set_positions(self._x)
        a.particle_qd.assign(self._v.astype(np.float32))
        dt = self.relaxer.stable_dt(a)
        if h > self.explicit_fallback * dt:
            return False
        n = max(1, math.ceil(h / dt))
        for _ in range(n):
            self.relaxer.step(a, b, control, h / n, damping=alpha)
            a, b = b, a
        self._x, self._v, self._prev = a.positions(), a.velocities(), None
        self._through = self._pass_through(self._x)
        self._count(explicit_substeps=n)
        return True

    def _pass_through(self, x: np.ndarray) -> float:
        """Deepest pass-through [m] of a surface vertex into the solid at ``x``
        (``ContactPenalty.penetration``), 0 without contact."""
        if self._contact is None:
            return 0.0
        if self._probe is None:
            self._probe = self.model.state()
        self._probe.set_positions(x)
        return self._contact.penetration(self._probe)

    def _attempt(self, h: float, loads, target, alpha: float) -> str | None:
        """One step of ``h`` [s] from the history; None on success (history advanced),
        else why it failed."""
        x, v = self._x, self._v
        bdf2 = self.integrator == "bdf2" and self._prev is not None
        a, b, c = bdf2_coefficients(h, self._prev[2] if bdf2 else None)
        if bdf2:
            x_hat = a * x - b * self._prev[0]
            v_hat = a * v - b * self._prev[1]
        else:
            x_hat, v_hat = x, v
        self.inertia.set_step(c, x_hat + c * v_hat, damping=alpha, anchor=x_hat)
        fixed = self.static.ref.fixed
        start = x_hat + c * v_hat
        start[fixed] = target[fixed]
        if self.static._min_volume_ratio(start)[0] <= 0.0:
            start = x.copy()
            start[fixed] = target[fixed]
        # The predictor moves the surface by the step's motion (mm at the curling finger's
        # speed), far more than the 0.2 mm contact thickness: limited like a Newton step, so
        # that Newton does not start with a wall already through its neighbour, where the
        # penalty, acting only within the thickness, holds it there (walls 1.9 mm through
        # each other at 19 kPa on the coarse finger without this).
        limit = self.static._contact_step_limit(x, start - x)
        if limit < 1.0:
            start = x + limit * (start - x)
        y, failure = self._newton(start, *loads, x)
        if y is None:
            return failure
        through = self._pass_through(y)
        if through > self._through + 1.0e-9:
            # Newton's step limit is linearised along each pair's normal, so a large
            # step can still carry a vertex past a triangle it slides by: the step is
            # refused, and halving (at last the explicit substeps) crosses the interval.
            return f"a surface vertex would pass {through * 1e3:.3g} mm into the solid"
        self._through = through
        v_new = (y - x_hat) / c
        v_new[fixed] = 0.0
        self._prev = (x, v, h)
        self._x, self._v = y, v_new
        self._count(implicit_steps=1, min_step_s=h)
        return None

    # --- Newton on the incremental potential ---------------------------------------------

    def _newton(self, y: np.ndarray, pressure, f_const, origin: np.ndarray):
        """(minimiser of E from ``y``, None) or (None, why it failed); ``origin``: x_n, the
        positions at the start of the time step (for the increment test)."""
        st, free = self.static, self.static.free
        r, pi = st.residual(y, pressure, f_const), st.energy(y, pressure, f_const)
        f_ext = np.abs(f_const)
        if len(st.ref.faces):
            f_ext = np.maximum(f_ext, np.abs(pressure_forces(st.ref, y, pressure)))
        f_ref = max(_peak(f_ext), _peak(r)) or 1.0
        goal = self.tol * f_ref
        size = float(np.ptp(self.model.rest_positions_np, axis=0).max())
        norm = _peak(r)
        if norm <= goal:
            return y, None
        factors_before = self._linear.count
        fresh = stalled = False
        try:
            for _ in range(self.max_iterations):
                rf = r.ravel()[free]
                d = None if fresh else self._reuse(rf)
                if d is None:
                    d = self._factor(y, pressure, rf)
                    if d is None:
                        return None, "no descent direction"
                    fresh = True
                step = np.zeros(y.size)
                step[free] = d
                step = step.reshape(y.shape)
                found = st._line_search(y, step, float(np.dot(rf, d)), pi,
                                        lambda z: st.energy(z, pressure, f_const))
                if found is None and not fresh:
                    self._factored = None    # stale factors: refactor and retry
                    continue
                r_trial = None
                if found is None:
                    # The energy cannot tell (its change below its float64 resolution:
                    # I1b - 3 and J - 1 cancel at small strain) or has a kink (contact
                    # pairs): take the limited full step if it lowers max |r|, as the
                    # static solver's continuation does.
                    limit = st._contact_step_limit(y, step)
                    trial = y + limit * step
                    if st._min_volume_ratio(trial)[0] > 0.0:
                        r_trial = st.residual(trial, pressure, f_const)
                    if r_trial is None or not _peak(r_trial) < norm:
                        return None, "the line search found no decrease of the energy"
                    found = (limit, trial, st.energy(trial, pressure, f_const))
                alpha, y, pi = found
                r = st.residual(y, pressure, f_const) if r_trial is None else r_trial
                self._count(newton_iterations=1)
                before, norm = norm, _peak(r)
                if norm <= goal or (alpha * np.abs(d).max() <= 1e-12 * size
                                    and norm <= 1e-3 * f_ref):
                    # Converged, or at the residual's float64 floor (see SolverStatic).
                    return y, None
                if alpha == 1.0 and _peak(step) <= self.tol * _peak(y - origin):
                    # The increment test: a full step that moves no node by more than tol
                    # of the time step's motion. Where contact pairs touch at an edge or a
                    # vertex the tangent lacks the distance's curvature k g / d (the
                    # Gauss-Newton part only, SolverStatic), and Newton converges
                    # linearly at a rate near 1 (measured 0.997 on the 6 mm finger at
                    # 7.2 kPa) while the residual is already small.
                    return y, None
                rate = norm / before
                if fresh and rate > self.contraction:
                    # A new tangent converged no faster: the rate is the Gauss-Newton
                    # contact tangent's (its missing curvature), not the factors' age.
                    # Keep them while they still contract at all.
                    stalled = True
                if not fresh and rate > (self.stalled_contraction if stalled
                                         else self.contraction):
                    self._factored = None
                fresh = False
            return None, f"no convergence in {self.max_iterations} Newton iterations"
        finally:
            self._count(factorizations=self._linear.count - factors_before)

    def _factor(self, y, pressure, rf):
        """Assemble and factor the tangent of E at ``y``; the descent direction for the
        free residual ``rf`` (``SolverStatic._descent``), or None."""
        st, free = self.static, self.static.free
        K, B = st.tangent_parts(y, pressure)
        K = K.tocsr()[free][:, free]
        B = None if B is None else B[:, free]
        d = st._descent(K, B, rf)
        self._factored = None if d is None else (
            self.inertia.weight, 0 if B is None else B.shape[0])
        return d

    def _reuse(self, rf):
        """The step with the kept factors (modified Newton), or None where there are none
        for this inertia weight, the solve fails or the step does not descend."""
        if self._factored is None or not math.isclose(self._factored[0], self.inertia.weight,
                                                      rel_tol=1e-9):
            return None
        rhs = np.concatenate([rf, np.zeros(self._factored[1])])
        try:
            d = self._linear.solve(rhs)[: len(rf)]
        except SingularSystem:
            return None
        return d if np.dot(rf, d) > 0.0 else None


def _peak(r: np.ndarray) -> float:
    """Largest nodal norm of ``r`` (node_count, 3) [N]."""
    return float(np.max(np.linalg.norm(r, axis=1), initial=0.0))
