"""The 4-node linear tetrahedron (P1): constant strain, barycentric shape functions.

N_0 = 1 - xi_1 - xi_2 - xi_3, N_i = xi_i; the gradients are constant, so F = Ds Dm^-1 is
one value per element, its rows dN_a/dX those of Dm^-1 (node 0: minus their sum), and a
one-point rule integrates the energy exactly. The lumped mass is rho V_e / 4 per node, and
a material point is read with its barycentric weights (``TetMesh.locator``).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.elements.base import ElementFamily

_GRADIENTS = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])


class TetP1(ElementFamily):
    """Linear tetrahedron; nodes in ``TetMesh.tets`` order, positively oriented."""

    order = 1
    nodes_per_element = 4
    name = "tet-p1"
    # Opposite node 0, 1, 2, 3, wound out of a positively oriented tet.
    face_nodes = ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1))

    @classmethod
    def shape(cls, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        return np.column_stack([1.0 - xi.sum(axis=1), xi])

    @classmethod
    def shape_gradients(cls, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        return np.broadcast_to(_GRADIENTS, (len(xi), 4, 3)).copy()

    @classmethod
    def quadrature(cls, degree):
        """Centroid rule (degree 1), or the 4-point rule of degree 2 (Keast 1986)."""
        if degree <= 1:
            return np.full((1, 3), 0.25), np.array([1.0 / 6.0])
        if degree == 2:
            a, b = 0.5854101966249685, 0.1381966011250105
            pts = np.array([[b, b, b], [a, b, b], [b, a, b], [b, b, a]])
            return pts, np.full(4, 1.0 / 24.0)
        raise ValueError(f"TetP1.quadrature: degree {degree} not tabulated (<= 2)")

    @staticmethod
    def shape_matrix_inverse(points: np.ndarray, cells: np.ndarray) -> np.ndarray:
        """Dm^-1 (E, 3, 3) [1/m]: Dm's columns are the rest edges X_i - X_0."""
        return np.linalg.inv(np.swapaxes(points[cells[:, 1:]] - points[cells[:, :1]], 1, 2))

    @staticmethod
    def gradients_from_dm_inv(dm_inv: np.ndarray) -> np.ndarray:
        """dN_a/dX (E, 4, 3) from Dm^-1: rows 1..3 are Dm^-1's rows, row 0 minus their sum."""
        return np.concatenate([-dm_inv.sum(axis=1, keepdims=True), dm_inv], axis=1)
