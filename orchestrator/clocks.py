"""The two clocks a bus run is driven by, behind one ``drive(run, session, watcher, group)``.

In ``sim`` time (:class:`SimClock`) the orchestrator grants instant after instant
(:class:`transport.runner.Scheduler`, each node on its own key) and records what the nodes
sent from the bytes each report carries, so it never takes the data streams whose routing
it serves; a dead node is dropped from the schedule (whatever was due to it is gone, so the
clock keeps moving for the others) and a node that rejoins is stepped from the current
instant on; a fault takes effect between two grants. In ``wall`` time (:class:`WallClock`)
it publishes the time origin, takes the bus and looks at faults, deaths and the status line
every :data:`WALL_LOOK_S` until the plant's last sample."""

from __future__ import annotations

import time

from skytow.orchestrator.membership import RunFailure
from skytow.system import build
from skytow.transport import control
from skytow.transport.codec import CodecError, decode
from skytow.transport.graph import GRAPH  # the streams outside every schedule (the same in every system's graph)
from skytow.transport.process import grant_key
from skytow.transport.runner import ClockStuck, Scheduler
from skytow.transport.session import declare_reliable_publisher

STEP_TIMEOUT_S = 30.0
# Wall clock: the nodes get this long between the start message and t = 0.
WALL_START_DELAY_S = 0.5
WALL_END_MARGIN_S = 0.2
# How long past the end a wall-time run waits for the plant's last sample before it stops.
WALL_END_GRACE_S = 10.0
# Wall clock: faults, deaths and the status line are looked at this often, not on every
# message (at a thousand messages a second that work competes with the nodes for the cores).
WALL_LOOK_S = 0.01
# Streams whose publisher is outside every run's schedule (the ROS 2 bridge's reference): in
# sim time the orchestrator takes them and schedules them for their receivers.
EXTERNAL_STREAMS = tuple(key for key, stream in GRAPH.streams.items() if not GRAPH.node(stream.publisher).strategies)
CONTROL_PREFIXES = ("clock/", "ctl/", "alive/")


def clock_for(name: str):
    """The driver of ``[run] clock`` ``name``."""
    return SimClock() if name == "sim" else WallClock()


class SimClock:
    """The conservative discrete-event clock (module docstring)."""

    name = "sim"
    # Lookahead on the wireless links' smallest delay (transport.runner, module docstring):
    # fewer grants, the same trace. False: the schedule without it (a test compares the two).
    lookahead = True
    # The reports carry what each node sent, so the orchestrator takes only the control plane.
    # Were it to take every data stream too, its callbacks would hold up the very messages its
    # peer routes between the nodes (measured: twice the time per grant).
    subscriptions = ("clock/done/*", "ctl/final/*", *EXTERNAL_STREAMS)

    def __init__(self) -> None:
        # Messages on EXTERNAL_STREAMS heard since the last grant, to schedule.
        self.external: list[tuple[str, bytes]] = []

    def heard(self, run, item: str, data: bytes) -> None:
        if item in EXTERNAL_STREAMS:
            self.external.append((item, data))

    def drive(self, run, session, watcher, group) -> None:
        subscriptions = run.graph.subscriptions(run.strategy)
        end_s = build.end_time_s(run.scenario)
        scheduler = Scheduler.for_graph(run.graph, run.strategy, end_s=end_s,
                                        wireless=build.wireless_link(run.scenario) if self.lookahead else None)
        grant_publishers = {name: declare_reliable_publisher(session, run.prefix + grant_key(name))
                            for name in run.nodes}
        bus_journal = run.recorder.bus_journal
        last_status, now_s = 0.0, 0.0
        while True:
            self._faults(run, scheduler, subscriptions, watcher, group, now_s)
            self._schedule_external(run, scheduler)
            try:
                grant = scheduler.next_grant(limit_s=run.faults.next_at_s)
            except ClockStuck as error:
                raise RunFailure(f"{run.strategy}: {error}; the nodes' logs are in {run.log_dir}") from None
            if grant is None:
                break
            now_s = grant.t_s
            run.dones.clear()
            # Packed first, then put back to back: the nodes woken by the first grants would
            # otherwise hold up the packing of the last on two cores. The keys go as they are
            # (msgpack packs a tuple as an array: the same bytes as lists, without the copies).
            packed = [(grant_publishers[name], control.pack("grant", step=grant.step, t_s=grant.t_s,
                                                            until_s=grant.until_s, work={name: keys}))
                      for name, keys in grant.work.items()]
            if bus_journal is not None:
                bus_journal.grant(grant)
            for publisher, data in packed:
                publisher.put(data)
            # A lone node may have gone on past the grant's instant (its horizon).
            now_s = max([now_s, *(report["t_s"] for report in self._await_dones(run, grant, scheduler, subscriptions,
                                                                                 watcher, group))])
            if time.perf_counter() - last_status > 0.25:
                last_status = time.perf_counter()
                run.status(run.recorder.status_line(now_s, end_s))

    def _await_dones(self, run, grant, scheduler: Scheduler, subscriptions, watcher, group) -> list[dict]:
        """Wait for every granted node's report, and return them; a node that dies meanwhile is dropped."""
        waiting, reports = set(grant.work), []
        deadline = time.monotonic() + STEP_TIMEOUT_S
        bus_journal, membership = run.recorder.bus_journal, run.membership
        while waiting:
            run.drain(0.05)
            for name in sorted(waiting):
                report = run.dones.get(name)
                if report is not None and report["step"] == grant.step:
                    scheduler.done(name, report["sent"], report["next_wakeup_s"])
                    reports.append(report)
                    if bus_journal is not None:
                        bus_journal.done(name, report)
                    # Decoded at the end of the run, off the clock's critical path.
                    for key, data in zip(report["sent"], report["data"]):
                        run.recorder.record(key[0], data)
                    waiting.discard(name)
            if membership.due(watcher):
                self._membership(run, scheduler, subscriptions, watcher, group, grant.t_s)
            waiting -= set(membership.dead)
            if waiting and time.monotonic() > deadline:
                raise RunFailure(f"grant {grant.step} at t = {grant.t_s} s: no answer from {', '.join(sorted(waiting))} "
                                 f"within {STEP_TIMEOUT_S:.0f} s{run.foreign_note(waiting)}"
                                 f"{run.tails(group, waiting)}")
        return reports

    def _schedule_external(self, run, scheduler: Scheduler) -> None:
        """The reference messages heard since the last grant, due to their receivers now
        (their senders are outside the schedule; docs/ros2.md). One that does not decode, or
        comes from anyone but the stream's publisher, is dropped here: the receivers refuse it."""
        for stream, data in self.external:
            try:
                message = decode(data)
            except CodecError:
                continue
            if message.sender != GRAPH.publisher(stream):
                continue
            key = (stream, message.sender, message.seq, message.deliver_s)
            at_s = scheduler.inject(key)
            run.event("orchestrator", "info", f"{stream} from {message.sender} (seq {message.seq}) due at "
                                              f"t = {at_s:.4f} s", t_s=at_s)
            if run.recorder.bus_journal is not None:
                run.recorder.bus_journal.done(message.sender, {"step": scheduler.step, "t_s": at_s, "sent": [key],
                                                               "data": [data]})
        self.external.clear()

    @staticmethod
    def _membership(run, scheduler: Scheduler, subscriptions, watcher, group, now_s: float) -> None:
        membership = run.membership
        membership.watch(watcher, group, now_s)
        for name in run.nodes:
            scheduled = name in scheduler.wakeups
            if scheduled and name in membership.dead:
                scheduler.drop(name)
            elif not scheduled and name not in membership.dead:
                scheduler.add(name, subscriptions[name], at_s=now_s)

    def _faults(self, run, scheduler: Scheduler, subscriptions, watcher, group, now_s: float) -> None:
        """Between two grants: apply the faults due by the next instant, and any death seen."""
        upcoming = scheduler.peek_time_s() if run.faults else None  # no faults: nothing to look ahead for
        for fault in run.faults.due(now_s if upcoming is None else upcoming):
            # The clock stands still while the fault takes effect: the run stays reproducible.
            run.faults.inject(fault, run, watcher, group, fault.at_s)
            self._membership(run, scheduler, subscriptions, watcher, group, fault.at_s)
        if run.membership.due(watcher):
            self._membership(run, scheduler, subscriptions, watcher, group, now_s)


class WallClock:
    """Real timers at the nodes; the orchestrator tells the time origin and watches."""

    name = "wall"
    subscriptions = ("**",)

    def __init__(self) -> None:
        # The nodes' clock is time.time() - t0_unix_s (a test marks its faults on it).
        self.t0_unix_s: float | None = None

    def heard(self, run, item: str, data: bytes) -> None:
        if not item.startswith(CONTROL_PREFIXES):
            run.recorder.record(item, data)  # wall time: data comes straight off the bus

    def drive(self, run, session, watcher, group) -> None:
        t0 = self.t0_unix_s = time.time() + WALL_START_DELAY_S
        session.put(run.prefix + "ctl/start", control.pack("start", t0_unix_s=t0))
        end_s = build.end_time_s(run.scenario)
        membership = run.membership
        rejoins_told, next_look = 0, time.monotonic()
        # The end is the last sample's truth, or the end of time plus a grace: on a loaded
        # machine the plant's last samples may go out well after their instants.
        while time.time() < t0 + end_s + WALL_END_MARGIN_S or (
                not self._has_last_truth(run) and time.time() < t0 + end_s + WALL_END_GRACE_S):
            # Nothing here is on the loop's path: the bus is taken in batches, once a look, not
            # woken for each message (a process that sleeps between messages pays this
            # machine's after-idle cost on each; back to back, the decodes stay cheap).
            time.sleep(max(0.0, next_look - time.monotonic()))
            next_look = time.monotonic() + WALL_LOOK_S
            run.drain(0.0)
            now = max(time.time() - t0, 0.0)
            for fault in run.faults.due(now):
                run.faults.inject(fault, run, watcher, group, now)
            membership.watch(watcher, group, now)
            if len(membership.rejoins) > rejoins_told:
                # A node that (re)joined missed the time origin: say it again (the nodes up
                # already just set the same t0).
                rejoins_told = len(membership.rejoins)
                session.put(run.prefix + "ctl/start", control.pack("start", t0_unix_s=t0))
            run.status(run.recorder.status_line(now, end_s))

    @staticmethod
    def _has_last_truth(run) -> bool:
        return run.membership.plant_died() or run.recorder.has_last_truth()
