"""Security as zenoh provides it (issue 9): mutual TLS, access rules, limits at the door.

Everything on loopback with multicast scouting off. The files come from
``saroa security init`` (:func:`service.security.init_security`); a further certificate of
the same CA with a common name that no rule names ("visitor") plays the careful attacker
inside the hospital network, a client with no certificate the one outside it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import pytest
import zenoh

from service import api
from service.client import SaroaClient, ServiceError
from service.security import (
    OPERATOR_COMMANDS,
    CertificateAuthority,
    access_control,
    init_security,
    tls_connect_block,
)
from service.server import SaroaService
from service.settings import load_settings
from service.zenoh_edge import open_session

PREFIX = "saroa/arm1"
NEAR = (800.0, 30.0, -370.0)
FAR = (700.0, 87.0, -400.0)  # the bladder default goal: a 10 s move
FORGED = {
    "operation_id": "",
    "phase": "final",
    "progress": 1,
    "t_s": 0,
    "result": "succeeded",
    "reason": "trajectory completed; arm at the goal",
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def client_config(folder: Path, name: str, endpoint: str, *, cert: bool = True) -> Path:
    """A client json5 for a certificate ``name`` of the folder's CA (or none at all)."""
    tls = tls_connect_block("ca.pem", f"{name}.pem", f"{name}.key")
    if not cert:
        tls = {"root_ca_certificate": "ca.pem"}
    path = folder / f"{name}-{'cert' if cert else 'nocert'}.json5"
    path.write_text(
        json.dumps(
            {
                "mode": "client",
                "connect": {"endpoints": [endpoint]},
                "transport": {"link": {"tls": tls}},
            }
        )
    )
    return path


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``saroa security init`` for one arm listening on TLS, plus a visitor certificate."""
    d = tmp_path_factory.mktemp("security")
    endpoint = f"tls/localhost:{free_port()}"
    init_security(d, listen=endpoint)
    ca = CertificateAuthority.load(d / "ca.pem", d / "ca.key")
    ca.issue("visitor", d / "visitor.pem", d / "visitor.key", days=1)
    return d, endpoint


# ------------------------------------------------------------------ the rules, in isolation
class RuleNode:
    """A stand-in for the service's zenoh side: its session, with the service's rules, a
    queryable for every command, an estop subscriber and a publisher under the prefix."""

    def __init__(self, folder: Path, endpoint: str) -> None:
        rules = access_control(PREFIX, operators=["operator"], observers=["observer"])
        self.session = open_session(
            mode="peer",
            listen=[endpoint],
            config_file=folder / "service.json5",
            access_control=rules,
        )
        self.queries: list[tuple[str, int]] = []
        self.estop_puts: list[bytes] = []
        self._decls: list[Any] = [
            self.session.declare_queryable(f"{PREFIX}/{n}", self._answer(n))
            for n in (*OPERATOR_COMMANDS, "state", "estop")
        ]
        self._decls.append(
            self.session.declare_subscriber(
                f"{PREFIX}/estop", lambda s: self.estop_puts.append(s.payload.to_bytes())
            )
        )
        self.pub = self.session.declare_publisher(f"{PREFIX}/measured_js")
        self.token = self.session.liveliness().declare_token(f"{PREFIX}/alive")

    def _answer(self, name: str):  # type: ignore[no-untyped-def]
        def handler(query: zenoh.Query) -> None:
            size = len(query.payload.to_bytes()) if query.payload is not None else 0
            self.queries.append((name, size))
            query.reply(query.key_expr, json.dumps({"answered": name}).encode())

        return handler

    def close(self) -> None:
        self.session.close()  # type: ignore[no-untyped-call]


@pytest.fixture(scope="module")
def rule_node(deployment: tuple[Path, str]) -> Iterator[tuple[RuleNode, Path, str]]:
    d, _ = deployment
    endpoint = f"tls/localhost:{free_port()}"
    node = RuleNode(d, endpoint)
    yield node, d, endpoint
    node.close()


def _answered(session: zenoh.Session, name: str, payload: bytes = b"{}") -> bool:
    replies = list(session.get(f"{PREFIX}/{name}", payload=payload, timeout=3.0))
    return any(r.ok is not None for r in replies)


@pytest.mark.parametrize(
    ("role", "may"),
    [
        ("operator", {*OPERATOR_COMMANDS, "state", "estop"}),
        ("observer", {"state", "estop"}),
        ("visitor", {"estop"}),  # a certificate of the CA that no rule names
    ],
)
def test_each_role_may_query_exactly_its_keys(
    rule_node: tuple[RuleNode, Path, str], role: str, may: set[str]
) -> None:
    node, d, endpoint = rule_node
    with open_session(mode="client", config_file=client_config(d, role, endpoint)) as s:
        time.sleep(0.3)
        answered = {n for n in (*OPERATOR_COMMANDS, "state", "estop") if _answered(s, n)}
        assert answered == may
        before = len(node.estop_puts)
        s.put(f"{PREFIX}/estop", b"\xff STOP")  # anyone may put an estop, whatever its body
        deadline = time.monotonic() + 3.0
        while len(node.estop_puts) == before and time.monotonic() < deadline:
            time.sleep(0.02)
        assert node.estop_puts[before:] == [b"\xff STOP"]


def test_only_the_service_publishes_under_its_prefix(
    rule_node: tuple[RuleNode, Path, str],
) -> None:
    """A forged ``operation/<id>`` final (finding 2) or ``operating_state`` from a client is
    not delivered to other clients; nor can a client answer ``state`` in the service's name."""
    node, d, endpoint = rule_node
    seen: list[tuple[str, bytes]] = []
    with (
        open_session(mode="client", config_file=client_config(d, "observer", endpoint)) as obs,
        open_session(mode="client", config_file=client_config(d, "operator", endpoint)) as op,
    ):
        sub = obs.declare_subscriber(
            f"{PREFIX}/**", lambda s: seen.append((str(s.key_expr), s.payload.to_bytes()))
        )
        fake = op.declare_queryable(
            f"{PREFIX}/state", lambda q: q.reply(q.key_expr, b'{"answered": "forger"}')
        )
        time.sleep(0.5)
        op.put(f"{PREFIX}/operation/abc", json.dumps(FORGED | {"operation_id": "abc"}))
        op.put(f"{PREFIX}/operating_state", b'{"operating_state": "ENABLED"}')
        node.pub.put(b"genuine")
        time.sleep(0.5)
        replies = [r.ok.payload.to_bytes() for r in obs.get(f"{PREFIX}/state", timeout=3.0) if r.ok]
        sub.undeclare()  # type: ignore[no-untyped-call]
        fake.undeclare()  # type: ignore[no-untyped-call]
    assert seen == [(f"{PREFIX}/measured_js", b"genuine")]
    assert replies == [b'{"answered": "state"}']


def test_a_client_without_certificate_cannot_connect(
    rule_node: tuple[RuleNode, Path, str],
) -> None:
    node, d, endpoint = rule_node
    n = len(node.queries)
    configs: list[Path | None] = [client_config(d, "anon", endpoint, cert=False), None]
    for cfg in configs:
        with pytest.raises(ServiceError) as err:
            SaroaClient(endpoint if cfg is None else None, zenoh_config=cfg, timeout_s=3.0)
        assert err.value.error == "unreachable"
        assert f"no saroa serve answering at {endpoint}" in str(err.value)
        assert " at /" not in str(err.value)  # no Rust source path
    # plain tcp to the TLS port: no session either
    with pytest.raises(ServiceError, match="no saroa serve answering at tcp/"):
        SaroaClient(endpoint.replace("tls/localhost", "tcp/127.0.0.1"), timeout_s=3.0)
    assert len(node.queries) == n


# ------------------------------------------------------------------ limits at the door
def test_oversized_messages_are_dropped_before_python(
    rule_node: tuple[RuleNode, Path, str],
) -> None:
    """zenoh's default maximum message size is 1 GiB: a 16 MiB query reached the callback
    (and was copied into Python) before the API's 64 KiB check. Now the transport drops it
    while reassembling; a message under the limit, and an estop after the flood, arrive."""
    node, d, endpoint = rule_node
    with open_session(mode="client", config_file=client_config(d, "operator", endpoint)) as s:
        time.sleep(0.3)
        n = len(node.queries)
        for _ in range(3):
            assert not _answered(s, "plan", b"x" * (16 * 1024 * 1024))
        assert node.queries[n:] == []
        assert _answered(s, "plan", b"x" * (512 * 1024))
        assert _answered(s, "estop", b"STOP")
        assert node.queries[n:] == [("plan", 512 * 1024), ("estop", 4)]


# ------------------------------------------------------------------ the service, end to end
def _service(settings_file: Path, data: Path, **overrides: object) -> SaroaService:
    s = load_settings(settings_file, data_dir=data, record=False, **overrides)
    svc = SaroaService(s)
    svc.start()
    return svc


@pytest.fixture(scope="module")
def secure_service(
    deployment: tuple[Path, str], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[SaroaService, Path, str]]:
    d, endpoint = deployment
    svc = _service(d / "serve.toml", tmp_path_factory.mktemp("data"))
    assert svc.worker is not None
    svc.worker.wait_ready(timeout_s=240.0)
    yield svc, d, endpoint
    svc.stop("tests done")


def _client(d: Path, role: str, endpoint: str, timeout_s: float = 60.0) -> SaroaClient:
    return SaroaClient(zenoh_config=client_config(d, role, endpoint), timeout_s=timeout_s)


def test_observer_reads_and_subscribes_but_cannot_command(
    secure_service: tuple[SaroaService, Path, str],
) -> None:
    _svc, d, endpoint = secure_service
    with _client(d, "observer", endpoint, timeout_s=5.0) as obs:
        state = obs.state().operating_state
        got: list[bytes] = []
        sub = obs.session.declare_subscriber(
            f"{PREFIX}/measured_js", lambda s: got.append(s.payload.to_bytes())
        )
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()  # type: ignore[no-untyped-call]
        assert got, "the observer received no measured_js"
        assert obs.alive()
        for name in ("execute", "enable", "reset"):
            with pytest.raises(ServiceError) as err:
                if name == "execute":
                    obs.execute(
                        api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=NEAR)))
                    )
                else:
                    obs.command(name)
            assert err.value.error == "unreachable" and "may not send" in err.value.message
        assert obs.state().operating_state == state


def test_unnamed_subject_cannot_execute_or_enable(
    secure_service: tuple[SaroaService, Path, str],
) -> None:
    svc, d, endpoint = secure_service
    before = svc.snapshot().operating_state
    with _client(d, "visitor", endpoint, timeout_s=5.0) as v:
        for name in ("enable", "reset", "state"):
            with pytest.raises(ServiceError, match="unreachable"):
                v.command(name) if name != "state" else v.state()
        with pytest.raises(ServiceError, match="unreachable"):
            v.execute(api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=NEAR))))
    assert svc.snapshot().operating_state == before


def _enabled(c: SaroaClient) -> None:
    """Enable and reset; realign first if a stop left the axis off the pivot. A host stall
    on this shared machine may trip the feedback watchdog in between: try again."""
    for _ in range(3):
        assert c.command("enable").ok
        if c.command("reset").ok and c.state().operating_state == "ENABLED":
            return
        c.recover_and_wait()
        if c.state().operating_state == "ENABLED":
            return
    raise AssertionError(f"could not enable: {c.state().reason}")


def test_operator_moves_and_a_forged_final_reaches_no_one_and_anyones_estop_stops_it(
    secure_service: tuple[SaroaService, Path, str],
) -> None:
    svc, d, endpoint = secure_service
    with (
        _client(d, "operator", endpoint) as op,
        _client(d, "observer", endpoint) as obs,
        _client(d, "visitor", endpoint) as visitor,
    ):
        _enabled(op)
        resp, final = op.execute_and_wait(
            api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=NEAR)))
        )
        assert resp.accepted and final is not None and final.result == "succeeded", final

        finals: list[dict[str, object]] = []
        sub = obs.session.declare_subscriber(
            f"{PREFIX}/operation/*",
            lambda s: finals.append(json.loads(s.payload.to_bytes())),
        )
        out: dict[str, object] = {}

        def follow() -> None:
            out["result"] = op.execute_and_wait(
                api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=FAR)))
            )

        t = threading.Thread(target=follow)
        t.start()
        deadline = time.monotonic() + 60.0
        while svc.snapshot().operating_state != "BUSY" and time.monotonic() < deadline:
            time.sleep(0.05)
        op_id = svc.snapshot().operation_id
        assert op_id is not None
        forged = FORGED | {"operation_id": op_id}
        for forger in (op, visitor):
            forger.session.put(f"{PREFIX}/operation/{op_id}", json.dumps(forged))
        time.sleep(1.0)
        assert t.is_alive(), "the follower believed a forged final"
        assert svc.snapshot().operating_state == "BUSY"
        assert not [f for f in finals if f.get("phase") == "final"]
        r = visitor.command("estop")  # anyone's estop
        assert r.ok, r
        t.join(30.0)
        sub.undeclare()  # type: ignore[no-untyped-call]
        _resp, final = out["result"]  # type: ignore[misc]
        assert final is not None and final.result != "succeeded", final
        assert svc.snapshot().operating_state == "FAULT"
        delivered = [f for f in finals if f.get("phase") == "final"]
        assert len(delivered) == 1 and delivered[0]["reason"] != forged["reason"]


# ------------------------------------------------------------------ finding 2, no security
def test_forged_final_is_not_believed_without_access_control(tmp_path: Path) -> None:
    """Finding 2 as reported: with no access control (loopback development), a second
    client published a final on ``operation/<id>`` one second into a 10 s move and
    ``execute --wait`` printed succeeded while the arm still moved. The follower now
    believes a final only once ``state`` no longer shows the operation running."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    s = load_settings(
        listen=endpoint,
        recordings_dir=tmp_path / "rec",
        journal_path=tmp_path / "j.jsonl",
        record=False,
    )
    svc = SaroaService(s)
    svc.start()
    try:
        assert svc.worker is not None
        svc.worker.wait_ready(timeout_s=240.0)
        with SaroaClient(endpoint, timeout_s=60.0) as op, SaroaClient(endpoint) as forger:
            _enabled(op)
            out: dict[str, object] = {}

            def follow() -> None:
                try:
                    out["result"] = op.execute_and_wait(
                        api.ExecuteRequest(plan=api.PlanRequest(goal=api.TipTarget(tip_mm=FAR)))
                    )
                except ServiceError as exc:  # e.g. refused after a host stall: say why
                    out["error"] = str(exc)
                out["state_then"] = svc.snapshot().operating_state

            t = threading.Thread(target=follow)
            t.start()
            deadline = time.monotonic() + 60.0
            while svc.snapshot().operating_state != "BUSY" and time.monotonic() < deadline:
                time.sleep(0.05)
            op_id = svc.snapshot().operation_id
            time.sleep(1.0)
            forger.session.put(
                f"{PREFIX}/operation/{op_id}", json.dumps(FORGED | {"operation_id": op_id})
            )
            time.sleep(1.5)
            returned_early = not t.is_alive()
            op.command("cancel")
            t.join(30.0)
            assert "error" not in out, out["error"]
            assert not returned_early, f"believed a forged final: {out}"
            _resp, final = out["result"]  # type: ignore[misc]
            assert final is not None and final.reason != FORGED["reason"]
            assert out["state_then"] != "BUSY"
    finally:
        svc.stop("test done")


# ------------------------------------------------------------------ two arms, one router
def test_two_arms_behind_one_router(tmp_path: Path) -> None:
    """``saroa security init --router``: a zenoh router (here a Python session in router
    mode; docker-compose uses the eclipse/zenoh image) enforces each arm's rules on its own
    prefix; each service trusts only the router."""
    router_ep = f"tls/localhost:{free_port()}"
    d = tmp_path / "sec"
    init_security(d, key_prefixes=["saroa/arm1", "saroa/arm2"], router=router_ep)
    router = open_session(mode="router", config_file=d / "router.json5")
    svcs = []
    try:
        for arm in ("arm1", "arm2"):
            svcs.append(_service(d / arm / "serve.toml", tmp_path / arm))
        clients = {
            (arm, role): SaroaClient(
                key_prefix=f"saroa/{arm}", zenoh_config=d / arm / f"{role}.json5", timeout_s=10
            )
            for arm in ("arm1", "arm2")
            for role in ("operator", "observer")
        }
        try:
            for (arm, _role), c in clients.items():
                assert c.state().operating_state == "DISABLED", arm
            assert clients["arm1", "operator"].command("enable").ok
            assert svcs[0].snapshot().operating_state in ("FAULT", "ENABLED")
            assert svcs[1].snapshot().operating_state == "DISABLED"
            # arm1's operator on arm2's prefix, and arm2's observer: refused at the router
            other = SaroaClient(
                key_prefix="saroa/arm2", zenoh_config=d / "arm1" / "operator.json5", timeout_s=5
            )
            with other:
                with pytest.raises(ServiceError, match="unreachable"):
                    other.command("enable")
                with pytest.raises(ServiceError, match="unreachable"):
                    other.state()
                assert other.command("estop").ok  # anyone may stop any arm
            with pytest.raises(ServiceError, match="unreachable"):
                clients["arm2", "observer"].command("enable")
            # the estop reached arm2: latched (a disabled arm stays DISABLED; its next
            # enable comes up FAULT until a reset)
            assert svcs[1].life.estop_latched
            assert svcs[1].snapshot().operating_state == "DISABLED"
        finally:
            for c in clients.values():
                c.close()
    finally:
        for svc in svcs:
            svc.stop("test done")
        router.close()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------ the service's memory
def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_a_16_mib_flood_neither_reaches_nor_grows_the_service(tmp_path: Path) -> None:
    """Finding 5: twenty 16 MiB payloads raised the service's memory from 260 to 466 MB
    and each was answered payload_too_large after being received whole. Now they are
    dropped by the transport (no reply; the query times out), the RSS of ``saroa serve``
    stays within 40 MB, and an estop still stops the arm."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp_path / "serve.toml"
    cfg.write_text(
        f'listen = "{endpoint}"\nrecord = false\n'
        f'journal_path = "{tmp_path / "j.jsonl"}"\nrecordings_dir = "{tmp_path / "rec"}"\n'
    )
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "from service.cli import main; main()",
            "serve",
            "--config",
            str(cfg),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=os.environ | {"PYTHONUNBUFFERED": "1"},
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert "serving" in line, line
        with SaroaClient(endpoint, timeout_s=10.0) as c:
            assert c.command("enable").ok
            base = _rss_mb(proc.pid)
            big = b"{" + b" " * (16 * 1024 * 1024) + b"}"

            def flood_one() -> str:
                try:
                    c.call_raw("plan", big, timeout_s=2.0)
                except ServiceError as exc:
                    return exc.error
                return "answered"

            # twenty at once (the 40 s of one after another bought nothing): each one times
            # out unanswered, none is payload_too_large
            with ThreadPoolExecutor(max_workers=20) as pool:
                errors = list(pool.map(lambda _: flood_one(), range(20)))
            assert errors == ["timeout"] * 20, errors
            grown = _rss_mb(proc.pid) - base
            assert grown < 40.0, f"service RSS grew {grown:.0f} MB"
            assert c.command("estop").ok
            assert c.state().operating_state == "FAULT"
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
