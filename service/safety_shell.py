"""The thin stateful shell that wires the pure safety monitor into the streaming loop.

It implements :class:`service.streamer.CycleGuard`: every cycle it runs
:func:`safety.checks.check_measured` on the feedback and steps the monitor, then runs
:func:`safety.checks.check_setpoint` on the setpoint about to go out, steps the monitor
again and asks :meth:`SafetyMonitor.gate_setpoint`. Only a gated setpoint is sent. It also
builds the controlled-stop ramp (:func:`safety.stop_ramp.controlled_stop`) and keeps the
events for the service to publish. Time comes from the loop; the shell reads no clock.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import DriveStatus, MeasuredState
from planning.kinematics import SaroaKinematics
from planning.scene import Scene
from safety import checks
from safety.config import SafetyLimits, production_limits
from safety.events import SafetyEvent, Severity
from safety.monitor import Action, MonitorInputs, ResetResult, SafetyMonitor, Verdict
from safety.stop_ramp import StopRamp, controlled_stop
from service.streamer import (
    KIND_RAMP,
    KIND_TRAJECTORY,
    ExecutionResult,
    GuardAction,
    GuardDecision,
)

if TYPE_CHECKING:  # the control process loads neither the timing (scipy) nor the planner
    from drivers.canopen_driver import CanopenConfig
    from planning.timing import Trajectory
    from service.planning_job import PlanningContext

FloatArray = NDArray[np.float64]

_ACTION = {
    Action.CONTINUE: GuardAction.CONTINUE,
    Action.CONTROLLED_STOP: GuardAction.CONTROLLED_STOP,
    Action.QUICK_STOP: GuardAction.QUICK_STOP,
    Action.HOLD: GuardAction.QUICK_STOP,  # latched while streaming: stop, do not drift on
}


def timing_limits(control_period_s: float, tip_speed_max_mm_s: float) -> SafetyLimits:
    """:func:`safety.config.production_limits` (their one home), under its former name."""
    return production_limits(control_period_s, tip_speed_max_mm_s)


def _stop_ramp(traj: Any, k: int, qdd_max_rad_s2: FloatArray | None = None) -> StopRamp:
    """The controlled stop from trajectory index ``k`` under ``qdd_max_rad_s2`` (5,), by
    default the trajectory's own limits (``traj.limits_used``); ``traj`` is a ``Trajectory``
    or anything with ``t_s``, ``q_rad``, ``qd_rad_s``, ``control_period_s``. Raises
    RuntimeError with the reason if there is none."""
    if qdd_max_rad_s2 is None:
        qdd_max = np.asarray([lim.qdd_max_rad_s2 for lim in traj.limits_used], dtype=np.float64)
    else:
        qdd_max = np.asarray(qdd_max_rad_s2, dtype=np.float64)
    r = controlled_stop(traj, float(traj.t_s[min(k, len(traj.t_s) - 1)]), qdd_max)
    if not r.ok:
        raise RuntimeError(f"controlled stop ramp: {r.reason}")
    return r


TRIPS_KEPT = 256
"""Trips (and their findings) a shell keeps; an operation reads its own right after it ends."""


class SafetyShell:
    """Safety monitor + checks for one scene and arm set-up, fed by the loop."""

    def __init__(
        self,
        kin: SaroaKinematics,
        scene: Scene,
        limits: SafetyLimits,
        *,
        t_s: float,
        on_event: Callable[[SafetyEvent], None] | None = None,
        realignment: bool = False,
    ) -> None:
        self.kin = kin
        self.realignment = realignment
        """A realignment's monitor (its limits widen the pivot): only that move runs under it."""
        self.scene = scene
        self.limits = limits
        self.monitor = SafetyMonitor(limits, t_s=t_s)
        self.on_event = on_event
        self.events: collections.deque[SafetyEvent] = collections.deque(maxlen=512)
        self.trips: list[SafetyEvent] = []
        """The latest trips (at most ``TRIPS_KEPT``; older ones are dropped in halves)."""
        self.trips_dropped = 0
        """How many trips were dropped from the front of :attr:`trips`."""
        # per trip: every finding of the worst severity in the step that tripped (the cause
        # is their root; a HARD organ finding beside a late cycle is kept here, not lost)
        self.trip_findings: list[tuple[SafetyEvent, ...]] = []
        self.streaming = False
        self._prev_drive: DriveStatus | None = None
        self._last_measured_q: FloatArray | None = None
        self._prev_sp_qd: FloatArray | None = None
        self._lock = threading.RLock()
        self._motion = False
        self._injected: list[SafetyEvent] = []
        self.step_severity = 0
        """The worst severity (0 none, 1 WARNING, 2 SOFT, 3 HARD) of the latest step's
        findings: the loop's telemetry."""

    @classmethod
    def for_context(
        cls,
        ctx: PlanningContext,
        control_period_s: float,
        tip_speed_max_mm_s: float,
        *,
        t_s: float = 0.0,
        on_event: Callable[[SafetyEvent], None] | None = None,
    ) -> SafetyShell:
        """The shell for a planning context (its kinematics and scene)."""
        limits = timing_limits(control_period_s, tip_speed_max_mm_s)
        return cls(ctx.kin, ctx.scene, limits, t_s=t_s, on_event=on_event)

    # ------------------------------------------------------------------ before motion
    def preflight(
        self, traj: Trajectory, measured_q_rad: FloatArray, t0_s: float
    ) -> checks.PreflightReport:
        """Verify the whole timed trajectory against the measured start state."""
        return checks.preflight(traj, self.kin, self.scene, self.limits, measured_q_rad, t0_s)

    @staticmethod
    def preflight_json(report: checks.PreflightReport) -> dict[str, Any]:
        """A preflight report as plain data."""
        return {
            "ok": report.ok,
            "reason": report.reason,
            "n_samples": report.n_samples,
            "events": [e.to_json() for e in report.events],
            "worst": {c.value: w.describe() for c, w in report.worst.items()},
        }

    def reset(self, measured: MeasuredState, drive: DriveStatus, t_s: float) -> ResetResult:
        """Clear a latched fault if the arm's current inputs are clean and it is at rest.

        ``t_s`` is only a floor: the monitor may have stepped later from another thread
        (the service's supervisor), so the check and the reset use the later time.
        """
        with self._lock:
            t = max(t_s, self.monitor.last_t_s)
            self.streaming = False
            self.on_feedback(measured, drive, None, t, 0.0)
            return self.monitor.reset(t)

    def begin_motion(self) -> None:
        """From now on the streaming loop owns the monitor: :meth:`watch_idle` steps nothing
        (the loop reads its cycle's time before it takes the lock, so an idle step in between
        would put the monitor's clock ahead of it: a CLOCK trip)."""
        with self._lock:
            self._motion = True
            # a new stream: its first step starts from the measured position (see
            # _on_setpoint), not from the last motion's final step velocity
            self._prev_sp_qd = None

    def end_motion(self) -> None:
        """The streaming loop is done with the monitor; :meth:`watch_idle` steps again."""
        with self._lock:
            self._motion = False

    def watch_idle(
        self, measured: MeasuredState, drive: DriveStatus, clock: Callable[[], float]
    ) -> GuardDecision | None:
        """One step while nothing moves (the service's supervisor: EMCY, heartbeat, drift
        while holding). ``clock()`` (s) is read under the shell's lock, so steps from several
        threads reach the monitor in time order. None, and no step, during a motion."""
        with self._lock:
            if self._motion:
                return None
            return self._on_feedback(measured, drive, None, clock(), 0.0)

    def inject(self, event: SafetyEvent) -> None:
        """A finding from outside the checks (an emergency stop, the service link lost),
        added to the next feedback step, which is taken by the thread that owns the monitor
        (the loop, or the idle watch), so the monitor's clock stays in order. Thread-safe.
        Until then :attr:`latch_pending` says it is coming."""
        with self._lock:
            self._injected.append(event)

    @property
    def latch_pending(self) -> bool:
        """The monitor is latched, or a SOFT/HARD finding waits for the next step."""
        with self._lock:
            return self.monitor.latched or any(e.severity >= Severity.SOFT for e in self._injected)

    def geometry_mm(self, q_rad: FloatArray) -> tuple[float, float]:
        """(pivot error, smallest clearance below the warning band or +inf), mm, of a
        measured configuration (5,); NaN, NaN if it is not finite."""
        q = [float(v) for v in q_rad]
        if not all(math.isfinite(v) for v in q):
            return math.nan, math.nan
        m = checks.safety_model(self.kin, self.scene)
        tip, wrist, d = m.arm.forward5(q)
        pivot = m.arm.pivot_error_mm(wrist, d)
        near = [v for _, v in m.clearance.below(tip, self.limits.organ_clearance_warning_mm, pivot)]
        return float(pivot), float(min(near)) if near else math.inf

    # ------------------------------------------------------------------ CycleGuard
    def on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        """check_measured, then one monitor step."""
        with self._lock:
            return self._on_feedback(measured, drive, commanded_q_rad, t_s, lateness_s)

    def _on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        ev = checks.check_measured(
            measured,
            commanded_q_rad,
            drive,
            self.kin,
            self.scene,
            self.limits,
            t_s,
            lateness_s,
            prev_drive=self._prev_drive,
        )
        if self._injected:
            ev = [*ev, *self._injected]
            self._injected = []
        self.step_severity = 0
        self._prev_drive = drive
        if measured.ok:
            self._last_measured_q = np.asarray(measured.q_rad, dtype=np.float64)
        rest = (not self.streaming) and checks.at_rest(measured, self.limits)
        verdict = self.monitor.step(MonitorInputs(measured_events=ev, at_rest=rest), t_s)
        return self._decide(verdict, send=True)

    def on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        """check_setpoint, one monitor step, then the gate."""
        with self._lock:
            return self._on_setpoint(q_rad, prev_q_rad, dt_s, t_s)

    def _on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        prev = prev_q_rad if prev_q_rad is not None else self._last_measured_q
        ev = checks.check_setpoint(
            q_rad,
            prev,
            dt_s,
            self.kin,
            self.scene,
            self.limits,
            t_s,
            prev_qd_rad_s=self._prev_sp_qd,
        )
        verdict = self.monitor.step(MonitorInputs(setpoint_events=ev, setpoint_q_rad=q_rad), t_s)
        send = self.monitor.gate_setpoint(q_rad)
        if prev_q_rad is None:
            # the first step starts from the measured position, which is quantised to
            # encoder counts: its velocity is noise (half a count per period) and must not
            # feed the next step's acceleration check (at 1 kHz it alone reads ~1.9 rad/s^2)
            self._prev_sp_qd = None
        elif send and dt_s > 0:
            self._prev_sp_qd = (np.asarray(q_rad) - np.asarray(prev_q_rad)) / dt_s
        return self._decide(verdict, send=send)

    def _decide(self, verdict: Verdict, *, send: bool) -> GuardDecision:
        for e in verdict.events:
            self.step_severity = max(self.step_severity, int(e.severity))
            if e.severity >= Severity.WARNING:
                self.events.append(e)
                if self.on_event is not None:
                    self.on_event(e)
        if verdict.entered and verdict.cause is not None and self.monitor.latched:
            self.trips.append(verdict.cause)
            worst = max((e.severity for e in verdict.events), default=None)
            self.trip_findings.append(tuple(e for e in verdict.events if e.severity is worst))
            if len(self.trips) > TRIPS_KEPT:  # a service runs for months: bound the history
                drop = len(self.trips) // 2
                del self.trips[:drop], self.trip_findings[:drop]
                self.trips_dropped += drop
        action = _ACTION[verdict.action]
        reason = verdict.cause.reason if verdict.cause is not None else verdict.reason
        return GuardDecision(action, send, reason, verdict.events)

    # ------------------------------------------------------------------ ramp and reports
    def stop_ramp_for(
        self, traj: Any, qdd_max_rad_s2: FloatArray | None = None
    ) -> Callable[[int], FloatArray]:
        """The controlled-stop ramp from trajectory index ``k`` (rows after the current one),
        within ``qdd_max_rad_s2`` (5,) (default: the trajectory's own limits)."""

        def ramp(k: int) -> FloatArray:
            return np.asarray(_stop_ramp(traj, k, qdd_max_rad_s2).q_rad[1:])

        return ramp

    def stop_point(
        self, traj: Any, k: int, qdd_max_rad_s2: FloatArray | None = None
    ) -> tuple[float, FloatArray]:
        """Where the controlled stop from trajectory index ``k`` comes to rest: the
        trajectory time ``tau`` (s) on the path, and the ramp's last setpoint (5,) rad (the
        same ramp as :meth:`stop_ramp_for`'s, recomputed: it is a pure function)."""
        r = _stop_ramp(traj, k, qdd_max_rad_s2)
        return float(r.tau_s[-1]), np.asarray(r.q_rad[-1], dtype=np.float64)

    @property
    def trip_count(self) -> int:
        """Trips since the shell was made (kept and dropped): an execution's ``since``."""
        return self.trips_dropped + len(self.trips)

    def first_trip(self, since: int = 0) -> SafetyEvent | None:
        """The first trip numbered ``since`` or later (``since``: :attr:`trip_count` when an
        execution started), not the startup latch; None if none (or dropped)."""
        k = self._first_trip_index(since)
        return self.trips[k] if k is not None else None

    def first_trip_findings(self, since: int = 0) -> tuple[SafetyEvent, ...]:
        """Every worst-severity finding of the step of :meth:`first_trip` (its cause among
        them); empty if there was no trip."""
        k = self._first_trip_index(since)
        return self.trip_findings[k] if k is not None else ()

    def _first_trip_index(self, since: int) -> int | None:
        for k in range(max(since - self.trips_dropped, 0), len(self.trips)):
            if self.trips[k].check.value != "startup":
                return k
        return None

    def first_trip_json(self, since: int = 0) -> dict[str, Any] | None:
        """:meth:`first_trip` as JSON."""
        e = self.first_trip(since)
        return e.to_json() if e is not None else None

    def allowed_after_trip_counts(
        self, config: CanopenConfig, result: ExecutionResult
    ) -> list[set[int]]:
        """Per joint, the RPDO targets that may legitimately appear after a trip: the held
        last trajectory setpoint and every stop-ramp setpoint (in encoder counts)."""
        lg = result.log
        n = lg.n
        trip = result.trip_cycle if result.trip_cycle is not None else n
        rows: list[int] = []
        before = np.flatnonzero(lg.kind[: min(trip + 1, n)] == KIND_TRAJECTORY)
        if before.size:
            rows.append(int(before[-1]))
        rows.extend(int(i) for i in np.flatnonzero(lg.kind[:n] == KIND_RAMP))
        out: list[set[int]] = [set() for _ in range(5)]
        for i in rows:
            for j in range(5):
                v = float(lg.setpoint_rad[i, j])
                if math.isfinite(v):
                    out[j].add(config.scales[j].rad_to_counts(v, quantity="setpoint"))
        return out
