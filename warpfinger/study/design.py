"""``warpfinger design``: which finger, with which sensors, over a space of scene keys.

Each design is a whole study: the scene with some keys changed, meshed, settled, run
through its level cases and its random schedule (:func:`warpfinger.run.simulate.simulate`,
one process), then the sensor sweep (:func:`warpfinger.study.sweep.run_sweep`), judged by
how well the held-out schedule is predicted. Designs run as independent tasks on Dask's
``distributed``: an embedded LocalCluster by default, any running cluster by address, or
in this process (``workers=0``). A task returns its files as bytes; only the client writes,
each file atomically, so no shared file system is assumed.

Phases: the space (:func:`parse_vary`, :func:`grid`, :func:`latin_hypercube`), the
per-design task (:func:`run_design`), execution and storage
(:mod:`warpfinger.study.design_cluster`), the report (:mod:`warpfinger.study.design_report`).
"""

from __future__ import annotations

from dataclasses import dataclass
import hashlib
import itertools
import json
import math
import os
from pathlib import Path
import time

import numpy as np

from warpfinger.errors import SceneError, WarpfingerError
from warpfinger.run.cluster import source_hash
from warpfinger.warp_runtime import init_warp

__all__ = ["DesignError", "Axis", "Design", "StudyOptions", "parse_vary", "grid",
           "latin_hypercube", "plan_designs", "source_hash", "run_design", "design_metrics",
           "FAULT_ENV", "EVENT_TOPIC"]

FAULT_ENV = "WARPFINGER_DESIGN_FAULT"
"""Test hook: ``<design id>:<marker file>``; the process that starts that design creates
the marker and exits at once (``os._exit``), unless the marker exists already: a worker
lost mid-design, exactly once."""
HELDOUT = "heldout-schedule"
EVENT_TOPIC = "warpfinger-design"
"""Dask event topic on which a task announces that it started (id, worker, time)."""


class DesignError(WarpfingerError):
    """A design space, option or cluster the study cannot use."""


# --- The design space ----------------------------------------------------------------------

@dataclass(frozen=True)
class Axis:
    """One varied scene key: its listed values, or a numeric range [lo, hi] of ``count``."""

    key: str
    values: tuple = ()
    lo: float | None = None
    hi: float | None = None
    count: int | None = None
    integer: bool = False

    @property
    def is_range(self) -> bool:
        return self.lo is not None

    def grid_values(self) -> tuple:
        """The values of a grid: the list, or ``count`` evenly spaced from lo to hi."""
        if not self.is_range:
            return self.values
        if self.count is None:
            raise DesignError(f"--vary {self.key}={_fmt(self.lo)}:{_fmt(self.hi)}: a grid needs "
                              f"the count, {self.key}=LO:HI:N (or use --samples)")
        return tuple(self._cast(v) for v in np.linspace(self.lo, self.hi, self.count))

    def sample(self, u: float):
        """The value at quantile u in [0, 1) (a Latin hypercube stratum's draw)."""
        if not self.is_range:
            return self.values[min(int(u * len(self.values)), len(self.values) - 1)]
        return self._cast(self.lo + u * (self.hi - self.lo))

    def _cast(self, v):
        return round(v) if self.integer else float(f"{float(v):.10g}")


def _fmt(v) -> str:
    return json.dumps(v) if not isinstance(v, float) else repr(v)


def _toml(value) -> str:
    """A scalar as TOML text (json's spelling is TOML's for numbers, strings and booleans)."""
    return json.dumps(value)


def _lookup(data: dict, dotted: str):
    table = data
    for part in dotted.split("."):
        if not isinstance(table, dict) or part not in table:
            return None, False
        table = table[part]
    return table, True


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _check_key(text: str, key: str, base: dict, sample) -> object:
    """The base value of ``key``; a DesignError if the scene has no such key."""
    from warpfinger.scene import SECTIONS, apply_override, scene_from_dict

    parts = key.split(".")
    if len(parts) < 2 or not all(parts) or parts[0] not in SECTIONS:
        raise DesignError(f"--vary {text}: unknown key '{key}' (a key is section.name, "
                          f"sections: {', '.join(SECTIONS)})")
    value, present = _lookup(base, key)
    if isinstance(value, dict):
        raise DesignError(f"--vary {text}: '{key}' is a table, not a key")
    if present:
        return value
    trial = json.loads(json.dumps(base))
    try:
        apply_override(trial, f"{key}={_toml(sample)}")
        scene_from_dict(trial)
    except SceneError as exc:
        if "unknown key" in str(exc) or "unknown section" in str(exc):
            raise DesignError(f"--vary {text}: unknown key '{key}' ({exc})") from None
    return None


def _parse_item(text: str, item: str):
    import tomllib

    item = item.strip()
    if not item:
        raise DesignError(f"--vary {text}: an empty value in the list")
    try:
        return tomllib.loads(f"v = {item}")["v"]
    except tomllib.TOMLDecodeError:
        return item


def _number(text: str, item: str) -> float:
    try:
        v = float(item)
    except ValueError:
        raise DesignError(f"--vary {text}: '{item}' is not a number") from None
    if not math.isfinite(v):
        raise DesignError(f"--vary {text}: '{item}' is not a finite number")
    return v


def parse_vary(text: str, base: dict) -> Axis:
    """``KEY=V1,V2,...`` (a list), ``KEY=LO:HI:N`` (N values, LO to HI inclusive; with a
    Latin hypercube ``KEY=LO:HI``) or, for a list-valued key, ``KEY=[[...], [...]]`` (one
    array per design) into an :class:`Axis`, checked against the base scene tables
    ``base``: the key must exist, numbers must stay numbers, arrays arrays.

    Raises:
        DesignError: an unknown key, a malformed value, or an empty range.
    """
    key, sep, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    if not sep or not key or not spec:
        raise DesignError(f"--vary {text}: expected KEY=V1,V2,... or KEY=LO:HI:N")
    if spec.startswith("["):
        return _array_axis(text, key, spec, base)
    if ":" in spec:
        parts = [p.strip() for p in spec.split(":")]
        if len(parts) not in (2, 3):
            raise DesignError(f"--vary {text}: a range is LO:HI:N (or LO:HI with --samples)")
        lo, hi = _number(text, parts[0]), _number(text, parts[1])
        count = None
        if len(parts) == 3:
            try:
                count = int(parts[2])
            except ValueError:
                raise DesignError(f"--vary {text}: the count '{parts[2]}' is not a whole "
                                  "number") from None
            if count < 1:
                raise DesignError(f"--vary {text}: empty range (count {count})")
            if count == 1 and lo != hi:
                raise DesignError(f"--vary {text}: one value from {parts[0]} to {parts[1]}: "
                                  "give LO:LO:1, or a count of at least 2")
        if lo > hi:
            raise DesignError(f"--vary {text}: empty range ({parts[0]} > {parts[1]})")
        old = _check_key(text, key, base, lo)
        if old is not None and not _is_number(old):
            raise DesignError(f"--vary {text}: '{key}' is {_fmt(old)} in the scene, not a "
                              "number: a range needs a numeric key")
        integer = isinstance(old, int) and not isinstance(old, bool)
        if integer and not (lo.is_integer() and hi.is_integer()):
            raise DesignError(f"--vary {text}: '{key}' takes whole numbers")
        return Axis(key=key, lo=lo, hi=hi, count=count, integer=integer)
    values = tuple(_parse_item(text, item) for item in spec.split(","))
    old = _check_key(text, key, base, values[0])
    if isinstance(old, list):
        raise DesignError(f"--vary {text}: '{key}' is an array in the scene; give one array "
                          f"per design, {key}=[[...], [...]]")
    if old is not None and _is_number(old):
        bad = [v for v in values if not _is_number(v)]
        if bad:
            raise DesignError(f"--vary {text}: '{key}' is a number in the scene; "
                              f"{_fmt(bad[0])} is not")
    if len({_toml(v) for v in values}) != len(values):
        raise DesignError(f"--vary {text}: a value is listed twice")
    return Axis(key=key, values=values)


def _array_axis(text: str, key: str, spec: str, base: dict) -> Axis:
    """``KEY=[[a, b], [c, d, e]]``: a list-valued key (levels, a gravity vector), one TOML
    array per design."""
    import tomllib

    hint = f"a list-valued key takes one array per design, {key}=[[...], [...]]"
    try:
        values = tomllib.loads(f"v = {spec}")["v"]
    except tomllib.TOMLDecodeError:
        raise DesignError(f"--vary {text}: not a TOML array of arrays ({hint})") from None
    if not values or not all(isinstance(v, list) and v for v in values):
        raise DesignError(f"--vary {text}: {hint}, each array non-empty")
    old = _check_key(text, key, base, values[0])
    if old is not None and not isinstance(old, list):
        raise DesignError(f"--vary {text}: '{key}' is {_fmt(old)} in the scene, not an array")
    if old is not None and all(_is_number(v) for v in old):
        bad = [x for v in values for x in v if not _is_number(x)]
        if bad:
            raise DesignError(f"--vary {text}: '{key}' holds numbers in the scene; "
                              f"{_fmt(bad[0])} is not")
    if len({_toml(v) for v in values}) != len(values):
        raise DesignError(f"--vary {text}: a value is listed twice")
    return Axis(key=key, values=tuple(values))


def grid(axes: list[Axis]) -> list[dict]:
    """Every combination of the axes' values, the last axis varying fastest."""
    return [dict(zip((a.key for a in axes), combo))
            for combo in itertools.product(*(a.grid_values() for a in axes))]


def latin_hypercube(axes: list[Axis], samples: int, seed: int) -> list[dict]:
    """``samples`` designs, each axis cut into ``samples`` equal strata, one draw in each
    stratum and the strata of the axes paired at random (McKay, Beckman and Conover, 1979).
    Lists are sampled by index, so a list of m values is hit about samples / m times each."""
    rng = np.random.default_rng(seed)
    u = np.empty((samples, len(axes)))
    for j in range(len(axes)):
        u[:, j] = (rng.permutation(samples) + rng.random(samples)) / samples
    return [{a.key: a.sample(u[i, j]) for j, a in enumerate(axes)} for i in range(samples)]


# --- Designs --------------------------------------------------------------------------------

@dataclass(frozen=True, kw_only=True)
class StudyOptions:
    """What every design is asked for (besides its own keys).

    Attributes:
        overrides: ``section.key=value`` applied to every design before its own keys.
        quasi_static: Equilibrium at every frame (True), dynamics (False), the scene's (None).
        sensor: Sensor kind of the sweep.
        max_k: Largest sensor count.
        methods: Sweep search methods.
        target_r2: Held-out R^2 a sensor set must reach (worst of the tip targets).
        figures: The sweep's own figures, in each design's folder.
    """

    overrides: tuple[str, ...] = ()
    quasi_static: bool | None = None
    sensor: str = "deflection"
    max_k: int = 4
    methods: tuple[str, ...] = ("exhaustive", "greedy", "qr")
    target_r2: float = 0.99
    figures: bool = True

    def results_key(self) -> dict:
        """The options that change a design's results (for its digest)."""
        return {"quasi_static": self.quasi_static, "sensor": self.sensor, "max_k": self.max_k,
                "methods": list(self.methods), "target_r2": self.target_r2,
                "figures": self.figures}


@dataclass(frozen=True, kw_only=True)
class Design:
    """One point of the space: its id, its keys' values, its resolved scene."""

    id: str
    values: dict
    overrides: tuple[str, ...]
    scene_toml: str
    digest: str


def base_tables(scene: str, overrides) -> tuple[str, Path | None, str, dict]:
    """(name, path, TOML text, tables after ``overrides``) of the base scene, unvalidated:
    a base value that only some designs replace must not stop the study."""
    import tomllib

    from warpfinger.scene import apply_override, find_scene

    name, path, text = find_scene(scene)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene '{scene}' is not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(data, item)
    return name, path, text, data


def plan_designs(text: str, points: list[dict], options: StudyOptions) -> list[Design]:
    """The designs of ``points`` over the scene TOML ``text``, with their digests (of the
    resolved scene, the source hash and the options that change results)."""
    import tomllib

    from warpfinger.scene import apply_override, dump_toml

    designs = []
    for i, values in enumerate(points):
        overrides = tuple(options.overrides) + tuple(f"{k}={_toml(v)}" for k, v in values.items())
        data = tomllib.loads(text)
        for item in overrides:
            apply_override(data, item)
        toml = dump_toml(data)
        digest = hashlib.sha256(json.dumps(
            [toml, source_hash(), options.results_key()]).encode()).hexdigest()[:16]
        designs.append(Design(id=f"d{i:03d}", values=values, overrides=overrides,
                              scene_toml=toml, digest=digest))
    return designs


# --- The task of one design ----------------------------------------------------------------

def _load_threaded_libraries() -> None:
    """Load BLAS and MKL (PARDISO) now: a thread limit holds for the libraries loaded
    when it is set."""
    import scipy.linalg  # noqa: F401

    try:
        import pypardiso  # noqa: F401
    except ImportError:   # SuperLU then; nothing threaded to load
        pass


def _fault_hook(design_id: str) -> None:
    spec = os.environ.get(FAULT_ENV, "")
    target, _, marker = spec.partition(":")
    if target != design_id or not marker:
        return
    try:
        fd = os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
    except FileExistsError:
        return
    os.close(fd)
    os._exit(17)


def _announce(design_id: str) -> None:
    """Tell the client this design started here (Dask event; nothing outside a worker)."""
    try:
        from distributed import get_worker

        worker = get_worker()
    except (ImportError, ValueError):
        return
    worker.log_event(EVENT_TOPIC, {"id": design_id, "worker": worker.address,
                                   "start": time.time()})


def _folder_bytes(root: Path, prefix: str) -> dict[str, bytes]:
    return {f"{prefix}/{p.relative_to(root).as_posix()}": p.read_bytes()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith(".")}


def run_design(task: dict) -> dict:
    """Build, mesh, settle, simulate and sweep one design; return its row and files.

    Runs where Dask puts it (or in the client with ``workers=0``), single-threaded
    (BLAS / PARDISO limited to one thread, so every placement gives the same bits), in a
    scratch folder of its own; the files come back as bytes for the client to write.

    Args:
        task: ``id``, ``digest``, ``scene`` (name, path, TOML text), ``overrides`` and
            ``options`` (:meth:`StudyOptions.results_key`).

    Returns:
        ``id``, ``digest``, ``status`` (``ok``, ``invalid``, ``failed``), ``message``,
        ``metrics``, ``files`` ({relative path: bytes}), ``wall_s``, ``source_hash``.
    """
    import tempfile

    from threadpoolctl import threadpool_limits

    init_warp()
    _announce(task["id"])
    _fault_hook(task["id"])
    start = time.perf_counter()
    _load_threaded_libraries()
    out = {"id": task["id"], "digest": task["digest"], "status": "ok", "message": "",
           "metrics": {}, "files": {}, "source_hash": source_hash()}
    sweep_stale_scratch()
    with threadpool_limits(1), tempfile.TemporaryDirectory(
            prefix=f"{SCRATCH_PREFIX}{os.getpid()}-") as tmp:
        try:
            built = _build(task)
        except WarpfingerError as exc:
            out.update(status="invalid", message=str(exc))
            built = None
        if built is not None:
            try:
                out["metrics"] = _study(task, *built, Path(tmp))
                out["files"] = (_folder_bytes(Path(tmp) / "run", "run")
                                | _folder_bytes(Path(tmp) / "sweep", "sweep"))
            except Exception as exc:   # recorded, and the study goes on
                out.update(status="failed", message=f"{type(exc).__name__}: {exc}")
    out["wall_s"] = time.perf_counter() - start
    return out


SCRATCH_PREFIX = "warpfinger-design-"
"""A design's scratch folder in the system temp directory: PREFIX<pid>-<random>."""


def sweep_stale_scratch(root=None) -> list[Path]:
    """Remove the scratch folders of design workers that are gone (killed mid-design: a
    TemporaryDirectory is not removed by SIGKILL), leaving those of live processes.
    Returns the folders removed. A recycled pid keeps its folder (the safe side)."""
    import shutil
    import tempfile

    removed = []
    for path in Path(root or tempfile.gettempdir()).glob(f"{SCRATCH_PREFIX}*-*"):
        pid = path.name[len(SCRATCH_PREFIX):].split("-", 1)[0]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            shutil.rmtree(path, ignore_errors=True)
            removed.append(path)
        except PermissionError:   # alive, another user's
            pass
    return removed


def _build(task: dict):
    """The scene and mesh of a design; a WarpfingerError makes the design invalid."""
    import tomllib

    from warpfinger.geometry.mesher import build_mesh
    from warpfinger.run.cases import plan_cases
    from warpfinger.scene import apply_override, scene_from_dict

    name, path, text = task["scene"]
    data = tomllib.loads(text)
    for item in task["overrides"]:
        apply_override(data, item)
    scene = scene_from_dict(data, name=name, path=None if path is None else Path(path))
    if scene.pressure is None or scene.pressure.random is None:
        raise DesignError("a design needs [pressure] with a [pressure.random] schedule: the "
                          "held-out score is the random schedule's")
    cases = plan_cases(scene) + plan_cases(scene, schedule="random")
    if len(cases) < 3:
        raise DesignError(f"a design needs at least two level cases (for lopo) besides the "
                          f"schedule; [pressure] levels_kpa has {len(cases) - 1}")
    return scene, build_mesh(scene), cases


def _study(task: dict, scene, mesh, cases, tmp: Path) -> dict:
    from warpfinger.run.runs import load_run
    from warpfinger.run.simulate import simulate
    from warpfinger.study.sweep import data_from_run, run_sweep
    from warpfinger.study.sweep_report import write_report

    opts = task["options"]
    simulate(scene, cases, tmp / "run", device=scene.solver.device, mesh=mesh,
             quasi_static=opts["quasi_static"], stream=None, jobs=1,
             command=f"warpfinger design ({task['id']})")
    loaded = load_run(tmp / "run")
    data = data_from_run(loaded, kind=opts["sensor"])
    result = run_sweep(data, max_k=opts["max_k"], methods=tuple(opts["methods"]),
                       target_r2=opts["target_r2"], stream=None)
    write_report(result, tmp / "sweep", extra={"design": task["id"]}, figures=opts["figures"])
    return design_metrics(scene, mesh, loaded, result, opts["target_r2"])


def design_metrics(scene, mesh, cases, result, target_r2: float) -> dict:
    """A design's numbers for its row: size, motion per level, held-out R^2 per k.

    Per k the set is the sweep's choice (best selection score over the methods, scored
    on the level runs only), and its held-out R^2 the worst of the tip targets on the
    random schedule: choosing the set by its held-out score would fit the test case.
    """
    from warpfinger.study.reproduce import tip_angles
    from warpfinger.study.sweep import METHODS

    motion = {}
    for c in cases:
        if c.kind == "level":
            motion[c.name] = {
                "peak_tip_mm": float(np.linalg.norm(c.tip_displacement, axis=1).max() * 1e3),
                "peak_angle_deg": float(tip_angles(c).max())}
    x = result.data.candidates.x
    per_k = {}
    for k in range(1, max(s.k for s in result.sets) + 1):
        sets = [s for s in result.sets if s.method in METHODS and s.k == k]
        if not sets:
            continue
        best = max(sets, key=lambda s: (s.selection_score, -METHODS.index(s.method)))
        r2 = best.scores[HELDOUT].r2[0] if HELDOUT in best.scores else np.array([np.nan])
        worst = float(np.min(np.nan_to_num(r2, nan=-np.inf)))
        per_k[str(k)] = {"r2_heldout": worst if math.isfinite(worst) else None,
                         "method": best.method,
                         "sites_mm": [float(x[c] * 1e3) for c in best.subset]}
    reached = [int(k) for k, v in per_k.items()
               if v["r2_heldout"] is not None and v["r2_heldout"] >= target_r2]
    return {"node_count": int(mesh.node_count), "tet_count": int(mesh.tet_count),
            "motion": motion, "k": per_k, "max_k": max(int(k) for k in per_k),
            "min_k": min(reached) if reached else None}
