"""Solids built from axis-aligned boxes: the PneuNet finger of docs/geometry.md and the plain beam.

Both solids are a bounding box minus a set of void boxes, so they are described exactly
by a rectilinear grid whose planes include every box face. This module holds the
construction (void boxes, grid breakpoints) and the closed-form volumes that the mesher
must reproduce. All lengths are in metres.

The PneuNet construction (docs/geometry.md, "The solid"): from the box
``[0, L] x [0, W] x [0, H]`` with ``H = h_b + B`` remove, for chambers ``i = 0 .. c-1``
starting at ``x_i = k + i (n + d)`` with ``c = floor((b + d) / (n + d))``:

1. the gaps ``[x_i + n, x_{i+1}] x [0, W] x [h_b + T + t, H]`` (``i = 0 .. c-2``);
2. the cavities ``[x_i + t, x_i + n - t] x [t, W - t] x [h_b, H - t]``;
3. the pathway ``[x_0 + t, x_{c-1} + n - t] x [W/2 - w_c/2, W/2 + w_c/2] x [h_b, h_b + T]``.

The inner fillet radius ``a`` of Table 1 is not modelled: the grid mesher keeps the
cavity corners sharp (the fillet changes the cavity volume by under 0.1 %).
"""

from __future__ import annotations

from dataclasses import dataclass
import math

import numpy as np

Box = tuple[tuple[float, float, float], tuple[float, float, float]]
"""An axis-aligned box ``((x0, y0, z0), (x1, y1, z1))`` [m]."""


@dataclass(frozen=True, kw_only=True)
class BoxSolid:
    """A solid given as a bounding box minus void boxes, with its grid breakpoints.

    Attributes:
        extent: The bounding box [m].
        voids: Boxes removed from ``extent`` [m]; they may overlap each other.
        breaks: Per axis, the sorted coordinates [m] of every face of ``extent`` and ``voids``.
        chamber_count: Number of chambers (0 for a plain beam).
    """

    extent: Box
    voids: tuple[Box, ...]
    breaks: tuple[np.ndarray, np.ndarray, np.ndarray]
    chamber_count: int


def _breaks(extent: Box, voids: tuple[Box, ...], extra_x=()) -> tuple[np.ndarray, ...]:
    axes = []
    for axis in range(3):
        coords = {extent[0][axis], extent[1][axis]}
        if axis == 0:
            coords.update(x for x in extra_x if extent[0][0] < x < extent[1][0])
        for lo, hi in voids:
            coords.update((lo[axis], hi[axis]))
        values = np.array(sorted(coords))
        # Merge coordinates that differ only by float rounding (e.g. k + i (n + d) + n).
        keep = np.concatenate(([True], np.diff(values) > 1e-12))
        axes.append(values[keep])
    return tuple(axes)


def chamber_count(chambered_length: float, chamber_length: float, gap: float) -> int:
    """Number of chambers that fit in the chambered section: ``floor((b + d) / (n + d))``."""
    # The small offset keeps an exact fit (b + d a multiple of n + d) from rounding down.
    return int(math.floor((chambered_length + gap) / (chamber_length + gap) + 1e-9))


def pneunet_solid(g) -> BoxSolid:
    """The PneuNet solid of a :class:`warpfinger.scene.PneuNetGeometry` ``g``."""
    L, W, t, T = g.length, g.width, g.wall, g.pathway_height
    k, n, d, hb, wc = g.fixed_length, g.chamber_length, g.gap, g.bottom, g.pathway_width
    H = hb + g.chamber_height
    c = chamber_count(g.chambered_length, n, d)
    xs = [k + i * (n + d) for i in range(c)]
    voids: list[Box] = []
    for i in range(c - 1):
        voids.append(((xs[i] + n, 0.0, hb + T + t), (xs[i + 1], W, H)))
    for x in xs:
        voids.append(((x + t, t, hb), (x + n - t, W - t, H - t)))
    voids.append(((xs[0] + t, W / 2 - wc / 2, hb), (xs[-1] + n - t, W / 2 + wc / 2, hb + T)))
    extent: Box = ((0.0, 0.0, 0.0), (L, W, H))
    # The chambers' outer faces and the clamp edge are grid planes too, so that every
    # wall is meshed on its own and the clamp boundary x = k lies on element faces.
    outer = [k] + xs + [x + n for x in xs]
    return BoxSolid(extent=extent, voids=tuple(voids),
                    breaks=_breaks(extent, tuple(voids), outer), chamber_count=c)


def beam_solid(g) -> BoxSolid:
    """The plain box beam of a :class:`warpfinger.scene.BoxGeometry` ``g``."""
    extent: Box = ((0.0, 0.0, 0.0), (g.length, g.width, g.height))
    return BoxSolid(extent=extent, voids=(), breaks=_breaks(extent, ()), chamber_count=0)


def with_x_planes(solid: BoxSolid, xs) -> BoxSolid:
    """``solid`` with extra grid planes ``x = const`` [m] (e.g. a clamp edge)."""
    from dataclasses import replace

    merged = np.concatenate((solid.breaks[0], [x for x in xs
                                               if solid.extent[0][0] < x < solid.extent[1][0]]))
    merged = np.unique(merged)
    keep = np.concatenate(([True], np.diff(merged) > 1e-12))
    return replace(solid, breaks=(merged[keep],) + tuple(solid.breaks[1:]))


def pneunet_volumes(g) -> tuple[float, float]:
    """Closed-form (solid, cavity) volumes [m^3] of the PneuNet construction.

    The cavity is ``c`` chamber boxes ``(n - 2t)(W - 2t)(B - t)`` plus the pathway where
    it runs outside them: ``c - 1`` stretches of length ``d + 2t`` under the gaps, of
    cross-section ``w_c T``. The solid is the box less the cavity and the ``c - 1`` gaps
    ``d W (B - T - t)``. The scene rules guarantee the pathway lies inside the chambers'
    y and z ranges, which is what makes these sums exact.
    """
    c = chamber_count(g.chambered_length, g.chamber_length, g.gap)
    t, W, B, T = g.wall, g.width, g.chamber_height, g.pathway_height
    H = g.bottom + B
    chambers = c * (g.chamber_length - 2 * t) * (W - 2 * t) * (B - t)
    pathway = (c - 1) * (g.gap + 2 * t) * g.pathway_width * T
    gaps = (c - 1) * g.gap * W * (B - T - t)
    cavity = chambers + pathway
    return g.length * W * H - gaps - cavity, cavity
