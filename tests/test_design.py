"""``warpfinger design``: a 2 x 2 study of wall thickness and bottom layer on the coarse mesh
with tiny schedules, run in this process (the reference, a module fixture) and on a
2-worker LocalCluster, also with a worker lost mid-design; resuming; bad input."""

import csv
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest

from warpfinger.cli import main
from warpfinger.run.runs import load_run
from warpfinger.study import design as design_module
from warpfinger.scene import load_scene
from warpfinger.study.design import (FAULT_ENV, DesignError, StudyOptions, base_tables, grid,
                                     latin_hypercube, parse_vary, plan_designs)
from warpfinger.study.design_cluster import check_versions

# Coarse mesh (1,302 nodes), 2 levels of 0.025 s and a 0.03 s random schedule up to 10 kPa
# at 400 frames/s (the sweep needs 10 frames a case): seconds a design, the plumbing not
# the physics.
TINY = ["--set", "mesh.min_layers=1", "--max-size-mm", "8",
        "--set", "pressure.levels_kpa=[4.0, 10.0]", "--set", "pressure.ramp_s=0.01",
        "--set", "pressure.hold_s=0.005", "--set", "pressure.release_s=0.01",
        "--set", "pressure.random.duration_s=0.03", "--set", "pressure.random.step_min_s=0.01",
        "--set", "pressure.random.step_max_s=0.015", "--set", "pressure.random.ramp_s=0.005",
        "--set", "pressure.random.level_max_kpa=10.0", "--set", "output.frame_rate_hz=400",
        "--max-sensors", "2", "--no-dashboard"]
GRID = ["--vary", "geometry.wall_mm=2,2.5", "--vary", "geometry.bottom_mm=2:3:2"]
IDS = ["d000", "d001", "d002", "d003"]


def design(out, *extra):
    return main(["design", "pneunet", *GRID, *TINY, "--out", str(out), *extra])


def rows(out):
    with open(out / "designs.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def simulated(out):
    """designs.csv without the wall time: everything a rerun anywhere must reproduce."""
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in rows(out)]


def assert_same_designs(out, reference):
    """The simulated numbers bit for bit; the held-out R^2 of the sweep's fits to 1e-4.

    The fits of these tiny schedules are ill-conditioned (R^2 below 0: a handful of frames
    of almost one shape), and an ill-conditioned least-squares solve turns the BLAS's
    rounding, which depends on the data's alignment in memory, into 5e-6 of R^2 (measured:
    the same design in two processes); 1e-4 is twenty times that and far below any
    difference between designs (0.1 or more)."""
    a, b = simulated(out), simulated(reference)
    assert [r["id"] for r in a] == [r["id"] for r in b]
    for ra, rb in zip(a, b):
        assert ra.keys() == rb.keys()
        for key in ra:
            if key.startswith("r2_heldout") and ra[key] and rb[key]:
                assert float(ra[key]) == pytest.approx(float(rb[key]), abs=1e-4), key
            else:
                assert ra[key] == rb[key], (ra["id"], key)


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    """The serial reference, in a fresh process as every Dask worker is: in this process,
    after the rest of the suite, design d003 came out different in its last bits (an effect
    of the process's history, not of where a design runs)."""
    out = tmp_path_factory.mktemp("design") / "serial"
    cmd = [sys.executable, "-m", "warpfinger", "design", "pneunet", *GRID, *TINY,
           "--out", str(out), "--workers", "0"]
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    return out


@pytest.fixture
def fresh_hash():
    """The client hashes the source anew, as a new command would (the source hash is kept
    per process, and this tree may change while the module runs)."""
    design_module.source_hash.cache_clear()
    yield
    design_module.source_hash.cache_clear()


def test_grid_gives_one_row_per_design_with_its_numbers_and_files(serial):
    table = rows(serial)
    assert [r["id"] for r in table] == IDS
    assert [(r["geometry.wall_mm"], r["geometry.bottom_mm"]) for r in table] == [
        ("2", "2.0"), ("2", "3.0"), ("2.5", "2.0"), ("2.5", "3.0")]
    for r in table:
        assert r["status"] == "ok" and r["message"] == ""
        assert int(r["node_count"]) > 1000 and int(r["tet_count"]) > 4000
        # More pressure, more motion: the 10 kPa peak exceeds the 4 kPa peak.
        assert float(r["peak_tip_mm:p10kPa"]) > float(r["peak_tip_mm:p04kPa"]) > 0
        assert float(r["peak_angle_deg:p10kPa"]) > float(r["peak_angle_deg:p04kPa"]) > 0
        for k in (1, 2):
            sites = [float(x) for x in r[f"sites_mm_k{k}"].split()]
            assert len(sites) == k and all(12 < x < 118 for x in sites)
            assert float(r[f"r2_heldout_k{k}"]) <= 1
        reached = [k for k in (1, 2) if float(r[f"r2_heldout_k{k}"]) >= 0.99]
        assert r["min_k"] == (str(reached[0]) if reached else "none up to 2")
        cases = load_run(serial / "designs" / r["id"] / "run")
        assert sorted(c.name for c in cases) == ["p04kPa", "p10kPa", "random_s0"]
        sweep = json.loads((serial / "designs" / r["id"] / "sweep" / "best.json").read_text())
        assert "heldout-schedule" in sweep["protocols"]
    # A thinner wall bends further at the same pressure.
    assert float(table[0]["peak_tip_mm:p10kPa"]) > float(table[2]["peak_tip_mm:p10kPa"])


def test_best_json_names_the_best_design_per_k_and_the_report_its_figures(serial):
    best = json.loads((serial / "best.json").read_text())
    table = rows(serial)
    for k in (1, 2):
        top = max(table, key=lambda r: float(r[f"r2_heldout_k{k}"]))
        assert best["k"][str(k)]["id"] == top["id"]
        assert best["k"][str(k)]["r2_heldout"] == float(top[f"r2_heldout_k{k}"])
    assert best["counts"] == {"ok": 4, "invalid": 0, "failed": 0}
    text = (serial / "report.md").read_text()
    for name in ("r2_vs_k.png", "front.png", "effects.png"):
        assert (serial / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({name})" in text
    assert all(r["id"] in text for r in table)


def test_two_workers_give_the_serial_numbers_bit_for_bit(serial, tmp_path, capsys,
                                                          fresh_hash):
    assert design(tmp_path / "dask", "--workers", "2", "--no-figures") == 0
    assert_same_designs(tmp_path / "dask", serial)
    err = capsys.readouterr().err
    assert "local cluster of 2 worker(s)" in err and "4/4 done" in err and "running" in err


def test_a_worker_lost_mid_design_is_run_again_and_nothing_is_lost(serial, tmp_path,
                                                                   monkeypatch, fresh_hash):
    # The worker that starts d001 exits (os._exit) once; the scheduler runs d001 again.
    marker = tmp_path / "fired"
    monkeypatch.setenv(FAULT_ENV, f"d001:{marker}")
    assert design(tmp_path / "dask", "--workers", "2", "--no-figures") == 0
    assert marker.exists()
    assert_same_designs(tmp_path / "dask", serial)
    assert sorted(p.name for p in (tmp_path / "dask" / "designs" / "d001").rglob("*")
                  if p.name.startswith(".")) == []   # no temporary file left behind
    for i in IDS:
        assert json.loads((tmp_path / "dask" / "designs" / i / "design.json").read_text()
                          )["status"] == "ok"


def test_rerun_after_an_interruption_redoes_only_what_was_unfinished(serial, tmp_path,
                                                                      monkeypatch):
    out = tmp_path / "resumed"
    shutil.copytree(serial, out)
    # As a study stopped while d002's files were being written and before d003 began:
    # d002 has files but no design.json (plus a temporary file), d003 nothing.
    (out / "designs" / "d002" / "design.json").unlink()
    (out / "designs" / "d002" / ".design.json.x1y2").write_text("{")
    shutil.rmtree(out / "designs" / "d003")
    # The source the reference ran with (this tree may have changed since).
    stored = json.loads((out / "designs" / "d000" / "design.json").read_text())["source_hash"]
    monkeypatch.setattr(design_module, "source_hash", lambda: stored)
    ran = []
    real = design_module.run_design
    monkeypatch.setattr(design_module, "run_design", lambda task: ran.append(task["id"])
                        or real(task))
    assert design(out, "--workers", "0") == 0
    assert ran == ["d002", "d003"]
    assert_same_designs(out, serial)
    assert json.loads((out / "best.json").read_text())["skipped"] == ["d000", "d001"]
    # Other sweep options change every design's results: nothing is reused.
    ran.clear()
    assert main(["design", "pneunet", *GRID[:2], *TINY, "--out", str(out), "--workers", "0",
                 "--max-sensors", "1", "--no-figures"]) == 0
    assert ran == ["d000", "d001"]


def test_a_wall_too_thick_for_the_width_is_recorded_invalid(tmp_path):
    out = tmp_path / "invalid"
    assert main(["design", "pneunet", "--vary", "geometry.wall_mm=8", *TINY, "--out", str(out),
                 "--workers", "0"]) == 0
    (row,) = rows(out)
    assert row["status"] == "invalid" and "[geometry] wall_mm = 8.0" in row["message"]
    assert row["node_count"] == "" and row["min_k"] == ""
    assert json.loads((out / "best.json").read_text())["counts"]["invalid"] == 1


def test_a_design_past_its_timeout_is_failed_and_the_study_goes_on(tmp_path):
    out = tmp_path / "timeout"
    assert main(["design", "pneunet", "--vary", "geometry.wall_mm=8,2", *TINY, "--out",
                 str(out), "--workers", "0", "--timeout-s", "2", "--no-figures"]) == 0
    first, second = rows(out)
    assert first["status"] == "invalid"
    assert second["status"] == "failed" and "timed out after 2 s" in second["message"]


@pytest.mark.parametrize("vary, fragment", [
    ("geometry.bogus_mm=1,2", "unknown key 'geometry.bogus_mm'"),
    ("nosuch.key=1", "unknown key 'nosuch.key'"),
    ("geometry.wall_mm=1.5,,2", "an empty value"),
    ("geometry.wall_mm=a,b", "is a number in the scene"),
    ("geometry.wall_mm=2:x:3", "'x' is not a number"),
    ("geometry.wall_mm=2:4:1.5", "is not a whole number"),
    ("geometry.wall_mm=2:4", "a grid needs the count"),
    ("geometry.wall_mm=4:2:3", "empty range"),
    ("geometry.wall_mm=2:4:0", "empty range"),
    ("geometry.wall_mm", "expected KEY=V1,V2"),
    ("solver.kind=1:2:2", "a range needs a numeric key"),
    ("geometry=1,2", "unknown key"),
    ("pressure.random=1,2", "is a table"),
    ("pressure.levels_kpa=4,10", "is an array in the scene"),
    ("pressure.levels_kpa=[[4, 10], 5]", "one array per design"),
    ("pressure.levels_kpa=[[4, 10], []]", "each array non-empty"),
    ("pressure.levels_kpa=[[4, 10], [4, 10]]", "listed twice"),
    ("pressure.levels_kpa=[[4, 10], [4, 10", "not a TOML array of arrays"),
    ("pressure.levels_kpa=[[4, \"a\"]]", "holds numbers in the scene"),
    ("geometry.wall_mm=[[1.5], [2]]", "not an array"),
])
def test_bad_vary_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, vary, fragment):
    out = tmp_path / "o"
    assert main(["design", "pneunet", "--vary", vary, "--out", str(out), "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warpfinger: error:") and err.count("\n") == 1 and fragment in err
    assert not out.exists()


def test_a_list_valued_key_takes_one_array_per_design():
    _, _, text, base = base_tables("pneunet", [])
    axis = parse_vary("pressure.levels_kpa=[[4, 10], [5.5, 12, 19]]", base)
    assert axis.grid_values() == ([4, 10], [5.5, 12, 19])
    designs = plan_designs(text, grid([axis]), StudyOptions())
    assert [d.overrides[-1] for d in designs] == ["pressure.levels_kpa=[4, 10]",
                                                  "pressure.levels_kpa=[5.5, 12, 19]"]
    scene = load_scene("pneunet", list(designs[1].overrides))
    assert scene.pressure.levels == pytest.approx([5.5e3, 12e3, 19e3])


def test_latin_hypercube_puts_one_sample_in_every_stratum():
    _, _, _, base = base_tables("pneunet", [])
    axes = [parse_vary("geometry.wall_mm=1.5:2.5", base),
            parse_vary("geometry.bottom_mm=2:4", base)]
    points = latin_hypercube(axes, 7, seed=3)
    for axis, lo, hi in ((axes[0], 1.5, 2.5), (axes[1], 2.0, 4.0)):
        u = np.array([(p[axis.key] - lo) / (hi - lo) for p in points])
        assert sorted(np.floor(u * 7).astype(int)) == list(range(7))
    assert latin_hypercube(axes, 7, seed=3) == points != latin_hypercube(axes, 7, seed=4)
    assert parse_vary("geometry.bottom_mm=2:4:3", base).grid_values() == (2.0, 3.0, 4.0)


def test_workers_of_another_source_are_refused():
    class Client:
        closed = False

        def run(self, fn):
            return {"tcp://a:1": design_module.source_hash(), "tcp://b:2": "0" * 64}

        def close(self):
            self.closed = True

    client = Client()
    with pytest.raises(DesignError, match="worker tcp://b:2 runs other warpfinger source"):
        check_versions(client)
    assert client.closed


def test_scratch_of_a_killed_worker_is_swept_and_a_live_one_kept(tmp_path):
    """A worker killed mid-design leaves its TemporaryDirectory; the next design on that
    host removes the folders whose process is gone and keeps those of live processes."""
    import subprocess
    import sys

    from warpfinger.study.design import SCRATCH_PREFIX, sweep_stale_scratch

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        dead_dir = tmp_path / f"{SCRATCH_PREFIX}{gone.pid}-abc"
        live_dir = tmp_path / f"{SCRATCH_PREFIX}{live.pid}-def"
        for d in (dead_dir, live_dir):
            (d / "run").mkdir(parents=True)
            (d / "run" / "case.npz").write_bytes(b"partial")
        other = tmp_path / "unrelated"
        other.mkdir()
        assert sweep_stale_scratch(tmp_path) == [dead_dir]
        assert not dead_dir.exists() and live_dir.exists() and other.exists()
    finally:
        live.kill()
        live.wait()
