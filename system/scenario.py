"""Scenarios: typed, validated, loaded from TOML, with overrides on top.

A scenario file has up to ten tables; every key has the default shown in the dataclasses
below (and in the README's scenario reference), except the initial condition: ``[initial]``
needs ``q0`` or ``e0``. An unknown table or key is
an error that names it and lists the known ones; a value of the wrong type or out of range
is an error that names the key and says what was expected.

    [scenario]   name, description
    [system]     kind (flycrane | cdpr6 | camera4; cdpr is cdpr6; or any system's import path,
                 "package.module:ClassName"), edge_m, cable_m, load_mass_kg
    [reference]  alpha_deg (3 numbers), load (x, y, z m; phi, theta, psi rad): the Fly-Crane's;
                 or q (the system's n_q numbers, any system)
    [initial]    q0 (n_q numbers: 9 for the Fly-Crane, rad and m)  or  e0 (q0 = q_ref + e0)
                 or  random_radius (e0 drawn uniformly in the ball of that radius) and seed
    [control]    strategy, period_s, periods, mu, radius, samples, seed, hold,
                 watchdog_periods, fallback, fallback_periods, max_age_periods,
                 continuous_gain_per_s, compensation, delay_budget_ms,
                 delay_uncertainty_ms
    [network]    latency_ms, jitter_ms, jitter_dist, loss, loss_model, ge_burst_len,
                 duplicate, seed
    [sensor]     noise_std, sampling_jitter_ms, seed
    [run]        clock
    [path]       waypoints, times_s, interpolation, mode, feedforward, switch_radius,
                 circle_radius_m, circle_hz, circle_alpha_deg, circle_roll_deg, min_sigma,
                 max_speed_m_s, max_accel_m_s2 (agents.reference, docs/paths.md)
    [plant]      model (kinematic | dynamic), and the dynamic plant's robot_mass_kg,
                 thrust_max_n, cable_stiffness_n_per_m, cable_damping_n_s_per_m,
                 damping_ramp_m, inner_loop_rad_s, inner_loop_damping, tracking_cap_m,
                 step_s, tension_warning_n, thrust_min_z_n, speed_max_m_s, tension_observer_rad_s,
                 load_inertia_kg_m2, accel_max_m_s2, jerk_max_m_s3, tension_margin_n,
                 tension_feedforward (static | observer), thrust_saturation (vertical-first | box)
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from skytow.agents.predict import COMPENSATIONS
from skytow.agents.reference import INTERPOLATIONS
from skytow.plant.params import SATURATIONS, TENSION_FEEDFORWARDS, PlantParams
from skytow.plant.system import DEFAULT_KIND
from skytow.transport.codec import MAX_SAMPLE_INDEX
from skytow.transport import strategy as strategy_registry
from skytow.transport.link import JITTER_DISTRIBUTIONS, LOSS_MODELS

# The shipped scenarios (the paper's four), found from here by every command.
SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
# What a command given no scenario runs: the paper's far initial condition.
DEFAULT_SCENARIO = SCENARIO_DIR / "paper-far-online.toml"


def strategies() -> tuple[str, ...]:
    """What ``[control] strategy`` may be: ``continuous`` (the unsampled reference) and every
    registered strategy (:mod:`transport.strategy`)."""
    return ("continuous", *strategy_registry.names())


HOLD_POLICIES = ("period", "last")
CLOCKS = ("sim", "wall")
PLANT_MODELS = ("kinematic", "dynamic")
PATH_MODES = ("track", "waypoints")
# RK4 is stable for h * omega < 2.78 on an oscillator; past this the step is refused.
RK4_STEP_LIMIT = 2.0


class ScenarioError(ValueError):
    """A scenario that cannot be run as written; the message says which key and why."""


@dataclass(frozen=True)
class ScenarioInfo:
    name: str = "unnamed"
    description: str = ""


@dataclass(frozen=True)
class SystemConfig:
    kind: str = DEFAULT_KIND
    edge_m: float = 1.0
    cable_m: float = 1.5
    load_mass_kg: float = 1.0


@dataclass(frozen=True)
class ReferenceConfig:
    alpha_deg: tuple[float, ...] = (75.0, 75.0, 75.0)
    load: tuple[float, ...] = (0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
    q: tuple[float, ...] | None = None


@dataclass(frozen=True)
class InitialConfig:
    q0: tuple[float, ...] | None = None
    e0: tuple[float, ...] | None = None
    # A start nobody chose: e0 uniform in the ball of this radius about q^r (the units of q),
    # drawn from ``seed`` (random_initial_error: redrawn while a cable could not hang).
    random_radius: float | None = None
    seed: int = 0


@dataclass(frozen=True)
class ControlConfig:
    strategy: str = "offline"
    period_s: float = 0.01
    periods: int = 40
    mu: float | None = None
    radius: float = 0.5
    samples: int = 2000
    seed: int = 0
    hold: str = "period"
    watchdog_periods: float = 2.0
    fallback: bool = True
    fallback_periods: float = 3.0
    max_age_periods: float = 5.0
    continuous_gain_per_s: float = 100.0
    # Delay compensation (docs/delay.md): "none" applies commands on arrival (the paper);
    # "predict" applies each at t_h + delay budget, computed on the configuration predicted
    # for that instant. The budget (ms) defaults to the network's bound for the loop
    # (system.build.delay_budget_s); the uncertainty (ms) caps the online k_h T at 0.5
    # from one period on.
    compensation: str = "none"
    delay_budget_ms: float | None = None
    delay_uncertainty_ms: float = 0.0


@dataclass(frozen=True)
class NetworkConfig:
    latency_ms: float = 0.0
    jitter_ms: float = 0.0
    jitter_dist: str = "uniform"
    loss: float = 0.0
    loss_model: str = "bernoulli"
    ge_burst_len: float = 4.0
    duplicate: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class SensorConfig:
    noise_std: float = 0.0
    sampling_jitter_ms: float = 0.0
    seed: int = 0


@dataclass(frozen=True)
class RunConfig:
    clock: str = "sim"


@dataclass(frozen=True)
class RecordConfig:
    """What a run records besides its trace: ``bus`` writes ``runs/<id>/bus.mcap``, every
    message as sent and as delivered (docs/recording.md#the-bus-as-mcap; sim time)."""

    bus: bool = False


@dataclass(frozen=True)
class PlantConfig(PlantParams):
    """The plant: the paper's kinematic one, or the dynamic one of docs/dynamic.md, whose
    parameters (:class:`plant.params.PlantParams`, defaults docs/dynamic.md) the kinematic
    plant ignores."""

    model: str = "kinematic"


@dataclass(frozen=True)
class PathConfig:
    """A reference path (docs/paths.md; :mod:`agents.reference`). No waypoints: no path (the
    scenario regulates to ``[reference]``). ``mode = "track"`` follows ``q^d(t)`` with the
    tracking laws; the limits are ``skytow path check``'s (None: not checked)."""

    waypoints: tuple[tuple[float, ...], ...] | None = None
    times_s: tuple[float, ...] | None = None
    interpolation: str = "spline"
    mode: str = "track"
    feedforward: bool = True
    switch_radius: float = 0.05
    circle_radius_m: float = 0.5
    circle_hz: float = 0.2
    circle_alpha_deg: float = 0.0
    circle_roll_deg: float = 0.0
    min_sigma: float = 0.01
    max_speed_m_s: float | None = None
    max_accel_m_s2: float | None = None


@dataclass(frozen=True)
class Scenario:
    scenario: ScenarioInfo = field(default_factory=ScenarioInfo)
    system: SystemConfig = field(default_factory=SystemConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    initial: InitialConfig = field(default_factory=InitialConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    run: RunConfig = field(default_factory=RunConfig)
    plant: PlantConfig = field(default_factory=PlantConfig)
    path: PathConfig = field(default_factory=PathConfig)
    record: RecordConfig = field(default_factory=RecordConfig)

    # -- derived quantities ------------------------------------------------------------
    @functools.cached_property
    def system_model(self):
        """The run's system (:mod:`plant.system`), from ``[system]``."""
        from skytow.plant.system import make_system

        system = self.system
        return make_system(system.kind, edge_m=system.edge_m, cable_m=system.cable_m,
                           load_mass_kg=system.load_mass_kg)

    @property
    def q_ref(self) -> np.ndarray:
        """``q^r``, shape (n_q,) (the Fly-Crane's (9,), rad and m)."""
        if self.reference.q is not None:
            return np.asarray(self.reference.q, dtype=float)
        q_ref = self.system_model.reference_from(self.reference.alpha_deg, self.reference.load)
        return self.system_model.q_ref_default() if q_ref is None else q_ref

    @property
    def q0(self) -> np.ndarray:
        """The initial configuration, shape (9,): ``[initial] q0``, or ``q^r + e0``."""
        if self.initial.q0 is not None:
            return np.asarray(self.initial.q0, dtype=float)
        if self.initial.e0 is not None:
            return self.q_ref + np.asarray(self.initial.e0, dtype=float)
        if self.initial.random_radius is not None:
            return self.q_ref + random_initial_error(self.system_model, tuple(self.q_ref.tolist()),
                                                     self.initial.random_radius, self.initial.seed)
        if self.has_path:
            return self.trajectory().q(0.0)  # on the path: e(0) = 0
        raise ScenarioError("[initial]: give q0 (9 numbers) or e0 (9 numbers)")

    @property
    def has_path(self) -> bool:
        return self.path.waypoints is not None

    def trajectory(self):
        """The reference ``q^d(t)`` of ``[path]`` (:class:`agents.reference.Reference`), or None."""
        if not self.has_path:
            return None
        from skytow.agents.reference import Reference

        if self.path.times_s is None:  # waypoint mode: the order matters, not the times
            return Reference(self.path.waypoints, list(range(len(self.path.waypoints))), interpolation="spline")
        return Reference.from_config(self.path)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2)


_SECTION_TYPES = {
    "scenario": ScenarioInfo, "system": SystemConfig, "reference": ReferenceConfig,
    "initial": InitialConfig, "control": ControlConfig, "network": NetworkConfig,
    "sensor": SensorConfig, "run": RunConfig, "plant": PlantConfig, "path": PathConfig,
    "record": RecordConfig,
}
_VECTOR_LENGTHS = {("reference", "alpha_deg"): 3, ("reference", "load"): 6,
                   ("initial", "q0"): 9, ("initial", "e0"): 9, ("plant", "load_inertia_kg_m2"): 3}
_CHOICES = {("control", "strategy"): strategies, ("control", "hold"): HOLD_POLICIES,
            ("control", "compensation"): COMPENSATIONS,
            ("run", "clock"): CLOCKS, ("network", "jitter_dist"): JITTER_DISTRIBUTIONS,
            ("network", "loss_model"): LOSS_MODELS, ("plant", "model"): PLANT_MODELS,
            ("path", "interpolation"): INTERPOLATIONS, ("path", "mode"): PATH_MODES,
            ("plant", "tension_feedforward"): TENSION_FEEDFORWARDS, ("plant", "thrust_saturation"): SATURATIONS}
_POSITIVE = {("initial", "random_radius"), ("system", "edge_m"), ("system", "cable_m"), ("system", "load_mass_kg"),
             ("control", "period_s"), ("control", "periods"), ("control", "radius"),
             ("control", "samples"), ("control", "watchdog_periods"),
             ("control", "fallback_periods"), ("control", "max_age_periods"), ("control", "continuous_gain_per_s"),
             ("network", "ge_burst_len"),
             ("plant", "robot_mass_kg"), ("plant", "thrust_max_n"), ("plant", "cable_stiffness_n_per_m"),
             ("plant", "damping_ramp_m"), ("plant", "inner_loop_rad_s"), ("plant", "inner_loop_damping"),
             ("plant", "tracking_cap_m"), ("plant", "step_s"), ("plant", "speed_max_m_s"),
             ("plant", "jerk_max_m_s3"),
             ("path", "switch_radius"), ("path", "circle_hz"), ("path", "max_speed_m_s"),
             ("path", "max_accel_m_s2")}
_NON_NEGATIVE = {("control", "mu"), ("control", "delay_budget_ms"), ("control", "delay_uncertainty_ms"),
                 ("network", "latency_ms"), ("network", "jitter_ms"),
                 ("sensor", "noise_std"), ("sensor", "sampling_jitter_ms"),
                 ("control", "seed"), ("network", "seed"), ("sensor", "seed"), ("initial", "seed"),
                 ("plant", "cable_damping_n_s_per_m"), ("plant", "tension_warning_n"),
                 ("plant", "tension_observer_rad_s"), ("plant", "tension_margin_n"), ("plant", "accel_max_m_s2"),
                 ("path", "circle_radius_m"), ("path", "min_sigma")}
_PROBABILITIES = {("network", "loss"), ("network", "duplicate")}


def _coerce(section: str, key: str, value: Any, default: Any, lengths=None) -> Any:
    where = f"[{section}] {key}"
    if (section, key) == ("path", "waypoints"):
        if not isinstance(value, (list, tuple)) or not value or not all(
                isinstance(row, (list, tuple)) and len(row) == 9 for row in value):
            raise ScenarioError(f"{where}: expected a list of configurations of 9 numbers each "
                                f"(alpha_1..3 rad, x, y, z m, phi, theta, psi rad), got {value!r}")
        return tuple(tuple(_number(f"{where}[{i}]", x) for x in row) for i, row in enumerate(value))
    if (section, key) == ("path", "times_s"):
        if not isinstance(value, (list, tuple)) or not value:
            raise ScenarioError(f"{where}: expected a list of times (s), got {value!r}")
        return tuple(_number(where, x) for x in value)
    lengths = _VECTOR_LENGTHS if lengths is None else lengths
    if (section, key) in lengths:
        length = lengths[(section, key)]
        if value is None and default is None:
            return None
        if not isinstance(value, (list, tuple)) or len(value) != length:
            raise ScenarioError(f"{where}: expected a list of {length} numbers, got {value!r}")
        return tuple(_number(where, item) for item in value)
    if isinstance(default, bool):
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(default, str):
        if not isinstance(value, str):
            raise ScenarioError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(default, int) and key in ("periods", "samples", "seed"):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(f"{where}: expected an integer, got {value!r}")
        return value
    if value is None and default is None:
        return None
    return _number(where, value)


# A random start is redrawn while a cable's static tension would be below this (N; it could not
# hold the load's share there, or only just), or the draw is not a configuration at all.
RANDOM_MIN_TENSION_N = 0.4
RANDOM_DRAWS = 1000


@functools.lru_cache(maxsize=32)
def random_initial_error(system_model, q_ref: tuple, radius: float, seed: int) -> np.ndarray:
    """``e0`` uniform in the ball ``|e0| <= radius`` (numpy's PCG64 from ``seed``: a normal
    direction, the radius as ``radius U^(1/n)``), redrawn while ``q^r + e0`` is not admissible
    (the system's own check, and for a system with cable tensions every static tension at
    least :data:`RANDOM_MIN_TENSION_N`)."""
    rng = np.random.default_rng(seed)
    q_ref = np.asarray(q_ref, dtype=float)
    for _ in range(RANDOM_DRAWS):
        direction = rng.standard_normal(q_ref.size)
        e0 = radius * rng.random() ** (1.0 / q_ref.size) * direction / np.linalg.norm(direction)
        q0 = q_ref + e0
        try:
            if system_model.check(q0) is not None:
                continue
            tensions = getattr(system_model, "cable_tensions", None)
            if tensions is not None and float(np.min(tensions(q0))) < RANDOM_MIN_TENSION_N:
                continue
        except Exception:  # noqa: BLE001 - a draw the model cannot evaluate is not a start
            continue
        e0.flags.writeable = False
        return e0
    raise ScenarioError(f"[initial] random_radius = {radius}: no admissible start in {RANDOM_DRAWS} draws "
                        f"(seed {seed}); use a smaller radius")


def _number(where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(f"{where}: expected a finite number, got {value!r}")
    return float(value)


def _check_ranges(scenario: Scenario) -> None:
    for section, key in _POSITIVE | _NON_NEGATIVE | _PROBABILITIES | set(_CHOICES):
        value = getattr(getattr(scenario, section), key)
        where = f"[{section}] {key}"
        allowed = _CHOICES.get((section, key), ())
        allowed = allowed() if callable(allowed) else allowed
        if (section, key) in _CHOICES and value not in allowed:
            choices = ", ".join(allowed)
            raise ScenarioError(f"{where}: expected one of {choices}, got {value!r}")
        if value is None or isinstance(value, str):
            continue
        if (section, key) in _POSITIVE and not value > 0:
            raise ScenarioError(f"{where}: expected a positive number, got {value!r}")
        if (section, key) in _NON_NEGATIVE and not value >= 0:
            raise ScenarioError(f"{where}: expected a number >= 0, got {value!r}")
        if (section, key) in _PROBABILITIES and not 0 <= value <= 1:
            raise ScenarioError(f"{where}: expected a probability in [0, 1], got {value!r}")
    if scenario.control.periods > MAX_SAMPLE_INDEX:
        raise ScenarioError(f"[control] periods: expected at most {MAX_SAMPLE_INDEX} (the largest sample index "
                            f"the wire carries), got {scenario.control.periods}")
    given = [key for key in ("q0", "e0", "random_radius") if getattr(scenario.initial, key) is not None]
    if given == ["q0", "e0"]:
        raise ScenarioError("[initial]: give q0 or e0, not both")
    if len(given) > 1:
        raise ScenarioError(f"[initial]: give one of q0, e0 or random_radius, not {' and '.join(given)}")
    if scenario.system.cable_m <= scenario.system.edge_m / 2:  # before the system is built of them
        raise ScenarioError(
            f"[system] cable_m = {scenario.system.cable_m} cannot reach both ends of a "
            f"{scenario.system.edge_m} m edge: use cable_m > edge_m / 2"
        )
    _check_system(scenario)
    _check_plant(scenario)
    _check_path(scenario)
    reason = scenario.system_model.check(scenario.q0)  # after the path: a path's start is its q0
    if reason is not None:
        raise ScenarioError(f"[initial]: {reason}")


def _vector_lengths(data: dict, source: str) -> dict:
    """The vector lengths of the scenario's system: ``q0``, ``e0`` and ``[reference] q`` have
    its ``n_q`` numbers."""
    from skytow.plant.system import canonical_kind, system_class

    table = data.get("system", {})
    kind = table.get("kind", DEFAULT_KIND) if isinstance(table, dict) else DEFAULT_KIND
    try:
        kind = canonical_kind(kind)
        n_q = len(system_class(kind).coordinates)  # an import path's module is imported here
    except ValueError as error:
        raise ScenarioError(f"{source}: {error}") from None
    if isinstance(table, dict) and "kind" in table:
        table["kind"] = kind
    return _VECTOR_LENGTHS | {("initial", "q0"): n_q, ("initial", "e0"): n_q, ("reference", "q"): n_q}


def _check_system(scenario: Scenario) -> None:
    """What the scenario asks of its system that the system does not have (its capabilities,
    :class:`plant.system.System`): reference angles, a path, the dynamic plant, prediction
    (the start's own check, :meth:`plant.system.System.check`, comes after the path's)."""
    system = scenario.system_model
    kind = system.kind  # make_system names a system by its import path where it gives itself no kind
    defaults = ReferenceConfig()
    if (scenario.reference.alpha_deg, scenario.reference.load) != (defaults.alpha_deg, defaults.load) \
            and system.reference_from(defaults.alpha_deg, defaults.load) is None:
        raise ScenarioError(f"[reference] alpha_deg and load are the Fly-Crane's; a {kind} takes "
                            f"q = [{', '.join(system.q_names)}]")
    if scenario.path.waypoints is not None and not system.paths:
        raise ScenarioError(f"[path]: paths are the Fly-Crane's so far; a {kind} scenario regulates to [reference] q")
    if scenario.plant.model != "kinematic" and not system.dynamic_plant:
        raise ScenarioError(f"[plant] model = {scenario.plant.model!r}: the dynamic plant is the Fly-Crane's; "
                            f"a {kind} runs the kinematic plant")
    if scenario.control.compensation != "none" and not system.square:
        raise ScenarioError(f"[control] compensation = {scenario.control.compensation!r}: prediction needs a "
                            f"square system's inverse kinematics; the {kind} takes compensation = \"none\"")


def _check_path(scenario: Scenario) -> None:
    """A ``[path]`` table needs waypoints and their times that make a reference."""
    path = scenario.path
    if path.waypoints is None:
        if path.times_s is not None:
            raise ScenarioError("[path] times_s without waypoints: give waypoints = [[9 numbers], ...]")
        return
    if path.times_s is None and path.mode == "track":
        raise ScenarioError("[path] waypoints need times_s (s, one per waypoint; the first waypoint is the start) "
                            "to be tracked (mode = \"track\"); mode = \"waypoints\" needs none")
    if path.times_s is not None and path.times_s[0] != 0.0:
        raise ScenarioError(f"[path] times_s: the first waypoint is the start, at 0 s; got {path.times_s[0]}")
    if path.mode == "waypoints" and scenario.control.compensation != "none":
        raise ScenarioError("[path] mode = \"waypoints\" with [control] compensation = "
                            f"{scenario.control.compensation!r} is not supported: use compensation = \"none\"")
    try:
        scenario.trajectory()
    except ValueError as error:
        raise ScenarioError(f"[path] {error}") from None


def _check_plant(scenario: Scenario) -> None:
    """What the dynamic plant needs beyond signs: a step that RK4 can take and a robot that
    can lift its share of the load."""
    plant, system = scenario.plant, scenario.system
    if plant.load_inertia_kg_m2 is not None and not all(x > 0 for x in plant.load_inertia_kg_m2):
        raise ScenarioError(f"[plant] load_inertia_kg_m2: expected three positive numbers (kg m^2), "
                            f"got {list(plant.load_inertia_kg_m2)}")
    if plant.model == "kinematic":
        return  # the kinematic plant has no step, thrust or cables to check
    if plant.step_s > scenario.control.period_s:
        raise ScenarioError(f"[plant] step_s = {plant.step_s} s is longer than the period "
                            f"[control] period_s = {scenario.control.period_s} s: use a step of at most the period")
    # The stiffest modes: a robot on its two cables, the platform on six; the inner loop's 2 zeta w_n.
    cable_rad_s = math.sqrt(plant.cable_stiffness_n_per_m * (2 / plant.robot_mass_kg + 6 / system.load_mass_kg))
    loop_rad_s = max(2 * plant.inner_loop_damping * plant.inner_loop_rad_s, plant.tension_observer_rad_s)
    if plant.step_s * max(cable_rad_s, loop_rad_s) > RK4_STEP_LIMIT:
        largest = RK4_STEP_LIMIT / max(cable_rad_s, loop_rad_s)
        raise ScenarioError(f"[plant] step_s = {plant.step_s} s is too long for RK4 with cable_stiffness_n_per_m = "
                            f"{plant.cable_stiffness_n_per_m:g} and inner_loop_rad_s = {plant.inner_loop_rad_s:g} "
                            f"(stiffest mode {max(cable_rad_s, loop_rad_s):.0f} rad/s): use step_s <= {largest:.2g}")
    hover_n = 9.81 * (plant.robot_mass_kg + system.load_mass_kg / 3)
    if plant.thrust_max_n <= hover_n:
        raise ScenarioError(f"[plant] thrust_max_n = {plant.thrust_max_n} N cannot hover a {plant.robot_mass_kg} kg "
                            f"robot with a third of a {system.load_mass_kg} kg load ({hover_n:.2f} N): raise it")


def from_dict(data: dict[str, Any], *, source: str = "scenario") -> Scenario:
    """Build and validate a :class:`Scenario` from nested tables (as TOML gives them)."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: expected tables of keys, got {type(data).__name__}")
    unknown = sorted(set(data) - set(_SECTION_TYPES))
    if unknown:
        raise ScenarioError(
            f"{source}: unknown table [{unknown[0]}]; known tables are "
            + ", ".join(f"[{name}]" for name in _SECTION_TYPES)
        )
    lengths = _vector_lengths(data, source)
    sections = {}
    for section, section_type in _SECTION_TYPES.items():
        table = data.get(section, {})
        if not isinstance(table, dict):
            raise ScenarioError(f"{source}: [{section}] must be a table, got {table!r}")
        known = {f.name: f.default for f in fields(section_type)}
        bad = sorted(set(table) - set(known))
        if bad:
            raise ScenarioError(
                f"{source}: unknown key {bad[0]!r} in [{section}]; known keys are "
                + ", ".join(known)
            )
        try:
            values = {key: _coerce(section, key, table[key], known[key], lengths) for key in table}
        except ScenarioError as error:
            raise ScenarioError(f"{source}: {error}") from None
        sections[section] = section_type(**values)
    scenario = Scenario(**sections)
    try:
        _check_ranges(scenario)
        scenario.q0  # an initial condition is required
    except ScenarioError as error:
        raise ScenarioError(f"{source}: {error}") from None
    return scenario


def shipped() -> list[str]:
    """The names of the shipped scenarios (installed with the package, in :data:`SCENARIO_DIR`)."""
    return sorted(path.stem for path in SCENARIO_DIR.glob("*.toml")) if SCENARIO_DIR.is_dir() else []


def resolve(path: str | Path) -> Path:
    """The scenario file ``path`` names: a file there, or a shipped scenario named from any
    folder by its name (``paper-far-online``, or ``paper-far-online.toml``). Raises
    :class:`ScenarioError` listing the shipped ones, with their absolute folder, otherwise."""
    path = Path(path)
    if path.is_file():
        return path
    if len(path.parts) == 1:
        candidate = SCENARIO_DIR / (path.name if path.suffix == ".toml" else f"{path.name}.toml")
        if candidate.is_file():
            return candidate
    names = shipped()
    listed = (f"the shipped ones, in {SCENARIO_DIR}, are {', '.join(names)}: name one from any folder "
              f"(skytow run {DEFAULT_SCENARIO.stem if DEFAULT_SCENARIO.stem in names else names[0]}) or give a "
              "file's path" if names else
              f"no shipped scenario is installed in {SCENARIO_DIR}: give a file's path")
    raise ScenarioError(f"scenario file {str(path)!r} not found (from {Path.cwd()}); {listed}")


def load(path: str | Path) -> Scenario:
    """Load a scenario from a TOML file (or a resolved ``scenario.json`` from a run), or a
    shipped one by its name (:func:`resolve`)."""
    path = resolve(path)
    text = path.read_text()
    try:
        data = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as error:
        raise ScenarioError(f"{path}: not valid {'JSON' if path.suffix == '.json' else 'TOML'}: {error}") from None
    if path.suffix == ".json":
        data = _drop_nones(data)
    return from_dict(data, source=str(path))


def _drop_nones(data: dict) -> dict:
    return {section: {k: v for k, v in table.items() if v is not None} for section, table in data.items()}


def from_json(text: str, *, source: str = "scenario.json") -> Scenario:
    """A scenario from its resolved JSON (:meth:`Scenario.to_json`), read as :func:`load` reads a
    ``.json`` file: what crosses to another process (a Dask worker) as text."""
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise ScenarioError(f"{source}: not valid JSON: {error}") from None
    return from_dict(_drop_nones(data), source=source)


def with_overrides(scenario: Scenario, overrides: dict[str, dict[str, Any]]) -> Scenario:
    """A new scenario with ``{section: {key: value}}`` replaced and everything re-validated."""
    data = _drop_nones(scenario.to_dict())
    for section, table in overrides.items():
        data.setdefault(section, {}).update(table)
        if section == "initial":
            # q0, e0 and random_radius are alternatives: an override of one replaces the others.
            for key in ("q0", "e0", "random_radius"):
                if key not in table:
                    data["initial"].pop(key, None)
    return from_dict(data, source="overrides")


def load_with_overrides(path: str | Path | None, overrides: dict) -> Scenario:
    """``load(path)`` (default :data:`DEFAULT_SCENARIO`) with ``overrides`` applied: a mapping
    of table -> key -> value in which None means "the scenario's own" (a command-line option
    not given)."""
    base = load(path if path else DEFAULT_SCENARIO)
    clean = {section: {k: v for k, v in table.items() if v is not None} for section, table in overrides.items()}
    return with_overrides(base, {s: t for s, t in clean.items() if t})
