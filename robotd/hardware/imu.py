"""The interface an inertial measurement unit's driver will meet, shaped like the wheel encoder's.

No IMU driver exists yet; this is where one goes (e.g. an MPU-6050 or LSM6DS3 on I²C through smbus2), with its
fake beside it. A driver runs its own thread and hands each reading to a callback on the CLOCK_MONOTONIC time
line shared with the camera and the encoder.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from robotd.estimator.imu import ImuSample


@dataclass
class ImuStats:
    samples: int = 0
    invalid: int = 0  # readings the driver rejected (bus errors, saturated axes)
    reconnects: int = 0


ImuCallback = Callable[[ImuSample], None]


@runtime_checkable
class Imu(Protocol):
    """start() runs the driver's thread, which calls callback with every reading; close() stops it (idempotent).
    `problem` is None while the device answers, else one sentence for health."""

    stats: ImuStats
    closed: bool

    @property
    def problem(self) -> str | None: ...

    def start(self, callback: ImuCallback) -> None: ...

    def close(self) -> None: ...


class ScriptedImu:
    """A fake IMU for tests: readings are pushed with inject() and reach the callback on the caller's thread."""

    def __init__(self) -> None:
        self.stats = ImuStats()
        self.closed = False
        self.problem: str | None = None
        self._callback: ImuCallback | None = None

    def start(self, callback: ImuCallback) -> None:
        self._callback = callback

    def inject(self, sample: ImuSample) -> None:
        if self.closed or self._callback is None:
            return
        self.stats.samples += 1
        self._callback(sample)

    def close(self) -> None:
        self.closed = True
