"""The service's operation lifecycle: one pure transition table, ``step(life, event, now_s)``.

Everything that changes what the service will do next goes through :func:`step`: the
operating state (DISABLED, ENABLED, BUSY, PAUSED, FAULT), the arm's command state, and the
one operation that may be open. ``step`` reads no clock, opens no socket and touches no file;
it returns the new :class:`Life` and the :class:`Effect` values the service's edge carries
out (a reply, a journal record, a publication, a command to the control process, a job for
the preparing worker). One thread applies the events in order (``service.server``); zenoh
callbacks, the preparing worker and the control process only turn what happened into events.

The table (:data:`RULES`) has one row per rule, in the style of :data:`drivers.cia402.
TRANSITIONS`: the event it answers, the arm and operation phases it applies in, an optional
guard, and what it does. The first row that matches wins; a request that matches no row is
refused by :func:`_refuse`, naming the state and the next command. ``saroa lifecycle`` is not
a command: the README prints the table with :func:`table_markdown`.

Two parts of the state, orthogonal:

* :class:`Arm`: the drives and the monitor as the service knows them (DISABLED, ENABLING,
  ENABLED, RESETTING, DISABLING, FAULT). FAULT is latched: the monitor tripped, an emergency
  stop was sent, or the journal failed; only ``reset`` or ``recover`` leave it, and only when
  the control process confirms.
* :class:`Op`: the open operation, if any, and its :class:`OpPhase` (PREPARING: planned,
  timed and preflighted off this thread; STARTING: the control process was asked to start
  its segment; RUNNING; STOPPING; PAUSING; PAUSED; RESUMING).

Guarantees (tested by stepping, and by a hypothesis property over random event sequences):

* **No segment starts unless the state allows it.** :class:`StartSegment` is emitted only
  with the arm ENABLED (a realignment: FAULT with no emergency stop after its request) and
  never after an emergency stop that this table has seen since the request was made.
* **The emergency stop is never refused.** :class:`EstopRequest` matches every state; it
  emits :class:`QuickStop` first, latches FAULT, and any open operation ends without another
  segment. (The edge also commands the quick stop *before* it parses the message: the event
  here records it and answers.)
* **Every accepted operation gets exactly one final** (:class:`OperationFinal`), and an
  operation that was never accepted gets none: its request gets a rejection instead.
* Operation ids are honoured: ``cancel``, ``pause`` and ``resume`` with another operation's
  id answer ``not_found`` and change nothing; no id means the open operation.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Literal

# --------------------------------------------------------------------------- states


class OperatingState(enum.Enum):
    """CRTK-style operating state, as published on ``operating_state`` and in ``state``."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    BUSY = "BUSY"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


class Arm(enum.Enum):
    """The drives and the safety monitor, as the service knows them."""

    DISABLED = "disabled"
    ENABLING = "enabling"
    ENABLED = "enabled"
    RESETTING = "resetting"
    DISABLING = "disabling"
    FAULT = "fault"


class OpPhase(enum.Enum):
    """Where the open operation is."""

    PREPARING = "preparing"
    """Accepted for preparation: planned, timed, preflighted by the preparing worker."""
    STARTING = "starting"
    """The control process was asked to start the segment; no answer yet."""
    RUNNING = "running"
    STOPPING = "stopping"
    """A controlled stop (cancel, preempt) or a quick stop was commanded; the segment's end
    is awaited."""
    PAUSING = "pausing"
    PAUSED = "paused"
    """Holding on the path under the idle monitor; resume or cancel."""
    RESUMING = "resuming"
    """The rest of the path is being re-timed (or its segment started)."""


class OpKind(enum.Enum):
    MOVE = "move"
    """A planned trajectory (execute, move_*, insert, home)."""
    REALIGN = "realign"
    """``recover``: the short move back onto the pivot constraint, under its own monitor."""
    SERVO = "servo"
    """``servo_cr``: a stream of small tip increments executed at once, with a deadman."""


Outcome = Literal["succeeded", "cancelled", "stopped_by_safety", "failed", "paused"]
FinalResult = Literal["succeeded", "cancelled", "stopped_by_safety", "failed"]


@dataclass(frozen=True)
class Waiting:
    """A request whose reply waits for the control process's answer (``call``)."""

    rid: int
    call: str


@dataclass(frozen=True)
class PendingExecute:
    """A preempting ``execute``: prepared once the running operation has stopped."""

    rid: int
    op_id: str


@dataclass(frozen=True)
class Op:
    """The open operation."""

    op_id: str
    kind: OpKind
    phase: OpPhase
    rid: int | None
    """The ``execute``/``recover``/``resume`` request awaiting its answer, if any."""
    accepted: bool = False
    """Answered accepted: a final is owed."""
    segment: int = 1
    estops_at_request: int = 0
    """:attr:`Life.estops` when the request came: a later estop forbids its start."""
    waiting: tuple[Waiting, ...] = ()
    cancel_reason: str | None = None
    """A cancel (or estop) that came while the control process could not take it yet."""
    end: tuple[FinalResult, str] | None = None
    """The outcome the final must carry, whatever the segment reports (estop: cancelled)."""
    preempt: PendingExecute | None = None
    duration_s: float = 0.0
    """The duration of the segment prepared last (for the journal), s."""


@dataclass(frozen=True)
class Life:
    """The whole lifecycle state."""

    arm: Arm = Arm.DISABLED
    reason: str = "service started: drives disabled; send enable, then reset"
    op: Op | None = None
    estops: int = 0
    """Emergency stops seen so far (a generation count)."""
    estop_latched: bool = False
    journal_ok: bool = True
    pending: tuple[Waiting, ...] = ()
    """Requests waiting for an arm command's answer (enable, disable, reset)."""
    journal_probe_s: float = -math.inf
    """When a reset last re-tried the journal (``_journal_back``)."""
    final_after_reset: OperationFinal | None = None
    """A recover's final, sent once the reset that ends it (``end_realign``) answers, so
    that it reports the state the recover left the arm in."""

    @property
    def operating_state(self) -> OperatingState:
        """The published state: FAULT and DISABLED first, then the operation's phase."""
        if self.arm is Arm.FAULT:
            return OperatingState.FAULT
        if self.arm in (Arm.DISABLED, Arm.ENABLING):
            return OperatingState.DISABLED
        if self.arm in (Arm.RESETTING, Arm.DISABLING):
            # a reset (also the one that ends a recover) or a disable in progress: motions
            # are answered busy meanwhile, so the state says so
            return OperatingState.BUSY
        op = self.op
        if op is None or op.phase is OpPhase.PREPARING:
            return OperatingState.ENABLED
        if op.phase in (OpPhase.PAUSED, OpPhase.RESUMING):
            return OperatingState.PAUSED
        return OperatingState.BUSY


# --------------------------------------------------------------------------- events


@dataclass(frozen=True)
class Event:
    """Something that happened; ``rid`` names the request to answer, if any."""


@dataclass(frozen=True)
class EnableRequest(Event):
    rid: int


@dataclass(frozen=True)
class DisableRequest(Event):
    rid: int


@dataclass(frozen=True)
class ResetRequest(Event):
    rid: int


@dataclass(frozen=True)
class ExecuteRequest(Event):
    """``execute`` (a plan id or an inline plan); ``op_id`` is chosen by the edge."""

    rid: int
    op_id: str
    preempt: bool = False


@dataclass(frozen=True)
class RecoverRequest(Event):
    rid: int
    op_id: str


@dataclass(frozen=True)
class CancelRequest(Event):
    rid: int
    op_id: str | None = None


@dataclass(frozen=True)
class PauseRequest(Event):
    rid: int
    op_id: str | None = None


@dataclass(frozen=True)
class ResumeRequest(Event):
    rid: int
    op_id: str | None = None


@dataclass(frozen=True)
class HoldRequest(Event):
    """CRTK ``hold``: stop any motion along its path (controlled) and hold."""

    rid: int


@dataclass(frozen=True)
class ServoRequest(Event):
    """``servo_cr``: one tip increment; ``op_id`` names the servo operation it would open."""

    rid: int
    op_id: str


@dataclass(frozen=True)
class EstopRequest(Event):
    """Any message on ``estop`` (query: ``rid``; put: None); ``note`` says what of its body
    was ignored."""

    rid: int | None = None
    note: str = ""


@dataclass(frozen=True)
class Prepared(Event):
    """The preparing worker's answer for an operation's first segment (or a resume's)."""

    op_id: str
    ok: bool
    reason: str
    error: str | None = None
    """An error code for a refusal (``invalid_request``, ``state_stale``, ...), None for an
    ordinary rejection (``accepted: false`` with the reason)."""
    at_goal: bool = False
    """A resume with nothing left to move (the arm is at the goal)."""
    duration_s: float = 0.0


@dataclass(frozen=True)
class ControlDone(Event):
    """The control process answered ``call`` (enable, disable, reset, start, pause, cancel)."""

    call: str
    ok: bool
    reason: str
    op_id: str | None = None
    latched: bool = False
    """After enable/reset: the monitor is (still) latched."""


@dataclass(frozen=True)
class SegmentEnded(Event):
    op_id: str
    outcome: Outcome
    reason: str


@dataclass(frozen=True)
class Tripped(Event):
    """The monitor tripped while no segment streamed (holding, or paused)."""

    reason: str


@dataclass(frozen=True)
class JournalFailed(Event):
    reason: str
    failed_at_s: float | None = None
    """When the write failed (the lifecycle's clock); a failure from before the last
    reset's probe is moot (it was queued behind the reset that freed the journal)."""


@dataclass(frozen=True)
class ControlLost(Event):
    reason: str


# --------------------------------------------------------------------------- effects


@dataclass(frozen=True)
class Effect:
    """Something for the edge to do."""


@dataclass(frozen=True)
class Reply(Effect):
    """Answer request ``rid``. ``error`` set: an error reply (``reply_err``) with that code;
    else a result: ``ok`` (a command) or ``accepted`` (an execution), with ``reason``."""

    rid: int
    ok: bool
    reason: str
    error: str | None = None
    op_id: str | None = None
    kind: Literal["command", "execute"] = "command"


@dataclass(frozen=True)
class Journal(Effect):
    record_type: str
    fields: tuple[tuple[str, object], ...] = ()


@dataclass(frozen=True)
class PublishState(Effect):
    state: OperatingState
    reason: str


@dataclass(frozen=True)
class PublishUpdate(Effect):
    """``operation/<id>``: accepted, paused or resumed (the final is :class:`OperationFinal`)."""

    op_id: str
    phase: Literal["accepted", "paused", "resumed"]
    reason: str = ""


@dataclass(frozen=True)
class OperationFinal(Effect):
    """The operation ended: journal its result, publish its final update, close its
    recording. Exactly once per accepted operation."""

    op_id: str
    kind: OpKind
    result: FinalResult
    reason: str


@dataclass(frozen=True)
class OperationRejected(Effect):
    """An operation that was never accepted: journal the rejection, drop what was prepared."""

    op_id: str
    reason: str


@dataclass(frozen=True)
class QuickStop(Effect):
    reason: str


@dataclass(frozen=True)
class Control(Effect):
    """A command to the control process; its answer comes back as :class:`ControlDone`.
    ``call``: enable, disable, reset, start (the operation's prepared segment), pause,
    cancel, end_realign (the normal monitor back, reset if aligned)."""

    call: str
    op_id: str | None = None
    segment: int = 0
    reason: str = ""


@dataclass(frozen=True)
class ServoStep(Effect):
    """Send the servo increment of request ``rid`` to the running servo ``op_id`` and
    answer it (quick: inverse kinematics and a clearance check, then a datagram)."""

    rid: int
    op_id: str


@dataclass(frozen=True)
class Prepare(Effect):
    """A job for the preparing worker; its answer comes back as :class:`Prepared`.
    ``what``: execute (plan, time, preflight the request ``rid`` carried), recover (plan
    and preflight the realignment), resume (re-time the rest of the path)."""

    what: Literal["execute", "recover", "resume", "servo"]
    op_id: str
    rid: int
    segment: int = 1


# --------------------------------------------------------------------------- the table

Action = Callable[[Life, Event, float], tuple[Life, tuple[Effect, ...]]]
Guard = Callable[[Life, Event], bool]

ANY_ARM: frozenset[Arm] = frozenset(Arm)
NO_OP = "no operation"


@dataclass(frozen=True)
class Rule:
    """One row: ``event`` in arm states ``arm`` and operation phases ``op`` (a phase, or
    :data:`NO_OP`), if ``guard``, does ``action``."""

    number: int
    event: type[Event]
    arm: frozenset[Arm]
    op: frozenset[OpPhase | str]
    action: Action
    doc: str
    guard: Guard | None = None
    guard_doc: str = ""


def _phases(*p: OpPhase | str) -> frozenset[OpPhase | str]:
    return frozenset(p)


ANY_OP = _phases(NO_OP, *OpPhase)
MOVING = _phases(OpPhase.STARTING, OpPhase.RUNNING, OpPhase.STOPPING, OpPhase.PAUSING)
HOLDING_ARM = frozenset({Arm.ENABLED, Arm.FAULT})


def _fields(**kw: object) -> tuple[tuple[str, object], ...]:
    return tuple(kw.items())


def _set(life: Life, **changes: object) -> tuple[Life, tuple[Effect, ...]]:
    """``life`` with ``changes``; a :class:`PublishState` when the published state or its
    reason changed (and a ``state_transition`` record)."""
    new = replace(life, **changes)  # type: ignore[arg-type]
    return new, _state_effects(life, new)


def _state_effects(old: Life, new: Life) -> tuple[Effect, ...]:
    if old.operating_state is new.operating_state and old.reason == new.reason:
        return ()
    return (
        Journal(
            "state_transition",
            _fields(
                old=old.operating_state.value, new=new.operating_state.value, reason=new.reason
            ),
        ),
        PublishState(new.operating_state, new.reason),
    )


def _reply(
    rid: int | None,
    ok: bool,
    reason: str,
    *,
    error: str | None = None,
    op_id: str | None = None,
    kind: Literal["command", "execute"] = "command",
) -> tuple[Effect, ...]:
    if rid is None:
        return ()
    return (Reply(rid, ok, reason, error=error, op_id=op_id, kind=kind),)


def _fault_reason(why: str, next_cmd: str = "reset") -> str:
    """A FAULT reason that names the next command (once: a reason that already says what to
    send is kept as it is)."""
    if "send " in why.rsplit(";", 1)[-1] or why.rstrip().endswith(("send recover", "send reset")):
        return why
    return f"{why}; send {next_cmd}"


# ---- arm commands


def _enable(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, EnableRequest)
    new, eff = _set(
        life,
        arm=Arm.ENABLING,
        pending=(*life.pending, Waiting(ev.rid, "enable")),
        reason="enabling the drives",
    )
    return new, (*eff, Control("enable"))


def _disable(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, DisableRequest)
    new, eff = _set(
        life,
        arm=Arm.DISABLING,
        pending=(*life.pending, Waiting(ev.rid, "disable")),
        reason="disabling the drives",
    )
    return new, (*eff, Control("disable"))


def _reset(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ResetRequest)
    new, eff = _set(
        life,
        arm=Arm.RESETTING,
        pending=(*life.pending, Waiting(ev.rid, "reset")),
        reason="resetting the safety monitor",
    )
    return new, (*eff, Control("reset"))


def _arm_done(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """enable/disable/reset/end_realign answered: the arm's new state, and the answer to
    the requests that waited for it."""
    assert isinstance(ev, ControlDone)
    waiting = tuple(w for w in life.pending if w.call == ev.call)
    rest = tuple(w for w in life.pending if w.call != ev.call)
    estop_latched = life.estop_latched
    if ev.call == "disable":
        if ev.ok:
            arm, reason = Arm.DISABLED, "drives disabled; send enable, then reset"
        else:
            arm = Arm.FAULT
            reason = _fault_reason(f"disable not confirmed: {ev.reason}", "disable again, or estop")
        answer = (ev.ok, ev.reason)
    elif ev.call == "enable" and not ev.ok:
        arm = Arm.DISABLED
        reason = f"enable failed: {ev.reason}; check the drives, then send enable"
        answer = (False, reason)
    elif not ev.ok:  # reset or end_realign refused
        arm = Arm.FAULT
        reason = _fault_reason(
            f"{_CALL_NAME[ev.call]} refused: {ev.reason}", _next_after(ev.reason)
        )
        answer = (False, reason)
    elif ev.latched or (ev.call == "enable" and estop_latched):
        arm = Arm.FAULT
        cause = ev.reason if ev.latched else "emergency stop"
        reason = _fault_reason(f"enabled, holding; safety latched: {cause}")
        answer = (True, reason)
    elif not life.journal_ok:
        arm, reason = Arm.FAULT, _fault_reason("journal unavailable: free its storage")
        answer = (False, reason)
    else:
        arm = Arm.ENABLED
        reason = "enabled, holding position" if ev.call == "enable" else ev.reason
        if ev.call in ("reset", "end_realign"):
            estop_latched = False
        answer = (True, ev.reason)
    final = life.final_after_reset if ev.call == "end_realign" else None
    new, eff = _set(
        life,
        arm=arm,
        reason=reason,
        pending=rest,
        estop_latched=estop_latched,
        final_after_reset=None if ev.call == "end_realign" else life.final_after_reset,
    )
    replies = tuple(r for w in waiting for r in _reply(w.rid, answer[0], answer[1]))
    if final is not None:  # the recover's final, now that its reset answered
        if arm is not Arm.ENABLED:
            final = replace(final, reason=f"{final.reason}; then {reason}")
        return new, (*eff, *replies, final)
    return new, (*eff, *replies)


_CALL_NAME = {"reset": "reset", "end_realign": "realigned, but the reset", "enable": "enable"}


def _next_after(reason: str) -> str:
    """The command a refused reset names next: recover when the forceps axis is off the
    pivot, else reset again once the cause is gone."""
    return "recover" if "pivot" in reason else "reset once the cause is cleared"


# ---- execute / recover


def _execute(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ExecuteRequest)
    op = Op(ev.op_id, OpKind.MOVE, OpPhase.PREPARING, ev.rid, estops_at_request=life.estops)
    new, eff = _set(life, op=op)
    return new, (*eff, Prepare("execute", ev.op_id, ev.rid))


def _recover(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, RecoverRequest)
    op = Op(ev.op_id, OpKind.REALIGN, OpPhase.PREPARING, ev.rid, estops_at_request=life.estops)
    new, eff = _set(life, op=op)
    return new, (*eff, Prepare("recover", ev.op_id, ev.rid))


def _preempt(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """A preempting execute while a segment moves: controlled stop first, then prepare."""
    assert isinstance(ev, ExecuteRequest) and life.op is not None
    op = life.op
    pend = PendingExecute(ev.rid, ev.op_id)
    if op.phase is OpPhase.PAUSED:
        new, eff = _final(life, "cancelled", "preempted by a new request while paused", now_s)
        new2, eff2 = _execute(new, ev, now_s)
        return new2, (*eff, *eff2)
    if op.phase in (OpPhase.RUNNING, OpPhase.PAUSING):
        new_op = replace(op, phase=OpPhase.STOPPING, preempt=pend)
        new, eff = _set(life, op=new_op)
        return new, (*eff, Control("cancel", op.op_id, op.segment, "preempted by a new request"))
    # STOPPING already: take the preemption once it has stopped
    new, eff = _set(life, op=replace(op, preempt=pend))
    return new, eff


def _start_allowed(life: Life, op: Op) -> str | None:
    """Why the prepared segment may not start now; None if it may."""
    if life.estops != op.estops_at_request or (life.estop_latched and op.kind is OpKind.MOVE):
        return "emergency stop latched since the request; send reset (or recover)"
    if not life.journal_ok:
        return "journal unavailable: free its storage, then send reset"
    if op.cancel_reason is not None:
        return f"cancelled before it started ({op.cancel_reason})"
    if op.kind is OpKind.MOVE and life.arm is not Arm.ENABLED:
        return f"the arm is {life.operating_state.value}: {life.reason}"
    if op.kind is OpKind.REALIGN and life.arm not in HOLDING_ARM:
        return f"the arm is {life.operating_state.value}: {life.reason}"
    return None


def _prepared(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """The first segment is planned, timed and preflighted (or failed)."""
    assert isinstance(ev, Prepared) and life.op is not None
    op = life.op
    why = ev.reason if not ev.ok else _start_allowed(life, op)
    if why is not None:
        new, eff = _set(life, op=None)
        rej = (OperationRejected(op.op_id, why),)
        if ev.error is not None:
            return new, (*eff, *rej, *_reply(op.rid, False, why, error=ev.error))
        return new, (*eff, *rej, *_reply(op.rid, False, why, kind="execute"))
    new, eff = _set(life, op=replace(op, phase=OpPhase.STARTING, duration_s=ev.duration_s))
    return new, (*eff, Control("start", op.op_id, op.segment))


def _started(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """The control process answered the start of a segment."""
    assert isinstance(ev, ControlDone) and life.op is not None
    op = life.op
    resumed = op.segment > 1
    if not ev.ok:
        if resumed:  # the operation stays paused, holding
            new, eff = _set(life, op=replace(op, phase=OpPhase.PAUSED, rid=None))
            return new, (*eff, *_reply(op.rid, False, f"resume: {ev.reason}; still paused"))
        new, eff = _set(life, op=None)
        why = f"start refused: {ev.reason}"
        return new, (
            *eff,
            OperationRejected(op.op_id, why),
            *_reply(op.rid, False, why, kind="execute"),
        )
    what = "resumed" if resumed else "executing"
    reason = f"{what} {op.op_id}" + (" (realignment)" if op.kind is OpKind.REALIGN else "")
    run = replace(op, phase=OpPhase.RUNNING, rid=None, accepted=True)
    effects: list[Effect] = []
    if op.cancel_reason is not None:  # a cancel or an estop came while it was starting
        run = replace(run, phase=OpPhase.STOPPING)
        effects.append(Control("cancel", op.op_id, op.segment, op.cancel_reason))
    new, eff = _set(life, op=run, reason=reason if life.arm is not Arm.FAULT else life.reason)
    if resumed:
        effects += [
            *_reply(op.rid, True, f"resumed {op.op_id}"),
            PublishUpdate(op.op_id, "resumed"),
            Journal(
                "operation_resumed",
                _fields(operation_id=op.op_id, segment=op.segment, duration_s=op.duration_s),
            ),
        ]
    else:
        effects += [
            *_reply(
                op.rid,
                True,
                f"accepted: {'realignment, ' if op.kind is OpKind.REALIGN else ''}{ev.reason}",
                op_id=op.op_id,
                kind="execute",
            ),
            Journal(
                "operation_start",
                _fields(operation_id=op.op_id, kind=op.kind.value, duration_s=op.duration_s),
            ),
            PublishUpdate(op.op_id, "accepted"),
        ]
    return new, (*eff, *effects)


def _segment_ended(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, SegmentEnded) and life.op is not None
    op = life.op
    if op.phase is OpPhase.STARTING:  # it ended before its start was answered: it started
        life, first = _started(life, ControlDone("start", True, "started", op_id=op.op_id), now_s)
        assert life.op is not None
        op = life.op
        new, rest = _segment_ended(life, ev, now_s)
        moot = [e for e in first if isinstance(e, Control) and e.call == "cancel"]  # it ended
        return new, (*(e for e in first if e not in moot), *rest)
    if ev.outcome == "paused" and op.end is None and op.phase in (OpPhase.PAUSING, OpPhase.RUNNING):
        answered = tuple(w for w in op.waiting if w.call == "pause")
        new, eff = _set(
            life,
            op=replace(
                op, phase=OpPhase.PAUSED, waiting=tuple(w for w in op.waiting if w.call != "pause")
            ),
            reason=f"operation {op.op_id} paused, holding on the path; send resume or cancel",
        )
        return new, (
            *eff,
            *(r for w in answered for r in _reply(w.rid, True, f"{op.op_id}: paused")),
            PublishUpdate(op.op_id, "paused", ev.reason),
            Journal("operation_paused", _fields(operation_id=op.op_id, reason=ev.reason)),
        )
    result: FinalResult
    if op.end is not None:
        result, reason = op.end
        if ev.outcome == "stopped_by_safety":  # the monitor's own stop is the root cause
            result, reason = "stopped_by_safety", ev.reason
    elif ev.outcome == "paused":  # a pause that a cancel overtook
        result, reason = "cancelled", ev.reason
    else:
        result, reason = ev.outcome, ev.reason
    return _final(life, result, reason, now_s)


def _final(
    life: Life, result: FinalResult, reason: str, now_s: float
) -> tuple[Life, tuple[Effect, ...]]:
    """Close the open (accepted) operation; then a preempting execute, if any, is prepared."""
    op = life.op
    assert op is not None
    effects: list[Effect] = [OperationFinal(op.op_id, op.kind, result, reason)]
    arm, why = life.arm, life.reason
    if result == "stopped_by_safety" and arm is not Arm.DISABLED:
        arm, why = Arm.FAULT, _fault_reason(f"stopped by safety: {reason}", "reset")
    elif arm is Arm.ENABLED:
        why = f"operation {op.op_id} {result}; holding"
    effects += [r for w in op.waiting for r in _reply(w.rid, True, reason)]
    if op.rid is not None:  # a resume waiting for its remainder
        effects += _reply(op.rid, False, f"operation {op.op_id} ended: {result}")
    nxt: Op | None = None
    if op.kind is OpKind.REALIGN and result == "succeeded" and arm in HOLDING_ARM:
        # the normal monitor comes back (latched) and is reset if the arm ended aligned;
        # the final waits for that reset's answer (_arm_done)
        final, replies = effects[0], effects[1:]
        assert isinstance(final, OperationFinal)
        new, eff = _set(
            life,
            op=None,
            arm=Arm.RESETTING,
            reason="realigned; resetting",
            final_after_reset=final,
        )
        return new, (*eff, *replies, Control("end_realign", op.op_id))
    if op.kind is OpKind.REALIGN and result != "succeeded":
        arm = Arm.FAULT if arm is not Arm.DISABLED else arm
        why = _fault_reason(f"realignment {result}: {reason}", "recover or reset")
        effects.append(Control("restore_monitor", op.op_id))
    if op.preempt is not None:
        p = op.preempt
        if arm is Arm.ENABLED:
            nxt = Op(p.op_id, OpKind.MOVE, OpPhase.PREPARING, p.rid, estops_at_request=life.estops)
            effects.append(Prepare("execute", p.op_id, p.rid))
        else:
            effects += _reply(p.rid, False, f"preempting execute refused: {why}", kind="execute")
    new, eff = _set(life, op=nxt, arm=arm, reason=why)
    return new, (*eff, *effects)


# ---- cancel / pause / resume


def _id_mismatch(life: Life, ev: Event) -> bool:
    want = getattr(ev, "op_id", None)
    return want is not None and (life.op is None or life.op.op_id != want)


def _not_found(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    want = getattr(ev, "op_id", None)
    cur = life.op.op_id if life.op is not None else "none"
    rid = getattr(ev, "rid", None)
    return life, _reply(
        rid,
        False,
        f"no operation {want!r} (the open one: {cur}); nothing changed",
        error="not_found",
    )


def _cancel_preparing(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, CancelRequest) and life.op is not None
    op = life.op
    new, eff = _set(life, op=replace(op, cancel_reason="cancelled by request"))
    return new, (*eff, *_reply(ev.rid, True, f"{op.op_id}: cancelled before it started"))


def _cancel_moving(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, CancelRequest) and life.op is not None
    op = life.op
    w = Waiting(ev.rid, "cancel")
    if op.phase is OpPhase.STOPPING:
        return life, _reply(ev.rid, True, f"{op.op_id}: already stopping")
    new_op = replace(op, phase=OpPhase.STOPPING, waiting=(*op.waiting, w), preempt=None)
    new, eff = _set(life, op=new_op)
    return new, (*eff, Control("cancel", op.op_id, op.segment, "cancelled by request"))


def _cancel_starting(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, CancelRequest) and life.op is not None
    op = life.op
    new, eff = _set(life, op=replace(op, cancel_reason="cancelled by request"))
    return new, (*eff, *_reply(ev.rid, True, f"{op.op_id}: controlled stop requested"))


def _cancel_paused(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, CancelRequest) and life.op is not None
    op = life.op
    if op.phase is OpPhase.RESUMING:  # its remainder must not start
        new, eff = _set(life, op=replace(op, cancel_reason="cancelled by request while paused"))
        return new, (*eff, *_reply(ev.rid, True, f"{op.op_id}: cancelled while resuming"))
    new, eff = _final(life, "cancelled", "cancelled by request while paused", now_s)
    return new, (*eff, *_reply(ev.rid, True, f"{op.op_id}: ended (cancelled while paused)"))


def _pause(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, PauseRequest) and life.op is not None
    op = life.op
    new_op = replace(op, phase=OpPhase.PAUSING, waiting=(*op.waiting, Waiting(ev.rid, "pause")))
    new, eff = _set(life, op=new_op)
    return new, (*eff, Control("pause", op.op_id, op.segment, "paused by request"))


def _pause_done(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """The control process answered a pause or a cancel (the segment's end comes later)."""
    assert isinstance(ev, ControlDone) and life.op is not None
    op = life.op
    mine = tuple(w for w in op.waiting if w.call == ev.call)
    rest = tuple(w for w in op.waiting if w.call != ev.call)
    phase = op.phase
    if not ev.ok and ev.call == "pause" and phase is OpPhase.PAUSING:
        phase = OpPhase.RUNNING  # too late to pause: it runs on
    new, eff = _set(life, op=replace(op, waiting=rest, phase=phase))
    return new, (*eff, *(r for w in mine for r in _reply(w.rid, ev.ok, ev.reason)))


def _resume(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ResumeRequest) and life.op is not None
    op = life.op
    seg = op.segment + 1
    new_op = replace(
        op, phase=OpPhase.RESUMING, rid=ev.rid, segment=seg, estops_at_request=life.estops
    )
    new, eff = _set(life, op=new_op)
    return new, (*eff, Prepare("resume", op.op_id, ev.rid, seg))


def _resume_prepared(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, Prepared) and life.op is not None
    op = life.op
    if op.cancel_reason is not None:
        new, eff = _final(
            replace(life, op=replace(op, rid=None)), "cancelled", op.cancel_reason, now_s
        )
        return new, (*eff, *_reply(op.rid, False, f"{op.op_id}: {op.cancel_reason}"))
    if ev.ok and ev.at_goal:
        new, eff = _final(replace(life, op=replace(op, rid=None)), "succeeded", ev.reason, now_s)
        return new, (*eff, *_reply(op.rid, True, f"operation {op.op_id}: {ev.reason}"))
    why = ev.reason if not ev.ok else _start_allowed(life, op)
    if why is not None:
        paused = replace(op, phase=OpPhase.PAUSED, rid=None, segment=op.segment - 1)
        new, eff = _set(life, op=paused)
        text = why if why.endswith("still paused") else f"resume: {why}; still paused"
        return new, (*eff, *_reply(op.rid, False, text, error=ev.error))
    new, eff = _set(life, op=replace(op, phase=OpPhase.STARTING, duration_s=ev.duration_s))
    return new, (*eff, Control("start", op.op_id, op.segment))


# ---- servo and hold


def _servo_open(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ServoRequest)
    op = Op(ev.op_id, OpKind.SERVO, OpPhase.PREPARING, ev.rid, estops_at_request=life.estops)
    new, eff = _set(life, op=op)
    return new, (*eff, Prepare("servo", ev.op_id, ev.rid))


def _servo_step(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ServoRequest) and life.op is not None
    return life, (ServoStep(ev.rid, life.op.op_id),)


def _hold(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """``hold``: a moving operation gets a controlled stop (it ends cancelled, "hold
    requested"); a paused one holds already; nothing open: holding."""
    assert isinstance(ev, HoldRequest)
    op = life.op
    if op is None:
        return life, _reply(ev.rid, True, "holding position")
    if op.phase is OpPhase.PAUSED:
        return life, _reply(ev.rid, True, f"operation {op.op_id} is paused, holding on the path")
    if op.phase is OpPhase.STOPPING:
        return life, _reply(ev.rid, True, f"{op.op_id}: already stopping")
    if op.phase in (OpPhase.PREPARING, OpPhase.STARTING, OpPhase.RESUMING):
        new, eff = _set(life, op=replace(op, cancel_reason="hold requested"))
        return new, (*eff, *_reply(ev.rid, True, f"{op.op_id}: holding; it will not move"))
    w = Waiting(ev.rid, "cancel")
    new_op = replace(op, phase=OpPhase.STOPPING, waiting=(*op.waiting, w), preempt=None)
    new, eff = _set(life, op=new_op)
    return new, (*eff, Control("cancel", op.op_id, op.segment, "hold requested"))


def _is_realign(life: Life, ev: Event) -> bool:
    return life.op is not None and life.op.kind is OpKind.REALIGN


def _is_servo(life: Life, ev: Event) -> bool:
    return life.op is not None and life.op.kind is OpKind.SERVO


# ---- emergency stop, trips, storage, control


def _estop(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, EstopRequest)
    reason = "emergency stop: quick stop commanded; send reset"
    effects: list[Effect] = [QuickStop("emergency stop requested")]
    note = f" ({ev.note})" if ev.note else ""
    effects.append(Journal("estop", _fields(note=ev.note)))
    life = replace(life, estops=life.estops + 1, estop_latched=True)
    op = life.op
    if op is not None:
        if op.phase is OpPhase.PREPARING:
            life = replace(life, op=replace(op, cancel_reason="emergency stop"))
        elif op.phase in (OpPhase.PAUSED,):
            new, eff = _final(life, "cancelled", "emergency stop while paused", now_s)
            life, effects = new, [*effects, *eff]
        elif op.phase is OpPhase.RESUMING:
            life = replace(life, op=replace(op, cancel_reason="emergency stop while paused"))
        else:  # STARTING, RUNNING, STOPPING, PAUSING: the segment's end is awaited
            starting = op.phase is OpPhase.STARTING  # its start's answer is still owed
            life = replace(
                life,
                op=replace(
                    op,
                    phase=OpPhase.STARTING if starting else OpPhase.STOPPING,
                    cancel_reason=op.cancel_reason or "emergency stop requested",
                    end=("cancelled", "emergency stop requested"),
                    preempt=None,
                ),
            )
            if op.preempt is not None:
                effects += _reply(op.preempt.rid, False, "emergency stop", kind="execute")
    arm = Arm.FAULT if life.arm is not Arm.DISABLED else Arm.DISABLED
    new, eff = _set(life, arm=arm, reason=reason if arm is Arm.FAULT else life.reason)
    return new, (*effects, *eff, *_reply(ev.rid, True, f"quick stop commanded{note}"))


def _tripped(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, Tripped)
    op = life.op
    if op is not None and op.phase is OpPhase.PAUSED:
        return _final(life, "stopped_by_safety", f"while paused: {ev.reason}", now_s)
    if op is not None and op.phase is OpPhase.RESUMING:
        life = replace(life, op=replace(op, cancel_reason=f"while paused: {ev.reason}"))
    if life.arm is Arm.FAULT:
        # already faulted: the first cause stays the reason (first-fault reporting; e.g. a
        # service that took the arm over says so, and the latch's cause, not the replay of
        # that cause's event)
        return life, ()
    new, eff = _set(life, arm=Arm.FAULT, reason=_fault_reason(f"while holding: {ev.reason}"))
    return new, eff


def _journal_failed(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, JournalFailed)
    if ev.failed_at_s is not None and ev.failed_at_s < life.journal_probe_s:
        return life, ()  # a write from before the reset's probe: the probe decides
    reason = f"journal unavailable: {ev.reason}; free its storage, then send reset"
    life = replace(life, journal_ok=False)
    effects: list[Effect] = []
    op = life.op
    if op is not None and op.phase in (OpPhase.RUNNING, OpPhase.PAUSING):
        life = replace(
            life,
            op=replace(op, phase=OpPhase.STOPPING, end=("cancelled", reason), preempt=None),
        )
        effects.append(Control("cancel", op.op_id, op.segment, "journal unavailable"))
    elif op is not None and op.phase is OpPhase.PAUSED:
        new, eff = _final(life, "cancelled", reason, now_s)
        life, effects = new, list(eff)
    elif op is not None and op.phase in (OpPhase.PREPARING, OpPhase.STARTING, OpPhase.RESUMING):
        life = replace(life, op=replace(op, cancel_reason="journal unavailable"))
    arm = Arm.FAULT if life.arm is not Arm.DISABLED else Arm.DISABLED
    new, eff = _set(life, arm=arm, reason=reason)
    return new, (*effects, *eff)


def _journal_back(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """A reset with the journal failed: the control's reset is only asked once the edge has
    written a probe record (the edge answers ``JournalFailed`` again if it cannot)."""
    return _reset(replace(life, journal_ok=True, journal_probe_s=now_s), ev, now_s)


def _control_lost(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    assert isinstance(ev, ControlLost)
    reason = _fault_reason(f"control process lost: {ev.reason}", "enable (the service restarts it)")
    effects: list[Effect] = []
    if life.op is not None and life.op.accepted:
        new, eff = _final(life, "failed", f"control process lost: {ev.reason}", now_s)
        life, effects = new, list(eff)
    elif life.op is not None:
        life = replace(life, op=replace(life.op, cancel_reason="control process lost"))
    replies = [r for w in life.pending for r in _reply(w.rid, False, reason)]
    new, eff = _set(life, arm=Arm.FAULT, reason=reason, pending=())
    return new, (*effects, *eff, *replies)


def _busy(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    rid = getattr(ev, "rid", None)
    return life, _reply(rid, False, _busy_reason(life), error="busy")


def _busy_reason(life: Life) -> str:
    op = life.op
    if op is not None:
        if op.phase is OpPhase.PAUSED:
            return f"operation {op.op_id} is paused; send resume or cancel, or execute with preempt"
        return f"operation {op.op_id} is {op.phase.value}; send cancel, or execute with preempt"
    if life.pending:
        return f"{life.pending[0].call} in progress; retry when it has answered"
    return f"the arm is {life.arm.value}"


def _ignore(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    return life, ()


def _refuse(life: Life, ev: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """A request no row takes: refused, naming the state and the next command."""
    rid = getattr(ev, "rid", None)
    st = life.operating_state
    if isinstance(ev, (PauseRequest, CancelRequest)) and life.op is None:
        return life, _reply(rid, False, "no operation is running")
    if isinstance(ev, ResumeRequest):
        if life.op is not None and life.op.phase is OpPhase.PAUSED:
            return life, _reply(rid, False, f"FAULT: {life.reason}; cancel it, then reset")
        return life, _reply(rid, False, "no operation is paused")
    if isinstance(ev, PauseRequest) and life.op is not None:
        op = life.op
        if op.kind is OpKind.REALIGN:
            return life, _reply(rid, False, "a realignment cannot be paused: cancel or estop it")
        if op.kind is OpKind.SERVO:
            return life, _reply(rid, False, "a servo cannot be paused: stop sending, or hold")
        return life, _reply(rid, False, f"cannot pause {op.op_id}: it is {op.phase.value}")
    if isinstance(ev, (ExecuteRequest, RecoverRequest, ServoRequest)):
        if life.arm is Arm.DISABLED:
            return life, _reply(rid, False, "drives disabled: send enable", error="faulted")
        if life.arm is Arm.FAULT:
            return life, _reply(rid, False, f"FAULT: {life.reason}", error="faulted")
        return _busy(life, ev, now_s)
    if isinstance(ev, ResetRequest) and life.arm is Arm.DISABLED:
        return life, _reply(rid, False, "drives disabled: send enable (it resets on the way)")
    if isinstance(ev, Event) and rid is not None:
        return _busy(life, ev, now_s)
    del st
    return life, ()


def _is_resuming(life: Life, ev: Event) -> bool:
    return life.op is not None and life.op.phase is OpPhase.RESUMING


def _is_start(life: Life, ev: Event) -> bool:
    return isinstance(ev, ControlDone) and ev.call == "start"


def _is_arm_call(life: Life, ev: Event) -> bool:
    return isinstance(ev, ControlDone) and ev.call in ("enable", "disable", "reset", "end_realign")


def _is_stop_call(life: Life, ev: Event) -> bool:
    return isinstance(ev, ControlDone) and ev.call in ("pause", "cancel")


def _for_op(life: Life, ev: Event) -> bool:
    """The event is about the open operation (not a stale one's)."""
    return life.op is not None and getattr(ev, "op_id", None) == life.op.op_id


def _preempting(life: Life, ev: Event) -> bool:
    return isinstance(ev, ExecuteRequest) and ev.preempt


def _is_move(life: Life, ev: Event) -> bool:
    return life.op is not None and life.op.kind is OpKind.MOVE


def _journal_down(life: Life, ev: Event) -> bool:
    return not life.journal_ok


def _enabled_drives(life: Life, ev: Event) -> bool:
    return life.arm in HOLDING_ARM


# fmt: off
RULES: tuple[Rule, ...] = (
    # the emergency stop: every state, first
    Rule(1, EstopRequest, ANY_ARM, ANY_OP, _estop,
         "quick stop; FAULT, latched; an open operation ends without another segment"),
    # arm commands
    Rule(10, EnableRequest, frozenset({Arm.DISABLED, Arm.ENABLED, Arm.FAULT}), _phases(NO_OP),
         _enable, "enable the drives; ENABLED, or FAULT if the monitor is latched"),
    Rule(11, DisableRequest, frozenset({Arm.ENABLED, Arm.FAULT, Arm.DISABLED}),
         _phases(NO_OP), _disable, "disable the drives; DISABLED"),
    Rule(12, ResetRequest, HOLDING_ARM, _phases(NO_OP), _journal_back,
         "the journal failed: probe it, then reset", _journal_down, "journal unavailable"),
    Rule(13, ResetRequest, HOLDING_ARM, _phases(NO_OP), _reset,
         "reset the latched monitor (at rest, clean inputs); ENABLED, or FAULT with the reason"),
    Rule(14, ControlDone, ANY_ARM, ANY_OP, _arm_done,
         "the arm's new state; the waiting request answered", _is_arm_call,
         "enable/disable/reset answered"),
    # planned motions, realignment, servo
    Rule(20, ExecuteRequest, frozenset({Arm.ENABLED}), _phases(NO_OP), _execute,
         "prepare it (plan, time, preflight) off this thread"),
    Rule(21, ExecuteRequest, frozenset({Arm.ENABLED}),
         _phases(OpPhase.RUNNING, OpPhase.PAUSING, OpPhase.STOPPING, OpPhase.PAUSED), _preempt,
         "controlled stop of the open operation (a paused one ends at once), then prepare",
         lambda life, ev: _preempting(life, ev) and not _is_realign(life, ev),
         "preempt; not a realignment"),
    Rule(22, RecoverRequest, HOLDING_ARM, _phases(NO_OP), _recover,
         "prepare the realignment onto the pivot (its own monitor)"),
    Rule(23, Prepared, ANY_ARM, _phases(OpPhase.PREPARING), _prepared,
         "start the segment if the state allows it (ENABLED, no estop since the request), "
         "else reject", _for_op, "for the open operation"),
    Rule(24, ControlDone, ANY_ARM, _phases(OpPhase.STARTING), _started,
         "accepted (or resumed): RUNNING; refused: rejected (a resume stays paused)",
         lambda life, ev: _is_start(life, ev) and _for_op(life, ev), "start answered"),
    Rule(25, SegmentEnded, ANY_ARM, _phases(*MOVING), _segment_ended,
         "paused: PAUSED, holding; else the final (a safety stop: FAULT); a preempting "
         "execute is prepared next", _for_op, "for the open operation"),
    Rule(26, ServoRequest, frozenset({Arm.ENABLED}), _phases(NO_OP), _servo_open,
         "open a servo operation: its first target, then start it"),
    Rule(27, ServoRequest, frozenset({Arm.ENABLED}), _phases(OpPhase.RUNNING), _servo_step,
         "the next target of the running servo, at once", _is_servo, "a servo runs"),
    Rule(28, HoldRequest, ANY_ARM, ANY_OP, _hold,
         "a controlled stop of any motion; holding (a paused operation holds already)"),
    # cancel, pause, resume
    Rule(30, CancelRequest, ANY_ARM, ANY_OP, _not_found,
         "another operation's id: not_found, nothing changes", _id_mismatch, "wrong id"),
    Rule(31, PauseRequest, ANY_ARM, ANY_OP, _not_found,
         "another operation's id: not_found, nothing changes", _id_mismatch, "wrong id"),
    Rule(32, ResumeRequest, ANY_ARM, ANY_OP, _not_found,
         "another operation's id: not_found, nothing changes", _id_mismatch, "wrong id"),
    Rule(33, CancelRequest, ANY_ARM, _phases(OpPhase.PREPARING), _cancel_preparing,
         "it will not start; its execute is answered rejected"),
    Rule(34, CancelRequest, ANY_ARM, _phases(OpPhase.STARTING), _cancel_starting,
         "a controlled stop as soon as the control process has started it"),
    Rule(35, CancelRequest, ANY_ARM,
         _phases(OpPhase.RUNNING, OpPhase.PAUSING, OpPhase.STOPPING), _cancel_moving,
         "controlled stop along the path; the final follows the segment's end"),
    Rule(36, CancelRequest, ANY_ARM, _phases(OpPhase.PAUSED, OpPhase.RESUMING), _cancel_paused,
         "paused: the final now, cancelled (resuming: its remainder never starts)"),
    Rule(37, PauseRequest, frozenset({Arm.ENABLED}), _phases(OpPhase.RUNNING), _pause,
         "the controlled stop along the path that keeps the operation open", _is_move,
         "a planned move (not a realignment or a servo)"),
    Rule(38, ControlDone, ANY_ARM, ANY_OP, _pause_done,
         "pause/cancel answered (too late to pause: it runs on)",
         lambda life, ev: _is_stop_call(life, ev) and _for_op(life, ev), "pause/cancel answered"),
    Rule(39, ResumeRequest, frozenset({Arm.ENABLED}), _phases(OpPhase.PAUSED), _resume,
         "re-time the rest of the same path from the hold (off this thread)"),
    Rule(40, Prepared, ANY_ARM, _phases(OpPhase.RESUMING), _resume_prepared,
         "start the remainder if the state allows it; at the goal: succeeded; else still "
         "paused", _for_op, "for the open operation"),
    # trips, storage, the control process
    Rule(50, Tripped, ANY_ARM,
         _phases(NO_OP, OpPhase.PAUSED, OpPhase.RESUMING, OpPhase.PREPARING), _tripped,
         "holding: FAULT; paused: the final, stopped by safety", _enabled_drives,
         "drives enabled"),
    Rule(51, JournalFailed, ANY_ARM, ANY_OP, _journal_failed,
         "FAULT: no new operation; a moving one gets a controlled stop"),
    Rule(52, ControlLost, ANY_ARM, ANY_OP, _control_lost,
         "FAULT; the open operation ends failed (the drives' own reactions hold the arm)"),
    # stale answers (an operation that has ended, a trip during a segment) change nothing
    Rule(60, Prepared, ANY_ARM, ANY_OP, _ignore, "a stale preparation: dropped"),
    Rule(61, ControlDone, ANY_ARM, ANY_OP, _ignore, "a stale answer: dropped"),
    Rule(62, SegmentEnded, ANY_ARM, ANY_OP, _ignore, "a stale segment end: dropped"),
    Rule(63, Tripped, ANY_ARM, ANY_OP, _ignore,
         "a trip while a segment streams: its segment's end reports it"),
)
# fmt: on
"""The lifecycle's transition table; the first matching row wins, then :func:`_refuse`."""


def _phase_key(life: Life) -> OpPhase | str:
    return life.op.phase if life.op is not None else NO_OP


def match(life: Life, event: Event) -> Rule | None:
    """The rule ``event`` takes in ``life``, or None (refused or ignored)."""
    key = _phase_key(life)
    for rule in RULES:
        if (
            isinstance(event, rule.event)
            and life.arm in rule.arm
            and key in rule.op
            and (rule.guard is None or rule.guard(life, event))
        ):
            return rule
    return None


def step(life: Life, event: Event, now_s: float) -> tuple[Life, tuple[Effect, ...]]:
    """Apply one event: the new state and the effects, in the order they must happen."""
    rule = match(life, event)
    if rule is None:
        return _refuse(life, event, now_s)
    return rule.action(life, event, now_s)


def table_markdown() -> str:
    """The table as Markdown (the README shows it)."""
    lines = ["| # | event | arm | operation | guard | then |", "|---|---|---|---|---|---|"]
    for r in RULES:
        arm = "any" if r.arm == ANY_ARM else ", ".join(sorted(a.value for a in r.arm))
        op = (
            "any"
            if r.op == ANY_OP
            else ", ".join(sorted(p.value if isinstance(p, OpPhase) else p for p in r.op))
        )
        name = r.event.__name__.removesuffix("Request")
        lines.append(f"| {r.number} | {name} | {arm} | {op} | {r.guard_doc} | {r.doc} |")
    return "\n".join(lines)


def owed_finals(effects: tuple[Effect, ...]) -> list[str]:
    """Operation ids that got a final in ``effects`` (for tests and checks)."""
    return [e.op_id for e in effects if isinstance(e, OperationFinal)]
