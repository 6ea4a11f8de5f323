"""The Rerun recording of a run: ``runs/<id>/recording.rrd`` (rerun-sdk 0.41).

One file per ``skytow run``, holding every scenario and strategy of the run on one timeline,
``sim_time`` (a duration, s of simulated time). Entity paths, with ``<sc>`` the scenario's
name and ``<st>`` the strategy (``offline`` / ``online``):

==========================================  ==================================================
``/<sc>/<st>/world/platform``               the load as a closed triangle (LineStrips3D)
``/<sc>/<st>/world/cables``                 the six cables, vertex to robot (LineStrips3D)
``/<sc>/<st>/world/robots``                 the three robots (Points3D, labelled 1, 2, 3)
``/<sc>/<st>/world/velocity``               each robot's commanded step ``u_i T`` (Arrows3D)
``/<sc>/<st>/world/reference/...``          ``q^r`` as a grey ghost (static): platform,
                                            cables, robots (without a tracked path; with
                                            one the ghost is at ``q^d(t_h)``, below)
``/<sc>/<st>/world/path/centroid``          with a ``[path]``: the reference centroid ``q^d(t_h)``
                                            over the run, one line strip (static)
``/<sc>/<st>/world/path/robots``            the robots' reference positions ``h_i(q^d(t_h))``,
                                            three line strips (static)
``/<sc>/<st>/world/ghost/platform``         the platform at ``q^d(t_h)``, greyed, per sample
``/<sc>/<st>/world/ghost/robots``           the robots at ``h(q^d(t_h))``, greyed, per sample
``/<sc>/error_norm/<st>``                   ``|e(hT)|`` (Scalars), equal to the trace
``/<sc>/log10_error_norm/<st>``             ``log10 |e(hT)|`` (the viewer has no log axis)
``/<sc>/gain_per_s/<st>``                   the gain of robot 1's command for sample h (1/s)
``/<sc>/latency_ms/<st>/<stream>``          each wireless copy's latency at its send time
``/<sc>/lost/<st>/<stream>``                cumulative losses, one point per lost message
``/<sc>/events/<st>``                       the run's events (TextLog): nodes up, watchdog
                                            stops, warnings, errors
``/<sc>/<st>/world/thrust``                 dynamic plant: each robot's thrust (Arrows3D,
                                            ``THRUST_SCALE_M_PER_N`` m per N; red: saturated)
``/<sc>/tension_n/<st>/cable_<j>``          dynamic plant: each cable's tension (N)
==========================================  ==================================================

With the dynamic plant the robots are drawn where they really are, and each cable is coloured
by its tension (light for slack-near, dark for the most loaded); a slack cable is drawn thin
and red.

Offline and online sit side by side under one scenario, so one plot overlays their ``|e|``
(the paper's Fig. 5). The default blueprint has a tab per scenario: the two 3D views beside
the plots and the event log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from skytow.plant.model import FlyCrane, rotation_matrix
from skytow.plant.system import System
from skytow.transport import strategy as strategies
from skytow.transport.graph import GRAPH

RECORDING_NAME = "recording.rrd"
APPLICATION_ID = "skytow"
TIMELINE = "sim_time"
# log10 of an exact zero would be -inf; the plots floor |e| here (far below 1e-16 round-off).
LOG_FLOOR = 1e-20
GHOST_COLOR = (160, 160, 160, 110)
CABLE_COLOR = (90, 90, 90)
ARROW_COLOR = (40, 160, 40)
PATH_COLOR = (60, 60, 60)
ROBOT_RADIUS_M = 0.06
LEVELS = {"info": "INFO", "warning": "WARN", "error": "ERROR", "debug": "DEBUG"}
SLACK_COLOR = (230, 60, 60)
SATURATED_COLOR = (220, 30, 30)
THRUST_SCALE_M_PER_N = 0.02
# Tension colours run from TAUT_LOW (0 N) to TAUT_HIGH (at TENSION_FULL_SCALE_N and above).
TAUT_LOW, TAUT_HIGH, TENSION_FULL_SCALE_N = np.array([150, 190, 230]), np.array([10, 40, 120]), 10.0
# Streams whose latency and losses the link model makes (the wireless ones).
WIRELESS_STREAMS = frozenset(GRAPH.wireless())


@dataclass
class RecordedScenario:
    """One scenario of a run, ready to record: its name, the model, ``q^r``, and per strategy
    the trace (``system.trace.Trace``) and the nodes' final counters."""

    name: str
    model: FlyCrane | System  # the Fly-Crane's drawn from its geometry, another system by System.drawing
    q_ref: np.ndarray
    traces: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)


def geometry(model: FlyCrane, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Platform vertices and robot positions in W for ``q`` of shape (M, 9): both (M, 3, 3)
    (sample, vertex or robot, xyz)."""
    q = np.atleast_2d(np.asarray(q, dtype=float))
    rotation = rotation_matrix(q[:, 6], q[:, 7], q[:, 8])
    vertices = q[:, None, 3:6] + np.einsum("mij,kj->mki", rotation, model.vertices_b)
    robots = model.positions_batch(q).reshape(-1, 3, 3)
    return vertices, robots


def cable_strips(vertices: np.ndarray, robots: np.ndarray) -> np.ndarray:
    """Robot i hangs from the two ends of edge i (vertices i and i+1): six segments per
    sample, shape (M, 6, 2, 3)."""
    ends = [np.stack([vertices[:, (i + k) % 3], robots[:, i]], axis=1) for i in range(3) for k in (0, 1)]
    return np.stack(ends, axis=1)


def _style(rec, path: str, color, radius: float, *, points: bool = False) -> None:
    import rerun as rr

    if points:
        rec.log(path, rr.Points3D.from_fields(colors=[color], radii=radius, labels=["1", "2", "3"]), static=True)
    else:
        rec.log(path, rr.LineStrips3D.from_fields(colors=[color], radii=radius), static=True)


def _log_system_world(rec, scenario: RecordedScenario, strategy: str, trace) -> None:
    """Another system than the Fly-Crane (``scenario.model`` a :class:`plant.system.System`):
    its drawing (``System.drawing``: the cables as segments, anchors and load points) at every
    sample as columns, and the static ghost of it at q^r."""
    import rerun as rr

    system = scenario.model
    world = f"/{scenario.name}/{strategy}/world"
    rec.log(world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    ghost = system.drawing(scenario.q_ref, system.positions(scenario.q_ref))
    scale = 0.004 * float(np.max(np.abs(ghost["points"])))  # line widths in proportion to the system's size
    rec.log(f"{world}/reference/cables", rr.LineStrips3D(ghost["segments"], colors=[GHOST_COLOR], radii=scale),
            static=True)
    _style(rec, f"{world}/cables", CABLE_COLOR, scale)
    rec.log(f"{world}/points", rr.Points3D.from_fields(colors=[strategies.get(strategy).rgb], radii=3 * scale), static=True)
    lengths = trace.p if trace.p is not None else [system.positions(q) for q in trace.q]
    drawings = [system.drawing(q, p) for q, p in zip(trace.q, lengths)]
    samples = len(drawings)
    times = [rr.TimeColumn(TIMELINE, duration=np.asarray(trace.t_s, dtype=float))]
    segments = len(drawings[0]["segments"])
    rec.send_columns(f"{world}/cables", indexes=times, columns=rr.LineStrips3D.columns(
        strips=list(np.concatenate([d["segments"] for d in drawings]))).partition([segments] * samples))
    points = len(drawings[0]["points"])
    rec.send_columns(f"{world}/points", indexes=times, columns=rr.Points3D.columns(
        positions=np.concatenate([d["points"] for d in drawings])).partition([points] * samples))


def _log_world(rec, scenario: RecordedScenario, strategy: str, trace, *, dynamic: bool = False) -> None:
    """The moving Fly-Crane as columns (one row per sample) and the static ghost of q^r (with a
    tracked path, the ghost moving along q^d(t_h) instead); with
    ``dynamic`` the cables and robots are left to :func:`_log_dynamic`. Another system: its
    drawing (:func:`_log_system_world`)."""
    import rerun as rr

    if not isinstance(scenario.model, FlyCrane):
        _log_system_world(rec, scenario, strategy, trace)
        return

    world = f"/{scenario.name}/{strategy}/world"
    rec.log(world, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    if trace.reference is None:  # a tracked path has its ghost at q^d(t_h) instead (_log_path)
        ghost_vertices, ghost_robots = geometry(scenario.model, scenario.q_ref)
        rec.log(f"{world}/reference/platform", rr.LineStrips3D([np.vstack([ghost_vertices[0], ghost_vertices[0, :1]])],
                                                               colors=[GHOST_COLOR], radii=0.012), static=True)
        rec.log(f"{world}/reference/cables", rr.LineStrips3D(cable_strips(ghost_vertices, ghost_robots)[0],
                                                             colors=[GHOST_COLOR], radii=0.003), static=True)
        rec.log(f"{world}/reference/robots", rr.Points3D(ghost_robots[0], colors=[GHOST_COLOR],
                                                         radii=ROBOT_RADIUS_M), static=True)
    color = strategies.get(strategy).rgb
    _style(rec, f"{world}/platform", color, 0.015)
    _style(rec, f"{world}/cables", CABLE_COLOR, 0.004)
    _style(rec, f"{world}/robots", color, ROBOT_RADIUS_M, points=True)
    rec.log(f"{world}/velocity", rr.Arrows3D.from_fields(colors=[ARROW_COLOR]), static=True)

    vertices, robots = geometry(scenario.model, np.asarray(trace.q))
    samples = len(trace.t_s)
    times = [rr.TimeColumn(TIMELINE, duration=np.asarray(trace.t_s, dtype=float))]
    if trace.reference is not None:
        _log_path(rec, scenario, world, trace, times)
    rec.send_columns(f"{world}/platform", indexes=times, columns=rr.LineStrips3D.columns(
        strips=list(np.concatenate([vertices, vertices[:, :1]], axis=1))).partition([1] * samples))
    if not dynamic:
        rec.send_columns(f"{world}/cables", indexes=times, columns=rr.LineStrips3D.columns(
            strips=list(cable_strips(vertices, robots).reshape(-1, 2, 3))).partition([6] * samples))
        rec.send_columns(f"{world}/robots", indexes=times, columns=rr.Points3D.columns(
            positions=robots.reshape(-1, 3)).partition([3] * samples))
    # The arrow of sample h is the step robot i was told to make until the next sample, u_i T.
    steps = np.full((samples, 3, 3), math.nan)
    steps[: len(trace.u)] = np.asarray(trace.u, dtype=float).reshape(-1, 3, 3) * trace.period_s
    known = np.all(np.isfinite(steps), axis=2)
    rec.send_columns(f"{world}/velocity", indexes=times, columns=rr.Arrows3D.columns(
        origins=robots[known], vectors=steps[known]).partition(known.sum(axis=1).tolist()))


def _log_path(rec, scenario: RecordedScenario, world: str, trace, times) -> None:
    """A tracked path: the reference centroid's and robots' paths ``h(q^d(t_h))`` over the
    samples as static line strips, and a grey ghost of the platform and robots at ``q^d(t_h)``
    moving along them, one row per sample."""
    import rerun as rr

    reference = np.asarray(trace.reference, dtype=float)
    samples = len(reference)
    vertices, robots = geometry(scenario.model, reference)
    rec.log(f"{world}/path/centroid", rr.LineStrips3D([reference[:, 3:6]], colors=[PATH_COLOR], radii=0.004),
            static=True)
    rec.log(f"{world}/path/robots", rr.LineStrips3D([robots[:, i] for i in range(3)], colors=[GHOST_COLOR],
                                                    radii=0.003), static=True)
    _style(rec, f"{world}/ghost/platform", GHOST_COLOR, 0.012)
    rec.log(f"{world}/ghost/robots", rr.Points3D.from_fields(colors=[GHOST_COLOR], radii=ROBOT_RADIUS_M), static=True)
    rec.send_columns(f"{world}/ghost/platform", indexes=times, columns=rr.LineStrips3D.columns(
        strips=list(np.concatenate([vertices, vertices[:, :1]], axis=1))).partition([1] * samples))
    rec.send_columns(f"{world}/ghost/robots", indexes=times, columns=rr.Points3D.columns(
        positions=robots.reshape(-1, 3)).partition([3] * samples))


def _dynamic(scenario: RecordedScenario, strategy: str) -> dict | None:
    return scenario.counters.get(strategy, {}).get("plant", {}).get("behaviour", {}).get("dynamic")


def tension_colors(tensions_n: np.ndarray) -> np.ndarray:
    """RGB (..., 3) of each cable by tension; slack (exactly 0 N) in ``SLACK_COLOR``."""
    share = np.clip(np.asarray(tensions_n, dtype=float) / TENSION_FULL_SCALE_N, 0.0, 1.0)[..., None]
    colors = (TAUT_LOW + share * (TAUT_HIGH - TAUT_LOW)).astype(np.uint8)
    colors[np.asarray(tensions_n) <= 0] = SLACK_COLOR
    return colors


def _log_dynamic(rec, scenario: RecordedScenario, strategy: str, trace, dynamic: dict) -> None:
    """The dynamic plant's cables (coloured by tension, slack thin and red), its real robot
    positions, the thrust arrows and the tension plots."""
    import rerun as rr

    world = f"/{scenario.name}/{strategy}/world"
    samples = min(len(trace.t_s), len(dynamic["tensions_n"]))
    times = [rr.TimeColumn(TIMELINE, duration=np.asarray(trace.t_s[:samples], dtype=float))]
    vertices, _ = geometry(scenario.model, np.asarray(trace.q[:samples]))
    robots = np.asarray(dynamic["robots_m"][:samples], dtype=float).reshape(-1, 3, 3)
    tensions = np.asarray(dynamic["tensions_n"][:samples], dtype=float)
    radii = np.where(tensions > 0, 0.006, 0.002).ravel()
    rec.send_columns(f"{world}/cables", indexes=times, columns=rr.LineStrips3D.columns(
        strips=list(cable_strips(vertices, robots).reshape(-1, 2, 3)), colors=tension_colors(tensions).reshape(-1, 3),
        radii=radii).partition([6] * samples))
    rec.send_columns(f"{world}/robots", indexes=times, columns=rr.Points3D.columns(
        positions=robots.reshape(-1, 3)).partition([3] * samples))
    thrust = np.asarray(dynamic["thrust_n"][:samples], dtype=float).reshape(-1, 3) * THRUST_SCALE_M_PER_N
    saturated = np.asarray(dynamic["saturated"][:samples], dtype=float).ravel() > 0
    colors = np.where(saturated[:, None], SATURATED_COLOR, ARROW_COLOR).astype(np.uint8)
    rec.send_columns(f"{world}/thrust", indexes=times, columns=rr.Arrows3D.columns(
        origins=robots.reshape(-1, 3), vectors=thrust, colors=colors).partition([3] * samples))
    for cable in range(6):
        _series(rec, f"/{scenario.name}/tension_n/{strategy}/cable_{cable + 1}", trace.t_s[:samples],
                tensions[:, cable], name=f"{strategy} cable {cable + 1} (N)", color=strategies.get(strategy).rgb)


def _series(rec, path: str, times_s, values, *, name: str, color, points: bool = False) -> None:
    import rerun as rr

    style = rr.SeriesPoints(names=name, colors=[color], markers="cross", marker_sizes=4.0) if points \
        else rr.SeriesLines(names=name, colors=[color], widths=1.5)
    rec.log(path, style, static=True)
    if len(times_s):
        rec.send_columns(path, indexes=[rr.TimeColumn(TIMELINE, duration=np.asarray(times_s, dtype=float))],
                         columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=float)))


def _log_links(rec, scenario: RecordedScenario, strategy: str, trace) -> None:
    latencies: dict[str, tuple[list, list]] = {}
    for stream, _sender, _seq, t_s, deliver_s in trace.deliveries:
        if stream in WIRELESS_STREAMS:
            times, values = latencies.setdefault(stream, ([], []))
            times.append(t_s)
            values.append((deliver_s - t_s) * 1e3)
    color = strategies.get(strategy).rgb
    for stream, (times, values) in sorted(latencies.items()):
        _series(rec, f"/{scenario.name}/latency_ms/{strategy}/{stream}", times, values,
                name=f"{strategy} {stream}", color=color, points=True)
    for node, counters in sorted(scenario.counters.get(strategy, {}).items()):
        for stream, link in sorted(counters.get("links", {}).items()):
            if stream not in WIRELESS_STREAMS:
                continue
            events = sorted(link.get("lost_events", []), key=lambda event: event[1])
            times = [trace.t_s[0]] + [event[1] for event in events]
            _series(rec, f"/{scenario.name}/lost/{strategy}/{stream}", times, list(range(len(times))),
                    name=f"{strategy} {stream} lost", color=color, points=True)


def _log_events(rec, scenario: RecordedScenario, strategy: str, trace) -> None:
    import rerun as rr

    path = f"/{scenario.name}/events/{strategy}"
    for event in trace.events:
        # Orchestrator events (nodes up, a node that died) carry no sim time: show them at t = 0.
        t_s = event.get("t_s")
        rec.set_time(TIMELINE, duration=trace.t_s[0] if t_s is None else t_s)
        level = LEVELS.get(event.get("level", "info"), "INFO")
        rec.log(path, rr.TextLog(f"[{strategy}] {event.get('node', '?')}: {event.get('text', '')}", level=level))


def _log_series(rec, scenario: RecordedScenario, strategy: str, trace) -> None:
    color = strategies.get(strategy).rgb
    errors = np.asarray(trace.error_norm, dtype=float)
    _series(rec, f"/{scenario.name}/error_norm/{strategy}", trace.t_s, errors, name=f"|e| {strategy}", color=color)
    _series(rec, f"/{scenario.name}/log10_error_norm/{strategy}", trace.t_s, np.log10(np.maximum(errors, LOG_FLOOR)),
            name=f"log10 |e| {strategy}", color=color)
    gains = [(trace.t_s[h], g) for h, g in enumerate(trace.gain_per_s) if g is not None]
    _series(rec, f"/{scenario.name}/gain_per_s/{strategy}", [t for t, _ in gains], [g for _, g in gains],
            name=f"k_h {strategy} (1/s)", color=color)


def blueprint(scenarios: list[RecordedScenario]):
    """A tab per scenario: the 3D views (one per strategy) beside the plots and the log."""
    import rerun.blueprint as rrb

    tabs = []
    for scenario in scenarios:
        name = scenario.name
        views_3d = [rrb.Spatial3DView(origin=f"/{name}/{strategy}/world", name=f"{name}: {strategy}")
                    for strategy in scenario.traces]
        plots = rrb.Vertical(
            rrb.TimeSeriesView(origin=f"/{name}/log10_error_norm", name="log10 |e| (rad, m)"),
            rrb.TimeSeriesView(origin=f"/{name}/gain_per_s", name="gain k_h (1/s)"),
            rrb.TimeSeriesView(origin=f"/{name}/latency_ms", name="link latency (ms)"),
            rrb.TimeSeriesView(origin=f"/{name}/lost", name="lost messages (cumulative)"),
            *([rrb.TimeSeriesView(origin=f"/{name}/tension_n", name="cable tensions (N)")]
              if any(_dynamic(scenario, strategy) for strategy in scenario.traces) else []),
        )
        tabs.append(rrb.Horizontal(
            rrb.Vertical(*views_3d),
            rrb.Vertical(plots, rrb.TextLogView(origin=f"/{name}/events", name="events"), row_shares=[3, 1]),
            column_shares=[1, 1], name=name,
        ))
    return rrb.Blueprint(rrb.Tabs(*tabs), collapse_panels=False)


def _log_scenario(rec, scenario: RecordedScenario) -> None:
    for strategy, trace in scenario.traces.items():
        dynamic = _dynamic(scenario, strategy)
        _log_world(rec, scenario, strategy, trace, dynamic=dynamic is not None)
        _log_series(rec, scenario, strategy, trace)
        _log_links(rec, scenario, strategy, trace)
        _log_events(rec, scenario, strategy, trace)
        if dynamic is not None:
            _log_dynamic(rec, scenario, strategy, trace, dynamic)


class RecordingWriter:
    """A run's ``.rrd`` written scenario by scenario as the run goes: :meth:`add` logs a
    scenario's traces into the file at once (the caller may then drop them: nothing of a
    finished scenario stays in memory), :meth:`close` adds the default blueprint, which
    only needs each scenario's name, strategies and whether its plant was dynamic."""

    def __init__(self, path: Path, *, recording_id: str):
        self.path, self.recording_id = Path(path), recording_id
        self._rec = None
        self._shapes: list[RecordedScenario] = []

    def add(self, scenario: RecordedScenario) -> None:
        if not scenario.traces:
            return
        if self._rec is None:
            import rerun as rr

            self._rec = rr.RecordingStream(APPLICATION_ID, recording_id=self.recording_id)
            self._rec.save(self.path)
        _log_scenario(self._rec, scenario)
        self._rec.flush()
        dynamic = {strategy: {"plant": {"behaviour": {"dynamic": True}}} for strategy in scenario.traces
                   if _dynamic(scenario, strategy) is not None}
        self._shapes.append(RecordedScenario(scenario.name, scenario.model, scenario.q_ref,
                                             traces=dict.fromkeys(scenario.traces), counters=dynamic))

    def close(self) -> Path | None:
        """The blueprint in, the file closed: its path, or None if no scenario was added."""
        if self._rec is None:
            return None
        try:
            self._rec.send_blueprint(blueprint(self._shapes), make_active=False, make_default=True)
        finally:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None
        return self.path


def write_recording(path: Path, scenarios: list[RecordedScenario], *, recording_id: str) -> Path:
    """Write ``scenarios`` into the ``.rrd`` at ``path`` (with the default blueprint)."""
    writer = RecordingWriter(path, recording_id=recording_id)
    try:
        for scenario in scenarios:
            writer.add(scenario)
    finally:
        written = writer.close()
    return written or Path(path)
