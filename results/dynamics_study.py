"""The kinematic plant against the dynamic one (docs/dynamic.md): the paper's two scenarios,
offline and online, on each plant, and the small-error decay per period against the inner
loop's bandwidth. ``python -m skytow.results.dynamics_study --out DIR`` prints both tables
(markdown) and writes ``dynamic-vs-kinematic.png``; every number comes from
:func:`system.simulate.simulate_sampled` runs, the same node objects as ``skytow run``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from skytow.system import build, simulate
from skytow.system import scenario as scenarios

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
# (label, [plant] overrides, [control] overrides): the paper's plant, and the dynamic plant
# with its defaults at the paper's T = 10 ms and at 12 ms (kT = 1 is stable from 10.6 ms on).
PLANTS = (("kinematic", {"model": "kinematic"}, {}),
          ("dynamic, T = 10 ms", {"model": "dynamic"}, {}),
          ("dynamic, T = 12 ms", {"model": "dynamic"}, {"period_s": 0.012}))
PAPER_PERIODS = 500
BANDWIDTHS_RAD_S = (5.0, 20.0, 50.0, 100.0, 200.0, 1000.0)
# docs/dynamic.md: the scalar linearised loop's decay per period at kT = 1 and kT = 0.25.
LINEAR_TABLE = {5.0: (0.988, 0.976), 20.0: (0.950, 0.914), 50.0: (0.876, 0.833), 100.0: (0.758, 0.777),
                200.0: (0.553, 0.755), 1000.0: (0.036, 0.750)}
# The inner loop before issue 23: the measured cable forces through the observer as the
# feedforward, no setpoint shaping, the 1e-4 m damper ramp, the thrust clipped per axis.
OLD_INNER_LOOP = {"tension_feedforward": "observer", "accel_max_m_s2": 0.0, "damping_ramp_m": 1e-4,
                  "thrust_saturation": "box"}
STIFF_CABLES = {**OLD_INNER_LOOP, "cable_stiffness_n_per_m": 1e6, "cable_damping_n_s_per_m": 200.0,
                "damping_ramp_m": 1e-7, "tension_observer_rad_s": 0.0}


def paper_runs(periods: int = PAPER_PERIODS, network: dict | None = None) -> list[dict]:
    """The paper's two scenarios on each of :data:`PLANTS`, both strategies, each strategy's
    gain as ``skytow run`` chooses it (on the dynamic plant: capped, docs/dynamic.md)."""
    rows = []
    for name in ("paper-near-online", "paper-far-online"):
        for label, plant, control in PLANTS:
            scenario = scenarios.with_overrides(scenarios.load(SCENARIO_DIR / f"{name}.toml"), {
                "control": {"periods": int(round(periods * 0.01 / control.get("period_s", 0.01))), **control},
                "plant": plant, "network": network or {}})
            design = build.design_gain(scenario)
            for strategy in ("offline", "online"):
                start = time.perf_counter()
                trace, runners = simulate.simulate_sampled(scenario, strategy, design.gain_per_s)
                stats = runners["plant"].behaviour.stats().get("dynamic")
                rows.append({"scenario": name, "plant": label, "strategy": strategy, "trace": trace, "stats": stats,
                             "wall_s": time.perf_counter() - start, "design": design,
                             "bound_s": build.time_optimal_bound_s(scenario) if plant["model"] == "dynamic" else None})
    return rows


# The inner loop's choices (docs/dynamic.md), each measured on the linearised map at q^r and
# at the far start (thrust unlimited: the loop, not the actuators).
DESIGNS = (("before issue 23: observer 20 rad/s, no shaping, ramp 1e-4 m", dict(OLD_INNER_LOOP)),
           ("observer 2 rad/s, no shaping", {**OLD_INNER_LOOP, "tension_observer_rad_s": 2.0}),
           ("observer 5 rad/s, no shaping", {**OLD_INNER_LOOP, "tension_observer_rad_s": 5.0}),
           ("observer 100 rad/s, no shaping", {**OLD_INNER_LOOP, "tension_observer_rad_s": 100.0}),
           ("static load share, no shaping", {**OLD_INNER_LOOP, "tension_feedforward": "static"}),
           ("observer 20 rad/s, shaping", {"tension_feedforward": "observer"}),
           ("observer 5 rad/s, shaping", {"tension_feedforward": "observer", "tension_observer_rad_s": 5.0}),
           ("static load share, shaping (the default)", {}),
           ("the default, k_c = 1e5 N/m, ramp 1e-4 m", {"cable_stiffness_n_per_m": 1e5, "damping_ramp_m": 1e-4,
                                                        "step_s": 5e-5}),
           ("the default, k_c = 1e5 N/m, ramp scaled", {"cable_stiffness_n_per_m": 1e5, "step_s": 5e-5}))


def design_table() -> str:
    from skytow.plant.dynamic_plant import DynamicParams
    from skytow.plant import dynamic_stability as ds

    far = scenarios.load(SCENARIO_DIR / "paper-far-online.toml")
    model = build.model_for(far)
    lines = ["| inner loop | kT max at q^r | best kT at q^r | its rate | rate at kT = 0.023 | kT max at the far start |",
             "|" + "---|" * 6]
    for label, plant in DESIGNS:
        params = DynamicParams(thrust_max_n=1e6, thrust_min_z_n=-1e6, **plant)
        at_ref = ds.analyse(model, far.q_ref, params, 0.01, periods=False)
        lin = ds.linearise(model, far.q_ref, params)
        start = ds.largest_stable_kt(model, far.q0, params, 0.01)
        lines.append(f"| {label} | {at_ref.kt_max or 0:.3g} | {at_ref.kt_best:.3g} | {at_ref.rate_best:.4f} | "
                     f"{ds.radius(lin, 0.023, 0.01):.4f} | {start:.3g} |")
    return "\n".join(lines)


def saturation_runs(periods: int = 60) -> str:
    """The far scenario with the paper's gain (22), unshaped, with each thrust saturation."""
    base = scenarios.with_overrides(scenarios.load(SCENARIO_DIR / "paper-far-online.toml"), {"control": {"periods": periods}})
    gain = build.design_gain(base).gain_per_s
    lines = ["| thrust saturation | final \\|e\\| | slack events | time saturated | smallest vertical thrust N |",
             "|" + "---|" * 5]
    for saturation in ("box", "vertical-first"):
        scenario = scenarios.with_overrides(base, {"plant": {"model": "dynamic", **OLD_INNER_LOOP,
                                                             "thrust_saturation": saturation}})
        trace, runners = simulate.simulate_sampled(scenario, "offline", gain)
        stats = runners["plant"].behaviour.stats()["dynamic"]
        vertical = min(min(row[2::3]) for row in stats["thrust_n"])
        lines.append(f"| {saturation} | {trace.error_norm[-1]:.3g} | {len(stats['slack_events'])} | "
                     f"{100 * max(stats['thrust_saturated_fraction']):.0f}% | {vertical:.3g} |")
    return "\n".join(lines)


def fitted_rate(errors, first: int = 20) -> float:
    errors = np.asarray(errors)
    h = np.arange(len(errors))
    keep = (h >= first) & (errors > 1e-13)
    return float(np.exp(np.polyfit(h[keep], np.log(errors[keep]), 1)[0]))


def rate_runs(cables: dict, periods: int = 60) -> dict[float, tuple[float, float]]:
    """Decay per period from |e(0)| = 1e-4 at kT = 1 and kT = 0.25 (offline law, fixed gain)."""
    base = scenarios.load(SCENARIO_DIR / "paper-far-online.toml")
    out = {}
    for w_n in BANDWIDTHS_RAD_S:
        plant = {"model": "dynamic", "inner_loop_rad_s": w_n, "thrust_max_n": 1e6, "thrust_min_z_n": -1e6,
                 "step_s": min(1e-4, 2e-5 if cables else 1e-4), **cables}
        scenario = scenarios.with_overrides(base, {"initial": {"e0": tuple(np.full(9, 1e-4 / 3))},
                                                   "control": {"periods": periods, "mu": 0.1}, "plant": plant})
        out[w_n] = tuple(fitted_rate(simulate.simulate_sampled(scenario, "offline", k_t / 0.01)[0].error_norm)
                         for k_t in (1.0, 0.25))
    return out


def period_map_radius(w_n: float, k_t: float, *, step_s: float = 1e-4, **plant) -> tuple[float, float]:
    """The spectral radius of the sampled closed loop linearised at rest at ``q^r``, and the
    angle of its dominant eigenvalue (rad per period): the one-period map of the dynamic plant
    (49 states) under ``u = -(k_t / T) A_q (q - q^r)``, differentiated by central differences.
    Eigenvalues at exactly 1 are the observer's states when it is off (``w_obs = 0``: unused)."""
    from skytow.plant import dynamic
    from skytow.plant.dynamic_plant import DynamicParams, configuration, rest_state
    from skytow.plant.model import FlyCrane

    model, period_s = FlyCrane(), 0.01
    q_ref = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
    params = DynamicParams(inner_loop_rad_s=w_n, step_s=step_s, **plant)
    par, verts = params.packed(model), np.ascontiguousarray(model.vertices_b)

    def one_period(y):
        y = y.copy()
        y[dynamic.QUAT] /= np.linalg.norm(y[dynamic.QUAT])
        q, _ = configuration(model, y)
        u = -(k_t / period_s) * model.jacobian(q) @ (q - q_ref)
        dynamic.integrate(y, u, par, verts, t0_s=0.0, dt_s=step_s, steps=int(round(period_s / step_s)),
                          acc=dynamic.new_accumulators(), events=np.zeros((8, 3)), n_events=0, taut=np.ones(6))
        return y

    rest, _ = rest_state(model, q_ref, params)
    jacobian = np.zeros((rest.size, rest.size))
    for k in range(rest.size):
        kick = np.zeros(rest.size)
        kick[k] = FINITE_DIFFERENCE
        jacobian[:, k] = (one_period(rest + kick) - one_period(rest - kick)) / (2 * FINITE_DIFFERENCE)
    eigenvalues = np.linalg.eigvals(jacobian)
    eigenvalues = eigenvalues[np.abs(eigenvalues - 1) > 1e-6]
    dominant = eigenvalues[np.argmax(np.abs(eigenvalues))]
    return float(abs(dominant)), float(abs(np.angle(dominant)))


FINITE_DIFFERENCE = 1e-7


def map_rates(cables: dict) -> dict[float, tuple[tuple[float, float], tuple[float, float]]]:
    step = 2e-5 if cables else 1e-4
    return {w_n: tuple(period_map_radius(w_n, k_t, step_s=step, thrust_max_n=1e6, thrust_min_z_n=-1e6, **cables)
                       for k_t in (1.0, 0.25)) for w_n in BANDWIDTHS_RAD_S}


def map_table(default: dict, ideal: dict, stiff: dict) -> str:
    """Spectral radii: default cables with the 20 rad/s tension observer (and the dominant
    mode's frequency, rad/s), default cables with the ideal feedforward, stiff cables."""
    lines = ["| w_n (rad/s) | kT = 1: table 2.5 | default cables (mode rad/s) | ideal feedforward | stiff cables "
             "| kT = 0.25: table 2.5 | default cables (mode rad/s) | ideal feedforward | stiff cables |",
             "|" + "---|" * 9]
    for w_n in BANDWIDTHS_RAD_S:
        cells = [f"{w_n:g}"]
        for column in (0, 1):
            (d, angle), (i, _), (s, _) = default[w_n][column], ideal[w_n][column], stiff[w_n][column]
            cells += [f"{LINEAR_TABLE[w_n][column]:.3f}", f"{d:.3f} ({angle / 0.01:.0f})", f"{i:.3f}", f"{s:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def bandwidth_sweep(periods: int = 60) -> str:
    """The paper's far scenario on the dynamic plant (default thrust) at each bandwidth."""
    base = scenarios.with_overrides(scenarios.load(SCENARIO_DIR / "paper-far-online.toml"), {"control": {"periods": periods}})
    gain = build.design_gain(base).gain_per_s
    lines = ["| w_n (rad/s) | offline final \\|e\\| | thrust saturated | slack events | online final \\|e\\| "
             "| thrust saturated | slack events |", "|" + "---|" * 7]
    for w_n in BANDWIDTHS_RAD_S:
        scenario = scenarios.with_overrides(base, {"plant": {"model": "dynamic", "inner_loop_rad_s": w_n}})
        cells = [f"{w_n:g}"]
        for strategy in ("offline", "online"):
            trace, runners = simulate.simulate_sampled(scenario, strategy, gain)
            stats = runners["plant"].behaviour.stats()["dynamic"]
            cells += [f"{trace.error_norm[-1]:.3g}", f"{100 * max(stats['thrust_saturated_fraction']):.0f}%",
                      str(len(stats["slack_events"]))]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _cell(value, spec=".3g", none="never") -> str:
    return none if value is None else format(value, spec)


def paper_table(rows: list[dict]) -> str:
    lines = ["| scenario | plant | strategy | kT applied | final \\|e\\| | t(\\|e\\|<1e-6) | time-optimal bound | min tension N "
             "| slack events | thrust saturated | max \\|q - q_kin\\| | feasible |", "|" + "---|" * 12]
    for row in rows:
        trace, stats = row["trace"], row["stats"]
        errors = trace.error_norm
        if stats is None:
            plant_cells = ["-", "-", "-", "-", "-"]
        else:
            smallest = min(t for t in stats["min_tension_n"] if t is not None)
            plant_cells = [f"{smallest:.3g}", str(len(stats["slack_events"])),
                           f"{100 * max(stats['thrust_saturated_fraction']):.0f}%",
                           _cell(stats["kinematic_distance_max"], ".3g", "-"), "yes" if stats["feasible"] else "no"]
        gains = [g for g in trace.gain_per_s if g is not None]
        period = trace.period_s
        applied = (f"{gains[0] * period:.3g}" if len(set(gains)) <= 1 else
                   f"{min(gains) * period:.3g}-{max(gains) * period:.3g}") if gains else "-"
        lines.append(f"| {row['scenario']} | {row['plant']} | {row['strategy']} | {applied} | {errors[-1]:.3g} | "
                     f"{_cell(trace.time_to_error_s(), '.2f')} | {_cell(row.get('bound_s'), '.2f', '-')} | "
                     + " | ".join(plant_cells) + " |")
    return "\n".join(lines)


def rate_table(default: dict, stiff: dict) -> str:
    lines = ["| w_n (rad/s) | kT = 1: table 2.5 | default cables | stiff cables | kT = 0.25: table 2.5 | default cables "
             "| stiff cables |", "|" + "---|" * 7]
    for w_n in BANDWIDTHS_RAD_S:
        (t1, t25), (d1, d25), (s1, s25) = LINEAR_TABLE[w_n], default[w_n], stiff[w_n]
        lines.append(f"| {w_n:g} | {t1:.3f} | {d1:.3f} | {s1:.3f} | {t25:.3f} | {d25:.3f} | {s25:.3f} |")
    return "\n".join(lines)


def figure(path: Path, rows: list[dict]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = sorted({row["scenario"] for row in rows}, reverse=True)
    fig, axes = plt.subplots(1, len(names), figsize=(13, 4.8), sharey=True)
    styles = {"offline": "-", "online": "--"}
    colours = dict(zip([label for label, _, _ in PLANTS], ["black", "tab:red", "tab:blue", "tab:green", "tab:purple"]))
    for ax, name in zip(np.atleast_1d(axes), names):
        for row in (r for r in rows if r["scenario"] == name):
            trace = row["trace"]
            ax.semilogy(trace.t_s, np.maximum(trace.error_norm, 1e-17), styles[row["strategy"]],
                        color=colours[row["plant"]], label=f"{row['plant']}, {row['strategy']}")
        ax.set(title=f"{name}: |e(0)| = {rows[0 if name == names[0] else -1]['trace'].error_norm[0]:.3g}",
               xlabel="t (s)", ylabel="|e(hT)|")
        ax.grid(True, which="both", alpha=0.3)
    np.atleast_1d(axes)[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


NETWORKS = ((0.0, 0.0), (3.0, 0.0), (0.0, 0.05), (3.0, 0.05))
SEEDS = (0, 1, 2)


def network_table(periods: int = 500) -> str:
    """The far scenario on the default dynamic plant under latency (+- 1 ms jitter when on)
    and loss, both strategies: the median over :data:`SEEDS` of t(|e| < 1e-6), and the worst
    slack and saturation."""
    base = scenarios.with_overrides(scenarios.load(SCENARIO_DIR / "paper-far-online.toml"),
                                    {"control": {"periods": periods}, "plant": {"model": "dynamic"}})
    lines = ["| latency ms | loss | offline t(\\|e\\|<1e-6) s (median of 3 seeds) | online t s | slack events (all runs) "
             "| thrust saturated (worst) | min tension N |", "|" + "---|" * 7]
    for latency, loss in NETWORKS:
        times, slack, saturated, tension = {"offline": [], "online": []}, 0, 0.0, float("inf")
        for seed in SEEDS:
            scenario = scenarios.with_overrides(base, {"network": {"latency_ms": latency, "jitter_ms": 1.0 if latency else 0.0,
                                                                   "loss": loss, "seed": seed}})
            gain = build.design_gain(scenario).gain_per_s
            for strategy in ("offline", "online"):
                trace, runners = simulate.simulate_sampled(scenario, strategy, gain)
                stats = runners["plant"].behaviour.stats()["dynamic"]
                times[strategy].append(trace.time_to_error_s() if trace.time_to_error_s() is not None else float("inf"))
                slack += len(stats["slack_events"])
                saturated = max(saturated, max(stats["thrust_saturated_fraction"]))
                tension = min(tension, min(t for t in stats["min_tension_n"] if t is not None))
            if latency == 0.0 and loss == 0.0:
                break  # no randomness: one seed is every seed
        lines.append(f"| {latency:g} | {loss:g} | {np.median(times['offline']):.2f} | {np.median(times['online']):.2f} | "
                     f"{slack} | {100 * saturated:.0f}% | {tension:.3g} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m skytow.results.dynamics_study")
    parser.add_argument("--out", default="runs/dynamics", help="where the figure goes")
    parser.add_argument("--only", choices=("paper", "design", "saturation", "network"), help="one table only")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    if args.only in (None, "design"):
        print(design_table(), "\n")
    if args.only in (None, "saturation"):
        print(saturation_runs(), "\n")
    if args.only in (None, "network"):
        print(network_table(), "\n")
    if args.only in (None, "paper"):
        rows = paper_runs()
        print(paper_table(rows))
        walls = ", ".join(f"{row['wall_s']:.2f}" for row in rows)
        print(f"\n(wall time per run, s: {walls})\n")
        print(f"wrote {figure(out / 'dynamic-vs-kinematic.png', rows)}")
    print(f"in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
