"""A driver callback for the hardware tests: it wakes the test at each reading instead of the test sleeping."""

from __future__ import annotations

import threading


class Samples:
    def __init__(self) -> None:
        self.items: list = []
        self._cond = threading.Condition()

    def __call__(self, sample) -> None:
        with self._cond:
            self.items.append(sample)
            self._cond.notify_all()

    def wait_for(self, predicate, timeout: float = 30.0) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.items), timeout)
