"""The static simulation model on a Warp device, and the State and Control it hands out.

``build_model(scene, mesh)`` turns a scene and its :class:`~warpfinger.geometry.mesh.TetMesh` into a
:class:`Model`: struct-of-arrays on the device (float32 geometry, int32 topology) plus the
host copies that tests and readouts need. ``model.state()`` allocates what a solver step
changes (positions, velocities, forces, nodal scratch); ``model.control()`` the inputs
(chamber pressures, a point force, prescribed positions of constrained DOFs).

The reference geometry is rounded to float32 *first*, and the inverse shape matrices,
volumes and masses are computed in float64 from the rounded positions, so that the rest
state is force-free to float32 rounding of F = Ds Dm^-1 (about 1e-7), not of the
coordinates (which would put a strain of ulp(x) / h, about 1e-5, into the rest state).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from warpfinger.errors import MeshError
from warpfinger.fem.elements import ELEMENT_FAMILIES, ElementFamily

DOF_X, DOF_Y, DOF_Z = 1, 2, 4
"""Bits of :attr:`Model.fixed_mask`; a clamped node has all three (7)."""
DOF_ALL = DOF_X | DOF_Y | DOF_Z

_AXIS_BITS = {"x": DOF_X, "y": DOF_Y, "z": DOF_Z}


@dataclass(eq=False)
class State:
    """What a solver step reads and writes; callers swap two of these."""

    particle_q: wp.array
    """Node positions [m], shape (node_count,), wp.vec3 (float32)."""
    particle_q_lo: wp.array
    """Low-order part of the positions [m], shape (node_count,), wp.vec3: the position is
    the compensated sum particle_q + particle_q_lo (|lo| <= ulp(q) / 2), so that steps far
    below float32 resolution of the coordinates still add up. Zero at rest."""
    particle_qd: wp.array
    """Node velocities [m/s], shape (node_count,), wp.vec3."""
    particle_f: wp.array
    """Node forces without gravity [N], shape (node_count,), wp.vec3: elastic + pressure +
    point load, as last computed at ``particle_q`` (``SolverExplicit.compute_forces``)."""
    node_volume: wp.array
    """Current nodal volume v_a = sum_e v_e / 4 [m^3], shape (node_count,), float32
    (scratch of the nodal volumetric scheme)."""

    def assign(self, other: State) -> None:
        """Copy every array of ``other`` into this state."""
        for name in ("particle_q", "particle_q_lo", "particle_qd", "particle_f",
                     "node_volume"):
            wp.copy(getattr(self, name), getattr(other, name))

    def positions(self) -> np.ndarray:
        """Node positions q + q_lo [m], shape (node_count, 3), float64 host copy."""
        return (self.particle_q.numpy().astype(np.float64)
                + self.particle_q_lo.numpy().astype(np.float64))

    def set_positions(self, positions) -> None:
        """Set the positions [m], shape (node_count, 3), split into float32 q + q_lo."""
        x = np.asarray(positions, dtype=np.float64)
        q = x.astype(np.float32)
        self.particle_q.assign(q)
        self.particle_q_lo.assign((x - q.astype(np.float64)).astype(np.float32))

    def velocities(self) -> np.ndarray:
        """Node velocities [m/s], shape (node_count, 3), float64 host copy."""
        return self.particle_qd.numpy().astype(np.float64)

    def forces(self) -> np.ndarray:
        """Node forces [N], shape (node_count, 3), float64 host copy."""
        return self.particle_f.numpy().astype(np.float64)


@dataclass(eq=False)
class Control:
    """Inputs of a step: loads and prescribed positions."""

    pressure: wp.array
    """Gauge pressure of each cavity [Pa], shape (cavity_count,), float32."""
    point_force: wp.array
    """Point force [N], shape (1,), wp.vec3, spread over ``Model.load_nodes`` with
    ``Model.load_weights`` (zero when the model has no load nodes)."""
    target: wp.array
    """Prescribed positions [m], shape (node_count,), wp.vec3: a constrained component
    (``Model.fixed_mask``) is held at this value. Starts as the rest positions."""

    def set_pressure(self, pressure) -> None:
        """Set every cavity to one pressure, or each to its own [Pa]."""
        values = np.broadcast_to(np.asarray(pressure, dtype=np.float32), self.pressure.shape)
        self.pressure.assign(np.ascontiguousarray(values))

    def set_point_force(self, force) -> None:
        """Set the point force [N], a 3-vector."""
        self.point_force.assign(np.asarray(force, dtype=np.float32).reshape(1, 3))

    def set_target(self, positions) -> None:
        """Set the prescribed positions [m], shape (node_count, 3)."""
        self.target.assign(np.asarray(positions, dtype=np.float32))


@dataclass(eq=False)
class Model:
    """A tetrahedral body on a Warp device: geometry, material, constraints, loads."""

    device: wp.context.Device
    mesh: object
    """The :class:`~warpfinger.geometry.mesh.TetMesh` it was built from (host, float64)."""
    node_count: int
    tet_count: int
    pressure_face_count: int
    cavity_count: int

    rest_positions: wp.array
    """Rest node positions [m], shape (node_count,), wp.vec3 (float32)."""
    tet_indices: wp.array
    """Node indices of each tet, shape (tet_count, 4), int32, positively oriented."""
    tet_dm_inv: wp.array
    """Inverse rest shape matrices Dm^-1 [1/m], shape (tet_count,), wp.mat33."""
    tet_rest_volume: wp.array
    """Rest volume V_e [m^3], shape (tet_count,), float32."""
    node_mass: wp.array
    """Lumped mass m_a = sum_e rho V_e / 4 [kg], shape (node_count,), float32."""
    node_inv_mass: wp.array
    """1 / m_a [1/kg], shape (node_count,), float32."""
    node_rest_volume: wp.array
    """Nodal rest volume V_a = sum_e V_e / 4 [m^3], shape (node_count,), float32."""
    fixed_mask: wp.array
    """Constrained DOFs per node, shape (node_count,), int32 bitmask: 1 x, 2 y, 4 z;
    7 for the scene's clamped nodes, 0 free. Nonzero means "not free"."""
    pressure_faces: wp.array
    """Cavity wall triangles, shape (pressure_face_count, 3), int32, wound out of the solid."""
    pressure_face_cavity: wp.array
    """Cavity id of each pressure face, shape (pressure_face_count,), int32."""
    load_nodes: wp.array
    """Nodes that carry the point force, shape (load_node_count,), int32."""
    load_weights: wp.array
    """Share of the point force per load node, shape (load_node_count,), float32, sum 1."""
    gravity: wp.vec3
    """Gravitational acceleration [m/s^2]."""
    c10: float
    """Yeoh C10 [Pa]."""
    c20: float
    """Yeoh C20 [Pa]."""
    c30: float
    """Yeoh C30 [Pa]."""
    bulk: float
    """Bulk modulus K [Pa] of U(J) = K/2 (J - 1)^2."""
    density: float
    """Mass density rho [kg/m^3]."""

    rest_positions_np: np.ndarray = field(repr=False)
    """Rest positions as used on the device (float32-rounded), float64, (node_count, 3)."""
    node_mass_np: np.ndarray = field(repr=False)
    """Lumped masses [kg], float64, (node_count,)."""
    tet_rest_volume_np: np.ndarray = field(repr=False)
    """Rest volumes [m^3], float64, (tet_count,)."""
    fixed_mask_np: np.ndarray = field(repr=False)
    """Host copy of :attr:`fixed_mask`."""
    element: type[ElementFamily] = ELEMENT_FAMILIES[1]
    """The element family of ``tet_indices`` (``warpfinger.fem.elements``)."""
    corner_count: int = 0
    """Nodes that are element corners: nodes 0 .. corner_count - 1 (all nodes for P1;
    the quadratic mesh numbers its edge nodes after them, ``geometry.mesh.elevate``)."""
    qp_gradients_np: np.ndarray | None = field(default=None, repr=False)
    """Quadratic elements: dN_a/dX at the element rule's points [1/m], (E, q, 10, 3),
    float64 (``ElementFamily.rest_gradients``); None for P1."""
    qp_weights_np: np.ndarray | None = field(default=None, repr=False)
    """Quadratic elements: quadrature weight times det dX/dxi [m^3], (E, q)."""
    qp_gradients: wp.array | None = None
    """Device copy of ``qp_gradients_np``, (E * q * 10,) wp.vec3 (float32), or None."""
    qp_weights: wp.array | None = None
    """Device copy of ``qp_weights_np``, (E * q,) float32, or None."""
    pressure_faces6: wp.array | None = None
    """Quadratic elements: the 6-node cavity faces, (F6, 6) int32, or None."""
    pressure_face6_cavity: wp.array | None = None
    """Cavity id of each 6-node face, (F6,) int32, or None."""

    @property
    def mu0(self) -> float:
        """Initial shear modulus mu0 = 2 C10 [Pa]."""
        return 2.0 * self.c10

    @property
    def load_node_count(self) -> int:
        return int(self.load_nodes.shape[0])

    def state(self, requires_grad: bool = False) -> State:
        """A state at rest: rest positions, zero velocities and forces."""
        d, n = self.device, self.node_count
        return State(
            particle_q=wp.clone(self.rest_positions, requires_grad=requires_grad),
            particle_q_lo=wp.zeros(n, dtype=wp.vec3, device=d),
            particle_qd=wp.zeros(n, dtype=wp.vec3, device=d, requires_grad=requires_grad),
            particle_f=wp.zeros(n, dtype=wp.vec3, device=d),
            node_volume=wp.zeros(n, dtype=float, device=d, requires_grad=requires_grad))

    def control(self) -> Control:
        """Zero pressure and point force; targets at the rest positions."""
        d = self.device
        return Control(pressure=wp.zeros(self.cavity_count, dtype=float, device=d),
                       point_force=wp.zeros(1, dtype=wp.vec3, device=d),
                       target=wp.clone(self.rest_positions))

    def set_point_load(self, nodes, weights=None) -> None:
        """Choose the nodes that carry ``Control.point_force``.

        Args:
            nodes: Node indices, shape (n,).
            weights: Share of each node, shape (n,), normalised to sum 1; equal if None.
        """
        nodes = np.asarray(nodes, dtype=np.int32).ravel()
        if nodes.size and (nodes.min() < 0 or nodes.max() >= self.node_count):
            raise MeshError(f"load node out of range 0..{self.node_count - 1}")
        w = np.ones(nodes.size) if weights is None else np.asarray(weights, np.float64).ravel()
        if w.shape != nodes.shape or (nodes.size and not w.sum() > 0):
            raise MeshError("load weights need one non-negative weight per node, sum > 0")
        w = w / w.sum() if nodes.size else w
        self.load_nodes = wp.array(nodes, dtype=wp.int32, device=self.device)
        self.load_weights = wp.array(w.astype(np.float32), dtype=float, device=self.device)

    def set_point_load_at(self, points) -> None:
        """Spread the point force over material points [m], shape (n, 3), of the rest body.

        Each point's share (1/n) goes to the nodes of the tet containing it with the
        element's shape functions at the point (the consistent nodal load of a point force).
        """
        elems, weights = self.mesh.locator().locate(points)
        nodes = self.mesh.tets[elems].ravel()
        uniq, inv = np.unique(nodes, return_inverse=True)
        self.set_point_load(uniq, np.bincount(inv, weights=weights.ravel()))

    def constrain(self, nodes, axes: str = "xyz") -> None:
        """Add constraints: hold ``axes`` of ``nodes`` at ``Control.target``.

        Args:
            nodes: Node indices.
            axes: Any of "x", "y", "z" (e.g. "x" for a sliding end of a tension test).
        """
        bits = 0
        for a in axes:
            if a not in _AXIS_BITS:
                raise ValueError(f"axes = {axes!r}: use letters x, y, z")
            bits |= _AXIS_BITS[a]
        mask = self.fixed_mask_np.copy()
        mask[np.asarray(nodes, dtype=np.int64)] |= bits
        self.fixed_mask_np = mask
        self.fixed_mask = wp.array(mask, dtype=wp.int32, device=self.device)

    def free_constraints(self) -> None:
        """Remove every constraint (the body floats free)."""
        self.fixed_mask_np = np.zeros(self.node_count, dtype=np.int32)
        self.fixed_mask = wp.array(self.fixed_mask_np, dtype=wp.int32, device=self.device)


def build_model(scene, mesh, device="cpu", load_points=None) -> Model:
    """Build the device model of ``mesh`` with the material, clamp and gravity of ``scene``.

    Args:
        scene: A :class:`warpfinger.scene.Scene` (``material``, ``gravity`` are read).
        mesh: Its :class:`~warpfinger.geometry.mesh.TetMesh`; ``mesh.fixed_nodes`` are clamped.
        device: Warp device name (``"cpu"``, ``"cuda:0"``).
        load_points: Material points [m], shape (n, 3), that carry ``Control.point_force``
            (see :meth:`Model.set_point_load_at`), or None for no point load.

    Raises:
        MeshError: if a tet has non-positive rest volume after rounding to float32.
    """
    device = wp.get_device(device)
    mat = scene.material
    points = np.asarray(mesh.points, dtype=np.float32).astype(np.float64)
    tets = np.ascontiguousarray(mesh.tets, dtype=np.int32)
    family = ELEMENT_FAMILIES[mesh.order]
    corners = tets[:, :4]
    dm = (points[corners[:, 1:]] - points[corners[:, :1]]).transpose(0, 2, 1)  # columns = edges
    det = np.linalg.det(dm)
    if tets.shape[0] and det.min() <= 0:
        bad = int(np.argmin(det))
        raise MeshError(f"tet {bad} has non-positive rest volume ({det[bad] / 6:.3e} m^3)")
    volume = det / 6.0
    corner_count = int(corners.max(initial=-1)) + 1
    node_volume = np.bincount(corners.ravel(), weights=np.repeat(volume / 4, 4),
                              minlength=len(points))
    used = np.bincount(tets.ravel(), minlength=len(points)) > 0
    if not np.all(used) or np.any(node_volume[:corner_count] <= 0):
        raise MeshError(f"{int(np.sum(~used))} nodes belong to no tet")
    if family.order == 1:
        mass = mat.density * node_volume
    else:
        if np.any(node_volume[corner_count:] > 0):
            raise MeshError("quadratic mesh: corner nodes must be numbered before edge nodes")
        mass = family.lumped_mass(points, tets, mat.density)
    mask = np.zeros(len(points), dtype=np.int32)
    mask[np.asarray(mesh.fixed_nodes, dtype=np.int64)] = DOF_ALL
    faces = np.ascontiguousarray(mesh.pressure_faces, dtype=np.int32).reshape(-1, 3)
    cav = np.ascontiguousarray(mesh.pressure_face_cavity, dtype=np.int32).ravel()

    def dev(a, dtype):
        return wp.array(a, dtype=dtype, device=device)

    extra = {}
    if family.order == 2:
        xi, w = family.quadrature(family.quadrature_degree)
        grads, jac = family.rest_gradients(points, tets, xi)
        weights = jac * w[None, :]
        f6 = np.ascontiguousarray(mesh.pressure_faces6, dtype=np.int32).reshape(-1, 6)
        extra = dict(
            qp_gradients_np=grads, qp_weights_np=weights,
            qp_gradients=dev(grads.reshape(-1, 3).astype(np.float32), wp.vec3),
            qp_weights=dev(weights.ravel().astype(np.float32), float),
            pressure_faces6=dev(f6, wp.int32),
            pressure_face6_cavity=dev(np.ascontiguousarray(mesh.pressure_face6_cavity,
                                                           dtype=np.int32), wp.int32))

    model = Model(
        device=device, mesh=mesh, node_count=len(points), tet_count=len(tets),
        pressure_face_count=len(faces), cavity_count=int(mesh.cavity_count),
        rest_positions=dev(points.astype(np.float32), wp.vec3),
        tet_indices=dev(tets, wp.int32),
        tet_dm_inv=dev(np.linalg.inv(dm).astype(np.float32), wp.mat33),
        tet_rest_volume=dev(volume.astype(np.float32), float),
        node_mass=dev(mass.astype(np.float32), float),
        node_inv_mass=dev((1.0 / mass).astype(np.float32), float),
        node_rest_volume=dev(node_volume.astype(np.float32), float),
        fixed_mask=dev(mask, wp.int32),
        pressure_faces=dev(faces, wp.int32), pressure_face_cavity=dev(cav, wp.int32),
        load_nodes=wp.zeros(0, dtype=wp.int32, device=device),
        load_weights=wp.zeros(0, dtype=float, device=device),
        gravity=wp.vec3(*scene.gravity.acceleration),
        c10=float(mat.c10), c20=float(mat.c20), c30=float(mat.c30), bulk=float(mat.bulk),
        density=float(mat.density),
        rest_positions_np=points, node_mass_np=mass, tet_rest_volume_np=volume,
        fixed_mask_np=mask, element=family, corner_count=corner_count, **extra)
    if load_points is not None:
        model.set_point_load_at(load_points)
    return model
