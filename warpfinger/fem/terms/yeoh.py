"""Deviatoric Yeoh energy of the element family: E = sum_e V_e W_dev(F_e).

W_dev = C10 a + C20 a^2 + C30 a^3, a = J^(-2/3) I1 - 3 (``warpfinger.kernels.material``).
Element scheme: one F_e per P1 element. Edge scheme (``warpfinger.fem.smoothing``):
E = sum_k V_k W_dev(F_k) over the edge domains, F_k = sum_e w_ke F_e. The gradient is
the force pass of ``warpfinger.fem.reference_numpy``; the Hessian is
``kernels.hessian.tet_hessian_kernel`` (element) or G^T blockdiag(V_k dP/dF(F_k)) G with
G the linear map x -> (F_k) and dP/dF from ``kernels.hessian.dev_tangent_kernel`` (edge).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import warp as wp

from warpfinger.fem import reference_numpy as rn
from warpfinger.fem.elements import ElementFamily
from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks
from warpfinger.fem.terms.kernels_host import TetKernelInputs, tet_hessian
from warpfinger.kernels import hessian as kh


def deformation_gradients(ref: rn.ReferenceModel, x: np.ndarray) -> np.ndarray:
    """F_e = Ds Dm^-1 of every tet, (E, 3, 3), at positions ``x`` (n, 3)."""
    xt = x[ref.tets]
    return np.swapaxes(xt[:, 1:] - xt[:, :1], 1, 2) @ ref.dm_inv


def yeoh_dev_density(F: np.ndarray, c10: float, c20: float, c30: float) -> np.ndarray:
    """W_dev(F) [Pa] of F (..., 3, 3) (J > 0)."""
    a = np.linalg.det(F) ** (-2.0 / 3.0) * np.einsum("...ij,...ij->...", F, F) - 3.0
    return a * (c10 + a * (c20 + a * c30))


class YeohDeviatoric(EnergyTerm):
    """The deviatoric Yeoh energy over ``family`` (P1), element or edge scheme.

    Args:
        family: The element family (``TetP1``).
        ref: Host float64 model data (``ReferenceModel``; ``ref.domains`` set: edge scheme).
    """

    name = "yeoh"

    def __init__(self, family: type[ElementFamily], ref: rn.ReferenceModel):
        if family.order != 1:
            raise ValueError(f"YeohDeviatoric: element family {family.name} not supported")
        self.family, self.ref = family, ref
        self.scheme = "element" if ref.domains is None else "edge"
        self._inputs = TetKernelInputs.of(ref)
        self._G = None

    def energy(self, x, loads=None):
        ref = self.ref
        F = deformation_gradients(ref, x)
        Fd, Vd = (F, ref.rest_volume) if ref.domains is None else (
            ref.domains.average(F), ref.domains.volume)
        return float(np.dot(Vd, yeoh_dev_density(Fd, ref.c10, ref.c20, ref.c30)))

    def gradient(self, x, loads=None):
        return -rn.deviatoric_forces(self.ref, x)

    def hessian(self, x, loads=None):
        ref = self.ref
        if ref.domains is None:
            blocks, _ = tet_hessian(self._inputs, x, deviatoric=True, volumetric=0)
            return HessianBlocks(conn=ref.tets, blocks=blocks)
        return HessianBlocks(conn=ref.tets[:0], blocks=np.zeros((0, 12, 12)),
                             matrix=self._edge_hessian(x))

    def edge_gradient(self) -> sp.csr_matrix:
        """G (9 D x 3 n): F_k of every edge domain, row 9 k + 3 i + j, as a linear map of
        the positions (F_k[i, j] = sum_e w_ke sum_a x_a[i] dN_a/dX_j); built once."""
        if self._G is None:
            ref, dom = self.ref, self.ref.domains
            grads = self.family.gradients_from_dm_inv(ref.dm_inv)    # (E, 4 nodes, 3 X)
            vals = np.broadcast_to(dom.weight[:, :, None, None, None]
                                   * grads[:, None, :, None, :], (len(ref.tets), 6, 4, 3, 3))
            k = dom.tet_edges[:, :, None, None, None]
            i = np.arange(3)[None, None, None, :, None]
            j = np.arange(3)[None, None, None, None, :]
            a = ref.tets[:, None, :, None, None]
            rows = np.broadcast_to(9 * k + 3 * i + j, vals.shape).ravel()
            cols = np.broadcast_to(3 * a + i, vals.shape).ravel()
            n3 = 3 * ref.node_count
            self._G = sp.coo_matrix((vals.ravel(), (rows, cols)),
                                    shape=(9 * dom.edge_count, n3)).tocsr()
        return self._G

    def edge_tangent(self, x) -> np.ndarray:
        """C_k = V_k d2W_dev/dF dF (F_k), (D, 9, 9), row 3 i + j (``dev_tangent_kernel``)."""
        ref, dom = self.ref, self.ref.domains
        Fk = dom.average(deformation_gradients(ref, x))
        out = wp.zeros((dom.edge_count, 9, 9), dtype=wp.float64, device="cpu")
        wp.launch(kh.dev_tangent_kernel, dim=dom.edge_count,
                  inputs=[wp.array(Fk, dtype=wp.mat33d, device="cpu"),
                          wp.array(dom.volume, dtype=wp.float64, device="cpu"),
                          ref.c10, ref.c20, ref.c30],
                  outputs=[out], device="cpu")
        return out.numpy()

    def _edge_hessian(self, x) -> sp.csr_matrix:
        C = self.edge_tangent(x)
        D = len(C)
        Cb = sp.bsr_matrix((C, np.arange(D), np.arange(D + 1)), shape=(9 * D, 9 * D))
        G = self.edge_gradient()
        return (G.T @ (Cb @ G)).tocsr()
