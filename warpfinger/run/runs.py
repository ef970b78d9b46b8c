"""The run format (docs/run-format.md): its one writer, its one reader, its reuse rule.

``warpfinger simulate`` writes a run folder of ``<case>.npz`` files and a
``summary.json``; ``sweep``, ``export`` and ``reproduce`` read them back. Everything that
touches those files goes through this module, so that a truncated or foreign file gives
one :class:`RunError` naming it (never a traceback), and so that ``simulate`` and
``reproduce`` agree on which finished cases a folder already holds.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
from pathlib import Path
import zlib
import zipfile

import numpy as np

from warpfinger.errors import WarpfingerError
from warpfinger.run.atomic import atomic_write

FORMAT_VERSION = 2
"""Version of the run format this module writes. Version 2 records ``element_order`` (1 or
2) with ``tets`` of 4 or 10 columns; version 1 files (4-node tets only, no
``element_order``) and version 0 ones (the same arrays, written before the format was
versioned) are read the same way, as element order 1 (:func:`element_order`)."""

TETS_COLUMNS = {1: 4, 2: 10}
"""Nodes per element (columns of ``tets``) of each element order."""

REQUIRED = ("case", "kind", "time_s", "pressure_pa", "tip_m", "settled_tip_m",
            "paper_points_m", "bottom_line_s_m", "bottom_line_m", "settled_bottom_line_m",
            "surface_faces", "surface_points_m", "scene_toml")
SUMMARY = "summary.json"

# What np.load and the zip reader raise on a truncated, empty or damaged file.
_READ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error)

# Scene keys that choose which cases a run makes, not how the finger behaves: a run folder
# may hold the 4 kPa case of one `simulate` and the 10 kPa case of the next.
CASE_CHOICE_KEYS = ("pressure.levels_kpa", "tip_load.levels_n")


class RunError(WarpfingerError):
    """A run directory or case file that is missing, empty, damaged or inconsistent."""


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
    def element_order(self) -> int:
        """1 (4-node tets) or 2 (10-node tets), :func:`element_order`."""
        return element_order(self.arrays, self.path)

    @property
    def tip_displacement(self) -> np.ndarray:
        """Tip displacement from the settled state [m], shape (F, 3)."""
        return self.arrays["tip_m"] - self.arrays["settled_tip_m"]


# --- Writing --------------------------------------------------------------------------------

def write_case(out_dir, arrays: dict, partial: bool = False) -> Path:
    """Write a case's arrays to ``<case>.npz`` (``.partial.npz`` if it failed), atomically,
    with ``format_version``. The file holds results only (no wall times), so the same case
    simulated twice gives the same file.

    Raises:
        WarpfingerError: a float array holds NaN or infinity (nothing is written).
    """
    name = str(arrays["case"]) + (".partial.npz" if partial else ".npz")
    path = Path(out_dir) / name
    for key, value in arrays.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f" and not np.all(
                np.isfinite(value)) and key != "level_pa":
            raise WarpfingerError(f"refusing to write {path}: {key} holds non-finite values")
    arrays = dict(arrays, format_version=np.int64(FORMAT_VERSION))
    arrays["element_order"] = np.int64(element_order(arrays, path))
    with atomic_write(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return path


def write_json(path, data: dict) -> None:
    """Write ``data`` as indented JSON to ``path``, atomically (NumPy scalars as numbers)."""
    with atomic_write(path) as tmp:
        tmp.write_text(_dumps(data, indent=2) + "\n")


def write_summary(run_dir, summary: dict) -> Path:
    """Write a run's ``summary.json`` (with ``format_version``), atomically."""
    path = Path(run_dir) / SUMMARY
    write_json(path, {"format_version": FORMAT_VERSION, **summary})
    return path


def _dumps(data, indent=None) -> str:
    return json.dumps(data, indent=indent, default=_json_default)


def _json_default(value):
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(type(value).__name__)


# --- Reading --------------------------------------------------------------------------------

def _open_case(path: Path, keys=None) -> dict:
    """The arrays ``keys`` (all if None) of a case file; one RunError if it is unreadable."""
    try:
        with np.load(path, allow_pickle=False) as data:
            wanted = data.files if keys is None else [k for k in keys if k in data.files]
            arrays = {k: data[k] for k in wanted}
    except _READ_ERRORS as exc:
        reason = str(exc) or type(exc).__name__
        raise RunError(f"cannot read case file '{path}': {reason} (truncated or not a "
                       "case file? remove it to simulate the case again)") from None
    version = arrays.get("format_version", np.int64(0))
    if version.shape != () or version.dtype.kind not in "iu" or int(version) > FORMAT_VERSION:
        raise RunError(f"'{path}': run format version {version}, not one this warpfinger "
                       f"reads (up to {FORMAT_VERSION}); upgrade warpfinger")
    for key in ("case", "kind", "scene_toml"):
        if key in arrays:
            arrays[key] = str(arrays[key])
    return arrays


def load_case(path) -> Case:
    """Read and check one ``<case>.npz``.

    Raises:
        RunError: the file is missing, truncated, not a case file, or inconsistent.
    """
    path = Path(path)
    arrays = _open_case(path)
    missing = [k for k in REQUIRED if k not in arrays]
    if missing:
        raise RunError(f"'{path}' is not a warpfinger case: missing {', '.join(missing)}")
    frames = arrays["time_s"].shape[0]
    for key in ("pressure_pa", "tip_m", "paper_points_m", "bottom_line_m", "surface_points_m"):
        if arrays[key].shape[0] != frames:
            raise RunError(f"'{path}': {key} has {arrays[key].shape[0]} frames, "
                           f"time_s has {frames}")
    if arrays["bottom_line_m"].shape[1] != arrays["bottom_line_s_m"].shape[0]:
        raise RunError(f"'{path}': bottom_line_m and bottom_line_s_m disagree in length")
    element_order(arrays, path)   # tets and element_order agree
    return Case(name=arrays["case"], path=path, arrays=arrays)


def element_order(arrays: dict, path="case") -> int:
    """The element order of a case's arrays: ``element_order`` where the file has it
    (version 2), else 1 for 4-column ``tets`` (or none: versions 0 and 1 wrote only
    linear tets) and 2 for 10-column ones.

    Raises:
        RunError: ``element_order`` is not 1 or 2, or disagrees with the columns of ``tets``.
    """
    tets = arrays.get("tets")
    columns = None if tets is None else (int(tets.shape[1]) if np.ndim(tets) == 2 else -1)
    if "element_order" in arrays:
        value = np.asarray(arrays["element_order"])
        order = int(value) if value.shape == () and value.dtype.kind in "iu" else -1
        if order not in TETS_COLUMNS:
            raise RunError(f"'{path}': element_order {arrays['element_order']!r}, not 1 or 2")
    else:
        order = {None: 1, 4: 1, 10: 2}.get(columns, -1)
        if order < 0:
            raise RunError(f"'{path}': tets of shape {np.shape(tets)}: not (T, 4) or (T, 10)")
    if columns is not None and columns != TETS_COLUMNS[order]:
        raise RunError(f"'{path}': element_order {order} but tets of shape {np.shape(tets)} "
                       f"(order {order} has {TETS_COLUMNS[order]} nodes per element)")
    return order


def case_files(run_dir, partial: bool = False) -> list[Path]:
    """The case files of a run folder in name order (hidden temporary files never;
    ``<case>.partial.npz``, the good frames of a case that blew up, only if ``partial``)."""
    return sorted(p for p in Path(run_dir).glob("*.npz") if not p.name.startswith(".")
                  and (partial or not p.name.endswith(".partial.npz")))


def load_run(run_dir) -> list[Case]:
    """All cases of a run directory, in file-name order.

    A run directory holds the cases of one scene on one mesh (the rule of
    :func:`finished_cases`), so a case file of another scene is refused here rather than
    fitted or exported beside the others.

    Raises:
        RunError: the directory does not exist or holds no case; a case file or
            ``summary.json`` is damaged; a case file is of another scene or mesh.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"run directory '{run_dir}' not found")
    files = case_files(run_dir)
    if not files:
        raise RunError(f"run directory '{run_dir}' holds no case (.npz) files")
    load_summary(run_dir)   # a damaged summary is named now, not by whoever reads it later
    cases = [load_case(p) for p in files]
    first, scenes = cases[0], {}
    for case in cases:
        scenes[case.path] = _scene_keys(case.path, case["scene_toml"])
        if scenes[case.path] != scenes[first.path]:
            raise RunError(f"{case.path} was simulated from another scene than "
                           f"{first.path.name} "
                           f"({_scene_difference(scenes[case.path], scenes[first.path])}): "
                           "a run directory holds one scene's cases; move it out")
        if case.element_order != first.element_order:
            raise RunError(f"{case.path} was simulated with element order "
                           f"{case.element_order}, {first.path.name} with "
                           f"{first.element_order}: a run directory holds one mesh's "
                           "cases; move it out")
        if not _same_mesh(case.arrays, first.arrays):
            raise RunError(f"{case.path} was simulated on another mesh than "
                           f"{first.path.name}: a run directory holds one mesh's cases; "
                           "move it out")
    return cases


def _same_mesh(a: dict, b: dict) -> bool:
    """Whether two cases' rest meshes agree (True when either file lacks them)."""
    if any(k not in a or k not in b for k in ("rest_points_m", "tets")):
        return True
    return (a["rest_points_m"].shape == b["rest_points_m"].shape
            and a["tets"].shape == b["tets"].shape
            and np.array_equal(a["rest_points_m"], b["rest_points_m"])
            and np.array_equal(a["tets"], b["tets"]))


def load_summary(run_dir) -> dict:
    """``summary.json`` of a run directory, or an empty dict when there is none.

    Raises:
        RunError: the file exists but is not a JSON object (truncated, damaged).
    """
    path = Path(run_dir) / SUMMARY
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise RunError(f"cannot read '{path}': {exc} (truncated? remove it; `warpfinger "
                       "simulate` writes it again)") from None
    if not isinstance(data, dict) or not isinstance(data.get("cases", {}), dict):
        raise RunError(f"'{path}' is not a warpfinger run summary")
    version = data.get("format_version", 0)
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise RunError(f"'{path}': run format version {version!r}, not one this warpfinger "
                       f"reads (up to {FORMAT_VERSION}); upgrade warpfinger")
    return data


# --- Reuse ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Finished:
    """A finished case file a run may reuse instead of simulating the case again."""

    name: str
    path: Path

    def entry(self, old: dict | None = None) -> dict:
        """Its ``summary.json`` entry: the results read back from the file, the run
        statistics (steps, wall time, command) from ``old``, the entry of the summary
        that listed it (if any)."""
        a = _open_case(self.path, ("kind", "time_s", "tip_m", "settled_tip_m", "level_pa",
                                   "seed", "peak_stretch"))
        disp = a["tip_m"] - a["settled_tip_m"]
        # The arithmetic of simulate.case_summary, so that a reused entry is the run's own
        # to the bit.
        entry = {**(old or {}), "kind": a.get("kind", (old or {}).get("kind")),
                 "frames": int(len(a["time_s"])), "complete": True,
                 "final_tip_displacement_mm": (disp[-1] * 1e3).tolist(),
                 "peak_tip_displacement_mm": float(np.linalg.norm(disp, axis=1).max() * 1e3)}
        if "peak_stretch" in a:
            entry["peak_stretch"] = float(a["peak_stretch"].max())
        if "level_pa" in a and math.isfinite(float(a["level_pa"])):
            entry["level"] = float(a["level_pa"])
        if "seed" in a and int(a["seed"]) >= 0:
            entry["seed"] = int(a["seed"])
        return entry


def finished_cases(run_dir, scene_toml: str, mesh, frame_counts: dict | None = None
                   ) -> dict[str, Finished]:
    """The finished cases of ``run_dir`` that a run of this scene and mesh may reuse.

    The rule: a case file is reused when it is complete, was simulated from the same
    resolved scene (``scene_toml``, compared key by key, apart from the
    :data:`CASE_CHOICE_KEYS` that only pick the cases) on the same mesh (the same element
    order, rest node positions and tets) and, for a name in ``frame_counts``, has that
    many frames (a shorter ``--duration-s`` is another case). Every other case file of
    the same scene and mesh (unfinished, or of another length) is simply simulated again;
    one of another element order is of another mesh.

    Raises:
        RunError: a case file of the folder is unreadable, or was made from another scene
            or on another mesh: the folder belongs to another run, and adding to it would
            mix two fingers in one run.
    """
    here = _scene_keys("this run's scene", scene_toml)
    found = {}
    for path in case_files(run_dir, partial=True):
        head = _open_case(path, ("case", "scene_toml", "complete", "time_s", "rest_points_m",
                                 "tets", "element_order"))
        if "scene_toml" not in head or "case" not in head:
            raise RunError(f"'{path}' is not a warpfinger case file: give another --out, or "
                           "remove it")
        order = element_order(head, path)
        if order != mesh.order:
            raise RunError(f"{path} was simulated with element order {order} "
                           f"({TETS_COLUMNS[order]}-node tets), this run uses order "
                           f"{mesh.order} ([mesh] order): give another --out, or remove the "
                           "old run folder")
        there = _scene_keys(path, head["scene_toml"])
        if there != here:
            raise RunError(f"{path} was simulated from another scene "
                           f"({_scene_difference(there, here)}): give another --out, or "
                           "remove the old run folder")
        rest, tets = head.get("rest_points_m"), head.get("tets")
        if (rest is None or tets is None or rest.shape != mesh.points.shape
                or tets.shape != mesh.tets.shape or not np.array_equal(rest, mesh.points)
                or not np.array_equal(tets, mesh.tets)):
            raise RunError(f"{path} was simulated on another mesh: give another --out, "
                           "or remove the old run folder")
        name = head["case"]
        frames = (frame_counts or {}).get(name)
        if (path.name.endswith(".partial.npz") or not bool(head.get("complete", True))
                or (frames is not None and len(head["time_s"]) != frames)):
            continue
        found[name] = Finished(name=name, path=path)
    return found


def expected_frames(duration_s: float, frame_rate_hz: float) -> int:
    """Frames a case of ``duration_s`` records at ``frame_rate_hz``: t = 0, 1/rate, ...
    up to the duration (the count :class:`warpfinger.run.simulate.CaseRunner` records)."""
    return int(math.floor(duration_s * frame_rate_hz + 1e-9)) + 1


def _scene_keys(source, text: str) -> dict:
    """A scene's keys as a flat {section.key: value}, less the case-choosing keys."""
    import tomllib

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RunError(f"'{source}': scene_toml is not TOML ({exc})") from None
    out = {}

    def flatten(table: dict, prefix: str) -> None:
        for k, v in table.items():
            if isinstance(v, dict):
                flatten(v, f"{prefix}{k}.")
            elif f"{prefix}{k}" not in CASE_CHOICE_KEYS:
                out[f"{prefix}{k}"] = v

    flatten(data, "")
    return out


def _scene_difference(there: dict, here: dict) -> str:
    """The first key where two flat scenes differ, as 'section.key = A there, B here'."""
    for key in sorted(set(there) | set(here)):
        if there.get(key) != here.get(key):
            return (f"{key} = {there.get(key, '(absent)')!r} there, "
                    f"{here.get(key, '(absent)')!r} here")
    return "the scene text"
