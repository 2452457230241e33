"""``saroa run``: plan, time, preflight and stream to the arm, with optional fault injection.

The embedded default runs everything in this process: the simulated arm on python-can's
virtual bus, the CANopen driver, the safety monitor and the streaming loop. Injected faults
act where a real fault would: on the simulated drives (stuck joint, feedback drops, an EMCY,
a silent heartbeat, an encoder drift), on the setpoint stream (an organ-bound or NaN
setpoint), or on the host (a stall of the cycle thread).
"""

from __future__ import annotations

import contextlib
import enum
import gc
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
from service.arm_rig import ArmRig, open_rig
from service.planning_job import BadInput, PlanningContext, plan_between
from service.safety_shell import SafetyShell
from service.streamer import Execution, ExecutionResult, Outcome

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


@dataclass
class Injector:
    """Applies one fault at ``at_s`` after the start of the execution."""

    fault: Fault
    at_s: float
    rig: ArmRig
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
        sim = self.rig.sim
        if sim is None:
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
    """Everything ``saroa run --json`` prints."""

    data: dict[str, Any]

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
    ctx: PlanningContext, *, rate_hz: float = 250.0, tip_speed_max_mm_s: float = 20.0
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


def trajectory_setpoints_after(
    rig: ArmRig,
    trip_t_s: float,
    allowed_counts: list[set[int]],
    trip_sync_index: int | None = None,
) -> int:
    """RPDO targets seen on the bus after the trip that are neither the held target nor a
    stop-ramp setpoint: setpoints of the interrupted trajectory (counted per frame).

    With ``trip_sync_index`` the trip is located by frame order (the RPDOs that follow the
    trip cycle's SYNC on the wire), which does not depend on when the sniffer's thread read
    the frames; otherwise by the sniffer's receive time, which can over-count under load.
    """
    if rig.sniffer is None:
        return -1
    cob_to_joint = {cia402.rpdo1_cob_id(n): j for j, n in enumerate(rig.config.node_ids)}
    n = 0
    if trip_sync_index is not None:
        syncs = 0
        for _, cob, data in list(rig.sniffer.frames):
            if cob == cia402.SYNC_COB_ID:
                syncs += 1
            elif syncs > trip_sync_index and cob in cob_to_joint and len(data) >= 4:
                counts = int.from_bytes(data[:4], "little", signed=True)
                if counts not in allowed_counts[cob_to_joint[cob]]:
                    n += 1
        return n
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
    rate_hz: float = 250.0,
    tip_speed_max_mm_s: float = 20.0,
    inject: Fault | None = None,
    inject_at_s: float = 1.0,
    interface: str = "virtual",
    channel: str | None = None,
) -> RunReport:
    """The whole ``saroa run``; raises :class:`BadInput` for requests that cannot start.

    On ``interface="virtual"`` the simulated arm runs in this process; on any other
    interface the arm (real, or ``saroa sim-arm``) must already be on ``channel``.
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
    try:
        rig = open_rig(
            ctx.robot,
            rate_hz=rate_hz,
            q0_rad=traj.q_rad[0],
            interface=interface,
            channel=channel,
            simulated_arm=interface == "virtual",
        )
    except ValueError as exc:
        raise BadInput(str(exc)) from exc
    try:
        with gc_frozen():  # from the first SYNC on: no full collection may pause the cycle
            return _run_on(rig, ctx, plan, traj, inject, inject_at_s, tip_speed_max_mm_s)
    finally:
        rig.close()


def _run_on(
    rig: ArmRig,
    ctx: PlanningContext,
    plan: Any,
    traj: Trajectory,
    inject: Fault | None,
    inject_at_s: float,
    tip_speed_max_mm_s: float,
) -> RunReport:
    shell = SafetyShell.for_context(ctx, traj.control_period_s, tip_speed_max_mm_s)
    rig.driver.start()
    rig.driver.enable()
    wait_for_feedback(rig)
    measured = rig.driver.read_state()
    pre = shell.preflight(traj, measured.q_rad, time.monotonic())
    base: dict[str, Any] = {
        "scene": ctx.scene.name,
        "planner": plan.result.planner,
        "planning_time_s": plan.planning_time_s,
        "rate_hz": 1.0 / traj.control_period_s,
        "bus_load": rig.config.bus_load.describe(),
        "sync_source": rig.driver.sync_source.description,
        "preflight": shell.preflight_json(pre),
    }
    if not pre.ok:
        base.update(status="rejected", reason=pre.reason)
        return RunReport(base)
    reset = shell.reset(rig.driver.read_state(), rig.driver.drive_status(), time.monotonic())
    if not reset.ok:
        base.update(status="rejected", reason=f"safety monitor not reset: {reset.reason}")
        return RunReport(base)
    injector = None
    q_stream = None
    if inject is not None:
        injector = Injector(
            inject, inject_at_s, rig, ctx.kin, ctx.scene, traj.q_rad, traj.control_period_s
        )
        q_stream = injector.mutate_trajectory()
    result = execute_on_rig(
        rig, shell, traj, on_cycle=injector.on_cycle if injector else None, q_stream=q_stream
    )
    summary = result.summary(traj.q_rad)
    trip_t = None
    if result.trip_cycle is not None:
        trip_t = float(result.log.t_cycle_s[min(result.trip_cycle, result.log.n - 1)])
    # let the arm come to rest, then read its final velocities
    if injector is not None:
        injector.heal()
    final = settle(rig, 2.0)
    counts = rig.sniffer.counts() if rig.sniffer is not None else {}
    sim_drives = []
    if rig.sim is not None:
        for node in rig.config.node_ids:
            drv = rig.sim.drive(node)
            sim_drives.append(
                {
                    "node_id": node,
                    "state": drv.state.value,
                    "host_heartbeat_lost": bool(drv.host_heartbeat_lost),
                    "emcy_codes": [f"0x{e.error_code:04X}" for e in drv.emcy_sent],
                }
            )
    status = result.outcome.value
    data: dict[str, Any] = {
        **base,
        "status": status,
        "reason": result.reason,
        "planned_duration_s": summary["planned_duration_s"],
        "achieved_duration_s": summary["achieved_duration_s"],
        "tracking_error_max_rad": summary["tracking_error_max_rad"],
        "tracking_error_rms_rad": summary["tracking_error_rms_rad"],
        "period_jitter_s": summary["period_jitter_s"],
        "late_cycles": summary["late_cycles"],
        "cycles_skipped": summary["cycles_skipped"],
        "frames_sent": counts.get("sync", 0) + counts.get("rpdo", 0) + counts.get("other", 0),
        "frames_received": counts.get("tpdo", 0)
        + counts.get("heartbeat", 0)
        + counts.get("emcy", 0),
        "frames": counts,
        "safety_event": shell.first_trip_json(),
        "safety_findings": [e.to_json() for e in shell.first_trip_findings()],
        "injected": None if inject is None else inject.value,
        "inject_at_s": None if inject is None else inject_at_s,
        "cycles_to_reaction": None,
        "trip_cycle": result.trip_cycle,
        "injected_cycle": None if injector is None else injector.injected_cycle,
        "trajectory_setpoints_after_trip": 0,
        "stop_ramp_setpoints": result.stop_ramp_setpoints,
        "final_joint_velocities_rad_s": [float(v) for v in final.qd_rad_s],
        "final_joint_positions_rad": [float(v) for v in final.q_rad],
        "sim_drives": sim_drives,
    }
    injected = injector.injected_cycle if injector is not None else None
    if injected is not None and result.trip_cycle is not None:
        data["cycles_to_reaction"] = int(result.trip_cycle - injected)
    if trip_t is not None:
        allowed = shell.allowed_after_trip_counts(rig.config, result)
        trip_sync = (
            result.first_sync_index + result.trip_cycle
            if result.first_sync_index is not None and result.trip_cycle is not None
            else None
        )
        data["trajectory_setpoints_after_trip"] = trajectory_setpoints_after(
            rig, trip_t, allowed, trip_sync
        )
    if result.outcome is Outcome.SUCCEEDED:
        data["status"] = "succeeded"
    return RunReport(data)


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
