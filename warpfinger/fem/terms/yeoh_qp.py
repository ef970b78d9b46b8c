"""Deviatoric Yeoh energy integrated at quadrature points: E = sum_e sum_q w_q W_dev(F_q).

The term of element families whose strain varies inside an element (P2, 4-point rule of
degree 2): gradient sum_q w_q P_dev(F_q) dN_a/dX, Hessian sum_q w_q dN_a/dX_j
d2W/dF_ij dF_kl dN_b/dX_l (``warpfinger.fem.terms.quadrature``). W_dev and P_dev are those
of the P1 term (``yeoh_dev_density``, ``reference_numpy.yeoh_dev_pk1``).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem import reference_numpy as rn
from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks
from warpfinger.fem.terms.quadrature import QuadraturePoints, yeoh_dev_tangent
from warpfinger.fem.terms.yeoh import yeoh_dev_density


class YeohDeviatoricQP(EnergyTerm):
    """Deviatoric Yeoh energy over ``family`` at the rule's points.

    Args:
        family: The element family (any; used for P2).
        qp: Its :class:`QuadraturePoints` on the mesh.
        c10, c20, c30: Yeoh coefficients [Pa].
    """

    name = "yeoh-qp"

    def __init__(self, family, qp: QuadraturePoints, c10: float, c20: float, c30: float):
        self.family, self.qp = family, qp
        self.c = (float(c10), float(c20), float(c30))
        self.node_count = int(qp.cells.max(initial=-1)) + 1

    def energy(self, x, loads=None):
        F = self.qp.deformation_gradients(x)
        return float(np.sum(self.qp.weights * yeoh_dev_density(F, *self.c)))

    def gradient(self, x, loads=None):
        F = self.qp.deformation_gradients(x)
        per = self.qp.nodal_from_stress(rn.yeoh_dev_pk1(F, *self.c))
        return self.qp.scatter(per, len(x))

    def hessian(self, x, loads=None):
        F = self.qp.deformation_gradients(x)
        C = yeoh_dev_tangent(F, self.qp.weights, *self.c)
        return HessianBlocks(conn=self.qp.cells, blocks=self.qp.element_hessian(C))
