"""The cost of recording control cycles: the columnar batch against per-row logging.

Run: ``.venv/bin/python -m benchmarks.recording [--seconds S] [--rate HZ] [--batch-s B]``.
All figures come from this run on this machine; compare rows of the same run.

The same simulated cycles (the bladder scene's default move, timed with TOPPRA at the
control rate; the arm is the planned joints plus a small offset) are recorded three ways,
each into its own ``.rrd`` in a temporary folder:

1. ``log_cycles``: what the service's telemetry thread calls, one batch every ``--batch-s``
   seconds of cycles: forward kinematics of the arm, every per-cycle entity and time
   series as ``rr.send_columns``, the exact clearance at 25 Hz.
2. ``log_cycle`` (the older per-call interface): one call per cycle, the batch sent one
   column per later call; reported per call (mean, p99, max) since it runs in a loop.
3. The peer, per-row ``rr.log``: the same entities (forceps, tip, pivot segment, arm links,
   per joint setpoint and measured, tracking error, pivot error: 12 rows) logged row by row with
   ``set_time`` on both timelines, as a recorder without columns would.

Printed: wall time per cycle for each, and the file sizes. The time is the service
process's (never the control process's), so it bounds how much of a core recording takes.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr
from numpy.typing import NDArray

from planning.timing import time_parameterize
from service.planning_job import PlanningContext
from service.recording import OperationRecorder, arm_poses
from service.recording.layout import CYCLE_ENTITY, JOINT_NAMES, MONOTONIC_TIMELINE, TIMELINE

FloatArray = NDArray[np.float64]
STARTED_S = 5000.0


def cycles(seconds: float, rate_hz: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(t_s (N,), setpoints (N, 5), measured (N, 5)) of ``seconds`` of the default move,
    looped."""
    ctx = PlanningContext.open("bladder")
    spec = ctx.scene.export()
    plan = ctx.planner("joint", 0).plan(
        np.asarray(spec["default_start_mm"], float), np.asarray(spec["default_goal_mm"], float)
    )
    traj = time_parameterize(plan.q_rad, ctx.robot, ctx.kin, control_period_s=1.0 / rate_hz)
    n = round(seconds * rate_hz)
    idx = np.arange(n) % traj.q_rad.shape[0]
    sp = traj.q_rad[idx]
    return STARTED_S + np.arange(n) / rate_hz, sp, sp + 2e-4


def per_row(
    out: Path, ctx: PlanningContext, t: FloatArray, sp: FloatArray, meas: FloatArray
) -> float:
    """The peer: one ``rr.log`` per entity per cycle. Returns seconds per cycle."""
    stream = rr.RecordingStream("saroa-bench", recording_id="per-row")
    stream.save(out)
    poses = arm_poses(ctx.kin, meas)  # the kinematics is not what is compared
    port = np.asarray(ctx.kin.port_mm)
    t0 = time.perf_counter()
    for k in range(t.shape[0]):
        stream.set_time(TIMELINE, duration=float(t[k] - STARTED_S))
        stream.set_time(MONOTONIC_TIMELINE, duration=float(t[k]))
        stream.log(CYCLE_ENTITY, rr.LineStrips3D([poses.forceps_mm[k]]))
        stream.log("patient/forceps/tip", rr.Points3D(poses.tip_mm[k : k + 1]))
        stream.log("patient/tip_trail", rr.Points3D(poses.tip_mm[k : k + 1]))
        stream.log("patient/pivot_error", rr.LineStrips3D([[port, poses.axis_point_mm[k]]]))
        stream.log("patient/arm/links", rr.LineStrips3D([poses.links_mm[k]]))
        stream.log("joint_space/measured", rr.Points3D(meas[k : k + 1, :3]))
        for j, q in enumerate(JOINT_NAMES):
            stream.log(f"joints/{q}", rr.Scalars([sp[k, j], meas[k, j]]))
        stream.log("cycle/tracking_error_rad", rr.Scalars(meas[k] - sp[k]))
        stream.log("cycle/pivot_error_mm", rr.Scalars(poses.pivot_error_mm[k]))
    stream.flush(timeout_sec=30.0)
    dt = time.perf_counter() - t0
    stream.disconnect()
    return float(dt / t.shape[0])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of cycles")
    ap.add_argument("--rate", type=float, default=500.0, help="control rate, Hz")
    ap.add_argument("--batch-s", type=float, default=0.25, help="telemetry drain period, s")
    args = ap.parse_args()
    ctx = PlanningContext.open("bladder")
    t, sp, meas = cycles(args.seconds, args.rate)
    n = t.shape[0]
    pivot = arm_poses(ctx.kin, meas).pivot_error_mm
    clear = np.full(n, np.inf)
    kind = np.ones(n, dtype=np.int8)
    per_batch = max(1, round(args.batch_s * args.rate))
    print(f"{n} cycles at {args.rate:g} Hz ({args.seconds:g} s); batches of {per_batch} cycles")
    with tempfile.TemporaryDirectory() as d:
        rec = OperationRecorder(d, "batch", started_s=STARTED_S, kinematics=ctx.kin, strict=True)
        rec.log_scene(ctx.scene)
        costs = []
        for lo in range(0, n, per_batch):
            hi = min(n, lo + per_batch)
            t0 = time.perf_counter()
            rec.log_cycles(
                t_s=t[lo:hi],
                setpoint_rad=sp[lo:hi],
                measured_rad=meas[lo:hi],
                pivot_error_mm=pivot[lo:hi],
                clearance_mm=clear[lo:hi],
                kind=kind[lo:hi],
            )
            costs.append(time.perf_counter() - t0)
        rec.close()
        assert rec.path is not None
        size_batch = rec.path.stat().st_size
        c = np.asarray(costs)
        print(
            f"log_cycles  (columns)  {c.sum() / n * 1e6:7.1f} us/cycle   per batch: median "
            f"{np.median(c) * 1e3:.1f} ms, max {c.max() * 1e3:.1f} ms   "
            f"file {size_batch / 1e6:.1f} MB"
        )

        rec2 = OperationRecorder(
            d, "legacy", kinematics=ctx.kin, strict=True, cycle_flush_every=per_batch
        )
        rec2.log_scene(ctx.scene)
        calls = np.zeros(n)
        for k in range(n):
            t0 = time.perf_counter()
            rec2.log_cycle(float(t[k] - STARTED_S), sp[k], meas[k], float(pivot[k]), np.inf)
            calls[k] = time.perf_counter() - t0
        rec2.close()
        us = calls * 1e6
        print(
            f"log_cycle   (per call) {us.mean():7.1f} us/cycle   per call: p99 "
            f"{np.percentile(us, 99):.0f} us, max {us.max():.0f} us"
        )

        peer = Path(d) / "per-row.rrd"
        dt = per_row(peer, ctx, t, sp, meas)
        print(
            f"rr.log      (per row)  {dt * 1e6:7.1f} us/cycle   (peer; 12 rows per cycle)   "
            f"file {peer.stat().st_size / 1e6:.1f} MB"
        )


if __name__ == "__main__":
    main()
