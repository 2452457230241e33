"""The bus-level count of trajectory setpoints after a trip (the fault matrix relies on it)."""

from __future__ import annotations

from types import SimpleNamespace

from drivers import cia402
from service.run_job import trajectory_setpoints_after


def _rig(frames: list[tuple[float, int, bytes]]) -> SimpleNamespace:
    sniffer = SimpleNamespace(frames=frames, rpdo_targets_counts=None)
    return SimpleNamespace(sniffer=sniffer, config=SimpleNamespace(node_ids=(1, 2, 3, 4, 5)))


def _rpdo(node: int, counts: int) -> tuple[float, int, bytes]:
    return (0.0, cia402.rpdo1_cob_id(node), cia402.encode_rpdo1(counts, 0x000F))


def test_counts_new_targets_after_the_trip_sync_by_frame_order() -> None:
    sync = (0.0, cia402.SYNC_COB_ID, b"")
    frames = [
        sync,
        _rpdo(1, 100),  # cycle 0: before the trip
        sync,
        _rpdo(1, 200),  # cycle 1: the trip's SYNC is index 1; 200 was held, allowed
        sync,
        _rpdo(1, 200),
        _rpdo(2, 7),  # after: held 200 is fine, node 2's 7 is not
        sync,
        _rpdo(1, 300),  # a trajectory setpoint after the trip: counted
    ]
    allowed = [{200}, {5}, set(), set(), set()]
    rig = _rig(frames)
    assert trajectory_setpoints_after(rig, 0.0, allowed, trip_sync_index=1) == 2  # type: ignore[arg-type]
    # and nothing is counted when every target after the trip is allowed
    allowed_all = [{200, 300}, {7}, set(), set(), set()]
    assert trajectory_setpoints_after(rig, 0.0, allowed_all, trip_sync_index=1) == 0  # type: ignore[arg-type]
    # frames before the trip's SYNC never count
    assert trajectory_setpoints_after(rig, 0.0, [set()] * 5, trip_sync_index=3) == 1  # type: ignore[arg-type]
