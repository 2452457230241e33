"""``saroa serve``: the long-running plan-and-execute service over zenoh.

One process holds a zenoh session (listen endpoint, multicast scouting off), the arm driver
(by default the virtual bus with the simulated arm in-process), the planners with roadmaps
cached per scene, the safety monitor, the streaming loop, rerun recordings and the journal.

Threads: zenoh's callbacks only parse and hand work to a bounded queue (or answer the
instant commands: ``state``, ``cancel``, ``pause``, ``estop``); one worker thread plans and
starts executions (and resumes paused ones); the SYNC cycle streams; a supervisor thread
publishes state and progress and closes finished operations.

An operation runs to its final result through one or more segments: ``pause`` is the
controlled stop along the path (:mod:`safety.stop_ramp`) that leaves the operation open,
PAUSED, holding on the path under the idle monitor; ``resume`` re-times the rest of the same
path from rest (:mod:`planning.resume`, in the planning process), preflights it from the
measured state and streams it as the next segment; ``cancel`` or ``estop`` while paused end
the operation cancelled, and a monitor trip while paused ends it stopped by safety (CRTK's
pause/resume; the dVRK's arms hold position while paused).

Every request gets a reply or a structured error; none can stop the service.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import enum
import gc
import json
import logging
import queue
import threading
import time
import uuid
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray
from pydantic import BaseModel

from drivers.base import MeasuredState
from planning.kinematics import SaroaKinematics
from planning.planner import PlanStatus
from planning.realign import DONE_MM as REALIGN_DONE_MM
from planning.realign import RealignStatus, plan_realignment
from planning.resume import ResumeStatus
from planning.robot import RobotDescription, load_robot
from planning.scene import BUILTIN_SCENES
from planning.timing import Trajectory, trajectory_json
from safety.checks import safety_model
from safety.events import SafetyEvent
from safety.realign import preflight_realignment
from service import api
from service.arm_rig import ArmRig, open_rig
from service.journal import Journal
from service.plan_worker import PlanJob, PlanWorker, ResumeJob
from service.planning_job import BadInput, PlanningContext
from service.recording import OperationRecorder
from service.run_job import gc_frozen, wait_for_feedback
from service.safety_shell import SafetyShell
from service.settings import ServiceSettings
from service.streamer import Execution, ExecutionResult, Outcome, merge_summaries
from service.zenoh_edge import open_session

FloatArray = NDArray[np.float64]
LOG = logging.getLogger("saroa.service")

# A valid resting configuration for the simulated arm when the service starts (the bladder
# scene's default start, reachable within all limits); a real arm reports its own.
HOME_TIP_MM = (810.0, 0.0, -360.0)


AT_GOAL_TOLERANCE_RAD = 0.005
"""A paused operation with nothing left to move succeeds on resume only with every joint
this close to the goal (the streamer's settle tolerance)."""

CLOSED_RECORDERS_MAX = 4096
"""Closed recordings kept alive while the drives are enabled (a few kB each)."""

QUERYABLES = (
    "plan",
    "execute",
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


class StateStale(RuntimeError):
    """A request needs the arm's measured state, and no valid one came in time."""


class OffPivot(RuntimeError):
    """A plan from the measured state, with the forceps axis off the trocar pivot."""


class OperatingState(enum.Enum):
    """CRTK-style operating state."""

    DISABLED = "DISABLED"
    ENABLED = "ENABLED"
    BUSY = "BUSY"
    PAUSED = "PAUSED"
    FAULT = "FAULT"


@dataclass
class StoredPlan:
    """A plan kept for a later ``execute`` by id; or a realignment (``kind="realign"``,
    no request, response or planner result: see :meth:`SaroaService.recover`)."""

    plan_id: str
    request: api.PlanRequest | None
    ctx: PlanningContext
    trajectory: Trajectory
    response: api.PlanResponse | None
    result: Any
    roadmap_nodes: FloatArray
    roadmap_edges: NDArray[np.int_]
    kind: str = "plan"


@dataclass
class Operation:
    """A running or finished execution."""

    operation_id: str
    plan: StoredPlan
    execution: Execution
    shell: SafetyShell
    recorder: OperationRecorder | None
    started_s: float
    last_progress_s: float = 0.0
    result: ExecutionResult | None = None
    trips_from: int = 0
    """``shell.trip_count`` when it started: its own trips come after."""
    extremes: dict[str, float] = field(
        default_factory=lambda: {"max_pivot_error_mm": 0.0, "min_clearance_mm": float("inf")}
    )
    trajectory: Trajectory | None = None
    """The segment being streamed (the plan's trajectory, then each resumed remainder)."""
    on_cycle: Any = None
    """The recorder's cycle logger, shared by the segments (one timeline)."""
    paused: bool = False
    pause_tau_s: float = 0.0
    """Where on ``trajectory`` (its time, s) the pause ramp came to rest."""
    pause_q_rad: FloatArray | None = None
    """The pause ramp's last setpoint (5,) rad: where the arm holds, on the path."""
    done_fraction: float = 0.0
    """The operation's progress when the current segment started, 0..1."""
    segments: int = 1
    segment_summaries: list[dict[str, Any]] = field(default_factory=list)
    """The summaries of the segments that ended in a pause, oldest first."""

    @property
    def segment(self) -> Trajectory:
        return self.trajectory if self.trajectory is not None else self.plan.trajectory

    @property
    def progress(self) -> float:
        """0..1 over all segments: trajectory time done, as a fraction of the whole."""
        if self.paused:
            return self.done_fraction
        return self.done_fraction + (1.0 - self.done_fraction) * self.execution.progress


@dataclass
class _Work:
    kind: str
    query: zenoh.Query
    payload: bytes
    received_s: float = field(default_factory=time.monotonic)


class SaroaService:
    """The service; :meth:`start`, then :meth:`stop` (or use as a context manager)."""

    def __init__(self, settings: ServiceSettings, *, robot: RobotDescription | None = None):
        self.settings = settings
        self.robot = robot or load_robot(settings.robot_file)
        self.prefix = settings.key_prefix.rstrip("/")
        self._contexts: dict[str, PlanningContext] = {}
        self._plans: OrderedDict[str, StoredPlan] = OrderedDict()
        # finished operations' recorders, kept until the drives are disabled (see
        # OperationRecorder.close); at most CLOSED_RECORDERS_MAX, then the oldest is dropped
        self._closed_recorders: collections.deque[OperationRecorder] = collections.deque(
            maxlen=CLOSED_RECORDERS_MAX
        )
        self._queue: queue.Queue[_Work | None] = queue.Queue(maxsize=16)
        self._lock = threading.RLock()
        self._state = OperatingState.DISABLED
        self._state_reason = "drives disabled; send enable, then reset"
        self._operation: Operation | None = None
        self._shell: SafetyShell | None = None
        self._last_event: SafetyEvent | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.rig: ArmRig | None = None
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.journal: Journal | None = None
        self.worker: PlanWorker | None = None
        self.errors: list[str] = []

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Open the journal, the arm and zenoh; start the worker and supervisor."""
        s = self.settings
        s.journal_path.parent.mkdir(parents=True, exist_ok=True)
        s.recordings_dir.mkdir(parents=True, exist_ok=True)
        self.worker = PlanWorker()
        self.journal = Journal(s.journal_path)
        scan = self.journal.scan
        self._journal(
            "startup",
            listen=s.listen,
            key_prefix=self.prefix,
            previous_records=len(scan.records),
            previous_torn_tail=scan.torn_tail,
        )
        home = self._home_q()
        self.rig = open_rig(
            self.robot,
            rate_hz=s.rate_hz,
            interface=s.bus.interface,
            channel=s.bus.channel if s.bus.interface != "virtual" else None,
            simulated_arm=s.bus.simulated_arm and s.bus.interface == "virtual",
            q0_rad=home,
            node_ids=s.bus.node_ids,
            bitrate_bps=s.bus.bitrate,
            max_bus_load=s.bus.max_bus_load,
            sniff=False,
            feedback_timeout_s=s.bus.feedback_timeout_s,
        )
        self.rig.driver.start()
        gc.freeze()  # start-up objects never need scanning; see run_job.gc_frozen
        ctx = self._context("bladder")
        self._shell = self._make_shell(ctx)
        self.session = open_session(
            mode=s.mode, listen=[s.listen] if s.mode == "peer" else [], connect=s.connect
        )
        for name in (*QUERYABLES,):
            self._decls.append(
                self.session.declare_queryable(f"{self.prefix}/{name}", self._on_query(name))
            )
        for name in ("measured_js", "setpoint_js", "operating_state", "safety"):
            self._pubs[name] = self.session.declare_publisher(f"{self.prefix}/{name}")
        self._decls.append(self.session.liveliness().declare_token(f"{self.prefix}/alive"))
        for target, name in ((self._worker, "saroa-worker"), (self._supervisor, "saroa-super")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._set_state(
            OperatingState.DISABLED,
            "service started: drives disabled; send "
            "enable, then reset (the safety monitor comes up latched)",
        )
        LOG.info("saroa serving on %s under %s", s.listen, self.prefix)

    def stop(self, reason: str = "shutdown") -> None:
        """Controlled stop of any motion, then close everything; idempotent."""
        if self._stop.is_set():
            return
        op = self._operation
        if op is not None and op.result is None:
            self._stop_operation(op, f"service stopping: {reason}")
        self._stop.set()
        with contextlib.suppress(queue.Full):
            self._queue.put_nowait(None)
        for t in self._threads:
            t.join(timeout=5.0)
        for d in reversed(self._decls):
            try:
                d.undeclare()
            except Exception as exc:  # zenoh teardown must not hide the rest
                self.errors.append(f"undeclare: {exc!r}")
        for p in self._pubs.values():
            try:
                p.undeclare()  # type: ignore[no-untyped-call]
            except Exception as exc:
                self.errors.append(f"undeclare publisher: {exc!r}")
        if self.rig is not None:
            try:
                self.rig.driver.disable()
            except Exception as exc:
                self.errors.append(f"disable: {exc!r}")
            self.rig.close()
        self._closed_recorders.clear()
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
    def _home_q(self) -> FloatArray:
        ctx = self._context("bladder")
        return np.asarray(ctx.kin.ik_one(np.asarray(HOME_TIP_MM)))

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

    def _make_shell(self, ctx: PlanningContext) -> SafetyShell:
        return SafetyShell.for_context(
            ctx,
            self.settings.control_period_s,
            self.settings.tip_speed_max_mm_s,
            t_s=time.monotonic(),
            on_event=self._on_safety_event,
        )

    def _journal(self, record_type: str, **payload: Any) -> None:
        if self.journal is None:
            return
        try:
            self.journal.append(record_type, payload)
        except Exception as exc:  # the journal must never take motion down; report it
            self.errors.append(f"journal: {exc!r}")
            LOG.error("journal append failed: %r", exc)

    def _set_state(self, state: OperatingState, reason: str) -> None:
        with self._lock:
            changed = state != self._state or reason != self._state_reason
            old = self._state
            self._state, self._state_reason = state, reason
        if changed:
            self._journal("state_transition", old=old.value, new=state.value, reason=reason)
            self._publish(
                "operating_state", {"state": state.value, "reason": reason, "t_s": time.monotonic()}
            )

    def _publish(self, name: str, obj: dict[str, Any] | BaseModel) -> None:
        pub = self._pubs.get(name)
        if pub is None:
            return
        try:
            data = obj.model_dump_json() if isinstance(obj, BaseModel) else json.dumps(obj)
            pub.put(data.encode())
        except Exception as exc:
            self.errors.append(f"publish {name}: {exc!r}")

    def _put(self, key: str, obj: BaseModel) -> None:
        if self.session is None:
            return
        try:
            self.session.put(key, obj.model_dump_json().encode())
        except Exception as exc:
            self.errors.append(f"put {key}: {exc!r}")

    def _put_update(
        self, op: Operation, phase: api.UpdatePhase, *, t_s: float | None = None, **fields: Any
    ) -> None:
        """Publish ``operation/<id>``: ``phase``, the operation's progress now, the time
        (``t_s``, else now) and ``fields`` (result, reason, safety_event, metrics)."""
        self._put(
            f"{self.prefix}/operation/{op.operation_id}",
            api.OperationUpdate(
                operation_id=op.operation_id,
                phase=phase,
                progress=op.progress,
                t_s=time.monotonic() if t_s is None else t_s,
                **fields,
            ),
        )

    def _on_safety_event(self, event: SafetyEvent) -> None:
        """Called from the SYNC cycle: keep it short."""
        self._last_event = event

    # ------------------------------------------------------------------ zenoh edge
    def _on_query(self, kind: str) -> Any:
        def handler(query: zenoh.Query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                if kind in ("state", "cancel", "pause", "estop"):
                    self._reply(query, self._handle_instant(kind, payload))
                    return
                try:
                    self._queue.put_nowait(_Work(kind, query, payload))
                except queue.Full:
                    self._reply_err(
                        query,
                        api.ErrorReply(
                            error="busy", message="request queue full (16 pending); retry later"
                        ),
                    )
            except Exception as exc:  # never let an exception escape into zenoh
                self._reply_err(query, api.ErrorReply(error="internal", message=repr(exc)))

        return handler

    def _reply(self, query: zenoh.Query, obj: BaseModel) -> None:
        try:
            query.reply(query.key_expr, obj.model_dump_json().encode())
        except Exception as exc:
            self.errors.append(f"reply: {exc!r}")

    def _reply_err(self, query: zenoh.Query, err: api.ErrorReply) -> None:
        try:
            query.reply_err(err.model_dump_json().encode())
        except Exception as exc:
            self.errors.append(f"reply_err: {exc!r}")

    def _worker(self) -> None:
        while not self._stop.is_set():
            work = self._queue.get()
            if work is None:
                return
            try:
                reply = self._handle(work.kind, work.payload)
                if isinstance(reply, api.ErrorReply):
                    self._reply_err(work.query, reply)
                else:
                    self._reply(work.query, reply)
            except Exception as exc:  # a bug answers the request; the service lives on
                LOG.exception("request %s failed", work.kind)
                self._reply_err(work.query, api.ErrorReply(error="internal", message=repr(exc)))
            finally:
                del work

    def _handle(self, kind: str, payload: bytes) -> BaseModel:
        try:
            if kind == "plan":
                req = api.parse_payload(payload, api.PlanRequest)
                self._journal("request", kind=kind, request=req.model_dump())
                _, response = self.plan(req)
                return response
            if kind == "execute":
                ereq = api.parse_payload(payload, api.ExecuteRequest)
                self._journal("request", kind=kind, request=ereq.model_dump())
                return self.execute(ereq)
            creq = api.parse_payload(payload, api.CommandRequest)
            self._journal("request", kind=kind, request=creq.model_dump())
            if kind == "recover":
                return self.recover()
            if kind == "resume":
                return self.resume()
            return self._command(kind)
        except api.PayloadError as exc:
            self._journal("request", kind=kind, rejected=exc.reply.message)
            return exc.reply
        except StateStale as exc:
            return api.ErrorReply(error="state_stale", message=str(exc))
        except OffPivot as exc:
            return api.ErrorReply(error="faulted", message=str(exc))
        except BadInput as exc:
            err = "unknown_scene" if "unknown scene" in str(exc) else "invalid_request"
            return api.ErrorReply(error=err, message=str(exc))

    # ------------------------------------------------------------------ commands
    def _handle_instant(self, kind: str, payload: bytes) -> BaseModel:
        try:
            api.parse_payload(payload, api.CommandRequest)
        except api.PayloadError as exc:
            return exc.reply
        if kind == "state":
            return self.snapshot()
        self._journal("request", kind=kind)
        return self._command(kind)

    def _command(self, kind: str) -> api.CommandResponse:
        assert self.rig is not None and self._shell is not None
        drv = self.rig.driver
        op = self._operation
        running = op is not None and op.result is None
        if kind == "cancel":
            if not running:
                return self._cmd(False, "no operation is running")
            assert op is not None
            ok, what = self._end_operation(op, "cancelled by request")
            return self._cmd(ok, f"{op.operation_id}: {what}")
        if kind == "pause":
            if not running:
                return self._cmd(False, "no operation is running")
            assert op is not None
            if op.paused:
                return self._cmd(False, f"operation {op.operation_id} is already paused")
            if op.plan.kind == "realign":
                return self._cmd(False, "a realignment cannot be paused: cancel or estop it")
            if not op.execution.pause("paused by request"):
                return self._cmd(
                    False,
                    f"too late to pause {op.operation_id}: its last setpoint is out, or it is "
                    "already stopping",
                )
            return self._cmd(True, f"controlled stop of {op.operation_id} to pause requested")
        if kind == "estop":
            drv.quick_stop()  # the monitor latches on the next check (drives not enabled)
            self._set_state(
                OperatingState.FAULT, "emergency stop: quick stop commanded; send reset to recover"
            )
            if running:
                assert op is not None
                self._end_operation(op, "emergency stop requested", quick=True)
            return self._cmd(True, "quick stop commanded")
        if running:
            return self._cmd(False, f"busy with operation {op.operation_id if op else ''}")
        if kind == "enable":
            res = drv.enable(timeout_s=self.settings.bus.enable_timeout_s)
            if not res.ok:
                return self._cmd(False, res.reason)
            wait_for_feedback(self.rig)
            if self._shell.monitor.latched:
                cause = self._shell.monitor.cause
                self._set_state(
                    OperatingState.FAULT,
                    "enabled, holding; safety latched: "
                    f"{cause.reason if cause else 'unknown'}; send reset",
                )
            else:
                self._set_state(OperatingState.ENABLED, "enabled, holding position")
            return self._cmd(True, res.reason)
        if kind == "disable":
            res = drv.disable()
            self._set_state(OperatingState.DISABLED, "drives disabled")
            self._closed_recorders.clear()  # nothing moves now: a pause is harmless
            return self._cmd(res.ok, res.reason)
        if kind == "reset":
            return self._reset()
        return self._cmd(False, f"unknown command {kind}")

    def _reset(self) -> api.CommandResponse:
        assert self.rig is not None and self._shell is not None
        drv = self.rig.driver
        from drivers.canopen_driver import Lifecycle

        if drv.lifecycle is not Lifecycle.ACTIVE:
            res = drv.enable(timeout_s=self.settings.bus.enable_timeout_s)
            if not res.ok:
                return self._cmd(False, f"cannot re-enable the drives: {res.reason}")
        wait_for_feedback(self.rig)
        _wait_at_rest(self.rig, 3.0)
        rr = self._shell.reset(current_state(self.rig), drv.drive_status(), time.monotonic())
        if not rr.ok:
            return self._cmd(False, rr.reason)
        self._set_state(OperatingState.ENABLED, "reset: enabled, holding position")
        return self._cmd(True, rr.reason)

    def recover(self) -> BaseModel:
        """Realign the forceps axis through the port after a stop left it off, then reset.

        A quick stop brakes each drive on its own ramp, so the arm can stop with the pivot
        error over its hard limit, and ``reset`` refuses. ``recover`` plans the short move
        back onto the pivot constraint (:func:`planning.realign.plan_realignment`, at a
        quarter of the limits), preflights it (:func:`safety.realign.preflight_realignment`:
        every normal check, the pivot limit widened only to the starting error, the error
        never rising), clears the latch under those limits only if every other input is
        clean and the arm is at rest (the evidence ``reset`` needs), and streams it under a
        monitor of its own. It is an operation like an execution (``operation/<id>``,
        cancel, estop). When it ends aligned, a monitor with the normal limits is reset and
        the arm is ENABLED; otherwise the arm is FAULT, latched. Answers at once with
        accepted and an operation id, or rejected with the reason.
        """
        assert self.rig is not None and self._shell is not None
        op = self._operation
        if op is not None and op.result is None:
            return api.ErrorReply(error="busy", message=f"operation {op.operation_id} is running")
        if self._state is OperatingState.DISABLED:
            return api.ErrorReply(error="faulted", message="drives disabled: send enable")
        drv = self.rig.driver
        from drivers.canopen_driver import Lifecycle

        if drv.lifecycle is not Lifecycle.ACTIVE:
            res = drv.enable(timeout_s=self.settings.bus.enable_timeout_s)
            if not res.ok:
                return api.ErrorReply(
                    error="faulted", message=f"cannot re-enable the drives: {res.reason}"
                )
        wait_for_feedback(self.rig)
        _wait_at_rest(self.rig, 3.0)
        m = current_state(self.rig)
        if not m.ok:
            wait = f"{CURRENT_STATE_WAIT_S:.1f} s"
            return api.ErrorReply(
                error="state_stale", message=f"no valid measured state within {wait} ({m.reason})"
            )
        shell = self._shell
        ctx = next((c for c in self._contexts.values() if c.scene is shell.scene), None)
        if ctx is None:
            return api.ErrorReply(error="internal", message="no planning context for the monitor")
        q0 = np.asarray(m.q_rad, dtype=np.float64)
        plan = plan_realignment(
            q0,
            ctx.kin,
            ctx.robot,
            control_period_s=self.settings.control_period_s,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        if plan.status is RealignStatus.NOT_NEEDED:
            then = "; send reset" if shell.monitor.latched else ""
            return api.ExecuteResponse(accepted=False, reason=f"{plan.reason}{then}")
        if not plan.ok or plan.trajectory is None:
            return api.ExecuteResponse(accepted=False, reason=plan.reason)
        now = time.monotonic()
        pre, run_limits = preflight_realignment(
            plan.trajectory, ctx.kin, ctx.scene, shell.limits, q0, now
        )
        if not pre.ok or run_limits is None:
            self._journal("operation_result", kind="realign", result="rejected", reason=pre.reason)
            return api.ExecuteResponse(accepted=False, reason=f"preflight: {pre.reason}")
        realign_shell = SafetyShell(
            ctx.kin,
            ctx.scene,
            run_limits,
            t_s=now,
            on_event=self._on_safety_event,
            realignment=True,
        )
        rr = realign_shell.reset(m, drv.drive_status(), now)
        if not rr.ok:
            return api.ExecuteResponse(
                accepted=False, reason=f"cannot start the realignment: {rr.reason}"
            )
        empty = np.zeros((0, 5))
        stored = StoredPlan(
            f"realign-{uuid.uuid4().hex[:8]}",
            None,
            ctx,
            plan.trajectory,
            None,
            plan,
            empty,
            np.zeros((0, 2), dtype=np.int_),
            kind="realign",
        )
        self._journal(
            "realign",
            strategy=plan.strategy,
            pivot_error_start_mm=plan.pivot_error_start_mm,
            tip_shift_max_mm=plan.tip_shift_max_mm,
            pivot_limit_mm=run_limits.pivot_error_hard_mm,
        )
        with self._lock:
            if self._shell is not shell:
                return api.ErrorReply(error="busy", message="the monitor changed meanwhile")
            self._shell = realign_shell
            try:
                reply = self._start_operation(stored)
            except BaseException:
                self._shell = shell  # nothing moved: the normal monitor stays
                raise
            if not (isinstance(reply, api.ExecuteResponse) and reply.accepted):
                self._shell = shell
                return reply
        return reply.model_copy(update={"reason": f"accepted: realignment: {plan.reason}"})

    def _end_realignment(self, op: Operation, res: ExecutionResult, normal: SafetyShell) -> None:
        """After a realignment: ``normal`` (the monitor with the normal limits that
        :meth:`_finish_operation` installed, latched) is reset if the arm ended aligned."""
        assert self.rig is not None
        drv = self.rig.driver
        if res.outcome is not Outcome.SUCCEEDED:
            why = f"realignment {res.outcome.value}: {res.reason}; send recover or reset"
            self._set_state(OperatingState.FAULT, why)
            return
        _wait_at_rest(self.rig, 2.0)
        m = drv.read_state()
        rr = normal.reset(m, drv.drive_status(), time.monotonic())
        if rr.ok:
            q = np.asarray(m.q_rad, dtype=np.float64)[None, :]
            pivot = float(op.plan.ctx.kin.pivot_error_mm(q)[0])
            self._set_state(
                OperatingState.ENABLED,
                f"realigned (pivot error {pivot:.3f} mm); reset: enabled, holding position",
            )
        else:
            self._set_state(OperatingState.FAULT, f"realigned, but reset refused: {rr.reason}")

    def _cmd(self, ok: bool, reason: str) -> api.CommandResponse:
        return api.CommandResponse(ok=ok, reason=reason, operating_state=self._state.value)

    def snapshot(self) -> api.StateSnapshot:
        """The ``state`` reply."""
        assert self.rig is not None and self._shell is not None
        m = self.rig.driver.read_state()
        op = self._operation
        sp = None
        if op is not None and op.execution.last_setpoint is not None:
            sp = [float(v) for v in op.execution.last_setpoint]
        ev = self._last_event
        return api.StateSnapshot(
            operating_state=self._state.value,
            reason=self._state_reason,
            t_s=time.monotonic(),
            measured_joints_rad=[float(v) if np.isfinite(v) else None for v in m.q_rad],
            setpoint_joints_rad=sp,
            operation_id=op.operation_id if op is not None and op.result is None else None,
            fault_latched=self._shell.monitor.latched,
            last_safety_event=_event_msg(ev) if ev is not None else None,
        )

    # ------------------------------------------------------------------ plan / execute
    def _resolve_q3(
        self, ctx: PlanningContext, target: api.Target | None, label: str
    ) -> FloatArray:
        if target is None:
            assert self.rig is not None
            m = current_state(self.rig)
            if not m.ok:
                raise StateStale(
                    f"{label}: no valid measured state within {CURRENT_STATE_WAIT_S:.1f} s "
                    f"({m.reason})"
                )
            q = np.asarray(m.q_rad, dtype=np.float64)
            off_mm = float(ctx.kin.pivot_error_mm(q[None, :])[0])
            if off_mm > REALIGN_DONE_MM:
                # a plan runs on the pivot constraint (q4, q5 = f, g of q1..q3): from a wrist
                # off it, the first setpoint would jump the wrist onto it in one cycle
                raise OffPivot(
                    f"{label}: the measured arm is {off_mm:.3f} mm off the trocar pivot "
                    f"(> {REALIGN_DONE_MM} mm; a quick stop leaves it so): send recover first"
                )
            return q[:3]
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
        out = self.worker.submit(job).result(timeout=120.0)
        res, traj = out.result, out.trajectory
        base = dict(planner=req.planner, scene=req.scene, planning_time_s=out.planning_time_s)
        if not res.ok:
            return None, api.PlanResponse(status=res.status.value, reason=res.reason, **base)
        if traj is None or not traj.ok:
            why = traj.reason if traj is not None else "no trajectory"
            return None, api.PlanResponse(status="timing_failed", reason=why, **base)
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
            reason=res.reason,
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
            while len(self._plans) > 32:
                self._plans.popitem(last=False)
        return stored, response

    def execute(self, req: api.ExecuteRequest) -> BaseModel:
        """Start an execution; answers at once (accepted with an id, or rejected).

        A preempting request first stops the running operation (controlled) and waits for
        the arm to come to rest, then plans from where the arm really is.
        """
        assert self.rig is not None
        op = self._operation
        if op is not None and op.result is None:
            if not req.preempt:
                what = "paused; send resume, cancel" if op.paused else "running; send cancel"
                return api.ErrorReply(
                    error="busy",
                    message=f"operation {op.operation_id} is {what}, or execute with preempt",
                )
            self._stop_operation(op, "preempted by a new request")
            _wait_at_rest(self.rig, 3.0)
        if req.plan is not None:
            stored, response = self.plan(req.plan)
            if stored is None:
                return api.ExecuteResponse(accepted=False, reason=response.reason, plan=response)
            if req.plan.plan_only:
                return api.ExecuteResponse(
                    accepted=False, reason="plan_only: planned, not executed", plan=response
                )
        else:
            with self._lock:
                found = self._plans.get(req.plan_id or "")
            if found is None:
                return api.ErrorReply(error="not_found", message=f"no plan {req.plan_id!r}")
            stored = found
        if self._state is OperatingState.DISABLED:
            return api.ErrorReply(error="faulted", message="drives disabled: send enable")
        current_state(self.rig)  # wait (outside the lock) for a valid sample to preflight from
        with self._lock:  # no operation may finish (and swap the monitor) in between
            running = self._operation
            if running is not None and running.result is None:
                return api.ErrorReply(
                    error="busy", message=f"operation {running.operation_id} is running"
                )
            assert self._shell is not None
            if self._shell.monitor.latched:
                cause = self._shell.monitor.cause
                return api.ErrorReply(
                    error="faulted",
                    message=f"safety latched: {cause.reason if cause else ''}; send reset",
                )
            return self._start_operation(stored)

    def _start_operation(self, stored: StoredPlan) -> BaseModel:
        assert self.rig is not None
        drv = self.rig.driver
        ctx = stored.ctx
        if self._shell is None or self._shell.scene is not ctx.scene:
            # the monitor follows the scene of the motion; carry the clean state over
            shell = self._make_shell(ctx)
            rr = shell.reset(drv.read_state(), drv.drive_status(), time.monotonic())
            if not rr.ok:
                return api.ErrorReply(error="faulted", message=rr.reason)
            self._shell = shell
        shell = self._shell
        if shell.realignment != (stored.kind == "realign"):
            # a realignment's monitor has a widened pivot limit: only its own move runs under it
            return api.ErrorReply(
                error="internal", message=f"a {stored.kind} cannot run under this monitor"
            )
        m = drv.read_state()
        pre = shell.preflight(stored.trajectory, m.q_rad, time.monotonic())
        if not pre.ok:
            self._journal(
                "operation_result", plan_id=stored.plan_id, result="rejected", reason=pre.reason
            )
            return api.ExecuteResponse(
                accepted=False, reason=f"preflight: {pre.reason}", plan=stored.response
            )
        op_id = uuid.uuid4().hex[:12]
        recorder = self._recorder(op_id, stored)
        traj = stored.trajectory
        extremes = {"max_pivot_error_mm": 0.0, "min_clearance_mm": float("inf")}
        on_cycle = self._cycle_logger(recorder, ctx.kin, ctx.scene, extremes)
        execution = Execution(
            drv,
            shell,
            traj.q_rad,
            traj.control_period_s,
            shell.stop_ramp_for(traj),
            on_cycle=on_cycle,
        )
        op = Operation(
            op_id,
            stored,
            execution,
            shell,
            recorder,
            time.monotonic(),
            trips_from=shell.trip_count,
            extremes=extremes,
            trajectory=traj,
            on_cycle=on_cycle,
        )
        self._operation = op
        self._set_state(OperatingState.BUSY, f"executing {op_id}")
        self._journal(
            "operation_start",
            operation_id=op_id,
            plan_id=stored.plan_id,
            duration_s=traj.duration_s,
        )
        self._put_update(op, "accepted")
        self._begin_segment(op)
        return api.ExecuteResponse(
            accepted=True,
            operation_id=op_id,
            reason=f"accepted: {traj.duration_s:.2f} s trajectory",
            plan=stored.response,
        )

    def _recorder(self, op_id: str, stored: StoredPlan) -> OperationRecorder | None:
        if not self.settings.record:
            return None
        rec = OperationRecorder(self.settings.recordings_dir, op_id)
        try:
            from planning import cspace

            mesh = cspace.map_boundary(stored.ctx.scene, stored.ctx.kin, 3000)
            rec.log_scene(stored.ctx.scene, mesh)
            if stored.request is not None:  # a realignment has no roadmap and no path
                # the planning process's roadmap (building one here would hold the GIL)
                rec.log_roadmap(
                    stored.roadmap_nodes,
                    stored.roadmap_edges,
                    space="joint" if stored.request.planner == "joint" else "position",
                )
                rec.log_plan(stored.result)
            t = stored.trajectory
            rec.log_trajectory(t.t_s, t.q_rad, t.qd_rad_s, t.qdd_rad_s2)
        except Exception as exc:  # recording is best effort
            self.errors.append(f"recording setup: {exc!r}")
        return rec

    def _cycle_logger(
        self,
        rec: OperationRecorder | None,
        kin: SaroaKinematics,
        scene: Any,
        extremes: dict[str, float],
    ) -> Any:
        t_start: list[float] = []
        model = safety_model(kin, scene)

        def on_cycle(i: int, now_s: float, sp: FloatArray | None, m: MeasuredState) -> None:
            if not t_start:
                t_start.append(now_s)
            if i % 5:  # every 5th cycle: pivot error and clearance from the measured joints
                return
            q = [float(v) for v in m.q_rad]
            if not all(np.isfinite(q)):
                return
            tip, wrist, d = model.arm.forward5(q)
            pivot = model.arm.pivot_error_mm(wrist, d)
            clear = min(model.clearance.exact(tip, pivot).values(), default=float("nan"))
            extremes["max_pivot_error_mm"] = max(extremes["max_pivot_error_mm"], pivot)
            extremes["min_clearance_mm"] = min(extremes["min_clearance_mm"], clear)
            if rec is not None:
                rec.log_cycle(now_s - t_start[0], sp if sp is not None else q, q, pivot, clear)

        return on_cycle

    def _end_operation(
        self, op: Operation, reason: str, *, quick: bool = False
    ) -> tuple[bool, str]:
        """Cancel (``quick``: estop) an operation in whatever phase it is, atomically with
        respect to ``resume`` and the supervisor (under the service lock): a paused one, or
        one whose segment has just ended paused, is closed now, cancelled; a running segment
        gets the stop request, and closes when it ends. (ok, what happened)."""
        with self._lock:
            if op.result is not None:
                return False, f"already ended: {op.result.outcome.value}"
            seg = op.execution.result
            if op.paused or (seg is not None and seg.outcome is Outcome.PAUSED):
                why = f"{reason} while paused"
                self._finish_operation(op, (Outcome.CANCELLED, why))
                return True, f"ended ({why})"
            if seg is not None:
                return False, f"already ended ({seg.outcome.value}); its final result follows"
            if quick:
                op.execution.estop(reason)
                return True, "quick stop commanded"
            op.execution.cancel(reason)
            return True, "controlled stop requested"

    def _begin_segment(self, op: Operation) -> None:
        """Stream the operation's current segment: the heap frozen (the start-up heap stays
        frozen after), the streaming loop owning the monitor."""
        self._freeze: Any = gc_frozen(thaw=False)
        self._freeze.__enter__()
        op.shell.begin_motion()
        try:
            op.execution.start()
        except BaseException:
            op.shell.end_motion()
            raise

    def _end_segment(self, op: Operation) -> None:
        """The segment's loop is done: the monitor back to the idle watch, the freeze ended."""
        op.shell.end_motion()
        freeze = getattr(self, "_freeze", None)
        if freeze is not None:
            freeze.__exit__(None, None, None)
            self._freeze = None

    def _stop_operation(self, op: Operation, reason: str) -> None:
        """End a running or paused operation and wait for it: a controlled stop."""
        self._end_operation(op, reason)
        if op.result is None:
            op.execution.wait(15.0)
            self._finish_operation(op)
        if op.result is None:  # it paused instead (its pause ramp ended before the cancel)
            self._end_operation(op, reason)

    def _enter_pause(self, op: Operation, res: ExecutionResult) -> None:
        """The segment's pause ramp has brought the arm to rest on the path: hold, PAUSED.

        All of it under the service lock, so that a cancel, an estop or a resume on another
        thread sees either the running segment or the paused operation, never half of each.
        """
        with self._lock:
            if op.result is not None or op.paused or op.execution.result is not res:
                return
            seg = op.segment
            k = res.stop_from_index if res.stop_from_index is not None else len(seg.t_s) - 1
            try:
                tau, q_hold = op.shell.stop_point(seg, k)
            except RuntimeError as exc:  # no resume without the rest point: end it
                why = f"paused, but its rest point on the path is unknown ({exc})"
                self._finish_operation(op, (Outcome.FAILED, why))
                return
            op.done_fraction += (1.0 - op.done_fraction) * min(tau / max(seg.duration_s, 1e-9), 1.0)
            op.paused, op.pause_tau_s, op.pause_q_rad = True, tau, q_hold
            op.segment_summaries.append(res.summary(seg.q_rad))
            self._end_segment(op)  # the supervisor's idle watch guards the hold
            self._journal(
                "operation_paused",
                operation_id=op.operation_id,
                reason=res.reason,
                progress=op.progress,
                trajectory_time_s=tau,
                hold_joints_rad=[float(v) for v in q_hold],
            )
            if op.recorder is not None:
                op.recorder.log_operating_state(
                    time.monotonic() - op.started_s, "paused", f"{res.reason} at t={tau:.2f} s"
                )
            self._set_state(
                OperatingState.PAUSED,
                f"operation {op.operation_id} paused at {100 * op.progress:.0f} %, holding on "
                "the path; send resume or cancel",
            )
            self._put_update(op, "paused", reason=res.reason)

    def _still_paused(self, op: Operation) -> bool:
        """Re-read under the lock: a cancel, an estop or a trip may have ended it."""
        return self._operation is op and op.result is None and op.paused

    def resume(self) -> api.CommandResponse | api.ErrorReply:
        """Continue a paused operation along the rest of its path, re-timed from rest.

        Refused, the operation staying paused, when the monitor is latched, the measured
        state is stale, the arm is not where the pause left it (the hold tolerance of the
        preflight's start check), or the remainder fails its timing or preflight.
        """
        assert self.rig is not None
        op = self._operation
        if op is None or op.result is not None or not op.paused:
            return self._cmd(False, "no operation is paused")
        shell = op.shell
        latched = _latch_reason(shell)
        if latched is not None:
            return self._cmd(False, latched)
        m = current_state(self.rig)
        if not m.ok:
            return api.ErrorReply(error="state_stale", message=f"resume: {m.reason}")
        req = op.plan.request
        assert req is not None and op.pause_q_rad is not None  # realignments never pause
        path = self.settings.scene_files.get(req.scene)
        job = ResumeJob(
            scene=req.scene,
            scene_path=str(path) if path else None,
            robot=self.robot,
            trajectory=op.segment,
            tau_s=op.pause_tau_s,
            q_from_rad=op.pause_q_rad,
            velocity_scaling=req.velocity_scaling,
            acceleration_scaling=req.acceleration_scaling,
            tip_speed_max_mm_s=self.settings.tip_speed_max_mm_s,
        )
        assert self.worker is not None
        plan = self.worker.submit_resume(job).result(timeout=60.0)
        if plan.status is ResumeStatus.AT_GOAL:
            goal_q = op.segment.q_rad[-1]
            off_rad = float(np.max(np.abs(np.asarray(m.q_rad) - goal_q)))
            if off_rad > AT_GOAL_TOLERANCE_RAD:  # the arm is not where the pause left it
                return self._cmd(
                    False,
                    f"resume: paused at the goal, but the arm is {off_rad:.4f} rad from it "
                    f"(> {AT_GOAL_TOLERANCE_RAD} rad); still paused",
                )
            with self._lock:
                if not self._still_paused(op):
                    return self._cmd(False, f"operation {op.operation_id} ended meanwhile")
                self._finish_operation(op, (Outcome.SUCCEEDED, f"at the goal: {plan.reason}"))
            return self._cmd(True, f"operation {op.operation_id}: {plan.reason}")
        if not plan.ok or plan.trajectory is None:
            return self._cmd(False, f"resume: {plan.reason}; still paused")
        traj = plan.trajectory
        drv = self.rig.driver
        with self._lock:  # a cancel, an estop or a trip may have ended it meanwhile
            if not self._still_paused(op):
                return self._cmd(False, f"operation {op.operation_id} ended meanwhile")
            latched = _latch_reason(shell)
            if latched is not None:
                return self._cmd(False, latched)
            m = drv.read_state()
            if not m.ok:
                return api.ErrorReply(error="state_stale", message=f"resume: {m.reason}")
            pre = shell.preflight(traj, m.q_rad, time.monotonic())
            if not pre.ok:
                return self._cmd(False, f"resume preflight: {pre.reason}; still paused")
            op.execution = Execution(
                drv,
                shell,
                traj.q_rad,
                traj.control_period_s,
                shell.stop_ramp_for(traj),
                on_cycle=op.on_cycle,
            )
            op.trajectory, op.paused, op.pause_q_rad = traj, False, None
            op.segments += 1
            self._set_state(OperatingState.BUSY, f"executing {op.operation_id} (resumed)")
            self._journal(
                "operation_resumed",
                operation_id=op.operation_id,
                segment=op.segments,
                duration_s=traj.duration_s,
                reason=plan.reason,
            )
            if op.recorder is not None:
                t_op = time.monotonic() - op.started_s
                op.recorder.log_operating_state(t_op, "resumed", plan.reason)
                op.recorder.log_trajectory(  # where the rest of the path now runs, in time
                    traj.t_s + t_op,
                    traj.q_rad,
                    traj.qd_rad_s,
                    traj.qdd_rad_s2,
                    entity=f"trajectory/segment_{op.segments}",
                )
            self._begin_segment(op)
        self._put_update(op, "resumed", reason=plan.reason)
        return self._cmd(True, f"resumed {op.operation_id}: {plan.reason}")

    def _finish_operation(self, op: Operation, end: tuple[Outcome, str] | None = None) -> None:
        """Close the operation with its segment's result (or ``end``'s outcome and reason
        instead: a paused operation cancelled, or resumed at the goal, or tripped while
        paused). A segment that ended PAUSED does not close it: it pauses."""
        normal: SafetyShell | None = None
        with self._lock:
            res = op.execution.result
            if res is not None and res.outcome is Outcome.PAUSED and end is None:
                self._enter_pause(op, res)
                return
        with self._lock:  # once, from whichever thread sees the end first
            if op.result is not None:
                return
            res = op.execution.result
            if res is None:
                return
            if end is not None:
                res = dataclasses.replace(res, outcome=end[0], reason=end[1])
            if op.plan.kind == "realign":
                # the relaxed monitor goes before anything can start under it: a normal
                # monitor, latched (it comes up holding) until _end_realignment resets it
                normal = self._make_shell(op.plan.ctx)
                self._shell = normal
            op.result = res
        self._end_segment(op)
        first = op.shell.first_trip(op.trips_from)  # this operation's, not an earlier one's
        trip = first.to_json() if first is not None else None
        parts = list(op.segment_summaries)
        if not op.paused:  # the last segment ran to its end (a paused one is in already)
            parts.append(res.summary(op.segment.q_rad))
        summary = {**merge_summaries(parts), "outcome": res.outcome.value, "reason": res.reason}
        self._journal(
            "operation_result",
            operation_id=op.operation_id,
            kind=op.plan.kind,
            result=res.outcome.value,
            reason=res.reason,
            safety_event=trip,
            safety_findings=[e.to_json() for e in op.shell.first_trip_findings(op.trips_from)],
            summary=summary,
        )
        if op.recorder is not None:
            try:
                if trip is not None:
                    op.recorder.log_safety_event(
                        time.monotonic() - op.started_s, str(trip["reason"]), "ERROR"
                    )
                op.recorder.log_operating_state(
                    time.monotonic() - op.started_s, res.outcome.value, res.reason
                )
                op.recorder.close()
            except Exception as exc:
                self.errors.append(f"recording close: {exc!r}")
            # dropped only while the drives are disabled (see OperationRecorder.close)
            self._closed_recorders.append(op.recorder)
        event_msg = None
        if first is not None:
            event_msg = _event_msg(first)
            self._publish("safety", event_msg)
            self._journal("safety_event", event=trip)
        # the state first, so that a client that sees the final update sees the state after it
        if normal is not None:
            self._end_realignment(op, res, normal)
        elif res.outcome is Outcome.STOPPED_BY_SAFETY:
            self._set_state(OperatingState.FAULT, f"stopped by safety: {res.reason}; send reset")
        elif self._state in (OperatingState.BUSY, OperatingState.PAUSED):
            self._set_state(
                OperatingState.ENABLED, f"operation {op.operation_id} {res.outcome.value}; holding"
            )
        self._put_update(
            op,
            "final",
            result=res.outcome.value,
            reason=res.reason,
            safety_event=event_msg,
            metrics={
                **summary,
                **op.extremes,
                "recording": str(op.recorder.path) if op.recorder else None,
                "kind": op.plan.kind,
                "segments": op.segments,
                "operating_state": self._state.value,
                "operating_state_reason": self._state_reason,
            },
        )

    # ------------------------------------------------------------------ supervisor
    def _supervisor(self) -> None:
        period = self.settings.state_period_s
        next_t = time.monotonic()
        while not self._stop.is_set():
            try:
                self._supervise_once()
            except Exception as exc:
                self.errors.append(f"supervisor: {exc!r}")
                LOG.exception("supervisor")
            next_t += period
            self._stop.wait(max(next_t - time.monotonic(), 0.0))

    def _supervise_once(self) -> None:
        assert self.rig is not None and self._shell is not None
        m = self.rig.driver.read_state()
        now = time.monotonic()
        self._publish(
            "measured_js",
            api.JointStateMsg(
                t_s=now,
                position_rad=[float(v) if np.isfinite(v) else None for v in m.q_rad],
                velocity_rad_s=[float(v) for v in m.qd_rad_s] if m.qd_known else None,
            ),
        )
        op = self._operation
        if op is not None and op.result is None and op.paused:
            # holding on the path: the monitor watches as when idle; a trip ends it
            dec = self._shell.watch_idle(m, self.rig.driver.drive_status(), time.monotonic)
            if dec is not None and (dec.action.value >= 1 or self._shell.monitor.latched):
                if dec.action.value >= 2:
                    self.rig.driver.quick_stop()
                self._finish_operation(
                    op, (Outcome.STOPPED_BY_SAFETY, f"while paused: {dec.reason}")
                )
            return
        if op is not None and op.result is None:
            sp = op.execution.last_setpoint
            if sp is not None:
                self._publish(
                    "setpoint_js", api.JointStateMsg(t_s=now, position_rad=[float(v) for v in sp])
                )
            if op.execution.result is not None:
                self._finish_operation(op)
            elif now - op.last_progress_s >= self.settings.progress_period_s:
                op.last_progress_s = now
                self._put_update(op, "progress", t_s=now)
        elif self._state in (OperatingState.ENABLED, OperatingState.FAULT):
            # idle: the monitor still watches the arm (EMCY, heartbeat, drift while holding);
            # its time is read under the monitor's lock (a reset in the worker may have
            # stepped it since `now`), and a motion that has begun owns it
            dec = self._shell.watch_idle(m, self.rig.driver.drive_status(), time.monotonic)
            if dec is None:
                return
            if dec.action.value >= 2 and self._state is OperatingState.ENABLED:
                self.rig.driver.quick_stop()
                self._set_state(OperatingState.FAULT, f"while holding: {dec.reason}")


def _latch_reason(shell: SafetyShell) -> str | None:
    """Why a resume is refused when the monitor is latched; None when it is not."""
    if not shell.monitor.latched:
        return None
    cause = shell.monitor.cause
    return f"safety latched: {cause.reason if cause else ''}; cancel, then reset"


CURRENT_STATE_WAIT_S = 1.0  # MoveIt's CurrentStateMonitor default wait for a recent state


def current_state(rig: ArmRig, wait_s: float = CURRENT_STATE_WAIT_S) -> MeasuredState:
    """The arm's measured state, waiting up to ``wait_s`` s for a valid one.

    As MoveIt's ``CurrentStateMonitor::waitForCurrentState``: a request that needs the
    arm's state waits for a sample newer than the feedback watchdog allows, rather than
    failing on one late frame. Returns the last read (not OK) when none came in time.
    """
    t_end = time.monotonic() + wait_s
    m = rig.driver.read_state()
    while not m.ok and time.monotonic() < t_end:
        time.sleep(0.005)
        m = rig.driver.read_state()
    return m


AT_REST_HOLD_S = 0.1
"""The arm counts as at rest once its measured velocity has stayed under 1e-3 rad/s, every
joint, for this long: one four-sample velocity estimate can read zero while a drive still
settles after a quick stop (a reset 40 ms after one was accepted, and the next move's first
setpoint then jumped 0.35 mm: a SOFT tip-speed trip)."""


def _wait_at_rest(rig: ArmRig, timeout_s: float, hold_s: float = AT_REST_HOLD_S) -> None:
    t_end = time.monotonic() + timeout_s
    since: float | None = None
    while time.monotonic() < t_end:
        m = rig.driver.read_state()
        now = time.monotonic()
        if m.ok and m.qd_known and bool(np.all(np.abs(m.qd_rad_s) < 1e-3)):
            since = now if since is None else since
            if now - since >= hold_s:
                return
        else:
            since = None
        time.sleep(0.01)


def _event_msg(e: SafetyEvent) -> api.SafetyEventMsg:
    return api.SafetyEventMsg(
        check=e.check.value,
        severity=e.severity.name,
        value=e.value if np.isfinite(e.value) else None,
        limit=e.limit if np.isfinite(e.limit) else None,
        t_s=e.t_s if np.isfinite(e.t_s) else 0.0,
        joint=e.joint_name,
        surface=e.surface,
        reason=e.reason,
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
