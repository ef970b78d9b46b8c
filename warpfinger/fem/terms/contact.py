"""Penalty self-contact (``warpfinger.fem.contact.ContactPenalty``) on the host, float64.

E_c = sum over pairs (s, t) of (k_s / 2) (delta - d_st)^2: every surface vertex s and every
admissible triangle t closer than the contact thickness delta (closest point
c = sum_i w_i x_i, d_st = |x_s - c|, n = (x_s - c) / d_st). Gradient: -k_s g n at s and
+k_s g w_i n at the triangle's nodes (g = delta - d_st), the gradient of the distance with
w held (the closest point is stationary). Hessian: the Gauss-Newton part
k_s (dd/dx)(dd/dx)^T, dd/dx = (n, -w_0 n, -w_1 n, -w_2 n), the curvature of the distance
dropped, which keeps the matrix positive semi-definite (the static solver's tangent).
The vertices come from the device broad phase; their Verlet lists are tested again in
float64 (``pairs``). ``max_step`` bounds a Newton step so that no vertex crosses its
nearest triangle (a penalty acts only inside the thickness).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks


def closest_weights(p, a, b, c):
    """Barycentric weights (P, 3) of the points of triangles abc closest to p, float64.

    The Voronoi-region walk of ``kernels.contact.triangle_closest_weights`` (Ericson 2005,
    5.1.5) over arrays (P, 3): vertices, then edges, then the face, first match wins.
    """
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("ij,ij->i", ab, ap), np.einsum("ij,ij->i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("ij,ij->i", ab, bp), np.einsum("ij,ij->i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("ij,ij->i", ab, cp), np.einsum("ij,ij->i", ac, cp)
    vc, vb, va = d1 * d4 - d3 * d2, d5 * d2 - d1 * d6, d3 * d6 - d5 * d4
    with np.errstate(divide="ignore", invalid="ignore"):
        v_ab = d1 / (d1 - d3)
        w_ac = d2 / (d2 - d6)
        w_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        denom = 1.0 / (va + vb + vc)
    v_f, w_f = vb * denom, vc * denom
    one, zero = np.ones_like(d1), np.zeros_like(d1)
    cases = [
        ((d1 <= 0) & (d2 <= 0), (one, zero, zero)),
        ((d3 >= 0) & (d4 <= d3), (zero, one, zero)),
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), (1 - v_ab, v_ab, zero)),
        ((d6 >= 0) & (d5 <= d6), (zero, zero, one)),
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), (1 - w_ac, zero, w_ac)),
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), (zero, 1 - w_bc, w_bc)),
    ]
    w = np.stack([1 - v_f - w_f, v_f, w_f], axis=1)
    taken = np.zeros(len(d1), dtype=bool)
    for mask, value in cases:
        use = mask & ~taken
        w[use] = np.stack(value, axis=1)[use]
        taken |= use
    return w


class Contact(EnergyTerm):
    """Wraps a :class:`~warpfinger.fem.contact.ContactPenalty` of ``model``.

    Args:
        family: The element family (contact acts on its boundary triangles).
        penalty: The ``ContactPenalty`` (broad phase, stiffnesses, thickness).
        model: Its model (a scratch state carries host positions to the device).
    """

    name = "contact"

    def __init__(self, family, penalty, model):
        self.family, self.penalty, self.model = family, penalty, model
        self.node_count = model.node_count
        self._pair_cache = None
        self._surface_index = None  # model node -> surface vertex, for the pairs
        self._scratch = model.state()

    def pairs(self, x):
        """(vertex, triangle nodes, weights, k, g = delta - d, n) of the pairs at ``x``."""
        key = x.tobytes()
        if self._pair_cache is not None and self._pair_cache[0] == key:
            return self._pair_cache[1]
        self._scratch.set_positions(x)
        c = self.penalty
        # Vertices a little beyond the thickness too: whether a vertex touches is decided
        # in float64 below (a float32 test at the skin's edge flipped pairs in and out).
        s, tri, _, k = c.pairs(self._scratch, reach=c.thickness * (1.0 + 1e-3))
        # The vertices near a triangle, from the device; every triangle of their Verlet
        # lists is tested again in float64, and each one closer than the thickness is a
        # pair (the energy sums over them all, so it is C1: a minimum over the candidates,
        # one triangle per vertex, has a kink wherever two triangles are equally near, as
        # in the dent a pressed vertex makes; Newton's line search stalled there).
        w = np.zeros((0, 3))
        if len(s):
            if self._surface_index is None:
                self._surface_index = np.full(self.node_count, -1, dtype=np.int64)
                self._surface_index[c.surface_nodes] = np.arange(c.vertex_count)
            where = self._surface_index[s]
            cand = c._candidates.numpy()[where]                       # (P, width) tris
            count = c._count.numpy()[where]
            pair, col = np.nonzero(np.arange(cand.shape[1])[None, :] < count[:, None])
            ctri = c.surface_nodes[c.surface_tris[cand[pair, col]]].astype(np.int64)
            cw = closest_weights(x[s[pair]], x[ctri[:, 0]], x[ctri[:, 1]], x[ctri[:, 2]])
            cd = np.linalg.norm(x[s[pair]] - np.einsum("pi,pij->pj", cw, x[ctri]), axis=1)
            near = cd < c.thickness
            s, tri, k, w = s[pair[near]], ctri[near], k[pair[near]], cw[near]
        diff = x[s] - np.einsum("pi,pij->pj", w, x[tri])
        d = np.linalg.norm(diff, axis=1)
        n = diff / np.where(d > 1e-15, d, 1.0)[:, None]
        gap = np.maximum(self.penalty.thickness - d, 0.0)
        out = (s, tri, w, k, gap, n)
        self._pair_cache = (key, out)
        return out

    def max_step(self, x, step) -> float:
        """Largest alpha <= 1 that moves no surface vertex through a triangle.

        A penalty acts only inside the contact thickness, so one Newton step (or the
        implicit solver's predictor) can carry a wall through its neighbour (VALIDATION.md).
        For each surface vertex s and every admissible triangle within reach of the step
        (at distance d, closest point c = sum w_i x_i, normal n = (x_s - c) / d), the step
        closes the pair by m = -(dx_s - sum w_i dx_i) . n; alpha m <= 0.9 d keeps s on its
        side (``ContactPenalty.step_limit``). Every triangle in reach counts, not only the
        nearest, which for a body moving as a whole is often one of its own. Not an exact
        continuous collision test: the approach is linearised along the current normal.
        """
        nodes = self.penalty.surface_nodes
        reach = float(np.linalg.norm(step[nodes], axis=1).max()) * 2.0
        if reach <= 0.0:
            return 1.0
        self._scratch.set_positions(x)
        return self.penalty.step_limit(self._scratch, step, reach + self.penalty.thickness)

    def energy(self, x, loads=None):
        s, tri, w, k, gap, n = self.pairs(x)
        return float(np.sum(0.5 * k * gap * gap))

    def gradient(self, x, loads=None):
        s, tri, w, k, gap, n = self.pairs(x)
        fs = (k * gap)[:, None] * n
        g = np.zeros_like(x)
        np.add.at(g, s, -fs)
        for i in range(3):
            np.add.at(g, tri[:, i], w[:, i, None] * fs)
        return g

    def hessian(self, x, loads=None):
        s, tri, w, k, gap, n = self.pairs(x)
        g = np.concatenate([np.ones((len(s), 1)), -w], axis=1)            # (P, 4)
        blocks = (k[:, None, None, None, None] * g[:, :, None, None, None]
                  * n[:, None, :, None, None] * g[:, None, None, :, None]
                  * n[:, None, None, None, :]).reshape(len(s), 12, 12)
        conn = np.concatenate([s[:, None], tri], axis=1)
        return HessianBlocks(conn=conn, blocks=blocks, fixed_pattern=False)

    def add_forces(self, state, control, f):
        self.penalty.add_forces(state, f)

    def limit_dt(self, state, dt):
        return self.penalty.limit_dt(state, dt)
