"""Scene loading: units to SI, overrides, and one clear error for every broken rule."""

import math

from hypothesis import HealthCheck, given, settings, strategies as st
import pytest

from conftest import builtin_tables
from warpfinger.errors import SceneError
from warpfinger.scene import apply_override, dump_toml, load_scene, scene_from_dict


def test_default_finger_in_si():
    s = load_scene("pneunet")
    g = s.geometry
    # docs/geometry.md: L = 118 mm, W = 15 mm, H = h_b + B = 3 + 23 = 26 mm.
    assert (g.length, g.width, g.height) == (0.118, 0.015, 0.026)
    # docs/paper.md: C10 = 1.58e-2 MPa, mu0 = 2 C10 = 31.6 kPa, rho = 1070 kg/m^3.
    assert s.material.c10 == pytest.approx(15.8e3, rel=1e-15)
    assert s.material.mu == pytest.approx(31.6e3, rel=1e-15)
    # K = 2 mu (1 + nu) / (3 (1 - 2 nu)) with nu = 0.49: 2 * 31.6e3 * 1.49 / 0.06.
    assert s.material.bulk == pytest.approx(2 * 31.6e3 * 1.49 / 0.06, rel=1e-12)
    assert s.pressure.levels == (4e3, 10e3, 19e3)
    assert s.gravity.acceleration == (9.81, 0.0, 0.0)
    assert s.clamp.length == 0.012


def test_scene_found_by_path_and_by_name(tmp_path):
    text = load_scene("cantilever").to_toml()
    path = tmp_path / "mine.toml"
    path.write_text(text)
    by_path = load_scene(path)
    assert by_path.name == "mine" and by_path.geometry == load_scene("cantilever").geometry
    assert load_scene("cantilever.toml").name == "cantilever"


def test_resolved_toml_round_trips():
    s = load_scene("pneunet", ["pressure.random.seed=7", "mesh.max_size_mm=2.5"])
    again = scene_from_dict(__import__("tomllib").loads(s.to_toml()))
    assert again.pressure.random.seed == 7 and again.mesh.max_size == 0.0025
    assert again.geometry == s.geometry and again.material == s.material


def test_override_values_are_toml_or_bare_strings():
    s = load_scene("pneunet", ["solver.device=cuda:0", "pressure.levels_kpa=[1, 2.5]",
                               "sensors.near_tip=true"])
    assert s.solver.device == "cuda:0"
    assert s.pressure.levels == (1e3, 2.5e3)
    assert s.sensors.near_tip is True


@pytest.mark.parametrize("item", ["mesh.max_size_mm", "max_size_mm=2", "=3", "mesh.=2"])
def test_malformed_override(item):
    with pytest.raises(SceneError, match="expected section.key=value"):
        load_scene("pneunet", [item])


def expect_error(tables, *fragments):
    with pytest.raises(SceneError) as info:
        scene_from_dict(tables)
    message = str(info.value)
    for fragment in fragments:
        assert fragment in message, message
    assert "\n" not in message
    return message


def test_unknown_key(pneunet_tables):
    pneunet_tables["geometry"]["lenght_mm"] = 118.0
    expect_error(pneunet_tables, "[geometry] lenght_mm", "unknown key", "length_mm")


def test_unknown_section(pneunet_tables):
    pneunet_tables["contactt"] = {}
    expect_error(pneunet_tables, "[contactt]", "unknown section")


def test_missing_key(pneunet_tables):
    del pneunet_tables["material"]["c10_mpa"]
    expect_error(pneunet_tables, "[material] c10_mpa", "missing key")


def test_missing_section(pneunet_tables):
    del pneunet_tables["solver"]
    expect_error(pneunet_tables, "[solver]", "missing section")


@pytest.mark.parametrize("section,key,value,rule", [
    ("geometry", "width_mm", "15", "must be a number"),
    ("geometry", "width_mm", True, "must be a number"),
    ("mesh", "min_layers", 2.0, "must be an integer"),
    ("sensors", "near_tip", 1, "must be true or false"),
    ("gravity", "acceleration_m_s2", [9.81, 0.0], "a list of 3 numbers"),
    ("pressure", "levels_kpa", [], "a non-empty list of numbers"),
    ("solver", "kind", 3, "must be a string"),
])
def test_wrong_type(pneunet_tables, section, key, value, rule):
    pneunet_tables[section][key] = value
    expect_error(pneunet_tables, f"[{section}] {key}", rule)


@pytest.mark.parametrize("key", ["length_mm", "width_mm", "wall_mm", "gap_mm", "bottom_mm"])
@pytest.mark.parametrize("value", [0.0, -3.0])
def test_non_positive_size(pneunet_tables, key, value):
    pneunet_tables["geometry"][key] = value
    expect_error(pneunet_tables, f"[geometry] {key} = {value}", "must be > 0")


def test_chambers_do_not_fit_in_b(pneunet_tables):
    # c = floor((b + d) / (n + d)) = 0 when n > b.
    pneunet_tables["geometry"]["chamber_length_mm"] = 101.0
    expect_error(pneunet_tables, "chamber_length_mm = 101.0", "chambers do not fit")


def test_chambered_section_longer_than_finger(pneunet_tables):
    pneunet_tables["geometry"]["chambered_length_mm"] = 110.0   # k + b = 122 > L = 118
    expect_error(pneunet_tables, "chambered_length_mm = 110.0", "must be <= length_mm")


@pytest.mark.parametrize("key,value", [("wall_mm", 6.0), ("wall_mm", 7.5)])
def test_walls_leave_no_cavity(pneunet_tables, key, value):
    # n - 2t <= 0 (n = 12) or W - 2t <= 0 (W = 15).
    pneunet_tables["geometry"][key] = value
    expect_error(pneunet_tables, f"{key} = {value}", "walls leave no cavity")


def test_no_gap_above_pathway(pneunet_tables):
    pneunet_tables["geometry"]["pathway_height_mm"] = 21.0   # T + t >= B
    expect_error(pneunet_tables, "pathway_height_mm = 21.0", "no gap above the pathway")


def test_pathway_wider_than_chamber(pneunet_tables):
    pneunet_tables["geometry"]["pathway_width_mm"] = 11.5    # > W - 2t = 11
    expect_error(pneunet_tables, "pathway_width_mm = 11.5", "wider than the chamber interior")


def test_pathway_as_wide_as_chamber_is_valid(pneunet_tables):
    pneunet_tables["geometry"]["pathway_width_mm"] = 11.0
    assert scene_from_dict(pneunet_tables).geometry.pathway_width == 0.011


def test_clamp_longer_than_finger(pneunet_tables):
    pneunet_tables["clamp"]["length_mm"] = 118.0
    expect_error(pneunet_tables, "[clamp] length_mm = 118.0", "shorter than the finger")


@pytest.mark.parametrize("where", ["levels_kpa", "steps_kpa"])
def test_pressure_below_vacuum(pneunet_tables, where):
    pneunet_tables["pressure"][where] = [4.0, -102.0]
    expect_error(pneunet_tables, f"[pressure] {where}", "below vacuum")


def test_vacuum_actuation_is_valid(pneunet_tables):
    pneunet_tables["pressure"]["levels_kpa"] = [-101.325, -50.0]
    assert scene_from_dict(pneunet_tables).pressure.levels == (-101325.0, -50000.0)


@pytest.mark.parametrize("nu", [-0.1, 0.5, 0.7])
def test_poisson_ratio_outside_range(pneunet_tables, nu):
    pneunet_tables["material"]["poisson_ratio"] = nu
    expect_error(pneunet_tables, f"poisson_ratio = {nu}", "[0, 0.5)")


def test_poisson_and_bulk_together(pneunet_tables):
    pneunet_tables["material"]["bulk_modulus_mpa"] = 1.0
    expect_error(pneunet_tables, "give exactly one")


@pytest.mark.parametrize("h", [0.0, -1.0, math.inf, math.nan])
def test_mesh_size_not_positive_finite(pneunet_tables, h):
    pneunet_tables["mesh"]["max_size_mm"] = h
    expect_error(pneunet_tables, "[mesh] max_size_mm", "must be")


def test_random_schedule_rules(pneunet_tables):
    pneunet_tables["pressure"]["random"]["step_min_s"] = 0.6
    expect_error(pneunet_tables, "[pressure.random] step_min_s = 0.6", "<= step_max_s")


def test_box_beam_takes_no_pressure(cantilever_tables, pneunet_tables):
    cantilever_tables["pressure"] = pneunet_tables["pressure"]
    expect_error(cantilever_tables, "[pressure]", "no cavity")


def test_file_that_is_not_toml(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[geometry\nkind = 'pneunet'\n")
    with pytest.raises(SceneError, match="is not valid TOML"):
        load_scene(bad)
    binary = tmp_path / "binary.toml"
    binary.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(SceneError, match="cannot read scene"):
        load_scene(binary)


def test_unknown_scene_name():
    with pytest.raises(SceneError, match="not found.*cantilever, pneunet"):
        load_scene("pnuenet")


def test_dump_toml_escapes_strings():
    data = {"a": {"s": 'quote " and \\ back', "v": [1.5, 2], "b": False}}
    assert __import__("tomllib").loads(dump_toml(data)) == data


# --- Fuzzing: any input gives a Scene or a SceneError, never another exception. ---------

SCALARS = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8),
                    st.lists(st.floats(-1e3, 1e3), max_size=7))
DEFAULT = builtin_tables("pneunet")
PATHS = [(s, k) for s, t in DEFAULT.items() for k in t if not isinstance(t[k], dict)]


def _load_tables(tables):
    try:
        scene_from_dict(tables)
    except SceneError as exc:
        assert str(exc) and "\n" not in str(exc)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(edits=st.lists(st.tuples(st.sampled_from(PATHS), SCALARS, st.booleans()), max_size=4))
def test_fuzz_edits_of_the_default_scene(edits):
    import copy

    tables = copy.deepcopy(DEFAULT)
    for (section, key), value, delete in edits:
        if delete:
            tables[section].pop(key, None)
        elif value is not None:
            tables[section][key] = value
    _load_tables(tables)


@settings(max_examples=200, deadline=None)
@given(tables=st.dictionaries(st.sampled_from(list(DEFAULT) + ["x"]),
                              st.one_of(SCALARS, st.dictionaries(st.text(max_size=6), SCALARS)),
                              max_size=6))
def test_fuzz_arbitrary_tables(tables):
    _load_tables(tables)


@settings(max_examples=200, deadline=None)
@given(text=st.text(max_size=200))
def test_fuzz_text_and_overrides(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("fuzz") / "scene.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SceneError):
        load_scene(path)
    try:
        load_scene("pneunet", [text])
    except SceneError:
        pass


def test_override_into_a_scalar():
    tables = builtin_tables("pneunet")
    with pytest.raises(SceneError, match="not a table"):
        apply_override(tables, "mesh.max_size_mm.x=1")


def test_tip_load_scene():
    s = load_scene("cantilever")
    assert s.tip_load.levels == (5e-6, 1e-5, 2e-5) and s.tip_load.direction == (0.0, 0.0, -1.0)
    assert s.tip_load.random.level_min == -2e-5 and s.pressure is None


def test_tip_load_rules(cantilever_tables, pneunet_tables):
    cantilever_tables["tip_load"]["direction"] = [0.0, 0.0, 0.0]
    expect_error(cantilever_tables, "[tip_load] direction", "zero vector")
    cantilever_tables["tip_load"]["direction"] = [0.0, 0.0, 1.0]
    cantilever_tables["tip_load"]["random"]["level_min_n"] = 1.0
    expect_error(cantilever_tables, "[tip_load.random] level_min_n = 1.0", "<= level_max_n")
    cantilever_tables["tip_load"]["random"]["level_min_n"] = -1.0
    pneunet_tables["tip_load"] = cantilever_tables["tip_load"]
    expect_error(pneunet_tables, "not both")
