"""The zenoh interface's payloads: JSON validated by pydantic.

What a payload must be (:func:`parse_payload`, in this order; each failure is a
:class:`PayloadError` carrying the :class:`ErrorReply`, and nothing else is ever raised):

1. at most :data:`MAX_PAYLOAD_BYTES` bytes (``payload_too_large``), checked before anything
   is decoded; an empty payload is the empty object ``{}``;
2. UTF-8 (``malformed_json``, naming the first bad byte);
3. nested at most :data:`MAX_JSON_DEPTH` arrays/objects deep (``malformed_json``), counted
   by a linear scan before the decoder runs, so that no depth can reach the recursion limit;
4. one JSON object, with no duplicate keys at any level (two parsers of the same bytes must
   not see different requests), no ``NaN``/``Infinity`` literals (``malformed_json``);
5. the model (``invalid_request``): no extra fields, no NaN/inf (``1e999`` decodes to inf and
   is refused here), and strict types: a number is a JSON number, never a string (``"700"``),
   a bool is ``true``/``false``, never ``"yes"`` or ``1``, and a bool is not a number. An
   integer is accepted where a float is expected (JSON has one number type).

Error messages are ASCII and at most :data:`MAX_MESSAGE_CHARS` characters: a hostile key is
never echoed back whole. Units are in the field names (patient frame, mm; joints in rad).
``saroa schema`` prints the JSON Schemas, every field documented.
"""

from __future__ import annotations

import json
import re
from typing import Annotated, Any, Literal, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    model_validator,
)

MAX_PAYLOAD_BYTES = 64 * 1024
"""The largest request payload, bytes."""

MAX_JSON_DEPTH = 32
"""The deepest nesting of arrays and objects a payload may have (the top object is level 1;
the deepest valid request, an inline execute's start tip, is level 4)."""

MAX_MESSAGE_CHARS = 500
"""The longest :attr:`ErrorReply.message` that :func:`parse_payload` produces."""

SEED_MAX = 65535
"""The largest roadmap seed a request may name (seeds are 0..SEED_MAX). Each distinct seed is
its own roadmap (a build of 0.1-0.5 s, about 0.5 MB); the planning process keeps the most
recently used few (``service.planning_job.ROADMAP_CACHE_SIZE``) per scene."""

ID_PATTERN = r"^[A-Za-z0-9_.-]+$"
"""What a plan or operation id looks like (the service makes 12 hex digits, or
``realign-`` and 8)."""

StrictFinite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
"""A finite JSON number in a request (an integer is accepted; a string or a bool is not)."""
Point3 = tuple[StrictFinite, StrictFinite, StrictFinite]
Joints5 = tuple[StrictFinite, StrictFinite, StrictFinite, StrictFinite, StrictFinite]
Finite = Annotated[float, Field(allow_inf_nan=False)]
"""A finite number in what the service sends (it may build it from numpy scalars)."""
StrictBool = Annotated[bool, Field(strict=True)]
Id = Annotated[str, Field(strict=True, min_length=1, max_length=64, pattern=ID_PATTERN)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class TipTarget(_Strict):
    """A tip position, mm, patient frame."""

    tip_mm: Point3 = Field(
        description="forceps tip (x, y, z), mm, patient frame (z up, the cavity below the port)"
    )


class JointTarget(_Strict):
    """A joint configuration; q4 and q5 must satisfy the pivot constraint within tolerance."""

    joints_rad: Joints5 = Field(description="joint angles (q1, q2, q3, q4, q5), rad")


def _target_kind(value: Any) -> str | None:
    """Which target a value is: by its key (``tip_mm`` first), so that an error names the
    field of the target that was meant, not of both."""
    if isinstance(value, TipTarget):
        return "tip"
    if isinstance(value, JointTarget):
        return "joints"
    if isinstance(value, dict):
        if "tip_mm" in value:
            return "tip"
        if "joints_rad" in value:
            return "joints"
    return None


Target = Annotated[
    Annotated[TipTarget, Tag("tip")] | Annotated[JointTarget, Tag("joints")],
    Discriminator(
        _target_kind,
        custom_error_type="invalid_target",
        custom_error_message='a target is {"tip_mm": [x, y, z]} or {"joints_rad": [q1, ..., q5]}',
    ),
]
"""A tip position or a joint configuration (errors are located as ``goal.tip.tip_mm.0`` or
``goal.joints.joints_rad.0``)."""


class PlanRequest(_Strict):
    """Plan (and, through ``execute``, run) a move of the forceps tip.

    ``start`` defaults to the measured state. ``plan_only`` on an inline execute request
    plans and times without moving (as MoveIt's ``plan_only``). ``include_trajectory``: the
    reply carries the timed trajectory (``PlanResponse.trajectory``), what will be executed.
    """

    scene: Annotated[
        str, Field(strict=True, min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.-]+$")
    ] = Field("bladder", description="scene name: bladder, cholecystectomy, or a configured one")
    start: Target | None = Field(
        None, description="where the move starts; null: the arm's measured state (the usual)"
    )
    goal: Target = Field(description="where the move ends: a tip position or joint angles")
    planner: Literal["joint", "position"] = Field(
        "joint", description="joint: the paper's joint-space planner; position: its baseline"
    )
    seed: Annotated[int, Field(strict=True, ge=0, le=SEED_MAX)] = Field(
        0,
        description=f"roadmap sampling seed, 0..{SEED_MAX}; each distinct seed builds its own "
        "roadmap (the planning process caches the most recent few)",
    )
    velocity_scaling: Annotated[float, Field(strict=True, gt=0.0, le=1.0, allow_inf_nan=False)] = (
        Field(1.0, description="fraction of the joint velocity limits, (0, 1]")
    )
    acceleration_scaling: Annotated[
        float, Field(strict=True, gt=0.0, le=1.0, allow_inf_nan=False)
    ] = Field(1.0, description="fraction of the joint acceleration limits, (0, 1]")
    plan_only: StrictBool = Field(
        False, description="on an inline execute: plan and time, do not move"
    )
    include_trajectory: StrictBool = Field(
        False,
        description="also return the timed trajectory (planning.timing.trajectory_json): "
        "the samples at the control period and the limits they were verified against",
    )


class PathSample(_Strict):
    """One waypoint of a planned path."""

    joints_rad: tuple[Finite, Finite, Finite, Finite, Finite] = Field(
        description="joint angles (q1..q5), rad"
    )
    tip_mm: tuple[Finite, Finite, Finite] = Field(description="forceps tip, mm, patient frame")


class PlanResponse(_Strict):
    """The answer to ``plan``: a status, a reason and (on success) the plan's summary."""

    status: str = Field(description="success, or why not (the planner's status)")
    reason: str = Field(description="what happened, naming the quantity, value and limit")
    plan_id: str | None = Field(None, description="the stored plan's id, for execute")
    planner: str = Field(description="joint or position")
    scene: str = Field(description="the scene planned in")
    planning_time_s: Finite = Field(description="wall-clock planning and timing time, s")
    duration_s: Finite | None = Field(None, description="the trajectory's duration, s")
    n_setpoints: int | None = Field(None, description="setpoints at the control rate")
    metrics: dict[str, Any] | None = Field(
        None, description="path metrics (psi, joint ranges, clearances; degrees, mm)"
    )
    path: list[PathSample] = Field(default_factory=list, description="the planned waypoints")
    trajectory: dict[str, Any] | None = Field(
        None,
        description="on request (include_trajectory): planning.timing.trajectory_json, the "
        "samples at the control period and the limits they were verified against",
    )


class ExecuteRequest(_Strict):
    """Execute a stored plan by id, or plan inline; exactly one of the two."""

    plan_id: Id | None = Field(None, description="a stored plan's id (from plan)")
    plan: PlanRequest | None = Field(None, description="or plan inline, then execute")
    preempt: StrictBool = Field(
        False, description="stop a running operation (controlled) and start this one"
    )

    @model_validator(mode="after")
    def _one(self) -> ExecuteRequest:
        if (self.plan_id is None) == (self.plan is None):
            raise ValueError("give exactly one of plan_id and plan")
        return self


class ExecuteResponse(_Strict):
    """``accepted`` at once with an operation id, or rejected with a reason."""

    accepted: bool = Field(description="true: the operation started; follow operation/<id>")
    operation_id: str | None = Field(None, description="the new operation's id, if accepted")
    reason: str = Field(description="why accepted or rejected, and what to do next")
    plan: PlanResponse | None = Field(None, description="the plan executed (inline or stored)")


class CommandRequest(_Strict):
    """Body of ``cancel``, ``pause``, ``resume``, ``estop``, ``enable``, ``disable``,
    ``reset``, ``recover`` (which answers with an :class:`ExecuteResponse`) and ``state``.
    An empty payload is this with no id."""

    operation_id: Id | None = Field(
        None,
        description="the operation this command is meant for (cancel, pause, resume): "
        "absent or null means the current operation; an id that is not the current "
        "operation's answers not_found and changes nothing. The other commands ignore it; "
        "estop is never refused, whatever its body",
    )


class CommandResponse(_Strict):
    """Result of a command: ``ok``, a reason, and the operating state afterwards."""

    ok: bool = Field(description="true: done (or, for a stop, commanded)")
    reason: str = Field(description="what happened, or why not and what to do next")
    operating_state: str = Field(description="the operating state after the command")


class SafetyEventMsg(_Strict):
    """A safety trip or warning, as published on ``safety``."""

    check: str = Field(description="the check that fired (e.g. pivot_error, clearance)")
    severity: str = Field(description="trip or warning")
    value: Finite | None = Field(description="the measured quantity, in the check's unit")
    limit: Finite | None = Field(description="the limit it crossed, same unit")
    t_s: Finite = Field(description="when, s, on the service's monotonic clock")
    joint: str | None = Field(None, description="the joint concerned, if any (q1..q5)")
    surface: str | None = Field(None, description="the scene surface concerned, if any")
    reason: str = Field(description="one line naming the quantity, the value and the limit")


UpdatePhase = Literal["accepted", "progress", "paused", "resumed", "final"]
"""Where an operation is, in its ``operation/<id>`` updates."""


class OperationUpdate(_Strict):
    """Published on ``operation/<id>``: progress, then the final result."""

    operation_id: str = Field(description="the operation's id")
    phase: UpdatePhase = Field(description="accepted, progress, paused, resumed, final")
    progress: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = Field(
        description="fraction of the trajectory's time done, 0..1"
    )
    t_s: Finite = Field(description="seconds since the operation started")
    result: Literal["succeeded", "cancelled", "stopped_by_safety", "failed"] | None = Field(
        None, description="on the final update: how it ended"
    )
    reason: str = Field("", description="why (on paused, resumed and final)")
    safety_event: SafetyEventMsg | None = Field(
        None, description="the trip that stopped it, if any"
    )
    metrics: dict[str, Any] | None = Field(
        None, description="on the final update: the execution's summary"
    )


class StateSnapshot(_Strict):
    """The answer to ``state``."""

    operating_state: Literal["DISABLED", "ENABLED", "BUSY", "PAUSED", "FAULT"] = Field(
        description="CRTK-style operating state"
    )
    reason: str = Field(description="why it is in that state, and the next command")
    t_s: Finite = Field(description="when, s, on the service's monotonic clock")
    measured_joints_rad: list[Finite | None] = Field(
        description="measured q1..q5, rad (null: no valid sample)"
    )
    setpoint_joints_rad: list[Finite] | None = Field(
        description="the last setpoint q1..q5, rad, if any"
    )
    operation_id: str | None = Field(description="the open operation, if any")
    fault_latched: bool = Field(description="the safety monitor is latched (send reset)")
    last_safety_event: SafetyEventMsg | None = Field(
        None,
        description="the root cause of the current fault (kept until it is cleared), else the "
        "latest trip",
    )
    tip_mm: list[Finite] | None = Field(
        None, description="the measured forceps tip (x, y, z), mm, patient frame"
    )
    pivot_error_mm: Finite | None = Field(
        None, description="the measured distance from the trocar port to the forceps axis, mm"
    )
    nearest_surface: str | None = Field(
        None, description="the organ (or the cavity wall) nearest to the tip and shaft"
    )
    nearest_surface_mm: Finite | None = Field(
        None, description="its clearance, mm (negative: inside)"
    )
    scene: str | None = Field(None, description="the scene the arm is docked for")
    port_mm: list[Finite] | None = Field(
        None, description="the trocar port of that scene, mm, patient frame"
    )
    realtime: dict[str, Any] | None = Field(
        None,
        description="the control process's real-time policy in force (SCHED_FIFO or the "
        "documented fallback, with the reason)",
    )
    last_final: OperationUpdate | None = Field(
        None,
        description="the final update of the most recent operation, as the service published "
        "it: a follower believes a final on operation/<id> only if it matches this (anyone "
        "who may publish there could forge one)",
    )


class CartesianMsg(_Strict):
    """``measured_cp`` / ``setpoint_cp`` (CRTK names): the forceps tip and its axis."""

    t_s: Finite = Field(description="when, s, on the service's monotonic clock")
    tip_mm: tuple[Finite, Finite, Finite] = Field(description="forceps tip, mm, patient frame")
    direction: tuple[Finite, Finite, Finite] = Field(
        description="unit forceps axis, wrist -> tip, patient frame"
    )
    pivot_error_mm: Finite = Field(description="distance from the port to the axis, mm")
    frame: Literal["patient"] = Field("patient", description="the frame of both vectors")


class JointStateMsg(_Strict):
    """``measured_js`` / ``setpoint_js`` (named as in CRTK)."""

    t_s: Finite = Field(description="when, s, on the service's monotonic clock")
    name: tuple[str, str, str, str, str] = Field(
        ("q1", "q2", "q3", "q4", "q5"), description="joint names"
    )
    position_rad: list[Finite | None] = Field(description="positions, rad (null: no sample)")
    velocity_rad_s: list[Finite | None] | None = Field(
        None, description="velocities, rad/s, if known"
    )


ErrorKind = Literal[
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
"""The kinds of :class:`ErrorReply`."""


class ErrorReply(_Strict):
    """A structured error: what was wrong with the request, never silence."""

    error: ErrorKind = Field(description="the kind of error (stable names, for programs)")
    message: str = Field(description="one line for people: what was wrong and what to do")


class PayloadError(ValueError):
    """A request payload that cannot be accepted; carries the :class:`ErrorReply`."""

    def __init__(self, reply: ErrorReply) -> None:
        super().__init__(reply.message)
        self.reply = reply


M = TypeVar("M", bound=BaseModel)

_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"')
"""A JSON string literal (escapes included), to blank out before counting brackets."""


def _refuse(error: ErrorKind, message: str) -> PayloadError:
    text = message.encode("ascii", "backslashreplace").decode("ascii")
    if len(text) > MAX_MESSAGE_CHARS:
        text = text[: MAX_MESSAGE_CHARS - 3] + "..."
    return PayloadError(ErrorReply(error=error, message=text))


def _excerpt(text: str, n: int = 80) -> str:
    return text if len(text) <= n else text[: n - 3] + "..."


def json_depth(raw: bytes) -> int:
    """The deepest nesting of arrays/objects in ``raw`` (brackets inside strings do not count;
    an unterminated string counts what follows it). Linear time, no recursion."""
    if raw.count(b"[") + raw.count(b"{") <= MAX_JSON_DEPTH:
        return raw.count(b"[") + raw.count(b"{")  # an upper bound, and within the limit
    depth = deepest = 0
    for m in re.finditer(rb"[\[\]{}]", _STRING.sub(b'""', raw)):
        if m.group() in (b"[", b"{"):
            depth += 1
            deepest = max(deepest, depth)
        else:
            depth -= 1
    return deepest


def _object_no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise ValueError(f"duplicate key {_excerpt(key)!r}")
        out[key] = value
    return out


def parse_payload(raw: bytes, model: type[M]) -> M:
    """Bound, decode and validate a payload (see the module's docstring for the rules);
    raises :class:`PayloadError` with a reply, and nothing else."""
    if len(raw) > MAX_PAYLOAD_BYTES:
        raise _refuse(
            "payload_too_large", f"payload {len(raw)} bytes > limit {MAX_PAYLOAD_BYTES} bytes"
        )
    if not raw:
        raw = b"{}"
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise _refuse(
            "malformed_json", f"payload is not UTF-8 at byte {exc.start}: {exc.reason}"
        ) from None
    depth = json_depth(raw)
    if depth > MAX_JSON_DEPTH:
        raise _refuse(
            "malformed_json", f"JSON nested deeper than {MAX_JSON_DEPTH} levels ({depth})"
        )
    try:
        data = json.loads(
            text, parse_constant=_reject_constant, object_pairs_hook=_object_no_duplicates
        )
    except (ValueError, RecursionError) as exc:  # JSONDecodeError is a ValueError
        raise _refuse("malformed_json", f"malformed JSON: {exc}") from None
    if not isinstance(data, dict):
        raise _refuse("malformed_json", "payload must be a JSON object")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = _excerpt(".".join(str(p) for p in first["loc"]) or "payload")
        raise _refuse(
            "invalid_request",
            f"{model.__name__}: {where}: {first['msg']} ({exc.error_count()} errors)",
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
    "CartesianMsg": CartesianMsg,
    "SafetyEventMsg": SafetyEventMsg,
    "ErrorReply": ErrorReply,
}


def json_schemas() -> dict[str, Any]:
    """Every payload's JSON Schema, keyed by model name."""
    return {name: m.model_json_schema() for name, m in SCHEMAS.items()}
