"""The wire format between the service and the control process, and the value codecs.

One message is ``>II`` (JSON length, blob length), a JSON header (UTF-8, an object) and a
blob: the raw bytes of the arrays the header lists under ``"arrays"`` (``[name, dtype,
shape]``, little-endian float64 only), in order. Requests carry ``"op"``; replies carry the
result. Bounds (:data:`MAX_JSON_BYTES`, :data:`MAX_BLOB_BYTES`) are checked before anything
is read: a peer that sends more, or anything that does not parse, gets a ``bad_input``
reply and its connection closed. The sockets are Unix sockets in a 0700 directory: only the
service's user reaches them.

Quick stops travel as one datagram (``QUICK_STOP_PREFIX`` + UTF-8 reason) to the control
process's datagram socket, whatever the body: any datagram there is a quick stop.

Servo targets travel as one datagram each to a second datagram socket (``servo.sock``):
``SERVO_PREFIX``, one byte (the segment id's length), the id (ASCII), five little-endian
float64 (the target, rad): :func:`encode_servo_target`. Anything else there is dropped.
"""

from __future__ import annotations

import json
import math
import socket
import struct
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.base import Lifecycle
from service.control.interface import (
    ControlEvent,
    ControlStatus,
    EventKind,
    MonitorSpec,
    RealtimeStatus,
    SegmentSpec,
    SegmentStatus,
    ServoSpec,
)
from service.streamer import Outcome

FloatArray = NDArray[np.float64]

HEADER = struct.Struct(">II")
MAX_JSON_BYTES = 1 << 20
MAX_BLOB_BYTES = 64 << 20
"""A segment of 1.6 million rows (an hour at 500 Hz) fits."""
QUICK_STOP_PREFIX = b"QS:"
SERVO_PREFIX = b"SV:"
_SERVO_Q = struct.Struct("<5d")
PROTOCOL_VERSION = 2
"""2: ``start_servo`` and the servo datagram."""


class ProtocolError(Exception):
    """A message that breaks the framing or the bounds; the connection is closed after it."""


def _recv_exact(sock: socket.socket, n: int) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        chunk = sock.recv(min(n - len(buf), 1 << 20))
        if not chunk:
            raise ConnectionError("peer closed the connection")
        buf += chunk
    return bytes(buf)


def send_msg(
    sock: socket.socket, header: dict[str, Any], arrays: dict[str, FloatArray] | None = None
) -> None:
    """Send one message (see the module docstring)."""
    blobs: list[bytes] = []
    specs: list[list[Any]] = []
    for name, a in (arrays or {}).items():
        arr = np.ascontiguousarray(a, dtype="<f8")
        specs.append([name, "<f8", list(arr.shape)])
        blobs.append(arr.tobytes())
    if specs:
        header = {**header, "arrays": specs}
    js = json.dumps(header, allow_nan=False, separators=(",", ":")).encode()
    blob = b"".join(blobs)
    if len(js) > MAX_JSON_BYTES or len(blob) > MAX_BLOB_BYTES:
        raise ProtocolError(f"message of {len(js)} + {len(blob)} bytes exceeds the bounds")
    sock.sendall(HEADER.pack(len(js), len(blob)) + js + blob)


def recv_msg(sock: socket.socket) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    """Receive one message; ``ProtocolError`` for a malformed one, ``ConnectionError`` when the
    peer closed."""
    n_js, n_blob = HEADER.unpack(_recv_exact(sock, HEADER.size))
    if n_js > MAX_JSON_BYTES or n_blob > MAX_BLOB_BYTES:
        raise ProtocolError(
            f"message of {n_js} + {n_blob} bytes exceeds {MAX_JSON_BYTES} + {MAX_BLOB_BYTES}"
        )
    raw = _recv_exact(sock, n_js)
    blob = _recv_exact(sock, n_blob) if n_blob else b""
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise ProtocolError(f"header is not JSON: {exc}") from exc
    if not isinstance(header, dict):
        raise ProtocolError(f"header is a {type(header).__name__}, not an object")
    arrays: dict[str, FloatArray] = {}
    off = 0
    for spec in header.pop("arrays", []) or []:
        try:
            name, dtype, shape = spec
            shape_t = tuple(int(v) for v in shape)
        except (TypeError, ValueError) as exc:
            raise ProtocolError(f"bad array spec {spec!r}") from exc
        if dtype != "<f8" or not all(v >= 0 for v in shape_t) or len(shape_t) > 3:
            raise ProtocolError(f"array {name!r}: only float64 (<f8) up to 3-D, got {spec!r}")
        nbytes = 8 * math.prod(shape_t)
        if off + nbytes > len(blob):
            raise ProtocolError(f"array {name!r} of {nbytes} bytes overruns the blob")
        arrays[str(name)] = np.frombuffer(blob, "<f8", math.prod(shape_t), off).reshape(shape_t)
        off += nbytes
    if off != len(blob):
        raise ProtocolError(f"{len(blob) - off} blob bytes not described by the header")
    return header, arrays


# ---------------------------------------------------------------------------- codecs
def monitor_to_json(spec: MonitorSpec) -> dict[str, Any]:
    return {
        "scene": spec.scene,
        "tip_speed_max_mm_s": spec.tip_speed_max_mm_s,
        "realignment_pivot_error_start_mm": spec.realignment_pivot_error_start_mm,
    }


def monitor_from_json(d: dict[str, Any]) -> MonitorSpec:
    start = d.get("realignment_pivot_error_start_mm")
    return MonitorSpec(
        scene=str(d["scene"]),
        tip_speed_max_mm_s=float(d["tip_speed_max_mm_s"]),
        realignment_pivot_error_start_mm=None if start is None else float(start),
    )


def segment_to_msg(spec: SegmentSpec) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    arrays = {
        "q_rad": np.asarray(spec.q_rad, dtype=np.float64),
        "qdd_max_rad_s2": np.asarray(spec.qdd_max_rad_s2, dtype=np.float64),
    }
    if spec.qd_rad_s is not None:
        arrays["qd_rad_s"] = np.asarray(spec.qd_rad_s, dtype=np.float64)
    header = {
        "segment_id": spec.segment_id,
        "control_period_s": spec.control_period_s,
        "realignment": spec.realignment,
        "settle_tolerance_rad": spec.settle_tolerance_rad,
        "settle_timeout_s": spec.settle_timeout_s,
    }
    return header, arrays


def segment_from_msg(h: dict[str, Any], arrays: dict[str, FloatArray]) -> SegmentSpec:
    """``KeyError``/``TypeError``/``ValueError`` for a malformed one (the server answers
    bad_input)."""
    return SegmentSpec(
        segment_id=str(h["segment_id"]),
        q_rad=arrays["q_rad"],
        qdd_max_rad_s2=arrays["qdd_max_rad_s2"],
        control_period_s=float(h["control_period_s"]),
        qd_rad_s=arrays.get("qd_rad_s"),
        realignment=bool(h.get("realignment", False)),
        settle_tolerance_rad=float(h.get("settle_tolerance_rad", 0.005)),
        settle_timeout_s=float(h.get("settle_timeout_s", 1.0)),
    )


def servo_to_msg(spec: ServoSpec) -> tuple[dict[str, Any], dict[str, FloatArray]]:
    arrays = {
        "q_target_rad": np.asarray(spec.q_target_rad, dtype=np.float64),
        "qd_max_rad_s": np.asarray(spec.qd_max_rad_s, dtype=np.float64),
        "qdd_max_rad_s2": np.asarray(spec.qdd_max_rad_s2, dtype=np.float64),
    }
    header = {
        "segment_id": spec.segment_id,
        "deadman_s": float(spec.deadman_s),
        "settle_tolerance_rad": spec.settle_tolerance_rad,
        "settle_timeout_s": spec.settle_timeout_s,
    }
    return header, arrays


def servo_from_msg(h: dict[str, Any], arrays: dict[str, FloatArray]) -> ServoSpec:
    """``KeyError``/``TypeError``/``ValueError`` for a malformed one."""
    return ServoSpec(
        segment_id=str(h["segment_id"]),
        q_target_rad=arrays["q_target_rad"],
        qd_max_rad_s=arrays["qd_max_rad_s"],
        qdd_max_rad_s2=arrays["qdd_max_rad_s2"],
        deadman_s=float(h["deadman_s"]),
        settle_tolerance_rad=float(h.get("settle_tolerance_rad", 0.005)),
        settle_timeout_s=float(h.get("settle_timeout_s", 1.0)),
    )


def encode_servo_target(segment_id: str, q_target_rad: FloatArray) -> bytes:
    """One servo-target datagram (``ValueError`` for an id that is not 1-255 ASCII bytes or
    a target that is not 5 values)."""
    sid = segment_id.encode("ascii")
    q = np.asarray(q_target_rad, dtype=np.float64).reshape(-1)
    if not 1 <= len(sid) <= 255 or q.shape != (5,):
        raise ValueError(f"servo target for {segment_id!r} of shape {q.shape}")
    return SERVO_PREFIX + bytes([len(sid)]) + sid + _SERVO_Q.pack(*(float(v) for v in q))


def decode_servo_target(data: bytes) -> tuple[str, FloatArray]:
    """The segment id and target (5,) of a servo datagram; ``ProtocolError`` otherwise."""
    p = len(SERVO_PREFIX)
    if not data.startswith(SERVO_PREFIX) or len(data) < p + 1:
        raise ProtocolError("not a servo-target datagram")
    n = data[p]
    if len(data) != p + 1 + n + _SERVO_Q.size or n == 0:
        raise ProtocolError(f"servo-target datagram of {len(data)} bytes for an id of {n}")
    try:
        sid = data[p + 1 : p + 1 + n].decode("ascii")
    except UnicodeDecodeError as exc:
        raise ProtocolError("servo-target id is not ASCII") from exc
    q = np.asarray(_SERVO_Q.unpack_from(data, p + 1 + n), dtype=np.float64)
    return sid, q


def _clean(x: Any) -> Any:
    """Plain JSON (no NaN/inf: they become None)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, np.generic):
        return _clean(x.item())
    return x


def event_to_json(e: ControlEvent) -> dict[str, Any]:
    out: dict[str, Any] = _clean(
        {
            "seq": e.seq,
            "kind": e.kind.value,
            "t_s": e.t_s,
            "reason": e.reason,
            "segment_id": e.segment_id,
            "outcome": e.outcome.value if e.outcome is not None else None,
            "summary": e.summary,
            "stop_from_index": e.stop_from_index,
            "stop_tau_s": e.stop_tau_s,
            "stop_q_rad": None if e.stop_q_rad is None else list(e.stop_q_rad),
            "trip": e.trip,
            "findings": list(e.findings),
            "while_idle": e.while_idle,
            "first_sync_index": e.first_sync_index,
            "trip_cycle": e.trip_cycle,
        }
    )
    return out


def event_from_json(d: dict[str, Any]) -> ControlEvent:
    sq = d.get("stop_q_rad")
    tau = d.get("stop_tau_s")
    return ControlEvent(
        seq=int(d["seq"]),
        kind=EventKind(d["kind"]),
        t_s=float(d["t_s"]),
        reason=str(d["reason"]),
        segment_id=d.get("segment_id"),
        outcome=Outcome(d["outcome"]) if d.get("outcome") is not None else None,
        summary=d.get("summary"),
        stop_from_index=d.get("stop_from_index"),
        stop_tau_s=None if tau is None else float(tau),
        stop_q_rad=None if sq is None else np.asarray(sq, dtype=np.float64),
        trip=d.get("trip"),
        findings=tuple(d.get("findings") or ()),
        while_idle=bool(d.get("while_idle", False)),
        first_sync_index=d.get("first_sync_index"),
        trip_cycle=d.get("trip_cycle"),
    )


def _arr(v: Any) -> FloatArray:
    return np.asarray([np.nan if x is None else float(x) for x in v], dtype=np.float64)


def status_from_json(
    d: dict[str, Any], *, alive: bool, reason: str, pid: int, orphaned_s: float
) -> ControlStatus:
    sp = d.get("last_setpoint_rad")
    return ControlStatus(
        t_s=float(d["t_s"]),
        alive=alive,
        reason=reason,
        lifecycle=Lifecycle(d["lifecycle"]),
        measured_t_s=float("nan") if d["measured_t_s"] is None else float(d["measured_t_s"]),
        measured_q_rad=_arr(d["measured_q_rad"]),
        measured_qd_rad_s=_arr(d["measured_qd_rad_s"]),
        qd_known=bool(d["qd_known"]),
        feedback_ok=bool(d["feedback_ok"]),
        feedback_reason=str(d["feedback_reason"]),
        at_rest=bool(d["at_rest"]),
        pivot_error_mm=float("nan") if d["pivot_error_mm"] is None else float(d["pivot_error_mm"]),
        drive_fault=bool(d["drive_fault"]),
        drive_reason=str(d["drive_reason"]),
        drive_states=tuple(str(s) for s in d["drive_states"]),
        monitor_latched=bool(d["monitor_latched"]),
        monitor_cause=d.get("monitor_cause"),
        monitor_state=str(d["monitor_state"]),
        monitor_scene=str(d["monitor_scene"]),
        monitor_realignment=bool(d["monitor_realignment"]),
        segment_id=d.get("segment_id"),
        segment_phase=SegmentStatus(d["segment_phase"]),
        segment_progress=float(d["segment_progress"]),
        last_setpoint_rad=None if sp is None else _arr(sp),
        realtime=RealtimeStatus.from_json(d["realtime"]),
        telemetry_dropped=int(d["telemetry_dropped"]),
        control_period_s=float(d["control_period_s"]),
        pid=pid,
        link_orphaned_s=orphaned_s,
        quick_stops=int(d.get("quick_stops", 0)),
        sync_source=str(d.get("sync_source", "")),
    )


def clean_json(x: Any) -> Any:
    """Public alias of the NaN-free conversion (server replies)."""
    return _clean(x)
