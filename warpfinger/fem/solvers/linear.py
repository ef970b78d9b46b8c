"""Sparse direct solvers for the Newton systems: analyse a pattern once, factor, solve.

``SolverStatic`` solves a symmetric system A d = r at every Newton iteration (the augmented
[[K, B^T], [B, -C]] of the nodal volume scheme, or K alone). Its sparsity pattern changes
only when contact pairs come or go, so the fill-reducing ordering and symbolic
factorisation are worth keeping across iterations. Two libraries sit behind one interface
(:class:`LinearSolver`), chosen by the scene's ``[solver] linear`` through
:data:`LINEAR_SOLVERS`:

- ``pardiso``: Intel MKL PARDISO through ``pypardiso``'s ctypes binding (x86-64), as a real
  symmetric indefinite matrix (mtype -2) on the upper triangle, the analysis (phase 11)
  kept while the pattern is contained in the analysed one;
- ``superlu``: SciPy's SuperLU (``splu``) with diagonal pivots, which orders and factors in
  one call (no analysis to keep).

``auto`` is pardiso where ``pypardiso`` imports, else superlu. Every solution is checked
by its componentwise backward error (Oettli and Prager 1964, Numer. Math. 6:405),
max_i |A x - b|_i / (|A| |x| + |b|)_i, so that a factorisation spoilt by tiny pivots is
refused like a singular one and the caller can shift the matrix and retry.
"""

from __future__ import annotations

import ctypes
import functools
import weakref

import numpy as np
import scipy.sparse as sp

from warpfinger.errors import WarpfingerError

_THREADPOOLS = None


def single_threaded_blas(method):
    """Run ``method`` with the BLAS libraries held to one thread.

    The Newton solves' dot products and dense reductions go through the BLAS; with more
    than one thread its sums split in a way that can differ from call to call, and the
    same solve then lands an ulp apart (measured after a thread limit had been set and
    restored in the process). One thread costs nothing here (the reductions are vectors)
    and makes every solve give the same bits, whatever the process's thread settings.
    """

    @functools.wraps(method)
    def held(*args, **kwargs):
        global _THREADPOOLS
        if _THREADPOOLS is None:
            from threadpoolctl import ThreadpoolController

            _THREADPOOLS = ThreadpoolController()
        with _THREADPOOLS.limit(limits=1, user_api="blas"):
            return method(*args, **kwargs)

    return held


BACKWARD_ERROR_LIMIT = 1.0e-8
"""Largest componentwise backward error of an accepted solution [-]. A backward-stable
LDL^T gives a few float64 ulps times a growth factor; 1e-8 leaves room for the growth of
diagonal pivoting on quasi-definite systems and still refuses a solution that solves a
visibly different system."""

SUPERLU_ORDERING = "COLAMD"
"""SuperLU's column ordering: the faster of COLAMD and MMD_AT_PLUS_A on the finger's
augmented systems (BENCHMARKS.md, "Sparse direct solvers of the Newton systems")."""
SUPERLU_SYMMETRIC_MODE = False
"""Whether SuperLU keeps its ordering symmetric, by the same measurement."""


class LinearSolverError(WarpfingerError):
    """A sparse direct solver is unavailable or failed for a reason a shift cannot fix."""


class SingularSystem(LinearSolverError):
    """The matrix is (numerically) singular: a zero pivot, or a solution whose backward
    error exceeds :data:`BACKWARD_ERROR_LIMIT`. The caller may shift the matrix and retry."""


class LinearSolver:
    """A sparse direct solver of symmetric systems: ``factor(A)`` then ``solve(b)``.

    ``factor`` analyses the pattern itself when it is new, so a caller only passes
    matrices; ``analyse`` forces a new analysis. ``release`` frees the factors.
    """

    name: str = ""
    """Library and method, for a run's records (``summary.json``)."""

    def analyse(self, A: sp.spmatrix) -> None:
        """Order and factor symbolically for the pattern of ``A`` (n x n, symmetric)."""

    def factor(self, A: sp.spmatrix, groups: np.ndarray | None = None) -> None:
        """Factor ``A`` (n x n, symmetric but for rounding) numerically, re-analysing if
        its pattern is new.

        Args:
            A: The matrix.
            groups: Optional group (n,) of each unknown (its node): a new analysis then
                also covers the blocks between the neighbours of the groups that new
                entries couple (see :meth:`LinearPardiso.factor`).

        Raises:
            SingularSystem: on a zero pivot.
        """
        raise NotImplementedError

    def solve(self, b: np.ndarray) -> np.ndarray:
        """x with A x = b for the last factored A; b (n,).

        Raises:
            SingularSystem: if x is not finite or its backward error is too large.
        """
        x = self._solve(np.ascontiguousarray(b, dtype=np.float64))
        check_solution(self._A, x, b)
        return x

    def release(self) -> None:
        """Free the factors (a later ``factor`` starts anew)."""

    def _solve(self, b):
        raise NotImplementedError


def backward_error(A: sp.spmatrix, x: np.ndarray, b: np.ndarray) -> float:
    """Componentwise backward error max_i |A x - b|_i / (|A| |x| + |b|)_i of x [-]."""
    r = np.abs(A @ x - b)
    scale = abs(A) @ np.abs(x) + np.abs(b)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(scale > 0.0, r / scale, np.where(r > 0.0, np.inf, 0.0))
    return float(ratio.max(initial=0.0))


def check_solution(A, x, b) -> None:
    if not np.all(np.isfinite(x)):
        raise SingularSystem("the linear solve gave non-finite values")
    eta = backward_error(A, x, b)
    if eta > BACKWARD_ERROR_LIMIT:
        raise SingularSystem(f"the linear solve's backward error is {eta:.3g} "
                             f"(limit {BACKWARD_ERROR_LIMIT:g})")


class LinearSuperLU(LinearSolver):
    """SciPy's SuperLU with diagonal pivots (``diag_pivot_thresh=0``).

    A symmetric quasi-definite matrix has an LDL^T factorisation for every symmetric
    ordering (Vanderbei 1995, SIAM J. Optim. 5:100), so the diagonal pivots need no
    search. SuperLU orders the columns alone; ``symmetric_mode`` asks it to keep the
    ordering symmetric (SuperLU's ``SymmetricMode``), which suits an ordering of A + A^T.

    Args:
        ordering: SuperLU's ``permc_spec``.
        symmetric_mode: SuperLU's ``SymmetricMode`` option.
    """

    def __init__(self, ordering: str = SUPERLU_ORDERING,
                 symmetric_mode: bool = SUPERLU_SYMMETRIC_MODE):
        if ordering not in ("COLAMD", "MMD_AT_PLUS_A", "MMD_ATA", "NATURAL"):
            raise LinearSolverError(f"SuperLU ordering {ordering!r}: must be one of "
                                    "COLAMD, MMD_AT_PLUS_A, MMD_ATA, NATURAL")
        self.ordering, self.symmetric_mode = ordering, bool(symmetric_mode)
        self.name = (f"superlu (SciPy, {ordering}{', symmetric mode' if symmetric_mode else ''}"
                     ", diagonal pivots)")
        self._lu = self._A = None

    def factor(self, A, groups=None):
        import scipy.sparse.linalg as spla

        self._A = A.tocsr()
        try:
            self._lu = spla.splu(A.tocsc(), permc_spec=self.ordering, diag_pivot_thresh=0.0,
                                 options={"SymmetricMode": self.symmetric_mode})
        except RuntimeError as exc:  # "Factor is exactly singular"
            self._lu = None
            raise SingularSystem(f"SuperLU: {exc}") from exc

    def _solve(self, b):
        return self._lu.solve(b)

    def release(self):
        self._lu = self._A = None


_PARDISO_ERRORS = {
    -1: "input inconsistent", -2: "not enough memory", -3: "reordering problem",
    -4: "zero pivot, numerical factorisation or iterative refinement problem",
    -5: "unclassified (internal) error", -6: "reordering failed",
    -7: "diagonal matrix is singular", -8: "32-bit integer overflow problem",
    -9: "not enough memory for the out-of-core solver", -10: "error opening files",
    -11: "read/write error", -12: "wrong phase for the 64-bit interface",
}


def _canonical(A) -> sp.csr_matrix:
    """A as float64 CSR with sorted, unique indices (copied only where it is not)."""
    A = A.tocsr() if sp.issparse(A) else sp.csr_matrix(A)
    if A.dtype != np.float64:
        A = A.astype(np.float64)
    if not A.has_canonical_format:
        A = A.copy()
        A.sum_duplicates()
    return A


def _merge(a, b):
    """Sorted union of the sorted unique key arrays a and b (a stable sort of two sorted
    runs is a linear merge, where ``np.union1d`` sorts from scratch)."""
    out = np.concatenate([a, b])
    out.sort(kind="stable")
    return out[np.concatenate([[True], out[1:] != out[:-1]])]


def _spread(new, keys, n, groups, upper):
    """Keys of the blocks that couple a group of each new entry to the neighbours of the
    other: where a contact pair spreads next (the vertex sliding onto a neighbouring
    triangle, its neighbours touching the same one), so that pairs appearing one by one
    do not each cost an analysis."""
    groups = np.asarray(groups, dtype=np.int64)
    g = int(groups.max()) + 1
    rows, cols = np.divmod(keys, n)
    adj = sp.csr_matrix((np.ones(len(keys)), (groups[rows], groups[cols])), shape=(g, g))
    adj = ((adj + adj.T) != 0).astype(np.float64)
    nr, nc = np.divmod(new, n)
    fresh = sp.csr_matrix((np.ones(len(new)), (groups[nr], groups[nc])), shape=(g, g))
    fresh = ((fresh + fresh.T) != 0).astype(np.float64)
    pairs = (adj @ fresh + fresh @ adj).tocoo()
    order = np.argsort(groups, kind="stable")
    start = np.searchsorted(groups[order], np.arange(g + 1))
    width = int(np.diff(start).max())
    members = np.full((g, width), -1, dtype=np.int64)
    members[groups[order], np.arange(n) - start[groups[order]]] = order
    r = np.repeat(members[pairs.row], width, axis=1).ravel()
    c = np.tile(members[pairs.col], (1, width)).ravel()
    keep = (r >= 0) & (c >= 0)
    if upper:
        keep &= r <= c
    return np.unique(r[keep] * n + c[keep])


def _release_handle(call, pt, mtype, iparm):
    """Phase -1 (release all memory) of the handle ``pt``; safe to call twice."""
    if not pt.any():
        return
    zero = ctypes.c_int32(0)
    i32 = ctypes.POINTER(ctypes.c_int32)
    ia = np.zeros(1, dtype=np.int32)
    dummy = np.zeros(1)
    call(pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)), ctypes.byref(ctypes.c_int32(1)),
         ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(mtype)),
         ctypes.byref(ctypes.c_int32(-1)), ctypes.byref(ctypes.c_int32(0)),
         dummy.ctypes.data_as(ctypes.c_void_p), ia.ctypes.data_as(i32), ia.ctypes.data_as(i32),
         ia.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(1)), iparm.ctypes.data_as(i32),
         ctypes.byref(zero), dummy.ctypes.data_as(ctypes.c_void_p),
         dummy.ctypes.data_as(ctypes.c_void_p), ctypes.byref(ctypes.c_int32(0)))
    pt[:] = 0


class LinearPardiso(LinearSolver):
    """MKL PARDISO, driven phase by phase (11 analyse, 22 factor, 33 solve, -1 release).

    The matrix is passed as its upper triangle (mtype -2, real symmetric indefinite:
    Bunch-Kaufman pivots within supernodes, tiny pivots perturbed), after a symmetric
    diagonal scaling S A S, S = |diag A|^-1/2: the augmented system's K and C blocks differ
    by about 16 orders of magnitude, and PARDISO perturbs pivots below 1e-8 of the matrix's
    norm, which would otherwise swallow the whole C block. A matrix that is not symmetric
    (follower pressure on an open surface) goes to mtype 11 on the full pattern instead.
    A pattern contained in the analysed one reuses the analysis (its missing entries are
    zeros); a new one is analysed on the union with the old, so that contact pairs that
    come and go do not re-analyse each time, and (given the unknowns' ``groups``, their
    nodes) with the blocks from each end of a new pair to the other end's neighbours,
    where contact spreads next (BENCHMARKS.md counts the analyses of a sweep).

    Args:
        threads: MKL threads of this process (1 by default: case workers run side by side,
            one per core).
    """

    spread: bool = True
    """Whether a new analysis covers the neighbours of new pairs (with ``groups``)."""

    def __init__(self, threads: int = 1):
        try:
            import pypardiso
            wrapper = pypardiso.PyPardisoSolver()
        except (ImportError, OSError, AttributeError) as exc:
            raise LinearSolverError(
                "solver.linear = \"pardiso\": pypardiso (MKL PARDISO) is not available "
                f"({exc}); install it with `pip install pypardiso` (x86-64 only), or use "
                "solver.linear = \"superlu\" or \"auto\"") from exc
        self._call = wrapper._mkl_pardiso
        self._set_threads(wrapper.libmkl, threads)
        self.mtype = -2
        self.pt = np.zeros(64, dtype=np.int64)
        self.iparm = np.zeros(64, dtype=np.int32)
        self._pattern = None      # (indptr, indices, keys, rows) of the analysed pattern
        self._map = None          # (full A indptr, indices, take, place, diag positions)
        self._A = None
        self.analyses = 0
        """Symbolic analyses done (phase 11), for the benchmarks and tests."""
        self._finalizer = weakref.finalize(self, _release_handle, self._call, self.pt,
                                           self.mtype, self.iparm)

    @property
    def name(self):
        return f"pardiso (MKL, mtype {self.mtype})"

    @staticmethod
    def _set_threads(lib, threads):
        for symbol in ("MKL_Set_Num_Threads", "mkl_set_num_threads"):
            fn = getattr(lib, symbol, None)
            if fn is not None:
                fn.argtypes, fn.restype = [ctypes.c_int], None
                fn(int(threads))
                return

    def _set_iparm(self):
        p = self.iparm
        p[:] = 0
        p[0] = 1          # the values below, not the defaults
        p[1] = 2          # nested dissection (METIS) ordering
        p[7] = 0          # iterative refinement only after perturbed pivots (two steps)
        p[9] = 8 if self.mtype == -2 else 13    # pivot perturbation 10^-p
        p[10] = 0 if self.mtype == -2 else 1    # MKL's scaling (symmetric: S A S here)
        p[12] = 0 if self.mtype == -2 else 1    # weighted matching (nonsymmetric only)
        p[17] = -1        # report the factor's nonzeros
        p[34] = 1         # zero-based indices

    def _pardiso(self, phase, data, indptr, indices, b=None, x=None):
        i32 = ctypes.POINTER(ctypes.c_int32)
        n = len(indptr) - 1
        nrhs = 1
        if b is None:
            b = x = np.zeros(1)
        error = ctypes.c_int32(0)
        perm = np.zeros(1, dtype=np.int32)
        self._call(self.pt.ctypes.data_as(ctypes.POINTER(ctypes.c_int64)),
                   ctypes.byref(ctypes.c_int32(1)), ctypes.byref(ctypes.c_int32(1)),
                   ctypes.byref(ctypes.c_int32(self.mtype)), ctypes.byref(ctypes.c_int32(phase)),
                   ctypes.byref(ctypes.c_int32(n)), data.ctypes.data_as(ctypes.c_void_p),
                   indptr.ctypes.data_as(i32), indices.ctypes.data_as(i32),
                   perm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(nrhs)),
                   self.iparm.ctypes.data_as(i32), ctypes.byref(ctypes.c_int32(0)),
                   b.ctypes.data_as(ctypes.c_void_p), x.ctypes.data_as(ctypes.c_void_p),
                   ctypes.byref(error))
        code = int(error.value)
        if code == -4 or code == -7:
            raise SingularSystem(f"PARDISO phase {phase}: error {code} "
                                 f"({_PARDISO_ERRORS[code]})")
        if code != 0:
            raise LinearSolverError(f"PARDISO phase {phase} failed with error {code} "
                                    f"({_PARDISO_ERRORS.get(code, 'unknown')})")

    # --- patterns ---------------------------------------------------------------------

    @staticmethod
    def _is_symmetric(A) -> bool:
        """Whether A equals its transpose to 1e-10 of |A| (rounding of the element sums; an
        open pressurised surface is off by far more), tested on a random vector v:
        max |A v - A^T v| <= 1e-10 max |A| |v| (A - A^T = E != 0 gives E v != 0 almost
        surely), two products instead of a transpose."""
        v = np.random.default_rng(0).random(A.shape[0]) + 0.5
        gap = float(np.abs(A @ v - A.T @ v).max(initial=0.0))
        size = float((sp.csr_matrix((np.abs(A.data), A.indices, A.indptr), shape=A.shape)
                      @ v).max(initial=0.0))
        return gap <= 1e-10 * size

    def _target(self, A):
        """(rows, cols) of the entries handed to PARDISO: the upper triangle with the whole
        diagonal for mtype -2, every entry (and the diagonal) for mtype 11."""
        coo = A.tocoo()
        keep = coo.row <= coo.col if self.mtype == -2 else np.ones(coo.nnz, dtype=bool)
        return coo, np.flatnonzero(keep)

    def _build_map(self, A, groups=None):
        """Where each entry of A goes in the analysed pattern (analysing anew if needed)."""
        n = A.shape[0]
        coo, take = self._target(A)
        keys = coo.row[take].astype(np.int64) * n + coo.col[take]
        diag_keys = np.arange(n, dtype=np.int64) * (n + 1)
        place = None
        if self._pattern is not None and self._pattern[0].shape[0] == n + 1:
            old = self._pattern[2]
            pos = np.minimum(np.searchsorted(old, keys), len(old) - 1)
            if np.all(old[pos] == keys):
                place = pos
        if place is None:
            union = _merge(keys, diag_keys)
            if groups is not None and self._pattern is not None and self.spread:
                new = np.setdiff1d(keys, self._pattern[2], assume_unique=True)
                union = _merge(union, _spread(new, keys, n, groups, self.mtype == -2))
            if self._pattern is not None and self._pattern[0].shape[0] == n + 1:
                grown = _merge(union, self._pattern[2])
                if len(grown) <= 1.25 * len(union):  # contact pairs come and go
                    union = grown
            self._analyse_keys(union, n)
            place = np.searchsorted(self._pattern[2], keys)
        old = self._pattern[2]
        diag_pos = np.searchsorted(old, diag_keys)
        self._map = (A.indptr.copy(), A.indices.copy(), take, place, diag_pos)

    def _analyse_keys(self, keys, n):
        rows, cols = np.divmod(keys, n)
        indptr = np.searchsorted(rows, np.arange(n + 1)).astype(np.int32)
        indices = cols.astype(np.int32)
        self._finalizer()   # release the old handle (a new pattern or matrix type)
        self.pt[:] = 0
        self._set_iparm()
        self._pattern = (indptr, indices, keys, rows)
        self._pardiso(11, np.zeros(len(keys)), indptr, indices)
        self.analyses += 1
        self._finalizer = weakref.finalize(self, _release_handle, self._call, self.pt,
                                           self.mtype, self.iparm)

    def analyse(self, A):
        A = _canonical(A)
        self._pattern = None
        self._build_map(A)

    # --- factor and solve ---------------------------------------------------------------

    def factor(self, A, groups=None):
        A = _canonical(A)
        mtype = -2 if self._is_symmetric(A) else 11
        if mtype != self.mtype:
            self.mtype, self._pattern, self._map = mtype, None, None
        m = self._map
        if m is None or not (np.array_equal(m[0], A.indptr) and np.array_equal(m[1], A.indices)):
            self._build_map(A, groups)
            m = self._map
        _, _, take, place, diag_pos = m
        values = np.zeros(len(self._pattern[2]))
        values[place] = A.data[take]
        d = np.abs(values[diag_pos])
        s = 1.0 / np.sqrt(np.where(d > 0.0, d, 1.0))
        indptr, indices, _, rows = self._pattern
        values *= s[rows] * s[indices]
        self._values, self._scale, self._A = values, s, A
        self._pardiso(22, values, indptr, indices)

    def _solve(self, b):
        indptr, indices = self._pattern[:2]
        rhs = np.ascontiguousarray(b * self._scale)
        y = np.zeros_like(rhs)
        self._pardiso(33, self._values, indptr, indices, rhs, y)
        return y * self._scale

    @property
    def factor_nonzeros(self) -> int:
        """Nonzeros of the last factorisation's L (and U) factors (MKL's iparm(18))."""
        return int(self.iparm[17])

    @property
    def perturbed_pivots(self) -> int:
        """Pivots perturbed in the last factorisation (MKL's iparm(14))."""
        return int(self.iparm[13])

    def release(self):
        self._finalizer()
        self._pattern = self._map = self._A = None


LINEAR_SOLVERS = {"pardiso": LinearPardiso, "superlu": LinearSuperLU}
"""The sparse direct solvers by the scene's ``[solver] linear`` name."""


def make_linear_solver(kind: str = "auto") -> LinearSolver:
    """The solver named ``kind`` (a :data:`LINEAR_SOLVERS` key), or for ``auto`` pardiso
    where ``pypardiso`` and MKL load, else superlu.

    Raises:
        LinearSolverError: for an unknown name, or ``pardiso`` where it does not load.
    """
    if kind == "auto":
        try:
            return LinearPardiso()
        except LinearSolverError:
            return LinearSuperLU()
    if kind not in LINEAR_SOLVERS:
        raise LinearSolverError(f"solver.linear = {kind!r}: must be one of 'auto', "
                                + ", ".join(f"'{k}'" for k in LINEAR_SOLVERS))
    return LINEAR_SOLVERS[kind]()
