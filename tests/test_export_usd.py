"""USD export of saved runs: the stage passes USD's own validators and holds the npz data."""

from pathlib import Path

import numpy as np
import pytest

from export_fixtures import make_run

pxr = pytest.importorskip("pxr")
from pxr import Gf, Sdf, Usd, UsdGeom, UsdValidation  # noqa: E402

from warpfinger.export.frames import (ExportError, case_frames, case_info,  # noqa: E402
                                      colour_map, sample_line)
from warpfinger.export.usd import ExporterUSD, export_case_usd  # noqa: E402
from warpfinger.run.runs import load_run  # noqa: E402


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return load_run(make_run(tmp_path_factory.mktemp("run")))


@pytest.fixture(scope="module", params=["usdc", "usda"])
def exported(request, run, tmp_path_factory):
    """(case, stage path) of p19kPa in each encoding."""
    case = next(c for c in run if c.name == "p19kPa")
    out = tmp_path_factory.mktemp(f"usd_{request.param}")
    return case, export_case_usd(case, out, usd_format=request.param)


def validation_errors(stage):
    """Errors of every registered UsdValidation validator over all time codes (usdchecker's)."""
    registry = UsdValidation.ValidationRegistry()
    context = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators())
    interval = Gf.Interval(stage.GetStartTimeCode(), stage.GetEndTimeCode())
    found = list(context.Validate(stage, UsdValidation.ValidationTimeRange(interval)))
    return [e for e in found if e.GetType() == UsdValidation.ValidationErrorType.Error]


def test_stage_passes_the_usd_validators(exported):
    _, path = exported
    stage = Usd.Stage.Open(str(path))
    assert stage is not None
    assert [e.GetMessage() for e in validation_errors(stage)] == []


def test_the_validators_do_catch_a_broken_stage(tmp_path):
    # Negative control: without upAxis / metersPerUnit the geom metadata validator fails,
    # so the empty list above means the validators ran.
    stage = Usd.Stage.CreateNew(str(tmp_path / "bare.usda"))
    UsdGeom.Mesh.Define(stage, "/M")
    stage.SetDefaultPrim(stage.GetPrimAtPath("/M"))
    assert validation_errors(stage)


def test_stage_metadata(exported):
    case, path = exported
    stage = Usd.Stage.Open(str(path))
    frames = len(case.time)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.z
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 100.0 == stage.GetFramesPerSecond()
    assert stage.GetStartTimeCode() == 0.0
    assert stage.GetEndTimeCode() == frames - 1
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Finger")
    magic = path.read_bytes()[:9]
    assert magic == (b"PXR-USDC\x00"[:9] if path.suffix == ".usdc" else b"#usda 1.0")
    assert stage.GetRootLayer().customLayerData["warpfinger:case"] == "p19kPa"


def test_topology_written_once_and_points_per_frame(exported):
    case, path = exported
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface"))
    faces = case["surface_faces"]
    counts = np.array(mesh.GetFaceVertexCountsAttr().Get())
    assert counts.shape == (len(faces),) and np.all(counts == 3)
    np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()), faces.ravel())
    assert mesh.GetFaceVertexIndicesAttr().GetNumTimeSamples() == 0
    assert mesh.GetPointsAttr().GetTimeSamples() == list(map(float, range(len(case.time))))
    for frame in (0, 4, len(case.time) - 1):
        pts = np.array(mesh.GetPointsAttr().Get(Usd.TimeCode(frame)))
        # float32 in the npz, float32 in USD: exactly equal
        np.testing.assert_array_equal(pts, case["surface_points_m"][frame])
        extent = np.array(mesh.GetExtentAttr().Get(Usd.TimeCode(frame)))
        np.testing.assert_array_equal(extent, [pts.min(axis=0), pts.max(axis=0)])


def test_displacement_primvar_and_colours(exported):
    case, path = exported
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface"))
    api = UsdGeom.PrimvarsAPI(mesh)
    disp = api.GetPrimvar("displacement")
    assert disp.GetInterpolation() == UsdGeom.Tokens.vertex
    f = 4
    x = case["surface_points_m"].astype(np.float64)
    expected = np.linalg.norm(x[f] - x[0], axis=1)
    np.testing.assert_allclose(np.array(disp.Get(Usd.TimeCode(f))), expected, rtol=1e-6,
                               atol=1e-9)
    colours = np.array(mesh.GetDisplayColorPrimvar().Get(Usd.TimeCode(f)))
    info = case_info(case)
    # the colour scale is the case's peak displacement: viridis from 0 to it
    assert info.colour_scale() == pytest.approx(np.linalg.norm(x - x[0], axis=2).max())
    np.testing.assert_allclose(colours, colour_map(expected, info.colour_scale()), atol=1e-6)


def test_cavity_subset_is_the_cavity_faces(exported):
    case, path = exported
    stage = Usd.Stage.Open(str(path))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface"))
    subsets = {s.GetPrim().GetName(): s for s in UsdGeom.Subset.GetGeomSubsets(mesh)}
    cavity = case["surface_face_cavity"]
    assert set(subsets) == {"outer", "cavity_0"}
    np.testing.assert_array_equal(np.array(subsets["cavity_0"].GetIndicesAttr().Get()),
                                  np.flatnonzero(cavity == 0))
    np.testing.assert_array_equal(np.array(subsets["outer"].GetIndicesAttr().Get()),
                                  np.flatnonzero(cavity < 0))
    assert (cavity == 0).sum() > 0
    valid, reason = UsdGeom.Subset.ValidateFamily(mesh, UsdGeom.Tokens.face, "cavity")
    assert valid, reason


def test_sensors_tip_path_and_pressure(exported):
    case, path = exported
    info = case_info(case)
    stage = Usd.Stage.Open(str(path))
    f = 6
    sites = np.array(UsdGeom.Points(stage.GetPrimAtPath("/Finger/Sensors"))
                     .GetPointsAttr().Get(Usd.TimeCode(f)))
    expected = sample_line(case["bottom_line_s_m"], case["bottom_line_m"][f], info.site_x)
    assert sites.shape == (len(info.site_x), 3) == (20, 3)  # sites 1-20: up to paper point 5
    ids = UsdGeom.Points(stage.GetPrimAtPath("/Finger/Sensors")).GetIdsAttr().Get()
    assert list(ids) == list(range(1, 21))
    np.testing.assert_allclose(sites, expected, atol=1e-7)  # float32 of metres
    paper = np.array(UsdGeom.Points(stage.GetPrimAtPath("/Finger/PaperPoints"))
                     .GetPointsAttr().Get(Usd.TimeCode(f)))
    np.testing.assert_allclose(paper, case["paper_points_m"][f], atol=1e-7)
    curve = UsdGeom.BasisCurves(stage.GetPrimAtPath("/Finger/TipPath"))
    assert curve.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    assert list(curve.GetCurveVertexCountsAttr().Get()) == [len(case.time)]
    np.testing.assert_allclose(np.array(curve.GetPointsAttr().Get()), case["tip_m"], atol=1e-7)
    root = stage.GetPrimAtPath("/Finger")
    pressure = root.GetAttribute("warpfinger:chamberPressure")
    assert pressure.IsCustom() and pressure.GetNumTimeSamples() == len(case.time)
    for f in range(len(case.time)):
        assert list(pressure.Get(Usd.TimeCode(f))) == list(case["pressure_pa"][f])


def test_frame_stride_thins_and_sets_the_rate(run, tmp_path):
    case = next(c for c in run if c.name == "p19kPa")
    path = export_case_usd(case, tmp_path, frame_stride=3)
    stage = Usd.Stage.Open(str(path))
    assert stage.GetTimeCodesPerSecond() == pytest.approx(100.0 / 3)
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface")).GetPointsAttr()
    kept = list(range(0, len(case.time), 3))
    assert points.GetTimeSamples() == list(map(float, range(len(kept))))
    np.testing.assert_array_equal(np.array(points.Get(Usd.TimeCode(2))),
                                  case["surface_points_m"][kept[2]])
    assert stage.GetEndTimeCode() == len(kept) - 1


def _listing(folder: Path):
    return sorted(p.name for p in folder.iterdir())


def test_interrupted_export_leaves_no_file(run, tmp_path):
    case = next(c for c in run if c.name == "p19kPa")
    with pytest.raises(KeyboardInterrupt):
        with ExporterUSD(tmp_path) as usd:
            usd.begin(case_info(case))
            for i, frame in enumerate(case_frames(case)):
                if i == 5:
                    raise KeyboardInterrupt
                usd.add_frame(frame)
    assert _listing(tmp_path) == []


def test_interrupted_write_keeps_the_old_file(run, tmp_path, monkeypatch):
    import warpfinger.run.atomic as atomic

    case = next(c for c in run if c.name == "p19kPa")
    old = export_case_usd(case, tmp_path)
    before = old.read_bytes()

    def interrupted(tmp, path):
        raise KeyboardInterrupt

    monkeypatch.setattr(atomic, "publish_file", interrupted)
    with pytest.raises(KeyboardInterrupt):
        export_case_usd(case, tmp_path)
    assert _listing(tmp_path) == ["p19kPa.usdc"]  # no temporary file left beside it
    assert old.read_bytes() == before


def test_bad_arguments_give_one_message(tmp_path):
    with pytest.raises(ExportError, match="--usd-format 'usdz': must be one of usdc, usda"):
        ExporterUSD(tmp_path, usd_format="usdz")
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="exists and is not a directory"):
        ExporterUSD(tmp_path / "file")
    with pytest.raises(ExportError, match="--frame-stride 0: must be a whole number >= 1"):
        ExporterUSD(tmp_path, frame_stride=0)


def test_streaming_with_the_fields_simulate_has(run, tmp_path):
    # What `simulate` can give while running: no colour scale, settled shape = frame 0,
    # no paper points; frames handed over one at a time from its own arrays.
    from warpfinger.export.frames import CaseInfo, Frame

    case = next(c for c in run if c.name == "p19kPa")
    info = CaseInfo(name="p19kPa", frame_rate=100.0, surface_faces=case["surface_faces"],
                    surface_face_cavity=case["surface_face_cavity"],
                    surface_rest=case["surface_rest_m"], bottom_line_s=case["bottom_line_s_m"],
                    settled_bottom_line=case["settled_bottom_line_m"],
                    settled_tip=case["settled_tip_m"], site_x=np.array([0.03, 0.06]))
    usd = ExporterUSD(tmp_path)
    usd.begin(info)
    for f, t in enumerate(case.time):
        usd.add_frame(Frame(time=t, pressure=case["pressure_pa"][f],
                            surface_points=case["surface_points_m"][f], tip=case["tip_m"][f],
                            bottom_line=case["bottom_line_m"][f]))
    path = usd.end()
    stage = Usd.Stage.Open(str(path))
    assert validation_errors(stage) == []
    points = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface")).GetPointsAttr()
    np.testing.assert_array_equal(np.array(points.Get(Usd.TimeCode(7))),
                                  case["surface_points_m"][7])
    ids = UsdGeom.Points(stage.GetPrimAtPath("/Finger/Sensors")).GetIdsAttr().Get()
    assert list(ids) == [1, 2]


def test_camera_frustum_holds_the_settled_finger_and_its_tip_path(exported):
    case, path = exported
    stage = Usd.Stage.Open(str(path))
    from pxr import UsdUtils

    # usdview opens on the camera named UsdUtils.GetPrimaryCameraName(); Omniverse on the
    # layer's cameraSettings:boundCamera.
    cam_path = f"/Finger/{UsdUtils.GetPrimaryCameraName()}"
    prim = stage.GetPrimAtPath(cam_path)
    assert prim.IsA(UsdGeom.Camera)
    assert stage.GetRootLayer().customLayerData["cameraSettings"]["boundCamera"] == cam_path
    frustum = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode.Default()).frustum
    view, proj = frustum.ComputeViewMatrix(), frustum.ComputeProjectionMatrix()

    def ndc(points):
        # Row vectors: clip = [p 1] V P; inside the frustum when |x|, |y|, |z| <= w, w > 0
        # (GfFrustum's OpenGL convention, near at z = -w, far at z = +w).
        out = []
        for p in np.asarray(points, np.float64):
            clip = Gf.Vec4d(*p, 1.0) * view * proj
            assert clip[3] > 0
            out.append([clip[0] / clip[3], clip[1] / clip[3], clip[2] / clip[3]])
        return np.array(out)

    settled = np.asarray(case["surface_points_m"][0], np.float64)
    lo, hi = settled.min(axis=0), settled.max(axis=0)
    corners = [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    inside = ndc(corners)
    assert np.abs(inside).max() <= 1.0
    assert np.abs(inside[:, :2]).max() >= 0.3        # framed, not a speck
    assert np.abs(ndc(case["tip_m"])).max() <= 1.0   # the tip path too
