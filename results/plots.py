"""Plots (PNG): the paper's Fig. 4 and Fig. 5, and the comparison plot of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from skytow.agents.gain import rho, tau_o_bar, tau_s_bar  # noqa: E402
from skytow.transport import strategy as strategies  # noqa: E402

# The unsampled reference's style; a sampled strategy's is its registry entry's (transport.strategy).
CONTINUOUS_STYLE = {"color": "tab:gray", "marker": None, "label": "continuous time (8)",
                    "tracking_label": "continuous"}


def strategy_style(strategy: str) -> dict:
    """``color``, ``marker``, ``label`` and ``tracking_label`` of ``strategy``'s traces."""
    if strategy == "continuous":
        return CONTINUOUS_STYLE
    spec = strategies.get(strategy)
    return {"color": spec.color, "marker": spec.marker, "label": spec.label or strategy,
            "tracking_label": spec.tracking_label or strategy}
# |e| is plotted down to about float64 resolution of q; below it the curve is rounding noise.
ERROR_FLOOR = 1e-16


def figure_4(path: Path, *, mu_max: float = 3.0, mu_marks: Mapping[str, float] | None = None) -> Path:
    """Fig. 4: ``tau_s_bar`` (21), ``tau_o_bar`` (25) and ``rho`` (26) against ``mu``."""
    mu = np.linspace(0.0, mu_max, 1201)
    fig, ax = plt.subplots(figsize=(7, 4.2), layout="constrained")
    ax.plot(mu, [tau_s_bar(m) for m in mu], label=r"$\bar\tau_s(\mu)$ (21): $g < 1$ on $(0, \bar\tau_s)$")
    ax.plot(mu, [tau_o_bar(m) for m in mu], label=r"$\bar\tau_o(\mu)$ (25): minimiser of $g$")
    ax.plot(mu, [rho(m) for m in mu], label=r"$\rho(\mu)$ (26): contraction rate")
    for name, value in (mu_marks or {}).items():
        ax.axvline(value, color="0.5", linestyle=":", linewidth=1)
        ax.annotate(name, (value, 0.04), rotation=90, va="bottom", ha="right", fontsize=8, color="0.3")
    ax.axvline(0.5, color="0.8", linewidth=0.8)
    ax.axvline(1.0, color="0.8", linewidth=0.8)
    ax.set(xlabel=r"$\mu$ (dimensionless)", ylabel=r"$\tau$ (dimensionless) and $\rho$",
           title="Fig. 4: stability time, optimal time and rate of the offline gain", ylim=(0, 2.05), xlim=(0, mu_max))
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def error_panel(ax, traces: Sequence, title: str) -> None:
    for trace in traces:
        style = strategy_style(trace.strategy)
        error = np.maximum(np.asarray(trace.error_norm), ERROR_FLOOR)
        ax.semilogy(trace.t_s, error, color=style["color"], marker=style["marker"], markersize=3,
                    linewidth=1.2, label=style["label"])
    ax.axhline(1e-6, color="0.6", linestyle="--", linewidth=0.8, label="|e| = 1e-6")
    ax.set(xlabel="t (s)", ylabel="|e(hT)| (rad and m, as in the paper)", title=title, ylim=(ERROR_FLOOR / 2, 2))
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)


def figure_5(path: Path, panels: Sequence[tuple[str, Sequence]]) -> Path:
    """Fig. 5: ``|e|`` against time, log scale, offline against online, one panel per
    initial condition (``panels`` is a list of ``(title, traces)``)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 4.4), layout="constrained", squeeze=False)
    for ax, (title, traces) in zip(axes[0], panels):
        error_panel(ax, traces, title)
    fig.suptitle("Fig. 5: sampled local planner, offline (22) against online (23), T = 10 ms")
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


def tracking_error(path: Path, panels: Sequence[tuple[str, Sequence]]) -> Path:
    """Tracking along a path: ``|q(t_h) - q^d(t_h)|`` against time (log scale) and the load's
    (x, y) against the reference's, one row per ``(title, traces)``."""
    fig, axes = plt.subplots(len(panels), 2, figsize=(12, 4.2 * len(panels)), layout="constrained", squeeze=False)
    for (ax_error, ax_path), (title, traces) in zip(axes, panels):
        for trace in traces:
            style = strategy_style(trace.strategy)
            error = np.maximum(np.asarray(trace.tracking_error), ERROR_FLOOR)
            ax_error.semilogy(trace.t_s, error, color=style["color"], linewidth=1.2,
                              label=style["tracking_label"])
            q = np.asarray(trace.q)
            ax_path.plot(q[:, 3], q[:, 4], color=style["color"], linewidth=1.2, label=f"load, {trace.strategy}")
        reference = np.asarray(traces[0].reference)
        ax_path.plot(reference[:, 3], reference[:, 4], color="k", linestyle="--", linewidth=1, label="reference q^d")
        ax_error.set(xlabel="t (s)", ylabel="|q(hT) - q^d(hT)| (rad and m)", title=f"{title}: tracking error",
                     ylim=(ERROR_FLOOR / 2, None))
        ax_error.grid(alpha=0.3, which="both")
        ax_error.legend(fontsize=8)
        ax_path.set(xlabel="load x (m)", ylabel="load y (m)", title=f"{title}: the load's path", aspect="equal")
        ax_path.grid(alpha=0.3)
        ax_path.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# The 3D path plot draws z at least this fraction of the horizontal extent (a lift of 0.3 m
# over a few metres would be a flat line at equal scale); the z label says so.
PATH_Z_MIN_SHARE = 0.35


def path_3d(path: Path, title: str, traces: Sequence) -> Path:
    """The path in 3D, one panel per strategy: the reference centroid ``q^d(t_h)[3:6]``
    (dashed, black) and the load's real centroid ``q(t_h)[3:6]``, start and end marked."""
    fig = plt.figure(figsize=(6.5 * len(traces), 6.0), layout="constrained")
    reference = np.asarray(traces[0].reference)[:, 3:6]
    everything = np.vstack([reference] + [np.asarray(t.q)[:, 3:6] for t in traces])
    extent = np.maximum(np.ptp(everything, axis=0), 0.05)
    extent[2] = max(extent[2], PATH_Z_MIN_SHARE * extent[:2].max())
    for index, trace in enumerate(traces):
        ax = fig.add_subplot(1, len(traces), index + 1, projection="3d")
        style = strategy_style(trace.strategy)
        centroid = np.asarray(trace.q)[:, 3:6]
        ax.plot(*centroid.T, color=style["color"], linewidth=2.4, alpha=0.8, label=f"load centroid q, {trace.strategy}")
        ax.plot(*reference.T, color="k", linestyle="--", linewidth=1.0, label="reference centroid q^d")
        ax.scatter(*reference[0], color="tab:green", s=30, label="start q^d(0)")
        ax.scatter(*reference[-1], color="tab:purple", s=30, label="end q^d(NT)")
        ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title=f"{title}: {trace.strategy}")
        ax.set_box_aspect(extent)
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle(f"{title}: the load's path in 3D, reference against real, per strategy (z stretched)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
