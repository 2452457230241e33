"""The safety shell's idle watch: steps from the service's threads reach the monitor in time
order, and a motion owns the monitor while it runs."""

from __future__ import annotations

import math

import numpy as np
import pytest

from safety.events import Check, Severity
from safety.monitor import MonitorState
from service.safety_shell import SafetyShell, timing_limits
from tests.test_safety_common import drive_status, measured, pose_near_organ, world


def _shell_at(t_s: float) -> tuple[SafetyShell, np.ndarray]:
    scene, kin = world("bladder")
    q = np.asarray(kin.ik_one(np.asarray(scene.spec.default_start_mm)))
    shell = SafetyShell(kin, scene, timing_limits(0.004, 20.0), t_s=t_s)
    assert shell.reset(measured(q), drive_status(), t_s).ok
    return shell, q


def test_an_idle_step_whose_time_was_read_before_a_reset_would_trip_the_clock() -> None:
    """The race seen over vcan0: the supervisor read the time, a reset in the worker stepped
    the monitor later, then the supervisor stepped with its older time."""
    shell, q = _shell_at(10.0)
    dec = shell.on_feedback(measured(q), drive_status(), None, 9.99, 0.0)
    assert shell.monitor.state is MonitorState.QUICK_STOPPED
    assert "monitor time went backwards" in dec.reason


def test_watch_idle_reads_the_time_under_the_lock_so_it_cannot_go_backwards() -> None:
    shell, q = _shell_at(10.0)
    times = iter([10.004, 10.008])
    for _ in range(2):
        dec = shell.watch_idle(measured(q), drive_status(), lambda: next(times))
        assert dec is not None and not dec.events, dec.events
    assert shell.monitor.state is MonitorState.NORMAL and shell.monitor.last_t_s == 10.008


def test_a_motion_owns_the_monitor_until_it_ends() -> None:
    shell, q = _shell_at(10.0)
    shell.begin_motion()
    calls: list[float] = []

    def clock() -> float:
        calls.append(1.0)
        return 10.1

    assert shell.watch_idle(measured(q), drive_status(), clock) is None
    assert calls == [] and shell.monitor.last_t_s == 10.0  # not even the clock was read
    shell.end_motion()
    dec = shell.watch_idle(measured(q), drive_status(), clock)
    assert dec is not None and shell.monitor.last_t_s == 10.1


def test_a_trip_keeps_every_worst_finding_of_its_step_beside_the_root_cause() -> None:
    """A cycle 50 ms late (HARD: past the 40 ms feedback watchdog) whose measurement has the
    tip 1 mm from the bladder: the cause is the late cycle (the root), and the organ finding
    is kept with it for the record."""
    shell, _ = _shell_at(10.0)
    q_near = pose_near_organ("bladder", "bladder", 1.0)
    dec = shell.on_feedback(measured(q_near), drive_status(), None, 10.004, 0.050)
    assert shell.monitor.state is MonitorState.QUICK_STOPPED
    assert "control cycle 50.00 ms late" in dec.reason
    first = shell.first_trip()
    assert first is not None and first.check is Check.DEADLINE
    findings = shell.first_trip_findings()
    assert first in findings and all(e.severity is Severity.HARD for e in findings)
    organ = [e for e in findings if e.check is Check.ORGAN_CLEARANCE]
    assert organ and organ[0].surface == "bladder" and organ[0].value < 2.0
    assert shell.first_trip_findings(since=shell.trip_count) == ()


def test_a_new_motion_does_not_inherit_the_last_motion_s_setpoint_velocity() -> None:
    """Seen in the service: a motion ended with its last step moving q1 at 3 mrad/s (a stop
    ramp's last period); the next motion's first setpoint (the arm's own position, velocity
    0) was judged against that velocity: 0.75 rad/s^2 > 0.70, a SOFT trip at cycle 0."""
    shell, q = _shell_at(10.0)
    dt = 0.004
    step = np.array([0.003 * dt, 0, 0, 0, 0])
    shell.begin_motion()
    t, prev = 10.0, None
    for k in range(1, 4):
        t += dt
        shell.on_feedback(measured(q), drive_status(), prev, t, 0.0)
        sp = q + k * step
        dec = shell.on_setpoint(sp, prev, dt, t)
        assert dec.send and not dec.events, dec.events
        prev = sp
    shell.end_motion()
    assert prev is not None
    t += 0.5
    shell.watch_idle(measured(prev), drive_status(), lambda: t)
    shell.begin_motion()
    t += dt
    shell.on_feedback(measured(prev), drive_status(), None, t, 0.0)
    dec = shell.on_setpoint(prev, None, dt, t)  # the first setpoint: hold where it is
    assert dec.send and not [e for e in dec.events if e.severity >= Severity.SOFT], dec.events
    assert shell.monitor.state is MonitorState.NORMAL


def test_the_trip_history_is_bounded_and_numbered_absolutely() -> None:
    """A long-lived service trips and resets many times: the shell keeps the latest
    TRIPS_KEPT trips, and an execution's own first trip is still found by its number."""
    from service.safety_shell import TRIPS_KEPT

    shell, q = _shell_at(10.0)
    t = 10.0
    since = []
    for _ in range(TRIPS_KEPT + 40):
        since.append(shell.trip_count)
        t += 0.004
        shell.on_feedback(measured(q), drive_status(), None, t, 0.050)  # HARD: 50 ms late
        assert shell.monitor.latched
        t += 0.5
        assert shell.reset(measured(q), drive_status(), t).ok
    assert len(shell.trips) <= TRIPS_KEPT and shell.trips_dropped > 0
    assert shell.trip_count == shell.trips_dropped + len(shell.trips)
    last = shell.first_trip(since[-1])
    assert last is not None and last is shell.trips[-1]
    assert shell.first_trip(shell.trip_count) is None  # none after the last
    # a number dropped long ago: the first kept trip after it (the startup latch is gone)
    assert shell.trips[0].check.value == "deadline"
    assert shell.first_trip(0) is shell.trips[0]


@pytest.mark.parametrize("rate_hz", [50.0, 250.0, 500.0])
def test_a_following_error_trips_after_three_periods_at_any_rate(rate_hz: float) -> None:
    """0x6066's host mirror counts in periods (at least 12 ms): at 50 Hz a fixed 12 ms would
    trip HARD on the second sample beyond the window, one period after the first."""
    period_s = 1.0 / rate_hz
    limits = timing_limits(period_s, 20.0)
    assert limits.following_error_timeout_s == pytest.approx(max(3 * period_s, 0.012))
    scene, kin = world("bladder")
    q = np.asarray(kin.ik_one(np.asarray(scene.spec.default_start_mm)))
    shell = SafetyShell(kin, scene, limits, t_s=10.0)
    assert shell.reset(measured(q), drive_status(), 10.0).ok
    commanded = q + np.array([0.0, 0.0, 0.0, 0.03, 0.0])  # 0.03 rad past q4's 0.02 window
    t_s, checks = 10.0, 0
    while True:
        t_s += period_s
        checks += 1
        dec = shell.on_feedback(measured(q, t_s), drive_status(), commanded, t_s, 0.0)
        hard = [e for e in dec.events if e.severity is Severity.HARD]
        if hard:
            break
        assert checks < 20, dec.reason
    assert hard[0].check is Check.FOLLOWING_ERROR and hard[0].joint == 3
    # the first check starts the timer; the trip comes once it has lasted the timeout
    assert (checks - 1) * period_s == pytest.approx(
        math.ceil(limits.following_error_timeout_s / period_s - 1e-9) * period_s
    )
    assert checks - 1 >= 3
