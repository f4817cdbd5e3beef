"""The collector under the daemon: the start-up heap frozen, every pause timed and on /metrics."""

from __future__ import annotations

import gc

import pytest

from wosplan.runtime.heap import GcPauses, freeze_startup_heap


@pytest.fixture
def unfrozen():
    """Whatever a test freezes goes back to the collector afterwards."""
    gc.unfreeze()
    yield
    gc.unfreeze()


def test_freeze_moves_the_live_heap_out_of_later_collections(unfrozen):
    garbage = []
    garbage.append(garbage)  # a cycle only a collection frees
    del garbage
    heap = freeze_startup_heap()
    assert heap.collected >= 1  # the collection ran before the freeze: garbage is not frozen
    assert heap.pause_s > 0.0
    assert heap.frozen > 1000
    assert 0 < gc.get_freeze_count() <= heap.frozen  # (frozen objects can still die by refcount)
    # a full collection now walks only what came after the freeze: far fewer objects
    assert len(gc.get_objects()) < heap.frozen


def test_pauses_are_timed_by_generation_while_installed():
    p = GcPauses()
    p.install()
    p.install()  # idempotent: one callback
    try:
        assert gc.callbacks.count(p._callback) == 1
        gc.collect(0)
        gc.collect(2)
        gc.collect(2)
        snap = p.snapshot()
        assert snap["pauses"][2]["count"] >= 2  # (and any the process ran meanwhile)
        assert snap["pauses"][0]["count"] >= 1
        assert 0.0 < snap["pauses"][2]["max"] < 10.0
        assert snap["pauses"][2]["sum"] >= snap["pauses"][2]["max"]
    finally:
        p.uninstall()
    p.uninstall()
    assert p._callback not in gc.callbacks
    n = p.snapshot()["pauses"][2]["count"]
    gc.collect(2)
    assert p.snapshot()["pauses"][2]["count"] == n  # not timed once uninstalled


def test_a_stop_without_its_start_is_not_timed():
    """Installed during a collection (another thread's, between its callbacks): no bogus pause."""
    p = GcPauses()
    p._callback("stop", {"generation": 2})
    assert p.snapshot()["pauses"][2]["count"] == 0
    p._callback("start", {"generation": 1})
    p._callback("stop", {"generation": 1})
    p._callback("stop", {"generation": 1})  # (a second stop: no start before it)
    snap = p.snapshot()["pauses"][1]
    assert snap["count"] == 1 and snap["max"] < 1.0
