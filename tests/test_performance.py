"""The fast paths against the plain ones: the NumPy step and the Warp kernels give the same
forces, a batched model the same trajectories as its instances run alone, and
``simulate(jobs=2)`` the same case files as ``jobs=1`` (coarse meshes, short runs).

Float32 tolerance (Higham, Accuracy and Stability of Numerical Algorithms, ch. 3; u = 2^-24):
an element's force is a product chain of about k = 30 roundings from its edges (F or the
Gram matrix: 5 per entry, I1b and J: about 10, W' and the stress: about 10, the force
columns: 5), each relative to the size of its operands, and a node adds up the
contributions of its n_a elements and faces. The operands of the volumetric part are of
size K |F|^2 (a small error in F costs K dF of stress), so an element's error is at most
about k u V0 |Dm^-1| (|P_e| + K |F|^2) and the node's

    |f_warp - f_exact|_a <= u (k sum_e s_e + n_a sum_e |f_e|),

s_e = V0 |Dm^-1|_F (|P_e|_F + K |F_e|_F^2) over the tets at a, plus the faces' share
(k_f = 6 roundings of p |a|). The NumPy step in float64 stands for f_exact (its own error is
2^-53 / 2^-24 = 6e-9 of this).
"""

import numpy as np
import pytest
import warp as wp

from warpfinger.fem import reference_numpy as rn
from warpfinger.fem.batch import batch_meshes, build_batch, run_pressure_steps
from warpfinger.run.cases import plan_cases
from warpfinger.kernels import fem
from warpfinger.geometry.mesher import build_mesh
from warpfinger.fem.model import build_model
from warpfinger.run.runs import load_run
from warpfinger.scene import load_scene
from warpfinger.run.simulate import simulate
from warpfinger.fem.solvers.explicit import _VOLUMETRIC, SolverExplicit

wp.init()
U32 = 2.0**-24
COARSE = ["mesh.max_size_mm=6", "mesh.min_layers=1"]   # 5,892 tets


@pytest.fixture(scope="module")
def finger():
    scene = load_scene("pneunet", COARSE)
    mesh = build_mesh(scene)
    return scene, mesh, build_model(scene, mesh)


def deformed_state(model, scale=2.0e-4, seed=0):
    """A state at rest positions plus a random displacement of ``scale`` [m] per node."""
    rng = np.random.default_rng(seed)
    state = model.state()
    state.set_positions(model.rest_positions_np + rng.normal(scale=scale,
                                                             size=(model.node_count, 3)))
    return state


def force_tolerance(model, ref, x, pressure):
    """Per-node float32 bound u (k sum_e s_e + n_a sum_e |f_e|) of the module docstring [N]."""
    k, k_face = 30.0, 6.0
    xt = x[ref.tets]
    Ds = np.swapaxes(xt[:, 1:] - xt[:, :1], 1, 2)
    F = Ds @ ref.dm_inv
    P = rn.yeoh_dev_pk1(F, ref.c10, ref.c20, ref.c30)
    norm = np.linalg.norm
    f_e = ref.rest_volume * norm(ref.dm_inv, axis=(1, 2)) * (
        norm(P, axis=(1, 2)) + ref.bulk * norm(F, axis=(1, 2)) ** 2)
    n = model.node_count
    s = np.bincount(ref.tets.ravel(), weights=np.repeat(f_e, 4), minlength=n)
    count = np.bincount(ref.tets.ravel(), minlength=n).astype(float)
    xf = x[ref.faces]
    area = norm(np.cross(xf[:, 1] - xf[:, 0], xf[:, 2] - xf[:, 0]), axis=1) / 2.0
    face = np.bincount(ref.faces.ravel(), weights=np.repeat(pressure * area / 3.0, 3),
                       minlength=n)
    count += np.bincount(ref.faces.ravel(), minlength=n)
    return U32 * (k * s + k_face * face + count * (s + face))


@pytest.mark.parametrize("deviatoric", ["edge", "element"])
@pytest.mark.parametrize("volumetric", ["nodal", "element"])
def test_numpy_step_and_warp_kernels_give_the_same_forces(finger, volumetric, deviatoric):
    # Same discrete forces (kernels/fem.py docstrings): f = -dE/dx + pressure, evaluated in
    # float64 by whole-array NumPy and in float32 by the Warp kernels, old and new.
    _, _, model = finger
    config = type("Config", (), {"volumetric": volumetric, "deviatoric": deviatoric})()
    solver = SolverExplicit(model, config)
    pressure = 20.0e3
    state = deformed_state(model)
    control = model.control()
    control.set_pressure(pressure)
    f_warp = solver.compute_forces(state, control).numpy().astype(np.float64)
    ref = rn.ReferenceModel.from_model(model, volumetric, deviatoric)
    x = state.positions()
    f_ref = rn.forces(ref, x, pressure)
    tol = force_tolerance(model, ref, x, pressure)
    err = np.linalg.norm(f_warp - f_ref, axis=1)
    assert np.all(err <= tol), (err / tol).max()
    assert np.abs(f_ref).max() > 1e3 * tol.max()   # the forces are far above the bound

    # The element pass of before (F and yeoh_dev_pk1, element deviatoric) against the
    # NumPy element scheme.
    f_old = wp.zeros(model.node_count, dtype=wp.vec3)
    if volumetric == "nodal":
        state.node_volume.zero_()
        wp.launch(fem.tet_volume_scatter_kernel, dim=model.tet_count,
                  inputs=[state.particle_q, state.particle_q_lo, model.tet_indices],
                  outputs=[state.node_volume])
    wp.launch(fem.tet_force_kernel, dim=model.tet_count,
              inputs=[state.particle_q, state.particle_q_lo, model.tet_indices,
                      model.tet_dm_inv, model.tet_rest_volume, state.node_volume,
                      model.node_rest_volume, model.c10, model.c20, model.c30, model.bulk,
                      _VOLUMETRIC[volumetric]], outputs=[f_old])
    f_elastic = rn.elastic_forces(rn.ReferenceModel.from_model(model, volumetric, "element"), x)
    err_old = np.linalg.norm(f_old.numpy().astype(np.float64) - f_elastic, axis=1)
    assert np.all(err_old <= tol)


def test_numpy_step_follows_the_warp_step(finger):
    # Symplectic Euler (integrate_kernel): v+ = (v + dt (f/m + g)) / (1 + alpha dt),
    # x+ = x + dt v+, clamped components held. One step from a deformed state; the
    # position change dt^2 f / m carries the force bound above, times dt^2 / m.
    _, _, model = finger
    solver = SolverExplicit(model, None)
    a, b, control = deformed_state(model, seed=1), model.state(), model.control()
    control.set_pressure(10.0e3)
    dt = solver.stable_dt(a)
    x0 = a.positions()
    ref = rn.ReferenceModel.from_model(model)
    x_ref, v_ref = rn.step(ref, x0, np.zeros_like(x0), model.rest_positions_np, 10.0e3, dt,
                           damping=50.0)
    solver.step(a, b, control, dt, damping=50.0)
    tol_f = force_tolerance(model, ref, x0, 10.0e3)
    dv_tol = dt * tol_f * ref.inv_mass + 4 * U32 * np.linalg.norm(v_ref, axis=1)
    err_v = np.linalg.norm(b.velocities() - v_ref, axis=1)
    assert np.all(err_v <= dv_tol)
    err_x = np.linalg.norm(b.positions() - x_ref, axis=1)
    assert np.all(err_x <= dt * dv_tol + 4 * U32 * dt * np.linalg.norm(v_ref, axis=1))
    assert np.abs(b.positions() - x0).max() > 1e3 * err_x.max()   # the step moved


def test_batched_fingers_follow_their_single_runs_bit_for_bit():
    # Two designs (6 and 5 mm meshes) and three pressures in one model: each instance's
    # nodes get the same operations in the same order as in a model of its own, so at one
    # time step its trajectory is the single run's exactly.
    scene = load_scene("pneunet", COARSE)
    meshes = [build_mesh(scene), build_mesh(scene, max_size=5e-3), build_mesh(scene)]
    levels = [4e3, 10e3, 19e3]
    model, solver, layout = build_batch(scene, meshes)
    dt = 0.3 * solver.stable_dt(model.state())
    assert np.isclose(dt, min(0.3 * build_batch(scene, [m])[1].stable_dt(
        build_batch(scene, [m])[0].state()) for m in meshes))   # the smallest of the three

    def ramp(values):
        return lambda t: values * min(1.0, t / 5e-4)

    x_batch = run_pressure_steps(model, solver, ramp(layout.cavity_pressure(levels)), dt,
                                 120, record_every=40)
    for k, (mesh, level) in enumerate(zip(meshes, levels)):
        m1, s1, l1 = build_batch(scene, [mesh])
        x1 = run_pressure_steps(m1, s1, ramp(l1.cavity_pressure([level])), dt, 120,
                                record_every=40)
        np.testing.assert_array_equal(x_batch[:, layout.nodes(k)], x1)
        assert np.abs(x1[-1] - mesh.points).max() > 1e-4   # the pressure moved it


def test_batch_layout_offsets_every_index():
    scene = load_scene("pneunet", COARSE)
    a, b = build_mesh(scene), build_mesh(scene, max_size=5e-3)
    mesh, layout = batch_meshes([a, b])
    n = a.node_count
    assert mesh.node_count == n + b.node_count and mesh.tet_count == a.tet_count + b.tet_count
    np.testing.assert_array_equal(mesh.tets[a.tet_count:], b.tets + n)
    np.testing.assert_array_equal(mesh.pressure_face_cavity[len(a.pressure_faces):],
                                  b.pressure_face_cavity + a.cavity_count)
    np.testing.assert_array_equal(mesh.fixed_nodes, np.concatenate([a.fixed_nodes,
                                                                    b.fixed_nodes + n]))
    p = layout.cavity_pressure([1.0, 2.0])
    assert p.tolist() == [1.0] * a.cavity_count + [2.0] * b.cavity_count


@pytest.mark.slow
def test_jobs_two_gives_the_case_files_of_jobs_one(tmp_path):
    # Dask workers (a LocalCluster of two, or a running cluster) get the settled state's very bits and run the same code on the same data.
    scene = load_scene("cantilever", ["mesh.max_size_mm=5", "mesh.min_layers=1"])
    cases = plan_cases(scene, levels=[1e-5, 2e-5])
    for jobs in (1, 2):
        simulate(scene, cases, tmp_path / f"j{jobs}", duration=0.03, quasi_static=False,
                 stream=None, jobs=jobs)
    # The same cases on a running cluster, by its address (simulate --scheduler).
    from distributed import LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=40) as cluster:
        simulate(scene, cases, tmp_path / "remote", duration=0.03, quasi_static=False,
                 stream=None, scheduler=cluster.scheduler_address)
    one, two = load_run(tmp_path / "j1"), load_run(tmp_path / "j2")
    remote = load_run(tmp_path / "remote")
    assert [c.name for c in one] == [c.name for c in two] == ["tip10uN", "tip20uN"]
    for c1, c2 in [*zip(one, two), *zip(one, remote)]:
        assert set(c1.arrays) == set(c2.arrays)
        for key in c1.arrays:
            np.testing.assert_array_equal(c1[key], c2[key], err_msg=key)
        assert np.abs(c1["tip_m"][-1] - c1["settled_tip_m"]).max() > 0.0
