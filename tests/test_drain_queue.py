"""The service's queue drain: a budget that one more slow item would overrun is spent."""

from __future__ import annotations

import queue
import time

from runtime.service import drain_queue


def _queue_of(n: int) -> queue.Queue[int]:
    q: queue.Queue[int] = queue.Queue()
    for i in range(n):
        q.put(i)
    return q


def test_an_item_that_would_not_fit_in_the_budget_is_not_begun() -> None:
    handled: list[int] = []

    def slow(i: int) -> None:  # 0.2 s each, at least: a loaded host only makes it longer
        time.sleep(0.2)
        handled.append(i)

    q = _queue_of(5)
    assert drain_queue(q, slow, timeout_s=0.0, budget_s=0.3) is False
    assert handled == [0]  # a second would have ended 0.1 s after the budget
    assert drain_queue(q, slow, timeout_s=0.0, budget_s=0.3, slowest_s=0.3) is False
    assert handled == [0] and q.qsize() == 4  # known to be too slow: none begun, none lost
    assert drain_queue(q, handled.append, timeout_s=0.0, budget_s=0.3) is True
    assert handled == [0, 1, 2, 3, 4]  # quick items: the queue is worked off, in order


def test_an_empty_queue_is_worked_off() -> None:
    assert drain_queue(_queue_of(0), print, timeout_s=0.0, budget_s=0.0, slowest_s=1.0) is True


def test_the_last_item_worked_off_is_true_even_when_the_budget_is_spent() -> None:
    """True means worked off: a shutdown flushes the open epochs only then."""
    q = _queue_of(1)
    assert drain_queue(q, lambda _: time.sleep(0.2), timeout_s=0.0, budget_s=0.1) is True
