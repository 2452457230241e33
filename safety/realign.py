"""The safety side of a realignment: the limits it runs under and its preflight. Pure.

A realignment (:mod:`planning.realign`) starts where a quick stop left the arm, with the
forceps axis off the trocar port by more than the hard pivot limit, so a normal preflight
or per-cycle check would refuse it at its first sample. It runs instead under
:func:`realignment_limits`: every limit as usual, except the pivot error's, which is the
starting error plus ``realign_pivot_slack_mm`` (so a realignment that makes the pivot worse
trips HARD at once). :func:`preflight_realignment` is :func:`safety.checks.preflight` under
those limits, plus three checks of its own, each HARD (``Check.PIVOT_ERROR``):

* the starting error is at most ``realign_pivot_error_max_mm`` (beyond it the instrument
  must be withdrawn and re-docked by hand);
* the pivot error never rises above its running minimum (by more than
  :data:`RISE_TOLERANCE_MM`);
* the move ends with the pivot error at most the normal ``pivot_error_warning_mm``.

The tip and shaft clearances are checked as always (the shaft's less the pivot error).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from planning.kinematics import SaroaKinematics
from safety.checks import PreflightReport, TrajectoryLike, preflight
from safety.config import SafetyLimits
from safety.events import Check, SafetyEvent, Severity
from safety.geometry import SceneLike

RISE_TOLERANCE_MM = 0.01
"""The pivot error may not rise above its running minimum along a realignment by more than
this, mm (about what one encoder count of a wrist joint moves the axis at the port)."""


def realignment_limits(limits: SafetyLimits, pivot_error_start_mm: float) -> SafetyLimits:
    """``limits`` with the pivot limit (hard and warning) widened to the starting error
    ``pivot_error_start_mm`` (mm) plus ``realign_pivot_slack_mm``, never below the normal
    hard limit. Raises ``ValueError`` when the starting error is not finite or is beyond
    ``realign_pivot_error_max_mm``."""
    e0 = float(pivot_error_start_mm)
    if not math.isfinite(e0) or e0 < 0.0:
        raise ValueError(f"pivot_error_start_mm = {pivot_error_start_mm!r} mm must be >= 0")
    if e0 > limits.realign_pivot_error_max_mm:
        raise ValueError(
            f"pivot error {e0:.3f} mm > realignment maximum "
            f"{limits.realign_pivot_error_max_mm:.3f} mm: withdraw and re-dock the instrument"
        )
    envelope = max(limits.pivot_error_hard_mm, e0 + limits.realign_pivot_slack_mm)
    return SafetyLimits.model_validate(
        {
            **limits.model_dump(),
            "pivot_error_hard_mm": envelope,
            "pivot_error_warning_mm": envelope,
            # (the envelope may pass the maximum by the slack: keep the limits consistent)
            "realign_pivot_error_max_mm": max(limits.realign_pivot_error_max_mm, envelope),
        }
    )


def preflight_realignment(
    traj: TrajectoryLike,
    kin: SaroaKinematics,
    scene: SceneLike,
    limits: SafetyLimits,
    measured_q_rad: ArrayLike,
    t0_s: float,
) -> tuple[PreflightReport, SafetyLimits | None]:
    """Check a realignment trajectory before it runs.

    ``traj``: the timed move (``q_rad`` (K, 5) rad at ``control_period_s``), starting at the
    measured configuration ``measured_q_rad`` ((5,) rad). ``limits``: the normal limits.
    ``t0_s``: the clock time it would start, s. Returns the report and the limits to stream
    it under (None when the move is refused before any trajectory check could run).
    """
    q_meas = np.asarray(measured_q_rad, dtype=np.float64).reshape(-1)
    if q_meas.shape != (5,) or not np.all(np.isfinite(q_meas)):
        ev = SafetyEvent(
            Check.NON_FINITE,
            Severity.HARD,
            math.nan,
            0.0,
            "rad",
            t0_s,
            f"measured configuration {q_meas.tolist()} is not 5 finite joint angles",
            source="preflight",
        )
        return PreflightReport(False, (ev,), reason=ev.reason), None
    e0 = float(kin.pivot_error_mm(q_meas[None, :])[0])
    try:
        run_limits = realignment_limits(limits, e0)
    except ValueError as exc:
        ev = SafetyEvent(
            Check.PIVOT_ERROR,
            Severity.HARD,
            e0,
            limits.realign_pivot_error_max_mm,
            "mm",
            t0_s,
            str(exc),
            source="preflight",
        )
        return PreflightReport(False, (ev,), reason=ev.reason), None
    report = preflight(traj, kin, scene, run_limits, q_meas, t0_s)
    q = np.asarray(traj.q_rad, dtype=np.float64)
    extra: list[SafetyEvent] = []
    if q.ndim == 2 and q.shape[0] >= 1 and q.shape[1] == 5 and np.all(np.isfinite(q)):
        t = t0_s + np.asarray(traj.t_s, dtype=np.float64)
        pe = kin.pivot_error_mm(q)
        best = np.minimum.accumulate(pe)
        rise = pe - best
        if float(rise.max()) > RISE_TOLERANCE_MM:
            k = int(np.argmax(rise))
            extra.append(
                SafetyEvent(
                    Check.PIVOT_ERROR,
                    Severity.HARD,
                    float(pe[k]),
                    float(best[k]) + RISE_TOLERANCE_MM,
                    "mm",
                    float(t[k]),
                    f"realignment makes the pivot worse: {best[k]:.4f} -> {pe[k]:.4f} mm "
                    f"at t={t[k]:.3f} s",
                    source="preflight",
                )
            )
        if float(pe[-1]) > limits.pivot_error_warning_mm:
            extra.append(
                SafetyEvent(
                    Check.PIVOT_ERROR,
                    Severity.HARD,
                    float(pe[-1]),
                    limits.pivot_error_warning_mm,
                    "mm",
                    float(t[-1]),
                    f"realignment ends with pivot error {pe[-1]:.3f} mm > "
                    f"{limits.pivot_error_warning_mm:.3f} mm",
                    source="preflight",
                )
            )
    if not extra:
        return report, run_limits
    events = (*extra, *report.events)
    return replace(report, ok=False, events=events, reason=extra[0].reason), run_limits
