"""A camera that misbehaves on purpose, for fault drills and the tests: camera.faults in the config.

It wraps any camera driver and plays its schedule (seconds after the camera first opened): a stall (no frame
for duration_s; close() interrupts it, as a real driver's close does a hanging request) or a failure (a read
raises, as when the camera is unplugged, and open() refuses until duration_s has passed).
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np

from robotd.hardware.camera import Camera, CameraError


class FaultyCamera:
    def __init__(self, camera: Camera, faults: list[Any]) -> None:
        self.camera = camera
        self.width, self.height = camera.width, camera.height
        self._faults = sorted(faults, key=lambda f: f.at_s)
        self._pending = list(self._faults)
        self._t0: float | None = None
        self._closed = threading.Event()

    def __getattr__(self, name: str) -> Any:  # mono_t0_ns, loops, period_ns: the wrapped driver's
        return getattr(self.camera, name)

    def _elapsed(self) -> float:
        return time.monotonic() - self._t0 if self._t0 is not None else 0.0

    def open(self) -> None:
        if self._t0 is None:
            self._t0 = time.monotonic()
        el = self._elapsed()
        for f in self._faults:
            if f.kind == "fail" and f.at_s <= el < f.at_s + f.duration_s:
                raise CameraError("fault drill: the camera does not answer")
        self._closed.clear()
        self.camera.open()

    def read_into(self, out: np.ndarray) -> int | None:
        el = self._elapsed()
        while self._pending and self._pending[0].at_s <= el:
            f = self._pending.pop(0)
            if f.kind == "stall":
                if self._closed.wait(f.duration_s):
                    raise CameraError("fault drill: closed during a stall")
            else:
                raise CameraError("fault drill: the camera went away")
        return self.camera.read_into(out)

    def close(self) -> None:
        self._closed.set()
        self.camera.close()
