"""Inertia of one implicit time step: E = w/2 |x - x~|_M^2 over the lumped masses.

An implicit step of a one-step or two-step method (backward Euler, BDF2) on
M x'' = f(x) - alpha M x' writes the new velocity as v = (x - x^) / c, with x^ a
combination of past positions and c the method's effective step (h for backward Euler,
2h/3 for BDF2 at a constant step), and the new acceleration as a = (v - v^) / c. The
equations of motion at the new positions are then the stationarity conditions of

    E(x) = (1 + alpha c) / (2 c^2) |x - x~|_M^2 + Pi(x),
    x~ = (x^ + c v^ + alpha c x^) / (1 + alpha c),   |u|_M^2 = sum_a m_a |u_a|^2,

Pi the total potential of the other terms: the gradient of the first part,
w M (x - x~) with w = (1 + alpha c) / c^2, is M (x - x^ - c v^) / c^2 + alpha M (x - x^) / c
= M a + alpha M v. This term is that first part (the step's inertia and the
mass-proportional damping); its Hessian w M is diagonal.
"""

from __future__ import annotations

import numpy as np

from warpfinger.fem.terms.base import EnergyTerm, HessianBlocks


class Inertia(EnergyTerm):
    """w/2 sum_a m_a |x_a - x~_a|^2 for the current step (:meth:`set_step`).

    Args:
        family: The element family (its lumped mass gives ``mass``).
        mass: Lumped node masses m_a [kg], (node_count,).
    """

    name = "inertia"

    def __init__(self, family, mass: np.ndarray):
        self.family = family
        self.mass = np.asarray(mass, dtype=np.float64)
        self.weight = 0.0
        """w [1/s^2]: (1 + alpha c) / c^2."""
        self.target = np.zeros((len(self.mass), 3))
        """x~ [m], (node_count, 3)."""
        self._conn = np.arange(len(self.mass))[:, None]

    def set_step(self, c: float, predicted: np.ndarray, *, damping: float = 0.0,
                 anchor: np.ndarray | None = None) -> None:
        """Set the step: effective step ``c`` [s], predictor x^ + c v^ ``predicted`` [m]
        and, with mass-proportional damping rate ``damping`` alpha [1/s], the positions
        ``anchor`` x^ [m] from which the new velocity is (x - x^) / c."""
        if c <= 0.0:
            raise ValueError(f"inertia step c = {c!r}: must be > 0")
        ac = damping * c
        self.weight = (1.0 + ac) / c ** 2
        predicted = np.asarray(predicted, dtype=np.float64)
        if ac:
            self.target = (predicted + ac * np.asarray(anchor, dtype=np.float64)) / (1.0 + ac)
        else:
            self.target = predicted.copy()

    def energy(self, x, loads=None):
        d = x - self.target
        return 0.5 * self.weight * float(np.sum(self.mass * np.einsum("ij,ij->i", d, d)))

    def gradient(self, x, loads=None):
        return (self.weight * self.mass)[:, None] * (x - self.target)

    def hessian(self, x, loads=None):
        blocks = (self.weight * self.mass)[:, None, None] * np.eye(3)[None]
        return HessianBlocks(conn=self._conn, blocks=blocks)
