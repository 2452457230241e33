"""The simulated arm's fault-injection handle across processes: a small request server in the
``saroa sim-arm`` process (``--handle SOCKET``).

One Unix stream socket (mode 0600), one JSON object per line each way: a request
``{"op": NAME, "args": {...}}``, a reply ``{"ok": true, "value": ...}`` or ``{"ok": false,
"error": REASON}``. The operations are :data:`OPS`, each a method of
:class:`drivers.sim_arm.SimArm` (fault injection and observation), plus ``frames`` (every
recorded frame as ``[t_s, cob_id, hex]``), ``clear_frames`` and ``shutdown``. A reply's
``t_s`` is the arm's clock (``time.monotonic()``) once the request was carried out: when an
injected fault took effect. A request that
is not one of them, or whose arguments do not fit, gets an error reply and changes nothing.
This is a test and ``saroa run --inject`` facility: it never runs on a real arm.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

from drivers.sim_arm import SimArm

OPS = (
    "inject_emcy",
    "stick_joint",
    "silence",
    "drop_feedback",
    "delay_feedback",
    "silence_heartbeat",
    "drift_joint",
    "encoder_jump",
    "safe_torque_off",
    "true_q_rad",
    "states",
    "report",
    "frames",
    "clear_frames",
    "shutdown",
)
MAX_LINE_BYTES = 1 << 16


class SimHandleServer:
    """Serves :data:`OPS` on ``path`` for ``arm`` until :meth:`close` (or a ``shutdown``
    request, which also calls ``on_shutdown``)."""

    def __init__(self, arm: SimArm, path: str | Path, on_shutdown: Callable[[], None]) -> None:
        self.arm = arm
        self.path = Path(path)
        self._on_shutdown = on_shutdown
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self._sock.bind(str(self.path))
        os.chmod(self.path, 0o600)
        self._sock.listen(4)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._accept, name="saroa-sim-handle", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._sock], [], [], 0.2)
                if not ready:
                    continue
                conn, _ = self._sock.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        f = conn.makefile("rwb")
        try:
            for line in f:
                if len(line) > MAX_LINE_BYTES:
                    reply: dict[str, Any] = {"ok": False, "error": "request too long"}
                else:
                    reply = self._call(line)
                f.write(json.dumps(reply).encode() + b"\n")
                f.flush()
        except OSError:
            pass
        finally:
            with contextlib.suppress(OSError):
                f.close()
                conn.close()

    def _call(self, line: bytes) -> dict[str, Any]:
        try:
            req = json.loads(line)
            op = req["op"]
            args = req.get("args", {})
            if op not in OPS or not isinstance(args, dict):
                raise ValueError(f"unknown op {op!r}")
        except (ValueError, KeyError, TypeError) as exc:
            return {"ok": False, "error": f"bad request: {exc}"}
        arm = self.arm
        try:
            if op == "true_q_rad":
                value: Any = [float(v) for v in arm.true_q_rad]
            elif op == "states":
                value = [s.value for s in arm.states]
            elif op == "report":
                value = arm.report()
            elif op == "frames":
                with arm._lock:
                    value = [[t, c, d.hex()] for t, c, d in arm.frames]
            elif op == "clear_frames":
                with arm._lock:
                    arm.frames.clear()
                value = None
            elif op == "shutdown":
                self._on_shutdown()
                value = None
            elif op == "inject_emcy":
                arm.inject_emcy(
                    int(args["node_id"]),
                    int(args["error_code"]),
                    error_register=int(args.get("error_register", 0x01)),
                )
                value = None
            elif op == "drop_feedback":
                arm.drop_feedback(
                    int(args["node_id"]),
                    count=int(args.get("count", 1)),
                    probability=float(args.get("probability", 1.0)),
                )
                value = None
            elif op in ("stick_joint", "silence", "silence_heartbeat", "safe_torque_off"):
                flag = bool(args.get("stuck", args.get("silent", args.get("active", True))))
                getattr(arm, op)(int(args["node_id"]), flag)
                value = None
            elif op in ("delay_feedback", "drift_joint", "encoder_jump"):
                getattr(arm, op)(int(args["node_id"]), float(args["value"]))
                value = None
            else:  # pragma: no cover - OPS is exhaustive above
                raise ValueError(op)
        except (ValueError, KeyError, TypeError) as exc:
            return {"ok": False, "error": f"{op}: {exc}"}
        return {"ok": True, "value": value, "t_s": arm.clock.monotonic()}

    def close(self) -> None:
        self._stop.set()
        with contextlib.suppress(OSError):
            self._sock.close()
        with contextlib.suppress(OSError):
            self.path.unlink()
