"""Control cycles as columns: a batch of N cycles becomes the list of sends that log it, one
row per cycle on every per-cycle entity (:mod:`.layout`).

:func:`validate` checks a batch (shapes, finite non-decreasing times, known phases) and
:class:`CycleColumns` turns it into jobs, each one ``send_columns`` (or one exact clearance):
the recorder runs them at once (:meth:`OperationRecorder.log_cycles`) or one per later call
(:meth:`OperationRecorder.log_cycle`). The arm's forward kinematics runs here, on the measured
joints, in the service process.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import rerun as rr
from numpy.typing import ArrayLike, NDArray

from safety.config import SafetyLimits
from safety.geometry import ClearanceModel
from service.recording.arm import ArmLike, ArmPoses, arm_poses
from service.recording.drawing import safe_name
from service.recording.layout import (
    CLEARANCE_PERIOD_S,
    CYCLE_ENTITY,
    JOINT_NAMES,
    LIMIT_PERIOD_S,
    MONOTONIC_TIMELINE,
    PHASE_NAMES,
    TIMELINE,
    joint_entity,
)

FloatArray = NDArray[np.float64]
Job = Callable[[], None]

__all__ = ["CycleColumns", "Cycles", "Job", "Sink", "phase_name", "time_columns", "validate"]


@dataclass(frozen=True)
class Cycles:
    """A validated batch of N control cycles, oldest first: ``t_op_s`` (N,) seconds since the
    operation started, ``t_mono_s`` (N,) ``time.monotonic()`` seconds or None (legacy clock),
    ``setpoint_rad`` and ``measured_rad`` (N, 5), ``pivot_error_mm`` and ``clearance_mm``
    (N,), ``kind`` (N,) int8."""

    t_op_s: FloatArray
    t_mono_s: FloatArray | None
    setpoint_rad: FloatArray
    measured_rad: FloatArray
    pivot_error_mm: FloatArray
    clearance_mm: FloatArray
    kind: NDArray[np.int8]

    def __len__(self) -> int:
        return int(self.t_op_s.shape[0])

    def times(self, sel: Any = slice(None)) -> list[rr.TimeColumn]:
        """The time columns of rows ``sel``."""
        return time_columns(self.t_op_s[sel], None if self.t_mono_s is None else self.t_mono_s[sel])


def time_columns(t_op_s: FloatArray, t_mono_s: FloatArray | None) -> list[rr.TimeColumn]:
    """``op_time`` (and ``monotonic`` when known) index columns."""
    cols = [rr.TimeColumn(TIMELINE, duration=t_op_s)]
    if t_mono_s is not None:
        cols.append(rr.TimeColumn(MONOTONIC_TIMELINE, duration=t_mono_s))
    return cols


def validate(
    t_op_s: FloatArray,
    t_mono_s: FloatArray | None,
    setpoint_rad: ArrayLike,
    measured_rad: ArrayLike,
    pivot_error_mm: ArrayLike,
    clearance_mm: ArrayLike,
    kind: ArrayLike,
) -> Cycles:
    """A :class:`Cycles` of copies of the inputs, or ``ValueError`` naming the quantity."""
    n = t_op_s.shape[0]
    sp = np.array(setpoint_rad, dtype=np.float64)
    meas = np.array(measured_rad, dtype=np.float64)
    for name, arr in (("setpoint_rad", sp), ("measured_rad", meas)):
        if arr.shape != (n, 5):
            raise ValueError(f"{name} shape {arr.shape}: expected ({n}, 5) for {n} cycles")
    pivot = np.array(pivot_error_mm, dtype=np.float64).reshape(-1)
    clear = np.array(clearance_mm, dtype=np.float64).reshape(-1)
    kinds = np.array(kind).reshape(-1)
    for name, arr in (("pivot_error_mm", pivot), ("clearance_mm", clear), ("kind", kinds)):
        if arr.shape != (n,):
            raise ValueError(f"{name} shape {arr.shape}: expected ({n},) for {n} cycles")
    if n > 1 and np.any(np.diff(t_op_s) < 0):
        raise ValueError("t_s must be non-decreasing (oldest cycle first)")
    if not np.issubdtype(kinds.dtype, np.integer) or np.any((kinds < -128) | (kinds > 127)):
        raise ValueError(f"kind dtype {kinds.dtype}: expected int8 phase codes")
    return Cycles(t_op_s, t_mono_s, sp, meas, pivot, clear, kinds.astype(np.int8))


def phase_name(kind: int) -> str:
    """The phase of a ``kind`` code (an unknown one is named by its number, not refused:
    the cycle is still worth recording)."""
    return PHASE_NAMES.get(kind, f"kind {kind} (unknown)")


class Sink(Protocol):
    """Where jobs write: the recorder's stream."""

    def send(self, entity: str, times: Sequence[rr.TimeColumn], columns: Any) -> None:
        """``send_columns``."""

    def log_at(self, entity: str, t_op_s: float, t_mono_s: float | None, data: Any) -> None:
        """One temporal row at that time."""


class CycleColumns:
    """Turns batches of one recording into sends. Keeps what spans batches: the last phase
    (a change is an event) and the last clearance slot sampled. ``kinematics`` None: time
    series only; ``clearance`` (set once the scene is known) None: no exact clearance.
    """

    def __init__(self, kinematics: ArmLike | None, limits: SafetyLimits) -> None:
        self.kinematics = kinematics
        self.limits = limits
        self.clearance: ClearanceModel | None = None
        self._last_kind: int | None = None
        self._last_clearance_slot = -np.inf
        self._last_limit_slot = -np.inf

    def jobs(self, b: Cycles, sink: Sink) -> list[Job]:
        """The sends of one batch, in order."""
        if len(b) == 0:
            return []
        times = b.times()

        def scalars(entity: str, values: FloatArray, t: Sequence[rr.TimeColumn] = times) -> Job:
            return lambda: sink.send(entity, t, rr.Scalars.columns(scalars=values))

        jobs: list[Job] = []
        for j, name in enumerate(JOINT_NAMES):
            pair = np.column_stack([b.setpoint_rad[:, j], b.measured_rad[:, j]])
            jobs.append(scalars(joint_entity(name), pair))
        jobs.append(scalars("cycle/tracking_error_rad", b.measured_rad - b.setpoint_rad))
        jobs.append(scalars("cycle/pivot_error_mm", b.pivot_error_mm))
        limits = self._limits_job(b, sink)
        if limits is not None:
            jobs.append(limits)
        finite = np.flatnonzero(np.isfinite(b.clearance_mm))
        if finite.size:
            jobs.append(
                scalars("cycle/clearance_mm/monitor", b.clearance_mm[finite], b.times(finite))
            )
        jobs.append(lambda: self._phase_events(b, sink))
        if self.kinematics is not None:
            jobs.extend(self._geometry_jobs(b, sink))
        return jobs

    def _limits_job(self, b: Cycles, sink: Sink, *, final: bool = False) -> Job | None:
        """Limit lines: a row at the first cycle of each :data:`LIMIT_PERIOD_S` slot not
        drawn yet (straight lines between them), and with ``final`` at the batch's last."""
        slots = np.floor(b.t_op_s / LIMIT_PERIOD_S)
        _, first = np.unique(slots, return_index=True)
        rows = first[slots[first] > self._last_limit_slot].tolist()
        if final and (not rows or rows[-1] != len(b) - 1):
            rows.append(len(b) - 1)
        if not rows:
            return None
        self._last_limit_slot = max(self._last_limit_slot, float(slots[rows[-1]]))
        at = b.times(rows)
        lim = self.limits
        k = len(rows)
        pivot = np.tile([lim.pivot_error_hard_mm, lim.pivot_error_warning_mm], (k, 1))
        clear = np.tile([lim.organ_clearance_hard_mm, lim.organ_clearance_warning_mm], (k, 1))

        def job() -> None:
            sink.send("cycle/pivot_error_mm/limits", at, rr.Scalars.columns(scalars=pivot))
            sink.send("cycle/clearance_mm/limits", at, rr.Scalars.columns(scalars=clear))

        return job

    def closing_jobs(self, b: Cycles, sink: Sink) -> list[Job]:
        """What closes the recording's lines: the limit rows at the last cycle ``b``."""
        job = self._limits_job(b, sink, final=True)
        return [job] if job is not None else []

    def _phase_events(self, b: Cycles, sink: Sink) -> None:
        kinds = b.kind.astype(np.int64)
        changes = (np.flatnonzero(np.diff(kinds)) + 1).tolist()
        idx = changes if self._last_kind == int(kinds[0]) else [0, *changes]
        for i in idx:
            sink.log_at(
                "events/phase",
                float(b.t_op_s[i]),
                None if b.t_mono_s is None else float(b.t_mono_s[i]),
                rr.TextLog(f"phase: {phase_name(int(kinds[i]))}", level="DEBUG"),
            )
        self._last_kind = int(kinds[-1])

    def _geometry_jobs(self, b: Cycles, sink: Sink) -> list[Job]:
        kin = self.kinematics
        assert kin is not None
        ok = np.all(np.isfinite(b.measured_rad), axis=1)
        n = int(ok.sum())
        if n == 0:  # no pose this batch: nothing to draw
            return []
        poses = arm_poses(kin, b.measured_rad[ok])
        times = b.times(ok)
        port = np.asarray(kin.port_mm, dtype=np.float64).reshape(1, 3)
        pivot_seg = np.stack([np.broadcast_to(port, (n, 3)), poses.axis_point_mm], axis=1)
        links = poses.links_mm.astype(np.float32)
        tip = poses.tip_mm.astype(np.float32)
        q3 = b.measured_rad[ok, :3].copy()
        arm_joints = links[:, 1:, :].reshape(-1, 3)

        def strips(entity: str, arr: NDArray[np.float32]) -> Job:
            return lambda: sink.send(entity, times, rr.LineStrips3D.columns(strips=arr))

        def points(entity: str, arr: Any) -> Job:
            return lambda: sink.send(entity, times, rr.Points3D.columns(positions=arr))

        jobs = [
            strips(CYCLE_ENTITY, poses.forceps_mm.astype(np.float32)),
            points("patient/forceps/tip", tip),
            points("patient/tip_trail", tip),
            strips("patient/pivot_error", pivot_seg.astype(np.float32)),
            strips("patient/arm/links", links),
            lambda: sink.send(
                "patient/arm/joints",
                times,
                rr.Points3D.columns(positions=arm_joints).partition(np.full(n, 3)),
            ),
            points("joint_space/measured", q3),
            points("joint_space/trail", q3),
        ]
        if self.clearance is not None:
            jobs.extend(self._clearance_jobs(b, ok, poses, sink))
        return jobs

    def _clearance_jobs(
        self, b: Cycles, ok: NDArray[np.bool_], poses: ArmPoses, sink: Sink
    ) -> list[Job]:
        """Exact clearance of every surface at the first cycle of each
        :data:`CLEARANCE_PERIOD_S` slot not sampled yet; one job per sampled cycle."""
        model = self.clearance
        assert model is not None
        t_op = b.t_op_s[ok]
        slots = np.floor(t_op / CLEARANCE_PERIOD_S)
        _, first = np.unique(slots, return_index=True)
        first = first[slots[first] > self._last_clearance_slot]
        if first.size == 0:
            return []
        self._last_clearance_slot = float(slots[first[-1]])
        pivot = b.pivot_error_mm[ok]
        rows = first.tolist()
        values: list[dict[str, float]] = []
        jobs: list[Job] = []
        for i in rows:  # one exact clearance per job (0.1-0.9 ms each)
            x, y, z = (float(v) for v in poses.tip_mm[i])

            def job(i: int = i, tip: tuple[float, float, float] = (x, y, z)) -> None:
                values.append(model.exact(tip, float(pivot[i])))

            jobs.append(job)
        t_mono = None if b.t_mono_s is None else b.t_mono_s[ok][rows]
        at = time_columns(t_op[rows], t_mono)

        def send() -> None:
            for name in values[0] if values else ():
                col = np.array([v[name] for v in values])
                sink.send(
                    f"cycle/clearance_mm/{safe_name(name)}", at, rr.Scalars.columns(scalars=col)
                )

        jobs.append(send)
        return jobs
