"""Realignment: bring the forceps axis back through the trocar port after a stop broke the
pivot constraint.

A CiA 402 quick stop brakes each drive on its own ramp (0x6085 quick stop deceleration), not
along the planned path, so the arm stops with the wrist angles ``q4, q5`` off the paper's
pivot constraint ``q4 = f(q), q5 = g(q)``: the forceps axis misses the port by the pivot
error and the shaft loads the incision. Reset refuses while that error is over its hard
limit; this module plans the move that clears it. It is pure: joints in, a timed
trajectory out.

Two targets on the pivot constraint are tried:

* ``keep_tip``: ``K^-1(x)`` of the measured tip ``x`` (the tip stays where it is, every
  joint moves a little);
* ``wrist_only``: ``(q1, q2, q3, f(q), g(q))`` (the arm holds, the wrist turns the shaft about
  the wrist point ``j5``; the tip swings by about the pivot error times the forceps length
  over the wrist-to-port distance).

The straight joint-space path to each is timed by :func:`planning.timing.time_parameterize`
(TOPPRA, verified at the control period, rest to rest with smooth end ramps) at the
requested scaling; a candidate whose pivot error would rise along the way is dropped, and of
the others the one whose tip strays least from the measured tip is chosen.
Whether the move may run is the safety preflight's call
(:func:`safety.checks.preflight_realignment`): every check of a normal trajectory, with the
pivot limit widened to the starting error, the pivot error never rising along the move and
ending under the normal warning level.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from planning.kinematics import Branch, FloatArray, IKStatus, SaroaKinematics
from planning.robot import RobotDescription
from planning.timing import (
    CONTROL_PERIOD_S,
    TIP_SPEED_MAX_MM_S,
    Trajectory,
    time_parameterize,
)

REALIGN_SCALING = 0.25
"""Default velocity and acceleration scaling of a realignment: a quarter of the limits (a
recovery move near tissue, watched by staff; dVRK and MoveIt jog at similar fractions)."""
PATH_SAMPLES = 41
"""Samples of the straight joint-space path handed to the timing (its tip is checked at each)."""
RISE_MAX_MM = 0.005
"""A candidate whose pivot error rises above its running minimum by more than this is
dropped, mm (the safety preflight allows 0.01 mm, a tip-side encoder count)."""
DONE_MM = 0.05
"""A pivot error at or under this is already aligned, mm (far under the 1 mm warning)."""


class RealignStatus(enum.Enum):
    """Outcome of :func:`plan_realignment`."""

    OK = "ok"
    NOT_NEEDED = "not_needed"
    INVALID_INPUT = "invalid_input"
    NO_TARGET = "no_target"


@dataclass(frozen=True)
class RealignPlan:
    """A realignment move, or why there is none.

    ``strategy``: ``"keep_tip"`` or ``"wrist_only"`` (see the module docstring), ``""`` when
    there is no move. ``pivot_error_start_mm``: the measured configuration's pivot error, mm.
    ``target_q_rad``: (5,) rad, the configuration on the pivot constraint the move ends at.
    ``tip_shift_max_mm``: the largest distance of the move's tip from the measured tip, over
    the trajectory's samples, mm (patient frame). ``trajectory``: the timed move at the
    control period (empty unless OK). ``reason``: one line.
    """

    status: RealignStatus
    reason: str
    pivot_error_start_mm: float = math.nan
    strategy: str = ""
    target_q_rad: FloatArray | None = None
    tip_shift_max_mm: float = math.nan
    trajectory: Trajectory | None = None

    @property
    def ok(self) -> bool:
        """True when there is a move to run."""
        return self.status is RealignStatus.OK


def realignment_targets(
    kin: SaroaKinematics, q_measured_rad: FloatArray
) -> dict[str, FloatArray | str]:
    """The two candidate targets on the pivot constraint for a measured (5,) rad
    configuration: ``{"keep_tip": (5,) or the reason it has none, "wrist_only": ...}``."""
    q = np.asarray(q_measured_rad, dtype=np.float64)
    out: dict[str, FloatArray | str] = {}
    tip = kin.forward5(q[None, :])[0]
    res = kin.ik(tip, Branch.NEGATIVE)
    code = IKStatus(int(res.status[0]))
    if code is IKStatus.OK:
        out["keep_tip"] = np.asarray(res.q5d_rad[0])
    else:
        out["keep_tip"] = f"the measured tip has no aligned configuration ({code.name})"
    wrist = kin.full_config(q[None, :3])[0]
    if bool(kin.within_limits(wrist[None, :])[0]):
        out["wrist_only"] = wrist
    else:
        out["wrist_only"] = f"q4, q5 = f(q), g(q) is out of range: {kin.limit_violation(wrist)}"
    return out


def plan_realignment(
    q_measured_rad: ArrayLike,
    kin: SaroaKinematics,
    robot: RobotDescription,
    *,
    control_period_s: float = CONTROL_PERIOD_S,
    velocity_scaling: float = REALIGN_SCALING,
    acceleration_scaling: float = REALIGN_SCALING,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
) -> RealignPlan:
    """Plan the move from the measured configuration ``q_measured_rad`` ((5,) rad, at rest)
    back onto the pivot constraint. Never raises for the configuration; parameters out of
    range raise ``ValueError`` as :func:`~planning.timing.time_parameterize` does."""
    try:
        q0 = np.array(q_measured_rad, dtype=np.float64).reshape(5)
    except (TypeError, ValueError):
        return RealignPlan(
            RealignStatus.INVALID_INPUT,
            f"measured configuration must be 5 joint angles in rad, got {q_measured_rad!r}",
        )
    if not np.all(np.isfinite(q0)):
        return RealignPlan(
            RealignStatus.INVALID_INPUT, f"measured configuration {q0.tolist()} is not finite"
        )
    e0 = float(kin.pivot_error_mm(q0[None, :])[0])
    if e0 <= DONE_MM:
        return RealignPlan(
            RealignStatus.NOT_NEEDED,
            f"pivot error {e0:.3f} mm <= {DONE_MM} mm: already aligned",
            pivot_error_start_mm=e0,
        )
    tip0 = kin.forward5(q0[None, :])[0][0]
    s = np.linspace(0.0, 1.0, PATH_SAMPLES)[:, None]
    best: RealignPlan | None = None
    why: list[str] = []
    for name, target in realignment_targets(kin, q0).items():
        if isinstance(target, str):
            why.append(f"{name}: {target}")
            continue
        traj = time_parameterize(
            q0 + s * (target - q0),
            robot,
            kin,
            control_period_s=control_period_s,
            velocity_scaling=velocity_scaling,
            acceleration_scaling=acceleration_scaling,
            tip_speed_max_mm_s=tip_speed_max_mm_s,
        )
        if not traj.ok:
            why.append(f"{name}: timing failed: {traj.reason}")
            continue
        pe = kin.pivot_error_mm(traj.q_rad)
        rise = float(np.max(pe - np.minimum.accumulate(pe)))
        if rise > RISE_MAX_MM:
            why.append(f"{name}: the pivot error would rise by {rise:.3f} mm along the move")
            continue
        tips = kin.forward5(traj.q_rad)[0]
        shift = float(np.max(np.linalg.norm(tips - tip0, axis=1)))
        if best is None or shift < best.tip_shift_max_mm:
            best = RealignPlan(
                RealignStatus.OK,
                f"{name}: pivot error {e0:.3f} mm -> 0 in {traj.duration_s:.2f} s, tip moves "
                f"at most {shift:.2f} mm",
                pivot_error_start_mm=e0,
                strategy=name,
                target_q_rad=np.asarray(target),
                tip_shift_max_mm=shift,
                trajectory=traj,
            )
    if best is not None:
        return best
    return RealignPlan(
        RealignStatus.NO_TARGET,
        f"no realignment from pivot error {e0:.3f} mm: " + "; ".join(why),
        pivot_error_start_mm=e0,
    )
