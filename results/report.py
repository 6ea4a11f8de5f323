"""The summary of a run (``summary.json``) and the comparison table ``skytow run`` prints."""

from __future__ import annotations

from typing import Iterable

import numpy as np

from skytow.system.trace import CONVERGED_ERROR

# A strategy's outcome (``status`` in summary.json and the table):
#   ok        it ended no farther from q^r than it started (within DIVERGENCE_SLACK);
#   diverged  it ended farther from q^r than it started, |e| grew past DIVERGENCE_BOUND at
#             some sample, or the plant stopped the robots because the load left the
#             Fly-Crane's workspace (its inverse kinematics failed).
# With a path |e| is |q - q^d|; in waypoint mode the error to the active waypoint
# (:func:`waypoint_summary`).
STATUS_OK = "ok"
STATUS_DIVERGED = "diverged"
# |e| that far above |e(0)| at the end is "farther than it started" (the convergence threshold,
# so a run started at q^r that stays at rounding level is ok).
DIVERGENCE_SLACK = CONVERGED_ERROR
# |e| (rad and m, mixed) past which a run has diverged whatever it does after: twice the
# paper's outer ball r2 = 0.5 (MODEL.md).
DIVERGENCE_BOUND = 1.0


def strategy_status(errors, events, bound: float = DIVERGENCE_BOUND) -> tuple[str, str | None]:
    """``(status, why)`` of one strategy's run (see :data:`STATUS_DIVERGED`); ``why`` is None if ok.
    ``bound``: the system's (``plant.system.System.divergence_bound``; the Fly-Crane's by default)."""
    errors = [float(e) for e in errors]
    left = next((e for e in events if e.get("node") == "plant" and e.get("level") == "error"), None)
    if left is not None:
        return STATUS_DIVERGED, f"the load left the workspace: {left['text']}"
    if not errors:
        return STATUS_OK, None
    peak = max(errors)
    if peak > bound:
        return STATUS_DIVERGED, f"|e| reached {peak:.3g} > {bound:g}"
    if errors[-1] > errors[0] + DIVERGENCE_SLACK:
        return STATUS_DIVERGED, f"it ended farther from q^r than it started (|e| {errors[0]:.3g} -> {errors[-1]:.3g})"
    return STATUS_OK, None


def _percentiles_ms(values: Iterable[float]) -> dict | None:
    values = np.asarray(list(values), dtype=float)
    if values.size == 0:
        return None
    return {"p50": float(np.percentile(values, 50) * 1e3), "p99": float(np.percentile(values, 99) * 1e3),
            "max": float(values.max() * 1e3), "count": int(values.size)}


def _link(counters: dict, node: str, prefix: str) -> dict:
    totals = {"sent": 0, "lost": 0, "late": 0, "duplicated": 0}
    for stream, link in counters.get(node, {}).get("links", {}).items():
        if stream.startswith(prefix):
            for key in totals:
                totals[key] += link[key]
    return totals


def missed_periods(loop_delays: list, *, period_s: float, periods: int, delay_budget_s: float = 0.0) -> int:
    """Periods ``h < N`` in which the loop did not close: some robot had no command for
    sample ``h`` applied within one period of its instant (``t_h``, or with delay
    compensation ``t_h`` plus the delay budget, when it is meant to apply)."""
    closed = None
    for robot in loop_delays:
        on_time = {int(h) for h, delay in robot if delay < delay_budget_s + period_s and 0 <= h < periods}
        closed = on_time if closed is None else closed & on_time
    return periods - len(closed or ())


def slack_summary(model, q: list, p: list, t_s: list) -> dict:
    """Where the robots' coordinates ``p`` (per sample) are inconsistent with ``h(q)``: per cable,
    the slack ``p_i - h_i(q)`` of the system's plant (``model.slack_m``; the four-cable camera's
    exact plant leaves a cable slack off the manifold ``p = h(q)``). ``slack_events`` are
    ``[cable (1-based), start_s, end_s]``, one per interval of samples with that cable slack
    (``end_s`` the first sample taut again, or the last sample); ``slack_max_m`` per cable and
    ``inconsistency_max_m`` (the largest slack of any cable at any sample), m."""
    slack = np.array([model.slack_m(x, y) for x, y in zip(q, p)])
    events = []
    for cable in range(slack.shape[1]):
        start = None
        for h, value in enumerate(slack[:, cable]):
            if value > 0 and start is None:
                start = h
            elif value == 0 and start is not None:
                events.append([cable + 1, t_s[start], t_s[h]])
                start = None
        if start is not None:
            events.append([cable + 1, t_s[start], t_s[-1]])
    return {"slack_events": sorted(events, key=lambda e: (e[1], e[0])),
            "slack_max_m": slack.max(axis=0).tolist(), "inconsistency_max_m": float(slack.max()),
            "inconsistency_final_m": float(slack[-1].max())}


def plant_summary(plant_stats: dict, q: list, model=None, *, p: list | None = None, t_s: list | None = None) -> dict:
    """The plant's block of a strategy's summary: ``model``, ``tensions_n`` (one list of six
    tensions in N per sample, MODEL.md's cable order) and ``slack_events`` (cable, start_s,
    end_s), and for the dynamic plant everything it measured (``dynamic``). The kinematic
    plant's tensions are the static ones of the taut model at each sampled ``q`` (a negative
    one: that configuration cannot hang), its cables never slack."""
    dynamic = plant_stats.get("dynamic")
    if dynamic is not None:
        brief = {key: dynamic[key] for key in (
            "min_tension_n", "longest_slack_s", "thrust_max_n", "speed_saturated_intervals", "thrust_saturated_fraction", "tracking_lag_rms_m",
            "tracking_lag_max_m", "velocity_lag_rms_m_s", "kinematic_distance_max", "circle_residual_max_m",
            "sigma_min_min", "feasible", "infeasible")}
        return {"model": "dynamic", "tensions_n": dynamic["tensions_n"], "slack_events": dynamic["slack_events"],
                **brief, "dynamic": dynamic}
    slack = None
    if p is not None and model is not None and hasattr(model, "slack_m"):  # a system's plant (plant.system)
        slack = slack_summary(model, q, p, t_s)
        tensions = [model.cable_tensions(row, lengths).tolist() for row, lengths in zip(q, p)]
    else:
        tensions = [] if model is None else [model.cable_tensions(row).tolist() for row in q]
    smallest = min((min(row) for row in tensions), default=None)
    negative = smallest is not None and smallest < 0
    return {"model": "kinematic", "tensions_n": tensions, "slack_events": [],
            "min_tension_n": smallest, "feasible": not negative,
            "infeasible": [f"negative tension in the taut model ({smallest:.3g} N)"] if negative else []} | (slack or {})


def loop_delay_spread_ms(delays) -> float | None:
    """The spread (max - min, ms) of the loop delays ``[[h, delay_s], ...]`` per robot the
    plant measured, None if none was applied."""
    values = [delay for robot in delays for _, delay in robot]
    return (max(values) - min(values)) * 1e3 if values else None


def compensation_summary(counters: dict, *, mode: str, delay_budget_s: float) -> dict:
    """Delay compensation's figures: the budget, and what missed it. ``late`` counts inputs
    dropped for arriving after their instant (at each agent, the planner's late measurements,
    and the commands that reached the plant after it had moved past their instant);
    ``filled_in`` the samples predicted from an earlier measurement instead."""
    behaviours = {node: c.get("behaviour", {}) for node, c in counters.items()}
    agents = [b for node, b in behaviours.items() if node.startswith("agent-")]
    planner = behaviours.get("planner") or {}
    plant = behaviours.get("plant") or {}
    return {"mode": mode, "delay_budget_ms": delay_budget_s * 1e3,
            "late": sum(a.get("late", 0) for a in agents) + planner.get("late_measurements", 0)
            + plant.get("late_commands", 0),
            "filled_in": sum(a.get("filled_in", 0) for a in agents) + planner.get("filled_in", 0),
            "capped_gains": planner.get("capped_gains", 0)}


def strategy_summary(result, *, period_s: float, periods: int, clock: str, compensation: str = "none",
                     delay_budget_s: float = 0.0, model=None, waypoints=None) -> dict:
    """One strategy's figures: the true ``|e(hT)|``, what crossed the network, and the plant
    (:func:`plant_summary`; ``model`` the :class:`plant.model.FlyCrane` for the static tensions).
    ``waypoints``: in waypoint mode ``(waypoints, switch_radius)`` (``system.build.waypoints_of``),
    which adds the block ``waypoints`` (:func:`waypoint_summary`)."""
    trace, counters = result.trace, result.counters
    errors = trace.error_norm
    plant = counters.get("plant", {}).get("behaviour", {})
    applied = plant.get("commands_applied", [])
    figures = None if waypoints is None else waypoint_summary(trace.q, trace.t_s, *waypoints)
    # In waypoint mode the verdict is on the error to the active waypoint (the law's error), not
    # to the last one: a route longer than the bound is not a divergence.
    status, why = strategy_status(errors if figures is None else figures["error"], trace.events,
                                  getattr(model, "divergence_bound", DIVERGENCE_BOUND))
    summary = {
        "strategy": result.strategy,
        "status": status,
        "status_reason": why,
        "error_norm": errors,
        "gain": trace.gain_per_s,
        "final_error": errors[-1],
        "max_error": max(errors),
        "left_ball": max(errors) > errors[0],
        "time_to_1e-6_s": trace.time_to_error_s(CONVERGED_ERROR),
        "converged": errors[-1] < CONVERGED_ERROR,
        "samples": _link(counters, "sensor", "measurement"),
        "planner_commands": _link(counters, "planner", "command/planner") if "planner" in counters else None,
        "commands_applied": int(sum(applied)),
        "rejected": {node: c.get("rejected", {}) for node, c in counters.items() if c.get("rejected")},
        "agents": {node: c.get("behaviour", {}) for node, c in counters.items() if node.startswith("agent-")},
        "planner": counters.get("planner", {}).get("behaviour"),
        "wall_s": result.wall_s,
        "events": trace.events,
        "compensation": compensation_summary(counters, mode=compensation, delay_budget_s=delay_budget_s),
    }
    if trace.reference is not None:
        summary["reference"] = trace.reference
        summary["tracking_error"] = trace.tracking_error
        summary["tracking"] = tracking_summary(trace.tracking_error, cover_s=trace.time_to_cover_s())
    if figures is not None:
        summary["waypoints"] = figures
    summary["plant"] = plant_summary(plant, trace.q, model, p=trace.p, t_s=trace.t_s)
    summary["tensions_n"] = summary["plant"]["tensions_n"]
    summary["slack_events"] = summary["plant"]["slack_events"]
    if clock == "wall":
        latencies = [x for node, c in counters.items() for x in c.get("latencies_s", [])]
        delays = plant.get("loop_delay_s", [])
        summary["wall"] = {
            "one_way_latency_ms": _percentiles_ms(latencies),
            "loop_delay_ms": _percentiles_ms(delay for robot in delays for _, delay in robot),
            # The loop delay's uncertainty measured during the run: how far apart the applied
            # commands' delays were (0 when every one applied at its instant t_h + d).
            "loop_delay_spread_ms": loop_delay_spread_ms(delays),
            "sample_lateness_ms": _percentiles_ms(plant.get("sample_lateness_s", [])),
            "missed_periods": missed_periods(delays, period_s=period_s, periods=periods,
                                             delay_budget_s=delay_budget_s if compensation != "none" else 0.0),
        }
        if compensation != "none":
            applied_delays = [delay for robot in delays for _, delay in robot]
            summary["wall"]["delay_budget_ms"] = delay_budget_s * 1e3
            summary["wall"]["late"] = summary["compensation"]["late"]
            # Applied after its instant (the robot's own clock was late): should never happen.
            summary["wall"]["applied_after_budget"] = sum(1 for d in applied_delays if d > delay_budget_s + period_s / 2)
    return summary


# The steady tracking error: the largest |q - q^d| over this last fraction of the samples.
STEADY_FRACTION = 0.2


def tracking_summary(errors: list[float], *, cover_s: float | None = None) -> dict:
    """RMS and max of ``|q(t_h) - q^d(t_h)|`` over the samples, the steady error (the max
    over the last :data:`STEADY_FRACTION` of them) and ``cover_s``, the time to cover the path
    (``Trace.time_to_cover_s``: None is never)."""
    values = np.asarray(errors, dtype=float)
    tail = values[-max(1, int(round(STEADY_FRACTION * len(values)))):]
    return {"rms": float(np.sqrt(np.mean(values**2))), "max": float(values.max()), "steady": float(tail.max()),
            "cover_s": cover_s}


def waypoint_summary(q: list, t_s: list, waypoints, switch_radius: float, *,
                     tolerance: float = CONVERGED_ERROR) -> dict:
    """Waypoint mode's tracking figures (docs/paths.md), measured on the true ``q(t_h)``
    against the waypoints ``w_1..w_n`` (the docs' names; ``active`` and the lists are 0-based) with
    the law's switching rule (``agents.laws.WaypointSequence``): waypoint ``i`` is *reached* at the
    first sample, once ``w_1..w_{i-1}`` are, with ``|q - w_i| < switch_radius`` (several in one sample if they are that
    close), and the active waypoint of sample ``h`` is the first one not reached by then (the last
    one once all are). Without sensor noise or loss the agents, which switch on the measurement,
    switch at those samples.

    ``active`` (per sample, 0-based), ``error`` ``|q(t_h) - w_active|`` per sample and its ``rms``
    and ``max``; ``reached_s`` per waypoint (None: not reached) and ``reached`` how many;
    ``final_error`` ``|q(t_N) - w_n|``; ``arrived_s`` the first sample with every earlier
    waypoint reached and ``|q - w_n| < tolerance`` (1e-6, the convergence threshold), the
    time to cover the waypoints (None: never)."""
    w = np.asarray(waypoints, dtype=float)
    radius = float(switch_radius)
    index, active, errors, arrived = 0, [], [], None
    reached: list[float | None] = [None] * len(w)
    for t, row in zip(t_s, q):
        x = np.asarray(row, dtype=float)
        while index < len(w) and np.linalg.norm(x - w[index]) < radius:
            reached[index] = float(t)
            index += 1
        current = min(index, len(w) - 1)
        error = float(np.linalg.norm(x - w[current]))
        active.append(current)
        errors.append(error)
        if arrived is None and index >= len(w) - 1 and error < tolerance:
            arrived = float(t)
    values = np.asarray(errors)
    return {"count": len(w), "switch_radius": radius, "tolerance": tolerance, "active": active, "error": errors,
            "rms": float(np.sqrt(np.mean(values**2))), "max": float(values.max()),
            "reached_s": reached, "reached": sum(r is not None for r in reached),
            "final_error": float(np.linalg.norm(np.asarray(q[-1], dtype=float) - w[-1])), "arrived_s": arrived}


def waypoint_line(figures: dict) -> str:
    """The waypoint figures in words (``skytow simulate`` prints it)."""
    times = ", ".join(fmt(t, ".2f") for t in figures["reached_s"])
    n = figures["count"]
    return (f"waypoints |q - w|: reached {figures['reached']}/{n} (within {figures['switch_radius']:g}) at {times} s, "
            f"rms {figures['rms']:.3g}, max {figures['max']:.3g}, final |q - w_{n}| {figures['final_error']:.3g}, "
            f"arrived (< {figures['tolerance']:g}): {fmt(figures['arrived_s'], '.2f')}"
            + ("" if figures["arrived_s"] is None else " s"))


def fmt(value, spec: str = ".3g", none: str = "never") -> str:
    """``value`` formatted by ``spec``, or ``none`` where there is no value."""
    return none if value is None else format(value, spec)


def text_table(header, rows) -> str:
    """The one table formatter: columns left-aligned two spaces apart, a dashed rule under
    the header, no trailing spaces. ``header`` and each row are sequences of strings."""
    widths = [max([len(title)] + [len(row[i]) for row in rows]) for i, title in enumerate(header)]
    lines = [header, ["-" * width for width in widths], *rows]
    return "\n".join("  ".join(cell.ljust(width) for cell, width in zip(line, widths)).rstrip() for line in lines)


def comparison_table(rows: list[tuple[str, dict]]) -> str:
    """The table ``skytow run`` prints: one row per (scenario, strategy)."""
    header = ["scenario", "strategy", "status", "|e(0)|", "final |e|", "t(|e|<1e-6)", "samples", "lost", "late",
              "applied", "planner ms p50/p99"]
    # The dynamic plant's two columns, only where a row has it (a kinematic table is unchanged).
    dynamic = any(summary.get("plant", {}).get("model") == "dynamic" for _, summary in rows)
    if dynamic:
        header += ["min t N", "thrust sat"]
    tracking = any("tracking" in summary for _, summary in rows)
    if tracking:
        header += ["rms |q-q^d|", "max |q-q^d|", "steady", "t(cover)"]
    waypoint = any("waypoints" in summary for _, summary in rows)
    if waypoint:
        header += ["reached", "t(reached)", "max |q-w|", "t(arrive)"]
    lines = []
    for name, summary in rows:
        planner = summary.get("planner")
        timing = "-" if not planner else f"{planner['compute_ms_median']:.3f}/{planner['compute_ms_p99']:.3f}"
        samples = summary["samples"]
        lines.append([name, summary["strategy"], summary.get("status", STATUS_OK), f"{summary['error_norm'][0]:.3g}", f"{summary['final_error']:.3g}",
                      fmt(summary["time_to_1e-6_s"], ".2f") + ("" if summary["time_to_1e-6_s"] is None else " s"),
                      str(samples["sent"]), str(samples["lost"]), str(samples["late"]),
                      str(summary["commands_applied"]), timing] + (_plant_cells(summary) if dynamic else [])
                     + (_tracking_cells(summary) if tracking else [])
                     + (_waypoint_cells(summary) if waypoint else []))
    return text_table(header, lines)


def _tracking_cells(summary: dict) -> list[str]:
    figures = summary.get("tracking")
    if figures is None:
        return ["-", "-", "-", "-"]
    cover = figures.get("cover_s")
    return [f"{figures['rms']:.3g}", f"{figures['max']:.3g}", f"{figures['steady']:.3g}",
            fmt(cover, ".2f") + ("" if cover is None else " s")]


def _waypoint_cells(summary: dict) -> list[str]:
    figures = summary.get("waypoints")
    if figures is None:
        return ["-", "-", "-", "-"]
    arrived = figures["arrived_s"]
    return [f"{figures['reached']}/{figures['count']}", "/".join(fmt(t, ".2f") for t in figures["reached_s"]) + " s",
            f"{figures['max']:.3g}", fmt(arrived, ".2f") + ("" if arrived is None else " s")]


def _plant_cells(summary: dict) -> list[str]:
    plant = summary.get("plant", {})
    if plant.get("model") != "dynamic":
        return ["-", "-"]
    smallest = min((t for t in plant["min_tension_n"] if t is not None), default=None)
    return [fmt(smallest, ".3g", "-"), f"{100 * max(plant['thrust_saturated_fraction']):.0f}%"]


def plant_lines(rows: list[tuple[str, dict]]) -> list[str]:
    """One line per dynamic-plant row: the feasibility verdict and the figures behind it."""
    out = []
    for name, summary in rows:
        plant = summary.get("plant", {})
        if plant.get("model") == "dynamic":
            verdict = "feasible" if plant["feasible"] else "LEFT THE FEASIBLE SET: " + "; ".join(plant["infeasible"])
            distance = plant["kinematic_distance_max"]
            out.append(f"{name} {summary['strategy']} (dynamic plant): {len(plant['slack_events'])} slack event(s), "
                       f"max |f| {plant['thrust_max_n']:.3g} N, max |q - q_kin| {fmt(distance, '.3g', '-')}; {verdict}")
        elif plant.get("infeasible"):
            out.append(f"{name} {summary['strategy']}: LEFT THE FEASIBLE SET: " + "; ".join(plant["infeasible"]))
        if plant.get("inconsistency_max_m") or plant.get("slack_events") and "inconsistency_max_m" in plant:  # the camera
            events = plant["slack_events"]
            where = "; ".join(f"cable {c} {a:.2f}-{b:.2f} s" for c, a, b in events[:6]) + ("; ..." if len(events) > 6 else "")
            out.append(f"{name} {summary['strategy']}: {len(events)} slack interval(s){': ' + where if events else ''}; "
                       f"largest slack {plant['inconsistency_max_m']:.3g} m, at the end {plant['inconsistency_final_m']:.3g} m")
    return out


def compensation_lines(rows: list[tuple[str, dict]]) -> list[str]:
    """One line per strategy run with delay compensation: its budget and what missed it."""
    out = []
    for name, summary in rows:
        comp = summary.get("compensation") or {}
        if comp.get("mode", "none") == "none":
            continue
        capped = f", k_h T capped {comp['capped_gains']} times" if comp.get("capped_gains") else ""
        out.append(f"{name} {summary['strategy']}: compensation {comp['mode']}, delay budget "
                   f"{comp['delay_budget_ms']:.4g} ms: {comp['late']} after their instant (dropped), {comp['filled_in']} filled in"
                   f"{capped}")
    return out


def wall_lines(rows: list[tuple[str, dict]]) -> list[str]:
    out = []
    for name, summary in rows:
        wall = summary.get("wall")
        if not wall:
            continue
        latency, delay = wall["one_way_latency_ms"], wall["loop_delay_ms"]
        out.append(
            f"{name} {summary['strategy']}: one-way latency p50/p99 "
            f"{fmt(latency and latency['p50'], '.3f', '-')}/{fmt(latency and latency['p99'], '.3f', '-')} ms, "
            f"loop delay p50/p99 {fmt(delay and delay['p50'], '.3f', '-')}/{fmt(delay and delay['p99'], '.3f', '-')} ms"
            f" (spread {fmt(wall.get('loop_delay_spread_ms'), '.3g', '-')} ms), "
            f"missed periods {wall['missed_periods']}"
            + (f", budget {wall['delay_budget_ms']:.4g} ms, {wall['late']} late" if "delay_budget_ms" in wall else "")
        )
    return out
