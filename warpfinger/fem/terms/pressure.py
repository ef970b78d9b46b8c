"""Follower pressure on the cavity walls: the closed cavity's potential E = -p V(x).

Faces are wound out of the solid, into the cavity, so V = -(1/6) sum_f x0 . (x1 x x2) and
E = (p / 6) sum_f x0 . (x1 x x2). The force is the per-face follower load of
``kernels.fem.pressure_force_kernel``: each node of face f gets -p a_f / 6,
a_f = (x1 - x0) x (x2 - x0), which sums to -dE/dx over a closed cavity (on an open surface
the load has no potential). The Hessian is the exact Jacobian of those forces, per face:
with e1 = x1 - x0, e2 = x2 - x0, da/dx1 = -[e2]_x, da/dx2 = [e1]_x, da/dx0 = [e2 - e1]_x,
and every node's row of face f is (p / 6) da/dx (9 x 9 per face; not symmetric face by
face, symmetric once summed over a closed cavity).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpfinger.fem import reference_numpy as rn
from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks, Loads


def _skew(v: np.ndarray) -> np.ndarray:
    """[v]_x, (..., 3, 3), with [v]_x w = v x w."""
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


class FollowerPressure(EnergyTerm):
    """Cavity pressure ``loads.pressure`` [Pa] per cavity on ``ref.faces``.

    Args:
        family: The element family (the faces are its boundary triangles' corners).
        ref: Host model data (``faces``, ``face_cavity``).
        model: The device model, for ``add_forces`` (optional).
    """

    name = "pressure"

    def __init__(self, family, ref: rn.ReferenceModel, model=None):
        self.family, self.ref, self.model = family, ref, model

    def face_pressure(self, loads: Loads) -> np.ndarray:
        """p of each face [Pa], (face_count,)."""
        ref = self.ref
        count = int(ref.face_cavity.max(initial=-1)) + 1
        return np.broadcast_to(np.asarray(loads.pressure, dtype=np.float64),
                               (count,))[ref.face_cavity]

    def energy(self, x, loads):
        if not len(self.ref.faces):
            return 0.0
        xf = x[self.ref.faces]
        triple = np.einsum("ij,ij->i", xf[:, 0], np.cross(xf[:, 1], xf[:, 2]))
        return float(np.dot(self.face_pressure(loads), triple)) / 6.0

    def gradient(self, x, loads):
        if not len(self.ref.faces):
            return np.zeros_like(x)
        return -rn.pressure_forces(self.ref, x, loads.pressure)

    def hessian(self, x, loads):
        ref = self.ref
        if not len(ref.faces):
            return None
        p = self.face_pressure(loads)
        xf = x[ref.faces]
        e1, e2 = xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0]
        da = np.stack([_skew(e2 - e1), -_skew(e2), _skew(e1)], axis=1)   # (F, 3 nodes, 3, 3)
        row = (p / 6.0)[:, None, None, None] * da                          # d(p a / 6)/dx_m
        blocks = np.broadcast_to(np.concatenate(list(np.moveaxis(row, 1, 0)), axis=-1)
                                 [:, None], (len(p), 3, 3, 9)).reshape(len(p), 9, 9)
        return HessianBlocks(conn=ref.faces, blocks=np.ascontiguousarray(blocks))

    def add_forces(self, state, control, f):
        from warpfinger.kernels import fem

        m = self.model
        if m is None or m.pressure_face_count == 0:
            return
        wp.launch(fem.pressure_force_kernel, dim=m.pressure_face_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.pressure_faces,
                          m.pressure_face_cavity, control.pressure],
                  outputs=[f], device=m.device)
