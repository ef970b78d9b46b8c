"""The follower pressure load (kernels/fem.py: pressure_force_kernel) against closed forms.

Discrete load: a cavity face with area vector a = (x1 - x0) x (x2 - x0) / 2, wound out
of the solid, gives -p a / 3 to each of its nodes: the exact consistent load of the
traction -p n over the flat face. Checked here: the total on a flat face is -p A n;
the load follows a rigid rotation; a closed cavity exerts no net force on a free
body; and the nodal forces are the gradient of p V_cavity (virtual work).

Tolerances use u = 2^-24, the float32 unit roundoff, times a count of the roundings
on the path (Higham, Accuracy and Stability of Numerical Algorithms, ch. 3).
"""

import dataclasses

import numpy as np
import pytest
import warp as wp

from warpfinger.geometry.mesh import (TetMesh, boundary_faces, cavity_volumes, face_area_vectors,
                             open_edge_count)
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.scene import load_scene
from warpfinger.fem.solvers.explicit import SolverExplicit

wp.init()
U32 = 2.0**-24  # float32 unit roundoff
P = 10e3  # [Pa], the paper's mid pressure level


@pytest.fixture(scope="module")
def pneunet():
    scene = load_scene("pneunet", ["gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"])
    mesh = build_mesh(scene, max_size=6e-3)
    model = build_model(scene, mesh)
    return scene, mesh, model, SolverExplicit(model, scene.solver)


def pressure_forces(solver, model, positions, p=P):
    """Pressure nodal forces [N] (float64 copy) at ``positions`` [m]."""
    state = model.state()
    state.set_positions(positions)
    control = model.control()
    control.set_pressure(p)
    return solver.compute_forces(state, control, elastic=False).numpy().astype(np.float64)


def with_pressure_faces(mesh, faces):
    """The mesh with ``faces`` as the pressure faces of one cavity."""
    faces = np.ascontiguousarray(faces, dtype=np.int32)
    return dataclasses.replace(mesh, pressure_faces=faces,
                               pressure_face_cavity=np.zeros(len(faces), dtype=np.int32),
                               cavity_count=1)


def test_single_face_gives_a_third_of_minus_p_a_to_each_node():
    # One tet; its face (1, 2, 3) is wound outward (mesh.TET_FACES[0]).
    scene = load_scene("cantilever")
    points = np.array([[0.0, 0.0, 0.0], [2e-3, 0.0, 0.0], [0.0, 3e-3, 0.0], [0.0, 0.0, 4e-3]])
    tets = np.array([[0, 1, 2, 3]], dtype=np.int32)
    face = np.array([[1, 2, 3]], dtype=np.int32)
    mesh = TetMesh(points=points, tets=tets, surface_faces=boundary_faces(tets),
                   pressure_faces=face, pressure_face_cavity=np.zeros(1, np.int32),
                   fixed_nodes=np.zeros(0, np.int32), bottom_nodes=np.zeros(0, np.int32),
                   cavity_count=1)
    model = build_model(scene, mesh)
    f = pressure_forces(SolverExplicit(model), model, points)
    a = face_area_vectors(points, face)[0]
    # Reference: f_i = -p a / 3 on nodes 1, 2, 3 (n points out of the solid, away from node 0).
    assert np.dot(a, points[1] - points[0]) > 0
    expected = np.zeros((4, 3))
    expected[1:] = -P * a / 3.0
    # ~6 roundings per entry (cross product, two scalings, one add).
    assert np.allclose(f, expected, rtol=0, atol=8 * U32 * P * np.linalg.norm(a))


def test_flat_face_receives_total_force_p_times_area():
    # A 10 x 6 x 4 mm box; the pressure acts on the top face z = H (box-selected).
    L, W, H = 10e-3, 6e-3, 4e-3
    scene = load_scene("cantilever", ["geometry.length_mm=10.0", "geometry.width_mm=6.0",
                                      "geometry.height_mm=4.0", "clamp.length_mm=1.0",
                                      "sensors.length_mm=1.0"])
    mesh = build_mesh(scene, max_size=1e-3)
    top = mesh.surface_faces[np.all(np.abs(mesh.points[mesh.surface_faces, 2] - H) < 1e-12,
                                    axis=1)]
    mesh = with_pressure_faces(mesh, top)
    model = build_model(scene, mesh)
    f = pressure_forces(SolverExplicit(model), model, mesh.points)
    # Reference: integral of the traction -p n over the face, n = +z: F = -p L W e_z.
    total = f.sum(axis=0)
    expected = np.array([0.0, 0.0, -P * L * W])
    # Each face force carries <= 8 u relative error; the float64 sum adds none.
    assert np.allclose(total, expected, rtol=0, atol=8 * U32 * P * L * W)
    # Every loaded node is on the face and gets no in-plane force on a flat face.
    loaded = np.flatnonzero(np.linalg.norm(f, axis=1) > 0)
    assert np.all(np.abs(mesh.points[loaded, 2] - H) < 1e-12)
    assert np.max(np.abs(f[:, :2])) <= 8 * U32 * np.max(np.abs(f[:, 2]))


def test_pressure_follows_a_rigid_rotation(pneunet):
    scene, mesh, model, solver = pneunet
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    R = q * np.sign(np.linalg.det(q))  # a proper rotation
    X = model.rest_positions_np
    x = X @ R.T + np.array([0.01, -0.02, 0.03])
    f0 = pressure_forces(solver, model, X)
    f1 = pressure_forces(solver, model, x)
    # Reference (follower load): f(R X + c) = R f(X). Rounding the rotated coordinates
    # (|x| <= x_max) moves edge vectors by <= 2 u x_max, a relative change of
    # 2 u x_max / l_min in each of the two edges of a cross product.
    edges = face_area_vectors(X, mesh.pressure_faces)
    l_min = np.sqrt(2.0 * np.linalg.norm(edges, axis=1).min())
    x_max = np.abs(x).max()
    rel = 2 * (2 * U32 * x_max / l_min) + 8 * U32
    scale = np.linalg.norm(f0, axis=1).max()
    assert np.max(np.abs(f1 - f0 @ R.T)) <= 6 * rel * scale  # <= 6 faces per node
    # ... and it is not a dead load: without rotating the forces the test fails.
    assert np.max(np.abs(f1 - f0)) > 0.1 * scale


def test_closed_cavity_exerts_no_net_force(pneunet):
    scene, mesh, model, solver = pneunet
    assert mesh.cavity_count == 1 and open_edge_count(mesh.pressure_faces) == 0
    rng = np.random.default_rng(2)
    X = model.rest_positions_np
    for x in (X, X + 0.2e-3 * rng.standard_normal(X.shape)):  # rest, and 0.2 mm jiggled
        f = pressure_forces(solver, model, x)
        a = face_area_vectors(x, mesh.pressure_faces)
        # Reference: sum_f -p a_f = -p * (closed surface integral of n dA) = 0.
        # Bound: every face force is off by <= 8 u |p a_f|, and each of the 3 nodal
        # accumulations of it by <= 6 u of a nodal sum (<= ~6 faces).
        bound = (8 + 3 * 6) * U32 * P * np.linalg.norm(a, axis=1).sum()
        assert np.linalg.norm(f.sum(axis=0)) <= bound
        assert np.linalg.norm(f.sum(axis=0)) < 1e-6 * P * np.linalg.norm(a, axis=1).sum()


def cavity_volume(mesh, x):
    return cavity_volumes(x, mesh.pressure_faces, mesh.pressure_face_cavity,
                          mesh.cavity_count)[0]


def test_pressure_work_equals_p_dv(pneunet):
    scene, mesh, model, solver = pneunet
    X = model.rest_positions_np
    rng = np.random.default_rng(3)
    # A smooth displacement field (affine plus a bending-like term) of unit size [m].
    A = rng.standard_normal((3, 3))
    c = X.mean(axis=0)
    shape = (X - c) @ A.T + 30.0 * np.outer((X[:, 0] - c[0]) ** 2, rng.standard_normal(3))
    errors = []
    epsilons = np.array([4e-3, 2e-3, 1e-3])
    for eps in epsilons:
        du = eps * shape
        dV = cavity_volume(mesh, X + du) - cavity_volume(mesh, X)
        f = [pressure_forces(solver, model, X + s * du) for s in (0.0, 0.5, 1.0)]
        # Virtual work, f = p dV/dx: f(x) . du = p dV + O(du^2), first order.
        errors.append(abs(np.sum(f[0] * du) - P * dV) / abs(P * dV))
        # V = -(1/6) sum x0 . (x1 x x2) is a cubic in the positions, so Simpson's rule
        # along the straight path is exact: (f0 + 4 f_1/2 + f1)/6 . du = p dV.
        simpson = np.sum((f[0] + 4.0 * f[1] + f[2]) / 6.0 * du)
        # float32: each nodal force is off by <= (8 + 6) u of the sum of its |face terms|.
        bound = 14 * U32 * sum(np.sum(np.abs(fi * du)) for fi in f)
        assert abs(simpson - P * dV) <= bound
    # Relative error of the one-point rule is O(eps): slope 1 in log-log.
    slope = np.polyfit(np.log(epsilons), np.log(errors), 1)[0]
    assert slope == pytest.approx(1.0, abs=0.1)
