"""The service's end of the control process: :class:`ProcessArmControl` implements
:class:`service.control.interface.ArmControl` over the link (:mod:`service.control.server`).

``start()`` looks for a control process in ``run_dir/control`` (its socket answers
``hello``) and takes the arm over as it is; otherwise it starts one (``python -m
service.control``, in a session of its own so that a signal to the service's process group
does not reach it) and, on the embedded default, the simulated arm before it (``python -m
drivers.sim_arm --interface unixcan``, also in its own session, at a FIFO priority above the
control process's: it stands for hardware). Both outlive the service if it dies; ``close()``
stops them.

Four paths to the control process: a command connection (one request at a time, under a
lock), a link connection (a poll thread: status, events, the keepalive), and two datagram
sockets, for quick stops and for servo targets (no lock, no wait).
"""

from __future__ import annotations

import atexit
import contextlib
import json
import logging
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import Lifecycle
from service.control import protocol
from service.control.interface import (
    COMMAND_TIMEOUT_S,
    LINK_POLL_PERIOD_S,
    SIM_ORPHAN_EXIT_S,
    SIM_ORPHAN_HOLD_S,
    ArmControl,
    ControlConfig,
    ControlEvent,
    ControlResult,
    ControlStatus,
    EventKind,
    MonitorSpec,
    RealtimeStatus,
    ResultCode,
    SegmentSpec,
    SegmentStatus,
    ServoSpec,
    SimArmHandle,
    TelemetryBatch,
)
from service.control.ring import TelemetryRing, empty_batch
from service.control.server import (
    BUS_DIR,
    CMD_SOCKET,
    INFO_FILE,
    QS_SOCKET,
    SERVO_SOCKET,
    SIM_SOCKET,
    control_dir,
    make_private_dir,
)

FloatArray = NDArray[np.float64]
LOG = logging.getLogger(__name__)

START_TIMEOUT_S = 120.0
"""How long ``start`` waits for a new control process (and the simulated arm) to be ready:
imports and the drives' configuration take 1-5 s here, but a user-mode Linux guest on a
loaded machine was seen to need more than 30 s (every syscall of an import is slow there)."""
SIM_RT_PRIORITY_OFFSET = 10
"""The simulated arm runs this many FIFO levels above the control process (it is the
hardware: its timing must not be what the loop's figures measure)."""


_SPAWNED: set[subprocess.Popen[bytes]] = set()
_SPAWNED_LOCK = threading.Lock()


def _reap_at_exit() -> None:
    """At a normal interpreter exit, stop the processes this one started and did not stop
    (a test that failed before ``close()``). Not after kill -9: then they must live on."""
    with _SPAWNED_LOCK:
        procs = list(_SPAWNED)
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(OSError):
                p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10.0)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(OSError):
                p.kill()


atexit.register(_reap_at_exit)


def stop_spawned() -> int:
    """Stop every process started by this interpreter's controls (SIGTERM: controlled stop);
    the number that were still running. For test teardown."""
    with _SPAWNED_LOCK:
        procs = [p for p in _SPAWNED if p.poll() is None]
    _reap_at_exit()
    return len(procs)


class SimHandleClient(SimArmHandle):
    """:class:`SimArmHandle` over the simulated arm's handle socket (``drivers.sim_handle``)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._lock = threading.Lock()
        self._sock: socket.socket | None = None
        self._file: Any = None
        self._last_t_s = float("nan")

    def _call(self, op: str, **args: Any) -> Any:
        with self._lock:
            for attempt in range(2):
                try:
                    if self._sock is None:
                        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
                        s.settimeout(COMMAND_TIMEOUT_S + 8.0)
                        s.connect(str(self.path))
                        self._sock, self._file = s, s.makefile("rwb")
                    self._file.write(json.dumps({"op": op, "args": args}).encode() + b"\n")
                    self._file.flush()
                    line = self._file.readline()
                    if not line:
                        raise ConnectionError("simulated arm closed the handle")
                    reply = json.loads(line)
                    break
                except (OSError, ValueError) as exc:
                    self._close_locked()
                    if attempt:
                        raise ConnectionError(f"simulated arm handle {self.path}: {exc}") from exc
        if not reply.get("ok"):
            raise ValueError(str(reply.get("error")))
        t = reply.get("t_s")
        if isinstance(t, int | float):
            self._last_t_s = float(t)
        return reply.get("value")

    @property
    def last_applied_t_s(self) -> float:
        return self._last_t_s

    def _close_locked(self) -> None:
        with contextlib.suppress(OSError):
            if self._file is not None:
                self._file.close()
            if self._sock is not None:
                self._sock.close()
        self._sock, self._file = None, None

    def close(self) -> None:
        with self._lock:
            self._close_locked()

    def inject_emcy(self, node_id: int, error_code: int, error_register: int = 0x01) -> None:
        self._call(
            "inject_emcy", node_id=node_id, error_code=error_code, error_register=error_register
        )

    def stick_joint(self, node_id: int, stuck: bool = True) -> None:
        self._call("stick_joint", node_id=node_id, stuck=stuck)

    def silence(self, node_id: int, silent: bool = True) -> None:
        self._call("silence", node_id=node_id, silent=silent)

    def drop_feedback(self, node_id: int, count: int = 1, probability: float = 0.0) -> None:
        self._call("drop_feedback", node_id=node_id, count=count, probability=probability)

    def delay_feedback(self, node_id: int, delay_s: float) -> None:
        self._call("delay_feedback", node_id=node_id, value=delay_s)

    def silence_heartbeat(self, node_id: int, silent: bool = True) -> None:
        self._call("silence_heartbeat", node_id=node_id, silent=silent)

    def drift_joint(self, node_id: int, rate_rad_s: float) -> None:
        self._call("drift_joint", node_id=node_id, value=rate_rad_s)

    def encoder_jump(self, node_id: int, delta_rad: float) -> None:
        self._call("encoder_jump", node_id=node_id, value=delta_rad)

    def safe_torque_off(self, node_id: int, active: bool = True) -> None:
        self._call("safe_torque_off", node_id=node_id, active=active)

    def true_q_rad(self) -> FloatArray:
        return np.asarray(self._call("true_q_rad"), dtype=np.float64)

    def states(self) -> tuple[str, ...]:
        return tuple(self._call("states"))

    def report(self) -> dict[str, Any]:
        return dict(self._call("report"))

    def frames(self) -> list[tuple[float, int, bytes]]:
        return [(float(t), int(c), bytes.fromhex(d)) for t, c, d in self._call("frames")]

    def clear_frames(self) -> None:
        self._call("clear_frames")

    def shutdown(self) -> None:
        """Stop the simulated arm's process (its ``shutdown`` request)."""
        self._call("shutdown")


def _unknown_status(reason: str, period_s: float) -> ControlStatus:
    nan5 = np.full(5, np.nan)
    return ControlStatus(
        t_s=time.monotonic(),
        alive=False,
        reason=reason,
        lifecycle=Lifecycle.UNCONFIGURED,
        measured_t_s=float("nan"),
        measured_q_rad=nan5,
        measured_qd_rad_s=nan5.copy(),
        qd_known=False,
        feedback_ok=False,
        feedback_reason=reason,
        at_rest=False,
        pivot_error_mm=float("nan"),
        drive_fault=True,
        drive_reason=reason,
        drive_states=(),
        monitor_latched=True,
        monitor_cause=None,
        monitor_state="unknown",
        monitor_scene="",
        monitor_realignment=False,
        segment_id=None,
        segment_phase=SegmentStatus.IDLE,
        segment_progress=0.0,
        last_setpoint_rad=None,
        realtime=RealtimeStatus("unknown", 0, False, "", "", reason, 0.0),
        telemetry_dropped=0,
        control_period_s=period_s,
        pid=0,
    )


class ProcessArmControl(ArmControl):
    """See the module docstring. ``config`` says how to start the control process (and is
    ignored, but for ``takeover``, when one is already running for ``run_dir``)."""

    def __init__(self, config: ControlConfig) -> None:
        self.config = config
        self.cdir = control_dir(config.run_dir)
        self._session = secrets.token_hex(16)
        self._cmd: socket.socket | None = None
        self._link: socket.socket | None = None
        self._qs: socket.socket | None = None
        self._servo_id: str | None = None
        """The servo this object started, until its SEGMENT_ENDED arrives."""
        self._cmd_lock = threading.Lock()
        self._ring: TelemetryRing | None = None
        self._ring_lock = threading.Lock()
        self._events: list[ControlEvent] = []
        self._events_lock = threading.Lock()
        self._ack = 0
        self._period_s = 1.0 / config.rate_hz
        self._status = _unknown_status("not started", self._period_s)
        self._poller: threading.Thread | None = None
        self._stop = threading.Event()
        self._started = False
        self._closed = False
        self._lost_reported = False
        self._procs: list[subprocess.Popen[bytes]] = []
        self._control_proc: subprocess.Popen[bytes] | None = None
        self._sim_proc: subprocess.Popen[bytes] | None = None
        self._sim: SimHandleClient | None = None
        self._pid = 0
        self._orphaned_s = 0.0
        self.took_over = False
        """True when start() found a control process already running and took it over."""

    # ------------------------------------------------------------------ start
    def start(self) -> ControlResult:
        if self._closed:
            return ControlResult.refused(ResultCode.CLOSED, "closed", "make a new one")
        if self._started:
            return ControlResult.success("already started")
        try:
            make_private_dir(self.cdir)
        except OSError as exc:
            return ControlResult.refused(ResultCode.LINK, str(exc), "check the control directory")
        attached = self._attach()
        if attached is not None and not attached.ok and attached.code is not ResultCode.LINK:
            return attached
        if attached is None or not attached.ok:
            res = self._spawn()
            if not res.ok:
                self._kill_spawned()
                return res
            attached = self._attach()
            if attached is None or not attached.ok:
                self._kill_spawned()
                why = attached.reason if attached is not None else "its socket did not answer"
                return ControlResult.refused(ResultCode.LINK, f"control process started, but {why}")
        else:
            self.took_over = True
        sim_path = self.cdir / SIM_SOCKET
        if self.config.simulated_arm and self.config.interface == "unixcan" and sim_path.exists():
            self._sim = SimHandleClient(sim_path)
        self._started = True
        self._poll_once()
        self._poller = threading.Thread(target=self._poll_loop, name="saroa-ctl-poll", daemon=True)
        self._poller.start()
        how = (
            "took over the running control process" if self.took_over else "control process started"
        )
        return ControlResult.success(f"{how} (pid {self._pid})", "send enable, then reset")

    def _connect(self, role: str) -> tuple[socket.socket | None, dict[str, Any]]:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(COMMAND_TIMEOUT_S)
        try:
            s.connect(str(self.cdir / CMD_SOCKET))
            protocol.send_msg(
                s,
                {
                    "op": "hello",
                    "session": self._session,
                    "role": role,
                    "takeover": self.config.takeover,
                },
            )
            reply, _ = protocol.recv_msg(s)
        except (OSError, protocol.ProtocolError) as exc:
            s.close()
            return None, {"ok": False, "code": "link", "reason": f"no control process: {exc}"}
        if not reply.get("ok"):
            s.close()
            return None, reply
        return s, reply

    def _attach(self) -> ControlResult | None:
        """Connect both streams and map the ring; None if nothing listens there."""
        if not (self.cdir / CMD_SOCKET).exists():
            return None
        link, reply = self._connect("link")
        if link is None:
            code = (
                ResultCode(reply.get("code", "link"))
                if reply.get("code") in {c.value for c in ResultCode}
                else ResultCode.LINK
            )
            return ControlResult.refused(
                code, str(reply.get("reason")), str(reply.get("next_step", ""))
            )
        cmd, reply2 = self._connect("command")
        if cmd is None:
            link.close()
            return ControlResult.refused(ResultCode.LINK, str(reply2.get("reason")))
        try:
            ring = TelemetryRing.attach(reply["ring"])
        except (OSError, ValueError, KeyError) as exc:
            link.close()
            cmd.close()
            return ControlResult.refused(ResultCode.LINK, f"telemetry ring: {exc}")
        if reply.get("protocol") != protocol.PROTOCOL_VERSION:
            link.close()
            cmd.close()
            ring.close()
            return ControlResult.refused(
                ResultCode.LINK,
                f"the control process speaks link protocol {reply.get('protocol')!r}, this "
                f"service {protocol.PROTOCOL_VERSION}: a takeover across versions is refused",
                "stop that control process (SIGTERM), then start again",
            )
        self._link, self._cmd, self._ring = link, cmd, ring
        self._pid = int(reply.get("pid", 0))
        self._orphaned_s = float(reply.get("orphaned_s", 0.0))
        self._period_s = float(reply.get("control_period_s", self._period_s))
        self._qs = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._qs.setblocking(False)
        return ControlResult.success("attached")

    def _spawn(self) -> ControlResult:
        c = self.config
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        log = open(self.cdir / "control.log", "ab")  # noqa: SIM115 - the children keep it
        try:
            channel = c.channel
            if c.interface == "unixcan":
                channel = channel or str(self.cdir / BUS_DIR)
                if c.simulated_arm:
                    res = self._spawn_sim(channel, env, log)
                    if not res.ok:
                        return res
            q0 = ",".join(repr(float(v)) for v in c.q0_rad) if c.q0_rad is not None else None
            cmd = [
                *_rt_prefix(c.realtime, c.rt_priority),
                sys.executable,
                "-m",
                "service.control",
                "--run-dir",
                str(c.run_dir),
                "--rate-hz",
                repr(c.rate_hz),
                "--interface",
                c.interface,
                "--nodes",
                ",".join(str(n) for n in c.node_ids),
                "--bitrate",
                str(c.bitrate_bps),
                "--max-bus-load",
                repr(c.max_bus_load),
                "--realtime",
                "1" if c.realtime else "0",
                "--rt-priority",
                str(c.rt_priority),
                "--scene",
                c.monitor.scene,
                "--tip-speed",
                repr(c.monitor.tip_speed_max_mm_s),
                "--driver-options",
                json.dumps(c.driver_options),
            ]
            if channel is not None:
                cmd += ["--channel", channel]
            if c.robot_file is not None:
                cmd += ["--robot", c.robot_file]
            if c.simulated_arm and c.interface == "virtual":
                cmd += ["--simulated-arm"]
                if q0 is not None:
                    cmd += ["--q0", q0]
            hold, leave = c.orphan_hold_s, c.orphan_exit_s
            if c.simulated_arm:
                hold = SIM_ORPHAN_HOLD_S if hold is None else hold
                leave = max(SIM_ORPHAN_EXIT_S, hold) if leave is None else leave
            for flag, value in (
                ("--orphan-hold-s", hold),
                ("--orphan-exit-s", leave),
                ("--link-timeout-s", c.link_timeout_s),
            ):
                if value is not None:
                    cmd += [flag, repr(value)]
            p = subprocess.Popen(
                cmd,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=log,
                env=env,
                start_new_session=True,
            )
            self._procs.append(p)
            with _SPAWNED_LOCK:
                _SPAWNED.add(p)
            self._control_proc = p
            ready = _read_ready(p, START_TIMEOUT_S)
            if not ready.get("ready"):
                return ControlResult.refused(
                    ResultCode.DRIVE_ERROR,
                    f"control process did not start: {ready.get('reason', 'no answer')}",
                    "check the bus and the drives",
                )
            return ControlResult.success("started")
        finally:
            log.close()

    def _spawn_sim(self, channel: str, env: dict[str, str], log: Any) -> ControlResult:
        c = self.config
        q0 = c.q0_rad if c.q0_rad is not None else (0.0,) * 5
        sim_prio = min(c.rt_priority + SIM_RT_PRIORITY_OFFSET, 98)
        cmd = [
            *_rt_prefix(c.realtime, sim_prio),
            sys.executable,
            "-m",
            "drivers.sim_arm",
            "--interface",
            "unixcan",
            "--channel",
            channel,
            "--nodes",
            ",".join(str(n) for n in c.node_ids),
            "--initial-rad",
            ",".join(repr(float(v)) for v in q0),
            "--handle",
            str(self.cdir / SIM_SOCKET),
            "--record-frames",
            "2000000",
            "--exit-when-orphaned-s",
            "5",
            "--sync-loss-timeout-s",
            repr(c.sim_sync_loss_timeout_s),
            "--heartbeat-ms",
            "50",
            "--log-level",
            "WARNING",
        ]
        if c.robot_file is not None:
            cmd += ["--robot", c.robot_file]
        if c.realtime:
            cmd += ["--rt-priority", str(sim_prio)]
        p = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=log,
            env=env,
            start_new_session=True,
        )
        self._procs.append(p)
        with _SPAWNED_LOCK:
            _SPAWNED.add(p)
        self._sim_proc = p
        ready = _read_ready(p, START_TIMEOUT_S)
        if not ready.get("ready"):
            return ControlResult.refused(
                ResultCode.DRIVE_ERROR,
                f"simulated arm did not start: {ready.get('reason', 'no answer')}",
            )
        return ControlResult.success("simulated arm started")

    def _kill_spawned(self) -> None:
        with _SPAWNED_LOCK:
            _SPAWNED.difference_update(self._procs)
        for p in self._procs:
            if p.poll() is None:
                with contextlib.suppress(OSError):
                    p.send_signal(signal.SIGTERM)
        for p in self._procs:
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5.0)
        self._procs.clear()

    # ------------------------------------------------------------------ the link
    def _poll_once(self) -> bool:
        link = self._link
        if link is None:
            return False
        try:
            protocol.send_msg(link, {"op": "poll", "ack": self._ack})
            reply, _ = protocol.recv_msg(link)
        except (OSError, protocol.ProtocolError) as exc:
            self._mark_lost(f"control process link failed: {exc}")
            return False
        if not reply.get("ok"):
            self._mark_lost(f"control process refused the poll: {reply.get('reason')}")
            return False
        try:
            st = protocol.status_from_json(
                reply["status"], alive=True, reason="", pid=self._pid, orphaned_s=self._orphaned_s
            )
            evs = [protocol.event_from_json(e) for e in reply.get("events", [])]
        except (KeyError, TypeError, ValueError) as exc:
            self._mark_lost(f"control process sent a malformed status: {exc!r}")
            return False
        self._status = st
        with self._events_lock:
            for e in evs:
                if e.seq > self._ack:
                    self._events.append(e)
                    self._ack = e.seq
                    if e.kind is EventKind.SEGMENT_ENDED and e.segment_id == self._servo_id:
                        self._servo_id = None
        return True

    def _mark_lost(self, reason: str) -> None:
        old = self._status
        self._status = _replace_status(old, alive=False, reason=reason)
        if not self._lost_reported and not self._closed:
            self._lost_reported = True
            with self._events_lock:
                self._events.append(
                    ControlEvent(0, EventKind.CONTROL_LOST, time.monotonic(), reason)
                )
        with contextlib.suppress(OSError):
            if self._link is not None:
                self._link.close()
        self._link = None

    def _poll_loop(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            if self._link is not None:
                self._poll_once()
            next_t += LINK_POLL_PERIOD_S
            delay = next_t - time.monotonic()
            if delay < -LINK_POLL_PERIOD_S:
                next_t = time.monotonic()
            self._stop.wait(max(delay, 0.0))

    def _request(
        self,
        header: dict[str, Any],
        arrays: dict[str, FloatArray] | None = None,
        *,
        bound_s: float = 0.0,
    ) -> ControlResult:
        if self._closed or not self._started:
            return ControlResult.refused(
                ResultCode.CLOSED, "the control link is not open", "start it"
            )
        with self._cmd_lock:
            cmd = self._cmd
            if cmd is None:
                return ControlResult.refused(
                    ResultCode.LINK, "no command connection to the control process"
                )
            try:
                cmd.settimeout(COMMAND_TIMEOUT_S + bound_s)
                protocol.send_msg(cmd, header, arrays)
                reply, _ = protocol.recv_msg(cmd)
            except (OSError, protocol.ProtocolError) as exc:
                with contextlib.suppress(OSError):
                    cmd.close()
                self._cmd = None
                return ControlResult.refused(
                    ResultCode.LINK,
                    f"control process did not answer {header.get('op')}: {exc!r}",
                    "check the control process (status)",
                )
        try:
            return ControlResult.from_json(reply)
        except (KeyError, ValueError, TypeError) as exc:
            return ControlResult.refused(
                ResultCode.LINK, f"malformed reply to {header.get('op')}: {exc!r}"
            )

    # ------------------------------------------------------------------ commands
    def enable(self, timeout_s: float = 2.0) -> ControlResult:
        return self._request({"op": "enable", "timeout_s": timeout_s}, bound_s=timeout_s + 1.0)

    def disable(self) -> ControlResult:
        return self._request({"op": "disable"}, bound_s=2.0)

    def reset(self) -> ControlResult:
        return self._request({"op": "reset"}, bound_s=8.0)

    def configure_monitor(self, spec: MonitorSpec) -> ControlResult:
        if not isinstance(spec, MonitorSpec):
            raise TypeError(f"configure_monitor takes a MonitorSpec, not {type(spec).__name__}")
        return self._request(
            {"op": "configure_monitor", "spec": protocol.monitor_to_json(spec)}, bound_s=6.0
        )

    def start_segment(self, spec: SegmentSpec) -> ControlResult:
        if not isinstance(spec, SegmentSpec):
            raise TypeError(f"start_segment takes a SegmentSpec, not {type(spec).__name__}")
        try:
            header, arrays = protocol.segment_to_msg(spec)
        except (TypeError, ValueError) as exc:
            return ControlResult.refused(ResultCode.BAD_INPUT, f"segment: {exc}")
        return self._request({"op": "start_segment", **header}, arrays, bound_s=2.0)

    def start_servo(self, spec: ServoSpec) -> ControlResult:
        if not isinstance(spec, ServoSpec):
            raise TypeError(f"start_servo takes a ServoSpec, not {type(spec).__name__}")
        try:
            header, arrays = protocol.servo_to_msg(spec)
        except (TypeError, ValueError) as exc:
            return ControlResult.refused(ResultCode.BAD_INPUT, f"servo: {exc}")
        res = self._request({"op": "start_servo", **header}, arrays)
        if res.ok:
            self._servo_id = spec.segment_id
        return res

    def servo_target(self, segment_id: str, q_target_rad: FloatArray) -> ControlResult:
        if self._closed or not self._started:
            return ControlResult.refused(ResultCode.CLOSED, "the control link is not open")
        sid = str(segment_id)
        if sid != self._servo_id:
            running = f"running: {self._servo_id}" if self._servo_id else "none running"
            return ControlResult.refused(
                ResultCode.NOT_FOUND, f"no running servo {sid!r} ({running})", "start a servo"
            )
        try:
            q = np.asarray(q_target_rad, dtype=np.float64)
            if q.shape != (5,) or not np.all(np.isfinite(q)):
                raise ValueError(f"shape {q.shape}, finite: {bool(np.all(np.isfinite(q)))}")
            body = protocol.encode_servo_target(sid, q)
        except (TypeError, ValueError) as exc:
            return ControlResult.refused(
                ResultCode.BAD_INPUT, f"servo target must be 5 finite values (rad): {exc}"
            )
        qs = self._qs
        if qs is None:
            return ControlResult.refused(ResultCode.LINK, "no control process attached")
        try:
            qs.sendto(body, socket.MSG_DONTWAIT, str(self.cdir / SERVO_SOCKET))
        except OSError as exc:
            return ControlResult.refused(
                ResultCode.LINK,
                f"servo target not delivered ({exc!r}): the control process is gone or "
                "behind; its deadman stops the servo",
                "check the control process",
            )
        return ControlResult.success(f"servo target sent to {sid}")

    def pause(self, segment_id: str) -> ControlResult:
        return self._request({"op": "pause", "segment_id": str(segment_id)})

    def cancel(self, segment_id: str) -> ControlResult:
        return self._request({"op": "cancel", "segment_id": str(segment_id)})

    def quick_stop(self, reason: str) -> ControlResult:
        body = protocol.QUICK_STOP_PREFIX + str(reason).encode("utf-8", "replace")[:200]
        qs = self._qs
        if qs is None:
            return ControlResult.success(
                "no control process attached: the drives' host-heartbeat consumers quick-stop "
                "on their own",
                "start the control process, then reset",
            )
        try:
            qs.sendto(body, socket.MSG_DONTWAIT, str(self.cdir / QS_SOCKET))
        except OSError as exc:
            return ControlResult.success(
                f"quick stop datagram not delivered ({exc!r}): the control process is gone; "
                "the drives' host-heartbeat consumers quick-stop on their own",
                "check the control process",
            )
        return ControlResult.success("quick stop sent to the control process", "send reset")

    # ------------------------------------------------------------------ observation
    def status(self) -> ControlStatus:
        return self._status

    def events(self) -> list[ControlEvent]:
        with self._events_lock:
            out, self._events = self._events, []
        return out

    def telemetry(self) -> TelemetryBatch:
        with self._ring_lock:
            if self._ring is None:
                return empty_batch()
            return self._ring.drain()

    @property
    def sim(self) -> SimArmHandle | None:
        return self._sim

    @property
    def control_period_s(self) -> float:
        return self._period_s

    @property
    def control_pid(self) -> int:
        return self._pid

    def wait_event(
        self, kind: EventKind, timeout_s: float, *, segment_id: str | None = None
    ) -> ControlEvent | None:
        """Block until an event of ``kind`` (for ``segment_id``) arrives; events drained on the
        way are kept for :meth:`events`. For tests and ``saroa run``; None on timeout."""
        t_end = time.monotonic() + timeout_s
        seen = 0
        while time.monotonic() < t_end:
            with self._events_lock:
                for e in self._events[seen:]:
                    if e.kind is kind and (segment_id is None or e.segment_id == segment_id):
                        return e
                seen = len(self._events)
            time.sleep(0.005)
        return None

    # ------------------------------------------------------------------ close
    def detach(self) -> None:
        """Drop the link without stopping anything (as a dying service would, but cleanly):
        the control process sees its link closed. For tests."""
        self._stop.set()
        for s in (self._link, self._cmd, self._qs):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._link = self._cmd = self._qs = None
        self._closed = True

    def close(self) -> None:
        if self._closed:
            return
        if self._started:
            self._request({"op": "shutdown"}, bound_s=20.0)
        self._closed = True
        self._stop.set()
        if self._poller is not None:
            self._poller.join(timeout=2.0)
        for s in (self._link, self._cmd, self._qs):
            if s is not None:
                with contextlib.suppress(OSError):
                    s.close()
        self._link = self._cmd = self._qs = None
        self._wait_control_exit(25.0)
        if self._sim is not None:
            with contextlib.suppress(ConnectionError, ValueError):
                self._sim.shutdown()
            self._sim.close()
        self._kill_spawned()
        with self._ring_lock:
            if self._ring is not None:
                self._ring.close()
                self._ring = None
        if not (self.cdir / INFO_FILE).exists():  # its control process is gone: tidy up
            shutil.rmtree(self.cdir, ignore_errors=True)

    def _wait_control_exit(self, timeout_s: float) -> None:
        p = self._control_proc
        if p is not None:
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                LOG.warning("control process %d did not exit: SIGTERM", p.pid)
                p.terminate()
            return
        # taken over: not our child; wait for its info file to go
        t_end = time.monotonic() + timeout_s
        while (self.cdir / INFO_FILE).exists() and time.monotonic() < t_end:
            time.sleep(0.05)


def _rt_prefix(realtime: bool, priority: int) -> list[str]:
    """``chrt -f PRIORITY`` when real time is asked for and allowed (root): the child runs at
    FIFO from its first instruction, imports included (on a loaded 2-core machine its start
    then takes its CPU time, not 5-10x that). Elsewhere the child applies, or reports the
    fallback of, the policy itself (:mod:`service.control.realtime`)."""
    chrt = shutil.which("chrt")
    if not realtime or chrt is None or not hasattr(os, "geteuid") or os.geteuid() != 0:
        return []
    return [chrt, "-f", str(priority)]


def _read_ready(p: subprocess.Popen[bytes], timeout_s: float) -> dict[str, Any]:
    """The child's one JSON ready line (``{"ready": ...}``), or why there is none."""
    assert p.stdout is not None
    box: list[bytes] = []
    t = threading.Thread(
        target=lambda: box.append(p.stdout.readline() if p.stdout else b""), daemon=True
    )
    t.start()
    t.join(timeout_s)
    if not box:
        return {"ready": False, "reason": f"not ready within {timeout_s:.0f} s"}
    line = box[0]
    with contextlib.suppress(OSError):
        p.stdout.close()
    try:
        d = json.loads(line)
    except ValueError:
        code = p.poll()
        return {
            "ready": False,
            "reason": f"exited with {code}" if code is not None else f"said {line!r}",
        }
    return d if isinstance(d, dict) else {"ready": False, "reason": f"said {line!r}"}


def _replace_status(st: ControlStatus, **kw: Any) -> ControlStatus:
    import dataclasses

    return dataclasses.replace(st, **kw)
