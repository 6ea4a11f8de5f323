"""From a scenario to the objects that run it: the model, the offline gain, each node's
behaviour and runner, and the wiring (who publishes on which stream, which links are wireless).

The in-process simulation and the node processes both build their nodes here, so the two
runners drive identical objects.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
from dataclasses import dataclass
from typing import Callable

from skytow.agents import design_cache
from skytow.agents.gain import offline_gain_per_s, rho, tau_o_bar, tau_s_bar
from skytow.agents.laws import (ForwardLinePlannerLaw, OfflineAgentLaw, OnlinePlannerLaw, TrackingAgentLaw, TrackingPlannerLaw, WaypointAgentLaw,
                         WaypointPlannerLaw)
from skytow.agents.node import AgentBehaviour
from skytow.agents.planner import PlannerBehaviour
from skytow.system.scenario import Scenario, ScenarioError
from skytow.plant.model import FlyCrane
from skytow.plant.system import Kinematics
from skytow.plant.node import PlantBehaviour
from skytow.sensor.node import SensorBehaviour, sample_time_s
from skytow.transport import strategy as strategies
from skytow.transport.behaviour import Behaviour
from skytow.transport.graph import GRAPH, StreamGraph, agent_name, graph_for
from skytow.transport.link import LinkModel, LinkSpec
from skytow.transport.runner import NodeRunner

def graph_of(scenario: Scenario | None) -> StreamGraph:
    """The stream graph of the scenario's system (one agent per agent of it; the paper's three
    without a scenario)."""
    return GRAPH if scenario is None else graph_for(scenario.system_model.agents)


def node_names(strategy: str, scenario: Scenario | None = None) -> tuple[str, ...]:
    """The processes a sampled run needs (the stream graph's): the planner only for ``online``;
    one agent per agent of the scenario's system (the paper's three without one)."""
    try:
        return graph_of(scenario).node_names(strategy)
    except ValueError as error:
        raise ScenarioError(str(error)) from None


def system_for(scenario: Scenario):
    """The scenario's system (:mod:`plant.system`)."""
    return scenario.system_model


def model_for(scenario: Scenario):
    """The kinematics the laws and the plant use: the system's ``model`` (:mod:`plant.system`;
    the Fly-Crane's is its :class:`plant.model.FlyCrane` of ``[system]``, another system's
    usually the system object itself)."""
    return scenario.system_model.model


@dataclass(frozen=True)
class GainDesign:
    """The offline gain of Sec. IV-A and where ``mu`` came from (``"scenario"`` or ``"estimate"``)."""

    mu: float
    source: str
    samples: int | None
    seed: int | None
    radius: float | None
    tau_s_bar: float
    tau_o_bar: float
    rho: float
    gain_per_s: float
    estimate_s: float
    # On the dynamic plant: the gain (22) asked for before the cap, and the cap k_dyn
    # (plant.dynamic_stability: both strategies' gains are never applied above it); None on
    # the kinematic plant, whose runs are the paper's.
    requested_gain_per_s: float | None = None
    dynamic_cap_per_s: float | None = None
    dynamic: dict | None = None

    def to_dict(self) -> dict:
        """The fields; the dynamic plant's three only on the dynamic plant (a kinematic run's
        summary is as it was)."""
        data = dict(self.__dict__)
        if self.dynamic_cap_per_s is None:
            for key in ("requested_gain_per_s", "dynamic_cap_per_s", "dynamic"):
                data.pop(key)
        return data

    @property
    def capped(self) -> bool:
        return self.dynamic_cap_per_s is not None and self.requested_gain_per_s > self.dynamic_cap_per_s

    def cap_text(self) -> str | None:
        """The status line's note: ``gain capped by the dynamic plant: kT 0.55 -> 0.023``."""
        if self.dynamic_cap_per_s is None:
            return None
        period_s = self.dynamic["period_s"]
        if self.capped:
            return (f"gain capped by the dynamic plant: kT {self.requested_gain_per_s * period_s:.3g} -> "
                    f"{self.gain_per_s * period_s:.3g} (k_dyn = {self.dynamic_cap_per_s:.4g} 1/s: half the "
                    f"largest stable kT on the way from q0 to q^r)" + self._bound_text())
        return (f"gain within the dynamic plant's cap: kT {self.gain_per_s * period_s:.3g} <= "
                f"{self.dynamic_cap_per_s * period_s:.3g}" + self._bound_text())

    def _bound_text(self) -> str:
        bound = self.dynamic.get("time_optimal_s")
        return "" if bound is None else f"; time-optimal bound under the acceleration limit {bound:.2f} s"


@functools.lru_cache(maxsize=16)
def _estimate(kind, edge_m, cable_m, load_mass_kg, q_ref, radius, samples, seed):
    from skytow.plant.system import make_system

    model = make_system(kind, edge_m=edge_m, cable_m=cable_m, load_mass_kg=load_mass_kg).mu_kernel
    return design_cache.estimate_mu(model, list(q_ref), radius=radius, samples=samples, seed=seed)  # on disk: agents/design_cache.py


@functools.lru_cache(maxsize=16)
def _estimate_system(kind, edge_m, cable_m, load_mass_kg, q_ref, radius, samples, seed):
    from skytow.plant.system import make_system

    system = make_system(kind, edge_m=edge_m, cable_m=cable_m, load_mass_kg=load_mass_kg)
    return design_cache.estimate_mu_system(system, list(q_ref), radius=radius, samples=samples, seed=seed)  # on disk


def design_gain(scenario: Scenario, *, progress: Callable[[int, int], None] | None = None) -> GainDesign:
    """``k* = tau_o_bar(mu) / T`` with ``mu`` from ``[control] mu`` or estimated by (19)."""
    control = scenario.control
    if control.mu is not None:
        mu, source, samples, seed, radius, elapsed = control.mu, "scenario", None, None, None, 0.0
    else:
        system = scenario.system
        key = (system.edge_m, system.cable_m, system.load_mass_kg, tuple(scenario.q_ref.tolist()),
               control.radius, control.samples, control.seed)
        if progress is not None and _estimate.cache_info().currsize == 0:
            progress(0, control.samples)
        estimate = (_estimate if scenario.system_model.mu_kernel is not None else _estimate_system)(system.kind, *key)
        mu, source, elapsed = estimate.mu_hat, "estimate", estimate.elapsed_s
        samples, seed, radius = control.samples, control.seed, control.radius
        if progress is not None:
            progress(control.samples, control.samples)
    gain = offline_gain_per_s(mu, control.period_s)
    requested, cap, summary = None, None, None
    analysis = dynamic_gain(scenario, "offline")
    if analysis is not None:
        requested, cap = gain, analysis.kt_dyn / control.period_s
        gain = min(gain, cap)
        at_ref = analysis.at_ref
        summary = {"period_s": control.period_s, "delay_s": at_ref.delay_s, "kt_dyn": analysis.kt_dyn, "segment_s": analysis.s,
                   "segment_kt_max": analysis.kt_max, "segment_kt_cap": analysis.kt_cap,
                   "kt_max_at_ref": at_ref.kt_max, "kt_best_at_ref": at_ref.kt_best, "rate_best_at_ref": at_ref.rate_best,
                   "shortest_period_kt1_s": at_ref.shortest_period_kt1_s, "margin": at_ref.margin,
                   "key": analysis.key, "cached": analysis.cached,
                   "time_optimal_s": time_optimal_bound_s(scenario)}
    return GainDesign(
        mu=mu, source=source, samples=samples, seed=seed, radius=radius,
        tau_s_bar=tau_s_bar(mu), tau_o_bar=tau_o_bar(mu), rho=rho(mu),
        gain_per_s=gain, estimate_s=elapsed, requested_gain_per_s=requested, dynamic_cap_per_s=cap,
        dynamic=summary,
    )


def dynamic_params(scenario: Scenario):
    """The dynamic plant's :class:`plant.params.DynamicParams` of ``[plant]`` (light: no kernel)."""
    from skytow.plant.params import DynamicParams, PlantParams

    plant = scenario.plant
    return DynamicParams(**{f.name: getattr(plant, f.name) for f in dataclasses.fields(PlantParams)})


def time_optimal_bound_s(scenario: Scenario) -> float | None:
    """The shortest time any strategy could take from q0 to q^r under the setpoint
    acceleration limit: each robot from rest to rest over its straight distance, bang-bang at
    ``[plant] accel_max_m_s2`` (``2 sqrt(D_i / a)``), the slowest robot's (None without a limit)."""
    accel = scenario.plant.accel_max_m_s2
    if not accel:
        return None
    model = model_for(scenario)
    start = model.positions_and_jacobian_single(scenario.q0)[0].reshape(3, 3)
    goal = model.positions_and_jacobian_single(scenario.q_ref)[0].reshape(3, 3)
    return float(2.0 * math.sqrt(float(np.max(np.linalg.norm(start - goal, axis=1))) / accel))


def online_cap(scenario: Scenario) -> dict | None:
    """The online planner's cap along q0 -> q^r (kT; plant.dynamic_stability), None on the kinematic plant."""
    schedule = dynamic_gain(scenario, "online")
    return None if schedule is None else {"s": schedule.s, "kt_cap": schedule.kt_online, "key": schedule.key}


def command_delay_s(scenario: Scenario, strategy: str) -> float:
    """When a command applies after its sample, as the dynamic plant's analysis models it:
    with prediction the delay budget, without the latency of the loop's wireless hops (mean;
    capped below a period, the one-period map's reach)."""
    if scenario.control.compensation == "predict":
        delay = delay_budget_s(scenario, strategy)
    else:
        delay = loop_hops(strategy) * scenario.network.latency_ms * 1e-3
    return min(delay, 0.9 * scenario.control.period_s)


def dynamic_gain(scenario: Scenario, strategy: str = "offline", *, periods: bool = False):
    """The dynamic plant's own stability analysis for ``strategy``'s loop delay
    (:mod:`plant.dynamic_stability`, cached per plant), or None on the kinematic plant."""
    if scenario.plant.model == "kinematic":
        return None
    system = scenario.system
    return _dynamic_gain((system.edge_m, system.cable_m, system.load_mass_kg), tuple(scenario.q_ref.tolist()),
                         tuple(scenario.q0.tolist()), dynamic_params(scenario), scenario.control.period_s,
                         command_delay_s(scenario, strategy), periods)


@functools.lru_cache(maxsize=8)
def _dynamic_gain(system, q_ref, q0, params, period_s, delay_s, periods):
    from skytow.plant.dynamic_stability import dynamic_gain as analyse

    edge_m, cable_m, load_mass_kg = system
    model = FlyCrane(edge_m=edge_m, cable_m=cable_m, load_mass_kg=load_mass_kg)
    return analyse(model, q_ref, q0, params, period_s, delay_s, periods=periods)


def hold_s(scenario: Scenario) -> float:
    """How long a command lives: one period, or (``hold = "last"``) until the watchdog."""
    control = scenario.control
    periods = 1.0 if control.hold == "period" else control.watchdog_periods
    return periods * control.period_s


def loop_hops(strategy: str) -> int:
    """Wireless hops between a sample and its command (the strategy's, :mod:`transport.strategy`):
    the measurement, then (online) the plan."""
    return strategies.get(strategy).loop_hops


# A per-hop delay bound for the unbounded jitters: the quantile 0.99865 (normal: 3 standard
# deviations; exponential: ln(1/0.00135) = 6.6 means). Copies beyond it are late and dropped.
_JITTER_BOUND = {"uniform": 1.0, "normal": 3.0, "exponential": 6.6}
# Wall time, per wireless hop: what the processes add to the link's latency, the operating
# system's scheduling first (docs/delay.md, "Under load, measured"). With two busy processes on
# the 2-core machine (and other work beside them) a hop's wake-ups took up to 30 ms beyond its
# latency: the plant's truth after t_h and the sensor's step after it (measurement hop), the
# sender's wake-up to put a held copy on the bus, the receiver's to take it. The old allowance,
# two periods for the whole loop (20 ms at T = 10 ms), left most plans late under that load.
# It is milliseconds, not periods: the scheduling does not scale with the period.
WALL_ALLOWANCE_MS_PER_HOP = 30.0


def delay_budget_s(scenario: Scenario, strategy: str) -> float:
    """The loop's delay budget ``d`` (s): ``[control] delay_budget_ms`` if given, else the
    network's bound for the loop: ``hops x (latency + jitter bound)`` (1 hop offline, 2
    online; the jitter bound is ``jitter_ms`` for uniform jitter, 3 standard deviations for
    normal, 6.6 means for exponential), plus in wall time :data:`WALL_ALLOWANCE_MS_PER_HOP`
    per hop for the processing and the operating system's scheduling."""
    control, network = scenario.control, scenario.network
    if control.delay_budget_ms is not None:
        return control.delay_budget_ms * 1e-3
    hop_ms = network.latency_ms + _JITTER_BOUND[network.jitter_dist] * network.jitter_ms
    if scenario.run.clock == "wall":
        hop_ms += WALL_ALLOWANCE_MS_PER_HOP
    return loop_hops(strategy) * hop_ms * 1e-3


# In wall time an agent decides a fill-in this many periods before the instant its command
# applies at (at most half the budget): its command still has to reach the plant, which stops
# at the instants due (the next within a period) whatever the load. Decided at the instant, the
# command came after the plant had moved on and was dropped as late (issue 28).
FILL_IN_ALLOWANCE_PERIODS = 0.5


def fill_in_allowance_s(scenario: Scenario, strategy: str) -> float:
    """How long before its instant an agent decides a fill-in (s): 0 in sim time (the onboard
    link takes no time there, so the digits are those of a fill-in decided at its instant); in
    wall time :data:`FILL_IN_ALLOWANCE_PERIODS` periods, at most half the delay budget."""
    if scenario.run.clock != "wall":
        return 0.0
    return min(FILL_IN_ALLOWANCE_PERIODS * scenario.control.period_s, 0.5 * delay_budget_s(scenario, strategy))


def delay_uncertainty_s(scenario: Scenario) -> float:
    """How far the real loop delay may be from the budget (s): ``[control]
    delay_uncertainty_ms``. Wall time adds nothing since the robots apply every command at its
    instant (issue 28): the loop delay the plant measures during a run is the budget exactly
    (its spread, ``loop_delay_spread_ms`` in the summary's ``wall`` block, 0 on the loaded
    machine), so the planner's cap rule (k_h T at 0.5 from an uncertainty of a period) has
    nothing to act on; before, with commands released when an agent woke, it added a period."""
    return scenario.control.delay_uncertainty_ms * 1e-3


def sample_schedule(scenario: Scenario) -> Callable[[int], float]:
    return functools.partial(
        sample_time_s, period_s=scenario.control.period_s,
        jitter_s=scenario.sensor.sampling_jitter_ms * 1e-3, seed=scenario.sensor.seed,
    )


def end_time_s(scenario: Scenario) -> float:
    return sample_schedule(scenario)(scenario.control.periods)


def physics_for(scenario: Scenario, model: FlyCrane | None = None):
    """The plant's physics (:mod:`plant.physics`): None for the kinematic plant (the node's
    default), the dynamic plant of ``[plant]`` otherwise (imported only then: its kernel
    loads a compiler)."""
    plant = scenario.plant
    if plant.model == "kinematic":
        return None
    from skytow.plant.dynamic_plant import DynamicPhysics

    return DynamicPhysics(model or model_for(scenario), scenario.q0, dynamic_params(scenario),
                          period_s=scenario.control.period_s)


def tracks(scenario: Scenario) -> bool:
    """Whether the scenario follows a reference ``q^d(t)`` (``[path] mode = "track"``)."""
    return scenario.has_path and scenario.path.mode == "track"


def agent_law(scenario: Scenario, model: Kinematics, gain_per_s: float, robot: int):
    """Robot ``robot``'s law: the regulation law (11) to ``[reference]``, or with a path to
    track the tracking law of docs/paths.md (secant feedforward plus sampled feedback)."""
    if tracks(scenario):
        return TrackingAgentLaw(model, scenario.trajectory(), gain_per_s, robot, scenario.control.period_s,
                                feedforward=scenario.path.feedforward)
    if scenario.has_path:  # waypoint mode
        return WaypointAgentLaw(model, scenario.path.waypoints, gain_per_s, robot, scenario.path.switch_radius)
    return OfflineAgentLaw(model, scenario.q_ref, gain_per_s, robot)


def planner_law(scenario: Scenario, model: Kinematics):
    """The online planner's law: (23), or with a path the centralized comparator of 3.4."""
    if tracks(scenario):
        return TrackingPlannerLaw(model, scenario.trajectory(), scenario.control.period_s,
                                  feedforward=scenario.path.feedforward)
    if scenario.has_path:  # waypoint mode
        return WaypointPlannerLaw(model, scenario.path.waypoints, scenario.control.period_s, scenario.path.switch_radius)
    if not system_for(scenario).square:  # the non-square camera: tau_o on the plant's forward map
        return ForwardLinePlannerLaw(model, scenario.q_ref, scenario.control.period_s)
    return OnlinePlannerLaw(model, scenario.q_ref, scenario.control.period_s)


def command_accel_m_s2(scenario: Scenario) -> float | None:
    """The acceleration the laws shape their commands to on the dynamic plant (a fraction of
    ``[plant] accel_max_m_s2``; agents.dynamic_command), None without shaping."""
    from skytow.agents.dynamic_command import COMMAND_ACCEL_FRACTION

    plant = scenario.plant
    if plant.model == "kinematic" or not plant.accel_max_m_s2:
        return None
    return COMMAND_ACCEL_FRACTION * plant.accel_max_m_s2


def dynamic_law(scenario: Scenario, law, *, planner: bool = False, strategy: str = "online"):
    """``law`` as it runs on the scenario's plant: unchanged on the kinematic plant; on the
    dynamic one its commands shaped and (the planner's) its gain capped at ``k_dyn`` (for
    ``strategy``'s loop delay)."""
    if scenario.plant.model == "kinematic":
        return law
    from skytow.agents.dynamic_command import DynamicPlannerLaw, ShapedAgentLaw

    accel = command_accel_m_s2(scenario)
    if planner:
        return DynamicPlannerLaw(law, dynamic_gain(scenario, strategy), accel if accel is not None else math.inf,
                                 predictor=response_predictor(scenario))
    return law if accel is None else ShapedAgentLaw(law, accel)


def response_predictor(scenario: Scenario):
    """The online planner's prediction of the dynamic response (agents.dynamic_response) for a
    regulation run without delay compensation on the dynamic plant; None otherwise (a path,
    or ``compensation = "predict"``: the kinematic predictor of docs/delay.md then moves the
    instant the plan is for, which the dynamic one does not model)."""
    if (scenario.plant.model == "kinematic" or scenario.has_path or scenario.control.compensation != "none"
            or not system_for(scenario).square):
        return None
    from skytow.agents.dynamic_response import ResponsePredictor

    return ResponsePredictor(response_design(scenario), scenario.q_ref)


def response_design(scenario: Scenario):
    """:func:`agents.dynamic_response.design` for the scenario's plant, q^r, T and the online
    loop's delay (cached per process and on disk, as the gain analysis)."""
    system = scenario.system
    return _response_design((system.edge_m, system.cable_m, system.load_mass_kg), tuple(scenario.q_ref.tolist()),
                            dynamic_params(scenario), scenario.control.period_s, command_delay_s(scenario, "online"),
                            scenario.sensor.noise_std)


@functools.lru_cache(maxsize=8)
def _response_design(system, q_ref, params, period_s, delay_s, noise_std):
    from skytow.agents.dynamic_response import cached_design

    edge_m, cable_m, load_mass_kg = system
    model = FlyCrane(edge_m=edge_m, cable_m=cable_m, load_mass_kg=load_mass_kg)
    return cached_design(model, q_ref, params, period_s, delay_s, noise_std=noise_std)


def waypoints_of(scenario: Scenario):
    """In waypoint mode ``(waypoints, switch_radius)``, what its tracking figures are measured
    against (``results.report.waypoint_summary``); otherwise None."""
    if scenario.has_path and scenario.path.mode == "waypoints":
        return [list(w) for w in scenario.path.waypoints], scenario.path.switch_radius
    return None


def trace_target(scenario: Scenario):
    """What a trace measures the error against: ``(q_ref, reference)``: ``q^r``, or with a
    tracked path the reference ``q^d(t)``, or in waypoint mode the last waypoint."""
    if tracks(scenario):
        return scenario.q_ref, scenario.trajectory()
    if scenario.has_path:
        return scenario.trajectory().waypoints[-1], None
    return scenario.q_ref, None


def behaviour(name: str, scenario: Scenario, strategy: str, gain_per_s: float) -> Behaviour:
    """The behaviour of node ``name`` (``plant``, ``sensor``, ``agent-<i>``, ``planner``) in a
    run of ``strategy``, whose law factories (:mod:`transport.strategy`; None: this module's
    :func:`agent_law` and :func:`planner_law`) make the agents' and the planner's laws."""
    model, control = model_for(scenario), scenario.control
    spec = strategies.get(strategy) if strategy in strategies.names() else None  # continuous: no node law
    if name == "plant":
        return PlantBehaviour(model, scenario.q0, periods=control.periods, sample_time_s=sample_schedule(scenario),
                              physics=physics_for(scenario, model), scheduled=control.compensation == "predict",
                              system=system_for(scenario))
    if name == "sensor":
        return SensorBehaviour(noise_std=scenario.sensor.noise_std, seed=scenario.sensor.seed,
                               sample_time_s=sample_schedule(scenario))
    if name == "planner":
        make = (spec.planner_law if spec is not None else None) or planner_law
        law = dynamic_law(scenario, make(scenario, model), planner=True, strategy=strategy)
        return PlannerBehaviour(law, hold_s=hold_s(scenario), compensation=control.compensation,
                                delay_budget_s=delay_budget_s(scenario, strategy),
                                delay_uncertainty_s=delay_uncertainty_s(scenario),
                                sample_time_s=sample_schedule(scenario), agents=scenario.system_model.agents)
    if name in {agent_name(i) for i in system_for(scenario).agents}:
        make = (spec.agent_law if spec is not None else None) or agent_law
        law = dynamic_law(scenario, make(scenario, model, gain_per_s, int(name[6:])))
        fallback = control.fallback_periods * control.period_s if control.fallback else None
        return AgentBehaviour(
            law, mode=strategy, hold_s=hold_s(scenario),
            watchdog_s=control.watchdog_periods * control.period_s, fallback_after_s=fallback,
            max_age_s=control.max_age_periods * control.period_s,
            compensation=control.compensation, delay_budget_s=delay_budget_s(scenario, strategy),
            sample_time_s=sample_schedule(scenario), system=system_for(scenario),
            fill_in_allowance_s=fill_in_allowance_s(scenario, strategy),
        )
    agents = ", ".join(agent_name(i) for i in system_for(scenario).agents)
    raise ScenarioError(f"node: expected plant, sensor, {agents} or planner, got {name!r}")


def wireless_link(scenario: Scenario) -> LinkSpec:
    network = scenario.network
    return LinkSpec(
        latency_s=network.latency_ms * 1e-3, jitter_s=network.jitter_ms * 1e-3,
        jitter_dist=network.jitter_dist, loss=network.loss, loss_model=network.loss_model,
        ge_burst_len=network.ge_burst_len, duplicate=network.duplicate,
    )


def runner(name: str, scenario: Scenario, strategy: str, gain_per_s: float) -> NodeRunner:
    """A :class:`NodeRunner` for node ``name`` with its links and allowed senders."""
    node = behaviour(name, scenario, strategy, gain_per_s)
    spec = wireless_link(scenario)
    graph = graph_of(scenario)
    links = {stream: LinkModel(spec, scenario.network.seed, stream) for stream in graph.wireless()}
    senders = {stream: (graph.publisher(stream),) for stream in node.subscriptions}
    return NodeRunner(node, links=links, senders=senders, late_after_s=scenario.control.period_s,
                      layout=system_for(scenario).wire_layout())
