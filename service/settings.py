"""Service configuration: a TOML file, then ``SAROA_*`` environment variables, then flags.

Precedence (highest first): command-line overrides, environment (``SAROA_LISTEN``,
``SAROA_BUS__INTERFACE``, ...; nested fields use ``__``), the ``--config`` TOML file, the
defaults below. Every field is documented; ``saroa serve --print-config`` shows the result.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_settings import (
    BaseSettings,
    PydanticBaseSettingsSource,
    SettingsConfigDict,
)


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


class ServiceSettings(BaseSettings):
    """Everything ``saroa serve`` needs."""

    model_config = SettingsConfigDict(
        env_prefix="SAROA_", env_nested_delimiter="__", extra="forbid"
    )

    listen: str = Field(
        "tcp/127.0.0.1:7447",
        description="zenoh listen endpoint; multicast scouting is always off",
    )
    connect: list[str] = Field(
        default_factory=list, description="zenoh endpoints to connect to (e.g. a router)"
    )
    mode: Literal["peer", "client"] = Field(
        "peer", description="zenoh session mode; 'client' requires connect endpoints"
    )
    key_prefix: str = Field("saroa/arm1", description="prefix of every key expression")
    bus: BusSettings = Field(default_factory=BusSettings)
    rate_hz: float = Field(250.0, gt=0.0, le=1000.0, description="control rate, Hz")
    robot_file: Path | None = Field(None, description="robot TOML; the packaged Saroa arm if unset")
    scene_files: dict[str, Path] = Field(
        default_factory=dict,
        description="extra scenes clients may name: {name: scene TOML or mesh manifest}",
    )
    recordings_dir: Path = Field(Path("recordings"), description="one .rrd per operation")
    journal_path: Path = Field(Path("journal/saroa.jsonl"), description="durable JSONL journal")
    tip_speed_max_mm_s: float = Field(20.0, gt=0.0, description="tip speed limit in the body")
    record: bool = Field(True, description="write rerun recordings (best effort)")
    progress_period_s: float = Field(0.1, gt=0.0, description="operation progress publishing")
    state_period_s: float = Field(
        0.02, gt=0.0, description="measured_js / setpoint_js publishing period"
    )

    @field_validator("listen")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        if not v.startswith(("tcp/", "udp/", "unixsock-stream/")):
            raise ValueError(f"listen endpoint must look like tcp/HOST:PORT, got {v!r}")
        return v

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


_CONFIG_FILE: dict[str, Any] = {}


class _FileSource(PydanticBaseSettingsSource):
    """The TOML file given with ``--config`` (lowest precedence above the defaults)."""

    def get_field_value(self, field: Any, field_name: str) -> tuple[Any, str, bool]:
        return _CONFIG_FILE.get(field_name), field_name, False

    def __call__(self) -> dict[str, Any]:
        return dict(_CONFIG_FILE)


def load_settings(config_file: Path | None = None, **overrides: Any) -> ServiceSettings:
    """Build the settings from a TOML file, the environment and explicit overrides."""
    _CONFIG_FILE.clear()
    if config_file is not None:
        try:
            _CONFIG_FILE.update(tomllib.loads(Path(config_file).read_text()))
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"config file {config_file}: {exc}") from exc
    clean = {k: v for k, v in overrides.items() if v is not None}
    try:
        return ServiceSettings(**clean)
    finally:
        _CONFIG_FILE.clear()
