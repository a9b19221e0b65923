"""Waiting in tests: on a condition variable fed by callbacks, with a deadline.

:class:`Collector` gathers what zenoh callbacks deliver and lets a test wait until what it
gathered satisfies a predicate; :class:`Tap` does so for vehicle states and errors.
"""

from __future__ import annotations

import threading
import time
from typing import Any, Callable

from rfm_server.protocol import codec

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


class Tap:
    """The test's own subscriber to states and errors (to compare with what others did);
    :meth:`wait` wakes on every message."""

    def __init__(self, session: Any, prefix: str = "rfm") -> None:
        self.states: dict[str, list[dict[str, Any]]] = {}
        self.errors: dict[str, list[dict[str, Any]]] = {}
        self.lock = threading.Condition()
        self.subs = [session.declare_subscriber(f"{prefix}/state/*", self._state),
                     session.declare_subscriber(f"{prefix}/error/*/*", self._error)]

    def _state(self, s: Any) -> None:
        m = codec.decode(s.payload.to_bytes(), "vehicle_state")
        with self.lock:
            self.states.setdefault(m["vehicle"], []).append(m)
            self.lock.notify_all()

    def _error(self, s: Any) -> None:
        m = codec.decode(s.payload.to_bytes(), "vehicle_error")
        with self.lock:
            self.errors.setdefault(m["vehicle"], []).append(m)
            self.lock.notify_all()

    def wait(self, predicate: Callable[["Tap"], Any], timeout_s: float, what: str) -> None:
        """Return once ``predicate(tap)`` holds (checked on every message received)."""
        with self.lock:
            if not self.lock.wait_for(lambda: predicate(self), timeout_s):
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
