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
    assert heap.frozen == gc.get_freeze_count() > 1000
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
        assert snap["pauses"][2]["count"] == 2
        assert snap["pauses"][0]["count"] >= 1
        assert 0.0 < snap["pauses"][2]["max"] < 10.0
        assert snap["pauses"][2]["sum"] >= snap["pauses"][2]["max"]
    finally:
        p.uninstall()
    p.uninstall()
    assert p._callback not in gc.callbacks
    gc.collect(2)
    assert p.snapshot()["pauses"][2]["count"] == 2  # not timed once uninstalled
