"""Measured-data loaders on small files the tests write: sensor CSV, DeepLabCut CSV (three
header rows, image y down), calibration, alignment in time, and a sweep over them."""

import math

import numpy as np
import pytest

from warpfinger.cli import main
from warpfinger.sensing.measured import (Calibration, MeasuredError, align, load_manifest,
                                 read_dlc_csv, read_sensor_csv, sweep_data)
from warpfinger.study.sweep import run_sweep

FPS, SENSOR_HZ, MM_PER_PX = 30.0, 300.0, 0.2
U0, V0 = 320.0, 40.0                     # tip pixel at rest: image x right, y down


def trajectory(t, amp_mm):
    """Finger-frame tip displacement (x, z) [mm]: curls (x shortens) as z swings."""
    z = amp_mm * np.sin(np.pi * t / 2.0) ** 2
    return -z ** 2 / 60.0, z


def write_sensors(path, duration, amp_mm, extra_rows=""):
    t = np.arange(int(duration * SENSOR_HZ) + 1) / SENSOR_HZ
    x, z = trajectory(t, amp_mm)
    rows = ["time_s,flex_a,flex_b,clock"] + [
        ",".join(repr(float(v)) for v in (ti, 0.05 * zi + 1.0, 0.3 * xi - 0.1 * zi, 2 * ti + 1))
        for ti, xi, zi in zip(t, x, z)]
    path.write_text("# bench recording\n" + "\n".join(rows) + "\n" + extra_rows)
    return path


def write_dlc(path, duration, amp_mm, low=(), parts=("tip",), individuals=False):
    """DeepLabCut CSV; finger x along image +y (down), finger z along image +x."""
    frames = np.arange(int(duration * FPS) + 1)
    x, z = trajectory(frames / FPS, amp_mm)
    head = ["scorer" + ",DLC_resnet50" * 3 * len(parts)]
    if individuals:
        head.append("individuals" + ",finger1" * 3 * len(parts))
    head.append("bodyparts" + "".join(f",{p},{p},{p}" for p in parts))
    head.append("coords" + ",x,y,likelihood" * len(parts))
    lines = []
    for f, xi, zi in zip(frames, x, z):
        lik = 0.3 if f in low else 0.99
        cells = [repr(float(U0 + zi / MM_PER_PX)), repr(float(V0 + xi / MM_PER_PX)), f"{lik}"]
        lines.append(f"{f}," + ",".join(cells * len(parts)))
    path.write_text("\n".join(head + lines) + "\n")
    return path


CALIB = Calibration(MM_PER_PX, x_axis="+y", z_axis="+x")


def test_sensor_csv_is_read_with_its_time_column(tmp_path):
    table = read_sensor_csv(write_sensors(tmp_path / "s.csv", 1.0, 10.0))
    assert table.names == ("flex_a", "flex_b", "clock")
    assert table.time[1] == pytest.approx(1 / SENSOR_HZ) and table.values.shape == (301, 3)


@pytest.mark.parametrize("text,fragment", [
    ("a,b\n1,2\n3,4\n", "no time column"),
    ("time_s,a\n0,1\n0,2\n", "line 3: time 0.0 does not increase"),
    ("time_s,a\n0,1\n1,x\n", "line 3: a 'x' is not a number"),
    ("time_s,a\n0,1\n1,2,3\n", "line 3: 3 columns"),
])
def test_sensor_csv_errors_name_the_line(tmp_path, text, fragment):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(MeasuredError, match=fragment):
        read_sensor_csv(path)


@pytest.mark.parametrize("individuals", [False, True])
def test_deeplabcut_csv_three_header_rows(tmp_path, individuals):
    track = read_dlc_csv(write_dlc(tmp_path / "t.csv", 1.0, 10.0, low={3},
                                   individuals=individuals))
    assert track.bodypart == "tip" and track.frame.tolist() == list(range(31))
    assert track.x[0] == pytest.approx(U0) and track.y[0] == pytest.approx(V0)
    assert track.likelihood[3] == 0.3 and track.likelihood[4] == 0.99


def test_deeplabcut_body_part_choice(tmp_path):
    path = write_dlc(tmp_path / "t.csv", 1.0, 10.0, parts=("base", "middle"))
    with pytest.raises(MeasuredError, match="several body parts"):
        read_dlc_csv(path)
    assert read_dlc_csv(path, "middle").bodypart == "middle"
    with pytest.raises(MeasuredError, match="no body part 'tip'"):
        read_dlc_csv(path, "tip")
    not_dlc = tmp_path / "n.csv"
    not_dlc.write_text("frame,x,y\n0,1,2\n")
    with pytest.raises(MeasuredError, match="not a DeepLabCut CSV"):
        read_dlc_csv(not_dlc)


def test_calibration_maps_image_axes_with_y_down():
    # A tip that moves 10 px down the image (+y) and 5 px left (-x):
    c = Calibration(0.5, x_axis="+y", z_axis="-x")
    assert (c.to_finger([-5.0], [10.0]) * 1e3)[0] == pytest.approx([5.0, 2.5])
    up = Calibration(0.5, x_axis="-y", z_axis="+x")
    assert (up.to_finger([-5.0], [10.0]) * 1e3)[0] == pytest.approx([-5.0, -2.5])
    two = Calibration.from_points([100, 100], [130, 140], 25.0, "+y", "+x")
    assert two.mm_per_px == pytest.approx(25.0 / 50.0)            # 3-4-5: 50 px apart
    with pytest.raises(MeasuredError, match="different image axes"):
        Calibration(0.5, x_axis="+y", z_axis="-y")
    with pytest.raises(MeasuredError, match="must be one of"):
        Calibration(0.5, x_axis="down", z_axis="+x")


def test_alignment_drops_frames_and_interpolates_sensors(tmp_path):
    table = read_sensor_csv(write_sensors(tmp_path / "s.csv", 2.0, 10.0))
    track = read_dlc_csv(write_dlc(tmp_path / "t.csv", 2.5, 10.0, low={5, 6, 40}))
    rec = align(table, track, CALIB, frame_rate_hz=FPS, min_likelihood=0.9,
                time_offset_s=0.0, name="p04kPa", level_pa=4e3)
    # 76 frames in 2.5 s; 3 below the likelihood threshold, 15 after the sensors end (2 s).
    assert rec.dropped == 3 + 15 and len(rec.time) == 76 - 18
    kept = np.setdiff1d(np.arange(61), [5, 6, 40])
    assert rec.time == pytest.approx(kept / FPS, rel=1e-12)
    # The clock column is linear in time, so interpolation is exact: 2 t + 1.
    assert rec.signals[:, 2] == pytest.approx(2 * rec.time + 1, rel=1e-12)
    x, z = trajectory(rec.time, 10.0)                              # rest is frame 0: zero
    assert rec.targets * 1e3 == pytest.approx(np.column_stack([x, z]), abs=1e-9)
    shifted = align(table, track, CALIB, frame_rate_hz=FPS, time_offset_s=-0.1)
    assert shifted.time[0] == pytest.approx(0.0) and shifted.signals[0, 2] == pytest.approx(1.0)
    with pytest.raises(MeasuredError, match="remain after dropping"):
        align(table, track, CALIB, frame_rate_hz=FPS, time_offset_s=10.0)


def write_manifest(tmp_path, levels=(4.0, 10.0, 19.0)):
    recs = []
    for lv in levels:
        write_sensors(tmp_path / f"p{lv:g}.csv", 2.0, 3.0 * lv)
        write_dlc(tmp_path / f"p{lv:g}DLC.csv", 2.0, 3.0 * lv, low={7})
        recs.append(f'[[recording]]\nname = "p{lv:02.0f}kPa"\nsensors_csv = "p{lv:g}.csv"\n'
                    f'tip_csv = "p{lv:g}DLC.csv"\nkind = "level"\nlevel_kpa = {lv}\n')
    write_sensors(tmp_path / "rand.csv", 2.0, 40.0)
    write_dlc(tmp_path / "randDLC.csv", 2.0, 40.0)
    recs.append('[[recording]]\nname = "random"\nsensors_csv = "rand.csv"\n'
                'tip_csv = "randDLC.csv"\nkind = "schedule"\n')
    path = tmp_path / "bench.toml"
    path.write_text(f'[video]\nframe_rate_hz = {FPS}\ncalibration_px = [[0, 0], [0, 100]]\n'
                    f'calibration_mm = {100 * MM_PER_PX}\nx_axis = "+y"\nz_axis = "+x"\n'
                    'min_likelihood = 0.9\n[sensors]\nunit = "V"\n\n' + "\n".join(recs))
    return path


def test_manifest_to_sweep_finds_the_sensors_that_carry_the_tip(tmp_path):
    recordings, x_mm, unit = load_manifest(write_manifest(tmp_path))
    assert [r.name for r in recordings] == ["p04kPa", "p10kPa", "p19kPa", "random"]
    assert unit == "V" and x_mm is None and all(r.dropped == 1 for r in recordings[:3])
    data = sweep_data(recordings, sensor_unit=unit)
    # flex_a = 0.05 z + 1 and flex_b = 0.3 x - 0.1 z: together they give x and z exactly
    # (sensor samples fall on the video frames, so interpolation adds nothing).
    res = run_sweep(data, max_k=2, methods=("exhaustive",), stream=None)
    k2 = next(s for s in res.sets if s.k == 2)
    assert [data.candidates.names[c] for c in k2.subset] == ["flex_a", "flex_b"]
    for p in res.protocols:
        assert np.all(1 - k2.scores[p].r2 <= 1e-9), p
    assert math.isnan(data.candidates.x[0])


def test_sweep_measured_command(tmp_path, capsys):
    manifest = write_manifest(tmp_path)
    assert main(["sweep-measured", str(manifest), "--max-sensors", "2", "--no-figures",
                 "--quiet"]) == 0
    out = tmp_path / "bench_sweep"
    assert (out / "results.csv").is_file() and (out / "best.json").is_file()
    assert "best: exhaustive k = 2 (flex_a, flex_b)" in capsys.readouterr().out
    manifest.write_text(manifest.read_text().replace('x_axis = "+y"\n', ""))
    assert main(["sweep-measured", str(manifest)]) == 2
    assert "[video] x_axis: missing key" in capsys.readouterr().err
