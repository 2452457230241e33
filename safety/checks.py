"""Pure safety checks: a timed trajectory before it runs, each setpoint before it is sent, each
measurement after it is read.

Every function is a function of its arguments only (time comes in as ``t_s``); each returns
its findings as :class:`~safety.events.SafetyEvent` values (an empty list when clean), never
None, never a print. Severities follow :data:`safety.events.SEVERITY_TABLE`.

* :func:`preflight` checks a whole trajectory, vectorised over its samples: limits, pivot
  error from the full five-joint forward kinematics, Euclidean clearance of tip and shaft,
  tip speed, NaN/inf, and the start state against the measured one.
* :func:`check_setpoint` checks one setpoint (5,) before it is sent (0x607A target
  position): limits, the velocity implied by the step, clearance, pivot error, NaN.
* :func:`check_measured` checks one feedback read (0x6064 position actual value, 0x6041
  statusword) and the drives' status: pivot error and clearance of the *measured* five
  joints, limits, following error, feedback age, heartbeat, EMCY, drive faults, bus errors,
  deadline overrun, NaN.

The per-cycle pair runs on Python floats (``safety.geometry``'s scalar models): numpy's
per-call overhead (1-5 us) would dominate a 5-joint check. ``python -m benchmarks.safety`` prints
its cost per cycle (p50 about 20-25 us along a planned trajectory, 30-50 us with the tip
within the warning band of an ellipsoidal organ, on the 2-core development machine); the
tests never assert wall-clock time. :func:`preflight` takes 1.5-3 ms for ~2500 samples.

Geometry: ``safety.geometry`` (the monitor's own forward kinematics and distances; organ
clearance is the shaft's clearance less the pivot error, a lower bound for the real shaft).
Frames: patient frame, mm, z up. Joints ``q1..q5`` are indices 0..4.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planning.kinematics import SaroaKinematics
from planning.robot import JOINT_NAMES
from safety.config import SafetyLimits
from safety.events import Check, SafetyEvent, Severity
from safety.geometry import ArmModel, ClearanceModel, SceneLike, clearance_profile

FloatArray = NDArray[np.float64]
N_JOINTS = 5
HARD, SOFT, WARNING = Severity.HARD, Severity.SOFT, Severity.WARNING

__all__ = [
    "REPORT_ORDER",
    "DriveLike",
    "MeasuredLike",
    "PreflightReport",
    "SafetyModel",
    "TrajectoryLike",
    "WorstCase",
    "at_rest",
    "check_measured",
    "check_setpoint",
    "preflight",
    "safety_model",
]


# --------------------------------------------------------------------------- inputs


class TrajectoryLike(Protocol):
    """The fields of ``planning.timing.Trajectory`` the checks read (duck typed).

    ``t_s`` (K,) s, ``q_rad`` / ``qd_rad_s`` / ``qdd_rad_s2`` (K, 5), ``control_period_s``.
    An optional ``limits_used`` (five objects with ``q_min_rad``, ``q_max_rad``,
    ``qd_max_rad_s``, ``qdd_max_rad_s2`` and optionally ``qddd_max_rad_s3``) tightens the
    limits to the scaled ones.
    """

    @property
    def t_s(self) -> FloatArray: ...

    @property
    def q_rad(self) -> FloatArray: ...

    @property
    def qd_rad_s(self) -> FloatArray: ...

    @property
    def qdd_rad_s2(self) -> FloatArray: ...

    @property
    def control_period_s(self) -> float: ...


class MeasuredLike(Protocol):
    """The fields of ``drivers.base.MeasuredState`` the checks read."""

    @property
    def status(self) -> Any: ...

    @property
    def reason(self) -> str: ...

    @property
    def q_rad(self) -> Any: ...

    @property
    def qd_rad_s(self) -> Any: ...

    @property
    def qd_known(self) -> bool: ...

    @property
    def age_s(self) -> Any: ...


class DriveLike(Protocol):
    """The fields of ``drivers.base.DriveStatus`` the checks read.

    ``nodes``: ``NodeStatus`` values in joint order (node ``k`` drives joint ``k``), as the
    CANopen driver reports them.
    """

    @property
    def reason(self) -> str: ...

    @property
    def nodes(self) -> Sequence[Any]: ...

    @property
    def emcy(self) -> Sequence[Any]: ...

    @property
    def rx_errors(self) -> int: ...

    @property
    def tx_errors(self) -> int: ...

    @property
    def watchdog_tripped(self) -> bool: ...

    @property
    def receive_thread_alive(self) -> bool: ...

    @property
    def fault(self) -> bool: ...


# --------------------------------------------------------------------------- model


@dataclass(frozen=True)
class SafetyModel:
    """Everything per-arm and per-scene the checks need, precomputed as Python floats."""

    arm: ArmModel
    clearance: ClearanceModel
    q_min_rad: tuple[float, ...]
    q_max_rad: tuple[float, ...]
    qd_max_rad_s: tuple[float, ...]
    qdd_max_rad_s2: tuple[float, ...]
    qddd_max_rad_s3: tuple[float, ...]

    @classmethod
    def build(cls, kin: SaroaKinematics, scene: SceneLike) -> SafetyModel:
        """From the shared robot description, set-up and scene."""
        robot = kin.robot
        return cls(
            arm=ArmModel.from_kinematics(kin),
            clearance=ClearanceModel.from_scene(scene),
            q_min_rad=tuple(float(v) for v in kin.q_min_rad),
            q_max_rad=tuple(float(v) for v in kin.q_max_rad),
            qd_max_rad_s=tuple(float(v) for v in robot.qd_max_rad_s),
            qdd_max_rad_s2=tuple(float(v) for v in robot.qdd_max_rad_s2),
            qddd_max_rad_s3=tuple(float(v) for v in robot.qddd_max_rad_s3),
        )


_MODELS: dict[tuple[int, int], tuple[object, object, SafetyModel]] = {}
_MODELS_MAX = 16


def safety_model(kin: SaroaKinematics, scene: SceneLike) -> SafetyModel:
    """The :class:`SafetyModel` of ``(kin, scene)``, memoised by identity.

    Both are immutable by convention (``SaroaKinematics`` is "pure: no state beyond
    parameters"; scenes are built from frozen specs), so the memo caches a pure function.
    It holds references to its keys, so an ``id`` is never reused while cached.
    """
    key = (id(kin), id(scene))
    hit = _MODELS.get(key)
    if hit is not None and hit[0] is kin and hit[1] is scene:
        return hit[2]
    model = SafetyModel.build(kin, scene)
    if len(_MODELS) >= _MODELS_MAX:
        _MODELS.pop(next(iter(_MODELS)))
    _MODELS[key] = (kin, scene, model)
    return model


# --------------------------------------------------------------------------- helpers


class _Sink:
    """Collects events of one check call (one source, one default time)."""

    __slots__ = ("events", "source", "t_s")

    def __init__(self, source: str, t_s: float) -> None:
        self.events: list[SafetyEvent] = []
        self.source = source
        self.t_s = t_s

    def add(
        self,
        check: Check,
        severity: Severity,
        value: float,
        limit: float,
        units: str,
        reason: str,
        *,
        joint: int | None = None,
        surface: str | None = None,
        node_id: int | None = None,
        t_s: float | None = None,
    ) -> None:
        when = self.t_s if t_s is None else float(t_s)
        self.events.append(
            SafetyEvent(
                check,
                severity,
                float(value),
                float(limit),
                units,
                when,
                reason,
                joint=joint,
                surface=surface,
                node_id=node_id,
                source=self.source,
            )
        )


def _at(t_s: float) -> str:
    return f"at t={t_s:.3f} s"


def _pos_reason(j: int, value: float, lo: float, hi: float, t_s: float, what: str) -> str:
    bound, op, side = (hi, ">", "max") if value > hi else (lo, "<", "min")
    return (
        f"{what}{JOINT_NAMES[j]} = {value:.4f} rad ({math.degrees(value):.2f} deg) {op} {side} "
        f"{bound:.4f} rad ({math.degrees(bound):.2f} deg) {_at(t_s)}"
    )


def _clearance_reason(surface: str, value: float, limit: float, t_s: float, what: str) -> str:
    return f"{what}organ clearance to {surface} {value:.2f} mm < {limit:.2f} mm {_at(t_s)}"


def _pivot_reason(value: float, limit: float, t_s: float, what: str) -> str:
    return f"{what}pivot error {value:.3f} mm > {limit:.3f} mm {_at(t_s)}"


def _as_floats(x: Any) -> list[float] | None:
    """A length-5 list of floats from an array-like, or None if it is not that shape."""
    if isinstance(x, np.ndarray):
        if x.shape != (N_JOINTS,):
            return None
        out: list[float] = x.astype(np.float64, copy=False).tolist()
        return out
    try:
        vals = [float(v) for v in x]
    except (TypeError, ValueError):
        return None
    return vals if len(vals) == N_JOINTS else None


def _finite(x: float) -> bool:
    """False for NaN and +-inf (cheaper than ``math.isfinite`` in the per-cycle path)."""
    return x - x == 0.0


def _all_finite(xs: list[float]) -> bool:
    return all(x - x == 0.0 for x in xs)


_NAMES: dict[Any, str] = {}


def _name(value: Any) -> str:
    """``value.name`` (an enum member's), memoised: enum attribute access costs ~0.5 us."""
    try:
        return _NAMES[value]
    except KeyError:
        name = str(getattr(value, "name", value))
        if len(_NAMES) < 1024:
            _NAMES[value] = name
        return name
    except TypeError:  # unhashable: no memo
        return str(getattr(value, "name", value))


def _status_ok(status: Any) -> bool:
    return _name(status) == "OK"


# --------------------------------------------------------------------------- per-cycle


def _geometry(
    out: _Sink, m: SafetyModel, q: list[float], limits: SafetyLimits, what: str
) -> tuple[float, float, float]:
    """Pivot error and clearance of one configuration; returns its tip (mm)."""
    tip, wrist, d = m.arm.forward5(q)
    pe = m.arm.pivot_error_mm(wrist, d)
    if not pe <= limits.pivot_error_warning_mm:
        hard = not pe <= limits.pivot_error_hard_mm
        lim = limits.pivot_error_hard_mm if hard else limits.pivot_error_warning_mm
        out.add(
            Check.PIVOT_ERROR,
            HARD if hard else WARNING,
            pe,
            lim,
            "mm",
            _pivot_reason(pe, lim, out.t_s, what),
        )
    for name, value in m.clearance.below(tip, limits.organ_clearance_warning_mm, pe):
        hard = not value >= limits.organ_clearance_hard_mm
        lim = limits.organ_clearance_hard_mm if hard else limits.organ_clearance_warning_mm
        out.add(
            Check.ORGAN_CLEARANCE,
            HARD if hard else WARNING,
            value,
            lim,
            "mm",
            _clearance_reason(name, value, lim, out.t_s, what),
            surface=name,
        )
    return tip


def _positions(out: _Sink, m: SafetyModel, q: list[float], tol: float, what: str) -> None:
    for j in range(N_JOINTS):
        lo, hi, v = m.q_min_rad[j], m.q_max_rad[j], q[j]
        if v < lo - tol or v > hi + tol:
            reason = _pos_reason(j, v, lo, hi, out.t_s, what)
            out.add(Check.JOINT_POSITION, HARD, v, hi if v > hi else lo, "rad", reason, joint=j)


def _non_finite_joints(out: _Sink, q: list[float], what: str, units: str) -> bool:
    """NON_FINITE events for the non-finite entries; True if there were any."""
    bad = False
    for j in range(N_JOINTS):
        if not _finite(q[j]):
            bad = True
            reason = f"{what} {JOINT_NAMES[j]} = {q[j]} is not finite {_at(out.t_s)}"
            out.add(Check.NON_FINITE, HARD, q[j], 0.0, units, reason, joint=j)
    return bad


def check_setpoint(
    q_rad: ArrayLike,
    prev_q_rad: ArrayLike | None,
    dt_s: float,
    kin: SaroaKinematics,
    scene: SceneLike,
    limits: SafetyLimits,
    t_s: float,
    *,
    prev_qd_rad_s: ArrayLike | None = None,
) -> list[SafetyEvent]:
    """Check one position setpoint (0x607A target position) before it is sent.

    ``q_rad``: (5,) rad, the setpoint for time ``t_s`` (s, caller's clock). ``prev_q_rad``:
    (5,) the previous setpoint (or the held position), None for the first one; ``dt_s``: the
    time between the two, s. ``prev_qd_rad_s``: (5,) the previous step's velocity, rad/s, to
    check the implied acceleration (optional).

    Findings: NON_FINITE (HARD; geometry is then skipped), JOINT_POSITION (HARD, robot
    limits + ``joint_limit_tolerance_rad``), PIVOT_ERROR from ``forward5`` (HARD / WARNING),
    ORGAN_CLEARANCE of tip and shaft (HARD / WARNING), JOINT_VELOCITY implied by the step
    (HARD), TIP_SPEED implied by the step (SOFT), JOINT_ACCELERATION (SOFT), CLOCK (HARD,
    ``dt_s`` not positive).
    """
    out = _Sink("setpoint", t_s if _finite(t_s) else math.nan)
    if not _finite(t_s):
        out.add(Check.NON_FINITE, HARD, t_s, 0.0, "s", f"setpoint time t_s = {t_s} not finite")
    q = _as_floats(q_rad)
    if q is None:
        why = f"setpoint must be {N_JOINTS} joint values, got shape {np.shape(q_rad)}"
        out.add(Check.TRAJECTORY_FORMAT, HARD, math.nan, N_JOINTS, "count", why)
        return out.events
    if _non_finite_joints(out, q, "setpoint", "rad"):
        return out.events
    m = safety_model(kin, scene)
    _positions(out, m, q, limits.joint_limit_tolerance_rad, "setpoint ")
    tip = _geometry(out, m, q, limits, "setpoint ")
    if prev_q_rad is None:
        return out.events
    prev = _as_floats(prev_q_rad)
    if prev is None or not _all_finite(prev):
        why = f"previous setpoint {prev_q_rad!r} is not {N_JOINTS} finite values"
        out.add(Check.NON_FINITE, HARD, math.nan, 0.0, "rad", why)
        return out.events
    if not (_finite(dt_s) and dt_s > 0.0):
        check = Check.CLOCK if _finite(dt_s) else Check.NON_FINITE
        why = f"setpoint step dt_s = {dt_s} s must be finite and > 0 {_at(out.t_s)}"
        out.add(check, HARD, dt_s, 0.0, "s", why)
        return out.events
    rtol = 1.0 + limits.rate_tolerance
    inv_dt = 1.0 / dt_s
    vel = [(q[j] - prev[j]) * inv_dt for j in range(N_JOINTS)]
    for j in range(N_JOINTS):
        lim = m.qd_max_rad_s[j]
        if abs(vel[j]) > lim * rtol:
            why = (
                f"setpoint step {JOINT_NAMES[j]} velocity {vel[j]:.4f} rad/s exceeds "
                f"{lim:.4f} rad/s ({q[j] - prev[j]:+.5f} rad in {dt_s * 1e3:.3f} ms) "
                f"{_at(out.t_s)}"
            )
            out.add(Check.JOINT_VELOCITY, HARD, vel[j], lim, "rad/s", why, joint=j)
    ptip, _, _ = m.arm.forward5(prev)
    speed = math.dist(tip, ptip) * inv_dt
    vmax = limits.tip_speed_max_mm_s
    if speed > vmax * rtol:
        why = f"setpoint tip speed {speed:.2f} mm/s > {vmax:.2f} mm/s {_at(out.t_s)}"
        out.add(Check.TIP_SPEED, SOFT, speed, vmax, "mm/s", why)
    if prev_qd_rad_s is None:
        return out.events
    pqd = _as_floats(prev_qd_rad_s)
    if pqd is None or not _all_finite(pqd):
        why = f"previous setpoint velocity {prev_qd_rad_s!r} is not {N_JOINTS} finite values"
        out.add(Check.NON_FINITE, HARD, math.nan, 0.0, "rad/s", why)
        return out.events
    for j in range(N_JOINTS):
        acc = (vel[j] - pqd[j]) * inv_dt
        lim = m.qdd_max_rad_s2[j]
        if abs(acc) > lim * rtol:
            why = (
                f"setpoint step {JOINT_NAMES[j]} acceleration {acc:.4f} rad/s^2 exceeds "
                f"{lim:.4f} rad/s^2 {_at(out.t_s)}"
            )
            out.add(Check.JOINT_ACCELERATION, SOFT, acc, lim, "rad/s^2", why, joint=j)
    return out.events


def check_measured(
    measured: MeasuredLike,
    setpoint_q_rad: ArrayLike | None,
    drive: DriveLike,
    kin: SaroaKinematics,
    scene: SceneLike,
    limits: SafetyLimits,
    t_s: float,
    lateness_s: float,
    *,
    prev_drive: DriveLike | None = None,
) -> list[SafetyEvent]:
    """Check one feedback read and the drives' status, after each read.

    ``measured``: a ``MeasuredState`` (``q_rad`` (5,) rad from 0x6064, ``qd_rad_s``,
    ``age_s`` (5,) s, ``status``). ``setpoint_q_rad``: (5,) the setpoint the measurement
    should follow (None while nothing was commanded). ``drive``: a ``DriveStatus``;
    ``prev_drive``: the previous cycle's, to see EMCY records and CAN error counters that are
    new. ``t_s``: now, s. ``lateness_s``: how late this cycle started against its deadline, s.

    Findings (severity): NON_FINITE (HARD), DEADLINE (WARNING / SOFT / HARD beyond the
    feedback watchdog ``feedback_age_max_s``), FEEDBACK_AGE (HARD),
    JOINT_POSITION (HARD, + ``measured_joint_limit_tolerance_rad``), JOINT_VELOCITY (HARD,
    measured speed over the limit + ``measured_velocity_tolerance``), PIVOT_ERROR and
    ORGAN_CLEARANCE of the measured configuration (HARD / WARNING), FOLLOWING_ERROR (WARNING
    beyond the window 0x6065, escalated by the monitor after the timeout 0x6066; HARD beyond
    ``following_error_hard_rad`` or when a drive flags it, statusword bit 13), HEARTBEAT
    (HARD), EMCY (HARD), DRIVE_FAULT (HARD), BUS_ERROR (SOFT for new rx/tx errors, HARD for a
    dead receive thread).
    """
    out = _Sink("measured", t_s if _finite(t_s) else math.nan)
    now = out.t_s
    if not _finite(t_s):
        out.add(Check.NON_FINITE, HARD, t_s, 0.0, "s", f"measurement time t_s = {t_s} not finite")
    # --- deadline ---------------------------------------------------------------------------
    if not _finite(lateness_s):
        why = f"cycle lateness {lateness_s} s is not finite {_at(now)}"
        out.add(Check.NON_FINITE, HARD, lateness_s, 0.0, "s", why)
    elif lateness_s > limits.deadline_warning_s:
        # later than the feedback watchdog: the loop was blind for longer than a stale
        # measurement is allowed to be (and the drives may have stopped on their own)
        blind_s = max(limits.feedback_age_max_s, limits.deadline_overrun_max_s)
        if lateness_s > blind_s:
            sev, lim, what = HARD, blind_s, " (the feedback watchdog)"
        elif lateness_s > limits.deadline_overrun_max_s:
            sev, lim, what = SOFT, limits.deadline_overrun_max_s, ""
        else:
            sev, lim, what = WARNING, limits.deadline_warning_s, ""
        why = f"control cycle {lateness_s * 1e3:.2f} ms late > {lim * 1e3:.2f} ms{what} {_at(now)}"
        out.add(Check.DEADLINE, sev, lateness_s, lim, "s", why)
    # --- feedback ----------------------------------------------------------------------------
    age_max = limits.feedback_age_max_s
    if not _status_ok(measured.status):
        why = f"feedback not OK ({measured.reason}) {_at(now)}"
        out.add(Check.FEEDBACK_AGE, HARD, math.nan, age_max, "s", why)
    ages = _as_floats(measured.age_s)
    q = _as_floats(measured.q_rad)
    if ages is None or q is None:
        why = f"measurement must have {N_JOINTS} positions and {N_JOINTS} ages"
        out.add(Check.TRAJECTORY_FORMAT, HARD, math.nan, N_JOINTS, "count", why)
        q = None
    else:
        for j in range(N_JOINTS):
            a = ages[j]
            if math.isnan(a) or a == -math.inf:
                why = f"{JOINT_NAMES[j]} feedback age {a} is not a time {_at(now)}"
                out.add(Check.NON_FINITE, HARD, a, age_max, "s", why, joint=j)
            elif a < 0.0:
                why = f"{JOINT_NAMES[j]} feedback age {a * 1e3:.3f} ms is negative {_at(now)}"
                out.add(Check.CLOCK, HARD, a, 0.0, "s", why, joint=j)
            elif a > age_max:
                why = (
                    f"{JOINT_NAMES[j]} feedback {a * 1e3:.1f} ms old > {age_max * 1e3:.1f} ms "
                    f"{_at(now)}"
                )
                out.add(Check.FEEDBACK_AGE, HARD, a, age_max, "s", why, joint=j)
        if _non_finite_joints(out, q, "measured", "rad"):
            q = None
    m = safety_model(kin, scene)
    if q is not None:
        _positions(out, m, q, limits.measured_joint_limit_tolerance_rad, "measured ")
        _geometry(out, m, q, limits, "measured ")
    # --- measured velocity --------------------------------------------------------------------
    qd = _as_floats(measured.qd_rad_s) if measured.qd_known else None
    if qd is not None and not _non_finite_joints(out, qd, "measured velocity", "rad/s"):
        vtol = 1.0 + limits.measured_velocity_tolerance
        for j in range(N_JOINTS):
            v, lim = qd[j], m.qd_max_rad_s[j]
            if abs(v) > lim * vtol:
                why = (
                    f"measured {JOINT_NAMES[j]} velocity {v:.4f} rad/s exceeds {lim:.4f} rad/s "
                    f"(+{limits.measured_velocity_tolerance:.0%}) {_at(now)}"
                )
                out.add(Check.JOINT_VELOCITY, HARD, v, lim, "rad/s", why, joint=j)
    # --- following error (host mirror of 0x6065 window / 0x6066 timeout) ------------------------
    if setpoint_q_rad is not None:
        sp = _as_floats(setpoint_q_rad)
        if sp is None or not _all_finite(sp):
            why = f"commanded setpoint {setpoint_q_rad!r} is not {N_JOINTS} finite values"
            out.add(Check.NON_FINITE, HARD, math.nan, 0.0, "rad", why)
        elif q is not None:
            window, gross = limits.following_error_window_rad, limits.following_error_hard_rad
            for j in range(N_JOINTS):
                e = q[j] - sp[j]
                if abs(e) > window:
                    hard = abs(e) > gross
                    lim = gross if hard else window
                    why = (
                        f"following error on {JOINT_NAMES[j]} {e:+.4f} rad beyond {lim:.4f} rad "
                        f"(0x6065 window {window:.4f} rad) {_at(now)}"
                    )
                    sev = HARD if hard else WARNING
                    out.add(Check.FOLLOWING_ERROR, sev, e, lim, "rad", why, joint=j)
    _drive_checks(out, drive, prev_drive, limits)
    return out.events


def _drive_checks(
    out: _Sink, drive: DriveLike, prev: DriveLike | None, limits: SafetyLimits
) -> None:
    """Heartbeat, EMCY, drive faults, bus errors of a ``DriveStatus``-like value."""
    now = out.t_s
    n_before = len(out.events)
    nodes = drive.nodes
    if len(nodes) != N_JOINTS:
        why = f"{len(nodes)} drives reported, expected {N_JOINTS} {_at(now)}"
        out.add(Check.HEARTBEAT, HARD, len(nodes), N_JOINTS, "count", why)
    hb_max = limits.heartbeat_age_max_s
    for j, n in enumerate(nodes):
        nid = int(n.node_id)
        jt = j if j < N_JOINTS else None
        hb = float(n.heartbeat_age_s)
        if n.heartbeat_lost or not 0.0 <= hb <= hb_max:
            why = (
                f"node {nid} heartbeat lost (last {hb * 1e3:.0f} ms ago, limit "
                f"{hb_max * 1e3:.0f} ms) {_at(now)}"
            )
            out.add(Check.HEARTBEAT, HARD, hb, hb_max, "s", why, joint=jt, node_id=nid)
        if n.feedback_stale:
            age = float(n.feedback_age_s)
            why = f"node {nid} feedback stale ({age * 1e3:.1f} ms) {_at(now)}"
            lim = limits.feedback_age_max_s
            out.add(Check.FEEDBACK_AGE, HARD, age, lim, "s", why, joint=jt, node_id=nid)
        if n.following_error:
            why = (
                f"node {nid} reports a following error (statusword 0x6041 bit 13, "
                f"0x6065/0x6066) {_at(now)}"
            )
            out.add(Check.FOLLOWING_ERROR, HARD, 1.0, 0.0, "flag", why, joint=jt, node_id=nid)
        if n.emcy_active:
            mine = [r for r in drive.emcy if int(r.node_id) == nid]
            code = f" (last 0x{int(mine[-1].error_code):04X})" if mine else ""
            why = f"node {nid} EMCY active{code} {_at(now)}"
            out.add(Check.EMCY, HARD, 1.0, 0.0, "flag", why, joint=jt, node_id=nid)
        state = _name(n.cia402_state)
        if n.fault:
            why = f"node {nid} drive fault (state {state}) {_at(now)}"
            out.add(Check.DRIVE_FAULT, HARD, 1.0, 0.0, "flag", why, joint=jt, node_id=nid)
        elif limits.require_operation_enabled and state != "OPERATION_ENABLED":
            why = f"node {nid} not OPERATION ENABLED (state {state}) {_at(now)}"
            out.add(Check.DRIVE_FAULT, HARD, 0.0, 1.0, "flag", why, joint=jt, node_id=nid)
    if prev is not None:
        newest = max((float(r.t_s) for r in prev.emcy), default=-math.inf) if drive.emcy else 0.0
        for r in drive.emcy:
            if float(r.t_s) > newest:
                nid = int(r.node_id)
                desc = r.describe() if hasattr(r, "describe") else f"node {nid} EMCY"
                out.add(Check.EMCY, HARD, float(r.error_code), 0.0, "code", f"new EMCY: {desc}",
                        node_id=nid)  # fmt: skip
        last = str(getattr(drive, "last_error", ""))
        for name, cur, before in (
            ("rx", drive.rx_errors, prev.rx_errors),
            ("tx", drive.tx_errors, prev.tx_errors),
        ):
            if cur > before:
                why = f"CAN {name} errors +{cur - before} (to {cur}){': ' + last if last else ''}"
                out.add(Check.BUS_ERROR, SOFT, cur - before, 0.0, "count", f"{why} {_at(now)}")
    if not drive.receive_thread_alive:
        why = f"CAN receive thread is not running {_at(now)}"
        out.add(Check.BUS_ERROR, HARD, 0.0, 1.0, "flag", why)
    if drive.watchdog_tripped:
        why = f"driver watchdog tripped ({drive.reason}) {_at(now)}"
        out.add(Check.DRIVE_FAULT, HARD, 1.0, 0.0, "flag", why)
    if drive.fault and not any(e.severity is HARD for e in out.events[n_before:]):
        why = f"drives report a fault: {drive.reason} {_at(now)}"
        out.add(Check.DRIVE_FAULT, HARD, 1.0, 0.0, "flag", why)


def at_rest(measured: MeasuredLike, limits: SafetyLimits) -> bool:
    """True when every joint's measured speed is known and at most ``rest_velocity_rad_s``.

    For :class:`~safety.monitor.MonitorInputs` ``at_rest``: the end of a controlled stop,
    and a precondition of ``reset``.
    """
    if not measured.qd_known:
        return False
    qd = _as_floats(measured.qd_rad_s)
    lim = limits.rest_velocity_rad_s
    return qd is not None and all(abs(v) <= lim for v in qd)


# --------------------------------------------------------------------------- preflight


@dataclass(frozen=True)
class WorstCase:
    """The worst sample of one check over a trajectory, violating or not.

    ``value`` in ``units``: the largest pivot error, the smallest clearance, the largest rate
    (absolute), the position nearest a limit, the largest start deviation, ...
    """

    check: Check
    value: float
    limit: float
    units: str
    t_s: float
    joint: int | None = None
    surface: str | None = None

    def describe(self) -> str:
        """One line, e.g. ``organ_clearance to bladder: 20.76 mm (limit 2 mm) at t=...``."""
        where = ""
        if self.joint is not None:
            where = f" on {JOINT_NAMES[self.joint]}"
        elif self.surface is not None:
            where = f" to {self.surface}"
        return (
            f"{self.check.value}{where}: {self.value:.4g} {self.units} "
            f"(limit {self.limit:.4g} {self.units}) {_at(self.t_s)}"
        )


@dataclass(frozen=True)
class PreflightReport:
    """The verdict on a whole trajectory.

    ``ok``: no SOFT or HARD finding (warnings allowed). ``events``: every finding, at most one
    per check, kind (planned / implied), severity and joint or surface: the worst sample,
    with the count and time span of the violating samples in the reason. ``worst``: per
    check, the worst sample whether or not it violates. ``reason``: one line, the worst
    blocking finding, or a summary.
    """

    ok: bool
    events: tuple[SafetyEvent, ...]
    worst: dict[Check, WorstCase] = field(default_factory=dict)
    reason: str = ""
    n_samples: int = 0

    def blocking(self) -> tuple[SafetyEvent, ...]:
        """SOFT and HARD findings, most severe first (then in :data:`REPORT_ORDER`)."""
        return _by_importance(e for e in self.events if e.severity >= SOFT)

    def find(
        self, check: Check, *, joint: int | None = None, surface: str | None = None
    ) -> list[SafetyEvent]:
        """Findings of one check (optionally for one joint or surface)."""
        return [
            e
            for e in self.events
            if e.check is check
            and (joint is None or e.joint == joint)
            and (surface is None or e.surface == surface)
        ]


REPORT_ORDER: tuple[Check, ...] = (
    Check.NON_FINITE,
    Check.TRAJECTORY_FORMAT,
    Check.ORGAN_CLEARANCE,
    Check.PIVOT_ERROR,
    Check.JOINT_POSITION,
    Check.START_STATE,
    Check.END_STATE,
    Check.JOINT_VELOCITY,
    Check.JOINT_ACCELERATION,
    Check.JOINT_JERK,
    Check.TIP_SPEED,
)
"""Which finding a report's one-line ``reason`` names first, among equally severe ones: the
ones that mean harm (tissue, port) before the ones that mean a bad timing."""


def _by_importance(events: Iterable[SafetyEvent]) -> tuple[SafetyEvent, ...]:
    rank = {c: i for i, c in enumerate(REPORT_ORDER)}
    return tuple(sorted(events, key=lambda e: (-int(e.severity), rank.get(e.check, len(rank)))))


def _span(mask: NDArray[np.bool_], t_abs: FloatArray) -> str:
    idx = np.flatnonzero(mask)
    if idx.size <= 1:
        return ""
    return f" ({idx.size} samples, t={t_abs[idx[0]]:.3f}..{t_abs[idx[-1]]:.3f} s)"


def _used_limits(
    traj: Any, m: SafetyModel, tol: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, list[str]]:
    """Effective limits: the robot's, tightened by ``traj.limits_used`` when present (its
    ``qddd_max_rad_s3`` is optional: without it the robot's jerk limit applies)."""
    q_lo, q_hi = np.array(m.q_min_rad), np.array(m.q_max_rad)
    qd, qdd = np.array(m.qd_max_rad_s), np.array(m.qdd_max_rad_s2)
    qddd = np.array(m.qddd_max_rad_s3)
    problems: list[str] = []
    used = getattr(traj, "limits_used", None)
    if used is None or len(used) == 0:
        return q_lo, q_hi, qd, qdd, qddd, problems
    if len(used) != N_JOINTS:
        problems.append(f"limits_used has {len(used)} entries, expected {N_JOINTS}")
        return q_lo, q_hi, qd, qdd, qddd, problems
    for j, lim in enumerate(used):
        name = JOINT_NAMES[j]
        try:
            u = [float(lim.q_min_rad), float(lim.q_max_rad)]
            u += [float(lim.qd_max_rad_s), float(lim.qdd_max_rad_s2)]
            u.append(float(getattr(lim, "qddd_max_rad_s3", qddd[j])))
        except (AttributeError, TypeError, ValueError):
            problems.append(f"limits_used[{j}] is not a joint limit")
            continue
        if not all(math.isfinite(v) for v in u) or min(u[2:]) <= 0:
            problems.append(f"limits_used {name} {u} not finite and positive")
            continue
        for what, v, robot_v in (
            ("qd_max", u[2], qd[j]),
            ("qdd_max", u[3], qdd[j]),
            ("qddd_max", u[4], qddd[j]),
        ):
            if v > robot_v * (1.0 + tol):
                problems.append(
                    f"limits_used {name} {what} {v:.4f} exceeds the robot's {robot_v:.4f}"
                )
        q_lo[j], q_hi[j] = max(q_lo[j], u[0]), min(q_hi[j], u[1])
        qd[j], qdd[j], qddd[j] = min(qd[j], u[2]), min(qdd[j], u[3]), min(qddd[j], u[4])
    return q_lo, q_hi, qd, qdd, qddd, problems


def _fail(reason: str, t0_s: float, value: float = math.nan) -> PreflightReport:
    ev = SafetyEvent(
        Check.TRAJECTORY_FORMAT, HARD, value, math.nan, "", t0_s, reason, source="preflight"
    )
    return PreflightReport(False, (ev,), {}, reason, 0)


def preflight(
    traj: TrajectoryLike,
    kin: SaroaKinematics,
    scene: SceneLike,
    limits: SafetyLimits,
    measured_q_rad: ArrayLike,
    t0_s: float,
) -> PreflightReport:
    """Check a whole timed trajectory before it is streamed; vectorised over its samples.

    ``traj``: see :class:`TrajectoryLike`; its samples are ``control_period_s`` apart.
    ``measured_q_rad``: (5,) rad, where the arm is now. ``t0_s``: the clock time the
    trajectory would start; events carry ``t0_s + traj.t_s[k]``.

    At every sample: NaN/inf in any array (HARD); positions within the robot's limits and the
    trajectory's ``limits_used`` (HARD); planned ``qd`` and ``qdd``, and those the positions
    imply (finite differences over the control period), within the limits with relative
    tolerance ``rate_tolerance`` (HARD); the jerk, planned (acceleration steps over the
    period) and implied by the positions (third differences over the period cubed), within
    the jerk limit (HARD); pivot error from the full five-joint forward
    kinematics (HARD / WARNING); Euclidean clearance of tip and shaft to every organ and of
    the tip to the cavity wall (HARD / WARNING); tip speed between consecutive tips (SOFT);
    the start within ``start_state_tolerance_rad`` of ``measured_q_rad`` and at rest, the
    end at rest (HARD). One event per check, kind and joint or surface: the worst sample,
    with the count and span of the violating samples.
    """
    try:
        t = np.asarray(traj.t_s, dtype=np.float64)
        q = np.asarray(traj.q_rad, dtype=np.float64)
        qd = np.asarray(traj.qd_rad_s, dtype=np.float64)
        qdd = np.asarray(traj.qdd_rad_s2, dtype=np.float64)
        period = float(traj.control_period_s)
        meas = np.asarray(measured_q_rad, dtype=np.float64)
        t0_s = float(t0_s)
    except (AttributeError, TypeError, ValueError) as exc:
        return _fail(f"not a trajectory: {type(exc).__name__}: {exc}", math.nan)
    if not math.isfinite(t0_s):
        return _fail(f"t0_s = {t0_s} is not finite", math.nan, t0_s)
    k = t.shape[0] if t.ndim == 1 else 0
    if k == 0:
        return _fail(f"trajectory has no samples (t_s shape {t.shape})", t0_s)
    for name, arr in (("q_rad", q), ("qd_rad_s", qd), ("qdd_rad_s2", qdd)):
        if arr.shape != (k, N_JOINTS):
            return _fail(f"{name} shape {arr.shape} must be ({k}, {N_JOINTS})", t0_s)
    if meas.shape != (N_JOINTS,):
        return _fail(f"measured_q_rad shape {meas.shape} must be ({N_JOINTS},)", t0_s)
    if not (math.isfinite(period) and period > 0):
        return _fail(f"control_period_s = {period} must be finite and > 0", t0_s, period)
    m = safety_model(kin, scene)
    out = _Sink("preflight", t0_s)
    t_abs = t0_s + t
    worst: dict[Check, WorstCase] = {}

    # --- non-finite -----------------------------------------------------------------------------
    for name, arr in (("t_s", t[:, None]), ("q_rad", q), ("qd_rad_s", qd), ("qdd_rad_s2", qdd)):
        bad = ~np.isfinite(arr)
        if bad.any():
            i, j = (int(v) for v in np.argwhere(bad)[0])
            jt = j if arr.shape[1] == N_JOINTS else None
            label = f"{name}[{i}, {JOINT_NAMES[j]}]" if jt is not None else f"{name}[{i}]"
            ti = float(t_abs[i]) if math.isfinite(t_abs[i]) else t0_s
            why = f"{label} = {arr[i, j]} is not finite {_at(ti)} ({int(bad.sum())} such values)"
            out.add(Check.NON_FINITE, HARD, float(arr[i, j]), 0.0, "", why, joint=jt, t_s=ti)
    _non_finite_joints(out, meas.tolist(), "measured", "rad")
    row_ok = np.all(np.isfinite(q), axis=1) & np.isfinite(t)

    # --- sample times and limits_used -------------------------------------------------------------
    if k > 1:
        dts = np.diff(t)
        bad_dt = np.isfinite(dts) & ~(np.abs(dts - period) <= 1e-6 * period + 1e-9)
        if bad_dt.any():
            i = int(np.flatnonzero(bad_dt)[0])
            why = (
                f"sample spacing {dts[i]:.6f} s before sample {i + 1} is not the control "
                f"period {period:.6f} s ({int(bad_dt.sum())} such steps)"
            )
            ti = float(t_abs[i + 1])
            out.add(Check.TRAJECTORY_FORMAT, HARD, float(dts[i]), period, "s", why, t_s=ti)
    q_lo, q_hi, qd_max, qdd_max, qddd_max, problems = _used_limits(traj, m, limits.rate_tolerance)
    for p in problems:
        out.add(Check.TRAJECTORY_FORMAT, HARD, math.nan, math.nan, "", p)

    # --- positions --------------------------------------------------------------------------------
    tol = limits.joint_limit_tolerance_rad
    with np.errstate(invalid="ignore"):
        margin = np.minimum(q - q_lo, q_hi - q)  # (K, 5), negative outside
    margin = np.where(np.isfinite(margin), margin, np.inf)
    i, j = (int(v) for v in np.unravel_index(int(np.argmin(margin)), margin.shape))
    near = q_hi[j] if q_hi[j] - q[i, j] <= q[i, j] - q_lo[j] else q_lo[j]
    worst[Check.JOINT_POSITION] = WorstCase(
        Check.JOINT_POSITION, float(q[i, j]), float(near), "rad", float(t_abs[i]), joint=j
    )
    viol = margin < -tol
    for jj in np.flatnonzero(viol.any(axis=0)):
        j = int(jj)
        i = int(np.argmin(margin[:, j]))
        v, ti = float(q[i, j]), float(t_abs[i])
        why = _pos_reason(j, v, float(q_lo[j]), float(q_hi[j]), ti, "") + _span(viol[:, j], t_abs)
        lim = float(q_hi[j] if v > q_hi[j] else q_lo[j])
        out.add(Check.JOINT_POSITION, HARD, v, lim, "rad", why, joint=j, t_s=ti)

    # --- rates: planned, and implied by the positions ---------------------------------------------
    rtol = 1.0 + limits.rate_tolerance
    rates: list[tuple[Check, str, FloatArray, FloatArray, str, int]] = [
        (Check.JOINT_VELOCITY, "planned velocity", qd, qd_max, "rad/s", 0),
        (Check.JOINT_ACCELERATION, "planned acceleration", qdd, qdd_max, "rad/s^2", 0),
    ]
    if k > 1:
        implied_v = np.diff(q, axis=0) / period  # between samples i and i + 1
        rates.append((Check.JOINT_VELOCITY, "velocity implied by the positions", implied_v,
                      qd_max, "rad/s", 1))  # fmt: skip
    if k > 2:
        implied_a = np.diff(q, 2, axis=0) / period**2  # centred on sample i + 1
        rates.append((Check.JOINT_ACCELERATION, "acceleration implied by the positions",
                      implied_a, qdd_max, "rad/s^2", 1))  # fmt: skip
    if k > 1:
        planned_j = np.diff(qdd, axis=0) / period  # the acceleration's step into sample i + 1
        rates.append((Check.JOINT_JERK, "planned jerk (acceleration step over the period)",
                      planned_j, qddd_max, "rad/s^3", 1))  # fmt: skip
    if k > 3:
        implied_j = np.diff(q, 3, axis=0) / period**3  # samples i .. i + 3, reported at i + 2
        rates.append((Check.JOINT_JERK, "jerk implied by the positions", implied_j,
                      qddd_max, "rad/s^3", 2))  # fmt: skip
    for check, what, arr, lim_arr, units, offset in rates:
        ratio = np.abs(arr) / lim_arr
        ratio = np.where(np.isfinite(ratio), ratio, 0.0)
        i, j = (int(v) for v in np.unravel_index(int(np.argmax(ratio)), ratio.shape))
        prev = worst.get(check)
        if prev is None or ratio[i, j] > prev.value / prev.limit:
            ti = float(t_abs[i + offset])
            worst[check] = WorstCase(check, float(abs(arr[i, j])), float(lim_arr[j]), units, ti, j)
        over = ratio > rtol
        for jj in np.flatnonzero(over.any(axis=0)):
            j = int(jj)
            i = int(np.argmax(ratio[:, j]))
            ti = float(t_abs[i + offset])
            span = _span(np.concatenate([np.zeros(offset, bool), over[:, j]]), t_abs)
            why = (
                f"{JOINT_NAMES[j]} {what} {arr[i, j]:.4f} {units} exceeds {lim_arr[j]:.4f} {units} "
                f"{_at(ti)}{span}"
            )
            out.add(check, HARD, float(arr[i, j]), float(lim_arr[j]), units, why, joint=j, t_s=ti)

    # --- geometry: the full five-joint forward kinematics -----------------------------------------
    good = np.flatnonzero(row_ok)
    if good.size:
        _preflight_geometry(out, worst, kin, scene, limits, q[good], t_abs[good], period, rtol)

    # --- start and end state ----------------------------------------------------------------------
    dev = q[0] - meas
    adev = np.where(np.isfinite(dev), np.abs(dev), np.inf)
    jw = int(np.argmax(adev))
    stol = limits.start_state_tolerance_rad
    ti = float(t_abs[0]) if math.isfinite(t_abs[0]) else t0_s
    worst[Check.START_STATE] = WorstCase(Check.START_STATE, float(adev[jw]), stol, "rad", ti, jw)
    for jj in np.flatnonzero(adev > stol):
        j = int(jj)
        why = (
            f"start {JOINT_NAMES[j]} = {q[0, j]:.4f} rad is {dev[j]:+.4f} rad from the measured "
            f"{meas[j]:.4f} rad (tolerance {stol} rad)"
        )
        out.add(Check.START_STATE, HARD, float(dev[j]), stol, "rad", why, joint=j, t_s=ti)
    rest = limits.rest_velocity_rad_s
    for check, row, which in ((Check.START_STATE, 0, "start"), (Check.END_STATE, k - 1, "end")):
        tr = float(t_abs[row]) if math.isfinite(t_abs[row]) else t0_s
        for jj in np.flatnonzero(~(np.abs(qd[row]) <= rest)):
            j = int(jj)
            why = (
                f"trajectory does not {which} at rest: {JOINT_NAMES[j]} velocity "
                f"{qd[row, j]:.4f} rad/s > {rest} rad/s {_at(tr)}"
            )
            out.add(check, HARD, float(qd[row, j]), rest, "rad/s", why, joint=j, t_s=tr)

    events = tuple(out.events)
    blocking = [e for e in events if e.severity >= SOFT]
    if not blocking:
        clr = worst.get(Check.ORGAN_CLEARANCE)
        extra = f"; min clearance {clr.value:.2f} mm to {clr.surface}" if clr else ""
        warn = f"; {len(events)} warning(s)" if events else ""
        return PreflightReport(True, events, worst, f"ok: {k} samples{extra}{warn}", k)
    first = _by_importance(blocking)[0]
    more = f" (+{len(blocking) - 1} more)" if len(blocking) > 1 else ""
    return PreflightReport(False, events, worst, first.reason + more, k)


def _preflight_geometry(
    out: _Sink,
    worst: dict[Check, WorstCase],
    kin: SaroaKinematics,
    scene: SceneLike,
    limits: SafetyLimits,
    q: FloatArray,
    t_abs: FloatArray,
    period: float,
    rtol: float,
) -> None:
    """Pivot error, clearance and tip speed of finite samples ``q`` (N, 5) at ``t_abs``."""
    tips, wrist, d = kin.forward5(q)
    v = kin.port_mm - wrist
    along = np.einsum("ni,ni->n", v, d)
    pe = np.linalg.norm(v - along[:, None] * d, axis=1)  # = kin.pivot_error_mm(q)
    i = int(np.argmax(pe))
    hard_pe, warn_pe = limits.pivot_error_hard_mm, limits.pivot_error_warning_mm
    worst[Check.PIVOT_ERROR] = WorstCase(
        Check.PIVOT_ERROR, float(pe[i]), hard_pe, "mm", float(t_abs[i])
    )
    for sev, over, lim in (
        (HARD, pe > hard_pe, hard_pe),
        (WARNING, (pe > warn_pe) & (pe <= hard_pe), warn_pe),
    ):
        if over.any():
            i = int(np.argmax(np.where(over, pe, -np.inf)))
            why = _pivot_reason(float(pe[i]), lim, float(t_abs[i]), "") + _span(over, t_abs)
            out.add(Check.PIVOT_ERROR, sev, float(pe[i]), lim, "mm", why, t_s=float(t_abs[i]))

    hard_c, warn_c = limits.organ_clearance_hard_mm, limits.organ_clearance_warning_mm
    fi = np.flatnonzero(np.all(np.isfinite(tips), axis=1) & np.isfinite(pe))
    ta = t_abs[fi]
    best: WorstCase | None = None
    for prof in (
        clearance_profile(scene, tips[fi], pe[fi], warn_c, hard_mm=hard_c) if fi.size else []
    ):
        if best is None or prof.worst_mm < best.value:
            tw = float(ta[prof.worst_index])
            best = WorstCase(
                Check.ORGAN_CLEARANCE, prof.worst_mm, hard_c, "mm", tw, None, prof.name
            )
        vals = np.nan_to_num(prof.values_mm, nan=-np.inf)
        hard_m = prof.below & (vals < hard_c)
        for sev, mask, lim in ((HARD, hard_m, hard_c), (WARNING, prof.below & ~hard_m, warn_c)):
            if mask.any():
                i = int(np.argmin(np.where(mask, vals, np.inf)))
                ti = float(ta[i])
                why = _clearance_reason(prof.name, float(vals[i]), lim, ti, "") + _span(mask, ta)
                out.add(Check.ORGAN_CLEARANCE, sev, float(vals[i]), lim, "mm", why,
                        surface=prof.name, t_s=ti)  # fmt: skip
    if best is not None:
        worst[Check.ORGAN_CLEARANCE] = best

    if q.shape[0] > 1:
        # consecutive finite samples are one period apart only where t_abs steps by one period
        steps = np.diff(t_abs)
        consecutive = np.abs(steps - period) <= 1e-6 * period + 1e-9
        speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / period
        speed = np.where(consecutive & np.isfinite(speed), speed, 0.0)
        i = int(np.argmax(speed))
        vmax = limits.tip_speed_max_mm_s
        ti = float(t_abs[i + 1])
        worst[Check.TIP_SPEED] = WorstCase(Check.TIP_SPEED, float(speed[i]), vmax, "mm/s", ti)
        over = speed > vmax * rtol
        if over.any():
            span = _span(np.concatenate([[False], over]), t_abs)
            why = f"tip speed {speed[i]:.2f} mm/s > {vmax:.2f} mm/s {_at(ti)}{span}"
            out.add(Check.TIP_SPEED, SOFT, float(speed[i]), vmax, "mm/s", why, t_s=ti)
