"""Insertion and retraction along the forceps axis: a straight move of the tip along the shaft.

Through a fixed trocar port the forceps axis is the line from the port to the tip. Moving the
tip along that line changes only the insertion depth, never the direction, so in the
star-shaped free space of the scene (FIELD-NOTES: the tip at depth ``d`` along a direction is
free iff ``d < r(direction)``) the whole move is free iff its deepest point is; the shaft
stays on the same line. The path is the inverse kinematics of evenly spaced tip points on the
line, each on the pivot constraint, and must be continuous in joint space (one IK branch).
The caller times it (:func:`planning.timing.time_parameterize`) and preflights it like any
trajectory (:func:`safety.checks.preflight`: limits, pivot, exact clearance of tip and shaft).

Pure: no clock, no I/O. Bad input is a value with a reason, never an exception.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from planning.kinematics import IK_REASONS, IKStatus, SaroaKinematics
from planning.scene import Scene

FloatArray = NDArray[np.float64]

STEP_MM = 0.5
"""Tip spacing of the path's samples along the axis, mm."""

MARGIN_MM = 3.0
"""The deepest tip must stay this far short of the first forbidden surface along the axis
(the planner's validity margin, ``PlannerParams``)."""

MIN_MOVE_MM = 0.05
"""A depth change smaller than this is nothing to do."""

MAX_JOINT_STEP_RAD = 0.05
"""Two neighbouring samples farther apart than this on any joint: the IK changed branch."""

ON_PIVOT_MM = 0.05
"""The start must be on the pivot constraint within this (else: realign first)."""


class InsertionStatus(enum.Enum):
    OK = "ok"
    NOTHING_TO_DO = "nothing_to_do"
    BAD_INPUT = "bad_input"
    OFF_PIVOT = "off_pivot"
    BLOCKED = "blocked"
    """The deepest tip would be inside an organ or beyond the cavity wall (with the margin)."""
    UNREACHABLE = "unreachable"
    """Too shallow, too deep for the forceps, out of the arm's reach, or a joint limit."""


@dataclass(frozen=True, eq=False)
class InsertionPlan:
    """``q_rad`` (N, 5) rad on the pivot constraint and ``tip_mm`` (N, 3) mm patient frame,
    from the start to the new depth; ``depth_start_mm`` / ``depth_goal_mm`` from the port."""

    status: InsertionStatus
    reason: str
    q_rad: FloatArray = field(default_factory=lambda: np.zeros((0, 5)))
    tip_mm: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    depth_start_mm: float = math.nan
    depth_goal_mm: float = math.nan

    @property
    def ok(self) -> bool:
        return self.status is InsertionStatus.OK


def plan_insertion(
    q5d_rad: ArrayLike,
    depth_change_mm: float,
    kin: SaroaKinematics,
    scene: Scene,
    *,
    margin_mm: float = MARGIN_MM,
    step_mm: float = STEP_MM,
) -> InsertionPlan:
    """The straight path that moves the tip ``depth_change_mm`` along the forceps axis
    (positive: deeper; negative: retract) from the configuration ``q5d_rad`` (5,) rad."""
    q0 = np.asarray(q5d_rad, dtype=np.float64).reshape(-1)
    if q0.shape != (5,) or not np.all(np.isfinite(q0)):
        return InsertionPlan(
            InsertionStatus.BAD_INPUT, f"start {q0.tolist()} is not 5 finite joints"
        )
    if not math.isfinite(depth_change_mm):
        return InsertionPlan(
            InsertionStatus.BAD_INPUT, f"depth change {depth_change_mm} mm is not finite"
        )
    if abs(depth_change_mm) < MIN_MOVE_MM:
        return InsertionPlan(
            InsertionStatus.NOTHING_TO_DO,
            f"depth change {depth_change_mm:.3f} mm is under {MIN_MOVE_MM} mm: nothing to do",
        )
    off = float(kin.pivot_error_mm(q0[None, :])[0])
    if off > ON_PIVOT_MM:
        return InsertionPlan(
            InsertionStatus.OFF_PIVOT,
            f"the forceps axis is {off:.3f} mm off the trocar pivot (> {ON_PIVOT_MM} mm): "
            "send recover first",
        )
    tip0 = kin.tip_mm(q0[None, :3])[0]
    port = np.asarray(kin.port_mm, dtype=np.float64)
    axis = tip0 - port
    depth0 = float(np.linalg.norm(axis))
    unit = axis / depth0
    depth1 = depth0 + float(depth_change_mm)
    lo = float(kin.robot.min_insertion_mm)
    if depth1 < lo:
        return InsertionPlan(
            InsertionStatus.UNREACHABLE,
            f"insertion depth {depth1:.1f} mm < the minimum {lo:.1f} mm (the forceps would leave "
            f"the trocar); retract at most {depth0 - lo:.1f} mm",
            depth_start_mm=depth0,
            depth_goal_mm=depth1,
        )
    if depth1 >= kin.forceps_mm:
        return InsertionPlan(
            InsertionStatus.UNREACHABLE,
            f"insertion depth {depth1:.1f} mm >= the forceps length {kin.forceps_mm:.1f} mm",
            depth_start_mm=depth0,
            depth_goal_mm=depth1,
        )
    if depth_change_mm > 0:
        r = float(np.asarray(scene.radial_distance_mm(unit[None, :])).reshape(-1)[0])
        if depth1 > r - margin_mm:
            return InsertionPlan(
                InsertionStatus.BLOCKED,
                f"insertion to depth {depth1:.1f} mm: the first forbidden surface along the "
                f"axis is at {r:.1f} mm (margin {margin_mm:.1f} mm); insert at most "
                f"{max(r - margin_mm - depth0, 0.0):.1f} mm",
                depth_start_mm=depth0,
                depth_goal_mm=depth1,
            )
    n = max(math.ceil(abs(depth_change_mm) / step_mm) + 1, 2)
    depths = np.linspace(depth0, depth1, n)
    tips = port + depths[:, None] * unit
    res = kin.ik(tips)
    bad = np.flatnonzero(res.status != IKStatus.OK)
    if bad.size:
        k = int(bad[0])
        code = IKStatus(int(res.status[k]))
        detail = f"; {kin.limit_violation(res.q5d_rad[k])}" if code == IKStatus.JOINT_LIMIT else ""
        return InsertionPlan(
            InsertionStatus.UNREACHABLE,
            f"at depth {depths[k]:.1f} mm: {IK_REASONS[code]}{detail}",
            depth_start_mm=depth0,
            depth_goal_mm=depth1,
        )
    q = np.asarray(res.q5d_rad, dtype=np.float64)
    q[0] = q0  # the measured start, exactly (IK of its own tip is the same within 1e-9)
    jump = np.max(np.abs(np.diff(q, axis=0)), axis=1)
    if float(np.max(jump)) > MAX_JOINT_STEP_RAD:
        k = int(np.argmax(jump))
        return InsertionPlan(
            InsertionStatus.UNREACHABLE,
            f"the arm would change configuration between depths {depths[k]:.1f} and "
            f"{depths[k + 1]:.1f} mm (a joint step of {jump[k]:.3f} rad)",
            depth_start_mm=depth0,
            depth_goal_mm=depth1,
        )
    verb = "insert" if depth_change_mm > 0 else "retract"
    return InsertionPlan(
        InsertionStatus.OK,
        f"{verb} {abs(depth_change_mm):.1f} mm along the forceps axis (depth {depth0:.1f} -> "
        f"{depth1:.1f} mm)",
        q_rad=q,
        tip_mm=tips,
        depth_start_mm=depth0,
        depth_goal_mm=depth1,
    )
