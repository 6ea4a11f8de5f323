"""The node-set seam of a bus run (orchestrator/nodeset.py): a launched node goes where its
Placement says; external nodes are never started; each kind says where its output is."""

from __future__ import annotations

from pathlib import Path

import pytest

from skytow.orchestrator.launch import PartSpec
from skytow.orchestrator.nodeset import ExternalNodes, LocalNodes, Placement


class _Group:
    def __init__(self):
        self.specs = []

    def start(self, spec):
        self.specs.append(spec)


def _spec(name: str) -> PartSpec:
    return PartSpec(name, part="p", scenario_path=Path("s.json"), strategy="offline", clock="wall",
                    connect="tcp/127.0.0.1:7000", gain_per_s=25.0)


def test_a_placed_node_gets_its_wrapper_and_endpoint_and_the_others_the_runs():
    nodes = LocalNodes(placement={"sensor": Placement(wrapper=("ip", "netns", "exec", "ns"),
                                                      connect="tcp/10.0.0.1:7447")})
    group = _Group()
    nodes.start(group, _spec("sensor"))
    nodes.start(group, _spec("plant"))
    sensor, plant = group.specs
    assert (sensor.wrapper, sensor.connect) == (("ip", "netns", "exec", "ns"), "tcp/10.0.0.1:7447")
    assert (plant.wrapper, plant.connect) == ((), "tcp/127.0.0.1:7000")
    # A placement with no endpoint keeps the run's.
    LocalNodes(placement={"plant": Placement(wrapper=("nice",))}).start(group, _spec("plant"))
    assert (group.specs[-1].wrapper, group.specs[-1].connect) == (("nice",), "tcp/127.0.0.1:7000")


def test_external_nodes_are_joined_through_the_router_never_started():
    nodes = ExternalNodes("tcp/router:7447", lambda: {"agent-2"})
    assert nodes.endpoint() == nodes.listen == "tcp/router:7447" and not nodes.launches
    assert nodes.gone() == {"agent-2"}
    with pytest.raises(RuntimeError, match="node plant is external: the run does not start it"):
        nodes.start(_Group(), _spec("plant"))
    assert nodes.logs_text(Path("/x"), ["plant", "sensor"]) == "see their services' output (docker compose logs plant sensor)"
    local = LocalNodes(listen="tcp/127.0.0.1:9")
    assert local.endpoint() == "tcp/127.0.0.1:9" and local.launches and local.gone() == set()
    assert LocalNodes().endpoint().startswith("tcp/127.0.0.1:")  # a free loopback port
    assert local.logs_text(Path("/x"), ["plant"]) == "see their logs in /x"
