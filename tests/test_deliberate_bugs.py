"""Three bugs made on purpose in a copy of the code went past the whole fast layer (issue 28,
item 13). One test each, against an expectation that does not come from the code under test:

1. ``CommandPredictor.displacement`` no longer cutting a piece off at the next piece's start
   (it matters with a hold longer than a period and prediction): the predictor against the
   plant's own truth, and a hand-integrated displacement;
2. a node's liveliness-token rule widened from ``alive/<user>`` to ``alive/*``: the generated
   access rules read by a key-expression matcher written here, every user against every token;
3. the sweep heatmap's cell labels transposed: every label of a non-square grid read back from
   the figure at its position against the row it stands for.
"""

from __future__ import annotations

import numpy as np
import pytest

from skytow.agents.predict import CommandPredictor
from skytow.system import build, scenario as scenarios, simulate

FAR = scenarios.SCENARIO_DIR / "paper-far-online.toml"
T = 0.01


# -- 1: the predictor's pieces end where the next one starts ------------------------------------------
def test_a_piece_held_past_the_next_ones_start_counts_only_until_then(model):
    """Three pieces of hold 2T starting T apart (hold = "last"): over [0, 4T) the robots apply
    u1 on [0, T), u2 on [T, 2T), u3 on [2T, 4T), by hand."""
    predictor = CommandPredictor(model)
    u = [np.full(9, 1.0), np.full(9, 10.0), np.full(9, 100.0)]
    for k, velocity in enumerate(u):
        predictor.record(k * T, 2 * T, velocity)
    np.testing.assert_allclose(predictor.displacement(0.0, 4 * T), u[0] * T + u[1] * T + u[2] * 2 * T, rtol=1e-12)
    np.testing.assert_allclose(predictor.displacement(0.5 * T, 1.5 * T), u[0] * 0.5 * T + u[1] * 0.5 * T, rtol=1e-12)


@pytest.mark.parametrize(("strategy", "latency_ms", "loss"), [("offline", 10.0, 0.3), ("online", 5.0, 0.0)])
def test_with_hold_last_every_prediction_is_the_plants_truth_at_its_instant(strategy, latency_ms, loss, monkeypatch):
    """hold = "last" (a command lives until the next or the watchdog, 2 T) with prediction and a
    delay budget of one period (one hop of 10 ms offline, two of 5 ms online): each prediction
    an agent or the planner makes equals the kinematic plant's configuration at the instant its
    command applies, a sample instant of the trace (to 1e-9), offline under 30% loss (seed 2:
    the agents fill in and agree), online on a clean link (a plan lost on its way would leave
    the planner predicting a motion that did not happen, docs/delay.md). Cutting each piece at
    the next one's start is what makes that true: with the cut removed the offline run fails
    (its fill-ins predict over several overlapping pieces); the online one, whose window of one
    period holds a single piece once the older ones are forgotten, does not notice."""
    scenario = scenarios.with_overrides(scenarios.load(FAR), {
        "control": {"mu": 1.983, "compensation": "predict", "hold": "last", "periods": 40},
        "network": {"latency_ms": latency_ms, "loss": loss, "seed": 2}})
    assert build.delay_budget_s(scenario, strategy) == pytest.approx(T)
    original = build.behaviour
    predictions = []

    def behaviour(name, scenario, strategy, gain_per_s):
        node = original(name, scenario, strategy, gain_per_s)
        if getattr(node, "predictor", None) is not None:
            predict = node.predictor.predict

            def recorded(q, t_s, to_s, **kwargs):
                q_hat = predict(q, t_s, to_s, **kwargs)
                predictions.append((name, to_s, q_hat))
                return q_hat

            node.predictor.predict = recorded
        return node

    monkeypatch.setattr(build, "behaviour", behaviour)
    trace, _ = simulate.simulate_sampled(scenario, strategy, build.design_gain(scenario).gain_per_s)
    q, t = np.asarray(trace.q), np.asarray(trace.t_s)
    checked = 0
    for name, to_s, q_hat in predictions:
        index = np.flatnonzero(np.abs(t - to_s) < 1e-9)
        if len(index):  # the last instants may lie past the trace's end
            assert np.max(np.abs(q_hat - q[index[0]])) < 1e-9, (name, to_s)
            checked += 1
    assert checked >= 20
    assert np.any(np.abs(np.diff(q, axis=0)) > 1e-3)  # the robots moved while pieces overlapped


# -- 2: a node may declare only its own liveliness token ------------------------------------------------
def _matches(expression: str, key: str) -> bool:
    """Zenoh key-expression matching: ``*`` one chunk, ``**`` any number of chunks."""
    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])
    return match(expression.split("/"), key.split("/"))


def _may(acl: dict, user: str, message: str, key: str, flow: str = "ingress") -> bool:
    subjects = {s["id"] for s in acl["subjects"] if user in s["usernames"]}
    rules = {r["id"]: r for r in acl["rules"]}
    allowed = [rules[r] for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]]
    return any(r["permission"] == "allow" and flow in r["flows"] and message in r["messages"]
               and any(_matches(e, key) for e in r["key_exprs"]) for r in allowed)


@pytest.mark.parametrize("plan_board", [False, True])
def test_each_node_may_declare_its_own_liveliness_token_and_no_other(plan_board):
    from skytow.transport.access import ORCHESTRATOR, Access
    from skytow.transport.graph import GRAPH

    access = Access.generate(GRAPH.publications("online"), GRAPH.subscriptions("online"), run_pattern="r1",
                             plan_board=plan_board)
    acl = access.acl_json()
    names = [*GRAPH.node_names("online"), ORCHESTRATOR]
    assert _matches("skytow/*/alive/agent-1", "skytow/r1/alive/agent-1")  # the matcher itself
    assert not _matches("skytow/*/alive/agent-1", "skytow/r1/alive/orchestrator")
    for user in GRAPH.node_names("online"):
        for token in names:
            assert _may(acl, user, "liveliness_token", f"skytow/r1/alive/{token}") == (user == token), (user, token)
    # the orchestrator declares a token of its own only for the plan board, and no node's
    for token in GRAPH.node_names("online"):
        assert not _may(acl, ORCHESTRATOR, "liveliness_token", f"skytow/r1/alive/{token}")


# -- 3: the heatmap's labels sit on their own cells -----------------------------------------------------
def test_every_heatmap_label_is_written_on_its_own_cell(tmp_path, monkeypatch):
    """A 2 x 3 grid (latency rows, loss columns) whose cells all differ: each label's position
    on the figure names the cell whose row it shows (imshow puts column j at x = j, row i at
    y = i), on both panels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from skytow.orchestrator import sweep

    axes = sweep.SweepAxes(latencies_ms=(0.0, 10.0), losses=(0.0, 0.1, 0.3), loss_models=("bernoulli",),
                           holds=("period",), seeds=(0,), strategies=("online",))
    rows = []
    for i, latency in enumerate(axes.latencies_ms):
        for j, loss in enumerate(axes.losses):
            rows.append({"strategy": "online", "latency_ms": latency, "loss": loss, "loss_model": "bernoulli",
                         "hold": "period", "compensation": "none", "seed": 0, "status": "ok",
                         "final_error": 10.0 ** -(3 * i + j + 1), "time_to_1e-6_s": 0.1 * (3 * i + j + 1),
                         "max_error": 0.4, "diverged_after_s": None})
    figures, close = [], plt.close
    monkeypatch.setattr(plt, "close", lambda fig=None: figures.append(fig))
    (path,) = sweep.heatmaps(tmp_path, rows, axes, title="t")
    assert path.is_file()
    (figure,) = figures
    panels = [ax for ax in figure.axes if ax.texts]
    assert len(panels) == 2
    expected = {(j, i): (f"{row['final_error']:.1e}", f"{row['time_to_1e-6_s']:.2f} s")
                for row in rows for i, j in [(axes.latencies_ms.index(row["latency_ms"]), axes.losses.index(row["loss"]))]}
    for panel, which in zip(panels, (0, 1)):
        seen = {(round(text.get_position()[0]), round(text.get_position()[1])): text.get_text() for text in panel.texts}
        assert seen == {at: labels[which] for at, labels in expected.items()}
        assert [tick.get_text() for tick in panel.get_xticklabels()] == ["0", "0.1", "0.3"]
        assert [tick.get_text() for tick in panel.get_yticklabels()] == ["0", "10"]
    close(figure)
