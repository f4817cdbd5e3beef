"""The one cache policy (least recently used out first, bounded by bytes)."""

from __future__ import annotations

from wosplan.planning.cache import ByteLRU


def test_evicts_the_least_recently_used_beyond_its_budget_and_keeps_the_newest() -> None:
    c: ByteLRU[str] = ByteLRU(100)
    c.put("a", "A", 40)
    c.put("b", "B", 40)
    assert c.get("a") == "A"  # "b" is now the least recently used
    c.put("c", "C", 40)
    assert c.get("b") is None and c.get("a") == "A" and c.get("c") == "C"
    assert c.nbytes == 80 and (c.hits, c.misses) == (3, 1)
    c.put("big", "X", 500)  # larger than the budget: it alone stays
    assert len(c) == 1 and c.get("big") == "X" and c.nbytes == 500


def test_resize_re_measures_an_entry_and_ignores_an_evicted_one() -> None:
    c: ByteLRU[str] = ByteLRU(100, locked=True)
    c.put("a", "A", 10)
    c.put("b", "B", 10)
    c.resize("a", "A", 95)  # "a" grew: the oldest ("a" itself) goes
    assert c.get("a") is None and c.nbytes == 10
    c.resize("a", "A", 5)  # evicted already: nothing changes
    assert len(c) == 1 and c.nbytes == sum(c.sizes()) == 10
    assert c.put("b", "other", 1) == "B"  # an entry already there stays
