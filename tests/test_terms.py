"""Energy terms (warpfinger.fem.terms) and the P1 element family, in float64.

Each term's gradient is checked against central differences of its energy and its Hessian
against central differences of its gradient, on a block of a few tets and on the coarse
finger; the analytic element Hessian against the complex-step one; Yeoh's uniaxial closed
form through the term; and the P1 patch test.

Tolerances. A central difference of phi(t) = E(x + t v) with step h has the truncation
error h^2 |phi'''| / 6 and the rounding error about u |E| / h (u = 2^-53, |E| the size of
the summands). phi''' is estimated by the third difference with a step H = 30 h, far in
the asymptotic range yet far above rounding; the assertions allow 4 times the sum of the
two, plus a factor on the rounding for the number of summands (at most 1e3).
"""

import numpy as np
import pytest
import scipy.sparse as sp
import warp as wp

from warpfinger.fem.assembly import Assembler
from warpfinger.fem.elements import ELEMENT_FAMILIES, TetP1, element_family
from warpfinger.fem.reference_numpy import ReferenceModel
from warpfinger.fem.smoothing import edge_domains
from warpfinger.fem.terms import (TERMS, Clamp, Contact, FollowerPressure, Gravity, Loads,
                                  PointLoad, Substrate, VolumetricElement, VolumetricNodal,
                                  YeohDeviatoric)

wp.init()

U = 2.0 ** -53
C10, C20, C30, BULK = 1.58e4, 4.8e2, 1.13e2, 1.57e6   # [Pa], the default Ecoflex


# --- meshes ------------------------------------------------------------------------------


def block_mesh(cells=(2, 2, 2), size=1.0e-3):
    """A box of cubes of edge ``size`` [m], each split into 6 tets around its diagonal."""
    nx, ny, nz = cells
    g = np.stack(np.meshgrid(*(np.arange(c + 1) for c in cells), indexing="ij"), -1)
    points = g.reshape(-1, 3) * size
    idx = np.arange(len(points)).reshape(nx + 1, ny + 1, nz + 1)
    kuhn = [(0, 1, 3, 7), (0, 1, 5, 7), (0, 2, 3, 7), (0, 2, 6, 7), (0, 4, 5, 7), (0, 4, 6, 7)]
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                corner = [idx[i + (b & 1), j + ((b >> 1) & 1), k + ((b >> 2) & 1)]
                          for b in range(8)]
                tets += [[corner[c] for c in t] for t in kuhn]
    tets = np.array(tets, dtype=np.int64)
    p = points[tets]
    neg = np.linalg.det(np.swapaxes(p[:, 1:] - p[:, :1], 1, 2)) < 0
    tets[neg] = tets[neg][:, [0, 2, 1, 3]]
    return points, tets


def reference(points, tets, nodal=True, edge=False, faces=None):
    """A ``ReferenceModel`` of a bare mesh: default Ecoflex, no clamp."""
    dm = np.swapaxes(points[tets[:, 1:]] - points[tets[:, :1]], 1, 2)
    vol = np.linalg.det(dm) / 6.0
    node_vol = np.bincount(tets.ravel(), weights=np.repeat(vol / 4, 4), minlength=len(points))
    faces = np.zeros((0, 3), np.int64) if faces is None else faces
    return ReferenceModel(
        tets=tets, dm_inv=np.linalg.inv(dm), rest_volume=vol, node_rest_volume=node_vol,
        inv_mass=1.0 / (1070.0 * node_vol), fixed=np.zeros((len(points), 3), bool),
        faces=faces, face_cavity=np.zeros(len(faces), np.int64),
        c10=C10, c20=C20, c30=C30, bulk=BULK, gravity=np.array([0.0, 0.0, -9.81]),
        nodal=nodal, domains=edge_domains(tets, vol) if edge else None)


def strained(points, seed=0, noise=0.05):
    """Points under a generic finite strain (stretch, shear, rotation) plus node noise of
    ``noise`` times the smallest edge: every element differently deformed."""
    rng = np.random.default_rng(seed)
    F = np.array([[1.15, 0.10, -0.05], [0.03, 0.92, 0.08], [-0.06, 0.04, 1.05]])
    return points @ F.T + noise * 1e-3 * rng.standard_normal(points.shape)


# --- finite-difference checks ------------------------------------------------------------


def third_derivative(phi, H):
    """phi'''(0) by the central third difference of step H (phi vector- or scalar-valued)."""
    return (phi(2 * H) - 2 * phi(H) + 2 * phi(-H) - phi(-2 * H)) / (2 * H ** 3)


def check_gradient(term, x, loads, h, v, magnitude=None):
    """|g . v - central difference of E| within truncation + rounding (module docstring)."""
    def phi(t):
        return term.energy(x + t * v, loads)

    fd = (phi(h) - phi(-h)) / (2 * h)
    exact = float(np.sum(term.gradient(x, loads) * v))
    trunc = h ** 2 * abs(third_derivative(phi, 30 * h)) / 6
    size = abs(term.energy(x, loads)) if magnitude is None else magnitude
    rounding = 1e3 * U * size / h
    assert abs(fd - exact) <= 4 * (trunc + rounding) + 1e-14 * abs(exact), (fd, exact)
    return abs(fd - exact), trunc + rounding


def dense_hessian(term, x, loads):
    """The term's Hessian as a dense (3n, 3n) matrix, low-rank and matrix parts included."""
    part = term.hessian(x, loads)
    K, low = Assembler(len(x)).assemble([part])
    if low is not None:
        B, w = low
        K = K + B.T @ sp.diags(w) @ B
    return K


def check_hessian(term, x, loads, h, v):
    """|H v - central difference of the gradient| within truncation + rounding."""
    def psi(t):
        return term.gradient(x + t * v, loads).ravel()

    fd = (psi(h) - psi(-h)) / (2 * h)
    hv = dense_hessian(term, x, loads) @ v.ravel()
    trunc = h ** 2 * np.linalg.norm(third_derivative(psi, 30 * h)) / 6
    rounding = 1e3 * U * np.linalg.norm(term.gradient(x, loads)) / h
    err = np.linalg.norm(hv - fd)
    assert err <= 4 * (trunc + rounding) + 1e-14 * np.linalg.norm(hv), (err, trunc, rounding)
    return err, trunc + rounding


LOADS = Loads(pressure=np.array([4.0e3]), point_force=np.array([0.01, -0.02, 0.03]))


# --- the element family ------------------------------------------------------------------


def test_p1_family_and_registry():
    assert ELEMENT_FAMILIES[1] is TetP1 and element_family(1) is TetP1
    assert element_family(2).nodes_per_element == 10
    with pytest.raises(ValueError, match="known orders"):
        element_family(3)
    rng = np.random.default_rng(0)
    xi = rng.uniform(0, 0.3, (5, 3))
    N = TetP1.shape(xi)
    # Partition of unity and linear completeness: sum N = 1, sum N_a xi_a = xi.
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    assert np.allclose(N.sum(axis=1), 1.0, atol=1e-15)
    assert np.allclose(N @ corners, xi, atol=1e-15)
    # Quadrature: int over the unit tet of 1 = 1/6, of xi_1 = 1/24, of xi_1^2 = 1/60.
    for degree in (1, 2):
        pts, w = TetP1.quadrature(degree)
        assert w.sum() == pytest.approx(1 / 6, abs=1e-15)
        assert w @ pts[:, 0] == pytest.approx(1 / 24, abs=1e-15)
    pts, w = TetP1.quadrature(2)
    assert w @ pts[:, 0] ** 2 == pytest.approx(1 / 60, abs=1e-15)
    # Lumped mass: rho V_e / 4 per node, total rho V.
    points, tets = block_mesh((2, 1, 1))
    m = TetP1.lumped_mass(points, tets, 1070.0)
    assert m.sum() == pytest.approx(1070.0 * 2e-9, rel=1e-12)
    vol = np.linalg.det(np.swapaxes(points[tets[:, 1:]] - points[tets[:, :1]], 1, 2)) / 6
    assert np.allclose(m, np.bincount(tets.ravel(), np.repeat(1070 * vol / 4, 4)), rtol=1e-12)
    # Boundary: the box's surface, 2 triangles per unit square, wound outward (the
    # divergence theorem gives the volume back: (1/3) sum_f c_f . a_f = V).
    tri = TetP1.boundary_triangles(tets)
    assert len(tri) == 2 * (2 * 2 * 1 + 2 * 2 * 1 + 2 * 1 * 1)
    a = 0.5 * np.cross(points[tri[:, 1]] - points[tri[:, 0]], points[tri[:, 2]] - points[tri[:, 0]])
    c = points[tri].mean(axis=1)
    assert np.einsum("ij,ij->", c, a) / 3 == pytest.approx(2e-9, rel=1e-12)
    # Material points: the weights read a linear field exactly.
    e = np.array([3, 7])
    X = points[tets[e]].mean(axis=1) + 1e-5
    xi = TetP1.reference_coordinates(points, tets, e, X)
    w = TetP1.interpolation_weights(xi)
    assert np.allclose(np.einsum("nk,nki->ni", w, points[tets[e]]), X, atol=1e-18)


# --- gradients and Hessians on a few tets -------------------------------------------------


def block_terms():
    points, tets = block_mesh()
    faces = TetP1.boundary_triangles(tets)   # a closed surface: the pressure's potential
    ref_nodal = reference(points, tets, nodal=True, faces=faces)
    ref_elem = reference(points, tets, nodal=False, faces=faces)
    ref_edge = reference(points, tets, nodal=True, edge=True)
    mass = TetP1.lumped_mass(points, tets, 1070.0)
    return points, {
        "yeoh-element": YeohDeviatoric(TetP1, ref_elem),
        "yeoh-edge": YeohDeviatoric(TetP1, ref_edge),
        "volumetric-element": VolumetricElement(TetP1, ref_elem),
        "volumetric-nodal": VolumetricNodal(TetP1, ref_nodal),
        "pressure": FollowerPressure(TetP1, ref_nodal),
        "gravity": Gravity(TetP1, mass, [0.0, 0.0, -9.81]),
        "point-load": PointLoad(TetP1, [1, 5, 7], [0.2, 0.3, 0.5], len(points)),
    }


@pytest.mark.parametrize("name", ["yeoh-element", "yeoh-edge", "volumetric-element",
                                  "volumetric-nodal", "pressure", "gravity", "point-load"])
def test_gradient_and_hessian_are_derivatives_on_a_few_tets(name):
    points, terms = block_terms()
    term = terms[name]
    x = strained(points)
    v = np.random.default_rng(3).standard_normal(x.shape)
    # h: 1e-8 m of motion on 1 mm elements (strain increments 1e-5): truncation
    # (1e-5)^2 relative, rounding 1e3 u |E| / h about 1e-5 relative to g . v at |E| / |g|
    # about the 50 um of the prestrain; both measured, not assumed, by the checks.
    h = 1.0e-8
    magnitude = None
    if name == "pressure":
        # Its summands p x0 . (x1 x x2) / 6 cancel over the closed surface.
        xf = x[term.ref.faces]
        magnitude = 4.0e3 / 6 * np.abs(np.einsum("ij,ij->i", xf[:, 0],
                                                 np.cross(xf[:, 1], xf[:, 2]))).sum()
    check_gradient(term, x, LOADS, h, v, magnitude)
    if term.linear:
        assert term.hessian(x, LOADS) is None
        assert np.allclose(term.gradient(x, LOADS), term.gradient(x + v, LOADS), rtol=0,
                           atol=0)
    else:
        check_hessian(term, x, LOADS, h, v)
        H = dense_hessian(term, x, LOADS)
        # Symmetric: second derivatives of a potential (pressure: on a closed surface).
        assert abs(H - H.T).max() <= 1e-12 * abs(H).max()


def test_pressure_hessian_is_symmetric_only_over_a_closed_surface():
    points, terms = block_terms()
    term = terms["pressure"]
    x = strained(points)
    # Reference: per face the load stiffness (p / 6) da/dx is not symmetric; one face alone.
    part = term.hessian(x, LOADS)
    one = part.blocks[0]
    assert abs(one - one.T).max() > 1e-3 * abs(one).max()
    # E = (p / 6) sum_f x0 . (x1 x x2) = -p V_cavity for faces wound into the cavity;
    # the block's outer surface is wound out of it, so E = +p V_block (8 mm^3 strained).
    xf = x[term.ref.faces]
    V = np.einsum("ij,ij->", xf[:, 0], np.cross(xf[:, 1], xf[:, 2])) / 6
    assert term.energy(x, LOADS) == pytest.approx(4.0e3 * V, rel=1e-12)
    assert V == pytest.approx(8e-9 * np.linalg.det(
        np.array([[1.15, 0.10, -0.05], [0.03, 0.92, 0.08], [-0.06, 0.04, 1.05]])), rel=0.05)


# --- the analytic Hessian against the complex-step one -----------------------------------


def coarse_solver(volumetric, deviatoric, contact=False):
    from warpfinger.fem.model import build_model
    from warpfinger.fem.solvers.static import SolverStatic
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   f'solver.volumetric="{volumetric}"',
                                   f'solver.deviatoric="{deviatoric}"'])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, mesh, model, SolverStatic(model, scene.solver)


@pytest.mark.parametrize("deviatoric", ["element", "edge"])
@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_analytic_tangent_equals_the_complex_step_one(volumetric, deviatoric):
    scene, mesh, model, solver = coarse_solver(volumetric, deviatoric)
    x = mesh.points + 1e-4 * np.random.default_rng(0).standard_normal(mesh.points.shape)
    for pressure in (0.0, 3.0e3):
        K, B = solver.tangent_parts(x, pressure)
        Kc, Bc = solver.complex_step_tangent_parts(x, pressure)
        # Both exact to float64 rounding of the element sums (complex step: no
        # cancellation; analytic: a few dozen operations per entry): 1e-9 leaves a
        # factor 1e6 over u, for the conditioning of J^(-2/3) and F^-T of thin elements.
        assert abs(K - Kc).max() <= 1e-9 * abs(Kc).max()
        assert (B is None) == (Bc is None)
        if B is not None:
            assert abs(B - Bc).max() <= 1e-9 * abs(Bc).max()


def test_gradient_and_hessian_on_the_coarse_finger():
    scene, mesh, model, solver = coarse_solver("nodal", "element")
    x = mesh.points + 1e-4 * np.random.default_rng(1).standard_normal(mesh.points.shape)
    v = np.random.default_rng(2).standard_normal(x.shape)
    loads = Loads(pressure=np.array([4.0e3]), point_force=np.zeros(3))
    for term in solver.terms:
        if term.linear:
            continue
        # h = 1e-8 m on 8 mm elements: truncation (1e-8 / 1e-3)^2 relative at the
        # smallest edges, measured by the third difference in the checks.
        magnitude = None
        if term.name == "pressure":
            xf = x[term.ref.faces]
            magnitude = 4.0e3 / 6 * np.abs(np.einsum("ij,ij->i", xf[:, 0],
                                                     np.cross(xf[:, 1], xf[:, 2]))).sum()
        check_gradient(term, x, loads, 1e-8, v, magnitude)
        check_hessian(term, x, loads, 1e-8, v)


def test_contact_term_on_two_blocks_in_touch():
    from tests.test_contact import moved, two_blocks
    from warpfinger.fem.contact import ContactPenalty

    scene, mesh, model, n_a = two_blocks(1.0e-3)
    penalty = ContactPenalty(model)
    term = Contact(TetP1, penalty, model)
    x = moved(model, n_a, 1.1e-3).positions()      # B 0.1 mm into the 0.2 mm skin
    x[n_a:, 0] += 0.37e-3                          # over the middle of A's triangles
    s, tri, w, k, gap, n = term.pairs(x)
    active = gap > 0
    assert np.count_nonzero(active) >= 16
    # Kept away from the activation distance: the touching pairs' distances d differ
    # from delta by far more than the checks' steps (at most 2 x 30 x 1e-10 m times
    # |v| <= 5) move a vertex; the candidates found just beyond delta (features of one
    # block at a rest distance of delta) are held still, so none starts touching.
    d = np.linalg.norm(x[s] - np.einsum("pi,pij->pj", w, x[tri]), axis=1)
    assert np.abs(d[active] - penalty.thickness).min() > 1e-7
    v = np.random.default_rng(4).standard_normal(x.shape)
    v[s[~active]] = 0.0
    v[tri[~active].ravel()] = 0.0
    check_gradient(term, x, None, 1e-10, v)
    # The Gauss-Newton Hessian drops the distance's curvature; exact along a translation
    # of B along the normal (z), where every pair's distance changes linearly.
    # (The pairs just beyond delta lie within one block: a rigid motion keeps them.)
    vz = np.zeros_like(x)
    vz[n_a:, 2] = 1.0
    check_hessian(term, x, None, 1e-10, vz)
    # Force balance: the contact forces on A and B are equal and opposite.
    g = term.gradient(x)
    assert np.allclose(g[:n_a].sum(axis=0), -g[n_a:].sum(axis=0), atol=1e-15)


def test_substrate_term():
    from warpfinger.fem.model import build_model
    from warpfinger.fem.substrate import SubstrateStrip
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    scene = load_scene("pneunet", ["mesh.max_size_mm=8", "mesh.min_layers=1",
                                   "substrate.enabled=true"])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    strip = SubstrateStrip.from_scene(model, scene)
    term = TERMS["substrate"](TetP1, strip)
    x = mesh.points + 1e-4 * np.random.default_rng(5).standard_normal(mesh.points.shape)
    v = np.random.default_rng(6).standard_normal(x.shape)
    check_gradient(term, x, None, 1e-9, v)
    check_hessian(term, x, None, 1e-9, v)
    state = model.state()
    state.set_positions(x)
    # The host energy is the device model's (float64 on the host in both).
    assert term.energy(x) == pytest.approx(strip.energy(state), rel=1e-12)


# --- closed forms -------------------------------------------------------------------------


def test_yeoh_uniaxial_closed_form_through_the_term():
    points, tets = block_mesh()
    term = YeohDeviatoric(TetP1, reference(points, tets, nodal=False))
    V = 8e-9
    for lam in (0.8, 1.0, 1.3, 2.0):
        F = np.diag([lam, lam ** -0.5, lam ** -0.5])
        x = points @ F.T
        # Reference: incompressible uniaxial Yeoh, I1 = lam^2 + 2 / lam, a = I1 - 3,
        # W = C10 a + C20 a^2 + C30 a^3 and the nominal stress
        # P = dW/dlam = 2 (lam - lam^-2) (C10 + 2 C20 a + 3 C30 a^2).
        a = lam ** 2 + 2 / lam - 3
        W = C10 * a + C20 * a ** 2 + C30 * a ** 3
        P = 2 * (lam - lam ** -2) * (C10 + 2 * C20 * a + 3 * C30 * a ** 2)
        # The energy: V W; d E / d lam along x(lam) = F(lam) X is V P.
        assert term.energy(x) == pytest.approx(V * W, rel=1e-12, abs=1e-25)
        dx = points * np.array([1.0, -0.5 * lam ** -1.5, -0.5 * lam ** -1.5])
        assert np.sum(term.gradient(x) * dx) == pytest.approx(V * P, rel=1e-12, abs=1e-22)


@pytest.mark.parametrize("scheme", ["element", "nodal", "edge"])
def test_p1_patch_test_interior_nodes_in_equilibrium(scheme):
    points, tets = block_mesh((3, 3, 3))
    ref = reference(points, tets, nodal=scheme != "element", edge=scheme == "edge")
    terms = [YeohDeviatoric(TetP1, ref),
             (VolumetricElement if scheme == "element" else VolumetricNodal)(TetP1, ref)]
    F = np.array([[1.2, 0.15, -0.05], [0.02, 0.9, 0.1], [-0.08, 0.05, 1.1]])
    x = points @ F.T + np.array([1e-3, -2e-3, 5e-4])
    g = sum(t.gradient(x) for t in terms)
    lo, hi = points.min(axis=0), points.max(axis=0)
    interior = np.all((points > lo + 1e-12) & (points < hi - 1e-12), axis=1)
    assert interior.sum() == 8
    # Reference: a homogeneous F is an equilibrium of every interior node (the element
    # stresses are all P(F), and each node's shape-gradient weights sum to zero). Each
    # interior sum has 24 element contributions of size |g_boundary|: rounding 1e2 u.
    assert np.abs(g[interior]).max() <= 1e2 * U * np.abs(g).max()
    assert np.abs(g[~interior]).max() > 0


def test_clamp_eliminates_the_held_components():
    fixed = np.zeros((4, 3), bool)
    fixed[0] = True
    fixed[2, 1] = True
    clamp = Clamp(fixed)
    assert clamp.free.sum() == 8
    x = clamp.hold(np.zeros((4, 3)), np.ones((4, 3)))
    assert x[0].tolist() == [1, 1, 1] and x[2].tolist() == [0, 1, 0]
    K = sp.identity(12, format="csr") * 2.0
    assert clamp.restrict(K).shape == (8, 8)
    assert Clamp.from_mask(np.array([7, 0, 2, 0])).fixed.tolist() == fixed.tolist()


def test_assembler_reuses_its_scatter_map_and_sums_duplicates():
    points, tets = block_mesh((1, 1, 1))
    asm = Assembler(len(points))
    rng = np.random.default_rng(7)
    from warpfinger.fem.terms import HessianBlocks

    blocks = rng.standard_normal((len(tets), 12, 12))
    K1, _ = asm.assemble([HessianBlocks(conn=tets, blocks=blocks)])
    K2, _ = asm.assemble([HessianBlocks(conn=tets.copy(), blocks=2 * blocks)])
    assert len(asm._maps) == 1
    # Reference: the COO sum over the blocks.
    from warpfinger.fem.assembly import block_indices

    rows, cols = block_indices(tets)
    ref = sp.coo_matrix((blocks.ravel(), (rows, cols)), shape=K1.shape).toarray()
    assert np.allclose(K1.toarray(), ref, rtol=0, atol=1e-13)
    assert np.allclose(K2.toarray(), 2 * ref, rtol=0, atol=1e-13)
