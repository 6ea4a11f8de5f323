"""The camera's study (issue 25, docs/systems.md): the non-square system's convergence, its slack
cables and the inconsistency of the four lengths, against the period T and the step k T.

    python -m skytow.results.systems_study [SCENARIO]   (default scenarios/camera4-far.toml)
    python -m skytow.results.systems_study --figures [DIR]   (Fig. 5 of cdpr6 and camera4; default runs/figures)

Each row is one in-process simulation (``system.simulate``: the node objects of a run, in sim
time) of the scenario with ``[control] period_s = T`` and the offline gain from ``mu`` (so
``k T = tau_o_bar(mu)``), or the online gain; the slack is ``p_i - h_i(q)`` at the samples
(``results.report.slack_summary``).
"""

from __future__ import annotations

import sys

from skytow.agents.gain import offline_gain_per_s
from skytow.results import report
from skytow.system import build, simulate
from skytow.system.scenario import SCENARIO_DIR, load, with_overrides

PERIODS_S = (0.005, 0.01, 0.02, 0.05)
MUS = (0.2, 0.8917, 2.0)


def rows(path=SCENARIO_DIR / "camera4-far.toml"):
    base = load(path)
    model = build.model_for(base)
    out = []
    for strategy, mu in [("offline", mu) for mu in MUS] + [("online", None)]:
        for period in PERIODS_S:
            scenario = with_overrides(base, {"control": {"period_s": period, "mu": mu if mu is not None else 1.0}})
            gain = offline_gain_per_s(mu, period) if mu is not None else 0.0
            trace, _ = simulate.simulate_sampled(scenario, strategy, gain)
            slack = report.slack_summary(model, trace.q, trace.p, trace.t_s)
            out.append({"strategy": strategy, "mu": mu, "period_s": period, "kT": None if mu is None else gain * period,
                        "e0": trace.error_norm[0], "final": trace.error_norm[-1], "t_converged_s": trace.time_to_error_s(),
                        "slack_intervals": len(slack["slack_events"]), "slack_max_m": slack["inconsistency_max_m"],
                        "slack_final_m": slack["inconsistency_final_m"],
                        "slack_cables": sorted({c for c, *_ in slack["slack_events"]})})
    return out


def figures(out_dir) -> list:
    """Fig. 5 for the two new systems (near and far, offline against online), in ``out_dir``:
    ``fig5-cdpr6.png`` and ``fig5-camera4.png`` (docs/systems.md)."""
    from pathlib import Path

    from skytow.results import plots

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for kind in ("cdpr6", "camera4"):
        panels = []
        for where in ("near", "far"):
            scenario = load(SCENARIO_DIR / f"{kind}-{where}.toml")
            design = build.design_gain(scenario)
            traces = [simulate.simulate_sampled(scenario, strategy, design.gain_per_s)[0] for strategy in ("offline", "online")]
            panels.append((f"{kind}-{where}: |e(0)| = {traces[0].error_norm[0]:.3g}, mu_hat = {design.mu:.3g}", traces))
        written.append(plots.figure_5(out_dir / f"fig5-{kind}.png", panels))
    return written


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--figures"]:
        for path in figures(argv[1] if len(argv) > 1 else "runs/figures"):
            print(f"wrote {path}")
        return 0
    table = rows(*argv[:1]) if argv else rows()
    print("strategy  mu      kT     T (s)  |e(0)| m  final |e|  t(|e|<1e-6)  slack intervals (cables)  max slack m  final slack m")
    for r in table:
        kt = "k_h T" if r["kT"] is None else f"{r['kT']:.3f}"
        mu = "-" if r["mu"] is None else f"{r['mu']:.4g}"
        t = "never" if r["t_converged_s"] is None else f"{r['t_converged_s']:.3f} s"
        cables = ",".join(map(str, r["slack_cables"])) or "-"
        print(f"{r['strategy']:<8}  {mu:<6}  {kt:<5}  {r['period_s']:<5}  {r['e0']:<8.3f}  {r['final']:<9.3g}  {t:<11}  "
              f"{r['slack_intervals']} ({cables}){'':<17}  {r['slack_max_m']:<11.4g}  {r['slack_final_m']:.4g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
