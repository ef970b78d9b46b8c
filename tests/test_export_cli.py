"""``warpfinger export``: files from a saved run, one clear message for bad arguments, no
partial file when interrupted; and the README picture script."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from export_fixtures import case_arrays, make_run

from warpfinger.cli import main

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("run"))


def test_export_writes_every_format(run_dir, tmp_path, capsys):
    rc = main(["export", str(run_dir), "--usd", str(tmp_path / "usd"), "--usd-format", "usda",
               "--rrd", str(tmp_path / "run.rrd"), "--vtk", str(tmp_path / "vtk"),
               "--frame-stride", "2"])
    assert rc == 0
    out = capsys.readouterr().out
    for path in (tmp_path / "usd" / "p04kPa.usda", tmp_path / "usd" / "p19kPa.usda",
                 tmp_path / "run.rrd", tmp_path / "vtk" / "p19kPa.pvd"):
        assert path.is_file() and f"wrote {path}" in out
    from pxr import Usd

    stage = Usd.Stage.Open(str(tmp_path / "usd" / "p19kPa.usda"))
    assert stage.GetTimeCodesPerSecond() == 50.0 and stage.GetEndTimeCode() == 5.0


def test_case_selection(run_dir, tmp_path):
    assert main(["export", str(run_dir), "--usd", str(tmp_path), "--case", "p19kPa"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p19kPa.usdc"]


@pytest.mark.parametrize("extra, message", [
    ([], "nothing to write: give --usd DIR, --rrd FILE, --vtk DIR, --spawn or --connect ADDR"),
    (["--usd-format", "usda"], "--usd-format usda: needs --usd DIR"),
    (["--usd", "U", "--frame-stride", "0"], "--frame-stride 0: must be a whole number >= 1"),
    (["--rrd", "run.txt"], "--rrd run.txt: the file name must end in .rrd"),
    (["--spawn", "--connect", "127.0.0.1:9876"], "--spawn and --connect: give at most one"),
    (["--connect", "nohost"], "--connect 'nohost': expected HOST:PORT"),
    (["--usd", "U", "--case", "p99kPa"], "--case p99kPa: not in the run (cases: p04kPa, p19kPa)"),
])
def test_bad_arguments_give_one_clear_message(run_dir, tmp_path, monkeypatch, capsys, extra,
                                              message):
    monkeypatch.chdir(tmp_path)
    assert main(["export", str(run_dir), *extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("warpfinger: error: ") and message in err[0]
    assert list(tmp_path.iterdir()) == []


def test_missing_run_and_file_in_the_way(tmp_path, run_dir, capsys):
    assert main(["export", str(tmp_path / "nope"), "--usd", str(tmp_path / "u")]) == 2
    assert "run directory" in capsys.readouterr().err
    (tmp_path / "taken").write_text("")
    assert main(["export", str(run_dir), "--vtk", str(tmp_path / "taken")]) == 2
    err = capsys.readouterr().err
    assert "--vtk" in err and "exists and is not a directory" in err


def test_vtk_needs_the_volume_arrays(tmp_path, capsys):
    arrays = case_arrays("p19kPa", frames=3)
    del arrays["node_points_m"]
    (tmp_path / "run").mkdir()
    np.savez(tmp_path / "run" / "p19kPa.npz", **arrays)
    assert main(["export", str(tmp_path / "run"), "--vtk", str(tmp_path / "vtk")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == ("warpfinger: error: --vtk: case p19kPa lacks node_points_m, rest_points_m, "
                   "tets or a readable scene_toml")


def test_interrupt_leaves_no_partial_file(run_dir, tmp_path, monkeypatch, capsys):
    from warpfinger.export import usd as export_usd

    calls = {"n": 0}
    original = export_usd.ExporterUSD.add_frame

    def add_then_interrupt(self, frame):
        calls["n"] += 1
        if calls["n"] == 15:  # in the second case, after the first was written
            raise KeyboardInterrupt
        original(self, frame)

    monkeypatch.setattr(export_usd.ExporterUSD, "add_frame", add_then_interrupt)
    rc = main(["export", str(run_dir), "--usd", str(tmp_path / "usd"),
               "--rrd", str(tmp_path / "run.rrd")])
    assert rc == 130
    assert sorted(p.name for p in (tmp_path / "usd").iterdir()) == ["p04kPa.usdc"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["usd"]  # no .rrd, no temp file


# --- tools/render_finger.py ----------------------------------------------------------

def _render_tool():
    spec = importlib.util.spec_from_file_location("render_finger",
                                                  ROOT / "tools" / "render_finger.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_render_finger_draws_the_peak_pressure_frame(run_dir, tmp_path, capsys):
    from matplotlib.image import imread

    from warpfinger.run.runs import load_case

    tool = _render_tool()
    case = load_case(run_dir / "p19kPa.npz")
    assert tool.peak_frame(case) == int(np.argmax(case["pressure_pa"][:, 0])) == 4
    out = tmp_path / "finger.png"
    assert tool.main([str(run_dir / "p19kPa.npz"), "--out", str(out), "--dpi", "60"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert imread(out)[..., :3].std() > 0.05  # not a blank canvas
    tri, disp = tool.outer_faces(case, 4)
    outer = case["surface_faces"][case["surface_face_cavity"] < 0]
    x = case["surface_points_m"].astype(np.float64) * 1e3
    np.testing.assert_array_equal(tri, x[4][outer])
    np.testing.assert_allclose(disp, np.linalg.norm(x[4] - x[0], axis=1)[outer].mean(axis=1))
    # the clamped end does not move, the tip end moves the most (the fixture's bend)
    assert disp[tri[:, :, 0].max(axis=1) < 12.0].max() < 0.2
    assert disp.max() == pytest.approx(np.linalg.norm(x[4] - x[0], axis=1).max(), rel=0.05)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["finger.png"]


def test_render_finger_rejects_a_bad_frame(run_dir, tmp_path, capsys):
    tool = _render_tool()
    rc = tool.main([str(run_dir / "p19kPa.npz"), "--out", str(tmp_path / "f.png"),
                    "--frame", "99"])
    assert rc == 2
    assert capsys.readouterr().err.strip() == ("render_finger: error: --frame 99: the case has "
                                               "frames 0..10")
