"""The strategies a sampled run can use, by name: what each needs and how it is drawn.

A strategy is one :class:`Strategy`, :func:`register`-ed: the nodes it needs beyond those
every run has (the plant, the sensor, the agents; the online strategy needs the planner),
the wireless hops between a sample and its command (the loop delay the analyses use), whether
the agents relay a planner's commands or compute their own, the law factories, and the style
its traces are drawn in (the plots, the Rerun recording). The stream graph
(:mod:`transport.graph`), the wiring and the analyses (:mod:`system.build`), the reports and
the plots (:mod:`results`), the node process and the CLI's choices read it from here.

Only data lives here (this layer knows no scenario). A law factory is a callable the layers
above call: ``agent_law(scenario, model, gain_per_s, robot)`` or ``planner_law(scenario,
model)``, returning a law of :mod:`agents.laws`; None takes :mod:`system.build`'s (the
paper's regulation law, or with a path its tracking or waypoint law).

A new strategy is one module that calls :func:`register`. Named in ``$SKYTOW_STRATEGIES``
(module names, comma-separated), the modules are imported the first time a name is looked
up, so the CLI, ``skytow run`` and every node process it starts (they inherit the
environment) know the same strategies.
"""

from __future__ import annotations

import importlib
import os
from dataclasses import dataclass
from typing import Callable

MODULES_ENV = "SKYTOW_STRATEGIES"


@dataclass(frozen=True)
class Strategy:
    name: str
    # Nodes beyond those every run has (plant, sensor, agents), by their graph names.
    needs: tuple[str, ...] = ()
    # Wireless hops between a sample and the command it causes, and what they carry.
    loop_hops: int = 1
    hops_text: str = "measurement"
    # True: the agents apply the planner's command for their robot; False: their own law's.
    relay: bool = False
    agent_law: Callable | None = None
    planner_law: Callable | None = None
    # How its traces are drawn: matplotlib colour and marker, the legends, the Rerun colour.
    color: str = "tab:gray"
    marker: str | None = "o"
    label: str = ""
    tracking_label: str = ""
    rgb: tuple[int, int, int] = (128, 128, 128)

    def __post_init__(self) -> None:
        if not self.name or not all(c.isalnum() or c in "-_" for c in self.name):
            raise ValueError(f"strategy name: expected letters, digits, '-' or '_', got {self.name!r}")
        if self.name in ("both", "continuous"):
            raise ValueError(f"strategy name: {self.name!r} is taken (a CLI choice / the unsampled reference)")
        if self.loop_hops < 1:
            raise ValueError(f"strategy {self.name}: loop_hops: expected at least 1, got {self.loop_hops!r}")
        if self.relay and not self.needs:
            raise ValueError(f"strategy {self.name}: agents that relay need a node to relay (needs = ())")


_REGISTRY: dict[str, Strategy] = {}
_loaded = False


def register(strategy: Strategy, *, replace: bool = False) -> Strategy:
    """Add ``strategy`` (a name taken is refused unless ``replace``); returns it."""
    if strategy.name in _REGISTRY and not replace:
        raise ValueError(f"strategy {strategy.name!r} is registered already")
    _REGISTRY[strategy.name] = strategy
    return strategy


def unregister(name: str) -> None:
    """Take a registered strategy out (a test's toy one); the paper's two stay."""
    if name in PAPER:
        raise ValueError(f"strategy {name!r} is the paper's: it cannot be taken out")
    _REGISTRY.pop(name, None)


def _load_modules() -> None:
    global _loaded
    if _loaded:
        return
    _loaded = True
    for module in filter(None, (part.strip() for part in os.environ.get(MODULES_ENV, "").split(","))):
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ValueError(f"${MODULES_ENV}: cannot import strategy module {module!r} ({error})") from None


def names() -> tuple[str, ...]:
    """Every registered strategy's name, the paper's two first."""
    _load_modules()
    return tuple(_REGISTRY)


def get(name: str) -> Strategy:
    _load_modules()
    try:
        return _REGISTRY[name]
    except KeyError:
        raise ValueError(f"strategy: a run needs one of {', '.join(_REGISTRY)}, got {name!r}") from None


def choice_text() -> str:
    """``'offline' or 'online'`` (every registered name, quoted)."""
    return " or ".join(repr(name) for name in names())


OFFLINE = register(Strategy(
    "offline", loop_hops=1, hops_text="measurement",
    color="tab:blue", marker="o", label="offline, k* = tau_o_bar(mu_hat)/T (22)",
    tracking_label="offline: secant feedforward + k* feedback", rgb=(31, 119, 180)))
ONLINE = register(Strategy(
    "online", needs=("planner",), loop_hops=2, hops_text="measurement + command", relay=True,
    color="tab:red", marker="s", label="online, k_h = tau_o(e_h)/T (23)",
    tracking_label="online: comparator k_h = argmin |e_h+1(k)|", rgb=(214, 39, 40)))
PAPER = (OFFLINE.name, ONLINE.name)
