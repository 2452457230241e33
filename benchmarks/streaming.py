"""Streaming on the virtual bus, the CAN bus load, and TOPPRA timing with Ruckig as a peer.

Run: ``.venv/bin/python -m benchmarks.streaming [--pairs N] [--tip-speed MM_S]``.
All figures come from this run on this machine; compare rows of the same run.

1. **Streaming.** The real stack (``service.arm_rig.open_rig``: the simulated arm on
   python-can's in-process virtual bus, ``CanopenArmDriver``, a bus sniffer) streams the
   bladder scene's default trajectory, timed at each rate, in the sequence of
   ``service.run_job._run_on``: start, enable, wait for feedback, preflight, reset the
   safety shell, execute with the heap frozen. At 250, 500 and 1000 Hz, once through the
   safety shell and once through a pass-through guard (no checks), so the safety cost
   shows; before them, the machine-noise peer: a bare timer thread on the SYNC thread's
   schedule, doing nothing, for ``--peer-s``. 1000 Hz is refused by the bus-load check at
   1 Mbit/s (the refusal is printed); it is then run with ``max_bus_load=1.3``, an
   over-limit experiment: python-can's virtual bus has no bit timing, so those rows show
   the host loop, not a bus that would work. At 1 kHz the shell runs twice, as it is (a)
   and with the benchmark's work-around for its start-up trip (b, see ``STREAM_NOTES``).
   The columns are explained under the table (``STREAM_NOTES``).
2. **Bus load** at 1 Mbit/s: the cyclic traffic alone (``cia402.compute_bus_load``) and
   with all heartbeats (``CanopenConfig.bus_load``, what the driver checks).
3. **Timing** on the joint planner's paths in both paper scenes (the default start/goal plus
   random pairs), side by side: TOPPRA alone (``planning.timing.time_parameterize(...,
   jerk_limited=False)``: time-optimal under velocity, acceleration and tip-speed limits,
   tapered ends, no jerk limit: its acceleration steps between samples) and the jerk-limited
   timing (the default: TOPPRA's profile as the upper bound, the robot description's jerk
   limit), each with the 20 mm/s tip limit and without it. Per timing: durations (and the
   median ratio to TOPPRA alone), the largest finite-difference jerk of the sampled ``qdd``
   at the control period per joint, the calculation time, and the worst jerk ratio.
4. **Ruckig** (PyPI ruckig, community version: no intermediate waypoints) on the same joint
   limits and the robot description's jerk limit, with no tip-speed limit (Ruckig cannot
   express one). Two approximations of "the same motion": (a) the path cut into
   equal-length segments, each rest-to-rest along its chord in joint space (phase
   synchronisation), so the motion stops at every waypoint; (b) start to goal directly in
   joint space, not following the path. Each row gives how far the motion strays: the tip's
   distance to the nearest path sample, samples outside the free space or the joint limits
   (``config_codes`` on q1..q3), and the pivot error (straight lines in five joints break
   ``q4 = f, q5 = g``).
"""

from __future__ import annotations

import argparse
import itertools
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import ruckig
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from drivers import cia402
from drivers.base import ArmDriver, CommandResult, DriveStatus, Lifecycle, MeasuredState
from drivers.canopen_driver import CanopenArmDriver, CanopenConfig, ThreadSyncSource
from drivers.errors import BusLoadError
from planning import timing
from planning.evaluation import sample_pairs
from planning.planner import PlanResult
from planning.scene import BUILTIN_SCENES
from planning.validity import config_codes
from service.arm_rig import ArmRig, open_rig
from service.planning_job import PlanningContext, plan_between
from service.run_job import gc_frozen, wait_for_feedback
from service.safety_shell import SafetyShell
from service.streamer import ALLOW, CycleGuard, Execution, GuardDecision

FloatArray = NDArray[np.float64]
RATES_HZ = (250.0, 500.0, 1000.0)
OVER_LIMIT_BUS_LOAD = 1.3


# --------------------------------------------------------------------------- streaming


class PassThroughGuard:
    """A :class:`service.streamer.CycleGuard` that checks nothing: the raw loop's cost."""

    def __init__(self) -> None:
        self.streaming = False

    def on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        del measured, drive, commanded_q_rad, t_s, lateness_s
        return ALLOW

    def on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        del q_rad, prev_q_rad, dt_s, t_s
        return ALLOW


class TimedGuard:
    """Wraps a guard; records ``on_feedback`` + ``on_setpoint`` wall time per cycle, ns.

    ``first_step_at_rest``: the first setpoint is vetted as a step from itself (the planned
    start, at rest) instead of from the measured position: the benchmark's work-around for
    the 1 kHz start-up trip (see ``STREAM_NOTES``); the checks' cost is the same.
    """

    def __init__(self, inner: CycleGuard, *, first_step_at_rest: bool = False) -> None:
        self.inner = inner
        self.ns: list[int] = []
        self._fb_ns = 0
        self._first_step_at_rest = first_step_at_rest

    @property
    def streaming(self) -> bool:
        return self.inner.streaming

    @streaming.setter
    def streaming(self, value: bool) -> None:
        self.inner.streaming = value

    def on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        t0 = time.perf_counter_ns()
        d = self.inner.on_feedback(measured, drive, commanded_q_rad, t_s, lateness_s)
        self._fb_ns = time.perf_counter_ns() - t0
        return d

    def on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        if prev_q_rad is None and self._first_step_at_rest:
            prev_q_rad = q_rad
        t0 = time.perf_counter_ns()
        d = self.inner.on_setpoint(q_rad, prev_q_rad, dt_s, t_s)
        self.ns.append(self._fb_ns + time.perf_counter_ns() - t0)
        return d


class TimedDriver(ArmDriver):
    """The rig's driver as the loop sees it, timing the cycle hook, ns (everything else is
    the wrapped driver's)."""

    def __init__(self, driver: ArmDriver) -> None:
        super().__init__(clock=driver.clock)
        self.driver = driver
        self.ns: list[int] = []

    @property
    def syncs_skipped(self) -> int:  # type: ignore[override]
        return self.driver.syncs_skipped

    def start(self) -> CommandResult:
        return self.driver.start()

    @property
    def lifecycle(self) -> Lifecycle:
        return self.driver.lifecycle

    @property
    def sync_cycles(self) -> int | None:
        return self.driver.sync_cycles

    def set_cycle_hook(self, hook: Callable[[float], None] | None) -> None:
        if hook is None:
            self.driver.set_cycle_hook(None)
            return
        inner = hook

        def timed(now_s: float) -> None:
            t0 = time.perf_counter_ns()
            inner(now_s)
            self.ns.append(time.perf_counter_ns() - t0)

        self.driver.set_cycle_hook(timed)

    def enable(self, *, timeout_s: float = 2.0) -> CommandResult:
        return self.driver.enable(timeout_s=timeout_s)

    def disable(self, *, timeout_s: float = 1.0) -> CommandResult:
        return self.driver.disable(timeout_s=timeout_s)

    def read_state(self) -> MeasuredState:
        return self.driver.read_state()

    def drive_status(self) -> DriveStatus:
        return self.driver.drive_status()

    def _send_setpoint(self, q_rad: FloatArray, t_s: float) -> CommandResult:
        return self.driver.send_setpoint(q_rad, t_s)

    def quick_stop(self) -> CommandResult:
        return self.driver.quick_stop()

    def _shutdown(self, *, hold: bool = False) -> None:
        """The wrapped driver is the rig's: it shuts it down."""


@dataclass(frozen=True)
class StreamRow:
    """One streamed execution's (or the bare timer's) figures."""

    label: str
    load_1min: float
    outcome: str
    reason: str
    cycles: int
    achieved_hz: float
    jitter_us: tuple[float, float, float]  # p50, p99, max of |period - T|
    late_cycles: int
    skipped: int  # SYNC source overruns: cycles dropped, not caught up
    gaps: int  # periods longer than 1.5 T
    lateness_max_ms: float
    frames_per_cycle: dict[str, float]
    hook_us: tuple[float, float]  # p50, p99
    guard_us: tuple[float, float]


def _p50_p99_us(ns: list[int]) -> tuple[float, float]:
    if not ns:
        return (float("nan"), float("nan"))
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99)))


def bare_timer(rate_hz: float, duration_s: float) -> StreamRow:
    """The machine-noise peer: a thread on absolute deadlines (``ThreadSyncSource``'s
    schedule: ``Event.wait``, no catch-up after an overrun) doing nothing, no bus."""
    period = 1.0 / rate_hz
    n = int(duration_s * rate_hz)
    stamps = np.full(n, np.nan)
    late = np.full(n, np.nan)
    stop = threading.Event()
    skipped = [0]

    def run() -> None:
        next_t = time.perf_counter()
        for i in range(n):
            now = time.perf_counter()
            stamps[i] = now
            late[i] = now - next_t
            next_t += period
            delay = next_t - time.perf_counter()
            if delay < -period:
                skipped[0] += 1
                next_t = time.perf_counter()
            elif delay > 0:
                stop.wait(delay)

    load = os.getloadavg()[0]
    th = threading.Thread(target=run, name="bench-timer", daemon=True)
    with gc_frozen():
        th.start()
        th.join()
    per = np.diff(stamps)
    jit = np.percentile(np.abs(per - period), [50, 99, 100]) * 1e6
    return StreamRow(
        label=f"{rate_hz:g} Hz bare timer (peer)",
        load_1min=load,
        outcome="-",
        reason="",
        cycles=n,
        achieved_hz=(n - 1) / float(stamps[-1] - stamps[0]),
        jitter_us=(float(jit[0]), float(jit[1]), float(jit[2])),
        late_cycles=int(np.sum(late > 0.5 * period)),
        skipped=skipped[0],
        gaps=int(np.sum(per > 1.5 * period)),
        lateness_max_ms=float(np.max(late)) * 1e3,
        frames_per_cycle={},
        hook_us=(float("nan"), float("nan")),
        guard_us=(float("nan"), float("nan")),
    )


def stream_once(
    ctx: PlanningContext,
    traj: timing.Trajectory,
    *,
    label: str,
    safety: bool,
    tip_speed_max_mm_s: float,
    max_bus_load: float = 0.7,
    first_step_at_rest: bool = False,
) -> StreamRow:
    """Open a rig at the trajectory's rate, stream it (``_run_on``'s sequence), close."""
    rate = 1.0 / traj.control_period_s
    rig = open_rig(ctx.robot, rate_hz=rate, q0_rad=traj.q_rad[0], max_bus_load=max_bus_load)
    try:
        return _stream_on(rig, ctx, traj, label, safety, tip_speed_max_mm_s, first_step_at_rest)
    finally:
        rig.close()


def _stream_on(
    rig: ArmRig,
    ctx: PlanningContext,
    traj: timing.Trajectory,
    label: str,
    safety: bool,
    tip_speed_max_mm_s: float,
    first_step_at_rest: bool,
) -> StreamRow:
    period = traj.control_period_s
    shell = SafetyShell.for_context(ctx, period, tip_speed_max_mm_s)
    rig.driver.start()
    rig.driver.enable()
    wait_for_feedback(rig)
    inner: CycleGuard = PassThroughGuard()
    if safety:
        pre = shell.preflight(traj, rig.driver.read_state().q_rad, time.monotonic())
        if not pre.ok:
            raise RuntimeError(f"{label}: preflight rejected: {pre.reason}")
        drv = rig.driver
        # (b) backdates the reset by one period: the first cycle's time can predate a reset
        # at monotonic() (the clock-read / hook-read race in STREAM_NOTES)
        t_reset = time.monotonic() - (period if first_step_at_rest else 0.0)
        reset = shell.reset(drv.read_state(), drv.drive_status(), t_reset)
        if not reset.ok:
            raise RuntimeError(f"{label}: safety monitor not reset: {reset.reason}")
        inner = shell
    guard = TimedGuard(inner, first_step_at_rest=first_step_at_rest)
    driver = TimedDriver(cast(CanopenArmDriver, rig.driver))
    ex = Execution(cast(ArmDriver, driver), guard, traj.q_rad, period, shell.stop_ramp_for(traj))
    sniffer = rig.sniffer
    assert sniffer is not None
    sync = rig.driver.sync_source if isinstance(rig.driver, CanopenArmDriver) else None
    overruns0 = sync.overruns if isinstance(sync, ThreadSyncSource) else 0
    load = os.getloadavg()[0]
    with gc_frozen():
        before = sniffer.counts()
        ex.start()
        result = ex.wait(traj.duration_s + 10.0)
        if result is None:
            ex.estop("benchmark: execution timed out")
            result = ex.wait(2.0)
        after = sniffer.counts()
    assert result is not None
    overruns = (sync.overruns if isinstance(sync, ThreadSyncSource) else 0) - overruns0
    s = result.summary(traj.q_rad)
    n = int(s["cycles"])
    t = result.log.t_cycle_s[:n]
    achieved = (n - 1) / float(t[-1] - t[0]) if n > 1 else float("nan")
    jit = s["period_jitter_s"]
    per_cycle = {k: (after[k] - before[k]) / max(n, 1) for k in after}
    return StreamRow(
        label=label,
        load_1min=load,
        outcome=str(s["outcome"]),
        reason=result.reason,
        cycles=n,
        achieved_hz=achieved,
        jitter_us=(jit["p50"] * 1e6, jit["p99"] * 1e6, jit["max"] * 1e6),
        late_cycles=int(s["late_cycles"]),
        skipped=overruns,
        gaps=int(np.sum(np.diff(t) > 1.5 * period)),
        lateness_max_ms=float(np.nanmax(result.log.lateness_s[:n])) * 1e3,
        frames_per_cycle=per_cycle,
        hook_us=_p50_p99_us(driver.ns),
        guard_us=_p50_p99_us(guard.ns),
    )


STREAM_NOTES = """\
  Notes: jitter = |period - T| of the cycle start times; late = cycles that started more
  than T/2 after the previous cycle's start + T (ExecutionResult.summary on the loop's
  per-cycle lateness); skip = SYNC source overruns (a cycle more than one period late is
  dropped, not caught up); gaps = periods > 1.5 T; late max = the largest lateness (the
  shell's deadline check: WARNING past 2 T, SOFT past max(4 T, 30 ms)); frames/cyc = sniffer
  counts over the execution / its cycles; hook = the loop body per cycle (read, guard,
  send_setpoint); guard = on_feedback + on_setpoint inside it; load = 1-min load average
  at the start of the row. Stops on a stale feedback (> 40 ms) or a late cycle are host
  stalls of this shared machine (see the bare timer's max).
  (a) the shell's first setpoint is vetted as a step from the measured position, whose
  encoder quantisation (up to half a count, 1.9e-6 rad) over T^2 = 1e-6 s^2 reads as up to
  1.9 rad/s^2 at the second step (limits 0.70 / 1.05): a SOFT acceleration trip within
  3 cycles at 1 kHz. (b) the benchmark vets that first setpoint as a step from itself (the
  planned start, at rest), and resets the shell at monotonic() - T instead of monotonic():
  CanopenArmDriver._cycle reads the clock before it reads the hook, so when Execution.start
  installs the hook in between, the first cycle's time is older than the reset and the
  monitor trips HARD on "monitor time went backwards" (seen at 1 kHz). Everything else is
  the shell unchanged."""


def streaming_section(tip_speed_max_mm_s: float, peer_s: float) -> None:
    """Plan the bladder default once, time it per rate, stream with and without checks."""
    ctx = PlanningContext.open("bladder")
    d = ctx.scene.export()
    start = np.asarray(d["default_start_mm"], dtype=np.float64)
    goal = np.asarray(d["default_goal_mm"], dtype=np.float64)
    plan = plan_between(ctx, start, goal, "joint", 0)
    if not plan.result.ok:
        raise RuntimeError(f"bladder default: planning failed: {plan.result.reason}")
    print("== streaming on the virtual bus (bladder default path, simulated arm in-process)")
    print(f"  machine: {os.cpu_count()} cores, 1-min load average {os.getloadavg()[0]:.2f}")
    rows: list[StreamRow] = []
    for rate in RATES_HZ:
        traj = timing.time_parameterize(
            plan.result.q_rad,
            ctx.robot,
            ctx.kin,
            control_period_s=1.0 / rate,
            tip_speed_max_mm_s=tip_speed_max_mm_s,
        )
        if not traj.ok:
            raise RuntimeError(f"timing at {rate:g} Hz failed: {traj.reason}")
        max_load = 0.7
        tag = f"{rate:g} Hz"
        variants: list[tuple[str, bool, bool]] = [("safety shell", True, False)]
        if rate >= 1000.0:
            try:
                open_rig(ctx.robot, rate_hz=rate, q0_rad=traj.q_rad[0]).close()
                print(f"  {tag}: NOT refused by the bus-load check (unexpected)")
            except BusLoadError as exc:
                print(f"  {tag} at the default limit: {exc}")
            max_load = OVER_LIMIT_BUS_LOAD
            tag = f"{rate:g} Hz*"
            variants = [("safety shell (a)", True, False), ("safety shell (b)", True, True)]
        variants.append(("pass-through", False, False))
        print(
            f"  {tag}: {traj.q_rad.shape[0]} setpoints, planned {traj.duration_s:.2f} s",
            flush=True,
        )
        rows.append(bare_timer(rate, peer_s))
        for name, safety, first_at_rest in variants:
            rows.append(
                stream_once(
                    ctx,
                    traj,
                    label=f"{tag} {name}",
                    safety=safety,
                    tip_speed_max_mm_s=tip_speed_max_mm_s,
                    max_bus_load=max_load,
                    first_step_at_rest=first_at_rest,
                )
            )
    print(
        f"  * over-limit experiment: max_bus_load={OVER_LIMIT_BUS_LOAD} at 1 Mbit/s; the "
        "virtual bus has no bit timing, so this is the host loop only"
    )
    print(
        f"  {'run':28s} {'load':>4s} {'outcome':>9s} {'cycles':>6s} {'rate Hz':>7s} "
        f"{'jitter us p50':>13s} {'p99':>5s} {'max':>6s} {'late':>5s} {'skip':>4s} "
        f"{'gaps':>4s} {'late max ms':>11s} {'frames/cyc':>10s} {'sync':>4s} {'rpdo':>4s} "
        f"{'tpdo':>4s} {'hb':>4s} {'hook us p50':>11s} {'p99':>5s} {'guard us p50':>12s} "
        f"{'p99':>5s}"
    )
    for r in rows:
        f = r.frames_per_cycle
        frames = (
            f"{sum(f.values()):10.2f} {f['sync']:4.2f} {f['rpdo']:4.2f} {f['tpdo']:4.2f} "
            f"{f['heartbeat']:4.2f}"
            if f
            else f"{'-':>10s} {'-':>4s} {'-':>4s} {'-':>4s} {'-':>4s}"
        )
        print(
            f"  {r.label:28s} {r.load_1min:4.1f} {r.outcome[:9]:>9s} {r.cycles:6d} "
            f"{r.achieved_hz:7.1f} {r.jitter_us[0]:13.0f} {r.jitter_us[1]:5.0f} "
            f"{r.jitter_us[2]:6.0f} {r.late_cycles:5d} {r.skipped:4d} {r.gaps:4d} "
            f"{r.lateness_max_ms:11.1f} {frames} {r.hook_us[0]:11.0f} {r.hook_us[1]:5.0f} "
            f"{r.guard_us[0]:12.0f} {r.guard_us[1]:5.0f}"
        )
    for r in rows:
        if r.outcome not in ("-", "succeeded"):
            print(f"  {r.label}: {r.outcome}: {r.reason}")
    print(STREAM_NOTES)


# --------------------------------------------------------------------------- bus load


def bus_load_section() -> None:
    """Computed worst-case load at 1 Mbit/s for the three rates."""
    print("== CAN bus load at 1 Mbit/s (worst-case frame lengths incl. bit stuffing)")
    for rate in RATES_HZ:
        cyclic = cia402.compute_bus_load(rate_hz=rate, bitrate_bps=1_000_000, n_nodes=5)
        cfg = CanopenConfig(sync_period_s=1.0 / rate, max_bus_load=10.0).bus_load
        verdict = "ok" if cfg.load_fraction <= 0.7 else "refused at the default 70% limit"
        print(
            f"  {rate:6g} Hz: cyclic {cyclic.bits_per_cycle} bits/cycle, "
            f"{100 * cyclic.load_fraction:5.1f}%; with heartbeats {100 * cfg.load_fraction:5.1f}% "
            f"({cfg.bits_per_s / 1e3:.1f} kbit/s): {verdict}"
        )


# --------------------------------------------------------------------------- TOPPRA / Ruckig


@dataclass(frozen=True)
class Motion:
    """A sampled motion at the control period: positions and accelerations (K, 5)."""

    duration_s: float
    q_rad: FloatArray
    qdd_rad_s2: FloatArray


def ruckig_rest_to_rest(
    q_a: FloatArray, q_b: FloatArray, vmax: FloatArray, amax: FloatArray, jmax: FloatArray
) -> Any:
    """Ruckig's time-optimal rest-to-rest trajectory, phase-synchronised (a straight line in
    joint space); raises ``RuntimeError`` with Ruckig's result when it fails."""
    otg = ruckig.Ruckig(5)
    inp = ruckig.InputParameter(5)
    inp.current_position = [float(v) for v in q_a]
    inp.current_velocity = [0.0] * 5
    inp.current_acceleration = [0.0] * 5
    inp.target_position = [float(v) for v in q_b]
    inp.target_velocity = [0.0] * 5
    inp.target_acceleration = [0.0] * 5
    inp.max_velocity = [float(v) for v in vmax]
    inp.max_acceleration = [float(v) for v in amax]
    inp.max_jerk = [float(v) for v in jmax]
    inp.synchronization = ruckig.Synchronization.Phase
    traj = ruckig.Trajectory(5)
    res = otg.calculate(inp, traj)
    if res not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(f"ruckig: {res}")
    return traj


def ruckig_motion(
    waypoints: FloatArray,
    vmax: FloatArray,
    amax: FloatArray,
    jmax: FloatArray,
    period_s: float,
) -> tuple[Motion, float]:
    """Rest-to-rest segments between consecutive ``waypoints`` (W, 5), sampled at the
    period (each segment's own samples, ends included). Returns the motion and the
    calculation time, s."""
    qs: list[FloatArray] = []
    accs: list[FloatArray] = []
    total = 0.0
    calc_s = 0.0
    for a, b in itertools.pairwise(waypoints):
        t0 = time.perf_counter()
        tr = ruckig_rest_to_rest(a, b, vmax, amax, jmax)
        calc_s += time.perf_counter() - t0
        dur = float(tr.duration)
        ts = np.append(np.arange(0.0, dur, period_s), dur)
        pos = np.empty((ts.size, 5))
        acc = np.empty((ts.size, 5))
        for k, tk in enumerate(ts):
            p, _, ac = tr.at_time(float(tk))
            pos[k] = p
            acc[k] = ac
        qs.append(pos)
        accs.append(acc)
        total += dur
    return Motion(total, np.concatenate(qs), np.concatenate(accs)), calc_s


def equal_length_waypoints(q_rad: FloatArray, n_segments: int) -> FloatArray:
    """``n_segments + 1`` path samples (rows of ``q_rad`` (M, 5)) at equal 5-D arc length."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(q_rad, axis=0), axis=1))])
    idx = np.searchsorted(s, np.linspace(0.0, s[-1], n_segments + 1))
    idx = np.unique(np.clip(idx, 0, q_rad.shape[0] - 1))
    idx[-1] = q_rad.shape[0] - 1
    return np.asarray(q_rad[idx])


@dataclass(frozen=True)
class Stray:
    """How far a motion strays from the planned path."""

    tip_dev_mm: float
    invalid_samples: int
    pivot_err_mm: float


def stray(ctx: PlanningContext, path: PlanResult, q_rad: FloatArray) -> Stray:
    """Tip distance to the nearest path sample (an upper bound of the distance to the
    path), samples outside the free space or the limits (q1..q3 under the pivot
    constraint, no margin), and the largest pivot error of the five joints."""
    tips = ctx.kin.forward5(q_rad)[0]
    dev, _ = cKDTree(path.tip_mm).query(tips)
    bad = int(np.count_nonzero(config_codes(ctx.kin, ctx.scene, q_rad[:, :3])))
    return Stray(float(np.max(dev)), bad, float(np.max(ctx.kin.pivot_error_mm(q_rad))))


def fd_jerk_per_joint(qdd_rad_s2: FloatArray, period_s: float) -> FloatArray:
    """Per joint (5,), the largest ``|qdd[k+1] - qdd[k]| / T``, rad/s^3."""
    if qdd_rad_s2.shape[0] < 2:
        return np.zeros(5)
    return np.asarray(np.max(np.abs(np.diff(qdd_rad_s2, axis=0)), axis=0) / period_s)


Row = tuple[float, FloatArray, float, Stray]  # duration s, jerk per joint, calc s, stray


@dataclass
class TimingRows:
    """Per-path figures of one scene, appended path by path, one list per timing."""

    rows: dict[str, list[Row]]
    jerk_limited_ratios: list[tuple[float, ...]]
    attempts: list[int]


def _timed_row(
    ctx: PlanningContext, res: PlanResult, tip_speed: float, jerk_limited: bool
) -> tuple[Row | None, timing.Trajectory]:
    """Median calc time of 3 calls, with the trajectory's duration, jerk and stray."""
    calc: list[float] = []
    traj = None
    for _ in range(3):
        c0 = time.perf_counter()
        traj = timing.time_parameterize(
            res.q_rad, ctx.robot, ctx.kin, tip_speed_max_mm_s=tip_speed, jerk_limited=jerk_limited
        )
        calc.append(time.perf_counter() - c0)
    assert traj is not None
    if not traj.ok:
        return None, traj
    jerk = fd_jerk_per_joint(traj.qdd_rad_s2, traj.control_period_s)
    return (traj.duration_s, jerk, float(np.median(calc)), stray(ctx, res, traj.q_rad)), traj


def timing_section(pairs: int, tip_speed_max_mm_s: float, segments: tuple[int, ...]) -> None:
    """TOPPRA alone, the jerk-limited timing and Ruckig, on each scene's paths, side by side."""
    t0 = time.perf_counter()
    timing.preload()
    print(f"== timing (import toppra {time.perf_counter() - t0:.2f} s, once)")
    period = timing.CONTROL_PERIOD_S
    for name in BUILTIN_SCENES:
        ctx = PlanningContext.open(name)
        d = ctx.scene.export()
        ends = [
            (
                np.asarray(d["default_start_mm"], dtype=np.float64),
                np.asarray(d["default_goal_mm"], dtype=np.float64),
            )
        ]
        rng = np.random.default_rng(11)
        ends += [(a, b) for a, b in sample_pairs(ctx.kin, ctx.scene, pairs, rng, 3.0)]
        robot = ctx.robot
        vmax = np.asarray(robot.qd_max_rad_s, dtype=np.float64)
        amax = np.asarray(robot.qdd_max_rad_s2, dtype=np.float64)
        jmax = np.asarray(robot.qddd_max_rad_s3, dtype=np.float64)
        rows = TimingRows({}, [], [])
        failed: list[str] = []
        tip = tip_speed_max_mm_s
        variants = [
            (f"TOPPRA alone, tip {tip:g} mm/s", tip, False),
            (f"jerk-limited, tip {tip:g} mm/s", tip, True),
            ("TOPPRA alone, no tip limit", np.inf, False),
            ("jerk-limited, no tip limit", np.inf, True),
        ]
        for i, (a, b) in enumerate(ends):
            res = plan_between(ctx, a, b, "joint", 0).result
            if not res.ok:
                failed.append(f"pair {i} planning: {res.reason}")
                continue
            for label, tip_v, jl in variants:
                row, traj = _timed_row(ctx, res, tip_v, jl)
                if row is None:
                    failed.append(f"pair {i} {label}: {traj.reason}")
                    continue
                rows.rows.setdefault(label, []).append(row)
                if jl and traj.limit_ratios is not None:
                    rows.jerk_limited_ratios.append(traj.limit_ratios.qddd)
                    rows.attempts.append(traj.attempts)
            rk = [(f"Ruckig {k} rest-to-rest segments", k) for k in segments]
            rk.append(("Ruckig start->goal direct", 1))
            for label, k in rk:
                wp = equal_length_waypoints(res.q_rad, k)
                m, calc_s = ruckig_motion(wp, vmax, amax, jmax, period)
                jerk = fd_jerk_per_joint(m.qdd_rad_s2, period)
                rows.rows.setdefault(label, []).append(
                    (m.duration_s, jerk, calc_s, stray(ctx, res, m.q_rad))
                )
        print_timing(name, len(ends), rows, failed, jmax)


def print_timing(
    name: str, n_paths: int, rows: TimingRows, failed: list[str], jmax: FloatArray
) -> None:
    """One scene's side-by-side table: duration, per-joint max jerk, calc time, stray."""
    print(
        f"  {name}: {n_paths} paths (default + random pairs), "
        f"{timing.CONTROL_PERIOD_S * 1e3:g} ms period; jerk limit (robot description) "
        + " ".join(f"{v:.2f}" for v in jmax)
        + " rad/s^3; jerk = max |dqdd|/T over samples and paths, per joint"
    )
    for f in failed:
        print(f"    failed: {f}")
    if rows.jerk_limited_ratios:
        worst = np.max(np.asarray(rows.jerk_limited_ratios), axis=0)
        print(
            "    jerk-limited: worst jerk ratio per joint "
            + " ".join(f"{v:.3f}" for v in worst)
            + f", timing runs per path max {max(rows.attempts)}"
        )
    print(
        f"    {'timing':34s} {'dur s med':>9s} {'default':>8s} {'vs TOPPRA':>9s} "
        f"{'jerk q1':>8s} {'q2':>7s} {'q3':>7s} {'q4':>7s} {'q5':>7s} {'calc ms':>8s} "
        f"{'tip dev mm':>10s} {'invalid':>7s} {'pivot mm':>8s}"
    )
    base: dict[bool, FloatArray] = {}
    for label, vals in rows.rows.items():
        dur = np.asarray([v[0] for v in vals])
        if label.startswith("TOPPRA alone"):
            base["no tip limit" in label] = dur
    for label, vals in rows.rows.items():
        dur = np.asarray([v[0] for v in vals])
        jerk = np.max(np.asarray([v[1] for v in vals]), axis=0)
        cs = np.asarray([v[2] for v in vals]) * 1e3
        st = [v[3] for v in vals]
        ref = base.get("no tip limit" in label) if label.startswith("jerk-limited") else None
        rel = (
            f"{100.0 * (np.median(dur / ref) - 1.0):+8.1f}%"
            if ref is not None and ref.size == dur.size
            else f"{'':>9s}"
        )
        bad_paths = sum(s.invalid_samples > 0 for s in st)
        print(
            f"    {label:34s} {np.median(dur):9.2f} {dur[0]:8.2f} {rel} "
            + " ".join(f"{v:{8 if i == 0 else 7}.1f}" for i, v in enumerate(jerk))
            + f" {np.median(cs):8.1f} {max(s.tip_dev_mm for s in st):10.2f} "
            f"{bad_paths:3d}/{len(st):<3d} {max(s.pivot_err_mm for s in st):8.2f}"
        )
    print(
        "    (vs TOPPRA: median duration over TOPPRA alone at the same tip limit; tip dev: "
        "largest distance of the tip to the nearest path sample; invalid: paths with samples "
        "outside the free space or the joint limits; pivot: largest pivot error; Ruckig "
        "cannot follow the path nor limit the tip speed)"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=10, help="random pairs per scene")
    ap.add_argument("--tip-speed", type=float, default=20.0, help="tip speed limit, mm/s")
    ap.add_argument("--no-stream", action="store_true", help="skip the virtual-bus runs")
    ap.add_argument("--peer-s", type=float, default=2.0, help="bare timer peer per rate, s")
    args = ap.parse_args()
    bus_load_section()
    if not args.no_stream:
        streaming_section(args.tip_speed, args.peer_s)
    timing_section(args.pairs, args.tip_speed, (4, 16))


if __name__ == "__main__":
    main()
