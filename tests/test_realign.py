"""Realignment after a stop broke the pivot constraint: the planned move (planning.realign)
and its safety preflight (safety.realign), on configurations knocked off the pivot the way a
quick stop does (each joint stopped a little off the path)."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planning.realign import DONE_MM, RealignStatus, plan_realignment, realignment_targets
from planning.robot import load_robot
from safety.config import SafetyLimits
from safety.events import Check, Severity
from safety.realign import RISE_TOLERANCE_MM, preflight_realignment, realignment_limits
from tests.test_safety_common import LIMITS, as_fake, pose_near_organ, world

HARD = Severity.HARD
ROBOT = load_robot()
SCENES = ("bladder", "cholecystectomy")
PROPS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@functools.cache
def start_pose(name: str) -> np.ndarray:
    scene, kin = world(name)
    return np.asarray(kin.ik_one(np.asarray(scene.spec.default_start_mm)))


def knocked(name: str, dq: tuple[float, ...]) -> np.ndarray:
    return start_pose(name) + np.asarray(dq)


# a quick stop leaves each joint up to about 0.02 rad from where the path would have been
JOINT_KNOCK = st.tuples(*(st.floats(-0.02, 0.02) for _ in range(5)))


@PROPS
@given(name=st.sampled_from(SCENES), dq=JOINT_KNOCK)
def test_a_realignment_ends_on_the_pivot_never_making_it_worse(
    name: str, dq: tuple[float, ...]
) -> None:
    scene, kin = world(name)
    q0 = knocked(name, dq)
    e0 = float(kin.pivot_error_mm(q0[None])[0])
    plan = plan_realignment(q0, kin, ROBOT)
    if e0 <= DONE_MM:
        assert plan.status is RealignStatus.NOT_NEEDED
        return
    assert plan.ok, plan.reason
    traj = plan.trajectory
    assert traj is not None and traj.ok
    np.testing.assert_array_equal(traj.q_rad[0], q0)  # starts exactly where the arm is
    pe = kin.pivot_error_mm(traj.q_rad)
    assert pe[0] == pytest.approx(e0) and plan.pivot_error_start_mm == pytest.approx(e0)
    assert pe[-1] < 1e-6  # on the constraint: q4, q5 = f(q), g(q)
    assert np.max(pe - np.minimum.accumulate(pe)) <= RISE_TOLERANCE_MM
    assert np.all(traj.qd_rad_s[[0, -1]] == 0.0)  # rest to rest
    assert traj.limit_ratios is not None and max(traj.limit_ratios.qd) <= 1.0 + 1e-6
    tips = kin.forward5(traj.q_rad)[0]
    shift = np.linalg.norm(tips - tips[0], axis=1).max()
    assert shift == pytest.approx(plan.tip_shift_max_mm)
    # its preflight under the normal limits (widened only for the pivot) passes
    report, run_limits = preflight_realignment(traj, kin, scene, LIMITS, q0, 0.0)
    if e0 <= LIMITS.realign_pivot_error_max_mm:
        assert run_limits is not None
        assert run_limits.pivot_error_hard_mm >= e0
        blocking = [e for e in report.blocking() if e.check is not Check.ORGAN_CLEARANCE]
        assert not blocking, report.reason


def test_the_tip_stays_where_it_is_when_it_can() -> None:
    _, kin = world("bladder")
    q0 = knocked("bladder", (0.0, 0.0, 0.0, 0.012, -0.01))
    plan = plan_realignment(q0, kin, ROBOT)
    assert plan.ok and plan.strategy == "keep_tip", plan.reason
    tip0 = kin.forward5(q0[None])[0][0]
    tip_end = kin.forward5(plan.trajectory.q_rad[-1:])[0][0]  # type: ignore[union-attr]
    np.testing.assert_allclose(tip_end, tip0, atol=1e-6)
    # and the wrist-only target would have swung the tip further
    wrist = realignment_targets(kin, q0)["wrist_only"]
    assert isinstance(wrist, np.ndarray)
    assert np.linalg.norm(kin.forward5(wrist[None])[0][0] - tip0) > plan.tip_shift_max_mm
    assert "keep_tip: pivot error" in plan.reason and " mm -> 0 in " in plan.reason


def test_an_aligned_arm_needs_no_move_and_bad_input_is_a_value() -> None:
    _, kin = world("bladder")
    assert plan_realignment(start_pose("bladder"), kin, ROBOT).status is RealignStatus.NOT_NEEDED
    bad = plan_realignment([0.1, np.nan, 0.0, 0.0, 0.0], kin, ROBOT)
    assert bad.status is RealignStatus.INVALID_INPUT and "not finite" in bad.reason
    short = plan_realignment([0.1, 0.2], kin, ROBOT)
    assert short.status is RealignStatus.INVALID_INPUT and "5 joint angles" in short.reason


def test_no_target_inside_the_joint_limits_is_a_reason_not_a_move() -> None:
    _, kin = world("bladder")
    q0 = start_pose("bladder").copy()
    q0[4] = ROBOT.q_max_rad[4] + 0.3  # q5 far past its range: neither target fits the limits
    q0[1] = ROBOT.q_min_rad[1] - 0.5
    plan = plan_realignment(q0, kin, ROBOT)
    assert plan.status is RealignStatus.NO_TARGET, plan.reason
    assert "keep_tip:" in plan.reason and "wrist_only:" in plan.reason


def test_realignment_limits_widen_only_the_pivot() -> None:
    lim = realignment_limits(LIMITS, 4.2)
    assert lim.pivot_error_hard_mm == pytest.approx(4.2 + LIMITS.realign_pivot_slack_mm)
    assert lim.pivot_error_warning_mm == lim.pivot_error_hard_mm
    same = {k: v for k, v in lim.model_dump().items() if not k.startswith("pivot_error")}
    assert same == {k: v for k, v in LIMITS.model_dump().items() if not k.startswith("pivot_error")}
    assert realignment_limits(LIMITS, 0.5).pivot_error_hard_mm == LIMITS.pivot_error_hard_mm
    top = LIMITS.realign_pivot_error_max_mm  # at the maximum the envelope passes it: still valid
    assert (
        realignment_limits(LIMITS, top).pivot_error_hard_mm == top + LIMITS.realign_pivot_slack_mm
    )
    with pytest.raises(ValueError, match="re-dock"):
        realignment_limits(LIMITS, LIMITS.realign_pivot_error_max_mm + 0.1)
    with pytest.raises(ValueError, match="pivot_error_start_mm"):
        realignment_limits(LIMITS, float("nan"))
    with pytest.raises(ValueError, match="realign_pivot_error_max_mm"):
        SafetyLimits(realign_pivot_error_max_mm=1.0)


def _real_move(name: str = "bladder") -> tuple[np.ndarray, object]:
    _, kin = world(name)
    q0 = knocked(name, (0.001, -0.001, 0.001, 0.012, -0.01))
    plan = plan_realignment(q0, kin, ROBOT)
    assert plan.ok, plan.reason
    return q0, plan.trajectory


def test_preflight_refuses_a_move_that_makes_the_pivot_worse() -> None:
    scene, kin = world("bladder")
    _q0, traj = _real_move()
    fake = as_fake(traj)
    reversed_q = fake.q_rad[::-1].copy()  # from aligned to off-pivot: the pivot gets worse
    bad = dataclasses.replace(fake, q_rad=reversed_q)
    report, _ = preflight_realignment(bad, kin, scene, LIMITS, reversed_q[0], 1.0)
    assert not report.ok
    ev = report.events[0]
    assert ev.check is Check.PIVOT_ERROR and ev.severity is HARD
    assert "makes the pivot worse" in report.reason and ev.t_s > 1.0


def test_preflight_refuses_a_move_that_ends_off_the_pivot() -> None:
    scene, kin = world("bladder")
    q0, traj = _real_move()
    fake = as_fake(traj)
    k = fake.q_rad.shape[0] // 2
    half = np.vstack([fake.q_rad[:k], np.repeat(fake.q_rad[k - 1 : k], fake.q_rad.shape[0] - k, 0)])
    bad = dataclasses.replace(fake, q_rad=half)
    report, _ = preflight_realignment(bad, kin, scene, LIMITS, q0, 0.0)
    assert not report.ok
    assert any("realignment ends with pivot error" in e.reason for e in report.events)


def test_preflight_refuses_beyond_the_realignment_maximum_and_a_bad_measurement() -> None:
    scene, kin = world("bladder")
    q0, traj = _real_move()
    tight = SafetyLimits(realign_pivot_error_max_mm=2.5)
    e0 = float(kin.pivot_error_mm(q0[None])[0])
    assert e0 > 2.5
    report, run_limits = preflight_realignment(traj, kin, scene, tight, q0, 0.0)  # type: ignore[arg-type]
    assert not report.ok and run_limits is None
    ev = report.events[0]
    assert (ev.check, ev.severity, ev.limit) == (Check.PIVOT_ERROR, HARD, 2.5)
    assert "withdraw and re-dock" in report.reason
    report, run_limits = preflight_realignment(
        traj, kin, scene, LIMITS, [0.0, np.nan, 0, 0, 0], 0.0
    )  # type: ignore[arg-type]
    assert not report.ok and run_limits is None and report.events[0].check is Check.NON_FINITE


def test_preflight_still_checks_the_organs() -> None:
    """A realignment near the bladder is checked for clearance as any motion is: the tip
    pushed into the hard band is refused, whatever the pivot."""
    scene, kin = world("bladder")
    q_near = pose_near_organ("bladder", "bladder", 1.0)  # inside the 2 mm hard limit
    q0 = q_near + np.array([0.0, 0.0, 0.0, 0.01, -0.01])
    plan = plan_realignment(q0, kin, ROBOT)
    assert plan.ok, plan.reason
    report, _ = preflight_realignment(plan.trajectory, kin, scene, LIMITS, q0, 0.0)  # type: ignore[arg-type]
    assert not report.ok
    assert any(e.check is Check.ORGAN_CLEARANCE and e.severity is HARD for e in report.events)
