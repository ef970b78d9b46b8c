"""Cameras that frame a case: the settled finger and everything it moved through.

Shared by the rerun blueprint (the 3D views' eyes) and the USD stage (its primary camera).
One rule places them: look from in front of the x-z plane the finger bends in, at a
target on the settled body, from the least distance at which the whole box of the case is
inside a pinhole's field, times a margin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CaseFrame", "frame_eye", "look_basis", "EYE_DIRECTION", "EYE_MARGIN"]

EYE_DIRECTION = (0.42, -0.82, -0.39)
"""From the look target toward the eye: in front of the x-z plane the finger bends in,
turned toward the tip and lowered a little (z up), so that the bottom face, which carries
the sensor sites and the paper's points, faces the eye."""
EYE_MARGIN = 1.1
"""The least distance that frames the box, times this."""


@dataclass
class CaseFrame:
    """What a case's camera frames: its settled body and everything it moved through [m]."""

    settled_lo: np.ndarray
    settled_hi: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def of(cls, settled_points) -> "CaseFrame":
        pts = np.asarray(settled_points, np.float64)
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return cls(lo, hi, lo.copy(), hi.copy())

    def include(self, points) -> None:
        pts = np.asarray(points, np.float64)
        self.lo = np.minimum(self.lo, pts.min(axis=0))
        self.hi = np.maximum(self.hi, pts.max(axis=0))

    def corners(self) -> np.ndarray:
        """The 8 corners of the box the case moved through [m], (8, 3)."""
        lo, hi = self.lo, self.hi
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                         for z in (lo[2], hi[2])])


def look_basis(direction):
    """(forward, right, up) unit vectors of an eye looking along -``direction``, z up."""
    back = np.asarray(direction, np.float64)
    back = back / np.linalg.norm(back)
    forward = -back
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    return forward, right, np.cross(right, forward)


def frame_eye(frame: CaseFrame, fov_y_deg: float, min_aspect: float, *,
              direction=EYE_DIRECTION, margin: float = EYE_MARGIN):
    """Eye position and look target [m] that show the whole of ``frame``'s box.

    The target is the centre of the box the case moved through, moved into the settled
    body's box (the orbit centre stays on the finger). A corner c of the box, at r = c -
    target, is in view when |r . right| <= tan(a_x) (d + r . forward) and |r . up| <=
    tan(a_y) (d + r . forward), a_y half the vertical field, tan(a_x) = aspect tan(a_y);
    d is the least distance that holds for all 8 corners, times ``margin``.

    Args:
        frame: The boxes to frame.
        fov_y_deg: The pinhole's vertical field of view [deg].
        min_aspect: The narrowest width / height of the image it is framed for.

    Returns:
        (position (3,), look_target (3,), eye_up (3,): the world's z, so orbiting keeps the
        finger's x-z plane upright).
    """
    target = np.clip((frame.lo + frame.hi) / 2, frame.settled_lo, frame.settled_hi)
    forward, right, up = look_basis(direction)
    ty = np.tan(np.radians(fov_y_deg) / 2)
    tx = min_aspect * ty
    r = frame.corners() - target
    need = np.maximum(np.abs(r @ right) / tx, np.abs(r @ up) / ty) - r @ forward
    distance = margin * max(float(need.max()), 1e-3)
    return target - distance * forward, target, np.array([0.0, 0.0, 1.0])


