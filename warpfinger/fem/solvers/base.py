"""The protocol every time-stepping solver implements, and what they share.

A solver advances a :class:`~warpfinger.fem.model.State` by ``step(state_in, state_out,
control, dt)`` (Newton's signature; callers swap the states), says how long a step may be
(``stable_dt``, ``frame_substeps``), checks a state for blow-up (``check``), reports the
discrete energies (``energies``) and the forces at a state (``compute_forces``: the clamp
reaction and residuals), relaxes to static equilibrium (``relax``, by the one driver in
``relax.py``, with the solver's step and residual through ``relax_probe``), says whether
Newton statics can stand in for its relaxation (``tangent_missing``), and names what it
adds to a case's summary (``summary_fields``). The stepping loop of every caller is
``stepping.py``. Solvers are registered by their ``[solver] kind`` in ``registry.py``.

Device force terms (contact, substrate) reach a solver as a list of objects with
``add_forces(state, control, f)`` and ``limit_dt(state, dt)`` (the device side of
:class:`warpfinger.fem.terms.base.EnergyTerm`); :func:`device_terms` wraps the contact and
substrate models in that interface.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.errors import WarpfingerError
from warpfinger.kernels import fem, fem_p2
from warpfinger.fem.model import Control, Model, State


class SimulationError(WarpfingerError):
    """A run that went wrong: an inverted element, a non-finite value or a runaway node.

    Attributes:
        step: Step count at which the check failed.
        time: Simulated time [s] at that step.
        element: Index of the first offending tet, or None.
        node: Index of the first offending node, or None.
        suspect: Where the failure most likely began: the most compressed tet of the last
            state that passed the checks, or None (no check passed yet, or not a blow-up).
    """

    def __init__(self, message: str, *, step: int, time: float, element: int | None = None,
                 node: int | None = None, suspect: int | None = None):
        super().__init__(message)
        self.step, self.time, self.element, self.node = step, time, element, node
        self.suspect = suspect


class SolverTermError(WarpfingerError):
    """A solver was given a force term it cannot use."""


# --- device force terms --------------------------------------------------------------------


class DeviceTerm:
    """A contact or substrate model seen through the term interface's device side.

    Args:
        source: An object with ``add_forces(state, f)`` and ``limit_dt(state, dt)``
            (:class:`~warpfinger.fem.contact.ContactPenalty`,
            :class:`~warpfinger.fem.substrate.SubstrateStrip`).
        name: What the term is (``contact``, ``substrate``): solvers that treat a term in
            their own way (XPBD's contact constraints) look it up by this name.
        has_tangent: Whether Newton statics (``SolverStatic``) models this term.
        label: How messages name the term (default ``name``).
    """

    def __init__(self, source, name: str, *, has_tangent: bool, label: str | None = None):
        self.source, self.name, self.has_tangent = source, name, has_tangent
        self.label = label or f"the {name} term"

    def add_forces(self, state: State, control: Control | None, f: wp.array) -> None:
        """Add the term's forces at ``state`` into ``f`` [N]."""
        self.source.add_forces(state, f)

    def limit_dt(self, state: State, dt: float) -> float:
        """The stable step [s] no longer than ``dt`` with this term's stiffness added."""
        return self.source.limit_dt(state, dt)


def device_terms(contact=None, substrate=None, terms=()) -> list:
    """The force terms of a solver: ``terms`` plus the contact and substrate models given
    (each wrapped in :class:`DeviceTerm`), in that order."""
    out = list(terms)
    if contact is not None:
        out.append(DeviceTerm(contact, "contact", has_tangent=True))
    if substrate is not None:
        out.append(DeviceTerm(substrate, "substrate", has_tangent=False,
                              label="[substrate] strips"))
    return out


def term_source(term):
    """The model behind a force term: a :class:`DeviceTerm`'s source, the penalty of a
    ``warpfinger.fem.terms`` contact term, the strip of a substrate term, else the term."""
    for attr in ("source", "penalty", "strip"):
        value = getattr(term, attr, None)
        if value is not None:
            return value
    return term


def term_has_tangent(term) -> bool:
    """Whether Newton statics models ``term``: its ``has_tangent``, else whether it has a
    host Hessian (``EnergyTerm.hessian``)."""
    flag = getattr(term, "has_tangent", None)
    return bool(flag) if flag is not None else callable(getattr(term, "hessian", None))


def term_named(terms, name: str):
    """The model behind the term called ``name`` in ``terms`` (:func:`term_source`), or
    None."""
    for term in terms:
        if getattr(term, "name", None) == name:
            return term_source(term)
    return None


# --- the protocol --------------------------------------------------------------------------


class Solver:
    """Base of the time-stepping solvers: the protocol, and the checks they share.

    Subclasses set :attr:`kind`, build :attr:`forces` (an
    :class:`~warpfinger.fem.solvers.elastic.ElasticForces`) and implement :meth:`step`,
    :meth:`stable_dt` and :meth:`relax_probe`.

    Args:
        model: The model to integrate.
        max_speed: Node speed [m/s] above which :meth:`check` reports a runaway; default the
            dilatational wave speed at rest, sqrt((K + 4/3 mu0) / rho), which no material
            point of a stable solution approaches.
        terms: Device force terms (:func:`device_terms`).
    """

    kind: str = ""
    """The ``[solver] kind`` this class is registered under."""
    check_steps: int = 100
    """The stepping loop runs :meth:`check` this often, and at the end of every frame."""
    follows_stable_dt: bool = True
    """Whether the stepping loop re-estimates :meth:`stable_dt` within a frame and shortens
    the substep when the estimate falls below it (a stability limit, not an accuracy
    choice)."""
    dt_refresh_steps: int = 100
    """Longest interval [steps] between those re-estimates (and :meth:`relax`'s)."""
    dt_refresh_min_steps: int = 10
    """Shortest interval: where the estimate fell by more than ``dt_drift`` since the last
    one, the interval halves, down to this; otherwise it doubles back."""
    dt_drift: float = 0.05
    load_fraction: float = 0.5
    """Where in a substep of length h the stepping loop sets the loads: at t + load_fraction
    h (the midpoint for the explicit solvers; 1, the step's end, for implicit methods,
    which balance forces there)."""
    relax_cfl: float = 0.5
    """Relaxation step as a fraction of ``stable_dt / cfl_safety`` (see subclasses)."""
    relax_max_steps: int = 500_000
    """Default step budget of :meth:`relax`."""
    relax_secants: int = 1
    """:meth:`relax` damps with the smallest of this many last window secants."""
    relax_extrapolate: bool = False
    """Whether :meth:`relax` tests the window motion extrapolated as a geometric series
    (``relax.py``) rather than the last window's motion."""

    def __init__(self, model: Model, *, max_speed: float | None = None, terms=()):
        self.model = model
        self.terms = list(terms)
        c0 = math.sqrt((model.bulk + 4.0 / 3.0 * model.mu0) / model.density)
        self.max_speed = float(max_speed) if max_speed is not None else c0
        d = model.device
        self._dt_buf = wp.zeros(1, dtype=float, device=d)
        self._bad = wp.zeros(3, dtype=wp.int32, device=d)
        self._last_good: wp.array | None = None  # positions at the last check passed
        self._last_good_at = (0, 0.0)
        self._scratch: State | None = None

    # --- what every solver implements --------------------------------------------------

    def step(self, state_in: State, state_out: State, control: Control, dt: float,
             damping: float | None = None) -> None:
        """Advance one step of ``dt`` [s] from ``state_in`` into ``state_out``; ``damping``:
        mass-proportional rate alpha [1/s] (default the config's)."""
        raise NotImplementedError

    def stable_dt(self, state: State) -> float:
        """The step [s] the solver takes at ``state``."""
        raise NotImplementedError

    def relax_probe(self, control: Control):
        """The residual :meth:`relax` measures (an object of ``relax.py``'s probe shape)."""
        raise NotImplementedError

    def refresh_dt(self, state: State) -> float:
        """An estimate [s] the stepping loop follows within a frame, relative to its value at
        the frame's start (so only its changes matter); default :meth:`stable_dt`."""
        return self.stable_dt(state)

    def frame_substeps(self, state: State, duration: float) -> int:
        """Equal substeps for an output frame of ``duration`` [s]: the fewest that keep
        below :meth:`stable_dt`."""
        return max(1, math.ceil(duration / self.stable_dt(state)))

    def summary_fields(self) -> dict:
        """Solver settings a case's summary records (``summary.json``)."""
        return {}

    def tangent_missing(self) -> str | None:
        """Why Newton statics cannot solve this solver's equilibrium (a phrase for an error
        message), or None when it can: the same energy with an exact tangent."""
        for term in self.terms:
            if not term_has_tangent(term):
                label = getattr(term, "label", None) or f"the {term.name} term"
                return f"{label} (no tangent)"
        return None

    # --- shared ----------------------------------------------------------------------------

    def compute_forces(self, state: State, control: Control | None = None, *,
                       elastic: bool = True) -> wp.array:
        """state.particle_f = elastic + pressure + point-load + term forces at
        state.particle_q [N]: the gradient of the energy every solver discretises.

        Gravity and damping are not included (integrators add them). With ``control=None``
        only the elastic and term forces; with ``elastic=False`` only the external loads.
        """
        self.forces.zero_scratch(state, elastic)
        self.forces.launches(state, control, elastic, record=False)
        if elastic:
            for term in self.terms:
                term.add_forces(state, control, state.particle_f)
        return state.particle_f

    def energies(self, state: State) -> dict[str, float]:
        """Elastic, kinetic and gravitational energy [J]
        (:meth:`~warpfinger.fem.solvers.elastic.ElasticForces.energies`)."""
        return self.forces.energies(state)

    def relax(self, state: State, control: Control, tol: float = 1e-3,
              max_steps: int | None = None, **kw):
        """Static equilibrium under ``control`` by damped dynamics, in place on ``state``
        (:func:`warpfinger.fem.solvers.relax.relax`); returns a ``RelaxResult``."""
        from warpfinger.fem.solvers.relax import relax

        return relax(self, state, control, tol,
                     self.relax_max_steps if max_steps is None else max_steps, **kw)

    def advance(self, state: State, other: State, control: Control, duration: float, *,
                time: float = 0.0, step: int = 0, on_step=None, substeps: int | None = None):
        """One frame of ``duration`` [s] through the stepping loop
        (:class:`warpfinger.fem.solvers.stepping.Stepper`); ``on_step(t, control)`` sets the
        loads at each substep's midpoint. Returns (state, other, time, step)."""
        from warpfinger.fem.solvers.stepping import Stepper

        stepper = self.__dict__.get("_stepper")
        if stepper is None or stepper.control is not control:
            stepper = self._stepper = Stepper(self, control)
        stepper.on_load, stepper.time, stepper.step = on_step, time, step
        state, other = stepper.frame(state, other, time + duration, substeps=substeps)
        return state, other, stepper.time, stepper.step

    def scratch_state(self) -> State:
        """A second state owned by the solver (for :meth:`relax`)."""
        if self._scratch is None:
            self._scratch = self.model.state()
        return self._scratch

    def apply_targets(self, state: State, control: Control) -> None:
        """Move the constrained components of ``state`` to ``control.target``."""
        mask = self.model.fixed_mask_np
        if not mask.any():
            return
        x = state.positions()
        target = control.target.numpy().astype(np.float64)
        for axis, bit in enumerate((1, 2, 4)):
            held = (mask & bit) != 0
            x[held, axis] = target[held, axis]
        state.set_positions(x)

    def element_dt(self, state: State, bulk: float) -> float:
        """min_e dt_e [s] of ``kernels.fem.stable_dt_kernel`` at ``state`` with bulk modulus
        ``bulk`` [Pa] (0: shear waves only), before any safety factor or term.

        Raises:
            SimulationError: if no element has positive volume.
        """
        m = self.model
        self._dt_buf.fill_(np.inf)
        wp.launch(fem.stable_dt_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, m.tet_indices, m.tet_dm_inv, m.c10, m.c20, m.c30,
                          bulk, m.density],
                  outputs=[self._dt_buf], device=m.device)
        dt = float(self._dt_buf.numpy()[0])
        if not math.isfinite(dt):
            raise SimulationError("no element with positive volume: cannot estimate a time "
                                  "step", step=0, time=0.0)
        return dt

    def check(self, state: State, step: int, time: float) -> None:
        """Raise :class:`SimulationError` on an inverted tet, a non-finite or runaway node.

        A quadratic element is inverted when one of its eight linear sub-tets is, or det F
        at one of its quadrature points is not positive.

        Args:
            state: The state to check.
            step, time: Where the run is, for the message [s].
        """
        m = self.model
        self._bad.assign(np.array([m.tet_count, m.node_count, m.node_count], dtype=np.int32))
        wp.launch(fem.check_nodes_kernel, dim=m.node_count,
                  inputs=[state.particle_q, state.particle_qd, self.max_speed],
                  outputs=[self._bad], device=m.device)
        if m.element.order == 1:
            wp.launch(fem.check_tets_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, m.tet_indices], outputs=[self._bad],
                      device=m.device)
        else:  # the eight linear sub-tets, and J <= 0 at a quadrature point
            if getattr(self, "_sub_tets", None) is None:
                self._sub_tets = wp.array(m.element.sub_tets(m.mesh.tets).astype(np.int32),
                                          dtype=wp.int32, device=m.device)
                self._bad_sub = wp.zeros(1, dtype=wp.int32, device=m.device)
            self._bad_sub.fill_(8 * m.tet_count)
            wp.launch(fem.check_tets_kernel, dim=8 * m.tet_count,
                      inputs=[state.particle_q, self._sub_tets], outputs=[self._bad_sub],
                      device=m.device)
            wp.launch(fem_p2.p2_check_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, state.particle_q_lo, m.tet_indices,
                              m.qp_gradients], outputs=[self._bad], device=m.device)
        bad_tet, bad_node, fast_node = (int(v) for v in self._bad.numpy())
        if m.element.order == 2:
            bad_tet = min(bad_tet, int(self._bad_sub.numpy()[0]) // 8)
        where = f"step {step}, t = {time:.6g} s"
        if bad_node < m.node_count:
            suspect, before = self._last_good_report()
            raise SimulationError(
                f"{where}: node {bad_node} has a non-finite position or velocity{before}. "
                "Hint: the time step is above the stability limit; lower solver.cfl_safety "
                "or use stable_dt()", step=step, time=time, node=bad_node, suspect=suspect)
        if bad_tet < m.tet_count:
            J = self._tet_volume_ratio(state, bad_tet)
            suspect, before = self._last_good_report()
            raise SimulationError(
                f"{where}: element {bad_tet} inverted (J = {J:.4g}){before}. Hint: the load "
                "is too high for this mesh or the step too large; lower the pressure or "
                "solver.cfl_safety, raise solver.damping_per_s, or refine the mesh near "
                "the element", step=step, time=time, element=bad_tet, suspect=suspect)
        if fast_node < m.node_count:
            speed = float(np.linalg.norm(state.particle_qd.numpy()[fast_node]))
            raise SimulationError(
                f"{where}: node {fast_node} moves at {speed:.4g} m/s, above the bound "
                f"{self.max_speed:.4g} m/s (the material's wave speed). Hint: the solution "
                "is unstable; lower solver.cfl_safety or raise solver.damping_per_s",
                step=step, time=time, node=fast_node)
        # Passed: kept so that a later failure can say where the trouble began.
        if self._last_good is None:
            self._last_good = wp.empty_like(state.particle_q)
        wp.copy(self._last_good, state.particle_q)
        self._last_good_at = (step, time)

    def _last_good_report(self) -> tuple[int | None, str]:
        """The most compressed element of the last state that passed :meth:`check`, and a
        clause naming it for the error message ("" when none passed yet).

        A check every ``check_steps`` can find a blow-up after it has spread: the lowest
        numbered non-finite node or inverted element is then anywhere in the spread region,
        not where it began. The smallest volume ratio of the last good state points there
        (tests/test_solver_explicit.py: a node pushed into its star, then NaN elsewhere).
        """
        if self._last_good is None:
            return None, ""
        m = self.model
        x = self._last_good.numpy().astype(np.float64)[m.mesh.tets[:, :4]]  # corner tets
        J = np.linalg.det(x[:, 1:] - x[:, :1]) / 6.0 / m.tet_rest_volume_np
        e = int(np.argmin(J))
        step, time = self._last_good_at
        centre = x[e].mean(axis=0) * 1e3
        return e, (f"; at the last check that passed (step {step}, t = {time:.6g} s) the "
                   f"most compressed element was {e} (J = {J[e]:.4g}, centre "
                   f"({centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}) mm)")

    def _tet_volume_ratio(self, state: State, e: int) -> float:
        """J of element e: v / V of a linear tet, the least det F_eq over the quadrature
        points of a quadratic one."""
        m = self.model
        if m.qp_gradients_np is not None:
            x = state.positions()[m.mesh.tets[e]]
            return float(np.min(np.linalg.det(np.einsum("ai,qaj->qij", x,
                                                        m.qp_gradients_np[e]))))
        x = state.positions()[self.model.mesh.tets[e]]
        v = np.linalg.det((x[1:] - x[0]).T) / 6.0
        return float(v / self.model.tet_rest_volume_np[e])
