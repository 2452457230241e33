"""CANopen backend without a simulated arm: config, SDO plan, tracker logic (time passed in),
input validation, the receive path's robustness, shutdown, and bus errors."""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator

import can
import numpy as np
import pytest
from can.interfaces import virtual

from drivers import cia402
from drivers.base import (
    CommandStatus,
    DriveHealth,
    FeedbackStatus,
    ManualClock,
    open_bus,
)
from drivers.canopen_driver import (
    CanopenArmDriver,
    CanopenConfig,
    DriveTracker,
    Expectation,
    KernelSyncSource,
    Lifecycle,
    SyncSource,
    ThreadSyncSource,
    default_sync_source,
    interpolation_period,
    sdo_configuration,
)
from drivers.cia402 import Cia402State, NmtState, PositionScale
from drivers.errors import (
    BusLoadError,
    BusUnavailableError,
    DriverClosedError,
    DriverError,
    InvalidInputError,
    SdoError,
)

NODES = (1, 2, 3, 4, 5)
SCALE = PositionScale()


def channel() -> str:
    return f"test-canopen-{uuid.uuid4().hex}"


def tracker() -> DriveTracker:
    return DriveTracker(
        NODES,
        [SCALE] * 5,
        sync_period_s=0.004,
        heartbeat_timeout_s=0.2,
        feedback_timeout_s=0.05,
    )


def feed_all(t: DriveTracker, t_s: float, counts: int = 0, statusword: int = 0x0637) -> None:
    t.note_sync(t_s)
    for n in NODES:
        t.on_frame(cia402.tpdo1_cob_id(n), cia402.encode_tpdo1(counts, statusword), t_s)
        t.on_frame(cia402.heartbeat_cob_id(n), b"\x05", t_s)


# --- config --------------------------------------------------------------------------------------


def test_config_refuses_1khz_on_1mbit() -> None:
    with pytest.raises(BusLoadError, match=r"5 nodes at 1000 Hz on 1000 kbit/s: 1205 bits/cycle"):
        CanopenConfig(sync_period_s=0.001)
    assert CanopenConfig(sync_period_s=0.004).bus_load.load_fraction < 0.35


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"node_ids": (1, 2, 3, 4)}, "must list 5 nodes"),
        ({"node_ids": (1, 2, 3, 4, 4)}, "must be distinct"),
        ({"host_node_id": 3}, "must be distinct"),
        ({"node_ids": (1, 2, 3, 4, 200)}, "node id 200 outside"),
        ({"sync_period_s": -1.0}, "sync_period_s -1.0 must be finite and > 0"),
        ({"sync_period_s": 0.0041234567}, "not representable in 0x60C2"),
        ({"heartbeat_producer_ms": 70000}, r"heartbeat_producer_ms 70000 outside \[0, 65535\]"),
        ({"scales": (SCALE,)}, "scales has 1 entries, need 5"),
        ({"bitrate_bps": 2_000_000}, r"bitrate_bps 2000000 outside \(0, 1000000\] bit/s"),
        ({"bitrate_bps": 0}, r"bitrate_bps 0 outside"),
    ],
)
def test_config_validation(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(InvalidInputError, match=message):
        CanopenConfig(**kwargs)  # type: ignore[arg-type]


def test_interpolation_period() -> None:
    assert interpolation_period(0.004) == (4, -3)
    assert interpolation_period(0.0025) == (25, -4)
    assert interpolation_period(0.002) == (2, -3)
    assert interpolation_period(0.1) == (1, -1)


def test_sdo_configuration_golden() -> None:
    writes = sdo_configuration(CanopenConfig(), joint=2)  # node 3
    by_key = {(w.index, w.subindex): w.data for w in writes}
    assert writes[0].index == 0x6060 and writes[0].data == b"\x08"
    assert by_key[(0x60C2, 1)] == b"\x04" and by_key[(0x60C2, 2)] == b"\xfd"
    assert by_key[(0x1017, 0)] == b"\x32\x00"  # 50 ms
    assert by_key[(0x1016, 1)] == b"\xfa\x00\x7f\x00"  # host 0x7F, 250 ms
    window = round(0.02 * SCALE.counts_per_rad)
    assert by_key[(0x6065, 0)] == window.to_bytes(4, "little")
    assert by_key[(0x6066, 0)] == b"\x14\x00"  # 20 ms
    assert by_key[(0x605A, 0)] == b"\x06\x00"
    pdo = [(w.index, w.subindex, w.data) for w in writes if w.index in (0x1400, 0x1600)]
    assert pdo == [
        (0x1400, 1, b"\x03\x02\x00\x80"),  # RPDO1 off: 0x80000203
        (0x1600, 0, b"\x00"),
        (0x1600, 1, b"\x20\x00\x7a\x60"),  # 0x607A0020
        (0x1600, 2, b"\x10\x00\x40\x60"),  # 0x60400010
        (0x1600, 0, b"\x02"),
        (0x1400, 2, b"\x01"),  # synchronous
        (0x1400, 1, b"\x03\x02\x00\x00"),  # on: 0x203
    ]
    tpdo_cob = [w.data for w in writes if (w.index, w.subindex) == (0x1800, 1)]
    assert tpdo_cob[-1] == b"\x83\x01\x00\x00"
    assert len(sdo_configuration(CanopenConfig(configure_pdo_mapping=False), 0)) == 9


# --- tracker: pure bookkeeping, times passed in --------------------------------------------------


def test_tracker_heartbeat_age_grows_and_is_flagged() -> None:
    t = tracker()
    t.on_frame(0x701, b"\x05", 1.0)
    ok = t.drive_status(1.15, Expectation())
    assert ok.nodes[0].heartbeat_age_s == pytest.approx(0.15)
    assert not ok.nodes[0].heartbeat_lost
    assert ok.nodes[0].nmt_state is NmtState.OPERATIONAL
    lost = t.drive_status(1.25, Expectation())
    assert lost.nodes[0].heartbeat_lost
    assert lost.fault
    assert "node 1: heartbeat age 0.250 s > 0.200 s" in lost.reason
    assert "node 2: no heartbeat received" in lost.reason
    assert math.isinf(lost.nodes[1].heartbeat_age_s)


def test_tracker_all_fresh_is_ok_and_nmt_state_checked() -> None:
    t = tracker()
    feed_all(t, 2.0)
    status = t.drive_status(2.01, Expectation(operational=True, enabled=True))
    assert status.status is DriveHealth.OK, status.reason
    t.on_frame(0x703, b"\x7f", 2.02)
    status = t.drive_status(2.03, Expectation(operational=True))
    assert (
        status.fault and "node 3: NMT state PRE_OPERATIONAL, expected OPERATIONAL" in status.reason
    )


def test_tracker_emcy_recorded_latched_and_cleared() -> None:
    t = tracker()
    feed_all(t, 0.0)
    t.on_frame(0x082, cia402.encode_emcy(0x2310, 0x03, b"\x01"), 0.01)
    status = t.drive_status(0.02, Expectation())
    assert status.fault and "node 2: EMCY 0x2310 active" in status.reason
    assert status.emcy[-1].node_id == 2 and status.emcy[-1].error_code == 0x2310
    assert status.emcy[-1].manufacturer_data == b"\x01\x00\x00\x00\x00"
    assert status.nodes[1].emcy_active and status.nodes[1].fault
    t.on_frame(0x082, cia402.encode_emcy(0x0000, 0x00), 0.03)  # drive: errors cleared
    assert not t.drive_status(0.04, Expectation()).nodes[1].emcy_active
    assert len(t.drive_status(0.04, Expectation()).emcy) == 2  # history stays


def test_tracker_following_error_and_drive_fault_flags() -> None:
    t = tracker()
    feed_all(t, 0.0)
    t.on_frame(0x184, cia402.encode_tpdo1(0, 0x2237), 0.001)
    t.on_frame(0x185, cia402.encode_tpdo1(0, 0x0218), 0.001)
    status = t.drive_status(0.002, Expectation(operational=True, enabled=True))
    assert status.nodes[3].following_error and not status.nodes[3].fault
    assert status.nodes[4].fault and status.nodes[4].cia402_state is Cia402State.FAULT
    assert "node 4: following error (statusword bit 13)" in status.reason
    assert "node 5: FAULT (statusword 0x0218)" in status.reason


def test_tracker_expects_enabled() -> None:
    t = tracker()
    feed_all(t, 0.0, statusword=0x0217)
    status = t.drive_status(0.001, Expectation(operational=True, enabled=True))
    assert "node 1: QUICK STOP ACTIVE, expected OPERATION ENABLED" in status.reason
    assert t.drive_status(0.001, Expectation(operational=True)).status is DriveHealth.OK


def test_tracker_measured_state_positions_velocity_and_age() -> None:
    t = tracker()
    state = t.measured_state(0.0)
    assert state.status is FeedbackStatus.NO_FEEDBACK
    assert np.isnan(state.q_rad).all() and math.isnan(state.t_s)
    assert "node(s) 1, 2, 3, 4, 5" in state.reason
    feed_all(t, 1.000, counts=0)
    assert not t.measured_state(1.001).qd_known
    counts = SCALE.rad_to_counts(0.004)  # 0.004 rad in one 4 ms SYNC period: 1 rad/s
    feed_all(t, 1.004, counts=counts)
    state = t.measured_state(1.006)
    assert state.status is FeedbackStatus.OK
    assert state.qd_known
    np.testing.assert_allclose(state.q_rad, 0.004, atol=1e-6)
    np.testing.assert_allclose(state.qd_rad_s, 1.0, rtol=1e-3)
    np.testing.assert_allclose(state.age_s, 0.002)
    assert state.t_s == 1.004
    assert state.statusword == (0x0637,) * 5
    assert state.cia402_state == (Cia402State.OPERATION_ENABLED,) * 5
    stale = t.measured_state(1.1)
    assert stale.status is FeedbackStatus.STALE
    assert "node 1: feedback age 0.096 s > 0.050 s" in stale.reason
    with pytest.raises(ValueError):
        state.q_rad[0] = 1.0  # read-only


def test_tracker_velocity_ignores_read_jitter_and_counts_lost_samples() -> None:
    t = tracker()
    step_rad = 0.001  # per 4 ms period: 0.25 rad/s

    def sample(i: int, syncs_before: int) -> None:
        for _ in range(syncs_before):
            t.note_sync(0.0)
        t.on_frame(0x181, cia402.encode_tpdo1(SCALE.rad_to_counts(i * step_rad), 0x0637), 0.0)

    for i, syncs in enumerate([1, 1, 0, 2, 1, 2, 0]):  # read late / early by a cycle
        sample(i, syncs)
        if i:
            assert t.measured_state(0.0).qd_rad_s[0] == pytest.approx(0.25, rel=1e-3)
    sample(12, 6)  # samples 7..11 lost: a gap of 6 SYNCs
    assert t.measured_state(0.0).qd_rad_s[0] == pytest.approx(0.25, rel=1e-3)


def test_tracker_rejects_malformed_payloads() -> None:
    t = tracker()
    with pytest.raises(InvalidInputError, match="TPDO1 payload length 2"):
        t.on_frame(0x181, b"\x00\x00", 0.0)
    with pytest.raises(InvalidInputError, match="EMCY payload length 3"):
        t.on_frame(0x081, b"\x00\x00\x00", 0.0)
    t.on_frame(0x18A, cia402.encode_tpdo1(0, 0), 0.0)  # node 10: not ours, ignored
    assert t.measured_state(0.0).status is FeedbackStatus.NO_FEEDBACK


# --- driver without drives -----------------------------------------------------------------------


@pytest.fixture
def bare_driver() -> Iterator[CanopenArmDriver]:
    bus = can.Bus(interface="virtual", channel=channel())
    drv = CanopenArmDriver(
        bus, CanopenConfig(sdo_timeout_s=0.05, boot_timeout_s=0.1), clock=ManualClock(10.0)
    )
    yield drv
    drv.shutdown()
    bus.shutdown()


def test_setpoint_validation_names_quantity_value_limit(bare_driver: CanopenArmDriver) -> None:
    with pytest.raises(InvalidInputError, match=r"shape \(4,\) must be \(5,\)"):
        bare_driver.send_setpoint([0.0] * 4, 1.0)
    with pytest.raises(InvalidInputError, match=r"q_rad\[3\] = nan is not finite"):
        bare_driver.send_setpoint([0, 0, 0, math.nan, 0], 1.0)
    with pytest.raises(
        InvalidInputError,
        match=r"setpoint q_rad\[1\] 10000 rad is 2607594588 counts, outside int32",
    ):
        bare_driver.send_setpoint([0, 1e4, 0, 0, 0], 1.0)
    with pytest.raises(InvalidInputError, match="t_s inf is not finite"):
        bare_driver.send_setpoint([0.0] * 5, math.inf)


def test_setpoint_rejected_before_enable(bare_driver: CanopenArmDriver) -> None:
    result = bare_driver.send_setpoint(np.zeros(5), 1.0)
    assert result.status is CommandStatus.REJECTED
    assert "unconfigured, not enabled" in result.reason
    assert bare_driver.quick_stop().status is CommandStatus.REJECTED
    assert bare_driver.disable().status is CommandStatus.REJECTED


def test_receive_path_never_raises(bare_driver: CanopenArmDriver) -> None:
    bad = [
        can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False),
        can.Message(arbitration_id=0x701, data=b"\x42", is_extended_id=False),
        can.Message(arbitration_id=0x082, data=b"", is_extended_id=False),
    ]
    for msg in bad:
        bare_driver.on_message(msg)
    bare_driver.on_message(can.Message(arbitration_id=0x701, data=b"\x05", is_extended_id=False))
    status = bare_driver.drive_status()
    assert status.rx_errors == 3
    assert "EMCY payload length 0 bytes" in status.last_error
    assert status.receive_thread_alive
    assert status.nodes[0].nmt_state is NmtState.OPERATIONAL


def test_start_without_drives_names_node_and_object(bare_driver: CanopenArmDriver) -> None:
    t0 = time.monotonic()
    with pytest.raises(SdoError, match=r"node 1: SDO write 0x6060:00 failed: mode CSP"):
        bare_driver.start()
    assert time.monotonic() - t0 >= 0.1  # kept asking for boot_timeout_s


def test_shutdown_is_idempotent_and_closes() -> None:
    bus = can.Bus(interface="virtual", channel=channel())
    drv = CanopenArmDriver(bus)
    drv.shutdown()
    drv.shutdown()
    assert drv.closed
    with pytest.raises(DriverClosedError):
        drv.read_state()
    with pytest.raises(DriverClosedError):
        drv.enable()
    bus.send(can.Message(arbitration_id=0x80, is_extended_id=False))  # not owned: still open
    bus.shutdown()


def test_owned_bus_is_shut_down_with_the_driver() -> None:
    ch = channel()
    with CanopenArmDriver.open(interface="virtual", channel=ch):
        assert ch in virtual.channels
    assert ch not in virtual.channels  # its only bus was shut down


def test_missing_socketcan_channel_is_a_clear_error() -> None:
    with pytest.raises(BusUnavailableError, match=r"interface='socketcan' channel='vcan9'"):
        CanopenArmDriver.open(interface="socketcan", channel="vcan9")
    with pytest.raises(BusUnavailableError, match="channel='x'"):
        open_bus("no-such-interface", "x")


def test_sync_source_strategy() -> None:
    bus = can.Bus(interface="virtual", channel=channel())
    try:
        assert isinstance(default_sync_source(bus), ThreadSyncSource)
        with pytest.raises(DriverError, match="ThreadBasedCyclicSendTask, not the kernel"):
            KernelSyncSource().start(bus, 0.004, lambda: None)
        calls: list[int] = []
        src = ThreadSyncSource()
        src.start(bus, 0.002, lambda: calls.append(1))
        deadline = time.monotonic() + 2.0
        while len(calls) < 5 and time.monotonic() < deadline:
            time.sleep(0.001)
        src.stop()
        src.stop()
        n = len(calls)
        assert not src.alive and n >= 5
    finally:
        bus.shutdown()


class _EchoSync(SyncSource):
    """Kernel-timed, but the test puts the SYNC echoes on the bus itself."""

    kernel_timed = True

    def start(self, bus: can.BusABC, period_s: float, cycle: Callable[[], None]) -> None:
        pass

    def stop(self) -> None:
        pass

    @property
    def description(self) -> str:
        return "SYNC echoes sent by the test"


def test_backlog_of_kernel_sync_echoes_runs_one_cycle_not_a_burst() -> None:
    """A receive thread that was late finds several SYNC echoes queued: it skips to the
    newest (one cycle, one set of RPDOs) instead of sending a setpoint per missed SYNC back
    to back (the drives would latch only the last: a demand jump of several periods). The
    TPDOs in between still count one sample per SYNC, so the velocity stays right."""
    ch = channel()
    bus, peer = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    drv = CanopenArmDriver(bus, CanopenConfig(), sync_source=_EchoSync())
    drv._lifecycle = Lifecycle.INACTIVE  # as after start(): SYNC echoes run cycles
    release, entered = threading.Event(), threading.Event()
    cycles: list[float] = []

    def hook(now_s: float) -> None:
        cycles.append(now_s)
        entered.set()
        release.wait(5.0)  # the first cycle stalls: the next frames queue up meanwhile

    def sync() -> can.Message:
        return can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)

    def tpdo(rad: float) -> can.Message:
        data = cia402.encode_tpdo1(SCALE.rad_to_counts(rad), 0x0637)
        return can.Message(arbitration_id=0x181, data=data, is_extended_id=False)

    rpdos: list[can.Message] = []
    try:
        drv.set_cycle_hook(hook)
        peer.send(sync())
        assert entered.wait(5.0)
        step_rad = 0.001  # per 4 ms SYNC period: 0.25 rad/s
        for i in range(4):  # four periods' traffic while the thread is stalled
            peer.send(tpdo(i * step_rad))
            peer.send(sync())
        release.set()
        deadline = time.monotonic() + 5.0
        while len(cycles) < 2 and time.monotonic() < deadline:
            time.sleep(0.001)
        time.sleep(0.05)  # any further (wrong) cycles would run now
        while (msg := peer.recv(timeout=0.0)) is not None:
            rpdos.append(msg)
        assert len(cycles) == 2, cycles  # the stalled one, then one for the four queued
        assert drv.syncs_skipped == 3
        rpdo_ids = [m.arbitration_id for m in rpdos if 0x200 < m.arbitration_id < 0x280]
        assert rpdo_ids == [0x201, 0x202, 0x203, 0x204, 0x205] * 2  # two cycles, not five
        state = drv.read_state()
        assert state.q_rad[0] == pytest.approx(3 * step_rad, abs=1.0 / SCALE.counts_per_rad)
        assert state.qd_rad_s[0] == pytest.approx(0.25, rel=1e-3)
    finally:
        release.set()
        drv._lifecycle = Lifecycle.UNCONFIGURED  # nothing to disable: no drives on this bus
        drv.shutdown()
        peer.shutdown()
        bus.shutdown()
