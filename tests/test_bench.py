"""skytow bench: the fast paths it calls for against their slow twins, and its output shape.

Known answers with stated tolerances; no test asserts a time.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from skytow.agents import gain
from skytow.bench import figures, numerics
from skytow.bench.transport import SinkBehaviour, SourceBehaviour
from skytow.cli.main import parser
from kinematics_reference import positions_and_jacobian as reference_kinematics
from skytow.plant.model import FlyCrane, star_kinematics

Q_REF = np.array([np.deg2rad(75.0)] * 3 + [0.5, 0.5, 0.0, 0.0, 0.0, 0.0])
MODEL = FlyCrane()
REQUIRED = {"value", "unit", "baseline", "ratio", "goal", "met"}


def test_star_terms_match_the_reference_kinematics():
    q = Q_REF + gain.sample_ball(0.5, 64, seed=3)
    p_ref, jac_ref = reference_kinematics(MODEL, q)
    p, (d_alpha, d_orient) = star_kinematics(MODEL, np.ascontiguousarray(q.T))
    assert np.max(np.abs(p.T - p_ref)) < 1e-14
    for i in range(3):
        assert np.max(np.abs(d_alpha[i].T - jac_ref[:, 3 * i : 3 * i + 3, i])) < 1e-14
        assert np.max(np.abs(np.moveaxis(d_orient[i], -1, 0) - jac_ref[:, 3 * i : 3 * i + 3, 6:])) < 1e-14


def test_star_solve_matches_a_dense_solve():
    q = Q_REF + gain.sample_ball(0.5, 64, seed=4)
    _, jac = reference_kinematics(MODEL, q)
    rhs = np.random.default_rng(0).normal(size=(64, 9))
    _, blocks = star_kinematics(MODEL, np.ascontiguousarray(q.T))
    x = gain._StarFactor(*blocks).solve(np.ascontiguousarray(rhs.T)).T
    # cond(A_q) <= ~50 in this ball; the normal equations square it: 1e-11 is ample.
    assert np.max(np.abs(x - np.linalg.solve(jac, rhs[..., None])[..., 0])) < 1e-11


def test_fast_mu_batch_matches_the_reference_on_the_same_samples():
    points = gain.sample_ball(0.5, 96, seed=0)
    fast, fast_tau, fast_failed = gain._mu_batch(MODEL, Q_REF, points)
    slow, slow_tau, slow_failed = numerics.mu_batch_baseline(MODEL, Q_REF, points)
    # Both stop Newton at 1e-12 m: the ratios agree far below mu_hat's sampling error.
    assert np.max(np.abs(fast - slow) / np.maximum(slow, 1e-300)) < 1e-6
    assert np.array_equal(fast_tau, slow_tau)
    assert fast_failed == slow_failed == 0


def test_online_gain_figure_agrees_with_the_ivp_baseline():
    figure = numerics.online_gain(MODEL, Q_REF, 0.01, samples=3, baseline_samples=2, repeats=1)
    assert figure.detail["max_tau_difference"] <= numerics.TAU_AGREEMENT
    assert figure.baseline is not None and figure.ratio is not None


def test_figure_json_has_the_required_keys_and_the_table_a_row_each():
    rows = [figures.Figure("a", "first", 1.5, "ms", p99=2.0, baseline=3.0, ratio=2.0, goal="<= 2", met=True),
            figures.failed("b", "second", "s", "<= 5 s", "it broke")]
    encoded = json.loads(json.dumps({f.name: f.as_json() for f in rows}))
    assert all(REQUIRED <= set(value) for value in encoded.values())
    assert encoded["b"]["met"] is False and encoded["b"]["value"] is None
    text = figures.table(rows).splitlines()
    assert len(text) == 4 and "NO" in text[-1] and "yes" in text[-2]


def test_cpu_time_of_a_process_comes_from_proc_and_a_gone_one_is_none():
    from skytow.bench import loop

    spent = loop._cpu_time_s(os.getpid())
    busy = sum(i * i for i in range(2_000_000))  # some CPU of our own, so the count moves on
    assert busy > 0 and spent is not None and loop._cpu_time_s(os.getpid()) >= spent
    assert loop._cpu_time_s(2**22 + 12345) is None  # above Linux's pid_max default: no such process


def test_decode_after_idle_times_the_same_decode_both_ways():
    from skytow.bench import transport

    figure = transport.decode_after_idle(count=5, idle_s=0.0005)
    assert figure.value > 0 and figure.baseline > 0 and figure.ratio == figure.value / figure.baseline
    assert figure.goal is None and figure.met is None and figure.detail == {"count": 5, "idle_s": 0.0005}
    assert "0.5 ms idle" in figure.title


def test_source_behaviour_sends_on_its_schedule_and_stops():
    source = SourceBehaviour(period_s=0.01, count=2)
    assert source.next_wakeup_s() == 0.0
    assert len(source.step(0.0, [])) == 1 and source.step(0.005, []) == []
    assert len(source.step(0.01, [])) == 1
    assert source.next_wakeup_s() is None and source.step(0.02, []) == []


def test_the_transport_bench_behaviours_have_every_method_a_node_process_calls():
    """A node process calls warm_up() on its behaviour before it reports up; the bench's own
    behaviours once lacked it, and the transport figures were never measured."""
    for behaviour in (SourceBehaviour(period_s=0.01, count=1), SinkBehaviour()):
        assert behaviour.warm_up() is None
        assert isinstance(behaviour.stats(), dict) and behaviour.next_wakeup_s() in (0.0, None)


def test_bench_only_refuses_an_unknown_group_by_name_and_runs_nothing(capsys):
    from skytow.bench import BenchOptions, bench_command

    assert bench_command(BenchOptions(only="mu_hat,transprot")) == 2
    assert "no figure group 'transprot'; the groups are online_gain, prediction, mu_hat, transport" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["bench"], ["bench", "--quick", "--json"], ["bench", "--only", "mu_hat"]])
def test_bench_subcommand_parses(argv):
    args = parser().parse_args(argv)
    assert args.func.__name__ == "cmd_bench" and args.quick == ("--quick" in argv)


def test_the_sim_ceiling_replays_a_runs_messages_with_no_work(tmp_path):
    """The skeleton's pattern is the simulated run's grants, and its six processes replay it
    to the end and exit (a figure, not a failure)."""
    from skytow.system import scenario as scenarios
    from skytow.bench import loop, skeleton

    path = tmp_path / "short.json"
    path.write_text(scenarios.with_overrides(scenarios.load(loop.PAPER_SCENARIO), {"control": {"periods": 4}}).to_json())
    grants, payloads, subscriptions, simulated_s = skeleton.pattern(path)
    assert simulated_s == pytest.approx(0.04)
    assert grants[1:5] == [[("sensor", ["measurement"])],
                           [("planner", ["command/planner"])],
                           [(f"agent-{i}", [f"command/robot/{i}"]) for i in (1, 2, 3)],
                           [("plant", ["truth"])]]
    assert set(payloads) == {stream for grant in grants for _, streams in grant for stream in streams}
    assert set(subscriptions) == {"plant", "sensor", "planner", "agent-1", "agent-2", "agent-3"}
    between = []  # the real runs go here, between the replays, with the skeleton waiting
    figure = skeleton.ceiling(path, tmp_path, repeats=4, between=lambda: between.append(len(between)), every=2)
    assert "error" not in figure.detail, figure.detail
    assert figure.value > 0 and len(figure.detail["speeds"]) == 4 and figure.detail["grants"] == len(grants)
    assert between == [0, 1]


def test_cpu_per_period_sums_every_process_over_every_run():
    from types import SimpleNamespace

    from skytow.bench import loop

    run = lambda periods, drive_s, **cpu: SimpleNamespace(  # noqa: E731
        scenario=SimpleNamespace(control=SimpleNamespace(periods=periods)), drive_s=drive_s, cpu_s=cpu)
    runs = [run(100, 0.5, plant=0.2, orchestrator=0.1), run(300, 1.5, plant=0.4, orchestrator=0.3)]
    sim = loop._cpu_per_period("cpu", "cpu", runs)
    assert sim.value == pytest.approx(1e3 * 1.0 / 400) and sim.baseline == pytest.approx(5.0)
    assert sim.detail["per_process_ms"] == {"orchestrator": pytest.approx(1.0), "plant": pytest.approx(1.5)}
    assert sim.ratio == pytest.approx(0.5) and sim.ratio_kind == "cores busy"
    wall = loop._cpu_per_period("cpu", "cpu", runs, period_ms=2.0)  # against the period itself
    assert wall.baseline == 2.0 and wall.ratio == pytest.approx(1.25) and wall.ratio_kind == "cores at this period"


def test_messages_per_period_count_each_copy_at_every_subscriber_and_the_orchestrator():
    from types import SimpleNamespace

    from skytow.system import build
    from skytow.system import scenario as scenarios
    from skytow.bench import loop

    scenario = scenarios.with_overrides(scenarios.load(loop.PAPER_SCENARIO), {"control": {"periods": 10}})
    link = lambda sent, lost=0, duplicated=0: {"sent": sent, "lost": lost, "duplicated": duplicated}  # noqa: E731
    finals = {"plant": {"links": {"truth": link(11)}},
              "sensor": {"links": {"measurement": link(11, lost=1, duplicated=2)}},
              "planner": {"links": {"command/planner": link(10)}},
              **{f"agent-{i}": {"links": {f"command/robot/{i}": link(10)}} for i in (1, 2, 3)}}
    bus = SimpleNamespace(nodes=build.node_names("online"), scenario=scenario, strategy="online", gain_per_s=25.0,
                          finals=finals)
    counted = loop.messages_per_period(bus)
    # truth -> sensor; measurement -> planner and three agents; the plan (one broadcast) -> three
    # agents; each robot command -> the plant; + the orchestrator.
    assert counted["puts"] == pytest.approx((11 + 12 + 10 + 30) / 10)
    assert counted["deliveries"] == pytest.approx((11 * 2 + 12 * 5 + 10 * 4 + 30 * 2) / 10)


def test_period_floor_is_puts_at_both_ends_and_deliveries_at_the_subscriber():
    from skytow.bench import loop

    raw = {"pub_s": 100e-6, "peer_s": 50e-6, "sub_s": 80e-6, "messages": 900, "rate_hz": 500.0}
    floor = loop.period_floor(raw, {"puts": 8.0, "deliveries": 19.0})
    assert floor.value == pytest.approx(8 * 0.15 + 19 * 0.08)
    assert floor.baseline == loop.PERIOD_GOAL_MS and floor.ratio == pytest.approx(floor.value / loop.PERIOD_GOAL_MS)
    assert floor.detail["cpu_per_message_us"] == {"pub": pytest.approx(100), "peer": pytest.approx(50),
                                                  "sub": pytest.approx(80)}
    assert loop.period_floor(raw, None).value is None
    assert "not measured" in loop.period_floor({**raw, "sub_s": None}, {"puts": 8.0, "deliveries": 19.0}).detail["error"]


def test_raw_message_cpu_is_measured_at_each_end():
    from skytow.bench import transport

    raw = transport.raw_message_cpu(500.0, count=60)
    assert "error" not in raw, raw
    assert raw["messages"] == 60
    assert all(raw[end] > 0 for end in ("pub_s", "peer_s", "sub_s"))


def test_sim_throughput_without_runs_says_why_in_all_three_figures():
    from skytow.bench import loop

    for figures, reason in ((loop.sim_throughput([]), "no sim-time run was made"),
                            (loop.sim_throughput([], error="node plant exited with status 1"), "status 1")):
        assert [f.name for f in figures] == ["sim_throughput", "cpu_per_period", "rss"]
        assert all(f.value is None and reason in f.detail["error"] for f in figures)
        assert figures[0].met is None  # its goal is against the ceiling (sim_vs_ceiling)


def test_goals_against_the_limits_are_ratios_of_the_same_runs_figures():
    from skytow.bench import loop
    from skytow.bench.figures import Figure

    cores = os.cpu_count() or 1
    floor = Figure("period_floor", "floor", 4.0, "ms")  # CPU for one period's messages
    against = loop.period_against_floor(Figure("smallest_period", "s", 7.0, "ms"), floor)
    assert against.baseline == pytest.approx(4.0 / cores) and against.ratio == pytest.approx(7.0 * cores / 4.0)
    assert against.met is (7.0 * cores / 4.0 <= 2.0) and against.goal == "<= 2x floor period"
    assert loop.period_against_floor(Figure("smallest_period", "s", 4.0 / cores, "ms"), floor).met is True
    assert loop.period_against_floor(Figure("smallest_period", "s", None, "ms"), floor).met is False
    ceiling = Figure("sim_ceiling", "c", 5.0, "sim s / wall s", detail={"speeds": [4.0, 5.0, 6.0]})
    for speed, met in ((4.0, True), (3.9, False)):
        ratio = loop.throughput_against_ceiling(Figure("sim_throughput", "t", speed, "sim s / wall s"), ceiling)
        assert ratio.baseline == 5.0 and ratio.ratio == pytest.approx(speed / 5.0) and ratio.met is met
    missing = loop.throughput_against_ceiling(Figure("sim_throughput", "t", 2.0, "x"), Figure("sim_ceiling", "c", None, "x"))
    assert missing.met is False and "not measured" in missing.detail["error"]


def test_soak_figure_scales_each_processs_growth_to_10k_periods():
    from skytow.bench import loop

    series = [(0.0, {"orchestrator": 90.0, "plant": 50.0}),  # before the settle: not the start
              (2.5, {"orchestrator": 100.0, "plant": 50.0}),
              (3.5, {"orchestrator": 100.2, "plant": 50.1}),
              (12.5, {"orchestrator": 100.5, "plant": None})]  # the plant gone at the end: left out
    figure = loop.soak_figure(series, name="soak", title="soak", goal="< 1", periods=1300, period_ms=10.0)
    # 10 s between the looks at T = 10 ms: 1000 periods; 0.5 MB over them is 5 MB per 10k.
    assert figure.detail["periods_between"] == pytest.approx(1000.0)
    assert figure.detail["per_process"] == {"orchestrator": {"start_mb": 100.0, "end_mb": 100.5,
                                                             "growth_mb_per_10k": pytest.approx(5.0)}}
    assert figure.value == pytest.approx(5.0) and figure.ratio == pytest.approx(5.0) and figure.met is False
    flat = [(2.0, {"a": 10.0}), (12.0, {"a": 10.05})]
    assert loop.soak_figure(flat, name="s", title="s", goal="g", periods=1000, period_ms=10.0).met is True
    short = loop.soak_figure(series[:2], name="s", title="s", goal="g", periods=10, period_ms=10.0)
    assert short.value is None and short.met is False and "too short" in short.detail["error"]


@pytest.mark.live
def test_soak_run_looks_at_every_process(tmp_path):
    """A short soak for real: the orchestrator and the six nodes, each with its RSS at both ends."""
    from skytow.bench import loop

    figure = loop.soak(tmp_path, periods=400)
    assert "error" not in figure.detail, figure.detail
    assert set(figure.detail["per_process"]) == {"orchestrator", "plant", "sensor", "planner",
                                                 "agent-1", "agent-2", "agent-3"}
    assert all(entry["start_mb"] > 10 for entry in figure.detail["per_process"].values())
    assert figure.detail["journal_bytes"] > 400 * 100  # the trace went to disk as it came


def test_bench_only_help_names_every_figure_group():
    """``skytow bench --only``'s help lists every group ``run_bench`` knows (it once lacked
    soak and node_pool)."""
    from skytow.bench import GROUPS

    bench = next(action for action in parser()._subparsers._group_actions[0].choices["bench"]._actions
                 if "--only" in action.option_strings)
    listed = {name.strip() for name in bench.help.split(":", 1)[1].split(",")}
    assert listed == set(GROUPS)


def test_the_dynamic_planner_figure_times_the_capped_shaped_planner_against_the_kinematic_on_the_same_samples():
    """Both planners get the same measurements; the dynamic one's gain is the kinematic one's
    capped at the dynamic plant's cap where q_h is (DynamicPlannerLaw), and the far start is
    above the cap, so the figure times the cap at work (not a plain planner twice)."""
    from skytow.bench import dynamic
    from skytow.system import build, simulate

    scenario = dynamic.far_scenario(4)
    trace, _ = simulate.simulate_sampled(scenario, "online", build.design_gain(scenario).gain_per_s)
    measurements = [(h, t, np.asarray(q)) for h, (t, q) in enumerate(zip(trace.t_s, trace.q))]
    dynamic_s, kinematic_s, applied = dynamic.planner_times(scenario, measurements, rounds=2)
    assert len(dynamic_s) == len(kinematic_s) == 2 * len(measurements) == len(applied["dynamic"])
    schedule = build.dynamic_gain(scenario, "online")
    period_s = scenario.control.period_s
    for index, (_, _, q) in enumerate(measurements * 2):
        cap = schedule.cap_at(q, online=True) / period_s
        assert applied["dynamic"][index] == pytest.approx(min(applied["kinematic"][index], cap), rel=1e-12)
    assert applied["dynamic"][0] < applied["kinematic"][0]


def test_the_stability_figure_computes_in_a_fresh_cache_and_then_looks_up_the_same_entry(tmp_path, monkeypatch):
    """The uncached analysis runs in a folder of its own (the user's cache untouched, the
    variable restored), and every lookup after it is the cached entry with the same caps."""
    from skytow.bench import dynamic

    monkeypatch.setenv("SKYTOW_CACHE_DIR", str(tmp_path))
    times = dynamic.stability_times(dynamic.far_scenario(1), repeats=1, lookups=2)
    assert len(times["uncached_s"]) == 1 and len(times["cached_s"]) == 2
    assert os.environ["SKYTOW_CACHE_DIR"] == str(tmp_path) and not any(tmp_path.iterdir())
    for computed, looked_up in times["results"]:
        assert not computed.cached and looked_up.cached
        assert looked_up.kt_online == computed.kt_online and looked_up.kt_dyn == computed.kt_dyn
