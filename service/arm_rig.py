"""Assemble the arm side: a bus, the CANopen driver, optionally the simulated arm and a sniffer.

The embedded default is python-can's in-process ``virtual`` bus with the simulated Saroa arm
on it. With ``interface="socketcan"`` the driver opens a real channel (``vcan0`` in the HIL
tests) and the simulated arm, if any, runs as its own process (``saroa sim-arm``).
"""

from __future__ import annotations

import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from drivers import cia402
from drivers.base import ArmDriver, open_bus
from drivers.canopen_driver import CanopenArmDriver, CanopenConfig
from drivers.sim_arm import SimArm
from planning.robot import RobotDescription
from safety.config import following_error_timeout_ms

FloatArray = NDArray[np.float64]


@dataclass
class BusSniffer:
    """A second handle on the bus recording every frame (time, COB-ID, data).

    It is how tests and ``saroa run`` count what really went over the wire, independently of
    the streamer's own bookkeeping.
    """

    bus: can.BusABC
    frames: list[tuple[float, int, bytes]] = field(default_factory=list)
    _stop: threading.Event = field(default_factory=threading.Event)
    _thread: threading.Thread | None = None

    def start(self) -> None:
        """Start recording in a thread."""
        self._thread = threading.Thread(target=self._run, name="saroa-sniffer", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=0.05)
            except Exception:  # the sniffer is diagnostics; never let it take anything down
                continue
            if msg is not None and not msg.is_error_frame:
                self.frames.append((time.monotonic(), msg.arbitration_id, bytes(msg.data)))

    def stop(self) -> None:
        """Stop and release the bus handle; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
            self._thread = None
        self.bus.shutdown()

    def rpdo_targets_counts(
        self, node_id: int, since_s: float = -np.inf
    ) -> list[tuple[float, int]]:
        """(time, target counts) of every RPDO1 to ``node_id`` after ``since_s``."""
        cob = cia402.rpdo1_cob_id(node_id)
        out = []
        for t, c, d in list(self.frames):
            if c == cob and t >= since_s and len(d) >= 4:
                out.append((t, int.from_bytes(d[:4], "little", signed=True)))
        return out

    def counts(self) -> dict[str, int]:
        """Frames seen by kind: sync, rpdo, tpdo, heartbeat, emcy, other."""
        return count_frames(list(self.frames))


def count_frames(frames: list[tuple[float, int, bytes]]) -> dict[str, int]:
    """Frames (time, COB-ID, data) by kind: sync, rpdo, tpdo, heartbeat, emcy, other."""
    out = {"sync": 0, "rpdo": 0, "tpdo": 0, "heartbeat": 0, "emcy": 0, "other": 0}
    for _, cob, _ in frames:
        if cob == cia402.SYNC_COB_ID:
            out["sync"] += 1
        elif 0x201 <= cob <= 0x27F:
            out["rpdo"] += 1
        elif 0x181 <= cob <= 0x1FF:
            out["tpdo"] += 1
        elif 0x701 <= cob <= 0x77F:
            out["heartbeat"] += 1
        elif 0x081 <= cob <= 0x0FF:
            out["emcy"] += 1
        else:
            out["other"] += 1
    return out


@dataclass
class ArmRig:
    """The driver and, on the embedded default, the simulated arm and a sniffer."""

    driver: ArmDriver
    config: CanopenConfig
    interface: str
    channel: str
    sim: SimArm | None = None
    sniffer: BusSniffer | None = None
    _buses: list[can.BusABC] = field(default_factory=list)

    def close(self) -> None:
        """Shut everything down; idempotent."""
        self.driver.shutdown()
        if self.sim is not None:
            self.sim.shutdown()
            self.sim = None
        if self.sniffer is not None:
            self.sniffer.stop()
            self.sniffer = None
        for b in self._buses:
            b.shutdown()
        self._buses.clear()


def open_rig(
    robot: RobotDescription,
    *,
    rate_hz: float = 250.0,
    interface: str = "virtual",
    channel: str | None = None,
    simulated_arm: bool = True,
    q0_rad: FloatArray | None = None,
    node_ids: tuple[int, int, int, int, int] = (1, 2, 3, 4, 5),
    bitrate_bps: int = 1_000_000,
    max_bus_load: float = 0.7,
    sniff: bool = True,
    **config: Any,
) -> ArmRig:
    """Open the bus and the driver (and the in-process simulated arm on a virtual bus).

    The bus-load check and every other configuration check happen in ``CanopenConfig``
    before any frame is sent. ``q0_rad`` (5,) is where the simulated arm starts.
    """
    # CPython hands the GIL over every 5 ms by default; the SYNC cycle, the receive thread and
    # the simulated drives share one interpreter, so ask for 0.5 ms hand-overs.
    sys.setswitchinterval(min(sys.getswitchinterval(), 0.0005))
    # 0x6066 in whole SYNC periods (the host's mirror: safety.config.production_limits)
    config.setdefault("following_error_timeout_ms", following_error_timeout_ms(1.0 / rate_hz))
    cfg = CanopenConfig(
        node_ids=node_ids,
        sync_period_s=1.0 / rate_hz,
        bitrate_bps=bitrate_bps,
        max_bus_load=max_bus_load,
        **config,
    )
    ch = channel or f"saroa-{uuid.uuid4().hex[:12]}"
    buses: list[can.BusABC] = []
    sim: SimArm | None = None
    if simulated_arm and interface == "virtual":
        sim_bus = can.Bus(interface="virtual", channel=ch)
        buses.append(sim_bus)
        sim = SimArm(
            sim_bus,
            node_ids=node_ids,
            q0_rad=np.zeros(5) if q0_rad is None else np.asarray(q0_rad, dtype=np.float64),
            qd_max_rad_s=robot.qd_max_rad_s,
            qdd_max_rad_s2=robot.qdd_max_rad_s2,
        )
        sim.start()
    sniffer: BusSniffer | None = None
    if sniff:
        sniffer = BusSniffer(open_bus(interface, ch))
        sniffer.start()
    try:
        driver = CanopenArmDriver.open(interface=interface, channel=ch, config=cfg)
    except Exception:
        if sniffer is not None:
            sniffer.stop()
        if sim is not None:
            sim.shutdown()
        for b in buses:
            b.shutdown()
        raise
    return ArmRig(driver, cfg, interface, ch, sim, sniffer, buses)
