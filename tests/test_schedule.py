"""Load schedules against their closed forms: knots, ramps, holds, CSV tables, random steps.

Every schedule is piecewise linear, so values are exact up to float rounding; the
tolerances below are a few ulps of the level, not tuned.
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from warpfinger.run.schedule import (
    Constant,
    PressurizeHoldRelease,
    RandomSteps,
    Schedule,
    ScheduleError,
    StepSequence,
    Table,
)

REL = 1e-12  # relative rounding tolerance of linear interpolation


# --- PressurizeHoldRelease -------------------------------------------------------------

def test_pressurize_hold_release_defaults_match_geometry():
    # docs/geometry.md: pressurise 0.5 s, hold 0.5 s, release 0.5 s -> duration 1.5 s.
    s = PressurizeHoldRelease(level=10e3)
    assert (s.ramp_s, s.hold_s, s.release_s) == (0.5, 0.5, 0.5)
    assert s.duration_s == 1.5
    times, values = s.breakpoints()
    np.testing.assert_array_equal(times, [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(values, [0.0, 10e3, 10e3, 0.0])


@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (-1.0, 0.0),  # before the start: the first knot's value, 0
        (0.0, 0.0),
        (0.1, -1.0),  # mid-ramp: level * t / ramp_s = -2 * 0.1 / 0.2
        (0.2, -2.0),  # end of ramp: level
        (0.35, -2.0),  # hold
        (0.5, -2.0),  # end of hold
        (0.7, -1.0),  # mid-release: level * (1 - (t - 0.5) / release_s) = -2 * 0.5
        (0.9, 0.0),  # end of release
        (5.0, 0.0),  # after: stays at the last value
    ],
)
def test_pressurize_hold_release_closed_form(t, expected):
    s = PressurizeHoldRelease(level=-2.0, ramp_s=0.2, hold_s=0.3, release_s=0.4)
    assert s.value(t) == pytest.approx(expected, rel=REL, abs=1e-15)
    assert s.duration_s == pytest.approx(0.9)


def test_zero_hold_merges_knots():
    # hold_s = 0: a triangle 0 -> level -> 0 with its apex at ramp_s.
    s = PressurizeHoldRelease(level=4.0, ramp_s=1.0, hold_s=0.0, release_s=2.0)
    times, values = s.breakpoints()
    np.testing.assert_array_equal(times, [0.0, 1.0, 3.0])
    np.testing.assert_array_equal(values, [0.0, 4.0, 0.0])
    assert s.value(2.0) == pytest.approx(2.0)  # 4 * (1 - (2 - 1) / 2)


# --- StepSequence ----------------------------------------------------------------------

@pytest.mark.parametrize(
    ("t", "expected"),
    [
        (0.0, 0.0),
        (0.05, 500.0),  # first ramp from 0: 1000 * 0.05 / 0.1
        (0.1, 1000.0),  # first level reached at ramp_s
        (0.3, 1000.0),  # hold
        (0.5, 1000.0),  # second step starts from the previous level
        (0.55, 2000.0),  # 1000 + (3000 - 1000) * 0.05 / 0.1
        (0.6, 3000.0),
        (1.05, 2500.0),  # 3000 + (2000 - 3000) * 0.5
        (1.5, 2000.0),  # t = duration: the last level
        (9.0, 2000.0),  # stays there
    ],
)
def test_step_sequence_closed_form(t, expected):
    s = StepSequence(levels=[1e3, 3e3, 2e3], step_s=0.5, ramp_s=0.1)
    assert s.value(t) == pytest.approx(expected, rel=REL)
    assert s.duration_s == 1.5  # len(levels) * step_s
    assert s.levels == (1e3, 3e3, 2e3)


def test_step_sequence_ramp_equal_to_step_is_a_pure_ramp():
    # ramp_s = step_s: no hold, the knots are (i step_s, levels[i - 1]).
    s = StepSequence(levels=(1.0, 2.0, 3.0), step_s=0.5, ramp_s=0.5)
    times, values = s.breakpoints()
    np.testing.assert_array_equal(times, [0.0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(values, [0.0, 1.0, 2.0, 3.0])


def test_constant():
    s = Constant(level=7e3)
    assert s.duration_s == 0.0
    np.testing.assert_array_equal(s.value(np.array([-1.0, 0.0, 2.5])), [7e3, 7e3, 7e3])


# --- vectorised evaluation -------------------------------------------------------------

SCHEDULES = [
    Constant(level=3.0),
    PressurizeHoldRelease(level=11e3),
    StepSequence(levels=(1.0, -2.0, 5.0), step_s=0.3, ramp_s=0.1),
    Table(times_s=(0.1, 0.4, 2.0), values=(5.0, -1.0, 2.0)),
    RandomSteps(seed=3),
]


@pytest.mark.parametrize("schedule", SCHEDULES, ids=lambda s: type(s).__name__)
def test_vectorised_matches_scalar(schedule):
    t = np.linspace(-0.5, 4.0, 180).reshape(9, 20)
    v = schedule.value(t)
    assert isinstance(v, np.ndarray) and v.shape == t.shape and v.dtype == np.float64
    scalar = np.array([schedule.value(float(x)) for x in t.ravel()]).reshape(t.shape)
    np.testing.assert_array_equal(v, scalar)
    assert isinstance(schedule.value(0.3), float)
    assert isinstance(schedule, Schedule)
    # The knots reproduce themselves exactly, and the value is constant after duration_s.
    times, values = schedule.breakpoints()
    np.testing.assert_array_equal(schedule.value(times), values)
    assert schedule.value(schedule.duration_s + 10.0) == values[-1]


# --- constructor validation ------------------------------------------------------------

@pytest.mark.parametrize(
    ("make", "fragment"),
    [
        (lambda: PressurizeHoldRelease(level=float("nan")), "level"),
        (lambda: PressurizeHoldRelease(level=1.0, ramp_s=0.0), "ramp_s = 0.0: must be > 0"),
        (lambda: PressurizeHoldRelease(level=1.0, hold_s=-0.1), "hold_s = -0.1: must be >= 0"),
        (lambda: PressurizeHoldRelease(level=1.0, release_s=0.0), "release_s"),
        (lambda: PressurizeHoldRelease(level="1"), "level = '1': must be a real number"),
        (lambda: StepSequence(levels=(), step_s=1.0, ramp_s=0.1), "levels"),
        (lambda: StepSequence(levels=(1.0, float("inf")), step_s=1.0, ramp_s=0.1),
         "levels[1] = inf: must be finite"),
        (lambda: StepSequence(levels=(1.0,), step_s=0.1, ramp_s=0.2),
         "ramp_s = 0.2: must be <= step_s"),
        (lambda: StepSequence(levels=(1.0,), step_s=-1.0, ramp_s=0.2), "step_s"),
        (lambda: Table(times_s=(0.0,), values=(1.0,)), "at least 2"),
        (lambda: Table(times_s=(0.0, 1.0), values=(1.0,)), "values"),
        (lambda: Table(times_s=(-0.1, 1.0), values=(1.0, 2.0)), "times_s[0] = -0.1"),
        (lambda: Table(times_s=(0.0, 1.0, 1.0), values=(1.0, 2.0, 3.0)),
         "times_s[2] = 1.0: must be > times_s[1]"),
        (lambda: RandomSteps(seed=1.5), "seed = 1.5: must be an int"),
        (lambda: RandomSteps(seed=True), "seed"),
        (lambda: RandomSteps(seed=-1), "seed = -1: must be >= 0"),
        (lambda: RandomSteps(seed=0, step_min_s=0.6), "step_max_s = 0.5: must be >= step_min_s"),
        (lambda: RandomSteps(seed=0, step_min_s=0.05), "step_min_s = 0.05: must be >= ramp_s"),
        (lambda: RandomSteps(seed=0, level_min=2.0, level_max=1.0), "level_max"),
        (lambda: RandomSteps(seed=0, ramp_s=0.0), "ramp_s"),
        (lambda: RandomSteps(seed=0, duration_s=0.05), "duration_s = 0.05: must be >= ramp_s"),
    ],
)
def test_invalid_parameters_raise_schedule_error(make, fragment):
    with pytest.raises(ScheduleError) as info:
        make()
    assert fragment in str(info.value)
    assert isinstance(info.value, ValueError)


# --- CSV tables ------------------------------------------------------------------------

def _write(tmp_path, text, name="schedule.csv"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_csv_with_header_comments_and_kpa_scaling(tmp_path):
    path = _write(tmp_path, "# measured pressure\ntime_s,pressure_kpa\n\n0.0, 0.0\n"
                            "0.5,10.0  # plateau\n1.0,10.0\n# end\n1.5,2.5\n")
    s = Table.from_csv(path, value_scale=1e3)
    assert s.times_s == (0.0, 0.5, 1.0, 1.5)
    assert s.values == (0.0, 10e3, 10e3, 2.5e3)
    assert s.duration_s == 1.5
    assert s.value(0.25) == pytest.approx(5e3, rel=REL)  # 10 kPa * 0.25 / 0.5
    assert s.value(1.25) == pytest.approx(6.25e3, rel=REL)  # (10 + 2.5) / 2 kPa


def test_csv_without_header(tmp_path):
    s = Table.from_csv(_write(tmp_path, "0.2,1\n0.4,3\n"))
    assert s.value(0.3) == pytest.approx(2.0, rel=REL)  # (1 + 3) / 2
    assert s.value(0.0) == 1.0  # before t0: the first value


@pytest.mark.parametrize(
    ("text", "line", "rule"),
    [
        ("time_s,value\n0.0,1.0\n", "line 2 (end of file)", "at least 2"),
        ("", "line 0 (end of file)", "at least 2"),
        ("t,v\n0.0,1.0\n0.5,abc\n", "line 3", "'abc' is not a number"),
        ("0.0,x\n1.0,1.0\n", "line 1", "'x' is not a number"),  # not a header: has a number
        ("0.0,1.0\n0.5,nan\n", "line 2", "must be finite"),
        ("0.0,1.0\ninf,2.0\n", "line 2", "must be finite"),
        ("0.0,1.0\n0.5,2.0,3.0\n", "line 2", "expected 2 columns"),
        ("# c\n0.0,1.0\n0.5,2.0\n0.5,3.0\n", "line 4", "strictly increasing"),
        ("0.0,1.0\n0.5,2.0\n0.4,3.0\n", "line 3", "strictly increasing"),
        ("-0.1,1.0\n0.5,2.0\n", "line 1", "must be >= 0"),
        ("time_s,value\nsecond,header\n0,1\n1,2\n", "line 2", "is not a number"),
    ],
)
def test_csv_errors_name_file_and_line(tmp_path, text, line, rule):
    path = _write(tmp_path, text, name="bad_schedule.csv")
    with pytest.raises(ScheduleError) as info:
        Table.from_csv(path)
    message = str(info.value)
    assert "bad_schedule.csv" in message and f"{line}:" in message and rule in message


def test_csv_bad_value_scale(tmp_path):
    with pytest.raises(ScheduleError, match="value_scale"):
        Table.from_csv(_write(tmp_path, "0,1\n1,2\n"), value_scale=float("nan"))


# --- RandomSteps -----------------------------------------------------------------------

def test_random_steps_defaults_match_geometry():
    # docs/geometry.md: 3 s of steps every 0.25-0.5 s to U[0, 19] kPa, each by a 0.1 s ramp.
    s = RandomSteps(seed=0)
    assert (s.duration_s, s.step_min_s, s.step_max_s) == (3.0, 0.25, 0.5)
    assert (s.level_min, s.level_max, s.ramp_s) == (0.0, 19e3, 0.1)


def test_random_steps_reproducible_and_seed_dependent():
    a, b, c = RandomSteps(seed=42), RandomSteps(seed=42), RandomSteps(seed=43)
    for x, y in zip(a.breakpoints(), b.breakpoints()):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.levels, c.levels)
    # Evaluation never redraws: the same times give the same values, knots unchanged.
    t = np.linspace(0.0, 3.0, 301)
    np.testing.assert_array_equal(a.value(t), a.value(t))
    np.testing.assert_array_equal(a.breakpoints()[1], b.breakpoints()[1])


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"level_min": -5.0, "level_max": 5.0, "ramp_s": 0.05, "duration_s": 2.0},
     {"step_min_s": 0.3, "step_max_s": 0.3, "ramp_s": 0.3, "duration_s": 1.0}],
)
@pytest.mark.parametrize("seed", range(40))
def test_random_steps_structure(seed, kwargs):
    s = RandomSteps(seed=seed, **kwargs)
    starts, levels, ramp = s.step_starts_s, s.levels, s.ramp_s
    assert starts[0] == 0.0 and len(starts) == len(levels)
    assert np.all((levels >= s.level_min) & (levels <= s.level_max))
    # Drawn step lengths are in [step_min_s, step_max_s]; the last step (held until
    # duration_s, since the next ramp would not finish) lasts ramp_s .. step_max_s + ramp_s.
    lengths = np.diff(starts)
    assert np.all((lengths >= s.step_min_s) & (lengths <= s.step_max_s))
    last = s.duration_s - starts[-1]
    assert ramp - 1e-12 <= last <= s.step_max_s + ramp
    # Each step is a linear ramp of exactly ramp_s from the previous level (0 first):
    # v(t_k) = prev, v(t_k + ramp_s / 2) = (prev + level_k) / 2, v(t_k + ramp_s) = level_k.
    prev = np.concatenate(([0.0], levels[:-1]))
    tol = REL * max(abs(s.level_min), abs(s.level_max), 1.0)
    np.testing.assert_allclose(s.value(starts), prev, rtol=0, atol=tol)
    np.testing.assert_allclose(s.value(starts + ramp / 2), (prev + levels) / 2, rtol=0, atol=tol)
    np.testing.assert_allclose(s.value(starts + ramp), levels, rtol=0, atol=tol)
    assert s.value(s.duration_s) == levels[-1]


def test_random_steps_equal_step_lengths_are_regular():
    # step_min_s = step_max_s = 0.3: steps start at k * 0.3 while k * 0.3 + 0.1 <= 1.0.
    s = RandomSteps(seed=5, step_min_s=0.3, step_max_s=0.3, duration_s=1.0)
    np.testing.assert_allclose(s.step_starts_s, [0.0, 0.3, 0.6, 0.9], atol=1e-12)


# --- properties of every valid schedule ------------------------------------------------

durations = st.floats(min_value=1e-3, max_value=10.0)
levels = st.floats(min_value=-1e5, max_value=1e5)


@st.composite
def schedules_with_slope(draw):
    """A valid PressurizeHoldRelease or StepSequence, its levels and its max |dv/dt|."""
    if draw(st.booleans()):
        level, ramp, release = draw(levels), draw(durations), draw(durations)
        s = PressurizeHoldRelease(level=level, ramp_s=ramp,
                                  hold_s=draw(st.floats(0.0, 10.0)), release_s=release)
        return s, [level], abs(level) / min(ramp, release)
    step = draw(durations)
    ramp = step * draw(st.floats(min_value=0.01, max_value=1.0))
    seq = draw(st.lists(levels, min_size=1, max_size=8))
    s = StepSequence(levels=seq, step_s=step, ramp_s=ramp)
    return s, seq, np.max(np.abs(np.diff([0.0, *seq]))) / ramp


@settings(max_examples=200, deadline=None)
@given(case=schedules_with_slope(), t=st.floats(-1.0, 100.0), dt=st.floats(0.0, 1.0))
def test_bounded_and_lipschitz(case, t, dt):
    s, seq, slope = case
    lo, hi = min(*seq, 0.0), max(*seq, 0.0)
    tol = 1e-9 * max(abs(lo), abs(hi), 1.0)
    v0, v1 = s.value(t), s.value(t + dt)
    assert lo - tol <= v0 <= hi + tol
    # Piecewise linear and continuous: |v(t + dt) - v(t)| <= max slope * dt.
    assert abs(v1 - v0) <= slope * dt + tol
