"""Newton-Raphson static equilibrium of the explicit solver's discrete model.

``SolverStatic.solve(state, control)`` finds x with r(x) = f_int(x) + f_p(x) + f_load + M g
(+ contact) = 0 on the free components, the same equations whose solution
``SolverExplicit.relax`` approaches by damped dynamics. It works on the host in float64:

- the potential, residual and tangent are sums over a list of energy terms
  (``warpfinger.fem.terms``, docs/terms.md: deviatoric Yeoh, the volumetric scheme,
  follower pressure, contact; gravity and the point load fold into one constant force),
  whose forces are ``warpfinger.fem.reference_numpy``'s (the formulas of the Warp kernels,
  cross-checked in tests/test_performance.py), so Newton can drive the residual far below
  the float32 noise of the device step;
- the tangent K = -dr/dx is the sum of the terms' analytic Hessians (the elastic blocks
  from ``warpfinger.kernels.hessian`` in float64), scattered into CSR by
  ``warpfinger.fem.assembly`` through a map built once. The nodal volumetric term
  E_vol = sum_a V_a U(v_a / V_a), v_a = sum_{e ni a} v_e / 4, adds two parts: the
  per-element geometric part p_e d^2 v_e / dx^2 with p_e = (1/4) sum_{a in e} U'(J_a), and
  B^T diag(K / V_a) B with B = dv / dx (rows: nodes), which couples every node to its
  second ring and is returned apart (``tangent_parts``). Follower pressure contributes
  the exact load stiffness of -p a / 6 per face node (a non-symmetric matrix on an open
  surface, symmetric on a closed cavity). With the edge-smoothed deviatoric strain
  (``warpfinger.fem.smoothing``) the deviatoric part is G^T C G instead, G the constant
  map from positions to the edge domains' F_k and C block diagonal with V_k dP/dF(F_k)
  (9 x 9 per edge); it couples the nodes around each edge, so the factorisation fills
  more (BENCHMARKS.md). Contact adds the Gauss-Newton part k_s g g^T of each active
  vertex-triangle pair (g = dd/dx, the curvature of the distance dropped), which keeps
  the matrix positive semi-definite. ``complex_step_tangent_parts`` assembles the same
  matrix by complex-step differentiation of the element, face and edge forces,
  K_e[:, j] = -Im f_e(x_e + i h e_j) / h with h = 1e-30 (exact to float64 rounding for a
  function analytic in x; Squire & Trapp 1998, SIAM Review 40:110), the independent check
  of the analytic Hessians (tests/test_terms.py);
- the linear systems are solved on the free components by a sparse direct solver
  (``warpfinger.fem.solvers.linear``: MKL PARDISO or SuperLU, the scene's
  ``[solver] linear``), whose ordering and symbolic analysis are kept while the pattern
  holds.

Globalisation. Each Newton step backtracks until the total potential decreases enough
(Armijo; the system is conservative, follower pressure on a closed cavity having the
potential -p V), after a contact step limit: no surface vertex may move through its
nearest triangle in one step (a penalty acts only inside the contact thickness, and a
full step could carry a wall through its neighbour). The loads follow a path: from the
``previous`` loads (a quasi-static frame's predecessor) linearly to the new ones, with a
Newton homotopy r(x) - (1 - lambda) r0 = 0 (r0 what is out of balance at the start, under
the previous loads) on top, so that lambda = 0 is solved by the start; without
``previous`` (the settle from the rest shape) only the homotopy is followed. Increments
halve when Newton fails (line search exhausted, an element would invert, no descent
direction, or no convergence in ``max_iterations``) and double after a quick success.
Where they fall below ``min_increment`` (at a limit point of the path, where a chamber
wall snaps through, or where the set of touching pairs keeps changing within a step) the
solve turns to pseudo-transient continuation under the full load from the last
equilibrium reached (``_pseudo_transient``: Newton steps on Pi + (mu / 2) |x - x_k|_M^2,
mu driven to zero as the residual falls), which descends to a stable equilibrium past the
limit point, as the real finger's walls snap dynamically; :class:`NewtonFailure` is
raised, with the last iterate in place, only if that does not converge either.

Convergence: max over free components of |r| below ``tol`` times the reference force
(the larger of the largest external nodal load and the largest initial out-of-balance
force, as ``relax`` uses), checked on the true residual (lambda = 1).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from warpfinger.fem.assembly import Assembler, block_indices
from warpfinger.fem.contact import linear_tet_volumes
from warpfinger.fem.model import Model, State, Control
from warpfinger.fem.reference_numpy import ReferenceModel, pressure_forces
from warpfinger.fem.terms import Clamp, Loads, model_terms
from warpfinger.fem.terms.contact import closest_weights  # noqa: F401 (re-exported)
from warpfinger.fem.solvers.explicit import SimulationError, deviatoric_scheme
from warpfinger.fem.solvers.linear import SingularSystem, make_linear_solver, single_threaded_blas

_H = 1.0e-30
"""Complex step [m]: far below any length, so Im f(x + i h) / h is f'(x) to rounding."""


def pressure_mass_scheme(config) -> str:
    """The corner volume's pressure mass of ``config``: ``auto`` is ``lumped`` for the
    explicit solver (whose settle and quasi-static frames then solve its own discrete
    model) and ``consistent`` for the others."""
    value = getattr(config, "pressure_mass", "auto")
    if value != "auto":
        return value
    return "lumped" if getattr(config, "kind", "implicit") == "explicit" else "consistent"


class NewtonFailure(SimulationError):
    """The load path could not be followed (a limit point, e.g. a chamber snapping to a
    ballooned shape); ``state`` holds the last equilibrium reached on the way."""


@dataclass
class StaticResult:
    """Outcome of :meth:`SolverStatic.solve`."""

    iterations: int
    """Newton iterations (linear solves) taken, over all homotopy increments."""
    residual: float
    """Final max |r| over free components / ``reference_force`` [-]."""
    converged: bool
    """Whether the residual reached ``tol`` (or its float64 rounding floor, see ``solve``)."""
    reference_force: float
    """Reference force [N] (see the module docstring)."""
    increments: int
    """Homotopy increments taken (1 when the full step converged at once)."""
    wall_s: dict
    """Seconds spent in assembly, factorisation/solve and residuals."""


def _cross(a, b):
    """a x b over the last axis; complex-safe (np.cross is, but this avoids its checks)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _dev_pk1(ref: ReferenceModel, F):
    """(P_dev, J) of ``F`` (..., 3, 3): ``reference_numpy.yeoh_dev_pk1``'s formula with
    J > 0 assumed, complex-safe."""
    f0, f1, f2 = F[..., :, 0], F[..., :, 1], F[..., :, 2]
    cof = np.stack([_cross(f1, f2), _cross(f2, f0), _cross(f0, f1)], axis=-1)
    J = np.einsum("...i,...i->...", f0, cof[..., :, 0])
    Jm = J ** (-2.0 / 3.0)
    I1 = np.einsum("...ij,...ij->...", F, F)
    a = Jm * I1 - 3.0
    dW = ref.c10 + a * (2.0 * ref.c20 + 3.0 * ref.c30 * a)
    return (2.0 * Jm * dW)[..., None, None] * (F - (I1 / (3.0 * J))[..., None, None] * cof), J


def _element_force(ref: ReferenceModel, xt, p_vol, deviatoric=True):
    """Element forces (E, 4, 3) at element positions ``xt`` (E, 4, 3), complex-safe.

    Deviatoric Yeoh of the element's own F (``deviatoric=False``: none, the edge scheme's
    is assembled apart) plus -p dv_e/dx with ``p_vol`` (E,) held (nodal scheme), or with
    p = K (J - 1) live (``p_vol=None``, element scheme).
    """
    edges = xt[:, 1:] - xt[:, :1]
    Ds = np.swapaxes(edges, 1, 2)
    F = Ds @ ref.dm_inv
    P, J = _dev_pk1(ref, F)
    if not deviatoric:
        P = np.zeros_like(P)
    H = (-ref.rest_volume)[:, None, None] * (P @ np.swapaxes(ref.dm_inv, 1, 2))
    e1, e2, e3 = edges[:, 0], edges[:, 1], edges[:, 2]
    grad_v = np.stack([_cross(e2, e3), _cross(e3, e1), _cross(e1, e2)], axis=1) / 6.0
    if p_vol is None:
        p_vol = ref.bulk * (J - 1.0)
    f123 = np.swapaxes(H, 1, 2) - p_vol[:, None, None] * grad_v
    return np.concatenate([-f123.sum(axis=1, keepdims=True), f123], axis=1)


def _face_force(xf, p_face):
    """Pressure forces (F, 3, 3) on face nodes: -p a / 6 each, a = (x1 - x0) x (x2 - x0)."""
    a = _cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0])
    f = (-p_face / 6.0)[:, None] * a
    return np.repeat(f[:, None, :], 3, axis=1)


def _complex_jacobian(fn, xe):
    """-d fn / d xe by complex step: xe (E, k, 3) real -> (E, 3k, 3k), rows = force comps."""
    E, k, _ = xe.shape
    out = np.empty((E, 3 * k, 3 * k))
    xc = xe.astype(np.complex128)
    for j in range(3 * k):
        node, comp = divmod(j, 3)
        xc[:, node, comp] += 1j * _H
        out[:, :, j] = -fn(xc).reshape(E, 3 * k).imag / _H
        xc[:, node, comp] -= 1j * _H
    return out


_block_indices = block_indices


class SolverStatic:
    """Newton-Raphson static solves on a :class:`~warpfinger.fem.model.Model`.

    Args:
        model: The model (its device arrays are read once, to host float64).
        config: A :class:`warpfinger.scene.SolverConfig` (``volumetric``), or None.
        contact: A :class:`warpfinger.fem.contact.ContactPenalty`, or None.
        substrate: Refused: the substrate strip has no tangent here.
    """

    max_iterations: int = 30
    """Newton iterations per homotopy increment before the increment is halved."""
    min_increment: float = 1.0 / 32.0
    """Smallest homotopy increment before the solve turns to pseudo-transient continuation
    (:meth:`_pseudo_transient`). Near a limit point every halving costs up to
    ``max_iterations`` failed iterations, and smaller increments do not get past it."""
    pseudo_transient_iterations: int = 400
    """Iterations of the pseudo-transient continuation before the solve gives up."""
    pseudo_transient_shift: float = 1.0e4
    """Initial mu [1/s^2] of the continuation: a pseudo-time step of 10 ms, about the
    period of the default finger's first bending mode over 25."""


    def __init__(self, model: Model, config=None, *, contact=None, substrate=None):
        if substrate is not None:
            raise ValueError("the Newton static solver does not model bend-sensor substrates "
                             "(substrate.enabled = true); use the explicit solver's relax")
        self.model = model
        self.contact = contact
        self.volumetric = getattr(config, "volumetric", "nodal")
        self.deviatoric = deviatoric_scheme(config)
        self.ref = ReferenceModel.from_model(model, self.volumetric, self.deviatoric)
        ref = self.ref
        n = ref.node_count
        self.mass = model.node_mass_np.astype(np.float64)
        self.family = model.element
        self.clamp = Clamp(ref.fixed)
        """Held components (``ref.fixed``, by reference) and their elimination."""
        self.free = self.clamp.free
        self.terms = model_terms(model, ref, self.family, contact=contact,
                                 pressure_mass=pressure_mass_scheme(config))
        """Energy terms of the potential (``warpfinger.fem.terms``): the nonlinear ones make
        ``energy``, ``residual`` and ``tangent_parts``, the linear ones (gravity, point
        load) the constant force of ``_loads``."""
        self._assembler = Assembler(n)
        self._contact_term = next((t for t in self.terms if t.name == "contact"), None)
        self._G = None  # edge scheme: F_k = G x, built at the first tangent
        self._indices = None  # sparsity patterns, built at the first tangent (2.3 kB / tet)
        vol = next((t for t in self.terms if hasattr(t, "node_stiffness")), None)
        self._node_stiffness = (vol.node_stiffness if vol is not None     # d^2 E / d v_a^2
                                else ref.bulk / ref.node_rest_volume)
        self._coupling_inverse = None
        self._sub_rest_volume = None  # quadratic elements: rest volumes of the sub-tets
        """C of the augmented system where the volume coupling is B^T C^-1 B with C not
        diagonal (the consistent pressure mass); None: C = diag(V_a / K)."""
        self._shape = (3 * n, 3 * n)
        self.continuations = 0
        """Solves that passed a limit point by pseudo-transient continuation."""
        self.linear = make_linear_solver(getattr(config, "linear", "auto"))
        """Sparse direct solver of the Newton systems (its ``name`` goes in the records)."""
        self._nodes = None  # node of each unknown of the Newton system (_unknown_nodes)

    # --- residual and tangent ----------------------------------------------------------

    def _loads(self, control: Control):
        """(cavity pressures [Pa], the linear terms' constant nodal force [N]) of ``control``."""
        pressure = control.pressure.numpy().astype(np.float64)
        loads = Loads(pressure=pressure,
                      point_force=control.point_force.numpy().astype(np.float64)[0])
        f = np.zeros((self.ref.node_count, 3))
        for term in self.terms:
            if term.linear:
                f += term.load_force(loads)
        return pressure, f

    def _nonlinear(self):
        return [t for t in self.terms if not t.linear]

    @staticmethod
    def _at(pressure) -> Loads:
        return Loads(pressure=np.asarray(pressure, dtype=np.float64), point_force=np.zeros(3))

    def energy(self, x: np.ndarray, pressure, f_const) -> float:
        """Total potential Pi(x) [J] whose negative gradient is ``residual`` (closed cavities).

        Pi = sum_e V_e W_dev(F_e) (edge scheme: sum_k V_k W_dev(F_k)) + volumetric
        + (p / 6) sum_faces x0 . (x1 x x2) - sum_a f_a . x_a (+ contact), the pressure term
        being -p times the cavity volume (faces wound into the cavity): the sum of the
        nonlinear terms' energies less the constant force's work on the free components.
        """
        loads = self._at(pressure)
        total = sum(term.energy(x, loads) for term in self._nonlinear())
        free = ~self.ref.fixed
        return float(total - np.sum((f_const * x)[free]))

    def residual(self, x: np.ndarray, pressure, f_const) -> np.ndarray:
        """r(x) [N], (node_count, 3): all forces with gravity, constrained components 0."""
        loads = self._at(pressure)
        r = f_const.copy()
        for term in self._nonlinear():
            r -= term.gradient(x, loads)
        return self.clamp.zero(r)

    def tangent(self, x: np.ndarray, pressure) -> sp.csr_matrix:
        """K = -dr/dx (3n x 3n), exact but for the contact curvature (module docstring)."""
        K, B = self.tangent_parts(x, pressure)
        if B is not None:
            if self._coupling_inverse is not None:
                raise ValueError("tangent: with the consistent pressure mass the volume "
                                 "coupling B^T (K M^-1) B is dense; use tangent_parts")
            K = K + (B.T @ sp.diags(self._node_stiffness) @ B)
        return K.tocsr()

    def _patterns(self):
        """COO indices of the element, face and B = dv/dx blocks (built once)."""
        if self._indices is None:
            ref = self.ref
            rows, cols = _block_indices(ref.tets)
            faces = _block_indices(ref.faces) if len(ref.faces) else (None, None)
            # B: row a, the columns of the nodes b of every element e containing a.
            a_idx = np.repeat(ref.tets, 4, axis=1)                 # (E, 16): a of (a, b)
            b_idx = np.tile(ref.tets, (1, 4))                      # (E, 16): b
            b_rows = np.repeat(a_idx, 3, axis=1).ravel()
            b_cols = (3 * b_idx[:, :, None] + np.arange(3)).reshape(len(ref.tets), -1).ravel()
            self._indices = (rows, cols, *faces, b_rows, b_cols)
        return self._indices

    def tangent_parts(self, x: np.ndarray, pressure):
        """(K_local, B): K = K_local + B^T diag(K / V_a) B, B = dv/dx (None: element scheme).

        K_local couples the nodes of one element (or face, or contact pair; with the edge
        scheme, the nodes around one edge) only; the second-ring coupling of the nodal
        volume stays factored, for the augmented solve. The sum of the terms' analytic
        Hessians (``warpfinger.fem.terms``, ``warpfinger.fem.assembly``); the pressure
        term's blocks are there at zero pressure too, so the pattern stays one.
        """
        loads = self._at(pressure)
        parts = [term.hessian(x, loads) for term in self._nonlinear()]
        K, low_rank = self._assembler.assemble(parts)
        if low_rank is not None and sp.issparse(low_rank[1]):
            self._coupling_inverse = low_rank[1]
        return K, (None if low_rank is None else low_rank[0])

    def complex_step_tangent_parts(self, x: np.ndarray, pressure):
        """``tangent_parts`` by complex-step differentiation of the element, face and edge
        forces (module docstring): the independent check of the analytic Hessians."""
        ref = self.ref
        rows, cols, face_rows, face_cols, b_rows, b_cols = self._patterns()
        xt = x[ref.tets]
        if ref.nodal:
            e1, e2, e3 = (xt[:, i] - xt[:, 0] for i in (1, 2, 3))
            gv = np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1) / 6.0
            gv = np.concatenate([-gv.sum(axis=1, keepdims=True), gv], axis=1)   # (E, 4, 3)
            v_e = np.einsum("ij,ij->i", e1, gv[:, 1]) / 4.0
            v_a = np.bincount(ref.tets.ravel(), weights=np.repeat(v_e, 4), minlength=ref.node_count)
            u_a = ref.bulk * (v_a / ref.node_rest_volume - 1.0)
            p_vol = u_a[ref.tets].mean(axis=1)
        else:
            p_vol = None
        dev = ref.domains is None
        ke = _complex_jacobian(lambda xc: _element_force(ref, xc, p_vol, dev), xt)
        K = sp.coo_matrix((ke.ravel(), (rows, cols)), shape=self._shape).tocsr()
        if not dev:
            K = K + self._edge_tangent(xt)
        if ref.nodal:
            vals = (0.25 * gv[:, None, :, :].repeat(4, axis=1)).ravel()   # (e, a, b, k)
            B = sp.coo_matrix((vals, (b_rows, b_cols)),
                              shape=(ref.node_count, 3 * ref.node_count)).tocsr()
        else:
            B = None
        if len(ref.faces):
            p = np.broadcast_to(np.asarray(pressure, dtype=np.float64),
                                (int(ref.face_cavity.max()) + 1,))[ref.face_cavity]
            if np.any(p != 0.0):
                kf = _complex_jacobian(lambda xc: _face_force(xc, p), x[ref.faces])
                K = K + sp.coo_matrix((kf.ravel(), (face_rows, face_cols)),
                                      shape=self._shape).tocsr()
        if self.contact is not None:
            K = K + self._contact_tangent(x)
        return K, B

    def _edge_gradient(self):
        """G (9 D x 3 n): the edge domains' F_k as a linear map of the positions (the
        deviatoric term's, :meth:`warpfinger.fem.terms.yeoh.YeohDeviatoric.edge_gradient`)."""
        if self._G is None:
            self._G = next(t for t in self.terms if t.name == "yeoh").edge_gradient()
        return self._G

    def _edge_tangent(self, xt):
        """G^T blockdiag(V_k dP/dF(F_k)) G, the edge scheme's deviatoric tangent, with
        dP/dF (9 x 9 per edge) by complex step on the smoothed F_k."""
        ref, dom = self.ref, self.ref.domains
        F = np.swapaxes(xt[:, 1:] - xt[:, :1], 1, 2) @ ref.dm_inv
        Fk = dom.average(F).astype(np.complex128)
        C = np.empty((dom.edge_count, 9, 9))
        for s in range(9):
            r, c = divmod(s, 3)
            Fk[:, r, c] += 1j * _H
            C[:, :, s] = _dev_pk1(ref, Fk)[0].reshape(-1, 9).imag / _H
            Fk[:, r, c] -= 1j * _H
        C *= dom.volume[:, None, None]
        D = dom.edge_count
        Cb = sp.bsr_matrix((C, np.arange(D), np.arange(D + 1)), shape=(9 * D, 9 * D))
        G = self._edge_gradient()
        return (G.T @ (Cb @ G)).tocsr()

    # --- contact ---------------------------------------------------------------------

    def _contact_pairs(self, x):
        """(vertex, triangle nodes, weights, k, g = delta - d, n) of the pairs at ``x``
        (``warpfinger.fem.terms.contact.Contact.pairs``)."""
        return self._contact_term.pairs(x)

    def _contact_step_limit(self, x, step) -> float:
        """Largest alpha <= 1 that every term admits (``EnergyTerm.max_step``: the contact
        term moves no surface vertex through its nearest triangle)."""
        return min([1.0] + [t.max_step(x, step) for t in self._nonlinear()])

    def _contact_forces(self, x):
        return -self._contact_term.gradient(x)

    def _contact_energy(self, x):
        return self._contact_term.energy(x)

    def _contact_tangent(self, x):
        """The contact term's Gauss-Newton Hessian as a CSR matrix."""
        part = self._contact_term.hessian(x)
        if len(part.conn) == 0:
            return sp.csr_matrix(self._shape)
        rows, cols = block_indices(part.conn)
        return sp.coo_matrix((part.blocks.ravel(), (rows, cols)), shape=self._shape).tocsr()

    # --- the solve ---------------------------------------------------------------------

    def _min_volume_ratio(self, x):
        """(least current / rest volume over the linear tets, its element): the elements
        themselves, or for quadratic ones their eight linear sub-tets (element = sub // 8)."""
        if self.ref.tets.shape[1] == 10:
            if self._sub_rest_volume is None:
                self._sub_rest_volume = linear_tet_volumes(self.model.rest_positions_np,
                                                           self.ref.tets)
            ratio = (linear_tet_volumes(x, self.ref.tets) / self._sub_rest_volume).ravel()
            k = int(np.argmin(ratio))
            return float(ratio[k]), k // 8
        xt = x[self.ref.tets]
        e = xt[:, 1:] - xt[:, :1]
        v = np.einsum("ij,ij->i", e[:, 0], np.cross(e[:, 1], e[:, 2])) / 6.0
        ratio = v / self.ref.rest_volume
        k = int(np.argmin(ratio))
        return float(ratio[k]), k

    @single_threaded_blas
    def solve(self, state: State, control: Control, tol: float = 1e-6, *,
              previous: Control | None = None, on_iteration=None) -> StaticResult:
        """Static equilibrium under ``control``, in place on ``state`` (zero velocity).

        Args:
            state: Start positions; hold the equilibrium on return.
            control: Loads and targets.
            tol: max |r| over free components / reference force to reach.
            previous: Loads under which ``state`` is (nearly) in equilibrium, e.g. the
                previous quasi-static frame's: the solve then follows the physical load
                path, pressure and point force linear in lambda from these to
                ``control``'s (plus the homotopy shift of what remains out of balance).
                Without it the loads are applied at once and only the shift is
                followed, which is right from the rest shape but can cross unstable
                states when pressure is raised (dead loads holding the walls in).
            on_iteration: Called with a dict (iteration, lambda, residual, step) after
                every accepted Newton step.

        Raises:
            NewtonFailure: if the increment falls below ``min_increment`` and the
                pseudo-transient continuation from there does not converge either (its
                last iterate is left in ``state``).
            SimulationError: if an element of the start is inverted.
        """
        ref = self.ref
        walls = {"assembly": 0.0, "solve": 0.0, "residual": 0.0}
        x = state.positions()
        target = control.target.numpy().astype(np.float64)
        x[ref.fixed] = target[ref.fixed]
        pressure, f_const = self._loads(control)
        p_prev, f_prev = (pressure, f_const) if previous is None else self._loads(previous)
        ratio, bad = self._min_volume_ratio(x)
        if ratio <= 0.0:
            raise SimulationError(f"static solve: element {bad} of the start is inverted "
                                  f"(J = {ratio:.4g})", step=0, time=0.0, element=bad)

        def res(y, loads=(pressure, f_const)):
            t0 = time.perf_counter()
            out = self.residual(y, *loads)
            walls["residual"] += time.perf_counter() - t0
            return out

        r_target = res(x)
        r_start = r_target if previous is None else res(x, (p_prev, f_prev))
        f_ext = np.abs(f_const)
        if len(ref.faces):
            f_ext = np.maximum(f_ext, np.abs(pressure_forces(ref, x, pressure)))
        f_ref = max(float(np.max(np.linalg.norm(f_ext, axis=1), initial=0.0)),
                    float(np.max(np.linalg.norm(r_target, axis=1), initial=0.0)))
        if f_ref == 0.0:
            f_ref = 1.0
        free = self.free

        def measure(r):
            return float(np.max(np.abs(r), initial=0.0)) / f_ref

        size = float(np.ptp(self.model.rest_positions_np, axis=0).max())
        lam, dlam, iterations, increments, at_floor = 0.0, 1.0, 0, 0, False
        residual = measure(r_target)
        if residual <= tol:
            self._store(state, x)
            return StaticResult(0, residual, True, f_ref, 0, walls)
        while lam < 1.0:
            goal = min(1.0, lam + dlam)
            shift = (1.0 - goal) * r_start
            loads = ((1.0 - goal) * p_prev + goal * pressure,
                     (1.0 - goal) * f_prev + goal * f_const)

            def merit(y):
                t0 = time.perf_counter()
                out = self.energy(y, *loads) + float(np.sum(shift * y))
                walls["residual"] += time.perf_counter() - t0
                return out

            y, ok, its = x.copy(), False, 0
            r, pi = res(y, loads) - shift, merit(y)
            for its in range(1, self.max_iterations + 1):
                t0 = time.perf_counter()
                K, B = self.tangent_parts(y, loads[0])
                K = K.tocsr()[free][:, free]
                B = None if B is None else B[:, free]
                walls["assembly"] += time.perf_counter() - t0
                t0 = time.perf_counter()
                d = self._descent(K, B, r.ravel()[free])
                walls["solve"] += time.perf_counter() - t0
                if d is None:
                    break
                iterations += 1
                step = np.zeros(x.size)
                step[free] = d
                step = step.reshape(x.shape)
                slope = float(np.dot(r.ravel()[free], d))      # -dPi/dalpha at alpha = 0
                found = self._line_search(y, step, slope, pi, merit)
                if found is None:
                    break
                alpha, trial, pi_trial = found
                y, pi = trial, pi_trial
                r = res(y, loads) - shift
                true_residual = measure(r + shift)
                if on_iteration is not None:
                    on_iteration({"iteration": iterations, "lambda": goal,
                                  "residual": true_residual, "step": alpha})
                if measure(r) <= tol:
                    ok = True
                    break
                if alpha * np.abs(d).max() <= 1e-12 * size and measure(r) <= 1e-3:
                    # The step no longer moves a coordinate by more than a few float64
                    # ulps: the residual sits at its rounding floor (a beam under
                    # g = 0.005 m/s^2: floor 1e-7 of the nodal weight), tol or not.
                    ok, at_floor = True, goal == 1.0
                    break
            if ok:
                x, lam, increments = y, goal, increments + 1
                if its <= 4:
                    dlam = min(1.0, 2.0 * dlam)
            else:
                dlam *= 0.5
                if dlam < self.min_increment:
                    # A limit point of the load path (or a contact set that will not
                    # settle): descend to a stable equilibrium under the full load.
                    y, its, ok = self._pseudo_transient(x, (pressure, f_const), tol, f_ref,
                                                        res, walls, on_iteration, iterations)
                    iterations += its
                    if not ok:
                        self._store(state, y)
                        raise NewtonFailure(
                            f"static solve: Newton failed at load fraction {lam:.4g} "
                            f"(increment below {self.min_increment:.3g}), and "
                            f"{its} pseudo-transient iterations from there did not converge. "
                            "Hint: run the case transient, or relax it by damped dynamics "
                            "(solver.equilibrium = \"relax\")", step=iterations, time=0.0)
                    x, lam, increments = y, 1.0, increments + 1
                    self.continuations += 1
                    break
        residual = measure(res(x))
        self._store(state, x)
        return StaticResult(iterations, residual, residual <= tol or at_floor, f_ref,
                            increments, walls)

    def _line_search(self, y, step, slope, pi, merit):
        """Backtracking from the contact step limit: (alpha, y + alpha step, merit there)
        for the first alpha that keeps every element positive and decreases ``merit``
        enough (Armijo; below the merit's float64 resolution the decrease cannot be seen,
        and the step is taken), or None after 12 halvings of the limit."""
        alpha = self._contact_step_limit(y, step)
        floor = 2.0 ** -12 * alpha
        while alpha >= floor and alpha > 0.0:
            trial = y + alpha * step
            if self._min_volume_ratio(trial)[0] > 0.0:
                pi_trial = merit(trial)
                if np.isfinite(pi_trial) and (
                        pi_trial <= pi - 1e-4 * alpha * slope
                        or slope <= 1e-13 * max(abs(pi), abs(pi_trial))):
                    return alpha, trial, pi_trial
            alpha *= 0.5
        return None

    def _pseudo_transient(self, x, loads, tol, f_ref, res, walls, on_iteration, done):
        """Pseudo-transient continuation under ``loads`` from ``x``: (x, iterations, ok).

        Each iterate minimises Pi(y) + (mu / 2) |y - x_k|_M^2 by one Newton step
        (K + mu M) d = r with the same backtracking, contact step limit and inversion
        check as Newton: an implicit-Euler step in pseudo-time of length mu^-1/2 with the
        velocity dropped, well posed where K is not (past a limit point, where a wall
        snaps through). mu follows the progress (switched evolution relaxation: times
        |r_k| / |r_k-1| after a full step, but at least halved, times 4 after a shortened
        one), so the iteration
        becomes Newton's near the new equilibrium (Kelley & Keyes 1998, SIAM J. Numer.
        Anal. 35:508). Where the energy's backtracking finds no decrease (near convergence
        the decrease of a step falls below the float64 resolution of Pi; touching pairs
        that come and go put kinks in it) the step is taken if it lowers max |r| (without
        it mu is driven up by every failed search: VALIDATION.md). It descends to stable
        equilibria (local minima of Pi).
        """
        free = self.free
        m_free = np.repeat(self.mass, 3)[free]
        pressure, f_const = loads
        y = x.copy()

        def merit(z):
            t0 = time.perf_counter()
            out = self.energy(z, pressure, f_const)
            walls["residual"] += time.perf_counter() - t0
            return out

        def norm(r):
            return float(np.max(np.abs(r), initial=0.0)) / f_ref

        r, pi = res(y, loads), merit(y)
        mu = self.pseudo_transient_shift
        for its in range(1, self.pseudo_transient_iterations + 1):
            t0 = time.perf_counter()
            K, B = self.tangent_parts(y, pressure)
            K = K.tocsr()[free][:, free] + sp.diags(mu * m_free)
            B = None if B is None else B[:, free]
            walls["assembly"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            rf = r.ravel()[free]
            d = self._descent(K, B, rf)
            walls["solve"] += time.perf_counter() - t0
            if d is None:
                mu *= 10.0
                continue
            step = np.zeros(y.size)
            step[free] = d
            step = step.reshape(y.shape)
            slope = float(np.dot(rf, d))
            found, r_trial = self._line_search(y, step, slope, pi, merit), None
            if found is None:
                # The energy cannot tell (its change below its float64 resolution near
                # convergence, or a kink where pairs start or stop touching): take the step
                # if the residual falls, else shorten the pseudo-time step.
                limit = self._contact_step_limit(y, step)
                trial = y + limit * step
                if self._min_volume_ratio(trial)[0] > 0.0:
                    r_trial = res(trial, loads)
                if r_trial is None or not norm(r_trial) < norm(r):
                    mu *= 10.0
                    continue
                found = (limit, trial, merit(trial))
            alpha, trial, pi_trial = found
            before = norm(r)
            y, pi = trial, pi_trial
            r = res(y, loads) if r_trial is None else r_trial
            after = norm(r)
            if on_iteration is not None:
                on_iteration({"iteration": done + its, "lambda": 1.0, "residual": after,
                              "step": alpha, "shift": mu})
            if after <= tol:
                return y, its, True
            mu = mu * min(max(after / before, 0.1), 0.5) if alpha == 1.0 else 4.0 * mu
        return y, self.pseudo_transient_iterations, False

    def _descent(self, K, B, r):
        """Newton step (K + B^T D B) d = r, or with mu diag added (mu up 10x from 1e-4)
        until the step is a descent direction of the energy (r . d > 0).

        The Newton step descends wherever the tangent is positive definite along it; past a
        bifurcation (the finger buckling out of plane) it can be indefinite, and the shift
        restores descent. With the nodal scheme the system is solved in augmented form,

            [ K   B^T ] [d]   [r]
            [ B  -C   ] [q] = [0],   C = diag(V_a / K),

        whose factors stay within the first ring of each node (the product B^T D B would
        couple the second ring: measured 2.8x the factorisation time, default finger).
        K positive definite and C > 0 make the matrix quasi-definite, which has an LDL^T
        factorisation for every symmetric ordering (Vanderbei 1995, SIAM J. Optim. 5:100):
        ``self.linear`` factors it with diagonal pivots on a fill-reducing ordering. The
        shifts only add to the diagonal, so they keep the pattern and its analysis; a
        factorisation that finds the matrix singular counts as a failed shift.
        """
        if B is None:
            diag = np.abs(K.diagonal())
            A, rhs = K.tocsr(), r
        else:
            diag = np.abs(K.diagonal()) + (B.multiply(B)).T @ self._node_stiffness
            C = (sp.diags(1.0 / self._node_stiffness) if self._coupling_inverse is None
                 else self._coupling_inverse)
            A = sp.bmat([[K, B.T], [B, -C]], format="csr")
            rhs = np.concatenate([r, np.zeros(B.shape[0])])
        pad = np.zeros(A.shape[0] - len(r))
        for mu in (0.0, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0):
            A_mu = A + sp.diags(np.concatenate([mu * diag, pad])) if mu else A
            try:
                self.linear.factor(A_mu, groups=self._unknown_nodes(A.shape[0]))
                d = self.linear.solve(rhs)[: len(r)]
            except SingularSystem:
                continue
            if np.dot(r, d) > 0.0:
                return d
        return None

    def _unknown_nodes(self, n):
        """Node of each of the n unknowns of a Newton system (the free components, then
        one group per nodal volume multiplier), for the linear solver's analysis."""
        if self._nodes is None or len(self._nodes) != n:
            nodes = np.flatnonzero(self.free) // 3
            self._nodes = np.concatenate([nodes, nodes.max(initial=-1) + 1
                                          + np.arange(n - len(nodes))])
        return self._nodes

    def _store(self, state: State, x: np.ndarray) -> None:
        state.set_positions(x)
        state.particle_qd.zero_()
