"""Self-contact of the body's boundary surface: a point-triangle penalty with a BVH broad phase.

What is modelled: every boundary vertex against every boundary triangle it does not touch
at rest (so the facing walls of the gaps, a chamber collapsing under vacuum, and the
finger curling onto itself are all covered), frictionless, without contact damping. The
energy, its gradient and the time-step bound are derived in ``warpfinger.kernels.contact``:
E_c = sum (k_s / 2) (delta - d_st)^2 over the pairs of a vertex s and an admissible triangle t
closer than the thickness delta (every such triangle, not only the nearest: the sum is C1
where the nearest would switch). Not modelled: edge-edge proximity. Two faces pressed together
are held apart by the vertices of both sides, which is what the gap walls do; two edges
crossing with every vertex clear of the other surface are not seen.

Stiffness: k_s = kappa A_s [N/m], A_s one third of the rest area of the surface triangles
around s [m^2], kappa [Pa/m] the area stiffness. The default kappa = K / delta (K the bulk
modulus) makes the skin as stiff in compression as a layer of the material itself of the
skin's thickness: a contact pressure p closes it by p delta / K (0.4 % of delta at 30 kPa
for the default Ecoflex, K = 1.57 MPa), and it can carry up to kappa delta = K (1.57 MPa)
before a vertex reaches the wall, about 50 times the highest chamber pressure of interest.

Broad phase: a ``wp.Mesh`` (BVH) over the current surface, refitted before each query
(``refit`` is O(F) and keeps the tree's topology; the surface deforms smoothly, so the tree
stays good), builds per-vertex Verlet lists of the admissible triangles within
delta + ``skin``; the force pass reads the lists and they are rebuilt only once some surface
vertex has moved skin / 2 since (checked every pass). A BVH query per vertex costs about as
much as the whole elastic step on the CPU (measured), the list pass a few per cent of it.

Time step: ``limit_dt`` combines the elastic estimate with a Gershgorin bound on the contact
frequency: each vertex's nearest admissible triangle within ``delta + dt_margin`` (and halfway
closed from its rest distance), and the vertex's other triangles less than 2 delta farther
than that one (those that can touch together with it), counted as if in contact. Contacts are
counted before they close, and nothing changes while every surface is farther apart than
that.

XPBD (not implemented here): each active pair becomes one inequality constraint
C = d(x_s, triangle) - delta >= 0 with gradient (n, -w_0 n, -w_1 n, -w_2 n), compliance
alpha = 1 / k_s (zero for a hard contact), projected with the usual
dlambda = -(C + alpha~ lambda) / (sum_a w_a |grad_a C|^2 + alpha~), alpha~ = alpha / dt^2,
inverse masses as the weights; the same BVH query finds the pairs once per step (or per
substep), and the rest-distance exclusion applies unchanged.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.errors import MeshError
from warpfinger.fem.elements.p2 import SUB_TETS, TetP2
from warpfinger.kernels import contact as kc

SUB_TET_COUNT = len(SUB_TETS)
"""Linear sub-tets per quadratic element (8)."""


def linear_tets(tets: np.ndarray) -> np.ndarray:
    """The linear tets that tile the elements ``tets``: (T, 4) for 4-node tets (themselves),
    (8 T, 4) element-major for 10-node ones (``TetP2.sub_tets``), positively oriented
    when the elements are (at rest)."""
    tets = np.asarray(tets)
    return tets if tets.shape[1] == 4 else TetP2.sub_tets(tets)


def linear_tet_volumes(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes det[x1 - x0, x2 - x0, x3 - x0] / 6 [m^3] of :func:`linear_tets` at node
    ``points`` (N, 3), shape (T,) or (T, 8) for quadratic elements."""
    lin = linear_tets(tets)
    p = np.asarray(points, dtype=np.float64)[lin]
    vol = np.linalg.det(np.swapaxes(p[:, 1:] - p[:, :1], 1, 2)) / 6.0
    return vol if np.asarray(tets).shape[1] == 4 else vol.reshape(-1, SUB_TET_COUNT)


def inverted_elements(points: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Elements with a linear (sub-)tet of non-positive volume at node ``points`` [m]
    (sorted indices): the inversion check of both element orders. A 4-node tet is
    inverted when its own volume is <= 0; a 10-node one when any of its eight sub-tets'
    is (the straight-sided sub-tets of the nodes; the element's map is then folded or
    about to fold there)."""
    vol = linear_tet_volumes(points, tets)
    bad = vol <= 0.0 if vol.ndim == 1 else np.any(vol <= 0.0, axis=1)
    return np.flatnonzero(bad)


class ContactPenalty:
    """Penalty self-contact of a model's boundary surface.

    Args:
        model: The :class:`~warpfinger.fem.model.Model`; its ``mesh.surface_faces`` (wound
            outward) are the contact surface (for quadratic elements the four flat
            sub-triangles of each 6-node face, so edge nodes are contact vertices too).
        thickness: Contact thickness delta [m]: vertices closer than this to a triangle are
            pushed away.
        area_stiffness: kappa [Pa/m]; default ``stiffness_factor * K / thickness``.
        stiffness_factor: Multiple of K / thickness used when ``area_stiffness`` is None [-].
        exclusion: Rest distance [m] below which a vertex-triangle pair never interacts
            (the triangles around a vertex, features that touch at rest); must exceed
            ``thickness``.

    Attributes:
        surface_nodes: Model node of each surface vertex, shape (S,), int32.
        surface_tris: Surface triangles in surface-vertex indices, shape (F, 3), int32.
        vertex_area: A_s [m^2], shape (S,), float64.
        vertex_stiffness: k_s [N/m], shape (S,), float64.
    """

    skin: float = 3.0e-4
    """Verlet skin [m]: lists hold the triangles within thickness + skin."""
    capacity: int = 16
    """Initial Verlet list length per vertex; doubled when a build overflows."""
    dt_margin: float = 1.0e-3
    """Pairs closer than ``thickness + dt_margin`` [m] count in the time-step bound. The
    solver refreshes dt every 100 steps of about 1e-5 s, so this covers closing speeds up to
    about 1 m/s between refreshes (the gap walls close at mm/s to cm/s)."""

    def __init__(self, model, *, thickness: float = 2.0e-4, area_stiffness: float | None = None,
                 stiffness_factor: float = 1.0, exclusion: float = 5.0e-4):
        if not thickness > 0.0:
            raise ValueError(f"thickness = {thickness!r} m: must be > 0")
        if not exclusion > thickness:
            raise ValueError(f"exclusion = {exclusion!r} m: must exceed the thickness "
                             f"({thickness!r} m), or pairs in contact at rest would push")
        self.model = model
        self.thickness = float(thickness)
        self.exclusion = float(exclusion)
        self.area_stiffness = float(area_stiffness if area_stiffness is not None
                                    else stiffness_factor * model.bulk / thickness)
        if not self.area_stiffness > 0.0:
            raise ValueError(f"area stiffness {self.area_stiffness!r} Pa/m: must be > 0")
        faces = np.asarray(model.mesh.surface_faces, dtype=np.int64).reshape(-1, 3)
        if not len(faces):
            raise MeshError("the mesh has no boundary surface to put contact on")
        nodes, local = np.unique(faces, return_inverse=True)
        tris = local.reshape(-1, 3)
        rest = model.rest_positions_np[nodes]
        p = rest[tris]
        tri_area = 0.5 * np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
        self.surface_nodes = nodes.astype(np.int32)
        self.surface_tris = tris.astype(np.int32)
        self.vertex_area = np.bincount(tris.ravel(), weights=np.repeat(tri_area / 3.0, 3),
                                       minlength=len(nodes))
        self.vertex_stiffness = self.area_stiffness * self.vertex_area
        self._mass = model.node_mass_np[nodes]
        self._free = model.fixed_mask_np[nodes] == 0
        d = model.device
        self._nodes = wp.array(self.surface_nodes, dtype=wp.int32, device=d)
        self._tris = wp.array(self.surface_tris, dtype=wp.int32, device=d)
        self._rest = wp.array(rest.astype(np.float32), dtype=wp.vec3, device=d)
        self._k = wp.array(self.vertex_stiffness.astype(np.float32), dtype=float, device=d)
        self._points = wp.array(rest.astype(np.float32), dtype=wp.vec3, device=d)
        self.mesh = wp.Mesh(points=self._points, indices=wp.array(
            self.surface_tris.ravel(), dtype=wp.int32, device=d))
        self._scratch = {}
        self._built = wp.clone(self._points)
        self._move = wp.full(1, np.inf, dtype=float, device=d)  # lists not built yet
        self._count = wp.zeros(len(nodes), dtype=wp.int32, device=d)
        self._candidates = wp.zeros((len(nodes), self.capacity), dtype=wp.int32, device=d)
        self._overflow = wp.zeros(1, dtype=wp.int32, device=d)
        self.list_builds = 0
        """Verlet list builds so far."""

    @classmethod
    def from_config(cls, model, config) -> ContactPenalty | None:
        """The contact of a :class:`warpfinger.scene.ContactConfig`, or None when disabled."""
        if config is None or not config.enabled:
            return None
        return cls(model, thickness=config.thickness, area_stiffness=config.area_stiffness,
                   stiffness_factor=config.stiffness_factor, exclusion=config.exclusion)

    @property
    def vertex_count(self) -> int:
        return int(self.surface_nodes.shape[0])

    # --- per step ----------------------------------------------------------------------

    def _gather(self, state) -> None:
        wp.launch(kc.gather_points_kernel, dim=self.vertex_count,
                  inputs=[state.particle_q, state.particle_q_lo, self._nodes, self._built],
                  outputs=[self._points, self._move], device=self.model.device)

    def update(self, state) -> None:
        """Copy the surface positions of ``state`` into the BVH's points and refit it."""
        self._gather(state)
        self.mesh.refit()

    def add_forces(self, state, f: wp.array | None = None) -> None:
        """Add the contact forces at ``state`` to ``f`` [N] (default ``state.particle_f``)."""
        self._gather(state)
        if float(self._move.numpy()[0]) > 0.5 * self.skin:
            self._build_lists()
        wp.launch(kc.contact_force_kernel, dim=self.vertex_count,
                  inputs=[self._points, self._tris, self._nodes, self._candidates, self._count,
                          self._k, self.thickness],
                  outputs=[state.particle_f if f is None else f], device=self.model.device)

    def pairs(self, state, reach: float | None = None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The vertex-triangle pairs closer than the thickness (or ``reach`` [m], at most
        the thickness plus half the Verlet skin) at ``state``.

        Returns:
            (vertex_node (P,), triangle_nodes (P, 3), weights (P, 3), stiffness (P,)):
            model nodes of each vertex within reach and of its nearest triangle, the
            barycentric weights of the closest point (float32-accurate) and k_s [N/m]; one
            row per vertex (:meth:`add_forces` acts on every triangle of its Verlet list
            within the thickness, ``warpfinger.fem.terms.contact`` lists them all).
        """
        self._gather(state)
        if float(self._move.numpy()[0]) > 0.5 * self.skin:
            self._build_lists()
        face, weights = self._buffer("pair_face", wp.int32), self._buffer("pair_w", wp.vec3)
        wp.launch(kc.contact_pair_kernel, dim=self.vertex_count,
                  inputs=[self._points, self._tris, self._candidates, self._count,
                          self.thickness if reach is None else float(reach)],
                  outputs=[face, weights], device=self.model.device)
        face = face.numpy()
        active = np.flatnonzero(face >= 0)
        tri = self.surface_nodes[self.surface_tris[face[active]]]
        k = self.vertex_stiffness[active].astype(np.float32).astype(np.float64)
        return (self.surface_nodes[active].astype(np.int64), tri.astype(np.int64),
                weights.numpy()[active].astype(np.float64), k)

    def step_limit(self, state, moves: np.ndarray, radius: float) -> float:
        """Largest alpha <= 1 such that moving the surface by alpha * ``moves`` (model
        nodes, (N, 3) [m]) from ``state`` closes no vertex-triangle pair within ``radius``
        [m] by more than 0.9 of its distance (``kernels.contact.step_limit_kernel``: every
        admissible triangle in reach, not only the nearest, so that a body moving as a
        whole is not judged by its own triangles)."""
        self.update(state)
        move = self._buffer("step_move", wp.vec3)
        move.assign(np.asarray(moves, dtype=np.float32)[self.surface_nodes])
        out = self._buffer("step_limit", float)
        wp.launch(kc.step_limit_kernel, dim=self.vertex_count,
                  inputs=[self.mesh.id, self._points, move, self._rest, self._tris,
                          float(radius), self.exclusion], outputs=[out],
                  device=self.model.device)
        return float(out.numpy().min(initial=1.0))

    def _build_lists(self) -> None:
        """Rebuild the Verlet lists at the gathered points (growing them if they overflow)."""
        self.mesh.refit()
        while True:
            self._overflow.zero_()
            wp.launch(kc.build_candidates_kernel, dim=self.vertex_count,
                      inputs=[self.mesh.id, self._points, self._rest, self._tris,
                              self.thickness + self.skin, self.exclusion],
                      outputs=[self._candidates, self._count, self._overflow],
                      device=self.model.device)
            need = int(self._overflow.numpy()[0])
            if need == 0:
                break
            width = max(need, 2 * self._candidates.shape[1])
            self._candidates = wp.zeros((self.vertex_count, width), dtype=wp.int32,
                                        device=self.model.device)
        wp.copy(self._built, self._points)
        self._move.zero_()
        self.list_builds += 1

    # --- time step ---------------------------------------------------------------------

    def omega_max(self, state, margin: float | None = None) -> float:
        """Gershgorin bound on the highest contact frequency [rad/s] (0 when nothing is near).

        Counts as if in contact every pair closer than ``thickness + margin`` [m] (default
        ``dt_margin``), and closer than halfway from its rest distance to the thickness (so
        that pairs merely near at rest do not count); rows of constrained nodes are left
        out (their DOFs are not integrated).
        """
        margin = self.dt_margin if margin is None else float(margin)
        self.update(state)
        row = self._buffer("row", float)
        row.zero_()
        wp.launch(kc.contact_stiffness_kernel, dim=self.vertex_count,
                  inputs=[self.mesh.id, self._points, self._rest, self._tris, self._k,
                          self.thickness, margin, self.exclusion],
                  outputs=[row], device=self.model.device)
        rate = row.numpy().astype(np.float64)[self._free] / self._mass[self._free]
        return math.sqrt(float(rate.max(initial=0.0)))

    def limit_dt(self, state, dt: float) -> float:
        """Combine an elastic time-step estimate ``dt`` [s] (about 2 / omega_e) with contact.

        omega^2 <= omega_e^2 + omega_c^2 (Weyl's inequality for the sum of the elastic and
        contact stiffness), so the combined estimate is 1 / sqrt(1 / dt^2 + (omega_c / 2)^2).
        """
        omega = self.omega_max(state)
        if omega == 0.0:
            return dt
        return 1.0 / math.sqrt(1.0 / dt**2 + (0.5 * omega) ** 2)

    # --- diagnostics -------------------------------------------------------------------

    def forces(self, state) -> np.ndarray:
        """The contact forces alone at ``state`` [N], shape (node_count, 3), float64."""
        f = wp.zeros(self.model.node_count, dtype=wp.vec3, device=self.model.device)
        self.add_forces(state, f)
        return f.numpy().astype(np.float64)

    def energy(self, state) -> float:
        """Contact energy E_c [J] at ``state`` (float64 sum)."""
        return float(np.sum(self._energy_and_distance(state)[0], dtype=np.float64))

    def distances(self, state) -> np.ndarray:
        """Distance of each surface vertex to its nearest admissible triangle [m], shape (S,);
        inf where none is closer than the thickness."""
        d = self._energy_and_distance(state)[1]
        return np.where(d < 0.0, np.inf, d)

    def pass_through(self, state, radius: float = 3.0e-3) -> np.ndarray:
        """How deep each surface vertex has passed into the solid [m], shape (S,); 0 if not.

        A vertex has passed when it lies strictly inside a tet that is not one of its own
        (:meth:`overlaps`): material of one part where another part is, a wall gone into
        its neighbour or a fold gone into itself. The depth is its distance to the nearest
        admissible triangle within ``radius`` [m]. Exact for the discrete body (no normal or
        offset to choose), independent of the contact force; a vertex squeezed into the
        skin but not past the surface is not counted.
        """
        return self.overlaps(state, radius)[1]

    def overlaps(self, state, radius: float = 3.0e-3) -> tuple[np.ndarray, np.ndarray]:
        """For each surface vertex, the tet it has passed into (-1: none) and the depth [m]
        (:meth:`pass_through`), shape (S,) each.

        The tets' boxes go into a ``wp.Bvh`` (built on the first call, refitted after);
        a vertex counts as inside when all four barycentric coordinates exceed 1e-5,
        about 10 nm in a 1 mm tet, well above float32 rounding and below any overlap
        that matters.

        Quadratic (10-node) elements are tested through their eight linear sub-tets
        (:func:`linear_tets`): they tile the element without overlap and every node is a
        vertex of some of them, so at rest no node is strictly inside one (all depths 0),
        and a node pushed through the far face of one of its own sub-tets (an inverted
        sub-tet, its element folding) lands strictly inside a sub-tet that is not its own,
        of its element or a neighbour, unless it leaves the body. The corner tet alone
        would not do: a surface edge node bowed inward by a smooth, valid deformation lies
        inside its own element's corner tet. The tet returned is the element (sub-tet // 8).
        """
        d = self.model.device
        tets = self._linear_tets()
        n = int(tets.shape[0])
        bvh = self._scratch.get("tet_bvh")
        if bvh is None:
            lowers = wp.zeros(n, dtype=wp.vec3, device=d)
            uppers = wp.zeros(n, dtype=wp.vec3, device=d)
        else:
            lowers, uppers = bvh.lowers, bvh.uppers
        wp.launch(kc.tet_bounds_kernel, dim=n,
                  inputs=[state.particle_q, state.particle_q_lo, tets],
                  outputs=[lowers, uppers], device=d)
        if bvh is None:
            bvh = self._scratch["tet_bvh"] = wp.Bvh(lowers, uppers)
        else:
            bvh.refit()
        self.update(state)
        inside = self._buffer("inside", wp.int32)
        depth = self._buffer("depth", float)
        wp.launch(kc.overlap_kernel, dim=self.vertex_count,
                  inputs=[bvh.id, state.particle_q, state.particle_q_lo,
                          tets, self._nodes, 1.0e-5, self.mesh.id, self._points, self._rest,
                          self._tris, float(radius), self.exclusion],
                  outputs=[inside, depth], device=d)
        inside = inside.numpy().copy()
        if self.model.tet_indices.shape[1] != 4:
            inside = np.where(inside >= 0, inside // SUB_TET_COUNT, -1).astype(inside.dtype)
        return inside, depth.numpy().astype(np.float64)

    def _linear_tets(self) -> wp.array:
        """The model's tets as linear ones on the device, (T, 4): themselves for P1, the
        eight sub-tets of each element for P2 (:func:`linear_tets`), built once."""
        if self.model.tet_indices.shape[1] == 4:
            return self.model.tet_indices
        if "linear_tets" not in self._scratch:
            self._scratch["linear_tets"] = wp.array(
                linear_tets(self.model.tet_indices.numpy()).astype(np.int32), dtype=wp.int32,
                device=self.model.device)
        return self._scratch["linear_tets"]

    def penetration(self, state) -> float:
        """Deepest pass-through [m] of any surface vertex, 0 when none (:meth:`pass_through`)."""
        return float(self.pass_through(state).max(initial=0.0))

    def _energy_and_distance(self, state):
        self.update(state)
        energy, dist = self._buffer("energy", float), self._buffer("dist", float)
        energy.zero_()
        wp.launch(kc.contact_energy_kernel, dim=self.vertex_count,
                  inputs=[self.mesh.id, self._points, self._rest, self._tris, self._k,
                          self.thickness, self.exclusion],
                  outputs=[energy, dist], device=self.model.device)
        return energy.numpy().astype(np.float64), dist.numpy().astype(np.float64)

    def _buffer(self, name, dtype):
        if name not in self._scratch:
            self._scratch[name] = wp.zeros(self.vertex_count, dtype=dtype,
                                           device=self.model.device)
        return self._scratch[name]
