"""The dynamic plant's own sampled-loop stability (docs/dynamic.md, "The gain the dynamic plant
allows"): the sampled closed loop ``u_h = -(kT / T) A_q(q_h) (q_h - q^r)`` linearised at rest
at ``q^r``, its spectral radius per period against ``kT`` and against ``T``, and the gain
``k_dyn`` both strategies are capped at on this plant.

The linearisation is of the continuous plant (the RHS of :mod:`plant.dynamic`, its inner
loop, setpoint shaping, cables and feedforward), by central differences at rest with
``u = 0``: ``dy/dt = A_c y + B_c u``, ``q = C y``. The held command over one period then
gives ``y_(h+1) = A_d y_h + B_d u_h`` with ``[A_d B_d] = expm([[A_c, B_c], [0, 0]] T)``
(exact for the linear model; RK4 at the plant's step agrees to 1e-4 in the radius,
:func:`rk4_period_map_radius`), so one linearisation serves every ``kT`` and every ``T``.
Near rest the shaping's limits are inactive (the shaped setpoint follows the command through
its linear, 400 rad/s stage), so the small-signal loop is what the tests fit runs against.

The loop's stability depends on where it is linearised: at the paper's far start (cable 3 at
0.78 N static) the largest stable kT is 0.139, at q^r 0.938. So the cap is taken along the
segment from q0 to q^r (:func:`schedule`): ``kT_cap(s) = min(kT_max(s) / GAIN_MARGIN,
kT_best(q^r))``, half the largest stable gain there (a gain margin of 2, 6 dB), never above
the fastest decay at q^r; ``k_dyn T`` is its smallest value (the static offline gain's cap),
and the online planner caps ``k_h`` at the cap where it is (:meth:`GainSchedule.cap_at`).
It is computed once per plant and start and cached on disk, keyed by their content
(:func:`cache_dir`: ``$SKYTOW_CACHE_DIR`` or ``~/.cache/skytow``, folder ``dynamic-gain``;
delete it to recompute).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# A bump of this invalidates every cached analysis (the kernel or the analysis changed).
ANALYSIS_VERSION = 2
GAIN_MARGIN = 2.0
# The online planner's margin: it chooses k_h per sample where it is, so it takes the fastest
# decay the linearised loop predicts there, within this gain margin of the stability limit.
ONLINE_GAIN_MARGIN = 1.2
FINITE_DIFFERENCE = 1e-7
# kT grid of the analysis (log-spaced; the largest stable kT is refined by bisection).
KT_GRID = np.unique(np.concatenate([np.geomspace(1e-3, 2.0, 60), [0.005, 0.01, 0.02, 0.023, 0.05, 0.1, 0.25, 1.0]]))
# Periods (s) at which kT = 1 is examined; the shortest stable one is refined by bisection.
PERIOD_GRID_S = np.geomspace(0.005, 1.0, 30)
# Eigenvalues within this of 1 are the linearisation's neutral directions (the quaternion's
# norm, an unused observer): not modes of the loop.
NEUTRAL = 1e-6


@dataclass(frozen=True)
class Linearisation:
    a_c: np.ndarray  # (n, n)
    b_c: np.ndarray  # (n, 9)
    c: np.ndarray  # (9, n): dq / dy
    jacobian: np.ndarray  # (9, 9): A_q(q^r), the law's matrix


def linearise(model, q_ref, params) -> Linearisation:
    """``A_c, B_c, C`` of the dynamic plant at rest at ``q_ref`` (central differences)."""
    from skytow.plant import dynamic
    from skytow.plant.dynamic_plant import configuration, rest_state

    par, verts = params.packed(model), np.ascontiguousarray(model.vertices_b, dtype=float)
    rest, _ = rest_state(model, q_ref, params)
    n, h = rest.size, FINITE_DIFFERENCE
    a_c, b_c, c = np.zeros((n, n)), np.zeros((n, 9)), np.zeros((9, n))
    zero = np.zeros(9)

    def q_of(y):
        y = y.copy()
        y[dynamic.QUAT] /= np.linalg.norm(y[dynamic.QUAT])
        return configuration(model, y)[0]

    for k in range(n):
        kick = np.zeros(n)
        kick[k] = h
        a_c[:, k] = (dynamic.rhs(rest + kick, zero, par, verts)[0] - dynamic.rhs(rest - kick, zero, par, verts)[0]) / (2 * h)
        c[:, k] = (q_of(rest + kick) - q_of(rest - kick)) / (2 * h)
    for k in range(9):
        kick = np.zeros(9)
        kick[k] = h
        b_c[:, k] = (dynamic.rhs(rest, kick, par, verts)[0] - dynamic.rhs(rest, -kick, par, verts)[0]) / (2 * h)
    return Linearisation(a_c=a_c, b_c=b_c, c=c, jacobian=np.asarray(model.jacobian(q_ref), dtype=float))


def _flow(lin: Linearisation, seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """``(e^(A t), int_0^t e^(A s) ds B)`` of the linear plant over ``t`` seconds."""
    from scipy.linalg import expm

    n, m = lin.b_c.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = lin.a_c, lin.b_c
    phi = expm(block * seconds)
    return phi[:n, :n], phi[:n, n:]


def period_map(lin: Linearisation, period_s: float, delay_s: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A_d, B_1, B_2)``: one period of the linear plant when the command of sample h applies
    ``delay_s`` after ``t_h`` (0 <= d < T): ``y_(h+1) = A_d y_h + B_1 u_(h-1) + B_2 u_h``."""
    if not 0.0 <= delay_s < period_s:
        raise ValueError(f"delay_s: expected 0 <= d < T = {period_s} s, got {delay_s}")
    a_d, _ = _flow(lin, period_s)
    a_late, b_2 = _flow(lin, period_s - delay_s)
    if delay_s == 0.0:
        return a_d, np.zeros_like(b_2), b_2
    _, gamma = _flow(lin, delay_s)
    return a_d, a_late @ gamma, b_2


def closed_loop(lin: Linearisation, a_d, b_1, b_2, kt: float, period_s: float) -> np.ndarray:
    """The closed loop's matrix under ``u_h = -(kT / T) A_q C y_h`` (with the last command as a
    state when the command is delayed)."""
    law = (kt / period_s) * lin.jacobian @ lin.c
    if not np.any(b_1):
        return a_d - b_2 @ law
    n, m = b_1.shape
    matrix = np.zeros((n + m, n + m))
    matrix[:n, :n], matrix[:n, n:] = a_d - b_2 @ law, b_1
    matrix[n:, :n] = -law
    return matrix


def spectral(matrix: np.ndarray) -> tuple[float, float]:
    """The largest |eigenvalue| (neutral ones left out) and its angle (rad per period)."""
    eigenvalues = np.linalg.eigvals(matrix)
    eigenvalues = eigenvalues[np.abs(eigenvalues - 1) > NEUTRAL]
    dominant = eigenvalues[np.argmax(np.abs(eigenvalues))]
    return float(abs(dominant)), float(abs(np.angle(dominant)))


def radius(lin: Linearisation, kt: float, period_s: float, maps=None, delay_s: float = 0.0) -> float:
    maps = maps if maps is not None else period_map(lin, period_s, delay_s)
    return spectral(closed_loop(lin, *maps, kt, period_s))[0]


def _bisect(stable, low: float, high: float, steps: int = 30) -> float:
    """The boundary between ``stable(low)`` and ``not stable(high)`` (geometric bisection)."""
    for _ in range(steps):
        middle = math.sqrt(low * high)
        low, high = (middle, high) if stable(middle) else (low, middle)
    return low


@dataclass(frozen=True)
class DynamicGain:
    """The analysis of one plant at one period (what ``skytow stability --plant dynamic``
    prints and what the runs are capped at)."""

    period_s: float
    kt: list  # the grid
    radii: list  # per kT
    mode_rad_s: list  # the dominant mode's frequency per kT (angle / T)
    kt_max: float | None  # the largest stable kT (None: none stable on the grid)
    kt_best: float
    rate_best: float
    kt_dyn: float
    rate_dyn: float
    delay_s: float  # the command's delay after its sample in this analysis
    periods_s: list  # the period grid for kT = 1
    radii_kt1: list
    shortest_period_kt1_s: float | None  # the shortest period at which kT = 1 is stable
    rate_kt1_at_shortest: float | None
    margin: float
    seconds: float
    key: str = ""
    cached: bool = False

    @property
    def k_dyn_per_s(self) -> float:
        return self.kt_dyn / self.period_s

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def analyse(model, q_ref, params, period_s: float, *, delay_s: float = 0.0, periods: bool = True) -> DynamicGain:
    """The radius against kT at ``period_s`` and (``periods``) against T at kT = 1, each with
    the command applied ``delay_s`` after its sample (see the module)."""
    start = time.perf_counter()
    lin = linearise(model, q_ref, params)
    maps = period_map(lin, period_s, delay_s)
    radii, modes = [], []
    for kt in KT_GRID:
        r, angle = spectral(closed_loop(lin, *maps, kt, period_s))
        radii.append(r)
        modes.append(angle / period_s)
    radii_arr = np.array(radii)
    stable = radii_arr < 1.0

    def stable_at(kt):
        return radius(lin, kt, period_s, maps) < 1.0

    # the largest kT below which every kT is stable (the stable set from 0 up)
    unstable = np.nonzero(~stable)[0]
    if stable[0]:
        first = int(unstable[0]) if unstable.size else len(KT_GRID)
        kt_max = (float(KT_GRID[-1]) if first == len(KT_GRID)
                  else _bisect(stable_at, KT_GRID[first - 1], KT_GRID[first], steps=20))
    else:
        kt_max = None
    best = int(np.argmin(radii_arr))
    low, high = KT_GRID[max(best - 1, 0)], KT_GRID[min(best + 1, len(KT_GRID) - 1)]
    kt_best = _golden(lambda kt: radius(lin, kt, period_s, maps), low, high, steps=25)
    rate_best = radius(lin, kt_best, period_s, maps)
    kt_dyn = kt_best if kt_max is None else min(kt_best, kt_max / GAIN_MARGIN)
    rate_dyn = radius(lin, kt_dyn, period_s, maps)
    grid_t = PERIOD_GRID_S[PERIOD_GRID_S > delay_s] if periods else PERIOD_GRID_S[:0]
    radii_kt1 = [radius(lin, 1.0, t, delay_s=delay_s) for t in grid_t]
    # the shortest period from which on kT = 1 is stable at every longer period of the grid
    shortest, rate_short = None, None
    stable_t = np.array(radii_kt1) < 1.0
    if stable_t.size and stable_t[-1]:
        unstable_t = np.nonzero(~stable_t)[0]
        if not unstable_t.size:
            shortest = float(grid_t[0])
        else:
            last = int(unstable_t[-1])
            shortest = 1.0 / _bisect(lambda inv: radius(lin, 1.0, 1.0 / inv, delay_s=delay_s) < 1.0,
                                     1.0 / grid_t[last + 1], 1.0 / grid_t[last], steps=16)
        rate_short = radius(lin, 1.0, shortest, delay_s=delay_s)
    return DynamicGain(period_s=period_s, kt=KT_GRID.tolist(), radii=radii, mode_rad_s=modes, kt_max=kt_max,
                       kt_best=kt_best, rate_best=rate_best, kt_dyn=kt_dyn, rate_dyn=rate_dyn,
                       periods_s=grid_t.tolist(), radii_kt1=radii_kt1, delay_s=delay_s, shortest_period_kt1_s=shortest,
                       rate_kt1_at_shortest=rate_short, margin=GAIN_MARGIN, seconds=time.perf_counter() - start)


def largest_stable_kt(model, q, params, period_s: float, delay_s: float = 0.0) -> float:
    """The largest kT below which every kT is stable, the loop linearised at rest at ``q``
    (the gain-only part of :func:`analyse`, for the points along a run's way to q^r)."""
    lin = linearise(model, q, params)
    maps = period_map(lin, period_s, delay_s)

    def stable_at(kt):
        return radius(lin, kt, period_s, maps) < 1.0

    grid = np.geomspace(1e-3, 2.0, 40)
    stable = np.array([stable_at(kt) for kt in grid])
    if not stable[0]:
        return 0.0
    unstable = np.nonzero(~stable)[0]
    if not unstable.size:
        return float(grid[-1])
    first = int(unstable[0])
    return _bisect(stable_at, grid[first - 1], grid[first], steps=16)


@dataclass(frozen=True)
class GainSchedule:
    """``k_dyn`` along the segment from ``q0`` to ``q^r`` (where a regulation run goes): at
    each point ``s`` (0 at q^r, 1 at q0) the largest stable kT of the loop linearised there,
    and the cap ``kT_cap(s) = min(kT_max(s) / GAIN_MARGIN, kT_best(q^r))``; ``kt_dyn`` the
    smallest cap on the segment (the static offline gain's cap)."""

    q_ref: list
    q0: list
    s: list
    kt_max: list
    kt_cap: list
    kt_online: list
    kt_dyn: float
    at_ref: DynamicGain
    seconds: float
    key: str = ""
    cached: bool = False

    def cap_at(self, q, *, online: bool = False) -> float:
        """The cap (kT) at ``q``: at ``q``'s projection ``s`` on the segment (clamped to it), the
        smaller of the caps at the two points around ``s`` (conservative between them)."""
        q_ref, q0 = np.asarray(self.q_ref), np.asarray(self.q0)
        span = q0 - q_ref
        norm = float(span @ span)
        s = 0.0 if norm == 0 else float(np.clip((np.asarray(q) - q_ref) @ span / norm, 0.0, 1.0))
        upper = min(int(np.searchsorted(self.s, s)), len(self.s) - 1)
        caps = self.kt_online if online else self.kt_cap
        return float(min(caps[upper], caps[max(upper - 1, 0)]))

    def to_dict(self) -> dict:
        data = dataclasses.asdict(self)
        data["at_ref"] = self.at_ref.to_dict()
        return data


SEGMENT_POINTS = (0.0, 0.25, 0.5, 0.75, 0.875, 0.95, 1.0)


def schedule(model, q_ref, q0, params, period_s: float, delay_s: float = 0.0, *, periods: bool = False) -> GainSchedule:
    start = time.perf_counter()
    q_ref, q0 = np.asarray(q_ref, dtype=float), np.asarray(q0, dtype=float)
    at_ref = analyse(model, q_ref, params, period_s, delay_s=delay_s, periods=periods)
    kt_max, caps, online = [], [], []
    for s in SEGMENT_POINTS:
        largest = (at_ref.kt_max or 0.0) if s == 0.0 else largest_stable_kt(model, q_ref + s * (q0 - q_ref), params, period_s,
                                                                                   delay_s)
        kt_max.append(largest)
        caps.append(min(largest / GAIN_MARGIN, at_ref.kt_best))
        online.append(min(largest / ONLINE_GAIN_MARGIN, at_ref.kt_best))
    return GainSchedule(q_ref=q_ref.tolist(), q0=q0.tolist(), s=list(SEGMENT_POINTS), kt_max=kt_max, kt_cap=caps,
                        kt_online=online,
                        kt_dyn=min(caps), at_ref=at_ref, seconds=time.perf_counter() - start)


def _golden(function, low: float, high: float, steps: int = 40) -> float:
    """The minimiser of a unimodal ``function`` on ``[low, high]`` (golden section)."""
    ratio = (math.sqrt(5) - 1) / 2
    a, b = low, high
    c, d = b - ratio * (b - a), a + ratio * (b - a)
    fc, fd = function(c), function(d)
    for _ in range(steps):
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - ratio * (b - a)
            fc = function(c)
        else:
            a, c, fc = c, d, fd
            d = a + ratio * (b - a)
            fd = function(d)
    return (a + b) / 2


def cache_dir() -> Path:
    """Where analyses are kept: ``$SKYTOW_CACHE_DIR/dynamic-gain`` or ``~/.cache/skytow/dynamic-gain``."""
    root = os.environ.get("SKYTOW_CACHE_DIR")
    return (Path(root) if root else Path.home() / ".cache" / "skytow") / "dynamic-gain"


def cache_key(model, q_ref, params, period_s: float, delay_s: float = 0.0, periods: bool = False) -> str:
    content = {"version": ANALYSIS_VERSION, "period_s": float(period_s), "delay_s": float(delay_s), "periods": periods, "online_margin": ONLINE_GAIN_MARGIN,
               "q_ref": [float(x) for x in np.asarray(q_ref, dtype=float)],
               "model": [float(model.edge_m), float(model.cable_m), float(model.load_mass_kg)],
               "params": {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(params).items()}}
    return hashlib.sha256(json.dumps(content, sort_keys=True).encode()).hexdigest()[:20]


def dynamic_gain(model, q_ref, q0, params, period_s: float, delay_s: float = 0.0, *, periods: bool = False,
                 use_cache: bool = True) -> GainSchedule:
    """:func:`schedule`, from the on-disk cache when this plant was analysed before (keyed by
    the plant's parameters, its geometry, q^r, q0 and T)."""
    key = cache_key(model, list(q_ref) + list(q0), params, period_s, delay_s, periods)
    path = cache_dir() / f"{key}.json"
    if use_cache and path.is_file():
        try:
            data = json.loads(path.read_text())
            data.update(key=key, cached=True)
            data["at_ref"] = DynamicGain(**data["at_ref"])
            return GainSchedule(**data)
        except (ValueError, TypeError, KeyError):
            pass  # a damaged or older entry: computed again and rewritten
    result = dataclasses.replace(schedule(model, q_ref, q0, params, period_s, delay_s, periods=periods), key=key)
    if use_cache:
        keep_json(path, result.to_dict())
    return result


def keep_json(path: Path, data: dict) -> None:
    """Write a cache entry whole or not at all (a reader meanwhile sees the old one or none); a
    read-only home keeps nothing, and the analysis is simply done again next time."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(json.dumps(data))
        tmp.replace(path)
    except OSError:
        pass


def rk4_period_map_radius(model, q_ref, params, period_s: float, kt: float) -> float:
    """The same radius from the kernel's own RK4 over one period (the cross-check): the
    one-period map of the sampled closed loop differentiated by central differences."""
    from skytow.plant import dynamic
    from skytow.plant.dynamic_plant import configuration, rest_state

    par, verts = params.packed(model), np.ascontiguousarray(model.vertices_b, dtype=float)
    steps = int(round(period_s / params.step_s))
    jacobian = np.asarray(model.jacobian(q_ref), dtype=float)

    def one_period(y):
        y = y.copy()
        y[dynamic.QUAT] /= np.linalg.norm(y[dynamic.QUAT])
        q, _ = configuration(model, y)
        u = -(kt / period_s) * jacobian @ (q - q_ref)
        dynamic.integrate(y, u, par, verts, t0_s=0.0, dt_s=period_s / steps, steps=steps,
                          acc=dynamic.new_accumulators(), events=np.zeros((8, 3)), n_events=0, taut=np.ones(6))
        return y

    rest, _ = rest_state(model, q_ref, params)
    matrix = np.zeros((rest.size, rest.size))
    for k in range(rest.size):
        kick = np.zeros(rest.size)
        kick[k] = FINITE_DIFFERENCE
        matrix[:, k] = (one_period(rest + kick) - one_period(rest - kick)) / (2 * FINITE_DIFFERENCE)
    return spectral(matrix)[0]
