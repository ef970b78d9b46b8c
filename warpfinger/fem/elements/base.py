"""The interface of an element family: what a term, a probe or the mesh needs of it.

A family fixes the nodes of an element, its shape functions N_a(xi) on the reference
element (xi the reference coordinates, the unit tetrahedron xi_i >= 0, sum xi_i <= 1), a
quadrature rule exact to a stated polynomial degree, the lumped mass, the local node
lists of its boundary triangles, and how a material point is read from nodal values
(the interpolation weights N_a at the point's reference coordinates). Terms take the
family as an argument, so a higher-order family is one new file plus a registry line.
"""

from __future__ import annotations

import numpy as np


class ElementFamily:
    """One element family on tetrahedra (class attributes plus array methods).

    Attributes:
        order: Polynomial order of the shape functions (the registry key).
        nodes_per_element: k, the nodes of one element.
        name: Short name, e.g. ``"tet-p1"``.
        face_nodes: Local node indices of each boundary triangle of the element,
            (4, m), the first three the corners, wound out of the element.
    """

    order: int = 0
    nodes_per_element: int = 0
    name: str = "element"
    face_nodes: tuple = ()

    # --- reference element -------------------------------------------------------------

    @classmethod
    def shape(cls, xi: np.ndarray) -> np.ndarray:
        """N_a(xi), shape (q, k), at reference points ``xi`` (q, 3)."""
        raise NotImplementedError

    @classmethod
    def shape_gradients(cls, xi: np.ndarray) -> np.ndarray:
        """dN_a/dxi_j, shape (q, k, 3), at reference points ``xi`` (q, 3)."""
        raise NotImplementedError

    @classmethod
    def quadrature(cls, degree: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (q, 3), weights (q,)) on the reference tet, exact for polynomials of
        total degree <= ``degree``; the weights sum to the reference volume 1/6."""
        raise NotImplementedError

    # --- on a mesh ---------------------------------------------------------------------

    @classmethod
    def rest_gradients(cls, points: np.ndarray, cells: np.ndarray,
                       xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(dN_a/dX (E, q, k, 3) [1/m], det dX/dxi (E, q)) at reference points ``xi``."""
        dn = cls.shape_gradients(xi)                                 # (q, k, 3)
        jac = np.einsum("eki,qkj->eqij", points[cells], dn)          # dX_i / dxi_j
        inv = np.linalg.inv(jac)
        return np.einsum("qkj,eqji->eqki", dn, inv), np.linalg.det(jac)

    @classmethod
    def lumped_mass(cls, points: np.ndarray, cells: np.ndarray, density: float) -> np.ndarray:
        """Lumped nodal masses [kg], (node_count,): sum_e rho int_e N_a, row sums of the
        consistent mass (the family may override where those are not all positive)."""
        xi, w = cls.quadrature(cls.order)
        _, det = cls.rest_gradients(points, cells, xi)
        share = density * np.einsum("eq,q,qk->ek", det, w, cls.shape(xi))
        return np.bincount(cells.ravel(), weights=share.ravel(), minlength=len(points))

    @classmethod
    def boundary_triangles(cls, cells: np.ndarray) -> np.ndarray:
        """Triangles of the element faces that belong to one element only, (F, 3), in
        global node indices, wound out of the body (corner nodes)."""
        local = np.asarray(cls.face_nodes)[:, :3]
        tri = cells[:, local].reshape(-1, 3)
        key = np.sort(tri, axis=1)
        _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return tri[count[inverse.ravel()] == 1]

    @classmethod
    def interpolation_weights(cls, xi: np.ndarray) -> np.ndarray:
        """Weights (n, k) that read a nodal field at material points with reference
        coordinates ``xi`` (n, 3): u(X) = sum_a N_a(xi) u_a (probes, sensors, loads)."""
        return cls.shape(np.atleast_2d(xi))

    @classmethod
    def reference_coordinates(cls, points: np.ndarray, cells: np.ndarray, elems: np.ndarray,
                              material_points: np.ndarray) -> np.ndarray:
        """xi (n, 3) of material points inside elements ``elems`` (straight-sided: the
        affine map of the corner nodes)."""
        corner = points[cells[elems][:, :4]]
        jac = np.swapaxes(corner[:, 1:] - corner[:, :1], 1, 2)
        return np.linalg.solve(jac, (material_points - corner[:, 0])[..., None])[..., 0]
