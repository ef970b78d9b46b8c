"""The bend sensors' films as bars (``warpfinger.fem.substrate``): E = sum_b k_b/2 (L - L0)^2.

With n = (x_c - x_a) / L and T = k_b (L - L0), the gradient is T n at c (minus at a) and the
bar block is H = k_b n n^T + (T / L)(I - n n^T), the 6 x 6 Hessian [[H, -H], [-H, H]]
(``warpfinger.kernels.substrate``).
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks


class Substrate(EnergyTerm):
    """Wraps a :class:`warpfinger.fem.substrate.SubstrateStrip` (its bars and stiffnesses)."""

    name = "substrate"

    def __init__(self, family, strip):
        self.family, self.strip = family, strip
        self.bars = np.asarray(strip.bars, dtype=np.int64)

    def _geometry(self, x):
        d = x[self.bars[:, 1]] - x[self.bars[:, 0]]
        length = np.linalg.norm(d, axis=1)
        return d / length[:, None], length

    def energy(self, x, loads=None):
        _, length = self._geometry(x)
        return float(0.5 * np.sum(self.strip.stiffness * (length - self.strip.rest_length) ** 2))

    def gradient(self, x, loads=None):
        n, length = self._geometry(x)
        t = (self.strip.stiffness * (length - self.strip.rest_length))[:, None] * n
        g = np.zeros_like(x)
        np.add.at(g, self.bars[:, 1], t)
        np.add.at(g, self.bars[:, 0], -t)
        return g

    def hessian(self, x, loads=None):
        n, length = self._geometry(x)
        k = self.strip.stiffness
        tension = k * (length - self.strip.rest_length)
        nn = n[:, :, None] * n[:, None, :]
        H = k[:, None, None] * nn + (tension / length)[:, None, None] * (np.eye(3) - nn)
        blocks = np.concatenate(
            [np.concatenate([H, -H], axis=2), np.concatenate([-H, H], axis=2)], axis=1)
        return HessianBlocks(conn=self.bars, blocks=blocks)

    def add_forces(self, state, control, f):
        self.strip.add_forces(state, f)

    def limit_dt(self, state, dt):
        return self.strip.limit_dt(state, dt)
