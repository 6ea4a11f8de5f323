"""A sweep's heatmaps (matplotlib, imported only when drawn): final ``|e|`` and the time to
``|e| < 1e-6`` over latency x loss, one PNG per (strategy, loss model, hold, compensation)."""

from __future__ import annotations

import math
from pathlib import Path

from skytow.results.sweep_report import _error, _fraction, _seconds, _worst, cell_stats, in_block


def heatmaps(sweep_dir: Path, rows: list[dict], axes, *, title: str) -> list[Path]:
    """One PNG per (strategy, loss model, hold, compensation), colour scales shared so they compare."""
    ok = [r for r in rows if r["status"] == "ok"]
    if not any(r["status"] != "failed" for r in rows):
        return []
    finals = [r["final_error"] for r in ok] or [1e-16, 1.0]
    error_range = (max(min(finals), 1e-16), max(max(finals), 1e-15))
    times = [r["time_to_1e-6_s"] for r in ok if r["time_to_1e-6_s"] is not None]
    time_range = (min(times, default=0.0), max(times, default=1.0))
    paths = []
    for strategy in axes.strategies:
        for model, hold, compensation in axes.blocks():
            block = [r for r in rows if r["strategy"] == strategy and in_block(r, (model, hold, compensation))]
            suffix, label = ("", "") if compensation == "none" else (f"-{compensation}", f", compensation {compensation}")
            path = sweep_dir / f"heatmap-{strategy}-{model}-hold-{hold}{suffix}.png"
            _heatmap(path, block, axes, error_range=error_range, time_range=time_range,
                     title=f"{title}: {strategy}, {model} loss, hold = {hold}{label}")
            paths.append(path)
    return paths


def _grid_values(block: list[dict], axes):
    import numpy as np

    final = np.full((len(axes.latencies_ms), len(axes.losses)), np.nan)
    reach = np.full_like(final, np.nan)
    words = np.full(final.shape, "failed", dtype=object)  # what each cell says, panel by panel
    times = np.full(final.shape, "failed", dtype=object)
    for i, latency in enumerate(axes.latencies_ms):
        for j, loss in enumerate(axes.losses):
            cell = [r for r in block if r["latency_ms"] == latency and r["loss"] == loss]
            if not cell or any(r["status"] == "failed" for r in cell):
                continue
            if len(cell) > 1:
                _median_values(cell_stats(cell), (i, j), final, reach, words, times)
                continue
            worst = _worst(cell)
            if worst["status"] == "diverged":
                words[i, j] = times[i, j] = f"diverged\nafter {worst['diverged_after_s']:.2f} s"
                continue
            final[i, j] = max(worst["final_error"], 1e-16)
            words[i, j] = f"{final[i, j]:.1e}"
            if worst["time_to_1e-6_s"] is None:
                times[i, j] = "never"
            else:
                reach[i, j] = worst["time_to_1e-6_s"]
                times[i, j] = f"{reach[i, j]:.2f} s"
    return final, reach, words, times


# Inches of heatmap per latency row: one seed's one line, or a median with its IQR.
HEATMAP_ROW_IN, HEATMAP_SEEDS_ROW_IN = 0.9, 1.3


def _median_values(stats: dict, at: tuple[int, int], final, reach, words, times) -> None:
    """One cell of the heatmaps over several seeds: the medians, coloured; the IQR and how many
    seeds converged (final ``|e| < 1e-6``) written under them."""
    runs = stats["runs"]
    converged = f"{_fraction(stats['converged_fraction'], runs)} converged"
    if stats["final_median"] is None:
        words[at] = times[at] = f"diverged\n({_fraction(stats['diverged_fraction'], runs)})"
        return
    final[at] = max(stats["final_median"], 1e-16)
    words[at] = f"{final[at]:.1e}\n[{_error(stats['final_q25'])},\n{_error(stats['final_q75'])}]"
    if stats["time_median_s"] is None:
        times[at] = f"never\n{converged}"
    else:
        reach[at] = stats["time_median_s"]
        times[at] = (f"{reach[at]:.2f} s [{stats['time_q25_s']:.2f},\n{_seconds(stats['time_q75_s'])}]"
                     f"\n{converged}")


def _heatmap(path: Path, block: list[dict], axes, *, error_range, time_range, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm, Normalize

    final, reach, words, times = _grid_values(block, axes)
    seeds = len(axes.seeds)
    row_in = HEATMAP_ROW_IN if seeds == 1 else HEATMAP_SEEDS_ROW_IN  # room for the IQR under the median
    fig, panels = plt.subplots(1, 2, figsize=(11.5, row_in * len(axes.latencies_ms) + 2.6), layout="constrained")
    error_norm = LogNorm(*error_range)
    time_norm = Normalize(*time_range) if time_range[1] > time_range[0] else Normalize(time_range[0] - 0.01,
                                                                                         time_range[1] + 0.01)
    worst = f", median of {seeds} seeds [IQR]" if seeds > 1 else ""
    specs = [
        (panels[0], final, error_norm, r"final $|e(NT)|$ (rad and m)", r"final $|e(NT)|$" + worst, words),
        (panels[1], reach, time_norm, r"time to $|e| < 10^{-6}$ (s)",
         r"time to $|e| < 10^{-6}$" + worst + r" (grey: never within $NT$)", times),
    ]
    for ax, values, norm, label, heading, text in specs:
        ax.set_facecolor("0.82")  # never, diverged (the load left the workspace) or failed: no colour
        image = ax.imshow(values, norm=norm, cmap="viridis", origin="lower", aspect="auto")
        fig.colorbar(image, ax=ax, label=label)
        for i in range(values.shape[0]):
            for j in range(values.shape[1]):
                colour = "black" if math.isnan(values[i, j]) or norm(values[i, j]) > 0.6 else "white"
                ax.text(j, i, text[i, j], ha="center", va="center", fontsize=9 if seeds == 1 else 8, color=colour)
        ax.set_xticks(range(len(axes.losses)), [f"{p:g}" for p in axes.losses])
        ax.set_yticks(range(len(axes.latencies_ms)), [f"{x:g}" for x in axes.latencies_ms])
        ax.set(xlabel="loss probability (per message, stationary rate)", ylabel="latency per wireless hop (ms)",
               title=heading)
    fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=120)
    plt.close(fig)
