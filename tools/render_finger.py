"""Render a saved case's deformed finger, coloured by displacement, to a PNG (matplotlib).
Shows the frame of peak chamber pressure by default: outer surface, settled bottom line, tip path.

    python tools/render_finger.py RUN_DIR/p19kPa.npz --out docs/finger_19kPa.png
"""

from __future__ import annotations

import argparse
from pathlib import Path
import sys

import numpy as np


def peak_frame(case) -> int:
    """Index of the frame with the highest chamber pressure (the first, on ties)."""
    p = np.asarray(case["pressure_pa"]).reshape(len(case.time), -1)
    return int(np.argmax(p.max(axis=1))) if p.size else 0


def outer_faces(case, frame: int) -> tuple[np.ndarray, np.ndarray]:
    """Outer-surface triangles at ``frame`` [mm], (n, 3, 3), and their displacement from the
    settled state (the mean of their vertices') [mm], (n,). Cavity walls are left out."""
    pts = np.asarray(case["surface_points_m"][frame], dtype=np.float64) * 1e3
    settled = np.asarray(case["surface_points_m"][0], dtype=np.float64) * 1e3
    faces = np.asarray(case["surface_faces"])
    cavity = np.asarray(case.arrays.get("surface_face_cavity", np.full(len(faces), -1)))
    faces = faces[cavity < 0]
    disp = np.linalg.norm(pts - settled, axis=1)
    return pts[faces], disp[faces].mean(axis=1)


def render(case, out: Path, *, frame: int | None = None, elev: float = 18.0,
           azim: float = -62.0, dpi: int = 160) -> Path:
    """Draw frame ``frame`` (default: peak pressure) of ``case`` and save it to ``out``.

    Args:
        case: A :class:`warpfinger.run.runs.Case`.
        out: The PNG to write (atomically).
        frame: Frame index; ``None`` for the frame of peak pressure.
        elev: Camera elevation [deg].
        azim: Camera azimuth [deg] (-90 looks along +y, at the finger's side).
        dpi: Resolution of the saved figure.

    Returns:
        ``out``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

    from warpfinger.errors import WarpfingerError
    from warpfinger.run.atomic import atomic_write

    n = len(case.time)
    frame = peak_frame(case) if frame is None else frame
    if not 0 <= frame < n:
        raise WarpfingerError(f"--frame {frame}: the case has frames 0..{n - 1}")
    pts = np.asarray(case["surface_points_m"][frame], dtype=np.float64) * 1e3
    tri, face_disp = outer_faces(case, frame)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    light = np.array([-0.35, -0.6, 0.72])
    shade = 0.55 + 0.45 * np.clip(normal @ (light / np.linalg.norm(light)), 0.0, 1.0)
    vmax = max(float(face_disp.max()), 1e-9)
    cmap = matplotlib.colormaps["viridis"]
    rgba = cmap(face_disp / vmax)
    rgba[:, :3] *= shade[:, None]

    fig = plt.figure(figsize=(8.0, 5.2))
    ax = fig.add_subplot(projection="3d")
    ax.add_collection3d(Poly3DCollection(tri, facecolors=rgba, edgecolors="none"))
    rest_line = np.asarray(case["settled_bottom_line_m"]) * 1e3
    ax.add_collection3d(Line3DCollection([rest_line], colors="0.45", linestyles="--",
                                         linewidths=1.0, label="settled bottom line"))
    tip = np.asarray(case["tip_m"][: frame + 1]) * 1e3
    ax.plot(tip[:, 0], tip[:, 1], tip[:, 2], color="tab:orange", lw=1.5, label="tip path")
    both = np.vstack([pts, rest_line])
    lo, hi = both.min(axis=0), both.max(axis=0)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_zlim(lo[2], hi[2])
    ax.set_box_aspect(np.maximum(hi - lo, 1e-3))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("y [mm]")
    ax.yaxis.set_major_locator(matplotlib.ticker.MaxNLocator(2))
    ax.set_zlabel("z [mm]")
    pressure = float(np.asarray(case["pressure_pa"]).reshape(n, -1)[frame].max()) / 1e3
    d_tip = (np.asarray(case["tip_m"][frame]) - np.asarray(case["settled_tip_m"])) * 1e3
    ax.set_title(f"{case.name}: {pressure:.1f} kPa at t = {case.time[frame]:.2f} s; "
                 f"tip moved x {d_tip[0]:+.1f}, z {d_tip[2]:+.1f} mm", fontsize=10)
    sm = matplotlib.cm.ScalarMappable(cmap=cmap, norm=matplotlib.colors.Normalize(0.0, vmax))
    fig.colorbar(sm, ax=ax, shrink=0.6, pad=0.1, label="displacement from settled [mm]")
    ax.legend(loc="upper right", fontsize=8)
    out = Path(out)
    try:
        with atomic_write(out) as tmp:
            fig.savefig(tmp, dpi=dpi, bbox_inches="tight", format="png")
    finally:
        plt.close(fig)
    return out


def main(argv=None) -> int:
    from warpfinger.errors import WarpfingerError
    from warpfinger.run.runs import load_case

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("case", metavar="RUN_DIR/CASE.npz", help="a saved case file")
    parser.add_argument("--out", required=True, metavar="FILE.png", help="the picture to write")
    parser.add_argument("--frame", type=int, default=None,
                        help="frame index (default: the frame of peak pressure)")
    parser.add_argument("--elev", type=float, default=18.0, help="camera elevation [deg]")
    parser.add_argument("--azim", type=float, default=-62.0, help="camera azimuth [deg]")
    parser.add_argument("--dpi", type=int, default=160, help="resolution")
    args = parser.parse_args(argv)
    try:
        if Path(args.out).suffix.lower() != ".png":
            raise WarpfingerError(f"--out {args.out}: the file name must end in .png")
        path = render(load_case(args.case), Path(args.out), frame=args.frame,
                      elev=args.elev, azim=args.azim, dpi=args.dpi)
    except WarpfingerError as exc:
        print(f"render_finger: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
