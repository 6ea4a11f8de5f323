"""``skytow simulate``: the closed loop in one process.

The sampled strategies drive the very node objects a multi-process run drives (built by
:mod:`system.build`, wrapped in :class:`transport.runner.NodeRunner`), on an in-memory
bus, under the same sim-time :class:`transport.runner.Scheduler`: the bytes on the bus are the
bytes Zenoh would carry. The continuous strategy (8) integrates ``q_dot = A_q^-1 u(q)`` with
``solve_ivp`` and samples it at ``hT``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp

from skytow.agents.laws import ContinuousLaw
from skytow.system import build
from skytow.system.scenario import Scenario
from skytow.system.trace import Trace, TraceRecorder
from skytow.transport.runner import Grant, NodeRunner, Scheduler, Sent

CONTINUOUS_RTOL = 1e-10
CONTINUOUS_ATOL = 1e-12


def simulate_sampled(scenario: Scenario, strategy: str, gain_per_s: float, *, lone_horizon: bool = True,
                     same_instant_graph: bool = True, lookahead: bool = True,
                     observe: Callable[[Grant, dict[str, list[Sent]]], None] | None = None,
                     ) -> tuple[Trace, dict[str, NodeRunner]]:
    """Run ``strategy`` (offline or online) in sim time, all nodes in this process.

    ``lone_horizon`` lets a node granted alone go on to its next wake-ups as the node
    processes do (:class:`transport.runner.Scheduler`); False grants every instant one by
    one, the plain schedule it must equal. ``same_instant_graph`` holds a node back while
    another node due at the same instant may still send it something, as the node processes'
    clock does; False grants every due node at once (a further grant per zero-delay hop).
    ``lookahead`` lets that graph stop at the wireless links when their smallest delay is
    positive, as the node processes' clock does; False: every link may deliver at once (the
    same trace, more grants). ``observe`` is called after each grant with what each granted node sent."""
    runners = {name: build.runner(name, scenario, strategy, gain_per_s) for name in build.node_names(strategy, scenario)}
    control = scenario.control
    system = build.system_for(scenario)
    recorder = TraceRecorder(strategy=strategy, period_s=control.period_s, periods=control.periods, q_ref=build.trace_target(scenario)[0],
                             reference=build.trace_target(scenario)[1], system=system)
    end_s = build.end_time_s(scenario)
    graph = build.graph_of(scenario)
    wireless = build.wireless_link(scenario) if lookahead else None
    scheduler = (Scheduler.for_graph(graph, strategy, end_s=end_s, wireless=wireless) if same_instant_graph
                 else Scheduler(graph.subscriptions(strategy), end_s=end_s))
    receivers: dict[str, list[NodeRunner]] = {}
    for node in runners.values():
        for stream in node.behaviour.subscriptions:
            receivers.setdefault(stream, []).append(node)
    while (grant := scheduler.next_grant()) is not None:
        sent_by: dict[str, list[Sent]] = {}
        for name, keys in grant.work.items():
            sent, _ = runners[name].step_until(grant.t_s, keys, grant.until_s if lone_horizon else None)
            sent_by[name] = sent
            for copy in sent:
                recorder.receive(copy.stream, copy.data)
                for receiver in receivers.get(copy.stream, ()):
                    receiver.receive(copy.stream, copy.data)
            scheduler.done(name, [copy.key for copy in sent], runners[name].behaviour.next_wakeup_s())
        if observe is not None:
            observe(grant, sent_by)
    return recorder.trace(), runners


def simulate_continuous(scenario: Scenario) -> Trace:
    """(8) with ``K = k I`` (``[control] continuous_gain_per_s``), sampled at ``hT``."""
    model = build.model_for(scenario)
    control = scenario.control
    law = ContinuousLaw(model, scenario.q_ref, np.full(len(scenario.q_ref), control.continuous_gain_per_s))
    system = build.system_for(scenario)
    square = system.square

    def q_dot(_t, q):
        # A non-square system (the camera) with every cable taut: q_dot = A^+ u.
        jacobian = model.jacobian(q)
        return np.linalg.solve(jacobian, law.velocity(q)) if square else np.linalg.lstsq(jacobian, law.velocity(q), rcond=None)[0]

    times = control.period_s * np.arange(control.periods + 1)
    solution = solve_ivp(q_dot, (0.0, times[-1]), scenario.q0, t_eval=times,
                         rtol=CONTINUOUS_RTOL, atol=CONTINUOUS_ATOL, method="DOP853")
    q = solution.y.T
    return Trace(
        strategy="continuous", period_s=control.period_s, t_s=times.tolist(), q=q.tolist(),
        error_norm=np.linalg.norm(q - scenario.q_ref, axis=1).tolist(),
        gain_per_s=[control.continuous_gain_per_s] * control.periods,
        u=[law.velocity(row).tolist() for row in q[:-1]],
        q_names=system.q_names, u_names=system.u_names(),
    )
