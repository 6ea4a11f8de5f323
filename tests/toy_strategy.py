"""A toy strategy, whole in this one module: the offline strategy's nodes and loop, each agent
running the regulation law (11) at half the offline gain, drawn in green. Registered on import;
``SKYTOW_STRATEGIES=toy_strategy`` (with this folder on ``PYTHONPATH``) makes the CLI and the
node processes know it too."""

from __future__ import annotations

from skytow.agents.laws import OfflineAgentLaw
from skytow.transport.strategy import Strategy, register

NAME = "toy-half"
GAIN_FRACTION = 0.5


def half_gain_law(scenario, model, gain_per_s: float, robot: int) -> OfflineAgentLaw:
    return OfflineAgentLaw(model, scenario.q_ref, GAIN_FRACTION * gain_per_s, robot)


TOY = register(Strategy(NAME, loop_hops=1, hops_text="measurement", agent_law=half_gain_law,
                        color="tab:green", marker="^", label="toy: half the offline gain",
                        tracking_label="toy: half the offline gain", rgb=(44, 160, 44)), replace=True)
