"""The layout of docs/architecture.md held: packages import only the ones below them, no
module import circle, a node process boots without orchestrator code, and no package holds
more than 35% of the non-test code."""

from __future__ import annotations

import ast
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Bottom to top: each package may import those before it (and itself), never one after it.
LAYERS = ("transport", "plant", "sensor", "agents", "system", "results", "nodes", "orchestrator", "bench", "cli")
LARGEST_SHARE = 0.35


def _modules() -> dict[str, Path]:
    modules = {}
    for package in LAYERS:
        for path in (ROOT / package).rglob("*.py"):
            name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
            modules[name.removesuffix(".__init__")] = path
    return modules


def _imports() -> dict[str, set[str]]:
    """Module -> the project modules it imports, at the top or inside a function alike."""
    modules = _modules()
    edges: dict[str, set[str]] = defaultdict(set)
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module] + [f"{node.module}.{alias.name}" for alias in node.names]
            else:
                continue
            targets = [target.removeprefix("skytow.") for target in targets]
            edges[name].update(target for target in targets if target in modules and target != name)
    return edges


def test_the_walk_sees_the_project():
    edges = _imports()
    assert len(_modules()) > 50
    assert {"system.build", "orchestrator.run"} <= edges["orchestrator.runs"]
    assert {"agents.laws", "transport.behaviour"} <= edges["agents.node"]


def test_each_package_imports_only_the_packages_below_it():
    upward = sorted(f"{module} imports {target}" for module, targets in _imports().items() for target in targets
                    if LAYERS.index(target.split(".")[0]) > LAYERS.index(module.split(".")[0]))
    assert not upward, "imports against the layering of docs/architecture.md: " + "; ".join(upward)


def test_no_module_import_circle():
    edges = _imports()
    state: dict[str, int] = {}
    circles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(edges[module]):
            if state.get(target) == 1:
                circles.append(" -> ".join(path[path.index(target):] + [target]))
            elif target not in state:
                visit(target, path + [target])
        state[module] = 2

    for module in sorted(_modules()):
        if module not in state:
            visit(module, [module])
    assert not circles, "import circles: " + "; ".join(circles)


def test_no_package_holds_more_than_its_share_of_the_code():
    lines = {package: sum(len(path.read_text().splitlines()) for path in (ROOT / package).rglob("*.py"))
             for package in LAYERS}
    total = sum(lines.values())
    over = {package: round(count / total, 3) for package, count in lines.items() if count > LARGEST_SHARE * total}
    assert not over, f"packages over {LARGEST_SHARE:.0%} of the {total} non-test lines: {over}"


@pytest.mark.parametrize("command", [["-m", "skytow.nodes.main", "plant", "--help"], ["-m", "skytow.cli.main", "node", "plant", "--help"],
                                     ["-c", "import skytow.nodes.main, skytow.nodes.service, skytow.system.build, skytow.transport.process"]],
                         ids=["python -m skytow.nodes.main --help", "skytow node --help", "what a node runs"])
def test_a_node_process_imports_no_orchestrator_code(command):
    done = subprocess.run([sys.executable, "-X", "importtime", *command], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    imported = {line.rsplit("|", 1)[-1].strip().removeprefix("skytow.") for line in done.stderr.splitlines() if line.startswith("import time:")}
    assert "system.scenario" in imported, "the walk of what was imported missed the project"
    reached = sorted(name for name in imported if name.split(".")[0] in ("orchestrator", "bench"))
    assert not reached, f"{' '.join(command)} imported {reached}"


# What transport/__init__.py and docs/architecture.md say of Zenoh and of scenarios.
ZENOH_IMPORTERS = {"transport.session", "transport.process", "transport.access", "nodes.service", "nodes.ros2_bridge", "orchestrator.run",
                   "orchestrator.external", "bench.transport", "bench.skeleton"}


def test_zenoh_is_imported_by_the_modules_that_talk_to_the_bus_and_no_other():
    importers = set()
    for name, path in _modules().items():
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([alias.name for alias in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) and node.module else [])
            if any(target == "zenoh" or target.startswith("zenoh.") for target in names):
                importers.add(name)
    assert importers == ZENOH_IMPORTERS
    text = (ROOT / "transport" / "__init__.py").read_text()
    for name in sorted(importers):
        if name.startswith("transport."):
            assert f":mod:`{name}`" in text, name


def test_the_pure_layers_never_pull_zenoh_in():
    pure = ("import skytow.transport.codec, skytow.transport.link, skytow.transport.runner, skytow.transport.graph, "
            "skytow.system.build, skytow.system.simulate")
    done = subprocess.run([sys.executable, "-c", f"{pure}\nimport sys\nprint('zenoh' in sys.modules)"], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip() == "False"


def test_the_transport_knows_no_scenario_and_no_behaviour():
    for name, targets in _imports().items():
        if name.split(".")[0] == "transport":
            assert not {t for t in targets if t.split(".")[0] in ("system", "agents", "plant", "sensor")}, name


def test_the_project_cites_its_own_docs_not_a_document_it_does_not_hold():
    """Issue 28, item 11: the design notes' section numbers were cited in 16 source files; the
    docs pages (docs/delay.md, docs/dynamic.md, docs/paths.md) state the same things."""
    absent = "SCIENCE" + "-NEXT"
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    citing = [name for name in files if (ROOT / name).is_file() and name.endswith((".py", ".md", ".toml", ".yml", "Makefile"))
              and absent in (ROOT / name).read_text(errors="replace")]
    assert citing == []
