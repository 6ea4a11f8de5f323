"""The dynamic Fly-Crane (docs/dynamic.md, model D2): a rigid platform on six elastic cables
that can go slack, three robots with mass, thrust limits and a velocity-tracking inner loop.

State, ``y : ndarray, shape (67,)`` (``STATE_SIZE``), maximal coordinates in the world frame W:

    y[0:3]   x_L    platform centroid (m)            y[3:6]   v_L      its velocity (m/s)
    y[6:10]  eta_L  unit quaternion (w, x, y, z)     y[10:13] omega_B  body rate (rad/s, in B)
    y[13:22] p      robot positions [p_1; p_2; p_3]  y[22:31] v        robot velocities
    y[31:40] r      the inner loops' position references (``dr_i = u_i``; while robot i's
                    thrust is saturated ``dr_i = v_i``, the error ``r_i - p_i`` frozen: anti-windup)
    y[40:49] F_hat  each robot's cable force through a first-order observer,
                    ``dF_hat = w_obs (F - F_hat)`` (the feedforward with ``tension_feedforward =
                    "observer"``; ``w_obs = 0``: the force itself)
    y[49:58] s      the shaped velocity setpoints the force loop follows (docs/dynamic.md)
    y[58:67] a_s    their accelerations: ``ds = a_s``, ``da_s = jerk``, with
                    ``a_wanted = sqrt_controller(u - s)`` (ArduPilot's: linear ``(u - s) / tau``
                    near 0, ``sqrt(2 j (|u - s| - ...))`` beyond) cut to the acceleration limit,
                    ``jerk = 4 (a_wanted - a_s) / tau`` cut to ``jerk_max``; the limit is
                    ``min(accel_max, the largest platform acceleration keeping every static
                    tension above tension_margin)``, from the static load share at the cables'
                    current geometry (``t = W^-1 (m_L g e3, 0)``, ``d t / d a = m_L W^-1[:, :3]``),
                    never below ``0.05 accel_max``; after each RK4 step ``|a_s|`` is brought
                    back inside it. ``accel_max = 0``: no shaping (``s = u``, ``a_s = 0``).

Cable ``j`` joins robot ``CABLE_ROBOT[j]`` to vertex ``CABLE_VERTEX[j]`` (0-based), the cable
order of ``MODEL.md`` and :meth:`plant.model.FlyCrane.cable_tensions`. A cable is a unilateral
spring-damper: with stretch ``delta = |p - a| - L``,
``t = 0`` if ``delta <= 0``, else ``max(0, k_c delta + c_c min(delta / delta_s, 1) d delta/dt)``:
continuous at ``delta = 0``, and it never pushes.

Robot ``i``'s inner loop (the paper's "dynamical controller", docs/dynamic.md) tracks the
shaped setpoint with a tension feedforward:
``f_cmd = m_R [K_v (s_i - v_i) + K_p sat(r_i - p_i) + a_s,i] + m_R g e3 + F_ff,i``,
``K_p = w_n^2``, ``K_v = 2 zeta w_n``, ``F_ff`` the static load share at the current geometry
(or the observer's ``F_hat``), then saturated: vertical first (``f_z_min <= f_z <= f_max``,
``f_z_min`` default ``0.1 m_L g``: rotors push, never pull; the horizontal part scaled along
its direction to ``min(f_max / 3, sqrt(f_max^2 - f_z^2))``), or (``box``, before issue 23)
``|f_x|, |f_y| <= f_max / 3`` each and the vertical giving way first.

Integration: fixed-step RK4 (:func:`integrate`), the quaternion renormalised after each step;
the caller splits time at every instant a command changes, so the steps never straddle one.
The kernel is written as scalar loops and compiled with numba when it is installed; the same
source runs as plain Python otherwise (the tests hold it to :func:`rhs_reference`, the
obvious numpy version).
"""

from __future__ import annotations

import math

import numpy as np

try:  # numba compiles the kernel; without it the same code runs (slowly) as Python
    from numba import njit
except ImportError:  # pragma: no cover - the project depends on numba

    def njit(*_args, **_kwargs):
        return lambda function: function

from skytow.plant.params import (N_PARAMS, PAR_ACCEL_FLOOR, PAR_ACCEL_MAX, PAR_CABLE, PAR_CAP, PAR_DAMPING,  # noqa: F401
                          PAR_FMAX, PAR_FXY, PAR_FZMIN, PAR_GRAVITY, PAR_J1, PAR_J2, PAR_J3, PAR_JERK_MAX, PAR_KP,
                          PAR_KV, PAR_LOAD_MASS, PAR_OBSERVER, PAR_PASSIVE, PAR_PASSIVE_FZ, PAR_RAMP,
                          PAR_ROBOT_MASS, PAR_SHAPING_TAU, PAR_STATIC_FF, PAR_STIFFNESS, PAR_TENSION_MARGIN,
                          PAR_VERTICAL_FIRST)

STATE_SIZE = 67
N_CABLES = 6
CABLE_ROBOT = (0, 0, 1, 1, 2, 2)
CABLE_VERTEX = (0, 1, 1, 2, 2, 0)
# Slices of the state.
X_L, V_L, QUAT, OMEGA = slice(0, 3), slice(3, 6), slice(6, 10), slice(10, 13)
P, V, R_REF, F_HAT = slice(13, 22), slice(22, 31), slice(31, 40), slice(40, 49)
SHAPED_U, SHAPED_A = slice(49, 58), slice(58, 67)

# Diagnostics the kernel writes per evaluation: tensions (6), thrusts (9), saturated (3), the
# shaping's acceleration limit (1, m/s^2; 0 without shaping), the static tensions (6).
DIAG_TENSION, DIAG_THRUST, DIAG_SATURATED = slice(0, 6), slice(6, 15), slice(15, 18)
DIAG_ACCEL_LIMIT = 18
DIAG_STATIC_TENSION = slice(19, 25)
N_DIAG = 25
N_WORK = 160  # _rhs's scratch space


@njit(cache=True)
def _static_share(y, par, anchors, dirs, out_t, out_x, w):  # pragma: no cover - compiled
    """The static load share at the current geometry: the six tensions ``out_t`` that hold
    the platform still with the cables' directions ``dirs`` (6, 3) from ``anchors`` (6, 3),
    and ``out_x`` (6, 3) = W^-1[:, :3] (the tensions' change per newton of net force on the
    platform); ``w`` (6, 10) is its workspace. Returns False when the wrench matrix is singular."""
    w[:, :] = 0.0
    for j in range(6):
        for a in range(3):
            w[a, j] = dirs[j, a]
        ax, ay, az = anchors[j, 0] - y[0], anchors[j, 1] - y[1], anchors[j, 2] - y[2]
        w[3, j] = ay * dirs[j, 2] - az * dirs[j, 1]
        w[4, j] = az * dirs[j, 0] - ax * dirs[j, 2]
        w[5, j] = ax * dirs[j, 1] - ay * dirs[j, 0]
    w[2, 6] = par[PAR_LOAD_MASS] * par[PAR_GRAVITY]
    w[0, 7], w[1, 8], w[2, 9] = 1.0, 1.0, 1.0
    for col in range(6):  # Gauss-Jordan, partial pivoting, on the augmented [W | b e3 | I3 0]
        pivot = col
        for row in range(col + 1, 6):
            if abs(w[row, col]) > abs(w[pivot, col]):
                pivot = row
        if abs(w[pivot, col]) < 1e-12:
            return False
        if pivot != col:
            for m in range(10):
                w[col, m], w[pivot, m] = w[pivot, m], w[col, m]
        inv = 1.0 / w[col, col]
        for m in range(10):
            w[col, m] *= inv
        for row in range(6):
            if row != col and w[row, col] != 0.0:
                factor = w[row, col]
                for m in range(10):
                    w[row, m] -= factor * w[col, m]
    for j in range(6):
        out_t[j] = w[j, 6]
        for a in range(3):
            out_x[j, a] = w[j, 7 + a]
    return True


@njit(cache=True)
def _accel_limit(par, static_ok, static_t, static_x):  # pragma: no cover - compiled
    """The shaping's acceleration limit: ``accel_max`` and the largest platform acceleration
    in any direction that keeps every static tension above the margin (``t_j + m_L X_j a``),
    never below the floor."""
    limit = par[PAR_ACCEL_MAX]
    if not static_ok:
        return par[PAR_ACCEL_FLOOR]
    for j in range(6):
        slope = par[PAR_LOAD_MASS] * math.sqrt(static_x[j, 0] ** 2 + static_x[j, 1] ** 2 + static_x[j, 2] ** 2)
        if slope > 0:
            room = (static_t[j] - par[PAR_TENSION_MARGIN]) / slope
            if room < limit:
                limit = room
    return max(limit, par[PAR_ACCEL_FLOOR])


@njit(cache=True)
def _sqrt_controller(error, gain, second_order_limit):  # pragma: no cover - compiled
    """ArduPilot's sqrt controller (AC_PosControl's shaping): linear ``gain * error`` near 0,
    ``sqrt(2 L (error - L / (2 gain^2)))`` beyond ``L / gain^2``: the correction that can
    still be brought to zero at the rate limit ``L``; ``error >= 0``."""
    linear = second_order_limit / (gain * gain)
    if error > linear:
        return math.sqrt(2.0 * second_order_limit * (error - 0.5 * linear))
    return gain * error


@njit(cache=True)
def _rotation(y, work):  # pragma: no cover - compiled
    """The load's rotation matrix from its unit quaternion ``y[6:10]`` (w, x, y, z), written
    into ``work[0:9]`` as a (3, 3) view (no allocation)."""
    qw, qx, qy, qz = y[6], y[7], y[8], y[9]
    rot = work[0:9].reshape((3, 3))
    rot[0, 0] = 1 - 2 * (qy * qy + qz * qz)
    rot[0, 1] = 2 * (qx * qy - qw * qz)
    rot[0, 2] = 2 * (qx * qz + qw * qy)
    rot[1, 0] = 2 * (qx * qy + qw * qz)
    rot[1, 1] = 1 - 2 * (qx * qx + qz * qz)
    rot[1, 2] = 2 * (qy * qz - qw * qx)
    rot[2, 0] = 2 * (qx * qz - qw * qy)
    rot[2, 1] = 2 * (qy * qz + qw * qx)
    rot[2, 2] = 1 - 2 * (qx * qx + qy * qy)
    return rot


@njit(cache=True)
def _rhs(y, u, par, verts, dy, diag, work):  # pragma: no cover - compiled; tested through rhs()
    """``dy = f(y, u)`` and the diagnostics; ``verts`` (3, 3) the vertices in B; ``work``
    (N_WORK,) scratch space (so that an evaluation allocates nothing)."""
    qw, qx, qy, qz = y[6], y[7], y[8], y[9]
    rot = _rotation(y, work)
    r00, r01, r02 = rot[0, 0], rot[0, 1], rot[0, 2]
    r10, r11, r12 = rot[1, 0], rot[1, 1], rot[1, 2]
    r20, r21, r22 = rot[2, 0], rot[2, 1], rot[2, 2]
    wbx, wby, wbz = y[10], y[11], y[12]
    wx = r00 * wbx + r01 * wby + r02 * wbz
    wy = r10 * wbx + r11 * wby + r12 * wbz
    wz = r20 * wbx + r21 * wby + r22 * wbz
    k_c, c_c, ramp, length = par[PAR_STIFFNESS], par[PAR_DAMPING], par[PAR_RAMP], par[PAR_CABLE]
    fl = work[9:12]
    tau = work[12:15]
    fc = work[15:24]
    fl[:] = 0.0
    tau[:] = 0.0
    fc[:] = 0.0
    anchors = work[24:42].reshape((6, 3))
    dirs = work[42:60].reshape((6, 3))
    for j in range(6):
        i = (0, 0, 1, 1, 2, 2)[j]
        k = (0, 1, 1, 2, 2, 0)[j]
        vx, vy, vz = verts[k, 0], verts[k, 1], verts[k, 2]
        ax = r00 * vx + r01 * vy + r02 * vz
        ay = r10 * vx + r11 * vy + r12 * vz
        az = r20 * vx + r21 * vy + r22 * vz
        anchors[j, 0], anchors[j, 1], anchors[j, 2] = y[0] + ax, y[1] + ay, y[2] + az
        dx = y[13 + 3 * i] - y[0] - ax
        dyy = y[14 + 3 * i] - y[1] - ay
        dz = y[15 + 3 * i] - y[2] - az
        norm = math.sqrt(dx * dx + dyy * dyy + dz * dz)
        ux, uy, uz = dx / norm, dyy / norm, dz / norm
        dirs[j, 0], dirs[j, 1], dirs[j, 2] = ux, uy, uz
        delta = norm - length
        t = 0.0
        if delta > 0:
            # the anchor's velocity: v_L + omega_W x arm
            avx = y[3] + wy * az - wz * ay
            avy = y[4] + wz * ax - wx * az
            avz = y[5] + wx * ay - wy * ax
            rate = ux * (y[22 + 3 * i] - avx) + uy * (y[23 + 3 * i] - avy) + uz * (y[24 + 3 * i] - avz)
            t = k_c * delta + c_c * min(delta / ramp, 1.0) * rate
            if t < 0:
                t = 0.0
        diag[j] = t
        fx, fy, fz = t * ux, t * uy, t * uz
        fl[0] += fx
        fl[1] += fy
        fl[2] += fz
        tau[0] += ay * fz - az * fy
        tau[1] += az * fx - ax * fz
        tau[2] += ax * fy - ay * fx
        fc[3 * i] += fx
        fc[3 * i + 1] += fy
        fc[3 * i + 2] += fz
    m_r, m_l, g = par[PAR_ROBOT_MASS], par[PAR_LOAD_MASS], par[PAR_GRAVITY]
    shaped = par[PAR_ACCEL_MAX] > 0 and par[PAR_PASSIVE] == 0
    static_t = work[60:66]
    static_x = work[66:84].reshape((6, 3))
    static_t[:] = 0.0
    static_x[:, :] = 0.0
    static_ok = False
    if shaped or par[PAR_STATIC_FF] > 0:
        static_ok = _static_share(y, par, anchors, dirs, static_t, static_x, work[93:153].reshape((6, 10)))
    share = work[84:93]  # the static load share on each robot (its cables' static forces)
    share[:] = 0.0
    for j in range(6):
        i = (0, 0, 1, 1, 2, 2)[j]
        diag[19 + j] = static_t[j]
        for a in range(3):
            share[3 * i + a] += static_t[j] * dirs[j, a]
    limit = _accel_limit(par, static_ok, static_t, static_x) if shaped else 0.0
    diag[18] = limit
    for i in range(3):
        b = 3 * i
        # the shaped setpoint (velocity s, acceleration a) the force loop follows
        if shaped:
            sx, sy, sz = y[49 + b], y[50 + b], y[51 + b]
            ax_, ay_, az_ = y[58 + b], y[59 + b], y[60 + b]
            ex, ey, ez = u[b] - sx, u[b + 1] - sy, u[b + 2] - sz
            en = math.sqrt(ex * ex + ey * ey + ez * ez)
            tau_s = par[PAR_SHAPING_TAU]
            wx_, wy_, wz_ = 0.0, 0.0, 0.0
            if en > 0:
                wanted = min(_sqrt_controller(en, 1.0 / tau_s, par[PAR_JERK_MAX]), limit)
                wx_, wy_, wz_ = wanted * ex / en, wanted * ey / en, wanted * ez / en
            jx, jy, jz = (wx_ - ax_) * 4.0 / tau_s, (wy_ - ay_) * 4.0 / tau_s, (wz_ - az_) * 4.0 / tau_s
            jn = math.sqrt(jx * jx + jy * jy + jz * jz)
            if jn > par[PAR_JERK_MAX]:
                scale = par[PAR_JERK_MAX] / jn
                jx, jy, jz = jx * scale, jy * scale, jz * scale
            dy[49 + b], dy[50 + b], dy[51 + b] = ax_, ay_, az_
            dy[58 + b], dy[59 + b], dy[60 + b] = jx, jy, jz
        else:
            sx, sy, sz = u[b], u[b + 1], u[b + 2]
            ax_, ay_, az_ = 0.0, 0.0, 0.0
            for a in range(3):
                dy[49 + b + a] = 0.0
                dy[58 + b + a] = 0.0
        if par[PAR_PASSIVE] > 0:
            f0, f1, f2 = 0.0, 0.0, par[PAR_PASSIVE_FZ]
            saturated = 0.0
        else:
            ex = y[31 + b] - y[13 + b]
            ey = y[32 + b] - y[14 + b]
            ez = y[33 + b] - y[15 + b]
            en = math.sqrt(ex * ex + ey * ey + ez * ez)
            if en > par[PAR_CAP]:
                scale = par[PAR_CAP] / en
                ex, ey, ez = ex * scale, ey * scale, ez * scale
            kp, kv = par[PAR_KP], par[PAR_KV]
            if par[PAR_STATIC_FF] > 0:
                h0, h1, h2 = share[b], share[b + 1], share[b + 2]
            elif par[PAR_OBSERVER] > 0:
                h0, h1, h2 = y[40 + b], y[41 + b], y[42 + b]
            else:
                h0, h1, h2 = fc[b], fc[b + 1], fc[b + 2]
            f0 = m_r * (kv * (sx - y[22 + b]) + kp * ex + ax_) + h0
            f1 = m_r * (kv * (sy - y[23 + b]) + kp * ey + ay_) + h1
            f2 = m_r * (kv * (sz - y[24 + b]) + kp * ez + az_) + m_r * g + h2
            saturated = 0.0
            fxy, fmax = par[PAR_FXY], par[PAR_FMAX]
            if par[PAR_VERTICAL_FIRST] > 0:
                # the vertical first, then the horizontal part scaled down along its direction
                if f2 > fmax:
                    f2 = fmax
                    saturated = 1.0
                if f2 < par[PAR_FZMIN]:
                    f2 = par[PAR_FZMIN]
                    saturated = 1.0
                room = min(fxy, math.sqrt(max(fmax * fmax - f2 * f2, 0.0)))
                horizontal = math.sqrt(f0 * f0 + f1 * f1)
                if horizontal > room:
                    f0, f1 = f0 * room / horizontal, f1 * room / horizontal
                    saturated = 1.0
            else:
                if f0 > fxy or f0 < -fxy:
                    f0 = fxy if f0 > 0 else -fxy
                    saturated = 1.0
                if f1 > fxy or f1 < -fxy:
                    f1 = fxy if f1 > 0 else -fxy
                    saturated = 1.0
                top = math.sqrt(max(fmax * fmax - f0 * f0 - f1 * f1, 0.0))
                if f2 > top:
                    f2 = top
                    saturated = 1.0
                if f2 < par[PAR_FZMIN]:
                    f2 = par[PAR_FZMIN]
                    saturated = 1.0
        diag[6 + b], diag[7 + b], diag[8 + b] = f0, f1, f2
        diag[15 + i] = saturated
        dy[13 + b], dy[14 + b], dy[15 + b] = y[22 + b], y[23 + b], y[24 + b]
        for a in range(3):
            dy[40 + b + a] = par[PAR_OBSERVER] * (fc[b + a] - y[40 + b + a])
        dy[22 + b] = (f0 - fc[b]) / m_r
        dy[23 + b] = (f1 - fc[b + 1]) / m_r
        dy[24 + b] = (f2 - fc[b + 2]) / m_r - g
        # anti-windup: while saturated the reference moves with the robot (r - p frozen)
        if saturated > 0:
            dy[31 + b], dy[32 + b], dy[33 + b] = y[22 + b], y[23 + b], y[24 + b]
        else:
            dy[31 + b], dy[32 + b], dy[33 + b] = sx, sy, sz
    dy[0], dy[1], dy[2] = y[3], y[4], y[5]
    dy[3], dy[4], dy[5] = fl[0] / m_l, fl[1] / m_l, fl[2] / m_l - g
    # the torque in B: R^T tau_W; Euler's equations
    tbx = r00 * tau[0] + r10 * tau[1] + r20 * tau[2]
    tby = r01 * tau[0] + r11 * tau[1] + r21 * tau[2]
    tbz = r02 * tau[0] + r12 * tau[1] + r22 * tau[2]
    j1, j2, j3 = par[PAR_J1], par[PAR_J2], par[PAR_J3]
    dy[10] = (tbx - (j3 - j2) * wby * wbz) / j1
    dy[11] = (tby - (j1 - j3) * wbz * wbx) / j2
    dy[12] = (tbz - (j2 - j1) * wbx * wby) / j3
    dy[6] = -0.5 * (qx * wbx + qy * wby + qz * wbz)
    dy[7] = 0.5 * (qw * wbx + qy * wbz - qz * wby)
    dy[8] = 0.5 * (qw * wby + qz * wbx - qx * wbz)
    dy[9] = 0.5 * (qw * wbz + qx * wby - qy * wbx)


@njit(cache=True)
def _integrate(y, u, par, verts, t0, dt, steps, acc, events, n_events, taut):  # pragma: no cover
    """``steps`` RK4 steps of ``dt`` from ``t0``, in place on ``y``.

    ``acc`` accumulates (per evaluation of a step's first stage): [0:6] the smallest tension,
    [6:9] the time each robot's thrust was saturated (s), [9] the largest |f| of any stage,
    [10:13] the largest |p_i - r_i|, [13:16] the largest |v_i - u_i|, [16:19] the integral of
    |p_i - r_i|^2 dt, [19:22] the integral of |v_i - u_i|^2 dt, [22:28] the largest stretch,
    [28] the largest shaped acceleration |a_i| after a step, [29] the smallest shaping limit.
    ``taut`` (6,) is each cable's state at the last step; a change is written to ``events``
    (rows: time, cable, 1 taut / 0 slack) from row ``n_events`` on; returns the new count.
    """
    n = y.shape[0]
    k1, k2, k3, k4 = np.empty(n), np.empty(n), np.empty(n), np.empty(n)
    tmp = np.empty(n)
    diag = np.empty(25)
    work = np.empty(160)
    for step in range(steps):
        t = t0 + step * dt
        _rhs(y, u, par, verts, k1, diag, work)
        for j in range(6):
            if diag[j] < acc[j]:
                acc[j] = diag[j]
            now_taut = 1.0 if diag[j] > 0 else 0.0
            if now_taut != taut[j]:
                taut[j] = now_taut
                if n_events < events.shape[0]:
                    events[n_events, 0], events[n_events, 1], events[n_events, 2] = t, j, now_taut
                n_events += 1
        _track(y, u, diag, acc, dt, par, verts)
        for m in range(n):
            tmp[m] = y[m] + 0.5 * dt * k1[m]
        _rhs(tmp, u, par, verts, k2, diag, work)
        _largest_thrust(diag, acc)
        for m in range(n):
            tmp[m] = y[m] + 0.5 * dt * k2[m]
        _rhs(tmp, u, par, verts, k3, diag, work)
        _largest_thrust(diag, acc)
        for m in range(n):
            tmp[m] = y[m] + dt * k3[m]
        _rhs(tmp, u, par, verts, k4, diag, work)
        _largest_thrust(diag, acc)
        for m in range(n):
            y[m] += dt / 6.0 * (k1[m] + 2 * k2[m] + 2 * k3[m] + k4[m])
        norm = math.sqrt(y[6] * y[6] + y[7] * y[7] + y[8] * y[8] + y[9] * y[9])
        for m in range(6, 10):
            y[m] /= norm
        if par[PAR_ACCEL_MAX] > 0 and par[PAR_PASSIVE] == 0:
            _project_shaping(y, u, par, verts, diag, acc, tmp, work)
    return n_events


@njit(cache=True)
def _limit_at(y, par, verts, work):  # pragma: no cover - compiled
    """The shaping's acceleration limit at ``y`` (what :func:`_rhs` writes to ``diag[18]``)."""
    rot = _rotation(y, work)
    anchors = work[24:42].reshape((6, 3))
    dirs = work[42:60].reshape((6, 3))
    for j in range(6):
        i = (0, 0, 1, 1, 2, 2)[j]
        k = (0, 1, 1, 2, 2, 0)[j]
        norm = 0.0
        for a in range(3):
            anchors[j, a] = y[a] + rot[a, 0] * verts[k, 0] + rot[a, 1] * verts[k, 1] + rot[a, 2] * verts[k, 2]
            dirs[j, a] = y[13 + 3 * i + a] - anchors[j, a]
            norm += dirs[j, a] * dirs[j, a]
        norm = math.sqrt(norm)
        for a in range(3):
            dirs[j, a] /= norm
    static_t = work[60:66]
    static_x = work[66:84].reshape((6, 3))
    ok = _static_share(y, par, anchors, dirs, static_t, static_x, work[93:153].reshape((6, 10)))
    return _accel_limit(par, ok, static_t, static_x)


@njit(cache=True)
def _project_shaping(y, u, par, verts, diag, acc, scratch, work):  # pragma: no cover
    """After a step: each shaped acceleration back inside the limit at the new state (RK4's
    stages may overshoot it by rounding), and the largest |a| and smallest limit kept."""
    limit = _limit_at(y, par, verts, work)
    if limit < acc[29]:
        acc[29] = limit
    for i in range(3):
        b = 58 + 3 * i
        norm = math.sqrt(y[b] ** 2 + y[b + 1] ** 2 + y[b + 2] ** 2)
        if norm > limit:
            for a in range(3):
                y[b + a] *= limit / norm
            norm = limit
        if norm > acc[28]:
            acc[28] = norm


@njit(cache=True)
def _largest_thrust(diag, acc):  # pragma: no cover
    for i in range(3):
        f = math.sqrt(diag[6 + 3 * i] ** 2 + diag[7 + 3 * i] ** 2 + diag[8 + 3 * i] ** 2)
        if f > acc[9]:
            acc[9] = f


@njit(cache=True)
def _track(y, u, diag, acc, dt, par, verts):  # pragma: no cover
    """The first stage's share of ``acc`` (see :func:`_integrate`)."""
    _largest_thrust(diag, acc)
    for i in range(3):
        b = 3 * i
        acc[6 + i] += dt * diag[15 + i]
        lag = 0.0
        slip = 0.0
        for a in range(3):
            lag += (y[13 + b + a] - y[31 + b + a]) ** 2
            slip += (y[22 + b + a] - u[b + a]) ** 2
        if math.sqrt(lag) > acc[10 + i]:
            acc[10 + i] = math.sqrt(lag)
        if math.sqrt(slip) > acc[13 + i]:
            acc[13 + i] = math.sqrt(slip)
        acc[16 + i] += dt * lag
        acc[19 + i] += dt * slip
    for j in range(6):
        stretch = diag[j] / par[PAR_STIFFNESS] if diag[j] > 0 else 0.0
        if stretch > acc[22 + j]:
            acc[22 + j] = stretch


N_ACC = 30


def new_accumulators() -> np.ndarray:
    """Fresh accumulators for :func:`integrate` (the smallest tensions start at +inf)."""
    acc = np.zeros(N_ACC)
    acc[:6] = np.inf
    acc[29] = np.inf
    return acc


def integrate(y, u, par, verts, *, t0_s: float, dt_s: float, steps: int, acc, events, n_events: int, taut) -> int:
    """RK4 on ``y`` (67,) in place; see :func:`_integrate`. Returns the event count."""
    return int(_integrate(y, u, par, verts, float(t0_s), float(dt_s), int(steps), acc, events, int(n_events), taut))


def rhs(y, u, par, verts) -> tuple[np.ndarray, np.ndarray]:
    """``(dy, diagnostics)`` at ``y`` (67,) under the commands ``u`` (9,): the kernel's RHS."""
    dy, diag = np.empty(STATE_SIZE), np.empty(N_DIAG)
    _rhs(np.asarray(y, dtype=float), np.asarray(u, dtype=float), par, verts, dy, diag, np.empty(N_WORK))
    return dy, diag


def rotation_from_quaternion(eta: np.ndarray) -> np.ndarray:
    """``R`` (3, 3) of a unit quaternion ``(w, x, y, z)``."""
    w, x, y, z = eta
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quaternion_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """The unit quaternion ``(w, x, y, z)`` (w >= 0) of a rotation matrix (Shepperd's method)."""
    m = rotation
    trace = m[0, 0] + m[1, 1] + m[2, 2]
    if trace > 0:
        s = 2.0 * math.sqrt(1.0 + trace)
        eta = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        k = int(np.argmax(np.diag(m)))
        i, j = (k + 1) % 3, (k + 2) % 3
        s = 2.0 * math.sqrt(1.0 + m[k, k] - m[i, i] - m[j, j])
        eta = [0.0] * 4
        eta[0] = (m[j, i] - m[i, j]) / s
        eta[1 + k] = 0.25 * s
        eta[1 + i] = (m[i, k] + m[k, i]) / s
        eta[1 + j] = (m[j, k] + m[k, j]) / s
    eta = np.array(eta)
    return eta if eta[0] >= 0 else -eta


def rhs_reference(y, u, *, robot_mass_kg, load_mass_kg, inertia_kg_m2, stiffness_n_per_m, damping_n_s_per_m,
                  ramp_m, kp, kv, cap_m, thrust_max_n, thrust_min_z_n, gravity_m_s2, cable_m, vertices_b,
                  passive_thrust_z_n=None, observer_rad_s=0.0, accel_max_m_s2=None, jerk_max_m_s3=5.0,
                  tension_margin_n=0.2, accel_floor_m_s2=0.0, shaping_tau_s=5e-3, static_feedforward=False,
                  vertical_first=False) -> tuple[np.ndarray, np.ndarray]:
    """The RHS of D2 written the obvious way with numpy, one cable and one robot at a time,
    the reference :func:`rhs` is tested against. Returns ``(dy, tensions (6,))``."""
    y, u = np.asarray(y, dtype=float), np.asarray(u, dtype=float)
    x_l, v_l, eta, omega_b = y[X_L], y[V_L], y[QUAT], y[OMEGA]
    p, v, ref = y[P].reshape(3, 3), y[V].reshape(3, 3), y[R_REF].reshape(3, 3)
    rotation = rotation_from_quaternion(eta)
    omega_w = rotation @ omega_b
    e3 = np.array([0.0, 0.0, 1.0])
    force_load, torque_b, force_on_robot = np.zeros(3), np.zeros(3), np.zeros((3, 3))
    tensions = np.zeros(6)
    directions, arms = np.zeros((6, 3)), np.zeros((6, 3))
    for j, (i, k) in enumerate(zip(CABLE_ROBOT, CABLE_VERTEX)):
        arm = rotation @ vertices_b[k]
        chord = p[i] - (x_l + arm)
        direction = chord / np.linalg.norm(chord)
        directions[j], arms[j] = direction, arm
        stretch = np.linalg.norm(chord) - cable_m
        rate = direction @ (v[i] - v_l - np.cross(omega_w, arm))
        if stretch > 0:
            tensions[j] = max(0.0, stiffness_n_per_m * stretch + damping_n_s_per_m * min(stretch / ramp_m, 1) * rate)
        force = tensions[j] * direction
        force_load += force
        torque_b += np.cross(vertices_b[k], rotation.T @ force)
        force_on_robot[i] += force
    # the static load share: W t = (m_L g e3, 0), W's columns each cable's unit wrench
    shaped = accel_max_m_s2 is not None and passive_thrust_z_n is None
    wrench = np.vstack([directions.T, np.cross(arms, directions).T])
    static_t, limit = np.zeros(6), 0.0
    try:
        inverse = np.linalg.inv(wrench)
        static_t = inverse @ np.array([0.0, 0.0, load_mass_kg * gravity_m_s2, 0.0, 0.0, 0.0])
        slopes = load_mass_kg * np.linalg.norm(inverse[:, :3], axis=1)
        room = min(((t - tension_margin_n) / s for t, s in zip(static_t, slopes) if s > 0), default=np.inf)
        limit = max(min(accel_max_m_s2, room), accel_floor_m_s2) if shaped else 0.0
    except np.linalg.LinAlgError:
        limit = accel_floor_m_s2 if shaped else 0.0
    share = np.zeros((3, 3))
    for j, i in enumerate(CABLE_ROBOT):
        share[i] += static_t[j] * directions[j]
    dy = np.zeros(STATE_SIZE)
    inertia = np.diag(inertia_kg_m2)
    for i in range(3):
        rows = slice(3 * i, 3 * i + 3)
        if shaped:
            setpoint, accel = y[SHAPED_U][rows], y[SHAPED_A][rows]
            error = u[rows] - setpoint
            size = np.linalg.norm(error)
            gain, linear = 1.0 / shaping_tau_s, jerk_max_m_s3 * shaping_tau_s**2
            wanted = gain * size if size <= linear else math.sqrt(2 * jerk_max_m_s3 * (size - linear / 2))
            wanted_a = min(wanted, limit) * error / size if size > 0 else np.zeros(3)
            jerk = (wanted_a - accel) * 4.0 / shaping_tau_s
            if np.linalg.norm(jerk) > jerk_max_m_s3:
                jerk *= jerk_max_m_s3 / np.linalg.norm(jerk)
            dy[SHAPED_U][rows], dy[SHAPED_A][rows] = accel, jerk
        else:
            setpoint, accel = u[rows], np.zeros(3)
        if passive_thrust_z_n is not None:
            thrust, saturated = passive_thrust_z_n * e3, False
        else:
            error = ref[i] - p[i]
            if np.linalg.norm(error) > cap_m:
                error *= cap_m / np.linalg.norm(error)
            if static_feedforward:
                feedforward = share[i]
            else:
                feedforward = y[F_HAT][rows] if observer_rad_s > 0 else force_on_robot[i]
            wanted = robot_mass_kg * (kv * (setpoint - v[i]) + kp * error + accel + gravity_m_s2 * e3) + feedforward
            thrust = wanted.copy()
            if vertical_first:
                thrust[2] = min(max(thrust[2], thrust_min_z_n), thrust_max_n)
                room = min(thrust_max_n / 3, math.sqrt(max(thrust_max_n**2 - thrust[2] ** 2, 0.0)))
                if np.linalg.norm(thrust[:2]) > room:
                    thrust[:2] *= room / np.linalg.norm(thrust[:2])
            else:
                thrust[:2] = np.clip(thrust[:2], -thrust_max_n / 3, thrust_max_n / 3)
                thrust[2] = min(thrust[2], math.sqrt(max(thrust_max_n**2 - thrust[0] ** 2 - thrust[1] ** 2, 0.0)))
                thrust[2] = max(thrust[2], thrust_min_z_n)
            saturated = not np.array_equal(thrust, wanted)
        dy[P][rows] = v[i]
        dy[V][rows] = (thrust - force_on_robot[i]) / robot_mass_kg - gravity_m_s2 * e3
        dy[R_REF][rows] = v[i] if saturated else setpoint
    dy[F_HAT] = observer_rad_s * (force_on_robot.ravel() - y[F_HAT])
    dy[X_L], dy[V_L] = v_l, force_load / load_mass_kg - gravity_m_s2 * e3
    dy[OMEGA] = np.linalg.solve(inertia, torque_b - np.cross(omega_b, inertia @ omega_b))
    w, x, yq, z = eta
    ox, oy, oz = omega_b
    dy[QUAT] = 0.5 * np.array([-x * ox - yq * oy - z * oz, w * ox + yq * oz - z * oy,
                               w * oy + z * ox - x * oz, w * oz + x * oy - yq * ox])
    return dy, tensions
