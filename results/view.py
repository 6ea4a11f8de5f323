"""``skytow view RUN_DIR``: open a run's ``recording.rrd`` in the Rerun viewer.

The viewer is the ``rerun`` program that ships with rerun-sdk (next to this Python, or on
PATH). It needs a display: ``$DISPLAY`` (X11) or ``$WAYLAND_DISPLAY``. Without one, ``view``
says so and exits 1, unless ``--screenshot out.png`` is given: then the viewer renders
headless in a virtual X server (``xvfb-run``, Debian's xvfb) with Mesa's software Vulkan
driver (mesa-vulkan-drivers), writes the picture and quits. The viewer's own server listens
on a free loopback port only.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

from skytow.results.recording import RECORDING_NAME
from skytow.system.errors import UsageError
from skytow.transport.session import free_tcp_port

# Software rendering of the first frames takes a while on a small machine.
SCREENSHOT_TIMEOUT_S = 180.0
EXIT_NO_DISPLAY = 1


def recording_path(run_dir: str | Path) -> Path:
    """The ``.rrd`` of a run folder (or the file itself); a clear error if there is none."""
    path = Path(run_dir)
    rrd = path if path.suffix == ".rrd" else path / RECORDING_NAME
    if not rrd.is_file():
        raise UsageError(f"no recording at {rrd}; give a run folder written by 'skytow run' "
                            f"(runs/<run-id>) or an .rrd file")
    return rrd


def viewer() -> str:
    beside = Path(sys.executable).parent / "rerun"
    found = str(beside) if beside.exists() else shutil.which("rerun")
    if found is None:
        raise UsageError("the 'rerun' viewer was not found; install rerun-sdk==0.41.0 in this environment")
    return found


def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _parse_size(window_size: str) -> tuple[int, int]:
    try:
        width, height = (int(part) for part in window_size.lower().split("x"))
    except ValueError:
        raise UsageError(f"--window-size: expected WIDTHxHEIGHT like 1600x900, got {window_size!r}") from None
    return width, height


def render_screenshot(rrd: Path, png: Path, *, window_size: str) -> int:
    """Render ``rrd`` with its default blueprint to ``png``; 0 on success."""
    width, height = _parse_size(window_size)
    command = [viewer(), str(rrd), "--bind", "127.0.0.1", "--port", str(free_tcp_port()),
               "--screenshot-to", str(png), "--window-size", f"{width}x{height}"]
    if not _has_display():
        if shutil.which("xvfb-run") is None:
            print("skytow view: no display and no xvfb-run; install xvfb and mesa-vulkan-drivers "
                  "(apt-get install xvfb mesa-vulkan-drivers) to render headless", file=sys.stderr)
            return EXIT_NO_DISPLAY
        command = ["xvfb-run", "-a", "-s", f"-screen 0 {width}x{height}x24"] + command
    png.parent.mkdir(parents=True, exist_ok=True)
    png.unlink(missing_ok=True)
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=SCREENSHOT_TIMEOUT_S,
                              env=os.environ | {"XDG_RUNTIME_DIR": os.environ.get("XDG_RUNTIME_DIR", "/tmp")})
    except subprocess.TimeoutExpired:
        print(f"skytow view: the viewer did not finish the screenshot within {SCREENSHOT_TIMEOUT_S:.0f} s", file=sys.stderr)
        return 1
    if done.returncode != 0 or not png.is_file():
        print(f"skytow view: the viewer failed (status {done.returncode}):\n{done.stderr[-2000:]}", file=sys.stderr)
        return 1
    print(f"wrote {png}")
    return 0


def view_command(run_dir: str, *, screenshot: str | None = None, window_size: str = "1600x900") -> int:
    rrd = recording_path(run_dir)
    if screenshot is not None:
        return render_screenshot(rrd, Path(screenshot), window_size=window_size)
    if not _has_display():
        print(f"skytow view: no display here ($DISPLAY and $WAYLAND_DISPLAY are unset). Copy {rrd} to a machine "
              f"with a screen and run 'rerun {rrd.name}' there, or render a picture with "
              f"'skytow view {run_dir} --screenshot out.png'", file=sys.stderr)
        return EXIT_NO_DISPLAY
    return subprocess.call([viewer(), str(rrd), "--bind", "127.0.0.1", "--port", str(free_tcp_port())])
