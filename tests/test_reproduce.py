"""``warpfinger reproduce --quick``: one coarse run of the paper's study (module fixture),
checked for what its report must say and for the physics behind it; reuse of finished
case files; one-line errors for bad options."""

import json
import math

import numpy as np
import pytest

from warpfinger.cli import main
from warpfinger.study.reproduce import (LEVELS_KPA, ReproduceError, StudyOptions, check_claims,
                                  run_study, study_scene)
from warpfinger.run.runs import load_case

SECTIONS = ("## Claims", "## Setup", "## Deformed shapes (paper Fig. 3d-f)",
            "## The tip from points 2-5 (paper Fig. 6 and 7)", "## Held out: the honest gap",
            "## Sensor count and placement (sweep)", "## Sensor noise",
            "## With bend-sensor substrates (paper finding 4)", "## Checks",
            "## Regenerating these numbers")
LEVELS = ("p04kPa", "p10kPa", "p19kPa")


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = tmp_path_factory.mktemp("reproduce")
    assert main(["reproduce", "--quick", "--out", str(out)]) == 0
    return out, json.loads((out / "study.json").read_text())


def _floats(node, path=""):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _floats(v, f"{path}.{k}")
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _floats(v, f"{path}[{i}]")
    elif isinstance(node, float):
        yield path, node


@pytest.mark.slow
def test_report_has_every_section_and_a_status_per_claim(study):
    out, summary = study
    text = (out / "report.md").read_text()
    positions = [text.index(s) for s in SECTIONS]
    assert positions == sorted(positions)
    ids = [c["id"] for c in summary["claims"]]
    assert ids == ["1", "3-z", "3-x", "5-lopo", "5-heldout-schedule", "2", "2-spacing", "3-bend",
                   "3-noise", "4"]
    for claim in summary["claims"] + summary["checks"]:
        assert claim["status"] in ("PASS", "FAIL", "N/A")
        assert f"| {claim['id']} | {claim['claim']} | {claim['measured']} |" in text
    # The substrate variant was not asked for: its claim says so instead of a status.
    assert summary["claims"][-1]["status"] == "N/A" and summary["substrate"] is None


@pytest.mark.slow
def test_every_number_is_finite(study):
    _, summary = study
    values = list(_floats(summary))
    assert len(values) > 500
    bad = [p for p, v in values if not math.isfinite(v)]
    assert not bad, bad[:5]


@pytest.mark.slow
def test_files_of_the_study(study):
    out, summary = study
    for name in ("fig3_deformed.png", "fig6_tip.png", "fig7_scores.png", "noise.png"):
        data = (out / "figures" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
        assert f"figures/{name}" in (out / "report.md").read_text()
    for case in summary["scene"]["cases"]:
        assert (out / "usd" / f"{case['name']}.usdc").read_bytes()[:8] == b"PXR-USDC"
        assert (out / "run" / f"{case['name']}.npz").is_file()
    for path in ("run.rrd", "sweep_deflection/sweep.rrd", "sweep_bend/best.json",
                 "sweep_deflection/results.csv", "sweep_bend/r2_rmse_vs_k.png"):
        assert (out / path).stat().st_size > 0, path
    assert not list(out.rglob("*.tmp")) and not list(out.rglob(".*"))


@pytest.mark.slow
def test_cases_reach_the_paper_pressures(study):
    out, summary = study
    for name, level in zip(LEVELS, LEVELS_KPA):
        case = load_case(out / "run" / f"{name}.npz")
        # Pressurise / hold / release: the hold frames carry exactly the level.
        assert summary["motion"][name]["peak_pressure_kpa"] == pytest.approx(level, rel=1e-12)
        assert case["pressure_pa"][0].max() == 0.0 and case["pressure_pa"][-1].max() == 0.0
    assert summary["motion"]["random_s0"]["peak_pressure_kpa"] <= 19.0 + 1e-9


@pytest.mark.slow
def test_tip_moves_toward_the_bottom_face_more_with_pressure(study):
    _, summary = study
    motion = summary["motion"]
    # Chambers on top inflate: the finger curls toward its flat bottom face (-z), and
    # more pressure bends it further (tip angle and displacement grow with pressure).
    assert all(motion[c]["mean_dz_while_pressurised_mm"] < 0 for c in LEVELS)
    angles = [motion[c]["peak_angle_deg"] for c in LEVELS]
    disp = [motion[c]["peak_displacement_mm"] for c in LEVELS]
    assert 0 < angles[0] < angles[1] < angles[2]
    assert 0 < disp[0] < disp[1] < disp[2]
    # No wall passes through its neighbour at the end of any case.
    assert all(motion[c]["pass_through_mm"] == 0.0 for c in motion)
    checks = {c["id"]: c["status"] for c in summary["checks"]}
    assert checks["motion-direction"] == checks["motion-peak_angle_deg"] == "PASS"


@pytest.mark.slow
def test_r2_stays_in_its_range(study):
    _, summary = study
    # In sample with an intercept, ridge has SSE <= SST (beta = 0 is a candidate), so
    # 0 <= R^2 <= 1; held out R^2 <= 1 only. Float rounding of the Gram-statistics SSE:
    # about 1e-12 relative.
    readouts = [summary["readouts"][k]["protocols"] for k in ("deflection", "bend")]
    sweeps = [item["protocols"] for sw in summary["sweeps"].values()
              for entry in sw["methods"].values() for item in entry["k"].values()]
    for protocols in readouts + sweeps:
        for protocol, scores in protocols.items():
            for case in scores["per_case"].values():
                for v in case["r2"].values():
                    assert v <= 1.0 + 1e-12
                    if protocol == "paper":
                        assert v >= -1e-9


@pytest.mark.slow
def test_adding_a_sensor_to_the_best_set_never_lowers_least_squares_r2(study):
    out, summary = study
    # Least squares projects y onto the span of [1, S]; adding a column c gives a larger
    # span, so SSE(S + c) <= SSE(S) and R^2 cannot fall (up to rounding, ~1e-12).
    from warpfinger.study.sweep import data_from_run

    cases = [load_case(out / "run" / f"{c['name']}.npz") for c in summary["scene"]["cases"]]
    data = data_from_run(cases, kind="deflection")
    pool = data.cases_of_kind("level")
    X = np.concatenate([data.signals[i] for i in pool])
    Y = np.concatenate([data.targets[i] for i in pool])

    def r2(cols):
        A = np.column_stack([np.ones(len(X)), X[:, cols]])
        resid = Y - A @ np.linalg.lstsq(A, Y, rcond=None)[0]
        return 1 - (resid ** 2).sum(axis=0) / ((Y - Y.mean(axis=0)) ** 2).sum(axis=0)

    names = list(data.candidates.names)
    sweep = summary["sweeps"]["deflection"]
    for k, item in sweep["methods"]["exhaustive"]["k"].items():
        best = sorted(names.index(s) for s in item["sites"])
        base = r2(best)
        assert np.all((0 <= base) & (base <= 1))
        for c in range(len(names)):
            if c not in best:
                assert np.all(r2(sorted(best + [c])) >= base - 1e-12), (k, names[c])
    assert sweep["nested_min_r2_gain"] >= -1e-9
    # R^2 against k under the selection protocol: k = 4 and 5 exist for every method.
    for method in ("exhaustive", "greedy", "qr"):
        assert sorted(sweep["methods"][method]["k"]) == ["1", "2", "3", "4", "5"]


@pytest.mark.slow
def test_claim_statuses_follow_their_numbers(study):
    _, summary = study
    claims = {c["id"]: c for c in summary["claims"]}
    per = summary["readouts"]["deflection"]["protocols"]["paper"]["per_case"]
    worst = min(per[c]["r2"]["z"] for c in LEVELS)
    assert claims["3-z"]["status"] == ("PASS" if worst > 0.99 else "FAIL")
    for c in LEVELS:
        assert f"{c} {per[c]['r2']['z']:.4f}" in claims["3-z"]["measured"]
    lopo = summary["readouts"]["deflection"]["protocols"]["lopo"]["r2"]["z"]
    assert claims["5-lopo"]["status"] == ("PASS" if lopo > 0.99 else "FAIL")
    kmin = summary["sweeps"]["deflection"]["methods"]["exhaustive"]["minimal_k"]["lopo"]
    assert claims["2"]["status"] == ("PASS" if kmin is not None and kmin <= 4 else "FAIL")
    # Recomputed from the public numbers, the claims come out the same.
    again = check_claims(summary, substrate_note=claims["4"]["measured"])
    assert again == summary["claims"]


@pytest.mark.slow
def test_noise_costs_r2_most_where_the_motion_is_smallest(study):
    _, summary = study
    rows = summary["noise"]
    clean = rows[0]
    assert clean["std_deg"] == 0 and clean["quantum_deg"] == 0
    # Independent Gaussian noise of std sigma on every sensor adds about sigma^2 |W|^2 to
    # the residual per frame, the same at every pressure, while SST grows with the motion
    # squared: the loss of R^2 is largest at 4 kPa and grows with sigma.
    stds = [r for r in rows if r["quantum_deg"] == 0]
    loss4 = [clean["paper"]["p04kPa"]["r2"]["z"] - r["paper"]["p04kPa"]["r2"]["z"] for r in stds]
    assert loss4[0] == 0 and all(np.diff(loss4) > 0)
    claim = next(c for c in summary["claims"] if c["id"] == "3-noise")
    assert claim["status"] == "PASS"


@pytest.mark.slow
def test_rerun_reuses_the_cases_and_gives_the_same_numbers(study):
    out, summary = study
    again = run_study(StudyOptions(out=out, quick=True, exports=False,
                                   command=summary["command"]), stream=None)
    assert sorted(again["scene"]["reused"]) == sorted(c["name"] for c in summary["scene"]["cases"])
    assert again["scene"]["simulated"] == []
    assert again["readouts"] == summary["readouts"] and again["noise"] == summary["noise"]
    assert again["claims"] == summary["claims"]


@pytest.mark.slow
def test_reuse_refuses_the_cases_of_another_scene(study, capsys):
    out, _ = study
    rc = main(["reproduce", "--quick", "--out", str(out), "--no-export",
               "--set", "output.bottom_line_spacing_mm=2"])
    err = capsys.readouterr().err
    assert rc == 2 and "simulated from another scene" in err
    assert "output.bottom_line_spacing_mm" in err


@pytest.mark.parametrize("argv, fragment", [
    (["--jobs", "0"], "--jobs 0: must be a positive whole number"),
    (["--set", "mesh.max_size_mm=-1"], "[mesh] max_size_mm"),
    (["--set", "bogus.key=1"], "[bogus]: unknown section"),
    (["--device", "cuda:9"], "device 'cuda:9' is not available"),
])
def test_bad_options_give_one_clear_error(tmp_path, capsys, argv, fragment):
    assert main(["reproduce", "--quick", "--out", str(tmp_path / "o"), *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("warpfinger: error:") and fragment in err
    assert not (tmp_path / "o" / "report.md").exists()


def test_out_must_be_a_folder(tmp_path, capsys):
    path = tmp_path / "file"
    path.write_text("x")
    assert main(["reproduce", "--quick", "--out", str(path)]) == 2
    assert "exists and is not a directory" in capsys.readouterr().err


def test_substrate_variant_is_the_same_scene_with_films(tmp_path):
    options = StudyOptions(out=tmp_path, quick=True)
    base, films = study_scene(options), study_scene(options, substrate=True)
    assert films.substrate.enabled and not base.substrate.enabled
    assert {k: v for k, v in films.data.items() if k != "substrate"} == base.data


def test_substrate_flag_without_a_substrate_model_says_so(tmp_path, monkeypatch):
    import warpfinger.scene as scene_module
    from warpfinger.errors import SceneError

    real = scene_module.load_scene

    def old_scenes(name, overrides=()):
        if any(o.startswith("substrate.") for o in overrides):
            raise SceneError("[substrate]: unknown section (allowed: geometry, mesh)")
        return real(name, overrides)

    monkeypatch.setattr(scene_module, "load_scene", old_scenes)
    with pytest.raises(ReproduceError, match=r"no \[substrate\] section"):
        run_study(StudyOptions(out=tmp_path, quick=True, substrate=True), stream=None)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_substrate_comparison_in_claims_and_report(study):
    import copy

    from warpfinger.study.report import report_markdown

    _, summary = study
    # A variant whose bottom face stretches half as much (what an inextensible film does):
    # claim 4 passes, and the report tabulates the change case by case.
    variant = copy.deepcopy({k: summary[k] for k in ("motion", "readouts", "sweeps", "noise")})
    for m in variant["motion"].values():
        m["peak_bottom_strain"] *= 0.5
    claim = check_claims(summary, variant)[-1]
    assert claim["id"] == "4" and claim["status"] == "PASS"
    stiffer = copy.deepcopy(variant)
    for m in stiffer["motion"].values():
        m["peak_bottom_strain"] *= 4.0
    assert check_claims(summary, stiffer)[-1]["status"] == "FAIL"
    text = report_markdown(dict(summary, substrate=variant,
                                claims=check_claims(summary, variant)))
    section = text.split("## With bend-sensor substrates (paper finding 4)")[1].split("## ")[0]
    for case in summary["motion"]:
        a = summary["motion"][case]["peak_bottom_strain"]
        assert f"| {case} |" in section and f"{a:.4f} -> {0.5 * a:.4f}" in section


class _ArcCase:
    """A finger whose bottom line is a circular arc of rest length L curling toward -z
    at constant curvature, its tip angle theta rising from 0 to ``theta_max`` under a
    pressure that rises with it, then held."""

    def __init__(self, theta_max: float, frames: int = 361, length: float = 0.1):
        self.length = length
        s = np.linspace(0.0, length, 201)
        theta = np.concatenate((np.linspace(0.0, theta_max, frames), [theta_max] * 20))
        kappa = np.maximum(theta / length, 1e-12)[:, None]
        line = np.zeros((theta.size, s.size, 3))
        line[:, :, 0] = np.sin(kappa * s) / kappa
        line[:, :, 2] = -(1.0 - np.cos(kappa * s)) / kappa
        self.arrays = {"bottom_line_s_m": s, "bottom_line_m": line,
                       "settled_bottom_line_m": line[0],
                       "pressure_pa": (1e3 * theta / theta_max)[:, None]}
        self.tip_displacement = line[:, -1] - line[0, -1]

    def __getitem__(self, key):
        return self.arrays[key]


def test_tip_motion_measures_how_far_a_curling_tip_turns_back():
    from warpfinger.study.reproduce import TURN_BACK, _turn_back_text, tip_motion

    # Tip of an arc of length L at angle t: z = -L (1 - cos t) / t, lowest where its
    # derivative vanishes, t sin t = 1 - cos t: t* = 2.3311 rad (133.6 deg). Curled to
    # 300 deg the tip has come back by L [(1 - cos t*) / t* - (1 - cos 300 deg) / 300 deg].
    # Frames 300/360 deg apart sample the minimum to 1/2 |z''| dt^2 < 1e-4 L
    # (|z''| < 0.5 L / rad^2 there).
    t_star = 2.3311
    assert t_star * math.sin(t_star) == pytest.approx(1.0 - math.cos(t_star), abs=1e-4)
    curl = _ArcCase(math.radians(300.0))
    m = tip_motion(curl, clamp_length=0.0)
    lo = (1.0 - math.cos(t_star)) / t_star
    t_end = math.radians(300.0)
    expected = curl.length * (lo - (1.0 - math.cos(t_end)) / t_end) * 1e3
    assert m["dz_turn_back_mm"] == pytest.approx(expected, abs=1e-4 * curl.length * 1e3)
    assert m["peak_angle_deg"] == pytest.approx(300.0, abs=0.5)
    # Below t* the tip only goes down: nothing turns back.
    bend = tip_motion(_ArcCase(math.radians(120.0)), clamp_length=0.0)
    assert bend["dz_turn_back_mm"] == pytest.approx(0.0, abs=1e-9)
    # The bend claim names the reversing case only.
    numbers = {"motion": {"p10kPa": bend, "p19kPa": m}}
    assert m["dz_turn_back_mm"] > TURN_BACK * m["peak_displacement_mm"]
    text = _turn_back_text(numbers, ["p10kPa", "p19kPa"])
    assert "p19kPa" in text and "p10kPa" not in text
    assert _turn_back_text({"motion": {"p10kPa": bend}}, ["p10kPa"]) == ""
