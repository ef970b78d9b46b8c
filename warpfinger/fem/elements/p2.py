"""The 10-node quadratic tetrahedron (P2): linear strain inside an element.

Nodes in VTK order (``VTK_QUADRATIC_TETRA``): corners 0-3, then the midpoints of the edges
(0,1), (1,2), (0,2), (0,3), (1,3), (2,3). With barycentric coordinates L_0 = 1 - xi_1 -
xi_2 - xi_3, L_i = xi_i, the shape functions are N_a = L_a (2 L_a - 1) at a corner and
N_m = 4 L_i L_j at the midpoint of edge (i, j). F is linear in xi, so a wall one element
thick can bend. The deviatoric energy is integrated with the 4-point rule of degree 2
(exact for the linearised stiffness of a straight-sided element, as C3D10 does).

Row-sum lumping of the consistent mass gives corners -m/20, so the lumped mass is HRZ
(Hinton, Rock & Zienkiewicz 1976): the consistent diagonal (corner m/70 . 1/V, edge
8 m/105 . 1/V, from int L^4 and int 16 L_i^2 L_j^2) scaled to the element mass, which gives
corners m/36 and edge nodes 4 m/27, all positive. Inversion and pass-through checks use
the eight linear sub-tetrahedra (``SUB_TETS``), and the boundary faces are 6-node triangles
(``face_nodes``), drawn and touched as four flat ones (``FACE_SUBTRIANGLES``).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.elements.base import ElementFamily

EDGES = ((0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3))
"""Corner pairs of the midpoint nodes 4..9 (VTK order)."""

GMSH_TO_VTK = (0, 1, 2, 3, 4, 5, 6, 7, 9, 8)
"""Column order that takes a gmsh ``tetra10`` (edges ..., (2,3), (1,3) last) to VTK's."""

# Corner tets, then the inner octahedron split along the diagonal 6-8 (m02-m13); each
# positively oriented when the parent is (checked in tests/test_p2.py).
SUB_TETS = np.array([[0, 4, 6, 7], [4, 1, 5, 8], [6, 5, 2, 9], [7, 8, 9, 3],
                     [6, 8, 4, 5], [6, 8, 5, 9], [6, 8, 9, 7], [6, 8, 7, 4]], dtype=np.int64)

# A 6-node triangle (corners 0, 1, 2, midpoints of (0,1), (1,2), (2,0)) as four flat ones,
# each wound like the parent.
FACE_SUBTRIANGLES = np.array([[0, 3, 5], [3, 1, 4], [5, 4, 2], [3, 4, 5]], dtype=np.int64)


def _edge_local(i: int, j: int) -> int:
    return 4 + EDGES.index((min(i, j), max(i, j)))


def _face(a: int, b: int, c: int) -> tuple:
    return (a, b, c, _edge_local(a, b), _edge_local(b, c), _edge_local(c, a))


class TetP2(ElementFamily):
    """Quadratic tetrahedron; ``tets`` (E, 10), corners first, positively oriented."""

    order = 2
    nodes_per_element = 10
    name = "tet-p2"
    face_nodes = tuple(_face(*f) for f in ((1, 2, 3), (0, 3, 2), (0, 1, 3), (0, 2, 1)))
    quadrature_degree = 2
    """Degree of the rule the energy terms use (``quadrature``)."""

    @classmethod
    def shape(cls, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        L = np.column_stack([1.0 - xi.sum(axis=1), xi])
        corner = L * (2.0 * L - 1.0)
        edge = np.column_stack([4.0 * L[:, i] * L[:, j] for i, j in EDGES])
        return np.concatenate([corner, edge], axis=1)

    @classmethod
    def shape_gradients(cls, xi):
        xi = np.atleast_2d(np.asarray(xi, dtype=np.float64))
        L = np.column_stack([1.0 - xi.sum(axis=1), xi])
        dL = np.array([[-1.0, -1.0, -1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        out = np.empty((len(xi), 10, 3))
        out[:, :4] = (4.0 * L - 1.0)[:, :, None] * dL[None]
        for m, (i, j) in enumerate(EDGES):
            out[:, 4 + m] = 4.0 * (L[:, i, None] * dL[j] + L[:, j, None] * dL[i])
        return out

    @classmethod
    def quadrature(cls, degree):
        """The 4-point rule of degree 2, or Keast's 11-point rule of degree 4 (one
        negative weight; used by tests for exact integrals of quadratic products)."""
        if degree <= 2:
            a, b = 0.5854101966249685, 0.1381966011250105
            pts = np.array([[b, b, b], [a, b, b], [b, a, b], [b, b, a]])
            return pts, np.full(4, 1.0 / 24.0)
        if degree <= 4:
            # Keast (1986), rule 6: 11 points, degree 4.
            pts, w = [[0.25, 0.25, 0.25]], [-0.01315555555555556]
            a, b = 0.0714285714285714285, 0.785714285714285714
            pts += [[a, a, a], [b, a, a], [a, b, a], [a, a, b]]
            w += [0.007622222222222222] * 4
            c, d = 0.399403576166799219, 0.100596423833200785
            for p in ((c, c, d), (c, d, c), (d, c, c), (c, d, d), (d, c, d), (d, d, c)):
                pts.append(list(p))
                w.append(0.02488888888888889)
            return np.array(pts), np.array(w)
        raise ValueError(f"TetP2.quadrature: degree {degree} not tabulated (<= 4)")

    @classmethod
    def lumped_mass(cls, points, cells, density):
        """HRZ lumping: corners rho V_e / 36, edge nodes 4 rho V_e / 27 (module docstring)."""
        from warpfinger.geometry.mesh import tet_volumes

        vol = tet_volumes(points, cells)
        share = np.concatenate([np.repeat(vol[:, None] / 36.0, 4, axis=1),
                                np.repeat(4.0 * vol[:, None] / 27.0, 6, axis=1)], axis=1)
        return np.bincount(cells.ravel(), weights=(density * share).ravel(),
                           minlength=len(points))

    @classmethod
    def boundary_triangles(cls, cells):
        """The 6-node boundary faces (F, 6), wound out of the body."""
        local = np.asarray(cls.face_nodes)
        faces = cells[:, local].reshape(-1, 6)
        key = np.sort(faces[:, :3], axis=1)
        _, inverse, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
        return faces[count[inverse.ravel()] == 1]

    @staticmethod
    def sub_tets(cells: np.ndarray) -> np.ndarray:
        """The eight linear sub-tetrahedra of every element, (8 E, 4), element-major."""
        return np.asarray(cells)[:, SUB_TETS].reshape(-1, 4)

    @staticmethod
    def flat_triangles(faces6: np.ndarray) -> np.ndarray:
        """6-node triangles (F, 6) as flat ones (4 F, 3), face-major, same winding."""
        return np.asarray(faces6)[:, FACE_SUBTRIANGLES].reshape(-1, 3)


TRIANGLE_RULE_DEGREE_4 = (
    np.array([[0.445948490915965, 0.445948490915965], [0.108103018168070, 0.445948490915965],
              [0.445948490915965, 0.108103018168070], [0.091576213509771, 0.091576213509771],
              [0.816847572980459, 0.091576213509771], [0.091576213509771, 0.816847572980459]]),
    0.5 * np.array([0.223381589678011] * 3 + [0.109951743655322] * 3))
"""Dunavant (1985) 6-point rule of degree 4 on the reference triangle (u, v >= 0,
u + v <= 1; the weights sum to its area 1/2): exact for the curved-face cavity volume,
whose integrand x . (x_u x x_v) is of degree 4 on a 6-node face."""


def triangle6_shape(uv: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N (q, 6), dN/du (q, 6), dN/dv (q, 6)) of the 6-node triangle at ``uv`` (q, 2);
    nodes: corners (0,0), (1,0), (0,1), then midpoints of (0,1), (1,2), (2,0)."""
    u, v = uv[:, 0], uv[:, 1]
    L = np.column_stack([1.0 - u - v, u, v])
    dLu, dLv = np.array([-1.0, 1.0, 0.0]), np.array([-1.0, 0.0, 1.0])
    pairs = ((0, 1), (1, 2), (2, 0))
    N = np.column_stack([L * (2 * L - 1)] + [4 * L[:, i] * L[:, j] for i, j in pairs])
    Nu = np.column_stack([(4 * L - 1) * dLu] + [4 * (dLu[i] * L[:, j] + L[:, i] * dLu[j])
                                                for i, j in pairs])
    Nv = np.column_stack([(4 * L - 1) * dLv] + [4 * (dLv[i] * L[:, j] + L[:, i] * dLv[j])
                                                for i, j in pairs])
    return N, Nu, Nv
