"""The gaps between a PneuNet's chambers: which wall nodes face each other, how open they are.

Gap i lies between the distal wall of chamber i (its outer face at x = x_i + n) and the
proximal wall of chamber i + 1 (outer face at x = x_{i+1}), above the pathway roof. The
grid mesher puts nodes at the same (y, z) on both faces, so each node of one face has a
partner across the gap. The opening of a pair is its separation along the current gap
direction (see :meth:`GapPairs.openings`); walls touch when the smallest opening of a
gap reaches zero and have passed through each other when it is negative. Pairs at equal
rest (y, z) are where the facing walls meet first when they bulge symmetrically; an
off-pair touch is missed by at most the in-plane mesh spacing times the wall slope.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpfinger.geometry.boxes import chamber_count


@dataclass(frozen=True, eq=False)
class GapPairs:
    """Facing node pairs of every gap.

    Attributes:
        a: Node on the proximal face of each pair (distal wall of chamber i), (P,) int.
        b: Its partner on the distal face (proximal wall of chamber i + 1), (P,) int.
        gap: Gap index i of each pair, (P,) int.
        gap_count: Number of gaps (chamber count - 1).
        rest_width: Rest gap width d [m].
    """

    a: np.ndarray
    b: np.ndarray
    gap: np.ndarray
    gap_count: int
    rest_width: float

    def openings(self, positions: np.ndarray) -> np.ndarray:
        """Smallest signed opening of each gap [m], shape (gap_count,).

        The opening of a pair is ``(x_b - x_a) . e`` where ``e`` is the current unit
        vector from the midpoint of face a's pairs to the midpoint of face b's pairs of
        the same gap: positive while the faces are apart, negative once a has passed b.
        """
        xa, xb = positions[self.a], positions[self.b]
        out = np.empty(self.gap_count)
        for g in range(self.gap_count):
            sel = self.gap == g
            e = xb[sel].mean(axis=0) - xa[sel].mean(axis=0)
            e /= np.linalg.norm(e)
            out[g] = ((xb[sel] - xa[sel]) @ e).min()
        return out


def gap_pairs(geometry, points: np.ndarray) -> GapPairs:
    """Facing node pairs of a PneuNet mesh built by :mod:`warpfinger.geometry.mesher`."""
    g = geometry
    c = chamber_count(g.chambered_length, g.chamber_length, g.gap)
    z_floor = g.bottom + g.pathway_height + g.wall
    tol = 1e-9
    a_all, b_all, gap_all = [], [], []
    for i in range(c - 1):
        xa = g.fixed_length + i * (g.chamber_length + g.gap) + g.chamber_length
        xb = xa + g.gap
        face_a = np.flatnonzero((np.abs(points[:, 0] - xa) < tol) & (points[:, 2] > z_floor + tol))
        face_b = np.flatnonzero((np.abs(points[:, 0] - xb) < tol) & (points[:, 2] > z_floor + tol))
        key_b = {(round(points[n, 1] * 1e9), round(points[n, 2] * 1e9)): n for n in face_b}
        for n in face_a:
            partner = key_b.get((round(points[n, 1] * 1e9), round(points[n, 2] * 1e9)))
            if partner is not None:
                a_all.append(n)
                b_all.append(partner)
                gap_all.append(i)
    return GapPairs(a=np.array(a_all, dtype=np.int64), b=np.array(b_all, dtype=np.int64),
                    gap=np.array(gap_all, dtype=np.int64), gap_count=c - 1, rest_width=g.gap)
