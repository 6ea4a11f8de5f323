"""skytow installs one top-level name, ``skytow`` (docs/architecture.md, "Installed names"):
a user's environment that already has a package called ``transport``, ``results`` or ``cli``
keeps it, and skytow's commands still work beside it.

The wheel is built from this checkout (pip fetches setuptools for the build, as `make` does),
installed with ``--no-deps`` into a fresh venv that first gets its own ``transport`` and
``results``; the dependencies (numpy, zenoh, ...) come from the test environment's
site-packages, appended after the venv's own so they cannot shadow it (and without its .pth
files, so the checkout's editable install is not what answers)."""

from __future__ import annotations

import shutil
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
OURS = ("transport", "plant", "sensor", "agents", "system", "nodes", "orchestrator", "results", "bench", "cli",
        "scenarios")

pytestmark = pytest.mark.live


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    # From a copy of the tracked files: a build in the checkout would leave build/ there.
    source = tmp_path_factory.mktemp("source")
    tracked = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    for name in filter(None, tracked.decode().split("\0")):
        if (REPO / name).is_file():
            (source / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / name, source / name)
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps",
                            "--disable-pip-version-check", "-w", str(out), str(source)],
                           capture_output=True, text=True, timeout=300)
    assert built.returncode == 0, built.stderr[-3000:]
    (path,) = out.glob("skytow-*.whl")
    return path


def test_the_wheel_holds_one_top_level_name(wheel):
    import zipfile

    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert tops == {"skytow"}, tops
    assert "skytow/__init__.py" not in names, "skytow is a namespace package: no __init__.py"
    for package in OURS:
        assert f"skytow/{package}/__init__.py" in names or package == "scenarios", package
    assert "skytow/scenarios/paper-far-online.toml" in names


def test_skytow_installs_and_runs_beside_another_transport_and_results(wheel, tmp_path):
    env_dir = tmp_path / "venv"
    venv.EnvBuilder(with_pip=True).create(env_dir)
    python = env_dir / "bin" / "python"
    site = Path(subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               capture_output=True, text=True, check=True).stdout.strip())
    # The user's own packages, with the names skytow used to install.
    for name in ("transport", "results", "cli"):
        (site / name).mkdir()
        (site / name / "__init__.py").write_text(f"OWNER = 'the user, not skytow: {name}'\n")
    installed = subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-deps", "--no-index",
                                "--disable-pip-version-check", str(wheel)], capture_output=True, text=True, timeout=300)
    assert installed.returncode == 0, installed.stderr[-3000:]
    (site / "zz-skytow-test-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")

    probe = ("import transport, results, cli\n"
             "assert transport.OWNER.endswith('transport') and results.OWNER.endswith('results'), 'shadowed'\n"
             "import skytow.transport.codec, skytow.results.report, skytow.cli.main, skytow.system.scenario as s\n"
             "assert 'site-packages' in skytow.transport.codec.__file__, skytow.transport.codec.__file__\n"
             "print(s.load('paper-far-online').scenario.name)\n")
    done = subprocess.run([str(python), "-c", probe], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.strip() == "paper-far-online"
    # The command, and a whole short simulation from a shipped scenario named from anywhere.
    skytow = env_dir / "bin" / "skytow"
    version = subprocess.run([str(skytow), "--version"], cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert version.returncode == 0 and version.stdout.startswith("skytow "), version.stderr[-2000:]
    simulated = subprocess.run([str(skytow), "simulate", "paper-far-online", "--strategy", "offline", "--periods", "20"],
                               cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert simulated.returncode == 0, simulated.stderr[-3000:]
    assert "offline" in simulated.stdout
