"""Synthetic run directories in the format of docs/run-format.md, from kinematic models.

Stand-ins for ``warpfinger simulate`` output, so sensors, readouts and sweeps can be
tested with known answers:

- :func:`write_finger_run`: the default finger bending under a pressure schedule. The
  bottom line follows a curvature field ``kappa(s, t) = a1(t) phi1(s) + a2(t) phi2(s)``:
  mode 1 (uniform over the chambered length) lags the pressure by a first-order time
  constant and saturates mildly with it; mode 2 (root-heavy) is a damped oscillator
  driven by the pressure, so the bending shape changes during transients. Large
  rotation (about 80 degrees at 19 kPa) makes the tip a nonlinear function of the
  curvature; the bottom face shortens slightly with bending so strain sensors read
  something. Three level cases (4, 10, 19 kPa) and one random schedule.
- :func:`cantilever_line`: the bottom line of a small-deflection Euler-Bernoulli beam
  from its deflection w(s) and slope w'(s) (closed forms in :mod:`warpfinger.sensing.theory`).

Cases carry the built-in scene's TOML (as the current scene code writes it), a coarse
box mesh that moves with the bottom line, and every key docs/run-format.md lists.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from warpfinger.run.schedule import PressurizeHoldRelease, RandomSteps

L, K, W, H = 0.118, 0.012, 0.015, 0.026          # finger length, clamp, width, height [m]
FRAME_RATE = 100.0                               # [Hz]
KAPPA_19KPA = -13.0                              # mode-1 curvature at 19 kPa [1/m]
TAU1 = 0.03                                      # mode-1 lag [s]
OMEGA2, ZETA2, GAIN2 = 2 * np.pi * 4.0, 0.25, 0.3  # mode 2: [rad/s], damping ratio, gain
FACE_OFFSET = 1.0e-3                             # bottom face below the neutral axis [m]


def scene_toml(name: str = "pneunet", overrides=()) -> str:
    """The resolved TOML of a built-in scene, as the current scene code writes it."""
    from warpfinger.scene import load_scene

    return load_scene(name, list(overrides)).to_toml()


# --- Kinematics -------------------------------------------------------------------------

def mode_amplitudes(schedule, duration: float, frame_rate: float = FRAME_RATE, dt=1e-4):
    """(time (F,), pressure (F,), a1 (F,), a2 (F,)) of the two curvature modes [1/m]."""
    steps = int(round(duration / dt))
    every = int(round(1.0 / (frame_rate * dt)))
    a1 = a2 = v2 = 0.0
    t_out, p_out, a1_out, a2_out = [], [], [], []
    for n in range(steps + 1):
        t = n * dt
        p = schedule.value(t)
        if n % every == 0:
            t_out.append(t)
            p_out.append(p)
            a1_out.append(a1)
            a2_out.append(a2)
        u = p / 19e3
        static = KAPPA_19KPA * u * (1.0 + 0.5 * u) / 1.5
        a1 += dt * (static - a1) / TAU1
        v2 += dt * (OMEGA2 ** 2 * (GAIN2 * static - a2) - 2 * ZETA2 * OMEGA2 * v2)
        a2 += dt * v2
    return tuple(np.array(v) for v in (t_out, p_out, a1_out, a2_out))


def curvature_field(s, a1, a2):
    """kappa(s, t) [1/m] on rest x ``s`` (M,), for amplitudes (F,): shape (F, M)."""
    sigma = np.clip(s - K, 0.0, None) / (L - K)
    free = s > K
    phi1 = free / (1.0 + np.exp((s - 0.112) / 0.001))      # chambered part; stiff distal wall
    phi2 = free * (1.0 - sigma) ** 2
    return a1[:, None] * phi1[None] + a2[:, None] * phi2[None]


def _cumtrapz(f, s):
    out = np.zeros_like(f)
    out[..., 1:] = np.cumsum(0.5 * (f[..., 1:] + f[..., :-1]) * np.diff(s), axis=-1)
    return out


def line_from_curvature(s, kappa):
    """Bottom line (F, M, 3) and tangent angle (F, M) from curvature (F, M) on rest x s.

    theta = integral kappa; the face stretches by (1 - FACE_OFFSET kappa);
    x' = stretch cos(theta), z' = stretch sin(theta), starting at (0, W/2, 0).
    """
    theta = _cumtrapz(kappa, s)
    stretch = 1.0 - FACE_OFFSET * kappa
    line = np.empty(kappa.shape + (3,))
    line[..., 0] = _cumtrapz(stretch * np.cos(theta), s)
    line[..., 1] = W / 2
    line[..., 2] = _cumtrapz(stretch * np.sin(theta), s)
    return line, theta


def cantilever_line(s, clamp: float, w, slope, height: float, y: float = 0.0):
    """Bottom line of a small-deflection beam, clamped for x <= clamp: shape (..., M, 3).

    The neutral axis (at height/2) moves to (x, w(x - clamp)); the section turns by
    theta = atan(w'), so the bottom fibre is at (x + h/2 sin theta, w + h/2 (1 - cos theta)).

    Args:
        s: Rest x of the samples [m], (M,).
        clamp: k [m].
        w, slope: Deflection [m] and slope at s - k, (..., M); zero where s <= k.
    """
    theta = np.arctan(slope)
    line = np.empty(np.shape(w) + (3,))
    line[..., 0] = s + 0.5 * height * np.sin(theta)
    line[..., 1] = y
    line[..., 2] = w + 0.5 * height * (1.0 - np.cos(theta))
    return line


# --- Mesh -------------------------------------------------------------------------------

def box_mesh(cells=(12, 1, 1), length=L, width=W, height=H):
    """Rest nodes (N, 3), positively oriented tets (T, 4) and outward faces of a box grid."""
    nx, ny, nz = cells
    xs, ys, zs = (np.linspace(0, length, nx + 1), np.linspace(0, width, ny + 1),
                  np.linspace(0, height, nz + 1))
    nodes = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    nid = np.arange(nodes.shape[0]).reshape(nx + 1, ny + 1, nz + 1)
    paths = [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]
    tets = []
    for i in range(nx):
        for j in range(ny):
            for k in range(nz):
                for order in paths:                      # Kuhn: 6 tets along the diagonal
                    c = np.array([i, j, k])
                    verts = [nid[tuple(c)]]
                    for axis in order:
                        c = c.copy()
                        c[axis] += 1
                        verts.append(nid[tuple(c)])
                    tets.append(verts)
    tets = np.array(tets, dtype=np.int32)
    e = nodes[tets[:, 1:]] - nodes[tets[:, :1]]
    flip = np.linalg.det(e) < 0
    tets[flip, 1], tets[flip, 2] = tets[flip, 2].copy(), tets[flip, 1].copy()
    faces, opposite = [], []
    for a, b, c, d in [(1, 2, 3, 0), (0, 3, 2, 1), (0, 1, 3, 2), (0, 2, 1, 3)]:
        faces.append(tets[:, [a, b, c]])
        opposite.append(tets[:, d])
    faces, opposite = np.concatenate(faces), np.concatenate(opposite)
    keys = np.sort(faces, axis=1)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    boundary = counts[inverse.ravel()] == 1
    faces, opposite = faces[boundary], opposite[boundary]
    p = nodes[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    inward = (normal * (nodes[opposite] - p[:, 0])).sum(axis=1) > 0
    faces[inward] = faces[inward][:, ::-1]
    return nodes, tets, faces.astype(np.int32)


def move_nodes(rest, s, line, theta):
    """Node positions (F, N, 3): each section turns with the bottom line's tangent."""
    bx = np.stack([np.interp(rest[:, 0], s, line[f, :, 0]) for f in range(line.shape[0])])
    bz = np.stack([np.interp(rest[:, 0], s, line[f, :, 2]) for f in range(line.shape[0])])
    th = np.stack([np.interp(rest[:, 0], s, theta[f]) for f in range(line.shape[0])])
    out = np.empty((line.shape[0],) + rest.shape)
    out[..., 0] = bx - rest[:, 2] * np.sin(th)
    out[..., 1] = rest[:, 1]
    out[..., 2] = bz + rest[:, 2] * np.cos(th)
    return out


# --- Writing ------------------------------------------------------------------------------

def write_case(out_dir, *, name, kind, level_pa, seed, time, pressure, s, line, settled,
               theta, toml, cells=(12, 1, 1), length=L, clamp=K) -> Path:
    """Write ``out_dir/<name>.npz`` with every key of docs/run-format.md."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rest, tets, faces = box_mesh(cells, length=length)
    nodes = move_nodes(rest, s, line, theta)
    surf_ids = np.unique(faces)
    remap = np.full(rest.shape[0], -1, dtype=np.int32)
    remap[surf_ids] = np.arange(surf_ids.size, dtype=np.int32)
    paper_x = clamp + np.arange(6) * (length - clamp) / 5.0
    paper = np.stack([np.stack([np.interp(paper_x, s, line[f, :, j]) for j in range(3)], -1)
                      for f in range(line.shape[0])])
    p = np.asarray(pressure, np.float64).reshape(-1, 1)
    arrays = {
        "case": np.array(name), "kind": np.array(kind), "level_pa": np.float64(level_pa),
        "seed": np.int64(seed), "time_s": np.asarray(time, np.float64), "pressure_pa": p,
        "tip_m": line[:, -1].copy(), "settled_tip_m": settled[-1].copy(),
        "paper_points_m": paper, "bottom_line_s_m": np.asarray(s, np.float64),
        "bottom_line_m": line, "settled_bottom_line_m": settled,
        "surface_faces": remap[faces], "surface_face_cavity": np.full(len(faces), -1, np.int32),
        "surface_rest_m": rest[surf_ids], "surface_points_m": nodes[:, surf_ids].astype(np.float32),
        "surface_node_ids": surf_ids.astype(np.int32),
        "node_points_m": nodes.astype(np.float32), "rest_points_m": rest, "tets": tets,
        "cavity_volume_m3": 13521e-9 * (1.0 + p / 40e3),
        "clamp_reaction_n": np.zeros((len(time), 3)), "scene_toml": np.array(toml),
    }
    path = out_dir / f"{name}.npz"
    tmp = out_dir / f".{name}.tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


def finger_case(out_dir, name, kind, schedule, duration, *, level_pa=np.nan, seed=-1,
                toml=None, cells=(12, 1, 1), spacing=1e-3) -> Path:
    """One case of the kinematic finger under ``schedule`` (Pa)."""
    time, pressure, a1, a2 = mode_amplitudes(schedule, duration)
    s = np.linspace(0.0, L, int(round(L / spacing)) + 1)
    line, theta = line_from_curvature(s, curvature_field(s, a1, a2))
    settled, _ = line_from_curvature(s, np.zeros((1, s.size)))
    return write_case(out_dir, name=name, kind=kind, level_pa=level_pa, seed=seed, time=time,
                      pressure=pressure, s=s, line=line, settled=settled[0], theta=theta,
                      toml=toml if toml is not None else scene_toml(), cells=cells)


def write_finger_run(out_dir, levels_kpa=(4.0, 10.0, 19.0), random_seed: int | None = 0,
                     cells=(12, 1, 1)) -> list[Path]:
    """Three level cases (pressurise 0.5 s, hold 0.5 s, release 0.5 s) and a random one."""
    toml = scene_toml()
    paths = []
    for lv in levels_kpa:
        sched = PressurizeHoldRelease(level=lv * 1e3)
        paths.append(finger_case(out_dir, f"p{round(lv):02d}kPa", "level", sched,
                                 sched.duration_s, level_pa=lv * 1e3, toml=toml, cells=cells))
    if random_seed is not None:
        sched = RandomSteps(seed=random_seed)
        paths.append(finger_case(out_dir, f"random_s{random_seed}", "schedule", sched,
                                 sched.duration_s, seed=random_seed, toml=toml, cells=cells))
    (Path(out_dir) / "summary.json").write_text(json.dumps(
        {"scene": "pneunet", "synthetic": "tests/synthetic_runs.py",
         "cases": {p.stem: {} for p in paths}}))
    return paths
