"""A Python client of the service over zenoh (multicast scouting off, explicit endpoint)."""

from __future__ import annotations

import contextlib
import json
import queue
import time
from collections.abc import Callable
from typing import Any

import zenoh
from pydantic import BaseModel

from service import api
from service.zenoh_edge import open_session


class ServiceError(RuntimeError):
    """The service answered with a structured error, or did not answer in time."""

    def __init__(self, error: str, message: str) -> None:
        super().__init__(f"{error}: {message}")
        self.error = error
        self.message = message


class SaroaClient:
    """Talks to ``saroa serve`` at ``connect`` (e.g. ``tcp/127.0.0.1:7447``)."""

    def __init__(
        self, connect: str, *, key_prefix: str = "saroa/arm1", timeout_s: float = 30.0
    ) -> None:
        self.prefix = key_prefix.rstrip("/")
        self.timeout_s = timeout_s
        self.session = open_session(mode="client", connect=[connect])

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
        replies = self.session.get(
            f"{self.prefix}/{name}", payload=payload, timeout=timeout_s or self.timeout_s
        )
        for reply in replies:
            if reply.ok is not None:
                return bytes(reply.ok.payload.to_bytes())
            err = reply.err.payload.to_bytes() if reply.err is not None else b"{}"
            try:
                e = json.loads(err)
                raise ServiceError(str(e.get("error", "error")), str(e.get("message", "")))
            except json.JSONDecodeError:
                raise ServiceError("error", err.decode(errors="replace")) from None
        raise ServiceError("timeout", f"no reply to {name} within {timeout_s or self.timeout_s} s")

    def _call(self, name: str, req: BaseModel | None, model: type[Any]) -> Any:
        raw = self.call_raw(name, req.model_dump_json().encode() if req is not None else b"{}")
        return model.model_validate_json(raw)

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
        """``recover`` and follow its operation to the final update."""
        return self._follow(self.recover, on_progress, timeout_s)

    def _follow(
        self,
        start: Callable[[], api.ExecuteResponse],
        on_progress: Callable[[api.OperationUpdate], None] | None,
        timeout_s: float,
    ) -> tuple[api.ExecuteResponse, api.OperationUpdate | None]:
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
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                try:
                    u = updates.get(timeout=0.5)
                except queue.Empty:
                    continue
                if u.operation_id != resp.operation_id:
                    continue
                if on_progress is not None:
                    on_progress(u)
                if u.phase == "final":
                    return resp, u
            raise ServiceError("timeout", f"operation {resp.operation_id} did not finish")
        finally:
            sub.undeclare()  # type: ignore[no-untyped-call]
