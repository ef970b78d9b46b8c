"""What the exporters (USD, rerun, ParaView) take: one case's fixed data, then frames.

Every exporter follows the same protocol, so ``warpfinger simulate`` can stream frames
into it as they are computed and ``warpfinger export`` can replay a saved run:

    exporter.begin(info)          # a CaseInfo: topology, rest and settled shape, scene
    exporter.add_frame(frame)     # a Frame, once per output frame, in time order
    exporter.end()                # finish the case (writes its file)

:func:`case_info` and :func:`case_frames` build both from a saved case (docs/run-format.md).
Positions are metres in the finger frame (x from the clamp to the tip, z up), times
seconds, pressures pascals; importing this module loads numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import re
from typing import Iterator

import numpy as np

from warpfinger.errors import WarpfingerError


class ExportError(WarpfingerError):
    """An export that cannot be made: bad arguments, or a case that lacks what it needs."""


@dataclass(frozen=True, kw_only=True, eq=False)
class CaseInfo:
    """The fixed data of one case, given to ``begin``.

    Attributes:
        name: Case name (``p19kPa``, ``random_s0``).
        frame_rate: Output frame rate of the simulation [Hz] (before any frame stride).
        surface_faces: Boundary triangles, indices into the surface vertices, wound out
            of the solid, shape (K, 3), int32.
        surface_face_cavity: Cavity id of each triangle, -1 on the outer surface, (K,).
        surface_rest: Rest positions of the surface vertices [m], shape (V, 3).
        settled_surface: Settled positions of the surface vertices [m], (V, 3); the
            displacement colouring is measured from here. ``None``: the first frame.
        bottom_line_s: Rest x of the bottom centre line samples [m], shape (M,).
        settled_bottom_line: Their settled positions [m], shape (M, 3).
        settled_tip: Settled tip position [m], shape (3,).
        site_x: Rest x of the sensor candidate sites on the bottom centre line [m], (S,).
        site_numbers: Their numbers i of docs/geometry.md (1-based), (S,); default 1..S.
        sensor_length: Length of a bend sensor centred on its site [m].
        cavity_count: Number of pressurised cavities.
        scene_toml: The resolved scene, saved with the outputs.
        rest_points: Rest positions of all mesh nodes [m], (N, 3); volume output only.
        tets: Tetrahedra, (T, 4) int32, or quadratic ones (T, 10) (corners, then edge
            midpoints, VTK order), positively oriented; volume output only.
        material: (C10, C20, C30, K) [Pa] of the Yeoh material; volume output only.
        displacement_scale: Displacement [m] at the top of the colour map; ``None``: half
            the rest body's largest extent (:func:`case_info` gives the case's peak).
        stem: File-name stem of this case's outputs (``p19kPa.partial`` for a partial
            case file); ``name`` when empty. :attr:`file_stem` makes it path-safe.
    """

    name: str
    frame_rate: float
    surface_faces: np.ndarray
    surface_face_cavity: np.ndarray
    surface_rest: np.ndarray
    settled_surface: np.ndarray | None = None
    bottom_line_s: np.ndarray
    settled_bottom_line: np.ndarray
    settled_tip: np.ndarray
    site_x: np.ndarray
    site_numbers: np.ndarray | None = None
    sensor_length: float = 0.01
    cavity_count: int = 1
    scene_toml: str = ""
    rest_points: np.ndarray | None = None
    tets: np.ndarray | None = None
    material: tuple | None = None
    displacement_scale: float | None = None
    stem: str = ""

    @property
    def site_labels(self) -> list[str]:
        """``S<i>`` for each candidate site."""
        ids = (self.site_numbers if self.site_numbers is not None
               else range(1, len(self.site_x) + 1))
        return [f"S{int(i)}" for i in ids]

    @property
    def file_stem(self) -> str:
        """A name safe for files, USD identifiers' neighbours and rerun entity paths."""
        return safe_name(self.stem or self.name)

    def colour_scale(self) -> float:
        """Displacement [m] mapped to the top of the colour map (never zero)."""
        if self.displacement_scale and self.displacement_scale > 0:
            return float(self.displacement_scale)
        extent = np.ptp(self.surface_rest, axis=0).max() if len(self.surface_rest) else 1.0
        return float(0.5 * extent) or 1.0


class ExporterBase:
    """Context-manager behaviour shared by the exporters: ``close`` on success, ``abort``
    on an exception (or Ctrl-C), so that no half-written file is left."""

    def close(self):
        raise NotImplementedError

    def abort(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


@dataclass(frozen=True, kw_only=True, eq=False)
class Frame:
    """One output frame, given to ``add_frame``.

    Attributes:
        time: Time from the end of settling [s].
        pressure: Gauge pressure in each cavity [Pa], shape (cavity_count,).
        surface_points: Surface vertex positions [m], shape (V, 3), float32 or float64.
        tip: Tip marker position [m], shape (3,).
        bottom_line: Bottom centre line sample positions [m], shape (M, 3).
        paper_points: The paper's points 1-6 [m], shape (6, 3), or ``None``.
        node_points: All node positions [m], shape (N, 3), or ``None`` (volume output
            needs them).
        cavity_volume: Current cavity volumes [m^3], shape (cavity_count,), or ``None``.
        signals: Extra scalar series to plot, name -> value or 1-D array (rerun only).
    """

    time: float
    pressure: np.ndarray
    surface_points: np.ndarray
    tip: np.ndarray
    bottom_line: np.ndarray
    paper_points: np.ndarray | None = None
    node_points: np.ndarray | None = None
    cavity_volume: np.ndarray | None = None
    signals: dict = field(default_factory=dict)


def safe_name(name: str) -> str:
    """``name`` with every character outside [A-Za-z0-9_-] replaced by ``_``."""
    return re.sub(r"[^A-Za-z0-9_-]", "_", name) or "case"


def check_stride(stride) -> int:
    """The frame stride as an int >= 1, or one clear :class:`ExportError`."""
    if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
        raise ExportError(f"--frame-stride {stride!r}: must be a whole number >= 1")
    return int(stride)


class StrideFilter:
    """Keeps every ``stride``-th frame of a case, starting with the first."""

    def __init__(self, stride: int = 1):
        self.stride = check_stride(stride)
        self.seen = 0

    def reset(self) -> None:
        self.seen = 0

    def keep(self) -> bool:
        """Count one incoming frame; True when it is to be written."""
        self.seen += 1
        return (self.seen - 1) % self.stride == 0


# --- From a saved case -------------------------------------------------------------------

def scene_of(scene_toml: str, where: str = "case"):
    """The :class:`~warpfinger.scene.Scene` saved with a case, or ``None`` if unreadable."""
    import tomllib

    from warpfinger.scene import scene_from_dict

    try:
        return scene_from_dict(tomllib.loads(scene_toml), name=where)
    except (tomllib.TOMLDecodeError, WarpfingerError):
        return None


def sensor_sites(scene, length: float) -> tuple[np.ndarray, np.ndarray]:
    """(site numbers i, rest x [m]) of the scene's sensor candidates on the bottom line.

    x_i = k + i (L - k) / (N + 1) (docs/geometry.md,
    :func:`warpfinger.sensing.sensors.candidate_sites`) with k the clamp length
    (:func:`warpfinger.geometry.frame.clamp_length`), L = ``length``, and the scene's
    ``[sensors] candidate_count`` and ``near_tip``; without a scene, the default 24.
    """
    from warpfinger.geometry.frame import clamp_length
    from warpfinger.sensing.sensors import candidate_sites

    count, near_tip, k = 24, False, 0.0
    if scene is not None:
        count, near_tip = scene.sensors.candidate_count, scene.sensors.near_tip
        k = clamp_length(scene)
    return candidate_sites(length, k, count, near_tip)


def case_info(case, *, displacement_scale: float | None = None) -> CaseInfo:
    """The :class:`CaseInfo` of a saved :class:`~warpfinger.run.runs.Case`.

    The frame rate is the scene's ``[output] frame_rate_hz`` (or, without a readable
    scene, the mean frame spacing); the colour scale defaults to the case's largest
    surface displacement from its first frame.
    """
    a = case.arrays
    scene = scene_of(a["scene_toml"], case.name)
    time = np.asarray(a["time_s"], dtype=np.float64)
    if scene is not None:
        rate = float(scene.output.frame_rate)
    elif len(time) > 1:
        rate = float((len(time) - 1) / (time[-1] - time[0]))
    else:
        rate = 1.0
    surface = a["surface_points_m"]
    if "surface_rest_m" in a:
        rest = np.asarray(a["surface_rest_m"], dtype=np.float64)
    else:
        rest = np.asarray(surface[0], dtype=np.float64)
    settled = np.asarray(surface[0], dtype=np.float64) if len(surface) else rest
    faces = np.asarray(a["surface_faces"], dtype=np.int32)
    face_cavity = np.asarray(a.get("surface_face_cavity", np.full(len(faces), -1)),
                             dtype=np.int32)
    pressure = np.asarray(a["pressure_pa"])
    if displacement_scale is None and len(surface):
        peak = max(float(np.linalg.norm(f - settled, axis=1).max()) for f in surface)
        displacement_scale = peak if peak > 0 else None
    line_s = np.asarray(a["bottom_line_s_m"], dtype=np.float64)
    site_numbers, site_x = sensor_sites(scene, float(line_s.max()) if len(line_s) else 0.0)
    material = None
    if scene is not None:
        m = scene.material
        material = (m.c10, m.c20, m.c30, m.bulk)
    return CaseInfo(
        name=case.name, stem=case.path.name.removesuffix(".npz"), frame_rate=rate,
        surface_faces=faces, surface_face_cavity=face_cavity, surface_rest=rest,
        settled_surface=settled, bottom_line_s=line_s,
        settled_bottom_line=np.asarray(a["settled_bottom_line_m"], dtype=np.float64),
        settled_tip=np.asarray(a["settled_tip_m"], dtype=np.float64),
        site_x=site_x, site_numbers=site_numbers,
        sensor_length=scene.sensors.length if scene is not None else 0.01,
        cavity_count=int(pressure.shape[1]) if pressure.ndim == 2 else 1,
        scene_toml=a["scene_toml"],
        rest_points=_get(a, "rest_points_m", np.float64), tets=_get(a, "tets", np.int32),
        material=material, displacement_scale=displacement_scale)


def _get(arrays, key, dtype):
    return np.asarray(arrays[key], dtype=dtype) if key in arrays else None


def case_frames(case, *, volume: bool = False) -> Iterator[Frame]:
    """The frames of a saved case, one :class:`Frame` at a time (views, no copies).

    Args:
        case: A :class:`~warpfinger.run.runs.Case`.
        volume: Also pass every node's position (``node_points_m``) for volume output.
    """
    a = case.arrays
    pressure = np.asarray(a["pressure_pa"], dtype=np.float64)
    pressure = pressure.reshape(len(a["time_s"]), -1)
    nodes = a.get("node_points_m") if volume else None
    volumes = a.get("cavity_volume_m3")
    paper = a.get("paper_points_m")
    for i, t in enumerate(np.asarray(a["time_s"], dtype=np.float64)):
        yield Frame(time=float(t), pressure=pressure[i], surface_points=a["surface_points_m"][i],
                    tip=a["tip_m"][i], bottom_line=a["bottom_line_m"][i],
                    paper_points=None if paper is None else paper[i],
                    node_points=None if nodes is None else nodes[i],
                    cavity_volume=None if volumes is None else volumes[i])


# --- Derived per-frame quantities ------------------------------------------------------

def sample_line(line_s: np.ndarray, line: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Positions [m] of the material points at rest x = ``x`` on the bottom line, (len(x), 3).

    Linear interpolation between the stored samples (1 mm apart or closer).
    """
    return np.stack([np.interp(x, line_s, line[:, j]) for j in range(3)], axis=1)


def sensor_signals(info: CaseInfo, frame: Frame) -> dict[str, np.ndarray]:
    """Readings of a deflection and a bend sensor at every site, from the settled state.

    ``deflection`` [m]: z displacement of the site (the paper's simulated sensor);
    ``bend`` [rad]: change of the angle between the bottom line's tangents at the two ends
    of a sensor of ``info.sensor_length`` centred on the site. Both are the models of
    :mod:`warpfinger.sensing.sensors`, which the sensor sweep reads.
    """
    from warpfinger.sensing.sensors import sensor_signals as read

    line = np.asarray(frame.bottom_line, np.float64)
    args = (info.bottom_line_s, line, info.settled_bottom_line, info.site_x)
    return {"deflection": read(*args, "deflection"),
            "bend": read(*args, "bend", info.sensor_length)}


_LUT: dict = {}


def colour_map(values: np.ndarray, scale: float, name: str = "viridis") -> np.ndarray:
    """RGB in [0, 1], shape (n, 3), of ``values / scale`` through a matplotlib colour map."""
    if name not in _LUT:
        import matplotlib

        _LUT[name] = np.asarray(matplotlib.colormaps[name](np.linspace(0.0, 1.0, 256)))[:, :3]
    lut = _LUT[name]
    idx = np.clip(np.rint(np.asarray(values) / scale * 255.0), 0, 255).astype(np.int64)
    return lut[idx]


def surface_displacement(frame: Frame, settled: np.ndarray) -> np.ndarray:
    """|x - x_settled| of every surface vertex [m], shape (V,)."""
    return np.linalg.norm(np.asarray(frame.surface_points, np.float64) - settled, axis=1)


class SurfaceTrack:
    """A case's surface frames as an exporter takes them, one by one.

    Checks each frame's surface against the case's topology, keeps the settled surface
    (the case's, or else the first frame's) and the box the case moved through, which the
    exporters' cameras frame (:class:`warpfinger.export.camera.CaseFrame`).
    """

    def __init__(self, info: CaseInfo):
        self.info = info
        self.settled = (None if info.settled_surface is None
                        else np.asarray(info.settled_surface, np.float64))
        self.box = None

    def take(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """(surface points, float32 (V, 3) [m]; displacement from settled, (V,) [m])."""
        from warpfinger.export.camera import CaseFrame

        pts = np.ascontiguousarray(frame.surface_points, dtype=np.float32)
        if pts.shape != np.shape(self.info.surface_rest):
            raise ExportError(f"case {self.info.name}: frame has {pts.shape} surface points, "
                              f"the topology {np.shape(self.info.surface_rest)}")
        if self.settled is None:
            self.settled = pts.astype(np.float64)
        if self.box is None:
            self.box = CaseFrame.of(self.settled)
        self.box.include(pts)
        return pts, surface_displacement(frame, self.settled)
