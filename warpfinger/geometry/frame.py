"""The finger frame (docs/geometry.md): the clamp length and the paper's sensor points.

x runs along the finger from the clamped end (0) to the tip (L), y across its width, z
up from the bottom face (0), the face that carries the sensors. The first k metres are
held in the clamp; the free length L - k bends. The paper's six points lie on the bottom
centre line (y = W/2, z = 0), dividing the free length into five equal parts: point 1
on the clamp edge, 2-5 the sensors, 6 the tip (Ochieze, Liu and Sun 2025, Section 2.2 and
Fig. 3a). Every module that needs k or those points asks this one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PAPER_POINT_COUNT = 6
"""Paper points 1-6: 1 at the clamp edge, 2-5 the sensors, 6 the tip."""


def paper_points_x(length: float, clamp_length: float) -> np.ndarray:
    """Rest x of the paper's points 1-6, x_j = k + (j - 1)(L - k) / 5 [m], shape (6,)."""
    return clamp_length + np.arange(PAPER_POINT_COUNT) * (length - clamp_length) / (
        PAPER_POINT_COUNT - 1)


def clamp_length(scene, mesh=None) -> float:
    """Clamped length k [m]: where the free length starts.

    The scene's ``[clamp] length_mm`` when it clamps by length. A box or plane clamp has
    no length of its own: with a mesh, k is the largest rest x of its fixed nodes (0 with
    none); without one, the geometry's fixed length (0 for a geometry without one).
    """
    if scene.clamp.length is not None:
        return float(scene.clamp.length)
    if mesh is not None:
        fixed = mesh.fixed_nodes
        return float(mesh.points[fixed, 0].max()) if fixed.size else 0.0
    return float(getattr(scene.geometry, "fixed_length", 0.0) or 0.0)


@dataclass(frozen=True)
class FingerFrame:
    """Where a mesh lies in the finger frame [m]."""

    length: float
    """L: the tip's rest x (the largest)."""
    y_mid: float
    """Mid-width, where the bottom centre line runs."""
    z_bottom: float
    """The bottom face (the smallest rest z)."""
    clamp_length: float
    """k, :func:`clamp_length`."""

    @property
    def free_length(self) -> float:
        """L - k [m]."""
        return self.length - self.clamp_length

    def paper_points_x(self) -> np.ndarray:
        """Rest x of the paper's points 1-6 [m], shape (6,)."""
        return paper_points_x(self.length, self.clamp_length)


def finger_frame(scene, mesh) -> FingerFrame:
    """The frame of ``mesh``, a mesh of ``scene``, read from its rest positions."""
    p = mesh.points
    return FingerFrame(length=float(p[:, 0].max()),
                       y_mid=0.5 * float(p[:, 1].min() + p[:, 1].max()),
                       z_bottom=float(p[:, 2].min()), clamp_length=clamp_length(scene, mesh))
