"""Shared harness of the fault, partition, hostile-input and access tests: a scenario with a
fixed offline gain (no mu estimate), an in-process orchestrator (:class:`BusRun`) over real
node processes, and a tap on what it records from the bus (the plant's truth, commands)."""

from __future__ import annotations

import os
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np

from system import build, scenario as scenarios
from orchestrator.run import BusRun, Fault, StrategyResult
from transport.codec import CodecError, decode
from transport.session import free_tcp_port, loopback_endpoint

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
# mu_hat of the far scenario's ball (skytow run estimates 1.983): fixed here to skip (19).
MU = 1.983
PERIOD_S = 0.01


def scenario_file(tmp_path: Path, **control) -> tuple[scenarios.Scenario, Path]:
    """The far scenario with ``mu`` fixed and ``[control]`` overrides, written as JSON."""
    clock = control.pop("clock", "sim")
    scenario = scenarios.with_overrides(scenarios.load(FAR), {"control": {"mu": MU, **control}, "run": {"clock": clock}})
    tmp_path.mkdir(parents=True, exist_ok=True)
    path = tmp_path / "scenario.json"
    path.write_text(scenario.to_json())
    return scenario, path


class Tap:
    """What the orchestrator recorded from the bus, message by message."""

    def __init__(self) -> None:
        self.truth: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # h -> (t_s, q, u)
        self.measurements: list[float] = []  # t_sample_s of each measurement seen
        self.commands: dict[int, list[tuple[float, np.ndarray, float]]] = defaultdict(list)  # robot -> (t_s, u, gain)
        self.lock = threading.Lock()

    def receive(self, stream: str, data: bytes) -> None:
        try:
            message = decode(data)
        except CodecError:
            return
        body = message.body
        with self.lock:
            if stream == "truth":
                self.truth.setdefault(int(body["h"]), (message.t_s, np.array(body["q"]), np.array(body["u"])))
            elif stream == "measurement":
                self.measurements.append(float(body["t_sample_s"]))
            elif stream.startswith("command/robot/"):
                self.commands[int(body["robot"])].append((message.t_s, np.array(body["u"]), float(body["gain_per_s"])))

    def samples(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        with self.lock:
            return [self.truth[h] for h in sorted(self.truth)]


def bus_run(tmp_path: Path, strategy: str = "offline", *, faults=(), gain_per_s: float | None = None,
            scenario=None, scenario_path=None, **kwargs) -> tuple[BusRun, Tap]:
    """A :class:`BusRun` listening on a free loopback port, with a :class:`Tap` on its recorder."""
    if scenario is None:
        scenario, scenario_path = scenario_file(tmp_path)
    gain = build.design_gain(scenario).gain_per_s if gain_per_s is None else gain_per_s
    bus = BusRun(scenario, strategy, gain_per_s=gain, clock=scenario.run.clock,
                 run_id=f"t{os.getpid()}-{tmp_path.name[-24:]}-{strategy}".replace("_", "-"),
                 scenario_path=scenario_path, log_dir=tmp_path / "logs" / strategy,
                 listen=kwargs.pop("listen", None) or loopback_endpoint(free_tcp_port()),
                 faults=[Fault.parse(f) if isinstance(f, str) else f for f in faults], **kwargs)
    tap = Tap()
    original = bus.recorder.receive

    def receive(stream: str, data: bytes) -> None:
        tap.receive(stream, data)
        original(stream, data)

    bus.recorder.receive = receive
    return bus, tap


def assert_no_process_left(result: StrategyResult) -> None:
    """Every pid the orchestrator started is gone (reaped, not a zombie, not running)."""
    pids = [pid for pids in result.pids.values() for pid in pids]
    assert pids, "the run started no process"
    alive = [pid for pid in pids if Path(f"/proc/{pid}").exists()
             and "nodes.main" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")]
    assert not alive, f"node processes left behind: {alive}"


def last_moving_s(samples, robot: int) -> float | None:
    """The last truth instant at which robot ``robot`` (1..3) had a non-zero velocity."""
    moving = [t for t, _, u in samples if np.any(u[3 * robot - 3: 3 * robot])]
    return max(moving) if moving else None
