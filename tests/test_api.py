"""Payloads at the door (issue 9, finding 9): strict types, bounded nesting, bounded size,
duplicate keys, and a structured answer for any bytes at all (hypothesis and a corpus)."""

from __future__ import annotations

import json
from typing import Any

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from service import api
from service.api import (
    MAX_JSON_DEPTH,
    MAX_PAYLOAD_BYTES,
    SEED_MAX,
    CommandRequest,
    ErrorReply,
    ExecuteRequest,
    PayloadError,
    PlanRequest,
    parse_payload,
)

REQUESTS: tuple[type[BaseModel], ...] = (PlanRequest, ExecuteRequest, CommandRequest)

GOAL = {"tip_mm": [700, 87, -400]}


def _error(raw: bytes, model: type[BaseModel] = PlanRequest) -> ErrorReply:
    with pytest.raises(PayloadError) as err:
        parse_payload(raw, model)
    reply = err.value.reply
    json.loads(reply.model_dump_json())  # every answer is itself valid JSON
    return reply


def _plan(**fields: Any) -> bytes:
    return json.dumps({"goal": GOAL, **fields}).encode()


# --------------------------------------------------------------- no coercion (finding 9)


@pytest.mark.parametrize(
    ("body", "where"),
    [
        ({"goal": {"tip_mm": ["700", "87", "-400"]}}, "goal.tip.tip_mm.0"),
        ({"goal": GOAL, "velocity_scaling": "1"}, "velocity_scaling"),
        ({"goal": GOAL, "acceleration_scaling": "0.5"}, "acceleration_scaling"),
        ({"goal": GOAL, "plan_only": "yes"}, "plan_only"),
        ({"goal": GOAL, "plan_only": 1}, "plan_only"),
        ({"goal": GOAL, "seed": "3"}, "seed"),
        ({"goal": GOAL, "seed": 3.0}, "seed"),
        ({"goal": GOAL, "seed": True}, "seed"),
        ({"goal": {"joints_rad": [True, 0, 0, 0, 0]}}, "goal.joints.joints_rad.0"),
        ({"goal": {"tip_mm": [700, 87, False]}}, "goal.tip.tip_mm.2"),
        ({"goal": GOAL, "scene": 7}, "scene"),
    ],
)
def test_strings_and_bools_are_not_numbers_or_bools(body: dict[str, Any], where: str) -> None:
    reply = _error(json.dumps(body).encode())
    assert reply.error == "invalid_request"
    assert reply.message.startswith(f"PlanRequest: {where}: ")


@pytest.mark.parametrize(
    ("body", "model"),
    [
        ({"plan_id": "abc", "preempt": "true"}, ExecuteRequest),
        ({"plan_id": "abc", "preempt": 0}, ExecuteRequest),
        ({"plan_id": 123}, ExecuteRequest),
        ({"operation_id": 123}, CommandRequest),
        ({"operation_id": ""}, CommandRequest),
        ({"operation_id": "../../etc"}, CommandRequest),
    ],
)
def test_execute_and_command_fields_are_strict(
    body: dict[str, Any], model: type[BaseModel]
) -> None:
    assert _error(json.dumps(body).encode(), model).error == "invalid_request"


def test_ints_stay_accepted_for_floats() -> None:
    # JSON has no float type: 700 and 700.0 are the same number
    req = parse_payload(_plan(velocity_scaling=1, acceleration_scaling=1), PlanRequest)
    assert isinstance(req.goal, api.TipTarget) and req.goal.tip_mm == (700.0, 87.0, -400.0)
    assert all(type(v) is float for v in req.goal.tip_mm)
    assert type(req.velocity_scaling) is float
    joints = parse_payload(b'{"goal": {"joints_rad": [0, 1, -1, 0, 0]}}', PlanRequest)
    assert isinstance(joints.goal, api.JointTarget)
    assert joints.goal.joints_rad == (0.0, 1.0, -1.0, 0.0, 0.0)


def test_the_seed_range_is_documented_and_enforced() -> None:
    assert parse_payload(_plan(seed=SEED_MAX), PlanRequest).seed == SEED_MAX
    assert _error(_plan(seed=SEED_MAX + 1)).error == "invalid_request"
    assert _error(_plan(seed=-1)).error == "invalid_request"
    assert _error(_plan(seed=2**31 - 1)).error == "invalid_request"  # accepted before
    seed_doc = api.json_schemas()["PlanRequest"]["properties"]["seed"]
    assert seed_doc["maximum"] == SEED_MAX and str(SEED_MAX) in seed_doc["description"]


# --------------------------------------------------------------- nesting depth (finding 9)


@pytest.mark.parametrize(("opener", "depth"), [(b"[", 20000), (b'{"":', 10000)])
def test_20000_deep_json_is_malformed_json_not_internal(opener: bytes, depth: int) -> None:
    closer = b"]" if opener == b"[" else b"}"
    raw = opener * depth + b"1" + closer * depth
    assert len(raw) <= MAX_PAYLOAD_BYTES
    reply = _error(raw)
    assert reply.error == "malformed_json"
    assert f"nested deeper than {MAX_JSON_DEPTH}" in reply.message


def test_20000_deep_unclosed_is_malformed_json() -> None:
    reply = _error(b"[" * 20000)
    assert reply.error == "malformed_json"


@pytest.mark.parametrize("depth", [MAX_JSON_DEPTH - 1, MAX_JSON_DEPTH])
def test_nesting_up_to_the_limit_is_decoded(depth: int) -> None:
    # the object itself is level 1; the extra field's arrays are the rest
    raw = b'{"goal": {"tip_mm": [1, 2, 3]}, "x": ' + b"[" * (depth - 1) + b"]" * (depth - 1)
    raw += b"}"
    reply = _error(raw)
    assert reply.error == "invalid_request" and "x: Extra inputs" in reply.message


def test_one_level_past_the_limit_is_malformed_json() -> None:
    depth = MAX_JSON_DEPTH + 1
    raw = b'{"x": ' + b"[" * (depth - 1) + b"]" * (depth - 1) + b"}"
    assert _error(raw).error == "malformed_json"


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    deep_text = "[" * 500 + '\\"{' * 200
    raw = json.dumps({"goal": GOAL, "scene": deep_text}).encode()
    reply = _error(raw)
    assert reply.error == "invalid_request" and reply.message.startswith("PlanRequest: scene:")


# --------------------------------------------------------------- a corpus of hostile bodies

CORPUS: list[tuple[str, bytes, str]] = [
    ("0xff", b"\xff", "malformed_json"),
    ("0xff in a string", b'{"goal": {"tip_mm": [1, 2, 3]}, "scene": "\xff"}', "malformed_json"),
    ("overlong utf-8", b'{"scene": "\xc0\xaf"}', "malformed_json"),
    ("utf-8 BOM", b"\xef\xbb\xbf{}", "malformed_json"),
    ("plain text", b"STOP", "malformed_json"),
    ("only spaces", b"    ", "malformed_json"),
    ("NUL bytes", b"\0\0\0\0", "malformed_json"),
    ("an array", b"[]", "malformed_json"),
    ("a string", b'"execute"', "malformed_json"),
    ("null", b"null", "malformed_json"),
    ("a number", b"1", "malformed_json"),
    ("NaN literal", b'{"goal": {"tip_mm": [NaN, 0, 0]}}', "malformed_json"),
    ("Infinity literal", b'{"goal": {"tip_mm": [Infinity, 0, 0]}}', "malformed_json"),
    ("-Infinity literal", b'{"velocity_scaling": -Infinity}', "malformed_json"),
    ("1e999 (inf)", b'{"goal": {"tip_mm": [1e999, 0, 0]}}', "invalid_request"),
    ("-1e999 (-inf)", b'{"goal": {"tip_mm": [-1e999, 0, 0]}}', "invalid_request"),
    ("a 400-digit int", b'{"goal": {"tip_mm": [' + b"9" * 400 + b", 0, 0]}}", "invalid_request"),
    ("a 5000-digit int", b'{"seed": ' + b"9" * 5000 + b"}", "malformed_json"),
    ("1e-400 (underflow)", b'{"goal": {"tip_mm": [1e-400, 0, 0]}, "x": 1}', "invalid_request"),
    ("duplicate top key", b'{"goal": {"tip_mm": [1, 2, 3]}, "goal": {"tip_mm": [4, 5, 6]}}', ""),
    ("duplicate inner key", b'{"goal": {"tip_mm": [1, 2, 3], "tip_mm": [4, 5, 6]}}', ""),
    ("trailing comma", b'{"goal": {"tip_mm": [1, 2, 3],}}', "malformed_json"),
    ("two objects", b"{}{}", "malformed_json"),
    ("comment", b'{"goal": 1 /* x */}', "malformed_json"),
    ("single quotes", b"{'goal': 1}", "malformed_json"),
    ("unterminated string", b'{"scene": "bladder', "malformed_json"),
    ("lone surrogate key", b'{"\\ud800": 1}', "invalid_request"),
    ("lone surrogate value", b'{"goal": {"tip_mm": [1, 2, 3]}, "scene": "\\udfff"}', ""),
    ("NUL in a string", b'{"goal": {"tip_mm": [1, 2, 3]}, "scene": "bl\\u0000adder"}', ""),
    ("unicode scene", '{"goal": {"tip_mm": [1, 2, 3]}, "scene": "blädder"}'.encode(), ""),
    ("RTL override", '{"goal": {"tip_mm": [1,2,3]}, "planner": "\u202ejoint"}'.encode(), ""),
    ("fullwidth digits", '{"goal": {"tip_mm": ["７００", 0, 0]}}'.encode(), "invalid_request"),
    ("nested arrays as a point", b'{"goal": {"tip_mm": [[1], [2], [3]]}}', "invalid_request"),
    ("a 4-vector", b'{"goal": {"tip_mm": [1, 2, 3, 4]}}', "invalid_request"),
    ("both targets", b'{"goal": {"tip_mm": [1, 2, 3], "joints_rad": [0, 0, 0, 0, 0]}}', ""),
    ("an object as a point", b'{"goal": {"tip_mm": {"0": 1, "1": 2, "2": 3}}}', ""),
    ("unknown field", b'{"goal": {"tip_mm": [1, 2, 3]}, "emergency": true}', "invalid_request"),
    ("__class__ key", b'{"goal": {"tip_mm": [1, 2, 3]}, "__class__": "x"}', "invalid_request"),
    ("a huge key", b'{"goal": {"tip_mm": [1, 2, 3]}, "' + b"k" * 60000 + b'": 1}', ""),
    ("oversized", b"{" + b" " * MAX_PAYLOAD_BYTES + b"}", "payload_too_large"),
]


@pytest.mark.parametrize(("name", "raw", "error"), CORPUS, ids=[c[0] for c in CORPUS])
def test_the_corpus_gets_structured_answers(name: str, raw: bytes, error: str) -> None:
    reply = _error(raw)
    if error:
        assert reply.error == error
    else:  # a wrong body, named by the decoder or by validation
        assert reply.error in ("invalid_request", "malformed_json")
    assert len(reply.message) <= api.MAX_MESSAGE_CHARS
    assert reply.message.isascii()  # safe to print, log and journal


def test_duplicate_keys_are_malformed_not_last_wins() -> None:
    # two parsers of the same bytes (a logger, a gateway, this service) must not disagree
    raw = b'{"goal": {"tip_mm": [1, 2, 3]}, "goal": {"tip_mm": [4, 5, 6]}}'
    reply = _error(raw)
    assert reply.error == "malformed_json" and "duplicate key 'goal'" in reply.message
    inner = _error(b'{"goal": {"tip_mm": [1, 2, 3], "tip_mm": [4, 5, 6]}}')
    assert inner.error == "malformed_json" and "duplicate key 'tip_mm'" in inner.message


def test_not_utf8_is_malformed_json_naming_the_byte() -> None:
    reply = _error(b'{"scene": "\xff"}')
    assert reply.error == "malformed_json" and "not UTF-8 at byte 11" in reply.message


def test_a_huge_key_is_not_echoed_back_whole() -> None:
    reply = _error(b'{"goal": {"tip_mm": [1, 2, 3]}, "' + b"k" * 60000 + b'": 1}')
    assert reply.error == "invalid_request" and len(reply.message) <= api.MAX_MESSAGE_CHARS
    assert reply.message.startswith("PlanRequest: kkkk") and "Extra inputs" in reply.message


def test_size_is_checked_before_decoding() -> None:
    reply = _error(b"\xff" * (MAX_PAYLOAD_BYTES + 1))
    assert reply.error == "payload_too_large"
    assert (
        reply.message == f"payload {MAX_PAYLOAD_BYTES + 1} bytes > limit {MAX_PAYLOAD_BYTES} bytes"
    )
    ok = b'{"goal": {"tip_mm": [700, 87, -400]}' + b" " * (MAX_PAYLOAD_BYTES - 37) + b"}"
    assert len(ok) == MAX_PAYLOAD_BYTES
    assert parse_payload(ok, PlanRequest).goal == api.TipTarget(tip_mm=(700, 87, -400))


def test_an_empty_body_is_an_empty_object() -> None:
    assert parse_payload(b"", CommandRequest) == CommandRequest()
    assert _error(b"", PlanRequest).error == "invalid_request"  # goal is required


# --------------------------------------------------------------- properties


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(raw=st.binary(max_size=300), model=st.sampled_from(REQUESTS))
def test_any_bytes_get_a_model_or_a_structured_error(raw: bytes, model: type[BaseModel]) -> None:
    try:
        got = parse_payload(raw, model)
    except PayloadError as exc:
        assert exc.reply.error in ("malformed_json", "invalid_request")
        assert len(exc.reply.message) <= api.MAX_MESSAGE_CHARS and exc.reply.message.isascii()
        json.loads(exc.reply.model_dump_json())
    else:
        assert isinstance(got, model)


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(10**30), 10**30)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=12),
    lambda inner: (
        st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5)
    ),
    max_leaves=12,
)
KEYS = st.sampled_from(
    [
        "goal",
        "start",
        "tip_mm",
        "joints_rad",
        "scene",
        "planner",
        "seed",
        "velocity_scaling",
        "acceleration_scaling",
        "plan_only",
        "plan_id",
        "plan",
        "preempt",
        "operation_id",
    ]
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    body=st.dictionaries(KEYS, JSON_VALUES, max_size=6),
    model=st.sampled_from(REQUESTS),
    ascii_only=st.booleans(),
)
def test_any_json_object_gets_a_model_or_a_structured_error(
    body: dict[str, Any], model: type[BaseModel], ascii_only: bool
) -> None:
    raw = json.dumps(body, ensure_ascii=ascii_only).encode("utf-8", errors="surrogatepass")
    try:
        got = parse_payload(raw, model)
    except PayloadError as exc:
        assert exc.reply.error in ("malformed_json", "invalid_request", "payload_too_large")
        assert exc.reply.message.isascii()
        json.loads(exc.reply.model_dump_json())
    else:
        assert isinstance(got, model)


def _leaves(obj: Any, path: tuple[Any, ...] = ()) -> list[tuple[tuple[Any, ...], Any]]:
    if isinstance(obj, dict):
        return [leaf for k, v in obj.items() for leaf in _leaves(v, (*path, k))]
    if isinstance(obj, list):
        return [leaf for i, v in enumerate(obj) for leaf in _leaves(v, (*path, i))]
    return [(path, obj)]


def _set(obj: Any, path: tuple[Any, ...], value: Any) -> None:
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


POINTS = st.tuples(*[st.floats(-1000, 1000, allow_nan=False)] * 3)
VALID_PLANS = st.builds(
    PlanRequest,
    goal=st.one_of(
        st.builds(api.TipTarget, tip_mm=POINTS),
        st.builds(api.JointTarget, joints_rad=st.tuples(*[st.floats(-3, 3)] * 5)),
    ),
    start=st.none() | st.builds(api.TipTarget, tip_mm=POINTS),
    planner=st.sampled_from(["joint", "position"]),
    seed=st.integers(0, SEED_MAX),
    velocity_scaling=st.floats(0.01, 1.0),
    acceleration_scaling=st.floats(0.01, 1.0),
    plan_only=st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(plan=VALID_PLANS, preempt=st.booleans())
def test_what_the_client_sends_is_accepted_unchanged(plan: PlanRequest, preempt: bool) -> None:
    assert parse_payload(plan.model_dump_json().encode(), PlanRequest) == plan
    ereq = ExecuteRequest(plan=plan, preempt=preempt)
    assert parse_payload(ereq.model_dump_json().encode(), ExecuteRequest) == ereq


@settings(max_examples=200, deadline=None)
@given(plan=VALID_PLANS, data=st.data())
def test_any_number_or_bool_sent_as_a_string_is_refused(plan: PlanRequest, data: Any) -> None:
    body = json.loads(plan.model_dump_json())
    typed = [(p, v) for p, v in _leaves(body) if isinstance(v, int | float) and v is not None]
    path, value = data.draw(st.sampled_from(typed))
    text = data.draw(
        st.sampled_from([json.dumps(value), str(value), "yes" if value is True else str(value)])
    )
    _set(body, path, text)
    reply = _error(json.dumps(body).encode())
    assert reply.error == "invalid_request"


@settings(max_examples=100, deadline=None)
@given(depth=st.integers(1, 3 * MAX_JSON_DEPTH), opener=st.sampled_from(["[", '{"k":']))
def test_nesting_is_decoded_up_to_the_limit_and_refused_past_it(depth: int, opener: str) -> None:
    closer = "]" if opener == "[" else "}"
    inner = opener * (depth - 1) + "0" + closer * (depth - 1)
    reply = _error(('{"x": ' + inner + "}").encode(), CommandRequest)
    if depth <= MAX_JSON_DEPTH:
        assert reply.error == "invalid_request"  # decoded: x is not a field
    else:
        assert reply.error == "malformed_json" and "nested deeper" in reply.message


# --------------------------------------------------------------- the schema documents every field


def _undocumented(schema: dict[str, Any]) -> list[str]:
    missing: list[str] = []
    for name, definition in {"": schema, **schema.get("$defs", {})}.items():
        for prop, spec in definition.get("properties", {}).items():
            if not spec.get("description"):
                missing.append(f"{name or schema.get('title')}.{prop}")
    return missing


@pytest.mark.parametrize("name", sorted(api.SCHEMAS))
def test_saroa_schema_documents_every_field(name: str) -> None:
    schema = api.json_schemas()[name]
    assert schema.get("description"), f"{name} has no description"
    assert _undocumented(schema) == []


def test_command_request_documents_the_operation_id_semantics() -> None:
    doc = api.json_schemas()["CommandRequest"]["properties"]["operation_id"]["description"]
    assert "current operation" in doc and "not_found" in doc
