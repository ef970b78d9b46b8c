"""Explicit dynamics for the tetrahedral body: symplectic Euler with lumped mass.

One step (``SolverExplicit.step``) is the elastic force pass of
:class:`~warpfinger.fem.solvers.elastic.ElasticForces` (the fused element kernel, or the
three edge-smoothing passes), follower pressure on the cavity walls, a point-load launch
when the model has load nodes, the device force terms (contact, substrate) and the
integrator; the kernel launches are recorded once per state pair and replayed. Each step
reads ``state_in`` and writes ``state_out`` (the Newton signature); callers swap them.

Precision: float32 throughout, with positions held as compensated sums
``particle_q + particle_q_lo`` so that slow motion is not lost below ulp(x) and element
edges are exact to float32 rounding of their own length. F is still rounded to about
1e-7, so every node feels a random force of about K 1e-7 h^2 per step, which keeps the
high modes ringing at about 1e-8 m: why the relaxation (``relax.py``) judges window-mean
motion rather than the max-norm residual.

Time step: symplectic Euler is stable for dt < 2 / omega_max. ``stable_dt`` estimates it
as ``cfl_safety * min_e dt_e`` from the *current* configuration, dt_e^-2 = (c_e / l_e)^2 +
W'' |dI1b/dF|^2 / (rho h_e^2) (smallest altitude l_e now and h_e at rest, dilatational wave
speed with the Yeoh tangent shear modulus at the current I1b, and the rank-one W'' part of
the tangent, ``kernels.fem.stable_dt_kernel``), then lowered by each force term's
``limit_dt``; the stepping loop (``stepping.py``) follows it as elements stretch or
flatten. The default safety (``DEFAULT_CFL``) comes from the measured ratio of
2 / omega_max to the estimate (docs/method.md, "Time integration"; VALIDATION.md,
"Solvers: measurements behind the defaults").

Quadratic tets (``model.element.order == 2``, :class:`P2StepEstimate`): the element
eigenvalue bound dt_e = 2 / sqrt(lambda_max(K_e, M_e)), K_e an element bound of the
linearised stiffness at rest (small-strain deviatoric part with mu0 = 2 C10 under the
4-point rule, and a Cauchy-Schwarz element bound of the corner-averaged volumetric term,
:func:`p2_element_dt`) and M_e the element's HRZ masses, from a batched 30 x 30
eigenproblem on the host; max_e lambda_e bounds the assembled eigenvalue (Irons' element
eigenvalue theorem), so min_e dt_e is a lower bound of 2 / omega_max at rest (measured
2 / omega_max = 1.9-2.1 times it; VALIDATION.md has no P2 rows yet).
In a deformed state each dt_e follows the P1 estimate of its eight linear sub-tetrahedra
(``kernels.fem_p2.p2_step_rate_kernel``, calibrated to dt_e at rest). The bound is safe but
about half the limit, so ``stable_dt`` multiplies it by the measured ratio at rest,
g = (2 / omega_max) / min_e dt_e (:func:`rest_omega_max`: Lanczos on central differences
of the device forces, rounded down to 3 digits so that a last-bit difference in the force
sums cannot change a step), and P2 runs at ``cfl_safety`` of the limit at rest as P1 does;
deformed states keep g (the ratio measures the mesh's node valence against the element
bound, not the load).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.kernels import fem, fem_p2
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.solvers.base import SimulationError, Solver, device_terms
from warpfinger.fem.solvers.elastic import (_VOLUMETRIC, ElasticForces,  # noqa: F401
                                            deviatoric_scheme, tet_metric, volumetric_scheme)
from warpfinger.fem.solvers.relax import RelaxResult

__all__ = ["SolverExplicit", "SimulationError", "RelaxResult", "DEFAULT_CFL",
           "deviatoric_scheme", "tet_metric", "P2StepEstimate", "p2_element_dt"]

DEFAULT_CFL = {"nodal": 0.75, "element": 0.5}
"""``cfl_safety`` when the config gives none, by volumetric scheme: the measured
2 / omega_max is at least 1.008 (nodal) and 0.89 (element, at rest) times the estimate, so
these run at most at 0.744 and 0.56 of the limit (VALIDATION.md,
"Solvers: measurements behind the defaults")."""


class SolverExplicit(Solver):
    """Explicit central-difference (symplectic Euler) solver with mass-proportional damping.

    Args:
        model: The model to integrate.
        config: A :class:`warpfinger.scene.SolverConfig` (``volumetric``, ``cfl_safety``,
            ``damping``, ``deviatoric``); None for nodal / default safety / no damping.
        max_speed: Node speed [m/s] above which ``check`` reports a runaway (see
            :class:`~warpfinger.fem.solvers.base.Solver`).
        terms: Device force terms (``base.device_terms``): their forces join every force
            pass, their ``limit_dt`` lowers ``stable_dt``.
        contact, substrate: A :class:`~warpfinger.fem.contact.ContactPenalty` and a
            :class:`~warpfinger.fem.substrate.SubstrateStrip` (or None), added to ``terms``.
        deviatoric: ``edge`` or ``element``, overriding the config's (default: its
            ``deviatoric``, ``auto`` meaning element; see ``warpfinger.fem.smoothing``).
    """

    kind = "explicit"
    relax_cfl: float = 0.7
    """Fraction of min l_e / c_e used by :meth:`relax` (fictitious dynamics, no accuracy
    needed; measured 2 / omega_max >= 0.89 min l_e / c_e, so omega_max dt <= 1.6 < 2)."""
    relax_max_steps = 500_000

    def __init__(self, model: Model, config=None, *, max_speed: float | None = None,
                 terms=(), contact=None, substrate=None, deviatoric: str | None = None):
        super().__init__(model, max_speed=max_speed,
                         terms=device_terms(contact, substrate, terms))
        self.volumetric = volumetric_scheme(config)
        self.deviatoric = deviatoric or deviatoric_scheme(config)
        self.forces = ElasticForces(model, self.volumetric, self.deviatoric)
        safety = getattr(config, "cfl_safety", None)
        self.cfl_safety = float(safety) if safety is not None else DEFAULT_CFL[self.volumetric]
        self.damping = float(getattr(config, "damping", 0.0))
        self._monitor = wp.zeros(6, dtype=float, device=model.device)
        self._launch_cache: dict = {}
        self._p2_step = P2StepEstimate(model) if self.forces.quadratic else None
        self._gain: float | None = None

    @property
    def domains(self):
        """The edge smoothing domains (``deviatoric = "edge"``), or None."""
        return self.forces.domains

    def summary_fields(self) -> dict:
        return {"volumetric": self.volumetric, "deviatoric": self.deviatoric,
                "cfl_safety": self.cfl_safety}

    # --- forces and steps --------------------------------------------------------------

    def _force_launches(self, state, control, elastic, record):
        """The force kernels of one pass (recorded with ``record``)."""
        return self.forces.launches(state, control, elastic, record)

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
        self.forces.zero_scratch(state_in, True)
        for cmd in forces:
            cmd.launch()
        for term in self.terms:
            term.add_forces(state_in, control, state_in.particle_f)
        integrate.set_param_by_name("damping", self.damping if damping is None else damping)
        integrate.set_param_by_name("dt", dt)
        integrate.launch()

    def stable_dt(self, state: State) -> float:
        """``cfl_safety`` times min_e dt_e [s] in the current configuration, lowered by
        every force term's ``limit_dt`` (module docstring).

        Raises:
            SimulationError: if no element has positive volume.
        """
        dt = self.element_dt(state, self.model.bulk) * self.step_gain
        for term in self.terms:
            dt = term.limit_dt(state, dt)
        return self.cfl_safety * dt

    @property
    def step_gain(self) -> float:
        """g = (2 / omega_max) / min_e dt_e at rest for quadratic tets (module docstring),
        measured at the first call; 1 for linear tets, whose estimate is the limit."""
        if self._gain is None:
            self._gain = 1.0
            if self._p2_step is not None:
                bound = self.element_dt(self.model.state(), self.model.bulk)
                ratio = 2.0 / rest_omega_max(self.model, self) / bound
                self._gain = max(1.0, math.floor(1e3 * ratio) / 1e3)
        return self._gain

    def element_dt(self, state: State, bulk: float) -> float:
        """min_e dt_e [s] before any safety factor or term: ``kernels.fem.stable_dt_kernel``
        for linear tets, :class:`P2StepEstimate` for quadratic ones.

        Raises:
            SimulationError: if no element has positive volume.
        """
        if self._p2_step is None:
            return super().element_dt(state, bulk)
        return self._p2_step.dt(state, bulk)

    def refresh_dt(self, state: State) -> float:
        """The element estimate alone [s] (no force terms): what the stepping loop follows
        within a frame. The terms' bounds (the contact's Gershgorin bound queries the
        surface BVH, five times the cost of the element pass) are taken once a frame, at
        its start; the contact's margin (``dt_margin``) counts pairs about to touch."""
        return self.cfl_safety * self.element_dt(state, self.model.bulk) * self.step_gain

    # --- relaxation ------------------------------------------------------------------------

    def relax_probe(self, control: Control):
        return _ForceProbe(self, control)

    def _residual(self, state: State, control: Control, out: wp.array, *, elastic: bool):
        """out = forces + m g at ``state`` with constrained components zeroed [N]."""
        m = self.model
        self.compute_forces(state, control, elastic=elastic)
        wp.launch(fem.residual_kernel, dim=m.node_count,
                  inputs=[state.particle_f, m.node_mass, m.fixed_mask, m.gravity],
                  outputs=[out], device=m.device)


def rest_omega_max(model: Model, solver: SolverExplicit, tol: float = 1e-6,
                   positions: np.ndarray | None = None, control: Control | None = None) -> float:
    """omega_max [rad/s] of M^-1 K over the free nodes, K the stiffness of the solver's own
    forces at rest (or at ``positions`` under ``control``): Lanczos (``eigsh``, a fixed
    start vector, so the same number every run) on central differences of
    ``solver.compute_forces`` with probes of 1e-6 m (strain about 1e-3 on a 1 mm element:
    linear to 1e-6, and far above the float32 rounding of the compensated positions).
    Matches power iteration on the float64 reference Hessian to 1e-6
    (tests/test_p2_explicit.py)."""
    from scipy.sparse.linalg import LinearOperator, eigsh

    X = model.rest_positions_np if positions is None else np.asarray(positions, np.float64)
    free = (model.fixed_mask_np == 0)[:, None]
    s = 1.0 / np.sqrt(model.node_mass_np)[:, None]
    state = model.state()
    h = 1e-6

    def mv(v):
        u = s * (v.reshape(X.shape) * free)
        n = np.max(np.abs(u))
        if n == 0.0:
            return np.zeros(X.size)
        fs = []
        for sign in (1.0, -1.0):
            state.set_positions(X + sign * h * u / n)
            fs.append(solver.compute_forces(state, control).numpy().astype(np.float64))
        return (s * (-(fs[0] - fs[1]) / (2 * h) * n) * free).ravel()

    op = LinearOperator((X.size, X.size), matvec=mv, dtype=np.float64)
    start = (np.ones_like(X) * free).ravel()
    lam = eigsh(op, k=1, which="LA", tol=tol, ncv=40, v0=start)[0][0]
    return math.sqrt(lam)


def p2_element_dt(model: Model, bulk: float, chunk: int = 2048) -> np.ndarray:
    """dt_e = 2 / sqrt(lambda_max(K_e, M_e)) [s] of every quadratic element at rest, (E,).

    K_e bounds the element's share of the linearised stiffness at rest (zero stress, so no
    geometric part): the deviatoric part of small-strain isotropic elasticity with
    mu0 = 2 C10 under the 4-point rule, block (a, b) = sum_q w_eq [mu (G_a . G_b) I +
    mu G_b G_a^T - (2 mu / 3) G_a G_b^T] (G = ``model.qp_gradients_np``), plus the element
    bound of the corner-averaged volumetric term: with dv_ec = b_ec . du, b_ec =
    sum_q w_eq L_c(xi_q) G_eq, Cauchy-Schwarz over the elements of corner c,
    (sum_e dv_ec)^2 / V_c <= sum_e dv_ec^2 / V_ec (V_ec = V_e / 4, sum_e V_ec = V_c), gives
    sum_c (K / V_ec) b_ec b_ec^T per element, at most (and at uniform divergence equal to)
    the full 4-point bulk term K sum_q w_eq G_a G_b^T. M_e = diag of the element's HRZ
    masses (corners rho V_e / 36, edge nodes 4 rho V_e / 27, V_e the corner-tet volume);
    lambda_max is the largest eigenvalue of M_e^-1/2 K_e M_e^-1/2 (``np.linalg.eigvalsh``,
    batched in chunks). Summing, u^T K u <= sum_e lambda_e u^T M_e u (Irons), so
    min_e dt_e <= 2 / omega_max at rest.
    """
    G, W = model.qp_gradients_np, model.qp_weights_np
    mu = 2.0 * model.c10
    V = model.tet_rest_volume_np
    xi, _ = model.element.quadrature(model.element.quadrature_degree)
    bary = np.column_stack([1.0 - xi.sum(axis=1), xi])  # L_c(xi_q), (q, 4)
    share = np.array([1.0 / 36.0] * 4 + [4.0 / 27.0] * 6)
    out = np.empty(len(V))
    eye = np.eye(3)
    for s in range(0, len(V), chunk):
        g, w, v = G[s:s + chunk], W[s:s + chunk], V[s:s + chunk]
        gg = np.einsum("eqak,eqbk,eq->eab", g, g, w)
        K = mu * np.einsum("eab,ij->eaibj", gg, eye)
        K += mu * np.einsum("eqaj,eqbi,eq->eaibj", g, g, w)
        K -= (2.0 * mu / 3.0) * np.einsum("eqai,eqbj,eq->eaibj", g, g, w)
        b = np.einsum("eq,qc,eqai->ecai", w, bary, g)
        K += bulk * np.einsum("ecai,ecbj,e->eaibj", b, b, 4.0 / v)
        n = len(g)
        m = model.density * v[:, None] * share[None, :]  # (n, 10)
        r = np.repeat(1.0 / np.sqrt(m), 3, axis=1)  # (n, 30)
        A = K.reshape(n, 30, 30) * r[:, :, None] * r[:, None, :]
        out[s:s + chunk] = 2.0 / np.sqrt(np.linalg.eigvalsh(A)[:, -1])
    return out


class P2StepEstimate:
    """Stable-step estimate of quadratic tets: the element eigenvalue bound at rest
    (:func:`p2_element_dt`), carried to the current state by the sub-tet P1 estimate.

    dt_e(x) = sqrt(kappa_e / r_e(x)), r_e the largest P1 rate (c / l)^2 + W''|g|^2 / (rho h^2)
    over the element's eight linear sub-tets (``fem_p2.p2_step_rate_kernel``) and
    kappa_e = dt_e(rest)^2 r_e(rest), so that it is the eigenvalue bound at rest and scales
    as the P1 estimate when elements stretch, flatten or stiffen. One calibration (host
    eigenproblems, then one launch) per bulk modulus asked for.
    """

    def __init__(self, model: Model):
        from warpfinger.fem.elements.p2 import SUB_TETS

        self.model = model
        d = model.device
        X = model.rest_positions_np[model.mesh.tets[:, SUB_TETS]]  # (E, 8, 4, 3)
        dm = np.swapaxes(X[:, :, 1:] - X[:, :, :1], 2, 3)
        ok = np.linalg.det(dm) > 0
        inv = np.zeros_like(dm)
        inv[ok] = np.linalg.inv(dm[ok])
        self.sub_tets = wp.array(SUB_TETS.astype(np.int32), dtype=wp.int32, device=d)
        self.sub_dm_inv = wp.array(inv.reshape(-1, 3, 3).astype(np.float32), dtype=wp.mat33,
                                   device=d)
        self.rate2 = wp.zeros(model.tet_count, dtype=float, device=d)
        self.dt_min = wp.zeros(1, dtype=float, device=d)
        self._kappa: dict[float, wp.array] = {}

    def _launch(self, x: wp.array, kappa: wp.array, bulk: float) -> float:
        m = self.model
        self.dt_min.fill_(np.inf)
        wp.launch(fem_p2.p2_step_rate_kernel, dim=m.tet_count,
                  inputs=[x, m.tet_indices, self.sub_tets, self.sub_dm_inv, kappa, m.c10,
                          m.c20, m.c30, bulk, m.density],
                  outputs=[self.rate2, self.dt_min], device=m.device)
        return float(self.dt_min.numpy()[0])

    def kappa(self, bulk: float) -> wp.array:
        """kappa_e = dt_e(rest)^2 r_e(rest) [-] for ``bulk`` (computed once)."""
        bulk = float(bulk)
        if bulk not in self._kappa:
            m = self.model
            ones = wp.full(m.tet_count, 1.0, dtype=float, device=m.device)
            self._launch(m.rest_positions, ones, bulk)
            r = self.rate2.numpy().astype(np.float64)
            k = p2_element_dt(m, bulk) ** 2 * r
            self._kappa[bulk] = wp.array(k.astype(np.float32), dtype=float, device=m.device)
        return self._kappa[bulk]

    def dt(self, state: State, bulk: float) -> float:
        """min_e dt_e [s] at ``state``.

        Raises:
            SimulationError: if no element has positive volume.
        """
        dt = self._launch(state.particle_q, self.kappa(bulk), bulk)
        if not math.isfinite(dt):
            raise SimulationError("no element with positive volume: cannot estimate a time "
                                  "step", step=0, time=0.0)
        return dt


class _ForceProbe:
    """The relaxation's residual for the explicit solver: r = f + m g, free components.

    The forces at a step's input state are a by-product of the step, so a monitor reads
    them there (``samples_input``); the sums are one device reduction
    (``fem.relax_monitor_kernel``). The secant is instantaneous: the displacement d since
    the last window end against its change of residual, omega^2 = d . (r_snap - r) / d.M d.
    """

    samples_input = True

    def __init__(self, solver: SolverExplicit, control: Control):
        self.solver, self.control = solver, control

    def start(self, state: State, dt: float) -> tuple[float, float]:
        s, m = self.solver, self.solver.model
        d = m.device
        self.r0 = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        peaks = []
        for elastic in (False, True):  # external load alone, then the full residual
            s._residual(state, self.control, self.r0, elastic=elastic)
            peaks.append(float(np.max(np.linalg.norm(self.r0.numpy(), axis=1), initial=0.0)))
        self.x_start, self.lo_start = wp.clone(state.particle_q), wp.clone(state.particle_q_lo)
        self.x_snap, self.lo_snap = wp.clone(self.x_start), wp.clone(self.lo_start)
        self.r_snap = wp.clone(self.r0)
        self.u_sum = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        self.u_mean = wp.zeros(m.node_count, dtype=wp.vec3, device=d)
        self.samples, self.k_d, self.m_d = 0, 0.0, 0.0
        return peaks[0], peaks[1]

    def sample(self, state: State, dt: float) -> tuple[float, float, float]:
        m, mon = self.solver.model, self.solver._monitor
        mon.zero_()
        wp.launch(fem.relax_monitor_kernel, dim=m.node_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.rest_positions,
                          self.x_start, self.lo_start, self.r0, self.x_snap, self.lo_snap,
                          self.r_snap, state.particle_f, m.node_mass, m.fixed_mask,
                          m.gravity],
                  outputs=[mon, self.u_sum], device=m.device)
        self.samples += 1
        k_u, m_u, r_max, self.k_d, self.m_d, _ = (float(v) for v in mon.numpy()[:6])
        return k_u, m_u, r_max

    def window(self, state: State) -> tuple[float, float | None]:
        m, mon = self.solver.model, self.solver._monitor
        mon.zero_()
        wp.launch(fem.relax_window_kernel, dim=m.node_count,
                  inputs=[self.u_sum, 1.0 / self.samples, self.u_mean, m.node_mass],
                  outputs=[mon], device=m.device)
        moved, self.samples = float(mon.numpy()[0]), 0
        secant = (math.sqrt(self.k_d / self.m_d) if self.k_d > 0.0 and self.m_d > 0.0
                  else None)
        wp.copy(self.x_snap, state.particle_q)
        wp.copy(self.lo_snap, state.particle_q_lo)
        wp.launch(fem.residual_kernel, dim=m.node_count,
                  inputs=[state.particle_f, m.node_mass, m.fixed_mask, m.gravity],
                  outputs=[self.r_snap], device=m.device)
        return moved, secant
