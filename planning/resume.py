"""Resuming a paused motion: the rest of the trajectory's own path, re-timed from rest.

A pause is the controlled stop of :mod:`safety.stop_ramp`: the path parameter (trajectory
time ``tau``) decelerates to rest, so the arm stops *on the planned path*, at
``q(tau_pause)``, with the pivot constraint held. Resuming must continue along the same
path, not re-plan: the surgeon approved that path, and a new roadmap query could choose
another homotopy class around an organ. So the remainder is

1. the pause point ``q_from_rad`` (the ramp's last setpoint, on the path), then every
   trajectory sample after ``tau_pause`` up to the goal, thinned by chord length to at most
   ``max_points`` (the planner's own paths have a few hundred; at the control rate the
   trajectory has thousands, which would only make the spline and TOPPRA's knot constraints
   slower, not the path better);
2. timed by :func:`planning.timing.time_parameterize` at the motion's own scalings and tip
   speed: rest to rest with smooth end ramps, verified at the control period (the same
   contract as the first timing).

Pure: arrays in, a :class:`ResumePlan` out (never None). Whether the remainder may run is
the safety preflight's call, against the measured state, as for any trajectory.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from planning.kinematics import FloatArray, SaroaKinematics
from planning.robot import RobotDescription
from planning.timing import MIN_LENGTH_RAD, TimingStatus, Trajectory, time_parameterize

MAX_POINTS = 300
"""At most this many samples of the remaining path go to the timing (plus its two ends)."""


class ResumeStatus(enum.Enum):
    """Outcome of :func:`plan_resume`."""

    READY = "ready"
    """A timed remainder from the pause point to the goal."""
    AT_GOAL = "at_goal"
    """Nothing left: the pause point is the goal (within ``MIN_LENGTH_RAD``)."""
    INVALID_INPUT = "invalid_input"
    TIMING_FAILED = "timing_failed"


@dataclass(frozen=True)
class ResumePlan:
    """``trajectory`` on READY (its first sample is ``q_from_rad``, its last the goal);
    ``path_q_rad`` (M, 5) rad, the samples that were timed; ``reason`` always."""

    status: ResumeStatus
    reason: str
    trajectory: Trajectory | None = None
    path_q_rad: FloatArray | None = None

    @property
    def ok(self) -> bool:
        return self.status is ResumeStatus.READY


def remaining_path(
    t_s: ArrayLike,
    q_rad: ArrayLike,
    tau_s: float,
    q_from_rad: ArrayLike,
    *,
    max_points: int = MAX_POINTS,
) -> FloatArray:
    """The path left after trajectory time ``tau_s``, starting at ``q_from_rad``.

    ``t_s`` (K,) s increasing and ``q_rad`` (K, 5) rad: the trajectory's samples;
    ``tau_s`` in ``[t_s[0], t_s[-1]]``: where on it the arm stopped; ``q_from_rad`` (5,)
    rad: the arm's position there. Returns (M, 5) rad: ``q_from_rad``, then the samples
    after ``tau_s`` thinned to one per ``L / max_points`` of chord length (``L`` the
    remainder's length), the last (the goal) always kept. Raises ``ValueError`` naming the
    quantity for shapes, non-finite values or a ``tau_s`` outside the trajectory.
    """
    t = np.asarray(t_s, dtype=np.float64)
    q = np.asarray(q_rad, dtype=np.float64)
    q0 = np.asarray(q_from_rad, dtype=np.float64)
    if t.ndim != 1 or t.size < 2 or q.shape != (t.size, 5):
        raise ValueError(f"trajectory t_s {t.shape} and q_rad {q.shape} must be (K >= 2,), (K, 5)")
    if q0.shape != (5,) or not np.all(np.isfinite(q0)):
        raise ValueError(f"q_from_rad {q0} must be 5 finite joint angles")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
        raise ValueError("trajectory samples contain NaN or inf")
    if not (math.isfinite(tau_s) and t[0] - 1e-9 <= tau_s <= t[-1] + 1e-9):
        raise ValueError(f"tau_s = {tau_s} s outside the trajectory [{t[0]}, {t[-1]}] s")
    if int(max_points) < 2:
        raise ValueError(f"max_points = {max_points} must be >= 2")
    rest = q[t > tau_s + 1e-9]
    pts = np.vstack([q0[None, :], rest])
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    length = float(cum[-1])
    if rest.shape[0] <= max_points or length == 0.0:
        return pts
    bins = np.floor(cum / (length / max_points)).astype(np.int64)
    keep = np.flatnonzero(np.diff(bins, prepend=-1) > 0)  # the first sample of each bin
    keep = np.union1d(keep, [0, pts.shape[0] - 1])
    return np.asarray(pts[keep])


def plan_resume(
    traj: Trajectory,
    tau_s: float,
    q_from_rad: ArrayLike,
    robot: RobotDescription,
    kin: SaroaKinematics,
    *,
    velocity_scaling: float,
    acceleration_scaling: float,
    tip_speed_max_mm_s: float,
    max_points: int = MAX_POINTS,
) -> ResumePlan:
    """The remainder of ``traj`` from ``tau_s`` (see the module docstring), timed.

    ``traj``: the paused trajectory (SUCCESS); ``tau_s``: the trajectory time at which its
    pause ramp came to rest (``StopRamp.tau_s[-1]``); ``q_from_rad`` (5,) rad: that ramp's
    last setpoint. The scalings and tip speed are the motion's own (``PlanRequest``). The
    timing uses ``traj.control_period_s``.
    """
    if not traj.ok:
        return ResumePlan(ResumeStatus.INVALID_INPUT, f"the paused trajectory is {traj.status}")
    try:
        path = remaining_path(traj.t_s, traj.q_rad, tau_s, q_from_rad, max_points=max_points)
    except ValueError as exc:
        return ResumePlan(ResumeStatus.INVALID_INPUT, str(exc))
    length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    if length < MIN_LENGTH_RAD:
        return ResumePlan(
            ResumeStatus.AT_GOAL,
            f"paused {length:.2e} rad from the goal: nothing left to move",
            path_q_rad=path,
        )
    try:
        timed = time_parameterize(
            path,
            robot,
            kin,
            control_period_s=traj.control_period_s,
            velocity_scaling=velocity_scaling,
            acceleration_scaling=acceleration_scaling,
            tip_speed_max_mm_s=tip_speed_max_mm_s,
        )
    except ValueError as exc:
        return ResumePlan(ResumeStatus.INVALID_INPUT, str(exc), path_q_rad=path)
    if timed.status is TimingStatus.PATH_TOO_SHORT:
        return ResumePlan(ResumeStatus.AT_GOAL, timed.reason, path_q_rad=path)
    if not timed.ok:
        return ResumePlan(
            ResumeStatus.TIMING_FAILED,
            f"timing the remaining {length:.3f} rad: {timed.reason}",
            path_q_rad=path,
        )
    return ResumePlan(
        ResumeStatus.READY,
        f"{length:.3f} rad of the path left, {timed.duration_s:.2f} s from rest",
        timed,
        path,
    )
