"""Sensor models on the bottom centre line, and the candidate sites they sit on.

Every sensor is read from the stored bottom line of a case (``bottom_line_s_m``,
``bottom_line_m``, ``settled_bottom_line_m``; docs/run-format.md), so a sweep never
re-simulates. A sensor is placed at a material point of the rest body, given by its
rest x [m] on the line (y = W/2, z = 0). Models:

- ``deflection``: transverse (z) displacement from the settled state [m]
  (:func:`point_displacement` gives the whole displacement vector);
- ``bend``: a bend sensor of length l centred on the site, lying on the bottom face: the
  signed angle between the line's tangents at its two ends, in the x-z bending plane
  [rad], as a change from the settled state (Flexpoint-style sensors report bend);
- ``curvature``: the same angle divided by l, the mean curvature over the sensor [1/m];
- ``strain``: axial engineering strain of the bottom face over l, the change of its
  arc length relative to the settled length [1].

Bend and strain sensors must lie inside the free length [k, L] (docs/geometry.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpfinger.errors import WarpfingerError
from warpfinger.geometry.frame import paper_points_x

__all__ = ["SENSOR_KINDS", "SENSOR_UNITS", "SensorError", "Candidates", "candidate_sites",
           "paper_points_x", "build_candidates", "sensor_fits", "line_positions",
           "line_tangents", "point_displacement", "bend_angle", "axial_strain",
           "sensor_signals", "case_signals", "add_noise"]

SENSOR_KINDS = ("deflection", "bend", "curvature", "strain")
SENSOR_UNITS = {"deflection": "m", "bend": "rad", "curvature": "1/m", "strain": "1"}
"""SI unit of each sensor's reading."""
_EXTENDED = ("bend", "curvature", "strain")
_TOL = 1e-9  # [m]: positions closer than this are the same material point


class SensorError(WarpfingerError):
    """A sensor that cannot be placed or read (outside the line, into the clamp, bad kind)."""


# --- Candidate sites ----------------------------------------------------------------------

def candidate_sites(length: float, clamp_length: float, count: int = 24,
                    near_tip: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The N candidate sites of docs/geometry.md: x_i = k + i (L - k) / (N + 1), i = 1..N.

    Args:
        length: L [m].
        clamp_length: k [m].
        count: N >= 1.
        near_tip: Keep the sites beyond the paper's point 5 (x > k + 4 (L - k) / 5), which
            predict the tip trivially; dropped by default.

    Returns:
        (site numbers i, shape (n,), int; rest x [m], shape (n,)).
    """
    if count < 1:
        raise SensorError(f"candidate count {count}: must be >= 1")
    i = np.arange(1, count + 1)
    x = clamp_length + i * (length - clamp_length) / (count + 1)
    if not near_tip:
        keep = x <= paper_points_x(length, clamp_length)[4] + _TOL
        i, x = i[keep], x[keep]
    return i, x


def sensor_fits(x, kind: str, sensor_length: float, length: float,
                clamp_length: float) -> np.ndarray:
    """Which sites can carry the sensor: inside the free length [k, L], shape (n,) bool.

    A deflection sensor needs its site in [k, L]; bend, curvature and strain sensors need
    their whole length, [x - l/2, x + l/2], inside it.
    """
    x = np.asarray(x, dtype=np.float64)
    half = 0.5 * sensor_length if kind in _EXTENDED else 0.0
    return (x - half >= clamp_length - _TOL) & (x + half <= length + _TOL)


@dataclass(frozen=True)
class Candidates:
    """The sensor positions a sweep may use.

    Attributes:
        names: One per column: ``site05`` for site 5, ``x41.5mm`` for an explicit position,
            ``P2``..``P5`` for a paper point that is not also a site.
        x: Rest x of each column [m], shape (n,).
        searchable: Columns the searches may choose (sites); paper-only columns are False.
        paper: Column of each of the paper's points 2-5, shape (4,), or None when their
            sensors do not fit.
        dropped: Notes on the sites left out because their sensor does not fit.
    """

    names: tuple[str, ...]
    x: np.ndarray
    searchable: np.ndarray
    paper: np.ndarray | None
    dropped: tuple[str, ...]

    @property
    def count(self) -> int:
        """Number of columns."""
        return len(self.names)


def build_candidates(length: float, clamp_length: float, *, kind: str, sensor_length: float,
                     count: int = 24, near_tip: bool = False,
                     explicit_x=None) -> Candidates:
    """Candidate columns for a sweep: the sites (or explicit positions) plus the paper points.

    Sites whose sensor does not fit are dropped with a note; an explicit position that does
    not fit is an error. The paper's points 2-5 are always available by name: they reuse a
    site where one coincides (N = 24: sites 5, 10, 15, 20) and are extra, non-searchable
    columns otherwise.

    Raises:
        SensorError: for an unknown kind, a bad explicit position, or no site that fits.
    """
    if kind not in SENSOR_KINDS:
        raise SensorError(f"sensor kind {kind!r}: must be one of {', '.join(SENSOR_KINDS)}")
    if kind in _EXTENDED and not sensor_length > 0:
        raise SensorError(f"sensor length {sensor_length} m: must be > 0 for a {kind} sensor")
    names, xs, dropped = [], [], []
    if explicit_x is not None:
        xs = [float(v) for v in np.asarray(explicit_x, dtype=np.float64).ravel()]
        ok = sensor_fits(xs, kind, sensor_length, length, clamp_length)
        if len(xs) == 0 or not np.all(ok):
            bad = [f"{v * 1e3:g}" for v, good in zip(xs, ok) if not good]
            raise SensorError(f"explicit sensor positions {bad} mm: a {kind} sensor there does "
                              f"not lie inside the free length [{clamp_length * 1e3:g}, "
                              f"{length * 1e3:g}] mm" if bad else "no explicit sensor position")
        names = [f"x{v * 1e3:.4g}mm" for v in xs]
    else:
        sites, sx = candidate_sites(length, clamp_length, count, near_tip)
        ok = sensor_fits(sx, kind, sensor_length, length, clamp_length)
        for i, v, good in zip(sites, sx, ok):
            if good:
                names.append(f"site{i:02d}")
                xs.append(float(v))
            else:
                dropped.append(f"site {i} (x = {v * 1e3:.2f} mm): a {sensor_length * 1e3:g} mm "
                               f"{kind} sensor would reach outside the free length")
        if not names:
            raise SensorError(f"no candidate site can carry a {kind} sensor of "
                              f"{sensor_length * 1e3:g} mm")
    searchable = [True] * len(names)
    paper_x = paper_points_x(length, clamp_length)[1:5]
    paper = None
    if np.all(sensor_fits(paper_x, kind, sensor_length, length, clamp_length)):
        paper = []
        for j, v in enumerate(paper_x, start=2):
            match = [c for c, xc in enumerate(xs) if abs(xc - v) < _TOL]
            if match:
                paper.append(match[0])
            else:
                names.append(f"P{j}")
                xs.append(float(v))
                searchable.append(False)
                paper.append(len(names) - 1)
        paper = np.array(paper)
    return Candidates(names=tuple(names), x=np.array(xs), searchable=np.array(searchable),
                      paper=paper, dropped=tuple(dropped))


# --- Reading the line ---------------------------------------------------------------------

def _locate(s: np.ndarray, x: np.ndarray):
    """Segment index j and fraction t of rest positions x on the sample grid s."""
    x = np.asarray(x, dtype=np.float64)
    if np.any(x < s[0] - _TOL) or np.any(x > s[-1] + _TOL):
        raise SensorError(f"sensor positions must lie on the bottom line [{s[0] * 1e3:g}, "
                          f"{s[-1] * 1e3:g}] mm")
    j = np.clip(np.searchsorted(s, x, side="right") - 1, 0, s.size - 2)
    t = np.clip((x - s[j]) / (s[j + 1] - s[j]), 0.0, 1.0)
    return j, t


def _interp(s, values, x):
    """Linear interpolation along axis -2 (samples) of ``values`` (..., M, C)."""
    j, t = _locate(s, x)
    t = t[:, None]
    return (1.0 - t) * values[..., j, :] + t * values[..., j + 1, :]


def line_positions(s, line, x) -> np.ndarray:
    """Positions [m] of the material points at rest x on the line, shape (..., n, 3).

    Args:
        s: Rest x of the samples [m], shape (M,), increasing.
        line: Sample positions [m], shape (..., M, 3).
        x: Rest x of the points [m], shape (n,).
    """
    return _interp(np.asarray(s, np.float64), np.asarray(line, np.float64), x)


def line_tangents(s, line, x) -> np.ndarray:
    """d(position)/d(rest x) at rest x, shape (..., n, 3) (second-order differences)."""
    s = np.asarray(s, np.float64)
    grad = np.gradient(np.asarray(line, np.float64), s, axis=-2, edge_order=2)
    return _interp(s, grad, x)


def point_displacement(s, line, settled, x) -> np.ndarray:
    """Displacement of each point from the settled state [m], shape (..., n, 3)."""
    return line_positions(s, line, x) - line_positions(s, settled, x)


def _plane_angle(ta, tb):
    """Signed angle from tangent a to tangent b in the x-z plane [rad], in (-pi, pi]."""
    cross = ta[..., 0] * tb[..., 2] - ta[..., 2] * tb[..., 0]
    dot = ta[..., 0] * tb[..., 0] + ta[..., 2] * tb[..., 2]
    return np.arctan2(cross, dot)


def bend_angle(s, line, x, length: float) -> np.ndarray:
    """Bend of sensors of length l centred at x: theta(x + l/2) - theta(x - l/2) [rad].

    theta is the inclination of the tangent in the x-z plane; positive when the line
    turns toward +z. Shape (..., n). This is the absolute bend (the rest line is straight).
    """
    x = np.asarray(x, np.float64)
    ta = line_tangents(s, line, x - 0.5 * length)
    tb = line_tangents(s, line, x + 0.5 * length)
    return _plane_angle(ta, tb)


def _arc_length(s, line, x):
    """Arc length of the sampled line from its start to rest x [m], shape (..., n)."""
    line = np.asarray(line, np.float64)
    seg = np.linalg.norm(np.diff(line, axis=-2), axis=-1)
    cum = np.concatenate((np.zeros(seg.shape[:-1] + (1,)), np.cumsum(seg, axis=-1)), axis=-1)
    return _interp(np.asarray(s, np.float64), cum[..., None], x)[..., 0]


def axial_strain(s, line, x, length: float, reference=None) -> np.ndarray:
    """Engineering strain over [x - l/2, x + l/2] along the line, shape (..., n).

    Args:
        reference: Line [m], shape (M, 3), whose arc lengths are the unstrained ones; the
            rest length l when None.
    """
    x = np.asarray(x, np.float64)
    arc = _arc_length(s, line, x + 0.5 * length) - _arc_length(s, line, x - 0.5 * length)
    if reference is None:
        base = length
    else:
        base = (_arc_length(s, reference, x + 0.5 * length)
                - _arc_length(s, reference, x - 0.5 * length))
    return arc / base - 1.0


def sensor_signals(s, line, settled, x, kind: str, length: float = 0.0) -> np.ndarray:
    """Readings of sensors of one kind at rest x, from the settled state, shape (F, n).

    Args:
        s: Rest x of the line samples [m], shape (M,).
        line: Line positions [m], shape (F, M, 3).
        settled: Settled line positions [m], shape (M, 3) (the reference state).
        x: Sensor sites (centres) [m], shape (n,).
        kind: One of :data:`SENSOR_KINDS`.
        length: Sensor length l [m] (bend, curvature, strain).

    Returns:
        Readings in the unit of :data:`SENSOR_UNITS` ``[kind]``.
    """
    if kind not in SENSOR_KINDS:
        raise SensorError(f"sensor kind {kind!r}: must be one of {', '.join(SENSOR_KINDS)}")
    x = np.asarray(x, np.float64)
    if kind == "deflection":
        return point_displacement(s, line, settled, x)[..., 2]
    if not length > 0:
        raise SensorError(f"sensor length {length} m: must be > 0 for a {kind} sensor")
    if kind == "strain":
        return axial_strain(s, line, x, length, reference=settled)
    bend = bend_angle(s, line, x, length) - bend_angle(s, settled, x, length)
    return bend / length if kind == "curvature" else bend


def case_signals(case, x, kind: str, length: float = 0.0) -> np.ndarray:
    """:func:`sensor_signals` of a :class:`~warpfinger.run.runs.Case`, shape (F, n)."""
    return sensor_signals(case["bottom_line_s_m"], case["bottom_line_m"],
                          case["settled_bottom_line_m"], x, kind, length)


def add_noise(signals, std: float = 0.0, quantum: float = 0.0, rng=None) -> np.ndarray:
    """Gaussian noise, then quantisation to multiples of ``quantum`` (an ADC after the sensor).

    Args:
        signals: Readings, any shape.
        std: Noise standard deviation, in the readings' unit; 0 for none.
        quantum: Quantisation step, in the readings' unit; 0 for none.
        rng: ``numpy.random.Generator`` (required when std > 0, for reproducibility).
    """
    if not (std >= 0 and quantum >= 0 and np.isfinite(std) and np.isfinite(quantum)):
        raise SensorError(f"noise std {std} and quantum {quantum}: must be finite and >= 0")
    out = np.array(signals, dtype=np.float64, copy=True)
    if std > 0:
        if rng is None:
            raise SensorError("sensor noise needs a seeded random generator")
        out += rng.normal(0.0, std, size=out.shape)
    if quantum > 0:
        out = quantum * np.round(out / quantum)
    return out
