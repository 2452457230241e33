"""The test rig's timing profile: what the behavioural tests run under, and why.

The suite runs on a shared 2-core virtual machine. There, ``cyclictest -m -p 96 -t 2 -a
-i 1000`` (a C thread at SCHED_FIFO 96, memory locked) saw wake-up latencies of 22.8 ms and
13.1 ms within 60 s while the suite ran (average 0.1 ms): the host, not this code, stops
the guest now and then. Two such stalls back to back, or one in the simulated drives'
process and one in the control process, exceed the product's 50 ms feedback watchdog, and a
test of pause, cancel or recording then fails on a timing stop it does not test.

So tests that assert behaviour other than timing run with the driver's feedback watchdog
and the simulated drives' SYNC-loss reaction at 150 ms (the user-mode Linux rig's value,
``tests/hil/test_hil_service.py``): the monitor's feedback limit follows at 80 % of it
(:func:`safety.config.production_limits`). Everything else (deadline limits, the drives'
host-heartbeat consumer, following error, pivot and clearance) stays at production values.
The tests of the timing faults themselves (``test_fault_matrix.py``, ``test_streamer.py``,
the watchdog tests in ``test_drivers_integration.py`` and ``test_control_process.py``)
pass the production values explicitly.

``tests/conftest.py`` sets ``SAROA_BUS__FEEDBACK_TIMEOUT_S`` for every service a test
builds from settings (in-process or ``saroa serve`` subprocesses, which inherit the
environment); :func:`control_timing` gives the same for a ``ControlConfig``.
"""

from __future__ import annotations

from typing import Any

#: The driver's feedback watchdog and the simulated drives' SYNC loss on the test rig, s.
RIG_FEEDBACK_TIMEOUT_S = 0.15
#: The product's (``[bus] feedback_timeout_s``' default).
PRODUCTION_FEEDBACK_TIMEOUT_S = 0.05


def control_timing(feedback_timeout_s: float = RIG_FEEDBACK_TIMEOUT_S) -> dict[str, Any]:
    """``ControlConfig`` fields for the rig's timing profile (or the product's)."""
    return {
        "driver_options": {"feedback_timeout_s": feedback_timeout_s},
        "sim_sync_loss_timeout_s": feedback_timeout_s,
    }
