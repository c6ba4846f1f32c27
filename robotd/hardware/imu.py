"""The interface an inertial measurement unit's driver meets, shaped like the wheel encoder's, and the IMU that
the encoder's microcontroller reports on its serial line.

A driver hands each reading to a callback as robotd.estimator.imu.ImuSample, in the IMU's own axes (drivers never
rotate; the odometry applies the mount), stamped on the CLOCK_MONOTONIC time line shared with the camera and the
encoder. The drivers: I2cImu (robotd/hardware/imu_i2c.py: MPU-6050/6500/9250, LSM6DS3/LSM6DS3TR-C/LSM6DSOX
through smbus2), SerialImu below, and ScriptedImu, the fake for tests. docs/imu.md has wiring, chips and faults.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from robotd.estimator.imu import ImuSample
from robotd.hardware.encoder import parse_imu_line


@dataclass
class ImuStats:
    samples: int = 0
    invalid: int = 0  # readings the driver rejected (bus errors, saturated axes, bad $IMU lines)
    lost: int = 0  # serial: $IMU sequence gaps (readings the microcontroller sent that never arrived)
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


class _LineSource(Protocol):
    """What SerialImu needs of the serial encoder that feeds it (SerialAce128)."""

    port: str
    connected: threading.Event

    @property
    def problem(self) -> str | None: ...


class SerialImu:
    """The IMU on the encoder's microcontroller: its `$IMU,<seq>,<gx>,<gy>,<gz>,<ax>,<ay>,<az>*XX` lines.

    It has no thread or port of its own: the serial encoder it is given to (SerialAce128(..., imu=imu)) reads the
    port and calls feed_line() with each $IMU line and its arrival time (time.monotonic_ns(), as its own samples).
    A line with a bad checksum or bad fields counts in stats.invalid, a gap in seq in stats.lost; neither raises.
    `problem` says when the port is down (the IMU shares its fate; stats.reconnects counts each loss) and when no
    valid $IMU line came for stale_after_s although the port is open (firmware that sends none, a dead sensor).
    """

    name = "imu-serial"

    def __init__(self, *, stale_after_s: float = 0.5, clock: Callable[[], int] = time.monotonic_ns) -> None:
        self.stats = ImuStats()
        self.closed = False
        self._callback: ImuCallback | None = None
        self._source: _LineSource | None = None
        self._stale_ns = int(stale_after_s * 1e9)
        self._stale_s = stale_after_s
        self._clock = clock  # for the silence only; samples carry the encoder's arrival stamps
        self._last_ns: int | None = None  # the last valid line, or the port's opening
        self._last_seq: int | None = None

    @property
    def problem(self) -> str | None:
        src = self._source
        if src is None:
            return ("imu.driver: serial reads $IMU lines on the serial encoder's port, but no serial encoder feeds "
                    "this IMU (set encoder.driver: serial)")  # fmt: skip
        if not src.connected.is_set():
            why = src.problem or f"serial port {src.port} is not open"
            return f"no IMU readings: {why}"
        last = self._last_ns
        if last is None or self._clock() - last > self._stale_ns:
            return (f"no valid $IMU line on serial port {src.port} for more than {self._stale_s:g} s although the "
                    "port is open; is the microcontroller sending them?")  # fmt: skip
        return None

    def start(self, callback: ImuCallback) -> None:
        self._callback = callback

    def feed_line(self, line: bytes, t_ns: int) -> None:
        """One $IMU line as it arrived at t_ns (called on the encoder's thread)."""
        if self.closed:
            return
        parsed = parse_imu_line(line)
        if parsed is None:
            self.stats.invalid += 1
            return
        seq, gyro, accel = parsed
        if self._last_seq is not None and seq != (self._last_seq + 1) % 65536:
            self.stats.lost += (seq - self._last_seq - 1) % 65536
        self._last_seq = seq
        self._last_ns = self._clock()
        callback = self._callback
        if callback is None:
            return  # not started yet
        self.stats.samples += 1
        callback(ImuSample(t_ns, gyro, accel))

    def close(self) -> None:
        """Stops passing readings on (idempotent); the port is the encoder's to close."""
        self.closed = True
        self._callback = None

    # -- called by the serial encoder ----------------------------------------------------------------------------
    def _attach(self, source: _LineSource) -> None:
        if self._source is not None and self._source is not source:
            raise ValueError("this SerialImu is already fed by another serial encoder")
        self._source = source

    def _port_opened(self) -> None:
        self._last_ns = self._clock()  # the silence is timed from the port's opening

    def _port_lost(self) -> None:
        self.stats.reconnects += 1
