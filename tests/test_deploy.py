"""Deployment files: docker-compose.yml validates, its service configs load, the image's
inputs exist. (No Docker engine here: Debian's docker-compose validates the file.)"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import tomllib
from importlib.metadata import version
from pathlib import Path
from typing import Any

import pytest
import yaml

from service.security import init_security
from service.serve_main import EXIT_DEADLINE_S
from service.settings import load_settings

ROOT = Path(__file__).resolve().parents[1]


def _compose_config() -> dict[str, Any]:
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
    assert "obsolete" not in out.stderr and "version" not in out.stderr.lower(), out.stderr
    cfg: dict[str, Any] = yaml.safe_load(out.stdout)
    return cfg


def test_compose_file_validates() -> None:
    cfg = _compose_config()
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


def test_compose_has_no_obsolete_version_key() -> None:
    raw = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert "version" not in raw


def test_router_image_runs_the_python_packages_zenoh() -> None:
    """Both pinned, to the same version (the router and the sessions speak one protocol)."""
    raw = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    tag = raw["services"]["zenoh"]["image"].split(":", 1)[1]
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    pin = [d for d in deps if d.replace(" ", "").startswith("eclipse-zenoh")]
    assert pin == [f"eclipse-zenoh=={tag}"], pin
    assert version("eclipse-zenoh") == tag


def test_healthchecks_gate_the_service() -> None:
    cfg = _compose_config()
    s = cfg["services"]
    assert s["saroa"]["depends_on"]["sim-arm"]["condition"] == "service_healthy"
    assert "healthcheck" in s["sim-arm"] and "healthcheck" in s["saroa"]
    assert s["saroa"]["healthcheck"]["test"][1:4] == ["saroa", "client", "state"]


def test_stop_grace_period_covers_the_exit_deadline() -> None:
    raw = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    grace = raw["services"]["saroa"]["stop_grace_period"]
    m = re.fullmatch(r"(\d+)s", grace)
    assert m is not None, grace
    assert int(m.group(1)) >= 2 * EXIT_DEADLINE_S


def test_dockerfile_fails_the_build_when_a_step_fails() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "|| true" not in text and "||true" not in text
    assert "RUN pip install --no-cache-dir ." in text


def test_compose_documents_real_can_and_remote_consoles() -> None:
    text = (ROOT / "docker-compose.yml").read_text()
    assert "ip link set can0 type can bitrate" in text
    assert "tls/0.0.0.0:7447" in text and "--zenoh-config" in text


def test_compose_service_config_loads(tmp_path: Path) -> None:
    """The two layers the compose service runs with: config/compose.toml (bus, data) and
    the security folder's serve.toml (endpoints, rules), as saroa security init writes it."""
    sec = tmp_path / "security"
    init_security(sec, router="tls/localhost:7447")
    s = load_settings([ROOT / "config" / "compose.toml", sec / "serve.toml"])
    assert s.mode == "client" and s.connect == ["tls/localhost:7447"]
    assert s.bus.interface == "socketcan" and s.bus.channel == "vcan0"
    assert not s.bus.simulated_arm
    assert s.data_dir == Path("/data") and s.journal_path == Path("/data/journal/saroa.jsonl")
    assert s.access.enabled and s.access.trusted == ["saroa-router"]
    assert s.zenoh_config == sec / "service.json5"
    router = (sec / "router.json5").read_text()
    assert '"max_message_size"' in router and '"default_permission": "deny"' in router


def test_dockerfile_inputs_exist() -> None:
    text = (ROOT / "Dockerfile").read_text()
    for line in text.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), src
