"""Reading run directories written by ``warpfinger simulate`` (format: docs/run-format.md)."""

from __future__ import annotations

from dataclasses import dataclass
import json
from pathlib import Path

import numpy as np

from warpfinger.errors import WarpfingerError

REQUIRED = ("case", "kind", "time_s", "pressure_pa", "tip_m", "settled_tip_m",
            "paper_points_m", "bottom_line_s_m", "bottom_line_m", "settled_bottom_line_m",
            "surface_faces", "surface_points_m", "scene_toml")


class RunError(WarpfingerError):
    """A run directory or case file that is missing, empty or inconsistent."""


@dataclass(frozen=True, eq=False)
class Case:
    """One simulated case: its arrays, by the names of docs/run-format.md."""

    name: str
    path: Path
    arrays: dict

    def __getitem__(self, key):
        return self.arrays[key]

    @property
    def kind(self) -> str:
        return str(self.arrays["kind"])

    @property
    def time(self) -> np.ndarray:
        """Frame times [s], shape (F,)."""
        return self.arrays["time_s"]

    @property
    def tip_displacement(self) -> np.ndarray:
        """Tip displacement from the settled state [m], shape (F, 3)."""
        return self.arrays["tip_m"] - self.arrays["settled_tip_m"]


def load_case(path) -> Case:
    """Read and check one ``<case>.npz``."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise RunError(f"cannot read case file '{path}': {exc}") from None
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise RunError(f"'{path}' is not a warpfinger case: missing {', '.join(missing)}")
    for key in ("case", "kind", "scene_toml"):
        arrays[key] = str(arrays[key])
    frames = arrays["time_s"].shape[0]
    for key in ("pressure_pa", "tip_m", "paper_points_m", "bottom_line_m", "surface_points_m"):
        if arrays[key].shape[0] != frames:
            raise RunError(f"'{path}': {key} has {arrays[key].shape[0]} frames, "
                           f"time_s has {frames}")
    if arrays["bottom_line_m"].shape[1] != arrays["bottom_line_s_m"].shape[0]:
        raise RunError(f"'{path}': bottom_line_m and bottom_line_s_m disagree in length")
    return Case(name=arrays["case"], path=path, arrays=arrays)


def load_run(run_dir) -> list[Case]:
    """All cases of a run directory, in file-name order.

    Raises:
        RunError: if the directory does not exist or holds no case.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory '{run_dir}' not found")
    # A case that blew up keeps its good frames in <case>.partial.npz: not a result.
    files = sorted(p for p in run_dir.glob("*.npz")
                   if not p.name.startswith(".") and not p.name.endswith(".partial.npz"))
    if not files:
        raise RunError(f"run directory '{run_dir}' holds no case (.npz) files")
    return [load_case(p) for p in files]


def load_summary(run_dir) -> dict:
    """``summary.json`` of a run directory, or an empty dict when there is none."""
    path = Path(run_dir) / "summary.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunError(f"cannot read '{path}': {exc}") from None
