"""A deployment's security, as zenoh provides it: certificates, access rules and configs.

Threat model (the README's "Security" section says it for people): everyone who can reach a
listener is on the hospital network, and some of them are careless or hostile. With the
files :func:`init_security` writes,

- every link is TLS with mutual authentication: a party without a certificate signed by the
  deployment's CA cannot open a session at all;
- the subject of a link is its certificate's common name (or, with zenoh's user/password
  authentication, its username); the service's access rules name who may do what:

  ========================  =====================================================
  who                       may
  ========================  =====================================================
  anyone with a session     ``estop`` (query or put): an emergency stop is never refused
  observers                 query ``state``; subscribe to (and read the liveliness of)
                            everything under the prefix
  operators                 what observers may, and query the motion commands
                            (:data:`OPERATOR_COMMANDS`)
  the service               publish, reply and declare queryables under its prefix
                            (enforced where the service is not the node applying the
                            rules, i.e. on a router)
  ========================  =====================================================

- nothing else is allowed (``default_permission: deny``): a client cannot publish under the
  prefix (so a forged ``operation/<id>`` final or ``operating_state`` never reaches another
  client), cannot declare a queryable there (so it cannot answer in the service's name),
  and cannot touch another arm's prefix.

The rules are data (:func:`access_control`), built for the node that enforces them: the
service itself when clients connect to it, or the zenoh router when services and clients
meet there (:func:`router_access_control`, one set of rules per arm).
"""

from __future__ import annotations

import datetime
import ipaddress
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The queries only operators may send (the motion commands).
OPERATOR_COMMANDS: tuple[str, ...] = (
    "plan",
    "execute",
    "enable",
    "disable",
    "reset",
    "recover",
    "resume",
    "pause",
    "cancel",
)
#: The queries observers (and operators) may send.
OBSERVER_QUERIES: tuple[str, ...] = ("state",)
#: The key anyone with a session may put or query.
ESTOP = "estop"
#: zenoh's ACL message kinds (1.x), all of them.
ALL_MESSAGES: tuple[str, ...] = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)

#: The largest message (after defragmentation) the service accepts, bytes; larger ones are
#: dropped by zenoh while they are reassembled, before any copy reaches Python (the API's own
#: request limit is 64 KiB; an estop of any size up to this one is delivered).
DEFAULT_MAX_MESSAGE_BYTES = 1024 * 1024
#: A client's limit: replies (a plan with its trajectory) may be larger than requests.
CLIENT_MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Certificate lifetime written by ``saroa security init`` unless told otherwise.
DEFAULT_VALIDITY_DAYS = 365
#: The default listen port of ``saroa serve`` and of the router.
DEFAULT_PORT = 7447


def _rule(
    rule_id: str, messages: Sequence[str], flows: Sequence[str], key_exprs: Sequence[str]
) -> dict[str, Any]:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": list(flows),
        "permission": "allow",
        "key_exprs": list(key_exprs),
    }


def _named_subjects(subject_id: str, names: Sequence[str]) -> list[dict[str, Any]]:
    """A name is a certificate common name or a username: one zenoh subject for each."""
    if not names:
        return []
    return [
        {"id": f"{subject_id}-cn", "cert_common_names": list(names)},
        {"id": f"{subject_id}-user", "usernames": list(names)},
    ]


def _arm_rules(
    prefix: str,
    tag: str,
    *,
    operators: Sequence[str],
    observers: Sequence[str],
    trusted: Sequence[str],
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], list[dict[str, Any]]]:
    """Rules, subjects and policies for one service prefix, from the enforcing node's view:
    ingress is what a subject sends, egress what it is sent."""
    p = prefix.rstrip("/")
    rules = [
        # anyone: the emergency stop, query or put, and the declarations that route it
        _rule(f"{tag}-estop-in", ("put", "query"), ("ingress",), (f"{p}/{ESTOP}",)),
        _rule(
            f"{tag}-estop-out",
            ("reply", "declare_queryable", "declare_subscriber"),
            ("egress",),
            (f"{p}/{ESTOP}",),
        ),
        # observers (and operators): state, every publication, the liveliness token
        _rule(
            f"{tag}-observe-query", ("query",), ("ingress",), [f"{p}/{q}" for q in OBSERVER_QUERIES]
        ),
        _rule(
            f"{tag}-observe-reply",
            ("reply", "declare_queryable"),
            ("egress",),
            [f"{p}/{q}" for q in OBSERVER_QUERIES],
        ),
        _rule(
            f"{tag}-observe-sub",
            ("declare_subscriber", "liveliness_query", "declare_liveliness_subscriber"),
            ("ingress",),
            (f"{p}/**",),
        ),
        _rule(
            f"{tag}-observe-data", ("put", "delete", "liveliness_token"), ("egress",), (f"{p}/**",)
        ),
        # operators: the motion commands
        _rule(
            f"{tag}-operate-query",
            ("query",),
            ("ingress",),
            [f"{p}/{c}" for c in OPERATOR_COMMANDS],
        ),
        _rule(
            f"{tag}-operate-reply",
            ("reply", "declare_queryable"),
            ("egress",),
            [f"{p}/{c}" for c in OPERATOR_COMMANDS],
        ),
        # the service (seen from a router), or the router (seen from the service): all of it
        _rule(f"{tag}-trusted", ALL_MESSAGES, ("ingress", "egress"), (p, f"{p}/**")),
    ]
    subjects = [
        {"id": f"{tag}-anyone"},  # an empty subject is zenoh's wildcard
        *_named_subjects(f"{tag}-observers", observers),
        *_named_subjects(f"{tag}-operators", operators),
        *_named_subjects(f"{tag}-trusted", trusted),
    ]
    ids = {s["id"] for s in subjects}

    def present(*names: str) -> list[str]:
        return [n for n in names if n in ids]

    observe = [f"{tag}-observe-{x}" for x in ("query", "reply", "sub", "data")]
    operate = [f"{tag}-operate-query", f"{tag}-operate-reply"]
    policies = [
        {
            "id": f"{tag}-anyone",
            "rules": [f"{tag}-estop-in", f"{tag}-estop-out"],
            "subjects": [f"{tag}-anyone"],
        },
    ]
    watchers = present(
        f"{tag}-observers-cn",
        f"{tag}-observers-user",
        f"{tag}-operators-cn",
        f"{tag}-operators-user",
    )
    if watchers:
        policies.append({"id": f"{tag}-observe", "rules": observe, "subjects": watchers})
    ops = present(f"{tag}-operators-cn", f"{tag}-operators-user")
    if ops:
        policies.append({"id": f"{tag}-operate", "rules": operate, "subjects": ops})
    trust = present(f"{tag}-trusted-cn", f"{tag}-trusted-user")
    if trust:
        policies.append({"id": f"{tag}-trusted", "rules": [f"{tag}-trusted"], "subjects": trust})
    return rules, subjects, policies


def access_control(
    prefix: str,
    *,
    operators: Sequence[str],
    observers: Sequence[str],
    trusted: Sequence[str] = (),
) -> dict[str, Any]:
    """The ``access_control`` block of the zenoh config of the node that enforces it for one
    service prefix: the service (``trusted`` = the router, if it connects through one) or a
    router (``trusted`` = the service's subject)."""
    return arms_access_control(
        [ArmAccess(prefix, tuple(operators), tuple(observers), tuple(trusted))]
    )


@dataclass(frozen=True)
class ArmAccess:
    """Who may do what under one service prefix."""

    prefix: str
    operators: tuple[str, ...]
    observers: tuple[str, ...]
    trusted: tuple[str, ...] = ()


def arms_access_control(arms: Sequence[ArmAccess]) -> dict[str, Any]:
    """One ``access_control`` block covering several service prefixes (a router's)."""
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for i, arm in enumerate(arms):
        tag = f"a{i}-" + arm.prefix.strip("/").replace("/", "-")
        r, s, p = _arm_rules(
            arm.prefix,
            tag,
            operators=arm.operators,
            observers=arm.observers,
            trusted=arm.trusted,
        )
        rules += r
        subjects += s
        policies += p
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


# ---------------------------------------------------------------------- certificates
@dataclass(frozen=True)
class Identity:
    """One party's certificate and key files, and its common name."""

    common_name: str
    cert: Path
    key: Path


def _now() -> datetime.datetime:
    return datetime.datetime.now(datetime.UTC)


def _write_private(path: Path, data: bytes) -> None:
    """Write a private key readable by its owner only."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


class CertificateAuthority:
    """A deployment's own CA (EC P-256), issuing server and client certificates."""

    def __init__(self, key: Any, cert: Any) -> None:
        self.key = key
        self.cert = cert

    @classmethod
    def create(cls, name: str, *, days: int) -> CertificateAuthority:
        """A new self-signed CA valid for ``days``."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
        now = _now()
        cert = (
            x509.CertificateBuilder()
            .subject_name(subject)
            .issuer_name(subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(
                x509.KeyUsage(
                    digital_signature=True,
                    content_commitment=False,
                    key_encipherment=False,
                    data_encipherment=False,
                    key_agreement=False,
                    key_cert_sign=True,
                    crl_sign=True,
                    encipher_only=False,
                    decipher_only=False,
                ),
                critical=True,
            )
            .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), False)
            .sign(key, hashes.SHA256())
        )
        return cls(key, cert)

    @classmethod
    def load(cls, cert_path: Path, key_path: Path) -> CertificateAuthority:
        """An existing CA from its PEM files."""
        from cryptography import x509
        from cryptography.hazmat.primitives import serialization

        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        return cls(key, cert)

    def save(self, cert_path: Path, key_path: Path) -> None:
        """Write the CA's certificate and (owner-only) key as PEM."""
        from cryptography.hazmat.primitives import serialization

        cert_path.write_bytes(self.cert.public_bytes(serialization.Encoding.PEM))
        _write_private(
            key_path,
            self.key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ),
        )

    def issue(
        self,
        common_name: str,
        cert_path: Path,
        key_path: Path,
        *,
        days: int,
        hosts: Sequence[str] = (),
        server: bool = False,
    ) -> Identity:
        """A certificate for ``common_name`` (client auth; server auth too with ``server``,
        for the names and addresses in ``hosts``), written with its key as PEM."""
        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

        key = ec.generate_private_key(ec.SECP256R1())
        now = _now()
        usages = [ExtendedKeyUsageOID.CLIENT_AUTH]
        if server:
            usages.insert(0, ExtendedKeyUsageOID.SERVER_AUTH)
        builder = (
            x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(self.cert.subject)
            .public_key(key.public_key())
            .serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage(usages), critical=False)
            .add_extension(
                x509.AuthorityKeyIdentifier.from_issuer_public_key(self.key.public_key()), False
            )
        )
        if server:
            names: list[x509.GeneralName] = []
            for h in hosts:
                try:
                    names.append(x509.IPAddress(ipaddress.ip_address(h)))
                except ValueError:
                    names.append(x509.DNSName(h))
            builder = builder.add_extension(x509.SubjectAlternativeName(names), critical=False)
        cert = builder.sign(self.key, hashes.SHA256())
        cert_path.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        _write_private(
            key_path,
            key.private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            ),
        )
        return Identity(common_name, cert_path, key_path)


# ---------------------------------------------------------------------- configs
def tls_listen_block(ca: str, cert: str, key: str) -> dict[str, Any]:
    """``transport/link/tls`` for a node that listens (and may connect) with mutual TLS."""
    return {
        "root_ca_certificate": ca,
        "listen_certificate": cert,
        "listen_private_key": key,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def tls_connect_block(ca: str, cert: str, key: str) -> dict[str, Any]:
    """``transport/link/tls`` for a node that only connects, with its client certificate."""
    return {
        "root_ca_certificate": ca,
        "connect_certificate": cert,
        "connect_private_key": key,
        "enable_mtls": True,
        "verify_name_on_connect": True,
    }


def dump_json5(obj: dict[str, Any], header: str) -> str:
    """JSON is JSON5; a comment header says what the file is."""
    lines = [f"// {h}" if h else "//" for h in header.splitlines()]
    return "\n".join(lines) + "\n" + json.dumps(obj, indent=2) + "\n"


@dataclass(frozen=True)
class InitResult:
    """What :func:`init_security` wrote."""

    folder: Path
    files: tuple[Path, ...]


def _toml_str(v: str) -> str:
    return json.dumps(v)  # a JSON string is a TOML basic string


def _toml_list(vs: Sequence[str]) -> str:
    return "[" + ", ".join(_toml_str(v) for v in vs) + "]"


def init_security(
    folder: Path,
    *,
    key_prefixes: Sequence[str] = ("saroa/arm1",),
    router: str | None = None,
    listen: str | None = None,
    hosts: Sequence[str] = ("localhost", "127.0.0.1"),
    days: int = DEFAULT_VALIDITY_DAYS,
    force: bool = False,
) -> InitResult:
    """Write a CA, certificates and configs for one deployment.

    One prefix, no router: the service listens itself (``listen``, default
    ``tls/localhost:7447``) and enforces the rules; ``folder`` gets ``serve.toml`` (for
    ``saroa serve --config``), ``service.json5`` (its zenoh config), ``operator.json5`` and
    ``observer.json5`` (for ``saroa client --zenoh-config``).

    With ``router`` (an endpoint such as ``tls/localhost:7447``): the services and clients
    connect to a zenoh router that enforces the rules of every prefix (``router.json5``);
    each service trusts only the router. With several prefixes, each arm's four files go to
    ``folder/<last part of the prefix>/`` (``saroa/arm2`` -> ``arm2/``).

    Paths inside the files are relative to the file's own folder (``saroa`` resolves them;
    run ``zenohd`` from ``folder``), so the folder can be moved or mounted as a whole.
    Private keys are owner-only (0600). Refuses to overwrite an existing CA unless ``force``.
    """
    if not key_prefixes:
        raise ValueError("at least one key prefix")
    if len(key_prefixes) > 1 and router is None:
        raise ValueError("several arms meet at a router: give --router ENDPOINT")
    names = [p.strip("/").split("/")[-1] for p in key_prefixes]
    if len(set(names)) != len(names):
        raise ValueError(f"the prefixes' last parts must differ, got {names}")
    folder.mkdir(parents=True, exist_ok=True)
    os.chmod(folder, 0o700)
    ca_pem, ca_key = folder / "ca.pem", folder / "ca.key"
    if ca_pem.exists() and not force:
        raise FileExistsError(f"{ca_pem} exists: this folder already has a CA (use --force)")
    written: list[Path] = []
    ca = CertificateAuthority.create("saroa deployment CA", days=days)
    ca.save(ca_pem, ca_key)
    written += [ca_pem, ca_key]
    listen_ep = listen or f"tls/localhost:{DEFAULT_PORT}"
    hosts = list(hosts)
    router_listen = router
    if router is not None:
        from service.settings import endpoint_host, is_loopback

        _proto, rhost = endpoint_host(router)
        if rhost is not None and rhost not in hosts:
            hosts.append(rhost)  # the name clients connect to must be in its certificate
        if not is_loopback(rhost):  # reached from other machines: listen on every address
            router_listen = router.split("/", 1)[0] + "/0.0.0.0:" + router.rsplit(":", 1)[1]
    arms: list[ArmAccess] = []
    router_cn = "saroa-router"
    if router is not None:
        rid = ca.issue(
            router_cn,
            folder / "router.pem",
            folder / "router.key",
            days=days,
            hosts=hosts,
            server=True,
        )
        written += [rid.cert, rid.key]
    for prefix, name in zip(key_prefixes, names, strict=True):
        sub = folder if len(key_prefixes) == 1 else folder / name
        sub.mkdir(exist_ok=True)
        rel_ca = os.path.relpath(ca_pem, sub)
        suffix = "" if len(key_prefixes) == 1 else f"-{name}"
        svc = ca.issue(
            f"saroa-service{suffix}",
            sub / "service.pem",
            sub / "service.key",
            days=days,
            hosts=hosts,
            server=True,
        )
        op = ca.issue(f"operator{suffix}", sub / "operator.pem", sub / "operator.key", days=days)
        ob = ca.issue(f"observer{suffix}", sub / "observer.pem", sub / "observer.key", days=days)
        written += [svc.cert, svc.key, op.cert, op.key, ob.cert, ob.key]
        arms.append(ArmAccess(prefix, (op.common_name,), (ob.common_name,), (svc.common_name,)))
        svc_tls = tls_listen_block(rel_ca, svc.cert.name, svc.key.name)
        (sub / "service.json5").write_text(
            dump_json5(
                {"transport": {"link": {"tls": svc_tls}}},
                f"zenoh config of saroa serve for {prefix} (written by saroa security init).\n"
                "saroa merges it under its own rules: mode, endpoints, scouting off, the\n"
                "message size limit and the access rules come from serve.toml.",
            )
        )
        client_ep = router or listen_ep
        for ident, role in ((op, "operator"), (ob, "observer")):
            (sub / f"{role}.json5").write_text(
                dump_json5(
                    {
                        "mode": "client",
                        "connect": {"endpoints": [client_ep]},
                        "transport": {
                            "link": {
                                "tls": tls_connect_block(rel_ca, ident.cert.name, ident.key.name)
                            }
                        },
                    },
                    f"zenoh config of a saroa client in the {role} role for {prefix}\n"
                    f"(certificate common name {ident.common_name!r}): "
                    f"saroa client --zenoh-config {role}.json5",
                )
            )
        if router is None:
            endpoints = f'listen = {_toml_str(listen_ep)}\nmode = "peer"\n'
            trusted: tuple[str, ...] = ()
        else:
            endpoints = f'mode = "client"\nconnect = [{_toml_str(router)}]\n'
            trusted = (router_cn,)
        (sub / "serve.toml").write_text(
            f"# saroa serve --config serve.toml (written by saroa security init)\n"
            f"# Paths are relative to this file.\n"
            f"{endpoints}"
            f"key_prefix = {_toml_str(prefix)}\n"
            f'zenoh_config = "service.json5"\n'
            f"\n[access]\n"
            f"enabled = true\n"
            f"operators = {_toml_list([op.common_name])}\n"
            f"observers = {_toml_list([ob.common_name])}\n"
            f"trusted = {_toml_list(trusted)}\n"
        )
        written += [sub / "service.json5", sub / "operator.json5", sub / "observer.json5"]
        written.append(sub / "serve.toml")
    if router is not None:
        (folder / "router.json5").write_text(
            dump_json5(
                {
                    "mode": "router",
                    "listen": {"endpoints": [router_listen]},
                    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                    "transport": {
                        "link": {
                            "tls": tls_listen_block("ca.pem", "router.pem", "router.key"),
                            "rx": {"max_message_size": DEFAULT_MAX_MESSAGE_BYTES},
                        },
                        "shared_memory": {"enabled": False},
                    },
                    "access_control": arms_access_control(arms),
                },
                "zenoh router (zenohd -c router.json5, run from this folder) for "
                + ", ".join(key_prefixes)
                + "\n(written by saroa security init). It enforces each arm's access rules.",
            )
        )
        written.append(folder / "router.json5")
    return InitResult(folder, tuple(written))
