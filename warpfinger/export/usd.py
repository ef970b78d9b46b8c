"""USD animation of a case: one ``<case>.usdc`` (or ``.usda``) for usdview, Omniverse, Blender.

Layout of each stage (default prim ``/Finger``, Z up, metres, one time code per output
frame, so ``timeCodesPerSecond`` is the output frame rate):

    /Finger                  Xform, kind component; custom time-sampled attributes
                             ``warpfinger:chamberPressure`` [Pa] and
                             ``warpfinger:cavityVolume`` [m^3], one entry per cavity,
                             and ``warpfinger:tipDisplacement`` [m]
    /Finger/Surface          Mesh: topology once, ``points`` and ``extent`` per time code,
                             ``primvars:displacement`` [m] (from the settled state) and
                             ``primvars:displayColor`` (viridis over it) per vertex;
                             GeomSubsets ``outer`` and ``cavity_<id>`` (family ``cavity``,
                             a partition of the faces)
    /Finger/Sensors          Points: the sensor candidate sites, following the body
    /Finger/PaperPoints      Points: the paper's points 1-6
    /Finger/Tip              Points: the tip marker
    /Finger/TipPath          BasisCurves (linear): the whole tip trajectory
    /Finger/main_cam         Camera framing the settled finger and all it moved through:
                             usdview opens on a camera of this name (USD's primary camera
                             name), Omniverse on the layer's ``cameraSettings:boundCamera``

The stage is built in memory and written at :meth:`ExporterUSD.end` to a temporary
sibling that is renamed onto the final name, so a file on disk is always complete. Until
then the samples are held in memory: 28 bytes per surface vertex and frame (points,
displacement, colour), 0.16 MB a frame on the default mesh (5,690 surface vertices), so
about 50 MB for the 3 s random schedule at 100 Hz; ``frame_stride`` divides that. (A single
self-contained file is what usdview, Omniverse and Blender all read; value clips would
bound memory but Blender does not read them.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warpfinger.export.camera import CaseFrame, frame_eye
from warpfinger.export.frames import (CaseInfo, ExporterBase, ExportError, Frame, StrideFilter,
                                      SurfaceTrack, colour_map, sample_line)

USD_FORMATS = ("usdc", "usda")
SENSOR_WIDTH_M = 2.0e-3
"""Displayed diameter of sensor sites, paper points and the tip marker [m]."""
PATH_WIDTH_M = 1.0e-3
"""Displayed width of the tip path [m]."""
CAMERA_NAME = "main_cam"
"""The camera prim's name: ``UsdUtils.GetPrimaryCameraName()``, the one usdview opens on."""
CAMERA_FOCAL = 50.0
CAMERA_APERTURE = (36.0, 24.0)
"""Focal length and (horizontal, vertical) aperture, in tenths of a stage unit: only their
ratios count, a 27 x 40 deg field (a 50 mm lens on 35 mm film)."""


class ExporterUSD(ExporterBase):
    """Writes one USD stage per case into a directory, frame by frame.

    Example::

        with ExporterUSD("out/usd", usd_format="usdc", frame_stride=2) as usd:
            usd.begin(info)
            for frame in frames:
                usd.add_frame(frame)
            usd.end()           # -> out/usd/<case>.usdc

    Args:
        out_dir: Directory for the ``<case>.<usd_format>`` files (created if missing).
        usd_format: ``usdc`` (binary crate) or ``usda`` (text).
        frame_stride: Keep every n-th frame passed to :meth:`add_frame` (n >= 1).

    Raises:
        ExportError: For an unknown format, a bad stride, or ``out_dir`` being a file.
    """

    def __init__(self, out_dir, *, usd_format: str = "usdc", frame_stride: int = 1):
        if usd_format not in USD_FORMATS:
            raise ExportError(f"--usd-format {usd_format!r}: must be one of "
                              f"{', '.join(USD_FORMATS)}")
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ExportError(f"--usd {self.out_dir}: exists and is not a directory")
        self.usd_format = usd_format
        self._stride = StrideFilter(frame_stride)
        self._case = None
        self.written: list[Path] = []

    # --- protocol ------------------------------------------------------------------------

    def begin(self, info: CaseInfo) -> None:
        """Start the stage of one case (an open case is written first)."""
        if self._case is not None:
            self.end()
        self._stride.reset()
        self._case = _CaseStage(info, info.frame_rate / self._stride.stride, self.usd_format)

    def add_frame(self, frame: Frame) -> None:
        """Add one frame of the open case (dropped unless it falls on the stride)."""
        if self._case is None:
            raise ExportError("ExporterUSD.add_frame before begin")
        if self._stride.keep():
            self._case.add(frame)

    def end(self) -> Path | None:
        """Write the open case's stage atomically; return its path (None if no frames)."""
        case, self._case = self._case, None
        if case is None or case.frame_count == 0:
            return None
        path = self.out_dir / f"{case.info.file_stem}.{self.usd_format}"
        case.finish()
        _export_atomic(case.stage, path)
        self.written.append(path)
        return path

    def abort(self) -> None:
        """Drop the open case; nothing of it reaches disk."""
        self._case = None

    def close(self) -> list[Path]:
        """End an open case; return every file written."""
        if self._case is not None:
            self.end()
        return self.written


class _CaseStage:
    """The in-memory stage of one case and the prims that get samples."""

    def __init__(self, info: CaseInfo, rate: float, usd_format: str):
        from pxr import Kind, Sdf, Usd, UsdGeom, Vt

        self.info, self.rate = info, float(rate)
        self.frame_count, self.last_code = 0, 0.0
        self.tips: list[np.ndarray] = []
        self.track = SurfaceTrack(info)
        stage = Usd.Stage.CreateInMemory(f"{info.file_stem}.{usd_format}")
        self.stage = stage
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.z)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(self.rate)
        stage.SetFramesPerSecond(self.rate)
        stage.SetStartTimeCode(0.0)
        stage.SetEndTimeCode(0.0)
        layer = stage.GetRootLayer()
        layer.documentation = (f"warpfinger case {info.name}: finger frame (x clamp to tip, "
                               "z up), metres, seconds, pascals")
        layer.customLayerData = {"warpfinger:case": info.name,
                                 "warpfinger:sceneToml": info.scene_toml}
        root = UsdGeom.Xform.Define(stage, "/Finger")
        stage.SetDefaultPrim(root.GetPrim())
        Usd.ModelAPI(root).SetKind(Kind.Tokens.component)
        prim = root.GetPrim()
        self.pressure = _custom(prim, "warpfinger:chamberPressure", Sdf.ValueTypeNames.DoubleArray,
                                "Gauge pressure in each cavity [Pa]")
        self.volume = _custom(prim, "warpfinger:cavityVolume", Sdf.ValueTypeNames.DoubleArray,
                              "Volume of each cavity [m^3]")
        self.tip_disp = _custom(prim, "warpfinger:tipDisplacement", Sdf.ValueTypeNames.Double3,
                                "Tip displacement from the settled state [m]")
        self.mesh, self.disp = self._surface(stage, info, Sdf, UsdGeom, Vt)
        numbers = (info.site_numbers if info.site_numbers is not None
                   else np.arange(1, len(info.site_x) + 1))
        self.sites = _points(stage, "/Finger/Sensors", numbers, (0.85, 0.1, 0.1))
        self.paper = _points(stage, "/Finger/PaperPoints", np.arange(1, 7), (0.1, 0.3, 0.9))
        self.tip = _points(stage, "/Finger/Tip", [6], (1.0, 0.55, 0.0))
        self.path = UsdGeom.BasisCurves.Define(stage, "/Finger/TipPath")
        self.path.CreateTypeAttr(UsdGeom.Tokens.linear)
        self.path.CreateWrapAttr(UsdGeom.Tokens.nonperiodic)
        self.path.CreateWidthsAttr(Vt.FloatArray([PATH_WIDTH_M]))
        self.path.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        self.path.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(
            Vt.Vec3fArray([(1.0, 0.55, 0.0)]))

    @staticmethod
    def _surface(stage, info, Sdf, UsdGeom, Vt):
        faces = np.asarray(info.surface_faces, dtype=np.int32)
        mesh = UsdGeom.Mesh.Define(stage, "/Finger/Surface")
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(faces), 3, np.int32)))
        mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(faces.reshape(-1)))
        mesh.CreatePointsAttr()
        mesh.CreateExtentAttr()
        mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        disp = UsdGeom.PrimvarsAPI(mesh).CreatePrimvar(
            "displacement", Sdf.ValueTypeNames.FloatArray, UsdGeom.Tokens.vertex)
        disp.GetAttr().SetDocumentation(
            "|x - x_settled| of each vertex [m]; displayColor maps 0.."
            f"{info.colour_scale():.6g} m through viridis")
        cavity = np.asarray(info.surface_face_cavity, dtype=np.int32)
        groups = [("outer", np.flatnonzero(cavity < 0))]
        groups += [(f"cavity_{c}", np.flatnonzero(cavity == c))
                   for c in np.unique(cavity[cavity >= 0])]
        for name, idx in groups:
            UsdGeom.Subset.CreateGeomSubset(mesh, name, UsdGeom.Tokens.face,
                                            Vt.IntArray.FromNumpy(idx.astype(np.int32)),
                                            "cavity", UsdGeom.Tokens.partition)
        return mesh, disp

    def add(self, frame: Frame) -> None:
        from pxr import Usd, Vt

        info = self.info
        code = _time_code(frame.time, self.rate)
        if self.frame_count and code <= self.last_code:
            raise ExportError(f"case {info.name}: frame at t = {frame.time} s does not "
                              "follow the previous one")
        tc = Usd.TimeCode(code)
        pts, disp = self.track.take(frame)
        self.mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(pts), tc)
        self.mesh.GetExtentAttr().Set(_extent(pts), tc)
        self.disp.Set(
            Vt.FloatArray.FromNumpy(disp.astype(np.float32)), tc)
        rgb = colour_map(disp, info.colour_scale()).astype(np.float32)
        self.mesh.GetDisplayColorPrimvar().Set(Vt.Vec3fArray.FromNumpy(rgb), tc)
        line = np.asarray(frame.bottom_line, dtype=np.float64)
        _set_points(self.sites, sample_line(info.bottom_line_s, line, info.site_x), tc)
        if frame.paper_points is not None:
            _set_points(self.paper, np.asarray(frame.paper_points), tc)
        tip = np.asarray(frame.tip, dtype=np.float64)
        _set_points(self.tip, tip[None, :], tc)
        self.tips.append(tip)
        self.pressure.Set(Vt.DoubleArray.FromNumpy(np.asarray(frame.pressure, np.float64)), tc)
        if frame.cavity_volume is not None:
            self.volume.Set(Vt.DoubleArray.FromNumpy(
                np.asarray(frame.cavity_volume, np.float64)), tc)
        d = tip - np.asarray(info.settled_tip, np.float64)
        self.tip_disp.Set(tuple(float(v) for v in d), tc)
        self.frame_count += 1
        self.last_code = code
        self.stage.SetEndTimeCode(code)

    def finish(self) -> None:
        from pxr import Vt

        path = np.asarray(self.tips, dtype=np.float32)
        self.path.CreateCurveVertexCountsAttr(Vt.IntArray([len(path)]))
        self.path.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(path))
        self.path.CreateExtentAttr(_extent(path, pad=0.5 * PATH_WIDTH_M))
        self.track.box.include(path)
        _camera(self.stage, self.track.box)


def _camera(stage, box: CaseFrame):
    """``/Finger/main_cam``, framing ``box`` (:func:`~warpfinger.export.camera.frame_eye`),
    bound as the stage's camera for usdview (by name) and Omniverse (layer data)."""
    from pxr import Gf, UsdGeom

    h, v = CAMERA_APERTURE
    fov_y = 2.0 * np.degrees(np.arctan(v / 2.0 / CAMERA_FOCAL))
    eye, target, up = frame_eye(box, fov_y, h / v)
    cam = UsdGeom.Camera.Define(stage, f"/Finger/{CAMERA_NAME}")
    cam.CreateProjectionAttr(UsdGeom.Tokens.perspective)
    cam.CreateFocalLengthAttr(CAMERA_FOCAL)
    cam.CreateHorizontalApertureAttr(h)
    cam.CreateVerticalApertureAttr(v)
    # Near and far planes around the box's depths along the view (the schema's default,
    # 1 to 1e6 stage units, would clip a finger a metre away).
    forward = (target - eye) / np.linalg.norm(target - eye)
    depth = (box.corners() - eye) @ forward
    cam.CreateClippingRangeAttr(Gf.Vec2f(float(0.5 * depth.min()), float(2.0 * depth.max())))
    view = Gf.Matrix4d().SetLookAt(Gf.Vec3d(*eye), Gf.Vec3d(*target), Gf.Vec3d(*up))
    cam.AddTransformOp().Set(view.GetInverse())
    layer = stage.GetRootLayer()
    data = dict(layer.customLayerData)
    data["cameraSettings"] = {"boundCamera": str(cam.GetPath())}
    layer.customLayerData = data


def _time_code(t: float, rate: float) -> float:
    code = float(t) * rate
    near = round(code)
    return float(near) if abs(code - near) < 1e-6 else code


def _extent(pts: np.ndarray, pad: float = 0.0):
    from pxr import Vt

    lo = pts.min(axis=0) - pad
    hi = pts.max(axis=0) + pad
    return Vt.Vec3fArray.FromNumpy(np.stack([lo, hi]).astype(np.float32))


def _custom(prim, name, type_name, doc):
    attr = prim.CreateAttribute(name, type_name, custom=True)
    attr.SetDocumentation(doc)
    return attr


def _points(stage, path, ids, rgb):
    """A Points prim with constant width and colour; ``ids`` name the points (site numbers)."""
    from pxr import UsdGeom, Vt

    pts = UsdGeom.Points.Define(stage, path)
    pts.CreateWidthsAttr(Vt.FloatArray([SENSOR_WIDTH_M]))
    pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
    pts.CreateIdsAttr(Vt.Int64Array([int(i) for i in ids]))
    pts.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant).Set(Vt.Vec3fArray([rgb]))
    pts.CreatePointsAttr()
    pts.CreateExtentAttr()
    return pts


def _set_points(prim, pts: np.ndarray, tc) -> None:
    from pxr import Vt

    p32 = np.ascontiguousarray(pts, dtype=np.float32)
    prim.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(p32), tc)
    prim.GetExtentAttr().Set(_extent(p32, pad=0.5 * SENSOR_WIDTH_M), tc)


def _export_atomic(stage, path: Path) -> None:
    """Write the stage's root layer to ``path`` via a temporary sibling and a rename."""
    from warpfinger.run.atomic import atomic_write

    with atomic_write(path) as tmp:
        if not stage.GetRootLayer().Export(str(tmp)):
            raise ExportError(f"cannot write USD file '{path}'")


def export_case_usd(case, out_dir, *, usd_format: str = "usdc", frame_stride: int = 1) -> Path:
    """Write one saved :class:`~warpfinger.run.runs.Case` as ``out_dir/<case>.<usd_format>``."""
    from warpfinger.export.frames import case_frames, case_info

    with ExporterUSD(out_dir, usd_format=usd_format, frame_stride=frame_stride) as usd:
        usd.begin(case_info(case))
        for frame in case_frames(case):
            usd.add_frame(frame)
        return usd.end()
