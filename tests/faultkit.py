"""Shared harness of the fault, partition, hostile-input and access tests: a scenario with a
fixed offline gain (no mu estimate), an in-process orchestrator (:class:`BusRun`) over real
node processes, and a tap on what it records from the bus (the plant's truth, commands)."""

from __future__ import annotations

import os
import threading
from collections import defaultdict
from pathlib import Path

import numpy as np

from skytow.system import build, scenario as scenarios
from skytow.orchestrator.run import BusRun, Fault, LocalNodes, StrategyResult
from skytow.transport.codec import CodecError, decode
from skytow.transport.session import free_tcp_port, loopback_endpoint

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


def short_far_toml(name: str, periods: int, mu: float = MU, **tables: dict) -> str:
    """A short far-start scenario as TOML (``mu`` given: no estimate), with extra tables."""
    text = (f'[scenario]\nname = "{name}"\n[initial]\ne0 = [0.1, -0.08, 0.06, 0.05, -0.04, 0.03, 0.04, -0.03, 0.05]\n'
            f"[control]\nmu = {mu}\nperiods = {periods}\n")
    for table, values in tables.items():
        text += f"[{table}]\n" + "".join(f"{key} = {value!r}\n" for key, value in values.items())
    return text


class Tap:
    """What the orchestrator recorded from the bus, message by message. A truth is timed by its
    own instant on the plant's clock, ``t_h = h T`` (the scenarios here have no sampling
    jitter), not by when it was sent: in wall time a loaded plant sends the truth of ``t_h``
    late, and a test timed from the sends measured the load (issue 28)."""

    def __init__(self, period_s: float = PERIOD_S) -> None:
        self.period_s = period_s
        self.truth: dict[int, tuple[float, np.ndarray, np.ndarray]] = {}  # h -> (t_h, q, u)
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
                h = int(body["h"])
                self.truth.setdefault(h, (h * self.period_s, np.array(body["q"]), np.array(body["u"])))
            elif stream == "measurement":
                self.measurements.append(float(body["t_sample_s"]))
            elif stream.startswith("command/robot/"):
                self.commands[int(body["robot"])].append((message.t_s, np.array(body["u"]), float(body["gain_per_s"])))

    def samples(self) -> list[tuple[float, np.ndarray, np.ndarray]]:
        with self.lock:
            return [self.truth[h] for h in sorted(self.truth)]


def bus_run(tmp_path: Path, strategy: str = "offline", *, faults=(), gain_per_s: float | None = None,
            scenario=None, scenario_path=None, **kwargs) -> tuple[BusRun, Tap]:
    """A :class:`BusRun` listening on a free loopback port (unless ``nodes`` says otherwise), with a :class:`Tap` on what it
    records as the run goes (the messages it journals: the recorder reads them back at the end)."""
    if scenario is None:
        scenario, scenario_path = scenario_file(tmp_path)
    gain = build.design_gain(scenario).gain_per_s if gain_per_s is None else gain_per_s
    bus = BusRun(scenario, strategy, gain_per_s=gain, clock=scenario.run.clock,
                 run_id=f"t{os.getpid()}-{tmp_path.name[-24:]}-{strategy}".replace("_", "-"),
                 scenario_path=scenario_path, log_dir=tmp_path / "logs" / strategy,
                 nodes=kwargs.pop("nodes", None) or LocalNodes(listen=loopback_endpoint(free_tcp_port())),
                 faults=[Fault.parse(f) if isinstance(f, str) else f for f in faults], **kwargs)
    assert scenario.sensor.sampling_jitter_ms == 0.0, "the tap times a truth by h T"
    tap = Tap(scenario.control.period_s)
    original = bus.recorder.record

    def record(stream: str, data: bytes) -> None:
        tap.receive(stream, data)
        original(stream, data)

    bus.recorder.record = record
    return bus, tap


def execute_beside(bus: BusRun, work, *, enabled: bool, join_timeout_s: float) -> StrategyResult:
    """``bus.execute()`` with ``work(finished)`` in a thread beside it when ``enabled``;
    ``finished`` is set once the run is over, and the thread joined (bounded) before this returns."""
    finished = threading.Event()
    thread = threading.Thread(target=work, args=(finished,), daemon=True)
    if enabled:
        thread.start()
    try:
        return bus.execute()
    finally:
        finished.set()
        if enabled:
            thread.join(timeout=join_timeout_s)


def assert_no_process_left(result: StrategyResult) -> None:
    """Every pid the orchestrator started is gone (reaped, not a zombie, not running)."""
    pids = [pid for pids in result.pids.values() for pid in pids]
    assert pids, "the run started no process"
    alive = [pid for pid in pids if Path(f"/proc/{pid}").exists()
             and "nodes.main" in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")]
    assert not alive, f"node processes left behind: {alive}"


def applied_s(result: StrategyResult, robot: int) -> list[tuple[int, float]]:
    """``(h, instant)`` of each command the plant applied to robot ``robot`` (1..3), on the
    plant's own clock (``t_h`` plus the loop delay it recorded): load-proof, unlike the times
    the orchestrator saw the messages at."""
    delays = result.counters["plant"]["behaviour"]["loop_delay_s"][robot - 1]
    return [(int(h), h * PERIOD_S + delay) for h, delay in delays]


def last_moving_s(samples, robot: int) -> float | None:
    """The last truth instant at which robot ``robot`` (1..3) had a non-zero velocity."""
    moving = [t for t, _, u in samples if np.any(u[3 * robot - 3: 3 * robot])]
    return max(moving) if moving else None
