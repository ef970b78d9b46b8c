"""Sparse direct solvers of the Newton systems (warpfinger.fem.solvers.linear).

PARDISO and SuperLU against dense solves of quasi-definite systems shaped like the
augmented [[K, B^T], [B, -C]] (its K and C blocks 16 orders of magnitude apart), the kept
analysis, singular systems, and the static solver's equilibria with either library.
Tolerances: a backward-stable solve has a forward error of at most its backward error
times the condition number of the (diagonally scaled) system.
"""

import json
import sys

import numpy as np
import pytest
import scipy.sparse as sp
import warp as wp

# Imported before any test captures stderr: ``simulate``'s default progress stream is
# bound when the module is first imported.
import warpfinger.run.simulate  # noqa: F401
from warpfinger.cli import main
from warpfinger.errors import SceneError
from warpfinger.fem.contact import ContactPenalty
from warpfinger.fem.model import build_model
from warpfinger.fem.solvers import linear
from warpfinger.fem.solvers.linear import LinearSolverError, SingularSystem, make_linear_solver
from warpfinger.fem.solvers.static import SolverStatic
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene

wp.init()

try:
    import pypardiso  # noqa: F401
    HAVE_PARDISO = True
except ImportError:
    HAVE_PARDISO = False
needs_pardiso = pytest.mark.skipif(not HAVE_PARDISO, reason="pypardiso (MKL) not installed")

U = 2.0**-53
"""Unit roundoff of float64."""


def quasi_definite(n=60, m=20, seed=0, c_scale=1e-14):
    """(A, S): a sparse symmetric quasi-definite [[K, B^T], [B, -C]], K positive definite
    (entries ~1e2, like the finger's N/m), C > 0 ~ ``c_scale``, B ~ 1e-5 (areas in m^2),
    and the scaling S = |diag A|^-1/2 under which it is well conditioned."""
    rng = np.random.default_rng(seed)
    L = sp.random(n, n, density=0.08, random_state=rng) * 1e1
    K = (L @ L.T + sp.identity(n) * 1e2).tocsr()
    B = sp.random(m, n, density=0.15, random_state=rng) * 1e-5
    C = sp.diags(c_scale * (1.0 + rng.random(m)))
    A = sp.bmat([[K, B.T], [B, -C]], format="csr")
    s = 1.0 / np.sqrt(np.abs(A.diagonal()))
    return A, s


def dense_reference(A, s, b):
    """x = S (S A S)^-1 S b by dense LU, and kappa_2(S A S): the exact solution to
    kappa u, where a dense solve of the unscaled A would lose the C block."""
    As = (A.toarray() * s[:, None]) * s[None, :]
    return s * np.linalg.solve(As, s * b), np.linalg.cond(As)


def solvers():
    out = [make_linear_solver("superlu")]
    if HAVE_PARDISO:
        out.append(make_linear_solver("pardiso"))
    return out


@pytest.mark.parametrize("kind", ["superlu", pytest.param("pardiso", marks=needs_pardiso)])
def test_quasi_definite_solve_matches_dense(kind):
    A, s = quasi_definite()
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    x_ref, kappa = dense_reference(A, s, b)
    solver = make_linear_solver(kind)
    solver.factor(A)
    x = solver.solve(b)
    # Reference: both solves backward stable in the scaled norm (backward error of a few
    # n u), so |x - x_ref| <= 2 kappa n u |x_ref| in the scaled variables S^-1 x.
    err = np.linalg.norm((x - x_ref) / s) / np.linalg.norm(x_ref / s)
    assert err <= 2.0 * kappa * A.shape[0] * U
    assert linear.backward_error(A, x, b) <= 10.0 * A.shape[0] * U


def assert_solves(solver, M, s, b):
    """The last factored M's solution matches the dense reference (forward error at most
    2 kappa n u in the scaled variables, both solves backward stable)."""
    x_ref, kappa = dense_reference(M, s, b)
    x = solver.solve(b)
    err = np.linalg.norm((x - x_ref) / s)
    assert err <= 2.0 * kappa * M.shape[0] * U * np.linalg.norm(x_ref / s)


@needs_pardiso
def test_pardiso_keeps_its_analysis_while_the_pattern_holds():
    A, s = quasi_definite()
    b = np.random.default_rng(4).standard_normal(A.shape[0])
    p = make_linear_solver("pardiso")
    assert p.name == "pardiso (MKL, mtype -2)"
    p.factor(A)
    assert p.analyses == 1
    # New values on the same pattern (a Newton iteration, a shifted retry): no analysis.
    A2 = A + sp.diags(np.r_[np.full(60, 5.0), np.zeros(20)])
    p.factor(A2)
    assert p.analyses == 1
    assert_solves(p, A2, s, b)
    # A pattern inside the analysed one (entries dropped, e.g. a contact pair gone).
    coo = A2.tocoo()
    drop = (coo.row != coo.col) & (coo.row < 60) & (coo.col < 60) & (
        (coo.row + coo.col) % 7 == 0)
    A3 = sp.csr_matrix((coo.data[~drop], (coo.row[~drop], coo.col[~drop])), shape=A.shape)
    p.factor(A3)
    assert p.analyses == 1
    assert_solves(p, A3, s, b)
    # An entry outside the pattern (a new contact pair): analysed again, still right.
    A4 = A.tolil()
    A4[0, 59] = A4[59, 0] = 1.0
    A4 = A4.tocsr()
    p.factor(A4)
    assert p.analyses == 2
    assert_solves(p, A4, s, b)
    # With the unknowns' groups, a new analysis also covers the blocks from each end of
    # a new pair to the other end's neighbours (where contact spreads next).
    groups = np.arange(80) // 2
    A5 = A4.tolil()
    A5[0, 57] = A5[57, 0] = 1.0                 # (0, 57): a new pair
    A5 = A5.tocsr()
    p.factor(A5, groups=groups)
    assert p.analyses == 3
    k = next(j for j in A.indices[A.indptr[0]:A.indptr[1]]
             if j // 2 not in (0, 28) and A5[j, 57] == 0)
    A6 = A5.tolil()
    A6[k, 57] = A6[57, k] = 1.0                 # 0's neighbour k to 57: covered
    A6 = A6.tocsr()
    p.factor(A6, groups=groups)
    assert p.analyses == 3
    assert_solves(p, A6, s, b)
    assert p.pt.any()
    p.release()          # phase -1: MKL's handle is cleared
    assert not p.pt.any()


@needs_pardiso
def test_pardiso_solves_a_nonsymmetric_matrix_in_full():
    # Follower pressure on an open surface makes K nonsymmetric: the upper triangle alone
    # would solve another system, so the full matrix goes to mtype 11.
    A, s = quasi_definite()
    E = sp.random(60, 60, density=0.05, random_state=5) * 1e1     # in the K block only
    A = (A + sp.block_diag([E, sp.csr_matrix((20, 20))])).tocsr()
    b = np.random.default_rng(6).standard_normal(80)
    p = make_linear_solver("pardiso")
    p.factor(A)
    assert p.name == "pardiso (MKL, mtype 11)"
    assert_solves(p, A, s, b)


@pytest.mark.parametrize("kind", ["superlu", pytest.param("pardiso", marks=needs_pardiso)])
def test_a_singular_matrix_is_refused(kind):
    # diag(1, 0, 1) with the zero stored: SuperLU meets the zero pivot; PARDISO perturbs
    # it to 1e-8 and returns a solution off by 1e8 in that component, which the backward
    # error check refuses. Either way the static solver can shift and retry.
    A = sp.csr_matrix((np.array([1.0, 0.0, 1.0]), (np.arange(3), np.arange(3))), shape=(3, 3))
    solver = make_linear_solver(kind)
    with pytest.raises(SingularSystem):
        solver.factor(A)
        solver.solve(np.ones(3))


def _equilibria(name, contact):
    """(mesh, model, {kind: (SolverStatic, equilibrium positions)}) of the settle of
    scene ``name`` under gravity, by Newton to 1e-8 with each library."""
    scene = load_scene(name, scene_overrides[name])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    out = {}
    for kind in ("superlu", "pardiso"):
        config = load_scene(name, [*scene_overrides[name], f'solver.linear="{kind}"']).solver
        c = ContactPenalty.from_config(model, scene.contact) if contact else None
        static = SolverStatic(model, config, contact=c)
        state = model.state()
        assert static.solve(state, model.control(), tol=1e-8).converged
        out[kind] = (static, state.positions())
    return mesh, model, out


scene_overrides = {
    "cantilever": ["mesh.max_size_mm=5", "mesh.min_layers=1"],
    "pneunet": ["mesh.max_size_mm=8", "mesh.min_layers=1"],
}


def _newton_correction(static, x, control):
    """|K^-1 r(x)| max over nodes [m]: the distance of x from the equilibrium to second
    order (one Newton step from a converged iterate)."""
    pressure, f_const = static._loads(control)
    r = static.residual(x, pressure, f_const)
    K, B = static.tangent_parts(x, pressure)
    free = static.free
    d = static._descent(K.tocsr()[free][:, free], None if B is None else B[:, free],
                        r.ravel()[free])
    return 0.0 if d is None else float(np.abs(d).max())


@needs_pardiso
@pytest.mark.slow
@pytest.mark.parametrize("name,contact", [("cantilever", False), ("pneunet", True)])
def test_static_equilibrium_is_the_same_with_either_library(name, contact):
    mesh, model, out = _equilibria(name, contact)
    (s_a, x_a), (s_b, x_b) = out["superlu"], out["pardiso"]
    assert s_a.linear.name.startswith("superlu") and s_b.linear.name.startswith("pardiso")
    control = model.control()
    # Reference: each iterate is within its Newton correction d = K^-1 r of the
    # equilibrium x* (to second order in d), so |x_a - x_b| <= |d_a| + |d_b|; twice that
    # for the second-order term, plus the float64 rounding of the coordinates.
    bound = 2.0 * (_newton_correction(s_a, x_a, control) + _newton_correction(s_b, x_b, control))
    size = float(np.ptp(mesh.points, axis=0).max())
    gap = float(np.abs(x_a - x_b).max())
    assert gap <= bound + 64 * U * size
    # And both moved the body by far more than that: the comparison is not vacuous.
    assert float(np.abs(x_a - mesh.points).max()) >= 1e3 * (bound + 64 * U * size)


def test_unknown_linear_solver_is_one_scene_error():
    with pytest.raises(SceneError, match=r"linear.*umfpack.*must be one of"):
        load_scene("cantilever", ['solver.linear="umfpack"'])
    with pytest.raises(LinearSolverError, match="must be one of"):
        make_linear_solver("umfpack")


def _hide_pypardiso(monkeypatch):
    monkeypatch.setitem(sys.modules, "pypardiso", None)  # `import pypardiso` fails


def test_pardiso_without_pypardiso_stops_with_one_line(monkeypatch, tmp_path, capsys):
    _hide_pypardiso(monkeypatch)
    rc = main(["simulate", "cantilever", "--max-size-mm", "8", "--set", 'solver.linear="pardiso"',
               "--set", "mesh.min_layers=1", "--quasi-static", "--duration-s", "0.04",
               "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and err[0].startswith("warpfinger: error: ")
    assert "pypardiso" in err[0] and "superlu" in err[0]
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.parametrize("hidden", [False, True])
def test_auto_names_the_solver_it_used(monkeypatch, tmp_path, hidden):
    if hidden:
        _hide_pypardiso(monkeypatch)
    elif not HAVE_PARDISO:
        pytest.skip("pypardiso (MKL) not installed")
    assert make_linear_solver("auto").name.startswith("superlu" if hidden else "pardiso")
    out = tmp_path / "run"
    rc = main(["simulate", "cantilever", "--max-size-mm", "8", "--set", "mesh.min_layers=1",
               "--quasi-static", "--tip-load-n", "1e-4", "--duration-s", "0.02",
               "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    expected = linear.LinearSuperLU().name if hidden else "pardiso (MKL, mtype -2)"
    assert summary["linear_solver"] == expected
