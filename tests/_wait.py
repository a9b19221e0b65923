"""Waiting in tests: on a condition variable fed by callbacks, or (only where nothing can be
notified) by re-checking.

:class:`Collector` gathers what zenoh callbacks deliver and lets a test wait, with a deadline,
until what it gathered satisfies a predicate. :func:`poll_until` re-checks a condition that no
event announces (pixels of a browser's rendering settling) at a fixed interval.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, TypeVar

T = TypeVar("T")


class Collector:
    """Items appended from any thread; :meth:`wait_for` wakes on every append."""

    def __init__(self) -> None:
        self.items: list[Any] = []
        self._cond = threading.Condition()

    def append(self, item: Any) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def snapshot(self) -> list[Any]:
        with self._cond:
            return list(self.items)

    def wait_for(self, predicate: Callable[[list[Any]], Any], timeout_s: float, what: str) -> None:
        """Return once ``predicate(items)`` holds; ``AssertionError`` naming ``what`` at the deadline."""
        with self._cond:
            if not self._cond.wait_for(lambda: predicate(self.items), timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def poll_until(predicate: Callable[[], T], timeout_s: float, what: str, interval_s: float = 0.02) -> T:
    """Return ``predicate()``'s first truthy value, re-checking every ``interval_s`` seconds;
    ``AssertionError`` naming ``what`` after ``timeout_s`` seconds. Only for conditions that no
    event announces."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(interval_s)
