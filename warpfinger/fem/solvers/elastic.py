"""The elastic force pass and the discrete energy, shared by every solver on the tet model.

:class:`ElasticForces` launches the element force kernels of ``warpfinger.kernels.fem``
(plus follower pressure and point load under a control): the nodal volumes (pass A, nodal
scheme only), then ``tet_force_metric_kernel`` (deviatoric Yeoh + volumetric pressure from
per-tet rest constants M = Dm^-1 Dm^-T, V0 in :func:`tet_metric`, never forming F); or, for
edge-smoothed deviatoric strain (``deviatoric = "edge"``, ``warpfinger.fem.smoothing``),
F_e into the edge sums with the nodal volumes (pass A), P per edge (pass B) and the tet
forces from the mean of the edges' P (pass C). Quadratic tets (``model.element.order == 2``)
take ``warpfinger.kernels.fem_p2`` instead: the corner volumes (pass A), the element forces
over the four quadrature points, and pressure on the curved 6-node cavity faces; there only
``deviatoric = "element"`` and ``volumetric = "nodal"`` exist. The explicit solver records these launches
into its step; XPBD reads the same forces for residuals and the clamp reaction; both report
the same energies.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpfinger.kernels import fem, fem_p2
from warpfinger.fem.model import Control, Model, State
from warpfinger.fem.smoothing import edge_domains

_VOLUMETRIC = {"nodal": 1, "element": 0}
_DEVIATORIC = ("edge", "element")


def deviatoric_scheme(config) -> str:
    """The deviatoric scheme of ``config`` (``auto`` -> ``element``), checked."""
    value = getattr(config, "deviatoric", "auto")
    value = "element" if value == "auto" else value
    if value not in _DEVIATORIC:
        raise ValueError(f"deviatoric = {value!r}: must be 'edge', 'element' or 'auto'")
    return value


def volumetric_scheme(config) -> str:
    """The volumetric scheme of ``config`` (default ``nodal``), checked."""
    value = getattr(config, "volumetric", "nodal")
    if value not in _VOLUMETRIC:
        raise ValueError(f"volumetric = {value!r}: must be 'nodal' or 'element'")
    return value


def tet_metric(model: Model) -> np.ndarray:
    """Rest constants of ``fem.tet_force_metric_kernel``, shape (tet_count, 8), float32.

    (M00, M11, M22, M01, M02, M12, V0, 1 / (6 V0)) with M = Dm^-1 Dm^-T [1/m^2] and V0 [m^3],
    computed in float64 from the float32-rounded rest positions (as ``build_model`` does).
    """
    x = model.rest_positions_np[model.mesh.tets]
    dm = np.swapaxes(x[:, 1:] - x[:, :1], 1, 2)
    inv = np.linalg.inv(dm)
    M = inv @ np.swapaxes(inv, 1, 2)
    v6 = np.linalg.det(dm)
    out = np.stack([M[:, 0, 0], M[:, 1, 1], M[:, 2, 2], M[:, 0, 1], M[:, 0, 2], M[:, 1, 2],
                    v6 / 6.0, 1.0 / v6], axis=1)
    return out.astype(np.float32).reshape(-1, 8)


class ElasticForces:
    """Elastic, pressure and point-load forces of the tet model, and its energies.

    Args:
        model: The model.
        volumetric: ``nodal`` or ``element``.
        deviatoric: ``edge`` or ``element``.
    """

    def __init__(self, model: Model, volumetric: str, deviatoric: str):
        if volumetric not in _VOLUMETRIC:
            raise ValueError(f"volumetric = {volumetric!r}: must be 'nodal' or 'element'")
        if deviatoric not in _DEVIATORIC:
            raise ValueError(f"deviatoric = {deviatoric!r}: must be 'edge' or 'element'")
        self.model, self.volumetric, self.deviatoric = model, volumetric, deviatoric
        d = model.device
        self.quadratic = model.element.order == 2
        self.domains = None
        if self.quadratic:
            self._init_p2(model)
            return
        self.metric = wp.array(tet_metric(model), dtype=fem.TetMetric, device=d)
        self.node_inv_rest_volume = wp.array(
            (1.0 / model.node_rest_volume.numpy().astype(np.float64)).astype(np.float32),
            dtype=float, device=d)
        if deviatoric == "edge":
            self.domains = dom = edge_domains(model.mesh.tets, model.tet_rest_volume_np)
            self.tet_edges = wp.array(dom.tet_edges.astype(np.int32), dtype=wp.int32, device=d)
            self.edge_weight = wp.array(dom.weight.astype(np.float32), dtype=float, device=d)
            self.edge_volume = wp.array(dom.volume.astype(np.float32), dtype=float, device=d)
            self.edge_F = wp.zeros(dom.edge_count, dtype=wp.mat33, device=d)
            self.edge_P = wp.zeros(dom.edge_count, dtype=wp.mat33, device=d)

    def _init_p2(self, model: Model) -> None:
        """Rule tables of the quadratic kernels (``kernels.fem_p2``); edge and element-volume
        schemes refused (linear tets only)."""
        if self.deviatoric == "edge":
            raise ValueError("deviatoric = 'edge' (edge-smoothed strain) is for linear tets "
                             "only; use 'element' (or 'auto') with mesh.order = 2")
        if self.volumetric != "nodal":
            raise ValueError(f"volumetric = {self.volumetric!r} is for linear tets only; "
                             "quadratic tets (mesh.order = 2) use 'nodal' (corner-averaged J)")
        from warpfinger.fem.elements.p2 import TRIANGLE_RULE_DEGREE_4, triangle6_shape

        d = model.device
        xi, _ = model.element.quadrature(model.element.quadrature_degree)
        bary = np.column_stack([1.0 - xi.sum(axis=1), xi])  # bary[q, c] = L_c(xi_q)
        self.bary = wp.mat44(*bary.astype(np.float32).ravel())
        V = model.node_rest_volume.numpy().astype(np.float64)
        inv = np.zeros_like(V)
        np.divide(1.0, V, out=inv, where=V > 0)  # edge nodes carry no volume: 0
        self.node_inv_rest_volume = wp.array(inv.astype(np.float32), dtype=float, device=d)
        uv, w = TRIANGLE_RULE_DEGREE_4
        N, Nu, Nv = triangle6_shape(uv)
        self.tri = [wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=float, device=d)
                    for a in (N, Nu, Nv, w)]
        self.qp_F = wp.zeros(model.tet_count * 4, dtype=wp.mat33, device=d)  # pass A -> B
        self.face6_count = (0 if model.pressure_faces6 is None
                            else int(model.pressure_faces6.shape[0]))

    def zero_scratch(self, state: State, elastic: bool = True) -> None:
        """Zero what the launches accumulate into: the forces, nodal volumes, edge sums."""
        state.particle_f.zero_()
        if elastic and self.volumetric == "nodal":
            state.node_volume.zero_()
        if elastic and self.domains is not None:
            self.edge_F.zero_()

    def launches(self, state: State, control: Control | None, elastic: bool = True,
                 record: bool = False) -> list:
        """Launch (or, with ``record``, record and return) the force kernels at ``state``."""
        m = self.model
        cmds = []

        def launch(kernel, dim, inputs, outputs):
            cmd = wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=m.device,
                            record_cmd=record)
            if record:
                cmds.append(cmd)

        vol = _VOLUMETRIC[self.volumetric]
        if self.quadratic:
            if elastic:
                launch(fem_p2.p2_volume_scatter_kernel, m.tet_count,
                       [state.particle_q, state.particle_q_lo, m.tet_indices, m.qp_gradients,
                        m.qp_weights, self.bary], [state.node_volume, self.qp_F])
                launch(fem_p2.p2_force_kernel, m.tet_count,
                       [self.qp_F, m.tet_indices, m.qp_gradients, m.qp_weights, self.bary,
                        state.node_volume, self.node_inv_rest_volume, m.c10, m.c20, m.c30,
                        m.bulk], [state.particle_f])
            if control is not None and self.face6_count:
                launch(fem_p2.p2_pressure_force_kernel, self.face6_count,
                       [state.particle_q, state.particle_q_lo, m.pressure_faces6,
                        m.pressure_face6_cavity, control.pressure, *self.tri],
                       [state.particle_f])
            if control is not None and m.load_node_count:
                launch(fem.point_load_kernel, m.load_node_count,
                       [m.load_nodes, m.load_weights, control.point_force], [state.particle_f])
            return cmds
        if elastic and self.domains is not None:
            launch(fem.tet_gradient_scatter_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                    self.tet_edges, self.edge_weight, vol],
                   [self.edge_F, state.node_volume])
            launch(fem.edge_stress_kernel, self.domains.edge_count,
                   [self.edge_F, m.c10, m.c20, m.c30], [self.edge_P])
            launch(fem.tet_force_smoothed_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                    m.tet_rest_volume, self.tet_edges, self.edge_P, state.node_volume,
                    self.node_inv_rest_volume, m.bulk, vol],
                   [state.particle_f])
        elif elastic:
            if self.volumetric == "nodal":
                launch(fem.tet_volume_scatter_kernel, m.tet_count,
                       [state.particle_q, state.particle_q_lo, m.tet_indices],
                       [state.node_volume])
            launch(fem.tet_force_metric_kernel, m.tet_count,
                   [state.particle_q, state.particle_q_lo, m.tet_indices, self.metric,
                    state.node_volume, self.node_inv_rest_volume, m.c10, m.c20, m.c30,
                    m.bulk, vol],
                   [state.particle_f])
        if control is not None:
            if m.pressure_face_count:
                launch(fem.pressure_force_kernel, m.pressure_face_count,
                       [state.particle_q, state.particle_q_lo, m.pressure_faces,
                        m.pressure_face_cavity, control.pressure], [state.particle_f])
            if m.load_node_count:
                launch(fem.point_load_kernel, m.load_node_count,
                       [m.load_nodes, m.load_weights, control.point_force], [state.particle_f])
        return cmds

    def energies(self, state: State) -> dict[str, float]:
        """Elastic, kinetic and gravitational potential energy [J] (float64 sums).

        ``elastic`` is the discrete energy whose negative gradient the elastic launches
        give (with the nodal volumetric term for the nodal scheme, the edge domains'
        deviatoric energy for the edge scheme); ``gravity`` is -sum_a m_a g . x_a, zero at
        the origin.
        """
        m = self.model
        d = m.device
        if self.quadratic:
            return self._energies_p2(state)
        e_tet = wp.zeros(m.tet_count, dtype=float, device=d)
        smoothed = self.domains is not None
        # Edge scheme: the per-tet kernel gives the element volume term only (C_i0 = 0).
        c = (0.0, 0.0, 0.0) if smoothed else (m.c10, m.c20, m.c30)
        wp.launch(fem.tet_energy_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.tet_indices, m.tet_dm_inv,
                          m.tet_rest_volume, *c, m.bulk, _VOLUMETRIC[self.volumetric]],
                  outputs=[e_tet], device=d)
        elastic = float(np.sum(e_tet.numpy(), dtype=np.float64))
        if smoothed:
            edge_F = wp.zeros(self.domains.edge_count, dtype=wp.mat33, device=d)
            wp.launch(fem.tet_gradient_scatter_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, state.particle_q_lo, m.tet_indices,
                              m.tet_dm_inv, self.tet_edges, self.edge_weight, 0],
                      outputs=[edge_F, state.node_volume], device=d)
            e_edge = wp.zeros(self.domains.edge_count, dtype=float, device=d)
            wp.launch(fem.edge_energy_kernel, dim=self.domains.edge_count,
                      inputs=[edge_F, self.edge_volume, m.c10, m.c20, m.c30],
                      outputs=[e_edge], device=d)
            elastic += float(np.sum(e_edge.numpy(), dtype=np.float64))
        if self.volumetric == "nodal":
            vol = wp.zeros(m.node_count, dtype=float, device=d)
            wp.launch(fem.tet_volume_scatter_kernel, dim=m.tet_count,
                      inputs=[state.particle_q, state.particle_q_lo, m.tet_indices],
                      outputs=[vol], device=d)
            e_node = wp.zeros(m.node_count, dtype=float, device=d)
            wp.launch(fem.node_volume_energy_kernel, dim=m.node_count,
                      inputs=[vol, m.node_rest_volume, m.bulk], outputs=[e_node], device=d)
            elastic += float(np.sum(e_node.numpy(), dtype=np.float64))
        return {"elastic": elastic, **self._kinetic_gravity(state)}

    def _energies_p2(self, state: State) -> dict[str, float]:
        """:meth:`energies` of quadratic tets: sum_e sum_q w_eq W_dev(F_eq) plus the
        corner-averaged volumetric sum_c V_c U(v_c / V_c) (``kernels.fem_p2``)."""
        m = self.model
        d = m.device
        e_tet = wp.zeros(m.tet_count, dtype=float, device=d)
        wp.launch(fem_p2.p2_energy_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.tet_indices, m.qp_gradients,
                          m.qp_weights, m.c10, m.c20, m.c30], outputs=[e_tet], device=d)
        vol = wp.zeros(m.node_count, dtype=float, device=d)
        wp.launch(fem_p2.p2_volume_scatter_kernel, dim=m.tet_count,
                  inputs=[state.particle_q, state.particle_q_lo, m.tet_indices, m.qp_gradients,
                          m.qp_weights, self.bary],
                  outputs=[vol, wp.empty_like(self.qp_F)], device=d)
        e_node = wp.zeros(m.corner_count, dtype=float, device=d)
        wp.launch(fem.node_volume_energy_kernel, dim=m.corner_count,  # corners: 0 .. n - 1
                  inputs=[vol, m.node_rest_volume, m.bulk], outputs=[e_node], device=d)
        elastic = (float(np.sum(e_tet.numpy(), dtype=np.float64))
                   + float(np.sum(e_node.numpy(), dtype=np.float64)))
        return {"elastic": elastic, **self._kinetic_gravity(state)}

    def _kinetic_gravity(self, state: State) -> dict[str, float]:
        """Kinetic energy and gravitational potential -sum_a m_a g . x_a [J]."""
        m = self.model
        d = m.device
        e_kin = wp.zeros(m.node_count, dtype=float, device=d)
        wp.launch(fem.kinetic_energy_kernel, dim=m.node_count,
                  inputs=[state.particle_qd, m.node_mass], outputs=[e_kin], device=d)
        x = state.positions()
        g = np.array(m.gravity, dtype=np.float64)
        return {"kinetic": float(np.sum(e_kin.numpy(), dtype=np.float64)),
                "gravity": float(-np.sum(m.node_mass_np * (x @ g)))}
