"""The online planner's prediction of the dynamic response (docs/dynamic.md, "The online
planner predicts the dynamic plant"): near ``q^r`` the centralized planner commands the plant
it knows, not a kinematic one.

The design model is the dynamic plant linearised at rest at ``q^r`` (its inner loop, setpoint
shaping, cables and feedforward: :func:`plant.dynamic_stability.linearise`) and held over one
period with the loop's own command delay ``d`` (:func:`plant.dynamic_stability.period_map`):
``y_(h+1) = A_d y_h + B_1 u_(h-1) + B_2 u_h``, ``e_h = C y_h``. Two directions of the
linearisation are left out, both exact: the quaternion's norm (the plant keeps it at 1) and,
with the static load-share feedforward, the tension observer's nine states (nothing reads
them). From it, once per plant (a Riccati equation each, well under a second):

- a Kalman filter that predicts the plant's whole state (robots' and platform's velocities,
  the shaped setpoints, the inner loops' references) from the measured ``q_h`` and the
  commands it sent; a sample whose measurement never came (lost) is predicted through with
  the command the robots then ran (none: their hold expired);
- the linear-quadratic gain ``K`` of that model, with the weight ``C^T C`` on the error over
  every future sample and ``RHO`` on the command: ``u_h = -K [y_hat_h; u_(h-1)]`` minimises
  the predicted ``sum |e|^2 + RHO |u|^2`` over the next samples (an infinite horizon), the
  command chosen from the predicted dynamic response rather than from the kinematic one.

Far from ``q^r`` the linear model does not hold (the shaping's acceleration limits bind, the
cables' geometry changes): there the planner keeps its kinematic line search, capped and
shaped (:class:`agents.dynamic_command.DynamicPlannerLaw`), while the filter already runs, and
it switches to the predicted response below ``SWITCH_ERROR`` (after ``SETTLE_SAMPLES``
filtered samples, so the prediction has converged). Per sample the cost is two products of
the reduced state (57 numbers) with a matrix, a few microseconds.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

# The command weight of the quadratic cost (e in rad and m, u in m/s): measured on the far
# paper run at 3 ms latency and 5% loss (docs/dynamic.md).
RHO = 1e-4
# The filter's noise model: process noise on every state plus the command channel, and the
# measurement's (the sensor is exact by default; a small number keeps the filter well posed).
PROCESS_NOISE = 1e-6
COMMAND_NOISE = 1e-4
MEASUREMENT_NOISE = 1e-8
# Below this |e| (the linear regime) the planner commands from the predicted response.
SWITCH_ERROR = 1e-3
SETTLE_SAMPLES = 10
# A bump of this invalidates every cached design.
DESIGN_VERSION = 1


@dataclass(frozen=True)
class ResponseDesign:
    """The matrices of the module, on the reduced state (``basis`` maps it to the plant's)."""

    a: np.ndarray  # (n, n) A_d
    b_1: np.ndarray  # (n, 9): the previous command's share of the period
    b_2: np.ndarray  # (n, 9): this command's
    c: np.ndarray  # (9, n)
    k: np.ndarray  # (9, n + 9): u = -k [y; u_prev]
    l: np.ndarray  # (n, 9): the filter's gain (current estimate)
    period_s: float
    delay_s: float
    rate_control: float  # spectral radius of the controlled model (state feedback)
    rate_filter: float  # of the filter's error
    seconds: float

    def to_dict(self) -> dict:
        return {f.name: (getattr(self, f.name).tolist() if isinstance(getattr(self, f.name), np.ndarray)
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}


def reduced_basis(model, q_ref, params, lin) -> np.ndarray:
    """Orthonormal columns (67, n): the state without the quaternion's norm and, when nothing
    reads them, the tension observer's states."""
    from skytow.plant import dynamic
    from skytow.plant.dynamic_plant import rest_state

    rest, _ = rest_state(model, q_ref, params)
    quat = rest[dynamic.QUAT] / np.linalg.norm(rest[dynamic.QUAT])
    # the three unit directions orthogonal to the rest quaternion
    _, _, vt = np.linalg.svd(quat[None, :])
    quat_basis = vt[1:].T  # (4, 3)
    observer = range(dynamic.F_HAT.start, dynamic.F_HAT.stop)
    others = [i for i in range(dynamic.STATE_SIZE) if not dynamic.QUAT.start <= i < dynamic.QUAT.stop]
    drop_observer = not np.any(lin.a_c[np.ix_([i for i in range(dynamic.STATE_SIZE) if i not in observer], list(observer))])
    if drop_observer:
        others = [i for i in others if i not in observer]
    columns = []
    for i in others:
        column = np.zeros(dynamic.STATE_SIZE)
        column[i] = 1.0
        columns.append(column)
    for j in range(3):
        column = np.zeros(dynamic.STATE_SIZE)
        column[dynamic.QUAT] = quat_basis[:, j]
        columns.append(column)
    return np.array(columns).T


def design(model, q_ref, params, period_s: float, delay_s: float = 0.0, *, rho: float = RHO,
           noise_std: float = 0.0) -> ResponseDesign:
    """The filter and the gain of the module for the plant ``params`` at ``q_ref``, the
    measurement's noise ``noise_std`` per coordinate (``[sensor] noise_std``)."""
    from scipy.linalg import solve_discrete_are

    from skytow.plant import dynamic_stability as ds

    start = time.perf_counter()
    lin = ds.linearise(model, q_ref, params)
    basis = reduced_basis(model, q_ref, params, lin)
    reduced = ds.Linearisation(a_c=basis.T @ lin.a_c @ basis, b_c=basis.T @ lin.b_c, c=lin.c @ basis,
                               jacobian=lin.jacobian)
    a, b_1, b_2 = ds.period_map(reduced, period_s, delay_s)
    n, m = b_2.shape
    c = reduced.c
    big_a = np.zeros((n + m, n + m))
    big_a[:n, :n], big_a[:n, n:] = a, b_1
    big_b = np.vstack([b_2, np.eye(m)])
    big_c = np.hstack([c, np.zeros((9, m))])
    weight = big_c.T @ big_c + 1e-8 * np.eye(n + m)
    p = solve_discrete_are(big_a, big_b, weight, rho * np.eye(m))
    k = np.linalg.solve(rho * np.eye(m) + big_b.T @ p @ big_b, big_b.T @ p @ big_a)
    noise = PROCESS_NOISE * np.eye(n) + COMMAND_NOISE * (b_2 @ b_2.T)
    measurement = max(MEASUREMENT_NOISE, noise_std ** 2) * np.eye(9)
    p_f = solve_discrete_are(a.T, c.T, noise, measurement)
    l_gain = p_f @ c.T @ np.linalg.inv(c @ p_f @ c.T + measurement)
    rate_control = float(np.max(np.abs(np.linalg.eigvals(big_a - big_b @ k))))
    filter_eigs = np.linalg.eigvals(a - a @ l_gain @ c)
    rate_filter = float(np.max(np.abs(filter_eigs[np.abs(filter_eigs - 1) > ds.NEUTRAL])))
    return ResponseDesign(a=a, b_1=b_1, b_2=b_2, c=c, k=k, l=l_gain, period_s=period_s, delay_s=delay_s,
                          rate_control=rate_control, rate_filter=rate_filter, seconds=time.perf_counter() - start)


class ResponsePredictor:
    """The planner's running prediction of the plant (mutable: one per planner)."""

    def __init__(self, response: ResponseDesign, q_ref, *, switch_error: float = SWITCH_ERROR,
                 settle_samples: int = SETTLE_SAMPLES):
        self.d = response
        self.q_ref = np.asarray(q_ref, dtype=float)
        self.switch_error = switch_error
        self.settle_samples = settle_samples
        self.reset()

    def reset(self) -> None:
        n, m = self.d.b_2.shape
        self.y = np.zeros(n)  # y_hat_(h|h-1)
        self.u_prev = np.zeros(m)
        self.h = None  # the sample the prediction is for
        self.near = 0  # consecutive filtered samples below the switch error
        self.predicted_samples = 0
        self.lost_samples = 0

    def _propagate(self, u: np.ndarray) -> None:
        self.y = self.d.a @ self.y + self.d.b_1 @ self.u_prev + self.d.b_2 @ u
        self.u_prev = u

    def measure(self, h: int, q_h: np.ndarray) -> np.ndarray:
        """The filtered state at sample ``h`` from ``q_h``; the samples since the last one
        whose measurement never came are predicted through with no command (the robots'
        hold expired)."""
        if self.h is not None:
            zero = np.zeros_like(self.u_prev)
            for _ in range(max(0, h - self.h)):
                self._propagate(zero)
                self.lost_samples += 1
        e = np.asarray(q_h, dtype=float) - self.q_ref
        self.y = self.y + self.d.l @ (e - self.d.c @ self.y)
        self.h = h
        self.near = self.near + 1 if float(np.linalg.norm(e)) < self.switch_error else 0
        return e

    def active(self) -> bool:
        return self.near > self.settle_samples

    def command(self) -> np.ndarray:
        """``u_h = -K [y_hat_h; u_(h-1)]`` (counted in ``predicted_samples``)."""
        self.predicted_samples += 1
        return -self.d.k @ np.concatenate([self.y, self.u_prev])

    def sent(self, u: np.ndarray) -> None:
        """The command that went out for the sample just measured: the prediction moves to the next."""
        self._propagate(np.asarray(u, dtype=float))
        self.h = self.h + 1


def cached_design(model, q_ref, params, period_s: float, delay_s: float = 0.0, *, noise_std: float = 0.0,
                  use_cache: bool = True) -> ResponseDesign:
    """:func:`design`, from the dynamic plant's on-disk cache when this plant was designed for
    before (:func:`plant.dynamic_stability.cache_dir`, keyed by the plant, q^r, T, d and this
    module's weights)."""
    import hashlib
    import json

    from skytow.plant import dynamic_stability as ds

    key = hashlib.sha256(json.dumps({
        "analysis": ds.cache_key(model, q_ref, params, period_s, delay_s), "version": DESIGN_VERSION,
        "weights": [RHO, PROCESS_NOISE, COMMAND_NOISE, MEASUREMENT_NOISE, noise_std]}).encode()).hexdigest()[:20]
    path = ds.cache_dir() / f"response-{key}.json"
    if use_cache and path.is_file():
        try:
            data = json.loads(path.read_text())
            return ResponseDesign(**{name: (np.asarray(value) if isinstance(value, list) else value)
                                     for name, value in data.items()})
        except (ValueError, TypeError, KeyError):
            pass  # a damaged or older entry: designed again and rewritten
    result = design(model, q_ref, params, period_s, delay_s, noise_std=noise_std)
    if use_cache:
        ds.keep_json(path, result.to_dict())
    return result
