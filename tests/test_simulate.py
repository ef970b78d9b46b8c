"""The simulation driver: case files in the documented format, the settled state, the
clamp reaction, reproducibility, and blow-up handling (coarse cantilever, short runs)."""

import json
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest

from warpfinger.run.cases import plan_cases
from warpfinger.errors import WarpfingerError
from warpfinger.run.runs import REQUIRED, load_case, load_run
from warpfinger.scene import load_scene
from warpfinger.run.simulate import simulate

COARSE = ["mesh.max_size_mm=5", "mesh.min_layers=1"]
DURATION = 0.05   # s: 6 frames at 100 Hz


@pytest.fixture(scope="module")
def beam_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("beam")
    scene = load_scene("cantilever", COARSE)
    cases = plan_cases(scene, levels=[2e-5])
    summary = simulate(scene, cases, out, duration=DURATION, quasi_static=False, stream=None)
    return scene, out, summary


def test_case_file_has_the_documented_arrays(beam_run):
    scene, out, summary = beam_run
    (case,) = load_run(out)
    assert case.name == "tip20uN" and case.kind == "level"
    for key in REQUIRED + ("cavity_volume_m3", "clamp_reaction_n", "surface_face_cavity"):
        assert key in case.arrays, key
    frames = int(round(DURATION * scene.output.frame_rate)) + 1
    assert case["time_s"].shape == (frames,)
    np.testing.assert_allclose(case["time_s"], np.arange(frames) / scene.output.frame_rate)
    assert case["paper_points_m"].shape == (frames, 6, 3)
    # Bottom line sampled every 1 mm from 0 to L = 118 mm: 119 samples.
    assert case["bottom_line_s_m"].shape == (119,)
    for key, value in case.arrays.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f" and key != "level_pa":
            assert np.all(np.isfinite(value)), key
    entry = json.loads((out / "summary.json").read_text())["cases"]["tip20uN"]
    assert entry["complete"] and entry["frames"] == frames and entry["steps"] > 0


def test_first_frame_is_the_settled_state(beam_run):
    _, out, _ = beam_run
    (case,) = load_run(out)
    # At t = 0 the load is zero: the first frame is the settled state itself.
    np.testing.assert_array_equal(case["tip_m"][0], case["settled_tip_m"])
    np.testing.assert_allclose(case["bottom_line_m"][0], case["settled_bottom_line_m"],
                               atol=1e-7)   # float32 node positions, ~1e-8 m at 0.1 m


def test_clamp_reaction_balances_the_weight(tmp_path):
    # The beam hanging from its clamp (gravity along +x), where its weight is large
    # beside float32 force noise: the settled frame is static equilibrium, so the clamp
    # carries the whole weight, R = -m g.
    scene = load_scene("cantilever", COARSE + ["gravity.acceleration_m_s2=[9.81, 0.0, 0.0]"])
    simulate(scene, plan_cases(scene, levels=[0.0]), tmp_path, duration=0.01,
             quasi_static=False, stream=None)
    (case,) = load_run(tmp_path)
    weight = scene.material.density * 0.118 * 0.010 * 0.005 * np.array([9.81, 0.0, 0.0])
    # Error bound: each clamped node's float32 elastic force carries rounding of about
    # 2^-23 K h^2 (stress K (J - 1) at J ~ 1, times an element face h^2), added over the
    # clamped nodes; plus the relaxation tolerance, 1e-4 of the load (simulate.RELAX_TOL).
    from warpfinger.geometry.mesher import build_mesh

    fixed = build_mesh(scene).fixed_nodes.size
    noise = fixed * 2.0**-23 * scene.material.bulk * scene.mesh.max_size**2
    np.testing.assert_allclose(case["clamp_reaction_n"][0], -weight,
                               atol=noise + 1e-4 * np.linalg.norm(weight))


def test_tip_moves_with_the_load(beam_run):
    _, out, _ = beam_run
    (case,) = load_run(out)
    dz = (case["tip_m"] - case["settled_tip_m"])[:, 2]
    # The load ramps up over 0.5 s along -z; in the first 50 ms the tip starts down.
    assert dz[-1] < 0 and np.all(np.diff(case["tip_force_n"][:, 2]) <= 0)


def test_same_scene_same_numbers(beam_run, tmp_path):
    scene, out, _ = beam_run
    simulate(scene, plan_cases(scene, levels=[2e-5]), tmp_path, duration=DURATION,
             quasi_static=False, stream=None)
    a, b = load_case(out / "tip20uN.npz"), load_case(tmp_path / "tip20uN.npz")
    for key in ("tip_m", "node_points_m", "clamp_reaction_n", "bottom_line_m"):
        np.testing.assert_array_equal(a[key], b[key])


def test_case_file_scene_says_how_the_run_was_made(tmp_path):
    # simulate(quasi_static=True) on a scene whose [solver] says false: the case file's own
    # scene must read true, so that the file alone tells a quasi-static run from a
    # transient one.
    import tomllib

    scene = load_scene("cantilever", COARSE)
    assert scene.solver.quasi_static is False
    simulate(scene, plan_cases(scene, levels=[1e-5]), tmp_path, duration=0.01,
             quasi_static=True, stream=None)
    (case,) = load_run(tmp_path)
    assert tomllib.loads(str(case["scene_toml"]))["solver"]["quasi_static"] is True
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["quasi_static"] is True


def test_second_run_adds_its_cases_to_the_summary(beam_run, tmp_path):
    scene, _, _ = beam_run
    simulate(scene, plan_cases(scene, levels=[1e-5]), tmp_path, duration=0.01,
             quasi_static=False, stream=None)
    simulate(scene, plan_cases(scene, levels=[2e-5]), tmp_path, duration=0.01,
             quasi_static=False, stream=None)
    cases = json.loads((tmp_path / "summary.json").read_text())["cases"]
    assert set(cases) == {"tip10uN", "tip20uN"}


def test_blow_up_keeps_good_frames_and_names_the_step(tmp_path, monkeypatch):
    from warpfinger.run.simulate import CaseRunner
    from warpfinger.fem.solvers.explicit import SolverExplicit

    scene = load_scene("cantilever", COARSE)
    real_dt, real_settle = SolverExplicit.stable_dt, CaseRunner.settle
    broken = {"on": False}

    def unstable_after_settling(self, state):
        # Four times the stable step once the case has started: symplectic Euler is
        # unstable beyond 2 / omega_max, so the run must blow up within a few frames.
        return real_dt(self, state) * (4.0 if broken["on"] else 1.0)

    def settle_then_break(self):
        result = real_settle(self)
        broken["on"] = True
        return result

    monkeypatch.setattr(CaseRunner, "settle", settle_then_break)
    monkeypatch.setattr(SolverExplicit, "stable_dt", unstable_after_settling)
    with pytest.raises(WarpfingerError, match=r"step \d+, t = "):
        simulate(scene, plan_cases(scene, levels=[2e-5]), tmp_path, duration=0.2,
                 quasi_static=False, stream=None)
    assert not (tmp_path / "tip20uN.npz").exists()
    partial = np.load(tmp_path / "tip20uN.partial.npz")
    assert not bool(partial["complete"]) and len(partial["time_s"]) >= 1
    assert np.all(np.isfinite(partial["node_points_m"]))
    entry = json.loads((tmp_path / "summary.json").read_text())["cases"]["tip20uN"]
    assert not entry["complete"] and "step" in entry["failure"]
    with pytest.raises(WarpfingerError, match="holds no case"):
        load_run(tmp_path)   # a failed case is not read as a result


_ORPHAN_PARENT = """
import json, os, sys
from warpfinger.run.cluster import connect

if __name__ == "__main__":
    with connect(2) as client:
        pids = sorted(client.run(os.getpid).values())
        with open(sys.argv[1], "w") as f:
            json.dump(pids, f)
        os._exit(0)       # the parent dies without cleaning up, as under SIGKILL
"""


def test_workers_end_when_their_parent_is_killed(tmp_path):
    """simulate's workers (a Dask LocalCluster) must not go on simulating, unseen, on
    cores the user believes free once the command that started them is gone."""
    script = tmp_path / "parent.py"
    script.write_text(_ORPHAN_PARENT)
    pid_file = tmp_path / "workers.json"
    # No pipes: the workers must not hold any stream this test waits on.
    subprocess.run([sys.executable, str(script), str(pid_file)], stdin=subprocess.DEVNULL,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, timeout=120, check=True)
    pids = json.loads(pid_file.read_text())
    assert len(pids) == 2
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and any(_alive(pid) for pid in pids):
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in pids)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie has exited: only its table entry waits for a parent to reap it.
    stat = Path(f"/proc/{pid}/stat")
    return not (stat.exists() and stat.read_text().split(")")[-1].split()[0] == "Z")


def test_progress_gives_the_time_left_from_the_rate_so_far():
    """Time left = elapsed (1 - f) / f at fraction f of the work."""
    import io

    from warpfinger.run.progress import Progress

    bar = Progress("case", 2.0, stream=io.StringIO())
    bar.start = 0.0
    assert bar.left(0.25, 30.0) == ", about 90 s left"
    assert bar.left(0.5, 600.0) == ", about 10.0 min left"
    assert bar.left(0.1, 1800.0) == ", about 4.5 h left"
    assert bar.left(0.0, 5.0) == "" and bar.left(1.0, 5.0) == ""
    bar.update(0.5)
    assert "about" in bar.stream.getvalue() and "left" in bar.stream.getvalue()
