"""``service.run_job.gc_frozen``: the heap is frozen for a motion, and what was frozen before
stays frozen after it."""

from __future__ import annotations

import gc

from service.run_job import gc_frozen


def test_gc_frozen_freezes_for_the_motion_and_can_leave_the_heap_frozen() -> None:
    was = gc.get_freeze_count()
    gc.unfreeze()
    try:
        keep = [[i] for i in range(1000)]
        with gc_frozen():
            assert gc.get_freeze_count() >= len(keep)
        assert gc.get_freeze_count() == 0  # nothing was frozen before: thawed
        gc.freeze()  # as the service does at start-up
        before = gc.get_freeze_count()
        with gc_frozen(thaw=False):
            more = [[i] for i in range(1000)]
            assert gc.get_freeze_count() >= before
        assert gc.get_freeze_count() >= before  # the start-up freeze survives the motion
        del keep, more
    finally:
        gc.unfreeze()
        if was:
            gc.freeze()
