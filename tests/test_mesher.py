"""The grid mesher: exact volumes, closed conforming surfaces, orientation, the locator."""

import numpy as np
import pytest

from warpfinger.geometry.boxes import pneunet_volumes
from warpfinger.geometry.mesh import TET_FACES, face_area_vectors, open_edge_count
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import load_scene, scene_from_dict

# Float64 volume sums over ~1e4 tets of ~1e-9 m^3: relative round-off well under 1e-12.
VOLUME_RTOL = 1e-10


@pytest.fixture(scope="module")
def default_mesh():
    return build_mesh(load_scene("pneunet"))


def test_default_finger_volumes_exact(default_mesh):
    s = default_mesh.summary()
    # docs/geometry.md: solid 28,899 mm^3, cavity 13,521 mm^3, one cavity, seven chambers.
    assert s["solid_volume_mm3"] == pytest.approx(28899.0, rel=VOLUME_RTOL)
    assert s["cavity_volume_mm3"] == pytest.approx(13521.0, rel=VOLUME_RTOL)
    assert (s["cavity_count"], s["chamber_count"]) == (1, 7)
    assert s["min_tet_volume_mm3"] > 0


VARIANTS = [
    {},
    {"chambered_length_mm": 60.0, "length_mm": 80.0},            # c = floor(62.5/14.5) = 4
    {"width_mm": 20.0, "pathway_width_mm": 5.0},
    {"wall_mm": 1.5, "gap_mm": 3.0},
    {"chamber_length_mm": 9.0, "gap_mm": 1.5, "bottom_mm": 4.0},  # c = floor(101.5/10.5) = 9
    {"pathway_width_mm": 11.0},                                   # pathway as wide as chambers
]


@pytest.mark.parametrize("edits", VARIANTS)
@pytest.mark.parametrize("h_mm", [6.0, 3.0])
def test_volumes_exact_for_other_fingers(pneunet_tables, edits, h_mm):
    pneunet_tables["geometry"].update(edits)
    pneunet_tables["mesh"]["max_size_mm"] = h_mm
    scene = scene_from_dict(pneunet_tables)
    mesh = build_mesh(scene)
    solid, cavity = pneunet_volumes(scene.geometry)
    # Closed form of docs/geometry.md's construction (warpfinger.geometry.boxes.pneunet_volumes).
    assert mesh.tet_volumes().sum() == pytest.approx(solid, rel=VOLUME_RTOL)
    assert mesh.cavity_volumes().sum() == pytest.approx(cavity, rel=VOLUME_RTOL)
    assert mesh.cavity_count == 1
    assert np.all(mesh.tet_volumes() > 0)


def test_chamber_count_formula(pneunet_tables):
    pneunet_tables["geometry"].update(VARIANTS[4])
    pneunet_tables["mesh"]["max_size_mm"] = 6.0
    assert build_mesh(scene_from_dict(pneunet_tables)).chamber_count == 9


def test_surfaces_closed_and_outward(default_mesh):
    m = default_mesh
    # Every boundary edge is shared by exactly two boundary faces.
    assert open_edge_count(m.surface_faces) == 0
    assert open_edge_count(m.pressure_faces) == 0
    # Closed cavity under uniform pressure: sum of area vectors is zero (round-off
    # ~1e-16 of the total area, ~1e-2 m^2).
    area = face_area_vectors(m.points, m.pressure_faces)
    assert np.abs(area.sum(axis=0)).max() <= 1e-14 * np.linalg.norm(area, axis=1).sum()
    # Outward winding: divergence theorem over the whole boundary gives + solid volume.
    p = m.points[m.surface_faces]
    enclosed = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6
    assert enclosed == pytest.approx(m.tet_volumes().sum(), rel=VOLUME_RTOL)


def test_surface_normal_points_away_from_its_tet(default_mesh):
    m = default_mesh
    faces = m.tets[:, TET_FACES].reshape(-1, 3)
    opposite = np.repeat(m.tets, 4, axis=0)[np.arange(4 * m.tet_count),
                                            np.tile([0, 1, 2, 3], m.tet_count)]
    n = np.cross(m.points[faces[:, 1]] - m.points[faces[:, 0]],
                 m.points[faces[:, 2]] - m.points[faces[:, 0]])
    away = np.einsum("ij,ij->i", n, m.points[faces[:, 0]] - m.points[opposite])
    assert np.all(away > 0)


def test_pressure_faces_wound_into_cavity(default_mesh):
    m = default_mesh
    # Every cavity face lies inside the cavity boxes' closure and its normal points
    # from the solid into the cavity: the centroid moved along +n lands in no tet.
    loc = m.locator()
    c = m.points[m.pressure_faces].mean(axis=1)
    n = face_area_vectors(m.points, m.pressure_faces)
    n /= np.linalg.norm(n, axis=1)[:, None]
    sample = np.arange(0, len(c), 97)
    inside = c[sample] - 1e-5 * n[sample]
    loc.locate(inside)   # raises if a point is outside the body
    with pytest.raises(Exception, match="outside the rest body"):
        loc.locate(c[sample[:1]] + 1e-5 * n[sample[:1]])


def test_no_duplicate_nodes_and_all_used(default_mesh):
    m = default_mesh
    assert len(np.unique(np.round(m.points * 1e9).astype(np.int64), axis=0)) == m.node_count
    assert np.array_equal(np.unique(m.tets), np.arange(m.node_count))


def test_walls_at_least_two_elements_thick(default_mesh):
    # Grid spacing in x inside a 2 mm chamber wall (x in [12, 14] mm) is at most 1 mm.
    xs = np.unique(np.round(default_mesh.points[:, 0], 12))
    inside_wall = xs[(xs > 0.012 + 1e-9) & (xs < 0.014 - 1e-9)]
    assert inside_wall.size >= 1


def test_clamp_and_bottom_nodes(default_mesh):
    m = default_mesh
    # Clamp: every node with x <= k = 12 mm.
    assert np.array_equal(m.fixed_nodes, np.flatnonzero(m.points[:, 0] <= 0.012 + 1e-12))
    assert np.all(m.points[m.bottom_nodes, 2] == 0.0)
    assert m.bottom_nodes.size == np.count_nonzero(m.points[:, 2] == 0.0)


def test_same_scene_identical_arrays():
    a, b = build_mesh(load_scene("pneunet")), build_mesh(load_scene("pneunet"))
    for name in ("points", "tets", "surface_faces", "pressure_faces", "pressure_face_cavity",
                 "fixed_nodes", "bottom_nodes"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


# On the finger the shortest intervals are 2 mm, so sizes small enough for the rounding
# to vanish give millions of tets; the beam (shortest interval 5 mm) shows the rate.
@pytest.mark.parametrize("name,sizes_mm", [("cantilever", [2.5, 1.25, 0.625])])
def test_element_count_grows_like_h_to_minus_3(name, sizes_mm):
    # Tet count T ~ C h^-3 once h is below every break interval; fit log T = a + s log h.
    scene = load_scene(name, ["mesh.min_layers=1"])
    h = np.array(sizes_mm) * 1e-3
    counts = np.array([build_mesh(scene, max_size=x).tet_count for x in h])
    slope = np.polyfit(np.log(h), np.log(counts), 1)[0]
    # Each interval is rounded up to whole cells: ceil(l/h) = l/h + O(1), so the count
    # carries a relative error O(h / l_min) with l_min the shortest interval (2 mm on the
    # finger, 5 mm on the beam): over these sizes it moves the slope by at most ~0.3.
    assert -3.3 < slope < -2.7, (counts, slope)


def test_cantilever_box(cantilever_tables):
    cantilever_tables["mesh"]["max_size_mm"] = 2.5
    scene = scene_from_dict(cantilever_tables)
    m = build_mesh(scene)
    # Box volume L W H = 118 * 10 * 5 mm^3, no cavity.
    assert m.tet_volumes().sum() == pytest.approx(0.118 * 0.010 * 0.005, rel=VOLUME_RTOL)
    assert m.cavity_count == 0 and m.pressure_faces.shape == (0, 3)


def test_locator_reads_linear_fields_exactly(default_mesh):
    m = default_mesh
    loc = m.locator()
    # Paper points 1-6 on the bottom centre line, x_j = k + (j - 1)(L - k)/5.
    x = 0.012 + np.arange(6) * 0.106 / 5
    pts = np.column_stack([x, np.full(6, 0.0075), np.zeros(6)])
    elems, w = loc.locate(pts)
    assert np.allclose(w.sum(axis=1), 1.0) and np.all(w >= 0)
    # A linear field f(X) = A X + b is interpolated exactly by linear tets.
    A = np.array([[1.0, 2.0, -1.0], [0.5, -3.0, 2.0], [4.0, 0.0, 1.0]])
    field = m.points @ A.T + 0.1
    got = loc.interpolate(field, elems, w)
    assert np.allclose(got, pts @ A.T + 0.1, atol=1e-12)
    # Random interior points too (inside the solid clamp block [0, 12] mm).
    rng = np.random.default_rng(3)
    inner = rng.uniform([0, 0, 0], [0.012, 0.015, 0.026], size=(50, 3))
    e, w = loc.locate(inner)
    assert np.allclose(loc.interpolate(field, e, w), inner @ A.T + 0.1, atol=1e-12)


def test_locator_rejects_points_outside(default_mesh):
    loc = default_mesh.locator()
    with pytest.raises(Exception, match=r"\(50.000, 7.500, 20.000\) mm is outside"):
        loc.locate([[0.050, 0.0075, 0.020]])   # inside chamber 2's cavity
