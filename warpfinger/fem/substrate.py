"""Bend-sensor substrates: the polyester film of each sensor as an inextensible strip.

The paper's physical bend sensors are built on a polyester substrate, which "acts as an
inextensible layer" on the finger's bottom face (Ochieze et al., Actuators 2025, 14(7),
348, sec. 4). A film of thickness t = 0.1-0.2 mm and Young's modulus E of about 4 GPa,
w wide, has the axial stiffness E t w (3.6 kN for 0.15 mm x 6 mm), about 2,000 times that
of the silicone bottom layer beside it (3 mu0 h_b w = 95 kPa x 3 mm x 6 mm = 1.7 N);
its bending stiffness E t^3 w / 12 (7 N mm^2) is 1e-5 of the finger's, negligible. So a
film is modelled by its stretching alone, matching its axial stiffness E t w: bars along
x between the bottom-face nodes under it (energy, forces and the time-step bound derived
in ``warpfinger.kernels.substrate``), bonded (they act on the silicone's own nodes).

What is left out: the film's resistance to widening and to in-plane shear (bars are
along x only; the finger bends about y, so the film's job is axial), its bending
stiffness and its mass (four films of 0.15 x 6 x 10 mm weigh 50 mg, 0.2 % of the
finger), any slip or peeling of the bond, and wrinkling: the bars resist shortening as
much as stretching, while a real film bonded to a soft solid wrinkles once compressed
by about (1/4)(3 E_s / E)^(2/3) = 4e-4 and then carries little more. Under pressure the
bare bottom face stretches at the paper's points 2-4 and shortens at point 5 (measured
on the coarse finger at 4 kPa: +4.2, +1.7, +2.2, -1.0 %), so the film at point 5 is the
one this matters for.

Width: the paper gives none; ``[substrate] width_mm`` defaults to 6 mm, an assumption
(less than half the 15 mm finger width).

Time step: on the default mesh the bars' bound omega_s is 1.8e6 rad/s at the full film
stiffness, against about 2 / dt = 2.2e5 rad/s for the silicone, so the stable step falls
to 0.06 of the silicone's (``tools/validate_substrate.py``). ``stiffness_scale`` (default
0.05) lowers E t w to 180 N, still 106 times the silicone bottom layer under the film
(3 mu0 h_b w = 1.7 N), for a step 0.27 of the silicone's: the film then lets the face
under it strain by about 1 / (1 + 106) of what the bare face does, against 1 / 2,100 at
full stiffness, a difference of 1 % of the film's effect.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warpfinger.errors import WarpfingerError
from warpfinger.kernels import substrate as ks

_TOL = 1e-9  # [m]: coordinates closer than this are equal


class SubstrateError(WarpfingerError):
    """A substrate that cannot be placed: off the bottom face, no nodes under it."""


def strip_bars(points: np.ndarray, *, centre_x: float, length: float, y_mid: float,
               width: float, z_face: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Bars of one strip [x_c - l/2, x_c + l/2] x [y_mid - w/2, y_mid + w/2] on the face z_face.

    The face's nodes are grouped in rows of equal y (the grid mesher's bottom face); row
    j carries the film width w_j = |[y_mid - w/2, y_mid + w/2] n [y_j-, y_j+]|, its
    tributary strip between the midpoints to the neighbouring rows (sum_j w_j = w), and
    a bar joins each two consecutive nodes of a row that the strip's x range overlaps.

    Args:
        points: Rest node positions [m], shape (N, 3).
        centre_x, length, y_mid, width: The strip [m].
        z_face: z of the bottom face [m].

    Returns:
        (bars, shape (B, 2) int32 node pairs (a, c) with x_a < x_c; film width of each
        bar's row w_b [m], (B,); covered fraction phi_b of each bar [-], (B,)).

    Raises:
        SubstrateError: if the strip leaves the face or has no node row under it.
    """
    face = np.flatnonzero(np.abs(points[:, 2] - z_face) < _TOL)
    x0, x1 = centre_x - 0.5 * length, centre_x + 0.5 * length
    y0, y1 = y_mid - 0.5 * width, y_mid + 0.5 * width
    where = (f"substrate at x = {centre_x * 1e3:g} mm ({length * 1e3:g} x {width * 1e3:g} "
             "mm)")
    if face.size == 0:
        raise SubstrateError(f"{where}: the mesh has no nodes on the bottom face z = "
                             f"{z_face * 1e3:g} mm")
    ys = np.unique(np.round(points[face, 1] / _TOL) * _TOL)
    if y0 < ys[0] - _TOL or y1 > ys[-1] + _TOL:
        raise SubstrateError(f"{where}: wider than the bottom face "
                             f"[{ys[0] * 1e3:g}, {ys[-1] * 1e3:g}] mm")
    edges = np.concatenate(([ys[0]], 0.5 * (ys[1:] + ys[:-1]), [ys[-1]]))
    share = np.clip(np.minimum(edges[1:], y1) - np.maximum(edges[:-1], y0), 0.0, None)
    bars, widths, cover = [], [], []
    for y, w in zip(ys, share):
        if w <= _TOL:
            continue
        row = face[np.abs(points[face, 1] - y) < 2 * _TOL]
        row = row[np.argsort(points[row, 0])]
        xs = points[row, 0]
        if xs[0] > x0 + _TOL or xs[-1] < x1 - _TOL:
            raise SubstrateError(f"{where}: reaches past the bottom face's node row at y = "
                                 f"{y * 1e3:g} mm ([{xs[0] * 1e3:g}, {xs[-1] * 1e3:g}] mm)")
        overlap = np.minimum(xs[1:], x1) - np.maximum(xs[:-1], x0)
        for j in np.flatnonzero(overlap > _TOL):
            bars.append((row[j], row[j + 1]))
            widths.append(w)
            cover.append(overlap[j] / (xs[j + 1] - xs[j]))
    if not bars:
        raise SubstrateError(f"{where}: no bottom-face node row lies under it")
    return (np.array(bars, dtype=np.int32), np.array(widths, dtype=np.float64),
            np.array(cover, dtype=np.float64))


class SubstrateStrip:
    """The sensors' films as axial bars on the bottom face (``warpfinger.kernels.substrate``).

    Args:
        model: The :class:`~warpfinger.fem.model.Model` (rest positions, masses, fixed mask).
        centres_x: Rest x of each film's centre on the bottom centre line [m], (n,).
        length: Film length l along x [m].
        width: Film width w [m], centred on the bottom centre line.
        thickness: Film thickness t [m].
        youngs_modulus: Film Young's modulus E [Pa].
        stiffness_scale: Factor on E (<= 1) for the time step; 1 is the film as given.
        y_mid, z_face: The bottom centre line's y and the bottom face's z [m]; default
            the mesh's mid-width and lowest z.

    Attributes:
        bars: Node pairs, shape (B, 2), int32.
        rest_length: L0 of each bar [m], (B,).
        stiffness: k_b = stiffness_scale phi_b E t w_b / L0 [N/m], (B,).
        strip: Film index of each bar, (B,).
        axial_stiffness: The modelled E t w of one film, stiffness_scale included [N].
    """

    def __init__(self, model, *, centres_x, length: float, width: float, thickness: float,
                 youngs_modulus: float, stiffness_scale: float = 1.0,
                 y_mid: float | None = None, z_face: float | None = None):
        for name, value in (("length", length), ("width", width), ("thickness", thickness),
                            ("youngs_modulus", youngs_modulus),
                            ("stiffness_scale", stiffness_scale)):
            if not (math.isfinite(value) and value > 0):
                raise SubstrateError(f"substrate {name} = {value!r}: must be > 0")
        self.model = model
        points = model.rest_positions_np
        y_mid = 0.5 * float(points[:, 1].min() + points[:, 1].max()) if y_mid is None else y_mid
        z_face = float(points[:, 2].min()) if z_face is None else z_face
        self.centres_x = np.atleast_1d(np.asarray(centres_x, dtype=np.float64))
        if self.centres_x.size == 0:
            raise SubstrateError("substrate: no sites")
        self.axial_stiffness = stiffness_scale * youngs_modulus * thickness * width
        parts = [strip_bars(points, centre_x=c, length=length, y_mid=y_mid, width=width,
                            z_face=z_face) for c in self.centres_x]
        self.bars = np.concatenate([p[0] for p in parts])
        self.strip = np.concatenate([np.full(len(p[0]), i) for i, p in enumerate(parts)])
        d = points[self.bars[:, 1]] - points[self.bars[:, 0]]
        self.rest_length = np.linalg.norm(d, axis=1)
        widths = np.concatenate([p[1] for p in parts])
        cover = np.concatenate([p[2] for p in parts])
        self.stiffness = (stiffness_scale * youngs_modulus * thickness * widths * cover
                          / self.rest_length)
        self._omega = self._omega_bound(model)
        dev = model.device
        self._bars = wp.array(self.bars, dtype=wp.int32, device=dev)
        self._rest = wp.array(self.rest_length.astype(np.float32), dtype=float, device=dev)
        self._k = wp.array(self.stiffness.astype(np.float32), dtype=float, device=dev)

    @classmethod
    def from_scene(cls, model, scene) -> SubstrateStrip | None:
        """The films of ``scene.substrate`` (a :class:`warpfinger.scene.SubstrateConfig`),
        each ``scene.sensors.length`` long; None when absent or disabled."""
        from warpfinger.sensing.probes import bottom_line_frame
        from warpfinger.sensing.sensors import paper_points_x, sensor_fits

        cfg = getattr(scene, "substrate", None)
        if cfg is None or not cfg.enabled:
            return None
        length, y_mid, z0, k = bottom_line_frame(scene, model.mesh)
        centres = (paper_points_x(length, k)[1:5] if cfg.centres is None
                   else np.asarray(cfg.centres, dtype=np.float64))
        fits = sensor_fits(centres, "bend", scene.sensors.length, length, k)
        if not np.all(fits):
            bad = [f"{c * 1e3:g}" for c, ok in zip(centres, fits) if not ok]
            raise SubstrateError(f"[substrate] centres_mm {bad}: a {scene.sensors.length * 1e3:g}"
                                 f" mm film there reaches outside the free length "
                                 f"[{k * 1e3:g}, {length * 1e3:g}] mm")
        return cls(model, centres_x=centres, length=scene.sensors.length, width=cfg.width,
                   thickness=cfg.thickness, youngs_modulus=cfg.youngs_modulus,
                   stiffness_scale=cfg.stiffness_scale, y_mid=y_mid, z_face=z0)

    @property
    def bar_count(self) -> int:
        return int(self.bars.shape[0])

    # --- per step ----------------------------------------------------------------------

    def add_forces(self, state, f: wp.array | None = None) -> None:
        """Add the bars' forces at ``state`` to ``f`` [N] (default ``state.particle_f``)."""
        wp.launch(ks.bar_force_kernel, dim=self.bar_count,
                  inputs=[state.particle_q, state.particle_q_lo, self._bars, self._rest,
                          self._k],
                  outputs=[state.particle_f if f is None else f], device=self.model.device)

    # --- time step ---------------------------------------------------------------------

    def _omega_bound(self, model) -> float:
        """Gershgorin bound omega_s = sqrt(max_a 2 sum_{b at a} k_b / m_a) [rad/s] over free
        nodes (kernels.substrate: valid while every bar stretches less than 100 %)."""
        row = np.zeros(model.node_count)
        np.add.at(row, self.bars.ravel(), np.repeat(2.0 * self.stiffness, 2))
        free = model.fixed_mask_np == 0
        rate = row[free] / model.node_mass_np[free]
        return math.sqrt(float(rate.max(initial=0.0)))

    def omega_max(self) -> float:
        """Upper bound on the highest frequency of the bars alone [rad/s]."""
        return self._omega

    def limit_dt(self, state, dt: float) -> float:
        """Combine a time-step estimate ``dt`` [s] (about 2 / omega, as ``stable_dt``'s before
        its safety factor) with the bars: 1 / sqrt(1 / dt^2 + (omega_s / 2)^2) (Weyl's
        inequality for the sum of the stiffnesses, as ``ContactPenalty.limit_dt``)."""
        return 1.0 / math.sqrt(1.0 / dt**2 + (0.5 * self._omega) ** 2)

    # --- diagnostics -------------------------------------------------------------------

    def forces(self, state) -> np.ndarray:
        """The bars' forces alone at ``state`` [N], shape (node_count, 3), float64."""
        f = wp.zeros(self.model.node_count, dtype=wp.vec3, device=self.model.device)
        self.add_forces(state, f)
        return f.numpy().astype(np.float64)

    def lengths(self, state) -> np.ndarray:
        """Current bar lengths L [m], shape (B,), float64."""
        x = state.positions()
        return np.linalg.norm(x[self.bars[:, 1]] - x[self.bars[:, 0]], axis=1)

    def energy(self, state) -> float:
        """E_s = sum_b (k_b / 2) (L - L0)^2 [J], float64 on the host."""
        stretch = self.lengths(state) - self.rest_length
        return float(0.5 * np.sum(self.stiffness * stretch**2))

    def tensions(self, state) -> np.ndarray:
        """T_b = k_b (L - L0) [N], shape (B,), float64 (positive in tension)."""
        return self.stiffness * (self.lengths(state) - self.rest_length)

    def strains(self, state) -> np.ndarray:
        """Engineering strain (L - L0) / L0 of each bar [-], shape (B,)."""
        return self.lengths(state) / self.rest_length - 1.0
