"""The live mark (tests/conftest.py): a test is live when what it runs can start a process or
open a Zenoh session, and only then; the fast layer is ``pytest -m "not live"``."""

from __future__ import annotations

import conftest

SAMPLES = '''
import subprocess, zenoh
import numpy as np
from faultkit import bus_run
from skytow.plant.model import FlyCrane
from skytow.transport.session import make_config


def starts_a_process():
    subprocess.run(["true"])


def through_a_helper():
    return starts_a_process()


def through_the_harness(tmp_path):
    return bus_run(tmp_path)


def imports_inside():
    import subprocess as sp
    return sp.Popen


def opens_a_session():
    return zenoh.open(make_config("peer"))


def pure_numerics():
    return np.linalg.norm(FlyCrane().positions(np.zeros(9)))


def only_builds_a_config():
    return zenoh.Config()
'''


def samples() -> dict:
    namespace: dict = {"__name__": __name__}
    exec(compile(SAMPLES, "<samples>", "exec"), namespace)  # kept out of this test's own code
    return namespace


def test_what_starts_a_process_or_opens_a_session_is_live_and_nothing_else():
    found = conftest._LiveFinder()
    namespace = samples()
    live = {name for name in ("starts_a_process", "through_a_helper", "through_the_harness", "imports_inside",
                              "opens_a_session", "pure_numerics", "only_builds_a_config")
            if found.reaches(namespace[name])}
    assert live == {"starts_a_process", "through_a_helper", "through_the_harness", "imports_inside",
                    "opens_a_session"}


def test_this_suite_s_process_tests_are_marked(request):
    """Among the tests collected with this one: the multi-process run is live, the model's
    tests are not (a layer deselected with -m leaves nothing to look at)."""
    items = {item.nodeid: item.get_closest_marker("live") is not None for item in request.session.items}
    assert items[request.node.nodeid] is False
    for nodeid, live in items.items():
        if "test_multiprocess_run_equals_in_process_simulation" in nodeid:
            assert live, nodeid
        if nodeid.startswith("tests/test_model.py"):
            assert not live, nodeid
