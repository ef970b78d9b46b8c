"""``warpfinger sweep``: the files it writes and what they say, and one-line errors."""

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

import synthetic_runs as sr
from warpfinger.cli import main


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("run")
    sr.write_finger_run(path)
    return path


@pytest.fixture(scope="module")
def swept(run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("sweep")
    assert main(["sweep", str(run_dir), "--out", str(out), "--quiet"]) == 0
    return out


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def test_results_csv_has_one_row_per_method_k_protocol_target(swept):
    rows = read_csv(swept / "results.csv")
    # 3 methods x k = 1..4, plus the paper's four points, x 3 protocols x 2 targets.
    assert len(rows) == (3 * 4 + 1) * 3 * 2
    keys = {(r["method"], r["k"], r["protocol"], r["target"]) for r in rows}
    assert len(keys) == len(rows)
    paper = [r for r in rows if r["method"] == "paper-points"]
    assert {r["sites"] for r in paper} == {"site05 site10 site15 site20"}
    assert {r["x_mm"] for r in paper} == {"33.2 54.4 75.6 96.8"}
    for r in rows:
        r2 = float(r["r2"])
        assert r2 <= 1.0 and float(r["rmse_mm"]) >= 0.0
        scored = [c for c in ("p04kPa", "p10kPa", "p19kPa", "random_s0") if r[f"r2:{c}"]]
        expect = {"paper": 4, "lopo": 3, "heldout-schedule": 1}[r["protocol"]]
        assert len(scored) == expect
        assert float(r["r2_worst_case"]) == min(float(r[f"r2:{c}"]) for c in scored)


def test_best_json_agrees_with_results_csv(run_dir, swept):
    best = json.loads((swept / "best.json").read_text())
    rows = read_csv(swept / "results.csv")
    b = best["best"]
    for protocol, scores in b["protocols"].items():
        for target, r2 in scores["r2"].items():
            (row,) = [r for r in rows if r["method"] == b["method"] and r["k"] == str(b["k"])
                      and r["protocol"] == protocol and r["target"] == target]
            assert row["sites"] == " ".join(b["sites"])
            assert float(row["r2"]) == pytest.approx(r2, rel=1e-9)
    assert best["select_by"] == "lopo" and best["target_r2"] == 0.99
    # The record names the command as it was given (here through main(argv), not sys.argv).
    assert best["command"] == f"warpfinger sweep {run_dir} --out {swept} --quiet"
    assert set(best["methods"]) == {"exhaustive", "greedy", "qr"}
    assert best["paper_points"]["sites"] == ["site05", "site10", "site15", "site20"]
    # The readout is usable: intercept plus one weight per sensor and target, in mm.
    weights = b["readout"]["weights_mm_per_m"]
    assert list(weights) == b["sites"] and set(b["readout"]["intercept_mm"]) == {"x", "z"}
    mk = best["methods"]["exhaustive"]["minimal_k"]["lopo"]
    assert mk is None or 1 <= mk <= 4


def test_figures_are_png_images(swept):
    import matplotlib.image as mpimg

    for name in ("r2_rmse_vs_k.png", "trajectory_best.png", "per_case_best.png"):
        path = swept / name
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        h, w = mpimg.imread(path).shape[:2]
        assert h > 300 and w > 300
    assert not list(swept.glob(".*.tmp"))                 # nothing half-written left


def test_readout_weights_reproduce_the_reported_fit(run_dir, swept):
    # The best.json readout (degree 1) applied to fresh sensor readings gives the scores
    # that results.csv reports for the held-out schedule.
    from warpfinger.sensing.readout import r2_score
    from warpfinger.run.runs import load_run
    from warpfinger.study.sweep import data_from_run

    best = json.loads((swept / "best.json").read_text())["best"]
    data = data_from_run(load_run(run_dir))
    cols = [data.candidates.names.index(s) for s in best["sites"]]
    ro = best["readout"]
    W = np.array([[ro["weights_mm_per_m"][s][t] for t in ("x", "z")] for s in best["sites"]])
    b = np.array([ro["intercept_mm"][t] for t in ("x", "z")])
    c = data.case_names.index("random_s0")
    pred = (data.signals[c][:, cols] @ W + b) / 1e3
    r2 = r2_score(data.targets[c], pred)
    reported = best["protocols"]["heldout-schedule"]["r2"]
    assert r2 == pytest.approx([reported["x"], reported["z"]], rel=1e-9)


def test_noise_flag_is_reproducible(run_dir, tmp_path):
    a, b, c = (tmp_path / n for n in "abc")
    common = ["--sensor", "bend", "--max-sensors", "2", "--method", "greedy", "--no-figures",
              "--quiet", "--noise-std", "0.05"]
    assert main(["sweep", str(run_dir), "--out", str(a), *common]) == 0
    assert main(["sweep", str(run_dir), "--out", str(b), *common]) == 0
    assert main(["sweep", str(run_dir), "--out", str(c), *common, "--seed", "9"]) == 0
    assert (a / "results.csv").read_text() == (b / "results.csv").read_text()
    assert (a / "results.csv").read_text() != (c / "results.csv").read_text()
    notes = json.loads((a / "best.json").read_text())["notes"]
    assert any("noise std" in n for n in notes) and any("site 1" in n for n in notes)


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "warpfinger", *args], capture_output=True,
                          text=True, timeout=120)


def test_bad_input_gives_one_line(tmp_path, run_dir):
    empty = tmp_path / "empty"
    empty.mkdir()
    mixed = tmp_path / "mixed"
    sr.write_finger_run(mixed, levels_kpa=(4.0, 10.0), random_seed=None)
    from warpfinger.run.schedule import PressurizeHoldRelease

    sched = PressurizeHoldRelease(level=19e3)
    sr.finger_case(mixed, "p19kPa", "level", sched, 1.5, level_pa=19e3, spacing=0.5e-3)
    cases = [
        ([str(empty)], "holds no case"),
        ([str(tmp_path / "nowhere")], "not found"),
        ([str(mixed)], "different bottom lines"),
        ([str(run_dir), "--method", "annealing"], "--method annealing: must be"),
        ([str(run_dir), "--max-sensors", "0"], "--max-sensors 0: must be >= 1"),
        ([str(run_dir), "--max-sensors", "25"], "max sensors 25"),
        ([str(run_dir), "--protocol", "lopo,cv"], "--protocol lopo,cv"),
        ([str(run_dir), "--noise-std", "-1"], "--noise-std -1.0: must be >= 0"),
        ([str(run_dir), "--sites-mm", "5,50"], "explicit sensor positions ['5'] mm"),
        ([str(run_dir), "--targets", "x,w"], "targets ['x', 'w']"),
    ]
    for args, fragment in cases:
        result = run_cli("sweep", *args, "--quiet", "--no-figures", "--out", str(tmp_path / "o"))
        assert result.returncode == 2, (args, result.stderr)
        lines = result.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("warpfinger: error:"), result.stderr
        assert fragment in lines[0], (fragment, lines[0])


# --- --rrd: the sweep as a rerun recording --------------------------------------------------

def test_rrd_holds_the_scores_and_chosen_sites_of_results_csv(run_dir, tmp_path):
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    from test_export_rerun import read_rrd
    from warpfinger.run.runs import load_run
    from warpfinger.sensing.sensors import line_positions
    from warpfinger.study.sweep import data_from_run

    out, rrd = tmp_path / "o", tmp_path / "deep" / "sweep.rrd"
    assert main(["sweep", str(run_dir), "--out", str(out), "--quiet", "--no-figures",
                 "--method", "greedy,qr", "--rrd", str(rrd)]) == 0
    rows = read_rrd(rrd, timeline="sensor_count")
    table = read_csv(out / "results.csv")
    # Every score in results.csv is the recording's value at its sensor count (k = 1..4),
    # for the pooled rows of each method, protocol and target.
    for r in table:
        if r["method"] not in ("greedy", "qr", "paper-points"):
            continue
        method, k = r["method"], int(r["k"])
        for metric, value in ((f"{r['protocol']}_r2_{r['target']}", float(r["r2"])),
                              (f"{r['protocol']}_rmse_{r['target']}_mm", float(r["rmse_mm"]))):
            series = dict(rows[(f"/sweep/{metric}/{method}",
                                "Scalars:scalars")])
            assert series[k][0] == pytest.approx(value, rel=1e-9, abs=1e-12), (metric, k)
    # The paper's points are scored at k = 4 only: one point per series, nothing else.
    paper = rows[("/sweep/lopo_r2_z/paper-points", "Scalars:scalars")]
    assert [t for t, _ in paper] == [4]
    # Chosen sites: the greedy set at each k, at the settled bottom line's positions.
    data = data_from_run(load_run(run_dir))
    case = load_run(run_dir)[0]
    picked = rows[("/sweep/finger/chosen/greedy", "Points3D:positions")]
    assert [t for t, _ in picked] == [1, 2, 3, 4]
    greedy4 = [r for r in table if r["method"] == "greedy" and r["k"] == "4"][0]["sites"]
    cols = [data.candidates.names.index(n) for n in greedy4.split()]
    expect = line_positions(case["bottom_line_s_m"], case["settled_bottom_line_m"],
                            data.candidates.x[cols])
    np.testing.assert_allclose(np.array(picked[-1][1]), expect, atol=1e-7)  # float32 storage
    assert len(RrdReader(rrd).blueprints()) == 1
    assert [p.name for p in rrd.parent.iterdir()] == ["sweep.rrd"]  # no temporary left


def test_rrd_bad_path_is_one_error_before_the_sweep(run_dir, tmp_path, capsys):
    a_file = tmp_path / "plain"
    a_file.write_text("x")
    (tmp_path / "folder.rrd").mkdir()
    cases = [(tmp_path / "sweep.txt", "must end in .rrd"),
             (tmp_path / "folder.rrd", "is a directory"),
             (a_file / "sweep.rrd", "is not a directory")]
    for path, fragment in cases:
        out = tmp_path / "out"
        assert main(["sweep", str(run_dir), "--out", str(out), "--quiet", "--no-figures",
                     "--rrd", str(path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("warpfinger: error: --rrd"), err
        assert fragment in err[0], (fragment, err[0])
        assert not out.exists()  # refused before anything was computed or written
