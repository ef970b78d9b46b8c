"""Edge-based strain smoothing of linear tetrahedra (the deviatoric part).

A linear tet has one constant F, so a beam a few elements thick bends only by shearing
its elements: linear tets are stiff in bending even where the volume term does not lock
(the cantilever with 4 tets through its height deflects 84 % of beam theory). The
edge-based smoothed FEM (ES-FEM; Liu & Nguyen-Thoi, *Smoothed Finite Element Methods*,
CRC Press 2010, ch. 9 for tetrahedra) evaluates the energy on smoothing domains built on
the mesh edges instead of on the elements. Edge k = (a, b) owns, of every tet e that
contains it, the sub-volume V_e / 6 (a tet has six edges, so the domains tile the body),
and the smoothed deformation gradient over that domain is the volume average

    F_k = sum_{e ni k} w_ke F_e,   w_ke = (V_e / 6) / V_k,   V_k = sum_{e ni k} V_e / 6.

The deviatoric energy is E_dev = sum_k V_k W_dev(F_k), and since dF_k / dF_e = w_ke,

    dE_dev / dF_e = sum_{k in e} V_k w_ke P(F_k) = V_e * (1/6) sum_{k in e} P(F_k),

so a tet's forces are those of the ordinary element with P(F_e) replaced by the mean of
the smoothed stresses of its six edges. The volume term stays nodal (Bonet & Burton, see
``warpfinger.kernels.fem``): smoothing over edges does not remove volumetric locking, and
the nodal volume does not make the element softer in bending, so the two combine (a
"selective" edge / node scheme, as in Liu & Nguyen-Thoi for nearly incompressible solids).

Properties the tests check: under an affine motion every F_e is the same F, so F_k = F
(the patch test is passed exactly); a free body keeps exactly the six rigid zero modes
(a tet mesh has about seven edges per node, each a full strain sample: no spurious
modes); at rest the deviatoric energy is a convex quadratic form of the strain, so
Jensen's inequality makes the smoothed stiffness no larger than the element one (the
element-based stable time step stays safe).

Limitation, measured (docs/method.md): at large strain the pair leaves a single element's
shape too little stiffness. The nodal volume constrains only node-averaged volumes and the
smoothed deviator only edge-averaged shapes, so individual tets can collapse: on the 6 mm
finger ramped to 16 kPa the smallest element volume ratio fell to 0.10 at 12.5 kPa
(plain element: 0.46) and the stable step with it. Hence opt-in (``deviatoric = "edge"``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TET_EDGES = ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))
"""The six edges of a tet as pairs of its local node indices."""


@dataclass(frozen=True)
class EdgeDomains:
    """The edge smoothing domains of a tet mesh (host, float64).

    Attributes:
        edges: (D, 2) int64, node pairs (sorted).
        tet_edges: (E, 6) int64, the edge index of each tet's ``TET_EDGES``.
        weight: (E, 6), w_ke = (V_e / 6) / V_k.
        volume: (D,), V_k [m^3].
    """

    edges: np.ndarray
    tet_edges: np.ndarray
    weight: np.ndarray
    volume: np.ndarray

    @property
    def edge_count(self) -> int:
        return int(self.edges.shape[0])

    def average(self, per_tet: np.ndarray) -> np.ndarray:
        """sum_{e ni k} w_ke per_tet[e] over each edge: (E, ...) -> (D, ...), real."""
        flat = np.asarray(per_tet).reshape(per_tet.shape[0], -1)
        rows = self.tet_edges.ravel()
        vals = (flat[:, None, :] * self.weight[:, :, None]).reshape(-1, flat.shape[1])
        out = np.stack([np.bincount(rows, weights=vals[:, c], minlength=self.edge_count)
                        for c in range(flat.shape[1])], axis=1)
        return out.reshape((self.edge_count,) + per_tet.shape[1:])

    def spread(self, per_edge: np.ndarray) -> np.ndarray:
        """Mean over a tet's six edges: (D, ...) -> (E, ...)."""
        return per_edge[self.tet_edges].mean(axis=1)


def edge_domains(tets, rest_volume) -> EdgeDomains:
    """The :class:`EdgeDomains` of ``tets`` (E, 4) with rest volumes ``rest_volume`` (E,).

    Raises:
        ValueError: on shape mismatch or a non-positive volume.
    """
    tets = np.asarray(tets, dtype=np.int64)
    volume = np.asarray(rest_volume, dtype=np.float64)
    if tets.ndim != 2 or tets.shape[1] != 4 or volume.shape != (tets.shape[0],):
        raise ValueError(f"tets {tets.shape} and rest volumes {volume.shape} do not match")
    if volume.size and volume.min() <= 0:
        raise ValueError(f"tet {int(np.argmin(volume))} has non-positive rest volume")
    pairs = np.stack([np.sort(tets[:, [a, b]], axis=1) for a, b in TET_EDGES], axis=1)
    edges, inverse = np.unique(pairs.reshape(-1, 2), axis=0, return_inverse=True)
    tet_edges = inverse.reshape(tets.shape[0], 6)
    share = np.repeat(volume / 6.0, 6)
    v_k = np.bincount(tet_edges.ravel(), weights=share, minlength=len(edges))
    weight = share.reshape(-1, 6) / v_k[tet_edges]
    return EdgeDomains(edges=edges, tet_edges=tet_edges, weight=weight, volume=v_k)
