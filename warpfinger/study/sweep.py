"""The sensor-count / placement sweep: which k sensors best predict the tip, and how well.

A sweep works on :class:`SweepData` (sensor readings at candidate positions and the tip
targets, per case) built from a run directory (:func:`data_from_run`) or from measured
recordings (:mod:`warpfinger.sensing.measured`). For each method (exhaustive, greedy forward
selection, QR column pivoting) and each k = 1..K it finds a sensor set by a selection
score, then scores that set under every protocol:

- ``paper``: one fit per case, scored on that same whole series (as the paper did);
  alpha by leave-one-block-out cross-validation over contiguous blocks in time;
- ``lopo``: leave one pressure level out: fit on the other level cases, score on it;
- ``heldout-schedule``: fit on the level cases, score on each schedule case.

Alpha is always chosen inside the training data by grouped cross-validation (runs, or
blocks in time when only one run trains). The selection score is the worst target's
pooled R^2 under the selection protocol (``lopo`` by default, so the schedule stays
unseen). All fits of a protocol are batched from per-block sufficient statistics
(:mod:`warpfinger.sensing.readout`), one eigendecomposition per subset and fit.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import combinations, islice
import math
import sys
import time
import zlib

import numpy as np

from warpfinger.errors import WarpfingerError
from warpfinger.sensing.readout import (DEFAULT_ALPHAS, BlockStats, polynomial_terms, ridge_from_stats,
                                sse_from_stats, time_blocks)
from warpfinger.sensing.sensors import SENSOR_UNITS, Candidates, add_noise, build_candidates, \
    case_signals

__all__ = ["SweepError", "PROTOCOLS", "METHODS", "TARGET_AXES", "SweepData", "data_from_run",
           "Scores", "Evaluator", "SetResult", "SweepResult", "run_sweep"]

PROTOCOLS = ("paper", "lopo", "heldout-schedule")
METHODS = ("exhaustive", "greedy", "qr")
TARGET_AXES = {"x": 0, "y": 1, "z": 2}
"""Tip displacement components by name (finger frame; z is the paper's deflection)."""
_CHUNK_FLOATS = 4_000_000  # largest (S, A, p, T) array built at once


class SweepError(WarpfingerError):
    """Sweep options or data that do not fit together."""


# --- Data ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class SweepData:
    """Readings and targets of every case, in SI units.

    Attributes:
        case_names: One per case. case_kinds: ``"level"`` or ``"schedule"`` each.
        case_levels: Hold level of each level case [Pa], NaN for schedules.
        times: Frame times of each case [s], (F_c,).
        signals: Readings of each case at every candidate, (F_c, C), unit ``sensor_unit``.
        targets: Tip targets of each case, (F_c, T) [m].
        target_names: Name of each target column (``x``, ``z``).
        candidates: The candidate columns.
        sensor_kind: What the readings are (``deflection``, ``bend``, ... or ``measured``).
        sensor_unit: Unit of the readings.
        notes: Remarks from building the data (dropped sites, noise), for the report.
    """

    case_names: tuple[str, ...]
    case_kinds: tuple[str, ...]
    case_levels: np.ndarray
    times: tuple[np.ndarray, ...]
    signals: tuple[np.ndarray, ...]
    targets: tuple[np.ndarray, ...]
    target_names: tuple[str, ...]
    candidates: Candidates
    sensor_kind: str
    sensor_unit: str
    notes: tuple[str, ...] = ()

    def cases_of_kind(self, kind: str) -> list[int]:
        return [i for i, k in enumerate(self.case_kinds) if k == kind]


def _scene_geometry(case):
    """(L, k, scene or None) of a case: from its scene, else from its arrays."""
    import tomllib

    from warpfinger.scene import scene_from_dict

    try:
        scene = scene_from_dict(tomllib.loads(case["scene_toml"]), name=case.name)
    except (tomllib.TOMLDecodeError, WarpfingerError):
        scene = None
    length = float(case["bottom_line_s_m"][-1])
    # Paper point 1 is the clamp edge: its x never moves.
    clamp = float(case["paper_points_m"][0, 0, 0]) if len(case["time_s"]) else math.nan
    if scene is not None and scene.clamp.length is not None:
        clamp = scene.clamp.length
    return length, clamp, scene


def data_from_run(cases, *, kind: str = "deflection", sensor_length: float | None = None,
                  count: int | None = None, near_tip: bool | None = None, explicit_x=None,
                  targets=("x", "z"), noise_std: float = 0.0, quantum: float = 0.0,
                  seed: int = 0) -> SweepData:
    """Sweep data from the cases of a run directory (:func:`warpfinger.run.runs.load_run`).

    Candidate count, near-tip choice and sensor length default to the run's scene
    (``[sensors]``). Noise is drawn per case from ``default_rng([seed, crc32(name)])``.

    Raises:
        SweepError: cases that disagree (line, geometry), or too short to use.
    """
    if not cases:
        raise SweepError("the run holds no case")
    ref = cases[0]
    length, clamp, scene = _scene_geometry(ref)
    for c in cases[1:]:
        if (c["bottom_line_s_m"].shape != ref["bottom_line_s_m"].shape
                or not np.allclose(c["bottom_line_s_m"], ref["bottom_line_s_m"], atol=1e-12)):
            raise SweepError(f"cases '{ref.name}' and '{c.name}' have different bottom lines: "
                             "they are not from one finger")
        other = _scene_geometry(c)
        if not (math.isclose(other[0], length, abs_tol=1e-9)
                and math.isclose(other[1], clamp, abs_tol=1e-9)):
            raise SweepError(f"cases '{ref.name}' and '{c.name}' have different geometry "
                             f"(L, k = {length * 1e3:g}, {clamp * 1e3:g} mm vs "
                             f"{other[0] * 1e3:g}, {other[1] * 1e3:g} mm)")
    names = [c.name for c in cases]
    if len(set(names)) != len(names):
        raise SweepError(f"the run holds the same case twice ({', '.join(sorted(names))}): "
                         "remove the stale file")
    for c in cases:
        if "complete" in c.arrays and not bool(c["complete"]):
            raise SweepError(f"case '{c.name}' ({c.path.name}) is incomplete: its simulation "
                             "stopped early; rerun it or move the file out of the run")
        if len(c["time_s"]) < 10:
            raise SweepError(f"case '{c.name}' has {len(c['time_s'])} frames: too short to fit "
                             "(a sweep needs at least 10 per case)")
    sensors = scene.sensors if scene is not None else None
    count = count if count is not None else (sensors.candidate_count if sensors else 24)
    near_tip = near_tip if near_tip is not None else (sensors.near_tip if sensors else False)
    if sensor_length is None:
        sensor_length = sensors.length if sensors else 0.010
    if explicit_x is None and sensors is not None:
        explicit_x = getattr(sensors, "sites_mm", None)   # a scene key others may add
        explicit_x = None if explicit_x is None else np.asarray(explicit_x) / 1e3
    cand = build_candidates(length, clamp, kind=kind, sensor_length=sensor_length, count=count,
                            near_tip=near_tip, explicit_x=explicit_x)
    axes = _target_axes(targets)
    signals, tips = [], []
    for c in cases:
        raw = case_signals(c, cand.x, kind, sensor_length)
        if noise_std > 0 or quantum > 0:
            rng = np.random.default_rng([int(seed), zlib.crc32(c.name.encode())])
            raw = add_noise(raw, noise_std, quantum, rng)
        signals.append(raw)
        tips.append(c.tip_displacement[:, axes])
    notes = list(cand.dropped)
    if noise_std > 0 or quantum > 0:
        notes.append(f"noise std {noise_std:g} {SENSOR_UNITS[kind]}, quantum {quantum:g}, "
                     f"seed {seed}")
    levels = np.array([float(c.arrays.get("level_pa", math.nan)) for c in cases])
    return SweepData(case_names=tuple(c.name for c in cases),
                     case_kinds=tuple(c.kind for c in cases), case_levels=levels,
                     times=tuple(np.asarray(c.time, np.float64) for c in cases),
                     signals=tuple(signals), targets=tuple(tips), target_names=tuple(targets),
                     candidates=cand, sensor_kind=kind, sensor_unit=SENSOR_UNITS[kind],
                     notes=tuple(notes))


def _target_axes(targets) -> list[int]:
    bad = [t for t in targets if t not in TARGET_AXES]
    if bad or not targets or len(set(targets)) != len(targets):
        raise SweepError(f"targets {list(targets)}: must be distinct names among "
                         f"{', '.join(TARGET_AXES)}")
    return [TARGET_AXES[t] for t in targets]


# --- Scores -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Scores:
    """Scores of S sensor sets under one protocol.

    Attributes:
        scored: Indices of the scored cases.
        case_r2, case_rmse: Per scored case, shape (S, len(scored), T); RMSE [m].
        r2, rmse: Pooled over the scored cases (one SSE over all their frames, SST about
            their common mean), shape (S, T); RMSE [m].
        alpha: Chosen penalty of each fit and target, shape (S, fits, T).
    """

    scored: tuple[int, ...]
    case_r2: np.ndarray
    case_rmse: np.ndarray
    r2: np.ndarray
    rmse: np.ndarray
    alpha: np.ndarray


@dataclass(frozen=True)
class _Fit:
    train: np.ndarray                            # block mask
    inner: tuple[tuple[np.ndarray, np.ndarray], ...]  # (train, held-out) block masks
    scored: tuple[int, ...]                      # case indices


class Evaluator:
    """Batched ridge fits and scores of sensor subsets under the protocols.

    Readings are standardised once with the training pool's mean and spread (level
    cases, or all cases when there are none); targets are centred the same way. Both
    are affine changes that a readout with an intercept absorbs.

    Args:
        data: The sweep data.
        degree: Polynomial degree of the readout features.
        alphas: Ridge penalties to choose from.
        blocks: Contiguous time blocks per case, for the ``paper`` protocol's alpha.
    """

    def __init__(self, data: SweepData, *, degree: int = 1, alphas=DEFAULT_ALPHAS,
                 blocks: int = 5):
        self.data, self.degree, self.blocks = data, int(degree), int(blocks)
        self.alphas = np.asarray(alphas, np.float64)
        if self.alphas.ndim != 1 or self.alphas.size == 0 or np.any(self.alphas < 0):
            raise SweepError("ridge alphas must be a non-empty list of numbers >= 0")
        ncand = data.candidates.count
        self.terms = polynomial_terms(ncand, self.degree)
        if len(self.terms) > 3000:
            raise SweepError(f"degree {degree} with {ncand} candidates makes {len(self.terms)} "
                             "features: use fewer candidates or a lower degree")
        pool = data.cases_of_kind("level") or list(range(len(data.case_names)))
        self.pool = pool
        raw = np.concatenate([data.signals[i] for i in pool])
        self.shift, self.scale = raw.mean(axis=0), raw.std(axis=0)
        self.scale = np.where(self.scale > 0, self.scale, 1.0)
        self.target_shift = np.concatenate([data.targets[i] for i in pool]).mean(axis=0)
        self._lookup = self._term_lookup(ncand)
        feats, targs, block_case = [], [], []
        for c, (sig, tip) in enumerate(zip(data.signals, data.targets)):
            if sig.shape[0] < self.blocks:
                raise SweepError(f"case '{data.case_names[c]}' has {sig.shape[0]} frames, fewer "
                                 f"than the {self.blocks} time blocks")
            phi = self.features(sig)
            labels = time_blocks(sig.shape[0], self.blocks)
            for b in range(self.blocks):
                feats.append(phi[labels == b])
                targs.append(tip[labels == b] - self.target_shift)
                block_case.append(c)
        self.block_case = np.array(block_case)
        self.stats = BlockStats.from_blocks(feats, targs)
        self.case_stats = [self.stats.total(self.block_case == c)
                           for c in range(len(data.case_names))]
        self._plans: dict[str, list[_Fit]] = {}
        self._totals: dict[bytes, BlockStats] = {}

    # Features -------------------------------------------------------------------------
    def features(self, signals) -> np.ndarray:
        """Standardised monomial features of raw readings (F, C) -> (F, terms)."""
        z = (np.asarray(signals, np.float64) - self.shift) / self.scale
        if self.degree == 1:
            return z
        return np.stack([np.prod(z[:, list(t)], axis=1) for t in self.terms], axis=1)

    def _term_lookup(self, ncand):
        tables = {}
        for col, t in enumerate(self.terms):
            tables.setdefault(len(t), {})[t] = col
        dense = {}
        for d, table in tables.items():
            arr = np.full((ncand,) * d, -1, dtype=np.int64)
            for t, col in table.items():
                arr[t] = col
            dense[d] = arr
        return dense

    def feature_index(self, subsets) -> np.ndarray:
        """Feature columns of each candidate subset, (S, k) -> (S, p), in sorted order.

        Every caller passes sets sorted ascending (the monomial tables key on sorted index
        tuples); the check keeps a stray unsorted set from reading the wrong columns.
        """
        subsets = np.asarray(subsets, dtype=np.int64)
        if subsets.shape[1] > 1 and np.any(np.diff(subsets, axis=1) <= 0):
            raise SweepError("sensor sets must list distinct candidates in ascending order")
        local = polynomial_terms(subsets.shape[1], self.degree)
        cols = [self._lookup[len(t)][tuple(subsets[:, list(t)].T)] for t in local]
        return np.stack(cols, axis=1)

    # Protocols ------------------------------------------------------------------------
    def available(self, protocol: str) -> str | None:
        """None if ``protocol`` can run on this data, else why not."""
        levels, schedules = self.data.cases_of_kind("level"), self.data.cases_of_kind("schedule")
        if protocol == "lopo" and len(levels) < 2:
            return f"lopo needs at least two level cases, the data has {len(levels)}"
        if protocol == "heldout-schedule" and (not schedules or not levels):
            return ("heldout-schedule needs a schedule case (e.g. random_s0) and a level case; "
                    f"the data has {len(schedules)} schedule and {len(levels)} level cases")
        if protocol not in PROTOCOLS:
            return f"unknown protocol {protocol!r} (known: {', '.join(PROTOCOLS)})"
        return None

    def _mask(self, cases) -> np.ndarray:
        return np.isin(self.block_case, list(cases))

    def _case_folds(self, cases):
        """Alpha-selection folds over training cases: by case, or by block if only one."""
        if len(cases) >= 2:
            return tuple((self._mask([c for c in cases if c != h]), self._mask([h]))
                         for h in cases)
        blocks = np.flatnonzero(self._mask(cases))
        return tuple((self._mask(cases) & (np.arange(self.block_case.size) != b),
                      np.arange(self.block_case.size) == b) for b in blocks)

    def plan(self, protocol: str) -> list[_Fit]:
        """The fits of a protocol: training blocks, alpha folds, scored cases."""
        if protocol in self._plans:
            return self._plans[protocol]
        why = self.available(protocol)
        if why:
            raise SweepError(why)
        levels = self.data.cases_of_kind("level")
        if protocol == "paper":
            fits = [_Fit(self._mask([c]), self._case_folds([c]), (c,))
                    for c in range(len(self.data.case_names))]
        elif protocol == "lopo":
            fits = [_Fit(self._mask([o for o in levels if o != c]),
                         self._case_folds([o for o in levels if o != c]), (c,)) for c in levels]
        else:
            fits = [_Fit(self._mask(levels), self._case_folds(levels),
                         tuple(self.data.cases_of_kind("schedule")))]
        self._plans[protocol] = fits
        return fits

    def _total(self, mask) -> BlockStats:
        key = np.packbits(mask).tobytes()
        if key not in self._totals:
            self._totals[key] = self.stats.total(mask)
        return self._totals[key]

    def _fit(self, fit: _Fit, idx):
        """Alpha by the fit's folds, then the fit on its training blocks: (w, b, alpha)."""
        inner = 0.0
        for train, held in fit.inner:
            w, b = ridge_from_stats(self._total(train), idx, self.alphas)
            inner = inner + sse_from_stats(self._total(held), idx, w, b)
        choice = np.argmin(inner, axis=1)                       # (S, T), first minimum
        w, b = ridge_from_stats(self._total(fit.train), idx, self.alphas)
        w = np.take_along_axis(w, choice[:, None, None, :], axis=1)[:, 0]
        b = np.take_along_axis(b, choice[:, None, :], axis=1)[:, 0]
        return w, b, self.alphas[choice]

    def evaluate(self, subsets, protocol: str) -> Scores:
        """Scores of candidate subsets (S, k) under one protocol, in chunks."""
        subsets = np.atleast_2d(np.asarray(subsets, dtype=np.int64))
        fits = self.plan(protocol)
        scored = tuple(c for f in fits for c in f.scored)
        ntarg = len(self.data.target_names)
        p = self.feature_index(subsets[:1]).shape[1]
        chunk = max(1, _CHUNK_FLOATS // (self.alphas.size * p * max(p, ntarg) * ntarg))
        parts = []
        for start in range(0, subsets.shape[0], chunk):
            idx = self.feature_index(subsets[start:start + chunk])
            sse, alphas = [], []
            for f in fits:
                w, b, a = self._fit(f, idx)
                alphas.append(a)
                sse += [sse_from_stats(self.case_stats[c], idx, w, b) for c in f.scored]
            parts.append((np.stack(sse, axis=1), np.stack(alphas, axis=1)))
        sse = np.concatenate([s for s, _ in parts])
        return self._scores(scored, sse, np.concatenate([a for _, a in parts]))

    def _scores(self, scored, sse, alpha) -> Scores:
        n = np.array([self.case_stats[c].n for c in scored])
        sst = np.array([self.case_stats[c].syy - self.case_stats[c].sy ** 2
                        / self.case_stats[c].n for c in scored])
        pooled = self._total(self._mask(scored))
        sst_pool = pooled.syy - pooled.sy ** 2 / pooled.n
        with np.errstate(divide="ignore", invalid="ignore"):
            case_r2 = np.where(sst > 1e-300, 1.0 - sse / np.where(sst > 1e-300, sst, 1.0), np.nan)
            r2 = np.where(sst_pool > 1e-300,
                          1.0 - sse.sum(axis=1) / np.where(sst_pool > 1e-300, sst_pool, 1.0),
                          np.nan)
        return Scores(scored=tuple(scored), case_r2=case_r2,
                      case_rmse=np.sqrt(sse / n[None, :, None]), r2=r2,
                      rmse=np.sqrt(sse.sum(axis=1) / n.sum()), alpha=alpha)

    def predict(self, subset, protocol: str) -> dict[int, np.ndarray]:
        """Predicted targets [m] of each scored case, (F_c, T), for one subset."""
        subset = np.asarray(subset, dtype=np.int64)[None, :]
        idx = self.feature_index(subset)
        out = {}
        for f in self.plan(protocol):
            w, b, _ = self._fit(f, idx)
            for c in f.scored:
                phi = self.features(self.data.signals[c])[:, idx[0]]
                out[c] = phi @ w[0] + b[0] + self.target_shift
        return out

    def readout(self, subset) -> dict:
        """The deployable readout of a subset: fitted on the whole training pool (the level
        cases, or every case when there are none), alpha by leave-one-run-out.

        Returns:
            ``{"alpha": (T,), "intercept": (T,) [m], "weights": (p, T)}``: for degree 1 the
            weights are in metres per reading unit on the raw readings; for higher degrees
            they act on monomials of the standardised readings (x - shift) / scale.
        """
        subset = np.asarray(subset, dtype=np.int64)
        idx = self.feature_index(subset[None, :])
        pool = _Fit(self._mask(self.pool), self._case_folds(self.pool), ())
        w, b, a = self._fit(pool, idx)
        w, b = w[0], b[0] + self.target_shift
        if self.degree == 1:
            w = w / self.scale[subset][:, None]
            b = b - self.shift[subset] @ w
        return {"alpha": a[0], "intercept": b, "weights": w}


# --- Searches -----------------------------------------------------------------------------

@dataclass(frozen=True)
class SetResult:
    """One sensor set of one method and k, scored under every protocol."""

    method: str
    k: int
    subset: tuple[int, ...]
    selection_score: float
    scores: dict[str, Scores]


@dataclass
class SweepResult:
    """Everything a sweep found, for the reports."""

    data: SweepData
    protocols: tuple[str, ...]
    select_by: str
    select_target: str
    target_r2: float
    sets: list[SetResult]
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    evaluator: Evaluator | None = None

    def minimal_k(self, method: str, protocol: str) -> int | None:
        """Least k whose set reaches ``target_r2`` (pooled) for every target, or None."""
        ks = [s.k for s in self.sets if s.method == method and
              np.all(np.nan_to_num(s.scores[protocol].r2[0], nan=-np.inf) >= self.target_r2)]
        return min(ks) if ks else None

    def best(self) -> SetResult:
        """The smallest k any method reaches the target at (highest score there), else the
        highest selection score (smallest k on ties)."""
        pool = [s for s in self.sets if s.method in METHODS]
        ok = [s for s in pool if np.all(np.nan_to_num(
            s.scores[self.select_by].r2[0], nan=-np.inf) >= self.target_r2)]
        pool = ok if ok else pool
        kmin = min(s.k for s in pool) if ok else None
        pool = [s for s in pool if kmin is None or s.k == kmin]
        return max(pool, key=lambda s: (s.selection_score, -s.k))


def _selection(scores: Scores, target: str, names) -> np.ndarray:
    r2 = scores.r2 if target == "worst" else scores.r2[:, [list(names).index(target)]]
    with np.errstate(all="ignore"):
        worst = np.nanmin(np.where(np.isnan(r2), np.inf, r2), axis=1)
    return np.where(np.isfinite(worst), worst, -np.inf)


def _say(stream, text):
    if stream is not None:
        stream.write(f"sweep: {text}\n")
        stream.flush()


def _exhaustive(cols, k, score, budget, stream):
    total = math.comb(len(cols), k)
    if total > budget:
        _say(stream, f"exhaustive k={k}: C({len(cols)}, {k}) = {total:,} sets exceeds the "
             f"budget of {budget:,}; skipped")
        return None
    best, best_score, it = None, -np.inf, combinations(cols, k)
    start = time.perf_counter()
    while True:
        batch = np.array(list(islice(it, 20000)), dtype=np.int64)
        if batch.size == 0:
            break
        s = score(batch)
        i = int(np.argmax(s))
        if s[i] > best_score:
            best, best_score = tuple(int(v) for v in batch[i]), float(s[i])
    _say(stream, f"exhaustive k={k}: {total:,} sets in {time.perf_counter() - start:.2f} s, "
         f"best score {best_score:.6g}")
    return best, best_score


def _greedy(cols, kmax, score):
    chosen, out = [], []
    for _ in range(kmax):
        trial = [sorted(chosen + [c]) for c in cols if c not in chosen]
        s = score(np.array(trial, dtype=np.int64))
        i = int(np.argmax(s))
        chosen = trial[i]
        out.append((tuple(chosen), float(s[i])))
    return out


def _qr_order(ev: Evaluator, cols) -> list[int]:
    """Businger-Golub column pivoting of the centred raw readings of the training pool."""
    from scipy.linalg import qr

    raw = np.concatenate([ev.data.signals[c] for c in ev.pool])[:, cols]
    _, _, piv = qr(raw - raw.mean(axis=0), mode="economic", pivoting=True)
    return [cols[i] for i in piv]


def run_sweep(data: SweepData, *, max_k: int = 4, methods=METHODS, protocols=None,
              select_by: str | None = None, select_target: str = "worst",
              target_r2: float = 0.99, degree: int = 1, alphas=DEFAULT_ALPHAS,
              budget: int = 200_000, blocks: int = 5, stream=sys.stderr) -> SweepResult:
    """Search sensor sets for k = 1..max_k and score them.

    Args:
        data: Readings and targets.
        max_k: K, the largest sensor count.
        methods: Any of :data:`METHODS`.
        protocols: Any of :data:`PROTOCOLS`; None runs every one the data allows.
        select_by: Protocol whose pooled R^2 chooses the sets; default ``lopo`` where
            possible, else ``paper``.
        select_target: ``worst`` (the lowest R^2 over the targets) or a target name.
        target_r2: R^2 a set must reach (every target) for :meth:`SweepResult.minimal_k`.
        degree: Polynomial degree of the readout.
        alphas: Ridge penalties for the cross-validation.
        budget: Largest C(N, k) the exhaustive search enumerates.
        blocks: Time blocks per case (``paper`` protocol alpha).
        stream: Progress lines go here; None for quiet.
    """
    start = time.perf_counter()
    ev = Evaluator(data, degree=degree, alphas=alphas, blocks=blocks)
    notes = list(data.notes)
    if protocols is None:
        protocols = []
        for p in PROTOCOLS:
            why = ev.available(p)
            (notes.append(f"protocol {p} skipped: {why}") if why else protocols.append(p))
    protocols = tuple(protocols)
    if not protocols:
        raise SweepError("no protocol to run")
    for p in protocols:
        why = ev.available(p)
        if why:
            raise SweepError(f"--protocol {p}: {why}")
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise SweepError(f"methods {list(methods)}: must be among {', '.join(METHODS)}")
    if select_by is None:
        select_by = "lopo" if ev.available("lopo") is None else "paper"
    if ev.available(select_by):
        raise SweepError(f"selection protocol {select_by}: {ev.available(select_by)}")
    if select_target != "worst" and select_target not in data.target_names:
        raise SweepError(f"selection target {select_target!r}: must be 'worst' or one of "
                         f"{', '.join(data.target_names)}")
    cols = [int(c) for c in np.flatnonzero(data.candidates.searchable)]
    if not 1 <= max_k <= len(cols):
        raise SweepError(f"max sensors {max_k}: must be between 1 and the {len(cols)} candidates")

    def score(subsets):
        return _selection(ev.evaluate(subsets, select_by), select_target, data.target_names)

    _say(stream, f"{len(cols)} {data.sensor_kind} candidates, {len(data.case_names)} cases, "
         f"k = 1..{max_k}, select by {select_by} ({select_target} target)")
    found: list[tuple[str, int, tuple, float]] = []
    if "exhaustive" in methods:
        for k in range(1, max_k + 1):
            hit = _exhaustive(cols, k, score, budget, stream)
            if hit is None:
                notes.append(f"exhaustive k={k} skipped: C({len(cols)}, {k}) > budget {budget}")
            else:
                found.append(("exhaustive", k, hit[0], hit[1]))
    if "greedy" in methods:
        t0 = time.perf_counter()
        found += [("greedy", k + 1, s, v) for k, (s, v) in enumerate(_greedy(cols, max_k, score))]
        _say(stream, f"greedy k=1..{max_k} in {time.perf_counter() - t0:.2f} s")
    if "qr" in methods:
        order = _qr_order(ev, cols)
        subsets = [tuple(sorted(order[:k])) for k in range(1, max_k + 1)]
        found += [("qr", k + 1, s, float(score(np.array([s]))[0])) for k, s in enumerate(subsets)]
        first = ", ".join(data.candidates.names[c] for c in order[:max_k])
        _say(stream, f"qr pivot order: {first}")
    if data.candidates.paper is not None:
        s = tuple(int(c) for c in data.candidates.paper)
        found.append(("paper-points", 4, s, float(score(np.array([s]))[0])))
    else:
        notes.append("paper points 2-5: their sensors do not fit; not compared")
    scored = protocols + ((select_by,) if select_by not in protocols else ())
    sets = [SetResult(method=m, k=k, subset=s, selection_score=v,
                      scores={p: ev.evaluate(np.array([s]), p) for p in scored})
            for m, k, s, v in found]
    result = SweepResult(data=data, protocols=protocols, select_by=select_by,
                         select_target=select_target, target_r2=target_r2, sets=sets,
                         notes=notes, evaluator=ev)
    result.seconds = time.perf_counter() - start
    _say(stream, f"done in {result.seconds:.2f} s")
    return result
