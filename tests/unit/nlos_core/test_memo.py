"""nlos_core.memo.Memo: what a process keeps from one take to the next, bounded, the least recently used dropped."""

from __future__ import annotations

import pytest

from nlos_core.memo import Memo


def test_values_are_kept_to_the_bound_the_least_recently_used_dropped_first() -> None:
    memo: Memo[str, int] = Memo(2)
    memo.put("a", 1)
    memo.put("b", 2)
    assert memo.get("a") == 1  # "a" used: "b" is now the least recent
    memo.put("c", 3)
    assert (memo.get("a"), memo.get("b"), memo.get("c")) == (1, None, 3)
    memo.clear()
    assert memo.get("a") is None and memo.get("c") is None
    with pytest.raises(ValueError, match="keep must be >= 1, got 0"):
        Memo(0)
