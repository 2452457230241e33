"""The zenoh interface's payloads: JSON validated by pydantic.

Every model forbids extra fields and NaN/inf; payloads larger than
:data:`MAX_PAYLOAD_BYTES` are refused before parsing. Units are in the field names
(patient frame, mm; joints in rad). ``saroa schema`` prints the JSON Schemas.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

MAX_PAYLOAD_BYTES = 64 * 1024

Finite = Annotated[float, Field(allow_inf_nan=False)]
Point3 = tuple[Finite, Finite, Finite]
Joints5 = tuple[Finite, Finite, Finite, Finite, Finite]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TipTarget(_Strict):
    """A tip position, mm, patient frame."""

    tip_mm: Point3


class JointTarget(_Strict):
    """A joint configuration; q4 and q5 must satisfy the pivot constraint within tolerance."""

    joints_rad: Joints5


Target = TipTarget | JointTarget


class PlanRequest(_Strict):
    """Plan (and, through ``execute``, run) a move of the forceps tip.

    ``start`` defaults to the measured state. ``plan_only`` on an inline execute request
    plans and times without moving (as MoveIt's ``plan_only``). ``include_trajectory``: the
    reply carries the timed trajectory (``PlanResponse.trajectory``), what will be executed.
    """

    scene: Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")] = (
        "bladder"
    )
    start: Target | None = None
    goal: Target
    planner: Literal["joint", "position"] = "joint"
    seed: Annotated[int, Field(ge=0, le=2**31 - 1)] = 0
    velocity_scaling: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 1.0
    acceleration_scaling: Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False)] = 1.0
    plan_only: bool = False
    include_trajectory: bool = False


class PathSample(_Strict):
    """One waypoint of a planned path."""

    joints_rad: Joints5
    tip_mm: Point3


class PlanResponse(_Strict):
    """The answer to ``plan``: a status, a reason and (on success) the plan's summary."""

    status: str
    reason: str
    plan_id: str | None = None
    planner: str
    scene: str
    planning_time_s: Finite
    duration_s: Finite | None = None
    n_setpoints: int | None = None
    metrics: dict[str, Any] | None = None
    path: list[PathSample] = Field(default_factory=list)
    trajectory: dict[str, Any] | None = Field(
        None,
        description="on request (include_trajectory): planning.timing.trajectory_json, the "
        "samples at the control period and the limits they were verified against",
    )


class ExecuteRequest(_Strict):
    """Execute a stored plan by id, or plan inline; exactly one of the two."""

    plan_id: Annotated[str, Field(max_length=64)] | None = None
    plan: PlanRequest | None = None
    preempt: bool = Field(
        False, description="stop a running operation (controlled) and start this one"
    )

    @model_validator(mode="after")
    def _one(self) -> ExecuteRequest:
        if (self.plan_id is None) == (self.plan is None):
            raise ValueError("give exactly one of plan_id and plan")
        return self


class ExecuteResponse(_Strict):
    """``accepted`` at once with an operation id, or rejected with a reason."""

    accepted: bool
    operation_id: str | None = None
    reason: str
    plan: PlanResponse | None = None


class CommandRequest(_Strict):
    """Body of ``cancel``, ``estop``, ``enable``, ``disable``, ``reset``, ``recover`` (which
    answers with an :class:`ExecuteResponse`) and ``state``."""

    operation_id: Annotated[str, Field(max_length=64)] | None = None


class CommandResponse(_Strict):
    """Result of a command: ``ok``, a reason, and the operating state afterwards."""

    ok: bool
    reason: str
    operating_state: str


class SafetyEventMsg(_Strict):
    """A safety trip or warning, as published on ``safety``."""

    check: str
    severity: str
    value: Finite | None
    limit: Finite | None
    t_s: Finite
    joint: str | None = None
    surface: str | None = None
    reason: str


UpdatePhase = Literal["accepted", "progress", "paused", "resumed", "final"]
"""Where an operation is, in its ``operation/<id>`` updates."""


class OperationUpdate(_Strict):
    """Published on ``operation/<id>``: progress, then the final result."""

    operation_id: str
    phase: UpdatePhase
    progress: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)]
    t_s: Finite
    result: Literal["succeeded", "cancelled", "stopped_by_safety", "failed"] | None = None
    reason: str = ""
    safety_event: SafetyEventMsg | None = None
    metrics: dict[str, Any] | None = None


class StateSnapshot(_Strict):
    """The answer to ``state``."""

    operating_state: Literal["DISABLED", "ENABLED", "BUSY", "PAUSED", "FAULT"]
    reason: str
    t_s: Finite
    measured_joints_rad: list[Finite | None]
    setpoint_joints_rad: list[Finite] | None
    operation_id: str | None
    fault_latched: bool
    last_safety_event: SafetyEventMsg | None = None


class JointStateMsg(_Strict):
    """``measured_js`` / ``setpoint_js`` (named as in CRTK)."""

    t_s: Finite
    name: tuple[str, str, str, str, str] = ("q1", "q2", "q3", "q4", "q5")
    position_rad: list[Finite | None]
    velocity_rad_s: list[Finite | None] | None = None


class ErrorReply(_Strict):
    """A structured error: what was wrong with the request, never silence."""

    error: Literal[
        "payload_too_large",
        "malformed_json",
        "invalid_request",
        "unknown_scene",
        "unreachable",
        "busy",
        "faulted",
        "state_stale",
        "not_found",
        "internal",
    ]
    message: str


class PayloadError(ValueError):
    """A request payload that cannot be accepted; carries the :class:`ErrorReply`."""

    def __init__(self, reply: ErrorReply) -> None:
        super().__init__(reply.message)
        self.reply = reply


M = TypeVar("M", bound=BaseModel)


def parse_payload(raw: bytes, model: type[M]) -> M:
    """Bound, decode and validate a payload; raises :class:`PayloadError` with a reply."""
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise PayloadError(
            ErrorReply(
                error="payload_too_large",
                message=f"payload {len(raw)} bytes > limit {MAX_PAYLOAD_BYTES} bytes",
            )
        )
    text = raw.decode("utf-8", errors="replace") if raw else "{}"
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except (json.JSONDecodeError, ValueError) as exc:
        raise PayloadError(
            ErrorReply(error="malformed_json", message=f"malformed JSON: {exc}")
        ) from None
    if not isinstance(data, dict):
        raise PayloadError(
            ErrorReply(error="malformed_json", message="payload must be a JSON object")
        )
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "payload"
        raise PayloadError(
            ErrorReply(
                error="invalid_request",
                message=f"{model.__name__}: {where}: {first['msg']} ({exc.error_count()} errors)",
            )
        ) from None


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not allowed")


SCHEMAS: dict[str, type[BaseModel]] = {
    "PlanRequest": PlanRequest,
    "PlanResponse": PlanResponse,
    "ExecuteRequest": ExecuteRequest,
    "ExecuteResponse": ExecuteResponse,
    "CommandRequest": CommandRequest,
    "CommandResponse": CommandResponse,
    "OperationUpdate": OperationUpdate,
    "StateSnapshot": StateSnapshot,
    "JointStateMsg": JointStateMsg,
    "SafetyEventMsg": SafetyEventMsg,
    "ErrorReply": ErrorReply,
}


def json_schemas() -> dict[str, Any]:
    """Every payload's JSON Schema, keyed by model name."""
    return {name: m.model_json_schema() for name, m in SCHEMAS.items()}
