"""Exact conforming tetrahedral meshes of box-built solids.

The solid is a bounding box minus void boxes (:mod:`warpfinger.geometry.boxes`). Every face
of every box lies on a plane of a rectilinear grid: the breakpoints of each axis, each
interval split into ``max(ceil(length / h), min_layers)`` equal cells. A cell is solid
unless its centre lies in a void box, so the meshed solid is the exact solid, and each
solid cell is cut into six tetrahedra along its main diagonal (the Kuhn, or
Freudenthal, subdivision). All cells use the same diagonal direction, so each shared
cell face is cut along the same diagonal on both sides and the mesh is conforming.
Because every interval gets at least ``min_layers`` cells, every wall (a union of
intervals) is at least ``min_layers`` elements thick.

``h`` bounds the grid spacing (the cell edge), not the tet edge: a tet's longest edge is
the diagonal of its cell, up to ``sqrt(3) h``.
"""

from __future__ import annotations

import math

import numpy as np

from warpfinger.geometry.boxes import BoxSolid
from warpfinger.geometry.mesh import TetMesh, boundary_faces, orient_tets, split_cavities

# Kuhn subdivision of the unit cube: one tet per permutation of the axes, walking
# from corner (0,0,0) to (1,1,1) one axis at a time. Corner index = i + 2 j + 4 k.
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7],
                  [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]], dtype=np.int64)


def grid_axes(breaks, max_size, min_layers: int) -> list[np.ndarray]:
    """Node coordinates per axis [m]: each break interval cut into equal cells no longer
    than ``max_size`` [m] (one spacing, or one per axis x, y, z)."""
    sizes = np.broadcast_to(np.asarray(max_size, dtype=float), (3,))
    axes = []
    for b, max_size in zip(breaks, sizes):
        pieces = []
        for lo, hi in zip(b[:-1], b[1:]):
            cells = max(math.ceil((hi - lo) / max_size - 1e-9), min_layers)
            pieces.append(np.linspace(lo, hi, cells + 1)[:-1])
        pieces.append(b[-1:])
        axes.append(np.concatenate(pieces))
    return axes


def solid_cells(solid: BoxSolid, axes) -> np.ndarray:
    """Boolean mask of solid cells, shape (nx, ny, nz)."""
    centres = [0.5 * (a[1:] + a[:-1]) for a in axes]
    solid_mask = np.ones([len(c) for c in centres], dtype=bool)
    for lo, hi in solid.voids:
        inside = [(c > lo[i]) & (c < hi[i]) for i, c in enumerate(centres)]
        solid_mask &= ~(inside[0][:, None, None] & inside[1][None, :, None]
                        & inside[2][None, None, :])
    return solid_mask


def mesh_solid(solid: BoxSolid, *, max_size: float, min_layers: int,
               clamp=None) -> TetMesh:
    """Mesh a box-built solid with conforming linear tets.

    Args:
        solid: The solid and its grid breakpoints.
        max_size: Largest grid spacing [m], or one per axis (x, y, z).
        min_layers: Least number of cells across any break interval (and so any wall).
        clamp: A callable ``points (V, 3) -> bool mask`` of fixed nodes, or None.

    Returns:
        The mesh, with unused grid nodes removed and cavities found from the surface.
    """
    axes = grid_axes(solid.breaks, max_size, min_layers)
    cells = np.argwhere(solid_cells(solid, axes))
    shape = np.array([len(a) for a in axes])
    # Grid node id of each cell corner, corner c = i + 2 j + 4 k.
    offsets = np.array([[c & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
    corners = cells[:, None, :] + offsets[None, :, :]
    corner_ids = (corners[..., 0] * shape[1] + corners[..., 1]) * shape[2] + corners[..., 2]
    tets_grid = corner_ids[:, _KUHN].reshape(-1, 4)
    used, tets = np.unique(tets_grid, return_inverse=True)
    tets = tets.reshape(-1, 4)
    ijk = np.column_stack(np.unravel_index(used, shape))
    points = np.column_stack([axes[i][ijk[:, i]] for i in range(3)])
    tets = orient_tets(points, tets)
    surface = boundary_faces(tets)
    pressure_faces, cavity_ids, cavity_count = split_cavities(points, surface)
    fixed = np.flatnonzero(clamp(points)) if clamp is not None else np.zeros(0, dtype=np.int64)
    z0 = solid.extent[0][2]
    bottom = np.flatnonzero(np.abs(points[:, 2] - z0) <= 1e-12)
    return TetMesh(points=points, tets=tets, surface_faces=surface,
                   pressure_faces=pressure_faces, pressure_face_cavity=cavity_ids,
                   fixed_nodes=fixed.astype(np.int32), bottom_nodes=bottom.astype(np.int32),
                   cavity_count=cavity_count, chamber_count=solid.chamber_count)


def clamp_mask(clamp):
    """The fixed-node predicate of a :class:`warpfinger.scene.ClampConfig`."""
    tol = 1e-12
    if clamp.length is not None:
        return lambda p: p[:, 0] <= clamp.length + tol
    if clamp.box is not None:
        lo, hi = np.array(clamp.box[:3]), np.array(clamp.box[3:])
        return lambda p: np.all((p >= lo - tol) & (p <= hi + tol), axis=1)
    point, normal = np.array(clamp.plane_point), np.array(clamp.plane_normal)
    normal = normal / np.linalg.norm(normal)
    return lambda p: (p - point) @ normal <= tol


def build_mesh(scene, *, max_size: float | None = None) -> TetMesh:
    """The mesh of a scene: meshed from its geometry, or imported from its file.

    Args:
        scene: A :class:`warpfinger.scene.Scene`.
        max_size: Grid spacing [m] instead of the scene's ``[mesh] max_size_mm`` (or one per axis).
    """
    from warpfinger.geometry.boxes import beam_solid, pneunet_solid, with_x_planes
    from warpfinger.geometry.mesh_import import import_mesh

    from warpfinger.geometry.mesh import elevate

    geo, mask = scene.geometry, clamp_mask(scene.clamp)
    order = getattr(scene.mesh, "order", 1)
    if geo.kind == "import":
        mesh = import_mesh(geo, mask)
        return elevate(mesh) if order == 2 and mesh.order == 1 else mesh
    solid = pneunet_solid(geo) if geo.kind == "pneunet" else beam_solid(geo)
    if scene.clamp.length is not None:
        # The clamp edge on a grid plane: the clamp is a face of elements, not a staircase.
        solid = with_x_planes(solid, [scene.clamp.length])
    h = scene.mesh.max_size if max_size is None else max_size
    mesh = mesh_solid(solid, max_size=h, min_layers=scene.mesh.min_layers, clamp=mask)
    return elevate(mesh) if order == 2 else mesh


def expected_volumes(scene) -> tuple[float, float] | None:
    """Closed-form (solid, cavity) volumes [m^3] of a built-in geometry, or None."""
    from warpfinger.geometry.boxes import pneunet_volumes

    geo = scene.geometry
    if geo.kind == "pneunet":
        return pneunet_volumes(geo)
    if geo.kind == "box":
        return geo.length * geo.width * geo.height, 0.0
    return None
