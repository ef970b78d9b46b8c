"""ParaView export: the .pvd/.vtu series reads back with meshio and holds exact fields."""

import numpy as np
import pytest

from export_fixtures import make_run, pressure_schedule, stretch_gradient

meshio = pytest.importorskip("meshio")

from warpfinger.export.frames import ExportError, case_frames, case_info  # noqa: E402
from warpfinger.export.vtk import ExporterVTK, export_case_vtk, read_pvd  # noqa: E402
from warpfinger.run.runs import load_run  # noqa: E402

F32 = np.finfo(np.float32).eps


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return load_run(make_run(tmp_path_factory.mktemp("run")))


@pytest.fixture(scope="module")
def series(run, tmp_path_factory):
    out = tmp_path_factory.mktemp("vtk")
    return {c.name: (c, read_pvd(export_case_vtk(c, out))) for c in run}


def _h_min(case) -> float:
    """Shortest tet edge at rest [m]."""
    X = case["rest_points_m"][case["tets"]]
    edges = [np.linalg.norm(X[:, i] - X[:, j], axis=1) for i in range(4) for j in range(i)]
    return float(np.min(edges))


def test_series_lists_every_frame_in_time_order(series):
    case, entries = series["p19kPa"]
    assert [t for t, _ in entries] == pytest.approx(list(case.time))
    assert all(p.is_file() for _, p in entries)


def test_displacement_equals_the_npz(series):
    case, entries = series["p19kPa"]
    for f in (0, 4, len(entries) - 1):
        mesh = meshio.read(entries[f][1])
        np.testing.assert_array_equal(mesh.points, case["rest_points_m"])
        np.testing.assert_array_equal(mesh.cells_dict["tetra"], case["tets"])
        u = case["node_points_m"][f].astype(np.float64) - case["rest_points_m"]
        np.testing.assert_array_equal(mesh.point_data["displacement_m"], u)
        u0 = case["node_points_m"][f].astype(np.float64) - case["node_points_m"][0]
        np.testing.assert_array_equal(mesh.point_data["displacement_settled_m"], u0)


def test_von_mises_is_zero_at_rest(series):
    case, entries = series["p19kPa"]
    mesh = meshio.read(entries[0][1])
    vm = mesh.cell_data["von_mises_pa"][0]
    c10 = case_info(case).material[0]
    # Frame 0 is the rest shape stored in float32: |dF| <= 2 eps32 |x|max / h_min, and
    # sigma_vM <= 3 mu |dF| with mu = 2 C10 (small-strain limit).
    dF = 2.0 * F32 * np.abs(case["rest_points_m"]).max() / _h_min(case)
    assert vm.max() <= 3.0 * (2.0 * c10) * dF
    np.testing.assert_allclose(mesh.cell_data["principal_stretch"][0], 1.0, atol=dF)
    np.testing.assert_allclose(mesh.cell_data["J"][0], 1.0, atol=3 * dF)


def test_von_mises_of_a_homogeneous_stretch_is_the_closed_form(series):
    # F = diag(lam, lt, lt): sigma = 2 W1 J^(-5/3) dev(B) + K (J - 1) I, so
    # sigma_vM = |sigma_11 - sigma_22| = 2 W1 J^(-5/3) |lam^2 - lt^2|,
    # W1 = C10 + 2 C20 a + 3 C30 a^2, a = J^(-2/3) (lam^2 + 2 lt^2) - 3.
    case, entries = series["p04kPa"]
    c10, c20, c30, _ = case_info(case).material
    shape = pressure_schedule(len(entries), 1.0)
    for f in (2, 4):
        lam, lt = np.diag(stretch_gradient(shape[f]))[:2]
        J = lam * lt * lt
        a = J ** (-2.0 / 3.0) * (lam**2 + 2 * lt**2) - 3.0
        W1 = c10 + 2 * c20 * a + 3 * c30 * a**2
        expected = 2.0 * W1 * J ** (-5.0 / 3.0) * abs(lam**2 - lt**2)
        mesh = meshio.read(entries[f][1])
        vm = mesh.cell_data["von_mises_pa"][0]
        # float32 positions: |dF| <= 2 eps32 |x|max / h_min, and sigma_vM moves <= 3 mu |dF|
        dF = 2.0 * F32 * lam * np.abs(case["rest_points_m"]).max() / _h_min(case)
        tol = 3.0 * (2.0 * c10) * dF
        assert np.abs(vm - expected).max() <= tol
        assert expected > 100 * tol
        stretch = mesh.cell_data["principal_stretch"][0]
        np.testing.assert_allclose(stretch, np.tile([lam, lt, lt], (len(stretch), 1)), atol=dF)
        np.testing.assert_allclose(mesh.cell_data["max_principal_stretch"][0], lam, atol=dF)


def test_interrupted_export_keeps_a_valid_series_up_to_the_last_frame(run, tmp_path):
    case = run[0]
    with pytest.raises(KeyboardInterrupt):
        with ExporterVTK(tmp_path) as vtk:
            vtk.begin(case_info(case))
            for i, frame in enumerate(case_frames(case, volume=True)):
                if i == 3:
                    raise KeyboardInterrupt
                vtk.add_frame(frame)
    entries = read_pvd(tmp_path / f"{case.name}.pvd")
    assert len(entries) == 3
    for _, path in entries:
        assert meshio.read(path).point_data["displacement_m"].shape == case["rest_points_m"].shape
    names = sorted(p.name for p in (tmp_path / case.name).iterdir())
    assert names == [f"{case.name}_{i:05d}.vtu" for i in range(3)]  # no temporary files


def test_re_export_drops_stale_frames(run, tmp_path):
    case = run[0]
    export_case_vtk(case, tmp_path)
    export_case_vtk(case, tmp_path, frame_stride=5)
    entries = read_pvd(tmp_path / f"{case.name}.pvd")
    assert len(entries) == len(range(0, len(case.time), 5))
    assert len(list((tmp_path / case.name).iterdir())) == len(entries)


def test_a_case_without_volume_data_gives_one_message(run, tmp_path):
    from dataclasses import replace

    info = replace(case_info(run[0]), tets=None)
    with pytest.raises(ExportError, match="--vtk needs tets, which the case file lacks"):
        ExporterVTK(tmp_path).begin(info)
