"""The run format's writer and reader (warpfinger.run.runs): versioned files, older files
still read, and one line with exit status 2, naming the file, for a damaged or foreign
file in a run folder, from ``sweep``, ``export`` and ``reproduce``; the atomic writes."""

import json
from pathlib import Path

import numpy as np
import pytest

import synthetic_runs as sr
from warpfinger.cli import main
from warpfinger.errors import WarpfingerError
from warpfinger.run.runs import (FORMAT_VERSION, RunError, load_case, load_run, load_summary,
                                 write_case, write_summary)


@pytest.fixture(scope="module")
def finger_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finger")
    sr.write_finger_run(out, levels_kpa=(4.0, 10.0), random_seed=None)
    return out


@pytest.fixture
def run_copy(finger_run, tmp_path):
    import shutil

    out = tmp_path / "run"
    shutil.copytree(finger_run, out)
    return out


def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def add_foreign_case(run_dir: Path) -> Path:
    """A case of the same finger with another density: another scene."""
    from warpfinger.run.schedule import PressurizeHoldRelease

    sched = PressurizeHoldRelease(level=19e3)
    return sr.finger_case(run_dir, "p19kPa", "level", sched, sched.duration_s, level_pa=19e3,
                          toml=sr.scene_toml("pneunet", ["material.density_kg_m3=1100"]))


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("warpfinger: error:")
    return lines[0]


COMMANDS = {
    "sweep": lambda run, tmp: ["sweep", str(run), "--out", str(tmp / "sweep"), "--quiet"],
    "export": lambda run, tmp: ["export", str(run), "--usd", str(tmp / "usd")],
}


# --- Writer and reader ------------------------------------------------------------------

def test_written_files_carry_the_format_version(finger_run, tmp_path):
    case = load_case(finger_run / "p04kPa.npz")
    assert "format_version" not in case.arrays           # an older file still reads
    arrays = {k: v for k, v in case.arrays.items()}
    path = write_case(tmp_path, arrays)
    again = load_case(path)
    assert int(again["format_version"]) == FORMAT_VERSION
    for key, value in arrays.items():
        np.testing.assert_array_equal(again[key], value, err_msg=key)
    write_summary(tmp_path, {"cases": {"p04kPa": {"frames": len(case.time)}}})
    assert load_summary(tmp_path)["format_version"] == FORMAT_VERSION


def test_a_newer_format_is_refused_by_name(finger_run, tmp_path):
    arrays = dict(load_case(finger_run / "p04kPa.npz").arrays,
                  format_version=np.int64(FORMAT_VERSION + 1))
    np.savez(tmp_path / "p04kPa.npz", **arrays)
    newer = FORMAT_VERSION + 1
    with pytest.raises(RunError, match=rf"p04kPa.npz.?: run format version {newer}, not one"):
        load_case(tmp_path / "p04kPa.npz")


def test_non_finite_arrays_are_never_written(finger_run, tmp_path):
    arrays = dict(load_case(finger_run / "p04kPa.npz").arrays)
    arrays["tip_m"] = arrays["tip_m"].copy()
    arrays["tip_m"][1, 2] = np.nan
    with pytest.raises(WarpfingerError, match="tip_m holds non-finite values"):
        write_case(tmp_path, arrays)
    assert list(tmp_path.iterdir()) == []                 # no temporary file either


@pytest.mark.parametrize("damage", ["truncated", "empty", "not a zip"])
def test_damaged_case_file_is_one_run_error(run_copy, damage):
    path = run_copy / "p10kPa.npz"
    if damage == "truncated":
        truncate(path)
    elif damage == "empty":
        path.write_bytes(b"")
    else:
        path.write_text("p10kPa\n")
    with pytest.raises(RunError, match=f"cannot read case file '{path}'"):
        load_run(run_copy)


# --- Commands ---------------------------------------------------------------------------

@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_truncated_case_file_stops_the_command(command, run_copy, tmp_path, capsys):
    truncate(run_copy / "p10kPa.npz")
    assert main(COMMANDS[command](run_copy, tmp_path)) == 2
    line = one_error_line(capsys)
    assert f"cannot read case file '{run_copy / 'p10kPa.npz'}'" in line
    assert not (tmp_path / "sweep").exists() and not (tmp_path / "usd").exists()


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_truncated_summary_stops_the_command(command, run_copy, tmp_path, capsys):
    path = run_copy / "summary.json"
    path.write_text(path.read_text()[:20])
    assert main(COMMANDS[command](run_copy, tmp_path)) == 2
    assert f"cannot read '{path}'" in one_error_line(capsys)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_case_of_another_scene_stops_the_command(command, run_copy, tmp_path, capsys):
    foreign = add_foreign_case(run_copy)
    assert main(COMMANDS[command](run_copy, tmp_path)) == 2
    line = one_error_line(capsys)
    assert f"{foreign} was simulated from another scene" in line
    assert "material.density_kg_m3 = 1100 there, 1070.0 here" in line


def test_reproduce_stops_on_a_damaged_or_foreign_case_file(tmp_path, capsys, monkeypatch):
    # The study checks its run folder before simulating anything: a damaged file and a
    # file of another scene (here the full finger, not --quick's) are named, nothing runs.
    import warpfinger.study.reproduce as reproduce

    def never(*args, **kwargs):
        raise AssertionError("simulated despite a bad run folder")

    monkeypatch.setattr(reproduce, "_simulate", never)
    run = tmp_path / "out" / "run"
    sr.write_finger_run(run, levels_kpa=(4.0,), random_seed=None)
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "out"), "--no-export"]) == 2
    line = one_error_line(capsys)
    assert f"{run / 'p04kPa.npz'} was simulated from another scene" in line
    assert "mesh.max_size_mm" in line
    truncate(run / "p04kPa.npz")
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "out"), "--no-export"]) == 2
    assert f"cannot read case file '{run / 'p04kPa.npz'}'" in one_error_line(capsys)
    assert not (tmp_path / "out" / "report.md").exists()


# --- Atomic writes ----------------------------------------------------------------------

def test_interrupted_write_keeps_the_old_file(tmp_path, monkeypatch):
    import warpfinger.run.atomic as atomic

    path = tmp_path / "summary.json"
    atomic.write_text(path, json.dumps({"cases": {}}))
    mode = path.stat().st_mode & 0o777
    with pytest.raises(KeyboardInterrupt):
        with atomic.atomic_write(path) as tmp:
            tmp.write_text("{\"cases\": {\"p04")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]
    assert json.loads(path.read_text()) == {"cases": {}}
    atomic.write_text(path, "{}")                      # a finished write replaces it whole
    assert path.read_text() == "{}" and path.stat().st_mode & 0o777 == mode


def test_one_atomic_helper_in_the_package():
    # Every file warpfinger writes goes through warpfinger.run.atomic: no other module
    # renames temporary files itself.
    root = Path(__file__).resolve().parents[1]
    offenders = [str(p.relative_to(root)) for p in sorted((root / "warpfinger").rglob("*.py"))
                 if p.name != "atomic.py" and ("os.replace(" in p.read_text()
                                               or "mkstemp(" in p.read_text())]
    assert offenders == []
