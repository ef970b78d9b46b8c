"""Volumetric energy U(J) = K/2 (J - 1)^2, element and nodal schemes.

Element scheme: E = sum_e V'_e U(v_e / V'_e), v_e = det(Ds) / 6 the current volume and
V'_e = 1 / (6 det Dm^-1) (so v_e / V'_e = det F_e); gradient U'(J_e) dv_e/dx, Hessian
(K / V'_e) dv_e dv_e^T + U'(J_e) d2v_e per element.

Nodal scheme (Bonet & Burton; docs/method.md): E = sum_a V_a U(v_a / V_a) with
v_a = sum_{e ni a} v_e / 4. Gradient sum_e p_e dv_e/dx, p_e = (1/4) sum_{a in e} U'(J_a);
Hessian = sum_e p_e d2v_e (element blocks) + B^T diag(K / V_a) B, B = dv/dx (row a:
(1/4) sum_{e ni a} dv_e/dx), the second part coupling each node's second ring, which the
static solver keeps in augmented form (``hessian_parts``).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from warpfinger.fem import reference_numpy as rn
from warpfinger.fem.elements import ElementFamily
from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks
from warpfinger.fem.terms.kernels_host import TetKernelInputs, tet_hessian


def current_volumes(ref: rn.ReferenceModel, x: np.ndarray) -> np.ndarray:
    """v_e = det(Ds) / 6 [m^3], (E,)."""
    xt = x[ref.tets]
    return np.linalg.det(np.swapaxes(xt[:, 1:] - xt[:, :1], 1, 2)) / 6.0


class _Volumetric(EnergyTerm):
    def __init__(self, family: type[ElementFamily], ref: rn.ReferenceModel):
        if family.order != 1:
            raise ValueError(f"{type(self).__name__}: element family {family.name} "
                             "not supported")
        self.family, self.ref = family, ref
        self._inputs = TetKernelInputs.of(ref)

    def gradient(self, x, loads=None):
        return -rn.volumetric_forces(self.ref, x)


class VolumetricElement(_Volumetric):
    """U(det F_e) per element (``solver.volumetric = "element"``)."""

    name = "volumetric-element"

    def energy(self, x, loads=None):
        ref = self.ref
        scale = 1.0 / (6.0 * np.linalg.det(ref.dm_inv))
        J = current_volumes(ref, x) / scale
        return float(np.dot(scale, 0.5 * ref.bulk * (J - 1.0) ** 2))

    def hessian(self, x, loads=None):
        blocks, _ = tet_hessian(self._inputs, x, deviatoric=False, volumetric=1)
        return HessianBlocks(conn=self.ref.tets, blocks=blocks)


class VolumetricNodal(_Volumetric):
    """U(v_a / V_a) per node (``solver.volumetric = "nodal"``)."""

    name = "volumetric-nodal"

    def __init__(self, family, ref):
        super().__init__(family, ref)
        self.node_stiffness = ref.bulk / ref.node_rest_volume
        """d2E / dv_a^2 = K / V_a [Pa/m^3], (node_count,)."""
        tets, n = ref.tets, ref.node_count
        # B: row a, the columns of the nodes b of every element e containing a.
        a_idx = np.repeat(tets, 4, axis=1)                              # (E, 16): a of (a, b)
        b_idx = np.tile(tets, (1, 4))                                   # (E, 16): b
        rows = np.repeat(a_idx, 3, axis=1).ravel()
        cols = (3 * b_idx[:, :, None] + np.arange(3)).reshape(len(tets), -1).ravel()
        # Entries (e, a, b, k) of B that fall on one CSR slot are summed: remember where.
        lin = rows.astype(np.int64) * (3 * n) + cols
        uniq, slot = np.unique(lin, return_inverse=True)
        self._b_slot = slot.ravel()
        self._b_indptr = np.searchsorted(uniq // (3 * n), np.arange(n + 1)).astype(np.int32)
        self._b_indices = (uniq % (3 * n)).astype(np.int32)

    def node_volumes(self, x):
        """v_a = sum_{e ni a} v_e / 4 [m^3], (node_count,)."""
        ref = self.ref
        return np.bincount(ref.tets.ravel(), weights=np.repeat(current_volumes(ref, x) / 4.0, 4),
                           minlength=ref.node_count)

    def energy(self, x, loads=None):
        ref = self.ref
        v_a = self.node_volumes(x)
        return float(np.sum(0.5 * ref.bulk * (v_a - ref.node_rest_volume) ** 2
                            / ref.node_rest_volume))

    def hessian_parts(self, x):
        """(element blocks of sum_e p_e d2v_e, B = dv/dx (node_count, 3 node_count) CSR,
        the diagonal K / V_a): the Hessian is blocks + B^T diag B."""
        ref = self.ref
        p_vol, _ = rn.volumetric_pressure(ref, x)
        blocks, gv = tet_hessian(self._inputs, x, deviatoric=False, volumetric=2, p_held=p_vol)
        vals = (0.25 * gv[:, None, :, :].repeat(4, axis=1)).ravel()     # (e, a, b, k)
        n = ref.node_count
        data = np.bincount(self._b_slot, weights=vals, minlength=len(self._b_indices))
        B = sp.csr_matrix((data, self._b_indices, self._b_indptr), shape=(n, 3 * n))
        return HessianBlocks(conn=ref.tets, blocks=blocks), B, self.node_stiffness

    def hessian(self, x, loads=None):
        blocks, B, w = self.hessian_parts(x)
        blocks.low_rank = (B, w)
        return blocks
