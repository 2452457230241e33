"""A Python client of the service over zenoh (multicast scouting off, explicit endpoint).

Every failure is a :class:`ServiceError` whose ``error`` is the service's own (an
:class:`~service.api.ErrorReply` kind) or one of the client's: ``unreachable`` (no session,
or nobody answers the key), ``timeout`` (no reply in time) and ``bad_reply`` (a reply that
is not the service's schema).
"""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from pydantic import BaseModel, ValidationError

from service import api
from service.security import CLIENT_MAX_MESSAGE_BYTES
from service.zenoh_edge import config_value, load_config_file, open_session

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
#: How often a follower re-checks ``state`` while it holds a final that ``state`` denies.
FINAL_RECHECK_S = 0.5


class ServiceError(RuntimeError):
    """The service answered with a structured error, or did not answer in time."""

    def __init__(self, error: str, message: str) -> None:
        super().__init__(f"{error}: {message}" if message else error)
        self.error = error
        self.message = message


def _endpoints(connect: str | None, zenoh_config: Path | None) -> list[str]:
    if connect:
        return [connect]
    if zenoh_config is not None:
        eps = config_value(load_config_file(zenoh_config), "connect/endpoints")
        if isinstance(eps, list) and eps:
            return [str(e) for e in eps]
    return [DEFAULT_CONNECT]


def error_from_payload(raw: bytes, name: str) -> ServiceError:
    """The :class:`ServiceError` an error reply's payload stands for."""
    text = raw.decode(errors="replace").strip()
    try:
        err = api.ErrorReply.model_validate_json(raw)
        return ServiceError(err.error, err.message)
    except ValidationError:
        pass
    try:
        d = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError):
        d = None
    if isinstance(d, dict) and isinstance(d.get("error"), str):
        return ServiceError(d["error"], str(d.get("message", "")))
    if text.lower() == "timeout":  # zenoh's own reply when the query times out
        return ServiceError("timeout", f"no reply to {name} in time")
    return ServiceError("bad_reply", f"{name}: {text[:200] or 'empty error reply'}")


class SaroaClient:
    """Talks to ``saroa serve`` at ``connect`` (e.g. ``tcp/127.0.0.1:7447``).

    ``zenoh_config`` is a client config of the deployment's (``saroa security init``
    writes ``operator.json5`` and ``observer.json5``): its TLS keys and, unless ``connect``
    is given, its endpoints."""

    def __init__(
        self,
        connect: str | None = None,
        *,
        key_prefix: str = "saroa/arm1",
        timeout_s: float = 30.0,
        zenoh_config: Path | None = None,
    ) -> None:
        self.prefix = key_prefix.rstrip("/")
        self.timeout_s = timeout_s
        self.endpoints = _endpoints(connect, zenoh_config)
        where = ", ".join(self.endpoints)
        try:
            self.session = open_session(
                mode="client",
                connect=self.endpoints,
                config_file=zenoh_config,
                max_message_bytes=CLIENT_MAX_MESSAGE_BYTES,
            )
        except RuntimeError as exc:
            hint = ""
            if any(e.startswith(("tls/", "quic/")) for e in self.endpoints):
                hint = " (or the TLS handshake failed: check the certificate and CA in the config)"
            if "Unable to connect" in str(exc):
                raise ServiceError(
                    "unreachable", f"no saroa serve answering at {where}{hint}"
                ) from None
            raise ServiceError("unreachable", f"cannot reach {where}: {_first_line(exc)}") from None

    def close(self) -> None:
        """Close the session; idempotent."""
        with contextlib.suppress(Exception):  # closing twice or after the peer died is fine
            self.session.close()  # type: ignore[no-untyped-call]

    def __enter__(self) -> SaroaClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def call_raw(self, name: str, payload: bytes, timeout_s: float | None = None) -> bytes:
        """One query; returns the reply payload or raises :class:`ServiceError`."""
        timeout = timeout_s or self.timeout_s
        t0 = time.monotonic()
        replies = self.session.get(f"{self.prefix}/{name}", payload=payload, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            raw = bytes(reply.err.payload.to_bytes()) if reply.err is not None else b""
            err = error_from_payload(raw, name)
            if err.error == "timeout":
                raise ServiceError("timeout", f"no reply to {name} within {timeout:g} s") from None
            raise err
        if time.monotonic() - t0 < timeout:
            raise ServiceError(
                "unreachable",
                f"no saroa serve answering {self.prefix}/{name} at {', '.join(self.endpoints)} "
                f"(none is running there, or your certificate may not send {name})",
            )
        raise ServiceError("timeout", f"no reply to {name} within {timeout:g} s")

    def _call(self, name: str, req: BaseModel | None, model: type[Any]) -> Any:
        raw = self.call_raw(name, req.model_dump_json().encode() if req is not None else b"{}")
        try:
            return model.model_validate_json(raw)
        except ValidationError:
            # an error sent as a result reply is still the service's error
            err = error_from_payload(raw, name)
            raise err from None

    def plan(self, req: api.PlanRequest, *, trajectory: bool | None = None) -> api.PlanResponse:
        """``plan``; ``trajectory=True`` asks for the timed trajectory in the reply
        (``PlanRequest.include_trajectory``)."""
        if trajectory is not None:
            req = req.model_copy(update={"include_trajectory": trajectory})
        out: api.PlanResponse = self._call("plan", req, api.PlanResponse)
        return out

    def execute(self, req: api.ExecuteRequest) -> api.ExecuteResponse:
        """``execute``: accepted at once, or rejected."""
        out: api.ExecuteResponse = self._call("execute", req, api.ExecuteResponse)
        return out

    def command(self, name: str) -> api.CommandResponse:
        """``cancel``, ``pause``, ``resume``, ``estop``, ``enable``, ``disable`` or ``reset``."""
        out: api.CommandResponse = self._call(name, api.CommandRequest(), api.CommandResponse)
        return out

    def state(self) -> api.StateSnapshot:
        """``state``."""
        out: api.StateSnapshot = self._call("state", None, api.StateSnapshot)
        return out

    def alive(self) -> bool:
        """The service's liveliness token is present."""
        for reply in self.session.liveliness().get(f"{self.prefix}/alive", timeout=2.0):
            if reply.ok is not None:
                return True
        return False

    def recover(self) -> api.ExecuteResponse:
        """``recover``: after a stop left the forceps axis off the port, realign it (a short
        move under the safety monitor) and, when it ends aligned, reset. Accepted at once
        with an operation id, or rejected with the reason."""
        out: api.ExecuteResponse = self._call("recover", api.CommandRequest(), api.ExecuteResponse)
        return out

    def execute_and_wait(
        self,
        req: api.ExecuteRequest,
        *,
        on_progress: Callable[[api.OperationUpdate], None] | None = None,
        timeout_s: float = 300.0,
    ) -> tuple[api.ExecuteResponse, api.OperationUpdate | None]:
        """Execute and follow ``operation/<id>`` to its final update."""
        return self._follow(lambda: self.execute(req), on_progress, timeout_s)

    def recover_and_wait(
        self,
        *,
        on_progress: Callable[[api.OperationUpdate], None] | None = None,
        timeout_s: float = 60.0,
    ) -> tuple[api.ExecuteResponse, api.OperationUpdate | None]:
        """``recover`` and follow its operation to the final update, then wait (up to 10 s)
        for the reset that follows a successful realignment: the realignment's final is
        published when its motion ends, before the monitor's reset has answered, and an
        execute sent in between is answered busy."""
        resp, final = self._follow(self.recover, on_progress, timeout_s)
        if final is not None and final.result == "succeeded":
            t_end = time.monotonic() + 10.0
            while self.state().operating_state == "BUSY" and time.monotonic() < t_end:
                time.sleep(0.02)
        return resp, final

    def motion(self, name: str, req: BaseModel) -> api.ExecuteResponse:
        """A CRTK motion (``move_jp``, ``move_jr``, ``move_cp``, ``move_cr``, ``insert``,
        ``home``: :data:`service.crtk.MOTIONS`): accepted at once with an operation id, or
        rejected with the reason."""
        out: api.ExecuteResponse = self._call(name, req, api.ExecuteResponse)
        return out

    def motion_and_wait(
        self,
        name: str,
        req: BaseModel,
        *,
        on_progress: Callable[[api.OperationUpdate], None] | None = None,
        timeout_s: float = 300.0,
    ) -> tuple[api.ExecuteResponse, api.OperationUpdate | None]:
        """A CRTK motion, followed to its final update."""
        return self._follow(lambda: self.motion(name, req), on_progress, timeout_s)

    def servo_cr(
        self, delta_mm: tuple[float, float, float], speed_scaling: float = 1.0
    ) -> api.CommandResponse:
        """``servo_cr``: one small tip increment (mm, patient frame), executed at once; no
        increment for 100 ms is a controlled stop."""
        from service.crtk import ServoCrRequest

        req = ServoCrRequest(
            delta_mm=(float(delta_mm[0]), float(delta_mm[1]), float(delta_mm[2])),
            speed_scaling=float(speed_scaling),
        )
        out: api.CommandResponse = self._call("servo_cr", req, api.CommandResponse)
        return out

    def hold(self) -> api.CommandResponse:
        """CRTK ``hold``: stop any motion along its path and hold."""
        out: api.CommandResponse = self._call("hold", api.CommandRequest(), api.CommandResponse)
        return out

    def _service_final(
        self, operation_id: str, received: api.OperationUpdate
    ) -> api.OperationUpdate | None:
        """The operation's final as ``state`` (answered only by the service's queryable)
        has it, or None while ``state`` still shows the operation running. ``received``
        (from ``operation/<id>``, which anyone may publish on without access control) only
        stands when ``state`` cannot tell: a failed query, or a later operation's final."""
        try:
            s = self.state()
        except ServiceError:
            return received  # cannot tell: do not hold a final back on a failed query
        if s.operation_id == operation_id and s.operating_state in ("BUSY", "PAUSED"):
            return None
        if s.last_final is not None and s.last_final.operation_id == operation_id:
            return s.last_final
        if s.last_final is None:
            return None  # the service published no final yet: ``received`` is not its
        return received  # a later operation's final stands in state: it cannot tell

    def _follow(
        self,
        start: Callable[[], api.ExecuteResponse],
        on_progress: Callable[[api.OperationUpdate], None] | None,
        timeout_s: float,
    ) -> tuple[api.ExecuteResponse, api.OperationUpdate | None]:
        """Follow an operation to its final. A final is believed only once ``state`` no longer
        shows the operation running, and then as ``state``'s ``last_final`` has it: anyone
        who may publish on ``operation/<id>`` (no access control) could forge one while the
        arm still moves, or just before its real final."""
        updates: queue.Queue[api.OperationUpdate] = queue.Queue(maxsize=1000)

        def on_sample(sample: zenoh.Sample) -> None:
            with contextlib.suppress(Exception):  # a malformed or overflowing update is dropped
                updates.put_nowait(
                    api.OperationUpdate.model_validate_json(sample.payload.to_bytes())
                )

        sub = self.session.declare_subscriber(f"{self.prefix}/operation/*", on_sample)
        try:
            resp = start()
            if not resp.accepted or resp.operation_id is None:
                return resp, None
            op_id = resp.operation_id
            deadline = time.monotonic() + timeout_s
            held: api.OperationUpdate | None = None
            while time.monotonic() < deadline:
                try:
                    u = updates.get(timeout=FINAL_RECHECK_S)
                except queue.Empty:
                    if held is not None:
                        final = self._service_final(op_id, held)
                        if final is not None:
                            if on_progress is not None:
                                on_progress(final)
                            return resp, final
                    continue
                if u.operation_id != op_id:
                    continue
                if u.phase == "final":
                    final = self._service_final(op_id, u)
                    if final is not None:
                        if on_progress is not None:
                            on_progress(final)
                        return resp, final
                    held = u  # the service still runs it: not (yet) believed
                    continue
                if on_progress is not None:
                    on_progress(u)
            raise ServiceError("timeout", f"operation {op_id} did not finish in {timeout_s:g} s")
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]


def _first_line(exc: BaseException) -> str:
    """A foreign error's first line, without the Rust source location zenoh appends."""
    line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    return line.split(" at /")[0].strip()
