"""The quadratic tetrahedron and its energy terms: shape functions, quadrature, masses,
derivatives, the patch test, curved-face pressure and the stability of P2/P1 volume.

References beside each assertion; meshes are a few hundred elements so the file runs in
well under a minute.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from warpfinger.fem.assembly import Assembler
from warpfinger.fem.elements import TetP2
from warpfinger.fem.elements.p2 import SUB_TETS, TRIANGLE_RULE_DEGREE_4, triangle6_shape
from warpfinger.fem.model import build_model
from warpfinger.fem.terms import Loads
from warpfinger.fem.terms.pressure_curved import (FollowerPressureCurved, curved_area_vectors,
                                                  enclosed_volume6)
from warpfinger.fem.terms.quadrature import QuadraturePoints
from warpfinger.fem.terms.volumetric_corner import VolumetricCorner, inf_sup_constant
from warpfinger.fem.terms.yeoh_qp import YeohDeviatoricQP
from warpfinger.geometry.boxes import BoxSolid
from warpfinger.geometry.mesh import elevate, tet_volumes
from warpfinger.geometry.mesher import build_mesh, mesh_solid
from warpfinger.scene import load_scene

C10, C20, C30, BULK = 1.58e4, 480.0, 113.0, 1.56e6


def _box_mesh(n: int, size: float = 0.01, order: int = 2):
    ext = ((0.0, 0.0, 0.0), (size, size, size))
    solid = BoxSolid(extent=ext, voids=(), breaks=tuple(np.array([0.0, size]) for _ in range(3)),
                     chamber_count=0)
    mesh = mesh_solid(solid, max_size=size / n, min_layers=n)
    return elevate(mesh) if order == 2 else mesh


@pytest.fixture(scope="module")
def finger_p2():
    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1", "mesh.order=2",
                                   "contact.enabled=false"])
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh)


# --- the element ----------------------------------------------------------------------------

def test_shape_functions_interpolate_nodes_and_sum_to_one():
    """N_a(xi_b) = delta_ab at the ten nodes; sum_a N_a = 1 and sum_a dN_a = 0 everywhere."""
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    edges = [(0, 1), (1, 2), (0, 2), (0, 3), (1, 3), (2, 3)]
    nodes = np.concatenate([corners, [0.5 * (corners[i] + corners[j]) for i, j in edges]])
    assert np.allclose(TetP2.shape(nodes), np.eye(10), atol=1e-15)
    xi = np.random.default_rng(1).dirichlet(np.ones(4), 20)[:, 1:]
    assert np.allclose(TetP2.shape(xi).sum(axis=1), 1.0, atol=1e-14)
    assert np.allclose(TetP2.shape_gradients(xi).sum(axis=1), 0.0, atol=1e-13)


def test_shape_gradients_are_the_derivatives_of_the_shape_functions():
    """dN/dxi_j by central differences (error O(h^2) = 0 for quadratics: only rounding)."""
    xi = np.random.default_rng(2).dirichlet(np.ones(4), 5)[:, 1:]
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        fd = (TetP2.shape(xi + e) - TetP2.shape(xi - e)) / (2 * h)
        assert np.allclose(TetP2.shape_gradients(xi)[:, :, j], fd, atol=1e-8)


@pytest.mark.parametrize("degree", [2, 4])
def test_quadrature_is_exact_to_its_degree(degree):
    """int_T xi^a eta^b zeta^c = a! b! c! / (a + b + c + 3)! on the unit tet, a+b+c <= degree."""
    pts, w = TetP2.quadrature(degree)
    for a in range(degree + 1):
        for b in range(degree + 1 - a):
            for c in range(degree + 1 - a - b):
                exact = math.factorial(a) * math.factorial(b) * math.factorial(c) \
                    / math.factorial(a + b + c + 3)
                got = np.sum(w * pts[:, 0] ** a * pts[:, 1] ** b * pts[:, 2] ** c)
                assert got == pytest.approx(exact, rel=1e-13, abs=1e-16)


def test_triangle_rule_is_exact_to_degree_four():
    """int u^a v^b over the unit triangle = a! b! / (a + b + 2)!, a + b <= 4."""
    uv, w = TRIANGLE_RULE_DEGREE_4
    for a in range(5):
        for b in range(5 - a):
            exact = math.factorial(a) * math.factorial(b) / math.factorial(a + b + 2)
            assert np.sum(w * uv[:, 0] ** a * uv[:, 1] ** b) == pytest.approx(exact, rel=1e-12)
    N, Nu, Nv = triangle6_shape(uv)
    assert np.allclose(N.sum(axis=1), 1.0) and np.allclose(Nu.sum(axis=1), 0.0)


def test_hrz_masses_are_positive_and_scale_the_consistent_diagonal():
    """HRZ: m_a = M_aa / sum_b M_bb * m_e; M_aa = rho int N_a^2 (degree 4, exact with the
    11-point rule); the result is corners m/36, edges 4m/27, all > 0, sum = rho V."""
    pts, w = TetP2.quadrature(4)
    diag = 6.0 * np.sum(w[:, None] * TetP2.shape(pts) ** 2, axis=0)    # per unit volume
    hrz = diag / diag.sum()
    assert np.allclose(hrz[:4], 1 / 36, rtol=1e-12) and np.allclose(hrz[4:], 4 / 27, rtol=1e-12)
    mesh = _box_mesh(2)
    m = TetP2.lumped_mass(mesh.points, mesh.tets, 1070.0)
    assert m.min() > 0
    assert m.sum() == pytest.approx(1070.0 * 1e-6, rel=1e-12)


def test_sub_tets_are_positive_and_fill_the_element():
    """The eight sub-tets of a positively oriented element are positive and their volumes
    sum to the element's (each corner tet V/8, the octahedron V/2)."""
    mesh = _box_mesh(1)
    v = tet_volumes(mesh.points, TetP2.sub_tets(mesh.tets)).reshape(-1, 8)
    V = tet_volumes(mesh.points, mesh.tets)
    assert np.all(v > 0)
    assert np.allclose(v.sum(axis=1), V, rtol=1e-12)
    assert SUB_TETS.shape == (8, 4)


def test_elevated_finger_keeps_volumes_and_clamps_edge_nodes(finger_p2):
    """Elevation adds nodes only: solid and cavity volume unchanged; every node of a
    clamped face (x <= k) is clamped, midpoints included."""
    scene, mesh, _ = finger_p2
    lin = build_mesh(load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1"]))
    assert mesh.summary()["solid_volume_mm3"] == pytest.approx(
        lin.summary()["solid_volume_mm3"], rel=1e-12)
    assert mesh.cavity_volumes() == pytest.approx(lin.cavity_volumes(), rel=1e-12)
    clamped = np.flatnonzero(mesh.points[:, 0] <= scene.clamp.length + 1e-12)
    assert np.array_equal(np.sort(mesh.fixed_nodes), clamped)


# --- the terms ------------------------------------------------------------------------------

def _terms(model):
    qp = QuadraturePoints.from_model(model)
    mesh = model.mesh
    return [YeohDeviatoricQP(TetP2, qp, C10, C20, C30), VolumetricCorner(TetP2, qp, BULK),
            FollowerPressureCurved(TetP2, mesh.pressure_faces6, mesh.pressure_face6_cavity),
            VolumetricCorner(TetP2, qp, BULK, "consistent")]


@pytest.mark.parametrize("which", [0, 1, 2, 3])
def test_gradient_and_hessian_are_derivatives(finger_p2, which):
    """g . d = (E(x + h d) - E(x - h d)) / 2h and H d = (g(x + h d) - g(x - h d)) / 2h.

    Central differences: truncation O(h^2 |E'''|), about 1e-10 relative at h = 1e-7 m on
    displacements of 0.1 mm; rounding eps |E| / h, about 1e-7 relative for the energy at
    x ~ 0.1 m (the positions' scale). Tolerances: 2e-6 (energy), 1e-6 (gradient)."""
    _, _, model = finger_p2
    term = _terms(model)[which]
    rng = np.random.default_rng(3)
    X = model.rest_positions_np
    x = X + 1e-4 * rng.standard_normal(X.shape)
    loads = Loads(pressure=np.array([5e3]), point_force=np.zeros(3))
    d = rng.standard_normal(x.shape)
    h = 1e-7
    g = term.gradient(x, loads)
    fd = (term.energy(x + h * d, loads) - term.energy(x - h * d, loads)) / (2 * h)
    assert np.sum(g * d) == pytest.approx(fd, rel=2e-6)
    H = term.hessian(x, loads)
    K, low = Assembler(len(x)).assemble([H])
    Kd = K @ d.ravel()
    if low is not None:   # + B^T diag(w) B d, or B^T C^-1 B d (the consistent pressure mass)
        B, w = low
        Bd = B @ d.ravel()
        Kd = Kd + B.T @ (w * Bd if not sp.issparse(w) else spla.splu(w.tocsc()).solve(Bd))
    fdg = ((term.gradient(x + h * d, loads) - term.gradient(x - h * d, loads)) / (2 * h)).ravel()
    assert np.linalg.norm(Kd - fdg) <= 1e-6 * np.linalg.norm(fdg)
    # Symmetric: an energy's Hessian (the pressure's once summed over the closed cavity;
    # the low-rank part B^T W B is symmetric by construction).
    assert abs(K - K.T).max() <= 1e-12 * abs(K).max()


def test_patch_test_affine_motion_is_reproduced_exactly():
    """x = A X + c: F = A at every point, J_a = det A at every corner, and the interior
    nodes carry no force (sum_e int P(A) grad N_a = 0 for a node off the boundary), to
    rounding: 1e-10 of the boundary nodes' force."""
    mesh = _box_mesh(3)
    scene = load_scene("cantilever", ["geometry.length_mm=20", "clamp.length_mm=1"])
    model = build_model(scene, mesh)
    qp = QuadraturePoints.from_model(model)
    A = np.array([[1.1, 0.05, -0.02], [0.03, 0.95, 0.04], [-0.01, 0.02, 1.02]])
    x = model.rest_positions_np @ A.T + np.array([1e-3, -2e-3, 5e-4])
    assert np.allclose(qp.deformation_gradients(x), A, atol=1e-12)
    vol = VolumetricCorner(TetP2, qp, BULK)
    assert np.allclose(vol.corner_volumes(x) / vol.rest_volume, np.linalg.det(A), rtol=1e-12)
    f = YeohDeviatoricQP(TetP2, qp, C10, C20, C30).gradient(x, None) + vol.gradient(x, None)
    boundary = np.unique(mesh.surface_faces)
    interior = np.setdiff1d(np.arange(mesh.node_count), boundary)
    assert interior.size > 0
    scale = np.abs(f[boundary]).max()
    assert np.abs(f[interior]).max() <= 1e-10 * scale


def test_curved_cavity_volume_and_area_vector_are_exact():
    """Under phi(X) = (X (1 + b Y), Y, Z), quadratic so P2 interpolates it exactly: the
    enclosed volume is int det(grad phi) dV = V (1 + b Ybar), and the curved area vector of
    the box's faces sums to zero (a closed surface); the flat sub-triangles miss the
    volume by O(b^2 h^2). The pressure term's per-face resultant is p int n dA."""
    mesh = _box_mesh(2)
    from warpfinger.fem.elements.p2 import EDGES  # noqa: F401  (node order used by elevate)

    faces6 = TetP2.boundary_triangles(mesh.tets)
    b = 40.0
    X = mesh.points
    x = X.copy()
    x[:, 0] = X[:, 0] * (1.0 + b * X[:, 1])
    V, ybar = 1e-6, 0.005
    vol = enclosed_volume6(x, faces6, np.zeros(len(faces6), int), 1)[0]
    assert vol == pytest.approx(V * (1.0 + b * ybar), rel=1e-12)
    assert np.abs(curved_area_vectors(x, faces6).sum(axis=0)).max() <= 1e-16
    term = FollowerPressureCurved(TetP2, faces6, np.zeros(len(faces6), int))
    loads = Loads(pressure=np.array([1e3]), point_force=np.zeros(3))
    per_face = term.face_gradients(x, loads).sum(axis=1)
    assert np.allclose(per_face, 1e3 * curved_area_vectors(x, faces6), rtol=1e-12, atol=1e-18)


# --- stability of the P2/P1 volume ----------------------------------------------------------

def inf_sup(n: int, pressure_mass: str = "lumped") -> float:
    """beta_h of the corner-volume pair on the unit cube meshed n x n x n
    (``volumetric_corner.inf_sup_constant``)."""
    mesh = _box_mesh(n, size=1.0)
    scene = load_scene("cantilever", ["geometry.length_mm=20", "clamp.length_mm=1"])
    return inf_sup_constant(build_model(scene, mesh), pressure_mass)


@pytest.mark.parametrize("pressure_mass", ["lumped", "consistent"])
def test_p2_p1_volume_is_inf_sup_stable(pressure_mass):
    """beta_h on three nested cube meshes (h = 1/2, 1/3, 1/4) does not fall with h: the
    finest is at least 0.9 of the coarsest, and all stay above 0.05 (a locking pair falls
    like h; VALIDATION.md, "Quadratic tetrahedra: inf-sup", carries finer meshes)."""
    betas = [inf_sup(n, pressure_mass) for n in (2, 3, 4)]
    assert min(betas) > 0.05
    assert betas[-1] >= 0.9 * betas[0]


# --- scene rules --------------------------------------------------------------------------

@pytest.mark.parametrize("sets,fragment", [
    (["mesh.order=2", 'solver.kind="xpbd"'], "[mesh] order = 2: is not available with"),
    (['solver.pressure_mass="consistent"', 'solver.kind="explicit"'],
     "[solver] pressure_mass = 'consistent': is not available"),
    (["mesh.order=3"], "[mesh] order = 3: must be one of"),
])
def test_unsupported_combinations_stop_with_one_line(tmp_path, sets, fragment):
    """A P2 XPBD run, a consistent pressure mass with the explicit step and an unknown
    order each exit 2 with one line naming the key, before any output."""
    import subprocess
    import sys

    out = tmp_path / "run"
    args = [sys.executable, "-m", "warpfinger", "simulate", "pneunet", "--max-size-mm", "8",
            "--out", str(out)]
    for s in sets:
        args += ["--set", s]
    result = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert fragment in result.stderr, result.stderr
    assert result.stderr.strip().count("\n") == 0
    assert not out.exists()


def test_consistent_pressure_mass_is_the_newton_default_and_lumped_the_explicit():
    """``auto``: the Newton solvers take the consistent mass, the explicit one lumped."""
    import types

    from warpfinger.fem.solvers.static import pressure_mass_scheme

    assert pressure_mass_scheme(types.SimpleNamespace(kind="implicit")) == "consistent"
    assert pressure_mass_scheme(types.SimpleNamespace(kind="explicit")) == "lumped"
    assert pressure_mass_scheme(types.SimpleNamespace(
        kind="explicit", pressure_mass="consistent")) == "consistent"
