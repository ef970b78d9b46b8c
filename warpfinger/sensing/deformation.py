"""Deformation gradients of the elements at material points, for either element order.

F(xi) = sum_a x_a (dN_a/dX (xi))^T: the current node positions x_a of an element times the
rest gradients of its shape functions at reference coordinates xi
(:meth:`warpfinger.fem.elements.base.ElementFamily.rest_gradients`). For a 4-node tet
F is one value per element (Ds Dm^-1); for a 10-node tet it is linear in xi, so a stretch
or stress read from the nodes must say where in the element: the exporters and
``simulate`` use the points below.

- :data:`CENTROID`: on a straight-sided element (every built-in geometry, ``elevate``)
  F at the centroid is the element's volume mean of F (F is affine in xi, and the mean of
  an affine function over a tetrahedron is its value at the centroid).
- :data:`CORNERS`: the largest principal stretch sigma_max(F) is a norm of F, so convex
  in F, and F is affine in xi: its maximum over the element is at a corner, so
  the peak over the four corners is the element's peak.
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.elements import element_family

CENTROID = np.full((1, 3), 0.25)
"""Reference coordinates of the centroid, (1, 3)."""
CORNERS = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
"""Reference coordinates of the four corners, (4, 3)."""


def element_order(tets) -> int:
    """1 for 4-node tets (T, 4), 2 for 10-node ones (T, 10)."""
    k = int(np.shape(tets)[1])
    if k not in (4, 10):
        raise ValueError(f"tets with {k} nodes per element: 4 (linear) or 10 (quadratic)")
    return 1 if k == 4 else 2


class ElementGradients:
    """dN_a/dX of every element at fixed reference points, to read F from node positions.

    Args:
        rest_points: Rest node positions [m], (N, 3).
        tets: Elements, (T, 4) or (T, 10) (VTK node order, ``warpfinger.fem.elements``).
        xi: Reference coordinates of the points in every element, (q, 3).
    """

    def __init__(self, rest_points, tets, xi):
        self.tets = np.asarray(tets)
        family = element_family(element_order(self.tets))
        self.xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        self.gradients, _ = family.rest_gradients(
            np.asarray(rest_points, dtype=np.float64), self.tets, self.xi)   # (T, q, k, 3)

    def at(self, points) -> np.ndarray:
        """F at the reference points of every element, (T, q, 3, 3), at node ``points``."""
        x = np.asarray(points, dtype=np.float64)[self.tets]                   # (T, k, 3)
        return np.einsum("eai,eqaj->eqij", x, self.gradients)


def largest_stretch(F) -> np.ndarray:
    """sqrt(max eig(F^T F)) of each F, shape F.shape[:-2]."""
    F = np.asarray(F, dtype=np.float64)
    return np.sqrt(np.linalg.eigvalsh(np.swapaxes(F, -1, -2) @ F)[..., -1])
