"""Follower pressure on curved 6-node cavity faces: E = -p V(x) with V exact on them.

With faces wound out of the solid (into the cavity), the cavity volume is
V = -(1/3) sum_f int_f x . n dA, and on a 6-node face x(u, v) = sum_a N_a x_a is quadratic,
so x . (x_u x x_v) is a polynomial of degree 4, integrated exactly by Dunavant's 6-point
rule (``elements.p2.TRIANGLE_RULE_DEGREE_4``): E = (p/3) sum_f sum_q w_q x . (x_u x x_v).
Over a closed cavity dV/dx_a = -int N_a n dA, so the gradient is assembled face by face as
the follower load p int_f N_a (x_u x x_v) du dv (degree 4, exact), as the P1 term does:
each face's resultant is then p times its curved area vector, and an open patch (an
imported mesh's pressure box) gets the follower load, which has no potential. The Hessian
is that load's exact Jacobian, per face
p int N_a (N_b,v [x_u]_x - N_b,u [x_v]_x) du dv (not symmetric face by face, symmetric
once summed over a closed cavity).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.elements.p2 import TRIANGLE_RULE_DEGREE_4, triangle6_shape
from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks, Loads
from warpfinger.fem.terms.pressure import _skew

_UV, _W = TRIANGLE_RULE_DEGREE_4
_N, _NU, _NV = triangle6_shape(_UV)                                   # (q, 6) each


def curved_face_integrals(x: np.ndarray, faces6: np.ndarray):
    """(x, x_u, x_v) at the rule's points, (F, q, 3) each."""
    xf = x[faces6]                                                    # (F, 6, 3)
    return (np.einsum("qa,fai->fqi", _N, xf), np.einsum("qa,fai->fqi", _NU, xf),
            np.einsum("qa,fai->fqi", _NV, xf))


def enclosed_volume6(x: np.ndarray, faces6: np.ndarray, labels: np.ndarray,
                     count: int) -> np.ndarray:
    """(1/3) sum_f int_f x . n dA of each labelled set of 6-node faces [m^3] (the signed
    volume they enclose, exact on curved faces)."""
    X, Xu, Xv = curved_face_integrals(x, faces6)
    per = np.einsum("q,fqi,fqi->f", _W, X, np.cross(Xu, Xv)) / 3.0
    return np.bincount(labels, weights=per, minlength=count)


def curved_area_vectors(x: np.ndarray, faces6: np.ndarray) -> np.ndarray:
    """int_f n dA of each 6-node face [m^2], (F, 3) (exact: the integrand is quadratic)."""
    _, Xu, Xv = curved_face_integrals(x, faces6)
    return np.einsum("q,fqi->fi", _W, np.cross(Xu, Xv))


class FollowerPressureCurved(EnergyTerm):
    """Cavity pressure ``loads.pressure`` [Pa] on 6-node faces.

    Args:
        family: The element family (P2).
        faces6: (F, 6) node indices, wound out of the solid.
        face_cavity: (F,) cavity id of each face.
    """

    name = "pressure-curved"

    def __init__(self, family, faces6: np.ndarray, face_cavity: np.ndarray):
        self.family = family
        self.faces = np.asarray(faces6, dtype=np.int64).reshape(-1, 6)
        self.face_cavity = np.asarray(face_cavity, dtype=np.int64).ravel()

    def face_pressure(self, loads: Loads) -> np.ndarray:
        count = int(self.face_cavity.max(initial=-1)) + 1
        return np.broadcast_to(np.asarray(loads.pressure, dtype=np.float64),
                               (count,))[self.face_cavity]

    def energy(self, x, loads):
        if not len(self.faces):
            return 0.0
        X, Xu, Xv = curved_face_integrals(x, self.faces)
        per = np.einsum("q,fqi,fqi->f", _W, X, np.cross(Xu, Xv))
        return float(np.dot(self.face_pressure(loads), per)) / 3.0

    def face_gradients(self, x, loads) -> np.ndarray:
        """dE/dx per face node, p int N_a (x_u x x_v), (F, 6, 3)."""
        _, Xu, Xv = curved_face_integrals(x, self.faces)
        g = np.einsum("q,qa,fqi->fai", _W, _N, np.cross(Xu, Xv))
        return self.face_pressure(loads)[:, None, None] * g

    def gradient(self, x, loads):
        out = np.zeros_like(x, dtype=np.float64)
        if not len(self.faces):
            return out
        g = self.face_gradients(x, loads).reshape(-1, 3)
        idx = self.faces.ravel()
        for c in range(3):
            out[:, c] = np.bincount(idx, weights=g[:, c], minlength=len(x))
        return out

    def hessian(self, x, loads):
        if not len(self.faces):
            return None
        _, Xu, Xv = curved_face_integrals(x, self.faces)
        sU, sV = _skew(Xu), _skew(Xv)                                 # (F, q, 3, 3)
        a_v = np.einsum("q,qa,qb->qab", _W, _N, _NV)
        a_u = np.einsum("q,qa,qb->qab", _W, _N, _NU)
        K = (np.einsum("qab,fqij->fabij", a_v, sU, optimize=True)
             - np.einsum("qab,fqij->fabij", a_u, sV, optimize=True))
        K *= self.face_pressure(loads)[:, None, None, None, None]
        blocks = np.ascontiguousarray(K.transpose(0, 1, 3, 2, 4).reshape(len(self.faces), 18, 18))
        return HessianBlocks(conn=self.faces, blocks=blocks)
