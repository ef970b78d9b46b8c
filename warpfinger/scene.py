"""Scene files: TOML in, frozen dataclasses in SI units out, every rule checked on load.

Keys carry their unit (``length_mm``, ``pressure_kpa``, ``c10_mpa``); each dataclass
field is the same quantity in SI with the unit dropped from its name. A scene is found
by path or by built-in name (``pneunet``, ``cantilever``), and ``--set
section.key=value`` overrides any key before validation. A scene that breaks a rule
raises :class:`~warpfinger.errors.SceneError` with one message naming the key, the value
and the rule.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from importlib import resources
import math
from pathlib import Path
import tomllib
from typing import Any

from warpfinger.errors import SceneError
from warpfinger.fem.solvers.registry import EQUILIBRIA, SOLVERS

VACUUM_KPA = -101.325
"""The lowest gauge pressure there is: absolute vacuum [kPa]."""


# --- Field descriptions -----------------------------------------------------------------

def _rule(test, text):
    return (test, text)


POSITIVE = _rule(lambda v: v > 0, "must be > 0")
NONNEG = _rule(lambda v: v >= 0, "must be >= 0")
AT_LEAST_ONE = _rule(lambda v: v >= 1, "must be >= 1")
POISSON = _rule(lambda v: 0 <= v < 0.5, "must be in [0, 0.5)")
FRACTION = _rule(lambda v: 0 < v <= 1, "must be in (0, 1]")
ABOVE_VACUUM = _rule(lambda v: v >= VACUUM_KPA,
                     f"must be >= {VACUUM_KPA} kPa (gauge pressure cannot go below vacuum)")


def choice(*options):
    return _rule(lambda v: v in options, "must be one of " + ", ".join(f"'{o}'" for o in options))


def _key(key, kind=float, *, scale=1.0, rule=None, default=..., doc=""):
    """A scene key read into a dataclass field.

    Args:
        key: The TOML key, with its unit (``length_mm``).
        kind: float, int, bool, str, "vec3", "floats" (non-empty list) or "box".
        scale: Factor from the key's unit to SI.
        rule: ``(test, text)`` checked on the SI-free key value (floats are also checked finite).
        default: Value when the key is absent; ``...`` makes the key required.
    """
    meta = {"key": key, "kind": kind, "scale": scale, "rule": rule, "default": default}
    return field(metadata=meta) if default is ... else field(default=None, metadata=meta)


_KIND_NAMES = {float: "a number", int: "an integer", bool: "true or false", str: "a string",
               "vec3": "a list of 3 numbers", "floats": "a non-empty list of numbers",
               "box": "a list of 6 numbers [x0, y0, z0, x1, y1, z1]"}


def _is_number(v):
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _convert(where, kind, value, scale, rule):
    """Check one value against its kind and rule; return it in SI."""
    def bad(text):
        return SceneError(f"{where} = {_show(value)}: {text}")

    if kind is float:
        if not _is_number(value):
            raise bad(f"must be {_KIND_NAMES[float]}")
        if not math.isfinite(value):
            raise bad("must be a finite number")
        if rule and not rule[0](value):
            raise bad(rule[1])
        return _si(value, scale)
    if kind is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise bad(f"must be {_KIND_NAMES[int]}")
        if rule and not rule[0](value):
            raise bad(rule[1])
        return value
    if kind in (bool, str):
        if not isinstance(value, kind):
            raise bad(f"must be {_KIND_NAMES[kind]}")
        if rule and not rule[0](value):
            raise bad(rule[1])
        return value
    # Lists of numbers.
    size = {"vec3": 3, "box": 6}.get(kind)
    if (not isinstance(value, list) or not all(_is_number(v) for v in value)
            or (size and len(value) != size) or not value):
        raise bad(f"must be {_KIND_NAMES[kind]}")
    if not all(math.isfinite(v) for v in value):
        raise bad("must hold finite numbers only")
    if rule and not all(rule[0](v) for v in value):
        raise bad("every entry " + rule[1])
    if kind == "box" and not all(value[i] < value[i + 3] for i in range(3)):
        raise bad("each upper corner coordinate must exceed the lower one")
    return tuple(_si(v, scale) for v in value)


def _si(value, scale):
    # Divide by 1000 rather than multiply by 1e-3, so that 118 mm reads as exactly 0.118 m.
    return float(value) / round(1.0 / scale) if scale < 1.0 else float(value) * scale


def _show(value):
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, dict):
        return "{...}"
    return str(value)


def _read(cls, table, section, known_subtables=()):
    """Build dataclass ``cls`` from the TOML ``table`` of ``[section]``."""
    if not isinstance(table, dict):
        raise SceneError(f"[{section}] must be a table, not {_show(table)}")
    spec = {f.metadata["key"]: f for f in fields(cls) if "key" in f.metadata}
    for key in table:
        if key not in spec and key not in known_subtables:
            allowed = ", ".join(sorted(spec) + sorted(known_subtables))
            raise SceneError(f"[{section}] {key}: unknown key (allowed here: {allowed})")
    values = {}
    for key, f in spec.items():
        m = f.metadata
        if key not in table:
            if m["default"] is ...:
                raise SceneError(f"[{section}] {key}: missing key (required)")
            values[f.name] = m["default"]
            continue
        values[f.name] = _convert(f"[{section}] {key}", m["kind"], table[key], m["scale"],
                                  m["rule"])
    return cls(**values)


def _raw(obj, name):
    """(key, value in the key's unit) of dataclass field ``name``, for messages."""
    f = next(f for f in fields(obj) if f.name == name)
    value = getattr(obj, name)
    return f.metadata["key"], round(value / f.metadata["scale"], 9)


def _mm(value_m: float) -> float:
    """A length [m] back in the scene's millimetres, for messages."""
    return round(value_m * 1000.0, 9)


def _fail(section, key, value, rule):
    raise SceneError(f"[{section}] {key} = {_show(value)}: {rule}")


# --- Sections ---------------------------------------------------------------------------

MM = 1e-3
MPA = 1e6
KPA = 1e3


@dataclass(frozen=True, kw_only=True)
class PneuNetGeometry:
    """The PneuNet finger of docs/geometry.md. All lengths [m]."""

    kind: str = _key("kind", str)
    length: float = _key("length_mm", scale=MM, rule=POSITIVE, doc="L")
    width: float = _key("width_mm", scale=MM, rule=POSITIVE, doc="W")
    chamber_height: float = _key("chamber_height_mm", scale=MM, rule=POSITIVE, doc="B")
    wall: float = _key("wall_mm", scale=MM, rule=POSITIVE, doc="t")
    pathway_height: float = _key("pathway_height_mm", scale=MM, rule=POSITIVE, doc="T")
    chambered_length: float = _key("chambered_length_mm", scale=MM, rule=POSITIVE, doc="b")
    fixed_length: float = _key("fixed_length_mm", scale=MM, rule=POSITIVE, doc="k")
    chamber_length: float = _key("chamber_length_mm", scale=MM, rule=POSITIVE, doc="n")
    gap: float = _key("gap_mm", scale=MM, rule=POSITIVE, doc="d")
    bottom: float = _key("bottom_mm", scale=MM, rule=POSITIVE, doc="h_b")
    pathway_width: float = _key("pathway_width_mm", scale=MM, rule=POSITIVE, doc="w_c")
    fillet: float = _key("fillet_mm", scale=MM, rule=NONNEG, default=0.0,
                         doc="a (not modelled by the grid mesher)")

    @property
    def height(self) -> float:
        """Total height H = h_b + B [m]."""
        return self.bottom + self.chamber_height

    def check(self, s="geometry"):
        from warpfinger.geometry.boxes import chamber_count

        if self.chamber_length > self.chambered_length:
            _fail(s, "chamber_length_mm", _mm(self.chamber_length),
                  f"chambers do not fit: must be <= chambered_length_mm "
                  f"({_mm(self.chambered_length)})")
        if self.fixed_length + self.chambered_length > self.length + 1e-12:
            _fail(s, "chambered_length_mm", _mm(self.chambered_length),
                  f"fixed_length_mm + chambered_length_mm must be <= length_mm "
                  f"({_mm(self.length)})")
        if 2 * self.wall >= min(self.chamber_length, self.width):
            _fail(s, "wall_mm", _mm(self.wall), "walls leave no cavity: 2 * wall_mm must be < "
                  f"chamber_length_mm ({_mm(self.chamber_length)}) and width_mm "
                  f"({_mm(self.width)})")
        if self.pathway_height + self.wall >= self.chamber_height:
            _fail(s, "pathway_height_mm", _mm(self.pathway_height),
                  "walls leave no gap above the pathway: pathway_height_mm + wall_mm must be "
                  f"< chamber_height_mm ({_mm(self.chamber_height)})")
        if self.pathway_width > self.width - 2 * self.wall + 1e-12:
            _fail(s, "pathway_width_mm", _mm(self.pathway_width),
                  "the pathway is wider than the chamber interior: must be <= width_mm - "
                  f"2 * wall_mm ({_mm(self.width - 2 * self.wall)})")
        assert chamber_count(self.chambered_length, self.chamber_length, self.gap) >= 1


@dataclass(frozen=True, kw_only=True)
class BoxGeometry:
    """A plain box beam ``[0, L] x [0, W] x [0, H]``. All lengths [m]."""

    kind: str = _key("kind", str)
    length: float = _key("length_mm", scale=MM, rule=POSITIVE)
    width: float = _key("width_mm", scale=MM, rule=POSITIVE)
    height: float = _key("height_mm", scale=MM, rule=POSITIVE)

    def check(self, s="geometry"):
        pass


@dataclass(frozen=True, kw_only=True)
class ImportGeometry:
    """A user's tetrahedral mesh (``.msh``, ``.vtu``, ``.npz``) in the finger frame."""

    kind: str = _key("kind", str)
    file: Path = _key("file", str)
    """Mesh file; a relative path is taken from the scene file's folder."""
    unit: str = _key("unit", str, rule=choice("m", "mm"))
    """Length unit of the coordinates in the file."""
    pressure_faces: str = _key("pressure_faces", str, rule=choice("inner", "box", "none"))
    """``inner``: every enclosed inner surface is a cavity; ``box``: boundary faces with
    all three nodes in ``pressure_box_mm``; ``none``: no pressure."""
    pressure_box: tuple | None = _key("pressure_box_mm", "box", scale=MM, default=None)

    def check(self, s="geometry"):
        if self.pressure_faces == "box" and self.pressure_box is None:
            raise SceneError(f"[{s}] pressure_box_mm: missing key "
                             "(required when pressure_faces = 'box')")


GEOMETRY_KINDS = {"pneunet": PneuNetGeometry, "box": BoxGeometry, "import": ImportGeometry}


@dataclass(frozen=True, kw_only=True)
class MeshConfig:
    """Mesher settings."""

    max_size: float = _key("max_size_mm", scale=MM, rule=POSITIVE)
    """Largest grid spacing [m]."""
    min_layers: int = _key("min_layers", int, rule=AT_LEAST_ONE, default=2)
    """Least number of elements through any wall."""
    order: int = _key("order", int, rule=choice(1, 2), default=1)
    """Element order: 1 (4-node linear tets) or 2 (10-node quadratic tets, edge midpoints
    added to the linear mesh; docs/method.md, "Quadratic tetrahedra")."""


@dataclass(frozen=True, kw_only=True)
class MaterialConfig:
    """Compressible Yeoh material; neo-Hookean when ``c20 = c30 = 0``."""

    c10: float = _key("c10_mpa", scale=MPA, rule=POSITIVE)
    """Yeoh C10 [Pa]; initial shear modulus mu0 = 2 C10."""
    c20: float = _key("c20_mpa", scale=MPA)
    """Yeoh C20 [Pa]."""
    c30: float = _key("c30_mpa", scale=MPA)
    """Yeoh C30 [Pa]."""
    density: float = _key("density_kg_m3", rule=POSITIVE)
    """Mass density [kg/m^3]."""
    poisson_ratio: float | None = _key("poisson_ratio", rule=POISSON, default=None)
    """Small-strain Poisson ratio nu; sets the bulk modulus K = 2 mu0 (1 + nu) / (3 (1 - 2 nu))."""
    bulk_modulus: float | None = _key("bulk_modulus_mpa", scale=MPA, rule=POSITIVE, default=None)
    """Bulk modulus K [Pa], instead of ``poisson_ratio``."""

    @property
    def mu(self) -> float:
        """Initial shear modulus mu0 = 2 C10 [Pa]."""
        return 2.0 * self.c10

    @property
    def bulk(self) -> float:
        """Bulk modulus K [Pa] of the volumetric term."""
        if self.bulk_modulus is not None:
            return self.bulk_modulus
        nu = self.poisson_ratio
        return 2.0 * self.mu * (1.0 + nu) / (3.0 * (1.0 - 2.0 * nu))

    def check(self, s="material"):
        if (self.poisson_ratio is None) == (self.bulk_modulus is None):
            raise SceneError(f"[{s}] poisson_ratio / bulk_modulus_mpa: give exactly one of them")


@dataclass(frozen=True, kw_only=True)
class ClampConfig:
    """Fixed nodes: ``x <= length``, or inside a box, or on one side of a plane."""

    length: float | None = _key("length_mm", scale=MM, rule=POSITIVE, default=None)
    """Clamp every node with x <= length [m]."""
    box: tuple | None = _key("box_mm", "box", scale=MM, default=None)
    """Clamp every node inside this box [m]."""
    plane_point: tuple | None = _key("plane_point_mm", "vec3", scale=MM, default=None)
    """A point of the clamp plane [m]; nodes with (x - point) . normal <= 0 are clamped."""
    plane_normal: tuple | None = _key("plane_normal", "vec3", default=None)
    """Normal of the clamp plane, pointing away from the clamped side."""

    def check(self, s="clamp"):
        forms = [self.length is not None, self.box is not None,
                 self.plane_point is not None or self.plane_normal is not None]
        if sum(forms) != 1:
            raise SceneError(f"[{s}] give exactly one of length_mm, box_mm, or "
                             "plane_point_mm with plane_normal")
        if forms[2] and (self.plane_point is None or self.plane_normal is None):
            raise SceneError(f"[{s}] plane_point_mm and plane_normal go together")
        if forms[2] and math.hypot(*self.plane_normal) == 0:
            _fail(s, "plane_normal", list(self.plane_normal), "must not be the zero vector")


@dataclass(frozen=True, kw_only=True)
class GravityConfig:
    acceleration: tuple = _key("acceleration_m_s2", "vec3")
    """Gravitational acceleration [m/s^2], finger frame (x toward the tip)."""


@dataclass(frozen=True, kw_only=True)
class RandomScheduleConfig:
    """Seeded random multi-step schedule (the held-out one)."""

    seed: int = _key("seed", int)
    duration: float = _key("duration_s", rule=POSITIVE)
    """Length of the schedule [s]."""
    step_min: float = _key("step_min_s", rule=POSITIVE)
    """Shortest time between steps [s]."""
    step_max: float = _key("step_max_s", rule=POSITIVE)
    """Longest time between steps [s]."""
    level_min: float = _key("level_min_kpa", scale=KPA, rule=ABOVE_VACUUM)
    """Lowest level [Pa]."""
    level_max: float = _key("level_max_kpa", scale=KPA, rule=ABOVE_VACUUM)
    """Highest level [Pa]."""
    ramp: float = _key("ramp_s", rule=POSITIVE)
    """Ramp time to each new level [s]."""

    def check(self, s="pressure.random"):
        if self.step_min > self.step_max:
            _fail(s, "step_min_s", self.step_min, f"must be <= step_max_s ({self.step_max})")
        if self.level_min > self.level_max:
            lo, hi = _raw(self, "level_min"), _raw(self, "level_max")
            _fail(s, lo[0], lo[1], f"must be <= {hi[0]} ({hi[1]})")
        if self.ramp > self.step_min:
            _fail(s, "ramp_s", self.ramp, f"must be <= step_min_s ({self.step_min})")


@dataclass(frozen=True, kw_only=True)
class RandomForceConfig(RandomScheduleConfig):
    """Seeded random multi-step schedule of a force."""

    level_min: float = _key("level_min_n")
    """Lowest level [N]."""
    level_max: float = _key("level_max_n")
    """Highest level [N]."""


@dataclass(frozen=True, kw_only=True)
class PressureConfig:
    """Chamber pressure (gauge) and its schedules; one pressure drives every cavity."""

    levels: tuple = _key("levels_kpa", "floats", scale=KPA, rule=ABOVE_VACUUM)
    """Hold levels of the pressurise / hold / release cases [Pa]."""
    ramp: float = _key("ramp_s", rule=POSITIVE)
    """Pressurise ramp time [s]."""
    hold: float = _key("hold_s", rule=NONNEG)
    """Hold time [s]."""
    release: float = _key("release_s", rule=POSITIVE)
    """Release ramp time [s]."""
    steps: tuple | None = _key("steps_kpa", "floats", scale=KPA, rule=ABOVE_VACUUM, default=None)
    """Levels of the step-sequence schedule [Pa]."""
    step: float | None = _key("step_s", rule=POSITIVE, default=None)
    """Time on each level of the step sequence, its ramp included [s]."""
    step_ramp: float = _key("step_ramp_s", rule=POSITIVE, default=0.1)
    """Ramp time to each level of the step sequence [s]."""
    table_csv: str | None = _key("table_csv", str, default=None)
    """Piecewise-linear schedule: CSV of time_s, pressure_kpa (relative to the scene file)."""
    random: RandomScheduleConfig | None = None

    def check(self, s="pressure"):
        if (self.steps is None) != (self.step is None):
            raise SceneError(f"[{s}] steps_kpa and step_s go together")


@dataclass(frozen=True, kw_only=True)
class TipLoadConfig(PressureConfig):
    """A force on the tip face (x = L), spread over its nodes by area, with the same
    schedules as the pressure."""

    levels: tuple = _key("levels_n", "floats")
    """Hold levels of the load / hold / unload cases [N]."""
    steps: tuple | None = _key("steps_n", "floats", default=None)
    """Levels of the step-sequence schedule [N]."""
    table_csv: str | None = _key("table_csv", str, default=None)
    """Piecewise-linear schedule: CSV of time_s, force_n (relative to the scene file)."""
    direction: tuple = _key("direction", "vec3")
    """Direction of the force (normalised on load), finger frame."""
    random: RandomForceConfig | None = None

    def check(self, s="tip_load"):
        super().check(s)
        norm = math.sqrt(sum(v * v for v in self.direction))
        if norm == 0:
            _fail(s, "direction", list(self.direction), "must not be the zero vector")


@dataclass(frozen=True, kw_only=True)
class SensorsConfig:
    candidate_count: int = _key("candidate_count", int, rule=AT_LEAST_ONE)
    """Number N of candidate sites on the bottom centre line."""
    near_tip: bool = _key("near_tip", bool, default=False)
    """Also offer the sites beyond the paper's point 5."""
    length: float = _key("length_mm", scale=MM, rule=POSITIVE)
    """Length of bend and strain sensors [m]."""


@dataclass(frozen=True, kw_only=True)
class SolverConfig:
    kind: str = _key("kind", str, rule=choice(*SOLVERS))
    """Time-stepping solver, a name of ``warpfinger.fem.solvers.registry.SOLVERS``."""
    device: str = _key("device", str, default="cpu")
    """Warp device: ``cpu`` or ``cuda:N``."""
    volumetric: str = _key("volumetric", str, rule=choice("nodal", "element"), default="nodal")
    """``nodal``: locking-free nodal-averaged volume; ``element``: per-tet volume term."""
    pressure_mass: str = _key("pressure_mass", str, rule=choice("auto", "consistent", "lumped"),
                              default="auto")
    """Quadratic elements (``[mesh] order = 2``): how the corner-node volume ratio is read
    from the element volumes. ``consistent``: the L2 projection with the consistent P1
    mass (the Taylor-Hood P2/P1 element; Newton solvers); ``lumped``: v_a / V_a, local,
    what the explicit solver steps; ``auto``: consistent for the static and implicit
    solvers, lumped for the explicit one. On the cantilever at nu = 0.3 with two elements
    through the height, lumped is 7 % soft and consistent within 0.1 % of the extrapolated
    answer; on the finger (nu = 0.49) they differ by 0.1 % (VALIDATION.md, "Quadratic
    tetrahedra")."""
    deviatoric: str = _key("deviatoric", str, rule=choice("auto", "edge", "element"),
                           default="auto")
    """Strain of the deviatoric (shape-changing) energy: ``edge``, smoothed over edge
    domains (``warpfinger.fem.smoothing``; accurate in bending with few elements through a
    wall, but see ``warpfinger.fem.smoothing`` on large strain), or ``element``, each tet's
    own F. ``auto``: element (XPBD has only that: its constraints are per element)."""
    cfl_safety: float | None = _key("cfl_safety", rule=FRACTION, default=None)
    """Explicit solver: fraction of the estimated stable time step that is used; absent,
    0.75 with ``volumetric = "nodal"`` and 0.5 with ``"element"``, by the measured margins
    of the estimate (``warpfinger.fem.solvers.explicit``, VALIDATION.md)."""
    damping: float = _key("damping_per_s", rule=NONNEG, default=0.0)
    """Mass-proportional damping rate alpha [1/s] (force -alpha m v)."""
    quasi_static: bool = _key("quasi_static", bool, default=False)
    """Relax to equilibrium at each output frame instead of integrating inertia."""
    equilibrium: str = _key("equilibrium", str, rule=choice("auto", *EQUILIBRIA),
                            default="auto")
    """Method of the settle and quasi-static solves: ``newton`` (``SolverStatic``, exact
    tangent, sparse LU), ``relax`` (the solver's damped dynamic relaxation), ``auto``:
    newton for the explicit solver without substrates, else relax (XPBD's equilibrium is
    its own fixed point, and the substrate strip has no tangent)."""
    linear: str = _key("linear", str, rule=choice("auto", "pardiso", "superlu"),
                       default="auto")
    """Sparse direct solver of the Newton systems (``warpfinger.fem.solvers.linear``):
    ``pardiso`` (MKL PARDISO through pypardiso, x86-64), ``superlu`` (SciPy), ``auto``:
    pardiso where pypardiso loads, else superlu."""
    xpbd_iterations: int = _key("xpbd_iterations", int, rule=AT_LEAST_ONE, default=2)
    """XPBD (``kind = "xpbd"``): Gauss-Seidel sweeps over all constraints per substep."""
    xpbd_substeps: int = _key("xpbd_substeps_per_frame", int, rule=NONNEG, default=0)
    """XPBD: substeps per output frame; 0 for the fewest that keep the substep below
    ``xpbd_cfl`` times the shear-wave limit (``SolverXPBD.stable_dt``)."""
    xpbd_cfl: float = _key("xpbd_cfl", rule=FRACTION, default=0.5)
    """XPBD: fraction of the shear-wave limit taken as the substep when
    ``xpbd_substeps_per_frame`` is 0 (an accuracy choice more than a stability one:
    XPBD's static fixed point is off by the substep squared, VALIDATION.md; along a
    19 kPa pressurise / hold / release of the coarse finger the tip is 8.8 % of its peak
    off the explicit run at 0.5 and within 3 % at every frame from 0.25 down,
    BENCHMARKS.md)."""
    integrator: str = _key("integrator", str, rule=choice("bdf2", "backward-euler"),
                           default="bdf2")
    """Implicit solver (``kind = "implicit"``): ``bdf2`` (second order; its first step, and
    the first after the history breaks, is backward Euler) or ``backward-euler`` (first
    order, more numerical damping); ``warpfinger.fem.solvers.implicit``."""
    implicit_dt: float = _key("implicit_dt_ms", scale=MM, rule=POSITIVE, default=2.5e-3)
    """Implicit solver: the time step h [s] it starts with and grows back to; it is halved
    where a Newton solve fails or an element would invert, and a frame's substeps never
    cross the frame's end. Default 2.5 ms: within 1 % of the explicit tip path on the coarse
    finger's 4, 10 and 19 kPa cases, where 5 ms is 3.8 % off at 19 kPa (BENCHMARKS.md, "The
    paper study per solver")."""
    newton_tol: float = _key("newton_tol", rule=POSITIVE, default=1.0e-5)
    """Implicit solver: a step's Newton solve has converged when the largest nodal
    out-of-balance force of the incremental potential, over free components, is below this
    fraction of the reference force (the larger of the largest external nodal load and
    the largest out-of-balance force at the step's predictor) [-], or when a full Newton
    step moves no node by more than this fraction of the time step's motion (the increment
    test, for contact at edges and vertices, where Newton converges slowly). Tip error
    against the explicit solver, 6 mm finger, 4 kPa, 5 ms: 0.09 % of the peak at 1e-6,
    0.15 % at 1e-5 (BENCHMARKS.md)."""
    newton_max_iterations: int = _key("newton_max_iterations", int, rule=AT_LEAST_ONE,
                                      default=25)
    """Implicit solver: Newton iterations of one step before the step is halved."""

    def check(self, s="solver"):
        if self.kind == "explicit" and self.pressure_mass == "consistent":
            _fail(s, "pressure_mass", self.pressure_mass,
                  "is not available with kind = \"explicit\" (its step is local); use "
                  "\"lumped\" or \"auto\"")
        if self.kind == "xpbd" and self.deviatoric == "edge":
            _fail(s, "deviatoric", self.deviatoric,
                  "is not available with kind = \"xpbd\" (its constraints are per element); "
                  "use \"element\" or \"auto\"")


@dataclass(frozen=True, kw_only=True)
class ContactConfig:
    """Self-contact of the boundary surface (``warpfinger.fem.contact.ContactPenalty``).

    A boundary vertex closer than ``thickness`` to a boundary triangle it does not touch at
    rest is pushed away with the contact pressure kappa (thickness - d) [Pa], kappa the area
    stiffness [Pa/m]; frictionless. Absent section: these defaults (contact on).
    """

    enabled: bool = _key("enabled", bool, default=True)
    """Whether boundary surfaces push each other apart."""
    thickness: float = _key("thickness_mm", scale=MM, rule=POSITIVE, default=2.0e-4)
    """Contact thickness delta [m]: the distance at which surfaces start to push."""
    stiffness_factor: float = _key("stiffness_factor", rule=POSITIVE, default=0.25)
    """kappa = stiffness_factor * K / thickness (K the material's bulk modulus) [-]."""
    area_stiffness: float | None = _key("area_stiffness_mpa_per_mm", scale=1e9,
                                        rule=POSITIVE, default=None)
    """kappa [Pa/m] given directly, instead of ``stiffness_factor``."""
    exclusion: float = _key("exclusion_mm", scale=MM, rule=POSITIVE, default=5.0e-4)
    """Vertex-triangle pairs closer than this at rest [m] never interact (the triangles
    around a vertex, and features that touch at rest)."""

    def check(self, s="contact"):
        if self.exclusion <= self.thickness:
            _fail(s, "exclusion_mm", _mm(self.exclusion),
                  f"must exceed thickness_mm ({_mm(self.thickness)}): pairs that start closer "
                  "than the thickness would push at rest")


@dataclass(frozen=True, kw_only=True)
class SubstrateConfig:
    """Bend-sensor films on the bottom face (``warpfinger.fem.substrate.SubstrateStrip``).

    Each film is ``sensors.length_mm`` long, centred on the bottom centre line at a site,
    and acts through its axial stiffness E t w (an inextensible layer). Absent section:
    these defaults (off).
    """

    enabled: bool = _key("enabled", bool, default=False)
    """Whether the films are bonded to the bottom face."""
    thickness: float = _key("thickness_mm", scale=MM, rule=POSITIVE, default=1.5e-4)
    """Film thickness t [m] (polyester, 0.1-0.2 mm)."""
    youngs_modulus: float = _key("youngs_modulus_gpa", scale=1e9, rule=POSITIVE, default=4.0e9)
    """Film Young's modulus E [Pa] (polyester, about 4 GPa)."""
    width: float = _key("width_mm", scale=MM, rule=POSITIVE, default=6.0e-3)
    """Film width w [m] across the finger (assumed: the paper gives none)."""
    centres: tuple | None = _key("centres_mm", "floats", scale=MM, rule=POSITIVE, default=None)
    """Rest x of the films' centres [m]; default the paper's points 2-5."""
    stiffness_scale: float = _key("stiffness_scale", rule=FRACTION, default=0.05)
    """Factor on E t w, for the time step [-]: 1 is the film as given (dt x 0.06 on the
    default mesh); 0.05 keeps it 100 times the silicone under it (dt x 0.27)."""


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    frame_rate: float = _key("frame_rate_hz", rule=POSITIVE)
    """Output frames per simulated second [Hz]."""
    bottom_line_spacing: float = _key("bottom_line_spacing_mm", scale=MM, rule=POSITIVE,
                                      default=1.0)
    """Spacing of the stored bottom centre line samples [m]."""


@dataclass(frozen=True, kw_only=True)
class Scene:
    """A validated scene, all quantities SI."""

    name: str
    path: Path | None
    geometry: PneuNetGeometry | BoxGeometry | ImportGeometry
    mesh: MeshConfig
    material: MaterialConfig
    clamp: ClampConfig
    gravity: GravityConfig
    pressure: PressureConfig | None
    tip_load: TipLoadConfig | None
    sensors: SensorsConfig
    solver: SolverConfig
    output: OutputConfig
    data: dict = field(repr=False, compare=False)
    """The resolved TOML tables (after overrides), for saving with results."""
    contact: ContactConfig | None = None
    """Self-contact; None only for a Scene built by hand (loading always fills it)."""
    substrate: SubstrateConfig | None = None
    """Sensor films; None only for a Scene built by hand (loading always fills it)."""

    def to_toml(self) -> str:
        """The resolved scene as TOML text."""
        return dump_toml(self.data)


SECTIONS = ("geometry", "mesh", "material", "clamp", "gravity", "pressure", "tip_load",
            "sensors", "solver", "contact", "substrate", "output")
OPTIONAL_SECTIONS = ("pressure", "tip_load", "contact", "substrate")


# --- Loading ----------------------------------------------------------------------------

def builtin_scenes() -> list[str]:
    """Names of the scenes shipped with warpfinger."""
    root = resources.files("warpfinger.scenes")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def find_scene(name_or_path: str | Path) -> tuple[str, Path | None, str]:
    """Locate a scene by path or built-in name; return (name, path, text)."""
    path = Path(name_or_path)
    if path.is_file():
        try:
            return path.stem, path.resolve(), path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise SceneError(f"cannot read scene '{path}': {exc}") from None
    stem = path.name[:-5] if path.name.endswith(".toml") else path.name
    if stem in builtin_scenes() and path.parent == Path("."):
        res = resources.files("warpfinger.scenes") / f"{stem}.toml"
        return stem, Path(str(res)), res.read_text(encoding="utf-8")
    raise SceneError(f"scene '{name_or_path}' not found: not a file, and not a built-in scene "
                     f"({', '.join(builtin_scenes())})")


def load_scene(name_or_path: str | Path, overrides: list[str] | tuple = ()) -> Scene:
    """Load, override and validate a scene.

    Args:
        name_or_path: A TOML file, or a built-in scene name.
        overrides: ``section.key=value`` strings; the value is read as TOML, or as a bare
            string when it is not valid TOML.
    """
    name, path, text = find_scene(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene '{name_or_path}' is not valid TOML: {exc}") from None
    for item in overrides:
        apply_override(data, item)
    return scene_from_dict(data, name=name, path=path)


def apply_override(data: dict, item: str) -> None:
    """Set ``section.key=value`` in the scene tables ``data`` (in place)."""
    dotted, sep, raw = item.partition("=")
    parts = dotted.strip().split(".")
    if not sep or len(parts) < 2 or not all(parts):
        raise SceneError(f"--set {item!r}: expected section.key=value")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    table = data
    for part in parts[:-1]:
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise SceneError(f"--set {item!r}: '{part}' is not a table")
    table[parts[-1]] = value


def scene_from_dict(data: dict, *, name: str = "scene", path: Path | None = None) -> Scene:
    """Validate scene tables (as from ``tomllib``) into a :class:`Scene`."""
    for key in data:
        if key not in SECTIONS:
            raise SceneError(f"[{key}]: unknown section (allowed: {', '.join(SECTIONS)})")
    for key in SECTIONS:
        if key not in data and key not in OPTIONAL_SECTIONS:
            raise SceneError(f"[{key}]: missing section (required)")
    geo_table = data["geometry"]
    kind = geo_table.get("kind") if isinstance(geo_table, dict) else None
    if not isinstance(kind, str) or kind not in GEOMETRY_KINDS:
        raise SceneError(f"[geometry] kind = {_show(kind)}: must be one of "
                         + ", ".join(f"'{k}'" for k in GEOMETRY_KINDS))
    geometry = _read(GEOMETRY_KINDS[kind], geo_table, "geometry")
    if kind == "import":
        file = Path(geometry.file)
        if not file.is_absolute() and path is not None:
            file = path.parent / file
        geometry = _replace(geometry, file=file)
    parts = {
        "geometry": geometry,
        "mesh": _read(MeshConfig, data["mesh"], "mesh"),
        "material": _read(MaterialConfig, data["material"], "material"),
        "clamp": _read(ClampConfig, data["clamp"], "clamp"),
        "gravity": _read(GravityConfig, data["gravity"], "gravity"),
        "sensors": _read(SensorsConfig, data["sensors"], "sensors"),
        "solver": _read(SolverConfig, data["solver"], "solver"),
        "output": _read(OutputConfig, data["output"], "output"),
        "contact": _read(ContactConfig, data.get("contact", {}), "contact"),
        "substrate": _read(SubstrateConfig, data.get("substrate", {}), "substrate"),
        "pressure": _read_load(data.get("pressure"), "pressure", PressureConfig,
                               RandomScheduleConfig),
        "tip_load": _read_load(data.get("tip_load"), "tip_load", TipLoadConfig,
                               RandomForceConfig),
    }
    for key, value in parts.items():
        if hasattr(value, "check"):
            value.check()
    _check_across(parts)
    return Scene(name=name, path=path, data=data, **parts)


def _read_load(table, section, cls, random_cls):
    if table is None:
        return None
    load = _read(cls, table, section, known_subtables=("random",))
    if "random" in table:
        random = _read(random_cls, table["random"], f"{section}.random")
        random.check(f"{section}.random")
        load = _replace(load, random=random)
    return load


def _replace(obj, **changes):
    from dataclasses import replace

    return replace(obj, **changes)


def _check_across(p):
    geo, clamp, sensors = p["geometry"], p["clamp"], p["sensors"]
    length = getattr(geo, "length", None)
    if clamp.length is not None:
        if length is None:
            raise SceneError("[clamp] length_mm: an imported mesh needs box_mm or a plane")
        if clamp.length >= length:
            _fail("clamp", "length_mm", _mm(clamp.length),
                  f"the clamp must be shorter than the finger (length_mm {_mm(length)})")
        if sensors.length >= length - clamp.length:
            _fail("sensors", "length_mm", _mm(sensors.length),
                  f"must be shorter than the free length ({_mm(length - clamp.length)} mm)")
    if isinstance(geo, BoxGeometry) and p["pressure"] is not None:
        raise SceneError("[pressure]: a box beam has no cavity to pressurise")
    if p["pressure"] is not None and p["tip_load"] is not None:
        raise SceneError("[pressure] and [tip_load]: a scene is driven by one of them, not both")
    if p["solver"].kind == "xpbd" and p["mesh"].order == 2:
        _fail("mesh", "order", 2, "is not available with [solver] kind = \"xpbd\" (its "
              "constraints are per linear element); use kind = \"explicit\" or \"implicit\"")
    contact = p["contact"]
    if isinstance(geo, PneuNetGeometry) and contact.enabled and contact.exclusion >= geo.gap:
        _fail("contact", "exclusion_mm", _mm(contact.exclusion),
              f"must be below the gap between chambers (gap_mm {_mm(geo.gap)}), or the facing "
              "walls would never touch")


# --- Writing ----------------------------------------------------------------------------

def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Write nested tables of scalars and lists as TOML text."""
    lines, subtables = [], []
    for key, value in data.items():
        if isinstance(value, dict):
            subtables.append((key, value))
        else:
            lines.append(f"{key} = {_toml_value(value)}")
    out = "\n".join(lines)
    for key, value in subtables:
        name = f"{prefix}.{key}" if prefix else key
        body = dump_toml(value, name)
        out += ("\n\n" if out else "") + f"[{name}]" + ("\n" + body if body else "")
    return out + ("\n" if not prefix else "")
