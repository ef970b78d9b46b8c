"""Linear (or polynomial) readouts y(t) = v0 + sum_i v_i w_i(t), fitted by ridge regression.

Two ways in, one model:

- :func:`fit_ridge` and :func:`fit_ridge_cv` fit one readout on arrays (the reference
  implementation; also the no-intercept, no-regularisation fit of the theory check).
- :class:`BlockStats` with :func:`ridge_from_stats` and :func:`sse_from_stats` do the same
  fit for thousands of sensor subsets at once from sufficient statistics (Gram matrices
  per block of frames), which is what makes an exhaustive sweep fast.

Ridge is solved on standardised features: with the training means and standard
deviations, R = corr(X) and r = cov(X, y) / std(X), ``(R + alpha I) beta = r``, and
``v = beta / std``, ``v0 = mean(y) - mean(X) . v``. alpha is dimensionless, so one grid
serves every sensor kind. Scores are R^2 per target against the scored series' own mean,
and RMSE; alpha is chosen by cross-validation over groups (runs or blocks in time),
never by leaving out single, autocorrelated samples.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations_with_replacement

import numpy as np

from warpfinger.errors import WarpfingerError

__all__ = ["ReadoutError", "DEFAULT_ALPHAS", "r2_score", "rmse", "polynomial_terms",
           "polynomial_features", "Readout", "fit_ridge", "group_folds", "time_blocks",
           "fit_ridge_cv", "BlockStats", "ridge_from_stats", "sse_from_stats"]

DEFAULT_ALPHAS = np.logspace(-10, 1, 12)
"""Ridge penalties tried by cross-validation (dimensionless: features are standardised)."""
_CONSTANT = 1e-12  # a feature whose standard deviation is below this (relative) is constant


class ReadoutError(WarpfingerError):
    """Data a readout cannot be fitted or scored on."""


# --- Scores -------------------------------------------------------------------------------

def r2_score(y, y_pred) -> np.ndarray:
    """Coefficient of determination per column, 1 - SSE / SST about the column's mean.

    A perfect prediction gives 1, predicting the mean gives 0; a constant target gives NaN.
    Shapes (F,) or (F, T); returns () or (T,).
    """
    y, y_pred = np.asarray(y, np.float64), np.asarray(y_pred, np.float64)
    sse = ((y - y_pred) ** 2).sum(axis=0)
    sst = ((y - y.mean(axis=0)) ** 2).sum(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sst > 0, 1.0 - sse / np.where(sst > 0, sst, 1.0), np.nan)


def rmse(y, y_pred) -> np.ndarray:
    """Root mean square error per column, in the unit of y."""
    y, y_pred = np.asarray(y, np.float64), np.asarray(y_pred, np.float64)
    return np.sqrt(((y - y_pred) ** 2).mean(axis=0))


# --- Features -----------------------------------------------------------------------------

def polynomial_terms(inputs: int, degree: int) -> list[tuple[int, ...]]:
    """Monomials of degree 1..degree in ``inputs`` variables, as tuples of input indices.

    Order: all degree-1 terms (0,), (1,), ..., then degree 2 (0, 0), (0, 1), ... .
    """
    if degree < 1:
        raise ReadoutError(f"polynomial degree {degree}: must be >= 1")
    return [t for d in range(1, degree + 1)
            for t in combinations_with_replacement(range(inputs), d)]


def polynomial_features(X, degree: int = 1) -> np.ndarray:
    """The monomials of :func:`polynomial_terms` evaluated on X (F, n) -> (F, terms)."""
    X = np.asarray(X, np.float64)
    terms = polynomial_terms(X.shape[1], degree)
    return np.stack([np.prod(X[:, list(t)], axis=1) for t in terms], axis=1)


# --- One readout --------------------------------------------------------------------------

@dataclass(frozen=True)
class Readout:
    """A fitted readout: ``y = intercept + polynomial_features(X, degree) @ coef``.

    Attributes:
        degree: Polynomial degree of the features (1: linear).
        coef: Weights, shape (terms, T), in target units per feature unit.
        intercept: v0, shape (T,), in target units (0 without an intercept).
        alpha: Ridge penalty of each target, shape (T,).
    """

    degree: int
    coef: np.ndarray
    intercept: np.ndarray
    alpha: np.ndarray

    def predict(self, X) -> np.ndarray:
        """Predicted targets, shape (F, T), from sensor readings X (F, n)."""
        return self.intercept + polynomial_features(X, self.degree) @ self.coef


def _as_2d(Y):
    Y = np.asarray(Y, np.float64)
    return (Y[:, None], True) if Y.ndim == 1 else (Y, False)


def fit_ridge(X, Y, alpha=0.0, *, intercept: bool = True, degree: int = 1) -> Readout:
    """Fit a ridge readout on arrays.

    Args:
        X: Sensor readings, shape (F, n).
        Y: Targets, shape (F,) or (F, T).
        alpha: Penalty >= 0, a scalar or one per target. 0 is ordinary least squares
            (solved by ``lstsq``, so exactly collinear sensors are allowed).
        intercept: Fit v0; without it features are scaled by their RMS, not centred.
        degree: Polynomial degree of the features.
    """
    Phi = polynomial_features(X, degree)
    Y, _ = _as_2d(Y)
    if Phi.shape[0] != Y.shape[0] or Phi.shape[0] < 2:
        raise ReadoutError(f"readings have {Phi.shape[0]} frames and targets {Y.shape[0]}: "
                           "need the same number, at least 2")
    alphas = np.broadcast_to(np.asarray(alpha, np.float64), (Y.shape[1],)).copy()
    if np.any(alphas < 0) or not np.all(np.isfinite(alphas)):
        raise ReadoutError(f"ridge alpha {alphas.tolist()}: must be finite and >= 0")
    mx = Phi.mean(axis=0) if intercept else np.zeros(Phi.shape[1])
    my = Y.mean(axis=0) if intercept else np.zeros(Y.shape[1])
    Xc, Yc = Phi - mx, Y - my
    d = np.sqrt((Xc ** 2).mean(axis=0))
    d = np.where(d > _CONSTANT * max(d.max(), 1e-300), d, 1.0)
    Z = Xc / d
    coef = np.empty((Phi.shape[1], Y.shape[1]))
    n = Phi.shape[0]
    for t, a in enumerate(alphas):
        if a == 0:
            coef[:, t] = np.linalg.lstsq(Z, Yc[:, t], rcond=None)[0]
        else:
            coef[:, t] = np.linalg.solve(Z.T @ Z / n + a * np.eye(Z.shape[1]), Z.T @ Yc[:, t] / n)
    coef /= d[:, None]
    return Readout(degree=degree, coef=coef, intercept=my - mx @ coef, alpha=alphas)


def group_folds(groups) -> list[tuple[np.ndarray, np.ndarray]]:
    """Leave-one-group-out folds: (train indices, held-out indices) for each group.

    Every sample of the held-out group is out of the training set, so a fold never
    trains on frames of the series it scores.
    """
    groups = np.asarray(groups)
    labels = np.unique(groups)
    if labels.size < 2:
        raise ReadoutError("cross-validation needs at least two groups (runs or time blocks)")
    return [(np.flatnonzero(groups != g), np.flatnonzero(groups == g)) for g in labels]


def time_blocks(frames: int, count: int = 5) -> np.ndarray:
    """Labels 0..count-1 of ``count`` contiguous blocks of nearly equal length in time."""
    if count < 2 or frames < count:
        raise ReadoutError(f"{frames} frames cannot make {count} time blocks (need >= 2 blocks, "
                           "one frame each)")
    return np.minimum((np.arange(frames) * count) // frames, count - 1)


def fit_ridge_cv(X, Y, groups, alphas=DEFAULT_ALPHAS, *, degree: int = 1) -> Readout:
    """Ridge readout with alpha chosen per target by leave-one-group-out cross-validation.

    The chosen alpha minimises the summed squared error over the held-out groups; the
    readout is then refitted on all frames.
    """
    Y, _ = _as_2d(Y)
    alphas = np.asarray(alphas, np.float64)
    sse = np.zeros((alphas.size, Y.shape[1]))
    for train, held in group_folds(groups):
        for i, a in enumerate(alphas):
            model = fit_ridge(X[train], Y[train], a, degree=degree)
            sse[i] += ((Y[held] - model.predict(X[held])) ** 2).sum(axis=0)
    best = alphas[np.argmin(sse, axis=0)]
    return fit_ridge(X, Y, best, degree=degree)


# --- Many subsets at once: sufficient statistics -------------------------------------------

@dataclass(frozen=True)
class BlockStats:
    """Sufficient statistics of blocks of frames, for features Phi (P) and targets Y (T).

    Attributes:
        n: Frames per block, shape (B,).
        sx: Sum of Phi, (B, P). sy: sum of Y, (B, T).
        sxx: Phi^T Phi, (B, P, P). sxy: Phi^T Y, (B, P, T). syy: sum of Y^2, (B, T).
    """

    n: np.ndarray
    sx: np.ndarray
    sy: np.ndarray
    sxx: np.ndarray
    sxy: np.ndarray
    syy: np.ndarray

    @classmethod
    def from_blocks(cls, features: list[np.ndarray], targets: list[np.ndarray]) -> BlockStats:
        """Statistics of each (features (F_b, P), targets (F_b, T)) block."""
        return cls(n=np.array([f.shape[0] for f in features], dtype=np.float64),
                   sx=np.stack([f.sum(axis=0) for f in features]),
                   sy=np.stack([y.sum(axis=0) for y in targets]),
                   sxx=np.stack([f.T @ f for f in features]),
                   sxy=np.stack([f.T @ y for f, y in zip(features, targets)]),
                   syy=np.stack([(y * y).sum(axis=0) for y in targets]))

    def total(self, mask) -> BlockStats:
        """The statistics of the union of the blocks where ``mask`` is True (no block axis)."""
        m = np.asarray(mask, dtype=bool)
        return BlockStats(*(a[m].sum(axis=0) for a in
                            (self.n, self.sx, self.sy, self.sxx, self.sxy, self.syy)))


def _standardised(st: BlockStats):
    """Means, standard deviations, correlation R and scaled cross-covariance r."""
    n = st.n
    mx, my = st.sx / n, st.sy / n
    cov = st.sxx / n - np.outer(mx, mx)
    cxy = st.sxy / n - np.outer(mx, my)
    d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    d = np.where(d > _CONSTANT * max(d.max(), 1e-300), d, 1.0)
    return mx, my, d, cov / np.outer(d, d), cxy / d[:, None]


def ridge_from_stats(st: BlockStats, idx: np.ndarray, alphas) -> tuple[np.ndarray, np.ndarray]:
    """Ridge fits of many feature subsets and penalties at once.

    One symmetric eigendecomposition per subset, ``R_S = V diag(lam) V^T``, serves every
    alpha: ``beta = V diag(1 / (lam + alpha)) V^T r_S``.

    Args:
        st: Training statistics (summed over the training blocks).
        idx: Feature columns of each subset, shape (S, p), int.
        alphas: Penalties, shape (A,).

    Returns:
        (weights (S, A, p, T), intercepts (S, A, T)) in the features' and targets' units.
    """
    if st.n < 2:
        raise ReadoutError("a training set needs at least 2 frames")
    alphas = np.asarray(alphas, np.float64)
    mx, my, d, R, r = _standardised(st)
    lam, V = np.linalg.eigh(R[idx[:, :, None], idx[:, None, :]])
    z = np.einsum("spq,spt->sqt", V, r[idx])                       # V^T r_S
    z = z[:, None] / (lam[:, None, :, None] + alphas[None, :, None, None])
    w = np.einsum("spq,saqt->sapt", V, z) / d[idx][:, None, :, None]
    b = my - np.einsum("sp,sapt->sat", mx[idx], w)
    return w, b


def sse_from_stats(st: BlockStats, idx: np.ndarray, w: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Summed squared error of fits (w, b) on the frames of statistics ``st``.

    ``SSE = sum (y - b - phi.w)^2 = syy - 2 b sy - 2 w.sxy + n b^2 + 2 b w.sx + w.sxx.w``.

    Args:
        st: Statistics of the scored frames (no block axis).
        idx: (S, p). w: (S, ..., p, T). b: (S, ..., T).

    Returns:
        SSE, shape (S, ..., T), clipped at 0 against rounding.
    """
    extra = w.ndim - 3
    sxx = st.sxx[idx[:, :, None], idx[:, None, :]].reshape(
        (idx.shape[0],) + (1,) * extra + (idx.shape[1], idx.shape[1]))
    sxy = st.sxy[idx].reshape((idx.shape[0],) + (1,) * extra + st.sxy[idx].shape[1:])
    sx = st.sx[idx].reshape((idx.shape[0],) + (1,) * extra + (idx.shape[1], 1))
    quad = (w * (sxx @ w)).sum(axis=-2)
    sse = (st.syy - 2 * b * st.sy - 2 * (w * sxy).sum(axis=-2) + st.n * b * b
           + 2 * b * (w * sx).sum(axis=-2) + quad)
    return np.clip(sse, 0.0, None)
