"""Safety check costs: per control cycle along real trajectories, and the preflight.

Run: ``.venv/bin/python -m benchmarks.safety [--repeat R] [--pairs N]``.
All figures come from this run on this machine; compare rows of the same run.

1. **Per cycle.** Along each paper scene's default trajectory (joint planner, timed at
   250 Hz), two sets of inputs, each replayed ``--repeat`` times through what the safety
   shell runs per cycle (``service.safety_shell``): ``check_measured``,
   ``SafetyMonitor.step``, ``check_setpoint``, ``step``, ``gate_setpoint``; once as those
   calls and once through ``SafetyShell.on_feedback`` + ``on_setpoint`` themselves (a fresh
   monitor and shell, reset, per replay).

   * *constructed*: one cycle per trajectory sample, ``MeasuredState`` / ``DriveStatus``
     built from the ``drivers.base`` dataclasses as a healthy arm on time reports them
     (:func:`constructed_cycles`). Deterministic: the headline figure.
   * *recorded*: the trajectory streamed once on the virtual bus (``open_rig``: simulated
     arm, ``CanopenArmDriver``) through a pass-through guard that records what the loop
     hands a guard each cycle: the driver's own ``MeasuredState`` and ``DriveStatus``, the
     commanded and the new setpoint, the loop's time and the cycle's lateness. Cycles the
     checks would stop on (a SOFT or HARD finding: on this shared machine, host stalls past
     the 40 ms feedback-age or the 30 ms deadline limit, and every cycle after the driver's
     watchdog trips) are left out and counted, so both sets exercise the normal path of
     the checks (warnings included), as in a run where nothing trips.

   Each cycle also times the machine-noise peers: one ``np.dot`` of two (5,) arrays, and
   ``PEER_CALLS`` of them in a row (a job about as long as the checks, so as likely to be
   preempted: its p99/p50 shows how much of a p99 is this shared machine, not the checks).
   The heap is frozen as in the streaming loop (``service.run_job.gc_frozen``). The rows
   "per-cycle min of the replays" take each cycle's fastest replay: what the cycle's data
   costs (e.g. the exact ellipsoid distances near an organ), with most preemption by other
   processes filtered out; a p99 there is the checks', not the machine's.
3. **Realignment** (printed last). ``--knocks`` configurations per scene, each joint up to
   0.005 or 0.01 rad off the default start (as a quick stop leaves the arm): the starting pivot
   error, how many ``planning.realign.plan_realignment`` moves pass
   ``safety.realign.preflight_realignment`` (and how many keep the tip), the tip's largest
   shift, the move's duration, and the cost of planning and preflight (peer: a normal
   preflight of the same move).
2. **Preflight.** ``safety.checks.preflight`` on the timed trajectories of each scene's
   default path and of random pairs (250 Hz; the default path also at 1 kHz): ms per call
   and us per sample, with one vectorised ``SaroaKinematics.forward5`` over the same samples
   as the peer.
"""

from __future__ import annotations

import argparse
import functools
import os
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from drivers.base import (
    DriveHealth,
    DriveStatus,
    FeedbackStatus,
    MeasuredState,
    NodeStatus,
)
from drivers.canopen_driver import CanopenConfig
from drivers.cia402 import Cia402State, NmtState, PositionScale, encode_statusword
from planning import timing
from planning.evaluation import sample_pairs
from planning.scene import BUILTIN_SCENES
from safety.checks import check_measured, check_setpoint, preflight
from safety.config import SafetyLimits
from safety.events import Severity
from safety.monitor import MonitorInputs, SafetyMonitor
from service.arm_rig import open_rig
from service.planning_job import PlanningContext, plan_between
from service.run_job import gc_frozen, wait_for_feedback
from service.safety_shell import SafetyShell, timing_limits
from service.streamer import ALLOW, Execution, GuardDecision

FloatArray = NDArray[np.float64]
TARGET_P99_US = 100.0
RATE_HZ = 250.0
TIP_SPEED_MM_S = 20.0
PEER_CALLS = 40


# --------------------------------------------------------------------------- recording


@dataclass(frozen=True)
class Cycle:
    """What the loop handed the guard in one cycle."""

    measured: MeasuredState
    drive: DriveStatus
    commanded_q_rad: FloatArray | None
    t_s: float
    lateness_s: float
    setpoint_q_rad: FloatArray | None = None
    prev_q_rad: FloatArray | None = None


class RecordingGuard:
    """A pass-through :class:`service.streamer.CycleGuard` that records its inputs."""

    def __init__(self) -> None:
        self.streaming = False
        self.cycles: list[Cycle] = []

    def on_feedback(
        self,
        measured: MeasuredState,
        drive: DriveStatus,
        commanded_q_rad: FloatArray | None,
        t_s: float,
        lateness_s: float,
    ) -> GuardDecision:
        self.cycles.append(Cycle(measured, drive, commanded_q_rad, t_s, lateness_s))
        return ALLOW

    def on_setpoint(
        self, q_rad: FloatArray, prev_q_rad: FloatArray | None, dt_s: float, t_s: float
    ) -> GuardDecision:
        del dt_s, t_s
        c = self.cycles[-1]
        self.cycles[-1] = Cycle(
            c.measured, c.drive, c.commanded_q_rad, c.t_s, c.lateness_s, q_rad, prev_q_rad
        )
        return ALLOW


def record_cycles(ctx: PlanningContext, traj: timing.Trajectory) -> tuple[list[Cycle], str]:
    """Stream ``traj`` on the virtual bus and return the recorded cycles and the outcome."""
    period = traj.control_period_s
    rig = open_rig(ctx.robot, rate_hz=1.0 / period, q0_rad=traj.q_rad[0])
    try:
        rig.driver.start()
        rig.driver.enable()
        wait_for_feedback(rig)
        guard = RecordingGuard()
        shell = SafetyShell.for_context(ctx, period, TIP_SPEED_MM_S)
        ex = Execution(rig.driver, guard, traj.q_rad, period, shell.stop_ramp_for(traj))
        with gc_frozen():
            ex.start()
            result = ex.wait(traj.duration_s + 10.0)
            if result is None:
                ex.estop("benchmark: execution timed out")
                result = ex.wait(2.0)
        outcome = "no result" if result is None else f"{result.outcome.value}: {result.reason}"
        return guard.cycles, outcome
    finally:
        rig.close()


def clean_cycles(
    cycles: list[Cycle], ctx: PlanningContext, limits: SafetyLimits
) -> tuple[list[Cycle], int, str]:
    """The cycles with setpoints that the checks pass without a SOFT or HARD finding (on this
    shared machine those are host stalls: a feedback age past 40 ms, a 30 ms late cycle, and
    every cycle after the driver's watchdog trips). Returns them, the number left out and
    the first reason for leaving one out."""
    period_s = limits.control_period_s
    kin, scene = ctx.kin, ctx.scene
    out: list[Cycle] = []
    skipped = 0
    first_reason = ""
    prev_drive: DriveStatus | None = None
    prev_qd: FloatArray | None = None
    for c in cycles:
        sp = c.setpoint_q_rad
        if sp is None:
            continue
        t = c.t_s
        prev = c.prev_q_rad if c.prev_q_rad is not None else np.asarray(c.measured.q_rad)
        ev = check_measured(
            c.measured,
            c.commanded_q_rad,
            c.drive,
            kin,
            scene,
            limits,
            t,
            c.lateness_s,
            prev_drive=prev_drive,
        )
        ev += check_setpoint(sp, prev, period_s, kin, scene, limits, t, prev_qd_rad_s=prev_qd)
        stop = [e for e in ev if e.severity >= Severity.SOFT]
        if stop:
            if not first_reason:
                first_reason = f"first at cycle {len(out) + skipped}: {stop[0].reason}"
            skipped += 1
            continue
        prev_drive, prev_qd = c.drive, (sp - prev) / period_s
        out.append(c)
    return out, skipped, first_reason


def constructed_cycles(
    traj: timing.Trajectory, scales: tuple[PositionScale, ...], t0_s: float
) -> list[Cycle]:
    """Cycles built from ``drivers.base`` dataclasses along ``traj``, one per sample, as a
    healthy arm on time would give them: the measurement answers the setpoint of two cycles
    before (one SYNC to the drive, one back), quantised to encoder counts; velocity by
    finite difference over the last four samples (as ``DriveTracker``); feedback half a
    period old; heartbeats (50 ms) of every age; OPERATION ENABLED; no EMCY, no errors."""
    period = traj.control_period_s
    q = np.asarray(traj.q_rad)
    cpr = np.asarray([sc.counts_per_rad for sc in scales])
    q_meas = np.round(q * cpr) / cpr
    sw = tuple([encode_statusword(Cia402State.OPERATION_ENABLED)] * 5)
    states = tuple([Cia402State.OPERATION_ENABLED] * 5)
    out: list[Cycle] = []
    for k in range(q.shape[0]):
        t = t0_s + k * period
        i = max(k - 2, 0)
        j = max(i - 3, 0)
        qd = (q_meas[i] - q_meas[j]) / (period * max(i - j, 1))
        age = np.full(5, 0.5 * period)
        measured = MeasuredState(
            FeedbackStatus.OK, "ok", t - 0.5 * period, q_meas[i], qd, True, sw, states, age
        )
        nodes = tuple(
            NodeStatus(
                node_id=n + 1,
                nmt_state=NmtState.OPERATIONAL,
                heartbeat_age_s=(t + 0.01 * n) % 0.05,
                heartbeat_lost=False,
                feedback_age_s=0.5 * period,
                feedback_stale=False,
                statusword=sw[n],
                cia402_state=Cia402State.OPERATION_ENABLED,
                following_error=False,
                fault=False,
                emcy_active=False,
            )
            for n in range(5)
        )
        drive = DriveStatus(DriveHealth.OK, "ok", t, nodes, ())
        commanded = q[k - 1] if k > 0 else None
        out.append(Cycle(measured, drive, commanded, t, 0.0, q[k], commanded))
    return out


# --------------------------------------------------------------------------- replay


@dataclass
class CycleCosts:
    """Per-cycle wall times, ns."""

    measured: list[int]
    setpoint: list[int]
    monitor: list[int]
    total: list[int]
    shell: list[int]
    peer: list[int]
    peer_long: list[int]
    events: int = 0
    closed_gate: int = 0
    final_state: str = ""
    shell_final_state: str = ""


def _reset_monitor(
    monitor: SafetyMonitor, first: Cycle, ctx: PlanningContext, lim: SafetyLimits
) -> None:
    ev = check_measured(first.measured, None, first.drive, ctx.kin, ctx.scene, lim, first.t_s, 0.0)
    monitor.step(MonitorInputs(measured_events=ev, at_rest=True), first.t_s)
    res = monitor.reset(first.t_s)
    if not res.ok:
        raise RuntimeError(f"monitor not reset: {res.reason}")


def replay(
    ctx: PlanningContext, cycles: list[Cycle], limits: SafetyLimits, repeat: int
) -> CycleCosts:
    """Time the shell's per-cycle sequence on ``cycles``, ``repeat`` times over."""
    kin, scene = ctx.kin, ctx.scene
    dt = limits.control_period_s
    costs = CycleCosts([], [], [], [], [], [], [])
    a = np.linspace(0.1, 0.5, 5)
    b = np.linspace(0.2, 0.6, 5)
    now = time.perf_counter_ns
    first = cycles[0]
    monitor = SafetyMonitor(limits, t_s=first.t_s - dt)
    shell = SafetyShell(kin, scene, limits, t_s=first.t_s - dt)
    for _rep in range(repeat):
        # each replay is a fresh execution: new monitor and shell, reset at the start
        monitor = SafetyMonitor(limits, t_s=first.t_s - dt)
        _reset_monitor(monitor, first, ctx, limits)
        shell = SafetyShell(kin, scene, limits, t_s=first.t_s - dt)
        reset = shell.reset(first.measured, first.drive, first.t_s)
        if not reset.ok:
            raise RuntimeError(f"shell not reset: {reset.reason}")
        prev_drive: DriveStatus | None = None
        prev_qd: FloatArray | None = None
        for c in cycles:
            t = c.t_s
            sp = c.setpoint_q_rad
            assert sp is not None
            prev = c.prev_q_rad if c.prev_q_rad is not None else np.asarray(c.measured.q_rad)
            p0 = now()
            np.dot(a, b)
            p1 = now()
            for _ in range(PEER_CALLS):
                np.dot(a, b)
            p2 = now()
            t0 = now()
            m_ev = check_measured(
                c.measured,
                c.commanded_q_rad,
                c.drive,
                kin,
                scene,
                limits,
                t,
                c.lateness_s,
                prev_drive=prev_drive,
            )
            t1 = now()
            monitor.step(MonitorInputs(measured_events=m_ev, at_rest=False), t)
            t2 = now()
            s_ev = check_setpoint(sp, prev, dt, kin, scene, limits, t, prev_qd_rad_s=prev_qd)
            t3 = now()
            monitor.step(MonitorInputs(setpoint_events=s_ev, setpoint_q_rad=sp), t)
            send = monitor.gate_setpoint(sp)
            t4 = now()
            if send:
                prev_qd = (sp - prev) / dt
            prev_drive = c.drive
            shell.streaming = True
            s0 = now()
            shell.on_feedback(c.measured, c.drive, c.commanded_q_rad, t, c.lateness_s)
            shell.on_setpoint(sp, c.prev_q_rad, dt, t)
            s1 = now()
            costs.peer.append(p1 - p0)
            costs.peer_long.append(p2 - p1)
            costs.measured.append(t1 - t0)
            costs.setpoint.append(t3 - t2)
            costs.monitor.append((t2 - t1) + (t4 - t3))
            costs.total.append(t4 - t0)
            costs.shell.append(s1 - s0)
            costs.events += len(m_ev) + len(s_ev)
            costs.closed_gate += not send
    costs.final_state = _state(monitor)
    costs.shell_final_state = _state(shell.monitor)
    return costs


def _state(monitor: SafetyMonitor) -> str:
    cause = monitor.cause
    if monitor.latched and cause is not None:
        return f"{monitor.state.value} ({cause.reason})"
    return monitor.state.value


def _min_over_replays(ns: list[int], repeat: int) -> list[int]:
    """Each cycle's smallest time over the replays (``ns`` is replay-major): the cost the
    cycle's data asks for, with most of the preemption by other processes filtered out."""
    a = np.asarray(ns, dtype=np.int64).reshape(repeat, -1)
    return [int(v) for v in a.min(axis=0)]


def _pct_us(ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e3
    return (float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max()))


def per_cycle_section(repeat: int) -> None:
    """Per scene: constructed cycles along the default trajectory, and cycles recorded on
    the virtual bus streaming it; both replayed through the checks."""
    print(
        f"== per-cycle safety checks ({RATE_HZ:g} Hz, heap frozen; target p99 <= "
        f"{TARGET_P99_US:g} us)"
    )
    print(f"  machine: {os.cpu_count()} cores, 1-min load average {os.getloadavg()[0]:.2f}")
    scales = CanopenConfig().scales
    for name in BUILTIN_SCENES:
        ctx = PlanningContext.open(name)
        traj = _default_trajectory(ctx, 1.0 / RATE_HZ)
        limits = timing_limits(traj.control_period_s, TIP_SPEED_MM_S)
        built = constructed_cycles(traj, scales, 1000.0)
        recorded, outcome = record_cycles(ctx, traj)
        cycles, skipped, why = clean_cycles(recorded, ctx, limits)
        print(
            f"  {name}: constructed {len(built)} cycles; recorded {len(recorded)} cycles on the "
            f"virtual bus ({outcome})"
        )
        if skipped:
            print(f"    recorded: left out {skipped} cycles the checks would stop on ({why})")
        sets = [("constructed", built)]
        if len(cycles) >= 10:
            sets.append(("recorded", cycles))
        costs = [(label, len(cs) * repeat, replay(ctx, cs, limits, repeat)) for label, cs in sets]
        head = "".join(f" | {f'{label} x{n}':>24s}" for label, n, _ in costs)
        print(f"    {'':44s}{head}")
        sub = "".join(f" | {'p50':>7s} {'p99':>7s} {'max':>8s}" for _ in costs)
        print(f"    {'per cycle, us':44s}{sub}")
        fields = (
            ("check_measured", "measured"),
            ("check_setpoint", "setpoint"),
            ("monitor: 2 x step + gate_setpoint", "monitor"),
            ("cycle: all of the above", "total"),
            ("SafetyShell.on_feedback + on_setpoint", "shell"),
            ("peer: np.dot of two (5,) arrays", "peer"),
            (f"peer: {PEER_CALLS} x that np.dot (cycle-sized job)", "peer_long"),
        )
        for label, attr in fields:
            cells = ""
            for _, _, c in costs:
                p50, p99, mx = _pct_us(getattr(c, attr))
                cells += f" | {p50:7.1f} {p99:7.1f} {mx:8.1f}"
            print(f"    {label:44s}{cells}")
        for label, attr in (("cycle", "total"), ("shell", "shell"), ("peer x40", "peer_long")):
            cells = ""
            for _, _, c in costs:
                p50, p99, mx = _pct_us(_min_over_replays(getattr(c, attr), repeat))
                cells += f" | {p50:7.1f} {p99:7.1f} {mx:8.1f}"
            print(f"    {f'{label}, per-cycle min of the {repeat} replays':44s}{cells}")
        for label, _, c in costs:
            _, p99_total, _ = _pct_us(c.total)
            _, p99_shell, _ = _pct_us(c.shell)
            _, p99_min, _ = _pct_us(_min_over_replays(c.shell, repeat))
            verdict = "within" if max(p99_total, p99_shell) <= TARGET_P99_US else "ABOVE"
            verdict_min = "within" if p99_min <= TARGET_P99_US else "ABOVE"
            print(
                f"    {label}: p99 {verdict} the {TARGET_P99_US:g} us target ({verdict_min} on the "
                f"per-cycle minima); events during the "
                f"replay {c.events}, gate closed {c.closed_gate} times; monitor ends "
                f"{c.final_state}, the shell's {c.shell_final_state}"
            )


# --------------------------------------------------------------------------- preflight


def _default_trajectory(ctx: PlanningContext, period_s: float) -> timing.Trajectory:
    d = ctx.scene.export()
    start = np.asarray(d["default_start_mm"], dtype=np.float64)
    goal = np.asarray(d["default_goal_mm"], dtype=np.float64)
    res = plan_between(ctx, start, goal, "joint", 0).result
    if not res.ok:
        raise RuntimeError(f"{ctx.scene.name} default: planning failed: {res.reason}")
    traj = timing.time_parameterize(
        res.q_rad, ctx.robot, ctx.kin, control_period_s=period_s, tip_speed_max_mm_s=TIP_SPEED_MM_S
    )
    if not traj.ok:
        raise RuntimeError(f"{ctx.scene.name} default: timing failed: {traj.reason}")
    return traj


def _median_s(fn: Callable[[], object], repeat: int) -> float:
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def preflight_section(pairs: int, repeat: int) -> None:
    """Preflight of each scene's default trajectory and of random pairs' trajectories."""
    print(f"== preflight (median of {repeat} calls per trajectory; peer: one forward5 call)")
    print(
        f"    {'trajectory':40s} {'samples':>7s} {'ok':>3s} {'preflight ms':>12s} "
        f"{'us/sample':>9s} {'forward5 ms':>11s} {'ratio':>6s}"
    )
    for name in BUILTIN_SCENES:
        ctx = PlanningContext.open(name)
        trajs: list[tuple[str, timing.Trajectory]] = [
            (f"{name} default, {RATE_HZ:g} Hz", _default_trajectory(ctx, 1.0 / RATE_HZ)),
            (f"{name} default, 1000 Hz", _default_trajectory(ctx, 1e-3)),
        ]
        rng = np.random.default_rng(21)
        for i, (a, b) in enumerate(sample_pairs(ctx.kin, ctx.scene, pairs, rng, 3.0)):
            res = plan_between(ctx, a, b, "joint", 0).result
            if not res.ok:
                continue
            tr = timing.time_parameterize(
                res.q_rad, ctx.robot, ctx.kin, tip_speed_max_mm_s=TIP_SPEED_MM_S
            )
            if tr.ok:
                trajs.append((f"{name} pair {i}, {RATE_HZ:g} Hz", tr))
        pair_rows: list[tuple[int, float, float]] = []
        for label, tr in trajs:
            limits = timing_limits(tr.control_period_s, TIP_SPEED_MM_S)
            q0 = np.asarray(tr.q_rad[0])
            rep = preflight(tr, ctx.kin, ctx.scene, limits, q0, 0.0)
            run_pre = functools.partial(preflight, tr, ctx.kin, ctx.scene, limits, q0, 0.0)
            t_pre = _median_s(run_pre, repeat)
            t_fk = _median_s(functools.partial(ctx.kin.forward5, np.asarray(tr.q_rad)), repeat)
            k = int(tr.q_rad.shape[0])
            if " pair " in label:
                pair_rows.append((k, t_pre, t_fk))
                if not rep.ok:
                    print(f"    {label}: preflight rejected: {rep.reason}")
                continue
            print(
                f"    {label:40s} {k:7d} {'yes' if rep.ok else 'NO':>3s} {t_pre * 1e3:12.2f} "
                f"{t_pre / k * 1e6:9.2f} {t_fk * 1e3:11.3f} {t_pre / t_fk:6.0f}"
            )
            if not rep.ok:
                print(f"      rejected: {rep.reason}")
        if pair_rows:
            v = np.asarray(pair_rows)
            per = v[:, 1] / v[:, 0] * 1e6
            print(
                f"    {f'{name}: {len(v)} random pairs (median)':40s} {int(np.median(v[:, 0])):7d}"
                f" {'':>3s} {np.median(v[:, 1]) * 1e3:12.2f} {np.median(per):9.2f} "
                f"{np.median(v[:, 2]) * 1e3:11.3f} {np.median(v[:, 1] / v[:, 2]):6.0f}"
            )


def realign_section(knocks: int) -> None:
    """Realignment after a quick stop: random knocks off the pivot, planned and preflighted."""
    import re

    from planning.realign import plan_realignment
    from safety.realign import preflight_realignment

    print(
        f"== realignment ({knocks} knocks per scene and size: each joint off by up to the "
        "size at rest, as a quick stop leaves it (the e2e jam and estop leave 4-5 mm); "
        "peer: one normal preflight of the same move)"
    )
    print(
        f"    {'scene, knock':28s} {'e0 mm p50/max':>14s} {'ok':>5s} {'keep_tip':>8s} "
        f"{'tip shift mm p50/p95':>21s} {'s p50':>6s} {'plan ms':>8s} {'preflight ms':>12s} "
        f"{'peer ms':>8s}"
    )
    for name, size in [(n, k) for n in BUILTIN_SCENES for k in (0.005, 0.01)]:
        ctx = PlanningContext.open(name)
        limits = timing_limits(1.0 / RATE_HZ, TIP_SPEED_MM_S)
        q_home = ctx.kin.ik_one(np.asarray(ctx.scene.export()["default_start_mm"]))
        rng = np.random.default_rng(5)
        e0s, shifts, durs, t_plan, t_pre, t_peer = [], [], [], [], [], []
        ok = keep = 0
        refused: dict[str, int] = {}
        for _ in range(knocks):
            q0 = q_home + rng.uniform(-size, size, 5)
            e0s.append(float(ctx.kin.pivot_error_mm(q0[None])[0]))
            t0 = time.perf_counter()
            plan = plan_realignment(q0, ctx.kin, ctx.robot, control_period_s=1.0 / RATE_HZ)
            t_plan.append(time.perf_counter() - t0)
            if not plan.ok or plan.trajectory is None:
                refused[plan.status.value] = refused.get(plan.status.value, 0) + 1
                continue
            tr = plan.trajectory
            t0 = time.perf_counter()
            rep, _ = preflight_realignment(tr, ctx.kin, ctx.scene, limits, q0, 0.0)
            t_pre.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            preflight(tr, ctx.kin, ctx.scene, limits, q0, 0.0)
            t_peer.append(time.perf_counter() - t0)
            if not rep.ok:
                why = re.sub(r"\d+\.\d+", "#", rep.reason.split(" at t=")[0])
                refused[why] = refused.get(why, 0) + 1
                continue
            ok += 1
            keep += plan.strategy == "keep_tip"
            shifts.append(plan.tip_shift_max_mm)
            durs.append(tr.duration_s)
        sh = np.asarray(shifts) if shifts else np.full(1, np.nan)
        label = f"{name}, {size:g} rad"
        print(
            f"    {label:28s} {np.median(e0s):6.2f}/{np.max(e0s):<7.2f} {ok:5d} {keep:8d} "
            f"{np.median(sh):10.2f}/{np.percentile(sh, 95):<10.2f} "
            f"{np.median(durs) if durs else float('nan'):6.2f} {np.median(t_plan) * 1e3:8.1f} "
            f"{np.median(t_pre) * 1e3:12.2f} {np.median(t_peer) * 1e3:8.2f}"
        )
        for why, n in sorted(refused.items(), key=lambda kv: -kv[1]):
            print(f"      refused {n}: {why}")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeat", type=int, default=3, help="replays of the recorded cycles")
    ap.add_argument("--pairs", type=int, default=5, help="random pairs per scene (preflight)")
    ap.add_argument("--preflight-repeat", type=int, default=7)
    ap.add_argument("--knocks", type=int, default=100, help="realignment cases per scene")
    args = ap.parse_args()
    timing.preload()
    per_cycle_section(args.repeat)
    preflight_section(args.pairs, args.preflight_repeat)
    realign_section(args.knocks)


if __name__ == "__main__":
    main()
