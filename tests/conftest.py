"""Shared fixtures for the science-core tests: the Fly-Crane of MODEL.md, its reference
configuration q^r, the paper's sampling period, and a bounded ``skytow`` subprocess runner."""

from __future__ import annotations

import inspect
import os
import subprocess
import sys
import types
import warnings
from pathlib import Path

import numpy as np
import pytest

# Under mutmut (docs/development.md) the tests run in its mutants/ copy of the folders: there
# `skytow.<folder>` must be that copy's folder, not the checkout's that the editable install
# maps it to, or no mutant is ever imported. And mutmut picks a mutant by the module's own
# name, which it takes from the file's path (`plant.model` for plant/model.py): a function of
# a module imported as `skytow.plant.model` never matched, so no mutant was ever switched on
# and every one survived (issue 28; mutmut 3.10 stops and says so). So `skytow.<name>` is the
# copy's top-level module `<name>`, the one module under both names.
class _MutantsCopy:
    """``import skytow.X`` is ``import X`` from mutmut's copy (the current folder)."""

    def find_spec(self, fullname, path=None, target=None):
        if not fullname.startswith("skytow."):
            return None
        import importlib.util

        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec):
        import importlib

        return importlib.import_module(spec.name[len("skytow."):])

    def exec_module(self, module):
        pass  # executed under its own name by create_module


if os.environ.get("MUTANT_UNDER_TEST") is not None and "skytow" not in sys.modules:
    if os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())
    _namespace = types.ModuleType("skytow")
    _namespace.__path__ = []
    sys.modules["skytow"] = _namespace
    sys.meta_path.insert(0, _MutantsCopy())

from skytow.plant.model import FlyCrane  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
# The editable install maps skytow.<folder> to one checkout's folders by absolute path: a venv
# made in another checkout (or worktree) would test that checkout's code, silently.
_TESTED = Path(sys.modules["skytow.plant.model"].__file__).resolve().parents[1]
if _TESTED != REPO and os.environ.get("MUTANT_UNDER_TEST") is None:
    raise pytest.UsageError(f"these tests are in {REPO} but this Python's skytow is installed from {_TESTED}: "
                            f"make a venv here (make test, or pip install -e '.[test]' in {REPO})")
SCENARIOS = REPO / "scenarios"
# MODEL.md, "Reference configuration": alpha^r = 75 deg each, q_L^r = [0.5, 0.5, 0, 0, 0, 0].
ALPHA_REF_DEG = 75.0
LOAD_REF = (0.5, 0.5, 0.0, 0.0, 0.0, 0.0)
PERIOD_S = 0.01
# A bound on any single CLI run; `skytow figures` takes ~10 s on two cores.
CLI_TIMEOUT_S = 120.0

# The gain design's cache (agents/design_cache.py) of this test session: a fresh folder, so no
# test reads what another session (or the user's own runs) left, and none writes to ~/.cache.
# The processes the tests start inherit it.
if not os.environ.get("SKYTOW_CACHE_DIR"):
    import tempfile

    os.environ["SKYTOW_CACHE_DIR"] = tempfile.mkdtemp(prefix="skytow-test-cache-")


def reference_q() -> np.ndarray:
    """``q^r``, shape (9,), rad and m."""
    return np.concatenate([np.full(3, np.deg2rad(ALPHA_REF_DEG)), LOAD_REF])


@pytest.fixture(scope="session")
def model() -> FlyCrane:
    return FlyCrane()


@pytest.fixture
def q_ref() -> np.ndarray:
    # A fresh copy per test: a test that mutates it cannot leak into another.
    return reference_q()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240611)


@pytest.fixture(scope="session")
def run_cli():
    """``run_cli(*args)`` runs ``python -m skytow.cli.main *args`` in the repository root
    and returns the ``CompletedProcess`` (text stdout/stderr), never waiting longer than
    ``CLI_TIMEOUT_S``."""

    def run(*args: str, timeout_s: float = CLI_TIMEOUT_S) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "skytow.cli.main", *map(str, args)],
            cwd=REPO, capture_output=True, text=True, timeout=timeout_s,
        )

    return run


# mu_hat of the paper's far ball, rounded: the sweeps' tests give it, so no cell designs a gain.
FAR_MU = 1.983


@pytest.fixture(scope="session")
def far_scenario(tmp_path_factory):
    """The paper's far initial condition with ``mu`` given (a resolved scenario JSON)."""
    from skytow.system import scenario as scenarios

    path = tmp_path_factory.mktemp("scenario") / "far.json"
    far = scenarios.with_overrides(scenarios.load(SCENARIOS / "paper-far-online.toml"), {"control": {"mu": FAR_MU}})
    path.write_text(far.to_json())
    return path


# -- hypothesis: derandomised in CI -------------------------------------------------------
# Locally the examples are random (new ones every run, failures kept in .hypothesis/); in CI
# (CI set) they are derived from each test alone, so whether a change is caught never
# depends on luck, and a CI failure reproduces bit for bit.
from hypothesis import settings as _hypothesis_settings  # noqa: E402

_hypothesis_settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
if os.environ.get("CI"):
    _hypothesis_settings.load_profile("ci")


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    """In CI a skipped test is a finding, not a footnote: list every skip under a banner."""
    if not os.environ.get("CI"):
        return
    skipped = terminalreporter.stats.get("skipped", [])
    if not skipped:
        return
    terminalreporter.section(f"CI: {len(skipped)} TEST(S) SKIPPED: their checks did not run", sep="!", red=True)
    for report in skipped:
        location = report.nodeid or (report.location[0] if report.location else "?")
        reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
        terminalreporter.write_line(f"SKIPPED IN CI: {location}: {reason}", red=True, bold=True)


# -- the live layer ----------------------------------------------------------------------
# A test that starts a process or opens a Zenoh session is marked ``live``: the fast layer is
# ``pytest -m "not live"``. The mark is found, not written by hand: a test is live when its
# code, its fixtures' code, or any project function or class they reach (followed by name
# through globals and module attributes) uses one of these.
LIVE_USES = {"subprocess": None, "multiprocessing": None, "zenoh": {"open"}}  # module -> attributes (None: any)
_LIVE = object()


def _project_object(obj) -> bool:
    module = getattr(obj, "__module__", None) if not isinstance(obj, types.ModuleType) else obj.__name__
    path = getattr(sys.modules.get(module), "__file__", None) if module else None
    return bool(path) and Path(path).resolve().is_relative_to(REPO) and ".venv" not in Path(path).parts


def _codes(code: types.CodeType):
    yield code
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            yield from _codes(const)


def _tests_module(name: str) -> types.ModuleType | None:
    """The helper module ``tests/<name>.py`` (imported), or None: the import inside a test
    finds it there, so the live mark has to look there too."""
    if not name.isidentifier() or name.startswith("test_") or not (REPO / "tests" / f"{name}.py").is_file():
        return None
    import importlib

    from skytow.transport import strategy

    # Looking must not change the session: a helper may register on import (toy_strategy.py
    # registers its strategy, which then shows in every "expected 'offline' or 'online'").
    registered = dict(strategy._REGISTRY)
    try:
        return importlib.import_module(name)
    finally:
        strategy._REGISTRY.clear()
        strategy._REGISTRY.update(registered)


class _LiveFinder:
    def __init__(self) -> None:
        self.known: dict[int, bool] = {}

    def reaches(self, obj) -> bool:
        if id(obj) in self.known:
            return self.known[id(obj)]
        self.known[id(obj)] = False  # a cycle adds nothing
        self.known[id(obj)] = found = any(self._step(target) for target in self._targets(obj))
        return found

    def _targets(self, obj):
        obj = inspect.unwrap(obj) if callable(obj) else obj
        if isinstance(obj, type):
            for member in vars(obj).values():
                member = member.fget if isinstance(member, property) else getattr(member, "__func__", member)
                if isinstance(member, types.FunctionType):
                    yield member
            return
        if not isinstance(obj, types.FunctionType):
            return
        for cell in obj.__closure__ or ():
            try:
                yield cell.cell_contents
            except ValueError:
                pass
        for code in _codes(obj.__code__):
            names = set(code.co_names)
            for name in names:
                # A global, or a module imported inside the function (``import subprocess``,
                # ``from bench import transport``: both names are in co_names), or one of this
                # folder's helper modules imported inside it before anything imported it
                # (``from faultkit import bus_run`` in a file run alone: issue 28).
                target = obj.__globals__.get(name, sys.modules.get(name))
                if target is None:
                    target = _tests_module(name)
                if isinstance(target, types.ModuleType):
                    yield from self._module_targets(target, names)
                elif target is not None and target is not _LIVE:  # the finder's own sentinel is no use
                    yield target

    def _module_targets(self, module: types.ModuleType, names: set[str], depth: int = 0):
        uses = LIVE_USES.get(module.__name__.partition(".")[0], ())
        if uses is None or (uses and names & uses):
            yield _LIVE
        elif _project_object(module) and depth < 3:
            for attr in names & set(vars(module)):
                target = getattr(module, attr)
                if isinstance(target, types.ModuleType):
                    yield from self._module_targets(target, names, depth + 1)
                else:
                    yield target

    def _step(self, target) -> bool:
        if target is _LIVE:
            return True
        return (isinstance(target, (types.FunctionType, type)) and _project_object(target)
                and self.reaches(target))


def pytest_configure(config):
    config.addinivalue_line("markers", "live: starts processes or opens Zenoh sessions (found in conftest.py; "
                                       'the fast layer is pytest -m "not live")')


def pytest_collection_modifyitems(config, items):
    finder = _LiveFinder()
    for item in items:
        function = getattr(item, "function", None)
        fixtures = [definition.func for name, definitions in getattr(item, "_fixtureinfo").name2fixturedefs.items()
                    if name != "_fast_layer_guard" for definition in definitions] if hasattr(item, "_fixtureinfo") else []
        if any(finder.reaches(obj) for obj in [function, *fixtures] if obj is not None):
            item.add_marker(pytest.mark.live)


@pytest.fixture(autouse=True)
def _fast_layer_guard(request, monkeypatch):
    """A test left in the fast layer that starts a process or opens a Zenoh session after all
    gets a warning naming it (mark it ``@pytest.mark.live``); the test itself runs on."""
    if request.node.get_closest_marker("live"):
        yield
        return
    started: list[str] = []
    popen_init = subprocess.Popen.__init__

    def spy(self, args, *rest, **kwargs):
        started.append(f"process {args if isinstance(args, str) else ' '.join(map(str, args))[:80]!r}")
        popen_init(self, args, *rest, **kwargs)

    monkeypatch.setattr(subprocess.Popen, "__init__", spy)
    zenoh = sys.modules.get("zenoh")
    if zenoh is not None:
        zenoh_open = zenoh.open

        def open_spy(*args, **kwargs):
            started.append("a Zenoh session")
            return zenoh_open(*args, **kwargs)

        monkeypatch.setattr(zenoh, "open", open_spy)
    yield
    if started:
        warnings.warn(pytest.PytestWarning(f"{request.node.nodeid} is in the fast layer but started {started[0]}: "
                                           "mark it @pytest.mark.live"))


# -- mutation testing: one module's tests ------------------------------------------------
# mutmut takes its test selection from pyproject.toml ([tool.mutmut], every core module's
# fast tests). SKYTOW_MUTATION_TESTS narrows it to the tests of the module being mutated
# (space-separated node-id prefixes: files or single tests), so each mutant runs only those:
#   SKYTOW_MUTATION_TESTS="tests/test_plant_node.py tests/test_plant.py" mutmut run "plant.node*"
@pytest.hookimpl(specname="pytest_collection_modifyitems", trylast=True)
def pytest_collection_modifyitems_for_mutation_testing(config, items):
    prefixes = os.environ.get("SKYTOW_MUTATION_TESTS", "").split()
    if not prefixes:
        return
    kept = [item for item in items if item.nodeid.startswith(tuple(prefixes))]
    if not kept:
        raise pytest.UsageError(f"SKYTOW_MUTATION_TESTS={' '.join(prefixes)!r} selects none of the {len(items)} "
                                "collected tests: give test files or node ids, e.g. tests/test_plant_node.py")
    config.hook.pytest_deselected(items=[item for item in items if item not in kept])
    items[:] = kept
