"""The planner node's run-time policies, one behaviour driven by hand (issue 19, mutation testing).

The expectations are hand counts (which sample gets a plan, how many are late, capped, filled
in, over their period), the documented message fields, and for the prediction the model's own
inverse kinematics (the robots move on straight lines under the plan already issued).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from skytow.agents import planner as planner_module
from skytow.agents.laws import LineSearchResult, OnlinePlan
from skytow.agents.predict import FILL_IN_LIMIT
from skytow.agents.planner import UNCERTAIN_DELAY_MAX_KT, PlannerBehaviour
from skytow.system import build
from skytow.system import scenario as scenarios

ROOT = Path(__file__).resolve().parent.parent
FAR = ROOT / "scenarios" / "paper-far-online.toml"
T = 0.01
HOLD = T
ROUNDING = 1e-9


@dataclass
class FixedLaw:
    """A stand-in for the online law: every plan has the gain and status given, ``u = gain * 1``."""

    gain_per_s: float = 80.0
    status: str = "ok"
    message: str = ""
    period_s: float = T
    q_ref: np.ndarray = field(default_factory=lambda: np.zeros(9))
    model: object = None
    calls: list = field(default_factory=list)
    direction: np.ndarray = field(default_factory=lambda: np.ones(9))

    def plan(self, q, t_s=0.0):
        self.calls.append((np.array(q, dtype=float), t_s))
        search = LineSearchResult(self.gain_per_s * self.period_s, 0.0, np.full(9, 7.0), self.status, 1, self.message)
        return OnlinePlan(self.gain_per_s, search, self.gain_per_s * self.direction)


def measurement(h: int, t_sample_s: float, q, deliver_s: float | None = None):
    return SimpleNamespace(kind="measurement", sender="sensor", seq=h, t_s=t_sample_s,
                           deliver_s=t_sample_s if deliver_s is None else deliver_s,
                           body={"h": h, "t_sample_s": t_sample_s, "q": list(np.asarray(q, dtype=float))})


def plans(out):
    return [o.body for o in out if o.stream == "command/planner"]


def events(out):
    return [o.body for o in out if o.stream == "event"]


def test_each_new_sample_gets_one_plan_with_the_documented_fields_and_old_ones_none():
    law = FixedLaw(gain_per_s=80.0)
    planner = PlannerBehaviour(law, hold_s=HOLD)
    out = planner.step(0.003, [measurement(0, 0.0, np.ones(9))])
    assert [(o.stream, o.kind) for o in out] == [("command/planner", "plan")]
    assert out[0].body == {"h": 0, "t_sample_s": 0.0, "apply_at_s": 0.003, "u": [80.0] * 9,
                           "gain_per_s": 80.0, "hold_s": HOLD}
    assert np.array_equal(law.calls[0][0], np.ones(9)) and law.calls[0][1] == 0.0  # planned for t_h
    # The same sample again, and an older one, are ignored; the next one is planned.
    assert planner.step(0.004, [measurement(0, 0.0, np.ones(9))]) == []
    out = planner.step(0.013, [measurement(2, 0.02, np.ones(9)), measurement(1, 0.01, np.ones(9))])
    assert [p["h"] for p in plans(out)] == [2]
    out = planner.step(0.033, [measurement(1, 0.01, np.ones(9)), measurement(3, 0.03, np.ones(9))])
    assert [p["h"] for p in plans(out)] == [3]  # an old one first does not hide a new one after it
    stats = planner.stats()
    assert (stats["plans"], stats["failed_line_searches"], stats["late_measurements"], stats["filled_in"],
            stats["capped_gains"]) == (3, 0, 0, 0, 0)


@pytest.mark.parametrize("uncertainty_s, capped", [(T, True), (0.02, True), (T - 1e-6, False), (0.0, False)])
def test_the_gain_is_capped_at_half_over_T_exactly_when_the_delay_is_uncertain_by_a_period(uncertainty_s, capped):
    law = FixedLaw(gain_per_s=80.0)  # k T = 0.8
    planner = PlannerBehaviour(law, hold_s=HOLD, delay_uncertainty_s=uncertainty_s)
    first = planner.step(0.001, [measurement(0, 0.0, np.ones(9))])
    second = planner.step(0.011, [measurement(1, 0.01, np.ones(9))])
    gain = 0.5 / T if capped else 80.0
    for out in (first, second):
        (plan,) = plans(out)
        assert plan["gain_per_s"] == pytest.approx(gain, rel=1e-12)
        assert plan["u"] == pytest.approx([gain] * 9, rel=1e-12)  # u scaled with the gain
    assert planner.stats()["capped_gains"] == (2 if capped else 0)
    # One info event, the first time only, naming the cap and the uncertainty.
    if capped:
        assert events(first) == [{"level": "info", "node": "planner", "text":
                                  f"k_h T capped at 0.5: the loop delay is uncertain by "
                                  f"{1e3 * uncertainty_s:.3g} ms >= T (docs/delay.md)"}]
    else:
        assert events(first) == []
    assert events(second) == []
    assert UNCERTAIN_DELAY_MAX_KT == 0.5


def test_a_gain_at_the_cap_is_left_alone():
    law = FixedLaw(gain_per_s=50.0)  # k T = 0.5, the cap itself
    planner = PlannerBehaviour(law, hold_s=HOLD, delay_uncertainty_s=T)
    out = planner.step(0.001, [measurement(0, 0.0, np.ones(9))])
    assert plans(out)[0]["gain_per_s"] == 50.0 and events(out) == []
    assert planner.stats()["capped_gains"] == 0


def test_a_failed_line_search_is_counted_and_warned_at_every_sample():
    law = FixedLaw(gain_per_s=100.0, status="failed", message="no root in (0, 1]")
    planner = PlannerBehaviour(law, hold_s=HOLD)
    for h in range(3):
        out = planner.step(h * T + 0.001, [measurement(h, h * T, np.ones(9))])
        assert events(out) == [{"level": "warning", "node": "planner",
                                "text": f"sample {h}: no root in (0, 1]; using k = 1/T"}]
        assert len(plans(out)) == 1
    assert planner.stats()["failed_line_searches"] == 3 and planner.stats()["plans"] == 3


@pytest.mark.parametrize("each_plan_s, missed", [(0.02, 4), (0.004, 0)])
def test_plans_longer_than_the_period_are_counted_from_their_own_timings(monkeypatch, each_plan_s, missed):
    clock = iter(np.arange(0.0, 100.0, each_plan_s))  # each reading each_plan_s after the one before
    monkeypatch.setattr(planner_module.time, "perf_counter", lambda: float(next(clock)))
    planner = PlannerBehaviour(FixedLaw(), hold_s=HOLD)
    for h in range(4):
        planner.step(h * T + 0.001, [measurement(h, h * T, np.ones(9))])
    stats = planner.stats()
    assert stats["plans"] == 4 and stats["missed_period"] == missed
    for key in ("compute_ms_median", "compute_ms_p99", "compute_ms_max"):
        assert stats[key] == pytest.approx(1e3 * each_plan_s, rel=1e-9), key


def test_stats_before_any_plan_are_zeros():
    stats = PlannerBehaviour(FixedLaw(), hold_s=HOLD).stats()
    assert stats == {"plans": 0, "failed_line_searches": 0, "late_measurements": 0, "filled_in": 0,
                     "capped_gains": 0, "fallback_reports": 0, "compute_ms_median": 0.0, "compute_ms_p99": 0.0,
                     "compute_ms_max": 0.0, "missed_period": 0}


def test_an_unknown_compensation_is_named():
    with pytest.raises(ValueError, match=r"compensation: expected one of none, predict, got 'smith'"):
        PlannerBehaviour(FixedLaw(), hold_s=HOLD, compensation="smith")


def test_without_prediction_there_is_no_fill_in_wake_up():
    planner = PlannerBehaviour(FixedLaw(), hold_s=HOLD, delay_budget_s=0.004, sample_time_s=lambda h: h * T)
    planner.step(0.001, [measurement(0, 0.0, np.ones(9))])
    assert planner.next_wakeup_s() is None
    assert plans(planner.step(0.05, [])) == []


# -- with prediction: the model's own kinematics ----------------------------------------------

@pytest.fixture(scope="module")
def far():
    scenario = scenarios.load(FAR)
    model = build.model_for(scenario)
    law = build.planner_law(scenario, model)
    return scenario, model, law


def predicting(law, budget_s=0.004, uncertainty_s=0.0):
    return PlannerBehaviour(law, hold_s=HOLD, compensation="predict", delay_budget_s=budget_s,
                            delay_uncertainty_s=uncertainty_s, sample_time_s=lambda h: h * T)


def test_a_plan_applies_at_t_h_plus_d_on_the_configuration_the_model_predicts(far):
    scenario, model, law = far
    d = 0.004
    planner = predicting(law, d)
    q0 = scenario.q0
    (p0,) = plans(planner.step(0.001, [measurement(0, 0.0, q0)]))
    assert p0["apply_at_s"] == pytest.approx(d, abs=1e-15)
    expected0 = law.plan(q0, d)  # nothing issued yet: the robots stand still until d
    assert np.max(np.abs(np.array(p0["u"]) - expected0.u)) < ROUNDING
    # Sample 1 measured where the robots stood at t_1 (they moved under u_0 from d).
    u0 = np.array(p0["u"])
    q1 = model.inverse(model.positions(q0) + u0 * (T - d), q0)
    (p1,) = plans(planner.step(T + 0.001, [measurement(1, T, q1)]))
    q_at = model.inverse(model.positions(q1) + u0 * d, q1)  # u_0 still in force until T + d
    assert np.max(np.abs(np.array(p1["u"]) - law.plan(q_at, T + d).u)) < ROUNDING
    assert p1["apply_at_s"] == pytest.approx(T + d, abs=1e-15)


def test_a_measurement_after_its_instant_gets_no_plan_and_only_the_first_is_warned(far):
    scenario, _, law = far
    d = 0.004
    planner = predicting(law, d)
    on_time = planner.step(d, [measurement(0, 0.0, scenario.q0)])  # exactly at its instant
    assert len(plans(on_time)) == 1
    late = planner.step(T + d + 0.002, [measurement(1, T, scenario.q0)])
    assert plans(late) == []
    assert events(late) == [{"level": "warning", "node": "planner", "text":
                             "sample 1: the measurement arrived 2 ms after its instant (delay budget 4 ms): "
                             "no plan; later ones are counted"}]
    later = planner.step(2 * T + d + 0.001, [measurement(2, 2 * T, scenario.q0)])
    assert plans(later) == [] and events(later) == []
    assert planner.stats()["late_measurements"] == 2 and planner.stats()["plans"] == 1


def test_missing_samples_are_filled_in_at_half_the_budget_at_most_the_limit_in_a_row(far):
    scenario, model, law = far
    d = 0.004
    planner = predicting(law, d)
    q0 = scenario.q0
    assert planner.next_wakeup_s() is None  # nothing measured yet: nothing to fill in from
    (p0,) = plans(planner.step(0.001, [measurement(0, 0.0, q0)]))
    assert planner.next_wakeup_s() == pytest.approx(T + d / 2, abs=1e-15)
    assert plans(planner.step(T + d / 2 - 1e-4, [])) == []  # not yet due
    (p1,) = plans(planner.step(T + d / 2, []))
    assert p1["h"] == 1 and p1["t_sample_s"] == pytest.approx(T) and p1["apply_at_s"] == pytest.approx(T + d)
    # Planned on q predicted from the last measurement (q0 at 0) for T + d: u_0 from d to T + d.
    q_at = model.inverse(model.positions(q0) + np.array(p0["u"]) * T, q0)
    assert np.max(np.abs(np.array(p1["u"]) - law.plan(q_at, T + d).u)) < 1e-7
    # The samples still missing are filled in at their due instants up to the limit, none more.
    for h in range(2, FILL_IN_LIMIT + 1):
        assert planner.next_wakeup_s() == pytest.approx(h * T + d / 2, abs=1e-15)
        assert [p["h"] for p in plans(planner.step(h * T + d / 2, []))] == [h]
    assert planner.next_wakeup_s() is None and planner.stats()["filled_in"] == FILL_IN_LIMIT
    assert plans(planner.step((FILL_IN_LIMIT + 1) * T + d / 2, [])) == []
    assert planner.stats()["late_measurements"] == 0
    # A measurement resets the count.
    (p,) = plans(planner.step(10 * T + 0.001, [measurement(10, 10 * T, q0)]))
    assert p["h"] == 10 and planner.next_wakeup_s() == pytest.approx(11 * T + d / 2, abs=1e-15)
    assert planner.stats()["filled_in"] == FILL_IN_LIMIT


def test_no_fill_in_without_a_delay_budget(far):
    scenario, _, law = far
    planner = predicting(law, 0.0)
    planner.step(0.0, [measurement(0, 0.0, scenario.q0)])
    assert planner.next_wakeup_s() is None


def test_the_warm_start_is_where_an_uncapped_line_search_ended_and_none_after_a_cap(far):
    scenario, _, law = far
    planner = predicting(law, 0.004)
    planner.step(0.001, [measurement(0, 0.0, scenario.q0)])
    expected = law.plan(scenario.q0, 0.004).search
    assert expected.status == "ok" and np.max(np.abs(planner.plan_end - expected.q)) < ROUNDING
    capped = predicting(law, 0.004, uncertainty_s=T)
    capped.step(0.001, [measurement(0, 0.0, scenario.q0)])
    assert capped.stats()["capped_gains"] == 1 and capped.plan_end is None


def test_warm_up_issues_nothing_and_counts_nothing(far):
    _, _, law = far
    planner = predicting(law)
    planner.warm_up()
    assert planner.stats()["plans"] == 0 and planner.predictor.pieces == [] and planner.next_wakeup_s() is None


def test_by_default_a_predicted_plan_applies_at_its_own_instant_and_nothing_is_filled_in(far):
    scenario, _, law = far
    planner = PlannerBehaviour(law, hold_s=HOLD, compensation="predict", sample_time_s=lambda h: h * T)
    (plan,) = plans(planner.step(0.0, [measurement(0, 0.0, scenario.q0)]))
    assert plan["apply_at_s"] == 0.0 and planner.next_wakeup_s() is None
    assert planner.stats()["capped_gains"] == 0  # no uncertainty by default


def test_a_prediction_the_cables_cannot_follow_is_an_error_event_and_no_plan(far):
    scenario, model, _ = far
    # Robot 1 alone at 1000 m/s: 4 m away from the others in 4 ms, out of the cables' reach.
    law = FixedLaw(gain_per_s=1000.0, model=model, q_ref=scenario.q_ref, direction=np.eye(9)[0])
    planner = predicting(law, 0.004)
    assert len(plans(planner.step(0.001, [measurement(0, 0.0, scenario.q0)]))) == 1
    out = planner.step(T + 0.001, [measurement(1, T, scenario.q0)])
    assert plans(out) == []
    (error,) = events(out)
    assert error["level"] == "error" and error["node"] == "planner"
    assert error["text"].startswith("sample 1: no prediction (") and error["text"].endswith("); no plan")


def test_the_planner_listens_to_every_agent_of_its_system_and_the_default_to_the_papers_three():
    """A six-winch system's planner hears fallback/4..6 (its run's graph), the default three only
    (before, the class's streams were the default graph's whatever the system: a two-agent
    system's online run asked for fallback/3, and cdpr6's ignored fallback/4..6)."""
    def fallbacks(planner):
        return sorted(key for key in planner.subscriptions if key.startswith("fallback/"))

    assert fallbacks(PlannerBehaviour(FixedLaw(), hold_s=HOLD)) == ["fallback/1", "fallback/2", "fallback/3"]
    six = PlannerBehaviour(FixedLaw(), hold_s=HOLD, agents=(1, 2, 3, 4, 5, 6))
    assert fallbacks(six) == [f"fallback/{i}" for i in range(1, 7)]
    assert fallbacks(PlannerBehaviour(FixedLaw(), hold_s=HOLD, agents=(1, 2))) == ["fallback/1", "fallback/2"]
    # The instances' own streams left the class's alone: a planner made after them has the default three.
    assert fallbacks(PlannerBehaviour(FixedLaw(), hold_s=HOLD)) == ["fallback/1", "fallback/2", "fallback/3"]
    scenario = scenarios.load(scenarios.resolve("cdpr6-far"))
    built = build.behaviour("planner", scenario, "online", 1.0)
    assert fallbacks(built) == [f"fallback/{i}" for i in range(1, 7)]
