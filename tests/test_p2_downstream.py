"""Quadratic (10-node) tetrahedra downstream of the solver: probes, strain, run format,
exports, pass-through and inversion, on coarse meshes with prescribed motion (no solve).

References, stated beside each assertion:

- P2 interpolation sum_a N_a(X) q(X_a) reproduces every quadratic q exactly (the ten shape
  functions span the quadratics); P1's four do not (error h^2/8 |q''| along an edge).
- For a quadratic displacement F(X) = grad q is affine, and sum_a q(X_a) dN_a/dX(X) is
  exactly grad q(X).
- A closed triangulated surface has E = 3 F / 2 edges (each triangle 3 edges, each edge
  2 triangles); elevating adds one node per edge and splits each triangle in 4.
- int N_a dA over a flat triangle of area A: 0 for a corner of the 6-node triangle, A/3
  for an edge node; A/3 for each node of the 3-node one.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import warp as wp
from export_fixtures import stretch_gradient

from warpfinger.errors import WarpfingerError
from warpfinger.fem.elements.p2 import EDGES, SUB_TETS, TetP2
from warpfinger.geometry.mesh import TetMesh, boundary_faces, elevate, orient_tets, tet_volumes
from tests.test_contact import grid_block

wp.init()
RNG_SEED = 20251220
H = 1.0e-3   # grid cell [m]


# --- meshes -----------------------------------------------------------------------------

def grid_mesh(cells=(4, 3, 2), h=H, origin=(0.0, 0.0, 0.0)) -> TetMesh:
    """A Kuhn-subdivided box of ``cells`` cubes of edge h [m], bottom (z = 0) clamped."""
    points, ids = grid_block(origin, cells, h)
    tets = orient_tets(points, ids)
    bottom = np.flatnonzero(points[:, 2] < origin[2] + 1e-12).astype(np.int32)
    return TetMesh(points=points, tets=tets, surface_faces=boundary_faces(tets),
                   pressure_faces=np.zeros((0, 3), np.int32),
                   pressure_face_cavity=np.zeros(0, np.int32), fixed_nodes=bottom,
                   bottom_nodes=bottom, cavity_count=0)


def coarse_finger(order: int):
    """(scene, mesh) of the default finger at 6 mm, one layer, of element ``order``."""
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    scene = load_scene("pneunet", ["mesh.max_size_mm=6", "mesh.min_layers=1",
                                   f"mesh.order={order}"])
    return scene, build_mesh(scene)


def quadratic_field(X):
    """A full quadratic vector field q(X) [m] (every monomial of degree <= 2), (n, 3)."""
    x, y, z = (X[:, i] / 0.01 for i in range(3))
    return 1e-3 * np.column_stack([
        0.3 + x + 0.5 * y - z + 2 * x * x - y * y + 0.7 * x * y + 0.2 * y * z - 0.4 * z * x,
        -0.1 + 0.3 * x - y + 2 * z * z + x * y - 0.6 * x * z,
        0.2 * x + y * y + 0.5 * z + 1.5 * x * x - y * z + 0.3 * z * z])


def quadratic_gradient(X):
    """d q_i / d X_j of :func:`quadratic_field`, (n, 3, 3) [-]."""
    x, y, z = (X[:, i] / 0.01 for i in range(3))
    g = np.empty((len(X), 3, 3))
    g[:, 0] = np.column_stack([1 + 4 * x + 0.7 * y - 0.4 * z, 0.5 - 2 * y + 0.7 * x + 0.2 * z,
                               -1 + 0.2 * y - 0.4 * x])
    g[:, 1] = np.column_stack([0.3 + y - 0.6 * z, -1 + x, 4 * z - 0.6 * x])
    g[:, 2] = np.column_stack([0.2 + 3 * x, 2 * y - z, 0.5 - y + 0.6 * z])
    return 0.1 * g   # 1e-3 / 0.01


def random_material_points(mesh, count, rng):
    """Random points strictly inside random elements (random barycentric coordinates)."""
    elems = rng.integers(0, mesh.tet_count, count)
    b = rng.dirichlet(np.ones(4), count)
    return np.einsum("ni,nik->nk", b, mesh.points[mesh.corner_tets[elems]])


# --- material points --------------------------------------------------------------------

def test_locator_on_p2_reproduces_a_quadratic_field_exactly():
    p1 = grid_mesh()
    p2 = elevate(p1)
    rng = np.random.default_rng(RNG_SEED)
    pts = random_material_points(p1, 200, rng)
    exact = quadratic_field(pts)
    scale = np.abs(exact).max()
    elems, w = p2.locator().locate(pts)
    assert w.shape == (200, 10)
    # P2: sum_a N_a(X) q(X_a) = q(X) for quadratic q (exact up to rounding, 1e-12 of |q|).
    got = p2.locator().interpolate(quadratic_field(p2.points), elems, w)
    np.testing.assert_allclose(got, exact, rtol=0, atol=1e-12 * scale)
    # Partition of unity, sum_a N_a = 1, and the points' own positions: sum N_a X_a = X.
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=0, atol=1e-13)
    np.testing.assert_allclose(p2.locator().interpolate(p2.points, elems, w), pts,
                               rtol=0, atol=1e-15)
    # P1 (barycentric) is not exact: its error is O(h^2 |q''|), here > 1e-3 of |q|.
    e1, w1 = p1.locator().locate(pts)
    p1_error = np.abs(p1.locator().interpolate(quadratic_field(p1.points), e1, w1) - exact)
    assert p1_error.max() > 1e-3 * scale


def test_probes_of_a_p2_finger_read_material_points_with_shape_functions():
    from warpfinger.sensing.probes import make_probes

    scene, mesh = coarse_finger(2)
    probes = make_probes(scene, mesh)
    assert probes.weights.shape[1] == 10 and probes.tets.shape[1] == 10
    # Nodes moved by X + q(X): the tip, paper points and bottom line read X + q(X) at
    # their rest positions exactly (q quadratic, P2 exact).
    x = mesh.points + quadratic_field(mesh.points)
    tip, paper, line = probes.read(x)
    tol = 1e-12 * np.abs(x).max()
    for got, rest in ((tip[None], probes.tip[None]), (paper, probes.paper_points),
                      (line, probes.line)):
        np.testing.assert_allclose(got, rest + quadratic_field(rest), rtol=0, atol=tol)


def test_p2_deformation_gradient_at_corners_is_the_field_gradient():
    from warpfinger.sensing.deformation import CORNERS, ElementGradients, largest_stretch

    mesh = elevate(grid_mesh())
    x = mesh.points + quadratic_field(mesh.points)
    F = ElementGradients(mesh.points, mesh.tets, CORNERS).at(x)          # (T, 4, 3, 3)
    # F = I + grad q at each corner X_c, exactly (q quadratic: its gradient is affine).
    Xc = mesh.points[mesh.corner_tets].reshape(-1, 3)
    expected = np.eye(3) + quadratic_gradient(Xc)
    np.testing.assert_allclose(F.reshape(-1, 3, 3), expected, rtol=0, atol=1e-12)
    # Homogeneous stretch F0 = diag(lam, lt, lt): sigma_max = lam everywhere.
    F0 = stretch_gradient(1.0)
    G = ElementGradients(mesh.points, mesh.tets, CORNERS).at(mesh.points @ F0.T)
    np.testing.assert_allclose(largest_stretch(G), F0[0, 0], rtol=1e-13)


def test_p2_tip_load_is_the_consistent_face_load():
    from warpfinger.sensing.probes import tip_face_weights

    _, p1 = coarse_finger(1)
    _, p2 = coarse_finger(2)
    n1, w1 = tip_face_weights(p1)
    n2, w2 = tip_face_weights(p2)
    # Weights sum to 1; on P2 only edge nodes carry load (int N_corner dA = 0, edge A/3).
    assert w2.sum() == pytest.approx(1.0, abs=1e-14) and np.all(n2 >= p1.node_count)
    # Both are exact first moments: sum_a w_a X_a = the face's centroid, (1/A) int X dA.
    np.testing.assert_allclose(w2 @ p2.points[n2], w1 @ p1.points[n1], rtol=0, atol=1e-15)


def test_substrate_bars_on_a_p2_face_carry_the_film_stiffness():
    from warpfinger.fem.substrate import strip_bars

    _, mesh = coarse_finger(2)
    y_mid = 0.5 * (mesh.points[:, 1].min() + mesh.points[:, 1].max())
    length, width = 0.01, 0.006
    bars, w, phi = strip_bars(mesh.points, centre_x=0.05, length=length, y_mid=y_mid,
                              width=width, z_face=float(mesh.points[:, 2].min()))
    L0 = np.linalg.norm(mesh.points[bars[:, 1]] - mesh.points[bars[:, 0]], axis=1)
    # Uniform strain e: sum_b (k_b / 2)(e L0_b)^2, k_b = E t w_b phi_b / L0_b, equals
    # E t w l e^2 / 2 iff sum_b w_b phi_b L0_b = w l (the rows include the edge nodes).
    assert np.sum(w * phi * L0) == pytest.approx(width * length, rel=1e-12)
    assert np.any(bars >= mesh.corner_tets.max() + 1)


# --- run format -------------------------------------------------------------------------

def p2_case_arrays(name="p04kPa", frames=5, order=2):
    """A case of the coarse finger under a homogeneous stretch F = diag(lam, lt, lt),
    from the writer's own surface code (``run.simulate``)."""
    from warpfinger.geometry.mesh import cavity_volumes
    from warpfinger.run.simulate import _surface_face_cavity, _surface_subset
    from warpfinger.sensing.probes import make_probes

    scene, mesh = coarse_finger(order)
    probes = make_probes(scene, mesh)
    ids, faces = _surface_subset(mesh)
    shape = np.linspace(0.0, 1.0, frames)
    nodes = np.stack([mesh.points @ stretch_gradient(f).T for f in shape]).astype(np.float32)
    reads = [probes.read(x.astype(np.float64)) for x in nodes]
    return scene, mesh, {
        "case": np.str_(name), "kind": np.str_("level"), "level_pa": np.float64(4e3),
        "seed": np.int64(-1), "time_s": np.arange(frames) / 100.0,
        "pressure_pa": 4e3 * shape[:, None], "tip_force_n": np.zeros((frames, 3)),
        "tip_m": np.array([r[0] for r in reads]), "settled_tip_m": reads[0][0],
        "paper_points_m": np.array([r[1] for r in reads]),
        "bottom_line_s_m": probes.line_s, "bottom_line_m": np.array([r[2] for r in reads]),
        "settled_bottom_line_m": reads[0][2],
        "surface_faces": faces, "surface_face_cavity": _surface_face_cavity(mesh),
        "surface_node_ids": ids, "surface_rest_m": mesh.points[ids],
        "surface_points_m": nodes[:, ids], "node_points_m": nodes,
        "rest_points_m": mesh.points, "tets": mesh.tets,
        "element_order": np.int64(mesh.order),
        "cavity_volume_m3": np.array([cavity_volumes(x, mesh.pressure_faces,
                                                     mesh.pressure_face_cavity,
                                                     mesh.cavity_count) for x in nodes]),
        "clamp_reaction_n": np.zeros((frames, 3)), "peak_stretch": np.ones(frames),
        "complete": np.bool_(True), "scene_toml": np.str_(scene.to_toml())}


@pytest.fixture(scope="module")
def p2_run(tmp_path_factory):
    from warpfinger.run.runs import write_case, write_summary

    out = tmp_path_factory.mktemp("p2run")
    scene, mesh, arrays = p2_case_arrays()
    write_case(out, arrays)
    write_summary(out, {"scene": "pneunet", "element_order": 2, "cases": {"p04kPa": {}}})
    return out, scene, mesh, arrays


def test_p2_case_round_trips_with_ten_column_tets_and_version_2(p2_run):
    from warpfinger.run.runs import FORMAT_VERSION, load_run, load_summary

    out, _, mesh, arrays = p2_run
    (case,) = load_run(out)
    assert FORMAT_VERSION == 2 and int(case["format_version"]) == 2
    # The element order is recorded, and tets keep their 10 columns (T, 10).
    assert int(case["element_order"]) == 2 == case.element_order
    assert case["tets"].shape == (mesh.tet_count, 10)
    for key, value in arrays.items():
        np.testing.assert_array_equal(case[key], value, err_msg=key)
    assert load_summary(out)["format_version"] == 2


def test_a_version_1_folder_still_reads(tmp_path):
    from warpfinger.run.runs import finished_cases, load_run

    scene, mesh, arrays = p2_case_arrays(order=1)
    v1 = {k: v for k, v in arrays.items() if k != "element_order"}
    np.savez(tmp_path / "p04kPa.npz", **v1, format_version=np.int64(1))
    (tmp_path / "summary.json").write_text(json.dumps({"format_version": 1, "cases": {}}))
    (case,) = load_run(tmp_path)
    assert case.element_order == 1 and "element_order" not in case.arrays
    assert case["tets"].shape == (mesh.tet_count, 4)
    # The same P1 run reuses it; a P2 run of the same finger does not (other element
    # order: another mesh, refused by name before anything is written).
    assert list(finished_cases(tmp_path, scene.to_toml(), mesh)) == ["p04kPa"]
    scene2, mesh2 = coarse_finger(2)
    from warpfinger.run.runs import RunError

    with pytest.raises(RunError, match="element order 1 .*this run uses order 2"):
        finished_cases(tmp_path, scene2.to_toml(), mesh2)


def test_element_order_and_tets_must_agree(tmp_path):
    from warpfinger.run.runs import RunError, load_case

    _, _, arrays = p2_case_arrays(order=1)
    np.savez(tmp_path / "p04kPa.npz", **dict(arrays, element_order=np.int64(2)))
    with pytest.raises(RunError, match=r"element_order 2 but tets of shape \(\d+, 4\)"):
        load_case(tmp_path / "p04kPa.npz")


def test_a_p1_case_beside_a_p2_one_is_refused(p2_run, tmp_path):
    import shutil

    from warpfinger.run.runs import RunError, load_run

    out = tmp_path / "mixed"
    shutil.copytree(p2_run[0], out)
    _, _, arrays = p2_case_arrays(name="p10kPa", order=1)
    np.savez(out / "p10kPa.npz", **arrays)
    # Files in name order: p04kPa (P2) first; the P1 one is named. (The scenes differ in
    # mesh.order too; either message names the file.)
    with pytest.raises(RunError, match="p10kPa.npz"):
        load_run(out)


# --- exports ----------------------------------------------------------------------------

def test_vtk_writes_quadratic_tetra_that_read_back_as_tetra10(p2_run, tmp_path):
    meshio = pytest.importorskip("meshio")
    from meshio._vtk_common import vtk_to_meshio_type

    from warpfinger.export.frames import case_info
    from warpfinger.export.vtk import VTK_CELL, export_case_vtk, read_pvd
    from warpfinger.run.runs import load_run

    (case,) = load_run(p2_run[0])
    entries = read_pvd(export_case_vtk(case, tmp_path))
    # VTK_QUADRATIC_TETRA is cell type 24, meshio's "tetra10" (same node order as ours).
    assert VTK_CELL[10] == ("tetra10", 24) and vtk_to_meshio_type[24] == "tetra10"
    assert b'Name="types"' in entries[0][1].read_bytes()
    assert _vtu_cell_types(entries[0][1]) == {24}
    c10, c20, c30, _ = case_info(case).material
    # Positions are stored in float32: |dF| <= 2 eps32 |x|max / h_min, h_min the shortest
    # node spacing (half the shortest edge), and sigma_vM moves by <= 3 mu |dF|, mu = 2 C10
    # (tests/test_export_vtk.py), with some margin for the stretched frame's larger |x|.
    X = case["rest_points_m"][TetP2.sub_tets(case["tets"])]
    h_min = min(np.linalg.norm(X[:, i] - X[:, j], axis=1).min()
                for i in range(4) for j in range(i))
    dF = 2.0 * np.finfo(np.float32).eps * 1.2 * np.abs(X).max() / h_min
    for f in (0, len(entries) - 1):
        m = meshio.read(entries[f][1])
        assert list(m.cells_dict) == ["tetra10"]
        np.testing.assert_array_equal(m.cells_dict["tetra10"], case["tets"])
        # Homogeneous stretch F = diag(lam, lt, lt): every cell's F (at its centroid) is
        # it, so max_principal_stretch = lam and sigma_vM = 2 W1 J^(-5/3) |lam^2 - lt^2|
        # (tests/test_export_vtk.py), W1 = C10 + 2 C20 a + 3 C30 a^2,
        # a = J^(-2/3)(lam^2 + 2 lt^2) - 3.
        lam, lt = np.diag(stretch_gradient(f / (len(entries) - 1)))[:2]
        J = lam * lt * lt
        a = J ** (-2.0 / 3.0) * (lam**2 + 2 * lt**2) - 3.0
        W1 = c10 + 2 * c20 * a + 3 * c30 * a**2
        vm = 2.0 * W1 * J ** (-5.0 / 3.0) * abs(lam**2 - lt**2)
        np.testing.assert_allclose(m.cell_data["max_principal_stretch"][0], lam, rtol=0,
                                   atol=dF)
        np.testing.assert_allclose(m.cell_data["von_mises_pa"][0], vm, rtol=0,
                                   atol=3.0 * (2.0 * c10) * dF)


def _vtu_cell_types(path) -> set:
    """The distinct entries of a .vtu's ``types`` array, decoded from the XML itself (VTK's
    binary layout: base64 of a header of UInt32 unless ``header_type`` says otherwise,
    with zlib the header is [blocks, block size, last size, compressed sizes...] and is
    encoded apart from the blocks)."""
    import base64
    import re
    import zlib

    text = path.read_text()
    match = re.search(r'<DataArray[^>]*Name="types"[^>]*>\s*([^<]*)<', text)
    tag, raw = match.group(0), match.group(1).strip()
    kind = re.search(r'type="(\w+)"', tag).group(1)
    values = {"Int64": np.int64, "UInt8": np.uint8, "Int32": np.int32}[kind]
    if 'format="ascii"' in tag:
        return {int(v) for v in raw.split()}
    header = re.search(r'header_type="(\w+)"', text)
    hdt = np.uint64 if header is not None and header.group(1) == "UInt64" else np.uint32
    size = np.dtype(hdt).itemsize
    if "vtkZLibDataCompressor" not in text:
        return set(np.frombuffer(base64.b64decode(raw)[size:], values).tolist())
    def b64(n):   # base64 length of n bytes
        return (n + 2) // 3 * 4

    blocks = int(np.frombuffer(base64.b64decode(raw[:b64(size)])[:size], hdt)[0])
    head_len = b64((3 + blocks) * size)
    head = np.frombuffer(base64.b64decode(raw[:head_len]), hdt)
    data = base64.b64decode(raw[head_len:])
    out, pos = [], 0
    for n in head[3:3 + blocks].astype(int):
        out.append(zlib.decompress(data[pos:pos + n]))
        pos += n
    return set(np.frombuffer(b"".join(out), values).tolist())


def test_surface_of_a_p2_mesh_is_the_refined_one():
    from warpfinger.run.simulate import _surface_subset

    p1 = grid_mesh()
    p2 = elevate(p1)
    ids1, faces1 = _surface_subset(p1)
    ids2, faces2 = _surface_subset(p2)
    # Each 6-node face is drawn as its 4 flat sub-triangles: K2 = 4 K1.
    assert len(faces2) == 4 * len(faces1)
    # Vertices: the P1 surface's plus one per surface edge, E = 3 K1 / 2 (closed surface).
    assert len(ids2) == len(ids1) + 3 * len(faces1) // 2
    assert faces2.min() == 0 and faces2.max() == len(ids2) - 1       # every index valid
    np.testing.assert_array_equal(ids2[faces2], p2.surface_faces)    # the same triangles
    assert np.all(np.isin(ids1, ids2))                               # corners kept
    # Every surface edge node is a surface vertex: the midpoints of the P1 surface edges.
    edges = np.unique(np.sort(p1.surface_faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2),
                              axis=1), axis=0)
    mids = 0.5 * (p1.points[edges[:, 0]] + p1.points[edges[:, 1]])
    surf_edge_nodes = ids2[ids2 >= p1.node_count]
    assert len(surf_edge_nodes) == len(mids)
    key = {tuple(np.round(p / 1e-9).astype(np.int64)) for p in mids}
    assert {tuple(np.round(p / 1e-9).astype(np.int64)) for p in p2.points[surf_edge_nodes]} \
        == key
    # Wound outward like the parent faces: the enclosed volume (1/6) sum x0.(x1 x x2) is
    # the body's volume.
    p = p2.points[p2.surface_faces]
    vol = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])).sum() / 6.0
    assert vol == pytest.approx(tet_volumes(p1.points, p1.tets).sum(), rel=1e-12)


def test_usd_and_rerun_draw_every_refined_triangle(p2_run, tmp_path):
    from warpfinger.export.frames import case_info
    from warpfinger.run.runs import load_run

    (case,) = load_run(p2_run[0])
    info = case_info(case)
    _, p1_mesh = coarse_finger(1)
    # The exporters draw info.surface_faces (USD faceVertexIndices, rerun
    # triangle_indices): 4 flat triangles per 6-node face, all indices valid.
    assert len(info.surface_faces) == 4 * len(p1_mesh.surface_faces)
    assert info.surface_faces.max() == len(info.surface_rest) - 1
    pxr = pytest.importorskip("pxr")
    from pxr import Usd, UsdGeom

    from warpfinger.export.usd import export_case_usd

    stage = Usd.Stage.Open(str(export_case_usd(case, tmp_path)))
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Finger/Surface"))
    np.testing.assert_array_equal(np.array(mesh.GetFaceVertexIndicesAttr().Get()),
                                  case["surface_faces"].ravel())
    pts = np.array(mesh.GetPointsAttr().Get(Usd.TimeCode(2)))
    np.testing.assert_array_equal(pts, case["surface_points_m"][2])
    assert pxr is not None


# --- pass-through and inversion -----------------------------------------------------------

@pytest.fixture(scope="module")
def p2_block():
    from warpfinger.fem.contact import ContactPenalty
    from warpfinger.fem.model import build_model
    from warpfinger.scene import load_scene

    mesh = elevate(grid_mesh((4, 4, 3)))
    scene = load_scene("cantilever", ["gravity.acceleration_m_s2=[0.0, 0.0, 0.0]"])
    model = build_model(scene, mesh)
    return mesh, model, ContactPenalty(model)


def _state(model, x):
    state = model.state()
    state.set_positions(x)
    return state


def _top_edge_node(mesh):
    """An edge node in the middle of the top face (z = 3 h), off the Kuhn diagonals."""
    p = mesh.points
    top = np.flatnonzero((np.abs(p[:, 2] - 3 * H) < 1e-12)
                         & (np.arange(len(p)) >= mesh.corner_tets.max() + 1))
    target = np.array([2.5 * H, 2.0 * H, 3 * H])
    return int(top[np.argmin(np.linalg.norm(p[top] - target, axis=1))])


def _inside_corner_tet(mesh, x, node, margin=1e-5):
    """Elements whose corner tet holds ``x`` strictly (barycentric > margin), with
    ``node`` not one of its corners (the check a corner-tets-only test would make)."""
    c = x[mesh.corner_tets]
    m = np.swapaxes(c[:, 1:] - c[:, :1], 1, 2)
    lam = np.linalg.solve(m, (x[node] - c[:, 0])[..., None])[..., 0]
    b = np.column_stack([1 - lam.sum(axis=1), lam])
    hit = np.all(b > margin, axis=1) & np.all(mesh.corner_tets != node, axis=1)
    return np.flatnonzero(hit)


def test_undeformed_p2_mesh_has_no_pass_through_and_no_inversion(p2_block):
    from warpfinger.fem.contact import inverted_elements, linear_tet_volumes

    mesh, model, contact = p2_block
    state = model.state()
    # The eight sub-tets tile each element: at rest no node is strictly inside one not
    # its own, so pass-through is 0 at every surface vertex (edge nodes included).
    into, depth = contact.overlaps(state)
    assert contact.vertex_count > len(np.unique(mesh.corner_tets)) // 2
    assert np.all(into == -1) and np.all(depth == 0.0) and contact.penetration(state) == 0.0
    # Sub-tet volumes: each a positive share of its element, summing to it (V_e / 8 on a
    # straight-sided element, as the midpoint split is by halving every edge).
    vol = linear_tet_volumes(mesh.points, mesh.tets)
    np.testing.assert_allclose(vol, np.repeat(tet_volumes(mesh.points, mesh.tets)[:, None] / 8,
                                              8, axis=1), rtol=1e-12)
    assert inverted_elements(mesh.points, mesh.tets).size == 0


def test_a_bowed_in_surface_edge_node_is_not_a_pass_through(p2_block):
    from warpfinger.fem.contact import inverted_elements

    mesh, model, contact = p2_block
    node = _top_edge_node(mesh)
    x = mesh.points.copy()
    x[node] += np.array([0.013, -0.021, -0.05]) * H      # a smooth, valid inward bow
    # Reference: the node now lies strictly inside its own element's corner tet, so a
    # test on corner tets would call this a pass-through; on the sub-tets it is none.
    assert _inside_corner_tet(mesh, x, node).size >= 1
    assert inverted_elements(x, mesh.tets).size == 0
    assert contact.penetration(_state(model, x)) == 0.0


def test_an_inverted_p2_element_is_detected_through_its_sub_tets(p2_block):
    from warpfinger.fem.contact import inverted_elements

    mesh, model, contact = p2_block
    node = _top_edge_node(mesh)
    x = mesh.points.copy()
    x[node] += np.array([0.031, -0.017, -0.9]) * H       # pushed 0.9 h into the body
    # Only an edge node moved: every corner tet keeps its volume, so a corner-tet
    # inversion check cannot see it.
    assert np.all(tet_volumes(x, mesh.tets) > 0)
    # The sub-tets of the elements around the node fold: V_sub = det[...] / 6 <= 0.
    bad = inverted_elements(x, mesh.tets)
    owners = np.flatnonzero(np.any(mesh.tets == node, axis=1))
    assert bad.size >= 1 and np.all(np.isin(bad, owners))
    # The node is now strictly inside a sub-tet not its own: a pass-through, in one of
    # the elements (sub-tet // 8) around it or below them.
    into, depth = contact.overlaps(_state(model, x))
    s = int(np.flatnonzero(contact.surface_nodes == node)[0])
    assert into[s] >= 0 and depth[s] > 0.0
    assert contact.penetration(_state(model, x)) > 0.0


def test_sub_tets_reference():
    # SUB_TETS: corner tets a-(ab)-(ac)-(ad) at each corner, and the octahedron split
    # along the diagonal 6-8 (midpoints of 02 and 13): indices 4.. follow EDGES.
    assert EDGES[6 - 4] == (0, 2) and EDGES[8 - 4] == (1, 3)
    assert all(6 in t and 8 in t for t in SUB_TETS[4:].tolist())


def test_batching_p2_meshes_is_refused_clearly():
    from warpfinger.fem.batch import batch_meshes

    p1 = grid_mesh()
    assert batch_meshes([p1, p1])[0].tet_count == 2 * p1.tet_count
    with pytest.raises(WarpfingerError, match="linear .*4-node.* meshes only"):
        batch_meshes([elevate(p1), elevate(p1)])


def test_p2_cavity_volume_is_that_of_the_curved_faces():
    from types import SimpleNamespace

    from warpfinger.geometry.mesh import cavity_volumes
    from warpfinger.run.simulate import CaseRunner

    _, mesh = coarse_finger(2)
    runner = SimpleNamespace(mesh=mesh)
    V0 = mesh.cavity_volumes()
    # Homogeneous F: V = det F V0 (flat and curved faces alike).
    F = stretch_gradient(1.0)
    np.testing.assert_allclose(CaseRunner._cavity_volumes(runner, mesh.points @ F.T),
                               np.linalg.det(F) * V0, rtol=1e-12)

    # Quadratic motion x = X + q(X) about the cavities' centre (|q| <= 2.3 mm): the P2
    # faces are the exact images of the rest faces, so their volume is the image
    # cavity's. Reference: the flat volume (1/6) sum x0 . (x1 x x2) of each rest face cut
    # n x n and mapped exactly, V_n = V + C / n^2 + O(1/n^4), extrapolated from n = 16 and
    # 32 (Richardson: V = V_32 + (V_32 - V_16) / 3); the curved volume matches it to
    # 1e-12 (measured 3e-15), the flat faces' volume is off by about 1e-7.
    centre = mesh.points[mesh.pressure_faces6].reshape(-1, 3).mean(axis=0)

    def motion(X):
        return X + 0.5 * quadratic_field((X - centre) * 0.2)

    x = motion(mesh.points)
    curved = CaseRunner._cavity_volumes(runner, x)
    flat = cavity_volumes(x, mesh.pressure_faces, mesh.pressure_face_cavity,
                          mesh.cavity_count)
    c = mesh.points[mesh.pressure_faces6[:, :3]]                          # (F, 3, 3)

    def refined(n):
        i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
        keep = i + j <= n
        uv = np.column_stack([i[keep], j[keep]]) / n
        index = -np.ones((n + 1, n + 1), dtype=np.int64)
        index[i[keep], j[keep]] = np.arange(keep.sum())
        tris = [(index[a, b], index[a + 1, b], index[a, b + 1]) for a in range(n)
                for b in range(n - a)]
        tris += [(index[a + 1, b], index[a + 1, b + 1], index[a, b + 1]) for a in range(n)
                 for b in range(n - a - 1)]
        X = (c[:, None, 0] + uv[None, :, :1] * (c[:, None, 1] - c[:, None, 0])
             + uv[None, :, 1:] * (c[:, None, 2] - c[:, None, 0]))          # (F, P, 3)
        y = motion(X.reshape(-1, 3)).reshape(X.shape)[:, np.array(tris)]  # (F, T, 3, 3)
        per = np.einsum("ftj,ftj->ft", y[:, :, 0], np.cross(y[:, :, 1], y[:, :, 2]))
        return -np.bincount(mesh.pressure_face6_cavity, weights=per.sum(axis=1) / 6.0,
                            minlength=mesh.cavity_count)

    v16, v32 = refined(16), refined(32)
    reference = v32 + (v32 - v16) / 3.0
    np.testing.assert_allclose(curved, reference, rtol=1e-12)
    assert np.all(np.abs(flat - reference) > 1e-8 * np.abs(reference))   # flat is off
