"""Service configuration: a TOML file, then ``SAROA_*`` environment variables, then flags.

Precedence (highest first): command-line overrides, environment (``SAROA_LISTEN``,
``SAROA_BUS__INTERFACE``, ...; nested fields use ``__``), the ``--config`` TOML file, the
defaults below. Every field is documented; ``saroa serve --print-config`` shows the result.
A relative path in the TOML file is relative to the file's folder.

Files: everything the service writes lives in one data folder (``data_dir``, default
``$XDG_STATE_HOME/saroa``, i.e. ``~/.local/state/saroa``): the journal
(``DATA/journal/saroa.jsonl``), the recordings (``DATA/recordings/``) and the serve lock.
``journal_path`` and ``recordings_dir`` may still be set on their own.

Endpoint rules (a surgical deployment; :func:`endpoint_problem`): endpoints are ``tcp/``,
``tls/``, ``quic/`` or ``unixsock-stream/``. On loopback anything goes. Beyond loopback
(``0.0.0.0``, a LAN address, a host name) a listener or a connect endpoint must be
``tls/`` or ``quic/`` with access control on (``[access] enabled = true``) and a
``zenoh_config`` holding the TLS keys; ``allow_insecure_network = true`` accepts an
unencrypted or uncontrolled endpoint anyway (a lab bench, never an operating room).
"""

from __future__ import annotations

import ipaddress
import os
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)

from service.security import DEFAULT_MAX_MESSAGE_BYTES


class BusSettings(BaseModel):
    """The CAN side."""

    model_config = ConfigDict(extra="forbid")

    interface: str = Field(
        "virtual", description="python-can interface: virtual (default), socketcan, ..."
    )
    channel: str = Field("saroa-sim", description="bus channel, e.g. vcan0 for socketcan")
    simulated_arm: bool = Field(
        True,
        description="run the simulated Saroa arm in-process on the same bus (virtual only)",
    )
    node_ids: tuple[int, int, int, int, int] = Field(
        (1, 2, 3, 4, 5), description="CANopen node id of each joint's drive"
    )
    bitrate: int = Field(
        1_000_000, gt=0, le=1_000_000, description="bit/s (classical CAN: <= 1 Mbit/s)"
    )
    max_bus_load: float = Field(0.7, gt=0.0, le=1.0, description="refuse rates above this")
    enable_timeout_s: float = Field(2.0, gt=0.0, description="CiA 402 start-up timeout")
    feedback_timeout_s: float = Field(
        0.05,
        gt=0.0,
        le=0.5,
        description="the driver's feedback watchdog, s: a drive's TPDO older than this while "
        "enabled quick-stops the arm. It also bounds how far apart the five joints' samples "
        "of one measured state can be, which the measured pivot check assumes is small; "
        "raise it only for a slow test guest (the user-mode Linux rig uses 0.15 s at 50 Hz)",
    )


def default_data_dir() -> Path:
    """``$XDG_STATE_HOME/saroa``, or ``~/.local/state/saroa`` (the XDG default)."""
    state = os.environ.get("XDG_STATE_HOME")
    base = Path(state) if state else Path.home() / ".local" / "state"
    return base / "saroa"


#: The transports a saroa endpoint may use; the secure ones may leave the machine.
PROTOCOLS = ("tcp", "tls", "quic", "unixsock-stream")
SECURE_PROTOCOLS = ("tls", "quic")
#: ``transport/link/tls`` keys a TLS listener needs in the deployment's zenoh config.
TLS_LISTEN_KEYS = ("listen_certificate", "listen_private_key")


def endpoint_host(endpoint: str) -> tuple[str, str | None]:
    """``(protocol, host)`` of a zenoh endpoint (``tls/localhost:7447#...``); host is None
    for a unix socket. Raises ``ValueError`` for a malformed endpoint."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not rest:
        raise ValueError(f"{endpoint!r} is not PROTOCOL/ADDRESS (e.g. tcp/127.0.0.1:7447)")
    if proto not in PROTOCOLS:
        raise ValueError(f"{endpoint!r}: protocol {proto!r} is not one of {', '.join(PROTOCOLS)}")
    if proto == "unixsock-stream":
        return proto, None
    addr = rest.split("#", 1)[0].split("?", 1)[0]
    host, colon, port = addr.rpartition(":")
    if not colon or not port.isdigit() or not host:
        raise ValueError(f"{endpoint!r}: expected {proto}/HOST:PORT")
    return proto, host.strip("[]")


def is_loopback(host: str | None) -> bool:
    """A unix socket, ``localhost`` or a loopback address."""
    if host is None or host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name other than localhost may resolve to anything


class AccessSettings(BaseModel):
    """Who may do what (zenoh access control, applied by the service's own session).

    A name is a certificate common name (mutual TLS) or a username (zenoh user/password
    authentication). Anyone with a session may send ``estop``; observers may query
    ``state`` and subscribe; operators may also send the motion commands; only the service
    publishes under its prefix. ``saroa security init`` writes a matching ``[access]``."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(
        False, description="enforce the rules (default_permission deny); off: zenoh's default"
    )
    operators: list[str] = Field(
        default_factory=list,
        description="names that may plan, execute, enable, disable, reset, recover, pause, "
        "resume and cancel",
    )
    observers: list[str] = Field(
        default_factory=list, description="names that may query state and subscribe"
    )
    trusted: list[str] = Field(
        default_factory=list,
        description="names allowed everything under the prefix: the zenoh router the service "
        "connects through, which enforces the clients' rules itself",
    )

    @field_validator("operators", "observers", "trusted")
    @classmethod
    def _names(cls, v: list[str]) -> list[str]:
        for name in v:
            if not name or name != name.strip():
                raise ValueError(
                    f"subject names must be non-empty, without spaces at the ends: {name!r}"
                )
        return v

    def rules(self, key_prefix: str) -> dict[str, Any]:
        """The zenoh ``access_control`` block for ``key_prefix``."""
        from service.security import access_control

        return access_control(
            key_prefix, operators=self.operators, observers=self.observers, trusted=self.trusted
        )


class ServiceSettings(BaseSettings):
    """Everything ``saroa serve`` needs."""

    model_config = SettingsConfigDict(
        env_prefix="SAROA_", env_nested_delimiter="__", extra="forbid"
    )

    listen: str = Field(
        "tcp/127.0.0.1:7447",
        description="zenoh listen endpoint (peer mode); multicast scouting is always off; "
        "beyond loopback it must be tls/ or quic/ with access control (module doc)",
    )
    connect: list[str] = Field(
        default_factory=list, description="zenoh endpoints to connect to (e.g. a router)"
    )
    mode: Literal["peer", "client"] = Field(
        "peer", description="zenoh session mode; 'client' requires connect endpoints"
    )
    key_prefix: str = Field(
        "saroa/arm1",
        pattern=r"^[A-Za-z0-9_-]+(/[A-Za-z0-9_-]+)*$",
        description="prefix of every key expression (no wildcards)",
    )
    zenoh_config: Path | None = Field(
        None,
        description="the deployment's own zenoh config (json5: TLS keys, authentication), "
        "merged under the service's rules (scouting off, these endpoints, the message limit, "
        "the access rules)",
    )
    access: AccessSettings = Field(default_factory=AccessSettings)
    max_message_bytes: int = Field(
        DEFAULT_MAX_MESSAGE_BYTES,
        ge=128 * 1024,
        le=64 * 1024 * 1024,
        description="largest zenoh message accepted (transport/link/rx/max_message_size); "
        "larger ones are dropped before reaching Python",
    )
    allow_insecure_network: bool = Field(
        False,
        description="accept a non-loopback endpoint without TLS and access control (a lab "
        "bench only)",
    )
    data_dir: Path = Field(
        default_factory=default_data_dir,
        description="the one folder the service writes to (journal, recordings, lock); "
        "default $XDG_STATE_HOME/saroa (~/.local/state/saroa)",
    )
    bus: BusSettings = Field(default_factory=BusSettings)
    rate_hz: float = Field(250.0, gt=0.0, le=1000.0, description="control rate, Hz")
    realtime: bool = Field(
        True,
        description="run the control process at SCHED_FIFO with mlockall where the OS allows "
        "it (the fallback is reported in state.realtime); false runs it at the service's own "
        "priority: a one-CPU test guest whose simulated drives share that CPU",
    )
    robot_file: Path | None = Field(None, description="robot TOML; the packaged Saroa arm if unset")
    scene_files: dict[str, Path] = Field(
        default_factory=dict,
        description="extra scenes clients may name: {name: scene TOML or mesh manifest}",
    )
    recordings_dir: Path = Field(
        Path("DATA/recordings"), description="one .rrd per operation; default DATA/recordings"
    )
    journal_path: Path = Field(
        Path("DATA/journal/saroa.jsonl"),
        description="durable JSONL journal; default DATA/journal/saroa.jsonl",
    )
    tip_speed_max_mm_s: float = Field(20.0, gt=0.0, description="tip speed limit in the body")
    record: bool = Field(True, description="write rerun recordings (best effort)")
    progress_period_s: float = Field(0.1, gt=0.0, description="operation progress publishing")
    state_period_s: float = Field(
        0.02, gt=0.0, description="measured_js / setpoint_js publishing period"
    )

    @model_validator(mode="before")
    @classmethod
    def _derive_paths(cls, data: Any) -> Any:
        """``journal_path`` and ``recordings_dir`` default to the data folder's."""
        if not isinstance(data, dict):
            return data
        out = dict(data)
        base = Path(out["data_dir"]) if out.get("data_dir") else default_data_dir()
        out["data_dir"] = base
        out.setdefault("journal_path", base / "journal" / "saroa.jsonl")
        out.setdefault("recordings_dir", base / "recordings")
        return out

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str) -> str:
        endpoint_host(v)
        return v

    @field_validator("connect")
    @classmethod
    def _connect(cls, v: list[str]) -> list[str]:
        for e in v:
            endpoint_host(e)
        return v

    @model_validator(mode="after")
    def _endpoint_rules(self) -> ServiceSettings:
        endpoints = ([("listen", self.listen)] if self.mode == "peer" else []) + [
            ("connect", e) for e in self.connect
        ]
        if self.mode == "client" and not self.connect:
            raise ValueError("mode client needs at least one connect endpoint (e.g. a router)")
        for kind, e in endpoints:
            problem = endpoint_problem(
                e,
                access=self.access.enabled,
                zenoh_config=self.zenoh_config,
                listener=kind == "listen",
            )
            if problem and not self.allow_insecure_network:
                raise ValueError(f"{kind} {e}: {problem}")
        return self

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        del dotenv_settings, file_secret_settings
        return (init_settings, env_settings, _FileSource(settings_cls))

    @property
    def control_period_s(self) -> float:
        """1 / rate_hz."""
        return 1.0 / self.rate_hz


def endpoint_problem(
    endpoint: str, *, access: bool, zenoh_config: Path | None, listener: bool
) -> str | None:
    """Why ``endpoint`` is not fit for a surgical deployment, or None (module doc)."""
    proto, host = endpoint_host(endpoint)
    if proto == "tls" and listener:
        missing = _missing_tls_keys(zenoh_config)
        if missing:
            return missing  # refused even on loopback: zenoh would fail obscurely
    if is_loopback(host):
        return None
    fix = (
        "use tls/ with access control ([access] enabled = true and a zenoh_config with the "
        "TLS keys; saroa security init writes them), or set allow_insecure_network = true "
        "(a lab bench only)"
    )
    if proto not in SECURE_PROTOCOLS:
        return f"{proto}/ beyond loopback carries commands unencrypted and unauthenticated: {fix}"
    if not access:
        return (
            f"a {proto}/ endpoint beyond loopback without access control lets anyone "
            f"command the arm: {fix}"
        )
    return None


def _missing_tls_keys(zenoh_config: Path | None) -> str | None:
    if zenoh_config is None:
        return (
            "a tls/ listener needs zenoh_config naming transport/link/tls listen_certificate "
            "and listen_private_key (saroa security init writes one)"
        )
    from service.zenoh_edge import ZenohConfigError, config_value, load_config_file

    try:
        cfg = load_config_file(zenoh_config)
    except ZenohConfigError as exc:
        return str(exc)
    missing = [k for k in TLS_LISTEN_KEYS if not config_value(cfg, f"transport/link/tls/{k}")]
    if missing:
        return f"zenoh_config {zenoh_config} sets no transport/link/tls {' or '.join(missing)}"
    return None


_CONFIG_FILE: dict[str, Any] = {}

#: Settings fields (and nested ones) that hold paths, made relative to a config file's folder.
_PATH_FIELDS = ("zenoh_config", "data_dir", "journal_path", "recordings_dir", "robot_file")


class SettingsError(ValueError):
    """Settings that cannot be used: each line names the field and the reason."""


class _FileSource(PydanticBaseSettingsSource):
    """The TOML file given with ``--config`` (lowest precedence above the defaults)."""

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return _CONFIG_FILE.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_CONFIG_FILE)


def _relative_to(data: dict[str, Any], folder: Path) -> dict[str, Any]:
    out = dict(data)
    for key in _PATH_FIELDS:
        if isinstance(out.get(key), str) and not Path(out[key]).is_absolute():
            out[key] = str(folder / out[key])
    scenes = out.get("scene_files")
    if isinstance(scenes, dict):
        out["scene_files"] = {
            k: str(folder / v) if isinstance(v, str) and not Path(v).is_absolute() else v
            for k, v in scenes.items()
        }
    return out


def describe_errors(exc: ValidationError) -> str:
    """One line per error: ``field.sub: reason (got VALUE)``."""
    lines = []
    for e in exc.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = str(e["msg"]).removeprefix("Value error, ")
        got = e.get("input")
        quiet = isinstance(got, dict) or e["type"] == "missing" or repr(got) in msg
        lines.append(f"{loc + ': ' if loc else ''}{msg}{'' if quiet else f' (got {got!r})'}")
    return "\n".join(lines)


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_settings(
    config_file: Path | Sequence[Path] | None = None, **overrides: Any
) -> ServiceSettings:
    """Build the settings from TOML files (later ones override earlier ones, tables merged),
    the environment and explicit overrides.

    Raises :class:`SettingsError` naming each bad field and why."""
    _CONFIG_FILE.clear()
    files = [config_file] if isinstance(config_file, str | Path) else list(config_file or [])
    for f in files:
        try:
            data = tomllib.loads(Path(f).read_text())
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise SettingsError(f"config file {f}: {exc}") from exc
        merged = _merge(dict(_CONFIG_FILE), _relative_to(data, Path(f).resolve().parent))
        _CONFIG_FILE.clear()
        _CONFIG_FILE.update(merged)
    clean = {k: v for k, v in overrides.items() if v is not None}
    try:
        return ServiceSettings(**clean)
    except ValidationError as exc:
        raise SettingsError(describe_errors(exc)) from None
    finally:
        _CONFIG_FILE.clear()
