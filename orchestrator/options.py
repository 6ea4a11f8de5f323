"""What a run and a sweep share on the command line: how long, which plant, where the results
go and how they are shown (``--periods``, ``--period``, ``--plant``, ``--out``, ``--json``,
``--quiet``)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LengthAndOutput:
    """None: the scenario's own value."""

    periods: int | None = None
    period: float | None = None
    plant: str | None = None
    out: str = "runs"
    json: bool = False
    quiet: bool = False


# A command-line option -> the scenario key it overrides: the one mapping of flags onto a
# scenario's tables, for skytow run, sweep and simulate (each reads the flags it has).
FLAG_KEYS = {
    "latency_ms": ("network", "latency_ms"), "jitter_ms": ("network", "jitter_ms"),
    "jitter_dist": ("network", "jitter_dist"), "loss": ("network", "loss"), "loss_model": ("network", "loss_model"),
    "duplicate": ("network", "duplicate"), "seed": ("network", "seed"),
    "strategy": ("control", "strategy"), "periods": ("control", "periods"), "period": ("control", "period_s"),
    "hold": ("control", "hold"), "compensation": ("control", "compensation"),
    "delay_budget_ms": ("control", "delay_budget_ms"), "mu": ("control", "mu"), "radius": ("control", "radius"),
    "clock": ("run", "clock"), "plant": ("plant", "model"), "record_bus": ("record", "bus"),
}
# skytow run's: its --strategy picks the strategies to run, it sets no scenario key.
RUN_FLAGS = ("latency_ms", "jitter_ms", "jitter_dist", "loss", "loss_model", "duplicate", "seed", "periods", "period",
             "hold", "compensation", "delay_budget_ms", "clock", "plant", "record_bus")
# skytow sweep's (its network and control flags are the grid's axes, not overrides).
SWEEP_FLAGS = ("periods", "period", "plant")
SIMULATE_FLAGS = ("strategy", "periods", "period", "mu", "radius", "compensation", "delay_budget_ms", "latency_ms",
                  "loss", "seed", "plant")


def overrides_of(options, flags: tuple[str, ...]) -> dict[str, dict]:
    """The scenario overrides (table -> key -> value) of the ``flags`` given in ``options`` (an
    options object or parsed arguments): an option not given (None, or a switch left off) is
    the scenario's own value."""
    tables: dict[str, dict] = {}
    for name in flags:
        value = getattr(options, name, None)
        if value is None or value is False:
            continue
        table, key = FLAG_KEYS[name]
        tables.setdefault(table, {})[key] = value
    return tables
