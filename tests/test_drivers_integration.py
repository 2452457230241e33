"""The CANopen driver against the simulated arm on python-can's virtual bus, both threaded:
SDO configuration, the CiA 402 walk, streaming at 250 Hz, and each injected fault's effect."""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, TypeVar

import can
import canopen
import numpy as np
import pytest

from drivers import cia402
from drivers.base import CommandStatus, DriveHealth, FeedbackStatus
from drivers.canopen_driver import CanopenArmDriver, CanopenConfig, Lifecycle, ThreadSyncSource
from drivers.cia402 import Cia402State as S
from drivers.cia402 import NmtState
from drivers.errors import EnableTimeoutError
from drivers.sim_arm import SimArm

Q0 = np.array([0.1, 0.6, -0.4, 0.0, 0.3])
PERIOD_S = 0.004
T = TypeVar("T")


@dataclass
class Rig:
    driver: CanopenArmDriver
    sim: SimArm
    sync: ThreadSyncSource
    channel: str


@pytest.fixture
def make_rig() -> Iterator[Callable[..., Rig]]:
    made: list[tuple[Rig, list[can.BusABC]]] = []

    def make(**config: Any) -> Rig:
        ch = f"test-integration-{uuid.uuid4().hex}"
        sim_bus = can.Bus(interface="virtual", channel=ch)
        host_bus = can.Bus(interface="virtual", channel=ch)
        sim = SimArm(sim_bus, q0_rad=Q0)  # step per SYNC from 0x60C2, written by the driver
        sim.start()
        config.setdefault("feedback_timeout_s", 0.2)  # robust to scheduler stalls in CI
        sync = ThreadSyncSource()
        driver = CanopenArmDriver(host_bus, CanopenConfig(**config), sync_source=sync)
        rig = Rig(driver, sim, sync, ch)
        made.append((rig, [sim_bus, host_bus]))
        return rig

    yield make
    for rig, buses in made:
        rig.driver.shutdown()
        rig.sim.shutdown()
        for bus in buses:
            bus.shutdown()


def wait_until(
    probe: Callable[[], T], done: Callable[[T], bool], timeout_s: float = 2.0
) -> tuple[T, float]:
    """Poll ``probe`` every 2 ms until ``done``; returns the value and the time it took."""
    t0 = time.monotonic()
    while True:
        value = probe()
        if done(value):
            return value, time.monotonic() - t0
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError(f"not reached in {timeout_s} s: {value}")
        time.sleep(0.002)


def min_jerk(dq: np.ndarray, duration_s: float) -> Callable[[float], np.ndarray]:
    def q(t: float) -> np.ndarray:
        s = min(max(t / duration_s, 0.0), 1.0)
        return Q0 + dq * (10 * s**3 - 15 * s**4 + 6 * s**5)

    return q


def stream(
    driver: CanopenArmDriver, traj: Callable[[float], np.ndarray], duration_s: float
) -> list[tuple[float, np.ndarray, np.ndarray]]:
    """Send traj(t) at 250 Hz for ``duration_s``; log (t, commanded, measured)."""
    log = []
    t0 = time.monotonic()
    next_t = t0
    while (t := time.monotonic() - t0) < duration_s:
        q = traj(t)
        result = driver.send_setpoint(q, driver.clock.monotonic())
        if not result.ok:
            break
        log.append((t, q, driver.read_state().q_rad.copy()))
        next_t += PERIOD_S
        time.sleep(max(0.0, next_t - time.monotonic()))
    return log


# --- the normal path -----------------------------------------------------------------------------


def test_enable_and_follow_a_ramp(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    result = rig.driver.enable()
    assert result.ok, result.reason
    assert rig.driver.lifecycle is Lifecycle.ACTIVE
    state = rig.driver.read_state()
    assert state.status is FeedbackStatus.OK
    assert state.cia402_state == (S.OPERATION_ENABLED,) * 5
    np.testing.assert_allclose(state.q_rad, Q0, atol=1e-5)
    assert all(d.interpolation_period_s == pytest.approx(PERIOD_S) for d in rig.sim.drives)
    assert all(d.consumer_node_id == 0x7F and d.consumer_ms == 250 for d in rig.sim.drives)

    dq = np.array([0.05, -0.05, 0.05, 0.08, -0.08])
    traj = min_jerk(dq, 0.8)
    log = stream(rig.driver, traj, 0.9)
    assert len(log) > 150
    errors = np.array([np.abs(measured - commanded) for _, commanded, measured in log[5:]])
    # pipeline (2 SYNCs) and lag at <= 0.15 rad/s is ~2 mrad; the margin covers scheduler
    # stalls of a loaded CI machine (wall-clock streaming); the end point is checked tightly
    assert errors.max() < 0.025
    # at the end point and at rest: the velocity is a finite difference over four samples,
    # so the first sample at the end point can still show the approach (CI under load:
    # 0.012 rad/s on q5 at the first sample within 2e-5 rad); it must then settle
    final, _ = wait_until(
        rig.driver.read_state,
        lambda s: bool(
            np.abs(s.q_rad - traj(1.0)).max() < 2e-5
            and s.qd_known
            and np.abs(s.qd_rad_s).max() < 0.01
        ),
    )
    assert final.qd_known and np.abs(final.qd_rad_s).max() < 0.01
    status = rig.driver.drive_status()
    assert status.status is DriveHealth.OK, status.reason
    assert status.rx_errors == status.tx_errors == 0
    assert all(n.nmt_state is NmtState.OPERATIONAL for n in status.nodes)


def test_velocity_estimate_during_motion(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    dq = np.full(5, 0.1)
    traj = min_jerk(dq, 1.0)
    peak_v = 1.875 * 0.1 / 1.0
    stream(rig.driver, traj, 0.5)  # the middle of the move: velocity near its peak
    state = rig.driver.read_state()
    assert state.qd_known
    # units and sign; the estimator's precision is tested on the tracker with times passed in
    assert np.all(state.qd_rad_s > 0.5 * peak_v) and np.all(state.qd_rad_s < 1.5 * peak_v)


def test_quick_stop_then_reenable_then_disable(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    assert rig.driver.quick_stop().ok
    wait_until(lambda: rig.sim.states, lambda s: all(x is S.QUICK_STOP_ACTIVE for x in s))
    rejected = rig.driver.send_setpoint(Q0, rig.driver.clock.monotonic())
    assert rejected.status is CommandStatus.REJECTED and "inactive" in rejected.reason
    assert rig.driver.enable().ok  # QUICK STOP ACTIVE -> 12 -> 2 -> 3 -> 4
    assert rig.driver.send_setpoint(Q0, rig.driver.clock.monotonic()).ok
    result = rig.driver.disable()
    assert result.ok, result.reason
    assert all(s is S.READY_TO_SWITCH_ON for s in rig.sim.states)
    assert rig.driver.enable().ok
    rig.driver.quick_stop()
    wait_until(lambda: rig.sim.states, lambda s: all(x is S.QUICK_STOP_ACTIVE for x in s))
    assert rig.driver.disable().ok  # out of QUICK STOP ACTIVE: disable voltage (12)
    assert all(s is S.SWITCH_ON_DISABLED for s in rig.sim.states)


def test_shutdown_disables_and_stops_pdo(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    rig.driver.shutdown()
    rig.driver.shutdown()
    wait_until(
        lambda: [(d.state, d.nmt_state) for d in rig.sim.drives],
        lambda v: all(x == (S.READY_TO_SWITCH_ON, NmtState.PRE_OPERATIONAL) for x in v),
    )
    assert rig.driver.lifecycle is Lifecycle.FINALIZED


def test_sdo_upload_from_the_simulated_drive(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    network = canopen.Network()
    network.connect(interface="virtual", channel=rig.channel)
    try:
        node = network.add_node(3, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
        statusword = int.from_bytes(node.sdo.upload(0x6041, 0), "little")
        counts = int.from_bytes(node.sdo.upload(0x6064, 0), "little", signed=True)
        assert cia402.decode_statusword(statusword) is S.OPERATION_ENABLED
        assert counts == cia402.PositionScale().rad_to_counts(float(Q0[2]))
    finally:
        network.disconnect()


# --- faults and their observables ----------------------------------------------------------------


def test_stuck_joint_sets_the_following_error_flag(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    rig.sim.stick_joint(2)
    stream(rig.driver, min_jerk(np.full(5, 0.1), 1.0), 1.0)
    status, _ = wait_until(rig.driver.drive_status, lambda s: s.nodes[1].following_error)
    assert status.fault
    assert [n.following_error for n in status.nodes] == [False, True, False, False, False]
    assert any(e.node_id == 2 and e.error_code == cia402.EMCY_FOLLOWING_ERROR for e in status.emcy)
    assert "node 2: following error (statusword bit 13)" in status.reason
    result = rig.driver.send_setpoint(Q0, rig.driver.clock.monotonic())
    assert result.status is CommandStatus.REJECTED and "node 2" in result.reason


def test_emcy_is_recorded_and_enable_recovers(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    rig.sim.inject_emcy(3, 0x2310, manufacturer_data=b"\x07")
    status, _ = wait_until(rig.driver.drive_status, lambda s: s.nodes[2].fault)
    record = next(e for e in status.emcy if e.node_id == 3)
    assert (record.error_code, record.error_register, record.manufacturer_data) == (
        0x2310,
        0x01,
        b"\x07\x00\x00\x00\x00",
    )
    assert status.fault and "node 3: EMCY 0x2310 active" in status.reason
    wait_until(rig.driver.drive_status, lambda s: s.nodes[2].cia402_state is S.FAULT)
    assert rig.driver.enable().ok  # fault reset (transition 15), then 2, 3, 4
    status = rig.driver.drive_status()
    assert status.status is DriveHealth.OK, status.reason
    assert [e.error_code for e in status.emcy if e.node_id == 3] == [0x2310, 0x0000]


def test_silent_drive_is_flagged_and_watchdog_quick_stops(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(feedback_timeout_s=0.05)
    rig.driver.enable()
    rig.sim.silence(4)
    status, _ = wait_until(rig.driver.drive_status, lambda s: s.nodes[3].heartbeat_lost)
    node = status.nodes[3]
    assert node.heartbeat_age_s > 0.2 and node.feedback_stale
    assert not status.nodes[0].heartbeat_lost
    assert status.watchdog_tripped and "watchdog: node 4 feedback age" in status.reason
    assert "node 4: heartbeat age" in status.reason
    state = rig.driver.read_state()
    assert state.status is FeedbackStatus.STALE and "node 4" in state.reason
    wait_until(lambda: rig.sim.states, lambda s: all(x is S.QUICK_STOP_ACTIVE for x in s))
    result = rig.driver.send_setpoint(Q0, rig.driver.clock.monotonic())
    assert result.status is CommandStatus.REJECTED and "watchdog" in result.reason


def test_lost_feedback_trips_the_watchdog(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(feedback_timeout_s=0.05)
    rig.driver.enable()
    rig.sim.drop_feedback(1, count=10**6)
    status, took = wait_until(rig.driver.drive_status, lambda s: s.watchdog_tripped)
    assert "watchdog: node 1 feedback age" in status.reason
    assert not status.nodes[0].heartbeat_lost  # alive, only its TPDOs are lost
    assert took < 0.5
    wait_until(lambda: rig.sim.states, lambda s: all(x is S.QUICK_STOP_ACTIVE for x in s))


def test_dead_host_drives_quick_stop_to_rest(make_rig: Callable[..., Rig]) -> None:
    """The host's cycle dies (no SYNC, RPDO or heartbeat) while the arm moves."""
    rig = make_rig()
    rig.driver.enable()
    stream(rig.driver, min_jerk(np.full(5, 0.2), 1.5), 0.5)
    assert rig.sim.drive(1).ref_v_rad_s > 0.05  # moving
    rig.sync.stop()
    wait_until(lambda: rig.sim.states, lambda s: all(x is S.QUICK_STOP_ACTIVE for x in s))
    wait_until(lambda: [d.ref_v_rad_s for d in rig.sim.drives], lambda v: all(x == 0.0 for x in v))
    time.sleep(0.1)  # 20 lag time constants
    q1 = rig.sim.true_q_rad
    time.sleep(0.05)
    np.testing.assert_allclose(rig.sim.true_q_rad, q1, rtol=0, atol=1e-9)  # at rest
    assert all(s is S.QUICK_STOP_ACTIVE for s in rig.sim.states)
    assert not any(d.following_error for d in rig.sim.drives)  # ramped, not faulted
    # SYNC loss (0x8100) first, then the host heartbeat consumer (0x8130, 250 ms), per node
    status, _ = wait_until(
        rig.driver.drive_status,
        lambda s: sum(e.error_code == cia402.EMCY_HEARTBEAT for e in s.emcy) == 5,
    )
    codes = [e.error_code for e in status.emcy if e.node_id == 1]
    assert codes == [cia402.EMCY_COMMUNICATION, cia402.EMCY_HEARTBEAT]
    assert status.fault


def test_enable_timeout_names_node_statusword_and_timeout(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.sim.safe_torque_off(2)
    with pytest.raises(EnableTimeoutError) as info:
        rig.driver.enable(timeout_s=0.3)
    err = info.value
    assert (err.node_id, err.statusword, err.timeout_s) == (2, 0x0240, 0.3)
    assert str(err) == (
        "node 2 did not reach OPERATION ENABLED within 0.300 s: "
        "last statusword (0x6041) 0x0240, state SWITCH ON DISABLED"
    )
    # the others are put back to 'shutdown' rather than left enabled
    wait_until(
        lambda: rig.sim.states,
        lambda s: all(x in (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED) for x in s),
    )


def test_enable_timeout_for_a_drive_never_heard_from(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig(configure_sdo=False)  # SDO would already fail, naming the node
    rig.sim.silence(5)
    with pytest.raises(
        EnableTimeoutError, match=r"node 5 .* 0\.200 s: last statusword \(0x6041\) none"
    ):
        rig.driver.enable(timeout_s=0.2)


def test_malformed_frames_do_not_stop_the_receive_path(make_rig: Callable[..., Rig]) -> None:
    rig = make_rig()
    rig.driver.enable()
    with can.Bus(interface="virtual", channel=rig.channel) as rogue:
        for data in (b"\x00", b"\x01\x02\x03"):
            rogue.send(can.Message(arbitration_id=0x185, data=data, is_extended_id=False))
        rogue.send(can.Message(arbitration_id=0x703, data=b"\x33", is_extended_id=False))
        status, _ = wait_until(rig.driver.drive_status, lambda s: s.rx_errors == 3)
    assert status.receive_thread_alive
    log = stream(rig.driver, min_jerk(np.full(5, 0.02), 0.3), 0.4)
    assert len(log) > 50
    assert rig.driver.read_state().status is FeedbackStatus.OK
