"""Pure wire format: golden frames, the CiA 402 table, scaling bounds, bus load."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from drivers import cia402
from drivers.cia402 import Cia402State as S
from drivers.cia402 import Command, Event, FrameKind, NmtCommand, NmtState, PositionScale
from drivers.errors import BusLoadError, InvalidInputError

int32 = st.integers(cia402.INT32_MIN, cia402.INT32_MAX)
uint16 = st.integers(0, 0xFFFF)
node_ids = st.integers(1, 127)

# --- golden frames -------------------------------------------------------------------------------


def test_rpdo1_golden_node3() -> None:
    assert cia402.rpdo1_cob_id(3) == 0x203
    assert cia402.encode_rpdo1(123456, 0x000F) == b"\x40\xe2\x01\x00\x0f\x00"


def test_tpdo1_golden_negative_position() -> None:
    assert cia402.tpdo1_cob_id(1) == 0x181
    assert cia402.encode_tpdo1(-1, 0x0637) == b"\xff\xff\xff\xff\x37\x06"
    assert cia402.encode_tpdo1(cia402.INT32_MIN, 0) == b"\x00\x00\x00\x80\x00\x00"


def test_sync_nmt_heartbeat_golden() -> None:
    assert cia402.SYNC_COB_ID == 0x080
    assert cia402.encode_sync() == b""
    assert cia402.encode_sync(240) == b"\xf0"
    assert cia402.encode_nmt(NmtCommand.START, 2) == b"\x01\x02"
    assert cia402.encode_nmt(NmtCommand.START, 0) == b"\x01\x00"
    assert cia402.encode_nmt(NmtCommand.ENTER_PRE_OPERATIONAL, 5) == b"\x80\x05"
    assert cia402.encode_nmt(NmtCommand.RESET_COMMUNICATION, 1) == b"\x82\x01"
    assert cia402.heartbeat_cob_id(0x7F) == 0x77F
    assert cia402.encode_heartbeat(NmtState.OPERATIONAL) == b"\x05"
    assert cia402.encode_heartbeat(NmtState.PRE_OPERATIONAL) == b"\x7f"
    assert cia402.encode_heartbeat(NmtState.BOOTUP) == b"\x00"


def test_emcy_golden() -> None:
    assert cia402.emcy_cob_id(4) == 0x084
    assert (
        cia402.encode_emcy(cia402.EMCY_FOLLOWING_ERROR, 0x01) == b"\x11\x86\x01\x00\x00\x00\x00\x00"
    )
    assert cia402.encode_emcy(0x2310, 0x03, b"\xaa\xbb") == b"\x10\x23\x03\xaa\xbb\x00\x00\x00"
    assert cia402.decode_emcy(b"\x30\x81\x11\x01\x02\x03\x04\x05") == cia402.Emcy(
        0x8130, 0x11, b"\x01\x02\x03\x04\x05"
    )


def test_heartbeat_decode_ignores_toggle_bit() -> None:
    assert cia402.decode_heartbeat(b"\x85") is NmtState.OPERATIONAL


@pytest.mark.parametrize(
    ("cob_id", "expected"),
    [
        (0x000, (FrameKind.NMT, 0)),
        (0x080, (FrameKind.SYNC, 0)),
        (0x081, (FrameKind.EMCY, 1)),
        (0x0FF, (FrameKind.EMCY, 127)),
        (0x185, (FrameKind.TPDO1, 5)),
        (0x203, (FrameKind.RPDO1, 3)),
        (0x583, (FrameKind.SDO_TX, 3)),
        (0x603, (FrameKind.SDO_RX, 3)),
        (0x77F, (FrameKind.HEARTBEAT, 127)),
        (0x180, (FrameKind.OTHER, 0)),
        (0x700, (FrameKind.OTHER, 0)),
        (0x7FF, (FrameKind.OTHER, 0)),
    ],
)
def test_classify_cob_id(cob_id: int, expected: tuple[FrameKind, int]) -> None:
    assert cia402.classify_cob_id(cob_id) == expected


# --- bad input names quantity, value and limit ---------------------------------------------------


def test_encode_rejects_out_of_range_with_numbers() -> None:
    with pytest.raises(InvalidInputError, match=r"target position \(0x607A\) 2147483648 outside"):
        cia402.encode_rpdo1(2**31, 0)
    with pytest.raises(InvalidInputError, match=r"controlword \(0x6040\) 0x10000 outside uint16"):
        cia402.encode_rpdo1(0, 0x10000)
    with pytest.raises(InvalidInputError, match=r"node id 0 outside \[1, 127\]"):
        cia402.rpdo1_cob_id(0)
    with pytest.raises(InvalidInputError, match="node id 128"):
        cia402.tpdo1_cob_id(128)
    with pytest.raises(InvalidInputError, match="TPDO1 payload length 5 bytes, expected 6"):
        cia402.decode_tpdo1(b"\x00" * 5)
    with pytest.raises(InvalidInputError, match="manufacturer data length 6"):
        cia402.encode_emcy(0x1000, 0, b"\x00" * 6)
    with pytest.raises(InvalidInputError, match="SYNC counter 241"):
        cia402.encode_sync(241)
    with pytest.raises(InvalidInputError, match="NMT command specifier 0x03"):
        cia402.decode_nmt(b"\x03\x01")


# --- property tests: round trips -----------------------------------------------------------------


@given(int32, uint16)
def test_pdo_round_trip(counts: int, word: int) -> None:
    rpdo = cia402.encode_rpdo1(counts, word)
    tpdo = cia402.encode_tpdo1(counts, word)
    assert len(rpdo) == len(tpdo) == 6
    assert cia402.decode_rpdo1(rpdo) == cia402.Rpdo1(counts, word)
    assert cia402.decode_tpdo1(tpdo) == cia402.Tpdo1(counts, word)


@given(uint16, st.integers(0, 255), st.binary(max_size=5))
def test_emcy_round_trip(code: int, register: int, mfr: bytes) -> None:
    data = cia402.encode_emcy(code, register, mfr)
    assert len(data) == 8
    assert cia402.decode_emcy(data) == cia402.Emcy(code, register, mfr.ljust(5, b"\x00"))


@given(st.sampled_from(list(NmtCommand)), st.integers(0, 127))
def test_nmt_round_trip(command: NmtCommand, node_id: int) -> None:
    assert cia402.decode_nmt(cia402.encode_nmt(command, node_id)) == (command, node_id)


@given(node_ids)
def test_cob_ids_classify_back(node_id: int) -> None:
    for make, kind in (
        (cia402.emcy_cob_id, FrameKind.EMCY),
        (cia402.tpdo1_cob_id, FrameKind.TPDO1),
        (cia402.rpdo1_cob_id, FrameKind.RPDO1),
        (cia402.heartbeat_cob_id, FrameKind.HEARTBEAT),
    ):
        assert cia402.classify_cob_id(make(node_id)) == (kind, node_id)


# --- statusword / controlword / transition table -------------------------------------------------


@pytest.mark.parametrize(
    ("statusword", "state"),
    [
        (0x0000, S.NOT_READY_TO_SWITCH_ON),
        (0x0250, S.SWITCH_ON_DISABLED),
        (0x0240, S.SWITCH_ON_DISABLED),
        (0x0231, S.READY_TO_SWITCH_ON),
        (0x0233, S.SWITCHED_ON),
        (0x0237, S.OPERATION_ENABLED),
        (0x1637, S.OPERATION_ENABLED),
        (0x0217, S.QUICK_STOP_ACTIVE),
        (0x021F, S.FAULT_REACTION_ACTIVE),
        (0x0218, S.FAULT),
        (0x0208, S.FAULT),
        (0x0001, S.UNKNOWN),
    ],
)
def test_statusword_decoding(statusword: int, state: S) -> None:
    assert cia402.decode_statusword(statusword) is state


ENCODABLE = [s for s in S if s not in (S.START, S.UNKNOWN)]


@given(
    st.sampled_from(ENCODABLE),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
    st.booleans(),
)
def test_statusword_flags_never_change_the_state(
    state: S, v: bool, r: bool, tr: bool, il: bool, fc: bool, fe: bool
) -> None:
    word = cia402.encode_statusword(
        state,
        voltage_enabled=v,
        remote=r,
        target_reached=tr,
        internal_limit=il,
        follows_command=fc,
        following_error=fe,
    )
    assert cia402.decode_statusword(word) is state
    assert bool(word & cia402.SW_CSP_FOLLOWING_ERROR) is fe


@pytest.mark.parametrize(
    ("controlword", "command"),
    [
        (cia402.CW_SHUTDOWN, Command.SHUTDOWN),
        (cia402.CW_SWITCH_ON, Command.SWITCH_ON),
        (cia402.CW_ENABLE_OPERATION, Command.ENABLE_OPERATION),
        (cia402.CW_DISABLE_VOLTAGE, Command.DISABLE_VOLTAGE),
        (0x0004, Command.DISABLE_VOLTAGE),
        (cia402.CW_QUICK_STOP, Command.QUICK_STOP),
        (0x000B, Command.QUICK_STOP),
        (0x000E, Command.SHUTDOWN),
        (0x010F, Command.ENABLE_OPERATION),
    ],
)
def test_controlword_decoding(controlword: int, command: Command) -> None:
    assert cia402.decode_controlword(controlword) is command


def test_fault_reset_acts_on_rising_edge_only() -> None:
    assert cia402.decode_controlword(0x0080, 0x0000) is Command.FAULT_RESET
    assert cia402.decode_controlword(0x0080, 0x0080) is Command.DISABLE_VOLTAGE
    assert cia402.apply_controlword(S.FAULT, 0x0080, 0x0000) == (S.SWITCH_ON_DISABLED, (15,))
    assert cia402.apply_controlword(S.FAULT, 0x0080, 0x0080) == (S.FAULT, ())


def test_transition_table_numbers_and_endpoints() -> None:
    assert sorted(cia402.TRANSITIONS) == list(range(17))
    expected = {
        2: (S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON),
        3: (S.READY_TO_SWITCH_ON, S.SWITCHED_ON),
        4: (S.SWITCHED_ON, S.OPERATION_ENABLED),
        5: (S.OPERATION_ENABLED, S.SWITCHED_ON),
        6: (S.SWITCHED_ON, S.READY_TO_SWITCH_ON),
        7: (S.READY_TO_SWITCH_ON, S.SWITCH_ON_DISABLED),
        8: (S.OPERATION_ENABLED, S.READY_TO_SWITCH_ON),
        9: (S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED),
        10: (S.SWITCHED_ON, S.SWITCH_ON_DISABLED),
        11: (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE),
        12: (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED),
        14: (S.FAULT_REACTION_ACTIVE, S.FAULT),
        15: (S.FAULT, S.SWITCH_ON_DISABLED),
        16: (S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED),
    }
    for number, (source, target) in expected.items():
        t = cia402.TRANSITIONS[number]
        assert source in t.sources and t.target is target, number
    assert set(cia402.TRANSITIONS[13].sources) == {
        S.NOT_READY_TO_SWITCH_ON,
        S.SWITCH_ON_DISABLED,
        S.READY_TO_SWITCH_ON,
        S.SWITCHED_ON,
        S.OPERATION_ENABLED,
        S.QUICK_STOP_ACTIVE,
    }


@pytest.mark.parametrize(
    ("state", "controlword", "expected"),
    [
        (S.SWITCH_ON_DISABLED, cia402.CW_SHUTDOWN, (S.READY_TO_SWITCH_ON, (2,))),
        (S.READY_TO_SWITCH_ON, cia402.CW_SWITCH_ON, (S.SWITCHED_ON, (3,))),
        (S.READY_TO_SWITCH_ON, cia402.CW_ENABLE_OPERATION, (S.OPERATION_ENABLED, (3, 4))),
        (S.SWITCHED_ON, cia402.CW_ENABLE_OPERATION, (S.OPERATION_ENABLED, (4,))),
        (S.OPERATION_ENABLED, cia402.CW_DISABLE_OPERATION, (S.SWITCHED_ON, (5,))),
        (S.OPERATION_ENABLED, cia402.CW_SHUTDOWN, (S.READY_TO_SWITCH_ON, (8,))),
        (S.OPERATION_ENABLED, cia402.CW_DISABLE_VOLTAGE, (S.SWITCH_ON_DISABLED, (9,))),
        (S.OPERATION_ENABLED, cia402.CW_QUICK_STOP, (S.QUICK_STOP_ACTIVE, (11,))),
        (S.QUICK_STOP_ACTIVE, cia402.CW_DISABLE_VOLTAGE, (S.SWITCH_ON_DISABLED, (12,))),
        (S.QUICK_STOP_ACTIVE, cia402.CW_ENABLE_OPERATION, (S.QUICK_STOP_ACTIVE, ())),
        (S.SWITCH_ON_DISABLED, cia402.CW_ENABLE_OPERATION, (S.SWITCH_ON_DISABLED, ())),
        (S.FAULT, cia402.CW_ENABLE_OPERATION, (S.FAULT, ())),
    ],
)
def test_apply_controlword(state: S, controlword: int, expected: tuple[S, tuple[int, ...]]) -> None:
    assert cia402.apply_controlword(state, controlword, controlword) == expected


def test_quick_stop_resume_needs_option_5_to_8() -> None:
    assert cia402.apply_controlword(
        S.QUICK_STOP_ACTIVE, cia402.CW_ENABLE_OPERATION, quick_stop_resume=True
    ) == (S.OPERATION_ENABLED, (16,))


def test_internal_events() -> None:
    assert cia402.transition_for(S.OPERATION_ENABLED, Event.FAULT) == cia402.TRANSITIONS[13]
    assert cia402.transition_for(S.FAULT, Event.FAULT) is None
    assert cia402.transition_for(S.QUICK_STOP_ACTIVE, Event.QUICK_STOP_DONE).number == 12  # type: ignore[union-attr]


def test_commands_towards_enabled_follow_the_table() -> None:
    assert cia402.COMMAND_TOWARDS_ENABLED == {
        S.SWITCHED_ON: Command.ENABLE_OPERATION,
        S.READY_TO_SWITCH_ON: Command.SWITCH_ON,
        S.SWITCH_ON_DISABLED: Command.SHUTDOWN,
        S.QUICK_STOP_ACTIVE: Command.DISABLE_VOLTAGE,
        S.FAULT: Command.FAULT_RESET,
    }


@given(st.sampled_from(ENCODABLE), st.booleans(), st.integers(0, 0xFFFF))
def test_host_walk_reaches_operation_enabled(state: S, resume: bool, cw0: int) -> None:
    """From any state, the host's controlword sequence reaches OPERATION ENABLED in <= 6 SYNCs
    (automatic transitions 1 and 14 are applied as the drive would)."""
    previous = cw0
    for _ in range(6):
        if state is S.OPERATION_ENABLED:
            break
        cw = cia402.controlword_towards_enabled(state, previous)
        state, _ = cia402.apply_controlword(state, cw, previous, quick_stop_resume=resume)
        previous = cw
        for event in (Event.INITIALISED, Event.FAULT_REACTION_DONE):
            t = cia402.transition_for(state, event)
            state = t.target if t is not None else state
    assert state is S.OPERATION_ENABLED


# --- position scaling ----------------------------------------------------------------------------

scales = st.builds(
    PositionScale,
    counts_per_rev=st.integers(1, 2**24),
    gear_ratio=st.floats(-500, 500).filter(lambda g: abs(g) >= 0.01),
    offset_counts=st.integers(-(2**20), 2**20),
)


@given(scales, st.floats(-1.0, 1.0))
def test_rad_counts_round_trip_within_half_a_count(scale: PositionScale, fraction: float) -> None:
    lo, hi = scale.range_rad
    q = fraction * min(abs(lo), abs(hi)) * 0.999
    counts = scale.rad_to_counts(q)
    assert abs(scale.counts_to_rad(counts) - q) <= 0.5 / abs(scale.counts_per_rad) * (1 + 1e-9)


@given(scales, int32)
def test_counts_rad_counts_is_exact(scale: PositionScale, counts: int) -> None:
    assert scale.rad_to_counts(scale.counts_to_rad(counts)) == counts


@given(scales, st.floats(1.001, 100.0), st.booleans())
def test_out_of_int32_raises_with_numbers(scale: PositionScale, factor: float, low: bool) -> None:
    lo, hi = scale.range_rad
    q = (lo if low else hi) * factor
    with pytest.raises(InvalidInputError, match=r"outside int32 \[-2147483648, 2147483647\]"):
        scale.rad_to_counts(q, quantity="setpoint q_rad[2]")


def test_scaling_defaults_and_errors() -> None:
    scale = PositionScale()
    assert scale.counts_per_rad == pytest.approx(16384 * 100 / (2 * math.pi))
    assert scale.rad_to_counts(math.pi) == 16384 * 50
    assert PositionScale(gear_ratio=-100).rad_to_counts(math.pi) == -16384 * 50
    assert PositionScale(offset_counts=1000).counts_to_rad(1000) == 0.0
    with pytest.raises(InvalidInputError, match=r"setpoint q_rad\[1\] nan rad is not finite"):
        scale.rad_to_counts(math.nan, quantity="setpoint q_rad[1]")
    with pytest.raises(InvalidInputError, match="gear_ratio 0"):
        PositionScale(gear_ratio=0)
    with pytest.raises(InvalidInputError, match="counts_per_rev -1"):
        PositionScale(counts_per_rev=-1)
    with pytest.raises(InvalidInputError, match="window -1"):
        scale.magnitude_to_counts(-1, quantity="window")


# --- bus load ------------------------------------------------------------------------------------


def test_frame_bits_worst_case() -> None:
    assert cia402.frame_bits_worst_case(0) == 55
    assert cia402.frame_bits_worst_case(1) == 65
    assert cia402.frame_bits_worst_case(6) == 115
    assert cia402.frame_bits_worst_case(8) == 135
    with pytest.raises(InvalidInputError, match="payload 9 bytes"):
        cia402.frame_bits_worst_case(9)


def test_bus_load_1khz_refused_with_numbers() -> None:
    load = cia402.compute_bus_load(rate_hz=1000, bitrate_bps=1e6, n_nodes=5)
    assert load.bits_per_cycle == 55 + 5 * (115 + 115) == 1205
    assert load.load_fraction == pytest.approx(1.205)
    assert not load.ok
    with pytest.raises(BusLoadError, match=r"1205 bits/cycle.*load 120\.5% \(limit 70%\)"):
        load.require_ok()


@pytest.mark.parametrize(("rate_hz", "fraction"), [(250, 0.30125), (500, 0.6025)])
def test_bus_load_accepted(rate_hz: float, fraction: float) -> None:
    load = cia402.compute_bus_load(rate_hz=rate_hz, bitrate_bps=1e6, n_nodes=5).require_ok()
    assert load.load_fraction == pytest.approx(fraction)


def test_bus_load_threshold_and_extra_traffic() -> None:
    base = cia402.compute_bus_load(rate_hz=500, bitrate_bps=1e6, n_nodes=5)
    assert base.ok
    with pytest.raises(BusLoadError, match="limit 50%"):
        cia402.compute_bus_load(
            rate_hz=500, bitrate_bps=1e6, n_nodes=5, max_load_fraction=0.5
        ).require_ok()
    more = cia402.compute_bus_load(rate_hz=500, bitrate_bps=1e6, n_nodes=5, extra_bits_per_s=1e5)
    assert more.load_fraction == pytest.approx(base.load_fraction + 0.1)
    with pytest.raises(InvalidInputError, match="rate 0 Hz"):
        cia402.compute_bus_load(rate_hz=0, bitrate_bps=1e6, n_nodes=5)


@given(st.floats(1, 5000), st.floats(1, 5000), st.integers(1, 20))
def test_bus_load_is_linear_in_rate(r1: float, r2: float, n: int) -> None:
    a = cia402.compute_bus_load(rate_hz=r1, bitrate_bps=1e6, n_nodes=n)
    b = cia402.compute_bus_load(rate_hz=r2, bitrate_bps=1e6, n_nodes=n)
    assert a.bits_per_cycle == b.bits_per_cycle == 55 + 230 * n
    assert a.load_fraction / r1 == pytest.approx(b.load_fraction / r2)
