"""``warpfinger simulate`` into a run folder that already holds cases: an interrupted run
resumes with the very files an uninterrupted one writes, ``--force`` redoes, and a case
file of another scene stops the run before anything is overwritten.

Coarse default finger (8 mm grid), 0.02 s per case (3 frames), two pressure levels.
"""

import json
from pathlib import Path
import shutil

from unittest.mock import ANY

import numpy as np
import pytest

from warpfinger.cli import main
import warpfinger.run.simulate as simulate_module
from warpfinger.run.runs import FORMAT_VERSION, load_run

ARGS = ["simulate", "pneunet", "--max-size-mm", "8", "--duration-s", "0.02",
        "--pressure-kpa", "4", "10", "--jobs", "1"]
CASES = ("p04kPa", "p10kPa")


def simulate_into(out: Path, *extra) -> int:
    return main([*ARGS, "--out", str(out), *extra])


def count_runs(monkeypatch) -> list:
    """Names of the cases ``CaseRunner.run`` simulates from now on (it still runs them)."""
    names, real = [], simulate_module.CaseRunner.run

    def spy(self, spec):
        names.append(spec.name)
        return real(self, spec)

    monkeypatch.setattr(simulate_module.CaseRunner, "run", spy)
    return names


def error_lines(err: str) -> list[str]:
    return [line for line in err.splitlines() if line.startswith("warpfinger: error:")]


def snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.fixture(scope="module")
def whole(tmp_path_factory):
    """A run that was never interrupted."""
    out = tmp_path_factory.mktemp("whole")
    assert simulate_into(out) == 0
    return out


@pytest.fixture(scope="module")
def resumed(tmp_path_factory):
    """A run stopped (Ctrl-C) right after its first case was written (case file and
    summary), then run again; (folder, cases the second run simulated, what it said about
    the cases it skipped)."""
    import io

    out = tmp_path_factory.mktemp("resumed")
    mp = pytest.MonkeyPatch()
    real_write = simulate_module.write_summary

    def write_then_interrupt(*args, **kwargs):
        real_write(*args, **kwargs)
        raise KeyboardInterrupt

    try:
        mp.setattr(simulate_module, "write_summary", write_then_interrupt)
        assert simulate_into(out) == 130           # main's status for an interrupt
        assert sorted(p.name for p in out.glob("*.npz")) == ["p04kPa.npz"]
        mp.undo()
        simulated = count_runs(mp)
        err, real_reused = io.StringIO(), simulate_module._reused_cases

        def said(runner, cases, out_dir, force, stream):
            assert stream is not None            # the command's stderr
            return real_reused(runner, cases, out_dir, force, err)

        mp.setattr(simulate_module, "_reused_cases", said)
        assert simulate_into(out) == 0
        return out, list(simulated), err.getvalue()
    finally:
        mp.undo()


@pytest.mark.slow
def test_resume_simulates_only_the_unfinished_case(resumed):
    _, simulated, err = resumed
    assert simulated == ["p10kPa"]
    skipped = [line for line in err.splitlines() if "skipped" in line]
    assert len(skipped) == 1 and skipped[0].startswith("p04kPa: finished in ")
    assert "--force" in skipped[0]


@pytest.mark.slow
def test_resumed_files_equal_the_uninterrupted_run(resumed, whole):
    # Each case starts from the settled state, which every run computes the same way
    # (the same float64 solve on the same mesh), and steps deterministically from it:
    # resuming must change nothing, to the bit.
    out, _, _ = resumed
    a, b = load_run(whole), load_run(out)
    assert [c.name for c in a] == [c.name for c in b] == list(CASES)
    for ca, cb in zip(a, b):
        assert set(ca.arrays) == set(cb.arrays)
        for key in ca.arrays:
            np.testing.assert_array_equal(ca[key], cb[key], err_msg=f"{ca.name}: {key}")
        assert int(cb["format_version"]) == FORMAT_VERSION


@pytest.mark.slow
def test_summary_lists_every_case_after_resuming(resumed, whole):
    out, _, _ = resumed
    summary = json.loads((out / "summary.json").read_text())
    reference = json.loads((whole / "summary.json").read_text())
    assert summary["format_version"] == FORMAT_VERSION
    assert list(summary["cases"]) == list(reference["cases"]) == list(CASES)
    for name in CASES:
        got, ref = summary["cases"][name], reference["cases"][name]
        # Read back from the case file (the skipped one) or from the run: the same results.
        assert got["frames"] == ref["frames"] == 3 and got["complete"]
        assert got["final_tip_displacement_mm"] == ref["final_tip_displacement_mm"]
        assert got["peak_tip_displacement_mm"] == ref["peak_tip_displacement_mm"]
        assert got["level"] == ref["level"]
    # The skipped case keeps the statistics of the run that simulated it.
    assert summary["cases"]["p04kPa"]["steps"] == reference["cases"]["p04kPa"]["steps"]


@pytest.mark.slow
def test_a_finished_run_simulates_nothing_and_force_redoes_it(whole, tmp_path, monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(whole, out)
    (out / "summary.json").unlink()      # lost: the cases are still listed, from their files
    before = snapshot(out)
    simulated = count_runs(monkeypatch)
    # Stand-in for the physics once the counting is done: --force must hand the cases to
    # the runner again, and write what it returns.
    replayed = []

    def replay(runner, cases, client, stream):
        from warpfinger.run.runs import load_case

        for spec in cases:
            replayed.append(spec.name)
            case = load_case(whole / f"{spec.name}.npz")
            arrays = {k: v for k, v in case.arrays.items() if k != "format_version"}
            stats = json.loads((whole / "summary.json").read_text())["cases"][spec.name]
            stats = {k: stats[k] for k in ("steps", "wall_s", "equilibrium")}
            yield spec, {"arrays": arrays, "stats": stats, "failure": None}

    assert simulate_into(out) == 0
    assert simulated == [] and snapshot(out) == before | {"summary.json": ANY}
    listed = json.loads((out / "summary.json").read_text())["cases"]
    assert list(listed) == list(CASES) and all(listed[n]["frames"] == 3 for n in CASES)
    monkeypatch.setattr(simulate_module, "_case_results", replay)
    stamp = {n: (out / f"{n}.npz").stat().st_mtime_ns for n in CASES}
    assert simulate_into(out, "--force") == 0
    assert replayed == list(CASES)
    for old, new in zip(load_run(whole), load_run(out)):
        assert (out / f"{new.name}.npz").stat().st_mtime_ns > stamp[new.name]   # rewritten
        for key in old.arrays:
            np.testing.assert_array_equal(old[key], new[key], err_msg=key)


@pytest.mark.slow
def test_case_file_of_another_scene_stops_before_anything_is_written(whole, tmp_path,
                                                                      capsys, monkeypatch):
    out = tmp_path / "run"
    shutil.copytree(whole, out)
    before = snapshot(out)
    simulated = count_runs(monkeypatch)
    for extra in ([], ["--force"]):
        rc = simulate_into(out, "--set", "material.density_kg_m3=1100", *extra)
        err = capsys.readouterr().err
        assert rc == 2
        (line,) = error_lines(err)
        assert str(out / "p04kPa.npz") in line and "another scene" in line
        assert "material.density_kg_m3" in line
    assert simulated == []
    assert snapshot(out) == before
