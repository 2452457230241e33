"""``saroa run``: plan, time, preflight and stream to the arm, with optional fault injection.

:func:`run` plans and times in this process and streams through the control process
(:mod:`service.control`, the same one ``saroa serve`` uses): on the embedded default
(``--interface virtual`` or ``unixcan``) the simulated arm runs in a process of its own on
the unixcan bus; on ``socketcan`` the arm (real, or ``saroa sim-arm``) must already be on
the channel. Injected faults act where a real fault would: on the simulated drives (stuck
joint, feedback drops, an EMCY, a silent heartbeat, an encoder drift) through the arm's
fault-injection handle, on the setpoint stream (an organ-bound setpoint; a NaN setpoint
never reaches the loop: the control process refuses the segment), or on the host (the
control process stopped with SIGSTOP for 0.6 s, a stall of the whole loop). Bus frames are
counted from the simulated arm's own record of the wire (embedded) or by a sniffer on the
channel (socketcan).

The in-process helpers below (:func:`execute_on_rig`, :func:`wait_for_feedback`,
:func:`gc_frozen`) are what ``saroa serve`` used before the control process; they stay for
it and the benchmarks until they move onto :class:`service.control.interface.ArmControl`.
"""

from __future__ import annotations

import contextlib
import enum
import gc
import math
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers import cia402
from drivers.base import MeasuredState
from planning.kinematics import SaroaKinematics
from planning.scene import Scene
from planning.timing import Trajectory, time_parameterize
from safety import checks
from safety.config import (
    CONTROL_RATE_HZ,
    DRIVER_FEEDBACK_TIMEOUT_S,
    TIP_SPEED_MAX_MM_S,
    production_limits,
)
from service.arm_rig import ArmRig, BusSniffer, count_frames
from service.control.interface import (
    ArmControl,
    ControlConfig,
    ControlEvent,
    ControlStatus,
    EventKind,
    MonitorSpec,
    SegmentSpec,
    SimArmHandle,
    TelemetryBatch,
)
from service.planning_job import BadInput, PlanningContext, plan_between
from service.safety_shell import SafetyShell
from service.streamer import KIND_RAMP, KIND_TRAJECTORY, Execution, ExecutionResult

FloatArray = NDArray[np.float64]


class Fault(enum.Enum):
    """Injectable faults (``saroa run --inject``)."""

    ORGAN_SETPOINT = "organ-setpoint"
    PIVOT_DRIFT = "pivot-drift"
    STUCK_JOINT = "stuck-joint"
    DROP_FEEDBACK = "drop-feedback"
    DELAY_FEEDBACK = "delay-feedback"
    HEARTBEAT_LOSS = "heartbeat-loss"
    EMCY = "emcy"
    NAN_SETPOINT = "nan-setpoint"
    HOST_STALL = "host-stall"


DRIVE_FAULTS = {
    Fault.PIVOT_DRIFT,
    Fault.STUCK_JOINT,
    Fault.DROP_FEEDBACK,
    Fault.DELAY_FEEDBACK,
    Fault.HEARTBEAT_LOSS,
    Fault.EMCY,
}
"""Faults applied on the simulated drives (through :class:`SimArmHandle`)."""
HOST_STALL_S = 0.6
"""How long ``host-stall`` stops the control process (SIGSTOP, then SIGCONT)."""


def apply_drive_fault(sim: SimArmHandle, fault: Fault, nodes: tuple[int, ...]) -> None:
    """One drive-side fault on the simulated arm, as a real fault would act."""
    if fault is Fault.PIVOT_DRIFT:
        sim.drift_joint(nodes[4], 0.05)  # q5 reads 0.05 rad/s away from where it is driven
    elif fault is Fault.STUCK_JOINT:
        sim.stick_joint(nodes[0])
    elif fault is Fault.DROP_FEEDBACK:
        sim.drop_feedback(nodes[1], count=10_000)
    elif fault is Fault.DELAY_FEEDBACK:
        sim.delay_feedback(nodes[1], 0.25)
    elif fault is Fault.HEARTBEAT_LOSS:
        sim.silence_heartbeat(nodes[2])
    elif fault is Fault.EMCY:
        sim.inject_emcy(nodes[3], 0x2310)  # CiA 402: continuous over-current


def heal_drive_faults(sim: SimArmHandle, nodes: tuple[int, ...]) -> None:
    """End the communication faults after the trip, so the final state can be read."""
    sim.drop_feedback(nodes[1], count=0, probability=0.0)
    sim.delay_feedback(nodes[1], 0.0)
    sim.silence_heartbeat(nodes[2], False)
    sim.drift_joint(nodes[4], 0.0)


@dataclass
class Injector:
    """Applies one fault at ``at_s`` after the start of the execution."""

    fault: Fault
    at_s: float
    rig: ArmRig | None
    kin: SaroaKinematics
    scene: Scene
    traj_q: FloatArray
    period_s: float
    injected_cycle: int | None = None
    stall_s: float = 0.6

    @property
    def at_cycle(self) -> int:
        return max(round(self.at_s / self.period_s), 0)

    def heal(self) -> None:
        """End the communication faults after the trip, so the final state can be read."""
        sim = self.rig.sim if self.rig is not None else None
        if sim is None or self.rig is None:
            return
        nodes = self.rig.config.node_ids
        sim.drop_feedback(nodes[1], count=0, probability=0.0)
        sim.delay_feedback(nodes[1], 0.0)
        sim.silence_heartbeat(nodes[2], False)
        sim.drift_joint(nodes[4], 0.0)

    def mutate_trajectory(self) -> FloatArray:
        """Setpoint faults are baked into the stream the loop will try to send."""
        q = self.traj_q.copy()
        k = min(self.at_cycle, q.shape[0] - 1)
        if self.fault in (Fault.NAN_SETPOINT, Fault.ORGAN_SETPOINT):
            self.injected_cycle = k  # one sample per cycle: sample k goes out in cycle k
        if self.fault is Fault.NAN_SETPOINT:
            q[k:, 1] = np.nan
        elif self.fault is Fault.ORGAN_SETPOINT:
            q = np.vstack([q[:k], self._into_organ(q[k:])])
        return q

    def _into_organ(self, q_rest: FloatArray) -> FloatArray:
        """Bend the rest of the stream toward a configuration 10 mm inside the nearest organ.

        ``q(t) = (1 - w) q_traj(t) + w q_bad`` on q1..q3 (q4, q5 from f, g), ``w`` a quintic
        smooth step slow enough that velocity and acceleration stay continuous and within
        limits: the first setpoint that breaks a limit is the one that enters the organ
        clearance margin.
        """
        q_now = q_rest[0]
        tip, _, _ = self.kin.forward5(q_now[None])
        target_tip = tip[0] + np.array([0.0, 0.0, -60.0])
        organs = getattr(self.scene, "organs", ())
        if organs:  # 10 mm inside the organ surface point nearest to the tip
            best = None
            for o in organs:
                u = np.random.default_rng(0).normal(size=(4000, 3))
                u /= np.linalg.norm(u, axis=1, keepdims=True)
                surf = o.center_mm + u * o.radii_mm
                i = int(np.argmin(np.linalg.norm(surf - tip[0], axis=1)))
                d = float(np.linalg.norm(surf[i] - tip[0]))
                if best is None or d < best[0]:
                    inward = o.center_mm - surf[i]
                    best = (d, surf[i] + 10.0 * inward / np.linalg.norm(inward))
            assert best is not None
            target_tip = best[1]
        res = self.kin.ik(target_tip[None])
        q_bad = res.q5d_rad[0]
        if not np.all(np.isfinite(q_bad)):
            q_bad = q_now + np.array([0.0, 0.0, 0.0, 0.0, 0.3])
        # the quintic step's peak rate is 1.875 / T: keep the added tip speed under 8 mm/s;
        # the stream is extended (holding the trajectory's end) until the bend is complete
        # (run() times this row's trajectory at half the tip-speed limit)
        tips_rest = self.kin.tip_mm(q_rest[:, :3])
        reach_mm = float(np.max(np.linalg.norm(tips_rest - target_tip, axis=1)))
        blend_s = max(6.0, 1.875 * reach_mm / 8.0)
        n = max(q_rest.shape[0], int(blend_s / self.period_s) + 1)
        q_rest = np.vstack([q_rest, np.repeat(q_rest[-1:], n - q_rest.shape[0], axis=0)])
        x = np.clip(np.arange(n) * self.period_s / blend_s, 0.0, 1.0)[:, None]
        w = x**3 * (10.0 - 15.0 * x + 6.0 * x**2)
        q3 = (1.0 - w) * q_rest[:, :3] + w * q_bad[:3]
        return self.kin.full_config(q3)  # q4, q5 = f, g: the pivot constraint holds

    def on_cycle(self, i: int, now_s: float, sp: FloatArray | None, m: MeasuredState) -> None:
        """Drive-side faults, applied from the loop's own cycle at the injection time."""
        del now_s, sp, m
        if self.injected_cycle is None and i >= self.at_cycle:
            self.injected_cycle = i
            self._apply_once()

    def _apply_once(self) -> None:
        if self.rig is None:
            return
        sim = self.rig.sim
        nodes = self.rig.config.node_ids
        if self.fault is Fault.HOST_STALL:
            time.sleep(self.stall_s)  # the host's cycle thread stops: no SYNC, no heartbeat
            return
        if sim is None:
            return
        if self.fault is Fault.PIVOT_DRIFT:
            sim.drift_joint(nodes[4], 0.05)  # q5 reads 0.05 rad/s away from where it is driven
        elif self.fault is Fault.STUCK_JOINT:
            sim.stick_joint(nodes[0])
        elif self.fault is Fault.DROP_FEEDBACK:
            sim.drop_feedback(nodes[1], count=10_000)
        elif self.fault is Fault.DELAY_FEEDBACK:
            sim.delay_feedback(nodes[1], 0.25)
        elif self.fault is Fault.HEARTBEAT_LOSS:
            sim.silence_heartbeat(nodes[2])
        elif self.fault is Fault.EMCY:
            sim.inject_emcy(nodes[3], 0x2310)  # CiA 402: continuous over-current


@dataclass
class RunReport:
    """Everything ``saroa run --json`` prints; ``frames``: the bus frames seen (time, COB-ID,
    data), not printed."""

    data: dict[str, Any]
    frames: list[tuple[float, int, bytes]] | None = None

    @property
    def ok(self) -> bool:
        return bool(self.data.get("status") == "succeeded")


def prepare(
    ctx: PlanningContext,
    start_mm: FloatArray,
    goal_mm: FloatArray,
    *,
    planner: str,
    seed: int,
    rate_hz: float,
    tip_speed_max_mm_s: float,
    velocity_scaling: float = 1.0,
    acceleration_scaling: float = 1.0,
) -> tuple[Any, Trajectory]:
    """Plan and time; raises :class:`BadInput` with the reason when either fails."""
    report = plan_between(ctx, start_mm, goal_mm, planner, seed)
    if not report.result.ok:
        raise BadInput(f"planning failed: {report.result.reason}")
    traj = time_parameterize(
        report.result.q_rad,
        ctx.robot,
        ctx.kin,
        control_period_s=1.0 / rate_hz,
        velocity_scaling=velocity_scaling,
        acceleration_scaling=acceleration_scaling,
        tip_speed_max_mm_s=tip_speed_max_mm_s,
    )
    if not traj.ok:
        raise BadInput(f"timing failed: {traj.reason}")
    return report, traj


def prepare_default_move(
    ctx: PlanningContext,
    *,
    rate_hz: float = CONTROL_RATE_HZ,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
) -> Trajectory:
    """The scene's default move (``default_start_mm`` to ``default_goal_mm``), planned in
    joint space (seed 0) and timed at ``rate_hz``; raises :class:`BadInput` as
    :func:`prepare` does."""
    spec = ctx.scene.export()
    _, traj = prepare(
        ctx,
        np.asarray(spec["default_start_mm"], dtype=float),
        np.asarray(spec["default_goal_mm"], dtype=float),
        planner="joint",
        seed=0,
        rate_hz=rate_hz,
        tip_speed_max_mm_s=tip_speed_max_mm_s,
    )
    return traj


def trajectory_setpoints_after_frames(
    frames: list[tuple[float, int, bytes]],
    trip_sync_index: int,
    node_ids: tuple[int, ...],
    allowed_counts: list[set[int]],
) -> int:
    """RPDO targets on the wire after the trip cycle's SYNC (index ``trip_sync_index``,
    0-based, counted in ``frames``' order) that are neither the held target nor a stop-ramp
    setpoint (``allowed_counts`` per joint): setpoints of the interrupted trajectory, counted
    per frame. Frame order, not receive time, locates the trip."""
    cob_to_joint = {cia402.rpdo1_cob_id(n): j for j, n in enumerate(node_ids)}
    n = 0
    syncs = 0
    for _, cob, data in frames:
        if cob == cia402.SYNC_COB_ID:
            syncs += 1
        elif syncs > trip_sync_index and cob in cob_to_joint and len(data) >= 4:
            counts = int.from_bytes(data[:4], "little", signed=True)
            if counts not in allowed_counts[cob_to_joint[cob]]:
                n += 1
    return n


def trajectory_setpoints_after(
    rig: ArmRig,
    trip_t_s: float,
    allowed_counts: list[set[int]],
    trip_sync_index: int | None = None,
) -> int:
    """:func:`trajectory_setpoints_after_frames` on the rig's sniffer (the in-process rig).

    Without ``trip_sync_index`` the trip is located by the sniffer's receive time, which can
    over-count under load.
    """
    if rig.sniffer is None:
        return -1
    if trip_sync_index is not None:
        return trajectory_setpoints_after_frames(
            list(rig.sniffer.frames), trip_sync_index, tuple(rig.config.node_ids), allowed_counts
        )
    n = 0
    for j, node in enumerate(rig.config.node_ids):
        for _, counts in rig.sniffer.rpdo_targets_counts(node, since_s=trip_t_s):
            if counts not in allowed_counts[j]:
                n += 1
    return n


def execute_on_rig(
    rig: ArmRig,
    shell: SafetyShell,
    traj: Trajectory,
    *,
    on_cycle: Callable[[int, float, FloatArray | None, MeasuredState], None] | None = None,
    q_stream: FloatArray | None = None,
    timeout_s: float | None = None,
) -> ExecutionResult:
    """Stream ``traj`` (or ``q_stream``, a mutated copy for fault injection) and wait."""
    q = traj.q_rad if q_stream is None else q_stream
    ex = Execution(
        rig.driver,
        shell,
        q,
        traj.control_period_s,
        shell.stop_ramp_for(traj),
        on_cycle=on_cycle,
    )
    ex.start()
    limit = timeout_s if timeout_s is not None else traj.duration_s + 10.0
    result = ex.wait(limit)
    if result is None:
        ex.estop("execution timed out")
        result = ex.wait(2.0)
    assert result is not None
    return result


@contextlib.contextmanager
def gc_frozen(*, thaw: bool = True) -> Iterator[None]:
    """Freeze the heap for the motion: a full collection of a large heap holds the GIL, and
    so pauses the SYNC cycle, for tens of milliseconds. Frozen objects are never scanned,
    so the collections that still run during the motion only see new objects. (No
    ``gc.collect()`` here: that full collection is exactly the pause to avoid.)

    ``thaw=False`` (the service, which froze its start-up heap) leaves the heap frozen
    afterwards: ``gc.unfreeze()`` would thaw the start-up heap too, and the next full
    collection, whenever it came (between motions, with the simulated drives in this
    interpreter), would scan all of it (seen: 100-230 ms for a 250 k-object heap). Objects
    frozen that way are still freed by reference counting; only reference cycles among them
    wait. (Not ``gc.get_freeze_count()`` to decide: it walks the whole frozen list, 25-45 ms
    with the GIL held on such a heap.)
    """
    gc.freeze()
    try:
        yield
    finally:
        if thaw:
            gc.unfreeze()


def run(
    ctx: PlanningContext,
    start_mm: FloatArray,
    goal_mm: FloatArray,
    *,
    planner: str = "joint",
    seed: int = 0,
    rate_hz: float = CONTROL_RATE_HZ,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
    inject: Fault | None = None,
    inject_at_s: float = 1.0,
    interface: str = "virtual",
    channel: str | None = None,
    scene_arg: str | None = None,
    run_dir: str | None = None,
    realtime: bool = True,
    feedback_timeout_s: float = DRIVER_FEEDBACK_TIMEOUT_S,
) -> RunReport:
    """The whole ``saroa run`` through the control process; raises :class:`BadInput` for
    requests that cannot start, ``RuntimeError`` when the control process or the drives
    cannot (one line, for ``saroa run``'s exit code 1).

    ``feedback_timeout_s``: the driver's feedback watchdog and the simulated drives' SYNC
    loss (``[bus] feedback_timeout_s``; the monitor's feedback limit follows at 80 % of it).

    ``interface``: ``"virtual"`` or ``"unixcan"`` (the embedded default: the simulated arm
    in its own process), else a python-can interface whose ``channel`` has the arm on it.
    ``scene_arg``: the scene as the control process loads it (default: ``ctx``'s name).
    ``run_dir``: where the control process's sockets live (default: a fresh temporary one).
    """
    # the organ-bound row bends a trajectory toward an organ; timing it at half speed and
    # acceleration (velocity scaling also scales the tip-speed limit) leaves room for the
    # bend, so the organ check, not a rate check, is what trips
    slow = 0.5 if inject is Fault.ORGAN_SETPOINT else 1.0
    plan, traj = prepare(
        ctx,
        start_mm,
        goal_mm,
        planner=planner,
        seed=seed,
        rate_hz=rate_hz,
        tip_speed_max_mm_s=tip_speed_max_mm_s,
        velocity_scaling=slow,
        acceleration_scaling=slow,
    )
    return run_prepared(
        ctx,
        plan,
        traj,
        tip_speed_max_mm_s=tip_speed_max_mm_s,
        inject=inject,
        inject_at_s=inject_at_s,
        interface=interface,
        channel=channel,
        scene_arg=scene_arg,
        run_dir=run_dir,
        realtime=realtime,
        feedback_timeout_s=feedback_timeout_s,
    )


def run_prepared(
    ctx: PlanningContext,
    plan: Any,
    traj: Trajectory,
    *,
    tip_speed_max_mm_s: float = TIP_SPEED_MAX_MM_S,
    inject: Fault | None = None,
    inject_at_s: float = 1.0,
    interface: str = "virtual",
    channel: str | None = None,
    scene_arg: str | None = None,
    run_dir: str | None = None,
    realtime: bool = True,
    feedback_timeout_s: float = DRIVER_FEEDBACK_TIMEOUT_S,
) -> RunReport:
    """:func:`run` for a planned and timed trajectory (``plan``: its ``PlanReport``)."""
    rate_hz = 1.0 / traj.control_period_s
    from drivers.canopen_driver import CanopenConfig
    from safety.config import following_error_timeout_ms
    from service.control.client import ProcessArmControl

    embedded = interface in ("virtual", "unixcan")
    try:
        bus_cfg = CanopenConfig(
            sync_period_s=1.0 / rate_hz,
            following_error_timeout_ms=following_error_timeout_ms(1.0 / rate_hz),
            feedback_timeout_s=feedback_timeout_s,
        )
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    made_dir = run_dir is None
    rdir = tempfile.mkdtemp(prefix="saroa-run-") if run_dir is None else run_dir  # a key only
    cfg = ControlConfig(
        run_dir=rdir,
        monitor=MonitorSpec(scene_arg or ctx.scene.name, tip_speed_max_mm_s),
        rate_hz=rate_hz,
        interface="unixcan" if embedded else interface,
        channel=None if embedded else channel,
        simulated_arm=embedded,
        q0_rad=tuple(float(v) for v in traj.q_rad[0]),
        realtime=realtime,
        sim_sync_loss_timeout_s=feedback_timeout_s,
        driver_options={"feedback_timeout_s": feedback_timeout_s},
    )
    sniffer: BusSniffer | None = None
    arm = ProcessArmControl(cfg)
    try:
        if not embedded:
            from drivers.base import open_bus

            sniffer = BusSniffer(open_bus(interface, channel or "vcan0"))
            sniffer.start()
        res = arm.start()
        if not res.ok:
            raise RuntimeError(res.reason)
        return _run_on_control(
            arm, ctx, plan, traj, inject, inject_at_s, tip_speed_max_mm_s, bus_cfg, sniffer
        )
    finally:
        arm.close()
        if sniffer is not None:
            sniffer.stop()
        if made_dir:
            shutil.rmtree(rdir, ignore_errors=True)


SEGMENT_ID = "run-1"


def _wait_status(
    arm: ArmControl, ok: Callable[[ControlStatus], bool], timeout_s: float
) -> ControlStatus:
    t_end = time.monotonic() + timeout_s
    st = arm.status()
    while time.monotonic() < t_end and not ok(st):
        time.sleep(0.01)
        st = arm.status()
    return st


def _run_on_control(
    arm: ArmControl,
    ctx: PlanningContext,
    plan: Any,
    traj: Trajectory,
    inject: Fault | None,
    inject_at_s: float,
    tip_speed_max_mm_s: float,
    bus_cfg: Any,
    sniffer: BusSniffer | None,
) -> RunReport:
    period = traj.control_period_s
    en = arm.enable()
    if not en.ok:
        raise RuntimeError(f"enable: {en.reason}")
    st = _wait_status(arm, lambda s: s.feedback_ok and s.qd_known and not s.drive_fault, 2.0)
    limits = production_limits(period, tip_speed_max_mm_s, bus_cfg.feedback_timeout_s)
    pre = checks.preflight(traj, ctx.kin, ctx.scene, limits, st.measured_q_rad, time.monotonic())
    base: dict[str, Any] = {
        "scene": ctx.scene.name,
        "planner": plan.result.planner,
        "planning_time_s": plan.planning_time_s,
        "rate_hz": 1.0 / period,
        "bus_load": bus_cfg.bus_load.describe(),
        "sync_source": st.sync_source,
        "control_process": {"pid": st.pid, "realtime": st.realtime.to_json()},
        "preflight": SafetyShell.preflight_json(pre),
    }
    if not pre.ok:
        base.update(status="rejected", reason=pre.reason)
        return RunReport(base, _frames(arm, sniffer))
    rr = arm.reset()
    if not rr.ok:
        base.update(status="rejected", reason=f"safety monitor not reset: {rr.reason}")
        return RunReport(base)
    q_stream = traj.q_rad
    qd_stream: FloatArray | None = traj.qd_rad_s
    injected_cycle: int | None = None
    if inject in (Fault.NAN_SETPOINT, Fault.ORGAN_SETPOINT):
        assert inject is not None
        injector = Injector(inject, inject_at_s, None, ctx.kin, ctx.scene, traj.q_rad, period)
        q_stream = injector.mutate_trajectory()
        qd_stream = np.gradient(q_stream, period, axis=0) if q_stream.shape[0] > 1 else None
        injected_cycle = injector.injected_cycle
    qdd = np.asarray([lim.qdd_max_rad_s2 for lim in traj.limits_used], dtype=np.float64)
    arm.telemetry()  # the idle slots before the start
    r = arm.start_segment(SegmentSpec(SEGMENT_ID, q_stream, qdd, period, qd_stream))
    if not r.ok:
        base.update(
            status="rejected",
            reason=f"control process refused the trajectory: {r.reason}",
            trajectory_setpoints_sent=0,
            injected=None if inject is None else inject.value,
        )
        return RunReport(base)
    ev, tel, t_inj = _stream(arm, traj.duration_s, inject, inject_at_s)
    if t_inj is not None:
        mine = (tel.segment_id == SEGMENT_ID) & (tel.t_s <= t_inj)
        injected_cycle = int(tel.cycle[mine].max()) if mine.any() else 0
    sim = arm.sim
    nodes = tuple(bus_cfg.node_ids)
    if inject in DRIVE_FAULTS and sim is not None:
        heal_drive_faults(sim, nodes)
    _wait_status(arm, lambda s: s.at_rest, 2.0)
    time.sleep(0.05)
    final = arm.status()
    frames = sim.frames() if sim is not None else list(sniffer.frames) if sniffer else []
    counts = count_frames(frames)
    sim_drives = []
    if sim is not None:
        for node in sim.report()["nodes"]:
            sim_drives.append(
                {
                    "node_id": node["node_id"],
                    "state": node["state"],
                    "host_heartbeat_lost": bool(node["host_heartbeat_lost"]),
                    "emcy_codes": list(node["emcy_codes"]),
                }
            )
    summary = ev.summary or {}
    mine = tel.segment_id == SEGMENT_ID
    data: dict[str, Any] = {
        **base,
        "status": ev.outcome.value if ev.outcome is not None else "failed",
        "reason": ev.reason,
        "planned_duration_s": summary.get("planned_duration_s"),
        "achieved_duration_s": summary.get("achieved_duration_s"),
        "tracking_error_max_rad": summary.get("tracking_error_max_rad"),
        "tracking_error_rms_rad": summary.get("tracking_error_rms_rad"),
        "period_jitter_s": summary.get("period_jitter_s"),
        "late_cycles": summary.get("late_cycles"),
        "cycles_skipped": summary.get("cycles_skipped"),
        "frames_sent": counts["sync"] + counts["rpdo"] + counts["other"],
        "frames_received": counts["tpdo"] + counts["heartbeat"] + counts["emcy"],
        "frames": counts,
        "safety_event": ev.trip,
        "safety_findings": list(ev.findings),
        "injected": None if inject is None else inject.value,
        "inject_at_s": None if inject is None else inject_at_s,
        "cycles_to_reaction": None,
        "trip_cycle": ev.trip_cycle,
        "injected_cycle": injected_cycle,
        "trajectory_setpoints_after_trip": 0,
        "stop_ramp_setpoints": summary.get("stop_ramp_setpoints", 0),
        "telemetry": {"cycles": int(np.sum(mine)), "dropped": tel.dropped, "torn": tel.torn},
        "final_joint_velocities_rad_s": [float(v) for v in final.measured_qd_rad_s],
        "final_joint_positions_rad": [float(v) for v in final.measured_q_rad],
        "sim_drives": sim_drives,
    }
    if injected_cycle is not None and ev.trip_cycle is not None:
        data["cycles_to_reaction"] = int(ev.trip_cycle - injected_cycle)
    if ev.trip_cycle is not None and ev.first_sync_index is not None:
        allowed = allowed_after_trip_counts(tel, ev.trip_cycle, bus_cfg)
        data["trajectory_setpoints_after_trip"] = trajectory_setpoints_after_frames(
            frames, ev.first_sync_index + ev.trip_cycle, nodes, allowed
        )
    return RunReport(data, frames)


def _frames(arm: ArmControl, sniffer: BusSniffer | None) -> list[tuple[float, int, bytes]]:
    if arm.sim is not None:
        return arm.sim.frames()
    return list(sniffer.frames) if sniffer is not None else []


def _stream(
    arm: ArmControl, duration_s: float, inject: Fault | None, inject_at_s: float
) -> tuple[ControlEvent, TelemetryBatch, float | None]:
    """Wait for the segment's end, draining telemetry, and apply a drive or host fault
    ``inject_at_s`` after its first cycle. (its end event, every slot, the injection time)"""
    from service.control.ring import concat_batches

    batches: list[TelemetryBatch] = []
    t0: float | None = None
    t_inj: float | None = None
    due = inject in DRIVE_FAULTS or inject is Fault.HOST_STALL
    deadline = time.monotonic() + duration_s + 15.0
    ev: ControlEvent | None = None
    while ev is None:
        b = arm.telemetry()
        batches.append(b)
        if t0 is None:
            mine = b.segment_id == SEGMENT_ID
            if mine.any():
                t0 = float(b.t_s[mine][0])
        if due and t_inj is None and t0 is not None and time.monotonic() >= t0 + inject_at_s:
            t_inj = _apply(arm, inject)
        for e in arm.events():
            if e.kind is EventKind.SEGMENT_ENDED and e.segment_id == SEGMENT_ID:
                ev = e
            elif e.kind is EventKind.CONTROL_LOST:
                raise RuntimeError(f"the control process was lost mid-motion: {e.reason}")
        if ev is None and time.monotonic() > deadline:
            arm.quick_stop("saroa run: the execution timed out")
            deadline = time.monotonic() + 5.0
            due = False
        time.sleep(0.002)
    batches.append(arm.telemetry())
    return ev, concat_batches(batches), t_inj


def _apply(arm: ArmControl, fault: Fault | None) -> float:
    """Apply a drive or host fault now; when it took effect (``time.monotonic()``)."""
    if fault is Fault.HOST_STALL:
        pid = arm.status().pid
        t = time.monotonic()
        os.kill(pid, signal.SIGSTOP)  # the whole control process stops: no SYNC, no heartbeat
        try:
            time.sleep(HOST_STALL_S)
        finally:
            os.kill(pid, signal.SIGCONT)
        return t
    sim = arm.sim
    if fault is not None and sim is not None:
        apply_drive_fault(sim, fault, (1, 2, 3, 4, 5))
        return sim.last_applied_t_s  # the arm's own time: not this process's scheduling
    return time.monotonic()


def allowed_after_trip_counts(tel: TelemetryBatch, trip_cycle: int, bus_cfg: Any) -> list[set[int]]:
    """Per joint, the RPDO targets that may legitimately appear after a trip: the held
    last trajectory setpoint and every stop-ramp setpoint (encoder counts), from the
    segment's telemetry."""
    mine = tel.segment_id == SEGMENT_ID
    cyc, kind, sp = tel.cycle[mine], tel.kind[mine], tel.setpoint_rad[mine]
    rows = [int(i) for i in np.flatnonzero((kind == KIND_TRAJECTORY) & (cyc <= trip_cycle))[-1:]]
    rows += [int(i) for i in np.flatnonzero(kind == KIND_RAMP)]
    out: list[set[int]] = [set() for _ in range(5)]
    for i in rows:
        for j in range(5):
            v = float(sp[i, j])
            if math.isfinite(v):
                out[j].add(bus_cfg.scales[j].rad_to_counts(v, quantity="setpoint"))
    return out


def wait_for_feedback(rig: ArmRig, timeout_s: float = 2.0) -> None:
    """Block until every joint has reported and every drive looks healthy (or the timeout:
    the caller's checks then report what is wrong)."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        m = rig.driver.read_state()
        if m.ok and m.qd_known and not rig.driver.drive_status().fault:
            return
        time.sleep(0.005)


def settle(rig: ArmRig, timeout_s: float) -> MeasuredState:
    """Wait until the measured velocities are ~0 (or the timeout); the last state."""
    t_end = time.monotonic() + timeout_s
    m = rig.driver.read_state()
    while time.monotonic() < t_end:
        m = rig.driver.read_state()
        if m.qd_known and bool(np.all(np.abs(m.qd_rad_s) < 1e-3)):
            time.sleep(0.05)
            m2 = rig.driver.read_state()
            if m2.qd_known and bool(np.all(np.abs(m2.qd_rad_s) < 1e-3)):
                return m2
        time.sleep(0.01)
    return m
