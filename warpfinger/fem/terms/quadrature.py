"""Element quantities at quadrature points, shared by the terms of higher-order families.

A family with non-constant strain (P2) integrates its energy densities with a rule of
stated degree: F_q = sum_a x_a dN_a/dX(xi_q) at each point q of each element, weights
w_q det(dX/dxi). The element Hessian of a density W(F) is then
K_e[a i, b k] = sum_q w_q dN_a/dX_j C_q[i j k l] dN_b/dX_l, C = d2W/dF dF, contracted here
in two batched products (3.5k flops a point for 10 nodes) rather than one 30 x 30 x 81 sum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import warp as wp

from warpfinger.fem.reference_numpy import _cofactor as cofactor  # noqa: F401 (re-exported)
from warpfinger.kernels import hessian as kh

EPS = np.zeros((3, 3, 3))
EPS[0, 1, 2] = EPS[1, 2, 0] = EPS[2, 0, 1] = 1.0
EPS[0, 2, 1] = EPS[2, 1, 0] = EPS[1, 0, 2] = -1.0


@dataclass
class QuadraturePoints:
    """Rest data of a family's rule on a mesh (host, float64).

    Attributes:
        cells: (E, k) node indices.  gradients: dN_a/dX, (E, q, k, 3) [1/m].
        weights: w_q det(dX/dxi), (E, q) [m^3].  corner_weights: L_a(xi_q), the corners'
        barycentric coordinates at the points, (q, 4).
    """

    cells: np.ndarray
    gradients: np.ndarray
    weights: np.ndarray
    corner_weights: np.ndarray

    @classmethod
    def from_model(cls, model) -> QuadraturePoints:
        """The rule ``build_model`` tabulated (``Model.qp_gradients_np``, ``qp_weights_np``),
        so host terms and device kernels share the same rest data."""
        family = model.element
        xi, _ = family.quadrature(family.quadrature_degree)
        return cls(cells=model.tet_indices.numpy().astype(np.int64),
                   gradients=model.qp_gradients_np, weights=model.qp_weights_np,
                   corner_weights=np.column_stack([1.0 - xi.sum(axis=1), xi]))

    def deformation_gradients(self, x: np.ndarray) -> np.ndarray:
        """F at every point, (E, q, 3, 3), at positions ``x`` (n, 3)."""
        return np.einsum("eai,eqaj->eqij", x[self.cells], self.gradients, optimize=True)

    def scatter(self, per_node: np.ndarray, n: int) -> np.ndarray:
        """sum over elements of per-element nodal vectors (E, k, 3) -> (n, 3)."""
        idx = self.cells.ravel()
        flat = per_node.reshape(-1, 3)
        return np.stack([np.bincount(idx, weights=flat[:, c], minlength=n)
                         for c in range(3)], axis=1)

    def nodal_from_stress(self, P: np.ndarray) -> np.ndarray:
        """Per-element nodal vectors sum_q w_q P_q dN_a/dX, (E, k, 3), of (E, q, 3, 3)."""
        return np.einsum("eq,eqij,eqaj->eai", self.weights, P, self.gradients, optimize=True)

    def element_hessian(self, C: np.ndarray) -> np.ndarray:
        """K_e (E, 3k, 3k), node-major, of the point tangents C (E, q, 3, 3, 3, 3) [i j k l]
        already multiplied by the weights."""
        E, q, k = self.gradients.shape[:3]
        G = self.gradients.reshape(E * q, k, 3)
        Cj = np.ascontiguousarray(C.reshape(E * q, 3, 3, 3, 3).transpose(0, 2, 1, 3, 4))
        T = G @ Cj.reshape(E * q, 3, 27)                              # (Eq, a, (i k l))
        K = T.reshape(E * q, k * 9, 3) @ np.swapaxes(G, 1, 2)         # (Eq, (a i k), b)
        K = K.reshape(E, q, k, 3, 3, k).sum(axis=1).transpose(0, 1, 2, 4, 3)
        return np.ascontiguousarray(K.reshape(E, 3 * k, 3 * k))


def det_second_derivative(F: np.ndarray) -> np.ndarray:
    """d2 det F / dF_ij dF_kl = eps_ikm eps_jln F_mn, (..., 3, 3, 3, 3)."""
    return np.einsum("ikm,jln,...mn->...ijkl", EPS, EPS, F, optimize=True)


def yeoh_dev_tangent(F: np.ndarray, weights: np.ndarray, c10, c20, c30) -> np.ndarray:
    """w d2W_dev/dF dF at every F (..., 3, 3), (..., 3, 3, 3, 3), by the float64 kernel
    ``kernels.hessian.dev_tangent_kernel`` (the P1 edge scheme's tangent)."""
    shape = F.shape[:-2]
    Ff = np.ascontiguousarray(F.reshape(-1, 3, 3))
    out = wp.zeros((len(Ff), 9, 9), dtype=wp.float64, device="cpu")
    wp.launch(kh.dev_tangent_kernel, dim=len(Ff),
              inputs=[wp.array(Ff, dtype=wp.mat33d, device="cpu"),
                      wp.array(np.ascontiguousarray(weights.ravel(), np.float64),
                               dtype=wp.float64, device="cpu"),
                      float(c10), float(c20), float(c30)],
              outputs=[out], device="cpu")
    return out.numpy().reshape(*shape, 3, 3, 3, 3)
