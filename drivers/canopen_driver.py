"""The real backend: CiA 402 cyclic synchronous position (mode 8) over any python-can bus.

One CANopen node per joint. Start-up: NMT enter pre-operational, SDO configuration with the
``canopen`` package (0x6060 = 8, heartbeat 0x1017/0x1016, following error 0x6065/0x6066,
quick stop 0x605A/0x6085, interpolation period 0x60C2, PDO mapping), NMT start, then SYNC.
``enable()`` walks the CiA 402 state machine to OPERATION ENABLED holding the current position.

Each cycle the host sends SYNC, then one RPDO1 per node (0x607A target + 0x6040 controlword);
each drive answers the SYNC with TPDO1 (0x6064 actual + 0x6041 statusword). Who emits SYNC is a
``SyncSource``: on SocketCAN the kernel broadcast manager (``KernelSyncSource``; the host's cycle
then runs on the SYNC's loopback echo), elsewhere a thread (``ThreadSyncSource``).

The host heartbeat is sent from the same cycle, not from the kernel, on purpose: if the Python
control path stops, the heartbeat stops with it and the drives' heartbeat consumer (0x1016)
quick-stops them. A kernel-timed heartbeat would keep the drives happy while the host is dead.

Receive path: one thread reads the bus and hands each frame to ``DriveTracker`` (pure
bookkeeping, time passed in) and SDO responses to ``canopen``. No exception escapes it: each is
counted and reported in ``DriveStatus``. A feedback-age watchdog, run every cycle, catches what
the counter cannot (a dead reader, a silent drive) and commands quick stop.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Self

import can
import canopen
import numpy as np

from drivers import cia402
from drivers.base import (
    N_JOINTS,
    ArmDriver,
    Clock,
    CommandResult,
    CommandStatus,
    DriveHealth,
    DriveStatus,
    EmcyRecord,
    FeedbackStatus,
    FloatArray,
    MeasuredState,
    NodeStatus,
    open_bus,
)
from drivers.base import Lifecycle as Lifecycle  # noqa: PLC0414 - re-exported: its former home
from drivers.cia402 import Cia402State, FrameKind, NmtCommand, NmtState, PositionScale
from drivers.errors import DriverError, EnableTimeoutError, InvalidInputError, SdoError

LOG = logging.getLogger(__name__)

# --- configuration ---------------------------------------------------------------------------

CLASSICAL_CAN_MAX_BITRATE_BPS = 1_000_000
"""Classical CAN (ISO 11898-1/-2) signals at up to 1 Mbit/s; CiA 301's bit-timing table
ends there too. A higher figure would make the bus-load check pass for a load the wire
cannot carry."""
BACKLOG_MAX = 256
"""Frames the receive thread takes off the socket at once after a kernel SYNC echo (about 20
cycles of this bus's traffic); see ``CanopenArmDriver.on_frames``."""


@dataclass(frozen=True)
class CanopenConfig:
    """Everything the CANopen backend needs to know; validated on construction.

    Times are seconds unless the name says ``_ms`` (where the object dictionary wants ms).
    The cyclic bus load is checked here: a configuration above ``max_bus_load`` raises
    ``BusLoadError`` stating the numbers.
    """

    node_ids: tuple[int, ...] = (1, 2, 3, 4, 5)
    host_node_id: int = 0x7F
    sync_period_s: float = 0.004
    bitrate_bps: int = 1_000_000
    max_bus_load: float = 0.7
    scales: tuple[PositionScale, ...] = (PositionScale(),) * N_JOINTS
    heartbeat_producer_ms: int = 50
    """Drives' heartbeat period, written to 0x1017."""
    heartbeat_timeout_s: float = 0.2
    """Host side: a drive whose last heartbeat is older than this is reported lost."""
    host_heartbeat_period_s: float = 0.05
    host_heartbeat_consumer_ms: int = 250
    """Drives' consumer time for the host heartbeat, written to 0x1016:01."""
    feedback_timeout_s: float = 0.05
    """Watchdog: TPDO1 older than this while enabled trips it (about 12 cycles at 250 Hz).
    Not scaled with the period: it also bounds how far apart in time the five joints'
    samples of one measured state can be, and the measured pivot error assumes one instant
    (at 0.35 rad/s, 120 ms of skew between joints reads as several mm off the pivot)."""
    watchdog_quick_stop: bool = True
    """On a watchdog trip, command quick stop to every drive (else only report it)."""
    following_error_window_rad: float = 0.02
    following_error_timeout_ms: int = 20
    quick_stop_option: int = 6
    """0x605A: 6 = slow down on the quick stop ramp and stay in QUICK STOP ACTIVE."""
    quick_stop_decel_rad_s2: tuple[float, ...] = (1.4, 1.4, 1.4, 2.1, 2.1)
    """0x6085 per joint, rad/s^2; default twice the Saroa acceleration limits."""
    configure_sdo: bool = True
    configure_pdo_mapping: bool = True
    sdo_timeout_s: float = 0.3
    boot_timeout_s: float = 2.0
    """How long ``start()`` keeps asking a node that does not answer its first SDO (drives
    often boot slower than the host)."""
    emcy_history: int = 64

    def __post_init__(self) -> None:
        if len(self.node_ids) != N_JOINTS:
            raise InvalidInputError(f"node_ids {self.node_ids} must list {N_JOINTS} nodes")
        for n in (*self.node_ids, self.host_node_id):
            cia402.check_node_id(n)
        if len(set(self.node_ids)) != N_JOINTS or self.host_node_id in self.node_ids:
            raise InvalidInputError(
                f"node_ids {self.node_ids} and host_node_id {self.host_node_id} must be distinct"
            )
        if len(self.scales) != N_JOINTS:
            raise InvalidInputError(f"scales has {len(self.scales)} entries, need {N_JOINTS}")
        if len(self.quick_stop_decel_rad_s2) != N_JOINTS:
            raise InvalidInputError(
                f"quick_stop_decel_rad_s2 has {len(self.quick_stop_decel_rad_s2)} entries, "
                f"need {N_JOINTS}"
            )
        for name in (
            "sync_period_s",
            "heartbeat_timeout_s",
            "host_heartbeat_period_s",
            "feedback_timeout_s",
            "sdo_timeout_s",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name} {value} must be finite and > 0")
        if not (math.isfinite(self.boot_timeout_s) and self.boot_timeout_s >= 0):
            raise InvalidInputError(f"boot_timeout_s {self.boot_timeout_s} must be finite, >= 0")
        for name, value, limit in (
            ("heartbeat_producer_ms", self.heartbeat_producer_ms, cia402.UINT16_MAX),
            ("host_heartbeat_consumer_ms", self.host_heartbeat_consumer_ms, cia402.UINT16_MAX),
            ("following_error_timeout_ms", self.following_error_timeout_ms, cia402.UINT16_MAX),
        ):
            if not 0 <= value <= limit:
                raise InvalidInputError(f"{name} {value} outside [0, {limit}]")
        if not -32768 <= self.quick_stop_option <= 32767:
            raise InvalidInputError(f"quick_stop_option {self.quick_stop_option} is not int16")
        if not 0 < self.bitrate_bps <= CLASSICAL_CAN_MAX_BITRATE_BPS:
            raise InvalidInputError(
                f"bitrate_bps {self.bitrate_bps} outside (0, {CLASSICAL_CAN_MAX_BITRATE_BPS}] "
                "bit/s (classical CAN)"
            )
        if self.emcy_history < 1:
            raise InvalidInputError(f"emcy_history {self.emcy_history} must be >= 1")
        interpolation_period(self.sync_period_s)  # raises if not representable in 0x60C2
        self.bus_load.require_ok()

    @property
    def bus_load(self) -> cia402.BusLoad:
        """Worst-case load of the cyclic traffic plus all heartbeats (1-byte frames)."""
        hb_frames_per_s = N_JOINTS * 1000.0 / max(self.heartbeat_producer_ms, 1) + (
            1.0 / self.host_heartbeat_period_s
        )
        return cia402.compute_bus_load(
            rate_hz=1.0 / self.sync_period_s,
            bitrate_bps=self.bitrate_bps,
            n_nodes=N_JOINTS,
            extra_bits_per_s=hb_frames_per_s * cia402.frame_bits_worst_case(1),
            max_load_fraction=self.max_bus_load,
        )


def interpolation_period(period_s: float) -> tuple[int, int]:
    """0x60C2 interpolation time period: (value uint8, index int8) with period = value * 10^index.

    Picks the largest exponent in -6..0 that represents ``period_s`` exactly (within 1 ppm)
    with value <= 255; raises if none does.
    """
    for index in range(0, -7, -1):
        value = period_s / 10.0**index
        if 1 <= round(value) <= 255 and abs(value - round(value)) <= 1e-6 * value:
            return round(value), index
    raise InvalidInputError(
        f"sync period {period_s} s is not representable in 0x60C2 (value 1..255 x 10^-6..10^0 s)"
    )


@dataclass(frozen=True)
class SdoWrite:
    """One SDO download: object index, subindex, payload bytes, and what it sets."""

    index: int
    subindex: int
    data: bytes
    what: str


def sdo_configuration(config: CanopenConfig, joint: int) -> tuple[SdoWrite, ...]:
    """The SDO writes that configure joint ``joint``'s drive for CSP, in order (pure)."""
    node_id = config.node_ids[joint]
    scale = config.scales[joint]
    period_value, period_index = interpolation_period(config.sync_period_s)
    window = scale.magnitude_to_counts(
        config.following_error_window_rad, quantity="following error window (0x6065)"
    )
    decel = scale.magnitude_to_counts(
        config.quick_stop_decel_rad_s2[joint], quantity="quick stop deceleration (0x6085)"
    )
    consumer = (config.host_node_id << 16) | config.host_heartbeat_consumer_ms
    writes = [
        SdoWrite(cia402.OD_MODES_OF_OPERATION, 0, struct.pack("<b", cia402.MODE_CSP), "mode CSP"),
        SdoWrite(cia402.OD_INTERPOLATION_PERIOD, 1, struct.pack("<B", period_value), "period"),
        SdoWrite(cia402.OD_INTERPOLATION_PERIOD, 2, struct.pack("<b", period_index), "10^x"),
        SdoWrite(
            cia402.OD_HEARTBEAT_PRODUCER,
            0,
            struct.pack("<H", config.heartbeat_producer_ms),
            "heartbeat producer ms",
        ),
        SdoWrite(cia402.OD_HEARTBEAT_CONSUMER, 1, struct.pack("<I", consumer), "host heartbeat"),
        SdoWrite(cia402.OD_FOLLOWING_ERROR_WINDOW, 0, struct.pack("<I", window), "FE window"),
        SdoWrite(
            cia402.OD_FOLLOWING_ERROR_TIMEOUT,
            0,
            struct.pack("<H", config.following_error_timeout_ms),
            "FE timeout ms",
        ),
        SdoWrite(
            cia402.OD_QUICK_STOP_OPTION, 0, struct.pack("<h", config.quick_stop_option), "QS opt"
        ),
        SdoWrite(cia402.OD_QUICK_STOP_DECELERATION, 0, struct.pack("<I", decel), "QS decel"),
    ]
    if config.configure_pdo_mapping:
        for comm, mapping, cob_id, entries in (
            (
                cia402.OD_RPDO1_COMM,
                cia402.OD_RPDO1_MAPPING,
                cia402.rpdo1_cob_id(node_id),
                cia402.RPDO1_MAPPING,
            ),
            (
                cia402.OD_TPDO1_COMM,
                cia402.OD_TPDO1_MAPPING,
                cia402.tpdo1_cob_id(node_id),
                cia402.TPDO1_MAPPING,
            ),
        ):
            u32 = struct.Struct("<I")
            writes.append(
                SdoWrite(comm, 1, u32.pack(cia402.PDO_COB_ID_INVALID | cob_id), "PDO off")
            )
            writes.append(SdoWrite(mapping, 0, b"\x00", "mapping count 0"))
            writes.extend(
                SdoWrite(mapping, i + 1, u32.pack(entry), f"map 0x{entry:08X}")
                for i, entry in enumerate(entries)
            )
            writes.append(SdoWrite(mapping, 0, bytes((len(entries),)), "mapping count"))
            writes.append(
                SdoWrite(comm, 2, bytes((cia402.PDO_TRANSMISSION_SYNC,)), "transmission sync")
            )
            writes.append(SdoWrite(comm, 1, u32.pack(cob_id), "PDO on"))
    return tuple(writes)


# --- SYNC sources ------------------------------------------------------------------------------


class SyncSource(ABC):
    """Who emits SYNC (COB-ID 0x080) and what runs the host's cycle."""

    kernel_timed: bool = False
    """True: the kernel sends SYNC; the driver runs its cycle when it receives the echo."""

    @abstractmethod
    def start(self, bus: can.BusABC, period_s: float, cycle: Callable[[], None]) -> None:
        """Start emitting. A thread source calls ``cycle()`` each period (it sends SYNC)."""

    @abstractmethod
    def stop(self) -> None:
        """Stop emitting; idempotent."""

    @property
    @abstractmethod
    def description(self) -> str: ...

    @property
    def cycles(self) -> int | None:
        """SYNCs emitted since the start, if this source counts them."""
        return None


class ThreadSyncSource(SyncSource):
    """A Python thread calls the cycle every period, on absolute deadlines (no drift).

    Timed with ``time.perf_counter`` (real time by necessity). A cycle late by more than one
    period is not repeated to catch up; ``overruns`` counts those.
    """

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.period_s = math.nan
        self._cycles = 0
        self.overruns = 0

    def start(self, bus: can.BusABC, period_s: float, cycle: Callable[[], None]) -> None:
        if self._thread is not None:
            raise DriverError("ThreadSyncSource already started")
        self.period_s = period_s
        self._stop.clear()
        self._thread = threading.Thread(
            target=self._run, args=(period_s, cycle), name="saroa-sync", daemon=True
        )
        self._thread.start()

    def _run(self, period_s: float, cycle: Callable[[], None]) -> None:
        next_t = time.perf_counter()
        while not self._stop.is_set():
            try:
                cycle()
            except Exception:  # the cycle catches its own errors; this is the last line
                LOG.exception("SYNC cycle failed")
            self._cycles += 1
            next_t += period_s
            delay = next_t - time.perf_counter()
            if delay < -period_s:
                self.overruns += 1
                next_t = time.perf_counter()
            elif delay > 0:
                self._stop.wait(delay)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=1.0)

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def cycles(self) -> int:
        """SYNCs emitted (cycles run) since the start."""
        return self._cycles

    @property
    def description(self) -> str:
        return f"thread SYNC every {self.period_s * 1e3:g} ms"


class KernelSyncSource(SyncSource):
    """SYNC from the Linux kernel broadcast manager via python-can ``send_periodic``.

    Only for SocketCAN buses: python-can must return its socketcan ``CyclicSendTask`` (the BCM);
    anything else (a thread-based task) is refused, because then no SYNC echo would arrive.
    """

    kernel_timed = True

    def __init__(self) -> None:
        self._task: can.broadcastmanager.CyclicSendTaskABC | None = None
        self.period_s = math.nan

    def start(self, bus: can.BusABC, period_s: float, cycle: Callable[[], None]) -> None:
        from can.interfaces.socketcan import CyclicSendTask

        msg = can.Message(
            arbitration_id=cia402.SYNC_COB_ID, data=cia402.encode_sync(), is_extended_id=False
        )
        task = bus.send_periodic(msg, period_s, store_task=False)
        if not isinstance(task, CyclicSendTask):
            task.stop()
            raise DriverError(
                f"send_periodic on {bus.channel_info} returned {type(task).__name__}, not the "
                "kernel broadcast manager's socketcan CyclicSendTask; use ThreadSyncSource"
            )
        self._task = task
        self.period_s = period_s

    def stop(self) -> None:
        if self._task is not None:
            self._task.stop()
            self._task = None

    @property
    def description(self) -> str:
        return f"kernel BCM SYNC every {self.period_s * 1e3:g} ms"


def default_sync_source(bus: can.BusABC) -> SyncSource:
    """``KernelSyncSource`` on a SocketCAN bus, else ``ThreadSyncSource``."""
    try:
        from can.interfaces.socketcan import SocketcanBus
    except ImportError:  # pragma: no cover - non-Linux
        return ThreadSyncSource()
    return KernelSyncSource() if isinstance(bus, SocketcanBus) else ThreadSyncSource()


# --- receive-side bookkeeping (pure: time passed in) ------------------------------------------


@dataclass
class _NodeTrack:
    node_id: int
    scale: PositionScale
    tpdo_t_s: float | None = None
    position_counts: int | None = None
    statusword: int | None = None
    q_rad: float = math.nan
    sample_sync: int = -1
    sample_period: int = 0
    history: deque[tuple[int, float]] = field(default_factory=lambda: deque(maxlen=5))
    qd_rad_s: float = 0.0
    qd_known: bool = False
    heartbeat_t_s: float | None = None
    nmt_state: NmtState | None = None
    emcy_active: bool = False


@dataclass
class _Counters:
    rx_errors: int = 0
    tx_errors: int = 0
    last_error: str = ""
    frames: int = 0


@dataclass(frozen=True)
class Expectation:
    """What the host has commanded, so the tracker knows which silence or state is a fault."""

    operational: bool = False
    """NMT start sent: heartbeats must say OPERATIONAL and TPDO1 must arrive every SYNC."""
    enabled: bool = False
    """Enabled and not quick-stopped by the host: every drive must be OPERATION ENABLED."""


class DriveTracker:
    """Everything the host knows about the drives, built from received frames. Thread-safe.

    ``on_frame(cob_id, data, t_s)`` takes each received frame with its receive time on the
    driver's clock; ``note_sync(t_s)`` each SYNC sent. ``measured_state(now_s)`` and
    ``drive_status(now_s, ...)`` are pure functions of that history and ``now_s``.
    """

    def __init__(
        self,
        node_ids: Sequence[int],
        scales: Sequence[PositionScale],
        *,
        sync_period_s: float,
        heartbeat_timeout_s: float,
        feedback_timeout_s: float,
        emcy_history: int = 64,
    ) -> None:
        self._nodes = [_NodeTrack(n, s) for n, s in zip(node_ids, scales, strict=True)]
        self._by_id = {t.node_id: t for t in self._nodes}
        self._sync_period_s = sync_period_s
        self._heartbeat_timeout_s = heartbeat_timeout_s
        self.feedback_timeout_s = feedback_timeout_s
        self._emcy: deque[EmcyRecord] = deque(maxlen=emcy_history)
        self._sync_count = 0
        self._counters = _Counters()
        self._lock = threading.Lock()
        self.feedback_changed = threading.Condition(self._lock)
        """Notified on every TPDO1; wait on it to react to fresh feedback."""

    @property
    def node_ids(self) -> tuple[int, ...]:
        return tuple(t.node_id for t in self._nodes)

    def note_sync(self, t_s: float) -> None:
        """A SYNC was (or is about to be) put on the bus at ``t_s``."""
        with self._lock:
            self._sync_count += 1

    def on_frame(self, cob_id: int, data: bytes, t_s: float) -> None:
        """Account one received frame; raises ``InvalidInputError`` on a malformed payload."""
        kind, node_id = cia402.classify_cob_id(cob_id)
        with self._lock:
            self._counters.frames += 1
            track = self._by_id.get(node_id)
            if track is None:
                return
            if kind is FrameKind.TPDO1:
                self._on_tpdo(track, cia402.decode_tpdo1(data), t_s)
                self.feedback_changed.notify_all()
            elif kind is FrameKind.HEARTBEAT:
                track.nmt_state = cia402.decode_heartbeat(data)
                track.heartbeat_t_s = t_s
            elif kind is FrameKind.EMCY:
                emcy = cia402.decode_emcy(data)
                self._emcy.append(
                    EmcyRecord(
                        t_s, node_id, emcy.error_code, emcy.error_register, emcy.manufacturer_data
                    )
                )
                track.emcy_active = emcy.error_code != cia402.EMCY_NO_ERROR
                LOG.warning("%s", self._emcy[-1].describe())

    def _on_tpdo(self, track: _NodeTrack, tpdo: cia402.Tpdo1, t_s: float) -> None:
        """Velocity: TPDO1 answers every SYNC, so consecutive samples are one period apart
        (however late the host reads them); a gap of 3 or more SYNCs since the previous sample
        counts as lost samples. Finite difference over the last 4 periods."""
        q_rad = track.scale.counts_to_rad(tpdo.position_actual_counts)
        if track.sample_sync >= 0:
            gap = self._sync_count - track.sample_sync
            track.sample_period += gap if gap >= 3 else 1
        track.history.append((track.sample_period, q_rad))
        if len(track.history) >= 2:
            (p0, q0), (p1, q1) = track.history[0], track.history[-1]
            track.qd_rad_s = (q1 - q0) / ((p1 - p0) * self._sync_period_s)
            track.qd_known = True
        track.q_rad = q_rad
        track.position_counts = tpdo.position_actual_counts
        track.statusword = tpdo.statusword
        track.tpdo_t_s = t_s
        track.sample_sync = self._sync_count

    def record_rx_error(self, exc: BaseException) -> None:
        with self._lock:
            self._counters.rx_errors += 1
            self._counters.last_error = f"receive: {type(exc).__name__}: {exc}"

    def record_tx_error(self, exc: BaseException) -> None:
        with self._lock:
            self._counters.tx_errors += 1
            self._counters.last_error = f"send: {type(exc).__name__}: {exc}"

    def clear_emcy(self) -> None:
        """Forget active EMCYs (after a successful fault reset); the history stays."""
        with self._lock:
            for t in self._nodes:
                t.emcy_active = False

    def forget_feedback(self) -> None:
        """Drop feedback samples (before re-enabling), so only fresh ones count."""
        with self._lock:
            for t in self._nodes:
                t.tpdo_t_s = None
                t.statusword = None
                t.position_counts = None
                t.sample_sync = -1
                t.history.clear()
                t.qd_known = False
                t.qd_rad_s = 0.0

    def snapshot(self) -> tuple[tuple[int | None, int | None], ...]:
        """Per node (statusword, position actual counts), None where nothing arrived."""
        with self._lock:
            return tuple((t.statusword, t.position_counts) for t in self._nodes)

    def feedback_ages(self, now_s: float) -> tuple[float, ...]:
        with self._lock:
            return tuple(_age(now_s, t.tpdo_t_s) for t in self._nodes)

    def measured_state(self, now_s: float) -> MeasuredState:
        with self._lock:
            ages = np.array([_age(now_s, t.tpdo_t_s) for t in self._nodes])
            q = np.array([t.q_rad for t in self._nodes])
            qd_known = all(t.qd_known for t in self._nodes)
            qd = np.array([t.qd_rad_s if t.qd_known else 0.0 for t in self._nodes])
            sw = tuple(t.statusword if t.statusword is not None else 0 for t in self._nodes)
            states = tuple(_state(t.statusword) for t in self._nodes)
            times = [t.tpdo_t_s for t in self._nodes if t.tpdo_t_s is not None]
            missing = [t.node_id for t in self._nodes if t.tpdo_t_s is None]
        stale = [
            (n, a)
            for n, a in zip(self.node_ids, ages, strict=True)
            if math.isfinite(a) and a > self.feedback_timeout_s
        ]
        if missing:
            status = FeedbackStatus.NO_FEEDBACK
            reason = f"no feedback (TPDO1) yet from node(s) {_ids(missing)}"
        elif stale:
            status = FeedbackStatus.STALE
            reason = "; ".join(
                f"node {n}: feedback age {a:.3f} s > {self.feedback_timeout_s:.3f} s"
                for n, a in stale
            )
        else:
            status = FeedbackStatus.OK
            reason = f"all {len(ages)} joints fresh, oldest sample {float(ages.max()):.4f} s"
        for arr in (q, qd, ages):
            arr.setflags(write=False)
        return MeasuredState(
            status=status,
            reason=reason,
            t_s=max(times) if times else math.nan,
            q_rad=q,
            qd_rad_s=qd,
            qd_known=qd_known,
            statusword=sw,
            cia402_state=states,
            age_s=ages,
        )

    def drive_status(
        self,
        now_s: float,
        expect: Expectation,
        *,
        watchdog_reason: str = "",
        receive_thread_alive: bool = True,
    ) -> DriveStatus:
        causes: list[str] = []
        nodes: list[NodeStatus] = []
        with self._lock:
            for t in self._nodes:
                hb_age = _age(now_s, t.heartbeat_t_s)
                fb_age = _age(now_s, t.tpdo_t_s)
                hb_lost = hb_age > self._heartbeat_timeout_s
                fb_stale = expect.operational and fb_age > self.feedback_timeout_s
                state = _state(t.statusword)
                fe = t.statusword is not None and bool(t.statusword & cia402.SW_CSP_FOLLOWING_ERROR)
                drive_fault = state in (Cia402State.FAULT, Cia402State.FAULT_REACTION_ACTIVE)
                fault = drive_fault or t.emcy_active
                n = t.node_id
                if hb_lost:
                    causes.append(
                        f"node {n}: no heartbeat received"
                        if t.heartbeat_t_s is None
                        else f"node {n}: heartbeat age {hb_age:.3f} s > "
                        f"{self._heartbeat_timeout_s:.3f} s"
                    )
                elif expect.operational and t.nmt_state is not NmtState.OPERATIONAL:
                    name = t.nmt_state.name if t.nmt_state is not None else "unknown"
                    causes.append(f"node {n}: NMT state {name}, expected OPERATIONAL")
                if fb_stale:
                    causes.append(
                        f"node {n}: feedback age {fb_age:.3f} s > {self.feedback_timeout_s:.3f} s"
                    )
                if fe:
                    causes.append(f"node {n}: following error (statusword bit 13)")
                if drive_fault:
                    causes.append(f"node {n}: {state.value} (statusword 0x{t.statusword:04X})")
                elif expect.enabled and state is not Cia402State.OPERATION_ENABLED:
                    causes.append(f"node {n}: {state.value}, expected OPERATION ENABLED")
                if t.emcy_active:
                    last = [e for e in self._emcy if e.node_id == n]
                    code = f"0x{last[-1].error_code:04X}" if last else "?"
                    causes.append(f"node {n}: EMCY {code} active")
                nodes.append(
                    NodeStatus(
                        node_id=n,
                        nmt_state=t.nmt_state,
                        heartbeat_age_s=hb_age,
                        heartbeat_lost=hb_lost,
                        feedback_age_s=fb_age,
                        feedback_stale=fb_stale,
                        statusword=t.statusword,
                        cia402_state=state,
                        following_error=fe,
                        fault=fault,
                        emcy_active=t.emcy_active,
                    )
                )
            emcy = tuple(self._emcy)
            counters = _Counters(**vars(self._counters))
        if watchdog_reason:
            causes.append(watchdog_reason)
        if not receive_thread_alive:
            causes.append("receive thread not running")
        return DriveStatus(
            status=DriveHealth.FAULT if causes else DriveHealth.OK,
            reason="; ".join(causes) if causes else "ok",
            t_s=now_s,
            nodes=tuple(nodes),
            emcy=emcy,
            rx_errors=counters.rx_errors,
            tx_errors=counters.tx_errors,
            last_error=counters.last_error,
            watchdog_tripped=bool(watchdog_reason),
            receive_thread_alive=receive_thread_alive,
        )


def _is_sync(msg: can.Message) -> bool:
    """A SYNC frame (COB-ID 0x080, standard data frame)."""
    return msg.arbitration_id == cia402.SYNC_COB_ID and not (
        msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id
    )


def _age(now_s: float, t_s: float | None) -> float:
    return math.inf if t_s is None else max(0.0, now_s - t_s)


def _state(statusword: int | None) -> Cia402State:
    return Cia402State.UNKNOWN if statusword is None else cia402.decode_statusword(statusword)


def _ids(ids: Sequence[int]) -> str:
    return ", ".join(str(i) for i in ids)


# --- the driver ----------------------------------------------------------------------------------


@dataclass
class _Command:
    """What goes into the next RPDO1 of each node."""

    targets_counts: list[int] = field(default_factory=lambda: [0] * N_JOINTS)
    controlwords: list[int] = field(default_factory=lambda: [cia402.CW_DISABLE_VOLTAGE] * N_JOINTS)


class CanopenArmDriver(ArmDriver):
    """CiA 402 CSP driver for the five Saroa joints over a python-can bus.

    ``bus`` is any python-can bus (``socketcan``, ``virtual``, ...); the driver shuts it down
    only if ``owns_bus`` (as ``open()`` arranges). ``clock`` stamps every received frame and
    measures every age (heartbeat, feedback, watchdog); the timeouts of the blocking calls
    (``enable``, ``disable``, SDO) are real time. ``sync_source`` defaults to
    ``default_sync_source(bus)``.
    """

    def __init__(
        self,
        bus: can.BusABC,
        config: CanopenConfig | None = None,
        *,
        clock: Clock | None = None,
        sync_source: SyncSource | None = None,
        owns_bus: bool = False,
    ) -> None:
        super().__init__(clock=clock)
        self.config = config if config is not None else CanopenConfig()
        self._bus = bus
        self._owns_bus = owns_bus
        self._sync_source = sync_source if sync_source is not None else default_sync_source(bus)
        self._lifecycle = Lifecycle.UNCONFIGURED
        self._lock = threading.Lock()
        self._command = _Command()
        self._host_hb_due_s = -math.inf
        self._watchdog_reason = ""
        self._cycle_hook: Callable[[float], None] | None = None
        self.hook_errors = 0
        self.syncs_skipped = 0
        """Kernel SYNC echoes whose cycle was skipped because a newer one was already queued
        (the receive thread was late; ``on_frames``)."""
        self._tracker = DriveTracker(
            self.config.node_ids,
            self.config.scales,
            sync_period_s=self.config.sync_period_s,
            heartbeat_timeout_s=self.config.heartbeat_timeout_s,
            feedback_timeout_s=self.config.feedback_timeout_s,
            emcy_history=self.config.emcy_history,
        )
        self._network = canopen.Network(bus)
        self._sdo_nodes: dict[int, canopen.RemoteNode] = {}
        for n in self.config.node_ids:
            node = canopen.RemoteNode(n, canopen.ObjectDictionary())  # type: ignore[no-untyped-call]
            node.sdo.RESPONSE_TIMEOUT = self.config.sdo_timeout_s
            self._network.add_node(node)
            self._sdo_nodes[n] = node
        self._rx_stop = threading.Event()
        self._rx_thread = threading.Thread(target=self._rx_loop, name="saroa-can-rx", daemon=True)
        self._rx_thread.start()

    @classmethod
    def open(
        cls,
        *,
        interface: str,
        channel: str,
        config: CanopenConfig | None = None,
        clock: Clock | None = None,
        sync_source: SyncSource | None = None,
        **bus_kwargs: Any,
    ) -> Self:
        """Open the bus (``BusUnavailableError`` naming the channel if that fails) and own it."""
        cfg = config if config is not None else CanopenConfig()
        bus_kwargs.setdefault("bitrate", cfg.bitrate_bps)
        bus = open_bus(interface, channel, **bus_kwargs)
        return cls(bus, cfg, clock=clock, sync_source=sync_source, owns_bus=True)

    # -- properties -----------------------------------------------------------------------------

    @property
    def lifecycle(self) -> Lifecycle:
        return self._lifecycle

    @property
    def sync_source(self) -> SyncSource:
        return self._sync_source

    @property
    def tracker(self) -> DriveTracker:
        return self._tracker

    @property
    def sync_cycles(self) -> int | None:
        return self._sync_source.cycles

    @property
    def sync_description(self) -> str:
        return self._sync_source.description

    def set_cycle_hook(self, hook: Callable[[float], None] | None) -> None:
        """Run ``hook(now_s)`` at the start of every SYNC cycle, before the RPDOs are built.

        The streaming loop uses it so that each setpoint it sets goes out with the very next
        SYNC (no phase drift between two timers). A hook that raises commands quick stop and
        is removed; ``hook_errors`` counts such failures.
        """
        self._cycle_hook = hook

    # -- start-up -------------------------------------------------------------------------------

    def start(self) -> CommandResult:
        """Configure the drives and start cyclic traffic (UNCONFIGURED -> INACTIVE).

        NMT enter pre-operational, the SDO writes of ``sdo_configuration`` (``SdoError`` names
        the node and object on failure), NMT start, then SYNC. Idempotent.
        """
        self._check_open()
        if self._lifecycle is not Lifecycle.UNCONFIGURED:
            return CommandResult(CommandStatus.OK, f"already started ({self._lifecycle.value})")
        for n in self.config.node_ids:
            self._send_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, n)
        if self.config.configure_sdo:
            for joint, n in enumerate(self.config.node_ids):
                writes = sdo_configuration(self.config, joint)
                self._sdo_write(n, writes[0], wait_s=self.config.boot_timeout_s)
                for w in writes[1:]:
                    self._sdo_write(n, w)
        for n in self.config.node_ids:
            self._send_nmt(NmtCommand.START, n)
        self._lifecycle = Lifecycle.INACTIVE
        self._sync_source.start(
            self._bus, self.config.sync_period_s, lambda: self._cycle(send_sync=True)
        )
        return CommandResult(
            CommandStatus.OK,
            f"nodes {_ids(self.config.node_ids)} configured and started; "
            f"{self._sync_source.description}; {self.config.bus_load.describe()}",
        )

    def _sdo_write(self, node_id: int, w: SdoWrite, *, wait_s: float = 0.0) -> None:
        """One SDO download; a node that does not answer is asked again for ``wait_s``."""
        deadline = time.monotonic() + wait_s
        while True:
            try:
                self._sdo_nodes[node_id].sdo.download(w.index, w.subindex, w.data)
                return
            except canopen.SdoAbortedError as exc:
                raise SdoError(node_id, w.index, w.subindex, f"{w.what}: aborted, {exc}") from exc
            except (canopen.SdoCommunicationError, can.CanError) as exc:
                if time.monotonic() >= deadline:
                    raise SdoError(node_id, w.index, w.subindex, f"{w.what}: {exc}") from exc

    def _send_nmt(self, command: NmtCommand, node_id: int) -> None:
        self._send(cia402.NMT_COB_ID, cia402.encode_nmt(command, node_id), raise_errors=True)

    # -- ArmDriver ------------------------------------------------------------------------------

    def enable(self, *, timeout_s: float = 2.0) -> CommandResult:
        self._check_open()
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise InvalidInputError(f"enable timeout_s {timeout_s} must be finite and > 0")
        self.start()
        t0 = time.monotonic()
        deadline = t0 + timeout_s
        with self._lock:
            self._watchdog_reason = ""
            if self._lifecycle is not Lifecycle.ACTIVE:
                self._tracker.forget_feedback()
        while True:
            snapshot = self._tracker.snapshot()
            pending: list[tuple[int, int | None, Cia402State]] = []
            with self._lock:
                for j, (sw, counts) in enumerate(snapshot):
                    state = _state(sw)
                    if state is not Cia402State.OPERATION_ENABLED:
                        pending.append((self.config.node_ids[j], sw, state))
                        if counts is not None:
                            self._command.targets_counts[j] = counts  # hold where it stands
                    if sw is not None:
                        self._command.controlwords[j] = cia402.controlword_towards_enabled(
                            state, self._command.controlwords[j]
                        )
                if not pending:
                    self._lifecycle = Lifecycle.ACTIVE
            if not pending:
                break
            if time.monotonic() >= deadline:
                node_id, sw, state = pending[0]
                with self._lock:
                    self._command.controlwords = [cia402.CW_SHUTDOWN] * N_JOINTS
                raise EnableTimeoutError(node_id, sw, state.value, timeout_s)
            with self._tracker.feedback_changed:
                self._tracker.feedback_changed.wait(timeout=2 * self.config.sync_period_s)
        self._tracker.clear_emcy()
        return CommandResult(
            CommandStatus.OK,
            f"nodes {_ids(self.config.node_ids)} OPERATION ENABLED after "
            f"{time.monotonic() - t0:.3f} s",
        )

    def disable(self, *, timeout_s: float = 1.0) -> CommandResult:
        self._check_open()
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            return CommandResult(CommandStatus.REJECTED, "communication not started")
        return self._disable(timeout_s)

    def _disable(self, timeout_s: float) -> CommandResult:
        """'Shutdown' (transitions 6, 8) to every drive; from QUICK STOP ACTIVE, 'disable
        voltage' (12), the only way out of it. Waits for no drive to have power on."""
        with self._lock:
            self._lifecycle = Lifecycle.INACTIVE
        powered = (
            Cia402State.SWITCHED_ON,
            Cia402State.OPERATION_ENABLED,
            Cia402State.QUICK_STOP_ACTIVE,
            Cia402State.FAULT_REACTION_ACTIVE,
            Cia402State.UNKNOWN,
        )
        deadline = time.monotonic() + timeout_s
        while True:
            snapshot = self._tracker.snapshot()
            with self._lock:
                self._command.controlwords = [
                    cia402.CW_DISABLE_VOLTAGE
                    if _state(sw) is Cia402State.QUICK_STOP_ACTIVE
                    else cia402.CW_SHUTDOWN
                    for sw, _ in snapshot
                ]
            left = [
                (n, sw)
                for n, (sw, _) in zip(self.config.node_ids, snapshot, strict=True)
                if _state(sw) in powered
            ]
            if not left:
                return CommandResult(CommandStatus.OK, "all drives disabled (power stage off)")
            if time.monotonic() >= deadline:
                return CommandResult(
                    CommandStatus.TIMEOUT,
                    "; ".join(
                        f"node {n} still {_state(sw).value} after {timeout_s:.3f} s"
                        for n, sw in left
                    ),
                )
            with self._tracker.feedback_changed:
                self._tracker.feedback_changed.wait(timeout=2 * self.config.sync_period_s)

    def quick_stop(self) -> CommandResult:
        self._check_open()
        if self._lifecycle is Lifecycle.UNCONFIGURED:
            return CommandResult(CommandStatus.REJECTED, "communication not started")
        with self._lock:
            self._command.controlwords = [cia402.CW_QUICK_STOP] * N_JOINTS
            self._lifecycle = Lifecycle.INACTIVE
        return CommandResult(
            CommandStatus.OK, f"quick stop commanded to nodes {_ids(self.config.node_ids)}"
        )

    def _send_setpoint(self, q_rad: FloatArray, t_s: float) -> CommandResult:
        counts = [
            scale.rad_to_counts(float(q), quantity=f"setpoint q_rad[{j}]")
            for j, (q, scale) in enumerate(zip(q_rad, self.config.scales, strict=True))
        ]
        not_enabled = [
            f"node {n} {_state(sw).value}" + (f" (statusword 0x{sw:04X})" if sw is not None else "")
            for n, (sw, _) in zip(self.config.node_ids, self._tracker.snapshot(), strict=True)
            if _state(sw) is not Cia402State.OPERATION_ENABLED
        ]
        with self._lock:
            if self._lifecycle is not Lifecycle.ACTIVE:
                why = f": {self._watchdog_reason}" if self._watchdog_reason else ""
                return CommandResult(
                    CommandStatus.REJECTED, f"driver is {self._lifecycle.value}, not enabled{why}"
                )
            if not_enabled:
                return CommandResult(CommandStatus.REJECTED, "; ".join(not_enabled))
            self._command.targets_counts = counts
        return CommandResult(CommandStatus.OK, "target set for the next SYNC")

    def read_state(self) -> MeasuredState:
        self._check_open()
        return self._tracker.measured_state(self.clock.monotonic())

    def drive_status(self) -> DriveStatus:
        self._check_open()
        lifecycle = self._lifecycle
        return self._tracker.drive_status(
            self.clock.monotonic(),
            Expectation(
                operational=lifecycle in (Lifecycle.INACTIVE, Lifecycle.ACTIVE),
                enabled=lifecycle is Lifecycle.ACTIVE,
            ),
            watchdog_reason=self._watchdog_reason,
            receive_thread_alive=self._rx_thread.is_alive(),
        )

    # -- cyclic path ----------------------------------------------------------------------------

    def _cycle(self, *, send_sync: bool) -> None:
        """One SYNC period: (SYNC), RPDO1 per node, host heartbeat when due. Never raises."""
        try:
            hook = self._cycle_hook  # read before the clock: a hook installed later must
            now = self.clock.monotonic()  # never see a time earlier than its installation
            self._tracker.note_sync(now)
            self._watchdog(now)
            if hook is not None:
                try:
                    hook(now)
                except Exception as exc:
                    self.hook_errors += 1
                    self._cycle_hook = None
                    LOG.exception("cycle hook failed; quick stop")
                    self._watchdog_reason = f"cycle hook failed: {exc!r}"
                    self.quick_stop()
            with self._lock:
                frames = [
                    (cia402.rpdo1_cob_id(n), cia402.encode_rpdo1(t, cw))
                    for n, t, cw in zip(
                        self.config.node_ids,
                        self._command.targets_counts,
                        self._command.controlwords,
                        strict=True,
                    )
                ]
                heartbeat = now >= self._host_hb_due_s
                if heartbeat:
                    self._host_hb_due_s = max(
                        self._host_hb_due_s + self.config.host_heartbeat_period_s, now
                    )
            if send_sync:
                self._send(cia402.SYNC_COB_ID, cia402.encode_sync())
            for cob_id, data in frames:
                self._send(cob_id, data)
            if heartbeat:
                self._send(
                    cia402.heartbeat_cob_id(self.config.host_node_id),
                    cia402.encode_heartbeat(NmtState.OPERATIONAL),
                )
        except Exception as exc:
            self._tracker.record_tx_error(exc)

    def _watchdog(self, now: float) -> None:
        """Feedback-age watchdog: while ACTIVE, TPDO1 older than the timeout trips it."""
        if self._lifecycle is not Lifecycle.ACTIVE:
            return
        ages = self._tracker.feedback_ages(now)
        limit = self.config.feedback_timeout_s
        late = [(n, a) for n, a in zip(self.config.node_ids, ages, strict=True) if a > limit]
        if not late:
            return
        reason = "watchdog: " + "; ".join(
            f"node {n} feedback age {a:.3f} s > {limit:.3f} s" for n, a in late
        )
        if not self._rx_thread.is_alive():
            reason += " (receive thread not running)"
        with self._lock:
            self._watchdog_reason = reason
            self._lifecycle = Lifecycle.INACTIVE
            if self.config.watchdog_quick_stop:
                self._command.controlwords = [cia402.CW_QUICK_STOP] * N_JOINTS
        LOG.error("%s%s", reason, "; quick stop" if self.config.watchdog_quick_stop else "")

    def _send(self, cob_id: int, data: bytes, *, raise_errors: bool = False) -> None:
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        try:
            self._bus.send(msg, timeout=self.config.sync_period_s)
        except can.CanError as exc:
            self._tracker.record_tx_error(exc)
            if raise_errors:
                raise DriverError(f"cannot send COB-ID 0x{cob_id:03X}: {exc}") from exc

    # -- receive path ---------------------------------------------------------------------------

    def _rx_loop(self) -> None:
        while not self._rx_stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.05)
            except Exception as exc:  # bus errors must not end the loop
                self._tracker.record_rx_error(exc)
                if self._rx_stop.wait(0.01):
                    return
                continue
            if msg is None:
                continue
            if self._sync_source.kernel_timed and _is_sync(msg):
                self.on_frames(self._backlog(msg))
            else:
                self.on_message(msg)

    def _backlog(self, first: can.Message) -> list[can.Message]:
        """``first`` and every frame already queued behind it (at most ``BACKLOG_MAX``)."""
        frames = [first]
        while len(frames) < BACKLOG_MAX:
            try:
                msg = self._bus.recv(timeout=0.0)
            except Exception as exc:
                self._tracker.record_rx_error(exc)
                break
            if msg is None:
                break
            frames.append(msg)
        return frames

    def on_frames(self, frames: Sequence[can.Message]) -> None:
        """Handle a batch of received frames in order, with one cycle for the batch's SYNCs.

        A backlog of kernel SYNC echoes means this thread was late (a stall of the host).
        Running one cycle per queued echo would send their setpoints back to back between
        two SYNCs; the drives latch only the last, so the demand would jump several periods
        at once and the arm would fall behind it (a following error made by the host). So,
        as the thread SYNC source does, a missed cycle is skipped, not caught up: the earlier
        echoes only count as SYNCs (the feedback bookkeeping stays one sample per SYNC), the
        newest runs the cycle, and the streamer sees the lateness. Never raises.
        """
        last = max((i for i, m in enumerate(frames) if _is_sync(m)), default=-1)
        for i, msg in enumerate(frames):
            if i < last and _is_sync(msg):
                if self._lifecycle in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
                    self._tracker.note_sync(self.clock.monotonic())
                    self.syncs_skipped += 1
            else:
                self.on_message(msg)

    def on_message(self, msg: can.Message) -> None:
        """Handle one received frame; never raises (errors are counted in ``DriveStatus``)."""
        try:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                return
            now = self.clock.monotonic()
            cob_id = msg.arbitration_id
            data = bytes(msg.data)
            if cob_id == cia402.SYNC_COB_ID:
                if self._sync_source.kernel_timed and self._lifecycle in (
                    Lifecycle.INACTIVE,
                    Lifecycle.ACTIVE,
                ):
                    self._cycle(send_sync=False)
                return
            kind, _ = cia402.classify_cob_id(cob_id)
            if kind is FrameKind.SDO_TX:
                self._network.notify(cob_id, bytearray(data), now)
                return
            self._tracker.on_frame(cob_id, data, now)
        except Exception as exc:
            self._tracker.record_rx_error(exc)

    # -- shutdown -------------------------------------------------------------------------------

    def _shutdown(self, *, hold: bool = False) -> None:
        try:
            if not hold and self._lifecycle in (Lifecycle.INACTIVE, Lifecycle.ACTIVE):
                result = self._disable(timeout_s=0.25)
                if not result.ok:
                    LOG.warning("shutdown: %s", result.reason)
                self._sync_source.stop()
                for n in self.config.node_ids:  # PDOs stop; SDO stays available
                    self._send(
                        cia402.NMT_COB_ID,
                        cia402.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, n),
                    )
        except Exception:
            LOG.exception("error while stopping cyclic traffic")
        finally:
            self._sync_source.stop()
            self._rx_stop.set()
            if self._rx_thread is not threading.current_thread():
                self._rx_thread.join(timeout=1.0)
            self._lifecycle = Lifecycle.FINALIZED
            if self._owns_bus:
                self._bus.shutdown()
