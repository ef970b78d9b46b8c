"""Several independent fingers in one model: one launch per kernel steps all of them.

The meshes of the instances (one design repeated, or several designs of one material) are
concatenated into one :class:`~warpfinger.geometry.mesh.TetMesh` of disjoint bodies: node, tet and
face indices shifted by the instance's node offset, cavity ids by its cavity offset. The
existing per-cavity ``Control.pressure`` then gives every instance its own pressure (or
every chamber of every instance its own), and ``SolverExplicit`` steps them all with the
same kernels. No instance reads another's nodes, and each node receives its element and
face forces in the same order as in a run of its own mesh alone, so at the same time step
a batched trajectory is bit for bit the single one (tests/test_performance.py).

What is shared: the time step (the caller picks it, e.g. the smallest stable step of the
instances: ``stable_dt`` of the batch is that minimum) and the material, gravity and solver
settings of the scene. Bodies overlap in space (no offset, so that positions round exactly
as in a single run): wall contact, which would see the other instances, is not supported.
Linear (4-node) meshes only: :func:`batch_meshes` refuses quadratic ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from warpfinger.errors import WarpfingerError
from warpfinger.geometry.mesh import TetMesh


@dataclass(frozen=True)
class BatchLayout:
    """Where each instance lives in the batched arrays.

    Attributes:
        node_start: First node of each instance, and the node count at the end, (B + 1,).
        tet_start: The same for tets, (B + 1,).
        cavity_start: The same for cavity ids, (B + 1,).
    """

    node_start: np.ndarray
    tet_start: np.ndarray
    cavity_start: np.ndarray

    @property
    def instance_count(self) -> int:
        return int(len(self.node_start) - 1)

    def nodes(self, k: int) -> slice:
        """Node range of instance ``k``."""
        return slice(int(self.node_start[k]), int(self.node_start[k + 1]))

    def split(self, node_array: np.ndarray) -> list[np.ndarray]:
        """A per-node array, shape (node_count, ...), cut into one array per instance."""
        return [node_array[self.nodes(k)] for k in range(self.instance_count)]

    def cavity_pressure(self, pressure) -> np.ndarray:
        """Per-cavity pressures [Pa], (cavity_count,), from one value per instance (B,)
        (every cavity of an instance at its value) or one array per instance."""
        if len(pressure) != self.instance_count:
            raise WarpfingerError(f"{len(pressure)} pressures for {self.instance_count} "
                                  "instances: give one per instance")
        out = np.zeros(int(self.cavity_start[-1]), dtype=np.float64)
        for k, p in enumerate(pressure):
            out[self.cavity_start[k]:self.cavity_start[k + 1]] = p
        return out


def batch_meshes(meshes: list[TetMesh]) -> tuple[TetMesh, BatchLayout]:
    """Concatenate ``meshes`` into one mesh of disjoint bodies, and say where each went."""
    if not meshes:
        raise WarpfingerError("a batch needs at least one mesh")
    orders = sorted({m.order for m in meshes})
    if orders != [1]:
        # Concatenation puts instance 2's corner nodes after instance 1's edge nodes;
        # a quadratic model numbers every corner node before every edge node
        # (geometry.mesh.elevate, fem.model.build_model), and the 6-node cavity faces
        # would need carrying too.
        raise WarpfingerError(f"a batch of element order {orders}: batching takes linear "
                              "(4-node) meshes only; run quadratic (mesh.order = 2) fingers "
                              "one by one")
    node_start = np.cumsum([0] + [m.node_count for m in meshes])
    tet_start = np.cumsum([0] + [m.tet_count for m in meshes])
    cavity_start = np.cumsum([0] + [int(m.cavity_count) for m in meshes])

    def cat(name, offsets):
        parts = [np.asarray(getattr(m, name)).astype(np.int64) + off
                 for m, off in zip(meshes, offsets)]
        return np.concatenate(parts).astype(np.int32)

    nodes = node_start[:-1]
    mesh = TetMesh(
        points=np.concatenate([np.asarray(m.points, dtype=np.float64) for m in meshes]),
        tets=cat("tets", nodes),
        surface_faces=cat("surface_faces", nodes).reshape(-1, 3),
        pressure_faces=cat("pressure_faces", nodes).reshape(-1, 3),
        pressure_face_cavity=cat("pressure_face_cavity", cavity_start[:-1]),
        fixed_nodes=cat("fixed_nodes", nodes),
        bottom_nodes=cat("bottom_nodes", nodes),
        cavity_count=int(cavity_start[-1]),
        chamber_count=int(sum(m.chamber_count for m in meshes)))
    return mesh, BatchLayout(node_start, tet_start, cavity_start)


def build_batch(scene, meshes: list[TetMesh], device: str = "cpu"):
    """The batched model and solver of ``meshes`` with ``scene``'s material and solver.

    Returns:
        (model, solver, layout): a :class:`~warpfinger.fem.model.Model`, its
        :class:`~warpfinger.fem.solvers.explicit.SolverExplicit` (no contact) and the
        :class:`BatchLayout`.
    """
    from warpfinger.fem.model import build_model
    from warpfinger.fem.solvers.explicit import SolverExplicit

    mesh, layout = batch_meshes(meshes)
    model = build_model(scene, mesh, device=device)
    return model, SolverExplicit(model, scene.solver), layout


def run_pressure_steps(model, solver, pressure_of_time, dt: float, steps: int,
                       record_every: int = 0):
    """Step from rest for ``steps`` steps of ``dt`` [s] under cavity pressures.

    Args:
        pressure_of_time: t [s] -> per-cavity pressures [Pa], (cavity_count,) (for a batch:
            ``layout.cavity_pressure`` of the instances' values), set at mid-step as
            ``CaseRunner`` does.
        record_every: Keep the positions every this many steps (0: only the last).

    Returns:
        Positions [m], float64, shape (records, node_count, 3).
    """
    a, b, control = model.state(), model.state(), model.control()
    frames = []
    for n in range(steps):
        control.set_pressure(pressure_of_time((n + 0.5) * dt))
        solver.step(a, b, control, dt)
        a, b = b, a
        if record_every and (n + 1) % record_every == 0:
            frames.append(a.positions())
    solver.check(a, steps, steps * dt)
    if not record_every:
        frames.append(a.positions())
    return np.stack(frames)
