"""What a viewer opens on: the camera rule shared by rerun and USD, the sweep recording's
camera, and tools/render_viewer.py (its local server; the picture itself where Chromium
and Playwright are installed, which warpfinger does not require)."""

import importlib.util
import shutil
import urllib.request
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from warpfinger.export.camera import CaseFrame, frame_eye

ROOT = Path(__file__).resolve().parents[1]


def load_tool():
    spec = importlib.util.spec_from_file_location("render_viewer",
                                                  ROOT / "tools" / "render_viewer.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_frame_eye_distance_of_a_cube_seen_square_on():
    # A cube of half side a, looked at along -y with a field of half angle alpha both ways:
    # the near face's corners (depth d - a, offsets a) bound it, a / (d - a) = tan(alpha),
    # so d = a / tan(alpha) + a; the eye sits margin * d from the centre.
    a, fov, margin = 0.05, 40.0, 1.1
    frame = CaseFrame.of(np.array([[-a, -a, -a], [a, a, a]]))
    eye, target, up = frame_eye(frame, fov, 1.0, direction=(0.0, -1.0, 0.0), margin=margin)
    np.testing.assert_allclose(target, 0.0, atol=1e-15)
    d = a / np.tan(np.radians(fov / 2)) + a
    np.testing.assert_allclose(eye, [0.0, -margin * d, 0.0], rtol=1e-12)
    np.testing.assert_array_equal(up, [0.0, 0.0, 1.0])


def test_frame_eye_keeps_the_target_on_the_settled_body_and_frames_the_motion():
    rng = np.random.default_rng(3)
    settled = rng.uniform([0, 0, 0], [0.118, 0.015, 0.026], (200, 3))
    frame = CaseFrame.of(settled)
    frame.include(np.array([[0.06, 0.0075, -0.07]]))     # a tip curled far below
    for fov, aspect in ((55.0, 1.0), (27.0, 1.5)):
        eye, target, _ = frame_eye(frame, fov, aspect)
        assert np.all(target >= settled.min(axis=0)) and np.all(target <= settled.max(axis=0))
        # The view's axes from the eye alone: forward to the target, right = forward x z.
        forward = (target - eye) / np.linalg.norm(target - eye)
        right = np.cross(forward, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, forward)
        rel = frame.corners() - eye
        depth = rel @ forward
        ty = np.tan(np.radians(fov) / 2)
        assert np.all(depth > 0)
        assert np.all(np.abs(rel @ right) / depth <= aspect * ty * (1 + 1e-12))
        assert np.all(np.abs(rel @ up) / depth <= ty * (1 + 1e-12))


def test_sweep_recording_camera_frames_the_finger(tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from warpfinger.export.rerun import EYE_FOV_Y_DEG, EYE_MIN_ASPECT, log_sweep

    surface = np.array([[x, y, z] for x in (0, 0.118) for y in (0, 0.015) for z in (0, 0.026)])
    sites = np.column_stack([np.linspace(0.02, 0.1, 5), np.full(5, 0.0075), np.zeros(5)])
    path = log_sweep(tmp_path / "sweep.rrd", sensor_counts=[1], metrics={"m": {"r2": [0.9]}},
                     site_positions_m=sites, surface_points_m=surface,
                     surface_faces=np.array([[0, 1, 2]]))
    reader = RrdReader(path)
    eye = defaultdict(dict)
    for chunk in reader.stream(store=reader.blueprints()[0]):
        if chunk.entity_path.endswith("/EyeControls3D"):
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if name.startswith("EyeControls3D:"):
                    eye[name] = np.array(batch.column(name).to_pylist()[0][0])
    expect = frame_eye(CaseFrame.of(surface), EYE_FOV_Y_DEG, EYE_MIN_ASPECT)
    np.testing.assert_allclose(eye["EyeControls3D:position"], expect[0], atol=1e-7)
    np.testing.assert_allclose(eye["EyeControls3D:look_target"], expect[1], atol=1e-7)


def test_render_tool_serves_the_recording_with_cors(tmp_path):
    tool = load_tool()
    rrd = tmp_path / "a run.rrd"
    rrd.write_bytes(b"RRF2 test bytes")
    server, url = tool.serve_file(rrd)
    try:
        with urllib.request.urlopen(url, timeout=10) as response:
            assert response.read() == b"RRF2 test bytes"
            assert response.headers["Access-Control-Allow-Origin"] == "*"
    finally:
        server.shutdown()
    for flag in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                 "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"):
        assert flag in tool.CHROMIUM_FLAGS


@pytest.mark.slow
def test_render_tool_writes_a_picture_of_the_viewer(tmp_path):
    # Only where the extras are installed (Chromium, Playwright): not warpfinger's
    # dependencies, so CI skips this.
    pytest.importorskip("playwright")
    pytest.importorskip("rerun")
    if shutil.which("chromium") is None:
        pytest.skip("no chromium")
    from PIL import Image

    from export_fixtures import make_run
    from warpfinger.export.rerun import export_run_rerun
    from warpfinger.run.runs import load_run

    rrd = export_run_rerun(load_run(make_run(tmp_path / "run")), tmp_path / "run.rrd")
    out = tmp_path / "viewer.png"
    assert load_tool().main([str(rrd), "--out", str(out), "--width", "800", "--height",
                             "500", "--min-wait-s", "8"]) == 0
    image = np.asarray(Image.open(out).convert("L"), np.float64)
    assert image.shape == (500, 800)
    # Not a blank page: the viewer drew panels and a coloured body.
    assert image.std() > 10
