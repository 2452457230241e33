"""zenoh sessions for this workplace and its deployments, under the service's rules.

A deployment may give a zenoh config file of its own (json5: TLS keys, user/password
authentication, buffer sizes, ...). It is merged *under* the service's rules, which always
win:

- multicast scouting and gossip are off; only explicit endpoints are used (the service's
  own listen/connect, when given, replace the file's);
- shared memory is off, so every byte a session receives goes through the transport's
  limits;
- the transport's maximum message size (``transport/link/rx/max_message_size``, zenoh's
  default is 1 GiB) is bounded, so an oversized message is dropped while it is being
  reassembled, before anything of it is copied into Python;
- the access rules, when the service has them, replace the file's ``access_control``.

Relative file paths in the config (certificates, keys, the password dictionary) are resolved
against the config file's own folder, so a folder written by ``saroa security init`` can be
moved or mounted as a whole.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import zenoh

from service.security import DEFAULT_MAX_MESSAGE_BYTES

#: Config keys that name files, resolved against the config file's folder when relative.
PATH_KEYS: tuple[str, ...] = (
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
    "transport/auth/usrpwd/dictionary_file",
    "transport/auth/pubkey/public_key_file",
    "transport/auth/pubkey/private_key_file",
    "transport/auth/pubkey/known_keys_file",
)

MODES = ("peer", "client", "router")


class ZenohConfigError(ValueError):
    """A zenoh config file that cannot be read or used; the message names the file."""


def load_config_file(path: Path) -> zenoh.Config:
    """Read a json5 zenoh config; relative file paths in it become relative to its folder."""
    path = Path(path)
    try:
        cfg = zenoh.Config.from_file(str(path))
    except (zenoh.ZError, OSError) as exc:
        raise ZenohConfigError(f"zenoh config {path}: {exc}") from exc
    base = path.resolve().parent
    for key in PATH_KEYS:
        value = config_value(cfg, key)
        if isinstance(value, str) and value and not Path(value).is_absolute():
            cfg.insert_json5(key, json.dumps(str(base / value)))
    return cfg


def config_value(cfg: zenoh.Config, key: str) -> Any:
    """The value at ``key`` (``a/b/c``), or None when the key is unset or unknown."""
    try:
        return json.loads(cfg.get_json(key))
    except Exception:  # zenoh raises for unknown keys; for us that is "not set"
        return None


def zenoh_config(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    access_control: Mapping[str, Any] | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Config:
    """A zenoh config: ``config_file`` (if any) under the service's rules (module doc)."""
    if mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    if max_message_bytes <= 0:
        raise ValueError(f"max_message_bytes must be > 0, got {max_message_bytes}")
    cfg = load_config_file(config_file) if config_file is not None else zenoh.Config()
    if mode == "client" and not (connect or config_value(cfg, "connect/endpoints")):
        raise ValueError("a zenoh client needs at least one connect endpoint")
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    cfg.insert_json5("transport/link/rx/max_message_size", json.dumps(int(max_message_bytes)))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if access_control is not None:
        cfg.insert_json5("access_control", json.dumps(dict(access_control)))
    return cfg


def configured_endpoints(cfg: zenoh.Config, kind: str) -> list[str]:
    """The ``listen`` or ``connect`` endpoints a config holds (for messages)."""
    eps = config_value(cfg, f"{kind}/endpoints")
    if isinstance(eps, dict):  # zenoh allows {router: [...], peer: [...]} per mode
        return [str(e) for v in eps.values() for e in (v or [])]
    return [str(e) for e in (eps or [])]


def open_session(
    *,
    mode: str = "peer",
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    config_file: Path | None = None,
    access_control: Mapping[str, Any] | None = None,
    max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
) -> zenoh.Session:
    """Open a session; raises ``RuntimeError`` naming the endpoints when it cannot."""
    cfg = zenoh_config(
        mode=mode,
        listen=listen,
        connect=connect,
        config_file=config_file,
        access_control=access_control,
        max_message_bytes=max_message_bytes,
    )
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise RuntimeError(
            f"cannot open zenoh {mode} session (listen {configured_endpoints(cfg, 'listen')}, "
            f"connect {configured_endpoints(cfg, 'connect')}): {exc}"
        ) from exc


def open_service_session(settings: Any) -> zenoh.Session:
    """The service's session, from its settings (:class:`service.settings.ServiceSettings`):
    its endpoints, its deployment's zenoh config, its access rules, its message limit."""
    access = settings.access.rules(settings.key_prefix) if settings.access.enabled else None
    return open_session(
        mode=settings.mode,
        listen=[settings.listen] if settings.mode == "peer" else [],
        connect=settings.connect,
        config_file=settings.zenoh_config,
        access_control=access,
        max_message_bytes=settings.max_message_bytes,
    )
