"""A recording of a simulated operation, made without the service: the recorder driven as the
service's telemetry thread drives it (for the tests, the README's screenshots and trying the
viewer).

The plan and its timing are real: the scene's default move planned in joint space
(``planning.planner``) and timed with TOPPRA (``planning.timing``) at the control rate. The
arm is simulated: each joint follows its setpoint with a first-order lag (``LAG_S``) one
cycle late, as the simulated drives do; an emergency stop at ``stop_at`` (a fraction of the
trajectory's duration) ends the setpoints and brakes each joint on its own CiA 402
quick-stop ramp (0x6085, ``drivers.canopen_driver.CanopenConfig``'s defaults), which leaves
the forceps axis off the port as a real quick stop does. Cycles are handed to
:meth:`OperationRecorder.log_cycles` in batches of ``batch_s`` seconds, including
``POST_STOP_S`` seconds of idle telemetry after the stop, on ``time.monotonic``-style times
from ``started_s``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from planning import cspace
from planning.timing import time_parameterize
from safety.config import SafetyLimits
from safety.geometry import ClearanceModel
from service.planning_job import PlanningContext
from service.recording.arm import arm_poses
from service.recording.recorder import OperationRecorder, RecordingReport

FloatArray = NDArray[np.float64]

__all__ = ["LAG_S", "POST_STOP_S", "SampleOperation", "record_sample_operation"]

LAG_S = 0.006
"""Time constant of the simulated joints' first-order lag behind their setpoints, s."""
POST_STOP_S = 2.0
"""Telemetry recorded after the stop, s (the service keeps feeding the recorder this long)."""
IDLE_PERIOD_S = 0.05
"""Period of the idle telemetry after the segment ended, s."""
QUICK_STOP_DECEL_RAD_S2 = (1.4, 1.4, 1.4, 2.1, 2.1)
"""Each drive's quick-stop deceleration (0x6085), rad/s^2: ``CanopenConfig``'s default."""

KIND_NONE, KIND_TRAJECTORY, KIND_IDLE = 0, 1, 4


@dataclass(frozen=True)
class SampleOperation:
    """What :func:`record_sample_operation` recorded.

    ``path`` and ``report`` of the recording; ``t_s`` (N,) the cycles' times (the
    recorder's clock, ``started_s`` + op time); ``kind`` (N,); ``setpoint_rad`` and
    ``measured_rad`` (N, 5); ``pivot_error_mm`` (N,); ``n_trajectory`` cycles of the
    trajectory sent before the stop; ``stop_t_s`` when the stop came (None: ran to the
    end); ``end_t_s`` when the segment ended (the arm at rest); ``duration_s`` of the timed
    trajectory; ``started_s``.
    """

    path: Path
    report: RecordingReport
    t_s: FloatArray
    kind: NDArray[np.int8]
    setpoint_rad: FloatArray
    measured_rad: FloatArray
    pivot_error_mm: FloatArray
    n_trajectory: int
    stop_t_s: float | None
    end_t_s: float
    duration_s: float
    started_s: float


def record_sample_operation(
    out_dir: str | os.PathLike[str],
    *,
    scene: str = "bladder",
    stop_at: float | None = 0.6,
    rate_hz: float = 250.0,
    batch_s: float = 0.25,
    started_s: float = 1000.0,
    operation_id: str = "sample",
    strict: bool = True,
) -> SampleOperation:
    """Plan, time and simulate the scene's default move and record it; return what was
    recorded. ``stop_at``: emergency stop at this fraction of the trajectory (None: none).
    """
    if stop_at is not None and not 0.0 < stop_at < 1.0:
        raise ValueError(f"stop_at = {stop_at} must be in (0, 1) or None")
    ctx = PlanningContext.open(scene)
    spec = ctx.scene.export()
    start = np.asarray(spec["default_start_mm"], dtype=np.float64)
    goal = np.asarray(spec["default_goal_mm"], dtype=np.float64)
    planner = ctx.planner("joint", 0)
    plan = planner.plan(start, goal)
    if not plan.ok:
        raise RuntimeError(f"sample plan failed: {plan.reason}")
    period = 1.0 / rate_hz
    traj = time_parameterize(plan.q_rad, ctx.robot, ctx.kin, control_period_s=period)
    if not traj.ok:
        raise RuntimeError(f"sample timing failed: {traj.reason}")

    t_op, kind, sp, meas, n_traj, stop_t, end_t = _simulate(traj.q_rad, period, stop_at)
    t = started_s + t_op
    poses = arm_poses(ctx.kin, meas)
    pivot = poses.pivot_error_mm
    limits = SafetyLimits()
    model = ClearanceModel.from_scene(ctx.scene)
    clearance = np.full(t.shape[0], np.inf)
    for i in range(t.shape[0]):
        x, y, z = (float(v) for v in poses.tip_mm[i])
        found = model.below((x, y, z), limits.organ_clearance_warning_mm, float(pivot[i]))
        if found:
            clearance[i] = min(v for _, v in found)

    rec = OperationRecorder(
        out_dir, operation_id, started_s=started_s, kinematics=ctx.kin, strict=strict
    )
    rec.log_scene(ctx.scene, cspace.map_boundary(ctx.scene, ctx.kin, 3000))
    rm = planner.roadmap
    rec.log_roadmap(rm.nodes, rm.edges, space="joint")
    rec.log_plan(plan)
    rec.log_trajectory(traj.t_s, traj.q_rad, traj.qd_rad_s, traj.qdd_rad_s2, start_s=started_s)
    rec.log_operating_state(started_s, "BUSY", f"executing {operation_id}")
    if stop_t is not None:
        rec.log_safety_event(started_s + stop_t, "emergency stop: quick stop commanded", "ERROR")
    edges = np.searchsorted(t_op, np.arange(batch_s, t_op[-1] + batch_s, batch_s), side="left")
    lo = 0
    for hi in [*edges.tolist(), t.shape[0]]:
        if hi > lo:
            rec.log_cycles(
                t_s=t[lo:hi],
                setpoint_rad=sp[lo:hi],
                measured_rad=meas[lo:hi],
                pivot_error_mm=pivot[lo:hi],
                clearance_mm=clearance[lo:hi],
                kind=kind[lo:hi],
            )
            lo = hi
    outcome = "cancelled" if stop_t is not None else "succeeded"
    rec.log_operating_state(
        started_s + end_t,
        "FAULT" if stop_t is not None else "ENABLED",
        f"operation {operation_id} {outcome}; pivot error {pivot[-1]:.2f} mm at rest",
    )
    report = rec.close()
    assert rec.path is not None
    return SampleOperation(
        rec.path,
        report,
        t,
        kind,
        sp,
        meas,
        pivot,
        n_traj,
        stop_t,
        end_t,
        traj.duration_s,
        started_s,
    )


def _simulate(
    q_traj: FloatArray, period: float, stop_at: float | None
) -> tuple[FloatArray, NDArray[np.int8], FloatArray, FloatArray, int, float | None, float]:
    """Cycle times (op time), kinds, setpoints (NaN where none), measured joints; the number
    of trajectory cycles sent, the stop time and the time the segment ended."""
    k_total = q_traj.shape[0]
    n_traj = k_total if stop_at is None else max(1, round(stop_at * k_total))
    alpha = 1.0 - np.exp(-period / LAG_S)
    decel = np.asarray(QUICK_STOP_DECEL_RAD_S2)
    rows_sp: list[FloatArray] = []
    rows_m: list[FloatArray] = []
    kinds: list[int] = []
    m = q_traj[0].copy()
    v = np.zeros(5)
    target = q_traj[0].copy()
    for k in range(n_traj):  # row k: setpoint k goes out, the arm follows the previous one
        new = m + alpha * (target - m)
        v = (new - m) / period
        m = new
        target = q_traj[k]
        rows_sp.append(target.copy())
        rows_m.append(m.copy())
        kinds.append(KIND_TRAJECTORY)
    stop_t: float | None = None
    if stop_at is not None:  # quick stop: every drive brakes on its own ramp, no setpoints
        stop_t = n_traj * period
        while np.any(v != 0.0):
            dv = np.minimum(np.abs(v), decel * period) * np.sign(v)
            m = m + (v - 0.5 * dv) * period
            v = v - dv
            rows_sp.append(np.full(5, np.nan))
            rows_m.append(m.copy())
            kinds.append(KIND_NONE)
    else:  # settle onto the last setpoint
        for _ in range(round(0.1 / period)):
            m = m + alpha * (target - m)
            rows_sp.append(target.copy())
            rows_m.append(m.copy())
            kinds.append(KIND_TRAJECTORY)
    n_seg = len(rows_m)
    end_t = (n_seg - 1) * period
    t = list(np.arange(n_seg) * period)
    t_idle = end_t + IDLE_PERIOD_S
    while t_idle <= end_t + POST_STOP_S + 1e-9:
        t.append(t_idle)
        rows_sp.append(np.full(5, np.nan))
        rows_m.append(m.copy())
        kinds.append(KIND_IDLE)
        t_idle += IDLE_PERIOD_S
    return (
        np.asarray(t),
        np.asarray(kinds, dtype=np.int8),
        np.asarray(rows_sp),
        np.asarray(rows_m),
        n_traj,
        stop_t,
        end_t,
    )


def main(argv: list[str] | None = None) -> int:
    """``python -m service.recording.sample OUT_DIR [--scene S] [--stop-at F]``: record a
    sample operation and print its path (for the viewer and ``scripts/render_replay.py``)."""
    import argparse

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--scene", default="bladder", help="bladder or cholecystectomy")
    ap.add_argument(
        "--stop-at",
        type=float,
        default=0.6,
        help="emergency stop at this fraction of the trajectory; 0: none",
    )
    ap.add_argument("--rate", type=float, default=250.0, help="control rate, Hz")
    args = ap.parse_args(argv)
    sample = record_sample_operation(
        args.out_dir,
        scene=args.scene,
        stop_at=args.stop_at or None,
        rate_hz=args.rate,
        operation_id=f"sample-{args.scene}",
    )
    print(sample.path)
    print(sample.report.reason)
    return 0 if sample.report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
