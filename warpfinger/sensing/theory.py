"""Euler-Bernoulli weights that give the tip deflection from a few sensors.

Small-deflection cantilever clamped at s = 0 (the clamp edge, rest x = k) with free
length L_f; w(s) is the transverse deflection, kappa = w'' the curvature. Two exact
relations make the tip a weighted sum of sensor readings (docs/paper.md, "Beam theory"):

- ``EI w'''' = q``: the fourth difference over five equally spaced points is
  ``h^4 q / EI``, so ``w_tip = -w_{n-4} + 4 w_{n-3} - 6 w_{n-2} + 4 w_{n-1} + h^4 q/EI``.
- ``w(L_f) = integral_0^L_f (L_f - s) kappa(s) ds`` (from w(0) = w'(0) = 0). Taking
  kappa piecewise linear between the sensors gives one weight per sensor, exact for
  every load whose curvature is piecewise linear with kinks only at sensor sites.

Each formula is a :class:`TipFormula`: positions, weights, the coefficient of a load
term the sensors cannot see, and notes naming what else the sensor set does not see
(the curvature at the clamp edge, for one). All positions are measured from the clamp
edge along the rest bottom line [m]. The closed-form beam solutions at the end are the
references the tests (and the synthetic runs) use.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpfinger.errors import WarpfingerError

__all__ = ["TheoryError", "TipFormula", "fd_deflection_formula", "fd_curvature_formula",
           "curvature_formula", "deflection_formula", "beam_point_load", "beam_uniform_load",
           "beam_linear_load", "tip_deflection"]

ROOT_RULES = ("extrapolate", "constant", "drop", "measured")


class TheoryError(WarpfingerError):
    """Sensor positions or options for which a theory formula does not exist."""


@dataclass(frozen=True)
class TipFormula:
    """Tip deflection as a weighted sum of sensor readings, plus a load term.

    ``w_tip = sum_i weights[i] * reading_i + load_coefficient * q / EI``.

    Attributes:
        kind: ``"deflection"`` (readings in m) or ``"curvature"`` (readings in 1/m).
        positions: Sensor positions from the clamp edge [m], shape (N,).
        weights: Weight of each reading, shape (N,): dimensionless for deflection,
            [m^2] for curvature.
        load_coefficient: Coefficient of the uniform load term q/EI [m^4]
            (q/EI in 1/m^3); the sensors cannot see it. Zero when the formula has none.
        unseen: What this sensor set does not see and the formula assumes instead.
    """

    kind: str
    positions: np.ndarray
    weights: np.ndarray
    load_coefficient: float
    unseen: tuple[str, ...]

    def predict(self, readings, q_over_ei: float = 0.0) -> np.ndarray:
        """Tip deflection [m] from readings of shape (..., N)."""
        return np.asarray(readings, dtype=np.float64) @ self.weights + \
            self.load_coefficient * q_over_ei


# --- Finite-difference forms (equally spaced points, docs/paper.md) -------------------------

def fd_deflection_formula(free_length: float, intervals: int = 5) -> TipFormula:
    """The paper's backward fourth difference: tip from the four points before it.

    Nodes s_j = j h, h = L_f / n, j = 0..n (0 the clamp edge, n the tip). ``EI w'''' = q``
    gives ``w_{n-4} - 4 w_{n-3} + 6 w_{n-2} - 4 w_{n-1} + w_n = h^4 q / EI``. Exact for any
    deflection that is a polynomial of degree <= 4 on [s_{n-4}, L_f] (uniform and tip loads).

    Args:
        free_length: L_f [m].
        intervals: n >= 5, so that the four points are sensors, not the clamp.

    Returns:
        Weights (-1, 4, -6, 4) on the points j = n-4..n-1 and load coefficient h^4.
    """
    if intervals < 5:
        raise TheoryError(f"intervals = {intervals}: the fourth difference needs >= 5")
    h = free_length / intervals
    positions = h * np.arange(intervals - 4, intervals, dtype=np.float64)
    return TipFormula(kind="deflection", positions=positions,
                      weights=np.array([-1.0, 4.0, -6.0, 4.0]), load_coefficient=h ** 4,
                      unseen=("the load term h^4 q / EI (no deflection sensor sees q)",))


def fd_curvature_formula(free_length: float, intervals: int = 5,
                         root: str = "extrapolate") -> TipFormula:
    """Tip from curvatures at the interior points by discrete double integration.

    With ``kappa_j h^2 = w_{j-1} - 2 w_j + w_{j+1}``, the clamp (w_0 = 0, ghost node
    w_{-1} = w_1 for zero slope) and summing twice:
    ``w_n = h^2 (n kappa_0 / 2 + sum_{j=1}^{n-1} (n - j) kappa_j)``, the trapezoid rule of
    ``integral (L_f - s) kappa ds``. The curvature kappa_0 at the clamp edge is not a
    sensor of the paper's set: ``root="extrapolate"`` closes it with the load term,
    ``kappa_0 = 2 kappa_1 - kappa_2 + h^2 q / EI`` (from ``EI kappa'' = q``).

    Args:
        free_length: L_f [m].
        intervals: n >= 3; the sensors are the points j = 1..n-1.
        root: ``extrapolate`` (as above), ``drop`` (kappa_0 taken as 0: O(h) accurate),
            or ``measured`` (a sensor at the clamp edge, j = 0).
    """
    if intervals < 3:
        raise TheoryError(f"intervals = {intervals}: needs >= 3")
    if root not in ("extrapolate", "drop", "measured"):
        raise TheoryError(f"root = {root!r}: must be 'extrapolate', 'drop' or 'measured'")
    n, h = intervals, free_length / intervals
    j = np.arange(1, n, dtype=np.float64)
    weights = h * h * (n - j)
    root_weight = h * h * n / 2.0
    load, unseen = 0.0, ()
    if root == "measured":
        weights = np.concatenate(([root_weight], weights))
        j = np.concatenate(([0.0], j))
    elif root == "extrapolate":
        weights[0] += 2.0 * root_weight
        weights[1] -= root_weight
        load = root_weight * h * h
        unseen = ("curvature at the clamp edge: extrapolated as 2 k1 - k2 + h^2 q/EI",)
    else:
        unseen = ("curvature at the clamp edge: dropped (O(h) error)",)
    return TipFormula(kind="curvature", positions=h * j, weights=weights,
                      load_coefficient=load, unseen=unseen)


# --- Any sensor positions ---------------------------------------------------------------

def _check_positions(positions, free_length: float, allow_root: bool) -> np.ndarray:
    p = np.asarray(positions, dtype=np.float64).ravel()
    if p.size == 0:
        raise TheoryError("no sensor positions given")
    if not np.all(np.isfinite(p)) or np.any(np.diff(p) <= 0):
        raise TheoryError(f"sensor positions {p.tolist()} must be finite and strictly increasing")
    lo_ok = p[0] >= 0.0 if allow_root else p[0] > 0.0
    if not lo_ok or p[-1] > free_length:
        raise TheoryError(f"sensor positions must lie in ({'[' if allow_root else '('}0, "
                          f"{free_length}] m of the free length; got {p.tolist()}")
    return p


def _hat_weights(nodes: np.ndarray, free_length: float) -> np.ndarray:
    """integral_0^L (L - s) phi_i(s) ds for the hat functions phi_i on ``nodes``.

    On a left interval of length d: (L - t_i) d / 2 + d^2 / 6; on a right interval:
    (L - t_i) d / 2 - d^2 / 6 (exact: the integrand is a quadratic).
    """
    d = np.diff(nodes)
    rest = free_length - nodes
    w = np.zeros_like(nodes)
    w[1:] += rest[1:] * d / 2.0 + d * d / 6.0
    w[:-1] += rest[:-1] * d / 2.0 - d * d / 6.0
    return w


def _window_means(nodes: np.ndarray, centres: np.ndarray, length: float) -> np.ndarray:
    """(1/l) integral of each hat function over each window, shape (windows, nodes).

    Exact: a hat function is linear between the breakpoints (window ends and nodes).
    """
    eye = np.eye(nodes.size)
    out = np.empty((centres.size, nodes.size))
    for i, c in enumerate(centres):
        a, b = c - length / 2.0, c + length / 2.0
        bp = np.unique(np.concatenate(([a, b], nodes[(nodes > a) & (nodes < b)])))
        vals = np.stack([np.interp(bp, nodes, eye[n]) for n in range(nodes.size)], axis=1)
        out[i] = 0.5 * ((vals[1:] + vals[:-1]) * np.diff(bp)[:, None]).sum(axis=0) / length
    return out


def curvature_formula(positions, free_length: float, root: str = "extrapolate",
                      sensor_length: float = 0.0) -> TipFormula:
    """Weights of ``w(L_f) = integral_0^L_f (L_f - s) kappa(s) ds`` for any curvature sensors.

    kappa is taken piecewise linear through the nodes 0, the sensor positions and L_f,
    with kappa(L_f) = 0 (a free end carries no moment). Each node's weight is the exact
    integral of its hat function against (L_f - s); on equal spacing h these are the
    trapezoid weights h (L_f - s_i) (O(h^2) for smooth kappa). The curvature at the clamp
    edge is closed by ``root``:

    - ``extrapolate``: linear through the first two sensors, plus the load term
      ``q/EI * p1 p2 / 2`` that makes it exact for a quadratic kappa (uniform load);
    - ``constant``: equal to the first sensor (O(h));
    - ``drop``: zero, i.e. the root term left out (O(h), docs/paper.md);
    - ``measured``: the first position is 0 (a sensor at the clamp edge).

    A bend sensor of length l reads the mean curvature over its window,
    ``m = (1/l) integral kappa ds``, not kappa at its centre. With ``sensor_length = l``
    the weights apply to those means: in the piecewise-linear model m = B T kappa_s
    (B the exact window means of the hat functions, T the map from sensor values to node
    values), so ``w_tip = hat . T (B T)^-1 m``. The formula is then exact for the same
    loads as with point sensors (kinks at sensor sites only), whatever l.

    Args:
        positions: Sensor centres from the clamp edge [m], strictly increasing.
        free_length: L_f [m].
        root: The clamp-edge rule above.
        sensor_length: l [m]; 0 for point curvature sensors. Windows must lie in [0, L_f].

    Returns:
        Weights [m^2] on the curvature readings [1/m].
    """
    if root not in ROOT_RULES:
        raise TheoryError(f"root = {root!r}: must be one of {', '.join(ROOT_RULES)}")
    p = _check_positions(positions, free_length, allow_root=(root == "measured"))
    if root == "measured" and p[0] != 0.0:
        raise TheoryError("root = 'measured' needs a sensor at the clamp edge (position 0)")
    if root == "extrapolate" and p.size < 2:
        raise TheoryError("root = 'extrapolate' needs at least two sensors")
    if sensor_length < 0 or (sensor_length > 0 and (p[0] - sensor_length / 2 < -1e-12 or
                                                    p[-1] + sensor_length / 2 > free_length
                                                    + 1e-12)):
        raise TheoryError(f"sensor_length = {sensor_length} m: every window must lie inside "
                          f"the free length [0, {free_length}] m")
    at_tip = p[-1] == free_length
    lead = [] if root == "measured" else [0.0]
    nodes = np.concatenate((lead, p, [] if at_tip else [free_length]))
    hat = _hat_weights(nodes, free_length)
    # T: node values from sensor values; load: node values per unit q/EI.
    first = len(lead)
    T = np.zeros((nodes.size, p.size))
    T[first:first + p.size] = np.eye(p.size)
    load = np.zeros(nodes.size)
    unseen = []
    if root == "extrapolate":
        p1, p2 = p[0], p[1]
        # kappa(0) = kappa1 + (kappa1 - kappa2) p1 / (p2 - p1) + c p1 p2 / 2 for kappa'' = c.
        T[0, 0], T[0, 1] = p2 / (p2 - p1), -p1 / (p2 - p1)
        load[0] = p1 * p2 / 2.0
        unseen.append(f"curvature at the clamp edge: extrapolated linearly from the sensors "
                      f"at {p1 * 1e3:.4g} and {p2 * 1e3:.4g} mm (plus the uniform-load term)")
    elif root == "constant":
        T[0, 0] = 1.0
        unseen.append("curvature at the clamp edge: taken equal to the first sensor's (O(h))")
    elif root == "drop":
        unseen.append("curvature at the clamp edge: left out (O(h))")
    if not at_tip:
        unseen.append("curvature beyond the last sensor: linear to zero at the free end")
    unseen.append("curvature between sensors: linear (kinks only at sensor sites are exact)")
    weights, load_coefficient = hat @ T, float(hat @ load)
    if sensor_length > 0:
        BT = _window_means(nodes, p, sensor_length) @ T
        try:
            inv = np.linalg.inv(BT)
        except np.linalg.LinAlgError:
            raise TheoryError("the sensor windows overlap so much that their means do not "
                              "determine the curvature at the sensor sites") from None
        load_coefficient -= float(weights @ inv @ _window_means(nodes, p, sensor_length)
                                  @ load)
        weights = weights @ inv
        unseen.append(f"readings are mean curvatures over {sensor_length * 1e3:.4g} mm windows")
    return TipFormula(kind="curvature", positions=p, weights=weights,
                      load_coefficient=load_coefficient, unseen=tuple(unseen))


def deflection_formula(positions, free_length: float) -> TipFormula:
    """Tip from N deflection sensors by clamp-constrained polynomial extrapolation.

    ``w(s) = sum_{j=2}^{N+1} c_j s^j`` satisfies w(0) = w'(0) = 0 and passes through the N
    readings; its value at L_f is a weighted sum of them. Exact for deflections that are
    polynomials of degree <= N + 1 (tip load: 3; uniform load: 4; so N >= 3 is exact for
    both, with no load term).

    Args:
        positions: Sensor positions from the clamp edge [m], in (0, L_f], increasing.
        free_length: L_f [m].
    """
    p = _check_positions(positions, free_length, allow_root=False)
    powers = np.arange(2, p.size + 2)
    u = p / free_length                      # scaled, so the Vandermonde stays conditioned
    vander = u[:, None] ** powers[None, :]
    # w_tip = sum_j c_j = 1^T c with V c = w, so the weights are V^-T 1.
    weights = np.linalg.solve(vander.T, np.ones(p.size))
    return TipFormula(kind="deflection", positions=p, weights=weights, load_coefficient=0.0,
                      unseen=(f"deflection shape beyond degree {p.size + 1} polynomials",))


# --- Closed-form beam solutions (per unit load over EI) ---------------------------------

def beam_point_load(s, a: float, free_length: float):
    """Clamped beam, unit point load at a (F / EI = 1): (w, w', kappa) at s.

    ``kappa = (a - s)`` for s < a, 0 beyond; ``w = s^2 (3a - s) / 6`` for s <= a and
    ``a^2 (3s - a) / 6`` beyond. a = L_f is the tip load (``delta = F L^3 / (3 EI)``).
    """
    if not 0.0 < a <= free_length:
        raise TheoryError(f"load position {a} m must lie in (0, {free_length}] m")
    s = np.asarray(s, dtype=np.float64)
    inner = s <= a
    w = np.where(inner, s * s * (3 * a - s) / 6.0, a * a * (3 * s - a) / 6.0)
    slope = np.where(inner, s * (2 * a - s) / 2.0, a * a / 2.0)
    kappa = np.where(inner, a - s, 0.0)
    return w, slope, kappa


def beam_uniform_load(s, free_length: float):
    """Clamped beam, uniform unit load (q / EI = 1): (w, w', kappa) at s.

    ``w = (s^4 - 4 L s^3 + 6 L^2 s^2) / 24``, ``kappa = (L - s)^2 / 2``; tip ``L^4 / 8``.
    """
    s, L = np.asarray(s, dtype=np.float64), free_length
    w = (s ** 4 - 4 * L * s ** 3 + 6 * L * L * s * s) / 24.0
    slope = (s ** 3 - 3 * L * s * s + 3 * L * L * s) / 6.0
    return w, slope, (L - s) ** 2 / 2.0


def beam_linear_load(s, free_length: float):
    """Clamped beam, load falling linearly from 1 at the clamp to 0 at the tip (q0 / EI = 1).

    ``M / EI = kappa = (L - s)^3 / (6 L)``; ``w' = (L^4 - (L - s)^4) / (24 L)``,
    ``w = L^3 s / 24 + ((L - s)^5 - L^5) / (120 L)``; tip ``L^4 / 30``.
    """
    s, L = np.asarray(s, dtype=np.float64), free_length
    r = L - s
    w = L ** 3 * s / 24.0 + (r ** 5 - L ** 5) / (120.0 * L)
    slope = (L ** 4 - r ** 4) / (24.0 * L)
    return w, slope, r ** 3 / (6.0 * L)


def tip_deflection(kappa_of_s, free_length: float, samples: int = 20001) -> float:
    """``integral_0^L_f (L_f - s) kappa(s) ds`` by composite Simpson on ``samples`` points.

    A numerical reference for curvature fields without a closed form [m].
    """
    if samples % 2 == 0:
        samples += 1
    s = np.linspace(0.0, free_length, samples)
    f = (free_length - s) * np.asarray(kappa_of_s(s), dtype=np.float64)
    h = s[1] - s[0]
    return float(h / 3.0 * (f[0] + f[-1] + 4.0 * f[1:-1:2].sum() + 2.0 * f[2:-1:2].sum()))
