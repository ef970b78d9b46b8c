"""Gravity on the lumped masses: E = -sum_a m_a g . x_a, linear in x (no Hessian)."""

from __future__ import annotations

import numpy as np

from warpfinger.fem.terms.base import EnergyTerm


class Gravity(EnergyTerm):
    """Weight m_a g of each node.

    Args:
        family: The element family (its lumped mass gives ``mass``).
        mass: m_a [kg], (node_count,).
        gravity: g [m/s^2], (3,).
    """

    name = "gravity"
    linear = True

    def __init__(self, family, mass: np.ndarray, gravity):
        self.family = family
        self.mass = np.asarray(mass, dtype=np.float64)
        self.gravity = np.asarray(gravity, dtype=np.float64)

    def load_force(self, loads=None):
        return self.mass[:, None] * self.gravity[None, :]

    def energy(self, x, loads=None):
        return -float(np.sum(self.load_force(loads) * x))

    def gradient(self, x, loads=None):
        return -self.load_force(loads)
