"""Follower pressure on curved 6-node cavity faces: E = -p V(x) with V exact on them.

With faces wound out of the solid (into the cavity), the cavity volume is
V = -(1/3) sum_f int_f x . n dA, and on a 6-node face x(u, v) = sum_a N_a x_a is quadratic,
so x . (x_u x x_v) is a polynomial of degree 4, integrated exactly by Dunavant's 6-point
rule (``elements.p2.TRIANGLE_RULE_DEGREE_4``): E = (p/3) sum_f sum_q w_q x . (x_u x x_v).
The gradient on node a of a face is
(p/3) sum_q w_q [N_a (x_u x x_v) + N_a,u (x_v x x) + N_a,v (x x x_u)], whose sum over a
closed cavity is the follower load p n dA integrated with the quadratic shape functions;
the Hessian is its exact derivative (symmetric once summed over a closed cavity).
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
        """dE/dx per face node, (F, 6, 3)."""
        X, Xu, Xv = curved_face_integrals(x, self.faces)
        p = self.face_pressure(loads) / 3.0
        g = (np.einsum("q,qa,fqi->fai", _W, _N, np.cross(Xu, Xv))
             + np.einsum("q,qa,fqi->fai", _W, _NU, np.cross(Xv, X))
             + np.einsum("q,qa,fqi->fai", _W, _NV, np.cross(X, Xu)))
        return p[:, None, None] * g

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
        X, Xu, Xv = curved_face_integrals(x, self.faces)
        sX, sU, sV = _skew(X), _skew(Xu), _skew(Xv)                   # (F, q, 3, 3)
        W = _W[None, :, None, None, None, None]

        def outer(A, B):                                              # A_a B_b, (q, 6, 6)
            return A[:, :, None] * B[:, None, :]

        # d/dx_b of the node-a gradient (module docstring), per point: (F, q, a, b, 3, 3).
        H = (outer(_N, _NV)[None, :, :, :, None, None] * sU[:, :, None, None]
             - outer(_N, _NU)[None, :, :, :, None, None] * sV[:, :, None, None]
             + outer(_NU, _N)[None, :, :, :, None, None] * sV[:, :, None, None]
             - outer(_NU, _NV)[None, :, :, :, None, None] * sX[:, :, None, None]
             + outer(_NV, _NU)[None, :, :, :, None, None] * sX[:, :, None, None]
             - outer(_NV, _N)[None, :, :, :, None, None] * sU[:, :, None, None])
        p = self.face_pressure(loads) / 3.0
        K = p[:, None, None, None, None] * (W * H).sum(axis=1)         # (F, a, b, 3, 3)
        blocks = np.ascontiguousarray(K.transpose(0, 1, 3, 2, 4).reshape(len(p), 18, 18))
        return HessianBlocks(conn=self.faces, blocks=blocks)
