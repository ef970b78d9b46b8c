"""Sweeps with known answers: exact combinations, orthogonal candidates (where greedy and QR
are guaranteed to match exhaustive search), grouped cross-validation that holds out runs,
and the batched engine against a plain per-fit reference."""

import io
import math

import numpy as np
import pytest

import synthetic_runs as sr
from warpfinger.sensing.readout import DEFAULT_ALPHAS, fit_ridge, fit_ridge_cv, r2_score, time_blocks
from warpfinger.run.runs import load_run
from warpfinger.sensing.sensors import Candidates
from warpfinger.study.sweep import (Evaluator, SweepData, SweepError, data_from_run, run_sweep)
from warpfinger.study.sweep_report import best_summary


def make_data(signals, targets, kinds=None):
    n, count = len(signals), signals[0].shape[1]
    kinds = kinds or ["level"] * n
    cand = Candidates(names=tuple(f"c{j}" for j in range(count)),
                      x=0.02 + 0.004 * np.arange(count), searchable=np.ones(count, bool),
                      paper=None, dropped=())
    return SweepData(case_names=tuple(f"case{i}" for i in range(n)), case_kinds=tuple(kinds),
                     case_levels=np.full(n, math.nan),
                     times=tuple(np.arange(len(s)) / 100.0 for s in signals),
                     signals=tuple(signals), targets=tuple(targets), target_names=("x", "z"),
                     candidates=cand, sensor_kind="deflection", sensor_unit="m")


@pytest.fixture(scope="module")
def finger_run(tmp_path_factory):
    path = tmp_path_factory.mktemp("finger")
    sr.write_finger_run(path)
    return path


# --- Known answers ------------------------------------------------------------------------

def test_exact_combination_of_two_candidates_is_found_at_k2():
    rng = np.random.default_rng(0)
    signals = [np.cumsum(rng.normal(size=(200, 8)), axis=0) for _ in range(4)]
    targets = [np.column_stack([2 * s[:, 1] - 3 * s[:, 4], s[:, 1] + 0.5 * s[:, 4]])
               for s in signals]
    data = make_data(signals, targets, ["level", "level", "level", "schedule"])
    res = run_sweep(data, max_k=3, methods=("exhaustive",), stream=None)
    k2 = next(s for s in res.sets if s.k == 2)
    assert k2.subset == (1, 4)
    # 1 - R^2 <= (alpha / lambda_min)^2 (ridge shrinkage of the exact fit; lambda_min the
    # smaller eigenvalue of the pair's correlation, 1 - |rho|) plus rounding of the SSE from
    # the Gram statistics, taken as 1e3 eps of SST.
    lam = min(1 - abs(np.corrcoef(sig[:, 1], sig[:, 4])[0, 1]) for sig in signals)
    for p in ("paper", "lopo", "heldout-schedule"):
        sc = k2.scores[p]
        bound = (sc.alpha.max() / lam) ** 2 + 1e3 * np.finfo(float).eps
        assert np.all(1.0 - sc.case_r2 <= bound) and np.all(1.0 - sc.r2 <= bound), p
        assert res.minimal_k("exhaustive", p) == 2
    k1 = next(s for s in res.sets if s.k == 1)
    assert k1.selection_score < 0.999
    assert (res.best().method, res.best().k) == ("exhaustive", 2)


def cosine_case(amplitudes, frames=240):
    """Exactly orthogonal, zero-mean columns a_j cos(2 pi m_j i / F), m_j = 1, 2, ... ."""
    i = np.arange(frames)[:, None]
    m = np.arange(1, len(amplitudes) + 1)[None, :]
    return np.asarray(amplitudes) * np.cos(2 * np.pi * m * i / frames)


def test_greedy_equals_exhaustive_on_orthogonal_candidates():
    # Orthogonal columns: in-sample R^2 of a set is the sum of its columns' shares
    # w_j^2 |x_j|^2 / |y|^2, so the best k-set is the k largest shares and greedy finds it.
    w = np.array([0.3, -2.0, 1.0, 0.7, -1.5, 0.1])
    x = cosine_case(np.ones(6))
    data = make_data([x] * 3, [np.column_stack([x @ w, x @ w])] * 3)
    res = run_sweep(data, max_k=5, methods=("exhaustive", "greedy"), protocols=("paper",),
                    select_by="paper", alphas=[1e-12], stream=None)
    order = np.argsort(-np.abs(w))
    for k in range(1, 6):
        ex = next(s for s in res.sets if s.method == "exhaustive" and s.k == k)
        gr = next(s for s in res.sets if s.method == "greedy" and s.k == k)
        assert ex.subset == gr.subset == tuple(sorted(order[:k]))
        share = (w[order[:k]] ** 2).sum() / (w ** 2).sum()
        assert ex.scores["paper"].r2[0] == pytest.approx([share, share], rel=1e-10)


def test_qr_equals_exhaustive_on_orthogonal_candidates_of_distinct_size():
    # QR column pivoting picks the largest remaining column norm; with orthogonal columns
    # and a target that weighs them equally, that is also the best set for every k.
    a = np.array([1.0, 3.0, 0.5, 2.0, 1.5, 0.8])
    x = cosine_case(a)
    data = make_data([x] * 3, [np.column_stack([x.sum(axis=1), 2 * x.sum(axis=1)])] * 3)
    res = run_sweep(data, max_k=5, protocols=("paper",), select_by="paper", alphas=[1e-12],
                    stream=None)
    order = np.argsort(-a)
    for k in range(1, 6):
        sets = {s.method: s.subset for s in res.sets if s.k == k}
        assert sets["qr"] == sets["exhaustive"] == sets["greedy"] == tuple(sorted(order[:k]))


def test_exhaustive_is_never_beaten_and_gaps_are_reported(finger_run):
    data = data_from_run(load_run(finger_run), kind="bend")
    res = run_sweep(data, max_k=3, stream=None)
    gaps = best_summary(res)["methods"]
    for method in ("greedy", "qr"):
        for k, gap in gaps[method]["gap_to_exhaustive"].items():
            assert gap >= -1e-12, (method, k)
    assert "exhaustive" in gaps and gaps["exhaustive"]["gap_to_exhaustive"] is None


def test_polynomial_readout_captures_a_quadratic_target():
    rng = np.random.default_rng(1)
    signals = [np.cumsum(rng.normal(size=(200, 4)), axis=0) / 10 for _ in range(3)]
    targets = [np.column_stack([s[:, 2] ** 2, s[:, 2] + s[:, 2] ** 2]) for s in signals]
    data = make_data(signals, targets)
    lin = run_sweep(data, max_k=1, methods=("exhaustive",), protocols=("paper",), stream=None)
    quad = run_sweep(data, max_k=1, methods=("exhaustive",), protocols=("paper",), degree=2,
                     stream=None)
    assert quad.sets[0].subset == (2,)
    assert np.all(1 - quad.sets[0].scores["paper"].r2 <= 1e-10)
    assert lin.sets[0].scores["paper"].r2[0].min() < 0.999


# --- Grouped cross-validation holds out runs -----------------------------------------------

def test_lopo_holds_out_whole_runs():
    # Runs 0 and 1 have y = x, run 2 has y = -x (x a zero-mean cosine in each). Holding out
    # run 2, the fit on runs 0, 1 is y = x / (1 + alpha): R^2 = 1 - (1 + w)^2 = -3 + O(alpha).
    # Holding out run 0 (or 1), runs {1, 2} cancel exactly: w = 0, b = 0, R^2 = 0. A fit that
    # saw every run's frames would have w = 1/3 instead.
    x = cosine_case([1.0], frames=200)
    signals = [x, x, x]
    targets = [np.column_stack([x[:, 0], x[:, 0]]) * sign for sign in (1, 1, -1)]
    ev = Evaluator(make_data(signals, targets))
    sc = ev.evaluate(np.array([[0]]), "lopo")
    assert sc.scored == (0, 1, 2)
    assert sc.case_r2[0, 0] == pytest.approx([0.0, 0.0], abs=1e-12)
    assert sc.case_r2[0, 1] == pytest.approx([0.0, 0.0], abs=1e-12)
    alpha = sc.alpha[0, 2]
    assert sc.case_r2[0, 2] == pytest.approx(1 - (1 + 1 / (1 + alpha)) ** 2, abs=1e-12)
    pooled = fit_ridge(np.concatenate(signals), np.concatenate(targets), 0.0)
    assert pooled.coef[0] == pytest.approx([1 / 3, 1 / 3], rel=1e-12)
    for fit in ev.plan("lopo"):
        (held,) = fit.scored
        assert not fit.train[ev.block_case == held].any()
        for train, val in fit.inner:
            assert not (train | val)[ev.block_case == held].any()


def test_paper_protocol_validates_alpha_on_blocks_in_time_of_its_own_run(finger_run):
    ev = Evaluator(data_from_run(load_run(finger_run)))
    for fit in ev.plan("paper"):
        (case,) = fit.scored
        assert np.array_equal(fit.train, ev.block_case == case)
        assert len(fit.inner) == ev.blocks
        for train, val in fit.inner:
            assert val.sum() == 1 and not (train & val).any()
            assert set(ev.block_case[train | val]) == {case}


# --- Batched engine against a plain reference ------------------------------------------------

def reference(data, subset, protocol):
    """Per-case R^2 of one subset, fitted with fit_ridge_cv, as the protocol describes."""
    sub = list(subset)
    levels = data.cases_of_kind("level")
    out = {}

    def fit(train, groups):
        X = np.concatenate([data.signals[c][:, sub] for c in train])
        Y = np.concatenate([data.targets[c] for c in train])
        return fit_ridge_cv(X, Y, groups)

    if protocol == "paper":
        for c in range(len(data.case_names)):
            m = fit([c], time_blocks(len(data.signals[c]), 5))
            out[c] = r2_score(data.targets[c], m.predict(data.signals[c][:, sub]))
    else:
        held = levels if protocol == "lopo" else data.cases_of_kind("schedule")
        for c in held:
            train = [o for o in levels if o != c]
            m = fit(train, np.concatenate([np.full(len(data.signals[o]), o) for o in train]))
            out[c] = r2_score(data.targets[c], m.predict(data.signals[c][:, sub]))
    return out


@pytest.mark.parametrize("protocol", ["paper", "lopo", "heldout-schedule"])
def test_batched_scores_equal_the_reference(finger_run, protocol):
    data = data_from_run(load_run(finger_run))
    ev = Evaluator(data)
    pool = np.concatenate([ev.features(data.signals[c]) for c in ev.pool])
    for sub in ([0, 7], [3, 9, 15], [1, 4, 12, 18]):
        sc = ev.evaluate(np.array([sub]), protocol)
        ref = reference(data, sub, protocol)
        # Two algorithms (eigh of Gram statistics vs a direct solve) agree to the forward
        # error of the ridge system, cond(R_S + alpha I) eps, times a safety factor 1e3,
        # relative to max(1, |1 - R^2|), which scales the SSE.
        lam = np.linalg.eigvalsh(np.corrcoef(pool[:, sub].T))
        cond = (lam.max() + DEFAULT_ALPHAS[0]) / (lam.min() + DEFAULT_ALPHAS[0])
        for j, c in enumerate(sc.scored):
            tol = 1e3 * np.finfo(float).eps * cond * np.maximum(1.0, np.abs(1 - ref[c]))
            assert np.all(np.abs(sc.case_r2[0, j] - ref[c]) <= tol), (sub, c)


# --- Run directories and options ------------------------------------------------------------

def test_paper_points_are_compared(finger_run):
    data = data_from_run(load_run(finger_run))
    res = run_sweep(data, max_k=2, methods=("greedy",), stream=None)
    (paper,) = [s for s in res.sets if s.method == "paper-points"]
    assert [data.candidates.names[c] for c in paper.subset] == \
        ["site05", "site10", "site15", "site20"]
    assert paper.k == 4


def test_progress_lines_name_each_phase(finger_run):
    out = io.StringIO()
    run_sweep(data_from_run(load_run(finger_run)), max_k=2, stream=out)
    text = out.getvalue()
    for phrase in ("exhaustive k=1", "exhaustive k=2", "greedy", "qr pivot order", "done in"):
        assert phrase in text


def test_noise_is_reproducible_per_seed(finger_run):
    cases = load_run(finger_run)
    clean = data_from_run(cases)
    a = data_from_run(cases, noise_std=1e-4, seed=3)
    b = data_from_run(cases, noise_std=1e-4, seed=3)
    c = data_from_run(cases, noise_std=1e-4, seed=4)
    assert all(np.array_equal(x, y) for x, y in zip(a.signals, b.signals))
    assert not np.array_equal(a.signals[0], c.signals[0])
    resid = np.concatenate([x - y for x, y in zip(a.signals, clean.signals)])
    assert resid.std() == pytest.approx(1e-4, rel=5 / np.sqrt(2 * resid.size))


def test_mismatched_run_directory_is_one_clear_error(tmp_path):
    sr.write_finger_run(tmp_path, levels_kpa=(4.0, 10.0), random_seed=None)
    from warpfinger.run.schedule import PressurizeHoldRelease

    sched = PressurizeHoldRelease(level=19e3)
    sr.finger_case(tmp_path, "p19kPa", "level", sched, sched.duration_s, level_pa=19e3,
                   spacing=0.5e-3)
    with pytest.raises(SweepError, match="different bottom lines"):
        data_from_run(load_run(tmp_path))


def test_options_that_do_not_fit_the_data(finger_run, tmp_path):
    data = data_from_run(load_run(finger_run))
    with pytest.raises(SweepError, match="max sensors 30"):
        run_sweep(data, max_k=30, stream=None)
    with pytest.raises(SweepError, match="methods"):
        run_sweep(data, methods=("annealing",), stream=None)
    with pytest.raises(SweepError, match="selection target"):
        run_sweep(data, select_target="y", stream=None)
    sr.write_finger_run(tmp_path, levels_kpa=(4.0,), random_seed=1)
    single = data_from_run(load_run(tmp_path))
    with pytest.raises(SweepError, match="lopo needs at least two level cases"):
        run_sweep(single, protocols=("lopo",), stream=None)
    res = run_sweep(single, max_k=1, methods=("greedy",), stream=None)
    assert res.protocols == ("paper", "heldout-schedule") and res.select_by == "paper"
    assert any("lopo skipped" in n for n in res.notes)


def test_incomplete_case_is_refused(tmp_path):
    sr.write_finger_run(tmp_path, levels_kpa=(4.0, 10.0), random_seed=None)
    path = tmp_path / "p10kPa.npz"
    with np.load(path) as f:
        arrays = dict(f)
    arrays["complete"] = np.bool_(False)
    np.savez(tmp_path / "p10kPa.npz", **arrays)
    with pytest.raises(SweepError, match="'p10kPa' .* is incomplete"):
        data_from_run(load_run(tmp_path))
