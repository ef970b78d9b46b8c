"""A point force spread over nodes with weights: E = -sum_i w_i F . x_(n_i), linear in x.

The weights are the element family's interpolation weights at the loaded material points
(``Model.set_point_load_at``), so the force acts at the points; F is ``loads.point_force``.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from warpfinger.fem.terms.base import EnergyTerm


class PointLoad(EnergyTerm):
    """``loads.point_force`` [N] on ``nodes`` with ``weights`` (sum 1).

    Args:
        family: The element family.
        nodes: Loaded nodes, (m,) int.
        weights: Share of each, (m,).
        node_count: Nodes of the model.
        model: The device model, for ``add_forces`` (optional).
    """

    name = "point-load"
    linear = True

    def __init__(self, family, nodes, weights, node_count: int, model=None):
        self.family, self.model = family, model
        self.nodes = np.asarray(nodes, dtype=np.int64)
        self.weights = np.asarray(weights, dtype=np.float64)
        self.node_count = int(node_count)

    def load_force(self, loads):
        f = np.zeros((self.node_count, 3))
        force = np.asarray(loads.point_force, dtype=np.float64).reshape(3)
        np.add.at(f, self.nodes, self.weights[:, None] * force[None, :])
        return f

    def energy(self, x, loads):
        return -float(np.sum(self.load_force(loads) * x))

    def gradient(self, x, loads):
        return -self.load_force(loads)

    def add_forces(self, state, control, f):
        from warpfinger.kernels import fem

        m = self.model
        if m is None or m.load_node_count == 0:
            return
        wp.launch(fem.point_load_kernel, dim=m.load_node_count,
                  inputs=[m.load_nodes, m.load_weights, control.point_force],
                  outputs=[f], device=m.device)
