"""The explicit step of ``SolverExplicit`` written over whole arrays in NumPy (float64).

A second implementation of the same discrete model, for two uses: a cross-check of the
Warp kernels' forces (tests/test_performance.py) and a speed baseline (tools/bench.py).
Every formula is the one of ``warpfinger.kernels.fem`` / ``warpfinger.kernels.material``:

    F = Ds Dm^-1,  P_dev = 2 J^(-2/3) W'(I1b) (F - (I1 / 3) F^-T)   (J clamped at 1e-6),
    edge scheme: P_dev(F_e) replaced by the mean over e's edges of P_dev(F_k),
    F_k = sum_{e ni k} w_ke F_e (``warpfinger.fem.smoothing``),
    f_i = -V0 P_dev Dm^-T e_i - p_vol dv_e/dx_i,  f_0 = -(f_1 + f_2 + f_3),
    p_vol = U'(det F) (element) or (1/4) sum_{a in e} U'(v_a / V_a) (nodal, Bonet & Burton),
    pressure face: each node gets -p a / 3 with a = (x1 - x0) x (x2 - x0) / 2,
    v+ = (v + dt (f / m + g)) / (1 + alpha dt),  x+ = x + dt v+,  clamped components held.

No Python loop runs over elements or nodes: batched matrix products over all tets, and
nodal sums by ``np.bincount`` (one call per component).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpfinger.fem.smoothing import EdgeDomains, edge_domains

J_FLOOR = 1.0e-6
"""Clamp of J inside the deviatoric terms, as in ``warpfinger.kernels.material``."""


@dataclass
class ReferenceModel:
    """Host float64 copy of what the step needs, from a :class:`warpfinger.fem.model.Model`.

    Attributes:
        tets: (tet_count, 4) int64.  dm_inv: (tet_count, 3, 3) [1/m].
        rest_volume: (tet_count,) [m^3].  node_rest_volume: (node_count,) [m^3].
        inv_mass: (node_count,) [1/kg].  fixed: (node_count, 3) bool, held components.
        faces: (face_count, 3) int64.  face_cavity: (face_count,) int64.
        c10, c20, c30, bulk: Yeoh coefficients and bulk modulus [Pa].
        gravity: (3,) [m/s^2].  nodal: nodal (True) or element (False) volumetric term.
    """

    tets: np.ndarray
    dm_inv: np.ndarray
    rest_volume: np.ndarray
    node_rest_volume: np.ndarray
    inv_mass: np.ndarray
    fixed: np.ndarray
    faces: np.ndarray
    face_cavity: np.ndarray
    c10: float
    c20: float
    c30: float
    bulk: float
    gravity: np.ndarray
    nodal: bool = True
    domains: EdgeDomains | None = None

    @classmethod
    def from_model(cls, model, volumetric: str = "nodal",
                   deviatoric: str = "element") -> ReferenceModel:
        """Copy ``model``'s device arrays (float32 values, held in float64).

        ``deviatoric``: ``edge`` (edge-smoothed, ``warpfinger.fem.smoothing``) or ``element``.
        """
        if deviatoric not in ("edge", "element"):
            raise ValueError(f"deviatoric = {deviatoric!r}: must be 'edge' or 'element'")
        mask = model.fixed_mask_np
        rest_volume = model.tet_rest_volume.numpy().astype(np.float64)
        domains = (edge_domains(model.mesh.tets, rest_volume) if deviatoric == "edge"
                   else None)
        return cls(
            tets=model.tet_indices.numpy().astype(np.int64),
            dm_inv=model.tet_dm_inv.numpy().astype(np.float64),
            rest_volume=rest_volume,
            node_rest_volume=model.node_rest_volume.numpy().astype(np.float64),
            inv_mass=model.node_inv_mass.numpy().astype(np.float64),
            fixed=np.stack([(mask & bit) != 0 for bit in (1, 2, 4)], axis=1),
            faces=model.pressure_faces.numpy().astype(np.int64).reshape(-1, 3),
            face_cavity=model.pressure_face_cavity.numpy().astype(np.int64),
            c10=model.c10, c20=model.c20, c30=model.c30, bulk=model.bulk,
            gravity=np.asarray(model.gravity, dtype=np.float64), nodal=volumetric == "nodal",
            domains=domains)

    @property
    def node_count(self) -> int:
        return int(self.inv_mass.shape[0])


def _scatter(index: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    """out[a] = sum of values[k] over index[k] == a; index (m,), values (m, 3) -> (n, 3)."""
    return np.stack([np.bincount(index, weights=values[:, c], minlength=n) for c in range(3)],
                    axis=1)


def _cofactor(F: np.ndarray) -> np.ndarray:
    """cof(F) column by column (f1 x f2, f2 x f0, f0 x f1), shape (..., 3, 3)."""
    f0, f1, f2 = F[..., :, 0], F[..., :, 1], F[..., :, 2]
    return np.stack([np.cross(f1, f2), np.cross(f2, f0), np.cross(f0, f1)], axis=-1)


def yeoh_dev_pk1(F: np.ndarray, c10: float, c20: float, c30: float) -> np.ndarray:
    """P_dev [Pa] of ``F`` (..., 3, 3), the formula of ``kernels.material.yeoh_dev_pk1``."""
    J = np.linalg.det(F)
    Jm = np.maximum(J, J_FLOOR) ** (-2.0 / 3.0)
    I1 = np.einsum("...ij,...ij->...", F, F)
    a = Jm * I1 - 3.0
    dW = c10 + a * (2.0 * c20 + 3.0 * c30 * a)
    safe_J = np.where(J > J_FLOOR, J, 1.0)
    G = np.where((J > J_FLOOR)[..., None, None],
                 F - (I1 / (3.0 * safe_J))[..., None, None] * _cofactor(F), F)
    return (2.0 * Jm * dW)[..., None, None] * G


def _scatter_tet_forces(ref: ReferenceModel, f123: np.ndarray) -> np.ndarray:
    """Node forces (node_count, 3) of per-tet forces on nodes 1..3, f_0 = -(f_1 + f_2 + f_3)."""
    f_all = np.concatenate([-f123.sum(axis=1, keepdims=True), f123], axis=1)
    return _scatter(ref.tets.ravel(), f_all.reshape(-1, 3), ref.node_count)


def volume_gradients(edges: np.ndarray) -> np.ndarray:
    """dv_e/dx of nodes 1..3, (E, 3, 3): (e2 x e3, e3 x e1, e1 x e2) / 6, v_e = det Ds / 6."""
    e1, e2, e3 = edges[:, 0], edges[:, 1], edges[:, 2]
    return np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1) / 6.0


def deviatoric_forces(ref: ReferenceModel, x: np.ndarray) -> np.ndarray:
    """Deviatoric node forces -V0 P_dev Dm^-T [N], (node_count, 3), at ``x`` (n, 3)."""
    edges = x[ref.tets][:, 1:] - x[ref.tets][:, :1]          # rows e1, e2, e3
    F = np.swapaxes(edges, 1, 2) @ ref.dm_inv
    if ref.domains is not None:
        P = ref.domains.spread(yeoh_dev_pk1(ref.domains.average(F), ref.c10, ref.c20, ref.c30))
    else:
        P = yeoh_dev_pk1(F, ref.c10, ref.c20, ref.c30)
    H = (-ref.rest_volume)[:, None, None] * (P @ np.swapaxes(ref.dm_inv, 1, 2))
    return _scatter_tet_forces(ref, np.swapaxes(H, 1, 2))


def volumetric_pressure(ref: ReferenceModel, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p_vol (E,) [Pa], dv_e/dx of nodes 1..3 (E, 3, 3)) at ``x``: p_vol = U'(det F)
    (element scheme) or the mean of U'(v_a / V_a) over the tet's nodes (nodal)."""
    edges = x[ref.tets][:, 1:] - x[ref.tets][:, :1]
    grad_v = volume_gradients(edges)
    if ref.nodal:
        v_e = np.einsum("ij,ij->i", edges[:, 0], grad_v[:, 0]) / 4.0
        v_a = np.bincount(ref.tets.ravel(), weights=np.repeat(v_e, 4),
                          minlength=ref.node_count)
        u_a = ref.bulk * (v_a / ref.node_rest_volume - 1.0)
        return u_a[ref.tets].mean(axis=1), grad_v
    F = np.swapaxes(edges, 1, 2) @ ref.dm_inv
    return ref.bulk * (np.linalg.det(F) - 1.0), grad_v


def volumetric_forces(ref: ReferenceModel, x: np.ndarray) -> np.ndarray:
    """Volumetric node forces -p_vol dv_e/dx [N], (node_count, 3), at ``x`` (n, 3)."""
    p_vol, grad_v = volumetric_pressure(ref, x)
    return _scatter_tet_forces(ref, -p_vol[:, None, None] * grad_v)


def elastic_forces(ref: ReferenceModel, x: np.ndarray) -> np.ndarray:
    """Elastic node forces [N], shape (node_count, 3), at positions ``x`` [m] (n, 3)."""
    return deviatoric_forces(ref, x) + volumetric_forces(ref, x)


def pressure_forces(ref: ReferenceModel, x: np.ndarray, pressure) -> np.ndarray:
    """Follower pressure forces [N], (node_count, 3); ``pressure`` [Pa] per cavity."""
    p = np.broadcast_to(np.asarray(pressure, dtype=np.float64),
                        (int(ref.face_cavity.max(initial=-1)) + 1,))
    xf = x[ref.faces]
    a = np.cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0])
    force = (p[ref.face_cavity] * (-1.0 / 6.0))[:, None] * a
    return _scatter(ref.faces.ravel(), np.repeat(force, 3, axis=0), ref.node_count)


def forces(ref: ReferenceModel, x: np.ndarray, pressure=0.0) -> np.ndarray:
    """Elastic + pressure forces [N], (node_count, 3): ``SolverExplicit.compute_forces``."""
    f = elastic_forces(ref, x)
    if len(ref.faces):
        f += pressure_forces(ref, x, pressure)
    return f


def step(ref: ReferenceModel, x: np.ndarray, v: np.ndarray, target: np.ndarray,
         pressure, dt: float, damping: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """One symplectic Euler step of ``dt`` [s]; returns (x+, v+), each (node_count, 3).

    Args:
        x, v: Positions [m] and velocities [m/s], (node_count, 3).
        target: Positions of the held components [m], (node_count, 3).
        pressure: Cavity pressure [Pa], scalar or per cavity.
        damping: Mass-proportional damping alpha [1/s].
    """
    f = forces(ref, x, pressure)
    v_new = (v + dt * (f * ref.inv_mass[:, None] + ref.gravity)) / (1.0 + damping * dt)
    x_new = x + dt * v_new
    x_new = np.where(ref.fixed, target, x_new)
    v_new = np.where(ref.fixed, 0.0, v_new)
    return x_new, v_new
