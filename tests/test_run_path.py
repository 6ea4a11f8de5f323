"""The path of a run: how many calls the request of ``skytow run`` (its options, then the
scenario) takes from the command line to the nodes, counted with ``sys.setprofile`` on a real
run (docs/architecture.md, "The path of a run").

A *stop* is a call of the project's code that is handed the request as an argument (not as
``self``): the parsed arguments, the :class:`RunOptions`, the :class:`RunPlan`, the
:class:`ExecuteOptions`, a :class:`Scenario` (or a list of them) or the scenario's file. The
count ends at the hand-off to the nodes, the first part given to a node process
(``orchestrator.launch.PartSpec.command``). Two counts:

- the hand-overs: stops whose caller is in another file (a module handing the request on);
- every stop, a module's calls of its own helpers included.

A *step back up a layer* is a stop in a higher layer than the stop before it (the layers of
tests/test_architecture.py: the path went down, say to ``system/``, and came back up to
``results/``)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import pytest

from conftest import REPO

LAYERS = ("transport", "plant", "sensor", "agents", "system", "results", "nodes", "orchestrator", "bench", "cli")
MAX_CALLS, MAX_UP_STEPS = 30, 5


def trace_run(argv: list[str]) -> tuple[int, list[tuple[str, str, bool]]]:
    """``skytow run ARGV`` in this process under ``sys.setprofile``: its exit status and its
    stops ``(file, function, handed over from another file)`` up to the hand-off to the nodes."""
    from skytow.cli import main as cli
    from skytow.orchestrator import runs
    from skytow.system.scenario import Scenario

    root = str(REPO.resolve())
    carriers = tuple(kind for kind in (argparse.Namespace, runs.RunOptions, getattr(runs, "RunPlan", None),
                                       getattr(runs, "ExecuteOptions", None), Scenario) if kind is not None)
    stem = Path(argv[1]).stem
    stops, done = [], [False]

    def carries(frame) -> bool:
        code = frame.f_code
        for name in code.co_varnames[:code.co_argcount + code.co_kwonlyargcount]:
            value = frame.f_locals.get(name)
            if name == "self":
                continue  # the request's own methods are not a hand-over
            if isinstance(value, carriers):
                return True
            if isinstance(value, (list, tuple)) and value and all(isinstance(v, Scenario) for v in value):
                return True
            if isinstance(value, (str, Path)) and Path(str(value)).stem in (stem, "scenario"):
                return True
        return False

    def profile(frame, event, _arg):
        code = frame.f_code
        if done[0] or event != "call" or not code.co_filename.startswith(root) or "/tests/" in code.co_filename:
            return
        if code.co_name == "command" and frame.f_globals.get("__name__", "").endswith("orchestrator.launch"):
            done[0] = True  # the first part handed to a node process
            return
        if carries(frame):
            caller = frame.f_back
            across = caller is None or caller.f_code.co_filename != code.co_filename
            stops.append((str(Path(code.co_filename).relative_to(root)), code.co_qualname, across))

    sys.setprofile(profile)
    try:
        status = cli.main(argv)
    finally:
        sys.setprofile(None)
    assert done[0], "the run never handed a part to a node"
    return status, stops


def up_steps(stops) -> int:
    layers = [LAYERS.index(path.split("/")[0]) for path, _, _ in stops]
    return sum(1 for a, b in zip(layers, layers[1:]) if b > a)


@pytest.mark.live  # a real run (in this process, so the conftest cannot see it coming)
def test_the_scenario_reaches_the_nodes_in_at_most_30_hand_overs_with_at_most_5_steps_back_up(tmp_path):
    status, stops = trace_run(["run", "paper-far-online", "--strategy", "offline", "--periods", "3", "--quiet",
                               "--out", str(tmp_path)])
    assert status == 0
    handed = [stop for stop in stops if stop[2]]
    lines = [f"{i:3d} {'->' if across else '  '} {path}:{name}" for i, (path, name, across) in enumerate(stops, 1)]
    print("\n".join(lines))
    print(f"the path of a run: {len(handed)} hand-overs in {len({p for p, _, _ in handed})} files, "
          f"{up_steps(handed)} steps back up a layer; {len(stops)} calls in all "
          f"({up_steps(stops)} steps back up)")
    assert len(handed) <= MAX_CALLS and up_steps(handed) <= MAX_UP_STEPS, "\n".join(lines)
    # The scenario is loaded once and overridden by the flags once (the offline mu is filled in
    # once more, by the part that designs it): no second load of the file on the way.
    names = [name for _, name, _ in stops]
    assert names.count("load") == 1 and names.count("with_overrides") == 2, names
