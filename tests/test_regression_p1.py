"""The P1 tetrahedron's results do not move under refactoring of the code around it.

The fixture ``fixtures/p1_level_case_8mm_4kpa.npz`` holds arrays of the case file that

    warpfinger simulate pneunet --max-size-mm 8 --pressure-kpa 4 --duration-s 0.03 --jobs 1

wrote before the element, term and solver interfaces were introduced (mesh, settled tip,
every frame's node positions, probes, cavity volume, clamp reaction). The same run now
must give the same numbers to float32 rounding: the settle is a float64 Newton solve (the
same sparse LU as then, so the same iterates to float64 rounding), and the explicit steps
run in float32.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from warpfinger.cli import main

FIXTURE = Path(__file__).parent / "fixtures" / "p1_level_case_8mm_4kpa.npz"


@pytest.mark.slow
def test_coarse_level_case_equals_the_recorded_one(tmp_path):
    from warpfinger.scene import SolverConfig

    args = ["simulate", "pneunet", "--max-size-mm", "8", "--pressure-kpa", "4",
            "--duration-s", "0.03", "--jobs", "1", "--out", str(tmp_path)]
    if "linear" in getattr(SolverConfig, "__dataclass_fields__", {}):
        args += ["--set", 'solver.linear="superlu"']   # the factorisation the fixture used
    assert main(args) == 0
    new = np.load(tmp_path / "p04kPa.npz")
    old = np.load(FIXTURE)
    np.testing.assert_array_equal(new["tets"], old["tets"])       # the same mesh
    np.testing.assert_array_equal(new["time_s"], old["time_s"])
    np.testing.assert_array_equal(new["pressure_pa"], old["pressure_pa"])
    # Positions: float32 coordinates of about 0.12 m, ulp 7.5e-9 m. The explicit steps
    # amplify a rounding difference of the start by at most the damped system's growth
    # over 2,347 steps, which stays O(1): allow 8 ulp (6e-8 m), against a tip motion of
    # 1.1e-4 m in this case (so a change of 5e-4 of the motion would fail).
    atol = 8 * np.spacing(np.float32(0.12))
    for key in ("settled_tip_m", "tip_m", "paper_points_m", "bottom_line_m", "node_points_m"):
        np.testing.assert_allclose(new[key], old[key], rtol=0, atol=atol, err_msg=key)
    # Cavity volume (about 1.3e-5 m^3) and clamp reaction (about the weight, 0.1 N) from
    # those positions: relative float32 rounding of sums over thousands of faces / nodes.
    np.testing.assert_allclose(new["cavity_volume_m3"], old["cavity_volume_m3"], rtol=1e-5)
    np.testing.assert_allclose(new["clamp_reaction_n"], old["clamp_reaction_n"],
                               rtol=1e-3, atol=1e-5)
    np.testing.assert_allclose(new["peak_stretch"], old["peak_stretch"], rtol=1e-5)
