"""No figure of ``skytow bench`` fails in silence: every group at its smallest size gives every
one of its figures a value, and a child process that dies says why (its stderr, kept).

These run the bench's real code paths (processes, Zenoh); they assert that each figure was
measured, never what it measured (no time is asserted)."""

from __future__ import annotations

import sys

import pytest

from skytow.bench import GROUPS, run_bench
from skytow.bench.children import close_logs, spawn, stop_all, wait_until, why


@pytest.mark.timeout(1800)  # the sweep group starts two Dask clusters: minutes on a busy machine
@pytest.mark.parametrize("group", GROUPS)
def test_every_figure_of_every_group_has_a_value_at_the_smallest_size(group):
    figures = run_bench(quick=True, smallest=True, quiet=True, only=(group,))
    assert figures, group
    for figure in figures:
        assert "error" not in figure.detail, (figure.name, figure.detail["error"])
        # The one measured outcome without a value: no period tried held (a machine too busy
        # for the wall-clock loop at 20 ms); the runs themselves went, or "error" would say so.
        assert figure.value is not None or figure.detail.get("none_held") is True, figure.name


def test_a_child_that_dies_before_it_comes_up_is_reported_with_its_exit_status_and_stderr():
    code = "import sys; print('half a line', file=sys.stderr); raise AttributeError('no warm_up here')"
    children = [spawn([sys.executable, "-c", code], name="sink")]
    try:
        with pytest.raises(RuntimeError) as raised:
            wait_until(lambda timeout: False, children, 30.0, "transport bench: node sink")
        text = str(raised.value)
        assert "sink exited before it came up" in text and "exit status 1" in text
        assert "AttributeError: no warm_up here" in text and "half a line" in text
    finally:
        stop_all(children)
        close_logs(children)


def test_a_child_still_running_at_the_timeout_is_named_with_what_it_wrote():
    code = "import sys, time; print('still loading', file=sys.stderr, flush=True); time.sleep(30)"
    children = [spawn([sys.executable, "-c", code], name="source")]
    try:
        wait_until(lambda timeout: bool(why(children, all_of_them=True)), children, 20.0, "wait for stderr")
        with pytest.raises(RuntimeError, match=r"(?s)not up in 0 s.*source \(still running\).*still loading"):
            wait_until(lambda timeout: False, children, 0.0, "transport bench: node source")
    finally:
        stop_all(children)
        close_logs(children)
