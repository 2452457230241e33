"""Fixtures for hardware-in-loop tests on real SocketCAN (vcan0 in user-mode Linux or on the host).

Every test under tests/hil is marked ``hil`` (deselect with ``-m "not hil"``). Outside CI a
machine without the prerequisites skips them with the reason; with CI=true that is a failure.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.hil.uml import (
    HIL_DIR,
    BoundRunner,
    HilRunner,
    HilUnavailable,
    ci_mode,
    ensure_hil_deps,
    select_runner,
)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if HIL_DIR in Path(item.path).resolve().parents:
            item.add_marker(pytest.mark.hil)


@pytest.fixture(scope="session")
def hil_runner() -> HilRunner:
    """The selected backend (host SocketCAN or user-mode Linux), installing UML if allowed."""
    ok, why = ensure_hil_deps()
    if ok:
        try:
            return select_runner()
        except HilUnavailable as exc:
            why = str(exc)
    if ci_mode():
        pytest.fail(f"HIL prerequisites missing and CI is set, so this is a failure: {why}")
    pytest.skip(f"HIL unavailable: {why}")


@pytest.fixture
def uml(hil_runner: HilRunner, tmp_path: Path) -> Iterator[BoundRunner]:
    """Runner for this test; each run's files (init.sh, console.log, out/) stay in tmp_path."""
    yield BoundRunner(hil_runner, tmp_path)
