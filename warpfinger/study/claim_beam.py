"""The paper's claim 1: the tip is a weighted sum of the sensors, weights from beam theory.

The paper's points 2-5 sit at s_j = j h, h = L_f / 5 from the clamp edge (L_f = L - k).
The static Euler-Bernoulli equation ``EI w'''' = q``, discretised by the backward fourth
difference over points 2-6, gives the tip deflection as

    w_tip = -w_2 + 4 w_3 - 6 w_4 + 4 w_5 + h^4 q / EI

(:func:`warpfinger.sensing.theory.fd_deflection_formula`); the clamp-constrained
polynomial through the four readings gives a second set of weights
(:func:`~warpfinger.sensing.theory.deflection_formula`). For each level case this module
fits the weights of the same four z deflections to the tip z by least squares (with an
intercept, no penalty) and sets them beside the theory's, and measures what the theory
cannot see: the load term (the part of the tip the weighted sum misses) and the curvature
at the clamp edge. Linear beam theory holds for small rotations; the 10 and 19 kPa cases
show where it stops.
"""

from __future__ import annotations

import numpy as np

__all__ = ["beam_claim", "case_beam_check", "fit_weights", "claim_row"]

ROOT_WINDOW = 0.1
"""Window past the clamp edge over which the root curvature is fitted, as a share of L_f
(half the point spacing h)."""


def fit_weights(readings, tip) -> dict:
    """Least-squares weights and intercept of ``tip ~ readings @ w + b``, with standard errors.

    Args:
        readings: Sensor deflections [m], shape (F, N).
        tip: Tip deflection [m], shape (F,).

    Returns:
        ``weights`` (N,), ``intercept`` [m], ``stderr`` (N,) (from sigma^2 (A^T A)^+, sigma^2
        = SSE / (F - N - 1); inf where the data do not determine a weight), ``condition``
        (of the standardised readings) and ``r2``.
    """
    D = np.asarray(readings, np.float64)
    y = np.asarray(tip, np.float64)
    A = np.column_stack([D, np.ones(len(D))])
    coef, *_ = np.linalg.lstsq(A, y, rcond=None)
    resid = y - A @ coef
    dof = max(len(y) - A.shape[1], 1)
    sigma2 = float(resid @ resid) / dof
    sd = D.std(axis=0)
    Z = (D - D.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    sv = np.linalg.svd(Z, compute_uv=False)
    condition = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    cov = np.linalg.pinv(A.T @ A) * sigma2
    stderr = np.sqrt(np.clip(np.diag(cov)[:-1], 0.0, None))
    if not np.isfinite(condition):
        stderr = np.full(D.shape[1], np.inf)
    return {"weights": coef[:-1], "intercept": float(coef[-1]), "stderr": stderr,
            "condition": condition, "r2": _r2(y, A @ coef)}


def _r2(y, pred) -> float:
    sst = float(((y - y.mean()) ** 2).sum())
    return 1.0 - float(((y - pred) ** 2).sum()) / sst if sst > 0 else float("nan")


def _angles(s, line, x) -> np.ndarray:
    """Inclination of the line's tangent in the x-z plane at rest x [rad], (..., n)."""
    from warpfinger.sensing.sensors import line_tangents

    t = line_tangents(s, line, x)
    return np.arctan2(t[..., 2], t[..., 0])


def root_window(s, clamp_length: float, free_length: float) -> np.ndarray:
    """Rest x of the line samples the root curvature is fitted on [m].

    Those in (k, k + ROOT_WINDOW L_f], less the first past k: its difference stencil
    reaches into the clamp, across the kink in curvature there.
    """
    s = np.asarray(s, np.float64)
    first = int(np.searchsorted(s, clamp_length, side="right"))
    x = s[first + 1:]
    return x[x <= clamp_length + ROOT_WINDOW * free_length + 1e-12]


def root_curvature(s, line, settled, clamp_length: float, free_length: float) -> np.ndarray:
    """Curvature at the clamp edge from settled [1/m], per frame: d(theta)/ds at s = k.

    theta - theta_settled on the samples of :func:`root_window`, fitted by a quadratic in
    (s - k) and extrapolated to s = k (error O(window^2 theta''')). On a coarse mesh the
    bottom line is piecewise linear between nodes, so this is a mean over the window.
    """
    x = root_window(s, clamp_length, free_length)
    if x.size < 3:
        return np.full(np.shape(line)[:-2], np.nan)
    dtheta = _angles(s, line, x) - _angles(s, settled, x)
    V = np.vander(x - clamp_length, 3, increasing=True)
    coef = np.linalg.lstsq(V, np.moveaxis(dtheta, -1, 0).reshape(len(x), -1), rcond=None)[0]
    return coef[1].reshape(dtheta.shape[:-1])


def case_beam_check(case, clamp_length: float) -> dict:
    """Claim 1 on one case: fitted and theory weights, their predictions, the unseen terms.

    Args:
        case: A :class:`~warpfinger.run.runs.Case`.
        clamp_length: k [m].
    """
    from warpfinger.sensing.sensors import paper_points_x, point_displacement
    from warpfinger.sensing.theory import deflection_formula, fd_deflection_formula

    s = np.asarray(case["bottom_line_s_m"], np.float64)
    line, settled = case["bottom_line_m"], case["settled_bottom_line_m"]
    length = float(s[-1])
    free = length - clamp_length
    x = paper_points_x(length, clamp_length)
    disp = point_displacement(s, line, settled, x)           # (F, 6, 3)
    readings, tip = disp[:, 1:5, 2], disp[:, 5, 2]
    fd = fd_deflection_formula(free)
    poly = deflection_formula(x[1:5] - clamp_length, free)
    fit = fit_weights(readings, tip)
    hold = int(np.argmax(np.abs(tip)))
    fd_pred = readings @ fd.weights
    kappa0 = root_curvature(s, line[hold], settled, clamp_length, free)
    # The clamp polynomial w = sum_{j=2..5} c_j s^j through points 2-5 implies w''(0) = 2 c_2.
    u = (x[1:5] - clamp_length)
    c = np.linalg.solve(u[:, None] ** np.arange(2, 6)[None, :], readings[hold])
    tip_angle = _angles(s, line, x[5:]) - _angles(s, settled, x[5:])
    pressure = np.asarray(case["pressure_pa"], np.float64).max()
    return {
        "level_kpa": float(pressure / 1e3),
        "frames": int(len(tip)),
        "peak_tip_z_mm": float(tip[hold] * 1e3),
        "peak_tip_x_mm": float(np.abs(disp[:, 5, 0]).max() * 1e3),
        "peak_angle_deg": float(np.degrees(np.abs(tip_angle).max())),
        "fitted": fit["weights"].tolist(), "stderr": fit["stderr"].tolist(),
        "intercept_mm": fit["intercept"] * 1e3, "condition": fit["condition"],
        "fitted_r2": fit["r2"],
        "difference": (fit["weights"] - fd.weights).tolist(),
        # The difference as the data see it: the RMS of the two predictions' gap.
        "difference_rms_mm": float(np.sqrt(np.mean((readings @ (fit["weights"] - fd.weights))
                                                   ** 2)) * 1e3),
        "fd_r2": _r2(tip, fd_pred),
        "fd_rmse_mm": float(np.sqrt(np.mean((tip - fd_pred) ** 2)) * 1e3),
        "polynomial_r2": _r2(tip, readings @ poly.weights),
        "polynomial_rmse_mm": float(np.sqrt(np.mean((tip - readings @ poly.weights) ** 2))
                                    * 1e3),
        # What the sensors cannot see: h^4 q / EI is the tip the weighted sum misses.
        "load_term_mm": float((tip[hold] - fd_pred[hold]) * 1e3),
        "load_q_over_ei_per_m3": float((tip[hold] - fd_pred[hold]) / fd.load_coefficient),
        "root_curvature_per_m": float(kappa0),
        "root_curvature_polynomial_per_m": float(2.0 * c[0]),
    }


def beam_claim(cases, clamp_length: float) -> dict:
    """Claim 1 on every level case of a run (the smallest level is the small-deflection one).

    Returns:
        ``{"free_length_mm", "h_mm", "positions_mm", "theory": {"fd", "polynomial"},
        "unseen": [...], "small": case name, "cases": {name: case_beam_check(...)}}``.
    """
    from warpfinger.sensing.theory import deflection_formula, fd_deflection_formula

    levels = [c for c in cases if c.kind == "level"]
    if not levels:
        return {}
    length = float(np.asarray(levels[0]["bottom_line_s_m"])[-1])
    free = length - clamp_length
    fd = fd_deflection_formula(free)
    poly = deflection_formula(fd.positions, free)
    per = {c.name: case_beam_check(c, clamp_length) for c in levels}
    return {"free_length_mm": free * 1e3, "h_mm": free / 5 * 1e3,
            "positions_mm": (fd.positions * 1e3).tolist(),
            "theory": {"fd": fd.weights.tolist(), "polynomial": poly.weights.tolist()},
            "unseen": list(fd.unseen) + ["the curvature at the clamp edge (no sensor there)"],
            "small": min(per, key=lambda n: per[n]["level_kpa"]), "cases": per}


def claim_row(beam: dict, target_r2: float) -> tuple[str, str, bool | None]:
    """(measured, rule, passed) of claim 1 for the claims table."""
    if not beam:
        return "no level case", "", None
    small = beam["small"]
    c = beam["cases"][small]
    fitted = ", ".join(f"{w:+.2f}" for w in c["fitted"])
    measured = (f"{small}: the weights (-1, 4, -6, 4) alone give tip z R^2 {c['fd_r2']:.4f} "
                f"(RMSE {c['fd_rmse_mm']:.3f} mm); fitted ({fitted}); "
                + ", ".join(f"{n} {v['fd_r2']:.4f}" for n, v in beam["cases"].items()
                            if n != small))
    rule = f"beam weights, no fit, R^2 > {target_r2} at the smallest level"
    return measured, rule, bool(c["fd_r2"] > target_r2)
