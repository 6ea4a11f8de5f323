"""The system seam: what every layer above the plant needs to know about the robots and the
load they move, and the registry that picks one by name (``[system] kind``).

A :class:`System` is the paper's class of systems (Ass. 1 and its non-square extension): a
configuration ``q`` of ``n_q`` coordinates, robot coordinates ``p = h(q)`` of ``n_p`` entries,
the Jacobian ``A_q = dh/dq`` (``n_p x n_q``), and agents that each own some rows of ``A_q``
(and the same entries of ``p`` and of the velocity ``u = dp/dt``). It says how the kinematic
plant moves (:meth:`System.forward`: the configuration the robots' coordinates ``p`` put the
load in), where the model holds (:meth:`System.check`, the static tensions), the reference
configuration, the names and units of ``q``, and what to draw.

The laws (:mod:`agents.laws`) use :attr:`System.model`, a kinematics object with
``agents``, ``positions_and_jacobian_single(q)``, ``positions(q)``, ``jacobian(q)``,
``inverse(p, q_near)`` and ``agent_position_and_rows(q, agent)``; for the Fly-Crane it is :class:`plant.model.FlyCrane`
itself (its numbers unchanged), for a new system usually the system object.

The systems: ``flycrane`` (:mod:`plant.flycrane_system`, the paper's), ``cdpr6`` (also
``cdpr``; :mod:`plant.cdpr`, a six-cable parallel robot), ``camera4`` (:mod:`plant.camera`, a
four-cable camera, the first non-square one). Any other system is a module with a class like
these, named in its scenarios by import path, ``[system] kind = "package.module:ClassName"``: no
line here (docs/systems.md).
"""

from __future__ import annotations

import functools
import importlib
import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from skytow.plant.model import (IK_CONTINUATION_STEP_M, IK_MAX_ITERATIONS, IK_MAX_JUMP, IK_TOLERANCE_M, KinematicsError,
                                _as_vector, newton_solve)


@dataclass(frozen=True)
class Coordinate:
    """One coordinate of ``q``: its name, unit, and the bound the wire holds it to
    (``|value| <= limit``, or ``< limit`` when ``strict``)."""

    name: str
    unit: str
    limit: float
    strict: bool = False


class Kinematics(Protocol):
    """What the laws and the plant call on :attr:`System.model` (the module docstring): the
    Fly-Crane's :class:`plant.model.FlyCrane`, another system's usually the system itself."""

    agents: tuple[int, ...]

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True): ...

    def positions(self, q) -> np.ndarray: ...

    def jacobian(self, q) -> np.ndarray: ...

    def inverse(self, p, q_near) -> np.ndarray: ...

    def agent_position_and_rows(self, q, agent: int): ...


class System:
    """The interface every system implements (see the module docstring). Subclasses set the
    class attributes and implement :meth:`positions_and_jacobian_single` and :meth:`forward`;
    the rest has working defaults for a square system whose agents own one row each."""

    kind: str = ""
    coordinates: tuple[Coordinate, ...] = ()
    agents: tuple[int, ...] = ()
    # Rows of A_q (and entries of p, u) per agent: agent i owns rows rows_per_agent*(i-1) ..
    rows_per_agent: int = 1
    # |e| past which a run has diverged whatever it does after (results.report): twice the
    # outer ball of the system's far scenario (the Fly-Crane's r2 = 0.5, MODEL.md).
    divergence_bound: float = 1.0
    p_unit: str = "m"
    p_name: str = "p"  # what an entry of p is ("robot position", "cable length")

    # -- capabilities: what only some systems have (each layer asks these, never the kind) --
    # The dynamic plant (plant/dynamic*.py: thrusts, the cables' elasticity, the stability
    # analysis; [plant] model = "dynamic") is built for this system.
    dynamic_plant: bool = False
    # [path] (agents.reference: waypoints, tracking, `skytow path check`) is written for it.
    paths: bool = False
    # The ROS 2 bridge's topics (docs/ros2.md: a load pose and its robots) publish it.
    ros2_bridge: bool = False
    # The trace keeps the robots' coordinates p per sample (and names q's columns in its JSON);
    # a system whose traces predate the seam (the Fly-Crane's) keeps its bytes without them.
    trace_keeps_p: bool = True

    @classmethod
    def from_config(cls, **_unused):
        """The system with its scenario's ``[system]`` keys (a class takes the ones it uses)."""
        return cls()

    def reference_from(self, alpha_deg, load) -> np.ndarray | None:
        """``q^r`` from ``[reference] alpha_deg`` and ``load`` (the Fly-Crane's own spelling of
        its reference), or None: this system takes only ``[reference] q`` (default
        :meth:`q_ref_default`)."""
        return None

    @property
    def mu_kernel(self):
        """The kinematics object the star-structured batch of (19) (``agents.gain.estimate_mu``)
        runs on, whose digits are the paper's, or None: the gain design is the generic
        ``agents.gain.estimate_mu_system`` over this system's own ``h``."""
        return None

    # -- sizes and names ---------------------------------------------------------------
    @property
    def n_q(self) -> int:
        return len(self.coordinates)

    @property
    def n_p(self) -> int:
        return self.rows_per_agent * len(self.agents)

    @property
    def square(self) -> bool:
        return self.n_q == self.n_p

    @property
    def q_names(self) -> tuple[str, ...]:
        return tuple(c.name for c in self.coordinates)

    @property
    def q_units(self) -> tuple[str, ...]:
        return tuple(c.unit for c in self.coordinates)

    def agent_rows(self, agent: int) -> slice:
        """The rows of ``A_q`` (entries of ``p`` and ``u``) agent ``agent`` (1-based) owns."""
        if agent not in self.agents:
            raise ValueError(f"agent: expected one of {self.agents}, got {agent!r}")
        k = self.rows_per_agent
        return slice(k * (agent - 1), k * agent)

    def u_names(self) -> tuple[str, ...]:
        """A name per entry of ``u`` (trace columns): ``u_<agent>_<axis>`` or ``u_<agent>``."""
        if self.rows_per_agent == 1:
            return tuple(f"u_{i}" for i in self.agents)
        axes = "xyz"[: self.rows_per_agent] if self.rows_per_agent <= 3 else [str(j) for j in range(self.rows_per_agent)]
        return tuple(f"u_{i}_{a}" for i in self.agents for a in axes)

    # -- kinematics ---------------------------------------------------------------------
    @property
    def model(self):
        """The kinematics object the laws and the plant use (module docstring)."""
        return self

    def positions_and_jacobian_single(self, q, *, with_jacobian: bool = True):
        raise NotImplementedError

    def positions(self, q) -> np.ndarray:
        """``p = h(q)``, shape (n_p,)."""
        return self.model.positions_and_jacobian_single(self.vector("q", q, self.n_q), with_jacobian=False)[0]

    def jacobian(self, q) -> np.ndarray:
        """``A_q``, shape (n_p, n_q)."""
        return self.model.positions_and_jacobian_single(self.vector("q", q, self.n_q))[1]

    def agent_position_and_rows(self, q, agent: int):
        """Agent ``agent``'s entries of ``p`` and its own rows of ``A_q``."""
        p, jac = self.positions_and_jacobian_single(q)
        rows = self.agent_rows(agent)
        return p[rows], jac[rows]

    def branch_signature(self, q, jacobian) -> tuple[float, ...]:
        """Numbers whose signs name the branch of ``h^-1`` that ``q`` (``A_q`` there
        ``jacobian``) is on: a prediction (agents.predict) that changes one left the branch.
        A square system's default: ``(det A_q,)``."""
        return (float(np.linalg.det(jacobian)),)

    def sigma_min(self, q) -> float:
        """Smallest singular value of ``A_q`` (distance to a singularity)."""
        return float(np.linalg.svd(self.model.jacobian(q), compute_uv=False)[-1])

    def forward(self, p, q_near) -> np.ndarray:
        """The kinematic plant's forward map: where the robots' coordinates ``p`` put the load,
        on the branch of ``q_near`` (a square system: ``h^-1`` continued from ``q_near``)."""
        return self.model.inverse(p, q_near)

    def positions_and_jacobian_batch(self, q, *, with_jacobian: bool = True):
        """``h`` (M, n_p) and ``A_q`` (M, n_p, n_q) for ``q`` of shape (M, n_q) (a loop here;
        a system with a vectorised kernel overrides it)."""
        rows = [self.positions_and_jacobian_single(x, with_jacobian=with_jacobian) for x in np.asarray(q, dtype=float)]
        p = np.array([row[0] for row in rows]).reshape(len(rows), self.n_p)
        return p, (np.array([row[1] for row in rows]).reshape(len(rows), self.n_p, self.n_q) if with_jacobian else None)

    def forward_batch(self, p, q_near):
        """:meth:`forward` for a batch, ``p`` (M, n_p) from ``q_near`` (M, n_q): the
        configurations (M, n_q) and whether each was found (a failed one keeps ``q_near``)."""
        p, q_near = np.asarray(p, dtype=float), np.asarray(q_near, dtype=float)
        q, found = q_near.copy(), np.zeros(len(p), dtype=bool)
        for k in range(len(p)):
            try:
                q[k], found[k] = self.forward(p[k], q_near[k]), True
            except KinematicsError:
                pass
        return q, found

    def slack_m(self, q, p) -> np.ndarray:
        """Per cable, how much longer its length in ``p`` is than the distance it spans at ``q``
        (m, >= 0; zeros where ``p = h(q)``, every system whose plant keeps ``p = h(q)``)."""
        return np.zeros(self.n_p)

    # -- statics and workspace ---------------------------------------------------------
    def cable_tensions(self, q, p=None) -> np.ndarray:
        """The static tensions (N) at ``q`` (with the robots' coordinates ``p`` where they
        differ from ``h(q)``); a negative entry: the configuration cannot hang as modelled."""
        raise NotImplementedError

    def feasible(self, q, p=None) -> bool:
        """Whether the cables can hold the load at ``q``: every tension >= 0."""
        return bool(np.min(self.cable_tensions(q, p)) >= 0.0)

    def check(self, q) -> str | None:
        """Why ``q`` is outside the system's workspace (the wire bounds, finite numbers), or None."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self.n_q,):
            return f"q: expected {self.n_q} numbers ({', '.join(self.q_names)}), got shape {q.shape}"
        for value, c in zip(q.tolist(), self.coordinates):
            if not math.isfinite(value) or (abs(value) >= c.limit if c.strict else abs(value) > c.limit):
                return f"q {c.name} = {value!r} {c.unit}: expected |{c.name}| {'<' if c.strict else '<='} {c.limit:g}"
        return None

    def q_ref_default(self) -> np.ndarray:
        raise NotImplementedError

    # -- drawing -------------------------------------------------------------------------
    def drawing(self, q, p) -> dict:
        """What the recording draws at ``q``: ``points`` (k, 3) and ``segments`` (j, 2, 3), m."""
        return {"points": np.zeros((0, 3)), "segments": np.zeros((0, 2, 3))}

    # -- helpers -------------------------------------------------------------------------
    @staticmethod
    def vector(name: str, value, length: int) -> np.ndarray:
        """``value`` as a float array of shape (length,), finite (a ValueError naming ``name``)."""
        return _as_vector(name, value, length)

    def wire_layout(self):
        """The codec's vector sizes and bounds for a run of this system
        (:class:`transport.codec.WireLayout`)."""
        from skytow.transport.codec import WireLayout

        return WireLayout.of(self)


class SquareContinuation:
    """``inverse(p, q_near)`` for a square system: Newton's method on ``h(q) = p`` with the
    robots moved to ``p`` on a straight line in steps of at most ``IK_CONTINUATION_STEP_M``
    (the algorithm of :meth:`plant.model.FlyCrane.inverse`, for any ``n``)."""

    def inverse(self, p, q_near, *, max_step_m: float = IK_CONTINUATION_STEP_M) -> np.ndarray:
        p = System.vector("p", p, self.n_p)
        q = System.vector("q_near", q_near, self.n_q).copy()
        start = self.positions_and_jacobian_single(q, with_jacobian=False)[0]
        steps = max(1, int(np.ceil(float(np.max(np.abs(p - start))) / max_step_m)))
        for step in range(1, steps + 1):
            previous = q
            q = self.newton(start + (step / steps) * (p - start), q, context=f"continuation step {step}/{steps}")
            jump = float(np.max(np.abs(q - previous)))
            if jump > IK_MAX_JUMP:
                raise KinematicsError(
                    f"{self.kind} inverse kinematics (continuation step {step}/{steps}) jumped by {jump:.3g} in q: "
                    f"another branch, near a singularity (sigma_min(A_q) = {self.sigma_min(previous):.3g})")
        return q

    def forward_batch(self, p, q_near):
        """Newton's method for a batch, ``h(q) = p`` (M, n_p) from ``q_near`` (M, n_q), one
        dense solve per iteration for the whole batch (the gain design's steps are short: no
        continuation); returns ``(q, converged)``."""
        q = np.array(q_near, dtype=float)
        p = np.asarray(p, dtype=float)
        for _ in range(IK_MAX_ITERATIONS):
            position, jac = self.positions_and_jacobian_batch(q)
            residual = position - p
            converged = np.max(np.abs(residual), axis=1) <= IK_TOLERANCE_M
            if converged.all():
                break
            try:
                q = q - np.linalg.solve(jac, residual[..., None])[..., 0]
            except np.linalg.LinAlgError:
                q = q - np.array([np.linalg.lstsq(j, r, rcond=None)[0] for j, r in zip(jac, residual)])
        position = self.positions_and_jacobian_batch(q, with_jacobian=False)[0]
        converged = np.all(np.isfinite(q), axis=1) & (np.max(np.abs(position - p), axis=1) <= IK_TOLERANCE_M)
        return q, converged

    def newton(self, p: np.ndarray, q0: np.ndarray, *, context: str = "") -> np.ndarray:
        return newton_solve(self.positions_and_jacobian_single, p, q0, context=context,
                            name=f"{self.kind} inverse kinematics")


# kind -> (module, class): the built-in systems' short names. "cdpr" is the issue's spelling of
# "cdpr6". Any other system is named by its import path, "package.module:ClassName" (no line
# here: a new system is its module and its scenarios; see :func:`canonical_kind`).
REGISTRY = {
    "flycrane": ("skytow.plant.flycrane_system", "FlyCraneSystem"),
    "cdpr6": ("skytow.plant.cdpr", "Cdpr6"),
    "camera4": ("skytow.plant.camera", "Camera4"),
}
ALIASES = {"cdpr": "cdpr6"}
KINDS = tuple(REGISTRY)
# The system of a scenario with no [system] table, and the one the transport layer takes when
# it is given none (the codec's default layout, transport.codec.DEFAULT_LAYOUT, and so the
# stream graph's default agents, transport.graph.GRAPH; installed below): the paper's.
DEFAULT_KIND = "flycrane"
# How to name a system, the end of every SystemKindError.
_HOW = ('expected one of {kinds} (cdpr for cdpr6) or the import path "package.module:ClassName" of a '
        'class deriving from skytow.plant.system.System, its module importable by the orchestrator and '
        'by every node process (put its folder on PYTHONPATH)')


class SystemKindError(ValueError):
    """A ``[system] kind`` that names no system; the message names the key, the value and the fix."""


def _kind_error(kind, why: str) -> SystemKindError:
    return SystemKindError(f"[system] kind = {kind!r}: {why}; {_HOW.format(kinds=', '.join(KINDS))}")


def _split_path(kind: str) -> tuple[str, str]:
    module, _, name = (part.strip() for part in kind.partition(":"))
    if not module or not name or not all(part.isidentifier() for part in module.split(".")) \
            or not name.isidentifier():
        raise _kind_error(kind, "not a known system, and not an import path \"package.module:ClassName\"")
    return module, name


def canonical_kind(kind: str) -> str:
    """``kind`` as the registry keys it: a built-in short name (an alias resolved), or an import
    path ``"package.module:ClassName"`` (white space around its parts dropped; its module is not
    imported here, :func:`system_class` does)."""
    if not isinstance(kind, str):
        raise _kind_error(kind, "expected a string")
    kind = ALIASES.get(kind, kind)
    if kind in REGISTRY:
        return kind
    if ":" not in kind:
        raise _kind_error(kind, "not a known system")
    return ":".join(_split_path(kind))


@functools.lru_cache(maxsize=None)
def _load_class(kind: str):
    module_name, name = REGISTRY[kind] if kind in REGISTRY else _split_path(kind)
    try:
        module = importlib.import_module(module_name)
    except ImportError as error:
        raise _kind_error(kind, f"cannot import module {module_name!r} ({error})") from None
    except Exception as error:  # noqa: BLE001 - the module's own failure, shown with the key that loaded it
        raise _kind_error(kind, f"importing module {module_name!r} raised {type(error).__name__}: {error}") from error
    cls = getattr(module, name, None)
    if cls is None:
        raise _kind_error(kind, f"module {module_name!r} ({getattr(module, '__file__', None)}) has no {name!r}")
    if not isinstance(cls, type):
        raise _kind_error(kind, f"{module_name}.{name} is a {type(cls).__name__}, not a class")
    if not issubclass(cls, System):
        raise _kind_error(kind, f"the class {module_name}.{name} does not derive from skytow.plant.system.System")
    return cls


def system_class(kind: str):
    """The class of the system ``kind`` (a short name or an import path; :func:`canonical_kind`),
    imported on first use; a :class:`SystemKindError` says what is missing and how to fix it."""
    return _load_class(canonical_kind(kind))


def make_system(kind: str = DEFAULT_KIND, **parameters) -> System:
    """The system ``kind`` with its scenario parameters (``[system]`` keys other than kind;
    each class takes the ones it uses, see its ``from_config``)."""
    system = system_class(kind).from_config(**parameters)
    if not system.kind:  # a system named by its import path that gives itself no short name
        system.kind = canonical_kind(kind)
    return system


@functools.lru_cache(maxsize=1)
def default_system() -> System:
    """The :data:`DEFAULT_KIND` system with its default parameters (built once)."""
    return make_system(DEFAULT_KIND)


def install_default() -> None:
    """Install :func:`default_system`'s wire layout as the codec's default (the transport layer
    names no system; ``skytow.plant``'s ``__init__`` calls this once)."""
    from skytow.transport.codec import install_default_layout

    install_default_layout(default_system().wire_layout())
