"""``skytow stability``: the loop under a delay, as a table, a plot and a verdict on a scenario.

The numbers come from ``agents.stability`` (the scalar linearisation of both strategies).
This module adds the scenario's operating point: its gain (offline ``k* T = tau_o_bar(mu)``,
online ``k_h T = tau_o(e_h)``, 1 near ``q^r``, capped at 0.5 by the planner when the delay is
uncertain by a period or more) and, per compensation, its loop delay as the runtime has it:
without prediction a command applies on arrival, so ``d`` is ``[network] latency_ms`` per hop
times the loop's wireless hops (offline one, the measurement; online two, the measurement and
the planner's command; the robots' own link is onboard), uncertain by ``jitter_ms`` per hop
times the hops; with prediction it applies at ``t_h`` plus the delay budget
(``[control] delay_budget_ms``, else the network's bound), uncertain by
``[control] delay_uncertainty_ms``. ``--latency-ms``, ``--delay-budget-ms`` and
``--delay-uncertainty-ms`` override those keys.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from skytow.agents import stability
from skytow.transport import strategy as strategies
from skytow.system import scenario as scenarios
from skytow.system.errors import UsageError
from skytow.system.scenario import Scenario

# Near q^r the online gain k_h T = tau_o(e_h) is 1 (mu(e) < 1/2 there, (25)).
ONLINE_KT = 1.0
# The plot's curves: this many steps of d/T over [0, 10] (or to past the operating point), plus
# the table's rows (the curve of the largest stable kT has corners there).
CURVE_STEPS = 200
# The operating point's markers: a ring (with prediction) drawn first, around a dot (without).
MARKERS = (("predict", "white", 13), ("none", None, 7))
TABLE_HEADERS = {"none": "no prediction", "predict": "prediction, exact model",
                 "predict+-1T": "prediction, true d in d +- T"}


@dataclass(frozen=True)
class OperatingPoint:
    """One strategy of a scenario as the stability analysis sees it: its ``kT`` and, per
    compensation, the verdict (``agents.stability.StabilityVerdict`` as a dict: the delay, its
    uncertainty, the rate, the largest stable ``kT``, the message)."""

    strategy: str
    kt: float
    kt_source: str
    verdicts: dict


def _check_option(name: str, value: float | None, *, positive: bool = False) -> None:
    if value is None:
        return
    if not math.isfinite(value) or value < 0 or (positive and value == 0):
        raise UsageError(f"{name}: expected a finite number {'> 0' if positive else '>= 0'}, got {value}")


def loop_delays_s(scenario: Scenario, strategy: str) -> dict[str, tuple[float, float]]:
    """Per compensation the loop delay and its uncertainty (s), as the runtime has them.

    Without prediction a command applies on arrival: ``d`` is the latency per hop times the
    loop's wireless hops, uncertain by the jitter per hop times the hops. With prediction it
    applies at ``t_h`` plus the delay budget (``system.build.delay_budget_s``, what
    ``skytow run`` uses), uncertain by ``[control] delay_uncertainty_ms``.
    """
    from skytow.system import build

    hops, network = build.loop_hops(strategy), scenario.network
    return {"none": (1e-3 * hops * network.latency_ms, 1e-3 * hops * network.jitter_ms),
            "predict": (build.delay_budget_s(scenario, strategy), build.delay_uncertainty_s(scenario))}


def delay_source(scenario: Scenario) -> list[str]:
    """Where the operating point's delays come from: a line per compensation."""
    network, control = scenario.network, scenario.control
    budget = (f"[control] delay_budget_ms {control.delay_budget_ms:g} ms" if control.delay_budget_ms is not None
              else "the network's bound, hops x (latency + jitter bound), as skytow run sets it")
    return [f"none:    applied on arrival: d = [network] latency_ms {network.latency_ms:g} ms x the wireless hops "
            f"({'; '.join(f'{s.name} {s.loop_hops}: {s.hops_text}' for s in map(strategies.get, strategies.PAPER))}), "
            f"+- jitter_ms {network.jitter_ms:g} ms x the hops",
            f"predict: applied at t_h + the delay budget: d = {budget}, "
            f"+- [control] delay_uncertainty_ms {control.delay_uncertainty_ms:g} ms"]


def operating_points(scenario: Scenario, offline_kt: float, offline_source: str) -> list[OperatingPoint]:
    """The offline and online strategies of ``scenario`` with both compensations' verdicts."""
    from skytow.agents.planner import UNCERTAIN_DELAY_MAX_KT

    period_s = scenario.control.period_s
    online_kt, online_source = ONLINE_KT, "k_h T = tau_o(e_h) (23), 1 near q^r"
    from skytow.system import build

    if build.delay_uncertainty_s(scenario) >= period_s:
        online_kt = UNCERTAIN_DELAY_MAX_KT
        online_source += f", capped at {UNCERTAIN_DELAY_MAX_KT} by the planner (delay uncertain by T or more)"
    points = []
    for strategy, kt, source in (("offline", offline_kt, offline_source), ("online", online_kt, online_source)):
        verdicts = {compensation: asdict(stability.verdict(kt, delay_s, period_s, compensation=compensation,
                                                           delay_uncertainty_s=uncertainty_s))
                    for compensation, (delay_s, uncertainty_s) in loop_delays_s(scenario, strategy).items()}
        points.append(OperatingPoint(strategy=strategy, kt=kt, kt_source=source, verdicts=verdicts))
    return points


def table_lines(rows: list[dict]) -> list[str]:
    """The delay table as printed: d/T, then per loop kT max and rho at each tabulated kT."""
    loops = [key for key in rows[0] if key != "delay_periods"]
    kts = list(rows[0][loops[0]]["rates"])
    cell = 10
    width = cell * (1 + len(kts))
    labels = ["kT max"] + [f"rho({float(kt):g})" for kt in kts]
    lines = ["d/T     " + "".join(TABLE_HEADERS.get(loop, loop).ljust(width) for loop in loops),
             "        " + "".join("".join(label.ljust(cell) for label in labels) for _ in loops),
             "------  " + "".join("".join(("-" * len(label)).ljust(cell) for label in labels) for _ in loops)]
    for row in rows:
        numbers = [value for loop in loops
                   for value in [row[loop]["kt_max"]] + [row[loop]["rates"][kt] for kt in kts]]
        lines.append(f"{row['delay_periods']:<8g}" + "".join(f"{value:<{cell}.3f}" for value in numbers))
    return [line.rstrip() for line in lines]


def curves(delays_periods: np.ndarray, kts: dict[str, float], *, progress=None) -> dict:
    """The plot's lines: per compensation the largest stable kT and the rate at each of
    ``kts`` (``{label: kT}``) at each delay."""
    result = {"delay_periods": delays_periods.tolist()}
    for count, compensation in enumerate(stability.COMPENSATIONS):
        result[compensation] = {
            "kt_max": [stability.largest_stable_kt(d, compensation=compensation) for d in delays_periods],
            "rates": {label: [stability.rate(kt, d, compensation=compensation) for d in delays_periods]
                      for label, kt in kts.items()},
        }
        if progress is not None:
            progress(count + 1, len(stability.COMPENSATIONS))
    return result


def plot(path: Path, lines: dict, rows: list[dict], points: list[OperatingPoint], *, title: str) -> Path:
    """Two panels against d/T: the largest stable kT, and the rate at each strategy's kT; with
    and without prediction, the table's uncertain-delay rows as markers, the operating points."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from skytow.results.plots import strategy_style

    delays = np.asarray(lines["delay_periods"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
    left.plot(delays, lines["none"]["kt_max"], color="k", label="no prediction (commands applied on arrival)")
    left.plot(delays, lines["predict"]["kt_max"], color="tab:green", linestyle="--", label="prediction, exact model")
    table_delays = [row["delay_periods"] for row in rows]
    left.plot(table_delays, [row["predict+-1T"]["kt_max"] for row in rows], color="tab:green", linestyle=":",
              marker="^", markersize=4, label="prediction, true delay in d +- T (worst; at the table's delays)")
    for point in points:
        style = strategy_style(point.strategy)
        for compensation, fill, size in MARKERS:
            d = _delay_periods(point.verdicts[compensation])
            left.plot([d], [point.kt], linestyle="none", marker=style["marker"], markersize=size, color=style["color"],
                      markerfacecolor=fill or style["color"],
                      label=f"{point.strategy}, {compensation}: kT = {point.kt:.3g}, d = {d:.3g} T")
    xlim = (-0.02 * delays[-1], delays[-1])
    left.set(xlabel="loop delay d / T", ylabel="largest stable kT", ylim=(0, 4.3), xlim=xlim,
             title="stable below the curve")
    right.axhline(1.0, color="0.5", linewidth=0.8)
    for point in points:
        style = strategy_style(point.strategy)
        label = f"kT = {point.kt:.3g} ({point.strategy})"
        right.plot(delays, lines["none"]["rates"][point.strategy], color=style["color"],
                   label=f"{label}, no prediction")
        right.plot(delays, lines["predict"]["rates"][point.strategy], color=style["color"], linestyle="--",
                   label=f"{label}, prediction")
        for compensation, fill, size in MARKERS:
            d = _delay_periods(point.verdicts[compensation])
            right.plot([d], [point.verdicts[compensation]["rate"]], linestyle="none", marker=style["marker"],
                       markersize=size, color=style["color"], markerfacecolor=fill or style["color"])
    right.set(xlabel="loop delay d / T", ylabel="rate rho (|e| per period; < 1 converges)", ylim=(-0.03, 1.4),
              xlim=xlim, title="rate at the operating gains (filled: no prediction, ring: prediction)")
    for axis in (left, right):
        axis.grid(alpha=0.3)
        axis.legend(fontsize=8, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _delays_text(point: OperatingPoint) -> str:
    arrival, scheduled = (1e3 * point.verdicts[name]["delay_s"] for name in ("none", "predict"))
    return f"{point.strategy} d = {arrival:g} ms" + (f" ({scheduled:g} ms predicted)" if scheduled != arrival else "")


def _delay_periods(verdict: dict) -> float:
    return verdict["delay_s"] / verdict["period_s"]


@dataclass(frozen=True)
class StabilityOptions:
    """What ``skytow stability`` was asked (None: the scenario's own value)."""

    scenario: str | None = None
    latency_ms: float | None = None
    delay_budget_ms: float | None = None
    delay_uncertainty_ms: float | None = None
    period: float | None = None
    plant: str | None = None
    out: str = "runs/stability"
    json: bool = False


def stability_command(args: StabilityOptions, *, progress: Callable[[str], Callable[[int, int], None]]) -> int:
    """``skytow stability``; ``progress(label)`` gives a ``(done, total)`` callback."""
    from skytow.system import build

    for name, value, positive in (("--delay-budget-ms", args.delay_budget_ms, False),
                                  ("--delay-uncertainty-ms", args.delay_uncertainty_ms, False),
                                  ("--latency-ms", args.latency_ms, False), ("--period", args.period, True)):
        _check_option(name, value, positive=positive)
    control = {"period_s": args.period, "delay_budget_ms": args.delay_budget_ms,
               "delay_uncertainty_ms": args.delay_uncertainty_ms}
    scenario = scenarios.load_with_overrides(args.scenario, {"control": control, "network": {"latency_ms": args.latency_ms},
                                                             "plant": {"model": args.plant}})
    if scenario.plant.model == "dynamic":
        from skytow.results.dynamic_stability import report

        return report(scenario, Path(args.out), as_json=args.json)
    design = build.design_gain(scenario, progress=progress("mu_hat (19)"))
    offline_source = f"k* T = tau_o_bar(mu) (22), mu = {design.mu:.4g} ({design.source})"
    points = operating_points(scenario, design.tau_o_bar, offline_source)
    rows = stability.delay_table(progress=progress("delay table"))
    farthest = max(_delay_periods(verdict) for point in points for verdict in point.verdicts.values())
    last = max(stability.TABLE_DELAYS_PERIODS[-1], 1.1 * farthest)
    grid = np.union1d(np.linspace(0.0, last, CURVE_STEPS + 1), stability.TABLE_DELAYS_PERIODS)
    lines = curves(grid, {point.strategy: point.kt for point in points}, progress=progress("plot curves"))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    source = delay_source(scenario)
    delays = ", ".join(_delays_text(point) for point in points)
    title = (f"{scenario.scenario.name}, T = {1e3 * scenario.control.period_s:g} ms ({delays}): the sampled loop "
             "under a loop delay d, scalar linearisation near q^r")
    png = plot(out / "stability.png", lines, rows, points, title=title)
    result = {"scenario": scenario.scenario.name, "period_s": scenario.control.period_s, "delay_source": source,
              "table": rows, "operating_points": [asdict(point) for point in points],
              "plot": str(png)}
    (out / "stability.json").write_text(json.dumps(result, indent=2))
    if args.json:
        print(json.dumps(result))
        return 0
    for line in report_lines(scenario, rows, points, source):
        print(line)
    print(f"wrote {png}, {out / 'stability.json'}")
    return 0


def report_lines(scenario: Scenario, rows: list[dict], points: list[OperatingPoint], source: list[str]) -> list[str]:
    lines = [
        "loop stability under a loop delay d = D T + delta (scalar linearisation of both strategies near q^r)",
        "  e_{h+1} = e_h - kT (1 - delta/T) e_{h-D} - kT (delta/T) e_{h-D-1} without prediction;",
        "  rho = contraction of |e| per period (< 1: converges), kT max = the largest stable kT",
        "",
        *table_lines(rows),
        "",
        f"operating point of {scenario.scenario.name}, T = {scenario.control.period_s:g} s",
        *(f"  {line}" for line in source),
    ]
    for point in points:
        lines.append(f"  {point.strategy:<8} kT = {point.kt:.4g}: {point.kt_source}")
        for compensation, result in point.verdicts.items():
            lines.append(f"    {compensation:<8} {result['message']}")
    return lines
