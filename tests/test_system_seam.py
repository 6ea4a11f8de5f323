"""The transport layer names no system (docs/systems.md): the codec's default wire layout and
the stream graph's default agents are what the system registry installs, the Fly-Crane's bytes
are the ones the codec sent when it named the Fly-Crane itself, and a process that imports the
codec without the registry is told to pass its run's layout."""

from __future__ import annotations

import hashlib
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skytow.plant.system import DEFAULT_KIND, make_system
from skytow.transport import codec, graph

ROOT = Path(__file__).resolve().parents[1]
# The ROS 2 bridge's wire (docs/ros2.md) is the Fly-Crane's pose and robots by design: it is
# the one transport module allowed to read q as the paper's nine numbers.
BRIDGE_WIRE = "ros2_wire.py"
SYSTEM_WORDS = re.compile(r"(?i:fly-?crane)|alpha_\d|\(1, 2, 3\)|\bROBOT_IDS\b|\bQ_NAMES\b")

Q = [0.1, -0.2, 0.3, 1.0, 2.0, 3.0, 0.01, 0.02, 0.03]
# sha256 (first 32 hex digits) of the bytes the codec of eb23751 (its own Fly-Crane classes)
# encoded for these messages, and of its describe_kinds() text.
MESSAGES = {
    "measurement": ({"h": 3, "t_sample_s": 0.03, "q": Q}, "63477c68f6f1623a465450548713b87b"),
    "truth": ({"h": 3, "q": Q, "p": list(range(9)), "u": [0.5] * 9}, "27cb464131a272cdf57e4468ac037945"),
    "command": ({"robot": 2, "h": 3, "u": [1, 2.5, -3], "gain_per_s": 25.2, "hold_s": 0.01, "apply_at_s": 0.03},
                "f7c6829439762646f61efe9ada1a59c7"),
    "plan": ({"h": 3, "t_sample_s": 0.03, "apply_at_s": 0.03, "u": [0.1] * 9, "gain_per_s": 100.0, "hold_s": 0.01},
             "8e6c67fe7b867d6bd69600300ef2c8b6"),
}
DESCRIBE_KINDS_SHA = "7b51c0f5e6c4a7a2b6b4c55084919634"


def _sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()[:32]


def test_no_transport_module_names_a_system():
    named = [f"{path.name}:{number}: {line.strip()}"
             for path in sorted((ROOT / "transport").glob("*.py")) if path.name != BRIDGE_WIRE
             for number, line in enumerate(path.read_text().splitlines(), start=1) if SYSTEM_WORDS.search(line)]
    assert not named, "the transport layer names a system:\n" + "\n".join(named)


def test_the_defaults_are_the_registrys_default_system():
    system = make_system(DEFAULT_KIND)
    assert codec.DEFAULT_LAYOUT == system.wire_layout()
    assert graph.GRAPH is graph.graph_for(system.agents) and graph.ROBOTS == system.agents
    assert graph.GRAPH.robot_commands() == tuple(f"command/robot/{i}" for i in system.agents)
    with pytest.raises(ValueError, match="installed already"):
        codec.install_default_layout(make_system("cdpr6").wire_layout())
    codec.install_default_layout(system.wire_layout())  # the same one again: accepted


@pytest.mark.parametrize("kind", sorted(MESSAGES))
def test_the_default_systems_bytes_are_unchanged(kind):
    body, expected = MESSAGES[kind]
    data = codec.encode_outgoing(kind, sender="sensor", seq=7, t_s=0.03, deliver_s=0.04, body=body)
    assert _sha(data) == expected
    assert data == codec.encode(codec.make_message(kind, sender="sensor", seq=7, t_s=0.03, deliver_s=0.04, body=body))
    assert codec.decode(data).to_wire() == codec.decode(data, codec.DEFAULT_LAYOUT).to_wire()
    assert _sha(codec.describe_kinds().encode()) == DESCRIBE_KINDS_SHA


def test_a_message_of_another_layouts_size_is_refused_by_shape():
    six = make_system("cdpr6").wire_layout()
    data = codec.encode_outgoing("measurement", sender="sensor", seq=1, t_s=0.0, deliver_s=0.0,
                                 body={"h": 0, "t_sample_s": 0.0, "q": Q}, layout=codec.DEFAULT_LAYOUT)
    with pytest.raises(codec.CodecError, match=r"measurement.q: expected 6 numbers, got 9") as refused:
        codec.decode(data, six)
    assert refused.value.reason == "shape"
    command = codec.encode_outgoing("command", sender="agent-6", seq=1, t_s=0.0, deliver_s=0.0, layout=six,
                                    body={"robot": 6, "h": 0, "u": [0.1], "gain_per_s": 1.0, "hold_s": 0.01,
                                          "apply_at_s": 0.0})
    with pytest.raises(codec.CodecError) as refused:
        codec.decode(command)
    assert refused.value.reason in ("range", "shape")


def test_the_codec_alone_asks_for_a_layout_until_the_registry_installs_one():
    script = (
        "from skytow.transport import codec\n"
        "try:\n"
        "    codec.decode(b'\\x80')\n"
        "except RuntimeError as error:\n"
        "    print('refused:', error)\n"
        "import skytow.plant\n"
        "from skytow.plant.system import default_system\n"
        "assert codec.DEFAULT_LAYOUT == default_system().wire_layout()\n"
        "print('installed', codec.DEFAULT_LAYOUT.n_q, codec.DEFAULT_LAYOUT.agents)\n")
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "refused: transport.codec: no default wire layout: import skytow.plant" in done.stdout
    assert "installed 9 (1, 2, 3)" in done.stdout


# -- the gain design of another system is cached on disk as the Fly-Crane's is -------------------


@pytest.mark.parametrize("kind, radius", [("camera4", 7.0), ("cdpr6", 0.36)])
def test_another_systems_gain_design_is_cached_by_content(tmp_path, monkeypatch, kind, radius):
    from skytow.agents import design_cache, gain

    monkeypatch.setenv(design_cache.CACHE_DIR_ENV, str(tmp_path))
    monkeypatch.delenv(design_cache.NO_CACHE_ENV, raising=False)
    design_cache.take_computed()
    system = make_system(kind)
    q_ref, options = system.q_ref_default(), {"radius": radius, "samples": 30, "seed": 0}
    direct = gain.estimate_mu_system(system, q_ref, **options)
    first = design_cache.estimate_mu_system(system, q_ref, **options)
    assert [item["samples"] for item in design_cache.take_computed()] == [30]
    second = design_cache.estimate_mu_system(make_system(kind), q_ref, **options)
    assert design_cache.take_computed() == []  # read from the file
    for estimate in (first, second):
        assert estimate.mu_hat.hex() == direct.mu_hat.hex()
        assert estimate.e_h_at_max.tobytes() == direct.e_h_at_max.tobytes()
    stored = json.loads(next((tmp_path / design_cache.SUBFOLDER).glob("*.json")).read_text())
    assert stored["inputs"]["kind"] == kind and stored["estimate"]["mu_hat"] == direct.mu_hat
    for change in ({"radius": radius * 1.01}, {"seed": 1}):  # every input is in the key
        design_cache.estimate_mu_system(system, q_ref, **(options | change))
    design_cache.estimate_mu_system(system, q_ref + 1e-3, **options)
    assert len(design_cache.take_computed()) == 3
    monkeypatch.setenv(design_cache.NO_CACHE_ENV, "1")
    design_cache.estimate_mu_system(system, q_ref, **options)
    assert design_cache.take_computed() == []  # computed, neither read nor recorded as cached


# -- delay prediction needs only h, A_q and the continued inverse: it works for the CDPR --------


def test_prediction_makes_the_cdpr_online_gain_converge_at_half_a_period_of_latency(capsys):
    from skytow.cli.main import main as skytow
    from skytow.system.scenario import SCENARIO_DIR

    def final(*options):
        assert skytow(["simulate", str(SCENARIO_DIR / "cdpr6-far.toml"), "--strategy", "online", "--latency-ms", "5",
                       "--periods", "30", "--json", *options]) == 0
        return json.loads(capsys.readouterr().out)["error_norm"]

    stalled, predicted = final(), final("--compensation", "predict")
    assert stalled[-1] > 0.1  # applied on arrival, half a period late: the online gain stalls
    assert predicted[-1] < 1e-12 and predicted[0] == stalled[0]


@pytest.mark.live
def test_a_cdpr_runs_bus_is_recorded_and_replays_bit_for_bit(tmp_path, capsys):
    """--record-bus decodes each part's messages with its system's layout and graph (a six-agent
    run's commands on command/robot/4..6), and skytow replay finds every node equal."""
    from skytow.cli.main import main as skytow
    from skytow.system.scenario import SCENARIO_DIR

    assert skytow(["run", str(SCENARIO_DIR / "cdpr6-near.toml"), "--strategy", "offline", "--periods", "5",
                   "--record-bus", "--quiet", "--out", str(tmp_path), "--run-id", "bus"]) == 0
    capsys.readouterr()
    assert skytow(["replay", str(tmp_path / "bus")]) == 0
    out = capsys.readouterr().out
    assert "8 of 8 nodes equal bit for bit" in out and "agent-6" in out, out[-2000:]


def test_the_cdprs_cross_product_is_numpys_to_the_bit():
    from skytow.plant.cdpr import _cross

    rng = np.random.default_rng(3)
    for _ in range(500):
        a, w = rng.normal(size=3) * 10.0 ** rng.uniform(-3, 3), rng.normal(size=(6, 3)) * 10.0 ** rng.uniform(-3, 3)
        assert np.cross(a, w).tobytes() == _cross(a, w).tobytes()
