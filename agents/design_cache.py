"""The offline gain design's ``mu_hat`` (19), kept on disk by what determines it.

``mu_hat`` takes about a second per design and is the same number every time for the same
inputs: the kinematics ``h`` (the edge and cable lengths), ``q^r``, the ball's radius, the
number of samples, the seed, and the code and numpy that compute it. :func:`estimate_mu` looks
those up in the cache folder (``$SKYTOW_CACHE_DIR``, else ``$XDG_CACHE_HOME/skytow``, else
``~/.cache/skytow``; the estimates are in its ``mu_hat/``, one small JSON file each) and
computes and stores the estimate only when it is not there. The period is not part of the
key: it enters only ``k* = tau_o_bar(mu) / T`` (22), which is computed from ``mu_hat`` every
time. A stored estimate is the same bits as a computed one (JSON keeps a float's shortest
repr, which reads back exactly), so nothing downstream can tell them apart.

Another system's (:mod:`plant.system`: ``cdpr6``, ``camera4``) design,
:func:`agents.gain.estimate_mu_system`, is kept the same way (:func:`estimate_mu_system`), keyed by
its kind, ``q^r``, the ball, the samples, the seed, and the code of the estimate, of the system's
own module (its geometry is there) and of the seam under it.

Clear the cache by removing the folder (``rm -r ~/.cache/skytow``); set ``SKYTOW_NO_CACHE=1``
to neither read nor write it. A folder that cannot be written, or a file that does not parse
or does not match its key, is passed over: the estimate is then computed as without a cache.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Callable

import numpy as np

from skytow.agents import gain
from skytow.plant.model import FlyCrane

CACHE_DIR_ENV = "SKYTOW_CACHE_DIR"
NO_CACHE_ENV = "SKYTOW_NO_CACHE"
SUBFOLDER = "mu_hat"
# The code whose change may change mu_hat: the estimate and the kinematics under it.
_SOURCES = (Path(gain.__file__), Path(__file__).resolve().parents[1] / "plant" / "model.py")
FORMAT = 1

_lock = threading.Lock()
_computed: list[dict] = []  # estimates computed (not found) since the last take_computed()


def enabled() -> bool:
    """False when ``$SKYTOW_NO_CACHE`` is set to anything but "", "0", "false" or "no"."""
    return os.environ.get(NO_CACHE_ENV, "").strip().lower() in ("", "0", "false", "no")


def cache_dir() -> Path:
    """The cache folder (module docstring), whether or not it exists yet."""
    explicit = os.environ.get(CACHE_DIR_ENV, "").strip()
    if explicit:
        return Path(explicit).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "").strip()
    return (Path(xdg) if xdg else Path.home() / ".cache") / "skytow"


def _code_digest(sources=_SOURCES) -> str:
    digest = hashlib.sha256()
    for path in sources:
        digest.update(path.read_bytes())
    digest.update(np.__version__.encode())
    return digest.hexdigest()


def inputs(model: FlyCrane, q_ref, *, radius: float, samples: int, seed: int) -> dict:
    """Everything ``mu_hat`` depends on, as the JSON the key is the hash of."""
    return {"format": FORMAT, "edge_m": float(model.edge_m), "cable_m": float(model.cable_m),
            "q_ref": [float(v) for v in np.asarray(q_ref, dtype=float)], "radius": float(radius),
            "samples": int(samples), "seed": int(seed), "code": _code_digest()}


def system_inputs(system, q_ref, *, radius: float, samples: int, seed: int) -> dict:
    """Everything another system's ``mu_hat`` depends on (:func:`estimate_mu_system`), as the
    JSON the key is the hash of: ``h`` is the system's module (its geometry and kinematics) over
    the seam (``plant/system.py``), so their code is in the key with the estimate's."""
    sources = (Path(gain.__file__), Path(sys.modules[type(system).__module__].__file__),
               Path(__file__).resolve().parents[1] / "plant" / "system.py")
    return {"format": FORMAT, "kind": system.kind, "q_ref": [float(v) for v in np.asarray(q_ref, dtype=float)],
            "radius": float(radius), "samples": int(samples), "seed": int(seed), "code": _code_digest(sources)}


def key(content: dict) -> str:
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:32]


def path_for(content: dict) -> Path:
    return cache_dir() / SUBFOLDER / f"{key(content)}.json"


def _read(path: Path, content: dict) -> gain.MuEstimate | None:
    try:
        stored = json.loads(path.read_text())
        if stored["inputs"] != content:
            return None
        found = stored["estimate"]
        return gain.MuEstimate(mu_hat=float(found["mu_hat"]), radius=float(found["radius"]),
                               samples=int(found["samples"]), seed=int(found["seed"]),
                               tau_at_max=float(found["tau_at_max"]),
                               e_h_at_max=np.array(found["e_h_at_max"], dtype=float),
                               unconverged=int(found["unconverged"]), elapsed_s=float(found["elapsed_s"]))
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _write(path: Path, content: dict, estimate: gain.MuEstimate) -> bool:
    record = {"inputs": content, "estimate": {
        "mu_hat": estimate.mu_hat, "radius": estimate.radius, "samples": estimate.samples, "seed": estimate.seed,
        "tau_at_max": estimate.tau_at_max, "e_h_at_max": [float(v) for v in estimate.e_h_at_max],
        "unconverged": estimate.unconverged, "elapsed_s": estimate.elapsed_s}}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}")
        partial.write_text(json.dumps(record, indent=1) + "\n")
        os.replace(partial, path)  # whole or not at all, whoever reads it meanwhile
        return True
    except OSError:
        return False


def estimate_mu(model: FlyCrane, q_ref, *, radius: float, samples: int, seed: int = 0,
                progress: Callable[[int, int], None] | None = None) -> gain.MuEstimate:
    """:func:`agents.gain.estimate_mu`, from the cache when it holds these inputs (module
    docstring). The estimate returned is the stored one, except ``elapsed_s``: what it took
    now (the lookup, or the computation)."""
    def compute():
        return gain.estimate_mu(model, q_ref, radius=radius, samples=samples, seed=seed, progress=progress)

    if not enabled():
        return compute()
    return _cached(inputs(model, q_ref, radius=radius, samples=samples, seed=seed), compute)


def estimate_mu_system(system, q_ref, *, radius: float, samples: int, seed: int = 0,
                       progress: Callable[[int, int], None] | None = None) -> gain.MuEstimate:
    """:func:`agents.gain.estimate_mu_system` (a :mod:`plant.system` system's design), from the
    cache as :func:`estimate_mu` (keyed by :func:`system_inputs`)."""
    def compute():
        return gain.estimate_mu_system(system, q_ref, radius=radius, samples=samples, seed=seed, progress=progress)

    if not enabled():
        return compute()
    return _cached(system_inputs(system, q_ref, radius=radius, samples=samples, seed=seed), compute)


def _cached(content: dict, compute: Callable[[], gain.MuEstimate]) -> gain.MuEstimate:
    start = time.perf_counter()
    path = path_for(content)
    found = _read(path, content)
    if found is not None:
        return gain.MuEstimate(**{**found.__dict__, "elapsed_s": time.perf_counter() - start})
    estimate = compute()
    stored = _write(path, content, estimate)
    with _lock:
        _computed.append({"radius": content["radius"], "samples": content["samples"], "seed": content["seed"],
                          "elapsed_s": estimate.elapsed_s, "path": str(path) if stored else None})
    return gain.MuEstimate(**{**estimate.__dict__, "elapsed_s": time.perf_counter() - start})


def take_computed() -> list[dict]:
    """The estimates computed here (not found in the cache) since the last call, and forget them:
    what a first run pays beyond a warm one."""
    with _lock:
        taken = list(_computed)
        _computed.clear()
    return taken
