"""Claim 1: fitted deflection weights of points 2-5 against the beam equation's, from run files.

The cantilever cases are closed-form Euler-Bernoulli beams (warpfinger.sensing.theory)
written in the run format (tests/synthetic_runs.py); the finger cases are the kinematic
finger of the same module.
"""

import json

import numpy as np
import pytest

from synthetic_runs import cantilever_line, scene_toml, write_case, write_finger_run
from warpfinger.run.runs import load_case, load_run
from warpfinger.sensing.theory import beam_point_load, beam_uniform_load
from warpfinger.study.claim_beam import beam_claim, case_beam_check, claim_row, root_window
from warpfinger.study.report import _beam_section

LENGTH, CLAMP, WIDTH, HEIGHT = 0.118, 0.012, 0.010, 0.005   # the cantilever scene [m]
LF = LENGTH - CLAMP
H5 = LF / 5.0
SPACING = 2.0e-4        # bottom-line samples; points 2-6 (multiples of 0.2 mm) lie on them
DELTA = 1.0e-6          # tip deflection of each unit shape [m]: small deflection


def tip_moment(s):
    """Clamped beam, unit end moment (M / EI = 1): w = s^2 / 2."""
    s = np.asarray(s, np.float64)
    return s * s / 2.0, s, np.ones_like(s)


def write_beam_case(tmp_path, name, shapes, factors):
    """A level case whose frame f deflects by sum_k factors[f, k] * shape_k (tip DELTA each)."""
    s = np.linspace(0.0, LENGTH, int(round(LENGTH / SPACING)) + 1)
    sigma = np.clip(s - CLAMP, 0.0, None)
    unit = [DELTA / f(np.array([LF]))[0][0] for f in shapes]
    w = factors @ np.stack([u * f(sigma)[0] for u, f in zip(unit, shapes)])
    slope = factors @ np.stack([u * f(sigma)[1] for u, f in zip(unit, shapes)])
    line = cantilever_line(s, CLAMP, w, slope, HEIGHT, y=WIDTH / 2)
    settled = cantilever_line(s, CLAMP, np.zeros(s.size), np.zeros(s.size), HEIGHT,
                              y=WIDTH / 2)
    frames = len(factors)
    path = write_case(tmp_path, name=name, kind="level", level_pa=100.0, seed=-1,
                      time=np.arange(frames) / 100.0, pressure=np.full(frames, 100.0), s=s,
                      line=line, settled=settled, theta=np.arctan(slope),
                      toml=scene_toml("cantilever"), length=LENGTH, clamp=CLAMP)
    return load_case(path), unit, np.abs(slope).max()


def test_fitted_weights_are_the_fourth_difference_on_a_small_load_cantilever(tmp_path):
    # Loads at or before point 2 (s <= h) and at the tip leave w cubic on [s_2, L_f] with
    # q = 0 there, where w_tip = -w2 + 4 w3 - 6 w4 + 4 w5 holds exactly (EI w'''' = 0).
    # Four such shapes with independent histories determine the four weights.
    shapes = [lambda s: beam_point_load(s, LF, LF), tip_moment,
              lambda s: beam_point_load(s, H5, LF), lambda s: beam_point_load(s, H5 / 2, LF)]
    t = np.linspace(0.0, 1.0, 80)
    factors = np.stack([np.sin(2 * np.pi * t), t ** 2, np.cos(3 * np.pi * t), 0.5 - t], axis=1)
    case, _, max_slope = write_beam_case(tmp_path, "p00kPa", shapes, factors)
    out = case_beam_check(case, CLAMP)
    # The readings carry one error: the bottom fibre sits (H/2)(1 - cos theta) <= H theta^2/4
    # above the neutral axis (tests/synthetic_runs.py, cantilever_line), in the readings D and
    # the tip y alike (points on sample nodes: no interpolation error). To first order the
    # least-squares solution of [D 1] c = y moves by ||[D 1]^+||_2 (||e|| + ||E||_F |c|),
    # ||e|| <= sqrt(F) delta, ||E||_F <= sqrt(4 F) delta; twice that covers the second order.
    delta = HEIGHT * max_slope ** 2 / 4
    from warpfinger.sensing.sensors import paper_points_x, point_displacement

    x = paper_points_x(LENGTH, CLAMP)
    D = point_displacement(case["bottom_line_s_m"], case["bottom_line_m"],
                           case["settled_bottom_line_m"], x)[:, 1:5, 2]
    A = np.column_stack([D, np.ones(len(D))])
    frames = len(D)
    c_norm = np.linalg.norm([-1.0, 4.0, -6.0, 4.0, 0.0])
    bound = 2 * np.linalg.norm(np.linalg.pinv(A), 2) * (np.sqrt(frames) + np.sqrt(4 * frames)
                                                        * c_norm) * delta
    assert 0 < bound < 0.05                            # a bound that still says something
    np.testing.assert_allclose(out["fitted"], [-1.0, 4.0, -6.0, 4.0], rtol=0, atol=bound)
    assert np.max(np.abs(out["difference"])) <= bound
    # The beam weights then predict the tip to within the same fibre offset, 16 delta per
    # frame (1 + sum |w_i|).
    assert out["fd_rmse_mm"] <= 16 * delta * 1e3


def test_load_term_and_root_curvature_of_a_uniform_load(tmp_path):
    # Uniform load: w quartic, so w_tip - (-w2 + 4 w3 - 6 w4 + 4 w5) = h^4 q / EI exactly,
    # and the clamp polynomial through points 2-5 (degree <= 5) is exact too.
    factors = np.linspace(0.0, 1.0, 11)[:, None]
    case, unit, max_slope = write_beam_case(tmp_path, "p00kPa", [lambda s: beam_uniform_load(
        s, LF)], factors)
    q_over_ei = unit[0]                      # the peak frame: factor 1, q / EI = unit
    out = case_beam_check(case, CLAMP)
    delta = HEIGHT * max_slope ** 2 / 4      # fibre offset, as above; 16 delta on the sum
    assert out["load_term_mm"] == pytest.approx(H5 ** 4 * q_over_ei * 1e3, abs=16 * delta * 1e3)
    assert out["load_q_over_ei_per_m3"] == pytest.approx(q_over_ei, abs=16 * delta / H5 ** 4)
    # Root curvature kappa(0) = L_f^2 q / (2 EI). The bottom fibre's tangent angle is exactly
    # atan(w') (a rigid section turning with it), whose slope at s = 0 is w''(0). The quadratic
    # fit on the window's samples x_i misses the cubic term, |theta'''| x_i^3 / 6 (theta''' =
    # q/EI to O(w'^2): 1.01 q/EI), and the second-order gradient errs by dx^2 / 6 |w'''| <=
    # dx^2 L_f q/EI / 6 (samples on nodes: no interpolation); both pass through the fit's
    # slope row g.
    xs = root_window(case["bottom_line_s_m"], CLAMP, LF) - CLAMP
    g = np.linalg.pinv(np.vander(xs, 3, increasing=True))[1]
    err = np.abs(g) @ (1.01 * q_over_ei * xs ** 3 / 6 + SPACING ** 2 * LF * q_over_ei / 6)
    kappa0 = LF ** 2 * q_over_ei / 2
    assert out["root_curvature_per_m"] == pytest.approx(kappa0, abs=err)
    assert err < 0.1 * kappa0
    assert out["root_curvature_polynomial_per_m"] == pytest.approx(kappa0, rel=1e-6)


def test_finger_claim_table_is_finite_and_in_the_report(tmp_path):
    write_finger_run(tmp_path, random_seed=None)
    beam = beam_claim(load_run(tmp_path), 0.012)
    assert list(beam["cases"]) == ["p04kPa", "p10kPa", "p19kPa"] and beam["small"] == "p04kPa"
    assert beam["theory"]["fd"] == [-1.0, 4.0, -6.0, 4.0]
    numbers = [v for c in beam["cases"].values() for v in c.values()]
    flat = np.concatenate([np.ravel(np.asarray(v, np.float64)) for v in numbers])
    assert np.all(np.isfinite(flat))
    # Rotation grows with pressure: 4 kPa is the small-deflection case.
    angles = [c["peak_angle_deg"] for c in beam["cases"].values()]
    assert angles == sorted(angles) and angles[0] < 15
    beam = json.loads(json.dumps(beam))       # as study.json holds it
    text = "\n".join(_beam_section({"beam": beam}))
    for name, c in beam["cases"].items():
        assert f"| {name}" in text
        assert f"{c['fd_r2']:.4f}" in text
    measured, rule, passed = claim_row(beam, 0.99)
    assert passed == (beam["cases"]["p04kPa"]["fd_r2"] > 0.99)
    assert f"{beam['cases']['p04kPa']['fd_r2']:.4f}" in measured
