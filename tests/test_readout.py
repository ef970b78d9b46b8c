"""Ridge readouts against closed forms: OLS recovery, the ridge normal equations, batched
fits from sufficient statistics, R^2 and RMSE definitions, and grouped folds."""

import numpy as np
import pytest

from warpfinger.sensing.readout import (DEFAULT_ALPHAS, BlockStats, ReadoutError, fit_ridge,
                                fit_ridge_cv, group_folds, polynomial_features,
                                polynomial_terms, r2_score, ridge_from_stats, rmse,
                                sse_from_stats, time_blocks)

EPS = np.finfo(float).eps


def smooth_signals(rng, frames=300, count=5):
    """Correlated, autocorrelated signals (random walks), shape (frames, count)."""
    return np.cumsum(rng.normal(size=(frames, count)), axis=0) + rng.normal(size=count)


def test_r2_of_a_perfect_predictor_is_one_and_of_the_mean_is_zero():
    rng = np.random.default_rng(0)
    y = rng.normal(size=(50, 2)) * [1.0, 5.0]
    assert r2_score(y, y).tolist() == [1.0, 1.0]
    assert r2_score(y, np.broadcast_to(y.mean(axis=0), y.shape)) == pytest.approx(0.0, abs=1e-15)
    # Per column, never averaged: a perfect column and a mean column stay separate.
    mixed = np.column_stack([y[:, 0], np.full(50, y[:, 1].mean())])
    assert r2_score(y, mixed) == pytest.approx([1.0, 0.0], abs=1e-15)
    assert np.isnan(r2_score(np.ones(5), np.ones(5)))                # constant target
    assert rmse(y, y + [0.3, -0.4]) == pytest.approx([0.3, 0.4], rel=1e-14)


def test_ols_recovers_an_exact_linear_map():
    rng = np.random.default_rng(1)
    X = smooth_signals(rng)
    B = np.array([[1.0, -2.0], [0.5, 0.0], [0.0, 3.0], [-1.5, 1.0], [2.0, 0.25]])
    Y = 0.7 + X @ B
    fit = fit_ridge(X, Y, 0.0)
    cond = np.linalg.cond(X - X.mean(axis=0))
    assert np.abs(fit.coef - B).max() <= 100 * cond * EPS * np.abs(B).max()
    assert fit.intercept == pytest.approx([0.7, 0.7], abs=100 * cond * EPS * np.abs(X).max())
    no_icpt = fit_ridge(X, X @ B, 0.0, intercept=False)
    assert np.abs(no_icpt.coef - B).max() <= 100 * np.linalg.cond(X) * EPS * np.abs(B).max()
    assert no_icpt.intercept.tolist() == [0.0, 0.0]


def test_ridge_solves_the_standardised_normal_equations():
    # beta = (Z^T Z / n + alpha I)^-1 Z^T (y - mean) / n, Z the standardised features; the
    # same as sklearn's Ridge on StandardScaler output with its alpha = n alpha.
    from sklearn.linear_model import Ridge
    from sklearn.preprocessing import StandardScaler

    rng = np.random.default_rng(2)
    X = smooth_signals(rng)
    y = X @ rng.normal(size=5) + rng.normal(size=300)
    for alpha in (1e-6, 0.1, 3.0):
        fit = fit_ridge(X, y, alpha)
        Z = StandardScaler().fit_transform(X)
        sk = Ridge(alpha=alpha * X.shape[0]).fit(Z, y)
        assert fit.predict(X)[:, 0] == pytest.approx(sk.predict(Z), rel=1e-10, abs=1e-10)


def test_polynomial_readout_recovers_a_quadratic():
    assert polynomial_terms(2, 2) == [(0,), (1,), (0, 0), (0, 1), (1, 1)]
    rng = np.random.default_rng(3)
    X = rng.normal(size=(200, 2))
    y = 1.0 + X[:, 0] ** 2 - 2.0 * X[:, 0] * X[:, 1]
    fit = fit_ridge(X, y, 0.0, degree=2)
    assert fit.coef[:, 0] == pytest.approx([0, 0, 1, -2, 0], abs=1e-12)
    assert r2_score(y, fit.predict(X)[:, 0]) == pytest.approx(1.0, abs=1e-14)
    assert polynomial_features(X, 2).shape == (200, 5)


def test_batched_fits_from_statistics_equal_single_fits():
    rng = np.random.default_rng(4)
    X = smooth_signals(rng, count=6)
    Y = np.column_stack([X[:, 0] - X[:, 3], X[:, 2] ** 2 / 10]) + rng.normal(size=(300, 2))
    labels = time_blocks(300, 5)
    stats = BlockStats.from_blocks([X[labels == b] for b in range(5)],
                                   [Y[labels == b] for b in range(5)])
    train, held = labels != 2, labels == 2
    subsets = np.array([[0, 3], [1, 2], [2, 5], [0, 4]])
    alphas = np.array([1e-8, 1e-2, 1.0])
    w, b = ridge_from_stats(stats.total(np.arange(5) != 2), subsets, alphas)
    sse = sse_from_stats(stats.total(np.arange(5) == 2), subsets, w, b)
    for i, sub in enumerate(subsets):
        for j, a in enumerate(alphas):
            ref = fit_ridge(X[train][:, sub], Y[train], a)
            assert w[i, j] == pytest.approx(ref.coef, rel=1e-8, abs=1e-12)
            assert b[i, j] == pytest.approx(ref.intercept, rel=1e-8, abs=1e-12)
            direct = ((Y[held] - ref.predict(X[held][:, sub])) ** 2).sum(axis=0)
            assert sse[i, j] == pytest.approx(direct, rel=1e-8)


def test_group_folds_hold_out_whole_groups():
    groups = np.repeat(["p04", "p10", "p19"], [4, 5, 6])
    folds = group_folds(groups)
    assert len(folds) == 3
    seen = []
    for train, held in folds:
        (g,) = set(groups[held])                       # one group held out ...
        assert g not in set(groups[train])             # ... and none of its frames trained on
        assert len(train) + len(held) == groups.size
        seen.append(g)
    assert sorted(seen) == ["p04", "p10", "p19"]
    with pytest.raises(ReadoutError):
        group_folds(np.zeros(5))


def test_time_blocks_are_contiguous_and_even():
    labels = time_blocks(151, 5)
    assert np.all(np.diff(labels) >= 0) and set(labels) == set(range(5))
    sizes = np.bincount(labels)
    assert sizes.max() - sizes.min() <= 1
    with pytest.raises(ReadoutError):
        time_blocks(3, 5)


def test_cross_validation_shrinks_noise_and_keeps_signal():
    rng = np.random.default_rng(5)
    X = smooth_signals(rng, frames=400, count=3)
    groups = np.repeat(np.arange(4), 100)
    exact = fit_ridge_cv(X, 2.0 * X[:, 0], groups)
    assert exact.alpha[0] == DEFAULT_ALPHAS[0]          # an exact map wants no penalty
    noise = fit_ridge_cv(X, rng.normal(size=400), groups)
    assert noise.alpha[0] == DEFAULT_ALPHAS[-1]         # pure noise wants the largest


def test_readout_input_errors():
    with pytest.raises(ReadoutError):
        fit_ridge(np.zeros((5, 2)), np.zeros(4))
    with pytest.raises(ReadoutError):
        fit_ridge(np.zeros((5, 2)), np.zeros(5), alpha=-1.0)
