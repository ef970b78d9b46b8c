"""Tetrahedral meshes: the arrays a solver takes, boundary topology, volumes and I/O.

A :class:`TetMesh` is plain numpy arrays in SI units, laid out as the Warp solvers take
them (``tets`` int32 ``(T, 4)``, ``points`` float64 ``(V, 3)``). Conventions:

* every tetrahedron ``(a, b, c, d)`` is positively oriented,
  ``det[b - a, c - a, d - a] > 0``, so its rest volume is that determinant over six;
* boundary triangles are wound so that the right-hand normal points out of the solid;
  on a cavity wall that is into the cavity, which is the direction the pressure pushes;
* with outward winding the divergence theorem ``V = (1/3) sum_f x_f . n_f A_f`` gives
  ``+V`` for the outer surface and ``-V`` for the surface of each enclosed cavity, which is
  how cavities are told from the outside.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from warpfinger.errors import MeshError
from warpfinger.run.atomic import atomic_write

# Faces of a positively oriented tet (a, b, c, d), each wound with its normal outward.
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)


@dataclass(frozen=True, kw_only=True, eq=False)
class TetMesh:
    """A conforming tetrahedral mesh (linear or quadratic) with its boundary data.

    Attributes:
        points: Rest node positions [m], shape (node_count, 3), float64.
        tets: Node indices, shape (tet_count, 4) for linear tets or (tet_count, 10) for
            quadratic ones (corners first, then edge midpoints in VTK order,
            ``warpfinger.fem.elements.p2``), int32, positively oriented.
        surface_faces: Every boundary triangle, shape (surface_face_count, 3), int32,
            wound outward from the solid; on a quadratic mesh each 6-node face appears as
            its four flat triangles (what exports draw and contact touches).
        pressure_faces: Boundary triangles that receive chamber pressure, shape
            (pressure_face_count, 3), int32, wound out of the solid (into the cavity);
            flat triangles as ``surface_faces``.
        pressure_face_cavity: Cavity id of each pressure face, shape (pressure_face_count,),
            int32, ids ``0 .. cavity_count - 1``.
        fixed_nodes: Clamped node indices, shape (fixed_node_count,), int32, sorted.
        bottom_nodes: Nodes on the bottom face ``z = min z``, shape (bottom_node_count,),
            int32, sorted.
        cavity_count: Number of pressurised cavities.
        chamber_count: Number of chambers of the design (0 when unknown or none).
        pressure_faces6: On a quadratic mesh, the 6-node cavity faces (F6, 6) the
            pressure acts on (corners, then the midpoints of edges (0,1), (1,2), (2,0));
            ``pressure_faces`` holds their four flat triangles each, face-major. None on a
            linear mesh.
        pressure_face6_cavity: Cavity id of each 6-node face, (F6,), or None.
    """

    points: np.ndarray
    tets: np.ndarray
    surface_faces: np.ndarray
    pressure_faces: np.ndarray
    pressure_face_cavity: np.ndarray
    fixed_nodes: np.ndarray
    bottom_nodes: np.ndarray
    cavity_count: int
    chamber_count: int = 0
    pressure_faces6: np.ndarray | None = None
    pressure_face6_cavity: np.ndarray | None = None
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def node_count(self) -> int:
        return int(self.points.shape[0])

    @property
    def tet_count(self) -> int:
        return int(self.tets.shape[0])

    @property
    def order(self) -> int:
        """Polynomial order of the elements: 1 (4-node tets) or 2 (10-node tets)."""
        return 2 if self.tets.shape[1] == 10 else 1

    @property
    def corner_tets(self) -> np.ndarray:
        """The corner nodes of every tet, (tet_count, 4): the linear mesh under a quadratic one."""
        return self.tets[:, :4]

    def tet_volumes(self) -> np.ndarray:
        """Signed rest volume of every tet [m^3], shape (tet_count,)."""
        return tet_volumes(self.points, self.tets)

    def cavity_volumes(self) -> np.ndarray:
        """Rest volume of each cavity [m^3], shape (cavity_count,), from its pressure faces."""
        return cavity_volumes(self.points, self.pressure_faces, self.pressure_face_cavity,
                              self.cavity_count)

    def locator(self) -> "Locator":
        """A :class:`Locator` for material points of the rest body (built once, cached)."""
        if "locator" not in self._cache:
            self._cache["locator"] = Locator(self.points, self.tets)
        return self._cache["locator"]

    def summary(self) -> dict:
        """Counts and volumes, in mm^3 for volumes, as printed by ``warpfinger mesh``."""
        vols = self.tet_volumes()
        cav = self.cavity_volumes()
        return {
            "node_count": self.node_count,
            "tet_count": self.tet_count,
            "surface_face_count": int(self.surface_faces.shape[0]),
            "pressure_face_count": int(self.pressure_faces.shape[0]),
            "fixed_node_count": int(self.fixed_nodes.shape[0]),
            "bottom_node_count": int(self.bottom_nodes.shape[0]),
            "chamber_count": int(self.chamber_count),
            "cavity_count": int(self.cavity_count),
            "solid_volume_mm3": float(vols.sum() * 1e9),
            "cavity_volume_mm3": float(cav.sum() * 1e9),
            "cavity_volumes_mm3": [float(v * 1e9) for v in cav],
            "min_tet_volume_mm3": float(vols.min() * 1e9),
            "max_tet_volume_mm3": float(vols.max() * 1e9),
        }


def tet_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes ``det[b - a, c - a, d - a] / 6`` [m^3], shape (tet_count,), of the
    corner tetrahedra (exact for straight-sided quadratic tets too)."""
    p = points[np.asarray(tets)[:, :4]]
    edges = p[:, 1:, :] - p[:, :1, :]
    return np.linalg.det(edges.transpose(0, 2, 1)) / 6.0


def face_area_vectors(points: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area vectors ``(x1 - x0) x (x2 - x0) / 2`` [m^2], shape (face_count, 3)."""
    p = points[faces]
    return 0.5 * np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])


def enclosed_volumes(points: np.ndarray, faces: np.ndarray, labels: np.ndarray,
                     count: int) -> np.ndarray:
    """Signed volume ``(1/6) sum x0 . (x1 x x2)`` enclosed by each labelled face set [m^3]."""
    p = points[faces]
    contrib = np.einsum("ij,ij->i", p[:, 0], np.cross(p[:, 1], p[:, 2])) / 6.0
    return np.bincount(labels, weights=contrib, minlength=count)


def cavity_volumes(points, pressure_faces, pressure_face_cavity, cavity_count) -> np.ndarray:
    """Volume of each cavity [m^3]: minus the volume its (outward-from-solid) faces enclose."""
    if cavity_count == 0:
        return np.zeros(0)
    return -enclosed_volumes(points, pressure_faces, pressure_face_cavity, cavity_count)


def orient_tets(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Return ``tets`` with negatively oriented elements flipped; reject degenerate ones."""
    tets = np.array(tets, dtype=np.int32, copy=True)
    vols = tet_volumes(points, tets)
    scale = np.abs(vols).max() if vols.size else 1.0
    degenerate = np.flatnonzero(np.abs(vols) <= 1e-12 * scale)
    if degenerate.size:
        raise MeshError(f"tet {int(degenerate[0])} has zero volume "
                        f"({degenerate.size} degenerate tets in all)")
    neg = vols < 0
    tets[neg, 2], tets[neg, 3] = tets[neg, 3].copy(), tets[neg, 2].copy()
    return tets


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """Triangles that belong to exactly one tet, wound outward, shape (face_count, 3).

    Raises:
        MeshError: if a triangle is shared by more than two tets (non-conforming mesh).
    """
    faces = tets[:, TET_FACES].reshape(-1, 3)
    keys = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    if counts.max(initial=0) > 2:
        raise MeshError("a triangle is shared by more than two tets: the mesh is not conforming")
    on_boundary = counts[inverse.ravel()] == 1
    return faces[on_boundary].astype(np.int32)


def face_components(faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components of a triangle set, joined through shared edges."""
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, edge_id = np.unique(edges, axis=0, return_inverse=True)
    edge_id = edge_id.ravel()
    face_id = np.repeat(np.arange(len(faces)), 3)
    # Bipartite face-edge graph: faces are 0..F-1, edges F..F+E-1.
    n = len(faces) + edge_id.max(initial=-1) + 1
    graph = coo_matrix((np.ones(len(face_id)), (face_id, len(faces) + edge_id)), shape=(n, n))
    count, labels = connected_components(graph, directed=False)
    labels = labels[: len(faces)]
    _, labels = np.unique(labels, return_inverse=True)
    return int(labels.max(initial=-1) + 1), labels.astype(np.int64)


def open_edge_count(faces: np.ndarray) -> int:
    """Number of edges not shared by exactly two triangles of ``faces`` (0 for a closed surface)."""
    edges = np.sort(faces[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.count_nonzero(counts != 2))


def split_cavities(points: np.ndarray, surface: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Find the enclosed cavities of a single body from its boundary surface.

    Each edge-connected component of the surface is closed; the one enclosing positive
    volume is the outside, each one enclosing negative volume is a cavity wall.

    Returns:
        (cavity_faces, cavity_ids, cavity_count), cavity ids ordered by the cavity's
        centroid x (then y, z), so that they are reproducible.

    Raises:
        MeshError: if the body is in several pieces or its surface is open.
    """
    if open_edge_count(surface):
        raise MeshError(f"the boundary surface is open ({open_edge_count(surface)} edges "
                        "not shared by exactly two boundary triangles)")
    count, labels = face_components(surface)
    vol = enclosed_volumes(points, surface, labels, count)
    outer = np.flatnonzero(vol > 0)
    if outer.size != 1:
        raise MeshError(f"the mesh has {outer.size} separate bodies; warpfinger needs one")
    inner = np.flatnonzero(vol < 0)
    centroids = np.array([points[surface[labels == c]].reshape(-1, 3).mean(axis=0)
                          for c in inner]).reshape(-1, 3)
    order = inner[np.lexsort(centroids.T[::-1])] if inner.size else inner
    remap = np.full(count, -1)
    remap[order] = np.arange(order.size)
    mask = remap[labels] >= 0
    return surface[mask], remap[labels[mask]].astype(np.int32), int(order.size)


class Locator:
    """Maps material points of the rest body to an element and interpolation weights.

    A material point ``X`` lies in tet ``e`` with barycentric coordinates ``b`` (``b >= 0``,
    ``sum b = 1``) of its corners; any nodal field (current positions, displacements) is
    then read at ``X`` as ``sum_a w_a u_a`` over the element's nodes, with ``w_a`` the
    element's shape functions at ``X``: ``w = b`` for linear tets, the ten quadratic shape
    functions for 10-node tets (``warpfinger.fem.elements.p2``; some are negative).
    """

    def __init__(self, points: np.ndarray, tets: np.ndarray):
        self.points = np.asarray(points, dtype=np.float64)
        self.tets = np.asarray(tets)
        p = self.points[self.tets[:, :4]]
        self._origin = p[:, 0]
        self._inverse = np.linalg.inv((p[:, 1:] - p[:, :1]).transpose(0, 2, 1))
        self._lo = p.min(axis=1)
        self._hi = p.max(axis=1)
        self._tol = 1e-9 * float(np.ptp(self.points, axis=0).max())

    def locate(self, material_points) -> tuple[np.ndarray, np.ndarray]:
        """Element index (n,) int32 and weights (n, k) of each point [m], shape (n, 3), k the
        nodes per element (4 or 10).

        A point on a face shared by several tets gets the one where it lies deepest.

        Raises:
            MeshError: if a point is not inside the rest body.
        """
        pts = np.atleast_2d(np.asarray(material_points, dtype=np.float64))
        elems = np.empty(len(pts), dtype=np.int32)
        weights = np.empty((len(pts), 4))
        for n, x in enumerate(pts):
            cand = np.flatnonzero(np.all((x >= self._lo - self._tol) & (x <= self._hi + self._tol),
                                         axis=1))
            b = np.einsum("kij,kj->ki", self._inverse[cand], x - self._origin[cand])
            w = np.column_stack((1.0 - b.sum(axis=1), b))
            best = int(np.argmax(w.min(axis=1))) if cand.size else -1
            if best < 0 or w[best].min() < -1e-6:
                mm = ", ".join(f"{v * 1e3:.3f}" for v in x)
                raise MeshError(f"material point ({mm}) mm is outside the rest body")
            elems[n] = cand[best]
            weights[n] = np.clip(w[best], 0.0, None) / np.clip(w[best], 0.0, None).sum()
        if self.tets.shape[1] == 10:
            from warpfinger.fem.elements.p2 import TetP2

            return elems, TetP2.shape(weights[:, 1:])
        return elems, weights

    def interpolate(self, nodal: np.ndarray, elems: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """Read a nodal field at located points: ``nodal[..., tets[elems], :]`` weighted.

        Args:
            nodal: Field at the nodes, shape (..., node_count, k), e.g. positions per frame.
            elems, weights: From :meth:`locate`.

        Returns:
            The field at the points, shape (..., n, k).
        """
        return np.einsum("...nik,ni->...nk", nodal[..., self.tets[elems], :], weights)


def elevate(mesh: TetMesh) -> TetMesh:
    """The quadratic (10-node) mesh of a linear one: a node at every edge midpoint.

    Corner nodes keep their indices (node i of ``mesh`` is node i of the result) and the
    midpoints follow, in the order of the sorted unique edges, so the numbering is
    reproducible. A midpoint is clamped (or on the bottom face) when both ends of its edge
    are: the clamp rules are convex regions (a half-space or a box) and the bottom a
    plane. Exact for straight-sided tets, which every built-in geometry has.
    """
    from warpfinger.fem.elements.p2 import EDGES, TetP2

    if mesh.order != 1:
        raise MeshError("elevate: the mesh is already quadratic")
    tets = np.asarray(mesh.tets, dtype=np.int64)
    n = mesh.node_count
    pairs = np.sort(tets[:, list(EDGES)], axis=2)                       # (T, 6, 2)
    keys = pairs[..., 0] * n + pairs[..., 1]
    uniq, inverse = np.unique(keys.ravel(), return_inverse=True)
    ends = np.column_stack([uniq // n, uniq % n])
    points = np.concatenate([mesh.points, 0.5 * (mesh.points[ends[:, 0]]
                                                 + mesh.points[ends[:, 1]])])
    tets10 = np.concatenate([tets, n + inverse.reshape(-1, 6)], axis=1).astype(np.int32)

    def midpoint_of(a, b):
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        return n + np.searchsorted(uniq, lo.astype(np.int64) * n + hi)

    def faces6(faces):
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        mids = [midpoint_of(f[:, i], f[:, j]) for i, j in ((0, 1), (1, 2), (2, 0))]
        return np.column_stack([f, *mids]).astype(np.int32)

    def both_ends(nodes):
        flag = np.zeros(n, dtype=bool)
        flag[np.asarray(nodes, dtype=np.int64)] = True
        extra = n + np.flatnonzero(flag[ends[:, 0]] & flag[ends[:, 1]])
        return np.concatenate([np.asarray(nodes, dtype=np.int64), extra]).astype(np.int32)

    surface6 = faces6(mesh.surface_faces)
    pressure6 = faces6(mesh.pressure_faces)
    cavity = np.asarray(mesh.pressure_face_cavity, dtype=np.int32)
    return TetMesh(points=points, tets=tets10,
                   surface_faces=TetP2.flat_triangles(surface6).astype(np.int32),
                   pressure_faces=TetP2.flat_triangles(pressure6).astype(np.int32),
                   pressure_face_cavity=np.repeat(cavity, 4),
                   fixed_nodes=np.sort(both_ends(mesh.fixed_nodes)),
                   bottom_nodes=np.sort(both_ends(mesh.bottom_nodes)),
                   cavity_count=mesh.cavity_count, chamber_count=mesh.chamber_count,
                   pressure_faces6=pressure6, pressure_face6_cavity=cavity)


def save_mesh(mesh: TetMesh, path) -> Path:
    """Write ``mesh`` to ``.npz`` (warpfinger arrays) or ``.vtu`` (ParaView), atomically."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npz", ".vtu"):
        raise MeshError(f"cannot write mesh to '{path}': the extension must be .npz or .vtu")
    with atomic_write(path) as tmp:
        if suffix == ".npz":
            with open(tmp, "wb") as f:
                np.savez_compressed(
                    f, points=mesh.points, tets=mesh.tets, surface_faces=mesh.surface_faces,
                    pressure_faces=mesh.pressure_faces,
                    pressure_face_cavity=mesh.pressure_face_cavity,
                    fixed_nodes=mesh.fixed_nodes, bottom_nodes=mesh.bottom_nodes,
                    cavity_count=np.int32(mesh.cavity_count),
                    chamber_count=np.int32(mesh.chamber_count),
                    **({} if mesh.pressure_faces6 is None else {
                        "pressure_faces6": mesh.pressure_faces6,
                        "pressure_face6_cavity": mesh.pressure_face6_cavity}))
        else:
            _write_vtu(mesh, tmp)
    return path


def _write_vtu(mesh: TetMesh, path: Path) -> None:
    import meshio

    fixed = np.zeros(mesh.node_count, dtype=np.int32)
    fixed[mesh.fixed_nodes] = 1
    cells = [("tetra10" if mesh.order == 2 else "tetra", mesh.tets),
             ("triangle", mesh.pressure_faces)]
    cavity = [np.full(mesh.tet_count, -1, dtype=np.int32), mesh.pressure_face_cavity]
    meshio.write(str(path), meshio.Mesh(mesh.points, cells, point_data={"fixed": fixed},
                                        cell_data={"cavity_id": cavity}), file_format="vtu")
