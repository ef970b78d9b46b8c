"""rerun recordings (``.rrd``, or a live viewer) of runs and of sensor sweeps.

One recording holds every case of a run, one entity subtree per case, all on the
``sim_time`` timeline (seconds from the end of settling):

    /<case>/surface              Mesh3D: triangles and the first positions at t = 0, then
                                 only ``vertex_positions`` and ``vertex_colors`` (viridis
                                 over the displacement from the settled state) per frame
    /<case>/sensors              Points3D: the sensor candidate sites (labels once)
    /<case>/paper_points         Points3D: the paper's points 1-6
    /<case>/tip                  Points3D: the tip marker
    /<case>/tip_path             LineStrips3D: the tip trajectory up to the frame
    /<case>/plots/pressure_kpa   Scalars, one series per cavity [kPa]
    /<case>/plots/tip_mm         Scalars x, y, z: tip displacement from settled [mm]
    /<case>/plots/deflection_mm/sites   Scalars, one per candidate site: z displacement
                                        from settled [mm]
    /<case>/plots/deflection_mm/points  the same at the paper's points 2-5 (the sites on them)
    /<case>/plots/bend_deg/sites        Scalars, one per site: bend over the sensor length [deg]
    /<case>/plots/bend_deg/points       the same at the paper's points 2-5
    /<case>/plots/signals/<name> Scalars: extra series passed with a frame

3D positions are metres (the finger frame, z up); plots use mm, kPa and degrees. The
blueprint (:func:`run_blueprint`) gives each case a tab: its 3D view, with a camera
framing the settled body and all it moved through, beside that case's plots, in which
the paper's points 2-5 are shown and the other candidate sites listed but hidden (tip y
too); a last tab compares the cases' pressure and tip.

Files are written through a temporary sibling and renamed at :meth:`ExporterRerun.close`,
so an interrupted export leaves no ``.rrd`` (rerun streams the data to that file as it
goes: memory stays bounded).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from warpfinger.export.frames import (CaseInfo, ExporterBase, ExportError, Frame, StrideFilter,
                                      SurfaceTrack, colour_map, safe_name, sample_line,
                                      sensor_signals)
from warpfinger.run.atomic import atomic_path, publish_file
from warpfinger.export.camera import CaseFrame, frame_eye

TIMELINE = "sim_time"
"""The timeline of run recordings: seconds from the end of settling."""
SWEEP_TIMELINE = "sensor_count"
"""The (sequence) timeline of sweep recordings: the number of sensors."""
DEFAULT_VIEWER_PORT = 9876
PATH_EVERY_LIMIT = 500
SENSOR_PLOTS = ("deflection_mm", "bend_deg")
"""Up to this many frames the tip path is re-logged every frame, then every 10th."""


def grpc_url(addr: str) -> str:
    """The gRPC URL of a viewer from ``--connect ADDR``: ``host:port`` or a rerun URL.

    Raises:
        ExportError: For an address that is neither.
    """
    addr = addr.strip()
    if addr.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        return addr
    host, sep, port = addr.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ExportError(f"--connect {addr!r}: expected HOST:PORT (e.g. 127.0.0.1:9876) "
                          "or a rerun+http:// URL")
    return f"rerun+http://{host}:{int(port)}/proxy"


def check_rrd_path(path) -> Path:
    """``path`` as a Path ending in ``.rrd``, or one clear :class:`ExportError`."""
    path = Path(path)
    if path.suffix.lower() != ".rrd":
        raise ExportError(f"--rrd {path}: the file name must end in .rrd")
    if path.is_dir():
        raise ExportError(f"--rrd {path}: is a directory")
    return path


class _Sinks:
    """A RecordingStream to an .rrd (via a temporary sibling) and/or a live viewer."""

    def __init__(self, application_id: str, rrd_path, spawn: bool, connect: str | None,
                 blueprint):
        import rerun as rr

        if spawn and connect:
            raise ExportError("--spawn and --connect: give at most one of them")
        if rrd_path is None and not spawn and not connect:
            raise ExportError("rerun export needs --rrd FILE, --spawn or --connect ADDR")
        self.path = None if rrd_path is None else check_rrd_path(rrd_path)
        url = grpc_url(connect) if connect else None
        self.rec = rr.RecordingStream(application_id, recording_id=_recording_id())
        self.rec.set_log_time_enabled(False)
        if spawn:
            _spawn(self.rec)
            url = f"rerun+http://127.0.0.1:{DEFAULT_VIEWER_PORT}/proxy"
            _probe(url, "--spawn: the rerun viewer started but is not listening",
                   "did it find a display?")
        elif url is not None:
            _probe(url, "--connect: no rerun viewer", "start one with `rerun`, or use --spawn")
        self.url = url
        sinks = [] if url is None else [rr.GrpcSink(url)]
        self.tmp = None
        if self.path is not None:  # last, so that a failure above leaves no temporary file
            self.tmp = atomic_path(self.path)
            sinks.append(rr.FileSink(str(self.tmp)))
        # A viewer gets the layout at once; a file only its final one, at close.
        live = url is not None and blueprint is not None
        self.rec.set_sinks(*sinks, default_blueprint=blueprint if live else None)
        self.pending = None if live else blueprint

    def close(self, blueprint=None) -> Path | None:
        """Send ``blueprint`` (or the one held back), flush every sink, move the file into
        place; raise if the viewer was lost."""
        blueprint = blueprint if blueprint is not None else self.pending
        if blueprint is not None:
            self.rec.send_blueprint(blueprint, make_active=True, make_default=True)
        failure = None
        try:
            self.rec.flush()
        except RuntimeError as exc:  # a gRPC sink that lost its viewer
            failure = exc
        self.rec.disconnect()  # closes the file sink, complete, whatever the viewer did
        if self.tmp is not None:
            try:
                publish_file(self.tmp, self.path)
            finally:
                self.tmp.unlink(missing_ok=True)
        if failure is not None:
            kept = f"; {self.path} was written" if self.path is not None else ""
            raise ExportError(f"rerun viewer at {self.url}: {failure}{kept}")
        return self.path

    def abort(self) -> None:
        try:
            self.rec.disconnect()
        finally:
            if self.tmp is not None:
                self.tmp.unlink(missing_ok=True)


def _spawn(rec) -> None:
    """Start a viewer on DEFAULT_VIEWER_PORT; the one installed beside this Python first."""
    import shutil
    import sys

    from rerun.sinks import spawn as spawn_viewer

    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                 or os.environ.get("WAYLAND_DISPLAY")):
        raise ExportError("--spawn: no display here (DISPLAY and WAYLAND_DISPLAY are unset); "
                          "write --rrd FILE and open it where there is one, or --connect "
                          "to a viewer")
    beside = Path(sys.executable).parent / "rerun"
    path = str(beside) if beside.is_file() else shutil.which("rerun")
    try:
        spawn_viewer(port=DEFAULT_VIEWER_PORT, connect=False, recording=rec,
                     executable_path=path)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ExportError(f"--spawn: cannot start the rerun viewer: {first}") from None


def _probe(url: str, what: str, hint: str, timeout_s: float = 2.0) -> None:
    """Fail fast, with one message, when nothing listens at a viewer's host and port."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(url)
    if parts.hostname is None or parts.port is None:
        return
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=timeout_s).close()
    except OSError as exc:
        raise ExportError(f"{what} at {parts.hostname}:{parts.port} ({exc.strerror or exc}); "
                          f"{hint}") from None


def _recording_id() -> str:
    import uuid

    return str(uuid.uuid4())


class ExporterRerun(ExporterBase):
    """Logs the cases of a run, frame by frame, into one rerun recording.

    Example::

        with ExporterRerun("run.rrd", case_names=["p04kPa", "p19kPa"]) as rrd:
            for info, frames in cases:
                rrd.begin(info)
                for frame in frames:
                    rrd.add_frame(frame)
                rrd.end()
        # closed: run.rrd now exists

    Args:
        rrd_path: The ``.rrd`` file to write, or ``None`` (live viewer only).
        spawn: Start a rerun viewer and stream to it.
        connect: Stream to a running viewer at ``HOST:PORT`` or a ``rerun+http://`` URL.
        frame_stride: Keep every n-th frame passed to :meth:`add_frame` (n >= 1).
        case_names: The cases to come, if known: a live viewer then gets the layout (a tab
            per case) at once. The final blueprint, with each case's camera framing its
            body, is sent at :meth:`close`.
        application_id: The rerun application id.

    Raises:
        ExportError: For a bad path, address, stride, or no destination at all.
    """

    def __init__(self, rrd_path=None, *, spawn: bool = False, connect: str | None = None,
                 frame_stride: int = 1, case_names: Sequence[str] | None = None,
                 application_id: str = "warpfinger"):
        self._stride = StrideFilter(frame_stride)
        self.case_names = [safe_name(c) for c in case_names] if case_names else []
        blueprint = run_blueprint(self.case_names) if self.case_names else None
        self._sinks = _Sinks(application_id, rrd_path, spawn, connect, blueprint)
        self.rec = self._sinks.rec
        self._case: _CaseLog | None = None
        self.frames: dict[str, CaseFrame] = {}
        self.path: Path | None = None

    def begin(self, info: CaseInfo) -> None:
        """Start the subtree ``/<case>`` (an open case is ended first)."""
        if self._case is not None:
            self.end()
        self._stride.reset()
        name = info.file_stem
        if name not in self.case_names:
            self.case_names.append(name)
        self._case = _CaseLog(self.rec, info, name)

    def add_frame(self, frame: Frame) -> None:
        """Log one frame of the open case (dropped unless it falls on the stride)."""
        if self._case is None:
            raise ExportError("ExporterRerun.add_frame before begin")
        if self._stride.keep():
            self._case.add(frame)

    def end(self) -> None:
        """Finish the open case (logs its whole tip path)."""
        if self._case is not None:
            self._case.finish()
            if self._case.track.box is not None:
                self.frames[self._case.name] = self._case.track.box
        self._case = None

    def close(self) -> Path | None:
        """Finish, flush, and move the ``.rrd`` into place; return its path (or None)."""
        self.end()
        if self._sinks is None:
            return self.path
        sinks, self._sinks = self._sinks, None
        self.path = sinks.close(run_blueprint(self.case_names, self.frames))
        return self.path

    def abort(self) -> None:
        """Stop logging and remove the unfinished file."""
        self._case = None
        if self._sinks is not None:
            sinks, self._sinks = self._sinks, None
            sinks.abort()


class _CaseLog:
    """Logging state of one case: its entity root, settled shape and tip history."""

    def __init__(self, rec, info: CaseInfo, name: str):
        import rerun as rr

        self.rec, self.info, self.root, self.name = rec, info, f"/{name}", name
        self.frames, self.tips, self.styled = 0, [], set()
        self.track = SurfaceTrack(info)
        plots = f"{self.root}/plots"
        # Series names start with the case (the comparison tab overlays cases). The
        # paper's points 2-5 get their own entity; the blueprint hides the candidate sites.
        point = np.asarray(paper_point_of_site(info))
        self.points = np.flatnonzero(point)
        sites = [f"{name} {n} ({x * 1e3:.1f} mm)"
                 for n, x in zip(info.site_labels, info.site_x)]
        points = [f"{name} point {point[i]} ({info.site_x[i] * 1e3:.1f} mm)"
                  for i in self.points]
        rec.log(f"{plots}/pressure_kpa", rr.SeriesLines(
            names=[f"{name} cavity {c}" for c in range(info.cavity_count)]), static=True)
        rec.log(f"{plots}/tip_mm", rr.SeriesLines(names=[f"{name} {a}" for a in "xyz"],
                                                  visible_series=[True, False, True]),
                static=True)
        for leaf in ("deflection_mm", "bend_deg"):
            rec.log(f"{plots}/{leaf}/sites", rr.SeriesLines(names=sites), static=True)
            if points:
                rec.log(f"{plots}/{leaf}/points", rr.SeriesLines(names=points), static=True)

    def add(self, frame: Frame) -> None:
        import rerun as rr

        info, rec, root = self.info, self.rec, self.root
        rec.set_time(TIMELINE, duration=float(frame.time))
        pts, disp = self.track.take(frame)
        self.track.box.include(np.asarray(frame.tip, np.float64)[None, :])
        rgb = (colour_map(disp, info.colour_scale()) * 255.0).astype(np.uint8)
        if self.frames == 0:
            rec.log(f"{root}/surface", rr.Mesh3D(
                vertex_positions=pts, triangle_indices=np.asarray(info.surface_faces, np.uint32),
                vertex_colors=rgb))
        else:
            rec.log(f"{root}/surface", rr.Mesh3D.from_fields(vertex_positions=pts,
                                                             vertex_colors=rgb))
        line = np.asarray(frame.bottom_line, dtype=np.float64)
        sites = sample_line(info.bottom_line_s, line, info.site_x)
        if self.frames == 0:
            labels = info.site_labels
            rec.log(f"{root}/sensors", rr.Points3D(sites, radii=1e-3, colors=(220, 30, 30),
                                                   labels=labels, show_labels=False))
        else:
            rec.log(f"{root}/sensors", rr.Points3D.from_fields(positions=sites))
        if frame.paper_points is not None:
            self._log_points("paper_points", np.asarray(frame.paper_points), 1.2e-3,
                             (30, 80, 230))
        tip = np.asarray(frame.tip, dtype=np.float64)
        self.tips.append(tip)
        self._log_points("tip", tip[None, :], 1.5e-3, (255, 140, 0))
        if self.frames < PATH_EVERY_LIMIT or self.frames % 10 == 0:
            self._log_path()
        self._log_plots(frame, tip)
        self.frames += 1

    def _log_points(self, leaf: str, pts: np.ndarray, radius: float, rgb) -> None:
        """Points3D with radius and colour logged once, positions every frame."""
        import rerun as rr

        if leaf not in self.styled:
            self.styled.add(leaf)
            self.rec.log(f"{self.root}/{leaf}", rr.Points3D(pts, radii=radius, colors=rgb))
        else:
            self.rec.log(f"{self.root}/{leaf}", rr.Points3D.from_fields(positions=pts))

    def _log_plots(self, frame: Frame, tip: np.ndarray) -> None:
        import rerun as rr

        rec, plots, info = self.rec, f"{self.root}/plots", self.info
        rec.log(f"{plots}/pressure_kpa", rr.Scalars(np.asarray(frame.pressure, np.float64) / 1e3))
        rec.log(f"{plots}/tip_mm", rr.Scalars((tip - info.settled_tip) * 1e3))
        signals = sensor_signals(info, frame)
        for leaf, values in (("deflection_mm", signals["deflection"] * 1e3),
                             ("bend_deg", np.degrees(signals["bend"]))):
            rec.log(f"{plots}/{leaf}/sites", rr.Scalars(values))
            if self.points.size:
                rec.log(f"{plots}/{leaf}/points", rr.Scalars(values[self.points]))
        for name, value in (frame.signals or {}).items():
            rec.log(f"{plots}/signals/{safe_name(name)}",
                    rr.Scalars(np.atleast_1d(np.asarray(value, np.float64))))

    def _log_path(self) -> None:
        import rerun as rr

        if len(self.tips) >= 2:
            self.rec.log(f"{self.root}/tip_path", rr.LineStrips3D(
                [np.asarray(self.tips)], radii=5e-4, colors=(255, 140, 0)))

    def finish(self) -> None:
        last = self.frames - 1
        if last >= PATH_EVERY_LIMIT and last % 10:
            self._log_path()


# --- Layout and cameras --------------------------------------------------------------------

EYE_FOV_Y_DEG = 55.0
"""Vertical field of view of rerun's 3D eye [deg] (the viewer's default, `Eye::DEFAULT_FOV_Y`)."""
EYE_MIN_ASPECT = 1.0
"""Narrowest width / height of a 3D panel the camera is framed for (the case tab's 3D
panel is about 1.1 in a 16:9 window)."""


def _eye_controls(frame: CaseFrame | None):
    """An orbiting eye that opens on ``frame`` (None: rerun's own choice)."""
    import rerun.blueprint as rrb

    if frame is None:
        return None
    position, target, up = frame_eye(frame, EYE_FOV_Y_DEG, EYE_MIN_ASPECT)
    return rrb.EyeControls3D(kind=rrb.Eye3DKind.Orbital, position=position.tolist(),
                             look_target=target.tolist(), eye_up=up.tolist())


def paper_point_of_site(info: CaseInfo) -> list[int]:
    """For each candidate site, the paper's point (2-5) it sits on, or 0.

    Sites are x_i = k + i (L - k) / (N + 1) (docs/method.md): two of them give the spacing
    and k, and the paper's points are x_j = k + (j - 1) (L - k) / 5.
    """
    x = np.asarray(info.site_x, np.float64)
    numbers = np.asarray(info.site_numbers if info.site_numbers is not None
                         else np.arange(1, len(x) + 1), np.float64)
    if len(x) < 2 or len(info.bottom_line_s) == 0:
        return [0] * len(x)
    step = (x[-1] - x[0]) / (numbers[-1] - numbers[0])
    k = x[0] - numbers[0] * step
    length = float(np.max(info.bottom_line_s))
    paper = k + np.arange(1, 5) * (length - k) / 5.0
    out = []
    for xi in x:
        hit = np.flatnonzero(np.abs(paper - xi) < 1e-6 * max(length, 1e-3))
        out.append(int(hit[0]) + 2 if hit.size else 0)
    return out


def run_blueprint(case_names: Sequence[str], frames: Mapping[str, CaseFrame] | None = None):
    """The layout of a run recording: a tab per case, its 3D view (camera framing the case's
    body) beside that case's own plots, and a tab comparing the cases."""
    import rerun.blueprint as rrb

    if not case_names:
        return rrb.Blueprint(rrb.Spatial3DView(name="finger", origin="/"),
                             collapse_panels=False)
    frames = frames or {}

    def case_tab(c):
        # The candidate sites stay in the view (listed in its entity tree), hidden.
        plots = [rrb.TimeSeriesView(name=f"{c}: {title}", origin=f"/{c}/plots/{leaf}",
                                    overrides={f"/{c}/plots/{leaf}/sites": rrb.EntityBehavior(
                                        visible=False)} if leaf in SENSOR_PLOTS else None)
                 for title, leaf in (("pressure [kPa]", "pressure_kpa"),
                                     ("tip x, z [mm]", "tip_mm"),
                                     ("deflection, points 2-5 [mm]", "deflection_mm"),
                                     ("bend, points 2-5 [deg]", "bend_deg"))]
        view = rrb.Spatial3DView(name=f"{c} 3D", origin=f"/{c}",
                                 contents=["+ $origin/**", "- $origin/plots/**"],
                                 eye_controls=_eye_controls(frames.get(c)))
        return rrb.Horizontal(view, rrb.Vertical(*plots), column_shares=[3, 2], name=c)

    tabs = [case_tab(c) for c in case_names]
    if len(case_names) > 1:
        tabs.append(rrb.Vertical(*[
            rrb.TimeSeriesView(name=f"every case: {title}", origin="/",
                               contents=[f"+ /{c}/plots/{leaf}" for c in case_names])
            for title, leaf in (("pressure [kPa]", "pressure_kpa"),
                                ("tip x, z [mm]", "tip_mm"))], name="compare cases"))
    return rrb.Blueprint(rrb.Tabs(*tabs), rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"),
                         rrb.TimePanel(state="collapsed"))


def export_run_rerun(cases, rrd_path=None, *, spawn: bool = False, connect: str | None = None,
                     frame_stride: int = 1) -> Path | None:
    """Log saved cases (:class:`~warpfinger.run.runs.Case`) into one recording; return the path."""
    from warpfinger.export.frames import case_frames, case_info

    infos = [case_info(c) for c in cases]
    with ExporterRerun(rrd_path, spawn=spawn, connect=connect, frame_stride=frame_stride,
                       case_names=[i.file_stem for i in infos]) as rrd:
        for case, info in zip(cases, infos):
            rrd.begin(info)
            for frame in case_frames(case):
                rrd.add_frame(frame)
            rrd.end()
    return rrd.path


# --- Sensor sweeps -----------------------------------------------------------------------

def log_sweep(rrd_path=None, *, sensor_counts, metrics: Mapping[str, Mapping[str, Sequence]],
              site_positions_m, chosen_sites: Mapping[str, Sequence[Sequence[int]]] | None = None,
              surface_points_m=None, surface_faces=None, site_labels: Sequence[str] | None = None,
              spawn: bool = False, connect: str | None = None,
              application_id: str = "warpfinger-sweep") -> Path | None:
    """Log a sensor-placement sweep: scores against sensor count, and the chosen sites.

    Everything is on the sequence timeline ``sensor_count``, so scrubbing it shows the
    sites each method chose for that many sensors on the finger, beside the score curves.

    Entities: ``/sweep/<metric>/<method>`` (Scalars, one point per sensor count),
    ``/sweep/finger/surface`` (Mesh3D, static, if given), ``/sweep/finger/candidates``
    (Points3D, static, grey) and ``/sweep/finger/chosen/<method>`` (Points3D per count).

    Args:
        rrd_path: The ``.rrd`` file to write (atomically), or ``None`` for a viewer only.
        sensor_counts: The sensor counts n swept, shape (n_counts,), ints >= 1.
        metrics: ``{method: {metric: values}}``, each values array aligned with
            ``sensor_counts`` (NaN: not evaluated), e.g.
            ``{"greedy": {"r2_z": [...], "rmse_mm": [...]}, "lasso": {...}}``. Metric
            names become plot titles; give units in them (``rmse_mm``).
        site_positions_m: Positions of the candidate sites [m], shape (S, 3) (rest or
            settled, finger frame).
        chosen_sites: ``{method: [sites for count 0, sites for count 1, ...]}``, each an
            index list into ``site_positions_m`` (or ``None``: not evaluated), aligned
            with ``sensor_counts``.
        surface_points_m: Finger surface vertices [m], shape (V, 3), to draw the sites on.
        surface_faces: Its triangles, shape (K, 3), with ``surface_points_m``.
        site_labels: A label per candidate site (default ``S1`` .. ``SS``).
        spawn: Start a viewer and stream to it.
        connect: Stream to a viewer at ``HOST:PORT`` or a ``rerun+http://`` URL.
        application_id: The rerun application id.

    Returns:
        The ``.rrd`` path, or ``None`` when only streaming to a viewer.

    Raises:
        ExportError: For arrays whose lengths disagree, site indices out of range, or a
            bad path / address.
    """
    import rerun as rr

    counts = np.asarray(sensor_counts)
    sites = np.asarray(site_positions_m, dtype=np.float64)
    _check_sweep(counts, metrics, sites, chosen_sites, surface_points_m, surface_faces)
    labels = list(site_labels) if site_labels is not None else [
        f"S{i + 1}" for i in range(len(sites))]
    metric_names = sorted({m for per in metrics.values() for m in per})
    body = surface_points_m if surface_points_m is not None else sites
    sinks = _Sinks(application_id, rrd_path, spawn, connect,
                   sweep_blueprint(metric_names, CaseFrame.of(np.asarray(body, np.float64))))
    rec = sinks.rec
    try:
        if surface_points_m is not None:
            rec.log("/sweep/finger/surface", rr.Mesh3D(
                vertex_positions=np.asarray(surface_points_m, np.float32),
                triangle_indices=np.asarray(surface_faces, np.uint32),
                albedo_factor=(200, 200, 200, 255)), static=True)
        rec.log("/sweep/finger/candidates", rr.Points3D(
            sites, radii=8e-4, colors=(150, 150, 150), labels=labels, show_labels=False),
            static=True)
        for method, per in metrics.items():
            for metric in per:
                rec.log(f"/sweep/{safe_name(metric)}/{safe_name(method)}",
                        rr.SeriesLines(names=[method]), static=True)
        palette = _palette(len(metrics) or 1)
        for i, n in enumerate(counts.tolist()):
            rec.set_time(SWEEP_TIMELINE, sequence=int(n))
            for j, (method, per) in enumerate(metrics.items()):
                for metric, values in per.items():
                    v = float(np.asarray(values, np.float64)[i])
                    if np.isfinite(v):
                        rec.log(f"/sweep/{safe_name(metric)}/{safe_name(method)}", rr.Scalars(v))
                if chosen_sites and method in chosen_sites \
                        and chosen_sites[method][i] is not None:
                    idx = np.asarray(chosen_sites[method][i], dtype=np.int64)
                    rec.log(f"/sweep/finger/chosen/{safe_name(method)}", rr.Points3D(
                        sites[idx], radii=2e-3, colors=palette[j],
                        labels=[labels[k] for k in idx]))
    except BaseException:
        sinks.abort()
        raise
    return sinks.close()


def log_sweep_result(rrd_path, result, case) -> Path:
    """Write a finished ``warpfinger sweep`` (a :class:`~warpfinger.study.sweep.SweepResult`) to
    an ``.rrd`` with :func:`log_sweep`, drawn on the settled shape of ``case``.

    Metrics, per protocol p and target t: ``<p>_r2_<t>`` (pooled R^2 [-]) and
    ``<p>_rmse_<t>_mm`` (pooled RMSE [mm]); a method's value is NaN at the counts it has
    no set for (the paper's points exist for k = 4 only). Sites: every candidate column
    at its settled position on the bottom centre line, labelled as in ``results.csv``.

    Args:
        rrd_path: The ``.rrd`` to write (atomically).
        result: The sweep's result.
        case: A :class:`~warpfinger.run.runs.Case` of the swept run (surface and bottom line).
    """
    from warpfinger.sensing.sensors import line_positions

    data = result.data
    counts = sorted({s.k for s in result.sets})
    counts = list(range(1, max(counts) + 1))
    scored = tuple(result.protocols) + (
        (result.select_by,) if result.select_by not in result.protocols else ())
    metrics, chosen = {}, {}
    for s in result.sets:
        per = metrics.setdefault(s.method, {})
        picks = chosen.setdefault(s.method, [None] * len(counts))
        picks[s.k - 1] = list(s.subset)
        for p in scored:
            for t, name in enumerate(data.target_names):
                for key, value in ((f"{p}_r2_{name}", s.scores[p].r2[0, t]),
                                   (f"{p}_rmse_{name}_mm", s.scores[p].rmse[0, t] * 1e3)):
                    per.setdefault(key, np.full(len(counts), np.nan))[s.k - 1] = value
    sites = line_positions(case["bottom_line_s_m"], case["settled_bottom_line_m"],
                           data.candidates.x)
    return log_sweep(rrd_path, sensor_counts=counts, metrics=metrics, site_positions_m=sites,
                     chosen_sites=chosen, surface_points_m=case["surface_points_m"][0],
                     surface_faces=case["surface_faces"],
                     site_labels=list(data.candidates.names))


def _check_sweep(counts, metrics, sites, chosen, surface, faces) -> None:
    n = len(counts)
    if counts.ndim != 1 or n == 0 or not np.issubdtype(counts.dtype, np.integer) \
            or counts.min() < 1:
        raise ExportError(f"log_sweep: sensor_counts must be a 1-D list of ints >= 1, "
                          f"got {counts.tolist()!r}")
    if sites.ndim != 2 or sites.shape[1] != 3:
        raise ExportError(f"log_sweep: site_positions_m must have shape (S, 3), got {sites.shape}")
    for method, per in metrics.items():
        for metric, values in per.items():
            if np.shape(values) != (n,):
                raise ExportError(f"log_sweep: metrics[{method!r}][{metric!r}] has shape "
                                  f"{np.shape(values)}, sensor_counts has ({n},)")
    for method, lists in (chosen or {}).items():
        if len(lists) != n:
            raise ExportError(f"log_sweep: chosen_sites[{method!r}] has {len(lists)} entries, "
                              f"sensor_counts has {n}")
        for entry in lists:
            if entry is None:
                continue
            idx = np.asarray(entry, dtype=np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= len(sites)):
                raise ExportError(f"log_sweep: chosen_sites[{method!r}] has site index "
                                  f"{idx.tolist()} outside 0..{len(sites) - 1}")
    if (surface is None) != (faces is None):
        raise ExportError("log_sweep: surface_points_m and surface_faces go together")


def _palette(count: int) -> list[tuple[int, int, int]]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10"]
    return [tuple(int(255 * c) for c in cmap(i % 10)[:3]) for i in range(count)]


def sweep_blueprint(metric_names: Sequence[str], frame: CaseFrame | None = None):
    """The layout of a sweep recording: the finger with the sites (its camera framing
    ``frame``) beside one plot per metric."""
    import rerun.blueprint as rrb

    plots = [rrb.TimeSeriesView(name=m, origin=f"/sweep/{safe_name(m)}") for m in metric_names]
    finger = rrb.Spatial3DView(name="chosen sites", origin="/sweep/finger",
                               eye_controls=_eye_controls(frame))
    if not plots:
        return rrb.Blueprint(finger)
    return rrb.Blueprint(rrb.Horizontal(finger, rrb.Vertical(*plots), column_shares=[3, 2]))
