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
fewest substeps that keep below ``stable_dt`` at the frame's start (the stepping loop does
not shorten them within a frame: the substep is not a stability limit).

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

Checks, forces and energies are those of the explicit solver (``base.Solver`` and
``elastic.ElasticForces``: the same discrete energy), so blow-ups are reported with the same
:class:`SimulationError` (step, time, element) and the clamp reaction is read from the same
forces. A force term reaches XPBD through its constraint set (:data:`CONSTRAINTS`); the
substrate strip has none, and is refused.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.kernels import xpbd as kx
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.solvers.base import (SimulationError, Solver, SolverTermError,
                                         device_terms, term_source)
from warpfinger.fem.solvers.elastic import (_VOLUMETRIC, ElasticForces, deviatoric_scheme,
                                            volumetric_scheme)
from warpfinger.fem.solvers.relax import RelaxResult

__all__ = ["SolverXPBD", "SimulationError", "RelaxResult", "greedy_colours"]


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


class _ContactConstraints:
    """XPBD's view of the contact term: inequality constraints with compliance 1 / k_s on
    the penalty model's pairs (same kappa, vertex areas, Verlet lists and exclusion), a
    Jacobi pass with mass splitting after each sweep (``kernels/xpbd.py``)."""

    def __init__(self, solver: "SolverXPBD", contact):
        self.solver, self.contact = solver, contact
        d, n = solver.model.device, solver.model.node_count
        self.lam = wp.zeros(contact.vertex_count, dtype=float, device=d)
        self.split = wp.zeros(n, dtype=float, device=d)
        self.dx = wp.zeros(n, dtype=wp.vec3, device=d)

    def begin(self, state: State) -> None:
        """Refresh the Verlet lists at ``state`` if needed; count the pairs per node."""
        c = self.contact
        c._gather(state)
        if float(c._move.numpy()[0]) > 0.5 * c.skin:
            c._build_lists()
        self.split.zero_()
        self.lam.zero_()
        wp.launch(kx.contact_count_kernel, dim=c.vertex_count,
                  inputs=[state.particle_q, c._nodes, c._tris, c._candidates, c._count,
                          c.thickness + 0.5 * c.skin],
                  outputs=[self.split], device=self.solver.model.device)

    def sweep(self, state: State) -> None:
        """``contact_passes`` Jacobi passes over the constraints, in place on ``state``."""
        c, s = self.contact, self.solver
        m = s.model
        for _ in range(s.contact_passes):
            wp.launch(kx.contact_project_kernel, dim=c.vertex_count,
                      inputs=[state.particle_q, c._nodes, c._tris, c._candidates, c._count,
                              c._k, c.thickness, m.node_inv_mass, m.fixed_mask, s._params,
                              self.split],
                      outputs=[self.lam, self.dx], device=m.device)
            wp.launch(kx.apply_correction_kernel, dim=m.node_count,
                      inputs=[state.particle_q, state.particle_q_lo], outputs=[self.dx],
                      device=m.device)


CONSTRAINTS = {"contact": _ContactConstraints}
"""Force terms XPBD can take, by term name, as the constraint sets that model them."""


class SolverXPBD(Solver):
    """XPBD solver (substeps with few Gauss-Seidel iterations) on the explicit solver's model.

    Args:
        model: The model to integrate.
        config: A :class:`warpfinger.scene.SolverConfig` (``volumetric``, ``xpbd_cfl``,
            ``damping``, ``xpbd_iterations``, ``xpbd_substeps``); None for nodal / 0.5 /
            no damping / 2 iterations / automatic substeps.
        max_speed: Node speed [m/s] above which ``check`` reports a runaway (see
            :class:`~warpfinger.fem.solvers.base.Solver`).
        terms: Device force terms; each must have a constraint set in :data:`CONSTRAINTS`
            (contact), else :class:`SolverTermError`.
        contact: A :class:`warpfinger.fem.contact.ContactPenalty`, or None (added to terms).

    Raises:
        SolverTermError: for a term XPBD has no constraints for (the substrate strip).
    """

    kind = "xpbd"
    follows_stable_dt = False  # the substep is an accuracy choice (module docstring)
    contact_passes: int = 8
    """Jacobi passes over the contact constraints after each elastic sweep: 8 bring the
    penalty force read at the XPBD state of two blocks pressed together to 1.15 times the
    load (VALIDATION.md, "Solvers: measurements behind the defaults")."""
    relax_cfl: float = 0.125
    """Fraction of the shear-wave limit used by :meth:`relax`: XPBD's fixed point is off the
    equilibrium by O(h^2), and 0.125 is the largest substep measured within 3 % of the
    explicit solver on the coarse finger at 4 and 10 kPa (VALIDATION.md,
    "Solvers: measurements behind the defaults")."""
    relax_max_steps = 200_000
    relax_secants: int = 3
    """:meth:`relax` damps with the smallest of this many last window secants
    (:class:`_MapProbe`)."""
    relax_extrapolate = True

    def __init__(self, model: Model, config=None, *, max_speed: float | None = None,
                 terms=(), contact=None):
        super().__init__(model, max_speed=max_speed, terms=device_terms(contact, None, terms))
        self.volumetric = volumetric_scheme(config)
        if deviatoric_scheme(config) != "element":
            raise ValueError("deviatoric = 'edge' is not available with XPBD (its constraints "
                             "are per element); use 'element' or 'auto'")
        self.cfl_safety = float(getattr(config, "xpbd_cfl", 0.5))
        self.damping = float(getattr(config, "damping", 0.0))
        self.iterations = int(getattr(config, "xpbd_iterations", None) or 2)
        self.substeps = getattr(config, "xpbd_substeps", None) or None
        if self.iterations < 1:
            raise ValueError(f"iterations = {self.iterations}: must be >= 1")
        # The explicit solver's force pass: clamp reaction, residuals, energies.
        self.forces = ElasticForces(model, self.volumetric, "element")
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
        self._launch_cache: dict = {}
        self._probes: tuple[State, State] | None = None  # relax's map-force states
        self.constraints = []
        for term in self.terms:
            make = CONSTRAINTS.get(getattr(term, "name", None))
            if make is None:
                label = getattr(term, "label", None) or type(term).__name__
                raise SolverTermError(
                    f"{label}: the xpbd solver has no constraints for this term (it models "
                    f"{', '.join(CONSTRAINTS)} only); use solver.kind = 'explicit'")
            self.constraints.append(make(self, term_source(term)))

    @property
    def colour_count(self) -> tuple[int, int]:
        """(tet colours, node colours) of the Gauss-Seidel sweeps."""
        nodes = int(self.stars.colour_ids.max()) + 1 if self.stars else 0
        return int(self.tet_colour_ids.max()) + 1, nodes

    def summary_fields(self) -> dict:
        return {"volumetric": self.volumetric, "xpbd_iterations": self.iterations,
                "xpbd_cfl": self.cfl_safety, "xpbd_substeps_per_frame": self.substeps or 0}

    def tangent_missing(self) -> str | None:
        """Always a reason: XPBD's equilibrium is its own fixed point, O(h^2) off the
        energy's, so Newton statics would solve another problem."""
        return "the xpbd solver (no tangent)"

    # --- one step ----------------------------------------------------------------------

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
        self.forces.zero_scratch(state_in, False)
        self.forces.launches(state_in, control, elastic=False)
        for constraints in self.constraints:
            constraints.begin(state_in)
        predict.launch()
        self._lam_dev.zero_()
        self._lam_vol.zero_()
        self._lam_node.zero_()
        for _ in range(self.iterations):
            for cmd in sweeps:
                cmd.launch()
            for constraints in self.constraints:
                constraints.sweep(state_out)
        velocity.launch()
        if self.volumetric == "nodal":
            state_out.node_volume.zero_()

    # --- substeps ----------------------------------------------------------------------

    def stable_dt(self, state: State) -> float:
        """``cfl_safety`` times the explicit estimate without K [s] (module docstring).

        Raises:
            SimulationError: if no element has positive volume.
        """
        return self.cfl_safety * self.element_dt(state, 0.0)

    def frame_substeps(self, state: State, duration: float) -> int:
        """Substeps for an output frame of ``duration`` [s]: the scene's ``xpbd_substeps``,
        or the fewest that keep the substep below :meth:`stable_dt`."""
        if self.substeps:
            return int(self.substeps)
        return max(1, math.ceil(duration / self.stable_dt(state)))

    # --- relaxation --------------------------------------------------------------------

    def relax_probe(self, control: Control):
        return _MapProbe(self, control)

    def _relax_probes(self) -> tuple[State, State]:
        """Two states for :meth:`_map_force`, made once."""
        if self._probes is None:
            self._probes = (self.model.state(), self.model.state())
        return self._probes

    def _map_force(self, state: State, control: Control, dt: float, free: np.ndarray,
                   mass: np.ndarray) -> np.ndarray:
        """Out-of-balance force of the XPBD map at ``state`` [N], shape (node_count, 3).

        r = M (Phi(x) - x) / h^2 over free components, Phi(x) one undamped substep of h from
        x at rest: zero exactly at XPBD's fixed point (where the relaxation ends), and for
        converged iterations r = M / h^2 (M / h^2 + K)^-1 f(x) (implicit Euler, linearised),
        which is the true force f for modes with omega h << 1 and filters the stiff volume
        modes, whose true force at the fixed point is the O(h^2) offset times the bulk
        stiffness. With velocity, a substep is v' = v + h r / m, so the relaxation's
        Rayleigh quotients and critical damping apply to r.
        """
        probe_in, probe_out = self._relax_probes()
        probe_in.assign(state)
        probe_in.particle_qd.zero_()
        self.step(probe_in, probe_out, control, dt, damping=0.0)
        moved = probe_out.positions() - state.positions()
        return np.where(free, mass * moved / (dt * dt), 0.0)


class _MapProbe:
    """The relaxation's residual for XPBD: the map force (:meth:`SolverXPBD._map_force`,
    one extra substep per monitor), measured on a step's output, on the host.

    Why not the energy's force: at XPBD's fixed point the true force of the stiff volume
    terms stays at about the load, and Rayleigh quotients of it see the volume modes, not
    the bending that is still settling (VALIDATION.md, "Solvers: measurements behind the
    defaults"). The secant is taken between window means of u and r (the means average
    out the ringing of the partly converged sweeps), and the driver damps with the
    smallest of the last ``relax_secants`` of them and extrapolates the motion
    (``relax_extrapolate``).
    """

    samples_input = False

    def __init__(self, solver: SolverXPBD, control: Control):
        self.solver, self.control = solver, control
        m = solver.model
        self.free = (m.fixed_mask_np[:, None] & np.array([1, 2, 4])) == 0
        self.mass = m.node_mass_np[:, None]

    def _r(self, state: State, dt: float) -> np.ndarray:
        return self.solver._map_force(state, self.control, dt, self.free, self.mass)

    def start(self, state: State, dt: float) -> tuple[float, float]:
        s, m = self.solver, self.solver.model
        g = np.asarray(m.gravity, dtype=np.float64)
        r_ext = np.where(self.free, s.compute_forces(state, self.control, elastic=False)
                         .numpy() + self.mass * g, 0.0)
        self.r0 = self._r(state, dt)
        self.x_start = state.positions()
        self.u_sum, self.u_mean = np.zeros_like(self.x_start), np.zeros_like(self.x_start)
        self.r_sum, self.r_mean = np.zeros_like(self.x_start), self.r0.copy()
        self.samples = 0
        return tuple(float(np.max(np.linalg.norm(r, axis=1), initial=0.0))
                     for r in (r_ext, self.r0))

    def sample(self, state: State, dt: float) -> tuple[float, float, float]:
        x = state.positions()
        r = self._r(state, dt)
        u = np.where(self.free, x - self.x_start, 0.0)
        self.u_sum += u
        self.r_sum += r
        self.samples += 1
        k_u, m_u = float(np.sum(u * (self.r0 - r))), float(np.sum(self.mass * u * u))
        return k_u, m_u, float(np.max(np.linalg.norm(r, axis=1)))

    def window(self, state: State) -> tuple[float, float | None]:
        mean, mean_r = self.u_sum / self.samples, self.r_sum / self.samples
        d, d_r = mean - self.u_mean, self.r_mean - mean_r
        moved = float(np.sum(self.mass * d * d))
        self.u_mean, self.r_mean, self.samples = mean, mean_r, 0
        self.u_sum, self.r_sum = np.zeros_like(self.u_sum), np.zeros_like(self.r_sum)
        k_d = float(np.sum(d * d_r))
        return moved, (math.sqrt(k_d / moved) if k_d > 0.0 and moved > 0.0 else None)
