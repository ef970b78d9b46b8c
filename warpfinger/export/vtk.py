"""ParaView time series of a case: ``<case>.pvd`` over one ``.vtu`` per frame.

Each ``.vtu`` holds the tetrahedral mesh at its rest positions [m] with

* point data ``displacement_m`` (N, 3): x - X from the rest shape [m] (ParaView: Warp By
  Vector with scale 1 shows the deformed body), and ``displacement_settled_m`` (N, 3),
  measured from the settled state (the first frame) [m];
* cell data, per tetrahedron: ``von_mises_pa`` [Pa] of the compressible Yeoh Cauchy
  stress, ``principal_stretch`` (T, 3), lambda_1 >= lambda_2 >= lambda_3 [-],
  ``max_principal_stretch`` [-] and ``J`` = det F [-].

Linear tets (VTK_TETRA, 10) are constant-strain: F = D_s D_m^-1 from the current and rest
edge matrices. Quadratic ones (a case with 10-column ``tets``) are written as
VTK_QUADRATIC_TETRA (24), whose node order is ours (corners, then the midpoints of edges
01, 12, 02, 03, 13, 23), so ParaView draws them curved; their F varies linearly inside,
and the cell data are those of F at the centroid, the element's volume mean of F
(``warpfinger.sensing.deformation``). The material constants are the case's own (its
saved scene). Each ``.vtu`` is written atomically, and the ``.pvd`` is
rewritten atomically after every frame, so an interrupted export leaves a valid series up
to its last frame. Memory holds one frame.
"""

from __future__ import annotations

from pathlib import Path
import re
from xml.sax.saxutils import quoteattr

import numpy as np

from warpfinger.export.frames import CaseInfo, ExporterBase, ExportError, Frame, StrideFilter


VTK_CELL = {4: ("tetra", 10), 10: ("tetra10", 24)}
"""(meshio cell type, VTK cell type) by nodes per element."""


def rest_shape_inverse(rest_points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """D_m^-1 per tetrahedron, D_m = [X1 - X0, X2 - X0, X3 - X0] (columns) [1/m], (T, 3, 3)."""
    X = np.asarray(rest_points, dtype=np.float64)[tets]
    return np.linalg.inv((X[:, 1:] - X[:, :1]).transpose(0, 2, 1))


def deformation_gradients(points: np.ndarray, tets: np.ndarray, dm_inv: np.ndarray):
    """F = D_s D_m^-1 of every tetrahedron at node ``points`` [m], shape (T, 3, 3)."""
    x = np.asarray(points, dtype=np.float64)[tets]
    return (x[:, 1:] - x[:, :1]).transpose(0, 2, 1) @ dm_inv


def element_fields(F: np.ndarray, material) -> dict[str, np.ndarray]:
    """Per-element von Mises stress [Pa], principal stretches and J of gradients ``F``.

    Args:
        F: Deformation gradients, shape (T, 3, 3).
        material: (C10, C20, C30, K) [Pa].
    """
    from warpfinger.fem.material import principal_stretches, von_mises, yeoh_cauchy

    c10, c20, c30, K = material
    stretch = principal_stretches(F)
    return {"von_mises_pa": von_mises(yeoh_cauchy(F, c10, c20, c30, K)),
            "principal_stretch": stretch, "max_principal_stretch": stretch[:, 0],
            "J": np.linalg.det(F)}


class ExporterVTK(ExporterBase):
    """Writes ``<case>.pvd`` and ``<case>/<case>_NNNNN.vtu`` into a directory, frame by frame.

    Args:
        out_dir: Directory for the series (created if missing).
        frame_stride: Keep every n-th frame passed to :meth:`add_frame` (n >= 1).

    Raises:
        ExportError: For a bad stride, ``out_dir`` being a file, or (at :meth:`begin` /
            :meth:`add_frame`) a case without the volume data (nodes, tets, material).
    """

    def __init__(self, out_dir, *, frame_stride: int = 1):
        self.out_dir = Path(out_dir)
        if self.out_dir.exists() and not self.out_dir.is_dir():
            raise ExportError(f"--vtk {self.out_dir}: exists and is not a directory")
        self._stride = StrideFilter(frame_stride)
        self._info: CaseInfo | None = None
        self.written: list[Path] = []

    def begin(self, info: CaseInfo) -> None:
        """Start the series of one case: an empty ``.pvd`` first, then stale frames go."""
        missing = [n for n, v in (("rest_points_m", info.rest_points), ("tets", info.tets),
                                  ("a readable scene_toml (material)", info.material))
                   if v is None]
        if missing:
            raise ExportError(f"case {info.name}: --vtk needs {', '.join(missing)}, "
                              "which the case file lacks")
        self._info = info
        self._stride.reset()
        tets = np.asarray(info.tets)
        if tets.ndim != 2 or tets.shape[1] not in VTK_CELL:
            raise ExportError(f"case {info.name}: tets of shape {tets.shape}: --vtk writes "
                              "4-node or 10-node tetrahedra")
        if tets.shape[1] == 4:
            self._dm_inv = rest_shape_inverse(info.rest_points, tets)
        else:
            from warpfinger.sensing.deformation import CENTROID, ElementGradients

            self._centroid_F = ElementGradients(info.rest_points, tets, CENTROID)
        self._rest = np.asarray(info.rest_points, dtype=np.float64)
        self._settled = None
        self._entries: list[tuple[float, str]] = []
        stem = info.file_stem
        self.pvd = self.out_dir / f"{stem}.pvd"
        self.frame_dir = self.out_dir / stem
        self.frame_dir.mkdir(parents=True, exist_ok=True)
        self._write_pvd()
        pattern = re.compile(rf"{re.escape(stem)}_\d{{5}}\.vtu")
        for old in self.frame_dir.iterdir():
            if pattern.fullmatch(old.name):
                old.unlink()

    def add_frame(self, frame: Frame) -> None:
        """Write one frame's ``.vtu`` and the ``.pvd`` listing it (if on the stride)."""
        import meshio

        from warpfinger.run.atomic import atomic_write

        info = self._info
        if info is None:
            raise ExportError("ExporterVTK.add_frame before begin")
        if not self._stride.keep():
            return
        if frame.node_points is None:
            raise ExportError(f"case {info.name}: --vtk needs node_points_m, which the "
                              "case file lacks")
        x = np.asarray(frame.node_points, dtype=np.float64)
        if x.shape != self._rest.shape:
            raise ExportError(f"case {info.name}: frame has {x.shape} node positions, the "
                              f"mesh {self._rest.shape}")
        if self._settled is None:
            self._settled = x
        tets = np.asarray(info.tets)
        if tets.shape[1] == 4:
            F = deformation_gradients(x, info.tets, self._dm_inv)
        else:
            F = self._centroid_F.at(x)[:, 0]
        cells = element_fields(F, info.material)
        mesh = meshio.Mesh(
            self._rest, [(VTK_CELL[tets.shape[1]][0], tets)],
            point_data={"displacement_m": x - self._rest,
                        "displacement_settled_m": x - self._settled},
            cell_data={k: [v] for k, v in cells.items()})
        name = f"{info.file_stem}_{len(self._entries):05d}.vtu"
        path = self.frame_dir / name
        with atomic_write(path) as tmp:
            meshio.write(str(tmp), mesh, file_format="vtu")
        self._entries.append((float(frame.time), f"{self.frame_dir.name}/{name}"))
        self._write_pvd()

    def _write_pvd(self) -> None:
        from warpfinger.run.atomic import write_text

        rows = "".join(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(f)}/>\n'
                       for t, f in self._entries)
        text = ('<?xml version="1.0"?>\n'
                '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">\n'
                f"  <Collection>\n{rows}  </Collection>\n</VTKFile>\n")
        write_text(self.pvd, text)

    def end(self) -> Path | None:
        """Finish the open case; return its ``.pvd`` (None if no case was open)."""
        if self._info is None:
            return None
        self._info = None
        self.written.append(self.pvd)
        return self.pvd

    def abort(self) -> None:
        """Stop; the ``.pvd`` keeps listing the frames written so far, all complete."""
        self._info = None

    def close(self) -> list[Path]:
        self.end()
        return self.written


def read_pvd(path) -> list[tuple[float, Path]]:
    """(time [s], .vtu path) of every data set of a ``.pvd``, in file order."""
    import xml.etree.ElementTree as ET

    path = Path(path)
    root = ET.parse(path).getroot()
    return [(float(d.get("timestep")), path.parent / d.get("file"))
            for d in root.iter("DataSet")]


def export_case_vtk(case, out_dir, *, frame_stride: int = 1) -> Path:
    """Write one saved :class:`~warpfinger.run.runs.Case` as ``out_dir/<case>.pvd``."""
    from warpfinger.export.frames import case_frames, case_info

    with ExporterVTK(out_dir, frame_stride=frame_stride) as vtk:
        vtk.begin(case_info(case))
        for frame in case_frames(case, volume=True):
            vtk.add_frame(frame)
        return vtk.end()
