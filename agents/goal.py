"""A new regulation target from outside the run (the ROS 2 bridge's ``/skytow/goal``,
docs/ros2.md): the ``reference`` stream's message replaces the load pose of ``q^r`` in a
node's law; the cable angles stay. A law that tracks a path (its ``q^d(t)`` is the
scenario's ``[path]``) is not retargeted: the node says so in an event."""

from __future__ import annotations

import dataclasses

import numpy as np

from skytow.transport.behaviour import event


def retarget(law, load) -> object | None:
    """``law`` with ``q^r[3:] = load`` (6 numbers, m and rad), or None for a law with no
    ``q_ref`` of its own (a tracking law)."""
    if not dataclasses.is_dataclass(law) or "q_ref" not in {f.name for f in dataclasses.fields(law)}:
        return None
    q_ref = np.array(law.q_ref, dtype=float)
    q_ref[3:] = np.asarray(load, dtype=float)
    q_ref.setflags(write=False)
    return dataclasses.replace(law, q_ref=q_ref)


def apply_references(node, inbox) -> tuple[list, list]:
    """Take the ``reference`` messages out of ``inbox``: ``node.law`` retargeted by each (in
    delivery order), ``node.goals`` counted; returns the rest of the inbox and the events."""
    rest, out = [], []
    for message in inbox:
        if message.kind != "reference":
            rest.append(message)
            continue
        law = retarget(node.law, message.body["load"])
        if law is None:
            out.append(event(node.name, "warning", "reference: ignored, this node tracks the scenario's [path]"))
            continue
        node.law = law
        node.goals = getattr(node, "goals", 0) + 1
        x, y, z, phi, theta, psi = (float(v) for v in message.body["load"])
        out.append(event(node.name, "info", f"reference {node.goals} from {message.sender}: load pose "
                                            f"{x:.4f}, {y:.4f}, {z:.4f} m, {phi:.4f}, {theta:.4f}, {psi:.4f} rad"))
    return rest, out
