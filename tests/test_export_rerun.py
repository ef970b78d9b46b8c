"""rerun export: the .rrd reads back with rerun's own reader and holds the npz data."""

from collections import defaultdict
import os
from pathlib import Path
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from export_fixtures import make_run

rr = pytest.importorskip("rerun")
from rerun.chunk import RrdReader  # noqa: E402

from warpfinger.export.frames import ExportError, case_frames, case_info  # noqa: E402
from warpfinger.export.rerun import (ExporterRerun, export_run_rerun, grpc_url,  # noqa: E402
                                     log_sweep)
from warpfinger.run.runs import load_run  # noqa: E402

ENTITY_LEAVES = {"surface", "sensors", "paper_points", "tip", "tip_path", "plots/pressure_kpa",
                 "plots/tip_mm", "plots/deflection_mm/sites", "plots/deflection_mm/points",
                 "plots/bend_deg/sites", "plots/bend_deg/points"}
PAPER_SITES = [4, 9, 14, 19]
"""Sites x_i = k + i (L - k) / 25: the paper's points 2-5 are sites i = 5, 10, 15, 20."""


def read_rrd(path, timeline="sim_time"):
    """{(entity, component): [(time or None, value), ...]} of the recording, time-sorted."""
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    rows = defaultdict(list)
    for chunk in reader.stream():
        batch = chunk.to_record_batch()
        names = batch.schema.names
        times = batch.column(timeline).to_pylist() if timeline in names else None
        for name in names:
            if ":" not in name:
                continue
            for i, value in enumerate(batch.column(name).to_pylist()):
                if value is not None:
                    t = None if times is None else _plain(times[i])
                    rows[(chunk.entity_path, name)].append((t, value))
    for key in rows:
        rows[key].sort(key=lambda tv: (tv[0] is not None, tv[0] or 0))
    return rows


def _plain(t):
    """A timeline value as read back: a duration in seconds, a sequence as an int."""
    return t.total_seconds() if hasattr(t, "total_seconds") else t


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return load_run(make_run(tmp_path_factory.mktemp("run")))


@pytest.fixture(scope="module")
def recording(run, tmp_path_factory):
    path = export_run_rerun(run, tmp_path_factory.mktemp("rrd") / "run.rrd")
    return path, read_rrd(path)


def test_one_recording_with_a_subtree_per_case(run, recording):
    path, rows = recording
    entities = {e for e, _ in rows if not e.startswith("/__")}
    expected = {f"/{c.name}/{leaf}" for c in run for leaf in ENTITY_LEAVES}
    assert entities == expected


def test_mesh_topology_logged_once_positions_every_frame(run, recording):
    _, rows = recording
    for case in run:
        frames = len(case.time)
        triangles = rows[(f"/{case.name}/surface", "Mesh3D:triangle_indices")]
        assert len(triangles) == 1
        np.testing.assert_array_equal(np.array(triangles[0][1]), case["surface_faces"])
        positions = rows[(f"/{case.name}/surface", "Mesh3D:vertex_positions")]
        assert len(positions) == frames
        np.testing.assert_allclose([t for t, _ in positions], case.time, atol=1e-9)
        for f in (0, 5):
            np.testing.assert_array_equal(np.array(positions[f][1], dtype=np.float32),
                                          case["surface_points_m"][f])


def test_scalar_series_match_the_case(run, recording):
    _, rows = recording
    case = next(c for c in run if c.name == "p19kPa")
    pressure = rows[("/p19kPa/plots/pressure_kpa", "Scalars:scalars")]
    assert len(pressure) == len(case.time)
    np.testing.assert_allclose([v[0] for _, v in pressure], case["pressure_pa"][:, 0] / 1e3)
    tip = np.array([v for _, v in rows[("/p19kPa/plots/tip_mm", "Scalars:scalars")]])
    np.testing.assert_allclose(tip, case.tip_displacement * 1e3, atol=1e-9)
    deflection = np.array([v for _, v in rows[("/p19kPa/plots/deflection_mm/sites",
                                                 "Scalars:scalars")]])
    assert deflection.shape == (len(case.time), 20)
    points = np.array([v for _, v in rows[("/p19kPa/plots/deflection_mm/points",
                                             "Scalars:scalars")]])
    np.testing.assert_array_equal(points, deflection[:, PAPER_SITES])
    # The fixture bends the bottom line as an arc: site z = -R (1 - cos(kappa (x - k))).
    info = case_info(case)
    from export_fixtures import FREE_BEND_RAD, coarse_finger

    geo = coarse_finger()[0].geometry
    kappa = FREE_BEND_RAD / (geo.length - geo.fixed_length)
    z = -(1.0 - np.cos(kappa * (info.site_x - geo.fixed_length))) / kappa
    # bottom line sampled every 1 mm: chord error <= kappa h^2 / 8 ~ 2e-6 m
    np.testing.assert_allclose(deflection[4] / 1e3, z, atol=5e-6)
    names = rows[("/p19kPa/plots/deflection_mm/sites", "SeriesLines:names")]
    assert len(names) == 1 and names[0][0] is None  # static, once


def test_bend_series_is_the_end_tangent_bend_of_sensors_py(run, recording):
    # The bend plot is warpfinger.sensing.sensors' bend: the change of the angle between the
    # bottom line's tangents at the sensor's two ends, theta(x + l/2) - theta(x - l/2).
    from export_fixtures import FREE_BEND_RAD, coarse_finger

    from warpfinger.sensing.sensors import sensor_signals as read

    _, rows = recording
    case = next(c for c in run if c.name == "p19kPa")
    info = case_info(case)
    bend = np.radians([v for _, v in rows[("/p19kPa/plots/bend_deg/sites", "Scalars:scalars")]])
    expect = read(case["bottom_line_s_m"], case["bottom_line_m"], case["settled_bottom_line_m"],
                  info.site_x, "bend", info.sensor_length)
    np.testing.assert_allclose(bend, expect, rtol=1e-12, atol=1e-15)
    # Closed form on the fixture's arc (theta = -kappa (s - k) beyond the clamp edge k):
    # a sensor wholly on the arc bends by -kappa l. The chord angle would give half that.
    # Tangents come from centred differences on the 1 mm samples, exact in direction on a
    # circle; interpolating between samples errs by about (kappa h)^3 / 6 < 1e-5 rad.
    geo = coarse_finger()[0].geometry
    fraction = case["pressure_pa"][4, 0] / 19e3
    kappa = fraction * FREE_BEND_RAD / (geo.length - geo.fixed_length)
    half, h = 0.5 * info.sensor_length, 1e-3
    on_arc = (info.site_x - half >= geo.fixed_length + 2 * h) & (
        info.site_x + half <= geo.length - 2 * h)
    assert on_arc.sum() >= 10
    np.testing.assert_allclose(bend[4, on_arc], -kappa * info.sensor_length, atol=1e-5)


def test_tip_path_is_a_line_strip_of_the_tip(run, recording):
    _, rows = recording
    case = next(c for c in run if c.name == "p19kPa")
    strips = rows[("/p19kPa/tip_path", "LineStrips3D:strips")]
    np.testing.assert_allclose(np.array(strips[-1][1][0]), case["tip_m"], atol=1e-7)
    sites = rows[("/p19kPa/sensors", "Points3D:positions")]
    assert len(sites) == len(case.time) and len(sites[0][1]) == 20
    assert len(rows[("/p19kPa/sensors", "Points3D:labels")]) == 1


def read_blueprint(path):
    """{entity: {component: value}} of the recording's one blueprint (the last value)."""
    reader = RrdReader(path)
    assert len(reader.blueprints()) == 1
    out = defaultdict(dict)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                values = [v for v in batch.column(name).to_pylist() if v is not None]
                if values:
                    out[chunk.entity_path][name] = values[-1]
    return out


def blueprint_tabs(bp):
    """{tab name: (3D view entity, [time-series view entities])} of the root Tabs."""
    import uuid

    root = uuid.UUID(bytes=bytes(bp["/viewport"]["ViewportBlueprint:root_container"][0]))
    tabs = {}
    for child in bp[f"/container/{root}"]["ContainerBlueprint:contents"]:
        tab = bp[f"/{child}"]
        views, stack = [], list(tab["ContainerBlueprint:contents"])
        while stack:
            item = stack.pop(0)
            if item.startswith("container/"):
                stack += bp[f"/{item}"]["ContainerBlueprint:contents"]
            else:
                views.append(f"/{item}")
        three = [v for v in views if bp[v]["ViewBlueprint:class_identifier"] == ["3D"]]
        series = [v for v in views if bp[v]["ViewBlueprint:class_identifier"] == ["TimeSeries"]]
        tabs[tab["ContainerBlueprint:display_name"][0]] = (three, series)
    return tabs


def in_view(points, position, target, eye_up, fov_y_deg, aspect):
    """Where each point lands in a pinhole view, as fractions of the half field: (n, 2).

    forward f = (target - eye) / |.|, right = f x up / |.|, up' = right x f; a point p at
    depth (p - eye) . f > 0 is in the field when |(p - eye) . right| / depth <= aspect
    tan(fov_y / 2) and |(p - eye) . up'| / depth <= tan(fov_y / 2).
    """
    f = np.subtract(target, position)
    f /= np.linalg.norm(f)
    right = np.cross(f, eye_up)
    right /= np.linalg.norm(right)
    up = np.cross(right, f)
    rel = np.asarray(points) - position
    depth = rel @ f
    assert np.all(depth > 0)
    ty = np.tan(np.radians(fov_y_deg) / 2)
    return np.column_stack([(rel @ right) / depth / (aspect * ty), (rel @ up) / depth / ty])


def box_corners(lo, hi):
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                     for z in (lo[2], hi[2])])


def test_blueprint_has_a_tab_per_case_and_a_comparison(run, recording):
    path, _ = recording
    bp = read_blueprint(path)
    tabs = blueprint_tabs(bp)
    assert list(tabs) == [c.name for c in run] + ["compare cases"]
    for case in run:
        three, series = tabs[case.name]
        assert len(three) == 1 and bp[three[0]]["ViewBlueprint:space_origin"] == [f"/{case.name}"]
        # The case's plots hold that case's entities only: origin under /<case>/plots and
        # a query relative to it.
        origins = sorted(bp[v]["ViewBlueprint:space_origin"][0] for v in series)
        assert origins == sorted(f"/{case.name}/plots/{leaf}" for leaf in
                                 ("pressure_kpa", "tip_mm", "deflection_mm", "bend_deg"))
        for v in series:
            assert bp[f"{v}/ViewContents"]["ViewContents:query"] == ["$origin/**"]
    _, compare = tabs["compare cases"]
    queries = [q for v in compare for q in bp[f"{v}/ViewContents"]["ViewContents:query"]]
    assert {f"+ /{c.name}/plots/tip_mm" for c in run} <= set(queries)


def test_each_case_camera_frames_the_settled_finger_and_its_motion(run, recording):
    from warpfinger.export.rerun import EYE_FOV_Y_DEG, EYE_MIN_ASPECT

    path, _ = recording
    bp = read_blueprint(path)
    tabs = blueprint_tabs(bp)
    for case in run:
        eye = bp[f"{tabs[case.name][0][0]}/EyeControls3D"]
        position, target = np.array(eye["EyeControls3D:position"][0]), \
            np.array(eye["EyeControls3D:look_target"][0])
        up = np.array(eye["EyeControls3D:eye_up"][0])
        settled = np.asarray(case["surface_points_m"][0], np.float64)
        lo, hi = settled.min(axis=0), settled.max(axis=0)
        # float32 storage: 1e-7 m.
        assert np.all(target >= lo - 1e-7) and np.all(target <= hi + 1e-7)
        # rerun's eye: a 55 deg vertical field (Eye::DEFAULT_FOV_Y); framed for panels at
        # least EYE_MIN_ASPECT wide per unit height. Every corner of the settled box, and
        # every tip position of the case, inside the field (fraction <= 1).
        assert EYE_FOV_Y_DEG == 55.0
        corners = in_view(box_corners(lo, hi), position, target, up, EYE_FOV_Y_DEG,
                          EYE_MIN_ASPECT)
        assert np.abs(corners).max() <= 1.0 + 1e-5
        tips = in_view(case["tip_m"], position, target, up, EYE_FOV_Y_DEG, EYE_MIN_ASPECT)
        assert np.abs(tips).max() <= 1.0 + 1e-5
        # ... and not from afar: the box fills a good part of the view (the distance is
        # EYE_MARGIN = 1.1 times the least that frames the case's motion).
        assert np.abs(corners).max() >= 0.5


def test_sensor_plots_show_the_paper_points_and_hide_the_other_sites(run, recording):
    path, rows = recording
    bp = read_blueprint(path)
    tabs = blueprint_tabs(bp)
    for case in run:
        for leaf in ("deflection_mm", "bend_deg"):
            names = rows[(f"/{case.name}/plots/{leaf}/points", "SeriesLines:names")][0][1]
            assert names == [f"{case.name} point {j} ({(0.012 + (j - 1) * 0.0212) * 1e3:.1f} mm)"
                             for j in (2, 3, 4, 5)]
            assert len(rows[(f"/{case.name}/plots/{leaf}/sites",
                             "SeriesLines:names")][0][1]) == 20
            # The case tab's view of this plot hides the candidate sites' entity.
            view = next(v for v in tabs[case.name][1]
                        if bp[v]["ViewBlueprint:space_origin"] == [f"/{case.name}/plots/{leaf}"])
            override = f"{view}/ViewContents/overrides/{case.name}/plots/{leaf}/sites/visualizers"
            assert bp[override]["EntityBehavior:visible"] == [False]
        tip = rows[(f"/{case.name}/plots/tip_mm", "SeriesLines:visible_series")][0][1]
        assert tip == [True, False, True]


def test_a_live_viewer_layout_is_replaced_by_the_framed_one(run, tmp_path):
    # Streaming (simulate --rrd) knows the cases' motion only at the end: the file gets
    # one blueprint, written at close, with the cameras.
    with ExporterRerun(tmp_path / "s.rrd", case_names=[c.name for c in run]) as rrd:
        for case in run:
            rrd.begin(case_info(case))
            for frame in case_frames(case):
                rrd.add_frame(frame)
            rrd.end()
    bp = read_blueprint(tmp_path / "s.rrd")
    tabs = blueprint_tabs(bp)
    assert all(f"{tabs[c.name][0][0]}/EyeControls3D" in bp for c in run)


def test_frame_stride(run, tmp_path):
    path = export_run_rerun(run, tmp_path / "thin.rrd", frame_stride=4)
    rows = read_rrd(path)
    case = run[0]
    kept = case.time[::4]
    positions = rows[(f"/{case.name}/surface", "Mesh3D:vertex_positions")]
    np.testing.assert_allclose([t for t, _ in positions], kept, atol=1e-9)
    assert len(rows[(f"/{case.name}/surface", "Mesh3D:triangle_indices")]) == 1


def test_interrupted_export_leaves_no_file(run, tmp_path):
    case = run[0]
    with pytest.raises(KeyboardInterrupt):
        with ExporterRerun(tmp_path / "cut.rrd") as rrd:
            rrd.begin(case_info(case))
            for i, frame in enumerate(case_frames(case)):
                if i == 3:
                    raise KeyboardInterrupt
                rrd.add_frame(frame)
    assert list(tmp_path.iterdir()) == []


def test_bad_arguments_give_one_message(tmp_path):
    with pytest.raises(ExportError, match="must end in .rrd"):
        ExporterRerun(tmp_path / "run.txt")
    with pytest.raises(ExportError, match="needs --rrd FILE, --spawn or --connect"):
        ExporterRerun(None)
    with pytest.raises(ExportError, match="at most one"):
        ExporterRerun(None, spawn=True, connect="127.0.0.1:9876")
    with pytest.raises(ExportError, match="expected HOST:PORT"):
        grpc_url("localhost")
    assert grpc_url("10.0.0.2:9000") == "rerun+http://10.0.0.2:9000/proxy"
    assert grpc_url("rerun+http://h:1/proxy") == "rerun+http://h:1/proxy"
    port = _free_port()
    with pytest.raises(ExportError, match=f"no rerun viewer at 127.0.0.1:{port}"):
        ExporterRerun(tmp_path / "x.rrd", connect=f"127.0.0.1:{port}")
    assert list(tmp_path.iterdir()) == []


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _rerun_cli():
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() else shutil.which("rerun")


@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
@pytest.mark.skipif(_rerun_cli() is None, reason="no rerun executable")
def test_connect_streams_to_a_live_viewer_server(run, tmp_path):
    # `rerun --port P --save FILE` is a headless gRPC server that records what it receives.
    port, received = _free_port(), tmp_path / "received.rrd"
    proc = subprocess.Popen([_rerun_cli(), "--port", str(port), "--save", str(received)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        for _ in range(100):
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
                break
            except OSError:
                time.sleep(0.1)
        export_run_rerun(run[:1], None, connect=f"127.0.0.1:{port}")
        time.sleep(1.0)
    finally:
        os.killpg(proc.pid, signal.SIGINT)  # our own process group, by id
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    rows = read_rrd(received)
    name = run[0].name
    assert len(rows[(f"/{name}/surface", "Mesh3D:vertex_positions")]) == len(run[0].time)


# --- sweeps ---------------------------------------------------------------------------

def test_log_sweep_writes_scores_and_chosen_sites(run, tmp_path):
    case = run[0]
    info = case_info(case)
    sites = np.column_stack([info.site_x, np.full_like(info.site_x, 7.5e-3),
                             np.zeros_like(info.site_x)])
    counts = [1, 2, 3, 4]
    metrics = {"greedy": {"r2_z": [0.5, 0.9, 0.97, 0.99], "rmse_mm": [4.0, 2.0, 1.0, 0.5]},
               "uniform": {"r2_z": [0.4, 0.8, np.nan, 0.98], "rmse_mm": [5.0, 3.0, 2.0, 1.0]}}
    chosen = {"greedy": [[19], [19, 4], [19, 4, 9], [19, 4, 9, 14]],
              "uniform": [[9], None, None, None]}
    path = log_sweep(tmp_path / "sweep.rrd", sensor_counts=counts, metrics=metrics,
                     site_positions_m=sites, chosen_sites=chosen,
                     surface_points_m=info.surface_rest, surface_faces=info.surface_faces)
    rows = read_rrd(path, timeline="sensor_count")
    r2 = rows[("/sweep/r2_z/greedy", "Scalars:scalars")]
    assert [t for t, _ in r2] == counts
    assert [v[0] for _, v in r2] == metrics["greedy"]["r2_z"]
    assert [t for t, _ in rows[("/sweep/r2_z/uniform", "Scalars:scalars")]] == [1, 2, 4]
    picked = rows[("/sweep/finger/chosen/greedy", "Points3D:positions")]
    assert [t for t, _ in picked] == counts
    np.testing.assert_allclose(np.array(picked[2][1]), sites[[19, 4, 9]], atol=1e-7)
    assert [t for t, _ in rows[("/sweep/finger/chosen/uniform", "Points3D:positions")]] == [1]
    assert len(rows[("/sweep/finger/surface", "Mesh3D:triangle_indices")]) == 1
    assert len(RrdReader(path).blueprints()) == 1


def test_log_sweep_rejects_misaligned_input(tmp_path):
    sites = np.zeros((5, 3))
    with pytest.raises(ExportError, match=r"metrics\['m'\]\['r2'\] has shape \(2,\)"):
        log_sweep(tmp_path / "s.rrd", sensor_counts=[1, 2, 3], metrics={"m": {"r2": [1, 2]}},
                  site_positions_m=sites)
    with pytest.raises(ExportError, match="outside 0..4"):
        log_sweep(tmp_path / "s.rrd", sensor_counts=[1], metrics={"m": {"r2": [1]}},
                  site_positions_m=sites, chosen_sites={"m": [[7]]})
    assert list(tmp_path.iterdir()) == []
