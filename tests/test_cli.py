"""The ``warpfinger`` command: summaries, files, and one-line errors with exit status 2."""

import json
import subprocess
import sys

import numpy as np
import pytest

from warpfinger.cli import main


def run_cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "warpfinger", *args], capture_output=True,
                          text=True, timeout=120, cwd=cwd)


def test_mesh_json_summary(capsys):
    assert main(["mesh", "pneunet", "--json", "--max-size-mm", "6"]) == 0
    s = json.loads(capsys.readouterr().out)
    required = {"node_count", "tet_count", "solid_volume_mm3", "cavity_volume_mm3",
                "pressure_face_count", "fixed_node_count", "chamber_count", "cavity_count",
                "min_tet_volume_mm3"}
    assert required <= set(s)
    # docs/geometry.md volumes hold at any resolution.
    assert s["solid_volume_mm3"] == pytest.approx(28899.0, rel=1e-10)
    assert s["cavity_volume_mm3"] == pytest.approx(13521.0, rel=1e-10)
    assert s["max_size_mm"] == 6.0


def test_mesh_npz_arrays(tmp_path, capsys):
    out = tmp_path / "finger.npz"
    assert main(["mesh", "pneunet", "--set", "mesh.max_size_mm=6", "--out", str(out)]) == 0
    assert "wrote" in capsys.readouterr().out
    with np.load(out) as data:
        for key in ("points", "tets", "surface_faces", "pressure_faces", "pressure_face_cavity",
                    "fixed_nodes"):
            assert key in data, key
        assert data["points"].dtype == np.float64
        assert data["points"][:, 0].max() == pytest.approx(0.118)   # metres
        assert data["pressure_faces"].shape[0] == data["pressure_face_cavity"].shape[0]


def test_mesh_vtu_opens(tmp_path):
    import meshio

    out = tmp_path / "finger.vtu"
    assert main(["mesh", "cantilever", "--max-size-mm", "5", "--out", str(out)]) == 0
    m = meshio.read(str(out))
    assert "tetra" in m.cells_dict and m.points.shape[1] == 3


@pytest.mark.parametrize("args,fragment", [
    (["mesh", "pneunet", "--set", "geometry.pathway_width_mm=12"], "pathway_width_mm = 12"),
    (["mesh", "pneunet", "--max-size-mm", "-1"], "max_size_mm = -1.0: must be > 0"),
    (["mesh", "nowhere"], "scene 'nowhere' not found"),
    (["mesh", "pneunet", "--out", "x.stl"], "--out x.stl: the extension must be"),
    (["simulate", "cantilever", "--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"],
     "--scheduler and --jobs"),
    (["simulate", "cantilever", "--max-size-mm", "20", "--duration-s", "0.01",
      "--scheduler", "tcp://127.0.0.1:1", "--out", "x.stl"], "cannot reach tcp://127.0.0.1:1"),
])
def test_errors_are_one_line(tmp_path, args, fragment):
    result = run_cli(*args, cwd=tmp_path)
    assert result.returncode == 2
    assert fragment in result.stderr
    assert "Traceback" not in result.stderr
    assert result.stderr.strip().count("\n") == 0
    assert not (tmp_path / "x.stl").exists()


def test_help_lists_commands():
    result = run_cli("--help")
    assert result.returncode == 0 and "mesh" in result.stdout


def test_warp_start_up_is_quiet_unless_verbose():
    """Warp's banner, module-load lines and the native CUDA-driver warning stay out of a
    command's output; ``--verbose`` shows the banner."""
    quiet = run_cli("mesh", "cantilever", "--max-size-mm", "20")
    assert quiet.returncode == 0, quiet.stderr
    assert "Warp" not in quiet.stdout + quiet.stderr
    loud = run_cli("mesh", "cantilever", "--max-size-mm", "20", "--verbose")
    assert loud.returncode == 0, loud.stderr
    assert "initialized" in loud.stdout + loud.stderr
