"""The control core in the caller's own process: :class:`InProcessArmControl`.

The same :class:`~service.control.core.ControlCore` as the control process, with the
simulated arm on python-can's in-process ``virtual`` bus, in threads of the caller's
interpreter. It is **not** the product's loop: it shares the caller's GIL (a plan, a
collection or a flood in the caller stalls its cycles), and it has no link, so nothing
survives the caller. It exists for fast tests of a service against the interface and as a
diagnostic fallback; ``realtime`` is never applied (the caller's process is not ours to
re-prioritise), and the status says so.
"""

from __future__ import annotations

import contextlib
import tempfile
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import can
import numpy as np
from numpy.typing import NDArray

from drivers.canopen_driver import CanopenArmDriver, CanopenConfig
from drivers.sim_arm import SimArm
from planning.robot import load_robot
from safety.config import following_error_timeout_ms
from service.control import protocol
from service.control.core import ControlCore
from service.control.interface import (
    ArmControl,
    ControlConfig,
    ControlEvent,
    ControlResult,
    ControlStatus,
    MonitorSpec,
    RealtimeStatus,
    ResultCode,
    SegmentSpec,
    ServoSpec,
    SimArmHandle,
    TelemetryBatch,
)
from service.control.ring import TelemetryRing, empty_batch

FloatArray = NDArray[np.float64]


class LocalSimHandle(SimArmHandle):
    """:class:`SimArmHandle` on a :class:`SimArm` in this process."""

    def __init__(self, arm: SimArm) -> None:
        self.arm = arm
        self._t = float("nan")

    def _done(self) -> None:
        self._t = self.arm.clock.monotonic()

    def inject_emcy(self, node_id: int, error_code: int, error_register: int = 0x01) -> None:
        self.arm.inject_emcy(node_id, error_code, error_register=error_register)
        self._done()

    def stick_joint(self, node_id: int, stuck: bool = True) -> None:
        self.arm.stick_joint(node_id, stuck)
        self._done()

    def silence(self, node_id: int, silent: bool = True) -> None:
        self.arm.silence(node_id, silent)
        self._done()

    def drop_feedback(self, node_id: int, count: int = 1, probability: float = 0.0) -> None:
        self.arm.drop_feedback(node_id, count=count, probability=probability)
        self._done()

    def delay_feedback(self, node_id: int, delay_s: float) -> None:
        self.arm.delay_feedback(node_id, delay_s)
        self._done()

    def silence_heartbeat(self, node_id: int, silent: bool = True) -> None:
        self.arm.silence_heartbeat(node_id, silent)
        self._done()

    def drift_joint(self, node_id: int, rate_rad_s: float) -> None:
        self.arm.drift_joint(node_id, rate_rad_s)
        self._done()

    def encoder_jump(self, node_id: int, delta_rad: float) -> None:
        self.arm.encoder_jump(node_id, delta_rad)
        self._done()

    def safe_torque_off(self, node_id: int, active: bool = True) -> None:
        self.arm.safe_torque_off(node_id, active)
        self._done()

    def true_q_rad(self) -> FloatArray:
        return np.asarray(self.arm.true_q_rad, dtype=np.float64)

    def states(self) -> tuple[str, ...]:
        return tuple(s.value for s in self.arm.states)

    def report(self) -> dict[str, Any]:
        return self.arm.report()

    def frames(self) -> list[tuple[float, int, bytes]]:
        with self.arm._lock:
            return list(self.arm.frames)

    def clear_frames(self) -> None:
        with self.arm._lock:
            self.arm.frames.clear()

    @property
    def last_applied_t_s(self) -> float:
        return self._t


class InProcessArmControl(ArmControl):
    """See the module docstring. ``config.interface`` must be ``"virtual"`` (the simulated
    arm in this process) or a python-can interface with an arm on ``config.channel``."""

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        self._period_s = 1.0 / config.rate_hz
        self._core: ControlCore | None = None
        self._sim: SimArm | None = None
        self._handle: LocalSimHandle | None = None
        self._ring: TelemetryRing | None = None
        self._reader: TelemetryRing | None = None
        self._ring_lock = threading.Lock()
        self._ack = 0
        self._events_lock = threading.Lock()
        self._closed = False
        self._tmp = tempfile.TemporaryDirectory(prefix="saroa-local-")

    def start(self) -> ControlResult:
        if self._closed:
            return ControlResult.refused(ResultCode.CLOSED, "closed", "make a new one")
        if self._core is not None:
            return ControlResult.success("already started")
        c = self.config
        try:
            robot = load_robot(c.robot_file)
            opts = dict(c.driver_options)
            opts.setdefault(
                "following_error_timeout_ms", following_error_timeout_ms(self._period_s)
            )
            cfg = CanopenConfig(
                node_ids=c.node_ids,
                sync_period_s=self._period_s,
                bitrate_bps=c.bitrate_bps,
                max_bus_load=c.max_bus_load,
                **opts,
            )
        except (OSError, ValueError, TypeError) as exc:
            return ControlResult.refused(ResultCode.BAD_INPUT, f"configuration: {exc}")
        channel = c.channel or f"saroa-local-{uuid.uuid4().hex[:12]}"
        if c.interface == "virtual" and c.simulated_arm:
            q0 = np.zeros(5) if c.q0_rad is None else np.asarray(c.q0_rad, dtype=np.float64)
            self._sim = SimArm(
                can.Bus(interface="virtual", channel=channel),
                node_ids=c.node_ids,
                q0_rad=q0,
                qd_max_rad_s=robot.qd_max_rad_s,
                qdd_max_rad_s2=robot.qdd_max_rad_s2,
                sync_loss_timeout_s=c.sim_sync_loss_timeout_s,
                owns_bus=True,
                record_frames=2_000_000,
            )
            self._sim.start()
            self._handle = LocalSimHandle(self._sim)
        try:
            driver = CanopenArmDriver.open(interface=c.interface, channel=channel, config=cfg)
        except Exception as exc:
            self._stop_sim()
            return ControlResult.refused(ResultCode.DRIVE_ERROR, f"cannot open the bus: {exc}")
        self._ring = TelemetryRing.create(directory=Path(self._tmp.name))
        self._reader = TelemetryRing.attach(self._ring.path)
        rt = RealtimeStatus(
            "SCHED_OTHER", 0, False, "the caller's", "none (in-process)",
            "in-process control: the caller's interpreter, no real-time policy", 0.0,
        )  # fmt: skip
        self._core = ControlCore(
            driver,
            robot,
            c.monitor,
            period_s=self._period_s,
            ring=self._ring,
            realtime=rt,
            driver_feedback_timeout_s=cfg.feedback_timeout_s,
        )
        res = self._core.start()
        if not res.ok:
            self.close()
        return res

    def _stop_sim(self) -> None:
        if self._sim is not None:
            self._sim.shutdown()
            self._sim = None

    def _need(self) -> ControlCore | ControlResult:
        if self._core is None or self._closed:
            return ControlResult.refused(ResultCode.CLOSED, "not started", "start it")
        return self._core

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._core is not None:
            self._core.close("in-process control closing")
        self._stop_sim()
        with self._ring_lock:
            for r in (self._reader, self._ring):
                if r is not None:
                    r.close()
            self._reader = self._ring = None
        with contextlib.suppress(OSError):
            self._tmp.cleanup()

    # ------------------------------------------------------------------ commands
    def enable(self, timeout_s: float = 2.0) -> ControlResult:
        core = self._need()
        return core if isinstance(core, ControlResult) else core.enable(timeout_s)

    def disable(self) -> ControlResult:
        core = self._need()
        return core if isinstance(core, ControlResult) else core.disable()

    def reset(self) -> ControlResult:
        core = self._need()
        return core if isinstance(core, ControlResult) else core.reset()

    def configure_monitor(self, spec: MonitorSpec) -> ControlResult:
        if not isinstance(spec, MonitorSpec):
            raise TypeError(f"configure_monitor takes a MonitorSpec, not {type(spec).__name__}")
        core = self._need()
        return core if isinstance(core, ControlResult) else core.configure_monitor(spec)

    def start_segment(self, spec: SegmentSpec) -> ControlResult:
        if not isinstance(spec, SegmentSpec):
            raise TypeError(f"start_segment takes a SegmentSpec, not {type(spec).__name__}")
        core = self._need()
        return core if isinstance(core, ControlResult) else core.start_segment(spec)

    def start_servo(self, spec: ServoSpec) -> ControlResult:
        if not isinstance(spec, ServoSpec):
            raise TypeError(f"start_servo takes a ServoSpec, not {type(spec).__name__}")
        core = self._need()
        return core if isinstance(core, ControlResult) else core.start_servo(spec)

    def servo_target(self, segment_id: str, q_target_rad: FloatArray) -> ControlResult:
        core = self._need()
        if isinstance(core, ControlResult):
            return core
        q = np.asarray(q_target_rad, dtype=np.float64)
        if q.shape != (5,) or not np.all(np.isfinite(q)):
            return ControlResult.refused(
                ResultCode.BAD_INPUT, f"servo target must be 5 finite values (rad), got {q!r}"
            )
        return core.servo_target(str(segment_id), q)

    def pause(self, segment_id: str) -> ControlResult:
        core = self._need()
        return core if isinstance(core, ControlResult) else core.pause(str(segment_id))

    def cancel(self, segment_id: str) -> ControlResult:
        core = self._need()
        return core if isinstance(core, ControlResult) else core.cancel(str(segment_id))

    def quick_stop(self, reason: str) -> ControlResult:
        core = self._core
        if core is None:
            return ControlResult.success("not started: nothing to stop", "start it")
        return core.quick_stop(str(reason))

    # ------------------------------------------------------------------ observation
    def status(self) -> ControlStatus:
        core = self._core
        if core is None:
            from service.control.client import _unknown_status

            return _unknown_status("not started", self._period_s)
        d = protocol.clean_json(core.status_json())
        return protocol.status_from_json(d, alive=True, reason="", pid=0, orphaned_s=0.0)

    def events(self) -> list[ControlEvent]:
        core = self._core
        if core is None:
            return []
        with self._events_lock:
            evs = core.events_after(self._ack)
            if evs:
                self._ack = evs[-1].seq
        return evs

    def telemetry(self) -> TelemetryBatch:
        with self._ring_lock:
            return self._reader.drain() if self._reader is not None else empty_batch()

    @property
    def sim(self) -> SimArmHandle | None:
        return self._handle

    @property
    def control_period_s(self) -> float:
        return self._period_s

    def wait_event(
        self, kind: Any, timeout_s: float, *, segment_id: str | None = None
    ) -> ControlEvent | None:
        """As :meth:`ProcessArmControl.wait_event` (events drained on the way are lost to
        :meth:`events`: call one or the other)."""
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            for e in self.events():
                if e.kind is kind and (segment_id is None or e.segment_id == segment_id):
                    return e
            time.sleep(0.005)
        return None
