"""The pure operation lifecycle (``service.lifecycle``): stepped, no zenoh, threads or sleeps.

Each case of ``tests/test_service_e2e.py`` (and of issue 9's findings) is replayed as a
sequence of events through :func:`service.lifecycle.step`, asserting the effects; then a
hypothesis property drives random event sequences against a simulated world that answers the
effects (the preparing worker, the control process) in any order.
"""

from __future__ import annotations

import itertools
from collections import Counter
from dataclasses import dataclass, field

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service import lifecycle as lc
from service.lifecycle import (
    Arm,
    CancelRequest,
    Control,
    ControlDone,
    ControlLost,
    DisableRequest,
    Effect,
    EnableRequest,
    EstopRequest,
    Event,
    ExecuteRequest,
    HoldRequest,
    JournalFailed,
    Life,
    OperatingState,
    OperationFinal,
    OperationRejected,
    OpPhase,
    PauseRequest,
    Prepare,
    Prepared,
    QuickStop,
    RecoverRequest,
    Reply,
    ResetRequest,
    ResumeRequest,
    SegmentEnded,
    ServoRequest,
    ServoStep,
    Tripped,
)

# --------------------------------------------------------------------------- helpers


class Run:
    """Steps a lifecycle, keeping every effect."""

    def __init__(self, life: Life | None = None) -> None:
        self.life = life or Life()
        self.effects: list[Effect] = []
        self.t = 0.0
        self.rids = itertools.count(1)

    def step(self, ev: Event) -> tuple[Effect, ...]:
        self.t += 0.01
        self.life, eff = lc.step(self.life, ev, self.t)
        self.effects.extend(eff)
        return eff

    def rid(self) -> int:
        return next(self.rids)

    @property
    def state(self) -> OperatingState:
        return self.life.operating_state


def replies(eff: tuple[Effect, ...]) -> list[Reply]:
    return [e for e in eff if isinstance(e, Reply)]


def one_reply(eff: tuple[Effect, ...]) -> Reply:
    r = replies(eff)
    assert len(r) == 1, eff
    return r[0]


def calls(eff: tuple[Effect, ...]) -> list[str]:
    return [e.call for e in eff if isinstance(e, Control)]


def enabled() -> Run:
    """A run with the drives enabled and the monitor reset: ENABLED."""
    r = Run()
    eff = r.step(EnableRequest(r.rid()))
    assert calls(eff) == ["enable"]
    eff = r.step(ControlDone("enable", True, "enabled", latched=True))
    assert r.state is OperatingState.FAULT  # the monitor comes up latched
    assert one_reply(eff).ok
    eff = r.step(ResetRequest(r.rid()))
    assert calls(eff) == ["reset"]
    eff = r.step(ControlDone("reset", True, "reset: enabled, holding position"))
    assert one_reply(eff).ok and r.state is OperatingState.ENABLED
    return r


def running(r: Run, op_id: str = "op1") -> int:
    """Execute ``op_id`` through preparation and start; returns the execute's rid."""
    rid = r.rid()
    eff = r.step(ExecuteRequest(rid, op_id))
    assert [type(e) for e in eff] == [Prepare]
    assert r.state is OperatingState.ENABLED  # preparing: nothing moves yet
    eff = r.step(Prepared(op_id, True, "planned"))
    assert calls(eff) == ["start"]
    eff = r.step(ControlDone("start", True, "10.00 s trajectory", op_id=op_id))
    rep = one_reply(eff)
    assert rep.ok and rep.op_id == op_id and rep.kind == "execute" and rep.rid == rid
    assert r.state is OperatingState.BUSY
    return rid


def finals(r: Run) -> list[OperationFinal]:
    return [e for e in r.effects if isinstance(e, OperationFinal)]


# --------------------------------------------------------------------------- the e2e cases


def test_comes_up_disabled_and_enable_then_reset_enables() -> None:
    r = Run()
    assert r.state is OperatingState.DISABLED
    eff = r.step(ExecuteRequest(r.rid(), "x"))
    assert one_reply(eff).error == "faulted" and "send enable" in one_reply(eff).reason
    enabled()


def test_plan_then_execute_succeeds_with_one_final() -> None:
    r = enabled()
    running(r)
    r.step(SegmentEnded("op1", "succeeded", "trajectory completed; arm at the goal"))
    assert [f.result for f in finals(r)] == ["succeeded"]
    assert r.state is OperatingState.ENABLED and r.life.op is None


def test_execute_while_busy_is_refused_and_preempt_stops_the_first() -> None:
    r = enabled()
    running(r)
    eff = r.step(ExecuteRequest(r.rid(), "op2"))
    assert one_reply(eff).error == "busy" and "op1" in one_reply(eff).reason
    rid2 = r.rid()
    eff = r.step(ExecuteRequest(rid2, "op2", preempt=True))
    assert calls(eff) == ["cancel"] and not replies(eff)
    eff = r.step(SegmentEnded("op1", "cancelled", "preempted by a new request"))
    assert [f.op_id for f in finals(r)] == ["op1"]
    assert [type(e) for e in eff if isinstance(e, Prepare)] == [Prepare]
    r.step(Prepared("op2", True, "planned"))
    eff = r.step(ControlDone("start", True, "ok", op_id="op2"))
    assert one_reply(eff).rid == rid2 and one_reply(eff).op_id == "op2"


def test_cancel_mid_motion_is_a_controlled_stop_answered_when_taken() -> None:
    r = enabled()
    running(r)
    rid = r.rid()
    eff = r.step(CancelRequest(rid))
    assert calls(eff) == ["cancel"] and not replies(eff)
    eff = r.step(ControlDone("cancel", True, "controlled stop requested", op_id="op1"))
    assert one_reply(eff).rid == rid and one_reply(eff).ok
    r.step(SegmentEnded("op1", "cancelled", "cancelled by request"))
    assert [f.result for f in finals(r)] == ["cancelled"]
    assert r.state is OperatingState.ENABLED


def test_pause_holds_and_resume_runs_the_rest_as_the_next_segment() -> None:
    r = enabled()
    running(r)
    eff = r.step(PauseRequest(r.rid()))
    assert calls(eff) == ["pause"]
    r.step(ControlDone("pause", True, "pause requested", op_id="op1"))
    eff = r.step(SegmentEnded("op1", "paused", "paused by request"))
    assert r.state is OperatingState.PAUSED
    assert any(isinstance(e, lc.PublishUpdate) and e.phase == "paused" for e in eff)
    assert one_reply(r.step(ExecuteRequest(r.rid(), "op2"))).error == "busy"
    rid = r.rid()
    eff = r.step(ResumeRequest(rid))
    assert [e.segment for e in eff if isinstance(e, Prepare)] == [2]
    assert r.state is OperatingState.PAUSED  # until the remainder starts
    eff = r.step(Prepared("op1", True, "re-timed"))
    assert calls(eff) == ["start"]
    eff = r.step(ControlDone("start", True, "ok", op_id="op1"))
    assert one_reply(eff).rid == rid and one_reply(eff).ok
    assert r.state is OperatingState.BUSY and r.life.op is not None and r.life.op.segment == 2
    r.step(SegmentEnded("op1", "succeeded", "arm at the goal"))
    assert [f.result for f in finals(r)] == ["succeeded"]


def test_a_pause_too_late_runs_on() -> None:
    r = enabled()
    running(r)
    rid = r.rid()
    r.step(PauseRequest(rid))
    eff = r.step(ControlDone("pause", False, "too late to pause", op_id="op1"))
    assert not one_reply(eff).ok
    assert r.life.op is not None and r.life.op.phase is OpPhase.RUNNING


def test_cancel_while_paused_ends_it_cancelled_at_once() -> None:
    r = enabled()
    running(r)
    r.step(PauseRequest(r.rid()))
    r.step(SegmentEnded("op1", "paused", "paused"))
    eff = r.step(CancelRequest(r.rid()))
    assert one_reply(eff).ok and not calls(eff)
    assert [f.result for f in finals(r)] == ["cancelled"]
    assert r.state is OperatingState.ENABLED


def test_a_preempting_execute_ends_the_paused_operation_then_prepares() -> None:
    r = enabled()
    running(r)
    r.step(PauseRequest(r.rid()))
    r.step(SegmentEnded("op1", "paused", "paused"))
    eff = r.step(ExecuteRequest(r.rid(), "op2", preempt=True))
    assert [f.result for f in finals(r)] == ["cancelled"]
    assert [e.op_id for e in eff if isinstance(e, Prepare)] == ["op2"]


def test_a_fault_while_paused_stops_the_operation_by_safety() -> None:
    r = enabled()
    running(r)
    r.step(PauseRequest(r.rid()))
    r.step(SegmentEnded("op1", "paused", "paused"))
    r.step(Tripped("node 2 EMCY 0x2310"))
    assert [(f.result, f.reason) for f in finals(r)] == [
        ("stopped_by_safety", "while paused: node 2 EMCY 0x2310")
    ]
    assert r.state is OperatingState.FAULT and "send reset" in r.life.reason


def test_estop_quick_stops_latches_until_reset_and_ends_the_move_cancelled() -> None:
    r = enabled()
    running(r)
    eff = r.step(EstopRequest(r.rid()))
    assert isinstance(eff[0], QuickStop)
    assert r.state is OperatingState.FAULT and "send reset" in r.life.reason
    assert one_reply(eff).ok
    r.step(SegmentEnded("op1", "cancelled", "emergency stop requested"))
    assert [f.result for f in finals(r)] == ["cancelled"]
    assert one_reply(r.step(ExecuteRequest(r.rid(), "op2"))).error == "faulted"
    r.step(ResetRequest(r.rid()))
    r.step(ControlDone("reset", True, "reset"))
    assert r.state is OperatingState.ENABLED and not r.life.estop_latched


def test_drive_fault_during_a_move_stops_by_safety_and_latches() -> None:
    r = enabled()
    running(r)
    r.step(SegmentEnded("op1", "stopped_by_safety", "node 4 EMCY 0x2310"))
    assert [f.result for f in finals(r)] == ["stopped_by_safety"]
    assert r.state is OperatingState.FAULT
    eff = r.step(ResetRequest(r.rid()))
    eff = r.step(ControlDone("reset", False, "measured pivot error 5.9 mm > 2.0 mm"))
    assert not one_reply(eff).ok and "send recover" in one_reply(eff).reason
    assert "send recover" in r.life.reason


def test_recover_realigns_then_the_normal_monitor_is_reset() -> None:
    r = enabled()
    running(r)
    r.step(SegmentEnded("op1", "stopped_by_safety", "q5 stuck"))
    rid = r.rid()
    eff = r.step(RecoverRequest(rid, "re1"))
    assert [e.what for e in eff if isinstance(e, Prepare)] == ["recover"]
    eff = r.step(Prepared("re1", True, "realignment planned"))
    assert calls(eff) == ["start"]  # from FAULT: a realignment, under its own monitor
    eff = r.step(ControlDone("start", True, "ok", op_id="re1"))
    assert one_reply(eff).op_id == "re1"
    eff = r.step(PauseRequest(r.rid()))
    assert "cannot be paused" in one_reply(eff).reason
    eff = r.step(SegmentEnded("re1", "succeeded", "aligned"))
    assert calls(eff) == ["end_realign"]
    # failed before: the final went out here, while the reset still ran (state BUSY), so
    # the recover's final reported BUSY instead of the state it left the arm in
    assert not [e for e in eff if isinstance(e, OperationFinal)]
    assert r.state is OperatingState.BUSY
    eff = r.step(ControlDone("end_realign", True, "realigned (pivot error 0.01 mm); reset"))
    assert r.state is OperatingState.ENABLED
    finals = [e for e in eff if isinstance(e, OperationFinal)]
    assert [(f.op_id, f.result, f.reason) for f in finals] == [("re1", "succeeded", "aligned")]


def test_a_recover_whose_reset_is_refused_ends_succeeded_and_says_why_it_faulted() -> None:
    r = enabled()
    running(r)
    r.step(SegmentEnded("op1", "stopped_by_safety", "q5 stuck"))
    r.step(RecoverRequest(r.rid(), "re1"))
    r.step(Prepared("re1", True, "realignment planned"))
    r.step(ControlDone("start", True, "ok", op_id="re1"))
    r.step(SegmentEnded("re1", "succeeded", "aligned"))
    eff = r.step(ControlDone("end_realign", False, "node 3 not OPERATION ENABLED"))
    assert r.state is OperatingState.FAULT
    (final,) = [e for e in eff if isinstance(e, OperationFinal)]
    assert final.result == "succeeded" and "node 3 not OPERATION ENABLED" in final.reason


def test_recover_is_refused_while_busy_and_while_disabled() -> None:
    r = Run()
    assert one_reply(r.step(RecoverRequest(r.rid(), "re1"))).error == "faulted"
    r = enabled()
    running(r)
    assert one_reply(r.step(RecoverRequest(r.rid(), "re1"))).error == "busy"


def test_a_plan_never_starts_under_a_failed_realignment() -> None:
    r = enabled()
    r.step(SegmentEnded("x", "succeeded", "stale"))  # stale events change nothing
    r.step(RecoverRequest(r.rid(), "re1"))
    r.step(Prepared("re1", True, "planned"))
    r.step(ControlDone("start", True, "ok", op_id="re1"))
    eff = r.step(SegmentEnded("re1", "stopped_by_safety", "pivot error rose"))
    assert calls(eff) == ["restore_monitor"]
    assert r.state is OperatingState.FAULT
    assert one_reply(r.step(ExecuteRequest(r.rid(), "op2"))).error == "faulted"


def test_a_servo_opens_an_operation_then_each_increment_is_a_step_until_the_deadman() -> None:
    r = enabled()
    rid = r.rid()
    eff = r.step(ServoRequest(rid, "sv1"))
    assert [e.what for e in eff if isinstance(e, Prepare)] == ["servo"]
    r.step(Prepared("sv1", True, "first target"))
    eff = r.step(ControlDone("start", True, "servo started", op_id="sv1"))
    assert one_reply(eff).rid == rid and one_reply(eff).ok
    eff = r.step(ServoRequest(r.rid(), "sv2"))  # the next increment: the running servo's
    assert [type(e) for e in eff] == [ServoStep] and eff[0].op_id == "sv1"  # type: ignore[attr-defined]
    assert "cannot be paused" in one_reply(r.step(PauseRequest(r.rid()))).reason
    r.step(SegmentEnded("sv1", "succeeded", "servo: no command for 0.1 s: controlled stop"))
    assert [f.result for f in finals(r)] == ["succeeded"]
    assert r.state is OperatingState.ENABLED


def test_a_servo_increment_during_a_planned_move_is_busy_and_after_an_estop_faulted() -> None:
    r = enabled()
    running(r)
    assert one_reply(r.step(ServoRequest(r.rid(), "sv1"))).error == "busy"
    r.step(EstopRequest(r.rid()))
    r.step(SegmentEnded("op1", "cancelled", "quick stop"))
    eff = r.step(ServoRequest(r.rid(), "sv1"))
    assert one_reply(eff).error == "faulted" and not [e for e in eff if isinstance(e, ServoStep)]


def test_hold_stops_a_move_keeps_a_pause_and_answers_when_idle() -> None:
    r = enabled()
    assert one_reply(r.step(HoldRequest(r.rid()))).ok
    running(r)
    eff = r.step(HoldRequest(r.rid()))
    assert calls(eff) == ["cancel"]
    r.step(ControlDone("cancel", True, "controlled stop requested", op_id="op1"))
    r.step(SegmentEnded("op1", "cancelled", "hold requested"))
    assert [f.reason for f in finals(r)] == ["hold requested"]
    running(r, "op2")
    r.step(PauseRequest(r.rid()))
    r.step(SegmentEnded("op2", "paused", "paused"))
    eff = r.step(HoldRequest(r.rid()))
    assert one_reply(eff).ok and not calls(eff) and r.state is OperatingState.PAUSED


# --------------------------------------------------------------------------- issue 9 findings


def test_finding_3_an_estop_during_preparation_forbids_the_start() -> None:
    """An estop 10-48 ms after an execute let the operation start (FAULT -> BUSY)."""
    r = enabled()
    rid = r.rid()
    r.step(ExecuteRequest(rid, "op1"))
    r.step(EstopRequest(r.rid()))
    eff = r.step(Prepared("op1", True, "planned"))
    assert "start" not in calls(eff)
    rep = one_reply(eff)
    assert rep.rid == rid and not rep.ok and "emergency stop" in rep.reason
    assert [type(e) for e in eff if isinstance(e, OperationRejected)] == [OperationRejected]
    assert r.state is OperatingState.FAULT and not finals(r)


def test_finding_3_an_estop_while_starting_stops_the_segment_when_it_starts() -> None:
    r = enabled()
    r.step(ExecuteRequest(r.rid(), "op1"))
    r.step(Prepared("op1", True, "planned"))
    r.step(EstopRequest(r.rid()))
    eff = r.step(ControlDone("start", True, "ok", op_id="op1"))
    assert "cancel" in calls(eff)  # and the control process is latched: it refuses starts
    r.step(SegmentEnded("op1", "cancelled", "quick stop"))
    assert [f.result for f in finals(r)] == ["cancelled"]
    assert r.state is OperatingState.FAULT


def test_finding_3_an_estop_while_resuming_forbids_the_remainder() -> None:
    r = enabled()
    running(r)
    r.step(PauseRequest(r.rid()))
    r.step(SegmentEnded("op1", "paused", "paused"))
    r.step(ResumeRequest(r.rid()))
    r.step(EstopRequest(r.rid()))
    eff = r.step(Prepared("op1", True, "re-timed"))
    assert "start" not in calls(eff)
    assert [f.result for f in finals(r)] == ["cancelled"]


def test_finding_4_a_wrong_operation_id_is_not_found_and_changes_nothing() -> None:
    r = enabled()
    running(r)
    before = r.life
    for ev in (
        CancelRequest(r.rid(), "000000000000"),
        PauseRequest(r.rid(), "000000000000"),
        ResumeRequest(r.rid(), "000000000000"),
    ):
        eff = r.step(ev)
        assert one_reply(eff).error == "not_found" and not calls(eff)
        assert r.life == before
    eff = r.step(CancelRequest(r.rid(), "op1"))
    assert calls(eff) == ["cancel"]


def test_cancel_before_the_start_rejects_the_execute() -> None:
    r = enabled()
    rid = r.rid()
    r.step(ExecuteRequest(rid, "op1"))
    assert one_reply(r.step(CancelRequest(r.rid()))).ok
    eff = r.step(Prepared("op1", True, "planned"))
    assert not calls(eff) and one_reply(eff).rid == rid and not one_reply(eff).ok


def test_a_failed_preparation_is_rejected_with_its_error() -> None:
    r = enabled()
    rid = r.rid()
    r.step(ExecuteRequest(rid, "op1"))
    eff = r.step(Prepared("op1", False, "start: feedback 0.2 s old", error="state_stale"))
    assert one_reply(eff).error == "state_stale" and r.life.op is None
    assert r.state is OperatingState.ENABLED


def test_finding_7_a_journal_failure_faults_and_refuses_new_work() -> None:
    r = enabled()
    running(r)
    eff = r.step(JournalFailed("[Errno 28] No space left on device"))
    assert calls(eff) == ["cancel"]
    assert r.state is OperatingState.FAULT and "journal unavailable" in r.life.reason
    r.step(SegmentEnded("op1", "cancelled", "journal unavailable"))
    assert finals(r)[0].result == "cancelled" and "journal" in finals(r)[0].reason
    assert one_reply(r.step(ExecuteRequest(r.rid(), "op2"))).error == "faulted"
    eff = r.step(ResetRequest(r.rid()))  # the edge probes the journal before the reset
    assert calls(eff) == ["reset"]


def test_a_journal_failure_from_before_the_resets_probe_does_not_refuse_it() -> None:
    """Seen on CI under load: a write that failed before the disk was freed posted its
    failure behind the reset that retried the journal, which then answered "journal
    unavailable" with room on the disk. A failure older than the probe is moot; a new one
    still refuses."""
    r = enabled()
    r.step(JournalFailed("ENOSPC", failed_at_s=r.t))
    assert r.state is OperatingState.FAULT
    stale_s = r.t
    rid = r.rid()
    assert calls(r.step(ResetRequest(rid))) == ["reset"]
    assert r.step(JournalFailed("ENOSPC", failed_at_s=stale_s)) == ()
    rep = one_reply(r.step(ControlDone("reset", True, "reset: enabled, holding position")))
    assert rep.ok and r.state is OperatingState.ENABLED
    # a failure after the probe faults again
    r.step(JournalFailed("ENOSPC", failed_at_s=r.t + 0.001))
    assert r.state is OperatingState.FAULT and "journal unavailable" in r.life.reason


def test_finding_10_an_enable_that_fails_names_the_drive_and_stays_disabled() -> None:
    r = Run()
    r.step(EnableRequest(r.rid()))
    eff = r.step(ControlDone("enable", False, "node 3 did not reach OPERATION ENABLED"))
    rep = one_reply(eff)
    assert not rep.ok and rep.error is None and "node 3" in rep.reason
    assert r.state is OperatingState.DISABLED and "send enable" in r.life.reason


def test_requests_during_an_arm_command_are_busy_but_estop_is_not() -> None:
    r = Run()
    r.step(EnableRequest(r.rid()))
    assert one_reply(r.step(EnableRequest(r.rid()))).error == "busy"
    eff = r.step(EstopRequest(None, note="body ignored: not JSON"))
    assert isinstance(eff[0], QuickStop) and not replies(eff)


def test_control_lost_ends_the_operation_failed() -> None:
    r = enabled()
    running(r)
    r.step(ControlLost("pipe closed"))
    assert [f.result for f in finals(r)] == ["failed"]
    assert r.state is OperatingState.FAULT


def test_the_table_is_documented_and_numbered_uniquely() -> None:
    numbers = [rule.number for rule in lc.RULES]
    assert len(numbers) == len(set(numbers))
    md = lc.table_markdown()
    assert md.count("\n") == len(lc.RULES) + 1 and "| 1 | Estop |" in md


# --------------------------------------------------------------------------- property


@dataclass
class World:
    """Answers the lifecycle's effects, in any order the test chooses; checks invariants."""

    run: Run = field(default_factory=Run)
    pending: list[Event] = field(default_factory=list)
    accepted: set[str] = field(default_factory=set)
    final_count: Counter[str] = field(default_factory=Counter)
    open_rids: set[int] = field(default_factory=set)
    estopped_since_clear: bool = False
    starts_after_estop: int = 0
    recovers_after_estop: set[str] = field(default_factory=set)
    op_ids: itertools.count[int] = field(default_factory=lambda: itertools.count(1))

    def apply(self, ev: Event) -> None:
        before = self.run.life
        rid = getattr(ev, "rid", None)
        if rid is not None:
            self.open_rids.add(rid)
        eff = self.run.step(ev)
        if isinstance(ev, RecoverRequest) and self.run.life.op is not None:
            self.recovers_after_estop.add(ev.op_id)  # a realignment may start after it
        if (
            isinstance(ev, ControlDone)
            and ev.call in ("reset", "end_realign")
            and self.run.life.arm is Arm.ENABLED
        ):
            self.estopped_since_clear = False
        for e in eff:
            if isinstance(e, Reply):
                assert e.rid in self.open_rids, f"a second reply to {e.rid}"
                self.open_rids.discard(e.rid)
                if e.kind == "execute" and e.ok:
                    assert e.op_id is not None
                    self.accepted.add(e.op_id)
            elif isinstance(e, OperationFinal):
                self.final_count[e.op_id] += 1
                assert e.op_id in self.accepted, f"final for an unaccepted {e.op_id}"
                assert self.final_count[e.op_id] == 1, f"two finals for {e.op_id}"
            elif isinstance(e, Control):
                if e.call == "start":
                    op = self.run.life.op
                    assert op is not None and op.op_id == e.op_id
                    if op.kind is lc.OpKind.MOVE:
                        assert before.arm is Arm.ENABLED, before
                    else:
                        assert before.arm in (Arm.ENABLED, Arm.FAULT), before
                    if self.estopped_since_clear and e.op_id not in self.recovers_after_estop:
                        self.starts_after_estop += 1
                self.pending.append(self._answer(e))
            elif isinstance(e, Prepare):
                self.pending.append(Prepared(e.op_id, True, "prepared"))
            elif isinstance(e, ServoStep):  # the edge sends it and answers the request
                op = self.run.life.op
                assert op is not None and op.kind is lc.OpKind.SERVO and op.op_id == e.op_id
                assert op.phase is OpPhase.RUNNING and before.arm is Arm.ENABLED
                assert not self.estopped_since_clear or e.op_id in self.recovers_after_estop
                self.open_rids.discard(e.rid)
        if isinstance(ev, EstopRequest):
            assert isinstance(eff[0], QuickStop)
            self.recovers_after_estop.clear()
            assert self.run.life.arm in (Arm.FAULT, Arm.DISABLED)
            self.estopped_since_clear = True
        assert self.starts_after_estop == 0, "a segment started after an estop"

    def _answer(self, e: Control) -> Event:
        if e.call in ("enable", "reset", "end_realign", "disable"):
            return ControlDone(e.call, True, f"{e.call} done")
        if e.call == "start":
            return ControlDone("start", True, "started", op_id=e.op_id)
        if e.call in ("pause", "cancel"):
            return ControlDone(e.call, True, f"{e.call} taken", op_id=e.op_id)
        return ControlDone(e.call, True, "ok", op_id=e.op_id)

    def settle(self) -> None:
        """Answer everything; a started segment ends; until nothing is pending."""
        for _ in range(200):
            if self.pending:
                self.apply(self.pending.pop(0))
                continue
            op = self.run.life.op
            if op is not None and op.phase in (
                OpPhase.RUNNING,
                OpPhase.STOPPING,
                OpPhase.PAUSING,
            ):
                outcome = "paused" if op.phase is OpPhase.PAUSING else "succeeded"
                self.apply(SegmentEnded(op.op_id, outcome, "ended"))  # type: ignore[arg-type]
                continue
            if op is not None and op.phase is OpPhase.PAUSED:
                self.apply(CancelRequest(self.run.rid()))
                continue
            break


REQUESTS = st.sampled_from(
    [
        "enable",
        "disable",
        "reset",
        "execute",
        "execute_preempt",
        "recover",
        "cancel",
        "cancel_wrong",
        "pause",
        "resume",
        "estop",
        "estop_put",
        "deliver",
        "deliver_last",
        "end_ok",
        "end_safety",
        "end_paused",
        "trip",
        "journal",
        "fail_next",
        "servo",
        "hold",
    ]
)


def _request(w: World, name: str) -> Event | None:
    r = w.run
    op = r.life.op
    cur = op.op_id if op is not None else "none"
    if name == "enable":
        return EnableRequest(r.rid())
    if name == "disable":
        return DisableRequest(r.rid())
    if name == "reset":
        return ResetRequest(r.rid())
    if name in ("execute", "execute_preempt"):
        return ExecuteRequest(r.rid(), f"op{next(w.op_ids)}", preempt=name == "execute_preempt")
    if name == "recover":
        return RecoverRequest(r.rid(), f"re{next(w.op_ids)}")
    if name == "cancel":
        return CancelRequest(r.rid())
    if name == "cancel_wrong":
        return CancelRequest(r.rid(), "000000000000")
    if name == "pause":
        return PauseRequest(r.rid(), cur if op is not None else None)
    if name == "resume":
        return ResumeRequest(r.rid())
    if name == "estop":
        return EstopRequest(r.rid())
    if name == "estop_put":
        return EstopRequest(None, note="body ignored")
    if name == "trip":
        return Tripped("EMCY")
    if name == "servo":
        return ServoRequest(r.rid(), f"sv{next(w.op_ids)}")
    if name == "hold":
        return HoldRequest(r.rid())
    if name == "journal":
        return JournalFailed("ENOSPC")
    if op is not None and name in ("end_ok", "end_safety", "end_paused"):
        outcome = {"end_ok": "succeeded", "end_safety": "stopped_by_safety"}.get(name, "paused")
        return SegmentEnded(op.op_id, outcome, name)  # type: ignore[arg-type]
    return None


@settings(
    max_examples=400,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(st.lists(REQUESTS, min_size=1, max_size=60), st.data())
def test_random_event_sequences_keep_the_guarantees(names: list[str], data: st.DataObject) -> None:
    """No segment starts unless the state allows it; no start after an estop until reset or
    recover; every request answered once; every accepted operation exactly one final."""
    w = World()
    fail_next = False
    for name in names:
        if name == "fail_next":
            fail_next = True
            continue
        if name in ("deliver", "deliver_last"):
            if w.pending:
                i = 0 if name == "deliver" else len(w.pending) - 1
                ev = w.pending.pop(i)
                if fail_next and isinstance(ev, (ControlDone, Prepared)):
                    ev = type(ev)(**{**ev.__dict__, "ok": False, "reason": "refused"})
                    fail_next = False
                w.apply(ev)
            continue
        ev = _request(w, name)
        if ev is not None:
            w.apply(ev)
    w.settle()
    assert not w.open_rids, f"requests never answered: {w.open_rids}"
    missing = w.accepted - set(w.final_count)
    assert not missing, f"accepted without a final: {missing}"
    assert w.run.life.op is None


def test_a_trip_while_already_faulted_keeps_the_first_cause() -> None:
    """First-fault reporting. Failed before: a service that took a latched arm over said
    so ("took the arm over ...; safety latched: service link lost"), then the control
    process's retained trip event for that same latch replaced the reason with "while
    holding: service link lost"."""
    r = Run()
    first = "took the arm over from a previous service, holding; safety latched: link lost"
    r.life = lc.Life(arm=lc.Arm.FAULT, reason=first)
    eff = r.step(Tripped("service link lost"))
    assert r.life.reason == first and eff == ()
    # from ENABLED a trip still faults, naming its cause
    e = enabled()
    e.step(Tripped("EMCY 0x8130 on node 2"))
    assert e.state is OperatingState.FAULT and "EMCY 0x8130" in e.life.reason
