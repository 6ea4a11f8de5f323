"""A system outside the package, named by import path (``[system] kind = "module:Class"``,
docs/systems.md "Adding a system"): a planar two-winch crane written into a temporary folder,
run by ``skytow simulate`` and ``skytow run`` as real processes (the node processes import it
through PYTHONPATH too), and the errors a user sees for a path that names no system."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skytow.plant import system as systems
from skytow.system import scenario as scenarios
from skytow.system.scenario import ScenarioError

SKYTOW = str(Path(sys.executable).parent / "skytow")
MODULE = "skytow_test_twowinch"
KIND = f"{MODULE}:TwoWinch"
# A sim-time run of two strategies (four and five node processes, 20 periods) took 4.2 s on an
# idle machine and 148 s beside a load of 20 on two cores: the bound lets the slow one finish
# (pytest-timeout's own is raised for it).
RUN_TIMEOUT_S = 540.0
SIMULATE_TIMEOUT_S = 240.0
# Both strategies reach rounding level in 20 periods (2.3e-16 printed by both, this session).
CONVERGED = 1e-12

# A point mass in the x-z plane hanging from two winches at (-2, 3) and (2, 3) m: q = (x, z),
# p the two cable lengths |q - a_i|, A_q's row i the unit vector from anchor i to the mass.
# Square, so its plant is the inverse of h continued from the last q (SquareContinuation).
SOURCE = '''
"""A planar two-winch crane (the test's system): q = (x, z) m, p = the two cable lengths."""
import numpy as np

from skytow.plant.model import GRAVITY_M_S2
from skytow.plant.system import Coordinate, SquareContinuation, System

ANCHORS_M = np.array([[-2.0, 3.0], [2.0, 3.0]])


class TwoWinch(SquareContinuation, System):
    coordinates = (Coordinate("x", "m", 1.0e3), Coordinate("z", "m", 1.0e3))
    agents = (1, 2)
    rows_per_agent = 1
    p_name = "cable length"
    divergence_bound = 2.0

    def __init__(self, mass_kg=1.0):
        self.mass_kg = float(mass_kg)

    @classmethod
    def from_config(cls, *, load_mass_kg=1.0, **_unused):
        return cls(mass_kg=load_mass_kg)

    def q_ref_default(self):
        return np.array([0.0, 1.0])

    def positions_and_jacobian_single(self, q, *, with_jacobian=True):
        d = np.asarray(q, dtype=float) - ANCHORS_M
        lengths = np.sqrt(np.einsum("ij,ij->i", d, d))
        return lengths, (d / lengths[:, None] if with_jacobian else None)

    def cable_tensions(self, q, p=None):
        pull = ANCHORS_M - self.vector("q", q, 2)
        pull /= np.linalg.norm(pull, axis=1)[:, None]
        return np.linalg.solve(pull.T, [0.0, self.mass_kg * GRAVITY_M_S2])

    def drawing(self, q, p):
        anchors = np.insert(ANCHORS_M, 1, 0.0, axis=1)
        mass = np.array([q[0], 0.0, q[1]])
        return {"points": np.vstack([anchors, mass]),
                "segments": np.stack([anchors, np.broadcast_to(mass, (2, 3))], axis=1)}


NOT_A_SYSTEM = object


class NotASystem:
    pass
'''

SCENARIO = '''
[scenario]
name = "twowinch-near"

[system]
kind = "{kind}"

[reference]
q = [0.0, 1.0]

[initial]
e0 = [0.2, -0.1]

[control]
strategy = "offline"
period_s = 0.01
periods = 20
radius = 0.3
samples = 200
seed = 0
'''


@pytest.fixture
def plugin(tmp_path):
    """The module's folder, a scenario writer and the env and cwd the commands run with (a
    folder that holds neither: the module is importable through PYTHONPATH only)."""
    folder = tmp_path / "plugins"
    folder.mkdir()
    (folder / f"{MODULE}.py").write_text(SOURCE)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def scenario(kind: str = KIND) -> Path:
        path = tmp_path / f"scenario-{abs(hash(kind))}.toml"
        path.write_text(SCENARIO.format(kind=kind))
        return path

    path = os.pathsep.join(p for p in (str(folder), os.environ.get("PYTHONPATH", "")) if p)
    return folder, scenario, os.environ | {"PYTHONPATH": path}, elsewhere


@pytest.fixture
def imported(plugin, monkeypatch):
    """The plug-in importable in this process too (forgotten again after the test)."""
    monkeypatch.syspath_prepend(str(plugin[0]))
    yield plugin
    sys.modules.pop(MODULE, None)
    systems._load_class.cache_clear()


def skytow(*args, env, cwd, timeout_s) -> subprocess.CompletedProcess:
    return subprocess.run([SKYTOW, *map(str, args)], env=env, cwd=cwd, capture_output=True, text=True,
                          timeout=timeout_s)


# -- in process ---------------------------------------------------------------------------------


def test_an_import_path_names_the_class_and_the_system_takes_it_as_its_kind(imported):
    system = systems.make_system(f" {MODULE} : TwoWinch ")
    assert type(system).__name__ == "TwoWinch" and system.kind == KIND
    assert (system.n_q, system.n_p, system.square, system.q_names) == (2, 2, True, ("x", "z"))
    # Nothing of what only the Fly-Crane has, unless the class says so.
    assert not (system.dynamic_plant or system.paths or system.ros2_bridge) and system.mu_kernel is None
    assert system.reference_from((75.0, 75.0, 75.0), (0.5,) * 6) is None
    np.testing.assert_allclose(system.cable_tensions([0.0, 1.0]), [np.hypot(2, 2) * 9.81 / 4] * 2, rtol=1e-12)
    scenario = scenarios.load(imported[1]())
    assert scenario.system.kind == KIND and scenario.q_ref.tolist() == [0.0, 1.0]


@pytest.mark.parametrize(("old", "new", "message"), [
    ("[reference]", '[plant]\nmodel = "dynamic"\n[reference]',
     f"the dynamic plant is the Fly-Crane's; a {KIND} runs the kinematic plant"),
    ("q = [0.0, 1.0]", "alpha_deg = [70.0, 70.0, 70.0]",
     f"alpha_deg and load are the Fly-Crane's; a {KIND} takes q = \\[x, z\\]"),
])
def test_what_the_system_does_not_declare_is_refused_naming_it(imported, old, new, message):
    path = imported[1]()
    path.write_text(path.read_text().replace(old, new))
    with pytest.raises(ScenarioError, match=message):
        scenarios.load(path)


# -- as real processes --------------------------------------------------------------------------


def _final_error(stdout: str, pattern: str) -> float:
    found = re.search(pattern, stdout, re.MULTILINE)
    assert found, stdout
    return float(found.group(1))


@pytest.mark.parametrize("strategy", ["offline", "online"])
def test_skytow_simulate_runs_the_plugin_system_to_rounding_level(plugin, strategy):
    _, scenario, env, cwd = plugin
    done = skytow("simulate", scenario(), "--strategy", strategy, env=env, cwd=cwd, timeout_s=SIMULATE_TIMEOUT_S)
    assert done.returncode == 0, done.stderr
    assert "|e(0)| = 0.2236" in done.stdout
    assert _final_error(done.stdout, r"\|e\(NT\)\| = (\S+)") < CONVERGED
    assert "time to |e| < 1e-6: never" not in done.stdout


@pytest.mark.timeout(RUN_TIMEOUT_S + 60)
def test_skytow_run_starts_the_plugin_systems_nodes_and_converges(plugin, tmp_path):
    _, scenario, env, cwd = plugin
    done = skytow("run", scenario(), "--out", tmp_path / "runs", env=env, cwd=cwd, timeout_s=RUN_TIMEOUT_S)
    assert done.returncode == 0, done.stdout + done.stderr
    # plant, sensor and the system's two agents; online adds the planner
    assert "twowinch-near offline: starting 4 node processes" in done.stderr
    for strategy in ("offline", "online"):
        row = rf"^twowinch-near\s+{strategy}\s+ok\s+0\.224\s+(\S+)\s+0\.03 s\s+21\s+0\s+0\s+42\b"
        assert _final_error(done.stdout, row) < CONVERGED


def _bad(plugin, kind: str, *, importable: bool = True):
    _, scenario, env, cwd = plugin
    if not importable:
        env = {name: value for name, value in env.items() if name != "PYTHONPATH"}
    return scenario(kind), env, cwd


HOW = (r'expected one of flycrane, cdpr6, camera4 \(cdpr for cdpr6\) or the import path "package.module:ClassName" '
       r"of a class deriving from skytow.plant.system.System, its module importable by the orchestrator and by "
       r"every node process \(put its folder on PYTHONPATH\)$")


@pytest.mark.parametrize(("kind", "importable", "why"), [
    (KIND, False, f"cannot import module '{MODULE}' \\(No module named '{MODULE}'\\)"),
    (f"{MODULE}:TwoWinches", True, f"module '{MODULE}' \\(.*{MODULE}.py\\) has no 'TwoWinches'"),
    (f"{MODULE}:NotASystem", True, f"the class {MODULE}.NotASystem does not derive from skytow.plant.system.System"),
    (f"{MODULE}:ANCHORS_M", True, f"{MODULE}.ANCHORS_M is a ndarray, not a class"),
    ("twowinch", True, "not a known system"),
    ("two winch:TwoWinch", True, 'not a known system, and not an import path "package.module:ClassName"'),
])
def test_a_kind_that_names_no_system_says_the_key_the_value_and_the_fix(plugin, kind, importable, why):
    path, env, cwd = _bad(plugin, kind, importable=importable)
    done = skytow("simulate", path, env=env, cwd=cwd, timeout_s=SIMULATE_TIMEOUT_S)
    assert done.returncode == 2 and not done.stdout
    assert re.fullmatch(rf"skytow simulate: {re.escape(str(path))}: \[system\] kind = {re.escape(repr(kind))}: "
                        rf"{why}; {HOW}", done.stderr.strip()), done.stderr


def test_skytow_run_refuses_an_unimportable_module_before_starting_any_node(plugin, tmp_path):
    path, env, cwd = _bad(plugin, KIND, importable=False)
    done = skytow("run", path, "--out", tmp_path / "runs", env=env, cwd=cwd, timeout_s=SIMULATE_TIMEOUT_S)
    assert done.returncode == 2
    assert f"[system] kind = '{KIND}': cannot import module '{MODULE}'" in done.stderr
    assert "PYTHONPATH" in done.stderr and "starting" not in done.stderr
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())


@pytest.mark.parametrize(("command", "message"), [
    (("run", "--ros2"), f"--ros2: the ROS 2 bridge's topics are the Fly-Crane's (its load pose and three robots, "
                        f"docs/ros2.md); {{name}} is a {KIND}: run it without --ros2"),
    (("simulate", "--plant", "dynamic"), f"overrides: [plant] model = 'dynamic': the dynamic plant is the "
                                         f"Fly-Crane's; a {KIND} runs the kinematic plant"),
])
def test_the_command_line_refuses_what_the_system_does_not_declare(plugin, tmp_path, command, message):
    _, scenario, env, cwd = plugin
    path = scenario()
    done = skytow(command[0], path, *command[1:], "--out", tmp_path / "runs", env=env, cwd=cwd,
                  timeout_s=SIMULATE_TIMEOUT_S)
    assert done.returncode == 2 and message.format(name=path.name) in done.stderr, done.stderr
