"""Importing a mesh the project did not make: a box with a cavity meshed by gmsh."""

import numpy as np
import pytest

from warpfinger.errors import MeshError
from warpfinger.geometry.mesh import face_area_vectors, open_edge_count, save_mesh
from warpfinger.geometry.mesher import build_mesh
from warpfinger.scene import scene_from_dict

gmsh = pytest.importorskip("gmsh")

# Outer box 40 x 10 x 10 mm with a 20 x 4 x 4 mm cavity at (10..30, 3..7, 3..7) mm.
OUTER = 40.0 * 10.0 * 10.0
CAVITY = 20.0 * 4.0 * 4.0


def gmsh_box(path, size: float, order: int = 1):
    """Mesh the box with its cavity by gmsh (element ``order``) into ``path`` (.msh)."""
    gmsh.initialize(["-nopopup"])
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add(path.stem)
        outer = gmsh.model.occ.addBox(0, 0, 0, 40, 10, 10)
        inner = gmsh.model.occ.addBox(10, 3, 3, 20, 4, 4)
        gmsh.model.occ.cut([(3, outer)], [(3, inner)])
        gmsh.model.occ.synchronize()
        gmsh.option.setNumber("Mesh.MeshSizeMax", size)
        gmsh.model.mesh.generate(3)
        if order > 1:
            gmsh.model.mesh.setOrder(order)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()
    return path


@pytest.fixture(scope="module")
def gmsh_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("gmsh")
    msh = gmsh_box(folder / "box_cavity.msh", 2.5)
    import meshio

    vtu = folder / "box_cavity.vtu"
    m = meshio.read(str(msh))
    meshio.write(str(vtu), meshio.Mesh(m.points, [("tetra", m.cells_dict["tetra"])]))
    return {"msh": msh, "vtu": vtu}


def import_scene(tables, path, **geometry):
    tables["geometry"] = {"kind": "import", "file": str(path), "unit": "mm",
                          "pressure_faces": "inner", **geometry}
    tables["clamp"] = {"box_mm": [-1.0, -1.0, -1.0, 5.0, 11.0, 11.0]}
    return scene_from_dict(tables)


@pytest.mark.parametrize("kind", ["msh", "vtu"])
def test_gmsh_box_with_cavity(pneunet_tables, gmsh_files, kind):
    mesh = build_mesh(import_scene(pneunet_tables, gmsh_files[kind]))
    # Planar faces are meshed exactly: V = 40*10*10 - 20*4*4 mm^3 (float round-off only).
    assert mesh.tet_volumes().sum() * 1e9 == pytest.approx(OUTER - CAVITY, rel=1e-9)
    assert np.all(mesh.tet_volumes() > 0)
    assert mesh.cavity_count == 1
    assert mesh.cavity_volumes()[0] * 1e9 == pytest.approx(CAVITY, rel=1e-9)
    assert open_edge_count(mesh.surface_faces) == 0 and open_edge_count(mesh.pressure_faces) == 0
    area = face_area_vectors(mesh.points, mesh.pressure_faces)
    # Closed cavity: sum of area vectors zero to round-off; total area 2(20*4*2 + 4*4) mm^2.
    assert np.abs(area.sum(axis=0)).max() < 1e-12 * np.linalg.norm(area, axis=1).sum()
    assert np.linalg.norm(area, axis=1).sum() * 1e6 == pytest.approx(2 * (80 + 80 + 16), rel=1e-9)
    # The clamp box x <= 5 mm.
    assert np.array_equal(mesh.fixed_nodes, np.flatnonzero(mesh.points[:, 0] <= 0.005 + 1e-12))
    assert np.all(mesh.points[mesh.bottom_nodes, 2] == 0.0)


def test_pressure_faces_by_box(pneunet_tables, gmsh_files):
    scene = import_scene(pneunet_tables, gmsh_files["msh"], pressure_faces="box",
                         pressure_box_mm=[9.0, 2.0, 2.0, 31.0, 8.0, 8.0])
    mesh = build_mesh(scene)
    assert mesh.cavity_count == 1
    assert mesh.cavity_volumes()[0] * 1e9 == pytest.approx(CAVITY, rel=1e-9)


def test_open_pressure_selection_is_refused(pneunet_tables, gmsh_files):
    # Half the cavity: an open face set would push the body as a whole.
    scene = import_scene(pneunet_tables, gmsh_files["msh"], pressure_faces="box",
                         pressure_box_mm=[9.0, 2.0, 2.0, 20.0, 8.0, 8.0])
    with pytest.raises(MeshError, match="open set of faces"):
        build_mesh(scene)


def test_clamp_plane(pneunet_tables, gmsh_files):
    scene = import_scene(pneunet_tables, gmsh_files["msh"])
    tables = scene.data
    tables["clamp"] = {"plane_point_mm": [5.0, 0.0, 0.0], "plane_normal": [1.0, 0.0, 0.0]}
    mesh = build_mesh(scene_from_dict(tables))
    assert np.array_equal(mesh.fixed_nodes, np.flatnonzero(mesh.points[:, 0] <= 0.005 + 1e-12))


def test_npz_round_trip(pneunet_tables, gmsh_files, tmp_path):
    mesh = build_mesh(import_scene(pneunet_tables, gmsh_files["msh"]))
    path = save_mesh(mesh, tmp_path / "m.npz")
    tables = pneunet_tables
    again = build_mesh(import_scene(tables, path, unit="m"))
    assert np.array_equal(again.points, mesh.points) and np.array_equal(again.tets, mesh.tets)
    assert np.array_equal(again.pressure_faces, mesh.pressure_faces)


def test_missing_file_and_bad_extension(pneunet_tables, tmp_path):
    with pytest.raises(MeshError, match="not found"):
        build_mesh(import_scene(pneunet_tables, tmp_path / "none.msh"))
    bad = tmp_path / "m.stl"
    bad.write_text("solid x")
    with pytest.raises(MeshError, match="must be .msh, .vtu or .npz"):
        build_mesh(import_scene(pneunet_tables, bad))
    junk = tmp_path / "junk.msh"
    junk.write_text("not a mesh")
    with pytest.raises(MeshError, match="cannot read mesh"):
        build_mesh(import_scene(pneunet_tables, junk))


def test_surface_only_mesh_is_refused(pneunet_tables, tmp_path):
    import meshio

    path = tmp_path / "tri.vtu"
    meshio.write(str(path), meshio.Mesh(np.eye(3), [("triangle", np.array([[0, 1, 2]]))]))
    with pytest.raises(MeshError, match="has no tetrahedra"):
        build_mesh(import_scene(pneunet_tables, path))


def test_relative_path_from_scene_folder(pneunet_tables, gmsh_files, tmp_path):
    import shutil

    shutil.copy(gmsh_files["msh"], tmp_path / "finger.msh")
    scene_file = tmp_path / "mine.toml"
    scene = import_scene(pneunet_tables, "finger.msh")
    scene_file.write_text(scene.to_toml())
    from warpfinger.scene import load_scene

    assert load_scene(scene_file).geometry.file == tmp_path / "finger.msh"


@pytest.fixture(scope="module")
def gmsh_tetra10(tmp_path_factory):
    """The box with its cavity meshed by gmsh with second-order (10-node) tets."""
    return gmsh_box(tmp_path_factory.mktemp("gmsh10") / "box_cavity_10.msh", 4.0, order=2)


def test_gmsh_tetra10_is_read_with_its_edge_nodes(pneunet_tables, gmsh_tetra10, tmp_path):
    """A gmsh tetra10 file (its own node order; meshio gives VTK's): with [mesh] order = 2
    the quadratic mesh has exactly the file's nodes (the edge nodes rebuilt from the
    corners land on the file's, all faces being planar), and order 1 reads its corners.
    An edge node moved off its edge is refused with one clear error."""
    import meshio

    m = meshio.read(str(gmsh_tetra10))
    quad = m.cells_dict["tetra10"]
    used = np.unique(quad)
    pneunet_tables["mesh"] = {**pneunet_tables.get("mesh", {}), "order": 2}
    mesh = build_mesh(import_scene(pneunet_tables, gmsh_tetra10))
    assert mesh.order == 2 and mesh.tet_count == len(quad)
    assert mesh.node_count == len(used)
    ours = np.unique(np.round(mesh.points * 1e3, 9), axis=0)
    theirs = np.unique(np.round(m.points[used], 9), axis=0)
    assert np.array_equal(ours, theirs)
    # Volumes are those of the corner tets (straight-sided): V = outer - cavity.
    assert mesh.tet_volumes().sum() * 1e9 == pytest.approx(OUTER - CAVITY, rel=1e-9)
    pneunet_tables["mesh"]["order"] = 1
    lin = build_mesh(import_scene(pneunet_tables, gmsh_tetra10))
    assert lin.order == 1 and lin.node_count == len(np.unique(quad[:, :4]))
    # An edge node pushed off its edge by a tenth of the element: curved, refused.
    pts = m.points.copy()
    edge_node = quad[0, 4]
    pts[edge_node] += 0.1 * (pts[quad[0, 1]] - pts[quad[0, 0]])[[1, 2, 0]]
    bad = tmp_path / "curved.vtu"
    meshio.write(str(bad), meshio.Mesh(pts, [("tetra10", quad)]))
    pneunet_tables["mesh"]["order"] = 2
    with pytest.raises(MeshError, match="curved quadratic tets are not supported"):
        build_mesh(import_scene(pneunet_tables, bad))
