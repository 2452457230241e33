"""Shared builders for the safety tests (imported by the other ``test_safety_*`` modules).

Real planned and timed trajectories of the paper's scenes, measured states and drive
statuses built from the drivers' own result types, and a trajectory stand-in for broken
variants. The few tests here check the builders themselves.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from drivers.base import (
    DriveHealth,
    DriveStatus,
    EmcyRecord,
    FeedbackStatus,
    MeasuredState,
    NodeStatus,
)
from drivers.cia402 import Cia402State, NmtState
from planning.kinematics import SaroaKinematics
from planning.robot import load_robot
from planning.scene import AnalyticScene, load_builtin_scene
from safety.config import SafetyLimits

FloatArray = NDArray[np.float64]
DT = 0.004
LIMITS = SafetyLimits()


@dataclass(frozen=True)
class FakeTrajectory:
    """The fields the safety checks read from ``planning.timing.Trajectory``."""

    t_s: FloatArray
    q_rad: FloatArray
    qd_rad_s: FloatArray
    qdd_rad_s2: FloatArray
    control_period_s: float = DT
    limits_used: tuple[Any, ...] = ()

    def with_q(self, q: FloatArray) -> FakeTrajectory:
        return replace(self, q_rad=q)


@dataclass(frozen=True)
class Limit:
    q_min_rad: float
    q_max_rad: float
    qd_max_rad_s: float
    qdd_max_rad_s2: float


def as_fake(traj: Any) -> FakeTrajectory:
    """A copy (arrays copied) of any trajectory-like value."""
    return FakeTrajectory(
        np.array(traj.t_s, dtype=np.float64),
        np.array(traj.q_rad, dtype=np.float64),
        np.array(traj.qd_rad_s, dtype=np.float64),
        np.array(traj.qdd_rad_s2, dtype=np.float64),
        float(traj.control_period_s),
        tuple(getattr(traj, "limits_used", ()) or ()),
    )


@functools.cache
def world(name: str) -> tuple[AnalyticScene, SaroaKinematics]:
    scene = load_builtin_scene(name)
    return scene, SaroaKinematics(load_robot(), scene.setup)


@functools.cache
def planned_path(name: str) -> FloatArray:
    """The joint planner's path (M, 5) between the scene's default start and goal."""
    from planning.planner import make_planner

    scene, kin = world(name)
    plan = make_planner("joint", kin, scene).plan(
        np.asarray(scene.spec.default_start_mm), np.asarray(scene.spec.default_goal_mm)
    )
    assert plan.ok, plan.reason
    return np.asarray(plan.q_rad)


def _uniform_timing(q_path: FloatArray, kin: SaroaKinematics) -> FakeTrajectory:
    """Fallback when ``planning.timing`` is unavailable: a quintic rest-to-rest time law."""
    from scipy.interpolate import CubicSpline

    seg = np.linalg.norm(np.diff(q_path, axis=0), axis=1)
    sigma = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], np.diff(sigma) > 1e-12])
    spline = CubicSpline(sigma[keep] / sigma[-1], q_path[keep])
    d1, d2 = spline.derivative(1), spline.derivative(2)
    grid = np.linspace(0.0, 1.0, 2001)
    v1 = np.max(np.abs(d1(grid)) / kin.robot.qd_max_rad_s)
    a2 = np.max(np.abs(d2(grid)) / kin.robot.qdd_max_rad_s2)
    a1 = np.max(np.abs(d1(grid)) / kin.robot.qdd_max_rad_s2)
    # quintic s(tau): peak s' = 1.875 / T, peak |s''| = 5.77 / T^2
    duration = 1.2 * max(1.875 * v1, math.sqrt(5.77 * (a1 + a2)), 1.0)
    duration = math.ceil(duration / DT) * DT
    t = np.arange(round(duration / DT) + 1) * DT
    tau = t / duration
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration
    sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration**2
    q = spline(s)
    qd = d1(s) * sd[:, None]
    qdd = d2(s) * (sd**2)[:, None] + d1(s) * sdd[:, None]
    return FakeTrajectory(t, q, qd, qdd, DT)


@functools.cache
def timed(name: str) -> FakeTrajectory:
    """The planned path timed by ``planning.timing`` (or the fallback), as a frozen copy."""
    _, kin = world(name)
    q_path = planned_path(name)
    try:
        from planning.timing import time_parameterize

        traj = time_parameterize(q_path, kin.robot, kin, control_period_s=DT)
        if traj.ok:
            return as_fake(traj)
    except Exception:  # the timing layer is written concurrently; fall back in tests only
        pass
    return _uniform_timing(q_path, kin)


# --------------------------------------------------------------------------- drives


def node(node_id: int, **kw: Any) -> NodeStatus:
    base: dict[str, Any] = {
        "node_id": node_id,
        "nmt_state": NmtState.OPERATIONAL,
        "heartbeat_age_s": 0.02,
        "heartbeat_lost": False,
        "feedback_age_s": 0.002,
        "feedback_stale": False,
        "statusword": 0x0237,
        "cia402_state": Cia402State.OPERATION_ENABLED,
        "following_error": False,
        "fault": False,
        "emcy_active": False,
    }
    base.update(kw)
    return NodeStatus(**base)


def drive_status(
    t_s: float = 1.0,
    *,
    nodes: tuple[NodeStatus, ...] | None = None,
    emcy: tuple[EmcyRecord, ...] = (),
    **kw: Any,
) -> DriveStatus:
    ns = nodes if nodes is not None else tuple(node(i + 1) for i in range(5))
    fault = any(n.fault or n.heartbeat_lost or n.emcy_active for n in ns)
    base: dict[str, Any] = {
        "status": DriveHealth.FAULT if fault else DriveHealth.OK,
        "reason": "fault" if fault else "all drives operational",
        "t_s": t_s,
        "nodes": ns,
        "emcy": emcy,
    }
    base.update(kw)
    return DriveStatus(**base)


def measured(
    q_rad: Any,
    t_s: float = 1.0,
    *,
    qd_rad_s: Any = None,
    age_s: Any = None,
    status: FeedbackStatus = FeedbackStatus.OK,
    qd_known: bool = True,
) -> MeasuredState:
    q = np.asarray(q_rad, dtype=np.float64)
    return MeasuredState(
        status=status,
        reason="ok" if status is FeedbackStatus.OK else str(status.value),
        t_s=t_s,
        q_rad=q,
        qd_rad_s=np.zeros(5) if qd_rad_s is None else np.asarray(qd_rad_s, dtype=np.float64),
        qd_known=qd_known,
        statusword=(0x0237,) * 5,
        cia402_state=(Cia402State.OPERATION_ENABLED,) * 5,
        age_s=np.full(5, 0.002) if age_s is None else np.asarray(age_s, dtype=np.float64),
    )


@dataclass
class Pose:
    """A configuration and where its tip is."""

    q_rad: FloatArray
    tip_mm: FloatArray = field(default_factory=lambda: np.zeros(3))


def v3(x: Any) -> tuple[float, float, float]:
    """A point as a tuple of three floats (the scalar geometry's form)."""
    a = np.asarray(x, dtype=np.float64).ravel()
    return (float(a[0]), float(a[1]), float(a[2]))


def pose_for_tip(kin: SaroaKinematics, tip_mm: Any) -> FloatArray:
    """Five-joint configuration (pivot-consistent) putting the tip at ``tip_mm``."""
    return np.asarray(kin.ik_one(np.asarray(tip_mm, dtype=np.float64)))


def pose_near_organ(name: str, organ: str, clearance_mm: float) -> FloatArray:
    """A reachable pivot-consistent configuration whose tip-and-shaft clearance to ``organ``
    is ``clearance_mm`` (to 1e-6 mm by the scene's own ``clearance_mm``).

    Tries rays from the port towards points of the organ; along a ray that enters a convex
    organ the shaft's nearest point is its tip, so the clearance falls monotonically with
    depth and bisection finds the depth.
    """
    scene, kin = world(name)
    prim = next(p for p in scene.primitives if p.name == organ)
    port = scene.port_mm
    rng = np.random.default_rng(7)
    targets = prim.center_mm + 0.5 * prim.radii_mm * rng.uniform(-1, 1, (400, 3))
    for target in targets:
        direction = (target - port) / np.linalg.norm(target - port)
        lo, hi = 10.0, float(np.linalg.norm(target - port))
        for _ in range(80):
            mid = 0.5 * (lo + hi)
            c = float(scene.clearance_mm((port + mid * direction)[None])[organ][0])
            lo, hi = (mid, hi) if c > clearance_mm else (lo, mid)
        res = kin.ik((port + lo * direction)[None])
        if res.ok[0]:
            return np.asarray(res.q5d_rad[0])
    raise AssertionError(f"no reachable pose {clearance_mm} mm from {organ} in {name}")


# --------------------------------------------------------------------------- self-checks


def test_timed_trajectories_are_real_and_clean() -> None:
    for name in ("bladder", "cholecystectomy"):
        traj = timed(name)
        assert traj.q_rad.shape[1] == 5
        assert traj.t_s.size > 500
        assert np.allclose(np.diff(traj.t_s), DT)
        assert np.all(np.abs(traj.qd_rad_s[[0, -1]]) <= 1e-9)


@pytest.mark.parametrize(("name", "organ"), [("bladder", "bladder"), ("cholecystectomy", "liver")])
def test_pose_near_organ_has_the_clearance_asked_for(name: str, organ: str) -> None:
    scene, kin = world(name)
    q = pose_near_organ(name, organ, 3.0)
    tip, _, _ = kin.forward5(q)
    assert scene.clearance_mm(tip)[organ][0] == pytest.approx(3.0, abs=1e-4)
    assert kin.pivot_error_mm(q)[0] < 1e-6
