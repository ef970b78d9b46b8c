"""Explicit dynamics for the tetrahedral body: symplectic Euler with lumped mass.

One step (``SolverExplicit.step``) is a few kernel launches (kernels in
``warpfinger.kernels.fem``): the elastic forces, follower pressure on the cavity walls
and the integrator, plus a point-load launch when the model has load nodes; they are
recorded once per state pair and replayed. Elastic forces, edge-smoothed deviatoric
strain (``deviatoric = "edge"``, opt-in; ``warpfinger.fem.smoothing``): F_e into the edge
sums with the nodal volumes (pass A), P per edge (pass B), tet forces from the mean of
the edges' P (pass C). Element deviatoric strain: nodal volumes (pass A, nodal scheme
only), then ``tet_force_metric_kernel`` (deviatoric Yeoh + volumetric pressure from
per-tet rest constants M = Dm^-1 Dm^-T, V0 in ``tet_metric``, never forming F). Each step reads
``state_in`` and writes ``state_out`` (the Newton signature); callers swap them.

Precision: float32 throughout, with positions held as compensated sums
``particle_q + particle_q_lo`` so that slow motion is not lost below ulp(x) and element
edges are exact to float32 rounding of their own length. What float32 still costs: F is
rounded to about 1e-7, so the pressure carries noise of about K 1e-7 (0.2 Pa here) and
every node a random force of about K 1e-7 h^2 per step; with light damping this keeps
the high modes ringing at about 1e-8 m, 1e-4 m/s (measured). Irrelevant at kPa loads,
it is why :meth:`SolverExplicit.relax` does not rely on the max-norm residual alone.

Time step: symplectic Euler is stable for dt < 2 / omega_max. ``stable_dt`` estimates it
as ``cfl_safety * min_e dt_e`` from the *current* configuration, dt_e^-2 = (c_e / l_e)^2 +
W'' |dI1b/dF|^2 / (rho h_e^2) (smallest altitude l_e now and h_e at rest, dilatational wave
speed with the Yeoh tangent shear modulus at the current I1b, and the rank-one W'' part of
the tangent, ``kernels.fem.stable_dt_kernel``), so it follows the body as elements stretch
or flatten. Measured (Arnoldi iteration on force differences, tools/validate_timestep.py
and VALIDATION.md), 2 / omega_max is 0.89-0.98 times the estimate (with contact:
``limit_dt``) for the element option at rest and 1.17-1.31 for the nodal one; on the
pressurised finger the nodal ratio mostly grows (the nodal volume averages the thin,
stretched wall elements that set min l/c), to 2.2 at 10 kPa on the default mesh, and is
1.12 at the least of the paper's states (the coarse finger at its 19 kPa peak). The W''
term is zero at rest and small at low pressure; it takes over where walls balloon and
elements are compressed: ramping the default finger to 30 kPa, at 28.8 kPa (principal
stretch 8, J down to 0.06) 2 / omega_max was 0.53 times l_e / c_e alone, and that ramp
blew up at either safety (25 kPa at 0.75, 29 kPa at 0.5); with the term the ratio there is
1.008, and on the coarse finger at 19 kPa it rose from 0.82 (0.93 with contact) to 1.12.
Hence the default safety (``DEFAULT_CFL``): 0.75 for the nodal scheme, at most 0.744 of the
limit in every state measured, and 0.5 for the element one, at most 0.56 at rest (the
estimate alone, safety 1, would not be safe for the element option). ``advance`` refreshes it every
``dt_refresh_steps`` steps: in 100 steps at dt about 1e-5 s even a strain rate of 100 /s
changes an element's l_e / c_e by only about 10 %, inside the margin either default leaves.
A load applied at once deforms faster (19 kPa at once on the coarse finger: the estimate
falls 7 % in the first 10 steps and 2.9 times in 100), so where the estimate fell by more
than ``dt_drift`` (5 %) over an interval the next interval is halved, down to
``dt_refresh_min_steps`` (10), and doubled back once it holds; a solver's first
``advance`` starts at the shortest interval.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np
import warp as wp

from warpfinger.errors import WarpfingerError
from warpfinger.kernels import fem
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.smoothing import edge_domains


DEFAULT_CFL = {"nodal": 0.75, "element": 0.5}
"""``cfl_safety`` when the config gives none, by volumetric scheme: the measured
2 / omega_max is at least 1.008 (nodal, every state measured, 28.8 kPa included) and 0.89
(element, at rest) times the estimate, so these run at most at 0.744 and 0.56 of the limit
(module docstring)."""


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


@dataclass(frozen=True)
class RelaxResult:
    """Outcome of :meth:`SolverExplicit.relax`."""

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


_VOLUMETRIC = {"nodal": 1, "element": 0}
_DEVIATORIC = ("edge", "element")


def deviatoric_scheme(config) -> str:
    """The deviatoric scheme of ``config`` (``auto`` -> ``element``), checked."""
    value = getattr(config, "deviatoric", "auto")
    value = "element" if value == "auto" else value
    if value not in _DEVIATORIC:
        raise ValueError(f"deviatoric = {value!r}: must be 'edge', 'element' or 'auto'")
    return value


def tet_metric(model: Model) -> np.ndarray:
    """Rest constants of ``fem.tet_force_metric_kernel``, shape (tet_count, 8), float32.

    (M00, M11, M22, M01, M02, M12, V0, 1 / (6 V0)) with M = Dm^-1 Dm^-T [1/m^2] and V0 [m^3],
    computed in float64 from the float32-rounded rest positions (as ``build_model`` does).
    """
    x = model.rest_positions_np[model.mesh.tets]
    dm = np.swapaxes(x[:, 1:] - x[:, :1], 1, 2)
    inv = np.linalg.inv(dm)
    M = inv @ np.swapaxes(inv, 1, 2)
    v6 = np.linalg.det(dm)
    out = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], M[:, 0, 1], M[:, 0, 2], M[:, 1, 2],
                    v6 / 6.0, 1.0 / v6], axis=1)
    return out.astype(np.float32).reshape(-1, 8)


class SolverExplicit:
    """Explicit central-difference (symplectic Euler) solver with mass-proportional damping.

    Args:
        model: The model to integrate.
        config: A :class:`warpfinger.scene.SolverConfig` (``volumetric``, ``cfl_safety``,
            ``damping``); None for nodal / 0.5 / no damping.
        max_speed: Node speed [m/s] above which ``check`` reports a runaway; default the
            dilatational wave speed at rest, sqrt((K + 4/3 mu0) / rho), which no material
            point of a stable solution approaches.
        contact: A :class:`warpfinger.fem.contact.ContactPenalty` (its forces are added to
            every force pass, its frequency to ``stable_dt``), or None for no contact.
        substrate: A :class:`warpfinger.fem.substrate.SubstrateStrip` (the same way), or None.
        deviatoric: ``edge`` or ``element``, overriding the config's (default: its
            ``deviatoric``, ``auto`` meaning element; see ``warpfinger.fem.smoothing``).
    """

    dt_refresh_steps: int = 100
    """``advance`` re-estimates the stable time step at least this often (module docstring)."""
    dt_refresh_min_steps: int = 10
    """... and at most this often: where the estimate fell by more than ``dt_drift`` since
    the last refresh, the interval halves, down to this; otherwise it doubles back."""
    dt_drift: float = 0.05
    check_steps: int = 100
    """``advance`` runs :meth:`check` this often."""
    relax_cfl: float = 0.7
    """Fraction of min l_e / c_e used by :meth:`relax` (fictitious dynamics, no accuracy
    needed; measured 2 / omega_max >= 0.89 min l_e / c_e, so omega_max dt <= 1.6 < 2)."""

    def __init__(self, model: Model, config=None, *, max_speed: float | None = None,
                 contact=None, substrate=None, deviatoric: str | None = None):
        self.model = model
        self.contact = contact
        self.substrate = substrate
        volumetric = getattr(config, "volumetric", "nodal")
        if volumetric not in _VOLUMETRIC:
            raise ValueError(f"volumetric = {volumetric!r}: must be 'nodal' or 'element'")
        self.volumetric = volumetric
        self.deviatoric = deviatoric or deviatoric_scheme(config)
        if self.deviatoric not in _DEVIATORIC:
            raise ValueError(f"deviatoric = {self.deviatoric!r}: must be 'edge' or 'element'")
        safety = getattr(config, "cfl_safety", None)
        self.cfl_safety = float(safety) if safety is not None else DEFAULT_CFL[volumetric]
        self.damping = float(getattr(config, "damping", 0.0))
        c0 = math.sqrt((model.bulk + 4.0 / 3.0 * model.mu0) / model.density)
        self.max_speed = float(max_speed) if max_speed is not None else c0
        d = model.device
        self._dt_buf = wp.zeros(1, dtype=float, device=d)
        self._bad = wp.zeros(3, dtype=wp.int32, device=d)
        self._last_good: wp.array | None = None  # positions at the last check passed
        self._last_good_at = (0, 0.0)
        self._monitor = wp.zeros(6, dtype=float, device=d)
        self._scratch: State | None = None
        self._launch_cache: dict = {}
        self._metric = wp.array(tet_metric(model), dtype=fem.TetMetric, device=d)
        self._node_inv_rest_volume = wp.array(
            (1.0 / model.node_rest_volume.numpy().astype(np.float64)).astype(np.float32),
            dtype=float, device=d)
        self.domains = None
        if self.deviatoric == "edge":
            self.domains = edge_domains(model.mesh.tets, model.tet_rest_volume_np)
            dom = self.domains
            self._tet_edges = wp.array(dom.tet_edges.astype(np.int32), dtype=wp.int32, device=d)
            self._edge_weight = wp.array(dom.weight.astype(np.float32), dtype=float, device=d)
            self._edge_volume = wp.array(dom.volume.astype(np.float32), dtype=float, device=d)
            self._edge_F = wp.zeros(dom.edge_count, dtype=wp.mat33, device=d)
            self._edge_P = wp.zeros(dom.edge_count, dtype=wp.mat33, device=d)

    # --- forces and steps --------------------------------------------------------------

    def compute_forces(self, state: State, control: Control | None = None, *,
                       elastic: bool = True) -> wp.array:
        """state.particle_f = elastic + pressure + point-load forces at state.particle_q [N].

        Gravity and damping are not included (the integrator adds them). With
        ``control=None`` only the elastic forces are computed.
        """
        self._zero_scratch(state, elastic)
        self._force_launches(state, control, elastic, record=False)
        if self.contact is not None and elastic:
            self.contact.add_forces(state)
        if self.substrate is not None and elastic:
            self.substrate.add_forces(state)
        return state.particle_f

    def _zero_scratch(self, state: State, elastic: bool) -> None:
        state.particle_f.zero_()
        if elastic and self.volumetric == "nodal":
            state.node_volume.zero_()
        if elastic and self.domains is not None:
            self._edge_F.zero_()

    def _force_launches(self, state, control, elastic, record):
        """Launch (or, with ``record``, record and return) the force kernels."""
        m = self.model
        cmds = []

        def launch(kernel, dim, inputs, outputs):
            cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=m.device,
                            record_cmd=record)
            if record:
                cmds.append(cmd)

        if elastic and self.domains is not None:
            vol = _VOLUMETRIC[self.volumetric]
            launch(fem.tet_gradient_scatter_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                    self._tet_edges, self._edge_weight, vol],
                   [self._edge_F, state.node_volume])
            launch(fem.edge_stress_kernel, self.domains.edge_count,
                   [self._edge_F, m.c10, m.c20, m.c30], [self._edge_P])
            launch(fem.tet_force_smoothed_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                    m.tet_rest_volume, self._tet_edges, self._edge_P, state.node_volume,
                    self._node_inv_rest_volume, m.bulk, vol],
                   [state.particle_f])
        elif elastic:
            if self.volumetric == "nodal":
                launch(fem.tet_volume_scatter_kernel, m.tet_count,
                       [state.particle_q, state.particle_q_lo, m.tet_indices],
                       [state.node_volume])
            launch(fem.tet_force_metric_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, self._metric,
                    state.node_volume, self._node_inv_rest_volume, m.c10, m.c20, m.c30,
                    m.bulk, _VOLUMETRIC[self.volumetric]],
                   [state.particle_f])
        if control is not None:
            if m.pressure_face_count:
                launch(fem.pressure_force_kernel, m.pressure_face_count,
                       [state.particle_q, state.particle_q_lo, m.pressure_faces,
                        m.pressure_face_cavity, control.pressure], [state.particle_f])
            if m.load_node_count:
                launch(fem.point_load_kernel, m.load_node_count,
                       [m.load_nodes, m.load_weights, control.point_force], [state.particle_f])
        return cmds

    def _step_launches(self, state_in: State, state_out: State, control: Control):
        """Recorded launches of one step (replayed: a third of the Python launch cost).

        Cached per (state_in, state_out, control) and rebuilt when any array they bind
        (or the gravity, or the volumetric option) has been replaced; an entry holds
        references to its arrays, so no identity can be reused while it lives.
        """
        m = self.model
        arrays = (state_in.particle_q, state_in.particle_q_lo, state_in.particle_qd,
                  state_in.particle_f, state_in.node_volume, state_out.particle_q,
                  state_out.particle_q_lo, state_out.particle_qd, control.pressure,
                  control.point_force, control.target, m.fixed_mask, m.load_nodes,
                  m.load_weights, m.node_inv_mass, m.gravity, self.volumetric,
                  self.deviatoric)
        key = (id(state_in), id(state_out), id(control))
        entry = self._launch_cache.get(key)
        if entry is None or any(a is not b for a, b in zip(entry[0], arrays)):
            cmds = self._force_launches(state_in, control, True, record=True)
            integrate = wp.launch(
                fem.integrate_kernel, dim=m.node_count,
                inputs=[state_in.particle_q, state_in.particle_q_lo, state_in.particle_qd,
                        state_in.particle_f, m.node_inv_mass, m.fixed_mask, control.target,
                        m.gravity, 0.0, 0.0],
                outputs=[state_out.particle_q, state_out.particle_q_lo,
                         state_out.particle_qd], device=m.device, record_cmd=True)
            entry = (arrays, cmds, integrate)
            self._launch_cache.pop(key, None)
            self._launch_cache[key] = entry
            while len(self._launch_cache) > 8:
                self._launch_cache.pop(next(iter(self._launch_cache)))
        return entry[1], entry[2]

    def step(self, state_in: State, state_out: State, control: Control, dt: float,
             damping: float | None = None) -> None:
        """Advance one step of ``dt`` [s] from ``state_in`` into ``state_out``.

        Also leaves the forces at ``state_in`` in ``state_in.particle_f``.

        Args:
            damping: Mass-proportional damping rate alpha [1/s]; default the config's.
        """
        forces, integrate = self._step_launches(state_in, state_out, control)
        self._zero_scratch(state_in, True)
        for cmd in forces:
            cmd.launch()
        if self.contact is not None:
            self.contact.add_forces(state_in)
        if self.substrate is not None:
            self.substrate.add_forces(state_in)
        integrate.set_param_by_name("damping", self.damping if damping is None else damping)
        integrate.set_param_by_name("dt", dt)
        integrate.launch()

    # --- time step and checks ----------------------------------------------------------

    def stable_dt(self, state: State) -> float:
        """``cfl_safety * min_e l_e / c_e`` [s] in the current configuration.

        l_e: smallest altitude of tet e now; c_e = sqrt((K + 4/3 mu_eff) / rho) with the
        Yeoh tangent shear modulus mu_eff = 2 (C10 + 2 C20 a + 3 C30 a^2), a = I1b - 3.

        Raises:
            SimulationError: if no element has positive volume.
        """
        m = self.model
        self._dt_buf.fill_(np.inf)
        wp.launch(fem.stable_dt_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, m.tet_indices, m.tet_dm_inv, m.c10, m.c20, m.c30,
                          m.bulk, m.density],
                  outputs=[self._dt_buf], device=m.device)
        dt = float(self._dt_buf.numpy()[0])
        if not math.isfinite(dt):
            raise SimulationError("no element with positive volume: cannot estimate a time "
                                  "step", step=0, time=0.0)
        if self.contact is not None:
            dt = self.contact.limit_dt(state, dt)
        if self.substrate is not None:
            dt = self.substrate.limit_dt(state, dt)
        return self.cfl_safety * dt

    def check(self, state: State, step: int, time: float) -> None:
        """Raise :class:`SimulationError` on an inverted tet, a non-finite or runaway node.

        Args:
            state: The state to check.
            step, time: Where the run is, for the message [s].
        """
        m = self.model
        self._bad.assign(np.array([m.tet_count, m.node_count, m.node_count], dtype=np.int32))
        wp.launch(fem.check_nodes_kernel, dim=m.node_count,
                  inputs=[state.particle_q, state.particle_qd, self.max_speed],
                  outputs=[self._bad], device=m.device)
        wp.launch(fem.check_tets_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, m.tet_indices], outputs=[self._bad], device=m.device)
        bad_tet, bad_node, fast_node = (int(v) for v in self._bad.numpy())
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
        x = self._last_good.numpy().astype(np.float64)[m.mesh.tets]
        J = np.linalg.det(x[:, 1:] - x[:, :1]) / 6.0 / m.tet_rest_volume_np
        e = int(np.argmin(J))
        step, time = self._last_good_at
        centre = x[e].mean(axis=0) * 1e3
        return e, (f"; at the last check that passed (step {step}, t = {time:.6g} s) the "
                   f"most compressed element was {e} (J = {J[e]:.4g}, centre "
                   f"({centre[0]:.1f}, {centre[1]:.1f}, {centre[2]:.1f}) mm)")

    def _tet_volume_ratio(self, state: State, e: int) -> float:
        x = state.positions()[self.model.mesh.tets[e]]
        v = np.linalg.det((x[1:] - x[0]).T) / 6.0
        return float(v / self.model.tet_rest_volume_np[e])

    # --- energies ----------------------------------------------------------------------

    def energies(self, state: State) -> dict[str, float]:
        """Elastic, kinetic and gravitational potential energy [J] (float64 sums).

        ``elastic`` is the discrete energy whose negative gradient ``compute_forces``
        returns (with the nodal volumetric term for the nodal scheme, the edge domains'
        deviatoric energy for the edge scheme); ``gravity`` is
        -sum_a m_a g . x_a, zero at the origin.
        """
        m = self.model
        d = m.device
        e_tet = wp.zeros(m.tet_count, dtype=float, device=d)
        nodal = self.volumetric == "nodal"
        smoothed = self.domains is not None
        # Edge scheme: the per-tet kernel gives the element volume term only (C_i0 = 0).
        c = (0.0, 0.0, 0.0) if smoothed else (m.c10, m.c20, m.c30)
        wp.launch(fem.tet_energy_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                          m.tet_rest_volume, *c, m.bulk, _VOLUMETRIC[self.volumetric]],
                  outputs=[e_tet], device=d)
        elastic = float(np.sum(e_tet.numpy(), dtype=np.float64))
        if smoothed:
            edge_F = wp.zeros(self.domains.edge_count, dtype=wp.mat33, device=d)
            wp.launch(fem.tet_gradient_scatter_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, state.particle_q_lo, m.tet_indices,
                              m.tet_dm_inv, self._tet_edges, self._edge_weight, 0],
                      outputs=[edge_F, state.node_volume], device=d)
            e_edge = wp.zeros(self.domains.edge_count, dtype=float, device=d)
            wp.launch(fem.edge_energy_kernel, dim=self.domains.edge_count,
                      inputs=[edge_F, self._edge_volume, m.c10, m.c20, m.c30],
                      outputs=[e_edge], device=d)
            elastic += float(np.sum(e_edge.numpy(), dtype=np.float64))
        if nodal:
            vol = wp.zeros(m.node_count, dtype=float, device=d)
            wp.launch(fem.tet_volume_scatter_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, state.particle_q_lo, m.tet_indices],
                      outputs=[vol], device=d)
            e_node = wp.zeros(m.node_count, dtype=float, device=d)
            wp.launch(fem.node_volume_energy_kernel, dim=m.node_count,
                      inputs=[vol, m.node_rest_volume, m.bulk], outputs=[e_node], device=d)
            elastic += float(np.sum(e_node.numpy(), dtype=np.float64))
        e_kin = wp.zeros(m.node_count, dtype=float, device=d)
        wp.launch(fem.kinetic_energy_kernel, dim=m.node_count,
                  inputs=[state.particle_qd, m.node_mass], outputs=[e_kin], device=d)
        x = state.positions()
        g = np.array(m.gravity, dtype=np.float64)
        return {"elastic": elastic,
                "kinetic": float(np.sum(e_kin.numpy(), dtype=np.float64)),
                "gravity": float(-np.sum(m.node_mass_np * (x @ g)))}

    # --- drivers -----------------------------------------------------------------------

    def scratch_state(self) -> State:
        """A second state owned by the solver (for ``relax``)."""
        if self._scratch is None:
            self._scratch = self.model.state()
        return self._scratch

    def advance(self, state: State, other: State, control: Control, duration: float, *,
                time: float = 0.0, step: int = 0, on_step=None) -> tuple[State, State, float, int]:
        """Integrate for ``duration`` [s], refreshing dt and checking as documented.

        Args:
            state, other: The current state and a second one to swap with.
            on_step: Called as ``on_step(time, control)`` before every step (set loads).

        Returns:
            (state, other, time, step) after the last step; ``state`` holds the result.
        """
        end = time + duration
        dt = 0.0
        # The first call starts at the shortest interval (nothing known of the motion yet).
        since_dt = interval = getattr(self, "_refresh_interval", self.dt_refresh_min_steps)
        while time < end * (1.0 - 1e-12):
            if since_dt >= interval:
                new = self.stable_dt(state)
                if 0.0 < new < (1.0 - self.dt_drift) * dt:
                    interval = max(self.dt_refresh_min_steps, interval // 2)
                elif dt > 0.0:
                    interval = min(self.dt_refresh_steps, 2 * interval)
                dt, since_dt = new, 0
                self._refresh_interval = interval
            h = min(dt, end - time)
            if on_step is not None:
                on_step(time, control)
            self.step(state, other, control, h)
            state, other = other, state
            time, step, since_dt = time + h, step + 1, since_dt + 1
            if step % self.check_steps == 0:
                self.check(state, step, time)
        self.check(state, step, time)
        return state, other, time, step

    def relax(self, state: State, control: Control, tol: float = 1e-3,
              max_steps: int = 500_000, *, monitor_steps: int = 10,
              check_steps: int = 1000, on_window=None) -> RelaxResult:
        """Dynamic relaxation to static equilibrium under ``control``, in place on ``state``.

        Method: viscous dynamic relaxation with adaptive critical damping. The motion is
        integrated at ``relax_cfl`` times the altitude estimate min l_e / c_e (measured
        2 / omega_max is 0.89-1.17 times that estimate on the project's meshes, so
        omega_max dt <= 1.6 < 2) with mass-proportional damping alpha = 2 omega, omega
        the estimated lowest eigenfrequency of the motion that is left. Any Rayleigh
        quotient omega^2 = v.K v / v.M v is >= omega_1^2, and K v comes free from force
        differences, -K v = r(x + v) - r(x) (r = f + m g, exact for a linear problem), so
        omega is the smaller of two such quotients: of the displacement u since the
        start (good while the load shape dominates) and of the displacement d over the
        last window (a secant; late in the relaxation d is the slowest mode still
        moving, whose frequency it then measures). Damping the slowest mode critically
        makes it decay like exp(-omega_1 t); overdamping it (alpha = 2 omega_u alone, with
        a stiff axial and a soft bending part, as the hanging finger has) would make it
        creep at omega_1^2 / alpha instead.

        Convergence is checked at the end of each window, which lasts 1 / omega, from
        the second window on (when the damping has followed the secant of a full
        window): converged when the motion of the window-mean displacement since the
        previous window, |mean_k u - mean_(k-1) u|_M, is below tol * |x - x_start|_M
        (the displacement of this solve, at least 1e-7 of the body's size;
        |v|_M^2 = v . M v). A critically damped mode, e ~ (1 + omega t) exp(-omega t),
        shrinks by a factor (1 + 1 / (1 + omega t)) / e < 1/2 per window once
        omega t > 2, so what is left of it is smaller than the last window's motion:
        this bounds the remaining displacement of the slowest mode relative to the
        solution (measured on the beam: true error 0.5 tol). The residual max |r| over
        free components (relative to f_ref, the larger of the largest external nodal load
        and the largest initial out-of-balance force) is reported but does not stop the
        solve: a soft mode is far from equilibrium at a small residual. A solve whose
        start is already balanced to tol of the external load returns at once.

        Why a motion test, and why window means: float32 rounding of F (about 1e-7)
        puts a random force of about K 1e-7 h^2 on every node each step, which keeps the
        high modes ringing at about 1e-8 m (measured). For the g = 0.005 m/s^2
        verification beam that force is ten to a hundred times the nodal weight, so
        max |r| cannot fall to 1e-3 of the load, and the ringing is a visible part of
        its 1e-4 m deflection; the mean over a window's samples averages the ringing
        out while the deflection converges (measured: linear in g to 3e-4 over
        g = 0.0005 .. 0.05).

        Constrained components are first moved to ``control.target``.

        Args:
            state: Start state; holds the equilibrium on return (zero velocity).
            control: Loads and targets, held fixed.
            tol: Relative tolerance of both criteria.
            max_steps: Step budget.
            monitor_steps: Steps between monitor reductions (damping updates).
            check_steps: Steps between :meth:`check` calls.
            on_window: Called with a dict (steps, time, omega_u, omega_secant, residual,
                motion) at the end of every window, for progress or diagnostics.

        Returns:
            A :class:`RelaxResult`.
        """
        m = self.model
        d = m.device
        self._apply_targets(state, control)
        state.particle_qd.zero_()
        r0 = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        peaks = []
        for elastic in (False, True):  # external load alone, then the full residual
            self._residual(state, control, r0, elastic=elastic)
            peaks.append(float(np.max(np.linalg.norm(r0.numpy(), axis=1), initial=0.0)))
        f_ref = max(peaks)
        if peaks[1] <= tol * peaks[0] or f_ref == 0.0:
            # Already in equilibrium (e.g. a quasi-static frame whose load did not change).
            return RelaxResult(0, peaks[1] / f_ref if f_ref else 0.0, 0.0, True, f_ref, 0.0)
        x_start, lo_start = wp.clone(state.particle_q), wp.clone(state.particle_q_lo)
        # Motion is judged against the displacement of this solve, |x - x_start|_M, not
        # against x - X: after settling, or from one quasi-static frame to the next, x - X
        # is mostly what earlier solves did, and the test would pass before this one
        # moved. The floor, 1e-7 of the body's size, is the float32 resolution of a
        # position, below which a displacement is not resolved at all.
        size = float(np.ptp(m.rest_positions_np, axis=0).max())
        m_floor = float(m.node_mass_np.sum()) * (1e-7 * size) ** 2
        x_snap, lo_snap, r_snap = wp.clone(x_start), wp.clone(lo_start), wp.clone(r0)
        u_sum = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        u_mean = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        samples = 0
        cur, nxt = state, self.scratch_state()
        dt = self.relax_cfl / self.cfl_safety * self.stable_dt(cur)
        alpha, omega, omega_u, omega_secant, time = 0.0, 0.0, 0.0, math.inf, 0.0
        window_start, window_length, worst = 0.0, 0.0, 0.0
        residual, motion, converged, steps, judged = 1.0, math.inf, False, 0, 0
        mon = self._monitor
        for steps in range(1, max_steps + 1):
            self.step(cur, nxt, control, dt, damping=alpha)
            if steps % monitor_steps == 0:
                mon.zero_()
                wp.launch(fem.relax_monitor_kernel, dim=m.node_count,
                          inputs=[cur.particle_q, cur.particle_q_lo, m.rest_positions, x_start,
                                  lo_start, r0, x_snap, lo_snap, r_snap, cur.particle_f,
                                  m.node_mass, m.fixed_mask, m.gravity],
                          outputs=[mon, u_sum], device=d)
                samples += 1
                k_u, m_u, r_max, k_d, m_d, m_w = (float(v) for v in mon.numpy()[:6])
                residual = r_max / f_ref
                worst = max(worst, residual)
                if k_u > 0.0 and m_u > 0.0:
                    omega_u = math.sqrt(k_u / m_u)
                    omega = min(omega_u, omega_secant)
                    alpha = min(2.0 * omega, 2.0 / dt)
                if omega > 0.0 and time - window_start >= window_length:
                    mon.zero_()
                    wp.launch(fem.relax_window_kernel, dim=m.node_count,
                              inputs=[u_sum, 1.0 / samples, u_mean, m.node_mass],
                              outputs=[mon], device=d)
                    moved, samples = float(mon.numpy()[0]), 0
                    if window_length > 0.0:  # a full window: judge it
                        motion = math.sqrt(moved / max(m_u, m_floor))
                        if on_window is not None:
                            on_window({"steps": steps, "time": time, "omega_u": omega_u,
                                       "omega_secant": omega_secant, "residual": worst,
                                       "motion": motion})
                        judged += 1
                        # Only the motion test bounds the error that is left, and only once
                        # the damping has followed the slowest moving mode (the secant of
                        # a full window). A small residual is not enough: a soft mode (the
                        # finger's bending) is far from equilibrium at a force that is
                        # small beside the stiff walls' (measured: residual 1e-3 of the
                        # load with the tip still 35 % short of its equilibrium).
                        if motion < tol and judged >= 2:
                            converged = True
                            residual = worst
                            break  # cur: the state just measured
                        if k_d > 0.0 and m_d > 0.0:
                            omega_secant = math.sqrt(k_d / m_d)
                    window_start, window_length, worst = time, 1.0 / omega, 0.0
                    wp.copy(x_snap, cur.particle_q)
                    wp.copy(lo_snap, cur.particle_q_lo)
                    wp.launch(fem.residual_kernel, dim=m.node_count,
                              inputs=[cur.particle_f, m.node_mass, m.fixed_mask, m.gravity],
                              outputs=[r_snap], device=d)
            cur, nxt = nxt, cur
            time += dt
            if steps % check_steps == 0:
                self.check(cur, steps, time)
            if steps % self.dt_refresh_steps == 0:
                dt = self.relax_cfl / self.cfl_safety * self.stable_dt(cur)
        if cur is not state:
            state.assign(cur)
        state.particle_qd.zero_()
        self.check(state, steps, time)
        return RelaxResult(steps, residual, motion, converged, f_ref, omega)

    def _residual(self, state: State, control: Control, out: wp.array, *, elastic: bool):
        """out = forces + m g at ``state`` with constrained components zeroed [N]."""
        m = self.model
        self.compute_forces(state, control, elastic=elastic)
        wp.launch(fem.residual_kernel, dim=m.node_count,
                  inputs=[state.particle_f, m.node_mass, m.fixed_mask, m.gravity],
                  outputs=[out], device=m.device)

    def _apply_targets(self, state: State, control: Control) -> None:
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
