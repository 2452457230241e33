"""The in-process backend of the control interface: the same core, in the caller's threads
(fast service tests, diagnostics)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from service.control.interface import ControlConfig, EventKind, MonitorSpec, Outcome, ResultCode
from service.control.local import InProcessArmControl
from tests.test_control_process import HOME_TIP_MM, move, spec


def test_in_process_control_streams_and_quick_stops(tmp_path: Path) -> None:
    short = move(HOME_TIP_MM, HOME_TIP_MM + np.array([0.0, 8.0, 0.0]))
    c = InProcessArmControl(
        ControlConfig(
            run_dir=str(tmp_path),
            monitor=MonitorSpec("bladder"),
            interface="virtual",
            q0_rad=tuple(float(v) for v in short.q_rad[0]),
        )
    )
    assert c.start().ok
    try:
        st = c.status()
        assert st.alive and st.monitor_latched and st.realtime.policy == "SCHED_OTHER"
        assert "in-process" in st.realtime.fallback_reason
        assert c.enable().ok and c.reset().ok
        assert c.start_segment(spec("local-1", short)).ok
        assert c.start_segment(spec("local-x", short)).code is ResultCode.BUSY
        assert c.quick_stop("test").ok
        assert c.start_segment(spec("local-2", short)).code is ResultCode.LATCHED
        ev = c.wait_event(EventKind.SEGMENT_ENDED, 5.0, segment_id="local-1")
        # the caller's interpreter may stall the loop first (this backend is not the
        # product's loop): then the monitor stopped it for timing before the quick stop
        assert ev is not None and ev.trip is not None, ev
        if ev.outcome is Outcome.CANCELLED:
            assert ev.trip["check"] == "emergency_stop"
        else:
            assert ev.outcome is Outcome.STOPPED_BY_SAFETY
            assert ev.trip["check"] in ("deadline", "feedback_age"), ev.trip
        assert c.status().monitor_latched
        tel = c.telemetry()
        assert np.sum(tel.segment_id == "local-1") >= 1
        assert c.sim is not None and len(c.sim.frames()) > 0
    finally:
        c.close()
