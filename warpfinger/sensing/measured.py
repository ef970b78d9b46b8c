"""Measured data: sensor CSVs and DeepLabCut tip tracks, aligned in time, for fits and sweeps.

A recording is two files:

- a sensor CSV: a header row, then one row per sample, a time column [s] (``time_s``,
  ``time``, ``t`` or one named by the user) and one column per sensor (any unit);
- a DeepLabCut CSV of the tip: three header rows (``scorer`` / ``bodyparts`` /
  ``coords`` with x, y, likelihood per body part; a fourth ``individuals`` row of
  multi-animal projects is understood too), then one row per video frame, its index
  first. Image axes: x to the right, y down, in pixels.

The tip is turned into the finger frame with the user's scale (millimetres per pixel,
or two calibration points a known distance apart) and axes (which image axis, with
which sign, is the finger's x and which its z). Frames below a likelihood threshold are
dropped; frame i is at time ``i / frame_rate + time_offset``; the sensors are linearly
interpolated to the kept frames; the tip displacement is measured from the rest
position (the mean over the first ``rest_s`` seconds, or the first kept frame).
:func:`load_manifest` reads a TOML file naming several recordings, and
:func:`sweep_data` makes them :class:`~warpfinger.study.sweep.SweepData`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
import math
from pathlib import Path

import numpy as np

from warpfinger.errors import WarpfingerError

__all__ = ["MeasuredError", "SensorTable", "TipTrack", "Calibration", "Recording",
           "read_sensor_csv", "read_dlc_csv", "align", "sweep_data", "load_manifest"]

TIME_NAMES = ("time_s", "time", "t", "timestamp_s")
AXES = ("+x", "-x", "+y", "-y")


class MeasuredError(WarpfingerError):
    """A measured-data file or setting that cannot be used."""


def _rows(path) -> list[list[str]]:
    try:
        text = Path(path).read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise MeasuredError(f"cannot read '{path}': {exc}") from None
    rows = []
    for lineno, row in enumerate(csv.reader(text.splitlines()), 1):
        if not row or all(not c.strip() for c in row) or row[0].lstrip().startswith("#"):
            continue
        rows.append((lineno, [c.strip() for c in row]))
    return rows


def _number(path, lineno, text, what) -> float:
    try:
        value = float(text) if text != "" else math.nan
    except ValueError:
        raise MeasuredError(f"{path}: line {lineno}: {what} {text!r} is not a number") from None
    return value


# --- Sensor CSV ---------------------------------------------------------------------------

@dataclass(frozen=True)
class SensorTable:
    """Sensor samples: ``time`` [s] (F,), ``names`` (C,), ``values`` (F, C) in the file's unit."""

    time: np.ndarray
    names: tuple[str, ...]
    values: np.ndarray


def read_sensor_csv(path, time_column: str | None = None) -> SensorTable:
    """Read a sensor CSV (header row; time column [s]; one column per sensor).

    Raises:
        MeasuredError: naming the file and line of a missing column, a non-number, a
            non-finite value or a time that does not increase.
    """
    rows = _rows(path)
    if len(rows) < 3:
        raise MeasuredError(f"{path}: needs a header row and at least 2 samples")
    header = rows[0][1]
    names = [h.lower() for h in header]
    if time_column is not None:
        if time_column not in header:
            raise MeasuredError(f"{path}: no time column {time_column!r} (columns: "
                                f"{', '.join(header)})")
        tcol = header.index(time_column)
    else:
        found = [i for i, h in enumerate(names) if h in TIME_NAMES]
        if not found:
            raise MeasuredError(f"{path}: no time column: name one of {', '.join(TIME_NAMES)} "
                                f"(columns: {', '.join(header)})")
        tcol = found[0]
    if len(header) < 2:
        raise MeasuredError(f"{path}: no sensor column besides the time")
    if len(set(header)) != len(header):
        raise MeasuredError(f"{path}: repeated column names in {header}")
    data = np.empty((len(rows) - 1, len(header)))
    for r, (lineno, row) in enumerate(rows[1:]):
        if len(row) != len(header):
            raise MeasuredError(f"{path}: line {lineno}: {len(row)} columns, the header has "
                                f"{len(header)}")
        for c, text in enumerate(row):
            v = _number(path, lineno, text, header[c])
            if not math.isfinite(v):
                raise MeasuredError(f"{path}: line {lineno}: {header[c]} {text!r} must be finite")
            data[r, c] = v
    t = data[:, tcol]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        raise MeasuredError(f"{path}: line {rows[bad[0] + 2][0]}: time {float(t[bad[0] + 1])!r} "
                            f"does not increase (previous {float(t[bad[0]])!r})")
    keep = [c for c in range(len(header)) if c != tcol]
    return SensorTable(time=t, names=tuple(header[c] for c in keep), values=data[:, keep])


# --- DeepLabCut CSV -----------------------------------------------------------------------

@dataclass(frozen=True)
class TipTrack:
    """One body part of a DeepLabCut track: frame index (F,) int, x and y [px], likelihood."""

    bodypart: str
    frame: np.ndarray
    x: np.ndarray
    y: np.ndarray
    likelihood: np.ndarray


def read_dlc_csv(path, bodypart: str | None = None) -> TipTrack:
    """Read a DeepLabCut CSV (scorer / [individuals /] bodyparts / coords header rows).

    Args:
        bodypart: Which body part; default the only one, or ``tip`` when there are several.
    """
    rows = _rows(path)
    heads = [r[1][0].lower() if r[1] else "" for r in rows[:4]]
    if heads[:1] != ["scorer"]:
        raise MeasuredError(f"{path}: not a DeepLabCut CSV: the first row must start with "
                            "'scorer' (then 'bodyparts' and 'coords' rows)")
    nhead = 4 if heads[1:2] == ["individuals"] else 3
    if heads[nhead - 2:nhead] != ["bodyparts", "coords"]:
        raise MeasuredError(f"{path}: not a DeepLabCut CSV: expected header rows scorer, "
                            "bodyparts, coords")
    parts, coords = rows[nhead - 2][1], rows[nhead - 1][1]
    groups: dict[str, dict[str, int]] = {}
    for c in range(1, len(parts)):
        groups.setdefault(parts[c], {})[coords[c].lower() if c < len(coords) else ""] = c
    complete = [p for p, g in groups.items() if {"x", "y", "likelihood"} <= set(g)]
    if not complete:
        raise MeasuredError(f"{path}: no body part with x, y and likelihood columns")
    if bodypart is None:
        bodypart = complete[0] if len(complete) == 1 else ("tip" if "tip" in complete else None)
        if bodypart is None:
            raise MeasuredError(f"{path}: several body parts ({', '.join(complete)}): say which "
                                "one is the tip")
    if bodypart not in complete:
        raise MeasuredError(f"{path}: no body part {bodypart!r} (found {', '.join(complete)})")
    g = groups[bodypart]
    frame, x, y, lik = [], [], [], []
    for r, (lineno, row) in enumerate(rows[nhead:]):
        if len(row) < len(parts):
            raise MeasuredError(f"{path}: line {lineno}: {len(row)} columns, the header has "
                                f"{len(parts)}")
        try:
            frame.append(int(row[0]))
        except ValueError:
            frame.append(r)           # labelled-data files name images instead of frames
        x.append(_number(path, lineno, row[g["x"]], "x"))
        y.append(_number(path, lineno, row[g["y"]], "y"))
        lik.append(_number(path, lineno, row[g["likelihood"]], "likelihood"))
    if len(frame) < 2:
        raise MeasuredError(f"{path}: needs at least 2 frames")
    return TipTrack(bodypart=bodypart, frame=np.array(frame), x=np.array(x), y=np.array(y),
                    likelihood=np.array(lik))


# --- Calibration and alignment ------------------------------------------------------------

@dataclass(frozen=True)
class Calibration:
    """Pixels to the finger frame.

    Attributes:
        mm_per_px: Scale [mm / px], > 0.
        x_axis: Image axis and sign along the finger's x (toward the tip): ``+x`` (right),
            ``-x``, ``+y`` (down), ``-y``.
        z_axis: Image axis and sign along the finger's z (out of the bottom face); the
            other image axis than ``x_axis``.
    """

    mm_per_px: float
    x_axis: str
    z_axis: str

    def __post_init__(self):
        if not (isinstance(self.mm_per_px, (int, float)) and math.isfinite(self.mm_per_px)
                and self.mm_per_px > 0):
            raise MeasuredError(f"mm_per_px = {self.mm_per_px!r}: must be a number > 0")
        for name in ("x_axis", "z_axis"):
            if getattr(self, name) not in AXES:
                raise MeasuredError(f"{name} = {getattr(self, name)!r}: must be one of "
                                    f"{', '.join(AXES)} (image x right, image y down)")
        if self.x_axis[1] == self.z_axis[1]:
            raise MeasuredError(f"x_axis = {self.x_axis!r} and z_axis = {self.z_axis!r}: must "
                                "use different image axes")

    @classmethod
    def from_points(cls, p1_px, p2_px, distance_mm: float, x_axis: str, z_axis: str):
        """Scale from two image points ``distance_mm`` apart."""
        d = float(np.hypot(*(np.asarray(p2_px, float) - np.asarray(p1_px, float))))
        if not d > 0:
            raise MeasuredError(f"calibration points {p1_px} and {p2_px} coincide")
        if not distance_mm > 0:
            raise MeasuredError(f"calibration distance {distance_mm} mm: must be > 0")
        return cls(mm_per_px=distance_mm / d, x_axis=x_axis, z_axis=z_axis)

    def to_finger(self, x_px, y_px) -> np.ndarray:
        """Finger-frame (x, z) [m] of image points, shape (F, 2) (up to the origin)."""
        img = {"x": np.asarray(x_px, float), "y": np.asarray(y_px, float)}
        out = [(1.0 if a[0] == "+" else -1.0) * img[a[1]] for a in (self.x_axis, self.z_axis)]
        return np.stack(out, axis=1) * self.mm_per_px * 1e-3


@dataclass(frozen=True)
class Recording:
    """One aligned recording: readings and the tip target at the kept video frames.

    Attributes:
        name: Case name. kind: ``level`` or ``schedule``. level_pa: hold level [Pa] or NaN.
        time: Kept frame times [s] (F,). signals: sensor readings (F, C). names: sensors.
        targets: Tip displacement (x, z) from rest [m], (F, 2).
        dropped: Video frames dropped (low likelihood, missing, outside the sensor record).
    """

    name: str
    kind: str
    level_pa: float
    time: np.ndarray
    signals: np.ndarray
    names: tuple[str, ...]
    targets: np.ndarray
    dropped: int


def align(sensors: SensorTable, track: TipTrack, calibration: Calibration, *,
          frame_rate_hz: float, min_likelihood: float = 0.9, time_offset_s: float = 0.0,
          rest_s: float | None = None, name: str = "recording", kind: str = "level",
          level_pa: float = math.nan) -> Recording:
    """Align a sensor table with a tip track on the video's kept frames."""
    if not (math.isfinite(frame_rate_hz) and frame_rate_hz > 0):
        raise MeasuredError(f"frame_rate_hz = {frame_rate_hz!r}: must be > 0")
    if not 0 <= min_likelihood <= 1:
        raise MeasuredError(f"min_likelihood = {min_likelihood!r}: must be in [0, 1]")
    if kind not in ("level", "schedule"):
        raise MeasuredError(f"{name}: kind = {kind!r}: must be 'level' or 'schedule'")
    t = track.frame / frame_rate_hz + time_offset_s
    keep = (track.likelihood >= min_likelihood) & np.isfinite(track.x) & np.isfinite(track.y)
    keep &= (t >= sensors.time[0]) & (t <= sensors.time[-1])
    if keep.sum() < 10:
        raise MeasuredError(f"{name}: {int(keep.sum())} of {t.size} video frames remain after "
                            f"dropping likelihood < {min_likelihood} and frames outside the sensor "
                            f"record ({sensors.time[0]:g}..{sensors.time[-1]:g} s): need 10")
    if rest_s is not None and not rest_s >= 0:
        raise MeasuredError(f"{name}: rest_s = {rest_s!r}: must be >= 0")
    t = t[keep]
    pos = calibration.to_finger(track.x[keep], track.y[keep])
    rest = pos[:1] if rest_s is None else pos[t <= t[0] + rest_s]
    signals = np.stack([np.interp(t, sensors.time, sensors.values[:, c])
                        for c in range(len(sensors.names))], axis=1)
    return Recording(name=name, kind=kind, level_pa=level_pa, time=t, signals=signals,
                     names=sensors.names, targets=pos - rest.mean(axis=0),
                     dropped=int(keep.size - keep.sum()))


def sweep_data(recordings, sensor_x_mm=None, sensor_unit: str = "reading"):
    """:class:`~warpfinger.study.sweep.SweepData` of aligned recordings (targets ``x``, ``z``).

    Args:
        recordings: Recordings with the same sensor columns.
        sensor_x_mm: Optional rest x of each sensor [mm], for the reports.
        sensor_unit: Unit of the readings, for the reports.
    """
    from warpfinger.sensing.sensors import Candidates
    from warpfinger.study.sweep import SweepData

    if not recordings:
        raise MeasuredError("no recording given")
    names = recordings[0].names
    for r in recordings[1:]:
        if r.names != names:
            raise MeasuredError(f"recordings '{recordings[0].name}' and '{r.name}' have different "
                                f"sensor columns ({', '.join(names)} vs {', '.join(r.names)})")
    if len({r.name for r in recordings}) != len(recordings):
        raise MeasuredError("recording names must be distinct")
    x = np.full(len(names), np.nan) if sensor_x_mm is None else \
        np.asarray(sensor_x_mm, float) / 1e3
    if x.shape != (len(names),):
        raise MeasuredError(f"sensor_x_mm has {x.size} entries for {len(names)} sensors")
    cand = Candidates(names=tuple(names), x=x, searchable=np.ones(len(names), bool), paper=None,
                      dropped=())
    notes = tuple(f"{r.name}: {r.dropped} video frames dropped" for r in recordings if r.dropped)
    return SweepData(case_names=tuple(r.name for r in recordings),
                     case_kinds=tuple(r.kind for r in recordings),
                     case_levels=np.array([r.level_pa for r in recordings]),
                     times=tuple(r.time for r in recordings),
                     signals=tuple(r.signals for r in recordings),
                     targets=tuple(r.targets for r in recordings), target_names=("x", "z"),
                     candidates=cand, sensor_kind="measured", sensor_unit=sensor_unit,
                     notes=notes)


# --- Manifest -----------------------------------------------------------------------------

_VIDEO_KEYS = {"frame_rate_hz", "mm_per_px", "calibration_px", "calibration_mm", "x_axis",
               "z_axis", "min_likelihood", "bodypart"}
_REC_KEYS = {"name", "sensors_csv", "tip_csv", "kind", "level_kpa", "time_offset_s", "rest_s",
             "time_column"}


def _need(table, key, where):
    if key not in table:
        raise MeasuredError(f"{where} {key}: missing key (required)")
    return table[key]


def load_manifest(path):
    """Recordings named by a TOML manifest; returns (recordings, sensor_x_mm or None, unit).

    ::

        [video]                      # shared by every recording
        frame_rate_hz = 30.0
        mm_per_px = 0.21             # or calibration_px = [[u1, v1], [u2, v2]] with
                                     # calibration_mm = 50.0 (their distance)
        x_axis = "+y"                # image axis along the finger's x (image y is down)
        z_axis = "+x"
        min_likelihood = 0.9
        [sensors]                    # optional
        x_mm = [33.2, 54.4, 75.6, 96.8]
        unit = "V"
        [[recording]]
        name = "p04kPa"
        sensors_csv = "p04_sensors.csv"     # relative to the manifest
        tip_csv = "p04DLC_resnet50.csv"
        kind = "level"                      # or "schedule"
        level_kpa = 4.0
        time_offset_s = 0.0                 # video time minus sensor time
    """
    import tomllib

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise MeasuredError(f"cannot read manifest '{path}': {exc}") from None
    video = _need(data, "video", "manifest")
    unknown = set(video) - _VIDEO_KEYS
    if unknown:
        raise MeasuredError(f"[video] {sorted(unknown)[0]}: unknown key (allowed: "
                            f"{', '.join(sorted(_VIDEO_KEYS))})")
    x_axis, z_axis = _need(video, "x_axis", "[video]"), _need(video, "z_axis", "[video]")
    if "mm_per_px" in video:
        calib = Calibration(video["mm_per_px"], x_axis, z_axis)
    elif "calibration_px" in video:
        pts = video["calibration_px"]
        if not (isinstance(pts, list) and len(pts) == 2 and all(len(p) == 2 for p in pts)):
            raise MeasuredError("[video] calibration_px: must be [[u1, v1], [u2, v2]] in pixels")
        calib = Calibration.from_points(pts[0], pts[1], _need(video, "calibration_mm", "[video]"),
                                        x_axis, z_axis)
    else:
        raise MeasuredError("[video]: give mm_per_px, or calibration_px with calibration_mm")
    recs = data.get("recording")
    if not isinstance(recs, list) or not recs:
        raise MeasuredError("manifest: no [[recording]] tables")
    out = []
    for i, rec in enumerate(recs):
        where = f"[[recording]] #{i + 1}"
        unknown = set(rec) - _REC_KEYS
        if unknown:
            raise MeasuredError(f"{where} {sorted(unknown)[0]}: unknown key (allowed: "
                                f"{', '.join(sorted(_REC_KEYS))})")
        kind = rec.get("kind", "level")
        level = rec.get("level_kpa")
        if kind == "level" and level is None:
            raise MeasuredError(f"{where} level_kpa: missing key (required for kind = 'level')")
        table = read_sensor_csv(path.parent / _need(rec, "sensors_csv", where),
                                rec.get("time_column"))
        track = read_dlc_csv(path.parent / _need(rec, "tip_csv", where), video.get("bodypart"))
        out.append(align(table, track, calib, frame_rate_hz=_need(video, "frame_rate_hz",
                                                                  "[video]"),
                         min_likelihood=video.get("min_likelihood", 0.9),
                         time_offset_s=rec.get("time_offset_s", 0.0), rest_s=rec.get("rest_s"),
                         name=rec.get("name", f"recording{i + 1}"), kind=kind,
                         level_pa=math.nan if level is None else float(level) * 1e3))
    sensors = data.get("sensors", {})
    return out, sensors.get("x_mm"), sensors.get("unit", "reading")
