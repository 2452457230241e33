"""The streaming loop on its own, cycle by cycle: a fake driver (perfect tracking, one cycle
late), a scripted guard, and the loop's hook called with explicit times. How each way of
ending is reported: completed, cancelled, paused, estop, and a monitor stop in a ramp."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from drivers.base import ArmDriver, CommandResult, CommandStatus, Lifecycle, MeasuredState
from service.streamer import (
    ALLOW,
    Execution,
    ExecutionResult,
    GuardAction,
    GuardDecision,
    Outcome,
    merge_summaries,
)
from tests.test_safety_common import measured

PERIOD_S = 0.004
K = 50
Q = np.linspace(0.0, 0.1, K)[:, None] * np.ones((1, 5))  # (K, 5) rad, a straight ramp


class FakeDriver(ArmDriver):
    """Holds the cycle hook; the arm is where the last setpoint put it, one cycle later."""

    def __init__(self) -> None:
        super().__init__()
        self.hook: Callable[[float], None] | None = None
        self.q = Q[0].copy()
        self.pending: np.ndarray | None = None
        self.sent: list[np.ndarray] = []
        self.quick_stops = 0

    def set_cycle_hook(self, hook: Callable[[float], None] | None) -> None:
        self.hook = hook

    def read_state(self) -> MeasuredState:
        if self.pending is not None:
            self.q, self.pending = self.pending, None
        return measured(self.q)

    def drive_status(self) -> Any:
        return None

    def send_setpoint(self, q_rad: Any, t_s: float) -> CommandResult:
        # no time-order check: the tests call the hook with times of their own
        return self._send_setpoint(np.asarray(q_rad, dtype=float), t_s)

    def _send_setpoint(self, q_rad: np.ndarray, t_s: float) -> CommandResult:
        self.sent.append(np.array(q_rad))
        self.pending = np.array(q_rad)
        return CommandResult(CommandStatus.OK, "sent")

    def quick_stop(self) -> CommandResult:
        self.quick_stops += 1
        return CommandResult(CommandStatus.OK, "quick stop")

    def start(self) -> CommandResult:
        return CommandResult(CommandStatus.OK, "started")

    @property
    def lifecycle(self) -> Lifecycle:
        return Lifecycle.ACTIVE

    def enable(self, *, timeout_s: float = 2.0) -> CommandResult:
        return CommandResult(CommandStatus.OK, "enabled")

    def disable(self, *, timeout_s: float = 1.0) -> CommandResult:
        return CommandResult(CommandStatus.OK, "disabled")

    def _shutdown(self, *, hold: bool = False) -> None:
        pass


class ScriptedGuard:
    """ALLOW, except ``feedback[i]`` / ``setpoint[i]`` on the i-th call."""

    def __init__(self) -> None:
        self.streaming = False
        self.feedback: dict[int, GuardDecision] = {}
        self.setpoint: dict[int, GuardDecision] = {}
        self._nf = 0
        self._ns = 0

    def on_feedback(self, *_: Any) -> GuardDecision:
        self._nf += 1
        return self.feedback.get(self._nf - 1, ALLOW)

    def on_setpoint(self, *_: Any) -> GuardDecision:
        self._ns += 1
        return self.setpoint.get(self._ns - 1, ALLOW)


def ramp_of(n: int) -> Callable[[int], np.ndarray]:
    """A stop ramp of ``n`` setpoints that eases from where index k was to a halt."""

    def ramp(k: int) -> np.ndarray:
        step = Q[min(k + 1, K - 1)] - Q[k]
        frac = np.cumsum(np.linspace(1.0, 0.0, n + 1)[1:]) / n
        return Q[k] + step * frac[:, None] * n / 2

    return ramp


def start(
    guard: ScriptedGuard | None = None, n_ramp: int = 5
) -> tuple[Execution, FakeDriver, ScriptedGuard]:
    drv, g = FakeDriver(), guard or ScriptedGuard()
    ex = Execution(drv, g, Q, PERIOD_S, ramp_of(n_ramp), settle_timeout_s=0.2)
    ex.start()
    return ex, drv, g


def cycles(ex: Execution, drv: FakeDriver, n: int, t0: float = 100.0) -> None:
    for i in range(n):
        if drv.hook is None:
            return
        drv.hook(t0 + (len(drv.sent) + i) * PERIOD_S)


def run_to_end(ex: Execution, drv: FakeDriver) -> None:
    t = 100.0
    while drv.hook is not None and t < 110.0:
        drv.hook(t)
        t += PERIOD_S


def test_completed_trajectory_succeeds_with_every_setpoint_sent_in_order() -> None:
    ex, drv, _ = start()
    run_to_end(ex, drv)
    r = ex.result
    assert r is not None and r.outcome is Outcome.SUCCEEDED, r
    assert r.trajectory_setpoints_sent == K and r.stop_ramp_setpoints == 0
    np.testing.assert_array_equal(np.array(drv.sent), Q)
    assert r.stop_from_index is None and drv.hook is None


def test_cancel_ramps_down_and_ends_cancelled() -> None:
    ex, drv, _ = start()
    cycles(ex, drv, 10)
    ex.cancel("stop please")
    run_to_end(ex, drv)
    r = ex.result
    assert r is not None and r.outcome is Outcome.CANCELLED and r.reason == "stop please"
    assert r.trajectory_setpoints_sent == 10 and r.stop_ramp_setpoints == 5
    assert r.trajectory_setpoints_after_trip == 0
    assert r.stop_from_index == 9  # the ramp starts from the last sent trajectory sample
    assert drv.quick_stops == 0


def test_pause_is_the_same_stop_but_ends_paused_with_where_it_started() -> None:
    ex, drv, _ = start()
    cycles(ex, drv, 20)
    assert ex.pause("hold on")
    run_to_end(ex, drv)
    r = ex.result
    assert r is not None and r.outcome is Outcome.PAUSED and r.reason == "hold on"
    assert r.trajectory_setpoints_sent == 20 and r.stop_ramp_setpoints == 5
    assert r.stop_from_index == 19 and drv.quick_stops == 0
    np.testing.assert_allclose(drv.sent[-1], ex.last_setpoint)  # type: ignore[arg-type]


def test_pause_after_the_last_setpoint_is_ignored_and_the_move_succeeds() -> None:
    ex, drv, _ = start()
    cycles(ex, drv, K)  # every trajectory setpoint is out: settling
    assert not ex.pause()  # refused: nothing left to pause
    run_to_end(ex, drv)
    assert ex.result is not None and ex.result.outcome is Outcome.SUCCEEDED


def test_estop_is_a_cancelled_quick_stop() -> None:
    ex, drv, _ = start()
    cycles(ex, drv, 10)
    ex.estop("button")
    cycles(ex, drv, 1)
    r = ex.result
    assert r is not None and r.outcome is Outcome.CANCELLED and r.reason == "button"
    assert drv.quick_stops == 1 and drv.hook is None


def trip_in_the_ramp(
    request: str, cycle: int, decision: GuardDecision
) -> tuple[ExecutionResult, FakeDriver]:
    """``request`` ("pause" or "cancel") after 10 cycles, then the monitor's ``decision`` at
    ``cycle`` while the 8-setpoint stop ramp runs; the run to its end."""
    g = ScriptedGuard()
    g.feedback[cycle] = decision
    ex, drv, _ = start(g, n_ramp=8)
    cycles(ex, drv, 10)
    getattr(ex, request)()
    run_to_end(ex, drv)
    assert ex.result is not None
    return ex.result, drv


def test_a_monitor_quick_stop_in_a_pause_ramp_is_stopped_by_safety() -> None:
    """A pause (or cancel) asked for a stop; a monitor trip during its ramp is still the
    monitor's: stopped_by_safety, not paused or cancelled."""
    for request in ("pause", "cancel"):
        hard = GuardDecision(GuardAction.QUICK_STOP, False, "pivot error 3 mm > 2 mm")
        r, drv = trip_in_the_ramp(request, 12, hard)
        assert r.outcome is Outcome.STOPPED_BY_SAFETY, (request, r)
        assert r.reason == "pivot error 3 mm > 2 mm" and drv.quick_stops == 1


def test_a_rejected_setpoint_quick_stops_before_it_is_sent() -> None:
    g = ScriptedGuard()
    g.setpoint[7] = GuardDecision(GuardAction.QUICK_STOP, False, "clearance 1.2 mm < 2 mm")
    ex, drv, _ = start(g)
    run_to_end(ex, drv)
    r = ex.result
    assert r is not None and r.outcome is Outcome.STOPPED_BY_SAFETY
    assert len(drv.sent) == 7 and r.rejected_setpoints == 1 and drv.quick_stops == 1


def test_cancel_during_a_pause_ramp_ends_the_run_cancelled() -> None:
    ex, drv, _ = start(n_ramp=8)
    cycles(ex, drv, 10)
    assert ex.pause()
    cycles(ex, drv, 3)  # ramping down
    ex.cancel("never mind")
    run_to_end(ex, drv)
    r = ex.result
    assert r is not None and r.outcome is Outcome.CANCELLED and r.reason == "never mind"
    assert r.stop_ramp_setpoints == 8 and drv.quick_stops == 0  # the same ramp, to its end


def test_a_monitor_controlled_stop_in_a_pause_ramp_is_stopped_by_safety() -> None:
    """A SOFT finding (e.g. tip speed) while a pause or cancel ramps down: the ramp goes on,
    but the run is the monitor's stop, with the monitor's reason."""
    for request in ("pause", "cancel"):
        soft = GuardDecision(GuardAction.CONTROLLED_STOP, True, "tip speed 21 mm/s > 20 mm/s")
        r, drv = trip_in_the_ramp(request, 13, soft)
        assert r.outcome is Outcome.STOPPED_BY_SAFETY, (request, r)
        assert r.reason == soft.reason and r.trip_cycle == 13 and drv.quick_stops == 0


def test_an_operation_in_segments_sums_its_segments_in_the_final_summary() -> None:
    """Paused after 20 samples, then the whole trajectory again as the resumed segment: the
    final figures count both segments (the pause ramp included), not the last alone."""
    ex1, drv1, _ = start()
    cycles(ex1, drv1, 20)
    assert ex1.pause("hold on")
    run_to_end(ex1, drv1)
    ex2, drv2, _ = start()
    run_to_end(ex2, drv2)
    assert ex1.result is not None and ex2.result is not None
    first, last = ex1.result.summary(Q), ex2.result.summary(Q)
    merged = merge_summaries([first, last])
    assert merged["outcome"] == "succeeded" and merged["reason"] == last["reason"]
    assert merged["trajectory_setpoints_sent"] == 20 + K
    assert merged["stop_ramp_setpoints"] == 5 and last["stop_ramp_setpoints"] == 0
    assert merged["cycles"] == first["cycles"] + last["cycles"]
    assert merged["achieved_duration_s"] == pytest.approx(
        first["achieved_duration_s"] + last["achieved_duration_s"]
    )
    assert merged["planned_duration_s"] == first["planned_duration_s"]
    key = "tracking_error_max_rad"
    assert merged[key] == [max(a, b) for a, b in zip(first[key], last[key], strict=True)]
    rms = zip(
        merged["tracking_error_rms_rad"],
        first["tracking_error_rms_rad"],
        last["tracking_error_rms_rad"],
        strict=True,
    )
    assert all(min(a, b) - 1e-12 <= r <= max(a, b) + 1e-12 for r, a, b in rms)
    assert merge_summaries([last]) == last
    with pytest.raises(ValueError, match="no segment summaries"):
        merge_summaries([])
