"""Pause and resume: re-timing the rest of a paused move (``planning.resume.plan_resume``).

For each paper scene's default move, paused at several points (the pause ramp of
``safety.stop_ramp`` from there), prints the re-timing time (median of 5, the planning
process's cost per ``resume``), how much longer the remainder takes than the rest of the
original would have (the start ramp from rest), and its worst deviation from the original
path (distance of its samples to the original samples' polyline, rad).

Run: ``.venv/bin/python -m benchmarks.resume``.
"""

from __future__ import annotations

import time

import numpy as np

from planning.metrics import distance_to_polyline
from planning.resume import plan_resume
from planning.scene import BUILTIN_SCENES
from safety.stop_ramp import controlled_stop
from service.planning_job import PlanningContext
from service.run_job import prepare_default_move

FRACTIONS = (0.1, 0.3, 0.5, 0.7, 0.9)


def main() -> None:
    """Print the figures per scene and pause point."""
    for name in BUILTIN_SCENES:
        ctx = PlanningContext.open(name)
        traj = prepare_default_move(ctx)
        qdd = np.asarray([lim.qdd_max_rad_s2 for lim in traj.limits_used])
        print(f"== {name}: default move {traj.duration_s:.2f} s")
        for frac in FRACTIONS:
            k = int(frac * (len(traj.t_s) - 1))
            ramp = controlled_stop(traj, float(traj.t_s[k]), qdd)
            tau, q_p = float(ramp.tau_s[-1]), np.asarray(ramp.q_rad[-1])
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                plan = plan_resume(
                    traj,
                    tau,
                    q_p,
                    ctx.robot,
                    ctx.kin,
                    velocity_scaling=1.0,
                    acceleration_scaling=1.0,
                    tip_speed_max_mm_s=20.0,
                )
                times.append(time.perf_counter() - t0)
            r = plan.trajectory
            if r is None:
                print(f"  paused at {100 * frac:3.0f} %: {plan.status.value}: {plan.reason}")
                continue
            step = max(len(r.q_rad) // 400, 1)
            dev = max(distance_to_polyline(p, np.asarray(traj.q_rad)) for p in r.q_rad[::step])
            print(
                f"  paused at {100 * frac:3.0f} % (rest at t={tau:5.2f} s, ramp "
                f"{ramp.duration_s:.2f} s): re-timed in {np.median(times) * 1e3:5.1f} ms, "
                f"{r.duration_s:5.2f} s left (+{r.duration_s - (traj.duration_s - tau):.2f} s), "
                f"{len(plan.path_q_rad) if plan.path_q_rad is not None else 0} path samples, "
                f"path deviation {dev:.1e} rad"
            )


if __name__ == "__main__":
    main()
