"""The runner and the clock, one call at a time (issue 19, mutation testing of transport/runner.py).

A stand-in behaviour records what it is handed and says what to send; the expectations are
hand counts (messages sent, lost, copied, late; keys and sequence numbers) and the documented
errors, not the runner's own output.
"""

from __future__ import annotations

import math

import msgpack
import pytest

from skytow.transport.behaviour import Outgoing
from skytow.transport.codec import decode, encode, make_message
from skytow.transport.receipt import sender_id
from skytow.transport.graph import NodeSpec, Stream, StreamGraph
from skytow.transport.link import LinkModel, LinkSpec
from skytow.transport.runner import (
    MAX_LOST_EVENTS, NodeRunner, Scheduler,
)

Q = [1.3, 1.3, 1.3, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]


class Recorder:
    """Sends ``plan`` (a list of Outgoing per step, in order) and records each step's inbox."""

    name = "agent-1"
    subscriptions = ("measurement",)
    publications = ("command/robot/1", "event")

    def __init__(self, plan=(), wakeup=None):
        self.plan, self.wakeup, self.steps = list(plan), wakeup, []

    def step(self, now_s, inbox):
        self.steps.append((now_s, [(m.seq, m.deliver_s) for m in inbox]))
        return self.plan.pop(0) if self.plan else []

    def next_wakeup_s(self):
        return self.wakeup

    def stats(self):
        return {"steps": len(self.steps)}


def say(text: str = "x") -> Outgoing:
    return Outgoing("event", "event", {"level": "info", "text": text, "node": "agent-1"})


def move(u0: float) -> Outgoing:
    return Outgoing("command/robot/1", "command", {"robot": 1, "h": 0, "u": [u0, 0.0, 0.0], "gain_per_s": 1.0,
                                                   "hold_s": 0.01, "apply_at_s": 0.0})


def runner_of(behaviour, links=None, late_after_s: float = 0.01) -> NodeRunner:
    return NodeRunner(behaviour, links=links or {}, senders={"measurement": ["sensor"]}, late_after_s=late_after_s)


def measurement(seq: int, deliver_s: float, sender: str = "sensor") -> bytes:
    return encode(make_message("measurement", sender=sender, seq=seq, t_s=0.0, deliver_s=deliver_s,
                               body={"h": seq, "t_sample_s": 0.0, "q": Q}))


def link(**spec) -> LinkModel:
    return LinkModel(LinkSpec(**spec), 7, "event")


# -- sending ------------------------------------------------------------------------------------
def test_each_stream_is_numbered_from_zero_and_its_copies_counted():
    runner = runner_of(Recorder([[say(), move(0.1)], [say()], [say(), say()]]))
    sent = runner.step(0.0, []) + runner.step(0.5, []) + runner.step(1.0, [])
    assert [(s.stream, s.key[2], s.key[3]) for s in sent] == [
        ("event", 0, 0.0), ("command/robot/1", 0, 0.0), ("event", 1, 0.5), ("event", 2, 1.0), ("event", 3, 1.0)]
    assert all(s.key == (s.stream, "agent-1", s.key[2], s.key[3]) for s in sent)
    message = decode(sent[2].data)
    assert (message.sender, message.seq, message.t_s, message.deliver_s) == ("agent-1", 1, 0.5, 0.5)
    links = runner.counters()["links"]
    assert list(links) == ["command/robot/1", "event"]  # sorted
    assert links["event"] == {"sent": 4, "lost": 0, "duplicated": 0, "late": 0, "lost_events": []}
    assert links["command/robot/1"]["sent"] == 1


def test_a_lossy_link_loses_and_lists_each_loss():
    runner = runner_of(Recorder([[say()], [say()], [say()]]), links={"event": link(loss=1.0)})
    assert runner.step(0.0, []) + runner.step(0.25, []) + runner.step(0.5, []) == []
    assert runner.counters()["links"]["event"] == {"sent": 3, "lost": 3, "duplicated": 0, "late": 0,
                                                   "lost_events": [[0, 0.0], [1, 0.25], [2, 0.5]]}


def test_the_list_of_losses_is_bounded_and_the_count_is_not(monkeypatch):
    monkeypatch.setattr("skytow.transport.runner.MAX_LOST_EVENTS", 2)
    runner = runner_of(Recorder([[say()]] * 3), links={"event": link(loss=1.0)})
    for t in (0.0, 1.0, 2.0):
        runner.step(t, [])
    counts = runner.counters()["links"]["event"]
    assert counts["lost"] == 3 and counts["lost_events"] == [[0, 0.0], [1, 1.0]]
    assert MAX_LOST_EVENTS == 10_000


def test_a_copy_delayed_beyond_one_period_is_late_and_one_of_exactly_one_period_is_not():
    for latency_s, late in ((0.25, 1), (0.125, 0)):
        runner = runner_of(Recorder([[say()]]), links={"event": link(latency_s=latency_s)}, late_after_s=0.125)
        (copy,) = runner.step(1.0, [])
        assert copy.key[3] == 1.0 + latency_s and decode(copy.data).deliver_s == 1.0 + latency_s
        assert runner.counters()["links"]["event"]["late"] == late


class Sensor(Recorder):
    name = "sensor"
    subscriptions = ("truth",)
    publications = ("measurement",)


def taken(t_sample_s: float) -> Outgoing:
    return Outgoing("measurement", "measurement", {"h": 3, "t_sample_s": t_sample_s, "q": Q})


def test_a_measurement_s_link_delay_counts_from_its_sampling_instant_not_from_a_late_send():
    """Issue 28: in wall time a loaded machine hands the plant's truth of t_h to the sensor late;
    the measurement left the sensor when it was taken, so it is due ``latency`` after t_h (it
    was due that long after the late send, on top of the lateness: the loop's inputs came late).
    Sent later than that, it is due at once, and its t_s says when it was sent. In sim time the
    send is at t_h: nothing moves. Other kinds count from their send."""
    spec = {"latency_s": 0.02}
    for now_s, due_s in ((0.035, 0.05), (0.04, 0.05), (0.062, 0.062), (0.03, 0.05)):
        runner = NodeRunner(Sensor([[taken(0.03)]]), links={"measurement": LinkModel(LinkSpec(**spec), 7, "measurement")},
                            senders={"truth": ["plant"]}, late_after_s=0.01)
        (copy,) = runner.step(now_s, [])
        message = decode(copy.data)
        assert (copy.key[3], message.deliver_s, message.t_s) == (due_s, due_s, now_s), now_s
    runner = runner_of(Recorder([[say()]]), links={"event": link(latency_s=0.02)})
    (copy,) = runner.step(0.035, [])
    assert copy.key[3] == 0.035 + 0.02


def test_a_duplicated_message_goes_out_twice_and_counts_one_duplicate():
    runner = runner_of(Recorder([[say()], [say()]]), links={"event": link(duplicate=1.0, latency_s=0.25)},
                       late_after_s=0.125)
    sent = runner.step(0.0, []) + runner.step(1.0, [])
    assert [s.key for s in sent] == [("event", "agent-1", 0, 0.25)] * 2 + [("event", "agent-1", 1, 1.25)] * 2
    assert runner.counters()["links"]["event"] == {"sent": 2, "lost": 0, "duplicated": 2, "late": 4,
                                                   "lost_events": []}


def test_what_the_schema_refuses_is_counted_not_sent_and_the_node_carries_on():
    runner = runner_of(Recorder([[move(5000.0)], [move(0.5)]]))  # 5000 m/s is out of range
    assert runner.step(0.0, []) == []
    counters = runner.counters()
    assert counters["rejected"] == {"range": 1}
    (text,) = counters["unsendable"]
    assert text.startswith("command.u[0]: expected |value| <= 1000.0 m/s, got 5000.0")
    assert counters["links"]["command/robot/1"] == {"sent": 1, "lost": 0, "duplicated": 0, "late": 0,
                                                    "lost_events": []}
    (copy,) = runner.step(0.01, [])
    assert copy.key[2] == 1  # the refused message had its number
    assert len(runner_of(Recorder()).counters()["unsendable"]) == 0


def test_the_unsendable_list_keeps_the_first_twenty():
    runner = runner_of(Recorder([[move(5000.0 + i)] for i in range(25)]))
    for i in range(25):
        runner.step(float(i), [])
    counters = runner.counters()
    assert counters["rejected"] == {"range": 25} and len(counters["unsendable"]) == 20
    assert counters["unsendable"][0].endswith("got 5000.0") and counters["unsendable"][19].endswith("got 5019.0")


def test_a_restarted_node_signs_as_its_incarnation():
    runner = runner_of(Recorder([[say()]]))
    runner.set_incarnation(2)
    (copy,) = runner.step(0.0, [])
    assert decode(copy.data).sender == sender_id("agent-1", 2) and copy.key[1] == sender_id("agent-1", 2)
    assert runner.name == "agent-1"


# -- receiving and stepping -----------------------------------------------------------------------
def test_receive_refuses_garbage_strangers_and_duplicates_and_never_raises():
    runner = runner_of(Recorder())
    assert runner.receive("measurement", b"\xc1") is None
    assert runner.receive("measurement", measurement(0, 0.0, sender="plant")) is None  # not allowed here
    assert runner.receive("truth", measurement(0, 0.0)) is None  # a stream it does not subscribe to
    key = runner.receive("measurement", measurement(0, 0.5))
    assert key == ("measurement", "sensor", 0, 0.5)
    assert runner.receive("measurement", measurement(0, 0.5)) is None
    assert runner.rejects.as_dict() == {"duplicate": 1, "malformed": 1, "sender": 2}
    assert runner.counters()["unapplied"] == 1  # received, never granted


def test_a_step_applies_the_listed_keys_in_delivery_order_whatever_the_order_given():
    behaviour = Recorder()
    runner = runner_of(behaviour)
    late, early = runner.receive("measurement", measurement(1, 0.75)), runner.receive("measurement", measurement(0, 0.5))
    runner.step(1.0, [late, early])
    assert behaviour.steps == [(1.0, [(0, 0.5), (1, 0.75)])]
    assert runner.counters()["applied"] == 2 and runner.counters()["unapplied"] == 0
    assert runner.counters()["behaviour"] == {"steps": 1}


def test_a_stale_message_is_rejected_at_apply_time():
    behaviour = Recorder()
    runner = runner_of(behaviour)
    newer, older = runner.receive("measurement", measurement(5, 0.5)), runner.receive("measurement", measurement(4, 0.5))
    runner.step(0.5, [newer, older])  # in delivery order: seq 4 first (same instant), then 5
    assert behaviour.steps == [(0.5, [(4, 0.5), (5, 0.5)])]
    third = runner.receive("measurement", measurement(3, 0.75))  # older than what was applied
    assert third is None and runner.rejects.as_dict() == {"stale": 1}


def test_in_wall_time_everything_received_is_applied_in_delivery_order():
    behaviour = Recorder()
    runner = runner_of(behaviour)
    runner.receive("measurement", measurement(1, 0.75))
    runner.receive("measurement", measurement(0, 0.5))
    runner.step_arrivals(2.0)
    assert behaviour.steps == [(2.0, [(0, 0.5), (1, 0.75)])] and runner.inbox == {}
    runner.step_arrivals(3.0)
    assert behaviour.steps[-1] == (3.0, [])


def test_step_until_goes_on_to_its_own_wake_ups_strictly_before_the_horizon():
    behaviour = Recorder([[], [], [say()]])
    runner = runner_of(behaviour)
    wakeups = iter([0.25, 0.5, 0.75])
    behaviour.next_wakeup_s = lambda: next(wakeups)
    sent, t = runner.step_until(0.0, [], 1.0)
    assert [now for now, _ in behaviour.steps] == [0.0, 0.25, 0.5] and t == 0.5 and len(sent) == 1
    # A wake-up at the horizon itself is the clock's to grant.
    behaviour2 = Recorder([[], []])
    runner2 = runner_of(behaviour2)
    behaviour2.next_wakeup_s = lambda: 1.0
    assert runner2.step_until(0.0, [], 1.0) == ([], 0.0) and len(behaviour2.steps) == 1
    # No horizon (None): one step only.
    behaviour3 = Recorder([[]], wakeup=0.5)
    assert runner_of(behaviour3).step_until(0.0, [], None) == ([], 0.0) and len(behaviour3.steps) == 1


# -- the same-instant graph -----------------------------------------------------------------------
def test_same_instant_reactions_default_to_every_publication_and_refuse_unknown_streams():
    node = NodeSpec("agent-1", ("measurement",), ("command/robot/1", "event"))
    assert node.reacts() == {"measurement": ("command/robot/1", "event")}
    narrowed = NodeSpec("agent-1", ("measurement",), ("command/robot/1", "event"), reactions={"measurement": ("event",)})
    assert narrowed.reacts() == {"measurement": ("event",)}
    wrong = NodeSpec("agent-1", ("measurement",), ("command/robot/1", "event"), reactions={"truth": ("event",)})
    with pytest.raises(ValueError, match=r"agent-1's reactions name streams it does not subscribe to: \['truth'\]"):
        StreamGraph((wrong, NodeSpec("sensor", (), ("measurement",))),
                    (Stream("measurement", "measurement", "sensor"), Stream("command/robot/1", "command", "agent-1")))


# -- the clock --------------------------------------------------------------------------------------
def two_nodes(end_s: float = 1.0) -> Scheduler:
    return Scheduler({"sensor": [], "agent": ["measurement"]}, end_s=end_s)


def test_the_clock_wants_publications_and_reactions_together():
    for kwargs in ({"publications": {"a": ()}}, {"reactions": {"a": {}}}):
        with pytest.raises(ValueError, match="Scheduler: give publications and reactions together, or neither"):
            Scheduler({"a": []}, end_s=1.0, **kwargs)


def test_everyone_is_stepped_at_zero_then_a_message_at_its_delivery_time():
    clock = two_nodes()
    assert clock.peek_time_s() == 0.0
    first = clock.next_grant()
    assert (first.step, first.t_s, dict(first.work), first.until_s) == (1, 0.0, {"agent": (), "sensor": ()}, None)
    with pytest.raises(RuntimeError, match=r"grant 1 still waits for \['agent', 'sensor'\]"):
        clock.next_grant()
    key = ("measurement", "sensor", 0, 0.25)
    clock.done("sensor", [key], 0.5)
    clock.done("agent", [], None)
    grant = clock.next_grant()
    # Alone at 0.25: its horizon is the sensor's wake-up at 0.5.
    assert (grant.step, grant.t_s, dict(grant.work), grant.until_s) == (2, 0.25, {"agent": (key,)}, 0.5)
    with pytest.raises(RuntimeError, match=r"'sensor' reported for grant 2 but was not granted"):
        clock.done("sensor", [], None)


def test_a_lone_nodes_horizon_is_the_earliest_of_the_others_the_limit_and_the_end():
    clock = two_nodes(end_s=1.0)
    clock.next_grant()
    clock.done("sensor", [], None)
    clock.done("agent", [], 0.25)
    grant = clock.next_grant()
    assert grant.until_s == math.nextafter(1.0, math.inf)  # nothing else: the end (inclusive)
    clock.done("agent", [], 0.5)
    assert clock.next_grant(limit_s=0.75).until_s == 0.75
    # Another node's wake-up is a horizon (one added mid-run too).
    clock.done("agent", [], 0.625)
    clock.add("sensor2", [], at_s=0.875)
    grant = clock.next_grant()
    assert (grant.t_s, dict(grant.work), grant.until_s) == (0.625, {"agent": ()}, 0.875)


def test_nothing_after_the_end_is_granted():
    clock = two_nodes(end_s=1.0)
    clock.next_grant()
    clock.done("sensor", [("measurement", "sensor", 0, 1.5)], None)
    clock.done("agent", [], 1.0)
    assert clock.next_grant().t_s == 1.0  # at the end itself: granted
    clock.done("agent", [], 1.25)
    assert clock.peek_time_s() is None and clock.next_grant() is None


def test_a_dropped_node_gets_nothing_more_and_may_be_added_again():
    clock = two_nodes()
    clock.next_grant()
    clock.done("sensor", [("measurement", "sensor", 0, 0.25)], 0.5)
    clock.done("agent", [], None)
    clock.drop("agent")
    grant = clock.next_grant()
    assert (grant.t_s, dict(grant.work)) == (0.5, {"sensor": ()})  # the message for the agent is gone
    with pytest.raises(RuntimeError, match=r"'sensor' is scheduled already; drop it before adding it again"):
        clock.add("sensor", [], at_s=0.5)
    clock.done("sensor", [("measurement", "sensor", 1, 0.75)], None)  # sent while the agent is down: not for it
    clock.add("agent", ["measurement"], at_s=0.875)
    grant = clock.next_grant()
    assert (grant.t_s, dict(grant.work)) == (0.875, {"agent": ()})
    clock.done("agent", [], None)
    assert clock.next_grant() is None


def test_raw_msgpack_garbage_in_a_map_is_a_rejection_not_a_crash():
    runner = runner_of(Recorder())
    assert runner.receive("measurement", msgpack.packb({"kind": "measurement"})) is None
    assert runner.rejects.total == 1


# -- issue 19: survivors of the mutation run on transport/runner.py -------------------------------
def test_the_refused_keys_are_remembered_up_to_the_bound_then_the_oldest_is_forgotten(monkeypatch):
    monkeypatch.setattr("skytow.transport.runner.MAX_REFUSED_KEPT", 3)
    runner = runner_of(Recorder())
    keys = [("measurement", "sensor", seq, 0.5) for seq in range(4)]
    for key in keys[:3]:
        runner._refuse(key)
    assert list(runner.refused) == keys[:3] and runner.has_all(keys[:3])
    runner._refuse(keys[3])
    assert list(runner.refused) == keys[1:] and not runner.has_all(keys[:1])


def test_has_all_counts_received_and_refused_keys_only():
    runner = runner_of(Recorder())
    received = runner.receive("measurement", measurement(5, 0.5))
    assert runner.receive("measurement", measurement(4, 0.5)) is not None
    runner.step(0.5, [received, ("measurement", "sensor", 4, 0.5)])
    refused_key = ("measurement", "sensor", 3, 0.75)
    assert runner.receive("measurement", measurement(3, 0.75)) is None  # stale on receipt: refused
    assert runner.has_all([refused_key])
    assert not runner.has_all([("measurement", "sensor", 9, 0.75)])  # never received
    assert runner.has_all([])


def test_in_wall_time_the_delivery_instant_orders_before_the_seq():
    """seq 0 delivered at 0.75 and seq 1 at 0.5: by delivery time seq 1 goes first and seq 0 is
    then stale (a key's own order, by seq, would hand the behaviour both)."""
    behaviour = Recorder()
    runner = runner_of(behaviour)
    runner.receive("measurement", measurement(0, 0.75))
    runner.receive("measurement", measurement(1, 0.5))
    runner.step_arrivals(2.0)
    assert behaviour.steps == [(2.0, [(1, 0.5)])] and runner.rejects.as_dict() == {"stale": 1}


class TwoStreams(Recorder):
    """Subscribes to two streams; records (stream order is not kept by Recorder: the sender is)."""

    subscriptions = ("a-stream", "b-stream")

    def step(self, now_s, inbox):
        self.steps.append((now_s, [(m.sender, m.seq) for m in inbox]))
        return []


def from_sender(sender: str, seq: int, deliver_s: float) -> bytes:
    return encode(make_message("measurement", sender=sender, seq=seq, t_s=0.0, deliver_s=deliver_s,
                               body={"h": seq, "t_sample_s": 0.0, "q": Q}))


def test_at_one_delivery_instant_the_stream_orders_before_the_sender_and_the_sender_before_the_seq():
    """By hand: (deliver_s, stream, sender, seq). 'a-stream' from zeta goes before 'b-stream' from
    alpha (sender order would swap them); on b-stream alpha's seq 5 goes before omega's seq 1."""
    behaviour = TwoStreams()
    runner = NodeRunner(behaviour, links={}, senders={"a-stream": ["zeta"], "b-stream": ["alpha", "omega"]},
                        late_after_s=0.01)
    keys = [runner.receive("b-stream", from_sender("omega", 1, 0.5)), runner.receive("b-stream", from_sender("alpha", 5, 0.5)),
            runner.receive("a-stream", from_sender("zeta", 0, 0.5))]
    runner.step(0.5, keys)
    assert behaviour.steps == [(0.5, [("zeta", 0), ("alpha", 5), ("omega", 1)])]


def test_a_step_orders_by_delivery_instant_before_seq_and_a_stale_one_skips_only_itself():
    """Received before anything is applied: seq 5 at 0.5, seq 4 at 0.6, seq 6 at 0.7, and seq 0 at
    0.9. In delivery order 5 is applied, 4 is stale, 6 is applied, 0 is stale."""
    behaviour = Recorder()
    runner = runner_of(behaviour)
    keys = [runner.receive("measurement", measurement(seq, t)) for seq, t in ((0, 0.9), (6, 0.7), (4, 0.6), (5, 0.5))]
    runner.step(1.0, keys)
    assert behaviour.steps == [(1.0, [(5, 0.5), (6, 0.7)])] and runner.rejects.as_dict() == {"stale": 2}
    runner.step(1.5, [runner.receive("measurement", measurement(7, 1.5))])
    assert runner.counters()["applied"] == 3  # 2 then 1: a count over the run


def test_step_until_never_steps_twice_at_one_instant():
    behaviour = Recorder([[], [], []])
    wakeups = iter([0.0, 0.5, 0.75])  # the first asks for the instant just stepped
    behaviour.next_wakeup_s = lambda: next(wakeups)
    assert runner_of(behaviour).step_until(0.0, [], 1.0) == ([], 0.0) and len(behaviour.steps) == 1


def test_the_clock_refuses_a_report_before_any_grant_and_keeps_messages_for_nobody_nowhere():
    clock = two_nodes()
    with pytest.raises(RuntimeError, match=r"^'sensor' reported for grant 0 but was not granted$"):
        clock.done("sensor", [], None)
    grant = clock.next_grant()
    clock.done("sensor", [("nobody-listens", "sensor", 0, 0.5)], None)
    clock.done("agent", [], None)
    assert grant.t_s == 0.0 and clock.pending == [] and clock.next_grant() is None


def test_the_clock_names_what_it_wants_together_exactly():
    with pytest.raises(ValueError, match=r"^Scheduler: give publications and reactions together, or neither$"):
        Scheduler({"a": []}, end_s=1.0, publications={"a": ()})


# -- the same-instant graph, by hand ------------------------------------------------------------------
def planner_and_agent() -> Scheduler:
    """sensor -> measurement -> planner and agent; planner -> command/planner -> agent; the
    agent's commands reach nobody here."""
    return Scheduler({"sensor": [], "planner": ["measurement"], "agent": ["measurement", "command/planner"]},
                     end_s=1.0,
                     publications={"sensor": ("measurement",), "planner": ("command/planner",),
                                   "agent": ("command/robot/1",)},
                     reactions={"sensor": {}, "planner": {"measurement": ("command/planner",)},
                                "agent": {"measurement": ("command/robot/1",), "command/planner": ("command/robot/1",)}})


def test_a_node_that_may_still_be_fed_at_its_instant_waits_for_who_feeds_it():
    clock = planner_and_agent()
    first = clock.next_grant()  # all woken at 0: the sensor may feed both others, the planner the agent
    assert first.work == {"sensor": ()}
    measured_key = ("measurement", "sensor", 0, 0.0)
    clock.done("sensor", [measured_key], 0.01)
    second = clock.next_grant()  # both have the measurement; the planner may still feed the agent
    assert (second.t_s, second.work) == (0.0, {"planner": (measured_key,)})
    planned_key = ("command/planner", "planner", 0, 0.0)
    clock.done("planner", [planned_key], None)
    third = clock.next_grant()  # the agent at last, with both, in one step
    assert third.t_s == 0.0 and set(third.work) == {"agent"} and set(third.work["agent"]) == {measured_key, planned_key}
    clock.done("agent", [], None)
    assert clock.next_grant().work == {"sensor": ()} and clock.last_t_s == 0.01
    # Not woken this time, only fed: what the planner may send is what the measurement may cause.
    again = ("measurement", "sensor", 1, 0.01)
    clock.done("sensor", [again], None)
    assert clock.next_grant().work == {"planner": (again,)}


def test_nodes_that_may_all_feed_each_other_are_granted_together_and_without_a_graph_everyone_is():
    ring = Scheduler({"a": ["b-out"], "b": ["a-out"]}, end_s=1.0, publications={"a": ("a-out",), "b": ("b-out",)},
                     reactions={"a": {}, "b": {}})
    assert ring.next_grant().work == {"a": (), "b": ()}
    plain = Scheduler({"sensor": [], "planner": ["measurement"], "agent": ["measurement", "command/planner"]},
                      end_s=1.0)
    assert plain.next_grant().work == {"agent": (), "planner": (), "sensor": ()}


def test_a_node_the_graph_does_not_know_may_feed_anyone():
    clock = Scheduler({"x": [], "y": ["x-out"]}, end_s=1.0, publications={"y": ()}, reactions={"y": {}})
    assert clock.next_grant().work == {"x": ()}  # x is not in the graph: y waits for it
