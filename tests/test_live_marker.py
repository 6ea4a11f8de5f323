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


def test_a_helper_module_imported_inside_a_test_is_followed_before_anything_imported_it(monkeypatch):
    """Issue 28: ``from faultkit import bus_run`` inside a test, in a file run alone (nothing had
    imported faultkit yet), left the test in the fast layer: the finder looked only in the
    loaded modules (tests/test_runtime.py's hand count of a wall run's missed periods)."""
    import sys

    monkeypatch.delitem(sys.modules, "faultkit", raising=False)
    namespace: dict = {"__name__": __name__}
    exec(compile("def inside(tmp_path):\n    from faultkit import bus_run\n    return bus_run(tmp_path)\n",
                 "<inside>", "exec"), namespace)
    assert conftest._LiveFinder().reaches(namespace["inside"])
    exec(compile("def pure():\n    from kinematics_reference import __name__ as n\n    return n\n", "<pure>", "exec"),
         namespace)
    assert not conftest._LiveFinder().reaches(namespace["pure"])  # a helper that starts nothing
