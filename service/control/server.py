"""The control process: ``python -m service.control --run-dir DIR ...``.

It opens the bus and the driver, applies the real-time policy, creates the telemetry ring,
and serves the link in ``DIR/control/``:

* ``cmd.sock`` (Unix stream): requests, one at a time per connection (:mod:`.protocol`).
  A connection starts with ``hello`` (the service's session token, its role ``command`` or
  ``link``, and ``takeover``); the ``link`` connection's ``poll`` (every
  ``LINK_POLL_PERIOD_S``) is the keepalive and carries the status and the events back.
* ``qs.sock`` (Unix datagram): every datagram is a quick stop, handled at once on a thread
  of its own; the command thread handles any that wait before each command (so a quick stop
  sent before a ``start_segment`` is always applied first).
* ``servo.sock`` (Unix datagram): servo targets (:func:`.protocol.encode_servo_target`),
  handled on a thread of their own (they never wait behind a command).
* the directory is :func:`control_dir` of the service's ``run_dir`` (under ``/dev/shm``);
* ``control.lock``: ``flock``ed while the process lives (one control process per directory);
  ``control.json``: its pid, the ring's path and the period, for a service that restarts.

When the attached service's link closes (it died) or goes silent for ``LINK_TIMEOUT_S``, the
control process stops a running segment along its path (a SOFT ``service_link`` finding),
holds under the monitor, and after ``ORPHAN_HOLD_S`` / ``ORPHAN_EXIT_S`` quick-stops / exits
(see :mod:`service.control.interface`). ``shutdown`` (the service's ``close``): a controlled
stop, disable, exit 0.

stdout carries one JSON line when the process is ready (``{"ready": true, ...}``) or failed
(``{"ready": false, "reason": ...}``, exit 2), then nothing.
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import hashlib
import json
import logging
import os
import select
import signal
import socket
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from service.control.realtime import demote_service_thread

LOG = logging.getLogger("saroa.control")

CONTROL_DIR = "control"
CMD_SOCKET = "cmd.sock"
QS_SOCKET = "qs.sock"
SERVO_SOCKET = "servo.sock"
LOCK_FILE = "control.lock"
INFO_FILE = "control.json"
BUS_DIR = "bus"
SIM_SOCKET = "sim.sock"


SOCKET_ROOT_ENV = "SAROA_CONTROL_SOCKET_DIR"


def socket_root() -> Path:
    """Where control directories live: ``$SAROA_CONTROL_SOCKET_DIR``, else ``/dev/shm`` (a
    local tmpfs: Unix sockets work there, unlike on the user-mode Linux rig's hostfs), else
    the temporary directory."""
    env = os.environ.get(SOCKET_ROOT_ENV)
    if env:
        return Path(env)
    shm = Path("/dev/shm")
    if shm.is_dir() and os.access(shm, os.W_OK):
        return shm
    return Path(os.environ.get("TMPDIR", "/tmp"))


def control_dir(run_dir: str | Path) -> Path:
    """The control process's directory for a service's ``run_dir``: short and local (a Unix
    socket path must stay under 108 bytes; a data directory can be long, or on a file system
    without sockets), named by a hash of the absolute ``run_dir`` so that a restarted
    service with the same ``run_dir`` finds it."""
    key = hashlib.sha256(os.path.abspath(os.fspath(run_dir)).encode()).hexdigest()[:16]
    return socket_root() / f"saroa-ctl-{key}"


def make_private_dir(path: Path) -> None:
    """Create ``path`` (0700) or accept it only if it is ours and private: a directory that
    anyone else made or can write is refused (``PermissionError``), since whoever writes in
    it can put frames on the bus and commands to the arm."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise PermissionError(
            f"{path} belongs to uid {st.st_uid} with mode {oct(st.st_mode & 0o777)}: a control "
            "directory must be the service user's own, mode 0700"
        )


def _parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="python -m service.control", description=__doc__)
    ap.add_argument("--run-dir", required=True)
    ap.add_argument("--rate-hz", type=float, required=True)
    ap.add_argument("--interface", default="unixcan")
    ap.add_argument("--channel", default=None)
    ap.add_argument("--simulated-arm", action="store_true", help="virtual bus only: in-process")
    ap.add_argument("--q0", default=None, help="simulated arm start, rad, 5 comma-separated")
    ap.add_argument("--nodes", default="1,2,3,4,5")
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    ap.add_argument("--max-bus-load", type=float, default=0.7)
    ap.add_argument("--realtime", type=int, default=1)
    ap.add_argument("--rt-priority", type=int, default=20)
    ap.add_argument("--robot", default=None)
    ap.add_argument("--scene", default="bladder")
    ap.add_argument("--tip-speed", type=float, required=True)
    ap.add_argument("--driver-options", default="{}", help="JSON: extra CanopenConfig fields")
    ap.add_argument("--orphan-hold-s", type=float, default=None)
    ap.add_argument("--orphan-exit-s", type=float, default=None)
    ap.add_argument("--link-timeout-s", type=float, default=None)
    return ap.parse_args(argv)


def _ready(ok: bool, **kw: Any) -> None:
    sys.stdout.write(json.dumps({"ready": ok, **kw}) + "\n")
    sys.stdout.flush()


class LinkServer:
    """The link's sockets, sessions and orphan timers around a :class:`ControlCore`."""

    def __init__(
        self,
        core: Any,
        cdir: Path,
        *,
        pid_info: dict[str, Any],
        link_timeout_s: float,
        orphan_hold_s: float,
        orphan_exit_s: float,
    ) -> None:
        from service.control import protocol

        self.protocol = protocol
        self.core = core
        self.cdir = cdir
        self.info = pid_info
        self.link_timeout_s = link_timeout_s
        self.orphan_hold_s = orphan_hold_s
        self.orphan_exit_s = orphan_exit_s
        self.stop = threading.Event()
        self.exit_code = 0
        self._session: str | None = None
        self._link_conn: socket.socket | None = None
        self._conns: dict[socket.socket, str] = {}
        self._last_heard_s = time.monotonic()
        self._lost_at_s: float | None = None
        self._orphan_stopped = False
        self._ever_attached = False
        self._lock = threading.Lock()
        self._qs_lock = threading.Lock()
        self.servo_dropped = 0
        """Servo datagrams that were malformed or for no running servo."""
        self.cmd = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.qs = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.servo = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        for s, name in (
            (self.cmd, CMD_SOCKET),
            (self.qs, QS_SOCKET),
            (self.servo, SERVO_SOCKET),
        ):
            p = cdir / name
            with contextlib.suppress(FileNotFoundError):
                p.unlink()
            s.bind(str(p))
            os.chmod(p, 0o600)
        self.cmd.listen(8)
        self.qs.setblocking(False)
        self.servo.setblocking(False)

    # ------------------------------------------------------------------ quick stops
    def _handle_quick_stops(self) -> int:
        """Handle every quick-stop datagram waiting; the number handled."""
        n = 0
        with self._qs_lock:
            while True:
                try:
                    data = self.qs.recv(4096)
                except (BlockingIOError, InterruptedError):
                    return n
                except OSError:
                    return n
                body = (
                    data[len(self.protocol.QUICK_STOP_PREFIX) :]
                    if data.startswith(self.protocol.QUICK_STOP_PREFIX)
                    else data
                )
                reason = body.decode("utf-8", "replace").strip() or "(no reason given)"
                self.core.quick_stop(reason)
                n += 1

    def _qs_loop(self) -> None:
        while not self.stop.is_set():
            try:
                ready, _, _ = select.select([self.qs], [], [], 0.2)
            except (OSError, ValueError):
                return
            if ready:
                self._handle_quick_stops()

    # ------------------------------------------------------------------ servo targets
    def _handle_servo_targets(self) -> None:
        """Hand every servo datagram waiting to the core (the latest wins at the next
        cycle); malformed ones and ones for no running servo are counted and dropped."""
        while True:
            try:
                data = self.servo.recv(512)
            except OSError:  # nothing waiting, or the socket closed
                return
            try:
                sid, q = self.protocol.decode_servo_target(data)
            except self.protocol.ProtocolError:
                self.servo_dropped += 1
                continue
            if not self.core.servo_target(sid, q).ok:
                self.servo_dropped += 1

    def _servo_loop(self) -> None:
        while not self.stop.is_set():
            try:
                ready, _, _ = select.select([self.servo], [], [], 0.2)
            except (OSError, ValueError):
                return
            if ready:
                self._handle_servo_targets()

    # ------------------------------------------------------------------ sessions
    def _link_alive(self) -> bool:
        return (
            self._link_conn is not None
            and time.monotonic() - self._last_heard_s <= self.link_timeout_s
        )

    def _hello(self, conn: socket.socket, h: dict[str, Any]) -> dict[str, Any]:
        token = str(h.get("session", ""))
        role = str(h.get("role", ""))
        if not token or role not in ("command", "link"):
            return {"ok": False, "code": "bad_input", "reason": "hello needs session and role"}
        with self._lock:
            if self._session is not None and token != self._session:
                if self._link_alive() and not h.get("takeover", False):
                    return {
                        "ok": False,
                        "code": "busy",
                        "reason": f"another service (session {self._session[:8]}) holds the arm",
                        "next_step": "stop it, or start with takeover",
                    }
                self._drop_session_locked()
            if self._session != token:
                self._session = token
            self._conns[conn] = token
            if role == "link":
                if self._link_conn is not None and self._link_conn is not conn:
                    with contextlib.suppress(OSError):
                        self._link_conn.close()
                self._link_conn = conn
                self._last_heard_s = time.monotonic()
                orphaned = 0.0 if self._lost_at_s is None else time.monotonic() - self._lost_at_s
                self._lost_at_s = None
                self._orphan_stopped = False
                self._ever_attached = True
            else:
                orphaned = 0.0
        return {
            "ok": True,
            "code": "ok",
            "reason": "attached",
            "protocol": self.protocol.PROTOCOL_VERSION,
            "orphaned_s": orphaned,
            **self.info,
        }

    def _drop_session_locked(self) -> None:
        for c in list(self._conns):
            with contextlib.suppress(OSError):
                c.shutdown(socket.SHUT_RDWR)
        self._conns.clear()
        self._link_conn = None
        self._session = None

    def _lost(self, why: str) -> None:
        """The link is gone (connection closed, or silent)."""
        with self._lock:
            if self._lost_at_s is not None or not self._ever_attached:
                return
            self._lost_at_s = time.monotonic()
            self._link_conn = None
        moving = self.core.link_lost(why)
        from service.control.interface import EventKind

        what = "controlled stop along the path, then hold" if moving else "holding"
        self.core.emit(
            EventKind.LINK_LOST,
            f"service link lost ({why}): {what} under the monitor; quick stop after "
            f"{self.orphan_hold_s:g} s without a service",
        )
        LOG.warning("service link lost: %s", why)

    def _watchdog_loop(self) -> None:
        from service.control.interface import EventKind

        last_wake = time.monotonic()
        while not self.stop.wait(0.05):
            now = time.monotonic()
            if now - last_wake > 0.5:
                # this process itself was stopped (SIGSTOP, a stall of the machine): the
                # service's messages wait in the socket; silence is counted from now
                with self._lock:
                    self._last_heard_s = max(self._last_heard_s, now)
            last_wake = now
            with self._lock:
                silent = (
                    self._link_conn is not None and now - self._last_heard_s > self.link_timeout_s
                )
                lost_at = self._lost_at_s
            if silent:
                self._lost(
                    f"no message for {now - self._last_heard_s:.2f} s > {self.link_timeout_s:g} s"
                )
                continue
            if lost_at is None:
                continue
            if not self._orphan_stopped and now - lost_at >= self.orphan_hold_s:
                self._orphan_stopped = True
                self.core.quick_stop(f"no service took over within {self.orphan_hold_s:g} s")
                self.core.emit(
                    EventKind.ORPHAN_QUICK_STOP,
                    f"no service took over within {self.orphan_hold_s:g} s: quick stop, the "
                    "drives hold",
                )
            if now - lost_at >= self.orphan_exit_s:
                LOG.warning(
                    "no service for %.0f s: exiting (drives keep their hold)", now - lost_at
                )
                self.exit_code = 3
                self.abandon = True
                self.stop.set()

    abandon = False
    """True when the process ends without disabling the drives (orphan exit)."""

    # ------------------------------------------------------------------ requests
    def _conn_loop(self, conn: socket.socket) -> None:
        demote_service_thread(self.core.realtime)  # inherited already; named natively
        p = self.protocol
        try:
            while not self.stop.is_set():
                try:
                    h, arrays = p.recv_msg(conn)
                except p.ProtocolError as exc:
                    with contextlib.suppress(OSError):
                        p.send_msg(conn, {"ok": False, "code": "bad_input", "reason": str(exc)})
                    return
                with self._lock:
                    mine = self._conns.get(conn)
                    if mine is not None and mine == self._session:
                        self._last_heard_s = time.monotonic()
                reply = self._dispatch(conn, h, arrays)
                p.send_msg(conn, p.clean_json(reply))
                if h.get("op") == "shutdown" and reply.get("ok"):
                    self.stop.set()
                    return
        except (ConnectionError, OSError):
            pass
        finally:
            with self._lock:
                token = self._conns.pop(conn, None)
                was_link = conn is self._link_conn
            with contextlib.suppress(OSError):
                conn.close()
            if was_link and token is not None and not self.stop.is_set():
                self._lost("the service's connection closed (the process ended)")

    def _dispatch(
        self, conn: socket.socket, h: dict[str, Any], arrays: dict[str, Any]
    ) -> dict[str, Any]:
        p = self.protocol
        op = h.get("op")
        if op == "hello":
            return self._hello(conn, h)
        with self._lock:
            attached = self._conns.get(conn) == self._session and self._session is not None
        if not attached:
            return {"ok": False, "code": "link", "reason": "not attached: send hello first"}
        if op == "quick_stop":
            return self.core.quick_stop(str(h.get("reason", ""))).to_json()  # type: ignore[no-any-return]
        self._handle_quick_stops()  # any quick stop sent before this request comes first
        if op == "poll":
            ack = int(h.get("ack", 0))
            return {
                "ok": True,
                "status": self.core.status_json(),
                "events": [p.event_to_json(e) for e in self.core.events_after(ack)],
            }
        try:
            if op == "enable":
                res = self.core.enable(float(h.get("timeout_s", 2.0)))
            elif op == "disable":
                res = self.core.disable()
            elif op == "reset":
                res = self.core.reset()
            elif op == "configure_monitor":
                res = self.core.configure_monitor(p.monitor_from_json(h["spec"]))
            elif op == "start_segment":
                res = self.core.start_segment(p.segment_from_msg(h, arrays))
            elif op == "start_servo":
                res = self.core.start_servo(p.servo_from_msg(h, arrays))
            elif op == "pause":
                res = self.core.pause(str(h["segment_id"]))
            elif op == "cancel":
                res = self.core.cancel(str(h["segment_id"]))
            elif op == "shutdown":
                return {"ok": True, "code": "ok", "reason": "shutting down"}
            else:
                return {"ok": False, "code": "bad_input", "reason": f"unknown op {op!r}"}
        except (KeyError, TypeError, ValueError) as exc:
            return {"ok": False, "code": "bad_input", "reason": f"{op}: malformed request: {exc!r}"}
        return res.to_json()  # type: ignore[no-any-return]

    def _accept_loop(self) -> None:
        # below the loop's priority; the connection threads it creates inherit that
        demote_service_thread(self.core.realtime)
        while not self.stop.is_set():
            try:
                ready, _, _ = select.select([self.cmd], [], [], 0.2)
            except (OSError, ValueError):
                return
            if not ready:
                continue
            try:
                conn, _ = self.cmd.accept()
            except OSError:
                continue
            conn.setblocking(True)
            t = threading.Thread(
                target=self._conn_loop, args=(conn,), name="saroa-ctl-conn", daemon=True
            )
            t.start()

    def serve(self) -> int:
        for target, name in (
            (self._qs_loop, "saroa-ctl-qs"),
            (self._watchdog_loop, "saroa-ctl-watch"),
            (self._servo_loop, "saroa-ctl-servo"),
        ):
            threading.Thread(target=target, name=name, daemon=True).start()
        last_gc = time.monotonic()
        accept = threading.Thread(target=self._accept_loop, name="saroa-ctl-accept", daemon=True)
        accept.start()
        import gc

        while not self.stop.wait(1.0):
            if time.monotonic() - last_gc > 10.0 and self.core.idle:
                gc.collect(1)  # the young generations, only while no segment streams
                last_gc = time.monotonic()
        return self.exit_code

    def close(self) -> None:
        for s in (self.cmd, self.qs, self.servo):
            with contextlib.suppress(OSError):
                s.close()
        with self._lock:
            self._drop_session_locked()
        for name in (CMD_SOCKET, QS_SOCKET, SERVO_SOCKET):
            with contextlib.suppress(OSError):
                (self.cdir / name).unlink()


def main(argv: list[str] | None = None) -> int:
    args = _parse(argv)
    cdir = control_dir(args.run_dir)
    try:
        make_private_dir(cdir)
    except OSError as exc:
        _ready(False, reason=str(exc))
        return 2
    logging.basicConfig(
        level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    lock_fd = os.open(cdir / LOCK_FILE, os.O_CREAT | os.O_RDWR, 0o600)
    try:
        fcntl.flock(lock_fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        _ready(False, reason=f"another control process holds {cdir / LOCK_FILE}")
        return 2
    from drivers.base import open_bus
    from drivers.canopen_driver import CanopenArmDriver, CanopenConfig
    from drivers.errors import DriverError
    from planning.robot import load_robot
    from safety.config import following_error_timeout_ms
    from service.control import interface as itf
    from service.control.core import ControlCore
    from service.control.realtime import apply_realtime
    from service.control.ring import TelemetryRing

    nodes = tuple(int(v) for v in args.nodes.split(","))
    try:
        robot = load_robot(args.robot)
        opts = json.loads(args.driver_options)
        opts.setdefault(
            "following_error_timeout_ms", following_error_timeout_ms(1.0 / args.rate_hz)
        )
        cfg = CanopenConfig(
            node_ids=nodes,
            sync_period_s=1.0 / args.rate_hz,
            bitrate_bps=args.bitrate,
            max_bus_load=args.max_bus_load,
            **opts,
        )
    except (OSError, ValueError, TypeError) as exc:
        _ready(False, reason=f"configuration: {exc}")
        return 2
    rt = apply_realtime(requested=bool(args.realtime), priority=args.rt_priority)
    channel = args.channel or str(cdir / BUS_DIR)
    sim = None
    buses: list[Any] = []
    try:
        if args.simulated_arm and args.interface == "virtual":
            import can

            from drivers.sim_arm import SimArm

            sim_bus = can.Bus(interface="virtual", channel=channel)
            buses.append(sim_bus)
            q0 = np.array([float(v) for v in args.q0.split(",")]) if args.q0 else np.zeros(5)
            sim = SimArm(
                sim_bus, node_ids=nodes, q0_rad=q0, qd_max_rad_s=robot.qd_max_rad_s,
                qdd_max_rad_s2=robot.qdd_max_rad_s2,
            )  # fmt: skip
            sim.start()
        bus = open_bus(args.interface, channel, bitrate=cfg.bitrate_bps)
        driver = CanopenArmDriver(bus, cfg, owns_bus=True)
    except (DriverError, OSError, ValueError) as exc:
        _ready(False, reason=str(exc))
        return 2
    ring = TelemetryRing.create()
    monitor = itf.MonitorSpec(args.scene, args.tip_speed)
    core = ControlCore(
        driver,
        robot,
        monitor,
        period_s=cfg.sync_period_s,
        ring=ring,
        realtime=rt,
        driver_feedback_timeout_s=cfg.feedback_timeout_s,
    )
    res = core.start()
    if not res.ok:
        _ready(False, reason=res.reason)
        core.close()
        ring.close()
        return 2
    info = {"pid": os.getpid(), "ring": str(ring.path), "control_period_s": cfg.sync_period_s}
    (cdir / INFO_FILE).write_text(json.dumps(info))
    server = LinkServer(
        core,
        cdir,
        pid_info=info,
        link_timeout_s=args.link_timeout_s
        if args.link_timeout_s is not None
        else itf.LINK_TIMEOUT_S,
        orphan_hold_s=args.orphan_hold_s if args.orphan_hold_s is not None else itf.ORPHAN_HOLD_S,
        orphan_exit_s=args.orphan_exit_s if args.orphan_exit_s is not None else itf.ORPHAN_EXIT_S,
    )

    def on_signal(signum: int, frame: object) -> None:
        del frame
        LOG.info("signal %d: controlled stop", signum)
        server.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a ^C in the service's terminal is the service's
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # the service's terminal may close
    _ready(True, rt=rt.to_json(), **info)
    with contextlib.suppress(OSError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, 1)
    code = server.serve()
    server.close()
    if server.abandon:
        core.abandon()
    else:
        core.close("control process stopping")
    if sim is not None:
        sim.shutdown()
    for b in buses:
        b.shutdown()
    ring.close()
    with contextlib.suppress(OSError):
        (cdir / INFO_FILE).unlink()
    return code


if __name__ == "__main__":
    raise SystemExit(main())
