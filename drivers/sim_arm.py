"""The simulated Saroa arm: five CiA 402 drives on a python-can bus, with fault injection.

Each ``SimDrive`` speaks the same frames as a real drive (through ``drivers.cia402``): NMT,
boot-up and heartbeat (0x1017), SYNC -> TPDO1 (0x6064 + 0x6041), RPDO1 (0x607A + 0x6040),
EMCY, and SDO through a ``canopen.LocalNode`` (the real SDO server code) whose object
dictionary holds the objects the host configures.

Servo model, per joint: the latched target (0x607A) drives a reference limited in velocity
and acceleration, a first-order lag (time constant ``lag_tau_s``, speed bounded at twice the
velocity limit) closed on the encoder moves the joint, and the encoder quantises to counts.
Following error (0x6065 window for 0x6066 ms) sets statusword bit 13 and faults (EMCY 0x8611).
Quick stop ramps down at 0x6085, then stays in QUICK STOP ACTIVE (0x605A = 5..8) or goes to
SWITCH ON DISABLED (1..4). The host-heartbeat consumer (0x1016) quick-stops an enabled drive
when the host heartbeat is missing for longer than the consumer time (EMCY 0x8130).

Time: the simulation advances on each SYNC by a deterministic step (the nominal period, from
``sync_period_s`` or 0x60C2, else the measured SYNC interval). When SYNC stops, enabled drives
quick-stop (SYNC loss, EMCY 0x8100) and ``tick`` keeps their own loops running from the clock
("free-run"), so a dead host still ends at rest.
Drive it frame by frame (``handle`` + ``tick``, or ``poll``) for deterministic tests, or with
its own thread (``start``). ``main`` runs it as a process on any python-can interface.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import random
import signal
import struct
import sys
import threading
import time
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from types import FrameType, TracebackType
from typing import Any, Self

import can
import canopen
import numpy as np
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable, datatypes
from numpy.typing import ArrayLike

from drivers import cia402
from drivers.base import Clock, FloatArray, MonotonicClock, open_bus
from drivers.cia402 import Cia402State, Command, Event, FrameKind, NmtCommand, NmtState
from drivers.errors import BusUnavailableError, InvalidInputError

LOG = logging.getLogger(__name__)

S = Cia402State
Frame = tuple[int, bytes]

DEFAULT_QD_MAX_RAD_S: tuple[float, ...] = tuple(np.radians([20.0, 20.0, 20.0, 30.0, 30.0]))
"""Saroa velocity limits (planning/data/saroa.toml), rad/s."""
DEFAULT_QDD_MAX_RAD_S2: tuple[float, ...] = tuple(np.radians([40.0, 40.0, 40.0, 60.0, 60.0]))
"""Saroa acceleration limits, rad/s^2."""

IDLE_POLL_S = 0.005
"""The arm's thread ticks (SYNC-loss and heartbeat timing) at least this often when no frame
comes; frames wake it at once."""
ACTUATOR_SPEED_FACTOR = 2.0
"""The motor's top speed as a multiple of the joint's velocity limit: bounds the lag stage, so
a jump in the loop (an encoder slip) is corrected at a finite speed, as on a real axis."""

_POWERED = (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE)
_SDO_ABORT_VALUE_RANGE = 0x06090030
_SDO_ABORT_CANNOT_MAP = 0x06040041


# --- one drive --------------------------------------------------------------------------------


class SimDrive:
    """One simulated CiA 402 drive in CSP. No I/O: methods return the frames to send.

    Positions in rad unless named ``_counts``; ``scale`` converts. State is read by tests and
    by ``SimArm``; fault-injection flags are plain attributes set through ``SimArm``.
    """

    def __init__(
        self,
        node_id: int,
        *,
        q0_rad: float,
        qd_max_rad_s: float,
        qdd_max_rad_s2: float,
        lag_tau_s: float,
        scale: cia402.PositionScale,
        quick_stop_decel_rad_s2: float,
        following_error_window_rad: float,
        following_error_timeout_ms: int,
        quick_stop_option: int,
        heartbeat_ms: int,
    ) -> None:
        for name, v in (
            ("qd_max_rad_s", qd_max_rad_s),
            ("qdd_max_rad_s2", qdd_max_rad_s2),
            ("lag_tau_s", lag_tau_s),
            ("quick_stop_decel_rad_s2", quick_stop_decel_rad_s2),
        ):
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"node {node_id}: {name} {v} must be finite and > 0")
        self.node_id = cia402.check_node_id(node_id)
        self.scale = scale
        self.qd_max_rad_s = qd_max_rad_s
        self.qdd_max_rad_s2 = qdd_max_rad_s2
        self.lag_tau_s = lag_tau_s
        self.quick_stop_decel_rad_s2 = quick_stop_decel_rad_s2
        self.fe_window_counts = scale.magnitude_to_counts(
            following_error_window_rad, quantity="following error window"
        )
        self.fe_timeout_s = following_error_timeout_ms / 1000.0
        self.quick_stop_option = quick_stop_option
        self.heartbeat_ms = heartbeat_ms
        self.mode_of_operation = cia402.MODE_CSP
        self.interpolation_period_s: float | None = None
        self._period_value = 0
        self._period_index = -3
        # NMT and CiA 402 state
        self.nmt_state = NmtState.BOOTUP
        self.state = S.START
        self.controlword = 0
        self.pending: cia402.Rpdo1 | None = None
        # servo
        self.q_true_rad = q0_rad
        self.ref_rad = q0_rad
        self.ref_v_rad_s = 0.0
        self.demand_rad = q0_rad
        self.prev_demand_rad = q0_rad
        self.internal_limit = False
        self.t_sim_s = 0.0
        self.fe_exceeded_s = 0.0
        self.following_error = False
        # heartbeat producer and host-heartbeat consumer (0x1016:01)
        self.next_heartbeat_s = -math.inf
        self.consumer_node_id = 0
        self.consumer_ms = 0
        self.host_heartbeat_s: float | None = None
        self.host_heartbeat_lost = False
        # fault injection
        self.stuck = False
        self.sto = False
        self.silent = False
        self.heartbeat_silent = False
        self.encoder_offset_counts = 0
        self.drift_rate_rad_s = 0.0
        self.drift_rad = 0.0
        self.drop_count = 0
        self.drop_probability = 0.0
        self.delay_s = 0.0
        self.emcy_sent: list[cia402.Emcy] = []

    # -- readings ---------------------------------------------------------------------------------

    @property
    def position_counts(self) -> int:
        """Position actual value (0x6064): quantised true position plus any encoder offset."""
        return (
            self.scale.rad_to_counts(self.q_true_rad + self.drift_rad) + self.encoder_offset_counts
        )

    @property
    def q_measured_rad(self) -> float:
        return self.scale.counts_to_rad(self.position_counts)

    def statusword(self) -> int:
        """Statusword (0x6041) for the current state and flags."""
        state = S.NOT_READY_TO_SWITCH_ON if self.state is S.START else self.state
        enabled = state is S.OPERATION_ENABLED
        error_counts = abs(self.demand_rad - self.q_measured_rad) * abs(self.scale.counts_per_rad)
        return cia402.encode_statusword(
            state,
            voltage_enabled=not self.sto,
            target_reached=enabled and error_counts <= 1.0 and self.ref_v_rad_s == 0.0,
            internal_limit=self.internal_limit,
            follows_command=enabled,
            following_error=self.following_error,
        )

    # -- NMT ----------------------------------------------------------------------------------

    def boot(self) -> list[Frame]:
        """Power on: CiA 402 transitions 0 and 1, NMT boot-up message, PRE-OPERATIONAL."""
        for event in (Event.POWER_ON, Event.INITIALISED):
            self._take(event)
        self._power_off_hold()
        self.following_error = False
        self.fe_exceeded_s = 0.0
        self.host_heartbeat_s = None
        self.host_heartbeat_lost = False
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.next_heartbeat_s = -math.inf
        return [(cia402.heartbeat_cob_id(self.node_id), cia402.encode_heartbeat(NmtState.BOOTUP))]

    def on_nmt(self, command: NmtCommand) -> list[Frame]:
        if command in (NmtCommand.RESET_NODE, NmtCommand.RESET_COMMUNICATION):
            if command is NmtCommand.RESET_NODE:
                self.state = S.START
            return self.boot() if command is NmtCommand.RESET_NODE else self._reset_comm()
        new = {
            NmtCommand.START: NmtState.OPERATIONAL,
            NmtCommand.STOP: NmtState.STOPPED,
            NmtCommand.ENTER_PRE_OPERATIONAL: NmtState.PRE_OPERATIONAL,
        }[command]
        left_operational = self.nmt_state is NmtState.OPERATIONAL and new is not self.nmt_state
        self.nmt_state = new
        if left_operational and self.state is S.OPERATION_ENABLED:
            self._take(Command.QUICK_STOP)  # abort connection (0x6007): quick stop
        return []

    def _reset_comm(self) -> list[Frame]:
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self.next_heartbeat_s = -math.inf
        return [(cia402.heartbeat_cob_id(self.node_id), cia402.encode_heartbeat(NmtState.BOOTUP))]

    def heartbeat(self, now_s: float) -> list[Frame]:
        """The heartbeat frame if one is due at ``now_s`` (period 0x1017 ms)."""
        if self.heartbeat_ms <= 0 or now_s < self.next_heartbeat_s or self.heartbeat_silent:
            return []
        period_s = self.heartbeat_ms / 1000.0
        self.next_heartbeat_s = (
            now_s + period_s
            if self.next_heartbeat_s + period_s <= now_s
            else self.next_heartbeat_s + period_s
        )
        return [(cia402.heartbeat_cob_id(self.node_id), cia402.encode_heartbeat(self.nmt_state))]

    def on_heartbeat(self, node_id: int, now_s: float) -> None:
        """A heartbeat from another node; feeds the consumer if it is the monitored one."""
        if self.consumer_ms > 0 and node_id == self.consumer_node_id:
            self.host_heartbeat_s = now_s
            self.host_heartbeat_lost = False

    def on_sync_lost(self) -> list[Frame]:
        """SYNC stopped: a CSP drive cannot follow; abort connection (0x6007 = 3), quick stop."""
        if self.state is not S.OPERATION_ENABLED or self.nmt_state is not NmtState.OPERATIONAL:
            return []
        self._take(Command.QUICK_STOP)
        return [
            self._emcy(
                cia402.EMCY_COMMUNICATION,
                cia402.ERROR_REGISTER_GENERIC | cia402.ERROR_REGISTER_COMMUNICATION,
            )
        ]

    def check_consumer(self, now_s: float) -> list[Frame]:
        """Heartbeat consumer: monitoring starts at the first heartbeat (CiA 301)."""
        if (
            self.consumer_ms <= 0
            or self.host_heartbeat_s is None
            or self.host_heartbeat_lost
            or now_s - self.host_heartbeat_s <= self.consumer_ms / 1000.0
        ):
            return []
        self.host_heartbeat_lost = True
        if self.state is S.OPERATION_ENABLED:
            self._take(Command.QUICK_STOP)
        return [
            self._emcy(
                cia402.EMCY_HEARTBEAT,
                cia402.ERROR_REGISTER_GENERIC | cia402.ERROR_REGISTER_COMMUNICATION,
            )
        ]

    # -- PDOs ---------------------------------------------------------------------------------

    def on_rpdo(self, data: bytes) -> None:
        """RPDO1 received: kept until the next SYNC latches it (transmission type 1)."""
        if self.nmt_state is NmtState.OPERATIONAL:
            self.pending = cia402.decode_rpdo1(data)

    def on_sync(self, dt_s: float) -> list[Frame]:
        """SYNC: step the servo by ``dt_s``, latch the pending RPDO1, answer with TPDO1."""
        frames = self.step(dt_s)
        if self.nmt_state is not NmtState.OPERATIONAL:
            return frames
        frames += self._latch()
        frames.append(
            (
                cia402.tpdo1_cob_id(self.node_id),
                cia402.encode_tpdo1(self.position_counts, self.statusword()),
            )
        )
        return frames

    def _latch(self) -> list[Frame]:
        rpdo, self.pending = self.pending, None
        if rpdo is None:
            return []
        frames: list[Frame] = []
        previous, self.controlword = self.controlword, rpdo.controlword
        before = self.state
        # Transition 16 (resume from QUICK STOP ACTIVE) needs option 5..8 and a *new* enable
        # command: a quick stop the drive took itself (host heartbeat lost) is not undone by
        # the host's cyclic 0x000F that was already being sent.
        resume = 5 <= self.quick_stop_option <= 8 and (
            cia402.decode_controlword(previous) is not Command.ENABLE_OPERATION
        )
        state, taken = cia402.apply_controlword(
            before, rpdo.controlword, previous, quick_stop_resume=resume
        )
        if self.sto and 2 in taken:
            state, taken = before, ()  # safe torque off: the power stage cannot be enabled
        self.state = state
        if 15 in taken:
            self.following_error = False
            self.fe_exceeded_s = 0.0
            frames.append(self._emcy(cia402.EMCY_NO_ERROR, 0))
        if state is S.OPERATION_ENABLED:
            target_rad = self.scale.counts_to_rad(rpdo.target_position_counts)
            if before is not S.OPERATION_ENABLED:
                self.ref_rad = self.q_measured_rad
                self.ref_v_rad_s = 0.0
                self.prev_demand_rad = target_rad
            self.demand_rad = target_rad
        elif state not in _POWERED:
            self._power_off_hold()
        return frames

    # -- servo model ----------------------------------------------------------------------------

    def step(self, dt_s: float) -> list[Frame]:
        """Advance the servo by ``dt_s`` seconds; returns EMCY frames of faults it raised."""
        if dt_s <= 0:
            return []
        self.t_sim_s += dt_s
        self.drift_rad += self.drift_rate_rad_s * dt_s
        frames: list[Frame] = []
        if self.state is S.OPERATION_ENABLED:
            self._track(dt_s)
        elif self.state in (S.QUICK_STOP_ACTIVE, S.FAULT_REACTION_ACTIVE):
            self._ramp_down(dt_s)
        else:
            self._power_off_hold()
            return frames
        if not self.stuck:
            q_fb = self.q_true_rad + self.encoder_offset_counts / self.scale.counts_per_rad
            dq = (self.ref_rad - q_fb) * (1.0 - math.exp(-dt_s / self.lag_tau_s))
            dq_max = ACTUATOR_SPEED_FACTOR * self.qd_max_rad_s * dt_s
            self.q_true_rad += min(max(dq, -dq_max), dq_max)
        if self.state is S.OPERATION_ENABLED:
            frames += self._check_following_error(dt_s)
        elif self.ref_v_rad_s == 0.0:
            if self.state is S.FAULT_REACTION_ACTIVE:
                self._take(Event.FAULT_REACTION_DONE)
                self._power_off_hold()
            elif self.quick_stop_option <= 4:
                self._take(Event.QUICK_STOP_DONE)
                self._power_off_hold()
        self.prev_demand_rad = self.demand_rad
        return frames

    def _track(self, dt_s: float) -> None:
        """Reference toward the demand: feed-forward of the demand's rate plus a correction no
        faster than what can still brake to the demand at ``a_max`` in discrete steps,
        ``v = -a dt / 2 + sqrt((a dt / 2)^2 + 2 a |e|)``; limited in velocity and acceleration."""
        v_max, a_max = self.qd_max_rad_s, self.qdd_max_rad_s2
        v_ff = (self.demand_rad - self.prev_demand_rad) / dt_s
        e = self.demand_rad - (self.ref_rad + v_ff * dt_s)
        half = 0.5 * a_max * dt_s
        v_brake = -half + math.sqrt(half * half + 2.0 * a_max * abs(e))
        v_corr = math.copysign(min(abs(e) / dt_s, v_brake), e)
        v_want = v_ff + v_corr
        v_des = min(max(v_want, -v_max), v_max)
        v = min(max(v_des, self.ref_v_rad_s - a_max * dt_s), self.ref_v_rad_s + a_max * dt_s)
        self.internal_limit = v != v_want
        self.ref_v_rad_s = v
        self.ref_rad += v * dt_s

    def _ramp_down(self, dt_s: float) -> None:
        dv = self.quick_stop_decel_rad_s2 * dt_s
        v = self.ref_v_rad_s
        v_new = 0.0 if abs(v) <= dv else v - math.copysign(dv, v)
        self.ref_rad += 0.5 * (v + v_new) * dt_s
        self.ref_v_rad_s = v_new
        self.internal_limit = False

    def _check_following_error(self, dt_s: float) -> list[Frame]:
        if self.fe_window_counts >= cia402.UINT32_MAX:
            return []  # window 0xFFFFFFFF switches monitoring off
        error_counts = abs(self.demand_rad - self.q_measured_rad) * abs(self.scale.counts_per_rad)
        if error_counts <= self.fe_window_counts:
            self.fe_exceeded_s = 0.0
            return []
        self.fe_exceeded_s += dt_s
        if self.fe_exceeded_s < self.fe_timeout_s or self.following_error:
            return []
        self.following_error = True
        return self.fault(cia402.EMCY_FOLLOWING_ERROR, cia402.ERROR_REGISTER_GENERIC)

    def _power_off_hold(self) -> None:
        """No torque (brake holds): the reference and the demand follow the actual position."""
        q = self.q_measured_rad
        self.ref_rad = q
        self.ref_v_rad_s = 0.0
        self.demand_rad = q
        self.prev_demand_rad = q
        self.internal_limit = False

    # -- faults -----------------------------------------------------------------------------------

    def fault(self, error_code: int, error_register: int) -> list[Frame]:
        """A fault occurs: transition 13 (ramp down, then 14 to FAULT) and its EMCY."""
        self._take(Event.FAULT)
        return [self._emcy(error_code, error_register)]

    def _emcy(self, error_code: int, error_register: int, mfr: bytes = b"") -> Frame:
        self.emcy_sent.append(cia402.Emcy(error_code, error_register, mfr.ljust(5, b"\x00")))
        return (
            cia402.emcy_cob_id(self.node_id),
            cia402.encode_emcy(error_code, error_register, mfr),
        )

    def set_sto(self, active: bool) -> None:
        """Safe torque off: no power stage; a powered drive drops to SWITCH ON DISABLED."""
        self.sto = active
        if active and self.state in (*_POWERED, S.SWITCHED_ON, S.READY_TO_SWITCH_ON):
            self._take(Command.DISABLE_VOLTAGE)
            if self.state is S.QUICK_STOP_ACTIVE or self.state is S.FAULT_REACTION_ACTIVE:
                self.state = S.SWITCH_ON_DISABLED
            self._power_off_hold()

    def _take(self, trigger: cia402.Trigger) -> None:
        t = cia402.transition_for(self.state, trigger)
        if t is not None:
            LOG.debug("node %d: transition %d to %s", self.node_id, t.number, t.target.value)
            self.state = t.target

    # -- SDO object writes ------------------------------------------------------------------------

    def on_sdo_write(self, index: int, subindex: int, data: bytes) -> None:
        """Apply an SDO download; raises ``canopen.SdoAbortedError`` for unsupported values."""
        if index == cia402.OD_MODES_OF_OPERATION:
            (mode,) = struct.unpack("<b", data)
            if mode != cia402.MODE_CSP:
                raise canopen.SdoAbortedError(_SDO_ABORT_VALUE_RANGE)
            self.mode_of_operation = mode
        elif index == cia402.OD_HEARTBEAT_PRODUCER:
            (self.heartbeat_ms,) = struct.unpack("<H", data)
            self.next_heartbeat_s = -math.inf
        elif index == cia402.OD_HEARTBEAT_CONSUMER and subindex == 1:
            (value,) = struct.unpack("<I", data)
            self.consumer_node_id = (value >> 16) & 0x7F
            self.consumer_ms = value & 0xFFFF
            self.host_heartbeat_s = None
            self.host_heartbeat_lost = False
        elif index == cia402.OD_FOLLOWING_ERROR_WINDOW:
            (self.fe_window_counts,) = struct.unpack("<I", data)
        elif index == cia402.OD_FOLLOWING_ERROR_TIMEOUT:
            (ms,) = struct.unpack("<H", data)
            self.fe_timeout_s = ms / 1000.0
        elif index == cia402.OD_QUICK_STOP_OPTION:
            (self.quick_stop_option,) = struct.unpack("<h", data)
        elif index == cia402.OD_QUICK_STOP_DECELERATION:
            (counts,) = struct.unpack("<I", data)
            if counts == 0:
                raise canopen.SdoAbortedError(_SDO_ABORT_VALUE_RANGE)
            self.quick_stop_decel_rad_s2 = counts / abs(self.scale.counts_per_rad)
        elif index == cia402.OD_INTERPOLATION_PERIOD and subindex in (1, 2):
            if subindex == 1:
                (self._period_value,) = struct.unpack("<B", data)
            else:
                (self._period_index,) = struct.unpack("<b", data)
            self.interpolation_period_s = (
                self._period_value * 10.0**self._period_index if self._period_value else None
            )
        elif index in (cia402.OD_RPDO1_MAPPING, cia402.OD_TPDO1_MAPPING) and subindex in (1, 2):
            (entry,) = struct.unpack("<I", data)
            expected = (
                cia402.RPDO1_MAPPING if index == cia402.OD_RPDO1_MAPPING else cia402.TPDO1_MAPPING
            )
            if entry != expected[subindex - 1]:
                raise canopen.SdoAbortedError(_SDO_ABORT_CANNOT_MAP)


# --- the object dictionary the SDO server serves ----------------------------------------------


def _var(name: str, index: int, subindex: int, data_type: int, default: int) -> ODVariable:
    var = ODVariable(name, index, subindex)
    var.data_type = data_type
    var.access_type = "rw"
    var.default = default
    return var


def _record(name: str, index: int, members: Sequence[tuple[str, int, int]]) -> ODRecord:
    record = ODRecord(name, index)
    record.add_member(_var("highest sub-index", index, 0, datatypes.UNSIGNED8, len(members)))
    for sub, (member, data_type, default) in enumerate(members, start=1):
        record.add_member(_var(member, index, sub, data_type, default))
    return record


def object_dictionary(node_id: int) -> ObjectDictionary:
    """The objects a simulated drive serves over SDO (CiA 301 + CiA 402 CSP subset)."""
    od = ObjectDictionary()  # type: ignore[no-untyped-call]
    u8, u16, u32 = datatypes.UNSIGNED8, datatypes.UNSIGNED16, datatypes.UNSIGNED32
    i8, i16, i32 = datatypes.INTEGER8, datatypes.INTEGER16, datatypes.INTEGER32
    od.add_object(_record("heartbeat consumer", cia402.OD_HEARTBEAT_CONSUMER, [("host", u32, 0)]))
    od.add_object(_var("heartbeat producer", cia402.OD_HEARTBEAT_PRODUCER, 0, u16, 0))
    for name, comm, mapping, cob_id, entries in (
        ("RPDO1", cia402.OD_RPDO1_COMM, cia402.OD_RPDO1_MAPPING, 0x200, cia402.RPDO1_MAPPING),
        ("TPDO1", cia402.OD_TPDO1_COMM, cia402.OD_TPDO1_MAPPING, 0x180, cia402.TPDO1_MAPPING),
    ):
        od.add_object(
            _record(f"{name} comm", comm, [("COB-ID", u32, cob_id + node_id), ("type", u8, 1)])
        )
        od.add_object(
            _record(
                f"{name} mapping", mapping, [(f"entry {i}", u32, e) for i, e in enumerate(entries)]
            )
        )
    for name, index, data_type in (
        ("controlword", cia402.OD_CONTROLWORD, u16),
        ("statusword", cia402.OD_STATUSWORD, u16),
        ("quick stop option code", cia402.OD_QUICK_STOP_OPTION, i16),
        ("modes of operation", cia402.OD_MODES_OF_OPERATION, i8),
        ("modes of operation display", cia402.OD_MODES_OF_OPERATION_DISPLAY, i8),
        ("position actual value", cia402.OD_POSITION_ACTUAL, i32),
        ("following error window", cia402.OD_FOLLOWING_ERROR_WINDOW, u32),
        ("following error timeout", cia402.OD_FOLLOWING_ERROR_TIMEOUT, u16),
        ("target position", cia402.OD_TARGET_POSITION, i32),
        ("quick stop deceleration", cia402.OD_QUICK_STOP_DECELERATION, u32),
    ):
        od.add_object(_var(name, index, 0, data_type, 0))
    od.add_object(
        _record(
            "interpolation time period",
            cia402.OD_INTERPOLATION_PERIOD,
            [("value", u8, 0), ("index", i8, -3)],
        )
    )
    return od


# --- the arm: five drives on one bus ------------------------------------------------------------


def _per_joint(name: str, values: ArrayLike, n: int) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.shape != (n,):
        raise InvalidInputError(f"{name} shape {arr.shape} must be ({n},)")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name} {arr.tolist()} must be finite")
    return arr


@dataclass
class _Delayed:
    due_s: float
    cob_id: int
    data: bytes


class FrameRecord:
    """The latest ``capacity`` frames (time s, COB-ID, data), in preallocated numpy rings.

    Not a deque of tuples: the garbage collector traverses every item of a container it
    tracks, untracked tuples included, so a full collection over 2 000 000 recorded frames
    took 60-120 ms here, and the simulated drives (at FIFO 30) stalled that long: after
    about 45 moves in a row ``saroa serve``'s embedded default started stopping them for
    feedback age and late cycles (``benchmarks/command_path.py`` section 3). These arrays
    hold no Python objects. Thread-safe; iteration returns a snapshot, oldest first.
    """

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity = {capacity} must be >= 1")
        self.capacity = int(capacity)
        self._t = np.zeros(self.capacity)
        self._cob = np.zeros(self.capacity, dtype=np.uint16)
        self._dlc = np.zeros(self.capacity, dtype=np.uint8)
        self._data = np.zeros((self.capacity, 8), dtype=np.uint8)
        self._n = 0  # frames appended since the last clear
        self._lock = threading.Lock()

    def append(self, t_s: float, cob_id: int, data: bytes) -> None:
        with self._lock:
            i = self._n % self.capacity
            self._t[i] = t_s
            self._cob[i] = cob_id
            k = min(len(data), 8)
            self._dlc[i] = k
            self._data[i, :k] = np.frombuffer(data[:k], dtype=np.uint8)
            self._n += 1

    def clear(self) -> None:
        with self._lock:
            self._n = 0

    def __len__(self) -> int:
        return min(self._n, self.capacity)

    def snapshot(self) -> list[tuple[float, int, bytes]]:
        """Every recorded frame, oldest first."""
        with self._lock:
            n, cap = self._n, self.capacity
            order = np.arange(n) if n <= cap else (np.arange(cap) + n) % cap
            t, cob = self._t[order], self._cob[order]
            dlc, data = self._dlc[order], self._data[order]
        return [(float(t[k]), int(cob[k]), data[k, : dlc[k]].tobytes()) for k in range(order.size)]

    def __iter__(self) -> Iterator[tuple[float, int, bytes]]:
        return iter(self.snapshot())


class SimArm:
    """Five simulated CiA 402 drives sharing one python-can bus connection.

    ``q0_rad``, ``qd_max_rad_s``, ``qdd_max_rad_s2`` and ``quick_stop_decel_rad_s2`` are (n,)
    per joint (rad, rad/s, rad/s^2); the defaults are the Saroa limits and twice the
    acceleration limits. ``sync_period_s`` fixes the step per SYNC (else 0x60C2, else
    measured). No SYNC for ``sync_loss_timeout_s`` quick-stops enabled drives (abort
    connection, 0x6007 = 3; EMCY 0x8100): real drives are stricter (a few periods), this allows
    for Python hosts. ``seed`` makes probabilistic frame drops reproducible.
    """

    def __init__(
        self,
        bus: can.BusABC,
        *,
        node_ids: Sequence[int] = (1, 2, 3, 4, 5),
        q0_rad: ArrayLike | None = None,
        qd_max_rad_s: ArrayLike = DEFAULT_QD_MAX_RAD_S,
        qdd_max_rad_s2: ArrayLike = DEFAULT_QDD_MAX_RAD_S2,
        quick_stop_decel_rad_s2: ArrayLike | None = None,
        lag_tau_s: float = 0.005,
        scales: Sequence[cia402.PositionScale] | None = None,
        following_error_window_rad: float = 0.02,
        following_error_timeout_ms: int = 20,
        quick_stop_option: int = 6,
        heartbeat_ms: int = 100,
        sync_period_s: float | None = None,
        sync_loss_timeout_s: float = 0.05,
        clock: Clock | None = None,
        seed: int = 0,
        owns_bus: bool = False,
        record_frames: int = 0,
    ) -> None:
        n = len(node_ids)
        if n < 1 or len(set(node_ids)) != n:
            raise InvalidInputError(f"node_ids {tuple(node_ids)} must be distinct and non-empty")
        qd = _per_joint("qd_max_rad_s", qd_max_rad_s, n)
        qdd = _per_joint("qdd_max_rad_s2", qdd_max_rad_s2, n)
        q0 = _per_joint("q0_rad", np.zeros(n) if q0_rad is None else q0_rad, n)
        qs = _per_joint(
            "quick_stop_decel_rad_s2",
            2.0 * qdd if quick_stop_decel_rad_s2 is None else quick_stop_decel_rad_s2,
            n,
        )
        scale_list = list(scales) if scales is not None else [cia402.PositionScale()] * n
        if len(scale_list) != n:
            raise InvalidInputError(f"scales has {len(scale_list)} entries, need {n}")
        for name, value in (
            ("sync_period_s", sync_period_s),
            ("sync_loss_timeout_s", sync_loss_timeout_s),
        ):
            if value is not None and not (math.isfinite(value) and value > 0):
                raise InvalidInputError(f"{name} {value} must be finite and > 0")
        self.bus = bus
        self._owns_bus = owns_bus
        self.clock: Clock = clock if clock is not None else MonotonicClock()
        self.sync_period_s = sync_period_s
        self.drives = tuple(
            SimDrive(
                node_id,
                q0_rad=float(q0[j]),
                qd_max_rad_s=float(qd[j]),
                qdd_max_rad_s2=float(qdd[j]),
                lag_tau_s=lag_tau_s,
                scale=scale_list[j],
                quick_stop_decel_rad_s2=float(qs[j]),
                following_error_window_rad=following_error_window_rad,
                following_error_timeout_ms=following_error_timeout_ms,
                quick_stop_option=quick_stop_option,
                heartbeat_ms=heartbeat_ms,
            )
            for j, node_id in enumerate(node_ids)
        )
        self._by_id = {d.node_id: d for d in self.drives}
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._delayed: deque[_Delayed] = deque()
        self._last_sync_s: float | None = None
        self._last_step_s: float | None = None
        self._sync_lost = False
        self.sync_loss_timeout_s = sync_loss_timeout_s
        self.sync_count = 0
        self.tx_errors = 0
        self.rx_errors = 0
        self.frames_dropped = 0
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self.frames = FrameRecord(max(record_frames, 1))
        """With ``record_frames`` > 0, the latest that many frames seen on the bus both ways
        (time, COB-ID, data): the arm's view of the wire (``saroa run`` counts from it)."""
        self._record = record_frames > 0
        self.last_host_frame_s: float | None = None
        """When the last frame from the host arrived (None: never)."""
        # SDO: one canopen LocalNode per drive; requests are fed to it by ``handle``.
        self._network = canopen.Network(bus)
        self._local: dict[int, canopen.LocalNode] = {}
        for d in self.drives:
            local = canopen.LocalNode(d.node_id, object_dictionary(d.node_id))
            # The sim produces heartbeats on its own clock; drop LocalNode's 0x1017 hook,
            # which would start a python-can periodic task.
            local._write_callbacks.remove(local.nmt.on_write)
            local.add_write_callback(self._sdo_write_hook(d))  # type: ignore[no-untyped-call]
            local.add_read_callback(self._sdo_read_hook(d))  # type: ignore[no-untyped-call]
            self._network.add_node(local)
            self._local[d.node_id] = local
        now = self.clock.monotonic()
        with self._lock:
            for d in self.drives:
                self._emit_all(d, d.boot(), now)

    @classmethod
    def open(cls, *, interface: str, channel: str, **kwargs: Any) -> Self:
        """Open a bus (``BusUnavailableError`` naming the channel) and run the arm on it."""
        return cls(open_bus(interface, channel), owns_bus=True, **kwargs)

    # -- SDO hooks ----------------------------------------------------------------------------

    def _sdo_write_hook(self, drive: SimDrive) -> Any:
        def hook(*, index: int, subindex: int, od: ODVariable, data: bytes) -> None:
            drive.on_sdo_write(index, subindex, bytes(data))

        return hook

    def _sdo_read_hook(self, drive: SimDrive) -> Any:
        def hook(*, index: int, subindex: int, od: ODVariable) -> int | None:
            if index == cia402.OD_STATUSWORD:
                return drive.statusword()
            if index == cia402.OD_POSITION_ACTUAL:
                return drive.position_counts
            if index == cia402.OD_MODES_OF_OPERATION_DISPLAY:
                return drive.mode_of_operation
            return None

        return hook

    # -- frame handling (deterministic core) ---------------------------------------------------

    def handle(self, msg: can.Message, now_s: float | None = None) -> None:
        """Process one received frame at ``now_s`` (default: the clock). Never raises."""
        try:
            if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
                return
            now = self.clock.monotonic() if now_s is None else now_s
            with self._lock:
                self.last_host_frame_s = now
                if self._record:
                    self.frames.append(now, msg.arbitration_id, bytes(msg.data))
                self._dispatch(msg.arbitration_id, bytes(msg.data), now)
        except Exception:
            self.rx_errors += 1
            LOG.exception("sim arm: error handling frame 0x%03X", msg.arbitration_id)

    def _dispatch(self, cob_id: int, data: bytes, now: float) -> None:
        kind, node_id = cia402.classify_cob_id(cob_id)
        if kind is FrameKind.SYNC:
            self._on_sync(now)
        elif kind is FrameKind.NMT:
            command, target = cia402.decode_nmt(data)
            for d in self.drives:
                if target in (0, d.node_id):
                    self._emit_all(d, d.on_nmt(command), now)
        elif kind is FrameKind.RPDO1 and node_id in self._by_id:
            self._by_id[node_id].on_rpdo(data)
        elif kind is FrameKind.HEARTBEAT:
            for d in self.drives:
                d.on_heartbeat(node_id, now)
        elif kind is FrameKind.SDO_RX and node_id in self._by_id:
            d = self._by_id[node_id]
            if not d.silent and d.nmt_state is not NmtState.STOPPED:
                self._network.notify(cob_id, bytearray(data), now)

    def _nominal_period_s(self) -> float | None:
        if self.sync_period_s is not None:
            return self.sync_period_s
        return self.drives[0].interpolation_period_s

    def _on_sync(self, now: float) -> None:
        nominal = self._nominal_period_s()
        if nominal is not None:
            dt = nominal
        elif self._last_sync_s is None:
            dt = 0.0
        else:
            dt = min(max(now - self._last_sync_s, 0.0), 0.1)
        self._last_sync_s = now
        self._last_step_s = now
        self._sync_lost = False
        self.sync_count += 1
        for d in self.drives:
            self._emit_all(d, d.on_sync(dt), now)

    def tick(self, now_s: float | None = None) -> None:
        """Time-driven work at ``now_s``: heartbeats, host-heartbeat consumer, delayed
        frames, and free-running the servo loops when SYNC has stopped."""
        now = self.clock.monotonic() if now_s is None else now_s
        with self._lock:
            self._free_run(now)
            for d in self.drives:
                self._emit_all(d, d.check_consumer(now), now)
                self._emit_all(d, d.heartbeat(now), now)
            while self._delayed and self._delayed[0].due_s <= now:
                f = self._delayed.popleft()
                self._send(f.cob_id, f.data)

    def _free_run(self, now: float) -> None:
        if self._last_step_s is None or self._last_sync_s is None:
            return
        if not self._sync_lost and now - self._last_sync_s > self.sync_loss_timeout_s:
            self._sync_lost = True
            for d in self.drives:
                self._emit_all(d, d.on_sync_lost(), now)
        period = self._nominal_period_s() or 0.004
        if now - self._last_step_s <= max(5 * period, self.sync_loss_timeout_s):
            return
        steps = min(int((now - self._last_step_s) / period), 100_000)
        for d in self.drives:
            for _ in range(steps):
                self._emit_all(d, d.step(period), now)
        self._last_step_s += steps * period

    def poll(self, max_frames: int = 10_000) -> int:
        """Handle every frame already waiting on the bus, then ``tick``; returns the count."""
        count = 0
        while count < max_frames:
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            self.handle(msg)
            count += 1
        self.tick()
        return count

    # -- output --------------------------------------------------------------------------------

    def _emit_all(self, drive: SimDrive, frames: list[Frame], now: float) -> None:
        for cob_id, data in frames:
            self._emit(drive, cob_id, data, now)

    def _emit(self, drive: SimDrive, cob_id: int, data: bytes, now: float) -> None:
        if drive.silent:
            return
        if cob_id == cia402.tpdo1_cob_id(drive.node_id):
            if drive.drop_count > 0:
                drive.drop_count -= 1
                self.frames_dropped += 1
                return
            if drive.drop_probability > 0 and self._rng.random() < drive.drop_probability:
                self.frames_dropped += 1
                return
            if drive.delay_s > 0:
                self._delayed.append(_Delayed(now + drive.delay_s, cob_id, data))
                return
        self._send(cob_id, data)

    def _send(self, cob_id: int, data: bytes) -> None:
        if self._record:
            self.frames.append(self.clock.monotonic(), cob_id, data)
        try:
            self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))
        except can.CanError:
            self.tx_errors += 1
            LOG.warning("sim arm: cannot send 0x%03X", cob_id, exc_info=True)

    # -- own thread -----------------------------------------------------------------------------

    def start(self) -> None:
        """Run the arm on its own thread (receive, handle, tick about every millisecond)."""
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="saroa-sim-arm", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        idle_s = IDLE_POLL_S
        timeout_s: float = idle_s
        while not self._stop.is_set():
            try:
                msg = self.bus.recv(timeout=timeout_s)
            except Exception:
                self.rx_errors += 1
                LOG.exception("sim arm: receive failed")
                self._stop.wait(0.01)
                continue
            if msg is not None:
                self.handle(msg)
                timeout_s = 0.0  # drain what queued up before judging time (SYNC loss)
                continue
            timeout_s = idle_s
            self.tick()

    def stop(self) -> None:
        """Stop the thread (if any); idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def shutdown(self) -> None:
        """Stop and release the bus if owned; idempotent."""
        if self._closed:
            return
        self._closed = True
        self.stop()
        if self._owns_bus:
            self.bus.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.shutdown()

    # -- observation ---------------------------------------------------------------------------

    def drive(self, node_id: int) -> SimDrive:
        try:
            return self._by_id[node_id]
        except KeyError:
            raise InvalidInputError(
                f"node {node_id} is not simulated (nodes {sorted(self._by_id)})"
            ) from None

    @property
    def true_q_rad(self) -> FloatArray:
        """True joint positions, (n,), rad (what the encoders would read without faults)."""
        with self._lock:
            return np.array([d.q_true_rad for d in self.drives])

    @property
    def states(self) -> tuple[Cia402State, ...]:
        with self._lock:
            return tuple(d.state for d in self.drives)

    def report(self) -> dict[str, Any]:
        """The arm as seen from outside (``saroa sim-arm --report-json``), JSON-ready: SYNC
        reception, and per node the CiA 402 and NMT states, the EMCY codes sent (in order),
        the host-heartbeat consumer's verdict, the measured position and the servo
        reference's velocity (the joint follows it through the lag; ``lag_rad`` is what is
        left to follow). At rest: both ~0."""
        with self._lock:
            now = self.clock.monotonic()
            last = self._last_sync_s
            return {
                "sync_count": self.sync_count,
                "sync_lost": self._sync_lost,
                "last_sync_age_s": None if last is None else now - last,
                "nodes": [
                    {
                        "node_id": d.node_id,
                        "state": d.state.value,
                        "nmt_state": d.nmt_state.name,
                        "emcy_codes": [f"0x{e.error_code:04X}" for e in d.emcy_sent],
                        "host_heartbeat_lost": d.host_heartbeat_lost,
                        "position_rad": d.q_measured_rad,
                        "velocity_rad_s": d.ref_v_rad_s,
                        "lag_rad": d.ref_rad - d.q_true_rad,
                    }
                    for d in self.drives
                ],
            }

    # -- fault injection ------------------------------------------------------------------------

    def drop_feedback(
        self, node_id: int, *, count: int | None = None, probability: float | None = None
    ) -> None:
        """Drop this node's next ``count`` TPDO1 frames and/or each with ``probability``."""
        if count is not None and count < 0:
            raise InvalidInputError(f"drop count {count} must be >= 0")
        if probability is not None and not 0.0 <= probability <= 1.0:
            raise InvalidInputError(f"drop probability {probability} outside [0, 1]")
        with self._lock:
            d = self.drive(node_id)
            if count is not None:
                d.drop_count = count
            if probability is not None:
                d.drop_probability = probability

    def delay_feedback(self, node_id: int, delay_s: float) -> None:
        """Hold back this node's TPDO1 frames by ``delay_s`` >= 0 (0 ends the delay)."""
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise InvalidInputError(f"feedback delay {delay_s} s must be finite and >= 0")
        with self._lock:
            self.drive(node_id).delay_s = delay_s

    def stick_joint(self, node_id: int, stuck: bool = True) -> None:
        """Jam the joint: it stops moving whatever the drive commands."""
        with self._lock:
            self.drive(node_id).stuck = stuck

    def encoder_jump(self, node_id: int, delta_rad: float) -> None:
        """The encoder reading jumps by ``delta_rad`` (a slip). The loop closes on the encoder,
        so the joint then moves by about -delta to bring the reading back to the demand."""
        with self._lock:
            d = self.drive(node_id)
            d.encoder_offset_counts += round(delta_rad * d.scale.counts_per_rad)

    def inject_emcy(
        self,
        node_id: int,
        error_code: int,
        *,
        error_register: int = cia402.ERROR_REGISTER_GENERIC,
        manufacturer_data: bytes = b"",
        fault: bool = True,
    ) -> None:
        """Send an EMCY from this node now; with ``fault`` the drive also faults (13, 14)."""
        cia402.encode_emcy(error_code, error_register, manufacturer_data)  # validate first
        with self._lock:
            d = self.drive(node_id)
            if fault:
                d._take(Event.FAULT)
            frame = d._emcy(error_code, error_register, manufacturer_data)
            self._emit(d, *frame, self.clock.monotonic())

    def silence(self, node_id: int, silent: bool = True) -> None:
        """The drive stops transmitting anything (heartbeat, TPDO, EMCY, SDO); it keeps running."""
        with self._lock:
            self.drive(node_id).silent = silent

    def drift_joint(self, node_id: int, rate_rad_s: float) -> None:
        """The joint's reported position drifts at ``rate_rad_s`` and the servo does not
        correct it (a slip between the servo's motor encoder and the joint encoder that
        0x6064 reports): measured and commanded part ways, as in a pivot drift."""
        if not math.isfinite(rate_rad_s):
            raise InvalidInputError(f"drift rate {rate_rad_s} rad/s must be finite")
        with self._lock:
            self.drive(node_id).drift_rate_rad_s = rate_rad_s

    def silence_heartbeat(self, node_id: int, silent: bool = True) -> None:
        """Only the drive's heartbeat producer (0x1017) stops; PDOs keep flowing."""
        with self._lock:
            self.drive(node_id).heartbeat_silent = silent

    def safe_torque_off(self, node_id: int, active: bool = True) -> None:
        """STO input: the drive cannot leave SWITCH ON DISABLED while it is active."""
        with self._lock:
            self.drive(node_id).set_sto(active)


# --- process entry point --------------------------------------------------------------------------


def _floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x.strip()]


def _ints(text: str) -> list[int]:
    return [int(x, 0) for x in text.split(",") if x.strip()]


def main(argv: list[str] | None = None) -> int:
    """Run the simulated arm on a CAN interface until ``--duration-s`` or SIGINT/SIGTERM;
    ``--report-json PATH`` then writes ``SimArm.report()`` there.

    Exit codes: 0 normal end, 1 report not written, 2 bad arguments or bus unavailable.
    """
    parser = argparse.ArgumentParser(prog="saroa sim-arm", description=main.__doc__)
    parser.add_argument("--interface", default="socketcan", help="python-can interface")
    parser.add_argument("--channel", default="vcan0", help="CAN channel, e.g. vcan0")
    parser.add_argument("--nodes", type=_ints, default=[1, 2, 3, 4, 5], help="node ids, 1,2,..")
    parser.add_argument("--duration-s", type=float, default=None, help="stop after this long")
    parser.add_argument("--initial-rad", type=_floats, default=None, help="q0 per joint, rad")
    parser.add_argument("--sync-period-s", type=float, default=None, help="fixed step per SYNC")
    parser.add_argument("--heartbeat-ms", type=int, default=100, help="default 0x1017")
    parser.add_argument(
        "--sync-loss-timeout-s",
        type=float,
        default=0.05,
        help="no SYNC for this long quick-stops enabled drives (a slow test guest needs more)",
    )
    parser.add_argument("--robot", default=None, help="robot description TOML (limits)")
    parser.add_argument("--log-level", default="INFO")
    parser.add_argument("--report-json", default=None, help="write the final states here")
    parser.add_argument("--handle", default=None, help="serve fault injection on this socket")
    parser.add_argument("--record-frames", type=int, default=0, help="keep the last N frames")
    parser.add_argument(
        "--exit-when-orphaned-s",
        type=float,
        default=None,
        help="exit once no frame came from the bus for this long (after the first one)",
    )
    parser.add_argument(
        "--rt-priority",
        type=int,
        default=0,
        help="SCHED_FIFO priority (0: none); the simulated drives stand for hardware",
    )
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code) if isinstance(exc.code, int) else 2
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")

    from planning.robot import load_robot

    try:
        robot = load_robot(args.robot)
    except (OSError, ValueError) as exc:
        print(f"sim-arm: cannot load robot description: {exc}", file=sys.stderr)
        return 2
    n = len(args.nodes)
    if n != len(robot.joints):
        print(
            f"sim-arm: {n} nodes given, the robot has {len(robot.joints)} joints", file=sys.stderr
        )
        return 2
    try:
        bus = open_bus(args.interface, args.channel)
    except BusUnavailableError as exc:
        print(f"sim-arm: {exc}", file=sys.stderr)
        return 2
    try:
        arm = SimArm(
            bus,
            node_ids=args.nodes,
            q0_rad=args.initial_rad,
            qd_max_rad_s=robot.qd_max_rad_s,
            qdd_max_rad_s2=robot.qdd_max_rad_s2,
            heartbeat_ms=args.heartbeat_ms,
            sync_period_s=args.sync_period_s,
            sync_loss_timeout_s=args.sync_loss_timeout_s,
            owns_bus=True,
            record_frames=args.record_frames,
        )
    except InvalidInputError as exc:
        bus.shutdown()
        print(f"sim-arm: {exc}", file=sys.stderr)
        return 2
    done = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        done.set()

    in_main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, on_signal) if in_main else None
    if args.rt_priority > 0 and hasattr(os, "sched_setscheduler"):
        try:  # before the arm's thread starts: it inherits the policy
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(args.rt_priority))
        except OSError as exc:
            LOG.warning(
                "sim arm: SCHED_FIFO %d refused (%s); normal priority", args.rt_priority, exc
            )
    handle = None
    try:
        with arm:
            arm.start()
            if args.handle is not None:
                from drivers.sim_handle import SimHandleServer

                handle = SimHandleServer(arm, args.handle, done.set)
            LOG.info("sim arm: nodes %s on %s %s", args.nodes, args.interface, args.channel)
            print(json.dumps({"ready": True, "pid": os.getpid()}), flush=True)
            t_end = None if args.duration_s is None else time.monotonic() + args.duration_s
            with contextlib.suppress(KeyboardInterrupt):
                while not done.is_set():
                    left = None if t_end is None else t_end - time.monotonic()
                    if left is not None and left <= 0:
                        break
                    done.wait(0.5 if left is None else min(left, 0.5))
                    last = arm.last_host_frame_s
                    orphan = args.exit_when_orphaned_s
                    if (
                        orphan is not None
                        and last is not None
                        and arm.clock.monotonic() - last > orphan
                    ):
                        LOG.info("sim arm: no frame for %.1f s: exiting", orphan)
                        break
            if handle is not None:
                handle.close()
            LOG.info(
                "sim arm: %d SYNCs, states %s, q_rad %s",
                arm.sync_count,
                [s.value for s in arm.states],
                np.round(arm.true_q_rad, 4).tolist(),
            )
            if args.report_json is not None:
                try:
                    with open(args.report_json + ".tmp", "w") as f:
                        json.dump(arm.report(), f)
                    os.replace(args.report_json + ".tmp", args.report_json)  # whole or absent
                except OSError as exc:
                    print(f"sim-arm: cannot write the report: {exc}", file=sys.stderr)
                    return 1
    finally:
        if in_main:
            signal.signal(signal.SIGTERM, previous)
    return 0


if __name__ == "__main__":
    sys.exit(main())
