"""Planning and timing in a separate process, so that they never starve the control loop.

The SYNC cycle, the CAN receive thread and (on the embedded default) the simulated drives
share the service's interpreter. Building a roadmap or running qhull/TOPPRA holds the GIL
for tens of milliseconds at a time, long enough for the drives to see SYNC or heartbeat loss
(measured: a 0.25 s cold plan in a worker thread tripped the 50 ms feedback watchdog). So
plans are computed in one worker process (``spawn``: no threads are forked), which keeps the
roadmaps cached per scene, planner and seed (an LRU of
``service.planning_job.ROADMAP_CACHE_SIZE`` per scene; seeds are limited to ``0..api.SEED_MAX``).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import multiprocessing
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from planning.metrics import path_metrics
from planning.planner import PlanResult
from planning.resume import ResumePlan, plan_resume
from planning.robot import RobotDescription
from planning.timing import Trajectory, time_parameterize

FloatArray = NDArray[np.float64]

_CONTEXTS: dict[str, Any] = {}


@dataclass(frozen=True)
class PlanJob:
    """Everything the worker needs (picklable). ``seed`` must be in ``0..api.SEED_MAX``
    (:class:`service.planning_job.BadInput` otherwise, before it is queued)."""

    scene: str
    scene_path: str | None
    robot: RobotDescription
    planner: str
    seed: int
    q_start_rad: FloatArray  # (3,)
    q_goal_rad: FloatArray  # (3,)
    control_period_s: float
    velocity_scaling: float
    acceleration_scaling: float
    tip_speed_max_mm_s: float

    def __post_init__(self) -> None:
        from service.planning_job import check_seed

        check_seed(self.seed)


@dataclass(frozen=True)
class PlanOutcome:
    """The worker's answer: the plan, its timing, metrics and (first time) the roadmap."""

    result: PlanResult
    trajectory: Trajectory | None
    metrics: dict[str, Any] | None
    planning_time_s: float
    roadmap_nodes: FloatArray
    roadmap_edges: NDArray[np.int_]


@dataclass(frozen=True)
class ResumeJob:
    """Re-time the rest of a paused trajectory (:func:`planning.resume.plan_resume`)."""

    scene: str
    scene_path: str | None
    robot: RobotDescription
    trajectory: Trajectory
    tau_s: float
    q_from_rad: FloatArray  # (5,)
    velocity_scaling: float
    acceleration_scaling: float
    tip_speed_max_mm_s: float


def _context(job: PlanJob | ResumeJob) -> Any:
    from service.planning_job import PlanningContext

    key = job.scene
    if key not in _CONTEXTS:
        _CONTEXTS[key] = PlanningContext.open(job.scene_path or job.scene, job.robot)
    return _CONTEXTS[key]


def run_job(job: PlanJob) -> PlanOutcome:
    """Plan (joint or position space) between two configurations, then time the path."""
    ctx = _context(job)
    t0 = time.perf_counter()
    planner = ctx.planner(job.planner, job.seed)
    if job.planner == "joint":
        res = planner.plan_joints(job.q_start_rad, job.q_goal_rad)
    else:
        tips = ctx.kin.tip_mm(np.stack([job.q_start_rad, job.q_goal_rad]))
        res = planner.plan(tips[0], tips[1])
    plan_time = time.perf_counter() - t0
    traj = None
    metrics = None
    if res.ok:
        traj = time_parameterize(
            res.q_rad,
            ctx.robot,
            ctx.kin,
            control_period_s=job.control_period_s,
            velocity_scaling=job.velocity_scaling,
            acceleration_scaling=job.acceleration_scaling,
            tip_speed_max_mm_s=job.tip_speed_max_mm_s,
        )
        metrics = path_metrics(ctx.scene, res.q_rad, res.tip_mm).as_dict()
    rm = planner.roadmap
    return PlanOutcome(res, traj, metrics, plan_time, rm.nodes, rm.edges)


def run_resume(job: ResumeJob) -> ResumePlan:
    """The timed remainder of a paused trajectory (TOPPRA holds the GIL for 5-10 ms)."""
    ctx = _context(job)
    return plan_resume(
        job.trajectory,
        job.tau_s,
        job.q_from_rad,
        ctx.robot,
        ctx.kin,
        velocity_scaling=job.velocity_scaling,
        acceleration_scaling=job.acceleration_scaling,
        tip_speed_max_mm_s=job.tip_speed_max_mm_s,
    )


#: The planning process's nice value. Not 19: the control loop runs SCHED_FIFO in its own
#: process, which no nice value competes with, and at nice 19 (CFS weight 15 against 1024)
#: a 16 MiB payload flood on the service's zenoh edge (nice 0) starved the planner: an
#: execute's plan went unanswered for over 60 s, the operation stuck in "preparing", after
#: 22 moves of ``benchmarks/command_path.py`` section 3. At nice 5 (weight 335) it keeps about
#: a quarter of a CPU against such a flood, and yields to the control process's fallback
#: (SCHED_OTHER nice -10, weight 9548) where real-time priority is refused.
PLANNING_NICE = 5


def _lower_priority() -> None:
    """The planning process runs at :data:`PLANNING_NICE`."""
    import contextlib
    import os

    with contextlib.suppress(OSError):  # not permitted: planning works, only less politely
        os.nice(PLANNING_NICE - os.nice(0))


def _warm() -> bool:
    from planning.timing import preload

    preload()
    return True


def _exit_with_parent(parent_pid: int, poll_s: float = 0.5) -> None:
    """Exit when the service process is gone (kill -9 leaves no one to shut the pool down,
    and the pool's queue never reports it: the orphan would wait forever)."""
    import os
    import time

    while True:
        time.sleep(poll_s)
        if os.getppid() != parent_pid:
            os._exit(0)


def _init_worker(parent_pid: int) -> None:
    """The planning process's start-up: lower its priority, and follow its parent out."""
    import threading

    _lower_priority()
    threading.Thread(
        target=_exit_with_parent, args=(parent_pid,), name="parent-watch", daemon=True
    ).start()


class PlanWorker:
    """One planning process; :meth:`submit` returns a future of :class:`PlanOutcome`.

    The process exits by itself within about half a second when the service process dies
    (:func:`_exit_with_parent`)."""

    def __init__(self) -> None:
        import os

        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=1,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(os.getpid(),),
        )
        self._warm = self._pool.submit(_warm)

    def submit(self, job: PlanJob) -> concurrent.futures.Future[PlanOutcome]:
        """Queue a job."""
        return self._pool.submit(run_job, job)

    def submit_resume(self, job: ResumeJob) -> concurrent.futures.Future[ResumePlan]:
        """Queue the re-timing of a paused trajectory's remainder."""
        return self._pool.submit(run_resume, job)

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Block until the worker has imported everything (first use is slow)."""
        return bool(self._warm.result(timeout=timeout_s))

    def close(self) -> None:
        """Stop the process at once, whatever it is computing (planning is pure: nothing is
        lost but the answer); idempotent. Waiting for the running job made ``saroa serve``'s
        stop as long as a warm-up or a roadmap build (CI: SIGTERM right after start-up hit
        the 1.8 s exit backstop). Jobs still waiting are cancelled; a caller of a running
        one gets ``BrokenProcessPool``."""
        procs = list((getattr(self._pool, "_processes", None) or {}).values())
        self._pool.shutdown(wait=False, cancel_futures=True)
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.terminate()
        # the pool's own thread may reap a worker first (then this thread's waitpid fails
        # and ``is_alive``/``join`` see it alive until their timeout): poll the exit code,
        # which whichever thread reaps it sets
        t_end = time.monotonic() + 1.0
        while any(p.exitcode is None for p in procs) and time.monotonic() < t_end:
            time.sleep(0.01)
        for proc in procs:
            if proc.exitcode is None:  # still there after 1 s of SIGTERM: SIGKILL
                with contextlib.suppress(Exception):
                    proc.kill()
