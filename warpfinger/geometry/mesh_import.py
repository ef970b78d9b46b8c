"""Reading a user's own tetrahedral mesh (``.msh``, ``.vtu``, ``.npz``) into a :class:`TetMesh`.

The mesh must be in the finger frame (x from the clamp toward the tip, z up from the
bottom face). The clamp and the pressure faces come from the scene's rules: a box or a
plane for the clamp; for the pressure, every enclosed inner surface (``inner``), the
boundary faces inside a box (``box``), or none.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from warpfinger.errors import MeshError
from warpfinger.geometry.mesh import (TetMesh, boundary_faces, face_components, open_edge_count,
                             orient_tets, split_cavities)


def read_tets(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Node positions (file units) and tets of a mesh file, unused nodes dropped."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file '{path}' not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".npz":
            with np.load(path) as data:
                if "points" not in data or "tets" not in data:
                    raise MeshError(f"'{path}' needs arrays 'points' and 'tets'")
                points, tets = np.asarray(data["points"], float), np.asarray(data["tets"])
        elif suffix in (".msh", ".vtu"):
            import meshio

            m = meshio.read(str(path))
            blocks = [c.data for c in m.cells if c.type == "tetra"]
            quad = [c.data for c in m.cells if c.type == "tetra10"]
            if not blocks and not quad:
                kinds = sorted({c.type for c in m.cells})
                raise MeshError(f"'{path}' has no tetrahedra (cell types: {kinds})")
            points = np.asarray(m.points, float)
            if quad:
                # meshio gives tetra10 in VTK node order (it reorders gmsh's 8 and 9).
                tets = np.concatenate(quad)
                _check_straight(points, tets, path)
                tets = np.concatenate(blocks + [tets[:, :4]]) if blocks else tets[:, :4]
            else:
                tets = np.concatenate(blocks)
        else:
            raise MeshError(f"cannot read mesh '{path}': the extension must be .msh, .vtu or .npz")
    except MeshError:
        raise
    except (Exception, SystemExit) as exc:  # meshio exits on some corrupt files
        raise MeshError(f"cannot read mesh '{path}': {exc}") from None
    if points.ndim != 2 or points.shape[1] != 3 or tets.ndim != 2 or tets.shape[1] != 4:
        raise MeshError(f"'{path}': points must be (V, 3) and tets (T, 4)")
    if not np.all(np.isfinite(points)):
        raise MeshError(f"'{path}': node coordinates must be finite")
    if tets.size == 0 or tets.min() < 0 or tets.max() >= len(points):
        raise MeshError(f"'{path}': tet node indices must lie in 0 .. {len(points) - 1}")
    used, tets = np.unique(tets, return_inverse=True)
    return points[used], tets.reshape(-1, 4).astype(np.int32)


def _check_straight(points: np.ndarray, tets10: np.ndarray, path) -> None:
    """Refuse 10-node tets whose edge nodes are off their edges' midpoints: warpfinger
    rebuilds the quadratic nodes from the corners (``[mesh] order = 2``)."""
    from warpfinger.fem.elements.p2 import EDGES

    if tets10.size == 0 or tets10.min() < 0 or tets10.max() >= len(points):
        raise MeshError(f"'{path}': tet node indices must lie in 0 .. {len(points) - 1}")
    ends = np.asarray(EDGES)
    mid = 0.5 * (points[tets10[:, ends[:, 0]]] + points[tets10[:, ends[:, 1]]])
    off = np.linalg.norm(points[tets10[:, 4:]] - mid, axis=2)
    scale = float(np.ptp(points, axis=0).max())
    if off.max(initial=0.0) > 1e-6 * scale:
        e = int(np.argmax(off.max(axis=1)))
        raise MeshError(f"'{path}': 10-node tet {e} has an edge node "
                        f"{off[e].max() / scale:.1e} of the mesh size off its edge's "
                        "midpoint; curved quadratic tets are not supported (warpfinger "
                        "rebuilds edge nodes from the corners with [mesh] order = 2)")


def _check_duplicates(points: np.ndarray, path) -> None:
    scale = float(np.ptp(points, axis=0).max())
    keys = np.round(points / (1e-9 * scale)).astype(np.int64)
    if len(np.unique(keys, axis=0)) != len(points):
        raise MeshError(f"'{path}' has duplicate nodes (coincident positions); merge them first")


def import_mesh(geometry, clamp_mask) -> TetMesh:
    """Build a :class:`TetMesh` from a scene's ``[geometry] kind = "import"`` settings.

    Args:
        geometry: A :class:`warpfinger.scene.ImportGeometry`.
        clamp_mask: Callable ``points (V, 3) [m] -> bool mask`` of fixed nodes.
    """
    points, tets = read_tets(geometry.file)
    if geometry.unit == "mm":
        points = points / 1000.0
    _check_duplicates(points, geometry.file)
    tets = orient_tets(points, tets)
    surface = boundary_faces(tets)
    if geometry.pressure_faces == "inner":
        faces, cavity, count = split_cavities(points, surface)
    elif geometry.pressure_faces == "box":
        lo, hi = np.array(geometry.pressure_box[:3]), np.array(geometry.pressure_box[3:])
        inside = np.all((points >= lo - 1e-12) & (points <= hi + 1e-12), axis=1)
        faces = surface[np.all(inside[surface], axis=1)]
        if not len(faces):
            raise MeshError("[geometry] pressure_box_mm selects no boundary face of the mesh")
        count, cavity = face_components(faces)
        cavity = cavity.astype(np.int32)
        if open_edge_count(faces):
            raise MeshError("[geometry] pressure_box_mm selects an open set of faces: a "
                            "pressurised cavity must be closed, or it pushes the body")
    else:
        faces, cavity, count = np.zeros((0, 3), np.int32), np.zeros(0, np.int32), 0
    fixed = np.flatnonzero(clamp_mask(points)).astype(np.int32)
    if fixed.size == 0:
        raise MeshError("the [clamp] rule selects no node of the mesh")
    zmin = points[:, 2].min()
    bottom = np.flatnonzero(points[:, 2] <= zmin + 1e-9 * np.ptp(points)).astype(np.int32)
    return TetMesh(points=points, tets=tets, surface_faces=surface, pressure_faces=faces,
                   pressure_face_cavity=cavity, fixed_nodes=fixed, bottom_nodes=bottom,
                   cavity_count=count)
