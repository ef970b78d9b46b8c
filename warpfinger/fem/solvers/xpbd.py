"""XPBD for the tetrahedral body: the explicit solver's model as compliant constraints.

One step (``SolverXPBD.step``) of length h: the external forces at ``state_in`` (follower
pressure, point load; ``warpfinger.kernels.fem``) and gravity go into the prediction
x~ = x + h v~ (with the explicit solver's implicit mass-proportional damping), then
``iterations`` Gauss-Seidel sweeps over the constraints (``warpfinger.kernels.xpbd``): the
deviatoric Yeoh constraint of every tet and the volume term (one constraint per node on its
star volume, the explicit solver's locking-free nodal scheme, or per tet for
``volumetric = "element"``), with compliances from the same C10 and K; clamped axes have
zero inverse mass. Then v = (x - x_start) / h. With the iterations converged this is
implicit Euler on the explicit solver's energy (Macklin et al. 2016); "small steps"
(Macklin, Storey, Lu, Terdiman, Chentanez, Jeschke, Mueller, "Small steps in physics
simulation", SCA 2019) takes many substeps with few iterations instead of the reverse,
which for the same work converges faster and damps less.

Parallel sweeps: constraints are grouped in colours (greedy, in index order, on the host)
in which none share a node (tets) or a neighbour (nodal volumes, distance-2 colouring), so
each colour is one launch with in-place updates that never collide, on the CPU and on a
GPU alike, with the same result on both up to float rounding.

Substep (``stable_dt``, ``frame_substeps``): the deviatoric constraint's gradient vanishes
at rest (kernels/xpbd.py), so within the iteration it is an explicit force: the substep
must resolve the shear waves. ``stable_dt`` is ``cfl_safety`` times the explicit estimate
without the bulk modulus (c_e = sqrt(4/3 mu_eff / rho), plus the same W'' term of the
Yeoh tangent; the volume term is implicit and sets no limit), so at rest the step is
sqrt((K + 4/3 mu) / (4/3 mu)) larger than the explicit solver's at the same safety: 6.2
for Ecoflex at nu = 0.49. Here
``cfl_safety`` is the scene's ``xpbd_cfl`` (default 0.5), not the explicit solver's
``cfl_safety``: for XPBD it trades accuracy, not stability.
``frame_substeps`` takes the scene's ``xpbd_substeps`` per frame when given, else the
fewest substeps that keep below ``stable_dt``.

Accuracy: XPBD's converged fixed point is not quite implicit Euler: the sweeps move every
node by h^2 f_j / m per constraint along gradients taken at different iterates, a term
Macklin et al. (2016) neglect, so even the static solution is off the equilibrium of the
same energy by O(h^2) (measured order 2.0 on a stretched cube, and independent of the
iteration count once converged; tests/test_solver_xpbd.py). Iterations beyond the first
few do not help; smaller substeps do. Hence "small steps", and ``relax_cfl``.

Contact: the penalty model of :class:`~warpfinger.fem.contact.ContactPenalty` as inequality
constraints with compliance 1 / k_s (same kappa, same vertex areas, same Verlet lists and
exclusion; ``kernels/xpbd.py``), a Jacobi pass with mass splitting after each sweep. Being
implicit it sets no limit on the substep (the explicit solver's does).

Checks, forces and energies are the explicit solver's (the same discrete energy), so
blow-ups are reported with the same :class:`SimulationError` (step, time, element) and the
clamp reaction is read from the same forces.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.kernels import fem
from warpfinger.kernels import xpbd as kx
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.solvers.explicit import (RelaxResult, SimulationError, SolverExplicit,
                                        deviatoric_scheme)

__all__ = ["SolverXPBD", "SimulationError", "RelaxResult", "greedy_colours"]

_VOLUMETRIC = {"nodal": 1, "element": 0}


def greedy_colours(groups) -> np.ndarray:
    """Colour each group of node ids so that no two groups of one colour share a node.

    Greedy in index order (deterministic): group g gets the lowest colour not yet used by
    a group touching any of its nodes.

    Args:
        groups: Sequence of integer arrays (the nodes each constraint reads and writes).

    Returns:
        Colour of each group, shape (len(groups),), int32.
    """
    used: dict[int, int] = {}
    out = np.empty(len(groups), dtype=np.int32)
    for g, nodes in enumerate(groups):
        mask = 0
        for n in nodes:
            mask |= used.get(n, 0)
        c = (~mask & (mask + 1)).bit_length() - 1
        bit = 1 << c
        for n in nodes:
            used[n] = used.get(n, 0) | bit
        out[g] = c
    return out


def _colour_lists(colours: np.ndarray, device) -> list[wp.array]:
    """Index arrays of the colours, in colour order; on the CPU one array of all of them.

    Warp runs a CPU launch's threads one after another in index order, so a single
    launch over the colour-sorted list is the same Gauss-Seidel sweep, bit for bit, as
    one launch per colour (no two members of a colour touch the same node), for a
    tenth of the launch cost.
    """
    lists = [np.flatnonzero(colours == c).astype(np.int32)
             for c in range(int(colours.max(initial=-1)) + 1)]
    if wp.get_device(device).is_cpu and lists:
        lists = [np.concatenate(lists)]
    return [wp.array(a, dtype=wp.int32, device=device) for a in lists]


class _Stars:
    """Host-built CSR of each node's star (tets) and neighbours (for the nodal constraint).

    Attributes (device arrays):
        star_start (node_count + 1,), star_tet (S,): the tets around each node;
        star_slot (S, 4): slot in the neighbour list of local vertex k of that tet;
        nbr_start (node_count + 1,), nbr_node (N,): neighbours of each node, itself included.
        colours: list of node-index arrays, one per distance-2 colour.
    """

    def __init__(self, tets: np.ndarray, node_count: int, device):
        tets = np.asarray(tets, dtype=np.int64)
        t = len(tets)
        a = np.repeat(tets, 4, axis=1).ravel()          # (T*16,) row node
        b = np.tile(tets, (1, 4)).ravel()                # column node
        key = np.unique(a * node_count + b)
        rows = key // node_count
        self.nbr_node_np = (key % node_count).astype(np.int32)
        nbr_start = np.zeros(node_count + 1, dtype=np.int64)
        np.add.at(nbr_start, rows + 1, 1)
        nbr_start = np.cumsum(nbr_start)
        owner = tets.ravel()                             # star entry per (tet, local vertex)
        tet_id = np.repeat(np.arange(t), 4)
        order = np.argsort(owner, kind="stable")
        owner, tet_id = owner[order], tet_id[order]
        star_start = np.zeros(node_count + 1, dtype=np.int64)
        np.add.at(star_start, owner + 1, 1)
        star_start = np.cumsum(star_start)
        star_slot = np.searchsorted(key, owner[:, None] * node_count + tets[tet_id])
        self.star_start = wp.array(star_start.astype(np.int32), dtype=wp.int32, device=device)
        self.star_tet = wp.array(tet_id.astype(np.int32), dtype=wp.int32, device=device)
        self.star_slot = wp.array(star_slot.astype(np.int32), dtype=wp.int32, device=device)
        self.nbr_start = wp.array(nbr_start.astype(np.int32), dtype=wp.int32, device=device)
        self.nbr_node = wp.array(self.nbr_node_np, dtype=wp.int32, device=device)
        self.G = wp.zeros(len(key), dtype=wp.vec3, device=device)
        groups = [self.nbr_node_np[nbr_start[n]:nbr_start[n + 1]] for n in range(node_count)]
        self.colour_ids = greedy_colours(groups)
        self.colours = _colour_lists(self.colour_ids, device)


class SolverXPBD:
    """XPBD solver (substeps with few Gauss-Seidel iterations) on the explicit solver's model.

    Args:
        model: The model to integrate.
        config: A :class:`warpfinger.scene.SolverConfig` (``volumetric``, ``xpbd_cfl``,
            ``damping``, ``xpbd_iterations``, ``xpbd_substeps``); None for nodal / 0.5 /
            no damping / 2 iterations / automatic substeps.
        max_speed: Node speed [m/s] above which ``check`` reports a runaway (see
            :class:`SolverExplicit`).
        contact: A :class:`warpfinger.fem.contact.ContactPenalty`, or None.
    """

    check_steps: int = 100
    """``advance`` runs :meth:`check` this often."""
    contact_passes: int = 8
    """Jacobi passes over the contact constraints after each elastic sweep. Two blocks
    pressed together (tests/test_solver_xpbd.py): the penalty force read at the XPBD state
    is 15 times the load with 1 pass (the skin under-resolved), 1.15 with 8, 0.82 with
    8 iterations x 8 passes (converged: the O(h^2) offset, 6e-8 m, on a 0.3 um closure)."""
    relax_cfl: float = 0.125
    """Fraction of the shear-wave limit used by :meth:`relax`. XPBD's fixed point is off the
    equilibrium by O(h^2) (measured order 2.0 on a stretched cube, tests/test_solver_xpbd.py);
    on the cantilever at 2 iterations the tip is 2.0 % soft at 0.5 and 0.25 % at 0.25, on
    the coarse finger at 4 kPa 10.3 % at 0.5, 1.75 % at 0.25 and 0.29 % at 0.125, and at
    10 kPa, with the walls in contact, 71 % at 0.5, 8.4 % at 0.25 and 2.2 % at 0.125
    (VALIDATION.md): 0.125 is the largest of these within 3 % of the explicit solver at
    both pressures. At 19 kPa, applied at once from the settled state, the relaxation
    inverted an element of the coarse finger at 0.25 and at 0.125 alike while its substep
    was fixed at the start state's (VALIDATION.md, "XPBD solver: finger at 19 kPa with
    contact"); it now follows the body (:meth:`relax`). The 19 kPa comparison is made at
    the end of a long hold, the static state along the dynamic load path (VALIDATION.md,
    "XPBD solver: finger at the end of a pressure hold against the explicit solver")."""
    relax_secants: int = 3
    """:meth:`relax` damps with the smallest of this many last window secants (see there)."""

    def __init__(self, model: Model, config=None, *, max_speed: float | None = None,
                 contact=None):
        self.model = model
        self.contact = contact
        self.volumetric = getattr(config, "volumetric", "nodal")
        if self.volumetric not in _VOLUMETRIC:
            raise ValueError(f"volumetric = {self.volumetric!r}: must be 'nodal' or 'element'")
        if deviatoric_scheme(config) != "element":
            raise ValueError("deviatoric = 'edge' is not available with XPBD (its constraints "
                             "are per element); use 'element' or 'auto'")
        self.cfl_safety = float(getattr(config, "xpbd_cfl", 0.5))
        self.damping = float(getattr(config, "damping", 0.0))
        self.iterations = int(getattr(config, "xpbd_iterations", None) or 2)
        self.substeps = getattr(config, "xpbd_substeps", None) or None
        if self.iterations < 1:
            raise ValueError(f"iterations = {self.iterations}: must be >= 1")
        # The explicit solver supplies forces (clamp reaction, residuals), energies, checks.
        self.forces = SolverExplicit(model, config, max_speed=max_speed, contact=contact,
                                     deviatoric="element")
        self.max_speed = self.forces.max_speed
        d = model.device
        tets = model.mesh.tets
        self.tet_colour_ids = greedy_colours(np.asarray(tets, dtype=np.int64))
        self.tet_colours = _colour_lists(self.tet_colour_ids, d)
        self.stars = _Stars(tets, model.node_count, d) if self.volumetric == "nodal" else None
        self._params = wp.zeros(3, dtype=float, device=d)
        self._lam_dev = wp.zeros(model.tet_count, dtype=float, device=d)
        self._lam_vol = wp.zeros(model.tet_count if self.volumetric == "element" else 1,
                                 dtype=float, device=d)
        self._lam_node = wp.zeros(model.node_count, dtype=float, device=d)
        self._dt_buf = wp.zeros(1, dtype=float, device=d)
        self._launch_cache: dict = {}
        self._probes: tuple[State, State] | None = None  # relax's map-force states
        if contact is not None:
            self._lam_contact = wp.zeros(contact.vertex_count, dtype=float, device=d)
            self._split = wp.zeros(model.node_count, dtype=float, device=d)
            self._dx = wp.zeros(model.node_count, dtype=wp.vec3, device=d)

    @property
    def colour_count(self) -> tuple[int, int]:
        """(tet colours, node colours) of the Gauss-Seidel sweeps."""
        nodes = int(self.stars.colour_ids.max()) + 1 if self.stars else 0
        return int(self.tet_colour_ids.max()) + 1, nodes

    # --- one step ----------------------------------------------------------------------

    def compute_forces(self, state: State, control: Control | None = None, *,
                       elastic: bool = True) -> wp.array:
        """The explicit solver's forces at ``state`` [N] (see
        :meth:`SolverExplicit.compute_forces`): the gradient of the same energy."""
        return self.forces.compute_forces(state, control, elastic=elastic)

    def _iteration_launches(self, state_out: State) -> list:
        m = self.model
        x, lo = state_out.particle_q, state_out.particle_q_lo
        cmds = []
        for colour in self.tet_colours:
            cmds.append(wp.launch(
                kx.tet_project_kernel, dim=colour.shape[0],
                inputs=[colour, x, lo, m.tet_indices, m.tet_dm_inv, m.tet_rest_volume,
                        m.node_inv_mass, m.fixed_mask, m.c10, m.c20, m.c30, m.bulk,
                        _VOLUMETRIC[self.volumetric], self._params],
                outputs=[self._lam_dev, self._lam_vol], device=m.device, record_cmd=True))
        if self.stars is not None:
            s = self.stars
            for colour in s.colours:
                cmds.append(wp.launch(
                    kx.node_volume_project_kernel, dim=colour.shape[0],
                    inputs=[colour, x, lo, m.tet_indices, s.star_start, s.star_tet,
                            s.star_slot, s.nbr_start, s.nbr_node, m.node_rest_volume,
                            m.node_inv_mass, m.fixed_mask, m.bulk, self._params],
                    outputs=[s.G, self._lam_node], device=m.device, record_cmd=True))
        return cmds

    def _step_launches(self, state_in: State, state_out: State, control: Control):
        """Recorded launches of one step, cached per (state_in, state_out, control) and
        rebuilt when an array they bind has been replaced (as in SolverExplicit)."""
        m = self.model
        arrays = (state_in.particle_q, state_in.particle_q_lo, state_in.particle_qd,
                  state_in.particle_f, state_out.particle_q, state_out.particle_q_lo,
                  state_out.particle_qd, control.target, m.fixed_mask, m.node_inv_mass,
                  m.gravity)
        key = (id(state_in), id(state_out), id(control))
        entry = self._launch_cache.get(key)
        if entry is None or any(a is not b for a, b in zip(entry[0], arrays)):
            predict = wp.launch(
                kx.predict_kernel, dim=m.node_count,
                inputs=[state_in.particle_q, state_in.particle_q_lo, state_in.particle_qd,
                        state_in.particle_f, m.node_inv_mass, m.fixed_mask, control.target,
                        m.gravity, self._params],
                outputs=[state_out.particle_q, state_out.particle_q_lo], device=m.device,
                record_cmd=True)
            velocity = wp.launch(
                kx.velocity_kernel, dim=m.node_count,
                inputs=[state_in.particle_q, state_in.particle_q_lo, state_out.particle_q,
                        state_out.particle_q_lo, m.fixed_mask, self._params],
                outputs=[state_out.particle_qd], device=m.device, record_cmd=True)
            entry = (arrays, predict, self._iteration_launches(state_out), velocity)
            self._launch_cache.pop(key, None)
            self._launch_cache[key] = entry
            while len(self._launch_cache) > 8:
                self._launch_cache.pop(next(iter(self._launch_cache)))
        return entry[1:]

    def step(self, state_in: State, state_out: State, control: Control, dt: float,
             damping: float | None = None) -> None:
        """Advance one substep of ``dt`` [s] from ``state_in`` into ``state_out``.

        Leaves the external forces at ``state_in`` (pressure, point load) in
        ``state_in.particle_f``.

        Args:
            damping: Mass-proportional damping rate alpha [1/s]; default the config's.
        """
        predict, sweeps, velocity = self._step_launches(state_in, state_out, control)
        alpha = self.damping if damping is None else float(damping)
        self._params.assign(np.array([dt, 1.0 / (dt * dt), alpha], dtype=np.float32))
        self.forces.compute_forces(state_in, control, elastic=False)
        if self.contact is not None:
            self._contact_begin(state_in)
        predict.launch()
        self._lam_dev.zero_()
        self._lam_vol.zero_()
        self._lam_node.zero_()
        for _ in range(self.iterations):
            for cmd in sweeps:
                cmd.launch()
            if self.contact is not None:
                for _ in range(self.contact_passes):
                    self._contact_sweep(state_out)
        velocity.launch()
        if self.volumetric == "nodal":
            state_out.node_volume.zero_()

    def _contact_begin(self, state: State) -> None:
        """Refresh the Verlet lists at ``state`` if needed; count the pairs per node."""
        c = self.contact
        c._gather(state)
        if float(c._move.numpy()[0]) > 0.5 * c.skin:
            c._build_lists()
        self._split.zero_()
        self._lam_contact.zero_()
        wp.launch(kx.contact_count_kernel, dim=c.vertex_count,
                  inputs=[state.particle_q, c._nodes, c._tris, c._candidates, c._count,
                          c.thickness + 0.5 * c.skin],
                  outputs=[self._split], device=self.model.device)

    def _contact_sweep(self, state: State) -> None:
        """One Jacobi pass over the contact constraints, applied in place to ``state``."""
        c, m = self.contact, self.model
        wp.launch(kx.contact_project_kernel, dim=c.vertex_count,
                  inputs=[state.particle_q, c._nodes, c._tris, c._candidates, c._count, c._k,
                          c.thickness, m.node_inv_mass, m.fixed_mask, self._params,
                          self._split],
                  outputs=[self._lam_contact, self._dx], device=m.device)
        wp.launch(kx.apply_correction_kernel, dim=m.node_count,
                  inputs=[state.particle_q, state.particle_q_lo], outputs=[self._dx],
                  device=m.device)

    # --- substeps and checks -----------------------------------------------------------

    def stable_dt(self, state: State) -> float:
        """``cfl_safety`` times the explicit estimate without K [s] (module docstring).

        Raises:
            SimulationError: if no element has positive volume.
        """
        m = self.model
        self._dt_buf.fill_(np.inf)
        wp.launch(fem.stable_dt_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, m.tet_indices, m.tet_dm_inv, m.c10, m.c20, m.c30,
                          0.0, m.density],
                  outputs=[self._dt_buf], device=m.device)
        dt = float(self._dt_buf.numpy()[0])
        if not math.isfinite(dt):
            raise SimulationError("no element with positive volume: cannot estimate a time "
                                  "step", step=0, time=0.0)
        return self.cfl_safety * dt

    def frame_substeps(self, state: State, duration: float) -> int:
        """Substeps for an output frame of ``duration`` [s]: the scene's ``xpbd_substeps``,
        or the fewest that keep the substep below :meth:`stable_dt`."""
        if self.substeps:
            return int(self.substeps)
        return max(1, math.ceil(duration / self.stable_dt(state)))

    def check(self, state: State, step: int, time: float) -> None:
        """Raise :class:`SimulationError` on an inverted tet, a non-finite or runaway node
        (the explicit solver's checks and messages)."""
        self.forces.check(state, step, time)

    def energies(self, state: State) -> dict[str, float]:
        """Elastic, kinetic and gravitational energy [J] (:meth:`SolverExplicit.energies`)."""
        return self.forces.energies(state)

    def scratch_state(self) -> State:
        return self.forces.scratch_state()

    # --- drivers -----------------------------------------------------------------------

    def advance(self, state: State, other: State, control: Control, duration: float, *,
                time: float = 0.0, step: int = 0, on_step=None,
                substeps: int | None = None) -> tuple[State, State, float, int]:
        """Integrate for ``duration`` [s] in equal substeps, checking every ``check_steps``.

        Args:
            state, other: The current state and a second one to swap with.
            on_step: Called as ``on_step(time, control)`` before every substep.
            substeps: Substep count; default :meth:`frame_substeps`.

        Returns:
            (state, other, time, step) after the last substep; ``state`` holds the result.
        """
        n = substeps or self.frame_substeps(state, duration)
        h = duration / n
        for _ in range(n):
            if on_step is not None:
                on_step(time, control)
            self.step(state, other, control, h)
            state, other = other, state
            time, step = time + h, step + 1
            if step % self.check_steps == 0:
                self.check(state, step, time)
        self.check(state, step, time)
        return state, other, time, step

    def _relax_probes(self) -> tuple[State, State]:
        """Two scratch states for :meth:`_map_force`, made once."""
        if self._probes is None:
            self._probes = (self.scratch_state(), self.scratch_state())
        return self._probes

    def _map_force(self, state: State, probe_in: State, probe_out: State, control: Control,
                   dt: float, free: np.ndarray, mass: np.ndarray) -> np.ndarray:
        """Out-of-balance force of the XPBD map at ``state`` [N], shape (node_count, 3).

        r = M (Phi(x) - x) / h^2 over free components, Phi(x) one undamped substep of h from
        x at rest: zero exactly at XPBD's fixed point (where the relaxation ends), and for
        converged iterations r = M / h^2 (M / h^2 + K)^-1 f(x) (implicit Euler, linearised),
        which is the true force f for modes with omega h << 1 and filters the stiff volume
        modes, whose true force at the fixed point is the O(h^2) offset times the bulk
        stiffness (measured: max |f| stays at 0.95 of the load on the coarse finger while
        the bending settles). With velocity, a substep is v' = v + h r / m, so the
        explicit relaxation's Rayleigh quotients and critical damping apply to r.
        """
        probe_in.assign(state)
        probe_in.particle_qd.zero_()
        self.step(probe_in, probe_out, control, dt, damping=0.0)
        moved = probe_out.positions() - state.positions()
        return np.where(free, mass * moved / (dt * dt), 0.0)

    def relax(self, state: State, control: Control, tol: float = 1e-3,
              max_steps: int = 200_000, *, monitor_steps: int = 10,
              check_steps: int = 1000, on_window=None) -> RelaxResult:
        """Quasi-static solve: damped XPBD substeps until the motion stops, in place.

        The explicit solver's dynamic relaxation (:meth:`SolverExplicit.relax`) with XPBD
        substeps of ``relax_cfl`` times the shear-wave limit as the integrator (the fixed
        point's O(h^2) offset, not stability, sets it; refreshed every
        ``dt_refresh_steps`` of the explicit solver, as there, so that it follows walls
        that balloon), and three changes that its stopping test needs with this
        integrator:

        - The force is the XPBD map's, r = M (Phi(x) - x) / h^2 (:meth:`_map_force`, one
          extra substep per monitor), not the energy's: at XPBD's fixed point the true
          force of the stiff volume terms stays at about the load (the O(h^2) offset
          times the bulk stiffness), and Rayleigh quotients of it measured omega = 100-270
          rad/s on the coarse finger whose bending mode is at 13-16 rad/s. Damping at
          2 omega then overdamped the bending (it crept at omega_1^2 / alpha) and the
          windows of 1 / omega were too short to see it: the test passed with the tip
          10-16 % short (VALIDATION.md).
        - The secant is taken between window means of u and r (the window's samples
          average out the ringing of the partly converged sweeps, a few per cent of the
          load in r), and omega is the smallest of the last ``relax_secants`` of them
          (at 0.5 of the shear limit single secants alternated between 13 and 1,100 rad/s).
        - Converged when the remaining motion, extrapolated from the ratio q of the last
          two window motions, motion * max(1, q / (1 - q)) (a geometric series; at most the
          last motion for a critically damped mode, q < 1/2), is below ``tol`` of this
          solve's displacement, from the second window on; q >= 1 never converges. This
          holds the test off while a mode creeps, whatever omega is.

        What it converges to is the XPBD fixed point, O(h^2) off the equilibrium of the
        energy (coarse finger at 4 kPa, tools/validate_xpbd.py).

        Returns:
            A :class:`RelaxResult`; ``residual`` is max |r| of the XPBD map over the last
            window, relative to ``reference_force``.
        """
        m = self.model
        ex = self.forces
        ex._apply_targets(state, control)
        state.particle_qd.zero_()
        free = (m.fixed_mask_np[:, None] & np.array([1, 2, 4])) == 0
        mass = m.node_mass_np[:, None]
        g = np.asarray(m.gravity, dtype=np.float64)

        dt = self.relax_cfl / self.cfl_safety * self.stable_dt(state)
        probe_in, probe_out = self._relax_probes()

        def residual(s):
            return self._map_force(s, probe_in, probe_out, control, dt, free, mass)

        r_ext = np.where(free, ex.compute_forces(state, control, elastic=False).numpy()
                         + mass * g, 0.0)
        r0 = residual(state)
        peaks = [float(np.max(np.linalg.norm(r, axis=1), initial=0.0)) for r in (r_ext, r0)]
        f_ref = max(peaks)
        if peaks[1] <= tol * peaks[0] or f_ref == 0.0:
            return RelaxResult(0, peaks[1] / f_ref if f_ref else 0.0, 0.0, True, f_ref, 0.0)
        x_start = state.positions()
        size = float(np.ptp(m.rest_positions_np, axis=0).max())
        m_floor = float(m.node_mass_np.sum()) * (1e-7 * size) ** 2
        u_sum, u_mean, samples = np.zeros_like(x_start), np.zeros_like(x_start), 0
        r_sum, r_mean = np.zeros_like(x_start), r0.copy()
        secants: list[float] = []
        motion_prev = math.inf
        cur, nxt = state, self.scratch_state()
        alpha, omega, omega_u, omega_sec, time = 0.0, 0.0, 0.0, math.inf, 0.0
        window_start, window_length, worst = 0.0, 0.0, 0.0
        residual_now, motion, converged, steps, judged, m_u = 1.0, math.inf, False, 0, 0, 0.0
        for steps in range(1, max_steps + 1):
            self.step(cur, nxt, control, dt, damping=alpha)
            cur, nxt = nxt, cur
            time += dt
            if steps % monitor_steps == 0:
                x = cur.positions()
                r = residual(cur)
                u = np.where(free, x - x_start, 0.0)
                u_sum += u
                r_sum += r
                samples += 1
                k_u, m_u = float(np.sum(u * (r0 - r))), float(np.sum(mass * u * u))
                residual_now = float(np.max(np.linalg.norm(r, axis=1))) / f_ref
                worst = max(worst, residual_now)
                if k_u > 0.0 and m_u > 0.0:
                    omega_u = math.sqrt(k_u / m_u)
                    omega = min(omega_u, omega_sec)
                    alpha = min(2.0 * omega, 2.0 / dt)
                if omega > 0.0 and time - window_start >= window_length:
                    mean, mean_r = u_sum / samples, r_sum / samples
                    d, d_r = mean - u_mean, r_mean - mean_r
                    moved = float(np.sum(mass * d * d))
                    u_mean, r_mean, samples = mean, mean_r, 0
                    u_sum, r_sum = np.zeros_like(u_sum), np.zeros_like(r_sum)
                    if window_length > 0.0:
                        motion = math.sqrt(moved / max(m_u, m_floor))
                        judged += 1
                        if on_window is not None:
                            on_window({"steps": steps, "time": time, "omega_u": omega_u,
                                       "omega_secant": omega_sec, "residual": worst,
                                       "motion": motion})
                        ratio = motion / motion_prev
                        left = motion * max(1.0, ratio / (1.0 - ratio)) if ratio < 1.0 else math.inf
                        if left < tol and judged >= 2:
                            converged, residual_now = True, worst
                            break
                        motion_prev = motion
                        k_d = float(np.sum(d * d_r))
                        if k_d > 0.0 and moved > 0.0:
                            secants = (secants + [math.sqrt(k_d / moved)])[-self.relax_secants:]
                            omega_sec = min(secants)
                    window_start, window_length, worst = time, 1.0 / omega, 0.0
            if steps % check_steps == 0:
                self.check(cur, steps, time)
            if steps % self.forces.dt_refresh_steps == 0:
                # The substep follows the body as the explicit relaxation's does: walls that
                # balloon under a load applied at once shorten it (the W'' term), and a
                # substep fixed at the start state inverted elements at 19 kPa.
                dt = self.relax_cfl / self.cfl_safety * self.stable_dt(cur)
        if cur is not state:
            state.assign(cur)
        state.particle_qd.zero_()
        self.check(state, steps, time)
        return RelaxResult(steps, residual_now, motion, converged, f_ref, omega)
