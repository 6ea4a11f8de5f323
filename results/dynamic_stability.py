"""``skytow stability --plant dynamic``: the dynamic plant's own sampled-loop stability
(:mod:`plant.dynamic_stability`, docs/dynamic.md): the spectral radius of the linearised
one-period map against kT at the scenario's period, against T at kT = 1, the largest stable
kT, the best kT and its rate per period, the shortest period at which kT = 1 is stable, the
cap ``k_dyn`` along the way from q0 to q^r, and a plot like docs/stability.png.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def report(scenario, out: Path, *, as_json: bool = False) -> int:
    from skytow.system import build

    lines, result = [], {"scenario": scenario.scenario.name, "period_s": scenario.control.period_s, "strategies": {}}
    for strategy in ("offline", "online"):
        schedule = build.dynamic_gain(scenario, strategy, periods=True)
        result["strategies"][strategy] = schedule.to_dict()
        lines += _lines(scenario, strategy, schedule)
    bound = build.time_optimal_bound_s(scenario)
    result["time_optimal_s"] = bound
    if bound is not None:
        lines.append(f"time-optimal bound under accel_max_m_s2 = {scenario.plant.accel_max_m_s2:g} m/s^2 "
                     f"(the slowest robot, rest to rest): {bound:.2f} s")
    out.mkdir(parents=True, exist_ok=True)
    png = plot(out / "stability-dynamic.png", scenario, result)
    result["plot"] = str(png)
    (out / "stability-dynamic.json").write_text(json.dumps(result, indent=2))
    if as_json:
        print(json.dumps(result))
        return 0
    for line in lines:
        print(line)
    print(f"wrote {png}, {out / 'stability-dynamic.json'}")
    return 0


def _fmt(value, spec=".4g", none="none") -> str:
    return none if value is None else format(value, spec)


def _lines(scenario, strategy: str, schedule) -> list[str]:
    a = schedule.at_ref
    period_ms = 1e3 * a.period_s
    lines = [f"{scenario.scenario.name}, dynamic plant, {strategy} loop (command applied {1e3 * a.delay_s:g} ms after "
             f"its sample), T = {period_ms:g} ms: the linearised one-period map at q^r "
             f"({'cached' if schedule.cached else f'computed in {schedule.seconds:.2f} s'}; key {schedule.key})",
             "  kT       " + "  ".join(f"{kt:<7g}" for kt in (0.005, 0.01, 0.023, 0.05, 0.1, 0.25, 0.5, 1.0)),
             "  radius   " + "  ".join(f"{_radius_at(a, kt):<7.4f}" for kt in (0.005, 0.01, 0.023, 0.05, 0.1, 0.25, 0.5, 1.0)),
             f"  largest stable kT {_fmt(a.kt_max)}; best kT {a.kt_best:.4g} at {a.rate_best:.4f} per period",
             f"  kT = 1 is stable from T = {_fmt(None if a.shortest_period_kt1_s is None else 1e3 * a.shortest_period_kt1_s, '.3g')} ms on"
             + ("" if a.rate_kt1_at_shortest is None else
                f" (at 2x that period: {_radius_at_period(a, 2 * a.shortest_period_kt1_s):.3f} per period)"),
             "  along q0 -> q^r (s = 0 at q^r): "
             + ", ".join(f"s {s:g}: kT max {m:.3g}" for s, m in zip(schedule.s, schedule.kt_max))]
    if strategy == "offline":
        lines.append(f"  k_dyn T = {schedule.kt_dyn:.4g} (half the smallest largest-stable kT on the way; "
                     f"k_dyn = {schedule.kt_dyn / a.period_s:.4g} 1/s): the offline gain is min(k*, k_dyn)")
    else:
        lines.append(f"  the online planner's cap where it is: " + ", ".join(
            f"s {s:g}: {c:.3g}" for s, c in zip(schedule.s, schedule.kt_online))
            + " (the largest stable kT / 1.2, at most the best kT at q^r)")
    return lines


def _radius_at(analysis, kt: float) -> float:
    return float(np.interp(np.log(kt), np.log(analysis.kt), analysis.radii))


def _radius_at_period(analysis, period_s: float) -> float:
    return float(np.interp(np.log(period_s), np.log(analysis.periods_s), analysis.radii_kt1))


def plot(path: Path, scenario, result: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 4.8), layout="constrained")
    colours = {"offline": "tab:blue", "online": "tab:orange"}
    for strategy, data in result["strategies"].items():
        a = data["at_ref"]
        label = f"{strategy} loop (delay {1e3 * a['delay_s']:g} ms)"
        left.semilogx(a["kt"], a["radii"], color=colours[strategy], label=label)
        if a["kt_max"] is not None:
            left.axvline(a["kt_max"], color=colours[strategy], linestyle=":", linewidth=0.8)
        left.plot([a["kt_best"]], [a["rate_best"]], "o", color=colours[strategy],
                  label=f"best kT {a['kt_best']:.3g}: {a['rate_best']:.4f}")
        if strategy == "offline":
            left.plot([data["kt_dyn"]], [np.interp(np.log(data["kt_dyn"]), np.log(a["kt"]), a["radii"])], "s",
                      color="k", label=f"k_dyn T = {data['kt_dyn']:.3g} (cap of both gains)")
        right.semilogx(np.asarray(a["periods_s"]) * 1e3, a["radii_kt1"], color=colours[strategy], label=label)
    for axis in (left, right):
        axis.axhline(1.0, color="0.5", linewidth=0.8)
        axis.grid(alpha=0.3, which="both")
        axis.legend(fontsize=8)
    left.set(xlabel="kT", ylabel="spectral radius per period (< 1 converges)", ylim=(0.85, 1.2),
             title=f"T = {1e3 * result['period_s']:g} ms: radius against kT at q^r")
    right.set(xlabel="period T (ms)", ylabel="spectral radius at kT = 1", ylim=(0, 1.4), title="kT = 1 against T")
    fig.suptitle(f"{scenario.scenario.name}: the dynamic plant's sampled loop linearised at rest at q^r", fontsize=10)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
