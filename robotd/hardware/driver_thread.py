"""The life of a device read in its own thread: start(callback), a stop event, an idempotent close() whose join is
bounded. The encoder's and the IMU's drivers share it."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any


class DriverThread:
    """Subclasses implement _run(), which hands each reading to self._callback until self._stop is set, and, if
    they hold a device, _release()."""

    name = "driver"

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._callback: Callable[[Any], None] | None = None
        self.closed = False

    @property
    def problem(self) -> str | None:
        return None

    def start(self, callback: Callable[[Any], None]) -> None:
        if self._thread is not None or self.closed:
            return
        self._callback = callback
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._release()

    def _release(self) -> None:
        pass
