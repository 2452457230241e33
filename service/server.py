"""``saroa serve``: the long-running plan-and-execute service over zenoh: composition and edge.

What decides is :mod:`service.lifecycle`, a pure transition table; what moves the arm is the
control process behind :class:`service.control.interface.ArmControl` (its own process, at
real-time priority: the CAN bus, the SYNC cycle, the streaming loop, the safety monitor and
the stop ramps). This module wires them to zenoh, the planning process, the journal and the
recordings, and carries out the lifecycle's effects.

Threads, each with one job; none of them can stall a motion (the control process has its
own interpreter):

* **zenoh's callbacks** only turn messages into events. The emergency stop is the exception
  that proves the rule: any message on ``estop`` (query or put, well formed or not) commands
  the control process's quick stop *first*, then becomes an event. Malformed requests are
  answered at once with a structured error and change nothing; ``state`` is answered from
  the latest snapshot.
* **the lifecycle thread** applies every event in order (:func:`service.lifecycle.step`)
  and carries out the effects that are quick: replies, publications, journal records, the
  quick stop. One place sets the state.
* **the preparing thread** plans, times and preflights an execution (or a realignment, or a
  resume's remainder) in the planning process, and sets up its recording; its answer is a
  ``Prepared`` event.
* **the control thread** sends the lifecycle's commands to the control process one at a time
  (enable and reset take seconds); each answer is a ``ControlDone`` event.
* **the telemetry thread** drains the control process's per-cycle ring and its events:
  ``measured_js``/``setpoint_js``, progress, the operation's pivot and clearance extremes,
  the recordings (kept running for :data:`RECORD_AFTER_STOP_S` after a stop), and the
  control's events as lifecycle events (a segment's end, a trip while holding).
* **the plan thread** answers ``plan`` requests (they change nothing).

Every request gets a reply: a result (``reply``) or a structured error (``reply_err``, one
:class:`service.api.ErrorReply`), never silence.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import logging
import queue
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_args

import numpy as np
import zenoh
from numpy.typing import NDArray
from pydantic import BaseModel

from planning.compose import ABSORB_PIVOT_MM, join
from planning.insertion import plan_insertion
from planning.planner import PlanStatus
from planning.realign import DONE_MM as REALIGN_DONE_MM
from planning.realign import RealignStatus, plan_realignment
from planning.resume import ResumeStatus
from planning.robot import RobotDescription, load_robot
from planning.scene import BUILTIN_SCENES
from planning.timing import Trajectory, time_parameterize, trajectory_json
from safety.checks import preflight, safety_model
from safety.config import production_limits
from safety.realign import preflight_realignment
from service import api, crtk
from service import lifecycle as lc
from service.control.interface import (
    ArmControl,
    ControlConfig,
    ControlEvent,
    ControlResult,
    ControlStatus,
    EventKind,
    MonitorSpec,
    SegmentSpec,
    ServoSpec,
    TelemetryBatch,
)
from service.journal import Journal, interrupted_operations, recording_status
from service.lifecycle import OperatingState
from service.plan_worker import PlanJob, PlanWorker, ResumeJob
from service.planning_job import BadInput, PlanningContext
from service.recording import OperationRecorder
from service.settings import ServiceSettings
from service.streamer import merge_summaries
from service.zenoh_edge import open_service_session

FloatArray = NDArray[np.float64]
LOG = logging.getLogger("saroa.service")
PLAN_TIMEOUT_S = 120.0
"""A plan (or an execute's plan) that the planning process has not answered by then is
answered ``planning_timeout``; the planning process goes on and its roadmap stays cached."""

# A valid resting configuration for the simulated arm when the service starts (the bladder
# scene's default start, reachable within all limits); a real arm reports its own.
HOME_TIP_MM = (810.0, 0.0, -360.0)

AT_GOAL_TOLERANCE_RAD = 0.005
"""A paused operation with nothing left to move succeeds on resume only with every joint
this close to the goal (the streamer's settle tolerance)."""

CURRENT_STATE_WAIT_S = 1.0
"""MoveIt's CurrentStateMonitor default: a request that needs the measured state waits this
long for a valid one, then answers ``state_stale``."""

AT_REST_WAIT_S = 3.0
"""A preempting execution waits this long for the stopped arm to come to rest."""

NEAREST_PERIOD_S = 0.1
"""The nearest-surface clearance in ``state`` is refreshed this often (an exact distance to
every surface: a few hundred microseconds)."""

RECORD_AFTER_STOP_S = 2.0
"""An operation's recording keeps the measured arm for this long after its final."""

MAX_OPEN_REQUESTS = 64
"""Requests waiting for their reply at once; beyond, ``busy`` at the door."""

PLANS_KEPT = 32
"""Stored plans for ``execute`` by id (the oldest is dropped)."""

QUERYABLES = (
    "plan",
    "execute",
    *crtk.MOTIONS,
    "servo_cr",
    "hold",
    "recover",
    "cancel",
    "pause",
    "resume",
    "estop",
    "enable",
    "disable",
    "reset",
    "state",
)

ERROR_CODES = frozenset(get_args(api.ErrorKind))  # one list: the API's error kinds


class StateStale(RuntimeError):
    """A request needs the arm's measured state, and no valid one came in time."""


class OffPivot(RuntimeError):
    """A plan from the measured state, with the forceps axis off the trocar pivot."""


@dataclass
class StoredPlan:
    """A plan kept for a later ``execute`` by id."""

    plan_id: str
    request: api.PlanRequest
    ctx: PlanningContext
    trajectory: Trajectory
    response: api.PlanResponse
    result: Any
    roadmap_nodes: FloatArray
    roadmap_edges: NDArray[np.int_]


@dataclass
class OpData:
    """What the service keeps for one operation beside the lifecycle's :class:`lc.Op`:
    its plan, its segments, its recording and its figures. Released after its final."""

    op_id: str
    kind: lc.OpKind
    ctx: PlanningContext
    plan: StoredPlan | None = None
    realign_reason: str = ""
    trajectory: Trajectory | None = None
    """The segment being streamed (the plan's, then each resumed remainder)."""
    segment: int = 1
    spec: SegmentSpec | None = None
    recorder: OperationRecorder | None = None
    started_s: float = 0.0
    """The operation's time 0, ``time.monotonic()`` s: its first segment's start (0: not
    started); the recording's ``op_time`` counts from it."""
    summaries: list[dict[str, Any]] = field(default_factory=list)
    trip: dict[str, Any] | None = None
    findings: tuple[dict[str, Any], ...] = ()
    max_pivot_error_mm: float = 0.0
    min_clearance_mm: float = float("inf")
    pause_tau_s: float | None = None
    pause_q_rad: FloatArray | None = None
    done_fraction: float = 0.0
    """Progress when the current segment started, 0..1."""
    progress: float = 0.0
    last_progress_s: float = 0.0
    close_at_s: float | None = None
    """When to close the recording (:data:`RECORD_AFTER_STOP_S` after the final)."""
    recording_error: str | None = None
    plan_response: api.PlanResponse | None = None
    progress_journaled: int = 0
    """Tenths of progress already journaled (``operation_progress``)."""
    model: Any = None
    """The safety model (FK, exact clearance) for the extremes, made on first use."""
    next_segment: tuple[Trajectory, SegmentSpec] | None = None
    """A resume's remainder, prepared: it becomes the segment once the control starts it."""
    servo_spec: ServoSpec | None = None
    servo_tip_mm: FloatArray | None = None
    """The servo's latest target tip, mm (increments add to it, not to the measured tip)."""
    planned_unlogged: dict[str, tuple[Trajectory, str]] = field(default_factory=dict)
    """Segments started whose timed trajectory is not yet in the recording, by segment id:
    (trajectory, entity). Logged once the segment's first telemetry row says when its first
    setpoint went out."""


@dataclass
class _Pending:
    """A zenoh query waiting for its reply, with its decoded body."""

    query: zenoh.Query
    kind: str
    body: BaseModel | None
    received_s: float


class SaroaService:
    """The service; :meth:`start`, then :meth:`stop` (or use as a context manager).

    ``control``: the arm (tests may pass one); by default a
    :class:`service.control.client.ProcessArmControl` built from the settings.
    """

    def __init__(
        self,
        settings: ServiceSettings,
        *,
        robot: RobotDescription | None = None,
        control: ArmControl | None = None,
    ) -> None:
        self.settings = settings
        self.robot = robot or load_robot(settings.robot_file)
        self.prefix = settings.key_prefix.rstrip("/")
        self.control: ArmControl | None = control
        self.life = lc.Life()
        self.journal: Journal | None = None
        self.worker: PlanWorker | None = None
        self.session: zenoh.Session | None = None
        self.errors: list[str] = []
        self._contexts: dict[str, PlanningContext] = {}
        self._plans: OrderedDict[str, StoredPlan] = OrderedDict()
        self._ops: dict[str, OpData] = {}
        self._closing: list[OpData] = []
        self._lock = threading.RLock()
        self._events: queue.Queue[lc.Event | None] = queue.Queue()
        self._prepare_q: queue.Queue[lc.Prepare | None] = queue.Queue()
        self._control_q: queue.Queue[lc.Control | str | None] = queue.Queue()
        self._plan_q: queue.Queue[int | None] = queue.Queue(maxsize=16)
        self._pending: dict[int, _Pending] = {}
        self._rids = itertools.count(1)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._decls: list[Any] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self._status: ControlStatus | None = None
        self._last_event: api.SafetyEventMsg | None = None
        self._last_final: api.OperationUpdate | None = None
        """The latest operation's final as published (``state``'s ``last_final``)."""
        self._monitor_scene = "bladder"
        self._last_js_s = 0.0
        self._responses: dict[str, api.PlanResponse] = {}
        """The plan of each prepared execution, for its reply (accepted or rejected)."""
        self._root_cause_held = False
        self._cart: tuple[api.CartesianMsg, str] | None = None
        self._nearest: tuple[str, float] | None = None
        self._nearest_s = 0.0
        self._models: dict[str, Any] = {}

    # ------------------------------------------------------------------ start and stop
    def start(self) -> None:
        """Open the journal, the control process (the arm) and zenoh; start the threads."""
        s = self.settings
        s.journal_path.parent.mkdir(parents=True, exist_ok=True)
        s.recordings_dir.mkdir(parents=True, exist_ok=True)
        self.journal = Journal(s.journal_path)
        scan = self.journal.scan
        self._journal(
            "startup",
            listen=s.listen,
            key_prefix=self.prefix,
            previous_records=len(scan.records),
            previous_torn_tail=scan.torn_tail,
        )
        for gone in interrupted_operations(scan):  # a previous process died mid-operation
            self._journal("operation_interrupted", **gone.record_payload())
        self.worker = PlanWorker()
        if self.control is None:
            from service.control.client import ProcessArmControl

            self.control = ProcessArmControl(self._control_config())
        res = self.control.start()
        if not res.ok:
            self.worker.close()
            raise RuntimeError(f"the control process did not start: {res.reason}")
        self._status = self._fresh_status(time.monotonic())
        self.life = _initial_life(self._status)
        self.session = open_service_session(s)
        for name in QUERYABLES:
            self._decls.append(
                self.session.declare_queryable(f"{self.prefix}/{name}", self._on_query(name))
            )
        self._decls.append(
            self.session.declare_subscriber(f"{self.prefix}/estop", self._on_estop_put)
        )
        for name in (
            "measured_js",
            "setpoint_js",
            "measured_cp",
            "setpoint_cp",
            "operating_state",
            "safety",
        ):
            self._pubs[name] = self.session.declare_publisher(f"{self.prefix}/{name}")
        self._decls.append(self.session.liveliness().declare_token(f"{self.prefix}/alive"))
        for target, name in (
            (self._lifecycle_loop, "saroa-lifecycle"),
            (self._prepare_loop, "saroa-prepare"),
            (self._control_loop, "saroa-control"),
            (self._telemetry_loop, "saroa-telemetry"),
            (self._plan_loop, "saroa-plan"),
        ):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._publish_state(self.life.operating_state, self.life.reason)
        LOG.info("saroa serving on %s under %s", s.listen, self.prefix)

    def _control_config(self) -> ControlConfig:
        s = self.settings
        ctx = self._context("bladder")
        home = np.asarray(ctx.kin.ik_one(np.asarray(HOME_TIP_MM)), dtype=np.float64)
        interface = s.bus.interface
        simulated = s.bus.simulated_arm and interface == "virtual"
        return ControlConfig(
            run_dir=str(_run_dir(s)),
            monitor=MonitorSpec("bladder", tip_speed_max_mm_s=s.tip_speed_max_mm_s),
            rate_hz=s.rate_hz,
            interface="unixcan" if interface == "virtual" else interface,
            channel=None if interface == "virtual" else s.bus.channel,
            simulated_arm=simulated,
            q0_rad=tuple(float(v) for v in home),
            node_ids=s.bus.node_ids,
            bitrate_bps=s.bus.bitrate,
            max_bus_load=s.bus.max_bus_load,
            robot_file=str(s.robot_file) if s.robot_file else None,
            driver_options={"feedback_timeout_s": s.bus.feedback_timeout_s},
            # the simulated drives' SYNC-loss reaction: as long as the host's watchdog
            sim_sync_loss_timeout_s=s.bus.feedback_timeout_s,
            realtime=s.realtime,
        )

    def stop(self, reason: str = "shutdown") -> None:
        """Controlled stop of any motion, then close everything; idempotent."""
        if self._stop.is_set():
            return
        op = self.life.op
        if op is not None and self.control is not None:
            # a controlled stop through the table, so the operation gets its final
            self._post(lc.CancelRequest(-1, op.op_id))
            t_end = time.monotonic() + 3.0
            while self.life.op is not None and time.monotonic() < t_end:
                time.sleep(0.01)
        self._stop.set()
        for q in (self._events, self._prepare_q, self._control_q):
            q.put(None)
        with contextlib.suppress(queue.Full):
            self._plan_q.put_nowait(None)
        for t in self._threads:
            t.join(timeout=3.0)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception as exc:  # zenoh teardown must not hide the rest
                self.errors.append(f"undeclare: {exc!r}")
        for p in self._pubs.values():
            with contextlib.suppress(Exception):
                p.undeclare()  # type: ignore[no-untyped-call]
        for data in [*self._ops.values(), *self._closing]:
            self._close_recording(data)
        if self.control is not None:
            try:
                self.control.close()
            except Exception as exc:
                self.errors.append(f"control close: {exc!r}")
        if self.session is not None:
            self.session.close()  # type: ignore[no-untyped-call]
        if self.worker is not None:
            self.worker.close()
        if self.journal is not None:
            self._journal("shutdown", reason=reason)
            self.journal.close()

    def __enter__(self) -> SaroaService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ helpers
    def _context(self, scene: str) -> PlanningContext:
        with self._lock:
            ctx = self._contexts.get(scene)
            if ctx is None:
                if scene in BUILTIN_SCENES:
                    ctx = PlanningContext.open(scene, self.robot)
                elif scene in self.settings.scene_files:
                    ctx = PlanningContext.open(str(self.settings.scene_files[scene]), self.robot)
                else:
                    known = sorted({*BUILTIN_SCENES, *self.settings.scene_files})
                    raise BadInput(f"unknown scene {scene!r}; known: {', '.join(known)}")
                self._contexts[scene] = ctx
            return ctx

    def _scene_file(self, scene: str) -> str | None:
        path = self.settings.scene_files.get(scene)
        return str(path) if path else None

    def _scene_arg(self, scene: str) -> str:
        path = self.settings.scene_files.get(scene)
        return str(path) if path else scene

    def _journal(self, record_type: str, **payload: Any) -> bool:
        """Append a record; a failure is reported to the lifecycle (FAULT, no new work)."""
        if self.journal is None:
            return True
        try:
            self.journal.append(record_type, payload)
            return True
        except Exception as exc:  # the record of truth failed: the lifecycle stops new work
            failed_at_s = time.monotonic()
            self.errors.append(f"journal: {exc!r}")
            LOG.error("journal append failed: %r", exc)
            if not self._stop.is_set():
                self._post(lc.JournalFailed(f"{type(exc).__name__}: {exc}", failed_at_s))
            return False

    def _publish(self, name: str, obj: dict[str, Any] | BaseModel) -> None:
        pub = self._pubs.get(name)
        if pub is None:
            return
        try:
            data = obj.model_dump_json() if isinstance(obj, BaseModel) else json.dumps(obj)
            pub.put(data.encode())
        except Exception as exc:
            self.errors.append(f"publish {name}: {exc!r}")

    def _publish_state(self, state: OperatingState, reason: str) -> None:
        self._publish(
            "operating_state", {"state": state.value, "reason": reason, "t_s": time.monotonic()}
        )

    def _put_update(self, data: OpData, phase: api.UpdatePhase, **fields: Any) -> None:
        """Publish ``operation/<id>``: phase, progress, the time and ``fields``."""
        if self.session is None:
            return
        msg = api.OperationUpdate(
            operation_id=data.op_id,
            phase=phase,
            progress=min(max(data.progress, 0.0), 1.0),
            t_s=time.monotonic(),
            **fields,
        )
        if phase == "final":
            self._last_final = msg
        try:
            self.session.put(
                f"{self.prefix}/operation/{data.op_id}", msg.model_dump_json().encode()
            )
        except Exception as exc:
            self.errors.append(f"put operation/{data.op_id}: {exc!r}")

    def _post(self, event: lc.Event) -> None:
        self._events.put(event)

    def _status_now(self) -> ControlStatus:
        assert self.control is not None
        st = self.control.status()
        self._status = st
        return st

    def _fresh_status(self, after_s: float, wait_s: float = 0.5) -> ControlStatus:
        """A status polled after ``after_s`` (the link polls every 20 ms): what a command
        just did is in it."""
        t_end = time.monotonic() + wait_s
        st = self._status_now()
        while st.t_s < after_s and time.monotonic() < t_end:
            time.sleep(0.005)
            st = self._status_now()
        return st

    def _measured(self, label: str, wait_s: float = CURRENT_STATE_WAIT_S) -> ControlStatus:
        """The latest status with valid feedback, waiting up to ``wait_s`` for one (MoveIt's
        ``waitForCurrentState``); raises :class:`StateStale` naming the feedback's age."""
        t_end = time.monotonic() + wait_s
        st = self._status_now()
        while not (st.alive and st.feedback_ok) and time.monotonic() < t_end:
            time.sleep(0.005)
            st = self._status_now()
        if not (st.alive and st.feedback_ok):
            why = st.feedback_reason if st.alive else st.reason
            raise StateStale(f"{label}: no valid measured state within {wait_s:.1f} s ({why})")
        return st

    def _wait_at_rest(self, timeout_s: float) -> ControlStatus:
        t_end = time.monotonic() + timeout_s
        st = self._status_now()
        while not st.at_rest and time.monotonic() < t_end:
            time.sleep(0.01)
            st = self._status_now()
        return st

    # ------------------------------------------------------------------ zenoh edge
    def _on_query(self, kind: str) -> Any:
        def handler(query: zenoh.Query) -> None:
            if kind == "estop":
                self._estop_first("emergency stop (estop query)")
            try:
                self._accept_query(kind, query)
            except Exception as exc:  # never let an exception escape into zenoh
                LOG.exception("query %s", kind)
                self._reply_err(query, "internal", repr(exc))

        return handler

    def _estop_first(self, reason: str) -> None:
        """The quick stop, before anything is parsed: never refused, never blocks."""
        if self.control is not None:
            try:
                self.control.quick_stop(reason)
            except Exception as exc:  # the drives' own heartbeat consumers stand behind
                self.errors.append(f"quick stop: {exc!r}")

    def _on_estop_put(self, sample: zenoh.Sample) -> None:
        self._estop_first("emergency stop (estop put)")
        note = ""
        try:
            raw = sample.payload.to_bytes()
            api.parse_payload(raw, api.CommandRequest)
        except api.PayloadError as exc:
            note = f"body ignored: {exc.reply.message}"
        except Exception as exc:
            note = f"body ignored: {exc!r}"
        self._post(lc.EstopRequest(None, note=note))

    def _accept_query(self, kind: str, query: zenoh.Query) -> None:
        raw = query.payload.to_bytes() if query.payload is not None else b""
        if kind == "estop":
            note = ""
            try:
                api.parse_payload(raw, api.CommandRequest)
            except api.PayloadError as exc:
                note = f"body ignored: {exc.reply.message}"
            rid = self._remember(query, kind, None)
            self._post(lc.EstopRequest(rid, note=note))
            return
        models: dict[str, type[BaseModel]] = {
            "plan": api.PlanRequest,
            "execute": api.ExecuteRequest,
            "servo_cr": crtk.ServoCrRequest,
            **crtk.MOTIONS,
        }
        model = models.get(kind, api.CommandRequest)
        try:
            body = api.parse_payload(raw, model)
        except api.PayloadError as exc:
            self._journal("request", kind=kind, rejected=exc.reply.message)
            self._reply_err(query, exc.reply.error, exc.reply.message)
            return
        if kind == "state":
            self._reply(query, self.snapshot())
            return
        if len(self._pending) >= MAX_OPEN_REQUESTS:
            self._reply_err(query, "busy", f"{MAX_OPEN_REQUESTS} requests waiting; retry later")
            return
        if kind != "servo_cr":  # 50 Hz increments: the servo operation is journaled instead
            self._journal("request", kind=kind, request=body.model_dump())
        if kind == "plan" or (
            kind == "execute"
            and isinstance(body, api.ExecuteRequest)
            and body.plan is not None
            and body.plan.plan_only
        ):
            rid = self._remember(query, kind, body)
            try:
                self._plan_q.put_nowait(rid)
            except queue.Full:
                self._pending.pop(rid, None)
                self._reply_err(query, "busy", "16 plans waiting; retry later")
            return
        rid = self._remember(query, kind, body)
        op_id = getattr(body, "operation_id", None)
        event: lc.Event
        if kind == "execute":
            assert isinstance(body, api.ExecuteRequest)
            event = lc.ExecuteRequest(rid, uuid.uuid4().hex[:12], preempt=body.preempt)
        elif kind in crtk.MOTIONS:
            event = lc.ExecuteRequest(
                rid, uuid.uuid4().hex[:12], preempt=bool(getattr(body, "preempt", False))
            )
        elif kind == "servo_cr":
            event = lc.ServoRequest(rid, f"servo-{uuid.uuid4().hex[:8]}")
        elif kind == "hold":
            event = lc.HoldRequest(rid)
        elif kind == "recover":
            event = lc.RecoverRequest(rid, f"realign-{uuid.uuid4().hex[:8]}")
        elif kind == "cancel":
            event = lc.CancelRequest(rid, op_id)
        elif kind == "pause":
            event = lc.PauseRequest(rid, op_id)
        elif kind == "resume":
            event = lc.ResumeRequest(rid, op_id)
        elif kind == "enable":
            event = lc.EnableRequest(rid)
        elif kind == "disable":
            event = lc.DisableRequest(rid)
        else:
            event = lc.ResetRequest(rid)
        self._post(event)

    def _remember(self, query: zenoh.Query, kind: str, body: BaseModel | None) -> int:
        rid = next(self._rids)
        self._pending[rid] = _Pending(query, kind, body, time.monotonic())
        return rid

    def _reply(self, query: zenoh.Query, obj: BaseModel) -> None:
        try:
            query.reply(query.key_expr, obj.model_dump_json().encode())
        except Exception as exc:
            self.errors.append(f"reply: {exc!r}")
        _finish(query)

    def _reply_err(self, query: zenoh.Query, error: str, message: str) -> None:
        code = error if error in ERROR_CODES else "internal"
        err = api.ErrorReply(error=code, message=message)
        try:
            query.reply_err(err.model_dump_json().encode())
        except Exception as exc:
            self.errors.append(f"reply_err: {exc!r}")
        _finish(query)

    def _answer(
        self, rid: int, obj: BaseModel | None = None, *, error: tuple[str, str] | None = None
    ) -> None:
        p = self._pending.pop(rid, None)
        if p is None:
            return
        if error is not None:
            self._reply_err(p.query, *error)
        elif obj is not None:
            self._reply(p.query, obj)
        if error is not None or obj is not None:
            LOG.info(
                "%s: %s",
                p.kind,
                f"{error[0]}: {error[1]}" if error is not None else _one_line(obj),
            )

    # ------------------------------------------------------------------ the lifecycle
    def _lifecycle_loop(self) -> None:
        while True:
            event = self._events.get()
            if event is None:
                return
            try:
                life, effects = lc.step(self.life, event, time.monotonic())
                self.life = life
                for effect in effects:
                    self._carry_out(effect)
            except Exception as exc:  # a bug must not silence the service
                LOG.exception("lifecycle step on %r", event)
                self.errors.append(f"lifecycle: {exc!r}")
                rid = getattr(event, "rid", None)
                if isinstance(rid, int):
                    self._answer(rid, error=("internal", repr(exc)))

    def _carry_out(self, effect: lc.Effect) -> None:
        if isinstance(effect, lc.QuickStop):
            self._estop_first(effect.reason)
        elif isinstance(effect, lc.Reply):
            self._reply_effect(effect)
        elif isinstance(effect, lc.Journal):
            fields = dict(effect.fields)
            if effect.record_type == "operation_start":
                data = self._ops.get(str(fields.get("operation_id")))
                if data is not None:
                    rec = data.recorder
                    fields["plan_id"] = data.plan.plan_id if data.plan is not None else None
                    fields["recording"] = str(rec.path) if rec is not None and rec.path else None
            self._journal(effect.record_type, **fields)
        elif isinstance(effect, lc.PublishState):
            if effect.state is OperatingState.ENABLED:
                self._root_cause_held = False  # cleared: the next trip is a new root cause
            self._publish_state(effect.state, effect.reason)
            LOG.info("state %s: %s", effect.state.value, effect.reason)
        elif isinstance(effect, lc.PublishUpdate):
            data = self._ops.get(effect.op_id)
            if data is not None:
                if effect.phase == "accepted":
                    _start_clock(data)  # set by its first start, before this
                self._on_update(data, effect)
        elif isinstance(effect, lc.OperationFinal):
            self._final(effect)
        elif isinstance(effect, lc.OperationRejected):
            self._rejected(effect)
        elif isinstance(effect, lc.Control):
            self._control_q.put(effect)
        elif isinstance(effect, lc.Prepare):
            self._prepare_q.put(effect)
        elif isinstance(effect, lc.ServoStep):
            self._servo_step(effect)

    def _reply_effect(self, r: lc.Reply) -> None:
        if r.error is not None:
            self._answer(r.rid, error=(r.error, r.reason))
            return
        pending = self._pending.get(r.rid)
        if r.kind == "execute" and pending is not None and pending.kind == "servo_cr":
            # the increment that opens a servo operation is acknowledged like every later one
            # (servo_cr answers CommandResponse); its reason names the operation
            why = f"{r.reason}: operation {r.op_id}" if r.ok and r.op_id else r.reason
            self._answer(
                r.rid,
                api.CommandResponse(
                    ok=r.ok, reason=why, operating_state=self.life.operating_state.value
                ),
            )
            return
        if r.kind == "execute":
            plan = self._responses.pop(f"rid:{r.rid}", None)
            self._answer(
                r.rid,
                api.ExecuteResponse(
                    accepted=r.ok,
                    operation_id=r.op_id if r.ok else None,
                    reason=r.reason,
                    plan=plan,
                ),
            )
            return
        self._answer(
            r.rid,
            api.CommandResponse(
                ok=r.ok, reason=r.reason, operating_state=self.life.operating_state.value
            ),
        )

    def _on_update(self, data: OpData, u: lc.PublishUpdate) -> None:
        if u.phase == "paused":
            tau = data.pause_tau_s or 0.0
            seg = data.trajectory
            if seg is not None:
                frac = min(tau / max(seg.duration_s, 1e-9), 1.0)
                data.done_fraction += (1.0 - data.done_fraction) * frac
            data.progress = data.done_fraction
            self._journal(
                "operation_pause_point",
                operation_id=data.op_id,
                progress=data.progress,
                trajectory_time_s=tau,
                hold_joints_rad=[float(v) for v in data.pause_q_rad]
                if data.pause_q_rad is not None
                else None,
            )
        if data.recorder is not None:
            data.recorder.log_operating_state(time.monotonic(), u.phase, u.reason)
        self._put_update(data, u.phase, reason=u.reason)

    # ------------------------------------------------------------------ operations end
    def _final(self, f: lc.OperationFinal) -> None:
        with self._lock:
            data = self._ops.pop(f.op_id, None)
            if data is not None:  # at once: the telemetry thread must not miss a batch
                data.close_at_s = time.monotonic() + RECORD_AFTER_STOP_S
                self._closing.append(data)
        if data is None:
            return
        summary: dict[str, Any] = {}
        if data.summaries:
            summary = merge_summaries(data.summaries)
        summary.update(outcome=f.result, reason=f.reason)
        rec_path = str(data.recorder.path) if data.recorder and data.recorder.path else None
        rec_err = data.recording_error or _recording_error(data.recorder)
        recording = recording_status(
            rec_path,
            enabled=self.settings.record,
            errors=[rec_err] if rec_err else [],
        )
        self._journal(
            "operation_result",
            operation_id=f.op_id,
            kind=f.kind.value,
            result=f.result,
            reason=f.reason,
            safety_event=data.trip,
            safety_findings=list(data.findings),
            summary=summary,
            recording=recording,
        )
        event_msg = _event_msg(data.trip) if data.trip is not None else None
        if data.recorder is not None:
            now = time.monotonic()
            if data.trip is not None:
                data.recorder.log_safety_event(now, str(data.trip.get("reason", "")), "ERROR")
            data.recorder.log_operating_state(now, f.result, f.reason)
        data.progress = 1.0 if f.result == "succeeded" else data.progress
        self._put_update(
            data,
            "final",
            result=f.result,
            reason=f.reason,
            safety_event=event_msg,
            metrics={
                **summary,
                "max_pivot_error_mm": data.max_pivot_error_mm,
                "min_clearance_mm": data.min_clearance_mm
                if np.isfinite(data.min_clearance_mm)
                else None,
                "recording": rec_path,
                "recording_error": rec_err,
                "kind": f.kind.value,
                "segments": data.segment,
                "operating_state": self.life.operating_state.value,
                "operating_state_reason": self.life.reason,
            },
        )
        LOG.info("operation %s %s: %s", f.op_id, f.result, f.reason)

    def _rejected(self, r: lc.OperationRejected) -> None:
        with self._lock:
            data = self._ops.pop(r.op_id, None)
        self._journal("operation_result", operation_id=r.op_id, result="rejected", reason=r.reason)
        if data is None:
            return
        if data.kind is lc.OpKind.REALIGN:
            self._control_q.put("restore_monitor")  # its widened monitor may be in place
        if data.recorder is not None:
            now = time.monotonic()
            if data.recorder.started_s is None:  # rejected before it was accepted
                data.recorder.set_started(now)
            data.recorder.log_operating_state(now, "rejected", r.reason)
            data.close_at_s = now
            with self._lock:
                self._closing.append(data)

    def _close_recording(self, data: OpData) -> None:
        rec, data.recorder = data.recorder, None
        if rec is None:
            return
        try:
            rec.close()
        except Exception as exc:
            self.errors.append(f"recording close: {exc!r}")

    # ------------------------------------------------------------------ preparing
    def _prepare_loop(self) -> None:
        while True:
            job = self._prepare_q.get()
            if job is None:
                return
            try:
                event = self._prepare(job)
            except StateStale as exc:
                event = lc.Prepared(job.op_id, False, str(exc), error="state_stale")
            except OffPivot as exc:
                event = lc.Prepared(job.op_id, False, str(exc), error="faulted")
            except BadInput as exc:
                code = "unknown_scene" if "unknown scene" in str(exc) else "invalid_request"
                event = lc.Prepared(job.op_id, False, str(exc), error=code)
            except Exception as exc:
                LOG.exception("preparing %s", job.op_id)
                event = lc.Prepared(job.op_id, False, repr(exc), error="internal")
            self._post(event)

    def _prepare(self, job: lc.Prepare) -> lc.Prepared:
        if job.what == "execute":
            return self._prepare_execute(job)
        if job.what == "recover":
            return self._prepare_recover(job)
        if job.what == "servo":
            return self._prepare_servo(job)
        return self._prepare_resume(job)

    def _prepare_execute(self, job: lc.Prepare) -> lc.Prepared:
        p = self._pending.get(job.rid)
        body = p.body if p is not None else None
        if body is None:
            return lc.Prepared(job.op_id, False, "the request is gone", error="internal")
        self._wait_at_rest(AT_REST_WAIT_S)  # after a preemption: plan from where it stopped
        if isinstance(body, crtk.InsertRequest):
            return self._prepare_insert(job, body)
        if not isinstance(body, api.ExecuteRequest):
            body = self._crtk_execute(body)
        if body.plan is not None:
            stored, response = self.plan(body.plan)
            self._responses[f"rid:{job.rid}"] = response
            if stored is None:
                return lc.Prepared(job.op_id, False, response.reason)
        else:
            found = self._plans.get(body.plan_id or "")
            if found is None:
                return lc.Prepared(job.op_id, False, f"no plan {body.plan_id!r}", error="not_found")
            stored = found
            self._responses[f"rid:{job.rid}"] = stored.response
        ctx = stored.ctx
        data = OpData(job.op_id, lc.OpKind.MOVE, ctx, plan=stored, plan_response=stored.response)
        why = self._monitor_for(ctx, stored.request.scene)
        if why is not None:
            return lc.Prepared(job.op_id, False, why, error="faulted")
        traj = stored.trajectory
        st = self._measured("start")
        pre = preflight(
            traj, ctx.kin, ctx.scene, self._limits(), st.measured_q_rad, time.monotonic()
        )
        if not pre.ok:
            return lc.Prepared(job.op_id, False, f"preflight: {pre.reason}")
        data.trajectory = traj
        data.spec = self._segment_spec(job.op_id, 1, traj)
        data.recorder = self._recorder(job.op_id, ctx, stored)
        with self._lock:
            self._ops[job.op_id] = data
        return lc.Prepared(
            job.op_id, True, f"{traj.duration_s:.2f} s trajectory", duration_s=traj.duration_s
        )

    def _docked_scene(self, scene: str | None) -> str:
        """The scene a CRTK motion plans in: the one the monitor follows unless named."""
        if scene is not None:
            return scene
        st = self._status if self._status is not None else self._status_now()
        return self._monitor_scene_name(st)

    def _crtk_execute(self, body: BaseModel) -> api.ExecuteRequest:
        """A planned CRTK motion as the execute request it amounts to (a goal resolved
        against the measured state); raises :class:`BadInput` naming what is wrong."""
        scene = self._docked_scene(getattr(body, "scene", None))
        ctx = self._context(scene)
        st = self._measured("start")
        try:
            kind, goal = crtk.goal_for(body, st.measured_q_rad, ctx.kin, ctx.scene.export())
        except crtk.MotionError as exc:
            raise BadInput(str(exc)) from None
        target: api.Target
        if kind == "joints":
            target = api.JointTarget(joints_rad=tuple(float(v) for v in goal))
        else:
            target = api.TipTarget(tip_mm=tuple(float(v) for v in goal))
        plan = api.PlanRequest(
            scene=scene,
            goal=target,
            velocity_scaling=float(getattr(body, "velocity_scaling", 1.0)),
            acceleration_scaling=float(getattr(body, "acceleration_scaling", 1.0)),
        )
        return api.ExecuteRequest(plan=plan, preempt=bool(getattr(body, "preempt", False)))

    def _prepare_insert(self, job: lc.Prepare, body: crtk.InsertRequest) -> lc.Prepared:
        """``insert``: the straight tip path along the shaft, timed and preflighted."""
        scene = self._docked_scene(body.scene)
        ctx = self._context(scene)
        st = self._measured("insert")
        q0 = np.asarray(st.measured_q_rad, dtype=np.float64)
        ins = plan_insertion(q0, float(body.depth_mm), ctx.kin, ctx.scene)
        if not ins.ok:
            return lc.Prepared(job.op_id, False, f"insert: {ins.reason}")
        traj = time_parameterize(
            ins.q_rad,
            ctx.robot,
            ins.tip_mm,
            control_period_s=self.settings.control_period_s,
            velocity_scaling=float(body.velocity_scaling),
            acceleration_scaling=float(body.acceleration_scaling),
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        if not traj.ok:
            return lc.Prepared(job.op_id, False, f"insert: timing: {traj.reason}")
        why = self._monitor_for(ctx, scene)
        if why is not None:
            return lc.Prepared(job.op_id, False, why, error="faulted")
        pre = preflight(traj, ctx.kin, ctx.scene, self._limits(), q0, time.monotonic())
        if not pre.ok:
            return lc.Prepared(job.op_id, False, f"insert: preflight: {pre.reason}")
        data = OpData(job.op_id, lc.OpKind.MOVE, ctx, trajectory=traj)
        data.spec = self._segment_spec(job.op_id, 1, traj)
        data.recorder = self._recorder(job.op_id, ctx, None)
        with self._lock:
            self._ops[job.op_id] = data
        return lc.Prepared(
            job.op_id, True, f"{ins.reason}: {traj.duration_s:.2f} s", duration_s=traj.duration_s
        )

    def _prepare_servo(self, job: lc.Prepare) -> lc.Prepared:
        """The first servo increment: its target, and the servo's start."""
        p = self._pending.get(job.rid)
        body = p.body if p is not None else None
        if not isinstance(body, crtk.ServoCrRequest):
            return lc.Prepared(job.op_id, False, "the request is gone", error="internal")
        scene = self._docked_scene(None)
        ctx = self._context(scene)
        st = self._measured("servo_cr")
        q0 = np.asarray(st.measured_q_rad, dtype=np.float64)
        off_mm = float(ctx.kin.pivot_error_mm(q0[None, :])[0])
        if off_mm > REALIGN_DONE_MM:
            raise OffPivot(
                f"servo_cr: the measured arm is {off_mm:.3f} mm off the trocar pivot "
                f"(> {REALIGN_DONE_MM} mm): send recover first"
            )
        why = self._monitor_for(ctx, scene)
        if why is not None:
            return lc.Prepared(job.op_id, False, why, error="faulted")
        tip0 = ctx.kin.tip_mm(q0[None, :3])[0]
        try:
            tip, q = crtk.servo_target(tip0, body.delta_mm, ctx.kin, ctx.scene)
        except crtk.MotionError as exc:
            return lc.Prepared(job.op_id, False, str(exc), error="invalid_request")
        scale = float(body.speed_scaling)
        data = OpData(job.op_id, lc.OpKind.SERVO, ctx)
        data.servo_spec = ServoSpec(
            segment_id=f"{job.op_id}.1",
            q_target_rad=q,
            qd_max_rad_s=np.asarray(ctx.robot.qd_max_rad_s, dtype=np.float64) * scale,
            qdd_max_rad_s2=np.asarray(ctx.robot.qdd_max_rad_s2, dtype=np.float64),
            deadman_s=crtk.SERVO_DEADMAN_S,
        )
        data.servo_tip_mm = tip
        if self.settings.record:
            data.recorder = self._recorder(job.op_id, ctx, None)
        with self._lock:
            self._ops[job.op_id] = data
        return lc.Prepared(job.op_id, True, "servo started")

    def _servo_step(self, e: lc.ServoStep) -> None:
        """One more servo increment (on the lifecycle thread: IK, a check, a datagram)."""
        p = self._pending.get(e.rid)
        body = p.body if p is not None else None
        data = self._ops.get(e.op_id)
        if (
            not isinstance(body, crtk.ServoCrRequest)
            or data is None
            or data.servo_tip_mm is None
            or self.control is None
        ):
            self._answer(e.rid, error=("not_found", f"no servo {e.op_id} running"))
            return
        try:
            tip, q = crtk.servo_target(
                data.servo_tip_mm, body.delta_mm, data.ctx.kin, data.ctx.scene
            )
        except crtk.MotionError as exc:
            self._answer(e.rid, error=("invalid_request", str(exc)))
            return
        res = self.control.servo_target(f"{e.op_id}.1", q)
        if not res.ok:
            self._answer(e.rid, error=("busy", _result_text(res)))
            return
        data.servo_tip_mm = tip
        self._answer(
            e.rid,
            api.CommandResponse(
                ok=True,
                reason=f"servo target ({tip[0]:.1f}, {tip[1]:.1f}, {tip[2]:.1f}) mm",
                operating_state=self.life.operating_state.value,
            ),
        )

    def _limits(self) -> Any:
        s = self.settings
        return production_limits(s.control_period_s, s.tip_speed_max_mm_s, s.bus.feedback_timeout_s)

    def _segment_spec(
        self, op_id: str, segment: int, traj: Trajectory, *, realign: bool = False
    ) -> SegmentSpec:
        qdd_max = np.asarray([lim.qdd_max_rad_s2 for lim in traj.limits_used], dtype=np.float64)
        return SegmentSpec(
            segment_id=f"{op_id}.{segment}",
            q_rad=np.asarray(traj.q_rad, dtype=np.float64),
            qdd_max_rad_s2=qdd_max,
            control_period_s=traj.control_period_s,
            qd_rad_s=np.asarray(traj.qd_rad_s, dtype=np.float64),
            realignment=realign,
        )

    def _monitor_for(self, ctx: PlanningContext, scene: str) -> str | None:
        """Put the monitor of ``scene`` in place if another one is; why not, or None."""
        st = self._status_now()
        arg = self._scene_arg(scene)
        if st.monitor_scene == arg and not st.monitor_realignment:
            return None
        assert self.control is not None
        res = self.control.configure_monitor(
            MonitorSpec(arg, tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s)
        )
        if not res.ok:
            return f"monitor for scene {scene!r}: {_result_text(res)}"
        self._monitor_scene = arg
        return None

    def _prepare_recover(self, job: lc.Prepare) -> lc.Prepared:
        assert self.control is not None
        st = self._status_now()
        if any(d != "OPERATION ENABLED" for d in st.drive_states):
            # a quick stop leaves the drives in QUICK STOP ACTIVE, holding: back to OPERATION
            # ENABLED (holding the same position) before the realignment can run
            res = self.control.enable(timeout_s=self.settings.bus.enable_timeout_s)
            if not res.ok:
                return lc.Prepared(
                    job.op_id, False, f"recover: cannot re-enable the drives: {_result_text(res)}"
                )
        st = self._wait_at_rest(AT_REST_WAIT_S)
        if not (st.alive and st.feedback_ok):
            why = st.feedback_reason if st.alive else st.reason
            raise StateStale(f"recover: no valid measured state ({why})")
        scene = self._monitor_scene_name(st)
        ctx = self._context(scene)
        q0 = np.asarray(st.measured_q_rad, dtype=np.float64)
        plan = plan_realignment(
            q0,
            ctx.kin,
            ctx.robot,
            control_period_s=self.settings.control_period_s,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        if plan.status is RealignStatus.NOT_NEEDED:
            then = "; send reset" if st.monitor_latched else ""
            return lc.Prepared(job.op_id, False, f"{plan.reason}{then}")
        if not plan.ok or plan.trajectory is None:
            return lc.Prepared(job.op_id, False, plan.reason)
        traj = plan.trajectory
        pre, run_limits = preflight_realignment(
            traj, ctx.kin, ctx.scene, self._limits(), q0, time.monotonic()
        )
        if not pre.ok or run_limits is None:
            return lc.Prepared(job.op_id, False, f"preflight: {pre.reason}")
        assert self.control is not None
        res = self.control.configure_monitor(
            MonitorSpec(
                self._scene_arg(scene),
                tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
                realignment_pivot_error_start_mm=plan.pivot_error_start_mm,
            )
        )
        if not res.ok:
            return lc.Prepared(
                job.op_id, False, f"cannot start the realignment: {_result_text(res)}"
            )
        data = OpData(job.op_id, lc.OpKind.REALIGN, ctx, realign_reason=plan.reason)
        data.trajectory = traj
        data.spec = self._segment_spec(job.op_id, 1, traj, realign=True)
        if self.settings.record:
            data.recorder = self._recorder(job.op_id, ctx, None)
        with self._lock:
            self._ops[job.op_id] = data
        self._journal(
            "realign",
            operation_id=job.op_id,
            strategy=plan.strategy,
            pivot_error_start_mm=plan.pivot_error_start_mm,
            tip_shift_max_mm=plan.tip_shift_max_mm,
            pivot_limit_mm=run_limits.pivot_error_hard_mm,
        )
        return lc.Prepared(
            job.op_id, True, f"realignment: {plan.reason}", duration_s=traj.duration_s
        )

    def _monitor_scene_name(self, st: ControlStatus) -> str:
        """The scene name the current monitor checks (a file path maps back to its name)."""
        for name, path in self.settings.scene_files.items():
            if str(path) == st.monitor_scene:
                return name
        return st.monitor_scene if st.monitor_scene in BUILTIN_SCENES else "bladder"

    def _prepare_resume(self, job: lc.Prepare) -> lc.Prepared:
        data = self._ops.get(job.op_id)
        if data is None or data.plan is None or data.trajectory is None:
            return lc.Prepared(job.op_id, False, "no such paused operation", error="not_found")
        if data.pause_q_rad is None or data.pause_tau_s is None:
            return lc.Prepared(job.op_id, False, "its rest point on the path is unknown")
        st = self._measured("resume")
        req = data.plan.request
        rjob = ResumeJob(
            scene=req.scene,
            scene_path=self._scene_file(req.scene),
            robot=self.robot,
            trajectory=data.trajectory,
            tau_s=data.pause_tau_s,
            q_from_rad=data.pause_q_rad,
            velocity_scaling=req.velocity_scaling,
            acceleration_scaling=req.acceleration_scaling,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        assert self.worker is not None
        plan = self.worker.submit_resume(rjob).result(timeout=60.0)
        if plan.status is ResumeStatus.AT_GOAL:
            goal_q = data.trajectory.q_rad[-1]
            off_rad = float(np.max(np.abs(np.asarray(st.measured_q_rad) - goal_q)))
            if off_rad > AT_GOAL_TOLERANCE_RAD:
                return lc.Prepared(
                    job.op_id,
                    False,
                    f"resume: paused at the goal, but the arm is {off_rad:.4f} rad from it "
                    f"(> {AT_GOAL_TOLERANCE_RAD} rad); still paused",
                )
            return lc.Prepared(job.op_id, True, f"at the goal: {plan.reason}", at_goal=True)
        if not plan.ok or plan.trajectory is None:
            return lc.Prepared(job.op_id, False, plan.reason)
        traj = plan.trajectory
        pre = preflight(
            traj, data.ctx.kin, data.ctx.scene, self._limits(), st.measured_q_rad, time.monotonic()
        )
        if not pre.ok:
            return lc.Prepared(job.op_id, False, f"resume preflight: {pre.reason}")
        data.next_segment = (traj, self._segment_spec(job.op_id, job.segment, traj))
        return lc.Prepared(job.op_id, True, plan.reason, duration_s=traj.duration_s)

    def _recorder(
        self,
        op_id: str,
        ctx: PlanningContext,
        stored: StoredPlan | None,
    ) -> OperationRecorder | None:
        """The operation's recording with its scene and plan, opened while it is prepared;
        its clock starts when the operation is accepted (:meth:`OperationRecorder.set_started`),
        each segment's timed trajectory is logged when it starts (:meth:`_log_planned`), and
        the telemetry thread logs every control cycle (:meth:`_on_telemetry`)."""
        if not self.settings.record:
            return None
        rec = OperationRecorder(
            self.settings.recordings_dir, op_id, kinematics=ctx.kin, limits=self._limits()
        )
        try:
            from planning import cspace

            mesh = cspace.map_boundary(ctx.scene, ctx.kin, 3000)
            rec.log_scene(ctx.scene, mesh)
            if stored is not None:
                rec.log_roadmap(
                    stored.roadmap_nodes,
                    stored.roadmap_edges,
                    space="joint" if stored.request.planner == "joint" else "position",
                )
                rec.log_plan(stored.result)
        except Exception as exc:  # recording is best effort; the final names a failure
            self.errors.append(f"recording setup: {exc!r}")
        return rec

    # ------------------------------------------------------------------ plans
    def _plan_loop(self) -> None:
        while True:
            rid = self._plan_q.get()
            if rid is None:
                return
            p = self._pending.get(rid)
            if p is None:
                continue
            try:
                body = p.body
                if isinstance(body, api.ExecuteRequest):  # plan_only
                    assert body.plan is not None
                    _, response = self.plan(body.plan)
                    self._answer(
                        rid,
                        api.ExecuteResponse(
                            accepted=False,
                            reason="plan_only: planned, not executed"
                            if response.status == PlanStatus.SUCCESS.value
                            else response.reason,
                            plan=response,
                        ),
                    )
                else:
                    assert isinstance(body, api.PlanRequest)
                    _, response = self.plan(body)
                    self._answer(rid, response)
            except StateStale as exc:
                self._answer(rid, error=("state_stale", str(exc)))
            except OffPivot as exc:
                self._answer(rid, error=("faulted", str(exc)))
            except BadInput as exc:
                code = "unknown_scene" if "unknown scene" in str(exc) else "invalid_request"
                self._answer(rid, error=(code, str(exc)))
            except Exception as exc:
                LOG.exception("plan")
                self._answer(rid, error=("internal", repr(exc)))

    def _measured_start(self, ctx: PlanningContext) -> tuple[FloatArray, Trajectory | None]:
        """Where a plan from the measured state starts: q1..q3 on the pivot constraint, and
        the convergence onto it that comes first when the arm rests slightly off it (a quick
        stop leaves it so; up to :data:`ABSORB_PIVOT_MM`), else None."""
        st = self._measured("start")
        q = np.asarray(st.measured_q_rad, dtype=np.float64)
        off_mm = float(ctx.kin.pivot_error_mm(q[None, :])[0])
        if off_mm <= REALIGN_DONE_MM:
            return q[:3], None
        if off_mm > ABSORB_PIVOT_MM:
            raise OffPivot(
                f"start: the measured arm is {off_mm:.3f} mm off the trocar pivot "
                f"(> {ABSORB_PIVOT_MM} mm, more than the start of a move absorbs): send recover"
            )
        rp = plan_realignment(
            q,
            ctx.kin,
            ctx.robot,
            control_period_s=self.settings.control_period_s,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        if not rp.ok or rp.trajectory is None:
            raise OffPivot(
                f"start: {off_mm:.3f} mm off the pivot, no convergence: {rp.reason}; send recover"
            )
        return np.asarray(rp.trajectory.q_rad[-1][:3]), rp.trajectory

    def _resolve_q3(
        self, ctx: PlanningContext, target: api.Target | None, label: str
    ) -> FloatArray:
        if target is None:
            return self._measured_start(ctx)[0]
        if isinstance(target, api.TipTarget):
            try:
                return np.asarray(ctx.kin.ik_one(np.asarray(target.tip_mm))[:3])
            except ValueError as exc:
                raise BadInput(f"{label}: {exc}") from exc
        q = np.asarray(target.joints_rad, dtype=np.float64)
        f, g = ctx.kin.wrist_angles_rad(q[None, :3])
        if abs(f[0] - q[3]) > 0.01 or abs(g[0] - q[4]) > 0.01:
            raise BadInput(
                f"{label}: joints_rad breaks the pivot constraint: q4, q5 should be "
                f"{f[0]:.4f}, {g[0]:.4f} rad, got {q[3]:.4f}, {q[4]:.4f}"
            )
        return q[:3]

    def plan(self, req: api.PlanRequest) -> tuple[StoredPlan | None, api.PlanResponse]:
        """Plan and time a request in the planning process; store it for ``execute``."""
        ctx = self._context(req.scene)
        converge: Trajectory | None = None
        if req.start is None:
            q_start, converge = self._measured_start(ctx)
        else:
            q_start = self._resolve_q3(ctx, req.start, "start")
        q_goal = self._resolve_q3(ctx, req.goal, "goal")
        path = self.settings.scene_files.get(req.scene)
        job = PlanJob(
            scene=req.scene,
            scene_path=str(path) if path else None,
            robot=self.robot,
            planner=req.planner,
            seed=req.seed,
            q_start_rad=q_start,
            q_goal_rad=q_goal,
            control_period_s=self.settings.control_period_s,
            velocity_scaling=req.velocity_scaling,
            acceleration_scaling=req.acceleration_scaling,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        assert self.worker is not None
        t0 = time.monotonic()
        try:
            out = self.worker.submit(job).result(timeout=PLAN_TIMEOUT_S)
        except TimeoutError:  # concurrent.futures' TimeoutError is the builtin one (3.11)
            return None, api.PlanResponse(
                status="planning_timeout",
                reason=f"the planning process did not answer within {PLAN_TIMEOUT_S:.0f} s "
                "(a first roadmap build on a starved machine); nothing was executed: plan again",
                planner=req.planner,
                scene=req.scene,
                planning_time_s=time.monotonic() - t0,
            )
        res, traj = out.result, out.trajectory
        base = dict(planner=req.planner, scene=req.scene, planning_time_s=out.planning_time_s)
        if not res.ok:
            return None, api.PlanResponse(status=res.status.value, reason=res.reason, **base)
        if traj is None or not traj.ok:
            why = traj.reason if traj is not None else "no trajectory"
            return None, api.PlanResponse(status="timing_failed", reason=why, **base)
        reason = res.reason
        if converge is not None:  # the convergence onto the pivot first, then the move
            traj = join(converge, traj)
            reason = (
                f"{reason}; starts with a {converge.duration_s:.2f} s convergence onto the pivot"
            )
        plan_id = uuid.uuid4().hex[:12]
        step = max(len(res.q_rad) // 50, 1)
        samples = [
            api.PathSample(
                joints_rad=tuple(float(v) for v in q),
                tip_mm=tuple(float(v) for v in x),
            )
            for q, x in zip(res.q_rad[::step], res.tip_mm[::step], strict=True)
        ]
        response = api.PlanResponse(
            status=PlanStatus.SUCCESS.value,
            reason=reason,
            plan_id=plan_id,
            duration_s=traj.duration_s,
            n_setpoints=len(traj.t_s),
            metrics=out.metrics,
            path=samples,
            trajectory=trajectory_json(traj) if req.include_trajectory else None,
            **base,
        )
        stored = StoredPlan(
            plan_id, req, ctx, traj, response, res, out.roadmap_nodes, out.roadmap_edges
        )
        with self._lock:
            self._plans[plan_id] = stored
            while len(self._plans) > PLANS_KEPT:
                self._plans.popitem(last=False)
        return stored, response

    # ------------------------------------------------------------------ the control thread
    def _control_loop(self) -> None:
        while True:
            job = self._control_q.get()
            if job is None:
                return
            try:
                event = self._control_call(job)
            except Exception as exc:
                LOG.exception("control call %r", job)
                call = job.call if isinstance(job, lc.Control) else job
                op_id = job.op_id if isinstance(job, lc.Control) else None
                event = lc.ControlDone(call, False, f"internal error: {exc!r}", op_id=op_id)
            if event is not None:
                self._post(event)

    def _control_call(self, job: lc.Control | str) -> lc.ControlDone | None:
        assert self.control is not None
        c = self.control
        if isinstance(job, str):  # housekeeping: the normal monitor back after a rejected realign
            if job == "restore_monitor":
                st = self._status_now()
                if st.monitor_realignment:
                    c.configure_monitor(
                        MonitorSpec(st.monitor_scene, self.settings.tip_speed_max_mm_s)
                    )
            return None
        if job.call == "enable":
            res = c.enable(timeout_s=self.settings.bus.enable_timeout_s)
            st = self._fresh_status(time.monotonic())
            cause = _cause_reason(st)
            return lc.ControlDone(
                "enable",
                res.ok,
                _result_text(res) if not res.ok else (cause or res.reason),
                latched=st.monitor_latched,
            )
        if job.call == "disable":
            res = c.disable()
            return lc.ControlDone("disable", res.ok, _result_text(res))
        if job.call == "reset":
            if not self._journal("reset_requested"):
                return lc.ControlDone("reset", False, "journal unavailable: free its storage")
            st = self._wait_at_rest(AT_REST_WAIT_S)
            if st.alive and st.feedback_ok and st.pivot_error_mm > ABSORB_PIVOT_MM:
                # a reset would report ENABLED and every move from here would be refused
                return lc.ControlDone(
                    "reset",
                    False,
                    f"the forceps axis is {st.pivot_error_mm:.2f} mm off the trocar pivot "
                    f"(> {ABSORB_PIVOT_MM} mm, more than the start of a move absorbs): "
                    "send recover",
                )
            res = c.reset()
            if res.ok:  # the state answered next says unlatched (the link polls every 20 ms)
                self._fresh_status(time.monotonic())
            return lc.ControlDone("reset", res.ok, res.reason if res.ok else _result_text(res))
        if job.call in ("end_realign", "restore_monitor"):
            st = self._status_now()
            if job.call == "restore_monitor":
                if st.monitor_realignment:
                    c.configure_monitor(
                        MonitorSpec(st.monitor_scene, self.settings.tip_speed_max_mm_s)
                    )
                return lc.ControlDone("restore_monitor", True, "", op_id=job.op_id)
            pivot = st.pivot_error_mm
            if not st.monitor_latched and not st.monitor_realignment:
                return lc.ControlDone(
                    "end_realign",
                    True,
                    f"realigned (pivot error {pivot:.3f} mm); enabled, holding position",
                )
            res = c.reset()
            if res.ok:  # the recover's final and the state after it say unlatched
                self._fresh_status(time.monotonic())
            return lc.ControlDone(
                "end_realign",
                res.ok,
                f"realigned (pivot error {pivot:.3f} mm); reset: enabled, holding position"
                if res.ok
                else _result_text(res),
            )
        data = self._ops.get(job.op_id or "")
        if data is None:
            return lc.ControlDone(
                job.call, False, f"operation {job.op_id} is gone", op_id=job.op_id
            )
        seg_id = f"{data.op_id}.{data.segment}"
        if job.call == "start":
            return self._start(data)
        if job.call == "pause":
            res = c.pause(seg_id)
            why = (
                f"controlled stop of {data.op_id} to pause requested"
                if res.ok
                else (f"too late to pause {data.op_id}: {res.reason}")
            )
            return lc.ControlDone("pause", res.ok, why, op_id=job.op_id)
        if job.call == "cancel":
            res = c.cancel(seg_id)
            why = (
                f"{data.op_id}: controlled stop requested"
                if res.ok
                else f"{data.op_id}: {res.reason}"
            )
            return lc.ControlDone("cancel", res.ok, why, op_id=job.op_id)
        return lc.ControlDone(job.call, False, f"unknown control call {job.call}", op_id=job.op_id)

    def _start(self, data: OpData) -> lc.ControlDone:
        """Start the operation's prepared segment (a resume's remainder: the next one)."""
        assert self.control is not None
        _start_clock(data)  # the operation's time 0: its first segment's start (not accepted,
        # which is published once the start is answered: the first cycles would precede it)
        if data.servo_spec is not None:
            res = self.control.start_servo(data.servo_spec)
            why = "servo started" if res.ok else _result_text(res)
            return lc.ControlDone("start", res.ok, why, op_id=data.op_id)
        nxt = data.next_segment
        spec = nxt[1] if nxt is not None else data.spec
        traj = nxt[0] if nxt is not None else data.trajectory
        assert spec is not None and traj is not None
        seg_no = int(spec.segment_id.rpartition(".")[2])
        if data.recorder is not None:  # before the start: its first rows may come at once
            entity = "trajectory" if seg_no == 1 else f"trajectory/segment_{seg_no}"
            with self._lock:
                data.planned_unlogged[spec.segment_id] = (traj, entity)
        res = self.control.start_segment(spec)
        if not res.ok:
            with self._lock:
                data.planned_unlogged.pop(spec.segment_id, None)
            return lc.ControlDone("start", False, _result_text(res), op_id=data.op_id)
        if nxt is not None:  # the remainder is the segment now
            data.trajectory, data.spec, data.next_segment = traj, spec, None
            data.segment = seg_no
            data.pause_q_rad = data.pause_tau_s = None
        return lc.ControlDone(
            "start", True, f"{traj.duration_s:.2f} s trajectory", op_id=data.op_id
        )

    # ------------------------------------------------------------------ telemetry
    def _telemetry_loop(self) -> None:
        period = self.settings.state_period_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._telemetry_once()
            except Exception as exc:
                self.errors.append(f"telemetry: {exc!r}")
                LOG.exception("telemetry")
            next_t += period
            self._stop.wait(max(next_t - time.monotonic(), 0.0))

    def _telemetry_once(self) -> None:
        assert self.control is not None
        events = self.control.events()
        batch = self.control.telemetry()
        st = self._status_now()
        if len(batch):
            self._on_telemetry(batch)
        for ev in events:
            self._on_control_event(ev)
        now = time.monotonic()
        if now - self._last_js_s >= self.settings.state_period_s:
            self._last_js_s = now
            self._publish(
                "measured_js",
                api.JointStateMsg(
                    t_s=st.measured_t_s if np.isfinite(st.measured_t_s) else now,
                    position_rad=[float(v) if np.isfinite(v) else None for v in st.measured_q_rad],
                    velocity_rad_s=[float(v) for v in st.measured_qd_rad_s]
                    if st.qd_known
                    else None,
                ),
            )
            if st.last_setpoint_rad is not None and st.segment_id is not None:
                self._publish(
                    "setpoint_js",
                    api.JointStateMsg(
                        t_s=now, position_rad=[float(v) for v in st.last_setpoint_rad]
                    ),
                )
            self._publish_cartesian(st, now)
        op = self.life.op
        if op is not None and op.phase is lc.OpPhase.RUNNING:
            data = self._ops.get(op.op_id)
            if data is not None and st.segment_id == f"{op.op_id}.{data.segment}":
                data.progress = (
                    data.done_fraction + (1.0 - data.done_fraction) * st.segment_progress
                )
                if now - data.last_progress_s >= self.settings.progress_period_s:
                    data.last_progress_s = now
                    self._put_update(data, "progress")
                step = int(data.progress * 10)
                if step > data.progress_journaled:  # the journal's trace for a kill -9
                    data.progress_journaled = step
                    self._journal(
                        "operation_progress",
                        operation_id=op.op_id,
                        progress=round(data.progress, 3),
                    )
        with self._lock:
            due = [d for d in self._closing if d.close_at_s is not None and now >= d.close_at_s]
            self._closing = [d for d in self._closing if d not in due]
        for d in due:
            self._close_recording(d)

    def _publish_cartesian(self, st: ControlStatus, now: float) -> None:
        """``measured_cp`` / ``setpoint_cp`` (tip and forceps axis), and the state's tip,
        pivot error and nearest surface (every :data:`NEAREST_PERIOD_S`)."""
        scene = self._monitor_scene_name(st)
        ctx = self._contexts.get(scene)
        if ctx is None:
            return
        q = np.asarray(st.measured_q_rad, dtype=np.float64)
        if not np.all(np.isfinite(q)):
            return
        tip, _wrist, d = ctx.kin.forward5(q[None, :])
        pivot = float(ctx.kin.pivot_error_mm(q[None, :])[0])
        cart = api.CartesianMsg(
            t_s=st.measured_t_s if np.isfinite(st.measured_t_s) else now,
            tip_mm=tuple(float(v) for v in tip[0]),
            direction=tuple(float(v) for v in d[0]),
            pivot_error_mm=pivot,
        )
        self._publish("measured_cp", cart)
        if st.last_setpoint_rad is not None and st.segment_id is not None:
            sp = np.asarray(st.last_setpoint_rad, dtype=np.float64)
            stip, _w, sd = ctx.kin.forward5(sp[None, :])
            self._publish(
                "setpoint_cp",
                api.CartesianMsg(
                    t_s=now,
                    tip_mm=tuple(float(v) for v in stip[0]),
                    direction=tuple(float(v) for v in sd[0]),
                    pivot_error_mm=float(ctx.kin.pivot_error_mm(sp[None, :])[0]),
                ),
            )
        nearest = self._nearest
        if now - self._nearest_s >= NEAREST_PERIOD_S:
            self._nearest_s = now
            model = self._models.get(scene)
            if model is None:
                model = self._models[scene] = safety_model(ctx.kin, ctx.scene)
            t = (float(tip[0, 0]), float(tip[0, 1]), float(tip[0, 2]))
            clear = model.clearance.exact(t, pivot)
            if clear:
                name = min(clear, key=lambda k: clear[k])
                nearest = (name, float(clear[name]))
        self._nearest = nearest
        self._cart = (cart, scene)

    def _on_telemetry(self, b: TelemetryBatch) -> None:
        ids = b.segment_id
        with self._lock:
            targets = list(self._ops.values()) + list(self._closing)
        ids = ids.astype(str)
        idle = ids == ""
        for data in targets:
            sel = np.char.startswith(ids, f"{data.op_id}.")
            if data.close_at_s is not None or data.op_id in self._ops:
                # while paused, and for RECORD_AFTER_STOP_S after its stop: the idle rows too
                sel = sel | idle
            mine = np.flatnonzero(sel)
            if mine.size == 0 or data.started_s <= 0.0:
                continue
            if data.op_id in self._ops:
                piv = b.pivot_error_mm[mine]
                piv = piv[np.isfinite(piv)]
                if piv.size:
                    data.max_pivot_error_mm = max(data.max_pivot_error_mm, float(np.max(piv)))
                clear = self._clearance(data, b.measured_rad[mine[:: max(mine.size // 10, 1)]])
                if clear is not None:
                    data.min_clearance_mm = min(data.min_clearance_mm, clear)
            if data.recorder is not None:
                self._record_cycles(data, b, mine)

    def _record_cycles(self, data: OpData, b: TelemetryBatch, mine: NDArray[np.intp]) -> None:
        """Rows ``mine`` of the batch into the operation's recording, one row per control
        cycle (the idle rows only from its start to :data:`RECORD_AFTER_STOP_S` after its
        final), and the timed trajectory of each segment whose first rows are here."""
        rec = data.recorder
        assert rec is not None
        t = b.t_s[mine]
        keep = t >= data.started_s
        if data.close_at_s is not None:
            keep &= t <= data.close_at_s
        rows = mine[keep]
        if rows.size == 0:
            return
        self._log_planned(data, b, rows)
        rec.log_cycles(
            t_s=b.t_s[rows],
            setpoint_rad=b.setpoint_rad[rows],
            measured_rad=b.measured_rad[rows],
            pivot_error_mm=b.pivot_error_mm[rows],
            clearance_mm=b.clearance_mm[rows],
            kind=b.kind[rows],
        )

    def _log_planned(self, data: OpData, b: TelemetryBatch, rows: NDArray[np.intp]) -> None:
        """Each started segment's timed trajectory, on the time its first setpoint went out:
        sample ``k`` goes out at the segment's cycle ``k``, one control period apart."""
        rec = data.recorder
        if rec is None or not data.planned_unlogged:
            return
        with self._lock:
            waiting = list(data.planned_unlogged.items())
        ids = b.segment_id[rows].astype(str)
        for seg_id, (traj, entity) in waiting:
            at = np.flatnonzero(ids == seg_id)
            if at.size == 0:
                continue
            i = int(rows[at[0]])
            start_s = float(b.t_s[i]) - max(int(b.cycle[i]), 0) * self.settings.control_period_s
            rec.log_trajectory(
                traj.t_s, traj.q_rad, traj.qd_rad_s, traj.qdd_rad_s2, entity=entity, start_s=start_s
            )
            with self._lock:
                data.planned_unlogged.pop(seg_id, None)

    def _clearance(self, data: OpData, q_rows: FloatArray) -> float | None:
        """The smallest exact tip/shaft clearance over these measured configurations, mm."""
        if data.model is None:
            data.model = safety_model(data.ctx.kin, data.ctx.scene)
        model = data.model
        best: float | None = None
        for q in q_rows:
            if not np.all(np.isfinite(q)):
                continue
            tip, wrist, d = model.arm.forward5([float(v) for v in q])
            pivot = model.arm.pivot_error_mm(wrist, d)
            c = min(model.clearance.exact(tip, pivot).values(), default=float("nan"))
            if np.isfinite(c):
                best = c if best is None else min(best, c)
        return best

    def _on_control_event(self, ev: ControlEvent) -> None:
        if ev.kind is EventKind.SEGMENT_ENDED:
            op_id = (ev.segment_id or "").rpartition(".")[0]
            data = self._ops.get(op_id)
            if data is not None:
                if ev.summary is not None:
                    data.summaries.append(ev.summary)
                if ev.trip is not None and data.trip is None:
                    data.trip, data.findings = ev.trip, ev.findings
                    self._record_safety(ev.trip)
                if ev.stop_tau_s is not None and ev.stop_q_rad is not None:
                    data.pause_tau_s, data.pause_q_rad = ev.stop_tau_s, np.asarray(ev.stop_q_rad)
            outcome = ev.outcome.value if ev.outcome is not None else "failed"
            self._post(lc.SegmentEnded(op_id, outcome, ev.reason))  # type: ignore[arg-type]
        elif ev.kind is EventKind.SAFETY_TRIP:
            if ev.trip is not None:
                self._record_safety(ev.trip)
            if ev.while_idle:
                self._post(lc.Tripped(ev.reason))
        elif ev.kind is EventKind.SAFETY_WARNING:
            for f in ev.findings:
                self._publish("safety", _event_msg(f))
        elif ev.kind is EventKind.CONTROL_LOST:
            self._post(lc.ControlLost(ev.reason))
        elif ev.kind in (
            EventKind.LINK_LOST,
            EventKind.ORPHAN_QUICK_STOP,
            EventKind.MONITOR_CHANGED,
        ):
            self._journal(ev.kind.value, reason=ev.reason, t_s=ev.t_s)

    def _record_safety(self, trip: dict[str, Any]) -> None:
        msg = _event_msg(trip)
        if not self._root_cause_held:  # the root cause stays until the fault is cleared
            self._last_event = msg
            self._root_cause_held = True
        self._publish("safety", msg)
        self._journal("safety_event", event=trip)

    # ------------------------------------------------------------------ state
    def snapshot(self) -> api.StateSnapshot:
        """The ``state`` reply (from the latest control status; never blocks)."""
        st = self._status if self._status is not None else self._status_now()
        life = self.life
        op = life.op
        cart, scene = self._cart if self._cart is not None else (None, None)
        nearest = self._nearest
        ctx = self._contexts.get(scene) if scene is not None else None
        port = [float(v) for v in ctx.kin.port_mm] if ctx is not None else None
        return api.StateSnapshot(
            operating_state=life.operating_state.value,
            reason=life.reason,
            t_s=time.monotonic(),
            measured_joints_rad=[float(v) if np.isfinite(v) else None for v in st.measured_q_rad],
            setpoint_joints_rad=[float(v) for v in st.last_setpoint_rad]
            if st.last_setpoint_rad is not None
            else None,
            operation_id=op.op_id if op is not None and op.accepted else None,
            fault_latched=st.monitor_latched or life.arm is lc.Arm.FAULT,
            last_safety_event=self._last_event,
            tip_mm=list(cart.tip_mm) if cart is not None else None,
            pivot_error_mm=cart.pivot_error_mm if cart is not None else None,
            nearest_surface=nearest[0] if nearest is not None else None,
            nearest_surface_mm=nearest[1]
            if nearest is not None and np.isfinite(nearest[1])
            else None,
            scene=scene,
            port_mm=port,
            realtime=st.realtime.to_json(),
            last_final=self._last_final,
        )


def _run_dir(s: ServiceSettings) -> Path:
    """The folder the control process is found by: the data folder, or the journal's folder
    when the journal lives elsewhere (the journal's owner owns the arm, as ``serve``'s lock
    says: ``service.serve_main.lock_paths``)."""
    data = s.data_dir.resolve()
    if s.journal_path.resolve().is_relative_to(data):
        return data
    return s.journal_path.parent.resolve()


def _finish(query: zenoh.Query) -> None:
    """The query's last reply is out: finalize it now (a client's default consolidation
    waits for the final; dropping our reference later, when some thread lets go of it, could
    hold the reply back until the client's timeout)."""
    with contextlib.suppress(Exception):
        query.drop()  # type: ignore[no-untyped-call]


def _initial_life(st: ControlStatus) -> lc.Life:
    """The lifecycle's first state, from the arm as the control process has it: a new one
    comes up disabled; one taken over from a service that died holds the arm (latched; the
    drives OPERATION ENABLED or, after the stop, QUICK STOP ACTIVE: powered, holding)."""
    from drivers.base import Lifecycle

    holding = ("OPERATION ENABLED", "QUICK STOP ACTIVE")
    powered = bool(st.drive_states) and all(d in holding for d in st.drive_states)
    if st.lifecycle is not Lifecycle.ACTIVE and not powered:
        return lc.Life()
    if st.monitor_latched:
        cause = (st.monitor_cause or {}).get("reason", "latched")
        return lc.Life(
            arm=lc.Arm.FAULT,
            reason=f"took the arm over from a previous service, holding; safety latched: "
            f"{cause}; send reset",
        )
    return lc.Life(arm=lc.Arm.ENABLED, reason="took the arm over, enabled, holding position")


def _result_text(res: ControlResult) -> str:
    """A control result as one reason naming the next step."""
    nxt = f"; {res.next_step}" if res.next_step and res.next_step not in res.reason else ""
    return f"{res.reason}{nxt}"


def _cause_reason(st: ControlStatus) -> str:
    if not st.monitor_latched:
        return ""
    cause = st.monitor_cause or {}
    return str(cause.get("reason", "latched"))


def _start_clock(data: OpData) -> None:
    """The operation's start on ``time.monotonic()``, once; its recording's clock with it
    (the recorder was opened while the operation was prepared)."""
    if data.started_s > 0.0:
        return
    data.started_s = time.monotonic()
    if data.recorder is not None:
        data.recorder.set_started(data.started_s)


def _recording_error(rec: OperationRecorder | None) -> str | None:
    if rec is None:
        return None
    errs = getattr(rec, "errors", None)
    return "; ".join(errs[:3]) if errs else None


def _one_line(obj: BaseModel | None) -> str:
    if obj is None:
        return ""
    d = obj.model_dump()
    for key in ("reason", "message", "status"):
        if d.get(key):
            return str(d[key])
    return type(obj).__name__


def _event_msg(e: dict[str, Any]) -> api.SafetyEventMsg:
    def num(x: Any) -> float | None:
        try:
            v = float(x)
        except (TypeError, ValueError):
            return None
        return v if np.isfinite(v) else None

    return api.SafetyEventMsg(
        check=str(e.get("check", "")),
        severity=str(e.get("severity", "")),
        value=num(e.get("value")),
        limit=num(e.get("limit")),
        t_s=num(e.get("t_s")) or 0.0,
        joint=e.get("joint"),
        surface=e.get("surface"),
        reason=str(e.get("reason", "")),
    )


def serve_forever(settings: ServiceSettings) -> int:
    """Run until SIGTERM/SIGINT; then a controlled stop and exit code 0."""
    import signal

    svc = SaroaService(settings)
    done = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        del frame
        LOG.info("signal %d: controlled stop", signum)
        done.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    svc.start()
    print(json.dumps({"serving": settings.listen, "key_prefix": svc.prefix}), flush=True)
    while not done.wait(0.5):
        pass
    svc.stop("signal")
    return 0


def recordings_in(path: Path) -> list[Path]:
    """The ``.rrd`` files under a recordings folder, oldest first."""
    return sorted(path.glob("*.rrd"))
