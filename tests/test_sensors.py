"""Sensor models on lines with closed-form answers, candidate sites of docs/geometry.md, noise.

A constant-curvature arc clamped at x = k has tangent angle theta = kappa (x - k), so a
bend sensor of length l reads kappa l and an inextensible line has zero strain; a
uniformly stretched straight line has strain lambda - 1. The only errors are sampling
ones, bounded below in terms of delta = kappa dx (dx the sample spacing).
"""

import numpy as np
import pytest

from warpfinger.sensing.sensors import (SensorError, add_noise, axial_strain, bend_angle,
                                build_candidates, candidate_sites, paper_points_x,
                                point_displacement, sensor_fits, sensor_signals)

L, K = 0.118, 0.012
DX = 1e-3
S = np.linspace(0.0, L, 119)


def arc(kappa, stretch=1.0):
    """Bottom line (F, M, 3) of arcs of curvature kappa (F,) beyond the clamp, straight before."""
    kappa = np.atleast_1d(np.asarray(kappa, float))
    sigma = np.clip(S - K, 0.0, None) * stretch
    line = np.zeros((kappa.size, S.size, 3))
    for f, k in enumerate(kappa):
        if k == 0:
            line[f, :, 0] = K + sigma
        else:
            line[f, :, 0] = K + np.sin(k * sigma) / k
            line[f, :, 2] = (1.0 - np.cos(k * sigma)) / k
    line[:, S <= K, 0] = S[S <= K]
    return line


STRAIGHT = arc(0.0)[0]


def test_candidate_sites_of_geometry_md():
    i, x = candidate_sites(L, K, 24)
    assert i.tolist() == list(range(1, 21))          # up to the paper's point 5 by default
    assert x == pytest.approx(K + i * (L - K) / 25, rel=1e-15)
    assert x[1] - x[0] == pytest.approx(4.24e-3, rel=1e-12)
    assert paper_points_x(L, K) * 1e3 == pytest.approx([12.0, 33.2, 54.4, 75.6, 96.8, 118.0])
    # Sites 5, 10, 15, 20 are the paper's points 2-5.
    assert x[[4, 9, 14, 19]] == pytest.approx(paper_points_x(L, K)[1:5], rel=1e-14)
    assert candidate_sites(L, K, 24, near_tip=True)[0].tolist() == list(range(1, 25))


def test_candidates_reuse_sites_for_the_paper_points_or_add_them():
    c = build_candidates(L, K, kind="deflection", sensor_length=0.01, count=24)
    assert c.count == 20 and c.paper.tolist() == [4, 9, 14, 19] and c.searchable.all()
    assert [c.names[j] for j in c.paper] == ["site05", "site10", "site15", "site20"]
    c = build_candidates(L, K, kind="deflection", sensor_length=0.01, count=10)
    assert [c.names[j] for j in c.paper] == ["P2", "P3", "P4", "P5"]
    assert not c.searchable[c.paper].any() and c.searchable.sum() == 8
    assert c.x[c.paper] == pytest.approx(paper_points_x(L, K)[1:5], rel=1e-15)


def test_bend_sensors_that_reach_into_the_clamp_are_dropped_with_a_note():
    # Site 1 is at 16.24 mm; a 10 mm sensor there starts at 11.24 mm < k = 12 mm.
    c = build_candidates(L, K, kind="bend", sensor_length=0.010, count=24)
    assert c.names[0] == "site02" and c.count == 19
    assert len(c.dropped) == 1 and "site 1" in c.dropped[0]
    assert sensor_fits([0.0162, 0.0205], "bend", 0.010, L, K).tolist() == [False, True]
    assert sensor_fits([0.0162], "deflection", 0.010, L, K).tolist() == [True]
    with pytest.raises(SensorError, match="16.2"):
        build_candidates(L, K, kind="strain", sensor_length=0.010, explicit_x=[0.0162, 0.05])


@pytest.mark.parametrize("kappa", [0.5, 5.0, 15.0])
def test_bend_angle_of_an_arc_is_kappa_times_length(kappa):
    x = candidate_sites(L, K, 24)[1][1:]               # sites whose 10 mm sensor fits
    bend = sensor_signals(S, arc(kappa), STRAIGHT, x, "bend", 0.010)
    # Central differences of an arc's position point exactly along its tangent; linear
    # interpolation between samples turns the direction by at most delta^3 sqrt(3)/108 per
    # end (delta = kappa dx), both ends together twice that.
    delta = kappa * DX
    assert np.abs(bend - kappa * 0.010).max() <= 2 * delta ** 3 * np.sqrt(3) / 108 + 1e-15
    curv = sensor_signals(S, arc(kappa), STRAIGHT, x, "curvature", 0.010)
    assert curv == pytest.approx(bend / 0.010, rel=1e-15)
    assert bend_angle(S, STRAIGHT, x, 0.010) == pytest.approx(0.0, abs=1e-15)


def test_bend_sign_turns_toward_plus_z():
    x = np.array([0.05])
    up, down = arc(5.0), arc(-5.0)
    assert bend_angle(S, up, x, 0.01)[0, 0] > 0 > bend_angle(S, down, x, 0.01)[0, 0]


def test_bend_is_measured_from_the_settled_state():
    settled = arc(2.0)[0]
    x = np.array([0.04, 0.07])
    reading = sensor_signals(S, arc([2.0, 7.0]), settled, x, "bend", 0.010)
    assert reading[0] == pytest.approx(0.0, abs=1e-15)
    assert reading[1] == pytest.approx(5.0 * 0.010, abs=2 * (7e-3) ** 3 * np.sqrt(3) / 108 * 2)


def test_strain_of_a_stretched_line_and_of_an_inextensible_arc():
    x = np.array([0.03, 0.06, 0.09])
    # Straight, stretched by lambda: the polyline's arc length is exact.
    strain = axial_strain(S, arc(0.0, stretch=1.02), x, 0.010)
    assert strain == pytest.approx(0.02, abs=1e-13)
    # A bent, inextensible arc: chords shorten each segment by (2/delta) sin(delta/2) - 1
    # = -delta^2 / 24 + delta^4 / 1920 - ... (alternating, decreasing), relative to the
    # straight settled line, so |strain| <= delta^2 / 24 (plus rounding).
    kappa = 12.0
    strain = sensor_signals(S, arc(kappa), STRAIGHT, x, "strain", 0.010)
    assert np.abs(strain).max() <= (kappa * DX) ** 2 / 24 + 1e-12
    assert np.abs(strain).max() >= (kappa * DX) ** 2 / 24 * 0.99   # and not zero: it is read


def test_deflection_and_displacement_of_an_arc():
    kappa, x = 10.0, np.array([0.0332, 0.0968])
    disp = point_displacement(S, arc(kappa), STRAIGHT, x)[0]
    sigma = x - K
    exact = np.stack([np.sin(kappa * sigma) / kappa - sigma, np.zeros(2),
                      (1 - np.cos(kappa * sigma)) / kappa], axis=1)
    # Linear interpolation between samples: error <= dx^2 / 8 * |second derivative| <= kappa.
    assert np.abs(disp - exact).max() <= DX ** 2 / 8 * kappa
    z = sensor_signals(S, arc(kappa), STRAIGHT, x, "deflection")
    assert z[0] == pytest.approx(disp[:, 2], rel=1e-15)


def test_sensor_errors():
    with pytest.raises(SensorError, match="kind"):
        sensor_signals(S, arc(1.0), STRAIGHT, [0.05], "pressure")
    with pytest.raises(SensorError, match="length"):
        sensor_signals(S, arc(1.0), STRAIGHT, [0.05], "bend", 0.0)
    with pytest.raises(SensorError, match="bottom line"):
        sensor_signals(S, arc(1.0), STRAIGHT, [0.2], "deflection")


def test_noise_is_seeded_gaussian_and_quantised():
    clean = np.zeros((20000, 2))
    a = add_noise(clean, 0.1, rng=np.random.default_rng(3))
    b = add_noise(clean, 0.1, rng=np.random.default_rng(3))
    assert np.array_equal(a, b)
    # Sample std of n normal draws has relative spread 1 / sqrt(2 n): 5 of those.
    assert a.std() == pytest.approx(0.1, rel=5 / np.sqrt(2 * a.size))
    q = add_noise(np.linspace(-1, 1, 101), 0.0, 0.25)
    assert np.allclose(q / 0.25, np.round(q / 0.25))
    assert np.abs(q - np.linspace(-1, 1, 101)).max() <= 0.125       # rounding: half a step
    with pytest.raises(SensorError):
        add_noise(clean, 0.1)                          # no generator: not reproducible
    with pytest.raises(SensorError):
        add_noise(clean, -1.0)
