"""The servo (CRTK ``servo_cr``) in the control process: its arithmetic (rate and
acceleration limited, on the pivot constraint, never tripping the monitor for rate by
itself), the servo stepped cycle by cycle through the real safety monitor (the deadman, a
cancel, an estop, a target across an organ), and the commands of the in-process control
(refusals, a live deadman)."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safety import checks
from safety.config import SafetyLimits
from service.control.interface import (
    SERVO_LIMIT_FRACTION,
    SERVO_TARGET_MAX_MM,
    ControlConfig,
    EventKind,
    MonitorSpec,
    Outcome,
    ResultCode,
    ServoSpec,
)
from service.control.local import InProcessArmControl
from service.control.servo import (
    ConstraintMap,
    ServoExecution,
    ServoState,
    check_target,
    full_config,
    servo_caps,
    servo_step,
    stop_rows,
)
from service.safety_shell import SafetyShell, timing_limits
from service.streamer import KIND_RAMP, KIND_TRAJECTORY
from tests.test_safety_common import drive_status, measured, pose_near_organ, world
from tests.test_streamer import FakeDriver

SCENE, KIN = world("bladder")
ROBOT = KIN.robot
CMAP = ConstraintMap(KIN)
PERIOD_S = 0.004
LIMITS = timing_limits(PERIOD_S, 20.0)
Q_HOME = np.asarray(KIN.ik_one(np.asarray(SCENE.spec.default_start_mm)), dtype=np.float64)
TIP_HOME = KIN.tip_mm(Q_HOME[None, :3])[0]
CAPS = servo_caps(ServoSpec("s", Q_HOME, ROBOT.qd_max_rad_s, ROBOT.qdd_max_rad_s2), ROBOT, 20.0)


def q_at(tip_mm: np.ndarray) -> np.ndarray:
    return np.asarray(KIN.ik_one(np.asarray(tip_mm, dtype=np.float64)), dtype=np.float64)


def v3(a: Any) -> tuple[float, float, float]:
    return (float(a[0]), float(a[1]), float(a[2]))


def assert_within_the_monitor(q: np.ndarray, limits: SafetyLimits, dt: float) -> None:
    """Every step of ``q`` (K, 5), as the monitor checks a setpoint against the previous
    one: no finding at all (rate, acceleration, tip speed, pivot, clearance, limits)."""
    prev_qd = None
    for k in range(1, q.shape[0]):
        ev = checks.check_setpoint(
            q[k], q[k - 1], dt, KIN, SCENE, limits, 1.0 + k * dt, prev_qd_rad_s=prev_qd
        )
        assert not [e for e in ev if e.severity >= 1], (k, [e.reason for e in ev])
        prev_qd = (q[k] - q[k - 1]) / dt


# ---------------------------------------------------------------------------- arithmetic
def test_the_scalar_constraint_map_is_the_kinematics() -> None:
    rng = np.random.default_rng(3)
    q = Q_HOME[:3] + rng.uniform(-0.3, 0.3, (200, 3))
    want = full_config(KIN, q)
    tips = KIN.tip_mm(q)
    for k in range(q.shape[0]):
        q4, q5, tip = CMAP(*v3(q[k]))
        assert abs(q4 - want[k, 3]) < 1e-12 and abs(q5 - want[k, 4]) < 1e-12
        assert math.dist(tip, tips[k]) < 1e-9


def run_servo(
    q0: np.ndarray, targets: list[tuple[int, np.ndarray]], cycles: int, dt: float = PERIOD_S
) -> tuple[np.ndarray, ServoState]:
    """The setpoints (cycles + 1, 5) from rest at ``q0``, the target changing at the cycles
    given, and the last state."""
    state = ServoState.at_rest(CMAP, v3(q0))
    out = [state.q5d]
    plan = dict(targets)
    tgt = v3(plan[0][:3])
    for k in range(cycles):
        if k in plan:
            tgt = v3(plan[k][:3])
        state = servo_step(CMAP, state, tgt, CAPS, dt)
        out.append(state.q5d)
    return np.asarray(out), state


def test_a_servo_reaches_a_fixed_target_exactly_without_overshoot() -> None:
    goal = q_at(TIP_HOME + np.array([0.0, 10.0, -4.0]))
    q, _ = run_servo(Q_HOME, [(0, goal)], 800)
    assert np.max(np.abs(q[-1] - goal)) < 1e-12
    tips = KIN.tip_mm(q[:, :3])
    dist = np.linalg.norm(tips - tips[-1], axis=1)
    assert np.all(np.diff(dist) <= 1e-9), "the tip never moves away from the goal"
    speed = np.linalg.norm(np.diff(tips, axis=0), axis=1) / PERIOD_S
    # at the servo's cap (95 % of the 20 mm/s limit) for most of the way
    assert 0.9 * CAPS.tip_mm_s < float(np.max(speed)) <= CAPS.tip_mm_s * 1.002
    assert_within_the_monitor(q, LIMITS, PERIOD_S)


@settings(max_examples=12, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.integers(1, 15)
        ),
        min_size=1,
        max_size=5,
    )
)
def test_any_stream_of_targets_stays_within_every_rate_limit_the_monitor_checks(
    moves: list[tuple[float, float, float, int]],
) -> None:
    """Targets jumping about (reversals, sideways turns) at any pace: every step passes the
    monitor's setpoint check, on the constraint, at 250 and 500 Hz."""
    for dt in (0.004, 0.002):
        plan: list[tuple[int, np.ndarray]] = []
        k = 0
        for dx, dy, dz, hold in moves:
            plan.append((k, q_at(TIP_HOME + np.array([dx, dy, dz]))))
            k += hold * int(0.02 / dt)
        q, _ = run_servo(Q_HOME, plan, k + 10, dt)
        assert_within_the_monitor(q, timing_limits(dt, 20.0), dt)


def test_the_stop_decelerates_to_rest_within_the_limits() -> None:
    goal = q_at(TIP_HOME + np.array([0.0, 15.0, 0.0]))
    q, state = run_servo(Q_HOME, [(0, goal)], 150)  # at full speed by now
    rows = stop_rows(CMAP, state, CAPS, PERIOD_S)
    # no slower than q1..q3's own caps allow (the wrist's may bind first)
    fastest = max(abs(v) / a for v, a in zip(state.v3, CAPS.qdd3_rad_s2, strict=True))
    assert rows.shape[0] > 1 and rows.shape[0] * PERIOD_S >= fastest - PERIOD_S
    assert rows.shape[0] * PERIOD_S < 2.0 * fastest + PERIOD_S
    all_q = np.vstack([q, rows])
    assert_within_the_monitor(all_q, LIMITS, PERIOD_S)
    assert np.all(np.abs(rows[-1] - rows[-2]) < 1e-15), "ends at rest"
    assert np.max(np.abs(full_config(KIN, rows[:, :3]) - rows)) == 0.0
    at_rest = stop_rows(CMAP, ServoState.at_rest(CMAP, v3(rows[-1])), CAPS, PERIOD_S)
    assert at_rest.shape == (1, 5) and np.allclose(at_rest[0], rows[-1])


def test_targets_are_checked_for_shape_limits_the_constraint_and_distance() -> None:
    ok = q_at(TIP_HOME + np.array([0.0, 5.0, 0.0]))
    assert check_target(CMAP, ROBOT, v3(Q_HOME), ok).q3_rad is not None
    far = q_at(TIP_HOME + np.array([0.0, SERVO_TARGET_MAX_MM + 1.0, 0.0]))
    r = check_target(CMAP, ROBOT, v3(Q_HOME), far)
    assert r.q3_rad is None and r.code is ResultCode.START_MISMATCH
    assert f"> {SERVO_TARGET_MAX_MM} mm" in r.reason
    off = ok.copy()
    off[4] += 0.05
    r = check_target(CMAP, ROBOT, v3(Q_HOME), off)
    assert r.code is ResultCode.BAD_INPUT and "off the pivot constraint" in r.reason
    nan = ok.copy()
    nan[1] = np.nan
    assert check_target(CMAP, ROBOT, v3(Q_HOME), nan).code is ResultCode.BAD_INPUT
    out = ok.copy()
    out[1] = -0.05  # q2's limit is 0
    r = check_target(CMAP, ROBOT, v3(out), out)
    assert r.code is ResultCode.BAD_INPUT and "outside the joint limits" in r.reason
    assert check_target(CMAP, ROBOT, v3(Q_HOME), ok[:3]).code is ResultCode.BAD_INPUT


# ---------------------------------------------------------------------------- stepped
class ServoDriver(FakeDriver):
    """The streamer tests' fake (the arm where the last setpoint put it, one cycle later),
    with healthy drives."""

    def drive_status(self) -> Any:
        return drive_status()


def stepped(
    q0: np.ndarray = Q_HOME, target: np.ndarray | None = None, deadman_s: float = 0.1
) -> tuple[ServoExecution, ServoDriver, SafetyShell]:
    drv = ServoDriver()
    drv.q = q0.copy()
    shell = SafetyShell(KIN, SCENE, LIMITS, t_s=10.0)
    assert shell.reset(measured(q0), drive_status(), 10.0).ok
    shell.begin_motion()
    ex = ServoExecution(
        drv,
        shell,
        CMAP,
        segment_id="servo-1",
        q_start3=v3(q0),
        target3=v3(q0 if target is None else target),
        caps=CAPS,
        control_period_s=PERIOD_S,
        deadman_s=deadman_s,
        t_start_s=10.0,
        max_s=60.0,
        settle_timeout_s=0.5,
    )
    return ex, drv, shell


def run(ex: ServoExecution, t0: float, cycles: int, feed: Any = None) -> float:
    """``cycles`` cycles from ``t0``; ``feed(k, t)`` may set targets. Returns the next time."""
    t = t0
    for k in range(cycles):
        if ex.done:
            break
        if feed is not None:
            feed(k, t)
        ex.cycle(t)
        t += PERIOD_S
    return t


def sent_of(drv: ServoDriver) -> np.ndarray:
    return np.asarray(drv.sent)


def test_a_stepped_servo_follows_a_50_hz_stream_then_its_deadman_stops_and_ends_it() -> None:
    ex, drv, shell = stepped()
    last_target: list[float] = [10.0]

    def feed(k: int, t: float) -> None:  # 50 Hz: every 5 cycles at 250 Hz, for 1 s
        if k % 5 == 0 and t < 11.0:
            tip = TIP_HOME + np.array([0.0, 12.0 * (t - 10.0), 0.0])
            assert ex.set_target(v3(q_at(tip)), t)
            last_target[0] = t

    t = run(ex, 10.0, 600, feed)
    assert ex.done and ex.result is not None, ex.phase
    res = ex.result
    assert res.outcome is Outcome.SUCCEEDED, res.reason
    assert "deadman" in res.reason and "no servo_target for" in res.reason
    assert res.trip_cycle is None and shell.first_trip() is None
    lg = res.log
    kinds = lg.kind[: lg.n]
    first_ramp = int(np.flatnonzero(kinds == KIND_RAMP)[0])
    t_ramp = float(lg.t_cycle_s[first_ramp])
    assert 0.1 < t_ramp - last_target[0] <= 0.1 + 1.5 * PERIOD_S  # the deadman, to the cycle
    assert np.all(kinds[:first_ramp] == KIND_TRAJECTORY)
    q = sent_of(drv)
    pivot = KIN.pivot_error_mm(q)
    assert float(np.max(pivot)) < 1e-6, "every setpoint on the constraint"
    assert_within_the_monitor(q, LIMITS, PERIOD_S)
    tip_end = KIN.tip_mm(q[-1:, :3])[0]
    assert 10.0 < tip_end[1] - TIP_HOME[1] < 12.5  # followed the stream, then braked
    assert ex.stop_q_rad is not None and np.allclose(ex.stop_q_rad, q[-1])
    assert t < 10.0 + 600 * PERIOD_S


def test_a_cancel_stops_the_servo_along_its_line_and_ends_it_cancelled() -> None:
    goal = q_at(TIP_HOME + np.array([0.0, 15.0, 0.0]))
    ex, drv, _ = stepped(target=goal)
    t = run(ex, 10.0, 60, lambda k, t: ex.set_target(v3(goal), t))
    ex.cancel("cancelled by request")
    run(ex, t, 400, lambda k, t: ex.set_target(v3(goal), t))
    assert ex.result is not None and ex.result.outcome is Outcome.CANCELLED, ex.result
    assert ex.result.stop_ramp_setpoints > 1
    assert_within_the_monitor(sent_of(drv), LIMITS, PERIOD_S)


def test_a_cancel_during_the_deadman_stop_ends_it_cancelled() -> None:
    goal = q_at(TIP_HOME + np.array([0.0, 15.0, 0.0]))
    ex, _, _ = stepped(target=goal)
    t = run(ex, 10.0, 60, lambda k, t: ex.set_target(v3(goal), t) if t < 10.1 else None)
    t = run(ex, t, 20)  # the deadman has fired: its ramp runs
    assert ex.phase.value == "stop_ramp"
    assert not ex.set_target(v3(goal), t), "a stopping servo takes no target"
    ex.cancel("cancelled by request")
    run(ex, t, 400)
    assert ex.result is not None and ex.result.outcome is Outcome.CANCELLED, ex.result


def test_an_estop_ends_the_servo_at_once_cancelled() -> None:
    goal = q_at(TIP_HOME + np.array([0.0, 15.0, 0.0]))
    ex, drv, _ = stepped(target=goal)
    t = run(ex, 10.0, 60, lambda k, t: ex.set_target(v3(goal), t))
    n = len(drv.sent)
    ex.estop("emergency stop: test")
    run(ex, t, 5)
    assert ex.result is not None and ex.result.outcome is Outcome.CANCELLED
    assert drv.quick_stops == 1 and len(drv.sent) == n, "no setpoint after the estop"


def test_a_target_across_an_organ_is_refused_by_the_monitor_and_never_sent() -> None:
    """The servo heads for a target 3 mm inside the bladder from a pose 8 mm above it: the
    monitor refuses the first setpoint within the hard clearance, the drives are
    quick-stopped, and no setpoint within it ever went out."""
    q_start = pose_near_organ("bladder", "bladder", 8.0)
    q_inside = pose_near_organ("bladder", "bladder", -3.0)
    tip_gap = float(np.linalg.norm(KIN.tip_mm(q_start[None, :3]) - KIN.tip_mm(q_inside[None, :3])))
    assert tip_gap < SERVO_TARGET_MAX_MM
    # the target itself is one the servo may take: only the monitor stops it
    assert check_target(CMAP, ROBOT, v3(q_start), q_inside).q3_rad is not None
    ex, drv, shell = stepped(q0=q_start, target=q_inside)
    run(ex, 10.0, 2000, lambda k, t: ex.set_target(v3(q_inside), t))
    res = ex.result
    assert res is not None and res.outcome is Outcome.STOPPED_BY_SAFETY, res
    trip = shell.first_trip()
    assert trip is not None and trip.check.value == "organ_clearance", trip
    assert drv.quick_stops == 1 and res.rejected_setpoints == 1
    clear = [shell.geometry_mm(row)[1] for row in sent_of(drv)]
    assert min(clear) >= LIMITS.organ_clearance_hard_mm, min(clear)


# ---------------------------------------------------------------------------- commands
@pytest.fixture
def local(tmp_path: Path) -> Any:
    c = InProcessArmControl(
        ControlConfig(
            run_dir=str(tmp_path),
            monitor=MonitorSpec("bladder"),
            interface="virtual",
            q0_rad=tuple(float(v) for v in Q_HOME),
        )
    )
    assert c.start().ok
    try:
        yield c
    finally:
        c.close()


def servo_spec(sid: str, target: np.ndarray, deadman_s: float = 0.1) -> ServoSpec:
    return ServoSpec(sid, target, ROBOT.qd_max_rad_s, ROBOT.qdd_max_rad_s2, deadman_s)


def test_start_servo_is_refused_like_a_segment_and_changes_nothing(local: Any) -> None:
    c = local
    near = q_at(TIP_HOME + np.array([0.0, 2.0, 0.0]))
    r = c.start_servo(servo_spec("sv-0", near))
    assert r.code is ResultCode.LATCHED and "send reset" in r.next_step, r
    assert c.enable().ok and c.reset().ok
    for bad, code, words in (
        (servo_spec("bad id!", near), ResultCode.BAD_INPUT, "segment_id"),
        (servo_spec("sv-1", near, deadman_s=5.0), ResultCode.BAD_INPUT, "deadman_s"),
        (servo_spec("sv-1", near[:3]), ResultCode.BAD_INPUT, "q_target_rad"),
        (
            servo_spec("sv-1", q_at(TIP_HOME + np.array([0.0, 25.0, 0.0]))),
            ResultCode.START_MISMATCH,
            f"> {SERVO_TARGET_MAX_MM} mm",
        ),
    ):
        r = c.start_servo(bad)
        assert r.code is code and words in r.reason, (bad.segment_id, r)
    assert c.status().segment_id is None
    r = c.start_servo(servo_spec("sv-1", near))
    assert r.ok, r
    assert c.start_servo(servo_spec("sv-2", near)).code is ResultCode.BUSY
    assert c.pause("sv-1").code is ResultCode.BAD_INPUT
    assert c.servo_target("sv-x", near).code is ResultCode.NOT_FOUND
    assert c.servo_target("sv-1", near[:3]).code is ResultCode.BAD_INPUT
    far = q_at(TIP_HOME + np.array([0.0, 30.0, 0.0]))
    assert c.servo_target("sv-1", far).code is ResultCode.START_MISMATCH
    ref = c.wait_event(EventKind.SERVO_TARGET_REFUSED, 2.0, segment_id="sv-1")
    assert ref is not None and "target dropped" in ref.reason and "mm" in ref.reason, ref
    ev = c.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="sv-1")
    assert ev is not None and ev.outcome is Outcome.SUCCEEDED and "deadman" in ev.reason, ev
    assert c.servo_target("sv-1", near).code is ResultCode.NOT_FOUND
    assert c.disable().ok
    r = c.start_servo(servo_spec("sv-3", near))
    assert r.code is ResultCode.NOT_ENABLED and "send enable" in r.next_step, r


def test_a_live_servo_moves_the_arm_and_telemetry_names_it(local: Any) -> None:
    c = local
    assert c.enable().ok and c.reset().ok
    goal = q_at(TIP_HOME + np.array([0.0, 3.0, 0.0]))
    assert c.start_servo(servo_spec("sv-live", goal, deadman_s=0.5)).ok
    ev = c.wait_event(EventKind.SEGMENT_ENDED, 10.0, segment_id="sv-live")
    assert ev is not None, "ended"
    # the in-process loop shares this interpreter: a stall may stop it for timing instead
    if ev.outcome is Outcome.SUCCEEDED:
        assert "deadman" in ev.reason
        assert ev.stop_q_rad is not None
        assert np.max(np.abs(c.sim.true_q_rad() - goal)) < 0.005  # type: ignore[union-attr]
    else:
        assert ev.outcome is Outcome.STOPPED_BY_SAFETY
        assert ev.trip is not None and ev.trip["check"] in ("deadline", "feedback_age"), ev.trip
    tel = c.telemetry()
    rows = tel.segment_id == "sv-live"
    assert np.sum(rows) > 10
    sp = tel.setpoint_rad[rows]
    sp = sp[np.all(np.isfinite(sp), axis=1)]
    assert float(np.max(KIN.pivot_error_mm(sp))) < 1e-6
    assert SERVO_LIMIT_FRACTION < 1.0
