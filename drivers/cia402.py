"""CANopen (CiA 301) and CiA 402 wire format, as pure functions: no I/O, no clocks, no threads.

Everything here turns numbers into frame payloads (``bytes``) and back, decodes statuswords,
steps the CiA 402 power state machine from its transition table, scales positions between
joint radians and drive counts, and computes bus load. The I/O lives in ``canopen_driver`` and
``sim_arm``, which both speak through these functions, so the two sides cannot drift apart.

Objects used (CiA 402, cyclic synchronous position, mode of operation 8):

============  ================================  =====================================
object        name                              where
============  ================================  =====================================
0x6040        controlword, uint16               RPDO1 bytes 4..5
0x6041        statusword, uint16                TPDO1 bytes 4..5
0x607A        target position, int32 counts     RPDO1 bytes 0..3
0x6064        position actual value, int32      TPDO1 bytes 0..3
0x6060/6061   modes of operation / display      SDO, 8 = CSP
0x6065/6066   following error window / timeout  SDO, counts / ms
0x605A        quick stop option code            SDO
0x6085        quick stop deceleration           SDO, counts/s^2
0x60C2        interpolation time period         SDO, value x 10^index s
0x1016/1017   heartbeat consumer / producer     SDO, ms
============  ================================  =====================================

COB-IDs (11-bit, predefined connection set): NMT 0x000, SYNC 0x080, EMCY 0x080 + node,
TPDO1 0x180 + node, RPDO1 0x200 + node, SDO 0x580/0x600 + node, heartbeat 0x700 + node.
"""

from __future__ import annotations

import math
import struct
from collections import deque
from dataclasses import dataclass
from enum import Enum, IntEnum

from drivers.errors import BusLoadError, InvalidInputError

# --- object indices -------------------------------------------------------------------------

OD_HEARTBEAT_CONSUMER = 0x1016
OD_HEARTBEAT_PRODUCER = 0x1017
OD_RPDO1_COMM = 0x1400
OD_RPDO1_MAPPING = 0x1600
OD_TPDO1_COMM = 0x1800
OD_TPDO1_MAPPING = 0x1A00
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES_OF_OPERATION = 0x6060
OD_MODES_OF_OPERATION_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_FOLLOWING_ERROR_WINDOW = 0x6065
OD_FOLLOWING_ERROR_TIMEOUT = 0x6066
OD_TARGET_POSITION = 0x607A
OD_QUICK_STOP_DECELERATION = 0x6085
OD_INTERPOLATION_PERIOD = 0x60C2

MODE_CSP = 8
"""Modes of operation (0x6060) value for cyclic synchronous position."""

RPDO1_MAPPING = (0x607A0020, 0x60400010)
"""RPDO1 mapping entries (0x1600:01..02): target position int32, then controlword uint16."""
TPDO1_MAPPING = (0x60640020, 0x60410010)
"""TPDO1 mapping entries (0x1A00:01..02): position actual int32, then statusword uint16."""
PDO_TRANSMISSION_SYNC = 1
"""PDO transmission type (0x1400:02 / 0x1800:02): synchronous, every SYNC."""
PDO_COB_ID_INVALID = 0x8000_0000
"""Bit 31 of a PDO COB-ID entry (0x1400:01 / 0x1800:01): PDO disabled."""

INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1
UINT16_MAX = 0xFFFF
UINT32_MAX = 0xFFFF_FFFF

# --- COB-IDs ---------------------------------------------------------------------------------

NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
SDO_TX_BASE = 0x580
"""Server (drive) to client (host) SDO: responses."""
SDO_RX_BASE = 0x600
"""Client (host) to server (drive) SDO: requests."""
HEARTBEAT_BASE = 0x700


def check_node_id(node_id: int) -> int:
    """Return ``node_id`` if it is a valid CANopen node id (1..127), else raise."""
    if isinstance(node_id, bool) or not isinstance(node_id, int) or not 1 <= node_id <= 127:
        raise InvalidInputError(f"node id {node_id!r} outside [1, 127]")
    return node_id


def emcy_cob_id(node_id: int) -> int:
    """EMCY COB-ID, 0x080 + node."""
    return EMCY_BASE + check_node_id(node_id)


def tpdo1_cob_id(node_id: int) -> int:
    """TPDO1 COB-ID (drive to host), 0x180 + node."""
    return TPDO1_BASE + check_node_id(node_id)


def rpdo1_cob_id(node_id: int) -> int:
    """RPDO1 COB-ID (host to drive), 0x200 + node."""
    return RPDO1_BASE + check_node_id(node_id)


def heartbeat_cob_id(node_id: int) -> int:
    """Heartbeat / boot-up COB-ID, 0x700 + node."""
    return HEARTBEAT_BASE + check_node_id(node_id)


class FrameKind(Enum):
    """What a COB-ID carries in the predefined connection set."""

    NMT = "nmt"
    SYNC = "sync"
    EMCY = "emcy"
    TPDO1 = "tpdo1"
    RPDO1 = "rpdo1"
    SDO_TX = "sdo_tx"
    SDO_RX = "sdo_rx"
    HEARTBEAT = "heartbeat"
    OTHER = "other"


_KIND_BY_BASE = (
    (EMCY_BASE, FrameKind.EMCY),
    (TPDO1_BASE, FrameKind.TPDO1),
    (RPDO1_BASE, FrameKind.RPDO1),
    (SDO_TX_BASE, FrameKind.SDO_TX),
    (SDO_RX_BASE, FrameKind.SDO_RX),
    (HEARTBEAT_BASE, FrameKind.HEARTBEAT),
)


def classify_cob_id(cob_id: int) -> tuple[FrameKind, int]:
    """Map an 11-bit COB-ID to (kind, node id); node id is 0 for NMT, SYNC and OTHER."""
    if cob_id == NMT_COB_ID:
        return FrameKind.NMT, 0
    if cob_id == SYNC_COB_ID:
        return FrameKind.SYNC, 0
    for base, kind in _KIND_BY_BASE:
        node_id = cob_id - base
        if 1 <= node_id <= 127:
            return kind, node_id
    return FrameKind.OTHER, 0


# --- NMT, SYNC, heartbeat ----------------------------------------------------------------------


class NmtCommand(IntEnum):
    """NMT command specifiers (CiA 301), byte 0 of a COB-ID 0x000 frame."""

    START = 0x01
    STOP = 0x02
    ENTER_PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """NMT states as carried in heartbeat byte 0 (CiA 301)."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


def encode_nmt(command: NmtCommand, node_id: int) -> bytes:
    """NMT frame payload (COB-ID 0x000): [command, node id]; node id 0 addresses all nodes."""
    if node_id != 0:
        check_node_id(node_id)
    return bytes((NmtCommand(command), node_id))


def decode_nmt(data: bytes) -> tuple[NmtCommand, int]:
    """Inverse of ``encode_nmt``: (command, node id, 0 meaning all)."""
    _check_length("NMT", data, 2)
    try:
        command = NmtCommand(data[0])
    except ValueError:
        raise InvalidInputError(f"NMT command specifier 0x{data[0]:02X} unknown") from None
    return command, data[1]


def encode_sync(counter: int | None = None) -> bytes:
    """SYNC payload (COB-ID 0x080): empty, or the optional 1-byte counter 1..240 (0x1019)."""
    if counter is None:
        return b""
    if not 1 <= counter <= 240:
        raise InvalidInputError(f"SYNC counter {counter} outside [1, 240]")
    return bytes((counter,))


def encode_heartbeat(state: NmtState) -> bytes:
    """Heartbeat payload (COB-ID 0x700 + node): [NMT state]."""
    return bytes((NmtState(state),))


def decode_heartbeat(data: bytes) -> NmtState:
    """Inverse of ``encode_heartbeat``; the toggle bit (bit 7, node guarding) is ignored."""
    _check_length("heartbeat", data, 1)
    try:
        return NmtState(data[0] & 0x7F)
    except ValueError:
        raise InvalidInputError(f"heartbeat NMT state 0x{data[0]:02X} unknown") from None


# --- PDOs ---------------------------------------------------------------------------------------

_PDO1 = struct.Struct("<iH")


@dataclass(frozen=True)
class Rpdo1:
    """RPDO1 content: target position (0x607A, int32 counts) and controlword (0x6040)."""

    target_position_counts: int
    controlword: int


@dataclass(frozen=True)
class Tpdo1:
    """TPDO1 content: position actual value (0x6064, int32 counts) and statusword (0x6041)."""

    position_actual_counts: int
    statusword: int


def encode_rpdo1(target_position_counts: int, controlword: int) -> bytes:
    """RPDO1 payload, 6 bytes little-endian: 0x607A int32 then 0x6040 uint16."""
    _check_int32("target position (0x607A)", target_position_counts)
    _check_uint16("controlword (0x6040)", controlword)
    return _PDO1.pack(target_position_counts, controlword)


def decode_rpdo1(data: bytes) -> Rpdo1:
    """Inverse of ``encode_rpdo1``."""
    _check_length("RPDO1", data, _PDO1.size)
    target, controlword = _PDO1.unpack(data)
    return Rpdo1(target, controlword)


def encode_tpdo1(position_actual_counts: int, statusword: int) -> bytes:
    """TPDO1 payload, 6 bytes little-endian: 0x6064 int32 then 0x6041 uint16."""
    _check_int32("position actual (0x6064)", position_actual_counts)
    _check_uint16("statusword (0x6041)", statusword)
    return _PDO1.pack(position_actual_counts, statusword)


def decode_tpdo1(data: bytes) -> Tpdo1:
    """Inverse of ``encode_tpdo1``."""
    _check_length("TPDO1", data, _PDO1.size)
    position, statusword = _PDO1.unpack(data)
    return Tpdo1(position, statusword)


# --- EMCY ---------------------------------------------------------------------------------------

_EMCY = struct.Struct("<HB5s")

EMCY_NO_ERROR = 0x0000
"""EMCY error code 'error reset or no error': the drive reports its errors cleared."""
EMCY_COMMUNICATION = 0x8100
"""EMCY error code 'communication, generic' (CiA 301); the sim uses it for SYNC loss."""
EMCY_HEARTBEAT = 0x8130
"""EMCY error code 'life guard error or heartbeat error' (CiA 301)."""
EMCY_FOLLOWING_ERROR = 0x8611
"""EMCY error code 'following error' (CiA 402)."""
ERROR_REGISTER_GENERIC = 0x01
"""Error register (0x1001) bit 0: generic error."""
ERROR_REGISTER_COMMUNICATION = 0x10
"""Error register (0x1001) bit 4: communication error."""


@dataclass(frozen=True)
class Emcy:
    """An EMCY message: error code (CiA 301/402), error register (0x1001), 5 vendor bytes."""

    error_code: int
    error_register: int
    manufacturer_data: bytes = bytes(5)


def encode_emcy(error_code: int, error_register: int, manufacturer_data: bytes = b"") -> bytes:
    """EMCY payload (COB-ID 0x080 + node), 8 bytes: uint16 code, uint8 register, 5 vendor bytes."""
    _check_uint16("EMCY error code", error_code)
    if not 0 <= error_register <= 0xFF:
        raise InvalidInputError(f"EMCY error register {error_register} outside [0, 255]")
    if len(manufacturer_data) > 5:
        raise InvalidInputError(
            f"EMCY manufacturer data length {len(manufacturer_data)} bytes exceeds 5"
        )
    return _EMCY.pack(error_code, error_register, manufacturer_data.ljust(5, b"\x00"))


def decode_emcy(data: bytes) -> Emcy:
    """Inverse of ``encode_emcy``."""
    _check_length("EMCY", data, _EMCY.size)
    code, register, mfr = _EMCY.unpack(data)
    return Emcy(code, register, mfr)


# --- CiA 402 power state machine ------------------------------------------------------------------


class Cia402State(Enum):
    """The CiA 402 power drive system states."""

    START = "START"
    NOT_READY_TO_SWITCH_ON = "NOT READY TO SWITCH ON"
    SWITCH_ON_DISABLED = "SWITCH ON DISABLED"
    READY_TO_SWITCH_ON = "READY TO SWITCH ON"
    SWITCHED_ON = "SWITCHED ON"
    OPERATION_ENABLED = "OPERATION ENABLED"
    QUICK_STOP_ACTIVE = "QUICK STOP ACTIVE"
    FAULT_REACTION_ACTIVE = "FAULT REACTION ACTIVE"
    FAULT = "FAULT"
    UNKNOWN = "UNKNOWN"
    """Not a CiA 402 state: no statusword received yet, or a pattern outside the table."""


S = Cia402State

# Statusword (0x6041) decoding: (mask, value, state), bits 0..3, 5, 6. First match wins.
STATUSWORD_PATTERNS: tuple[tuple[int, int, Cia402State], ...] = (
    (0x004F, 0x0000, S.NOT_READY_TO_SWITCH_ON),  # x0xx 0000
    (0x004F, 0x0040, S.SWITCH_ON_DISABLED),  # x1xx 0000
    (0x006F, 0x0021, S.READY_TO_SWITCH_ON),  # x01x 0001
    (0x006F, 0x0023, S.SWITCHED_ON),  # x01x 0011
    (0x006F, 0x0027, S.OPERATION_ENABLED),  # x01x 0111
    (0x006F, 0x0007, S.QUICK_STOP_ACTIVE),  # x00x 0111
    (0x004F, 0x000F, S.FAULT_REACTION_ACTIVE),  # x0xx 1111
    (0x004F, 0x0008, S.FAULT),  # x0xx 1000
)

SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11
SW_CSP_FOLLOWS_COMMAND = 1 << 12
"""Statusword bit 12 in CSP: drive follows the command value (target position)."""
SW_CSP_FOLLOWING_ERROR = 1 << 13
"""Statusword bit 13 in CSP: following error (|0x6062 - 0x6064| beyond 0x6065 for 0x6066 ms)."""

_STATE_BITS = {
    S.NOT_READY_TO_SWITCH_ON: 0x0000,
    S.SWITCH_ON_DISABLED: 0x0040,
    S.READY_TO_SWITCH_ON: 0x0021,
    S.SWITCHED_ON: 0x0023,
    S.OPERATION_ENABLED: 0x0027,
    S.QUICK_STOP_ACTIVE: 0x0007,
    S.FAULT_REACTION_ACTIVE: 0x000F,
    S.FAULT: 0x0008,
}


def decode_statusword(statusword: int) -> Cia402State:
    """CiA 402 state encoded in a statusword (0x6041); UNKNOWN for a pattern outside the table."""
    _check_uint16("statusword (0x6041)", statusword)
    for mask, value, state in STATUSWORD_PATTERNS:
        if statusword & mask == value:
            return state
    return S.UNKNOWN


def encode_statusword(
    state: Cia402State,
    *,
    voltage_enabled: bool = True,
    remote: bool = True,
    target_reached: bool = False,
    internal_limit: bool = False,
    follows_command: bool = False,
    following_error: bool = False,
    warning: bool = False,
) -> int:
    """A statusword (0x6041) for ``state`` with the given flag bits (4, 7, 9..13)."""
    if state not in _STATE_BITS:
        raise InvalidInputError(f"state {state.value} has no statusword encoding")
    word = _STATE_BITS[state]
    for flag, bit in (
        (voltage_enabled, SW_VOLTAGE_ENABLED),
        (warning, SW_WARNING),
        (remote, SW_REMOTE),
        (target_reached, SW_TARGET_REACHED),
        (internal_limit, SW_INTERNAL_LIMIT),
        (follows_command, SW_CSP_FOLLOWS_COMMAND),
        (following_error, SW_CSP_FOLLOWING_ERROR),
    ):
        if flag:
            word |= bit
    return word


class Command(Enum):
    """Device control commands, encoded in controlword (0x6040) bits 0..3 and 7."""

    SHUTDOWN = "shutdown"
    SWITCH_ON = "switch on"
    """Bits 0xxx 0111; also 'disable operation' from OPERATION ENABLED (transition 5)."""
    ENABLE_OPERATION = "enable operation"
    DISABLE_VOLTAGE = "disable voltage"
    QUICK_STOP = "quick stop"
    FAULT_RESET = "fault reset"


class Event(Enum):
    """Drive-internal events that trigger the transitions no controlword commands."""

    POWER_ON = "power on / self-reset"
    INITIALISED = "initialisation complete"
    FAULT = "fault occurred"
    FAULT_REACTION_DONE = "fault reaction completed"
    QUICK_STOP_DONE = "quick stop completed (quick stop option code 1..4)"


CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_DISABLE_OPERATION = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080
"""Fault reset acts on the rising edge of controlword bit 7."""

CONTROLWORD_FOR: dict[Command, int] = {
    Command.SHUTDOWN: CW_SHUTDOWN,
    Command.SWITCH_ON: CW_SWITCH_ON,
    Command.ENABLE_OPERATION: CW_ENABLE_OPERATION,
    Command.DISABLE_VOLTAGE: CW_DISABLE_VOLTAGE,
    Command.QUICK_STOP: CW_QUICK_STOP,
    Command.FAULT_RESET: CW_FAULT_RESET,
}

Trigger = Command | Event


@dataclass(frozen=True)
class Transition:
    """One numbered transition of the CiA 402 state machine."""

    number: int
    sources: tuple[Cia402State, ...]
    target: Cia402State
    triggers: tuple[Trigger, ...]


_ALL_BUT_FAULT = (
    S.NOT_READY_TO_SWITCH_ON,
    S.SWITCH_ON_DISABLED,
    S.READY_TO_SWITCH_ON,
    S.SWITCHED_ON,
    S.OPERATION_ENABLED,
    S.QUICK_STOP_ACTIVE,
)

TRANSITIONS: dict[int, Transition] = {
    t.number: t
    for t in (
        Transition(0, (S.START,), S.NOT_READY_TO_SWITCH_ON, (Event.POWER_ON,)),
        Transition(1, (S.NOT_READY_TO_SWITCH_ON,), S.SWITCH_ON_DISABLED, (Event.INITIALISED,)),
        Transition(2, (S.SWITCH_ON_DISABLED,), S.READY_TO_SWITCH_ON, (Command.SHUTDOWN,)),
        Transition(3, (S.READY_TO_SWITCH_ON,), S.SWITCHED_ON, (Command.SWITCH_ON,)),
        Transition(4, (S.SWITCHED_ON,), S.OPERATION_ENABLED, (Command.ENABLE_OPERATION,)),
        Transition(5, (S.OPERATION_ENABLED,), S.SWITCHED_ON, (Command.SWITCH_ON,)),
        Transition(6, (S.SWITCHED_ON,), S.READY_TO_SWITCH_ON, (Command.SHUTDOWN,)),
        Transition(
            7,
            (S.READY_TO_SWITCH_ON,),
            S.SWITCH_ON_DISABLED,
            (Command.QUICK_STOP, Command.DISABLE_VOLTAGE),
        ),
        Transition(8, (S.OPERATION_ENABLED,), S.READY_TO_SWITCH_ON, (Command.SHUTDOWN,)),
        Transition(9, (S.OPERATION_ENABLED,), S.SWITCH_ON_DISABLED, (Command.DISABLE_VOLTAGE,)),
        Transition(
            10,
            (S.SWITCHED_ON,),
            S.SWITCH_ON_DISABLED,
            (Command.DISABLE_VOLTAGE, Command.QUICK_STOP),
        ),
        Transition(11, (S.OPERATION_ENABLED,), S.QUICK_STOP_ACTIVE, (Command.QUICK_STOP,)),
        Transition(
            12,
            (S.QUICK_STOP_ACTIVE,),
            S.SWITCH_ON_DISABLED,
            (Command.DISABLE_VOLTAGE, Event.QUICK_STOP_DONE),
        ),
        Transition(13, _ALL_BUT_FAULT, S.FAULT_REACTION_ACTIVE, (Event.FAULT,)),
        Transition(14, (S.FAULT_REACTION_ACTIVE,), S.FAULT, (Event.FAULT_REACTION_DONE,)),
        Transition(15, (S.FAULT,), S.SWITCH_ON_DISABLED, (Command.FAULT_RESET,)),
        Transition(16, (S.QUICK_STOP_ACTIVE,), S.OPERATION_ENABLED, (Command.ENABLE_OPERATION,)),
    )
}
"""The CiA 402 transition table, keyed by the standard's transition numbers."""

QUICK_STOP_RESUME_TRANSITION = 16
"""Allowed only when the quick stop option code (0x605A) is 5..8 (stay in QUICK STOP ACTIVE)."""


def _build_lookup() -> dict[tuple[Cia402State, Trigger], Transition]:
    table: dict[tuple[Cia402State, Trigger], Transition] = {}
    for t in TRANSITIONS.values():
        for source in t.sources:
            for trigger in t.triggers:
                key = (source, trigger)
                if key in table:
                    raise AssertionError(f"CiA 402 table ambiguous at {key}")
                table[key] = t
    return table


_LOOKUP = _build_lookup()


def transition_for(state: Cia402State, trigger: Trigger) -> Transition | None:
    """The transition ``trigger`` takes from ``state``, or None if it has no effect there."""
    return _LOOKUP.get((state, trigger))


def decode_controlword(controlword: int, previous_controlword: int = 0) -> Command:
    """The command in a controlword (0x6040), given the previous one (bit 7 acts on its edge)."""
    _check_uint16("controlword (0x6040)", controlword)
    if controlword & 0x80 and not previous_controlword & 0x80:
        return Command.FAULT_RESET
    low = controlword & 0x0F
    if not low & 0b0010:
        return Command.DISABLE_VOLTAGE  # 0xxx xx0x
    if not low & 0b0100:
        return Command.QUICK_STOP  # 0xxx x01x
    if not low & 0b0001:
        return Command.SHUTDOWN  # 0xxx x110
    if low & 0b1000:
        return Command.ENABLE_OPERATION  # 0xxx 1111
    return Command.SWITCH_ON  # 0xxx 0111


def apply_controlword(
    state: Cia402State,
    controlword: int,
    previous_controlword: int = 0,
    *,
    quick_stop_resume: bool = False,
) -> tuple[Cia402State, tuple[int, ...]]:
    """Drive side: the state after latching ``controlword``, and the transition numbers taken.

    "Switch on + enable operation" (0x000F) from READY TO SWITCH ON takes 3 then 4, as the
    standard allows. Transition 16 is taken only if ``quick_stop_resume`` (option code 5..8).
    """
    command = decode_controlword(controlword, previous_controlword)
    taken: list[int] = []
    if command is Command.ENABLE_OPERATION and state is S.READY_TO_SWITCH_ON:
        taken.append(3)
        state = S.SWITCHED_ON
    t = transition_for(state, command)
    if t is not None and (t.number != QUICK_STOP_RESUME_TRANSITION or quick_stop_resume):
        taken.append(t.number)
        state = t.target
    return state, tuple(taken)


def _commands_to_enabled() -> dict[Cia402State, Command]:
    """First command on the shortest command-driven path from each state to OPERATION ENABLED.

    Breadth-first search backwards over the table, excluding transition 16 (it depends on the
    quick stop option code, so the path out of QUICK STOP ACTIVE goes through 12).
    """
    first: dict[Cia402State, Command] = {}
    frontier: deque[Cia402State] = deque([S.OPERATION_ENABLED])
    reached = {S.OPERATION_ENABLED}
    while frontier:
        goal = frontier.popleft()
        for t in sorted(TRANSITIONS.values(), key=lambda t: t.number):
            if t.target is not goal or t.number == QUICK_STOP_RESUME_TRANSITION:
                continue
            commands = [c for c in t.triggers if isinstance(c, Command)]
            for source in t.sources:
                if commands and source not in reached:
                    reached.add(source)
                    first[source] = commands[0]
                    frontier.append(source)
    return first


COMMAND_TOWARDS_ENABLED: dict[Cia402State, Command] = _commands_to_enabled()
"""Host side: the command that moves each state one step closer to OPERATION ENABLED."""


def controlword_towards_enabled(state: Cia402State, previous_controlword: int) -> int:
    """Host side: the controlword to send next to walk a drive to OPERATION ENABLED.

    States with no command path (NOT READY TO SWITCH ON, FAULT REACTION ACTIVE: automatic
    transitions) get 'disable voltage'. In FAULT the fault-reset bit is toggled, because the
    drive acts on its rising edge.
    """
    if state is S.OPERATION_ENABLED:
        return CW_ENABLE_OPERATION
    command = COMMAND_TOWARDS_ENABLED.get(state)
    if command is None:
        return CW_DISABLE_VOLTAGE
    if command is Command.FAULT_RESET and previous_controlword & CW_FAULT_RESET:
        return CW_DISABLE_VOLTAGE
    return CONTROLWORD_FOR[command]


# --- position scaling ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PositionScale:
    """Joint angle <-> drive position counts (0x607A / 0x6064).

    ``counts = round(q_rad * counts_per_rev * gear_ratio / (2 pi)) + offset_counts``.
    ``gear_ratio`` is motor revolutions per joint revolution; a negative value reverses the
    direction. ``counts_per_rev`` is encoder counts per motor revolution.
    """

    counts_per_rev: int = 16384
    gear_ratio: float = 100.0
    offset_counts: int = 0

    def __post_init__(self) -> None:
        if self.counts_per_rev <= 0:
            raise InvalidInputError(f"counts_per_rev {self.counts_per_rev} must be > 0")
        if not math.isfinite(self.gear_ratio) or self.gear_ratio == 0:
            raise InvalidInputError(f"gear_ratio {self.gear_ratio} must be finite and non-zero")
        _check_int32("offset_counts", self.offset_counts)

    @property
    def counts_per_rad(self) -> float:
        """Signed position counts per joint radian."""
        return self.counts_per_rev * self.gear_ratio / (2.0 * math.pi)

    def rad_to_counts(self, q_rad: float, *, quantity: str = "position") -> int:
        """Joint angle (rad) to int32 drive counts; raises if not finite or outside int32."""
        if not math.isfinite(q_rad):
            raise InvalidInputError(f"{quantity} {q_rad} rad is not finite")
        counts = round(q_rad * self.counts_per_rad) + self.offset_counts
        if not INT32_MIN <= counts <= INT32_MAX:
            lo, hi = self.range_rad
            raise InvalidInputError(
                f"{quantity} {q_rad:.6g} rad is {counts} counts, outside int32 "
                f"[{INT32_MIN}, {INT32_MAX}] (representable range [{lo:.6g}, {hi:.6g}] rad)"
            )
        return counts

    def counts_to_rad(self, counts: int) -> float:
        """Drive counts (int32) to joint angle, rad."""
        _check_int32("position", counts)
        return (counts - self.offset_counts) / self.counts_per_rad

    def magnitude_to_counts(self, x_rad: float, *, quantity: str, limit: int = UINT32_MAX) -> int:
        """A non-negative magnitude in rad-based units (rad, rad/s^2) to counts-based units.

        Used for 0x6065 (window, counts) and 0x6085 (deceleration, counts/s^2); the offset does
        not apply. Raises if negative, not finite, or above ``limit``.
        """
        if not math.isfinite(x_rad) or x_rad < 0:
            raise InvalidInputError(f"{quantity} {x_rad} must be finite and >= 0")
        counts = round(x_rad * abs(self.counts_per_rad))
        if counts > limit:
            raise InvalidInputError(f"{quantity} {x_rad:.6g} is {counts} counts, above {limit}")
        return counts

    @property
    def range_rad(self) -> tuple[float, float]:
        """The joint angles (rad) representable in int32 counts, (low, high)."""
        a = (INT32_MIN - self.offset_counts) / self.counts_per_rad
        b = (INT32_MAX - self.offset_counts) / self.counts_per_rad
        return (min(a, b), max(a, b))


# --- bus load -----------------------------------------------------------------------------------


def frame_bits_worst_case(payload_bytes: int) -> int:
    """Worst-case length in bits of a classic CAN 2.0A (11-bit id) data frame, incl. stuffing.

    ``bits = 47 + 8 n + floor((34 + 8 n - 1) / 4)`` for n payload bytes: 34 + 8n bits from SOF to
    the end of the CRC are subject to bit stuffing (at worst one stuff bit per 4 after the
    first), then 13 fixed bits (CRC delimiter, ACK slot and delimiter, 7 EOF, 3 intermission).
    n = 8 gives 135 bits; without stuffing it would be 111 (the figure usually quoted). n = 0
    (SYNC) gives 55, n = 6 (the PDOs here) 115. Davis et al., "Controller Area Network (CAN)
    schedulability analysis: refuted, revisited and revised", Real-Time Systems 35 (2007).
    """
    if not 0 <= payload_bytes <= 8:
        raise InvalidInputError(f"classic CAN payload {payload_bytes} bytes outside [0, 8]")
    return 47 + 8 * payload_bytes + (34 + 8 * payload_bytes - 1) // 4


@dataclass(frozen=True)
class BusLoad:
    """Cyclic bus load: bits per cycle, bits per second and the fraction of the bitrate."""

    rate_hz: float
    bitrate_bps: float
    n_nodes: int
    bits_per_cycle: int
    bits_per_s: float
    load_fraction: float
    max_load_fraction: float

    @property
    def ok(self) -> bool:
        """True when the load is at or below ``max_load_fraction``."""
        return self.load_fraction <= self.max_load_fraction

    def require_ok(self) -> BusLoad:
        """Return self, or raise ``BusLoadError`` stating the numbers if above the limit."""
        if not self.ok:
            raise BusLoadError(f"bus load refused: {self.describe()}")
        return self

    def describe(self) -> str:
        """One line with the numbers."""
        return (
            f"{self.n_nodes} nodes at {self.rate_hz:g} Hz on {self.bitrate_bps / 1e3:g} kbit/s: "
            f"{self.bits_per_cycle} bits/cycle, {self.bits_per_s / 1e3:.1f} kbit/s, "
            f"load {100 * self.load_fraction:.1f}% (limit {100 * self.max_load_fraction:.0f}%)"
        )


def compute_bus_load(
    *,
    rate_hz: float,
    bitrate_bps: float,
    n_nodes: int,
    rpdo_payload_bytes: int = 6,
    tpdo_payload_bytes: int = 6,
    sync_payload_bytes: int = 0,
    extra_bits_per_s: float = 0.0,
    max_load_fraction: float = 0.7,
) -> BusLoad:
    """Worst-case load of one SYNC + ``n_nodes`` RPDOs + ``n_nodes`` TPDOs per cycle.

    ``bits_per_cycle = F(sync) + n (F(rpdo) + F(tpdo))`` with F = ``frame_bits_worst_case``;
    ``load = (rate_hz * bits_per_cycle + extra_bits_per_s) / bitrate_bps``. ``extra_bits_per_s``
    covers acyclic traffic (heartbeats). 5 nodes, 6-byte PDOs: 1205 bits/cycle, so 120% at
    1 kHz and 1 Mbit/s, 60% at 500 Hz, 30% at 250 Hz. Use ``.require_ok()`` to refuse.
    """
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise InvalidInputError(f"rate {rate_hz} Hz must be finite and > 0")
    if not (math.isfinite(bitrate_bps) and bitrate_bps > 0):
        raise InvalidInputError(f"bitrate {bitrate_bps} bit/s must be finite and > 0")
    if n_nodes < 1:
        raise InvalidInputError(f"node count {n_nodes} must be >= 1")
    if not (math.isfinite(extra_bits_per_s) and extra_bits_per_s >= 0):
        raise InvalidInputError(f"extra traffic {extra_bits_per_s} bit/s must be finite and >= 0")
    bits = frame_bits_worst_case(sync_payload_bytes) + n_nodes * (
        frame_bits_worst_case(rpdo_payload_bytes) + frame_bits_worst_case(tpdo_payload_bytes)
    )
    bits_per_s = rate_hz * bits + extra_bits_per_s
    return BusLoad(
        rate_hz=rate_hz,
        bitrate_bps=bitrate_bps,
        n_nodes=n_nodes,
        bits_per_cycle=bits,
        bits_per_s=bits_per_s,
        load_fraction=bits_per_s / bitrate_bps,
        max_load_fraction=max_load_fraction,
    )


# --- helpers ------------------------------------------------------------------------------------


def _check_length(what: str, data: bytes, expected: int) -> None:
    if len(data) != expected:
        raise InvalidInputError(f"{what} payload length {len(data)} bytes, expected {expected}")


def _check_int32(quantity: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInputError(f"{quantity} {value!r} is not an int")
    if not INT32_MIN <= value <= INT32_MAX:
        raise InvalidInputError(f"{quantity} {value} outside int32 [{INT32_MIN}, {INT32_MAX}]")


def _check_uint16(quantity: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInputError(f"{quantity} {value!r} is not an int")
    if not 0 <= value <= UINT16_MAX:
        raise InvalidInputError(f"{quantity} 0x{value:X} outside uint16 [0, 0xFFFF]")
