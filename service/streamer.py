"""The streaming loop: one setpoint per SYNC, vetted before it goes out, feedback every cycle.

The loop runs inside the driver's SYNC cycle (``ArmDriver.set_cycle_hook``): the SYNC
source is the fixed-rate timer on absolute deadlines (a thread, or the kernel's broadcast
manager on SocketCAN), and each setpoint set in cycle k goes out in the RPDOs of the same
SYNC. There is no second timer to drift against the SYNC.

Per cycle (``ros2_control``'s read -> update -> write, with the measured time passed in):

1. read: the measured state and drive status from the driver;
2. check the measured state (the guard: pivot error, clearance, following error, ...);
3. update: the next setpoint (trajectory, controlled-stop ramp, or hold);
4. vet it with the guard: a bad setpoint is never sent, ramp setpoints included;
5. write: ``send_setpoint``; record planned time, send time, lateness and the measured state.

A trip ends the trajectory at once: a soft one switches to a controlled-stop ramp, a hard one
commands CiA 402 quick stop. Nothing of the interrupted trajectory is sent after the trip.
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from drivers.base import ArmDriver, DriveStatus, MeasuredState

FloatArray = NDArray[np.float64]


class GuardAction(enum.IntEnum):
    """What the guard wants; ordered so that ``max`` is the escalation."""

    CONTINUE = 0
    CONTROLLED_STOP = 1
    QUICK_STOP = 2


@dataclass(frozen=True)
class GuardDecision:
    """The guard's answer for one input: the action, whether to send, and why."""

    action: GuardAction
    send: bool
    reason: str = ""
    events: tuple[Any, ...] = ()


ALLOW = GuardDecision(GuardAction.CONTINUE, True)


class CycleGuard(Protocol):
    """The one place safety checks plug into the loop (``service.safety_shell`` fills it).

    ``streaming`` is set by the loop each cycle: True while trajectory or stop-ramp
    setpoints remain to be sent (the arm is not expected to be at rest).
    """

    streaming: bool

    def on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        """Check the measured state and the drives; called first in every cycle."""
        ...

    def on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        """Vet a setpoint before it is sent."""
        ...


class Outcome(enum.Enum):
    """How an execution ended."""

    SUCCEEDED = "succeeded"
    CANCELLED = "cancelled"
    STOPPED_BY_SAFETY = "stopped_by_safety"
    FAILED = "failed"
    PAUSED = "paused"
    """A controlled stop on request that leaves the operation open (``resume`` continues it)."""


class Phase(enum.Enum):
    """Where the loop is."""

    RUNNING = "running"
    STOP_RAMP = "stop_ramp"
    SETTLING = "settling"
    DONE = "done"


_REQUEST_OUTCOME = {
    "pause": Outcome.PAUSED,
    "cancel": Outcome.CANCELLED,
    "stop": Outcome.STOPPED_BY_SAFETY,
}

_REQUESTED_STOPS = (Outcome.PAUSED, Outcome.CANCELLED, Outcome.SUCCEEDED)
"""Stops a safety finding overrides (the same ramp goes on, the run ends stopped by safety):
a pause's, a cancel's, and a subclass's own (the servo's deadman, ending ``SUCCEEDED``)."""

RampFn = Callable[[int], FloatArray]
"""Given the trajectory index reached, the controlled-stop ramp's setpoints (K, 5)."""


@dataclass
class CycleLog:
    """Per-cycle record, preallocated: index ``i`` is the i-th cycle of the execution."""

    capacity: int
    t_plan_s: FloatArray = field(init=False)
    t_cycle_s: FloatArray = field(init=False)
    lateness_s: FloatArray = field(init=False)
    setpoint_rad: FloatArray = field(init=False)
    measured_rad: FloatArray = field(init=False)
    kind: NDArray[np.int8] = field(init=False)  # 0 none, 1 trajectory, 2 ramp, 3 hold
    n: int = 0

    def __post_init__(self) -> None:
        self.t_plan_s = np.full(self.capacity, np.nan)
        self.t_cycle_s = np.full(self.capacity, np.nan)
        self.lateness_s = np.full(self.capacity, np.nan)
        self.setpoint_rad = np.full((self.capacity, 5), np.nan)
        self.measured_rad = np.full((self.capacity, 5), np.nan)
        self.kind = np.zeros(self.capacity, dtype=np.int8)

    def add(
        self,
        t_plan: float,
        t_cycle: float,
        late: float,
        sp: FloatArray | None,
        meas: FloatArray,
        kind: int,
    ) -> None:
        """Record one cycle; beyond capacity the log stops growing (never raises)."""
        i = self.n
        if i >= self.capacity:
            return
        self.t_plan_s[i] = t_plan
        self.t_cycle_s[i] = t_cycle
        self.lateness_s[i] = late
        if sp is not None:
            self.setpoint_rad[i] = sp
        self.measured_rad[i] = meas
        self.kind[i] = kind
        self.n = i + 1


KIND_TRAJECTORY, KIND_RAMP, KIND_HOLD = 1, 2, 3


@dataclass
class ExecutionResult:
    """What happened: outcome, reason, the trip (if any) and the cycle log."""

    outcome: Outcome
    reason: str
    log: CycleLog
    control_period_s: float
    planned_duration_s: float
    trip_cycle: int | None = None
    first_sync_index: int | None = None
    """Index (0-based, since the SYNC source started) of the SYNC sent with cycle 0, when the
    source counts its cycles (``ArmDriver.sync_cycles``); the trip's SYNC is this plus
    ``trip_cycle``. Lets a bus sniffer locate the trip by frame order, not by thread time."""
    trip_decision: GuardDecision | None = None
    trajectory_setpoints_after_trip: int = 0
    stop_ramp_setpoints: int = 0
    trajectory_setpoints_sent: int = 0
    rejected_setpoints: int = 0
    stop_from_index: int | None = None
    """The trajectory index the controlled-stop ramp started from (``ramp(index)``), if one
    ran: with the trajectory it gives where on the path the arm came to rest."""
    cycles_skipped: int = 0
    """SYNCs during this run whose cycle the driver skipped because a newer SYNC echo was
    already queued (``ArmDriver.syncs_skipped``; kernel SYNC only): host stalls."""

    def summary(self, q_traj_rad: FloatArray) -> dict[str, Any]:
        """Tracking error per joint, period jitter and late cycles, as plain data."""
        lg = self.log
        n = lg.n
        t = lg.t_cycle_s[:n]
        period = np.diff(t)
        err = np.abs(period - self.control_period_s) if period.size else np.zeros(1)
        traj_rows = np.flatnonzero(lg.kind[:n] == KIND_TRAJECTORY)
        # measured at cycle i answers the setpoint of cycle i - 2 (one SYNC to the drive,
        # one back); compare measured positions with the trajectory they were following
        track = np.zeros((0, 5))
        if traj_rows.size > 2:
            rows = traj_rows[traj_rows >= 2]
            track = lg.measured_rad[rows] - lg.setpoint_rad[rows - 2]
            track = track[np.all(np.isfinite(track), axis=1)]
        achieved = float(t[-1] - t[0]) if n > 1 else 0.0
        return {
            "outcome": self.outcome.value,
            "reason": self.reason,
            "cycles": n,
            "planned_duration_s": self.planned_duration_s,
            "achieved_duration_s": achieved,
            "tracking_error_max_rad": [float(v) for v in np.max(np.abs(track), axis=0)]
            if track.size
            else [0.0] * 5,
            "tracking_error_rms_rad": [float(v) for v in np.sqrt(np.mean(track**2, axis=0))]
            if track.size
            else [0.0] * 5,
            "period_jitter_s": {
                "p50": float(np.percentile(err, 50)),
                "p99": float(np.percentile(err, 99)),
                "max": float(np.max(err)),
            },
            "late_cycles": int(np.sum(lg.lateness_s[:n] > 0.5 * self.control_period_s)),
            "cycles_skipped": self.cycles_skipped,
            "trajectory_setpoints_sent": self.trajectory_setpoints_sent,
            "trajectory_setpoints_after_trip": self.trajectory_setpoints_after_trip,
            "stop_ramp_setpoints": self.stop_ramp_setpoints,
            "rejected_setpoints": self.rejected_setpoints,
            "trip_cycle": self.trip_cycle,
        }


SUMMED_KEYS = (
    "cycles",
    "achieved_duration_s",
    "late_cycles",
    "cycles_skipped",
    "trajectory_setpoints_sent",
    "trajectory_setpoints_after_trip",
    "stop_ramp_setpoints",
    "rejected_setpoints",
)
"""Summary figures that add up over the segments of one operation."""


def merge_summaries(parts: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """One :meth:`ExecutionResult.summary` for an operation streamed in segments (paused,
    then resumed), oldest first.

    Counts and the streamed time (``achieved_duration_s``: the cycles' span, the holds while
    paused excluded) add up; ``planned_duration_s`` is the plan's own (the first segment's);
    the tracking error is the worst per joint, its RMS weighted by cycles; the period
    jitter's percentiles are the worst segment's. ``outcome``, ``reason`` and ``trip_cycle``
    (a cycle index within the last segment) are the last segment's. Raises ValueError on
    no parts.
    """
    if not parts:
        raise ValueError("merge_summaries: no segment summaries")
    out = dict(parts[-1])
    if len(parts) == 1:
        return out
    for key in SUMMED_KEYS:
        out[key] = sum(p[key] for p in parts)
    out["planned_duration_s"] = parts[0]["planned_duration_s"]
    out["tracking_error_max_rad"] = [
        max(col) for col in zip(*(p["tracking_error_max_rad"] for p in parts), strict=True)
    ]
    weights = [p["cycles"] for p in parts]
    total = max(sum(weights), 1)
    out["tracking_error_rms_rad"] = [
        math.sqrt(sum(w * r * r for w, r in zip(weights, col, strict=True)) / total)
        for col in zip(*(p["tracking_error_rms_rad"] for p in parts), strict=True)
    ]
    out["period_jitter_s"] = {
        q: max(p["period_jitter_s"][q] for p in parts) for q in ("p50", "p99", "max")
    }
    return out


class Execution:
    """One trajectory streamed through the driver's cycle hook.

    ``q_rad`` (K, 5) sampled at ``control_period_s``; ``ramp`` builds the controlled-stop
    ramp from the trajectory index reached. ``settle_tolerance_rad`` and ``settle_timeout_s``
    decide when the arm is at the goal after the last setpoint; ``extra_log_rows`` makes
    the cycle log longer than the trajectory needs (a subclass that makes its setpoints as
    it goes). Thread-safe controls:
    :meth:`cancel` (controlled stop), :meth:`pause` (the same stop, ending ``PAUSED``) and
    :meth:`estop` (quick stop).

    Either :meth:`start` installs :meth:`cycle` as the driver's cycle hook (and the end
    removes it), or a loop that owns the hook (the control process's) calls :meth:`cycle`
    itself each SYNC until :attr:`done`.
    """

    def __init__(
        self,
        driver: ArmDriver,
        guard: CycleGuard,
        q_rad: FloatArray,
        control_period_s: float,
        ramp: RampFn,
        *,
        settle_tolerance_rad: float = 0.005,
        settle_timeout_s: float = 1.0,
        on_cycle: Callable[[int, float, FloatArray | None, MeasuredState], None] | None = None,
        extra_log_rows: int = 0,
    ) -> None:
        self.driver = driver
        self.guard = guard
        self.q = np.asarray(q_rad, dtype=np.float64)
        self.period_s = control_period_s
        self.ramp_fn = ramp
        self.settle_tol = settle_tolerance_rad
        self.settle_cycles = max(int(settle_timeout_s / control_period_s), 1)
        self.on_cycle = on_cycle
        extra = self.settle_cycles + int(5.0 / control_period_s) + max(int(extra_log_rows), 0)
        self.log = CycleLog(self.q.shape[0] + extra)
        self.phase = Phase.RUNNING
        self.k = 0
        self._t0: float | None = None
        self._first_sync: int | None = None
        self._skipped0 = driver.syncs_skipped
        self._owns_hook = False
        self._prev_cycle_s: float | None = None
        self._ramp: FloatArray | None = None
        self._ramp_i = 0
        self._settle_i = 0
        self._last_sent: FloatArray | None = None
        self._last_sent_t: float | None = None
        self._requests: list[tuple[str, str]] = []
        self._lock = threading.Lock()
        self._done = threading.Event()
        self.result: ExecutionResult | None = None
        self._counts = {"traj": 0, "after": 0, "ramp": 0, "rejected": 0}
        self._trip: tuple[int, GuardDecision] | None = None
        self._outcome: tuple[Outcome, str] | None = None
        self._stop_kind: Outcome | None = None
        self._stop_from: int | None = None
        self._estop: GuardDecision | None = None
        self._end_reason: str | None = None
        """Set by a subclass's own controlled stop that ends ``SUCCEEDED`` (a servo's
        deadman): the reason the run ends with once the arm has settled."""

    # ------------------------------------------------------------------ control
    def start(self) -> None:
        """Install the cycle hook; the next SYNC sends the first setpoint."""
        self._owns_hook = True
        self.driver.set_cycle_hook(self.cycle)

    @property
    def done(self) -> bool:
        """The execution has ended (:attr:`result` is set)."""
        return self.phase is Phase.DONE

    @property
    def _ramping(self) -> bool:
        return self.phase is Phase.STOP_RAMP

    def cancel(self, reason: str = "cancelled by request") -> None:
        """Controlled stop along the path (thread-safe)."""
        with self._lock:
            self._requests.append(("cancel", reason))

    def pause(self, reason: str = "paused by request") -> bool:
        """Controlled stop along the path that ends ``PAUSED``, not ``CANCELLED``
        (thread-safe). False, and nothing asked, once the trajectory is no longer running
        (its last setpoint is out, or a stop has begun): there is nothing left to pause."""
        with self._lock:
            if self.phase is not Phase.RUNNING:
                return False
            self._requests.append(("pause", reason))
            return True

    def stop(self, reason: str) -> None:
        """Controlled stop along the path for a safety reason from outside the loop (the
        service link lost); ends ``STOPPED_BY_SAFETY`` (thread-safe)."""
        with self._lock:
            self._requests.append(("stop", reason))

    def estop(self, reason: str = "emergency stop requested") -> None:
        """Quick stop (thread-safe)."""
        with self._lock:
            self._requests.append(("estop", reason))

    def wait(self, timeout_s: float | None = None) -> ExecutionResult | None:
        """Block until the execution ends; None on timeout."""
        self._done.wait(timeout_s)
        return self.result

    @property
    def last_setpoint(self) -> FloatArray | None:
        """The latest setpoint sent (5,) rad, or None before the first."""
        return self._last_sent

    @property
    def progress(self) -> float:
        """Fraction of the trajectory's setpoints sent, 0..1."""
        return float(min(self.k / max(self.q.shape[0], 1), 1.0))

    # ------------------------------------------------------------------ the cycle
    def cycle(self, now_s: float) -> None:
        """One control cycle at ``now_s`` (the SYNC's time): read, check, update, vet, write."""
        if self.phase is Phase.DONE:
            return
        if self._t0 is None:
            self._t0 = now_s
            self._first_sync = self.driver.sync_cycles
            self._skipped0 = self.driver.syncs_skipped
        i = self.log.n
        t_plan = self._t0 + i * self.period_s
        # lateness against the previous cycle's start plus one period (the SYNC source runs
        # on absolute deadlines but does not repeat cycles it missed)
        prev = self._prev_cycle_s
        late = 0.0 if prev is None else now_s - (prev + self.period_s)
        self._prev_cycle_s = now_s
        measured = self.driver.read_state()
        drive = self.driver.drive_status()
        self.guard.streaming = self.phase in (Phase.RUNNING, Phase.STOP_RAMP)
        fb = self.guard.on_feedback(measured, drive, self._last_sent, now_s, late)
        with self._lock:
            requests, self._requests = self._requests, []
        for request, reason in requests:
            if request == "estop":
                fb = GuardDecision(GuardAction.QUICK_STOP, False, reason)
                self._estop = fb
            elif fb.action < GuardAction.CONTROLLED_STOP and self.phase is Phase.RUNNING:
                fb = GuardDecision(GuardAction.CONTROLLED_STOP, True, reason)
                self._stop_kind = _REQUEST_OUTCOME[request]
            elif request == "stop" and self._stop_kind in _REQUESTED_STOPS:
                # a safety stop while a requested ramp runs: the same ramp, ending stopped
                self._stop_kind = Outcome.STOPPED_BY_SAFETY
                self._trip = (i, GuardDecision(GuardAction.CONTROLLED_STOP, True, reason))
            elif request == "cancel" and self._stop_kind in (Outcome.PAUSED, Outcome.SUCCEEDED):
                # cancelled while its pause (or deadman) ramp runs: the same ramp, but it
                # ends the run cancelled
                self._stop_kind = Outcome.CANCELLED
                self._trip = (
                    self._trip[0] if self._trip is not None else i,
                    GuardDecision(GuardAction.CONTROLLED_STOP, True, reason),
                )
        if fb.action is GuardAction.QUICK_STOP:
            self._quick_stop(fb, i, measured, t_plan, now_s, late)
            return
        if fb.action is GuardAction.CONTROLLED_STOP and self.phase is Phase.RUNNING:
            self._begin_ramp(fb, i)
        elif fb.action is GuardAction.CONTROLLED_STOP:
            self._safety_during_stop(fb, i)

        sp, kind = self._next_setpoint(i, now_s)
        if self.done:  # its own stop failed: quick-stopped, already logged
            return
        if sp is not None:
            dec = self.guard.on_setpoint(sp, self._last_sent, self.period_s, now_s)
            if not dec.send or dec.action is GuardAction.QUICK_STOP:
                self._counts["rejected"] += 1
                self._quick_stop(dec, i, measured, t_plan, now_s, late)
                return
            self.driver.send_setpoint(sp, now_s)
            self._last_sent, self._last_sent_t = sp, now_s
            if kind == KIND_TRAJECTORY:
                self._counts["traj"] += 1
                if self._trip is not None:
                    self._counts["after"] += 1
            elif kind == KIND_RAMP:
                self._counts["ramp"] += 1
            if dec.action is GuardAction.CONTROLLED_STOP and self.phase is Phase.RUNNING:
                self._begin_ramp(dec, i)
            elif dec.action is GuardAction.CONTROLLED_STOP:
                self._safety_during_stop(dec, i)
        self.log.add(t_plan, now_s, late, sp, measured.q_rad, kind)
        if self.on_cycle is not None:
            self.on_cycle(i, now_s, sp, measured)
        if self.phase is Phase.SETTLING:
            self._settle(measured)

    def _running_setpoint(self, i: int, now_s: float) -> tuple[FloatArray | None, int]:
        """The next setpoint while RUNNING (cycle ``i`` at ``now_s``): the trajectory's next
        row. A subclass that makes its setpoints as it goes (the servo) overrides this; it
        may start its own stop (:meth:`_begin_own_stop`) and return the ramp's first row."""
        del i, now_s
        sp = self.q[self.k]
        self.k += 1
        if self.k >= self.q.shape[0]:
            self.phase = Phase.SETTLING
        return sp, KIND_TRAJECTORY

    def _begin_own_stop(self, reason: str) -> bool:
        """A controlled stop (the ramp of ``ramp_fn``) that is neither a request nor a trip:
        the run ends ``SUCCEEDED`` with ``reason`` once settled (a servo's deadman). False if
        the ramp could not be made (the run was quick-stopped instead)."""
        self._stop_kind = Outcome.SUCCEEDED
        self._end_reason = reason
        self._stop_from = max(self.k - 1, 0)
        try:
            ramp = np.asarray(self.ramp_fn(self._stop_from), dtype=np.float64)
        except Exception as exc:  # a broken ramp must still stop the arm
            self._quick_stop(
                GuardDecision(GuardAction.QUICK_STOP, False, f"stop ramp failed: {exc!r}"),
                self.log.n,
                None,
                float("nan"),
                float("nan"),
                float("nan"),
            )
            return False
        self._ramp = ramp.reshape(-1, 5)
        self._ramp_i = 0
        self.phase = Phase.STOP_RAMP
        return True

    def _next_setpoint(self, i: int, now_s: float) -> tuple[FloatArray | None, int]:
        if self.phase is Phase.RUNNING:
            sp, kind = self._running_setpoint(i, now_s)
            if self.done:
                return None, KIND_HOLD
            if kind == KIND_TRAJECTORY or not self._ramping:
                return sp, kind
        if self._ramping:
            assert self._ramp is not None
            if self._ramp_i < self._ramp.shape[0]:
                sp = self._ramp[self._ramp_i]
                self._ramp_i += 1
                if self._ramp_i >= self._ramp.shape[0]:
                    self.phase = Phase.SETTLING
                return sp, KIND_RAMP
            self.phase = Phase.SETTLING
        return None, KIND_HOLD

    def _begin_ramp(self, dec: GuardDecision, i: int) -> None:
        self._trip = self._trip or (i, dec)
        self._stop_from = max(self.k - 1, 0)
        try:
            ramp = np.asarray(self.ramp_fn(self._stop_from), dtype=np.float64)
        except Exception as exc:  # a broken ramp must still stop the arm
            self._quick_stop(
                GuardDecision(GuardAction.QUICK_STOP, False, f"stop ramp failed: {exc!r}"),
                i,
                None,
                float("nan"),
                float("nan"),
                float("nan"),
            )
            return
        self._ramp = ramp.reshape(-1, 5)
        self._ramp_i = 0
        self.phase = Phase.STOP_RAMP
        if self._stop_kind is None:
            self._stop_kind = Outcome.STOPPED_BY_SAFETY

    def _safety_during_stop(self, dec: GuardDecision, i: int) -> None:
        """The monitor asks for a controlled stop while one (a cancel's or a pause's) is
        already ramping: the same ramp goes on, but the run ends stopped by safety, for the
        monitor's reason, not as the request's cancel or pause."""
        if self._stop_kind in _REQUESTED_STOPS:
            self._stop_kind = Outcome.STOPPED_BY_SAFETY
            self._trip = (i, dec)

    def _quick_stop(
        self,
        dec: GuardDecision,
        i: int,
        measured: MeasuredState | None,
        t_plan: float,
        now_s: float,
        late: float,
    ) -> None:
        self.driver.quick_stop()
        self._trip = self._trip or (i, dec)
        if measured is not None:
            self.log.add(t_plan, now_s, late, None, measured.q_rad, 0)
        # an estop on request is a cancellation; any other quick stop is the monitor's, even
        # in the ramp of a cancel or a pause
        outcome = Outcome.CANCELLED if dec is self._estop else Outcome.STOPPED_BY_SAFETY
        self._finish(outcome, dec.reason or "quick stop")

    def _settle(self, measured: MeasuredState) -> None:
        self._settle_i += 1
        target = self._last_sent
        at_rest = (
            target is not None
            and measured.ok
            and bool(np.all(np.abs(measured.q_rad - target) <= self.settle_tol))
            and (not measured.qd_known or bool(np.all(np.abs(measured.qd_rad_s) < 1e-3)))
        )
        if at_rest or self._settle_i >= self.settle_cycles:
            if self._trip is not None:
                dec = self._trip[1]
                self._finish(self._stop_kind or Outcome.STOPPED_BY_SAFETY, dec.reason)
            elif at_rest:
                self._finish(
                    Outcome.SUCCEEDED, self._end_reason or "trajectory completed; arm at the goal"
                )
            else:
                self._finish(Outcome.FAILED, "arm did not settle at the goal within the timeout")

    def _finish(self, outcome: Outcome, reason: str) -> None:
        self.phase = Phase.DONE
        self.guard.streaming = False
        if self._owns_hook:
            self.driver.set_cycle_hook(None)
        trip_i, trip_dec = self._trip if self._trip is not None else (None, None)
        self.result = ExecutionResult(
            outcome=outcome,
            reason=reason,
            log=self.log,
            control_period_s=self.period_s,
            planned_duration_s=(self.q.shape[0] - 1) * self.period_s,
            trip_cycle=trip_i,
            first_sync_index=self._first_sync,
            trip_decision=trip_dec,
            trajectory_setpoints_after_trip=self._counts["after"],
            stop_ramp_setpoints=self._counts["ramp"],
            trajectory_setpoints_sent=self._counts["traj"],
            rejected_setpoints=self._counts["rejected"],
            stop_from_index=self._stop_from,
            cycles_skipped=self.driver.syncs_skipped - self._skipped0,
        )
        self._done.set()
