"""Euler-Bernoulli tip weights against closed forms, and fitted readout weights against theory.

References: the clamped-beam solutions of warpfinger.sensing.theory (w = F s^2 (3a - s) / (6 EI)
for a point load at a, q (s^4 - 4 L s^3 + 6 L^2 s^2) / (24 EI) for a uniform load), and
w(L_f) = integral_0^L_f (L_f - s) kappa(s) ds (docs/paper.md).
"""

import importlib.util

import numpy as np
import pytest

from synthetic_runs import cantilever_line
from warpfinger.sensing.readout import fit_ridge
from warpfinger.sensing.sensors import sensor_signals
from warpfinger.sensing.theory import (TheoryError, beam_linear_load, beam_point_load,
                               beam_uniform_load, curvature_formula, deflection_formula,
                               fd_curvature_formula, fd_deflection_formula, tip_deflection)

LENGTH, CLAMP, HEIGHT = 0.118, 0.012, 0.005      # the cantilever scene [m]
LF = LENGTH - CLAMP                              # free length [m]
H5 = LF / 5                                      # paper point spacing [m]
EPS = np.finfo(float).eps


def loads():
    return {"tip": lambda s: beam_point_load(s, LF, LF),
            "uniform": lambda s: beam_uniform_load(s, LF),
            "linear": lambda s: beam_linear_load(s, LF)}


# --- Closed forms -----------------------------------------------------------------------

@pytest.mark.parametrize("name,tip", [("tip", LF ** 3 / 3), ("uniform", LF ** 4 / 8),
                                      ("linear", LF ** 4 / 30)])
def test_beam_solutions_are_clamped_and_integrate_their_curvature(name, tip):
    s = np.linspace(0.0, LF, 2001)
    w, slope, kappa = loads()[name](s)
    assert w[0] == 0.0 and slope[0] == 0.0                      # clamp: w(0) = w'(0) = 0
    assert w[-1] == pytest.approx(tip, rel=1e-13)
    # w' = integral kappa, checked by central differences of the slope (O(ds^2), exact for
    # the quadratic slope of a tip load; ds^2 |kappa''| / 6 relative otherwise).
    ds = s[1] - s[0]
    fd = (slope[2:] - slope[:-2]) / (2 * ds)
    assert np.allclose(fd, kappa[1:-1], rtol=0, atol=ds ** 2 * 2 * LF + 1e-12 * LF)
    # w(L) = integral (L - s) kappa ds; Simpson is exact to rounding for these polynomials.
    assert tip_deflection(lambda x: loads()[name](x)[2], LF) == pytest.approx(tip, rel=1e-12)


def test_point_load_inside_the_span():
    a = 0.4 * LF
    w, slope, kappa = beam_point_load(np.array([a, LF]), a, LF)
    assert w[0] == pytest.approx(a ** 3 / 3, rel=1e-14)           # F a^3 / (3 EI) under the load
    assert w[1] == pytest.approx(a * a * (3 * LF - a) / 6, rel=1e-14)
    assert slope[1] == pytest.approx(a * a / 2, rel=1e-14) and kappa[1] == 0.0


# --- Finite-difference forms -------------------------------------------------------------

def test_fourth_difference_is_exact_for_uniform_and_tip_loads():
    f = fd_deflection_formula(LF)
    assert f.weights.tolist() == [-1.0, 4.0, -6.0, 4.0]
    assert f.positions == pytest.approx(H5 * np.arange(1, 5), rel=1e-15)
    assert f.load_coefficient == pytest.approx(H5 ** 4, rel=1e-15)
    # A quartic's fourth difference is h^4 w'''' = h^4 q / EI exactly; a cubic's is 0.
    for name, q in [("uniform", 1.0), ("tip", 0.0)]:
        w, _, _ = loads()[name](f.positions)
        tip = loads()[name](np.array([LF]))[0][0]
        # rounding: the alternating sum of 16 |w| sized terms, a few ulps each
        assert f.predict(w, q) == pytest.approx(tip, abs=64 * EPS * np.abs(w).max())


def test_curvature_double_sum_is_the_trapezoid_rule():
    f = fd_curvature_formula(LF, 5, root="measured")
    # h (L - s_i) at the interior, h L / 2 at the root.
    assert f.weights == pytest.approx(np.array([LF * H5 / 2] + [H5 * (LF - j * H5)
                                                                for j in range(1, 5)]), rel=1e-14)
    g = fd_curvature_formula(LF, 5)   # kappa_0 = 2 kappa_1 - kappa_2 + h^2 q / EI
    assert g.weights / H5 ** 2 == pytest.approx([9.0, 0.5, 2.0, 1.0], rel=1e-14)
    assert g.load_coefficient == pytest.approx(2.5 * H5 ** 4, rel=1e-14)
    # A tip load's kappa is linear, so the integrand f = (L - s) kappa = (L - s)^2 is a
    # quadratic, on which the trapezoid rule overestimates by L h^2 f'' / 12 = L h^2 / 6,
    # relative h^2 / (2 L^2) = 1 / 50 (kappa_0 is extrapolated exactly: kappa is linear).
    k = beam_point_load(g.positions, LF, LF)[2]
    assert g.predict(k) / (LF ** 3 / 3) - 1 == pytest.approx(0.5 / 25, rel=1e-12)


def _order(root):
    """Error of the tip from equally spaced curvature sensors under a uniform load, vs h."""
    errs, hs = [], []
    for n in (5, 10, 20, 40, 80):
        h = LF / n
        pos = h * np.arange(0 if root == "measured" else 1, n)
        f = curvature_formula(pos, LF, root=root)
        kappa = beam_uniform_load(pos, LF)[2]
        # q / EI = 1: the load term makes the extrapolated root exact, leaving the interior.
        errs.append(abs(f.predict(kappa, 1.0 if root == "extrapolate" else 0.0)
                        / (LF ** 4 / 8) - 1))
        hs.append(h)
    return np.polyfit(np.log(hs), np.log(errs), 1)[0]


def test_convergence_orders_of_the_root_rules():
    # docs/paper.md: trapezoid weights converge as O(h^2); dropping the root term is O(h).
    assert _order("measured") == pytest.approx(2.0, abs=0.1)
    assert _order("extrapolate") == pytest.approx(2.0, abs=0.1)
    assert _order("drop") == pytest.approx(1.0, abs=0.1)


@pytest.mark.parametrize("sensor_length", [0.0, 0.004, 0.010])
def test_curvature_formula_exact_for_kinks_at_sensor_sites(sensor_length):
    # kappa of point loads at sensor sites (and the tip) is piecewise linear with kinks at
    # nodes only, so the hat-function weights are exact, point or window sensors alike.
    pos = np.array([0.15, 0.33, 0.52, 0.70, 0.91]) * LF
    f = curvature_formula(pos, LF, sensor_length=sensor_length)
    for a in list(pos[1:]) + [LF]:
        if sensor_length == 0:
            reading = beam_point_load(pos, a, LF)[2]
        else:
            sl = lambda x: beam_point_load(x, a, LF)[1]   # noqa: E731
            reading = (sl(pos + sensor_length / 2) - sl(pos - sensor_length / 2)) / sensor_length
        tip = beam_point_load(np.array([LF]), a, LF)[0][0]
        assert f.predict(reading) == pytest.approx(tip, rel=1e-12)
    assert any("clamp edge" in u for u in f.unseen)


def test_extrapolated_root_with_load_term_is_exact_for_a_uniform_load_at_the_root():
    # The root closure kappa(0) = linear extrapolation + c p1 p2 / 2 is exact for kappa'' = c;
    # with sensors at every node of a fine grid the remaining interior error is O(h^2).
    pos = np.array([0.1, 0.2]) * LF
    kappa = beam_uniform_load(np.concatenate(([0.0], pos)), LF)[2]
    slope = (kappa[2] - kappa[1]) / (pos[1] - pos[0])
    linear = kappa[1] - slope * pos[0]
    assert linear + 1.0 * pos[0] * pos[1] / 2 == pytest.approx(kappa[0], rel=1e-14)


def test_deflection_formula_exact_for_polynomial_deflections():
    pos = np.array([0.2, 0.45, 0.7]) * LF           # N = 3: exact to degree 4
    f = deflection_formula(pos, LF)
    for name in ("tip", "uniform"):
        w = loads()[name](pos)[0]
        tip = loads()[name](np.array([LF]))[0][0]
        assert f.predict(w) == pytest.approx(tip, rel=1e-11)
    # A kink in w''' (point load between sensors) is not a polynomial: not exact.
    w = beam_point_load(pos, 0.55 * LF, LF)[0]
    assert abs(f.predict(w) / beam_point_load(np.array([LF]), 0.55 * LF, LF)[0][0] - 1) > 1e-3


@pytest.mark.parametrize("call", [
    lambda: curvature_formula([0.05, 0.03], LF),
    lambda: curvature_formula([0.05, 0.2], LF),
    lambda: curvature_formula([0.05], LF, root="extrapolate"),
    lambda: curvature_formula([0.01, 0.05], LF, root="nonsense"),
    lambda: curvature_formula([0.003, 0.05], LF, sensor_length=0.01),
    lambda: fd_deflection_formula(LF, 4),
])
def test_theory_rejects_what_it_cannot_do(call):
    with pytest.raises(TheoryError):
        call()


# --- Fitted readout weights against theory ------------------------------

SPACING = 0.25e-3       # bottom line samples [m]; docs/run-format.md allows 1 mm or finer,
                        # and the reading error bound below scales as SPACING^2
SENSOR_LENGTH = 0.010   # bend sensors of the default scene [m]
DELTA = 1e-3 * LF       # tip deflection of each load case: small deflection


def beam_run(shapes, weights):
    """Bottom lines (F, M, 3) of load combinations, with the closed-form readings and tips.

    Args:
        shapes: Unit load functions s -> (w, w', kappa).
        weights: (F, len(shapes)) load factors (each shape scaled to tip deflection DELTA).
    """
    s = np.linspace(0.0, LENGTH, int(round(LENGTH / SPACING)) + 1)
    sigma = np.clip(s - CLAMP, 0.0, None)
    unit = [DELTA / f(np.array([LF]))[0][0] for f in shapes]
    w = np.stack([sum(c * u * f(sigma)[0] for c, u, f in zip(row, unit, shapes))
                  for row in weights])
    slope = np.stack([sum(c * u * f(sigma)[1] for c, u, f in zip(row, unit, shapes))
                      for row in weights])
    lines = cantilever_line(s, CLAMP, w, slope, HEIGHT)
    settled = cantilever_line(s, CLAMP, np.zeros(s.size), np.zeros(s.size), HEIGHT)
    pos = H5 * np.arange(1, 5)                         # paper points 2-5, from the clamp

    def exact_mean_curvature(row):
        sl = lambda x: sum(c * u * f(x)[1] for c, u, f in zip(row, unit, shapes))  # noqa: E731
        return (sl(pos + SENSOR_LENGTH / 2) - sl(pos - SENSOR_LENGTH / 2)) / SENSOR_LENGTH

    exact = np.stack([exact_mean_curvature(row) for row in weights])
    tips = np.array([sum(c * u * f(np.array([LF]))[0][0] for c, u, f in zip(row, unit, shapes))
                     for row in weights])
    readings = sensor_signals(s, lines, settled, CLAMP + pos, "curvature", SENSOR_LENGTH)
    measured_tip = lines[:, -1, 2] - settled[-1, 2]
    kappa_slope = max(abs(u) for u in unit)            # |kappa'| of a unit point load is 1
    return readings, measured_tip, exact, tips, np.abs(slope).max(), kappa_slope


def reading_error_bound(max_slope, kappa_slope, frames):
    """A priori bound on ||K_read - K_exact||_F and ||tip_read - tip||_2.

    Per sensor end, the tangent inclination errs by the second-order gradient (dx^2 / 6
    |w'''|) plus linear interpolation between samples (dx^2 / 8 |w'''|), under dx^2 / 3
    |kappa'|, and by atan(u) - u <= u^3 / 3 (small deflection); the mean curvature divides
    the difference of two ends by l. The tip marker sits h/2 (1 - cos theta) <= h theta^2 / 4
    above the deflection.
    """
    per_end = SPACING ** 2 / 3 * kappa_slope + max_slope ** 3 / 3
    reading = 2 * per_end / SENSOR_LENGTH
    return np.sqrt(frames * 4) * reading, np.sqrt(frames) * HEIGHT * max_slope ** 2 / 4


def test_fitted_curvature_weights_match_theory():
    # Four independent load cases for four sensors: point loads at paper points 3, 4, 5 and
    # at the tip. Their curvature is piecewise linear with kinks at sensor sites, for which
    # the theory is exact; six random mixtures make the fit overdetermined.
    shapes = [lambda s, a=a: beam_point_load(s, a, LF) for a in (2 * H5, 3 * H5, 4 * H5, LF)]
    rng = np.random.default_rng(6)
    weights = np.vstack([np.eye(4), rng.normal(size=(6, 4))])
    K, y, K_exact, y_exact, max_slope, kappa_slope = beam_run(shapes, weights)
    theory = curvature_formula(H5 * np.arange(1, 5), LF, sensor_length=SENSOR_LENGTH)
    # The theory is exact on the closed forms (rounding of a 4-term sum).
    assert np.abs(K_exact @ theory.weights - y_exact).max() <= 1e-12 * DELTA
    e_K, e_y = reading_error_bound(max_slope, kappa_slope, len(y))
    assert np.linalg.norm(K - K_exact) <= e_K and np.linalg.norm(y - y_exact) <= e_y
    fit = fit_ridge(K, y, alpha=0.0, intercept=False)     # no intercept, no regularisation
    err = np.linalg.norm(fit.coef[:, 0] - theory.weights) / np.linalg.norm(theory.weights)
    # Least squares perturbation with an exact model: ||dw|| <= (||dy|| + ||dK|| ||w||) /
    # (sigma_min(K) - ||dK||).
    sigma_min = np.linalg.svd(K_exact, compute_uv=False)[-1]
    bound = (e_y + e_K * np.linalg.norm(theory.weights)) / (sigma_min - e_K) \
        / np.linalg.norm(theory.weights)
    print(f"fitted vs theory curvature weights: relative error {err:.2e} (bound {bound:.2e})")
    assert err <= bound
    assert bound < 0.05                                  # the 5 %, with margin
    assert fit.intercept == pytest.approx([0.0])


def test_predictions_agree_even_where_weights_are_not_identifiable():
    # Two load shapes for four sensors: the weights are not determined (least squares takes
    # the minimum-norm ones), yet on any mixture of those shapes the fitted readout and the
    # theory predict the same tip, within the theory's own error for each shape, which
    # the closed forms give (tip load: exact; uniform load: the O(h^2) interior error).
    shapes = [loads()["tip"], loads()["uniform"]]
    rng = np.random.default_rng(7)
    train, test = rng.normal(size=(8, 2)), rng.normal(size=(5, 2))
    K, y, *_ = beam_run(shapes, train)
    fit = fit_ridge(K, y, alpha=0.0, intercept=False)
    theory = curvature_formula(H5 * np.arange(1, 5), LF, sensor_length=SENSOR_LENGTH)
    assert np.linalg.norm(fit.coef[:, 0] - theory.weights) > 0.05 * np.linalg.norm(
        theory.weights)                                  # not the theory weights ...
    Kt, yt, Kt_exact, yt_exact, max_slope, kappa_slope = beam_run(shapes, test)
    # ... but the same predictions: theory error per unit shape from the closed forms.
    _, _, Ku, yu, *_ = beam_run(shapes, np.eye(2))
    shape_err = np.abs(Ku @ theory.weights - yu)          # (tip: ~0, uniform: ~1.8 %)
    allowed = np.abs(test) @ shape_err
    e_K, e_y = reading_error_bound(max_slope, kappa_slope, 1)
    pipeline = e_K * (np.linalg.norm(theory.weights) + np.linalg.norm(fit.coef)) + 2 * e_y
    gap = np.abs(fit.predict(Kt)[:, 0] - Kt @ theory.weights)
    assert np.all(gap <= allowed + pipeline)
    assert np.abs(fit.predict(Kt)[:, 0] - yt).max() <= pipeline * 10   # and both near the truth


# --- Hook: real coarse simulated runs ---------------------------------------------------

def _physics_device():
    """A CUDA device when there is one, else the CPU (the quasi-static frames are Newton
    solves, seconds on the CPU; they took minutes of dynamic relaxation before)."""
    import warp as wp

    wp.init()
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"


@pytest.mark.slow
@pytest.mark.skipif(importlib.util.find_spec("warpfinger.run.simulate") is None,
                    reason="warpfinger.run.simulate not written yet")
def test_theory_on_simulated_cantilever(tmp_path):
    # HOOK: the small-deflection cantilever scene, simulated coarsely under a constant tip
    # load (quasi-static frames). Its curvature is linear, for which the theory weights of
    # the four paper-point bend sensors are exact, and w(L) = integral (L - s) w'' ds is
    # kinematics, whatever the mesh's bending stiffness. Left: the slope at the clamp edge
    # (the clamp holds nodes, not a section) and shear, 3 E I / (kappa G A L^2) ~ 0.2 % here;
    # the 5 % is the tolerance.
    import importlib

    device = _physics_device()
    sim = importlib.import_module("warpfinger.run.simulate")
    from warpfinger.run.cases import CaseSpec
    from warpfinger.run.runs import load_run
    from warpfinger.scene import load_scene
    from warpfinger.run.schedule import Constant

    scene = load_scene("cantilever", ["mesh.max_size_mm=2.5", "mesh.min_layers=2"])
    force = max(scene.tip_load.levels)
    case = CaseSpec(name="tip_constant", kind="level", load="tip_load",
                    schedule=Constant(level=force), level=force)
    duration = 2.0 / scene.output.frame_rate                # frames 1, 2: relaxed, loaded
    if hasattr(sim, "run_scene"):
        sim.run_scene(scene, [case], tmp_path)
    else:
        sim.simulate(scene, [case], tmp_path, device=device, quasi_static=True,
                     duration=duration, stream=None)
    (run,) = load_run(tmp_path)
    free = scene.geometry.length - scene.clamp.length
    pos = free / 5 * np.arange(1, 5)
    theory = curvature_formula(pos, free, sensor_length=scene.sensors.length)
    readings = sensor_signals(run["bottom_line_s_m"], run["bottom_line_m"],
                              run["settled_bottom_line_m"], scene.clamp.length + pos,
                              "curvature", scene.sensors.length)
    tip = run.tip_displacement[:, 2]
    loaded = np.abs(tip) > 0.5 * np.abs(tip).max()
    assert loaded.sum() >= 1
    ratio = theory.predict(readings[loaded]) / tip[loaded]
    print(f"simulated cantilever: theory / simulated tip = {ratio}")
    assert np.all(np.abs(ratio - 1) < 0.05)
