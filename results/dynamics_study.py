"""The kinematic plant against the dynamic one (SCIENCE-NEXT 2.7): the paper's two scenarios,
offline and online, on each plant, and the small-error decay per period against the inner
loop's bandwidth. ``python -m results.dynamics_study --out DIR`` prints both tables
(markdown) and writes ``dynamic-vs-kinematic.png``; every number comes from
:func:`system.simulate.simulate_sampled` runs, the same node objects as ``skytow run``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from system import build, simulate
from system import scenario as scenarios

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
PLANTS = (("kinematic", {"model": "kinematic"}),
          ("dynamic, w_n = 20 rad/s", {"model": "dynamic", "inner_loop_rad_s": 20.0}),
          ("dynamic, w_n = 200 rad/s", {"model": "dynamic", "inner_loop_rad_s": 200.0}),
          ("dynamic, w_n = 200 rad/s, unlimited thrust",
           {"model": "dynamic", "inner_loop_rad_s": 200.0, "thrust_max_n": 1e6, "thrust_min_z_n": -1e6}),
          ("dynamic, w_n = 20 rad/s, speed cut to 1 m/s",
           {"model": "dynamic", "inner_loop_rad_s": 20.0, "speed_max_m_s": 1.0}))
BANDWIDTHS_RAD_S = (5.0, 20.0, 50.0, 100.0, 200.0, 1000.0)
# SCIENCE-NEXT 2.5: the scalar linearised loop's decay per period at kT = 1 and kT = 0.25.
LINEAR_TABLE = {5.0: (0.988, 0.976), 20.0: (0.950, 0.914), 50.0: (0.876, 0.833), 100.0: (0.758, 0.777),
                200.0: (0.553, 0.755), 1000.0: (0.036, 0.750)}
# The inner loop before issue 23: the measured cable forces through the observer as the
# feedforward, no setpoint shaping, the 1e-4 m damper ramp, the thrust clipped per axis.
OLD_INNER_LOOP = {"tension_feedforward": "observer", "accel_max_m_s2": 0.0, "damping_ramp_m": 1e-4,
                  "thrust_saturation": "box"}
STIFF_CABLES = {**OLD_INNER_LOOP, "cable_stiffness_n_per_m": 1e6, "cable_damping_n_s_per_m": 200.0,
                "damping_ramp_m": 1e-7, "tension_observer_rad_s": 0.0}


def paper_runs(periods: int = 60) -> list[dict]:
    rows = []
    for name in ("paper-near-online", "paper-far-online"):
        base = scenarios.with_overrides(scenarios.load(SCENARIO_DIR / f"{name}.toml"), {"control": {"periods": periods}})
        gain = build.design_gain(base).gain_per_s
        for label, plant in PLANTS:
            scenario = scenarios.with_overrides(base, {"plant": plant})
            for strategy in ("offline", "online"):
                start = time.perf_counter()
                trace, runners = simulate.simulate_sampled(scenario, strategy, gain)
                stats = runners["plant"].behaviour.stats().get("dynamic")
                rows.append({"scenario": name, "plant": label, "strategy": strategy, "trace": trace, "stats": stats,
                             "wall_s": time.perf_counter() - start})
    return rows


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
    from plant import dynamic
    from plant.dynamic_plant import DynamicParams, configuration, rest_state
    from plant.model import FlyCrane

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
    lines = ["| scenario | plant | strategy | final \\|e\\| | max \\|e\\| | t(\\|e\\|<1e-6) | min tension N | slack events "
             "| thrust saturated | max \\|q - q_kin\\| | feasible |", "|" + "---|" * 11]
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
        lines.append(f"| {row['scenario']} | {row['plant']} | {row['strategy']} | {errors[-1]:.3g} | {max(errors):.3g} | "
                     f"{_cell(trace.time_to_error_s(), '.2f')} | " + " | ".join(plant_cells) + " |")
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
    colours = dict(zip([label for label, _ in PLANTS], ["black", "tab:red", "tab:blue", "tab:green", "tab:purple"]))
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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m results.dynamics_study")
    parser.add_argument("--out", default="runs/dynamics", help="where the figure goes")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    rows = paper_runs()
    print(paper_table(rows))
    walls = ", ".join(f"{row['wall_s']:.2f}" for row in rows)
    print(f"\n(wall time per run, s: {walls})\n")
    print(rate_table(rate_runs({}), rate_runs(STIFF_CABLES)))
    print()
    print(map_table(map_rates({}), map_rates({"tension_observer_rad_s": 0.0}), map_rates(STIFF_CABLES)))
    print()
    print(bandwidth_sweep())
    print(f"\nwrote {figure(out / 'dynamic-vs-kinematic.png', rows)} in {time.perf_counter() - start:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
