"""Synthetic run directories in the format of docs/run-format.md, for the exporter tests.

The mesh is the real default finger meshed coarsely (6 mm); the motion is prescribed in
closed form instead of simulated, so every exported number can be checked exactly:

* ``p19kPa`` (level): pressure ramps to 19 kPa and back over ``frames`` frames; the free
  length bends toward the bottom (-z) about the clamp edge with curvature proportional to
  the pressure, the bottom face inextensible, and the width swells by up to 2 %.
* ``p04kPa`` (level): the whole body stretched homogeneously, F = diag(lam, lt, lt) with
  lam = 1 + 0.1 p / p_max and lt = lam^-0.45, so stresses have a closed form.

Frame 0 is the rest shape in both (the synthetic finger settles to its rest shape).
"""

from __future__ import annotations

from functools import lru_cache
import math
from pathlib import Path

import numpy as np

FRAME_RATE_HZ = 100.0
FREE_BEND_RAD = 0.5 * math.pi
"""Bend angle of the free length at 19 kPa."""


@lru_cache(maxsize=1)
def coarse_finger():
    """(scene, mesh) of the default finger at 6 mm."""
    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.scene import load_scene

    scene = load_scene("pneunet", ["mesh.max_size_mm=6"])
    return scene, build_mesh(scene)


def pressure_schedule(frames: int, peak_pa: float) -> np.ndarray:
    """Up in the first 40 % of the frames, hold to 60 %, down to 0 at the last [Pa]."""
    u = np.linspace(0.0, 1.0, frames)
    shape = np.interp(u, [0.0, 0.4, 0.6, 1.0], [0.0, 1.0, 1.0, 0.0])
    return peak_pa * shape


def bend_map(X: np.ndarray, fraction: float, scene) -> np.ndarray:
    """Positions [m] of rest points ``X`` (n, 3) bent by ``fraction`` of FREE_BEND_RAD.

    For x > k: theta = kappa (x - k), x' = k + (R + z) sin theta, z' = -R + (R + z) cos theta
    with R = 1 / kappa (centre of curvature below the bottom face, which keeps its length);
    the width swells by 2 % of ``fraction`` about mid-width.
    """
    geo = scene.geometry
    k, L = geo.fixed_length, geo.length
    out = np.array(X, dtype=np.float64)
    out[:, 1] = 0.5 * geo.width + (1.0 + 0.02 * fraction) * (X[:, 1] - 0.5 * geo.width)
    if fraction == 0.0:
        return out
    kappa = fraction * FREE_BEND_RAD / (L - k)
    R = 1.0 / kappa
    free = X[:, 0] > k
    theta = kappa * (X[free, 0] - k)
    r = R + X[free, 2]
    out[free, 0] = k + r * np.sin(theta)
    out[free, 2] = -R + r * np.cos(theta)
    return out


def stretch_gradient(fraction: float) -> np.ndarray:
    """F = diag(lam, lt, lt) of the homogeneous case, lam = 1 + 0.1 fraction, lt = lam^-0.45."""
    lam = 1.0 + 0.1 * fraction
    lt = lam ** -0.45
    return np.diag([lam, lt, lt])


def _surface(mesh):
    ids, faces = np.unique(mesh.surface_faces, return_inverse=True)
    faces = faces.reshape(-1, 3).astype(np.int32)
    key = {tuple(sorted(f)): c for f, c in zip(mesh.pressure_faces.tolist(),
                                                mesh.pressure_face_cavity.tolist())}
    cavity = np.array([key.get(tuple(sorted(f)), -1) for f in mesh.surface_faces.tolist()],
                      dtype=np.int32)
    return ids.astype(np.int32), faces, cavity


def case_arrays(name: str, frames: int = 11) -> dict:
    """The arrays of one synthetic case, keyed as in docs/run-format.md."""
    from warpfinger.geometry.mesh import cavity_volumes

    scene, mesh = coarse_finger()
    geo = scene.geometry
    L, W, k = geo.length, geo.width, geo.fixed_length
    peak = 19e3 if name == "p19kPa" else 4e3
    pressure = pressure_schedule(frames, peak)
    if name == "p19kPa":
        def deform(X, f):
            return bend_map(X, f, scene)
    elif name == "p04kPa":
        def deform(X, f):
            return X @ stretch_gradient(f).T
    else:
        raise ValueError(name)
    ids, faces, face_cavity = _surface(mesh)
    line_s = np.linspace(0.0, L, int(round(L / 1e-3)) + 1)
    line = np.column_stack([line_s, np.full_like(line_s, W / 2), np.zeros_like(line_s)])
    paper = np.column_stack([k + np.arange(6) * (L - k) / 5, np.full(6, W / 2), np.zeros(6)])
    tip = np.array([[L, W / 2, 0.0]])
    nodes, tips, papers, lines, vols = [], [], [], [], []
    for p in pressure:
        f = p / peak
        x = deform(mesh.points, f)
        nodes.append(x.astype(np.float32))
        tips.append(deform(tip, f)[0])
        papers.append(deform(paper, f))
        lines.append(deform(line, f))
        vols.append(cavity_volumes(x, mesh.pressure_faces, mesh.pressure_face_cavity,
                                   mesh.cavity_count))
    nodes = np.stack(nodes)
    return {
        "case": np.str_(name), "kind": np.str_("level"), "level_pa": np.float64(peak),
        "seed": np.int64(-1),
        "time_s": np.arange(frames) / FRAME_RATE_HZ,
        "pressure_pa": pressure[:, None].copy(),
        "tip_m": np.stack(tips), "settled_tip_m": tips[0].copy(),
        "paper_points_m": np.stack(papers),
        "bottom_line_s_m": line_s, "bottom_line_m": np.stack(lines),
        "settled_bottom_line_m": lines[0].copy(),
        "surface_faces": faces, "surface_face_cavity": face_cavity,
        "surface_rest_m": mesh.points[ids], "surface_points_m": nodes[:, ids],
        "surface_node_ids": ids,
        "node_points_m": nodes, "rest_points_m": mesh.points, "tets": mesh.tets,
        "cavity_volume_m3": np.stack(vols),
        "clamp_reaction_n": np.zeros((frames, 3)),
        "scene_toml": np.str_(scene.to_toml()),
    }


def make_run(run_dir, cases=("p19kPa", "p04kPa"), frames: int = 11) -> Path:
    """Write the synthetic cases (and a ``summary.json``) to ``run_dir``; return it."""
    import json

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    for name in cases:
        np.savez(run_dir / f"{name}.npz", **case_arrays(name, frames))
    (run_dir / "summary.json").write_text(json.dumps(
        {"scene": "pneunet", "synthetic": True, "cases": {c: {} for c in cases}}))
    return run_dir
