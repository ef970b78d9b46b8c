"""Edge-smoothed deviatoric strain (warpfinger.fem.smoothing): domains, patch test, modes."""

import numpy as np
import pytest
import warp as wp

from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.fem.smoothing import TET_EDGES, edge_domains
from warpfinger.fem.solvers.explicit import SolverExplicit
from warpfinger.fem.solvers.static import SolverStatic

wp.init()

U32 = 2.0**-24


def block(deviatoric, *extra):
    """A 10 x 5 x 5 mm box meshed at 2.5 mm (2 layers), its model and explicit solver."""
    scene = load_scene("cantilever", [
        "geometry.length_mm=10", "geometry.width_mm=5", "geometry.height_mm=5",
        "clamp.length_mm=1", "sensors.length_mm=0.5", "mesh.max_size_mm=2.5",
        "mesh.min_layers=2", f'solver.deviatoric="{deviatoric}"', *extra])
    mesh = build_mesh(scene)
    model = build_model(scene, mesh)
    return scene, mesh, model, SolverExplicit(model, scene.solver)


def test_edge_domains_tile_the_body_and_average():
    _, mesh, model, _ = block("edge")
    dom = edge_domains(mesh.tets, model.tet_rest_volume_np)
    # Every edge of every tet is one domain: a structured tet mesh has no repeated pair.
    pairs = {tuple(sorted((int(t[a]), int(t[b])))) for t in mesh.tets for a, b in TET_EDGES}
    assert dom.edge_count == len(pairs)
    assert {tuple(e) for e in dom.edges.tolist()} == pairs
    # Reference: each tet gives V_e / 6 to each of its six edges, so the domains tile the
    # body (sum V_k = sum V_e) and each edge's weights w_ke = (V_e / 6) / V_k sum to 1.
    assert dom.volume.sum() == pytest.approx(model.tet_rest_volume_np.sum(), rel=1e-12)
    w_sum = np.bincount(dom.tet_edges.ravel(), weights=dom.weight.ravel())
    assert np.allclose(w_sum, 1.0, rtol=0, atol=1e-12)
    # A constant field averages to itself; spread is the mean over a tet's six edges.
    F = np.broadcast_to(np.diag([1.2, 0.9, 1.0]), (model.tet_count, 3, 3))
    assert np.allclose(dom.average(F), np.diag([1.2, 0.9, 1.0]), atol=1e-12)
    per_edge = np.arange(dom.edge_count, dtype=float)
    assert np.allclose(dom.spread(per_edge), per_edge[dom.tet_edges].sum(axis=1) / 6)
    with pytest.raises(ValueError, match="do not match"):
        edge_domains(mesh.tets, model.tet_rest_volume_np[:-1])
    with pytest.raises(ValueError, match="non-positive"):
        edge_domains(mesh.tets, -model.tet_rest_volume_np)


def test_affine_motion_passes_the_patch_test():
    # Reference: under x = A X + b every F_e = A, so F_k = A on every edge domain, and
    # the edge scheme's forces equal the element scheme's (the same P(A) in every tet):
    # the interior nodes are in equilibrium, the boundary nodes carry P(A) N dA. Both
    # are float32 sums of about ten terms per tet and ~24 tets per node: 240 u of the
    # largest force.
    A = np.array([[1.15, 0.1, -0.05], [0.02, 0.95, 0.1], [0.0, -0.08, 1.05]])
    forces = {}
    for dev in ("edge", "element"):
        _, mesh, model, solver = block(dev)
        state = model.state()
        state.set_positions(model.rest_positions_np @ A.T + [1e-3, -2e-3, 5e-4])
        forces[dev] = solver.compute_forces(state).numpy().astype(np.float64)
    scale = np.abs(forces["element"]).max()
    assert scale > 1e-3  # real forces [N]
    assert np.abs(forces["edge"] - forces["element"]).max() <= 240 * U32 * scale
    X = model.rest_positions_np
    lo, hi = X.min(axis=0), X.max(axis=0)
    interior = np.all((X > lo + 1e-9) & (X < hi - 1e-9), axis=1)
    assert interior.any()
    assert np.abs(forces["edge"][interior]).max() <= 240 * U32 * scale


def test_free_body_has_six_zero_modes_and_the_edge_scheme_is_softer():
    # Reference: a free body has exactly the six rigid-body zero modes; a scheme with
    # fewer strain samples than needed would show more (spurious, hourglass modes). At
    # rest the deviatoric tangent is the convex quadratic form Q of the small-strain
    # deviator, and Jensen's inequality Q(sum_e w_ke H_e) <= sum_e w_ke Q(H_e) summed
    # over the domains gives u^T K_edge u <= u^T K_element u for every u: K_element -
    # K_edge is positive semi-definite (the volume term is the same in both).
    tangents = {}
    for scheme in ("edge", "element"):
        scene, mesh, model, _ = block(scheme)
        static = SolverStatic(model, scene.solver)
        static.ref.fixed[:] = False
        tangents[scheme] = static.tangent(model.rest_positions_np, 0.0).toarray()
    # The rest shape is stress-free only to float32 rounding (Dm^-1 is stored in float32:
    # F = I + O(u32)), so the rotations carry a geometric stiffness of about
    # 2 mu u32 / (K + 4 mu / 3) of the largest eigenvalue, a few 1e-9 here (measured
    # -3.7e-10); 1e-7 of it separates them from the softest elastic mode (2.4e-4).
    for K in tangents.values():
        assert np.abs(K - K.T).max() <= 1e-12 * np.abs(K).max()
        lam = np.linalg.eigvalsh(K)
        zero = np.abs(lam) <= 1e-7 * lam.max()
        assert zero.sum() == 6
        assert lam[~zero].min() > 1e-5 * lam.max()
    lam = np.linalg.eigvalsh(tangents["edge"])   # the smaller largest eigenvalue: stricter
    diff = np.linalg.eigvalsh(tangents["element"] - tangents["edge"])
    assert diff.min() >= -1e-7 * lam.max()
    assert diff.max() > 1e-3 * lam.max()  # and strictly softer somewhere


def test_xpbd_refuses_the_edge_scheme():
    from warpfinger.errors import SceneError
    from warpfinger.fem.solvers.xpbd import SolverXPBD

    with pytest.raises(SceneError, match="deviatoric"):
        load_scene("cantilever", ['solver.kind="xpbd"', 'solver.deviatoric="edge"'])
    scene, mesh, model, _ = block("auto", 'solver.kind="xpbd"')
    assert SolverXPBD(model, scene.solver).forces.deviatoric == "element"
    with pytest.raises(ValueError, match="deviatoric"):
        SolverXPBD(model, type("Config", (), {"deviatoric": "edge"})())
    with pytest.raises(ValueError, match="deviatoric"):
        SolverExplicit(model, type("Config", (), {"deviatoric": "face"})())
