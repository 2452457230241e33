"""Joining timed trajectories: a convergence onto the pivot constraint, then the planned move.

A quick stop brakes each drive on its own ramp, so the arm can rest with the forceps axis a
fraction of a millimetre off the trocar port. A plan runs on the pivot constraint, and from a
wrist off it the first setpoint would jump onto it in one cycle. Instead of refusing the move
(and asking the operator for ``recover``), the service prefixes it with the realignment move
(:func:`planning.realign.plan_realignment`: the error only ever falls) and joins the two
rest-to-rest trajectories here; the whole is preflighted like any trajectory. Errors above
:data:`ABSORB_PIVOT_MM` are not absorbed: ``recover`` is the explicit step for those.

Pure: no clock, no I/O.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planning.timing import LimitRatios, TimingStatus, Trajectory

ABSORB_PIVOT_MM = 1.0
"""The largest pivot error the start of a move absorbs, mm (the monitor's pivot warning: a
convergence from below it never reaches the warning band). Above it: ``recover``."""

JOIN_TOLERANCE_RAD = 1e-6
"""The second trajectory must start where the first ends, within this, every joint."""


def join(first: Trajectory, second: Trajectory) -> Trajectory:
    """``first`` then ``second``, both rest to rest at the same control period, as one
    trajectory; ``second`` must start where ``first`` ends. The limits are ``second``'s (the
    planned move's, at its scalings: the convergence, timed at a quarter of the limits, is
    within them), the ratios the larger of the two. Raises ``ValueError`` naming the
    mismatch."""
    if not (first.ok and second.ok):
        raise ValueError(f"join: both must be timed ({first.reason!r}, {second.reason!r})")
    if abs(first.control_period_s - second.control_period_s) > 1e-12:
        raise ValueError(
            f"join: control periods differ: {first.control_period_s} s and "
            f"{second.control_period_s} s"
        )
    gap = float(np.max(np.abs(first.q_rad[-1] - second.q_rad[0])))
    if gap > JOIN_TOLERANCE_RAD:
        raise ValueError(f"join: the second starts {gap:.2e} rad from the first's end")
    dt = first.control_period_s
    q = np.vstack([first.q_rad, second.q_rad[1:]])
    qd = np.vstack([first.qd_rad_s, second.qd_rad_s[1:]])
    qdd = np.vstack([first.qdd_rad_s2[:-1], np.zeros((1, 5)), second.qdd_rad_s2[1:]])
    qdd[first.q_rad.shape[0] - 1] = second.qdd_rad_s2[0]
    k = q.shape[0]
    ratios = second.limit_ratios
    if first.limit_ratios is not None and second.limit_ratios is not None:
        a, b = first.limit_ratios, second.limit_ratios
        changes: dict[str, Any] = {
            f.name: _larger(getattr(a, f.name), getattr(b, f.name))
            for f in dataclasses.fields(LimitRatios)
        }
        ratios = dataclasses.replace(b, **changes)
    return Trajectory(
        status=TimingStatus.SUCCESS,
        reason=f"{first.reason}; then {second.reason}",
        control_period_s=dt,
        limits_used=second.limits_used,
        tip_speed_max_mm_s=second.tip_speed_max_mm_s,
        t_s=np.arange(k, dtype=np.float64) * dt,
        q_rad=q,
        qd_rad_s=qd,
        qdd_rad_s2=qdd,
        duration_s=(k - 1) * dt,
        limit_ratios=ratios,
        attempts=first.attempts + second.attempts,
    )


def _larger(a: object, b: object) -> object:
    """The larger of two ratios (floats, or per-joint tuples: element by element)."""
    if isinstance(a, tuple) and isinstance(b, tuple) and len(a) == len(b):
        return tuple(_larger(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, (int, float)) and isinstance(b, (int, float)):
        return max(a, b)
    return b
