"""Prediction to the instant a command applies (docs/delay.md).

A command computed from the measurement ``q_h`` (sampled at ``t_h``) reaches the robots only
after the loop's delay; applied at once, it acts on a configuration that has moved on, and
the paper's gains lose their guarantees (the online gain diverges beyond one period of
delay). Scheduled application makes the delay known: every command applies at
``apply_at = t_h + d`` (``d`` the loop's delay budget), for one hold. Then the robots'
positions at ``apply_at`` are known exactly for the kinematic plant, since ``p`` integrates
the piecewise-constant commands already issued:

    p_hat = h(q_h) + sum over the pieces in force on [t_h, apply_at) of u * (time in force)
    q_hat = h^-1(p_hat), continued from q_h

and the unchanged law on ``q_hat`` makes ``e(t_h + d)`` follow the undelayed recursion
(Props. 6-7 carry over for every ``d``).

:class:`CommandPredictor` keeps the pieces ``(apply_at, apply_at + hold, u)`` it was told
about (all robots' velocities, shape (n_p,)); a piece is in force from its start until its
hold ends or the next piece starts, as the robots apply them. The online planner feeds it its
own plans; each offline agent feeds it the commands it computes for all three robots from
the common broadcast (so the agents agree on the prediction bit for bit, with no
communication among them). A sample whose command was never issued (its measurement lost or
late) leaves a gap, in which the robots are at rest after their hold: the prediction holds
there too.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from skytow.agents.laws import _lapack_solve  # the laws' LAPACK solve, without numpy's wrapper
from skytow.plant.model import (IK_CONTINUATION_STEP_M, IK_MAX_ITERATIONS, IK_MAX_JUMP, IK_TOLERANCE_M,
                                branch_signature, branch_signature_angles, max_abs)
from skytow.plant.system import Kinematics

# A warm start (the configuration a plan's line search ended at) is used only this close to the
# target: farther, it may not be on the branch of q, and the plain solve starts from q.
GUESS_RESIDUAL_M = 1e-3

# The one list of compensations: the scenario's check, the nodes', the stability analysis'.
COMPENSATIONS = ("none", "predict")
# Samples in a row a node (an agent or the planner) fills in from its last measurement before
# it stops and lets the hold and the watchdog act: the prediction is exact for the kinematic
# plant, but open loop.
FILL_IN_LIMIT = 3
# A command that arrives this little after its instant is on time: the instants are sums of
# floats (t_h + latency + latency against t_h + budget) that differ in the last bits. 1 ns is
# far below any network's resolution and far above the rounding of instants of a long run.
ON_TIME_TOLERANCE_S = 1e-9


def is_late(now_s: float, apply_at_s: float) -> bool:
    """Whether something for ``apply_at_s`` that arrives at ``now_s`` missed its instant."""
    return now_s > apply_at_s + ON_TIME_TOLERANCE_S


class Piece(NamedTuple):
    """All robots' velocities ``u`` (m/s, shape (n_p,)) applied from ``start_s`` for ``hold_s``."""

    start_s: float
    hold_s: float
    # As plain floats, a copy of what was recorded: the displacement sums them so (for a
    # 9-vector numpy's per-call cost is most of the work).
    u: tuple[float, ...]
    applied: bool = False  # reported as applied (see CommandPredictor.record)
    values: tuple[float, ...] | None = None  # ``u``, or None where every entry is 0 (it moves nothing)
    end_s: float = 0.0  # start_s + hold_s: the hold's end (the next piece may start before)


def _piece(start_s: float, hold_s: float, values: tuple[float, ...], applied: bool) -> Piece:
    """The piece of a command (``values`` its plain floats), its moving values and its end."""
    return Piece(start_s, hold_s, values, applied, values if any(values) else None, start_s + hold_s)


_FLOAT64 = np.dtype(np.float64)
# Above this size, a sum of a solve's n_p entries could overflow in one order and not in
# another: there the finiteness check takes numpy's own sum (what laws._solve checks).
_NO_OVERFLOW = 1e306


class CommandPredictor:
    """The robots' motion from the commands issued, and the configuration it leads to.

    The pieces in force are a short list (at most ``d / hold + 2`` of them: older ones are
    forgotten at each prediction), each with its end in force (its hold's end, or the next
    piece's start if that comes first) worked out when the next piece is recorded, and a count
    of the ones that move: a prediction over pieces of which none moves (a converged loop) is
    ``q`` itself, with no sum and no inverse kinematics.

    Parameters
    ----------
    model : Kinematics
        The kinematics used for ``h`` and its inverse (the plant's own model: exact).
    """

    def __init__(self, model: Kinematics):
        self.model = model
        # The Fly-Crane's model signs det A_q and cos(phi) cos(theta) (a function of plant.model);
        # a system of plant.system names its own (System.branch_signature).
        self._signature = getattr(model, "branch_signature", branch_signature)
        self.pieces: list[Piece] = []  # by start, ascending
        self._ends: list[float] = []  # each piece's end in force: min(its end_s, the next start)
        self._moving = 0  # pieces whose values are not None
        self.predictions = 0

    def record(self, start_s: float, hold_s: float, u, *, applied: bool = False) -> None:
        """A command for all robots (``u``, shape (n_p,)) that applies from ``start_s`` for
        ``hold_s`` (or until the next one starts). ``applied``: known to be what the robots
        applied from ``start_s`` (an agent's fallback report): it takes the place of any other
        piece for that instant, and one recorded later for that instant without ``applied`` is
        ignored, whatever order the two came in."""
        if type(u) is np.ndarray and u.dtype is _FLOAT64 and u.ndim == 1:
            values = tuple(u.tolist())  # a node's own command: float64 already, one row
        else:
            values = tuple(np.asarray(u, dtype=float).reshape(-1).tolist())
        start_s = float(start_s)
        end_s = start_s + float(hold_s)
        pieces = self.pieces
        if pieces:
            last = pieces[-1]
            if len(values) != len(last.u):
                raise ValueError(f"u: expected {len(last.u)} velocities (as the commands recorded before), "
                                 f"got {len(values)}")
            if not last.start_s < start_s:
                self._insert(_piece(start_s, float(hold_s), values, applied))
                return
            # The usual order, a sample after the last: only the last piece's end may change.
            if start_s < self._ends[-1]:
                self._ends[-1] = start_s
        moves = any(values)
        # A Piece built as the tuple it is (its NamedTuple constructor costs more than the rest).
        pieces.append(tuple.__new__(Piece, (start_s, float(hold_s), values, applied, values if moves else None, end_s)))
        self._ends.append(end_s)
        if moves:
            self._moving += 1

    def _insert(self, piece: Piece) -> None:
        """:meth:`record` of a piece at or before the last one's start (a report)."""
        same = [p for p in self.pieces if p.start_s == piece.start_s]
        if same:
            if any(p.applied for p in same) and not piece.applied:
                return
            if piece.applied:
                self.pieces = [p for p in self.pieces if p.start_s != piece.start_s]
        self.pieces.append(piece)
        # Pieces arrive in the order of their samples, whose instants rise; kept sorted anyway.
        self.pieces.sort(key=lambda p: p.start_s)
        self._recount()

    def _recount(self) -> None:
        """The ends in force and the moving count, from the pieces."""
        pieces = self.pieces
        ends = [p.end_s for p in pieces]
        for index in range(len(pieces) - 1):
            if pieces[index + 1].start_s < ends[index]:
                ends[index] = pieces[index + 1].start_s
        self._ends = ends
        self._moving = sum(p.values is not None for p in pieces)

    def displacement(self, from_s: float, to_s: float) -> np.ndarray:
        """``integral of u dt`` over ``[from_s, to_s)`` (m, shape (n_p,); (0,) before any piece)."""
        moved = self._moved(from_s, to_s)
        if moved is None:
            return np.zeros(len(self.pieces[0].u) if self.pieces else 0)
        return np.array(moved)

    def _moved(self, from_s: float, to_s: float) -> list[float] | None:
        """:meth:`displacement` as plain floats, None where no piece moves in the window: the
        same sums in the same order (``total += overlap * u`` entry by entry from +0.0, which
        is what numpy rounds too). A piece that moves nothing is skipped: adding its zeros to a
        total that starts at +0.0 leaves every entry's bits as they are (a sum of floats is
        -0.0 only if both terms are)."""
        total = None
        for piece, end in zip(self.pieces, self._ends):
            values = piece.values
            if values is None:
                continue
            overlap = min(end, to_s) - max(piece.start_s, from_s)
            if overlap > 0.0:
                if total is None:
                    total = [0.0] * len(values)
                total = [sum_ + overlap * value for sum_, value in zip(total, values)]
        return total

    def predict(self, q: np.ndarray, t_s: float, to_s: float, *, guess: np.ndarray | None = None) -> np.ndarray:
        """The configuration at ``to_s`` given ``q`` measured at ``t_s`` (shape (n_q,)).

        Forgets the pieces that ended before ``t_s``: the measurement holds their effect.
        ``guess`` (optional) is a configuration expected near the answer, a warm start for the
        inverse kinematics (the planner passes where its last plan's line search ended).
        Raises :class:`plant.model.KinematicsError` where the inverse kinematics cannot follow.
        """
        ends = self._ends
        if ends and not ends[0] > t_s:
            self._forget_before(t_s)
        self.predictions += 1
        q = np.asarray(q, dtype=float)
        if not self._moving:
            return q.copy()
        moved = self._moved(t_s, to_s)
        if moved is None or not any(moved):
            return q.copy()
        return self._inverse(q, moved, guess)

    def _inverse(self, q: np.ndarray, moved: list[float], guess: np.ndarray | None) -> np.ndarray:
        """``h^-1(h(q) + moved)`` on the branch of ``q``: what :meth:`FlyCrane.inverse` gives (to
        rounding), with less work. A move within one continuation step is solved by Newton's
        method from ``q`` reusing ``h(q)`` and ``A_q`` (evaluated once, for the target, the
        start and the branch), or from ``guess`` when that is within :data:`GUESS_RESIDUAL_M`
        of the target (a plan's end point is within rounding of it when the model is exact: one
        Newton step); anything longer, or a Newton that fails or leaves the branch, goes to the
        model's continuation."""
        if max_abs(moved) > IK_CONTINUATION_STEP_M:
            return self.model.inverse(self.model.positions(q) + np.array(moved), q)
        start_position, start_jacobian = self.model.positions_and_jacobian_single(q)
        target = start_position + np.array(moved)
        x, position, jacobian = q, start_position, start_jacobian
        if guess is not None:
            guess = np.asarray(guess, dtype=float)
            at_guess = self.model.positions_and_jacobian_single(guess)
            if max_abs((at_guess[0] - target).tolist()) <= GUESS_RESIDUAL_M:
                x, (position, jacobian) = guess, at_guess
        try:
            for _ in range(IK_MAX_ITERATIONS):
                residual = position - target
                converged = max_abs(residual.tolist()) <= IK_TOLERANCE_M
                x = x - _newton_step(jacobian, residual)
                if converged:  # one more step polishes to rounding, as FlyCrane.newton does
                    if max_abs((x - q).tolist()) <= IK_MAX_JUMP and self._same_branch(q, start_jacobian, x, jacobian):
                        return x
                    break
                position, jacobian = self.model.positions_and_jacobian_single(x)
        except np.linalg.LinAlgError:
            pass
        # The model's continuation: it refuses a branch change (plant.model.BranchError) naming it.
        return self.model.inverse(target, q)

    def _same_branch(self, q: np.ndarray, jacobian_q: np.ndarray, x: np.ndarray, jacobian_x: np.ndarray) -> bool:
        """Whether ``x`` (``A`` there ``jacobian_x``, to rounding) is on the branch of ``q``."""
        if jacobian_x is jacobian_q and self._signature is branch_signature:
            # One Newton step from q (a move within the tolerance): the same A, so the same
            # det A_q on both sides, whose sign cannot differ; the angles decide.
            return (branch_signature_angles(q) > 0.0) == (branch_signature_angles(x) > 0.0)
        start = self._signature(q, jacobian_q)
        end = self._signature(x, jacobian_x)
        return [a > 0.0 for a in start] == [b > 0.0 for b in end]

    def _forget_before(self, t_s: float) -> None:
        """Drops the pieces, from the first, whose end in force is not after ``t_s``."""
        ends, pieces = self._ends, self.pieces
        keep = 0
        for end in ends:
            if end > t_s:
                break
            keep += 1
        if keep == 1:  # a sample later: the piece that ended with it
            del ends[0]
            if pieces.pop(0).values is not None:
                self._moving -= 1
        elif keep:
            self._moving -= sum(piece.values is not None for piece in pieces[:keep])
            del pieces[:keep]
            del ends[:keep]


def _newton_step(jacobian: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """``jacobian^-1 residual`` (shape (n_q,)) by :func:`agents.laws._solve`'s LAPACK solve;
    raises LinAlgError where a NaN or an infinity shows in it, as that does (its check, a sum,
    cannot overflow below :data:`_NO_OVERFLOW` per entry, so below that a scan decides)."""
    step = _lapack_solve(jacobian, residual[:, None])[:, 0]
    if not max_abs(step.tolist()) < _NO_OVERFLOW and not math.isfinite(step.sum()):
        raise np.linalg.LinAlgError("singular Jacobian on the line")
    return step


class FillIns:
    """A node's fill-ins: the samples whose measurement has not come by their due instant,
    planned from the last measurement instead (predicted over the longer horizon: exact for the
    kinematic plant), at most :data:`FILL_IN_LIMIT` in a row. The agents and the planner share it.

    Parameters
    ----------
    sample_time_s : callable or None
        The sampling instants ``t_h`` (the sensor's schedule, known to all); None: no fill-in.
    due_after_s : float
        How long after ``t_h`` a missing measurement is given up and the sample filled in (the
        agent: the whole delay budget; the planner: the measurement's share of it). At 0 a
        measurement still on its way cannot be told from a lost one: no fill-in.
    horizon_s : float or None
        The longest open loop: a fill-in due more than this after the last measurement is not
        made (None: no bound but the limit).
    allowance_s : float
        How long before ``t_h + due_after_s`` the fill-in is decided (0 <= allowance_s <
        due_after_s; 0: at that instant). An agent's fill-in applies at ``t_h + d``, the instant
        it is due: decided then, its command still has to reach the plant, which in wall time is
        past the instant by then and drops it as late. The agent decides it an onboard allowance
        earlier (:func:`system.build.fill_in_allowance_s`: half a period in wall time, 0 in sim
        time, where the onboard link takes no time). A measurement that comes after the fill-in
        was decided is newer knowledge for the next samples, not a command for its own.
    """

    def __init__(self, sample_time_s: Callable[[int], float] | None, due_after_s: float,
                 horizon_s: float | None = None, allowance_s: float = 0.0):
        if not (allowance_s == 0.0 or 0.0 < allowance_s < due_after_s):
            raise ValueError(f"fill-in allowance_s: expected a number >= 0 and below the delay it is taken from "
                             f"({due_after_s!r} s), got {allowance_s!r}")
        self.sample_time_s = sample_time_s
        self.due_after_s = float(due_after_s)
        self.horizon_s = horizon_s
        self.allowance_s = float(allowance_s)
        # Without a schedule or a delay to wait out, nothing is ever filled in.
        self._never = sample_time_s is None or self.due_after_s <= 0.0
        self.last_measurement: tuple[float, np.ndarray] | None = None  # (t_sample_s, q)
        self.in_a_row = 0
        self.count = 0
        # The last due_s answer, (h, instant): a node asks it after every step and for its
        # wake-up, and it changes only with a measurement or a fill-in.
        self._due: tuple[int, float | None] | None = None

    def measured(self, t_sample_s: float, q: np.ndarray) -> None:
        """A measurement came (on time or late): the newest knowledge of q starts the fill-ins
        over; an older or repeated one changes nothing."""
        if self.last_measurement is None or t_sample_s > self.last_measurement[0]:
            self.last_measurement = (float(t_sample_s), q)
            self.in_a_row = 0
            self._due = None

    def due_s(self, h: int) -> float | None:
        """The instant at which sample ``h`` (the one after the last handled) is filled in
        (``t_h + due_after_s - allowance_s``), or None when it would not be."""
        if self._never or self.last_measurement is None or self.in_a_row >= FILL_IN_LIMIT:
            return None
        known = self._due
        if known is not None and known[0] == h:
            return known[1]
        due = self.sample_time_s(h) + self.due_after_s
        if self.horizon_s is not None and due - self.last_measurement[0] > self.horizon_s:
            due = None
        elif self.allowance_s:
            due = due - self.allowance_s
        self._due = (h, due)
        return due

    def take(self) -> tuple[float, np.ndarray]:
        """Count one fill-in; the measurement ``(t_sample_s, q)`` it is predicted from."""
        self._due = None
        self.in_a_row += 1
        self.count += 1
        return self.last_measurement
