"""Volumetric energy averaged at the corner nodes of quadratic elements (P2/P1).

The P2 analogue of the nodal scheme: one volume ratio per corner node a,
J_a = v_a / V_a with v_a = sum_{e ni a} sum_q w_q L_a(xi_q) J(F_q) and V_a the same at
J = 1 (L_a the corner's barycentric coordinate, a linear hat), and
E = sum_a V_a U(J_a), U = K/2 (J - 1)^2. This is the mixed P2/P1 (Taylor-Hood)
displacement-pressure element with the continuous linear pressure eliminated through its
lumped mass: the volume constraint is imposed once per corner, not at every point, so it
does not lock at nu -> 1/2 (docs/method.md, "Quadratic tetrahedra", with the inf-sup test).

Gradient: sum_q w_q p_q cof(F_q) dN_b/dX, p_q = sum_a L_a(xi_q) U'(J_a). Hessian:
sum_e sum_q w_q p_q d2J/dF dF (element blocks) + B^T diag(K / V_a) B with
B[a, b] = dv_a/dx_b, kept as the low-rank part (``HessianBlocks.low_rank``), as the P1
nodal term does.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks
from warpfinger.fem.terms.quadrature import (QuadraturePoints, cofactor,
                                             det_second_derivative)


class VolumetricCorner(EnergyTerm):
    """U(J) of a corner-node (P1) volume-ratio field on ``qp.cells`` (corners first).

    Args:
        family: The element family (P2).
        qp: Its :class:`QuadraturePoints`.
        bulk: K [Pa].
        pressure_mass: ``"lumped"``: J_a = v_a / V_a, E = sum_a V_a U(J_a) (local: what
            the explicit solver can step); ``"consistent"``: the L2 projection of J onto
            the corner hats, j = M^-1 v with M_ab = int L_a L_b, and
            E = int U(j_h) = K/2 (v - V)^T M^-1 (v - V) (Taylor-Hood P2/P1 exactly; the
            lumped mass biases J_a at a boundary node toward the interior, which at
            nu = 0.3 leaves a two-element-thick beam several percent soft).
    """

    name = "volumetric-corner"

    def __init__(self, family, qp: QuadraturePoints, bulk: float,
                 pressure_mass: str = "lumped"):
        if pressure_mass not in ("lumped", "consistent"):
            raise ValueError(f"pressure_mass = {pressure_mass!r}: 'lumped' or 'consistent'")
        self.family, self.qp, self.bulk = family, qp, float(bulk)
        self.pressure_mass = pressure_mass
        corners = qp.cells[:, :4]
        self.corner_count = int(corners.max(initial=-1)) + 1
        self._share = qp.weights[:, :, None] * qp.corner_weights[None]      # (E, q, 4)
        self.rest_volume = np.bincount(corners.ravel(), weights=self._share.sum(axis=1).ravel(),
                                       minlength=self.corner_count)
        """V_a [m^3], (corner_count,)."""
        self.node_stiffness = self.bulk / self.rest_volume
        """d2E / dv_a^2 = K / V_a [Pa/m^3], (corner_count,)."""
        E, k = qp.cells.shape
        rows = np.broadcast_to(corners[:, :, None, None], (E, 4, k, 3)).ravel()
        cols = np.broadcast_to(3 * qp.cells[:, None, :, None] + np.arange(3), (E, 4, k, 3)).ravel()
        n3 = 3 * (int(qp.cells.max(initial=-1)) + 1)
        lin = rows.astype(np.int64) * n3 + cols
        uniq, slot = np.unique(lin, return_inverse=True)
        self._b_slot = slot.ravel()
        self._b_indptr = np.searchsorted(uniq // n3, np.arange(self.corner_count + 1)).astype(np.int32)
        self._b_indices = (uniq % n3).astype(np.int32)
        self._n3 = n3
        self.mass = None
        """Consistent pressure mass M (corner_count^2) [m^3], CSR, and its factor."""
        if pressure_mass == "consistent":
            vol = qp.weights.sum(axis=1)                                     # V_e
            local = (np.ones((4, 4)) + np.eye(4)) / 20.0                     # int L_a L_b / V_e
            r = np.repeat(corners, 4, axis=1).ravel()
            c = np.tile(corners, (1, 4)).ravel()
            M = sp.coo_matrix(((vol[:, None, None] * local).ravel(), (r, c)),
                              shape=(self.corner_count,) * 2).tocsc()
            self.mass = M
            self._mass_lu = spla.splu(M)

    def _pressures(self, v):
        """U'(j) at the corners: K (J_a - 1) (lumped) or K M^-1 (v - V) (consistent)."""
        if self.mass is None:
            return self.bulk * (v / self.rest_volume - 1.0)
        return self.bulk * self._mass_lu.solve(v - self.rest_volume)

    def augmented_block(self):
        """C of the augmented Newton system [[K, B^T], [B, -C]]: the inverse of the
        volume coupling, diag(V_a / K) or M / K."""
        if self.mass is None:
            return sp.diags(1.0 / self.node_stiffness)
        return (self.mass / self.bulk).tocsr()

    def _jacobians(self, x):
        F = self.qp.deformation_gradients(x)
        return F, np.linalg.det(F)

    def corner_volumes(self, x, J=None):
        """v_a [m^3], (corner_count,)."""
        if J is None:
            J = self._jacobians(x)[1]
        per = np.einsum("eqa,eq->ea", self._share, J)
        return np.bincount(self.qp.cells[:, :4].ravel(), weights=per.ravel(),
                           minlength=self.corner_count)

    def _point_pressure(self, J):
        u = self._pressures(self.corner_volumes(None, J))
        return np.einsum("qa,ea->eq", self.qp.corner_weights, u[self.qp.cells[:, :4]])

    def energy(self, x, loads=None):
        r = self.corner_volumes(x) - self.rest_volume
        return float(0.5 * np.dot(r, self._pressures(r + self.rest_volume)))

    def gradient(self, x, loads=None):
        F, J = self._jacobians(x)
        p = self._point_pressure(J)
        per = self.qp.nodal_from_stress(p[..., None, None] * cofactor(F))
        return self.qp.scatter(per, len(x))

    def hessian_parts(self, x):
        """(element blocks of sum_q w_q p_q d2J, B = dv/dx (corner_count, 3 n) CSR, K / V_a)."""
        qp = self.qp
        F, J = self._jacobians(x)
        p = self._point_pressure(J)
        C = (qp.weights * p)[..., None, None, None, None] * det_second_derivative(F)
        blocks = HessianBlocks(conn=qp.cells, blocks=qp.element_hessian(C))
        gJ = np.einsum("eqkj,eqbj->eqbk", cofactor(F), qp.gradients, optimize=True)
        vals = np.einsum("eqa,eqbk->eabk", self._share, gJ, optimize=True)
        data = np.bincount(self._b_slot, weights=vals.ravel(), minlength=len(self._b_indices))
        B = sp.csr_matrix((data, self._b_indices, self._b_indptr),
                          shape=(self.corner_count, self._n3))
        return blocks, B, self.node_stiffness

    def hessian(self, x, loads=None):
        blocks, B, w = self.hessian_parts(x)
        blocks.low_rank = (B, w if self.mass is None else self.augmented_block())
        return blocks


def inf_sup_constant(model, pressure_mass: str = "lumped") -> float:
    """The discrete inf-sup constant beta_h of the pair (the model's displacements, the
    corner-node volume field), all boundary nodes held: the square root of the smallest
    non-zero eigenvalue of B A^-1 B^T q = beta^2 M q, A the vector Laplacian, B = dv/dx
    at rest (int L_a div N_b), M the pressure mass (lumped diag V_a or consistent). The
    held boundary leaves the constant pressure in the kernel, so the first eigenvalue is
    0. A stable pair keeps beta_h away from 0 as h falls (Brezzi-Fortin); dense in the
    corner count (a verification on small meshes)."""
    import scipy.linalg

    from warpfinger.fem.assembly import Assembler
    from warpfinger.fem.terms.base import HessianBlocks

    qp = QuadraturePoints.from_model(model)
    G, w = qp.gradients, qp.weights
    lap = np.einsum("eq,eqaj,eqbj->eab", w, G, G)
    k = G.shape[2]
    blocks = np.einsum("eab,ij->eaibj", lap, np.eye(3)).reshape(len(w), 3 * k, 3 * k)
    A, _ = Assembler(model.node_count).assemble([HessianBlocks(conn=qp.cells, blocks=blocks)])
    vol = VolumetricCorner(model.element, qp, 1.0, pressure_mass)
    _, B, _ = vol.hessian_parts(model.rest_positions_np)
    free = np.ones(3 * model.node_count, bool)
    free[(3 * np.unique(model.mesh.surface_faces)[:, None] + np.arange(3)).ravel()] = False
    Af, Bf = A.tocsc()[free][:, free], B.tocsr()[:, free]
    S = Bf @ spla.splu(Af).solve(Bf.T.toarray())
    M = (np.diag(vol.rest_volume) if vol.mass is None else vol.mass.toarray())
    lam = np.sort(scipy.linalg.eigh(0.5 * (S + S.T), M, eigvals_only=True))
    return float(np.sqrt(max(lam[1], 0.0)))
