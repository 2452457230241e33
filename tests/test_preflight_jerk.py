"""The safety preflight's jerk check (issue 11 §3): a trajectory whose jerk at the control
period exceeds the robot's (or its ``limits_used``) jerk limit is rejected, HARD, naming
the joint, the value, the limit and the time; the jerk-limited timing's trajectories pass."""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from planning.timing import Trajectory, time_parameterize
from safety.checks import PreflightReport, preflight
from safety.events import SEVERITY_TABLE, Check, Severity
from tests.test_safety_common import DT, LIMITS, FakeTrajectory, Limit, as_fake, planned_path, world

SCENES = ("bladder", "cholecystectomy")


@functools.cache
def timed(name: str, jerk_limited: bool = True) -> Trajectory:
    _, kin = world(name)
    traj = time_parameterize(planned_path(name), kin.robot, kin, jerk_limited=jerk_limited)
    assert traj.ok, traj.reason
    return traj


def run(name: str, traj: object) -> PreflightReport:
    scene, kin = world(name)
    return preflight(traj, kin, scene, LIMITS, np.asarray(traj.q_rad)[0], 0.0)  # type: ignore[attr-defined, arg-type]


def jerk_events(rep: PreflightReport, kind: str) -> list[object]:
    return [e for e in rep.find(Check.JOINT_JERK) if kind in e.reason]


@pytest.mark.parametrize("name", SCENES)
def test_the_jerk_limited_trajectory_passes(name: str) -> None:
    rep = run(name, timed(name))
    assert rep.ok, rep.reason
    w = rep.worst[Check.JOINT_JERK]
    assert 0.5 * w.limit < w.value <= w.limit * (1 + LIMITS.rate_tolerance)
    assert SEVERITY_TABLE[Check.JOINT_JERK].startswith("HARD")


def test_toppra_alone_is_rejected_for_its_jerk() -> None:
    """TOPPRA alone steps its acceleration between samples: today's finding, now a HARD
    rejection naming the joint, the value over the limit and when."""
    _, kin = world("bladder")
    rep = run("bladder", timed("bladder", jerk_limited=False))
    assert not rep.ok
    found = rep.find(Check.JOINT_JERK)
    assert found and all(e.severity is Severity.HARD for e in found)
    worst = max(found, key=lambda e: abs(e.value) / e.limit)
    assert abs(worst.value) > 3.0 * worst.limit
    assert worst.limit == pytest.approx(kin.robot.qddd_max_rad_s3[worst.joint])
    assert worst.joint_name in worst.reason and "rad/s^3" in worst.reason and "t=" in worst.reason
    # nothing else is wrong with it: the jerk alone blocks it
    assert {e.check for e in rep.blocking()} == {Check.JOINT_JERK}


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(joint=st.integers(0, 4), where=st.floats(0.05, 0.95), sign=st.sampled_from([-1.0, 1.0]))
def test_one_acceleration_sample_stepped_is_rejected_at_that_joint_and_time(
    joint: int, where: float, sign: float
) -> None:
    """Fault injection: one planned acceleration sample raised by 40 % of the acceleration
    limit (within it, so only the jerk, a step of 0.4 qdd_max in one period, breaks)."""
    base = as_fake(timed("bladder"))
    k = int(where * (base.t_s.size - 1))
    qdd = base.qdd_rad_s2.copy()
    amax = world("bladder")[1].robot.qdd_max_rad_s2[joint]
    qdd[k, joint] = np.clip(qdd[k, joint] + sign * 0.4 * amax, -amax, amax)
    if abs(qdd[k, joint] - base.qdd_rad_s2[k, joint]) < 0.2 * amax:
        qdd[k, joint] = base.qdd_rad_s2[k, joint] - sign * 0.4 * amax
    rep = run("bladder", dataclasses.replace(base, qdd_rad_s2=qdd))
    assert not rep.ok
    ev = jerk_events(rep, "planned jerk")
    assert len(ev) == 1 and ev[0].joint == joint and ev[0].severity is Severity.HARD  # type: ignore[attr-defined]
    assert ev[0].t_s in (pytest.approx(base.t_s[k]), pytest.approx(base.t_s[k + 1]))  # type: ignore[attr-defined]
    assert not rep.find(Check.JOINT_ACCELERATION)


def test_a_position_bump_too_small_for_the_other_checks_is_caught_as_jerk() -> None:
    """3 micro-rad on one sample: implied velocity and acceleration stay within their limits,
    the positions' third difference (3 delta / T^3, about 140 rad/s^3) does not."""
    base = as_fake(timed("cholecystectomy"))
    k = base.t_s.size // 2
    q = base.q_rad.copy()
    q[k, 1] += 3e-6
    rep = run("cholecystectomy", base.with_q(q))
    assert not rep.ok
    ev = jerk_events(rep, "implied by the positions")
    assert len(ev) == 1 and ev[0].joint == 1  # type: ignore[attr-defined]
    assert abs(ev[0].value) > 100.0  # type: ignore[attr-defined]
    assert {e.check for e in rep.blocking()} == {Check.JOINT_JERK}


def test_limits_used_jerk_tightens_and_cannot_loosen() -> None:
    traj = timed("bladder")
    kin = world("bladder")[1]
    fake = as_fake(traj)
    # a jerk limit in limits_used below what the trajectory uses: rejected on that joint
    tight = tuple(
        dataclasses.replace(lim, qddd_max_rad_s3=0.5 * lim.qddd_max_rad_s3) if j == 3 else lim
        for j, lim in enumerate(traj.limits_used)
    )
    rep = run("bladder", dataclasses.replace(fake, limits_used=tight))
    assert not rep.ok and {e.joint for e in rep.find(Check.JOINT_JERK)} == {3}
    # above the robot's: a format error, never a looser check
    loose = tuple(
        dataclasses.replace(lim, qddd_max_rad_s3=10.0 * lim.qddd_max_rad_s3)
        for lim in traj.limits_used
    )
    rep = run("bladder", dataclasses.replace(fake, limits_used=loose))
    assert not rep.ok
    assert any("qddd_max" in e.reason for e in rep.find(Check.TRAJECTORY_FORMAT))
    # limits_used without a jerk field (older producers): the robot's jerk limit applies
    plain = tuple(
        Limit(lim.q_min_rad, lim.q_max_rad, lim.qd_max_rad_s, lim.qdd_max_rad_s2)
        for lim in traj.limits_used
    )
    rep = run("bladder", dataclasses.replace(fake, limits_used=plain))
    assert rep.ok, rep.reason
    assert rep.worst[Check.JOINT_JERK].limit in kin.robot.qddd_max_rad_s3


def test_short_trajectories_have_no_jerk_to_check() -> None:
    q = np.tile(timed("bladder").q_rad[0], (3, 1))
    z = np.zeros((3, 5))
    rep = run("bladder", FakeTrajectory(np.arange(3) * DT, q, z, z))
    assert rep.ok, rep.reason
    assert not rep.find(Check.JOINT_JERK)
