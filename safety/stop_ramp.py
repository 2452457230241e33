"""Controlled stop: decelerate along the trajectory's own path to rest, within the limits.

Pure. Given a timed trajectory (``t_s`` (K,), ``q_rad`` (K, 5), ``qd_rad_s`` (K, 5)), the
trajectory time ``t_now_s`` at which the stop begins and the joint acceleration limits,
:func:`controlled_stop_ramp` returns the setpoints of a stop that

* stays on the same geometric path: the path is the C1 cubic Hermite interpolant of the
  samples (positions and velocities), parametrised by the trajectory time ``tau``;
* re-times it, starting at the trajectory's own speed (``tau-dot = 1``, velocity
  continuous) and decelerating the path parameter to ``tau-dot = 0``. The joint
  acceleration is ``q''(tau) tau-dot^2 + q'(tau) tau-ddot``; it stays within
  ``accel_margin`` x each joint's limit (the margin covers the discretisation: the ramp is
  streamed as samples 1 control period apart);
* ends at rest, sampled at the control period.

Two time-scalings, the first that works:

1. **Constant deceleration** ``tau-ddot = -beta``: ``tau(t) = tau0 + t - beta t^2 / 2``
   until ``t = 1 / beta``. ``beta`` is the largest value on the grid ``1 / (N T_c)`` (a whole
   number ``N`` of control periods) for which the acceleration bound holds at every half
   period of the ramp, provided the stop is no longer than :data:`CONSTANT_SLACK` x what
   the start velocity alone needs.
2. **Maximal deceleration per period**: in each control period the most negative
   ``tau-ddot`` the bounds allow at its start, middle and end (piecewise-constant
   deceleration, the time-optimal stop along the path up to discretisation; where a joint
   is already past the margin, the least-violating ``tau-ddot <= 0``, at worst the
   trajectory's own scaling). Needed where a constant ``beta``
   is infeasible from the start: a joint already braking at its limit (``q''`` at the limit,
   opposite to ``q'``) leaves no room for any ``beta > 0`` at ``tau-dot = 1``, while a
   moment later, as ``tau-dot`` falls, ``q'' tau-dot^2`` does. On the bladder path at
   t = 3.87 s (q4 at 99 % of its limit) the constant scaling could only ride the trajectory
   to its end, 6 s; this stops in 0.48 s.

If the trajectory's end comes first, the ramp follows it to its end, at rest within the
limits by construction (and by preflight).

Limits hold for the streamed samples (their second differences, what the drive sees); the
ramp's continuous model (the Hermite path's ``q''``) can exceed a limit by the
interpolation error, about 1 %, only where the trajectory itself runs at that limit.

Cost: 1-3 ms (a few hundred Hermite evaluations), once, when the stop begins.

This is what the monitor's ``CONTROLLED_STOP`` means. Each ramp setpoint still goes through
``check_setpoint`` and ``SafetyMonitor.gate_setpoint`` before it is sent. A quick stop
(``QUICK_STOP``) instead uses the drives' own ramp (0x605A quick stop option code, 0x6085
quick stop deceleration), which leaves the path.
"""

from __future__ import annotations

import bisect
import enum
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]

ACCEL_MARGIN = 0.95
"""The ramp uses at most this fraction of each joint's acceleration limit (discretisation)."""
CONSTANT_SLACK = 2.0
"""The constant-deceleration stop is used if it takes at most this many times (or 10 periods
more than) ``n_min``, the periods the start velocity alone needs (``beta <= lim / |q'|``);
else the maximal-deceleration-per-period stop. (The constant one is simpler: one
deceleration, no steps in it.)"""
_TINY_SPEED = 1e-12  # |dq/dtau| below this does not constrain tau-ddot


class RampStatus(enum.Enum):
    """Outcome of :func:`controlled_stop_ramp`."""

    OK = "ok"
    """A decelerating ramp along the path, ending at rest."""
    TRAJECTORY_END = "trajectory_end"
    """The trajectory's own end is reached first: the ramp is the rest of the trajectory."""
    AT_REST = "at_rest"
    """Already at rest at ``t_now_s``: one sample, hold it."""
    INVALID_INPUT = "invalid_input"
    """Bad arrays or times; no setpoints (hold, or quick-stop)."""


def _empty(cols: int) -> FloatArray:
    return np.zeros((0, cols))


@dataclass(frozen=True)
class StopRamp:
    """The setpoints of a controlled stop.

    ``t_s`` (N,) s: ``t_now_s + k T_c``; row 0 is the point at ``t_now_s`` (already
    commanded), the last row is at rest. ``q_rad`` (N, 5) rad, ``qd_rad_s`` (N, 5) rad/s,
    ``qdd_rad_s2`` (N, 5) rad/s^2 (analytic, of the re-timed path). ``tau_s`` (N,): the
    trajectory time (path parameter) of each row, non-decreasing. ``beta_per_s``: the
    constant deceleration of the path speed, 1/s (0 when not a decelerating ramp).
    """

    status: RampStatus
    reason: str
    control_period_s: float
    t_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    q_rad: FloatArray = field(default_factory=lambda: _empty(5))
    qd_rad_s: FloatArray = field(default_factory=lambda: _empty(5))
    qdd_rad_s2: FloatArray = field(default_factory=lambda: _empty(5))
    tau_s: FloatArray = field(default_factory=lambda: np.zeros(0))
    beta_per_s: float = 0.0

    @property
    def ok(self) -> bool:
        """There are setpoints to stream (OK, TRAJECTORY_END or AT_REST)."""
        return self.status is not RampStatus.INVALID_INPUT

    @property
    def duration_s(self) -> float:
        """Time from ``t_now_s`` to rest, s."""
        return float(self.t_s[-1] - self.t_s[0]) if self.t_s.size else 0.0


@dataclass(frozen=True)
class HermitePath:
    """C1 cubic Hermite interpolant of samples ``(t, q, qd)``: ``q(tau)`` and derivatives.

    ``t_s`` (K,) strictly increasing, ``q_rad`` and ``qd_rad_s`` (K, D). Between samples
    ``k`` and ``k + 1`` it is the cubic with those end positions and velocities; at the
    samples it equals them exactly.
    """

    t_s: FloatArray
    q_rad: FloatArray
    qd_rad_s: FloatArray

    def evaluate(self, tau_s: ArrayLike) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``q``, ``dq/dtau``, ``d2q/dtau2`` at ``tau_s`` (M,) (clipped to the span), (M, D)."""
        t = self.t_s
        tau = np.clip(np.asarray(tau_s, dtype=np.float64), t[0], t[-1])
        k = np.clip(np.searchsorted(t, tau, side="right") - 1, 0, t.size - 2)
        h = (t[k + 1] - t[k])[:, None]
        u = ((tau - t[k])[:, None]) / h
        q0, q1 = self.q_rad[k], self.q_rad[k + 1]
        m0, m1 = self.qd_rad_s[k] * h, self.qd_rad_s[k + 1] * h
        u2, u3 = u * u, u * u * u
        q = (
            (2 * u3 - 3 * u2 + 1) * q0
            + (u3 - 2 * u2 + u) * m0
            + (-2 * u3 + 3 * u2) * q1
            + (u3 - u2) * m1
        )
        dq = ((6 * u2 - 6 * u) * q0 + (3 * u2 - 4 * u + 1) * m0 + (6 * u - 6 * u2) * q1) / h + (
            (3 * u2 - 2 * u) * m1
        ) / h
        ddq = ((12 * u - 6) * q0 + (6 * u - 4) * m0 + (6 - 12 * u) * q1 + (6 * u - 2) * m1) / (
            h * h
        )
        return np.asarray(q), np.asarray(dq), np.asarray(ddq)

    def derivatives_at(self, tau: float, t_list: list[float]) -> tuple[list[float], list[float]]:
        """``dq/dtau`` and ``d2q/dtau2`` at one ``tau`` (scalar path; ``t_list`` = ``t_s``)."""
        n = len(t_list)
        tau = min(max(tau, t_list[0]), t_list[-1])
        k = min(max(bisect.bisect_right(t_list, tau) - 1, 0), n - 2)
        t0, t1 = t_list[k], t_list[k + 1]
        h = t1 - t0
        u = (tau - t0) / h
        q0, q1 = self.q_rad[k].tolist(), self.q_rad[k + 1].tolist()
        v0, v1 = self.qd_rad_s[k].tolist(), self.qd_rad_s[k + 1].tolist()
        u2 = u * u
        c_q, c_m0, c_m1 = (6 * u2 - 6 * u) / h, 3 * u2 - 4 * u + 1, 3 * u2 - 2 * u
        e_q, e_m0, e_m1 = (12 * u - 6) / (h * h), (6 * u - 4) / h, (6 * u - 2) / h
        d1 = [c_q * (q0[j] - q1[j]) + c_m0 * v0[j] + c_m1 * v1[j] for j in range(5)]
        d2 = [e_q * (q0[j] - q1[j]) + e_m0 * v0[j] + e_m1 * v1[j] for j in range(5)]
        return d1, d2


def _invalid(reason: str, period: float) -> StopRamp:
    return StopRamp(RampStatus.INVALID_INPUT, reason, period)


def controlled_stop_ramp(
    t_s: ArrayLike,
    q_rad: ArrayLike,
    qd_rad_s: ArrayLike,
    t_now_s: float,
    qdd_max_rad_s2: ArrayLike,
    *,
    control_period_s: float,
    accel_margin: float = ACCEL_MARGIN,
) -> StopRamp:
    """The controlled-stop ramp from trajectory time ``t_now_s`` (see the module docstring).

    ``t_s`` (K,) s strictly increasing, ``q_rad`` (K, 5) rad and ``qd_rad_s`` (K, 5) rad/s:
    the trajectory (``Trajectory.t_s``, ``.q_rad``, ``.qd_rad_s``). ``t_now_s``: the
    trajectory time of the last commanded setpoint, in ``[t_s[0], t_s[-1]]``.
    ``qdd_max_rad_s2`` (5,): the acceleration limits (the robot's, ``qdd_max_rad_s2``).
    ``control_period_s``: the ramp's sample period. ``accel_margin`` in (0, 1].

    Never raises for bad data: returns ``INVALID_INPUT`` with the reason.
    """
    period = float(control_period_s)
    if not (math.isfinite(period) and period > 0):
        return _invalid(f"control_period_s = {control_period_s} must be finite and > 0", 1.0)
    try:
        t = np.asarray(t_s, dtype=np.float64)
        q = np.asarray(q_rad, dtype=np.float64)
        qd = np.asarray(qd_rad_s, dtype=np.float64)
        amax = np.asarray(qdd_max_rad_s2, dtype=np.float64)
        t_now = float(t_now_s)
    except (TypeError, ValueError) as exc:
        return _invalid(f"inputs are not numeric arrays: {exc}", period)
    if t.ndim != 1 or t.size < 1 or q.shape != (t.size, 5) or qd.shape != q.shape:
        return _invalid(
            f"shapes t_s {t.shape}, q_rad {q.shape}, qd_rad_s {qd.shape} must be (K,), (K, 5), "
            "(K, 5) with K >= 1",
            period,
        )
    if amax.shape != (5,) or not np.all(np.isfinite(amax) & (amax > 0)):
        return _invalid(f"qdd_max_rad_s2 {amax} must be 5 finite values > 0", period)
    if not (math.isfinite(accel_margin) and 0 < accel_margin <= 1):
        return _invalid(f"accel_margin = {accel_margin} must be in (0, 1]", period)
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q)) and np.all(np.isfinite(qd))):
        return _invalid("trajectory arrays contain NaN or inf", period)
    if t.size > 1 and not np.all(np.diff(t) > 0):
        return _invalid("t_s must be strictly increasing", period)
    if not (math.isfinite(t_now) and t[0] - 1e-9 <= t_now <= t[-1] + 1e-9):
        return _invalid(f"t_now_s = {t_now_s} s outside the trajectory [{t[0]}, {t[-1]}] s", period)
    t_now = min(max(t_now, float(t[0])), float(t[-1]))
    if t.size == 1:
        return _at_rest(q[0], t_now, period, "single-sample trajectory: hold")
    path = HermitePath(t, q, qd)
    q0, v0, _ = path.evaluate(np.array([t_now]))
    lim = accel_margin * amax
    if float(np.max(np.abs(v0[0]))) == 0.0:
        return _at_rest(q0[0], t_now, period, f"at rest at t={t_now:.3f} s: hold")
    constant = _constant(path, t_now, period, lim)
    return constant if constant is not None else _greedy(path, t_now, period, lim)


def _constant(path: HermitePath, t_now: float, period: float, lim: FloatArray) -> StopRamp | None:
    """The shortest constant-deceleration ramp, or None if it needs more than
    :data:`CONSTANT_SLACK` x ``n_min`` periods (or would pass the trajectory's end)."""
    _, v0, _ = path.evaluate(np.array([t_now]))
    # at the start (tau-dot = 1) the q' term alone needs beta <= lim / |q'|: N >= n_min
    n_min = max(1, math.ceil(float(np.max(np.abs(v0[0]) / lim)) / period - 1e-9))
    n_max = max(math.floor(CONSTANT_SLACK * n_min), n_min + 10)
    remaining = float(path.t_s[-1]) - t_now

    def fits(n: int) -> bool:
        t_stop = n * period
        if t_stop / 2.0 > remaining:
            return False
        tt = np.arange(2 * n + 1, dtype=np.float64) * (period / 2.0)
        beta = 1.0 / t_stop
        _, d1, d2 = path.evaluate(t_now + tt - 0.5 * beta * tt * tt)
        taud = (1.0 - beta * tt)[:, None]
        return bool(np.all(np.abs(d2 * taud * taud - beta * d1) <= lim))

    if n_min > n_max or not fits(n_max):
        return None
    # the smallest feasible N found by bisection (feasibility is nearly monotone in N; the
    # result is always one that was checked)
    lo, n = n_min - 1, n_max
    while n - lo > 1:
        mid = (lo + n) // 2
        if fits(mid):
            n = mid
        else:
            lo = mid
    t_stop = n * period
    beta = 1.0 / t_stop
    tt = np.arange(n + 1, dtype=np.float64) * period
    tt[-1] = t_stop
    tau = t_now + tt - 0.5 * beta * tt * tt
    qs, d1, d2 = path.evaluate(tau)
    taud = (1.0 - beta * tt)[:, None]
    taud[-1] = 0.0
    reason = (
        f"controlled stop from t={t_now:.3f} s at constant path deceleration {beta:.3f} 1/s: "
        f"rest after {t_stop:.3f} s ({n} periods, {tau[-1] - t_now:.3f} s of the path)"
    )
    qdd = d2 * taud * taud - beta * d1
    return StopRamp(RampStatus.OK, reason, period, t_now + tt, qs, d1 * taud, qdd, tau, beta)


def _bounds(d1: list[float], d2: list[float], taud: float, lim: list[float]) -> tuple[float, float]:
    """``tau-ddot`` interval keeping ``|q'' taud^2 + q' tdd| <= lim`` for every joint."""
    lo, hi = -math.inf, math.inf
    tt2 = taud * taud
    for j in range(5):
        a1 = d1[j]
        if abs(a1) <= _TINY_SPEED:
            if abs(d2[j] * tt2) > lim[j]:
                return math.inf, -math.inf  # no tau-ddot helps this joint
            continue
        a2 = d2[j] * tt2
        b1, b2 = (-lim[j] - a2) / a1, (lim[j] - a2) / a1
        lo = max(lo, min(b1, b2))
        hi = min(hi, max(b1, b2))
    return lo, hi


def _least_violation(d1: list[float], d2: list[float], taud: float, lim: list[float]) -> float:
    """The ``tau-ddot <= 0`` minimising ``max_j |q'' taud^2 + q' tdd| / lim_j``.

    The objective is convex and piecewise linear; its minimum over ``x <= 0`` is at 0 or at a
    breakpoint (a term's zero, or two terms equal in magnitude): 26 candidates at most.
    """
    c = [d2[j] * taud * taud / lim[j] for j in range(5)]
    d = [d1[j] / lim[j] for j in range(5)]

    def worst(x: float) -> float:
        return max(abs(c[0] + d[0] * x), abs(c[1] + d[1] * x), abs(c[2] + d[2] * x),
                   abs(c[3] + d[3] * x), abs(c[4] + d[4] * x))  # fmt: skip

    candidates = [0.0]
    for i in range(5):
        if abs(d[i]) > _TINY_SPEED:
            candidates.append(-c[i] / d[i])
        for j in range(i + 1, 5):
            for sgn in (1.0, -1.0):
                den = d[i] - sgn * d[j]
                if abs(den) > _TINY_SPEED:
                    candidates.append((sgn * c[j] - c[i]) / den)
    best_x, best = 0.0, worst(0.0)
    for x in candidates:
        if x < 0.0:
            w = worst(x)
            if w < best:
                best_x, best = x, w
    return best_x


def _greedy(path: HermitePath, t_now: float, period: float, lim: FloatArray) -> StopRamp:
    """Per period, the most negative tau-ddot the acceleration bounds allow in it.

    The bounds are taken at the period's start, middle and end (the state at the middle and
    end depends on the choice: one tightening pass, then the choice is halved until the
    middle and end bounds hold). If no deceleration is allowed at the start (a joint past the margin
    already), the least-violating ``tau-ddot <= 0`` is used (0: the trajectory's own
    scaling). A sequential loop on Python floats: ~20 us per period.
    """
    t_list: list[float] = path.t_s.tolist()
    t_end = t_list[-1]
    lim_l: list[float] = lim.tolist()
    tau, taud = t_now, 1.0
    taus, tauds, tdds = [tau], [taud], []
    max_steps = math.ceil((t_end - t_now) / period) + 2
    reached_end = False
    h = period

    def state(x: float, frac: float) -> tuple[float, float]:
        dt = frac * h
        return tau + taud * dt + 0.5 * x * dt * dt, max(0.0, taud + x * dt)

    def allowed(x: float) -> bool:
        for frac in (0.5, 1.0):  # the start's bound holds by construction
            tq, tdq = state(x, frac)
            d1, d2 = path.derivatives_at(tq, t_list)
            lo, hi = _bounds(d1, d2, tdq, lim_l)
            if not lo <= x <= hi:
                return False
        return True

    for _ in range(max_steps):
        d1, d2 = path.derivatives_at(tau, t_list)
        lo, hi = _bounds(d1, d2, taud, lim_l)
        if lo <= min(hi, 0.0):
            tdd = lo
            for frac in (0.5, 1.0):  # tighten by the bounds at the middle and the end
                tq, tdq = state(max(tdd, -taud / h), frac)
                m1, m2 = path.derivatives_at(tq, t_list)
                tdd = max(tdd, _bounds(m1, m2, tdq, lim_l)[0])
            tdd = min(tdd, 0.0)
            for _halve in range(30):
                if allowed(max(tdd, -taud / h)):
                    break
                tdd *= 0.5
        else:
            tdd = _least_violation(d1, d2, taud, lim_l)
        if taud + tdd * h <= 0.0:
            tdd = -taud / h
        tau_next = tau + taud * h + 0.5 * tdd * h * h
        taud = max(0.0, taud + tdd * h)
        if tau_next >= t_end:
            reached_end = True
            tau_next = t_end
        tau = tau_next
        taus.append(tau)
        tauds.append(taud)
        tdds.append(tdd)
        if taud == 0.0 or reached_end:
            break
    tau_a = np.asarray(taus)
    taud_a = np.asarray(tauds)
    taud_a[-1] = 0.0
    tdd_a = np.asarray([*tdds, 0.0])
    qs, dq, ddq = path.evaluate(tau_a)
    qdd = ddq * (taud_a * taud_a)[:, None] + dq * tdd_a[:, None]
    n = tau_a.size - 1
    tt = t_now + np.arange(n + 1, dtype=np.float64) * period
    if reached_end:
        reason = (
            f"controlled stop from t={t_now:.3f} s: the trajectory's own end at t={t_end:.3f} s "
            "comes first; following it to rest"
        )
        status = RampStatus.TRAJECTORY_END
    else:
        reason = (
            f"controlled stop from t={t_now:.3f} s at the largest deceleration the limits allow "
            f"per period: rest after {n * period:.3f} s ({n} periods, {tau - t_now:.3f} s of "
            "the path)"
        )
        status = RampStatus.OK
    return StopRamp(status, reason, period, tt, qs, dq * taud_a[:, None], qdd, tau_a, 0.0)


def _at_rest(q: FloatArray, t_now: float, period: float, reason: str) -> StopRamp:
    z = np.zeros((1, 5))
    return StopRamp(
        RampStatus.AT_REST,
        reason,
        period,
        np.array([t_now]),
        np.asarray(q, dtype=np.float64).reshape(1, 5).copy(),
        z,
        z.copy(),
        np.array([t_now]),
    )


def controlled_stop(
    traj: Any, t_now_s: float, qdd_max_rad_s2: ArrayLike, *, accel_margin: float = ACCEL_MARGIN
) -> StopRamp:
    """:func:`controlled_stop_ramp` for a ``Trajectory``-like value (``t_s``, ``q_rad``,
    ``qd_rad_s``, ``control_period_s``); ``INVALID_INPUT`` if it lacks them."""
    try:
        t, q, qd = traj.t_s, traj.q_rad, traj.qd_rad_s
        period = float(traj.control_period_s)
    except (AttributeError, TypeError, ValueError) as exc:
        return _invalid(f"not a trajectory: {type(exc).__name__}: {exc}", 1.0)
    return controlled_stop_ramp(
        t, q, qd, t_now_s, qdd_max_rad_s2, control_period_s=period, accel_margin=accel_margin
    )
