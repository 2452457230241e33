"""``saroa client jog``: drive the tip from the keyboard through ``servo_cr``.

Keys (a terminal gives key presses and auto-repeat, never releases: a key counts as held for
:data:`HOLD_AFTER_KEY_S` after its last press or repeat):

=============  ==========================================================
arrow up/down  tip +x / -x (patient frame)
arrow l/r      tip -y / +y
``i`` / ``o``  insert / retract along the forceps axis
``+`` / ``-``  speed step up / down (:data:`SPEEDS_MM_S`)
space          hold: stop at once (no more increments; the deadman stops the arm)
``!``          emergency stop
``q``          quit
=============  ==========================================================

While a key is held, one ``servo_cr`` goes out every :data:`SEND_PERIOD_S` with the increment
speed x period along its direction; when it is released the increments stop and the
service's deadman (100 ms) brings the arm to a controlled stop. The state machine
(:class:`JogState`) is pure: keys and times in, increments out; the terminal loop is
:func:`run_jog`.
"""

from __future__ import annotations

import contextlib
import os
import select
import sys
import termios
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

SEND_PERIOD_S = 0.02
"""50 Hz: ``servo_cr``'s highest rate."""

HOLD_AFTER_KEY_S = 0.12
"""A key counts as held this long after its last press or auto-repeat (typical terminal
auto-repeat is 25-40 Hz after a 250-600 ms delay: the first press moves one step, then the
repeat keeps it going)."""

SPEEDS_MM_S = (1.0, 2.0, 5.0, 10.0, 20.0)
"""Speed steps, mm/s (the last is the service's tip-speed limit inside the body)."""

KEYS: dict[bytes, str] = {
    b"\x1b[A": "up",
    b"\x1b[B": "down",
    b"\x1b[C": "right",
    b"\x1b[D": "left",
    b"\x1bOA": "up",
    b"\x1bOB": "down",
    b"\x1bOC": "right",
    b"\x1bOD": "left",
    b"i": "insert",
    b"o": "retract",
    b"+": "faster",
    b"=": "faster",
    b"-": "slower",
    b" ": "hold",
    b"!": "estop",
    b"q": "quit",
    b"\x03": "quit",
}

DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "up": (1.0, 0.0, 0.0),
    "down": (-1.0, 0.0, 0.0),
    "left": (0.0, -1.0, 0.0),
    "right": (0.0, 1.0, 0.0),
}


def parse_keys(data: bytes) -> list[str]:
    """Actions in a chunk read from the terminal (escape sequences and single keys);
    unknown bytes are skipped."""
    out: list[str] = []
    i = 0
    while i < len(data):
        for n in (3, 1):
            k = data[i : i + n]
            if k in KEYS:
                out.append(KEYS[k])
                i += n
                break
        else:
            i += 1
    return out


@dataclass
class JogState:
    """Which direction is held, how fast, and when the next increment is due."""

    speed_index: int = 1
    held: str | None = None
    held_until_s: float = 0.0
    next_send_s: float = 0.0
    axis: FloatArray = field(default_factory=lambda: np.array([0.0, 0.0, -1.0]))
    """The forceps axis (unit, port -> tip) for insert/retract; the caller updates it."""

    @property
    def speed_mm_s(self) -> float:
        return SPEEDS_MM_S[self.speed_index]

    def key(self, action: str, now_s: float) -> str | None:
        """Apply one key; returns a command for the caller (``hold``, ``estop``, ``quit``)
        or None."""
        if action == "faster":
            self.speed_index = min(self.speed_index + 1, len(SPEEDS_MM_S) - 1)
            return None
        if action == "slower":
            self.speed_index = max(self.speed_index - 1, 0)
            return None
        if action in ("hold", "estop", "quit"):
            self.held = None
            return action
        if self.held != action:
            self.next_send_s = now_s  # a new direction goes at once
        self.held, self.held_until_s = action, now_s + HOLD_AFTER_KEY_S
        return None

    def increment(self, now_s: float) -> FloatArray | None:
        """The ``servo_cr`` increment due at ``now_s`` (mm, patient frame), or None."""
        if self.held is None or now_s > self.held_until_s:
            self.held = None
            return None
        if now_s < self.next_send_s:
            return None
        self.next_send_s = max(self.next_send_s + SEND_PERIOD_S, now_s)
        step = self.speed_mm_s * SEND_PERIOD_S
        if self.held in ("insert", "retract"):
            sign = 1.0 if self.held == "insert" else -1.0
            return np.asarray(sign * step * self.axis, dtype=np.float64)
        return np.asarray(DIRECTIONS[self.held], dtype=np.float64) * step


def run_jog(
    send: Callable[[FloatArray], str],
    command: Callable[[str], str],
    axis: Callable[[], FloatArray | None],
    *,
    stdin: TextIO | None = None,
    out: TextIO | None = None,
    clock: Callable[[], float] = time.monotonic,
) -> int:
    """The terminal loop: keys from ``stdin`` (raw mode if it is a terminal), increments to
    ``send`` (returns a status line), ``hold``/``estop`` to ``command``; the forceps axis from
    ``axis()`` now and then. Returns the exit code (0 on ``q``)."""
    inp = stdin or sys.stdin
    outp = out or sys.stdout
    fd = inp.fileno()
    state = JogState()
    saved = None
    if os.isatty(fd):
        saved = termios.tcgetattr(fd)
        tty.setcbreak(fd)
    status = "ready"
    last_axis_s = -1.0
    try:
        outp.write(
            "jog: arrows move the tip, i/o insert/retract, +/- speed, space hold, ! estop, q quit\n"
        )
        outp.flush()
        while True:
            now = clock()
            if now - last_axis_s > 0.5:
                a = axis()
                if a is not None:
                    state.axis = a
                last_axis_s = now
            r, _, _ = select.select([fd], [], [], SEND_PERIOD_S / 2)
            if r:
                data = os.read(fd, 64)
                if not data:
                    return 0
                for action in parse_keys(data):
                    cmd = state.key(action, clock())
                    if cmd == "quit":
                        command("hold")
                        outp.write("\njog: quit\n")
                        return 0
                    if cmd is not None:
                        status = command(cmd)
            inc = state.increment(clock())
            if inc is not None:
                status = send(inc)
            outp.write(f"\r{state.speed_mm_s:5.1f} mm/s  {status[:70]:<70}")
            outp.flush()
    finally:
        if saved is not None:
            with contextlib.suppress(termios.error):
                termios.tcsetattr(fd, termios.TCSADRAIN, saved)
