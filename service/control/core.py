"""The control process's state and commands: the driver, the monitor, the permanent cycle
hook, the running segment and the events. No sockets, no processes: the server
(:mod:`service.control.server`) puts it behind the link, and tests drive it directly.

Threads (all in the control process):

* the **SYNC thread** (the driver's) runs :meth:`ControlCore._on_cycle` every period: the
  running segment's :meth:`service.streamer.Execution.cycle`, else the idle watch (the
  monitor steps every ``IDLE_WATCH_PERIOD_S`` while holding: EMCY, heartbeat, drift; a HARD
  trip quick-stops the drives), and one telemetry slot. It is the only thread that steps
  the monitor, except ``reset`` and ``configure_monitor``, which step it under the shell's
  lock at a time no earlier than its last step;
* the **command thread** calls the commands (one at a time);
* the **quick-stop thread** calls :meth:`ControlCore.quick_stop` (any thread may);
* the **finisher thread** turns an ended segment into its ``SEGMENT_ENDED`` event (the
  summary's percentiles are work the SYNC thread should not do) and puts the normal monitor
  back after a realignment.

Shared state is guarded by ``_lock``, held only for short sections (never across a wait).
"""

from __future__ import annotations

import collections
import contextlib
import gc
import math
import queue
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import ArmDriver, Lifecycle, MeasuredState
from drivers.errors import DriverError, EnableTimeoutError
from planning.kinematics import SaroaKinematics
from planning.mesh import load_scene
from planning.robot import JOINT_NAMES, RobotDescription
from planning.scene import Scene, SceneError
from safety.config import DRIVER_FEEDBACK_TIMEOUT_S, SafetyLimits, production_limits
from safety.events import Check, SafetyEvent, Severity
from safety.monitor import MonitorState
from safety.realign import realignment_limits
from service.control.interface import (
    SEGMENT_ID_MAX_CHARS,
    SERVO_DEADMAN_MAX_S,
    SERVO_SESSION_MAX_S,
    ControlEvent,
    ControlResult,
    EventKind,
    MonitorSpec,
    RealtimeStatus,
    ResultCode,
    SegmentSpec,
    SegmentStatus,
    ServoSpec,
)
from service.control.realtime import demote_service_thread
from service.control.ring import TelemetryRing
from service.control.servo import (
    ConstraintMap,
    ServoExecution,
    TargetCheck,
    check_target,
    servo_caps,
)
from service.safety_shell import SafetyShell
from service.streamer import KIND_HOLD, Execution, Outcome, Phase

FloatArray = NDArray[np.float64]

IDLE_WATCH_PERIOD_S = 0.01
"""While no segment runs, the monitor steps this often (and at once on an injected finding)."""
IDLE_TELEMETRY_PERIOD_S = 0.02
"""While no segment runs, one telemetry slot this often (every cycle of a segment)."""
KIND_IDLE = 4
"""Telemetry ``kind`` of an idle cycle (the streamer's kinds are 0..3)."""
EVENTS_KEPT = 1024
"""Events kept until a service acknowledges them; beyond, the oldest are dropped (counted)."""
WARNING_REPEAT_S = 1.0
"""The same WARNING finding (check, joint, surface) is reported at most this often."""
RESET_REST_WAIT_S = 3.0
"""``reset`` waits at most this long for the arm to come to rest."""
AT_REST_HOLD_S = 0.1
"""At rest once every joint stayed under the rest velocity for this long: one four-sample
velocity estimate can read zero while a drive still settles after a quick stop."""
FEEDBACK_WAIT_S = 1.0
"""``enable``/``reset`` wait this long for every joint to report (MoveIt's current-state
wait)."""
SERVO_REFUSAL_REPORT_S = 1.0
"""A servo's dropped targets are reported (SERVO_TARGET_REFUSED) at most this often."""
_SEGMENT_ID = re.compile(rf"^[A-Za-z0-9_.:-]{{1,{SEGMENT_ID_MAX_CHARS}}}$")


@dataclass(frozen=True)
class TimedPath:
    """A segment's trajectory as the stop ramp needs it (``Trajectory``-like)."""

    t_s: FloatArray
    q_rad: FloatArray
    qd_rad_s: FloatArray
    control_period_s: float


@dataclass
class _Segment:
    spec: SegmentSpec | ServoSpec
    path: TimedPath | None
    """None for a servo (its setpoints are made as it goes)."""
    execution: Execution
    shell: SafetyShell
    tag: bytes
    trips_from: int
    logged: int = 0
    measured: MeasuredState | None = None
    refused_reported_s: float = -math.inf

    @property
    def servo(self) -> ServoExecution | None:
        ex = self.execution
        return ex if isinstance(ex, ServoExecution) else None


@dataclass
class _Scene:
    scene: Scene
    kin: SaroaKinematics


def validate_segment(spec: SegmentSpec, period_s: float) -> tuple[TimedPath | None, str]:
    """The spec as a :class:`TimedPath`, or None and the reason (quantity, value, limit)."""
    if not isinstance(spec.segment_id, str) or not _SEGMENT_ID.match(spec.segment_id):
        return None, (
            f"segment_id {spec.segment_id!r} must be 1-{SEGMENT_ID_MAX_CHARS} characters of "
            "[A-Za-z0-9_.:-]"
        )
    if not (math.isfinite(spec.control_period_s) and abs(spec.control_period_s - period_s) <= 1e-9):
        return None, (
            f"segment control_period_s {spec.control_period_s!r} s is not the control "
            f"process's period {period_s:.6f} s: time the trajectory at the control rate"
        )
    q = np.asarray(spec.q_rad, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 5 or q.shape[0] < 1:
        return None, f"segment q_rad shape {q.shape} must be (K, 5) with K >= 1"
    bad = np.argwhere(~np.isfinite(q))
    if bad.size:
        k, j = (int(v) for v in bad[0])
        return None, f"segment q_rad[{k}, {j}] = {q[k, j]} is not finite"
    if spec.qd_rad_s is None:
        qd = np.gradient(q, period_s, axis=0) if q.shape[0] > 1 else np.zeros_like(q)
    else:
        qd = np.asarray(spec.qd_rad_s, dtype=np.float64)
        if qd.shape != q.shape:
            return None, f"segment qd_rad_s shape {qd.shape} must be q_rad's {q.shape}"
        bad = np.argwhere(~np.isfinite(qd))
        if bad.size:
            k, j = (int(v) for v in bad[0])
            return None, f"segment qd_rad_s[{k}, {j}] = {qd[k, j]} is not finite"
    a = np.asarray(spec.qdd_max_rad_s2, dtype=np.float64)
    if a.shape != (5,) or not np.all(np.isfinite(a)) or not np.all(a > 0):
        return None, f"segment qdd_max_rad_s2 {a.tolist()} must be 5 finite values > 0 rad/s^2"
    for name, v in (
        ("settle_tolerance_rad", spec.settle_tolerance_rad),
        ("settle_timeout_s", spec.settle_timeout_s),
    ):
        if not (math.isfinite(v) and v > 0):
            return None, f"segment {name} {v!r} must be finite and > 0"
    t = np.arange(q.shape[0], dtype=np.float64) * period_s
    return TimedPath(t, q, qd, period_s), ""


def validate_servo(spec: ServoSpec) -> str:
    """Why a servo spec is malformed (quantity, value, limit); empty when it is not."""
    if not isinstance(spec.segment_id, str) or not _SEGMENT_ID.match(spec.segment_id):
        return (
            f"segment_id {spec.segment_id!r} must be 1-{SEGMENT_ID_MAX_CHARS} characters of "
            "[A-Za-z0-9_.:-]"
        )
    for name, arr in (
        ("q_target_rad", spec.q_target_rad),
        ("qd_max_rad_s", spec.qd_max_rad_s),
        ("qdd_max_rad_s2", spec.qdd_max_rad_s2),
    ):
        a = np.asarray(arr, dtype=np.float64)
        if a.shape != (5,) or not np.all(np.isfinite(a)):
            return f"servo {name} {a.tolist()} must be 5 finite values"
        if name != "q_target_rad" and not np.all(a > 0):
            return f"servo {name} {a.tolist()} must be > 0"
    d = spec.deadman_s
    if not (isinstance(d, int | float) and math.isfinite(d) and 0 < d <= SERVO_DEADMAN_MAX_S):
        return f"servo deadman_s {d!r} s outside (0, {SERVO_DEADMAN_MAX_S:g}] s"
    for name, v in (
        ("settle_tolerance_rad", spec.settle_tolerance_rad),
        ("settle_timeout_s", spec.settle_timeout_s),
    ):
        if not (math.isfinite(v) and v > 0):
            return f"servo {name} {v!r} must be finite and > 0"
    return ""


def _drive_error(exc: Exception, what: str) -> ControlResult:
    node = exc.node_id if isinstance(exc, EnableTimeoutError) else None
    return ControlResult.refused(
        ResultCode.DRIVE_ERROR,
        f"{what}: {exc}",
        "check the drive named, then send enable",
        node_id=node if isinstance(node, int) else None,
    )


class ControlCore:
    """See the module docstring. ``driver`` is started (cyclic traffic) by :meth:`start`;
    ``ring`` (the producer's end) may be None (no telemetry). ``clock``: the driver's.
    ``driver_feedback_timeout_s``: the driver's feedback watchdog, which the monitor's
    feedback limit stays inside (:func:`safety.config.production_limits`)."""

    def __init__(
        self,
        driver: ArmDriver,
        robot: RobotDescription,
        monitor: MonitorSpec,
        *,
        period_s: float,
        ring: TelemetryRing | None = None,
        realtime: RealtimeStatus | None = None,
        driver_feedback_timeout_s: float = DRIVER_FEEDBACK_TIMEOUT_S,
    ) -> None:
        self.driver = driver
        self.driver_feedback_timeout_s = driver_feedback_timeout_s
        self.robot = robot
        self.period_s = period_s
        self.ring = ring
        self.realtime = realtime or RealtimeStatus(
            "SCHED_OTHER", 0, False, "default", "none", "not requested", 0.005
        )
        self._scenes: dict[str, _Scene] = {}
        self._cmaps: dict[int, ConstraintMap] = {}
        self._lock = threading.RLock()
        self._segment: _Segment | None = None
        self._events: collections.deque[ControlEvent] = collections.deque()
        self.events_dropped = 0
        self._seq = 0
        self._events_lock = threading.Lock()
        self._warned: dict[tuple[str, int | None, str | None], float] = {}
        self._next_idle_watch_s = -math.inf
        self._next_idle_telemetry_s = -math.inf
        self._trips_seen = 0
        self._quick_stops = 0
        self._finished: queue.Queue[_Segment | None] = queue.Queue()
        self._finisher: threading.Thread | None = None
        self._closed = False
        self.cycle_errors = 0
        self.monitor_spec = monitor
        self._shell = self._make_shell(monitor, t_s=self.driver.clock.monotonic())

    # ------------------------------------------------------------------ start / stop
    def start(self) -> ControlResult:
        """Configure the drives and start cyclic traffic with the permanent cycle hook."""
        self.driver.set_cycle_hook(self._on_cycle)
        try:
            res = self.driver.start()
        except (DriverError, OSError) as exc:
            return _drive_error(exc, "cannot start the drives")
        self._finisher = threading.Thread(
            target=self._finish_loop, name="saroa-ctl-finisher", daemon=True
        )
        self._finisher.start()
        if not res.ok:
            return ControlResult.refused(ResultCode.DRIVE_ERROR, res.reason, "check the bus")
        return ControlResult.success(res.reason, "send enable, then reset")

    def close(self, reason: str = "control process closing") -> None:
        """A controlled stop of a running segment (waits for it, up to 15 s), then disable
        the drives and shut the driver down. Idempotent."""
        if self._closed:
            return
        self._closed = True
        seg = self._segment
        if seg is not None:
            seg.execution.cancel(reason)
            seg.execution.wait(15.0)
            if not seg.execution.done:
                self.quick_stop(f"{reason}: the stop did not end in time")
                seg.execution.wait(1.0)
        self._drain_finished(1.0)
        try:
            if self.driver.lifecycle is not Lifecycle.UNCONFIGURED:
                self.driver.disable(timeout_s=1.0)
        except DriverError:
            pass
        self.driver.set_cycle_hook(None)
        self._finished.put(None)
        self.driver.shutdown()

    def abandon(self) -> None:
        """End without disabling (no service took over for ``ORPHAN_EXIT_S``): the quick
        stop stays commanded, cyclic traffic and the host heartbeat stop, and the drives'
        own host-heartbeat consumers (0x1016) keep their quick-stop hold. Idempotent."""
        if self._closed:
            return
        self._closed = True
        self.driver.set_cycle_hook(None)
        self._finished.put(None)
        self.driver.shutdown(hold=True)

    @property
    def idle(self) -> bool:
        """No segment streams."""
        return self._segment is None

    def _drain_finished(self, timeout_s: float) -> None:
        t_end = time.monotonic() + timeout_s
        while self._segment is not None and time.monotonic() < t_end:
            time.sleep(0.005)
        while not self._finished.empty() and time.monotonic() < t_end:
            time.sleep(0.005)

    # ------------------------------------------------------------------ monitors
    def _scene(self, name: str) -> _Scene:
        sc = self._scenes.get(name)
        if sc is None:
            scene = load_scene(name)
            sc = _Scene(scene, SaroaKinematics(self.robot, scene.setup))
            self._scenes[name] = sc
        return sc

    def _limits(self, spec: MonitorSpec) -> SafetyLimits:
        limits = production_limits(
            self.period_s, spec.tip_speed_max_mm_s, self.driver_feedback_timeout_s
        )
        if spec.realignment_pivot_error_start_mm is not None:
            limits = realignment_limits(limits, spec.realignment_pivot_error_start_mm)
        return limits

    def _make_shell(self, spec: MonitorSpec, *, t_s: float) -> SafetyShell:
        sc = self._scene(spec.scene)
        return SafetyShell(
            sc.kin,
            sc.scene,
            self._limits(spec),
            t_s=t_s,
            on_event=self._on_safety_event,
            realignment=spec.realignment,
        )

    @property
    def shell(self) -> SafetyShell:
        return self._shell

    # ------------------------------------------------------------------ the cycle
    def _on_cycle(self, now_s: float) -> None:
        try:
            with self._lock:
                seg = self._segment
                shell = seg.shell if seg is not None else self._shell
                # the cycle's time was read before this lock; a reset in the command thread
                # may have stepped the monitor since: never step it backwards in time
                now = max(now_s, shell.monitor.last_t_s)
                if seg is not None:
                    self._segment_cycle(seg, now)
                else:
                    self._idle_cycle(now)
                self._note_trips(seg)
        except Exception:
            self.cycle_errors += 1
            raise  # the driver quick-stops and removes the hook: never cycle on a broken state

    def _segment_cycle(self, seg: _Segment, now_s: float) -> None:
        ex = seg.execution
        ex.cycle(now_s)
        lg = ex.log
        n = lg.n
        if n > seg.logged and self.ring is not None:
            i = n - 1
            m = seg.measured
            qd = m.qd_rad_s if m is not None else np.full(5, np.nan)
            meas = lg.measured_rad[i]
            pivot, clear = seg.shell.geometry_mm(meas)
            self.ring.write(
                t_s=float(lg.t_cycle_s[i]),
                cycle=i,
                sync_index=self.driver.sync_cycles or -1,
                kind=int(lg.kind[i]),
                setpoint_rad=lg.setpoint_rad[i],
                measured_rad=meas,
                measured_qd_rad_s=qd,
                pivot_error_mm=pivot,
                clearance_mm=clear,
                lateness_s=float(lg.lateness_s[i]),
                severity=seg.shell.step_severity,
                segment_id=seg.tag,
            )
        seg.logged = n
        seg.measured = None
        if ex.done:
            self._segment = None
            seg.shell.end_motion()
            self._finished.put(seg)

    def _idle_cycle(self, now_s: float) -> None:
        shell = self._shell
        watch = now_s >= self._next_idle_watch_s or shell.latch_pending
        tele = self.ring is not None and now_s >= self._next_idle_telemetry_s
        if not (watch or tele):
            return
        m = self.driver.read_state()
        if watch:
            self._next_idle_watch_s = now_s + IDLE_WATCH_PERIOD_S
            trips = shell.trip_count
            shell.watch_idle(m, self.driver.drive_status(), lambda: now_s)
            # a new HARD trip while holding quick-stops the drives (a standing latch does
            # not: the drives hold); the trip's event: _note_trips
            if (
                shell.trip_count > trips
                and shell.monitor.state is MonitorState.QUICK_STOPPED
                and self.driver.lifecycle is Lifecycle.ACTIVE
            ):
                self.driver.quick_stop()
        if tele and self.ring is not None:
            self._next_idle_telemetry_s = now_s + IDLE_TELEMETRY_PERIOD_S
            pivot, clear = shell.geometry_mm(m.q_rad)
            self.ring.write(
                t_s=now_s,
                cycle=-1,
                sync_index=self.driver.sync_cycles or -1,
                kind=KIND_IDLE,
                setpoint_rad=None,
                measured_rad=m.q_rad,
                measured_qd_rad_s=m.qd_rad_s,
                pivot_error_mm=pivot,
                clearance_mm=clear,
                lateness_s=0.0,
                severity=shell.step_severity if watch else 0,
                segment_id=b"",
            )

    def _note_trips(self, seg: _Segment | None) -> None:
        shell = seg.shell if seg is not None else self._shell
        n = shell.trip_count
        if n <= self._trips_seen:
            self._trips_seen = min(self._trips_seen, n)
            return
        for k in range(self._trips_seen, n):
            trip = shell.first_trip(k)
            if trip is None:
                continue
            self._emit(
                EventKind.SAFETY_TRIP,
                trip.reason,
                segment_id=seg.spec.segment_id if seg is not None else None,
                trip=trip.to_json(),
                findings=tuple(e.to_json() for e in shell.first_trip_findings(k)),
                while_idle=seg is None,
            )
        self._trips_seen = n

    def _on_safety_event(self, e: SafetyEvent) -> None:
        if e.severity is not Severity.WARNING:
            return
        key = (e.check.value, e.joint, e.surface)
        now = time.monotonic()
        if now - self._warned.get(key, -math.inf) < WARNING_REPEAT_S:
            return
        self._warned[key] = now
        seg = self._segment
        self._emit(
            EventKind.SAFETY_WARNING,
            e.reason,
            segment_id=seg.spec.segment_id if seg is not None else None,
            findings=(e.to_json(),),
            while_idle=seg is None,
        )

    # ------------------------------------------------------------------ events
    def _emit(self, kind: EventKind, reason: str, **kw: Any) -> ControlEvent:
        with self._events_lock:
            self._seq += 1
            ev = ControlEvent(self._seq, kind, time.monotonic(), reason, **kw)
            self._events.append(ev)
            while len(self._events) > EVENTS_KEPT:
                self._events.popleft()
                self.events_dropped += 1
        return ev

    def events_after(self, ack: int) -> list[ControlEvent]:
        """Events with ``seq > ack`` (the service acknowledged up to ``ack``); older ones are
        forgotten."""
        with self._events_lock:
            while self._events and self._events[0].seq <= ack:
                self._events.popleft()
            return list(self._events)

    def emit(self, kind: EventKind, reason: str) -> None:
        """An event from the server (link lost, orphan quick stop)."""
        self._emit(kind, reason)

    # ------------------------------------------------------------------ finisher
    def _finish_loop(self) -> None:
        demote_service_thread(self.realtime)
        while True:
            seg = self._finished.get()
            if seg is None:
                return
            try:
                self._segment_ended(seg)
            except Exception as exc:  # an event must never take the process down
                self._emit(EventKind.SEGMENT_ENDED, f"segment ended; report failed: {exc!r}")
            with contextlib.suppress(Exception):
                gc.collect(1)  # between segments: the young generations only

    def _segment_ended(self, seg: _Segment) -> None:
        res = seg.execution.result
        assert res is not None
        shell = seg.shell
        trip = shell.first_trip(seg.trips_from)
        tau: float | None = None
        q_stop: FloatArray | None = None
        servo = seg.servo
        if servo is not None:
            q_stop = servo.stop_q_rad if res.stop_from_index is not None else None
        elif res.stop_from_index is not None and seg.path is not None:
            try:
                tau, q_stop = shell.stop_point(
                    seg.path, res.stop_from_index, np.asarray(seg.spec.qdd_max_rad_s2)
                )
            except RuntimeError:
                tau, q_stop = None, None
        self._emit(
            EventKind.SEGMENT_ENDED,
            res.reason,
            segment_id=seg.spec.segment_id,
            outcome=res.outcome,
            summary=res.summary(seg.execution.q),
            stop_from_index=res.stop_from_index,
            stop_tau_s=tau,
            stop_q_rad=q_stop,
            trip=trip.to_json() if trip is not None else None,
            findings=tuple(e.to_json() for e in shell.first_trip_findings(seg.trips_from)),
            first_sync_index=res.first_sync_index,
            trip_cycle=res.trip_cycle,
        )
        if shell.realignment:
            self._restore_normal_monitor(shell)

    def _restore_normal_monitor(self, realign: SafetyShell) -> None:
        """After a realignment: the normal monitor for its scene, latched if the
        realignment's ended latched, else reset if its inputs are clean."""
        spec = MonitorSpec(self.monitor_spec.scene, self.monitor_spec.tip_speed_max_mm_s)
        with self._lock:
            if self._shell is not realign:
                return
            normal = self._make_shell(spec, t_s=max(realign.monitor.last_t_s, self._now()))
            self._shell = normal
            self.monitor_spec = spec
            self._trips_seen = normal.trip_count
        why = "normal monitor back after the realignment"
        if realign.monitor.latched:
            self._emit(EventKind.MONITOR_CHANGED, f"{why}: latched (the realignment's was)")
            return
        self._wait_at_rest(2.0)
        with self._lock:  # installed: the cycle steps it too
            rr = normal.reset(self.driver.read_state(), self.driver.drive_status(), self._now())
        state = "reset" if rr.ok else f"latched: {rr.reason}"
        self._emit(EventKind.MONITOR_CHANGED, f"{why}: {state}")

    # ------------------------------------------------------------------ commands
    def _now(self) -> float:
        return self.driver.clock.monotonic()

    def _busy(self) -> ControlResult | None:
        seg = self._segment
        if seg is None:
            return None
        return ControlResult.refused(
            ResultCode.BUSY,
            f"segment {seg.spec.segment_id} is streaming ({seg.execution.phase.value})",
            f"wait for its end, or cancel {seg.spec.segment_id}",
        )

    def _wait_for_feedback(self, timeout_s: float = FEEDBACK_WAIT_S) -> MeasuredState:
        t_end = time.monotonic() + timeout_s
        m = self.driver.read_state()
        while time.monotonic() < t_end:
            m = self.driver.read_state()
            if m.ok and m.qd_known and not self.driver.drive_status().fault:
                break
            time.sleep(0.005)
        return m

    def _wait_at_rest(self, timeout_s: float, hold_s: float = AT_REST_HOLD_S) -> bool:
        lim = self._shell.limits.rest_velocity_rad_s
        t_end = time.monotonic() + timeout_s
        since: float | None = None
        while time.monotonic() < t_end:
            m = self.driver.read_state()
            now = time.monotonic()
            if m.ok and m.qd_known and bool(np.all(np.abs(m.qd_rad_s) < lim)):
                since = now if since is None else since
                if now - since >= hold_s:
                    return True
            else:
                since = None
            time.sleep(0.01)
        return False

    def _latched_result(self, shell: SafetyShell, then: str = "send reset") -> ControlResult:
        cause = shell.monitor.cause
        why = cause.reason if cause is not None else "an emergency stop is being latched"
        return ControlResult.refused(ResultCode.LATCHED, f"safety latched: {why}", then)

    def enable(self, timeout_s: float = 2.0) -> ControlResult:
        """See :meth:`ArmControl.enable`."""
        busy = self._busy()
        if busy is not None:
            return busy
        if not (math.isfinite(timeout_s) and 0 < timeout_s <= 30):
            return ControlResult.refused(
                ResultCode.BAD_INPUT, f"enable timeout_s {timeout_s!r} s outside (0, 30] s"
            )
        try:
            res = self.driver.enable(timeout_s=timeout_s)
        except (DriverError, OSError) as exc:
            return _drive_error(exc, "enable failed")
        if not res.ok:
            return ControlResult.refused(ResultCode.DRIVE_ERROR, res.reason, "send enable")
        self._wait_for_feedback()
        if self._shell.monitor.latched:
            return ControlResult.success(
                f"{res.reason}; holding; {self._latched_result(self._shell).reason}",
                "send reset",
            )
        return ControlResult.success(f"{res.reason}; holding position")

    def disable(self) -> ControlResult:
        """See :meth:`ArmControl.disable`."""
        seg = self._segment
        if seg is not None:
            seg.execution.estop("drives disabled")
            seg.execution.wait(1.0)
        try:
            res = self.driver.disable(timeout_s=1.0)
        except (DriverError, OSError) as exc:
            return _drive_error(exc, "disable failed")
        if not res.ok:
            return ControlResult.refused(ResultCode.DRIVE_ERROR, res.reason, "send disable")
        return ControlResult.success(res.reason, "send enable, then reset")

    def reset(self) -> ControlResult:
        """See :meth:`ArmControl.reset`."""
        busy = self._busy()
        if busy is not None:
            return busy
        if self.driver.lifecycle is not Lifecycle.ACTIVE:
            try:
                res = self.driver.enable(timeout_s=2.0)
            except (DriverError, OSError) as exc:
                return _drive_error(exc, "cannot re-enable the drives")
            if not res.ok:
                return ControlResult.refused(
                    ResultCode.DRIVE_ERROR, f"cannot re-enable the drives: {res.reason}"
                )
        self._wait_for_feedback()
        if not self._wait_at_rest(RESET_REST_WAIT_S):
            m = self.driver.read_state()
            fastest = int(np.argmax(np.abs(m.qd_rad_s))) if m.qd_known else 0
            what = (
                f"{JOINT_NAMES[fastest]} at {m.qd_rad_s[fastest]:+.4f} rad/s"
                if m.qd_known
                else f"feedback {m.status.value} ({m.reason})"
            )
            return ControlResult.refused(
                ResultCode.NOT_AT_REST,
                f"arm not at rest within {RESET_REST_WAIT_S:.1f} s ({what}; rest is under "
                f"{self._shell.limits.rest_velocity_rad_s:g} rad/s for {AT_REST_HOLD_S:.1f} s)",
                "wait, then send reset",
            )
        with self._lock:  # the cycle steps the same monitor: never interleave (time order)
            shell = self._shell
            rr = shell.reset(self.driver.read_state(), self.driver.drive_status(), self._now())
        if not rr.ok:
            then = "send recover" if "pivot" in rr.reason else "clear the cause, then send reset"
            return ControlResult.refused(ResultCode.INPUTS_NOT_CLEAN, rr.reason, then)
        return ControlResult.success(f"{rr.reason}; enabled, holding position")

    def configure_monitor(self, spec: MonitorSpec) -> ControlResult:
        """See :meth:`ArmControl.configure_monitor`."""
        busy = self._busy()
        if busy is not None:
            return busy
        if not (math.isfinite(spec.tip_speed_max_mm_s) and spec.tip_speed_max_mm_s > 0):
            return ControlResult.refused(
                ResultCode.BAD_INPUT,
                f"tip_speed_max_mm_s {spec.tip_speed_max_mm_s!r} must be finite and > 0 mm/s",
            )
        start = spec.realignment_pivot_error_start_mm
        if start is not None and not (math.isfinite(start) and start >= 0):
            return ControlResult.refused(
                ResultCode.BAD_INPUT,
                f"realignment_pivot_error_start_mm {start!r} must be finite and >= 0 mm",
            )
        try:
            self._scene(spec.scene)
            limits = self._limits(spec)
        except (SceneError, OSError, ValueError) as exc:
            return ControlResult.refused(
                ResultCode.BAD_INPUT, f"monitor for scene {spec.scene!r}: {exc}"
            )
        if start is not None and start > limits.realign_pivot_error_max_mm:
            return ControlResult.refused(
                ResultCode.BAD_INPUT,
                f"pivot error {start:.2f} mm > {limits.realign_pivot_error_max_mm:.1f} mm: "
                "too far off the port to realign",
                "withdraw and re-dock the instrument",
            )
        old = self._shell
        new = self._make_shell(spec, t_s=max(old.monitor.last_t_s, self._now()))
        if spec.realignment or not old.monitor.latched:
            if spec.realignment and not self._wait_at_rest(RESET_REST_WAIT_S):
                return ControlResult.refused(
                    ResultCode.NOT_AT_REST, "arm not at rest: a realignment starts at rest"
                )
            rr = new.reset(self.driver.read_state(), self.driver.drive_status(), self._now())
            if not rr.ok:
                what = "realignment" if spec.realignment else f"scene {spec.scene}"
                return ControlResult.refused(
                    ResultCode.INPUTS_NOT_CLEAN,
                    f"the monitor for the {what} cannot take over: {rr.reason}; the current "
                    "monitor stays",
                    "clear the cause, or send reset",
                )
        with self._lock:
            if self._segment is not None:
                return self._busy() or ControlResult.refused(ResultCode.BUSY, "busy")
            self._shell = new
            self.monitor_spec = spec
            self._trips_seen = new.trip_count
        state = "latched (as the one it replaces)" if new.monitor.latched else "reset"
        kind = "realignment monitor" if spec.realignment else "monitor"
        return ControlResult.success(f"{kind} for scene {spec.scene} in place, {state}")

    def start_segment(self, spec: SegmentSpec) -> ControlResult:
        """See :meth:`ArmControl.start_segment`."""
        path, why = validate_segment(spec, self.period_s)
        if path is None:
            return ControlResult.refused(ResultCode.BAD_INPUT, why)
        with self._lock:
            running = self._segment
            for sh in (self._shell, running.shell if running is not None else self._shell):
                if sh.latch_pending:  # a quick stop since: refused as latched, busy or not
                    return self._latched_result(sh)
            busy = self._busy()
            if busy is not None:
                return busy
            shell = self._shell
            if self.driver.lifecycle is not Lifecycle.ACTIVE:
                return ControlResult.refused(
                    ResultCode.NOT_ENABLED,
                    f"drives not enabled (driver {self.driver.lifecycle.value})",
                    "send enable, then reset",
                )
            if spec.realignment != shell.realignment:
                have = "a realignment's" if shell.realignment else "the normal"
                return ControlResult.refused(
                    ResultCode.BAD_INPUT,
                    f"a {'realignment' if spec.realignment else 'normal'} segment cannot run "
                    f"under {have} monitor",
                    "configure_monitor first",
                )
            m = self.driver.read_state()
            if not m.ok:
                return ControlResult.refused(
                    ResultCode.START_MISMATCH,
                    f"no valid measured state to start from ({m.reason})",
                    "wait for feedback, then start again",
                )
            tol = shell.limits.start_state_tolerance_rad
            diff = np.abs(path.q_rad[0] - m.q_rad)
            j = int(np.argmax(diff))
            if diff[j] > tol:
                return ControlResult.refused(
                    ResultCode.START_MISMATCH,
                    f"{JOINT_NAMES[j]} start {path.q_rad[0, j]:.4f} rad is {diff[j]:.4f} rad "
                    f"from the measured {m.q_rad[j]:.4f} rad > hold tolerance {tol:.4f} rad",
                    "plan from the measured state",
                )
            box: list[_Segment] = []
            ex = Execution(
                self.driver,
                shell,
                path.q_rad,
                self.period_s,
                shell.stop_ramp_for(path, np.asarray(spec.qdd_max_rad_s2, dtype=np.float64)),
                settle_tolerance_rad=spec.settle_tolerance_rad,
                settle_timeout_s=spec.settle_timeout_s,
                on_cycle=_measured_hook(box),
            )
            seg = _Segment(spec, path, ex, shell, spec.segment_id.encode("ascii"), shell.trip_count)
            box.append(seg)
            self._trips_seen = shell.trip_count
            shell.begin_motion()
            self._segment = seg
        k = path.q_rad.shape[0]
        return ControlResult.success(
            f"segment {spec.segment_id} accepted: {k} setpoints, "
            f"{(k - 1) * self.period_s:.2f} s at {1.0 / self.period_s:g} Hz"
        )

    def start_servo(self, spec: ServoSpec) -> ControlResult:
        """See :meth:`ArmControl.start_servo`."""
        why = validate_servo(spec)
        if why:
            return ControlResult.refused(ResultCode.BAD_INPUT, why)
        with self._lock:
            running = self._segment
            for sh in (self._shell, running.shell if running is not None else self._shell):
                if sh.latch_pending:
                    return self._latched_result(sh)
            busy = self._busy()
            if busy is not None:
                return busy
            shell = self._shell
            if self.driver.lifecycle is not Lifecycle.ACTIVE:
                return ControlResult.refused(
                    ResultCode.NOT_ENABLED,
                    f"drives not enabled (driver {self.driver.lifecycle.value})",
                    "send enable, then reset",
                )
            if shell.realignment:
                return ControlResult.refused(
                    ResultCode.BAD_INPUT,
                    "a servo cannot run under a realignment's monitor",
                    "configure_monitor for the scene first",
                )
            m = self.driver.read_state()
            if not m.ok:
                return ControlResult.refused(
                    ResultCode.START_MISMATCH,
                    f"no valid measured state to start from ({m.reason})",
                    "wait for feedback, then start again",
                )
            kin = shell.kin
            q_meas = np.asarray(m.q_rad, dtype=np.float64)
            cmap = self._constraint_map(kin)
            q_from = (float(q_meas[0]), float(q_meas[1]), float(q_meas[2]))
            on = cmap.full(q_from)
            caps = servo_caps(spec, self.robot, shell.limits.tip_speed_max_mm_s)
            for j in (3, 4):
                # the first setpoint puts the wrist on the constraint in one step: at most
                # half its velocity cap (the monitor checks that step against the measured)
                tol = min(
                    shell.limits.start_state_tolerance_rad,
                    0.5 * caps.qd_wrist_rad_s[j - 3] * self.period_s,
                )
                off = abs(float(on[j] - q_meas[j]))
                if off > tol:
                    return ControlResult.refused(
                        ResultCode.START_MISMATCH,
                        f"measured {JOINT_NAMES[j]} {q_meas[j]:.5f} rad is {off:.5f} rad off "
                        f"the pivot constraint's {on[j]:.5f} rad > {tol:.5f} rad (the "
                        "servo's first setpoint puts it on the constraint in one step)",
                        "send recover",
                    )
            chk = check_target(
                cmap, self.robot, q_from, np.asarray(spec.q_target_rad), what="first target"
            )
            if chk.q3_rad is None:
                near = chk.code is ResultCode.START_MISMATCH
                then = "send a target nearer the arm" if near else ""
                return ControlResult.refused(chk.code, chk.reason, then)
            box: list[_Segment] = []
            ex = ServoExecution(
                self.driver,
                shell,
                cmap,
                segment_id=spec.segment_id,
                q_start3=q_from,
                target3=chk.q3_rad,
                caps=caps,
                control_period_s=self.period_s,
                deadman_s=float(spec.deadman_s),
                t_start_s=self._now(),
                max_s=SERVO_SESSION_MAX_S,
                settle_tolerance_rad=spec.settle_tolerance_rad,
                settle_timeout_s=spec.settle_timeout_s,
                on_cycle=_measured_hook(box),
            )
            seg = _Segment(spec, None, ex, shell, spec.segment_id.encode("ascii"), shell.trip_count)
            box.append(seg)
            self._trips_seen = shell.trip_count
            shell.begin_motion()
            self._segment = seg
        return ControlResult.success(
            f"servo {spec.segment_id} accepted: deadman {spec.deadman_s:g} s, tip speed under "
            f"{ex.caps.tip_mm_s:.1f} mm/s",
            f"send servo_target at least every {spec.deadman_s:g} s",
        )

    def _constraint_map(self, kin: SaroaKinematics) -> ConstraintMap:
        cm = self._cmaps.get(id(kin))
        if cm is None or cm.kin is not kin:
            cm = ConstraintMap(kin)
            self._cmaps[id(kin)] = cm
        return cm

    def servo_target(self, segment_id: str, q_target_rad: FloatArray) -> ControlResult:
        """See :meth:`ArmControl.servo_target`: the target replaces the running servo's at
        its next cycle, or is dropped (a SERVO_TARGET_REFUSED event, at most one per
        :data:`SERVO_REFUSAL_REPORT_S`). Takes no lock a cycle holds; never raises."""
        seg = self._segment
        servo = seg.servo if seg is not None else None
        if seg is None or servo is None or seg.spec.segment_id != segment_id:
            running = f"running: {seg.spec.segment_id}" if seg is not None else "none running"
            return ControlResult.refused(
                ResultCode.NOT_FOUND, f"no running servo {segment_id!r} ({running})"
            )
        try:
            chk = check_target(servo.cmap, self.robot, servo.setpoint3, q_target_rad)
        except (TypeError, ValueError) as exc:
            chk = TargetCheck(None, ResultCode.BAD_INPUT, f"servo target: {exc!r}")
        if chk.q3_rad is not None:
            if servo.set_target(chk.q3_rad, self._now()):
                return ControlResult.success(f"servo {segment_id} target taken")
            return ControlResult.refused(
                ResultCode.BUSY, f"servo {segment_id} is stopping", "start a new servo"
            )
        then = "send a target nearer the setpoint" if chk.code is ResultCode.START_MISMATCH else ""
        res = ControlResult.refused(chk.code, chk.reason, then)
        now = time.monotonic()
        if now - seg.refused_reported_s >= SERVO_REFUSAL_REPORT_S:
            seg.refused_reported_s = now
            self._emit(
                EventKind.SERVO_TARGET_REFUSED,
                f"servo {segment_id}: target dropped: {res.reason}",
                segment_id=segment_id,
            )
        return res

    def _find(self, segment_id: str) -> tuple[_Segment | None, ControlResult | None]:
        seg = self._segment
        if seg is None or seg.spec.segment_id != segment_id:
            running = f"running: {seg.spec.segment_id}" if seg is not None else "none running"
            return None, ControlResult.refused(
                ResultCode.NOT_FOUND, f"no running segment {segment_id!r} ({running})"
            )
        return seg, None

    def pause(self, segment_id: str) -> ControlResult:
        """See :meth:`ArmControl.pause`."""
        with self._lock:
            seg, err = self._find(segment_id)
            if seg is None:
                assert err is not None
                return err
            if seg.servo is not None:
                return ControlResult.refused(
                    ResultCode.BAD_INPUT,
                    f"a servo cannot be paused ({segment_id})",
                    "stop sending targets (its deadman ends it), or cancel it",
                )
            if isinstance(seg.spec, SegmentSpec) and seg.spec.realignment:
                return ControlResult.refused(
                    ResultCode.BAD_INPUT, "a realignment cannot be paused", "cancel it"
                )
            if not seg.execution.pause("paused by request"):
                return ControlResult.refused(
                    ResultCode.BUSY,
                    f"too late to pause {segment_id}: its last setpoint is out, or it is "
                    "already stopping",
                    "wait for its end",
                )
        return ControlResult.success(f"controlled stop of {segment_id} to pause requested")

    def cancel(self, segment_id: str, reason: str = "cancelled by request") -> ControlResult:
        """See :meth:`ArmControl.cancel`."""
        with self._lock:
            seg, err = self._find(segment_id)
            if seg is None:
                assert err is not None
                return err
            seg.execution.cancel(reason)
        return ControlResult.success(f"controlled stop of {segment_id} requested")

    def quick_stop(self, reason: str) -> ControlResult:
        """See :meth:`ArmControl.quick_stop`: latch (at the next step; starts are refused
        from now on), end the segment with a quick stop, command the drives' quick stop.
        Takes no lock that a cycle holds for long; never raises."""
        reason = (str(reason) or "emergency stop")[:200]
        self._quick_stops += 1
        now = self._now()
        ev = SafetyEvent(
            Check.EMERGENCY_STOP,
            Severity.HARD,
            1.0,
            0.0,
            "flag",
            now,
            f"emergency stop: {reason}",
            source="command",
        )
        seg = self._segment
        shells = {id(self._shell): self._shell}
        if seg is not None:
            shells[id(seg.shell)] = seg.shell
            seg.execution.estop(f"emergency stop: {reason}")
        for sh in shells.values():
            sh.inject(ev)
        try:
            if self.driver.lifecycle is not Lifecycle.UNCONFIGURED and not self.driver.closed:
                self.driver.quick_stop()
        except Exception as exc:  # never raised: the monitor's latch still stands
            return ControlResult.success(
                f"quick stop latched; the drive command failed: {exc!r}", "send reset"
            )
        return ControlResult.success("quick stop commanded; safety latched", "send reset")

    def link_lost(self, reason: str) -> bool:
        """The service's link is lost: a SOFT finding (controlled stop along the path of a
        running segment, then hold, latched). True if a segment was running."""
        now = self._now()
        ev = SafetyEvent(
            Check.SERVICE_LINK,
            Severity.SOFT,
            1.0,
            0.0,
            "flag",
            now,
            f"service link lost: {reason}",
            source="link",
        )
        seg = self._segment
        if seg is not None:
            seg.shell.inject(ev)
            return True
        self._shell.inject(ev)
        return False

    @property
    def quick_stops(self) -> int:
        return self._quick_stops

    # ------------------------------------------------------------------ status
    def status_json(self) -> dict[str, Any]:
        """A snapshot as plain data (the server sends it; the client makes ControlStatus)."""
        m = self.driver.read_state()
        d = self.driver.drive_status()
        shell = self._shell
        seg = self._segment
        pivot, _ = shell.geometry_mm(m.q_rad)
        lim = shell.limits.rest_velocity_rad_s
        at_rest = bool(m.qd_known and np.all(np.abs(m.qd_rad_s) < lim))
        cause = shell.monitor.cause if shell.monitor.latched else None
        phase = SegmentStatus.IDLE
        sp = None
        progress = 0.0
        if seg is not None:
            phase = {
                Phase.RUNNING: SegmentStatus.RUNNING,
                Phase.STOP_RAMP: SegmentStatus.STOP_RAMP,
                Phase.SETTLING: SegmentStatus.SETTLING,
                Phase.DONE: SegmentStatus.SETTLING,
            }[seg.execution.phase]
            last = seg.execution.last_setpoint
            sp = [float(v) for v in last] if last is not None else None
            progress = seg.execution.progress
        return {
            "t_s": time.monotonic(),
            "lifecycle": self.driver.lifecycle.value,
            "measured_t_s": _num(m.t_s),
            "measured_q_rad": [_num(v) for v in m.q_rad],
            "measured_qd_rad_s": [_num(v) for v in m.qd_rad_s],
            "qd_known": m.qd_known,
            "feedback_ok": m.ok,
            "feedback_reason": m.reason,
            "at_rest": at_rest,
            "pivot_error_mm": _num(pivot),
            "drive_fault": d.fault,
            "drive_reason": d.reason,
            "drive_states": [n.cia402_state.value for n in d.nodes],
            "monitor_latched": shell.monitor.latched or shell.latch_pending,
            "monitor_cause": cause.to_json() if cause is not None else None,
            "monitor_state": shell.monitor.state.value,
            "monitor_scene": self.monitor_spec.scene,
            "monitor_realignment": shell.realignment,
            "segment_id": seg.spec.segment_id if seg is not None else None,
            "segment_phase": phase.value,
            "segment_progress": progress,
            "last_setpoint_rad": sp,
            "realtime": self.realtime.to_json(),
            "telemetry_dropped": self.ring.dropped if self.ring is not None else 0,
            "control_period_s": self.period_s,
            "quick_stops": self._quick_stops,
            "sync_source": self.driver.sync_description,
        }


def _measured_hook(
    box: list[_Segment],
) -> Callable[[int, float, FloatArray | None, MeasuredState], None]:
    """The execution's per-cycle callback: keep the cycle's measured state (its velocity
    goes into the telemetry slot)."""

    def on_cycle(i: int, now_s: float, sp: FloatArray | None, m: MeasuredState) -> None:
        del i, now_s, sp
        if box:
            box[0].measured = m

    return on_cycle


def _num(x: float) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


__all__ = [
    "AT_REST_HOLD_S",
    "IDLE_TELEMETRY_PERIOD_S",
    "IDLE_WATCH_PERIOD_S",
    "KIND_HOLD",
    "KIND_IDLE",
    "RESET_REST_WAIT_S",
    "ControlCore",
    "Outcome",
    "TimedPath",
    "validate_segment",
]
