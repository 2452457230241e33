"""Deployment files: docker-compose.yml validates, its service config loads, the image's
inputs exist. (No Docker engine here: Debian's docker-compose validates the file.)"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

from service.settings import load_settings

ROOT = Path(__file__).resolve().parents[1]


def test_compose_file_validates() -> None:
    exe = shutil.which("docker-compose")
    if exe is None:
        if os.environ.get("CI") == "true":
            pytest.fail("docker-compose missing in CI: make hil-deps installs it")
        pytest.skip("docker-compose not installed (make hil-deps installs it)")
    out = subprocess.run(
        [exe, "-f", str(ROOT / "docker-compose.yml"), "config"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    cfg = yaml.safe_load(out.stdout)
    assert set(cfg["services"]) == {"zenoh", "saroa", "sim-arm"}
    assert cfg["services"]["zenoh"]["image"].startswith("eclipse/zenoh")
    assert "--no-multicast-scouting" in cfg["services"]["zenoh"]["command"]
    for name in ("saroa", "sim-arm"):
        assert cfg["services"][name]["network_mode"] == "host"  # vcan0 is the host's
    assert cfg["services"]["sim-arm"]["command"][:5] == [
        "sim-arm",
        "--interface",
        "socketcan",
        "--channel",
        "vcan0",
    ]


def test_compose_service_config_loads() -> None:
    s = load_settings(ROOT / "config" / "compose.toml")
    assert s.mode == "client" and s.connect == ["tcp/127.0.0.1:7447"]
    assert s.bus.interface == "socketcan" and s.bus.channel == "vcan0"
    assert not s.bus.simulated_arm


def test_dockerfile_inputs_exist() -> None:
    text = (ROOT / "Dockerfile").read_text()
    for line in text.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), src
