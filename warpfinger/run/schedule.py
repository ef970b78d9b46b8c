"""Load schedules: piecewise-linear maps from time t [s] to a load value.

A schedule is unit-agnostic: it returns its value in whatever SI unit its levels are
given in (a chamber pressure in Pa, a force in N). Every schedule here is piecewise
linear, described by knots (times, values); before the first knot the value is the
first knot's value and after the last knot (``duration_s``) it stays at the last
value. All classes are frozen keyword-only dataclasses that validate on construction
and raise `ScheduleError` naming the parameter, its value and the rule.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warpfinger.errors import WarpfingerError

__all__ = ["Constant", "PressurizeHoldRelease", "RandomSteps", "Schedule", "ScheduleError",
           "StepSequence", "Table"]


class ScheduleError(WarpfingerError, ValueError):
    """An invalid schedule parameter or schedule file."""


def _fail(owner: object, name: str, value: object, rule: str) -> None:
    where = owner if isinstance(owner, str) else type(owner).__name__
    raise ScheduleError(f"{where}.{name} = {value!r}: {rule}")


def _finite(owner: object, name: str, value: object) -> float:
    """Check that ``value`` is a finite real number and return it as a float."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        _fail(owner, name, value, "must be a real number")
    if not math.isfinite(value):
        _fail(owner, name, value, "must be finite")
    return float(value)


def _float_field(owner: object, name: str) -> float:
    """Check the field ``name`` is a finite number and store it as a float."""
    x = _finite(owner, name, getattr(owner, name))
    object.__setattr__(owner, name, x)
    return x


def _duration(owner: object, name: str, *, positive: bool) -> float:
    """Check the duration field ``name`` [s] is finite and > 0 (``positive``) or >= 0."""
    x = _float_field(owner, name)
    if x < 0.0 or (positive and x == 0.0):
        _fail(owner, name, x, "must be > 0 s" if positive else "must be >= 0 s")
    return x


class Schedule:
    """Base of all schedules: evaluation from precomputed piecewise-linear knots."""

    _times: np.ndarray
    _values: np.ndarray

    def _set_knots(self, times: list[float], values: list[float]) -> None:
        """Store the knots once, merging coincident knots (a zero-length hold)."""
        t, v = np.asarray(times, dtype=np.float64), np.asarray(values, dtype=np.float64)
        keep = np.concatenate(([True], np.diff(t) > 0.0))
        # Callers only ever merge equal values; a mismatch would be a jump, a bug here.
        assert np.all(np.diff(t) >= 0.0) and np.all(v[1:][~keep[1:]] == v[:-1][~keep[1:]])
        t, v = t[keep], v[keep]
        t.flags.writeable = v.flags.writeable = False
        object.__setattr__(self, "_times", t)
        object.__setattr__(self, "_values", v)

    def value(self, t: float | np.ndarray) -> float | np.ndarray:
        """Load value at time ``t``.

        Args:
            t: Time [s], a scalar or an array of any shape.

        Returns:
            The value (in the unit of the levels) as a float for scalar ``t``, else a
            float64 array of the same shape as ``t``.
        """
        v = np.interp(t, self._times, self._values)
        return float(v) if np.ndim(t) == 0 else v

    def breakpoints(self) -> tuple[np.ndarray, np.ndarray]:
        """Knots of the piecewise-linear schedule.

        Returns:
            ``(times, values)``: times [s], strictly increasing, shape (knot_count,),
            float64; values at those times, shape (knot_count,), float64 (copies).
        """
        return self._times.copy(), self._values.copy()

    @property
    def duration_s(self) -> float:
        """End of the schedule's interesting part [s]; the value is constant after."""
        return float(self._times[-1])


@dataclass(frozen=True, kw_only=True)
class Constant(Schedule):
    """A constant value, for settle phases and static checks (duration 0 s)."""

    level: float
    """Value at every time, in the load's SI unit (Pa or N)."""

    def __post_init__(self) -> None:
        self._set_knots([0.0], [_float_field(self, "level")])


@dataclass(frozen=True, kw_only=True)
class PressurizeHoldRelease(Schedule):
    """Linear ramp 0 -> level over ramp_s, hold for hold_s, linear release to 0."""

    level: float
    """Held value, in the load's SI unit (Pa or N); may be negative."""
    ramp_s: float = 0.5
    """Ramp-up time [s], > 0."""
    hold_s: float = 0.5
    """Hold time at ``level`` [s], >= 0."""
    release_s: float = 0.5
    """Release time back to 0 [s], > 0."""

    def __post_init__(self) -> None:
        level = _float_field(self, "level")
        r = _duration(self, "ramp_s", positive=True)
        h = _duration(self, "hold_s", positive=False)
        q = _duration(self, "release_s", positive=True)
        self._set_knots([0.0, r, r + h, r + h + q], [0.0, level, level, 0.0])


@dataclass(frozen=True, kw_only=True)
class StepSequence(Schedule):
    """Steps through ``levels`` in turn, starting from 0 at t = 0.

    Step i occupies [i step_s, (i + 1) step_s]: a linear ramp of ramp_s from the
    previous level (0 before the first), then a hold at ``levels[i]`` for the rest
    of the step. ``duration_s`` is ``len(levels) * step_s``.
    """

    levels: tuple[float, ...]
    """Step levels in order, in the load's SI unit (Pa or N); stored as a tuple."""
    step_s: float
    """Step period [s], ramp included, > 0."""
    ramp_s: float
    """Ramp time into each step [s], 0 < ramp_s <= step_s."""

    def __post_init__(self) -> None:
        raw = tuple(self.levels) if np.iterable(self.levels) else ()
        if not raw:
            _fail(self, "levels", self.levels, "must be a sequence of at least one level")
        levels = tuple(_finite(self, f"levels[{i}]", x) for i, x in enumerate(raw))
        object.__setattr__(self, "levels", levels)
        step = _duration(self, "step_s", positive=True)
        ramp = _duration(self, "ramp_s", positive=True)
        if ramp > step:
            _fail(self, "ramp_s", ramp, f"must be <= step_s = {step!r}")
        times, values = [0.0], [0.0]
        for i, level in enumerate(levels):
            # min(): i step + ramp may round past (i + 1) step when ramp_s == step_s.
            times += [i * step, min(i * step + ramp, (i + 1) * step)]
            values += [values[-1], level]
        self._set_knots(times + [len(levels) * step], values + [levels[-1]])


@dataclass(frozen=True, kw_only=True)
class Table(Schedule):
    """Piecewise-linear table of (time, value) rows; clamped outside its time range."""

    times_s: tuple[float, ...]
    """Knot times [s], strictly increasing, first >= 0, at least 2; stored as a tuple."""
    values: tuple[float, ...]
    """Knot values in the load's SI unit (Pa or N), one per time; stored as a tuple."""

    def __post_init__(self) -> None:
        times = tuple(_finite(self, f"times_s[{i}]", x) for i, x in enumerate(self.times_s))
        values = tuple(_finite(self, f"values[{i}]", x) for i, x in enumerate(self.values))
        if len(times) < 2:
            _fail(self, "times_s", self.times_s, "needs at least 2 rows")
        if len(values) != len(times):
            _fail(self, "values", self.values, f"needs one value per time ({len(times)})")
        if times[0] < 0.0:
            _fail(self, "times_s[0]", times[0], "must be >= 0 s")
        for i in range(1, len(times)):
            if times[i] <= times[i - 1]:
                _fail(self, f"times_s[{i}]", times[i],
                      f"must be > times_s[{i - 1}] = {times[i - 1]!r} (strictly increasing)")
        object.__setattr__(self, "times_s", times)
        object.__setattr__(self, "values", values)
        self._set_knots(list(times), list(values))

    @classmethod
    def from_csv(cls, path: str | Path, value_scale: float = 1.0) -> Table:
        """Read a two-column CSV ``time_s,value``.

        Blank lines and ``#`` comments (whole-line or trailing) are ignored. The first
        remaining line is taken as a header if none of its fields is a number.

        Args:
            path: CSV file.
            value_scale: Factor applied to the value column, e.g. 1e3 for kPa -> Pa.

        Returns:
            The table, values multiplied by ``value_scale``.

        Raises:
            ScheduleError: Naming the file, the line number and the broken rule, or a
                file that cannot be read.
        """
        value_scale = _finite("Table.from_csv", "value_scale", value_scale)
        rows: list[tuple[int, float, float]] = []
        lineno, content_seen = 0, False
        try:
            text = Path(path).read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScheduleError(f"cannot read schedule table '{path}': {exc}") from None
        for lineno, line in enumerate(text.splitlines(), 1):
            fields = [f.strip() for f in line.split("#", 1)[0].split(",")]
            if fields == [""]:
                continue
            row = _parse_row(path, lineno, fields, header_ok=not content_seen)
            content_seen = True
            if row is not None:
                rows.append((lineno, row[0], row[1] * value_scale))
        _check_rows(path, lineno, rows)
        return cls(times_s=tuple(r[1] for r in rows), values=tuple(r[2] for r in rows))


def _parse_row(path: str | Path, lineno: int, fields: list[str],
               header_ok: bool) -> tuple[float, float] | None:
    """Parse one CSV line into (time [s], value); None for a header line."""
    numbers_ = [_to_float(f) for f in fields]
    # A header is a line with no number in it, so a typo in the first row still fails.
    if header_ok and all(x is None for x in numbers_):
        return None
    if len(fields) != 2:
        raise ScheduleError(f"{path}: line {lineno}: expected 2 columns (time_s,value), "
                            f"found {len(fields)}")
    for name, text, x in zip(("time_s", "value"), fields, numbers_):
        if x is None:
            raise ScheduleError(f"{path}: line {lineno}: {name} {text!r} is not a number")
        if not math.isfinite(x):
            raise ScheduleError(f"{path}: line {lineno}: {name} {text!r} must be finite")
    return numbers_[0], numbers_[1]


def _to_float(text: str) -> float | None:
    """``float(text)``, or None where it is not a number."""
    try:
        return float(text)
    except ValueError:
        return None


def _check_rows(path: str | Path, last_line: int, rows: list[tuple[int, float, float]]) -> None:
    """Check the table rules on parsed (line, time, value) rows, naming the line."""
    if len(rows) < 2:
        raise ScheduleError(f"{path}: line {last_line} (end of file): needs at least 2 data "
                            f"rows, found {len(rows)}")
    if rows[0][1] < 0.0:
        raise ScheduleError(f"{path}: line {rows[0][0]}: time_s {rows[0][1]!r} must be >= 0")
    for (_, t_prev, _), (line, t, _) in zip(rows, rows[1:]):
        if t <= t_prev:
            raise ScheduleError(f"{path}: line {line}: time_s {t!r} must be greater than the "
                                f"previous row's {t_prev!r} (strictly increasing)")


@dataclass(frozen=True, kw_only=True)
class RandomSteps(Schedule):
    """Random steps from a seed, starting from 0 at t = 0 (the held-out schedule).

    Step k starts at t_k (t_0 = 0, t_{k+1} = t_k + U[step_min_s, step_max_s]) with a
    linear ramp of ramp_s from the previous level (0 before the first) to a level drawn
    from U[level_min, level_max], then holds it. A step is kept only if its ramp ends
    by duration_s, so the value at duration_s is the last level; the last step is held
    until duration_s and so lasts between ramp_s and step_max_s + ramp_s. Draws per
    step, in order: level, then step length, from ``np.random.default_rng(seed)``.
    """

    seed: int
    """Seed for ``np.random.default_rng``, an int >= 0."""
    duration_s: float = 3.0
    """End of the schedule [s], >= ramp_s."""
    step_min_s: float = 0.25
    """Shortest step [s], >= ramp_s."""
    step_max_s: float = 0.5
    """Longest step [s], >= step_min_s."""
    level_min: float = 0.0
    """Lowest level, in the load's SI unit (default Pa)."""
    level_max: float = 19e3
    """Highest level, in the load's SI unit (default Pa, 19 kPa), >= level_min."""
    ramp_s: float = 0.1
    """Ramp time into each step [s], > 0."""

    def __post_init__(self) -> None:
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral):
            _fail(self, "seed", self.seed, "must be an int")
        if self.seed < 0:
            _fail(self, "seed", self.seed, "must be >= 0")
        object.__setattr__(self, "seed", int(self.seed))
        ramp = _duration(self, "ramp_s", positive=True)
        end = _duration(self, "duration_s", positive=True)
        lo_s = _duration(self, "step_min_s", positive=True)
        hi_s = _duration(self, "step_max_s", positive=True)
        lo, hi = _float_field(self, "level_min"), _float_field(self, "level_max")
        for name, x, other, bound in [("duration_s", end, "ramp_s", ramp),
                                      ("step_min_s", lo_s, "ramp_s", ramp),
                                      ("step_max_s", hi_s, "step_min_s", lo_s),
                                      ("level_max", hi, "level_min", lo)]:
            if x < bound:
                _fail(self, name, x, f"must be >= {other} = {bound!r}")
        rng = np.random.default_rng(self.seed)
        starts, levels, start = [], [], 0.0
        while start + ramp <= end:
            starts.append(start)
            levels.append(float(rng.uniform(lo, hi)))
            start += float(rng.uniform(lo_s, hi_s))
        object.__setattr__(self, "_starts", np.array(starts))
        object.__setattr__(self, "_levels", np.array(levels))
        times, values = [0.0], [0.0]
        for t_k, level in zip(starts, levels):
            times += [t_k, t_k + ramp]
            values += [values[-1], level]
        self._set_knots(times + [end], values + [levels[-1]])

    @property
    def levels(self) -> np.ndarray:
        """Drawn step levels in order, shape (step_count,), float64."""
        return self._levels.copy()

    @property
    def step_starts_s(self) -> np.ndarray:
        """Start time of each step [s] (start of its ramp), shape (step_count,), float64."""
        return self._starts.copy()
