"""Preflight on real planned and timed trajectories of the paper's scenes, and on deliberately
broken copies: each is rejected with the precise reason (check, joint or organ, value,
limit, time)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from safety.checks import PreflightReport, preflight
from safety.config import SafetyLimits
from safety.events import Check, SafetyEvent, Severity
from tests.test_safety_common import (
    LIMITS,
    FakeTrajectory,
    Limit,
    pose_near_organ,
    timed,
    world,
)

HARD, SOFT, WARNING = Severity.HARD, Severity.SOFT, Severity.WARNING
SCENES = ("bladder", "cholecystectomy")
ORGAN = {"bladder": "bladder", "cholecystectomy": "liver"}


def _run(
    name: str,
    traj: FakeTrajectory,
    limits: SafetyLimits = LIMITS,
    *,
    measured: np.ndarray | None = None,
    t0: float = 0.0,
) -> PreflightReport:
    scene, kin = world(name)
    start = traj.q_rad[0] if measured is None else measured
    return preflight(traj, kin, scene, limits, start, t0)


def _single(report: PreflightReport, check: Check, *, surface: str | None = None) -> SafetyEvent:
    found = report.find(check, surface=surface)
    assert len(found) == 1, report.events
    return found[0]


# --------------------------------------------------------------------------- real trajectories


@pytest.mark.parametrize("name", SCENES)
def test_planned_and_timed_trajectory_passes(name: str) -> None:
    traj = timed(name)
    report = _run(name, traj)
    assert report.ok, report.reason
    assert not report.blocking()
    assert report.n_samples == traj.t_s.size
    assert report.reason.startswith(f"ok: {traj.t_s.size} samples; min clearance")
    w = report.worst
    assert w[Check.PIVOT_ERROR].value < 1e-4  # by construction (closed-form pivot)
    assert w[Check.ORGAN_CLEARANCE].value > LIMITS.organ_clearance_warning_mm
    assert w[Check.ORGAN_CLEARANCE].surface in world(name)[0].surface_names
    assert w[Check.TIP_SPEED].value <= LIMITS.tip_speed_max_mm_s * (1 + LIMITS.rate_tolerance)
    for check in (Check.JOINT_VELOCITY, Check.JOINT_ACCELERATION):
        assert w[check].value <= w[check].limit * (1 + LIMITS.rate_tolerance)
    assert w[Check.START_STATE].value == 0.0


def test_the_timing_layers_own_trajectory_object_is_accepted() -> None:
    timing = pytest.importorskip("planning.timing")
    from tests.test_safety_common import planned_path

    scene, kin = world("bladder")
    traj = timing.time_parameterize(planned_path("bladder"), kin.robot, kin)
    if not traj.ok:
        pytest.skip(f"timing layer: {traj.reason}")
    report = preflight(traj, kin, scene, LIMITS, traj.q_rad[0], 100.0)
    assert report.ok, report.reason
    assert report.worst[Check.TIP_SPEED].t_s >= 100.0  # t0_s offsets the reported times


@pytest.mark.parametrize("name", SCENES)
def test_min_clearance_is_the_scenes_own_to_tolerance(name: str) -> None:
    scene, kin = world(name)
    traj = timed(name)
    report = _run(name, traj)
    tips, _, _ = kin.forward5(traj.q_rad)
    best = min(v.min() for v in scene.clearance_mm(tips).values())
    worst = report.worst[Check.ORGAN_CLEARANCE]
    assert best - 1e-6 <= worst.value <= best + 0.05 + 0.1 * (best - 2.0)


# --------------------------------------------------------------------------- broken copies


@pytest.mark.parametrize("name", SCENES)
def test_one_sample_moved_into_the_organ_is_rejected_at_that_sample(name: str) -> None:
    traj = timed(name)
    organ = ORGAN[name]
    k = traj.t_s.size // 2
    q = traj.q_rad.copy()
    q[k] = pose_near_organ(name, organ, -3.0)
    report = _run(name, traj.with_q(q))
    assert not report.ok
    ev = _single(report, Check.ORGAN_CLEARANCE, surface=organ)
    assert ev.severity is HARD
    assert ev.value == pytest.approx(-3.0, abs=1e-3)
    assert ev.limit == LIMITS.organ_clearance_hard_mm
    assert ev.t_s == pytest.approx(traj.t_s[k])
    assert ev.units == "mm"
    # the one-line reason names the organ first (harm before timing)
    assert report.reason.startswith(
        f"organ clearance to {organ} -3.00 mm < 2.00 mm at t={traj.t_s[k]:.3f} s"
    )
    # the jump also shows as velocities implied by the positions
    assert report.find(Check.JOINT_VELOCITY)


def test_one_joint_over_its_limit_is_rejected_naming_the_joint() -> None:
    traj = timed("bladder")
    _, kin = world("bladder")
    k = 700
    q = traj.q_rad.copy()
    q[k, 1] = kin.q_max_rad[1] + 0.02
    report = _run("bladder", traj.with_q(q))
    assert not report.ok
    ev = _single(report, Check.JOINT_POSITION)
    assert (ev.joint, ev.severity, ev.t_s) == (1, HARD, pytest.approx(traj.t_s[k]))
    assert ev.value == pytest.approx(kin.q_max_rad[1] + 0.02)
    assert ev.limit == pytest.approx(kin.q_max_rad[1])
    assert f"q2 = {kin.q_max_rad[1] + 0.02:.4f} rad" in ev.reason
    assert "> max 1.5708 rad (90.00 deg)" in ev.reason


@pytest.mark.parametrize("array", ["q_rad", "qd_rad_s", "qdd_rad_s2", "t_s"])
def test_a_nan_is_rejected_first_naming_the_array_and_sample(array: str) -> None:
    traj = timed("bladder")
    k = 1234
    arr = getattr(traj, array).copy()
    if arr.ndim == 2:
        arr[k, 2] = math.nan
    else:
        arr[k] = math.nan
    broken = dataclasses.replace(traj, **{array: arr})
    report = _run("bladder", broken)
    assert not report.ok
    ev = report.blocking()[0]
    assert ev.check is Check.NON_FINITE and ev.severity is HARD
    assert f"{array}[{k}" in ev.reason
    assert report.reason.startswith(ev.reason)
    if arr.ndim == 2:
        assert ev.joint == 2 and ev.t_s == pytest.approx(traj.t_s[k])


def test_a_pivot_drift_on_q5_is_rejected_with_its_worst_sample() -> None:
    traj = timed("bladder")
    _, kin = world("bladder")
    q = traj.q_rad.copy()
    q[:, 4] += np.linspace(0.0, 0.01, q.shape[0])  # slow drift: 10 mrad over the move
    report = _run("bladder", traj.with_q(q))
    pe = kin.pivot_error_mm(q)
    assert pe.max() > 2.0
    assert not report.ok
    hard = [e for e in report.find(Check.PIVOT_ERROR) if e.severity is HARD]
    warn = [e for e in report.find(Check.PIVOT_ERROR) if e.severity is WARNING]
    assert len(hard) == 1 and len(warn) == 1
    i = int(np.argmax(pe))
    assert hard[0].value == pytest.approx(pe[i]) and hard[0].limit == 2.0
    assert hard[0].t_s == pytest.approx(traj.t_s[i])
    first_over = int(np.flatnonzero(pe > 2.0)[0])
    assert f"{np.count_nonzero(pe > 2.0)} samples, t={traj.t_s[first_over]:.3f}" in hard[0].reason
    assert report.reason.startswith("pivot error")
    # a slow drift moves nothing fast: no rate finding
    assert not report.find(Check.JOINT_VELOCITY) and not report.find(Check.JOINT_ACCELERATION)


def test_start_away_from_the_measured_state_is_rejected_per_joint() -> None:
    traj = timed("bladder")
    measured = traj.q_rad[0] + np.array([0.0, 0.02, 0.0, -0.005, 0.0])
    report = _run("bladder", traj, measured=measured)
    assert not report.ok
    ev = _single(report, Check.START_STATE)
    assert (ev.joint, ev.value, ev.limit) == (1, pytest.approx(-0.02), 0.01)


def test_not_ending_at_rest_is_rejected() -> None:
    traj = timed("bladder")
    qd = traj.qd_rad_s.copy()
    qd[-1, 3] = 0.1
    report = _run("bladder", dataclasses.replace(traj, qd_rad_s=qd))
    ev = _single(report, Check.END_STATE)
    assert (ev.joint, ev.value, ev.t_s) == (3, 0.1, pytest.approx(traj.t_s[-1]))


def test_planned_velocity_over_the_limit_is_rejected() -> None:
    traj = timed("bladder")
    _, kin = world("bladder")
    qd = traj.qd_rad_s * 2.0
    report = _run("bladder", dataclasses.replace(traj, qd_rad_s=qd))
    ratio = np.abs(qd).max(axis=0) / kin.robot.qd_max_rad_s
    over = {j for j in range(5) if ratio[j] > 1 + LIMITS.rate_tolerance}
    got = {e.joint for e in report.find(Check.JOINT_VELOCITY) if "planned" in e.reason}
    assert got == over and over
    for e in report.find(Check.JOINT_VELOCITY):
        assert e.limit == pytest.approx(kin.robot.qd_max_rad_s[e.joint])  # type: ignore[index]


def test_limits_used_tighten_the_checks() -> None:
    traj = timed("bladder")
    _, kin = world("bladder")
    r = kin.robot
    half = tuple(
        Limit(r.q_min_rad[j], r.q_max_rad[j], r.qd_max_rad_s[j] / 2, r.qdd_max_rad_s2[j])
        for j in range(5)
    )
    report = _run("bladder", dataclasses.replace(traj, limits_used=half))
    ratio = np.abs(traj.qd_rad_s).max(axis=0) / (r.qd_max_rad_s / 2)
    assert {e.joint for e in report.find(Check.JOINT_VELOCITY) if "planned" in e.reason} == {
        j for j in range(5) if ratio[j] > 1 + LIMITS.rate_tolerance
    }


def test_limits_used_above_the_robots_are_a_format_error() -> None:
    traj = timed("bladder")
    _, kin = world("bladder")
    r = kin.robot
    loose = tuple(
        Limit(r.q_min_rad[j], r.q_max_rad[j], r.qd_max_rad_s[j] * 2, r.qdd_max_rad_s2[j])
        for j in range(5)
    )
    report = _run("bladder", dataclasses.replace(traj, limits_used=loose))
    assert not report.ok
    reasons = [e.reason for e in report.find(Check.TRAJECTORY_FORMAT)]
    assert (
        len(reasons) == 5 and "limits_used q1 qd_max 0.6981 exceeds the robot's 0.3491" in reasons
    )


def test_tip_speed_over_a_lower_limit_is_soft_and_blocks() -> None:
    traj = timed("bladder")
    report = _run("bladder", traj, SafetyLimits(tip_speed_max_mm_s=10.0))
    assert not report.ok
    ev = _single(report, Check.TIP_SPEED)
    assert ev.severity is SOFT and ev.limit == 10.0
    assert ev.value == pytest.approx(report.worst[Check.TIP_SPEED].value)


def test_warnings_alone_do_not_block() -> None:
    traj = timed("bladder")
    report = _run("bladder", traj, SafetyLimits(organ_clearance_warning_mm=30.0))
    assert report.ok
    ev = _single(report, Check.ORGAN_CLEARANCE, surface="bladder")
    assert ev.severity is WARNING and ev.limit == 30.0
    assert "warning" in report.reason


def test_irregular_sample_times_are_a_format_error() -> None:
    traj = timed("bladder")
    t = traj.t_s.copy()
    t[500:] += 0.001
    report = _run("bladder", dataclasses.replace(traj, t_s=t))
    ev = _single(report, Check.TRAJECTORY_FORMAT)
    assert ev.t_s == pytest.approx(t[500]) and ev.value == pytest.approx(0.005)


def _fake(
    k: int, q_cols: int = 5, qd_rows: int | None = None, period: float = 0.004
) -> FakeTrajectory:
    rows = k if qd_rows is None else qd_rows
    return FakeTrajectory(
        np.zeros(k), np.zeros((k, q_cols)), np.zeros((rows, 5)), np.zeros((k, 5)), period
    )


@pytest.mark.parametrize(
    ("broken", "message"),
    [
        (_fake(0), "no samples"),
        (_fake(3, q_cols=4), "q_rad shape"),
        (_fake(3, qd_rows=2), "qd_rad_s"),
        (_fake(1, period=-1.0), "control_period_s"),
        (object(), "not a trajectory"),
    ],
)
def test_malformed_input_is_a_report_not_an_exception(broken: object, message: str) -> None:
    scene, kin = world("bladder")
    report = preflight(broken, kin, scene, LIMITS, np.zeros(5), 0.0)  # type: ignore[arg-type]
    assert not report.ok and message in report.reason
    assert report.events[0].check is Check.TRAJECTORY_FORMAT


def test_times_are_offset_by_t0() -> None:
    traj = timed("bladder")
    q = traj.q_rad.copy()
    q[100, 2] = math.nan
    report = _run("bladder", traj.with_q(q), t0=1000.0)
    assert report.blocking()[0].t_s == pytest.approx(1000.0 + traj.t_s[100])


INSIDE = {d: pose_near_organ("bladder", "bladder", d) for d in (-1.0, 0.5, 1.9)}


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(frac=st.floats(0.0, 1.0), depth=st.sampled_from(sorted(INSIDE)))
def test_any_sample_moved_within_the_hard_limit_of_the_bladder_is_rejected(
    frac: float, depth: float
) -> None:
    traj = timed("bladder")
    k = round(frac * (traj.t_s.size - 1))
    q = traj.q_rad.copy()
    q[k] = INSIDE[depth]
    report = _run("bladder", traj.with_q(q), measured=q[0])
    ev = _single(report, Check.ORGAN_CLEARANCE, surface="bladder")
    assert ev.severity is HARD and ev.t_s == pytest.approx(traj.t_s[k])
    assert ev.value == pytest.approx(depth, abs=1e-6)
    assert not report.ok


def test_a_single_sample_trajectory_at_the_measured_state_passes() -> None:
    traj = timed("bladder")
    one = FakeTrajectory(np.zeros(1), traj.q_rad[:1].copy(), np.zeros((1, 5)), np.zeros((1, 5)))
    report = _run("bladder", one)
    assert report.ok, report.reason
    assert report.n_samples == 1 and Check.TIP_SPEED not in report.worst
