"""The simulated arm, stepped frame by frame with a manual clock: no threads, no sleeps.

The test plays the CANopen master with hand-built frames (through ``drivers.cia402``) on
python-can's virtual bus, so every observable is deterministic.
"""

from __future__ import annotations

import json
import math
import struct
import uuid
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drivers import cia402
from drivers.base import ManualClock
from drivers.cia402 import Cia402State as S
from drivers.cia402 import NmtCommand, PositionScale
from drivers.errors import InvalidInputError
from drivers.sim_arm import (
    DEFAULT_QD_MAX_RAD_S,
    DEFAULT_QDD_MAX_RAD_S2,
    FrameRecord,
    SimArm,
    main,
)
from planning.robot import RobotDescription

DT = 0.004
NODES = (1, 2, 3, 4, 5)
SCALE = PositionScale()
Q0 = np.array([0.1, 0.6, -0.4, 0.0, 0.3])


class Master:
    """The host side, frame by frame: SYNC, RPDO1s, then the sim handles them and time moves."""

    def __init__(self, **sim_kwargs: Any) -> None:
        ch = f"test-sim-{uuid.uuid4().hex}"
        self.clock = ManualClock(0.0)
        self.bus = can.Bus(interface="virtual", channel=ch)
        self.sim_bus = can.Bus(interface="virtual", channel=ch)
        kwargs: dict[str, Any] = {"clock": self.clock, "sync_period_s": DT, "q0_rad": Q0}
        kwargs.update(sim_kwargs)
        self.sim = SimArm(self.sim_bus, **kwargs)
        self.targets = [SCALE.rad_to_counts(float(q)) for q in Q0]
        self.controlwords = [0] * 5
        self.tpdo: dict[int, cia402.Tpdo1] = {}
        self.log: list[tuple[float, int, bytes]] = []
        self.host_heartbeat = False
        self._next_hb_s = 0.0

    def close(self) -> None:
        self.sim.shutdown()
        self.bus.shutdown()
        self.sim_bus.shutdown()

    def send(self, cob_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))

    def drain(self) -> list[tuple[int, bytes]]:
        frames = []
        while (msg := self.bus.recv(timeout=0.0)) is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))
            self.log.append((self.clock.monotonic(), msg.arbitration_id, bytes(msg.data)))
        return frames

    def nmt(self, command: NmtCommand, node_id: int = 0) -> None:
        self.send(cia402.NMT_COB_ID, cia402.encode_nmt(command, node_id))
        self.sim.poll()
        self.drain()

    def cycle(self, *, sync: bool = True) -> dict[int, cia402.Tpdo1]:
        """One period: SYNC, RPDO1 per node, host heartbeat if on; returns this cycle's TPDOs."""
        now = self.clock.monotonic()
        if sync:
            self.send(cia402.SYNC_COB_ID, b"")
            for n, t, cw in zip(NODES, self.targets, self.controlwords, strict=True):
                self.send(cia402.rpdo1_cob_id(n), cia402.encode_rpdo1(t, cw))
        if self.host_heartbeat and now >= self._next_hb_s:
            self.send(0x77F, b"\x05")
            self._next_hb_s = now + 0.05
        self.sim.poll()
        got = {}
        for cob_id, data in self.drain():
            kind, node = cia402.classify_cob_id(cob_id)
            if kind is cia402.FrameKind.TPDO1:
                got[node] = self.tpdo[node] = cia402.decode_tpdo1(data)
        self.clock.advance(DT)
        return got

    def state(self, node: int) -> S:
        return cia402.decode_statusword(self.tpdo[node].statusword)

    def q_rad(self, node: int) -> float:
        return SCALE.counts_to_rad(self.tpdo[node].position_actual_counts)

    def enable(self, max_cycles: int = 12) -> int:
        """Walk every drive to OPERATION ENABLED like the driver does; returns cycles used."""
        self.nmt(NmtCommand.START)
        for k in range(max_cycles):
            self.cycle()
            if len(self.tpdo) == 5 and all(self.state(n) is S.OPERATION_ENABLED for n in NODES):
                return k
            for j, n in enumerate(NODES):
                if n in self.tpdo:
                    self.targets[j] = self.tpdo[n].position_actual_counts
                    self.controlwords[j] = cia402.controlword_towards_enabled(
                        self.state(n), self.controlwords[j]
                    )
        raise AssertionError(f"not enabled: {[self.state(n) for n in self.tpdo]}")

    def stream(self, q_of_t: Callable[[float], np.ndarray], duration_s: float) -> list[np.ndarray]:
        """Stream targets q_of_t(t) each cycle; returns the measured positions per cycle."""
        out = []
        for k in range(round(duration_s / DT)):
            q = q_of_t(k * DT)
            self.targets = [SCALE.rad_to_counts(float(x)) for x in q]
            self.cycle()
            out.append(np.array([self.q_rad(n) for n in NODES]))
        return out

    def sdo_download(self, node: int, index: int, subindex: int, data: bytes) -> bytes:
        """Expedited SDO download by hand (CiA 301); returns the server's response frame."""
        command = 0x23 | ((4 - len(data)) << 2)
        request = struct.pack("<BHB", command, index, subindex) + data.ljust(4, b"\x00")
        self.send(0x600 + node, request)
        self.sim.poll()
        responses = [d for c, d in self.drain() if c == 0x580 + node]
        assert len(responses) == 1, responses
        return responses[0]

    def emcy(self, node: int | None = None) -> list[cia402.Emcy]:
        return [
            cia402.decode_emcy(d)
            for _, c, d in self.log
            if cia402.classify_cob_id(c)[0] is cia402.FrameKind.EMCY
            and (node is None or c == 0x80 + node)
        ]


@pytest.fixture
def master() -> Iterator[Master]:
    m = Master()
    yield m
    m.close()


def min_jerk(q0: np.ndarray, dq: np.ndarray, duration_s: float) -> Callable[[float], np.ndarray]:
    def q(t: float) -> np.ndarray:
        s = min(max(t / duration_s, 0.0), 1.0)
        return q0 + dq * (10 * s**3 - 15 * s**4 + 6 * s**5)

    return q


# --- NMT, heartbeat, state machine ---------------------------------------------------------------


def test_boot_up_then_heartbeats_on_the_clock(master: Master) -> None:
    assert sorted(master.drain()) == [(0x700 + n, b"\x00") for n in NODES]
    master.sim.tick()
    assert sorted(master.drain()) == [(0x700 + n, b"\x7f") for n in NODES]
    master.clock.advance(0.05)
    master.sim.tick()
    assert master.drain() == []
    master.clock.advance(0.05)
    master.sim.tick()
    assert sorted(master.drain()) == [(0x700 + n, b"\x7f") for n in NODES]
    master.nmt(NmtCommand.START, 3)
    master.clock.advance(0.1)
    master.sim.tick()
    assert (0x703, b"\x05") in master.drain()


def test_pdos_only_in_operational(master: Master) -> None:
    assert master.cycle() == {}
    master.nmt(NmtCommand.START)
    got = master.cycle()
    assert sorted(got) == list(NODES)
    assert got[1] == cia402.Tpdo1(SCALE.rad_to_counts(0.1), 0x0250)  # SWITCH ON DISABLED


def test_enable_walk_reaches_operation_enabled(master: Master) -> None:
    cycles = master.enable()
    # three transitions (2, 3, 4); each takes two SYNCs: RPDO after SYNC k, latched at SYNC k+1
    assert cycles == 6
    assert all(s is S.OPERATION_ENABLED for s in master.sim.states)
    sw = master.tpdo[1].statusword
    assert sw & 0x6F == 0x27 and sw & cia402.SW_CSP_FOLLOWS_COMMAND and sw & cia402.SW_REMOTE
    np.testing.assert_allclose(master.sim.true_q_rad, Q0, atol=1e-5)  # no jump on enable


def test_nmt_reset_node_reboots_to_switch_on_disabled(master: Master) -> None:
    master.enable()
    master.nmt(NmtCommand.RESET_NODE, 2)
    assert master.sim.drive(2).state is S.SWITCH_ON_DISABLED
    assert (0x702, b"\x00") in [(c, d) for _, c, d in master.log]


# --- servo model ---------------------------------------------------------------------------------


def test_feasible_trajectory_is_followed_within_the_lag(master: Master) -> None:
    master.enable()
    dq = np.array([0.1, -0.1, 0.1, 0.15, -0.15])
    traj = min_jerk(Q0, dq, 1.0)
    measured = master.stream(traj, 1.2)
    errors = [np.abs(m - traj(k * DT)) for k, m in enumerate(measured)]
    # TPDO k reports the step toward the target sent after SYNC k-1: compare one cycle back
    lagged = [np.abs(m - traj((k - 2) * DT)) for k, m in enumerate(measured) if k >= 2]
    assert max(float(e.max()) for e in lagged) < 2e-3
    assert float(errors[-1].max()) < 2.0 / SCALE.counts_per_rad  # at rest on target
    assert not any(d.following_error for d in master.sim.drives)


def test_step_respects_velocity_and_acceleration_limits() -> None:
    m = Master(following_error_window_rad=100.0)
    try:
        m.enable()
        goal = Q0 + np.array([0.5, -0.5, 0.5, 0.8, -0.8])
        m.targets = [SCALE.rad_to_counts(float(x)) for x in goal]
        q, ref_v = [], []
        for _ in range(round(3.5 / DT)):
            m.cycle()
            q.append([m.q_rad(n) for n in NODES])
            ref_v.append([d.ref_v_rad_s for d in m.sim.drives])
        q_arr, v_ref = np.array(q), np.array(ref_v)
        v_max, a_max = np.array(DEFAULT_QD_MAX_RAD_S), np.array(DEFAULT_QDD_MAX_RAD_S2)
        assert np.all(np.abs(v_ref) <= v_max * (1 + 1e-12))
        assert np.all(np.abs(v_ref).max(axis=0) >= 0.99 * v_max)  # reached the limit
        assert np.all(np.abs(np.diff(v_ref, axis=0)) <= a_max * DT * (1 + 1e-9))
        # measured motion: velocity over 40 ms windows stays within the limit
        v_meas = (q_arr[10:] - q_arr[:-10]) / (10 * DT)
        assert np.all(np.abs(v_meas) <= v_max * 1.001)
        np.testing.assert_allclose(q_arr[-1], goal, atol=3.0 / SCALE.counts_per_rad)
        overshoot = (q_arr - goal) * np.sign(goal - Q0)
        assert overshoot.max() < 1e-4
    finally:
        m.close()


def test_encoder_quantisation(master: Master) -> None:
    master.enable()
    master.stream(lambda t: Q0 + 1e-7 * t, 0.02)
    for n in NODES:
        counts = master.tpdo[n].position_actual_counts
        assert master.q_rad(n) == SCALE.counts_to_rad(counts)
    assert abs(master.sim.drive(1).q_true_rad - master.q_rad(1)) <= 0.5 / SCALE.counts_per_rad


# --- quick stop and the host-heartbeat consumer --------------------------------------------------


def _move_then(master: Master, cycles: int) -> None:
    master.enable()
    traj = min_jerk(Q0, np.array([0.3, 0.3, 0.3, 0.3, 0.3]), 2.0)
    master.stream(traj, cycles * DT)
    assert master.sim.drive(1).ref_v_rad_s > 0.1  # moving


def _run_until_rest(master: Master, *, sync: bool, limit_s: float = 2.0) -> float:
    t0 = master.clock.monotonic()
    while master.clock.monotonic() - t0 < limit_s:
        master.cycle(sync=sync)
        if all(d.ref_v_rad_s == 0.0 for d in master.sim.drives):
            return master.clock.monotonic() - t0
    raise AssertionError("never came to rest")


def test_quick_stop_ramps_to_rest_and_stays_in_quick_stop_active(master: Master) -> None:
    _move_then(master, 120)
    v0 = master.sim.drive(1).ref_v_rad_s
    master.controlwords = [cia402.CW_QUICK_STOP] * 5
    q_before = master.sim.true_q_rad
    t_stop = _run_until_rest(master, sync=True)
    decel = 2.0 * DEFAULT_QDD_MAX_RAD_S2[0]
    assert t_stop <= v0 / decel + 4 * DT  # 2 SYNCs to latch, 1 of discretisation
    assert all(s is S.QUICK_STOP_ACTIVE for s in master.sim.states)
    travel = master.sim.true_q_rad - q_before
    assert travel[0] <= v0**2 / (2 * decel) + v0 * 3 * DT + 1e-3  # ramped, not coasting
    for _ in range(25):  # 20 lag time constants
        master.cycle()
    settled = master.sim.true_q_rad
    for _ in range(10):
        master.cycle()
    np.testing.assert_allclose(master.sim.true_q_rad, settled, rtol=0, atol=1e-9)  # at rest
    assert all(master.state(n) is S.QUICK_STOP_ACTIVE for n in NODES)


def test_quick_stop_option_2_ends_in_switch_on_disabled() -> None:
    m = Master(quick_stop_option=2)
    try:
        _move_then(m, 120)
        m.controlwords = [cia402.CW_QUICK_STOP] * 5
        _run_until_rest(m, sync=True)
        for _ in range(3):
            m.cycle()
        assert all(s is S.SWITCH_ON_DISABLED for s in m.sim.states)
    finally:
        m.close()


def _configure_consumer(master: Master, consumer_ms: int) -> None:
    value = struct.pack("<I", (0x7F << 16) | consumer_ms)
    for n in NODES:
        response = master.sdo_download(n, 0x1016, 1, value)
        assert response == b"\x60\x16\x10\x01\x00\x00\x00\x00"  # download acknowledged


def _assert_ends_at_rest_in_quick_stop(master: Master, *, sync: bool) -> None:
    _run_until_rest(master, sync=sync)
    for _ in range(25):  # 20 lag time constants
        master.cycle(sync=sync)
    settled = master.sim.true_q_rad
    for _ in range(10):
        master.cycle(sync=sync)
    np.testing.assert_allclose(master.sim.true_q_rad, settled, rtol=0, atol=1e-9)
    assert all(s is S.QUICK_STOP_ACTIVE for s in master.sim.states)  # 0x000F does not resume


def test_host_heartbeat_loss_quick_stops_to_rest(master: Master) -> None:
    """The host heartbeat stops while SYNC and RPDOs (with 0x000F) go on."""
    _configure_consumer(master, 100)
    master.host_heartbeat = True
    _move_then(master, 120)
    assert all(s is S.OPERATION_ENABLED for s in master.sim.states)
    last_heartbeat_s = master._next_hb_s - 0.05
    master.host_heartbeat = False
    while master.sim.drive(1).state is S.OPERATION_ENABLED:
        master.cycle()
        assert master.clock.monotonic() - last_heartbeat_s < 0.2
    lost_after = master.clock.monotonic() - DT - last_heartbeat_s
    assert 0.1 < lost_after <= 0.1 + DT  # the consumer time, 0x1016:01
    assert master.emcy(1) == [cia402.Emcy(cia402.EMCY_HEARTBEAT, 0x11, bytes(5))]
    _assert_ends_at_rest_in_quick_stop(master, sync=True)


def test_dead_host_sync_loss_quick_stops_to_rest(master: Master) -> None:
    """Everything from the host stops: SYNC loss quick-stops first, the heartbeat EMCY follows;
    the drives' own loops run on the clock (free-run) to rest."""
    _configure_consumer(master, 100)
    master.host_heartbeat = True
    _move_then(master, 120)
    master.host_heartbeat = False
    last_sync_s = master.clock.monotonic() - DT
    while master.sim.drive(1).state is S.OPERATION_ENABLED:
        master.cycle(sync=False)
    assert 0.05 < master.clock.monotonic() - DT - last_sync_s <= 0.05 + DT
    _assert_ends_at_rest_in_quick_stop(master, sync=False)
    assert [e.error_code for e in master.emcy(1)] == [
        cia402.EMCY_COMMUNICATION,
        cia402.EMCY_HEARTBEAT,
    ]


def test_consumer_not_armed_before_first_heartbeat(master: Master) -> None:
    _configure_consumer(master, 100)
    master.enable()
    for _ in range(100):
        master.cycle()
    assert all(s is S.OPERATION_ENABLED for s in master.sim.states)


# --- faults --------------------------------------------------------------------------------------


def test_stuck_joint_raises_following_error_after_the_timeout(master: Master) -> None:
    master.enable()
    master.sim.stick_joint(2)
    traj = min_jerk(Q0, np.array([0.2, 0.2, 0.2, 0.2, 0.2]), 1.5)
    first_exceeded = None
    window = 0.02
    for k in range(400):
        master.targets = [SCALE.rad_to_counts(float(x)) for x in traj(k * DT)]
        master.cycle()
        drive = master.sim.drive(2)
        if first_exceeded is None and abs(drive.demand_rad - drive.q_measured_rad) > window:
            first_exceeded = master.clock.monotonic()
        if master.tpdo[2].statusword & cia402.SW_CSP_FOLLOWING_ERROR:
            break
    assert first_exceeded is not None
    flagged_after = master.clock.monotonic() - first_exceeded
    assert 0.020 - 1e-9 <= flagged_after <= 0.020 + 2 * DT
    assert master.emcy(2) == [cia402.Emcy(cia402.EMCY_FOLLOWING_ERROR, 0x01, bytes(5))]
    assert master.state(2) is S.FAULT_REACTION_ACTIVE  # ramping the reference down
    for _ in range(60):
        master.cycle()
    assert master.state(2) is S.FAULT
    assert master.tpdo[2].statusword & cia402.SW_CSP_FOLLOWING_ERROR
    assert all(master.state(n) is S.OPERATION_ENABLED for n in (1, 3, 4, 5))
    # fault reset (rising edge of bit 7) clears it and reports EMCY 0x0000
    master.sim.stick_joint(2, False)
    master.controlwords[1] = cia402.CW_FAULT_RESET
    master.cycle()
    master.cycle()
    assert master.state(2) is S.SWITCH_ON_DISABLED
    assert not master.tpdo[2].statusword & cia402.SW_CSP_FOLLOWING_ERROR
    assert master.emcy(2)[-1].error_code == cia402.EMCY_NO_ERROR


def test_large_encoder_jump_is_seen_and_faults(master: Master) -> None:
    master.enable()
    master.cycle()
    before = master.q_rad(4)
    master.sim.encoder_jump(4, 0.05)
    master.cycle()
    assert master.q_rad(4) - before == pytest.approx(0.05, abs=0.01)
    for _ in range(10):
        master.cycle()
    assert master.state(4) is S.FAULT
    assert master.emcy(4)[0].error_code == cia402.EMCY_FOLLOWING_ERROR


def test_small_encoder_jump_moves_the_joint_back(master: Master) -> None:
    master.enable()
    master.sim.encoder_jump(5, 0.005)
    for _ in range(50):
        master.cycle()
    assert master.state(5) is S.OPERATION_ENABLED
    assert master.q_rad(5) == pytest.approx(Q0[4], abs=2e-5)  # reading back on the demand
    assert master.sim.drive(5).q_true_rad == pytest.approx(Q0[4] - 0.005, abs=2e-5)


def test_drop_feedback_count(master: Master) -> None:
    master.nmt(NmtCommand.START)
    master.sim.drop_feedback(2, count=3)
    seen = [2 in master.cycle() for _ in range(6)]
    assert seen == [False, False, False, True, True, True]
    assert master.sim.frames_dropped == 3


def test_drop_feedback_probability_is_reproducible() -> None:
    patterns = []
    for _ in range(2):
        m = Master(seed=7)
        try:
            m.nmt(NmtCommand.START)
            m.sim.drop_feedback(1, probability=0.5)
            patterns.append([1 in m.cycle() for _ in range(200)])
        finally:
            m.close()
    assert patterns[0] == patterns[1]
    assert 60 < patterns[0].count(False) < 140


def test_delay_feedback(master: Master) -> None:
    master.nmt(NmtCommand.START)
    master.sim.delay_feedback(3, 0.010)
    arrivals = [3 in master.cycle() for _ in range(5)]
    assert arrivals == [False, False, False, True, True]  # each TPDO 3 cycles (>= 10 ms) late
    master.sim.delay_feedback(3, 0.0)
    with pytest.raises(InvalidInputError, match="feedback delay -1"):
        master.sim.delay_feedback(3, -1)


def test_silent_drive_sends_nothing(master: Master) -> None:
    master.nmt(NmtCommand.START)
    master.drain()
    master.sim.silence(4)
    for _ in range(60):
        master.cycle()
    senders = {cia402.classify_cob_id(c)[1] for t, c, _ in master.log if t > 0}
    assert 4 not in senders and {1, 2, 3, 5} <= senders
    master.send(0x604, b"\x40\x41\x60\x00\x00\x00\x00\x00")  # SDO upload request: unanswered
    master.sim.poll()
    assert [c for c, _ in master.drain()] == []
    master.sim.silence(4, False)
    assert 4 in master.cycle()


def test_injected_emcy_is_sent_and_faults(master: Master) -> None:
    master.enable()
    master.drain()
    master.sim.inject_emcy(3, 0x2310, manufacturer_data=b"\x01\x02")
    assert master.drain() == [(0x083, b"\x10\x23\x01\x01\x02\x00\x00\x00")]
    master.cycle()
    master.cycle()
    assert master.state(3) is S.FAULT
    master.sim.inject_emcy(1, 0x4210, fault=False)  # warning only
    master.cycle()
    assert master.state(1) is S.OPERATION_ENABLED


def test_safe_torque_off_blocks_enable(master: Master) -> None:
    master.sim.safe_torque_off(2)
    with pytest.raises(AssertionError, match="not enabled"):
        master.enable()
    assert master.tpdo[2].statusword == 0x0240  # SWITCH ON DISABLED, voltage bit clear
    assert master.state(1) is S.OPERATION_ENABLED


def test_malformed_frames_are_counted_not_fatal(master: Master) -> None:
    master.nmt(NmtCommand.START)
    master.send(0x201, b"\x01\x02")  # RPDO1 of 2 bytes
    master.send(0x000, b"\x07\x00")  # unknown NMT command
    assert 1 in master.cycle()
    assert master.sim.rx_errors == 2


# --- SDO server ----------------------------------------------------------------------------------


def test_sdo_rejects_unsupported_values(master: Master) -> None:
    abort = master.sdo_download(1, 0x6060, 0, b"\x01")  # profile position: not simulated
    assert abort == b"\x80\x60\x60\x00\x30\x00\x09\x06"  # abort 0x06090030
    abort = master.sdo_download(1, 0x1600, 1, struct.pack("<I", 0x60FF0020))
    assert abort[0] == 0x80 and abort[4:] == struct.pack("<I", 0x06040041)
    abort = master.sdo_download(1, 0x2000, 0, b"\x01")
    assert abort[4:] == struct.pack("<I", 0x06020000)  # object does not exist
    assert master.sdo_download(1, 0x6060, 0, b"\x08")[0] == 0x60


def test_sdo_configures_the_servo(master: Master) -> None:
    master.sdo_download(2, 0x6065, 0, struct.pack("<I", 1234))
    master.sdo_download(2, 0x6066, 0, struct.pack("<H", 40))
    master.sdo_download(2, 0x605A, 0, struct.pack("<h", 2))
    master.sdo_download(2, 0x1017, 0, struct.pack("<H", 20))
    master.sdo_download(2, 0x6085, 0, struct.pack("<I", round(3.0 * SCALE.counts_per_rad)))
    d = master.sim.drive(2)
    assert (d.fe_window_counts, d.fe_timeout_s, d.quick_stop_option, d.heartbeat_ms) == (
        1234,
        0.04,
        2,
        20,
    )
    assert d.quick_stop_decel_rad_s2 == pytest.approx(3.0)


def test_constructor_validation() -> None:
    bus = can.Bus(interface="virtual", channel=f"test-sim-{uuid.uuid4().hex}")
    try:
        with pytest.raises(InvalidInputError, match=r"qd_max_rad_s shape \(3,\) must be \(5,\)"):
            SimArm(bus, qd_max_rad_s=[1.0, 1.0, 1.0])
        with pytest.raises(InvalidInputError, match=r"node 1: qdd_max_rad_s2 0\.0 must be"):
            SimArm(bus, qdd_max_rad_s2=[0.0, 1, 1, 1, 1])
        with pytest.raises(InvalidInputError, match="must be distinct"):
            SimArm(bus, node_ids=(1, 1))
        with pytest.raises(InvalidInputError, match="node 9 is not simulated"):
            SimArm(bus).stick_joint(9)
    finally:
        bus.shutdown()


# --- process entry point -------------------------------------------------------------------------


def test_main_missing_socketcan_channel(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--interface", "socketcan", "--channel", "vcan9", "--duration-s", "0"]) == 2
    err = capsys.readouterr().err
    assert "channel='vcan9'" in err and "cannot open CAN bus" in err


def test_main_runs_for_the_duration_on_a_virtual_bus() -> None:
    ch = f"test-sim-main-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        args = ["--interface", "virtual", "--channel", ch, "--duration-s", "0.05"]
        assert main([*args, "--initial-rad", "0,0.5,-0.5,0,0.2", "--log-level", "WARNING"]) == 0
        frames = []
        while (msg := bus.recv(timeout=0.0)) is not None:
            frames.append((msg.arbitration_id, bytes(msg.data)))
        assert (0x701, b"\x00") in frames and (0x705, b"\x7f") in frames
    finally:
        bus.shutdown()
    assert main(["--no-such-option"]) == 2
    assert main(["--interface", "virtual", "--channel", ch, "--initial-rad", "1,2"]) == 2


def test_initial_positions_and_limits_are_parameters() -> None:
    m = Master(
        q0_rad=[0.0, 0.1, 0.2, 0.3, 0.4], qd_max_rad_s=[0.05] * 5, following_error_window_rad=100.0
    )
    try:
        m.enable()
        assert m.q_rad(5) == pytest.approx(0.4, abs=1e-5)
        q = np.array(m.stream(lambda t: np.array([1.0, 0.1, 0.2, 0.3, 0.4]), 0.4))
        assert np.abs(np.diff(q[:, 0])).max() / DT <= 0.05 + 1e-3
        assert math.isclose(m.sim.drive(1).qd_max_rad_s, 0.05)
    finally:
        m.close()


def test_default_limits_are_the_robot_descriptions(robot: RobotDescription) -> None:
    np.testing.assert_allclose(DEFAULT_QD_MAX_RAD_S, robot.qd_max_rad_s)
    np.testing.assert_allclose(DEFAULT_QDD_MAX_RAD_S2, robot.qdd_max_rad_s2)


def test_report_after_a_dead_host(master: Master) -> None:
    """What ``--report-json`` writes: the states, EMCYs and rest a dead host leaves behind."""
    assert master.sim.report()["last_sync_age_s"] is None
    _configure_consumer(master, 100)
    master.host_heartbeat = True
    _move_then(master, 120)
    running = master.sim.report()
    assert running["sync_lost"] is False and running["last_sync_age_s"] == pytest.approx(DT)
    assert {n["state"] for n in running["nodes"]} == {"OPERATION ENABLED"}
    assert max(abs(n["velocity_rad_s"]) for n in running["nodes"]) > 0.01  # still moving
    master.host_heartbeat = False
    n_sync, last_sync_s = running["sync_count"], master.clock.monotonic() - DT
    _assert_ends_at_rest_in_quick_stop(master, sync=False)
    r = master.sim.report()
    assert r["sync_count"] == n_sync and r["sync_lost"] is True
    assert r["last_sync_age_s"] == pytest.approx(master.clock.monotonic() - last_sync_s)
    assert [n["node_id"] for n in r["nodes"]] == list(NODES)
    for n, q in zip(r["nodes"], master.sim.true_q_rad, strict=True):
        assert n["state"] == "QUICK STOP ACTIVE" and n["nmt_state"] == "OPERATIONAL"
        assert n["emcy_codes"] == ["0x8100", "0x8130"]  # SYNC loss first, then the heartbeat
        assert n["host_heartbeat_lost"] is True
        assert n["velocity_rad_s"] == 0.0 and abs(n["lag_rad"]) < 1e-9
        assert n["position_rad"] == pytest.approx(q, abs=2 * abs(1 / SCALE.counts_per_rad))
    json.dumps(r, allow_nan=False)


def test_main_writes_the_report_at_the_end(tmp_path: Path) -> None:
    ch = f"test-sim-report-{uuid.uuid4().hex}"
    q0 = [0.0, 0.5, -0.5, 0.0, 0.2]
    path = tmp_path / "report.json"
    args = ["--interface", "virtual", "--channel", ch, "--duration-s", "0.05"]
    args += ["--initial-rad", ",".join(map(str, q0)), "--log-level", "WARNING"]
    assert main([*args, "--report-json", str(path)]) == 0
    r = json.loads(path.read_text())
    assert r["sync_count"] == 0 and r["last_sync_age_s"] is None
    assert [n["state"] for n in r["nodes"]] == ["SWITCH ON DISABLED"] * 5
    assert [n["nmt_state"] for n in r["nodes"]] == ["PRE_OPERATIONAL"] * 5
    assert [n["emcy_codes"] for n in r["nodes"]] == [[]] * 5
    np.testing.assert_allclose([n["position_rad"] for n in r["nodes"]], q0, atol=1e-5)
    assert list(tmp_path.iterdir()) == [path]  # the temporary file was renamed
    assert main([*args, "--report-json", str(tmp_path / "no-such-dir" / "r.json")]) == 1


# --- the frame record ---------------------------------------------------------------------------


def test_frame_record_keeps_the_latest_frames_in_order_across_wrap_around() -> None:
    rec = FrameRecord(4)
    assert len(rec) == 0 and list(rec) == []
    for k in range(6):
        rec.append(float(k), 0x180 + k, bytes([k] * (k % 9)))
    assert len(rec) == 4
    assert list(rec) == [(float(k), 0x180 + k, bytes([k] * (k % 9))) for k in range(2, 6)]
    rec.append(9.5, 0x080, b"")  # a SYNC: no data
    assert list(rec)[-1] == (9.5, 0x080, b"")
    rec.clear()
    assert len(rec) == 0 and list(rec) == []
    with pytest.raises(ValueError):
        FrameRecord(0)


def test_frame_record_gives_the_garbage_collector_nothing_per_frame_to_traverse() -> None:
    """A deque of 2 000 000 (t, cob, data) tuples cost every full collection of the
    simulated drives' process 60-120 ms (it visits each item, tracked or not), and those
    pauses stopped moves after about 45 in a row; the record holds no Python object per
    frame, so what a collection visits from it does not grow with the frames."""
    import gc

    rec = FrameRecord(200_000)
    for k in range(200_000):
        rec.append(k * 1e-3, 0x181, b"\x01\x02\x03\x04\x05\x06")
    reachable = [x for v in vars(rec).values() for x in gc.get_referents(v)]
    assert len(reachable) < 50, len(reachable)
    # the deque it replaces: every frame is visited
    old = deque((k * 1e-3, 0x181, b"\x01") for k in range(200_000))
    assert len(gc.get_referents(old)) == 200_000
    assert len(rec) == 200_000 and list(rec)[-1] == (199.999, 0x181, b"\x01\x02\x03\x04\x05\x06")
