"""The servo segment (CRTK ``servo_cr``) inside the control process.

A servo follows a stream of joint targets at once: every cycle its setpoint moves toward the
latest target, q1..q3 along the straight joint-space line to it, q4 and q5 the pivot
constraint's f, g of q1..q3 (:meth:`planning.kinematics.SaroaKinematics.wrist_angles_rad`),
so every setpoint lies on the constraint; the streaming loop vets each one with the same
per-cycle monitor as a trajectory's. With no new target for the deadman's time the servo
decelerates to rest and ends (``succeeded``).

The limits (:class:`ServoCaps`): per joint velocity and acceleration, the wrist's through
the constraint's Jacobian, and the tip speed, each :data:`SERVO_LIMIT_FRACTION` of the
limit the monitor checks. The speed along the line is the largest that every velocity cap
allows and from which the joints can still brake onto the target; the change of velocity
per cycle is scaled (direction kept) into every acceleration cap. The set of velocities
within the caps is convex, and each new velocity lies between the previous one and a
permitted one: the caps hold on every step, whatever the targets do.

Pure functions (:func:`servo_step`, :func:`stop_rows`, :func:`check_target`) plus the loop's
side (:class:`ServoExecution`, a :class:`service.streamer.Execution` whose setpoints are made
as it goes).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.base import ArmDriver, MeasuredState
from planning.kinematics import SaroaKinematics
from planning.robot import JOINT_NAMES, RobotDescription
from service.control.interface import (
    SERVO_LIMIT_FRACTION,
    SERVO_TARGET_MAX_MM,
    SERVO_TARGET_MAX_RAD,
    SERVO_WRIST_TOLERANCE_RAD,
    ResultCode,
    ServoSpec,
)
from service.streamer import KIND_RAMP, KIND_TRAJECTORY, CycleGuard, Execution, Phase

FloatArray = NDArray[np.float64]

JACOBIAN_STEP_RAD = 1e-6
"""Central differences of the constraint's map for the servo's Jacobians."""
STOP_ROWS_MAX = 100_000
"""A stop ramp longer than this is a bug (a bad cap): it raises, and the loop quick-stops."""

V3 = tuple[float, float, float]
M23 = tuple[V3, V3]
M33 = tuple[V3, V3, V3]


@dataclass(frozen=True)
class ServoCaps:
    """What the servo keeps under (each a fraction of a limit): ``qd3_rad_s`` /
    ``qdd3_rad_s2`` for q1..q3; ``qd_wrist_rad_s`` / ``qdd_wrist_rad_s2`` for q4, q5;
    ``tip_mm_s`` the tip speed. Plain floats: the servo's arithmetic runs in the loop's
    cycle, where numpy on 3-vectors costs more than it saves."""

    qd3_rad_s: V3
    qdd3_rad_s2: V3
    qd_wrist_rad_s: tuple[float, float]
    qdd_wrist_rad_s2: tuple[float, float]
    tip_mm_s: float


def servo_caps(spec: ServoSpec, robot: RobotDescription, tip_speed_max_mm_s: float) -> ServoCaps:
    """The caps for a servo: the lower of ``spec``'s and the robot's joint limits, and the
    monitor's tip speed, times :data:`SERVO_LIMIT_FRACTION`."""
    f = SERVO_LIMIT_FRACTION
    qd = np.minimum(np.asarray(spec.qd_max_rad_s, dtype=np.float64), robot.qd_max_rad_s) * f
    qdd = np.minimum(np.asarray(spec.qdd_max_rad_s2, dtype=np.float64), robot.qdd_max_rad_s2) * f
    v = [float(x) for x in qd]
    a = [float(x) for x in qdd]
    return ServoCaps(
        (v[0], v[1], v[2]), (a[0], a[1], a[2]), (v[3], v[4]), (a[3], a[4]),
        float(tip_speed_max_mm_s) * f,
    )  # fmt: skip


class ConstraintMap:
    """The pivot constraint as the servo needs it, for one configuration of plain floats:
    ``(q1, q2, q3) -> (q4, q5, tip_mm)``. The same equations as
    :meth:`SaroaKinematics.wrist_angles_rad` and :meth:`SaroaKinematics.tip_mm` (the tests
    compare them), in scalar arithmetic: about 10 us a call where numpy on one row costs
    over 100 us on this machine."""

    def __init__(self, kin: SaroaKinematics) -> None:
        self.kin = kin
        self.l2 = float(kin.l2_mm)
        self.r2 = float(kin.r2_mm)
        self.dz = float(kin.dz_mm)
        self.forceps = float(kin.forceps_mm)
        self.yaw = float(kin.base_yaw_rad)
        p = [float(v) for v in np.asarray(kin.port_mm, dtype=np.float64).ravel()]
        sh = [float(v) for v in np.asarray(kin.shoulder_mm, dtype=np.float64).ravel()]
        self.port = (p[0], p[1], p[2])
        self.shoulder = (sh[0], sh[1], sh[2])

    def __call__(self, q1: float, q2: float, q3: float) -> tuple[float, float, V3]:
        a1 = self.yaw + q1
        a = a1 + q3
        l2c2 = self.l2 * math.cos(q2)
        ca, sa = math.cos(a), math.sin(a)
        s = self.shoulder
        jx = s[0] + l2c2 * math.cos(a1) + self.r2 * ca
        jy = s[1] + l2c2 * math.sin(a1) + self.r2 * sa
        jz = s[2] + self.l2 * math.sin(q2) - self.dz
        p = self.port
        vx0, vy0, vz = p[0] - jx, p[1] - jy, p[2] - jz
        vx = ca * vx0 + sa * vy0
        vy = -sa * vx0 + ca * vy0
        q4 = math.atan2(vy, -vz)
        q5 = math.atan2(math.hypot(vy, vz), vx)
        k = self.forceps / math.sqrt(vx0 * vx0 + vy0 * vy0 + vz * vz)
        return q4, q5, (jx + k * vx0, jy + k * vy0, jz + k * vz)

    def full(self, q3: V3) -> FloatArray:
        """(5,) q1..q3 and f, g."""
        q4, q5, _ = self(q3[0], q3[1], q3[2])
        return np.array([q3[0], q3[1], q3[2], q4, q5])

    def jacobians(self, q3: V3) -> tuple[M23, M33]:
        """The wrist's (2 x 3) and the tip's (3 x 3, mm/rad) Jacobians in q1..q3, rows first,
        by central differences."""
        h = JACOBIAN_STEP_RAD
        inv = 0.5 / h
        cols: list[tuple[float, float, float, float, float]] = []
        for j in range(3):
            qp = [q3[0], q3[1], q3[2]]
            qm = [q3[0], q3[1], q3[2]]
            qp[j] += h
            qm[j] -= h
            a4, a5, at = self(qp[0], qp[1], qp[2])
            b4, b5, bt = self(qm[0], qm[1], qm[2])
            cols.append(
                (
                    (a4 - b4) * inv,
                    (a5 - b5) * inv,
                    (at[0] - bt[0]) * inv,
                    (at[1] - bt[1]) * inv,
                    (at[2] - bt[2]) * inv,
                )
            )
        c0, c1, c2 = cols
        jw = ((c0[0], c1[0], c2[0]), (c0[1], c1[1], c2[1]))
        jt = ((c0[2], c1[2], c2[2]), (c0[3], c1[3], c2[3]), (c0[4], c1[4], c2[4]))
        return jw, jt


def full_config(kin: SaroaKinematics, q3_rad: FloatArray) -> FloatArray:
    """(K, 3) -> (K, 5): q1..q3 and the constraint's f, g (numpy, batched)."""
    q = np.atleast_2d(q3_rad)
    q4, q5 = kin.wrist_angles_rad(q)
    return np.column_stack([q, q4, q5])


def _dot(row: V3, x: V3) -> float:
    return row[0] * x[0] + row[1] * x[1] + row[2] * x[2]


def _ratio(caps: tuple[float, ...], xs: tuple[float, ...]) -> float:
    """min over i of caps_i / |xs_i| (inf where xs_i is 0)."""
    out = math.inf
    for c, x in zip(caps, xs, strict=True):
        ax = abs(x)
        if ax > 1e-300:
            out = min(out, c / ax)
    return out


def _brake_speed(d: float, a: float, dt: float) -> float:
    """The highest speed this cycle from which decelerating by ``a * dt`` per cycle stops
    within distance ``d`` (this cycle's step included)."""
    if not math.isfinite(a):
        return math.inf
    adt = a * dt
    return adt * (math.sqrt(1.0 + 8.0 * d / (adt * dt)) - 1.0) / 2.0


CURVATURE_SHARE = 0.25
"""At most this share of a wrist joint's acceleration cap may go to the constraint's
curvature (the wrist accelerates at a constant q1..q3 velocity: ``v' H v``); the servo's
speed is capped for it, and the rest of the cap is what its own changes of velocity use."""


def scale_into_accel(
    dv3: V3, jw: M23, caps: ServoCaps, dt: float, drift_w: tuple[float, float] = (0.0, 0.0)
) -> float:
    """The largest factor in [0, 1] by which a velocity change ``dv3`` stays within every
    acceleration cap in one cycle of ``dt``: q1..q3's, and the wrist's through ``jw`` on
    top of ``drift_w``, the wrist's acceleration were the velocity kept (rad/s^2)."""
    a3 = caps.qdd3_rad_s2
    aw = caps.qdd_wrist_rad_s2
    room = (max(aw[0] - abs(drift_w[0]), 0.0) * dt, max(aw[1] - abs(drift_w[1]), 0.0) * dt)
    lam = min(
        1.0,
        _ratio((a3[0] * dt, a3[1] * dt, a3[2] * dt), dv3),
        _ratio(room, (_dot(jw[0], dv3), _dot(jw[1], dv3))),
    )
    return max(lam, 0.0)


@dataclass(frozen=True)
class ServoState:
    """Where the servo's setpoint is: ``q3`` (rad) and its wrist ``w`` = (f, g) (rad), the
    last step's velocity ``v3`` and the wrist's ``w_vel`` (rad/s: the step divided by the
    period, as the monitor computes it)."""

    q3: V3
    v3: V3
    w: tuple[float, float]
    w_vel: tuple[float, float]

    @classmethod
    def at_rest(cls, cmap: ConstraintMap, q3: V3) -> ServoState:
        q4, q5, _ = cmap(q3[0], q3[1], q3[2])
        return cls(q3, (0.0, 0.0, 0.0), (q4, q5), (0.0, 0.0))

    @property
    def q5d(self) -> FloatArray:
        """(5,) the setpoint."""
        return np.array([self.q3[0], self.q3[1], self.q3[2], self.w[0], self.w[1]])


def wrist_drift(cmap: ConstraintMap, state: ServoState, dt: float) -> tuple[float, float]:
    """The wrist's acceleration (rad/s^2) were the q1..q3 velocity kept for one more step:
    the constraint's curvature ``v' H v``, exactly as the monitor's differences see it."""
    q3, v3 = state.q3, state.v3
    a4, a5, _ = cmap(q3[0] + v3[0] * dt, q3[1] + v3[1] * dt, q3[2] + v3[2] * dt)
    return (
        ((a4 - state.w[0]) / dt - state.w_vel[0]) / dt,
        ((a5 - state.w[1]) / dt - state.w_vel[1]) / dt,
    )


def servo_step(
    cmap: ConstraintMap, state: ServoState, target3: V3, caps: ServoCaps, dt: float
) -> ServoState:
    """One cycle of the servo: from ``state`` toward ``target3``; the next state.

    The speed along the line to the target is the largest that every velocity cap (q1..q3,
    the wrist through the Jacobian, the tip) and the constraint's curvature
    (:data:`CURVATURE_SHARE`) allow and from which the joints can still brake onto it; the
    change of velocity is scaled into the acceleration caps (direction kept)."""
    q3, v3 = state.q3, state.v3
    jw, jt = cmap.jacobians(q3)
    drift = wrist_drift(cmap, state, dt)
    vv = v3[0] * v3[0] + v3[1] * v3[1] + v3[2] * v3[2]
    v_curv = math.inf
    if vv > 1e-24:
        for i in (0, 1):
            kappa = abs(drift[i]) / vv  # rad/s^2 per (rad/s)^2
            if kappa > 1e-300:
                v_curv = min(v_curv, math.sqrt(CURVATURE_SHARE * caps.qdd_wrist_rad_s2[i] / kappa))
    e = (target3[0] - q3[0], target3[1] - q3[1], target3[2] - q3[2])
    d = math.sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if d <= 1e-12:
        v_des: V3 = (0.0, 0.0, 0.0)
    else:
        u = (e[0] / d, e[1] / d, e[2] / d)
        wu = (_dot(jw[0], u), _dot(jw[1], u))
        tu = (_dot(jt[0], u), _dot(jt[1], u), _dot(jt[2], u))
        t_norm = math.sqrt(tu[0] * tu[0] + tu[1] * tu[1] + tu[2] * tu[2])
        v_cap = min(
            _ratio(caps.qd3_rad_s, u),
            _ratio(caps.qd_wrist_rad_s, wu),
            caps.tip_mm_s / t_norm if t_norm > 1e-300 else math.inf,
            v_curv,
        )
        a_cap = min(
            _ratio(caps.qdd3_rad_s2, u),
            _ratio(
                (
                    (1.0 - CURVATURE_SHARE) * caps.qdd_wrist_rad_s2[0],
                    (1.0 - CURVATURE_SHARE) * caps.qdd_wrist_rad_s2[1],
                ),
                wu,
            ),
        )
        sp = min(v_cap, d / dt, _brake_speed(d, a_cap, dt))
        v_des = (u[0] * sp, u[1] * sp, u[2] * sp)
    dv = (v_des[0] - v3[0], v_des[1] - v3[1], v_des[2] - v3[2])
    lam = scale_into_accel(dv, jw, caps, dt, drift)
    v = (v3[0] + lam * dv[0], v3[1] + lam * dv[1], v3[2] + lam * dv[2])
    q = (q3[0] + v[0] * dt, q3[1] + v[1] * dt, q3[2] + v[2] * dt)
    q4, q5, _ = cmap(q[0], q[1], q[2])
    return ServoState(q, v, (q4, q5), ((q4 - state.w[0]) / dt, (q5 - state.w[1]) / dt))


def stop_rows(cmap: ConstraintMap, state: ServoState, caps: ServoCaps, dt: float) -> FloatArray:
    """The controlled stop from ``state``: the q1..q3 velocity falls along its own
    direction, by the same amount every cycle (the most every acceleration cap allows, the
    wrist's through its Jacobian where the stop begins, less the curvature's share there:
    both only shrink as the arm slows, and the stop is a few milliradians long), to zero.
    (K, 5) setpoints after the current one, on the constraint (K >= 1: at rest, the one
    row holds the current setpoint)."""
    q0 = np.array(state.q3, dtype=np.float64)
    v0 = np.array(state.v3, dtype=np.float64)
    if float(np.max(np.abs(v0))) == 0.0:
        return state.q5d[None, :]
    jw, _ = cmap.jacobians(state.q3)
    v3 = state.v3
    c = scale_into_accel((-v3[0], -v3[1], -v3[2]), jw, caps, dt, wrist_drift(cmap, state, dt))
    if c <= 0.0:
        raise RuntimeError("servo stop: no acceleration left to stop with")
    n = math.ceil(1.0 / c - 1e-9)
    if n > STOP_ROWS_MAX:
        raise RuntimeError(f"servo stop of {n} cycles > {STOP_ROWS_MAX}")
    frac = np.maximum(1.0 - c * np.arange(1, n + 1, dtype=np.float64), 0.0)
    q = q0[None, :] + dt * np.cumsum(frac[:, None] * v0[None, :], axis=0)
    return full_config(cmap.kin, q)


@dataclass(frozen=True)
class TargetCheck:
    """A target's verdict: ``q3_rad`` (3,) when taken, else ``code`` and ``reason``."""

    q3_rad: V3 | None
    code: ResultCode = ResultCode.OK
    reason: str = ""


def check_target(
    cmap: ConstraintMap,
    robot: RobotDescription,
    q_from3: V3,
    q_target_rad: FloatArray,
    *,
    what: str = "servo target",
) -> TargetCheck:
    """Whether a servo may head for ``q_target_rad`` (5,) from setpoint ``q_from3``:
    finite, q1..q3 within the joint limits, q4, q5 within :data:`SERVO_WRIST_TOLERANCE_RAD`
    of the constraint's f, g (and those within their limits), and within
    :data:`SERVO_TARGET_MAX_RAD` per joint and :data:`SERVO_TARGET_MAX_MM` of tip travel."""
    q = np.asarray(q_target_rad, dtype=np.float64)
    if q.shape != (5,):
        return TargetCheck(None, ResultCode.BAD_INPUT, f"{what} shape {q.shape} must be (5,)")
    if not np.all(np.isfinite(q)):
        j = int(np.flatnonzero(~np.isfinite(q))[0])
        return TargetCheck(None, ResultCode.BAD_INPUT, f"{what} {JOINT_NAMES[j]} = {q[j]}")
    t = [float(v) for v in q]
    f4, f5, tip = cmap(t[0], t[1], t[2])
    full = (t[0], t[1], t[2], f4, f5)
    lo, hi = robot.q_min_rad, robot.q_max_rad
    for j in range(5):
        v = full[j]
        if v < lo[j] or v > hi[j]:
            src = "" if j < 3 else " (f, g of its q1..q3)"
            return TargetCheck(
                None,
                ResultCode.BAD_INPUT,
                f"{what} {JOINT_NAMES[j]}{src} {v:.4f} rad outside the joint limits "
                f"[{lo[j]:.4f}, {hi[j]:.4f}] rad",
            )
    for j in (3, 4):
        off = abs(full[j] - t[j])
        if off > SERVO_WRIST_TOLERANCE_RAD:
            return TargetCheck(
                None,
                ResultCode.BAD_INPUT,
                f"{what} {JOINT_NAMES[j]} {t[j]:.4f} rad is {off:.4f} rad off the pivot "
                f"constraint's {full[j]:.4f} rad > {SERVO_WRIST_TOLERANCE_RAD} rad",
            )
    _, _, tip0 = cmap(q_from3[0], q_from3[1], q_from3[2])
    dist = math.dist(tip, tip0)
    if dist > SERVO_TARGET_MAX_MM:
        return TargetCheck(
            None,
            ResultCode.START_MISMATCH,
            f"{what} tip is {dist:.2f} mm from the setpoint's > {SERVO_TARGET_MAX_MM} mm",
        )
    for j in range(3):
        step = abs(t[j] - q_from3[j])
        if step > SERVO_TARGET_MAX_RAD:
            return TargetCheck(
                None,
                ResultCode.START_MISMATCH,
                f"{what} {JOINT_NAMES[j]} is {step:.4f} rad from the setpoint > "
                f"{SERVO_TARGET_MAX_RAD} rad",
            )
    return TargetCheck((t[0], t[1], t[2]))


class ServoExecution(Execution):
    """A servo streamed through the loop (see the module docstring): the setpoints of
    :func:`servo_step` toward the latest target (:meth:`set_target`, from any thread), the
    stop ramp of :func:`stop_rows`, the deadman. ``q_start3`` (3,): the measured q1..q3 it
    starts from, at rest; ``target3`` the first target, received at ``t_start_s`` (the
    driver's clock). Ends ``succeeded`` by the deadman (or after ``max_s``), else as an
    execution ends (cancel, quick stop, the monitor)."""

    def __init__(
        self,
        driver: ArmDriver,
        guard: CycleGuard,
        cmap: ConstraintMap,
        *,
        segment_id: str,
        q_start3: V3,
        target3: V3,
        caps: ServoCaps,
        control_period_s: float,
        deadman_s: float,
        t_start_s: float,
        max_s: float,
        settle_tolerance_rad: float = 0.005,
        settle_timeout_s: float = 1.0,
        on_cycle: Callable[[int, float, FloatArray | None, MeasuredState], None] | None = None,
    ) -> None:
        self.cmap = cmap
        self.caps = caps
        self.segment_id = segment_id
        self.deadman_s = float(deadman_s)
        self.max_s = float(max_s)
        q0 = (float(q_start3[0]), float(q_start3[1]), float(q_start3[2]))
        super().__init__(
            driver,
            guard,
            cmap.full(q0)[None, :],
            control_period_s,
            self._stop_ramp,
            settle_tolerance_rad=settle_tolerance_rad,
            settle_timeout_s=settle_timeout_s,
            on_cycle=on_cycle,
            extra_log_rows=math.ceil(max_s / control_period_s),
        )
        self._state = ServoState.at_rest(cmap, q0)
        self._target: tuple[V3, float] = (
            (float(target3[0]), float(target3[1]), float(target3[2])),
            float(t_start_s),
        )
        self._t_start_s = float(t_start_s)
        self._target_lock = threading.Lock()
        self.targets = 1
        """Targets taken (the first included)."""
        self.stop_q_rad: FloatArray | None = None
        """Where the servo's stop ramp comes to rest (5,), once one was made."""

    # ------------------------------------------------------------------ targets
    @property
    def setpoint3(self) -> V3:
        """q1..q3 of the latest setpoint made."""
        return self._state.q3

    def set_target(self, target3: V3, t_s: float) -> bool:
        """The next target, received at ``t_s`` (the driver's clock); False (nothing
        changed) once the servo no longer runs."""
        with self._target_lock:
            if self.phase is not Phase.RUNNING:
                return False
            self._target = ((target3[0], target3[1], target3[2]), float(t_s))
            self.targets += 1
            return True

    @property
    def progress(self) -> float:
        """A servo has no end to progress toward: 0."""
        return 0.0

    # ------------------------------------------------------------------ the cycle
    def _running_setpoint(self, i: int, now_s: float) -> tuple[FloatArray | None, int]:
        target, t_target = self._target
        quiet = now_s - t_target
        if quiet > self.deadman_s:
            self._begin_own_stop(
                f"servo {self.segment_id} ended by its deadman: no servo_target for "
                f"{quiet:.3f} s > deadman {self.deadman_s:.3f} s; stopped within the limits"
            )
            return None, KIND_RAMP
        if now_s - self._t_start_s > self.max_s:
            self._begin_own_stop(
                f"servo {self.segment_id} ended after {self.max_s:g} s (the servo session "
                "limit): send a new servo to go on"
            )
            return None, KIND_RAMP
        self._state = servo_step(self.cmap, self._state, target, self.caps, self.period_s)
        self.k += 1
        return self._state.q5d, KIND_TRAJECTORY

    def _stop_ramp(self, k: int) -> FloatArray:
        del k
        rows = stop_rows(self.cmap, self._state, self.caps, self.period_s)
        self.stop_q_rad = rows[-1].copy()
        return rows


__all__ = [
    "ConstraintMap",
    "ServoCaps",
    "ServoExecution",
    "ServoState",
    "TargetCheck",
    "check_target",
    "full_config",
    "servo_caps",
    "servo_step",
    "stop_rows",
    "wrist_drift",
]
