"""Material points read every frame: the tip, the paper's points, the bottom centre line.

All lie on the bottom centre line of the rest body (y at mid-width, z at the bottom
face), in the finger frame (:mod:`warpfinger.geometry.frame`, docs/geometry.md): x from
the clamped end (0) to the tip (L).
Each point is located once in the rest mesh (element and interpolation weights, the
element's shape functions at the point: barycentric for 4-node tets, the ten quadratic
ones for 10-node tets; ``TetMesh.locator``), so it is read at any frame as the weighted
sum of its element's node positions, x(X) = sum_a N_a(X) x_a.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

from warpfinger.geometry.frame import PAPER_POINT_COUNT, finger_frame


@dataclass(frozen=True, kw_only=True, eq=False)
class Probes:
    """Located material points of one mesh.

    Attributes:
        length: Finger length L [m] (largest rest x).
        clamp_length: Clamped length k [m]; the free length is L - k.
        tip: Rest position of the tip marker (L, W/2, 0) [m], shape (3,).
        paper_points: Rest positions of points 1-6, x_j = k + (j - 1)(L - k)/5 [m], (6, 3).
        line_s: Rest x of the bottom-line samples [m], shape (M,).
        line: Rest positions of the bottom-line samples [m], shape (M, 3).
        elems: Element of each located point (tip, paper points, line), (1 + 6 + M,).
        weights: Shape functions N_a of that element at the point, (1 + 6 + M, k), k the
            nodes per element (4 or 10).
        tets: The mesh's elements, (T, k).
    """

    length: float
    clamp_length: float
    tip: np.ndarray
    paper_points: np.ndarray
    line_s: np.ndarray
    line: np.ndarray
    elems: np.ndarray
    weights: np.ndarray
    tets: np.ndarray

    def read(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(tip (3,), paper points (6, 3), bottom line (M, 3)) at node ``positions`` (V, 3)."""
        at = np.einsum("nik,ni->nk", positions[self.tets[self.elems]], self.weights)
        return at[0], at[1:1 + PAPER_POINT_COUNT], at[1 + PAPER_POINT_COUNT:]


def bottom_line_frame(scene, mesh) -> tuple[float, float, float, float]:
    """(L, y_mid, z_bottom, k) of a mesh in the finger frame [m]
    (:func:`warpfinger.geometry.frame.finger_frame`)."""
    f = finger_frame(scene, mesh)
    return f.length, f.y_mid, f.z_bottom, f.clamp_length


def make_probes(scene, mesh) -> Probes:
    """Locate the tip, the paper's points and the bottom line (``[output]`` spacing)."""
    frame = finger_frame(scene, mesh)
    length, y_mid, z0, k = frame.length, frame.y_mid, frame.z_bottom, frame.clamp_length
    samples = max(2, math.ceil(length / scene.output.bottom_line_spacing - 1e-9) + 1)
    line_s = np.linspace(0.0, length, samples)
    xs = np.concatenate(([length], frame.paper_points_x(), line_s))
    pts = np.column_stack((xs, np.full_like(xs, y_mid), np.full_like(xs, z0)))
    elems, weights = mesh.locator().locate(pts)
    return Probes(length=length, clamp_length=k, tip=pts[0], paper_points=pts[1:7],
                  line_s=line_s, line=pts[7:], elems=elems, weights=weights, tets=mesh.tets)


def tip_face_weights(mesh) -> tuple[np.ndarray, np.ndarray]:
    """Nodes of the end face x = L and their area shares (sum 1), for a tip load.

    The consistent nodal load of a uniform traction t on the face, f_a = t int N_a dA,
    divided by its total t A, so a force F spread uniformly over the face is the nodal
    load F * weight. Linear tets: each boundary triangle on the end face gives a third
    of its area to each of its nodes. Quadratic tets: each flat 6-node face gives its
    corners 0 and its edge nodes a third of its area (int N_a dA over a triangle of
    area A: 0 for a corner's L (2 L - 1), A / 3 for an edge's 4 L_i L_j).
    """
    p = mesh.points
    length = p[:, 0].max()
    if mesh.order == 1:
        tri = mesh.surface_faces
    else:
        from warpfinger.fem.elements.p2 import TetP2

        tri = TetP2.boundary_triangles(np.asarray(mesh.tets))     # (F, 6)
    tri = tri[np.all(np.abs(p[tri, 0] - length) <= 1e-9 * length, axis=1)]
    area = 0.5 * np.linalg.norm(np.cross(p[tri[:, 1]] - p[tri[:, 0]], p[tri[:, 2]] - p[tri[:, 0]]),
                                axis=1)
    if mesh.order == 1:
        share = np.bincount(tri.ravel(), weights=np.repeat(area / 3.0, 3), minlength=len(p))
    else:
        share = np.bincount(tri[:, 3:].ravel(), weights=np.repeat(area / 3.0, 3),
                            minlength=len(p))
    nodes = np.flatnonzero(share > 0)
    return nodes.astype(np.int32), share[nodes] / share[nodes].sum()
