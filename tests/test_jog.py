"""The jog state machine (``service.jog``), stepped with chosen keys and times."""

from __future__ import annotations

import numpy as np
import pytest

from service.jog import HOLD_AFTER_KEY_S, SEND_PERIOD_S, SPEEDS_MM_S, JogState, parse_keys


def test_keys_and_escape_sequences_parse() -> None:
    assert parse_keys(b"\x1b[A\x1b[Di+ q") == ["up", "left", "insert", "faster", "hold", "quit"]
    assert parse_keys(b"\x1bOBzz") == ["down"]  # unknown bytes skipped


def test_a_held_key_sends_at_50_hz_and_stops_when_released() -> None:
    s = JogState()
    assert s.key("up", 0.0) is None
    inc = s.increment(0.0)
    assert inc is not None
    np.testing.assert_allclose(inc, [SPEEDS_MM_S[1] * SEND_PERIOD_S, 0.0, 0.0])
    assert s.increment(0.005) is None  # not due yet
    assert s.increment(SEND_PERIOD_S) is not None
    sends = 0
    t = SEND_PERIOD_S
    while t < 1.0:  # auto-repeat every 33 ms keeps it held
        t += 0.01
        if abs((t * 1000) % 33) < 10:
            s.key("up", t)
        if s.increment(t) is not None:
            sends += 1
    assert 40 <= sends <= 52, sends
    last = t
    assert s.increment(last + HOLD_AFTER_KEY_S + 0.01) is None  # released: the deadman stops it
    assert s.held is None


def test_speed_steps_and_insert_along_the_axis() -> None:
    s = JogState(axis=np.array([0.0, 0.6, -0.8]))
    for _ in range(10):
        s.key("faster", 0.0)
    assert s.speed_mm_s == SPEEDS_MM_S[-1]
    s.key("insert", 0.0)
    inc = s.increment(0.0)
    assert inc is not None
    np.testing.assert_allclose(inc, np.array([0.0, 0.6, -0.8]) * SPEEDS_MM_S[-1] * SEND_PERIOD_S)
    s.key("retract", 0.05)
    inc = s.increment(0.05)
    assert inc is not None and inc[2] > 0  # out of the body


@pytest.mark.parametrize("key", ["hold", "estop", "quit"])
def test_commands_stop_the_increments(key: str) -> None:
    s = JogState()
    s.key("left", 0.0)
    assert s.key(key, 0.01) == key
    assert s.increment(0.02) is None
