"""The fill-in rule and the list of compensations, each written once (issue 28, item 7).

The agents and the planner fill in a sample whose measurement has not come by its due instant
from the last measurement, at most FILL_IN_LIMIT in a row: one class, agents.predict.FillIns,
holds that rule and its counters for both. The expectations are hand counts on a schedule of
instants ``t_h = h T``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from skytow.agents import predict, stability
from skytow.agents.predict import FILL_IN_LIMIT, FillIns
from skytow.system import scenario as scenarios

ROOT = Path(__file__).resolve().parents[1]
T = 0.01
PACKAGES = ("transport", "plant", "sensor", "agents", "system", "results", "nodes", "orchestrator", "bench", "cli")


def test_a_fill_in_is_due_its_delay_after_its_sample_at_most_the_limit_in_a_row():
    fill_ins = FillIns(lambda h: h * T, 0.004)
    assert fill_ins.due_s(1) is None  # no measurement yet: nothing to fill in from
    q = np.arange(9.0)
    fill_ins.measured(0.0, q)
    assert fill_ins.due_s(1) == pytest.approx(0.014)
    for count in range(1, FILL_IN_LIMIT + 1):
        t_s, q_from = fill_ins.take()
        assert t_s == 0.0 and q_from is q and (fill_ins.in_a_row, fill_ins.count) == (count, count)
    assert FILL_IN_LIMIT == 3 and fill_ins.due_s(4) is None  # the limit: no more in a row
    fill_ins.measured(0.0, q)  # the same measurement again is no newer knowledge
    assert fill_ins.due_s(4) is None
    fill_ins.measured(0.05, q + 1)  # a newer one starts the count over; the total stays
    assert fill_ins.due_s(6) == pytest.approx(0.064) and (fill_ins.in_a_row, fill_ins.count) == (0, 3)
    assert fill_ins.last_measurement[0] == 0.05


def test_no_fill_in_without_instants_or_a_delay_and_none_beyond_the_horizon():
    q = np.zeros(9)
    for fill_ins in (FillIns(None, 0.004), FillIns(lambda h: h * T, 0.0)):
        fill_ins.measured(0.0, q)
        assert fill_ins.due_s(1) is None
    bounded = FillIns(lambda h: h * T, 0.004, horizon_s=0.024)
    bounded.measured(0.0, q)
    assert bounded.due_s(2) == pytest.approx(0.024)  # 24 ms after the measurement: within
    assert bounded.due_s(3) is None  # 34 ms: beyond the open loop allowed


def _defined(path: Path) -> set[str]:
    return {node.name for node in ast.walk(ast.parse(path.read_text()))
            if isinstance(node, (ast.FunctionDef, ast.ClassDef))}


def test_the_agent_and_the_planner_share_the_one_fill_in_rule():
    """Neither node keeps a fill-in state or limit of its own; both construct the class."""
    for module in ("agents/node.py", "agents/planner.py"):
        source = (ROOT / module).read_text()
        for own in ("filled_in_a_row", "last_measurement", "FILL_IN_LIMIT =", "self.sample_time_s(self.last_h + 1)"):
            assert own not in source, (module, own)
        assert "FillIns(" in source, module
    assert "FillIns" in _defined(ROOT / "agents" / "predict.py")


def test_the_compensations_are_defined_once_and_everyone_reads_that_list():
    literal = []
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                if (isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "COMPENSATIONS"
                                                         for t in node.targets)):
                    literal.append(str(path.relative_to(ROOT)))
    assert literal == ["agents/predict.py"]
    assert stability.COMPENSATIONS is predict.COMPENSATIONS is scenarios.COMPENSATIONS
    assert predict.COMPENSATIONS == ("none", "predict")
